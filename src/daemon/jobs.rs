//! Sessions, calibration runs and the processing pipeline, as the daemon tracks them.
//!
//! The dome is one resource: a capture and a calibration run never overlap; a second
//! hardware job is refused ([`JobError::Busy`]). After a capture completes, the pipeline
//! ([`crate::pipeline`]) runs its stages in order, each reading from and writing to the
//! session directory, so each can be retried alone.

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

/// A stage's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageState {
    Pending,
    Running,
    Done,
    Failed,
    /// Left out of the pipeline by the config's `stages`.
    Disabled,
}

/// The stage states of a session, kept in `SESSION/stages.json` so that they survive a
/// restart of the daemon.
pub const STAGES_FILE: &str = crate::pipeline::STAGE_STATES_FILE;

#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct StageView {
    pub name: String,
    pub state: StageState,
    pub message: String,
    pub seconds: Option<f64>,
    /// What makes a finished stage's result doubtful (e.g. a radiometric calibration
    /// that did not converge).
    #[serde(default)]
    pub warnings: Vec<String>,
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
    /// Whether its pipeline stages are running (or about to) now.
    pub processing: bool,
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
    pub kind: CalibrationKind,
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
    NoRun { kind: CalibrationKind, id: String },
    #[error("session {id} is {state}: {what}")]
    WrongState { id: String, state: String, what: String },
    #[error("{field}: {message}")]
    BadField { field: String, message: String },
    #[error("{0}")]
    NotAvailable(String),
    #[error("the daemon is shutting down")]
    ShuttingDown,
    #[error(
        "the data directory's disk is full: {free_mb} MB free, a new session needs at least {needed_mb} MB"
    )]
    DiskFull { free_mb: u64, needed_mb: u64 },
    /// Another process holds the session, the data directory or the dome.
    #[error("{0}")]
    Locked(String),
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
    /// Held for the daemon's life: one daemon per data directory, and one process per
    /// real dome.
    _locks: Vec<crate::capture::Lock>,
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
    /// Set once on shutdown; ends event streams.
    shutdown: watch::Sender<bool>,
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
    /// Refused while another process serves the data directory or, for real cameras,
    /// drives the dome.
    pub fn new(loaded: LoadedConfig) -> Result<Daemon, JobError> {
        let mut locks =
            vec![crate::capture::Lock::data_dir(&loaded.data_dir, "paintdome serve").map_err(lock_error)?];
        if let BackendConfig::Ptp { ptp } = &loaded.config.backend
            && ptp.sim_config().is_none()
        {
            locks.push(crate::capture::Lock::dome(&loaded.rig.name, "paintdome serve").map_err(lock_error)?);
        }
        let d = Daemon {
            shared: Arc::new(Shared {
                loaded,
                _locks: locks,
                started: Instant::now(),
                sessions: Mutex::new(BTreeMap::new()),
                hardware: Mutex::new(None),
                calibration: Mutex::new(Vec::new()),
                calibration_control: Mutex::new(None),
                geometric_abort: Mutex::new(None),
                placement: Mutex::new(None),
                shutting_down: AtomicBool::new(false),
                shutdown: watch::channel(false).0,
                tasks: Mutex::new(Vec::new()),
                metrics: Metrics::default(),
            }),
        };
        d.scan_sessions();
        d.scan_calibrations();
        Ok(d)
    }

    /// Lists the calibration runs already in the data directory (those that wrote a
    /// `geometric.toml` or `radiometric.toml`), oldest first.
    fn scan_calibrations(&self) {
        let dir = self.shared.loaded.data_dir.join("calibration");
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        let mut runs: Vec<(String, CalibrationKind, PathBuf)> = entries
            .flatten()
            .flat_map(|e| {
                let id = e.file_name().to_string_lossy().into_owned();
                CalibrationKind::ALL
                    .into_iter()
                    .map(move |kind| (id.clone(), kind, e.path().join(kind.file_name())))
            })
            .filter(|(_, _, f)| f.is_file())
            .collect();
        runs.sort();
        let cameras = self.shared.loaded.rig.cameras.len();
        let mut list = lock(&self.shared.calibration);
        for (id, kind, file) in runs {
            let loaded = if kind == CalibrationKind::Geometric {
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
                    kind,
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

    /// The calibration of `kind` in force: the newest successful run's id and file.
    pub fn in_force(&self, kind: CalibrationKind) -> Option<(String, PathBuf)> {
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
        lock(&self.shared.hardware).clone()
    }

    fn sessions_dir(&self) -> PathBuf {
        self.shared.loaded.data_dir.join("sessions")
    }

    fn scan_sessions(&self) {
        let Ok(entries) = std::fs::read_dir(self.sessions_dir()) else {
            return;
        };
        let mut sessions = lock(&self.shared.sessions);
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
        let s = lock(&self.shared.sessions);
        let mut v: Vec<SessionView> = s.values().map(|slot| slot.view.borrow().clone()).collect();
        v.sort_by(|a, b| b.id.cmp(&a.id));
        v
    }

    pub fn session(&self, id: &str) -> Result<SessionView, JobError> {
        let s = lock(&self.shared.sessions);
        s.get(id)
            .map(|slot| slot.view.borrow().clone())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    /// A receiver of a session's view, for server-sent events.
    pub fn watch_session(&self, id: &str) -> Result<watch::Receiver<SessionView>, JobError> {
        let s = lock(&self.shared.sessions);
        s.get(id)
            .map(|slot| slot.view.subscribe())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    pub fn session_dir(&self, id: &str) -> Result<PathBuf, JobError> {
        let s = lock(&self.shared.sessions);
        s.get(id)
            .map(|slot| slot.dir.clone())
            .ok_or_else(|| JobError::NoSession(id.into()))
    }

    /// Becomes `true` when the daemon starts shutting down.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shared.shutdown.subscribe()
    }

    /// Claims the dome for `job`; the lease releases it when dropped.
    fn claim(&self, job: HardwareJob) -> Result<DomeLease, JobError> {
        if self.shared.shutting_down.load(Ordering::SeqCst) {
            return Err(JobError::ShuttingDown);
        }
        let mut h = lock(&self.shared.hardware);
        if let Some(current) = h.as_ref() {
            return Err(JobError::Busy(current.clone()));
        }
        *h = Some(job);
        Ok(DomeLease {
            shared: self.shared.clone(),
        })
    }

    /// Starts a new capture session on the daemon's rig and backend. Blocking (file
    /// system): the API calls it off the async runtime.
    pub fn start_session(&self, req: NewSession) -> Result<SessionView, JobError> {
        let (paint_name, library_text) = self.request_paint(&req.paint)?;
        let backend = backend_spec(&self.shared.loaded.config.backend, req.resolution, req.seed)?;
        let sample = req.sample.clone().unwrap_or_default();
        if sample.len() > 200 {
            return Err(JobError::BadField {
                field: "sample".into(),
                message: "at most 200 characters".into(),
            });
        }
        let id = {
            let sessions = lock(&self.shared.sessions);
            let base = format!("{}-{paint_name}", stamp());
            let mut id = base.clone();
            let mut n = 2;
            while sessions.contains_key(&id) || self.sessions_dir().join(&id).exists() {
                id = format!("{base}-{n}");
                n += 1;
            }
            id
        };
        let policy = req
            .on_camera_failure
            .unwrap_or(self.shared.loaded.config.defaults.on_camera_failure);
        let dir = self.sessions_dir().join(&id);
        // A library paint is copied into the session, which then renders its own copy.
        let paint = match &library_text {
            Some(_) => crate::capture::session::SessionLayout::new(&dir)
                .paint_copy()
                .display()
                .to_string(),
            None => paint_name.clone(),
        };
        let mut manifest =
            capture::new_manifest(self.shared.loaded.rig.clone(), &paint, &sample, backend, policy);
        self.check_free_space(&manifest)?;
        let lease = self.claim(HardwareJob::Capture { session: id.clone() })?;
        let in_force: Vec<(CalibrationKind, &str, String, PathBuf)> = CalibrationKind::ALL
            .into_iter()
            .filter_map(|kind| {
                self.in_force(kind)
                    .map(|(run, file)| (kind, kind.file_name(), run, file))
            })
            .collect();
        if !in_force.is_empty() {
            manifest.calibration = in_force
                .iter()
                .map(|(kind, _, run, _)| format!("{kind} {run}"))
                .collect::<Vec<_>>()
                .join(", ");
        }
        // Session::create leaves nothing behind when it fails; what follows it is undone
        // here, so no half-made session stays.
        let session = Session::create(&dir, manifest).map_err(|e| self.session_error(e))?;
        let layout = crate::capture::session::SessionLayout::new(&dir);
        let copied = (|| {
            let storage = DiskStorage::new();
            if let Some(text) = &library_text {
                crate::capture::storage::Storage::write_durable(
                    &storage,
                    &layout.paint_copy(),
                    text.as_bytes(),
                )
                .map_err(|e| self.io_job_error(&e, "writing the session's paint"))?;
            }
            // The session keeps a copy of each calibration in force, which its stages read.
            for (_, name, _, file) in &in_force {
                let bytes = std::fs::read(file)
                    .map_err(|e| JobError::Internal(format!("reading {}: {e}", file.display())))?;
                crate::capture::storage::Storage::write_durable(
                    &storage,
                    &layout.calibration_dir().join(name),
                    &bytes,
                )
                .map_err(|e| self.io_job_error(&e, "copying the calibration in force"))?;
            }
            Ok(())
        })();
        if let Err(e) = copied {
            drop(session);
            let _ = std::fs::remove_dir_all(&dir);
            return Err(e);
        }
        let view = view_of(&id, &session, true);
        let control = CaptureControl::default();
        lock(&self.shared.sessions).insert(
            id.clone(),
            SessionSlot {
                dir,
                control: Some(control.clone()),
                view: watch::channel(view.clone()).0,
            },
        );
        self.spawn_capture(id, session, control, lease);
        Ok(view)
    }

    /// Refuses a new session (507) while the data directory has less free space than the
    /// config's `limits.min_free_mb`, or than the plan's first shot needs.
    fn check_free_space(&self, manifest: &capture::SessionManifest) -> Result<(), JobError> {
        let settings = capture::settings_for(manifest);
        let shot = settings
            .expected_frame_bytes
            .saturating_mul(u64::from(manifest.plan.cameras));
        let needed = self
            .shared
            .loaded
            .config
            .limits
            .min_free_mb
            .saturating_mul(1 << 20)
            .max(shot);
        let free = fs4::available_space(&self.shared.loaded.data_dir)
            .map_err(|e| JobError::Internal(format!("free space of the data directory: {e}")))?;
        if free < needed {
            return Err(JobError::DiskFull {
                free_mb: free >> 20,
                needed_mb: needed.div_ceil(1 << 20),
            });
        }
        Ok(())
    }

    /// The paint a request names: a preset (its name), or a paint of the daemon's library
    /// (`DATA_DIR/paints/NAME.toml`: its name and text). Never a path.
    fn request_paint(&self, name: &str) -> Result<(String, Option<String>), JobError> {
        if crate::model::Paint::preset(name).is_some() {
            return Ok((name.to_string(), None));
        }
        let bad = |message: String| JobError::BadField {
            field: "paint".into(),
            message,
        };
        if check_paint_name(name).is_err() {
            return Err(bad(format!(
                "{name:?} is not a paint name: name a preset ({}) or a paint of the library (GET /api/paints), never a path",
                crate::model::Paint::PRESETS.join(", ")
            )));
        }
        let file = self.paints_dir().join(format!("{name}.toml"));
        let text = match read_limited(&file, crate::daemon::api::MAX_BODY_BYTES as u64) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(bad(format!(
                    "no paint {name:?}: not a preset ({}) and not in the paint library (PUT /api/paints/{name} adds it)",
                    crate::model::Paint::PRESETS.join(", ")
                )));
            }
            Err(e) => return Err(bad(format!("library paint {name:?} cannot be read: {e}"))),
        };
        library_paint(name, &text).map_err(|e| bad(e.to_string()))?;
        Ok((name.to_string(), Some(text)))
    }

    /// A session error as a job error: a full disk (507) and a held lock (409) are told
    /// apart.
    fn session_error(&self, e: crate::capture::session::SessionError) -> JobError {
        use crate::capture::session::SessionError;
        if e.is_disk_full() {
            return self.disk_full();
        }
        match e {
            SessionError::Locked(l) => lock_error(l),
            e => JobError::Internal(e.to_string()),
        }
    }

    fn disk_full(&self) -> JobError {
        JobError::DiskFull {
            free_mb: fs4::available_space(&self.shared.loaded.data_dir).unwrap_or(0) >> 20,
            needed_mb: self.shared.loaded.config.limits.min_free_mb,
        }
    }

    /// An I/O error of the data directory; a full disk becomes [`JobError::DiskFull`].
    fn io_job_error(&self, e: &std::io::Error, what: &str) -> JobError {
        if crate::capture::storage::is_disk_full(e) {
            self.disk_full()
        } else {
            JobError::Internal(format!("{what}: {e}"))
        }
    }

    fn paints_dir(&self) -> PathBuf {
        self.shared.loaded.data_dir.join(PAINTS_DIR)
    }

    /// The paints of the library, by name.
    pub fn library_paints(&self) -> Result<Vec<LibraryPaint>, JobError> {
        let mut out = Vec::new();
        let Ok(entries) = std::fs::read_dir(self.paints_dir()) else {
            return Ok(out);
        };
        for e in entries.flatten() {
            let file_name = e.file_name().to_string_lossy().into_owned();
            let Some(name) = file_name.strip_suffix(".toml") else {
                continue;
            };
            if check_paint_name(name).is_err() || !e.file_type().is_ok_and(|t| t.is_file()) {
                continue;
            }
            let bytes = e.metadata().map_or(0, |m| m.len());
            out.push(LibraryPaint {
                name: name.to_string(),
                bytes,
            });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }

    /// Validates and stores a paint in the library; whether it is new.
    pub fn store_paint(&self, name: &str, text: &str) -> Result<(bool, LibraryPaint), JobError> {
        check_paint_name(name).map_err(|message| JobError::BadField {
            field: "name".into(),
            message,
        })?;
        if crate::model::Paint::preset(name).is_some() {
            return Err(JobError::BadField {
                field: "name".into(),
                message: format!("{name:?} is a preset's name"),
            });
        }
        library_paint(name, text).map_err(|e| JobError::BadField {
            field: "body".into(),
            message: e.to_string(),
        })?;
        let file = self.paints_dir().join(format!("{name}.toml"));
        let created = std::fs::symlink_metadata(&file).is_err();
        let storage = DiskStorage::new();
        crate::capture::storage::Storage::write_durable(&storage, &file, text.as_bytes())
            .and_then(|()| crate::capture::storage::Storage::sync_dir(&storage, &self.paints_dir()))
            .map_err(|e| self.io_job_error(&e, "storing the paint"))?;
        Ok((
            created,
            LibraryPaint {
                name: name.into(),
                bytes: text.len() as u64,
            },
        ))
    }

    /// Resumes a session that is not complete and not running.
    pub fn resume_session(&self, id: &str) -> Result<SessionView, JobError> {
        let view = self.session(id)?;
        if view.active {
            // A paused run: let it go on.
            let control = lock(&self.shared.sessions)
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
        let lease = self.claim(HardwareJob::Capture { session: id.into() })?;
        let dir = self.session_dir(id)?;
        let session = Session::open(&dir).map_err(|e| self.session_error(e))?;
        let control = CaptureControl::default();
        {
            let mut s = lock(&self.shared.sessions);
            if let Some(slot) = s.get_mut(id) {
                slot.control = Some(control.clone());
            }
        }
        self.spawn_capture(id.to_string(), session, control, lease);
        self.session(id)
    }

    /// Pauses (after the current shot) or aborts a running session.
    pub fn control_session(&self, id: &str, pause: bool) -> Result<SessionView, JobError> {
        let control = {
            let s = lock(&self.shared.sessions);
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
        let s = lock(&self.shared.sessions);
        if let Some(slot) = s.get(id) {
            slot.view.send_modify(f);
        }
    }

    /// Runs the capture of `session` under `control`, which the session's slot already
    /// holds: pause, abort and shutdown act on it from this instant, before the dome is
    /// even open.
    fn spawn_capture(&self, id: String, session: Session, control: CaptureControl, lease: DomeLease) {
        if self.shared.shutting_down.load(Ordering::SeqCst) {
            control.abort();
        }
        self.update_view(&id, |v| {
            v.active = true;
            v.resumable = false;
            v.status = SessionStatus::Running;
            v.message.clear();
        });
        let daemon = self.clone();
        let handle = tokio::spawn(async move {
            let run = daemon.clone().run_capture(id.clone(), session, control, lease);
            if let Err(panic) = futures::FutureExt::catch_unwind(std::panic::AssertUnwindSafe(run)).await {
                // The lease was dropped while unwinding: the dome is free again.
                let what = panic_message(panic.as_ref());
                tracing::error!(session = %id, panic = %what, "the capture job panicked");
                daemon.clear_control(&id);
                daemon.update_view(&id, |v| {
                    v.active = false;
                    v.processing = false;
                    v.resumable = v.status != SessionStatus::Complete;
                    v.message = format!("the capture job failed ({what}); resume to continue");
                });
            }
        });
        lock(&self.shared.tasks).push(handle);
    }

    async fn run_capture(self, id: String, session: Session, control: CaptureControl, lease: DomeLease) {
        let dir = session.dir.clone();
        let dome = match capture::dome_for(&session.manifest).await {
            Ok(d) => Arc::new(d),
            Err(e) => {
                drop(lease);
                self.update_view(&id, |v| {
                    v.active = false;
                    v.resumable = true;
                    v.message = e.to_string();
                });
                self.clear_control(&id);
                return;
            }
        };
        let settings = capture::settings_for(&session.manifest);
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
                        let mut errors = lock(&m.camera_errors);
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
        self.clear_control(&id);
        drop(lease);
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
            v.processing = matches!(outcome, Ok(RunOutcome::Complete));
            if let Err(e) = &outcome {
                v.message = e.to_string();
            }
        });
        if matches!(outcome, Ok(RunOutcome::Complete)) {
            self.run_pipeline(&id, &dir, None).await;
        }
    }

    fn clear_control(&self, id: &str) {
        let mut s = lock(&self.shared.sessions);
        if let Some(slot) = s.get_mut(id) {
            slot.control = None;
        }
    }

    /// Runs the pipeline's stages (or only `only`) on a completed session. Each state
    /// change is written to the session's [`STAGES_FILE`].
    pub async fn run_pipeline(&self, id: &str, dir: &Path, only: Option<crate::pipeline::StageName>) {
        self.update_view(id, |v| v.processing = true);
        let enabled = &self.shared.loaded.config.stages;
        let is_enabled = |name: &str| enabled.as_ref().is_none_or(|e| e.iter().any(|n| n == name));
        if only.is_none() {
            for stage in &crate::pipeline::STAGES {
                if !is_enabled(stage.name.as_str()) {
                    self.set_stage(
                        id,
                        dir,
                        stage.name.as_str(),
                        StageState::Disabled,
                        "not in the config's stages".into(),
                        None,
                    )
                    .await;
                }
            }
        }
        for stage in crate::pipeline::STAGES.iter().filter(|s| match only {
            Some(o) => o == s.name,
            None => is_enabled(s.name.as_str()),
        }) {
            if self.shared.shutting_down.load(Ordering::SeqCst) {
                break;
            }
            let name = stage.name.to_string();
            self.set_stage(id, dir, &name, StageState::Running, String::new(), None)
                .await;
            let started = Instant::now();
            let run = stage.run;
            let layout = crate::pipeline::SessionLayout::new(dir);
            let result = tokio::task::spawn_blocking(move || run(&layout).map_err(|e| e.to_string()))
                .await
                .unwrap_or_else(|e| Err(format!("the stage panicked: {e}")));
            let secs = started.elapsed().as_secs_f64();
            lock(&self.shared.metrics.stage_seconds).insert(name.clone(), secs);
            let failed = result.is_err();
            match result {
                Ok(report) => {
                    for w in &report.warnings {
                        tracing::warn!(session = id, stage = %name, "{w}");
                    }
                    let warnings = report.warnings;
                    self.update_view(id, |v| {
                        if let Some(s) = v.stages.iter_mut().find(|s| s.name == name) {
                            s.warnings = warnings;
                        }
                    });
                    self.set_stage(id, dir, &name, StageState::Done, report.summary, Some(secs))
                        .await
                }
                Err(msg) => {
                    self.set_stage(id, dir, &name, StageState::Failed, msg, Some(secs))
                        .await
                }
            }
            if failed {
                break;
            }
        }
        self.update_view(id, |v| v.processing = false);
    }

    /// Sets a stage's state in the view and in the session's [`STAGES_FILE`].
    async fn set_stage(
        &self,
        id: &str,
        dir: &Path,
        name: &str,
        state: StageState,
        message: String,
        seconds: Option<f64>,
    ) {
        let mut stages = Vec::new();
        self.update_view(id, |v| {
            set_stage(v, name, state, message, seconds);
            stages = v.stages.clone();
        });
        let file = crate::capture::session::SessionLayout::new(dir).stage_states();
        let written = tokio::task::spawn_blocking(move || {
            let json = serde_json::to_vec_pretty(&stages).expect("stage views serialise");
            crate::capture::storage::Storage::write_durable(&DiskStorage::new(), &file, &json)
        })
        .await;
        if let Ok(Err(e)) | Err(e) = written.map_err(std::io::Error::other) {
            tracing::warn!(session = id, error = %e, "cannot record the stage states");
        }
    }

    /// Re-runs one stage of a session.
    pub fn rerun_stage(&self, id: &str, stage: &str) -> Result<SessionView, JobError> {
        let stage: crate::pipeline::StageName =
            stage
                .parse()
                .map_err(|e: crate::pipeline::UnknownStage| JobError::BadField {
                    field: "stage".into(),
                    message: e.to_string(),
                })?;
        let dir = {
            let s = lock(&self.shared.sessions);
            let slot = s.get(id).ok_or_else(|| JobError::NoSession(id.into()))?;
            let (status, active, processing) = {
                let v = slot.view.borrow();
                (v.status, v.active, v.processing)
            };
            if status != SessionStatus::Complete || active {
                return Err(JobError::WrongState {
                    id: id.into(),
                    state: format!("{status:?}").to_lowercase(),
                    what: "stages run on a completed capture".into(),
                });
            }
            if processing {
                return Err(JobError::WrongState {
                    id: id.into(),
                    state: "processing".into(),
                    what: "its stages are running; wait for them".into(),
                });
            }
            // Claimed under the lock, so two reruns never run at once.
            slot.view.send_modify(|v| v.processing = true);
            slot.dir.clone()
        };
        let daemon = self.clone();
        let id2 = id.to_string();
        let handle = tokio::spawn(async move { daemon.run_pipeline(&id2, &dir, Some(stage)).await });
        lock(&self.shared.tasks).push(handle);
        self.session(id)
    }

    /// Calibration runs, newest first.
    pub fn calibration_runs(&self) -> Vec<CalibrationRun> {
        let runs = lock(&self.shared.calibration);
        runs.iter().rev().map(|r| r.borrow().clone()).collect()
    }

    /// Starts a recalibration run of `kind`.
    pub fn start_calibration(&self, kind: CalibrationKind) -> Result<CalibrationRun, JobError> {
        let file_name = kind.file_name();
        let id = format!("{}-{kind}", stamp());
        let lease = self.claim(HardwareJob::Calibration { run: id.clone() })?;
        let n = self.shared.loaded.rig.cameras.len();
        let run = CalibrationRun {
            id: id.clone(),
            kind,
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
        lock(&self.shared.calibration).push(tx.clone());
        let daemon = self.clone();
        let handle = tokio::spawn(async move {
            let d2 = daemon.clone();
            let out = d2.shared.loaded.data_dir.join("calibration").join(&id);
            let tx2 = tx.clone();
            let run = async {
                if kind == CalibrationKind::Geometric {
                    geometric_run(&d2, &out, &id, &tx2).await
                } else {
                    radiometric_run(&d2, &out, &tx2).await
                }
            };
            let r = futures::FutureExt::catch_unwind(std::panic::AssertUnwindSafe(run))
                .await
                .unwrap_or_else(|panic| {
                    Err(format!(
                        "the calibration job failed ({})",
                        panic_message(panic.as_ref())
                    ))
                });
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
            drop(lease);
        });
        lock(&self.shared.tasks).push(handle);
        Ok(run)
    }

    /// A calibration run of `kind` by id.
    fn calibration_run(&self, kind: CalibrationKind, id: &str) -> Result<CalibrationRun, JobError> {
        self.calibration_runs()
            .into_iter()
            .find(|r| r.id == id && r.kind == kind)
            .ok_or_else(|| JobError::NoRun { kind, id: id.into() })
    }

    /// The operator confirms that the LED board stands at the placement run `id` waits for
    /// (`placement`, if given, must be that one); the run captures it.
    pub fn confirm_placement(&self, id: &str, placement: Option<usize>) -> Result<CalibrationRun, JobError> {
        let run = self.calibration_run(CalibrationKind::Geometric, id)?;
        let mut waiting = lock(&self.shared.placement);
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
        self.calibration_run(CalibrationKind::Geometric, id)
    }

    /// Aborts a running calibration run: a geometric run stops before its next placement
    /// (at once if it is waiting for one), a radiometric run's capture after its shot.
    pub fn abort_calibration(&self, kind: CalibrationKind, id: &str) -> Result<CalibrationRun, JobError> {
        let run = self.calibration_run(kind, id)?;
        if run.state != StageState::Running {
            return Err(JobError::WrongState {
                id: id.into(),
                state: format!("{:?}", run.state).to_lowercase(),
                what: "nothing to abort".into(),
            });
        }
        if kind == CalibrationKind::Geometric {
            if let Some((run, a)) = lock(&self.shared.geometric_abort).as_ref()
                && run == id
            {
                let _ = a.send(true);
            }
        } else if let Some(c) = lock(&self.shared.calibration_control).as_ref() {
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
        *lock(&self.shared.placement) = Some(PlacementWait {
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
        lock(&self.shared.placement).take_if(|w| w.run == run);
        tx.send_modify(|r| {
            r.waiting_for_placement = None;
            r.message = match &result {
                Ok(()) => format!("capturing placement {k}"),
                Err(e) => e.clone(),
            };
        });
        result
    }

    /// Stops accepting jobs, ends event streams, and pauses running sessions after their
    /// current shot; waits for the jobs to stop, at most `limits.shutdown_seconds` (a
    /// stage still running then is left: it is recorded as running and shown as
    /// interrupted after a restart).
    pub async fn shutdown(&self) {
        self.begin_shutdown();
        let tasks: Vec<_> = std::mem::take(&mut *lock(&self.shared.tasks));
        let limit = std::time::Duration::from_secs(self.shared.loaded.config.limits.shutdown_seconds);
        let all = futures::future::join_all(tasks);
        if tokio::time::timeout(limit, all).await.is_err() {
            tracing::warn!(
                seconds = limit.as_secs(),
                "jobs still running at the shutdown limit; exiting anyway"
            );
        }
    }

    /// The first, immediate part of [`Daemon::shutdown`]: refuse new jobs, abort running
    /// captures and calibration runs (they stop after the current shot), end event streams.
    pub fn begin_shutdown(&self) {
        self.shared.shutting_down.store(true, Ordering::SeqCst);
        self.shared.shutdown.send_replace(true);
        let controls: Vec<CaptureControl> = {
            let s = lock(&self.shared.sessions);
            s.values().filter_map(|slot| slot.control.clone()).collect()
        };
        for c in controls {
            c.abort();
        }
        if let Some(c) = lock(&self.shared.calibration_control).as_ref() {
            c.abort();
        }
        if let Some((_, a)) = lock(&self.shared.geometric_abort).as_ref() {
            let _ = a.send(true);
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
        if state != StageState::Done {
            s.warnings.clear();
        }
    }
}

fn pending_stages() -> Vec<StageView> {
    crate::pipeline::StageName::ALL
        .iter()
        .map(|s| StageView {
            name: s.to_string(),
            state: StageState::Pending,
            message: String::new(),
            seconds: None,
            warnings: Vec::new(),
        })
        .collect()
}

/// The stage states a session's [`STAGES_FILE`] records; a stage recorded as running was
/// interrupted (the daemon stopped during it) and shows as failed. Pending where the file
/// is missing or unreadable.
fn recorded_stages(dir: &Path) -> Vec<StageView> {
    let mut stages = pending_stages();
    let Ok(text) = read_limited(
        &crate::capture::session::SessionLayout::new(dir).stage_states(),
        1 << 20,
    ) else {
        return stages;
    };
    let recorded: Vec<StageView> = match serde_json::from_str(&text) {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(dir = %dir.display(), error = %e, "unreadable stage states; shown as pending");
            return stages;
        }
    };
    for s in &mut stages {
        if let Some(r) = recorded.iter().find(|r| r.name == s.name) {
            *s = r.clone();
            if s.state == StageState::Running {
                s.state = StageState::Failed;
                s.message = "interrupted: the daemon stopped during this stage; run it again".into();
            }
        }
    }
    stages
}

fn view_of(id: &str, session: &Session, active: bool) -> SessionView {
    let m = &session.manifest;
    SessionView {
        id: id.into(),
        paint: m.paint.clone(),
        sample: m.sample.clone(),
        status: m.status,
        active,
        processing: false,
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
        processing: false,
        resumable: manifest.status != SessionStatus::Complete,
        frames_done: journal.records().len(),
        frames_total: plan.frame_count(),
        progress: None,
        stages: recorded_stages(dir),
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

/// A kind of calibration run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationKind {
    Geometric,
    Radiometric,
}

impl CalibrationKind {
    pub const ALL: [CalibrationKind; 2] = [CalibrationKind::Geometric, CalibrationKind::Radiometric];

    pub fn as_str(self) -> &'static str {
        match self {
            CalibrationKind::Geometric => "geometric",
            CalibrationKind::Radiometric => "radiometric",
        }
    }

    /// The file a run writes in its directory (and a session copies to its
    /// `calibration/` while the run is in force).
    pub fn file_name(self) -> &'static str {
        match self {
            CalibrationKind::Geometric => "geometric.toml",
            CalibrationKind::Radiometric => "radiometric.toml",
        }
    }
}

impl std::fmt::Display for CalibrationKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for CalibrationKind {
    type Err = JobError;
    fn from_str(s: &str) -> Result<CalibrationKind, JobError> {
        CalibrationKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| JobError::BadField {
                field: "kind".into(),
                message: format!("{s:?}: expected geometric or radiometric"),
            })
    }
}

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
    *lock(&daemon.shared.calibration_control) = Some(control.clone());
    let cameras = loaded.rig.cameras.len();
    // The standards are located through the geometric calibration in force, if any.
    let options = crate::radiometry::CalibrateOptions {
        geometry: daemon
            .in_force(CalibrationKind::Geometric)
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
    *lock(&daemon.shared.calibration_control) = None;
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
            *lock(&daemon.shared.geometric_abort) = Some((id.to_string(), abort));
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
            *lock(&daemon.shared.geometric_abort) = None;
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

/// The dome, held by one hardware job at a time ([`Daemon::claim`]); released when
/// dropped, so a job that fails, returns early or panics never leaves the daemon busy.
struct DomeLease {
    shared: Arc<Shared>,
}

impl Drop for DomeLease {
    fn drop(&mut self) {
        *lock(&self.shared.hardware) = None;
    }
}

/// Locks a mutex of the daemon's state, also after a job panicked while holding it: the
/// state is a set of views and handles that every writer leaves consistent.
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The message of a panic's payload.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panicked".into())
}

/// Library paints live in `DATA_DIR/paints/NAME.toml`.
pub const PAINTS_DIR: &str = "paints";

/// A paint of the daemon's library.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LibraryPaint {
    pub name: String,
    pub bytes: u64,
}

/// Library paint names: 1–64 lowercase letters, digits and dashes.
fn check_paint_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "{name:?}: a paint name is 1–64 lowercase letters, digits and dashes"
        ))
    }
}

/// Parses a library paint: self-contained (a tabulated χ would name another file, which
/// the library does not hold).
fn library_paint(name: &str, text: &str) -> Result<Paint, String> {
    let label = PathBuf::from(PAINTS_DIR).join(format!("{name}.toml"));
    if let Ok(raw) = toml::from_str::<toml::Table>(text)
        && raw
            .get("chi")
            .and_then(|c| c.get("kind"))
            .and_then(|k| k.as_str())
            == Some("tabulated")
    {
        return Err(format!(
            "{}: a library paint must be self-contained: χ of kind \"tabulated\" names another file; use \"flip-flop\"",
            label.display()
        ));
    }
    Paint::from_toml(text, &label).map_err(|e| e.to_string())
}

/// Reads a regular file of at most `limit` bytes as UTF-8, without following a symbolic
/// link at its last component and without blocking on a FIFO or device.
fn read_limited(path: &Path, limit: u64) -> std::io::Result<String> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file",
        ));
    }
    if meta.len() > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{} bytes, over the limit of {limit}", meta.len()),
        ));
    }
    let mut text = String::new();
    file.take(limit + 1).read_to_string(&mut text)?;
    if text.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("over the limit of {limit} bytes"),
        ));
    }
    Ok(text)
}

fn lock_error(e: crate::capture::LockError) -> JobError {
    JobError::Locked(e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hardware job that panics while it holds the dome and a lock of the daemon's state
    /// leaves neither behind: a new session then starts, captures and runs its pipeline.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_job_that_panics_frees_the_dome_and_a_new_session_completes() {
        let tmp = tempfile::tempdir().unwrap();
        let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml");
        let text = format!(
            "token = \"a-test-token-42\"\ndata_dir = \"{}\"\nrig = \"{}\"\nstages = [\"verify\"]\n[backend]\nkind = \"sim\"\nresolution = [16, 12]\nsupersample = 1\n",
            tmp.path().join("data").display(),
            rig.display()
        );
        let loaded =
            crate::daemon::DaemonConfig::from_toml(&text, &tmp.path().join("paintdome.toml")).unwrap();
        let d = Daemon::new(loaded).unwrap();
        let lease = d
            .claim(HardwareJob::Calibration { run: "doomed".into() })
            .unwrap();
        let d2 = d.clone();
        let job = tokio::spawn(async move {
            let _lease = lease;
            let _held = lock(&d2.shared.sessions);
            panic!("a bug in a job");
        });
        assert!(job.await.unwrap_err().is_panic());
        assert_eq!(d.busy(), None, "the dome is free again");
        let req = NewSession {
            paint: "silver-metallic".into(),
            ..NewSession::default()
        };
        let started = {
            let d = d.clone();
            tokio::task::spawn_blocking(move || d.start_session(req))
                .await
                .unwrap()
                .unwrap()
        };
        let deadline = Instant::now() + std::time::Duration::from_secs(300);
        loop {
            let v = d.session(&started.id).unwrap();
            if v.status == SessionStatus::Complete && !v.active && !v.processing {
                assert_eq!(v.stages[0].state, StageState::Done, "{v:?}");
                break;
            }
            assert!(Instant::now() < deadline, "{v:?}");
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        assert_eq!(d.busy(), None);
    }
}
