//! `forcing init`, `forcing inspect`, `forcing convert` and `forcing schedule`.

use crate::bail;
use crate::checkpoint::{self, FORMAT_KEY};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::Denoiser;
use crate::schedule::Schedule;
use crate::tensors::TensorFile;
use crate::tokenizer::{self, Tokenizer};
use crate::{fdp, train};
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

/// Prints what any file forcing writes holds: its format, the model or
/// run it describes and its tensors. The file is fully checked first (a
/// model is loaded as the commands load it), so a damaged file is refused
/// with the loader's one-line error.
pub fn inspect(path: &Path) -> Result<()> {
    let file = TensorFile::read(path)?;
    let format = match file.metadata.get(FORMAT_KEY) {
        Some(f) => f.clone(),
        None => bail!(
            "{}: no '{FORMAT_KEY}' in the metadata; not a file forcing writes",
            path.display()
        ),
    };
    println!("{}", path.display());
    println!("format      {format}");
    match format.as_str() {
        checkpoint::DENOISER_FORMAT => {
            let model = checkpoint::load(path)?;
            print_model(&model.config, model.param_count());
        }
        fdp::format::FDP_FORMAT => {
            let model = fdp::format::load(path)?;
            print_model(&model.base.config, model.base.param_count());
            print_residual(&model.fdp, model.residual_param_count());
        }
        tokenizer::format::TOKENIZER_FORMAT => {
            let tok = Tokenizer::load(path)?;
            let c = &tok.config;
            println!(
                "tokenizer   point cloud autoencoder: encoder {:?}, head {:?}, z {}, decoder {:?}, {} points per cloud",
                c.encoder_mlp, c.encoder_head, c.z, c.decoder, c.points
            );
            println!("parameters  {}", tok.params.len());
        }
        train::trainer::STATE_FORMAT | fdp::trainer::STATE_FORMAT => {
            let (run, step, shape) = train::state::state_run(&file)?;
            if format == fdp::trainer::STATE_FORMAT {
                let (base, fdp) = fdp::format::split_config(&file)?;
                print_model(&base, crate::model::Layout::denoiser(&base).len);
                let (_, _, layout) = fdp::Fdp::check(&base, &fdp)
                    .map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
                print_residual(&fdp, layout.len);
            } else {
                let text = file
                    .metadata
                    .get("forcing.config")
                    .cloned()
                    .unwrap_or_default();
                let c = Config::from_json(&text)
                    .map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
                print_model(&c, crate::model::Layout::denoiser(&c).len);
            }
            println!(
                "run         step {step} of {}, batch {}, windows [{}, {}, {}]",
                run.total_steps, run.batch, shape[0], shape[1], shape[2]
            );
        }
        other => bail!(
            "{}: format '{other}' is not one forcing writes ({}, {}, {}, {}, {})",
            path.display(),
            checkpoint::DENOISER_FORMAT,
            fdp::format::FDP_FORMAT,
            tokenizer::format::TOKENIZER_FORMAT,
            train::trainer::STATE_FORMAT,
            fdp::trainer::STATE_FORMAT
        ),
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

/// The model lines of `inspect`: sizes, levels and modalities.
fn print_model(c: &Config, params: usize) {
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
    println!("parameters  {params}");
    println!(
        "modalities  (D = {}, D_in = {})",
        c.feature_dim(),
        c.token_dim()
    );
    for (m, span) in c.modalities.iter().zip(c.spans()) {
        let mut extra = String::new();
        if let Some(b) = &m.bounds {
            extra += &format!(", cropped to {:?}–{:?}", b[0], b[1]);
        }
        if let Some(r) = &m.relative_to {
            extra += &format!(", relative to {r}");
            if !m.relative_axes.is_xyz() {
                extra += " in x y";
            }
        }
        if let Some(s) = m.image {
            let kind = if s.depth { "depth" } else { "image" };
            extra += &format!(", {kind} {} × {} × {}", s.channels, s.height, s.width);
        }
        println!(
            "  {:<16} {:>4}  {:<12} features {}..{}{extra}",
            m.name,
            m.dim,
            format!("{:?}", m.role).to_lowercase(),
            span.start,
            span.end
        );
    }
}

/// The FDP lines of `inspect`: what the base never sees and the residual.
fn print_residual(f: &fdp::FdpConfig, params: usize) {
    println!(
        "fdp         base hides {}; residual d_model {}, {} heads, mlp_ratio {}, {params} parameters",
        f.hidden.join(", "),
        f.residual.d_model,
        f.residual.n_heads,
        f.residual.mlp_ratio
    );
}

pub fn schedule(levels: usize, steps: usize) -> Result<()> {
    crate::ensure!(levels >= 2, "--levels must be at least 2, got {levels}");
    let s = Schedule::cosine(levels);
    let trail = s.trailing_steps(steps)?;
    let abar: Vec<f64> = s.abar.iter().map(|&a| a as f64).collect();
    println!("{}", serde_json::json!({ "abar": abar, "levels": trail }));
    Ok(())
}
