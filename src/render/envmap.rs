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
            let c0 = self.cloud_threshold();
            let density = smoothstep(c0, c0 + 0.04, n) * smoothstep(0.06, 0.2, t);
            let cloud = 8.0 + 16.0 * (-gamma / 0.6).exp();
            std::array::from_fn(|k| sky[k] + density * (cloud * [1.0, 0.98, 0.95][k] - sky[k]))
        } else {
            // Ground: dark checkered 3 m tiles (albedo ~0.1) seen from 1.5 m, lit by the sun.
            let r = 1.5 * (1.0 - omega.z * omega.z).sqrt() / (-omega.z).max(1e-3);
            let (gx, gy) = (r * phi.cos() / 3.0, r * phi.sin() / 3.0);
            let check = ((gx.floor() as i64 + gy.floor() as i64).rem_euclid(2)) as f64;
            let a = 0.06 + 0.08 * check;
            let lit = 0.6 * el.sin() * self.sun_radiance * (self.sun_radius_deg.to_radians().powi(2)) + 0.8;
            [a * lit, a * lit * 0.95, a * 0.85 * lit]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
