//! Where a recording's channels go: an MCAP file's writer, or any `Sink`,
//! and the samples as they arrived.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use bytes::Bytes;
use mcap::records::MessageHeader;

use crate::*;

/// Chunks this large are compressed and indexed; a crash loses at most one.
pub(crate) const CHUNK_BYTES: u64 = 4 << 20;

/// One sample as it arrived.
pub struct Sample {
    pub key: String,
    /// The schema name of the Zenoh encoding (`vservo.Estimate`, `vservo.Image`).
    pub schema: Option<String>,
    pub payload: Bytes,
    /// Receive time, ns since the Unix epoch.
    pub log_time: u64,
}

/// A channel's schema: name, encoding (`jsonschema`, `protobuf`, `ros2msg`) and text.
pub struct SchemaDef<'a> {
    pub name: &'a str,
    pub encoding: &'a str,
    pub data: &'a [u8],
}

/// Where the channels go: an MCAP file (a recording or a ROS 2 bag),
/// Foxglove's live WebSocket, or rmw_zenoh's keys.
pub trait Sink {
    /// Declares `topic`, once; returns its id for `log`.
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u32>;
    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()>;
    /// A channel no longer used (its task ended); a file keeps it.
    fn close(&mut self, _channel: u32) {}
}

/// An MCAP file's writer, with its schemas by name.
pub struct McapSink {
    pub(crate) writer: mcap::Writer<BufWriter<File>>,
    pub(crate) schemas: HashMap<String, u16>,
}

impl McapSink {
    /// A new MCAP file, zstd-chunked and indexed; `profile` is `ros2` for
    /// a ROS 2 bag, empty for a recording.
    pub fn create(path: &std::path::Path, profile: &str) -> Result<McapSink> {
        let file = File::create(path)
            .with_context(|| format!("creating the MCAP file {}", path.display()))?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .profile(profile)
            .library(concat!("vservo ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .context("starting the MCAP file")?;
        Ok(McapSink {
            writer,
            schemas: HashMap::new(),
        })
    }
}

impl Sink for McapSink {
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u32> {
        let schema_id = match schema {
            Some(s) => match self.schemas.get(s.name) {
                Some(id) => *id,
                None => {
                    let id = self.writer.add_schema(s.name, s.encoding, s.data)?;
                    self.schemas.insert(s.name.to_string(), id);
                    id
                }
            },
            // Images and anything unknown go in without a schema.
            None => 0,
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, message_encoding, metadata)?;
        Ok(id.into())
    }

    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        let channel_id = u16::try_from(channel).context("more channels than MCAP can hold")?;
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence,
                log_time,
                publish_time,
            },
            payload,
        )?;
        Ok(())
    }
}

impl Sample {
    /// What it takes of a queue's budget.
    pub fn cost(&self) -> usize {
        vservo_bus::Budget::cost(&self.key, self.payload.len())
    }

    /// A Zenoh sample as it arrives, stamped with the time now.
    pub fn received(sample: &vservo_bus::zenoh::sample::Sample) -> Sample {
        Sample {
            key: sample.key_expr().as_str().to_string(),
            schema: schema_of(&sample.encoding().to_string()),
            payload: Bytes::from(sample.payload().to_bytes().into_owned()),
            log_time: now_ns(),
        }
    }
}

pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
