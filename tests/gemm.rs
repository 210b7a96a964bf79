//! The CPU matmul (register-tiled AVX-512 and AVX2 kernels for short
//! products, faer otherwise) against a naive f64 product, on edge shapes and
//! outputs poisoned with a known prefill that must be accumulated onto, on
//! every instruction set this CPU can run.

mod common;

use common::*;
use forcing::cpu::gemm::{gemm_add, gemm_add_on};
use forcing::cpu::simd::{runs, Isa};
use forcing::rng::Rng;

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
    ];
    for &(rows, inp, out) in &shapes {
        let x = rng.normals(rows * inp);
        let wt = rng.normals(inp * out);
        let prefill = rng.normals(rows * out);
        let mut y = prefill.clone();
        gemm_add(&x, &wt, &mut y, rows, inp, out, None);
        let mut y2 = prefill.clone();
        gemm_add(&x, &wt, &mut y2, rows, inp, out, team.as_ref());
        assert_eq!(y, y2, "{rows}x{inp}x{out}: the team changed the result");
        let want: Vec<f64> = (0..rows * out)
            .map(|i| {
                let (r, c) = (i / out, i % out);
                prefill[i] as f64
                    + (0..inp)
                        .map(|k| x[r * inp + k] as f64 * wt[k * out + c] as f64)
                        .sum::<f64>()
            })
            .collect();
        let e = rel_err64(&y, &want);
        assert!(e < 1e-6, "{rows}x{inp}x{out}: rel err {e}");
        // Every kernel this CPU can run, not only the one it picks.
        for on in [Isa::Avx512, Isa::Avx2, Isa::Scalar]
            .into_iter()
            .filter(|&on| runs(on))
        {
            let mut y = prefill.clone();
            gemm_add_on(on, &x, &wt, &mut y, rows, inp, out, team.as_ref());
            let e = rel_err64(&y, &want);
            assert!(e < 1e-6, "{on:?} {rows}x{inp}x{out}: rel err {e}");
        }
    }
}
