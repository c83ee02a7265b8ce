//! The colour table χ (eq. 5) from the diffuse/glitter samples.
//!
//! Each sample's colour, with the fitted uncoloured gloss removed (eq. 6:
//! `rgb = χ·C + g`, so `χ ∝ rgb − g`), scaled to mean 1, is one observation of χ at the
//! sample's intensity-weighted (θ_h, θ_d) ([`super::samples::Sample::chi_angles_deg`]).
//! The table ([`ChiTable`], a grid at `step` degrees, bilinear between nodes) is the least
//! squares fit of its own bilinear lookup to these observations, plus a small membrane
//! term `λ·Σ (Δχ/Δθ)²` over neighbouring nodes that fills nodes no sample reached with a
//! smooth continuation of their neighbours. Fitting the lookup itself (instead of
//! averaging the samples that fall near a node) leaves no bias where the dome's pairs
//! cover a node from one side only, as along the retro-reflection line θ_d ≈ 1°.

use super::objective::flash_mean;
use super::samples::SampleSet;
use nalgebra::DMatrix;

use crate::model::{CHI_TABLE_FORMAT_VERSION, ChiTable, Paint, normalise_mean};

/// Grid steps (θ_h, θ_d) of the table, degrees.
pub const CHI_STEP_DEG: [f64; 2] = [2.5, 5.0];

/// λ of the membrane term, per degree² of the colour's slope, relative to one sample.
pub const CHI_SMOOTHNESS: f64 = 1e-2;

/// Builds χ from `set` with the gloss lobe of `paint` removed; `None` if no sample has
/// a positive coloured part.
pub fn build_chi(set: &SampleSet, paint: &Paint, step: [f64; 2]) -> Option<ChiTable> {
    let n_h = (90.0 / step[0]).round() as usize + 1;
    let n_d = (90.0 / step[1]).round() as usize + 1;
    let n = n_h * n_d;
    let mut normal = DMatrix::<f64>::zeros(n, n);
    let mut rhs = DMatrix::<f64>::zeros(n, 3);
    let mut count = vec![0u32; n];
    let gloss: Vec<_> = paint.gloss_lobe().copied().into_iter().collect();
    let mut observations = 0usize;
    for s in &set.samples {
        let g = flash_mean(s, 0.0, &gloss);
        let coloured = s.psi - g;
        if coloured <= 0.0 {
            continue;
        }
        let colour = normalise_mean(s.rgb.map(|v| (v - g).max(0.0)));
        let [th, td] = s.chi_angles_deg;
        let x = (th / step[0]).clamp(0.0, (n_h - 1) as f64);
        let y = (td / step[1]).clamp(0.0, (n_d - 1) as f64);
        let (a, b) = (
            (x.floor() as usize).min(n_h - 2),
            (y.floor() as usize).min(n_d - 2),
        );
        let (ta, tb) = (x - a as f64, y - b as f64);
        // The four nodes of the bilinear lookup and their weights.
        let row = [
            ((a, b), (1.0 - ta) * (1.0 - tb)),
            ((a + 1, b), ta * (1.0 - tb)),
            ((a, b + 1), (1.0 - ta) * tb),
            ((a + 1, b + 1), ta * tb),
        ]
        .map(|((i, j), w)| (i * n_d + j, w));
        for &(k, w) in &row {
            if w <= 0.0 {
                continue;
            }
            for &(l, v) in &row {
                normal[(k, l)] += w * v;
            }
            for c in 0..3 {
                rhs[(k, c)] += w * colour[c];
            }
            if w >= 0.25 {
                count[k] += 1;
            }
        }
        observations += 1;
    }
    if observations == 0 {
        return None;
    }
    // The membrane term between grid neighbours, slopes per degree.
    for i in 0..n_h {
        for j in 0..n_d {
            let k = i * n_d + j;
            for (nb, h) in [
                (i + 1 < n_h).then(|| k + n_d).map(|q| (q, step[0])),
                (j + 1 < n_d).then(|| (k + 1, step[1])),
            ]
            .into_iter()
            .flatten()
            {
                let w = CHI_SMOOTHNESS / (h * h);
                normal[(k, k)] += w;
                normal[(nb, nb)] += w;
                normal[(k, nb)] -= w;
                normal[(nb, k)] -= w;
            }
        }
    }
    let solution = normal.cholesky()?.solve(&rhs);
    let rgb = (0..n)
        .map(|k| normalise_mean(std::array::from_fn(|c| solution[(k, c)].max(0.0))))
        .collect();
    Some(ChiTable {
        format_version: CHI_TABLE_FORMAT_VERSION,
        theta_h_step_deg: step[0],
        theta_d_step_deg: step[1],
        n_h,
        n_d,
        rgb,
        samples: count,
    })
}
