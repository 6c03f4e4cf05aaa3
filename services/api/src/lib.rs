//! The HTTP API (contract, "HTTP API"): start, list, inspect and cancel servo
//! tasks. Every task runs on the services reachable over Zenoh; this crate
//! only launches it and keeps its live result.
//!
//! Errors are a 4xx with `{"error": {"code", "message"}}`; no bad request is
//! ever answered with a 500.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};
use vservo_bus::zenoh::Session;
use vservo_schemas::keys::{new_task_id, valid_task_id};
use vservo_schemas::messages::{Clock, Controller, Status, TaskResult, TaskSpec, TaskState};
use vservo_schemas::{Preset, Scenario, ScenarioError};

pub const NAME: &str = "api";
/// Request bodies above this are refused with 413.
pub const BODY_LIMIT: usize = 256 * 1024;

/// An error answer: status, a stable code and a sentence for people.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

impl ApiError {
    fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
        }
    }
    fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = json!({"error": {"code": self.code, "message": self.message}});
        (self.status, Json(body)).into_response()
    }
}

/// What `POST /api/v1/tasks` takes; every field optional.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TaskRequest {
    #[serde(default = "default_controller")]
    controller: Controller,
    /// `{"preset": "table1"}` or a full scenario object.
    #[serde(default)]
    scenario: Option<Value>,
    #[serde(default = "default_seed")]
    seed: u64,
    #[serde(default)]
    clock: Clock,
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

/// Every task this API started, newest last.
#[derive(Default)]
struct Tasks {
    order: Vec<String>,
    by_id: HashMap<String, TaskResult>,
}

#[derive(Clone)]
pub struct Api {
    session: Session,
    tasks: Arc<Mutex<Tasks>>,
    /// The services of this process, for `health`.
    local_services: Vec<String>,
    /// Every task is recorded to `<recordings>/<id>.mcap`.
    recordings: std::path::PathBuf,
}

impl Api {
    pub fn new(
        session: Session,
        local_services: Vec<String>,
        recordings: std::path::PathBuf,
    ) -> Self {
        Self {
            session,
            tasks: Arc::default(),
            local_services,
            recordings,
        }
    }

    fn update(&self, id: &str, f: impl FnOnce(&mut TaskResult)) {
        let mut tasks = self.tasks.lock().expect("task table");
        if let Some(r) = tasks.by_id.get_mut(id) {
            f(r);
        }
    }

    fn get(&self, id: &str) -> Option<TaskResult> {
        self.tasks
            .lock()
            .expect("task table")
            .by_id
            .get(id)
            .cloned()
    }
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
}

async fn health(State(api): State<Api>) -> Json<Value> {
    let tasks = api.tasks.lock().expect("task table").order.len();
    Json(json!({
        "status": "ok",
        "version": env!("CARGO_PKG_VERSION"),
        "services": api.local_services,
        "tasks": tasks,
    }))
}

async fn create(
    State(api): State<Api>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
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
    if let Some(ct) = headers.get(header::CONTENT_TYPE)
        && !ct
            .to_str()
            .is_ok_and(|c| c.trim_start().starts_with("application/json"))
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
            "the body must be a JSON object: {\"controller\", \"scenario\", \"seed\", \"clock\"}",
        ));
    }
    let request: TaskRequest = serde_path_to_error::deserialize(value)
        .map_err(|e| ApiError::bad_request(format!("`{}`: {}", e.path(), e.inner())))?;
    let id = new_task_id();
    let mut services = vservo_supervisor::TASK_SERVICES.map(String::from).to_vec();
    services.push("record".into());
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
    };
    let result = queued(&spec);
    {
        let mut tasks = api.tasks.lock().expect("task table");
        tasks.order.push(spec.id.clone());
        tasks.by_id.insert(spec.id.clone(), result.clone());
    }
    let runner = api.clone();
    tokio::spawn(async move {
        let id = spec.id.clone();
        let outcome = vservo_supervisor::follow(&runner.session, &spec, |s| {
            runner.update(&id, |r| live(r, s));
        })
        .await;
        runner.update(&id, |r| match outcome {
            Ok(result) => *r = result,
            Err(e) => {
                r.state = TaskState::Failed;
                r.error = Some(format!("{e:#}"));
            }
        });
    });
    let location = format!("/api/v1/tasks/{}", result.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(result),
    )
        .into_response())
}

async fn list(State(api): State<Api>) -> Json<Vec<TaskResult>> {
    let tasks = api.tasks.lock().expect("task table");
    Json(
        tasks
            .order
            .iter()
            .rev()
            .filter_map(|id| tasks.by_id.get(id).cloned())
            .collect(),
    )
}

fn known(api: &Api, id: &str) -> Result<TaskResult, ApiError> {
    if !valid_task_id(id) {
        return Err(ApiError::bad_request(
            "a task id is 1 to 64 letters, digits, '_' or '-'",
        ));
    }
    api.get(id).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no task `{id}`; GET /api/v1/tasks lists them"),
        )
    })
}

async fn show(
    State(api): State<Api>,
    Path(id): Path<String>,
) -> Result<Json<TaskResult>, ApiError> {
    known(&api, &id).map(Json)
}

async fn cancel(
    State(api): State<Api>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<TaskResult>), ApiError> {
    let r = known(&api, &id)?;
    if r.state.is_final() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "already_ended",
            format!("task `{id}` has already ended ({:?})", r.state),
        ));
    }
    vservo_supervisor::cancel(&api.session, &id, NAME)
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

async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such endpoint; the API is under /api/v1 (see GET /api/v1/health)",
    )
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
        .route("/api/v1/tasks", get(list).post(create))
        .route("/api/v1/tasks/{id}", get(show).delete(cancel))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .with_state(api)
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
    let server = tokio::spawn(async move {
        axum::serve(listener, router(api))
            .await
            .context("the HTTP server stopped")
    });
    Ok((local, server))
}
