//! The stack: which services run in this process. `vservo run` puts every
//! service on one isolated Zenoh session; `vservo up` runs any subset on a
//! session that reaches other processes and machines.

use anyhow::Result;
use tokio::task::JoinHandle;
use vservo_bus::Placement;
use vservo_bus::zenoh::Session;
use vservo_schemas::messages::Service;

/// `services` with each named once, in the order given.
pub fn distinct(services: &[Service]) -> Vec<Service> {
    let mut names: Vec<Service> = Vec::with_capacity(services.len());
    for s in services {
        if !names.contains(s) {
            names.push(*s);
        }
    }
    names
}

/// Whether `names` hold the whole pipeline, so that this stack can run a
/// task alone: such a stack is a worker.
pub fn is_worker(names: &[Service]) -> bool {
    vservo_supervisor::TASK_SERVICES
        .iter()
        .all(|t| names.contains(t))
}

/// Starts the pipeline services among `names` on `session`, taking the
/// tasks `placement` takes, the recorder writing into `recordings`, taking
/// the tasks `recorder` takes and counting its files in `recorders` (the API
/// is started by its caller, which knows the address). The robot role is
/// the sim's unless `robot` names a ROS 2 robot to drive in its place.
pub fn spawn(
    session: &Session,
    names: &[Service],
    recordings: &std::path::Path,
    placement: &Placement,
    recorder: &Placement,
    recorders: &vservo_recorder::Recorders,
    robot: Option<&vservo_robot::Robot>,
) -> Vec<JoinHandle<Result<()>>> {
    names
        .iter()
        .filter_map(|n| {
            let (s, p) = (session.clone(), placement.clone());
            Some(match n {
                Service::Sim => match robot {
                    Some(r) => tokio::spawn(vservo_robot::serve(s, p, r.clone())),
                    None => tokio::spawn(vservo_sim_service::serve(s, p)),
                },
                Service::Vision => tokio::spawn(vservo_vision::service::serve(s, p)),
                Service::Fusion => tokio::spawn(vservo_fusion::service::serve(s, p)),
                Service::Control => tokio::spawn(vservo_control::service::serve(s, p)),
                Service::Supervisor => tokio::spawn(vservo_supervisor::serve(s, p)),
                Service::Record => {
                    let (recorders, dir, r) = (
                        recorders.clone(),
                        recordings.to_path_buf(),
                        recorder.clone(),
                    );
                    tokio::spawn(async move { recorders.serve(s, dir, r).await })
                }
                Service::Api => return None,
            })
        })
        .collect()
}
