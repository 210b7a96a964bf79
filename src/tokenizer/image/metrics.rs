//! How close a reconstructed or predicted frame is to the real one: mean
//! squared error, PSNR and SSIM, for frames in [0, 1] (peak 1), as the
//! multisensory action paper scores its predicted video frames.

/// Peak signal-to-noise ratio in dB of a mean squared error, for values of
/// peak 1 (frames in [0, 1]); an exact match is capped at 120 dB.
pub fn psnr(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

/// Mean squared error over every value.
pub fn mse(a: &[f32], b: &[f32]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let sum: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    sum / a.len().max(1) as f64
}

/// Side of SSIM's square window: scikit-image's default (`win_size = 7`,
/// uniform weights), which fits frames as small as 7 × 7.
pub const SSIM_WINDOW: usize = 7;

/// Structural similarity (Wang et al. 2004) of two frames `[C, H, W]` in
/// [0, 1]: per channel, the mean over every 7 × 7 window (uniform weights,
/// sample covariances, C1 = 0.01², C2 = 0.03²) of
/// `(2 μa μb + C1)(2 σab + C2) / ((μa² + μb² + C1)(σa² + σb² + C2))`, then
/// the mean over channels. Frames smaller than the window use one window of
/// the whole plane.
pub fn ssim(a: &[f32], b: &[f32], channels: usize, height: usize, width: usize) -> f64 {
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let (wh, ww) = (SSIM_WINDOW.min(height), SSIM_WINDOW.min(width));
    let n = (wh * ww) as f64;
    let plane = height * width;
    let mut total = 0.0;
    for c in 0..channels {
        let (pa, pb) = (
            &a[c * plane..(c + 1) * plane],
            &b[c * plane..(c + 1) * plane],
        );
        let mut sum = 0.0;
        let mut count = 0usize;
        for y0 in 0..=height - wh {
            for x0 in 0..=width - ww {
                let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for y in y0..y0 + wh {
                    for x in x0..x0 + ww {
                        let (u, v) = (pa[y * width + x] as f64, pb[y * width + x] as f64);
                        sa += u;
                        sb += v;
                        saa += u * u;
                        sbb += v * v;
                        sab += u * v;
                    }
                }
                let (ma, mb) = (sa / n, sb / n);
                // Sample (n − 1) covariances, as scikit-image's default.
                let norm = if n > 1.0 { n / (n - 1.0) } else { 1.0 };
                let va = (saa / n - ma * ma) * norm;
                let vb = (sbb / n - mb * mb) * norm;
                let cov = (sab / n - ma * mb) * norm;
                sum += ((2.0 * ma * mb + c1) * (2.0 * cov + c2))
                    / ((ma * ma + mb * mb + c1) * (va + vb + c2));
                count += 1;
            }
        }
        total += sum / count as f64;
    }
    total / channels as f64
}
