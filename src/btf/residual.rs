//! The flake residual of one view (paper §5.2): each HDR image of the view resampled onto
//! the texel grid, minus the homogeneous model at every texel's own directions,
//! `BTF̄(x, ω_i, ω_o) = measurement − M_X(ω_i, ω_o)` (eq. 9).
//!
//! Texel (i, j) of an N × N grid of side s centred on `c` covers the square
//! `[c_x − s/2 + i·s/N, +s/N] × [c_y − s/2 + j·s/N, +s/N]` of the sample plane z = 0 (i along
//! x, j along y). Its value is the mean over an S × S grid of points in that square, each
//! sampled bilinearly from the image (pixel centres at integer coordinates): a box over
//! the texel's footprint on the sample. S is chosen per view so that the points are at
//! most half a pixel apart. [`Filter::Nearest`] (the pixel nearest the texel centre) is
//! there to measure aliasing against.
//!
//! The directions at a texel are from its centre to the calibrated camera centre (ω_o)
//! and to the flash (ω_i), the flash placed on the calibrated camera with the rig's
//! offset. The HDR values are BRDF in sr⁻¹ relative to a point flash at the window
//! centre (`radiometry::whitebalance`); the flash is a window, though, so a lobe sharper
//! than the window is averaged over it the way the measurement averages it:
//! `L̄ = Σ_q f(ω_i(q), ω_o)·G(q) / (Q·G(centre))`, `G = cos θ_e·cos θ_i / r²`, over a
//! grid of Q window points.

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use super::BtfError;
use crate::calibration::file::CameraRecord;
use crate::geometry::CameraModel;
use crate::model::{CookTorranceLobe, Paint};
use crate::radiometry::hdr::HdrFile;
use crate::rig::CameraSpec;

/// Window grid for lobes sharper than the flash window.
pub const WINDOW_SAMPLES: [u32; 2] = [12, 8];
/// Largest sub-sample grid side per texel.
const MAX_SUBSAMPLES: usize = 16;

/// The texel patch on the sample plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TexelGrid {
    /// Side, in texels.
    pub texels: u32,
    /// Side, metres.
    pub size_m: f64,
    /// Centre on the plane z = 0, metres.
    pub center_m: [f64; 2],
}

impl TexelGrid {
    pub fn count(&self) -> usize {
        (self.texels as usize).pow(2)
    }

    /// The point at fractional texel coordinates (u, v) ∈ [0, N]².
    pub fn point(&self, u: f64, v: f64) -> Point3<f64> {
        let n = f64::from(self.texels);
        Point3::new(
            self.center_m[0] + (u / n - 0.5) * self.size_m,
            self.center_m[1] + (v / n - 0.5) * self.size_m,
            0.0,
        )
    }

    /// Centre of texel `t` (row-major, `t = j·N + i`).
    pub fn center(&self, t: usize) -> Point3<f64> {
        let n = self.texels as usize;
        self.point((t % n) as f64 + 0.5, (t / n) as f64 + 0.5)
    }
}

/// How a texel's value is taken from the image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    /// Mean of bilinear samples over the texel's footprint (module documentation).
    Box,
    /// The pixel nearest the texel centre.
    Nearest,
}

/// A flash as the model sees it: window centre, axes and size.
#[derive(Clone, Debug)]
pub struct FlashGeometry {
    pub center: Point3<f64>,
    pub axis_x: Vector3<f64>,
    pub axis_y: Vector3<f64>,
    /// Emission direction (the camera's optical axis).
    pub normal: Vector3<f64>,
    pub window_m: [f64; 2],
}

impl FlashGeometry {
    /// The flash of a calibrated camera, with the rig's offset and window.
    pub fn of(camera: &CameraRecord, spec: &CameraSpec) -> FlashGeometry {
        let pose = camera.pose();
        FlashGeometry {
            center: pose.to_world(&Point3::from(spec.flash.offset_m)),
            axis_x: pose.rotation * Vector3::x(),
            axis_y: pose.rotation * Vector3::y(),
            normal: pose.forward().into_inner(),
            window_m: spec.flash.window_m,
        }
    }

    fn geometry(&self, q: &Point3<f64>, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let d = q - p;
        let r2 = d.norm_squared();
        let wi = d / r2.sqrt();
        let cos_e = (-wi).dot(&self.normal).max(0.0);
        (cos_e * wi.z.max(0.0) / r2, wi)
    }

    fn window_points(&self) -> Vec<Point3<f64>> {
        let [nx, ny] = WINDOW_SAMPLES;
        let mut pts = Vec::with_capacity((nx * ny) as usize);
        for j in 0..ny {
            for i in 0..nx {
                let u = ((f64::from(i) + 0.5) / f64::from(nx) - 0.5) * self.window_m[0];
                let v = ((f64::from(j) + 0.5) / f64::from(ny) - 0.5) * self.window_m[1];
                pts.push(self.center + self.axis_x * u + self.axis_y * v);
            }
        }
        pts
    }
}

/// A lobe as measured under the flash at plane point `p` seen from `omega_o`.
fn measured_lobe(
    lobe: &CookTorranceLobe,
    flash: &FlashGeometry,
    window: &[Point3<f64>],
    p: &Point3<f64>,
    omega_o: &Vector3<f64>,
) -> f64 {
    let (g_c, wi_c) = flash.geometry(&flash.center, p);
    let alpha_w = 0.5 * flash.window_m[0].hypot(flash.window_m[1]) / (flash.center - p).norm();
    if lobe.m >= 4.0 * alpha_w || window.is_empty() || g_c <= 0.0 {
        return lobe.eval(&wi_c, omega_o);
    }
    // Far from the highlight the whole window is in the lobe's tail (D ∝ exp(−36) at 6m).
    let theta_h = (wi_c + omega_o).normalize().z.clamp(-1.0, 1.0).acos();
    if theta_h - alpha_w > 6.0 * lobe.m {
        return lobe.eval(&wi_c, omega_o);
    }
    let sum: f64 = window
        .iter()
        .map(|q| {
            let (g, wi) = flash.geometry(q, p);
            lobe.eval(&wi, omega_o) * g
        })
        .sum();
    sum / (window.len() as f64 * g_c)
}

/// M_X (eq. 6) at plane point `p` for the flash and the viewer at `eye`, with lobes
/// sharper than the window averaged over it (module documentation).
pub fn model_at(
    paint: &Paint,
    flash: &FlashGeometry,
    window: &[Point3<f64>],
    p: &Point3<f64>,
    eye: &Point3<f64>,
) -> [f64; 3] {
    let omega_o = (eye - p).normalize();
    let omega_i = (flash.center - p).normalize();
    if omega_i.z <= 0.0 || omega_o.z <= 0.0 {
        return [0.0; 3];
    }
    let chi = paint.chi.chi(&omega_i, &omega_o);
    let coloured = paint.k_d / std::f64::consts::PI
        + paint
            .glitter_lobes()
            .iter()
            .map(|l| measured_lobe(l, flash, window, p, &omega_o))
            .sum::<f64>();
    let gloss = paint
        .gloss_lobe()
        .map_or(0.0, |l| measured_lobe(l, flash, window, p, &omega_o));
    chi.map(|c| c * coloured + gloss)
}

/// Where one view's texels fall in its images.
#[derive(Clone, Debug)]
pub struct ViewGeometry {
    pub camera: CameraModel,
    pub grid: TexelGrid,
    /// Sub-samples per texel side.
    pub subsamples: usize,
    /// Per texel, `subsamples²` pixel positions (for [`Filter::Box`]).
    positions: Vec<Point2<f64>>,
    /// Per texel, the pixel position of the centre.
    centers: Vec<Point2<f64>>,
}

impl ViewGeometry {
    /// Maps the grid into `camera`'s image; an error if any texel falls outside it.
    pub fn new(camera: CameraModel, grid: TexelGrid, what: &str) -> Result<ViewGeometry, BtfError> {
        let outside = |p: &Point3<f64>| {
            BtfError::Input(format!(
                "{what}: the texel patch point ({:.2}, {:.2}) mm is not in the {}×{} image",
                p.x * 1e3,
                p.y * 1e3,
                camera.width_px,
                camera.height_px
            ))
        };
        let project = |p: &Point3<f64>| -> Result<Point2<f64>, BtfError> {
            let q = camera.project(p).ok_or_else(|| outside(p))?;
            let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
            if q.x < 0.0 || q.y < 0.0 || q.x > w - 1.0 || q.y > h - 1.0 {
                return Err(outside(p));
            }
            Ok(q)
        };
        // Footprint: the largest projected texel edge over the patch corners.
        let n = f64::from(grid.texels);
        let mut extent: f64 = 0.0;
        for (u, v) in [(0.0, 0.0), (n - 1.0, 0.0), (0.0, n - 1.0), (n - 1.0, n - 1.0)] {
            let a = project(&grid.point(u, v))?;
            let b = project(&grid.point(u + 1.0, v))?;
            let c = project(&grid.point(u, v + 1.0))?;
            extent = extent.max((b - a).norm()).max((c - a).norm());
        }
        let subsamples = ((2.0 * extent).ceil() as usize).clamp(1, MAX_SUBSAMPLES);
        let s = subsamples as f64;
        let count = grid.count();
        let side = grid.texels as usize;
        // Per texel: (sub-sample positions, centre position).
        type TexelPositions = Result<(Vec<Point2<f64>>, Point2<f64>), BtfError>;
        let per: Vec<TexelPositions> = (0..count)
            .into_par_iter()
            .map(|t| {
                let (i, j) = ((t % side) as f64, (t / side) as f64);
                let mut pos = Vec::with_capacity(subsamples * subsamples);
                for sy in 0..subsamples {
                    for sx in 0..subsamples {
                        let u = i + (sx as f64 + 0.5) / s;
                        let v = j + (sy as f64 + 0.5) / s;
                        pos.push(project(&grid.point(u, v))?);
                    }
                }
                Ok((pos, project(&grid.point(i + 0.5, j + 0.5))?))
            })
            .collect();
        let mut positions = Vec::with_capacity(count * subsamples * subsamples);
        let mut centers = Vec::with_capacity(count);
        for r in per {
            let (p, c) = r?;
            positions.extend(p);
            centers.push(c);
        }
        Ok(ViewGeometry {
            camera,
            grid,
            subsamples,
            positions,
            centers,
        })
    }

    /// Per texel, the image value through `filter`.
    pub fn resample(&self, image: &HdrFile, filter: Filter) -> Vec<[f32; 3]> {
        let (w, h) = (image.width as usize, image.height as usize);
        let px = |x: usize, y: usize| image.rgb[y.min(h - 1) * w + x.min(w - 1)];
        let bilinear = |p: &Point2<f64>| -> [f64; 3] {
            let (x0, y0) = (p.x.floor().max(0.0), p.y.floor().max(0.0));
            let (fx, fy) = (p.x - x0, p.y - y0);
            let (x0, y0) = (x0 as usize, y0 as usize);
            let mut out = [0f64; 3];
            for (dx, dy, wgt) in [
                (0, 0, (1.0 - fx) * (1.0 - fy)),
                (1, 0, fx * (1.0 - fy)),
                (0, 1, (1.0 - fx) * fy),
                (1, 1, fx * fy),
            ] {
                let v = px(x0 + dx, y0 + dy);
                for c in 0..3 {
                    out[c] += wgt * f64::from(v[c]);
                }
            }
            out
        };
        let s2 = self.subsamples * self.subsamples;
        (0..self.grid.count())
            .into_par_iter()
            .map(|t| match filter {
                Filter::Nearest => {
                    let c = self.centers[t];
                    px(c.x.round() as usize, c.y.round() as usize)
                }
                Filter::Box => {
                    let mut acc = [0f64; 3];
                    for p in &self.positions[t * s2..(t + 1) * s2] {
                        let v = bilinear(p);
                        for c in 0..3 {
                            acc[c] += v[c];
                        }
                    }
                    acc.map(|a| (a / s2 as f64) as f32)
                }
            })
            .collect()
    }

    /// Per texel, M_X (eq. 6) for this view and `flash`.
    pub fn model(&self, paint: &Paint, flash: &FlashGeometry) -> Vec<[f32; 3]> {
        let window = flash.window_points();
        let eye = Point3::from(self.camera.pose.center.coords);
        (0..self.grid.count())
            .into_par_iter()
            .map(|t| model_at(paint, flash, &window, &self.grid.center(t), &eye).map(|v| v as f32))
            .collect()
    }

    /// Direction from the patch centre to the camera.
    pub fn view_direction(&self) -> Vector3<f64> {
        (self.camera.pose.center
            - self.grid.point(
                f64::from(self.grid.texels) / 2.0,
                f64::from(self.grid.texels) / 2.0,
            ))
        .normalize()
    }
}

/// The residual of one (light, view) on the texels: `measurement − M_X` (eq. 9).
pub fn subtract(measured: &[[f32; 3]], model: &[[f32; 3]]) -> Vec<[f32; 3]> {
    measured
        .iter()
        .zip(model)
        .map(|(a, b)| [a[0] - b[0], a[1] - b[1], a[2] - b[2]])
        .collect()
}
