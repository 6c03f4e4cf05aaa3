//! The HTTP API (contract, "HTTP API"): start, list, inspect and cancel servo
//! tasks, follow them live (Server-Sent Events), download their recordings,
//! and the dashboard at `/`. Every task runs on the services reachable over
//! Zenoh; this crate only launches it and keeps its live result.
//!
//! Errors are a 4xx with `{"error": {"code", "message"}}`; no bad request is
//! ever answered with a 500.

mod dashboard;
mod error;
mod view;

use std::collections::HashMap;
use std::convert::Infallible;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use axum::body::{Body, Bytes};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, FromRequestParts, Path, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, broadcast, mpsc};
use utoipa::{IntoParams, OpenApi, ToSchema};
use vservo_bus::zenoh::Session;
use vservo_schemas::check::Check;
use vservo_schemas::codec::encode;
use vservo_schemas::config::{ControlConfig, FilterConfig};
use vservo_schemas::keys::{TaskKeys, new_task_id, valid_task_id};
use vservo_schemas::messages::{
    Clock, Controller, Service, Status, TaskResult, TaskSpec, TaskState,
};
use vservo_schemas::scenario::CameraSide;
use vservo_schemas::{Preset, Scenario, ScenarioError};

pub use error::{ApiError, ErrorBody};
use view::{Overlay, View};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Api;
/// Request bodies above this are refused with 413.
pub const BODY_LIMIT: usize = 256 * 1024;
/// Tasks whose stereo images and status history are kept.
const VIEWS_KEPT: usize = 32;
/// How long a download waits for the recorder to finish a task's file.
const FINISHING: std::time::Duration = std::time::Duration::from_secs(5);
/// At most this many statuses are kept per task (over 13 min at 25 Hz).
const HISTORY_KEPT: usize = 20_000;

/// What `POST /api/v1/tasks` takes; every field optional.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TaskRequest {
    /// Default `hybrid`.
    #[serde(default = "default_controller")]
    controller: Controller,
    /// `{"preset": "table1"}` (or `occlusion`), or a scenario object whose
    /// missing fields take the table1 values; default table1.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    scenario: Option<Value>,
    /// Default 1.
    #[serde(default = "default_seed")]
    #[schema(minimum = 0)]
    seed: u64,
    /// Default `lockstep`.
    #[serde(default)]
    clock: Clock,
    /// The controller's gains, limits and search
    /// (`schemas/json/control.schema.json`); absent fields take the defaults.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    control: Option<Value>,
    /// The fusion filter's noises and iterations
    /// (`schemas/json/filter.schema.json`); absent fields take the defaults.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    filter: Option<Value>,
}

/// One settings object of a request: absent, the defaults; not an object
/// or a wrong field, 400; out of bounds, 422; each naming the field.
fn setting<T: serde::de::DeserializeOwned + Default + Check>(
    section: &str,
    value: Option<&Value>,
) -> Result<T, ApiError> {
    let Some(value) = value else {
        return Ok(T::default());
    };
    if !value.is_object() {
        return Err(ApiError::bad_request(format!(
            "`{section}` must be an object of settings"
        )));
    }
    let settings: T = serde_path_to_error::deserialize(value).map_err(|e| {
        let at = match e.path().to_string() {
            root if root == "." => section.to_string(),
            path => format!("{section}.{path}"),
        };
        ApiError::bad_request(format!("`{at}`: {}", e.inner()))
    })?;
    settings.check().map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_settings",
            format!("`{section}.{}` {}", e.field, e.message),
        )
    })?;
    Ok(settings)
}

fn default_controller() -> Controller {
    Controller::Hybrid
}
fn default_seed() -> u64 {
    1
}

/// The scenario of a request: a preset by name, or a scenario object whose
/// missing fields take the table1 values.
fn scenario_of(value: Option<Value>) -> Result<Scenario, ApiError> {
    let value = match value {
        None => return Ok(Preset::Table1.scenario()),
        Some(v) => v,
    };
    let Value::Object(map) = &value else {
        return Err(ApiError::bad_request(
            "`scenario` must be an object: {\"preset\": \"table1\"} or a scenario",
        ));
    };
    if let Some(preset) = map.get("preset") {
        if map.len() > 1 {
            return Err(ApiError::bad_request(
                "`scenario` gives a preset and other fields; give one or the other",
            ));
        }
        let name = preset
            .as_str()
            .ok_or_else(|| ApiError::bad_request("`scenario.preset` must be a string"))?;
        return Preset::from_name(name).map(Preset::scenario).map_err(|_| {
            ApiError::bad_request(format!(
                "unknown preset `{name}` in `scenario.preset`; use table1 or occlusion"
            ))
        });
    }
    Scenario::from_json(&value.to_string()).map_err(|e| {
        let message = match e {
            ScenarioError::Invalid { field, message } => {
                format!("`scenario.{field}`: {message}")
            }
            ScenarioError::Parse { path, message } => format!("`scenario.{path}`: {message}"),
            other => other.to_string(),
        };
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_scenario",
            message,
        )
    })
}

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

struct Entry {
    result: TaskResult,
    /// Every status so far, so that a late subscriber sees the whole task.
    history: Vec<Arc<Status>>,
    /// Every new status while the task runs; dropped when it ends.
    events: Option<broadcast::Sender<Arc<Status>>>,
    view: Option<View>,
    /// When it ended, for retention by age.
    ended: Option<std::time::SystemTime>,
}

impl Entry {
    /// A task read back from its result file.
    fn restored(result: TaskResult, ended: std::time::SystemTime) -> Entry {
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
struct Tasks {
    order: Vec<String>,
    by_id: HashMap<String, Entry>,
}

impl Tasks {
    /// Tasks queued or running.
    fn active(&self) -> usize {
        self.by_id
            .values()
            .filter(|e| !e.result.state.is_final())
            .count()
    }
}

#[derive(Clone)]
pub struct Api {
    session: Session,
    tasks: Arc<Mutex<Tasks>>,
    /// The services of this process, for `health`.
    local_services: Vec<Service>,
    /// Every task is recorded to `<recordings>/<id>.mcap`.
    recordings: PathBuf,
    limits: Limits,
    running: Arc<Semaphore>,
    /// Tasks in the order they were created; one dispatcher gives them places
    /// in that order, which spawned waiters would not.
    queue: mpsc::UnboundedSender<TaskSpec>,
    /// Required as `Authorization: Bearer <token>` on POST and DELETE.
    token: Option<Arc<str>>,
    /// Held while a result file is written, so that the last write is of
    /// the newest state: a task's queued, running and final writes race.
    files: Arc<Mutex<()>>,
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
    fn result_file(&self, id: &str) -> PathBuf {
        self.recordings.join(format!("{id}.json"))
    }

    /// Writes a task's latest result beside its recording, through a
    /// temporary file so that a crash leaves the old one or the new. A write
    /// that fails (a full disk) is warned of and the task goes on.
    fn persist(&self, id: &str) {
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
    fn retire(&self) {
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

    fn update(&self, id: &str, f: impl FnOnce(&mut TaskResult)) {
        let mut tasks = self.tasks.lock().expect("task table");
        if let Some(e) = tasks.by_id.get_mut(id) {
            f(&mut e.result);
        }
    }

    /// Sets the final result and closes the event stream, in one step, so a
    /// subscriber that sees the stream close reads the final result.
    fn end(&self, id: &str, f: impl FnOnce(&mut TaskResult)) {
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

    fn get(&self, id: &str) -> Option<TaskResult> {
        let tasks = self.tasks.lock().expect("task table");
        tasks.by_id.get(id).map(|e| e.result.clone())
    }
}

/// The tasks an earlier run of the API left in `dir`, oldest first: each
/// `<id>.json` that holds a valid result of that id. A task that had not
/// ended when that run stopped is listed as failed, saying so.
fn restore(dir: &std::path::Path) -> Tasks {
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

fn queued(spec: &TaskSpec) -> TaskResult {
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

fn live(r: &mut TaskResult, s: &Status) {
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

#[derive(Serialize, ToSchema)]
pub struct Health {
    /// `ok`.
    status: String,
    version: String,
    /// The services of this process.
    services: Vec<Service>,
    /// Tasks this API has started.
    tasks: usize,
    /// Tasks queued or running.
    active: usize,
    max_running: usize,
    max_queued: usize,
}

/// The API is up.
#[utoipa::path(get, path = "/api/v1/health", responses((status = 200, body = Health)))]
async fn health(State(api): State<Api>) -> Json<Health> {
    let (tasks, active) = {
        let t = api.tasks.lock().expect("task table");
        (t.order.len(), t.active())
    };
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        services: api.local_services.clone(),
        tasks,
        active,
        max_running: api.limits.running,
        max_queued: api.limits.queued,
    })
}

fn read_body(body: Result<Bytes, BytesRejection>, headers: &HeaderMap) -> Result<Value, ApiError> {
    let body = body.map_err(|e| {
        let status = e.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                status,
                "payload_too_large",
                format!("the request body is over {BODY_LIMIT} bytes"),
            )
        } else {
            ApiError::bad_request(format!("could not read the request body: {e}"))
        }
    })?;
    // A missing type is refused too: a cross-site fetch with a Blob body sends none.
    if !headers
        .get(header::CONTENT_TYPE)
        .and_then(|ct| ct.to_str().ok())
        .is_some_and(|c| c.trim_start().starts_with("application/json"))
    {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send the task as JSON (Content-Type: application/json)",
        ));
    }
    let text = if body.iter().all(u8::is_ascii_whitespace) {
        &b"{}"[..]
    } else {
        &body[..]
    };
    let value: Value = serde_json::from_slice(text)
        .map_err(|e| ApiError::bad_request(format!("the body is not valid JSON: {e}")))?;
    if !value.is_object() {
        return Err(ApiError::bad_request(
            "the body must be a JSON object: {\"controller\", \"scenario\", \"seed\", \"clock\", \"control\", \"filter\"}",
        ));
    }
    Ok(value)
}

/// Starts a task. It waits in the queue while `max_running` tasks run.
#[utoipa::path(post, path = "/api/v1/tasks", request_body(content = TaskRequest, description = "every field optional; `{}` runs table1 with the hybrid controller"),
    responses(
        (status = 201, body = TaskResult, description = "started or queued; `Location` names it"),
        (status = 400, body = ErrorBody, description = "not JSON, a wrong field or type"),
        (status = 401, body = ErrorBody, description = "a token is required"),
        (status = 413, body = ErrorBody, description = "the body is too large"),
        (status = 403, body = ErrorBody, description = "a page of another site (its Origin), or a Host that is not loopback on a server without a token"),
        (status = 415, body = ErrorBody, description = "not sent as JSON"),
        (status = 422, body = ErrorBody, description = "the scenario or a setting (`control`, `filter`) is invalid"),
        (status = 429, body = ErrorBody, description = "the queue is full; retry later"),
        (status = 503, body = ErrorBody, description = "the server is shutting down"),
    ),
    security((), ("bearer" = [])))]
async fn create(
    State(api): State<Api>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let value = read_body(body, &headers)?;
    let request: TaskRequest = serde_path_to_error::deserialize(value)
        .map_err(|e| ApiError::bad_request(format!("`{}`: {}", e.path(), e.inner())))?;
    let control: ControlConfig = setting("control", request.control.as_ref())?;
    let filter: FilterConfig = setting("filter", request.filter.as_ref())?;
    let id = new_task_id();
    let mut services = vservo_supervisor::TASK_SERVICES.to_vec();
    services.push(Service::Record);
    let spec = TaskSpec {
        recording: Some(
            api.recordings
                .join(format!("{id}.mcap"))
                .display()
                .to_string(),
        ),
        id,
        controller: request.controller,
        scenario: scenario_of(request.scenario)?,
        seed: request.seed,
        clock: request.clock,
        services,
        worker: None,
        control,
        filter,
    };
    let result = queued(&spec);
    {
        let mut tasks = api.tasks.lock().expect("task table");
        let active = tasks.active();
        if active >= api.limits.running + api.limits.queued {
            let mut e = ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "queue_full",
                format!(
                    "{active} tasks are queued or running, the most this server takes; \
                     retry when one ends"
                ),
            )
            .into_response();
            e.headers_mut()
                .insert(header::RETRY_AFTER, header::HeaderValue::from_static("5"));
            return Ok(e);
        }
        tasks.order.push(spec.id.clone());
        // Only the newest tasks keep their images and history.
        if tasks.order.len() > VIEWS_KEPT {
            let old = tasks.order[tasks.order.len() - VIEWS_KEPT - 1].clone();
            if let Some(e) = tasks.by_id.get_mut(&old) {
                e.view = None;
                e.history = Vec::new();
            }
        }
        tasks.by_id.insert(
            spec.id.clone(),
            Entry {
                result: result.clone(),
                history: Vec::new(),
                events: Some(broadcast::channel(256).0),
                view: Some(View::new(&spec)),
                ended: None,
            },
        );
        // Under the lock, so the queue's order is the table's.
        if let Err(mpsc::error::SendError(spec)) = api.queue.send(spec) {
            tasks.order.pop();
            tasks.by_id.remove(&spec.id);
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "shutting_down",
                "the server is shutting down; start the task on another",
            ));
        }
    }
    // Kept from the start, so that a restart lists a task it cut short.
    api.persist(&result.id);
    let location = format!("/api/v1/tasks/{}", result.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(result),
    )
        .into_response())
}

/// Gives each task a place when one is free, oldest first.
async fn dispatch(api: Api, mut waiting: mpsc::UnboundedReceiver<TaskSpec>) {
    while let Some(spec) = waiting.recv().await {
        let Ok(permit) = api.running.clone().acquire_owned().await else {
            return;
        };
        tokio::spawn(run(api.clone(), spec, permit));
    }
}

/// Follows a task that has a place to its end.
async fn run(api: Api, spec: TaskSpec, _permit: OwnedSemaphorePermit) {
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

/// A page of `GET /api/v1/tasks`.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Page {
    /// At most this many tasks (1 to 1000); without it, every task.
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
    /// Only tasks older than this one (the last id of the page before).
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    before: Option<String>,
}

/// Every task, newest first; `limit` and `before` page through them, and a
/// `Link` header (`rel="next"`) names the next page while there is one.
#[utoipa::path(get, path = "/api/v1/tasks", params(Page), responses(
    (status = 200, body = Vec<TaskResult>),
    (status = 400, body = ErrorBody, description = "a bad `limit` or `before`"),
    (status = 404, body = ErrorBody, description = "`before` names no task"),
))]
async fn list(
    State(api): State<Api>,
    page: Result<Query<Page>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(page) = page.map_err(|e| ApiError::bad_request(format!("the query: {e}")))?;
    if page.limit.is_some_and(|l| !(1..=1000).contains(&l)) {
        return Err(ApiError::bad_request("`limit` is 1 to 1000"));
    }
    if let Some(b) = &page.before {
        known(&api, b)?;
    }
    let tasks = api.tasks.lock().expect("task table");
    let newest_first = tasks.order.iter().rev();
    let older: Vec<&String> = match &page.before {
        Some(b) => newest_first.skip_while(|id| *id != b).skip(1).collect(),
        None => newest_first.collect(),
    };
    let n = page.limit.unwrap_or(older.len()).min(older.len());
    let list: Vec<TaskResult> = older[..n]
        .iter()
        .filter_map(|id| tasks.by_id.get(*id).map(|e| e.result.clone()))
        .collect();
    let mut response = Json(list).into_response();
    if let (Some(limit), true, Some(last)) = (page.limit, n < older.len(), older[..n].last()) {
        let next = format!("</api/v1/tasks?limit={limit}&before={last}>; rel=\"next\"");
        if let Ok(v) = header::HeaderValue::from_str(&next) {
            response.headers_mut().insert(header::LINK, v);
        }
    }
    Ok(response)
}

/// The task of a path. The id is any string here and checked by `known`, so
/// that a bad one gets the contract's error body.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Path)]
struct TaskPath {
    /// The task's id, as `POST /api/v1/tasks` gave it.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    id: String,
}

/// Path parameters whose rejection is the contract's error body.
struct Checked<T>(T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned + Send> FromRequestParts<S> for Checked<T> {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(t)| Checked(t))
            .map_err(|e| ApiError::bad_request(format!("the path: {e}")))
    }
}

/// A camera of one task.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Path)]
struct ImagePath {
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    id: String,
    /// `left` or `right`.
    #[param(value_type = Side)]
    side: String,
}

#[derive(ToSchema)]
#[schema(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

fn known(api: &Api, id: &str) -> Result<TaskResult, ApiError> {
    if !valid_task_id(id) {
        return Err(ApiError::bad_request(
            "a task id is 1 to 64 letters, digits, '_' or '-'",
        ));
    }
    api.get(id)
        .ok_or_else(|| ApiError::not_found(format!("no task `{id}`; GET /api/v1/tasks lists them")))
}

/// One task's result, live while it runs.
#[utoipa::path(get, path = "/api/v1/tasks/{id}", params(TaskPath),
    responses((status = 200, body = TaskResult), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn show(
    State(api): State<Api>,
    Checked(TaskPath { id }): Checked<TaskPath>,
) -> Result<Json<TaskResult>, ApiError> {
    known(&api, &id).map(Json)
}

/// Cancels a queued or running task; the arm is stopped.
#[utoipa::path(delete, path = "/api/v1/tasks/{id}", params(TaskPath),
    responses(
        (status = 202, body = TaskResult, description = "the cancel is sent"),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody, description = "a page of another site (its Origin)"),
        (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "the task has already ended"),
        (status = 503, body = ErrorBody, description = "Zenoh could not take the cancel"),
    ),
    security((), ("bearer" = [])))]
async fn cancel(
    State(api): State<Api>,
    Checked(TaskPath { id }): Checked<TaskPath>,
) -> Result<(StatusCode, Json<TaskResult>), ApiError> {
    let r = known(&api, &id)?;
    if r.state.is_final() {
        return Err(ApiError::conflict(
            "already_ended",
            format!("task `{id}` has already ended ({:?})", r.state),
        ));
    }
    if r.state == TaskState::Queued {
        api.end(&id, |r| {
            r.state = TaskState::Cancelled;
            r.error = Some(format!("cancelled by {NAME} before it started"));
        });
        let r = known(&api, &id)?;
        return Ok((StatusCode::ACCEPTED, Json(r)));
    }
    vservo_supervisor::cancel(&api.session, &id, NAME.name())
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "zenoh_unavailable",
                format!("could not send the cancel: {e:#}"),
            )
        })?;
    Ok((StatusCode::ACCEPTED, Json(r)))
}

/// One Server-Sent Event, as the OpenAPI description gives it.
#[derive(ToSchema)]
pub struct StreamEvent {
    /// `status` or `result`.
    #[schema(pattern = "^(status|result)$")]
    event: &'static str,
    /// JSON: a `Status`, or the `TaskResult` for `result`.
    data: String,
}

impl From<StreamEvent> for Event {
    fn from(e: StreamEvent) -> Event {
        Event::default().event(e.event).data(e.data)
    }
}

fn json_event(event: &'static str, value: &impl Serialize) -> Event {
    let data = serde_json::to_string(value).unwrap_or_else(|_| "null".into());
    StreamEvent { event, data }.into()
}

/// Server-Sent Events: `status` once per control cycle (the supervisor's
/// `Status`: `t`, `e_t_mm`, `e_theta_rad`, `true_e_t_mm`, `true_e_theta_rad`,
/// `k1`, `visible` LED counts, `state`), from the task's first cycle, then
/// one `result` with the task result.
#[utoipa::path(get, path = "/api/v1/tasks/{id}/events", params(TaskPath),
    responses(
        (status = 200, content_type = "text/event-stream", body = StreamEvent, description = "`status` events, then `result`"),
        (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
    ))]
async fn events(
    State(api): State<Api>,
    Checked(TaskPath { id }): Checked<TaskPath>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    known(&api, &id)?;
    let (history, rx) = {
        let tasks = api.tasks.lock().expect("task table");
        let e = tasks.by_id.get(&id);
        (
            e.map(|e| e.history.clone()).unwrap_or_default(),
            e.and_then(|e| e.events.as_ref().map(|s| s.subscribe())),
        )
    };
    let past =
        futures_util::stream::iter(history.into_iter().map(|s| Ok(json_event("status", &*s))));
    let stream =
        futures_util::stream::unfold((rx, Some((api, id))), |(mut rx, pending)| async move {
            let (api, id) = pending?;
            if let Some(r) = rx.as_mut() {
                loop {
                    match r.recv().await {
                        Ok(s) => {
                            return Some((Ok(json_event("status", &*s)), (rx, Some((api, id)))));
                        }
                        Err(broadcast::error::RecvError::Lagged(_)) => continue,
                        Err(broadcast::error::RecvError::Closed) => break,
                    }
                }
            }
            let result = api.get(&id)?;
            Some((Ok(json_event("result", &result)), (None, None)))
        });
    Ok(Sse::new(futures_util::StreamExt::chain(past, stream)).keep_alive(KeepAlive::default()))
}

/// The task's MCAP file, once the recorder has finished it.
#[utoipa::path(get, path = "/api/v1/tasks/{id}/recording", params(TaskPath),
    responses(
        (status = 200, content_type = "application/octet-stream", body = Vec<u8>, description = "the MCAP file"),
        (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "the task runs, or its file is still being finished"),
    ))]
async fn recording(
    State(api): State<Api>,
    Checked(TaskPath { id }): Checked<TaskPath>,
) -> Result<Response, ApiError> {
    let r = known(&api, &id)?;
    if !r.state.is_final() {
        return Err(ApiError::conflict(
            "still_running",
            format!("task `{id}` is still running; its recording is ready when it ends"),
        ));
    }
    let missing = || {
        ApiError::not_found(format!(
            "no recording of `{id}` in this server's recordings folder (the recorder may run \
             on another machine, with its own folder)"
        ))
    };
    // The id is a checked file name; the canonical path must stay inside the folder.
    let dir = std::fs::canonicalize(&api.recordings).map_err(|_| missing())?;
    let path = std::fs::canonicalize(dir.join(format!("{id}.mcap"))).map_err(|_| missing())?;
    if !path.starts_with(&dir) {
        return Err(missing());
    }
    // The recorder finishes the file just after the result: wait that long.
    let deadline = tokio::time::Instant::now() + FINISHING;
    let (file, len) = loop {
        let mut file = tokio::fs::File::open(&path).await.map_err(|_| missing())?;
        let len = file.metadata().await.map_err(|_| missing())?.len();
        if finished_mcap(&mut file, len).await {
            break (file, len);
        }
        if tokio::time::Instant::now() > deadline {
            return Err(ApiError::conflict(
                "recording_unfinished",
                format!("the recording of `{id}` is still being finished; retry in a moment"),
            ));
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    };
    let body = Body::from_stream(tokio_util::io::ReaderStream::new(file));
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.mcap\""),
            ),
        ],
        body,
    )
        .into_response())
}

/// A finished MCAP file ends with the magic bytes; rewinds the file.
async fn finished_mcap(file: &mut tokio::fs::File, len: u64) -> bool {
    use tokio::io::{AsyncReadExt, AsyncSeekExt};
    let magic = mcap::MAGIC;
    if len < 2 * magic.len() as u64 {
        return false;
    }
    let mut tail = [0u8; 8];
    let ok = file
        .seek(std::io::SeekFrom::End(-(magic.len() as i64)))
        .await
        .is_ok()
        && file.read_exact(&mut tail[..magic.len()]).await.is_ok()
        && &tail[..magic.len()] == magic;
    ok && file.seek(std::io::SeekFrom::Start(0)).await.is_ok()
}

fn view_of(api: &Api, id: &str) -> Result<View, ApiError> {
    known(api, id)?;
    let tasks = api.tasks.lock().expect("task table");
    tasks
        .by_id
        .get(id)
        .and_then(|e| e.view.clone())
        .ok_or_else(|| ApiError::not_found(format!("the images of `{id}` are no longer kept")))
}

/// What the dashboard draws over the latest images: detected and estimated LEDs.
#[utoipa::path(get, path = "/api/v1/tasks/{id}/overlay", params(TaskPath),
    responses((status = 200, body = Overlay), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn overlay(
    State(api): State<Api>,
    Checked(TaskPath { id }): Checked<TaskPath>,
) -> Result<Json<Overlay>, ApiError> {
    Ok(Json(view_of(&api, &id)?.overlay()))
}

/// The latest image of one camera, as PNG.
#[utoipa::path(get, path = "/api/v1/tasks/{id}/images/{side}",
    params(ImagePath),
    responses(
        (status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
    ))]
async fn image(
    State(api): State<Api>,
    Checked(ImagePath { id, side }): Checked<ImagePath>,
) -> Result<Response, ApiError> {
    let side = match side.as_str() {
        "left" => CameraSide::Left,
        "right" => CameraSide::Right,
        other => {
            return Err(ApiError::bad_request(format!(
                "no camera `{other}`; use left or right"
            )));
        }
    };
    let view = view_of(&api, &id)?;
    let (frame, png) = tokio::task::spawn_blocking(move || view.png(side))
        .await
        .ok()
        .flatten()
        .ok_or_else(|| ApiError::not_found(format!("no image of `{id}` yet")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/png".to_string()),
            (header::CACHE_CONTROL, "no-store".to_string()),
            (
                header::HeaderName::from_static("x-frame"),
                frame.to_string(),
            ),
        ],
        png,
    )
        .into_response())
}

#[derive(OpenApi)]
#[openapi(
    info(title = "vservo", description = "Hybrid position-based visual servoing: start, follow and cancel servo tasks."),
    paths(health, create, list, show, cancel, events, recording, overlay, image, openapi),
    components(schemas(TaskResult, TaskRequest, ErrorBody, Health, Overlay, Side, StreamEvent)),
    modifiers(&Bearer),
)]
struct Doc;

struct Bearer;

impl utoipa::Modify for Bearer {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        doc.components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
    }
}

/// This API's OpenAPI 3 description, generated from the code.
#[utoipa::path(get, path = "/api/v1/openapi.json", responses((status = 200, content_type = "application/json", body = Object)))]
async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(Doc::openapi())
}

/// The OpenAPI description as JSON, for tools and tests.
pub fn openapi_json() -> String {
    Doc::openapi().to_pretty_json().unwrap_or_default()
}

/// POST and DELETE need the bearer token when the server has one.
async fn authorise(State(api): State<Api>, request: Request, next: Next) -> Response {
    let mutating = matches!(
        *request.method(),
        Method::POST | Method::DELETE | Method::PUT | Method::PATCH
    );
    if let Err(e) = same_site(&api, request.headers(), mutating) {
        return e.into_response();
    }
    if let (true, Some(token)) = (mutating, api.token.as_deref()) {
        let given = request
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or("");
        if !same(given.as_bytes(), token.as_bytes()) {
            let mut r = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this server needs `Authorization: Bearer <token>` (the token of its --token-file) \
                 on POST and DELETE",
            )
            .into_response();
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
            return r;
        }
    }
    next.run(request).await
}

/// A web page the user visits is an untrusted peer of a loopback API: its
/// requests must not start or cancel tasks (an `Origin` other than this
/// server's), and a DNS-rebound name must not read it (a server without a
/// token answers only to a loopback `Host`).
fn same_site(api: &Api, headers: &HeaderMap, mutating: bool) -> Result<(), ApiError> {
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
    if let (None, Some(host)) = (&api.token, host)
        && !loopback_host(host)
    {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden_host",
            format!(
                "this server answers only to a loopback Host (localhost, 127.0.0.1, [::1]), \
                 not {host}; serve beyond loopback with --token-file"
            ),
        ));
    }
    if let Some(origin) = headers.get(header::ORIGIN).filter(|_| mutating) {
        let authority = origin
            .to_str()
            .ok()
            .and_then(|o| o.split_once("://"))
            .map(|(_, a)| a);
        if authority.is_none() || authority != host {
            return Err(ApiError::new(
                StatusCode::FORBIDDEN,
                "forbidden_origin",
                format!(
                    "a request from the page {} may not change this server's tasks; \
                     only its own pages (and clients that send no Origin) may",
                    origin.to_str().unwrap_or("(unreadable)")
                ),
            ));
        }
    }
    Ok(())
}

/// `localhost`, `127.x.x.x` or `[::1]`, with or without a port.
fn loopback_host(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(name, _)| name),
    };
    name.eq_ignore_ascii_case("localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Compares in time independent of where the inputs differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

async fn not_found() -> ApiError {
    ApiError::not_found("no such endpoint; the API is under /api/v1 (see GET /api/v1/openapi.json)")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this endpoint does not take that method",
    )
}

pub fn router(api: Api) -> Router {
    Router::new()
        .route("/api/v1/health", get(health))
        .route("/api/v1/openapi.json", get(openapi))
        .route("/api/v1/tasks", get(list).post(create))
        .route("/api/v1/tasks/{id}", get(show).delete(cancel))
        .route("/api/v1/tasks/{id}/events", get(events))
        .route("/api/v1/tasks/{id}/recording", get(recording))
        .route("/api/v1/tasks/{id}/overlay", get(overlay))
        .route("/api/v1/tasks/{id}/images/{side}", get(image))
        .merge(dashboard::routes())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(api.clone(), authorise))
        .layer(middleware::from_fn_with_state(
            api.limits.body_timeout,
            body_in_time,
        ))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .with_state(api)
}

/// Reads a request's body whole within `timeout`, so that a client that
/// sends its body slowly, or never, holds no handler: 408 when it is late,
/// 413 past `BODY_LIMIT`.
async fn body_in_time(
    State(timeout): State<std::time::Duration>,
    request: Request,
    next: middleware::Next,
) -> Response {
    if request.method() == axum::http::Method::GET {
        return next.run(request).await;
    }
    let (parts, body) = request.into_parts();
    match tokio::time::timeout(timeout, axum::body::to_bytes(body, BODY_LIMIT)).await {
        Ok(Ok(bytes)) => next.run(Request::from_parts(parts, bytes.into())).await,
        Ok(Err(_)) => ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("the request body is over {BODY_LIMIT} bytes, or was cut off"),
        )
        .into_response(),
        Err(_) => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "body_timeout",
            format!("the request body did not arrive within {timeout:?}"),
        )
        .into_response(),
    }
}

/// Binds `addr` and serves the API until the process ends; returns the bound
/// address at once (port 0 picks a free one) and the server's task.
pub async fn bind(
    api: Api,
    addr: &str,
) -> Result<(SocketAddr, tokio::task::JoinHandle<Result<()>>)> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding the HTTP API to {addr} (is the port free?)"))?;
    let local = listener.local_addr()?;
    let limits = api.limits;
    let app = router(api);
    let server = tokio::spawn(async move {
        let open = Arc::new(Semaphore::new(limits.connections.max(1)));
        loop {
            // A connection slot first: past the limit, clients wait in the
            // kernel's backlog rather than in this process.
            let slot = open.clone().acquire_owned().await.expect("never closed");
            let stream = match listener.accept().await {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of file descriptors, say: wait and go on serving.
                    tracing::warn!("accepting an HTTP connection: {e}");
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                    continue;
                }
            };
            let service = hyper_util::service::TowerToHyperService::new(app.clone());
            tokio::spawn(async move {
                let _slot = slot;
                let served = hyper::server::conn::http1::Builder::new()
                    .timer(hyper_util::rt::TokioTimer::new())
                    .header_read_timeout(limits.header_timeout)
                    .serve_connection(hyper_util::rt::TokioIo::new(stream), service)
                    .await;
                if let Err(e) = served {
                    tracing::debug!("an HTTP connection ended: {e}");
                }
            });
        }
    });
    Ok((local, server))
}
