//! The colour table χ (eq. 5) from the diffuse/glitter samples.
//!
//! Each sample's colour, with the fitted uncoloured gloss removed (eq. 6:
//! `rgb = χ·C + g`, so `χ ∝ rgb − g`), is splatted bilinearly onto a (θ_h, θ_d) grid
//! ([`ChiTable`]) at `step` degrees; a node's colour is the ratio of its weighted sums
//! `Σ w·(rgb − g) / Σ w·(I − g)`, which has mean 1 (eq. 5) and weighs bright patches by
//! their signal. Nodes that no sample reached take the colour of the nearest node that
//! one did.

use super::objective::flash_mean;
use super::samples::SampleSet;
use crate::model::{CHI_TABLE_FORMAT_VERSION, ChiTable, Paint, normalise_mean};

/// Grid steps (θ_h, θ_d) of the table, degrees.
pub const CHI_STEP_DEG: [f64; 2] = [2.5, 5.0];

/// Builds χ from `set` with the gloss lobe of `paint` removed; `None` if no sample has
/// a positive coloured part.
pub fn build_chi(set: &SampleSet, paint: &Paint, step: [f64; 2]) -> Option<ChiTable> {
    let n_h = (90.0 / step[0]).round() as usize + 1;
    let n_d = (90.0 / step[1]).round() as usize + 1;
    let mut num = vec![[0.0f64; 3]; n_h * n_d];
    let mut den = vec![0.0f64; n_h * n_d];
    let mut count = vec![0u32; n_h * n_d];
    let gloss: Vec<_> = paint.gloss_lobe().copied().into_iter().collect();
    for s in &set.samples {
        let g = flash_mean(s, 0.0, &gloss);
        let coloured = s.psi - g;
        if coloured <= 0.0 {
            continue;
        }
        let (th, td) = ChiTable::angles_deg(&s.omega_i, &s.omega_o);
        let x = (th / step[0]).clamp(0.0, (n_h - 1) as f64);
        let y = (td / step[1]).clamp(0.0, (n_d - 1) as f64);
        let (a, b) = (
            (x.floor() as usize).min(n_h - 1),
            (y.floor() as usize).min(n_d - 1),
        );
        let (ta, tb) = (x - a as f64, y - b as f64);
        for (da, wa) in [(0, 1.0 - ta), (1, ta)] {
            for (db, wb) in [(0, 1.0 - tb), (1, tb)] {
                let (i, j) = (a + da, b + db);
                let w = wa * wb;
                if i >= n_h || j >= n_d || w <= 0.0 {
                    continue;
                }
                let k = i * n_d + j;
                for (c, v) in num[k].iter_mut().enumerate() {
                    *v += w * (s.rgb[c] - g);
                }
                den[k] += w * coloured;
                if w >= 0.25 {
                    count[k] += 1;
                }
            }
        }
    }
    let filled: Vec<Option<[f64; 3]>> = (0..n_h * n_d)
        .map(|k| {
            (count[k] > 0 && den[k] > 0.0).then(|| normalise_mean(num[k].map(|v| (v / den[k]).max(0.0))))
        })
        .collect();
    let known: Vec<usize> = (0..filled.len()).filter(|&k| filled[k].is_some()).collect();
    if known.is_empty() {
        return None;
    }
    let rgb = (0..n_h * n_d)
        .map(|k| {
            filled[k].unwrap_or_else(|| {
                let (i, j) = ((k / n_d) as f64 * step[0], (k % n_d) as f64 * step[1]);
                let nearest = known
                    .iter()
                    .min_by(|&&p, &&q| {
                        let d = |p: usize| {
                            ((p / n_d) as f64 * step[0] - i).powi(2)
                                + ((p % n_d) as f64 * step[1] - j).powi(2)
                        };
                        d(p).total_cmp(&d(q)).then(p.cmp(&q))
                    })
                    .expect("known is not empty");
                filled[*nearest].expect("a known node")
            })
        })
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
