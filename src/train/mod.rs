//! Training on the CPU: hand-written forward/backward passes per op
//! (`ops`, `kernels`), the whole-model training forward and backward (`net`),
//! one batch draw shared by the trainers (`batch`),
//! the MDF objective (`objective`), AdamW with its schedule, clipping and EMA
//! (`optim`), the batch split across threads (`split`), the one training
//! loop over anything `Trainable` (`trainable`) and the training-state file
//! it saves and resumes (`state`), and the denoiser's `Trainer` (`trainer`).

pub mod batch;
pub mod net;
pub mod objective;
pub mod optim;
pub mod split;
pub mod state;
pub mod trainable;
pub mod trainer;

/// The training kernels and ops live in `cpu`, beside the inference ones,
/// where the fusion front-end and the FDP trunk use them too.
pub use crate::cpu::{grad as ops, kernels};
pub use net::{Net, Workspace};
pub use optim::AdamWConfig;
pub use trainable::{Resumable, StepStats, Trainable, Training};
pub use trainer::{loss_and_grad, loss_and_grad_masked, TrainConfig, Trainer};
