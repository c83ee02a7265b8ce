//! The capture engine: runs a session's plan on any [`Dome`] backend.
//!
//! Shots are taken in plan order (loops outermost, darkest first; flashes inner). In a
//! shot every camera still missing its frame is armed, the flash fires, and the frames are
//! fetched, all cameras concurrently. A frame that fails (timeout, busy, bad image) is
//! retried with exponential backoff, up to `max_attempts` times; a camera whose frame
//! still fails is marked unhealthy, and the session either stops (resumable) or goes on
//! without it, recording gaps, as its [`CameraFailurePolicy`] says.
//!
//! Durability per shot: every frame file is written to a temporary file, fsynced and
//! renamed; the shot's directory is fsynced; then the shot's journal records are appended
//! and the journal fsynced. A crash at any instant therefore loses at most the shot in
//! flight, and a resume redoes only its missing frames.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::future::join_all;
use serde::Serialize;
use tokio::sync::watch;

use super::journal::{FrameRecord, JournalError};
use super::session::{CameraFailurePolicy, Session, SessionError, SessionStatus, now_rfc3339};
use super::storage::Storage;
use crate::dome::{Dome, DomeError, ExposureSetting, Frame, Operation};
use crate::plan::{CameraId, FrameId, ShotId, ShotIndex};

/// Tunables of a capture run.
#[derive(Clone, Debug)]
pub struct EngineSettings {
    /// Attempts per frame within a shot (1 = no retry).
    pub max_attempts: u32,
    /// Backoff before the second attempt; doubles for each further one.
    pub backoff: Duration,
    /// Limit on every single hardware call.
    pub operation_timeout: Duration,
    pub on_camera_failure: CameraFailurePolicy,
    /// Frame size assumed before any frame has been written, bytes.
    pub expected_frame_bytes: u64,
}

impl Default for EngineSettings {
    fn default() -> Self {
        EngineSettings {
            max_attempts: 3,
            backoff: Duration::from_millis(200),
            operation_timeout: Duration::from_secs(30),
            on_camera_failure: CameraFailurePolicy::Stop,
            expected_frame_bytes: 1 << 20,
        }
    }
}

/// What the operator asks of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ControlCommand {
    Run,
    /// Pause after the current shot.
    Pause,
    /// Stop after the current shot, leaving the session resumable.
    Abort,
}

/// A handle to pause, resume or abort a run; cheap to clone.
#[derive(Clone)]
pub struct CaptureControl {
    tx: Arc<watch::Sender<ControlCommand>>,
}

impl Default for CaptureControl {
    fn default() -> Self {
        CaptureControl {
            tx: Arc::new(watch::channel(ControlCommand::Run).0),
        }
    }
}

impl CaptureControl {
    pub fn pause(&self) {
        self.tx.send_replace(ControlCommand::Pause);
    }
    pub fn resume(&self) {
        self.tx.send_replace(ControlCommand::Run);
    }
    pub fn abort(&self) {
        self.tx.send_replace(ControlCommand::Abort);
    }
    pub fn current(&self) -> ControlCommand {
        *self.tx.borrow()
    }
    fn subscribe(&self) -> watch::Receiver<ControlCommand> {
        self.tx.subscribe()
    }
}

/// Per-camera health as the engine sees it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CameraProgress {
    pub camera: u16,
    pub healthy: bool,
    pub retries: usize,
    pub failed_frames: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_error: Option<String>,
}

/// The run's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    Starting,
    Running,
    Paused,
    Aborted,
    Failed,
    Complete,
}

/// Live progress, published on a watch channel after every shot and state change.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Progress {
    pub state: RunState,
    /// The shot being (or last) taken.
    pub shot_index: usize,
    pub shots_total: usize,
    pub exposure_loop: u8,
    pub flash: u16,
    /// Frames captured or recorded as gaps, over the whole session.
    pub frames_done: usize,
    pub frames_total: usize,
    /// Frames captured per second in this run.
    pub frames_per_second: f64,
    pub eta_seconds: Option<f64>,
    pub retries: usize,
    pub gaps: usize,
    pub cameras: Vec<CameraProgress>,
    pub message: String,
}

/// How a run ended without error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunOutcome {
    Complete,
    Aborted,
}

/// Why a run stopped. The session stays resumable in every case.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error(
        "{}: not enough free disk space: {} needed for {what}, {} available; free space and resume the session",
        dir.display(), bytes(*needed), bytes(*available)
    )]
    DiskFull {
        dir: PathBuf,
        needed: u64,
        available: u64,
        what: String,
    },
    #[error("frame {frame}: writing {}: {source}; the session is resumable", path.display())]
    Write {
        frame: FrameId,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "frame {frame}: camera {camera} failed after {attempts} attempts: {error}; the session stopped and is resumable"
    )]
    CameraFailed {
        camera: CameraId,
        frame: FrameId,
        attempts: u32,
        error: DomeError,
    },
}

impl CaptureError {
    /// Whether the run stopped for a full disk: too little free space before a shot, or
    /// a write that failed with ENOSPC (or EDQUOT), which is then the error's source.
    pub fn is_disk_full(&self) -> bool {
        match self {
            CaptureError::DiskFull { .. } => true,
            CaptureError::Write { source, .. } => super::storage::is_disk_full(source),
            CaptureError::Session(e) => e.is_disk_full(),
            CaptureError::Journal(e) => e.is_disk_full(),
            CaptureError::CameraFailed { .. } => false,
        }
    }
}

fn bytes(n: u64) -> String {
    format!("{:.1} MB", n as f64 / 1e6)
}

/// Drives one session on one dome.
pub struct CaptureEngine<D: Dome> {
    dome: Arc<D>,
    storage: Arc<dyn Storage>,
    session: Session,
    settings: EngineSettings,
    control: CaptureControl,
    progress: watch::Sender<Progress>,
    cameras: Vec<CameraProgress>,
    applied: BTreeMap<CameraId, ExposureSetting>,
    written_bytes: u64,
    written_frames: u64,
}

impl<D: Dome + 'static> CaptureEngine<D> {
    pub fn new(
        dome: Arc<D>,
        storage: Arc<dyn Storage>,
        session: Session,
        settings: EngineSettings,
        control: CaptureControl,
    ) -> CaptureEngine<D> {
        let n = session.plan.camera_count;
        let cameras: Vec<CameraProgress> = (0..n)
            .map(|c| CameraProgress {
                camera: c,
                healthy: true,
                ..CameraProgress::default()
            })
            .collect();
        let progress = Progress {
            state: RunState::Starting,
            shot_index: 0,
            shots_total: session.plan.shot_count(),
            exposure_loop: 0,
            flash: 0,
            frames_done: session.journal.records().len(),
            frames_total: session.plan.frame_count(),
            frames_per_second: 0.0,
            eta_seconds: None,
            retries: 0,
            gaps: 0,
            cameras: cameras.clone(),
            message: String::new(),
        };
        CaptureEngine {
            dome,
            storage,
            session,
            settings,
            control,
            progress: watch::channel(progress).0,
            cameras,
            applied: BTreeMap::new(),
            written_bytes: 0,
            written_frames: 0,
        }
    }

    /// A receiver of live progress.
    pub fn progress(&self) -> watch::Receiver<Progress> {
        self.progress.subscribe()
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    fn set_status(&mut self, status: SessionStatus, message: &str) -> Result<(), SessionError> {
        self.session.manifest.status = status;
        self.session.manifest.message = message.to_string();
        if status == SessionStatus::Complete {
            self.session.manifest.ended = Some(now_rfc3339());
        }
        self.session.write_manifest()
    }

    fn publish(&self, state: RunState, f: impl FnOnce(&mut Progress)) {
        self.progress.send_modify(|p| {
            p.state = state;
            p.frames_done = self.session.journal.records().len();
            p.cameras = self.cameras.clone();
            p.retries = self.cameras.iter().map(|c| c.retries).sum();
            p.gaps = self
                .session
                .journal
                .records()
                .values()
                .filter(|r| matches!(r, FrameRecord::Gap { .. }))
                .count();
            f(p)
        });
    }

    fn frame_size_estimate(&self) -> u64 {
        // The observed mean with headroom (frames vary with content), else the estimate.
        self.written_bytes
            .checked_div(self.written_frames)
            .map_or(self.settings.expected_frame_bytes, |mean| mean * 3 / 2)
    }

    fn check_space(&self, frames: usize, what: &str) -> Result<(), CaptureError> {
        let dir = self.session.dir.clone();
        let available = self
            .storage
            .available_bytes(&dir)
            .map_err(|source| SessionError::Io {
                path: dir.clone(),
                source,
            })?;
        // Margin for the journal and manifest.
        let needed = frames as u64 * self.frame_size_estimate() + (1 << 20);
        if available < needed {
            return Err(CaptureError::DiskFull {
                dir,
                needed,
                available,
                what: what.to_string(),
            });
        }
        Ok(())
    }

    /// Runs the plan to completion, or until aborted or an error. On error the manifest
    /// records the reason and the session stays resumable.
    pub async fn run(&mut self) -> Result<RunOutcome, CaptureError> {
        match self.run_inner().await {
            Ok(outcome) => Ok(outcome),
            Err(e) => {
                let msg = match &e {
                    CaptureError::DiskFull { .. } => e.to_string(),
                    _ if e.is_disk_full() => format!("disk full: {e}"),
                    _ => e.to_string(),
                };
                // Recording the failure must not hide it. On a full disk the session's
                // reserve makes room for this write.
                if let Err(record) = self.set_status(SessionStatus::Failed, &msg) {
                    tracing::error!(error = %record, "the session's failure could not be recorded");
                }
                self.publish(RunState::Failed, |p| p.message = msg);
                Err(e)
            }
        }
    }

    async fn run_inner(&mut self) -> Result<RunOutcome, CaptureError> {
        let remaining = self.session.remaining_frames();
        self.check_space(remaining, &format!("the {remaining} remaining frames"))?;
        self.set_status(SessionStatus::Running, "")?;
        let started = Instant::now();
        let captured_at_start = self.session.journal.records().len();
        let mut control = self.control.subscribe();
        let plan = self.session.plan.clone();
        for (index, shot) in plan.shots() {
            let frames: Vec<FrameId> = plan
                .frames_of(shot)
                .filter(|f| self.session.journal.get(f).is_none())
                .collect();
            if frames.is_empty() {
                continue;
            }
            // Pause and abort take effect between shots.
            loop {
                let cmd = *control.borrow_and_update();
                match cmd {
                    ControlCommand::Run => break,
                    ControlCommand::Abort => {
                        self.set_status(SessionStatus::Aborted, "aborted by the operator")?;
                        self.publish(RunState::Aborted, |p| p.message = "aborted; resumable".into());
                        return Ok(RunOutcome::Aborted);
                    }
                    ControlCommand::Pause => {
                        if self.session.manifest.status != SessionStatus::Paused {
                            self.set_status(SessionStatus::Paused, "paused by the operator")?;
                            self.publish(RunState::Paused, |p| p.message = "paused".into());
                        }
                        if control.changed().await.is_err() {
                            // The control handle is gone: nobody can resume us.
                            return Ok(RunOutcome::Aborted);
                        }
                    }
                }
            }
            if self.session.manifest.status != SessionStatus::Running {
                self.set_status(SessionStatus::Running, "")?;
            }
            self.check_space(frames.len(), &format!("shot {shot}"))?;
            self.publish(RunState::Running, |p| {
                p.shot_index = index.0;
                p.exposure_loop = shot.exposure_loop.0;
                p.flash = shot.flash.0;
            });
            self.capture_shot(index, shot, frames).await?;
            let done = self.session.journal.records().len();
            let rate = (done - captured_at_start) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let left = plan.frame_count() - done;
            self.publish(RunState::Running, |p| {
                p.frames_per_second = rate;
                p.eta_seconds = (rate > 0.0).then(|| left as f64 / rate);
            });
        }
        self.set_status(SessionStatus::Complete, "")?;
        self.publish(RunState::Complete, |p| p.eta_seconds = Some(0.0));
        Ok(RunOutcome::Complete)
    }

    async fn call<T>(
        &self,
        camera: CameraId,
        operation: Operation,
        fut: impl std::future::Future<Output = Result<T, DomeError>>,
    ) -> Result<T, DomeError> {
        match tokio::time::timeout(self.settings.operation_timeout, fut).await {
            Ok(r) => r,
            Err(_) => Err(DomeError::Timeout { camera, operation }),
        }
    }

    /// Applies the loop's exposure where it is not already set.
    async fn ensure_exposure(
        &mut self,
        cameras: &[CameraId],
        setting: ExposureSetting,
    ) -> Vec<(CameraId, DomeError)> {
        let todo: Vec<CameraId> = cameras
            .iter()
            .copied()
            .filter(|c| self.applied.get(c) != Some(&setting))
            .collect();
        let results = join_all(
            todo.iter()
                .map(|&c| self.call(c, Operation::SetExposure, self.dome.set_exposure(c, setting))),
        )
        .await;
        let mut failed = Vec::new();
        for (c, r) in todo.into_iter().zip(results) {
            match r {
                Ok(applied) => {
                    self.applied.insert(c, applied);
                }
                Err(e) => failed.push((c, e)),
            }
        }
        failed
    }

    fn note_failure(&mut self, camera: CameraId, error: &DomeError) {
        let c = &mut self.cameras[usize::from(camera.0)];
        c.retries += 1;
        c.last_error = Some(error.to_string());
        tracing::warn!(%camera, %error, "camera operation failed");
    }

    async fn capture_shot(
        &mut self,
        _index: ShotIndex,
        shot: ShotId,
        frames: Vec<FrameId>,
    ) -> Result<(), CaptureError> {
        let lp = self
            .session
            .plan
            .exposure_loop(shot.exposure_loop)
            .expect("shot of the plan")
            .clone();
        let setting = ExposureSetting::from_loop(&lp);
        let firing = CameraId(shot.flash.0);
        let mut records: Vec<(FrameId, FrameRecord)> = Vec::new();
        // Frames of cameras already given up on are gaps straight away.
        let (skip, mut pending): (Vec<FrameId>, Vec<FrameId>) = frames
            .into_iter()
            .partition(|f| !self.cameras[usize::from(f.camera.0)].healthy);
        for f in skip {
            records.push((
                f,
                FrameRecord::Gap {
                    reason: format!("camera {} unhealthy", f.camera),
                },
            ));
        }
        // The last error of each camera's own operations, and of the flash.
        let mut last_error: BTreeMap<CameraId, DomeError> = BTreeMap::new();
        let mut flash_error: Option<DomeError> = None;
        let mut attempts = 0;
        while !pending.is_empty() && attempts < self.settings.max_attempts {
            if attempts > 0 {
                tokio::time::sleep(self.settings.backoff * 2u32.pow(attempts - 1)).await;
            }
            attempts += 1;
            let mut cams: Vec<CameraId> = pending.iter().map(|f| f.camera).collect();
            if !cams.contains(&firing) {
                cams.push(firing);
            }
            for (c, e) in self.ensure_exposure(&cams, setting).await {
                self.note_failure(c, &e);
                if c == firing {
                    flash_error = Some(e.clone());
                }
                last_error.insert(c, e);
            }
            if self.applied.get(&firing) != Some(&setting) {
                continue;
            }
            let to_arm: Vec<CameraId> = pending
                .iter()
                .map(|f| f.camera)
                .filter(|c| self.applied.get(c) == Some(&setting))
                .collect();
            let armed_results = join_all(
                to_arm
                    .iter()
                    .map(|&c| self.call(c, Operation::Arm, self.dome.arm(c))),
            )
            .await;
            let mut armed = Vec::new();
            for (c, r) in to_arm.into_iter().zip(armed_results) {
                match r {
                    Ok(()) => armed.push(c),
                    Err(e) => {
                        self.note_failure(c, &e);
                        self.recover(c, &e).await;
                        last_error.insert(c, e);
                    }
                }
            }
            if armed.is_empty() {
                continue;
            }
            if let Err(e) = self
                .call(firing, Operation::FireFlash, self.dome.fire_flash(shot.flash))
                .await
            {
                self.note_failure(firing, &e);
                flash_error = Some(e);
                continue;
            }
            let fetched = join_all(
                armed
                    .iter()
                    .map(|&c| self.call(c, Operation::FetchFrame, self.dome.fetch_frame(c))),
            )
            .await;
            let mut good: Vec<(FrameId, Frame)> = Vec::new();
            for (c, r) in armed.into_iter().zip(fetched) {
                let frame = FrameId { shot, camera: c };
                match r.and_then(|f| validate(c, shot, f)) {
                    Ok(f) => good.push((frame, f)),
                    Err(e) => {
                        self.note_failure(c, &e);
                        self.recover(c, &e).await;
                        last_error.insert(c, e);
                    }
                }
            }
            let written = self.write_frames(good).await;
            for result in written {
                match result {
                    Ok((frame, record)) => {
                        pending.retain(|f| *f != frame);
                        last_error.remove(&frame.camera);
                        records.push((frame, record));
                    }
                    Err(e) => {
                        // Whatever completed in this shot is still journaled first.
                        self.commit(shot, &records)?;
                        return Err(e);
                    }
                }
            }
        }
        // Frames still pending have failed every attempt: by their camera's own fault, or
        // because the flash never fired (then the camera is not to blame).
        let mut failure = None;
        for f in &pending {
            let (culprit, error) = match last_error.get(&f.camera) {
                Some(e) => {
                    let cam = &mut self.cameras[usize::from(f.camera.0)];
                    cam.failed_frames += 1;
                    cam.healthy = false;
                    (f.camera, e.clone())
                }
                None => (
                    firing,
                    flash_error.clone().unwrap_or(DomeError::Flash {
                        flash: shot.flash,
                        reason: "did not fire".into(),
                    }),
                ),
            };
            match self.settings.on_camera_failure {
                CameraFailurePolicy::Skip => records.push((
                    *f,
                    FrameRecord::Gap {
                        reason: error.to_string(),
                    },
                )),
                CameraFailurePolicy::Stop => {
                    failure.get_or_insert(CaptureError::CameraFailed {
                        camera: culprit,
                        frame: *f,
                        attempts,
                        error,
                    });
                }
            }
        }
        self.commit(shot, &records)?;
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// After a non-transient failure, reset the camera once so the next attempt starts
    /// from a known state.
    async fn recover(&mut self, camera: CameraId, error: &DomeError) {
        if !error.is_transient() {
            self.applied.remove(&camera);
            if let Err(e) = self.call(camera, Operation::Reset, self.dome.reset(camera)).await {
                self.note_failure(camera, &e);
            }
        }
    }

    /// Writes frames durably, concurrently; one result per frame.
    async fn write_frames(
        &mut self,
        frames: Vec<(FrameId, Frame)>,
    ) -> Vec<Result<(FrameId, FrameRecord), CaptureError>> {
        let tasks = frames.into_iter().map(|(id, frame)| {
            let path = self.session.frame_path(&id);
            let storage = Arc::clone(&self.storage);
            async move {
                let len = frame.bytes.len() as u64;
                let crc32 = crc32fast::hash(&frame.bytes);
                let p = path.clone();
                let r = tokio::task::spawn_blocking(move || storage.write_durable(&p, &frame.bytes)).await;
                let r = match r {
                    Ok(r) => r,
                    Err(join) => Err(std::io::Error::other(join.to_string())),
                };
                r.map(|()| (id, FrameRecord::Captured { len, crc32 }))
                    .map_err(|source| CaptureError::Write {
                        frame: id,
                        path,
                        source,
                    })
            }
        });
        let results = join_all(tasks).await;
        for (_, rec) in results.iter().flatten() {
            if let FrameRecord::Captured { len, .. } = rec {
                self.written_bytes += len;
                self.written_frames += 1;
            }
        }
        results
    }

    /// Makes the shot's renames durable, then journals its records.
    fn commit(&mut self, shot: ShotId, records: &[(FrameId, FrameRecord)]) -> Result<(), CaptureError> {
        if records.is_empty() {
            return Ok(());
        }
        let probe = FrameId {
            shot,
            camera: CameraId(0),
        };
        let dir = self
            .session
            .frame_path(&probe)
            .parent()
            .expect("frames live in a directory")
            .to_path_buf();
        if dir.exists() {
            self.storage.sync_dir(&dir).map_err(|source| SessionError::Io {
                path: dir.clone(),
                source,
            })?;
        }
        self.session.journal.append(records)?;
        Ok(())
    }
}

/// Checks a delivered frame belongs to the shot and decodes as an image.
fn validate(camera: CameraId, shot: ShotId, frame: Frame) -> Result<Frame, DomeError> {
    if frame.camera != camera
        || frame.flash != shot.flash
        || frame.applied.exposure_loop != shot.exposure_loop
    {
        return Err(DomeError::BadImage {
            camera,
            reason: format!(
                "delivered frame is for camera {}, flash {}, {}, expected {shot}",
                frame.camera, frame.flash, frame.applied.exposure_loop
            ),
        });
    }
    let reader = image::ImageReader::new(std::io::Cursor::new(&frame.bytes)).with_guessed_format();
    match reader.map(|r| r.into_dimensions()) {
        Ok(Ok((w, h))) if w > 0 && h > 0 => Ok(frame),
        Ok(Ok(_)) => Err(DomeError::BadImage {
            camera,
            reason: "empty image".into(),
        }),
        Ok(Err(e)) => Err(DomeError::BadImage {
            camera,
            reason: e.to_string(),
        }),
        Err(e) => Err(DomeError::BadImage {
            camera,
            reason: e.to_string(),
        }),
    }
}
