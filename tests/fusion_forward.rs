//! The fusion front-end's forward (SPEC §9) against the naive f64 reference
//! of `fusion_ref`, its permutation invariance over senses, and how a
//! missing sense is left out.

mod fusion_ref;

use forcing::backend::Forward;
use forcing::config::Config;
use forcing::cpu::ops::level_embedding_table;
use forcing::cpu::CpuDenoiser;
use forcing::fusion::{self, Cache};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use fusion_ref::{config, f64s, levels, model, randn, rel_err, Ref, SENSES};
use serde_json::json;

const B: usize = 2;
const T: usize = 5;

/// Tokens and cache of the engine's front-end.
fn engine_front(m: &Denoiser, x: &[f32], lv: &[u32]) -> (Vec<f32>, Cache) {
    let c = &m.config;
    let slots = m.layout.fusion.as_ref().expect("a fused layout");
    let table = level_embedding_table(c.levels, c.level_embed_dim);
    let mut cache = Cache::new(slots, c, B, T);
    let mut u = vec![0.0f32; B * T * c.token_dim()];
    fusion::forward(&m.params, slots, c, &table, x, lv, &mut cache, &mut u);
    (u, cache)
}

/// Levels with absences: grip missing on steps 1 and 3 of window 0, every
/// sense missing on step 2 of window 0, and window 1's anchor never clean
/// (so c̄ averages all its steps).
fn awkward_levels(c: &Config, rng: &mut Rng) -> Vec<u32> {
    let mut lv = levels(c, rng, B, T);
    let mc = c.n_modalities();
    let k = c.levels as u32;
    let at = |b: usize, t: usize, m: usize| (b * T + t) * mc + m;
    lv[at(0, 1, 4)] = k;
    lv[at(0, 3, 4)] = k;
    for m in [1, 3, 4] {
        lv[at(0, 2, m)] = k;
    }
    for t in 0..T {
        lv[at(1, t, 0)] = 1 + rng.below(19) as u32;
    }
    lv
}

#[test]
fn fused_forward_matches_naive_f64() {
    let variants = [
        json!({}),
        json!({"fuse": "mean"}),
        json!({"fuse": "max"}),
        json!({"fuse": "concat"}),
        json!({"interaction": "hard"}),
        json!({"interaction": "none"}),
    ];
    for (i, v) in variants.into_iter().enumerate() {
        let m = model(config(&SENSES, v.clone()), 40 + i as u64);
        let c = m.config.clone();
        let mut rng = Rng::new(7 + i as u64);
        let x = randn(&mut rng, B * T * c.feature_dim(), 1.0);
        let lv = awkward_levels(&c, &mut rng);
        let r = Ref::new(&m.layout, &c, &f64s(&m.params));
        let want = r.front(&f64s(&x), &lv, B, T);
        let (u, cache) = engine_front(&m, &x, &lv);
        let e = rel_err(&u, &want.u);
        assert!(e < 1e-5, "{v}: tokens differ from the reference by {e:e}");
        let e = rel_err(cache.weights(), &want.w);
        assert!(e < 1e-5, "{v}: weights differ by {e:e}");
        assert!(
            (cache.ssl as f64 - want.ssl).abs() < 1e-5 * want.ssl,
            "{v}: L_SSL {} vs {}",
            cache.ssl,
            want.ssl
        );
        assert!(
            (cache.norm as f64 - want.norm).abs() < 1e-5 * want.norm,
            "{v}: L_NORM {} vs {}",
            cache.norm,
            want.norm
        );
        // The whole fused model, through the inference engine.
        let mut out = vec![0.0f32; x.len()];
        let mut cpu = CpuDenoiser::new(m);
        cpu.forward(&x, &lv, B, T, &mut out).unwrap();
        let e = rel_err(&out, &r.backbone(&want.u, B, T));
        assert!(e < 1e-5, "{v}: head output differs by {e:e}");
    }
}

/// A model with config `cfg` holding `src`'s tensors, matched by name
/// (only the `fusion.*` ones when `fusion_only`).
fn same_tensors(src: &Denoiser, cfg: Config, fusion_only: bool) -> Denoiser {
    let mut dst = Denoiser::init(cfg, 0).unwrap();
    for slot in dst.layout.tensors.clone() {
        if fusion_only && !slot.name.starts_with("fusion.") {
            continue;
        }
        let s = src
            .layout
            .tensors
            .iter()
            .find(|s| s.name == slot.name)
            .unwrap_or_else(|| panic!("{} is not in the source", slot.name));
        assert_eq!(s.shape, slot.shape, "{}", slot.name);
        dst.params[slot.range()].copy_from_slice(&src.params[s.range()]);
    }
    dst
}

/// `x` and levels of config `from` rearranged for config `to` (the same
/// modalities in another order).
fn rearrange(from: &Config, to: &Config, x: &[f32], lv: &[u32]) -> (Vec<f32>, Vec<u32>) {
    let (dx, mc) = (from.feature_dim(), from.n_modalities());
    let mut x2 = vec![0.0; x.len()];
    let mut l2 = vec![0; lv.len()];
    for r in 0..x.len() / dx {
        for (j, m) in to.modalities.iter().enumerate() {
            let i = from.modality_index(&m.name).unwrap();
            let (sf, st) = (from.span(i), to.span(j));
            x2[r * dx + st.start..r * dx + st.end]
                .copy_from_slice(&x[r * dx + sf.start..r * dx + sf.end]);
            l2[r * mc + j] = lv[r * mc + i];
        }
    }
    (x2, l2)
}

#[test]
fn reordering_the_senses_leaves_the_token_unchanged() {
    for v in [
        json!({}),
        json!({"fuse": "mean"}),
        json!({"fuse": "max", "interaction": "hard"}),
    ] {
        let a = model(config(&SENSES, v.clone()), 3);
        let mut rng = Rng::new(5);
        let x = randn(&mut rng, B * T * a.config.feature_dim(), 1.0);
        let lv = awkward_levels(&a.config, &mut rng);
        let (ua, _) = engine_front(&a, &x, &lv);

        // The fusion's list in another order.
        let b = same_tensors(&a, config(&["grip", "wrench", "joints"], v.clone()), false);
        let (ub, _) = engine_front(&b, &x, &lv);
        let e = rel_err(&ub, &f64s(&ua));
        assert!(e < 1e-6, "{v}: reordered senses change the token by {e:e}");

        // The senses' columns in another order too (the others keep theirs).
        let mut cfg = config(&["joints", "grip", "wrench"], v.clone());
        cfg.modalities.swap(1, 3);
        let cm = same_tensors(&a, cfg, false);
        let (x2, l2) = rearrange(&a.config, &cm.config, &x, &lv);
        let (uc, _) = engine_front(&cm, &x2, &l2);
        let e = rel_err(&uc, &f64s(&ua));
        assert!(
            e < 1e-6,
            "{v}: permuted sense columns change the token by {e:e}"
        );
    }
    // Concatenation is the paper's non-invariant counter-example: the same
    // reordering moves its token.
    let a = model(config(&SENSES, json!({"fuse": "concat"})), 3);
    let mut rng = Rng::new(5);
    let x = randn(&mut rng, B * T * a.config.feature_dim(), 1.0);
    let lv = awkward_levels(&a.config, &mut rng);
    let b = same_tensors(
        &a,
        config(&["grip", "wrench", "joints"], json!({"fuse": "concat"})),
        false,
    );
    let (ua, _) = engine_front(&a, &x, &lv);
    let (ub, _) = engine_front(&b, &x, &lv);
    assert!(
        rel_err(&ub, &f64s(&ua)) > 1e-3,
        "concat should see the order"
    );
}

#[test]
fn a_missing_sense_is_left_out_and_the_rest_stay_normalised() {
    let m = model(config(&SENSES, json!({})), 9);
    let c = m.config.clone();
    let mut rng = Rng::new(21);
    let mut x = randn(&mut rng, B * T * c.feature_dim(), 1.0);
    let lv = awkward_levels(&c, &mut rng);
    let (u, cache) = engine_front(&m, &x, &lv);
    let (s, a) = (SENSES.len(), 4);
    let mut checked = 0;
    for r in 0..B * T {
        let present = &cache.present()[r * s..(r + 1) * s];
        if !present.iter().any(|&p| p) {
            continue;
        }
        for j in 0..a {
            let w: Vec<f32> = (0..s)
                .map(|si| cache.weights()[(r * s + si) * a + j])
                .collect();
            let sum: f32 = w
                .iter()
                .zip(present)
                .filter(|(_, &p)| p)
                .map(|(w, _)| w)
                .sum();
            assert!(
                (sum - 1.0).abs() < 1e-6,
                "row {r} channel {j}: weights sum to {sum}"
            );
            for (si, &p) in present.iter().enumerate() {
                assert!(
                    p || w[si] == 0.0,
                    "row {r}: absent sense {si} has weight {}",
                    w[si]
                );
            }
        }
        checked += usize::from(present.iter().any(|&p| !p));
    }
    assert_eq!(
        checked, 2,
        "the levels should have two rows with grip missing"
    );

    // Left out, not zeroed: whatever the missing sense's values, the token is the same.
    let dx = c.feature_dim();
    for r in [1, 3] {
        for v in &mut x[r * dx + c.span(4).start..r * dx + c.span(4).end] {
            *v += 10.0;
        }
    }
    let (u2, _) = engine_front(&m, &x, &lv);
    assert_eq!(u, u2, "a missing sense's values reached the token");

    // And the fused part equals that of a model without that sense at all
    // (grip then travels raw, so compare only y' and its level embedding).
    let two = same_tensors(
        &m,
        {
            let mut cfg = config(&["wrench", "joints"], json!({}));
            cfg.modalities.retain(|m| m.name != "grip");
            cfg
        },
        true,
    );
    let (x2, l2) = {
        let drop = |v: &[f32], w: usize, span: std::ops::Range<usize>| -> Vec<f32> {
            v.chunks(w)
                .flat_map(|row| {
                    row.iter()
                        .enumerate()
                        .filter(|(i, _)| !span.contains(i))
                        .map(|(_, &x)| x)
                })
                .collect()
        };
        let lf: Vec<f32> = lv.iter().map(|&l| l as f32).collect();
        let l2: Vec<u32> = drop(&lf, c.n_modalities(), 4..5)
            .iter()
            .map(|&l| l as u32)
            .collect();
        (drop(&x, dx, c.span(4)), l2)
    };
    let (u3, _) = engine_front(&two, &x2, &l2);
    let (d1, d2) = (c.token_dim(), two.config.token_dim());
    let tail = a + c.level_embed_dim;
    for r in [1, 3] {
        assert_eq!(
            &u[(r + 1) * d1 - tail..(r + 1) * d1],
            &u3[(r + 1) * d2 - tail..(r + 1) * d2],
            "row {r}: the fused part depends on the missing sense"
        );
    }
}

#[test]
fn no_sense_present_gives_a_zero_feature_at_level_k() {
    let m = model(config(&SENSES, json!({})), 2);
    let c = m.config.clone();
    let mut rng = Rng::new(3);
    let x = randn(&mut rng, B * T * c.feature_dim(), 1.0);
    let lv = awkward_levels(&c, &mut rng);
    let (u, _) = engine_front(&m, &x, &lv);
    let table = level_embedding_table(c.levels, c.level_embed_dim);
    let (din, e) = (c.token_dim(), c.level_embed_dim);
    let row = &u[2 * din..3 * din];
    assert!(
        row[din - e - 4..din - e].iter().all(|&v| v == 0.0),
        "y' must be 0"
    );
    assert_eq!(&row[din - e..], &table[c.levels * e..(c.levels + 1) * e]);
}
