//! The key-expression builders: everything a task publishes lies under
//! `vservo/<task_id>/`. The list, with each key's message:
//!
//! | key | message |
//! | --- | --- |
//! | `vservo/<id>/task` | `TaskSpec` |
//! | `vservo/<id>/ready/<service>` | `Ready` |
//! | `vservo/<id>/start` | `Start` |
//! | `vservo/<id>/capture` (queryable) | `CaptureRequest`, replied with an image pair |
//! | `vservo/<id>/sim/image/left`, `.../right` | binary image (`codec::encode_image`) |
//! | `vservo/<id>/sim/kinematics` | `KinematicPose` |
//! | `vservo/<id>/sim/truth` | `GroundTruth` |
//! | `vservo/<id>/vision/init` | `InitResult` |
//! | `vservo/<id>/vision/leds/left`, `.../right` | `LedMeasurement` |
//! | `vservo/<id>/vision/object` | `ObjectObservation` |
//! | `vservo/<id>/fusion/estimate` | `Estimate` (also a queryable: the latest) |
//! | `vservo/<id>/control/screw` | `ControlScrew` |
//! | `vservo/<id>/control/head` | `HeadCommand` |
//! | `vservo/<id>/status` | `Status` |
//! | `vservo/<id>/result` | `TaskResult` |
//! | `vservo/<id>/cancel` | `Ready` with the canceller's name |
//! | `vservo/<id>/fault` | `Fault` |
//! | `vservo/<id>/recorded` | `Recorded` (the recorder finished the file) |
//! | `vservo/<id>/alive/<service>` (liveliness token) | the service runs the task |
//! | `vservo/workers/<worker>` (liveliness token) | a worker stack is up |

use std::marker::PhantomData;

use crate::messages::*;
use crate::scenario::CameraSide;

/// A key whose payload is a `T`: a put on it takes a `&T` and nothing else.
/// It reads as its key (`&str`) wherever a key expression is wanted.
pub struct Topic<T> {
    key: String,
    payload: PhantomData<fn() -> T>,
}

/// The payload of an image key: an image encoded by `codec::encode_image`.
pub enum Image {}

/// A queryable's key, answered by an image pair (`codec::encode_pair`).
pub enum Capture {}

impl<T> Topic<T> {
    fn new(key: String) -> Self {
        Self {
            key,
            payload: PhantomData,
        }
    }

    pub fn as_str(&self) -> &str {
        &self.key
    }
}

impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        Self::new(self.key.clone())
    }
}

impl<T> std::fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Topic({})", self.key)
    }
}

impl<T> std::fmt::Display for Topic<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.key)
    }
}

impl<T> std::ops::Deref for Topic<T> {
    type Target = str;
    fn deref(&self) -> &str {
        &self.key
    }
}

impl<T> PartialEq for Topic<T> {
    fn eq(&self, other: &Self) -> bool {
        self.key == other.key
    }
}

impl<T> PartialEq<Topic<T>> for String {
    fn eq(&self, other: &Topic<T>) -> bool {
        *self == other.key
    }
}

impl<T> PartialEq<Topic<T>> for str {
    fn eq(&self, other: &Topic<T>) -> bool {
        self == other.key
    }
}

impl<T> From<Topic<T>> for String {
    fn from(t: Topic<T>) -> String {
        t.key
    }
}

pub const ROOT: &str = "vservo";

/// Every task's announcement: `vservo/*/task`.
pub const ALL_TASKS: &str = "vservo/*/task";

/// The liveliness tokens of every worker stack: `vservo/workers/*`.
pub const ALL_WORKERS: &str = "vservo/workers/*";

/// The liveliness token of worker `id`.
pub fn worker(id: &str) -> String {
    format!("{ROOT}/workers/{id}")
}

/// The worker id of a `vservo/workers/<id>` key.
pub fn worker_of(key: &str) -> Option<&str> {
    key.strip_prefix("vservo/workers/")
        .filter(|s| !s.is_empty() && !s.contains('/'))
}

/// The keys of one task.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskKeys {
    prefix: String,
}

impl TaskKeys {
    pub fn new(task_id: &str) -> Self {
        Self {
            prefix: format!("{ROOT}/{task_id}"),
        }
    }

    fn key(&self, rest: &str) -> String {
        format!("{}/{rest}", self.prefix)
    }

    fn topic<T>(&self, rest: &str) -> Topic<T> {
        Topic::new(self.key(rest))
    }

    /// `vservo/<id>/**`: everything of the task.
    pub fn all(&self) -> String {
        self.key("**")
    }
    pub fn task(&self) -> Topic<TaskSpec> {
        self.topic("task")
    }
    pub fn ready(&self, service: crate::messages::Service) -> Topic<Ready> {
        self.topic(&format!("ready/{service}"))
    }
    pub fn ready_all(&self) -> String {
        self.key("ready/*")
    }
    pub fn start(&self) -> Topic<Start> {
        self.topic("start")
    }
    pub fn capture(&self) -> Topic<Capture> {
        self.topic("capture")
    }
    pub fn image(&self, s: CameraSide) -> Topic<Image> {
        self.topic(&format!("sim/image/{}", s.name()))
    }
    pub fn kinematics(&self) -> Topic<KinematicPose> {
        self.topic("sim/kinematics")
    }
    pub fn truth(&self) -> Topic<GroundTruth> {
        self.topic("sim/truth")
    }
    pub fn init(&self) -> Topic<InitResult> {
        self.topic("vision/init")
    }
    pub fn leds(&self, s: CameraSide) -> Topic<LedMeasurement> {
        self.topic(&format!("vision/leds/{}", s.name()))
    }
    pub fn object(&self) -> Topic<ObjectObservation> {
        self.topic("vision/object")
    }
    pub fn estimate(&self) -> Topic<Estimate> {
        self.topic("fusion/estimate")
    }
    pub fn screw(&self) -> Topic<ControlScrew> {
        self.topic("control/screw")
    }
    pub fn head(&self) -> Topic<HeadCommand> {
        self.topic("control/head")
    }
    pub fn status(&self) -> Topic<Status> {
        self.topic("status")
    }
    pub fn result(&self) -> Topic<TaskResult> {
        self.topic("result")
    }
    pub fn cancel(&self) -> Topic<Ready> {
        self.topic("cancel")
    }
    pub fn fault(&self) -> Topic<Fault> {
        self.topic("fault")
    }
    /// The liveliness token a service holds while it runs the task.
    pub fn alive(&self, service: crate::messages::Service) -> String {
        self.key(&format!("alive/{service}"))
    }
    /// Every service's liveliness token of this task.
    pub fn alive_all(&self) -> String {
        self.key("alive/*")
    }
    /// The service of an `alive/<service>` key of this task.
    pub fn alive_service(&self, key: &str) -> Option<crate::messages::Service> {
        key.strip_prefix(self.prefix.as_str())?
            .strip_prefix("/alive/")
            .and_then(crate::messages::Service::from_name)
    }
    pub fn recorded(&self) -> Topic<Recorded> {
        self.topic("recorded")
    }
}

/// The keys only `service` may put, for every task: what an access-control
/// list denies to everyone else. A forged screw would drive the arm, a forged
/// image or truth would steer or judge the task, a forged result or cancel
/// would end it, a forged task would start one. `Api` stands for whoever
/// starts and cancels tasks (the API, `vservo experiment`).
pub fn owned_by(service: crate::messages::Service) -> &'static [&'static str] {
    use crate::messages::Service;
    match service {
        Service::Sim => &["vservo/*/sim/**", "vservo/*/ready/sim"],
        Service::Vision => &["vservo/*/vision/**", "vservo/*/ready/vision"],
        Service::Fusion => &["vservo/*/fusion/**", "vservo/*/ready/fusion"],
        Service::Control => &["vservo/*/control/**", "vservo/*/ready/control"],
        Service::Supervisor => &[
            "vservo/*/status",
            "vservo/*/result",
            "vservo/*/start",
            "vservo/*/ready/supervisor",
        ],
        Service::Record => &["vservo/*/recorded", "vservo/*/ready/record"],
        Service::Api => &["vservo/*/task", "vservo/*/cancel"],
    }
}

/// The task id of a key under `vservo/<id>/...`.
pub fn task_of(key: &str) -> Option<&str> {
    let rest = key.strip_prefix("vservo/")?;
    rest.split('/').next().filter(|s| !s.is_empty())
}

/// Task ids are safe in keys and file names: 1 to 64 of `[A-Za-z0-9_-]`.
/// A task id unique across processes and machines in practice: the time,
/// the process id and a per-process counter.
pub fn new_task_id() -> String {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("t{nanos:x}{:04x}{n:x}", std::process::id() & 0xffff)
}

/// Also the rule for worker ids.
pub fn valid_task_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Service;

    /// Zenoh's wildcards, enough for `owned_by`: `*` one chunk, `**` the rest.
    fn matches(pattern: &str, key: &str) -> bool {
        let (mut p, mut k) = (pattern.split('/'), key.split('/'));
        loop {
            match (p.next(), k.next()) {
                (Some("**"), Some(_)) => return true,
                (Some("*"), Some(_)) => {}
                (Some(a), Some(b)) if a == b => {}
                (None, None) => return true,
                _ => return false,
            }
        }
    }

    #[test]
    fn each_key_a_service_puts_is_its_own_and_no_one_elses() {
        let k = TaskKeys::new("t1");
        let mut puts = vec![
            (Service::Sim, String::from(k.image(CameraSide::Left))),
            (Service::Sim, String::from(k.image(CameraSide::Right))),
            (Service::Sim, String::from(k.kinematics())),
            (Service::Sim, String::from(k.truth())),
            (Service::Vision, String::from(k.init())),
            (Service::Vision, String::from(k.leds(CameraSide::Left))),
            (Service::Vision, String::from(k.object())),
            (Service::Fusion, String::from(k.estimate())),
            (Service::Control, String::from(k.screw())),
            (Service::Control, String::from(k.head())),
            (Service::Supervisor, String::from(k.status())),
            (Service::Supervisor, String::from(k.result())),
            (Service::Supervisor, String::from(k.start())),
            (Service::Record, String::from(k.recorded())),
            (Service::Api, String::from(k.task())),
            (Service::Api, String::from(k.cancel())),
        ];
        for s in Service::ALL.into_iter().filter(|s| *s != Service::Api) {
            puts.push((s, k.ready(s).into()));
        }
        for (owner, key) in &puts {
            for s in Service::ALL {
                let owns = owned_by(s).iter().any(|p| matches(p, key));
                assert_eq!(owns, s == *owner, "{s} and {key}");
            }
        }
        // Any service may report its fault.
        assert!(
            Service::ALL
                .iter()
                .all(|s| !owned_by(*s).iter().any(|p| matches(p, &k.fault())))
        );
        assert!(!matches("vservo/*/sim/**", "vservo/t1/simx/a"));
        assert!(!matches("vservo/*/status", "vservo/t1/status/x"));
    }
}
