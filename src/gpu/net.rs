//! What one forward records, for the engine (`denoiser/`) to build into
//! each shape's plan: a denoiser (with the fusion front-end of SPEC §9 when
//! its config has one), or an FDP model (SPEC §8): the frozen base on the
//! base view and the residual trunk on the full input, block by block, with
//! `h_{i+1} = BaseBlock_i(h_i) + Z_i(r_{i+1})`, then the base head. `Z_i`
//! adds into the base stream through the matmul's residual epilogue, so
//! with zero `Z_i` it adds exact zeros and the base part is the plain
//! denoiser's dispatches on the base view, bit for bit.

use super::trunk::{self, Head, Tokens, Trunk};
use super::{flags as fl, fusion, Dispatch, Gpu};
use crate::config::Config;
use crate::error::Result;
use crate::fdp::{AnyModel, Fdp, ResidualLayout};
use crate::model::Denoiser;

/// Flags in the source word of the column map that `matmul.wgsl`'s `embed`
/// gathers the tokens by: an embedding column; a modality hidden from this
/// trunk (fed as 0 at level K, the FDP base view); a column another kernel
/// writes (the fused senses' part).
const EMB: u32 = 0x8000_0000;
const HIDE: u32 = 0x4000_0000;
const SKIP: u32 = 0x2000_0000;

/// For every column of the token `u`: (modality, feature index of x, or
/// embedding index | EMB), in the SPEC §3 order `[x_m, emb(L_m)]` per m,
/// with HIDE on the modalities in `hidden`. A fused config's senses are not
/// in the token; its last `width + E` columns are SKIP (SPEC §9).
pub(crate) fn column_map(cfg: &Config, hidden: &[bool]) -> Vec<[u32; 2]> {
    let fusion = crate::fusion::Fusion::resolve(cfg).ok().flatten();
    let mut out = Vec::with_capacity(cfg.token_dim());
    for (m, span) in cfg.spans().iter().enumerate() {
        if fusion.as_ref().is_some_and(|f| f.is_sense[m]) {
            continue;
        }
        let hide = if hidden[m] { HIDE } else { 0 };
        out.extend(span.clone().map(|j| [m as u32, j as u32 | hide]));
        out.extend((0..cfg.level_embed_dim).map(|i| [m as u32, i as u32 | EMB | hide]));
    }
    if let Some(f) = &fusion {
        out.extend((0..f.width() + cfg.level_embed_dim).map(|_| [0, SKIP]));
    }
    out
}

/// The buffers of a plan that a forward reads and writes.
pub(crate) struct Io<'a> {
    pub x: &'a wgpu::Buffer,
    pub codes: &'a wgpu::Buffer,
    pub cond: &'a wgpu::Buffer,
    pub step_table: &'a wgpu::Buffer,
    pub out: &'a wgpu::Buffer,
    /// `[K+1, E]` level embeddings.
    pub table: &'a wgpu::Buffer,
}

/// One forward as recorded for a shape: its dispatches, the head's last,
/// and that head, which the sampler records with the DDIM step instead.
pub(crate) struct Recorded {
    pub dispatches: Vec<Dispatch>,
    pub head: Head,
}

/// A model's forward on the device, its weights uploaded once.
pub(crate) enum Net {
    Denoiser(DenoiserNet),
    Fdp(Box<FdpNet>),
}

pub(crate) struct DenoiserNet {
    weights: wgpu::Buffer,
    colmap: wgpu::Buffer,
    /// The sense modalities of a fused model, for `fusion.wgsl`.
    sense_of: Option<wgpu::Buffer>,
}

pub(crate) struct FdpNet {
    base: wgpu::Buffer,
    residual: wgpu::Buffer,
    /// The base view's column map (hidden modalities HIDE) and the full one.
    base_colmap: wgpu::Buffer,
    colmap: wgpu::Buffer,
    residual_config: Config,
    layout: ResidualLayout,
}

fn upload_weights(g: &Gpu, what: &str, params: &[f32]) -> wgpu::Buffer {
    g.upload(what, bytemuck::cast_slice(params))
}

fn upload_colmap(g: &Gpu, cfg: &Config, hidden: &[bool]) -> wgpu::Buffer {
    g.upload("column map", bytemuck::cast_slice(&column_map(cfg, hidden)))
}

/// The token buffer of a fused model, `[B·T, D_in]`, whose sense columns
/// `fusion.wgsl` writes for the embedding to read.
fn tokens_buffer(g: &Gpu, c: &Config, batch: usize, steps: usize) -> Result<wgpu::Buffer> {
    let n = batch * steps * c.token_dim();
    g.check_size(&format!("the tokens of {batch} windows"), (n * 4) as u64)?;
    Ok(g.scratch("u", n))
}

/// The `written` buffer of `Tokens` for a column map without SKIP columns
/// (a binding cannot be left out).
fn unwritten(g: &Gpu) -> wgpu::Buffer {
    g.scratch("no written columns", 4)
}

/// A trunk over the tensors of a `denoiser/1` layout (an FDP's base).
fn denoiser_trunk<'a>(model: &'a Denoiser, weights: &'a wgpu::Buffer) -> Trunk<'a> {
    let l = &model.layout;
    Trunk {
        weights,
        cfg: &model.config,
        embed_fc1: l.embed_fc1,
        embed_fc2: l.embed_fc2,
        pos: l.pos,
        blocks: &l.blocks,
    }
}

impl DenoiserNet {
    pub fn new(g: &Gpu, model: &Denoiser) -> Result<DenoiserNet> {
        check_denoiser(g, model)?;
        let cfg = &model.config;
        let sense_of = match &model.layout.fusion {
            Some(slots) => {
                let senses: Vec<u32> = slots.fusion.senses.iter().map(|&m| m as u32).collect();
                Some(g.upload("senses", bytemuck::cast_slice(&senses)))
            }
            None => None,
        };
        Ok(DenoiserNet {
            weights: upload_weights(g, "the model's weights", &model.params),
            colmap: upload_colmap(g, cfg, &vec![false; cfg.n_modalities()]),
            sense_of,
        })
    }

    /// The fusion front-end's dispatches, when the model has one, and the
    /// buffer its sense columns of the tokens go to (`Tokens::written`).
    pub fn front(
        &self,
        g: &Gpu,
        model: &Denoiser,
        io: &Io,
        batch: usize,
        steps: usize,
    ) -> Result<(Vec<Dispatch>, wgpu::Buffer)> {
        let c = &model.config;
        match (&model.layout.fusion, &self.sense_of) {
            (Some(slots), Some(sense_of)) => {
                let u = tokens_buffer(g, c, batch, steps)?;
                let front =
                    fusion::record(g, &self.weights, slots, c, io, sense_of, batch, steps, &u)?;
                Ok((front, u))
            }
            _ => Ok((Vec::new(), unwritten(g))),
        }
    }

    /// Where the embedding gathers the tokens of `model` from.
    pub fn tokens<'a>(
        &'a self,
        model: &'a Denoiser,
        io: &'a Io<'a>,
        written: &'a wgpu::Buffer,
    ) -> Tokens<'a> {
        Tokens {
            io,
            cfg: &model.config,
            colmap: &self.colmap,
            written,
        }
    }

    fn record(
        &self,
        g: &Gpu,
        model: &Denoiser,
        io: &Io,
        batch: usize,
        steps: usize,
    ) -> Result<Recorded> {
        let l = &model.layout;
        let (mut out, written) = self.front(g, model, io, batch, steps)?;
        let t = denoiser_trunk(model, &self.weights);
        let a = t.acts(g, batch, steps)?;
        out.extend(t.embed(g, &a, &self.tokens(model, io, &written)));
        for i in 0..model.config.n_layers {
            out.extend(t.block(g, &a, i));
        }
        let head = t.head(&a, l.head_norm, l.head_out);
        out.push(head.forward(g, io.out));
        Ok(Recorded {
            dispatches: out,
            head,
        })
    }
}

impl FdpNet {
    /// The net and the base, which describes the inputs and outputs.
    fn new(g: &Gpu, fdp: Fdp) -> Result<(Denoiser, FdpNet)> {
        check_fdp(g, &fdp)?;
        let cfg = &fdp.base.config;
        let net = FdpNet {
            base: upload_weights(g, "the base's weights", &fdp.base.params),
            residual: upload_weights(g, "the residual's weights", &fdp.params),
            base_colmap: upload_colmap(g, cfg, &fdp.hidden),
            colmap: upload_colmap(g, cfg, &vec![false; cfg.n_modalities()]),
            residual_config: fdp.residual_config,
            layout: fdp.layout,
        };
        Ok((fdp.base, net))
    }

    /// In the CPU path's order: both embeddings, then per block the
    /// residual block, the base block and `h += Z_i(r)`; the base head.
    fn record(
        &self,
        g: &Gpu,
        base_model: &Denoiser,
        io: &Io,
        batch: usize,
        steps: usize,
    ) -> Result<Recorded> {
        let (c, l, rl) = (&base_model.config, &base_model.layout, &self.layout);
        let base = denoiser_trunk(base_model, &self.base);
        let res = Trunk {
            weights: &self.residual,
            cfg: &self.residual_config,
            embed_fc1: rl.embed_fc1,
            embed_fc2: rl.embed_fc2,
            pos: rl.pos,
            blocks: &rl.blocks,
        };
        // Both trunks gather their tokens from the same window, under
        // their own column maps; an FDP base has no fusion front-end.
        let written = unwritten(g);
        let tokens = |colmap| Tokens {
            io,
            cfg: c,
            colmap,
            written: &written,
        };
        let (ba, ra) = (base.acts(g, batch, steps)?, res.acts(g, batch, steps)?);
        let mut out = Vec::with_capacity(self.dispatches(c.n_layers));
        out.extend(base.embed(g, &ba, &tokens(&self.base_colmap)));
        out.extend(res.embed(g, &ra, &tokens(&self.colmap)));
        for (i, &z) in rl.zero.iter().enumerate() {
            out.extend(res.block(g, &ra, i));
            out.extend(base.block(g, &ba, i));
            // h += Z_i(r_{i+1}).
            out.push(res.linear(g, &ra, z, fl::BIAS | fl::RESIDUAL, &ra.h, &ba.h));
        }
        let head = base.head(&ba, l.head_norm, l.head_out);
        out.push(head.forward(g, io.out));
        Ok(Recorded {
            dispatches: out,
            head,
        })
    }

    /// Dispatches of one forward of `layers` blocks per trunk: both
    /// embeddings, both trunks' blocks and the `Z_i`, the base head.
    fn dispatches(&self, layers: usize) -> usize {
        2 * trunk::EMBED + layers * (2 * trunk::BLOCK + 1) + trunk::HEAD
    }
}

/// What the device must hold for a denoiser: its weights in one binding,
/// its fusion block within the kernels' workgroup arrays.
fn check_denoiser(g: &Gpu, model: &Denoiser) -> Result<()> {
    g.check_size("the model's weights", (model.params.len() * 4) as u64)?;
    match &model.layout.fusion {
        Some(slots) => fusion::check(&slots.fusion),
        None => Ok(()),
    }
}

fn check_fdp(g: &Gpu, fdp: &Fdp) -> Result<()> {
    g.check_size("the base's weights", (fdp.base.params.len() * 4) as u64)?;
    g.check_size("the residual's weights", (fdp.params.len() * 4) as u64)
}

impl Net {
    /// Whether `g` can take `model` at all (before any upload).
    pub fn check(g: &Gpu, model: &AnyModel) -> Result<()> {
        match model {
            AnyModel::Denoiser(d) => check_denoiser(g, d),
            AnyModel::Fdp(f) => check_fdp(g, f),
        }
    }

    pub fn denoiser(g: &Gpu, model: &Denoiser) -> Result<Net> {
        Ok(Net::Denoiser(DenoiserNet::new(g, model)?))
    }

    /// The FDP model's net and its base, which describes the inputs and
    /// outputs (config, statistics, schedule, prediction type).
    pub fn fdp(g: &Gpu, fdp: Fdp) -> Result<(Denoiser, Net)> {
        let (base, net) = FdpNet::new(g, fdp)?;
        Ok((base, Net::Fdp(Box::new(net))))
    }

    /// Dispatches of one forward, and of one sampling step (whose head
    /// carries the DDIM update).
    pub fn dispatches(&self, model: &Denoiser) -> usize {
        let layers = model.config.n_layers;
        match self {
            Net::Denoiser(_) => {
                let front = model.layout.fusion.as_ref().map_or(0, fusion::dispatches);
                front + trunk::EMBED + layers * trunk::BLOCK + trunk::HEAD
            }
            Net::Fdp(n) => n.dispatches(layers),
        }
    }

    /// Records the forward of `model` (an FDP's base) for `batch` windows of
    /// `steps` from the plan's buffers into `io.out`.
    pub fn record(
        &self,
        g: &Gpu,
        model: &Denoiser,
        io: &Io,
        batch: usize,
        steps: usize,
    ) -> Result<Recorded> {
        let out = match self {
            Net::Denoiser(n) => n.record(g, model, io, batch, steps)?,
            Net::Fdp(n) => n.record(g, model, io, batch, steps)?,
        };
        // Once per shape, so always checked: `dispatches` is what the
        // benchmark reports.
        assert_eq!(
            out.dispatches.len(),
            self.dispatches(model),
            "dispatch count"
        );
        Ok(out)
    }
}
