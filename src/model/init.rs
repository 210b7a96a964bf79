//! Random weights as a freshly built PyTorch twin has them: every Linear
//! weight and bias uniform in ±1/sqrt(fan_in) (nn.Linear's default),
//! LayerNorm weight 1 and bias 0, the positional embedding normal with
//! std 0.02, and every other tensor zero. Drawn from the documented RNG
//! (`rng.rs`) tensor by tensor in file order, so one seed gives one file.

use super::{Linear, Norm, TensorSlot};
use crate::rng::Rng;

/// The tensors of one flat buffer and the roles that decide their values.
pub(crate) struct Roles<'a> {
    /// Every tensor in file order; the buffer holds `len` values.
    pub tensors: &'a [TensorSlot],
    pub len: usize,
    /// The linears drawn uniform (a linear left out stays zero).
    pub linears: &'a [Linear],
    pub norms: &'a [Norm],
    /// The offset of the positional embedding.
    pub pos: usize,
}

/// The initial parameters for `roles` from `seed`.
pub(crate) fn init_params(roles: &Roles<'_>, seed: u64) -> Vec<f32> {
    let mut params = vec![0.0f32; roles.len];
    let mut rng = Rng::new(seed);
    let fan_in: std::collections::HashMap<usize, usize> = roles
        .linears
        .iter()
        .flat_map(|l| [(l.w, l.inp), (l.b, l.inp)])
        .collect();
    let norm_weights: Vec<usize> = roles.norms.iter().map(|n| n.w).collect();
    for slot in roles.tensors {
        let dst = &mut params[slot.range()];
        if let Some(&inp) = fan_in.get(&slot.offset) {
            let bound = 1.0 / (inp as f64).sqrt();
            for v in dst {
                *v = ((2.0 * rng.uniform() - 1.0) * bound) as f32;
            }
        } else if slot.offset == roles.pos {
            for v in dst {
                *v = (0.02 * rng.normal()) as f32;
            }
        } else if norm_weights.contains(&slot.offset) {
            dst.fill(1.0);
        } else {
            dst.fill(0.0);
        }
    }
    params
}
