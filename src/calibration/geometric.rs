//! The two-step geometric calibration of the dome's cameras (Rump et al. 2008, §4.1).
//!
//! **Step I** ([`calibrate`]): every camera photographs the LED board, which lies at one
//! or more placements; all cameras share one set of intrinsics (focal lengths, principal
//! point, k1, k2), each has its own pose. Initialisation: Zhang's closed form from all
//! views' homographies ([`super::zhang`]), each view's extrinsics from its homography,
//! chained through the shared placements. Refinement: all poses, the shared intrinsics
//! and the placements jointly by Levenberg–Marquardt over sparse normal equations.
//!
//! **Step II** ([`refine_intrinsics`]): the poses are held; each camera's own intrinsics
//! are refined from a second observation (the zoom level the measurement uses), starting
//! from the step-I intrinsics with the focal lengths multiplied by the zoom factor.
//!
//! **Gauge.** The world frame is the sample frame: board placement 0 is, by definition, at
//! [`CalibrationOptions::reference_placement`] (identity: the board frame is the sample
//! frame, its LEDs in the plane z = 0). That fixes all 6 degrees of freedom; every other
//! placement is estimated.
//!
//! Reprojection errors are reported as OpenCV does: RMS = √(Σ‖e‖²/N) over N points.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Matrix3, Point2, Point3, Rotation3, Vector3};

use super::bundle::{
    self, BundleError, CameraParams, Covariances, FreeParameters, IntrinsicsSharing, LmSettings, Observation,
    Parameters, SolverReport,
};
use super::detect::LedDetections;
use super::homography::Homography;
use super::zhang::{self, BoardInCamera, PinholeIntrinsics, PrincipalPoint};
use crate::geometry::{CameraModel, Intrinsics, Pose};
use crate::rig::Rig;
use crate::rig::target::LedTarget;

/// One LED found in a frame: its place on the board's grid and its image position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LedPoint {
    pub row: usize,
    pub col: usize,
    /// Pixel (u, v) covers [u − ½, u + ½] × [v − ½, v + ½].
    pub pixel: Point2<f64>,
}

/// One frame of the board: at which placement, and the LEDs seen.
#[derive(Clone, Debug, PartialEq)]
pub struct BoardView {
    /// Index of the board placement; the same index means the same physical placement for
    /// every camera (and in step II, the same placement as in step I).
    pub placement: usize,
    pub leds: Vec<LedPoint>,
}

impl BoardView {
    /// Every numbered LED of a detection.
    pub fn from_detections(placement: usize, detections: &LedDetections) -> BoardView {
        BoardView {
            placement,
            leds: detections
                .found()
                .map(|(row, col, led)| LedPoint {
                    row,
                    col,
                    pixel: led.centre,
                })
                .collect(),
        }
    }
}

/// All frames of the board one camera took, at one readout resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraObservations {
    /// The camera's id in the rig.
    pub camera: u16,
    /// Frame size (width, height), pixels.
    pub resolution: (u32, u32),
    pub views: Vec<BoardView>,
}

/// Largest accepted deviation of a calibrated pose from the rig's nominal one; beyond it a
/// camera is taken to be mis-identified (swapped cables, wrong serial) or mis-numbered.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NominalTolerance {
    pub position_m: f64,
    pub rotation_deg: f64,
}

/// Solver settings shared by both steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolverOptions {
    /// Estimate k2 as well as k1. Off by default: in the dome's narrow field of view
    /// (f = 22 000 px at 4000 px width, so r ≤ 0.11 at the image corner) a change of k2 by
    /// 0.01 moves a point by < 0.001 px, so k2 is not observable; it is held at its
    /// initial value (the rig's nominal k2).
    pub estimate_k2: bool,
    /// Fewest LEDs a view needs to take part.
    pub min_leds_per_view: usize,
    pub max_iterations: usize,
    /// Stop when an accepted step lowers Σ‖e‖² by less than this fraction.
    pub relative_cost_tolerance: f64,
}

impl Default for SolverOptions {
    fn default() -> SolverOptions {
        SolverOptions {
            estimate_k2: false,
            min_leds_per_view: 8,
            max_iterations: 200,
            relative_cost_tolerance: 1e-12,
        }
    }
}

/// Settings of step I.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CalibrationOptions {
    /// Board-to-world pose of placement 0; this defines the sample frame (the gauge).
    pub reference_placement: Pose,
    /// After the shared-intrinsics solution, release each camera's own intrinsics and
    /// refine them jointly with all poses and placements. Not part of the paper's step I:
    /// one view of a planar board cannot fix a camera's intrinsics and pose together, so
    /// only cameras that saw two or more placements get their own; the others keep the
    /// shared set ([`CameraCalibration::own_intrinsics`]).
    pub per_camera_intrinsics: bool,
    /// Reject the calibration if a camera's pose lies further from its nominal pose.
    pub nominal_tolerance: Option<NominalTolerance>,
    pub solver: SolverOptions,
}

impl Default for CalibrationOptions {
    fn default() -> CalibrationOptions {
        CalibrationOptions {
            reference_placement: Pose {
                rotation: Rotation3::identity(),
                center: Point3::origin(),
            },
            per_camera_intrinsics: false,
            nominal_tolerance: Some(NominalTolerance {
                position_m: 0.05,
                rotation_deg: 5.0,
            }),
            solver: SolverOptions::default(),
        }
    }
}

/// The zoom factors of step II: focal length at the target zoom over that of step I.
#[derive(Clone, Debug, PartialEq)]
pub enum Zoom {
    /// The same factor for every camera.
    Uniform(f64),
    /// Per camera id; a camera without an entry is an error.
    PerCamera(BTreeMap<u16, f64>),
}

impl Zoom {
    fn factor(&self, camera: u16) -> Option<f64> {
        match self {
            Zoom::Uniform(z) => Some(*z),
            Zoom::PerCamera(m) => m.get(&camera).copied(),
        }
    }
}

/// How the intrinsics were started.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Initialisation {
    /// Zhang's closed form with the principal point estimated (Appendix B).
    ZhangPrincipalPointEstimated,
    /// Zhang's closed form with the principal point at the image centre.
    ZhangPrincipalPointAtCentre,
    /// The closed form failed; the rig's nominal intrinsics.
    Nominal,
    /// Step II: the step-I intrinsics times the zoom factors.
    Zoomed,
}

/// What a calibration holds: which parameters were estimated and which held.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CalibrationStage {
    /// Step I: shared intrinsics, per-camera poses.
    SharedIntrinsics,
    /// Step I followed by joint per-camera intrinsics and poses.
    PerCameraIntrinsics,
    /// Step II: per-camera intrinsics, poses held from step I.
    FixedExtrinsics,
}

impl CalibrationStage {
    /// The name used in calibration files.
    pub fn name(&self) -> &'static str {
        match self {
            CalibrationStage::SharedIntrinsics => "shared-intrinsics",
            CalibrationStage::PerCameraIntrinsics => "per-camera-intrinsics",
            CalibrationStage::FixedExtrinsics => "fixed-extrinsics",
        }
    }
}

/// One standard deviation of a calibrated camera's parameters, from the solver's
/// covariance σ²·(JᵀJ)⁻¹ (σ² from the residuals); 0 for parameters held fixed. These
/// reflect detection noise only, not model error (e.g. shared intrinsics that do not fit).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CameraUncertainty {
    /// Along the worst-determined direction (√ of the covariance's largest eigenvalue).
    pub center_m: f64,
    /// Rotation angle about the worst-determined axis.
    pub rotation_deg: f64,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub k1: f64,
    pub k2: f64,
}

/// One calibrated camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraCalibration {
    pub camera: u16,
    /// The readout (width, height) the intrinsics refer to, pixels.
    pub resolution: (u32, u32),
    pub intrinsics: Intrinsics,
    /// World-from-camera, in the sample frame.
    pub pose: Pose,
    /// √(Σ‖e‖²/N) over this camera's LEDs, pixels.
    pub rms_px: f64,
    /// Largest ‖e‖, pixels.
    pub max_error_px: f64,
    pub point_count: usize,
    /// The intrinsics were estimated from this camera's own views (false: they are the
    /// shared set of step I).
    pub own_intrinsics: bool,
    /// `None` if the solver's normal equations were singular.
    pub uncertainty: Option<CameraUncertainty>,
}

impl CameraCalibration {
    /// The camera read out at `resolution`, or at the calibrated resolution.
    pub fn camera_model(&self, resolution: Option<(u32, u32)>) -> CameraModel {
        let (w, h) = resolution.unwrap_or(self.resolution);
        CameraModel {
            pose: self.pose,
            intrinsics: self.intrinsics.scaled(self.resolution, (w, h)),
            width_px: w,
            height_px: h,
        }
    }
}

/// The result of a calibration step.
#[derive(Clone, Debug, PartialEq)]
pub struct GeometricCalibration {
    pub stage: CalibrationStage,
    /// Sorted by camera id.
    pub cameras: Vec<CameraCalibration>,
    /// Board-to-world pose of each placement; placement 0 is the reference.
    pub placements: Vec<Pose>,
    /// Step I's shared intrinsics (at the cameras' resolution); `None` after a per-camera
    /// stage.
    pub shared_intrinsics: Option<Intrinsics>,
    /// √(Σ‖e‖²/N) over all LEDs of all cameras, pixels.
    pub rms_px: f64,
    pub point_count: usize,
    pub initialisation: Initialisation,
    /// One report per refinement run, in order.
    pub solver: Vec<SolverReport>,
}

impl GeometricCalibration {
    pub fn camera(&self, id: u16) -> Option<&CameraCalibration> {
        self.cameras.iter().find(|c| c.camera == id)
    }
}

/// Why a calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("no observations: at least one camera must see the board")]
    NoObservations,
    #[error("camera {camera}: not in rig {rig}")]
    UnknownCamera { camera: u16, rig: String },
    #[error("camera {camera}: observed twice")]
    DuplicateCamera { camera: u16 },
    #[error(
        "camera {camera}: frames are {}×{} px, but other cameras' are {}×{} px; shared intrinsics need one resolution",
        resolution.0, resolution.1, expected.0, expected.1
    )]
    MixedResolutions {
        camera: u16,
        resolution: (u32, u32),
        expected: (u32, u32),
    },
    #[error("camera {camera}: frame size {}×{} px is empty", resolution.0, resolution.1)]
    EmptyResolution { camera: u16, resolution: (u32, u32) },
    #[error("camera {camera}, placement {placement}: LED ({row}, {col}) is outside the {rows}×{cols} board")]
    LedOutsideBoard {
        camera: u16,
        placement: usize,
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
    },
    #[error("camera {camera}, placement {placement}: LED ({row}, {col}) is listed twice")]
    DuplicateLed {
        camera: u16,
        placement: usize,
        row: usize,
        col: usize,
    },
    #[error("camera {camera}, placement {placement}: seen twice")]
    DuplicateView { camera: u16, placement: usize },
    #[error("camera {camera}, placement {placement}: {found} LEDs, at least {needed} needed")]
    TooFewLeds {
        camera: u16,
        placement: usize,
        found: usize,
        needed: usize,
    },
    #[error("camera {camera}, placement {placement}: the LEDs do not determine a homography (collinear?)")]
    DegenerateView { camera: u16, placement: usize },
    #[error("camera {camera}: no board views")]
    NoViews { camera: u16 },
    #[error("placement {placement}: seen by no camera (placements are numbered 0..{count})")]
    PlacementNotObserved { placement: usize, count: usize },
    #[error("placement {placement}: no camera's view of it yields a pose")]
    UnlinkedPlacement { placement: usize },
    #[error("cameras {cameras:?}: not linked to the reference placement 0 through shared placements")]
    Disconnected { cameras: Vec<u16> },
    #[error("camera {camera}, placement {placement}: the initial pose puts the board behind the camera")]
    BehindCamera { camera: u16, placement: usize },
    #[error(
        "camera {camera}: calibrated pose is {distance_m:.4} m and {angle_deg:.2}° from the nominal pose \
         (tolerance {tolerance_m} m, {tolerance_deg}°): wrong camera id or LED numbering?"
    )]
    FarFromNominal {
        camera: u16,
        distance_m: f64,
        angle_deg: f64,
        tolerance_m: f64,
        tolerance_deg: f64,
    },
    #[error("camera {camera}: not calibrated in step I")]
    NotInStepOne { camera: u16 },
    #[error("camera {camera}: zoom factor {zoom:?} is missing or not positive")]
    InvalidZoom { camera: u16, zoom: Option<f64> },
}

/// Observations checked and flattened for the solver, cameras in input order.
struct Prepared {
    ids: Vec<u16>,
    resolutions: Vec<(u32, u32)>,
    observations: Vec<Vec<Observation>>,
    /// Per camera: (placement, homography board (x, y) → pixel).
    homographies: Vec<Vec<(usize, Homography)>>,
    placement_count: usize,
}

fn prepare(
    observations: &[CameraObservations],
    target: &LedTarget,
    options: &SolverOptions,
) -> Result<Prepared, CalibrationError> {
    if observations.is_empty() {
        return Err(CalibrationError::NoObservations);
    }
    let mut seen = BTreeSet::new();
    let mut prepared = Prepared {
        ids: Vec::new(),
        resolutions: Vec::new(),
        observations: Vec::new(),
        homographies: Vec::new(),
        placement_count: 0,
    };
    let needed = options.min_leds_per_view.max(4);
    for cam in observations {
        let camera = cam.camera;
        if !seen.insert(camera) {
            return Err(CalibrationError::DuplicateCamera { camera });
        }
        if cam.resolution.0 == 0 || cam.resolution.1 == 0 {
            return Err(CalibrationError::EmptyResolution {
                camera,
                resolution: cam.resolution,
            });
        }
        if cam.views.is_empty() {
            return Err(CalibrationError::NoViews { camera });
        }
        let mut obs = Vec::new();
        let mut hs = Vec::new();
        let mut placements = BTreeSet::new();
        for view in &cam.views {
            let placement = view.placement;
            if !placements.insert(placement) {
                return Err(CalibrationError::DuplicateView { camera, placement });
            }
            let mut leds = BTreeSet::new();
            let mut pairs = Vec::with_capacity(view.leds.len());
            for led in &view.leds {
                let (row, col) = (led.row, led.col);
                if row >= target.rows || col >= target.cols {
                    return Err(CalibrationError::LedOutsideBoard {
                        camera,
                        placement,
                        row,
                        col,
                        rows: target.rows,
                        cols: target.cols,
                    });
                }
                if !leds.insert((row, col)) {
                    return Err(CalibrationError::DuplicateLed {
                        camera,
                        placement,
                        row,
                        col,
                    });
                }
                let board = target.led_position(row, col);
                pairs.push((board.xy(), led.pixel));
                obs.push(Observation {
                    placement,
                    board_point: board.coords,
                    pixel: led.pixel,
                });
            }
            if pairs.len() < needed {
                return Err(CalibrationError::TooFewLeds {
                    camera,
                    placement,
                    found: pairs.len(),
                    needed,
                });
            }
            let h = Homography::fit(&pairs).ok_or(CalibrationError::DegenerateView { camera, placement })?;
            hs.push((placement, h));
            prepared.placement_count = prepared.placement_count.max(placement + 1);
        }
        prepared.ids.push(camera);
        prepared.resolutions.push(cam.resolution);
        prepared.observations.push(obs);
        prepared.homographies.push(hs);
    }
    Ok(prepared)
}

/// Every placement from `from` up to the highest index must be seen by some camera.
fn check_placements_observed(prepared: &Prepared, from: usize) -> Result<(), CalibrationError> {
    for placement in from..prepared.placement_count {
        if !prepared
            .homographies
            .iter()
            .flatten()
            .any(|(j, _)| *j == placement)
        {
            return Err(CalibrationError::PlacementNotObserved {
                placement,
                count: prepared.placement_count,
            });
        }
    }
    Ok(())
}

/// The chordal L2 mean of rotations: the rotation nearest to their sum.
fn mean_rotation(rotations: &[Rotation3<f64>]) -> Option<Rotation3<f64>> {
    let sum: Matrix3<f64> = rotations.iter().map(|r| *r.matrix()).sum();
    zhang::nearest_rotation(&sum)
}

fn mean_point(points: &[Point3<f64>]) -> Point3<f64> {
    let n = points.len().max(1) as f64;
    Point3::from(points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n)
}

/// Camera-from-world of a camera that sees a placement at `view` (board-to-camera), the
/// placement being at `placement` (board-to-world): p = R·Qᵀ·(X − b) + t.
fn camera_from_view(view: &BoardInCamera, placement: &Pose) -> (Rotation3<f64>, Vector3<f64>) {
    let rotation = view.rotation * placement.rotation.inverse();
    (rotation, view.translation - rotation * placement.center.coords)
}

/// Board-to-world of a placement that a camera (camera-from-world `rotation`,
/// `translation`) sees at `view`: Q = Rᵀ·R_view, b = Rᵀ·(t_view − t).
fn placement_from_view(view: &BoardInCamera, rotation: &Rotation3<f64>, translation: &Vector3<f64>) -> Pose {
    let inv = rotation.inverse();
    Pose {
        rotation: inv * view.rotation,
        center: Point3::from(inv * (view.translation - translation)),
    }
}

/// Camera poses and placements from per-view extrinsics, chained breadth-first from the
/// placements already `known` through cameras that share placements. Estimates from
/// several views are averaged (chordal mean of rotations, mean of translations). Returns
/// per camera (camera-from-world rotation, translation) or `None` where unreachable.
fn chain_poses(
    views: &[Vec<(usize, BoardInCamera)>],
    known: &mut [Option<Pose>],
    mut cameras: Vec<Option<(Rotation3<f64>, Vector3<f64>)>>,
) -> Vec<Option<(Rotation3<f64>, Vector3<f64>)>> {
    loop {
        let mut progress = false;
        for (c, cam_views) in views.iter().enumerate() {
            if cameras[c].is_some() {
                continue;
            }
            let estimates: Vec<_> = cam_views
                .iter()
                .filter_map(|(j, v)| known[*j].as_ref().map(|p| camera_from_view(v, p)))
                .collect();
            if estimates.is_empty() {
                continue;
            }
            let rotations: Vec<_> = estimates.iter().map(|e| e.0).collect();
            let Some(rotation) = mean_rotation(&rotations) else {
                continue;
            };
            // Average the camera centres, which do not depend on the rotation's mean.
            let centres: Vec<Point3<f64>> = estimates
                .iter()
                .map(|(r, t)| Point3::from(-(r.inverse() * t)))
                .collect();
            let centre = mean_point(&centres);
            cameras[c] = Some((rotation, -(rotation * centre.coords)));
            progress = true;
        }
        for (j, slot) in known.iter_mut().enumerate() {
            if slot.is_some() {
                continue;
            }
            let estimates: Vec<Pose> = views
                .iter()
                .zip(&cameras)
                .filter_map(|(cam_views, cam)| {
                    let (r, t) = cam.as_ref()?;
                    let (_, v) = cam_views.iter().find(|(k, _)| *k == j)?;
                    Some(placement_from_view(v, r, t))
                })
                .collect();
            if estimates.is_empty() {
                continue;
            }
            let rotations: Vec<_> = estimates.iter().map(|p| p.rotation).collect();
            let Some(rotation) = mean_rotation(&rotations) else {
                continue;
            };
            let centres: Vec<_> = estimates.iter().map(|p| p.center).collect();
            *slot = Some(Pose {
                rotation,
                center: mean_point(&centres),
            });
            progress = true;
        }
        if !progress {
            return cameras;
        }
    }
}

fn rms(sum_sq: f64, n: usize) -> f64 {
    if n == 0 { 0.0 } else { (sum_sq / n as f64).sqrt() }
}

fn map_bundle_error(e: BundleError, ids: &[u16]) -> CalibrationError {
    match e {
        BundleError::BehindCamera { camera, placement } => CalibrationError::BehindCamera {
            camera: ids[camera],
            placement,
        },
    }
}

/// The start of step I from pinhole intrinsics `k` (distortion from `distortion`), and the
/// RMS reprojection error there; `None` if some view yields no extrinsics or a camera or
/// placement is not reached.
fn step_one_start(
    prepared: &Prepared,
    k: &PinholeIntrinsics,
    distortion: (f64, f64),
    reference: &Pose,
) -> Result<(Parameters, f64), CalibrationError> {
    let views: Vec<Vec<(usize, BoardInCamera)>> = prepared
        .homographies
        .iter()
        .zip(&prepared.ids)
        .map(|(hs, &camera)| {
            hs.iter()
                .map(|(j, h)| {
                    zhang::extrinsics_from_homography(h, k).map(|v| (*j, v)).ok_or(
                        CalibrationError::DegenerateView {
                            camera,
                            placement: *j,
                        },
                    )
                })
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<_, _>>()?;
    let mut known = vec![None; prepared.placement_count];
    known[0] = Some(*reference);
    let cameras = chain_poses(&views, &mut known, vec![None; views.len()]);
    let unreached: Vec<u16> = cameras
        .iter()
        .zip(&prepared.ids)
        .filter(|(c, _)| c.is_none())
        .map(|(_, id)| *id)
        .collect();
    if !unreached.is_empty() {
        return Err(CalibrationError::Disconnected { cameras: unreached });
    }
    let intrinsics = Intrinsics {
        fx_px: k.fx_px,
        fy_px: k.fy_px,
        cx_px: k.cx_px,
        cy_px: k.cy_px,
        k1: distortion.0,
        k2: distortion.1,
    };
    let params = Parameters {
        cameras: cameras
            .into_iter()
            .flatten()
            .map(|(rotation, translation)| CameraParams {
                rotation,
                translation,
                intrinsics,
            })
            .collect(),
        // Every placement is observed, and every camera reached, so every placement is.
        placements: known.into_iter().map(|p| p.unwrap_or(*reference)).collect(),
        shared: intrinsics,
        sharing: IntrinsicsSharing::Shared,
    };
    let (sum, n) = residual_totals(&params, &prepared.observations);
    Ok((params, rms(sum, n)))
}

fn residual_totals(params: &Parameters, observations: &[Vec<Observation>]) -> (f64, usize) {
    observations
        .iter()
        .enumerate()
        .map(|(c, obs)| bundle::camera_residuals(params, c, obs))
        .fold((0.0, 0), |(s, n), (a, b)| (s + a, n + b))
}

fn lm_settings(options: &SolverOptions) -> LmSettings {
    LmSettings {
        max_iterations: options.max_iterations,
        relative_cost_tolerance: options.relative_cost_tolerance,
    }
}

fn intrinsic_mask(options: &SolverOptions) -> [bool; 6] {
    [true, true, true, true, true, options.estimate_k2]
}

/// √ of the largest eigenvalue of a 3×3 covariance.
fn worst_sigma(cov: &Matrix3<f64>) -> f64 {
    cov.symmetric_eigenvalues().max().max(0.0).sqrt()
}

/// One camera's standard deviations from the solver's covariances.
fn camera_uncertainty(params: &Parameters, cov: &Covariances, c: usize) -> CameraUncertainty {
    let layout = &cov.layout;
    let block = &cov.cameras[c];
    let cl = layout.cameras[c];
    let mut u = CameraUncertainty::default();
    if let Some(at) = cl.extrinsics {
        let cam = &params.cameras[c];
        let rt = cam.rotation.inverse();
        let omega: Matrix3<f64> = block.fixed_view::<3, 3>(at, at).into_owned();
        u.rotation_deg = worst_sigma(&omega).to_degrees();
        // C = −Rᵀt; under R ← exp([ω]×)·R, t ← t + δt: ∂C/∂ω = −Rᵀ[t]×, ∂C/∂t = −Rᵀ.
        let t = cam.translation;
        let skew_t = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
        let mut jac = nalgebra::SMatrix::<f64, 3, 6>::zeros();
        jac.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-(rt.matrix() * skew_t)));
        jac.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rt.matrix()));
        let ext: nalgebra::SMatrix<f64, 6, 6> = block.fixed_view::<6, 6>(at, at).into_owned();
        u.center_m = worst_sigma(&(jac * ext * jac.transpose()));
    }
    let intrinsics = match (cl.intrinsics, layout.shared_intrinsics) {
        (Some(at), _) => Some((block, at)),
        (None, Some(at)) if params.sharing == IntrinsicsSharing::Shared => Some((&cov.global, at)),
        _ => None,
    };
    if let Some((m, at)) = intrinsics {
        for (k, &i) in layout.intrinsic_indices.iter().enumerate() {
            let sigma = m[(at + k, at + k)].max(0.0).sqrt();
            match i {
                0 => u.fx_px = sigma,
                1 => u.fy_px = sigma,
                2 => u.cx_px = sigma,
                3 => u.cy_px = sigma,
                4 => u.k1 = sigma,
                _ => u.k2 = sigma,
            }
        }
    }
    u
}

/// Per-camera results and the totals.
fn summarise(
    params: &Parameters,
    prepared: &Prepared,
    free: &FreeParameters,
) -> Result<(Vec<CameraCalibration>, f64, usize), CalibrationError> {
    let cov = bundle::covariances(params, free, &prepared.observations)
        .map_err(|e| map_bundle_error(e, &prepared.ids))?;
    let mut cameras = Vec::with_capacity(prepared.ids.len());
    let (mut total, mut count) = (0.0, 0);
    for (c, obs) in prepared.observations.iter().enumerate() {
        let cam = &params.cameras[c];
        let k = params.intrinsics(c);
        let (mut sum, mut max) = (0.0, 0.0_f64);
        for o in obs {
            let placement = &params.placements[o.placement];
            let world = placement.rotation * o.board_point + placement.center.coords;
            let p = cam.rotation * world + cam.translation;
            let e = (k.distort_to_pixel(p.x / p.z, p.y / p.z) - o.pixel).norm();
            sum += e * e;
            max = max.max(e);
        }
        total += sum;
        count += obs.len();
        let own_intrinsics = params.sharing == IntrinsicsSharing::PerCamera
            && free.camera_intrinsics.get(c).copied().unwrap_or(false);
        cameras.push(CameraCalibration {
            camera: prepared.ids[c],
            resolution: prepared.resolutions[c],
            intrinsics: *k,
            pose: cam.pose(),
            rms_px: rms(sum, obs.len()),
            max_error_px: max,
            point_count: obs.len(),
            own_intrinsics,
            uncertainty: cov.as_ref().map(|cov| camera_uncertainty(params, cov, c)),
        });
    }
    cameras.sort_by_key(|c| c.camera);
    Ok((cameras, rms(total, count), count))
}

/// Step I: calibrates the cameras that saw the board, with shared intrinsics (and, if
/// [`CalibrationOptions::per_camera_intrinsics`], per-camera intrinsics after that).
///
/// All observations must share one resolution. `rig` supplies the nominal intrinsics (the
/// conditioning scale of the closed form, the initial k1 and k2, and the fallback if the
/// closed form fails) and the nominal poses checked against
/// [`CalibrationOptions::nominal_tolerance`].
pub fn calibrate(
    observations: &[CameraObservations],
    target: &LedTarget,
    rig: &Rig,
    options: &CalibrationOptions,
) -> Result<GeometricCalibration, CalibrationError> {
    let prepared = prepare(observations, target, &options.solver)?;
    check_placements_observed(&prepared, 0)?;
    let resolution = prepared.resolutions[0];
    for (&camera, &r) in prepared.ids.iter().zip(&prepared.resolutions) {
        if r != resolution {
            return Err(CalibrationError::MixedResolutions {
                camera,
                resolution: r,
                expected: resolution,
            });
        }
    }
    let specs = prepared
        .ids
        .iter()
        .map(|&camera| {
            rig.cameras
                .iter()
                .find(|c| c.id == camera)
                .ok_or_else(|| CalibrationError::UnknownCamera {
                    camera,
                    rig: rig.name.clone(),
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    // The nominal intrinsics at this resolution, averaged over the observed cameras.
    let nominal: Vec<Intrinsics> = specs
        .iter()
        .map(|s| s.camera_model(Some(resolution)).intrinsics)
        .collect();
    let n = nominal.len() as f64;
    let mean = |f: fn(&Intrinsics) -> f64| nominal.iter().map(f).sum::<f64>() / n;
    let nominal_pinhole = PinholeIntrinsics {
        fx_px: mean(|k| k.fx_px),
        fy_px: mean(|k| k.fy_px),
        cx_px: mean(|k| k.cx_px),
        cy_px: mean(|k| k.cy_px),
    };
    let distortion = (mean(|k| k.k1), mean(|k| k.k2));

    // Zhang's closed form over every view (all cameras share A), two ways; the start with
    // the lower reprojection error wins, the nominal intrinsics if both fail.
    let all_h: Vec<Homography> = prepared.homographies.iter().flatten().map(|(_, h)| *h).collect();
    let centre = (
        (f64::from(resolution.0) - 1.0) / 2.0,
        (f64::from(resolution.1) - 1.0) / 2.0,
    );
    let scale = nominal_pinhole.fx_px;
    let candidates = [
        (
            Initialisation::ZhangPrincipalPointEstimated,
            zhang::closed_form_intrinsics(&all_h, PrincipalPoint::Estimated, centre, scale),
        ),
        (
            Initialisation::ZhangPrincipalPointAtCentre,
            zhang::closed_form_intrinsics(
                &all_h,
                PrincipalPoint::Fixed {
                    cx_px: centre.0,
                    cy_px: centre.1,
                },
                centre,
                scale,
            ),
        ),
        (Initialisation::Nominal, Some(nominal_pinhole)),
    ];
    let mut best: Option<(Initialisation, Parameters, f64)> = None;
    let mut first_error = None;
    for (how, k) in candidates {
        let Some(k) = k else { continue };
        if best.is_some() && how == Initialisation::Nominal {
            break;
        }
        match step_one_start(&prepared, &k, distortion, &options.reference_placement) {
            Ok((params, start_rms)) => {
                if best.as_ref().is_none_or(|b| start_rms < b.2) {
                    best = Some((how, params, start_rms));
                }
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    let Some((initialisation, mut params, _)) = best else {
        return Err(first_error.unwrap_or(CalibrationError::NoObservations));
    };

    let mut free = FreeParameters {
        camera_extrinsics: true,
        intrinsics: intrinsic_mask(&options.solver),
        camera_intrinsics: vec![false; prepared.ids.len()],
        placements: (0..prepared.placement_count).map(|j| j != 0).collect(),
    };
    let settings = lm_settings(&options.solver);
    let mut reports = vec![
        bundle::refine(&mut params, &free, &prepared.observations, &settings)
            .map_err(|e| map_bundle_error(e, &prepared.ids))?,
    ];
    let shared = params.shared;
    let mut stage = CalibrationStage::SharedIntrinsics;
    if options.per_camera_intrinsics {
        for cam in &mut params.cameras {
            cam.intrinsics = shared;
        }
        params.sharing = IntrinsicsSharing::PerCamera;
        free.camera_intrinsics = prepared
            .homographies
            .iter()
            .map(|views| views.len() >= 2)
            .collect();
        reports.push(
            bundle::refine(&mut params, &free, &prepared.observations, &settings)
                .map_err(|e| map_bundle_error(e, &prepared.ids))?,
        );
        stage = CalibrationStage::PerCameraIntrinsics;
    }

    let (cameras, rms_px, point_count) = summarise(&params, &prepared, &free)?;
    if let Some(tol) = options.nominal_tolerance {
        for cam in &cameras {
            let Some(spec) = specs.iter().find(|s| s.id == cam.camera) else {
                continue;
            };
            let nominal = spec.pose();
            let distance_m = (cam.pose.center - nominal.center).norm();
            let angle_deg = cam.pose.rotation.angle_to(&nominal.rotation).to_degrees();
            if !(distance_m <= tol.position_m && angle_deg <= tol.rotation_deg) {
                return Err(CalibrationError::FarFromNominal {
                    camera: cam.camera,
                    distance_m,
                    angle_deg,
                    tolerance_m: tol.position_m,
                    tolerance_deg: tol.rotation_deg,
                });
            }
        }
    }
    Ok(GeometricCalibration {
        stage,
        cameras,
        placements: params.placements,
        shared_intrinsics: (stage == CalibrationStage::SharedIntrinsics).then_some(shared),
        rms_px,
        point_count,
        initialisation,
        solver: reports,
    })
}

/// Step II: per-camera intrinsics from a second observation with the poses of `step_one`
/// held. Each camera starts from its step-I intrinsics (rescaled if the frames have another
/// resolution) with fx and fy multiplied by its zoom factor.
///
/// Placements with an index that `step_one` calibrated are held at its estimate; higher
/// indices are new placements and are estimated (from the held cameras). The result
/// holds the cameras observed here, sorted by id.
pub fn refine_intrinsics(
    step_one: &GeometricCalibration,
    observations: &[CameraObservations],
    target: &LedTarget,
    zoom: &Zoom,
    options: &SolverOptions,
) -> Result<GeometricCalibration, CalibrationError> {
    let prepared = prepare(observations, target, options)?;
    let mut cameras = Vec::with_capacity(prepared.ids.len());
    for (&camera, &resolution) in prepared.ids.iter().zip(&prepared.resolutions) {
        let one = step_one
            .camera(camera)
            .ok_or(CalibrationError::NotInStepOne { camera })?;
        let z = zoom.factor(camera);
        let factor = z
            .filter(|z| z.is_finite() && *z > 0.0)
            .ok_or(CalibrationError::InvalidZoom { camera, zoom: z })?;
        let k = one.intrinsics.scaled(one.resolution, resolution);
        let intrinsics = Intrinsics {
            fx_px: k.fx_px * factor,
            fy_px: k.fy_px * factor,
            ..k
        };
        cameras.push(CameraParams::from_pose(&one.pose, intrinsics));
    }
    // Placements: held where step I estimated them, chained from the held cameras where new.
    let held = step_one.placements.len();
    check_placements_observed(&prepared, held)?;
    let count = prepared.placement_count.max(held);
    let mut known: Vec<Option<Pose>> = (0..count).map(|j| step_one.placements.get(j).copied()).collect();
    if prepared.placement_count > held {
        let views: Vec<Vec<(usize, BoardInCamera)>> = prepared
            .homographies
            .iter()
            .zip(&cameras)
            .map(|(hs, cam)| {
                let k = PinholeIntrinsics {
                    fx_px: cam.intrinsics.fx_px,
                    fy_px: cam.intrinsics.fy_px,
                    cx_px: cam.intrinsics.cx_px,
                    cy_px: cam.intrinsics.cy_px,
                };
                hs.iter()
                    .filter_map(|(j, h)| zhang::extrinsics_from_homography(h, &k).map(|v| (*j, v)))
                    .collect()
            })
            .collect();
        let seeded = cameras
            .iter()
            .map(|c| Some((c.rotation, c.translation)))
            .collect();
        chain_poses(&views, &mut known, seeded);
    }
    let placements = known
        .into_iter()
        .enumerate()
        .map(|(placement, p)| p.ok_or(CalibrationError::UnlinkedPlacement { placement }))
        .collect::<Result<Vec<_>, _>>()?;
    let Some(first) = cameras.first() else {
        return Err(CalibrationError::NoObservations);
    };
    let mut params = Parameters {
        // Unused: every camera has its own intrinsics here.
        shared: first.intrinsics,
        cameras,
        placements,
        sharing: IntrinsicsSharing::PerCamera,
    };
    let free = FreeParameters {
        camera_extrinsics: false,
        intrinsics: intrinsic_mask(options),
        camera_intrinsics: vec![true; prepared.ids.len()],
        placements: (0..count).map(|j| j >= held).collect(),
    };
    let report = bundle::refine(&mut params, &free, &prepared.observations, &lm_settings(options))
        .map_err(|e| map_bundle_error(e, &prepared.ids))?;
    let (mut cameras, rms_px, point_count) = summarise(&params, &prepared, &free)?;
    // The held poses exactly as step I has them (not re-derived through camera-from-world).
    for cam in &mut cameras {
        if let Some(one) = step_one.camera(cam.camera) {
            cam.pose = one.pose;
        }
    }
    Ok(GeometricCalibration {
        stage: CalibrationStage::FixedExtrinsics,
        cameras,
        placements: params.placements,
        shared_intrinsics: None,
        rms_px,
        point_count,
        initialisation: Initialisation::Zoomed,
        solver: vec![report],
    })
}
