//! White balance per camera × flash from the reflectance standards (paper §4.3), by the
//! empirical line method: a per-channel affine fit of the measured signal against the
//! certified reflectance, with the gain factorised into a camera part and a flash part.
//!
//! A Lambertian standard of reflectance ρ under the flash reads `L = a·(ρ/π)·G + c` per
//! channel, with G the flash's irradiance geometry at the pixel
//! ([`irradiance_factor`](super::standards::irradiance_factor)), `a` the flash's
//! intensity in camera units (flash colour × channel gain included) and `c` an offset
//! (residual black, stray light). Averaged over a standard's pixels,
//! `mean(L) = a·(ρ/π)·mean(G) + c` holds exactly. Applied, `f_r = (L − c) / (a·G)` is the
//! BRDF in sr⁻¹ with the cosine of incidence divided out: a standard reads ρ/π.
//!
//! The paper balances each camera against a white standard and, in addition, every
//! flash emission against the four standards ("an additional white balance for every
//! flash emission is calculated and applied to the affected images"). Here that is one
//! model: `a_c,f = A_c · Φ_f` per channel, the camera's sensitivity times the flash's
//! emission, fitted to the standards of every image at once ([`fit_pooled`]). Each
//! image's own line (`â`, with a free offset) counts with its information
//! `Σ w (x − x̄)²`, so that `ln a_c,f = ln A_c + ln Φ_f` is a weighted least-squares fit of
//! the `ln â` over the (camera, flash) graph. One image's four standards collect a few
//! hundred pixels; the factors pool a camera's standards over every flash and a flash's
//! over every camera, so the gain's shot noise falls by about the square root of the
//! number of images that share it. The offset `c` is one per camera and channel
//! (fitted jointly with the factors): it is the residual black level of the camera's
//! calibration, which its images share. Each camera's offset is shrunk towards the
//! cameras' common offset by as much as its scatter about it is noise (random effects);
//! a camera's own offset rests on its dark standard's few hundred pixels, and its noise
//! would reach every reading of the camera. The factorisation assumes near-Lambertian
//! standards, whose reading does not depend on the pair of directions beyond the flash
//! geometry G, and a camera response that differs between flashes only by the flash's
//! colour.
//!
//! A standard is read from one loop, the brightest in which none of its pixels is
//! clipped, as the mean of `X_k = (h(Z) − b)/t_k` over all its pixels, noise floor
//! included ([`LoopSignal`]). The merge's noise floor is a rule for single pixels: a
//! pixel's own noisy code decides whether a loop counts, so where a standard lies near
//! the floor the merged pixels that count are those the noise lifted, and their mean
//! reads high. The mean of one loop over every pixel is unbiased where the inverse
//! response is, and its noise is √N below a pixel's; under a grazing flash it reads the
//! 2.3 % standard, which sits in the noise floor of every loop pixel by pixel.
//!
//! Checks: an image whose own gain departs from the pooled one by more than
//! [`OUTLIER_RELATIVE`] and [`OUTLIER_SIGMA`] standard errors (a blocked or misplaced
//! standard, stray light), and every image of a flash whose emission falls below
//! [`MISFIRE_FRACTION`] of the median flash (a misfire), are flagged and not balanced.

use std::collections::BTreeMap;
use std::f64::consts::PI;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::standards::StandardLayout;
use crate::rig::Rig;

/// Relative error floor of a standard's mean, and of an image's own gain, in the fits
/// (the accuracy of the nominal geometry).
const RELATIVE_ERROR_FLOOR: f64 = 0.002;

/// An image whose own gain departs from the pooled gain by more than this (relative)...
pub const OUTLIER_RELATIVE: f64 = 0.05;

/// ...and by more than this many of its standard errors, in any channel, is flagged.
pub const OUTLIER_SIGMA: f64 = 6.0;

/// A flash whose emission is below this fraction of the median flash's, in any channel,
/// misfired: its images are flagged.
pub const MISFIRE_FRACTION: f64 = 0.5;

/// Rounds of flagging and refitting in [`fit_pooled`].
const ROUNDS: usize = 64;

/// One standard as measured in one HDR image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StandardReading {
    pub name: String,
    /// Certified reflectance.
    pub reflectance: f64,
    pub pixels: usize,
    /// Mean irradiance geometry G over the pixels, m⁻².
    pub geometry: f64,
    /// Mean camera-linear signal per channel, and the standard error of that mean.
    pub signal: [f64; 3],
    pub signal_error: [f64; 3],
    /// The reflectance the balance reads back, `π·(signal − c)/(a·G)` (NaN before a fit).
    pub read_back: [f64; 3],
    /// The loop the standard was read from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_loop: Option<usize>,
}

impl StandardReading {
    /// The abscissa of the empirical line, `x = (ρ/π)·G`.
    fn x(&self) -> f64 {
        self.reflectance / PI * self.geometry
    }

    /// Inverse variance of the mean signal in channel `ch`, with the relative floor.
    fn weight(&self, ch: usize) -> f64 {
        let err2 = self.signal_error[ch].powi(2) + (RELATIVE_ERROR_FLOOR * self.signal[ch]).powi(2);
        1.0 / err2.max(f64::MIN_POSITIVE)
    }
}

/// The white balance of one (camera, flash).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WhiteBalance {
    /// `a = A_c·Φ_f` per channel: camera-linear signal per unit of (ρ/π)·G.
    pub gain: [f64; 3],
    /// `c` per channel, camera-linear.
    pub offset: [f64; 3],
    /// This image's own line slope `â` (free offset), where two standards or more were
    /// read: the check of the pooled gain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub own_gain: Option<[f64; 3]>,
    pub standards: Vec<StandardReading>,
}

impl WhiteBalance {
    /// `f_r = (L − c)/(a·G)`; `None` where G is not positive.
    pub fn brdf(&self, ch: usize, signal: f64, geometry: f64) -> Option<f64> {
        (geometry > 0.0).then(|| (signal - self.offset[ch]) / (self.gain[ch] * geometry))
    }
}

/// One loop of a (camera, flash) as per-pixel signal estimates `X_k = (h(Z) − b)/t_k`,
/// noise floor included: what the standards are read from.
pub trait LoopSignal {
    /// The loop's index.
    fn exposure_loop(&self) -> usize;
    /// `X_k` of pixel `index` per channel; `None` where a channel is clipped.
    fn signal(&self, index: usize) -> Option<[f64; 3]>;
}

/// Measures the standards in one (camera, flash): each from the brightest of `loops`
/// (given brightest first) in which none of its lit pixels is clipped, as the mean of
/// `X_k` over all those pixels (the module documentation). A standard with fewer than 4
/// lit pixels, or clipped in every loop, is left out. G is that of the geometry the
/// layout was located in.
pub fn read_standards(
    rig: &Rig,
    flash: u16,
    layout: &StandardLayout,
    loops: &[&dyn LoopSignal],
) -> Vec<StandardReading> {
    let mut readings = Vec::new();
    for (s, st) in rig.standards.iter().enumerate() {
        let lit: Vec<(usize, f64)> = layout
            .pixels_of(s)
            .filter_map(|p| {
                layout
                    .irradiance_factor(flash, &Point3::from(p.point))
                    .map(|g| (p.index as usize, g))
            })
            .collect();
        if lit.len() < 4 {
            continue;
        }
        let Some((exposure_loop, values)) = loops.iter().find_map(|l| {
            lit.iter()
                .map(|&(i, g)| l.signal(i).map(|v| (v, g)))
                .collect::<Option<Vec<_>>>()
                .map(|v| (l.exposure_loop(), v))
        }) else {
            continue;
        };
        let n = values.len() as f64;
        let geometry = values.iter().map(|v| v.1).sum::<f64>() / n;
        let signal: [f64; 3] = std::array::from_fn(|c| values.iter().map(|v| v.0[c]).sum::<f64>() / n);
        let signal_error: [f64; 3] = std::array::from_fn(|c| {
            let var = values.iter().map(|v| (v.0[c] - signal[c]).powi(2)).sum::<f64>() / (n - 1.0);
            (var / n).sqrt()
        });
        readings.push(StandardReading {
            name: st.name.clone(),
            reflectance: st.reflectance,
            pixels: values.len(),
            geometry,
            signal,
            signal_error,
            read_back: [f64::NAN; 3],
            exposure_loop: Some(exposure_loop),
        });
    }
    readings
}

/// One image's own weighted line `y = â·x + c` in one channel.
#[derive(Clone, Copy, Debug)]
struct OwnLine {
    slope: f64,
    /// `Σ w (x − x̄)²`: the inverse variance of the slope.
    information: f64,
}

impl OwnLine {
    /// Weighted least squares over two or more standards; `None` when the standards do
    /// not separate slope from offset or the slope is not positive.
    fn fit(readings: &[StandardReading], ch: usize) -> Option<OwnLine> {
        if readings.len() < 2 {
            return None;
        }
        let sw: f64 = readings.iter().map(|r| r.weight(ch)).sum();
        let mx = readings.iter().map(|r| r.weight(ch) * r.x()).sum::<f64>() / sw;
        let my = readings.iter().map(|r| r.weight(ch) * r.signal[ch]).sum::<f64>() / sw;
        let sxx: f64 = readings.iter().map(|r| r.weight(ch) * (r.x() - mx).powi(2)).sum();
        let sxy: f64 = readings
            .iter()
            .map(|r| r.weight(ch) * (r.x() - mx) * (r.signal[ch] - my))
            .sum();
        let slope = sxy / sxx;
        (sxx > 0.0 && slope.is_finite() && slope > 0.0).then_some(OwnLine {
            slope,
            information: sxx,
        })
    }

    /// Weight of `ln â` in the pooled fit: the inverse of `var(â)/â²` plus the floor.
    fn log_weight(&self) -> f64 {
        1.0 / (1.0 / (self.slope.powi(2) * self.information) + RELATIVE_ERROR_FLOOR.powi(2))
    }
}

/// The standards of one (camera, flash): the input of [`fit_pooled`].
#[derive(Clone, Debug, PartialEq)]
pub struct ImageStandards {
    pub camera: u16,
    pub flash: u16,
    pub standards: Vec<StandardReading>,
}

/// A camera's sensitivity `A_c` or a flash's emission `Φ_f` per channel, from the images
/// that share it. The flash factors are normalised to a geometric mean of 1 per channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainFactor {
    pub id: u16,
    pub gain: [f64; 3],
    /// Images that determined it.
    pub images: usize,
}

/// One camera's offset `c_c` in one channel, camera-linear.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraOffset {
    pub id: u16,
    /// The least-squares offset.
    pub fitted: f64,
    /// Its standard error (an upper bound, see [`offset_errors`]).
    pub error: f64,
    /// The offset applied: `fitted` shrunk towards the cameras' common offset
    /// ([`shrink_offsets`]).
    pub applied: f64,
}

/// One camera's offsets `c_c` per channel, camera-linear: as fitted, their standard
/// errors, and as applied ([`CameraOffset`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraOffsets {
    pub id: u16,
    pub fitted: [f64; 3],
    pub error: [f64; 3],
    pub applied: [f64; 3],
}

/// What [`fit_pooled`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct PooledWhiteBalance {
    pub cameras: Vec<GainFactor>,
    pub flashes: Vec<GainFactor>,
    /// Each camera's offset per channel.
    pub offsets: Vec<CameraOffsets>,
    /// Per input image, in input order: its white balance, or why it has none.
    pub images: Vec<Result<WhiteBalance, String>>,
}

/// Log factor and image count, by camera or flash id.
type FactorMap = BTreeMap<u16, (f64, usize)>;

/// Log factors of one channel, by camera and by flash.
struct LogFactors {
    camera: FactorMap,
    flash: FactorMap,
}

/// Weighted least squares of `ln â_i = u_c + v_f` over the images (`(camera, flash,
/// ln â, weight)`), by alternating weighted means (block coordinate descent; it converges
/// on every connected camera–flash graph), then `Σ_f v_f = 0`.
fn solve_log_factors(obs: &[(u16, u16, f64, f64)]) -> LogFactors {
    let mut by_camera: BTreeMap<u16, Vec<usize>> = BTreeMap::new();
    let mut by_flash: BTreeMap<u16, Vec<usize>> = BTreeMap::new();
    for (i, o) in obs.iter().enumerate() {
        by_camera.entry(o.0).or_default().push(i);
        by_flash.entry(o.1).or_default().push(i);
    }
    let mut u: BTreeMap<u16, f64> = by_camera.keys().map(|&c| (c, 0.0)).collect();
    let mut v: BTreeMap<u16, f64> = by_flash.keys().map(|&f| (f, 0.0)).collect();
    // The weighted mean of `ln â − other factor` over one camera's (or flash's) images.
    let update = |idx: &[usize], other: &BTreeMap<u16, f64>, pick_other: fn(&(u16, u16, f64, f64)) -> u16| {
        let (num, den) = idx.iter().fold((0.0, 0.0), |(n, d), &i| {
            let o = &obs[i];
            (n + o.3 * (o.2 - other[&pick_other(o)]), d + o.3)
        });
        num / den
    };
    for _ in 0..1000 {
        let mut change = 0.0f64;
        for (id, idx) in &by_camera {
            let new = update(idx, &v, |o| o.1);
            let old = u.insert(*id, new).unwrap_or(0.0);
            change = change.max((new - old).abs());
        }
        for (id, idx) in &by_flash {
            let new = update(idx, &u, |o| o.0);
            let old = v.insert(*id, new).unwrap_or(0.0);
            change = change.max((new - old).abs());
        }
        if change < 1e-12 {
            break;
        }
    }
    let mean = v.values().sum::<f64>() / v.len().max(1) as f64;
    LogFactors {
        camera: u
            .iter()
            .map(|(id, &x)| (*id, (x + mean, by_camera[id].len())))
            .collect(),
        flash: v
            .iter()
            .map(|(id, &x)| (*id, (x - mean, by_flash[id].len())))
            .collect(),
    }
}

/// The pooled gains with one offset per camera (and channel), by alternating weighted
/// least squares of `L_s = A_c·Φ_f·x_s + c_c` over every standard of every image: the
/// offsets from the residuals under the current gains, then each image's gain through
/// the origin of `L − c_c` (information `Σ w x²`) and the log factors from those. A
/// camera's offset comes from its black level (the calibration's residual error, a
/// signal in camera units that all of the camera's images share, up to their flash's
/// energy step) and stray light. Per image, an offset would have to be told from the
/// gain by the image's own four standards; where the 2.3 % standard is dim (grazing
/// flashes) that extrapolation multiplies the brighter standards' noise by their
/// reflectance ratio. Cameras in `fixed` keep the offset given there.
fn fit_with_camera_offsets(
    images: &[&ImageStandards],
    ch: usize,
    start: &LogFactors,
    fixed: &BTreeMap<u16, f64>,
) -> (LogFactors, BTreeMap<u16, f64>) {
    let gain_of = |f: &LogFactors, im: &ImageStandards| -> Option<f64> {
        Some((f.camera.get(&im.camera)?.0 + f.flash.get(&im.flash)?.0).exp())
    };
    let mut factors = LogFactors {
        camera: start.camera.clone(),
        flash: start.flash.clone(),
    };
    let mut offsets: BTreeMap<u16, f64> = BTreeMap::new();
    for _ in 0..100 {
        let mut sums: BTreeMap<u16, (f64, f64)> = BTreeMap::new();
        for im in images {
            let Some(a) = gain_of(&factors, im) else { continue };
            let e = sums.entry(im.camera).or_default();
            for r in &im.standards {
                let w = r.weight(ch);
                e.0 += w * (r.signal[ch] - a * r.x());
                e.1 += w;
            }
        }
        let new: BTreeMap<u16, f64> = sums
            .into_iter()
            .map(|(c, (n, d))| (c, fixed.get(&c).copied().unwrap_or(n / d)))
            .collect();
        let change = new
            .iter()
            .map(|(c, o)| (o - offsets.get(c).copied().unwrap_or(0.0)).abs())
            .fold(0.0f64, f64::max);
        offsets = new;
        let obs: Vec<(u16, u16, f64, f64)> = images
            .iter()
            .filter_map(|im| {
                let o = offsets.get(&im.camera).copied().unwrap_or(0.0);
                let (sxy, sxx) = im.standards.iter().fold((0.0, 0.0), |(a, b), r| {
                    let w = r.weight(ch);
                    (a + w * r.x() * (r.signal[ch] - o), b + w * r.x() * r.x())
                });
                let slope = sxy / sxx;
                (sxx > 0.0 && slope.is_finite() && slope > 0.0).then(|| {
                    let weight = 1.0 / (1.0 / (slope * slope * sxx) + RELATIVE_ERROR_FLOOR.powi(2));
                    (im.camera, im.flash, slope.ln(), weight)
                })
            })
            .collect();
        factors = solve_log_factors(&obs);
        // Converged when no offset moves by more than 1e-6 of the camera's signal scale.
        let scale = images
            .iter()
            .flat_map(|im| im.standards.iter().map(|r| r.signal[ch].abs()))
            .fold(0.0f64, f64::max);
        if change <= 1e-9 * scale.max(f64::MIN_POSITIVE) {
            break;
        }
    }
    (factors, offsets)
}

/// The standard error of each camera's offset in channel `ch`, with every image's gain
/// free: `1/√Σ_i (Σ w − (Σ w x)²/Σ w x²)`, the Schur complement of the images' gains in
/// the information of (gains, offset). The pooled gains pin the offset better, so this
/// overstates its error.
fn offset_errors(images: &[&ImageStandards], ch: usize) -> BTreeMap<u16, f64> {
    let mut info: BTreeMap<u16, f64> = BTreeMap::new();
    for im in images {
        let (sw, swx, swxx) = im.standards.iter().fold((0.0, 0.0, 0.0), |(a, b, c), r| {
            let w = r.weight(ch);
            (a + w, b + w * r.x(), c + w * r.x() * r.x())
        });
        if swxx > 0.0 {
            *info.entry(im.camera).or_default() += (sw - swx * swx / swxx).max(0.0);
        }
    }
    info.into_iter()
        .map(|(c, i)| (c, if i > 0.0 { 1.0 / i.sqrt() } else { f64::INFINITY }))
        .collect()
}

/// [`fit_with_camera_offsets`] with free offsets, then again with each camera's offset
/// shrunk towards the cameras' common offset ([`shrink_offsets`]): a camera's own offset
/// rests on the few hundred pixels of its dark standard, and its noise would reach every
/// reading of the camera, most of all the dark standard under a grazing flash.
fn fit_shrunk_offsets(
    images: &[&ImageStandards],
    ch: usize,
    start: &LogFactors,
) -> (LogFactors, Vec<CameraOffset>) {
    let (_, free) = fit_with_camera_offsets(images, ch, start, &BTreeMap::new());
    let errors = offset_errors(images, ch);
    let estimates: Vec<(u16, f64, f64)> = free
        .iter()
        .map(|(&id, &c)| (id, c, errors.get(&id).copied().unwrap_or(f64::INFINITY)))
        .collect();
    let shrunk = shrink_offsets(&estimates);
    let fixed: BTreeMap<u16, f64> = shrunk.iter().map(|o| (o.id, o.applied)).collect();
    let (factors, _) = fit_with_camera_offsets(images, ch, start, &fixed);
    (factors, shrunk)
}

/// Random-effects shrinkage of per-camera offsets `(id, ĉ_c, σ_c)`: the offsets scatter
/// as `c_c ~ N(c̄, τ²)` about a common offset `c̄` (what the calibration gets wrong for
/// every camera alike), with `τ²` from the method of moments of DerSimonian and Laird
/// (1986, Control. Clin. Trials 7, 177), `τ² = max(0, (Q − (k − 1)) / (S₁ − S₂/S₁))` with
/// `Q = Σ w (ĉ − c̄_w)²`, `w = 1/σ²`, `S_n = Σ wⁿ`. Each camera gets the posterior mean
/// `c̄ + τ²/(τ² + σ_c²)·(ĉ_c − c̄)`, where `c̄` weighs the cameras by `1/(σ² + τ²)`.
fn shrink_offsets(estimates: &[(u16, f64, f64)]) -> Vec<CameraOffset> {
    let finite: Vec<&(u16, f64, f64)> = estimates
        .iter()
        .filter(|e| e.2.is_finite() && e.2 > 0.0 && e.1.is_finite())
        .collect();
    let w = |sigma: f64| 1.0 / (sigma * sigma);
    let s1: f64 = finite.iter().map(|e| w(e.2)).sum();
    let s2: f64 = finite.iter().map(|e| w(e.2).powi(2)).sum();
    let fixed_mean = finite.iter().map(|e| w(e.2) * e.1).sum::<f64>() / s1;
    let q: f64 = finite.iter().map(|e| w(e.2) * (e.1 - fixed_mean).powi(2)).sum();
    let k = finite.len() as f64;
    let tau2 = if finite.len() > 1 {
        ((q - (k - 1.0)) / (s1 - s2 / s1)).max(0.0)
    } else {
        0.0
    };
    let (num, den) = finite.iter().fold((0.0, 0.0), |(n, d), e| {
        let wr = 1.0 / (e.2 * e.2 + tau2);
        (n + wr * e.1, d + wr)
    });
    let common = if den > 0.0 { num / den } else { 0.0 };
    estimates
        .iter()
        .map(|&(id, fitted, error)| {
            let applied = if error.is_finite() && fitted.is_finite() {
                common + tau2 / (tau2 + error * error) * (fitted - common)
            } else {
                common
            };
            CameraOffset {
                id,
                fitted,
                error,
                applied,
            }
        })
        .collect()
}

/// The per-channel offsets regrouped per camera (cameras with all three channels).
fn per_camera_offsets(per_channel: &[Vec<CameraOffset>; 3]) -> Vec<CameraOffsets> {
    per_channel[0]
        .iter()
        .filter_map(|o0| {
            let find = |ch: usize| per_channel[ch].iter().find(|o| o.id == o0.id).copied();
            let per = [*o0, find(1)?, find(2)?];
            Some(CameraOffsets {
                id: o0.id,
                fitted: per.map(|o| o.fitted),
                error: per.map(|o| o.error),
                applied: per.map(|o| o.applied),
            })
        })
        .collect()
}

/// Fits the white balance of every image at once (see the module documentation): the
/// camera and flash factors of the gain from every image's own line, then each image's
/// offset under its pooled gain. Images that fail a check are flagged, left out, and the
/// factors refitted.
pub fn fit_pooled(images: &[ImageStandards]) -> PooledWhiteBalance {
    let lines: Vec<[Option<OwnLine>; 3]> = images
        .iter()
        .map(|im| std::array::from_fn(|ch| OwnLine::fit(&im.standards, ch)))
        .collect();
    let mut flagged: Vec<Option<String>> = vec![None; images.len()];
    let mut factors: [LogFactors; 3];
    // Flags first, from the images' own lines (each with its own offset).
    let mut round = 0;
    loop {
        factors = std::array::from_fn(|ch| {
            let obs: Vec<(u16, u16, f64, f64)> = images
                .iter()
                .zip(&lines)
                .zip(&flagged)
                .filter(|(_, f)| f.is_none())
                .filter_map(|((im, l), _)| l[ch].map(|l| (im.camera, im.flash, l.slope.ln(), l.log_weight())))
                .collect();
            solve_log_factors(&obs)
        });
        round += 1;
        if round > ROUNDS {
            break;
        }
        let mut new_flags = 0;
        // A flash far below the median emission misfired in every image.
        for (ch, fc) in factors.iter().enumerate() {
            let mut logs: Vec<f64> = fc.flash.values().map(|v| v.0).collect();
            if logs.len() < 3 {
                continue;
            }
            logs.sort_by(f64::total_cmp);
            let median = logs[logs.len() / 2];
            for (&flash, &(v, _)) in &fc.flash {
                let fraction = (v - median).exp();
                if fraction >= MISFIRE_FRACTION {
                    continue;
                }
                for (i, im) in images.iter().enumerate() {
                    if im.flash == flash && flagged[i].is_none() {
                        flagged[i] = Some(format!(
                            "flash {flash} emits {:.0} % of the median flash in channel {} over every camera (misfire?)",
                            100.0 * fraction,
                            super::CHANNELS[ch]
                        ));
                        new_flags += 1;
                    }
                }
            }
        }
        // An image whose own gain disagrees with its camera's and flash's other images:
        // the worst one per round, since a gross outlier pulls its camera's and flash's
        // factors and with them its neighbours' deviations.
        let mut worst: Option<(usize, f64, String)> = None;
        for (i, im) in images.iter().enumerate() {
            if flagged[i].is_some() {
                continue;
            }
            for ch in 0..3 {
                let (Some(line), Some(u), Some(v)) = (
                    lines[i][ch],
                    factors[ch].camera.get(&im.camera),
                    factors[ch].flash.get(&im.flash),
                ) else {
                    continue;
                };
                let d = line.slope.ln() - u.0 - v.0;
                let z = d * line.log_weight().sqrt();
                if d.abs() > OUTLIER_RELATIVE.ln_1p()
                    && z.abs() > OUTLIER_SIGMA
                    && worst.as_ref().is_none_or(|w| z.abs() > w.1)
                {
                    let reason = format!(
                        "the standards give a gain {:+.1} % ({:.0} standard errors) off the camera's and the flash's other images in channel {} (blocked standard or stray light?)",
                        100.0 * d.exp_m1(),
                        z.abs(),
                        super::CHANNELS[ch]
                    );
                    worst = Some((i, z.abs(), reason));
                }
            }
        }
        if let Some((i, _, reason)) = worst {
            flagged[i] = Some(reason);
            new_flags += 1;
        }
        if new_flags == 0 {
            break;
        }
    }
    // The gains again, now with an offset per camera instead of per image (see
    // `fit_with_camera_offsets`).
    let members: Vec<usize> = (0..images.len()).filter(|&i| flagged[i].is_none()).collect();
    let member_images: Vec<&ImageStandards> = members.iter().map(|&i| &images[i]).collect();
    let (factors, camera_offsets) = {
        let per: [(LogFactors, Vec<CameraOffset>); 3] =
            std::array::from_fn(|ch| fit_shrunk_offsets(&member_images, ch, &factors[ch]));
        let [(f0, o0), (f1, o1), (f2, o2)] = per;
        ([f0, f1, f2], [o0, o1, o2])
    };
    let offsets: [BTreeMap<u16, f64>; 3] =
        std::array::from_fn(|ch| camera_offsets[ch].iter().map(|o| (o.id, o.applied)).collect());
    let balances = images
        .iter()
        .zip(&lines)
        .zip(flagged)
        .map(|((im, line), flag)| {
            if let Some(reason) = flag {
                return Err(format!("flagged, not white-balanced: {reason}"));
            }
            if im.standards.is_empty() {
                return Err("no standard readable in this image".to_string());
            }
            let mut gain = [0.0; 3];
            for ch in 0..3 {
                let (Some(u), Some(v)) = (
                    factors[ch].camera.get(&im.camera),
                    factors[ch].flash.get(&im.flash),
                ) else {
                    return Err(format!(
                        "no pooled gain for camera {} × flash {}: no other image of this camera or flash reads two standards",
                        im.camera, im.flash
                    ));
                };
                gain[ch] = (u.0 + v.0).exp();
            }
            let offset: [f64; 3] = std::array::from_fn(|ch| offsets[ch].get(&im.camera).copied().unwrap_or(0.0));
            let own_gain = line
                .iter()
                .all(Option::is_some)
                .then(|| std::array::from_fn(|ch| line[ch].map_or(f64::NAN, |l| l.slope)));
            let standards = im
                .standards
                .iter()
                .map(|r| StandardReading {
                    read_back: std::array::from_fn(|ch| PI * (r.signal[ch] - offset[ch]) / (gain[ch] * r.geometry)),
                    ..r.clone()
                })
                .collect();
            Ok(WhiteBalance {
                gain,
                offset,
                own_gain,
                standards,
            })
        })
        .collect();
    let collect = |pick: &dyn Fn(&LogFactors) -> &FactorMap| -> Vec<GainFactor> {
        let ids: std::collections::BTreeSet<u16> =
            factors.iter().flat_map(|f| pick(f).keys().copied()).collect();
        ids.into_iter()
            .filter_map(|id| {
                let per: Vec<(f64, usize)> = factors
                    .iter()
                    .map(|f| pick(f).get(&id).copied())
                    .collect::<Option<_>>()?;
                Some(GainFactor {
                    id,
                    gain: std::array::from_fn(|ch| per[ch].0.exp()),
                    images: per.iter().map(|p| p.1).min().unwrap_or(0),
                })
            })
            .collect()
    };
    PooledWhiteBalance {
        cameras: collect(&|f| &f.camera),
        flashes: collect(&|f| &f.flash),
        offsets: per_camera_offsets(&camera_offsets),
        images: balances,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REFLECTANCES: [f64; 4] = [0.023, 0.2, 0.5, 0.969];

    /// Readings of camera c under flash f with gains `a[ch] = A_c·Φ_f`, offset c_c and
    /// a geometry that varies per flash and standard.
    fn image(camera: u16, flash: u16, a: [f64; 3], offset: [f64; 3]) -> ImageStandards {
        let standards = REFLECTANCES
            .iter()
            .enumerate()
            .map(|(s, &rho)| {
                let geometry = 0.2 + 0.05 * f64::from(flash) + 0.01 * s as f64;
                let signal: [f64; 3] = std::array::from_fn(|ch| a[ch] * rho / PI * geometry + offset[ch]);
                StandardReading {
                    name: format!("s{s}"),
                    reflectance: rho,
                    pixels: 100,
                    geometry,
                    signal,
                    signal_error: signal.map(|v| 0.01 * v.abs().sqrt() * 1e-2),
                    read_back: [f64::NAN; 3],
                    exposure_loop: None,
                }
            })
            .collect();
        ImageStandards {
            camera,
            flash,
            standards,
        }
    }

    /// Camera gains, flash emissions and camera offsets per channel.
    type Truth = (Vec<[f64; 3]>, Vec<[f64; 3]>, Vec<[f64; 3]>);

    fn truth() -> Truth {
        let cams: Vec<[f64; 3]> = (0..4)
            .map(|c| [1.0 + 0.1 * c as f64, 0.9, 1.1 - 0.05 * c as f64])
            .collect();
        let flashes: Vec<[f64; 3]> = (0..5)
            .map(|f| {
                [
                    1.0 + 0.03 * f as f64,
                    1.0 - 0.02 * f as f64,
                    0.97 + 0.01 * f as f64,
                ]
            })
            .collect();
        let offsets: Vec<[f64; 3]> = (0..4).map(|c| [1e-3 * c as f64, -5e-4, 2e-4]).collect();
        (cams, flashes, offsets)
    }

    fn session(modify: impl Fn(&mut ImageStandards)) -> Vec<ImageStandards> {
        let (cams, flashes, offsets) = truth();
        let mut out = Vec::new();
        for c in 0..4u16 {
            for f in 0..5u16 {
                let a = std::array::from_fn(|ch| cams[usize::from(c)][ch] * flashes[usize::from(f)][ch]);
                let mut im = image(c, f, a, offsets[usize::from(c)]);
                modify(&mut im);
                out.push(im);
            }
        }
        out
    }

    #[test]
    fn noise_free_readings_give_the_true_gains_offsets_and_reflectances() {
        let (cams, flashes, offsets) = truth();
        let images = session(|_| {});
        let pooled = fit_pooled(&images);
        for (im, wb) in images.iter().zip(&pooled.images) {
            let wb = wb.as_ref().unwrap();
            for ch in 0..3 {
                let a = cams[usize::from(im.camera)][ch] * flashes[usize::from(im.flash)][ch];
                // The offsets' shrinkage moves each by σ²/(τ² + σ²) ≈ 1e-5 of its distance
                // from the common offset (here τ ≫ σ; offsets up to 3e-3).
                assert!((wb.gain[ch] / a - 1.0).abs() < 1e-5, "{} vs {a}", wb.gain[ch]);
                let offset = offsets[usize::from(im.camera)][ch];
                assert!(
                    (wb.offset[ch] - offset).abs() < 1e-7,
                    "{} vs {offset}",
                    wb.offset[ch]
                );
                for st in &wb.standards {
                    assert!((st.read_back[ch] / st.reflectance - 1.0).abs() < 1e-4);
                }
            }
        }
        // The flash factors are the emissions up to one common scale per channel.
        let ratio = |f: usize, ch: usize| pooled.flashes[f].gain[ch] / flashes[f][ch];
        for f in 0..5 {
            for ch in 0..3 {
                assert!((ratio(f, ch) / ratio(0, ch) - 1.0).abs() < 1e-5);
            }
        }
        assert_eq!(pooled.cameras.len(), 4);
        assert_eq!(pooled.flashes[2].images, 4);
    }

    /// Deterministic standard normal draws.
    fn normals(n: usize, seed: u64) -> Vec<f64> {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| rand_distr::StandardNormal.sample(&mut rng))
            .collect()
    }

    #[test]
    fn offsets_that_scatter_by_their_noise_shrink_to_the_common_offset() {
        let common = 2e-8;
        let sigmas: Vec<f64> = (0..13).map(|c| if c < 9 { 2e-8 } else { 5e-8 }).collect();
        let z = normals(13, 3);
        let estimates: Vec<(u16, f64, f64)> = (0..13u16)
            .map(|c| {
                (
                    c,
                    common + sigmas[usize::from(c)] * z[usize::from(c)],
                    sigmas[usize::from(c)],
                )
            })
            .collect();
        let shrunk = shrink_offsets(&estimates);
        let spread = |v: &[f64]| {
            v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
        };
        let fitted: Vec<f64> = shrunk.iter().map(|o| o.fitted).collect();
        let applied: Vec<f64> = shrunk.iter().map(|o| o.applied).collect();
        // The common offset to within 3 standard errors of the weighted mean (about 2σ/√9).
        let mean = applied.iter().sum::<f64>() / 13.0;
        assert!((mean - common).abs() < 3.0 * 2e-8 / 3.0, "{mean}");
        assert!(
            spread(&applied) < 0.5 * spread(&fitted),
            "{applied:?} vs {fitted:?}"
        );
    }

    #[test]
    fn offsets_that_differ_far_beyond_their_noise_stay_as_fitted() {
        let z = normals(13, 5);
        let estimates: Vec<(u16, f64, f64)> = (0..13u16)
            .map(|c| (c, 1e-6 * f64::from(c) + 1e-9 * z[usize::from(c)], 1e-9))
            .collect();
        for o in shrink_offsets(&estimates) {
            // Pulled by σ²/(τ² + σ²) ≈ 1e-6 of the distance from the common offset.
            assert!((o.applied - o.fitted).abs() < 1e-11, "{o:?}");
        }
        // A single camera cannot tell its offset from the spread: it keeps its own.
        let one = shrink_offsets(&[(4, 3e-7, 1e-7)]);
        assert!((one[0].applied - 3e-7).abs() < 1e-15, "{:?}", one[0]);
    }

    #[test]
    fn a_blocked_standard_is_flagged_and_the_others_are_unaffected() {
        let images = session(|im| {
            if im.camera == 2 && im.flash == 3 {
                // Half of the white standard covered.
                let white = &mut im.standards[3];
                white.signal = white.signal.map(|v| 0.5 * v);
            }
        });
        let pooled = fit_pooled(&images);
        for (im, wb) in images.iter().zip(&pooled.images) {
            if im.camera == 2 && im.flash == 3 {
                let reason = wb.as_ref().unwrap_err();
                assert!(reason.contains("blocked standard"), "{reason}");
            } else {
                let wb = wb.as_ref().unwrap();
                for st in &wb.standards {
                    assert!((st.read_back[1] / st.reflectance - 1.0).abs() < 1e-6, "{st:?}");
                }
            }
        }
    }

    #[test]
    fn a_misfired_flash_is_flagged_in_every_camera() {
        let images = session(|im| {
            if im.flash == 4 {
                for st in &mut im.standards {
                    st.signal = st.signal.map(|v| 0.1 * v);
                }
            }
        });
        let pooled = fit_pooled(&images);
        for (im, wb) in images.iter().zip(&pooled.images) {
            match wb {
                Err(reason) => {
                    assert_eq!(im.flash, 4);
                    assert!(reason.contains("misfire"), "{reason}");
                }
                Ok(_) => assert_ne!(im.flash, 4),
            }
        }
        assert_eq!(pooled.images.iter().filter(|r| r.is_err()).count(), 4);
    }
}
