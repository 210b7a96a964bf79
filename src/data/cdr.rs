//! XCDR1 (plain CDR), the encoding of ROS 2 messages in MCAP (`cdr`).
//!
//! A message starts with a 4-byte encapsulation header: `00 00` big-endian or
//! `00 01` little-endian, then two option bytes. Every primitive is aligned to
//! its own size (f64 and 64-bit integers to 8, as XCDR1 says; XCDR2 would use
//! 4) counted from the byte after that header. Strings are a u32 length (which
//! counts the NUL), the bytes and the NUL; sequences are a u32 count and the
//! elements, so an empty sequence adds no padding for its element type. Bytes
//! after the last field (a writer's trailing padding) are ignored.
//!
//! Every read is bounds-checked and returns a one-line error: the bytes come
//! from files that may be truncated or mislabelled.

use crate::bail;
use crate::error::Result;

const HEADER: usize = 4;

pub struct Reader<'a> {
    buf: &'a [u8],
    /// Absolute position in `buf`; alignment is taken from `pos - HEADER`.
    pos: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    /// Reads the encapsulation header. Parameter-list and XCDR2 encodings are
    /// refused because no ROS 2 type here is written with them.
    pub fn new(buf: &'a [u8]) -> Result<Reader<'a>> {
        if buf.len() < HEADER {
            bail!("CDR message of {} bytes has no 4-byte header", buf.len());
        }
        let little = match (buf[0], buf[1]) {
            (0, 0) => false,
            (0, 1) => true,
            (a, b) => {
                bail!("CDR encapsulation {a:02x} {b:02x} is not plain XCDR1 (00 00 or 00 01)")
            }
        };
        Ok(Reader {
            buf,
            pos: HEADER,
            little,
        })
    }

    pub fn little_endian(&self) -> bool {
        self.little
    }

    fn align(&mut self, n: usize) -> Result<()> {
        let pad = (n - (self.pos - HEADER) % n) % n;
        self.take(pad).map(|_| ())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        match self.pos.checked_add(n) {
            Some(end) if end <= self.buf.len() => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            _ => bail!(
                "CDR message truncated: {n} bytes wanted at offset {} of {}",
                self.pos,
                self.buf.len()
            ),
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N)?;
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    pub fn bool(&mut self) -> Result<bool> {
        Ok(self.u8()? != 0)
    }

    pub fn u32(&mut self) -> Result<u32> {
        let a = self.array::<4>()?;
        Ok(if self.little {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        })
    }

    pub fn i32(&mut self) -> Result<i32> {
        Ok(self.u32()? as i32)
    }

    pub fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_bits(self.u32()?))
    }

    pub fn f64(&mut self) -> Result<f64> {
        let a = self.array::<8>()?;
        Ok(if self.little {
            f64::from_le_bytes(a)
        } else {
            f64::from_be_bytes(a)
        })
    }

    /// A sequence length, checked against the bytes left so that a corrupt
    /// count cannot make the caller reserve gigabytes.
    pub fn count(&mut self, elem_size: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        let left = self.buf.len() - self.pos;
        if n.saturating_mul(elem_size.max(1)) > left {
            bail!("CDR sequence of {n} elements does not fit in the {left} bytes left");
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String> {
        let n = self.count(1)?;
        if n == 0 {
            // Some writers encode "" as length 0 without the NUL.
            return Ok(String::new());
        }
        let s = self.take(n)?;
        let body = match s.split_last() {
            Some((0, body)) => body,
            _ => bail!("CDR string of {n} bytes does not end with NUL"),
        };
        match std::str::from_utf8(body) {
            Ok(s) => Ok(s.to_string()),
            Err(_) => bail!("CDR string is not UTF-8"),
        }
    }

    pub fn bytes(&mut self) -> Result<Vec<u8>> {
        let n = self.count(1)?;
        Ok(self.take(n)?.to_vec())
    }

    pub fn seq_f64(&mut self) -> Result<Vec<f64>> {
        let n = self.count(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn seq_f32(&mut self) -> Result<Vec<f32>> {
        let n = self.count(4)?;
        (0..n).map(|_| self.f32()).collect()
    }

    pub fn seq_string(&mut self) -> Result<Vec<String>> {
        // Each string takes at least its 4-byte length.
        let n = self.count(4)?;
        (0..n).map(|_| self.string()).collect()
    }
}

pub struct Writer {
    buf: Vec<u8>,
    little: bool,
}

impl Writer {
    pub fn new(little: bool) -> Writer {
        Writer {
            buf: vec![0, little as u8, 0, 0],
            little,
        }
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }

    fn align(&mut self, n: usize) {
        let pad = (n - (self.buf.len() - HEADER) % n) % n;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.u8(v as u8);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        let b = if self.little {
            v.to_le_bytes()
        } else {
            v.to_be_bytes()
        };
        self.buf.extend_from_slice(&b);
    }

    pub fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }

    pub fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        let b = if self.little {
            v.to_le_bytes()
        } else {
            v.to_be_bytes()
        };
        self.buf.extend_from_slice(&b);
    }

    fn count(&mut self, n: usize) {
        self.u32(u32::try_from(n).expect("CDR sequences hold at most u32::MAX elements"));
    }

    pub fn string(&mut self, s: &str) {
        self.count(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn bytes(&mut self, b: &[u8]) {
        self.count(b.len());
        self.buf.extend_from_slice(b);
    }

    pub fn seq_f64(&mut self, v: &[f64]) {
        self.count(v.len());
        v.iter().for_each(|&x| self.f64(x));
    }

    pub fn seq_f32(&mut self, v: &[f32]) {
        self.count(v.len());
        v.iter().for_each(|&x| self.f32(x));
    }

    pub fn seq_string(&mut self, v: &[String]) {
        self.count(v.len());
        v.iter().for_each(|s| self.string(s));
    }
}
