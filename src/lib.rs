//! forcing: Multimodal Diffusion Forcing (MDF) for robot trajectories.
//!
//! One latent diffusion transformer over T×M trajectory windows, with an
//! independent noise level per (timestep, modality). The noise-level matrix
//! turns it into a policy, a world-action model, a dynamics or
//! inverse-dynamics model, a state estimator or an anomaly detector.
//! `docs/SPEC.md` is the contract.

pub mod error;

pub mod cli;

pub mod anomaly;
pub mod backend;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod cpu;
pub mod dagger;
pub mod data;
pub mod device;
pub mod dppo;
pub mod evaluate;
pub mod fdp;
pub mod forward;
pub mod fusion;
pub mod gpu;
pub mod level;
pub mod model;
pub mod monitor;
pub mod plot;
pub mod prediction;
pub mod prepare;
pub mod presets;
pub mod rng;
pub mod runtime;
pub mod sampler;
pub mod schedule;
pub mod serve;
pub mod task;
pub mod tensors;
pub mod tokenizer;
pub mod train;

pub use error::{Error, Result};
