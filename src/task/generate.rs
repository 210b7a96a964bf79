//! Expert demonstrations as ROS 2 MCAP episodes plus a `dataset.toml`, with
//! optional labelled anomalies (`docs/task.md`).

use super::camera::Camera;
use super::expert::Expert;
use super::sensors::{FULL_POINTS, PARTIAL_POINTS};
use super::sim::{Observation, SimOptions, Simulator};
use crate::data::msgs::{
    Float32MultiArray, Header, JointState, Msg, PointCloud2, PoseStamped, Time, WrenchStamped,
};
use crate::data::schema;
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::{bail, ensure};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::path::Path;

/// Stamp of every episode's first tick (ns): fixed so files are reproducible.
pub const START_NS: u64 = 1_700_000_000_000_000_000;
const TICK_NS: u64 = 100_000_000;

pub const TOPIC_PC_PARTIAL: &str = "/camera/points";
pub const TOPIC_PC_FULL: &str = "/privileged/points";
/// The hole relative to the tip (`Observation::hole`), privileged.
pub const TOPIC_HOLE: &str = "/privileged/hole";
pub const TOPIC_WRENCH: &str = "/ft_sensor/wrench";
pub const TOPIC_POSE: &str = "/ee_pose";
pub const TOPIC_GRIPPER: &str = "/gripper/joint_states";
pub const TOPIC_COMMANDED: &str = "/controller/commanded_wrench";
pub const TOPIC_ACTION: &str = "/action";
pub const TOPIC_REWARD: &str = "/reward";
/// The RGB camera's frames (`task generate --rgb`), as a RealSense driver
/// names them.
pub const TOPIC_RGB: &str = "/camera/color/image_raw";
/// The MCAP metadata record holding the anomaly labels, and its key.
pub const ANOMALY_METADATA: &str = "forcing.anomalies";
pub const ANOMALY_KEY: &str = "labels";
/// The JSON sidecar next to the episodes.
pub const ANOMALY_SIDECAR: &str = "anomalies.json";
pub const GRIPPER_JOINT: &str = "gripper";

/// Clutter points written over the partial cloud by an `extra_points` anomaly.
const EXTRA_POINTS: usize = 32;
/// Push anomaly: horizontal force on the peg (N) for one control period,
/// and the std of the additive noise on that tick's wrench (N, N·m).
const PUSH_FORCE: f64 = 15.0;
const PUSH_FORCE_NOISE: f64 = 3.0;
const PUSH_TORQUE_NOISE: f64 = 0.2;
/// Anomalous ticks are drawn in this range (after the expert's perception).
const ANOMALY_TICKS: (u64, u64) = (8, 40);

/// One injected anomaly: the tick (index of the aligned step, 0 = the
/// episode's first observation) and the modality it shows in.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct AnomalyLabel {
    pub step: usize,
    pub modality: String,
    /// `extra_points` or `push`.
    pub kind: String,
}

#[derive(Serialize)]
struct SidecarEpisode {
    file: String,
    seed: u64,
    success: bool,
    anomalies: Vec<AnomalyLabel>,
}

/// One recorded tick: the observation and the action taken on it.
pub struct Tick {
    pub obs: Observation,
    pub action: [f32; 4],
}

pub struct Rollout {
    pub ticks: Vec<Tick>,
    pub success: bool,
    pub anomalies: Vec<AnomalyLabel>,
}

/// The seed of episode `i` of a run seeded `seed`: the i-th draw of
/// `Rng::new(seed)`.
pub fn episode_seeds(seed: u64, episodes: usize) -> Vec<u64> {
    let mut rng = Rng::new(seed);
    (0..episodes).map(|_| rng.next_u64()).collect()
}

/// Runs the expert on the scene of `seed` until the episode ends. The last
/// tick's action is zero (the expert's stop). With `anomalies`, half of the
/// episodes (by a draw from the seed) get one anomaly at a tick in 8..40,
/// if the episode lasts that long.
pub fn rollout(seed: u64, anomalies: bool) -> Result<Rollout> {
    rollout_in(&mut Simulator::new(SimOptions::default())?, seed, anomalies)
}

/// [`rollout`] in `sim` (reset to the scene of `seed`), whose sensor options
/// may hold e.g. a camera calibration error the expert perceives through
/// like a policy.
pub fn rollout_in(sim: &mut Simulator, seed: u64, anomalies: bool) -> Result<Rollout> {
    let mut obs = sim.reset(seed);
    let mut expert = Expert::new(&obs);
    // Anomalies draw from their own stream, so the clean part of an
    // anomalous episode matches the clean episode of the same seed.
    let mut arng = Rng::new(seed ^ 0xA40A_11E5);
    let planned = (anomalies && arng.uniform() < 0.5).then(|| {
        let tick = (ANOMALY_TICKS.0 + arng.below(ANOMALY_TICKS.1 - ANOMALY_TICKS.0)) as usize;
        (tick, arng.uniform() < 0.5)
    });
    let mut labels = vec![];
    let mut ticks = vec![];
    let (mut done, mut success) = (false, false);
    loop {
        let tick = obs.step;
        let label = match planned {
            Some((at, true)) if at == tick => {
                corrupt_points(&mut obs, &mut arng).then_some(("pc_partial", "extra_points"))
            }
            Some((at, false)) if at == tick => {
                corrupt_wrench(&mut obs, &mut arng).then_some(("wrench", "push"))
            }
            // The push acts during the period that ends at the labelled
            // tick, whose wrench measures it.
            Some((at, false)) if at == tick + 1 && !done => {
                let a = 2.0 * std::f64::consts::PI * arng.uniform();
                sim.push_next([PUSH_FORCE * a.cos(), PUSH_FORCE * a.sin(), 0.0])?;
                None
            }
            _ => None,
        };
        if let Some((modality, kind)) = label {
            labels.push(AnomalyLabel {
                step: tick,
                modality: modality.into(),
                kind: kind.into(),
            });
        }
        if done {
            ticks.push(Tick {
                obs,
                action: [0.0; 4],
            });
            break;
        }
        let action = expert.act(&obs);
        let step = sim.step(action)?;
        ticks.push(Tick { obs, action });
        obs = step.obs;
        done = step.done;
        success = step.success;
    }
    Ok(Rollout {
        ticks,
        success,
        anomalies: labels,
    })
}

/// Overwrites the partial cloud's last points with clutter around the
/// peg's tip; false when the tick has no cloud.
fn corrupt_points(obs: &mut Observation, rng: &mut Rng) -> bool {
    let c = [obs.proprio[0], obs.proprio[1], obs.proprio[2]];
    let Some(pc) = obs.pc_partial.as_mut() else {
        return false;
    };
    for q in pc[3 * (PARTIAL_POINTS - EXTRA_POINTS)..].chunks_exact_mut(3) {
        for (v, &ci) in q.iter_mut().zip(&c) {
            *v = ci + (0.1 * (rng.uniform() - 0.5)) as f32;
        }
    }
    true
}

/// Adds noise to the wrench; false when the tick has none.
fn corrupt_wrench(obs: &mut Observation, rng: &mut Rng) -> bool {
    let Some(w) = obs.wrench.as_mut() else {
        return false;
    };
    for (i, v) in w.iter_mut().enumerate() {
        let s = if i < 3 {
            PUSH_FORCE_NOISE
        } else {
            PUSH_TORQUE_NOISE
        };
        *v += (s * rng.normal()) as f32;
    }
    true
}

/// The dataset config written next to the episodes (docs/data.md format).
pub fn dataset_toml() -> String {
    dataset_toml_over(&["episode_*.mcap"])
}

/// `dataset_toml` over other episode globs (relative to the TOML's folder).
pub fn dataset_toml_over(globs: &[&str]) -> String {
    let episodes = globs
        .iter()
        .map(|g| format!("{g:?}"))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        r#"# forcing task: peg-in-hole episodes (docs/task.md).
rate_hz = 10.0
episodes = [{episodes}]

[[modality]]
name = "pc_partial"
role = "observation"
topic = "{TOPIC_PC_PARTIAL}"
points = {PARTIAL_POINTS}
# points minus the tip's position: the hole as the peg sees it
relative_to = "proprio"

[[modality]]
name = "pc_full"
role = "privileged"
topic = "{TOPIC_PC_FULL}"
points = {FULL_POINTS}
relative_to = "proprio"

[[modality]]
name = "wrench"
role = "observation"
topic = "{TOPIC_WRENCH}"

[[modality]]
name = "proprio"
role = "observation"
topic = "{TOPIC_POSE}"

[[modality]]
name = "action"
role = "action"
topic = "{TOPIC_ACTION}"

[[modality]]
name = "reward"
role = "reward"
topic = "{TOPIC_REWARD}"
"#
    )
}

/// The same episodes with the RGB camera's frames as an `rgb` observation
/// of `width` × `height` (recorded by `task generate --rgb`).
pub fn dataset_rgb_toml(width: usize, height: usize) -> String {
    format!(
        r#"{}
[[modality]]
name = "rgb"
role = "observation"
topic = "{TOPIC_RGB}"
width = {width}
height = {height}
"#,
        dataset_toml()
    )
}

/// The same episodes with the actor's senses as modalities of their own, for
/// multisensory fusion (SPEC §9, docs/fusion.md): besides the wrench and the
/// end-effector pose, the gripper's opening and grip effort, and the
/// compliant controller's commanded wrench.
pub fn dataset_senses_toml() -> String {
    let base = dataset_toml();
    let (head, tail) = base.split_at(
        base.find("[[modality]]\nname = \"action\"")
            .expect("the action table"),
    );
    format!(
        r#"{head}[[modality]]
name = "gripper"
role = "observation"
topic = "{TOPIC_GRIPPER}"
fields = ["position", "effort"]

[[modality]]
name = "commanded"
role = "observation"
topic = "{TOPIC_COMMANDED}"

{tail}"#
    )
}

fn mcap_err(e: mcap::McapError) -> Error {
    Error::Msg(format!("writing MCAP: {e}"))
}

/// A ROS 2 MCAP writer with one channel per topic.
struct Writer {
    w: mcap::Writer<Cursor<Vec<u8>>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<&'static str, u16>,
    seq: u32,
}

impl Writer {
    fn new() -> Result<Writer> {
        let w = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("forcing/", env!("CARGO_PKG_VERSION")))
            .create(Cursor::new(Vec::new()))
            .map_err(mcap_err)?;
        Ok(Writer {
            w,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            seq: 0,
        })
    }

    fn write(&mut self, topic: &'static str, stamp: u64, msg: &Msg) -> Result<()> {
        let ty = msg.msg_type();
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema_id = match self.schemas.get(ty.name()) {
                    Some(&s) => s,
                    None => {
                        let s = self
                            .w
                            .add_schema(
                                ty.name(),
                                schema::ENCODING,
                                schema::definition(ty).as_bytes(),
                            )
                            .map_err(mcap_err)?;
                        self.schemas.insert(ty.name(), s);
                        s
                    }
                };
                let c = self
                    .w
                    .add_channel(schema_id, topic, schema::MESSAGE_ENCODING, &BTreeMap::new())
                    .map_err(mcap_err)?;
                self.channels.insert(topic, c);
                c
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: stamp,
            publish_time: stamp,
        };
        self.seq += 1;
        self.w
            .write_to_known_channel(&header, &msg.encode(true))
            .map_err(mcap_err)
    }
}

fn header(stamp: u64, frame: &str) -> Header {
    Header {
        stamp: Time::from_nanos(stamp),
        frame_id: frame.to_string(),
    }
}

fn cloud(stamp: u64, xyz: &[f32]) -> Msg {
    let pts: Vec<[f32; 3]> = xyz.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    Msg::PointCloud2(PointCloud2::from_xyz(header(stamp, "world"), &pts))
}

fn wrench(stamp: u64, frame: &str, w: &[f32; 6]) -> Msg {
    let v = w.map(|x| x as f64);
    Msg::WrenchStamped(WrenchStamped {
        header: header(stamp, frame),
        force: [v[0], v[1], v[2]],
        torque: [v[3], v[4], v[5]],
    })
}

/// The MCAP bytes of one rollout. `labels`: the metadata record, written
/// when generating with anomalies (an empty list for a clean episode).
pub(crate) fn episode_bytes(r: &Rollout, labels: Option<&[AnomalyLabel]>) -> Result<Vec<u8>> {
    let mut w = Writer::new()?;
    for (k, t) in r.ticks.iter().enumerate() {
        let stamp = START_NS + k as u64 * TICK_NS;
        let o = &t.obs;
        if let Some(pc) = &o.pc_partial {
            w.write(TOPIC_PC_PARTIAL, stamp, &cloud(stamp, pc))?;
        }
        w.write(TOPIC_PC_FULL, stamp, &cloud(stamp, &o.pc_full))?;
        if let Some(f) = &o.wrench {
            w.write(TOPIC_WRENCH, stamp, &wrench(stamp, "world", f))?;
        }
        let p = o.proprio.map(|v| v as f64);
        w.write(
            TOPIC_POSE,
            stamp,
            &Msg::PoseStamped(PoseStamped {
                header: header(stamp, "world"),
                position: [p[0], p[1], p[2]],
                orientation: [p[3], p[4], p[5], p[6]],
            }),
        )?;
        w.write(
            TOPIC_GRIPPER,
            stamp,
            &Msg::JointState(JointState {
                header: header(stamp, ""),
                name: vec![GRIPPER_JOINT.to_string()],
                position: vec![o.gripper[0] as f64],
                velocity: vec![0.0],
                effort: vec![o.gripper[1] as f64],
            }),
        )?;
        w.write(
            TOPIC_COMMANDED,
            stamp,
            &wrench(stamp, "world", &o.commanded_wrench),
        )?;
        w.write(
            TOPIC_ACTION,
            stamp,
            &Msg::Float32MultiArray(Float32MultiArray::vector("dx,dy,dz,dyaw", &t.action)),
        )?;
        w.write(TOPIC_REWARD, stamp, &Msg::Float32(o.progress))?;
        w.write(
            TOPIC_HOLE,
            stamp,
            &Msg::Float32MultiArray(Float32MultiArray::vector("dx,dy,dz", &o.hole)),
        )?;
        if let Some(rgb) = &o.rgb {
            let frame = rgb.to_image(header(stamp, "camera_color_optical_frame"));
            w.write(TOPIC_RGB, stamp, &Msg::Image(frame))?;
        }
    }
    if let Some(labels) = labels {
        let json = serde_json::to_string(labels)
            .map_err(|e| Error::Msg(format!("anomaly labels: {e}")))?;
        w.w.write_metadata(&mcap::records::Metadata {
            name: ANOMALY_METADATA.to_string(),
            metadata: BTreeMap::from([(ANOMALY_KEY.to_string(), json)]),
        })
        .map_err(mcap_err)?;
    }
    w.w.finish().map_err(mcap_err)?;
    Ok(w.w.into_inner().into_inner())
}

/// What `generate` records besides clean expert episodes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DemoOptions {
    /// Inject labelled anomalies in half the episodes (`anomalies.json`).
    pub anomalies: bool,
    /// Std (m) of the partial cloud's per-episode translation, as
    /// `task eval --pc-noise` applies it: demonstrations under calibration
    /// error, perceived and searched through by the expert.
    pub pc_noise: f64,
    /// Record the RGB camera's frames (`TOPIC_RGB`) and `dataset_rgb.toml`.
    pub camera: Option<Camera>,
}

/// Writes `episodes` expert episodes seeded from `seed` into `out_dir`
/// (created if missing): `episode_0000.mcap`, …, `dataset.toml` and, with
/// `opts.anomalies`, `anomalies.json`. One progress line per episode goes to
/// stderr. Returns the number of successful episodes.
pub fn generate(episodes: usize, seed: u64, out_dir: &Path, opts: &DemoOptions) -> Result<usize> {
    ensure!(episodes > 0, "--episodes must be positive");
    // A bad option is refused before anything is written.
    let mut sim = Simulator::new(SimOptions {
        pc_noise: opts.pc_noise,
        camera: opts.camera,
        ..SimOptions::default()
    })?;
    let anomalies = opts.anomalies;
    std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    let mut sidecar = vec![];
    let mut successes = 0;
    for (i, s) in episode_seeds(seed, episodes).into_iter().enumerate() {
        let r = rollout_in(&mut sim, s, anomalies)?;
        let file = format!("episode_{i:04}.mcap");
        let bytes = episode_bytes(&r, anomalies.then_some(r.anomalies.as_slice()))?;
        crate::tensors::write_atomic(&out_dir.join(&file), &bytes)?;
        successes += r.success as usize;
        eprintln!(
            "forcing: episode {}/{episodes}: {} steps, {}{}",
            i + 1,
            r.ticks.len(),
            if r.success { "inserted" } else { "failed" },
            if r.anomalies.is_empty() {
                String::new()
            } else {
                format!(", {} anomaly", r.anomalies.len())
            }
        );
        sidecar.push(SidecarEpisode {
            file,
            seed: s,
            success: r.success,
            anomalies: r.anomalies,
        });
    }
    crate::tensors::write_atomic(&out_dir.join("dataset.toml"), dataset_toml().as_bytes())?;
    crate::tensors::write_atomic(
        &out_dir.join("dataset_senses.toml"),
        dataset_senses_toml().as_bytes(),
    )?;
    if let Some(cam) = opts.camera {
        crate::tensors::write_atomic(
            &out_dir.join("dataset_rgb.toml"),
            dataset_rgb_toml(cam.width(), cam.height()).as_bytes(),
        )?;
    }
    if anomalies {
        let json = serde_json::to_string_pretty(&serde_json::json!({ "episodes": sidecar }))
            .map_err(|e| Error::Msg(format!("anomaly labels: {e}")))?;
        crate::tensors::write_atomic(&out_dir.join(ANOMALY_SIDECAR), json.as_bytes())?;
    }
    Ok(successes)
}

/// The anomaly labels stored in a generated episode's MCAP metadata record
/// `forcing.anomalies` (key `labels`, a JSON list).
pub fn read_anomaly_labels(path: &Path) -> Result<Vec<AnomalyLabel>> {
    let file = path.display();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // Read with the bounds-checked reader: mcap's LinearReader allocates the
    // sizes a damaged file declares (`data::mcap_in` has the story).
    let name = file.to_string();
    let mut labels = None;
    crate::data::mcap_in::read(&name, &bytes, |_, rec| {
        if let crate::data::mcap_in::Record::Metadata(m) = rec {
            if m.name == ANOMALY_METADATA && labels.is_none() {
                let Some((_, json)) = m.metadata.iter().find(|(k, _)| *k == ANOMALY_KEY) else {
                    bail!("{file}: metadata '{ANOMALY_METADATA}' has no '{ANOMALY_KEY}' key");
                };
                let parsed: Vec<AnomalyLabel> = serde_json::from_str(json)
                    .map_err(|e| Error::Msg(format!("{file}: bad anomaly labels: {e}")))?;
                labels = Some(parsed);
            }
        }
        Ok(())
    })?;
    if let Some(l) = labels {
        return Ok(l);
    }
    bail!("{file}: no '{ANOMALY_METADATA}' metadata record (generated without --anomalies?)")
}
