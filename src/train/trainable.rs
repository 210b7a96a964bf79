//! The one training loop: `Training` runs anything `Trainable` (the
//! denoiser, the FDP residual, the point cloud tokenizer) with the shared
//! optimiser of `optim`, deterministic from its seed. What is also
//! `Resumable` saves its whole state (weights, EMA, Adam moments, step, RNG)
//! to one safetensors file (`state`) so that a resumed run continues bit for
//! bit.

use super::optim::{OptimState, Optimiser};
use super::{state, TrainConfig};
use crate::bail;
use crate::error::Result;
use crate::rng::Rng;
use crate::tensors::{self, Out, TensorFile};
use std::path::Path;

/// What one step did, for progress bars and loss logs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Steps done after this one (1-based).
    pub step: u64,
    pub loss: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    pub lr: f32,
}

/// A model with its training data and scratch, as the loop sees it: one
/// flat parameter buffer and the gradient of a batch's loss.
pub trait Trainable {
    /// The parameters the optimiser updates.
    fn params(&self) -> &[f32];
    fn params_mut(&mut self) -> &mut [f32];
    /// Which parameters weight decay shrinks (`optim::weights_mask`).
    fn decay_mask(&self) -> Vec<bool>;
    /// How the parameters are updated after every backward.
    fn optimiser(&self) -> Optimiser;
    /// Draws the next batch from `rng` and accumulates the gradient of its
    /// loss into `grads` (zeroed, parameter layout); returns the loss.
    fn loss_and_grad(&mut self, rng: &mut Rng, grads: &mut [f32]) -> Result<f32>;
}

/// A `Trainable` whose run can be saved and continued: a model trained by
/// a `TrainConfig` on windows `[N, T, D]`.
pub trait Resumable: Trainable + Sized {
    /// What it trains.
    type Model;
    /// `forcing.format` of its training state.
    const FORMAT: &'static str;
    /// That kind of state, as errors name it.
    const WHAT: &'static str;
    fn model(&self) -> &Self::Model;
    /// The model with `params` in place of the trained parameters.
    fn with_params(&self, params: &[f32]) -> Self::Model;
    /// Writes `model` as a checkpoint of its own format.
    fn save_model(model: &Self::Model, path: &Path) -> Result<()>;
    fn config(&self) -> &TrainConfig;
    /// The model config saved in the state (JSON).
    fn model_config(&self) -> String;
    /// The shape `[N, T, D]` of the training windows.
    fn data_shape(&self) -> [usize; 3];
    /// The model's tensors in the state, the trained parameters as `params`.
    fn tensors(&self) -> Vec<(String, Vec<usize>, Out<'_>)>;
    /// Takes back from `file` the model that `tensors` and `model_config`
    /// saved.
    fn take_model(file: &mut TensorFile) -> Result<Self::Model>;
    /// The model ready to train on `windows` of `shape` by `cfg`.
    fn assemble(
        model: Self::Model,
        windows: Vec<f32>,
        shape: [usize; 3],
        cfg: TrainConfig,
    ) -> Result<Self>;
}

/// A training run of `T`: the trained thing, the optimiser's state and the
/// RNG every batch is drawn from.
pub struct Training<T> {
    task: T,
    opt: OptimState,
    rng: Rng,
}

impl<T: Trainable> Training<T> {
    /// A fresh run from the task's parameters (the EMA starts equal to
    /// them, the moments at zero) with the RNG seeded by `seed`.
    pub fn fresh(task: T, seed: u64) -> Training<T> {
        let opt = OptimState::fresh(task.params(), task.decay_mask());
        Training {
            task,
            opt,
            rng: Rng::new(seed),
        }
    }

    /// One optimiser step.
    pub fn step(&mut self) -> Result<StepStats> {
        let opt = self.task.optimiser();
        let loss = self
            .task
            .loss_and_grad(&mut self.rng, self.opt.zeroed_grads())?;
        self.opt.finish(&opt, loss, self.task.params_mut())
    }

    /// `steps` more steps, calling `progress` after each.
    pub fn train(&mut self, steps: u64, mut progress: impl FnMut(&StepStats)) -> Result<()> {
        for _ in 0..steps {
            let s = self.step()?;
            progress(&s);
        }
        Ok(())
    }

    /// Steps done so far.
    pub fn step_count(&self) -> u64 {
        self.opt.step()
    }

    pub fn task(&self) -> &T {
        &self.task
    }

    /// The EMA of the parameters, in the task's layout.
    pub fn ema(&self) -> &[f32] {
        self.opt.ema()
    }
}

impl<T: Resumable> Training<T> {
    pub fn config(&self) -> &TrainConfig {
        self.task.config()
    }

    /// The model with the current (raw, not averaged) weights.
    pub fn model(&self) -> &T::Model {
        self.task.model()
    }

    /// The model with the EMA weights, what `eval` and `sample` should use.
    pub fn ema_model(&self) -> T::Model {
        self.task.with_params(self.opt.ema())
    }

    /// Writes the EMA weights as the model's own checkpoint.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        T::save_model(&self.ema_model(), path)
    }

    /// Saves the whole state atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut list = self.task.tensors();
        list.extend(self.opt.tensors());
        let meta = state::state_meta(
            T::FORMAT,
            self.task.model_config(),
            self.task.config(),
            self.opt.step(),
            &self.rng,
            self.task.data_shape(),
        );
        tensors::write(path, &list, Some(meta))
    }

    /// Continues a run saved by `save` on the same windows: the steps that
    /// follow are bit for bit those the original run would have taken.
    pub fn resume(path: &Path, windows: Vec<f32>, shape: [usize; 3]) -> Result<Training<T>> {
        let mut file = TensorFile::read(path)?;
        state::check_format(&file, T::FORMAT, T::WHAT)?;
        let (cfg, step, rng) = state::read_run(&file, shape)?;
        let model = T::take_model(&mut file)?;
        let task = T::assemble(model, windows, shape, cfg)?;
        let opt = OptimState::take(&mut file, step, task.decay_mask())?;
        if let Some(extra) = file.remaining().first() {
            bail!("{}: unexpected tensor '{extra}' in {}", file.path, T::WHAT);
        }
        Ok(Training { task, opt, rng })
    }
}
