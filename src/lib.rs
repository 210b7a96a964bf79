//! forcing: Multimodal Diffusion Forcing (MDF) for robot trajectories.
//!
//! One latent diffusion transformer over T×M trajectory windows, with an
//! independent noise level per (timestep, modality). The noise-level matrix
//! turns it into a policy, a world-action model, a dynamics or
//! inverse-dynamics model, a state estimator or an anomaly detector.
//! `docs/SPEC.md` is the contract.
//!
//! The engine comes first and builds alone (`default-features = false`);
//! the GPU backend is the `gpu` feature, the research tools `research` and
//! the command line `cli` (all on by default).

pub mod error;

// The engine.
pub mod anomaly;
pub mod backend;
pub mod checkpoint;
pub mod config;
pub mod cpu;
pub mod data;
pub mod device;
pub mod fdp;
pub mod forward;
pub mod fusion;
pub mod level;
pub mod model;
pub mod monitor;
pub mod prediction;
pub mod prepare;
pub mod rng;
pub mod runtime;
pub mod sampler;
pub mod schedule;
pub mod tensors;
pub mod tokenizer;
pub mod train;

// The GPU backend.
#[cfg(feature = "gpu")]
pub mod gpu;

// The research tools.
#[cfg(feature = "research")]
pub mod bench;
#[cfg(feature = "research")]
pub mod dagger;
#[cfg(feature = "research")]
pub mod dppo;
#[cfg(feature = "research")]
pub mod evaluate;
#[cfg(feature = "research")]
pub mod plot;
#[cfg(feature = "research")]
pub mod presets;
#[cfg(feature = "research")]
pub mod task;

// The policy server.
#[cfg(feature = "serve")]
pub mod serve;

#[cfg(feature = "cli")]
pub mod cli;

pub use error::{Error, Result};
