//! forcing's MCAP outputs: read back with the mcap crate and, where Python
//! has `mcap_ros2` (mcap-ros2-support), with the independent decoder.

mod data_util;

use forcing::config::ImageShape;
use forcing::data::mcap_out::{
    McapOut, OutKind, OutModality, ANOMALY_TOPIC, FRAME_ID, PREDICTION_PREFIX,
};
use forcing::data::msgs::{Msg, MsgType};
use forcing::data::schema;
use std::io::Write;
use std::path::Path;
use std::process::Command;

const B: usize = 2;
const T: usize = 3;
/// Features per step: wrench 2, cloud 6 (2 points), cam 6 (a 2 × 1 RGB frame).
const D: usize = 14;
const CAM: ImageShape = ImageShape {
    width: 2,
    height: 1,
    channels: 3,
    depth: false,
};

fn mods() -> Vec<OutModality> {
    vec![
        OutModality {
            name: "wrench".into(),
            dim: 2,
            kind: OutKind::Vector,
        },
        OutModality {
            name: "cloud".into(),
            dim: 6,
            kind: OutKind::Points,
        },
        OutModality {
            name: "cam".into(),
            dim: 6,
            kind: OutKind::Image(CAM),
        },
    ]
}

/// Predictions `[2, 3, 14]` with value 100·b + 10·t + feature (the frame's
/// bytes (b·3 + t)·6 + feature, over 255, C × H × W), anomaly
/// scores `[2, 3, 2]` = b + t/10 + m/100, stamps 1 s + (b·3 + t)·0.1 s.
fn write(path: &Path) -> (Vec<u64>, Vec<f32>, Vec<f32>) {
    let stamps: Vec<u64> = (0..B * T)
        .map(|i| 1_000_000_000 + i as u64 * 100_000_000)
        .collect();
    let mut x = vec![];
    let mut score = vec![];
    for b in 0..B {
        for t in 0..T {
            x.extend((0..8).map(|f| (100 * b + 10 * t + f) as f32));
            x.extend((0..6).map(|f| cam_byte(b * T + t, f) as f32 / 255.0));
            score.extend((0..2).map(|m| b as f32 + t as f32 / 10.0 + m as f32 / 100.0));
        }
    }
    let mut out = McapOut::new().unwrap();
    out.predictions(&mods(), &stamps, T, &x).unwrap();
    out.anomaly(&["wrench".into(), "cloud".into()], &stamps, T, &score)
        .unwrap();
    out.point_cloud("/forcing/input/cloud", 5, &[1.0, 2.0, 3.0])
        .unwrap();
    out.finish(path).unwrap();
    (stamps, x, score)
}

/// Byte `f` of the frame at step `i`, in the written `rgb8` order (pixel by
/// pixel) for feature `c · 2 + x` (channel by channel).
fn cam_byte(i: usize, f: usize) -> u8 {
    (i * 6 + f) as u8
}

/// The frame of step `i` as `rgb8` bytes: pixel-major.
fn cam_rgb8(i: usize) -> Vec<u8> {
    (0..2)
        .flat_map(|x| (0..3).map(move |c| cam_byte(i, c * 2 + x)))
        .collect()
}

#[test]
fn outputs_read_back() {
    let dir = data_util::scratch("out");
    let path = dir.join("out.mcap");
    let (stamps, x, score) = write(&path);
    let bytes = std::fs::read(&path).unwrap();
    let mut n = [0usize; 5];
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        let sch = msg.channel.schema.as_ref().unwrap();
        assert_eq!(
            (sch.encoding.as_str(), msg.channel.message_encoding.as_str()),
            ("ros2msg", "cdr")
        );
        let ty = MsgType::from_name(&sch.name).unwrap();
        assert_eq!(sch.data.as_ref(), schema::definition(ty).as_bytes());
        let b = msg.sequence as usize;
        let i = stamps.iter().position(|&s| s == msg.log_time);
        match (
            msg.channel.topic.as_str(),
            Msg::decode(ty, &msg.data).unwrap(),
        ) {
            (t, Msg::Float32MultiArray(a)) if t == format!("{PREDICTION_PREFIX}wrench") => {
                let i = i.unwrap();
                assert_eq!(i / T, b);
                assert_eq!(a.dim[0].label, "wrench");
                assert_eq!((a.dim[0].size, a.dim[0].stride), (2, 2));
                assert_eq!(a.data, x[i * D..i * D + 2]);
                n[0] += 1;
            }
            (t, Msg::PointCloud2(pc)) if t == format!("{PREDICTION_PREFIX}cloud") => {
                let i = i.unwrap();
                assert_eq!(pc.header.stamp.nanos(), Some(stamps[i]));
                assert_eq!(pc.header.frame_id, FRAME_ID);
                let pts: Vec<f32> = pc.xyz().unwrap().concat();
                assert_eq!(pts, x[i * D + 2..i * D + 8]);
                n[1] += 1;
            }
            (ANOMALY_TOPIC, Msg::Float32MultiArray(a)) => {
                let i = i.unwrap();
                assert_eq!(a.dim[0].label, "modality");
                assert_eq!(a.data, score[i * 2..i * 2 + 2]);
                assert_eq!(msg.channel.metadata["modalities"], "wrench,cloud");
                n[2] += 1;
            }
            ("/forcing/input/cloud", Msg::PointCloud2(pc)) => {
                assert_eq!(pc.xyz().unwrap(), vec![[1.0, 2.0, 3.0]]);
                n[3] += 1;
            }
            (t, Msg::Image(im)) if t == format!("{PREDICTION_PREFIX}cam") => {
                let i = i.unwrap();
                assert_eq!(im.header.stamp.nanos(), Some(stamps[i]));
                assert_eq!(
                    (im.encoding.as_str(), im.width, im.height, im.step),
                    ("rgb8", 2, 1, 6)
                );
                assert_eq!(im.data, cam_rgb8(i));
                n[4] += 1;
            }
            (t, m) => panic!("unexpected {t} {m:?}"),
        }
    }
    assert_eq!(n, [B * T, B * T, B * T, 1, B * T]);
    // Shapes that do not match are refused.
    let mut out = McapOut::new().unwrap();
    assert!(out.predictions(&mods(), &stamps, T, &x[1..]).is_err());
    assert!(out.anomaly(&["a".into()], &stamps, 4, &score).is_err());
}

const PY: &str = r#"
import json, sys
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
out = []
with open(sys.argv[1], "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, m in r.iter_decoded_messages(log_time_order=False):
        if hasattr(m, "layout"):
            v = {"label": m.layout.dim[0].label, "data": list(m.data)}
        elif hasattr(m, "encoding"):
            v = {"encoding": m.encoding, "width": m.width, "height": m.height, "data": list(bytes(m.data))}
        else:
            v = {"frame": m.header.frame_id, "width": m.width, "fields": [(p.name, p.offset, p.datatype) for p in m.fields],
                 "data": list(bytes(m.data))}
        out.append([channel.topic, message.log_time, message.sequence, v])
print(json.dumps(out))
"#;

/// The Python interpreter to try: `FORCING_PYTHON` or `python3`.
fn python() -> String {
    std::env::var("FORCING_PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn outputs_decode_with_python_mcap_ros2() {
    let py = python();
    let has = Command::new(&py)
        .args(["-c", "import mcap_ros2"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has {
        // Straight to stderr, past the test harness's capture, so that the
        // skip is visible in a normal `cargo test` run.
        let _ = writeln!(
            std::io::stderr(),
            "NOTICE: skipping the mcap-ros2-support check: `{py} -c 'import mcap_ros2'` fails (set FORCING_PYTHON)"
        );
        return;
    }
    let dir = data_util::scratch("py");
    let path = dir.join("out.mcap");
    let (stamps, x, score) = write(&path);
    let o = Command::new(&py)
        .args(["-c", PY])
        .arg(&path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let msgs: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let msgs = msgs.as_array().unwrap();
    assert_eq!(msgs.len(), 4 * B * T + 1);
    for m in msgs {
        let (topic, log, b, v) = (
            m[0].as_str().unwrap(),
            m[1].as_u64().unwrap(),
            m[2].as_u64().unwrap(),
            &m[3],
        );
        // Python prints the f32 values widened to f64; compare them as f32.
        let data: Vec<f32> = v["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_f64().unwrap() as f32)
            .collect();
        if topic == "/forcing/input/cloud" {
            continue;
        }
        let i = stamps.iter().position(|&s| s == log).unwrap();
        assert_eq!(i / T, b as usize);
        if topic == ANOMALY_TOPIC {
            assert_eq!(v["label"], "modality");
            assert_eq!(data, score[i * 2..i * 2 + 2]);
        } else if topic.ends_with("/cam") {
            assert_eq!(v["encoding"], "rgb8");
            assert_eq!(
                (v["width"].clone(), v["height"].clone()),
                (2.into(), 1.into())
            );
            let bytes: Vec<u8> = data.iter().map(|&d| d as u8).collect();
            assert_eq!(bytes, cam_rgb8(i));
        } else if topic.ends_with("/wrench") {
            assert_eq!(v["label"], "wrench");
            assert_eq!(data, x[i * D..i * D + 2]);
        } else {
            assert_eq!(topic, format!("{PREDICTION_PREFIX}cloud"));
            assert_eq!(v["frame"], FRAME_ID);
            assert_eq!(v["width"], 2);
            assert_eq!(
                v["fields"],
                serde_json::json!([["x", 0, 7], ["y", 4, 7], ["z", 8, 7]])
            );
            let bytes: Vec<u8> = data.iter().map(|&d| d as u8).collect();
            let pts: Vec<f32> = bytes
                .chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            assert_eq!(pts, x[i * D + 2..i * D + 8]);
        }
    }
}
