//! The noise schedule (SPEC §2): squared-cosine ᾱ over levels 0..=K, the
//! cumulative product in f64, stored in f32, and the DDIM "trailing" step levels (SPEC §4).

use crate::ensure;
use crate::error::Result;

#[derive(Clone, Debug)]
pub struct Schedule {
    /// ᾱ(k) for k = 0..=K; abar[0] = 1.
    pub abar: Vec<f32>,
}

impl Schedule {
    /// The squared-cosine schedule of Nichol & Dhariwal as diffusers'
    /// `squaredcos_cap_v2`; level k is diffusers timestep k − 1.
    pub fn cosine(k_levels: usize) -> Schedule {
        let k = k_levels as f64;
        let f = |s: f64| {
            (((s + 0.008) / 1.008) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut abar64 = Vec::with_capacity(k_levels + 1);
        abar64.push(1.0);
        let mut acp = 1.0f64;
        for j in 0..k_levels {
            // β_j is held in f32 and 1 − β_j taken in f32, as diffusers'
            // float32 `betas`/`alphas` tensors hold them; the product runs in
            // f64. This matters at the last level, where β is clipped to
            // 0.999 and f32(0.999) moves 1 − β by 1.3e-5 relative.
            let beta = (1.0 - f((j + 1) as f64 / k) / f(j as f64 / k)).min(0.999) as f32;
            acp *= (1.0 - beta) as f64;
            abar64.push(acp);
        }
        // Everything downstream reads the stored f32 table, as a PyTorch
        // scheduler holding float32 `alphas_cumprod` does.
        let abar = abar64.iter().map(|&a| a as f32).collect();
        Schedule { abar }
    }

    /// K, the highest level.
    pub fn levels(&self) -> usize {
        self.abar.len() - 1
    }

    /// ᾱ(k) as stored (f32, widened).
    pub fn abar(&self, k: usize) -> f64 {
        self.abar[k] as f64
    }

    /// α(k) = ᾱ(k)/ᾱ(k−1), k ≥ 1.
    pub fn alpha(&self, k: usize) -> f64 {
        self.abar(k) / self.abar(k - 1)
    }

    /// β(k) = 1 − α(k), k ≥ 1.
    pub fn beta(&self, k: usize) -> f64 {
        1.0 - self.alpha(k)
    }

    /// The DDPM posterior variance β̃(k) = (1−ᾱ(k−1))/(1−ᾱ(k)) · β(k), k ≥ 1.
    pub fn posterior_variance(&self, k: usize) -> f64 {
        (1.0 - self.abar(k - 1)) / (1.0 - self.abar(k)) * self.beta(k)
    }

    /// DDIM trailing levels `s_j = round(K − j·K/S)`, j = 0..S−1, then 0.
    /// Rounding is half-to-even, as numpy's `round` in diffusers'
    /// `timestep_spacing="trailing"`, so odd S match diffusers too.
    pub fn trailing_steps(&self, steps: usize) -> Result<Vec<usize>> {
        let k = self.levels();
        ensure!(
            steps >= 1 && steps <= k,
            "steps must be between 1 and K = {k}, got {steps}"
        );
        let stride = k as f64 / steps as f64;
        let mut out: Vec<usize> = (0..steps)
            .map(|j| (k as f64 - j as f64 * stride).round_ties_even() as usize)
            .collect();
        out.push(0);
        Ok(out)
    }
}
