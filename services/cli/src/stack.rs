//! The stack: which services run in this process. `vservo run` puts every
//! service on one isolated Zenoh session; `vservo up` runs any subset on a
//! session that reaches other processes and machines.

use anyhow::{Result, bail};
use tokio::task::JoinHandle;
use vservo_bus::Placement;
use vservo_bus::zenoh::Session;

/// Every name `--services` accepts.
pub const ALL: [&str; 7] = [
    "sim",
    "vision",
    "fusion",
    "control",
    "supervisor",
    "record",
    "api",
];

/// Checks a comma-separated `--services` list.
pub fn parse_services(list: &str) -> Result<Vec<String>> {
    let mut names: Vec<String> = Vec::new();
    for n in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if !ALL.contains(&n) {
            bail!(
                "unknown service `{n}` in --services; the names are {}",
                ALL.join(", ")
            );
        }
        if !names.iter().any(|m| m == n) {
            names.push(n.to_string());
        }
    }
    if names.is_empty() {
        bail!("--services is empty; give some of {}", ALL.join(", "));
    }
    Ok(names)
}

/// Whether `names` hold the whole pipeline, so that this stack can run a
/// task alone: such a stack is a worker.
pub fn is_worker(names: &[String]) -> bool {
    vservo_supervisor::TASK_SERVICES
        .iter()
        .all(|t| names.iter().any(|n| n == t))
}

/// Starts the pipeline services among `names` on `session`, taking the
/// tasks `placement` takes, the recorder writing into `recordings` and taking
/// the tasks `recorder` takes (the API is started by its caller, which knows
/// the address).
pub fn spawn(
    session: &Session,
    names: &[String],
    recordings: &std::path::Path,
    placement: &Placement,
    recorder: &Placement,
) -> Vec<JoinHandle<Result<()>>> {
    names
        .iter()
        .filter_map(|n| {
            let (s, p) = (session.clone(), placement.clone());
            Some(match n.as_str() {
                "sim" => tokio::spawn(vservo_sim_service::serve(s, p)),
                "vision" => tokio::spawn(vservo_vision::service::serve(s, p)),
                "fusion" => tokio::spawn(vservo_fusion::service::serve(s, p)),
                "control" => tokio::spawn(vservo_control::service::serve(s, p)),
                "supervisor" => tokio::spawn(vservo_supervisor::serve(s, p)),
                "record" => tokio::spawn(vservo_recorder::serve(
                    s,
                    recordings.to_path_buf(),
                    recorder.clone(),
                )),
                _ => return None,
            })
        })
        .collect()
}
