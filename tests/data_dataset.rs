//! Dataset configs, alignment, windows, statistics and bad inputs.

mod common;
mod data_util;

use data_util::{err, scratch, write_mcap, write_toml, Raw};
use forcing::config::Role;
use forcing::data::align::tick;
use forcing::data::msgs::{Header, Msg, MsgType, Time, WrenchStamped};
use forcing::data::Dataset;

const S: u64 = 1_000_000_000;
const MS: u64 = 1_000_000;

fn scalar(topic: &str, log_ms: u64, v: f32) -> Raw {
    Raw::new(
        topic,
        MsgType::Float32,
        5 * S + log_ms * MS,
        Msg::Float32(v).encode(true),
    )
}

fn wrench(topic: &str, log: u64, stamp: u64, v: f64, little: bool) -> Raw {
    let m = Msg::WrenchStamped(WrenchStamped {
        header: Header {
            stamp: Time::from_nanos(stamp),
            frame_id: "ft".into(),
        },
        force: [v, 2.0 * v, -v],
        torque: [0.0, 1.0, v],
    });
    Raw::new(topic, MsgType::WrenchStamped, log, m.encode(little))
}

const TWO: &str = r#"
rate_hz = 10
episodes = ["*.mcap"]
[[modality]]
name = "a"
role = "observation"
topic = "/a"
[[modality]]
name = "b"
role = "action"
topic = "/b"
"#;

/// A worked example at 10 Hz (times in ms from 5 s): /a at 0 120 180 500,
/// /b at 50 250 260. Ticks 0 100 … 500; tick 0 is dropped (no /b yet).
#[test]
fn hand_worked_alignment_windows_and_stats() {
    let dir = scratch("hand");
    let msgs = [
        scalar("/a", 0, 1.0),
        scalar("/b", 50, 10.0),
        scalar("/a", 120, 2.0),
        scalar("/a", 180, 3.0),
        scalar("/b", 250, 20.0),
        scalar("/b", 260, 30.0),
        scalar("/a", 500, 4.0),
    ];
    write_mcap(&dir.join("ep.mcap"), &msgs);
    let ds = Dataset::load(&write_toml(&dir, TWO)).unwrap();
    let ep = &ds.episodes()[0];
    let t: Vec<u64> = ep.ticks.iter().map(|t| (t - 5 * S) / MS).collect();
    assert_eq!(t, [100, 200, 300, 400, 500]);
    assert_eq!(ep.data, [1., 10., 3., 10., 3., 30., 3., 30., 4., 30.]);
    let j = ds.inspect_json();
    assert_eq!(j["episodes"], 1);
    assert_eq!(j["steps"], 5);
    // /a: 180 → 500 is longer than the default 200 ms; /b: 260 → the last
    // tick (500) is too. 50 → 250 is exactly 200 ms, not longer.
    assert_eq!(j["modalities"][0]["gaps"], 1);
    assert_eq!(j["modalities"][1]["gaps"], 1);
    assert_eq!(j["modalities"][0]["messages"], 4);
    assert_eq!(j["modalities"][1]["type"], "std_msgs/msg/Float32");
    let mods = ds.modalities();
    assert_eq!(
        (mods[1].name.as_str(), mods[1].dim, mods[1].role),
        ("b", 1, Role::Action)
    );

    let w = ds.windows(2, 2).unwrap();
    assert_eq!((w.batch, w.steps, w.dim), (2, 2, 2));
    assert_eq!(w.data, [1., 10., 3., 10., 3., 30., 3., 30.]);
    assert_eq!(
        w.stamps,
        [ep.ticks[0], ep.ticks[1], ep.ticks[2], ep.ticks[3]]
    );
    assert_eq!(ds.windows(3, 1).unwrap().batch, 3);
    assert!(ds.windows(6, 1).is_err());
    assert!(ds.windows(2, 0).is_err());

    let st = ds.stats();
    assert!(
        (st.mean[0] - 2.8).abs() < 1e-6 && (st.std[0] - 0.96f32.sqrt()).abs() < 1e-6,
        "{st:?}"
    );
    assert!(
        (st.mean[1] - 22.0).abs() < 1e-5 && (st.std[1] - 96f32.sqrt()).abs() < 1e-5,
        "{st:?}"
    );

    // A looser tolerance reports no gaps.
    let ds = Dataset::load(&write_toml(
        &dir,
        &TWO.replace("rate_hz = 10", "rate_hz = 10\ngap_tolerance_s = 0.5"),
    ))
    .unwrap();
    assert_eq!(ds.inspect_json()["modalities"][0]["gaps"], 0);
}

#[test]
fn constant_feature_gets_std_one() {
    let dir = scratch("const");
    let msgs: Vec<Raw> = (0..5)
        .flat_map(|i| [scalar("/a", i * 100, 7.0), scalar("/b", i * 100, i as f32)])
        .collect();
    write_mcap(&dir.join("ep.mcap"), &msgs);
    let st = Dataset::load(&write_toml(&dir, TWO)).unwrap().stats();
    assert_eq!((st.mean[0], st.std[0]), (7.0, 1.0));
    assert!((st.std[1] - 2f32.sqrt()).abs() < 1e-6);
}

/// A tiny deterministic generator so the test needs no rand crate.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
}

/// Jittered header stamps, dropped messages and out-of-order logging,
/// against a brute-force reading of the rules: for each tick, the message
/// with the largest stamp at or before it (the later one on equal stamps).
#[test]
fn jittered_and_missing_messages_match_brute_force() {
    let dir = scratch("jitter");
    let mut rng = Lcg(42);
    let base = 1_000 * S;
    // (modality, stamp, value) as sent.
    let mut sent: Vec<(usize, u64, f64)> = vec![];
    for i in 0..300u64 {
        for (m, period) in [(0usize, 10 * MS), (1, 33 * MS)] {
            if rng.next().is_multiple_of(7) {
                continue; // dropped
            }
            if i * period > 3 * S {
                continue;
            }
            let jitter = rng.next() % (8 * MS);
            sent.push((
                m,
                base + 20 * MS * m as u64 + i * period + jitter,
                (i * 10 + m as u64) as f64,
            ));
        }
    }
    // A two-second outage on modality 1.
    sent.retain(|&(m, s, _)| !(m == 1 && s > base + S && s < base + 3 * S / 2 + S / 2));
    // Log order differs from stamp order: shuffle by swapping neighbours.
    let mut logged = sent.clone();
    for i in (1..logged.len()).step_by(3) {
        logged.swap(i - 1, i);
    }
    let big_endian_half = logged.len() / 2;
    let raws: Vec<Raw> = logged
        .iter()
        .enumerate()
        .map(|(k, &(m, s, v))| {
            wrench(
                ["/a", "/b"][m],
                base + k as u64 * MS,
                s,
                v,
                k < big_endian_half,
            )
        })
        .collect();
    write_mcap(&dir.join("ep.mcap"), &raws);
    let rate = 30.0;
    let toml = TWO.replace("rate_hz = 10", &format!("rate_hz = {rate}"));
    let ds = Dataset::load(&write_toml(&dir, &toml)).unwrap();

    let t0 = sent.iter().map(|s| s.1).min().unwrap();
    let end = sent.iter().map(|s| s.1).max().unwrap();
    let mut want_ticks = vec![];
    let mut want = vec![];
    for i in 0.. {
        let t = tick(t0, i, rate);
        if t > end {
            break;
        }
        let pick = |m: usize| {
            let mut best: Option<(u64, f64)> = None;
            for &(mm, s, v) in &logged {
                if mm == m && s <= t && best.is_none_or(|b| s >= b.0) {
                    best = Some((s, v));
                }
            }
            best.map(|b| b.1)
        };
        if let (Some(a), Some(b)) = (pick(0), pick(1)) {
            want_ticks.push(t);
            for v in [a, b] {
                want.extend([v, 2.0 * v, -v, 0.0, 1.0, v].map(|x| x as f32));
            }
        }
    }
    let ep = &ds.episodes()[0];
    assert_eq!(ep.ticks, want_ticks);
    assert_eq!(ep.data, want);
    let j = ds.inspect_json();
    assert_eq!(j["modalities"][0]["dim"], 6);
    assert_eq!(
        j["modalities"][1]["messages"],
        sent.iter().filter(|s| s.0 == 1).count()
    );
    // Gaps by their definition: a stretch without a message longer than the
    // default tolerance (two ticks) inside the kept span; the outage is one.
    let gaps = |m: usize| {
        let mut s: Vec<u64> = sent.iter().filter(|x| x.0 == m).map(|x| x.1).collect();
        s.sort();
        let tol = (2.0 / rate * 1e9_f64).round() as u64;
        let first = want_ticks[0];
        let last = *want_ticks.last().unwrap();
        s.windows(2)
            .filter(|w| w[1] > first && w[1] - w[0] > tol)
            .count()
            + usize::from(last > *s.last().unwrap() && last - s.last().unwrap() > tol)
    };
    assert!(gaps(1) >= 1);
    assert_eq!(j["modalities"][0]["gaps"], gaps(0));
    assert_eq!(j["modalities"][1]["gaps"], gaps(1));
}

#[test]
fn fixture_episodes_inspect() {
    let ds = Dataset::load(&data_util::fixtures().join("fixture.toml")).unwrap();
    let j = ds.inspect_json();
    assert_eq!(j["episodes"], 3);
    // Stamps (ms after the first) 0..0.009 then every 100 ms, four times:
    // ticks at 100, 200, 300 ms + 1 µs have every modality.
    assert_eq!(j["steps"], 9);
    let dims: Vec<u64> = j["modalities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["dim"].as_u64().unwrap())
        .collect();
    assert_eq!(dims, [6, 2, 7, 4, 1, 12]);
    for m in j["modalities"].as_array().unwrap() {
        assert_eq!(m["messages"], 12);
        assert_eq!(m["gaps"], 0);
        assert_eq!(m.as_object().unwrap().len(), 6);
    }
    assert_eq!(j["modalities"][5]["type"], "sensor_msgs/msg/PointCloud2");
    assert_eq!(j.as_object().unwrap().len(), 3);
    // All episodes decode to the same values (LE and BE encodings of the
    // same messages).
    let e = ds.episodes();
    assert_eq!(e[0].data, e[1].data);
    assert_eq!(e[0].data, e[2].data);
    // Tick 1 (100 ms + 1 µs): /wrench message 1 (stamp 100 ms + 1 µs) is at
    // the tick; /joints message 1 (stamp + 2 µs) is not yet.
    let row = &e[0].data[..ds.dim()];
    assert_eq!(&row[..6], &[2.5, -2.0, 3.25, 0.1, 0.2, -0.3]);
    assert_eq!(&row[6..8], &[0.0, -0.2]);
    // 4 of 5 finite points of cloud 0: indices ⌊i·5/4⌋ = 0, 1, 2, 3.
    // gen.py: point (r, c) = (0.5c + r + 4 µs, −1.25c, 100r − 7c), (1, 1) NaN.
    let cloud = &row[20..32];
    let want = [
        [0.0, 0.0, 0.0],
        [0.5, -1.25, -7.0],
        [1.0, -2.5, -14.0],
        [1.0, 0.0, 100.0],
    ];
    for (got, want) in cloud.chunks(3).zip(want) {
        let x = want[0] + 4e-6;
        assert!(
            (got[0] - x).abs() < 1e-6 && got[1] == want[1] && got[2] == want[2],
            "{got:?} {want:?}"
        );
    }
    let w = ds.windows(3, 3).unwrap();
    assert_eq!((w.batch, w.episode.as_slice()), (3, &[0, 1, 2][..]));
}

#[test]
fn bad_inputs_give_one_line_errors() {
    let fixtures = data_util::fixtures();
    let dir = scratch("bad");
    let one_line = |e: String| {
        assert!(!e.contains('\n'), "{e}");
        e
    };

    // Truncated file.
    let bytes = std::fs::read(fixtures.join("ros2_le.mcap")).unwrap();
    std::fs::write(dir.join("ep.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    let toml = std::fs::read_to_string(fixtures.join("fixture.toml"))
        .unwrap()
        .replace("ros2_*.mcap", "ep.mcap");
    let e = one_line(err(Dataset::load(&write_toml(&dir, &toml))));
    assert!(e.contains("ep.mcap") && e.contains("truncated"), "{e}");

    // A configured topic the file lacks.
    std::fs::write(dir.join("ep.mcap"), &bytes).unwrap();
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &toml.replace("\"/pose\"", "\"/nope\""),
    ))));
    assert!(
        e.contains("ep.mcap")
            && e.contains("/nope")
            && e.contains("no messages here")
            && e.contains("/wrench"),
        "{e}"
    );

    // A field the messages do not carry (message 1 has no velocities).
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &toml.replace(
            "fields = [\"position\"]",
            "fields = [\"position\", \"velocity\"]",
        ),
    ))));
    assert!(
        e.contains("ep.mcap") && e.contains("/joints") && e.contains("velocity"),
        "{e}"
    );

    // Options that do not fit the type.
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &toml.replace("points = 4", "points = 4\nfields = [\"effort\"]"),
    ))));
    assert!(e.contains("/cloud") && e.contains("JointState"), "{e}");

    // Wrong schemas: a WrenchStamped channel whose text defines a pose; a
    // type forcing does not read; a type that changes between episodes.
    let pose_text = forcing::data::schema::definition(MsgType::PoseStamped);
    let mut lying = scalar("/a", 0, 1.0);
    lying.schema_name = "geometry_msgs/msg/WrenchStamped".into();
    lying.schema_text = pose_text;
    write_mcap(&dir.join("ep.mcap"), &[lying, scalar("/b", 0, 1.0)]);
    let e = one_line(err(Dataset::load(&write_toml(&dir, TWO))));
    assert!(
        e.contains("ep.mcap") && e.contains("/a") && e.contains("schema text"),
        "{e}"
    );
    let mut image = scalar("/a", 0, 1.0);
    image.schema_name = "sensor_msgs/msg/CameraInfo".into();
    write_mcap(&dir.join("ep.mcap"), &[image, scalar("/b", 0, 1.0)]);
    let e = one_line(err(Dataset::load(&write_toml(&dir, TWO))));
    assert!(
        e.contains("ep.mcap") && e.contains("/a") && e.contains("sensor_msgs/msg/CameraInfo"),
        "{e}"
    );
    write_mcap(
        &dir.join("ep.mcap"),
        &[scalar("/a", 0, 1.0), scalar("/b", 0, 1.0)],
    );
    write_mcap(
        &dir.join("ep2.mcap"),
        &[wrench("/a", 0, 0, 1.0, true), scalar("/b", 0, 1.0)],
    );
    let e = one_line(err(Dataset::load(&write_toml(&dir, TWO))));
    assert!(
        e.contains("ep2.mcap") && e.contains("/a") && e.contains("but std_msgs/msg/Float32 in"),
        "{e}"
    );
    std::fs::remove_file(dir.join("ep2.mcap")).unwrap();

    // Bad CDR inside a good MCAP.
    let mut short = wrench("/a", 0, 0, 1.0, true);
    short.data.truncate(20);
    write_mcap(&dir.join("ep.mcap"), &[short, scalar("/b", 0, 1.0)]);
    let e = one_line(err(Dataset::load(&write_toml(&dir, TWO))));
    assert!(
        e.contains("ep.mcap") && e.contains("/a") && e.contains("truncated"),
        "{e}"
    );

    // Bad TOML: syntax, an unknown key, a bad role, no match for a glob.
    write_mcap(
        &dir.join("ep.mcap"),
        &[scalar("/a", 0, 1.0), scalar("/b", 0, 1.0)],
    );
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &TWO.replace("rate_hz = 10", "rate_hz = = 10"),
    ))));
    assert!(e.contains("dataset.toml") && e.contains("line 2"), "{e}");
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &TWO.replace("topic = \"/b\"", "topic = \"/b\"\npoint = 3"),
    ))));
    assert!(
        e.contains("dataset.toml") && e.contains("(line 12)") && e.contains("`point`"),
        "{e}"
    );
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &TWO.replace("\"action\"", "\"actuator\""),
    ))));
    assert!(e.contains("dataset.toml") && e.contains("actuator"), "{e}");
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &TWO.replace("*.mcap", "runs/*.mcap"),
    ))));
    assert!(
        e.contains("dataset.toml") && e.contains("runs/*.mcap") && e.contains("matches no file"),
        "{e}"
    );
    let e = one_line(err(Dataset::load(&write_toml(
        &dir,
        &TWO.replace("topic = \"/b\"", "topic = \"/a\""),
    ))));
    assert!(e.contains("/a") && e.contains("two modalities"), "{e}");
}

/// The shipped example config loads once its globs have files: one message
/// sequence per topic, written by forcing's own encoder.
#[test]
fn example_config_loads() {
    use forcing::data::msgs::*;
    let dir = scratch("example");
    let example = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/dataset.example.toml"
    ))
    .unwrap();
    let toml = write_toml(&dir, &example);
    let h = |ns: u64| Header {
        stamp: Time::from_nanos(ns),
        frame_id: "f".into(),
    };
    let mut raws = vec![];
    for i in 0..10u64 {
        let ns = 50 * S + i * 50 * MS;
        let pts: Vec<[f32; 3]> = (0..300).map(|k| [k as f32, i as f32, 0.5]).collect();
        let js = JointState {
            header: h(ns),
            name: ["gripper", "wrist", "elbow", "shoulder"]
                .map(String::from)
                .to_vec(),
            position: vec![1.0, 2.0, 3.0, 4.0],
            velocity: vec![0.1, 0.2, 0.3, 0.4],
            effort: vec![],
        };
        let pose = PoseStamped {
            header: h(ns),
            position: [1.0, 2.0, i as f64],
            orientation: [0.0, 0.0, 0.0, 1.0],
        };
        let arr = Float32MultiArray {
            dim: vec![],
            data_offset: 0,
            data: vec![0.5; 3],
        };
        for (topic, ty, m) in [
            (
                "/camera/depth/points",
                MsgType::PointCloud2,
                Msg::PointCloud2(PointCloud2::from_xyz(h(ns), &pts)),
            ),
            ("/joint_states", MsgType::JointState, Msg::JointState(js)),
            (
                "/mocap/object_pose",
                MsgType::PoseStamped,
                Msg::PoseStamped(pose),
            ),
            (
                "/controller/command",
                MsgType::Float32MultiArray,
                Msg::Float32MultiArray(arr),
            ),
            (
                "/task/progress",
                MsgType::Float32,
                Msg::Float32(i as f32 / 10.0),
            ),
        ] {
            raws.push(Raw::new(topic, ty, ns, m.encode(true)));
        }
        raws.push(wrench("/ft_sensor/wrench", ns, ns, i as f64, true));
    }
    for sub in ["bags/pick_a", "bags/pick_b", "bags/extra"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    for f in [
        "bags/pick_a/1.mcap",
        "bags/pick_b/1.mcap",
        "bags/extra/run_03.mcap",
    ] {
        write_mcap(&dir.join(f), &raws);
    }
    let ds = Dataset::load(&toml).unwrap();
    let dims: Vec<usize> = ds.modalities().iter().map(|m| m.dim).collect();
    assert_eq!(dims, [768, 6, 8, 7, 3, 1]);
    assert_eq!(ds.episodes().len(), 3);
    assert!(ds.episodes()[2].path.ends_with("bags/extra/run_03.mcap"));
    // 20 Hz over 450 ms of messages: ticks 0, 50, …, 450 ms.
    assert_eq!(ds.steps(), 30);
    // Joints in the configured order, position then velocity.
    let row = &ds.episodes()[0].data[..ds.dim()];
    assert_eq!(&row[774..782], &[4.0, 3.0, 2.0, 1.0, 0.4, 0.3, 0.2, 0.1]);
    // 256 of 300 points: point i is ⌊i·300/256⌋, so point 255 is 298.
    assert_eq!(row[3 * 255], 298.0);
}

/// The committed fixture's dataset TOML with its episodes' absolute path.
fn fixture_toml() -> String {
    let fixtures = data_util::fixtures();
    std::fs::read_to_string(fixtures.join("fixture.toml"))
        .unwrap()
        .replace(
            "ros2_*.mcap",
            &fixtures.join("ros2_*.mcap").display().to_string(),
        )
}

/// `relative_to` takes every point of a cloud relative to the pose's
/// position at the same tick; nothing else changes.
#[test]
fn relative_to_subtracts_the_pose_from_every_point() {
    let dir = scratch("relative");
    let toml = fixture_toml();
    let world = Dataset::load(&write_toml(&dir, &toml)).unwrap();
    let relative = toml.replace("points = 4", "points = 4\nrelative_to = \"pose\"");
    let ds = Dataset::load(&write_toml(&dir, &relative)).unwrap();
    let cloud = ds.modalities().pop().unwrap();
    assert_eq!(cloud.relative_to.as_deref(), Some("pose"));
    assert_eq!(ds.inspect_json()["modalities"][5]["relative_to"], "pose");
    assert!(ds.modalities()[..5].iter().all(|m| m.relative_to.is_none()));
    let d = ds.dim();
    let mut moved = 0;
    for (a, b) in world.episodes().iter().zip(ds.episodes()) {
        for (w, r) in a.data.chunks_exact(d).zip(b.data.chunks_exact(d)) {
            // Layout: wrench 0..6, joints 6..8, pose 8..15 (x y z first), …, cloud 20..32.
            assert_eq!(w[..20], r[..20]);
            for (i, (wp, rp)) in w[20..].iter().zip(&r[20..]).enumerate() {
                assert_eq!(*rp, wp - w[8 + i % 3], "point value {i}");
            }
            moved += (w[20..] != r[20..]) as usize;
        }
    }
    assert!(moved > 0, "the fixture's poses are not all at the origin");
    // An array's first three values serve as the position as well.
    let by_array = toml.replace("points = 4", "points = 4\nrelative_to = \"array\"");
    let ds = Dataset::load(&write_toml(&dir, &by_array)).unwrap();
    let a0 = 15; // array 15..18 (x y z first) in the layout above
    assert!(ds.modalities()[3].dim >= 3);
    for (a, b) in world.episodes().iter().zip(ds.episodes()) {
        for (w, r) in a.data.chunks_exact(d).zip(b.data.chunks_exact(d)) {
            for (i, (wp, rp)) in w[20..].iter().zip(&r[20..]).enumerate() {
                assert_eq!(*rp, wp - w[a0 + i % 3], "point value {i}");
            }
        }
    }
    // `relative_axes = "xy"` keeps every point's height.
    let xy = toml.replace(
        "points = 4",
        "points = 4\nrelative_to = \"pose\"\nrelative_axes = \"xy\"",
    );
    let ds = Dataset::load(&write_toml(&dir, &xy)).unwrap();
    let cloud = ds.modalities().pop().unwrap();
    assert_eq!(cloud.relative_axes, forcing::config::RelativeAxes::Xy);
    assert_eq!(ds.inspect_json()["modalities"][5]["relative_axes"], "xy");
    for (a, b) in world.episodes().iter().zip(ds.episodes()) {
        for (w, r) in a.data.chunks_exact(d).zip(b.data.chunks_exact(d)) {
            for (i, (wp, rp)) in w[20..].iter().zip(&r[20..]).enumerate() {
                let want = if i % 3 == 2 { *wp } else { wp - w[8 + i % 3] };
                assert_eq!(*rp, want, "point value {i}");
            }
        }
    }
    for (bad, want) in [
        (
            "relative_axes = \"xy\"",
            "has relative_axes but no relative_to",
        ),
        (
            "relative_to = \"pose\"\nrelative_axes = \"z\"",
            "unknown variant `z`",
        ),
    ] {
        let text = toml.replace("points = 4", &format!("points = 4\n{bad}"));
        let e = err(Dataset::load(&write_toml(&dir, &text)));
        assert!(e.contains(want) && !e.contains('\n'), "{e}");
    }
    for (bad, want) in [
        ("relative_to = \"nope\"", "'nope', which is not a modality"),
        (
            "relative_to = \"wrench\"",
            "a geometry_msgs/msg/WrenchStamped, not a PoseStamped, JointState or Float32MultiArray",
        ),
        (
            "relative_to = \"joints\"",
            "'joints', which has 2 values; its first three must be x y z",
        ),
    ] {
        let text = toml.replace("points = 4", &format!("points = 4\n{bad}"));
        let e = err(Dataset::load(&write_toml(&dir, &text)));
        assert!(
            e.contains("'cloud'") && e.contains(want) && !e.contains('\n'),
            "{e}"
        );
    }
    let text = toml.replace(
        "topic = \"/scalar\"",
        "topic = \"/scalar\"\nrelative_to = \"pose\"",
    );
    let e = err(Dataset::load(&write_toml(&dir, &text)));
    assert!(
        e.contains("'scalar'") && e.contains("not a PointCloud2"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `bounds` crops a cloud to a box before its points are sampled: every
/// point kept is inside, a box around everything changes nothing, and an
/// empty box, a box on another message type or a box that is not one are
/// refused in one line.
#[test]
fn bounds_crop_the_cloud_before_sampling() {
    let dir = scratch("bounds");
    let toml = fixture_toml();
    let world = Dataset::load(&write_toml(&dir, &toml)).unwrap();
    let d = world.dim();
    let cloud = d - 12..d;
    let xs: Vec<f32> = world
        .episodes()
        .iter()
        .flat_map(|e| e.data.chunks_exact(d))
        .flat_map(|r| {
            r[cloud.clone()]
                .chunks_exact(3)
                .map(|p| p[0])
                .collect::<Vec<_>>()
        })
        .collect();
    let (lo, hi) = xs
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let with = |b: &str| toml.replace("points = 4", &format!("points = 4\nbounds = {b}"));
    let all = format!("[[{}, -1e9, -1e9], [{}, 1e9, 1e9]]", lo - 1.0, hi + 1.0);
    let ds = Dataset::load(&write_toml(&dir, &with(&all))).unwrap();
    assert_eq!(ds.modalities()[5].bounds.map(|b| b[0][1]), Some(-1e9));
    assert!(ds.inspect_json()["modalities"][5]["bounds"].is_array());
    for (a, b) in world.episodes().iter().zip(ds.episodes()) {
        assert_eq!(a.data, b.data, "a box around every point changed the cloud");
    }
    // A box that keeps the points from the middle of the x range up.
    let mid = 0.5 * (lo + hi);
    let half = format!("[[{mid}, -1e9, -1e9], [1e9, 1e9, 1e9]]");
    let ds = Dataset::load(&write_toml(&dir, &with(&half))).unwrap();
    let mut moved = 0;
    for (a, b) in world.episodes().iter().zip(ds.episodes()) {
        for (w, r) in a.data.chunks_exact(d).zip(b.data.chunks_exact(d)) {
            assert_eq!(w[..cloud.start], r[..cloud.start]);
            for p in r[cloud.clone()].chunks_exact(3) {
                assert!(p[0] >= mid, "point {p:?} outside the box");
            }
            moved += (w[cloud.clone()] != r[cloud.clone()]) as usize;
        }
    }
    assert!(moved > 0, "the box kept every point");
    for (bad, want) in [
        (
            "[[1e9, 1e9, 1e9], [2e9, 2e9, 2e9]]".to_string(),
            "no point inside the bounds",
        ),
        ("[[1, 0, 0], [0, 1, 1]]".to_string(), "not a box"),
    ] {
        let e = err(Dataset::load(&write_toml(&dir, &with(&bad))));
        assert!(e.contains(want) && !e.contains('\n'), "{e}");
    }
    let text = toml.replace(
        "topic = \"/scalar\"",
        "topic = \"/scalar\"\nbounds = [[0, 0, 0], [1, 1, 1]]",
    );
    let e = err(Dataset::load(&write_toml(&dir, &text)));
    assert!(
        e.contains("'bounds' applies to sensor_msgs/msg/PointCloud2") && !e.contains('\n'),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `frame::crop` against a direct reading of its definition on random
/// clouds and boxes: the points inside, in order, point i of the result
/// being kept point ⌊i·n / count⌋.
#[test]
fn crop_keeps_the_points_inside_spread_evenly() {
    let seed = common::fresh_seed("crop");
    let mut rng = forcing::rng::Rng::new(seed);
    for _ in 0..50 {
        let n = 1 + rng.below(40) as usize;
        let pts: Vec<f32> = (0..3 * n).map(|_| rng.normal() as f32).collect();
        let c: [f32; 3] = [0, 1, 2].map(|_| rng.normal() as f32);
        let h: [f32; 3] = [0, 1, 2].map(|_| rng.uniform() as f32 * 1.5);
        let b = [
            [0, 1, 2].map(|a| c[a] - h[a]),
            [0, 1, 2].map(|a| c[a] + h[a]),
        ];
        let count = 1 + rng.below(60) as usize;
        let inside: Vec<[f32; 3]> = pts
            .chunks_exact(3)
            .filter(|p| (0..3).all(|a| b[0][a] <= p[a] && p[a] <= b[1][a]))
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        let got = forcing::data::frame::crop(&pts, &b, count);
        if inside.is_empty() {
            assert!(got.is_none());
            continue;
        }
        let got = got.unwrap();
        assert_eq!(got.len(), 3 * count);
        for (i, p) in got.chunks_exact(3).enumerate() {
            let k = (i as f64 * inside.len() as f64 / count as f64).floor() as usize;
            assert_eq!(p, inside[k], "seed {seed}: point {i}");
        }
    }
}
