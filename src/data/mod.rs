//! Robot data: ROS 2 MCAP recordings in, forcing's outputs out.
//!
//! `Dataset::load` reads a TOML dataset config (`docs/data.md`), decodes the
//! configured topics of every MCAP episode (`msgs`, `cdr`, `schema`), turns
//! messages into features (`features`, camera frames through `image`), expresses point clouds relative to
//! the end effector where configured (`frame`), aligns them on one clock (`align`)
//! and cuts windows and statistics (`window`). `mcap_out` writes predictions
//! and anomaly scores back as ROS 2 messages.

pub mod align;
pub mod cdr;
pub mod dataset;
pub mod features;
pub mod frame;
pub mod image;
pub mod mcap_in;
pub mod mcap_out;
pub mod msgs;
pub mod schema;
pub mod window;

pub use dataset::{Dataset, Episode, ModalityInfo};
pub use mcap_out::{McapOut, OutKind, OutModality};
pub use window::Windows;
