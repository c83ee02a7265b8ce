//! The error metric of eq. 7 with the plausibility penalty of eq. 8, over one sample set,
//! for the parameters of one fitting step.
//!
//! Parameters are reparametrised so that the optimiser cannot leave the physical domain
//! in most directions: `k = exp(u)` for k_d and k_s, `m = exp(u)`, `F0 = 1/(1 + e^(−u))`.
//! P(X) (eq. 8) adds S where the parameters are still implausible (m outside
//! [[`M_RANGE`]], a coefficient above [`K_MAX`], anything non-finite).
//!
//! E(X) is reported exactly as eq. 7 (mean over the samples of |log((Ψ+ε)/(M̄+ε))|); the
//! optimiser sees |r| smoothed to `√(r² + δ²) − δ` so that its gradient exists at r = 0
//! (SR1 needs a differentiable objective; δ = 10⁻³ changes E by < 10⁻³).
//!
//! The sum runs in parallel over fixed chunks of samples and adds the chunk sums in order,
//! so the value does not depend on the number of threads.

use std::f64::consts::PI;

use nalgebra::Vector3;
use rayon::prelude::*;

use super::samples::{Sample, SampleSet};
use crate::model::{CookTorranceLobe, LobeGeometry, Paint};

/// ε of eq. 7, sr⁻¹.
pub const EPSILON: f64 = 1e-5;
/// S of eq. 8.
pub const PENALTY: f64 = 1e3;
/// The smoothing δ of |r|.
pub const DELTA: f64 = 1e-3;
/// Plausible Beckmann roughness.
pub const M_RANGE: [f64; 2] = [2e-4, 3.0];
/// Largest plausible k_d or k_s.
pub const K_MAX: f64 = 10.0;

const CHUNK: usize = 64;

/// What one step fits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// k_d and the glitter lobes (all but the last), on the diffuse/glitter set.
    DiffuseGlitter,
    /// The clear-coat gloss lobe (the last), on the gloss set.
    Gloss,
}

fn sigmoid(u: f64) -> f64 {
    1.0 / (1.0 + (-u).exp())
}

fn logit(p: f64) -> f64 {
    let p = p.clamp(1e-9, 1.0 - 1e-9);
    (p / (1.0 - p)).ln()
}

fn lobe_params(l: &CookTorranceLobe) -> [f64; 3] {
    [l.k_s.max(1e-12).ln(), l.m.max(1e-12).ln(), logit(l.f0)]
}

fn lobe_from(u: &[f64]) -> CookTorranceLobe {
    CookTorranceLobe {
        k_s: u[0].exp(),
        m: u[1].exp(),
        f0: sigmoid(u[2]),
    }
}

impl Step {
    /// The free parameters of this step, taken from `paint`.
    pub fn params(self, paint: &Paint) -> Vec<f64> {
        match self {
            Step::DiffuseGlitter => {
                let mut x = vec![paint.k_d.max(1e-12).ln()];
                for l in paint.glitter_lobes() {
                    x.extend(lobe_params(l));
                }
                x
            }
            Step::Gloss => paint
                .gloss_lobe()
                .map(|l| lobe_params(l).to_vec())
                .unwrap_or_default(),
        }
    }

    /// `base` with this step's parameters set from `x`.
    pub fn apply(self, base: &Paint, x: &[f64]) -> Paint {
        let mut p = base.clone();
        let k = p.lobes.len();
        match self {
            Step::DiffuseGlitter => {
                p.k_d = x[0].exp();
                for (j, u) in x[1..].chunks(3).enumerate().take(k.saturating_sub(1)) {
                    p.lobes[j] = lobe_from(u);
                }
            }
            Step::Gloss => {
                if let Some(l) = p.lobes.last_mut() {
                    *l = lobe_from(x);
                }
            }
        }
        p
    }

    /// The lobes this step fits, as indices into `paint.lobes`.
    fn free_lobes(self, k: usize) -> std::ops::Range<usize> {
        match self {
            Step::DiffuseGlitter => 0..k.saturating_sub(1),
            Step::Gloss => k.saturating_sub(1)..k,
        }
    }
}

/// Eq. 8: 0 if the paint is physically plausible, else S.
pub fn penalty(p: &Paint) -> f64 {
    let bad_k = |k: f64| !(k.is_finite() && (0.0..=K_MAX).contains(&k));
    let implausible = bad_k(p.k_d)
        || p.lobes.iter().any(|l| {
            bad_k(l.k_s)
                || !(l.m.is_finite() && (M_RANGE[0]..=M_RANGE[1]).contains(&l.m))
                || !(0.0..=1.0).contains(&l.f0)
        });
    if implausible { PENALTY } else { 0.0 }
}

fn lobes_sum(lobes: &[CookTorranceLobe], wi: &Vector3<f64>, wo: &Vector3<f64>) -> f64 {
    lobes.iter().map(|l| l.eval(wi, wo)).sum()
}

/// `M̄ = (1/L)·Σ_l w_l·M(ω_i,l, ω_o)` of eq. 7 for the lobes given and a diffuse term.
pub fn flash_mean(sample: &Sample, k_d: f64, lobes: &[CookTorranceLobe]) -> f64 {
    let wo = sample.omega_o;
    let sum: f64 = sample
        .probes
        .iter()
        .map(|q| {
            let wi = Vector3::new(
                f64::from(q.omega_i[0]),
                f64::from(q.omega_i[1]),
                f64::from(q.omega_i[2]),
            );
            f64::from(q.weight) * (k_d / PI + lobes_sum(lobes, &wi, &wo))
        })
        .sum();
    sum / sample.probes.len().max(1) as f64
}

/// M̄ of the full intensity model (eq. 6 in intensity: χ has mean 1) for every sample.
pub fn model_means(set: &SampleSet, paint: &Paint) -> Vec<f64> {
    set.samples
        .par_chunks(CHUNK)
        .flat_map_iter(|c| c.iter().map(|s| flash_mean(s, paint.k_d, &paint.lobes)))
        .collect()
}

/// Eq. 7 without the penalty, divided by N: the mean |log((Ψ+ε)/(M̄+ε))|.
pub fn mean_log_error(set: &SampleSet, paint: &Paint) -> f64 {
    let m = model_means(set, paint);
    let n = set.samples.len().max(1) as f64;
    set.samples
        .iter()
        .zip(&m)
        .map(|(s, m)| ((s.psi + EPSILON) / (m + EPSILON)).ln().abs())
        .sum::<f64>()
        / n
}

/// A sample set in the factored form of eq. 1 ([`LobeGeometry`]), precomputed once: per
/// sample Ψ and the diffuse factor `(1/L)·Σ_l w_l/π`, per probe the lobe geometry with
/// `a` scaled by `w_l/L`, so that a lobe's part of M̄ is the plain sum over the probes.
pub struct SetGeometry {
    /// L, probes per sample.
    pub flash_points: usize,
    pub psi: Vec<f64>,
    pub diffuse: Vec<f64>,
    /// `flash_points` per sample, sample after sample.
    pub probes: Vec<LobeGeometry>,
}

impl SetGeometry {
    /// The geometry of `set`; every sample must have the same L (as [`super::samples`]
    /// extracts them).
    pub fn new(set: &SampleSet) -> SetGeometry {
        let l = set.samples.first().map_or(0, |s| s.probes.len());
        let per_sample: Vec<(f64, Vec<LobeGeometry>)> = set
            .samples
            .par_chunks(CHUNK)
            .flat_map_iter(|c| {
                c.iter().map(|s| {
                    let n = s.probes.len().max(1) as f64;
                    let mut wsum = 0.0;
                    let probes = (0..l)
                        .map(|k| {
                            let Some(q) = s.probes.get(k) else {
                                return LobeGeometry::default();
                            };
                            let wi = Vector3::new(
                                f64::from(q.omega_i[0]),
                                f64::from(q.omega_i[1]),
                                f64::from(q.omega_i[2]),
                            );
                            let w = f64::from(q.weight) / n;
                            wsum += w;
                            let mut g = LobeGeometry::new(&wi, &s.omega_o);
                            g.a *= w;
                            g
                        })
                        .collect();
                    (wsum / PI, probes)
                })
            })
            .collect();
        let mut geo = SetGeometry {
            flash_points: l,
            psi: set.samples.iter().map(|s| s.psi).collect(),
            diffuse: Vec::with_capacity(per_sample.len()),
            probes: Vec::with_capacity(per_sample.len() * l),
        };
        for (d, p) in per_sample {
            geo.diffuse.push(d);
            geo.probes.extend(p);
        }
        geo
    }

    pub fn len(&self) -> usize {
        self.psi.len()
    }

    pub fn is_empty(&self) -> bool {
        self.psi.is_empty()
    }

    /// M̄ of `k_d` and `lobes` for every sample (as [`flash_mean`]).
    fn means(&self, k_d: f64, lobes: &[CookTorranceLobe]) -> Vec<f64> {
        let l = self.flash_points.max(1);
        self.diffuse
            .par_chunks(CHUNK)
            .zip(self.probes.par_chunks(CHUNK * l))
            .flat_map_iter(|(d, p)| {
                d.iter().zip(p.chunks(l)).map(|(d, p)| {
                    k_d * d
                        + lobes
                            .iter()
                            .map(|lobe| p.iter().map(|g| g.eval(lobe)).sum::<f64>())
                            .sum::<f64>()
                })
            })
            .collect()
    }
}

/// The objective of one step: eq. 7 (smoothed, per sample) + eq. 8 over a set, with the
/// lobes that the step does not fit held at `base` and precomputed per sample. Value and
/// gradient come from one pass over the probes, the gradient analytic
/// ([`LobeGeometry::eval_with_gradient`] and the chain rule through the
/// reparametrisation).
pub struct StepObjective<'a> {
    pub geometry: &'a SetGeometry,
    pub base: Paint,
    pub step: Step,
    /// M̄ of the fixed part per sample.
    fixed: Vec<f64>,
    /// Passes over the set so far.
    pub evaluations: std::sync::atomic::AtomicUsize,
}

impl<'a> StepObjective<'a> {
    pub fn new(geometry: &'a SetGeometry, base: &Paint, step: Step) -> StepObjective<'a> {
        let k = base.lobes.len();
        let free = step.free_lobes(k);
        let fixed_lobes: Vec<CookTorranceLobe> = (0..k)
            .filter(|j| !free.contains(j))
            .map(|j| base.lobes[j])
            .collect();
        let k_d = if step == Step::DiffuseGlitter {
            0.0
        } else {
            base.k_d
        };
        StepObjective {
            geometry,
            base: base.clone(),
            step,
            fixed: geometry.means(k_d, &fixed_lobes),
            evaluations: Default::default(),
        }
    }

    /// The smoothed objective at `x`, divided by N.
    pub fn value(&self, x: &[f64]) -> f64 {
        self.value_and_gradient(x).0
    }

    /// The smoothed objective at `x` (divided by N) and its gradient. Where eq. 8 applies
    /// the value is S and the gradient that of the unpenalised objective (zero if that is
    /// not finite), so that SR1's secant update stays meaningful across the boundary.
    pub fn value_and_gradient(&self, x: &[f64]) -> (f64, Vec<f64>) {
        self.evaluations
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let n_x = x.len();
        if x.iter().any(|v| !v.is_finite()) {
            return (PENALTY, vec![0.0; n_x]);
        }
        let paint = self.step.apply(&self.base, x);
        let p = penalty(&paint);
        let k = paint.lobes.len();
        let free: Vec<CookTorranceLobe> = self.step.free_lobes(k).map(|j| paint.lobes[j]).collect();
        // ∂F0/∂logit F0.
        let dlogit: Vec<f64> = free.iter().map(|l| l.f0 * (1.0 - l.f0)).collect();
        let (k_d, lobe0) = match self.step {
            Step::DiffuseGlitter => (paint.k_d, 1),
            Step::Gloss => (0.0, 0),
        };
        let geo = self.geometry;
        let l = geo.flash_points.max(1);
        let chunks: Vec<(f64, Vec<f64>)> = geo
            .psi
            .par_chunks(CHUNK)
            .zip(geo.diffuse.par_chunks(CHUNK))
            .zip(geo.probes.par_chunks(CHUNK * l))
            .zip(self.fixed.par_chunks(CHUNK))
            .map(|(((psi, d), probes), fixed)| {
                let mut sum = 0.0;
                let mut grad = vec![0.0; n_x];
                let mut dm = vec![0.0; n_x];
                for (((psi, d), p), fixed) in psi.iter().zip(d).zip(probes.chunks(l)).zip(fixed) {
                    dm.iter_mut().for_each(|v| *v = 0.0);
                    let mut m = fixed + k_d * d;
                    if lobe0 == 1 {
                        dm[0] = k_d * d;
                    }
                    for (j, lobe) in free.iter().enumerate() {
                        let (mut v, mut g) = (0.0, [0.0; 3]);
                        for geo in p {
                            let (vv, gg) = geo.eval_with_gradient(lobe);
                            v += vv;
                            g[0] += gg[0];
                            g[1] += gg[1];
                            g[2] += gg[2];
                        }
                        m += v;
                        let o = lobe0 + 3 * j;
                        dm[o] = g[0];
                        dm[o + 1] = g[1];
                        dm[o + 2] = g[2] * dlogit[j];
                    }
                    let r = ((psi + EPSILON) / (m + EPSILON)).ln();
                    let root = (r * r + DELTA * DELTA).sqrt();
                    sum += root - DELTA;
                    // ∂/∂M̄ of √(r² + δ²) with r = ln(Ψ+ε) − ln(M̄+ε).
                    let dr = -(r / root) / (m + EPSILON);
                    for (g, v) in grad.iter_mut().zip(&dm) {
                        *g += dr * v;
                    }
                }
                (sum, grad)
            })
            .collect();
        let n = geo.len().max(1) as f64;
        let mut value = 0.0;
        let mut grad = vec![0.0; n_x];
        for (s, g) in &chunks {
            value += s;
            for (a, b) in grad.iter_mut().zip(g) {
                *a += b;
            }
        }
        grad.iter_mut().for_each(|g| *g /= n);
        if !grad.iter().all(|g| g.is_finite()) {
            grad = vec![0.0; n_x];
        }
        if p > 0.0 {
            return (PENALTY, grad);
        }
        (value / n, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::samples::Probe;
    use crate::geometry::direction_from_spherical;

    /// A small set: directions on a grid, Ψ from a known paint, a 3×3 flash window.
    fn synthetic_set(truth: &Paint) -> SampleSet {
        let mut samples = Vec::new();
        for ti in [5.0, 25.0, 45.0, 65.0] {
            for (to, po) in [
                (5.0, 180.0),
                (20.0, 170.0),
                (40.0, 150.0),
                (60.0, 90.0),
                (30.0, 0.0),
            ] {
                let wo = direction_from_spherical(to, po).into_inner();
                let probes: Vec<Probe> = (0..9)
                    .map(|k| {
                        let wi = direction_from_spherical(ti + 0.2 * (k % 3) as f64, 0.3 * (k / 3) as f64)
                            .into_inner();
                        Probe {
                            omega_i: [wi.x as f32, wi.y as f32, wi.z as f32],
                            weight: 0.9 + 0.025 * k as f32,
                        }
                    })
                    .collect();
                let mut s = Sample {
                    camera: 0,
                    flash: 0,
                    pixel: [0.0; 2],
                    size_px: 1,
                    psi: 0.0,
                    rgb: [0.0; 3],
                    omega_i: direction_from_spherical(ti, 0.0).into_inner(),
                    omega_o: wo,
                    probes,
                    chi_angles_deg: [0.0; 2],
                };
                s.psi = flash_mean(&s, truth.k_d, &truth.lobes);
                samples.push(s);
            }
        }
        SampleSet {
            samples,
            frames: vec![(0, 0)],
        }
    }

    #[test]
    fn analytic_gradient_matches_central_differences() {
        let truth = Paint::preset("specular-blue").unwrap();
        let set = synthetic_set(&truth);
        let geometry = SetGeometry::new(&set);
        // The precomputed means equal eq. 7's M̄.
        let fast = geometry.means(truth.k_d, &truth.lobes);
        for (s, m) in set.samples.iter().zip(&fast) {
            let exact = flash_mean(s, truth.k_d, &truth.lobes);
            assert!((m - exact).abs() <= 1e-12 * exact, "{m} vs {exact}");
        }
        let mut start = truth.clone();
        start.k_d *= 1.3;
        for l in &mut start.lobes {
            l.k_s *= 0.7;
            l.m *= 1.2;
            l.f0 = 0.3;
        }
        let mut worst = 0.0f64;
        for step in [Step::DiffuseGlitter, Step::Gloss] {
            let objective = StepObjective::new(&geometry, &start, step);
            let x = step.params(&start);
            let (v, grad) = objective.value_and_gradient(&x);
            assert!(v > 0.0 && v < PENALTY);
            let h = 1e-6;
            for i in 0..x.len() {
                let (mut a, mut b) = (x.clone(), x.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (objective.value(&a) - objective.value(&b)) / (2.0 * h);
                let e = (grad[i] - fd).abs() / fd.abs().max(1e-3);
                worst = worst.max(e);
                assert!(e < 1e-5, "{step:?} x{i}: analytic {} vs {fd}", grad[i]);
            }
        }
        eprintln!("analytic gradient: worst relative difference to central differences {worst:.2e}");
    }
}
