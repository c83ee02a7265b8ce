//! The flake layer: the spatially varying residual `BTF‾` of eq. 9, as the renderer sees it.
//!
//! [`FlakeLayer`] is the interface a measured BTF file offers (texel count, MIP levels,
//! patch extent, and a residual RGB value per texel and direction pair). [`NoFlakes`] is the
//! zero layer (the homogeneous model alone). [`ProceduralFlakes`] is a **synthetic** layer
//! for previews and tests before a measured BTF exists: sparse glints from flakes with random
//! normals, with their expected value subtracted so the layer has (approximately) zero mean,
//! as a measured residual does.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::model::Paint;

/// A flake residual `BTF‾(x, ω_i, ω_o)` over a square patch, with MIP levels.
pub trait FlakeLayer: Sync {
    /// Texels per side of the patch at level 0.
    fn texels(&self) -> u32;
    /// Number of MIP levels; level `l` has `texels() >> l` texels per side.
    fn levels(&self) -> u32;
    /// Side length of the patch, metres.
    fn patch_size_m(&self) -> f64;
    /// The residual (sr⁻¹, RGB) of `texel` (coordinates at `level`) for directions in the
    /// sample frame (z = normal).
    fn eval_directions(
        &self,
        texel: [u32; 2],
        level: u32,
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> [f32; 3];
}

/// The measured flake BTF (§5.2): the compressed residual, interpolated between the
/// dome's sampled directions.
impl FlakeLayer for crate::btf::BtfFile {
    fn texels(&self) -> u32 {
        crate::btf::BtfFile::texels(self)
    }
    fn levels(&self) -> u32 {
        crate::btf::BtfFile::levels(self)
    }
    fn patch_size_m(&self) -> f64 {
        crate::btf::BtfFile::patch_size_m(self)
    }
    fn eval_directions(
        &self,
        texel: [u32; 2],
        level: u32,
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> [f32; 3] {
        crate::btf::BtfFile::eval_directions(self, texel, level, omega_i, omega_o)
    }
}

/// The zero flake layer: the paint is rendered with the homogeneous model M_X alone.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoFlakes;

impl FlakeLayer for NoFlakes {
    fn texels(&self) -> u32 {
        128
    }
    fn levels(&self) -> u32 {
        1
    }
    fn patch_size_m(&self) -> f64 {
        0.012
    }
    fn eval_directions(&self, _: [u32; 2], _: u32, _: &Vector3<f64>, _: &Vector3<f64>) -> [f32; 3] {
        [0.0; 3]
    }
}

/// One synthetic flake.
#[derive(Clone, Copy, Debug)]
struct Flake {
    normal: Vector3<f64>,
    amplitude: f64,
}

/// A synthetic flake residual (not measured): each level-0 texel holds a flake with
/// probability `coverage`; a flake with normal n glints as
/// `A·c·exp(−(1 − n·h)/σ_g²)` (≈ a Gaussian of width σ_g in the angle between n and h),
/// c the paint's face colour; normals tilt from z by Gaussian slopes σ_t. The expected
/// glint, `coverage·Ā·c·σ_g²/(σ_g²+σ_t²)·exp(−θ_h²/(2(σ_g²+σ_t²)))`, is subtracted. Level
/// `l` averages the 2^l × 2^l texels below it (a box-filtered MIP level).
#[derive(Clone, Debug)]
pub struct ProceduralFlakes {
    texels: u32,
    levels: u32,
    patch_size_m: f64,
    /// Level-0 flakes, row-major, `None` where a texel has no flake.
    flakes: Vec<Option<Flake>>,
    colour: [f64; 3],
    coverage: f64,
    mean_amplitude: f64,
    sigma_g: f64,
    sigma_t: f64,
}

impl ProceduralFlakes {
    /// A 128×128-texel, 1.2 cm layer for `paint`, seeded. Coverage and glint width come from
    /// the paint's flake statistics (defaults 0.15 and 3°); the normals' spread from the
    /// narrowest glitter lobe (σ_t = atan(m)/√2); the amplitude so that the expected glint at
    /// θ_h = 0 carries 60 % of the glitter lobes' value at normal incidence.
    pub fn for_paint(paint: &Paint, seed: u64) -> ProceduralFlakes {
        let texels = 128u32;
        let (coverage, sigma_g) = paint.flakes.as_ref().map_or((0.15, 3f64.to_radians()), |f| {
            (f.coverage, f.glint_sigma_deg.to_radians())
        });
        let m = paint
            .glitter_lobes()
            .iter()
            .map(|l| l.m)
            .fold(f64::INFINITY, f64::min);
        let sigma_t = if m.is_finite() {
            (m.atan() / 2f64.sqrt()).clamp(0.03, 0.35)
        } else {
            0.15
        };
        let z = Vector3::z();
        let g0 = paint.glitter_intensity(&z, &z);
        let ratio = sigma_g * sigma_g / (sigma_g * sigma_g + sigma_t * sigma_t);
        let mean_amplitude = 0.6 * g0 / (coverage * ratio);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let slope = Normal::new(0.0, sigma_t).expect("σ_t > 0");
        let flakes = (0..texels * texels)
            .map(|_| {
                if rng.random::<f64>() >= coverage {
                    return None;
                }
                let normal = Vector3::new(slope.sample(&mut rng), slope.sample(&mut rng), 1.0).normalize();
                let amplitude = mean_amplitude * rng.random_range(0.5..1.5);
                Some(Flake { normal, amplitude })
            })
            .collect();
        let colour = paint.chi.chi(&z, &z);
        ProceduralFlakes {
            texels,
            levels: 4,
            patch_size_m: 0.012,
            flakes,
            colour,
            coverage,
            mean_amplitude,
            sigma_g,
            sigma_t,
        }
    }

    /// The level-0 glint intensity (before the colour and the mean) of one texel.
    fn glint(&self, x: u32, y: u32, h: &Vector3<f64>) -> f64 {
        match &self.flakes[(y * self.texels + x) as usize] {
            Some(f) => {
                let c = f.normal.dot(h);
                f.amplitude * (-(1.0 - c) / (self.sigma_g * self.sigma_g)).exp()
            }
            None => 0.0,
        }
    }

    /// The expected glint intensity at half vector h.
    fn expected(&self, h: &Vector3<f64>) -> f64 {
        let s2 = self.sigma_g * self.sigma_g + self.sigma_t * self.sigma_t;
        let theta_h = h.z.clamp(-1.0, 1.0).acos();
        self.coverage * self.mean_amplitude * self.sigma_g * self.sigma_g / s2
            * (-theta_h * theta_h / (2.0 * s2)).exp()
    }

    /// A scalar map of level 0 at half vector `h` (for tests of the synthesis).
    pub fn intensity_image(&self, h: &Vector3<f64>) -> Vec<f64> {
        let e = self.expected(h);
        (0..self.texels * self.texels)
            .map(|i| self.glint(i % self.texels, i / self.texels, h) - e)
            .collect()
    }
}

impl FlakeLayer for ProceduralFlakes {
    fn texels(&self) -> u32 {
        self.texels
    }
    fn levels(&self) -> u32 {
        self.levels
    }
    fn patch_size_m(&self) -> f64 {
        self.patch_size_m
    }
    fn eval_directions(
        &self,
        texel: [u32; 2],
        level: u32,
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> [f32; 3] {
        if omega_i.z <= 0.0 || omega_o.z <= 0.0 {
            return [0.0; 3];
        }
        let h = (omega_i + omega_o).normalize();
        let level = level.min(self.levels - 1);
        let side = 1u32 << level;
        let (x0, y0) = (texel[0] * side, texel[1] * side);
        let mut sum = 0.0;
        for y in y0..(y0 + side).min(self.texels) {
            for x in x0..(x0 + side).min(self.texels) {
                sum += self.glint(x, y, &h);
            }
        }
        let v = sum / f64::from(side * side) - self.expected(&h);
        self.colour.map(|c| (c * v) as f32)
    }
}
