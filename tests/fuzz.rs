//! Fuzz targets: every parser of outside bytes, fed mutated copies of the
//! seed corpora under `tests/fixtures/fuzz/{target}/` (`fuzz_util` has the
//! mutator, the time limit and the memory accounting). A plain test run gives
//! each target a short fixed number of inputs; `benches/fuzz.sh` runs them
//! long. `cargo test --release --test fuzz -- --ignored write_seeds`
//! regenerates the seeds (docs/fuzz.md).

mod data_util;
mod fuzz_util;

use data_util::Raw;
use forcing::config::Config;
use forcing::data::features::{Extractor, ImageOptions};
use forcing::data::image::{ImageSpec, Picture};
use forcing::data::msgs::{self, Header, Msg, MsgType, Time, ALL_TYPES};
use forcing::data::Dataset;
use forcing::fdp::{Fdp, ResidualConfig};
use forcing::model::Denoiser;
use forcing::monitor::{Calibration, LabelFile};
use forcing::tensors::{self, Out, TensorFile};
use forcing::tokenizer::{
    Encoders, ImageTokenizer, ImageTokenizerConfig, Tokenizer, TokenizerConfig,
};
use forcing::train::{TrainConfig, Trainer};
use fuzz_util::{fuzz, root, Field, Region, Target};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[global_allocator]
static ALLOC: fuzz_util::Counting = fuzz_util::Counting;

/// Inputs per target in a plain test run: all targets together stay within
/// about a minute on 2 cores.
const CI_INPUTS: usize = 10_000;

// ---------------------------------------------------------------- seeds

/// One topic per message type the data layer reads, with the modality the
/// `mcap` target's TOML maps it to.
const TOPICS: [(&str, MsgType); 6] = [
    ("/points", MsgType::PointCloud2),
    ("/wrench", MsgType::WrenchStamped),
    ("/joints", MsgType::JointState),
    ("/pose", MsgType::PoseStamped),
    ("/array", MsgType::Float32MultiArray),
    ("/reward", MsgType::Float32),
];

const DATASET_TOML: &str = r#"rate_hz = 10.0
episodes = ["episode.mcap"]

[[modality]]
name = "cloud"
role = "observation"
topic = "/points"
points = 4
relative_to = "pose"

[[modality]]
name = "wrench"
role = "observation"
topic = "/wrench"

[[modality]]
name = "joints"
role = "observation"
topic = "/joints"
fields = ["position", "velocity"]
joints = ["b", "a"]

[[modality]]
name = "pose"
role = "observation"
topic = "/pose"

[[modality]]
name = "array"
role = "action"
topic = "/array"

[[modality]]
name = "reward"
role = "reward"
topic = "/reward"
"#;

fn header(t: u64) -> Header {
    Header {
        stamp: Time::from_nanos(t),
        frame_id: "base".into(),
    }
}

/// Message `i` of a type at time `t`, small but with every variable-length
/// part non-empty.
fn message(ty: MsgType, i: usize, t: u64) -> Msg {
    let v = i as f64 * 0.25;
    match ty {
        MsgType::PointCloud2 => Msg::PointCloud2(msgs::PointCloud2::from_xyz(
            header(t),
            &[
                [v as f32, 1.0, 2.0],
                [3.0, v as f32, 5.0],
                [6.0, 7.0, f32::NAN],
            ],
        )),
        MsgType::WrenchStamped => Msg::WrenchStamped(msgs::WrenchStamped {
            header: header(t),
            force: [v, 1.0, 2.0],
            torque: [3.0, 4.0, v],
        }),
        MsgType::JointState => Msg::JointState(msgs::JointState {
            header: header(t),
            name: vec!["a".into(), "b".into()],
            position: vec![v, 1.0],
            velocity: vec![2.0, v],
            effort: vec![],
        }),
        MsgType::PoseStamped => Msg::PoseStamped(msgs::PoseStamped {
            header: header(t),
            position: [v, 0.5, 1.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
        }),
        MsgType::Float32MultiArray => Msg::Float32MultiArray(msgs::Float32MultiArray {
            dim: vec![msgs::MultiArrayDimension {
                label: "a".into(),
                size: 3,
                stride: 3,
            }],
            data_offset: 1,
            data: vec![9.0, v as f32, 1.0, 2.0],
        }),
        MsgType::Float32 => Msg::Float32(v as f32),
        MsgType::Image => Msg::Image(msgs::Image {
            header: header(t),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            // Two bytes of padding per row, as some drivers write.
            step: 11,
            data: (0..22).map(|b| b as u8 * 11 + i as u8).collect(),
        }),
        MsgType::CompressedImage => Msg::CompressedImage(msgs::CompressedImage {
            header: header(t),
            format: "png".into(),
            data: tiny_png(i as u8),
        }),
    }
}

/// A 3 × 2 grey PNG, written by the png crate.
fn tiny_png(shade: u8) -> Vec<u8> {
    let mut out = vec![];
    let mut enc = png::Encoder::new(&mut out, 3, 2);
    enc.set_color(png::ColorType::Grayscale);
    let mut w = enc.write_header().unwrap();
    w.write_image_data(&[shade, 1, 2, 3, 4, 5]).unwrap();
    w.finish().unwrap();
    out
}

/// Three messages per topic, 0.1 s apart, little- or big-endian CDR.
fn recording(little: bool) -> Vec<Raw> {
    let t0 = 1_700_000_000_000_000_000u64;
    let mut out = vec![];
    for i in 0..3 {
        for (topic, ty) in TOPICS {
            let t = t0 + i as u64 * 100_000_000;
            out.push(Raw::new(topic, ty, t, message(ty, i, t).encode(little)));
        }
    }
    out
}

/// Writes an MCAP file with the mcap crate: no chunks, or chunks of each
/// compression.
fn write_mcap(msgs: &[Raw], chunks: Option<Option<mcap::Compression>>) -> Vec<u8> {
    let mut opts = mcap::WriteOptions::new().profile("ros2");
    opts = match chunks {
        None => opts.use_chunks(false),
        Some(c) => opts.compression(c).chunk_size(Some(600)),
    };
    let mut w = opts
        .create(std::io::Cursor::new(Vec::new()))
        .expect("writer");
    let mut chans: BTreeMap<String, u16> = BTreeMap::new();
    for (i, m) in msgs.iter().enumerate() {
        let id = match chans.get(&m.topic) {
            Some(&id) => id,
            None => {
                let s = w
                    .add_schema(&m.schema_name, "ros2msg", m.schema_text.as_bytes())
                    .unwrap();
                let id = w.add_channel(s, &m.topic, "cdr", &BTreeMap::new()).unwrap();
                chans.insert(m.topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: i as u32,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        w.write_to_known_channel(&header, &m.data).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn tiny_config() -> Config {
    Config::from_json(
        r#"{"modalities": [{"name": "obs", "dim": 3, "role": "observation"},
                           {"name": "act", "dim": 2, "role": "action"}],
            "d_model": 8, "n_layers": 1, "n_heads": 2, "mlp_ratio": 2, "level_embed_dim": 4,
            "max_len": 4, "levels": 20, "prediction": "epsilon"}"#,
    )
    .unwrap()
}

fn tiny_model() -> Denoiser {
    Denoiser::init(tiny_config(), 1).unwrap()
}

/// The windows a training state is resumed on (fixed, so that the seed state
/// matches them).
fn train_windows() -> (Vec<f32>, [usize; 3]) {
    let shape = [6, 4, 5];
    let n = shape.iter().product::<usize>();
    ((0..n).map(|i| (i as f32 * 0.37).sin()).collect(), shape)
}

fn tiny_tokenizer_config() -> TokenizerConfig {
    TokenizerConfig {
        encoder_mlp: vec![4],
        encoder_head: vec![4],
        z: 3,
        points: 8,
        decoder: vec![4],
    }
}

fn tiny_image_tokenizer_config() -> ImageTokenizerConfig {
    ImageTokenizerConfig {
        embed: 2,
        hidden: 3,
        z: 2,
        ..ImageTokenizerConfig::for_frame(3, 4, 8)
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(name), bytes).unwrap();
}

/// Regenerates every seed corpus (run on purpose: the files are committed).
#[test]
#[ignore]
fn write_seeds() {
    let r = root();
    let mcap_dir = r.join("mcap");
    write(
        &mcap_dir,
        "plain_le.mcap",
        &write_mcap(&recording(true), None),
    );
    write(
        &mcap_dir,
        "plain_be.mcap",
        &write_mcap(&recording(false), None),
    );
    let none = Some(None);
    write(
        &mcap_dir,
        "chunks_none.mcap",
        &write_mcap(&recording(true), none),
    );
    let zstd = Some(Some(mcap::Compression::Zstd));
    write(
        &mcap_dir,
        "chunks_zstd.mcap",
        &write_mcap(&recording(true), zstd),
    );
    let lz4 = Some(Some(mcap::Compression::Lz4));
    write(
        &mcap_dir,
        "chunks_lz4.mcap",
        &write_mcap(&recording(false), lz4),
    );

    write(
        &r.join("dataset_toml"),
        "all_types.toml",
        DATASET_TOML.as_bytes(),
    );
    let short = "rate_hz = 20.0\nepisodes = [\"episode.mcap\"]\ngap_tolerance_s = 0.5\n\n\
                 [[modality]]\nname = \"wrench\"\nrole = \"observation\"\ntopic = \"/wrench\"\n";
    write(
        &r.join("dataset_toml"),
        "one_modality.toml",
        short.as_bytes(),
    );
    write(
        &r.join("dataset_toml"),
        "cropped.toml",
        DATASET_TOML
            .replace(
                "relative_to = \"pose\"",
                "relative_to = \"pose\"\nbounds = [[-10.0, -10.0, -10.0], [10.0, 10.0, 10.0]]",
            )
            .as_bytes(),
    );
    write(
        &r.join("dataset_toml"),
        "relative_xy.toml",
        DATASET_TOML
            .replace(
                "relative_to = \"pose\"",
                "relative_to = \"pose\"\nrelative_axes = \"xy\"",
            )
            .as_bytes(),
    );

    let cdr = r.join("cdr");
    for ty in ALL_TYPES {
        for little in [true, false] {
            let mut b = vec![ty_index(ty) as u8];
            b.extend(message(ty, 1, 1_700_000_000_000_000_000).encode(little));
            let name = ty.name().rsplit('/').next().unwrap();
            write(
                &cdr,
                &format!("{name}_{}.cdr", if little { "le" } else { "be" }),
                &b,
            );
        }
    }

    let mut cfg = tiny_config();
    write(
        &r.join("config_json"),
        "tiny.json",
        cfg.to_json().as_bytes(),
    );
    cfg.prediction = Some(forcing::config::Prediction::VPrediction);
    cfg.modalities[0].relative_to = Some("act".into());
    write(
        &r.join("config_json"),
        "v_relative.json",
        cfg.to_json().as_bytes(),
    );
    cfg.modalities[0].bounds = Some([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.5]]);
    write(
        &r.join("config_json"),
        "v_cropped.json",
        cfg.to_json().as_bytes(),
    );
    cfg.modalities[0].relative_axes = forcing::config::RelativeAxes::Xy;
    write(
        &r.join("config_json"),
        "v_relative_xy.json",
        cfg.to_json().as_bytes(),
    );
    // The keys a trained and a tuned model record: its data's rate and sampler.
    cfg.set_rate_hz(50.0);
    cfg.set_sampling(forcing::config::Sampling {
        eta: 1.0,
        min_sigma: 0.05,
    });
    write(
        &r.join("config_json"),
        "v_timed.json",
        cfg.to_json().as_bytes(),
    );

    // Labelled anomalies: as `task generate --anomalies` writes them
    // (pretty, with each episode's `seed`), sized ones, and unicode names.
    let labels = r.join("labels");
    let generated = r#"{
  "episodes": [
    {
      "file": "episode_0000.mcap",
      "seed": 11,
      "anomalies": [
        {
          "step": 12,
          "modality": "pc_partial",
          "kind": "extra_points"
        },
        {
          "step": 30,
          "modality": "wrench",
          "kind": "push"
        }
      ]
    },
    {
      "file": "episode_0001.mcap",
      "seed": 12,
      "anomalies": []
    },
    {
      "file": "episode_0002.mcap",
      "seed": 13,
      "anomalies": [
        {
          "step": 8,
          "modality": "wrench",
          "kind": "push"
        }
      ]
    }
  ]
}"#;
    write(&labels, "generated.json", generated.as_bytes());
    let sized = r#"{"episodes":[{"file":"episode_0000.mcap","anomalies":[{"step":3,"modality":"wrench","kind":"push","magnitude":5},{"step":14,"modality":"wrench","kind":"push","magnitude":20.5},{"step":9,"modality":"cube_pose","kind":"jump","magnitude":1.25e-2},{"step":0,"modality":"wrench","kind":"push"}]},{"file":"episode_0001.mcap","anomalies":[{"step":41,"modality":"cube_pose","kind":"jump","magnitude":0.075}]}]}"#;
    write(&labels, "sized.json", sized.as_bytes());
    let unicode = "{\"episodes\": [{\"file\": \"épisode_01.mcap\", \"anomalies\": [\
                   {\"step\": 2, \"modality\": \"wrench\", \"kind\": \"stoß\", \"magnitude\": -3.5},\
                   {\"step\": 5, \"modality\": \"pc\", \"kind\": \"雲の点\"},\
                   {\"step\": 7, \"modality\": \"pc\", \"kind\": \"\\u00e9cho \\ud83e\\udd16\", \"magnitude\": 0}]}]}";
    write(&labels, "unicode.json", unicode.as_bytes());

    // Monitor calibrations: a sweep monitor and an attributed one.
    let names: Vec<String> = ["pc_partial", "wrench", "reward"]
        .iter()
        .map(|n| n.to_string())
        .collect();
    let raw: Vec<f32> = (0..60).map(|i| (i % 7) as f32 * 0.5 + 1.0).collect();
    let iso: Vec<f32> = raw.iter().map(|v| v * 0.3).collect();
    let opts = forcing::anomaly::AnomalyOptions {
        levels: vec![10, 30, 50],
        scoring: forcing::anomaly::Scoring::Sweep,
        samples: 16,
        seed: 0,
    };
    for (name, isolated) in [("sweep.json", None), ("attributed.json", Some(&iso[..]))] {
        let c = Calibration::fit(&raw, isolated, &names, &opts, 10, 0.01, 2).unwrap();
        write(
            &r.join("monitor_json"),
            name,
            serde_json::to_string_pretty(&c).unwrap().as_bytes(),
        );
    }

    let tmp = std::env::temp_dir().join(format!("forcing-fuzz-seeds-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let model = tiny_model();
    let ck = tmp.join("ck.safetensors");
    forcing::checkpoint::save(&model, &ck).unwrap();
    write(
        &r.join("denoiser"),
        "tiny.safetensors",
        &std::fs::read(&ck).unwrap(),
    );

    let fdp = Fdp::init(
        model.clone(),
        &["act".to_string()],
        ResidualConfig {
            d_model: 4,
            n_heads: 1,
            mlp_ratio: 2.0,
        },
        2,
    )
    .unwrap();
    let fp = tmp.join("fdp.safetensors");
    forcing::fdp::format::save(&fdp, &fp).unwrap();
    write(
        &r.join("fdp"),
        "tiny.safetensors",
        &std::fs::read(&fp).unwrap(),
    );

    let tok = Tokenizer::init(tiny_tokenizer_config(), 3).unwrap();
    let tp = tmp.join("tok.safetensors");
    tok.save(&tp).unwrap();
    write(
        &r.join("tokenizer"),
        "tiny.safetensors",
        &std::fs::read(&tp).unwrap(),
    );

    let img = ImageTokenizer::init(tiny_image_tokenizer_config(), 3).unwrap();
    write(
        &r.join("image_tokenizer"),
        "tiny.safetensors",
        &img.to_bytes().unwrap(),
    );

    let (windows, shape) = train_windows();
    let tc = TrainConfig {
        batch: 2,
        total_steps: 4,
        warmup_steps: 1,
        seed: 5,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(model.clone(), windows, shape, tc).unwrap();
    trainer.train(2, |_| {}).unwrap();
    let sp = tmp.join("state.safetensors");
    trainer.save(&sp).unwrap();
    write(
        &r.join("train_state"),
        "tiny.safetensors",
        &std::fs::read(&sp).unwrap(),
    );

    // The inputs of `eval` (x, levels), `sample` (x, levels, noise) and
    // `anomaly` (x) for the tiny model: B = 2, T = 3, D = 5, M = 2.
    let x: Vec<f32> = (0..2 * 3 * 5).map(|i| i as f32 * 0.1).collect();
    let levels: Vec<i32> = (0..2 * 3 * 2).map(|i| i % 21).collect();
    let noise: Vec<f32> = (0..2 * 3 * 5).map(|i| -(i as f32) * 0.01).collect();
    let all = [
        ("x".to_string(), vec![2, 3, 5], Out::F32(&x)),
        ("levels".to_string(), vec![2, 3, 2], Out::I32(&levels)),
        ("noise".to_string(), vec![2, 3, 5], Out::F32(&noise)),
    ];
    let bytes = tensors::to_bytes(&all, None).unwrap();
    write(&r.join("tensors"), "eval_sample.safetensors", &bytes);
    let only_x = [("x".to_string(), vec![1, 4, 5], Out::F32(&x[..20]))];
    write(
        &r.join("tensors"),
        "anomaly.safetensors",
        &tensors::to_bytes(&only_x, None).unwrap(),
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

fn ty_index(ty: MsgType) -> usize {
    ALL_TYPES.iter().position(|&t| t == ty).unwrap()
}

// ---------------------------------------------------------------- fields

/// The length and size fields of an MCAP file: every record's length, a
/// chunk's sizes, the first string length of each record, and (for
/// top-level messages) the CDR words of the message data.
fn mcap_fields(b: &[u8]) -> Vec<Field> {
    let mut out = vec![];
    walk_records(b, 8, &mut out, true);
    out
}

fn walk_records(b: &[u8], start: usize, out: &mut Vec<Field>, top: bool) {
    let mut pos = start;
    while pos + 9 <= b.len() {
        let op = b[pos];
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
        out.push(Field::le(pos + 1, 8));
        let body = pos + 9;
        if len > b.len() - body {
            break;
        }
        match op {
            0x03 => out.extend([Field::le(body, 2), Field::le(body + 2, 4)]),
            0x04 => out.extend([
                Field::le(body, 2),
                Field::le(body + 2, 2),
                Field::le(body + 4, 4),
            ]),
            0x05 => {
                out.push(Field::le(body, 2));
                let data = body + 22;
                let mut at = data + 4;
                while at + 4 <= body + len {
                    out.push(Field::le(at, 4));
                    at += 4;
                }
            }
            0x06 if top => {
                out.extend([
                    Field::le(body + 16, 8),
                    Field::le(body + 24, 4),
                    Field::le(body + 28, 4),
                ]);
                if body + 32 <= b.len() {
                    let clen =
                        u32::from_le_bytes(b[body + 28..body + 32].try_into().unwrap()) as usize;
                    let at = body + 32 + clen;
                    if at + 8 <= b.len() {
                        out.push(Field::le(at, 8));
                        // Uncompressed chunks: their records too.
                        if clen == 0 {
                            walk_records(b, at + 8, out, false);
                        }
                    }
                }
            }
            _ => {}
        }
        pos = body + len;
        if !top && pos >= b.len() {
            break;
        }
    }
}

/// A safetensors file's header length.
fn safetensors_fields(_: &[u8]) -> Vec<Field> {
    vec![Field::le(0, 8)]
}

/// A safetensors file's JSON header (config, shapes, offsets), behind its
/// u64 length.
fn safetensors_regions(b: &[u8]) -> Vec<Region> {
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    vec![Region {
        len_field: Field::le(0, 8),
        start: 8,
        end: 8 + n,
    }]
}

/// The body of every top-level MCAP record, behind its u64 length (for the
/// files without chunks, the messages' CDR).
fn mcap_regions(b: &[u8]) -> Vec<Region> {
    let mut out = vec![];
    let mut pos = 8;
    while pos + 9 <= b.len() {
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if len > b.len() - pos - 9 {
            break;
        }
        out.push(Region {
            len_field: Field::le(pos + 1, 8),
            start: pos + 9,
            end: pos + 9 + len,
        });
        pos += 9 + len;
    }
    out
}

fn no_regions(_: &[u8]) -> Vec<Region> {
    vec![]
}

/// The 4-byte words of a CDR message after the type byte and its header.
fn cdr_fields(b: &[u8]) -> Vec<Field> {
    (5..b.len().saturating_sub(3))
        .step_by(4)
        .map(|at| Field::le(at, 4))
        .collect()
}

fn no_fields(_: &[u8]) -> Vec<Field> {
    vec![]
}

// ---------------------------------------------------------------- targets

/// A scratch folder for one target's inputs.
fn scratch(target: &str) -> PathBuf {
    // Every input is written to a file (the loaders take paths); in memory
    // where the system has a RAM disk, since a loaded disk makes that the
    // slowest step.
    let shm = Path::new("/dev/shm");
    let base = if shm.is_dir() {
        shm.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    let d = base.join(format!("forcing-fuzz-{}-{target}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

type Fields = fn(&[u8]) -> Vec<Field>;
type Regions = fn(&[u8]) -> Vec<Region>;

fn target(name: &str, allowance: usize, fields: Fields, regions: Regions) -> Target<'_> {
    Target {
        name,
        inputs: CI_INPUTS,
        allowance,
        fields,
        regions,
    }
}

/// A safetensors target: the header length and the header as a region.
fn st_target(name: &str, allowance: usize) -> Target<'_> {
    target(name, allowance, safetensors_fields, safetensors_regions)
}

/// A recording through `Dataset::load`: MCAP records, chunks, schemas,
/// channels and the CDR of the six non-camera message types (camera frames
/// are the `cdr` and `image` targets'). The allowance covers the
/// aligned features the tick cap allows (10 000 ticks of the TOML's 33
/// floats, as a growing vector) and the decoder contexts.
#[test]
fn fuzz_mcap() {
    let dir = scratch("mcap");
    let toml = dir.join("dataset.toml");
    std::fs::write(&toml, DATASET_TOML).unwrap();
    let episode = dir.join("episode.mcap");
    fuzz(
        &target("mcap", 4 << 20, mcap_fields, mcap_regions),
        move |b| {
            std::fs::write(&episode, b).unwrap();
            Dataset::load_with(&toml, false).map(|_| ())
        },
    );
}

/// The dataset TOML, over a valid recording of all six types. The TOML sets
/// the size of what is built (`points` up to 65 536, `rate_hz`), so the
/// allowance is that of the largest dataset the limits let a 1 KB TOML ask
/// of this recording.
#[test]
fn fuzz_dataset_toml() {
    let dir = scratch("dataset_toml");
    let mcap = std::fs::read(root().join("mcap/chunks_zstd.mcap")).unwrap();
    std::fs::write(dir.join("episode.mcap"), mcap).unwrap();
    let toml = dir.join("dataset.toml");
    fuzz(
        &target("dataset_toml", 64 << 20, no_fields, no_regions),
        move |b| {
            std::fs::write(&toml, b).unwrap();
            Dataset::load_with(&toml, false).map(|_| ())
        },
    );
}

/// One CDR message of each type (the first byte picks it), decoded and
/// turned into features as the dataset does.
#[test]
fn fuzz_cdr() {
    fuzz(&target("cdr", 64 << 10, cdr_fields, no_regions), |b| {
        let Some((&t, body)) = b.split_first() else {
            return Ok(());
        };
        let ty = ALL_TYPES[t as usize % ALL_TYPES.len()];
        let msg = Msg::decode(ty, body)?;
        // The files inside a CompressedImage are the `image` target's.
        if ty == MsgType::CompressedImage {
            return Ok(());
        }
        let points = (ty == MsgType::PointCloud2).then_some(16);
        let image = ImageOptions {
            width: Some(8),
            height: Some(8),
            ..Default::default()
        };
        let image = if ty == MsgType::Image {
            image
        } else {
            Default::default()
        };
        let mut ex = Extractor::new(ty, None, None, points, &image)?;
        let mut out = vec![];
        ex.extract(&msg, &mut out)
    });
}

/// The length fields of a PNG (each chunk's, and IHDR's width and height)
/// or a JPEG (each marker segment's, and the frame's height and width).
fn image_fields(b: &[u8]) -> Vec<Field> {
    let be = |at, width| Field {
        at,
        width,
        big: true,
    };
    let mut out = vec![];
    if b.starts_with(b"\x89PNG") {
        let mut pos = 8;
        while pos + 8 <= b.len() {
            out.push(be(pos, 4));
            if &b[pos + 4..pos + 8] == b"IHDR" {
                out.extend([be(pos + 8, 4), be(pos + 12, 4)]);
            }
            let len = u32::from_be_bytes(b[pos..pos + 4].try_into().unwrap()) as usize;
            pos += 12 + len;
        }
    } else {
        let mut pos = 2;
        while pos + 4 <= b.len() && b[pos] == 0xFF {
            let marker = b[pos + 1];
            out.push(be(pos + 2, 2));
            if (0xC0..=0xC2).contains(&marker) {
                out.extend([be(pos + 5, 2), be(pos + 7, 2)]);
            }
            if marker == 0xDA {
                break;
            }
            pos += 2 + u16::from_be_bytes([b[pos + 2], b[pos + 3]]) as usize;
        }
    }
    out
}

/// A JPEG or PNG file as a CompressedImage's data, decoded and resized as a
/// dataset does. Headers may declare up to 1024 pixels per file byte (a
/// PNG's deflate bound is about the same), each held as bytes and as f32
/// values (15 bytes a pixel): 60 MB for a 4 KB input, within 64 MiB.
#[test]
fn fuzz_image() {
    fuzz(&target("image", 64 << 20, image_fields, no_regions), |b| {
        let m = msgs::CompressedImage {
            header: header(0),
            format: String::new(),
            data: b.to_vec(),
        };
        let pic = Picture::from_compressed(&m)?;
        let mut spec = ImageSpec::new(Some(16), Some(12), None, None)?;
        let mut out = vec![];
        spec.extract(&pic, &mut out)
    });
}

/// A model config JSON through the config parser.
#[test]
fn fuzz_config_json() {
    fuzz(
        &target("config_json", 64 << 10, no_fields, no_regions),
        |b| {
            let text = std::str::from_utf8(b).map_err(|e| e.to_string())?;
            let c = Config::from_json(text).map_err(|e| e.to_string())?;
            let _ = c.to_json();
            // The runtime's defaults read the recorded rate and sampler.
            forcing::runtime::RuntimeOptions::for_model(&c).map_err(|e| e.to_string())?;
            Ok::<(), String>(())
        },
    );
}

/// The allowance of the model-file targets: the seed model's own size (its
/// parameters as loaded) with room for the parse's maps, and the noise
/// schedule a file may declare (K + 1 values in f64 and f32 while it is
/// built, for K up to `MAX_LEVELS`).
fn model_allowance(target: &str) -> usize {
    let seed = root().join(target).join("tiny.safetensors");
    let schedule = 32 * forcing::checkpoint::MAX_LEVELS;
    2 * std::fs::metadata(seed).unwrap().len() as usize + (256 << 10) + schedule
}

#[test]
fn fuzz_denoiser() {
    let path = scratch("denoiser").join("ck.safetensors");
    fuzz(
        &st_target("denoiser", model_allowance("denoiser")),
        move |b| {
            std::fs::write(&path, b).unwrap();
            forcing::checkpoint::load(&path).map(|_| ())
        },
    );
}

#[test]
fn fuzz_fdp() {
    let path = scratch("fdp").join("fdp.safetensors");
    fuzz(&st_target("fdp", model_allowance("fdp")), move |b| {
        std::fs::write(&path, b).unwrap();
        forcing::fdp::format::load(&path).map(|_| ())
    });
}

#[test]
fn fuzz_tokenizer() {
    let path = scratch("tokenizer").join("tok.safetensors");
    fuzz(
        &st_target("tokenizer", model_allowance("tokenizer")),
        move |b| {
            std::fs::write(&path, b).unwrap();
            Tokenizer::load(&path).map(|_| ())
        },
    );
}

/// Either kind of tokenizer file through `Encoders::load` (what every
/// `--tokenizer` flag does); the seed is an image tokenizer.
#[test]
fn fuzz_image_tokenizer() {
    let path = scratch("image_tokenizer").join("img.safetensors");
    fuzz(
        &st_target("image_tokenizer", model_allowance("image_tokenizer")),
        move |b| {
            std::fs::write(&path, b).unwrap();
            Encoders::load(&[&path]).map(|_| ())
        },
    );
}

/// A training state through `Trainer::resume` (what `forcing train
/// --resume` does), on the windows it was saved with.
#[test]
fn fuzz_train_state() {
    let path = scratch("train_state").join("state.safetensors");
    let (windows, shape) = train_windows();
    // The state's run config sets the batch, and the trainer's workspace
    // (about 4 KiB per window of this model, measured) is allocated for it.
    let workspace = 8 * 1024 * forcing::train::trainer::MAX_BATCH;
    let allowance = model_allowance("train_state") + 8 * windows.len() * 4 + workspace;
    fuzz(&st_target("train_state", allowance), move |b| {
        std::fs::write(&path, b).unwrap();
        Trainer::resume(&path, windows.clone(), shape).map(|_| ())
    });
}

/// The tensor input file of `eval`, `sample` and `anomaly`, read and taken
/// apart against the tiny model as those commands do (`x [B, T, D]` with
/// 1 ≤ T ≤ max_len, `levels [B, T, M]` in 0..=K, `noise` like `x`, nothing
/// else).
#[test]
fn fuzz_tensors() {
    let path = scratch("tensors").join("input.safetensors");
    let c = tiny_config();
    fuzz(&st_target("tensors", 64 << 10), move |b| {
        std::fs::write(&path, b).unwrap();
        let mut file = TensorFile::read(&path)?;
        let (shape, _x) = file.take_f32("x", &[None, None, Some(c.feature_dim())])?;
        let (bt, t) = (shape[0], shape[1]);
        forcing::ensure!(bt >= 1 && t >= 1 && t <= c.max_len, "bad x shape");
        if file.has("levels") {
            let (_, l) = file.take_i32("levels", &[Some(bt), Some(t), Some(c.n_modalities())])?;
            forcing::ensure!(
                l.iter().all(|&v| v >= 0 && v as usize <= c.levels),
                "bad level"
            );
        }
        if file.has("noise") {
            file.take_f32("noise", &[Some(bt), Some(t), Some(c.feature_dim())])?;
        }
        forcing::ensure!(file.remaining().is_empty(), "extra tensors");
        Ok(())
    });
}

/// The labelled-anomaly JSON `forcing monitor eval` reads, through the same
/// `LabelFile::load`; its error must stay one line (serde quotes a key as
/// written). JSON declares no sizes: what is built grows with the input, at
/// most about 6 bytes per input byte (a 34-byte label is a 72-byte struct in
/// a doubling vector), and the mutator keeps inputs within a few KiB.
#[test]
fn fuzz_labels() {
    fuzz_json_file("labels", "anomalies.json", |p| {
        LabelFile::load(p).map(|_| ())
    });
}

/// A monitor's `monitor.json` through `Calibration::load` and `validate`, as
/// `monitor score` and `eval` open a folder; one-line errors. As the labels,
/// JSON declares no sizes.
#[test]
fn fuzz_monitor_json() {
    fuzz_json_file("monitor_json", "monitor.json", |p| {
        Calibration::load(p).and_then(|c| c.validate(1000))
    });
}

/// Target `name`: each input written to a file `file` and read by `load`,
/// whose errors must stay on one line.
fn fuzz_json_file(
    name: &str,
    file: &str,
    load: impl Fn(&Path) -> forcing::error::Result<()> + Send + 'static,
) {
    let path = scratch(name).join(file);
    fuzz(&target(name, 64 << 10, no_fields, no_regions), move |b| {
        std::fs::write(&path, b).unwrap();
        let r = load(&path);
        if let Err(e) = &r {
            assert!(!e.to_string().contains(['\n', '\r']), "{e:?}");
        }
        r
    });
}

/// A policy server frame (msgpack-numpy observations or a control frame)
/// through the server's decoder, as `forcing serve` reads each client frame.
/// rmpv reserves up to 64 KiB for a declared string or binary length before
/// reading it, hence the allowance; the server bounds frames at 1 MiB.
#[test]
fn fuzz_serve_frame() {
    fuzz(
        &target("serve_frame", 256 << 10, no_fields, no_regions),
        |b| forcing::serve::decode_observation(b).map(|_| ()),
    );
}
