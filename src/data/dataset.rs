//! A dataset: a TOML config naming MCAP episodes and the topics that become
//! modalities, read, decoded and aligned (`docs/data.md` has the format).

use super::align::{self, Series};
use super::features::{Extractor, ImageOptions, JointField};
use super::frame::{self, valid_bounds, Bounds};
use super::mcap_in;
use super::mcap_out::{OutKind, OutModality};
use super::msgs::{Msg, MsgType, ALL_TYPES};
use super::schema;
use super::window::{self, Windows};
use crate::config::ImageShape;
use crate::config::{Modality, RelativeAxes, Role};
use crate::error::{Error, Result};
use crate::model::Stats;
use crate::{bail, ensure};
use serde::Deserialize;
use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DatasetToml {
    rate_hz: f64,
    episodes: Vec<String>,
    gap_tolerance_s: Option<f64>,
    #[serde(default)]
    modality: Vec<ModalityToml>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModalityToml {
    name: String,
    role: Role,
    topic: String,
    fields: Option<Vec<JointField>>,
    joints: Option<Vec<String>>,
    points: Option<usize>,
    /// An image modality's size to resize to, its channels and source crop.
    width: Option<usize>,
    height: Option<usize>,
    channels: Option<usize>,
    crop: Option<Vec<usize>>,
    /// A PointCloud2 modality's points are taken relative to this
    /// PoseStamped modality's position at the same tick.
    relative_to: Option<String>,
    /// Its x y z, or x y only.
    relative_axes: Option<RelativeAxes>,
    /// A PointCloud2 modality's points outside this box are dropped.
    bounds: Option<Bounds>,
}

/// A configured modality, with what was learned from the files.
#[derive(Clone, Debug)]
pub struct ModalityInfo {
    pub name: String,
    pub role: Role,
    pub topic: String,
    pub msg_type: MsgType,
    pub dim: usize,
    /// The PoseStamped modality whose position the points are relative to.
    pub relative_to: Option<String>,
    /// Which of its coordinates are subtracted.
    pub relative_axes: RelativeAxes,
    /// The box a point cloud is cropped to.
    pub bounds: Option<Bounds>,
    /// A camera modality's frame layout.
    pub image: Option<ImageShape>,
    /// Messages on the topic over all episodes.
    pub messages: usize,
    /// Gaps longer than the tolerance over all episodes (`align.rs`).
    pub gaps: usize,
}

/// One MCAP file, aligned.
#[derive(Clone, Debug)]
pub struct Episode {
    pub path: PathBuf,
    /// Kept tick times (ns, the recording's clock).
    pub ticks: Vec<u64>,
    /// `[ticks, D]` raw features.
    pub data: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct Dataset {
    rate_hz: f64,
    tolerance_ns: u64,
    modalities: Vec<ModalityInfo>,
    episodes: Vec<Episode>,
}

/// Per modality while reading: the TOML entry and, once the first channel
/// on its topic is seen, the type and the extractor.
struct Slot {
    toml: ModalityToml,
    /// Set by the first episode that has the topic; with the file, for errors.
    found: Option<(Extractor, PathBuf)>,
    messages: usize,
    gaps: usize,
}

impl Dataset {
    /// Reads the TOML, expands the episode globs (relative to the TOML's
    /// folder) and reads, decodes and aligns every episode. One line of
    /// progress per episode goes to stderr.
    pub fn load(toml_path: &Path) -> Result<Dataset> {
        Self::load_with(toml_path, true)
    }

    /// `load`, with the progress lines only if `progress` (a server or a
    /// fuzzer reading many datasets has no terminal to show them on).
    pub fn load_with(toml_path: &Path, progress: bool) -> Result<Dataset> {
        let file = toml_path.display();
        let text = std::fs::read_to_string(toml_path).map_err(|e| Error::io(toml_path, e))?;
        let cfg: DatasetToml = match toml::from_str(&text) {
            Ok(c) => c,
            Err(e) => {
                let line = e.span().map(|s| {
                    text.as_bytes()[..s.start.min(text.len())]
                        .iter()
                        .filter(|&&b| b == b'\n')
                        .count()
                        + 1
                });
                let at = line.map(|l| format!(" (line {l})")).unwrap_or_default();
                bail!(
                    "{file}: bad dataset config{at}: {}",
                    e.message().trim().replace('\n', " ")
                );
            }
        };
        // Above 1 GHz two ticks of the nanosecond clock would coincide.
        ensure!(
            cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0 && cfg.rate_hz <= 1e9,
            "{file}: rate_hz must be positive and at most 1e9, got {}",
            cfg.rate_hz
        );
        let tolerance_s = cfg.gap_tolerance_s.unwrap_or(2.0 / cfg.rate_hz);
        ensure!(
            tolerance_s.is_finite() && tolerance_s > 0.0,
            "{file}: gap_tolerance_s must be positive, got {tolerance_s}"
        );
        ensure!(!cfg.modality.is_empty(), "{file}: no [[modality]] tables");
        for (i, m) in cfg.modality.iter().enumerate() {
            ensure!(!m.name.is_empty(), "{file}: modality {i} has an empty name");
            ensure!(
                !cfg.modality[..i].iter().any(|o| o.name == m.name),
                "{file}: modality '{}' appears twice",
                m.name
            );
            ensure!(
                !cfg.modality[..i].iter().any(|o| o.topic == m.topic),
                "{file}: topic {} is used by two modalities",
                m.topic
            );
            if let Some(b) = &m.bounds {
                ensure!(
                    valid_bounds(b),
                    "{file}: modality '{}' has bounds {b:?}, not a box (finite, [[x, y, z] min, [x, y, z] max] with min ≤ max)",
                    m.name
                );
            }
            ensure!(
                m.relative_axes.is_none() || m.relative_to.is_some(),
                "{file}: modality '{}' has relative_axes but no relative_to",
                m.name
            );
            if let Some(r) = &m.relative_to {
                ensure!(
                    cfg.modality.iter().any(|o| &o.name == r && o.relative_to.is_none()),
                    "{file}: modality '{}' is relative_to '{r}', which is not a modality with a position",
                    m.name
                );
            }
        }
        let paths = expand(toml_path, &cfg.episodes)?;
        let mut slots: Vec<Slot> = cfg
            .modality
            .into_iter()
            .map(|toml| Slot {
                toml,
                found: None,
                messages: 0,
                gaps: 0,
            })
            .collect();
        let tolerance_ns = (tolerance_s * 1e9).round() as u64;
        let mut episodes = Vec::with_capacity(paths.len());
        for (i, path) in paths.iter().enumerate() {
            if progress {
                eprintln!(
                    "forcing: reading episode {}/{}: {}",
                    i + 1,
                    paths.len(),
                    path.display()
                );
            }
            let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
            let series = read_episode(path, &bytes, &mut slots)?;
            check_span(path, &series, cfg.rate_hz)?;
            let mut aligned = align::align(&series, cfg.rate_hz, tolerance_ns);
            make_relative(path, &slots, &mut aligned.data)?;
            for ((slot, s), g) in slots.iter_mut().zip(&series).zip(&aligned.gaps) {
                slot.messages += s.stamps.len();
                slot.gaps += g;
            }
            episodes.push(Episode {
                path: path.clone(),
                ticks: aligned.ticks,
                data: aligned.data,
            });
        }
        let modalities = slots
            .into_iter()
            .map(|s| {
                let (ex, _) = s.found.expect("every episode has every topic");
                ModalityInfo {
                    dim: ex.dim().expect("known after the first message"),
                    image: ex.image.as_ref().and_then(|s| s.shape()),
                    relative_to: s.toml.relative_to,
                    relative_axes: s.toml.relative_axes.unwrap_or_default(),
                    bounds: s.toml.bounds,
                    msg_type: ex.ty,
                    name: s.toml.name,
                    role: s.toml.role,
                    topic: s.toml.topic,
                    messages: s.messages,
                    gaps: s.gaps,
                }
            })
            .collect();
        Ok(Dataset {
            rate_hz: cfg.rate_hz,
            tolerance_ns,
            modalities,
            episodes,
        })
    }

    /// Name, dim and role of every modality in TOML order: the `modalities`
    /// of a model config trained on this dataset.
    pub fn modalities(&self) -> Vec<Modality> {
        self.modalities
            .iter()
            .map(|m| Modality {
                name: m.name.clone(),
                dim: m.dim,
                role: m.role,
                relative_to: m.relative_to.clone(),
                relative_axes: m.relative_axes,
                bounds: m.bounds,
                image: m.image,
            })
            .collect()
    }

    /// The modalities as `mcap_out` writes them (point clouds as
    /// PointCloud2, camera frames as Image).
    pub fn out_modalities(&self) -> Vec<OutModality> {
        self.modalities
            .iter()
            .map(|m| OutModality {
                name: m.name.clone(),
                dim: m.dim,
                kind: match (m.msg_type, m.image) {
                    (MsgType::PointCloud2, _) => OutKind::Points,
                    (_, Some(s)) => OutKind::Image(s),
                    _ => OutKind::Vector,
                },
            })
            .collect()
    }

    pub fn modality_info(&self) -> &[ModalityInfo] {
        &self.modalities
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Moves the last `n` episodes into a dataset of their own (the same
    /// modalities and rate), for held-out calibration or validation.
    pub fn split_off(&mut self, n: usize) -> Result<Dataset> {
        ensure!(
            n >= 1 && n < self.episodes.len(),
            "cannot hold out {n} of {} episodes (at least one must stay on each side)",
            self.episodes.len()
        );
        let episodes = self.episodes.split_off(self.episodes.len() - n);
        Ok(Dataset {
            rate_hz: self.rate_hz,
            tolerance_ns: self.tolerance_ns,
            modalities: self.modalities.clone(),
            episodes,
        })
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    pub fn gap_tolerance_ns(&self) -> u64 {
        self.tolerance_ns
    }

    /// D = Σ d_m.
    pub fn dim(&self) -> usize {
        self.modalities.iter().map(|m| m.dim).sum()
    }

    /// Where each modality's raw features sit in a row, in TOML order.
    pub fn spans(&self) -> Vec<Range<usize>> {
        spans(self.modalities.iter().map(|m| m.dim))
    }

    /// Aligned ticks over all episodes.
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.ticks.len()).sum()
    }

    /// Windows of `steps` ticks every `stride` ticks, in raw units.
    pub fn windows(&self, steps: usize, stride: usize) -> Result<Windows> {
        window::windows(
            self.episodes
                .iter()
                .map(|e| (e.ticks.as_slice(), e.data.as_slice())),
            self.dim(),
            steps,
            stride,
        )
    }

    /// Per-feature mean and std over all aligned steps (`window::stats`).
    pub fn stats(&self) -> Stats {
        window::stats(self.episodes.iter().map(|e| e.data.as_slice()), self.dim())
    }

    /// What `forcing data inspect` prints.
    pub fn inspect_json(&self) -> serde_json::Value {
        serde_json::json!({
            "episodes": self.episodes.len(),
            "steps": self.steps(),
            "modalities": self.modalities.iter().map(|m| {
                let mut j = serde_json::json!({
                    "name": m.name,
                    "topic": m.topic,
                    "type": m.msg_type.name(),
                    "dim": m.dim,
                    "messages": m.messages,
                    "gaps": m.gaps,
                });
                if let Some(r) = &m.relative_to {
                    j["relative_to"] = r.as_str().into();
                    if !m.relative_axes.is_xyz() {
                        j["relative_axes"] = m.relative_axes.name().into();
                    }
                }
                if let Some(b) = &m.bounds {
                    j["bounds"] = serde_json::json!(b);
                }
                if let Some(s) = m.image {
                    j["image"] = serde_json::json!({
                        "width": s.width,
                        "height": s.height,
                        "channels": s.channels,
                        "depth": s.depth,
                    });
                }
                j
            }).collect::<Vec<_>>(),
        })
    }
}

/// Every glob, relative to the TOML's folder, in order; each must match.
fn expand(toml_path: &Path, patterns: &[String]) -> Result<Vec<PathBuf>> {
    let file = toml_path.display();
    ensure!(!patterns.is_empty(), "{file}: 'episodes' is empty");
    let dir = toml_path.parent().unwrap_or(Path::new(""));
    let mut out: Vec<PathBuf> = vec![];
    for p in patterns {
        let full = dir.join(p);
        let full_str = full.to_string_lossy();
        let paths = match glob::glob(&full_str) {
            Ok(g) => g,
            Err(e) => bail!("{file}: bad episode glob '{p}': {e}"),
        };
        let mut matched: Vec<PathBuf> = vec![];
        for entry in paths {
            match entry {
                Ok(path) if path.is_file() => matched.push(path),
                Ok(_) => {}
                Err(e) => bail!("{file}: episode glob '{p}': {e}"),
            }
        }
        ensure!(
            !matched.is_empty(),
            "{file}: episode glob '{p}' matches no file"
        );
        matched.sort();
        for m in matched {
            if !out.contains(&m) {
                out.push(m);
            }
        }
    }
    Ok(out)
}

/// Consecutive feature ranges of the given sizes.
fn spans(dims: impl Iterator<Item = usize>) -> Vec<Range<usize>> {
    dims.scan(0, |at, d| {
        let span = *at..*at + d;
        *at += d;
        Some(span)
    })
    .collect()
}

/// Takes each `relative_to` cloud's points relative to its pose modality's
/// position, tick by tick, in the aligned `[ticks, D]` features.
fn make_relative(path: &Path, slots: &[Slot], data: &mut [f32]) -> Result<()> {
    if slots.iter().all(|s| s.toml.relative_to.is_none()) {
        return Ok(());
    }
    let kind = |s: &Slot| s.found.as_ref().expect("every topic seen").0.ty;
    let spans = spans(slots.iter().map(|s| {
        s.found
            .as_ref()
            .and_then(|f| f.0.dim())
            .expect("known after a message")
    }));
    let width = spans.last().map_or(0, |s| s.end);
    for (m, slot) in slots.iter().enumerate() {
        let Some(r) = &slot.toml.relative_to else {
            continue;
        };
        let name = &slot.toml.name;
        let o = slots
            .iter()
            .position(|s| &s.toml.name == r)
            .expect("checked with the TOML");
        ensure!(
            kind(slot) == MsgType::PointCloud2,
            "{}: modality '{name}' is relative_to '{r}' but is a {}, not a PointCloud2",
            path.display(),
            kind(slot).name()
        );
        // A pose's position, or the first three values of a joint vector or
        // an array that a recording uses for the end effector's x y z (a
        // Cartesian hand published as JointState, say).
        ensure!(
            matches!(
                kind(&slots[o]),
                MsgType::PoseStamped | MsgType::JointState | MsgType::Float32MultiArray
            ),
            "{}: modality '{name}' is relative_to '{r}', a {}, not a PoseStamped, JointState or Float32MultiArray",
            path.display(),
            kind(&slots[o]).name()
        );
        ensure!(
            spans[o].len() >= 3,
            "{}: modality '{name}' is relative_to '{r}', which has {} values; its first three must be x y z",
            path.display(),
            spans[o].len()
        );
        let axes = slot.toml.relative_axes.unwrap_or_default();
        for row in data.chunks_exact_mut(width) {
            let at = spans[o].start;
            let origin = [row[at], row[at + 1], row[at + 2]];
            frame::relative_to(&mut row[spans[m].clone()], &origin, axes);
        }
    }
    Ok(())
}

/// Aligned ticks allowed per message read (or `MIN_TICK_CAP` for short
/// episodes): holding a value over 64 ticks is already upsampling far past
/// any topic's rate, and one corrupt stamp (a flipped high bit is centuries
/// of nanoseconds) would otherwise ask `align` for terabytes.
const TICKS_PER_MESSAGE: usize = 64;
const MIN_TICK_CAP: usize = 10_000;

/// Refuses an episode whose stamps span more ticks than its messages can
/// account for (`TICKS_PER_MESSAGE`), before anything is allocated for them.
fn check_span(path: &Path, series: &[Series], rate_hz: f64) -> Result<()> {
    let messages: usize = series.iter().map(|s| s.stamps.len()).sum();
    let cap = messages.saturating_mul(TICKS_PER_MESSAGE).max(MIN_TICK_CAP);
    let ticks = align::span_ticks(series, rate_hz);
    let first = series.iter().filter_map(|s| s.stamps.first()).min();
    let last = series.iter().filter_map(|s| s.stamps.last()).max();
    if let (Some(a), Some(b)) = (first, last) {
        if ticks > cap as f64 {
            bail!(
            "{}: stamps run from {a} to {b} ns, {ticks:.0} ticks at {rate_hz} Hz for {messages} messages \
             (at most {cap}: {TICKS_PER_MESSAGE} per message, or {MIN_TICK_CAP}); a stamp is likely corrupt",
                path.display()
            );
        }
    }
    Ok(())
}

/// Decodes the configured topics of one MCAP file into sorted series.
fn read_episode(path: &Path, bytes: &[u8], slots: &mut [Slot]) -> Result<Vec<Series>> {
    let file = path.display();
    let mut series: Vec<Series> = slots.iter().map(|_| Series::default()).collect();
    // Channel id → the modality on its topic (None: a topic not configured).
    let mut channels: HashMap<u16, Option<usize>> = HashMap::new();
    let mut seen_topics: Vec<String> = vec![];
    // mcap::MessageStream allocates the sizes a corrupt file declares before
    // checking them (mcap 0.26: aborts and `capacity overflow` panics on
    // damaged chunks), so the records are read by `mcap_in`, which checks
    // every length first.
    let name = file.to_string();
    mcap_in::for_each_message(&name, bytes, |ch, msg| {
        let m = match channels.get(&ch.id) {
            Some(&m) => m,
            None => {
                if !seen_topics.contains(&ch.topic) {
                    seen_topics.push(ch.topic.clone());
                }
                let m = slots.iter().position(|s| s.toml.topic == ch.topic);
                if let Some(m) = m {
                    open_channel(path, ch, &mut slots[m])?;
                }
                channels.insert(ch.id, m);
                m
            }
        };
        let Some(m) = m else { return Ok(()) };
        let slot = &mut slots[m];
        let topic = &slot.toml.topic;
        let (ex, _) = slot.found.as_mut().expect("opened above");
        let s = &mut series[m];
        // The message's index on its topic in this file, for errors.
        let k = s.stamps.len();
        let at = |e: Error| Error::Msg(format!("{file}: topic {topic}: message {k}: {e}"));
        let decoded = Msg::decode(ex.ty, msg.data).map_err(at)?;
        let stamp = match decoded.header().map(|h| h.stamp) {
            // A zero header stamp is an unset one (a publisher that never
            // filled it in); the log time is the better clock then.
            Some(t) if t.sec != 0 || t.nanosec != 0 => match t.nanos() {
                Some(ns) => ns,
                None => bail!(
                    "{file}: topic {topic}: header stamp {}.{:09} is before 1970",
                    t.sec,
                    t.nanosec
                ),
            },
            _ => msg.log_time,
        };
        ex.extract(&decoded, &mut s.values).map_err(at)?;
        s.stamps.push(stamp);
        Ok(())
    })?;
    for (slot, s) in slots.iter().zip(series.iter_mut()) {
        let topic = &slot.toml.topic;
        if !seen_topics.contains(topic) {
            let mut have = seen_topics.clone();
            have.sort();
            bail!(
                "{file}: topic {topic} (modality '{}') has no messages here; topics with messages: {}",
                slot.toml.name,
                if have.is_empty() {
                    "none".to_string()
                } else {
                    have.join(", ")
                }
            );
        }
        let (ex, _) = slot.found.as_ref().expect("topic seen");
        s.dim = ex.dim().expect("known after a message");
        s.sort();
    }
    Ok(series)
}

/// Checks a channel on a configured topic and, for the first one, sets the
/// modality's type from its schema.
fn open_channel(path: &Path, ch: &mcap_in::ChannelInfo, slot: &mut Slot) -> Result<()> {
    let file = path.display();
    let topic = &ch.topic;
    ensure!(
        ch.message_encoding == schema::MESSAGE_ENCODING,
        "{file}: topic {topic}: message encoding '{}' is not cdr",
        ch.message_encoding
    );
    let Some(sch) = &ch.schema else {
        bail!("{file}: topic {topic} has no schema");
    };
    let Some(ty) = MsgType::from_name(&sch.name) else {
        let names: Vec<&str> = ALL_TYPES.iter().map(|t| t.name()).collect();
        bail!(
            "{file}: topic {topic} has type {}, which forcing does not read (it reads {})",
            sch.name,
            names.join(", ")
        );
    };
    let text = String::from_utf8_lossy(&sch.data);
    schema::check(ty, &sch.encoding, &text)
        .map_err(|e| Error::Msg(format!("{file}: topic {topic}: {e}")))?;
    match &slot.found {
        Some((ex, first)) if ex.ty != ty => bail!(
            "{file}: topic {topic} has type {}, but {} in {}",
            ty.name(),
            ex.ty.name(),
            first.display()
        ),
        Some(_) => {}
        None => {
            let t = &slot.toml;
            let image = ImageOptions {
                width: t.width,
                height: t.height,
                channels: t.channels,
                crop: t.crop.clone(),
            };
            let ex = Extractor::new(ty, t.fields.clone(), t.joints.clone(), t.points, &image)
                .and_then(|e| e.with_bounds(t.bounds))
                .map_err(|e| {
                    Error::Msg(format!(
                        "{file}: topic {topic} (modality '{}'): {e}",
                        t.name
                    ))
                })?;
            slot.found = Some((ex, path.to_path_buf()));
        }
    }
    Ok(())
}
