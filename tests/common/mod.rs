//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod reference;

use forcing::tensors::TensorFile;
use std::path::PathBuf;
use std::process::Command;

mod scratch;
#[allow(unused_imports)]
pub use scratch::Scratch;

/// `tests/fixtures/golden/NAME`: the PyTorch golden vectors, kept in the
/// repository so the tests pass in any clone.
pub fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/golden")
        .join(name)
}

pub fn read(name: &str) -> TensorFile {
    TensorFile::read(&golden(name)).unwrap_or_else(|e| panic!("{e}"))
}

pub fn f32s(file: &mut TensorFile, name: &str) -> (Vec<usize>, Vec<f32>) {
    file.take_f32(name, &[None, None, None]).unwrap()
}

pub fn i32s(file: &mut TensorFile, name: &str) -> (Vec<usize>, Vec<i32>) {
    file.take_i32(name, &[None, None, None]).unwrap()
}

/// ‖a − b‖ / ‖b‖ in f64.
pub fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-300)).sqrt()
}

pub fn rel_err64(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y.powi(2)).sum();
    (num / den.max(1e-300)).sqrt()
}

/// A fresh seed per run, printed so a failure can be replayed with
/// `FORCING_TEST_SEED`.
pub fn fresh_seed(tag: &str) -> u64 {
    let seed = match std::env::var("FORCING_TEST_SEED") {
        Ok(s) => s.parse().expect("FORCING_TEST_SEED is a u64"),
        Err(_) => std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64,
    };
    eprintln!("{tag}: seed {seed} (replay with FORCING_TEST_SEED={seed})");
    seed
}

use forcing::config::{Config, Modality, Prediction, Role};
use forcing::rng::Rng;

/// A random small config: 1–4 modalities of random roles and sizes, d_head
/// 2–8, 1–3 layers, mlp_ratio 1–4, E 2–16, K 10–1000.
pub fn random_config(rng: &mut Rng, prediction: Prediction) -> Config {
    let roles = [
        Role::Observation,
        Role::Privileged,
        Role::Action,
        Role::Reward,
    ];
    let n_mod = 1 + rng.below(4) as usize;
    let modalities = (0..n_mod)
        .map(|i| Modality {
            name: format!("m{i}"),
            dim: 1 + rng.below(7) as usize,
            role: roles[rng.below(4) as usize],
            relative_to: None,
            relative_axes: Default::default(),
            bounds: None,
            image: None,
        })
        .collect();
    let n_heads = 1 + rng.below(3) as usize;
    let d_head = 2 + rng.below(7) as usize;
    Config {
        modalities,
        d_model: n_heads * d_head,
        n_layers: 1 + rng.below(3) as usize,
        n_heads,
        mlp_ratio: (1 + rng.below(4)) as f64,
        level_embed_dim: 2 * (1 + rng.below(8) as usize),
        max_len: 2 + rng.below(10) as usize,
        levels: [10, 100, 1000][rng.below(3) as usize],
        prediction: Some(prediction),
        fusion: None,
        extra: Default::default(),
    }
}

/// A small policy's config: a 3-value `wrench` observation, a 2-value
/// `action` and a 2-value `proprio` observation, d 16, 1 layer, 2 heads,
/// max_len 8, K = 100.
pub fn policy_config(prediction: Prediction) -> Config {
    let m = |name: &str, dim, role| Modality {
        name: name.into(),
        dim,
        role,
        relative_to: None,
        relative_axes: Default::default(),
        bounds: None,
        image: None,
    };
    Config {
        modalities: vec![
            m("wrench", 3, Role::Observation),
            m("action", 2, Role::Action),
            m("proprio", 2, Role::Observation),
        ],
        d_model: 16,
        n_layers: 1,
        n_heads: 2,
        mlp_ratio: 2.0,
        level_embed_dim: 4,
        max_len: 8,
        levels: 100,
        prediction: Some(prediction),
        fusion: None,
        extra: Default::default(),
    }
}

/// A model with random weights whose outputs are O(1): the documented init
/// plus random LayerNorm affines and position embeddings of size ~0.5.
pub fn random_model(cfg: Config, seed: u64) -> forcing::model::Denoiser {
    let mut m = forcing::model::Denoiser::init(cfg, seed).unwrap();
    let mut rng = Rng::new(seed ^ 0xabcdef);
    for n in m.layout.norms() {
        for v in &mut m.params[n.w..n.w + 2 * n.dim] {
            *v += 0.3 * rng.normal() as f32;
        }
    }
    let pos = m.layout.pos;
    for v in &mut m.params[pos..pos + m.config.max_len * m.config.d_model] {
        *v = 0.5 * rng.normal() as f32;
    }
    m
}

pub fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Runs the `forcing` binary: exit code, stdout, stderr.
pub fn forcing(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_forcing"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// Runs the `forcing` binary, expecting success; its stdout.
pub fn ok(args: &[&str]) -> String {
    let (code, out, err) = forcing(args);
    assert_eq!(code, 0, "{args:?}: {err}");
    out
}

/// Round to nearest even on f16's grid: 10 fraction bits for normal values,
/// a fixed step of 2⁻²⁴ below 2⁻¹⁴.
/// `v` rounded to bfloat16 and widened back, by the `half` crate's
/// rounding (to nearest, ties to even): independent of forcing's packing.
pub fn to_bf16_and_back(v: f32) -> f32 {
    half::bf16::from_f32(v).to_f32()
}

pub fn to_f16_and_back(v: f32) -> f32 {
    let a = v.abs();
    if a < 2f32.powi(-14) {
        let step = 2f64.powi(-24);
        let q = v as f64 / step;
        let r = q.round();
        // Ties to even.
        let r = if (q - q.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
            r - q.signum()
        } else {
            r
        };
        return (r * step) as f32;
    }
    let bits = v.to_bits();
    let lsb = (bits >> 13) & 1;
    f32::from_bits((bits + 0xfff + lsb) & !0x1fff)
}

/// A safetensors file's tensors as (name, shape, f32 values).
pub type StEntry = (String, Vec<usize>, Vec<f32>);
pub type StMeta = std::collections::HashMap<String, String>;

/// The tensors and metadata of a file's bytes, to edit into bad files.
pub fn st_parts(bytes: &[u8]) -> (Vec<StEntry>, StMeta) {
    let file = TensorFile::parse(bytes, "t").unwrap();
    let entries = file
        .tensors
        .iter()
        .map(|(n, t)| match &t.data {
            forcing::tensors::Data::F32(v) => (n.clone(), t.shape.clone(), v.clone()),
            forcing::tensors::Data::I32(_) => panic!("an i32 tensor in '{n}'"),
        })
        .collect();
    (entries, file.metadata)
}

/// Edited tensors and metadata back to bytes.
pub fn st_bytes(entries: &[StEntry], meta: StMeta) -> Vec<u8> {
    let out: Vec<(String, Vec<usize>, forcing::tensors::Out<'_>)> = entries
        .iter()
        .map(|(n, s, v)| (n.clone(), s.clone(), forcing::tensors::Out::F32(v)))
        .collect();
    forcing::tensors::to_bytes(&out, Some(meta)).unwrap()
}

/// A load error of the file `name`: it names the file, mentions `want`
/// and is one line.
pub fn assert_refused(err: &str, name: &str, want: &str) {
    assert!(
        err.contains(want),
        "error '{err}' does not mention '{want}'"
    );
    assert!(
        err.starts_with(&format!("{name}: ")),
        "error '{err}' does not name the file"
    );
    assert!(!err.contains('\n'), "error '{err}' is not one line");
}

/// Re-runs the named tests of this test binary with the kernels capped at
/// each narrower instruction set (`FORCING_ISA`, `cpu::simd::isa`), so the
/// AVX2 and scalar builds of the multiversioned kernels meet the same
/// references on a CPU that would never pick them. Inside such a re-run
/// (`FORCING_ISA` set) it does nothing. Each test named must run and pass.
pub fn on_narrower_isas(tests: &[&str]) {
    if std::env::var_os("FORCING_ISA").is_some() {
        return;
    }
    let exe = std::env::current_exe().unwrap();
    for cap in ["avx2", "scalar"] {
        let out = Command::new(&exe)
            .args(["--exact", "--test-threads", "2"])
            .args(tests)
            .env("FORCING_ISA", cap)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "FORCING_ISA={cap}:\n{stdout}\n{stderr}"
        );
        let summary = format!("test result: ok. {} passed", tests.len());
        assert!(
            stdout.contains(&summary),
            "FORCING_ISA={cap}: not every test ran:\n{stdout}"
        );
    }
}

/// In a re-run of `on_narrower_isas`, the kernels' ISA is the cap's.
pub fn check_isa_cap() {
    use forcing::cpu::simd::{isa, Isa};
    match std::env::var("FORCING_ISA").as_deref() {
        Ok("scalar") => assert_eq!(isa(), Isa::Scalar),
        Ok("avx2") => assert_ne!(isa(), Isa::Avx512),
        _ => {}
    }
}
