//! `vservo replay`: the estimator run again over a recording's measurements.
//! With the recorded controller it reproduces the recorded estimates bit for
//! bit; with another it shows what that one would have estimated.

use std::path::Path;

use anyhow::Result;
use serde_json::json;
use vservo_fusion::service::Fusion;
use vservo_schemas::codec::{Message, encode};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{Controller, Estimate};

pub fn run(
    file: &Path,
    controller: Option<Controller>,
    out: Option<&Path>,
    json_out: bool,
) -> Result<()> {
    let mut read = vservo_recorder::open(file)?;
    let recorded_controller = read.spec.controller;
    let mut spec = read.spec.clone();
    if let Some(c) = controller {
        spec.controller = c;
    }
    let keys = TaskKeys::new(&spec.id);
    let estimate = keys.estimate();
    let mut fusion = Fusion::new(spec.clone())?;
    let (mut recorded, mut replayed) = (Vec::<Estimate>::new(), Vec::new());
    for msg in read.by_ref() {
        if msg.key == estimate
            && let Ok(e) = msg.decode()
        {
            recorded.push(e);
        }
        if let Some(e) = fusion.take(&msg)? {
            replayed.push(e);
        }
    }
    if let Some(w) = read.truncated() {
        eprintln!("vservo replay: warning: {}: {w}", file.display());
    }
    let same = spec.controller == recorded_controller;
    let first_difference = replayed
        .iter()
        .zip(&recorded)
        .find(|(a, b)| a != b)
        .map(|(a, _)| a.frame);
    let identical = same.then(|| first_difference.is_none() && replayed.len() == recorded.len());
    if let Some(out) = out {
        let mut rec = vservo_recorder::Recording::create(out, &spec)?;
        for e in &replayed {
            rec.write(&vservo_recorder::Sample {
                key: keys.estimate().into(),
                schema: Some(Estimate::SCHEMA.into()),
                payload: encode(e).into(),
                log_time: (e.t * 1e9) as u64,
            })?;
        }
        rec.finish()?;
    }
    let last = replayed.last();
    let doc = json!({
        "id": spec.id,
        "controller": spec.controller,
        "recorded_controller": recorded_controller,
        "estimates": replayed.len(),
        "recorded_estimates": recorded.len(),
        "identical": identical,
        "first_difference_frame": if same { first_difference } else { None },
        "final": last.map(|e| json!({
            "frame": e.frame, "t": e.t, "w_h_e": e.w_h_e, "b_h_w": e.b_h_w,
            "k1": e.k1, "gating": e.gating,
        })),
        "out": out.map(|p| p.display().to_string()),
    });
    if json_out {
        println!("{doc}");
    } else {
        let verdict = match identical {
            Some(true) => "identical to the recording, bit for bit".to_string(),
            Some(false) => format!(
                "DIFFERENT from the recording from frame {:?}",
                first_difference
            ),
            None => format!(
                "the recording's controller was {}",
                recorded_controller.name()
            ),
        };
        eprintln!(
            "{} replayed as {}: {} estimates; {verdict}",
            spec.id,
            spec.controller.name(),
            replayed.len()
        );
    }
    Ok(())
}

/// `vservo replay`'s arguments.
#[derive(clap::Args)]
pub(crate) struct ReplayArgs {
    /// A recording (.mcap) written by vservo.
    pub(crate) file: std::path::PathBuf,
    /// The controller to replay as (default: the recorded one).
    #[arg(long, value_enum)]
    pub(crate) controller: Option<vservo_schemas::messages::Controller>,
    /// Write the replayed estimates to this MCAP file.
    #[arg(long)]
    pub(crate) out: Option<std::path::PathBuf>,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: ReplayArgs) -> anyhow::Result<()> {
    run(&a.file, a.controller, a.out.as_deref(), a.json)
}
