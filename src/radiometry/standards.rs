//! The dome geometry the radiometry uses, where the reflectance standards are in a
//! camera's image, and the flash irradiance on them.
//!
//! [`DomeGeometry`]: per camera a [`CameraModel`] and per flash a [`FlashPose`] (window
//! centre and emission axis), from the session's geometric calibration
//! (`SESSION/calibration/geometric.toml`, [`GeometrySource`]) or from the rig's nominal
//! geometry where there is none. A flash is fixed to its camera: its centre is the rig's
//! flash offset through the (calibrated or nominal) camera pose
//! ([`flash_position`]), its axis the camera's optical axis.
//!
//! Locating the standards ([`locate_standards_in`]): in a sum of bright frames, the
//! centroid of each standard is measured in a window around its predicted position (first
//! with a wide window, then with a narrow one around the first estimate), and an affine
//! image correction `p_observed = A·p_predicted + t` is fitted to the predicted and
//! measured centroids (translation only with fewer than three standards).
//! - Nominal geometry: the true cameras sit a few millimetres and a few tenths of a degree
//!   off nominal, which moves a standard by several pixels; the correction is applied.
//! - Calibrated geometry: the prediction is used as it is, and the correction is only a
//!   check. The measured centroids carry their own bias (the contrast weighting over a
//!   window that also holds paint, and the flash's irradiance gradient over the
//!   standard): with the true cameras as calibration (mini rig, 256×192) they sit 0.22 px
//!   RMS (one camera's 0.34 px) from the true projection, and a correction fitted to them
//!   would move the perfectly predicted standards by up to 0.43 px. The nominal geometry
//!   with that correction places the standards up to 0.48 px off the true projection,
//!   with 181 of about 9,700 eroded pixels off their standard (`tests/pipeline/radiometry.rs`
//!   prints the figures). A camera whose residual exceeds
//!   [`LocateOptions::max_calibrated_residual`] is refused (the calibration does not fit
//!   its images) rather than corrected.
//!
//! A pixel belongs to a standard when its footprint, grown by [`LocateOptions::erode_px`]
//! on every side (or by [`LocateOptions::erode_fraction`] of the standard's projected
//! side, where that is more), lies inside the standard.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::{Point2, Point3, Vector3};

use super::RadiometryError;
use crate::calibration::file::{CalibrationFile, CalibrationFileError};
use crate::calibration::highlight::flash_position;
use crate::geometry::{CameraModel, Pose};
use crate::rig::toml_file::Locator;
use crate::rig::{ReflectanceStandard, Rig};

/// Where the radiometry takes the dome geometry from.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum GeometrySource {
    /// The session's `calibration/geometric.toml` ([`session_geometric_calibration`]) when
    /// that file exists, else the rig's nominal geometry.
    #[default]
    Session,
    /// The rig's nominal geometry, even where the session has a calibration.
    Nominal,
    /// This geometric calibration file.
    File(PathBuf),
}

impl GeometrySource {
    /// A command-line value: `nominal`, or the path of a calibration file.
    pub fn from_arg(arg: &str) -> GeometrySource {
        if arg == "nominal" {
            GeometrySource::Nominal
        } else {
            GeometrySource::File(PathBuf::from(arg))
        }
    }
}

/// Where a session keeps its geometric calibration: `SESSION/calibration/geometric.toml`.
pub fn session_geometric_calibration(session_dir: &Path) -> PathBuf {
    crate::capture::session::SessionLayout::new(session_dir).geometric_calibration()
}

/// A flash as a point emitter: the centre of its window and its emission axis, in the
/// sample frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlashPose {
    pub centre: Point3<f64>,
    /// Unit emission axis (the optical axis of the flash's camera).
    pub axis: Vector3<f64>,
}

impl FlashPose {
    /// The flash fixed to a camera at `pose`, at `offset_m` in the camera frame.
    pub fn mounted(pose: &Pose, offset_m: [f64; 3]) -> FlashPose {
        FlashPose {
            centre: flash_position(pose, offset_m),
            axis: pose.forward().into_inner(),
        }
    }

    /// The flash's irradiance geometry at a plane point, `G = cos θ_e · cos θ_i / r²`
    /// (m⁻²): the window as a Lambertian point emitter at its centre, facing along its
    /// axis, so that the irradiance is `E = I·G` for on-axis intensity I (inverse-square
    /// law with the emitter's and the receiver's cosines). The window's finite size
    /// changes G by O((window/r)²), about 10⁻⁴ at 1 m. `None` where the point does not
    /// face the flash.
    pub fn irradiance_factor(&self, point: &Point3<f64>) -> Option<f64> {
        let d = self.centre - point;
        let r2 = d.norm_squared();
        let omega_i = d / r2.sqrt();
        let cos_e = (-omega_i).dot(&self.axis);
        let cos_i = omega_i.z;
        (cos_e > 0.0 && cos_i > 0.0 && r2 > 0.0).then(|| cos_e * cos_i / r2)
    }
}

/// The dome as the radiometry sees it: per rig camera (by id) its camera model and its
/// flash.
#[derive(Clone, Debug, PartialEq)]
pub struct DomeGeometry {
    /// The calibration file it came from; `None` for the rig's nominal geometry.
    pub calibration: Option<PathBuf>,
    /// Each camera at its reference resolution (the rig sensor's or the calibration's).
    cameras: Vec<CameraModel>,
    flashes: Vec<FlashPose>,
}

impl DomeGeometry {
    /// The rig's nominal geometry.
    pub fn nominal(rig: &Rig) -> DomeGeometry {
        DomeGeometry {
            calibration: None,
            cameras: rig.cameras.iter().map(|c| c.camera_model(None)).collect(),
            flashes: rig
                .cameras
                .iter()
                .map(|c| FlashPose::mounted(&c.pose(), c.flash.offset_m))
                .collect(),
        }
    }

    /// The geometry of a validated calibration `cal`, read from `path`: it must be of
    /// `rig` and calibrate every camera of it ([`CalibrationFile::problems_against_rig`]).
    /// `text`, the file's contents, places the problems on their lines.
    pub fn from_calibration(
        rig: &Rig,
        cal: &CalibrationFile,
        path: &Path,
        text: Option<&str>,
    ) -> Result<DomeGeometry, RadiometryError> {
        let mut problems = cal.problems_against_rig(rig);
        if !problems.is_empty() {
            if let Some(text) = text {
                // A camera the file lacks has no line.
                let locator = Locator::new(text);
                for p in problems.iter_mut().filter(|p| p.field != "cameras") {
                    p.line = locator.locate(&p.field);
                }
            }
            return Err(CalibrationFileError::Invalid {
                path: path.to_path_buf(),
                problems,
            }
            .into());
        }
        let mut cameras = Vec::with_capacity(rig.cameras.len());
        let mut flashes = Vec::with_capacity(rig.cameras.len());
        for spec in &rig.cameras {
            // Present: checked against the rig above.
            let record = cal.camera(spec.id).ok_or_else(|| CalibrationFileError::Invalid {
                path: path.to_path_buf(),
                problems: Vec::new(),
            })?;
            cameras.push(record.camera_model(None));
            flashes.push(FlashPose::mounted(&record.pose(), spec.flash.offset_m));
        }
        Ok(DomeGeometry {
            calibration: Some(path.to_path_buf()),
            cameras,
            flashes,
        })
    }

    /// Reads and validates the calibration file at `path`, for `rig`.
    pub fn load(rig: &Rig, path: &Path) -> Result<DomeGeometry, RadiometryError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let cal = CalibrationFile::from_toml(&text, path)?;
        DomeGeometry::from_calibration(rig, &cal, path, Some(&text))
    }

    /// The geometry `source` names for the session in `session_dir` of `rig`. A file
    /// that exists but is invalid, or is of another rig, is an error naming it.
    pub fn for_session(
        session_dir: &Path,
        rig: &Rig,
        source: &GeometrySource,
    ) -> Result<DomeGeometry, RadiometryError> {
        match source {
            GeometrySource::Nominal => Ok(DomeGeometry::nominal(rig)),
            GeometrySource::File(path) => DomeGeometry::load(rig, path),
            GeometrySource::Session => {
                let path = session_geometric_calibration(session_dir);
                if path.exists() {
                    DomeGeometry::load(rig, &path)
                } else {
                    Ok(DomeGeometry::nominal(rig))
                }
            }
        }
    }

    /// Calibrated (else nominal).
    pub fn is_calibrated(&self) -> bool {
        self.calibration.is_some()
    }

    /// What the files record: the calibration file's path, or `nominal`.
    pub fn label(&self) -> String {
        self.calibration
            .as_ref()
            .map_or_else(|| "nominal".to_string(), |p| p.display().to_string())
    }

    /// Camera `camera` read out at `resolution` (w, h).
    pub fn camera_model(&self, camera: u16, resolution: (u32, u32)) -> Option<CameraModel> {
        let m = self.cameras.get(usize::from(camera))?;
        Some(CameraModel {
            intrinsics: m.intrinsics.scaled((m.width_px, m.height_px), resolution),
            width_px: resolution.0,
            height_px: resolution.1,
            ..*m
        })
    }

    /// The flash of camera `flash`.
    pub fn flash(&self, flash: u16) -> Option<&FlashPose> {
        self.flashes.get(usize::from(flash))
    }

    /// `G` of `flash` at a plane point ([`FlashPose::irradiance_factor`]).
    pub fn irradiance_factor(&self, flash: u16, point: &Point3<f64>) -> Option<f64> {
        self.flash(flash)?.irradiance_factor(point)
    }
}

/// How standards are located and eroded.
#[derive(Clone, Debug, PartialEq)]
pub struct LocateOptions {
    /// How far a standard may lie from its nominal position on the sample plane, metres:
    /// the first search window grows the standard by this much.
    pub search_margin_m: f64,
    /// The second, narrow window grows the standard by this much, metres.
    pub refine_margin_m: f64,
    /// Erosion: a pixel counts when its footprint grown by this many pixels on every side
    /// lies inside the standard.
    pub erode_px: f64,
    /// Erosion relative to the standard's projected side `√area`, where that is more
    /// than [`LocateOptions::erode_px`]: the located standards sit off their true place by
    /// a fraction of their size (the centroids' bias, fitted through an affine
    /// correction), so at high resolution a fixed pixel margin lets edge pixels of the
    /// surround or the next standard in. Mini rig at 4000×3000, seed 7, nominal geometry:
    /// camera 10 (θ = 75°, side 153 px, residual 0.79 px) read the 96.9 % standard's mean
    /// code 1.8 codes (1 %) low with 1 px, the same within 0.02 codes with 4 or 8 px;
    /// 0.04 keeps 1 px at 256×192 (largest side 21 px).
    pub erode_fraction: f64,
    /// At most this many frames (flashes) are summed to locate the standards.
    pub max_frames: usize,
    /// Calibrated geometry: largest accepted RMS distance between the predicted and the
    /// measured centroids of a camera's standards, as a fraction of the standards' mean
    /// projected side `√area` (the centroids' own measurement bias is a fraction of the
    /// standard's size: up to 0.34 px, about 4 % of the side, at a θ = 75° camera of the
    /// mini rig at 256×192 with the true cameras as calibration).
    pub max_calibrated_residual: f64,
}

impl Default for LocateOptions {
    fn default() -> Self {
        LocateOptions {
            search_margin_m: 0.012,
            refine_margin_m: 0.004,
            erode_px: 1.0,
            erode_fraction: 0.04,
            max_frames: 16,
            max_calibrated_residual: 0.1,
        }
    }
}

/// An affine image correction from predicted to observed pixel coordinates,
/// `p_observed = A·p_predicted + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageCorrection {
    pub a: [[f64; 2]; 2],
    pub t: [f64; 2],
}

impl ImageCorrection {
    pub const IDENTITY: ImageCorrection = ImageCorrection {
        a: [[1.0, 0.0], [0.0, 1.0]],
        t: [0.0, 0.0],
    };

    pub fn translation(dx: f64, dy: f64) -> ImageCorrection {
        ImageCorrection {
            t: [dx, dy],
            ..Self::IDENTITY
        }
    }

    /// Largest distance by which the correction moves one of `points`, pixels.
    pub fn largest_shift(&self, points: &[[f64; 2]]) -> f64 {
        points
            .iter()
            .map(|p| {
                let q = self.apply(*p);
                (q[0] - p[0]).hypot(q[1] - p[1])
            })
            .fold(0.0, f64::max)
    }

    /// Predicted → observed.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.a[0][0] * p[0] + self.a[0][1] * p[1] + self.t[0],
            self.a[1][0] * p[0] + self.a[1][1] * p[1] + self.t[1],
        ]
    }

    /// Observed → predicted.
    pub fn invert(&self, p: [f64; 2]) -> [f64; 2] {
        let [[a, b], [c, d]] = self.a;
        let det = a * d - b * c;
        let (x, y) = (p[0] - self.t[0], p[1] - self.t[1]);
        [(d * x - b * y) / det, (-c * x + a * y) / det]
    }
}

/// A camera model corrected in the image: the plane point seen at an observed pixel.
#[derive(Clone, Copy, Debug)]
pub struct CorrectedCamera {
    pub model: CameraModel,
    pub correction: ImageCorrection,
}

impl CorrectedCamera {
    /// The sample-plane point seen at observed pixel coordinates (x, y) (continuous, the
    /// centre of pixel (u, v) at (u, v)).
    pub fn plane_point(&self, x: f64, y: f64) -> Option<Point3<f64>> {
        let [u, v] = self.correction.invert([x, y]);
        self.model.sample_point(&Point2::new(u, v))
    }

    /// Observed pixel coordinates of a world point.
    pub fn project(&self, p: &Point3<f64>) -> Option<[f64; 2]> {
        self.model.project(p).map(|q| self.correction.apply([q.x, q.y]))
    }
}

/// One pixel on a standard.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StandardPixel {
    /// Row-major pixel index, `y·width + x`.
    pub index: u32,
    /// Index into the rig's standards.
    pub standard: u8,
    /// The plane point seen at the pixel centre, metres.
    pub point: [f64; 3],
}

/// The standards as one camera sees them.
#[derive(Clone, Debug)]
pub struct StandardLayout {
    pub camera: u16,
    pub width: u32,
    pub height: u32,
    /// The camera model that places the pixels, with the correction applied to it
    /// (identity for a calibrated geometry).
    pub view: CorrectedCamera,
    /// The geometry the standards were predicted in, and whose flashes give their G.
    pub geometry: Arc<DomeGeometry>,
    /// Measured centroid (observed pixels) of each standard, where it was found.
    pub located: Vec<Option<[f64; 2]>>,
    /// RMS distance between measured centroids and the prediction of `view`, pixels.
    pub residual_px: f64,
    /// The affine correction fitted to the measured centroids: applied in `view` for the
    /// nominal geometry, a check for a calibrated one.
    pub fitted_correction: ImageCorrection,
    /// How far `fitted_correction` would move the predicted centroids, pixels (for a
    /// calibrated geometry; what it moved them by for the nominal one).
    pub correction_shift_px: f64,
    /// The eroded pixels of every standard.
    pub pixels: Vec<StandardPixel>,
}

impl StandardLayout {
    /// The eroded pixels of one standard.
    pub fn pixels_of(&self, standard: usize) -> impl Iterator<Item = &StandardPixel> {
        self.pixels
            .iter()
            .filter(move |p| usize::from(p.standard) == standard)
    }

    /// Eroded pixel count per standard.
    pub fn counts(&self, standards: usize) -> Vec<usize> {
        (0..standards).map(|s| self.pixels_of(s).count()).collect()
    }

    /// `G` of `flash` at a plane point, in the geometry the standards were located in.
    pub fn irradiance_factor(&self, flash: u16, point: &Point3<f64>) -> Option<f64> {
        self.geometry.irradiance_factor(flash, point)
    }
}

fn inside(st: &ReflectanceStandard, p: &Point3<f64>, grow: f64) -> bool {
    let h = st.size_m / 2.0 + grow;
    (p.x - st.center_m[0]).abs() < h && (p.y - st.center_m[1]).abs() < h
}

/// Corners of a standard grown by `grow`, in the plane z = 0.
fn corners(st: &ReflectanceStandard, grow: f64) -> [Point3<f64>; 4] {
    let h = st.size_m / 2.0 + grow;
    let [cx, cy, _] = st.center_m;
    [(-h, -h), (h, -h), (h, h), (-h, h)].map(|(dx, dy)| Point3::new(cx + dx, cy + dy, 0.0))
}

/// Pixel bounds (x0..x1, y0..y1, exclusive) of a standard grown by `grow`, clamped.
fn bounds(
    view: &CorrectedCamera,
    st: &ReflectanceStandard,
    grow: f64,
    w: u32,
    h: u32,
) -> Option<(u32, u32, u32, u32)> {
    let pts: Vec<[f64; 2]> = corners(st, grow)
        .iter()
        .map(|c| view.project(c))
        .collect::<Option<_>>()?;
    let min_x = pts.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min).floor() - 1.0;
    let max_x = pts.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max).ceil() + 1.0;
    let min_y = pts.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min).floor() - 1.0;
    let max_y = pts.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max).ceil() + 1.0;
    let clamp = |v: f64, n: u32| v.clamp(0.0, f64::from(n)) as u32;
    let b = (
        clamp(min_x, w),
        clamp(max_x + 1.0, w),
        clamp(min_y, h),
        clamp(max_y + 1.0, h),
    );
    (b.0 < b.1 && b.2 < b.3).then_some(b)
}

/// The centroid (observed pixels) of the standard's projection.
fn predicted_centroid(view: &CorrectedCamera, st: &ReflectanceStandard) -> Option<[f64; 2]> {
    projected_centroid(st, |p| view.project(p))
}

/// The centroid of a standard's projection through `project`: the mean of a 24 × 24
/// grid of points over the square (the area-weighted centroid to second order). `None`
/// where a point does not project.
pub fn projected_centroid(
    st: &ReflectanceStandard,
    project: impl Fn(&Point3<f64>) -> Option<[f64; 2]>,
) -> Option<[f64; 2]> {
    let n = 24;
    let (mut sx, mut sy) = (0.0, 0.0);
    for i in 0..n {
        for j in 0..n {
            let u = (f64::from(i) + 0.5) / f64::from(n) - 0.5;
            let v = (f64::from(j) + 0.5) / f64::from(n) - 0.5;
            let p = Point3::new(
                st.center_m[0] + u * st.size_m,
                st.center_m[1] + v * st.size_m,
                0.0,
            );
            let q = project(&p)?;
            sx += q[0];
            sy += q[1];
        }
    }
    let m = f64::from(n * n);
    Some([sx / m, sy / m])
}

/// `√area` of the standard's projection (the quadrilateral of its projected corners),
/// pixels.
fn projected_side(view: &CorrectedCamera, st: &ReflectanceStandard) -> Option<f64> {
    let q: Vec<[f64; 2]> = corners(st, 0.0)
        .iter()
        .map(|c| view.project(c))
        .collect::<Option<_>>()?;
    let twice_area: f64 = (0..4)
        .map(|i| {
            let (a, b) = (q[i], q[(i + 1) % 4]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum();
    Some((twice_area.abs() / 2.0).sqrt())
}

/// Percentile (0–1) of a slice, by sorting a copy.
pub(crate) fn percentile(values: &[f32], q: f64) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f32::total_cmp);
    let i = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    v[i]
}

/// The measured centroid of one standard in `sum` (observed pixels) within the window of
/// the standard grown by `grow`, or `None` where it shows too little contrast or an area
/// far from the predicted one.
fn measure_centroid(
    view: &CorrectedCamera,
    st: &ReflectanceStandard,
    grow: f64,
    sum: &[f32],
    w: u32,
    h: u32,
) -> Option<[f64; 2]> {
    let (x0, x1, y0, y1) = bounds(view, st, grow, w, h)?;
    let mut window = Vec::new();
    let mut predicted_area = 0usize;
    for y in y0..y1 {
        for x in x0..x1 {
            let Some(p) = view.plane_point(f64::from(x), f64::from(y)) else {
                continue;
            };
            if inside(st, &p, grow) {
                window.push((x, y, sum[(y * w + x) as usize]));
                if inside(st, &p, 0.0) {
                    predicted_area += 1;
                }
            }
        }
    }
    if window.len() < 4 || predicted_area == 0 {
        return None;
    }
    let values: Vec<f32> = window.iter().map(|w| w.2).collect();
    let lo = f64::from(percentile(&values, 0.2));
    let hi = f64::from(percentile(&values, 0.98));
    if hi - lo <= 1.0 {
        return None;
    }
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for &(x, y, v) in &window {
        // 0 below a quarter of the contrast, 1 above three quarters.
        let wgt = (2.0 * (f64::from(v) - lo) / (hi - lo) - 0.5).clamp(0.0, 1.0);
        sx += wgt * f64::from(x);
        sy += wgt * f64::from(y);
        sw += wgt;
    }
    let ratio = sw / predicted_area as f64;
    (sw > 0.0 && (0.5..2.0).contains(&ratio)).then(|| [sx / sw, sy / sw])
}

/// Least-squares affine correction mapping `from` onto `to` (≥ 3 pairs), else the mean
/// translation.
fn fit_correction(pairs: &[([f64; 2], [f64; 2])]) -> ImageCorrection {
    let n = pairs.len();
    let mean_shift = |i: usize| pairs.iter().map(|(f, t)| t[i] - f[i]).sum::<f64>() / n as f64;
    let translation = ImageCorrection::translation(mean_shift(0), mean_shift(1));
    if n < 3 {
        return translation;
    }
    // Per output axis: to_i = a_i0·x + a_i1·y + t_i, normal equations in (a_i0, a_i1, t_i).
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for (f, _) in pairs {
        let r = nalgebra::Vector3::new(f[0], f[1], 1.0);
        m += r * r.transpose();
    }
    let Some(inv) = m.try_inverse() else {
        return translation;
    };
    let mut c = ImageCorrection::IDENTITY;
    for i in 0..2 {
        let mut rhs = nalgebra::Vector3::zeros();
        for (f, t) in pairs {
            rhs += nalgebra::Vector3::new(f[0], f[1], 1.0) * t[i];
        }
        let s = inv * rhs;
        c.a[i] = [s[0], s[1]];
        c.t[i] = s[2];
    }
    // An affine part far from a small perturbation means a mislocated standard.
    let off = (c.a[0][0] - 1.0).abs() + c.a[0][1].abs() + c.a[1][0].abs() + (c.a[1][1] - 1.0).abs();
    if off > 0.05 { translation } else { c }
}

/// Locates the rig's standards in the images of `camera` with the rig's nominal
/// geometry ([`locate_standards_in`]).
pub fn locate_standards(
    rig: &Rig,
    camera: u16,
    bright: &[&image::RgbImage],
    options: &LocateOptions,
) -> Result<StandardLayout, RadiometryError> {
    locate_standards_in(
        rig,
        &Arc::new(DomeGeometry::nominal(rig)),
        camera,
        bright,
        options,
    )
}

/// Locates the rig's standards in the images of `camera`, predicted with `geometry`
/// (module documentation). `bright` are frames in which the standards are well lit
/// (e.g. the brightest loop under several flashes); all must share one size.
pub fn locate_standards_in(
    rig: &Rig,
    geometry: &Arc<DomeGeometry>,
    camera: u16,
    bright: &[&image::RgbImage],
    options: &LocateOptions,
) -> Result<StandardLayout, RadiometryError> {
    let err = |reason: String| RadiometryError::Standards { camera, reason };
    let first = bright
        .first()
        .ok_or_else(|| err("no frames to locate them in".into()))?;
    let (w, h) = first.dimensions();
    let model = geometry
        .camera_model(camera, (w, h))
        .ok_or_else(|| err("no such camera in the rig".into()))?;
    // Sum of the channel sums, each frame less its dark level.
    let mut sum = vec![0f32; (w * h) as usize];
    for img in bright {
        if img.dimensions() != (w, h) {
            return Err(err(format!(
                "frames of different sizes: {:?} and {:?}",
                (w, h),
                img.dimensions()
            )));
        }
        let s: Vec<f32> = img
            .pixels()
            .map(|p| f32::from(p[0]) + f32::from(p[1]) + f32::from(p[2]))
            .collect();
        let dark = percentile(&s, 0.1);
        for (acc, v) in sum.iter_mut().zip(&s) {
            *acc += (v - dark).max(0.0);
        }
    }
    let mut view = CorrectedCamera {
        model,
        correction: ImageCorrection::IDENTITY,
    };
    let mut located = vec![None; rig.standards.len()];
    let mut fitted_correction = ImageCorrection::IDENTITY;
    for (pass, grow) in [options.search_margin_m, options.refine_margin_m]
        .into_iter()
        .enumerate()
    {
        let mut pairs = Vec::new();
        for (s, st) in rig.standards.iter().enumerate() {
            located[s] = measure_centroid(&view, st, grow, &sum, w, h);
            if let (Some(meas), Some(pred)) = (located[s], predicted_centroid(&view, st)) {
                // Pairs are (predicted, observed): undo the current correction.
                pairs.push((view.correction.invert(pred), meas));
            }
        }
        if pairs.is_empty() {
            return Err(err(format!(
                "none of the {} standards shows up in the frames (pass {})",
                rig.standards.len(),
                pass + 1
            )));
        }
        view.correction = if pass == 0 {
            // The wide window may catch the paint: a robust translation first, which also
            // centres the narrow window of the second pass.
            let mut dx: Vec<f64> = pairs.iter().map(|(f, t)| t[0] - f[0]).collect();
            let mut dy: Vec<f64> = pairs.iter().map(|(f, t)| t[1] - f[1]).collect();
            dx.sort_by(f64::total_cmp);
            dy.sort_by(f64::total_cmp);
            ImageCorrection::translation(dx[dx.len() / 2], dy[dy.len() / 2])
        } else {
            fitted_correction = fit_correction(&pairs);
            fitted_correction
        };
    }
    let uncorrected: Vec<[f64; 2]> = {
        let plain = CorrectedCamera {
            model,
            correction: ImageCorrection::IDENTITY,
        };
        rig.standards
            .iter()
            .filter_map(|st| predicted_centroid(&plain, st))
            .collect()
    };
    let correction_shift_px = fitted_correction.largest_shift(&uncorrected);
    if geometry.is_calibrated() {
        // The calibrated prediction stands; the correction was a check.
        view.correction = ImageCorrection::IDENTITY;
    }
    let mut sq = 0.0;
    let mut n = 0usize;
    for (s, st) in rig.standards.iter().enumerate() {
        if let (Some(meas), Some(pred)) = (located[s], predicted_centroid(&view, st)) {
            sq += (meas[0] - pred[0]).powi(2) + (meas[1] - pred[1]).powi(2);
            n += 1;
        }
    }
    let residual_px = (sq / n.max(1) as f64).sqrt();
    let sides: Vec<f64> = rig
        .standards
        .iter()
        .filter_map(|st| projected_side(&view, st))
        .collect();
    let limit_px = options.max_calibrated_residual * sides.iter().sum::<f64>() / sides.len().max(1) as f64;
    if geometry.is_calibrated() && residual_px > limit_px {
        return Err(err(format!(
            "the geometric calibration {} predicts the standards {residual_px:.2} px (RMS over {n}) from where the images show them, more than {limit_px:.2} px: it does not fit this camera's images",
            geometry.label()
        )));
    }
    let mut pixels = Vec::new();
    for (s, st) in rig.standards.iter().enumerate() {
        let Some((x0, x1, y0, y1)) = bounds(&view, st, 0.0, w, h) else {
            continue;
        };
        let side = projected_side(&view, st).unwrap_or(0.0);
        let e = 0.5 + options.erode_px.max(options.erode_fraction * side);
        for y in y0..y1 {
            for x in x0..x1 {
                let (xf, yf) = (f64::from(x), f64::from(y));
                let all_in = [(-e, -e), (e, -e), (e, e), (-e, e)].iter().all(|&(dx, dy)| {
                    view.plane_point(xf + dx, yf + dy)
                        .is_some_and(|p| inside(st, &p, 0.0))
                });
                if !all_in {
                    continue;
                }
                if let Some(p) = view.plane_point(xf, yf) {
                    pixels.push(StandardPixel {
                        index: y * w + x,
                        standard: u8::try_from(s).unwrap_or(u8::MAX),
                        point: [p.x, p.y, p.z],
                    });
                }
            }
        }
    }
    Ok(StandardLayout {
        camera,
        width: w,
        height: h,
        view,
        geometry: Arc::clone(geometry),
        located,
        residual_px,
        fitted_correction,
        correction_shift_px,
        pixels,
    })
}

/// `G` of `flash` at a plane point under the rig's NOMINAL geometry
/// ([`FlashPose::irradiance_factor`]); where a session has a geometric calibration, use
/// [`DomeGeometry::irradiance_factor`] of [`DomeGeometry::for_session`].
pub fn irradiance_factor(rig: &Rig, flash: u16, point: &Point3<f64>) -> Option<f64> {
    let spec = rig.cameras.get(usize::from(flash))?;
    FlashPose::mounted(&spec.pose(), spec.flash.offset_m).irradiance_factor(point)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::file::{CALIBRATION_FORMAT_VERSION, CameraRecord};
    use crate::calibration::geometric::CalibrationStage;

    fn mini_rig() -> Rig {
        Rig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml")).unwrap()
    }

    /// The rig's nominal cameras, each moved by `shift_m` along x, as a calibration file.
    fn calibration_of(rig: &Rig, shift_m: f64) -> CalibrationFile {
        CalibrationFile {
            format_version: CALIBRATION_FORMAT_VERSION,
            rig: rig.name.clone(),
            target: "test".into(),
            stage: CalibrationStage::PerCameraIntrinsics,
            rms_px: 0.0,
            point_count: 0,
            cameras: rig
                .cameras
                .iter()
                .map(|c| {
                    let pose = c.pose();
                    let mut center: [f64; 3] = pose.center.coords.into();
                    center[0] += shift_m;
                    CameraRecord {
                        id: c.id,
                        resolution_px: [c.sensor.width_px, c.sensor.height_px],
                        intrinsics: c.intrinsics,
                        rotation: pose.rotation_rows(),
                        center_m: center,
                        rms_px: 0.0,
                        point_count: 0,
                    }
                })
                .collect(),
        }
    }

    /// A calibration of the nominal cameras gives the nominal geometry: camera models at
    /// any readout, flash centres and G; one moved by 5 mm moves the flash with it.
    #[test]
    fn calibrated_geometry_of_the_nominal_cameras_is_the_nominal_geometry() {
        let rig = mini_rig();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("geometric.toml");
        calibration_of(&rig, 0.0).save(&path).unwrap();
        let cal = DomeGeometry::load(&rig, &path).unwrap();
        let nominal = DomeGeometry::nominal(&rig);
        assert!(cal.is_calibrated() && !nominal.is_calibrated());
        assert_eq!(cal.label(), path.display().to_string());
        assert_eq!(nominal.label(), "nominal");
        let p = Point3::new(0.01, -0.02, 0.0);
        for spec in &rig.cameras {
            let (a, b) = (
                cal.camera_model(spec.id, (256, 192)).unwrap(),
                spec.camera_model(Some((256, 192))),
            );
            let (qa, qb) = (a.project(&p).unwrap(), b.project(&p).unwrap());
            assert!((qa - qb).norm() < 1e-9, "camera {}: {qa} vs {qb}", spec.id);
            assert!((cal.flash(spec.id).unwrap().centre - spec.flash_center()).norm() < 1e-12);
            let (ga, gn) = (
                cal.irradiance_factor(spec.id, &p).unwrap(),
                irradiance_factor(&rig, spec.id, &p).unwrap(),
            );
            assert!((ga / gn - 1.0).abs() < 1e-12, "flash {}: {ga} vs {gn}", spec.id);
        }
        let moved = DomeGeometry::from_calibration(&rig, &calibration_of(&rig, 0.005), &path, None).unwrap();
        let d = moved.flash(3).unwrap().centre - nominal.flash(3).unwrap().centre;
        assert!((d - Vector3::new(0.005, 0.0, 0.0)).norm() < 1e-12, "{d}");
    }

    /// A calibration file that is broken, of another rig, or lacks a camera is an error
    /// naming the file, also where the session's default picks it up; without a file the
    /// session's default is the nominal geometry.
    #[test]
    fn invalid_or_foreign_calibration_is_an_error_naming_the_file() {
        let rig = mini_rig();
        let session = tempfile::tempdir().unwrap();
        let default = DomeGeometry::for_session(session.path(), &rig, &GeometrySource::Session).unwrap();
        assert!(!default.is_calibrated());

        let path = session_geometric_calibration(session.path());
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let name = path.display().to_string();
        let expect_error = |source: &GeometrySource, what: &str, needle: &str| {
            let e = DomeGeometry::for_session(session.path(), &rig, source)
                .expect_err(what)
                .to_string();
            eprintln!("{what}: {e}");
            assert!(e.contains(&name) && e.contains(needle), "{what}: {e}");
        };
        std::fs::write(&path, "format_version = 1\nrig = [\n").unwrap();
        expect_error(&GeometrySource::Session, "unparsable", "geometric calibration");

        let mut foreign = calibration_of(&rig, 0.0);
        foreign.rig = "another-dome".into();
        foreign.save(&path).unwrap();
        expect_error(&GeometrySource::Session, "another rig", "another-dome");
        expect_error(
            &GeometrySource::File(path.clone()),
            "another rig (file)",
            "another-dome",
        );
        // The nominal geometry ignores the session's file.
        assert!(
            !DomeGeometry::for_session(session.path(), &rig, &GeometrySource::Nominal)
                .unwrap()
                .is_calibrated()
        );

        let mut short = calibration_of(&rig, 0.0);
        short.cameras.pop();
        short.save(&path).unwrap();
        let last = rig.cameras.len() - 1;
        expect_error(
            &GeometrySource::Session,
            "missing camera",
            &format!("camera {last}"),
        );

        let missing = session.path().join("nowhere.toml");
        let e = DomeGeometry::for_session(session.path(), &rig, &GeometrySource::File(missing.clone()))
            .unwrap_err()
            .to_string();
        assert!(e.contains(&missing.display().to_string()), "{e}");
        assert_eq!(GeometrySource::from_arg("nominal"), GeometrySource::Nominal);
        assert_eq!(
            GeometrySource::from_arg("cal.toml"),
            GeometrySource::File(PathBuf::from("cal.toml"))
        );
    }
}
