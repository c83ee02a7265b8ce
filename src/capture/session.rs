//! A capture session on disk: a self-contained directory later stages read.
//!
//! ```text
//! SESSION/
//!   session.toml            manifest: rig (copied), paint, sample, backend, plan, times, status
//!   journal.log             append-only, checksummed record of completed frames
//!   frames/loop2/L017/C103.png
//!   lock                    the writer's lock: `pid 1234: paintdome capture …` while held
//!   .reserve                space kept back for the manifest on a full disk
//! ```
//!
//! The manifest is rewritten atomically (temporary file, fsync, rename, directory fsync)
//! whenever the status changes. Format in README.md, "Capture sessions".
//!
//! One writer at a time: [`Session::create`] and [`Session::open`] take the session's
//! [`Lock`] (`lock`) and the [`Session`] holds it until dropped; a second writer fails
//! with [`SessionError::Locked`], naming the holder's pid. Readers ([`read_manifest`],
//! [`verify`]) take no lock.
//!
//! Full disks. A [`Session::create`] that fails removes what it made: the directory is
//! absent again, or empty as it was. A failed atomic write leaves no temporary file. So
//! that the manifest stays true when the disk fills mid-run, a session keeps a reserve:
//! `.reserve`, [`RESERVE_MIN_BYTES`] or twice the manifest's size, of incompressible
//! bytes, made last by [`Session::create`] and made again by [`Session::open`] if absent.
//! When a manifest write fails for a full disk, the reserve is deleted and the write
//! tried once more, so the engine's final "failed" status reaches the disk; the session
//! then runs without a reserve until it is opened again. [`SessionError::is_disk_full`]
//! tells a full disk apart (its source is the ENOSPC `io::Error`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::journal::{FrameRecord, Journal, JournalError};
use super::lock::{Lock, LockError, SESSION_LOCK_FILE};
use super::storage::{self, DiskStorage, Storage, TEMP_SUFFIX};
use crate::dome::ImageEncoding;
use crate::plan::{CapturePlan, FrameId};
use crate::rig::Rig;

/// The session format version this build reads and writes.
pub const SESSION_FORMAT_VERSION: u32 = 1;

pub const MANIFEST_FILE: &str = "session.toml";
pub const JOURNAL_FILE: &str = "journal.log";
pub const FRAMES_DIR: &str = "frames";
/// The daemon's record of a session's stage states.
pub const STAGE_STATES_FILE: &str = "stages.json";
pub const RESERVE_FILE: &str = ".reserve";

/// The least size of a session's reserve, bytes.
pub const RESERVE_MIN_BYTES: usize = 64 << 10;

/// Where a session stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SessionStatus {
    /// Capturing, or the process died while capturing: resumable.
    Running,
    /// Paused by the operator: resumable.
    Paused,
    /// Aborted by the operator: resumable.
    Aborted,
    /// Stopped by an error (disk full, camera failure): resumable once fixed.
    Failed,
    /// Every frame of the plan is captured or recorded as a gap.
    Complete,
}

/// What to do when a camera keeps failing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CameraFailurePolicy {
    /// Stop the session (resumable) and report the camera.
    #[default]
    Stop,
    /// Go on without the camera and record each frame it misses as a gap.
    Skip,
}

/// The backend a session was captured with, enough to rebuild it for a resume.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BackendSpec {
    /// The simulated dome rendering `paint` (preset name or file path).
    Sim {
        seed: u64,
        resolution: [u32; 2],
        supersample: u32,
    },
    /// PTP cameras (USB, PTP/IP, or simulated PTP cameras rendering `paint`).
    Ptp {
        ptp: crate::dome::ptp::spec::PtpBackendSpec,
    },
}

/// The plan's size, for a person reading the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanSummary {
    pub loops: usize,
    pub flashes: u16,
    pub cameras: u16,
    pub shots: usize,
    pub frames: usize,
}

/// `session.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionManifest {
    pub format_version: u32,
    /// The software that captured it, e.g. "paintdome 0.1.0".
    pub software: String,
    pub paint: String,
    pub sample: String,
    pub status: SessionStatus,
    /// RFC 3339, UTC.
    pub started: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ended: Option<String>,
    /// The geometric/radiometric calibration in force ("none" until recorded).
    pub calibration: String,
    pub on_camera_failure: CameraFailurePolicy,
    pub frame_encoding: ImageEncoding,
    /// Why the session last stopped, if it did not complete.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub message: String,
    pub backend: BackendSpec,
    pub plan: PlanSummary,
    pub rig: Rig,
}

impl SessionManifest {
    pub fn capture_plan(&self) -> CapturePlan {
        CapturePlan::from_rig(&self.rig)
    }
}

/// A session that cannot be created, opened or written.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: already holds a session or other files; choose a new directory or resume it", path.display())]
    NotEmpty { path: PathBuf },
    #[error("{}: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// Another process is writing the session.
    #[error(transparent)]
    Locked(#[from] LockError),
}

impl SessionError {
    /// Whether a full disk (ENOSPC, EDQUOT) caused it; the `io::Error` is its source.
    pub fn is_disk_full(&self) -> bool {
        match self {
            SessionError::Io { source, .. } => storage::is_disk_full(source),
            SessionError::Journal(e) => e.is_disk_full(),
            SessionError::Locked(e) => e.is_disk_full(),
            SessionError::NotEmpty { .. } | SessionError::Manifest { .. } => false,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// An open session, with its writer's lock.
pub struct Session {
    pub dir: PathBuf,
    pub manifest: SessionManifest,
    pub journal: Journal,
    pub plan: CapturePlan,
    /// Where the manifest and the reserve are written.
    storage: Arc<dyn Storage>,
    _lock: Lock,
}

/// The current time as RFC 3339 (UTC, seconds).
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string()
}

impl Session {
    /// Creates a new session in `dir`, which must not exist or be empty. On failure
    /// nothing of it is left: `dir` is absent again (with any parents this call created),
    /// or empty as it was.
    pub fn create(dir: &Path, manifest: SessionManifest) -> Result<Session, SessionError> {
        Session::create_on(dir, manifest, Arc::new(DiskStorage::default()))
    }

    /// [`Session::create`], writing the manifest and reserve through `storage`.
    pub fn create_on(
        dir: &Path,
        manifest: SessionManifest,
        storage: Arc<dyn Storage>,
    ) -> Result<Session, SessionError> {
        let existed = dir.exists();
        if existed && !is_empty_except(dir, &[])? {
            return Err(SessionError::NotEmpty {
                path: dir.to_path_buf(),
            });
        }
        let made = (!existed).then(|| topmost_missing(dir));
        let undo = |e: SessionError| {
            remove_made(dir, made.as_deref());
            e
        };
        std::fs::create_dir_all(dir).map_err(io_err(dir)).map_err(undo)?;
        let lock = match Lock::session(dir) {
            Ok(lock) => lock,
            // Another writer is creating or using it: it is theirs, not ours to remove.
            Err(e @ LockError::Held { .. }) => return Err(e.into()),
            Err(e) => return Err(undo(e.into())),
        };
        // A writer that held the lock before us may have filled it meanwhile.
        if !is_empty_except(dir, &[SESSION_LOCK_FILE])? {
            return Err(SessionError::NotEmpty {
                path: dir.to_path_buf(),
            });
        }
        Session::make(dir, manifest, storage, lock).map_err(undo)
    }

    fn make(
        dir: &Path,
        manifest: SessionManifest,
        storage: Arc<dyn Storage>,
        lock: Lock,
    ) -> Result<Session, SessionError> {
        std::fs::create_dir(dir.join(FRAMES_DIR)).map_err(io_err(dir))?;
        let plan = manifest.capture_plan();
        let journal = Journal::create(&dir.join(JOURNAL_FILE))?;
        let session = Session {
            dir: dir.to_path_buf(),
            manifest,
            journal,
            plan,
            storage,
            _lock: lock,
        };
        // The manifest before the reserve: on a full disk, creating fails rather than
        // spending the reserve.
        session.write_manifest()?;
        session.make_reserve()?;
        Ok(session)
    }

    /// Opens a session to resume it: takes its lock, reads the manifest, opens the
    /// journal (cutting off a torn last record), deletes leftover temporary files and
    /// makes the reserve again if it was spent.
    pub fn open(dir: &Path) -> Result<Session, SessionError> {
        Session::open_on(dir, Arc::new(DiskStorage::default()))
    }

    /// [`Session::open`], writing the manifest and reserve through `storage`.
    pub fn open_on(dir: &Path, storage: Arc<dyn Storage>) -> Result<Session, SessionError> {
        // Only a session gets a lock file.
        read_manifest(dir)?;
        let lock = Lock::session(dir)?;
        // Read again: the writer that held the lock before may have changed it.
        let manifest = read_manifest(dir)?;
        let journal = Journal::open(&dir.join(JOURNAL_FILE))?;
        let top = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .map(|e| e.map(|e| e.path()).map_err(io_err(dir)))
            .collect::<Result<Vec<_>, _>>()?;
        for path in walk_files(&dir.join(FRAMES_DIR))?.into_iter().chain(top) {
            if path.is_file() && path.to_string_lossy().ends_with(TEMP_SUFFIX) {
                std::fs::remove_file(&path).map_err(io_err(&path))?;
            }
        }
        let plan = manifest.capture_plan();
        let session = Session {
            dir: dir.to_path_buf(),
            manifest,
            journal,
            plan,
            storage,
            _lock: lock,
        };
        if !session.reserve_path().exists() {
            session.make_reserve()?;
        }
        Ok(session)
    }

    /// The file of a frame.
    pub fn frame_path(&self, frame: &FrameId) -> PathBuf {
        frame_path(&self.dir, frame, self.manifest.frame_encoding)
    }

    /// Rewrites `session.toml` durably. On a full disk, spends the reserve (deletes
    /// `.reserve`) and tries once more.
    pub fn write_manifest(&self) -> Result<(), SessionError> {
        let text = self.manifest_text()?;
        let path = self.dir.join(MANIFEST_FILE);
        match self.storage.write_durable(&path, text.as_bytes()) {
            Err(e) if storage::is_disk_full(&e) && self.spend_reserve() => {
                tracing::warn!(session = %self.dir.display(), "disk full: spent the reserve to write the manifest");
                self.storage.write_durable(&path, text.as_bytes())
            }
            r => r,
        }
        .map_err(io_err(&path))?;
        self.storage.sync_dir(&self.dir).map_err(io_err(&self.dir))
    }

    fn manifest_text(&self) -> Result<String, SessionError> {
        toml::to_string(&self.manifest).map_err(|e| SessionError::Manifest {
            path: self.dir.join(MANIFEST_FILE),
            message: e.to_string(),
        })
    }

    /// `SESSION/.reserve`.
    pub fn reserve_path(&self) -> PathBuf {
        self.dir.join(RESERVE_FILE)
    }

    /// Writes the reserve: [`RESERVE_MIN_BYTES`] or twice the manifest, incompressible
    /// (a compressing filesystem would keep zeros in next to no space).
    fn make_reserve(&self) -> Result<(), SessionError> {
        let len = (2 * self.manifest_text()?.len()).max(RESERVE_MIN_BYTES);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let bytes: Vec<u8> = (0..len)
            .map(|_| {
                // xorshift64
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 24) as u8
            })
            .collect();
        let path = self.reserve_path();
        self.storage.write_durable(&path, &bytes).map_err(io_err(&path))?;
        self.storage.sync_dir(&self.dir).map_err(io_err(&self.dir))
    }

    /// Deletes the reserve; whether there was one to delete.
    fn spend_reserve(&self) -> bool {
        let path = self.reserve_path();
        match self.storage.remove_file(&path) {
            Ok(()) => true,
            Err(e) => {
                if e.kind() != std::io::ErrorKind::NotFound {
                    tracing::warn!(path = %path.display(), error = %e, "reserve not deleted");
                }
                false
            }
        }
    }

    /// Frames of the plan with no journal record yet.
    pub fn remaining_frames(&self) -> usize {
        self.plan.frame_count() - self.journal.records().len()
    }
}

/// `DIR/frames/loopK/LNNN/CNNN.EXT`.
pub fn frame_path(dir: &Path, frame: &FrameId, encoding: ImageEncoding) -> PathBuf {
    dir.join(FRAMES_DIR)
        .join(format!("{frame}.{}", encoding.extension()))
}

/// Every path of a session directory, for each stage that reads or writes one: the one
/// place that joins them (docs/formats.md, "Capture sessions").
///
/// ```text
/// SESSION/session.toml, journal.log, frames/    capture
/// SESSION/calibration/{geometric,radiometric}.toml   the calibrations the session uses
/// SESSION/HDR/                                  radiometry (HDR merge, white balance)
/// SESSION/fit/ (paint.toml, …)                  fit
/// SESSION/btf/paint.btf                         flake BTF
/// SESSION/preview/preview.png                   preview render
/// SESSION/paint.toml, stages.json               the daemon's paint copy and stage states
/// ```
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionLayout {
    root: PathBuf,
}

impl SessionLayout {
    pub fn new(root: impl Into<PathBuf>) -> SessionLayout {
        SessionLayout { root: root.into() }
    }

    /// The session directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn manifest(&self) -> PathBuf {
        self.root.join(MANIFEST_FILE)
    }

    pub fn journal(&self) -> PathBuf {
        self.root.join(JOURNAL_FILE)
    }

    pub fn frames_dir(&self) -> PathBuf {
        self.root.join(FRAMES_DIR)
    }

    /// `calibration/`: copies of the calibrations the session uses.
    pub fn calibration_dir(&self) -> PathBuf {
        self.root.join("calibration")
    }

    pub fn geometric_calibration(&self) -> PathBuf {
        self.calibration_dir().join("geometric.toml")
    }

    /// Written by the radiometry's `calibrate_stage`, or copied there from a calibration
    /// capture (`paintdome calibrate radiometric --session CAPTURE --out …`).
    pub fn radiometric_calibration(&self) -> PathBuf {
        self.calibration_dir().join("radiometric.toml")
    }

    /// `HDR/`: `HDR/LNNN/CNNN.exr` and `HDR/hdr.toml`.
    pub fn hdr_dir(&self) -> PathBuf {
        self.root.join("HDR")
    }

    /// `fit/`: the fitted paint, its χ table, report and plot.
    pub fn fit_dir(&self) -> PathBuf {
        self.root.join("fit")
    }

    pub fn fitted_paint(&self) -> PathBuf {
        self.fit_dir().join("paint.toml")
    }

    pub fn btf(&self) -> PathBuf {
        self.root.join("btf").join("paint.btf")
    }

    pub fn preview_dir(&self) -> PathBuf {
        self.root.join("preview")
    }

    /// The daemon's copy of the library paint the session renders.
    pub fn paint_copy(&self) -> PathBuf {
        self.root.join("paint.toml")
    }

    /// The daemon's record of the stage states.
    pub fn stage_states(&self) -> PathBuf {
        self.root.join(STAGE_STATES_FILE)
    }
}

/// Reads and checks `session.toml`.
pub fn read_manifest(dir: &Path) -> Result<SessionManifest, SessionError> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    let manifest: SessionManifest = toml::from_str(&text).map_err(|e| SessionError::Manifest {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if manifest.format_version != SESSION_FORMAT_VERSION {
        return Err(SessionError::Manifest {
            path,
            message: format!("session format {} is not supported", manifest.format_version),
        });
    }
    let problems = manifest.rig.problems();
    if !problems.is_empty() {
        return Err(SessionError::Manifest {
            path,
            message: format!("the embedded rig is invalid: {}", problems[0].message),
        });
    }
    // The simulated frame size sizes every frame's allocation.
    let simulated = match &manifest.backend {
        BackendSpec::Sim { resolution, .. } => Some((resolution[0], resolution[1])),
        BackendSpec::Ptp { ptp } => ptp.sim_config().map(|c| c.resolution),
    };
    if let Some(problem) = simulated.and_then(|(w, h)| crate::rig::image_size_problem(w, h)) {
        return Err(SessionError::Manifest {
            path,
            message: format!("backend resolution {problem}"),
        });
    }
    Ok(manifest)
}

/// Whether `dir` holds nothing but the entries named in `except`.
fn is_empty_except(dir: &Path, except: &[&str]) -> Result<bool, SessionError> {
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let entry = entry.map_err(io_err(dir))?;
        if !except.iter().any(|n| entry.file_name() == *n) {
            return Ok(false);
        }
    }
    Ok(true)
}

/// The outermost directory of `dir`'s path that does not exist yet: what
/// `create_dir_all(dir)` would create first.
fn topmost_missing(dir: &Path) -> PathBuf {
    let mut top = dir;
    while let Some(parent) = top.parent() {
        if parent.as_os_str().is_empty() || parent.exists() {
            break;
        }
        top = parent;
    }
    top.to_path_buf()
}

/// Undoes a failed [`Session::create`]: removes `made`, the directory it created, or
/// else empties `dir`, which existed empty before.
fn remove_made(dir: &Path, made: Option<&Path>) {
    let removed = match made {
        Some(top) => match std::fs::remove_dir_all(top) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            r => r,
        },
        None => std::fs::read_dir(dir).and_then(|entries| {
            for entry in entries {
                let path = entry?.path();
                if path.is_dir() {
                    std::fs::remove_dir_all(&path)?;
                } else {
                    std::fs::remove_file(&path)?;
                }
            }
            Ok(())
        }),
    };
    if let Err(e) = removed {
        tracing::warn!(session = %dir.display(), error = %e, "the half-made session was not removed");
    }
}

fn walk_files(dir: &Path) -> Result<Vec<PathBuf>, SessionError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = match std::fs::read_dir(&d) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(io_err(&d)(e)),
        };
        for entry in entries {
            let entry = entry.map_err(io_err(&d))?;
            let path = entry.path();
            if entry.file_type().map_err(io_err(&path))?.is_dir() {
                stack.push(path);
            } else {
                out.push(path);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// What `paintdome session verify` found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VerifyReport {
    pub frames_ok: usize,
    /// Plan frames with no journal record.
    pub missing: Vec<FrameId>,
    /// Plan frames recorded as gaps, with the reason.
    pub gaps: Vec<(FrameId, String)>,
    /// Journaled frames whose file is absent or differs from its record.
    pub corrupt: Vec<(FrameId, String)>,
    /// Files under frames/ that no journal record accounts for.
    pub extra: Vec<PathBuf>,
    /// Frames recorded more than once, with the journal line.
    pub duplicates: Vec<(usize, FrameId)>,
    /// Journal records for frames outside the plan.
    pub outside_plan: Vec<FrameId>,
}

impl VerifyReport {
    /// No missing, corrupt, extra, duplicate or foreign frames, and no gaps.
    pub fn is_clean(&self) -> bool {
        self.missing.is_empty()
            && self.gaps.is_empty()
            && self.corrupt.is_empty()
            && self.extra.is_empty()
            && self.duplicates.is_empty()
            && self.outside_plan.is_empty()
    }
}

/// Re-reads every frame against its journal record, and lists what is missing, corrupt
/// or extra. Reads only; never changes the session.
pub fn verify(dir: &Path) -> Result<VerifyReport, SessionError> {
    let manifest = read_manifest(dir)?;
    let journal = Journal::read_only(&dir.join(JOURNAL_FILE))?;
    let plan = manifest.capture_plan();
    let mut report = VerifyReport {
        duplicates: journal.duplicates().to_vec(),
        ..VerifyReport::default()
    };
    let mut accounted = BTreeSet::new();
    for (_, shot) in plan.shots() {
        for frame in plan.frames_of(shot) {
            match journal.get(&frame) {
                None => report.missing.push(frame),
                Some(FrameRecord::Gap { reason }) => report.gaps.push((frame, reason.clone())),
                Some(FrameRecord::Captured { len, crc32 }) => {
                    let path = frame_path(dir, &frame, manifest.frame_encoding);
                    accounted.insert(path.clone());
                    match std::fs::read(&path) {
                        Err(e) => report.corrupt.push((frame, format!("{}: {e}", path.display()))),
                        Ok(bytes) if bytes.len() as u64 != *len => report.corrupt.push((
                            frame,
                            format!("{}: {} bytes, journal says {len}", path.display(), bytes.len()),
                        )),
                        Ok(bytes) if crc32fast::hash(&bytes) != *crc32 => report
                            .corrupt
                            .push((frame, format!("{}: checksum mismatch", path.display()))),
                        Ok(_) => report.frames_ok += 1,
                    }
                }
            }
        }
    }
    report.outside_plan = journal
        .records()
        .keys()
        .filter(|f| !plan.contains(f))
        .copied()
        .collect();
    report.extra = walk_files(&dir.join(FRAMES_DIR))?
        .into_iter()
        .filter(|p| !accounted.contains(p))
        .collect();
    Ok(report)
}
