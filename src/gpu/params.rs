//! The Rust mirrors of the WGSL structs the kernels read: every kernel's
//! parameter block (binding 0), and the prelude's `Step` and `Level`. Each
//! is a `#[repr(C)]` `Pod` struct with the WGSL struct's name and fields, so
//! a block is uploaded as its bytes; `tests/gpu_shaders.rs` checks every
//! size, alignment and field offset against naga's layout of the WGSL.

use super::Cols;
use crate::anomaly::Scoring;
use crate::config::{Config, Prediction};
use crate::model::{Linear, Norm};
use crate::sampler::DdimStep;
use crate::schedule::Schedule;

/// The scalar type of a field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    U32,
    F32,
}

/// The Rust types a mirrored field may have.
pub trait FieldType {
    const SCALAR: Scalar;
}

impl FieldType for u32 {
    const SCALAR: Scalar = Scalar::U32;
}

impl FieldType for f32 {
    const SCALAR: Scalar = Scalar::F32;
}

/// One field of a mirrored struct.
#[derive(Clone, Copy, Debug)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub scalar: Scalar,
}

/// A Rust struct's layout, as the test compares it with the WGSL one.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// The WGSL struct's name (the Rust one's but for `StepCoeffs`).
    pub name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: &'static [Field],
}

/// A Rust struct that mirrors a WGSL struct.
pub trait Mirror: bytemuck::Pod {
    const LAYOUT: Layout;
}

/// Defines a mirror: the struct, `#[repr(C)]` and `Pod`, and its `Layout`
/// from the compiler's own offsets. The WGSL struct has the same name
/// unless one is given (`pub struct Rust as "Wgsl"`).
macro_rules! mirror {
    ($(#[$doc:meta])* pub struct $name:ident {
        $($(#[$fdoc:meta])* $vis:vis $field:ident: $ty:ty,)*
    }) => {
        mirror! {
            @wgsl stringify!($name);
            $(#[$doc])* pub struct $name {
                $($(#[$fdoc])* $vis $field: $ty,)*
            }
        }
    };
    ($(#[$doc:meta])* pub struct $name:ident as $wgsl:literal {
        $($(#[$fdoc:meta])* $vis:vis $field:ident: $ty:ty,)*
    }) => {
        mirror! {
            @wgsl $wgsl;
            $(#[$doc])* pub struct $name {
                $($(#[$fdoc])* $vis $field: $ty,)*
            }
        }
    };
    (@wgsl $wgsl:expr; $(#[$doc:meta])* pub struct $name:ident {
        $($(#[$fdoc:meta])* $vis:vis $field:ident: $ty:ty,)*
    }) => {
        $(#[$doc])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name {
            $($(#[$fdoc])* $vis $field: $ty,)*
        }

        impl Mirror for $name {
            const LAYOUT: Layout = Layout {
                name: $wgsl,
                size: std::mem::size_of::<$name>(),
                align: std::mem::align_of::<$name>(),
                fields: &[$(Field {
                    name: stringify!($field),
                    offset: std::mem::offset_of!($name, $field),
                    scalar: <$ty as FieldType>::SCALAR,
                }),*],
            };
        }
    };
}

/// The prelude's structs (`shaders/prelude.wgsl`); the parameter blocks are
/// in the kernel table.
pub const PRELUDE_STRUCTS: [Layout; 3] = [StepCoeffs::LAYOUT, JobParams::LAYOUT, Level::LAYOUT];

/// Windows of `steps` that one `attention` workgroup takes: as many as
/// fill the product's 32-row tile, at least one.
fn attention_group(steps: usize) -> usize {
    (32 / steps.max(1)).max(1)
}

pub(crate) fn prediction_code(p: Prediction) -> u32 {
    match p {
        Prediction::Epsilon => 0,
        Prediction::VPrediction => 1,
        Prediction::Sample => 2,
    }
}

mirror! {
    /// `matmul.wgsl`, every entry point: the product, then the fields of
    /// the NORM prologue and of the `embed`, `attention` and `ddim` entry
    /// points (zero where unused).
    pub struct MatmulParams {
        pub rows: u32,
        pub inp: u32,
        pub outd: u32,
        pub w_off: u32,
        pub b_off: u32,
        pub flags: u32,
        pub steps: u32,
        pub pos_off: u32,
        pub x_off: u32,
        pub x_stride: u32,
        pub y_off: u32,
        pub y_stride: u32,
        pub norm_w: u32,
        pub norm_b: u32,
        pub m: u32,
        pub dx: u32,
        pub e: u32,
        pub k: u32,
        pub heads: u32,
        pub dh: u32,
        pub scale: f32,
        pub group: u32,
        pub prediction: u32,
        pub clip_on: u32,
        pub clip: f32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

impl MatmulParams {
    /// `y (+)= act(x Wᵀ + b) (+ pos)` over `rows` rows with the `flags`
    /// epilogues; `pos` is (offset of the `[T, out]` positions, T) for POS.
    pub fn new(
        rows: usize,
        lin: Linear,
        flags: u32,
        pos: (usize, usize),
        x: Cols,
        y: Cols,
    ) -> Self {
        MatmulParams {
            rows: rows as u32,
            inp: lin.inp as u32,
            outd: lin.out as u32,
            w_off: lin.w as u32,
            b_off: lin.b as u32,
            flags,
            steps: pos.1.max(1) as u32,
            pos_off: pos.0 as u32,
            x_off: x.off as u32,
            x_stride: x.stride as u32,
            y_off: y.off as u32,
            y_stride: y.stride as u32,
            ..Default::default()
        }
    }

    /// The product of `norm(x)`: the NORM prologue (`norm.dim` is `inp`).
    pub fn normed(self, norm: Norm) -> Self {
        debug_assert_eq!(norm.dim, self.inp as usize, "the norm's width is inp");
        MatmulParams {
            flags: self.flags | super::flags::NORM,
            norm_w: norm.w as u32,
            norm_b: norm.b as u32,
            ..self
        }
    }

    /// For `embed`: x is the token of `cfg` (inp = D_in), gathered from
    /// the window, the blocks and the level embeddings.
    pub fn tokens(self, cfg: &Config) -> Self {
        MatmulParams {
            m: cfg.n_modalities() as u32,
            dx: cfg.feature_dim() as u32,
            e: cfg.level_embed_dim as u32,
            k: cfg.levels as u32,
            ..self
        }
    }

    /// For `attention`: the product is qkv (out = 3d) over windows of
    /// `steps`, followed by the attention of `heads` heads.
    pub fn attention(self, steps: usize, heads: usize) -> Self {
        let dh = self.outd as usize / 3 / heads;
        MatmulParams {
            steps: steps as u32,
            heads: heads as u32,
            dh: dh as u32,
            scale: 1.0 / (dh as f32).sqrt(),
            group: attention_group(steps) as u32,
            ..self
        }
    }

    /// The workgroups of `attention` (one per head and group of windows).
    pub fn attention_groups(&self) -> usize {
        let windows = (self.rows / self.steps) as usize;
        windows.div_ceil(self.group as usize) * self.heads as usize
    }

    /// For `ddim`: the product is the head output of `cfg` (out = D, y the
    /// dense state), followed by a DDIM step with x̂0 clipped to ±`clip`.
    pub fn ddim(self, cfg: &Config, clip: Option<f32>) -> Self {
        MatmulParams {
            m: cfg.n_modalities() as u32,
            dx: cfg.feature_dim() as u32,
            prediction: prediction_code(cfg.prediction()),
            clip_on: clip.is_some() as u32,
            clip: clip.unwrap_or(0.0),
            ..self
        }
    }
}

mirror! {
    /// `pointnet.wgsl`.
    pub struct PoolParams {
        pub clouds: u32,
        pub points: u32,
        pub inp: u32,
        pub outd: u32,
        pub w_off: u32,
        pub b_off: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

impl PoolParams {
    /// The last per-point layer `lin` over `clouds` clouds of `points`.
    pub fn new(clouds: usize, points: usize, lin: Linear) -> Self {
        PoolParams {
            clouds: clouds as u32,
            points: points as u32,
            inp: lin.inp as u32,
            outd: lin.out as u32,
            w_off: lin.w as u32,
            b_off: lin.b as u32,
            ..Default::default()
        }
    }
}

mirror! {
    /// `fusion.wgsl` (every entry point); built by `fusion::params`.
    pub struct FusionParams {
        pub rows: u32,
        pub steps: u32,
        pub m: u32,
        pub k: u32,
        pub senses: u32,
        pub a: u32,
        pub anchor: u32,
        pub fuse: u32,
        pub interaction: u32,
        pub din: u32,
        pub u_off: u32,
        pub e: u32,
    }
}

/// The corruption jobs of an anomaly chunk (see `noise.wgsl`).
#[derive(Clone, Copy, Debug)]
pub struct Jobs {
    /// Windows in the chunk.
    pub windows: usize,
    /// B, the clean windows.
    pub batch: usize,
    pub scoring: Scoring,
    /// The first job of the chunk and the number of jobs in all.
    pub job0: usize,
    pub jobs: usize,
}

mirror! {
    /// The prelude's `JobParams`: `noise.wgsl` and `kl.wgsl` (both entry
    /// points) bind the same block.
    pub struct JobParams {
        pub windows: u32,
        pub steps: u32,
        pub dx: u32,
        pub m: u32,
        pub batch: u32,
        pub mode: u32,
        pub job0: u32,
        pub jobs: u32,
        pub prediction: u32,
        pub n_levels: u32,
        pub top: u32,
        _pad1: u32,
    }
}

impl JobParams {
    /// `jobs` over windows of `steps`, scored at `n_levels` levels.
    pub fn new(cfg: &Config, steps: usize, j: Jobs, n_levels: usize) -> Self {
        JobParams {
            windows: j.windows as u32,
            steps: steps as u32,
            dx: cfg.feature_dim() as u32,
            m: cfg.n_modalities() as u32,
            batch: j.batch as u32,
            mode: match j.scoring {
                Scoring::Sweep => 0,
                Scoring::Global => 1,
                Scoring::Isolated => 2,
            },
            job0: j.job0 as u32,
            jobs: j.jobs as u32,
            prediction: prediction_code(cfg.prediction()),
            n_levels: n_levels as u32,
            top: cfg.levels as u32,
            ..Default::default()
        }
    }
}

mirror! {
    /// The prelude's `Level`: a scored level and its KL weight.
    pub struct Level {
        pub level: u32,
        pub weight: f32,
    }
}

/// (level, weight) pairs as `noise.wgsl` and `kl.wgsl` read them.
pub(crate) fn level_table(levels: &[(u32, f32)]) -> Vec<Level> {
    levels
        .iter()
        .map(|&(level, weight)| Level { level, weight })
        .collect()
}

mirror! {
    /// The prelude's `Step` record of `matmul.wgsl` (`embed`, `ddim`)
    /// and `fusion.wgsl`.
    pub struct StepCoeffs as "Step" {
        /// The level targets are fed at (k).
        pub target_level: u32,
        /// Where this step's z starts in the z buffer.
        pub z_off: u32,
        _pad0: u32,
        _pad1: u32,
        pub sqrt_a: f32,
        pub sqrt_1ma: f32,
        pub c_x0: f32,
        pub c_eps: f32,
        pub sigma: f32,
        _pad2: f32,
        _pad3: f32,
        _pad4: f32,
    }
}

impl StepCoeffs {
    /// The DDIM step from level `from` to `to`, computed in f64 exactly as
    /// `sampler::sample` does, so both paths use the same f32 coefficients.
    pub fn ddim(s: &Schedule, from: usize, to: usize, eta: f32, min_sigma: f32) -> StepCoeffs {
        let DdimStep {
            here,
            c_x0,
            c_eps,
            sigma,
        } = DdimStep::new(s, from, to, eta, min_sigma);
        StepCoeffs {
            target_level: from as u32,
            sqrt_a: here.sqrt_a,
            sqrt_1ma: here.sqrt_1ma,
            c_x0,
            c_eps,
            sigma,
            ..Default::default()
        }
    }

    /// Targets fed at `target_level`, no update coefficients (the token
    /// gather alone).
    pub fn at_level(target_level: u32) -> StepCoeffs {
        StepCoeffs {
            target_level,
            ..Default::default()
        }
    }
}
