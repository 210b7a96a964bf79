//! Every kernel against its CPU reference: fresh random inputs each run
//! (seed printed; `FORCING_TEST_SEED` replays), outputs
//! poisoned with NaN before the run (an unwritten value fails), relative
//! error below 1e-4. Shapes are tiny and ragged (not multiples of the tile
//! sizes) so the bounds checks are exercised.

mod gpu_common;

use forcing::config::Prediction;
use forcing::cpu::pointnet::PointNetEncoder;
use forcing::cpu::{ops, Precision};
use forcing::gpu::{epilogue as ep, ops as gops, GpuPointNet, StepCoeffs};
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
            ("bias", ep::BIAS, false),
            ("bias+gelu", ep::BIAS | ep::GELU, false),
            ("bias+relu", ep::BIAS | ep::RELU, false),
            ("bias+pos", ep::BIAS | ep::POS, false),
            ("bias+residual", ep::BIAS | ep::RESIDUAL, true),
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
            if flags & ep::GELU != 0 {
                ops::gelu(&mut want);
            }
            if flags & ep::RELU != 0 {
                want.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            if flags & ep::POS != 0 {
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
            ep::BIAS | ep::GELU,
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

#[test]
fn gpu_layernorm_matches_cpu() {
    let Some(g) = gpu("gpu_layernorm_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_layernorm_matches_cpu"));
    for &(rows, dim) in &[(3, 16), (7, 100), (2, 257)] {
        let norm = Norm { w: 0, b: dim, dim };
        let params = randn(&mut rng, 2 * dim, 1.0);
        // A large mean: the two-pass variance must not cancel.
        let x: Vec<f32> = randn(&mut rng, rows * dim, 2.0)
            .iter()
            .map(|v| v + 30.0)
            .collect();
        let mut want = vec![0.0; rows * dim];
        ops::layer_norm(&params, norm, &x, &mut want);
        let mut got = vec![POISON; rows * dim];
        gops::layer_norm(&g, &params, norm, &x, &mut got).unwrap();
        assert_close(&format!("layernorm {rows}x{dim}"), &got, &want, TOL);
    }
}

#[test]
fn gpu_attention_matches_cpu() {
    let Some(g) = gpu("gpu_attention_matches_cpu") else {
        return;
    };
    let mut rng = Rng::new(fresh_seed("gpu_attention_matches_cpu"));
    for &(batch, steps, d, heads) in &[(1, 1, 8, 2), (3, 10, 16, 2), (2, 13, 24, 3), (1, 48, 8, 1)]
    {
        let qkv = randn(&mut rng, batch * steps * 3 * d, 1.5);
        let mut want = vec![0.0; batch * steps * d];
        let mut scratch = vec![0.0; batch * steps * steps];
        ops::attention(&qkv, &mut want, batch, steps, d, heads, &mut scratch);
        let mut got = vec![POISON; batch * steps * d];
        gops::attention(&g, &qkv, batch, steps, d, heads, &mut got).unwrap();
        assert_close(
            &format!("attention B{batch} T{steps} d{d} h{heads}"),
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
    let mut out = vec![0.0; 49 * 8];
    let err = gops::attention(&g, &vec![0.0; 49 * 24], 1, 49, 8, 1, &mut out).unwrap_err();
    assert!(err.to_string().contains("at most 48"), "{err}");
}

#[test]
fn gpu_assemble_matches_reference() {
    let Some(g) = gpu("gpu_assemble_matches_reference") else {
        return;
    };
    let cfg = tiny_config(None);
    let (dx, m, e, din) = (
        cfg.feature_dim(),
        cfg.n_modalities(),
        cfg.level_embed_dim,
        cfg.token_dim(),
    );
    let k = cfg.levels as u32;
    let table = ops::level_embedding_table(cfg.levels, e);
    let mut rng = Rng::new(fresh_seed("gpu_assemble_matches_reference"));
    let rows = 7;
    let x = randn(&mut rng, rows * dx, 1.0);
    let codes: Vec<u32> = (0..rows * m).map(|_| rng.below(3) as u32).collect();
    let cond: Vec<u32> = (0..rows * m)
        .map(|_| rng.below(k as u64 + 1) as u32)
        .collect();
    let target = 637;
    // Reference: SPEC §3 step 2 with SPEC §4's level per block.
    let mut want = Vec::with_capacity(rows * din);
    for r in 0..rows {
        for (mi, span) in cfg.spans().iter().enumerate() {
            want.extend_from_slice(&x[r * dx..][span.clone()]);
            let lvl = match codes[r * m + mi] {
                0 => cond[r * m + mi],
                1 => target,
                _ => k,
            } as usize;
            want.extend_from_slice(&table[lvl * e..(lvl + 1) * e]);
        }
    }
    let mut got = vec![POISON; rows * din];
    gops::assemble(&g, &cfg, &table, &x, &codes, &cond, target, &mut got).unwrap();
    assert_close("assemble", &got, &want, TOL);
    assert!(
        gops::assemble(&g, &cfg, &table, &x, &codes, &cond, k + 1, &mut got).is_err(),
        "a level above K is refused"
    );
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
/// element, for `shape` = (B, T, M).
fn job_level(
    sweep: bool,
    w: usize,
    (t, mi): (usize, usize),
    (batch, steps, m): (usize, usize, usize),
    levels: &[(u32, f32)],
) -> (u32, usize) {
    let tm = steps * m;
    if sweep {
        let (l, b, e) = (w / (batch * tm), (w / tm) % batch, w % tm);
        (if e == t * m + mi { levels[l].0 } else { 0 }, b)
    } else {
        (levels[w / batch].0, w % batch)
    }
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
    for sweep in [true, false] {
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
            sweep,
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
                        job_level(sweep, job, (t, mi), (batch, steps, m), &levels)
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
        assert_eq!(got_lv, want_lv, "level matrix, sweep {sweep}");
        assert_close(&format!("noise sweep {sweep}"), &got, &want, TOL);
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
        for sweep in [true, false] {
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
                sweep,
                job0: 0,
                jobs,
            };
            let mut got = vec![POISON; want.len()];
            gops::kl(
                &g, &cfg, &s.abar, steps, spec, &levels, &xn, &o, &eps, &mut got,
            )
            .unwrap();
            assert_close(
                &format!("kl {prediction:?} sweep {sweep}"),
                &got,
                &want,
                TOL,
            );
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
