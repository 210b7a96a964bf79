//! ROS 2 messages and CDR: round trips, hand-built bytes checked against the
//! XCDR1 rules, and fixtures from independent encoders (tests/fixtures/gen.py).

mod data_util;

use forcing::data::cdr;
use forcing::data::features::{sample_index, Extractor};
use forcing::data::msgs::*;
use forcing::data::schema;

fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame.to_string(),
    }
}

fn samples() -> Vec<Msg> {
    let cloud = PointCloud2 {
        header: header(3, 7, "cam"),
        height: 1,
        width: 2,
        fields: vec![
            PointField {
                name: "x".into(),
                offset: 0,
                datatype: datatype::FLOAT32,
                count: 1,
            },
            PointField {
                name: "y".into(),
                offset: 4,
                datatype: datatype::FLOAT32,
                count: 1,
            },
            PointField {
                name: "z".into(),
                offset: 8,
                datatype: datatype::FLOAT32,
                count: 1,
            },
        ],
        is_bigendian: false,
        point_step: 12,
        row_step: 24,
        data: (0..24).collect(),
        is_dense: true,
    };
    vec![
        Msg::PointCloud2(cloud),
        Msg::WrenchStamped(WrenchStamped {
            header: header(1, 2, "ft"),
            force: [1.0, -2.5, 3.0],
            torque: [0.25, 0.5, -0.75],
        }),
        Msg::JointState(JointState {
            header: header(-1, 999_999_999, "a"),
            name: vec!["j1".into(), "joint_two".into()],
            position: vec![0.5, 1.5],
            velocity: vec![],
            effort: vec![7.0, 8.0],
        }),
        // Empty name list and empty sequences before a non-empty one.
        Msg::JointState(JointState {
            header: header(0, 0, ""),
            name: vec![],
            position: vec![],
            velocity: vec![],
            effort: vec![1.0],
        }),
        Msg::PoseStamped(PoseStamped {
            header: header(5, 6, "world"),
            position: [1.0, 2.0, 3.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
        }),
        Msg::Float32MultiArray(Float32MultiArray {
            dim: vec![MultiArrayDimension {
                label: "wrench".into(),
                size: 3,
                stride: 3,
            }],
            data_offset: 0,
            data: vec![1.0, f32::MIN_POSITIVE, -0.0],
        }),
        Msg::Float32MultiArray(Float32MultiArray {
            dim: vec![],
            data_offset: 9,
            data: vec![],
        }),
        Msg::Float32(-1.25),
    ]
}

#[test]
fn round_trip_every_type_both_endians() {
    for m in samples() {
        for little in [true, false] {
            let bytes = m.encode(little);
            assert_eq!(&bytes[..4], &[0, little as u8, 0, 0]);
            let back = Msg::decode(m.msg_type(), &bytes).unwrap();
            assert_eq!(back, m, "{:?} little={little}", m.msg_type());
            // Trailing padding (some writers round up to 4 or 8 bytes) is ignored.
            let mut padded = bytes.clone();
            padded.extend_from_slice(&[0; 7]);
            assert_eq!(Msg::decode(m.msg_type(), &padded).unwrap(), m);
        }
    }
}

#[test]
fn every_truncation_is_an_error_not_a_panic() {
    for m in samples() {
        let bytes = m.encode(true);
        for n in 0..bytes.len() {
            // Float32MultiArray with no data ends on a length; every shorter
            // prefix must still fail to decode.
            assert!(
                Msg::decode(m.msg_type(), &bytes[..n]).is_err(),
                "{:?} cut at {n}",
                m.msg_type()
            );
        }
    }
    // Garbage: a huge sequence count must not allocate or panic.
    let mut g = vec![0u8, 1, 0, 0];
    g.extend_from_slice(&u32::MAX.to_le_bytes());
    for ty in ALL_TYPES.into_iter().filter(|&t| t != MsgType::Float32) {
        assert!(Msg::decode(ty, &g).is_err(), "{ty:?}");
    }
    assert!(Msg::decode(MsgType::Float32, &[0, 2, 0, 0, 0, 0, 0, 0])
        .unwrap_err()
        .to_string()
        .contains("XCDR1"));
}

/// WrenchStamped by hand: after the 4-byte header, sec (4) nanosec (4),
/// frame_id "ft" = length 3 + 'f' 't' NUL (7 bytes, offset 8..15), one byte
/// of padding to reach offset 16 (a multiple of 8), then six f64.
#[test]
fn hand_built_wrench_big_and_little() {
    for little in [false, true] {
        let u32b = |v: u32| {
            if little {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            }
        };
        let f64b = |v: f64| {
            if little {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            }
        };
        let mut b = vec![0, little as u8, 0, 0];
        b.extend(u32b(10));
        b.extend(u32b(20));
        b.extend(u32b(3));
        b.extend(b"ft\0");
        b.push(0); // padding: body offset 15 → 16
        for v in [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] {
            b.extend(f64b(v));
        }
        assert_eq!(b.len(), 4 + 16 + 48);
        let m = Msg::decode(MsgType::WrenchStamped, &b).unwrap();
        let want = Msg::WrenchStamped(WrenchStamped {
            header: header(10, 20, "ft"),
            force: [1.0, 2.0, 3.0],
            torque: [4.0, 5.0, 6.0],
        });
        assert_eq!(m, want);
        assert_eq!(want.encode(little), b);
    }
}

/// JointState by hand, big-endian: an empty `name` and an empty `position`
/// add no padding, so `velocity`'s count directly follows at body offset 20
/// and its f64 is aligned to 24 (relative to the byte after the header).
#[test]
fn hand_built_joint_state_empty_sequences() {
    let mut b = vec![0u8, 0, 0, 0];
    b.extend(1u32.to_be_bytes()); // sec            body 0
    b.extend(2u32.to_be_bytes()); // nanosec        body 4
    b.extend(1u32.to_be_bytes()); // frame_id len   body 8
    b.push(0); //                    "" NUL          body 12
    b.extend([0, 0, 0]); //          pad to 16
    b.extend(0u32.to_be_bytes()); // name: 0        body 16
    b.extend(0u32.to_be_bytes()); // position: 0    body 20, no pad after
    b.extend(1u32.to_be_bytes()); // velocity: 1    body 24
    b.extend([0, 0, 0, 0]); //       pad to 32
    b.extend(2.5f64.to_be_bytes()); // body 32
    b.extend(0u32.to_be_bytes()); // effort: 0      body 40
    let m = Msg::decode(MsgType::JointState, &b).unwrap();
    let want = Msg::JointState(JointState {
        header: header(1, 2, ""),
        name: vec![],
        position: vec![],
        velocity: vec![2.5],
        effort: vec![],
    });
    assert_eq!(m, want);
    assert_eq!(want.encode(false), b);
}

#[test]
fn cdr_reader_bounds_and_strings() {
    let mut w = cdr::Writer::new(true);
    w.u8(1);
    w.f64(2.0);
    w.string("héllo");
    let b = w.finish();
    // u8 at body 0, f64 at body 8 (7 bytes padding), string at 16.
    assert_eq!(b.len(), 4 + 16 + 4 + 7);
    let mut r = cdr::Reader::new(&b).unwrap();
    assert_eq!(r.u8().unwrap(), 1);
    assert_eq!(r.f64().unwrap(), 2.0);
    assert_eq!(r.string().unwrap(), "héllo");
    assert!(r.u8().is_err());
    // A string without its NUL is refused.
    let mut bad = b.clone();
    *bad.last_mut().unwrap() = b'x';
    let mut r = cdr::Reader::new(&bad).unwrap();
    r.u8().unwrap();
    r.f64().unwrap();
    assert!(r.string().unwrap_err().to_string().contains("NUL"));
}

#[test]
fn point_cloud_fields_at_any_offset_and_datatype() {
    // One point: z as big-endian u16 at 0, y as i8 at 2, x as f64 at 3
    // (unaligned), point_step 11; a second point with NaN x is skipped.
    let mut data = vec![];
    for (x, y, z) in [(1.5f64, -3i8, 500u16), (f64::NAN, 0, 0)] {
        data.extend(z.to_be_bytes());
        data.push(y as u8);
        data.extend(x.to_be_bytes());
    }
    let f = |name: &str, offset, datatype| PointField {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    };
    let pc = PointCloud2 {
        header: header(0, 0, ""),
        height: 1,
        width: 2,
        fields: vec![
            f("z", 0, datatype::UINT16),
            f("y", 2, datatype::INT8),
            f("x", 3, datatype::FLOAT64),
        ],
        is_bigendian: true,
        point_step: 11,
        row_step: 22,
        data,
        is_dense: false,
    };
    assert_eq!(pc.xyz().unwrap(), vec![[1.5, -3.0, 500.0]]);
    let short = PointCloud2 {
        data: pc.data[..15].to_vec(),
        ..pc.clone()
    };
    assert!(short.xyz().unwrap_err().to_string().contains("outside"));
    let no_z = PointCloud2 {
        fields: pc.fields[1..].to_vec(),
        ..pc
    };
    assert!(no_z.xyz().unwrap_err().to_string().contains("'z'"));
}

#[test]
fn point_sampling_is_even_and_deterministic() {
    let idx: Vec<usize> = (0..4).map(|i| sample_index(i, 4, 10)).collect();
    assert_eq!(idx, [0, 2, 5, 7]);
    let idx: Vec<usize> = (0..5).map(|i| sample_index(i, 5, 2)).collect();
    assert_eq!(idx, [0, 0, 0, 1, 1]);
    let idx: Vec<usize> = (0..3).map(|i| sample_index(i, 3, 3)).collect();
    assert_eq!(idx, [0, 1, 2]);
}

#[test]
fn schema_texts_have_rosbag2_form_and_check() {
    for ty in ALL_TYPES {
        let text = schema::definition(ty);
        let secs = schema::parse(&text);
        assert!(!secs[0].fields.is_empty(), "{ty:?}");
        for line in text.lines().filter(|l| l.starts_with('=')) {
            assert_eq!(line, "=".repeat(80));
        }
        for s in &secs[1..] {
            assert!(
                s.name.as_deref().is_some_and(|n| n.split('/').count() == 2),
                "{ty:?} {s:?}"
            );
        }
        schema::check(ty, "ros2msg", &text).unwrap();
        assert!(schema::check(ty, "jsonschema", &text).is_err());
        schema::check(ty, "ros2idl", "module std_msgs { };").unwrap();
    }
    let secs = schema::parse(&schema::definition(MsgType::PointCloud2));
    let pf = &secs[1..]
        .iter()
        .find(|s| s.name.as_deref() == Some("sensor_msgs/PointField"))
        .unwrap()
        .fields;
    // Constants are not fields.
    assert_eq!(pf.len(), 4);
    let e = schema::check(
        MsgType::WrenchStamped,
        "ros2msg",
        &schema::definition(MsgType::PoseStamped),
    )
    .unwrap_err();
    assert!(e.to_string().contains("Pose pose"), "{e}");
    // As rosbag2 copies .msg files: comments, blank lines, constants.
    let real = "# A wrench with reference coordinate frame and timestamp\n\n\
                std_msgs/Header header # stamp\nuint8 KIND=3\nstring NAME = \"w#1\"\n\
                geometry_msgs/Wrench  wrench\n\
                ================================================================================\n\
                MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
    schema::check(MsgType::WrenchStamped, "ros2msg", real).unwrap();
    assert_eq!(
        MsgType::from_name("geometry_msgs/WrenchStamped"),
        Some(MsgType::WrenchStamped)
    );
    assert_eq!(
        MsgType::from_name("sensor_msgs/Image"),
        Some(MsgType::Image)
    );
    assert_eq!(MsgType::from_name("sensor_msgs/msg/CameraInfo"), None);
}

fn f32s(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// Decodes the fixtures written by mcap-ros2-support (little-endian, zstd),
/// rosbags (big-endian, lz4) and rosbags' rosbag2 writer, and compares with
/// the values gen.py wrote.
#[test]
fn independent_encoder_fixtures() {
    let dir = data_util::fixtures();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    for (file, little) in [
        ("ros2_le.mcap", true),
        ("ros2_be.mcap", false),
        ("ros2_rosbag2.mcap", true),
    ] {
        let bytes = std::fs::read(dir.join(file)).unwrap();
        let want = expected[file].as_array().unwrap();
        let mut n = 0;
        for (msg, w) in mcap::MessageStream::new(&bytes).unwrap().zip(want) {
            let msg = msg.unwrap();
            let (topic, ty, e) = (w[0].as_str().unwrap(), w[1].as_str().unwrap(), &w[2]);
            assert_eq!(msg.channel.topic, topic);
            let schema = msg.channel.schema.as_ref().unwrap();
            assert_eq!(schema.name, ty);
            let ty = MsgType::from_name(ty).unwrap();
            schema::check(
                ty,
                &schema.encoding,
                std::str::from_utf8(&schema.data).unwrap(),
            )
            .unwrap();
            assert_eq!(msg.data[1] == 1, little);
            let m = Msg::decode(ty, &msg.data).unwrap();
            let stamp = m
                .header()
                .map(|h| h.stamp.nanos().unwrap())
                .unwrap_or(msg.log_time);
            assert_eq!(stamp, e["stamp"].as_u64().unwrap(), "{file} {topic}");
            let mut feats = vec![];
            match &m {
                Msg::JointState(j) => {
                    // gen.py swaps the joint order in message 2.
                    let ix: Vec<usize> = ["j1", "j2"]
                        .iter()
                        .map(|n| j.name.iter().position(|x| x == n).unwrap())
                        .collect();
                    let pos: Vec<f32> = ix.iter().map(|&i| j.position[i] as f32).collect();
                    assert_eq!(pos, f32s(&e["position"]));
                    assert_eq!(j.velocity.len(), e["velocity"].as_array().unwrap().len());
                    assert!(j.effort.is_empty());
                    let mut ex = Extractor::new(
                        ty,
                        None,
                        Some(vec!["j1".into(), "j2".into()]),
                        None,
                        &Default::default(),
                    )
                    .unwrap();
                    ex.extract(&m, &mut feats).unwrap();
                    assert_eq!(feats, pos);
                }
                Msg::PointCloud2(pc) => {
                    let pts: Vec<Vec<f32>> = pc.xyz().unwrap().iter().map(|p| p.to_vec()).collect();
                    let want: Vec<Vec<f32>> =
                        e["points"].as_array().unwrap().iter().map(f32s).collect();
                    assert_eq!(pts, want, "{file}");
                }
                _ => {
                    let mut ex = Extractor::new(ty, None, None, None, &Default::default()).unwrap();
                    ex.extract(&m, &mut feats).unwrap();
                    assert_eq!(feats, f32s(&e["features"]), "{file} {topic}");
                    // Our encoder writes the same bytes the independent one did.
                    assert_eq!(m.encode(little), msg.data.as_ref(), "{file} {topic}");
                }
            }
            n += 1;
        }
        assert_eq!(n, want.len());
    }
}

#[test]
fn multi_array_features_honour_data_offset_and_length() {
    let arr = |off: u32, data: Vec<f32>| {
        Msg::Float32MultiArray(Float32MultiArray {
            dim: vec![],
            data_offset: off,
            data,
        })
    };
    let mut ex = Extractor::new(
        MsgType::Float32MultiArray,
        None,
        None,
        None,
        &Default::default(),
    )
    .unwrap();
    assert_eq!(ex.dim(), None);
    let mut out = vec![];
    ex.extract(&arr(1, vec![9.0, 1.0, 2.0]), &mut out).unwrap();
    assert_eq!((out.as_slice(), ex.dim()), (&[1.0, 2.0][..], Some(2)));
    let e = ex.extract(&arr(0, vec![1.0]), &mut out).unwrap_err();
    assert!(e.to_string().contains("first one had 2"), "{e}");
    assert!(ex.extract(&arr(4, vec![1.0]), &mut out).is_err());
    assert!(Extractor::new(MsgType::Float32, None, None, Some(3), &Default::default()).is_err());
    assert!(Extractor::new(MsgType::PointCloud2, None, None, None, &Default::default()).is_err());
    assert!(Extractor::new(
        MsgType::PointCloud2,
        None,
        None,
        Some(0),
        &Default::default()
    )
    .is_err());
}
