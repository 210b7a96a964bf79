//! The anomaly monitor as a product: an MDF denoiser, its point cloud
//! tokenizer and a calibration, kept together in one folder. Raw anomaly
//! scores (SPEC §4) of different modalities live on different scales (a
//! wide point cloud latent against a one-dimensional reward), so each
//! modality's scores are centred and scaled on held-out clean windows, and
//! an alarm threshold per modality is set at a chosen false-alarm rate on
//! those same entries. An attributed monitor also runs the isolated sweep
//! (`anomaly::Scoring::Isolated`), calibrated alike, to say which modality
//! of the step the sweep points at is the anomalous one.

use crate::anomaly::{AnomalyOptions, Scoring};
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
    /// How the argmax is found; a file without it is a sweep monitor.
    #[serde(default)]
    pub scoring: MonitorScoring,
    /// The per-entry false-alarm rate the thresholds were set at.
    pub false_alarm: f64,
    /// Held-out clean episodes and windows the calibration was fitted on.
    pub held_out_episodes: usize,
    pub held_out_windows: usize,
    /// The sweep's calibration: scores and alarms.
    pub modalities: Vec<ModalityCalibration>,
    /// The isolated sweep's calibration of an attributed monitor (its
    /// thresholds are not used).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attribution: Option<Vec<ModalityCalibration>>,
}

/// How a monitor localises an anomaly.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MonitorScoring {
    /// MDF's sweep: the argmax of its calibrated scores.
    #[default]
    Sweep,
    /// The step of the sweep's argmax, and at that step the modality whose
    /// isolated-sweep score is highest: the sweep detects (a step's other
    /// readings help judge an entry), the isolated sweep attributes (one bad
    /// reading cannot implicate the readings taken with it).
    Attributed,
}

impl MonitorScoring {
    pub fn parse(s: &str) -> Result<MonitorScoring> {
        match s {
            "sweep" => Ok(MonitorScoring::Sweep),
            "attributed" => Ok(MonitorScoring::Attributed),
            _ => bail!("unknown monitor scoring '{s}' (expected sweep or attributed)"),
        }
    }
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

/// Per modality: the median and 1.4826 × the median absolute deviation of
/// raw scores `[B, T, M]`, and the threshold at the `1 − false_alarm`
/// quantile of the calibrated scores.
fn fit_modalities(
    raw: &[f32],
    names: &[String],
    window: usize,
    false_alarm: f64,
) -> Result<Vec<ModalityCalibration>> {
    let m_count = names.len();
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
    Ok(modalities)
}

/// `(raw − center) / scale` of scores `[B, T, M]`.
fn apply(cal: &[ModalityCalibration], raw: &[f32]) -> Vec<f32> {
    raw.iter()
        .enumerate()
        .map(|(i, &r)| {
            let c = &cal[i % cal.len()];
            (r - c.center) / c.scale
        })
        .collect()
}

impl Calibration {
    /// Fits the calibration to raw scores `[B, T, M]` of clean held-out
    /// windows: per modality the median and 1.4826 × the median absolute
    /// deviation (a standard deviation for Gaussian scores, unmoved by the
    /// heavy upper tail anomaly scores have), then the threshold at the
    /// `1 − false_alarm` quantile of the calibrated clean scores.
    /// `isolated` holds the isolated sweep's raw scores of the same windows
    /// for an attributed monitor.
    #[allow(clippy::too_many_arguments)]
    pub fn fit(
        raw: &[f32],
        isolated: Option<&[f32]>,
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
        let attribution = match isolated {
            Some(iso) => {
                ensure!(
                    iso.len() == raw.len(),
                    "isolated scores cover {} entries, the sweep's {}",
                    iso.len(),
                    raw.len()
                );
                Some(fit_modalities(iso, names, window, false_alarm)?)
            }
            None => None,
        };
        Ok(Calibration {
            format: MONITOR_FORMAT.to_string(),
            window,
            levels: opts.levels.clone(),
            samples: opts.samples,
            seed: opts.seed,
            scoring: if attribution.is_some() {
                MonitorScoring::Attributed
            } else {
                MonitorScoring::Sweep
            },
            false_alarm,
            held_out_episodes,
            held_out_windows: raw.len() / (m_count * window),
            modalities: fit_modalities(raw, names, window, false_alarm)?,
            attribution,
        })
    }

    /// The anomaly options of the sweep the monitor scores with, and of the
    /// isolated sweep an attributed monitor also runs.
    pub fn options(&self) -> AnomalyOptions {
        AnomalyOptions {
            levels: self.levels.clone(),
            scoring: Scoring::Sweep,
            samples: self.samples,
            seed: self.seed,
        }
    }
    pub fn attribution_options(&self) -> Option<AnomalyOptions> {
        (self.scoring == MonitorScoring::Attributed)
            .then(|| self.options().with_scoring(Scoring::Isolated))
    }

    /// Each window's (t, m): the argmax of the calibrated sweep scores, its
    /// modality replaced by the highest calibrated isolated score at that
    /// step when `isolated` is given.
    pub fn localise(
        &self,
        calibrated: &[f32],
        isolated: Option<&[f32]>,
        steps: usize,
    ) -> Vec<(usize, usize)> {
        let m_count = self.modalities.len();
        let mut at = crate::anomaly::localise(calibrated, steps, m_count);
        if let Some(iso) = isolated {
            for (b, (t, m)) in at.iter_mut().enumerate() {
                let row = &iso[(b * steps + *t) * m_count..][..m_count];
                *m = crate::anomaly::localise(row, 1, m_count)[0].1;
            }
        }
        at
    }

    /// Calibrated sweep scores `[B, T, M]` of raw ones.
    pub fn apply(&self, raw: &[f32]) -> Vec<f32> {
        apply(&self.modalities, raw)
    }

    /// Calibrated isolated scores of an attributed monitor.
    pub fn apply_isolated(&self, raw: &[f32]) -> Option<Vec<f32>> {
        self.attribution.as_ref().map(|c| apply(c, raw))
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
        ensure!(
            (self.scoring == MonitorScoring::Attributed) == self.attribution.is_some(),
            "an attributed monitor, and only one, holds an `attribution` calibration"
        );
        self.options().validate(k)?;
        let attribution = self.attribution.iter().flatten();
        ensure!(
            self.attribution
                .as_ref()
                .is_none_or(|a| a.len() == self.modalities.len()
                    && a.iter()
                        .zip(&self.modalities)
                        .all(|(x, y)| x.name == y.name)),
            "the attribution calibration's modalities are not the sweep's"
        );
        for c in self.modalities.iter().chain(attribution) {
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
    /// Whether the episode's task succeeded, where the recording knows: a
    /// failed episode is off the demonstrations' distribution without any
    /// labelled anomaly, so `monitor eval` counts its alarms apart.
    #[serde(default)]
    pub success: Option<bool>,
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

/// Counts per kind of how each window's localised (t, m) finds `labels`,
/// and how the `alarms` `[B, T, M]` detect them (none counted for a
/// detector without alarms).
pub fn evaluate(
    argmax: &[(usize, usize)],
    alarms: Option<&[u8]>,
    steps: usize,
    m_count: usize,
    labels: &[PlacedLabel],
) -> std::collections::BTreeMap<String, KindResult> {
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
/// the others. `monitor` and `naive` are each window's (t, m) as the monitor
/// and the baseline localise it.
pub fn magnitude_curve(
    monitor: &[(usize, usize)],
    alarms: &[u8],
    naive: &[(usize, usize)],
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
                monitor: one(evaluate(monitor, Some(alarms), steps, m_count, &part)),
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
