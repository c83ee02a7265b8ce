//! Sessions, calibration runs and the processing pipeline, as the daemon tracks them.
//!
//! The dome is one resource: a capture and a calibration run never overlap; a second
//! hardware job is refused ([`JobError::Busy`]). After a capture completes, the pipeline
//! runs its stages in order, each reading from and writing to the session directory, so
//! each can be retried alone. A stage is one entry in [`STAGES`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime};

use serde::Serialize;
use tokio::sync::watch;

use super::config::{BackendConfig, LoadedConfig};
use crate::capture::engine::{Progress, RunState};
use crate::capture::session::{self, SessionStatus};
use crate::capture::storage::DiskStorage;
use crate::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, RunOutcome, Session,
};
use crate::dome::sim::SimConfig;
use crate::model::Paint;
use crate::radiometry::standards::GeometrySource;
use crate::rig::target::LedTarget;

/// A processing stage: reads the session directory, writes its outputs there, and
/// returns a one-line summary.
pub struct Stage {
    pub name: &'static str,
    pub run: fn(&Path) -> Result<String, String>,
}

/// The pipeline after capture, in order: each stage reads what the one before wrote.
pub const STAGES: &[Stage] = &[
    Stage {
        name: "verify",
        run: verify_stage,
    },
    Stage {
        name: "hdr",
        run: hdr_stage,
    },
    Stage {
        name: "fit",
        run: |dir| crate::fit::fit_stage(dir).map_err(|e| e.to_string()),
    },
    Stage {
        name: "btf",
        run: |dir| crate::btf::compress_stage(dir).map_err(|e| e.to_string()),
    },
    Stage {
        name: "preview",
        run: |dir| crate::render::preview_stage(dir).map_err(|e| e.to_string()),
    },
];

/// HDR merge and white balance. Without a radiometric calibration in the session, one is
/// first learnt from the session's own frames: every frame shows the four standards in
/// every exposure loop.
fn hdr_stage(dir: &Path) -> Result<String, String> {
    let mut summary = String::new();
    if !crate::radiometry::session_calibration_file(dir).is_file() {
        let s = crate::radiometry::calibrate_stage(dir).map_err(|e| e.to_string())?;
        summary = format!("{s}; ");
    }
    let merged = crate::radiometry::hdr_stage(dir).map_err(|e| e.to_string())?;
    Ok(summary + &merged)
}

fn verify_stage(dir: &Path) -> Result<String, String> {
    let r = session::verify(dir).map_err(|e| e.to_string())?;
    if r.corrupt.is_empty() && r.missing.is_empty() && r.extra.is_empty() && r.duplicates.is_empty() {
        Ok(format!("{} frames intact, {} gaps", r.frames_ok, r.gaps.len()))
    } else {
        Err(format!(
            "{} missing, {} corrupt, {} extra, {} duplicate",
            r.missing.len(),
            r.corrupt.len(),
            r.extra.len(),
            r.duplicates.len()
        ))
    }
}

/// A stage's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StageState {
    Pending,
    Running,
    Done,
    Failed,
    /// Left out of the pipeline by the config's `stages`.
    Disabled,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageView {
    pub name: String,
    pub state: StageState,
    pub message: String,
    pub seconds: Option<f64>,
}

/// What the API shows of a session.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SessionView {
    pub id: String,
    pub paint: String,
    pub sample: String,
    /// The manifest's status (running, paused, aborted, failed, complete).
    pub status: SessionStatus,
    /// Whether a capture job is running for it now.
    pub active: bool,
    /// Not complete and not active: `POST …/resume` continues it.
    pub resumable: bool,
    pub frames_done: usize,
    pub frames_total: usize,
    pub progress: Option<Progress>,
    pub stages: Vec<StageView>,
    /// Artifact path of the newest frame, for a thumbnail.
    pub latest_frame: Option<String>,
    pub message: String,
    pub started: String,
}

struct SessionSlot {
    dir: PathBuf,
    control: Option<CaptureControl>,
    view: watch::Sender<SessionView>,
}

/// What occupies the dome.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum HardwareJob {
    Capture { session: String },
    Calibration { run: String },
}

impl std::fmt::Display for HardwareJob {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HardwareJob::Capture { session } => write!(f, "capture session {session}"),
            HardwareJob::Calibration { run } => write!(f, "calibration run {run}"),
        }
    }
}

/// A calibration run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CalibrationRun {
    pub id: String,
    pub kind: String,
    pub state: StageState,
    pub cameras_done: usize,
    pub cameras_total: usize,
    /// Frames captured so far and in all (LED frames, or the calibration capture's frames).
    pub frames_done: usize,
    pub frames_total: usize,
    pub started: String,
    pub message: String,
    /// The calibration file the run wrote, once done.
    pub file: Option<PathBuf>,
    /// Per camera: LEDs found, RMS, flags.
    pub result: Vec<CameraCalibrationResult>,
    /// A geometric run on real (or simulated PTP) cameras waits here for the operator to
    /// place the LED board and confirm it (`POST …/placed`).
    pub waiting_for_placement: Option<PlacementRequest>,
}

/// What the operator is asked to do before a placement is captured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlacementRequest {
    /// The placement to set up, 0-based, of `placements`.
    pub placement: usize,
    pub placements: usize,
    /// The suggested pose, in words.
    pub description: String,
}

/// A geometric run waiting for its board placement to be confirmed.
struct PlacementWait {
    run: String,
    placement: usize,
    confirm: tokio::sync::oneshot::Sender<()>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CameraCalibrationResult {
    pub camera: u16,
    /// Numbered LEDs over all placements.
    pub leds_found: usize,
    /// LEDs on the target times the placements.
    pub leds_total: usize,
    /// RMS reprojection error, pixels; absent if the camera is not calibrated.
    pub rms_px: Option<f64>,
    /// Calibrated with no flag.
    pub good: bool,
    /// What makes the camera doubtful (RMS over the threshold, too few LEDs, excluded).
    pub flags: Vec<String>,
}

/// Why a job request is refused.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("the dome is busy with {0}; one hardware job runs at a time")]
    Busy(HardwareJob),
    #[error("no session {0:?}")]
    NoSession(String),
    #[error("no {kind} calibration run {id:?}")]
    NoRun { kind: String, id: String },
    #[error("session {id} is {state}: {what}")]
    WrongState { id: String, state: String, what: String },
    #[error("{field}: {message}")]
    BadField { field: String, message: String },
    #[error("{0}")]
    NotAvailable(String),
    #[error("{0}")]
    Internal(String),
}

/// Counters for `/metrics`.
#[derive(Default)]
pub struct Metrics {
    pub frames_captured: AtomicU64,
    pub http_requests: AtomicU64,
    /// Per camera: retries seen in the current and past runs.
    pub camera_errors: Mutex<BTreeMap<u16, u64>>,
    /// Last duration of each stage, seconds.
    pub stage_seconds: Mutex<BTreeMap<String, f64>>,
}

struct Shared {
    loaded: LoadedConfig,
    started: Instant,
    sessions: Mutex<BTreeMap<String, SessionSlot>>,
    hardware: Mutex<Option<HardwareJob>>,
    calibration: Mutex<Vec<watch::Sender<CalibrationRun>>>,
    /// The running calibration capture, aborted on shutdown.
    calibration_control: Mutex<Option<CaptureControl>>,
    /// Aborts the running geometric run (set on abort and shutdown).
    geometric_abort: Mutex<Option<(String, watch::Sender<bool>)>>,
    placement: Mutex<Option<PlacementWait>>,
    shutting_down: AtomicBool,
    tasks: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    metrics: Metrics,
}

/// The daemon's state; cheap to clone.
#[derive(Clone)]
pub struct Daemon {
    shared: Arc<Shared>,
}

/// A new session's parameters; unset fields take the daemon's defaults.
#[derive(Clone, Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewSession {
    pub paint: String,
    #[serde(default)]
    pub sample: Option<String>,
    #[serde(default)]
    pub resolution: Option<[u32; 2]>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub on_camera_failure: Option<CameraFailurePolicy>,
}

fn stamp() -> String {
    let t = humantime::format_rfc3339_seconds(SystemTime::now()).to_string();
    t.replace([':', '-'], "")
        .replace('T', "-")
        .trim_end_matches('Z')
        .to_lowercase()
}

impl Daemon {
    /// A daemon over a loaded config; lists the sessions already in its data directory.
    pub fn new(loaded: LoadedConfig) -> Daemon {
        let d = Daemon {
            shared: Arc::new(Shared {
                loaded,
                started: Instant::now(),
                sessions: Mutex::new(BTreeMap::new()),
                hardware: Mutex::new(None),
                calibration: Mutex::new(Vec::new()),
                calibration_control: Mutex::new(None),
                geometric_abort: Mutex::new(None),
                placement: Mutex::new(None),
                shutting_down: AtomicBool::new(false),
                tasks: Mutex::new(Vec::new()),
                metrics: Metrics::default(),
            }),
        };
        d.scan_sessions();
        d.scan_calibrations();
        d
    }

    /// Lists the calibration runs already in the data directory (those that wrote a
    /// `geometric.toml` or `radiometric.toml`), oldest first.
    fn scan_calibrations(&self) {
        let dir = self.shared.loaded.data_dir.join("calibration");
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        let mut runs: Vec<(String, &'static str, PathBuf)> = entries
            .flatten()
            .flat_map(|e| {
                let id = e.file_name().to_string_lossy().into_owned();
                CALIBRATION_KINDS
                    .iter()
                    .map(move |&(kind, file)| (id.clone(), kind, e.path().join(file)))
            })
            .filter(|(_, _, f)| f.is_file())
            .collect();
        runs.sort();
        let cameras = self.shared.loaded.rig.cameras.len();
        let mut list = self.shared.calibration.lock().expect("lock");
        for (id, kind, file) in runs {
            let loaded = if kind == "geometric" {
                crate::calibration::CalibrationFile::load(&file)
                    .map(|c| format!("{} cameras, RMS {:.4} px", c.cameras.len(), c.rms_px))
                    .map_err(|e| e.to_string())
            } else {
                crate::radiometry::RadiometricCalibration::load(&file)
                    .and_then(|c| c.check_rig(&self.shared.loaded.rig, &file).map(|()| c))
                    .map(|c| crate::radiometry::calibration_summary(&c, &file))
                    .map_err(|e| e.to_string())
            };
            let (state, message) = match loaded {
                Ok(m) => (StageState::Done, format!("{m} (from an earlier run)")),
                Err(e) => (StageState::Failed, e),
            };
            list.push(
                watch::channel(CalibrationRun {
                    id,
                    kind: kind.into(),
                    state,
                    cameras_done: cameras,
                    cameras_total: cameras,
                    frames_done: 0,
                    frames_total: 0,
                    started: String::new(),
                    message,
                    file: Some(file),
                    result: Vec::new(),
                    waiting_for_placement: None,
                })
                .0,
            );
        }
    }

    /// The calibration of `kind` ("geometric" or "radiometric") in force: the newest
    /// successful run's id and file.
    pub fn in_force(&self, kind: &str) -> Option<(String, PathBuf)> {
        self.calibration_runs()
            .into_iter()
            .find(|r| r.kind == kind && r.state == StageState::Done)
            .and_then(|r| Some((r.id, r.file?)))
    }

    pub fn config(&self) -> &LoadedConfig {
        &self.shared.loaded
    }

    pub fn metrics(&self) -> &Metrics {
        &self.shared.metrics
    }

    pub fn uptime_seconds(&self) -> f64 {
        self.shared.started.elapsed().as_secs_f64()
    }

    pub fn busy(&self) -> Option<HardwareJob> {
        self.shared.hardware.lock().expect("lock").clone()
    }

    fn sessions_dir(&self) -> PathBuf {
        self.shared.loaded.data_dir.join("sessions")
    }

    fn scan_sessions(&self) {
        let Ok(entries) = std::fs::read_dir(self.sessions_dir()) else {
            return;
        };
        let mut sessions = self.shared.sessions.lock().expect("lock");
        for e in entries.flatten() {
            let dir = e.path();
            let Some(id) = dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
                continue;
            };
            if !capture::is_session(&dir) {
                continue;
            }
            match view_from_disk(&id, &dir) {
                Ok(view) => {
                    if view.resumable {
                        tracing::info!(session = %id, status = ?view.status, "found a resumable session");
                    }
                    sessions.insert(
                        id,
                        SessionSlot {
                            dir,
                            control: None,
                            view: watch::channel(view).0,
                        },
                    );
                }
                Err(e) => tracing::warn!(dir = %dir.display(), error = %e, "skipping unreadable session"),
            }
        }
    }

    /// Every session, newest first.
    pub fn sessions(&self) -> Vec<SessionView> {
        let s = self.shared.sessions.lock().expect("lock");
        let mut v: Vec<SessionView> = s.values().map(|slot| slot.view.borrow().clone()).collect();
        v.sort_by(|a, b| b.id.cmp(&a.id));
        v
    }

    pub fn session(&self, id: &str) -> Result<SessionView, JobError> {
        let s = self.shared.sessions.lock().expect("lock");
        s.get(id)
            .map(|slot| slot.view.borrow().clone())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    /// A receiver of a session's view, for server-sent events.
    pub fn watch_session(&self, id: &str) -> Result<watch::Receiver<SessionView>, JobError> {
        let s = self.shared.sessions.lock().expect("lock");
        s.get(id)
            .map(|slot| slot.view.subscribe())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    pub fn session_dir(&self, id: &str) -> Result<PathBuf, JobError> {
        let s = self.shared.sessions.lock().expect("lock");
        s.get(id)
            .map(|slot| slot.dir.clone())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    fn claim(&self, job: HardwareJob) -> Result<(), JobError> {
        if self.shared.shutting_down.load(Ordering::SeqCst) {
            return Err(JobError::NotAvailable("the daemon is shutting down".into()));
        }
        let mut h = self.shared.hardware.lock().expect("lock");
        if let Some(current) = h.as_ref() {
            return Err(JobError::Busy(current.clone()));
        }
        *h = Some(job);
        Ok(())
    }

    fn release(&self) {
        *self.shared.hardware.lock().expect("lock") = None;
    }

    /// Starts a new capture session on the daemon's rig and backend.
    pub fn start_session(&self, req: NewSession) -> Result<SessionView, JobError> {
        Paint::resolve(&req.paint).map_err(|e| JobError::BadField {
            field: "paint".into(),
            message: e.to_string(),
        })?;
        let backend = backend_spec(&self.shared.loaded.config.backend, req.resolution, req.seed)?;
        let sample = req.sample.clone().unwrap_or_default();
        if sample.len() > 200 {
            return Err(JobError::BadField {
                field: "sample".into(),
                message: "at most 200 characters".into(),
            });
        }
        let paint_slug: String = Path::new(&req.paint)
            .file_stem()
            .map(|s| s.to_string_lossy().to_lowercase())
            .unwrap_or_default()
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
            .take(40)
            .collect();
        let id = {
            let sessions = self.shared.sessions.lock().expect("lock");
            let base = format!("{}-{paint_slug}", stamp());
            let mut id = base.clone();
            let mut n = 2;
            while sessions.contains_key(&id) || self.sessions_dir().join(&id).exists() {
                id = format!("{base}-{n}");
                n += 1;
            }
            id
        };
        self.claim(HardwareJob::Capture { session: id.clone() })?;
        let policy = req
            .on_camera_failure
            .unwrap_or(self.shared.loaded.config.defaults.on_camera_failure);
        let manifest = capture::new_manifest(
            self.shared.loaded.rig.clone(),
            &req.paint,
            &sample,
            backend,
            policy,
        );
        let dir = self.sessions_dir().join(&id);
        let mut manifest = manifest;
        let in_force: Vec<(&str, &str, String, PathBuf)> = CALIBRATION_KINDS
            .iter()
            .filter_map(|&(kind, name)| self.in_force(kind).map(|(run, file)| (kind, name, run, file)))
            .collect();
        if !in_force.is_empty() {
            manifest.calibration = in_force
                .iter()
                .map(|(kind, _, run, _)| format!("{kind} {run}"))
                .collect::<Vec<_>>()
                .join(", ");
        }
        let session = match Session::create(&dir, manifest) {
            Ok(s) => s,
            Err(e) => {
                self.release();
                return Err(JobError::Internal(e.to_string()));
            }
        };
        // The session keeps a copy of each calibration in force, which its stages read.
        for (_, name, _, file) in &in_force {
            let copied = std::fs::create_dir_all(dir.join("calibration"))
                .and_then(|()| std::fs::copy(file, dir.join("calibration").join(name)));
            if let Err(e) = copied {
                self.release();
                return Err(JobError::Internal(format!("copying {}: {e}", file.display())));
            }
        }
        let view = view_of(&id, &session, true);
        self.shared.sessions.lock().expect("lock").insert(
            id.clone(),
            SessionSlot {
                dir,
                control: None,
                view: watch::channel(view.clone()).0,
            },
        );
        self.spawn_capture(id, session);
        Ok(view)
    }

    /// Resumes a session that is not complete and not running.
    pub fn resume_session(&self, id: &str) -> Result<SessionView, JobError> {
        let view = self.session(id)?;
        if view.active {
            // A paused run: let it go on.
            let control = self
                .shared
                .sessions
                .lock()
                .expect("lock")
                .get(id)
                .and_then(|slot| slot.control.clone());
            if let Some(c) = control {
                c.resume();
            }
            return self.session(id);
        }
        if view.status == SessionStatus::Complete {
            return Err(JobError::WrongState {
                id: id.into(),
                state: "complete".into(),
                what: "nothing to resume".into(),
            });
        }
        self.claim(HardwareJob::Capture { session: id.into() })?;
        let dir = self.session_dir(id)?;
        let session = match Session::open(&dir) {
            Ok(s) => s,
            Err(e) => {
                self.release();
                return Err(JobError::Internal(e.to_string()));
            }
        };
        self.spawn_capture(id.to_string(), session);
        self.session(id)
    }

    /// Pauses (after the current shot) or aborts a running session.
    pub fn control_session(&self, id: &str, pause: bool) -> Result<SessionView, JobError> {
        let control = {
            let s = self.shared.sessions.lock().expect("lock");
            let slot = s.get(id).ok_or_else(|| JobError::NoSession(id.into()))?;
            slot.control.clone()
        };
        let Some(control) = control else {
            return Err(JobError::WrongState {
                id: id.into(),
                state: "not running".into(),
                what: if pause {
                    "nothing to pause"
                } else {
                    "nothing to abort"
                }
                .into(),
            });
        };
        if pause {
            control.pause();
        } else {
            control.abort();
        }
        self.session(id)
    }

    fn update_view(&self, id: &str, f: impl FnOnce(&mut SessionView)) {
        let s = self.shared.sessions.lock().expect("lock");
        if let Some(slot) = s.get(id) {
            slot.view.send_modify(f);
        }
    }

    fn spawn_capture(&self, id: String, session: Session) {
        self.update_view(&id, |v| {
            v.active = true;
            v.resumable = false;
            v.status = SessionStatus::Running;
            v.message.clear();
        });
        let daemon = self.clone();
        let handle = tokio::spawn(async move { daemon.run_capture(id, session).await });
        self.shared.tasks.lock().expect("lock").push(handle);
    }

    async fn run_capture(self, id: String, session: Session) {
        let dir = session.dir.clone();
        let dome = match capture::dome_for(&session.manifest).await {
            Ok(d) => Arc::new(d),
            Err(e) => {
                self.release();
                self.update_view(&id, |v| {
                    v.active = false;
                    v.message = e.to_string();
                });
                return;
            }
        };
        let settings = capture::settings_for(&session.manifest);
        let control = CaptureControl::default();
        {
            let mut s = self.shared.sessions.lock().expect("lock");
            if let Some(slot) = s.get_mut(&id) {
                slot.control = Some(control.clone());
            }
        }
        let encoding = session.manifest.frame_encoding;
        let plan = session.plan.clone();
        let mut engine = CaptureEngine::new(dome, Arc::new(DiskStorage::new()), session, settings, control);
        let mut progress = engine.progress();
        let forward = {
            let daemon = self.clone();
            let id = id.clone();
            let dir_for_thumb = dir.clone();
            tokio::spawn(async move {
                let mut last_done = progress.borrow().frames_done;
                let mut last_retries: BTreeMap<u16, usize> = BTreeMap::new();
                loop {
                    let p = progress.borrow_and_update().clone();
                    let m = &daemon.shared.metrics;
                    m.frames_captured
                        .fetch_add(p.frames_done.saturating_sub(last_done) as u64, Ordering::Relaxed);
                    last_done = p.frames_done;
                    {
                        let mut errors = m.camera_errors.lock().expect("lock");
                        for c in &p.cameras {
                            let prev = last_retries.insert(c.camera, c.retries).unwrap_or(0);
                            *errors.entry(c.camera).or_default() += c.retries.saturating_sub(prev) as u64;
                        }
                    }
                    let latest = latest_frame(&dir_for_thumb, &plan, p.shot_index, encoding);
                    daemon.update_view(&id, |v| {
                        v.frames_done = p.frames_done;
                        v.status = match p.state {
                            RunState::Paused => SessionStatus::Paused,
                            RunState::Aborted => SessionStatus::Aborted,
                            RunState::Failed => SessionStatus::Failed,
                            RunState::Complete => SessionStatus::Complete,
                            RunState::Starting | RunState::Running => SessionStatus::Running,
                        };
                        v.message = p.message.clone();
                        if latest.is_some() {
                            v.latest_frame = latest;
                        }
                        v.progress = Some(p);
                    });
                    if progress.changed().await.is_err() {
                        return;
                    }
                }
            })
        };
        let outcome = engine.run().await;
        drop(engine);
        let _ = forward.await;
        {
            let mut s = self.shared.sessions.lock().expect("lock");
            if let Some(slot) = s.get_mut(&id) {
                slot.control = None;
            }
        }
        self.release();
        if self.shared.shutting_down.load(Ordering::SeqCst) && matches!(outcome, Ok(RunOutcome::Aborted)) {
            // Shut down mid-session: record it as paused, to resume after restart.
            if let Ok(mut s) = Session::open(&dir) {
                s.manifest.status = SessionStatus::Paused;
                s.manifest.message = "the daemon shut down; resume to continue".into();
                let _ = s.write_manifest();
            }
        }
        let fresh = view_from_disk(&id, &dir);
        self.update_view(&id, |v| {
            if let Ok(f) = &fresh {
                v.status = f.status;
                v.frames_done = f.frames_done;
                v.resumable = f.resumable;
                v.message = f.message.clone();
            }
            v.active = false;
            if let Err(e) = &outcome {
                v.message = e.to_string();
            }
        });
        if matches!(outcome, Ok(RunOutcome::Complete)) {
            self.run_pipeline(&id, &dir, None).await;
        }
    }

    /// Runs the pipeline's stages (or only `only`) on a completed session.
    pub async fn run_pipeline(&self, id: &str, dir: &Path, only: Option<&str>) {
        let enabled = &self.shared.loaded.config.stages;
        if only.is_none() {
            for stage in STAGES {
                if enabled
                    .as_ref()
                    .is_some_and(|e| !e.iter().any(|n| n == stage.name))
                {
                    self.update_view(id, |v| {
                        set_stage(
                            v,
                            stage.name,
                            StageState::Disabled,
                            "not in the config's stages".into(),
                            None,
                        )
                    });
                }
            }
        }
        for stage in STAGES.iter().filter(|s| match only {
            Some(o) => o == s.name,
            None => enabled.as_ref().is_none_or(|e| e.iter().any(|n| n == s.name)),
        }) {
            let name = stage.name.to_string();
            self.update_view(id, |v| {
                set_stage(v, &name, StageState::Running, String::new(), None)
            });
            let started = Instant::now();
            let run = stage.run;
            let d = dir.to_path_buf();
            let result = tokio::task::spawn_blocking(move || run(&d))
                .await
                .unwrap_or_else(|e| Err(e.to_string()));
            let secs = started.elapsed().as_secs_f64();
            self.shared
                .metrics
                .stage_seconds
                .lock()
                .expect("lock")
                .insert(name.clone(), secs);
            let failed = result.is_err();
            self.update_view(id, |v| match result {
                Ok(msg) => set_stage(v, &name, StageState::Done, msg, Some(secs)),
                Err(msg) => set_stage(v, &name, StageState::Failed, msg, Some(secs)),
            });
            if failed {
                return;
            }
        }
    }

    /// Re-runs one stage of a session.
    pub fn rerun_stage(&self, id: &str, stage: &str) -> Result<SessionView, JobError> {
        if !STAGES.iter().any(|s| s.name == stage) {
            return Err(JobError::BadField {
                field: "stage".into(),
                message: format!(
                    "no stage {stage:?}; stages are {}",
                    STAGES.iter().map(|s| s.name).collect::<Vec<_>>().join(", ")
                ),
            });
        }
        let view = self.session(id)?;
        if view.status != SessionStatus::Complete || view.active {
            return Err(JobError::WrongState {
                id: id.into(),
                state: format!("{:?}", view.status).to_lowercase(),
                what: "stages run on a completed capture".into(),
            });
        }
        let dir = self.session_dir(id)?;
        let daemon = self.clone();
        let (id2, stage2) = (id.to_string(), stage.to_string());
        tokio::spawn(async move { daemon.run_pipeline(&id2, &dir, Some(&stage2)).await });
        self.session(id)
    }

    /// Calibration runs, newest first.
    pub fn calibration_runs(&self) -> Vec<CalibrationRun> {
        let runs = self.shared.calibration.lock().expect("lock");
        runs.iter().rev().map(|r| r.borrow().clone()).collect()
    }

    /// Starts a recalibration run of `kind` ("geometric" or "radiometric").
    pub fn start_calibration(&self, kind: &str) -> Result<CalibrationRun, JobError> {
        let Some(&(kind, file_name)) = CALIBRATION_KINDS.iter().find(|(k, _)| *k == kind) else {
            return Err(JobError::BadField {
                field: "kind".into(),
                message: format!("{kind:?}: expected geometric or radiometric"),
            });
        };
        let id = format!("{}-{kind}", stamp());
        self.claim(HardwareJob::Calibration { run: id.clone() })?;
        let n = self.shared.loaded.rig.cameras.len();
        let run = CalibrationRun {
            id: id.clone(),
            kind: kind.into(),
            state: StageState::Running,
            cameras_done: 0,
            cameras_total: n,
            frames_done: 0,
            frames_total: 0,
            started: session::now_rfc3339(),
            message: String::new(),
            file: None,
            result: Vec::new(),
            waiting_for_placement: None,
        };
        let tx = watch::channel(run.clone()).0;
        self.shared.calibration.lock().expect("lock").push(tx.clone());
        let daemon = self.clone();
        let handle = tokio::spawn(async move {
            let d2 = daemon.clone();
            let out = d2.shared.loaded.data_dir.join("calibration").join(&id);
            let tx2 = tx.clone();
            let r = if kind == "geometric" {
                geometric_run(&d2, &out, &id, &tx2).await
            } else {
                radiometric_run(&d2, &out, &tx2).await
            };
            tx.send_modify(|run| match r {
                Ok(message) => {
                    run.state = StageState::Done;
                    run.message = message;
                    run.file = Some(out.join(file_name));
                }
                Err(e) => {
                    run.state = StageState::Failed;
                    run.message = e;
                }
            });
            daemon.release();
        });
        self.shared.tasks.lock().expect("lock").push(handle);
        Ok(run)
    }

    /// A calibration run of `kind` by id.
    fn calibration_run(&self, kind: &str, id: &str) -> Result<CalibrationRun, JobError> {
        self.calibration_runs()
            .into_iter()
            .find(|r| r.id == id && r.kind == kind)
            .ok_or_else(|| JobError::NoRun {
                kind: kind.into(),
                id: id.into(),
            })
    }

    /// The operator confirms that the LED board stands at the placement run `id` waits for
    /// (`placement`, if given, must be that one); the run captures it.
    pub fn confirm_placement(&self, id: &str, placement: Option<usize>) -> Result<CalibrationRun, JobError> {
        let run = self.calibration_run("geometric", id)?;
        let mut waiting = self.shared.placement.lock().expect("lock");
        let Some(wait) = waiting.take_if(|w| w.run == id) else {
            return Err(JobError::WrongState {
                id: id.into(),
                state: format!("{:?}", run.state).to_lowercase(),
                what: "it is not waiting for a board placement".into(),
            });
        };
        if let Some(p) = placement.filter(|&p| p != wait.placement) {
            let expected = wait.placement;
            *waiting = Some(wait);
            return Err(JobError::BadField {
                field: "placement".into(),
                message: format!("the run waits for placement {expected}, not {p}"),
            });
        }
        drop(waiting);
        let _ = wait.confirm.send(());
        self.calibration_run("geometric", id)
    }

    /// Aborts a running calibration run: a geometric run stops before its next placement
    /// (at once if it is waiting for one), a radiometric run's capture after its shot.
    pub fn abort_calibration(&self, kind: &str, id: &str) -> Result<CalibrationRun, JobError> {
        let run = self.calibration_run(kind, id)?;
        if run.state != StageState::Running {
            return Err(JobError::WrongState {
                id: id.into(),
                state: format!("{:?}", run.state).to_lowercase(),
                what: "nothing to abort".into(),
            });
        }
        if kind == "geometric" {
            if let Some((run, a)) = self.shared.geometric_abort.lock().expect("lock").as_ref()
                && run == id
            {
                let _ = a.send(true);
            }
        } else if let Some(c) = self.shared.calibration_control.lock().expect("lock").as_ref() {
            c.abort();
        }
        self.calibration_run(kind, id)
    }

    /// Asks the operator for placement `k` and waits for the confirmation, or an abort.
    async fn wait_for_placement(
        &self,
        run: &str,
        request: PlacementRequest,
        tx: &watch::Sender<CalibrationRun>,
        mut abort: watch::Receiver<bool>,
    ) -> Result<(), String> {
        let k = request.placement;
        let (confirm, confirmed) = tokio::sync::oneshot::channel();
        *self.shared.placement.lock().expect("lock") = Some(PlacementWait {
            run: run.into(),
            placement: k,
            confirm,
        });
        tracing::info!(run, placement = k, description = %request.description, "waiting for the operator to place the LED board");
        tx.send_modify(|r| {
            r.message = format!(
                "waiting for the LED board at placement {k} of {}: {}; confirm with POST /api/calibration/geometric/{run}/placed",
                request.placements, request.description
            );
            r.waiting_for_placement = Some(request);
        });
        let result = tokio::select! {
            c = confirmed => c.map_err(|_| format!("placement {k}: the wait was dropped")),
            _ = abort.wait_for(|a| *a) => Err(format!("aborted while waiting for placement {k}")),
        };
        self.shared
            .placement
            .lock()
            .expect("lock")
            .take_if(|w| w.run == run);
        tx.send_modify(|r| {
            r.waiting_for_placement = None;
            r.message = match &result {
                Ok(()) => format!("capturing placement {k}"),
                Err(e) => e.clone(),
            };
        });
        result
    }

    /// Stops accepting hardware jobs and pauses running sessions after their current
    /// shot; waits for them to stop.
    pub async fn shutdown(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        let controls: Vec<CaptureControl> = {
            let s = self.shared.sessions.lock().expect("lock");
            s.values().filter_map(|slot| slot.control.clone()).collect()
        };
        for c in controls {
            c.abort();
        }
        if let Some(c) = self.shared.calibration_control.lock().expect("lock").as_ref() {
            c.abort();
        }
        if let Some((_, a)) = self.shared.geometric_abort.lock().expect("lock").as_ref() {
            let _ = a.send(true);
        }
        let tasks: Vec<_> = std::mem::take(&mut *self.shared.tasks.lock().expect("lock"));
        for t in tasks {
            let _ = t.await;
        }
    }
}

/// The backend a new capture records in its manifest: the config's, with a request's
/// frame size and seed for the sim (PTP cameras take everything from the config).
fn backend_spec(
    config: &BackendConfig,
    resolution: Option<[u32; 2]>,
    seed: Option<u64>,
) -> Result<BackendSpec, JobError> {
    Ok(match config.clone() {
        BackendConfig::Sim {
            resolution: default_resolution,
            supersample,
            seed: default_seed,
            ..
        } => {
            let resolution = resolution.unwrap_or(default_resolution);
            if resolution[0] == 0 || resolution[1] == 0 || resolution[0] > 4096 || resolution[1] > 4096 {
                return Err(JobError::BadField {
                    field: "resolution".into(),
                    message: format!("{resolution:?}: width and height must be 1..4096"),
                });
            }
            BackendSpec::Sim {
                seed: seed.unwrap_or(default_seed),
                resolution,
                supersample,
            }
        }
        BackendConfig::Ptp { ptp } => BackendSpec::Ptp { ptp },
    })
}

fn set_stage(v: &mut SessionView, name: &str, state: StageState, message: String, seconds: Option<f64>) {
    if let Some(s) = v.stages.iter_mut().find(|s| s.name == name) {
        s.state = state;
        s.message = message;
        s.seconds = seconds;
    }
}

fn pending_stages() -> Vec<StageView> {
    STAGES
        .iter()
        .map(|s| StageView {
            name: s.name.into(),
            state: StageState::Pending,
            message: String::new(),
            seconds: None,
        })
        .collect()
}

fn view_of(id: &str, session: &Session, active: bool) -> SessionView {
    let m = &session.manifest;
    SessionView {
        id: id.into(),
        paint: m.paint.clone(),
        sample: m.sample.clone(),
        status: m.status,
        active,
        resumable: !active && m.status != SessionStatus::Complete,
        frames_done: session.journal.records().len(),
        frames_total: session.plan.frame_count(),
        progress: None,
        stages: pending_stages(),
        latest_frame: None,
        message: m.message.clone(),
        started: m.started.clone(),
    }
}

fn view_from_disk(id: &str, dir: &Path) -> Result<SessionView, String> {
    let manifest = session::read_manifest(dir).map_err(|e| e.to_string())?;
    let journal = crate::capture::journal::Journal::read_only(&dir.join(session::JOURNAL_FILE))
        .map_err(|e| e.to_string())?;
    let plan = manifest.capture_plan();
    Ok(SessionView {
        id: id.into(),
        paint: manifest.paint.clone(),
        sample: manifest.sample.clone(),
        status: manifest.status,
        active: false,
        resumable: manifest.status != SessionStatus::Complete,
        frames_done: journal.records().len(),
        frames_total: plan.frame_count(),
        progress: None,
        stages: pending_stages(),
        latest_frame: None,
        message: manifest.message.clone(),
        started: manifest.started,
    })
}

/// Artifact path of the newest frame on disk, for the dashboard's thumbnail: the first
/// camera's frame of the shot at `shot_index`, or of the shot before while that one is
/// still being written.
fn latest_frame(
    dir: &Path,
    plan: &crate::plan::CapturePlan,
    shot_index: usize,
    encoding: crate::dome::ImageEncoding,
) -> Option<String> {
    (shot_index.saturating_sub(1)..=shot_index)
        .rev()
        .filter_map(|i| plan.shot_at(crate::plan::ShotIndex(i)))
        .filter_map(|shot| plan.frames_of(shot).next())
        .find(|frame| session::frame_path(dir, frame, encoding).is_file())
        .map(|frame| format!("{}/{frame}.{}", session::FRAMES_DIR, encoding.extension()))
}

/// The kinds of calibration run, and the file each writes in its run directory (and in a
/// session's `calibration/` when it is in force).
pub const CALIBRATION_KINDS: &[(&str, &str)] = &[
    ("geometric", "geometric.toml"),
    ("radiometric", "radiometric.toml"),
];

/// The paint in front of the standards during a radiometric calibration capture.
pub const RADIOMETRIC_CAPTURE_PAINT: &str = "silver-metallic";

/// Radiometric recalibration: a calibration capture of the full plan on the daemon's
/// backend, then response curves, black levels and loop exposures learnt from the four
/// standards in it, written to `out/radiometric.toml`.
async fn radiometric_run(
    daemon: &Daemon,
    out: &Path,
    tx: &watch::Sender<CalibrationRun>,
) -> Result<String, String> {
    let loaded = daemon.config();
    let backend = backend_spec(&loaded.config.backend, None, None).map_err(|e| e.to_string())?;
    let manifest = capture::new_manifest(
        loaded.rig.clone(),
        RADIOMETRIC_CAPTURE_PAINT,
        "radiometric calibration",
        backend,
        CameraFailurePolicy::Stop,
    );
    let dome = Arc::new(capture::dome_for(&manifest).await.map_err(|e| e.to_string())?);
    let settings = capture::settings_for(&manifest);
    let control = CaptureControl::default();
    *daemon.shared.calibration_control.lock().expect("lock") = Some(control.clone());
    let cameras = loaded.rig.cameras.len();
    // The standards are located through the geometric calibration in force, if any.
    let options = crate::radiometry::CalibrateOptions {
        geometry: daemon
            .in_force("geometric")
            .map_or(GeometrySource::Session, |(_, file)| GeometrySource::File(file)),
        ..Default::default()
    };
    let done = super::recalibration::recalibrate_radiometric(
        dome,
        manifest,
        settings,
        out,
        &options,
        control,
        |p| {
            tx.send_modify(|run| {
                run.frames_done = p.frames_done;
                run.frames_total = p.frames_total;
                run.message = format!(
                    "calibration capture: loop {} flash {}, {:.1} frames/s",
                    p.exposure_loop, p.flash, p.frames_per_second
                );
            })
        },
    )
    .await;
    *daemon.shared.calibration_control.lock().expect("lock") = None;
    let done = done.map_err(|e| e.to_string())?;
    let c = &done.report.calibration;
    tx.send_modify(|run| {
        run.cameras_done = cameras;
        run.message.clear();
    });
    Ok(format!(
        "{} frames captured; {}",
        done.frames,
        crate::radiometry::calibration_summary(c, &done.file)
    ))
}

/// The LED target the daemon's recalibration uses, built in.
pub const LED_TARGET_TOML: &str = include_str!("../../calibration/led-target-11x11.toml");

/// Placements of the LED board in a geometric recalibration.
pub const LED_PLACEMENTS: usize = 13;

/// Geometric recalibration: every camera photographs the LED board in darkness at each
/// placement, the frames are solved, every camera graded, and the calibration file written
/// to `out/geometric.toml`. The simulated dome places the board itself; on PTP cameras the
/// run waits at each placement for the operator to place the board and confirm it
/// ([`Daemon::confirm_placement`]), and simulated PTP cameras then see it there.
async fn geometric_run(
    daemon: &Daemon,
    out: &Path,
    id: &str,
    tx: &watch::Sender<CalibrationRun>,
) -> Result<String, String> {
    let loaded = daemon.config();
    let target = LedTarget::from_toml(LED_TARGET_TOML, Path::new("calibration/led-target-11x11.toml"))
        .map_err(|e| e.to_string())?;
    let poses = crate::calibration::procedure::suggested_placements();
    let options = crate::calibration::procedure::ProcedureOptions::default();
    let cameras = loaded.rig.cameras.len();
    let spec = super::recalibration::LedRun {
        rig: &loaded.rig,
        target: &target,
        placements: LED_PLACEMENTS,
        out,
        options: &options,
    };
    let progress = |p: super::recalibration::LedProgress| {
        tx.send_modify(|run| {
            run.cameras_done = p.frames_done / LED_PLACEMENTS.max(1);
            run.frames_done = p.frames_done;
            run.frames_total = p.frames_total;
        })
    };
    let done = match loaded.config.backend.clone() {
        BackendConfig::Sim {
            supersample,
            seed,
            led_resolution,
            ..
        } => {
            let paint = Paint::preset("silver-metallic").expect("preset exists");
            let config = SimConfig {
                seed,
                resolution: (led_resolution[0], led_resolution[1]),
                supersample,
                ..SimConfig::default()
            };
            let dome = crate::dome::sim::SimDome::new(loaded.rig.clone(), &paint, config);
            super::recalibration::recalibrate_geometric(
                &dome,
                spec,
                |k| {
                    dome.place_board(Some((target.clone(), poses[k])));
                    Ok(())
                },
                progress,
            )
            .await
        }
        BackendConfig::Ptp { ptp } => {
            let opened = crate::dome::ptp::spec::open_ptp_dome(
                &loaded.rig,
                &ptp,
                RADIOMETRIC_CAPTURE_PAINT,
                crate::dome::ptp::client::ClientConfig::default(),
            )
            .await
            .map_err(|e| e.to_string())?;
            for (device, reason) in &opened.failed {
                tracing::warn!(device, reason, "PTP device not opened");
            }
            let board = opened.board.clone();
            let (abort, aborted) = watch::channel(false);
            if daemon.shared.shutting_down.load(Ordering::SeqCst) {
                let _ = abort.send(true);
            }
            *daemon.shared.geometric_abort.lock().expect("lock") = Some((id.to_string(), abort));
            let place = |k: usize| {
                let (daemon, tx, run) = (daemon.clone(), tx.clone(), id.to_string());
                let (board, target, pose, aborted) =
                    (board.clone(), target.clone(), poses[k], aborted.clone());
                async move {
                    let request = PlacementRequest {
                        placement: k,
                        placements: LED_PLACEMENTS,
                        description: super::recalibration::placement_description(k, &pose),
                    };
                    daemon.wait_for_placement(&run, request, &tx, aborted).await?;
                    if let Some(b) = &board {
                        b.place(Some((target, pose)));
                    }
                    Ok(())
                }
            };
            let done =
                super::recalibration::recalibrate_geometric_placed(&opened.dome, spec, place, progress).await;
            *daemon.shared.geometric_abort.lock().expect("lock") = None;
            if let Some(b) = &board {
                b.place(None);
            }
            done
        }
    }
    .map_err(|e| e.to_string())?;
    let leds_total = target.rows * target.cols * LED_PLACEMENTS;
    let results: Vec<CameraCalibrationResult> = done
        .run
        .cameras
        .iter()
        .map(|q| CameraCalibrationResult {
            camera: q.camera,
            leds_found: q.leds_found.iter().sum(),
            leds_total,
            rms_px: q.rms_px,
            good: q.is_good(),
            flags: q.flags.iter().map(|f| f.to_string()).collect(),
        })
        .collect();
    let flagged = results.iter().filter(|r| !r.good).count();
    tx.send_modify(|run| {
        run.cameras_done = cameras;
        run.result = results;
    });
    Ok(format!(
        "{} of {cameras} cameras calibrated, {flagged} flagged; RMS {:.4} px over {} LEDs; {}",
        done.run.calibration.cameras.len(),
        done.run.calibration.rms_px,
        done.run.calibration.point_count,
        done.file.display()
    ))
}
