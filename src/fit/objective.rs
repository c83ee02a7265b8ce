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
use crate::model::{CookTorranceLobe, Paint};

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

/// The objective of one step: eq. 7 (smoothed, per sample) + eq. 8 over `set`, with the
/// lobes that the step does not fit held at `base` and precomputed per sample.
pub struct StepObjective<'a> {
    pub set: &'a SampleSet,
    pub base: Paint,
    pub step: Step,
    /// M̄ of the fixed part per sample.
    fixed: Vec<f64>,
    /// Cost evaluations so far.
    pub evaluations: std::sync::atomic::AtomicUsize,
}

impl<'a> StepObjective<'a> {
    pub fn new(set: &'a SampleSet, base: &Paint, step: Step) -> StepObjective<'a> {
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
        let fixed = set
            .samples
            .par_chunks(CHUNK)
            .flat_map_iter(|c| {
                c.iter()
                    .map(|s| flash_mean(s, k_d, &fixed_lobes))
                    .collect::<Vec<_>>()
            })
            .collect();
        StepObjective {
            set,
            base: base.clone(),
            step,
            fixed,
            evaluations: Default::default(),
        }
    }

    /// The smoothed objective at `x`, divided by N.
    pub fn value(&self, x: &[f64]) -> f64 {
        self.evaluations
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let paint = self.step.apply(&self.base, x);
        let p = penalty(&paint);
        if p > 0.0 || x.iter().any(|v| !v.is_finite()) {
            return PENALTY;
        }
        let k = paint.lobes.len();
        let free: Vec<CookTorranceLobe> = self.step.free_lobes(k).map(|j| paint.lobes[j]).collect();
        let k_d = if self.step == Step::DiffuseGlitter {
            paint.k_d
        } else {
            0.0
        };
        let chunks: Vec<f64> = self
            .set
            .samples
            .par_chunks(CHUNK)
            .zip(self.fixed.par_chunks(CHUNK))
            .map(|(c, f)| {
                c.iter()
                    .zip(f)
                    .map(|(s, fixed)| {
                        let m = fixed + flash_mean(s, k_d, &free);
                        let r = ((s.psi + EPSILON) / (m + EPSILON)).ln();
                        (r * r + DELTA * DELTA).sqrt() - DELTA
                    })
                    .sum::<f64>()
            })
            .collect();
        chunks.iter().sum::<f64>() / self.set.samples.len().max(1) as f64 + p
    }

    /// Central differences of [`Self::value`].
    pub fn gradient(&self, x: &[f64]) -> Vec<f64> {
        const H: f64 = 1e-5;
        (0..x.len())
            .map(|i| {
                let mut a = x.to_vec();
                let mut b = x.to_vec();
                a[i] += H;
                b[i] -= H;
                (self.value(&a) - self.value(&b)) / (2.0 * H)
            })
            .collect()
    }
}
