//! One error type for the library: every failure is a single line that names
//! the problem (a tensor, a file, a flag), so the CLI can print it and exit.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}", one_line(.0))]
    Msg(String),
    #[error("{}: {}", one_line(.path), one_line(&.source.to_string()))]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

/// `s` with its control characters escaped (`\n` for a newline): messages
/// quote what they were given (serde an unknown key as written, a path, a
/// modality name), and a newline there must not break the one line.
fn one_line(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

/// `bail!("...")` returns early with a formatted one-line error.
#[macro_export]
macro_rules! bail {
    ($($arg:tt)*) => { return Err($crate::error::Error::Msg(format!($($arg)*))) };
}

/// `ensure!(cond, "...")` bails when the condition does not hold.
#[macro_export]
macro_rules! ensure {
    ($cond:expr, $($arg:tt)*) => { if !$cond { $crate::bail!($($arg)*); } };
}
