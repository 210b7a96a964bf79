//! A bounds-checked MCAP reader: the record stream of a whole file in memory,
//! chunks decompressed (none, zstd, lz4), Schema, Channel, Message and
//! Metadata records handed to a visitor.
//!
//! forcing reads recordings with this instead of `mcap::MessageStream` or
//! `mcap::read::LinearReader` because mcap 0.26 trusts declared sizes: a
//! corrupt chunk's uncompressed size is allocated before it is checked, so a
//! damaged file aborts the process (`memory allocation of
//! 7547423460310316493 bytes failed`) or panics (`capacity overflow`) instead
//! of returning an error. Here every declared length (record, string, byte
//! array, map, chunk) is checked against the bytes that remain before it is
//! used, a chunk's uncompressed size against `MAX_CHUNK_BYTES` and against
//! what decompression really yields, and the output buffer grows with the
//! bytes decompression produces rather than with the size a header claims.
//! A damaged file gives one error naming the file, the record's byte offset
//! and its opcode. Writing still goes through the mcap crate (`mcap_out.rs`).

use crate::error::{Error, Result};
use std::borrow::Cow;
use std::collections::HashMap;
use std::fmt::Display;
use std::io::Read;
use std::rc::Rc;

pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The largest uncompressed chunk forcing reads: far above the chunk sizes
/// MCAP writers use (the mcap CLI and rosbag2 write 768 KiB to a few MiB),
/// low enough that a corrupt size field is refused outright.
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// Opcodes (MCAP spec, "Records").
pub mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const METADATA: u8 = 0x0C;
}

/// A record's opcode and length: 1 + 8 bytes.
const RECORD_HEADER: usize = 9;

fn op_name(opcode: u8) -> &'static str {
    match opcode {
        0x01 => "Header",
        0x02 => "Footer",
        0x03 => "Schema",
        0x04 => "Channel",
        0x05 => "Message",
        0x06 => "Chunk",
        0x07 => "MessageIndex",
        0x08 => "ChunkIndex",
        0x09 => "Attachment",
        0x0A => "AttachmentIndex",
        0x0B => "Statistics",
        0x0C => "Metadata",
        0x0D => "MetadataIndex",
        0x0E => "SummaryOffset",
        0x0F => "DataEnd",
        _ => "unknown",
    }
}

pub struct Schema<'a> {
    pub id: u16,
    pub name: &'a str,
    pub encoding: &'a str,
    pub data: &'a [u8],
}

pub struct Channel<'a> {
    pub id: u16,
    pub schema_id: u16,
    pub topic: &'a str,
    pub message_encoding: &'a str,
    pub metadata: Vec<(&'a str, &'a str)>,
}

pub struct Message<'a> {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: &'a [u8],
}

pub struct Metadata<'a> {
    pub name: &'a str,
    pub metadata: Vec<(&'a str, &'a str)>,
}

pub enum Record<'a> {
    Schema(Schema<'a>),
    Channel(Channel<'a>),
    Message(Message<'a>),
    Metadata(Metadata<'a>),
}

/// Where a record sits, for errors: byte offset in the file, or in the
/// decompressed records of the chunk at a file offset.
#[derive(Clone, Copy, Debug)]
pub struct Loc<'f> {
    pub file: &'f str,
    pub offset: u64,
    pub chunk: Option<u64>,
    pub opcode: u8,
}

impl Loc<'_> {
    /// The one-line error for a record that does not read.
    pub fn damaged(&self, why: impl Display) -> Error {
        let at = match self.chunk {
            Some(c) => format!("byte {} of the chunk at byte {c}", self.offset),
            None => format!("byte {}", self.offset),
        };
        Error::Msg(format!(
            "{}: damaged MCAP record at {at} (opcode 0x{:02x} {}): {why}",
            self.file,
            self.opcode,
            op_name(self.opcode)
        ))
    }
}

/// Field reads over one record's body; every length is checked against what
/// is left of the body.
struct Body<'a> {
    buf: &'a [u8],
    pos: usize,
}

type Why = String;

impl<'a> Body<'a> {
    fn take(&mut self, n: usize, what: &str) -> std::result::Result<&'a [u8], Why> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(format!(
                "{what} needs {n} bytes but the record has {left} left"
            ));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> std::result::Result<[u8; N], Why> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }

    fn u16(&mut self, what: &str) -> std::result::Result<u16, Why> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }

    fn u32(&mut self, what: &str) -> std::result::Result<u32, Why> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    fn u64(&mut self, what: &str) -> std::result::Result<u64, Why> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// A u32 length, then that many bytes.
    fn bytes32(&mut self, what: &str) -> std::result::Result<&'a [u8], Why> {
        let n = self.u32(what)?;
        self.take(n as usize, &format!("{what} of length {n}"))
    }

    /// A u64 length, then that many bytes.
    fn bytes64(&mut self, what: &str) -> std::result::Result<&'a [u8], Why> {
        let n = self.u64(what)?;
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        self.take(n, &format!("{what} of length {n}"))
    }

    fn str(&mut self, what: &str) -> std::result::Result<&'a str, Why> {
        let b = self.bytes32(what)?;
        std::str::from_utf8(b).map_err(|_| format!("{what} is not UTF-8"))
    }

    /// A `Map<string, string>`: a u32 byte length, then key/value strings.
    fn map(&mut self, what: &str) -> std::result::Result<Vec<(&'a str, &'a str)>, Why> {
        let mut inner = Body {
            buf: self.bytes32(what)?,
            pos: 0,
        };
        let mut out = vec![];
        while inner.pos < inner.buf.len() {
            out.push((inner.str(what)?, inner.str(what)?));
        }
        Ok(out)
    }

    fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
    }
}

/// Splits `buf` into records: calls `each(offset, opcode, body)` for each
/// one, stopping after a Footer (returning the offset just past it) or at the
/// end of `buf` (returning `None`). A record whose length runs past the end is
/// an error.
fn split<'a>(
    buf: &'a [u8],
    start: usize,
    mut loc: Loc<'_>,
    mut each: impl FnMut(Loc<'_>, &'a [u8]) -> Result<()>,
) -> Result<Option<usize>> {
    let mut pos = start;
    while pos < buf.len() {
        loc.offset = pos as u64;
        let left = buf.len() - pos;
        if left < RECORD_HEADER {
            loc.opcode = buf[pos];
            return Err(loc.damaged(format!(
                "the record header needs {RECORD_HEADER} bytes but {left} are left; the file may be truncated"
            )));
        }
        loc.opcode = buf[pos];
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().expect("8 bytes"));
        let room = (left - RECORD_HEADER) as u64;
        if len > room {
            return Err(loc.damaged(format!(
                "its length {len} exceeds the {room} bytes left; the file may be truncated"
            )));
        }
        let body = &buf[pos + RECORD_HEADER..pos + RECORD_HEADER + len as usize];
        pos += RECORD_HEADER + len as usize;
        each(loc, body)?;
        if loc.opcode == op::FOOTER && loc.chunk.is_none() {
            return Ok(Some(pos));
        }
    }
    Ok(None)
}

/// Parses the records forcing reads; `None` for the others (indexes,
/// statistics, attachments, unknown opcodes, which readers must skip).
fn parse(opcode: u8, body: &[u8]) -> std::result::Result<Option<Record<'_>>, Why> {
    let b = &mut Body { buf: body, pos: 0 };
    Ok(Some(match opcode {
        op::SCHEMA => Record::Schema(Schema {
            id: b.u16("schema id")?,
            name: b.str("schema name")?,
            encoding: b.str("schema encoding")?,
            data: b.bytes32("schema data")?,
        }),
        op::CHANNEL => Record::Channel(Channel {
            id: b.u16("channel id")?,
            schema_id: b.u16("schema id")?,
            topic: b.str("topic")?,
            message_encoding: b.str("message encoding")?,
            metadata: b.map("channel metadata")?,
        }),
        op::MESSAGE => Record::Message(Message {
            channel_id: b.u16("channel id")?,
            sequence: b.u32("sequence")?,
            log_time: b.u64("log time")?,
            publish_time: b.u64("publish time")?,
            data: b.rest(),
        }),
        op::METADATA => Record::Metadata(Metadata {
            name: b.str("metadata name")?,
            metadata: b.map("metadata")?,
        }),
        _ => return Ok(None),
    }))
}

/// A chunk's records, decompressed and checked against the declared size
/// and CRC.
fn chunk_records(body: &[u8]) -> std::result::Result<Cow<'_, [u8]>, Why> {
    let b = &mut Body { buf: body, pos: 0 };
    let _start = b.u64("message start time")?;
    let _end = b.u64("message end time")?;
    let size = b.u64("uncompressed size")?;
    let crc = b.u32("uncompressed CRC")?;
    let compression = b.str("compression")?;
    let data = b.bytes64("records")?;
    if size > MAX_CHUNK_BYTES {
        return Err(format!(
            "uncompressed size {size} exceeds the {MAX_CHUNK_BYTES} bytes forcing reads in one chunk"
        ));
    }
    let size = size as usize;
    let out: Cow<'_, [u8]> = match compression {
        "" => Cow::Borrowed(data),
        "zstd" => Cow::Owned(bounded(
            zstd::stream::read::Decoder::with_buffer(data).map_err(|e| format!("zstd: {e}"))?,
            size,
            data.len(),
            "zstd",
        )?),
        "lz4" => Cow::Owned(bounded(
            lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?,
            size,
            data.len(),
            "lz4",
        )?),
        other => {
            return Err(format!(
                "compression '{other}' is not one forcing reads (none, zstd, lz4)"
            ))
        }
    };
    if out.len() != size {
        return Err(format!(
            "its records are {} bytes, not the {size} its header declares",
            out.len()
        ));
    }
    if crc != 0 && crc32fast::hash(&out) != crc {
        return Err(format!(
            "the uncompressed records fail their CRC (0x{crc:08x} declared, 0x{:08x} found)",
            crc32fast::hash(&out)
        ));
    }
    Ok(out)
}

/// Decompresses at most `size + 1` bytes: the buffer grows with what the
/// decoder really yields, so a corrupt size never reserves memory.
fn bounded(
    r: impl Read,
    size: usize,
    packed: usize,
    what: &str,
) -> std::result::Result<Vec<u8>, Why> {
    // A first guess that is never more than a small multiple of the input.
    let mut out = Vec::with_capacity(size.min(packed.saturating_mul(4)));
    r.take(size as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| format!("the {what} data does not decompress: {e}"))?;
    if out.len() > size {
        return Err(format!(
            "the {what} data decompresses to more than the {size} bytes its header declares"
        ));
    }
    Ok(out)
}

/// Reads every record of an MCAP file in `bytes` in file order (a chunk's
/// records where the chunk is) and hands the Schema, Channel, Message and
/// Metadata records to `visit`. The file must start with the magic, end with
/// a Footer and the magic, and every record must read; a damaged one stops
/// the read with `Loc::damaged`'s one line. Errors from `visit` pass through.
pub fn read(
    file: &str,
    bytes: &[u8],
    mut visit: impl FnMut(Loc<'_>, Record<'_>) -> Result<()>,
) -> Result<()> {
    if !bytes.starts_with(MAGIC) {
        return Err(Error::Msg(format!(
            "{file}: not an MCAP file (it does not start with the MCAP magic)"
        )));
    }
    let top = Loc {
        file,
        offset: 0,
        chunk: None,
        opcode: 0,
    };
    let mut first = true;
    let end = split(bytes, MAGIC.len(), top, |loc, body| {
        if std::mem::take(&mut first) && loc.opcode != op::HEADER {
            return Err(loc.damaged("the first record is not a Header"));
        }
        if loc.opcode == op::CHUNK {
            let records = chunk_records(body).map_err(|w| loc.damaged(w))?;
            let inner = Loc {
                chunk: Some(loc.offset),
                ..loc
            };
            split(&records, 0, inner, |loc, body| match loc.opcode {
                op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                    let rec = parse(loc.opcode, body)
                        .map_err(|w| loc.damaged(w))?
                        .expect("parsed");
                    visit(loc, rec)
                }
                _ => Err(loc.damaged("only Schema, Channel and Message records belong in a chunk")),
            })?;
            return Ok(());
        }
        match parse(loc.opcode, body).map_err(|w| loc.damaged(w))? {
            Some(rec) => visit(loc, rec),
            None => Ok(()),
        }
    })?;
    match end {
        Some(at) if &bytes[at..] == MAGIC => Ok(()),
        Some(at) => Err(Error::Msg(format!(
            "{file}: the Footer record is followed by {} bytes, not the 8-byte MCAP magic{}",
            bytes.len() - at,
            if bytes.len() - at < MAGIC.len() {
                "; the file may be truncated"
            } else {
                ""
            }
        ))),
        None => Err(Error::Msg(format!(
            "{file}: ends after byte {} without a Footer record; the file may be truncated",
            bytes.len()
        ))),
    }
}

/// A schema as a message's channel refers to it.
#[derive(Debug, PartialEq)]
pub struct SchemaInfo {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

#[derive(Debug, PartialEq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema: Option<Rc<SchemaInfo>>,
    pub metadata: Vec<(String, String)>,
}

/// Calls `each` with every message and its channel, in file order. Channels
/// and schemas are resolved as the MCAP spec says: a message's channel and a
/// channel's schema (id 0: none) must come before it, and an id defined
/// twice must be defined the same way (the summary section repeats them).
pub fn for_each_message(
    file: &str,
    bytes: &[u8],
    mut each: impl FnMut(&ChannelInfo, &Message<'_>) -> Result<()>,
) -> Result<()> {
    let mut schemas: HashMap<u16, Rc<SchemaInfo>> = HashMap::new();
    let mut channels: HashMap<u16, Rc<ChannelInfo>> = HashMap::new();
    read(file, bytes, |loc, rec| match rec {
        Record::Schema(s) => {
            if s.id == 0 {
                return Err(loc.damaged("schema id 0 is reserved for 'no schema'"));
            }
            let info = SchemaInfo {
                id: s.id,
                name: s.name.to_string(),
                encoding: s.encoding.to_string(),
                data: s.data.to_vec(),
            };
            match schemas.get(&s.id) {
                Some(old) if **old != info => {
                    Err(loc.damaged(format!("schema {} is defined twice, differently", s.id)))
                }
                Some(_) => Ok(()),
                None => {
                    schemas.insert(s.id, Rc::new(info));
                    Ok(())
                }
            }
        }
        Record::Channel(c) => {
            let schema = match c.schema_id {
                0 => None,
                id => match schemas.get(&id) {
                    Some(s) => Some(s.clone()),
                    None => {
                        return Err(loc.damaged(format!(
                            "channel {} ({}) refers to schema {id}, which comes nowhere before it",
                            c.id, c.topic
                        )))
                    }
                },
            };
            let info = ChannelInfo {
                id: c.id,
                topic: c.topic.to_string(),
                message_encoding: c.message_encoding.to_string(),
                schema,
                metadata: c
                    .metadata
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
            };
            match channels.get(&c.id) {
                Some(old) if **old != info => {
                    Err(loc.damaged(format!("channel {} is defined twice, differently", c.id)))
                }
                Some(_) => Ok(()),
                None => {
                    channels.insert(c.id, Rc::new(info));
                    Ok(())
                }
            }
        }
        Record::Message(m) => match channels.get(&m.channel_id) {
            Some(ch) => each(ch, &m),
            None => Err(loc.damaged(format!(
                "message on channel {}, which comes nowhere before it",
                m.channel_id
            ))),
        },
        Record::Metadata(_) => Ok(()),
    })
}
