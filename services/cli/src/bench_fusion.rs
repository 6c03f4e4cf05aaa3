//! `vservo bench fusion`: the hybrid filter's update on a moving table1 stream.

use anyhow::{Context, Result};
use vservo_schemas::Preset;
use vservo_sim::{LED_COUNT, World};

use crate::percentiles;

pub(crate) fn run(iters: usize, json: bool) -> Result<()> {
    use rand::SeedableRng;
    use vservo_fusion::{Filter, FilterConfig, Variant};
    use vservo_synthetic as synthetic;
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let mut world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
    let start = synthetic::initial_state(&world, &z).context("the gripper is not in view")?;
    let mut filter = Filter::new(Variant::Hybrid, FilterConfig::default(), start)?;
    let (mut update, mut predict) = (Vec::with_capacity(iters), Vec::with_capacity(iters));
    let mut iterations = 0u64;
    for _ in 0..iters {
        world.step(&synthetic::wander(world.t));
        let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
        anyhow::ensure!(
            z.visible() == [LED_COUNT; 2],
            "the benchmark stream lost sight of an LED at t = {:.2} s",
            world.t
        );
        let geometry = synthetic::geometry(&world);
        let t0 = std::time::Instant::now();
        filter.predict(vservo_sim::FRAME_DT_S)?;
        let t1 = std::time::Instant::now();
        let report = filter.update(&geometry, &z)?;
        let t2 = std::time::Instant::now();
        std::hint::black_box(&report);
        iterations += u64::from(report.iterations);
        predict.push((t1 - t0).as_secs_f64() * 1e6);
        update.push((t2 - t1).as_secs_f64() * 1e6);
    }
    let (median, p99) = percentiles(update);
    let (predict_median, _) = percentiles(predict);
    let mean_iterations = iterations as f64 / iters as f64;
    let doc = serde_json::json!({
        "name": "fusion", "iters": iters, "median_us": median, "p99_us": p99,
        "predict_median_us": predict_median, "mean_gauss_newton_iterations": mean_iterations,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!(
            "fusion update (12 LED images + kinematic pose, {mean_iterations:.2} iterations): median {median:.1} us, p99 {p99:.1} us; predict median {predict_median:.1} us"
        );
    }
    Ok(())
}

/// `vservo bench fusion`'s arguments.
#[derive(clap::Args)]
pub(crate) struct FusionArgs {
    #[arg(long, default_value_t = 2000)]
    pub(crate) iters: usize,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: FusionArgs) -> Result<()> {
    run(a.iters, a.json)
}
