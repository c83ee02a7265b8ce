//! Importance sampling of the whole homogeneous BRDF M_X (eq. 6), not only its gloss lobe
//! (§6): a mixture of the diffuse term (cosine-weighted) and every Cook–Torrance lobe
//! (Beckmann half vectors), chosen with probabilities ∝ each term's estimated albedo at the
//! outgoing elevation. The per-term pdfs are those of [`crate::model`].

use nalgebra::Vector3;

use crate::model::{Paint, cosine_pdf, sample_cosine};

/// Outgoing-elevation bins of the albedo table (uniform in cos θ_o).
const ALBEDO_BINS: usize = 32;

/// Smallest selection probability of the diffuse term, so the mixture covers the whole
/// hemisphere wherever the flake residual may be non-zero.
const MIN_DIFFUSE: f64 = 0.05;

/// The mixture sampler of one paint.
#[derive(Clone, Debug)]
pub struct LobeSampler {
    pub paint: Paint,
    /// Per cos θ_o bin: selection probabilities `[diffuse, lobe_0, …, lobe_{K−1}]`.
    weights: Vec<Vec<f64>>,
}

/// Radical inverse in base 2 (van der Corput), for the albedo quadrature.
fn radical_inverse_2(mut i: u32) -> f64 {
    i = i.reverse_bits();
    f64::from(i) / 4_294_967_296.0
}

impl LobeSampler {
    /// Estimates each term's directional albedo `∫ f cos θ_i dω_i` per cos θ_o bin (the
    /// diffuse term's is k_d; a lobe's by 1024 Hammersley samples of its own pdf), then
    /// normalises them into selection probabilities.
    pub fn new(paint: &Paint) -> LobeSampler {
        let n = 1024u32;
        let weights = (0..ALBEDO_BINS)
            .map(|b| {
                let cos_o = (b as f64 + 0.5) / ALBEDO_BINS as f64;
                let omega_o = Vector3::new((1.0 - cos_o * cos_o).sqrt(), 0.0, cos_o);
                let mut a = vec![paint.k_d];
                for lobe in &paint.lobes {
                    let mut sum = 0.0;
                    for i in 0..n {
                        let u = [(f64::from(i) + 0.5) / f64::from(n), radical_inverse_2(i)];
                        let wi = lobe.sample_omega_i(&omega_o, u);
                        let p = lobe.pdf_omega_i(&omega_o, &wi);
                        if wi.z > 0.0 && p > 0.0 {
                            sum += lobe.eval(&wi, &omega_o) * wi.z / p;
                        }
                    }
                    a.push(sum / f64::from(n));
                }
                let total: f64 = a.iter().sum();
                let mut w: Vec<f64> = if total > 0.0 {
                    a.iter().map(|x| x / total).collect()
                } else {
                    let mut w = vec![0.0; a.len()];
                    w[0] = 1.0;
                    w
                };
                if w[0] < MIN_DIFFUSE {
                    let scale = (1.0 - MIN_DIFFUSE) / (1.0 - w[0]);
                    w.iter_mut().skip(1).for_each(|x| *x *= scale);
                    w[0] = MIN_DIFFUSE;
                }
                w
            })
            .collect();
        LobeSampler {
            paint: paint.clone(),
            weights,
        }
    }

    /// Selection probabilities at outgoing elevation `cos_o`.
    pub fn selection(&self, cos_o: f64) -> &[f64] {
        let b = ((cos_o.clamp(0.0, 1.0) * ALBEDO_BINS as f64) as usize).min(ALBEDO_BINS - 1);
        &self.weights[b]
    }

    /// Draws ω_i for `omega_o` (sample frame, z = normal) from `u ∈ [0, 1)³`: `u[0]`
    /// selects the term, `u[1..]` sample it. Returns ω_i and the mixture pdf (per sr).
    /// ω_i may lie below the horizon, where M_X is zero.
    pub fn sample(&self, omega_o: &Vector3<f64>, u: [f64; 3]) -> (Vector3<f64>, f64) {
        let w = self.selection(omega_o.z);
        let mut acc = 0.0;
        let mut pick = w.len() - 1;
        for (k, &p) in w.iter().enumerate() {
            acc += p;
            if u[0] < acc {
                pick = k;
                break;
            }
        }
        let uv = [u[1], u[2]];
        let wi = if pick == 0 {
            sample_cosine(uv)
        } else {
            self.paint.lobes[pick - 1].sample_omega_i(omega_o, uv)
        };
        (wi, self.pdf(omega_o, &wi))
    }

    /// The mixture pdf `Σ_k w_k(θ_o) p_k(ω_i)` (per sr of ω_i).
    pub fn pdf(&self, omega_o: &Vector3<f64>, omega_i: &Vector3<f64>) -> f64 {
        let w = self.selection(omega_o.z);
        let mut p = w[0] * cosine_pdf(omega_i);
        for (lobe, wk) in self.paint.lobes.iter().zip(&w[1..]) {
            if *wk > 0.0 {
                p += wk * lobe.pdf_omega_i(omega_o, omega_i);
            }
        }
        p
    }
}
