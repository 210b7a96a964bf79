//! Token assembly (SPEC §3.1–2) and its backward: `u_t = concat_m [x_{t,m},
//! emb(L_{t,m})]`, or the fused token of SPEC §9 when the model has a fusion
//! front-end.

use super::fusion::{self, Cache};
use super::grad::{fusion_backward, fusion_forward};
use crate::config::Config;
use crate::model::FusionSlots;

/// The tokens `u: [B·T, D_in]` of `x: [B, T, D]` at `levels: [B, T, M]`
/// (levels already checked to be ≤ K), with `table: [K+1, E]` the level
/// embeddings. With `fused` (the front-end's tensors in `p` and its cache)
/// the front-end runs and fills the cache for its backward.
pub fn assemble(
    p: &[f32],
    fused: Option<(&FusionSlots, &mut Cache)>,
    c: &Config,
    table: &[f32],
    x: &[f32],
    levels: &[u32],
    u: &mut [f32],
) {
    match fused {
        Some((slots, cache)) => fusion::forward(p, slots, c, table, x, levels, cache, u),
        None => fusion_forward(table, c.level_embed_dim, &c.spans(), x, levels, u),
    }
}

/// Backward of `assemble` for the token gradient `du`: with `fused` the
/// front-end's parameter gradients are accumulated into `grads`; with `dx`
/// the input gradient `[B, T, D]` is added to it.
pub fn assemble_backward(
    p: &[f32],
    fused: Option<(&FusionSlots, &Cache)>,
    c: &Config,
    du: &[f32],
    grads: &mut [f32],
    dx: Option<&mut [f32]>,
) {
    match (fused, dx) {
        (Some((slots, cache)), dx) => fusion::backward(p, slots, c, cache, du, grads, dx),
        (None, Some(dx)) => fusion_backward(c.level_embed_dim, &c.spans(), du, dx),
        // The plain token has no parameters.
        (None, None) => {}
    }
}
