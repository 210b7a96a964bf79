//! Helpers shared by the data tests: scratch folders and small MCAP files.

#![allow(dead_code)]

use forcing::data::msgs::MsgType;
use forcing::data::schema;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

// The data tests that have no `common` module share its scratch guard by
// path; the ones that have both load the file twice, harmlessly.
#[allow(clippy::duplicate_mod)]
#[path = "../common/scratch.rs"]
mod scratch_dir;
#[allow(unused_imports)]
pub use scratch_dir::Scratch;

/// A fresh folder under the system temp dir, unique per test, removed when
/// dropped.
pub fn scratch(name: &str) -> Scratch {
    Scratch::new(&format!("data-{name}"))
}

/// One message to write: topic, schema name, schema text, log time, CDR bytes.
pub struct Raw {
    pub topic: String,
    pub schema_name: String,
    pub schema_text: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

impl Raw {
    pub fn new(topic: &str, ty: MsgType, log_time: u64, data: Vec<u8>) -> Raw {
        Raw {
            topic: topic.to_string(),
            schema_name: ty.name().to_string(),
            schema_text: schema::definition(ty),
            log_time,
            data,
        }
    }
}

pub fn write_mcap(path: &Path, msgs: &[Raw]) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(path).unwrap(),
    ))
    .unwrap();
    let mut chans: BTreeMap<String, u16> = BTreeMap::new();
    for (i, m) in msgs.iter().enumerate() {
        let id = match chans.get(&m.topic) {
            Some(&id) => id,
            None => {
                let s = w
                    .add_schema(&m.schema_name, "ros2msg", m.schema_text.as_bytes())
                    .unwrap();
                let id = w.add_channel(s, &m.topic, "cdr", &BTreeMap::new()).unwrap();
                chans.insert(m.topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: i as u32,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        w.write_to_known_channel(&header, &m.data).unwrap();
    }
    w.finish().unwrap();
}

pub fn write_toml(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("dataset.toml");
    std::fs::write(&p, text).unwrap();
    p
}

pub fn err(r: forcing::Result<impl Sized>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}
