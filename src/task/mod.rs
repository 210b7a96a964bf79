//! The contact-rich insertion task (`docs/task.md`): peg-in-hole physics
//! (`physics`), the depth camera (`sensors`), the RGB camera (`camera`), the
//! closed-loop simulator (`sim`),
//! the scripted force-feedback expert (`expert`) and dataset generation
//! with labelled anomalies (`generate`).

pub mod camera;
pub mod expert;
pub mod generate;
pub mod physics;
pub mod sensors;
pub mod sim;

pub use expert::Expert;
pub use generate::{generate, read_anomaly_labels, AnomalyLabel};
pub use sim::{Observation, SimOptions, Simulator, Step};
