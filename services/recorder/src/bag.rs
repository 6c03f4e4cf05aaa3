//! A recording as a ROS 2 bag: one MCAP file with the `ros2` profile and
//! only ROS 2 channels (CDR, `ros2msg` schemas), as rosbag2's MCAP storage
//! writes it. The recording itself cannot be one: its JSON channels carry
//! jsonschema schemas, which ROS 2's readers refuse.

use std::path::Path;

use anyhow::{Context, Result};

use crate::McapSink;
use crate::ros2::{Names, Ros2Layout};

/// What a bag holds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Bag {
    pub path: String,
    pub task_id: String,
    pub messages: u64,
    /// The recording ended early: the bag holds its complete part.
    pub truncated: Option<String>,
}

/// Writes the ROS 2 bag of a recording; messages are stamped with sim time.
pub fn write_bag(recording: &Path, out: &Path) -> Result<Bag> {
    let same = |a: &Path, b: &Path| {
        a.canonicalize()
            .ok()
            .zip(b.canonicalize().ok())
            .is_some_and(|(a, b)| a == b)
    };
    anyhow::ensure!(
        !same(recording, out),
        "the bag {} would overwrite its recording; give another --out",
        out.display()
    );
    let reader = crate::open(recording)?;
    let task_id = reader.spec.id.clone();
    let mut layout = Ros2Layout::new(McapSink::create(out, "ros2")?, Names::Root);
    let mut reader = reader;
    for m in reader.by_ref() {
        layout
            .write(&m.key, &m.payload.to_bytes())
            .with_context(|| format!("writing {} into the bag", m.key))?;
    }
    let truncated = reader.truncated().map(str::to_string);
    layout
        .sink
        .writer
        .finish()
        .context("finishing the bag's MCAP file")?;
    Ok(Bag {
        path: out.display().to_string(),
        task_id,
        messages: layout.messages,
        truncated,
    })
}
