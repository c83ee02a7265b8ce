//! HDR → 8-bit with a camera response curve instead of a tone-mapping operator (§6): the
//! linear value, scaled by the exposure, is mapped to the code whose inverse response
//! h(z) reaches it.
//!
//! The measured curve is one camera's inverse response from a radiometric calibration file
//! ([`crate::radiometry::RadiometricCalibration`]); without one, the default is the generic
//! curve of [`crate::radiometry::response::InverseResponse::generic`]: gamma 2.2 with a toe,
//! `h(z) = ((z/255 + 0.04)^2.2 − 0.04^2.2) / (1.04^2.2 − 0.04^2.2)`.
//!
//! Exposure: `x = L·2^EV` is the fraction of the curve's white level `h(255) − h(0)`; the
//! automatic exposure puts the median luminance of the shape's pixels at x = 0.18.

use std::path::Path;

use crate::radiometry::RadiometricCalibration;
use crate::radiometry::response::{InverseResponse, code_in};

use super::RenderError;

/// A camera response for tone mapping: per channel, the inverse response normalised to
/// h(0) = 0 and h(255) = 1.
#[derive(Clone, Debug)]
pub struct ResponseCurve {
    /// Monotone (non-decreasing) by construction.
    pub channels: [InverseResponse; 3],
    /// Where the curve came from, for reports.
    pub source: String,
}

fn normalised(h: &InverseResponse) -> InverseResponse {
    let mono = h.monotone();
    let (lo, hi) = (mono[0], mono[255]);
    let span = (hi - lo).max(f64::MIN_POSITIVE);
    InverseResponse {
        h: std::array::from_fn(|z| (mono[z] - lo) / span),
    }
}

impl Default for ResponseCurve {
    fn default() -> Self {
        let g = normalised(&InverseResponse::generic());
        ResponseCurve {
            channels: [g.clone(), g.clone(), g],
            source: "default: gamma 2.2 with a toe".into(),
        }
    }
}

impl ResponseCurve {
    /// The curve of `camera` (or of the first camera) in a radiometric calibration file.
    pub fn from_calibration(path: &Path, camera: Option<u16>) -> Result<ResponseCurve, RenderError> {
        let cal = RadiometricCalibration::load(path)?;
        let cam = match camera {
            Some(id) => cal.camera(id),
            None => cal.cameras.first(),
        }
        .ok_or_else(|| {
            RenderError::Options(format!(
                "{}: no camera {camera:?} in the calibration",
                path.display()
            ))
        })?;
        Ok(ResponseCurve {
            channels: std::array::from_fn(|ch| normalised(&cam.response(ch))),
            source: format!("{} camera {}", path.display(), cam.id),
        })
    }

    /// 8-bit code of a linear value `x` (fraction of white) in channel `ch`.
    pub fn code(&self, ch: usize, x: f64) -> u8 {
        // `channels` is already monotone: look up in it, not in a fresh copy per pixel.
        code_in(&self.channels[ch].h, x).round().clamp(0.0, 255.0) as u8
    }
}

/// Rec. 709 luminance.
pub fn luminance(c: [f32; 3]) -> f64 {
    0.2126 * f64::from(c[0]) + 0.7152 * f64::from(c[1]) + 0.0722 * f64::from(c[2])
}

/// The exposure (EV) that puts the median luminance of the `mask`ed pixels at 0.18.
pub fn auto_exposure(rgb: &[[f32; 3]], mask: &[bool]) -> f64 {
    let mut l: Vec<f64> = rgb
        .iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(c, _)| luminance(*c))
        .filter(|v| *v > 0.0)
        .collect();
    if l.is_empty() {
        return 0.0;
    }
    l.sort_by(f64::total_cmp);
    (0.18 / l[l.len() / 2]).log2()
}

/// Maps linear RGB to 8-bit RGB with `curve` at exposure `ev`.
pub fn tone_map(rgb: &[[f32; 3]], curve: &ResponseCurve, ev: f64) -> Vec<u8> {
    let scale = ev.exp2();
    rgb.iter()
        .flat_map(|c| (0..3).map(move |ch| curve.code(ch, f64::from(c[ch]) * scale)))
        .collect()
}
