//! Capture sessions: the plan run on a dome backend, durably, resumably, with progress.
//!
//! - [`session`]: the session directory, its manifest, and `verify`.
//! - [`journal`]: the append-only, checksummed record of completed frames.
//! - [`storage`]: durable writes behind a trait (fsync, rename), and the crash-test hooks.
//! - [`engine`]: the capture engine: concurrency, retries, health, control, progress.
//! - [`led`]: dark frames of the LED target for geometric calibration.

pub mod engine;
pub mod journal;
pub mod led;
pub mod session;
pub mod storage;

pub use engine::{CaptureControl, CaptureEngine, CaptureError, EngineSettings, Progress, RunOutcome};
pub use session::{BackendSpec, CameraFailurePolicy, Session, SessionManifest, SessionStatus};

use std::path::Path;

use crate::dome::ImageEncoding;
use crate::dome::sim::{SimConfig, SimDome};
use crate::model::{Paint, PaintError};
use crate::rig::Rig;

/// The manifest of a new session.
pub fn new_manifest(
    rig: Rig,
    paint: &str,
    sample: &str,
    backend: BackendSpec,
    on_camera_failure: CameraFailurePolicy,
) -> SessionManifest {
    let plan = crate::plan::CapturePlan::from_rig(&rig);
    SessionManifest {
        format_version: session::SESSION_FORMAT_VERSION,
        software: format!("paintdome {}", env!("CARGO_PKG_VERSION")),
        paint: paint.to_string(),
        sample: sample.to_string(),
        status: SessionStatus::Running,
        started: session::now_rfc3339(),
        ended: None,
        calibration: "none".into(),
        on_camera_failure,
        frame_encoding: match backend {
            BackendSpec::Sim { .. } => ImageEncoding::Png,
        },
        message: String::new(),
        backend,
        plan: session::PlanSummary {
            loops: plan.loops.len(),
            flashes: plan.flash_count,
            cameras: plan.camera_count,
            shots: plan.shot_count(),
            frames: plan.frame_count(),
        },
        rig,
    }
}

/// The simulated dome a session's manifest describes (for a new run or a resume).
pub fn sim_dome_for(manifest: &SessionManifest) -> Result<SimDome, PaintError> {
    let BackendSpec::Sim {
        seed,
        resolution,
        supersample,
    } = manifest.backend.clone();
    let paint = Paint::resolve(&manifest.paint)?;
    let config = SimConfig {
        seed,
        resolution: (resolution[0], resolution[1]),
        supersample,
        ..SimConfig::default()
    };
    Ok(SimDome::new(manifest.rig.clone(), &paint, config))
}

/// Engine settings for a session: its failure policy, and a frame-size estimate from its
/// backend (uncompressed RGB, an upper bound for PNG).
pub fn settings_for(manifest: &SessionManifest) -> EngineSettings {
    let BackendSpec::Sim { resolution, .. } = &manifest.backend;
    EngineSettings {
        on_camera_failure: manifest.on_camera_failure,
        expected_frame_bytes: u64::from(resolution[0]) * u64::from(resolution[1]) * 3 + 1024,
        ..EngineSettings::default()
    }
}

/// Whether `dir` holds a session manifest.
pub fn is_session(dir: &Path) -> bool {
    dir.join(session::MANIFEST_FILE).is_file()
}
