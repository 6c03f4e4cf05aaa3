//! `vservo bench detect`: LED detection on the table1 pair, full frame and ROI.

use anyhow::Result;
use vservo_schemas::{CameraSide, Preset};
use vservo_sim::{Renderer, World};
use vservo_vision::{Detector, Roi};

use crate::percentiles;

pub(crate) fn run(iters: usize, json: bool) -> Result<()> {
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut renderer = Renderer::new(1);
    let mut pair = [image::RgbImage::new(1, 1), image::RgbImage::new(1, 1)];
    let mut rois = [None; 2];
    for (k, side) in [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .enumerate()
    {
        let truth = world.render(&mut renderer, side, &mut pair[k]);
        rois[k] = Roi::around(truth.leds.iter().flatten().copied(), 30.0, 384, 288);
    }
    let mut detector = Detector::default();
    let mut found = Vec::with_capacity(64);
    let mut time = |roi: [Option<Roi>; 2]| {
        (0..iters)
            .map(|_| {
                let t0 = std::time::Instant::now();
                for k in 0..2 {
                    found.clear();
                    detector.detect(&pair[k], roi[k], &mut found);
                }
                std::hint::black_box(&found);
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect::<Vec<_>>()
    };
    let (median, p99) = percentiles(time([None; 2]));
    let (roi_median, roi_p99) = percentiles(time(rois));
    let doc = serde_json::json!({
        "name": "detect", "iters": iters, "median_us": median, "p99_us": p99,
        "roi_median_us": roi_median, "roi_p99_us": roi_p99,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!("detect (stereo pair, full frame): median {median:.1} us, p99 {p99:.1} us");
        eprintln!(
            "detect (stereo pair, LED ROI):    median {roi_median:.1} us, p99 {roi_p99:.1} us"
        );
    }
    Ok(())
}

/// `vservo bench detect`'s arguments.
#[derive(clap::Args)]
pub(crate) struct DetectArgs {
    #[arg(long, default_value_t = 2000)]
    pub(crate) iters: usize,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: DetectArgs) -> Result<()> {
    run(a.iters, a.json)
}
