//! `forcing init`, `forcing inspect`, `forcing convert` and `forcing schedule`.

use crate::checkpoint;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::Denoiser;
use crate::schedule::Schedule;
use crate::tensors::TensorFile;
use std::path::Path;

pub fn init(config: &Path, output: &Path, seed: u64) -> Result<()> {
    let text = std::fs::read_to_string(config).map_err(|e| Error::io(config, e))?;
    let cfg =
        Config::from_json(&text).map_err(|e| Error::Msg(format!("{}: {e}", config.display())))?;
    let model = Denoiser::init(cfg, seed)?;
    checkpoint::save(&model, output)?;
    eprintln!(
        "wrote {} ({} parameters, seed {seed})",
        output.display(),
        model.param_count()
    );
    Ok(())
}

pub fn convert(input: &Path, output: &Path, dtype: &str) -> Result<()> {
    let precision = checkpoint::Precision::parse(dtype)?;
    let model = checkpoint::load(input)?;
    checkpoint::save_as(&model, output, precision)?;
    eprintln!(
        "wrote {} ({} parameters as {dtype})",
        output.display(),
        model.param_count()
    );
    Ok(())
}

pub fn inspect(path: &Path) -> Result<()> {
    let model = checkpoint::load(path)?;
    let file = TensorFile::read(path)?;
    let c = &model.config;
    println!("{}", path.display());
    println!("format      {}", checkpoint::DENOISER_FORMAT);
    println!(
        "model       d_model {}, {} layers, {} heads (d_head {}), mlp {}, level embedding {}, max_len {}",
        c.d_model,
        c.n_layers,
        c.n_heads,
        c.d_head(),
        c.mlp_hidden(),
        c.level_embed_dim,
        c.max_len
    );
    println!(
        "levels      K = {}, prediction {}",
        c.levels,
        c.prediction().name()
    );
    println!("parameters  {}", model.param_count());
    println!(
        "modalities  (D = {}, D_in = {})",
        c.feature_dim(),
        c.token_dim()
    );
    for (m, span) in c.modalities.iter().zip(c.spans()) {
        println!(
            "  {:<16} {:>4}  {:<12} features {}..{}",
            m.name,
            m.dim,
            format!("{:?}", m.role).to_lowercase(),
            span.start,
            span.end
        );
    }
    println!("tensors");
    for (name, t) in &file.tensors {
        let shape: Vec<String> = t.shape.iter().map(|s| s.to_string()).collect();
        println!(
            "  {:<32} {:<5} [{}]",
            name,
            format!("{:?}", t.stored),
            shape.join(", ")
        );
    }
    Ok(())
}

pub fn schedule(levels: usize, steps: usize) -> Result<()> {
    crate::ensure!(levels >= 2, "--levels must be at least 2, got {levels}");
    let s = Schedule::cosine(levels);
    let trail = s.trailing_steps(steps)?;
    let abar: Vec<f64> = s.abar.iter().map(|&a| a as f64).collect();
    println!("{}", serde_json::json!({ "abar": abar, "levels": trail }));
    Ok(())
}
