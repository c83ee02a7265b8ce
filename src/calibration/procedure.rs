//! The whole geometric calibration from a directory of LED frames (`PK/CNNN.png`, as
//! [`crate::capture::led`] writes them): detect and number the LEDs of every frame, solve
//! (step I, optionally per-camera intrinsics), reject cameras that do not fit, and grade
//! every camera.
//!
//! Degrading gracefully: a missing or undetectable frame drops that view; a camera left
//! with no usable view, one the solver refuses, or one whose reprojection error is far
//! above the others' is left out of the solve (so that it cannot bend the shared
//! intrinsics) and flagged. The calibration then covers the remaining cameras.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rayon::prelude::*;

use super::detect::{DetectParams, detect_leds};
use super::geometric::{
    BoardView, CalibrationError, CalibrationOptions, CameraObservations, GeometricCalibration, calibrate,
};
use crate::geometry::Pose;
use crate::rig::Rig;
use crate::rig::target::LedTarget;

/// Board placements that constrain every camera of the dome: flat in the sample plane
/// (placement 0, which defines the sample frame); 1–6 tilted by 20° about six axes,
/// turned in plane and moved by millimetres; 7–12 tilted by 45° towards six azimuths 60°
/// apart (on a wedge that raises the board's centre by 15 mm), so that every grazing camera (θ ≥ 60°) also sees the board within
/// ~40° of face-on, where its LEDs are found 3–4× more precisely than at its own θ and
/// its focal length (and with it its distance, Δd/d ≈ Δf/f) is pinned down. The solver
/// estimates placements 1…; only placement 0 must be exact. These are what an operator is
/// asked for, and what the simulated dome shows; a run may use the first few.
pub fn suggested_placements() -> Vec<Pose> {
    let about = |axis: Vector3<f64>, deg: f64| {
        Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians())
    };
    let mut flat_and_gentle = vec![
        Pose {
            rotation: Rotation3::identity(),
            center: Point3::origin(),
        },
        Pose {
            rotation: about(Vector3::x(), 20.0) * about(Vector3::z(), 30.0),
            center: Point3::new(0.01, -0.005, 0.003),
        },
        Pose {
            rotation: about(Vector3::y(), -20.0) * about(Vector3::x(), 5.0) * about(Vector3::z(), -20.0),
            center: Point3::new(-0.008, 0.01, 0.0),
        },
        Pose {
            rotation: about(Vector3::new(1.0, -1.0, 0.0), -20.0) * about(Vector3::z(), 60.0),
            center: Point3::new(0.005, 0.008, -0.002),
        },
        Pose {
            rotation: about(Vector3::x(), -20.0) * about(Vector3::z(), -40.0),
            center: Point3::new(-0.006, 0.004, 0.002),
        },
        Pose {
            rotation: about(Vector3::y(), 20.0) * about(Vector3::z(), 15.0),
            center: Point3::new(0.004, -0.009, 0.001),
        },
        Pose {
            rotation: about(Vector3::new(1.0, 1.0, 0.0), 20.0) * about(Vector3::z(), -70.0),
            center: Point3::new(-0.003, -0.006, -0.001),
        },
    ];
    // Tilting about the in-plane axis at azimuth α turns the normal towards α − 90°.
    let steep = (0..6).map(|k| {
        let alpha = (30.0 + 60.0 * f64::from(k)).to_radians();
        let shift = 0.004 * f64::from(k % 3) - 0.004;
        Pose {
            rotation: about(Vector3::new(alpha.cos(), alpha.sin(), 0.0), 45.0)
                * about(Vector3::z(), 25.0 * f64::from(k) - 60.0),
            center: Point3::new(shift, -0.5 * shift, 0.015),
        }
    });
    flat_and_gentle.extend(steep);
    flat_and_gentle
}

/// Thresholds of the procedure.
#[derive(Clone, Debug)]
pub struct ProcedureOptions {
    pub calibration: CalibrationOptions,
    pub detect: DetectParams,
    /// A camera whose RMS reprojection error exceeds this is flagged, pixels.
    pub max_rms_px: f64,
    /// A camera whose RMS exceeds both `max_rms_px` and this multiple of the median
    /// camera's RMS is left out and the solve repeated without it.
    pub outlier_factor: f64,
    /// A camera with fewer numbered LEDs over all its views is flagged.
    pub min_leds_per_camera: usize,
    /// Solves at most this often (each further solve leaves out more cameras).
    pub max_solves: usize,
}

impl Default for ProcedureOptions {
    fn default() -> ProcedureOptions {
        ProcedureOptions {
            // Step I, then each camera's own intrinsics: real cameras' focal lengths differ
            // by about 1 %, which shared intrinsics turn into centimetres of pose error.
            calibration: CalibrationOptions {
                per_camera_intrinsics: true,
                ..CalibrationOptions::default()
            },
            detect: DetectParams::default(),
            max_rms_px: 0.1,
            outlier_factor: 5.0,
            min_leds_per_camera: 100,
            max_solves: 4,
        }
    }
}

/// Something wrong with one camera.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
#[serde(tag = "flag", rename_all = "kebab-case")]
pub enum QualityFlag {
    /// A placement's frame is absent or unreadable.
    FrameMissing { placement: usize, reason: String },
    /// The LEDs of a frame could not be detected and numbered.
    NotDetected { placement: usize, reason: String },
    /// Fewer numbered LEDs than the threshold, over all views.
    FewLeds { found: usize, needed: usize },
    /// RMS reprojection error above the threshold.
    HighRms { rms_px: f64, limit_px: f64 },
    /// Left out of the solve; the camera has no calibration.
    Excluded { reason: String },
}

impl std::fmt::Display for QualityFlag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            QualityFlag::FrameMissing { placement, reason } => {
                write!(f, "P{placement} frame missing: {reason}")
            }
            QualityFlag::NotDetected { placement, reason } => {
                write!(f, "P{placement} not detected: {reason}")
            }
            QualityFlag::FewLeds { found, needed } => write!(f, "only {found} LEDs (< {needed})"),
            QualityFlag::HighRms { rms_px, limit_px } => write!(f, "RMS {rms_px:.3} px > {limit_px} px"),
            QualityFlag::Excluded { reason } => write!(f, "excluded: {reason}"),
        }
    }
}

/// One row of the quality table.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CameraQuality {
    pub camera: u16,
    /// Numbered LEDs per placement (0 where the frame is missing or undetected).
    pub leds_found: Vec<usize>,
    /// √(Σ‖e‖²/N) of the camera in the final solve, if it is calibrated.
    pub rms_px: Option<f64>,
    pub max_error_px: Option<f64>,
    /// What makes the camera doubtful.
    pub flags: Vec<QualityFlag>,
    /// Placements the camera did not see (a grazing camera misses a board tilted away):
    /// not a fault while enough LEDs remain.
    pub notes: Vec<QualityFlag>,
}

impl CameraQuality {
    /// Calibrated with no flag.
    pub fn is_good(&self) -> bool {
        self.rms_px.is_some() && self.flags.is_empty()
    }
}

/// A finished geometric calibration run.
#[derive(Clone, Debug)]
pub struct GeometricRun {
    pub calibration: GeometricCalibration,
    pub cameras: Vec<CameraQuality>,
    pub frames: usize,
    /// Wall time of detection over all frames, divided by their number, seconds.
    pub detect_seconds_per_frame: f64,
    /// Wall time of all solves, seconds.
    pub solve_seconds: f64,
    pub solves: usize,
}

/// Why a run produced no calibration at all.
#[derive(Debug, thiserror::Error)]
pub enum ProcedureError {
    #[error("{}: no LED frames found (expected PK/CNNN.png)", dir.display())]
    NoFrames { dir: PathBuf },
    #[error("no camera is usable: {}", summary)]
    NothingUsable { summary: String },
    #[error(transparent)]
    Solve(#[from] CalibrationError),
}

/// The camera a solver error names, if it names exactly one.
fn blamed_camera(e: &CalibrationError) -> Option<u16> {
    use CalibrationError::*;
    match e {
        UnknownCamera { camera, .. }
        | MixedResolutions { camera, .. }
        | EmptyResolution { camera, .. }
        | LedOutsideBoard { camera, .. }
        | DuplicateLed { camera, .. }
        | TooFewLeds { camera, .. }
        | DegenerateView { camera, .. }
        | NoViews { camera }
        | BehindCamera { camera, .. }
        | FarFromNominal { camera, .. } => Some(*camera),
        _ => None,
    }
}

/// One frame's view of the board and the frame size, or why there is none.
type Detected = Result<(BoardView, (u32, u32)), QualityFlag>;

/// Calibrates the rig's cameras from the LED frames of `placements` placements in `dir`.
pub fn calibrate_from_frames(
    dir: &Path,
    placements: usize,
    rig: &Rig,
    target: &LedTarget,
    options: &ProcedureOptions,
) -> Result<GeometricRun, ProcedureError> {
    let jobs: Vec<(u16, usize)> = rig
        .cameras
        .iter()
        .flat_map(|c| (0..placements).map(move |k| (c.id, k)))
        .collect();
    let start = Instant::now();
    let detected: Vec<(u16, usize, Detected)> = jobs
        .par_iter()
        .map(|&(camera, k)| {
            let path = dir
                .join(format!("P{k}"))
                .join(format!("{}.png", crate::plan::CameraId(camera)));
            let frame = match image::open(&path) {
                Ok(img) => img.to_rgb8(),
                Err(e) => {
                    let reason = format!("{}: {e}", path.display());
                    return (camera, k, Err(QualityFlag::FrameMissing { placement: k, reason }));
                }
            };
            let result = match detect_leds(&frame, target, &options.detect) {
                Ok(d) => Ok((BoardView::from_detections(k, &d), frame.dimensions())),
                Err(e) => Err(QualityFlag::NotDetected {
                    placement: k,
                    reason: e.to_string(),
                }),
            };
            (camera, k, result)
        })
        .collect();
    let detect_seconds = start.elapsed().as_secs_f64();
    let frames = detected
        .iter()
        .filter(|(_, _, r)| !matches!(r, Err(QualityFlag::FrameMissing { .. })))
        .count();
    if frames == 0 {
        return Err(ProcedureError::NoFrames {
            dir: dir.to_path_buf(),
        });
    }

    let mut quality: BTreeMap<u16, CameraQuality> = rig
        .cameras
        .iter()
        .map(|c| {
            (
                c.id,
                CameraQuality {
                    camera: c.id,
                    leds_found: vec![0; placements],
                    rms_px: None,
                    max_error_px: None,
                    flags: Vec::new(),
                    notes: Vec::new(),
                },
            )
        })
        .collect();
    let min_view = options.calibration.solver.min_leds_per_view.max(4);
    let mut observations: BTreeMap<u16, CameraObservations> = BTreeMap::new();
    for (camera, k, result) in detected {
        let q = quality.get_mut(&camera).expect("a rig camera");
        match result {
            Err(flag @ QualityFlag::NotDetected { .. }) => q.notes.push(flag),
            Err(flag) => q.flags.push(flag),
            Ok((view, resolution)) => {
                q.leds_found[k] = view.leds.len();
                if view.leds.len() < min_view {
                    q.notes.push(QualityFlag::NotDetected {
                        placement: k,
                        reason: format!("{} LEDs, at least {min_view} needed", view.leds.len()),
                    });
                    continue;
                }
                observations
                    .entry(camera)
                    .or_insert_with(|| CameraObservations {
                        camera,
                        resolution,
                        views: Vec::new(),
                    })
                    .views
                    .push(view);
            }
        }
    }
    for q in quality.values_mut() {
        let found: usize = q.leds_found.iter().sum();
        if found < options.min_leds_per_camera {
            q.flags.push(QualityFlag::FewLeds {
                found,
                needed: options.min_leds_per_camera,
            });
        }
    }

    let solve_start = Instant::now();
    let mut solves = 0;
    let calibration = loop {
        if observations.is_empty() {
            let mut summary = String::new();
            for q in quality.values().filter(|q| !q.flags.is_empty()).take(5) {
                let _ = write!(summary, "camera {}: {}; ", q.camera, q.flags[0]);
            }
            return Err(ProcedureError::NothingUsable { summary });
        }
        solves += 1;
        let obs: Vec<CameraObservations> = observations.values().cloned().collect();
        match calibrate(&obs, target, rig, &options.calibration) {
            Err(e) => match blamed_camera(&e) {
                Some(camera) if solves < options.max_solves && observations.len() > 1 => {
                    observations.remove(&camera);
                    if let Some(q) = quality.get_mut(&camera) {
                        q.flags.push(QualityFlag::Excluded {
                            reason: e.to_string(),
                        });
                    }
                }
                _ => return Err(e.into()),
            },
            Ok(cal) => {
                let mut rms: Vec<f64> = cal.cameras.iter().map(|c| c.rms_px).collect();
                rms.sort_by(f64::total_cmp);
                let median = rms[rms.len() / 2];
                let limit = options.max_rms_px.max(options.outlier_factor * median);
                let outliers: Vec<(u16, f64)> = cal
                    .cameras
                    .iter()
                    .filter(|c| c.rms_px > limit)
                    .map(|c| (c.camera, c.rms_px))
                    .collect();
                if outliers.is_empty() || solves >= options.max_solves || outliers.len() == cal.cameras.len()
                {
                    break cal;
                }
                for (camera, rms_px) in outliers {
                    observations.remove(&camera);
                    if let Some(q) = quality.get_mut(&camera) {
                        q.flags.push(QualityFlag::Excluded {
                            reason: format!(
                                "RMS {rms_px:.3} px, over {:.1}× the median camera's {median:.4} px",
                                options.outlier_factor
                            ),
                        });
                    }
                }
            }
        }
    };
    let solve_seconds = solve_start.elapsed().as_secs_f64();
    for c in &calibration.cameras {
        let q = quality.get_mut(&c.camera).expect("a rig camera");
        q.rms_px = Some(c.rms_px);
        q.max_error_px = Some(c.max_error_px);
        if c.rms_px > options.max_rms_px {
            q.flags.push(QualityFlag::HighRms {
                rms_px: c.rms_px,
                limit_px: options.max_rms_px,
            });
        }
    }
    Ok(GeometricRun {
        calibration,
        cameras: quality.into_values().collect(),
        frames,
        detect_seconds_per_frame: detect_seconds / jobs.len().max(1) as f64,
        solve_seconds,
        solves,
    })
}

impl GeometricRun {
    /// The per-camera quality table, one line per camera, flagged cameras marked `!`.
    pub fn quality_table(&self) -> String {
        let mut out = String::from("camera  LEDs per placement        RMS px   max px  flags\n");
        for q in &self.cameras {
            let leds = q
                .leds_found
                .iter()
                .map(|n| format!("{n:>3}"))
                .collect::<Vec<_>>()
                .join(" ");
            let num = |v: Option<f64>| v.map_or("     -".to_string(), |v| format!("{v:>6.3}"));
            let flags = q
                .flags
                .iter()
                .map(|f| f.to_string())
                .chain(q.notes.iter().map(|n| format!("({n})")))
                .collect::<Vec<_>>()
                .join("; ");
            let _ = writeln!(
                out,
                "{} C{:03}  {leds:<24}  {}   {}  {flags}",
                if q.is_good() { ' ' } else { '!' },
                q.camera,
                num(q.rms_px),
                num(q.max_error_px)
            );
        }
        let bad = self.cameras.iter().filter(|q| !q.is_good()).count();
        let _ = writeln!(
            out,
            "{} of {} cameras calibrated, {bad} flagged; overall RMS {:.4} px over {} LEDs",
            self.calibration.cameras.len(),
            self.cameras.len(),
            self.calibration.rms_px,
            self.calibration.point_count
        );
        out
    }
}
