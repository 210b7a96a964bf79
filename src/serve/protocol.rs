//! The wire format of openpi's websocket policy protocol: every binary frame
//! is one msgpack value, numpy arrays inside it in `openpi_client.
//! msgpack_numpy`'s form, a map `{b"__ndarray__": true, b"data": <bytes>,
//! b"dtype": "<f4", b"shape": [..]}` (numpy scalars: `{b"__npgeneric__":
//! true, b"data": x, b"dtype": ..}`). Decoding is a pure function of the
//! bytes, so a fuzzer can drive it; it never allocates more than the frame
//! holds.

use crate::error::Result;
use crate::{bail, ensure};
use rmpv::Value;

/// Nesting deeper than this is refused: an observation is a map of arrays.
const MAX_DEPTH: usize = 8;

/// An n-dimensional array of a frame, converted to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// What a control frame asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum Control {
    /// A new episode: the history and queued state are dropped; `seed`
    /// restarts the connection's plan seeds (plan i of the episode uses
    /// seed + i), otherwise they continue where the last episode stopped.
    EpisodeStart { seed: Option<u64> },
    /// The episode is over: the history is dropped.
    EpisodeEnd,
}

/// One decoded client frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    Control(Control),
    /// Readings by modality name; `None` is an explicit nil (a missing sensor).
    Observation(Vec<(String, Option<Array>)>),
}

/// The key that marks a control frame.
pub const CTRL_KEY: &str = "__ctrl__";

/// Decodes one client frame: a msgpack map of modality name to array (or
/// nil), or a control map `{"__ctrl__": "episode_start" | "episode_end", ..}`.
pub fn decode_observation(bytes: &[u8]) -> Result<Request> {
    let mut rd = bytes;
    let value = match rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH) {
        Ok(v) => v,
        Err(e) => bail!("the frame is not msgpack: {e}"),
    };
    ensure!(
        rd.is_empty(),
        "the frame has {} bytes after its msgpack value",
        rd.len()
    );
    let Value::Map(entries) = value else {
        bail!(
            "the frame is a msgpack {}, not a map of modality name to array",
            kind(&value)
        );
    };
    let mut named: Vec<(String, &Value)> = Vec::with_capacity(entries.len());
    for (k, v) in &entries {
        let name = key_name(k)?;
        ensure!(
            !named.iter().any(|(n, _)| *n == name),
            "key '{name}' is given twice"
        );
        named.push((name, v));
    }
    if let Some((_, ctrl)) = named.iter().find(|(n, _)| n == CTRL_KEY) {
        return decode_control(ctrl, &named);
    }
    let mut out = Vec::with_capacity(named.len());
    for (name, v) in named {
        let array = match v {
            Value::Nil => None,
            v => Some(
                decode_array(v).map_err(|e| crate::error::Error::Msg(format!("'{name}': {e}")))?,
            ),
        };
        out.push((name, array));
    }
    Ok(Request::Observation(out))
}

fn decode_control(ctrl: &Value, named: &[(String, &Value)]) -> Result<Request> {
    let what = match text(ctrl) {
        Some(s) => s,
        None => bail!("'{CTRL_KEY}' is a msgpack {}, not a string", kind(ctrl)),
    };
    let field = |key: &str| named.iter().find(|(n, _)| n == key).map(|(_, v)| *v);
    let known: &[&str] = match what.as_str() {
        "episode_start" => &[CTRL_KEY, "seed"],
        "episode_end" => &[CTRL_KEY],
        other => bail!("unknown control '{other}' (episode_start or episode_end)"),
    };
    if let Some((n, _)) = named.iter().find(|(n, _)| !known.contains(&n.as_str())) {
        bail!("control '{what}' takes no key '{n}'");
    }
    Ok(Request::Control(match what.as_str() {
        "episode_start" => {
            let seed = match field("seed") {
                None | Some(Value::Nil) => None,
                Some(v) => match v.as_u64() {
                    Some(s) => Some(s),
                    None => bail!("episode_start's seed must be an integer in 0..2^64"),
                },
            };
            Control::EpisodeStart { seed }
        }
        _ => Control::EpisodeEnd,
    }))
}

/// A map key as text: msgpack str, or bin holding UTF-8 (msgpack_numpy's
/// own keys are bytes).
fn key_name(k: &Value) -> Result<String> {
    match text(k) {
        Some(s) => Ok(s),
        None => bail!("a map key is a msgpack {}, not a string", kind(k)),
    }
}

fn text(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => s.as_str().map(str::to_string),
        Value::Binary(b) => std::str::from_utf8(b).ok().map(str::to_string),
        _ => None,
    }
}

/// The field `key` of an msgpack_numpy map (bytes or str key).
fn field<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| text(k).as_deref() == Some(key))
        .map(|(_, v)| v)
}

/// An array in any of the forms a client may send: an msgpack_numpy
/// ndarray or numpy scalar, a number, or a (nested) list of numbers.
fn decode_array(v: &Value) -> Result<Array> {
    match v {
        Value::Map(m) if field(m, "__ndarray__").is_some() => decode_ndarray(m),
        Value::Map(m) if field(m, "__npgeneric__").is_some() => {
            let dtype = parse_dtype(field(m, "dtype"))?;
            let x = match field(m, "data") {
                Some(d) => number(d),
                None => None,
            };
            match x {
                Some(x) if dtype.kind != Kind::Bool => Ok(Array {
                    shape: Vec::new(),
                    values: vec![x],
                }),
                _ => bail!("a numpy scalar of dtype '{}' is not a number", dtype.text),
            }
        }
        Value::Map(_) => bail!("a map that is not a numpy array (no __ndarray__ key)"),
        Value::Array(rows) => decode_list(rows),
        v => match number(v) {
            Some(x) => Ok(Array {
                shape: Vec::new(),
                values: vec![x],
            }),
            None => bail!("a msgpack {}, not an array of numbers", kind(v)),
        },
    }
}

/// `[x, ..]` or `[[x, ..], ..]` of equal-length rows.
fn decode_list(rows: &[Value]) -> Result<Array> {
    if rows.iter().all(|r| matches!(r, Value::Array(_))) && !rows.is_empty() {
        let mut values = Vec::new();
        let mut width = None;
        for (i, r) in rows.iter().enumerate() {
            let Value::Array(r) = r else { unreachable!() };
            ensure!(
                width.is_none_or(|w| w == r.len()),
                "row {i} has {} values, row 0 has {}",
                r.len(),
                width.unwrap_or(0)
            );
            width = Some(r.len());
            for x in r {
                match number(x) {
                    Some(x) => values.push(x),
                    None => bail!("row {i} holds a msgpack {}, not a number", kind(x)),
                }
            }
        }
        return Ok(Array {
            shape: vec![rows.len(), width.unwrap_or(0)],
            values,
        });
    }
    let mut values = Vec::with_capacity(rows.len());
    for (i, x) in rows.iter().enumerate() {
        match number(x) {
            Some(x) => values.push(x),
            None => bail!("element {i} is a msgpack {}, not a number", kind(x)),
        }
    }
    Ok(Array {
        shape: vec![rows.len()],
        values,
    })
}

fn number(v: &Value) -> Option<f32> {
    match v {
        Value::F32(x) => Some(*x),
        Value::F64(x) => Some(*x as f32),
        Value::Integer(i) => i.as_f64().map(|x| x as f32),
        _ => None,
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Float,
    Int,
    Uint,
    Bool,
}

struct Dtype {
    kind: Kind,
    size: usize,
    big_endian: bool,
    text: String,
}

/// A numpy dtype string (`dtype.str`: byte order, kind, item size).
fn parse_dtype(v: Option<&Value>) -> Result<Dtype> {
    let Some(t) = v.and_then(text) else {
        bail!("the array has no dtype string");
    };
    let b = t.as_bytes();
    let parsed = (b.len() >= 3).then(|| (b[0], b[1], std::str::from_utf8(&b[2..]).ok()));
    let Some((order, kind, Some(size))) = parsed else {
        bail!("dtype '{t}' is not a numpy dtype string such as '<f4'");
    };
    let big_endian = match order {
        b'<' | b'|' | b'=' => false,
        b'>' => true,
        _ => bail!("dtype '{t}' has an unknown byte order"),
    };
    let size: usize = match size.parse() {
        Ok(s) => s,
        Err(_) => bail!("dtype '{t}' has no item size"),
    };
    let kind = match (kind, size) {
        (b'f', 2 | 4 | 8) => Kind::Float,
        (b'i', 1 | 2 | 4 | 8) => Kind::Int,
        (b'u', 1 | 2 | 4 | 8) => Kind::Uint,
        (b'b', 1) => Kind::Bool,
        _ => bail!("dtype '{t}' is not a float or integer type (send float32)"),
    };
    Ok(Dtype {
        kind,
        size,
        big_endian,
        text: t,
    })
}

fn decode_ndarray(m: &[(Value, Value)]) -> Result<Array> {
    let dtype = parse_dtype(field(m, "dtype"))?;
    ensure!(
        dtype.kind != Kind::Bool,
        "dtype '{}' is boolean, not a number type (send float32)",
        dtype.text
    );
    let shape = match field(m, "shape") {
        Some(Value::Array(dims)) => {
            let mut shape = Vec::with_capacity(dims.len().min(MAX_DEPTH));
            for d in dims {
                match d.as_u64().and_then(|d| usize::try_from(d).ok()) {
                    Some(d) => shape.push(d),
                    None => bail!("the array's shape holds {d}, not a size"),
                }
            }
            shape
        }
        _ => bail!("the array has no shape list"),
    };
    let data = match field(m, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => bail!("the array has no data bytes"),
    };
    // The declared shape is checked against the bytes present before any
    // value is converted, so a lying header allocates nothing.
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|n| n.checked_mul(dtype.size) == Some(data.len()));
    let Some(count) = count else {
        bail!(
            "shape {shape:?} of dtype '{}' does not match its {} data bytes",
            dtype.text,
            data.len()
        );
    };
    let mut values = Vec::with_capacity(count);
    for c in data.chunks_exact(dtype.size) {
        let mut b = [0u8; 8];
        b[..dtype.size].copy_from_slice(c);
        if dtype.big_endian {
            b[..dtype.size].reverse();
        }
        let x = match (dtype.kind, dtype.size) {
            (Kind::Float, 2) => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
            (Kind::Float, 4) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            (Kind::Float, _) => f64::from_le_bytes(b) as f32,
            (Kind::Int, s) => {
                // Sign-extend the s-byte integer.
                let shift = 64 - 8 * s as u32;
                ((i64::from_le_bytes(b) << shift) >> shift) as f32
            }
            (_, _) => u64::from_le_bytes(b) as f32,
        };
        values.push(x);
    }
    Ok(Array { shape, values })
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "boolean",
        Value::Integer(_) => "integer",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "string",
        Value::Binary(_) => "bin",
        Value::Array(_) => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

/// A `[shape]` float32 array in msgpack_numpy's form (bytes keys, as its
/// `unpack_array` looks them up).
pub fn ndarray_f32(shape: &[usize], values: &[f32]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

/// JSON (a model config) as msgpack.
pub fn from_json(v: &serde_json::Value) -> Value {
    match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => Value::from(u),
            (_, Some(i)) => Value::from(i),
            _ => Value::F64(n.as_f64().unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), from_json(v)))
                .collect(),
        ),
    }
}

/// The msgpack bytes of a value.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// One line of text for an error frame.
pub fn one_line(msg: &str) -> String {
    msg.split('\n').map(str::trim).collect::<Vec<_>>().join(" ")
}
