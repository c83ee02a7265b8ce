//! Where the reflectance standards are in a camera's image, and the flash irradiance on
//! them.
//!
//! The standards are predicted with the rig's nominal camera model
//! ([`CameraSpec::camera_model`](crate::rig::CameraSpec)); the geometric calibration file
//! is not read here yet.
//! The true cameras sit a few millimetres and a few tenths of a degree off nominal, which
//! moves a standard by several pixels, so the prediction is corrected from the images: in
//! a sum of bright frames, the centroid of each standard is measured in a window around
//! its predicted position (first with a wide window, then with a narrow one around the
//! first estimate), and an affine image correction `p_observed = A·p_nominal + t` is
//! fitted to the predicted and measured centroids (translation only with fewer than three
//! standards). A pixel belongs to a standard when its footprint, grown by
//! [`LocateOptions::erode_px`] on every side, lies inside the standard. A calibrated
//! camera model (and flash pose, for G) would replace the nominal model and the
//! correction.

use nalgebra::{Point2, Point3};

use super::RadiometryError;
use crate::geometry::CameraModel;
use crate::rig::{ReflectanceStandard, Rig};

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
    /// At most this many frames (flashes) are summed to locate the standards.
    pub max_frames: usize,
}

impl Default for LocateOptions {
    fn default() -> Self {
        LocateOptions {
            search_margin_m: 0.012,
            refine_margin_m: 0.004,
            erode_px: 1.0,
            max_frames: 16,
        }
    }
}

/// An affine image correction from nominal to observed pixel coordinates,
/// `p_observed = A·p_nominal + t`.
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

    /// Nominal → observed.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.a[0][0] * p[0] + self.a[0][1] * p[1] + self.t[0],
            self.a[1][0] * p[0] + self.a[1][1] * p[1] + self.t[1],
        ]
    }

    /// Observed → nominal.
    pub fn invert(&self, p: [f64; 2]) -> [f64; 2] {
        let [[a, b], [c, d]] = self.a;
        let det = a * d - b * c;
        let (x, y) = (p[0] - self.t[0], p[1] - self.t[1]);
        [(d * x - b * y) / det, (-c * x + a * y) / det]
    }
}

/// A nominal camera corrected in the image: the plane point seen at an observed pixel.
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
    pub view: CorrectedCamera,
    /// Measured centroid (observed pixels) of each standard, where it was found.
    pub located: Vec<Option<[f64; 2]>>,
    /// RMS distance between measured centroids and the corrected prediction, pixels.
    pub residual_px: f64,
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

/// The centroid (observed pixels) of the standard's projection: the mean of a 24 × 24
/// grid of points over the square (the area-weighted centroid to second order).
fn predicted_centroid(view: &CorrectedCamera, st: &ReflectanceStandard) -> Option<[f64; 2]> {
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
            let q = view.project(&p)?;
            sx += q[0];
            sy += q[1];
        }
    }
    let m = f64::from(n * n);
    Some([sx / m, sy / m])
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

/// Locates the rig's standards in the images of `camera`. `bright` are frames in which
/// the standards are well lit (e.g. the brightest loop under several flashes); all must
/// share one size.
pub fn locate_standards(
    rig: &Rig,
    camera: u16,
    bright: &[&image::RgbImage],
    options: &LocateOptions,
) -> Result<StandardLayout, RadiometryError> {
    let err = |reason: String| RadiometryError::Standards { camera, reason };
    let spec = rig
        .cameras
        .get(usize::from(camera))
        .ok_or_else(|| err("no such camera in the rig".into()))?;
    let first = bright
        .first()
        .ok_or_else(|| err("no frames to locate them in".into()))?;
    let (w, h) = first.dimensions();
    let model = spec.camera_model(Some((w, h)));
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
    for (pass, grow) in [options.search_margin_m, options.refine_margin_m]
        .into_iter()
        .enumerate()
    {
        let mut pairs = Vec::new();
        for (s, st) in rig.standards.iter().enumerate() {
            located[s] = measure_centroid(&view, st, grow, &sum, w, h);
            if let (Some(meas), Some(pred)) = (located[s], predicted_centroid(&view, st)) {
                // Pairs are (nominal, observed): undo the current correction on the prediction.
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
            // The wide window may catch the paint: a robust translation first.
            let mut dx: Vec<f64> = pairs.iter().map(|(f, t)| t[0] - f[0]).collect();
            let mut dy: Vec<f64> = pairs.iter().map(|(f, t)| t[1] - f[1]).collect();
            dx.sort_by(f64::total_cmp);
            dy.sort_by(f64::total_cmp);
            ImageCorrection::translation(dx[dx.len() / 2], dy[dy.len() / 2])
        } else {
            fit_correction(&pairs)
        };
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
    let e = 0.5 + options.erode_px;
    let mut pixels = Vec::new();
    for (s, st) in rig.standards.iter().enumerate() {
        let Some((x0, x1, y0, y1)) = bounds(&view, st, 0.0, w, h) else {
            continue;
        };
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
        located,
        residual_px,
        pixels,
    })
}

/// The flash's irradiance geometry at a plane point, `G = cos θ_e · cos θ_i / r²` (m⁻²):
/// the flash window as a Lambertian point emitter at its nominal centre, facing along
/// its camera's optical axis, so that the irradiance is `E = I·G` for on-axis intensity I
/// (inverse-square law with the emitter's and the receiver's cosines). The window's
/// finite size changes G by O((window/r)²), about 10⁻⁴ at 1 m. `None` where the point
/// does not face the flash.
pub fn irradiance_factor(rig: &Rig, flash: u16, point: &Point3<f64>) -> Option<f64> {
    let spec = rig.cameras.get(usize::from(flash))?;
    let centre = spec.flash_center();
    let normal = spec.pose().forward();
    let d = centre - point;
    let r2 = d.norm_squared();
    let omega_i = d / r2.sqrt();
    let cos_e = (-omega_i).dot(&normal);
    let cos_i = omega_i.z;
    (cos_e > 0.0 && cos_i > 0.0 && r2 > 0.0).then(|| cos_e * cos_i / r2)
}
