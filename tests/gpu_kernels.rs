//! Every kernel against its CPU reference: fresh random inputs each run
//! (seed printed; `FORCING_TEST_SEED` replays), outputs
//! poisoned with NaN before the run (an unwritten value fails), relative
//! error below 1e-4. Shapes are tiny and ragged (not multiples of the tile
//! sizes) so the bounds checks are exercised.

mod gpu_common;

use forcing::anomaly::Scoring;
use forcing::config::Prediction;
use forcing::cpu::grad::{self, AttnShape};
use forcing::cpu::pointnet::PointNetEncoder;
use forcing::cpu::{ops, Precision};
use forcing::gpu::{flags as fl, ops as gops, GpuPointNet, StepCoeffs};
use forcing::model::{Linear, Norm};
use forcing::prediction::{eps_hat, x0_hat, LevelCoeffs};
use forcing::rng::Rng;
use forcing::schedule::Schedule;
use gpu_common::*;

const TOL: f32 = 1e-4;

#[test]
fn gpu_matmul_epilogues_match_cpu() {
    let Some(g) = gpu("gpu_matmul_epilogues_match_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_matmul_epilogues_match_cpu"));
    // rows, inp, out: ragged against the 32×64×16 tiles.
    for &(rows, inp, out) in &[(5, 7, 3), (37, 19, 70), (10, 48, 65)] {
        let lin = Linear {
            w: 0,
            b: out * inp,
            out,
            inp,
        };
        let steps = 5;
        let pos = lin.b + out;
        let params = randn(&mut rng, pos + steps * out, 0.5);
        let x = randn(&mut rng, rows * inp, 1.0);
        let base = randn(&mut rng, rows * out, 1.0);
        let cases: [(&str, u32, bool); 5] = [
            ("bias", fl::BIAS, false),
            ("bias+gelu", fl::BIAS | fl::GELU, false),
            ("bias+relu", fl::BIAS | fl::RELU, false),
            ("bias+pos", fl::BIAS | fl::POS, false),
            ("bias+residual", fl::BIAS | fl::RESIDUAL, true),
        ];
        for (name, flags, residual) in cases {
            let mut want = if residual {
                base.clone()
            } else {
                vec![0.0; rows * out]
            };
            let wt = ops::packed_weights(&params, &[lin], Precision::F32)
                .unwrap()
                .remove(&lin.w)
                .unwrap();
            ops::linear(&params, &wt, lin, &x, &mut want, rows, residual, None);
            if flags & fl::GELU != 0 {
                ops::gelu(&mut want);
            }
            if flags & fl::RELU != 0 {
                want.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            if flags & fl::POS != 0 {
                for (r, row) in want.chunks_mut(out).enumerate() {
                    for (c, v) in row.iter_mut().enumerate() {
                        *v += params[pos + (r % steps) * out + c];
                    }
                }
            }
            let mut got = if residual {
                base.clone()
            } else {
                vec![POISON; rows * out]
            };
            gops::linear(
                &g,
                &params,
                lin,
                &x,
                rows,
                flags,
                Some((pos, steps)),
                &mut got,
            )
            .unwrap();
            assert_close(
                &format!("matmul {name} {rows}x{inp}x{out}"),
                &got,
                &want,
                TOL,
            );
        }
    }
}

/// A product over column ranges of wider rows: the values outside the
/// written range keep their contents exactly.
#[test]
fn gpu_matmul_on_column_ranges_matches_cpu() {
    let Some(g) = gpu("gpu_matmul_on_column_ranges_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_matmul_on_column_ranges_matches_cpu"));
    // rows, inp, out, (x offset, x stride), (y offset, y stride).
    for &(rows, inp, out, xc, yc) in &[
        (5, 3, 4, (2, 9), (4, 12)),
        (37, 7, 70, (0, 7), (5, 75)),
        (33, 20, 3, (11, 31), (0, 3)),
    ] {
        let lin = Linear {
            w: 0,
            b: out * inp,
            out,
            inp,
        };
        let params = randn(&mut rng, lin.b + out, 0.5);
        let x = randn(&mut rng, rows * xc.1, 1.0);
        let y0 = randn(&mut rng, rows * yc.1, 1.0);
        let dense: Vec<f32> = x
            .chunks(xc.1)
            .flat_map(|r| r[xc.0..xc.0 + inp].to_vec())
            .collect();
        let wt = ops::packed_weights(&params, &[lin], Precision::F32)
            .unwrap()
            .remove(&lin.w)
            .unwrap();
        let mut prod = vec![0.0; rows * out];
        ops::linear(&params, &wt, lin, &dense, &mut prod, rows, false, None);
        ops::gelu(&mut prod);
        let mut want = y0.clone();
        for (r, p) in prod.chunks(out).enumerate() {
            want[r * yc.1 + yc.0..r * yc.1 + yc.0 + out].copy_from_slice(p);
        }
        let mut got = y0.clone();
        let cols = |(off, stride)| forcing::gpu::Cols { off, stride };
        gops::linear_cols(
            &g,
            &params,
            lin,
            (&x, cols(xc)),
            rows,
            fl::BIAS | fl::GELU,
            None,
            (&mut got, cols(yc)),
        )
        .unwrap();
        let what = format!("strided matmul {rows}x{inp}x{out}");
        assert_close(&what, &got, &want, TOL);
        for (i, (a, b)) in got.iter().zip(&y0).enumerate() {
            let c = (i % yc.1).wrapping_sub(yc.0);
            if c >= out {
                assert_eq!(a, b, "{what}: value {i} outside the range changed");
            }
        }
    }
}

/// The NORM prologue: `act(norm(x) Wᵀ + b)` with each workgroup's row
/// statistics over the full row, ragged rows (not multiples of 32), inp not
/// a multiple of 16 and wider than the 8 lanes × 16 a row's statistics
/// take in one pass, and a large mean that a one-pass variance would lose.
#[test]
fn gpu_matmul_norm_prologue_matches_cpu() {
    let Some(g) = gpu("gpu_matmul_norm_prologue_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_matmul_norm_prologue_matches_cpu"));
    for &(rows, inp, out) in &[(5, 7, 3), (37, 19, 70), (33, 257, 65), (3, 16, 8)] {
        let norm = Norm {
            w: 0,
            b: inp,
            dim: inp,
        };
        let lin = Linear {
            w: 2 * inp,
            b: 2 * inp + out * inp,
            out,
            inp,
        };
        let params = randn(&mut rng, lin.b + out, 0.5);
        let x: Vec<f32> = randn(&mut rng, rows * inp, 2.0)
            .iter()
            .map(|v| v + 30.0)
            .collect();
        let base = randn(&mut rng, rows * out, 1.0);
        let mut xn = vec![0.0; rows * inp];
        ops::layer_norm(&params, norm, &x, &mut xn);
        let wt = ops::packed_weights(&params, &[lin], Precision::F32)
            .unwrap()
            .remove(&lin.w)
            .unwrap();
        for (name, flags) in [
            ("bias", fl::BIAS),
            ("bias+gelu", fl::BIAS | fl::GELU),
            ("bias+residual", fl::BIAS | fl::RESIDUAL),
        ] {
            let residual = flags & fl::RESIDUAL != 0;
            let mut want = if residual {
                base.clone()
            } else {
                vec![0.0; rows * out]
            };
            ops::linear(&params, &wt, lin, &xn, &mut want, rows, residual, None);
            if flags & fl::GELU != 0 {
                ops::gelu(&mut want);
            }
            let mut got = if residual {
                base.clone()
            } else {
                vec![POISON; rows * out]
            };
            gops::normed_linear(&g, &params, norm, lin, &x, rows, flags, &mut got).unwrap();
            assert_close(
                &format!("norm prologue {name} {rows}x{inp}x{out}"),
                &got,
                &want,
                TOL,
            );
        }
    }
}

/// norm1 → qkv → attention in one dispatch, one workgroup per head and
/// group of windows that fill a 32-row tile: k and v in their columns, the
/// attention output over q. Ragged rows and widths (d not a multiple of
/// 16), one head wider than a 64-column tile, windows longer than a 32-row
/// tile, T = 48 (the longest), and groups of several windows, the last one
/// short (B = 7 of T = 5: 6 + 1; B = 40 of T = 1: 32 + 8).
#[test]
fn gpu_fused_qkv_attention_matches_cpu() {
    let Some(g) = gpu("gpu_fused_qkv_attention_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_fused_qkv_attention_matches_cpu"));
    for &(batch, steps, d, heads) in &[
        (1, 1, 8, 2),
        (3, 10, 16, 2),
        (2, 13, 24, 3),
        (1, 48, 8, 1),
        (2, 40, 72, 2),
        (7, 5, 16, 2),
        (40, 1, 8, 2),
    ] {
        let rows = batch * steps;
        let norm = Norm { w: 0, b: d, dim: d };
        let lin = Linear {
            w: 2 * d,
            b: 2 * d + 3 * d * d,
            out: 3 * d,
            inp: d,
        };
        let params = randn(&mut rng, lin.b + 3 * d, 0.5);
        let h: Vec<f32> = randn(&mut rng, rows * d, 1.5)
            .iter()
            .map(|v| v + 20.0)
            .collect();
        let mut hn = vec![0.0; rows * d];
        ops::layer_norm(&params, norm, &h, &mut hn);
        let wt = ops::packed_weights(&params, &[lin], Precision::F32)
            .unwrap()
            .remove(&lin.w)
            .unwrap();
        let mut want = vec![0.0; rows * 3 * d];
        ops::linear(&params, &wt, lin, &hn, &mut want, rows, false, None);
        let mut att = vec![0.0; rows * d];
        let shape = AttnShape {
            batch,
            steps,
            d,
            heads,
        };
        let mut probs = vec![0.0; shape.probs_len()];
        grad::attention_forward(&want, &mut att, &mut probs, shape);
        for (row, a) in want.chunks_mut(3 * d).zip(att.chunks(d)) {
            row[..d].copy_from_slice(a);
        }
        let mut got = vec![POISON; rows * 3 * d];
        gops::attention(&g, &params, norm, lin, &h, batch, steps, heads, &mut got).unwrap();
        assert_close(
            &format!("qkv+attention B{batch} T{steps} d{d} h{heads}"),
            &got,
            &want,
            TOL,
        );
    }
}

#[test]
fn gpu_attention_rejects_long_windows() {
    let Some(g) = gpu("gpu_attention_rejects_long_windows") else {
        return;
    };
    let d = 8;
    let norm = Norm { w: 0, b: d, dim: d };
    let lin = Linear {
        w: 2 * d,
        b: 2 * d + 3 * d * d,
        out: 3 * d,
        inp: d,
    };
    let params = vec![0.0; lin.b + 3 * d];
    let mut out = vec![0.0; 49 * 3 * d];
    let err =
        gops::attention(&g, &params, norm, lin, &[0.0; 49 * 8], 1, 49, 1, &mut out).unwrap_err();
    assert!(err.to_string().contains("at most 48"), "{err}");
}

/// SPEC §3 step 2 with SPEC §4's level per block: the tokens of `x`.
fn reference_tokens(
    cfg: &forcing::config::Config,
    table: &[f32],
    x: &[f32],
    codes: &[u32],
    cond: &[u32],
    target: u32,
) -> Vec<f32> {
    let (dx, m, e) = (cfg.feature_dim(), cfg.n_modalities(), cfg.level_embed_dim);
    let rows = x.len() / dx;
    let mut want = Vec::with_capacity(rows * cfg.token_dim());
    for r in 0..rows {
        for (mi, span) in cfg.spans().iter().enumerate() {
            want.extend_from_slice(&x[r * dx..][span.clone()]);
            let lvl = match codes[r * m + mi] {
                0 => cond[r * m + mi],
                1 => target,
                _ => cfg.levels as u32,
            } as usize;
            want.extend_from_slice(&table[lvl * e..(lvl + 1) * e]);
        }
    }
    want
}

/// The tokens as the embedding's fc1 gathers them, read through an
/// identity product (exact), then that fc1 itself: D_in = 33 (not a
/// multiple of 16), 37 rows (two row tiles), out = 70 (two column tiles).
#[test]
fn gpu_embed_gathers_the_tokens() {
    let Some(g) = gpu("gpu_embed_gathers_the_tokens") else {
        return;
    };
    let cfg = tiny_config(None);
    let (dx, m, din) = (cfg.feature_dim(), cfg.n_modalities(), cfg.token_dim());
    let k = cfg.levels as u32;
    let table = ops::level_embedding_table(cfg.levels, cfg.level_embed_dim);
    let mut rng = Rng::new(fresh_seed("gpu_embed_gathers_the_tokens"));
    for rows in [7, 37] {
        let x = randn(&mut rng, rows * dx, 1.0);
        let codes: Vec<u32> = (0..rows * m).map(|_| rng.below(3) as u32).collect();
        let cond: Vec<u32> = (0..rows * m)
            .map(|_| rng.below(k as u64 + 1) as u32)
            .collect();
        let target = 637;
        let u = reference_tokens(&cfg, &table, &x, &codes, &cond, target);
        let mut got = vec![POISON; rows * din];
        gops::assemble(&g, &cfg, &table, &x, &codes, &cond, target, &mut got).unwrap();
        assert_eq!(got, u, "tokens of {rows} rows");
        let out = 70;
        let lin = Linear {
            w: 0,
            b: out * din,
            out,
            inp: din,
        };
        let params = randn(&mut rng, lin.b + out, 0.5);
        let wt = ops::packed_weights(&params, &[lin], Precision::F32)
            .unwrap()
            .remove(&lin.w)
            .unwrap();
        let mut want = vec![0.0; rows * out];
        ops::linear(&params, &wt, lin, &u, &mut want, rows, false, None);
        ops::gelu(&mut want);
        let mut got = vec![POISON; rows * out];
        let flags = fl::BIAS | fl::GELU;
        gops::embed(
            &g, &cfg, &params, lin, flags, &table, &x, &codes, &cond, target, &mut got,
        )
        .unwrap();
        assert_close(&format!("embed fc1 of {rows} rows"), &got, &want, TOL);
        assert!(
            gops::assemble(&g, &cfg, &table, &x, &codes, &cond, k + 1, &mut got).is_err(),
            "a level above K is refused"
        );
    }
}

#[test]
fn gpu_ddim_step_matches_reference() {
    let Some(g) = gpu("gpu_ddim_step_matches_reference") else {
        return;
    };
    let s = Schedule::cosine(1000);
    let mut rng = Rng::new(fresh_seed("gpu_ddim_step_matches_reference"));
    for prediction in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ] {
        let cfg = tiny_config(Some(prediction));
        let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
        let rows = 6;
        let n = rows * dx;
        for &(from, to, eta, clip) in &[
            (1000, 995, 0.0, Some(5.0)),
            (400, 200, 1.0, None),
            (5, 0, 0.5, Some(1.0)),
        ] {
            let mut st = StepCoeffs::ddim(&s, from, to, eta, 0.0);
            st.z_off = 3;
            let codes: Vec<u32> = (0..rows * m).map(|_| rng.below(3) as u32).collect();
            let cur = randn(&mut rng, n, 1.0);
            let o = randn(&mut rng, n, 1.0);
            let z = randn(&mut rng, n + 3, 1.0);
            let here = LevelCoeffs::new(s.abar[from]);
            let mut want = cur.clone();
            for i in 0..n {
                let mi = cfg
                    .spans()
                    .iter()
                    .position(|sp| sp.contains(&(i % dx)))
                    .unwrap();
                if codes[(i / dx) * m + mi] != 1 {
                    continue;
                }
                let mut x0 = x0_hat(prediction, here, cur[i], o[i]);
                if let Some(c) = clip {
                    x0 = x0.clamp(-c, c);
                }
                let eps = eps_hat(prediction, here, cur[i], o[i]);
                want[i] = st.c_x0 * x0
                    + st.c_eps * eps
                    + if st.sigma > 0.0 {
                        st.sigma * z[3 + i]
                    } else {
                        0.0
                    };
            }
            let mut got = cur.clone();
            gops::ddim(&g, &cfg, st, clip, &codes, &o, &z, &mut got).unwrap();
            assert_close(
                &format!("ddim {prediction:?} {from}->{to} eta {eta}"),
                &got,
                &want,
                TOL,
            );
        }
    }
}

/// The level of entry (t, m) of corruption job `w` and its source batch
/// element, for `shape` = (B, T, M) and a model of `top` = K levels.
fn job_level(
    scoring: Scoring,
    w: usize,
    (t, mi): (usize, usize),
    (batch, steps, m): (usize, usize, usize),
    levels: &[(u32, f32)],
    top: u32,
) -> (u32, usize) {
    let tm = steps * m;
    if scoring == Scoring::Global {
        return (levels[w / batch].0, w % batch);
    }
    let (l, b, e) = (w / (batch * tm), (w / tm) % batch, w % tm);
    let level = if e == t * m + mi {
        levels[l].0
    } else if scoring == Scoring::Isolated && e / m == t {
        top
    } else {
        0
    };
    (level, b)
}

#[test]
fn gpu_noise_matches_reference() {
    let Some(g) = gpu("gpu_noise_matches_reference") else {
        return;
    };
    let cfg = tiny_config(None);
    let s = Schedule::cosine(cfg.levels);
    let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
    let (batch, steps) = (2, 3);
    let levels = [(2u32, 0.0f32), (500, 0.0), (1000, 0.0)];
    let mut rng = Rng::new(fresh_seed("gpu_noise_matches_reference"));
    let x0 = randn(&mut rng, batch * steps * dx, 1.0);
    let eps = randn(&mut rng, batch * steps * dx, 1.0);
    for scoring in [Scoring::Sweep, Scoring::Global, Scoring::Isolated] {
        let sweep = scoring != Scoring::Global;
        let jobs = if sweep {
            batch * levels.len() * steps * m
        } else {
            batch * levels.len()
        };
        // A chunk that starts mid-way and runs past the last job.
        let (job0, windows) = if sweep { (jobs - 20, 25) } else { (0, jobs) };
        let spec = gops::Jobs {
            windows,
            batch,
            scoring,
            job0,
            jobs,
        };
        let mut want = vec![0.0; windows * steps * dx];
        let mut want_lv = vec![0u32; windows * steps * m];
        for w in 0..windows {
            for t in 0..steps {
                for (mi, span) in cfg.spans().iter().enumerate() {
                    let job = job0 + w;
                    // Padding windows past the last job copy the last job's clean window.
                    let (lvl, b) = if job < jobs {
                        job_level(
                            scoring,
                            job,
                            (t, mi),
                            (batch, steps, m),
                            &levels,
                            cfg.levels as u32,
                        )
                    } else {
                        (0, batch - 1)
                    };
                    want_lv[(w * steps + t) * m + mi] = lvl;
                    let c = LevelCoeffs::new(s.abar[lvl as usize]);
                    for j in span.clone() {
                        let src = (b * steps + t) * dx + j;
                        want[(w * steps + t) * dx + j] = if lvl == 0 {
                            x0[src]
                        } else {
                            c.sqrt_a * x0[src] + c.sqrt_1ma * eps[src]
                        };
                    }
                }
            }
        }
        let mut got = vec![POISON; want.len()];
        let mut got_lv = vec![u32::MAX; want_lv.len()];
        gops::noise(
            &g,
            &cfg,
            &s.abar,
            steps,
            spec,
            &levels,
            &x0,
            &eps,
            &mut got,
            &mut got_lv,
        )
        .unwrap();
        assert_eq!(got_lv, want_lv, "level matrix, {scoring:?}");
        assert_close(&format!("noise {scoring:?}"), &got, &want, TOL);
    }
}

#[test]
fn gpu_kl_and_accumulate_match_reference() {
    let Some(g) = gpu("gpu_kl_and_accumulate_match_reference") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_kl_and_accumulate_match_reference"));
    for prediction in [
        Prediction::Epsilon,
        Prediction::VPrediction,
        Prediction::Sample,
    ] {
        let cfg = tiny_config(Some(prediction));
        let s = Schedule::cosine(cfg.levels);
        let (dx, m) = (cfg.feature_dim(), cfg.n_modalities());
        let (batch, steps) = (2, 3);
        let levels = [(2u32, 0.7f32), (300, 1.3)];
        let nl = levels.len();
        let eps = randn(&mut rng, batch * steps * dx, 1.0);
        for scoring in [Scoring::Sweep, Scoring::Global, Scoring::Isolated] {
            let sweep = scoring != Scoring::Global;
            let jobs = if sweep {
                batch * nl * steps * m
            } else {
                batch * nl
            };
            let windows = jobs;
            let xn = randn(&mut rng, windows * steps * dx, 1.0);
            let o = randn(&mut rng, windows * steps * dx, 1.0);
            let tm = steps * m;
            let mut want = vec![0.0f32; nl * batch * tm];
            for w in 0..windows {
                let entries: Vec<usize> = if sweep {
                    vec![w % tm]
                } else {
                    (0..tm).collect()
                };
                for e in entries {
                    let slot = if sweep { w } else { w * tm + e };
                    let (l, b) = (slot / (batch * tm), (slot / tm) % batch);
                    let (t, mi) = (e / m, e % m);
                    let c = LevelCoeffs::new(s.abar[levels[l].0 as usize]);
                    let span = cfg.span(mi);
                    let mut err = 0.0f64;
                    for j in span.clone() {
                        let at = (w * steps + t) * dx + j;
                        let d = (eps[(b * steps + t) * dx + j]
                            - eps_hat(prediction, c, xn[at], o[at]))
                            as f64;
                        err += d * d;
                    }
                    want[slot] = (levels[l].1 as f64 * err / span.len() as f64) as f32;
                }
            }
            let spec = gops::Jobs {
                windows,
                batch,
                scoring,
                job0: 0,
                jobs,
            };
            let mut got = vec![POISON; want.len()];
            gops::kl(
                &g, &cfg, &s.abar, steps, spec, &levels, &xn, &o, &eps, &mut got,
            )
            .unwrap();
            assert_close(&format!("kl {prediction:?} {scoring:?}"), &got, &want, TOL);
            let start = randn(&mut rng, batch * tm, 1.0);
            let mut acc = start.clone();
            gops::accumulate(&g, &cfg, steps, batch, nl, &want, &mut acc).unwrap();
            let want_acc: Vec<f32> = (0..batch * tm)
                .map(|i| start[i] + (0..nl).map(|l| want[l * batch * tm + i]).sum::<f32>())
                .collect();
            assert_close("accumulate", &acc, &want_acc, TOL);
        }
    }
}

#[test]
fn gpu_pointnet_matches_cpu() {
    let Some(g) = gpu("gpu_pointnet_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_pointnet_matches_cpu"));
    for (mlp, head) in [
        (vec![16usize], vec![8usize]),
        (vec![12, 20, 33], vec![17, 9]),
    ] {
        let enc = PointNetEncoder::init(&mlp, &head, rng.next_u64()).unwrap();
        let (clouds, points) = (3, 50);
        let pts = randn(&mut rng, clouds * points * 3, 1.0);
        let want = enc.encode(&pts, clouds, points).unwrap();
        let mut gpn = GpuPointNet::new(&enc, g.clone()).unwrap();
        let got = gpn.encode(&pts, clouds, points).unwrap();
        assert_close(&format!("pointnet {mlp:?} {head:?}"), &got, &want, TOL);
        // The same shape again reuses its buffers.
        let pts2 = randn(&mut rng, clouds * points * 3, 1.0);
        assert_close(
            "pointnet again",
            &gpn.encode(&pts2, clouds, points).unwrap(),
            &enc.encode(&pts2, clouds, points).unwrap(),
            TOL,
        );
        assert!(
            gpn.encode(&pts[..10], clouds, points).is_err(),
            "a short input is an error"
        );
    }
}

#[test]
fn gpu_image_encoder_matches_cpu() {
    use forcing::gpu::GpuImageEncoder;
    use forcing::tokenizer::{ImageTokenizer, ImageTokenizerConfig};
    let Some(g) = gpu("gpu_image_encoder_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_image_encoder_matches_cpu"));
    // Ragged widths (not multiples of the matmul tiles), both channel counts.
    for cfg in [
        ImageTokenizerConfig {
            embed: 5,
            hidden: 19,
            z: 7,
            ..ImageTokenizerConfig::for_frame(3, 8, 12)
        },
        ImageTokenizerConfig {
            patch: 3,
            embed: 9,
            hidden: 33,
            z: 6,
            ..ImageTokenizerConfig::for_frame(1, 9, 6)
        },
    ] {
        let mut tok = ImageTokenizer::init(cfg.clone(), rng.next_u64()).unwrap();
        for v in &mut tok.params {
            *v = (rng.normal() * 0.3) as f32;
        }
        tok.norm
            .mean
            .iter_mut()
            .for_each(|m| *m = rng.uniform() as f32);
        tok.norm
            .std
            .iter_mut()
            .for_each(|s| *s = 0.2 + rng.uniform() as f32);
        let mut gpu_enc = GpuImageEncoder::new(&tok, g.clone()).unwrap();
        for frames in [3usize, 3, 1] {
            let x: Vec<f32> = (0..frames * cfg.frame_dim())
                .map(|_| rng.uniform() as f32)
                .collect();
            let want = tok.encode(&x, frames).unwrap();
            let got = gpu_enc.encode(&x, frames).unwrap();
            assert_close(
                &format!("image encoder {cfg:?}, {frames} frames"),
                &got,
                &want,
                TOL,
            );
        }
        assert!(
            gpu_enc.encode(&[0.5; 7], 1).is_err(),
            "a short frame is an error"
        );
    }
}
