//! The base view of a model that hides some modalities (SPEC §8): what an
//! FDP base and a trainer with `hide` see of a window.

use crate::config::Config;
use crate::ensure;
use crate::error::Result;

/// Per modality of `cfg`, whether it is in `names`. Refuses an unknown or
/// repeated name, an empty list and a list that hides every modality (the
/// base would see nothing).
pub fn hidden_mask(cfg: &Config, names: &[String]) -> Result<Vec<bool>> {
    ensure!(!names.is_empty(), "no hidden modality given");
    let mut mask = vec![false; cfg.n_modalities()];
    for name in names {
        let m = cfg.modality_index(name)?;
        ensure!(!mask[m], "hidden modality '{name}' is listed twice");
        mask[m] = true;
    }
    ensure!(
        mask.iter().any(|&h| !h),
        "every modality is hidden; the base must see at least one"
    );
    Ok(mask)
}

/// The base view (SPEC §8): `x` and `levels` with every hidden modality's
/// features set to 0 and its level set to K, into `xb`, `lb`.
pub fn base_view(
    cfg: &Config,
    hidden: &[bool],
    x: &[f32],
    levels: &[u32],
    xb: &mut [f32],
    lb: &mut [u32],
) {
    xb.copy_from_slice(x);
    lb.copy_from_slice(levels);
    apply_base_view(cfg, hidden, xb, lb);
}

/// `base_view` in place over `x: [.., D]` and `levels: [.., M]`.
pub fn apply_base_view(cfg: &Config, hidden: &[bool], x: &mut [f32], levels: &mut [u32]) {
    let (dx, m_count, k) = (cfg.feature_dim(), cfg.n_modalities(), cfg.levels as u32);
    let spans = cfg.spans();
    for (xr, lr) in x.chunks_exact_mut(dx).zip(levels.chunks_exact_mut(m_count)) {
        for ((span, l), &h) in spans.iter().zip(lr.iter_mut()).zip(hidden) {
            if h {
                xr[span.clone()].fill(0.0);
                *l = k;
            }
        }
    }
}
