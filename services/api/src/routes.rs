//! The routes: tasks, their events, recordings, images and overlays, and
//! the router that serves them.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{Context, Result};
use axum::body::{Body, Bytes};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, FromRequestParts, Path, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, broadcast, mpsc};
use utoipa::{IntoParams, ToSchema};
use vservo_schemas::config::{ControlConfig, FilterConfig};
use vservo_schemas::keys::{new_task_id, valid_task_id};
use vservo_schemas::messages::{Service, TaskResult, TaskSpec, TaskState};
use vservo_schemas::scenario::CameraSide;

use crate::view::{Overlay, View};

use crate::*;
use crate::{auth::*, openapi::*, request::*, state::*};

#[derive(Serialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub(crate) status: String,
    pub(crate) version: String,
    /// The services of this process.
    pub(crate) services: Vec<Service>,
    /// Tasks this API has started.
    pub(crate) tasks: usize,
    /// Tasks queued or running.
    pub(crate) active: usize,
    pub(crate) max_running: usize,
    pub(crate) max_queued: usize,
}

/// The API is up.
#[utoipa::path(get, path = "/api/v1/health", responses((status = 200, body = Health)))]
pub(crate) async fn health(State(api): State<Api>) -> Json<Health> {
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
pub(crate) async fn create(
    State(api): State<Api>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let value = read_body(body, &headers)?;
    let request: TaskRequest = serde_path_to_error::deserialize(value)
        .map_err(|e| ApiError::bad_request(format!("`{}`: {}", e.path(), e.inner())))?;
    let control: ControlConfig = setting("control", request.control.as_ref())?;
    let filter: FilterConfig = setting("filter", request.filter.as_ref())?;
    let scenario = scenario_of(request.scenario)?;
    let (calibration, model) = calibration_of(request.calibration.as_ref(), &scenario)?;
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
        scenario,
        seed: request.seed,
        clock: request.clock,
        services,
        worker: None,
        control,
        filter,
        calibration: Some(calibration),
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
                view: Some(View::new(&model)),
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

/// A page of `GET /api/v1/tasks`.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub(crate) struct Page {
    /// At most this many tasks (1 to 1000); without it, every task.
    #[param(minimum = 1, maximum = 1000)]
    pub(crate) limit: Option<usize>,
    /// Only tasks older than this one (the last id of the page before).
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub(crate) before: Option<String>,
}

/// Every task, newest first; `limit` and `before` page through them, and a
/// `Link` header (`rel="next"`) names the next page while there is one.
#[utoipa::path(get, path = "/api/v1/tasks", params(Page), responses(
    (status = 200, body = Vec<TaskResult>),
    (status = 400, body = ErrorBody, description = "a bad `limit` or `before`"),
    (status = 404, body = ErrorBody, description = "`before` names no task"),
))]

pub(crate) async fn list(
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
pub(crate) struct TaskPath {
    /// The task's id, as `POST /api/v1/tasks` gave it.
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub(crate) id: String,
}

/// Path parameters whose rejection is the contract's error body.
pub(crate) struct Checked<T>(T);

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
pub(crate) struct ImagePath {
    #[param(pattern = r"^[A-Za-z0-9_-]{1,64}$")]
    pub(crate) id: String,
    /// `left` or `right`.
    #[param(value_type = Side)]
    pub(crate) side: String,
}

#[derive(ToSchema)]
#[schema(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

pub(crate) fn known(api: &Api, id: &str) -> Result<TaskResult, ApiError> {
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
pub(crate) async fn show(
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
pub(crate) async fn cancel(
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
    pub(crate) event: &'static str,
    /// JSON: a `Status`, or the `TaskResult` for `result`.
    pub(crate) data: String,
}

impl From<StreamEvent> for Event {
    fn from(e: StreamEvent) -> Event {
        Event::default().event(e.event).data(e.data)
    }
}

pub(crate) fn json_event(event: &'static str, value: &impl Serialize) -> Event {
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
pub(crate) async fn events(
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
pub(crate) async fn recording(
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
pub(crate) async fn finished_mcap(file: &mut tokio::fs::File, len: u64) -> bool {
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

pub(crate) fn view_of(api: &Api, id: &str) -> Result<View, ApiError> {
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
pub(crate) async fn overlay(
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
pub(crate) async fn image(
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

pub(crate) async fn not_found() -> ApiError {
    ApiError::not_found("no such endpoint; the API is under /api/v1 (see GET /api/v1/openapi.json)")
}

pub(crate) async fn method_not_allowed() -> ApiError {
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
pub(crate) async fn body_in_time(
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
