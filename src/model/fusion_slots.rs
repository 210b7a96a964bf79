//! Where the tensors of a config's `fusion` block live in the flat
//! parameter buffer.

use super::Linear;
use crate::config::{Config, Fusion};

/// The `fusion.*` tensors of one model inside its flat buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct FusionSlots {
    pub fusion: Fusion,
    /// `fusion.expert.{m}.{0..3}` per sense, in `senses` order.
    pub experts: Vec<[Linear; 4]>,
    /// `fusion.decoder.{m}.{0..2}` per sense.
    pub decoders: Vec<[Linear; 3]>,
    /// `fusion.proj.{m}`: z → a.
    pub proj: Vec<Linear>,
    /// `fusion.anchor`: d_anchor → a.
    pub anchor: Linear,
}

impl FusionSlots {
    /// Adds the tensors through `linear(name, out, inp)`, which places a
    /// `{name}.weight` and `{name}.bias` pair in the buffer.
    pub fn build(
        fusion: Fusion,
        cfg: &Config,
        prefix: &str,
        linear: &mut dyn FnMut(&str, usize, usize) -> Linear,
    ) -> FusionSlots {
        let (h, z, a) = (fusion.spec.hidden, fusion.spec.latent, fusion.spec.dim);
        let mut experts = Vec::new();
        let mut decoders = Vec::new();
        let mut proj = Vec::new();
        for &m in &fusion.senses {
            let (name, d) = (&cfg.modalities[m].name, cfg.modalities[m].dim);
            let e = |j: usize| format!("{prefix}fusion.expert.{name}.{j}");
            experts.push([
                linear(&e(0), h, d),
                linear(&e(1), h, h),
                linear(&e(2), h, h),
                linear(&e(3), z, h),
            ]);
            let g = |j: usize| format!("{prefix}fusion.decoder.{name}.{j}");
            decoders.push([
                linear(&g(0), h, z),
                linear(&g(1), h, h),
                linear(&g(2), d, h),
            ]);
            proj.push(linear(&format!("{prefix}fusion.proj.{name}"), a, z));
        }
        let da = cfg.modalities[fusion.anchor].dim;
        let anchor = linear(&format!("{prefix}fusion.anchor"), a, da);
        FusionSlots {
            fusion,
            experts,
            decoders,
            proj,
            anchor,
        }
    }

    pub fn linears(&self) -> Vec<Linear> {
        let mut out = Vec::new();
        for ((e, g), p) in self.experts.iter().zip(&self.decoders).zip(&self.proj) {
            out.extend(e);
            out.extend(g);
            out.push(*p);
        }
        out.push(self.anchor);
        out
    }
}
