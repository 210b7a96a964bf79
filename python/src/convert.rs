//! numpy arrays in and out, and engine errors as Python exceptions. Every
//! input is checked here before the engine sees it: its dtype (refused
//! unless it is the one the engine takes, never reinterpreted), its shape
//! (named in the message), its layout (a non-contiguous view is copied in C
//! order, which is what its indices mean).

use numpy::ndarray::{Array, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyPermissionError, PyValueError};
use pyo3::prelude::*;

/// An engine error as the exception a Python caller expects: a file that
/// could not be read is an `OSError` (`FileNotFoundError` when it is not
/// there), anything else a `ValueError`; the message is the engine's one
/// line, as the CLI prints it.
pub fn err(e: forcing::Error) -> PyErr {
    let msg = e.to_string();
    match &e {
        forcing::Error::Io { source, .. } => match source.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        forcing::Error::Msg(_) => PyValueError::new_err(msg),
    }
}

pub trait OrRaise<T> {
    fn or_raise(self) -> PyResult<T>;
}

impl<T> OrRaise<T> for forcing::Result<T> {
    fn or_raise(self) -> PyResult<T> {
        self.map_err(err)
    }
}

pub fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// What an object is, for a message: `float64 array` or its Python type.
fn describe(obj: &Bound<'_, PyAny>) -> String {
    match obj.cast::<PyUntypedArray>() {
        Ok(a) => format!("a {} array", a.dtype()),
        Err(_) => match obj.get_type().name() {
            Ok(n) => format!("a {n}"),
            Err(_) => "an object".into(),
        },
    }
}

/// `[B, T, 51]`-style text of a wanted shape (`None`: any size, named by `letters`).
fn want_text(want: &[Option<usize>], letters: &[&str]) -> String {
    let parts: Vec<String> = want
        .iter()
        .enumerate()
        .map(|(i, w)| match w {
            Some(n) => n.to_string(),
            None => letters.get(i).unwrap_or(&"?").to_string(),
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Checks `shape` against `want` (one entry per axis, `None` for any size).
pub fn check_shape(
    name: &str,
    shape: &[usize],
    want: &[Option<usize>],
    letters: &[&str],
) -> PyResult<()> {
    let ok = shape.len() == want.len()
        && shape
            .iter()
            .zip(want)
            .all(|(&s, w)| w.is_none_or(|w| w == s));
    if ok {
        Ok(())
    } else {
        Err(value_error(format!(
            "{name} has shape {shape:?}, expected {}",
            want_text(want, letters)
        )))
    }
}

/// A float32 array's shape and values in C order.
pub fn f32_array(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<(Vec<usize>, Vec<f32>)> {
    let Ok(arr) = obj.cast::<PyArrayDyn<f32>>() else {
        return Err(value_error(format!(
            "{name} must be a float32 numpy array, got {} (convert it with numpy.asarray({name}, dtype=numpy.float32))",
            describe(obj)
        )));
    };
    let ro = arr
        .try_readonly()
        .map_err(|e| value_error(format!("{name}: {e}")))?;
    let shape = ro.shape().to_vec();
    // `as_slice` also takes a Fortran-order array, whose memory order is not
    // its index order: only a C-contiguous one is copied as it lies.
    let values = match ro.as_slice() {
        Ok(s) if ro.is_c_contiguous() => s.to_vec(),
        _ => ro.as_array().iter().copied().collect(),
    };
    Ok((shape, values))
}

/// A float32 array of the wanted shape.
pub fn f32_shaped(
    name: &str,
    obj: &Bound<'_, PyAny>,
    want: &[Option<usize>],
    letters: &[&str],
) -> PyResult<(Vec<usize>, Vec<f32>)> {
    let (shape, v) = f32_array(name, obj)?;
    check_shape(name, &shape, want, letters)?;
    Ok((shape, v))
}

/// An integer array (int32, or int64 within i32's range, numpy's default
/// integer) of the wanted shape, as i32 in C order.
pub fn i32_shaped(
    name: &str,
    obj: &Bound<'_, PyAny>,
    want: &[Option<usize>],
    letters: &[&str],
) -> PyResult<Vec<i32>> {
    let (shape, values) = if let Ok(arr) = obj.cast::<PyArrayDyn<i32>>() {
        let ro = arr
            .try_readonly()
            .map_err(|e| value_error(format!("{name}: {e}")))?;
        (ro.shape().to_vec(), ro.as_array().iter().copied().collect())
    } else if let Ok(arr) = obj.cast::<PyArrayDyn<i64>>() {
        let ro = arr
            .try_readonly()
            .map_err(|e| value_error(format!("{name}: {e}")))?;
        let mut out = Vec::with_capacity(ro.len());
        for (i, &v) in ro.as_array().iter().enumerate() {
            match i32::try_from(v) {
                Ok(v) => out.push(v),
                Err(_) => {
                    return Err(value_error(format!(
                        "{name}: entry {i} is {v}, outside int32"
                    )))
                }
            }
        }
        (ro.shape().to_vec(), out)
    } else {
        return Err(value_error(format!(
            "{name} must be an int32 or int64 numpy array, got {}",
            describe(obj)
        )));
    };
    check_shape(name, &shape, want, letters)?;
    Ok(values)
}

/// Levels `[B, T, M]` with every value in 0..=K, as `forcing eval` reads them.
pub fn levels_array(
    name: &str,
    obj: &Bound<'_, PyAny>,
    want: &[Option<usize>],
    k: usize,
) -> PyResult<Vec<u32>> {
    let v = i32_shaped(name, obj, want, &["B", "T", "M"])?;
    let mut out = Vec::with_capacity(v.len());
    for (i, &l) in v.iter().enumerate() {
        if l < 0 || l as usize > k {
            return Err(value_error(format!(
                "'{name}' entry {i} is {l}, outside 0..={k}"
            )));
        }
        out.push(l as u32);
    }
    Ok(out)
}

/// A float32 numpy array of `shape` owning `values` (no copy).
pub fn to_numpy<'py, T: numpy::Element>(
    py: Python<'py>,
    shape: &[usize],
    values: Vec<T>,
) -> Bound<'py, PyArrayDyn<T>> {
    Array::from_shape_vec(IxDyn(shape), values)
        .expect("the engine returns as many values as its shape holds")
        .into_pyarray(py)
}
