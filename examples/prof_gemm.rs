use faer::{Accum, MatMut, MatRef, Par};
use forcing::cpu::gemm::gemm_add;
use forcing::rng::Rng;
fn main() {
    let mut rng = Rng::new(1);
    for &(rows, inp, out) in &[
        (10usize, 128usize, 384usize),
        (10, 128, 512),
        (10, 512, 128),
        (10, 128, 149),
        (600, 128, 512),
        (600, 512, 128),
        (600, 256, 768),
    ] {
        let x = rng.normals(rows * inp);
        let wt = rng.normals(inp * out);
        let mut y = vec![0.0f32; rows * out];
        let mut y2 = vec![0.0f32; rows * out];
        let iters = (2e8 as usize / (rows * inp * out)).max(3);
        let s = std::time::Instant::now();
        for _ in 0..iters {
            gemm_add(&x, &wt, &mut y, rows, inp, out, None);
        }
        let a = s.elapsed().as_secs_f64() / iters as f64;
        let s = std::time::Instant::now();
        for _ in 0..iters {
            let w = MatRef::from_row_major_slice(&wt, inp, out);
            let xm = MatRef::from_row_major_slice(&x, rows, inp);
            let ym = MatMut::from_row_major_slice_mut(&mut y2, rows, out);
            let par = if rows * inp * out >= (1 << 21) {
                Par::rayon(0)
            } else {
                Par::Seq
            };
            faer::linalg::matmul::matmul(ym, Accum::Add, xm, w, 1.0f32, par);
        }
        let b = s.elapsed().as_secs_f64() / iters as f64;
        let e: f32 = y
            .iter()
            .zip(&y2)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        let gf = |t: f64| 2.0 * (rows * inp * out) as f64 / t / 1e9;
        println!(
            "{rows}x{inp}x{out}: custom {:.1} GF/s  faer {:.1} GF/s  maxdiff {e:.2e}",
            gf(a),
            gf(b)
        );
    }
}
