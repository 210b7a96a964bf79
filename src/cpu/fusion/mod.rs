//! The CPU forward and backward of the fusion front-end (SPEC §9,
//! `crate::fusion`): expert encoders, anchoring, channel-wise fusion and the
//! hyperplane interaction, on the training ops of `cpu::grad`.

mod backward;
mod forward;
pub mod ops;

pub use backward::backward;
pub use forward::{forward, Cache};
