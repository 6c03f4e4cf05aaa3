//! `vservo scenario`: a preset's full scenario JSON.

use anyhow::Result;
use vservo_schemas::Preset;

/// `vservo scenario`'s arguments.
#[derive(clap::Args)]
pub(crate) struct ScenarioArgs {
    /// table1 or occlusion.
    pub(crate) preset: String,
}

pub(crate) fn command(a: ScenarioArgs) -> Result<()> {
    let scenario = Preset::from_name(&a.preset)?.scenario();
    println!("{}", serde_json::to_string_pretty(&scenario)?);
    Ok(())
}
