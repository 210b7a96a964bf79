//! `ros2msg` schema texts in the rosbag2 form: the message's own definition,
//! then each dependency after a line of 80 `=` and `MSG: pkg/Type`. Readers
//! (Foxglove, `mcap-ros2-support`) decode forcing's outputs from these texts,
//! and an input channel's text is checked against the field list forcing
//! decodes, so that a mislabelled schema is refused instead of misread.

use super::msgs::MsgType;
use crate::bail;
use crate::error::Result;

pub const ENCODING: &str = "ros2msg";
pub const MESSAGE_ENCODING: &str = "cdr";

const TIME: &str = "int32 sec\nuint32 nanosec\n";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";

/// The message's own definition and its dependencies, in the order rosbag2
/// writes them (depth first, each once).
fn parts(ty: MsgType) -> (&'static str, Vec<(&'static str, &'static str)>) {
    let header = [
        ("std_msgs/Header", HEADER),
        ("builtin_interfaces/Time", TIME),
    ];
    match ty {
        MsgType::PointCloud2 => (
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n\
             bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
            [
                &header[..],
                &[(
                    "sensor_msgs/PointField",
                    "uint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\nuint8 UINT16 = 4\n\
                     uint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n\
                     string name\nuint32 offset\nuint8 datatype\nuint32 count\n",
                )],
            ]
            .concat(),
        ),
        MsgType::WrenchStamped => (
            "std_msgs/Header header\nWrench wrench\n",
            [
                &header[..],
                &[
                    ("geometry_msgs/Wrench", "Vector3 force\nVector3 torque\n"),
                    ("geometry_msgs/Vector3", VECTOR3),
                ],
            ]
            .concat(),
        ),
        MsgType::JointState => (
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
            header.to_vec(),
        ),
        MsgType::PoseStamped => (
            "std_msgs/Header header\nPose pose\n",
            [
                &header[..],
                &[
                    ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n"),
                    ("geometry_msgs/Point", VECTOR3),
                    (
                        "geometry_msgs/Quaternion",
                        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
                    ),
                ],
            ]
            .concat(),
        ),
        MsgType::Float32MultiArray => (
            "MultiArrayLayout layout\nfloat32[] data\n",
            vec![
                ("std_msgs/MultiArrayLayout", "MultiArrayDimension[] dim\nuint32 data_offset\n"),
                ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride\n"),
            ],
        ),
        MsgType::Float32 => ("float32 data\n", vec![]),
        MsgType::Image => (
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n\
             uint8 is_bigendian\nuint32 step\nuint8[] data\n",
            header.to_vec(),
        ),
        MsgType::CompressedImage => (
            "std_msgs/Header header\nstring format\nuint8[] data\n",
            header.to_vec(),
        ),
    }
}

/// The schema text for a type, as the data of an MCAP schema record.
pub fn definition(ty: MsgType) -> String {
    let (main, deps) = parts(ty);
    let mut s = main.to_string();
    for (name, text) in deps {
        s.push_str(&"=".repeat(80));
        s.push_str("\nMSG: ");
        s.push_str(name);
        s.push('\n');
        s.push_str(text);
    }
    s
}

/// One message of a schema text: its name (`None` for the main one) and its
/// fields as (type, name), constants left out.
#[derive(Debug, PartialEq)]
pub struct Section {
    pub name: Option<String>,
    pub fields: Vec<(String, String)>,
}

/// Splits a `ros2msg` text into its sections and their fields.
pub fn parse(text: &str) -> Vec<Section> {
    let mut out = vec![Section {
        name: None,
        fields: vec![],
    }];
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        if line.len() >= 3 && line.chars().all(|c| c == '=') {
            out.push(Section {
                name: None,
                fields: vec![],
            });
            continue;
        }
        let sec = out.last_mut().expect("one section at least");
        if let Some(name) = line.strip_prefix("MSG:") {
            sec.name = Some(name.trim().to_string());
            continue;
        }
        let mut tokens = line.split_whitespace();
        let (Some(ty), Some(name)) = (tokens.next(), tokens.next()) else {
            continue;
        };
        // `uint8 INT8 = 1` and `uint8 INT8=1` are constants, not fields.
        if name.contains('=') || tokens.next().is_some_and(|t| t.starts_with('=')) {
            continue;
        }
        sec.fields.push((ty.to_string(), name.to_string()));
    }
    out
}

/// The base name of a field type: `std_msgs/Header` → `Header`,
/// `float64[]` → `float64`, so ROS 1 and ROS 2 spellings compare equal.
fn base(ty: &str) -> &str {
    let t = ty.split('[').next().unwrap_or(ty);
    let t = t.rsplit('/').next().unwrap_or(t);
    t.split("<=").next().unwrap_or(t)
}

/// Refuses a channel whose schema text does not define the fields forcing
/// will decode for `ty` (same names and base types, in order). An empty text
/// (a writer that recorded only the type name) and an `ros2idl` text (which
/// rosbag2 writes for types defined in IDL; same CDR layout) are accepted on
/// the type name alone.
pub fn check(ty: MsgType, encoding: &str, text: &str) -> Result<()> {
    if encoding == "ros2idl" {
        return Ok(());
    }
    if encoding != ENCODING {
        bail!("schema encoding '{encoding}' is neither {ENCODING} nor ros2idl");
    }
    if text.trim().is_empty() {
        return Ok(());
    }
    let want = &parse(&definition(ty))[0].fields;
    let got = &parse(text)[0].fields;
    let same = want.len() == got.len()
        && want
            .iter()
            .zip(got)
            .all(|(a, b)| a.1 == b.1 && base(&a.0) == base(&b.0));
    if !same {
        let show = |f: &[(String, String)]| {
            f.iter()
                .map(|(t, n)| format!("{t} {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        bail!(
            "schema text for {} has fields [{}], expected [{}]",
            ty.name(),
            show(got),
            show(want)
        );
    }
    Ok(())
}
