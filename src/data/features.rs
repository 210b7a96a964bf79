//! Turns one decoded message into the feature vector of its modality.
//!
//! | type | features |
//! | --- | --- |
//! | `geometry_msgs/msg/WrenchStamped` | force x y z, torque x y z (6) |
//! | `geometry_msgs/msg/PoseStamped` | position x y z, orientation x y z w (7) |
//! | `sensor_msgs/msg/JointState` | per configured field, every joint (fields × joints) |
//! | `std_msgs/msg/Float32MultiArray` | `data` after `data_offset` (its length in the first message) |
//! | `std_msgs/msg/Float32` | `data` (1) |
//! | `sensor_msgs/msg/PointCloud2` | `points` sampled xyz points, x y z each (3 · points) |
//! | `sensor_msgs/msg/Image`, `CompressedImage` | the frame resized to `width` × `height`, C × H × W (`image.rs`) |

use super::frame::{crop, Bounds};
use super::image::{ImageSpec, Picture};
use super::msgs::{Msg, MsgType};
use crate::bail;
use crate::error::Result;
use serde::Deserialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointField {
    Position,
    Velocity,
    Effort,
}

impl JointField {
    fn name(self) -> &'static str {
        match self {
            JointField::Position => "position",
            JointField::Velocity => "velocity",
            JointField::Effort => "effort",
        }
    }
}

/// What a modality keeps of its messages. The joint list and the array
/// length are fixed by the first message when the config does not give them,
/// so every step of every episode has the same layout.
#[derive(Clone, Debug)]
pub struct Extractor {
    pub ty: MsgType,
    pub fields: Vec<JointField>,
    pub joints: Option<Vec<String>>,
    pub points: usize,
    pub array_len: Option<usize>,
    pub image: Option<ImageSpec>,
    /// The box a point cloud is cropped to before its points are sampled.
    pub bounds: Option<Bounds>,
}

/// An image modality's TOML keys, checked by `Extractor::new`.
#[derive(Clone, Debug, Default)]
pub struct ImageOptions {
    pub width: Option<usize>,
    pub height: Option<usize>,
    pub channels: Option<usize>,
    pub crop: Option<Vec<usize>>,
}

impl ImageOptions {
    fn given(&self) -> bool {
        self.width.is_some()
            || self.height.is_some()
            || self.channels.is_some()
            || self.crop.is_some()
    }
}

/// The most points a PointCloud2 modality keeps per message: every tick
/// holds `3 · points` floats, so a typo of a few digits would otherwise ask
/// for gigabytes.
pub const MAX_POINTS: usize = 1 << 16;

impl Extractor {
    /// Checks the modality's options against its message type.
    pub fn new(
        ty: MsgType,
        fields: Option<Vec<JointField>>,
        joints: Option<Vec<String>>,
        points: Option<usize>,
        image: &ImageOptions,
    ) -> Result<Extractor> {
        let ty_name = ty.name();
        if ty != MsgType::JointState && (fields.is_some() || joints.is_some()) {
            bail!("'fields' and 'joints' apply to sensor_msgs/msg/JointState, not {ty_name}");
        }
        let points = match (ty, points) {
            (MsgType::PointCloud2, Some(0)) => bail!("'points' must be positive"),
            (MsgType::PointCloud2, Some(n)) if n > MAX_POINTS => {
                bail!("'points' is {n}; forcing keeps at most {MAX_POINTS} points per cloud")
            }
            (MsgType::PointCloud2, Some(n)) => n,
            (MsgType::PointCloud2, None) => bail!("a {ty_name} modality needs 'points'"),
            (_, Some(_)) => bail!("'points' applies to sensor_msgs/msg/PointCloud2, not {ty_name}"),
            (_, None) => 0,
        };
        let image = match ty {
            MsgType::Image | MsgType::CompressedImage => Some(ImageSpec::new(
                image.width,
                image.height,
                image.channels,
                image.crop.clone(),
            )?),
            _ if image.given() => bail!(
                "'width', 'height', 'channels' and 'crop' apply to sensor_msgs/msg/Image and CompressedImage, not {ty_name}"
            ),
            _ => None,
        };
        let fields = fields.unwrap_or_else(|| vec![JointField::Position]);
        if fields.is_empty() {
            bail!("'fields' is empty");
        }
        if let Some(j) = &joints {
            if j.is_empty() {
                bail!("'joints' is empty");
            }
        }
        Ok(Extractor {
            ty,
            fields,
            joints,
            points,
            array_len: None,
            image,
            bounds: None,
        })
    }

    /// The extractor with a point cloud's crop box.
    pub fn with_bounds(mut self, bounds: Option<Bounds>) -> Result<Extractor> {
        if bounds.is_some() && self.ty != MsgType::PointCloud2 {
            bail!(
                "'bounds' applies to sensor_msgs/msg/PointCloud2, not {}",
                self.ty.name()
            );
        }
        self.bounds = bounds;
        Ok(self)
    }

    /// The feature size, once known (JointState and Float32MultiArray learn
    /// it from their first message).
    pub fn dim(&self) -> Option<usize> {
        match self.ty {
            MsgType::WrenchStamped => Some(6),
            MsgType::PoseStamped => Some(7),
            MsgType::Float32 => Some(1),
            MsgType::PointCloud2 => Some(3 * self.points),
            MsgType::JointState => self.joints.as_ref().map(|j| j.len() * self.fields.len()),
            MsgType::Float32MultiArray => self.array_len,
            MsgType::Image | MsgType::CompressedImage => self.image.as_ref().and_then(|s| s.dim()),
        }
    }

    /// Appends the message's features to `out`.
    pub fn extract(&mut self, msg: &Msg, out: &mut Vec<f32>) -> Result<()> {
        match msg {
            Msg::WrenchStamped(m) => out.extend(m.force.iter().chain(&m.torque).map(|&v| v as f32)),
            Msg::PoseStamped(m) => {
                out.extend(m.position.iter().chain(&m.orientation).map(|&v| v as f32))
            }
            Msg::Float32(v) => out.push(*v),
            Msg::Float32MultiArray(m) => {
                // `data_offset` counts padding values before the array proper.
                let Some(data) = m.data.get(m.data_offset as usize..) else {
                    bail!(
                        "Float32MultiArray data_offset {} exceeds its {} values",
                        m.data_offset,
                        m.data.len()
                    );
                };
                let n = *self.array_len.get_or_insert(data.len());
                if data.len() != n {
                    bail!(
                        "Float32MultiArray has {} values, the first one had {n}",
                        data.len()
                    );
                }
                out.extend_from_slice(data);
            }
            Msg::JointState(m) => {
                let joints = self.joints.get_or_insert_with(|| {
                    if m.name.is_empty() {
                        (0..m.position.len()).map(|i| i.to_string()).collect()
                    } else {
                        m.name.clone()
                    }
                });
                // Joints are looked up by name, since publishers may reorder
                // them; a message without names is taken in the first order.
                let index: Vec<usize> = if m.name.is_empty() {
                    (0..joints.len()).collect()
                } else {
                    let mut idx = Vec::with_capacity(joints.len());
                    for j in joints.iter() {
                        match m.name.iter().position(|n| n == j) {
                            Some(i) => idx.push(i),
                            None => bail!("JointState has no joint '{j}'"),
                        }
                    }
                    idx
                };
                for &f in &self.fields {
                    let values = match f {
                        JointField::Position => &m.position,
                        JointField::Velocity => &m.velocity,
                        JointField::Effort => &m.effort,
                    };
                    for &i in &index {
                        match values.get(i) {
                            Some(&v) => out.push(v as f32),
                            None => bail!(
                                "JointState has {} {} values, joint {i} is missing",
                                values.len(),
                                f.name()
                            ),
                        }
                    }
                }
            }
            Msg::Image(m) => self.image_spec().extract(&Picture::from_image(m)?, out)?,
            Msg::CompressedImage(m) => self
                .image_spec()
                .extract(&Picture::from_compressed(m)?, out)?,
            Msg::PointCloud2(m) => {
                let xyz = m.xyz()?;
                if xyz.is_empty() {
                    bail!("PointCloud2 has no finite point");
                }
                match &self.bounds {
                    Some(b) => {
                        let flat: Vec<f32> = xyz.iter().flatten().copied().collect();
                        match crop(&flat, b, self.points) {
                            Some(kept) => out.extend_from_slice(&kept),
                            None => bail!("PointCloud2 has no point inside the bounds {b:?}"),
                        }
                    }
                    None => {
                        for i in 0..self.points {
                            out.extend_from_slice(&xyz[sample_index(i, self.points, xyz.len())]);
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

impl Extractor {
    fn image_spec(&mut self) -> &mut ImageSpec {
        self.image.as_mut().expect("an image type has its spec")
    }
}

/// Point `i` of `p` kept from `n` finite points: point ⌊i·n/p⌋ in storage
/// order. Evenly spread over the cloud, the same for every run, and when
/// `n < p` each point repeats about p/n times.
pub fn sample_index(i: usize, p: usize, n: usize) -> usize {
    ((i as u128 * n as u128) / p as u128) as usize
}
