//! `vservo bench record`: the recorder's write path.

use anyhow::Result;
use vservo_schemas::{CameraSide, Preset};
use vservo_sim::{LED_COUNT, Renderer, World};

use crate::percentiles;

pub(crate) fn run(iters: usize, json: bool) -> Result<()> {
    use vservo_recorder::{Recording, Sample};
    use vservo_schemas::codec::{IMAGE_SCHEMA, encode_image};
    use vservo_schemas::messages::{ImageHeader, TaskSpec};
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let mut world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut renderer = Renderer::new(1);
    // Eight frames of fresh pixel noise, cycled: more than zstd's window, so
    // no frame compresses against an earlier copy of itself.
    let pairs: Vec<_> = (0..8)
        .map(|k| {
            world.set_time(k as f64 * vservo_sim::FRAME_DT_S);
            [CameraSide::Left, CameraSide::Right].map(|side| {
                let mut image = image::RgbImage::new(1, 1);
                world.render(&mut renderer, side, &mut image);
                (side, image)
            })
        })
        .collect();
    let spec = TaskSpec {
        id: "bench".into(),
        controller: vservo_schemas::messages::Controller::Hybrid,
        scenario: Preset::Table1.scenario(),
        seed: 1,
        clock: Default::default(),
        services: Vec::new(),
        recording: None,
        worker: None,
        control: Default::default(),
        filter: Default::default(),
        calibration: None,
    };
    // A frame's small messages, at their real sizes: the supervisor's status
    // and a full estimate with its covariance.
    let json_payload = vec![b' '; 6 * 1024];
    let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
    let dir = std::env::temp_dir().join(format!("vservo-bench-record-{}", std::process::id()));
    let path = dir.join("bench.mcap");
    let mut rec = Recording::create(&path, &spec)?;
    let (mut buf, mut bytes_in) = (Vec::new(), 0u64);
    let mut per_frame = Vec::with_capacity(iters);
    let t0 = std::time::Instant::now();
    for frame in 0..iters as u64 {
        let t1 = std::time::Instant::now();
        for (side, image) in &pairs[frame as usize % pairs.len()] {
            let header = ImageHeader {
                frame,
                t: frame as f64 * vservo_sim::FRAME_DT_S,
                side: *side,
                width: image.width(),
                height: image.height(),
                gaze: [0.0; 2],
                lit: [true; LED_COUNT],
            };
            encode_image(&header, image.as_raw(), &mut buf);
            bytes_in += buf.len() as u64;
            rec.write(&Sample {
                key: keys.image(*side).into(),
                schema: Some(IMAGE_SCHEMA.into()),
                payload: buf.clone().into(),
                log_time: vservo_recorder::now_ns(),
            })?;
        }
        for key in [
            "status",
            "fusion/estimate",
            "sim/truth",
            "vision/leds/left",
            "vision/leds/right",
        ] {
            bytes_in += json_payload.len() as u64;
            rec.write(&Sample {
                key: format!("vservo/bench/{key}"),
                schema: None,
                payload: json_payload.clone().into(),
                log_time: vservo_recorder::now_ns(),
            })?;
        }
        per_frame.push(t1.elapsed().as_secs_f64() * 1e6);
    }
    let recorded = rec.finish()?;
    let seconds = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    let (median, p99) = percentiles(per_frame);
    let mb_s = bytes_in as f64 / 1e6 / seconds;
    let doc = serde_json::json!({
        "name": "record", "iters": iters, "median_us": median, "p99_us": p99,
        "input_mb_per_s": mb_s, "frames_per_s": iters as f64 / seconds,
        "input_bytes": bytes_in, "file_bytes": recorded.bytes,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!(
            "recorder: {mb_s:.1} MB/s in ({:.0} frames/s, 25 needed), median {median:.0} us a frame; file {:.1}% of the input",
            iters as f64 / seconds,
            100.0 * recorded.bytes as f64 / bytes_in as f64
        );
    }
    Ok(())
}

/// `vservo bench record`'s arguments.
#[derive(clap::Args)]
pub(crate) struct RecordArgs {
    #[arg(long, default_value_t = 250)]
    pub(crate) iters: usize,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: RecordArgs) -> Result<()> {
    run(a.iters, a.json)
}
