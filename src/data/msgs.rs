//! The eight ROS 2 message types forcing reads and writes, decoded from and
//! encoded to CDR (`cdr.rs`), with their features.

use super::cdr;
use crate::bail;
use crate::error::Result;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch; `None` before it (a stamp forcing cannot
    /// place on an MCAP log-time axis).
    pub fn nanos(self) -> Option<u64> {
        let ns = self.sec as i64 * 1_000_000_000 + self.nanosec as i64;
        u64::try_from(ns).ok()
    }

    pub fn from_nanos(ns: u64) -> Time {
        Time {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/msg/PointField` datatype codes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

#[derive(Clone, Debug, PartialEq)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: Vec<u8>,
    pub is_dense: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct WrenchStamped {
    pub header: Header,
    pub force: [f64; 3],
    pub torque: [f64; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PoseStamped {
    pub header: Header,
    pub position: [f64; 3],
    /// x, y, z, w as in `geometry_msgs/msg/Quaternion`.
    pub orientation: [f64; 4],
}

#[derive(Clone, Debug, PartialEq)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Float32MultiArray {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
    pub data: Vec<f32>,
}

impl Float32MultiArray {
    /// A one-dimensional array whose dimension is labelled `label` (the
    /// components' names, or what they index).
    pub fn vector(label: &str, v: &[f32]) -> Float32MultiArray {
        Float32MultiArray {
            dim: vec![MultiArrayDimension {
                label: label.to_string(),
                size: v.len() as u32,
                stride: v.len() as u32,
            }],
            data_offset: 0,
            data: v.to_vec(),
        }
    }
}

/// `sensor_msgs/msg/Image`: `height` rows of `step` bytes, pixels in
/// `encoding` (`image.rs` reads the encodings forcing knows).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/CompressedImage`: a JPEG or PNG file in `data`.
#[derive(Clone, Debug, PartialEq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MsgType {
    PointCloud2,
    WrenchStamped,
    JointState,
    PoseStamped,
    Float32MultiArray,
    Float32,
    Image,
    CompressedImage,
}

pub const ALL_TYPES: [MsgType; 8] = [
    MsgType::PointCloud2,
    MsgType::WrenchStamped,
    MsgType::JointState,
    MsgType::PoseStamped,
    MsgType::Float32MultiArray,
    MsgType::Float32,
    MsgType::Image,
    MsgType::CompressedImage,
];

impl MsgType {
    /// The ROS 2 name, as rosbag2 writes it in a schema record.
    pub fn name(self) -> &'static str {
        match self {
            MsgType::PointCloud2 => "sensor_msgs/msg/PointCloud2",
            MsgType::WrenchStamped => "geometry_msgs/msg/WrenchStamped",
            MsgType::JointState => "sensor_msgs/msg/JointState",
            MsgType::PoseStamped => "geometry_msgs/msg/PoseStamped",
            MsgType::Float32MultiArray => "std_msgs/msg/Float32MultiArray",
            MsgType::Float32 => "std_msgs/msg/Float32",
            MsgType::Image => "sensor_msgs/msg/Image",
            MsgType::CompressedImage => "sensor_msgs/msg/CompressedImage",
        }
    }

    /// Accepts `pkg/msg/Type` and the short `pkg/Type` some tools write.
    pub fn from_name(name: &str) -> Option<MsgType> {
        let full = match name.split('/').collect::<Vec<_>>()[..] {
            [pkg, ty] => format!("{pkg}/msg/{ty}"),
            _ => name.to_string(),
        };
        ALL_TYPES.into_iter().find(|t| t.name() == full)
    }

    /// Whether the message carries a `std_msgs/Header` (and so a stamp).
    pub fn has_header(self) -> bool {
        !matches!(self, MsgType::Float32MultiArray | MsgType::Float32)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Msg {
    PointCloud2(PointCloud2),
    WrenchStamped(WrenchStamped),
    JointState(JointState),
    PoseStamped(PoseStamped),
    Float32MultiArray(Float32MultiArray),
    Float32(f32),
    Image(Image),
    CompressedImage(CompressedImage),
}

impl Msg {
    pub fn msg_type(&self) -> MsgType {
        match self {
            Msg::PointCloud2(_) => MsgType::PointCloud2,
            Msg::WrenchStamped(_) => MsgType::WrenchStamped,
            Msg::JointState(_) => MsgType::JointState,
            Msg::PoseStamped(_) => MsgType::PoseStamped,
            Msg::Float32MultiArray(_) => MsgType::Float32MultiArray,
            Msg::Float32(_) => MsgType::Float32,
            Msg::Image(_) => MsgType::Image,
            Msg::CompressedImage(_) => MsgType::CompressedImage,
        }
    }

    pub fn header(&self) -> Option<&Header> {
        match self {
            Msg::PointCloud2(m) => Some(&m.header),
            Msg::WrenchStamped(m) => Some(&m.header),
            Msg::JointState(m) => Some(&m.header),
            Msg::PoseStamped(m) => Some(&m.header),
            Msg::Image(m) => Some(&m.header),
            Msg::CompressedImage(m) => Some(&m.header),
            Msg::Float32MultiArray(_) | Msg::Float32(_) => None,
        }
    }

    pub fn decode(ty: MsgType, bytes: &[u8]) -> Result<Msg> {
        let mut r = cdr::Reader::new(bytes)?;
        let r = &mut r;
        Ok(match ty {
            MsgType::PointCloud2 => {
                let header = read_header(r)?;
                let height = r.u32()?;
                let width = r.u32()?;
                let n = r.count(4 + 4 + 1 + 4)?;
                let mut fields = Vec::with_capacity(n);
                for _ in 0..n {
                    fields.push(PointField {
                        name: r.string()?,
                        offset: r.u32()?,
                        datatype: r.u8()?,
                        count: r.u32()?,
                    });
                }
                Msg::PointCloud2(PointCloud2 {
                    header,
                    height,
                    width,
                    fields,
                    is_bigendian: r.bool()?,
                    point_step: r.u32()?,
                    row_step: r.u32()?,
                    data: r.bytes()?,
                    is_dense: r.bool()?,
                })
            }
            MsgType::WrenchStamped => Msg::WrenchStamped(WrenchStamped {
                header: read_header(r)?,
                force: [r.f64()?, r.f64()?, r.f64()?],
                torque: [r.f64()?, r.f64()?, r.f64()?],
            }),
            MsgType::JointState => Msg::JointState(JointState {
                header: read_header(r)?,
                name: r.seq_string()?,
                position: r.seq_f64()?,
                velocity: r.seq_f64()?,
                effort: r.seq_f64()?,
            }),
            MsgType::PoseStamped => Msg::PoseStamped(PoseStamped {
                header: read_header(r)?,
                position: [r.f64()?, r.f64()?, r.f64()?],
                orientation: [r.f64()?, r.f64()?, r.f64()?, r.f64()?],
            }),
            MsgType::Float32MultiArray => {
                let n = r.count(4 + 4 + 4)?;
                let mut dim = Vec::with_capacity(n);
                for _ in 0..n {
                    dim.push(MultiArrayDimension {
                        label: r.string()?,
                        size: r.u32()?,
                        stride: r.u32()?,
                    });
                }
                Msg::Float32MultiArray(Float32MultiArray {
                    dim,
                    data_offset: r.u32()?,
                    data: r.seq_f32()?,
                })
            }
            MsgType::Float32 => Msg::Float32(r.f32()?),
            MsgType::Image => Msg::Image(Image {
                header: read_header(r)?,
                height: r.u32()?,
                width: r.u32()?,
                encoding: r.string()?,
                is_bigendian: r.u8()?,
                step: r.u32()?,
                data: r.bytes()?,
            }),
            MsgType::CompressedImage => Msg::CompressedImage(CompressedImage {
                header: read_header(r)?,
                format: r.string()?,
                data: r.bytes()?,
            }),
        })
    }

    pub fn encode(&self, little: bool) -> Vec<u8> {
        let mut writer = cdr::Writer::new(little);
        let w = &mut writer;
        match self {
            Msg::PointCloud2(m) => {
                write_header(w, &m.header);
                w.u32(m.height);
                w.u32(m.width);
                w.u32(m.fields.len() as u32);
                for f in &m.fields {
                    w.string(&f.name);
                    w.u32(f.offset);
                    w.u8(f.datatype);
                    w.u32(f.count);
                }
                w.bool(m.is_bigendian);
                w.u32(m.point_step);
                w.u32(m.row_step);
                w.bytes(&m.data);
                w.bool(m.is_dense);
            }
            Msg::WrenchStamped(m) => {
                write_header(w, &m.header);
                m.force.iter().chain(&m.torque).for_each(|&v| w.f64(v));
            }
            Msg::JointState(m) => {
                write_header(w, &m.header);
                w.seq_string(&m.name);
                w.seq_f64(&m.position);
                w.seq_f64(&m.velocity);
                w.seq_f64(&m.effort);
            }
            Msg::PoseStamped(m) => {
                write_header(w, &m.header);
                m.position
                    .iter()
                    .chain(&m.orientation)
                    .for_each(|&v| w.f64(v));
            }
            Msg::Float32MultiArray(m) => {
                w.u32(m.dim.len() as u32);
                for d in &m.dim {
                    w.string(&d.label);
                    w.u32(d.size);
                    w.u32(d.stride);
                }
                w.u32(m.data_offset);
                w.seq_f32(&m.data);
            }
            Msg::Float32(v) => w.f32(*v),
            Msg::Image(m) => {
                write_header(w, &m.header);
                w.u32(m.height);
                w.u32(m.width);
                w.string(&m.encoding);
                w.u8(m.is_bigendian);
                w.u32(m.step);
                w.bytes(&m.data);
            }
            Msg::CompressedImage(m) => {
                write_header(w, &m.header);
                w.string(&m.format);
                w.bytes(&m.data);
            }
        }
        writer.finish()
    }
}

fn read_header(r: &mut cdr::Reader<'_>) -> Result<Header> {
    Ok(Header {
        stamp: Time {
            sec: r.i32()?,
            nanosec: r.u32()?,
        },
        frame_id: r.string()?,
    })
}

fn write_header(w: &mut cdr::Writer, h: &Header) {
    w.i32(h.stamp.sec);
    w.u32(h.stamp.nanosec);
    w.string(&h.frame_id);
}

impl PointCloud2 {
    /// The finite xyz points in storage order (row by row), read from the
    /// `x`, `y`, `z` fields at their offsets and datatypes. Points with a
    /// NaN or infinite coordinate (the holes of a non-dense cloud) are skipped.
    pub fn xyz(&self) -> Result<Vec<[f32; 3]>> {
        let mut at = [(0usize, 0u8); 3];
        for (slot, axis) in at.iter_mut().zip(["x", "y", "z"]) {
            let Some(f) = self.fields.iter().find(|f| f.name == axis) else {
                bail!("PointCloud2 has no '{axis}' field");
            };
            if size_of_datatype(f.datatype).is_none() {
                bail!(
                    "PointCloud2 field '{axis}' has unknown datatype {}",
                    f.datatype
                );
            }
            *slot = (f.offset as usize, f.datatype);
        }
        let (h, w) = (self.height as usize, self.width as usize);
        let (step, row) = (self.point_step as usize, self.row_step as usize);
        // Each point has `point_step` bytes of its own, so a cloud never has
        // more points than its data holds; this also bounds the loop below by
        // the data's size when a corrupt header claims 2^64 points.
        match h.checked_mul(w).and_then(|n| n.checked_mul(step.max(1))) {
            Some(n) if n <= self.data.len() => {}
            _ => bail!(
                "PointCloud2 of {h}×{w} points of {step} bytes lies outside its {} data bytes",
                self.data.len()
            ),
        }
        let mut out = Vec::with_capacity(h * w);
        for r in 0..h {
            for c in 0..w {
                let base = r
                    .checked_mul(row)
                    .and_then(|a| c.checked_mul(step).and_then(|b| a.checked_add(b)));
                let mut p = [0f32; 3];
                for (v, &(off, dt)) in p.iter_mut().zip(&at) {
                    let Some(v64) = base
                        .and_then(|b| b.checked_add(off))
                        .and_then(|o| read_scalar(&self.data, o, dt, self.is_bigendian))
                    else {
                        bail!(
                            "PointCloud2 point ({r}, {c}) lies outside its {} data bytes",
                            self.data.len()
                        );
                    };
                    *v = v64 as f32;
                }
                if p.iter().all(|v| v.is_finite()) {
                    out.push(p);
                }
            }
        }
        Ok(out)
    }

    /// An unordered cloud of float32 xyz points (`height` 1), the layout
    /// forcing writes.
    pub fn from_xyz(header: Header, points: &[[f32; 3]]) -> PointCloud2 {
        let field = |name: &str, offset| PointField {
            name: name.to_string(),
            offset,
            datatype: datatype::FLOAT32,
            count: 1,
        };
        let mut data = Vec::with_capacity(points.len() * 12);
        for p in points {
            p.iter()
                .for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
        }
        PointCloud2 {
            header,
            height: 1,
            width: points.len() as u32,
            fields: vec![field("x", 0), field("y", 4), field("z", 8)],
            is_bigendian: false,
            point_step: 12,
            row_step: (points.len() * 12) as u32,
            data,
            is_dense: points.iter().all(|p| p.iter().all(|v| v.is_finite())),
        }
    }
}

pub fn size_of_datatype(dt: u8) -> Option<usize> {
    use datatype::*;
    match dt {
        INT8 | UINT8 => Some(1),
        INT16 | UINT16 => Some(2),
        INT32 | UINT32 | FLOAT32 => Some(4),
        FLOAT64 => Some(8),
        _ => None,
    }
}

fn read_scalar(data: &[u8], off: usize, dt: u8, big: bool) -> Option<f64> {
    use datatype::*;
    let n = size_of_datatype(dt)?;
    let s = data.get(off..off.checked_add(n)?)?;
    let mut b = [0u8; 8];
    b[..n].copy_from_slice(s);
    if big {
        b[..n].reverse();
    }
    // `b` now holds the value little-endian in its first n bytes.
    Some(match dt {
        INT8 => b[0] as i8 as f64,
        UINT8 => b[0] as f64,
        INT16 => i16::from_le_bytes([b[0], b[1]]) as f64,
        UINT16 => u16::from_le_bytes([b[0], b[1]]) as f64,
        INT32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        UINT32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        FLOAT32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        _ => f64::from_le_bytes(b),
    })
}
