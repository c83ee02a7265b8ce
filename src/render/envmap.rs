//! The HDR environment: a lat-long (equirectangular) radiance map, its importance-sampling
//! distribution, and a procedural sky with a sun.
//!
//! World frame: z up. Pixel (x, y) of a W×H map covers azimuth `φ ∈ [2πx/W, 2π(x+1)/W)`
//! and polar angle `θ ∈ [πy/H, π(y+1)/H)` from the zenith, direction
//! `(sin θ cos φ, sin θ sin φ, cos θ)`. Row 0 is the zenith.
//!
//! Sampling follows a piecewise-constant 2D distribution over the map (Lawrence et al.
//! 2005 adapt such CDFs; here they are exact per pixel): a row from the marginal, a column
//! from the row's conditional, both ∝ luminance·sin θ. The solid-angle pdf is
//! `p(ω) = p(u, v) / (2π² sin θ)` with `(u, v) ∈ [0, 1)²` the map coordinates.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::Vector3;

use super::RenderError;

/// A piecewise-constant 1D distribution over `n` equal bins of [0, 1).
#[derive(Clone, Debug)]
pub struct Distribution1D {
    /// Bin weights (not normalised).
    pub f: Vec<f64>,
    /// CDF at the bin edges, `cdf[0] = 0`, `cdf[n] = 1`.
    pub cdf: Vec<f64>,
    /// `Σ f / n`: the integral of the step function over [0, 1).
    pub integral: f64,
}

impl Distribution1D {
    /// A distribution ∝ `f` (non-negative). An all-zero `f` becomes uniform.
    pub fn new(f: Vec<f64>) -> Distribution1D {
        let n = f.len().max(1);
        let mut cdf = Vec::with_capacity(n + 1);
        cdf.push(0.0);
        for v in &f {
            cdf.push(cdf.last().unwrap() + v.max(0.0) / n as f64);
        }
        let integral = *cdf.last().unwrap();
        if integral > 0.0 {
            cdf.iter_mut().for_each(|c| *c /= integral);
        } else {
            cdf.iter_mut()
                .enumerate()
                .for_each(|(i, c)| *c = i as f64 / n as f64);
        }
        Distribution1D { f, cdf, integral }
    }

    pub fn len(&self) -> usize {
        self.f.len()
    }

    pub fn is_empty(&self) -> bool {
        self.f.is_empty()
    }

    /// Density on [0, 1) of bin `i`: `f_i / ∫f` (uniform when all weights are zero).
    pub fn pdf(&self, i: usize) -> f64 {
        if self.integral > 0.0 {
            self.f[i].max(0.0) / self.integral
        } else {
            1.0
        }
    }

    /// Inverts the CDF: returns (continuous coordinate in [0, 1), bin, density).
    pub fn sample(&self, u: f64) -> (f64, usize, f64) {
        let n = self.len();
        let i = (self.cdf.partition_point(|&c| c <= u).saturating_sub(1)).min(n - 1);
        let width = self.cdf[i + 1] - self.cdf[i];
        let t = if width > 0.0 {
            (u - self.cdf[i]) / width
        } else {
            0.5
        };
        let x = ((i as f64 + t.clamp(0.0, 1.0)) / n as f64).min(1.0 - 1e-12);
        (x, i, self.pdf(i))
    }
}

/// A lat-long HDR environment map with its sampling distribution.
#[derive(Clone, Debug)]
pub struct EnvironmentMap {
    pub width: usize,
    pub height: usize,
    /// Linear RGB radiance, row-major from the zenith row.
    pub rgb: Vec<[f32; 3]>,
    /// Marginal over rows (∝ row sum of luminance·sin θ).
    marginal: Distribution1D,
    /// Conditional over columns, one per row.
    conditional: Vec<Distribution1D>,
}

/// Luminance weights (Rec. 709) for importance.
fn luminance(c: [f32; 3]) -> f64 {
    0.2126 * f64::from(c[0]) + 0.7152 * f64::from(c[1]) + 0.0722 * f64::from(c[2])
}

impl EnvironmentMap {
    /// Builds the map and its distribution. `rgb` has `width·height` entries.
    pub fn new(width: usize, height: usize, rgb: Vec<[f32; 3]>) -> Result<EnvironmentMap, RenderError> {
        if width < 2 || height < 2 || rgb.len() != width * height {
            return Err(RenderError::Environment {
                source_name: "environment map".into(),
                message: format!("{width}×{height} map with {} pixels", rgb.len()),
            });
        }
        if let Some(i) = rgb
            .iter()
            .position(|c| c.iter().any(|v| !v.is_finite() || *v < 0.0))
        {
            return Err(RenderError::Environment {
                source_name: "environment map".into(),
                message: format!(
                    "pixel ({}, {}) is negative or not finite: {:?}",
                    i % width,
                    i / width,
                    rgb[i]
                ),
            });
        }
        let mut conditional = Vec::with_capacity(height);
        let mut rows = Vec::with_capacity(height);
        for y in 0..height {
            let sin_t = (PI * (y as f64 + 0.5) / height as f64).sin();
            let f: Vec<f64> = (0..width)
                .map(|x| luminance(rgb[y * width + x]) * sin_t)
                .collect();
            let d = Distribution1D::new(f);
            rows.push(d.integral);
            conditional.push(d);
        }
        Ok(EnvironmentMap {
            width,
            height,
            rgb,
            marginal: Distribution1D::new(rows),
            conditional,
        })
    }

    /// A map of constant radiance `c` (for tests of the estimator).
    pub fn constant(c: [f32; 3]) -> EnvironmentMap {
        EnvironmentMap::new(8, 4, vec![c; 32]).expect("a constant map is valid")
    }

    /// Reads any lat-long OpenEXR file (the first layer with R, G, B channels).
    pub fn load(path: &Path) -> Result<EnvironmentMap, RenderError> {
        use exr::prelude::*;
        let bad = |message: String| RenderError::Environment {
            source_name: path.display().to_string(),
            message,
        };
        let image = read_first_rgba_layer_from_file(
            path,
            |resolution, _| {
                (
                    resolution.width(),
                    vec![[0f32; 3]; resolution.width() * resolution.height()],
                )
            },
            |(w, px): &mut (usize, Vec<[f32; 3]>), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                px[pos.y() * *w + pos.x()] = [r, g, b];
            },
        )
        .map_err(|e| bad(format!("cannot read as OpenEXR RGB: {e}")))?;
        let size = image.layer_data.size;
        let (_, rgb) = image.layer_data.channel_data.pixels;
        let rgb = rgb
            .into_iter()
            .map(|c| c.map(|v| if v.is_finite() { v.max(0.0) } else { 0.0 }))
            .collect();
        EnvironmentMap::new(size.width(), size.height(), rgb).map_err(|e| match e {
            RenderError::Environment { message, .. } => bad(message),
            other => other,
        })
    }

    /// Writes the map as an OpenEXR f32 RGB file.
    pub fn save(&self, path: &Path) -> Result<(), RenderError> {
        super::write_exr(path, self.width, self.height, &self.rgb)
    }

    /// Unit direction of map coordinates (u, v) ∈ [0, 1)².
    pub fn direction(u: f64, v: f64) -> Vector3<f64> {
        let (phi, theta) = (2.0 * PI * u, PI * v);
        Vector3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos())
    }

    /// Map coordinates (u, v) of a unit direction.
    pub fn coordinates(omega: &Vector3<f64>) -> (f64, f64) {
        let theta = omega.z.clamp(-1.0, 1.0).acos();
        let mut phi = omega.y.atan2(omega.x);
        if phi < 0.0 {
            phi += 2.0 * PI;
        }
        ((phi / (2.0 * PI)).min(1.0 - 1e-12), (theta / PI).min(1.0 - 1e-12))
    }

    fn pixel(&self, omega: &Vector3<f64>) -> (usize, usize) {
        let (u, v) = Self::coordinates(omega);
        (
            ((u * self.width as f64) as usize).min(self.width - 1),
            ((v * self.height as f64) as usize).min(self.height - 1),
        )
    }

    /// Radiance arriving from direction `omega`: the map as the piecewise-constant function
    /// (nearest pixel) that [`Self::sample`] and [`Self::pdf`] describe. Shading uses it.
    pub fn radiance(&self, omega: &Vector3<f64>) -> [f64; 3] {
        let (x, y) = self.pixel(omega);
        self.rgb[y * self.width + x].map(f64::from)
    }

    /// Radiance from `omega` interpolated bilinearly between pixel centres (wrapping in
    /// azimuth, clamped at the poles): the background seen by camera rays that miss the
    /// shape, where one map pixel covers several image pixels.
    pub fn radiance_bilinear(&self, omega: &Vector3<f64>) -> [f64; 3] {
        let (u, v) = Self::coordinates(omega);
        let fx = u * self.width as f64 - 0.5;
        let fy = (v * self.height as f64 - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (x0, y0) = (fx.floor(), fy.floor());
        let (tx, ty) = (fx - x0, fy - y0);
        let w = self.width as i64;
        let xa = (x0 as i64).rem_euclid(w) as usize;
        let xb = (x0 as i64 + 1).rem_euclid(w) as usize;
        let ya = y0 as usize;
        let yb = (ya + 1).min(self.height - 1);
        let at = |x: usize, y: usize| self.rgb[y * self.width + x];
        let (c00, c10, c01, c11) = (at(xa, ya), at(xb, ya), at(xa, yb), at(xb, yb));
        std::array::from_fn(|k| {
            let top = f64::from(c00[k]) + tx * (f64::from(c10[k]) - f64::from(c00[k]));
            let bottom = f64::from(c01[k]) + tx * (f64::from(c11[k]) - f64::from(c01[k]));
            top + ty * (bottom - top)
        })
    }

    /// Solid-angle pdf of [`Self::sample`]: `p(u, v) / (2π² sin θ)`.
    pub fn pdf(&self, omega: &Vector3<f64>) -> f64 {
        let (x, y) = self.pixel(omega);
        let sin_t = (1.0 - omega.z * omega.z).max(0.0).sqrt();
        if sin_t <= 1e-9 {
            return 0.0;
        }
        let p_uv = self.marginal.pdf(y) * self.conditional[y].pdf(x);
        p_uv / (2.0 * PI * PI * sin_t)
    }

    /// Draws a direction ∝ luminance from `u ∈ [0, 1)²`; returns it with its solid-angle pdf.
    pub fn sample(&self, u: [f64; 2]) -> (Vector3<f64>, f64) {
        let (v, y, p_v) = self.marginal.sample(u[0]);
        let (uu, _, p_u) = self.conditional[y].sample(u[1]);
        let omega = Self::direction(uu, v);
        let sin_t = (PI * v).sin();
        if sin_t <= 1e-9 {
            return (omega, 0.0);
        }
        (omega, p_u * p_v / (2.0 * PI * PI * sin_t))
    }

    /// A `width × width/2` map of a procedural radiance function, each pixel the mean of
    /// `ss × ss` stratified samples over its (u, v) cell, so edges finer than a pixel are
    /// box-filtered rather than point-sampled (no aliasing of the map itself).
    pub fn from_radiance(
        width: usize,
        ss: usize,
        radiance: impl Fn(&Vector3<f64>) -> [f64; 3] + Sync,
    ) -> EnvironmentMap {
        use rayon::prelude::*;
        let height = (width / 2).max(2);
        let ss = ss.max(1);
        let rgb: Vec<[f32; 3]> = (0..height)
            .into_par_iter()
            .flat_map_iter(|y| {
                let radiance = &radiance;
                (0..width).map(move |x| {
                    let mut sum = [0.0; 3];
                    for j in 0..ss {
                        for i in 0..ss {
                            let u = (x as f64 + (i as f64 + 0.5) / ss as f64) / width as f64;
                            let v = (y as f64 + (j as f64 + 0.5) / ss as f64) / height as f64;
                            let c = radiance(&Self::direction(u, v));
                            (0..3).for_each(|k| sum[k] += c[k]);
                        }
                    }
                    sum.map(|c| (c / (ss * ss) as f64) as f32)
                })
            })
            .collect();
        EnvironmentMap::new(width, height, rgb).expect("a procedural map is valid")
    }

    /// The procedural sky with a sun (see [`SunSky`]) at `width × width/2`, 2×2 samples
    /// per pixel.
    pub fn sun_and_sky(width: usize, sky: &SunSky) -> EnvironmentMap {
        let c0 = sky.cloud_threshold();
        Self::from_radiance(width, 2, |w| sky.radiance_with_threshold(w, c0))
    }

    /// The procedural photo studio (see [`Studio`]) at `width × width/2`, 2×2 samples per
    /// pixel.
    pub fn studio(width: usize, studio: &Studio) -> EnvironmentMap {
        Self::from_radiance(width, 2, |w| studio.radiance(w))
    }
}

/// A procedural outdoor environment, radiance in arbitrary linear units (the zenith sky
/// is about 0.35, the horizon 1.6, clouds 8–24): a sky that brightens from a deep-blue zenith to a pale horizon and around
/// the sun, a sun disc, sunlit cumulus clouds (value noise on a cloud plane, brightest
/// towards the sun), a horizon with dark blocks, and a dark checkered ground lit by the sun
/// and sky. Clouds, skyline and ground give a mirror-like paint something recognisable to
/// reflect: their edges are sharp and their contrast to the sky several-fold. A clear
/// coat as weak as Table 1's specular-blue (4·k_s·F0 ≈ 0.4 % at normal incidence) shows
/// only features well above the mean radiance, hence few, bright clouds.
/// Synthetic: not a physical sky model.
#[derive(Clone, Debug)]
pub struct SunSky {
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f64,
    /// Sun azimuth, degrees (φ of the map).
    pub sun_azimuth_deg: f64,
    /// Angular radius of the sun disc, degrees (enlarged from the real 0.27° so a
    /// 1024-wide map resolves it).
    pub sun_radius_deg: f64,
    /// Radiance of the sun disc.
    pub sun_radiance: f64,
    /// Fraction of the sky covered by clouds, in [0, 1].
    pub cloud_cover: f64,
    /// Seeds the cloud pattern.
    pub cloud_seed: u64,
}

impl Default for SunSky {
    fn default() -> Self {
        SunSky {
            sun_elevation_deg: 22.0,
            sun_azimuth_deg: 258.0,
            sun_radius_deg: 1.0,
            sun_radiance: 8000.0,
            cloud_cover: 0.2,
            cloud_seed: 7,
        }
    }
}

/// A hash of a lattice point to [0, 1).
fn lattice(seed: u64, x: i64, y: i64) -> f64 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smoothly interpolated value noise in [0, 1), four octaves (fractal sum, normalised).
fn cloud_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (mut sum, mut amplitude, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for octave in 0..4u64 {
        let (px, py) = (x * f, y * f);
        let (x0, y0) = (px.floor(), py.floor());
        let (tx, ty) = (px - x0, py - y0);
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let (ix, iy) = (x0 as i64, y0 as i64);
        let s = seed.wrapping_add(octave.wrapping_mul(0x1000_0000_01B3));
        let a = lattice(s, ix, iy) + sx * (lattice(s, ix + 1, iy) - lattice(s, ix, iy));
        let b = lattice(s, ix, iy + 1) + sx * (lattice(s, ix + 1, iy + 1) - lattice(s, ix, iy + 1));
        sum += amplitude * (a + sy * (b - a));
        norm += amplitude;
        amplitude *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// Standard deviation of [`cloud_noise`] (measured over the cloud plane).
const CLOUD_NOISE_SIGMA: f64 = 0.12;

/// P(Z > z) for a standard normal Z (Abramowitz–Stegun 7.1.26 for erfc).
fn upper_tail(z: f64) -> f64 {
    let x = z.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erfc = poly * (-x * x).exp();
    if z >= 0.0 { 0.5 * erfc } else { 1.0 - 0.5 * erfc }
}

fn smoothstep(a: f64, b: f64, x: f64) -> f64 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl SunSky {
    /// The noise level above which a point of the cloud plane is cloud, so that about
    /// `cloud_cover` of it is (the noise is roughly normal about 0.5, σ ≈ CLOUD_NOISE_SIGMA).
    fn cloud_threshold(&self) -> f64 {
        let p = self.cloud_cover.clamp(0.001, 0.999);
        // Inverse of the normal CDF's upper tail by bisection.
        let (mut lo, mut hi) = (-6.0_f64, 6.0_f64);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if upper_tail(mid) > p {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 + CLOUD_NOISE_SIGMA * 0.5 * (lo + hi)
    }

    /// Radiance from direction `omega` (world frame, z up).
    pub fn radiance(&self, omega: &Vector3<f64>) -> [f64; 3] {
        self.radiance_with_threshold(omega, self.cloud_threshold())
    }

    /// [`Self::radiance`] with the cloud threshold computed once by the caller.
    fn radiance_with_threshold(&self, omega: &Vector3<f64>, c0: f64) -> [f64; 3] {
        let (el, az) = (
            self.sun_elevation_deg.to_radians(),
            self.sun_azimuth_deg.to_radians(),
        );
        let sun = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let cos_sun = omega.dot(&sun).clamp(-1.0, 1.0);
        let gamma = cos_sun.acos();
        if gamma < self.sun_radius_deg.to_radians() {
            return [
                self.sun_radiance,
                self.sun_radiance * 0.95,
                self.sun_radiance * 0.85,
            ];
        }
        let phi = omega.y.atan2(omega.x);
        if omega.z >= 0.0 {
            // Horizon blocks: a skyline of dark buildings up to ~8° elevation.
            let block = ((phi * 12.0 / PI).floor() as i64).rem_euclid(5);
            let top = [0.0, 0.09, 0.04, 0.14, 0.0][block as usize];
            if omega.z < top {
                return [0.05, 0.045, 0.045];
            }
            let t = omega.z;
            // From a pale horizon to a deep-blue zenith, brighter around the sun.
            let w = t.sqrt();
            let (horizon, zenith) = ([1.5, 1.6, 1.8], [0.18, 0.32, 0.75]);
            let glow = 2.5 * (-gamma / 0.25).exp();
            let sky: [f64; 3] = std::array::from_fn(|k| horizon[k] + w * (zenith[k] - horizon[k]) + glow);
            // Clouds on a plane above the viewer, thinned out towards the horizon where
            // the plane's pattern is compressed below a map pixel.
            let (cx, cy) = (omega.x / t.max(1e-3), omega.y / t.max(1e-3));
            let n = cloud_noise(self.cloud_seed, 1.3 * cx + 11.0, 1.3 * cy - 5.0);
            let density = smoothstep(c0, c0 + 0.04, n) * smoothstep(0.06, 0.2, t);
            let cloud = 8.0 + 16.0 * (-gamma / 0.6).exp();
            std::array::from_fn(|k| sky[k] + density * (cloud * [1.0, 0.98, 0.95][k] - sky[k]))
        } else {
            // Ground: dark checkered 3 m tiles (albedo ~0.1) seen from 1.5 m, lit by the sun.
            let r = 1.5 * (1.0 - omega.z * omega.z).sqrt() / (-omega.z).max(1e-3);
            let (gx, gy) = (r * phi.cos() / 3.0, r * phi.sin() / 3.0);
            let check = ((gx.floor() as i64 + gy.floor() as i64).rem_euclid(2)) as f64;
            // A tile subtends about 2·sin²(elevation) radians: towards the horizon, where
            // tiles shrink below ~1°, the checker fades to its mean instead of aliasing.
            let contrast = smoothstep(0.01, 0.04, 2.0 * omega.z * omega.z);
            let a = 0.10 + 0.08 * contrast * (check - 0.5);
            let lit = 0.6 * el.sin() * self.sun_radiance * (self.sun_radius_deg.to_radians().powi(2)) + 0.8;
            [a * lit, a * lit * 0.95, a * 0.85 * lit]
        }
    }
}

/// A rectangular area light of the [`Studio`]: a flat emitter of uniform radiance facing
/// the centre, its centre at (azimuth, elevation, distance) from it, its width horizontal.
#[derive(Clone, Debug)]
pub struct Softbox {
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    pub distance_m: f64,
    pub width_m: f64,
    pub height_m: f64,
    pub radiance: [f64; 3],
}

impl Softbox {
    /// Distance along `omega` (unit, from the centre) to the emitter, if the ray hits it.
    fn hit(&self, omega: &Vector3<f64>) -> Option<f64> {
        let (el, az) = (self.elevation_deg.to_radians(), self.azimuth_deg.to_radians());
        let c = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let cos = omega.dot(&c);
        if cos <= 1e-9 {
            return None;
        }
        let t = self.distance_m / cos;
        let p = t * omega - self.distance_m * c;
        let e1 = Vector3::z().cross(&c);
        let e1 = if e1.norm() > 1e-6 {
            e1.normalize()
        } else {
            Vector3::x()
        };
        let e2 = c.cross(&e1);
        (p.dot(&e1).abs() <= 0.5 * self.width_m && p.dot(&e2).abs() <= 0.5 * self.height_m).then_some(t)
    }

    /// Solid angle the emitter subtends at the centre, approximately (`area / d²`), sr.
    pub fn solid_angle(&self) -> f64 {
        self.width_m * self.height_m / (self.distance_m * self.distance_m)
    }
}

/// A procedural photo studio, the kind of light car paint is judged under: a dark room
/// (walls and ceiling ~0.03), a grey floor (~0.1, brighter under the lights) and a few
/// sharp-edged softboxes and strip lights of radiance 150–300, i.e. 10³–10⁴× their
/// surroundings. Such small, very bright features are what a weak clear coat mirrors
/// visibly: Table 1's specular-blue reflects 4·k_s·F ≈ 0.4 % of a light at normal
/// incidence, about as much as its diffuse and glitter lobes return from all the lights
/// together (they cover ~0.2 sr), and far more than from the dark room.
/// The camera of [`super::PinholeCamera::framing`] looks from azimuth 270° (−y).
/// Synthetic: not a measured probe.
#[derive(Clone, Debug)]
pub struct Studio {
    pub lights: Vec<Softbox>,
    /// Radiance of the walls and ceiling.
    pub wall_radiance: f64,
    /// Radiance of the floor far from the lights; it doubles under them.
    pub floor_radiance: f64,
    /// Height of the shape above the floor, metres.
    pub floor_depth_m: f64,
    /// Horizontal distance to the walls, metres.
    pub room_radius_m: f64,
}

impl Default for Studio {
    fn default() -> Self {
        let light = |azimuth_deg, elevation_deg, distance_m, width_m, height_m, radiance: f64| Softbox {
            azimuth_deg,
            elevation_deg,
            distance_m,
            width_m,
            height_m,
            radiance: [radiance, 0.97 * radiance, 0.92 * radiance],
        };
        Studio {
            lights: vec![
                // Key softbox, upper left behind the camera.
                light(232.0, 28.0, 2.5, 0.9, 0.6, 300.0),
                // Two vertical strip lights on either side of the camera.
                light(312.0, 12.0, 2.5, 0.2, 1.2, 200.0),
                light(195.0, 8.0, 2.5, 0.2, 1.2, 200.0),
                // A horizontal overhead strip.
                light(270.0, 68.0, 2.5, 0.8, 0.25, 150.0),
                // A rim strip behind the shape, seen at grazing angles.
                light(60.0, 18.0, 3.0, 0.2, 1.0, 250.0),
            ],
            wall_radiance: 0.03,
            floor_radiance: 0.08,
            floor_depth_m: 0.8,
            room_radius_m: 4.0,
        }
    }
}

impl Studio {
    /// Radiance from direction `omega` (world frame, z up).
    pub fn radiance(&self, omega: &Vector3<f64>) -> [f64; 3] {
        let nearest = self
            .lights
            .iter()
            .filter_map(|l| l.hit(omega).map(|t| (t, l)))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((_, light)) = nearest {
            return light.radiance;
        }
        let horizontal = (1.0 - omega.z * omega.z).max(0.0).sqrt();
        if omega.z < 0.0 {
            let r = self.floor_depth_m * horizontal / (-omega.z).max(1e-9);
            if r < self.room_radius_m {
                // Pools of light on the floor under the lights.
                let floor = self.floor_radiance * (1.0 + (-(r * r) / 2.0).exp());
                return [floor, floor, 0.97 * floor];
            }
        }
        let w = self.wall_radiance;
        [w, w, 1.03 * w]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The studio's lights are 10³–10⁴× the room, sharp-edged, and their solid angles
    /// small enough for a clear coat's mirror image to stand out.
    #[test]
    fn studio_lights_are_small_bright_and_sharp() {
        let studio = Studio::default();
        let key = &studio.lights[0];
        let (el, az) = (key.elevation_deg.to_radians(), key.azimuth_deg.to_radians());
        let c = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        assert_eq!(studio.radiance(&c), key.radiance);
        // Just inside and just outside the key's horizontal edge (half-width 0.45 m at 2.5 m).
        let side = Vector3::z().cross(&c).normalize();
        let inside = (c * key.distance_m + side * 0.449).normalize();
        let outside = (c * key.distance_m + side * 0.451).normalize();
        assert_eq!(studio.radiance(&inside), key.radiance);
        assert!(studio.radiance(&outside)[0] < 0.2);
        let total: f64 = studio.lights.iter().map(Softbox::solid_angle).sum();
        let contrast = key.radiance[0] / studio.wall_radiance;
        eprintln!("studio: lights cover {total:.3} sr, key/wall contrast {contrast:.0}");
        assert!(total < 0.25 && (1e3..=1e5).contains(&contrast));
        // The map's pixels inside a light keep its radiance; those across its edge blend.
        let map = EnvironmentMap::studio(1024, &studio);
        let (x, y) = map.pixel(&c);
        assert!((f64::from(map.rgb[y * map.width + x][0]) - key.radiance[0]).abs() < 1e-3);
    }

    /// Bilinear lookup reproduces pixel centres and blends linearly between them.
    #[test]
    fn bilinear_lookup_blends_between_pixel_centres() {
        let (w, h) = (8, 4);
        let rgb = (0..w * h)
            .map(|i| [(i % w) as f32, (i / w) as f32, 0.0])
            .collect();
        let map = EnvironmentMap::new(w, h, rgb).unwrap();
        let centre = |x: f64, y: f64| EnvironmentMap::direction((x + 0.5) / w as f64, (y + 0.5) / h as f64);
        let c = map.radiance_bilinear(&centre(2.0, 1.0));
        assert!((c[0] - 2.0).abs() < 1e-9 && (c[1] - 1.0).abs() < 1e-9, "{c:?}");
        let c = map.radiance_bilinear(&centre(2.25, 1.5));
        assert!((c[0] - 2.25).abs() < 1e-9 && (c[1] - 1.5).abs() < 1e-9, "{c:?}");
        // Across the seam at u = 0: between column 7 (value 7) and column 0 (value 0).
        let c = map.radiance_bilinear(&centre(7.5, 1.0));
        assert!((c[0] - 3.5).abs() < 1e-9, "{c:?}");
        // The nearest lookup is a step.
        assert_eq!(map.radiance(&centre(2.25, 1.0))[0], 2.0);
    }

    /// The cloud noise has the spread the cover threshold assumes, the sky is about as
    /// cloudy as asked, and the features a mirror shows have several-fold contrast.
    #[test]
    fn clouds_cover_the_sky_as_asked_and_stand_out() {
        let sky = SunSky::default();
        let (mut n, mut sum, mut sum2) = (0.0, 0.0, 0.0);
        for i in 0..200 {
            for j in 0..200 {
                let v = cloud_noise(3, f64::from(i) * 0.37, f64::from(j) * 0.41);
                n += 1.0;
                sum += v;
                sum2 += v * v;
            }
        }
        let mean = sum / n;
        let sd = (sum2 / n - mean * mean).sqrt();
        eprintln!("cloud noise: mean {mean:.3}, σ {sd:.3}");
        assert!((mean - 0.5).abs() < 0.03 && (sd / CLOUD_NOISE_SIGMA - 1.0).abs() < 0.2);
        // Above 30° elevation: cloud where the radiance is well above the clear sky of
        // that elevation. That part of the sky spans only ~20 cells of the noise's coarsest
        // octave, so its cloudy fraction varies by about ±0.1 with the seed.
        let clear = SunSky {
            cloud_cover: 0.0,
            ..sky.clone()
        };
        let (mut cloudy, mut total) = (0usize, 0usize);
        for i in 0..400 {
            for j in 0..100 {
                let phi = f64::from(i) / 400.0 * 2.0 * PI;
                let el = (30.0 + 60.0 * f64::from(j) / 100.0).to_radians();
                let w = Vector3::new(el.cos() * phi.cos(), el.cos() * phi.sin(), el.sin());
                let (a, b) = (
                    luminance(sky.radiance(&w).map(|c| c as f32)),
                    luminance(clear.radiance(&w).map(|c| c as f32)),
                );
                total += 1;
                cloudy += usize::from(a > 2.0 * b);
            }
        }
        let fraction = cloudy as f64 / total as f64;
        eprintln!(
            "cloud cover {:.2}: {fraction:.2} of the sky above 30° is at least twice as bright as clear sky",
            sky.cloud_cover
        );
        assert!((fraction - sky.cloud_cover).abs() < 0.12, "{fraction}");
        // Ground against the sky just above the horizon.
        let ground = luminance(
            sky.radiance(&Vector3::new(1.0, 0.0, -0.2).normalize())
                .map(|c| c as f32),
        );
        let horizon = luminance(
            clear
                .radiance(&Vector3::new(0.0, 1.0, 0.2).normalize())
                .map(|c| c as f32),
        );
        eprintln!("horizon sky {horizon:.2}, ground {ground:.3}");
        assert!(horizon > 4.0 * ground);
    }
}
