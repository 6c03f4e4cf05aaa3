//! The stack: which services run in this process, and how a task is run on
//! them. `vservo run` puts every service on one isolated Zenoh session.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use tokio::task::JoinHandle;
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, dropped};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{TaskResult, TaskSpec};

/// The services a task needs, in pipeline order.
pub const PIPELINE: [&str; 5] = ["sim", "vision", "fusion", "control", "supervisor"];
/// Every name `--services` accepts.
pub const ALL: [&str; 6] = ["sim", "vision", "fusion", "control", "supervisor", "api"];

/// Checks a comma-separated `--services` list.
pub fn parse_services(list: &str) -> Result<Vec<String>> {
    let names: Vec<String> = list
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect();
    for n in &names {
        if !ALL.contains(&n.as_str()) {
            bail!(
                "unknown service `{n}` in --services; the names are {}",
                ALL.join(", ")
            );
        }
    }
    if names.is_empty() {
        bail!("--services is empty; give some of {}", ALL.join(", "));
    }
    Ok(names)
}

/// Starts the pipeline services among `names` on `session`.
pub fn spawn(session: &Session, names: &[String]) -> Vec<JoinHandle<Result<()>>> {
    names
        .iter()
        .filter_map(|n| {
            let s = session.clone();
            Some(match n.as_str() {
                "sim" => tokio::spawn(vservo_sim_service::serve(s)),
                "vision" => tokio::spawn(vservo_vision::service::serve(s)),
                "fusion" => tokio::spawn(vservo_fusion::service::serve(s)),
                "control" => tokio::spawn(vservo_control::service::serve(s)),
                "supervisor" => tokio::spawn(vservo_supervisor::serve(s)),
                _ => return None,
            })
        })
        .collect()
}

/// Runs one task to its end on whatever services are reachable.
pub async fn run_task(session: &Session, spec: &TaskSpec) -> Result<TaskResult> {
    let keys = TaskKeys::new(&spec.id);
    let mut results = Inbox::subscribe(session, &[keys.result()]).await?;
    vservo_supervisor::launch(session, spec, Duration::from_secs(20)).await?;
    loop {
        let msg = results
            .rx
            .recv()
            .await
            .context("the Zenoh session closed")?;
        match msg.decode::<TaskResult>() {
            Ok(r) => return Ok(r),
            Err(e) => dropped(&msg.key, &e),
        }
    }
}

/// A task id that is unique enough for one machine: time and process.
pub fn new_task_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("t{:x}{:04x}", nanos, std::process::id() & 0xffff)
}
