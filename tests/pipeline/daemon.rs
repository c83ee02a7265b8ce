//! The daemon against a live server on loopback, over real HTTP: sessions with SSE,
//! pause/resume/abort, restart mid-session, one hardware job at a time, tokens, and bad
//! requests.

use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::StreamExt;
use paintdome::daemon::{Daemon, DaemonConfig};
use serde_json::{Value, json};

pub(crate) const TOKEN: &str = "test-token-123";

pub(crate) fn config_text(data_dir: &Path, resolution: [u32; 2]) -> String {
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml");
    format!(
        "listen = \"127.0.0.1:0\"\ntoken = \"{TOKEN}\"\ndata_dir = \"{}\"\nrig = \"{}\"\n# The processing stages are tested on their own; here the pipeline only verifies.\nstages = [\"verify\"]\n\n[backend]\nkind = \"sim\"\nresolution = [{}, {}]\nsupersample = 1\nseed = 3\n",
        data_dir.display(),
        rig.display(),
        resolution[0],
        resolution[1]
    )
}

pub(crate) struct Live {
    pub(crate) base: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
    pub(crate) http: reqwest::Client,
}

impl Live {
    pub(crate) async fn start(dir: &Path, resolution: [u32; 2]) -> Live {
        Live::start_with(dir, &config_text(&dir.join("data"), resolution)).await
    }

    /// A daemon over the config `text`.
    pub(crate) async fn start_with(dir: &Path, text: &str) -> Live {
        let path = dir.join("paintdome.toml");
        std::fs::write(&path, text).unwrap();
        let loaded = DaemonConfig::load(&path).unwrap();
        let listener = tokio::net::TcpListener::bind(loaded.listen).await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let daemon = Daemon::new(loaded).unwrap();
        let task = tokio::spawn(async move {
            paintdome::daemon::serve(daemon, listener, async {
                let _ = rx.await;
            })
            .await
            .unwrap();
        });
        Live {
            base,
            stop: Some(tx),
            task,
            http: reqwest::Client::new(),
        }
    }

    /// Graceful shutdown: running sessions pause; waits until the server is gone.
    pub(crate) async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(180), self.task)
            .await
            .unwrap()
            .unwrap();
    }

    /// GET with the token, as an operator reads.
    pub(crate) async fn get(&self, path: &str) -> (u16, Value) {
        self.get_as(path, Some(TOKEN)).await
    }

    /// GET with `token`, or with none.
    pub(crate) async fn get_as(&self, path: &str, token: Option<&str>) -> (u16, Value) {
        let mut req = self.http.get(format!("{}{path}", self.base));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    pub(crate) async fn post(&self, path: &str, body: Option<&str>, token: Option<&str>) -> (u16, Value) {
        let mut req = self
            .http
            .post(format!("{}{path}", self.base))
            .header("content-type", "application/json");
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let r = req.body(body.unwrap_or("{}").to_string()).send().await.unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    /// Asks for a session of `paint` with the token; the status and reply.
    pub(crate) async fn request_session(&self, paint: &str) -> (u16, Value) {
        let body = serde_json::json!({ "paint": paint }).to_string();
        self.post("/api/sessions", Some(&body), Some(TOKEN)).await
    }

    pub(crate) async fn start_session(&self, body: &str) -> String {
        let (status, v) = self.post("/api/sessions", Some(body), Some(TOKEN)).await;
        assert_eq!(status, 201, "{v}");
        v["id"].as_str().unwrap().to_string()
    }

    /// Polls a session until `pred` holds.
    pub(crate) async fn wait_for(&self, id: &str, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(400);
        loop {
            let (status, v) = self.get(&format!("/api/sessions/{id}")).await;
            assert_eq!(status, 200, "{v}");
            if pred(&v) {
                return v;
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "timed out waiting for {what}: {v}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

pub(crate) fn frames_done(v: &Value) -> u64 {
    v["frames_done"].as_u64().unwrap()
}

/// An open event stream of a session, read event by event.
pub(crate) struct Events {
    stream: std::pin::Pin<Box<dyn futures::Stream<Item = reqwest::Result<axum::body::Bytes>> + Send>>,
    buf: String,
}

impl Events {
    pub(crate) async fn open(live: &Live, id: &str) -> Events {
        let r = live
            .http
            .get(format!("{}/api/sessions/{id}/events", live.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/event-stream")
        );
        Events {
            stream: Box::pin(r.bytes_stream()),
            buf: String::new(),
        }
    }

    /// The next event's name and data; `None` when the server ended the stream.
    pub(crate) async fn next(&mut self) -> Option<(String, String)> {
        loop {
            if let Some(end) = self.buf.find("\n\n") {
                let event: String = self.buf[..end].to_string();
                self.buf.drain(..end + 2);
                let name = event
                    .lines()
                    .find_map(|l| l.strip_prefix("event: "))
                    .unwrap_or("")
                    .to_string();
                let data: String = event.lines().filter_map(|l| l.strip_prefix("data: ")).collect();
                if name.is_empty() {
                    continue; // keep-alive comment
                }
                return Some((name, data));
            }
            match self.stream.next().await {
                Some(chunk) => self.buf.push_str(&String::from_utf8_lossy(&chunk.ok()?)),
                None => return None,
            }
        }
    }

    /// Reads until the server ends the stream, at most `limit`; the last session view.
    pub(crate) async fn until_end(&mut self, limit: Duration) -> Value {
        let mut last = Value::Null;
        tokio::time::timeout(limit, async {
            while let Some((name, data)) = self.next().await {
                if name == "session" {
                    last = serde_json::from_str(&data).unwrap();
                }
            }
        })
        .await
        .expect("the server ends the event stream");
        last
    }
}

/// Reads server-sent events until one satisfies `pred`; returns it.
pub(crate) async fn sse_until(live: &Live, id: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let mut events = Events::open(live, id).await;
    tokio::time::timeout(Duration::from_secs(180), async {
        loop {
            let (name, data) = events.next().await.expect("the event stream ended");
            if name == "session" {
                let v: Value = serde_json::from_str(&data).unwrap();
                if pred(&v) {
                    return v;
                }
            }
        }
    })
    .await
    .expect("SSE timed out")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_lifecycle_with_sse_pause_resume_abort_and_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [48, 36]).await;
    let (s, status) = live.get("/api/status").await;
    assert_eq!(s, 200);
    assert_eq!(status["cameras"].as_array().unwrap().len(), 13);
    assert_eq!(status["rig"]["name"], "mini-dome");

    // The paint alone starts a measurement.
    let id = live.start_session(r#"{"paint": "silver-metallic"}"#).await;
    // SSE carries progress: loop, flash, frames, rate, ETA, retries, camera health.
    let ev = sse_until(&live, &id, |v| frames_done(v) >= 26).await;
    let p = &ev["progress"];
    assert_eq!(p["frames_total"], 676);
    for key in [
        "exposure_loop",
        "flash",
        "frames_per_second",
        "eta_seconds",
        "retries",
        "cameras",
    ] {
        assert!(!p[key].is_null(), "progress lacks {key}: {p}");
    }
    assert_eq!(p["cameras"].as_array().unwrap().len(), 13);

    // Pause takes effect after the current shot; frames stop advancing.
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/pause"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    let paused = live.wait_for(&id, "pause", |v| v["status"] == "paused").await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    let (_, still) = live.get(&format!("/api/sessions/{id}")).await;
    assert_eq!(frames_done(&still), frames_done(&paused));

    // A second hardware job is refused while the session holds the dome.
    let (s, v) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 409, "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("busy with capture session"),
        "{v}"
    );
    let (s, v) = live
        .post(
            "/api/sessions",
            Some(r#"{"paint": "specular-blue"}"#),
            Some(TOKEN),
        )
        .await;
    assert_eq!(s, 409, "{v}");

    // Resume, then abort: stops within a shot, resumable.
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    live.wait_for(&id, "progress after resume", |v| {
        frames_done(v) > frames_done(&paused)
    })
    .await;
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/abort"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    let aborted = live
        .wait_for(&id, "abort", |v| v["status"] == "aborted" && v["active"] == false)
        .await;
    assert_eq!(aborted["resumable"], true);

    // Resume again, and restart the daemon mid-session.
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    live.wait_for(&id, "running", |v| {
        v["active"] == true && frames_done(v) > frames_done(&aborted)
    })
    .await;
    live.stop().await;
    let manifest =
        std::fs::read_to_string(tmp.path().join("data/sessions").join(&id).join("session.toml")).unwrap();
    assert!(
        manifest.contains("status = \"paused\""),
        "shutdown pauses the session cleanly"
    );

    let live = Live::start(tmp.path(), [48, 36]).await;
    let (_, list) = live.get("/api/sessions").await;
    let listed = &list["sessions"][0];
    assert_eq!(listed["id"], id.as_str());
    assert_eq!(
        listed["resumable"], true,
        "the restarted daemon offers to resume: {listed}"
    );
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    let done = live
        .wait_for(&id, "completion and the pipeline", |v| {
            v["status"] == "complete" && v["stages"][0]["state"] == "done" && v["processing"] == false
        })
        .await;
    assert_eq!(frames_done(&done), 676);
    assert!(
        done["stages"][0]["message"]
            .as_str()
            .unwrap()
            .contains("676 frames intact"),
        "{done}"
    );
    // Artifacts and metrics.
    let (s, m) = live
        .get(&format!("/api/sessions/{id}/artifacts/session.toml"))
        .await;
    assert_eq!(s, 200);
    assert!(m.as_str().unwrap().contains("status = \"complete\""));
    let r = live
        .http
        .get(format!(
            "{}/api/sessions/{id}/artifacts/frames/loop3/L012/C012.png",
            live.base
        ))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "image/png");
    let (_, metrics) = live.get("/metrics").await;
    let metrics = metrics.as_str().unwrap().to_string();
    assert!(
        metrics.contains("paintdome_frames_captured_total")
            && metrics.contains("paintdome_stage_duration_seconds{stage=\"verify\"}"),
        "{metrics}"
    );
    let (s, _) = live
        .post(
            &format!("/api/sessions/{id}/stages/verify/run"),
            None,
            Some(TOKEN),
        )
        .await;
    assert_eq!(s, 200);
    live.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_and_bad_requests() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    // Control without or with a wrong token: 401, with a JSON error.
    let (s, v) = live
        .post("/api/sessions", Some(r#"{"paint":"silver-metallic"}"#), None)
        .await;
    assert_eq!(s, 401);
    assert!(v["error"].as_str().unwrap().contains("Authorization: Bearer"));
    let (s, _) = live
        .post(
            "/api/sessions",
            Some(r#"{"paint":"silver-metallic"}"#),
            Some("wrong-token"),
        )
        .await;
    assert_eq!(s, 401);
    let (s, _) = live.post("/api/calibration/geometric", None, None).await;
    assert_eq!(s, 401);
    // Status is public by default.
    assert_eq!(live.get_as("/api/sessions", None).await.0, 200);
    assert_eq!(live.get_as("/livez", None).await.0, 200);
    assert_eq!(live.get_as("/readyz", None).await.0, 200);
    let (s, spec) = live.get_as("/api/openapi.json", None).await;
    assert_eq!(s, 200);
    assert!(spec["paths"]["/api/sessions/{id}/events"].is_object());

    // Bad JSON, unknown and missing fields, bad values: 4xx naming the field.
    let (s, v) = live
        .post("/api/sessions", Some("{\"paint\": "), Some(TOKEN))
        .await;
    assert_eq!(s, 400, "{v}");
    let (s, v) = live
        .post(
            "/api/sessions",
            Some(r#"{"paint":"silver-metallic","colour":"red"}"#),
            Some(TOKEN),
        )
        .await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "colour", "{v}");
    let (s, v) = live
        .post("/api/sessions", Some(r#"{"sample":"x"}"#), Some(TOKEN))
        .await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "paint", "{v}");
    let (s, v) = live
        .post("/api/sessions", Some(r#"{"paint":"no-such-paint"}"#), Some(TOKEN))
        .await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "paint");
    let (s, v) = live
        .post(
            "/api/sessions",
            Some(r#"{"paint":"silver-metallic","resolution":[0,5]}"#),
            Some(TOKEN),
        )
        .await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "resolution");
    // Oversized body.
    let big = format!(
        r#"{{"paint":"silver-metallic","sample":"{}"}}"#,
        "x".repeat(100_000)
    );
    let (s, _) = live.post("/api/sessions", Some(&big), Some(TOKEN)).await;
    assert_eq!(s, 413);
    // Bad ids, unknown sessions, path traversal.
    let (s, v) = live.get("/api/sessions/..%2F..%2Fetc").await;
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["field"], "id");
    assert_eq!(live.get("/api/sessions/no-such-session").await.0, 404);
    let (s, _) = live
        .post("/api/sessions/no-such-session/pause", None, Some(TOKEN))
        .await;
    assert_eq!(s, 404);
    let id = live
        .start_session(r#"{"paint":"specular-blue","sample":"panel 7"}"#)
        .await;
    // (A client may fold `%2E%2E` segments before sending: then the id is what is wrong.)
    for evil in [
        "%2E%2E/%2E%2E/paintdome.toml",
        "..%2F..%2Fpaintdome.toml",
        "%2Fetc%2Fpasswd",
        "frames%5C..%5C..%5Cx",
    ] {
        let (s, v) = live.get(&format!("/api/sessions/{id}/artifacts/{evil}")).await;
        assert_eq!(s, 400, "{evil}: {v}");
        assert!(v["field"] == "path" || v["field"] == "id", "{evil}: {v}");
    }
    let (_, v) = live
        .get(&format!("/api/sessions/{id}/artifacts/..%2F..%2Fpaintdome.toml"))
        .await;
    assert_eq!(
        v["field"], "path",
        "an encoded slash reaches the server as part of the path: {v}"
    );
    assert_eq!(
        live.get(&format!("/api/sessions/{id}/artifacts/nothing.png"))
            .await
            .0,
        404
    );
    // Unknown calibration kinds and routes.
    let (s, v) = live.post("/api/calibration/thermal", None, Some(TOKEN)).await;
    assert!(s == 422 || s == 409, "{s} {v}");
    assert_eq!(live.get("/api/nothing").await.0, 404);
    live.wait_for(&id, "completion", |v| v["status"] == "complete")
        .await;
    live.stop().await;
}

/// A finished geometric run: all 13 mini-rig cameras saw the flat placement and most tilted
/// ones, and are calibrated.
fn assert_every_camera_calibrated(done: &Value) {
    let results = done["result"].as_array().unwrap();
    assert_eq!(results.len(), 13, "{done}");
    for r in results {
        assert!(r["leds_found"].as_u64().unwrap() >= 4 * 121, "{r}");
        assert!(r["rms_px"].as_f64().unwrap() < 0.1, "{r}");
        assert_eq!(r["good"], true, "{r}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geometric_recalibration_runs_as_a_hardware_job() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [32, 24]).await;
    let (s, run) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 202, "{run}");
    // While it runs, a session is refused.
    let (s, v) = live.request_session("silver-metallic").await;
    assert!(s == 409 || s == 201, "{v}");
    let done = wait_for_calibration(&live).await;
    assert_eq!(done["state"], "done", "{done}");
    assert_every_camera_calibrated(&done);
    let file = done["message"].as_str().unwrap().rsplit("; ").next().unwrap();
    assert!(
        file.ends_with("geometric.toml") && Path::new(file).exists(),
        "{done}"
    );
    paintdome::calibration::CalibrationFile::load(Path::new(file)).expect("a valid calibration file");
    let (_, c) = live.get("/api/calibration").await;
    assert_eq!(c["in_force"]["geometric"]["id"], done["id"], "{c}");
    assert_eq!(c["in_force"]["radiometric"], Value::Null, "{c}");
    // A new session records the calibration in force and keeps a copy for its stages.
    let (s, v) = live.request_session("silver-metallic").await;
    assert_eq!(s, 201, "{v}");
    let session_dir = tmp.path().join("data/sessions").join(v["id"].as_str().unwrap());
    let copy = std::fs::read(session_dir.join("calibration/geometric.toml")).unwrap();
    assert_eq!(copy, std::fs::read(file).unwrap());
    let manifest = std::fs::read_to_string(session_dir.join("session.toml")).unwrap();
    assert!(
        manifest.contains(&format!("geometric {}", done["id"].as_str().unwrap())),
        "{manifest}"
    );
    // Let the short session finish before shutting down.
    let id = v["id"].as_str().unwrap().to_string();
    live.wait_for(&id, "completion", |v| {
        v["status"] == "complete" && v["active"] == false
    })
    .await;
    live.stop().await;
}

/// Polls `/api/calibration` until the newest run has ended; returns it. The deadline
/// only guards against a hang: the radiometric run takes about 2 min alone on 2 cores,
/// and the test binary runs other heavy tests beside it.
async fn wait_for_calibration(live: &Live) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(900);
    loop {
        let (_, c) = live.get("/api/calibration").await;
        let r = &c["history"][0];
        if r["state"] == "done" || r["state"] == "failed" {
            return r.clone();
        }
        assert!(tokio::time::Instant::now() < deadline, "{c}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Radiometric recalibration: a calibration capture through the dome, the response
/// curves learnt from its standards, in force for the next session, whose HDR stage uses
/// it instead of learning its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn radiometric_recalibration_captures_calibrates_and_is_used_by_sessions() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [128, 96]).await;
    let (s, run) = live.post("/api/calibration/radiometric", None, None).await;
    assert_eq!(s, 401, "control requests need the token: {run}");
    let (s, run) = live.post("/api/calibration/radiometric", None, Some(TOKEN)).await;
    assert_eq!(s, 202, "{run}");
    assert_eq!(run["kind"], "radiometric");
    // The calibration capture holds the dome: sessions and a second run are refused.
    let (s, v) = live.request_session("silver-metallic").await;
    assert_eq!(s, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("calibration run"), "{v}");
    let (s, v) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 409, "{v}");
    // Its progress counts the capture's frames.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    loop {
        let (_, c) = live.get("/api/calibration").await;
        let r = &c["history"][0];
        if r["frames_done"].as_u64().unwrap() > 0 || r["state"] != "running" {
            assert_eq!(r["frames_total"], 676, "{r}");
            break;
        }
        assert!(tokio::time::Instant::now() < deadline, "{c}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let done = wait_for_calibration(&live).await;
    assert_eq!(done["state"], "done", "{done}");
    assert_eq!(done["frames_done"], 676, "{done}");
    let file = PathBuf::from(done["file"].as_str().unwrap());
    assert!(file.ends_with("radiometric.toml"), "{done}");
    let calibration = paintdome::radiometry::RadiometricCalibration::load(&file).expect("a valid file");
    assert_eq!(calibration.cameras.len(), 13);
    assert!(calibration.problems().is_empty(), "{:?}", calibration.problems());
    let (_, c) = live.get("/api/calibration").await;
    assert_eq!(c["in_force"]["radiometric"]["id"], done["id"], "{c}");
    // The next session carries a copy, and its HDR stage merges with it (at a smaller
    // frame size: the curves and exposures do not depend on it).
    let id = live
        .start_session(r#"{"paint":"silver-metallic","resolution":[64,48]}"#)
        .await;
    let dir = tmp.path().join("data/sessions").join(&id);
    assert_eq!(
        std::fs::read(dir.join("calibration/radiometric.toml")).unwrap(),
        std::fs::read(&file).unwrap()
    );
    let manifest = std::fs::read_to_string(dir.join("session.toml")).unwrap();
    assert!(
        manifest.contains(&format!("radiometric {}", done["id"].as_str().unwrap())),
        "{manifest}"
    );
    live.wait_for(&id, "completion", |v| {
        v["status"] == "complete"
            && v["active"] == false
            && v["stages"][0]["state"] == "done"
            && v["processing"] == false
    })
    .await;
    let (s, v) = live
        .post(&format!("/api/sessions/{id}/stages/hdr/run"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200, "{v}");
    let v = live
        .wait_for(&id, "the HDR stage", |v| {
            matches!(v["stages"][1]["state"].as_str(), Some("done" | "failed"))
        })
        .await;
    let hdr = &v["stages"][1];
    assert_eq!(hdr["state"], "done", "{v}");
    let message = hdr["message"].as_str().unwrap();
    assert!(
        message.starts_with("HDR: ") && !message.contains("radiometric calibration:"),
        "the stage merges with the copied calibration instead of learning one: {message}"
    );
    assert!(dir.join("HDR/hdr.toml").is_file());
    // A restarted daemon lists the run again, still in force.
    live.stop().await;
    let live = Live::start(tmp.path(), [128, 96]).await;
    let (_, c) = live.get("/api/calibration").await;
    assert_eq!(c["in_force"]["radiometric"]["id"], done["id"], "{c}");
    live.stop().await;
}

/// Semantic errors carry the line and column of their key, nested keys included.
#[test]
fn semantic_config_errors_name_the_line_of_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let good = config_text(&tmp.path().join("d"), [16, 12]);
    let path = PathBuf::from("paintdome.toml");
    let line_of = |text: &str, start: &str| text.lines().position(|l| l.starts_with(start)).unwrap() + 1;
    let bad = good.replace("supersample = 1", "supersample = 0");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    let line = line_of(&bad, "supersample");
    assert!(
        e.starts_with(&format!(
            "paintdome.toml:{line}:1: backend.supersample: must be 1..16"
        )),
        "{e}"
    );
    let bad = good.replace("resolution = [16, 12]", "resolution = [0, 12]");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    let line = line_of(&bad, "resolution");
    assert!(
        e.starts_with(&format!("paintdome.toml:{line}:1: backend.resolution:")),
        "{e}"
    );
    let bad = good.replace("127.0.0.1:0", "localhost-ish");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    assert!(e.starts_with("paintdome.toml:1:1: listen:"), "{e}");
    let bad = good.replace("stages = [\"verify\"]", "stages = [\"verify\", \"polish\"]");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    let line = line_of(&bad, "stages");
    assert!(
        e.starts_with(&format!("paintdome.toml:{line}:1: stages: no stage \"polish\"")),
        "{e}"
    );
}

#[test]
fn config_errors_name_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    let good = config_text(&tmp.path().join("d"), [16, 12]);
    let path = PathBuf::from("paintdome.toml");
    let bad = good.replace("token =", "tokn =");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    assert!(e.starts_with("paintdome.toml:2:") && e.contains("tokn"), "{e}");
    let bad = good.replace("127.0.0.1:0", "localhost-ish");
    let e = DaemonConfig::from_toml(&bad, &path).unwrap_err().to_string();
    assert!(e.contains("listen"), "{e}");
    let bad = good.replace(TOKEN, "short");
    assert!(
        DaemonConfig::from_toml(&bad, &path)
            .unwrap_err()
            .to_string()
            .contains("token")
    );
    let bad = good.replace("mini-dome.toml", "missing.toml");
    assert!(
        DaemonConfig::from_toml(&bad, &path)
            .unwrap_err()
            .to_string()
            .contains("missing.toml")
    );
    // The shipped example works.
    let example = Path::new(env!("CARGO_MANIFEST_DIR")).join("paintdome.toml");
    let text = std::fs::read_to_string(&example)
        .unwrap()
        .replace("out/daemon", &tmp.path().join("x").display().to_string());
    DaemonConfig::from_toml(&text, &example).unwrap();
    let _ = json!({});
}

/// The installed Chromium, if any. CI installs Debian's package and sets
/// `PAINTDOME_REQUIRE_BROWSER=1`, so that there the browser test cannot be skipped.
fn chromium() -> Option<PathBuf> {
    let found = ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::process::Command::new(name)
                .arg("--version")
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|_| PathBuf::from(name))
        });
    if found.is_none() && std::env::var_os("PAINTDOME_REQUIRE_BROWSER").is_some() {
        panic!("PAINTDOME_REQUIRE_BROWSER is set but no Chromium is installed");
    }
    found
}

/// Runs headless Chromium on `url` with `args`; returns its standard output.
async fn headless(browser: &Path, profile: &Path, url: &str, args: &[&str]) -> String {
    let mut cmd = tokio::process::Command::new(browser);
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--disable-background-networking",
        "--window-size=1280,900",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .args(args)
    .arg(url)
    .kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output())
        .await
        .expect("chromium finished in time")
        .expect("chromium ran");
    assert!(
        out.status.success(),
        "chromium: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The dashboard in a real browser: the page starts a mini-rig session with its Start
/// control (through `?start=`), shows the progress advancing and the camera grid, and is
/// photographed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_runs_a_session_in_headless_chromium() {
    let Some(browser) = chromium() else {
        eprintln!("no Chromium installed: browser test skipped");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [48, 36]).await;
    let profile = tmp.path().join("chromium-profile");
    // The page starts a session (POST /api/sessions with the token from the URL).
    let url = format!("{}/?token={TOKEN}&start=silver-metallic", live.base);
    let dom = headless(
        &browser,
        &profile,
        &url,
        &["--virtual-time-budget=4000", "--dump-dom"],
    )
    .await;
    assert!(dom.contains("id=\"frames\""), "{dom}");
    let (_, list) = live.get("/api/sessions").await;
    let sessions = list["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 1, "the page started one session: {list}");
    let id = sessions[0]["id"].as_str().unwrap().to_string();
    assert_eq!(sessions[0]["paint"], "silver-metallic");
    // Progress advances, as the page shows it.
    let first = live
        .wait_for(&id, "frames", |v| v["frames_done"].as_u64().unwrap_or(0) > 0)
        .await["frames_done"]
        .as_u64()
        .unwrap();
    let page = format!("{}/", live.base);
    let frames_shown = |dom: &str| -> u64 {
        let at = dom.find("id=\"frames\">").expect("frames element") + "id=\"frames\">".len();
        dom[at..]
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .expect("a frame count")
    };
    let dom = headless(
        &browser,
        &profile,
        &page,
        &["--virtual-time-budget=3000", "--dump-dom"],
    )
    .await;
    let shown = frames_shown(&dom);
    assert!(shown >= first, "page shows {shown} frames, API had {first}");
    assert!(dom.contains(&id), "the page names the session");
    assert_eq!(dom.matches("class=\"tile").count(), 13, "one tile per camera");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let dom = headless(
        &browser,
        &profile,
        &page,
        &["--virtual-time-budget=3000", "--dump-dom"],
    )
    .await;
    let later = frames_shown(&dom);
    assert!(
        later > shown,
        "progress advances on the page: {shown} then {later}"
    );
    // The newest frame on disk is drawn, with its display gain.
    let at = dom.find("id=\"thumb-info\">").expect("thumbnail caption");
    let caption = &dom[at..at + 120.min(dom.len() - at)];
    assert!(
        caption.contains("frames/loop") && caption.contains("display gain"),
        "{caption}"
    );
    // A screenshot, kept beside the test binaries.
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    let _ = std::fs::remove_file(&shot);
    headless(
        &browser,
        &profile,
        &page,
        &[
            "--virtual-time-budget=3000",
            &format!("--screenshot={}", shot.display()),
        ],
    )
    .await;
    let png = image::open(&shot).expect("a screenshot").to_rgb8();
    assert_eq!(png.dimensions(), (1280, 900));
    println!(
        "dashboard screenshot: {} (page showed {shown} then {later} frames)",
        shot.display()
    );
    live.stop().await;
}

/// The config of a daemon whose cameras are simulated PTP cameras on the in-memory
/// transport, rendering at `resolution`.
fn ptp_config_text(data_dir: &Path, resolution: [u32; 2]) -> String {
    let sim = config_text(data_dir, resolution);
    let head = sim.split("[backend]").next().unwrap();
    format!(
        "{head}[backend]\nkind = \"ptp\"\n[backend.ptp]\ntransport = \"sim-loopback\"\nseed = 3\nresolution = [{}, {}]\nsupersample = 1\n",
        resolution[0], resolution[1]
    )
}

/// Polls the newest calibration run until `done` holds for it.
async fn wait_for_run(live: &Live, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    loop {
        let (_, c) = live.get("/api/calibration").await;
        let r = &c["history"][0];
        if done(r) {
            return r.clone();
        }
        assert!(r["state"] != "failed" || what == "failure", "{what}: {r}");
        assert!(tokio::time::Instant::now() < deadline, "{what}: {c}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Geometric recalibration over PTP: the run waits at every placement until the operator
/// confirms it over HTTP, the simulated PTP cameras then see the board there, and the
/// calibration in force recovers the simulator's true cameras. Then an abort and a
/// shutdown while it waits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geometric_recalibration_over_ptp_waits_for_the_operator() {
    let started = std::time::Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let resolution = [640, 480];
    let live = Live::start_with(tmp.path(), &ptp_config_text(&tmp.path().join("data"), resolution)).await;
    let (s, run) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 202, "{run}");
    let id = run["id"].as_str().unwrap().to_string();
    let placed = format!("/api/calibration/geometric/{id}/placed");
    for k in 0..13u64 {
        let r = wait_for_run(&live, "placement", |r| {
            r["waiting_for_placement"]["placement"] == k
        })
        .await;
        let request = &r["waiting_for_placement"];
        assert_eq!(request["placements"], 13, "{r}");
        let description = request["description"].as_str().unwrap();
        assert!(!description.is_empty() && r["message"].as_str().unwrap().contains(description));
        if k == 0 {
            eprintln!("placement 0: {description}");
            assert!(description.contains("flat"), "{description}");
            assert_eq!(
                live.post(&placed, None, None).await.0,
                401,
                "control needs the token"
            );
            let (s, v) = live.post(&placed, Some(r#"{"placement": 5}"#), Some(TOKEN)).await;
            assert_eq!((s, v["field"].as_str()), (422, Some("placement")), "{v}");
            let (s, v) = live
                .post("/api/calibration/geometric/no-such-run/placed", None, Some(TOKEN))
                .await;
            assert_eq!(s, 404, "{v}");
            // A session cannot start while the run holds the dome, waiting or not.
            let (s, v) = live.request_session("silver-metallic").await;
            assert_eq!(s, 409, "{v}");
        }
        if k == 7 {
            eprintln!("placement 7: {description}");
            assert!(description.contains("tilted 45°"), "{description}");
        }
        let body = format!(r#"{{"placement": {k}}}"#);
        let (s, v) = live.post(&placed, Some(&body), Some(TOKEN)).await;
        assert_eq!(s, 200, "{v}");
        // Confirmed once: a second confirmation finds the run capturing, not waiting.
        if k == 0 {
            let (s, v) = live.post(&placed, Some(&body), Some(TOKEN)).await;
            assert!(
                s == 409 || (s == 200 && v["waiting_for_placement"]["placement"] == 1),
                "{s} {v}"
            );
        }
    }
    let done = wait_for_calibration(&live).await;
    assert_eq!(done["state"], "done", "{done}");
    assert_eq!(done["waiting_for_placement"], Value::Null);
    assert_every_camera_calibrated(&done);
    let (_, c) = live.get("/api/calibration").await;
    assert_eq!(c["in_force"]["geometric"]["id"], done["id"], "{c}");
    // The cameras in force against the simulator's truth (the backend's seed and size).
    let file = done["file"].as_str().unwrap();
    let cal = paintdome::calibration::CalibrationFile::load(Path::new(file)).unwrap();
    let rig = paintdome::rig::Rig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml"))
        .unwrap();
    // Only the cameras are wanted: a paint without glitter lobes needs no flakes.
    let preset = paintdome::model::Paint::preset("silver-metallic").unwrap();
    let paint = paintdome::model::Paint {
        lobes: vec![*preset.gloss_lobe().unwrap()],
        flakes: None,
        ..preset
    };
    let sim = paintdome::dome::sim::SimConfig {
        seed: 3,
        resolution: (resolution[0], resolution[1]),
        supersample: 1,
        ..Default::default()
    };
    let truth = paintdome::dome::sim::SimScene::new(rig, &paint, sim).truth;
    let worst = cal
        .cameras
        .iter()
        .map(|c| {
            let t = truth.cameras[usize::from(c.id)].camera_model(Some((resolution[0], resolution[1])));
            (c.pose().center - t.pose.center).norm() * 1e3
        })
        .fold(0.0, f64::max);
    eprintln!(
        "over PTP (sim-loopback, mini rig, {}x{}): {} cameras, RMS {:.4} px, worst centre {worst:.3} mm",
        resolution[0],
        resolution[1],
        cal.cameras.len(),
        cal.rms_px
    );
    assert_eq!(cal.cameras.len(), 13);
    assert!(worst < 1.0, "worst camera centre {worst:.3} mm");

    // An abort while the run waits ends it at once, writes nothing and frees the dome.
    let (s, run) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 202, "{run}");
    let second = run["id"].as_str().unwrap().to_string();
    wait_for_run(&live, "waiting", |r| {
        r["id"] == second.as_str() && r["waiting_for_placement"]["placement"] == 0
    })
    .await;
    let (s, v) = live
        .post(
            &format!("/api/calibration/geometric/{second}/abort"),
            None,
            Some(TOKEN),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    let aborted = wait_for_run(&live, "failure", |r| r["state"] == "failed").await;
    assert!(
        aborted["message"]
            .as_str()
            .unwrap()
            .contains("aborted while waiting for placement 0"),
        "{aborted}"
    );
    assert!(
        !tmp.path()
            .join("data/calibration")
            .join(&second)
            .join("geometric.toml")
            .exists()
    );
    let (_, c) = live.get("/api/calibration").await;
    assert_eq!(
        c["in_force"]["geometric"]["id"], done["id"],
        "the earlier run stays in force: {c}"
    );
    assert_eq!(c["busy"], Value::Null, "{c}");

    // A shutdown while a run waits does not hang.
    let (s, run) = live.post("/api/calibration/geometric", None, Some(TOKEN)).await;
    assert_eq!(s, 202, "{run}");
    let third = run["id"].as_str().unwrap().to_string();
    wait_for_run(&live, "waiting", |r| {
        r["id"] == third.as_str() && r["waiting_for_placement"]["placement"] == 0
    })
    .await;
    let t = std::time::Instant::now();
    tokio::time::timeout(Duration::from_secs(20), live.stop())
        .await
        .expect("shutdown while waiting");
    eprintln!(
        "shutdown while waiting: {:.2} s; the whole test {:.1} s",
        t.elapsed().as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}
