//! Renders one camera's view of one flash shot as linear radiance.
//!
//! The scene is the plane z = 0: the paint sample (a square at the origin), the
//! Lambertian reflectance standards beside it, and a black surround. Each pixel averages
//! `supersample²` stratified rays (box filter). Per ray, at the plane point x with
//! directions ω_i (towards the flash) and ω_o (towards the camera):
//!
//! - paint: `c_L ⊙ [χ·(k_d/π)·E + lobe_K·E]`, eq. 6 without the glitter lobes, which the
//!   flakes supply; the gloss lobe K is integrated over the flash window where it is
//!   sharper than the window, so the highlight has the window's shape;
//! - standard: `c_L·(ρ/π)·E`;
//!
//! with `E = I·cos θ_e·cos θ_i / r²` from the Lambertian flash window (intensity I on its
//! axis, θ_e the emission angle). Flakes are then splatted: each glinting flake adds its
//! radiance times its area over the pixel's footprint on the plane, at the point where
//! the refracted view ray leaves the coat (parallax through the coat: depth impression).

use std::f64::consts::PI;

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use super::flakes::FlakeField;
use super::image::LinearImage;
use super::truth::{CameraTruth, FlashTruth};
use crate::geometry::CameraModel;
use crate::model::Paint;
use crate::rig::ReflectanceStandard;

/// A flash window as a Lambertian area light.
#[derive(Clone, Debug)]
pub struct FlashEmitter {
    pub center: Point3<f64>,
    /// Unit vectors along the window's width and height.
    pub axis_x: Vector3<f64>,
    pub axis_y: Vector3<f64>,
    /// Emission direction (the camera's optical axis).
    pub normal: Vector3<f64>,
    pub window_m: [f64; 2],
    /// Radiant intensity along the axis for this shot's flash quantity.
    pub intensity: f64,
    /// Relative colour, mean 1.
    pub colour: [f64; 3],
}

impl FlashEmitter {
    /// The true flash of `camera` at flash-quantity step `fq`.
    pub fn from_truth(camera: &CameraTruth, flash: &FlashTruth, fq: u8) -> FlashEmitter {
        let pose = camera.pose();
        let ratio = flash.quantity_ratio.get(usize::from(fq)).copied().unwrap_or(0.0);
        FlashEmitter {
            center: pose.to_world(&Point3::from(camera.flash_offset_m)),
            axis_x: pose.rotation * Vector3::x(),
            axis_y: pose.rotation * Vector3::y(),
            normal: pose.rotation * Vector3::z(),
            window_m: camera.flash_window_m,
            intensity: flash.intensity_fq0 * ratio,
            colour: flash.colour_rgb,
        }
    }

    /// Radiance of the window: `L = I / A`, so that the on-axis intensity is I.
    pub fn radiance(&self) -> f64 {
        self.intensity / (self.window_m[0] * self.window_m[1])
    }

    /// Irradiance on the plane z = 0 at `p` treating the window as a point at its centre,
    /// and the direction towards it.
    pub fn irradiance_point(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let d = self.center - p;
        let r2 = d.norm_squared();
        let omega_i = d / r2.sqrt();
        let cos_e = (-omega_i).dot(&self.normal).max(0.0);
        (self.intensity * cos_e * omega_i.z.max(0.0) / r2, omega_i)
    }

    /// Centres of an `n[0] × n[1]` grid of equal cells over the window.
    pub fn window_points(&self, n: [u32; 2]) -> Vec<Point3<f64>> {
        let mut pts = Vec::with_capacity((n[0] * n[1]) as usize);
        for j in 0..n[1] {
            for i in 0..n[0] {
                let u = ((f64::from(i) + 0.5) / f64::from(n[0]) - 0.5) * self.window_m[0];
                let v = ((f64::from(j) + 0.5) / f64::from(n[1]) - 0.5) * self.window_m[1];
                pts.push(self.center + self.axis_x * u + self.axis_y * v);
            }
        }
        pts
    }
}

/// Everything needed to render one frame.
pub struct ShotScene<'a> {
    /// The true camera at the output resolution.
    pub camera: CameraModel,
    pub flash: FlashEmitter,
    pub paint: &'a Paint,
    pub flakes: Option<&'a FlakeField>,
    pub sample_size_m: f64,
    pub standards: &'a [ReflectanceStandard],
    /// Rays per pixel along each axis.
    pub supersample: u32,
    /// Window grid for the gloss lobe where it is sharper than the window.
    pub window_samples: [u32; 2],
}

/// What a point of the plane is.
enum Surface<'a> {
    Paint,
    Standard(&'a ReflectanceStandard),
    Surround,
}

impl<'a> ShotScene<'a> {
    fn surface_at(&self, p: &Point3<f64>) -> Surface<'a> {
        let h = self.sample_size_m / 2.0;
        if p.x.abs() <= h && p.y.abs() <= h {
            return Surface::Paint;
        }
        for s in self.standards {
            let hs = s.size_m / 2.0;
            if (p.x - s.center_m[0]).abs() <= hs && (p.y - s.center_m[1]).abs() <= hs {
                return Surface::Standard(s);
            }
        }
        Surface::Surround
    }

    /// Linear radiance (before the flash colour) leaving plane point `p` towards the camera.
    fn radiance_at(&self, p: &Point3<f64>, gloss_points: &[Point3<f64>]) -> [f64; 3] {
        let (e, omega_i) = self.flash.irradiance_point(p);
        let omega_o = (self.camera.pose.center - p).normalize();
        match self.surface_at(p) {
            Surface::Surround => [0.0; 3],
            Surface::Standard(s) => [s.reflectance / PI * e; 3],
            Surface::Paint => {
                if omega_o.z <= 0.0 || omega_i.z <= 0.0 {
                    return [0.0; 3];
                }
                let chi = self.paint.chi.chi(&omega_i, &omega_o);
                let diffuse = self.paint.k_d / PI * e;
                let gloss = self.paint.gloss_lobe().map_or(0.0, |lobe| {
                    if gloss_points.is_empty() {
                        return lobe.eval(&omega_i, &omega_o) * e;
                    }
                    // Near the highlight: integrate the lobe over the window,
                    // L = Σ f·L_w·cos θ_e·cos θ_i·ΔA / r².
                    let r_light = (self.flash.center - p).norm();
                    let alpha_w = 0.5 * self.flash.window_m[0].hypot(self.flash.window_m[1]) / r_light;
                    let theta_h = (omega_i + omega_o).normalize().z.clamp(-1.0, 1.0).acos();
                    if theta_h - alpha_w > 6.0 * lobe.m {
                        return lobe.eval(&omega_i, &omega_o) * e;
                    }
                    let da = self.flash.window_m[0] * self.flash.window_m[1] / gloss_points.len() as f64;
                    let lw = self.flash.radiance();
                    gloss_points
                        .iter()
                        .map(|q| {
                            let d = q - p;
                            let r2 = d.norm_squared();
                            let wi = d / r2.sqrt();
                            let cos_e = (-wi).dot(&self.flash.normal).max(0.0);
                            lobe.eval(&wi, &omega_o) * lw * cos_e * wi.z.max(0.0) * da / r2
                        })
                        .sum()
                });
                chi.map(|c| c * diffuse + gloss)
            }
        }
    }

    /// Whether the gloss lobe is sharp enough, relative to the window, to need the
    /// window integration.
    fn gloss_points(&self) -> Vec<Point3<f64>> {
        let r = (self.flash.center - Point3::origin()).norm();
        let alpha_w = 0.5 * self.flash.window_m[0].hypot(self.flash.window_m[1]) / r;
        match self.paint.gloss_lobe() {
            Some(l) if l.m < 4.0 * alpha_w => self.flash.window_points(self.window_samples),
            _ => Vec::new(),
        }
    }

    /// Renders the frame: homogeneous part, then flakes.
    pub fn render(&self) -> LinearImage {
        let (w, h) = (self.camera.width_px, self.camera.height_px);
        let mut img = LinearImage::new(w, h);
        let ss = self.supersample.max(1);
        let gloss_points = self.gloss_points();
        let colour = self.flash.colour;
        img.pixels
            .par_chunks_mut(w as usize)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, px) in row.iter_mut().enumerate() {
                    let mut acc = [0.0f64; 3];
                    for sy in 0..ss {
                        for sx in 0..ss {
                            let u = x as f64 + (f64::from(sx) + 0.5) / f64::from(ss) - 0.5;
                            let v = y as f64 + (f64::from(sy) + 0.5) / f64::from(ss) - 0.5;
                            if let Some(p) = self.camera.sample_point(&Point2::new(u, v)) {
                                let l = self.radiance_at(&p, &gloss_points);
                                for k in 0..3 {
                                    acc[k] += l[k];
                                }
                            }
                        }
                    }
                    let n = f64::from(ss * ss);
                    *px = std::array::from_fn(|k| (acc[k] / n * colour[k]) as f32);
                }
            });
        if let Some(field) = self.flakes {
            self.splat_flakes(field, &mut img);
        }
        img
    }

    /// The plane area seen by pixel (x, y), from its four corner rays.
    fn pixel_footprint(&self, x: u32, y: u32) -> Option<f64> {
        let c = |dx: f64, dy: f64| {
            self.camera
                .sample_point(&Point2::new(f64::from(x) + dx, f64::from(y) + dy))
        };
        let (p00, p10, p01, p11) = (c(-0.5, -0.5)?, c(0.5, -0.5)?, c(-0.5, 0.5)?, c(0.5, 0.5)?);
        Some(0.5 * (p11 - p00).cross(&(p10 - p01)).norm())
    }

    fn internal_half(&self, field: &FlakeField, p: &Point3<f64>) -> Vector3<f64> {
        let wi = (self.flash.center - p).normalize();
        let wo = (self.camera.pose.center - p).normalize();
        (field.refract_in(&wi) + field.refract_in(&wo)).normalize()
    }

    /// Adds every glinting flake to the pixel where it is seen.
    fn splat_flakes(&self, field: &FlakeField, img: &mut LinearImage) {
        let h = self.sample_size_m / 2.0;
        let colour = self.flash.colour;
        // Pixel footprints, computed on first use (NaN: not yet).
        let mut footprints = vec![f64::NAN; img.pixels.len()];
        let mut visit = |f: &super::flakes::Flake| {
            let xf = Point3::new(f64::from(f.position[0]), f64::from(f.position[1]), 0.0);
            let (e, wi) = self.flash.irradiance_point(&xf);
            let wo = (self.camera.pose.center - xf).normalize();
            if e <= 0.0 || wo.z <= 0.0 {
                return;
            }
            let (wi_int, wo_int) = (field.refract_in(&wi), field.refract_in(&wo));
            let h_int = (wi_int + wo_int).normalize();
            let brdf = field.flake_brdf_internal(f, &h_int, &wi, &wo);
            if brdf <= 0.0 {
                return;
            }
            // The refracted view ray leaves the coat displaced by depth·tan θ_o'.
            let depth = f64::from(f.depth);
            let xs = Point3::new(
                xf.x + depth * wo_int.x / wo_int.z,
                xf.y + depth * wo_int.y / wo_int.z,
                0.0,
            );
            if xs.x.abs() > h || xs.y.abs() > h {
                return;
            }
            let Some(px) = self.camera.project(&xs) else {
                return;
            };
            let (u, v) = (px.x.round(), px.y.round());
            if u < 0.0 || v < 0.0 || u >= f64::from(img.width) || v >= f64::from(img.height) {
                return;
            }
            let (u, v) = (u as u32, v as u32);
            let slot = &mut footprints[(v * img.width + u) as usize];
            if slot.is_nan() {
                *slot = self.pixel_footprint(u, v).unwrap_or(f64::INFINITY);
            }
            let area = *slot;
            let chi = self.paint.chi.chi(&wi, &wo);
            let scale = brdf * e * f64::from(f.area) / area;
            let p = img.get_mut(u, v);
            for k in 0..3 {
                p[k] += (colour[k] * chi[k] * scale) as f32;
            }
        };
        // Per spatial tile: h' at the tile centre and its spread over the tile corners.
        for tile in 0..super::flakes::TILES * super::flakes::TILES {
            let ([x0, x1], [y0, y1]) = field.tile_bounds(tile);
            let centre = self.internal_half(field, &Point3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0));
            let spread = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                .iter()
                .map(|&(x, y)| {
                    self.internal_half(field, &Point3::new(x, y, 0.0))
                        .dot(&centre)
                        .clamp(-1.0, 1.0)
                        .acos()
                })
                .fold(0.0, f64::max);
            field.for_each_candidate_in_tile(tile, &centre, spread, &mut visit);
        }
    }
}
