//! The joint solve of the radiometric calibration: every camera's curves and black
//! levels and all flash-quantity ratios and ISO gains at once, in the linear signal
//! domain, by Levenberg–Marquardt.
//!
//! For the pixels of a cluster j (one lone pixel, or the four reflectance standards of one
//! frame group, see [`super::calibrate`]) of camera c, channel ch, the model is
//!
//! `h(Z_o) − b(iso_o) = m_o · t_o · E_j`,   `ln t_o = φ_f(fq_o) + κ_c(iso_o)`
//!
//! with `h` the inverse response (knots of its log code width, [`super::response`]), b the
//! black level, `m_o` the known multiplier (1, or ρ·G/π on the standards) and `E_j` the
//! cluster's unknown signal. The objective is the weighted sum of squared residuals in
//! the signal domain,
//!
//! `Σ_o w_o ((h(Z_o) − b − m_o t_o E_j) / s(Z_o))²`,   `w_o = 1 / σ²_iso`,
//!
//! which is the Gaussian maximum likelihood when a frame's noise is σ_iso codes
//! (`s(z)` the code width in signal). The gamma-like response
//! makes the shot noise nearly constant in codes, and σ_iso is re-estimated from the
//! residuals per camera, channel and ISO. In the signal domain the estimate is free of the
//! `E[ln x] < ln E[x]` bias of a log-domain fit, which at 1 % of full scale is a few
//! percent and differs between ISOs, so that it drifts the exposures along the exponent
//! ambiguity `(h^α, t^α)`. The standards' known ratios (2.3 % to 96.9 %, with the flash
//! geometry G) break that ambiguity.
//!
//! The residual is taken in codes, `(h(Z) − b − m·t·E)/s(Z)`, so that the objective is
//! invariant under the scale symmetry `(h, b, E) → α·(h, b, E)` (in signal units with
//! fixed weights a solve shrinks the curve). The black level of each ISO is
//! `b = h(dark code) + δ`, with the dark code measured on the unlit surround and δ a free
//! parameter per camera, channel and ISO. The mean dark code alone is biased: where the
//! read noise is a fraction of a code (ISO50: about 0.2 codes) the rounded codes pile up
//! on the nearest integer, so the mean code is off by up to ±0.3 codes, which at 0.1 %
//! of full scale (the 2.3 % standard in the FQ0/ISO50 loop) is several percent of the
//! signal. δ is fixed by the data instead: the unlit surround where its codes are
//! dithered (below), and the standards' known ratios and the same pixels seen in loops
//! of one ISO, which make `h(Z) − b` proportional to the exposure only for the right b.
//! Between the dark code and the single-pixel noise floor only the standards' and the
//! surround's means (below) reach the toe knots, which otherwise follow the smoothness
//! term; a weak prior (σ = 0.01 of full scale) holds δ where no data reach it.
//!
//! Gauges: `h(0) = 0` (offset, by construction of the knots), the knot at code 122.8
//! held fixed during the solve (scale; afterwards the curves are rescaled to
//! `h(255) = 1`), `φ_f(fq_0) = κ_c(iso_0) = 0` (loop 0 is the reference exposure).
//! `E_j` is eliminated per cluster (Schur complement). A weak prior (σ = 0.3 in ln) holds
//! the exposures that no data reach at nominal plus the mean deviation of the measured
//! ones. Which observations count, and their weights, are decided from the predicted
//! codes `Zp = h⁻¹(b + m·t·E)`, never from an observation's own noisy code: the weight
//! ramps from 0 at the noise floor and at `max_code` to 1 over a few codes (a continuous
//! weight, so that renewing the predictions between rounds moves the objective
//! continuously), and the code width that scales a residual is `s(Zp)`. Taken at the
//! observed code, a noise-lifted observation would get a wider step and less weight,
//! which biases the cluster's E low by about `(σ/x)²·d ln s²/d ln x`, up to 1 % near
//! the toe; a common shift of a cluster's E moves all its `Zp` together and leaves the
//! relative weights alone. Selection and weights are fixed during a round of steps and
//! renewed between rounds.
//!
//! A reflectance standard near black is observed as the mean of `h(Z)` over its pixels
//! ([`StandardPixels`](super::response::StandardPixels)), with `h(Z)` and `∂h(Z)/∂ℓ`
//! replaced by their means over the pixels' codes and the weight multiplied by the pixel
//! count. Below the single-pixel noise floor these means are the only data at an ISO's
//! toe. Per pixel, the fit sets `h(z)` to the mean signal of the pixels that landed on z,
//! which near the floor is pulled towards where most pixels' signals lie; the mean of the
//! pixels of one signal is that signal for the true curve, so the means fix the toe
//! without that pull. The mean's taper starts `standard_floor_codes` above black and
//! gives way to the single pixels' taper, so a standard counts once. The unlit surround
//! is one more such observation, of signal 0 (multiplier 0, full weight): its mean
//! `h(Z)` is the black level, wherever the read noise dithers its codes (at least
//! 0.45 codes; ISO400 in the mini rig, not ISO50), so it fixes δ of that ISO
//! with every dark pixel of every frame. (Mini rig, 256×192, seed 7: the black levels,
//! against the truth on the curve's scale, from up to 6.3 code widths off, RMS 2.6, to
//! 0.76, RMS 0.30; the 2.3 % standard's expected reading from 7.1 % worst, 4.8 % up to
//! θ = 60°, to 2.5 % and 1.8 %; the dim standards' means alone, without the surround:
//! 6.3 % and 2.9 %.)

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::calibrate::ExposureModel;
use super::response::{
    ANCHOR_CODES, CameraSamples, ChannelFit, InverseResponse, KNOTS, ObservationFilter, code_in,
    curve_from_knots, knot_basis, knots_of,
};
use super::{CODES, RadiometryError};

const NK: usize = KNOTS.len();

/// The knot held fixed during the solve (code 122.8): the scale gauge.
const GAUGE_KNOT: usize = 12;

/// Tunables of [`solve_joint`].
#[derive(Clone, Debug)]
pub(super) struct JointOptions {
    /// Rounds of (selection, weights) renewal.
    pub rounds: usize,
    /// Levenberg–Marquardt steps per round.
    pub steps: usize,
    /// Smoothness on the second differences of the knots' log code widths (relative to
    /// the generic curve's, see [`smoothness`]), relative to the data:
    /// λ² = smoothness² · observations / knots.
    pub smoothness: f64,
    /// The same on the second differences centred at the knots from [`TOP_KNOT`] up,
    /// where only a few pixels of a camera's images reach the codes.
    pub top_smoothness: f64,
    /// Prior standard deviation of a log exposure.
    pub prior_sigma: f64,
    /// Stop when no log exposure changes in a round by more than this many of its
    /// standard errors (see [`JointSolution::last_change_se`]).
    pub tolerance: f64,
}

/// What [`solve_joint`] found.
pub(super) struct JointSolution {
    /// Per camera of `data`, per channel; curves not yet rescaled to h(255) = 1.
    pub fits: Vec<[ChannelFit; 3]>,
    /// The exposure parameters (see [`ExposureModel`]).
    pub exposures: Vec<f64>,
    /// Their covariance.
    pub covariance: DMatrix<f64>,
    pub rounds: usize,
    pub converged: bool,
    /// Largest change of a log exposure in the last round.
    pub last_change: f64,
    /// The same in units of each exposure's standard error, taken with the other
    /// parameters held (`1/√(information + prior precision)`): no larger than the
    /// marginal standard error, so the test is the stricter one.
    pub last_change_se: f64,
}

/// Marks an [`Obs`] of one pixel.
const PIXEL: u8 = u8::MAX;

/// The noise (standard deviation, codes, quantisation removed) above which a zero signal's
/// mean code is its black level to a few thousandths of a code; below it the codes pile
/// up on the nearest integers (ISO50: about 0.2 codes of read noise).
const DITHERED_CODES: f64 = 0.45;

/// One counted observation: a pixel's code, or a standard's mean over its pixels.
#[derive(Clone, Copy)]
struct Obs {
    /// The pixel's code (a mean's rounded mean code, for reports only).
    z: u8,
    /// [`PIXEL`], or the standard's index in its cluster
    /// ([`StandardPixels`](super::response::StandardPixels)).
    standard: u8,
    /// Predicted code `h⁻¹(b + m·t·E)` at the round's start: where the code width that
    /// scales the residual is taken.
    zp: f32,
    slot: u8,
    k: u8,
    m: f32,
    w: f64,
}

/// The counted observations of one cluster in one channel.
struct Kept {
    group: u32,
    cluster: u32,
    obs: Vec<Obs>,
}

/// One camera-channel's curve parameters.
#[derive(Clone, Debug)]
struct Curve {
    l: Vec<f64>,
    /// Dark code per ISO slot, measured on the unlit surround.
    dark: Vec<f64>,
    /// Black level per ISO slot relative to the curve at the dark code:
    /// `b = h(dark code) + δ`.
    offset: Vec<f64>,
}

/// A table's value at a fractional code (linear interpolation).
fn at_code<T: Copy + Into<f64>>(table: &[T], z: f64) -> f64 {
    let z = z.clamp(0.0, (table.len() - 1) as f64);
    let i = (z.floor() as usize).min(table.len() - 2);
    let f = z - i as f64;
    table[i].into() * (1.0 - f) + table[i + 1].into() * f
}

impl Curve {
    /// Black levels per slot, `h(dark code) + δ`.
    fn black(&self, h: &[f64; CODES]) -> Vec<f64> {
        self.dark
            .iter()
            .zip(&self.offset)
            .map(|(&d, &o)| at_code(h, d) + o)
            .collect()
    }

    /// ∂b/∂ℓ per slot.
    fn black_derivative(&self, dh: &[[f64; NK]]) -> Vec<[f64; NK]> {
        self.dark
            .iter()
            .map(|&d| std::array::from_fn(|i| at_code(&dh.iter().map(|r| r[i]).collect::<Vec<f64>>(), d)))
            .collect()
    }
}

/// Code width `s(z)` of a curve (central difference).
fn width(h: &[f64; CODES], z: usize) -> f64 {
    let (lo, hi) = (z.saturating_sub(1), (z + 1).min(CODES - 1));
    ((h[hi] - h[lo]) / (hi - lo) as f64).max(1e-12)
}

/// Relative exposures `t[group][loop]` of one camera.
fn exposures_of(model: &ExposureModel, p: &[f64], data: &CameraSamples) -> Vec<Vec<f64>> {
    let c = usize::from(data.camera);
    data.groups
        .iter()
        .map(|g| {
            (0..data.loops)
                .map(|k| model.log_t(p, c, usize::from(g.flash), k).exp())
                .collect()
        })
        .collect()
}

/// Codes over which an observation's weight ramps from 0 to 1 above the noise floor
/// and below the clipping code.
const TAPER_CODES: f64 = 6.0;

/// Weight factor of an observation from its predicted code `zp`: 0 at or below the
/// noise floor and above `max`, rising linearly over [`TAPER_CODES`] from either end. A
/// continuous weight keeps the objective continuous when the predictions move between
/// rounds, where a hard cut switches observations in and out.
fn taper(zp: f64, floor: f64, max: f64) -> f64 {
    ((zp - floor) / TAPER_CODES)
        .min((max - zp) / TAPER_CODES)
        .clamp(0.0, 1.0)
}

/// Chooses the counted observations of every cluster and their weights from the
/// predicted codes at the current parameters.
fn select(
    data: &CameraSamples,
    ch: usize,
    curve: &Curve,
    t: &[Vec<f64>],
    filter: &ObservationFilter,
    sigma2: &[f64],
) -> Vec<Kept> {
    let (h, _) = curve_from_knots(&curve.l);
    let black = curve.black(&h);
    let xtab: Vec<[f64; CODES]> = black.iter().map(|&b| std::array::from_fn(|z| h[z] - b)).collect();
    let widths: [f64; CODES] = std::array::from_fn(|z| width(&h, z));
    let max = f64::from(filter.max_code);
    let mut out = Vec::new();
    for (ci, cl) in data.clusters.iter().enumerate() {
        let g = &data.groups[cl.group as usize];
        let tg = &t[cl.group as usize];
        // The cluster's signal from its observations well above the floor.
        let (mut num, mut den) = (0.0, 0.0);
        for st in &cl.standards {
            for k in (0..data.loops).filter(|&k| g.present[k]) {
                let slot = data.iso_slot[k];
                let (zm, top) = st.mean_code(k, ch);
                if top <= filter.max_code && zm > filter.floor_code[slot][ch] + ANCHOR_CODES {
                    let c = f64::from(st.multiplier) * tg[k];
                    let w = f64::from(st.pixels) / at_code(&widths, zm).powi(2);
                    num += w * c * (st.mean_of(&h, k, ch) - black[slot]);
                    den += w * c * c;
                }
            }
        }
        for (p, &m) in cl.multipliers.iter().enumerate() {
            for k in (0..data.loops).filter(|&k| g.present[k]) {
                let z = cl.codes[p * data.loops + k][ch];
                let slot = data.iso_slot[k];
                let zf = f64::from(z);
                if z < 255 && zf <= max && zf > filter.floor_code[slot][ch] + ANCHOR_CODES && m > 0.0 {
                    let c = f64::from(m) * tg[k];
                    let w = 1.0 / width(&h, usize::from(z)).powi(2);
                    num += w * c * xtab[slot][usize::from(z)];
                    den += w * c * c;
                }
            }
        }
        if den <= 0.0 || num <= 0.0 {
            continue;
        }
        let e = num / den;
        let mut obs = Vec::new();
        for (p, &m) in cl.multipliers.iter().enumerate() {
            if m <= 0.0 {
                continue;
            }
            for k in (0..data.loops).filter(|&k| g.present[k]) {
                let z = cl.codes[p * data.loops + k][ch];
                let slot = data.iso_slot[k];
                let zp = code_in(&xtab[slot], f64::from(m) * tg[k] * e);
                let taper = taper(zp, filter.floor_code[slot][ch], max);
                if z == 255 || taper <= 0.0 {
                    continue;
                }
                obs.push(Obs {
                    z,
                    standard: PIXEL,
                    zp: zp as f32,
                    slot: slot as u8,
                    k: k as u8,
                    m,
                    w: taper / sigma2[slot],
                });
            }
        }
        for (si, st) in cl.standards.iter().enumerate() {
            for k in (0..data.loops).filter(|&k| g.present[k]) {
                let slot = data.iso_slot[k];
                let (zm, top) = st.mean_code(k, ch);
                let zp = code_in(&xtab[slot], f64::from(st.multiplier) * tg[k] * e);
                // Where its single pixels count, the standard is observed through them. The
                // unlit surround (multiplier 0) counts where the noise dithers its codes.
                let taper = if st.multiplier == 0.0 {
                    if st.code_spread(k, ch) >= DITHERED_CODES {
                        1.0
                    } else {
                        0.0
                    }
                } else {
                    taper(zp, filter.mean_floor_code[slot][ch], max)
                        - taper(zp, filter.floor_code[slot][ch], max)
                };
                if top > filter.max_code || taper <= 0.0 {
                    continue;
                }
                obs.push(Obs {
                    z: zm.round() as u8,
                    standard: si as u8,
                    zp: zp as f32,
                    slot: slot as u8,
                    k: k as u8,
                    m: st.multiplier,
                    // The mean of `pixels` codes: its variance is σ²/pixels.
                    w: taper * f64::from(st.pixels) / sigma2[slot],
                });
            }
        }
        if obs.len() >= 2 {
            out.push(Kept {
                group: cl.group,
                cluster: ci as u32,
                obs,
            });
        }
    }
    out
}

/// Normal matrix and right-hand side.
type Normal = (DMatrix<f64>, DVector<f64>);

/// Normal equations (or only the objective) of one camera-channel.
struct Accumulated {
    objective: f64,
    /// Σ (r/s)² per ISO slot and the observation count per slot (for σ²).
    codes2: Vec<(f64, usize)>,
    /// Over the camera-channel's own parameters ([`Layout::local`]): its curve's, then
    /// every exposure parameter. A camera-channel touches no other curve, and a dense
    /// matrix of the whole problem per camera-channel cost more than the data.
    normal: Option<Normal>,
}

struct Layout {
    n_iso: usize,
    n_curve: usize,
    n: usize,
}

impl Layout {
    /// Parameters per camera-channel: the knots, then δ per ISO slot.
    fn per_curve(&self) -> usize {
        NK + self.n_iso
    }
    fn curve_offset(&self, cam: usize, ch: usize) -> usize {
        (cam * 3 + ch) * self.per_curve()
    }
    fn exposure(&self, e: usize) -> usize {
        self.n_curve + e
    }
    /// The global index of local parameter `l` of camera-channel `(cam, ch)`: its curve's
    /// parameters first, then the exposures.
    fn local(&self, cam: usize, ch: usize, l: usize) -> usize {
        if l < self.per_curve() {
            self.curve_offset(cam, ch) + l
        } else {
            self.exposure(l - self.per_curve())
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn accumulate(
    layout: &Layout,
    model: &ExposureModel,
    data: &CameraSamples,
    ch: usize,
    kept: &[Kept],
    curve: &Curve,
    p: &[f64],
    normal: bool,
) -> Accumulated {
    let (h, dh) = curve_from_knots(&curve.l);
    let black = curve.black(&h);
    let dblack = curve.black_derivative(&dh);
    let t = exposures_of(model, p, data);
    let c_cam = usize::from(data.camera);
    let mut objective = 0.0;
    let mut codes2 = vec![(0.0, 0usize); layout.n_iso];
    let n_local = layout.per_curve() + model.len();
    let mut mat = normal.then(|| {
        (
            DMatrix::<f64>::zeros(n_local, n_local),
            DVector::<f64>::zeros(n_local),
        )
    });
    // Local parameters: knots, black offsets δ, then the cluster's exposure parameters.
    let base = layout.per_curve();
    for kc in kept {
        let flash = usize::from(data.groups[kc.group as usize].flash);
        let tg = &t[kc.group as usize];
        // Code widths s = exp(ℓ(Zp)) at the predicted codes: r/s is the residual in codes.
        // At the observed code the width, and so the weight, would follow the
        // observation's own noise (a noise-lifted code has a wider step and counts less),
        // which biases E low by about (σ/x)²·d ln s²/d ln x, up to 1 % at the toe.
        let sw: Vec<(f64, [f64; NK])> = kc
            .obs
            .iter()
            .map(|o| {
                let b = knot_basis(f64::from(o.zp));
                let lz: f64 = b.iter().zip(&curve.l).map(|(a, v)| a * v).sum();
                (lz.exp(), b)
            })
            .collect();
        let cluster = &data.clusters[kc.cluster as usize];
        // h(Z) and ∂h(Z)/∂ℓ of each observation (means over a standard's pixels).
        let observed: Vec<(f64, [f64; NK])> = kc
            .obs
            .iter()
            .map(|o| {
                if o.standard == PIXEL {
                    (h[usize::from(o.z)], dh[usize::from(o.z)])
                } else {
                    cluster.standards[usize::from(o.standard)].mean_with_gradient(
                        &h,
                        &dh,
                        usize::from(o.k),
                        ch,
                    )
                }
            })
            .collect();
        let (mut num, mut den) = (0.0, 0.0);
        for ((o, (s, _)), (hz, _)) in kc.obs.iter().zip(&sw).zip(&observed) {
            let c = f64::from(o.m) * tg[usize::from(o.k)];
            let x = hz - black[usize::from(o.slot)];
            num += o.w * c * x / (s * s);
            den += o.w * c * c / (s * s);
        }
        let e = num / den;
        let mut exp_idx: Vec<usize> = Vec::new();
        let rows: Vec<Vec<usize>> = (0..data.loops).map(|k| model.row(c_cam, flash, k)).collect();
        for row in &rows {
            for &i in row {
                if !exp_idx.contains(&i) {
                    exp_idx.push(i);
                }
            }
        }
        let nl = base + exp_idx.len();
        let mut a = DMatrix::<f64>::zeros(nl, nl);
        let mut g = DVector::<f64>::zeros(nl);
        let mut ce = DVector::<f64>::zeros(nl);
        let mut ae = 0.0;
        let mut jrow = DVector::<f64>::zeros(nl);
        for ((o, (s, basis)), (hz, dhz)) in kc.obs.iter().zip(&sw).zip(&observed) {
            let slot = usize::from(o.slot);
            let c = f64::from(o.m) * tg[usize::from(o.k)];
            // Residual in codes: (h(Z) − b − c·E) / s(Z).
            let r = (hz - black[slot] - c * e) / s;
            objective += o.w * r * r;
            // The noise σ² per ISO is a single pixel's.
            if o.standard == PIXEL {
                codes2[slot].0 += r * r;
                codes2[slot].1 += 1;
            }
            if mat.is_none() {
                continue;
            }
            jrow.fill(0.0);
            for i in 0..NK {
                jrow[i] = (dhz[i] - dblack[slot][i]) / s - r * basis[i];
            }
            // ∂r/∂δ = −1/s.
            jrow[NK + slot] = -1.0 / s;
            for &pi in &rows[usize::from(o.k)] {
                let li = base + exp_idx.iter().position(|&x| x == pi).unwrap_or(0);
                jrow[li] -= c * e / s;
            }
            a.ger(o.w, &jrow, &jrow, 1.0);
            g.axpy(o.w * r, &jrow, 1.0);
            // ∂r/∂E = −c/s.
            ce.axpy(-o.w * c / s, &jrow, 1.0);
            ae += o.w * (c / s).powi(2);
        }
        if let Some((m, gg)) = mat.as_mut() {
            if ae > 0.0 {
                a.ger(-1.0 / ae, &ce, &ce, 1.0);
            }
            // The cluster's parameter li in the camera-channel's local numbering.
            let global = |li: usize| -> usize { if li < base { li } else { base + exp_idx[li - base] } };
            for i in 0..nl {
                let gi = global(i);
                gg[gi] += g[i];
                for j in 0..nl {
                    m[(gi, global(j))] += a[(i, j)];
                }
            }
        }
    }
    Accumulated {
        objective,
        codes2,
        normal: mat,
    }
}

/// The first knot (code 95.6) whose second difference takes the top smoothness: codes
/// above it are reached only by the brightest unclipped pixels of a camera, tens per
/// camera-channel in the mini rig's session, none above code 200 in the red channel of
/// three θ = 75° cameras.
const TOP_KNOT: usize = 11;

/// The knots' second differences `ℓ_{i−1} − 2ℓ_i + ℓ_{i+1}` (0 at the ends).
fn second_differences(l: &[f64]) -> Vec<f64> {
    (0..NK)
        .map(|i| {
            if i == 0 || i + 1 == NK {
                0.0
            } else {
                l[i - 1] - 2.0 * l[i] + l[i + 1]
            }
        })
        .collect()
}

/// Second-difference smoothness of the knots, `Σ_i λ_i² (d_i − d_i^ref)²` with `d_i` the
/// curve's second differences and `d^ref` those of the generic gamma curve (λ_i² from
/// `lambda2` below [`TOP_KNOT`], `lambda2_top` from it): objective, and its normal
/// equations added. The reference matters where the prior decides the shape: a
/// gamma-with-toe curve has a log code width convex in u (second differences from
/// about 0.009 near the toe to 0.001 at the top), and a pull to a straight line
/// flattens it, which tilts the top codes down.
fn smoothness(
    l: &[f64],
    reference: &[f64],
    (lambda2, lambda2_top): (f64, f64),
    co: usize,
    normal: Option<&mut (DMatrix<f64>, DVector<f64>)>,
) -> f64 {
    let mut obj = 0.0;
    let mut normal = normal;
    for i in 1..NK - 1 {
        let lambda2 = if i >= TOP_KNOT { lambda2_top } else { lambda2 };
        let d2 = l[i - 1] - 2.0 * l[i] + l[i + 1] - reference[i];
        obj += lambda2 * d2 * d2;
        if let Some((m, g)) = normal.as_deref_mut() {
            for (a, ca) in [(i - 1, 1.0), (i, -2.0), (i + 1, 1.0)] {
                g[co + a] += lambda2 * ca * d2;
                for (b, cb) in [(i - 1, 1.0), (i, -2.0), (i + 1, 1.0)] {
                    m[(co + a, co + b)] += lambda2 * ca * cb;
                }
            }
        }
    }
    obj
}

/// Standard deviation of the weak prior that holds a black offset δ at 0 where no data
/// reach it, full-scale units (the data fix δ to ~1e-5).
const OFFSET_PRIOR_SIGMA: f64 = 0.01;

/// The prior on the black offsets δ (at `o..o + δ.len()`): objective, and its normal
/// equations added.
fn offset_prior(delta: &[f64], o: usize, normal: Option<&mut (DMatrix<f64>, DVector<f64>)>) -> f64 {
    let precision = OFFSET_PRIOR_SIGMA.powi(-2);
    if let Some((m, g)) = normal {
        for (s, d) in delta.iter().enumerate() {
            m[(o + s, o + s)] += precision;
            g[o + s] += precision * d;
        }
    }
    delta.iter().map(|d| precision * d * d).sum()
}

/// Solves the joint problem from the generic curve and the nominal exposures.
pub(super) fn solve_joint(
    model: &ExposureModel,
    data: &[CameraSamples],
    filters: &[ObservationFilter],
    dark: &[Vec<[f64; 3]>],
    nominal: &[f64],
    options: &JointOptions,
) -> Result<JointSolution, RadiometryError> {
    let n_iso = model.iso_count;
    let n_curve = data.len() * 3 * (NK + n_iso);
    let layout = Layout {
        n_iso,
        n_curve,
        n: n_curve + model.len(),
    };
    let generic = InverseResponse::generic();
    let generic_knots = knots_of(&generic);
    let reference = second_differences(&generic_knots);
    let mut curves: Vec<[Curve; 3]> = dark
        .iter()
        .map(|d| {
            std::array::from_fn(|ch| Curve {
                l: generic_knots.clone(),
                dark: d.iter().map(|dc| dc[ch]).collect(),
                offset: vec![0.0; n_iso],
            })
        })
        .collect();
    let mut p = nominal.to_vec();
    let mut prior = nominal.to_vec();
    let prior_precision = options.prior_sigma.powi(-2);
    let mut sigma2: Vec<[Vec<f64>; 3]> = data
        .iter()
        .map(|_| std::array::from_fn(|_| vec![1.0; n_iso]))
        .collect();
    let pairs: Vec<(usize, usize)> = (0..data.len())
        .flat_map(|i| (0..3).map(move |ch| (i, ch)))
        .collect();

    let mut rounds = 0;
    let mut converged = false;
    let mut last_change = f64::INFINITY;
    let mut last_change_se = f64::INFINITY;
    let mut information = vec![0.0; model.len()];
    let mut final_m = DMatrix::<f64>::zeros(0, 0);
    let mut kept_all: Vec<Vec<Kept>> = Vec::new();
    while rounds < options.rounds {
        rounds += 1;
        let p_round = p.clone();
        kept_all = pairs
            .par_iter()
            .map(|&(i, ch)| {
                let t = exposures_of(model, &p, &data[i]);
                select(&data[i], ch, &curves[i][ch], &t, &filters[i], &sigma2[i][ch])
            })
            .collect();
        let lambda2: Vec<(f64, f64)> = kept_all
            .iter()
            .zip(&pairs)
            .map(|(k, &(i, _))| {
                // Observations in pixels: a standard's mean counts its pixels.
                let pixels: f64 = k
                    .iter()
                    .flat_map(|c| {
                        let cl = &data[i].clusters[c.cluster as usize];
                        c.obs.iter().map(move |o| {
                            match cl.standards.get(usize::from(o.standard)) {
                                // The surround counts once: it says nothing of the curve's shape.
                                Some(st) if st.multiplier > 0.0 => f64::from(st.pixels),
                                _ => 1.0,
                            }
                        })
                    })
                    .sum();
                let per_knot = pixels / NK as f64;
                (
                    options.smoothness.powi(2) * per_knot,
                    options.top_smoothness.powi(2) * per_knot,
                )
            })
            .collect();
        let evaluate =
            |curves: &[[Curve; 3]], p: &[f64], normal: bool| -> (f64, Option<Normal>, Vec<Accumulated>) {
                let parts: Vec<Accumulated> = pairs
                    .par_iter()
                    .enumerate()
                    .map(|(pi, &(i, ch))| {
                        let mut acc = accumulate(
                            &layout,
                            model,
                            &data[i],
                            ch,
                            &kept_all[pi],
                            &curves[i][ch],
                            p,
                            normal,
                        );
                        // Local numbering: the curve's knots at 0, its δ at NK.
                        acc.objective +=
                            smoothness(&curves[i][ch].l, &reference, lambda2[pi], 0, acc.normal.as_mut());
                        acc.objective += offset_prior(&curves[i][ch].offset, NK, acc.normal.as_mut());
                        acc
                    })
                    .collect();
                let mut total: f64 = parts.iter().map(|a| a.objective).sum();
                total += (0..p.len())
                    .map(|e| prior_precision * (p[e] - prior[e]).powi(2))
                    .sum::<f64>();
                let normal_sum = normal.then(|| {
                    let mut m = DMatrix::<f64>::zeros(layout.n, layout.n);
                    let mut g = DVector::<f64>::zeros(layout.n);
                    for (a, &(i, ch)) in parts.iter().zip(&pairs) {
                        if let Some((am, ag)) = &a.normal {
                            for r in 0..am.nrows() {
                                let gr = layout.local(i, ch, r);
                                g[gr] += ag[r];
                                for c in 0..am.ncols() {
                                    m[(gr, layout.local(i, ch, c))] += am[(r, c)];
                                }
                            }
                        }
                    }
                    (m, g)
                });
                (total, normal_sum, parts)
            };
        let (mut current, _, _) = evaluate(&curves, &p, false);
        let mut mu = 1e-4;
        for _ in 0..options.steps {
            let (_, normal, _) = evaluate(&curves, &p, true);
            let Some((mut m, mut g)) = normal else { break };
            for e in 0..model.len() {
                information[e] = m[(layout.exposure(e), layout.exposure(e))];
                let ie = layout.exposure(e);
                m[(ie, ie)] += prior_precision;
                g[ie] += prior_precision * (p[e] - prior[e]);
            }
            // Scale gauge: the knot at code 122.8 stays.
            for (i, ch) in pairs.iter().copied() {
                let gi = layout.curve_offset(i, ch) + GAUGE_KNOT;
                for j in 0..layout.n {
                    m[(gi, j)] = 0.0;
                    m[(j, gi)] = 0.0;
                }
                m[(gi, gi)] = 1.0;
                g[gi] = 0.0;
            }
            final_m = m.clone();
            let mut improved = false;
            for _ in 0..8 {
                let mut damped = m.clone();
                for d in 0..layout.n {
                    damped[(d, d)] += mu * m[(d, d)].max(1e-12);
                }
                let Some(chol) = damped.cholesky() else {
                    mu *= 10.0;
                    continue;
                };
                let step = chol.solve(&(-&g));
                let trial: Vec<[Curve; 3]> = curves
                    .iter()
                    .enumerate()
                    .map(|(i, cs)| {
                        std::array::from_fn(|ch| {
                            let co = layout.curve_offset(i, ch);
                            Curve {
                                l: (0..NK).map(|k| cs[ch].l[k] + step[co + k]).collect(),
                                dark: cs[ch].dark.clone(),
                                offset: (0..n_iso).map(|s| cs[ch].offset[s] + step[co + NK + s]).collect(),
                            }
                        })
                    })
                    .collect();
                let p_trial: Vec<f64> = (0..p.len()).map(|e| p[e] + step[layout.exposure(e)]).collect();
                let (v, _, _) = evaluate(&trial, &p_trial, false);
                if v.is_finite() && v <= current {
                    curves = trial;
                    p = p_trial;
                    current = v;
                    mu = (mu * 0.3).max(1e-9);
                    improved = true;
                    break;
                }
                mu *= 10.0;
            }
            if !improved {
                break;
            }
        }
        // Noise per camera, channel and ISO from the residuals, for the next round.
        let (_, _, parts) = evaluate(&curves, &p, false);
        for (pi, &(i, ch)) in pairs.iter().enumerate() {
            for (s2, &(sum, n)) in sigma2[i][ch].iter_mut().zip(&parts[pi].codes2) {
                if n > 20 {
                    *s2 = (sum / n as f64).max(0.05);
                }
            }
        }
        prior = super::calibrate::hierarchical_prior(model, nominal, &p, &information, 1.0);
        last_change = p
            .iter()
            .zip(&p_round)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        last_change_se = (0..p.len())
            .map(|e| (p[e] - p_round[e]).abs() * (information[e] + prior_precision).sqrt())
            .fold(0.0, f64::max);
        if last_change_se < options.tolerance && rounds >= 2 {
            converged = true;
            break;
        }
    }
    // Exposure covariance: the exposure block of the inverse normal matrix.
    let covariance = match final_m.clone().cholesky() {
        Some(chol) => {
            let inv = chol.inverse();
            DMatrix::from_fn(model.len(), model.len(), |a, b| {
                inv[(layout.exposure(a), layout.exposure(b))]
            })
        }
        None => DMatrix::from_element(model.len(), model.len(), f64::NAN),
    };
    let fits = (0..data.len())
        .map(|i| {
            std::array::from_fn(|ch| {
                let pi = i * 3 + ch;
                let curve = &curves[i][ch];
                let (h, _) = curve_from_knots(&curve.l);
                let kept = &kept_all[pi];
                let acc = accumulate(&layout, model, &data[i], ch, kept, curve, &p, false);
                let black = curve.black(&h);
                let mut fit = ChannelFit::start(InverseResponse { h }, black, data[i].clusters.len());
                fit.knots = curve.l.clone();
                fit.rss = acc.objective;
                fit.rss_codes = acc.codes2.iter().map(|c| c.0).sum();
                fit.observations = kept.iter().map(|k| k.obs.len()).sum();
                fit
            })
        })
        .collect();
    Ok(JointSolution {
        fits,
        exposures: p,
        covariance,
        rounds,
        converged,
        last_change,
        last_change_se,
    })
}
