//! The paint BSDF of eq. 9 at one surface point: the homogeneous model M_X (eq. 6, the one
//! implementation in [`crate::model`]) plus the flake residual `BTF‾`, looked up through
//! the patch synthesis at the MIP level of the pixel footprint.

use nalgebra::Vector3;

use super::flakes::FlakeLayer;
use super::sampling::LobeSampler;
use super::synthesis::{PatchMap, SourceTexel, destination_texel};

/// The MIP level whose texel matches a pixel footprint of `footprint_m` metres:
/// `round(log₂(footprint / texel))`, clamped to the layer's levels.
pub fn mip_level(footprint_m: f64, texel_m: f64, levels: u32) -> u32 {
    let (lower, upper, t) = mip_levels(footprint_m, texel_m, levels);
    if t < 0.5 { lower } else { upper }
}

/// The two MIP levels that bracket a pixel footprint, and the weight of the upper one
/// (trilinear filtering): `λ = log₂(footprint / texel)` clamped to `[0, levels − 1]`,
/// levels `⌊λ⌋` and `⌊λ⌋ + 1` (capped at the last) with weight `λ − ⌊λ⌋`.
pub fn mip_levels(footprint_m: f64, texel_m: f64, levels: u32) -> (u32, u32, f64) {
    let last = levels.saturating_sub(1);
    if footprint_m.is_nan() || footprint_m <= texel_m || last == 0 {
        return (0, 0, 0.0);
    }
    let lambda = (footprint_m / texel_m).log2().min(f64::from(last));
    let lower = lambda.floor() as u32;
    let upper = (lower + 1).min(last);
    let t = if upper == lower {
        0.0
    } else {
        lambda - f64::from(lower)
    };
    (lower, upper, t)
}

/// Eq. 9 at one point: `max(0, M_X(ω_i, ω_o) + Σ_k w_k BTF‾(x_k, ω_i, ω_o))`, with `x_k`
/// the synthesised source texels (blended at seams), blended between the two MIP levels
/// that bracket the pixel footprint.
pub struct PaintBsdf<'a, F: FlakeLayer> {
    pub sampler: &'a LobeSampler,
    pub flakes: &'a F,
    pub sources: [SourceTexel; 4],
    pub source_count: usize,
    /// The lower of the two MIP levels.
    pub level: u32,
    /// The upper level and its weight; the lower level has weight `1 − upper_weight`.
    pub upper_level: u32,
    pub upper_weight: f64,
}

impl<'a, F: FlakeLayer> PaintBsdf<'a, F> {
    /// The BSDF at surface coordinates `surface_m` seen with a footprint of `footprint_m`.
    pub fn at(
        sampler: &'a LobeSampler,
        flakes: &'a F,
        map: &PatchMap,
        surface_m: [f64; 2],
        footprint_m: f64,
    ) -> PaintBsdf<'a, F> {
        let texel_m = flakes.patch_size_m() / f64::from(flakes.texels());
        let (level, upper_level, upper_weight) = mip_levels(footprint_m, texel_m, flakes.levels());
        let (sources, source_count) = map.sources(destination_texel(surface_m, texel_m));
        PaintBsdf {
            sampler,
            flakes,
            sources,
            source_count,
            level,
            upper_level,
            upper_weight,
        }
    }

    /// The BSDF (sr⁻¹, RGB) for directions in the shading frame (z = normal).
    pub fn eval(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> [f64; 3] {
        if omega_i.z <= 0.0 || omega_o.z <= 0.0 {
            return [0.0; 3];
        }
        let mut f = self.sampler.paint.eval_rgb(omega_i, omega_o); // eq. 6
        let levels = [
            (self.level, 1.0 - self.upper_weight),
            (self.upper_level, self.upper_weight),
        ];
        for s in &self.sources[..self.source_count] {
            for &(level, w) in levels.iter().filter(|(_, w)| *w > 0.0) {
                let t = [s.texel[0] >> level, s.texel[1] >> level];
                let r = self.flakes.eval_directions(t, level, omega_i, omega_o);
                for k in 0..3 {
                    f[k] += s.weight * w * f64::from(r[k]); // eq. 9
                }
            }
        }
        f.map(|v| v.max(0.0))
    }
}
