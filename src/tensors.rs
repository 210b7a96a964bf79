//! Plain safetensors files: reading them with dtype and shape checks that name
//! the tensor, and writing them atomically (temporary file, then rename).

use crate::error::{Error, Result};
use crate::{bail, ensure};
use safetensors::tensor::{Dtype, SafeTensors, View};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    F32(Vec<f32>),
    I32(Vec<i32>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// The dtype in the file (`F16`/`BF16` are widened to f32 on read).
    pub stored: Dtype,
    pub shape: Vec<usize>,
    pub data: Data,
}

/// A whole safetensors file in memory.
#[derive(Debug)]
pub struct TensorFile {
    pub path: String,
    pub metadata: HashMap<String, String>,
    pub tensors: BTreeMap<String, Tensor>,
}

fn decode(name: &str, dtype: Dtype, bytes: &[u8]) -> Result<Data> {
    let words = |n: usize| bytes.chunks_exact(n);
    Ok(match dtype {
        Dtype::F32 => Data::F32(
            words(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        Dtype::F16 => Data::F32(
            words(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        Dtype::BF16 => Data::F32(
            words(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        Dtype::I32 => Data::I32(
            words(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        other => bail!("tensor '{name}' has dtype {other:?}; expected F32, F16, BF16 or I32"),
    })
}

impl TensorFile {
    pub fn read(path: &Path) -> Result<TensorFile> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&bytes, &path.display().to_string())
    }

    pub fn parse(bytes: &[u8], path: &str) -> Result<TensorFile> {
        let st = match SafeTensors::deserialize(bytes) {
            Ok(st) => st,
            Err(e) => bail!("{path}: not a valid safetensors file ({e})"),
        };
        let metadata = match SafeTensors::read_metadata(bytes) {
            Ok((_, m)) => m.metadata().clone().unwrap_or_default(),
            Err(e) => bail!("{path}: not a valid safetensors file ({e})"),
        };
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let data = decode(name, view.dtype(), view.data())
                .map_err(|e| Error::Msg(format!("{path}: {e}")))?;
            tensors.insert(
                name.to_string(),
                Tensor {
                    stored: view.dtype(),
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(TensorFile {
            path: path.to_string(),
            metadata,
            tensors,
        })
    }

    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    fn take(&mut self, name: &str) -> Result<Tensor> {
        match self.tensors.remove(name) {
            Some(t) => Ok(t),
            None => bail!("{}: missing tensor '{name}'", self.path),
        }
    }

    /// An f32 tensor (stored as F32), all values finite. `shape` entries of
    /// `None` accept any size.
    pub fn take_f32(
        &mut self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<f32>)> {
        let t = self.take(name)?;
        ensure!(
            t.stored == Dtype::F32,
            "{}: tensor '{name}' has dtype {:?}, expected F32",
            self.path,
            t.stored
        );
        self.check_shape(name, &t.shape, shape)?;
        let Data::F32(v) = t.data else {
            unreachable!("F32 decodes to f32")
        };
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            bail!(
                "{}: tensor '{name}' has a non-finite value at index {i}",
                self.path
            );
        }
        Ok((t.shape, v))
    }

    /// An i32 tensor (stored as I32).
    pub fn take_i32(
        &mut self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<i32>)> {
        let t = self.take(name)?;
        self.check_shape(name, &t.shape, shape)?;
        match t.data {
            Data::I32(v) => Ok((t.shape, v)),
            Data::F32(_) => bail!(
                "{}: tensor '{name}' has dtype {:?}, expected I32",
                self.path,
                t.stored
            ),
        }
    }

    pub fn check_shape(&self, name: &str, got: &[usize], want: &[Option<usize>]) -> Result<()> {
        let ok =
            got.len() == want.len() && got.iter().zip(want).all(|(g, w)| w.is_none_or(|w| w == *g));
        if !ok {
            let want: Vec<String> = want
                .iter()
                .map(|w| w.map_or("_".to_string(), |v| v.to_string()))
                .collect();
            bail!(
                "{}: tensor '{name}' has shape {got:?}, expected [{}]",
                self.path,
                want.join(", ")
            );
        }
        Ok(())
    }

    /// Values (elements) over all tensors still in the file: the most
    /// parameters a config read from it can really be given, so a loader
    /// compares a config's sizes with it before allocating for them.
    pub fn values(&self) -> usize {
        self.tensors
            .values()
            .map(|t| match &t.data {
                Data::F32(v) => v.len(),
                Data::I32(v) => v.len(),
            })
            .sum()
    }

    /// Names still not taken, for strict "extra tensor" checks.
    pub fn remaining(&self) -> Vec<&str> {
        self.tensors.keys().map(String::as_str).collect()
    }
}

/// A borrowed tensor to write. `F16` and `BF16` are f32 values stored
/// rounded to the nearest half-precision value.
pub enum Out<'a> {
    F32(&'a [f32]),
    F16(&'a [f32]),
    BF16(&'a [f32]),
    I32(&'a [i32]),
}

impl Out<'_> {
    fn len(&self) -> usize {
        match self {
            Out::F32(v) | Out::F16(v) | Out::BF16(v) => v.len(),
            Out::I32(v) => v.len(),
        }
    }
}

struct OutView<'a> {
    shape: Vec<usize>,
    data: &'a Out<'a>,
}

impl View for OutView<'_> {
    fn dtype(&self) -> Dtype {
        match self.data {
            Out::F32(_) => Dtype::F32,
            Out::F16(_) => Dtype::F16,
            Out::BF16(_) => Dtype::BF16,
            Out::I32(_) => Dtype::I32,
        }
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        let bytes: Vec<u8> = match self.data {
            Out::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Out::F16(v) => v
                .iter()
                .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
                .collect(),
            Out::BF16(v) => v
                .iter()
                .flat_map(|&x| half::bf16::from_f32(x).to_le_bytes())
                .collect(),
            Out::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        };
        Cow::Owned(bytes)
    }
    fn data_len(&self) -> usize {
        match self.data {
            Out::F32(_) | Out::I32(_) => self.data.len() * 4,
            Out::F16(_) | Out::BF16(_) => self.data.len() * 2,
        }
    }
}

/// Serialises tensors (name, shape, data) with metadata.
pub fn to_bytes(
    tensors: &[(String, Vec<usize>, Out<'_>)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let views: Vec<(String, OutView<'_>)> = tensors
        .iter()
        .map(|(n, s, d)| {
            let expect: usize = s.iter().product();
            assert_eq!(expect, d.len(), "tensor {n}: shape and data disagree");
            (
                n.clone(),
                OutView {
                    shape: s.clone(),
                    data: d,
                },
            )
        })
        .collect();
    let mut bytes = safetensors::serialize(views, metadata)
        .map_err(|e| Error::Msg(format!("cannot serialise tensors: {e}")))?;
    sort_header(&mut bytes);
    Ok(bytes)
}

/// Rewrites the JSON header with its keys sorted. safetensors writes
/// `__metadata__` in `HashMap` order, which changes from run to run; sorted,
/// the same tensors give the same bytes (and checksums) every time.
fn sort_header(bytes: &mut [u8]) {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let value: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).expect("safetensors wrote valid JSON");
    // serde_json's map is a BTreeMap: serialising sorts every object.
    let sorted = serde_json::to_string(&value).expect("JSON serialises");
    debug_assert!(sorted.len() <= n, "same keys, same length");
    bytes[8..8 + sorted.len()].copy_from_slice(sorted.as_bytes());
    bytes[8 + sorted.len()..8 + n].fill(b' ');
}

/// Writes bytes to `path` through a temporary file in the same folder and a
/// rename, so a reader never sees a half-written file. A missing folder is
/// created, as for any output path.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    ensure!(!name.is_empty(), "{}: not a file path", path.display());
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

pub fn write(
    path: &Path,
    tensors: &[(String, Vec<usize>, Out<'_>)],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    write_atomic(path, &to_bytes(tensors, metadata)?)
}
