//! The CPU matmul (register-tiled AVX-512 and AVX2 kernels on packed
//! weights, faer on row-major ones) against a naive f64 product, on edge
//! shapes and outputs poisoned with a known prefill that must be accumulated
//! onto, for every instruction set this CPU can run.

mod common;

use common::*;
use forcing::cpu::gemm::{gemm_add, runs_bf16, Packed};
use forcing::cpu::simd::{runs, Isa};
use forcing::rng::Rng;

/// `prefill + x · Wᵀ` in f64, for `w` as a checkpoint stores it (`[out, inp]`).
fn naive(x: &[f32], w: &[f32], prefill: &[f32], inp: usize, out: usize) -> Vec<f64> {
    (0..prefill.len())
        .map(|i| {
            let (r, c) = (i / out, i % out);
            prefill[i] as f64
                + (0..inp)
                    .map(|k| x[r * inp + k] as f64 * w[c * inp + k] as f64)
                    .sum::<f64>()
        })
        .collect()
}

/// `gemm_add` on `packed` against `want`, alone and with the team (which
/// must not change a bit).
fn check(
    label: &str,
    packed: &Packed,
    x: &[f32],
    prefill: &[f32],
    want: &[f64],
    rows: usize,
    team: Option<&forcing::cpu::team::Team>,
) {
    check_within(label, 1e-6, packed, x, prefill, want, rows, team)
}

/// `check` within relative error `tol`.
#[allow(clippy::too_many_arguments)]
fn check_within(
    label: &str,
    tol: f64,
    packed: &Packed,
    x: &[f32],
    prefill: &[f32],
    want: &[f64],
    rows: usize,
    team: Option<&forcing::cpu::team::Team>,
) {
    let mut y = prefill.to_vec();
    gemm_add(x, packed, &mut y, rows, None);
    let e = rel_err64(&y, want);
    assert!(e < tol, "{label}: rel err {e}");
    let mut y2 = prefill.to_vec();
    gemm_add(x, packed, &mut y2, rows, team);
    assert_eq!(y, y2, "{label}: the team changed the result");
}

#[test]
fn gemm_add_matches_naive_f64_on_edge_shapes() {
    let mut rng = Rng::new(fresh_seed("gemm"));
    let team = forcing::cpu::team::Team::new();
    let shapes = [
        (1, 1, 1),
        (1, 7, 17),
        (5, 3, 63),
        (6, 16, 64),
        (7, 33, 65),
        (6, 16, 9),
        (8, 5, 8),
        (11, 17, 23),
        (12, 40, 16),
        (10, 128, 149),
        (13, 9, 130),
        (48, 20, 31),
        (49, 20, 31),
        (120, 64, 200),
        (128, 20, 31),
        (129, 20, 31),
        (301, 37, 97),
    ];
    for &(rows, inp, out) in &shapes {
        let x = rng.normals(rows * inp);
        // As a checkpoint stores it: [out, inp].
        let w = rng.normals(out * inp);
        let prefill = rng.normals(rows * out);
        let want = naive(&x, &w, &prefill, inp, out);
        // Every kernel this CPU can run, not only the one it picks.
        for on in [Isa::Avx512, Isa::Avx2, Isa::Scalar]
            .into_iter()
            .filter(|&on| runs(on))
        {
            let label = format!("{on:?} {rows}x{inp}x{out}");
            let packed = Packed::new(on, &w, inp, out);
            check(&label, &packed, &x, &prefill, &want, rows, team.as_ref());
        }
    }
}

/// f16 weights: the AVX2 kernel on f16 panels, and faer on the rows they
/// unpack to, against a naive f64 product of the same weights rounded to
/// f16 here, independently of the F16C instructions the packing uses.
#[test]
fn f16_weights_match_naive_f64_on_rounded_weights() {
    if !runs(Isa::Avx2) {
        eprintln!("notice: no AVX2/F16C on this CPU; f16 weights are refused here");
        let w = vec![0.5f32; 6];
        assert!(Packed::new_f16(&w, 2, 3).is_err());
        return;
    }
    let mut rng = Rng::new(fresh_seed("gemm f16"));
    let team = forcing::cpu::team::Team::new();
    for &(rows, inp, out) in &[
        (1, 1, 1),
        (1, 7, 17),
        (10, 128, 149),
        (12, 40, 16),
        (49, 20, 31),
        (128, 9, 33),
        (129, 9, 33),
    ] {
        let x = rng.normals(rows * inp);
        // Some weights in f16's subnormal range, where its grid is fixed.
        let w: Vec<f32> = rng
            .normals(out * inp)
            .into_iter()
            .enumerate()
            .map(|(i, v)| if i % 7 == 0 { v * 1e-6 } else { v })
            .collect();
        let prefill = rng.normals(rows * out);
        let rounded: Vec<f32> = w.iter().map(|&v| to_f16_and_back(v)).collect();
        let want = naive(&x, &rounded, &prefill, inp, out);
        let packed = Packed::new_f16(&w, inp, out).unwrap();
        let label = format!("f16 {rows}x{inp}x{out}");
        check(&label, &packed, &x, &prefill, &want, rows, team.as_ref());
    }
    let err = Packed::new_f16(&[1.0, 7e4], 2, 1)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("outside f16's range"), "{err}");
    let err = Packed::new_f16(&[f32::NAN, 1.0], 2, 1)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("a weight is NaN"), "{err}");
}

/// bf16 weights: the AVX-512 BF16 kernel, on short and tall products, odd
/// depths (the last k paired with a zero) and ragged right edges, against a
/// naive f64 product of the input and the weights both rounded to bf16 here
/// by the `half` crate. Products of two bf16 values are exact in f32, so
/// only the f32 accumulation separates the two.
#[test]
fn bf16_weights_and_inputs_match_naive_f64_on_rounded_values() {
    if !runs_bf16() {
        eprintln!("notice: no AVX-512 BF16 on this CPU; bf16 weights are refused here");
        let err = Packed::new_bf16(&[0.5f32; 6], 2, 3)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("AVX-512 BF16"), "{err}");
        return;
    }
    let mut rng = Rng::new(fresh_seed("gemm bf16"));
    let team = forcing::cpu::team::Team::new();
    for &(rows, inp, out) in &[
        (1, 1, 1),
        (1, 7, 17),
        (3, 2, 33),
        (10, 128, 149),
        (12, 31, 16),
        (13, 9, 130),
        (49, 20, 31),
        (128, 64, 65),
        (129, 9, 33),
        (300, 33, 97),
    ] {
        // Scales from 1e-3 to 1e3, where bf16 keeps 8 bits whatever the
        // exponent.
        let scaled = |rng: &mut Rng, n: usize| -> Vec<f32> {
            rng.normals(n)
                .into_iter()
                .enumerate()
                .map(|(i, v)| v * 10f32.powi((i % 7) as i32 - 3))
                .collect()
        };
        let x = scaled(&mut rng, rows * inp);
        let w = scaled(&mut rng, out * inp);
        let prefill = rng.normals(rows * out);
        let round = |v: &[f32]| v.iter().map(|&v| to_bf16_and_back(v)).collect::<Vec<_>>();
        let want = naive(&round(&x), &round(&w), &prefill, inp, out);
        let packed = Packed::new_bf16(&w, inp, out).unwrap();
        let label = format!("bf16 {rows}x{inp}x{out}");
        check_within(
            &label,
            1e-5,
            &packed,
            &x,
            &prefill,
            &want,
            rows,
            team.as_ref(),
        );
        // And the rounding is real: from 7 terms per output on, the product
        // of the unrounded values is ten times further off.
        if inp >= 7 {
            let mut y = prefill.clone();
            gemm_add(&x, &packed, &mut y, rows, None);
            let (rounded, exact) = (
                rel_err64(&y, &want),
                rel_err64(&y, &naive(&x, &w, &prefill, inp, out)),
            );
            assert!(
                exact > 10.0 * rounded && exact < 2e-2,
                "{label}: rel err {exact} against the f32 values, {rounded} against the rounded"
            );
        }
    }
}
