//! Recalibration runs that need the dome, composed from the one-way stages.
//!
//! - Geometric: the LED frames captured through the hardware trait
//!   ([`crate::capture::led`]), then solved from the files ([`crate::calibration::procedure`]).
//!   The run directory holds `PK/CNNN.png` (the frames), `geometric.toml` (the calibration
//!   file) and `quality.json` (the per-camera quality table).
//! - Radiometric: a calibration capture of the full plan (every frame shows the four
//!   reflectance standards beside the sample, in every exposure loop) written as an ordinary
//!   session under `capture/`, then [`crate::radiometry::calibrate_session`] on it. The run
//!   directory holds `capture/` and `radiometric.toml`.

use std::path::{Path, PathBuf};

use crate::calibration::file::CalibrationFile;
use crate::calibration::procedure::{GeometricRun, ProcedureError, ProcedureOptions, calibrate_from_frames};
use crate::capture::engine::Progress;
use crate::capture::led::{LedCaptureError, capture_led_placement};
use crate::capture::storage::DiskStorage;
use crate::capture::{
    CaptureControl, CaptureEngine, CaptureError, EngineSettings, RunOutcome, Session, SessionManifest,
};
use crate::dome::{Dome, ExposureSetting};
use crate::plan::CameraId;
use crate::radiometry::{CalibrateOptions, CalibrationReport, RadiometryError};
use crate::rig::Rig;
use crate::rig::target::LedTarget;

/// Why a geometric recalibration failed.
#[derive(Debug, thiserror::Error)]
pub enum RecalibrationError {
    #[error("placement {placement}: the board could not be placed: {reason}")]
    Placement { placement: usize, reason: String },
    #[error(transparent)]
    Capture(#[from] LedCaptureError),
    #[error(transparent)]
    Solve(#[from] ProcedureError),
    #[error("{}: {message}", path.display())]
    Write { path: PathBuf, message: String },
    #[error("calibration capture: {0}")]
    CalibrationCapture(#[from] CaptureError),
    #[error("calibration capture {}: {message}", path.display())]
    CaptureStopped { path: PathBuf, message: String },
    #[error(transparent)]
    Radiometry(#[from] RadiometryError),
}

/// Progress of a run: frames captured so far, of the total.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LedProgress {
    pub placement: usize,
    pub frames_done: usize,
    pub frames_total: usize,
}

/// A finished run: the solve, and where its calibration file is.
pub struct GeometricRecalibration {
    pub run: GeometricRun,
    pub file: PathBuf,
}

/// What a geometric recalibration run covers.
pub struct LedRun<'a> {
    pub rig: &'a Rig,
    pub target: &'a LedTarget,
    /// Board placements (0 defines the sample frame).
    pub placements: usize,
    /// The run directory.
    pub out: &'a Path,
    pub options: &'a ProcedureOptions,
}

/// Captures the LED board at every placement with every camera, solves, and writes the
/// run directory. `place(k)` puts the board at placement k at once
/// ([`crate::dome::sim::SimDome::place_board`]); see [`recalibrate_geometric_placed`] for
/// a placement that waits.
pub async fn recalibrate_geometric<D: Dome>(
    dome: &D,
    spec: LedRun<'_>,
    mut place: impl FnMut(usize) -> Result<(), String>,
    progress: impl FnMut(LedProgress),
) -> Result<GeometricRecalibration, RecalibrationError> {
    recalibrate_geometric_placed(dome, spec, |k| std::future::ready(place(k)), progress).await
}

/// [`recalibrate_geometric`] with a placement step that returns once the board stands at
/// placement k: when a lab operator confirms it (the daemon waits for the confirming
/// request), or at once in a simulator. An error from it ends the run (an abort).
pub async fn recalibrate_geometric_placed<D: Dome, F: Future<Output = Result<(), String>>>(
    dome: &D,
    spec: LedRun<'_>,
    mut place: impl FnMut(usize) -> F,
    mut progress: impl FnMut(LedProgress),
) -> Result<GeometricRecalibration, RecalibrationError> {
    let LedRun {
        rig,
        target,
        placements,
        out,
        options,
    } = spec;
    let cameras: Vec<CameraId> = rig.cameras.iter().map(|c| CameraId(c.id)).collect();
    // The LEDs are bright: the lowest ISO of the rig's loops.
    let lowest = rig
        .loops
        .iter()
        .min_by_key(|l| l.iso)
        .expect("a validated rig has loops");
    let setting = ExposureSetting::from_loop(lowest);
    let total = cameras.len() * placements;
    for k in 0..placements {
        place(k)
            .await
            .map_err(|reason| RecalibrationError::Placement { placement: k, reason })?;
        let outcomes = capture_led_placement(dome, &cameras, setting, k, out).await?;
        for o in outcomes.iter().filter(|o| o.result.is_err()) {
            tracing::warn!(camera = %o.camera, placement = k, error = ?o.result, "LED frame missing");
        }
        progress(LedProgress {
            placement: k,
            frames_done: (k + 1) * cameras.len(),
            frames_total: total,
        });
    }
    let (rig, target, options, dir) = (rig.clone(), target.clone(), options.clone(), out.to_path_buf());
    let run = tokio::task::spawn_blocking(move || {
        calibrate_from_frames(&dir, placements, &rig, &target, &options).map(|run| (run, rig, target))
    })
    .await
    .map_err(|e| RecalibrationError::Write {
        path: out.to_path_buf(),
        message: format!("solve task failed: {e}"),
    })?;
    let (run, rig, target) = run?;
    let file = out.join("geometric.toml");
    CalibrationFile::from_calibration(&run.calibration, &rig.name, &target.name)
        .save(&file)
        .map_err(|e| RecalibrationError::Write {
            path: file.clone(),
            message: e.to_string(),
        })?;
    let quality = out.join("quality.json");
    let json = serde_json::to_string_pretty(&run.cameras).expect("quality rows serialise");
    std::fs::write(&quality, json).map_err(|e| RecalibrationError::Write {
        path: quality.clone(),
        message: e.to_string(),
    })?;
    Ok(GeometricRecalibration { run, file })
}

/// Placement `k` (board → world) in words, for the operator: how far the board is tilted
/// and towards which azimuth, how it is turned in plane, and where its centre is.
pub fn placement_description(k: usize, pose: &crate::geometry::Pose) -> String {
    let normal = pose.rotation * nalgebra::Vector3::z();
    let tilt = normal.z.clamp(-1.0, 1.0).acos().to_degrees();
    let c = pose.center * 1000.0;
    let centre = format!(
        "centre at ({:.0}, {:.0}, {:.0}) mm from the sample centre",
        c.x, c.y, c.z
    );
    if k == 0 {
        return format!("flat in the sample plane, rows along x, {centre}: it defines the sample frame");
    }
    // The board's x axis, seen from above: its turn in the sample plane.
    let x = pose.rotation * nalgebra::Vector3::x();
    let turn = x.y.atan2(x.x).to_degrees();
    if tilt < 0.5 {
        return format!("flat, turned {turn:.0}° in plane, {centre}");
    }
    let towards = normal.y.atan2(normal.x).to_degrees();
    format!("tilted {tilt:.0}° towards azimuth {towards:.0}°, rows turned {turn:.0}°, {centre}")
}

/// The directory of a radiometric run's calibration capture.
pub fn radiometric_capture_dir(out: &Path) -> PathBuf {
    out.join("capture")
}

/// A finished radiometric run: the calibration report, and where its file is.
pub struct RadiometricRecalibration {
    pub report: CalibrationReport,
    pub file: PathBuf,
    /// Frames of the calibration capture.
    pub frames: usize,
}

/// Captures the full plan into `out/capture` with `manifest` (its backend describes
/// `dome`), then learns the response curves, black levels and loop exposures from the
/// standards in those frames and writes `out/radiometric.toml`. `control` pauses or aborts
/// the capture; an aborted capture is an error and writes no calibration.
pub async fn recalibrate_radiometric<D: Dome + 'static>(
    dome: std::sync::Arc<D>,
    manifest: SessionManifest,
    settings: EngineSettings,
    out: &Path,
    options: &CalibrateOptions,
    control: CaptureControl,
    mut progress: impl FnMut(&Progress),
) -> Result<RadiometricRecalibration, RecalibrationError> {
    let dir = radiometric_capture_dir(out);
    let session = Session::create(&dir, manifest).map_err(CaptureError::from)?;
    let mut engine = CaptureEngine::new(
        dome,
        std::sync::Arc::new(DiskStorage::new()),
        session,
        settings,
        control,
    );
    let mut watch = engine.progress();
    let outcome = {
        let run = engine.run();
        tokio::pin!(run);
        loop {
            tokio::select! {
                outcome = &mut run => break outcome?,
                changed = watch.changed() => {
                    if changed.is_ok() {
                        progress(&watch.borrow_and_update());
                    }
                }
            }
        }
    };
    progress(&watch.borrow());
    let frames = engine.session().journal.records().len();
    drop(engine);
    if outcome != RunOutcome::Complete {
        return Err(RecalibrationError::CaptureStopped {
            path: dir,
            message: "aborted before the plan was complete; no calibration written".into(),
        });
    }
    let file = out.join("radiometric.toml");
    let (d, f, o) = (dir.clone(), file.clone(), options.clone());
    let report = tokio::task::spawn_blocking(move || crate::radiometry::calibrate_session(&d, &f, &o))
        .await
        .map_err(|e| RecalibrationError::Write {
            path: file.clone(),
            message: format!("calibration task failed: {e}"),
        })??;
    Ok(RadiometricRecalibration { report, file, frames })
}
