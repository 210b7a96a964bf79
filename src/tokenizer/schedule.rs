//! The decoder's own noise schedule (SPEC §5, Luo & Hu 2021): linear betas
//! from 1e-4 to 0.05 over 200 steps, standard DDPM indexing `t = 1 … 200`
//! (index 0 is the clean cloud: beta 0, abar 1). Computed in f64.

/// Number of diffusion steps of the decoder.
pub const STEPS: usize = 200;
pub const BETA_1: f64 = 1e-4;
pub const BETA_T: f64 = 0.05;

#[derive(Clone, Debug, PartialEq)]
pub struct PointSchedule {
    beta: Vec<f64>,
    abar: Vec<f64>,
}

impl Default for PointSchedule {
    fn default() -> Self {
        Self::new()
    }
}

impl PointSchedule {
    pub fn new() -> PointSchedule {
        let mut beta = vec![0.0; STEPS + 1];
        let mut abar = vec![1.0; STEPS + 1];
        for t in 1..=STEPS {
            // torch.linspace(beta_1, beta_T, 200)[t − 1].
            beta[t] = BETA_1 + (BETA_T - BETA_1) * (t - 1) as f64 / (STEPS - 1) as f64;
            abar[t] = abar[t - 1] * (1.0 - beta[t]);
        }
        PointSchedule { beta, abar }
    }

    /// `beta_t`, `t ∈ 0..=200`.
    pub fn beta(&self, t: usize) -> f64 {
        self.beta[t]
    }

    /// `alpha_t = 1 − beta_t`.
    pub fn alpha(&self, t: usize) -> f64 {
        1.0 - self.beta[t]
    }

    /// `abar_t = Π_{s ≤ t} alpha_s`.
    pub fn abar(&self, t: usize) -> f64 {
        self.abar[t]
    }
}
