//! `vservo render`: a scenario's stereo pair at one instant, and where
//! everything truly projects.

use anyhow::{Context, Result};
use vservo_schemas::{CameraSide, Scenario};
use vservo_sim::{Renderer, World};

pub(crate) fn run(
    scenario: &str,
    seed: u64,
    time: f64,
    out: &std::path::Path,
    json: bool,
) -> Result<()> {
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

/// `vservo render`'s arguments.
#[derive(clap::Args)]
pub(crate) struct RenderArgs {
    /// A preset name (table1, occlusion) or a scenario .json file.
    #[arg(long)]
    pub(crate) scenario: String,
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// Sim time (s); the arm holds its start pose.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) time: f64,
    /// Output folder (created if missing).
    #[arg(long)]
    pub(crate) out: std::path::PathBuf,
    /// Print where every LED and marker truly projects, as one JSON document.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: RenderArgs) -> anyhow::Result<()> {
    run(&a.scenario, a.seed, a.time, &a.out, a.json)
}
