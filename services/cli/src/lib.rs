//! The `vservo` command line (contract, "Commands").

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use vservo_schemas::{CameraSide, Preset, Scenario};
use vservo_sim::{Renderer, World};

#[derive(Parser)]
#[command(
    name = "vservo",
    version,
    about = "Hybrid position-based visual servoing with online calibration"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the full scenario JSON of a preset, every default filled in.
    Scenario {
        /// table1 or occlusion.
        preset: String,
    },
    /// Puma 560 kinematics.
    Kin {
        #[command(subcommand)]
        command: KinCommand,
    },
    /// Write the simulated left.png and right.png (384x288 RGB) at sim time T.
    Render {
        /// A preset name (table1, occlusion) or a scenario .json file.
        #[arg(long)]
        scenario: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Sim time (s); the arm holds its start pose.
        #[arg(long, default_value_t = 0.0)]
        time: f64,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Print where every LED and marker truly projects, as one JSON document.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum KinCommand {
    /// Nominal forward kinematics, base to flange: {"T": 4x4 row-major}.
    #[command(allow_negative_numbers = true)]
    Fk {
        /// Six joint angles (rad).
        #[arg(num_args = 6, value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        q: Vec<f64>,
    },
}

/// Runs the command line; errors become one line on stderr and a non-zero exit.
pub fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vservo: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scenario { preset } => {
            let scenario = Preset::from_name(&preset)?.scenario();
            println!("{}", serde_json::to_string_pretty(&scenario)?);
        }
        Command::Kin {
            command: KinCommand::Fk { q },
        } => {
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
        }
        Command::Render {
            scenario,
            seed,
            time,
            out,
            json,
        } => render(&scenario, seed, time, &out, json)?,
    }
    Ok(())
}

fn render(scenario: &str, seed: u64, time: f64, out: &std::path::Path, json: bool) -> Result<()> {
    anyhow::ensure!(
        time.is_finite() && time >= 0.0,
        "--time must be a non-negative number of seconds, got {time}"
    );
    let scenario = Scenario::load(scenario)?;
    let mut world = World::new(&scenario, seed)?;
    world.set_time(time);
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let mut renderer = Renderer::new(seed);
    let mut image = image::RgbImage::new(1, 1);
    let mut truths = serde_json::Map::new();
    for (side, name) in [(CameraSide::Left, "left"), (CameraSide::Right, "right")] {
        let truth = world.render(&mut renderer, side, &mut image);
        let path = out.join(format!("{name}.png"));
        image
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        truths.insert(name.to_string(), serde_json::to_value(truth)?);
    }
    if json {
        truths.insert("time_s".into(), time.into());
        truths.insert("seed".into(), seed.into());
        println!("{}", serde_json::Value::Object(truths));
    } else {
        eprintln!("wrote {0}/left.png and {0}/right.png", out.display());
    }
    Ok(())
}
