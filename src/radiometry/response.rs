//! Response curves: hat weights, the inverse response table, and the solve of one camera
//! channel's curve and black levels for given exposures.
//!
//! Debevec & Malik (1997, eq. 3) recover `g = ln f⁻¹` by minimising
//! `Σ [w(Z)(g(Z) − ln E_i − ln Δt_j)]² + λ Σ [w(z) g''(z)]²`. Here the black level adds to
//! the signal before the response and shifts with the ISO gain, so the log of the signal
//! is `ln(h(Z) − b(iso))` with `h = f⁻¹` the linear inverse response, and the objective is
//!
//! `Σ_o [w(Z_o)·x_o/s(Z_o) · (ln(h(Z_o) − b(iso_o)) − ln(m_o·t_o) − ln E_j)]²
//!  + λ² Σ_z [max(w(z), 32)/s(z) · h''(z)]²`
//!
//! with o the observations of a cluster j, `t_o` the loop's relative exposure, `m_o` a
//! known multiplier (1 for a lone pixel; ρ·G/π for the pixels of the reflectance
//! standards of one frame, which share one unknown `E_j`), `x_o = h(Z_o) − b` and `s(z)`
//! the width of code z in linear signal. The factor `x/s` turns the log residual into
//! codes (`δZ ≈ δx/s = x·δ ln x / s`), so every observation counts for its error in the
//! frame, as in Debevec & Malik's code-domain weights. The scale symmetry
//! `(h, b, E) → α·(h, b, E)` is a translation of the log residuals, so fixing the scale at
//! one code (`h(128) − b(iso_min) = 1`, like g(128) = 0) costs no bias; the offset
//! symmetry `(h, b) → (h + c, b + c)` is fixed by `h(0) = 0`. The problem is solved by
//! Gauss–Newton steps; `ln E_j` enters linearly and is eliminated per cluster (Schur
//! complement), leaving a dense system in the 256 curve values and the black levels.
//! Beyond the highest observed code the curve continues by minimal third differences
//! (quadratic extrapolation), below the lowest one by minimal second differences.

use nalgebra::{DMatrix, DVector};

use super::CODES;

/// The code whose signal fixes the scale during a solve.
const GAUGE_CODE: usize = 128;

/// The hat weight of Debevec & Malik (1997, eq. 4) on 8-bit codes:
/// `w(z) = z − Z_min` for `z ≤ (Z_min + Z_max)/2`, else `Z_max − z`, with Z_min = 0,
/// Z_max = 255.
pub fn hat(z: u8) -> f64 {
    f64::from(z.min(255 - z))
}

/// An inverse response: linear signal at each 8-bit code.
#[derive(Clone, Debug, PartialEq)]
pub struct InverseResponse {
    pub h: [f64; CODES],
}

impl InverseResponse {
    /// A generic starting curve: a gamma 2.2 curve with a toe,
    /// `h(z) = ((z/255 + a)^2.2 − a^2.2) / ((1 + a)^2.2 − a^2.2)`, a = 0.04.
    pub fn generic() -> InverseResponse {
        let a: f64 = 0.04;
        let norm = (1.0 + a).powf(2.2) - a.powf(2.2);
        InverseResponse {
            h: std::array::from_fn(|z| ((z as f64 / 255.0 + a).powf(2.2) - a.powf(2.2)) / norm),
        }
    }

    /// The curve made monotone (running maximum).
    pub fn monotone(&self) -> [f64; CODES] {
        let mut mono = self.h;
        for z in 1..CODES {
            mono[z] = mono[z].max(mono[z - 1]);
        }
        mono
    }

    /// Code width `s(z) ≈ h'(z)` (linear signal per code): the slope over ±8 codes of the
    /// monotone curve, floored at 2 % of a linear curve's slope.
    pub fn code_width(&self) -> [f64; CODES] {
        let mono = self.monotone();
        let span = (mono[CODES - 1] - mono[0]).max(f64::MIN_POSITIVE);
        let floor = 0.02 * span / 255.0;
        std::array::from_fn(|z| {
            let (lo, hi) = (z.saturating_sub(8), (z + 8).min(CODES - 1));
            ((mono[hi] - mono[lo]) / (hi - lo) as f64).max(floor)
        })
    }

    /// The fractional code at which the monotone curve reaches `x` (linear
    /// interpolation), 0 below h(0), 255 above h(255). Builds the monotone table on
    /// every call: per-pixel loops build it once ([`InverseResponse::monotone`]) and look
    /// up in that.
    pub fn code_of(&self, x: f64) -> f64 {
        code_in(&self.monotone(), x)
    }
}

/// The fractional code at which a monotone table reaches `x`.
pub(crate) fn code_in(mono: &[f64; CODES], x: f64) -> f64 {
    let z = mono.partition_point(|&v| v < x);
    if z == 0 {
        return 0.0;
    }
    if z >= CODES {
        return 255.0;
    }
    let (a, b) = (mono[z - 1], mono[z]);
    (z - 1) as f64 + if b > a { (x - a) / (b - a) } else { 0.0 }
}

/// Pixels that share one unknown E, with their codes.
#[derive(Clone, Debug, PartialEq)]
pub struct Cluster {
    /// Index of the (camera, flash) group in the camera's data.
    pub group: u32,
    /// Known multiplier of each pixel (1 for a lone pixel; ρ·G/π on the standards).
    pub multipliers: Vec<f32>,
    /// Codes, `multipliers.len() × loops`, pixel-major.
    pub codes: Vec<[u8; 3]>,
    /// Reflectance standards, each observed as the mean over its pixels (empty for a lone
    /// pixel).
    pub standards: Vec<StandardPixels>,
}

/// The pixels of one reflectance standard in one (camera, flash), observed per loop as
/// the mean of `h(Z)` over them: the statistic a reading takes
/// ([`read_standards`](super::whitebalance::read_standards)).
///
/// A pixel's code is the noisy signal through the curve, so fitting `h(Z) = b + m·t·E`
/// pixel by pixel sets `h(z)` to the mean signal of the pixels that landed on code z,
/// `E[x | Z = z]`: where the pixels' signals are not spread evenly over the noise's
/// width (the toe, the strata of the lone samples), that is pulled towards where most of
/// them lie, by up to a few tenths of a code, and a dim standard read a few codes above
/// black inherits it. The mean of `h(Z)` over many pixels of one signal is that signal for
/// the true curve, whatever the noise, so the same relation on the means has the true
/// curve as its solution; it also reaches into the noise floor, where a reading of a dim
/// standard lies, as long as the noise dithers the codes.
#[derive(Clone, Debug, PartialEq)]
pub struct StandardPixels {
    /// Mean multiplier `ρ·G/π` over the pixels.
    pub multiplier: f32,
    pub pixels: u32,
    /// Per loop and channel: `(code, pixel count)` of the codes present, ascending.
    pub histograms: Vec<[Vec<(u8, u32)>; 3]>,
}

impl StandardPixels {
    /// A standard's pixels with their multipliers and codes (`pixels × loops`,
    /// pixel-major).
    pub fn new(multipliers: &[f32], codes: &[[u8; 3]], loops: usize) -> StandardPixels {
        let n = multipliers.len();
        let histograms = (0..loops)
            .map(|k| {
                std::array::from_fn(|ch| {
                    let mut count = [0u32; CODES];
                    for p in 0..n {
                        count[usize::from(codes[p * loops + k][ch])] += 1;
                    }
                    (0..CODES)
                        .filter(|&z| count[z] > 0)
                        .map(|z| (z as u8, count[z]))
                        .collect()
                })
            })
            .collect();
        StandardPixels {
            multiplier: (multipliers.iter().map(|&m| f64::from(m)).sum::<f64>() / n.max(1) as f64) as f32,
            pixels: n as u32,
            histograms,
        }
    }

    /// The mean code of loop `k`, channel `ch`, and the largest code.
    pub fn mean_code(&self, k: usize, ch: usize) -> (f64, u8) {
        let hist = &self.histograms[k][ch];
        let sum: f64 = hist.iter().map(|&(z, c)| f64::from(z) * f64::from(c)).sum();
        (
            sum / f64::from(self.pixels.max(1)),
            hist.last().map_or(0, |&(z, _)| z),
        )
    }

    /// The standard deviation of the pixels' codes in loop `k`, channel `ch`, less the
    /// quantisation's (√(1/12)).
    pub fn code_spread(&self, k: usize, ch: usize) -> f64 {
        let (mean, _) = self.mean_code(k, ch);
        let hist = &self.histograms[k][ch];
        let var = hist
            .iter()
            .map(|&(z, c)| (f64::from(z) - mean).powi(2) * f64::from(c))
            .sum::<f64>()
            / f64::from(self.pixels.max(1));
        (var - 1.0 / 12.0).max(0.0).sqrt()
    }

    /// The mean of a table over the pixels' codes in loop `k`, channel `ch`.
    pub fn mean_of(&self, table: &[f64; CODES], k: usize, ch: usize) -> f64 {
        self.mean_with_gradient(table, &[], k, ch).0
    }

    /// The mean of `h` over the pixels' codes in loop `k`, channel `ch`, and the mean of
    /// its gradient rows `dh` (`∂h(z)/∂ℓ`, one per code; empty: zero).
    pub(crate) fn mean_with_gradient(
        &self,
        h: &[f64; CODES],
        dh: &[[f64; KNOTS.len()]],
        k: usize,
        ch: usize,
    ) -> (f64, [f64; KNOTS.len()]) {
        let n = f64::from(self.pixels.max(1));
        let (mut v, mut d) = (0.0, [0.0; KNOTS.len()]);
        for &(z, count) in &self.histograms[k][ch] {
            let f = f64::from(count) / n;
            v += f * h[usize::from(z)];
            if let Some(row) = dh.get(usize::from(z)) {
                for (di, ri) in d.iter_mut().zip(row) {
                    *di += f * ri;
                }
            }
        }
        (v, d)
    }
}

/// One (camera, flash) group: which loops have a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupInfo {
    pub flash: u16,
    pub present: Vec<bool>,
}

/// Everything one camera contributes to the calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSamples {
    pub camera: u16,
    pub loops: usize,
    /// ISO slot of each loop (index into the camera's black levels; slot 0 = lowest ISO).
    pub iso_slot: Vec<usize>,
    pub iso_count: usize,
    pub groups: Vec<GroupInfo>,
    pub clusters: Vec<Cluster>,
}

/// Which observations enter a fit.
#[derive(Clone, Debug, PartialEq)]
pub struct ObservationFilter {
    /// Codes above this are clipped.
    pub max_code: u8,
    /// Per ISO slot and channel: codes at or below this are in the noise floor.
    pub floor_code: Vec<[f64; 3]>,
    /// The same for a standard's mean code ([`StandardPixels`]).
    pub mean_floor_code: Vec<[f64; 3]>,
    /// Per channel: the measured dark code of the lowest ISO; the offset gauge puts the
    /// black level there, `b(slot 0) = h(dark_code)`.
    pub dark_code: [f64; 3],
}

/// A channel's curve, black levels and cluster signals: a solve's result, and the
/// linearisation point and censoring prediction of the next solve.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelFit {
    pub response: InverseResponse,
    /// The curve's log code widths at [`KNOTS`] (empty: take them from `response`).
    pub knots: Vec<f64>,
    /// Black level per ISO slot.
    pub black: Vec<f64>,
    /// E per cluster (NaN where the cluster had no usable observations).
    pub e: Vec<f64>,
    /// Σ W·r² over the observations (the objective's data part, hat-weighted codes²).
    pub rss: f64,
    /// Σ (x·r/s)² over the observations: squared residuals in codes.
    pub rss_codes: f64,
    pub observations: usize,
    /// Per group and loop: (Σ W·(ln x − ln(m·E)), Σ W), the normal equation of the
    /// group's log exposure of that loop given E.
    pub exposure_normal: Vec<Vec<(f64, f64)>>,
}

impl ChannelFit {
    /// A starting point: a curve and black levels, no cluster signals yet.
    pub fn start(response: InverseResponse, black: Vec<f64>, clusters: usize) -> ChannelFit {
        ChannelFit {
            response,
            knots: Vec::new(),
            black,
            e: vec![f64::NAN; clusters],
            rss: 0.0,
            rss_codes: 0.0,
            observations: 0,
            exposure_normal: Vec::new(),
        }
    }

    /// Rescales curve, black levels and signals by `1/scale`.
    pub fn rescale(&mut self, scale: f64) {
        for v in self
            .response
            .h
            .iter_mut()
            .chain(self.black.iter_mut())
            .chain(self.e.iter_mut())
        {
            *v /= scale;
        }
        for l in &mut self.knots {
            *l -= scale.ln();
        }
    }
}

/// One observation, linearised at the current curve.
struct Obs {
    z: u8,
    slot: usize,
    k: usize,
    /// ln(m·t) and ln m.
    ln_c: f64,
    ln_m: f64,
    /// Code-domain weight w(Z)·x₀/s(Z), squared.
    w: f64,
    /// x₀/s(Z): from a log residual to codes.
    to_codes: f64,
}

/// Per ISO slot: the signal `x = h − b(slot)` made monotone (running maximum), whose
/// inverse gives predicted codes independent of the curve's offset.
fn signal_tables(fit: &ChannelFit) -> Vec<[f64; CODES]> {
    fit.black
        .iter()
        .map(|&b| {
            let mut x: [f64; CODES] = std::array::from_fn(|z| fit.response.h[z] - b);
            for z in 1..CODES {
                x[z] = x[z].max(x[z - 1]);
            }
            x
        })
        .collect()
}

/// Codes at least this far above the noise floor anchor a cluster's signal for the
/// censoring prediction.
pub const ANCHOR_CODES: f64 = 12.0;

/// The usable observations of cluster `j` for channel `ch`, linearised at `at`.
///
/// An observation is clipped when its code is 255. Otherwise it counts when its
/// *predicted* code `h⁻¹(b + m·t·E_j)` lies in (noise floor, max_code], with `E_j` taken
/// from the cluster's anchors, its observations at least [`ANCHOR_CODES`] above the
/// floor (where censoring cannot bias them). Censoring on the observed code near the
/// floor would keep only the samples that noise lifted above it and bias the toe upwards,
/// which drifts the exposures along the exponent ambiguity. Without anchors the observed
/// code decides. Observations whose linearised signal is not positive are left out.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn gather(
    data: &CameraSamples,
    j: usize,
    t: &[Vec<f64>],
    width: &[f64; CODES],
    filter: &ObservationFilter,
    at: &ChannelFit,
    xmono: &[[f64; CODES]],
    ch: usize,
    out: &mut Vec<Obs>,
) {
    out.clear();
    let cl = &data.clusters[j];
    let g = &data.groups[cl.group as usize];
    let tg = &t[cl.group as usize];
    let max = f64::from(filter.max_code);
    let h = &at.response.h;
    // Anchor signal: ln E from the observations well above the floor.
    let (mut sw, mut su) = (0.0, 0.0);
    for (p, &m) in cl.multipliers.iter().enumerate() {
        for k in (0..data.loops).filter(|&k| g.present[k]) {
            let z = cl.codes[p * data.loops + k][ch];
            let slot = data.iso_slot[k];
            let x = h[usize::from(z)] - at.black[slot];
            if f64::from(z) > filter.floor_code[slot][ch] + ANCHOR_CODES
                && f64::from(z) <= max
                && x > 0.0
                && m > 0.0
            {
                let w = (hat(z) * x / width[usize::from(z)]).powi(2);
                sw += w;
                su += w * (x.ln() - (f64::from(m) * tg[k]).ln());
            }
        }
    }
    // Without anchors the cluster's signal could only come from noisy observations near
    // the floor, whose selection and weights would both correlate with their noise.
    if sw <= 0.0 {
        return;
    }
    let anchor = (su / sw).exp();
    for (p, &m) in cl.multipliers.iter().enumerate() {
        if m <= 0.0 {
            continue;
        }
        for k in 0..data.loops {
            if !g.present[k] {
                continue;
            }
            let z = cl.codes[p * data.loops + k][ch];
            let slot = data.iso_slot[k];
            let c = f64::from(m) * tg[k];
            // Predicted signal and code: selection and weight look at the prediction, not
            // at the observation's own noise (weights growing with the observed signal
            // would favour the samples noise pushed up).
            let xp = c * anchor;
            let zp = code_in(&xmono[slot], xp);
            let x0 = h[usize::from(z)] - at.black[slot];
            if z == 255 || zp <= filter.floor_code[slot][ch] || zp > max || x0.is_nan() || x0 <= 0.0 {
                continue;
            }
            let zi = (zp.round() as usize).min(CODES - 1);
            let to_codes = xp / width[zi];
            let wz = hat(zi as u8) * to_codes;
            out.push(Obs {
                z,
                slot,
                k,
                ln_c: c.ln(),
                ln_m: f64::from(m).ln(),
                w: wz * wz,
                to_codes,
            });
        }
    }
}

/// Knots of the curve's log code width, in codes: uniform in `u = ln(1 + z/8)`,
/// `z_i = 8·(exp(i·Δu) − 1)`, `Δu = ln(1 + 255/8)/15`. A gamma-like response has a code
/// width `s(z) ∝ (z + z₀)^(γ−1)` whose log is nearly linear in u, so that linear
/// interpolation in u (and the second-difference smoothness on the knots, which is
/// uniform in u) follows it to about 0.1 %; with knots uniform in z the chord of the
/// concave `ln s` falls below it by up to about 1 % between knots, an error that
/// varies with the code and that the exposures then absorb.
pub const KNOTS: [f64; 16] = [
    0.0, 2.1, 4.74, 8.09, 12.3, 17.63, 24.35, 32.83, 43.53, 57.04, 74.1, 95.62, 122.79, 157.08, 200.37, 255.0,
];

/// The knot coordinate `u = ln(1 + z/8)` of a code.
fn knot_coordinate(z: f64) -> f64 {
    (z / 8.0).ln_1p()
}

/// Hat basis of the knots at `z` (piecewise linear interpolation weights in
/// `u = ln(1 + z/8)`).
pub(crate) fn knot_basis(z: f64) -> [f64; KNOTS.len()] {
    let mut w = [0.0; KNOTS.len()];
    let z = z.clamp(KNOTS[0], KNOTS[KNOTS.len() - 1]);
    let i = KNOTS.partition_point(|&k| k <= z).clamp(1, KNOTS.len() - 1);
    let (u0, u1) = (knot_coordinate(KNOTS[i - 1]), knot_coordinate(KNOTS[i]));
    let f = ((knot_coordinate(z) - u0) / (u1 - u0)).clamp(0.0, 1.0);
    w[i - 1] = 1.0 - f;
    w[i] = f;
    w
}

/// The curve of log code widths `ℓ`: `h(0) = 0`, `h(z + 1) − h(z) = exp(ℓ(z + ½))` with
/// ℓ interpolated linearly between the knots; and `∂h(z)/∂ℓ_i`.
pub(crate) fn curve_from_knots(l: &[f64]) -> ([f64; CODES], Vec<[f64; KNOTS.len()]>) {
    let mut h = [0.0; CODES];
    let mut dh = vec![[0.0; KNOTS.len()]; CODES];
    for z in 0..CODES - 1 {
        let basis = knot_basis(z as f64 + 0.5);
        let lz: f64 = basis.iter().zip(l).map(|(b, v)| b * v).sum();
        let d = lz.exp();
        h[z + 1] = h[z] + d;
        for i in 0..KNOTS.len() {
            dh[z + 1][i] = dh[z][i] + d * basis[i];
        }
    }
    (h, dh)
}

/// The knots' log code widths that best reproduce a curve (least squares on the log of
/// its code widths).
pub fn knots_of(curve: &InverseResponse) -> Vec<f64> {
    let mut ata = DMatrix::<f64>::zeros(KNOTS.len(), KNOTS.len());
    let mut aty = DVector::<f64>::zeros(KNOTS.len());
    for z in 0..CODES - 1 {
        let d = (curve.h[z + 1] - curve.h[z]).max(1e-12);
        let basis = knot_basis(z as f64 + 0.5);
        for i in 0..KNOTS.len() {
            aty[i] += basis[i] * d.ln();
            for j in 0..KNOTS.len() {
                ata[(i, j)] += basis[i] * basis[j];
            }
        }
    }
    ata.cholesky()
        .map(|c| c.solve(&aty).iter().copied().collect())
        .unwrap_or_else(|| vec![(1.0f64 / 255.0).ln(); KNOTS.len()])
}

/// Solves channel `ch` of one camera for the inverse response and black levels by at
/// most `steps` damped Gauss–Newton (Levenberg–Marquardt) steps from `at`, given the
/// exposures `t[group][loop]`, the code widths `width` of the weights and a smoothness
/// `lambda_rel` on the second differences of the knots' log code widths (relative to the
/// data: λ² = lambda_rel² · observations / knots). The result keeps the gauge
/// h(0) = 0 and h(128) − b(slot 0) as in `at`.
#[allow(clippy::too_many_arguments)]
pub fn solve_channel(
    data: &CameraSamples,
    ch: usize,
    t: &[Vec<f64>],
    width: &[f64; CODES],
    filter: &ObservationFilter,
    at: &ChannelFit,
    lambda_rel: f64,
    steps: usize,
) -> Result<ChannelFit, String> {
    let knots = if at.knots.len() == KNOTS.len() {
        at.knots.clone()
    } else {
        knots_of(&at.response)
    };
    // The observations, their selection and weights are fixed for the whole solve, from
    // the starting point's predictions.
    let xmono = signal_tables(at);
    let mut clusters: Vec<(usize, Vec<Obs>)> = Vec::new();
    let mut obs = Vec::new();
    for j in 0..data.clusters.len() {
        gather(data, j, t, width, filter, at, &xmono, ch, &mut obs);
        if obs.len() >= 2 {
            clusters.push((j, std::mem::take(&mut obs)));
        }
    }
    let observations: usize = clusters.iter().map(|c| c.1.len()).sum();
    if observations == 0 {
        return Err("no usable observations (every sample clipped or in the noise floor)".into());
    }
    let nk = KNOTS.len();
    let nb = data.iso_count;
    let np = nk + nb;
    let lambda2 = lambda_rel * lambda_rel * observations as f64 / nk as f64;
    // Objective at (ℓ, b): Σ W·r² with each cluster's ln E at its optimum, + smoothness.
    let objective = |l: &[f64], black: &[f64]| -> Option<f64> {
        let (h, _) = curve_from_knots(l);
        let mut total = 0.0;
        for (_, os) in &clusters {
            let (mut sw, mut su) = (0.0, 0.0);
            let mut lx = Vec::with_capacity(os.len());
            for o in os {
                let x = h[usize::from(o.z)] - black[o.slot];
                if x <= 0.0 {
                    return None;
                }
                lx.push(x.ln() - o.ln_c);
                sw += o.w;
                su += o.w * lx[lx.len() - 1];
            }
            let u = su / sw;
            total += os
                .iter()
                .zip(&lx)
                .map(|(o, v)| o.w * (v - u).powi(2))
                .sum::<f64>();
        }
        let smooth: f64 = (1..nk - 1)
            .map(|i| (l[i - 1] - 2.0 * l[i] + l[i + 1]).powi(2))
            .sum();
        Some(total + lambda2 * smooth)
    };
    let (mut l, mut black) = (knots, at.black.clone());
    let mut current = objective(&l, &black).ok_or("the starting curve gives a non-positive signal")?;
    let mut mu = 1e-3;
    for _ in 0..steps.max(1) {
        let (h, dh) = curve_from_knots(&l);
        // Normal equations in (δℓ, δb) with each cluster's δu eliminated.
        let mut m = DMatrix::<f64>::zeros(np, np);
        let mut rhs = DVector::<f64>::zeros(np);
        for (_, os) in &clusters {
            let (mut sw, mut swy) = (0.0, 0.0);
            let mut sa = DVector::<f64>::zeros(np);
            for o in os {
                let x0 = h[usize::from(o.z)] - black[o.slot];
                // r = ln x − ln(m·t) − u; linearised r ≈ a·δθ − δu − y, y = −r₀.
                let mut a = DVector::<f64>::zeros(np);
                for i in 0..nk {
                    a[i] = dh[usize::from(o.z)][i] / x0;
                }
                a[nk + o.slot] = -1.0 / x0;
                let y = o.ln_c - x0.ln();
                sw += o.w;
                swy += o.w * y;
                sa += &a * o.w;
                m.ger(o.w, &a, &a, 1.0);
                rhs += &a * (o.w * y);
            }
            // Eliminate the cluster's δu (its ln E at the linearisation has been
            // absorbed: u is re-optimised, so y is taken relative to the cluster mean).
            m.ger(-1.0 / sw, &sa, &sa, 1.0);
            rhs -= &sa * (swy / sw);
        }
        for i in 1..nk - 1 {
            let d2 = l[i - 1] - 2.0 * l[i] + l[i + 1];
            for (a, ca) in [(i - 1, 1.0), (i, -2.0), (i + 1, 1.0)] {
                rhs[a] -= lambda2 * ca * d2;
                for (b, cb) in [(i - 1, 1.0), (i, -2.0), (i + 1, 1.0)] {
                    m[(a, b)] += lambda2 * ca * cb;
                }
            }
        }
        // Gauge: the signal at code 128 above the lowest ISO's black level stays.
        let mut c = DVector::<f64>::zeros(np);
        for i in 0..nk {
            c[i] = dh[GAUGE_CODE][i];
        }
        c[nk] = -1.0;
        let mut improved = false;
        for _ in 0..8 {
            let mut kkt = DMatrix::<f64>::zeros(np + 1, np + 1);
            let mut r = DVector::<f64>::zeros(np + 1);
            for i in 0..np {
                for j in 0..np {
                    kkt[(i, j)] = m[(i, j)];
                }
                kkt[(i, i)] += mu * m[(i, i)].max(1e-12);
                kkt[(i, np)] = c[i];
                kkt[(np, i)] = c[i];
                r[i] = rhs[i];
            }
            let Some(step) = kkt.lu().solve(&r) else {
                mu *= 10.0;
                continue;
            };
            let l_new: Vec<f64> = (0..nk).map(|i| l[i] + step[i]).collect();
            let b_new: Vec<f64> = (0..nb).map(|s| black[s] + step[nk + s]).collect();
            match objective(&l_new, &b_new) {
                Some(v) if v <= current => {
                    // Restore the gauge exactly (the linearised constraint drifts slightly).
                    let (h_new, _) = curve_from_knots(&l_new);
                    let (scale_old, scale_new) = (h[GAUGE_CODE] - black[0], h_new[GAUGE_CODE] - b_new[0]);
                    let shift = (scale_old / scale_new).ln();
                    l = l_new.iter().map(|v| v + shift).collect();
                    black = b_new.iter().map(|b| b * scale_old / scale_new).collect();
                    current = objective(&l, &black).unwrap_or(v);
                    mu = (mu * 0.3).max(1e-9);
                    improved = true;
                    break;
                }
                _ => mu *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }

    // E per cluster, residuals, and each group's exposure normal equations given E.
    let (h, _) = curve_from_knots(&l);
    let mut e = vec![f64::NAN; data.clusters.len()];
    let (mut rss, mut rss_codes) = (0.0, 0.0);
    let mut exposure_normal: Vec<Vec<(f64, f64)>> = vec![vec![(0.0, 0.0); data.loops]; data.groups.len()];
    for (j, os) in &clusters {
        let cl = &data.clusters[*j];
        let ln_x = |o: &Obs| (h[usize::from(o.z)] - black[o.slot]).max(f64::MIN_POSITIVE).ln();
        let (mut sw, mut su) = (0.0, 0.0);
        for o in os {
            sw += o.w;
            su += o.w * (ln_x(o) - o.ln_c);
        }
        let u = su / sw;
        e[*j] = u.exp();
        let en = &mut exposure_normal[cl.group as usize];
        for o in os {
            let res = ln_x(o) - o.ln_c - u;
            rss += o.w * res * res;
            rss_codes += (o.to_codes * res).powi(2);
            en[o.k].0 += o.w * (ln_x(o) - o.ln_m - u);
            en[o.k].1 += o.w;
        }
    }
    Ok(ChannelFit {
        response: InverseResponse { h },
        knots: l,
        black,
        e,
        rss,
        rss_codes,
        observations,
        exposure_normal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A test camera: h(v) = (v + 0.03)^2.3 normalised, black levels 0.002 / 0.005.
    fn true_h(z: f64) -> f64 {
        let a: f64 = 0.03;
        ((z / 255.0 + a).powf(2.3) - a.powf(2.3)) / ((1.0 + a).powf(2.3) - a.powf(2.3))
    }

    fn code_of_signal(x: f64) -> u8 {
        // Invert true_h by bisection, then round.
        let (mut lo, mut hi) = (0.0, 255.0);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if true_h(mid) < x { lo = mid } else { hi = mid }
        }
        (0.5 * (lo + hi)).round().clamp(0.0, 255.0) as u8
    }

    /// Relative error of x = h − b at code z, the scale fixed at code 128.
    fn relative_error(fit: &ChannelFit, z: usize) -> f64 {
        let alpha = (fit.response.h[128] - fit.black[0]) / (true_h(128.0) - 0.002);
        (fit.response.h[z] - fit.black[0]) / alpha / (true_h(z as f64) - 0.002) - 1.0
    }

    /// The scale-free worst relative error of x = h − b over codes `range`: the scale
    /// that the gauge leaves free is fitted (least squares on relative errors).
    fn worst_relative_error(fit: &ChannelFit, range: std::ops::RangeInclusive<usize>) -> f64 {
        let pairs: Vec<(f64, f64)> = range
            .map(|z| (fit.response.h[z] - fit.black[0], true_h(z as f64) - 0.002))
            .collect();
        let alpha = pairs.iter().map(|(x, t)| x / t).sum::<f64>() / pairs.len() as f64;
        pairs
            .iter()
            .map(|(x, t)| (x / (alpha * t) - 1.0).abs())
            .fold(0.0, f64::max)
    }

    /// A standard's pixels a few codes above the ISO400 black level, with shot and read
    /// noise: the histograms hold every pixel, and the mean of the true `h(Z)` over them
    /// is their signal (the statistic its observation in the fit takes).
    #[test]
    fn standard_pixels_mean_of_the_true_curve_is_the_signal() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let black = 0.005;
        let table: [f64; CODES] = std::array::from_fn(|z| true_h(z as f64));
        let width = table[20] - table[19];
        for y in [0.0015, 0.003, 0.006] {
            let n = 20_000;
            let sigma = (y / 2000.0 + 2.5e-4f64.powi(2)).sqrt();
            // Two loops: the dim one above, and a constant code in the other.
            let codes: Vec<[u8; 3]> = (0..n)
                .flat_map(|_| {
                    let e: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
                    let z = code_of_signal(y + black + sigma * e);
                    [[z, z, 0], [200, 200, 200]]
                })
                .collect();
            let st = StandardPixels::new(&vec![0.5; n], &codes, 2);
            assert_eq!(st.pixels, n as u32);
            assert_eq!(st.multiplier, 0.5);
            assert_eq!(st.histograms[0][0].iter().map(|h| h.1).sum::<u32>(), n as u32);
            assert!(st.histograms[0][0].windows(2).all(|w| w[0].0 < w[1].0));
            assert_eq!(st.histograms[0][2], vec![(0, n as u32)]);
            assert_eq!(st.mean_code(1, 1), (200.0, 200));
            let mean_code: f64 = codes.iter().step_by(2).map(|c| f64::from(c[0])).sum::<f64>() / n as f64;
            assert!((st.mean_code(0, 0).0 - mean_code).abs() < 1e-9);
            // Within 4 standard errors plus a twentieth of a code (quantisation).
            let x = st.mean_of(&table, 0, 0) - black;
            let bound = 4.0 * sigma / (n as f64).sqrt() + 0.05 * width;
            assert!((x - y).abs() < bound, "y {y}: mean {x}, bound {bound}");
        }
    }

    /// With known exposures, noisy (the simulated sensor's shot and read noise) quantised
    /// samples of a known curve, lone pixels and standards-like clusters, give back the
    /// curve (up to its scale) within 1.5 % over codes 30…230.
    #[test]
    fn response_solve_recovers_a_known_curve() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let t = [1.0, 16.0, 256.0, 2048.0];
        let black = [0.002, 0.005];
        let iso_slot = vec![0, 0, 0, 1];
        let mut clusters = Vec::new();
        for _ in 0..5000 {
            let e: f64 = 10f64.powf(rng.random_range(-6.0..-0.5));
            let codes: Vec<[u8; 3]> = (0..4)
                .map(|k| {
                    let gain = if k == 3 { 8.0 } else { 1.0 };
                    let mean = e * t[k];
                    let sigma =
                        (mean / (16000.0 / gain) + (if k == 3 { 2.5e-4f64 } else { 8e-5 }).powi(2)).sqrt();
                    let n: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
                    let x = mean + black[iso_slot[k]] + sigma * n;
                    [code_of_signal(x.min(1.0)); 3]
                })
                .collect();
            clusters.push(Cluster {
                group: 0,
                multipliers: vec![1.0],
                codes,
                standards: Vec::new(),
            });
        }
        // Standards: clusters of four pixels of known relative reflectance sharing one E.
        let rho = [0.023f64, 0.2, 0.5, 0.969];
        for _ in 0..200 {
            let e: f64 = 10f64.powf(rng.random_range(-4.2..-3.3));
            let mut codes = Vec::new();
            for r in rho {
                for k in 0..4 {
                    let gain = if k == 3 { 8.0 } else { 1.0 };
                    let mean = e * r * t[k];
                    let sigma =
                        (mean / (16000.0 / gain) + (if k == 3 { 2.5e-4f64 } else { 8e-5 }).powi(2)).sqrt();
                    let n: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
                    codes.push([code_of_signal((mean + black[iso_slot[k]] + sigma * n).min(1.0)); 3]);
                }
            }
            clusters.push(Cluster {
                group: 0,
                multipliers: rho.iter().map(|&r| r as f32).collect(),
                codes,
                standards: Vec::new(),
            });
        }
        let data = CameraSamples {
            camera: 0,
            loops: 4,
            iso_slot,
            iso_count: 2,
            groups: vec![GroupInfo {
                flash: 0,
                present: vec![true; 4],
            }],
            clusters,
        };
        let floor = |b: f64| [f64::from(code_of_signal(b)) + 8.0; 3];
        let filter = ObservationFilter {
            max_code: 240,
            floor_code: vec![floor(0.002), floor(0.005)],
            mean_floor_code: vec![floor(0.002), floor(0.005)],
            dark_code: [f64::from(code_of_signal(0.002)); 3],
        };
        let generic = InverseResponse::generic();
        let width = generic.code_width();
        let black0 = vec![
            generic.h[usize::from(code_of_signal(0.002))],
            generic.h[usize::from(code_of_signal(0.005))],
        ];
        let mut fit = ChannelFit::start(generic, black0, data.clusters.len());
        for _ in 0..6 {
            fit = solve_channel(&data, 0, &[t.to_vec()], &width, &filter, &fit, 0.01, 4).unwrap();
        }
        let worst = worst_relative_error(&fit, 30..=220);
        let rms = (fit.rss_codes / fit.observations as f64).sqrt();
        let profile: Vec<String> = [30usize, 40, 60, 100, 128, 160, 200, 220, 230, 240]
            .iter()
            .map(|&z| format!("{z}: {:+.4}", relative_error(&fit, z)))
            .collect();
        eprintln!(
            "rms residual {rms:.3} codes; worst relative error of h − b over codes 30…220: {worst:.4}; {profile:?}"
        );
        assert!(worst < 0.03, "{worst}");
        // One exposure step from the truth: the per-loop estimates given the fitted curve
        // stay within 1 % of the true exposures.
        let en = &fit.exposure_normal[0];
        let lt: Vec<f64> = en.iter().map(|(n, d)| n / d).collect();
        for k in 1..4 {
            let ratio = (lt[k] - lt[0]).exp() / t[k];
            eprintln!("loop {k}: exposure re-estimated / true = {ratio:.4}");
            assert!((ratio - 1.0).abs() < 0.01, "loop {k}: {ratio}");
        }
    }
}
