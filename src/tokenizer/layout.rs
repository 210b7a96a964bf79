//! Where every trainable parameter of the tokenizer lives in one flat f32
//! buffer, in the tensor names and order of a `pointnet-ae/1` file (SPEC §6).
//! The gradient buffer and the optimiser moments share this layout, so an
//! update is one loop over flat slices. The dataset affine is not trainable
//! and lives outside it.

use super::config::TokenizerConfig;
use crate::model::TensorSlot;

/// `y = x Wᵀ (+ b)` with `W: [out, inp]` at offset `w` and, if present,
/// `b: [out]` at offset `b`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lin {
    pub w: usize,
    pub b: Option<usize>,
    pub out: usize,
    pub inp: usize,
}

/// `ConcatSquashLinear(x, ctx) = lin(x) · sigmoid(gate(ctx)) + hyper(ctx)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Csl {
    pub lin: Lin,
    pub gate: Lin,
    /// No bias: `lin` already has one.
    pub hyper: Lin,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TokLayout {
    /// `encoder.mlp.{j}`, per point, `3 → w_1 → … → w_n`.
    pub mlp: Vec<Lin>,
    /// `encoder.head.{j}`, per cloud, `w_n → … → z`.
    pub head: Vec<Lin>,
    /// `decoder.layers.{j}`, `3 → … → 3`.
    pub decoder: Vec<Csl>,
    /// Every tensor in file order.
    pub tensors: Vec<TensorSlot>,
    pub len: usize,
}

/// Lays tensors out one after another in one flat buffer.
pub(super) struct Builder {
    pub tensors: Vec<TensorSlot>,
    pub len: usize,
}

impl Builder {
    pub fn new() -> Builder {
        Builder {
            tensors: Vec::new(),
            len: 0,
        }
    }

    fn push(&mut self, name: String, shape: Vec<usize>) -> usize {
        let offset = self.len;
        self.len += shape.iter().product::<usize>();
        self.tensors.push(TensorSlot {
            name,
            shape,
            offset,
        });
        offset
    }

    pub fn lin(&mut self, prefix: &str, out: usize, inp: usize, bias: bool) -> Lin {
        let w = self.push(format!("{prefix}.weight"), vec![out, inp]);
        let b = bias.then(|| self.push(format!("{prefix}.bias"), vec![out]));
        Lin { w, b, out, inp }
    }
}

/// `[3, w_1, …, 3]`-style chains as (inp, out) pairs.
fn pairs(widths: &[usize]) -> impl Iterator<Item = (usize, usize)> + '_ {
    widths.windows(2).map(|p| (p[0], p[1]))
}

impl TokLayout {
    pub fn new(cfg: &TokenizerConfig) -> TokLayout {
        let mut b = Builder::new();
        let mlp_w: Vec<usize> = std::iter::once(3)
            .chain(cfg.encoder_mlp.iter().copied())
            .collect();
        let mlp = pairs(&mlp_w)
            .enumerate()
            .map(|(j, (i, o))| b.lin(&format!("encoder.mlp.{j}"), o, i, true))
            .collect();
        let head_w: Vec<usize> = std::iter::once(*mlp_w.last().expect("3 is first"))
            .chain(cfg.encoder_head.iter().copied())
            .chain(std::iter::once(cfg.z))
            .collect();
        let head = pairs(&head_w)
            .enumerate()
            .map(|(j, (i, o))| b.lin(&format!("encoder.head.{j}"), o, i, true))
            .collect();
        let dec_w: Vec<usize> = std::iter::once(3)
            .chain(cfg.decoder.iter().copied())
            .chain(std::iter::once(3))
            .collect();
        let ctx = cfg.ctx_dim();
        let decoder = pairs(&dec_w)
            .enumerate()
            .map(|(j, (i, o))| {
                let p = format!("decoder.layers.{j}");
                Csl {
                    lin: b.lin(&format!("{p}.lin"), o, i, true),
                    gate: b.lin(&format!("{p}.gate"), o, ctx, true),
                    hyper: b.lin(&format!("{p}.hyper"), o, ctx, false),
                }
            })
            .collect();
        TokLayout {
            mlp,
            head,
            decoder,
            tensors: b.tensors,
            len: b.len,
        }
    }

    /// All linears, for initialisation.
    pub fn lins(&self) -> Vec<Lin> {
        let mut out: Vec<Lin> = self.mlp.iter().chain(&self.head).copied().collect();
        for c in &self.decoder {
            out.extend([c.lin, c.gate, c.hyper]);
        }
        out
    }
}

/// PyTorch's default `nn.Linear` initialisation of every linear in `lins`
/// (weights and biases uniform in ±1/sqrt(fan_in)), drawn from `seed` in
/// the order given, weight before bias, into a buffer of `len` values.
pub(super) fn init_linears(lins: &[Lin], len: usize, seed: u64) -> Vec<f32> {
    let mut params = vec![0.0f32; len];
    let mut rng = crate::rng::Rng::new(seed);
    for l in lins {
        let bound = 1.0 / (l.inp as f64).sqrt();
        let mut fill = |range: std::ops::Range<usize>| {
            for v in &mut params[range] {
                *v = ((2.0 * rng.uniform() - 1.0) * bound) as f32;
            }
        };
        fill(l.w..l.w + l.out * l.inp);
        if let Some(b) = l.b {
            fill(b..b + l.out);
        }
    }
    params
}
