//! `forcing data inspect|stats`: what a dataset config reads.

use crate::data::Dataset;
use crate::error::Result;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Episodes, aligned steps and per-modality topic, type, size, messages and gaps, as JSON.
    Inspect {
        /// The dataset config (TOML, docs/data.md).
        #[arg(long)]
        dataset: PathBuf,
    },
    /// Per-modality mean and std over every aligned step, as JSON.
    Stats {
        /// The dataset config (TOML, docs/data.md).
        #[arg(long)]
        dataset: PathBuf,
    },
}

pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Inspect { dataset } => {
            let ds = Dataset::load(&dataset)?;
            println!(
                "{}",
                serde_json::to_string_pretty(&ds.inspect_json()).expect("JSON")
            );
        }
        Command::Stats { dataset } => {
            let ds = Dataset::load(&dataset)?;
            let stats = ds.stats();
            let mut at = 0;
            let mods: Vec<serde_json::Value> = ds
                .modalities()
                .iter()
                .map(|m| {
                    let r = at..at + m.dim;
                    at += m.dim;
                    serde_json::json!({"name": m.name, "dim": m.dim, "mean": &stats.mean[r.clone()], "std": &stats.std[r]})
                })
                .collect();
            println!(
                "{}",
                serde_json::to_string_pretty(
                    &serde_json::json!({"steps": ds.steps(), "modalities": mods})
                )
                .expect("JSON")
            );
        }
    }
    Ok(())
}
