//! Lookup tables of a config that the kernels read, uploaded once per model
//! (and by the single-kernel entry points of `ops`).

use crate::config::Config;

/// The modality of every feature of x (`matmul.wgsl` `ddim`, `noise.wgsl`).
pub(crate) fn feature_modality(cfg: &Config) -> Vec<u32> {
    cfg.spans()
        .iter()
        .enumerate()
        .flat_map(|(m, s)| s.clone().map(move |_| m as u32))
        .collect()
}

/// (feature offset, d_m) per modality (`kl.wgsl`).
pub(crate) fn span_table(cfg: &Config) -> Vec<[u32; 2]> {
    cfg.spans()
        .iter()
        .map(|s| [s.start as u32, s.len() as u32])
        .collect()
}
