//! `vservo calibration`: the calibration document a scenario's robot believes.

use anyhow::Result;
use vservo_schemas::Scenario;
use vservo_sim::RobotModel;

#[derive(clap::Args)]
pub(crate) struct CalibrationArgs {
    /// A preset (table1, occlusion) or a scenario .json file, whose head,
    /// `camera_error` and `hand_eye_error` the robot's beliefs come from.
    #[arg(long, default_value = "table1")]
    scenario: String,
}

pub(crate) fn run(args: CalibrationArgs) -> Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    let doc = RobotModel::believed(&scenario).calibration();
    println!("{}", serde_json::to_string_pretty(&doc)?);
    Ok(())
}
