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

use crate::dome::ptp::backend::PtpDome;
use crate::dome::ptp::client::ClientConfig;
use crate::dome::ptp::spec::{PtpBackendError, PtpLink, open_ptp_dome};
use crate::dome::sim::{SimConfig, SimDome};
use crate::dome::{CameraStatus, Dome, DomeError, ExposureSetting, Frame, ImageEncoding};
use crate::model::{Paint, PaintError};
use crate::plan::{CameraId, FlashId};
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
        frame_encoding: match &backend {
            BackendSpec::Sim { .. } => ImageEncoding::Png,
            BackendSpec::Ptp { ptp } => match ptp.sim_config() {
                Some(sim) => sim.encoding,
                None => ImageEncoding::Jpeg,
            },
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

/// Why a session's dome could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error(transparent)]
    Paint(#[from] PaintError),
    #[error("the session's backend is {0}, not the simulated dome")]
    NotSim(&'static str),
    #[error("PTP backend: {0}")]
    Ptp(#[from] PtpBackendError),
}

/// The simulated dome a session's manifest describes (for a new run or a resume).
pub fn sim_dome_for(manifest: &SessionManifest) -> Result<SimDome, BackendError> {
    let BackendSpec::Sim {
        seed,
        resolution,
        supersample,
    } = manifest.backend.clone()
    else {
        return Err(BackendError::NotSim("PTP"));
    };
    let paint = Paint::resolve(&manifest.paint)?;
    let config = SimConfig {
        seed,
        resolution: (resolution[0], resolution[1]),
        supersample,
        ..SimConfig::default()
    };
    Ok(SimDome::new(manifest.rig.clone(), &paint, config))
}

/// The dome of a session, whichever backend its manifest names.
pub enum SessionDome {
    Sim(Box<SimDome>),
    Ptp(PtpDome<PtpLink>),
}

/// Opens the dome a session's manifest describes (for a new run or a resume). PTP devices
/// that could not be opened are logged; their positions are offline.
pub async fn dome_for(manifest: &SessionManifest) -> Result<SessionDome, BackendError> {
    match &manifest.backend {
        BackendSpec::Sim { .. } => Ok(SessionDome::Sim(Box::new(sim_dome_for(manifest)?))),
        BackendSpec::Ptp { ptp } => {
            let opened = open_ptp_dome(&manifest.rig, ptp, &manifest.paint, ClientConfig::default()).await?;
            for (device, reason) in &opened.failed {
                tracing::warn!(device, reason, "PTP device not opened");
            }
            if !opened.assembly.missing.is_empty() {
                tracing::warn!(missing = ?opened.assembly.missing, "rig positions without a PTP camera");
            }
            Ok(SessionDome::Ptp(opened.dome))
        }
    }
}

macro_rules! on_dome {
    ($self:ident, $d:ident => $e:expr) => {
        match $self {
            SessionDome::Sim($d) => $e,
            SessionDome::Ptp($d) => $e,
        }
    };
}

impl Dome for SessionDome {
    fn cameras(&self) -> Vec<CameraStatus> {
        on_dome!(self, d => d.cameras())
    }

    async fn set_exposure(
        &self,
        camera: CameraId,
        setting: ExposureSetting,
    ) -> Result<ExposureSetting, DomeError> {
        on_dome!(self, d => d.set_exposure(camera, setting).await)
    }

    async fn arm(&self, camera: CameraId) -> Result<(), DomeError> {
        on_dome!(self, d => d.arm(camera).await)
    }

    async fn fire_flash(&self, flash: FlashId) -> Result<(), DomeError> {
        on_dome!(self, d => d.fire_flash(flash).await)
    }

    async fn fetch_frame(&self, camera: CameraId) -> Result<Frame, DomeError> {
        on_dome!(self, d => d.fetch_frame(camera).await)
    }

    async fn reset(&self, camera: CameraId) -> Result<(), DomeError> {
        on_dome!(self, d => d.reset(camera).await)
    }

    async fn expose_dark(&self) -> Result<(), DomeError> {
        on_dome!(self, d => d.expose_dark().await)
    }
}

/// Engine settings for a session: its failure policy, and a frame-size estimate from its
/// backend (uncompressed RGB, an upper bound for PNG; 32 MB for a real camera's JPEG).
pub fn settings_for(manifest: &SessionManifest) -> EngineSettings {
    let resolution = match &manifest.backend {
        BackendSpec::Sim { resolution, .. } => Some(*resolution),
        BackendSpec::Ptp { ptp } => ptp.sim_config().map(|c| [c.resolution.0, c.resolution.1]),
    };
    let expected_frame_bytes = match resolution {
        Some(r) => u64::from(r[0]) * u64::from(r[1]) * 3 + 1024,
        None => 32 << 20,
    };
    EngineSettings {
        on_camera_failure: manifest.on_camera_failure,
        expected_frame_bytes,
        ..EngineSettings::default()
    }
}

/// Whether `dir` holds a session manifest.
pub fn is_session(dir: &Path) -> bool {
    dir.join(session::MANIFEST_FILE).is_file()
}
