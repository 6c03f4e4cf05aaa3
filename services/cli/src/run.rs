//! `vservo run`: one task on the embedded stack.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use vservo_schemas::check::Check;
use vservo_schemas::messages::{Clock, Controller};
use vservo_schemas::{Calibration, Scenario};
use vservo_sim::RobotModel;

use crate::{NotConverged, stack};

/// A progress line over the task's sim time, on stderr when it is a
/// terminal (so nothing is drawn into logs, pipes or tests).
fn progress_line(spec: &vservo_schemas::messages::TaskSpec) -> Option<indicatif::ProgressBar> {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return None;
    }
    let bar = indicatif::ProgressBar::new((spec.scenario.max_time_s * 100.0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:24} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    Some(bar)
}

/// One status as the progress line shows it.
fn status_line(s: &vservo_schemas::messages::Status) -> String {
    let or_dash = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    format!(
        "t {:.2} s  e_T {} mm  e_theta {} rad  LEDs {}/{}  {}",
        s.t,
        or_dash(s.e_t_mm, 2),
        or_dash(s.e_theta_rad, 4),
        s.visible[0],
        s.visible[1],
        s.gating
    )
}

/// Runs `spec` on every service in this process, over one isolated Zenoh
/// session, and returns its result once the recording (if any) is complete.
pub(crate) fn embedded_task(
    spec: &vservo_schemas::messages::TaskSpec,
    on_status: impl FnMut(&vservo_schemas::messages::Status),
) -> Result<vservo_schemas::messages::TaskResult> {
    use vservo_schemas::messages::Recorded;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let session = vservo_bus::open(vservo_bus::isolated_config()?).await?;
        let shared = vservo_bus::Placement::Shared;
        // The recorder writes only inside its folder: the one --record names.
        let path = spec.recording.as_deref().map(std::path::Path::new);
        let folder = path
            .and_then(|p| p.parent())
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let recorders = vservo_recorder::Recorders::default();
        let _services = stack::spawn(
            &session,
            &spec.services,
            folder,
            &shared,
            &shared,
            &recorders,
            None,
        );
        let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
        let mut recorded = vservo_bus::Inbox::subscribe(&session, &[&keys.recorded()]).await?;
        let result = vservo_supervisor::follow(&session, spec, on_status).await?;
        // The file is complete once the recorder says so.
        while spec.recording.is_some() {
            let msg = recorded
                .next(vservo_recorder::IDLE)
                .await
                .context("the recorder did not finish the file")?;
            if let Ok(r) = msg.decode::<Recorded>() {
                tracing::info!(path = %r.path, messages = r.messages, bytes = r.bytes, "recorded");
                if let Some(e) = &r.error {
                    eprintln!(
                        "vservo run: warning: the recording {} stopped short ({e}); it holds the first {} messages",
                        r.path, r.messages
                    );
                }
                break;
            }
        }
        anyhow::Ok(result)
    })
}

#[derive(clap::Args)]
pub(crate) struct RunArgs {
    #[arg(long, value_enum, default_value_t = Controller::Hybrid)]
    controller: Controller,
    /// A preset (table1, occlusion) or a scenario .json file.
    #[arg(long, default_value = "table1")]
    scenario: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// lockstep (deterministic) or realtime (25 Hz wall clock).
    #[arg(long, value_enum, default_value_t = Clock::Lockstep)]
    clock: Clock,
    /// Record the task to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// The controller's gains and limits, a JSON object of
    /// `schemas/json/control.schema.json` (absent fields: defaults).
    #[arg(long, value_name = "FILE.json")]
    control: Option<PathBuf>,
    /// The filter's noises, a JSON object of
    /// `schemas/json/filter.schema.json` (absent fields: defaults).
    #[arg(long, value_name = "FILE.json")]
    filter: Option<PathBuf>,
    /// What the robot knows of itself, a calibration document of
    /// `schemas/json/calibration.schema.json` (`vservo calibration` writes
    /// one); default: the scenario's robot as it believes itself to be.
    #[arg(long, value_name = "FILE.json")]
    calibration: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// A settings file (`--control`, `--filter`): a JSON object whose absent
/// fields take the defaults; the error names the flag, file and field.
fn settings<T: serde::de::DeserializeOwned + Default + Check>(
    flag: &str,
    path: Option<&Path>,
) -> Result<T> {
    path.map_or(Ok(T::default()), |p| document(flag, p))
}

/// A JSON document a flag names, read and checked.
pub(crate) fn document<T: serde::de::DeserializeOwned + Check>(
    flag: &str,
    path: &Path,
) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{flag}: reading {}", path.display()))?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let value: T = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| anyhow::anyhow!("{flag} {}: `{}`: {}", path.display(), e.path(), e.inner()))?;
    value
        .check()
        .map_err(|e| anyhow::anyhow!("{flag} {}: {e}", path.display()))?;
    Ok(value)
}

pub(crate) fn run(args: RunArgs) -> Result<()> {
    use vservo_schemas::messages::TaskSpec;
    let RunArgs {
        controller,
        scenario,
        seed,
        clock,
        record,
        control,
        filter,
        calibration,
        json,
    } = args;
    let record = record.as_deref();
    let mut services = vservo_supervisor::TASK_SERVICES.to_vec();
    if record.is_some() {
        services.push(vservo_recorder::NAME);
    }
    let scenario = Scenario::load(&scenario)?;
    let calibration = match calibration {
        Some(path) => {
            let doc: Calibration = document("--calibration", &path)?;
            RobotModel::from_calibration(&doc)
                .map_err(|e| anyhow::anyhow!("--calibration {}: {e}", path.display()))?;
            doc
        }
        None => RobotModel::believed(&scenario).calibration(),
    };
    let spec = TaskSpec {
        recording: record.map(|p| p.display().to_string()),
        worker: None,
        control: settings("--control", control.as_deref())?,
        filter: settings("--filter", filter.as_deref())?,
        id: vservo_schemas::keys::new_task_id(),
        controller,
        scenario,
        seed,
        clock,
        services,
        calibration: Some(calibration),
    };
    // The services refuse a spec that fails its check; say why here instead.
    spec.check().context("--record")?;
    let progress = progress_line(&spec);
    let result = embedded_task(&spec, |s| {
        if let Some(bar) = &progress {
            bar.set_position((s.t * 100.0) as u64);
            bar.set_message(status_line(s));
        }
    });
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let result = result?;
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        println!(
            "{} {}: {:?} after {:.2} s ({} frames); e_T {} mm, e_theta {} rad (true {} mm, {} rad); K1 {}{}",
            result.controller.name(),
            result.id,
            result.state,
            result.sim_time_s,
            result.frames,
            f(result.e_t_mm, 2),
            f(result.e_theta_rad, 4),
            f(result.true_e_t_mm, 2),
            f(result.true_e_theta_rad, 4),
            f(result.k1, 4),
            result
                .error
                .as_ref()
                .map(|e| format!("; {e}"))
                .unwrap_or_default()
        );
    }
    if result.state != vservo_schemas::messages::TaskState::Converged {
        return Err(NotConverged.into());
    }
    Ok(())
}
