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

    /// Radiance arriving from direction `omega` (nearest pixel).
    pub fn radiance(&self, omega: &Vector3<f64>) -> [f64; 3] {
        let (x, y) = self.pixel(omega);
        self.rgb[y * self.width + x].map(f64::from)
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

    /// The procedural sky with a sun (see [`SunSky`]) at `width × width/2`.
    pub fn sun_and_sky(width: usize, sky: &SunSky) -> EnvironmentMap {
        let height = (width / 2).max(2);
        let rgb = (0..height)
            .flat_map(|y| (0..width).map(move |x| (x, y)))
            .map(|(x, y)| {
                let u = (x as f64 + 0.5) / width as f64;
                let v = (y as f64 + 0.5) / height as f64;
                sky.radiance(&Self::direction(u, v)).map(|c| c as f32)
            })
            .collect();
        EnvironmentMap::new(width, height, rgb).expect("the procedural sky is valid")
    }
}

/// A procedural outdoor environment, radiance in arbitrary linear units: a sky whose blue
/// deepens towards the zenith and brightens around the sun, a sun disc, a horizon with dark
/// blocks (so mirror-like paints show a sharp reflection), and a neutral grey checkered ground.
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
    /// Radiance of the sun disc (the sky's zenith is about 1).
    pub sun_radiance: f64,
}

impl Default for SunSky {
    fn default() -> Self {
        SunSky {
            sun_elevation_deg: 22.0,
            sun_azimuth_deg: 258.0,
            sun_radius_deg: 1.0,
            sun_radiance: 8000.0,
        }
    }
}

impl SunSky {
    /// Radiance from direction `omega` (world frame, z up).
    pub fn radiance(&self, omega: &Vector3<f64>) -> [f64; 3] {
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
                return [0.08, 0.07, 0.07];
            }
            let t = omega.z;
            let base = [0.55 + 0.45 * (1.0 - t), 0.7 + 0.3 * (1.0 - t), 1.0];
            let glow = 2.5 * (-gamma / 0.25).exp();
            base.map(|b| b * (0.6 + 0.4 * (1.0 - t)) + glow)
        } else {
            // Ground: checkered tiles seen from 1.5 m, lit by the sun.
            let r = 1.5 * (1.0 - omega.z * omega.z).sqrt() / (-omega.z).max(1e-3);
            let (gx, gy) = (r * phi.cos(), r * phi.sin());
            let check = ((gx.floor() as i64 + gy.floor() as i64).rem_euclid(2)) as f64;
            let a = 0.25 + 0.2 * check;
            let lit = 0.6 * el.sin() * self.sun_radiance * (self.sun_radius_deg.to_radians().powi(2)) + 0.8;
            [a * lit, a * lit, a * 0.95 * lit]
        }
    }
}
