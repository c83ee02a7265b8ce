//! A calibration against known true cameras (the simulator's, or a reference
//! calibration): the parameters, and what the fit actually uses — each sample point's
//! image position and its outgoing direction ω_o — on held-out points of the sample plane.
//!
//! Held-out points: a 21 × 21 grid over the sample square, offset by 0.37 of a cell so that
//! no point coincides with an LED of the board in placement 0.

use crate::geometry::CameraModel;
use nalgebra::Point3;

use super::geometric::{CameraCalibration, GeometricCalibration};

/// Points per side of the held-out grid.
pub const HELD_OUT_GRID: usize = 21;

/// One camera's errors against its true model.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct CameraErrors {
    pub camera: u16,
    /// Distance of the calibrated from the true centre of projection, mm.
    pub centre_mm: f64,
    /// Its component along the true optical axis (positive: calibrated farther from the
    /// sample), mm. At a narrow field of view depth trades off against focal length,
    /// Δd/d ≈ Δf/f, so this dominates `centre_mm` when the focal length is off.
    pub centre_along_axis_mm: f64,
    /// The distance of the true centre from the sample origin, mm.
    pub distance_mm: f64,
    /// Angle between the calibrated and true orientation, degrees.
    pub rotation_deg: f64,
    /// Relative focal length errors, %.
    pub fx_pct: f64,
    pub fy_pct: f64,
    /// Principal point errors, px (no bound: at a narrow field of view it trades off
    /// against rotation).
    pub cx_px: f64,
    pub cy_px: f64,
    pub k1: f64,
    /// Largest distance, over a 9 × 9 grid of the sample, between a sample point and where
    /// the calibrated camera's ray through its true image meets the sample plane, mm.
    pub sample_mm: f64,
    /// Largest distance between a held-out point's calibrated and true image positions, px.
    pub image_px: f64,
    /// Largest angle between the calibrated and true ω_o (point to camera centre), degrees.
    pub omega_o_deg: f64,
}

/// Why a camera could not be checked.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CheckError {
    #[error("camera {camera}: sample point ({x:.4}, {y:.4}) m is behind the {which} camera")]
    OutOfView {
        camera: u16,
        which: &'static str,
        x: f64,
        y: f64,
    },
    #[error(
        "camera {camera}: the calibrated ray through the true image of ({x:.4}, {y:.4}) m misses the sample plane"
    )]
    RayMissesSample { camera: u16, x: f64, y: f64 },
}

/// Compares one calibrated camera with its true model (at the true model's resolution);
/// `sample_size_m` is the side of the sample square centred on the origin.
pub fn camera_errors(
    cal: &CameraCalibration,
    truth: &CameraModel,
    sample_size_m: f64,
) -> Result<CameraErrors, CheckError> {
    let camera = cal.camera;
    let model = cal.camera_model(Some((truth.width_px, truth.height_px)));
    let (k, t) = (&model.intrinsics, &truth.intrinsics);
    let mut sample_mm = 0.0_f64;
    for i in 0..9 {
        for j in 0..9 {
            let s = |n: i32| (f64::from(n) / 8.0 - 0.5) * sample_size_m;
            let p = Point3::new(s(i), s(j), 0.0);
            let px = truth.project(&p).ok_or(CheckError::OutOfView {
                camera,
                which: "true",
                x: p.x,
                y: p.y,
            })?;
            let q = model.sample_point(&px).ok_or(CheckError::RayMissesSample {
                camera,
                x: p.x,
                y: p.y,
            })?;
            sample_mm = sample_mm.max((q - p).norm() * 1000.0);
        }
    }
    let (mut image_px, mut omega_o_deg) = (0.0_f64, 0.0_f64);
    let n = HELD_OUT_GRID as f64;
    for i in 0..HELD_OUT_GRID {
        for j in 0..HELD_OUT_GRID {
            let s = |m: usize| ((m as f64 + 0.37) / n - 0.5) * sample_size_m;
            let p = Point3::new(s(i), s(j), 0.0);
            let out = |which| CheckError::OutOfView {
                camera,
                which,
                x: p.x,
                y: p.y,
            };
            let a = model.project(&p).ok_or_else(|| out("calibrated"))?;
            let b = truth.project(&p).ok_or_else(|| out("true"))?;
            image_px = image_px.max((a - b).norm());
            let (wa, wb) = (
                (model.pose.center - p).normalize(),
                (truth.pose.center - p).normalize(),
            );
            omega_o_deg = omega_o_deg.max(wa.dot(&wb).clamp(-1.0, 1.0).acos().to_degrees());
        }
    }
    Ok(CameraErrors {
        camera,
        centre_mm: (model.pose.center - truth.pose.center).norm() * 1000.0,
        centre_along_axis_mm: (model.pose.center - truth.pose.center)
            .dot(&-(truth.pose.rotation * nalgebra::Vector3::z()))
            * 1000.0,
        distance_mm: truth.pose.center.coords.norm() * 1000.0,
        rotation_deg: model.pose.rotation.angle_to(&truth.pose.rotation).to_degrees(),
        fx_pct: (k.fx_px / t.fx_px - 1.0) * 100.0,
        fy_pct: (k.fy_px / t.fy_px - 1.0) * 100.0,
        cx_px: k.cx_px - t.cx_px,
        cy_px: k.cy_px - t.cy_px,
        k1: k.k1 - t.k1,
        sample_mm,
        image_px,
        omega_o_deg,
    })
}

/// Median and worst of one error over the checked cameras, with the worst camera.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Spread {
    pub median: f64,
    pub worst: f64,
    pub worst_camera: u16,
}

impl Spread {
    fn of(errors: &[CameraErrors], f: impl Fn(&CameraErrors) -> f64) -> Spread {
        let mut v: Vec<(f64, u16)> = errors.iter().map(|e| (f(e).abs(), e.camera)).collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (worst, worst_camera) = v.last().copied().unwrap_or((0.0, 0));
        Spread {
            median: v.get(v.len() / 2).map_or(0.0, |x| x.0),
            worst,
            worst_camera,
        }
    }
}

/// A whole calibration against the truth.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TruthReport {
    pub cameras: Vec<CameraErrors>,
    /// Cameras that could not be checked, and why.
    pub unchecked: Vec<String>,
    pub centre_mm: Spread,
    pub focal_pct: Spread,
    pub principal_point_px: Spread,
    pub image_px: Spread,
    pub omega_o_deg: Spread,
    /// Cameras whose centre lies within 1 mm of the truth.
    pub within_1mm: usize,
}

impl TruthReport {
    /// Checks every camera of `calibration` against `truth(id)` (its true model, `None` if
    /// unknown).
    pub fn new(
        calibration: &GeometricCalibration,
        truth: impl Fn(u16) -> Option<CameraModel>,
        sample_size_m: f64,
    ) -> TruthReport {
        let mut cameras = Vec::new();
        let mut unchecked = Vec::new();
        for c in &calibration.cameras {
            match truth(c.camera).map(|t| camera_errors(c, &t, sample_size_m)) {
                Some(Ok(e)) => cameras.push(e),
                Some(Err(e)) => unchecked.push(e.to_string()),
                None => unchecked.push(format!("camera {}: no true camera", c.camera)),
            }
        }
        TruthReport {
            centre_mm: Spread::of(&cameras, |e| e.centre_mm),
            focal_pct: Spread::of(&cameras, |e| e.fx_pct.abs().max(e.fy_pct.abs())),
            principal_point_px: Spread::of(&cameras, |e| e.cx_px.hypot(e.cy_px)),
            image_px: Spread::of(&cameras, |e| e.image_px),
            omega_o_deg: Spread::of(&cameras, |e| e.omega_o_deg),
            within_1mm: cameras.iter().filter(|e| e.centre_mm < 1.0).count(),
            cameras,
            unchecked,
        }
    }

    /// A few lines: median and worst of each error, the count within 1 mm.
    pub fn summary(&self) -> String {
        let line = |name: &str, s: &Spread, unit: &str, digits: usize| {
            format!(
                "  {name:<34} median {:.*} {unit}, worst {:.*} {unit} (camera {})\n",
                digits, s.median, digits, s.worst, s.worst_camera
            )
        };
        let mut out = format!(
            "against the true cameras ({} checked{}):\n",
            self.cameras.len(),
            if self.unchecked.is_empty() {
                String::new()
            } else {
                format!(", {} not: {}", self.unchecked.len(), self.unchecked.join("; "))
            }
        );
        out += &line("camera centre", &self.centre_mm, "mm", 3);
        out += &format!(
            "  {:<34} {} of {}\n",
            "centres within 1 mm",
            self.within_1mm,
            self.cameras.len()
        );
        out += &line("focal length", &self.focal_pct, "%", 3);
        out += &line("principal point (no bound)", &self.principal_point_px, "px", 2);
        out += &line(
            &format!("held-out {HELD_OUT_GRID}×{HELD_OUT_GRID} image position"),
            &self.image_px,
            "px",
            4,
        );
        out += &line(
            &format!("held-out {HELD_OUT_GRID}×{HELD_OUT_GRID} ω_o"),
            &self.omega_o_deg,
            "°",
            5,
        );
        out
    }
}
