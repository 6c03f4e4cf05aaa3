//! `vservo bag RECORDING.mcap [--out FILE] [--json]`: the recording as a
//! ROS 2 bag that `ros2 bag info`, `ros2 bag play` and rosbags open.

use std::path::PathBuf;

use anyhow::Result;

/// `vservo bag`'s arguments.
#[derive(clap::Args)]
pub(crate) struct BagArgs {
    /// A recording (`vservo run --record`, or the API's).
    pub(crate) recording: PathBuf,
    /// The bag to write (default: beside the recording, `<name>.ros2.mcap`).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Print what was written as JSON.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: BagArgs) -> Result<()> {
    let out = a
        .out
        .unwrap_or_else(|| a.recording.with_extension("ros2.mcap"));
    let bag = vservo_recorder::write_bag(&a.recording, &out)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&bag)?);
    } else {
        println!(
            "{}: {} ROS 2 messages of task {}",
            bag.path, bag.messages, bag.task_id
        );
    }
    if let Some(why) = &bag.truncated {
        eprintln!("vservo bag: {why}");
    }
    Ok(())
}
