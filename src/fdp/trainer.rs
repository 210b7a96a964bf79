//! `FdpTrainer`: residual training of an FDP model with the base frozen
//! (SPEC §8), run by the shared `train::Training` loop: the batches and
//! levels of `train::Trainer`, the composed loss of `fdp::train::loss_and_grad`,
//! the same optimiser, EMA and save/resume (`fdp-train-state/1`).

use super::format::split_config;
use super::train::{loss_and_grad, Workspace};
use super::{Fdp, ResidualConfig};
use crate::checkpoint::{self, tensors_of};
use crate::cpu::ops::level_embedding_table;
use crate::ensure;
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::tensors::{Out, TensorFile};
use crate::train::batch::Batch;
use crate::train::optim::{self, Optimiser};
use crate::train::trainer::check_windows;
use crate::train::{Resumable, TrainConfig, Trainable, Training};
use std::path::Path;

pub const STATE_FORMAT: &str = "fdp-train-state/1";

/// Residual training of an FDP model: the base stays bit for bit as given.
pub type FdpTrainer = Training<FdpTask>;

impl FdpTrainer {
    /// A fresh residual (`Fdp::init` from `cfg.seed`, so every `Z_i` is zero
    /// and the composed model starts as `base`) over the frozen `base`,
    /// trained on `windows: [N, T, D]` normalised with `base.stats`.
    /// `cfg.hide` must be empty or name the same modalities as `hidden`.
    pub fn new(
        base: crate::model::Denoiser,
        hidden: &[String],
        residual: ResidualConfig,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<FdpTrainer> {
        let model = Fdp::init(base, hidden, residual, cfg.seed)?;
        Self::from_model(model, windows, shape, cfg)
    }

    /// Continues training the residual of an existing model from its
    /// weights (fresh optimiser state; the EMA starts equal to them).
    pub fn from_model(
        model: Fdp,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<FdpTrainer> {
        let seed = cfg.seed;
        let task = FdpTask::assemble(model, windows, shape, cfg)?;
        Ok(Training::fresh(task, seed))
    }
}

/// An FDP model with its windows, the run config and the batch's scratch.
pub struct FdpTask {
    cfg: TrainConfig,
    model: Fdp,
    table: Vec<f32>,
    windows: Vec<f32>,
    shape: [usize; 3],
    ws: Workspace,
    batch: Batch,
    d_out: Vec<f32>,
}

impl Trainable for FdpTask {
    fn params(&self) -> &[f32] {
        &self.model.params
    }

    fn params_mut(&mut self) -> &mut [f32] {
        &mut self.model.params
    }

    /// The residual's linears' weights, `Z_i` included.
    fn decay_mask(&self) -> Vec<bool> {
        let layout = &self.model.layout;
        optim::weights_mask(layout.len, &layout.linears())
    }

    fn optimiser(&self) -> Optimiser {
        self.cfg.optimiser()
    }

    /// Randomness: `Batch::draw`; a fused base is refused at load, so no
    /// senses are dropped.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32> {
        let base = &self.model.base;
        let b = &mut self.batch;
        b.draw(
            rng,
            &self.windows,
            self.shape,
            &self.cfg,
            &base.config,
            &base.schedule,
            None,
        )?;
        Ok(loss_and_grad(
            &self.model,
            &self.table,
            &mut self.ws,
            &b.x,
            &b.levels,
            &b.x0,
            &b.noise,
            &mut self.d_out,
            grads,
        ))
    }
}

impl Resumable for FdpTask {
    type Model = Fdp;
    const FORMAT: &'static str = STATE_FORMAT;
    const WHAT: &'static str = "an FDP training state";

    fn model(&self) -> &Fdp {
        &self.model
    }

    fn with_params(&self, params: &[f32]) -> Fdp {
        Fdp {
            params: params.to_vec(),
            ..self.model.clone()
        }
    }

    fn save_model(model: &Fdp, path: &Path) -> Result<()> {
        super::format::save(model, path)
    }

    fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    fn model_config(&self) -> String {
        self.model.config().to_json()
    }

    fn data_shape(&self) -> [usize; 3] {
        self.shape
    }

    /// The base (`base.*`, as in `fdp/1`) and the residual's weights.
    fn tensors(&self) -> Vec<(String, Vec<usize>, Out<'_>)> {
        let len = self.model.params.len();
        let mut list = tensors_of(&self.model.base, "base.");
        list.push((
            "params".to_string(),
            vec![len],
            Out::F32(&self.model.params),
        ));
        list
    }

    fn take_model(file: &mut TensorFile) -> Result<Fdp> {
        let p = file.path.clone();
        let (config, fdp) = split_config(file)?;
        let (_, _, layout) =
            Fdp::check(&config, &fdp).map_err(|e| Error::Msg(format!("{p}: {e}")))?;
        let base = checkpoint::take_denoiser(file, config, "base.")?;
        let params = file.take_f32("params", &[Some(layout.len)])?.1;
        Fdp::from_parts(base, fdp, params)
    }

    fn assemble(
        model: Fdp,
        windows: Vec<f32>,
        shape: [usize; 3],
        mut cfg: TrainConfig,
    ) -> Result<FdpTask> {
        cfg.validate()?;
        let mut want = model.fdp.hidden.clone();
        let mut got = cfg.hide.clone();
        want.sort();
        got.sort();
        ensure!(
            got.is_empty() || got == want,
            "hide ({}) differs from the FDP's hidden modalities ({})",
            cfg.hide.join(","),
            model.fdp.hidden.join(",")
        );
        cfg.hide = model.fdp.hidden.clone();
        let c = &model.base.config;
        check_windows(c, &windows, shape)?;
        let [_, t, d] = shape;
        let rows = cfg.batch * t;
        let ws = Workspace::new(&model, cfg.batch, t);
        let table = level_embedding_table(c.levels, c.level_embed_dim);
        let m_count = c.n_modalities();
        Ok(FdpTask {
            table,
            windows,
            shape,
            ws,
            batch: Batch::new(rows, d, m_count),
            d_out: vec![0.0; rows * d],
            cfg,
            model,
        })
    }
}
