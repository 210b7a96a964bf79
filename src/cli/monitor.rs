//! `forcing monitor train|score|eval`: the anomaly monitor as one folder
//! (denoiser, tokenizer, calibration; `crate::monitor`), trained, calibrated
//! on held-out clean episodes, and run on a dataset.

use super::inputs;
use super::obs_clip::ObsClip;
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::monitor::{Calibration, LabelFile, MonitorFiles, MonitorScoring, PlacedLabel};
use crate::tensors::{self, Out};
use crate::tokenizer::{Encoders, LrSchedule, Tokenizer, TokenizerConfig};
use crate::{bail, ensure};
use std::path::{Path, PathBuf};

/// The monitor's model when no `--config` is given: the shipped monitor's
/// (`assets/demo/monitor.json`), an MDF denoiser over raw observations.
const MONITOR_CONFIG: &str = r#"{"d_model": 256, "n_layers": 4, "n_heads": 8, "mlp_ratio": 4,
    "level_embed_dim": 32, "max_len": 16, "levels": 1000, "prediction": "v_prediction"}"#;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Train a monitor on a dataset's clean episodes: a point cloud tokenizer
    /// when the dataset has clouds and none is given, the denoiser, and a
    /// calibration on held-out episodes; writes the folder --output.
    Train(TrainArgs),
    /// Calibrated anomaly scores, their argmax and alarms for every window of a dataset.
    Score(ScoreArgs),
    /// Localisation (Time, Time-Mod), detection and false alarms against labelled anomalies.
    Eval(EvalArgs),
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Dataset config TOML of clean episodes (the last --holdout of them calibrate).
    #[arg(long)]
    dataset: PathBuf,
    /// The monitor folder to write (denoiser.safetensors, tokenizer.safetensors, monitor.json).
    #[arg(long)]
    output: PathBuf,
    /// A point cloud tokenizer to use instead of training one.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// A trained denoiser (`denoiser/1`) to calibrate instead of training one
    /// (with --tokenizer when the dataset has point clouds).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Model config JSON (default: the shipped monitor's, d_model 256, 4 layers).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Denoiser training steps.
    #[arg(long, default_value_t = 5000)]
    steps: u64,
    /// Tokenizer training steps (when one is trained).
    #[arg(long, default_value_t = 3000)]
    tokenizer_steps: usize,
    /// Windows per training step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Window length T of training and scoring.
    #[arg(long, default_value_t = 10)]
    window: usize,
    /// Fraction of the episodes held out for calibration (the last ones;
    /// with --checkpoint every episode calibrates).
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// Per-entry false-alarm rate the thresholds are set at on held-out episodes.
    #[arg(long, default_value_t = 0.01)]
    false_alarm: f64,
    /// I, comma-separated anomaly noise levels, each in 2..=K.
    #[arg(long, default_value = "10,30,50")]
    levels: String,
    /// Noise samples per level, averaged.
    #[arg(long, default_value_t = 16)]
    samples: usize,
    /// `attributed` (the sweep's step, and the modality at that step the
    /// isolated sweep scores highest, so a corrupted reading does not
    /// implicate the readings taken with it; twice the sweep's cost) or
    /// `sweep` (MDF's argmax).
    #[arg(long, default_value = "attributed")]
    scoring: String,
    /// Seed of the training runs and of the scores' noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the scores are computed.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

#[derive(clap::Args)]
pub struct ScoreArgs {
    /// A folder written by `monitor train`.
    #[arg(long)]
    monitor: PathBuf,
    /// Dataset config TOML to score.
    #[arg(long)]
    dataset: PathBuf,
    /// Window start every this many ticks (default: the monitor's window length).
    #[arg(long)]
    stride: Option<usize>,
    /// Tensors `score [B,T,M]` (calibrated), `argmax [B,2]` (t, m), `window [B,2]`
    /// (episode index, start tick) and `alarm [B,T,M]` (1 above the threshold).
    #[arg(long)]
    output: PathBuf,
    /// Also write the calibrated scores as ROS 2 messages on /forcing/anomaly.
    #[arg(long)]
    output_mcap: Option<PathBuf>,
    /// Also draw the first window's calibrated scores as a PNG heatmap.
    #[arg(long)]
    heatmap: Option<PathBuf>,
    /// Where the scores are computed.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// A folder written by `monitor train`.
    #[arg(long)]
    monitor: PathBuf,
    /// Dataset config TOML with labelled anomalies.
    #[arg(long)]
    dataset: PathBuf,
    /// Labelled anomalies (docs/monitor.md; default: anomalies.json beside the dataset).
    #[arg(long)]
    labels: Option<PathBuf>,
    /// Print the results as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Bins of equal count per kind for localisation against the labels'
    /// `magnitude`.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..=100))]
    bins: u64,
    /// Also draw Time-Mod against magnitude per kind (monitor and naive) as a PNG.
    #[arg(long)]
    curve: Option<PathBuf>,
    /// Also write the scores as `monitor score --output` does.
    #[arg(long)]
    output: Option<PathBuf>,
    /// Where the scores are computed.
    #[arg(long, default_value = "auto", value_parser = super::device_arg::DeviceArg)]
    device: String,
}

pub fn run(c: Command, verbose: bool) -> Result<()> {
    match c {
        Command::Train(a) => train(a, verbose),
        Command::Score(a) => score(a, verbose),
        Command::Eval(a) => eval(a, verbose),
    }
}

fn train(a: TrainArgs, verbose: bool) -> Result<()> {
    ensure!(
        a.holdout > 0.0 && a.holdout < 1.0,
        "--holdout must be a fraction in (0, 1), not {}",
        a.holdout
    );
    ensure!(
        a.false_alarm > 0.0 && a.false_alarm < 1.0,
        "--false-alarm must be a rate in (0, 1), not {}",
        a.false_alarm
    );
    let scoring = MonitorScoring::parse(&a.scoring)?;
    let opts = crate::anomaly::AnomalyOptions {
        levels: super::anomaly::parse_levels(&a.levels)?,
        scoring: crate::anomaly::Scoring::Sweep,
        samples: a.samples,
        seed: a.seed,
    };
    let mut ds = Dataset::load(&a.dataset)?;
    let n = ds.episodes().len();
    // A given denoiser is calibrated on every episode; a trained one on
    // the last --holdout of them, which it never sees.
    let (calib, held_out) = if a.checkpoint.is_some() {
        (ds.clone(), n)
    } else {
        let held_out = ((n as f64 * a.holdout).round() as usize).clamp(1, n.max(2) - 1);
        let calib = ds.split_off(held_out).map_err(|e| {
            Error::Msg(format!(
                "{}: {e}; a monitor needs at least two episodes",
                a.dataset.display()
            ))
        })?;
        (calib, held_out)
    };
    let files = MonitorFiles::new(&a.output);
    std::fs::create_dir_all(&files.dir).map_err(|e| Error::io(&files.dir, e))?;
    let has_clouds = ds.out_modalities().iter().any(|m| m.is_points());
    ensure!(
        a.checkpoint.is_none() || a.tokenizer.is_some() || !has_clouds,
        "--checkpoint on a dataset with point clouds needs the --tokenizer it was trained with"
    );
    let tok = match (&a.tokenizer, has_clouds) {
        (Some(p), _) => Some(Tokenizer::load(p)?),
        (None, false) => None,
        (None, true) => {
            eprintln!(
                "monitor: training a point cloud tokenizer on {} episodes",
                n - held_out
            );
            let (tok, _, _) = super::tokenizer::train_on(
                &ds,
                &a.dataset,
                None,
                TokenizerConfig {
                    z: 32,
                    encoder_mlp: vec![64, 128, 256],
                    encoder_head: vec![128],
                    decoder: vec![128, 256, 256, 128],
                    ..TokenizerConfig::default()
                },
                &super::tokenizer::TrainOptions {
                    steps: a.tokenizer_steps,
                    batch: 16,
                    lr: LrSchedule {
                        start: 1e-3,
                        end: 1e-3,
                    },
                    seed: a.seed,
                    cloud_shift: 0.0,
                    supervise: None,
                },
            )?;
            Some(tok)
        }
    };
    if let Some(t) = &tok {
        t.save(&files.tokenizer())?;
    }
    let enc = Encoders::from(tok);
    match &a.checkpoint {
        Some(ck) => {
            let model = crate::checkpoint::load(ck)?;
            crate::prepare::check_modalities(
                &model.config.modalities,
                &crate::prepare::model_modalities(&ds, &enc),
            )
            .map_err(|e| Error::Msg(format!("{}: {e}", ck.display())))?;
            crate::checkpoint::save(&model, &files.denoiser())?;
        }
        None => train_denoiser(&a, &ds, &enc, &files)?,
    }
    let (model, mut engine) = inputs::open(&files.denoiser(), &a.device, verbose)?;
    opts.validate(model.config.levels)?;
    let w = inputs::from_loaded(&calib, &enc, &model, a.window, a.window)?;
    ensure!(
        w.batch >= 1,
        "the {held_out} held-out episodes hold no window of {} steps",
        a.window
    );
    let spinner = super::progress::spinner(format!(
        "calibrating on {} held-out windows of {held_out} episodes",
        w.batch
    ));
    let raw = engine.anomaly(&w.x, w.batch, w.steps, None, &opts)?;
    let isolated = match scoring {
        MonitorScoring::Sweep => None,
        MonitorScoring::Attributed => {
            let iso = opts.with_scoring(crate::anomaly::Scoring::Isolated);
            Some(engine.anomaly(&w.x, w.batch, w.steps, None, &iso)?.score)
        }
    };
    spinner.finish_and_clear();
    let names: Vec<String> = model
        .config
        .modalities
        .iter()
        .map(|m| m.name.clone())
        .collect();
    let cal = Calibration::fit(
        &raw.score,
        isolated.as_deref(),
        &names,
        &opts,
        a.window,
        a.false_alarm,
        held_out,
    )?;
    cal.save(&files.calibration())?;
    eprintln!(
        "wrote {} (calibrated on {} windows of {held_out} held-out episodes)",
        files.dir.display(),
        cal.held_out_windows
    );
    Ok(())
}

/// Trains the monitor's denoiser into the folder on raw observations (no
/// clip: a clip would hide the very outliers the monitor must find).
fn train_denoiser(a: &TrainArgs, ds: &Dataset, enc: &Encoders, files: &MonitorFiles) -> Result<()> {
    let cfg_json: serde_json::Value = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
            serde_json::from_str(&text)
                .map_err(|e| Error::Msg(format!("{}: bad config: {e}", p.display())))?
        }
        None => serde_json::from_str(MONITOR_CONFIG).expect("the built-in config is JSON"),
    };
    let cfg = super::train::config_for(cfg_json, ds, enc)?;
    let targs = super::train::Args {
        dataset: a.dataset.clone(),
        config: None,
        recipe: None,
        output: files.denoiser(),
        tokenizer: Vec::new(),
        steps: Some(a.steps),
        epochs: None,
        batch: a.batch,
        window: a.window,
        stride: 1,
        lr: 1e-3,
        seed: a.seed,
        resume: false,
        stop_after: None,
        save_every: a.steps.max(1),
        hide: Vec::new(),
        mode_rate: 0.0,
        modes: Vec::new(),
        obs_clip: ObsClip(None),
        cloud_shift: 0.0,
        export_windows: None,
        train_encoder: false,
    };
    super::train::train_on(ds, enc, cfg, &targs)?;
    // The trainer writes its resumable state beside the checkpoint; a
    // monitor folder keeps only what scoring needs.
    let _ = std::fs::remove_file(files.dir.join("denoiser.state.safetensors"));

    Ok(())
}

/// A monitor folder's model on a device, its tokenizer and its calibration.
struct Opened {
    model: crate::model::Denoiser,
    engine: Box<dyn crate::backend::Engine>,
    enc: Encoders,
    cal: Calibration,
}

fn open(dir: &Path, device: &str, verbose: bool) -> Result<Opened> {
    let files = MonitorFiles::new(dir);
    let cal = Calibration::load(&files.calibration())?;
    let (model, engine) = inputs::open(&files.denoiser(), device, verbose)?;
    cal.validate(model.config.levels)
        .map_err(|e| Error::Msg(format!("{}: {e}", files.calibration().display())))?;
    let names: Vec<&str> = model
        .config
        .modalities
        .iter()
        .map(|m| m.name.as_str())
        .collect();
    let cal_names: Vec<&str> = cal.modalities.iter().map(|m| m.name.as_str()).collect();
    ensure!(
        names == cal_names,
        "{}: calibrated for modalities {cal_names:?}, the model has {names:?}",
        files.calibration().display()
    );
    let enc = Encoders::from(if files.tokenizer().exists() {
        Some(Tokenizer::load(&files.tokenizer())?)
    } else {
        None
    });
    Ok(Opened {
        model,
        engine,
        enc,
        cal,
    })
}

/// Calibrated scores and alarms of every window of `ds`, every `stride` ticks.
struct Scored {
    windows: inputs::FromDataset,
    calibrated: Vec<f32>,
    /// An attributed monitor's calibrated isolated scores.
    isolated: Option<Vec<f32>>,
    /// Each window's (t, m) as the monitor localises it.
    argmax: Vec<(usize, usize)>,
    alarms: Vec<u8>,
}

fn score_dataset(o: &mut Opened, ds: &Dataset, stride: usize) -> Result<Scored> {
    let windows = inputs::from_loaded(ds, &o.enc, &o.model, o.cal.window, stride)?;
    ensure!(
        windows.batch >= 1,
        "the dataset holds no window of {} steps",
        o.cal.window
    );
    let spinner = super::progress::spinner(format!("scoring {} windows", windows.batch));
    let (x, b, t) = (&windows.x, windows.batch, windows.steps);
    let raw = o.engine.anomaly(x, b, t, None, &o.cal.options())?;
    let isolated = match o.cal.attribution_options() {
        Some(iso) => {
            let raw = o.engine.anomaly(x, b, t, None, &iso)?;
            o.cal.apply_isolated(&raw.score)
        }
        None => None,
    };
    spinner.finish_and_clear();
    let calibrated = o.cal.apply(&raw.score);
    let alarms = o.cal.alarms(&calibrated);
    let argmax = o.cal.localise(&calibrated, isolated.as_deref(), t);
    Ok(Scored {
        windows,
        calibrated,
        isolated,
        argmax,
        alarms,
    })
}

/// The tensors of `monitor score --output` (docs/monitor.md): calibrated
/// scores, the monitor's argmax, each window's episode and first tick,
/// alarms, and an attributed monitor's calibrated isolated scores.
fn write_scores(path: &Path, s: &Scored, starts: &[usize], m: usize) -> Result<()> {
    let (b, t) = (s.windows.batch, s.windows.steps);
    let argmax: Vec<i32> = s
        .argmax
        .iter()
        .flat_map(|&(t, m)| [t as i32, m as i32])
        .collect();
    let window: Vec<i32> = s
        .windows
        .episode
        .iter()
        .zip(starts)
        .flat_map(|(&e, &start)| [e as i32, start as i32])
        .collect();
    let alarm: Vec<i32> = s.alarms.iter().map(|&v| v as i32).collect();
    let mut out = vec![
        ("score".into(), vec![b, t, m], Out::F32(&s.calibrated)),
        ("argmax".into(), vec![b, 2], Out::I32(&argmax)),
        ("window".into(), vec![b, 2], Out::I32(&window)),
        ("alarm".into(), vec![b, t, m], Out::I32(&alarm)),
    ];
    if let Some(iso) = &s.isolated {
        out.push(("isolated".into(), vec![b, t, m], Out::F32(iso)));
    }
    tensors::write(path, &out, None)
}

/// Each window's first tick as an index into its episode's ticks.
fn start_ticks(ds: &Dataset, w: &inputs::FromDataset) -> Result<Vec<usize>> {
    (0..w.batch)
        .map(|b| {
            let ticks = &ds.episodes()[w.episode[b]].ticks;
            let stamp = w.stamps[b * w.steps];
            ticks.binary_search(&stamp).map_err(|_| {
                Error::Msg(format!(
                    "window {b} starts at {stamp} ns, which is not a tick of its episode"
                ))
            })
        })
        .collect()
}

fn score(a: ScoreArgs, verbose: bool) -> Result<()> {
    let mut o = open(&a.monitor, &a.device, verbose)?;
    let ds = Dataset::load(&a.dataset)?;
    let stride = a.stride.unwrap_or(o.cal.window);
    let s = score_dataset(&mut o, &ds, stride)?;
    let (b, t, m) = (s.windows.batch, s.windows.steps, o.cal.modalities.len());
    let starts = start_ticks(&ds, &s.windows)?;
    write_scores(&a.output, &s, &starts, m)?;
    let names: Vec<String> = o.cal.modalities.iter().map(|c| c.name.clone()).collect();
    if let Some(path) = &a.output_mcap {
        let mut mc = crate::data::McapOut::new()?;
        mc.anomaly(&names, &s.windows.stamps, t, &s.calibrated)?;
        mc.finish(path)?;
    }
    if let Some(path) = &a.heatmap {
        // Rows are modalities, columns steps: the first window, transposed.
        let mut grid = vec![0.0f32; m * t];
        for step in 0..t {
            for mm in 0..m {
                grid[mm * t + step] = s.calibrated[step * m + mm];
            }
        }
        crate::plot::Heatmap {
            title: "Calibrated anomaly scores of the first window",
            values: &grid,
            rows: &names,
            first_step: starts[0],
            col_label: "tick",
            value_label: "calibrated score",
            mark: None,
        }
        .write(path)?;
    }
    let alarms = s.alarms.iter().filter(|&&v| v == 1).count();
    eprintln!(
        "scored {b} windows of {t} steps: {alarms} alarms ({:.2}% of entries)",
        100.0 * alarms as f64 / s.alarms.len() as f64
    );
    Ok(())
}

/// Time-Mod against magnitude, one panel per kind, the monitor beside the
/// naive detector.
fn draw_curve(curve: &[crate::monitor::MagnitudeBin], path: &Path) -> Result<()> {
    let mut kinds: Vec<&str> = curve.iter().map(|c| c.kind.as_str()).collect();
    kinds.dedup();
    ensure!(
        !kinds.is_empty(),
        "--curve: no labelled anomaly with a magnitude falls in a scored window"
    );
    let pct = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
    let panels: Vec<crate::plot::XyPanel> = kinds
        .iter()
        .map(|&kind| {
            let bins: Vec<_> = curve.iter().filter(|c| c.kind == kind).collect();
            let mid = |c: &crate::monitor::MagnitudeBin| 0.5 * (c.lo + c.hi);
            crate::plot::XyPanel {
                x_label: format!("{kind}: magnitude (bin centre)"),
                series: vec![
                    crate::plot::XySeries {
                        name: "monitor".into(),
                        colour: [8, 81, 156],
                        points: bins
                            .iter()
                            .map(|c| (mid(c), pct(c.monitor.time_mod, c.monitor.anomalies)))
                            .collect(),
                    },
                    crate::plot::XySeries {
                        name: "naive".into(),
                        colour: [230, 85, 13],
                        points: bins
                            .iter()
                            .map(|c| (mid(c), pct(c.naive.time_mod, c.naive.anomalies)))
                            .collect(),
                    },
                ],
            }
        })
        .collect();
    crate::plot::xy_panels(
        "anomaly localisation against magnitude",
        "Time-Mod (%)",
        (0.0, 100.0),
        &panels,
        path,
    )
}

fn eval(a: EvalArgs, verbose: bool) -> Result<()> {
    let labels_path = a.labels.clone().unwrap_or_else(|| {
        a.dataset
            .parent()
            .unwrap_or(Path::new("."))
            .join("anomalies.json")
    });
    let labels = LabelFile::load(&labels_path)?;
    // Before the scoring, which takes minutes: a curve needs sized labels.
    ensure!(
        a.curve.is_none()
            || labels
                .episodes
                .iter()
                .any(|e| e.anomalies.iter().any(|l| l.magnitude.is_some())),
        "--curve: no labelled anomaly in {} carries a magnitude",
        labels_path.display()
    );
    let mut o = open(&a.monitor, &a.device, verbose)?;
    let ds = Dataset::load(&a.dataset)?;
    let names: Vec<String> = o.cal.modalities.iter().map(|c| c.name.clone()).collect();
    // Episode index by file name, and which episodes carry anomalies.
    let file_of = |e: &crate::data::Episode| {
        e.path
            .file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default()
    };
    let mut by_file = std::collections::HashMap::new();
    for (i, e) in ds.episodes().iter().enumerate() {
        by_file.insert(file_of(e), i);
    }
    let mut anomalous = vec![false; ds.episodes().len()];
    let mut succeeded = vec![None; ds.episodes().len()];
    let mut wanted = Vec::new();
    for le in &labels.episodes {
        let Some(&e) = by_file.get(&le.file) else {
            bail!(
                "{}: episode '{}' is not in the dataset",
                labels_path.display(),
                le.file
            );
        };
        anomalous[e] |= !le.anomalies.is_empty();
        succeeded[e] = le.success;
        for l in &le.anomalies {
            let Some(m) = names.iter().position(|n| *n == l.modality) else {
                bail!(
                    "{}: '{}' step {}: unknown modality '{}' (the monitor has {})",
                    labels_path.display(),
                    le.file,
                    l.step,
                    l.modality,
                    names.join(", ")
                );
            };
            wanted.push((e, l.step, m, l.kind.clone(), l.magnitude));
        }
    }
    let stride = o.cal.window;
    let s = score_dataset(&mut o, &ds, stride)?;
    let (t, m) = (s.windows.steps, names.len());
    let starts = start_ticks(&ds, &s.windows)?;
    if let Some(path) = &a.output {
        write_scores(path, &s, &starts, m)?;
    }
    let mut placed = Vec::new();
    let mut unplaced = 0;
    for (e, step, mm, kind, magnitude) in wanted {
        match (0..s.windows.batch)
            .find(|&b| s.windows.episode[b] == e && (starts[b]..starts[b] + t).contains(&step))
        {
            Some(b) => placed.push(PlacedLabel {
                window: b,
                t: step - starts[b],
                m: mm,
                kind,
                magnitude,
            }),
            None => unplaced += 1,
        }
    }
    let results = crate::monitor::evaluate(&s.argmax, Some(&s.alarms), t, m, &placed);
    // The baseline on the same windows: localisation only (it has no alarms).
    let spans = o.model.config.spans();
    let naive = crate::monitor::neighbour_difference(&s.windows.x, s.windows.batch, t, &spans);
    let naive = crate::anomaly::localise(&naive, t, m);
    let curve = crate::monitor::magnitude_curve(
        &s.argmax,
        &s.alarms,
        &naive,
        t,
        m,
        &placed,
        a.bins as usize,
    );
    let naive = crate::monitor::evaluate(&naive, None, t, m, &placed);
    if let Some(path) = &a.curve {
        draw_curve(&curve, path)?;
    }
    // False alarms: entries of episodes without anomalies, in all and apart
    // for the clean episodes whose task succeeded and failed, where the labels
    // say.
    let mut clean = [
        FalseAlarms::new(m),
        FalseAlarms::new(m),
        FalseAlarms::new(m),
    ];
    for b in 0..s.windows.batch {
        let e = s.windows.episode[b];
        if !anomalous[e] {
            let w = &s.alarms[b * t * m..(b + 1) * t * m];
            clean[0].add(e, w);
            match succeeded[e] {
                Some(true) => clean[1].add(e, w),
                Some(false) => clean[2].add(e, w),
                None => {}
            }
        }
    }
    let [clean, clean_ok, clean_failed] = clean;
    let false_alarm = clean.rate();
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "kinds": results,
                "naive": naive.iter().map(|(k, r)| (k.clone(), serde_json::json!({
                    "anomalies": r.anomalies, "time": r.time, "time_mod": r.time_mod,
                }))).collect::<serde_json::Map<_, _>>(),
                "magnitude": curve,
                "unplaced": unplaced,
                "chance": 1.0 / (t * m) as f64,
                "false_alarm": false_alarm,
                "false_alarm_by_modality": clean.by_modality(&names),
                "false_alarm_asked": o.cal.false_alarm,
                "clean_succeeded": clean_ok.json(&names),
                "clean_failed": clean_failed.json(&names),
            })
        );
        return Ok(());
    }
    println!(
        "monitor on {} windows of {t} steps × {m} modalities (chance {:.2}%)",
        s.windows.batch,
        100.0 / (t * m) as f64
    );
    println!("| anomaly | count | Time | Time-Mod | detected | naive Time | naive Time-Mod |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let pct = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
    for (kind, r) in &results {
        let n = &naive[kind];
        println!(
            "| {kind} | {} | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.1}% |",
            r.anomalies,
            pct(r.time, r.anomalies),
            pct(r.time_mod, r.anomalies),
            pct(r.detected, r.anomalies),
            pct(n.time, n.anomalies),
            pct(n.time_mod, n.anomalies)
        );
    }
    println!("naive: the neighbour-difference detector on the same windows (docs/monitor.md)");
    if !curve.is_empty() {
        println!();
        println!("| anomaly | magnitude | count | Time-Mod | detected | naive Time-Mod |");
        println!("| --- | --- | --- | --- | --- | --- |");
        for c in &curve {
            let r = &c.monitor;
            println!(
                "| {} | {}–{} | {} | {:.1}% | {:.1}% | {:.1}% |",
                c.kind,
                crate::plot::number(c.lo),
                crate::plot::number(c.hi),
                r.anomalies,
                pct(r.time_mod, r.anomalies),
                pct(r.detected, r.anomalies),
                pct(c.naive.time_mod, c.naive.anomalies)
            );
        }
    }
    if unplaced > 0 {
        println!("{unplaced} labelled anomalies fall outside every scored window (episode tails)");
    }
    match false_alarm {
        Some(f) => {
            println!(
                "false alarms on {} clean episodes: {:.2}% of entries (asked for {:.2}%): {}",
                clean.episodes.len(),
                100.0 * f,
                100.0 * o.cal.false_alarm,
                clean.modality_line(&names)
            );
            if let Some(f) = clean_ok.rate() {
                println!(
                    "  on the {} whose task succeeded: {:.2}%: {}",
                    clean_ok.episodes.len(),
                    100.0 * f,
                    clean_ok.modality_line(&names)
                );
            }
            if let Some(f) = clean_failed.rate() {
                println!(
                    "  on the {} whose task failed: {:.2}%, with an alarm in {} of them",
                    clean_failed.episodes.len(),
                    100.0 * f,
                    clean_failed.alarmed.len()
                );
            }
        }
        None => println!("false alarms: no clean episode in the dataset"),
    }
    Ok(())
}

/// Alarms over the entries of some clean windows, per modality, and which
/// episodes the windows and the alarms fall in.
struct FalseAlarms {
    steps: usize,
    raised: Vec<usize>,
    episodes: std::collections::BTreeSet<usize>,
    alarmed: std::collections::BTreeSet<usize>,
}

impl FalseAlarms {
    fn new(m: usize) -> FalseAlarms {
        FalseAlarms {
            steps: 0,
            raised: vec![0; m],
            episodes: Default::default(),
            alarmed: Default::default(),
        }
    }

    /// One window `[T, M]` of alarms of episode `e`.
    fn add(&mut self, e: usize, window: &[u8]) {
        let m = self.raised.len();
        self.steps += window.len() / m;
        self.episodes.insert(e);
        for (i, &v) in window.iter().enumerate() {
            self.raised[i % m] += v as usize;
        }
        if window.contains(&1) {
            self.alarmed.insert(e);
        }
    }

    /// The fraction of entries raising an alarm; None without entries.
    fn rate(&self) -> Option<f64> {
        let n = self.steps * self.raised.len();
        (n > 0).then(|| self.raised.iter().sum::<usize>() as f64 / n as f64)
    }

    /// Each modality's rate; empty without entries.
    fn by_modality(&self, names: &[String]) -> serde_json::Map<String, serde_json::Value> {
        if self.steps == 0 {
            return Default::default();
        }
        names
            .iter()
            .zip(&self.raised)
            .map(|(n, &r)| (n.clone(), (r as f64 / self.steps as f64).into()))
            .collect()
    }

    fn modality_line(&self, names: &[String]) -> String {
        self.by_modality(names)
            .iter()
            .map(|(n, r)| format!("{n} {:.2}%", 100.0 * r.as_f64().unwrap_or(0.0)))
            .collect::<Vec<_>>()
            .join(", ")
    }

    fn json(&self, names: &[String]) -> serde_json::Value {
        serde_json::json!({
            "episodes": self.episodes.len(),
            "alarmed_episodes": self.alarmed.len(),
            "false_alarm": self.rate(),
            "false_alarm_by_modality": self.by_modality(names),
        })
    }
}
