//! `vservo urdf`: the robot a scenario (or a calibration) describes, as a
//! URDF for RViz and Foxglove; `model/urdf/vservo.urdf` is table1's.

use std::path::PathBuf;

use anyhow::Result;
use vservo_schemas::{Calibration, Scenario};
use vservo_sim::RobotModel;

#[derive(clap::Args)]
pub(crate) struct UrdfArgs {
    /// A preset (table1, occlusion) or a scenario .json file, whose robot's
    /// beliefs (head, hand-eye prior) the URDF draws.
    #[arg(long, default_value = "table1")]
    scenario: String,
    /// A calibration document (`vservo calibration`) to draw instead.
    #[arg(long)]
    calibration: Option<PathBuf>,
}

pub(crate) fn run(args: UrdfArgs) -> Result<()> {
    let model = match &args.calibration {
        Some(path) => {
            let doc: Calibration = crate::run::document("--calibration", path)?;
            RobotModel::from_calibration(&doc)
                .map_err(|e| anyhow::anyhow!("--calibration {}: {e}", path.display()))?
        }
        None => RobotModel::believed(&Scenario::load(&args.scenario)?),
    };
    print!("{}", vservo_model::urdf::urdf(&model));
    Ok(())
}
