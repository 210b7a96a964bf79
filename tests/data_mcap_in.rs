//! `data::mcap_in`, forcing's bounds-checked MCAP reader: on valid files it
//! yields exactly the messages the mcap crate's reader does (the reference),
//! and on damaged ones one line naming the file, the record's offset and its
//! opcode.

mod data_util;

use forcing::data::mcap_in;
use std::path::{Path, PathBuf};

/// (topic, schema name, schema encoding, message encoding, sequence, log
/// time, publish time, data) of every message.
type Row = (String, String, String, String, u32, u64, u64, Vec<u8>);

fn ours(bytes: &[u8]) -> forcing::Result<Vec<Row>> {
    let mut out = vec![];
    mcap_in::for_each_message("f.mcap", bytes, |ch, m| {
        let (name, enc) = ch
            .schema
            .as_ref()
            .map(|s| (s.name.clone(), s.encoding.clone()))
            .unwrap_or_default();
        out.push((
            ch.topic.clone(),
            name,
            enc,
            ch.message_encoding.clone(),
            m.sequence,
            m.log_time,
            m.publish_time,
            m.data.to_vec(),
        ));
        Ok(())
    })?;
    Ok(out)
}

fn reference(bytes: &[u8]) -> Vec<Row> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let (name, enc) = m
                .channel
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone()))
                .unwrap_or_default();
            (
                m.channel.topic.clone(),
                name,
                enc,
                m.channel.message_encoding.clone(),
                m.sequence,
                m.log_time,
                m.publish_time,
                m.data.to_vec(),
            )
        })
        .collect()
}

/// Every MCAP file in the repository: the Python-written fixtures (zstd, lz4,
/// rosbag2), the demo episodes (forcing's writer) and the fuzz seeds.
fn valid_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = vec![];
    for dir in ["tests/fixtures", "assets/demo", "tests/fixtures/fuzz/mcap"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "mcap") {
                out.push(p);
            }
        }
    }
    out.sort();
    assert!(out.len() >= 8, "{out:?}");
    out
}

#[test]
fn valid_files_read_as_the_mcap_crate_reads_them() {
    for p in valid_files() {
        let bytes = std::fs::read(&p).unwrap();
        let got = ours(&bytes).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let want = reference(&bytes);
        assert!(!want.is_empty(), "{}", p.display());
        assert_eq!(got, want, "{}", p.display());
    }
}

/// The top-level records of a file: (offset, opcode, body range).
fn records(b: &[u8]) -> Vec<(usize, u8, std::ops::Range<usize>)> {
    let mut out = vec![];
    let mut pos = 8;
    while pos + 9 <= b.len() {
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
        out.push((pos, b[pos], pos + 9..pos + 9 + len));
        if b[pos] == 0x02 {
            break;
        }
        pos += 9 + len;
    }
    out
}

fn damaged(bytes: &[u8]) -> String {
    let e = ours(bytes).unwrap_err().to_string();
    assert!(!e.contains('\n'), "{e}");
    assert!(e.starts_with("f.mcap: "), "{e}");
    e
}

fn demo() -> Vec<u8> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/episode_0000.mcap");
    std::fs::read(p).unwrap()
}

fn first_chunk(b: &[u8]) -> (usize, std::ops::Range<usize>) {
    let (at, _, body) = records(b)
        .into_iter()
        .find(|r| r.1 == 0x06)
        .expect("a chunk");
    (at, body)
}

#[test]
fn a_corrupt_chunk_size_is_refused_before_anything_is_allocated() {
    // The size from the abort: mcap 0.26 tries to allocate it.
    let mut b = demo();
    let (at, body) = first_chunk(&b);
    b[body.start + 16..body.start + 24].copy_from_slice(&7547423460310316493u64.to_le_bytes());
    let e = damaged(&b);
    assert!(
        e.contains(&format!("record at byte {at} (opcode 0x06 Chunk)"))
            && e.contains("uncompressed size 7547423460310316493"),
        "{e}"
    );
    // One byte more or less than the records really are.
    for delta in [1i64, -1] {
        let mut b = demo();
        let f = body.start + 16..body.start + 24;
        let size = u64::from_le_bytes(b[f.clone()].try_into().unwrap());
        b[f].copy_from_slice(&((size as i64 + delta) as u64).to_le_bytes());
        let e = damaged(&b);
        assert!(
            e.contains("opcode 0x06 Chunk") && e.contains("declares"),
            "{e}"
        );
    }
}

#[test]
fn damaged_records_name_their_offset_and_opcode() {
    let good = demo();
    let recs = records(&good);

    // A record length running past the end of the file.
    let (at, op, _) = recs[1].clone();
    let mut b = good.clone();
    b[at + 1..at + 9].copy_from_slice(&u64::MAX.to_le_bytes());
    let e = damaged(&b);
    assert!(
        e.contains(&format!("record at byte {at} (opcode 0x{op:02x}")) && e.contains("exceeds"),
        "{e}"
    );

    // Compressed bytes that do not decompress.
    let (at, body) = first_chunk(&good);
    let mut b = good.clone();
    let mid = body.start + (body.end - body.start) / 2;
    for x in &mut b[mid..mid + 16] {
        *x ^= 0x5a;
    }
    let e = damaged(&b);
    assert!(e.contains(&format!("byte {at} (opcode 0x06 Chunk)")), "{e}");

    // A Message whose channel is nowhere before it (a fuzz seed without
    // chunks: top-level messages).
    let seed = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/mcap/plain_le.mcap");
    let plain = std::fs::read(seed).unwrap();
    let (at, _, body) = records(&plain)
        .into_iter()
        .find(|r| r.1 == 0x05)
        .expect("a message");
    let mut b = plain.clone();
    b[body.start..body.start + 2].copy_from_slice(&999u16.to_le_bytes());
    let e = damaged(&b);
    assert!(
        e.contains(&format!("byte {at} (opcode 0x05 Message)")) && e.contains("channel 999"),
        "{e}"
    );

    // Not MCAP at all, and an empty file.
    assert!(damaged(b"PK\x03\x04 not an mcap").contains("not an MCAP file"));
    assert!(damaged(b"").contains("not an MCAP file"));
}

#[test]
fn uncompressed_chunks_are_checked_against_their_crc() {
    let seed =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/mcap/chunks_none.mcap");
    let good = std::fs::read(seed).unwrap();
    let (at, body) = first_chunk(&good);
    let crc = u32::from_le_bytes(good[body.start + 24..body.start + 28].try_into().unwrap());
    assert_ne!(crc, 0, "the writer sets chunk CRCs");
    let mut b = good.clone();
    let last = body.end - 1;
    b[last] ^= 1;
    let e = damaged(&b);
    assert!(
        e.contains(&format!("byte {at} (opcode 0x06 Chunk)")) && e.contains("CRC"),
        "{e}"
    );
}

#[test]
fn every_truncation_is_one_line() {
    // A fresh seed each run, printed: cuts anywhere in two files.
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    println!("seed {seed}");
    let mut s = seed;
    for p in valid_files().into_iter().take(3) {
        let b = std::fs::read(&p).unwrap();
        for _ in 0..50 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let cut = (s >> 33) as usize % b.len();
            let e = damaged(&b[..cut]);
            assert!(
                e.contains("truncated") || e.contains("not an MCAP file") || e.contains("damaged"),
                "{}: cut at {cut}: {e}",
                p.display()
            );
        }
    }
}
