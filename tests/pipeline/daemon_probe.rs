//! The daemon tried as an attacker or a careless operator would: paths where a paint name
//! belongs, symbolic links in a session, placeholder tokens and open binds, control in a
//! session's first instant, event streams at shutdown, a full disk, restarts, and load.

use std::path::Path;
use std::time::{Duration, Instant};

use paintdome::daemon::DaemonConfig;
use serde_json::Value;

use super::daemon::{Events, Live, TOKEN, config_text, frames_done};

fn mkfifo(path: &Path) {
    let ok = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap()
        .success();
    assert!(ok, "mkfifo {}", path.display());
}

/// The daemon's config for `dir` with `extra` appended (tables) or prepended (top-level
/// keys, `prefix`).
fn config_with(dir: &Path, resolution: [u32; 2], prefix: &str, extra: &str) -> String {
    format!("{prefix}{}{extra}", config_text(&dir.join("data"), resolution))
}

/// `paint` is a preset or a paint of the daemon's library, never a path on the server: no
/// device, FIFO or file is opened, and the errors do not tell whether a file exists.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_paint_is_a_preset_or_a_library_paint_never_a_server_path() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let fifo = tmp.path().join("fifo");
    mkfifo(&fifo);
    let secret = tmp.path().join("secret.toml");
    std::fs::write(
        &secret,
        "format_version = 1\nname = \"secret\"\nk_d = \"hunter2\"\n",
    )
    .unwrap();
    let mut messages = Vec::new();
    for path in [
        "/dev/zero",
        fifo.to_str().unwrap(),
        secret.to_str().unwrap(),
        "/no/such/paint.toml",
        "../../etc/passwd",
        "rigs/../paintdome.toml",
    ] {
        let (s, v) = tokio::time::timeout(Duration::from_secs(10), live.request_session(path))
            .await
            .unwrap_or_else(|_| panic!("{path}: no answer within 10 s"));
        assert_eq!(s, 422, "{path}: {v}");
        assert_eq!(v["field"], "paint", "{v}");
        let e = v["error"].as_str().unwrap().replace(path, "PATH");
        assert!(e.contains("never a path"), "{e}");
        assert!(!e.contains("hunter2") && !e.contains(":3:"), "{e}");
        messages.push(e);
    }
    messages.dedup();
    assert_eq!(
        messages.len(),
        1,
        "an existing and a missing file get the same answer: {messages:?}"
    );
    assert_eq!(live.get_as("/livez", None).await.0, 200);
    // Unauthenticated requests are refused before their body is read.
    let (s, _) = live.post("/api/sessions", Some("{\"paint\": "), None).await;
    assert_eq!(s, 401);
    assert_eq!(
        std::fs::read_dir(tmp.path().join("data/sessions")).map_or(0, |d| d.count()),
        0,
        "no session was made"
    );

    // The library: stored with the token, bounded, self-contained, then measured.
    let mut paint = paintdome::model::Paint::preset("specular-blue").unwrap();
    paint.name = "lab-blue".into();
    let text = paint.to_toml();
    let put = |name: &str, body: String, token: Option<&'static str>| {
        let mut req = live
            .http
            .put(format!("{}/api/paints/{name}", live.base))
            .body(body);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        async move {
            let r = req.send().await.unwrap();
            let s = r.status().as_u16();
            (
                s,
                serde_json::from_str::<Value>(&r.text().await.unwrap()).unwrap_or(Value::Null),
            )
        }
    };
    assert_eq!(put("lab-blue", text.clone(), None).await.0, 401);
    assert_eq!(put("lab-blue", "x".repeat(100_000), Some(TOKEN)).await.0, 413);
    let (s, v) = put("lab-blue", text.replace("k_d = ", "k_d = -"), Some(TOKEN)).await;
    assert_eq!(s, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("k_d"), "{v}");
    let tabulated = format!(
        "{}\n[chi]\nkind = \"tabulated\"\nfile = \"../../../etc/passwd\"\n",
        text.split("[chi]").next().unwrap()
    );
    let (s, v) = put("lab-blue", tabulated, Some(TOKEN)).await;
    assert_eq!(s, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("self-contained"), "{v}");
    assert_eq!(put("Lab.Blue", text.clone(), Some(TOKEN)).await.0, 422);
    assert_eq!(put("silver-metallic", text.clone(), Some(TOKEN)).await.0, 422);
    assert_eq!(put("lab-blue", text.clone(), Some(TOKEN)).await.0, 201);
    assert_eq!(put("lab-blue", text.clone(), Some(TOKEN)).await.0, 200);
    let (_, list) = live.get_as("/api/paints", None).await;
    assert_eq!(list["library"][0]["name"], "lab-blue", "{list}");
    assert_eq!(list["presets"].as_array().unwrap().len(), 3, "{list}");
    let id = live.start_session(r#"{"paint":"lab-blue"}"#).await;
    live.wait_for(&id, "completion", |v| v["status"] == "complete")
        .await;
    let dir = tmp.path().join("data/sessions").join(&id);
    assert_eq!(std::fs::read_to_string(dir.join("paint.toml")).unwrap(), text);
    live.stop().await;
}

/// Artifacts need the token by default, no symbolic link is followed out of (or within)
/// the session, and a FIFO does not block; `[access]` makes reads public or guarded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn artifacts_need_the_token_and_never_follow_a_link() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let id = live.start_session(r#"{"paint":"specular-blue"}"#).await;
    live.wait_for(&id, "completion", |v| {
        v["status"] == "complete" && v["processing"] == false
    })
    .await;
    let dir = tmp.path().join("data/sessions").join(&id);
    let art = |p: &str| format!("/api/sessions/{id}/artifacts/{p}");
    assert_eq!(live.get_as(&art("session.toml"), None).await.0, 401);
    assert_eq!(
        live.get_as(&art("session.toml"), Some("wrong-token-xyz")).await.0,
        401
    );
    assert_eq!(live.get(&art("session.toml")).await.0, 200);
    let frame = "frames/loop0/L000/C000.png";
    assert_eq!(live.get(&art(frame)).await.0, 200);

    let config = tmp.path().join("paintdome.toml");
    std::os::unix::fs::symlink("/etc", dir.join("leakdir")).unwrap();
    std::os::unix::fs::symlink(&config, dir.join("config.toml")).unwrap();
    std::fs::remove_file(dir.join(frame)).unwrap();
    std::os::unix::fs::symlink(&config, dir.join(frame)).unwrap();
    std::fs::rename(dir.join("frames/loop1"), dir.join("loop1-real")).unwrap();
    std::os::unix::fs::symlink(dir.join("loop1-real"), dir.join("frames/loop1")).unwrap();
    mkfifo(&dir.join("pipe"));
    for p in [
        "leakdir/passwd",
        "config.toml",
        frame,
        "frames/loop1/L000/C000.png",
        "pipe",
        "frames",
    ] {
        let (s, v) = tokio::time::timeout(Duration::from_secs(10), live.get(&art(p)))
            .await
            .unwrap_or_else(|_| panic!("{p}: no answer within 10 s"));
        assert_eq!(s, 404, "{p}: {v}");
        let body = v.to_string();
        assert!(
            !body.contains("root:") && !body.contains(TOKEN),
            "{p} leaked: {body}"
        );
    }
    live.stop().await;

    // Reads as `[access]` says.
    let text = config_with(
        tmp.path(),
        [16, 12],
        "",
        "\n[access]\nstatus = \"token\"\nartifacts = \"public\"\n",
    );
    let live = Live::start_with(tmp.path(), &text).await;
    assert_eq!(live.get_as(&art("session.toml"), None).await.0, 200);
    for p in [
        "/api/status",
        "/api/sessions",
        "/metrics",
        "/api/calibration",
        "/api/paints",
    ] {
        assert_eq!(live.get_as(p, None).await.0, 401, "{p}");
        assert_eq!(live.get(p).await.0, 200, "{p}");
    }
    assert_eq!(
        live.get_as(&format!("/api/sessions/{id}/events"), None).await.0,
        401
    );
    for p in ["/", "/livez", "/readyz", "/api/openapi.json"] {
        assert_eq!(live.get_as(p, None).await.0, 200, "{p}");
    }
    live.stop().await;
}

/// Empty, short, repeated and placeholder tokens, and a non-loopback address without
/// `allow_remote`, are refused naming the config file; `token_file` generates a token.
#[test]
fn placeholder_tokens_and_an_open_bind_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("paintdome.toml");
    let good = config_text(&tmp.path().join("d"), [16, 12]);
    DaemonConfig::from_toml(&good, &path).unwrap();
    for bad in [
        "change-this-token",
        "CHANGE-THIS-TOKEN",
        "",
        "   ",
        "short",
        "changeme-please-now",
        "aaaaaaaaaaaaaaaaaaaa",
        "with space in the token",
    ] {
        let e = DaemonConfig::from_toml(&good.replace(TOKEN, bad), &path)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("paintdome.toml") && e.contains("token"),
            "{bad:?}: {e}"
        );
    }
    let open = good.replace("127.0.0.1:0", "0.0.0.0:0");
    let e = DaemonConfig::from_toml(&open, &path).unwrap_err().to_string();
    assert!(e.contains("allow_remote") && e.contains("listen"), "{e}");
    DaemonConfig::from_toml(&format!("allow_remote = true\n{open}"), &path).unwrap();

    // A generated token: 32 random bytes in hex, mode 0600, read back on the next start.
    let token_line = format!("token = \"{TOKEN}\"");
    let with_file = good.replace(&token_line, "token_file = \"secret/token\"");
    let first = DaemonConfig::from_toml(&with_file, &path).unwrap();
    let file = tmp.path().join("secret/token");
    assert_eq!(first.token_generated.as_deref(), Some(file.as_path()));
    assert_eq!(first.token.len(), 64);
    assert!(first.token.bytes().all(|b| b.is_ascii_hexdigit()));
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(
        std::fs::metadata(&file).unwrap().permissions().mode() & 0o777,
        0o600
    );
    let second = DaemonConfig::from_toml(&with_file, &path).unwrap();
    assert_eq!(second.token, first.token);
    assert!(second.token_generated.is_none());
    std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o644)).unwrap();
    let e = DaemonConfig::from_toml(&with_file, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("chmod 600"), "{e}");
    let both = format!("token_file = \"t\"\n{good}");
    assert!(DaemonConfig::from_toml(&both, &path).is_err());
    let neither = good.replace(&token_line, "");
    assert!(
        DaemonConfig::from_toml(&neither, &path)
            .unwrap_err()
            .to_string()
            .contains("token")
    );
}

/// Pause, abort and shutdown act from the instant a session starts or resumes, before
/// its dome is open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_acts_from_a_sessions_first_instant() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [32, 24]).await;
    let id = live.start_session(r#"{"paint":"silver-metallic"}"#).await;
    let (s, v) = live
        .post(&format!("/api/sessions/{id}/pause"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200, "pause at once: {v}");
    let paused = live.wait_for(&id, "pause", |v| v["status"] == "paused").await;
    assert_eq!(frames_done(&paused), 0, "paused before the first shot: {paused}");
    let (s, v) = live
        .post(&format!("/api/sessions/{id}/abort"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200, "{v}");
    live.wait_for(&id, "abort", |v| v["status"] == "aborted" && v["active"] == false)
        .await;
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    let (s, v) = live
        .post(&format!("/api/sessions/{id}/abort"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200, "abort at once after a resume: {v}");
    let aborted = live
        .wait_for(&id, "abort", |v| v["status"] == "aborted" && v["active"] == false)
        .await;
    assert_eq!(frames_done(&aborted), 0, "{aborted}");
    // Shutdown in the first instant of a resume: the session pauses, nothing is captured.
    let (s, _) = live
        .post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
        .await;
    assert_eq!(s, 200);
    let t = Instant::now();
    live.stop().await;
    assert!(
        t.elapsed() < Duration::from_secs(30),
        "shutdown took {:?}",
        t.elapsed()
    );
    let dir = tmp.path().join("data/sessions").join(&id);
    let manifest = std::fs::read_to_string(dir.join("session.toml")).unwrap();
    assert!(manifest.contains("status = \"paused\""), "{manifest}");
    let report = paintdome::capture::session::verify(&dir).unwrap();
    assert_eq!(
        report.frames_ok, 0,
        "the plan was not captured after the shutdown"
    );
}

/// Event streams end when the session completes, and a shutdown ends open streams instead
/// of waiting for their clients.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn event_streams_end_on_completion_and_at_shutdown() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let id = live.start_session(r#"{"paint":"specular-blue"}"#).await;
    let mut streams = Vec::new();
    for _ in 0..3 {
        streams.push(Events::open(&live, &id).await);
    }
    for s in &mut streams {
        let last = s.until_end(Duration::from_secs(300)).await;
        assert_eq!(last["status"], "complete", "{last}");
        assert_eq!(last["processing"], false, "{last}");
        assert_eq!(last["stages"][0]["state"], "done", "{last}");
    }
    // A completed session's stream: its view, then the end.
    let last = Events::open(&live, &id)
        .await
        .until_end(Duration::from_secs(10))
        .await;
    assert_eq!(last["status"], "complete");

    // Streams of a running session, held open by their clients, do not hold up a shutdown.
    let id = live
        .start_session(r#"{"paint":"silver-metallic","resolution":[32,24]}"#)
        .await;
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(Events::open(&live, &id).await);
    }
    let t = Instant::now();
    let stopping = tokio::spawn(live.stop());
    for s in &mut held {
        s.until_end(Duration::from_secs(30)).await;
    }
    tokio::time::timeout(Duration::from_secs(60), stopping)
        .await
        .expect("shutdown with open event streams")
        .unwrap();
    assert!(
        t.elapsed() < Duration::from_secs(40),
        "shutdown took {:?}",
        t.elapsed()
    );
}

/// A full disk answers 507 with the free space, and leaves no session behind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_is_507_with_the_free_space_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    // More free space than any disk has: the data directory's disk is "full".
    let text = config_with(
        tmp.path(),
        [16, 12],
        "",
        "\n[limits]\nmin_free_mb = 1000000000000\n",
    );
    let live = Live::start_with(tmp.path(), &text).await;
    let (s, v) = live.request_session("silver-metallic").await;
    assert_eq!(s, 507, "{v}");
    let e = v["error"].as_str().unwrap();
    assert!(e.contains("MB free") && e.contains("1000000000000 MB"), "{e}");
    let sessions = tmp.path().join("data/sessions");
    assert!(
        std::fs::read_dir(&sessions).map_or(0, |d| d.count()) == 0,
        "no half-made session"
    );
    assert_eq!(
        live.get("/api/sessions").await.1["sessions"],
        serde_json::json!([])
    );
    live.stop().await;
}

/// Stage states are kept in the session: a restarted daemon shows them, and a stage that
/// was running when the daemon stopped shows as interrupted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stage_states_survive_a_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let id = live.start_session(r#"{"paint":"specular-blue"}"#).await;
    let done = live
        .wait_for(&id, "the pipeline", |v| {
            v["processing"] == false && v["stages"][0]["state"] == "done"
        })
        .await;
    live.stop().await;
    let live = Live::start(tmp.path(), [16, 12]).await;
    let (_, again) = live.get(&format!("/api/sessions/{id}")).await;
    assert_eq!(again["stages"], done["stages"], "{again}");
    assert_eq!(again["stages"][1]["state"], "disabled", "{again}");
    live.stop().await;

    let file = tmp.path().join("data/sessions").join(&id).join("stages.json");
    let text = std::fs::read_to_string(&file).unwrap();
    std::fs::write(&file, text.replacen("\"done\"", "\"running\"", 1)).unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let (_, v) = live.get(&format!("/api/sessions/{id}")).await;
    assert_eq!(v["stages"][0]["state"], "failed", "{v}");
    assert!(
        v["stages"][0]["message"]
            .as_str()
            .unwrap()
            .contains("interrupted"),
        "{v}"
    );
    live.stop().await;
}

/// Load: 50 event-stream watchers through a capture, and 1,000 rapid pause, resume and
/// abort requests; the session then completes and verifies, and every watcher sees it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_watchers_and_a_thousand_controls_leave_a_session_that_verifies() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let id = live.start_session(r#"{"paint":"silver-metallic"}"#).await;
    let mut watchers = Vec::new();
    for _ in 0..50 {
        let mut events = Events::open(&live, &id).await;
        watchers.push(tokio::spawn(async move {
            events.until_end(Duration::from_secs(600)).await
        }));
    }
    let mut answers = std::collections::BTreeMap::<u16, usize>::new();
    for i in 0..1000 {
        let action = ["pause", "resume", "abort", "resume"][i % 4];
        let (s, v) = live
            .post(&format!("/api/sessions/{id}/{action}"), None, Some(TOKEN))
            .await;
        assert!(s == 200 || s == 409, "{action}: {s} {v}");
        *answers.entry(s).or_default() += 1;
    }
    assert!(answers[&200] > 0, "{answers:?}");
    // Resume whatever state the storm left, until the capture runs to the end.
    let done = loop {
        let (_, v) = live.get(&format!("/api/sessions/{id}")).await;
        if v["status"] == "complete" && v["processing"] == false && v["active"] == false {
            break v;
        }
        if v["active"] == false || v["status"] == "paused" {
            live.post(&format!("/api/sessions/{id}/resume"), None, Some(TOKEN))
                .await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(frames_done(&done), 676, "{done}");
    assert_eq!(done["stages"][0]["state"], "done", "{done}");
    assert!(
        done["stages"][0]["message"]
            .as_str()
            .unwrap()
            .contains("676 frames intact"),
        "{done}"
    );
    for w in watchers {
        let last = w.await.unwrap();
        assert_eq!(last["status"], "complete", "{last}");
    }
    live.stop().await;
}

/// Benchmark, not run by the test command: the mini plan at 64×48 captured with no
/// watcher and with 50 event-stream watchers, alternately, three times each; the best of
/// each must differ by less than 5 %. `cargo test --test pipeline
/// daemon_probe::watchers_cost -- --ignored --nocapture` prints the figures.
#[ignore]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watchers_cost_a_capture_under_five_percent() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [64, 48]).await;
    let mut seconds: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for round in 0..6 {
        let with = (round % 4 == 1) || (round % 4 == 2);
        let t = Instant::now();
        let id = live.start_session(r#"{"paint":"silver-metallic"}"#).await;
        let mut watchers = Vec::new();
        for _ in 0..if with { 50 } else { 0 } {
            let mut events = Events::open(&live, &id).await;
            watchers.push(tokio::spawn(async move {
                events.until_end(Duration::from_secs(600)).await
            }));
        }
        live.wait_for(&id, "completion", |v| v["status"] == "complete")
            .await;
        let s = t.elapsed().as_secs_f64();
        live.wait_for(&id, "the pipeline", |v| v["processing"] == false)
            .await;
        for w in watchers {
            assert_eq!(w.await.unwrap()["status"], "complete");
        }
        println!("capture with {:>2} watchers: {s:.2} s", if with { 50 } else { 0 });
        seconds[usize::from(with)].push(s);
    }
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (without, with) = (best(&seconds[0]), best(&seconds[1]));
    println!(
        "best of 3: {without:.2} s without, {with:.2} s with 50 watchers: {:+.1} %",
        100.0 * (with / without - 1.0)
    );
    assert!(with < 1.05 * without, "{with:.2} s against {without:.2} s");
    live.stop().await;
}

/// One daemon per data directory: a second one is refused naming the first one's pid and
/// its lock file; once the first has stopped, a new one starts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_daemon_per_data_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let live = Live::start(tmp.path(), [16, 12]).await;
    let loaded = DaemonConfig::load(&tmp.path().join("paintdome.toml")).unwrap();
    let e = paintdome::daemon::Daemon::new(loaded.clone())
        .err()
        .expect("a second daemon on the data directory is refused")
        .to_string();
    assert!(
        e.contains(&format!("pid {}", std::process::id())) && e.contains("daemon.lock"),
        "{e}"
    );
    live.stop().await;
    paintdome::daemon::Daemon::new(loaded).unwrap();
}
