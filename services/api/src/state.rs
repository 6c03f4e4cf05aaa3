//! The API's state: the task table, the queue and its limits, and each
//! task's run from queued to its result.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, broadcast, mpsc};
use vservo_bus::zenoh::Session;
use vservo_schemas::codec::encode;
use vservo_schemas::keys::{TaskKeys, valid_task_id};
use vservo_schemas::messages::{Service, Status, TaskResult, TaskSpec, TaskState};

use crate::view::View;

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Api;
/// Request bodies above this are refused with 413.
pub const BODY_LIMIT: usize = 256 * 1024;
/// Tasks whose stereo images and status history are kept.
pub(crate) const VIEWS_KEPT: usize = 32;
/// How long a download waits for the recorder to finish a task's file.
pub(crate) const FINISHING: std::time::Duration = std::time::Duration::from_secs(5);
/// At most this many statuses are kept per task (over 13 min at 25 Hz).
pub(crate) const HISTORY_KEPT: usize = 20_000;

/// How many tasks run at once, and how many more may wait.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub running: usize,
    pub queued: usize,
    /// Connections served at once; more wait in the kernel's backlog.
    pub connections: usize,
    /// A request's headers must arrive within this, and its body within
    /// `body_timeout`; a client slower than that is answered 408 or cut off.
    pub header_timeout: std::time::Duration,
    pub body_timeout: std::time::Duration,
    /// Ended tasks kept (listed, their result and recording files kept);
    /// the oldest beyond it go, files and all.
    pub retain_tasks: usize,
    /// Ended tasks older than this go too.
    pub retain_age: Option<std::time::Duration>,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            running: 4,
            queued: 64,
            connections: 256,
            header_timeout: std::time::Duration::from_secs(10),
            body_timeout: std::time::Duration::from_secs(10),
            retain_tasks: 10_000,
            retain_age: None,
        }
    }
}

pub(crate) struct Entry {
    pub(crate) result: TaskResult,
    /// Every status so far, so that a late subscriber sees the whole task.
    pub(crate) history: Vec<Arc<Status>>,
    /// Every new status while the task runs; dropped when it ends.
    pub(crate) events: Option<broadcast::Sender<Arc<Status>>>,
    pub(crate) view: Option<View>,
    /// When it ended, for retention by age.
    pub(crate) ended: Option<std::time::SystemTime>,
}

impl Entry {
    /// A task read back from its result file.
    pub(crate) fn restored(result: TaskResult, ended: std::time::SystemTime) -> Entry {
        Entry {
            result,
            history: Vec::new(),
            events: None,
            view: None,
            ended: Some(ended),
        }
    }
}

/// Every task this API started, newest last.
#[derive(Default)]
pub(crate) struct Tasks {
    pub(crate) order: Vec<String>,
    pub(crate) by_id: HashMap<String, Entry>,
}

impl Tasks {
    /// Tasks queued or running.
    pub(crate) fn active(&self) -> usize {
        self.by_id
            .values()
            .filter(|e| !e.result.state.is_final())
            .count()
    }
}

#[derive(Clone)]
pub struct Api {
    pub(crate) session: Session,
    pub(crate) tasks: Arc<Mutex<Tasks>>,
    /// The services of this process, for `health`.
    pub(crate) local_services: Vec<Service>,
    /// Every task is recorded to `<recordings>/<id>.mcap`.
    pub(crate) recordings: PathBuf,
    pub(crate) limits: Limits,
    pub(crate) running: Arc<Semaphore>,
    /// Tasks in the order they were created; one dispatcher gives them places
    /// in that order, which spawned waiters would not.
    pub(crate) queue: mpsc::UnboundedSender<TaskSpec>,
    /// Required as `Authorization: Bearer <token>` on POST and DELETE.
    pub(crate) token: Option<Arc<str>>,
    /// Held while a result file is written, so that the last write is of
    /// the newest state: a task's queued, running and final writes race.
    pub(crate) files: Arc<Mutex<()>>,
}

impl Api {
    /// Needs a Tokio runtime: it starts the queue's dispatcher.
    pub fn new(
        session: Session,
        local_services: Vec<Service>,
        recordings: PathBuf,
        limits: Limits,
        token: Option<String>,
    ) -> Self {
        let (queue, waiting) = mpsc::unbounded_channel();
        let api = Self {
            session,
            tasks: Arc::new(Mutex::new(restore(&recordings))),
            local_services,
            recordings,
            running: Arc::new(Semaphore::new(limits.running.max(1))),
            queue,
            limits,
            token: token.map(Arc::from),
            files: Arc::default(),
        };
        tokio::spawn(dispatch(api.clone(), waiting));
        api.retire();
        api
    }

    /// Where a task's result is kept: beside its recording.
    pub(crate) fn result_file(&self, id: &str) -> PathBuf {
        self.recordings.join(format!("{id}.json"))
    }

    /// Writes a task's latest result beside its recording, through a
    /// temporary file so that a crash leaves the old one or the new. A write
    /// that fails (a full disk) is warned of and the task goes on.
    pub(crate) fn persist(&self, id: &str) {
        let _one_writer = self.files.lock().expect("result files");
        let Some(r) = self.get(id) else { return };
        let path = self.result_file(&r.id);
        let tmp = self.recordings.join(format!(".{}.json.tmp", r.id));
        let written = std::fs::create_dir_all(&self.recordings)
            .and_then(|()| std::fs::write(&tmp, encode(&r)))
            .and_then(|()| std::fs::rename(&tmp, &path));
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            tracing::warn!(task = %r.id, "could not keep the result in {}: {e}", path.display());
        }
    }

    /// Drops the ended tasks beyond the retention limits, oldest first, with
    /// their result and recording files.
    pub(crate) fn retire(&self) {
        let now = std::time::SystemTime::now();
        let gone: Vec<String> = {
            let mut tasks = self.tasks.lock().expect("task table");
            let mut ended = tasks
                .order
                .iter()
                .filter(|id| tasks.by_id.get(*id).is_some_and(|e| e.ended.is_some()))
                .count();
            let mut gone = Vec::new();
            for id in &tasks.order {
                let Some(at) = tasks.by_id.get(id).and_then(|e| e.ended) else {
                    continue;
                };
                let old = self
                    .limits
                    .retain_age
                    .is_some_and(|age| now.duration_since(at).unwrap_or_default() > age);
                if ended > self.limits.retain_tasks || old {
                    gone.push(id.clone());
                    ended -= 1;
                }
            }
            for id in &gone {
                tasks.by_id.remove(id);
            }
            let Tasks { order, by_id } = &mut *tasks;
            order.retain(|id| by_id.contains_key(id));
            gone
        };
        let _one_writer = self.files.lock().expect("result files");
        for id in gone {
            for path in [
                self.result_file(&id),
                self.recordings.join(format!("{id}.mcap")),
            ] {
                match std::fs::remove_file(&path) {
                    Ok(()) => tracing::info!(task = %id, "retired {}", path.display()),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        tracing::warn!(task = %id, "could not remove {}: {e}", path.display())
                    }
                }
            }
        }
    }

    pub(crate) fn update(&self, id: &str, f: impl FnOnce(&mut TaskResult)) {
        let mut tasks = self.tasks.lock().expect("task table");
        if let Some(e) = tasks.by_id.get_mut(id) {
            f(&mut e.result);
        }
    }

    /// Sets the final result and closes the event stream, in one step, so a
    /// subscriber that sees the stream close reads the final result.
    pub(crate) fn end(&self, id: &str, f: impl FnOnce(&mut TaskResult)) {
        let ended = {
            let mut tasks = self.tasks.lock().expect("task table");
            tasks.by_id.get_mut(id).map(|e| {
                f(&mut e.result);
                e.events = None;
                e.ended = Some(std::time::SystemTime::now());
            })
        };
        if ended.is_some() {
            self.persist(id);
            self.retire();
        }
    }

    pub(crate) fn get(&self, id: &str) -> Option<TaskResult> {
        let tasks = self.tasks.lock().expect("task table");
        tasks.by_id.get(id).map(|e| e.result.clone())
    }
}

/// The tasks an earlier run of the API left in `dir`, oldest first: each
/// `<id>.json` that holds a valid result of that id. A task that had not
/// ended when that run stopped is listed as failed, saying so.
pub(crate) fn restore(dir: &std::path::Path) -> Tasks {
    const MOST_BYTES: u64 = 64 * 1024;
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        let Some(id) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".json"))
            .filter(|id| valid_task_id(id))
        else {
            continue;
        };
        let Ok(meta) = entry.metadata() else { continue };
        if !meta.is_file() || meta.len() > MOST_BYTES {
            continue;
        }
        let result = std::fs::read(&path)
            .ok()
            .and_then(|b| vservo_schemas::codec::decode::<TaskResult>(&b).ok())
            .filter(|r| r.id == id);
        let Some(mut result) = result else {
            tracing::warn!(
                "{} is not a task result of this API; left alone",
                path.display()
            );
            continue;
        };
        if !result.state.is_final() {
            result.error = Some(format!(
                "the API stopped while the task was {}; its recording may end early",
                serde_json::to_value(result.state)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            ));
            result.state = TaskState::Failed;
        }
        let ended = meta.modified().unwrap_or(std::time::UNIX_EPOCH);
        found.push((ended, result));
    }
    found.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.id.cmp(&b.1.id)));
    let mut tasks = Tasks::default();
    for (ended, result) in found {
        tasks.order.push(result.id.clone());
        tasks
            .by_id
            .insert(result.id.clone(), Entry::restored(result, ended));
    }
    tasks
}

pub(crate) fn queued(spec: &TaskSpec) -> TaskResult {
    TaskResult {
        id: spec.id.clone(),
        controller: spec.controller,
        seed: spec.seed,
        state: TaskState::Queued,
        sim_time_s: 0.0,
        frames: 0,
        e_t_mm: None,
        e_theta_rad: None,
        true_e_t_mm: None,
        true_e_theta_rad: None,
        k1: None,
        recording: spec.recording.clone(),
        error: None,
        measured_by: None,
        unmeasured_reason: Some("the task has not started".into()),
    }
}

pub(crate) fn live(r: &mut TaskResult, s: &Status) {
    if r.state.is_final() {
        return;
    }
    r.state = if s.state.is_final() {
        s.state
    } else {
        TaskState::Running
    };
    r.sim_time_s = s.t;
    r.frames = s.frame;
    r.e_t_mm = s.e_t_mm;
    r.e_theta_rad = s.e_theta_rad;
    r.true_e_t_mm = s.true_e_t_mm;
    r.true_e_theta_rad = s.true_e_theta_rad;
    r.k1 = s.k1;
    r.error = s.error.clone();
    r.measured_by = s.measured_by;
    r.unmeasured_reason = s.unmeasured_reason.clone();
}

/// Gives each task a place when one is free, oldest first.
pub(crate) async fn dispatch(api: Api, mut waiting: mpsc::UnboundedReceiver<TaskSpec>) {
    while let Some(spec) = waiting.recv().await {
        let Ok(permit) = api.running.clone().acquire_owned().await else {
            return;
        };
        tokio::spawn(run(api.clone(), spec, permit));
    }
}

/// Follows a task that has a place to its end.
pub(crate) async fn run(api: Api, spec: TaskSpec, _permit: OwnedSemaphorePermit) {
    let id = spec.id.clone();
    if api.get(&id).is_none_or(|r| r.state.is_final()) {
        // Cancelled while it waited.
        return;
    }
    api.update(&id, |r| r.state = TaskState::Running);
    api.persist(&id);
    let view = {
        let tasks = api.tasks.lock().expect("task table");
        tasks.by_id.get(&id).and_then(|e| e.view.clone())
    };
    let keys = TaskKeys::new(&id);
    let _followers = match &view {
        Some(v) => v.follow(&api.session, &keys).await.ok(),
        None => None,
    };
    let outcome = vservo_supervisor::follow(&api.session, &spec, |s| {
        let s = Arc::new(s.clone());
        // Under the table's lock, so a subscriber sees each status once.
        let mut tasks = api.tasks.lock().expect("task table");
        if let Some(e) = tasks.by_id.get_mut(&id) {
            live(&mut e.result, &s);
            if e.history.len() < HISTORY_KEPT {
                e.history.push(s.clone());
            }
            if let Some(events) = &e.events {
                let _ = events.send(s);
            }
        }
    })
    .await;
    api.end(&id, |r| match outcome {
        Ok(result) => *r = result,
        Err(e) => {
            r.state = TaskState::Failed;
            r.error = Some(format!("{e:#}"));
        }
    });
}
