//! The load test of `forcing serve` (docs/serve.md): the shipped policy
//! served on loopback, N websocket clients each sending insertion-task
//! observations at a 10 Hz control rate or flat out (the next request as
//! soon as the answer is in). Bounded: every setting runs for a fixed time
//! and ends by itself. Prints a Markdown table of round-trip plan latency
//! (p50/p99), throughput, the mean batch of the forwards and errors.
//!
//! `cargo bench --bench serve_load [-- --seconds 5 --clients 1,8,16,32 --steps 20 --max-batch 64 --device cpu]`

use forcing::device::DeviceChoice;
use forcing::evaluate;
use forcing::runtime::{percentiles, History, Reading, RuntimeOptions};
use forcing::sampler::sample_windows;
use forcing::serve::protocol::{encode, map, ndarray_f32};
use forcing::serve::{Policy, ServeOptions, Server};
use forcing::task::sim::{SimOptions, Simulator};
use rmpv::Value;
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::{self, Message};

/// What one client saw.
#[derive(Default)]
struct Tally {
    latency_ms: Vec<f64>,
    batch_sum: u64,
    /// The server's sampling time of each answer's batch, and its time
    /// on the whole request (decoding, the history, waiting for the engine).
    plan_ms: f64,
    server_ms: f64,
    errors: usize,
    late: usize,
}

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() {
    let seconds: f64 = arg("--seconds").map_or(5.0, |s| s.parse().expect("--seconds N"));
    assert!(
        (0.5..=60.0).contains(&seconds),
        "--seconds must be within 0.5..=60"
    );
    let clients: Vec<usize> = arg("--clients").map_or(vec![1, 8, 16, 32], |s| {
        s.split(',')
            .map(|c| c.parse().expect("--clients 1,8,32"))
            .collect()
    });
    assert!(
        clients.iter().all(|&c| (1..=64).contains(&c)),
        "1 to 64 clients per setting"
    );
    let steps: usize = arg("--steps").map_or(20, |s| s.parse().expect("--steps N"));
    let device = arg("--device").map_or(DeviceChoice::Cpu, |s| {
        DeviceChoice::parse(&s).expect("--device cpu|cpu-f16|gpu|auto")
    });
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let model = forcing::checkpoint::load(&root.join("denoiser.safetensors")).unwrap();
    let tok = forcing::tokenizer::Tokenizer::load(&root.join("tokenizer.safetensors")).unwrap();
    let rt = RuntimeOptions {
        steps,
        ..RuntimeOptions::for_model(&model.config).unwrap()
    };
    let frames = frames(&model, 32);
    engine_alone(&model, &tok, &rt, device);
    let policy = Policy::new(&model, tok.into(), rt, model.config.prediction()).unwrap();
    let mut opts = ServeOptions::new("127.0.0.1:0".parse().unwrap());
    if let Some(b) = arg("--max-batch") {
        opts.max_batch = b.parse().expect("--max-batch N");
    }
    let max_batch = opts.max_batch;
    let m = model.clone();
    let server = Server::start(policy, move || forcing::device::open(m, device), opts).unwrap();
    let addr = server.addr();
    println!(
        "forcing serve load test: shipped policy, {steps} DDIM steps, {} on loopback, batches of {max_batch} at most, {seconds} s per setting",
        server.device()
    );
    println!();
    println!("| clients | rate | plans | throughput (plans/s) | p50 (ms) | p99 (ms) | mean batch | batch sampling (ms) | in server (ms) | late | errors |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for &n in &clients {
        for rate in [Some(10.0), None] {
            let tallies = run(addr, n, rate, seconds, &frames);
            let mut all = Vec::new();
            let (mut batch, mut errors, mut late) = (0u64, 0, 0);
            let (mut plan_ms, mut server_ms) = (0.0, 0.0);
            for t in &tallies {
                all.extend_from_slice(&t.latency_ms);
                batch += t.batch_sum;
                plan_ms += t.plan_ms;
                server_ms += t.server_ms;
                errors += t.errors;
                late += t.late;
            }
            let l = percentiles(&all);
            println!(
                "| {n} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {late} | {errors} |",
                rate.map_or("flat out".to_string(), |r| format!("{r} Hz")),
                l.plans,
                l.plans as f64 / seconds,
                l.p50,
                l.p99,
                batch as f64 / l.plans.max(1) as f64,
                plan_ms / l.plans.max(1) as f64,
                server_ms / l.plans.max(1) as f64,
            );
        }
    }
    server.shutdown().unwrap();
}

/// The engine alone, no server: the wall time of one batched plan of B
/// windows, so the table's scaling can be read against the forward's.
fn engine_alone(
    model: &forcing::model::Denoiser,
    tok: &forcing::tokenizer::Tokenizer,
    rt: &RuntimeOptions,
    device: DeviceChoice,
) {
    let c = &model.config;
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let mut engine = forcing::device::open(model.clone(), device).unwrap();
    let mut windows = Vec::new();
    let mut observe_ms = Vec::new();
    for s in 0..32u64 {
        let mut h = History::new(model.clone(), Some(tok.clone()), rt.clone()).unwrap();
        let readings = evaluate::readings(c, h.encoders(), &sim.reset(2_000_000 + s)).unwrap();
        let start = Instant::now();
        h.observe(&readings).unwrap();
        observe_ms.push(start.elapsed().as_secs_f64() * 1e3);
        windows.push(h.plan_window(c.prediction()).unwrap());
    }
    let o = percentiles(&observe_ms);
    println!(
        "one observation into a history (the cloud's encoding included): p50 {:.2} ms, p99 {:.2} ms",
        o.p50, o.p99
    );
    println!();
    println!("engine alone (one batched plan, median of 5):");
    println!();
    println!("| B | plan (ms) | per window (ms) |");
    println!("| --- | --- | --- |");
    for b in [1usize, 8, 16, 32] {
        let (x, mut blocks, opts) = windows[0].clone();
        let mut xs = x.clone();
        for (x, bl, _) in &windows[1..b] {
            xs.extend_from_slice(x);
            blocks.block.extend_from_slice(&bl.block);
            blocks.cond_level.extend_from_slice(&bl.cond_level);
        }
        blocks.batch = b;
        let seeds: Vec<u64> = (0..b as u64).collect();
        let mut t: Vec<f64> = (0..5)
            .map(|_| {
                let start = Instant::now();
                sample_windows(engine.as_forward(), &xs, &blocks, &seeds, &opts).unwrap();
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(|a, b| a.total_cmp(b));
        println!("| {b} | {:.1} | {:.2} |", t[2], t[2] / b as f64);
    }
    println!();
}

/// Observations of random scenes (each a frame the way a client sends it).
fn frames(model: &forcing::model::Denoiser, n: usize) -> Vec<Vec<u8>> {
    let mut sim = Simulator::new(SimOptions::default()).unwrap();
    let c = &model.config;
    (0..n as u64)
        .map(|s| {
            let obs = sim.reset(1_000_000 + s);
            let readings = evaluate::readings(c, &Default::default(), &obs).unwrap();
            let entries = c
                .modalities
                .iter()
                .zip(readings)
                .filter_map(|(m, r)| match r {
                    Reading::Features(v) => Some((m.name.as_str(), ndarray_f32(&[v.len()], &v))),
                    Reading::Points(p) => {
                        Some((m.name.as_str(), ndarray_f32(&[p.len() / 3, 3], &p)))
                    }
                    // The load test's model reads no camera.
                    Reading::Frame(_) | Reading::Missing => None,
                })
                .collect();
            encode(&map(entries))
        })
        .collect()
}

/// `n` clients for `seconds`, each at `rate` Hz (or flat out).
fn run(
    addr: SocketAddr,
    n: usize,
    rate: Option<f64>,
    seconds: f64,
    frames: &[Vec<u8>],
) -> Vec<Tally> {
    let start = Instant::now() + Duration::from_millis(300);
    let end = start + Duration::from_secs_f64(seconds);
    let handles: Vec<_> = (0..n)
        .map(|i| {
            let frames = frames.to_vec();
            std::thread::spawn(move || client(addr, i, rate, start, end, &frames))
        })
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

fn client(
    addr: SocketAddr,
    i: usize,
    rate: Option<f64>,
    start: Instant,
    end: Instant,
    frames: &[Vec<u8>],
) -> Tally {
    let mut t = Tally::default();
    let ws = TcpStream::connect(addr).ok().and_then(|s| {
        s.set_read_timeout(Some(Duration::from_secs(30))).ok()?;
        s.set_nodelay(true).ok()?;
        tungstenite::client(format!("ws://{addr}/"), s).ok()
    });
    let Some((mut ws, _)) = ws else {
        t.errors += 1;
        return t;
    };
    if !matches!(ws.read(), Ok(Message::Binary(_))) {
        t.errors += 1;
        return t;
    }
    // Clients at 10 Hz are spread over the period, as robots started apart are.
    let period = rate.map(|r| Duration::from_secs_f64(1.0 / r));
    let mut next = start + period.map_or(Duration::ZERO, |p| p.mul_f64((i as f64 * 0.618).fract()));
    let mut k = i;
    while next < end {
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let sent = Instant::now();
        if ws
            .send(Message::Binary(frames[k % frames.len()].clone().into()))
            .is_err()
        {
            t.errors += 1;
            break;
        }
        k += 1;
        match ws.read() {
            Ok(Message::Binary(b)) => {
                let ms = sent.elapsed().as_secs_f64() * 1e3;
                t.latency_ms.push(ms);
                let v = rmpv::decode::read_value(&mut &b[..]).unwrap_or(Value::Nil);
                t.batch_sum += field(&v, "batch").and_then(|b| b.as_u64()).unwrap_or(0);
                t.plan_ms += field(&v, "plan_ms").and_then(|b| b.as_f64()).unwrap_or(0.0);
                t.server_ms += field(&v, "server_timing")
                    .and_then(|s| field(s, "infer_ms"))
                    .and_then(|b| b.as_f64())
                    .unwrap_or(0.0);
            }
            _ => {
                t.errors += 1;
                break;
            }
        }
        match period {
            Some(p) => {
                next += p;
                let now = Instant::now();
                if next < now {
                    // The answer took longer than the control period: that
                    // tick is missed, as a robot would miss it.
                    t.late += 1;
                    while next < now {
                        next += p;
                    }
                }
            }
            None => next = Instant::now(),
        }
    }
    let _ = ws.close(None);
    t
}

fn field<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    let Value::Map(m) = v else { return None };
    m.iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v)
}
