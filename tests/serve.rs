//! `forcing serve` (`forcing::serve`): the msgpack-numpy decoder against
//! frames built as openpi's msgpack_numpy writes them and against 20k
//! mutated ones, batched plans against each window's plan alone, and the
//! server through a websocket client: metadata, plans against the streaming
//! runtime's, episode control, error frames, bad clients, the API key, the
//! health check, batching, a closed loop against `task eval`, and a drain
//! on SIGTERM.

mod common;

use common::*;
use forcing::config::Prediction;
use forcing::cpu::CpuDenoiser;
use forcing::device::DeviceChoice;
use forcing::evaluate::{self, ClosedLoop};
use forcing::level::{Block, Blocks};
use forcing::model::Denoiser;
use forcing::rng::Rng;
use forcing::runtime::{PolicyRuntime, Reading, RuntimeOptions};
use forcing::sampler::{sample, sample_windows, SampleOptions};
use forcing::serve::protocol::{Control, Request};
use forcing::serve::{decode_observation, Policy, ServeOptions, Server};
use forcing::task::sim::{Observation, SimOptions, Simulator};
use forcing::tokenizer::Tokenizer;
use rmpv::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest, Message, WebSocket};

// ---------------------------------------------------------------------------
// Frames as openpi_client.msgpack_numpy writes them.

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// `pack_array` of msgpack_numpy: bytes keys, `dtype.str`, the raw buffer.
fn np_array(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from(dtype)),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

fn f32_array(shape: &[usize], v: &[f32]) -> Value {
    np_array(
        "<f4",
        shape,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

fn frame(entries: Vec<(&str, Value)>) -> Vec<u8> {
    let v = Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    );
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &v).unwrap();
    out
}

/// A decoded reading: its shape and values, or none (nil).
type Decoded = Option<(Vec<usize>, Vec<f32>)>;

fn observation(bytes: &[u8]) -> Vec<(String, Decoded)> {
    match decode_observation(bytes).unwrap() {
        Request::Observation(o) => o
            .into_iter()
            .map(|(n, a)| (n, a.map(|a| (a.shape, a.values))))
            .collect(),
        other => panic!("not an observation: {other:?}"),
    }
}

/// Random arrays in every dtype a numpy client may send, each decoded to
/// the f32 values it holds.
#[test]
fn frames_decode_as_msgpack_numpy_writes_them() {
    let mut rng = Rng::new(fresh_seed("serve decode"));
    for _ in 0..50 {
        let rows = 1 + rng.below(40) as usize;
        let shape = if rng.uniform() < 0.5 {
            vec![rows]
        } else {
            vec![rows, 3]
        };
        let n: usize = shape.iter().product();
        let want: Vec<f64> = (0..n).map(|_| rng.normal() * 10.0).collect();
        let ints: Vec<i64> = want.iter().map(|x| x.round() as i64).collect();
        let cases: Vec<(&str, Vec<u8>, Vec<f32>)> = vec![
            (
                "<f4",
                want.iter()
                    .flat_map(|x| (*x as f32).to_le_bytes())
                    .collect(),
                want.iter().map(|x| *x as f32).collect(),
            ),
            (
                ">f4",
                want.iter()
                    .flat_map(|x| (*x as f32).to_be_bytes())
                    .collect(),
                want.iter().map(|x| *x as f32).collect(),
            ),
            (
                "<f8",
                want.iter().flat_map(|x| x.to_le_bytes()).collect(),
                want.iter().map(|x| *x as f32).collect(),
            ),
            (
                "<f2",
                want.iter()
                    .flat_map(|x| half::f16::from_f64(*x).to_le_bytes())
                    .collect(),
                want.iter()
                    .map(|x| half::f16::from_f64(*x).to_f32())
                    .collect(),
            ),
            (
                "<i8",
                ints.iter().flat_map(|x| x.to_le_bytes()).collect(),
                ints.iter().map(|x| *x as f32).collect(),
            ),
            (
                "<i2",
                ints.iter()
                    .flat_map(|x| (*x as i16).to_le_bytes())
                    .collect(),
                ints.iter().map(|x| *x as i16 as f32).collect(),
            ),
            (
                "|u1",
                ints.iter().map(|x| *x as u8).collect(),
                ints.iter().map(|x| *x as u8 as f32).collect(),
            ),
        ];
        for (dtype, data, values) in cases {
            let got = observation(&frame(vec![("wrench", np_array(dtype, &shape, data))]));
            assert_eq!(got.len(), 1);
            assert_eq!(got[0].0, "wrench");
            let (s, v) = got[0].1.clone().unwrap();
            assert_eq!(s, shape, "{dtype}");
            assert_eq!(v, values, "{dtype}");
        }
        // Plain msgpack numbers and lists, str keys, nil: other clients' forms.
        let flat: Vec<f32> = want.iter().map(|x| *x as f32).collect();
        let list = Value::Array(flat.iter().map(|&x| Value::F32(x)).collect());
        let nested = Value::Array(
            flat.chunks(1)
                .map(|c| {
                    Value::Array(vec![
                        Value::F64(c[0] as f64),
                        Value::from(2),
                        Value::from(-3),
                    ])
                })
                .collect(),
        );
        let str_keys = Value::Map(vec![
            (Value::from("__ndarray__"), Value::Boolean(true)),
            (
                Value::from("data"),
                Value::Binary(flat.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            (Value::from("dtype"), Value::from("<f4")),
            (
                Value::from("shape"),
                Value::Array(vec![Value::from(n as u64)]),
            ),
        ]);
        let scalar = Value::Map(vec![
            (bin("__npgeneric__"), Value::Boolean(true)),
            (bin("data"), Value::F64(want[0])),
            (bin("dtype"), Value::from("<f8")),
        ]);
        let got = observation(&frame(vec![
            ("a", list),
            ("b", nested),
            ("c", str_keys),
            ("d", scalar),
            ("e", Value::Nil),
            ("f", Value::from(7)),
        ]));
        assert_eq!(got[0].1, Some((vec![n], flat.clone())));
        let nested_want: Vec<f32> = flat.iter().flat_map(|&x| [x, 2.0, -3.0]).collect();
        assert_eq!(got[1].1, Some((vec![n, 3], nested_want)));
        assert_eq!(got[2].1, Some((vec![n], flat.clone())));
        assert_eq!(got[3].1, Some((vec![], vec![want[0] as f32])));
        assert_eq!(got[4].1, None);
        assert_eq!(got[5].1, Some((vec![], vec![7.0])));
    }
    // Control frames.
    let start = frame(vec![
        ("__ctrl__", Value::from("episode_start")),
        ("seed", Value::from(42)),
    ]);
    assert_eq!(
        decode_observation(&start).unwrap(),
        Request::Control(Control::EpisodeStart { seed: Some(42) })
    );
    let end = frame(vec![("__ctrl__", Value::from("episode_end"))]);
    assert_eq!(
        decode_observation(&end).unwrap(),
        Request::Control(Control::EpisodeEnd)
    );
}

fn refused(bytes: &[u8], why: &str) {
    match decode_observation(bytes) {
        Ok(r) => panic!("accepted {r:?}, expected '{why}'"),
        Err(e) => {
            let e = e.to_string();
            assert!(e.contains(why), "'{e}' does not say '{why}'");
            assert!(!e.contains('\n'), "'{e}' is not one line");
        }
    }
}

#[test]
fn bad_frames_are_refused_by_name() {
    let ok = f32_array(&[6], &[0.0; 6]);
    refused(&[0x82, 0xa1, b'a'], "not msgpack");
    refused(&[], "not msgpack");
    refused(&[0xc0], "msgpack nil, not a map");
    let mut trailing = frame(vec![("wrench", ok.clone())]);
    trailing.push(0);
    refused(&trailing, "1 bytes after");
    let mut list = Vec::new();
    rmpv::encode::write_value(&mut list, &Value::Array(vec![])).unwrap();
    refused(&list, "not a map");
    refused(
        &frame(vec![("wrench", ok.clone()), ("wrench", ok.clone())]),
        "given twice",
    );
    refused(
        &frame(vec![("wrench", np_array("<f4", &[7], vec![0; 24]))]),
        "does not match its 24 data bytes",
    );
    // A shape whose product overflows allocates nothing.
    refused(
        &frame(vec![(
            "wrench",
            np_array("<f4", &[1 << 40, 1 << 40, 1 << 40], vec![0; 8]),
        )]),
        "does not match",
    );
    refused(
        &frame(vec![("wrench", np_array("<c8", &[1], vec![0; 8]))]),
        "not a float or integer",
    );
    refused(
        &frame(vec![("wrench", np_array("|b1", &[1], vec![1]))]),
        "boolean",
    );
    refused(
        &frame(vec![("wrench", np_array("f4", &[1], vec![0; 4]))]),
        "not a numpy dtype",
    );
    refused(
        &frame(vec![("wrench", Value::from("hello"))]),
        "'wrench': a msgpack string",
    );
    refused(
        &frame(vec![(
            "wrench",
            Value::Array(vec![
                Value::Array(vec![Value::from(1)]),
                Value::Array(vec![]),
            ]),
        )]),
        "row 1 has 0 values",
    );
    refused(
        &frame(vec![("__ctrl__", Value::from("reboot"))]),
        "unknown control 'reboot'",
    );
    refused(
        &frame(vec![
            ("__ctrl__", Value::from("episode_end")),
            ("wrench", ok),
        ]),
        "takes no key 'wrench'",
    );
    refused(
        &frame(vec![
            ("__ctrl__", Value::from("episode_start")),
            ("seed", Value::from(-1)),
        ]),
        "seed must be an integer",
    );
    // Nesting deeper than an observation needs.
    let mut deep = Value::from(1);
    for _ in 0..100 {
        deep = Value::Array(vec![deep]);
    }
    refused(&frame(vec![("wrench", deep)]), "not msgpack");
}

/// Valid frames with bytes flipped, cut, duplicated or inserted: the
/// decoder answers every one (with a value or an error), and what decodes
/// goes through a session without a panic either.
#[test]
fn mutated_frames_never_panic() {
    let mut rng = Rng::new(fresh_seed("serve mutations"));
    let (model, tok) = shipped();
    let policy = std::sync::Arc::new(
        Policy::new(&model, tok.into(), quick(0), model.config.prediction()).unwrap(),
    );
    let mut session = forcing::serve::session::Session::new(policy).unwrap();
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let obs = sim.reset(rng.next_u64());
    let seeds = [
        obs_frame(&model, &obs),
        frame(vec![
            ("__ctrl__", Value::from("episode_start")),
            ("seed", Value::from(3)),
        ]),
        frame(vec![
            (
                "wrench",
                Value::Array((0..6).map(|i| Value::F32(i as f32)).collect()),
            ),
            ("proprio", Value::Nil),
        ]),
    ];
    let (mut decoded, mut planned) = (0, 0);
    for _ in 0..20_000 {
        let mut f = seeds[rng.below(seeds.len() as u64) as usize].clone();
        for _ in 0..1 + rng.below(4) {
            let at = rng.below(f.len() as u64 + 1) as usize;
            match rng.below(5) {
                0 if at < f.len() => f[at] = rng.next_u64() as u8,
                1 if at < f.len() => f[at] ^= 1 << rng.below(8),
                2 => f.truncate(at),
                3 => f.insert(at.min(f.len()), rng.next_u64() as u8),
                _ if at < f.len() => {
                    // A length byte pushed to an extreme.
                    f[at] = [0x00, 0x7f, 0x80, 0xff, 0xdc, 0xdd, 0xc6][rng.below(7) as usize]
                }
                _ => {}
            }
        }
        if let Ok(r) = decode_observation(&f) {
            decoded += 1;
            // Planning is the batcher's; the session only builds the window.
            if let Ok(forcing::serve::session::Step::Plan(_)) = session.step(r) {
                planned += 1;
            }
        }
    }
    // Some mutations stay valid (a flipped float bit), most do not.
    assert!(decoded > 100 && decoded < 20_000, "{decoded} decoded");
    assert!(planned > 0, "no mutated observation was plannable");
}

// ---------------------------------------------------------------------------
// Batching.

/// Windows sampled as one batch, each with its own seed, are the plans the
/// sampler makes of each alone (the batched forward's rounding aside; one
/// window is exactly `sample`).
#[test]
fn batched_windows_are_each_windows_plan() {
    let mut rng = Rng::new(fresh_seed("serve batch"));
    for (prediction, eta) in [(Prediction::VPrediction, 1.0), (Prediction::Epsilon, 0.0)] {
        let c = policy_config(prediction);
        let model = random_model(c.clone(), rng.next_u64());
        let mut cpu = CpuDenoiser::new(model.clone());
        let (t_len, m) = (2 + rng.below(4) as usize, c.n_modalities());
        // Up to 12 windows: from 8 on the windows draw their noise on both
        // cores (`sample_windows` splits them four or more to a thread).
        let n = 2 + rng.below(11) as usize;
        let opts = SampleOptions {
            steps: 2 + rng.below(5) as usize,
            eta,
            min_sigma: 0.05 * eta,
            ..SampleOptions::defaults(prediction, 2)
        };
        let mut x = Vec::new();
        let mut blocks = Blocks::filled(n, t_len, m, Block::Discard);
        let mut seeds = Vec::new();
        for b in 0..n {
            x.extend(rng.normals(t_len * c.feature_dim()));
            for t in 0..t_len {
                blocks.block[(b * t_len + t) * m + 1] = Block::Target;
                if rng.uniform() < 0.7 {
                    blocks.block[(b * t_len + t) * m] = Block::Condition;
                }
            }
            seeds.push(rng.next_u64());
        }
        let batched = sample_windows(&mut cpu, &x, &blocks, &seeds, &opts).unwrap();
        let w = t_len * c.feature_dim();
        for b in 0..n {
            let one = Blocks {
                batch: 1,
                block: blocks.block[b * t_len * m..(b + 1) * t_len * m].to_vec(),
                cond_level: blocks.cond_level[b * t_len * m..(b + 1) * t_len * m].to_vec(),
                ..blocks.clone()
            };
            let xb = &x[b * w..(b + 1) * w];
            let o = SampleOptions {
                seed: seeds[b],
                ..opts.clone()
            };
            let alone = sample(&mut cpu, xb, &one, None, &o).unwrap();
            let err = rel_err(&batched[b * w..(b + 1) * w], &alone);
            assert!(err < 1e-5, "{prediction:?} window {b}: off by {err}");
            let single = sample_windows(&mut cpu, xb, &one, &seeds[b..b + 1], &opts).unwrap();
            assert_eq!(single, alone, "one window is exactly the sampler's plan");
        }
        assert!(sample_windows(&mut cpu, &x, &blocks, &seeds[1..], &opts)
            .unwrap_err()
            .to_string()
            .contains("seeds for a batch of"));
    }
}

// ---------------------------------------------------------------------------
// The server through a websocket client.

fn shipped() -> (Denoiser, Tokenizer) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let model = forcing::checkpoint::load(&root.join("denoiser.safetensors")).unwrap();
    let tok = Tokenizer::load(&root.join("tokenizer.safetensors")).unwrap();
    (model, tok)
}

/// The shipped model's runtime defaults with fewer DDIM steps.
fn quick(seed: u64) -> RuntimeOptions {
    let (model, _) = shipped();
    RuntimeOptions {
        steps: 5,
        seed,
        ..RuntimeOptions::for_model(&model.config).unwrap()
    }
}

fn start(rt: RuntimeOptions, tweak: impl FnOnce(&mut ServeOptions)) -> Server {
    let (model, tok) = shipped();
    let mut opts = ServeOptions::new("127.0.0.1:0".parse().unwrap());
    tweak(&mut opts);
    let policy = Policy::new(&model, tok.into(), rt, model.config.prediction()).unwrap();
    Server::start(
        policy,
        move || forcing::device::open(model, DeviceChoice::Cpu),
        opts,
    )
    .unwrap()
}

/// The frame of a simulator observation: every sensed modality by name,
/// features `[d]` and clouds `[P, 3]` as float32; missing sensors left out.
fn obs_frame(model: &Denoiser, obs: &Observation) -> Vec<u8> {
    let c = &model.config;
    let readings = evaluate::readings(c, &Default::default(), obs).unwrap();
    let entries = c
        .modalities
        .iter()
        .zip(readings)
        .filter_map(|(m, r)| match r {
            Reading::Features(v) => Some((m.name.as_str(), f32_array(&[v.len()], &v))),
            Reading::Points(p) => Some((m.name.as_str(), f32_array(&[p.len() / 3, 3], &p))),
            // The served models read no camera.
            Reading::Frame(_) | Reading::Missing => None,
        })
        .collect();
    frame(entries)
}

struct Client {
    ws: WebSocket<TcpStream>,
    meta: Value,
}

#[derive(Debug)]
enum Reply {
    Binary(Value),
    Text(String),
    Closed(String),
}

fn connect(addr: SocketAddr, key: Option<&str>) -> Result<Client, tungstenite::Error> {
    let stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    let mut req = format!("ws://{addr}/").into_client_request().unwrap();
    if let Some(k) = key {
        req.headers_mut()
            .insert("Authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let (ws, _) = tungstenite::client(req, stream).map_err(|e| match e {
        tungstenite::HandshakeError::Failure(e) => e,
        tungstenite::HandshakeError::Interrupted(_) => panic!("blocking handshake interrupted"),
    })?;
    let mut c = Client {
        ws,
        meta: Value::Nil,
    };
    c.meta = match c.recv() {
        Reply::Binary(v) => v,
        other => panic!("no metadata: {other:?}"),
    };
    Ok(c)
}

impl Client {
    fn recv(&mut self) -> Reply {
        loop {
            match self.ws.read() {
                Ok(Message::Binary(b)) => {
                    return Reply::Binary(rmpv::decode::read_value(&mut &b[..]).unwrap())
                }
                Ok(Message::Text(t)) => return Reply::Text(t.to_string()),
                Ok(Message::Close(f)) => {
                    return Reply::Closed(f.map(|f| f.reason.to_string()).unwrap_or_default())
                }
                Ok(_) => continue,
                Err(e) => return Reply::Closed(e.to_string()),
            }
        }
    }

    fn ask(&mut self, bytes: Vec<u8>) -> Reply {
        self.ws.send(Message::Binary(bytes.into())).unwrap();
        self.recv()
    }

    /// An observation's plan: the `[H, A]` actions and the batch it was in.
    fn plan(&mut self, bytes: Vec<u8>) -> (Vec<usize>, Vec<f32>, u64) {
        match self.ask(bytes) {
            Reply::Binary(v) => {
                let (shape, a) = ndarray(get(&v, "actions"));
                (shape, a, get(&v, "batch").as_u64().unwrap())
            }
            other => panic!("no plan: {other:?}"),
        }
    }

    fn control(&mut self, what: &str, seed: Option<u64>) -> Value {
        let mut e = vec![("__ctrl__", Value::from(what))];
        if let Some(s) = seed {
            e.push(("seed", Value::from(s)));
        }
        match self.ask(frame(e)) {
            Reply::Binary(v) => v,
            other => panic!("no control answer: {other:?}"),
        }
    }
}

fn get<'a>(v: &'a Value, key: &str) -> &'a Value {
    let Value::Map(m) = v else {
        panic!("{v} is not a map")
    };
    m.iter()
        .find(|(k, _)| match k {
            Value::String(s) => s.as_str() == Some(key),
            Value::Binary(b) => b == key.as_bytes(),
            _ => false,
        })
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no '{key}' in {v}"))
}

/// A reply's array, read as msgpack_numpy's `unpack_array` reads it: the
/// marker under a bytes key, little-endian float32 data.
fn ndarray(v: &Value) -> (Vec<usize>, Vec<f32>) {
    let Value::Map(m) = v else { panic!("{v}") };
    assert!(
        m.iter()
            .any(|(k, v)| *k == bin("__ndarray__") && *v == Value::Boolean(true)),
        "no b\"__ndarray__\" key in {v}"
    );
    assert_eq!(get(v, "dtype").as_str(), Some("<f4"));
    let shape: Vec<usize> = match get(v, "shape") {
        Value::Array(a) => a.iter().map(|d| d.as_u64().unwrap() as usize).collect(),
        other => panic!("shape {other}"),
    };
    let Value::Binary(data) = get(v, "data") else {
        panic!("data")
    };
    let values: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(values.len(), shape.iter().product::<usize>());
    (shape, values)
}

/// Metadata, a plan that is the streaming runtime's, episode control and
/// the plan seeds, error frames that leave the connection usable.
#[test]
fn a_client_gets_metadata_plans_and_control_answers() {
    let mut rng = Rng::new(fresh_seed("serve client"));
    let seed = rng.next_u64() >> 1;
    let rt = quick(seed);
    let server = start(rt.clone(), |_| {});
    let (model, tok) = shipped();
    let mut c = connect(server.addr(), None).unwrap();
    let m = &c.meta;
    assert_eq!(get(m, "server").as_str(), Some("forcing"));
    assert_eq!(
        get(m, "forcing_version").as_str(),
        Some(env!("CARGO_PKG_VERSION"))
    );
    assert_eq!(get(m, "action_dim").as_u64(), Some(4));
    assert_eq!(
        get(m, "action_horizon").as_u64(),
        Some(rt.future as u64 + 1)
    );
    assert_eq!(get(m, "execute").as_u64(), Some(rt.execute as u64));
    assert_eq!(get(get(m, "model"), "d_model").as_u64(), Some(128));
    let Value::Array(mods) = get(m, "modalities") else {
        panic!()
    };
    assert_eq!(mods.len(), model.config.n_modalities());
    for (v, want) in mods.iter().zip(&model.config.modalities) {
        assert_eq!(get(v, "name").as_str(), Some(want.name.as_str()));
        assert_eq!(get(v, "dim").as_u64(), Some(want.dim as u64));
    }
    // Two plans against the streaming runtime with the same seed: its first
    // two actions (one plan, two executed) are the chunk's first two.
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let obs = sim.reset(rng.next_u64());
    let mut runtime = PolicyRuntime::new(
        model.clone(),
        Some(tok.clone()),
        DeviceChoice::Cpu,
        rt.clone(),
    )
    .unwrap();
    let a0 = evaluate::policy_action(&mut runtime, &model.config, &obs).unwrap();
    let a1 = evaluate::policy_action(&mut runtime, &model.config, &obs).unwrap();
    let (shape, chunk, batch) = c.plan(obs_frame(&model, &obs));
    assert_eq!(shape, vec![rt.future + 1, 4]);
    assert_eq!(batch, 1);
    assert_eq!(chunk[..4], a0, "the chunk's first action is the runtime's");
    assert_eq!(chunk[4..8], a1, "and its second");
    // The next plan uses the next seed; episode_start with a seed restarts them.
    let (_, second, _) = c.plan(obs_frame(&model, &obs));
    assert_ne!(second, chunk);
    let answer = c.control("episode_start", Some(seed));
    assert_eq!(get(&answer, "ok"), &Value::Boolean(true));
    assert_eq!(c.plan(obs_frame(&model, &obs)).1, chunk);
    assert_eq!(c.plan(obs_frame(&model, &obs)).1, second);
    let answer = c.control("episode_end", None);
    assert_eq!(get(&answer, "control").as_str(), Some("episode_end"));
    // A missing sensor (the cloud) is a discard, not an error.
    let wrench = obs.wrench.unwrap();
    let partial = frame(vec![
        ("wrench", f32_array(&[6], &wrench)),
        ("proprio", f32_array(&[7], &obs.proprio)),
    ]);
    assert_eq!(c.plan(partial).0, vec![rt.future + 1, 4]);
    // Errors: one line each, and the connection answers the next frame.
    let bad: Vec<(Vec<u8>, &str)> = vec![
        (vec![0x82, 0xa1, b'a'], "not msgpack"),
        (
            frame(vec![("camera", f32_array(&[3], &[0.0; 3]))]),
            "unknown modality 'camera'",
        ),
        (
            frame(vec![("wrench", f32_array(&[5], &[0.0; 5]))]),
            "shape [5]; expected [6]",
        ),
        (
            frame(vec![("wrench", np_array("<c8", &[6], vec![0; 48]))]),
            "not a float",
        ),
        (
            frame(vec![("action", f32_array(&[4], &[0.0; 4]))]),
            "not an observation",
        ),
        (
            frame(vec![("pc_full", f32_array(&[10, 3], &[0.0; 30]))]),
            "privileged",
        ),
        (
            frame(vec![("wrench", f32_array(&[6], &[f32::NAN; 6]))]),
            "not finite",
        ),
        (
            frame(vec![("pc_partial", f32_array(&[4, 3], &[0.5; 12]))]),
            "",
        ),
    ];
    for (bytes, why) in bad {
        match c.ask(bytes) {
            Reply::Text(t) => {
                assert!(
                    t.starts_with("error: ") && t.contains(why),
                    "'{t}' vs '{why}'"
                );
                assert!(!t.contains('\n'));
            }
            // A tiny cloud is a valid observation.
            Reply::Binary(v) if why.is_empty() => {
                ndarray(get(&v, "actions"));
            }
            other => panic!("{why}: {other:?}"),
        }
        assert_eq!(c.plan(obs_frame(&model, &obs)).0, vec![rt.future + 1, 4]);
    }
    c.ws.send(Message::Text("hello".into())).unwrap();
    assert!(matches!(c.recv(), Reply::Text(t) if t.contains("binary msgpack")));
    assert_eq!(c.plan(obs_frame(&model, &obs)).0, vec![rt.future + 1, 4]);
    drop(c);
    server.shutdown().unwrap();
}

fn http_get(addr: SocketAddr, path: &str, headers: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n{headers}\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

fn upgrade_headers() -> &'static str {
    "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
}

/// `GET /healthz` answers 200; with an API key, a client without it (or
/// with another) is refused before the upgrade, and one with it is served.
#[test]
fn the_api_key_and_the_health_check() {
    let mut rng = Rng::new(fresh_seed("serve key"));
    let key = format!("k{:016x}", rng.next_u64());
    let k2 = key.clone();
    let server = start(quick(0), move |o| o.api_key = Some(k2));
    let addr = server.addr();
    assert!(http_get(addr, "/healthz", "").starts_with("HTTP/1.1 200"));
    assert!(http_get(addr, "/", "").starts_with("HTTP/1.1 400"));
    assert!(http_get(addr, "/", upgrade_headers()).starts_with("HTTP/1.1 401"));
    let wrong = format!("{}Authorization: Api-Key {key}x\r\n", upgrade_headers());
    assert!(http_get(addr, "/", &wrong).starts_with("HTTP/1.1 401"));
    for bad in [None, Some("nope")] {
        match connect(addr, bad) {
            Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 401),
            Err(e) => panic!("{e}"),
            Ok(_) => panic!("a client without the key was served"),
        }
    }
    let c = connect(addr, Some(&key)).unwrap();
    assert_eq!(get(&c.meta, "server").as_str(), Some("forcing"));
    drop(c);
    server.shutdown().unwrap();
}

/// Bad clients close only themselves: an oversized frame, a silent client,
/// one that leaves mid-request, a half-sent request head, clients past the
/// limit; the good client is answered throughout and promptly.
#[test]
fn bad_clients_do_not_stop_the_server() {
    let (model, _) = shipped();
    let server = start(quick(1), |o| {
        o.max_clients = 4;
        o.max_frame_bytes = 64 * 1024;
        o.idle = Duration::from_millis(1500);
    });
    let addr = server.addr();
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let obs = sim.reset(7);
    let mut good = connect(addr, None).unwrap();
    let solo = Instant::now();
    good.plan(obs_frame(&model, &obs));
    let solo = solo.elapsed();
    // Oversized: an error line, then a close with the size code.
    let mut big = connect(addr, None).unwrap();
    let huge = frame(vec![(
        "pc_partial",
        f32_array(&[10_000, 3], &vec![0.1; 30_000]),
    )]);
    big.ws.send(Message::Binary(huge.into())).unwrap();
    match big.recv() {
        Reply::Text(t) => assert!(t.contains("over the limit of 65536"), "{t}"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(big.recv(), Reply::Closed(r) if r.contains("size")));
    drop(big);
    // Leaves mid-request.
    let mut gone = connect(addr, None).unwrap();
    gone.ws
        .send(Message::Binary(obs_frame(&model, &obs).into()))
        .unwrap();
    drop(gone);
    // Connects and says nothing; and a raw socket that sends half a head.
    let mut silent = connect(addr, None).unwrap();
    let mut half = TcpStream::connect(addr).unwrap();
    half.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n").unwrap();
    for _ in 0..5 {
        let t = Instant::now();
        good.plan(obs_frame(&model, &obs));
        // Generous: the build machine's load varies plan times several-fold.
        assert!(
            t.elapsed() < solo * 10 + Duration::from_secs(2),
            "slowed down"
        );
    }
    // The silent client is closed by the idle timeout (the good one keeps
    // asking meanwhile).
    for _ in 0..4 {
        std::thread::sleep(Duration::from_millis(400));
        good.plan(obs_frame(&model, &obs));
    }
    assert!(matches!(silent.recv(), Reply::Closed(r) if r.contains("idle")));
    drop(silent);
    std::thread::sleep(Duration::from_millis(200));
    // Past the client limit: refused with 503 while four are connected.
    good.plan(obs_frame(&model, &obs));
    let others: Vec<Client> = (0..3).map(|_| connect(addr, None).unwrap()).collect();
    match connect(addr, None) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 503),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("a fifth client was served"),
    }
    drop(others);
    std::thread::sleep(Duration::from_millis(200));
    good.plan(obs_frame(&model, &obs));
    assert!(connect(addr, None).is_ok(), "a freed slot serves again");
    drop(good);
    drop(half);
    server.shutdown().unwrap();
}

/// Clients that ask together share a forward, and each gets the plan it
/// would get alone.
#[test]
fn concurrent_clients_are_batched_and_plan_as_alone() {
    let mut rng = Rng::new(fresh_seed("serve concurrent"));
    let (model, _) = shipped();
    let server = start(quick(0), |_| {});
    let addr = server.addr();
    let n = 8;
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let frames: Vec<Vec<u8>> = (0..n)
        .map(|_| obs_frame(&model, &sim.reset(rng.next_u64())))
        .collect();
    let seeds: Vec<u64> = (0..n).map(|_| rng.next_u64() >> 1).collect();
    // Alone: one client, one plan at a time.
    let mut c = connect(addr, None).unwrap();
    let alone: Vec<Vec<f32>> = (0..n)
        .map(|i| {
            c.control("episode_start", Some(seeds[i]));
            c.plan(frames[i].clone()).1
        })
        .collect();
    drop(c);
    let barrier = std::sync::Arc::new(std::sync::Barrier::new(n));
    let handles: Vec<_> = (0..n)
        .map(|i| {
            let (f, s, b) = (frames[i].clone(), seeds[i], barrier.clone());
            std::thread::spawn(move || {
                let mut c = connect(addr, None).unwrap();
                let mut out = Vec::new();
                for _ in 0..4 {
                    c.control("episode_start", Some(s));
                    b.wait();
                    out.push(c.plan(f.clone()));
                }
                out
            })
        })
        .collect();
    let mut max_batch = 0;
    for (i, h) in handles.into_iter().enumerate() {
        for (_, chunk, batch) in h.join().unwrap() {
            max_batch = max_batch.max(batch);
            let err = rel_err(&chunk, &alone[i]);
            assert!(err < 1e-4, "client {i}: batched plan off by {err}");
        }
    }
    assert!(max_batch > 1, "no plans were batched");
    server.shutdown().unwrap();
}

/// The insertion simulator runs in the client and the shipped policy
/// drives it through the server: the same episodes, step for step, as
/// `task eval` on the same seeds.
#[test]
fn closed_loop_through_the_server_is_task_eval() {
    let (model, tok) = shipped();
    let episodes = 5;
    let seed = 1000;
    let rt = RuntimeOptions {
        seed,
        ..RuntimeOptions::for_model(&model.config).unwrap()
    };
    let run = ClosedLoop {
        episodes,
        seed,
        sim: SimOptions::default(),
        runtime: rt.clone(),
    };
    let mut eval_success = Vec::new();
    let report = evaluate::closed_loop(
        &model,
        &tok.clone().into(),
        DeviceChoice::Cpu,
        &run,
        |_, s| eval_success.push(s),
    )
    .unwrap();
    let server = start(rt.clone(), |_| {});
    let mut c = connect(server.addr(), None).unwrap();
    let execute = get(&c.meta, "execute").as_u64().unwrap() as usize;
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let (mut success, mut steps) = (Vec::new(), 0usize);
    for s in forcing::task::generate::episode_seeds(seed, episodes) {
        c.control("episode_start", None);
        let mut obs = sim.reset(s);
        let ok = 'episode: loop {
            let (_, chunk, _) = c.plan(obs_frame(&model, &obs));
            for a in chunk.chunks_exact(4).take(execute) {
                let step = sim.step([a[0], a[1], a[2], a[3]]).unwrap();
                steps += 1;
                obs = step.obs;
                if step.done {
                    break 'episode step.success;
                }
            }
        };
        c.control("episode_end", None);
        success.push(ok);
    }
    eprintln!("inserted through the server {success:?}, by task eval {eval_success:?}");
    assert_eq!(success, eval_success, "episode outcomes");
    assert_eq!(
        steps as f64 / episodes as f64,
        report.mean_steps,
        "steps per episode"
    );
    drop(c);
    server.shutdown().unwrap();
}

/// SIGTERM drains the `forcing serve` process: the request in flight is
/// answered, the client gets a close frame, and the process exits 0.
#[test]
fn sigterm_drains_and_exits_cleanly() {
    use std::io::BufRead;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args(["serve", "--port", "0", "--device", "cpu", "--steps", "20"])
        .arg("--checkpoint")
        .arg(root.join("denoiser.safetensors"))
        .arg("--tokenizer")
        .arg(root.join("tokenizer.safetensors"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr: SocketAddr = line
        .split("ws://")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address in '{line}'"))
        .parse()
        .unwrap();
    let (model, _) = shipped();
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let obs = sim.reset(11);
    let mut c = connect(addr, None).unwrap();
    c.plan(obs_frame(&model, &obs));
    c.ws.send(Message::Binary(obs_frame(&model, &obs).into()))
        .unwrap();
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    match c.recv() {
        Reply::Binary(v) => assert_eq!(ndarray(get(&v, "actions")).0, vec![8, 4]),
        other => panic!("the request in flight was not answered: {other:?}"),
    }
    assert!(matches!(c.recv(), Reply::Closed(r) if r.contains("shutting down")));
    let t = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "still running");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit {status}");
    // After the drain nothing listens.
    assert!(TcpStream::connect(addr).is_err());
}

/// Bad flags and files stop `forcing serve` with one line naming the problem.
#[test]
fn bad_serve_options_are_refused_by_name() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let dir = std::env::temp_dir().join(format!("forcing-serve-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let empty = dir.join("empty-key");
    std::fs::write(&empty, "  \n").unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let missing = dir.join("no-such-key");
    let cases: Vec<(Vec<&str>, String)> = vec![
        (
            vec!["--api-key-file", missing.to_str().unwrap()],
            "no-such-key".into(),
        ),
        (
            vec!["--api-key-file", empty.to_str().unwrap()],
            "the API key file is empty".into(),
        ),
        (
            vec!["--max-clients", "0"],
            "--max-clients must be at least 1".into(),
        ),
        (
            vec!["--idle-timeout", "0"],
            "--idle-timeout must be a positive".into(),
        ),
        (
            vec!["--execute", "9"],
            "execute must be between 1 and".into(),
        ),
        (
            vec!["--port", &port],
            format!("cannot listen on 127.0.0.1:{port}"),
        ),
        (vec!["--device", "tpu"], "unknown device 'tpu'".into()),
    ];
    for (args, why) in cases {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_forcing"))
            .arg("serve")
            .arg("--checkpoint")
            .arg(root.join("denoiser.safetensors"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        // A value clap refuses (the device) is a usage error, exit 2.
        let code = if args[0] == "--device" { 2 } else { 1 };
        assert_eq!(out.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(&why), "{args:?}: '{err}' does not say '{why}'");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
    }
    drop(taken);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A camera policy served: a `[C, H, W]` frame in an observation goes
/// through the image tokenizer, so the session plans the window the
/// streaming runtime builds from the same simulator observation; a frame of
/// another size is one line naming the tokenizer's.
#[test]
fn a_camera_policy_takes_frames() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let any = forcing::fdp::load_any(&root.join("vision/fdp.safetensors")).unwrap();
    let model = any.denoiser().clone();
    let enc = forcing::tokenizer::Encoders::load(&[
        root.join("tokenizer.safetensors"),
        root.join("vision/image_tokenizer.safetensors"),
    ])
    .unwrap();
    let seed = fresh_seed("serve camera") >> 1;
    let rt = RuntimeOptions {
        steps: 3,
        seed,
        ..RuntimeOptions::for_model(&model.config).unwrap()
    };
    let policy = Policy::new(&model, enc.clone(), rt.clone(), model.config.prediction()).unwrap();
    let img = get_image_meta(&policy);
    assert_eq!(img, (3, 24, 24));
    let mut session = forcing::serve::session::Session::new(std::sync::Arc::new(policy)).unwrap();
    let camera = evaluate::camera_for(&model.config, &enc).unwrap();
    let mut sim = Simulator::new(SimOptions {
        camera,
        ..SimOptions::default()
    })
    .unwrap();
    let obs = sim.reset(seed);
    let c = &model.config;
    let readings = evaluate::readings(c, &enc, &obs).unwrap();
    let entries: Vec<(&str, Value)> = c
        .modalities
        .iter()
        .zip(&readings)
        .filter_map(|(m, r)| match r {
            Reading::Features(v) => Some((m.name.as_str(), f32_array(&[v.len()], v))),
            Reading::Points(p) => Some((m.name.as_str(), f32_array(&[p.len() / 3, 3], p))),
            Reading::Frame(f) => Some((m.name.as_str(), f32_array(&[3, 24, 24], f))),
            Reading::Missing => None,
        })
        .collect();
    assert!(
        entries.iter().any(|(n, _)| *n == "rgb"),
        "the sim renders the camera"
    );
    let forcing::serve::session::Step::Plan(job) = session
        .step(decode_observation(&frame(entries.clone())).unwrap())
        .unwrap()
    else {
        panic!("an observation is planned")
    };
    let mut history = forcing::runtime::History::new(
        model.clone(),
        enc.clone(),
        RuntimeOptions { execute: 1, ..rt },
    )
    .unwrap();
    history.observe(&readings).unwrap();
    let (x, _, _) = history.plan_window(c.prediction()).unwrap();
    assert_eq!(job.x, x, "the served window is the runtime's");
    // A frame of the wrong size, as openpi clients would send an HWC image.
    let bad: Vec<(&str, Value)> = entries
        .into_iter()
        .map(|(n, v)| {
            if n == "rgb" {
                (n, f32_array(&[24, 24, 4], &[0.5; 24 * 24 * 4]))
            } else {
                (n, v)
            }
        })
        .collect();
    let err = match session.step(decode_observation(&frame(bad)).unwrap()) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a wrong frame size is refused"),
    };
    assert!(
        err.contains("the image tokenizer reads 3 × 24 × 24"),
        "{err}"
    );
    assert!(!err.contains('\n'), "{err}");
}

/// The image tokenizer's frame size from a policy's metadata.
fn get_image_meta(policy: &Policy) -> (u64, u64, u64) {
    let meta: Value = rmpv::decode::read_value(&mut &policy.metadata(1 << 20)[..]).unwrap();
    let img = get(&meta, "image_tokenizer");
    (
        get(img, "channels").as_u64().unwrap(),
        get(img, "height").as_u64().unwrap(),
        get(img, "width").as_u64().unwrap(),
    )
}
