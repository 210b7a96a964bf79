//! Where every parameter of the denoiser lives in one flat f32 buffer, in the
//! tensor order and names of SPEC §6. One layout serves the CPU forward, the
//! GPU upload (a single buffer), checkpoints and the optimiser.

use crate::config::Config;

/// A named tensor inside the flat buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSlot {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
}

impl TensorSlot {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// `y = x Wᵀ + b` with `W: [out, inp]` at `w` and `b: [out]` at `b`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Linear {
    pub w: usize,
    pub b: usize,
    pub out: usize,
    pub inp: usize,
}

/// LayerNorm affine parameters of width `dim`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Norm {
    pub w: usize,
    pub b: usize,
    pub dim: usize,
}

/// One pre-norm transformer block.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockSlots {
    pub norm1: Norm,
    pub qkv: Linear,
    pub proj: Linear,
    pub norm2: Norm,
    pub fc1: Linear,
    pub fc2: Linear,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub embed_fc1: Linear,
    pub embed_fc2: Linear,
    /// `embed.pos`, `[max_len, d]`.
    pub pos: usize,
    pub blocks: Vec<BlockSlots>,
    pub head_norm: Norm,
    pub head_out: Linear,
    /// The `fusion.*` tensors when the config has a `fusion` block (SPEC §9).
    pub fusion: Option<super::FusionSlots>,
    /// Every tensor in checkpoint order.
    pub tensors: Vec<TensorSlot>,
    pub len: usize,
}

/// Lays tensors out one after another; shared with other layouts built from
/// the same pieces (the FDP residual trunk).
pub(crate) struct Builder {
    pub(crate) tensors: Vec<TensorSlot>,
    pub(crate) len: usize,
}

impl Builder {
    pub(crate) fn new() -> Builder {
        Builder {
            tensors: Vec::new(),
            len: 0,
        }
    }

    pub(crate) fn push(&mut self, name: String, shape: Vec<usize>) -> usize {
        let offset = self.len;
        self.len += shape.iter().product::<usize>();
        self.tensors.push(TensorSlot {
            name,
            shape,
            offset,
        });
        offset
    }

    pub(crate) fn linear(&mut self, prefix: &str, out: usize, inp: usize) -> Linear {
        let w = self.push(format!("{prefix}.weight"), vec![out, inp]);
        let b = self.push(format!("{prefix}.bias"), vec![out]);
        Linear { w, b, out, inp }
    }

    pub(crate) fn norm(&mut self, prefix: &str, dim: usize) -> Norm {
        let w = self.push(format!("{prefix}.weight"), vec![dim]);
        let b = self.push(format!("{prefix}.bias"), vec![dim]);
        Norm { w, b, dim }
    }

    /// The tensors of one block under `prefix` (`blocks.{i}`).
    pub(crate) fn block(&mut self, prefix: &str, d: usize, hidden: usize) -> BlockSlots {
        BlockSlots {
            norm1: self.norm(&format!("{prefix}.norm1"), d),
            qkv: self.linear(&format!("{prefix}.attn.qkv"), 3 * d, d),
            proj: self.linear(&format!("{prefix}.attn.proj"), d, d),
            norm2: self.norm(&format!("{prefix}.norm2"), d),
            fc1: self.linear(&format!("{prefix}.mlp.fc1"), hidden, d),
            fc2: self.linear(&format!("{prefix}.mlp.fc2"), d, hidden),
        }
    }
}

impl Layout {
    /// The layout of a `denoiser/1` model; `prefix` ("" or e.g. "base.")
    /// goes before every name.
    pub fn denoiser(cfg: &Config) -> Layout {
        Self::with_prefix(cfg, "")
    }

    pub fn with_prefix(cfg: &Config, prefix: &str) -> Layout {
        let d = cfg.d_model;
        let hidden = cfg.mlp_hidden();
        let mut b = Builder::new();
        let embed_fc1 = b.linear(&format!("{prefix}embed.fc1"), d, cfg.token_dim());
        let embed_fc2 = b.linear(&format!("{prefix}embed.fc2"), d, d);
        let pos = b.push(format!("{prefix}embed.pos"), vec![cfg.max_len, d]);
        let blocks = (0..cfg.n_layers)
            .map(|i| b.block(&format!("{prefix}blocks.{i}"), d, hidden))
            .collect();
        let head_norm = b.norm(&format!("{prefix}head.norm"), d);
        let head_out = b.linear(&format!("{prefix}head.out"), cfg.feature_dim(), d);
        // After every other tensor, so a plain model's layout is unchanged.
        let fusion = crate::config::Fusion::resolve(cfg)
            .ok()
            .flatten()
            .map(|f| super::FusionSlots::build(f, cfg, prefix, &mut |n, o, i| b.linear(n, o, i)));
        Layout {
            embed_fc1,
            embed_fc2,
            pos,
            blocks,
            head_norm,
            head_out,
            fusion,
            tensors: b.tensors,
            len: b.len,
        }
    }

    /// All linears, for code that treats them alike (init, weight transposes).
    pub fn linears(&self) -> Vec<Linear> {
        let mut out = vec![self.embed_fc1, self.embed_fc2];
        for blk in &self.blocks {
            out.extend([blk.qkv, blk.proj, blk.fc1, blk.fc2]);
        }
        out.push(self.head_out);
        if let Some(f) = &self.fusion {
            out.extend(f.linears());
        }
        out
    }

    pub fn norms(&self) -> Vec<Norm> {
        let mut out: Vec<Norm> = self
            .blocks
            .iter()
            .flat_map(|b| [b.norm1, b.norm2])
            .collect();
        out.push(self.head_norm);
        out
    }
}
