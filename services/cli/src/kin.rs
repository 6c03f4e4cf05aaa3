//! `vservo kin`: the nominal Puma 560's kinematics.

use anyhow::Result;

/// `vservo kin`'s arguments.
#[derive(clap::Args)]
pub(crate) struct KinArgs {
    #[command(subcommand)]
    command: KinCommand,
}

#[derive(clap::Subcommand)]
enum KinCommand {
    /// Nominal forward kinematics, base to flange: {"T": 4x4 row-major}.
    #[command(allow_negative_numbers = true)]
    Fk {
        /// Six joint angles (rad).
        #[arg(num_args = 6, value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        q: Vec<f64>,
    },
}

pub(crate) fn command(a: KinArgs) -> Result<()> {
    let KinCommand::Fk { q } = a.command;
    anyhow::ensure!(
        q.iter().all(|x| x.is_finite()),
        "joint angles must be finite numbers, got {q:?}"
    );
    let q: [f64; 6] = q
        .try_into()
        .map_err(|_| anyhow::anyhow!("give exactly six joint angles"))?;
    let t = vservo_sim::Puma560::nominal().fk(&q).to_homogeneous();
    let rows: Vec<[f64; 4]> = (0..4)
        .map(|r| [t[(r, 0)], t[(r, 1)], t[(r, 2)], t[(r, 3)]])
        .collect();
    println!("{}", serde_json::json!({ "T": rows }));
    Ok(())
}
