//! Helpers shared by the integration tests.
#![allow(dead_code)]

use forcing::tensors::TensorFile;
use std::path::PathBuf;

/// `../shared/golden/NAME` from the crate root.
pub fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/golden").join(name)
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
    let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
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
