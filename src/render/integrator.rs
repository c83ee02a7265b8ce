//! The estimator: direct lighting from the environment map at the first hit, with the
//! BRDF sampler and the environment sampler combined by the balance heuristic (§6).
//!
//! With one BRDF sample ω_b and one environment sample ω_e per path, the balance-heuristic
//! estimator is
//! `L_o ≈ Σ_{ω ∈ {ω_b, ω_e}} f(ω, ω_o) L(ω) cos θ / (p_brdf(ω) + p_env(ω))`.
//! The sphere and the panel are convex, so a direction above their tangent plane is never
//! blocked; a triangle mesh casts a shadow ray per light direction ([`Shape::occluded`]).
//! There is no inter-reflection: this is the single-bounce estimate. Camera rays that miss
//! the shape see the environment through its bilinear lookup.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::bsdf::PaintBsdf;
use super::envmap::EnvironmentMap;
use super::flakes::FlakeLayer;
use super::sampling::LobeSampler;
use super::shapes::{Hit, PinholeCamera, Shape};
use super::synthesis::PatchMap;

/// How a path sample chooses its light directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Strategy {
    /// One BRDF and one environment sample, balance heuristic (the renderer's default).
    Mis,
    /// One BRDF sample.
    BrdfOnly,
    /// One environment sample.
    EnvOnly,
    /// One uniform hemisphere sample (brute force, for checks).
    UniformHemisphere,
}

/// Everything one image needs.
pub struct Scene<'a, F: FlakeLayer> {
    pub shape: &'a Shape,
    pub camera: &'a PinholeCamera,
    pub env: &'a EnvironmentMap,
    pub sampler: &'a LobeSampler,
    pub flakes: &'a F,
    pub patch_map: &'a PatchMap,
}

/// A primary hit with its pixel footprint.
pub struct ShadingPoint {
    pub hit: Hit,
    /// Outgoing direction (towards the camera) in the shading frame.
    pub omega_o: Vector3<f64>,
    /// Width of the pixel's footprint on the surface, metres.
    pub footprint_m: f64,
}

fn add(a: &mut [f64; 3], b: [f64; 3], s: f64) {
    for k in 0..3 {
        a[k] += b[k] * s;
    }
}

impl<'a, F: FlakeLayer> Scene<'a, F> {
    /// The primary hit through image point (px, py), or `None` when the ray sees the sky.
    /// The footprint is the ray differential's spread, `t·Δθ / |cos|`, capped at 8× `t·Δθ`.
    pub fn shading_point(&self, px: f64, py: f64) -> Option<ShadingPoint> {
        let dir = self.camera.ray(px, py);
        let hit = self.shape.intersect(&self.camera.eye, &dir, 1e-9)?;
        let cos = hit.normal.dot(&dir).abs().max(1.0 / 8.0);
        let omega_o = hit.to_local(&-dir);
        Some(ShadingPoint {
            footprint_m: hit.t * self.camera.pixel_angle() / cos,
            omega_o,
            hit,
        })
    }

    /// The BSDF at a shading point.
    pub fn bsdf(&self, sp: &ShadingPoint) -> PaintBsdf<'a, F> {
        PaintBsdf::at(
            self.sampler,
            self.flakes,
            self.patch_map,
            sp.hit.surface_m,
            sp.footprint_m,
        )
    }

    /// One sample of the outgoing radiance at `sp`.
    pub fn estimate(
        &self,
        sp: &ShadingPoint,
        bsdf: &PaintBsdf<'a, F>,
        strategy: Strategy,
        rng: &mut ChaCha8Rng,
    ) -> [f64; 3] {
        let wo = &sp.omega_o;
        let mut l = [0.0; 3];
        if wo.z <= 0.0 {
            return l;
        }
        let brdf_sample = matches!(strategy, Strategy::Mis | Strategy::BrdfOnly);
        let env_sample = matches!(strategy, Strategy::Mis | Strategy::EnvOnly);
        if brdf_sample {
            let (wi, p_b) = self
                .sampler
                .sample(wo, [rng.random(), rng.random(), rng.random()]);
            if wi.z > 0.0 && p_b > 0.0 {
                let w_world = sp.hit.to_world(&wi);
                let p = if strategy == Strategy::Mis {
                    p_b + self.env.pdf(&w_world)
                } else {
                    p_b
                };
                if self.visible(sp, &w_world) {
                    let f = bsdf.eval(&wi, wo);
                    let le = self.env.radiance(&w_world);
                    add(&mut l, std::array::from_fn(|k| f[k] * le[k]), wi.z / p);
                }
            }
        }
        if env_sample {
            let (w_world, p_e) = self.env.sample([rng.random(), rng.random()]);
            let wi = sp.hit.to_local(&w_world);
            if wi.z > 0.0 && p_e > 0.0 {
                let p = if strategy == Strategy::Mis {
                    p_e + self.sampler.pdf(wo, &wi)
                } else {
                    p_e
                };
                if self.visible(sp, &w_world) {
                    let f = bsdf.eval(&wi, wo);
                    let le = self.env.radiance(&w_world);
                    add(&mut l, std::array::from_fn(|k| f[k] * le[k]), wi.z / p);
                }
            }
        }
        if strategy == Strategy::UniformHemisphere {
            let (u0, u1): (f64, f64) = (rng.random(), rng.random());
            let z = u0;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = 2.0 * std::f64::consts::PI * u1;
            let wi = Vector3::new(r * phi.cos(), r * phi.sin(), z);
            let w_world = sp.hit.to_world(&wi);
            let f = if self.visible(sp, &w_world) {
                bsdf.eval(&wi, wo)
            } else {
                [0.0; 3]
            };
            let le = self.env.radiance(&w_world);
            add(
                &mut l,
                std::array::from_fn(|k| f[k] * le[k]),
                wi.z * 2.0 * std::f64::consts::PI,
            );
        }
        l
    }

    /// Whether the environment is seen from `sp` in world direction `w`: above the
    /// geometric surface and not blocked by the shape.
    pub fn visible(&self, sp: &ShadingPoint, w: &Vector3<f64>) -> bool {
        w.dot(&sp.hit.geometric_normal) > 0.0 && !self.shape.occluded(&sp.hit, w)
    }

    /// The per-pixel random stream: a ChaCha8 generator seeded by `seed`, on stream
    /// `pixel`, so every pixel's samples are the same whatever the thread schedule.
    pub fn pixel_rng(seed: u64, pixel: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(pixel);
        rng
    }

    /// The mean of `spp` samples of pixel (x, y), each through a jittered image point;
    /// returns the colour and the fraction of samples that hit the shape.
    pub fn pixel(&self, x: u32, y: u32, spp: u32, strategy: Strategy, seed: u64) -> ([f64; 3], f64) {
        let mut rng = Self::pixel_rng(seed, u64::from(y) * u64::from(self.camera.width) + u64::from(x));
        let mut sum = [0.0; 3];
        let mut hits = 0;
        for _ in 0..spp {
            let (jx, jy): (f64, f64) = (rng.random(), rng.random());
            let (px, py) = (f64::from(x) + jx, f64::from(y) + jy);
            match self.shading_point(px, py) {
                Some(sp) => {
                    hits += 1;
                    let bsdf = self.bsdf(&sp);
                    add(&mut sum, self.estimate(&sp, &bsdf, strategy, &mut rng), 1.0);
                }
                None => add(
                    &mut sum,
                    self.env.radiance_bilinear(&self.camera.ray(px, py)),
                    1.0,
                ),
            }
        }
        let n = f64::from(spp.max(1));
        (sum.map(|v| v / n), f64::from(hits) / n)
    }
}
