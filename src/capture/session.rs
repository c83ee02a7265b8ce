//! A capture session on disk: a self-contained directory later stages read.
//!
//! ```text
//! SESSION/
//!   session.toml            manifest: rig (copied), paint, sample, backend, plan, times, status
//!   journal.log             append-only, checksummed record of completed frames
//!   frames/loop2/L017/C103.png
//! ```
//!
//! The manifest is rewritten atomically (temporary file, fsync, rename, directory fsync)
//! whenever the status changes. Format in README.md, "Capture sessions".

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::journal::{FrameRecord, Journal, JournalError};
use super::storage::{DiskStorage, Storage, TEMP_SUFFIX};
use crate::dome::ImageEncoding;
use crate::plan::{CapturePlan, FrameId};
use crate::rig::Rig;

/// The session format version this build reads and writes.
pub const SESSION_FORMAT_VERSION: u32 = 1;

pub const MANIFEST_FILE: &str = "session.toml";
pub const JOURNAL_FILE: &str = "journal.log";
pub const FRAMES_DIR: &str = "frames";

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
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// An open session.
pub struct Session {
    pub dir: PathBuf,
    pub manifest: SessionManifest,
    pub journal: Journal,
    pub plan: CapturePlan,
}

/// The current time as RFC 3339 (UTC, seconds).
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string()
}

impl Session {
    /// Creates a new session in `dir`, which must not exist or be empty.
    pub fn create(dir: &Path, manifest: SessionManifest) -> Result<Session, SessionError> {
        if dir.exists() && std::fs::read_dir(dir).map_err(io_err(dir))?.next().is_some() {
            return Err(SessionError::NotEmpty {
                path: dir.to_path_buf(),
            });
        }
        std::fs::create_dir_all(dir.join(FRAMES_DIR)).map_err(io_err(dir))?;
        let plan = manifest.capture_plan();
        let journal = Journal::create(&dir.join(JOURNAL_FILE))?;
        let session = Session {
            dir: dir.to_path_buf(),
            manifest,
            journal,
            plan,
        };
        session.write_manifest()?;
        Ok(session)
    }

    /// Opens a session to resume it: reads the manifest, opens the journal (cutting off a
    /// torn last record) and deletes leftover temporary files.
    pub fn open(dir: &Path) -> Result<Session, SessionError> {
        let manifest = read_manifest(dir)?;
        let journal = Journal::open(&dir.join(JOURNAL_FILE))?;
        for path in walk_files(&dir.join(FRAMES_DIR))? {
            if path.to_string_lossy().ends_with(TEMP_SUFFIX) {
                std::fs::remove_file(&path).map_err(io_err(&path))?;
            }
        }
        let plan = manifest.capture_plan();
        Ok(Session {
            dir: dir.to_path_buf(),
            manifest,
            journal,
            plan,
        })
    }

    /// The file of a frame.
    pub fn frame_path(&self, frame: &FrameId) -> PathBuf {
        frame_path(&self.dir, frame, self.manifest.frame_encoding)
    }

    /// Rewrites `session.toml` durably.
    pub fn write_manifest(&self) -> Result<(), SessionError> {
        let text = toml::to_string(&self.manifest).map_err(|e| SessionError::Manifest {
            path: self.dir.join(MANIFEST_FILE),
            message: e.to_string(),
        })?;
        let path = self.dir.join(MANIFEST_FILE);
        let storage = DiskStorage::default();
        storage
            .write_durable(&path, text.as_bytes())
            .map_err(io_err(&path))?;
        storage.sync_dir(&self.dir).map_err(io_err(&self.dir))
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
