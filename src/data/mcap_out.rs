//! forcing's outputs as a ROS 2 MCAP file (schema encoding `ros2msg`,
//! message encoding `cdr`, little-endian), for Foxglove, Lichtblick and the
//! Python `mcap-ros2-support` decoder.
//!
//! Topics (`docs/data.md`):
//! - `/forcing/prediction/{modality}`: one message per window and step,
//!   `std_msgs/msg/Float32MultiArray` with one dimension labelled by the
//!   modality name, `sensor_msgs/msg/PointCloud2` (float32 x y z) for a
//!   point cloud modality, or `sensor_msgs/msg/Image` for a camera modality
//!   (`rgb8` or `mono8` from [0, 1], `32FC1` metres for depth);
//! - `/forcing/anomaly`: one `std_msgs/msg/Float32MultiArray` per window and
//!   step with the M scores, its dimension labelled `modality`; the channel's
//!   metadata `modalities` lists the names in order.
//!
//! Log and publish time are the step's tick time; the MCAP message sequence
//! number is the window's index, so overlapping windows stay apart.

use super::msgs::{Float32MultiArray, Header, Image, Msg, MsgType, PointCloud2, Time};
use super::schema;
use crate::config::{ImageShape, Modality};
use crate::error::{Error, Result};
use crate::{bail, ensure};
use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::path::Path;

pub const PREDICTION_PREFIX: &str = "/forcing/prediction/";
pub const ANOMALY_TOPIC: &str = "/forcing/anomaly";
/// The `header.frame_id` of written point clouds.
pub const FRAME_ID: &str = "forcing";

/// A modality as written: point cloud modalities (`dim` = 3 · points, raw
/// xyz) go out as PointCloud2, camera frames (C × H × W) as Image, the
/// others as Float32MultiArray.
#[derive(Clone, Debug, PartialEq)]
pub struct OutModality {
    pub name: String,
    pub dim: usize,
    pub kind: OutKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutKind {
    Vector,
    Points,
    Image(ImageShape),
}

impl OutModality {
    /// A model's modality as its features are written: a camera frame as an
    /// Image, anything else (point cloud latents included) as an array.
    pub fn of_model(m: &Modality) -> OutModality {
        OutModality {
            name: m.name.clone(),
            dim: m.dim,
            kind: m.image.map_or(OutKind::Vector, OutKind::Image),
        }
    }

    pub fn is_points(&self) -> bool {
        self.kind == OutKind::Points
    }
}

pub struct McapOut {
    writer: mcap::Writer<Cursor<Vec<u8>>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
}

fn mcap_err(e: mcap::McapError) -> Error {
    Error::Msg(format!("writing MCAP: {e}"))
}

impl McapOut {
    pub fn new() -> Result<McapOut> {
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("forcing/", env!("CARGO_PKG_VERSION")))
            .create(Cursor::new(Vec::new()))
            .map_err(mcap_err)?;
        Ok(McapOut {
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
        })
    }

    fn channel(
        &mut self,
        topic: &str,
        ty: MsgType,
        metadata: BTreeMap<String, String>,
    ) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema_id = match self.schemas.get(ty.name()) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer
                    .add_schema(
                        ty.name(),
                        schema::ENCODING,
                        schema::definition(ty).as_bytes(),
                    )
                    .map_err(mcap_err)?;
                self.schemas.insert(ty.name(), id);
                id
            }
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, schema::MESSAGE_ENCODING, &metadata)
            .map_err(mcap_err)?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    fn write(&mut self, channel: u16, window: usize, stamp: u64, msg: &Msg) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: window as u32,
            log_time: stamp,
            publish_time: stamp,
        };
        self.writer
            .write_to_known_channel(&header, &msg.encode(true))
            .map_err(mcap_err)
    }

    /// Sampled values `x [batch, steps, D]` (raw units, modalities
    /// concatenated in order) with `stamps [batch, steps]` in ns.
    pub fn predictions(
        &mut self,
        modalities: &[OutModality],
        stamps: &[u64],
        steps: usize,
        x: &[f32],
    ) -> Result<()> {
        let d: usize = modalities.iter().map(|m| m.dim).sum();
        let batch = shape(stamps, steps, x, d, "predictions")?;
        let mut ids = Vec::with_capacity(modalities.len());
        for m in modalities {
            let ty = match m.kind {
                OutKind::Points => {
                    ensure!(
                        m.dim % 3 == 0,
                        "point cloud modality '{}' has dim {}, not a multiple of 3",
                        m.name,
                        m.dim
                    );
                    MsgType::PointCloud2
                }
                OutKind::Image(s) => {
                    ensure!(
                        m.dim == s.channels * s.width * s.height,
                        "image modality '{}' has dim {}, not {} × {} × {}",
                        m.name,
                        m.dim,
                        s.channels,
                        s.height,
                        s.width
                    );
                    MsgType::Image
                }
                OutKind::Vector => MsgType::Float32MultiArray,
            };
            ids.push(self.channel(
                &format!("{PREDICTION_PREFIX}{}", m.name),
                ty,
                BTreeMap::new(),
            )?);
        }
        for b in 0..batch {
            for t in 0..steps {
                let i = b * steps + t;
                let row = &x[i * d..(i + 1) * d];
                let mut off = 0;
                for (m, &id) in modalities.iter().zip(&ids) {
                    let v = &row[off..off + m.dim];
                    off += m.dim;
                    let msg = match m.kind {
                        OutKind::Points => cloud(stamps[i], v),
                        OutKind::Image(s) => image(stamps[i], s, v),
                        OutKind::Vector => array(&m.name, v),
                    };
                    self.write(id, b, stamps[i], &msg)?;
                }
            }
        }
        Ok(())
    }

    /// Anomaly scores `score [batch, steps, M]` with `stamps [batch, steps]`.
    pub fn anomaly(
        &mut self,
        names: &[String],
        stamps: &[u64],
        steps: usize,
        score: &[f32],
    ) -> Result<()> {
        let batch = shape(stamps, steps, score, names.len(), "anomaly scores")?;
        let meta = BTreeMap::from([("modalities".to_string(), names.join(","))]);
        let id = self.channel(ANOMALY_TOPIC, MsgType::Float32MultiArray, meta)?;
        let m = names.len();
        for b in 0..batch {
            for t in 0..steps {
                let i = b * steps + t;
                self.write(
                    id,
                    b,
                    stamps[i],
                    &array("modality", &score[i * m..(i + 1) * m]),
                )?;
            }
        }
        Ok(())
    }

    /// One raw point cloud (`xyz` = x y z per point) on `topic`.
    pub fn point_cloud(&mut self, topic: &str, stamp: u64, xyz: &[f32]) -> Result<()> {
        ensure!(
            xyz.len().is_multiple_of(3),
            "point cloud of {} values is not x y z triples",
            xyz.len()
        );
        let id = self.channel(topic, MsgType::PointCloud2, BTreeMap::new())?;
        self.write(id, 0, stamp, &cloud(stamp, xyz))
    }

    /// One camera frame (`values` C × H × W as `shape` lays them out) on `topic`.
    pub fn frame(
        &mut self,
        topic: &str,
        stamp: u64,
        shape: crate::config::ImageShape,
        values: &[f32],
    ) -> Result<()> {
        ensure!(
            values.len() == shape.channels * shape.height * shape.width,
            "a frame of {} values is not {} × {} × {}",
            values.len(),
            shape.channels,
            shape.height,
            shape.width
        );
        let id = self.channel(topic, MsgType::Image, BTreeMap::new())?;
        self.write(id, 0, stamp, &image(stamp, shape, values))
    }

    /// Writes the file (through a temporary file and a rename).
    pub fn finish(mut self, path: &Path) -> Result<()> {
        self.writer.finish().map_err(mcap_err)?;
        let bytes = self.writer.into_inner().into_inner();
        crate::tensors::write_atomic(path, &bytes)
    }
}

/// Checks `[batch, steps]` stamps against `[batch, steps, d]` values and
/// returns the batch.
fn shape(stamps: &[u64], steps: usize, values: &[f32], d: usize, what: &str) -> Result<usize> {
    ensure!(steps > 0, "{what}: steps must be positive");
    if !stamps.len().is_multiple_of(steps) || values.len() != stamps.len() * d {
        bail!(
            "{what}: {} values and {} stamps do not make [batch, {steps}, {d}]",
            values.len(),
            stamps.len()
        );
    }
    Ok(stamps.len() / steps)
}

fn array(label: &str, v: &[f32]) -> Msg {
    Msg::Float32MultiArray(Float32MultiArray::vector(label, v))
}

fn cloud(stamp: u64, xyz: &[f32]) -> Msg {
    let points: Vec<[f32; 3]> = xyz.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    let header = Header {
        stamp: Time::from_nanos(stamp),
        frame_id: FRAME_ID.to_string(),
    };
    Msg::PointCloud2(PointCloud2::from_xyz(header, &points))
}

/// A C × H × W frame as a `sensor_msgs/msg/Image`: intensity clamped to
/// [0, 1] and rounded to bytes, depth as float32 metres.
fn image(stamp: u64, s: ImageShape, chw: &[f32]) -> Msg {
    let plane = s.width * s.height;
    let (encoding, bytes) = match (s.depth, s.channels) {
        (true, _) => ("32FC1", 4),
        (false, 3) => ("rgb8", 3),
        _ => ("mono8", 1),
    };
    let mut data = Vec::with_capacity(plane * bytes);
    for p in 0..plane {
        if s.depth {
            data.extend_from_slice(&chw[p].to_le_bytes());
        } else {
            for c in 0..s.channels {
                data.push((chw[c * plane + p].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    Msg::Image(Image {
        header: Header {
            stamp: Time::from_nanos(stamp),
            frame_id: FRAME_ID.to_string(),
        },
        height: s.height as u32,
        width: s.width as u32,
        encoding: encoding.to_string(),
        is_bigendian: 0,
        step: (s.width * bytes) as u32,
        data,
    })
}
