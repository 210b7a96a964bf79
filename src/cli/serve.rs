//! `forcing serve`: a checkpoint (and tokenizers) served over openpi's
//! websocket protocol until SIGINT or SIGTERM (docs/serve.md).

use super::task::RuntimeArgs;
use crate::device::{self, DeviceChoice};
use crate::error::{Error, Result};
use crate::serve::{Policy, ServeOptions, Server};
use crate::tokenizer::Encoders;
use crate::{bail, ensure};
use std::io::Write;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(clap::Args)]
pub struct Args {
    /// The policy to serve (`denoiser/1` or `fdp/1`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Tokenizers the policy was trained with (`pointnet-ae/1`: clients send
    /// raw `[P, 3]` clouds; `patch-ae/1`: raw `[C, H, W]` frames); repeat the
    /// flag for both.
    #[arg(long)]
    tokenizer: Vec<PathBuf>,
    /// Loopback by default; 0.0.0.0 serves every interface.
    #[arg(long, default_value = "127.0.0.1")]
    host: IpAddr,
    /// 0 picks a free port (the listening line says which).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Where the policy runs.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
    /// A file holding the key clients must send as `Authorization: Api-Key <key>`.
    #[arg(long)]
    api_key_file: Option<PathBuf>,
    /// Websocket clients at once; more are refused with 503.
    #[arg(long, default_value_t = 64)]
    max_clients: usize,
    /// The largest frame a client may send (bytes).
    #[arg(long, default_value_t = 1 << 20)]
    max_frame_bytes: usize,
    /// Plans sampled in one batch at most.
    #[arg(long, default_value_t = 64)]
    max_batch: usize,
    /// Seconds a client may stay silent (pings count) before it is closed.
    #[arg(long, default_value_t = 60.0)]
    idle_timeout: f64,
    /// Seed of each connection's first plan; plan i uses seed + i
    /// (`episode_start` with a seed restarts them).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

pub fn run(a: Args) -> Result<()> {
    let choice = DeviceChoice::parse(&a.device)?;
    let enc = Encoders::load(&a.tokenizer)?;
    let any = crate::fdp::load_any(&a.checkpoint)?;
    let model = any.denoiser().clone();
    let opts = a.runtime.options(&model.config, a.seed, Vec::new())?;
    ensure!(
        a.idle_timeout.is_finite() && a.idle_timeout > 0.0 && a.idle_timeout < 1e9,
        "--idle-timeout must be a positive number of seconds, not {}",
        a.idle_timeout
    );
    let serve = ServeOptions {
        api_key: a.api_key_file.as_deref().map(read_key).transpose()?,
        max_clients: a.max_clients,
        max_frame_bytes: a.max_frame_bytes,
        max_batch: a.max_batch,
        idle: Duration::from_secs_f64(a.idle_timeout),
        ..ServeOptions::new(SocketAddr::new(a.host, a.port))
    };
    let prediction = model.config.prediction();
    let policy = Policy::new(&model, enc, opts, prediction)?;
    let server = Server::start(policy, move || device::open_any(any, choice), serve)?;
    server.stop_on_signals()?;
    let mut out = std::io::stdout();
    let _ = writeln!(
        out,
        "forcing serve: listening on ws://{} ({}); SIGINT or SIGTERM drains and stops",
        server.addr(),
        server.device()
    );
    let _ = out.flush();
    server.wait()?;
    eprintln!("forcing serve: stopped");
    Ok(())
}

/// The key in the file, without surrounding whitespace.
fn read_key(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let key = text.trim();
    if key.is_empty() {
        bail!("{}: the API key file is empty", path.display());
    }
    Ok(key.to_string())
}
