//! The anomaly monitor as a product: an MDF denoiser, its point cloud
//! tokenizer and a calibration, kept together in one folder. Raw anomaly
//! scores (SPEC §4) of different modalities live on different scales (a
//! wide point cloud latent against a one-dimensional reward), so each
//! modality's scores are centred and scaled on held-out clean windows, and
//! an alarm threshold per modality is set at a chosen false-alarm rate on
//! those same entries.

use crate::anomaly::AnomalyOptions;
use crate::error::{Error, Result};
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `format` of a `monitor.json`.
pub const MONITOR_FORMAT: &str = "monitor/1";

/// The folder layout of a monitor.
pub struct MonitorFiles {
    pub dir: PathBuf,
}

impl MonitorFiles {
    pub fn new(dir: &Path) -> MonitorFiles {
        MonitorFiles {
            dir: dir.to_path_buf(),
        }
    }
    pub fn denoiser(&self) -> PathBuf {
        self.dir.join("denoiser.safetensors")
    }
    pub fn tokenizer(&self) -> PathBuf {
        self.dir.join("tokenizer.safetensors")
    }
    pub fn calibration(&self) -> PathBuf {
        self.dir.join("monitor.json")
    }
}

/// One modality's calibration: `(raw − center) / scale` is the calibrated
/// score, and a calibrated score above `threshold` raises an alarm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModalityCalibration {
    pub name: String,
    pub center: f32,
    pub scale: f32,
    pub threshold: f32,
}

/// `monitor.json`: how the monitor scores (window, levels, samples, seed)
/// and its per-modality calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub format: String,
    /// Window length T the scores are computed over.
    pub window: usize,
    /// I, the anomaly levels.
    pub levels: Vec<usize>,
    /// Noise samples per level.
    pub samples: usize,
    pub seed: u64,
    /// The per-entry false-alarm rate the thresholds were set at.
    pub false_alarm: f64,
    /// Held-out clean episodes and windows the calibration was fitted on.
    pub held_out_episodes: usize,
    pub held_out_windows: usize,
    pub modalities: Vec<ModalityCalibration>,
}

/// The `q` quantile of `v` (linear between order statistics); `v` is
/// sorted in place.
fn quantile(v: &mut [f32], q: f64) -> f32 {
    v.sort_by(f32::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let f = (pos - lo as f64) as f32;
    v[lo] + f * (v[hi] - v[lo])
}

impl Calibration {
    /// Fits the calibration to raw scores `[B, T, M]` of clean held-out
    /// windows: per modality the median and 1.4826 × the median absolute
    /// deviation (a standard deviation for Gaussian scores, unmoved by the
    /// heavy upper tail anomaly scores have), then the threshold at the
    /// `1 − false_alarm` quantile of the calibrated clean scores.
    pub fn fit(
        raw: &[f32],
        names: &[String],
        opts: &AnomalyOptions,
        window: usize,
        false_alarm: f64,
        held_out_episodes: usize,
    ) -> Result<Calibration> {
        let m_count = names.len();
        ensure!(m_count > 0, "no modalities to calibrate");
        ensure!(
            false_alarm > 0.0 && false_alarm < 1.0,
            "the false-alarm rate must be in (0, 1), not {false_alarm}"
        );
        ensure!(
            !raw.is_empty() && raw.len().is_multiple_of(m_count * window),
            "calibration scores do not fill whole windows of {window} steps × {m_count} modalities"
        );
        if let Some(i) = raw.iter().position(|v| !v.is_finite()) {
            bail!("calibration score {i} is not finite");
        }
        let mut modalities = Vec::with_capacity(m_count);
        for (m, name) in names.iter().enumerate() {
            let mut v: Vec<f32> = raw.iter().skip(m).step_by(m_count).copied().collect();
            let center = quantile(&mut v, 0.5);
            let mut dev: Vec<f32> = v.iter().map(|x| (x - center).abs()).collect();
            // A constant score (a modality the model reproduces exactly)
            // gets a tiny scale rather than a division by zero.
            let scale = (1.4826 * quantile(&mut dev, 0.5)).max(1e-12);
            let mut cal: Vec<f32> = v.iter().map(|x| (x - center) / scale).collect();
            let threshold = quantile(&mut cal, 1.0 - false_alarm);
            modalities.push(ModalityCalibration {
                name: name.clone(),
                center,
                scale,
                threshold,
            });
        }
        Ok(Calibration {
            format: MONITOR_FORMAT.to_string(),
            window,
            levels: opts.levels.clone(),
            samples: opts.samples,
            seed: opts.seed,
            false_alarm,
            held_out_episodes,
            held_out_windows: raw.len() / (m_count * window),
            modalities,
        })
    }

    /// The anomaly options the monitor scores with (sweep scoring).
    pub fn options(&self) -> AnomalyOptions {
        AnomalyOptions {
            levels: self.levels.clone(),
            scoring: crate::anomaly::Scoring::Sweep,
            samples: self.samples,
            seed: self.seed,
        }
    }

    /// Calibrated scores `[B, T, M]` of raw ones.
    pub fn apply(&self, raw: &[f32]) -> Vec<f32> {
        let m_count = self.modalities.len();
        raw.iter()
            .enumerate()
            .map(|(i, &r)| {
                let c = &self.modalities[i % m_count];
                (r - c.center) / c.scale
            })
            .collect()
    }

    /// 1 where a calibrated score is above its modality's threshold.
    pub fn alarms(&self, calibrated: &[f32]) -> Vec<u8> {
        let m_count = self.modalities.len();
        calibrated
            .iter()
            .enumerate()
            .map(|(i, &s)| (s > self.modalities[i % m_count].threshold) as u8)
            .collect()
    }

    /// Refuses a calibration that does not describe a usable monitor.
    pub fn validate(&self, k: usize) -> Result<()> {
        ensure!(
            self.format == MONITOR_FORMAT,
            "format '{}' is not {MONITOR_FORMAT}",
            self.format
        );
        ensure!(self.window >= 1, "window must be at least 1");
        ensure!(
            self.false_alarm > 0.0 && self.false_alarm < 1.0,
            "false_alarm must be in (0, 1)"
        );
        self.options().validate(k)?;
        for c in &self.modalities {
            ensure!(
                c.center.is_finite()
                    && c.scale.is_finite()
                    && c.scale > 0.0
                    && c.threshold.is_finite(),
                "modality '{}': center, scale and threshold must be finite, the scale positive",
                c.name
            );
        }
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Calibration> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| Error::Msg(format!("{}: bad monitor calibration: {e}", path.display())))
    }

    /// Saves atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("calibration serialises");
        crate::tensors::write_atomic(path, text.as_bytes())
    }
}

/// Localisation and detection counts of one anomaly kind.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct KindResult {
    pub anomalies: usize,
    /// The window's argmax is the anomalous step.
    pub time: usize,
    /// … and the anomalous modality.
    pub time_mod: usize,
    /// An alarm at the anomalous step and modality.
    pub detected: usize,
}

/// The labelled-anomaly file `monitor eval` reads (docs/monitor.md): the
/// episodes of a dataset by file name, each with its anomalies; `task
/// generate --anomalies` writes it as `anomalies.json`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct LabelFile {
    pub episodes: Vec<LabelledEpisode>,
}

/// One episode of a [`LabelFile`]. Its other keys (the generator writes
/// `seed`) are ignored.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct LabelledEpisode {
    /// The episode's file name in the dataset.
    pub file: String,
    pub anomalies: Vec<Label>,
}

/// One labelled anomaly. An unknown key is refused, so that a misspelt
/// `magnitude` fails instead of leaving the anomaly unsized.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Label {
    /// The tick (index into the episode's kept ticks).
    pub step: usize,
    pub modality: String,
    /// Any name anomalies are grouped by.
    pub kind: String,
    /// The anomaly's size in its kind's own unit (optional): `monitor eval`
    /// draws localisation against it.
    #[serde(default)]
    pub magnitude: Option<f64>,
}

impl LabelFile {
    /// Reads a label file; a bad one fails with one line naming the file and
    /// what is wrong (where in it, for bad JSON).
    pub fn load(path: &Path) -> Result<LabelFile> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| Error::Msg(format!("{}: bad anomaly labels: {e}", path.display())))
    }
}

/// One labelled anomaly placed in a scored window.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacedLabel {
    pub window: usize,
    pub t: usize,
    pub m: usize,
    pub kind: String,
    /// The anomaly's size in its kind's unit (newtons of a push, points
    /// moved), where the labels give one.
    pub magnitude: Option<f64>,
}

/// Counts per kind of how the calibrated scores `[B, T, M]` localise
/// `labels`, and how the `alarms` `[B, T, M]` detect them (none counted for
/// a detector without alarms).
pub fn evaluate(
    calibrated: &[f32],
    alarms: Option<&[u8]>,
    steps: usize,
    m_count: usize,
    labels: &[PlacedLabel],
) -> std::collections::BTreeMap<String, KindResult> {
    let argmax = crate::anomaly::localise(calibrated, steps, m_count);
    let mut out: std::collections::BTreeMap<String, KindResult> = Default::default();
    for l in labels {
        let r = out.entry(l.kind.clone()).or_default();
        let (t, m) = argmax[l.window];
        r.anomalies += 1;
        r.time += (t == l.t) as usize;
        r.time_mod += (t == l.t && m == l.m) as usize;
        if let Some(alarms) = alarms {
            r.detected += alarms[(l.window * steps + l.t) * m_count + l.m] as usize;
        }
    }
    out
}

/// One bin of [`magnitude_curve`]: the labels of one kind whose magnitudes
/// lie in `lo..=hi`, as the monitor and the naive detector localise them.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MagnitudeBin {
    pub kind: String,
    pub lo: f64,
    pub hi: f64,
    pub monitor: KindResult,
    pub naive: KindResult,
}

/// Localisation and detection against anomaly size: each kind's labels that
/// carry a magnitude, sorted by it and cut into `bins` bins of (nearly)
/// equal count, so every point of the curve rests on as many anomalies as
/// the others. `naive` is the baseline's scores on the same windows.
pub fn magnitude_curve(
    calibrated: &[f32],
    alarms: &[u8],
    naive: &[f32],
    steps: usize,
    m_count: usize,
    labels: &[PlacedLabel],
    bins: usize,
) -> Vec<MagnitudeBin> {
    let mut kinds: Vec<&str> = labels.iter().map(|l| l.kind.as_str()).collect();
    kinds.sort_unstable();
    kinds.dedup();
    let mut out = Vec::new();
    for kind in kinds {
        let mut sized: Vec<&PlacedLabel> = labels
            .iter()
            .filter(|l| l.kind == kind && l.magnitude.is_some_and(f64::is_finite))
            .collect();
        sized.sort_by(|a, b| a.magnitude.partial_cmp(&b.magnitude).expect("finite"));
        let n = sized.len();
        let k = bins.clamp(1, n.max(1));
        for i in 0..k {
            let part: Vec<PlacedLabel> = sized[i * n / k..(i + 1) * n / k]
                .iter()
                .map(|&l| l.clone())
                .collect();
            let (Some(first), Some(last)) = (part.first(), part.last()) else {
                continue;
            };
            let one = |r: std::collections::BTreeMap<String, KindResult>| {
                r.into_values().next().unwrap_or_default()
            };
            out.push(MagnitudeBin {
                kind: kind.to_string(),
                lo: first.magnitude.expect("sized"),
                hi: last.magnitude.expect("sized"),
                monitor: one(evaluate(calibrated, Some(alarms), steps, m_count, &part)),
                naive: one(evaluate(naive, None, steps, m_count, &part)),
            });
        }
    }
    out
}

/// The naive detector the monitor must beat: each entry of `x [B, T, D]`
/// scored by how far it lies from the nearer of its two neighbouring steps
/// (root mean square over its modality's features), so a one-step jump
/// scores high and the steps beside it do not; at a window's edge, which has
/// one neighbour and cannot tell which of the two moved, half the distance
/// to it. Each modality's scores are then divided by their median over all
/// windows, so that modalities of different scales compete on equal terms.
/// Returns scores `[B, T, M]`.
pub fn neighbour_difference(
    x: &[f32],
    batch: usize,
    steps: usize,
    spans: &[std::ops::Range<usize>],
) -> Vec<f32> {
    let d = spans.last().map_or(0, |s| s.end);
    let m_count = spans.len();
    let mut score = vec![0.0f32; batch * steps * m_count];
    if steps < 2 || batch == 0 {
        return score;
    }
    let at = |b: usize, t: usize| &x[(b * steps + t) * d..(b * steps + t + 1) * d];
    let distance = |u: &[f32], v: &[f32], span: &std::ops::Range<usize>| {
        let sq: f64 = span
            .clone()
            .map(|i| (u[i] as f64 - v[i] as f64).powi(2))
            .sum();
        (sq / span.len().max(1) as f64).sqrt()
    };
    for b in 0..batch {
        for t in 0..steps {
            for (m, span) in spans.iter().enumerate() {
                let here = at(b, t);
                let s = match (t.checked_sub(1), (t + 1 < steps).then_some(t + 1)) {
                    (Some(p), Some(n)) => {
                        distance(here, at(b, p), span).min(distance(here, at(b, n), span))
                    }
                    (Some(o), None) | (None, Some(o)) => 0.5 * distance(here, at(b, o), span),
                    (None, None) => 0.0,
                };
                score[(b * steps + t) * m_count + m] = s as f32;
            }
        }
    }
    for m in 0..m_count {
        let mut v: Vec<f32> = score.iter().skip(m).step_by(m_count).copied().collect();
        let median = quantile(&mut v, 0.5);
        // A modality that never changes (a constant reading) scores 0
        // everywhere and stays 0.
        let scale = if median > 0.0 {
            median
        } else {
            v.iter()
                .copied()
                .fold(0.0f32, f32::max)
                .max(f32::MIN_POSITIVE)
        };
        for s in score.iter_mut().skip(m).step_by(m_count) {
            *s /= scale;
        }
    }
    score
}
