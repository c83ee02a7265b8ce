//! Capture sessions: the plan run on a dome backend, durably, resumably, with progress.
//!
//! - [`session`]: the session directory, its manifest, and `verify`.
//! - [`journal`]: the append-only, checksummed record of completed frames.
//! - [`storage`]: durable writes behind a trait (fsync, rename), and the crash-test hooks.
//! - [`engine`]: the capture engine: concurrency, retries, health, control, progress.
//! - [`lock`]: exclusive locks on a session, the daemon's data directory and the dome.
//! - [`led`]: dark frames of the LED target for geometric calibration.

pub mod engine;
pub mod journal;
pub mod led;
pub mod lock;
pub mod session;
pub mod storage;

pub use engine::{CaptureControl, CaptureEngine, CaptureError, EngineSettings, Progress, RunOutcome};
pub use lock::{Lock, LockError};
pub use session::{BackendSpec, CameraFailurePolicy, Session, SessionManifest, SessionStatus};

use std::path::Path;
use std::time::Duration;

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

/// Engine settings for a session: its failure policy, a frame-size estimate from its
/// backend (uncompressed RGB, an upper bound for PNG; 32 MB for a real camera's JPEG),
/// and the limit on a hardware call ([`operation_timeout`]).
pub fn settings_for(manifest: &SessionManifest) -> EngineSettings {
    let sim = match &manifest.backend {
        BackendSpec::Sim {
            resolution,
            supersample,
            ..
        } => Some((*resolution, *supersample)),
        BackendSpec::Ptp { ptp } => ptp
            .sim_config()
            .map(|c| ([c.resolution.0, c.resolution.1], c.supersample)),
    };
    let expected_frame_bytes = match sim {
        Some((r, _)) => u64::from(r[0]) * u64::from(r[1]) * 3 + 1024,
        None => 32 << 20,
    };
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    EngineSettings {
        on_camera_failure: manifest.on_camera_failure,
        expected_frame_bytes,
        operation_timeout: operation_timeout(sim.map(|(r, ss)| (manifest.rig.cameras.len(), r, ss)), cores),
        ..EngineSettings::default()
    }
}

/// Rendered samples per second and core that a simulated camera's limit allows for
/// (mini rig at 4000×3000 on 2 cores: about 3.6 M, PNG encoding included).
const SIM_SAMPLES_PER_CORE_SECOND: f64 = 1.0e6;

/// The limit on one hardware call: [`EngineSettings::default`]'s for a real camera. A
/// simulated camera's call includes its rendering, and every camera of a shot renders at
/// once on the machine's `cores`, so its limit adds the time for all `cameras` frames of
/// `resolution` (`supersample`² samples per pixel) at [`SIM_SAMPLES_PER_CORE_SECOND`].
/// Without it, a 4000×3000 shot of the 13-camera mini rig (about 23 s on 2 cores) timed
/// out under a parallel build.
pub fn operation_timeout(sim: Option<(usize, [u32; 2], u32)>, cores: usize) -> Duration {
    let base = EngineSettings::default().operation_timeout;
    match sim {
        None => base,
        Some((cameras, resolution, supersample)) => {
            let samples = cameras as f64
                * f64::from(resolution[0])
                * f64::from(resolution[1])
                * f64::from(supersample.max(1)).powi(2);
            base + Duration::from_secs_f64(samples / (SIM_SAMPLES_PER_CORE_SECOND * cores.max(1) as f64))
        }
    }
}

/// Whether a backend drives real hardware (USB or PTP/IP cameras), whose runs must hold
/// the dome's [`lock::Lock::dome`]; simulated backends need none.
pub fn drives_hardware(backend: &BackendSpec) -> bool {
    match backend {
        BackendSpec::Sim { .. } => false,
        BackendSpec::Ptp { ptp } => ptp.sim_config().is_none(),
    }
}

/// Whether `dir` holds a session manifest.
pub fn is_session(dir: &Path) -> bool {
    dir.join(session::MANIFEST_FILE).is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_simulated_camera_gets_time_for_the_whole_shot_to_render() {
        let base = EngineSettings::default().operation_timeout;
        assert_eq!(operation_timeout(None, 2), base);
        // Mini rig at 4000×3000 on 2 cores: a shot takes about 23 s to render.
        let full = operation_timeout(Some((13, [4000, 3000], 1)), 2);
        assert!(full >= base + Duration::from_secs(60), "{full:?}");
        assert!(operation_timeout(Some((13, [4000, 3000], 1)), 8) < full);
        assert!(operation_timeout(Some((13, [4000, 3000], 2)), 2) > full);
        // The test size adds well under a second.
        let small = operation_timeout(Some((13, [256, 192], 1)), 2);
        assert!(small > base && small < base + Duration::from_secs(1), "{small:?}");
    }
}
