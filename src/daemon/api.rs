//! HTTP routes. Control requests (every POST and PUT) need `Authorization: Bearer TOKEN`,
//! checked before the body is read; reads are public or need the token as the config's
//! `[access]` says. Errors are JSON `{"error": …, "field": …}` with a 4xx/5xx status.
//! docs/daemon.md lists the routes; `GET /api/openapi.json` describes them.

use std::convert::Infallible;
use std::path::{Component, Path};
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, FromRequest, Path as UrlPath, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::Serialize;
use serde_json::json;

use super::config::Access;
use super::jobs::{Daemon, JobError, NewSession, SessionView};
use crate::plan::CameraId;

/// Request bodies larger than this are refused with 413 (a paint file is the largest).
pub const MAX_BODY_BYTES: usize = 64 * 1024;

const DASHBOARD: &str = include_str!("dashboard.html");
const OPENAPI: &str = include_str!("openapi.json");

/// A JSON error response.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
    pub field: Option<String>,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            message: message.into(),
            field: None,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = match &self.field {
            Some(f) => json!({"error": self.message, "field": f}),
            None => json!({"error": self.message}),
        };
        (self.status, Json(body)).into_response()
    }
}

impl From<JobError> for ApiError {
    fn from(e: JobError) -> ApiError {
        let status = match &e {
            JobError::Busy(_) => StatusCode::CONFLICT,
            JobError::NoSession(_) | JobError::NoRun { .. } => StatusCode::NOT_FOUND,
            JobError::WrongState { .. } => StatusCode::CONFLICT,
            JobError::BadField { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            JobError::NotAvailable(_) => StatusCode::NOT_IMPLEMENTED,
            JobError::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            JobError::DiskFull { .. } => StatusCode::INSUFFICIENT_STORAGE,
            JobError::Locked(_) => StatusCode::CONFLICT,
            JobError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let field = match &e {
            JobError::BadField { field, .. } => Some(field.clone()),
            _ => None,
        };
        ApiError {
            status,
            message: e.to_string(),
            field,
        }
    }
}

/// A JSON body whose rejections (bad JSON, wrong fields, too large) become [`ApiError`]s
/// that say what was wrong and where.
pub struct JsonBody<T>(pub T);

impl<S, T> FromRequest<S> for JsonBody<T>
where
    Json<T>: FromRequest<S, Rejection = JsonRejection>,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(JsonBody(v)),
            Err(rejection) => {
                let text = rejection.body_text();
                // serde names the field: "unknown field `x`", "missing field `paint`", or
                // "invalid type … at line 1 column 12" after the path `resolution`.
                let field = text
                    .split('`')
                    .nth(1)
                    .filter(|_| text.contains("field `"))
                    .map(str::to_string)
                    .or_else(|| {
                        text.split(": ")
                            .nth(1)
                            .and_then(|t| t.split(':').next())
                            .map(str::to_string)
                    });
                Err(ApiError {
                    status: rejection.status(),
                    message: text,
                    field: field.filter(|f| !f.is_empty() && !f.contains(' ')),
                })
            }
        }
    }
}

/// Checks the bearer token before anything else of the request is read.
async fn require_token(State(d): State<Daemon>, req: Request, next: axum::middleware::Next) -> Response {
    match authorize(&d, req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

fn authorize(daemon: &Daemon, headers: &HeaderMap) -> Result<(), ApiError> {
    let expected = format!("Bearer {}", daemon.config().token);
    match headers.get(header::AUTHORIZATION) {
        Some(v) if constant_time_eq(v.as_bytes(), expected.as_bytes()) => Ok(()),
        Some(_) => Err(ApiError::new(StatusCode::UNAUTHORIZED, "wrong token")),
        None => Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "this request needs the header `Authorization: Bearer TOKEN` (the daemon's token; see docs/daemon.md)",
        )),
    }
}

/// Equality whose time depends only on the longer length, never on where the inputs
/// differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = u8::from(a.len() != b.len());
    for i in 0..a.len().max(b.len()) {
        diff |= a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0);
    }
    diff == 0
}

/// Session ids are lowercase letters, digits and dashes.
fn check_id(id: &str) -> Result<(), ApiError> {
    if id.is_empty()
        || id.len() > 100
        || !id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
    {
        return Err(ApiError {
            status: StatusCode::BAD_REQUEST,
            message: format!("{id:?} is not a session id (lowercase letters, digits and dashes)"),
            field: Some("id".into()),
        });
    }
    Ok(())
}

/// The routes, in three groups: always public, reads guarded as `[access]` says, and
/// control (token always, checked before the body).
pub fn router(daemon: Daemon) -> Router {
    let access = daemon.config().config.access.clone();
    let guard = |r: Router<Daemon>, access: Access| match access {
        Access::Public => r,
        Access::Token => r.route_layer(axum::middleware::from_fn_with_state(
            daemon.clone(),
            require_token,
        )),
    };
    let status = guard(
        Router::new()
            .route("/metrics", get(metrics))
            .route("/api/status", get(status))
            .route("/api/sessions", get(list_sessions))
            .route("/api/sessions/{id}", get(get_session))
            .route("/api/sessions/{id}/events", get(session_events))
            .route("/api/calibration", get(calibration))
            .route("/api/paints", get(list_paints)),
        access.status,
    );
    let artifacts = guard(
        Router::new().route("/api/sessions/{id}/artifacts/{*path}", get(artifact)),
        access.artifacts,
    );
    let control = guard(
        Router::new()
            .route("/api/sessions", post(start_session))
            .route("/api/sessions/{id}/pause", post(pause_session))
            .route("/api/sessions/{id}/resume", post(resume_session))
            .route("/api/sessions/{id}/abort", post(abort_session))
            .route("/api/sessions/{id}/stages/{stage}/run", post(rerun_stage))
            .route("/api/paints/{name}", put(put_paint))
            .route("/api/calibration/{kind}", post(start_calibration))
            .route("/api/calibration/{kind}/{id}/placed", post(placement_confirmed))
            .route("/api/calibration/{kind}/{id}/abort", post(abort_calibration)),
        Access::Token,
    );
    Router::new()
        .route("/", get(dashboard))
        .route("/livez", get(|| async { "ok" }))
        .route("/readyz", get(readyz))
        .route("/api/openapi.json", get(openapi))
        .merge(status)
        .merge(artifacts)
        .merge(control)
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such route; see /api/openapi.json") })
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(
            daemon.clone(),
            count_requests,
        ))
        .with_state(daemon)
}

/// Runs blocking work (file system, fsync) off the async runtime's workers.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, JobError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("request task failed: {e}"),
            )
        })?
        .map_err(ApiError::from)
}

async fn count_requests(State(d): State<Daemon>, req: Request, next: axum::middleware::Next) -> Response {
    d.metrics().http_requests.fetch_add(1, Ordering::Relaxed);
    next.run(req).await
}

async fn dashboard() -> Html<&'static str> {
    Html(DASHBOARD)
}

async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI)
}

async fn readyz(State(d): State<Daemon>) -> impl IntoResponse {
    if d.config().data_dir.is_dir() {
        (StatusCode::OK, "ready")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "data directory missing")
    }
}

#[derive(Serialize)]
struct CameraStatusView {
    camera: String,
    index: u16,
    serial: String,
    theta_deg: f64,
    phi_deg: f64,
    healthy: bool,
    retries: usize,
    last_error: Option<String>,
}

async fn status(State(d): State<Daemon>) -> Json<serde_json::Value> {
    let rig = &d.config().rig;
    let live = d
        .sessions()
        .into_iter()
        .find(|s| s.active)
        .and_then(|s| s.progress);
    let cameras: Vec<CameraStatusView> = rig
        .cameras
        .iter()
        .map(|c| {
            let (t, p) = c.theta_phi_deg();
            let h = live.as_ref().and_then(|p| p.cameras.get(usize::from(c.id)));
            CameraStatusView {
                camera: CameraId(c.id).to_string(),
                index: c.id,
                serial: c.usb.serial.clone(),
                theta_deg: t,
                phi_deg: p,
                healthy: h.is_none_or(|h| h.healthy),
                retries: h.map_or(0, |h| h.retries),
                last_error: h.and_then(|h| h.last_error.clone()),
            }
        })
        .collect();
    Json(json!({
        "daemon": {
            "version": env!("CARGO_PKG_VERSION"),
            "uptime_seconds": d.uptime_seconds(),
            "listen": d.config().listen.to_string(),
            "data_dir": d.config().data_dir.display().to_string(),
        },
        "backend": d.config().config.backend,
        "rig": {"name": rig.name, "cameras": rig.cameras.len(), "loops": rig.loops.len()},
        "busy": d.busy(),
        "cameras": cameras,
    }))
}

async fn list_sessions(State(d): State<Daemon>) -> Json<serde_json::Value> {
    Json(json!({ "sessions": d.sessions() }))
}

async fn start_session(
    State(d): State<Daemon>,
    JsonBody(req): JsonBody<NewSession>,
) -> Result<impl IntoResponse, ApiError> {
    let view = blocking(move || d.start_session(req)).await?;
    Ok((StatusCode::CREATED, Json(view)))
}

async fn list_paints(State(d): State<Daemon>) -> Result<Json<serde_json::Value>, ApiError> {
    let library = blocking(move || d.library_paints()).await?;
    Ok(Json(
        json!({ "presets": crate::model::Paint::PRESETS, "library": library }),
    ))
}

/// `PUT /api/paints/{name}`: stores a paint file (TOML, at most [`MAX_BODY_BYTES`]) in the
/// daemon's paint library, for sessions to name.
async fn put_paint(
    State(d): State<Daemon>,
    UrlPath(name): UrlPath<String>,
    body: axum::body::Bytes,
) -> Result<impl IntoResponse, ApiError> {
    let text = String::from_utf8(body.to_vec()).map_err(|_| ApiError {
        status: StatusCode::UNPROCESSABLE_ENTITY,
        message: "the paint file is not UTF-8 text".into(),
        field: Some("body".into()),
    })?;
    let (created, entry) = blocking(move || d.store_paint(&name, &text)).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(entry)))
}

async fn get_session(
    State(d): State<Daemon>,
    UrlPath(id): UrlPath<String>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(d.session(&id)?))
}

async fn pause_session(
    State(d): State<Daemon>,
    UrlPath(id): UrlPath<String>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(d.control_session(&id, true)?))
}

async fn abort_session(
    State(d): State<Daemon>,
    UrlPath(id): UrlPath<String>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(d.control_session(&id, false)?))
}

async fn resume_session(
    State(d): State<Daemon>,
    UrlPath(id): UrlPath<String>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(blocking(move || d.resume_session(&id)).await?))
}

async fn rerun_stage(
    State(d): State<Daemon>,
    UrlPath((id, stage)): UrlPath<(String, String)>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(d.rerun_stage(&id, &stage)?))
}

/// Server-sent events of a session's view (`event: session`): the current one at once,
/// then every change. When the session is complete and its pipeline has run, the stream
/// sends `event: end` and ends; it also ends when the daemon shuts down.
async fn session_events(
    State(d): State<Daemon>,
    UrlPath(id): UrlPath<String>,
) -> Result<Sse<impl futures::Stream<Item = Result<Event, Infallible>>>, ApiError> {
    check_id(&id)?;
    let rx = d.watch_session(&id)?;
    let stop = d.shutdown_signal();
    let view_event = |view: &SessionView| {
        Event::default()
            .event("session")
            .json_data(view)
            .unwrap_or_else(|_| Event::default().event("error").data("unserialisable state"))
    };
    #[derive(Clone, Copy, PartialEq)]
    enum Phase {
        First,
        Watching,
        Finished,
        Closed,
    }
    let stream = futures::stream::unfold(
        (rx, stop, Phase::First),
        move |(mut rx, mut stop, phase)| async move {
            match phase {
                Phase::Closed => return None,
                Phase::Finished => {
                    return Some((
                        Ok(Event::default().event("end").data("complete")),
                        (rx, stop, Phase::Closed),
                    ));
                }
                Phase::First | Phase::Watching => {}
            }
            if *stop.borrow() {
                return None;
            }
            if phase == Phase::Watching {
                tokio::select! {
                    changed = rx.changed() => changed.ok()?,
                    _ = stop.wait_for(|s| *s) => return None,
                }
            }
            let view = rx.borrow_and_update().clone();
            let finished =
                view.status == crate::capture::SessionStatus::Complete && !view.active && !view.processing;
            let next = if finished {
                Phase::Finished
            } else {
                Phase::Watching
            };
            Some((Ok(view_event(&view)), (rx, stop, next)))
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))))
}

/// `GET /api/sessions/{id}/artifacts/{path}`: a regular file of the session directory,
/// streamed. The path may not leave the directory, and no symbolic link is followed on
/// the way ([`open_beneath`]).
async fn artifact(
    State(d): State<Daemon>,
    UrlPath((id, path)): UrlPath<(String, String)>,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    let rel = Path::new(&path);
    let safe = !path.contains('\\')
        && !path.contains('\0')
        && rel.components().all(|c| matches!(c, Component::Normal(_)))
        && rel.components().count() > 0;
    if !safe {
        return Err(ApiError {
            status: StatusCode::BAD_REQUEST,
            message: format!("{path:?} is not a path inside the session"),
            field: Some("path".into()),
        });
    }
    let dir = d.session_dir(&id)?;
    let rel_owned = rel.to_path_buf();
    let opened = tokio::task::spawn_blocking(move || open_beneath(&dir, &rel_owned))
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("request task failed: {e}"),
            )
        })?;
    let (file, len) = opened.map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            ApiError::new(StatusCode::NOT_FOUND, format!("session {id} has no {path}"))
        }
        _ => ApiError::new(
            StatusCode::NOT_FOUND,
            format!("session {id}: {path} is not a regular file in the session"),
        ),
    })?;
    let mime = match rel.extension().and_then(|e| e.to_str()) {
        Some("png") => "image/png",
        Some("jpg") | Some("jpeg") => "image/jpeg",
        Some("json") => "application/json",
        Some("exr") => "image/x-exr",
        Some("toml") | Some("log") | Some("txt") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    };
    let chunks = futures::stream::try_unfold(tokio::fs::File::from_std(file), |mut f| async move {
        use tokio::io::AsyncReadExt;
        let mut buf = vec![0u8; 64 * 1024];
        let n = f.read(&mut buf).await?;
        if n == 0 {
            return Ok::<_, std::io::Error>(None);
        }
        buf.truncate(n);
        Ok(Some((axum::body::Bytes::from(buf), f)))
    });
    Ok((
        [
            (header::CONTENT_TYPE, mime.to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
        ],
        axum::body::Body::from_stream(chunks),
    )
        .into_response())
}

/// Opens `rel` (normal components only) below `dir` for reading, one component at a time
/// with `openat(O_NOFOLLOW)`, so no symbolic link is followed, even one swapped in while
/// the path is walked; the last component must be a regular file (a FIFO or device is
/// refused without blocking: `O_NONBLOCK`). Returns the file and its length.
pub fn open_beneath(dir: &Path, rel: &Path) -> std::io::Result<(std::fs::File, u64)> {
    use std::ffi::CString;
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
    use std::os::unix::ffi::OsStrExt;
    let cstr = |s: &std::ffi::OsStr| {
        CString::new(s.as_bytes()).map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))
    };
    let open_at = |at: libc::c_int, name: &CString, flags: libc::c_int| -> std::io::Result<OwnedFd> {
        // SAFETY: `name` is a NUL-terminated string; the returned fd is owned here.
        let fd = unsafe { libc::openat(at, name.as_ptr(), flags | libc::O_NOFOLLOW | libc::O_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: `fd` is a fresh descriptor nobody else owns.
        Ok(unsafe { OwnedFd::from_raw_fd(fd) })
    };
    let mut at = open_at(
        libc::AT_FDCWD,
        &cstr(dir.as_os_str())?,
        libc::O_RDONLY | libc::O_DIRECTORY,
    )?;
    let parts: Vec<&std::ffi::OsStr> = rel
        .components()
        .map(|c| match c {
            Component::Normal(n) => Ok(n),
            _ => Err(std::io::Error::from(std::io::ErrorKind::InvalidInput)),
        })
        .collect::<std::io::Result<_>>()?;
    let (last, dirs) = parts
        .split_last()
        .ok_or_else(|| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    for d in dirs {
        at = open_at(at.as_raw_fd(), &cstr(d)?, libc::O_RDONLY | libc::O_DIRECTORY)?;
    }
    let fd = open_at(at.as_raw_fd(), &cstr(last)?, libc::O_RDONLY | libc::O_NONBLOCK)?;
    let file = std::fs::File::from(fd);
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(std::io::Error::from(std::io::ErrorKind::InvalidInput));
    }
    Ok((file, meta.len()))
}

async fn calibration(State(d): State<Daemon>) -> Json<serde_json::Value> {
    let runs = d.calibration_runs();
    let in_force: serde_json::Map<String, serde_json::Value> = super::jobs::CalibrationKind::ALL
        .into_iter()
        .map(|kind| {
            let run = runs
                .iter()
                .find(|r| r.kind == kind && r.state == super::jobs::StageState::Done);
            (kind.to_string(), json!(run))
        })
        .collect();
    Json(json!({ "in_force": in_force, "history": runs, "busy": d.busy() }))
}

async fn start_calibration(
    State(d): State<Daemon>,
    UrlPath(kind): UrlPath<String>,
) -> Result<impl IntoResponse, ApiError> {
    Ok((StatusCode::ACCEPTED, Json(d.start_calibration(kind.parse()?)?)))
}

/// The body of `POST /api/calibration/geometric/{id}/placed`, optional: the placement the
/// operator set up, checked against the one the run waits for.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Placed {
    #[serde(default)]
    placement: Option<usize>,
}

async fn placement_confirmed(
    State(d): State<Daemon>,
    UrlPath((kind, id)): UrlPath<(String, String)>,
    body: axum::body::Bytes,
) -> Result<impl IntoResponse, ApiError> {
    if kind.parse::<super::jobs::CalibrationKind>()? != super::jobs::CalibrationKind::Geometric {
        return Err(ApiError {
            status: StatusCode::NOT_FOUND,
            message: format!("{kind:?}: only geometric runs have board placements"),
            field: Some("kind".into()),
        });
    }
    check_id(&id)?;
    let placed: Placed = if body.iter().all(u8::is_ascii_whitespace) {
        Placed::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            message: format!("body: {e}"),
            field: Some("placement".into()),
        })?
    };
    Ok(Json(d.confirm_placement(&id, placed.placement)?))
}

async fn abort_calibration(
    State(d): State<Daemon>,
    UrlPath((kind, id)): UrlPath<(String, String)>,
) -> Result<impl IntoResponse, ApiError> {
    check_id(&id)?;
    Ok(Json(d.abort_calibration(kind.parse()?, &id)?))
}

async fn metrics(State(d): State<Daemon>) -> impl IntoResponse {
    use std::fmt::Write;
    let m = d.metrics();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# HELP paintdome_frames_captured_total Frames captured and journaled."
    );
    let _ = writeln!(s, "# TYPE paintdome_frames_captured_total counter");
    let _ = writeln!(
        s,
        "paintdome_frames_captured_total {}",
        m.frames_captured.load(Ordering::Relaxed)
    );
    let errors = super::jobs::lock(&m.camera_errors).clone();
    let _ = writeln!(
        s,
        "# HELP paintdome_retries_total Failed camera operations that were retried."
    );
    let _ = writeln!(s, "# TYPE paintdome_retries_total counter");
    let _ = writeln!(s, "paintdome_retries_total {}", errors.values().sum::<u64>());
    let _ = writeln!(
        s,
        "# HELP paintdome_camera_errors_total Failed operations per camera."
    );
    let _ = writeln!(s, "# TYPE paintdome_camera_errors_total counter");
    for (c, n) in &errors {
        let _ = writeln!(
            s,
            "paintdome_camera_errors_total{{camera=\"{}\"}} {n}",
            CameraId(*c)
        );
    }
    let _ = writeln!(
        s,
        "# HELP paintdome_stage_duration_seconds Duration of the last run of each stage."
    );
    let _ = writeln!(s, "# TYPE paintdome_stage_duration_seconds gauge");
    for (stage, secs) in super::jobs::lock(&m.stage_seconds).iter() {
        let _ = writeln!(s, "paintdome_stage_duration_seconds{{stage=\"{stage}\"}} {secs}");
    }
    let _ = writeln!(s, "# HELP paintdome_http_requests_total HTTP requests served.");
    let _ = writeln!(s, "# TYPE paintdome_http_requests_total counter");
    let _ = writeln!(
        s,
        "paintdome_http_requests_total {}",
        m.http_requests.load(Ordering::Relaxed)
    );
    let _ = writeln!(
        s,
        "# HELP paintdome_busy Whether a hardware job occupies the dome."
    );
    let _ = writeln!(s, "# TYPE paintdome_busy gauge");
    let _ = writeln!(s, "paintdome_busy {}", u8::from(d.busy().is_some()));
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every route of [`router`] is in the OpenAPI description, and nothing else is.
    #[test]
    fn openapi_describes_every_route() {
        let routes = [
            "/",
            "/livez",
            "/readyz",
            "/metrics",
            "/api/openapi.json",
            "/api/status",
            "/api/sessions",
            "/api/sessions/{id}",
            "/api/sessions/{id}/pause",
            "/api/sessions/{id}/resume",
            "/api/sessions/{id}/abort",
            "/api/sessions/{id}/stages/{stage}/run",
            "/api/sessions/{id}/events",
            "/api/sessions/{id}/artifacts/{path}",
            "/api/calibration",
            "/api/paints",
            "/api/paints/{name}",
            "/api/calibration/{kind}",
            "/api/calibration/{kind}/{id}/placed",
            "/api/calibration/{kind}/{id}/abort",
        ];
        let spec: serde_json::Value = serde_json::from_str(OPENAPI).unwrap();
        let paths = spec["paths"].as_object().unwrap();
        for r in routes {
            assert!(paths.contains_key(r), "{r} is not described");
        }
        assert_eq!(paths.len(), routes.len());
        let source = include_str!("api.rs");
        for r in routes {
            let route = r.replace("{path}", "{*path}");
            assert!(
                source.contains(&format!(".route(\"{route}\"")),
                "{r} is described but not routed"
            );
        }
    }
}
