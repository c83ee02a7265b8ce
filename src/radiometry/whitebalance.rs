//! White balance per camera × flash from the reflectance standards (paper §4.3: "an
//! additional white balance for every flash emission"), by the empirical line method: a
//! per-channel affine fit of the measured signal against the certified reflectance.
//!
//! A Lambertian standard of reflectance ρ under the flash reads `L = a·(ρ/π)·G + c` per
//! channel, with G the flash's irradiance geometry at the pixel
//! ([`irradiance_factor`](super::standards::irradiance_factor)), `a` the flash's
//! intensity in camera units (flash colour × channel gain included) and `c` an offset
//! (residual black, stray light). Averaged over a standard's pixels,
//! `mean(L) = a·(ρ/π)·mean(G) + c` holds exactly, so the fit runs on the four means,
//! weighted by their inverse variances (floored at a 0.2 % relative error, the accuracy
//! of the nominal geometry). Applied, `f_r = (L − c) / (a·G)` is the BRDF in sr⁻¹ with
//! the cosine of incidence divided out: a standard reads ρ/π.

use std::f64::consts::PI;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::standards::{StandardLayout, irradiance_factor};
use crate::rig::Rig;

/// Relative error floor of a standard's mean in the fit.
const RELATIVE_ERROR_FLOOR: f64 = 0.002;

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
    /// The reflectance the fitted line reads back, `π·(signal − c)/(a·G)`.
    pub read_back: [f64; 3],
}

/// The empirical line of one (camera, flash).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WhiteBalance {
    /// `a` per channel: camera-linear signal per unit of (ρ/π)·G.
    pub gain: [f64; 3],
    /// `c` per channel, camera-linear.
    pub offset: [f64; 3],
    pub standards: Vec<StandardReading>,
}

impl WhiteBalance {
    /// `f_r = (L − c)/(a·G)`; `None` where G is not positive.
    pub fn brdf(&self, ch: usize, signal: f64, geometry: f64) -> Option<f64> {
        (geometry > 0.0).then(|| (signal - self.offset[ch]) / (self.gain[ch] * geometry))
    }
}

/// Weighted least squares of `y = a·x + c` (weights w); with one point, `c = 0`.
fn line_fit(points: &[(f64, f64, f64)]) -> Option<(f64, f64)> {
    match points.len() {
        0 => None,
        1 => {
            let (x, y, _) = points[0];
            (x > 0.0).then(|| (y / x, 0.0))
        }
        _ => {
            let sw: f64 = points.iter().map(|p| p.2).sum();
            let mx = points.iter().map(|p| p.2 * p.0).sum::<f64>() / sw;
            let my = points.iter().map(|p| p.2 * p.1).sum::<f64>() / sw;
            let sxx: f64 = points.iter().map(|p| p.2 * (p.0 - mx).powi(2)).sum();
            let sxy: f64 = points.iter().map(|p| p.2 * (p.0 - mx) * (p.1 - my)).sum();
            (sxx > 0.0).then(|| {
                let a = sxy / sxx;
                (a, my - a * mx)
            })
        }
    }
}

/// Fits the empirical line of one (camera, flash) to its merged camera-linear image
/// (`rgb`, with per-channel valid-loop counts `valid`). Standards with fewer than 4
/// valid pixels are left out; `None` when no standard remains.
pub fn fit_white_balance(
    rig: &Rig,
    flash: u16,
    layout: &StandardLayout,
    rgb: &[[f32; 3]],
    valid: &[[u32; 3]],
) -> Option<WhiteBalance> {
    let mut readings = Vec::new();
    for (s, st) in rig.standards.iter().enumerate() {
        let mut values: Vec<([f64; 3], f64)> = Vec::new();
        for p in layout.pixels_of(s) {
            let i = p.index as usize;
            if valid.get(i).is_none_or(|v| v.contains(&0)) {
                continue;
            }
            let Some(g) = irradiance_factor(rig, flash, &Point3::from(p.point)) else {
                continue;
            };
            let px = rgb[i];
            values.push(([f64::from(px[0]), f64::from(px[1]), f64::from(px[2])], g));
        }
        if values.len() < 4 {
            continue;
        }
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
        });
    }
    let mut gain = [0.0; 3];
    let mut offset = [0.0; 3];
    for c in 0..3 {
        let points: Vec<(f64, f64, f64)> = readings
            .iter()
            .map(|r| {
                let x = r.reflectance / PI * r.geometry;
                let err2 = r.signal_error[c].powi(2) + (RELATIVE_ERROR_FLOOR * r.signal[c]).powi(2);
                (x, r.signal[c], 1.0 / err2.max(f64::MIN_POSITIVE))
            })
            .collect();
        let (a, b) = line_fit(&points)?;
        if !(a.is_finite() && a > 0.0 && b.is_finite()) {
            return None;
        }
        gain[c] = a;
        offset[c] = b;
    }
    for r in &mut readings {
        r.read_back = std::array::from_fn(|c| PI * (r.signal[c] - offset[c]) / (gain[c] * r.geometry));
    }
    Some(WhiteBalance {
        gain,
        offset,
        standards: readings,
    })
}
