//! The simulated camera sensor: linear radiance in, an 8-bit RGB frame out.
//!
//! Signal chain for one pixel and channel `c`, with `L_c` the linear radiance of a
//! [`LinearImage`] pixel and `k(iso)` the camera's true ISO gain:
//!
//! 1. mean signal in full-scale units: `x = L_c · sensitivity · channel_gain[c] · k(iso)`;
//! 2. shot noise: electrons `n ~ Poisson(x · e(iso))`, `e(iso) = full_well_e / k(iso)`
//!    electrons per full scale, back to signal `n / e(iso)`;
//! 3. plus read noise `Normal(0, read_noise(iso))` and the black level `black_level(iso)`;
//! 4. clipped to `[0, 1]` (saturation), mapped through the channel's response curve
//!    `v = g_c(x)` and quantised: `code = round(255 v)`.
//!
//! Everything a later stage must calibrate (response curves, gains, black levels) is a
//! [`SensorTruth`], one per camera, which the simulator writes into its ground-truth file.
//! Frames are encoded with [`encode`] and read back with [`decode`].

use std::io::Cursor;

use image::{ExtendedColorType, ImageEncoder, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::image::LinearImage;
use crate::dome::ImageEncoding;

/// Largest 8-bit code.
const CODE_MAX: f64 = 255.0;

/// JPEG quality used by [`encode`].
pub const JPEG_QUALITY: u8 = 95;

/// A sensor simulation or frame coding failure.
#[derive(Debug, thiserror::Error)]
pub enum SensorError {
    #[error("ISO {iso} is not in this sensor's ISO table (known: {known:?})")]
    UnknownIso { iso: u16, known: Vec<u16> },
    #[error("invalid sensor truth: {reason}")]
    InvalidTruth { reason: String },
    #[error("radiance image is {width}×{height} but holds {pixels} pixels")]
    ImageSize { width: u32, height: u32, pixels: usize },
    #[error("cannot encode a {width}×{height} frame as {encoding:?}: {source}")]
    Encode {
        width: u32,
        height: u32,
        encoding: ImageEncoding,
        #[source]
        source: image::ImageError,
    },
    #[error("frame bytes are not a decodable PNG or JPEG image ({len} bytes): {source}")]
    Decode {
        len: usize,
        #[source]
        source: image::ImageError,
    },
    #[error("frame decodes to {color:?}, expected 8-bit RGB")]
    DecodeColor { color: image::ColorType },
}

/// A monotone response curve from linear signal `x ∈ [0, 1]` to code value `v ∈ [0, 1]`:
///
/// `g(x) = ((x + β)^(1/γ) − β^(1/γ)) / ((1 + β)^(1/γ) − β^(1/γ))`
///
/// a gamma curve whose offset `β` gives it a finite toe slope at black,
/// `g'(0) = β^(1/γ − 1) / (γ · ((1 + β)^(1/γ) − β^(1/γ)))`. `g(0) = 0`, `g(1) = 1`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseCurve {
    /// Exponent γ (> 0); the curve is `x^(1/γ)` away from the toe.
    pub gamma: f64,
    /// Toe offset β (> 0), in full-scale units.
    pub beta: f64,
}

impl ResponseCurve {
    /// Nominal curve: γ = 2.2, β = 0.001. The toe slope is ≈ 20.6, so one code step above
    /// black is ≈ 1.9e-4 of full scale (≈ 74 dB per 8-bit frame).
    pub const NOMINAL: ResponseCurve = ResponseCurve {
        gamma: 2.2,
        beta: 0.001,
    };

    /// The curve's constants, computed once for repeated evaluation.
    fn prepared(&self) -> PreparedCurve {
        let inv_gamma = self.gamma.recip();
        // β^(1/γ): the curve's value at x = 0 before normalisation.
        let offset = self.beta.powf(inv_gamma);
        // (1 + β)^(1/γ) − β^(1/γ): normalises g(1) to 1.
        let span = (1.0 + self.beta).powf(inv_gamma) - offset;
        PreparedCurve {
            inv_gamma,
            beta: self.beta,
            offset,
            span,
        }
    }

    /// Code value `g(x)` of a linear signal; `x` is clamped to `[0, 1]`.
    pub fn apply(&self, x: f64) -> f64 {
        self.prepared().apply(x)
    }

    /// Linear signal `g⁻¹(v)` of a code value; `v` is clamped to `[0, 1]`.
    pub fn invert(&self, v: f64) -> f64 {
        let v = v.clamp(0.0, 1.0);
        let curve = self.prepared();
        // g⁻¹(v) = (v · span + β^(1/γ))^γ − β
        ((v * curve.span + curve.offset).powf(self.gamma) - self.beta).clamp(0.0, 1.0)
    }

    /// Linear signal at the centre of an 8-bit code: `g⁻¹(code / 255)`.
    pub fn invert_code(&self, code: u8) -> f64 {
        self.invert(f64::from(code) / CODE_MAX)
    }

    /// Slope `g'(x)` of the curve (code value per unit linear signal), `x` clamped to `[0, 1]`.
    pub fn slope(&self, x: f64) -> f64 {
        let x = x.clamp(0.0, 1.0);
        // g'(x) = (x + β)^(1/γ − 1) / (γ · span)
        (x + self.beta).powf(self.gamma.recip() - 1.0) / (self.gamma * self.prepared().span)
    }

    /// 8-bit code of a linear signal without noise: `round(255 g(x))`.
    pub fn code(&self, x: f64) -> u8 {
        self.prepared().code(x)
    }
}

/// A [`ResponseCurve`] with its constants precomputed, for per-pixel use.
#[derive(Clone, Copy, Debug)]
struct PreparedCurve {
    /// 1/γ.
    inv_gamma: f64,
    beta: f64,
    /// β^(1/γ).
    offset: f64,
    /// (1 + β)^(1/γ) − β^(1/γ).
    span: f64,
}

impl PreparedCurve {
    /// `g(x)`, `x` clamped to `[0, 1]`.
    fn apply(&self, x: f64) -> f64 {
        let x = x.clamp(0.0, 1.0);
        // g(x) = ((x + β)^(1/γ) − β^(1/γ)) / span
        (((x + self.beta).powf(self.inv_gamma) - self.offset) / self.span).clamp(0.0, 1.0)
    }

    /// `round(255 g(x))`.
    fn code(&self, x: f64) -> u8 {
        // The clamp makes the cast exact; `apply` already returns [0, 1].
        (CODE_MAX * self.apply(x)).round().clamp(0.0, CODE_MAX) as u8
    }
}

/// The sensor's behaviour at one ISO setting.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IsoResponse {
    pub iso: u16,
    /// True analogue gain relative to the base ISO (ISO50 = 1).
    pub gain: f64,
    /// Black level, full-scale units, added before clipping.
    pub black_level: f64,
    /// Standard deviation of the read noise, full-scale units.
    pub read_noise: f64,
}

/// One camera's true sensor parameters: what radiometric calibration must recover.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorTruth {
    /// Response curve per channel (R, G, B).
    pub response: [ResponseCurve; 3],
    /// Relative channel gain (R, G, B), nominal 1.
    pub channel_gain: [f64; 3],
    /// Full-scale units per unit radiance at ISO50 and channel gain 1; nominal 1.
    pub sensitivity: f64,
    /// Full-well capacity at ISO50, electrons.
    pub full_well_e: f64,
    /// The ISO settings this sensor supports.
    pub iso: Vec<IsoResponse>,
}

/// Nominal full-well capacity at ISO50, electrons.
pub const NOMINAL_FULL_WELL_E: f64 = 16_000.0;

/// Nominal ISO table: ISO50 gain 1, ISO400 gain 8.
pub const NOMINAL_ISO: [IsoResponse; 2] = [
    IsoResponse {
        iso: 50,
        gain: 1.0,
        black_level: 0.002,
        read_noise: 8e-5,
    },
    IsoResponse {
        iso: 400,
        gain: 8.0,
        black_level: 0.005,
        read_noise: 2.5e-4,
    },
];

/// Domain tag that keeps [`SensorTruth::perturbed`] seeds apart from exposure seeds.
const TRUTH_SEED_DOMAIN: u64 = 0x5345_4E53_4F52_5452; // "SENSORTR"

impl SensorTruth {
    /// The nominal sensor: [`ResponseCurve::NOMINAL`] on every channel, unit gains and
    /// sensitivity, [`NOMINAL_FULL_WELL_E`], [`NOMINAL_ISO`].
    pub fn nominal() -> SensorTruth {
        SensorTruth {
            response: [ResponseCurve::NOMINAL; 3],
            channel_gain: [1.0; 3],
            sensitivity: 1.0,
            full_well_e: NOMINAL_FULL_WELL_E,
            iso: NOMINAL_ISO.to_vec(),
        }
    }

    /// A camera's sensor, drawn deterministically from `(seed, camera)`. Each value is
    /// uniform in its range, independently:
    ///
    /// - γ per channel: nominal · (1 ± 4 %);
    /// - β per channel: nominal · [0.8, 1.25], log-uniform (symmetric in ratio);
    /// - channel gains: 1 ± 3 %; sensitivity: 1 ± 2 %;
    /// - ISO400 gain: 8 · (1 ± 3 %) (ISO50 stays the unit gain);
    /// - black level per ISO: nominal · (1 ± 10 %).
    ///
    /// Full well and read noise stay nominal. Changing the draw order changes every truth.
    pub fn perturbed(seed: u64, camera: u16) -> SensorTruth {
        let mut rng = ChaCha8Rng::seed_from_u64(mix64(mix64(seed ^ TRUTH_SEED_DOMAIN) ^ u64::from(camera)));
        let mut relative = |half_width: f64| 1.0 + rng.random_range(-half_width..=half_width);
        let gamma_factors = [relative(0.04), relative(0.04), relative(0.04)];
        let channel_gain = [relative(0.03), relative(0.03), relative(0.03)];
        let sensitivity = relative(0.02);
        let gain_400 = relative(0.03);
        let black_factors = [relative(0.10), relative(0.10)];
        let (ln_lo, ln_hi) = (0.8f64.ln(), 1.25f64.ln());
        let beta_factors: [f64; 3] = std::array::from_fn(|_| rng.random_range(ln_lo..=ln_hi).exp());

        let response = std::array::from_fn(|c| ResponseCurve {
            gamma: ResponseCurve::NOMINAL.gamma * gamma_factors[c],
            beta: ResponseCurve::NOMINAL.beta * beta_factors[c],
        });
        let mut iso = NOMINAL_ISO.to_vec();
        iso[1].gain *= gain_400;
        for (entry, factor) in iso.iter_mut().zip(black_factors) {
            entry.black_level *= factor;
        }
        SensorTruth {
            response,
            channel_gain,
            sensitivity,
            full_well_e: NOMINAL_FULL_WELL_E,
            iso,
        }
    }

    /// Checks that every parameter is finite and in range, and that ISOs are unique.
    pub fn validate(&self) -> Result<(), SensorError> {
        let invalid = |reason: String| Err(SensorError::InvalidTruth { reason });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (c, r) in self.response.iter().enumerate() {
            if !positive(r.gamma) || !positive(r.beta) {
                return invalid(format!("channel {c}: response γ = {}, β = {}", r.gamma, r.beta));
            }
        }
        for (c, g) in self.channel_gain.iter().enumerate() {
            if !positive(*g) {
                return invalid(format!("channel {c}: gain {g}"));
            }
        }
        if !positive(self.sensitivity) {
            return invalid(format!("sensitivity {}", self.sensitivity));
        }
        if !positive(self.full_well_e) {
            return invalid(format!("full well {} e⁻", self.full_well_e));
        }
        for (i, entry) in self.iso.iter().enumerate() {
            let non_negative = |v: f64| v.is_finite() && v >= 0.0;
            if !positive(entry.gain) || !non_negative(entry.black_level) || !non_negative(entry.read_noise) {
                return invalid(format!(
                    "ISO{}: gain {}, black level {}, read noise {}",
                    entry.iso, entry.gain, entry.black_level, entry.read_noise
                ));
            }
            if self.iso[..i].iter().any(|e| e.iso == entry.iso) {
                return invalid(format!("ISO{} listed twice", entry.iso));
            }
        }
        Ok(())
    }

    /// The table entry of one ISO.
    pub fn iso_response(&self, iso: u16) -> Result<&IsoResponse, SensorError> {
        self.iso
            .iter()
            .find(|e| e.iso == iso)
            .ok_or_else(|| SensorError::UnknownIso {
                iso,
                known: self.iso.iter().map(|e| e.iso).collect(),
            })
    }

    /// True gain of an ISO relative to ISO50.
    pub fn iso_gain(&self, iso: u16) -> Result<f64, SensorError> {
        Ok(self.iso_response(iso)?.gain)
    }

    /// Electrons per full-scale unit at an ISO: `full_well_e / gain`. Shot-noise variance
    /// of a signal `x` (full-scale units) is `x / electrons_per_full_scale`.
    pub fn electrons_per_full_scale(&self, iso: u16) -> Result<f64, SensorError> {
        Ok(self.full_well_e / self.iso_gain(iso)?)
    }

    /// Black level at an ISO, full-scale units.
    pub fn black_level(&self, iso: u16) -> Result<f64, SensorError> {
        Ok(self.iso_response(iso)?.black_level)
    }

    /// Read-noise standard deviation at an ISO, full-scale units.
    pub fn read_noise_sigma(&self, iso: u16) -> Result<f64, SensorError> {
        Ok(self.iso_response(iso)?.read_noise)
    }

    /// Noise-free linear signal of one pixel, per channel, in full-scale units: the mean
    /// signal plus the black level, before clipping.
    pub fn expected_signal(&self, radiance: [f32; 3], iso: u16) -> Result<[f64; 3], SensorError> {
        let chain = SignalChain::new(self, iso)?;
        Ok(std::array::from_fn(|c| {
            chain.mean_signal(c, radiance[c]) + chain.black_level
        }))
    }

    /// Noise-free 8-bit code of one pixel: [`expected_signal`](Self::expected_signal)
    /// clipped, through the response curve, rounded.
    pub fn mean_code(&self, radiance: [f32; 3], iso: u16) -> Result<[u8; 3], SensorError> {
        let signal = self.expected_signal(radiance, iso)?;
        Ok(std::array::from_fn(|c| self.response[c].code(signal[c])))
    }

    /// A frame without noise: [`mean_code`](Self::mean_code) of every pixel.
    pub fn expose_noise_free(&self, radiance: &LinearImage, iso: u16) -> Result<RgbImage, SensorError> {
        self.validate()?;
        let chain = SignalChain::new(self, iso)?;
        render_rows(radiance, |_, input, output| {
            for (px, out) in input.iter().zip(output.chunks_exact_mut(3)) {
                for c in 0..3 {
                    out[c] = chain.curves[c].code(chain.mean_signal(c, px[c]) + chain.black_level);
                }
            }
        })
    }

    /// A frame with shot noise, read noise, black level, saturation, response curve and
    /// 8-bit quantisation. Rows are processed in parallel, each with its own ChaCha8 stream
    /// seeded from `(seed, row)`, so the frame depends on `seed` only, not on thread count.
    pub fn expose(&self, radiance: &LinearImage, iso: u16, seed: u64) -> Result<RgbImage, SensorError> {
        self.validate()?;
        let chain = SignalChain::new(self, iso)?;
        render_rows(radiance, |row, input, output| {
            let mut rng = ChaCha8Rng::seed_from_u64(row_seed(seed, row));
            for (px, out) in input.iter().zip(output.chunks_exact_mut(3)) {
                for c in 0..3 {
                    let signal = chain.sample_signal(c, px[c], &mut rng);
                    out[c] = chain.curves[c].code(signal);
                }
            }
        })
    }
}

/// The per-ISO constants of one exposure.
struct SignalChain {
    /// Full-scale units per unit radiance, per channel: `sensitivity · channel_gain · gain`.
    scale: [f64; 3],
    /// Electrons per full-scale unit.
    electrons_per_full_scale: f64,
    black_level: f64,
    read_noise: f64,
    /// Response curve per channel.
    curves: [PreparedCurve; 3],
}

impl SignalChain {
    fn new(truth: &SensorTruth, iso: u16) -> Result<SignalChain, SensorError> {
        let entry = truth.iso_response(iso)?;
        Ok(SignalChain {
            scale: std::array::from_fn(|c| truth.sensitivity * truth.channel_gain[c] * entry.gain),
            electrons_per_full_scale: truth.full_well_e / entry.gain,
            black_level: entry.black_level,
            read_noise: entry.read_noise,
            curves: std::array::from_fn(|c| truth.response[c].prepared()),
        })
    }

    /// Mean signal `x = L · scale` in full-scale units; negative or NaN radiance is 0.
    fn mean_signal(&self, channel: usize, radiance: f32) -> f64 {
        f64::from(radiance).max(0.0) * self.scale[channel]
    }

    /// One noisy signal sample (full-scale units, before clipping): shot noise, read
    /// noise and black level.
    fn sample_signal(&self, channel: usize, radiance: f32, rng: &mut impl Rng) -> f64 {
        let mean = self.mean_signal(channel, radiance);
        // Shot-noise standard deviation, full-scale units: √(x / e).
        let shot_sigma = (mean / self.electrons_per_full_scale).sqrt();
        // More than 10σ above full scale (or infinite): saturated whatever the noise.
        if !mean.is_finite() || mean - 10.0 * (shot_sigma + self.read_noise) > 1.0 {
            return mean;
        }
        // Expected electron count λ = x · e; the count n ~ Poisson(λ).
        let lambda = mean * self.electrons_per_full_scale;
        let electrons = match Poisson::new(lambda) {
            Ok(poisson) => poisson.sample(rng),
            // λ = 0: no photons, no shot noise.
            Err(_) => 0.0,
        };
        let read: f64 = rng.sample(StandardNormal);
        // Signal = n / e + black + read noise.
        electrons / self.electrons_per_full_scale + self.black_level + self.read_noise * read
    }
}

/// Builds an RGB frame of the radiance image's size, filling rows in parallel with
/// `fill(row, radiance_row, rgb_row)`.
fn render_rows(
    radiance: &LinearImage,
    fill: impl Fn(u32, &[[f32; 3]], &mut [u8]) + Sync,
) -> Result<RgbImage, SensorError> {
    let (width, height) = (radiance.width, radiance.height);
    let size_error = || SensorError::ImageSize {
        width,
        height,
        pixels: radiance.pixels.len(),
    };
    let pixel_count = (width as usize)
        .checked_mul(height as usize)
        .ok_or_else(size_error)?;
    if radiance.pixels.len() != pixel_count {
        return Err(size_error());
    }
    let mut rgb = vec![0u8; pixel_count * 3];
    if pixel_count > 0 {
        rgb.par_chunks_mut(width as usize * 3)
            .zip(radiance.pixels.par_chunks(width as usize))
            .enumerate()
            // Row indices fit in u32: there are `height` rows.
            .for_each(|(row, (output, input))| fill(row as u32, input, output));
    }
    RgbImage::from_raw(width, height, rgb).ok_or_else(size_error)
}

/// SplitMix64 finaliser: a bijective 64-bit mix.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// RNG seed of one row of an exposure.
fn row_seed(seed: u64, row: u32) -> u64 {
    mix64(mix64(seed) ^ u64::from(row))
}

/// Encodes a frame: PNG (lossless) or JPEG at [`JPEG_QUALITY`].
pub fn encode(frame: &RgbImage, encoding: ImageEncoding) -> Result<Vec<u8>, SensorError> {
    let mut bytes = Vec::new();
    let (width, height) = frame.dimensions();
    let result = match encoding {
        ImageEncoding::Png => image::codecs::png::PngEncoder::new(&mut bytes).write_image(
            frame.as_raw(),
            width,
            height,
            ExtendedColorType::Rgb8,
        ),
        ImageEncoding::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, JPEG_QUALITY)
            .write_image(frame.as_raw(), width, height, ExtendedColorType::Rgb8),
    };
    result.map_err(|source| SensorError::Encode {
        width,
        height,
        encoding,
        source,
    })?;
    Ok(bytes)
}

/// Decodes a PNG or JPEG frame (format from its magic bytes); it must be 8-bit RGB.
pub fn decode(bytes: &[u8]) -> Result<RgbImage, SensorError> {
    let decoded = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SensorError::Decode {
            len: bytes.len(),
            source: image::ImageError::IoError(e),
        })?
        .decode()
        .map_err(|source| SensorError::Decode {
            len: bytes.len(),
            source,
        })?;
    match decoded {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => Err(SensorError::DecodeColor { color: other.color() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A uniform radiance image whose channel `c` has radiance `radiance[c]`.
    fn uniform(width: u32, height: u32, radiance: [f32; 3]) -> LinearImage {
        let mut img = LinearImage::new(width, height);
        img.pixels.fill(radiance);
        img
    }

    /// Radiance that gives mean signal `x` (full-scale units) on every channel.
    fn radiance_for_signal(truth: &SensorTruth, iso: u16, x: f64) -> [f32; 3] {
        let gain = truth.iso_gain(iso).unwrap();
        std::array::from_fn(|c| (x / (truth.sensitivity * truth.channel_gain[c] * gain)) as f32)
    }

    /// Per-channel pixel values of a frame linearised with the true response.
    fn linearised(truth: &SensorTruth, frame: &RgbImage, channel: usize) -> Vec<f64> {
        frame
            .pixels()
            .map(|p| truth.response[channel].invert_code(p.0[channel]))
            .collect()
    }

    fn mean_and_variance(values: &[f64]) -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (mean, var)
    }

    #[test]
    fn sensor_response_inverts_and_is_monotone() {
        let curves = [
            ResponseCurve::NOMINAL,
            SensorTruth::perturbed(7, 3).response[0],
            SensorTruth::perturbed(7, 150).response[2],
        ];
        for curve in curves {
            let mut previous = -1.0;
            for i in 0..=100_000 {
                let x = f64::from(i) / 100_000.0;
                let v = curve.apply(x);
                assert!((curve.invert(v) - x).abs() < 1e-12, "{curve:?} at x = {x}");
                assert!(v > previous, "{curve:?} not increasing at x = {x}");
                previous = v;
            }
            assert_eq!(curve.apply(0.0), 0.0);
            assert!((curve.apply(1.0) - 1.0).abs() < 1e-15);
        }
    }

    #[test]
    fn sensor_nominal_code_step_above_black() {
        let curve = ResponseCurve::NOMINAL;
        // Code 1 sits ≈ 1.9e-4 of full scale above code 0 (toe slope ≈ 20.6).
        let step = curve.invert_code(1) - curve.invert_code(0);
        assert!((1.8e-4..2.1e-4).contains(&step), "code-1 step {step:e}");
        let toe_step = 1.0 / (CODE_MAX * curve.slope(0.0));
        assert!((toe_step - 1.9e-4).abs() < 0.05e-4, "toe step {toe_step:e}");
        // 0.5 code is the rounding threshold between codes 0 and 1.
        assert_eq!(curve.code(0.9 * curve.invert(0.5 / CODE_MAX)), 0);
        assert_eq!(curve.code(1.1 * curve.invert(0.5 / CODE_MAX)), 1);
    }

    #[test]
    fn sensor_exposure_is_deterministic() {
        let truth = SensorTruth::perturbed(1, 42);
        let mut radiance = LinearImage::new(64, 48);
        for (i, px) in radiance.pixels.iter_mut().enumerate() {
            let r = (i % 97) as f32 / 97.0;
            *px = [0.3 * r, 0.2 * r + 0.01, 0.5 - 0.4 * r];
        }
        let a = truth.expose(&radiance, 400, 9).unwrap();
        let single_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let b = single_thread.install(|| truth.expose(&radiance, 400, 9)).unwrap();
        assert_eq!(a, b, "same seed, different thread count");
        let c = truth.expose(&radiance, 400, 10).unwrap();
        assert_ne!(a, c, "different seeds gave identical frames");
        assert_ne!(SensorTruth::perturbed(1, 42), SensorTruth::perturbed(1, 43));
        assert_eq!(SensorTruth::perturbed(1, 42), SensorTruth::perturbed(1, 42));
    }

    #[test]
    fn sensor_perturbed_stays_in_documented_ranges() {
        let nominal = SensorTruth::nominal();
        for camera in 0..151 {
            let t = SensorTruth::perturbed(5, camera);
            t.validate().unwrap();
            for c in 0..3 {
                let ratio = t.response[c].gamma / nominal.response[c].gamma;
                assert!((0.96..=1.04).contains(&ratio));
                let ratio = t.response[c].beta / nominal.response[c].beta;
                assert!((0.8 - 1e-12..=1.25 + 1e-12).contains(&ratio));
                assert!((0.97..=1.03).contains(&t.channel_gain[c]));
            }
            assert!((0.98..=1.02).contains(&t.sensitivity));
            assert!((8.0 * 0.97..=8.0 * 1.03).contains(&t.iso_gain(400).unwrap()));
            assert_eq!(t.iso_gain(50).unwrap(), 1.0);
            for iso in [50, 400] {
                let ratio = t.black_level(iso).unwrap() / nominal.black_level(iso).unwrap();
                assert!((0.9..=1.1).contains(&ratio));
            }
        }
    }

    #[test]
    fn sensor_unknown_iso_is_an_error() {
        let truth = SensorTruth::nominal();
        let err = truth.expose(&uniform(4, 4, [0.1; 3]), 200, 0).unwrap_err();
        assert!(matches!(err, SensorError::UnknownIso { iso: 200, .. }), "{err}");
        assert!(err.to_string().contains("ISO 200"), "{err}");
    }

    #[test]
    fn sensor_rejects_inconsistent_image_and_truth() {
        let truth = SensorTruth::nominal();
        let mut radiance = uniform(4, 4, [0.1; 3]);
        radiance.pixels.pop();
        assert!(matches!(
            truth.expose(&radiance, 50, 0),
            Err(SensorError::ImageSize { .. })
        ));
        let mut bad = SensorTruth::nominal();
        bad.iso[1].read_noise = f64::NAN;
        assert!(matches!(
            bad.expose(&uniform(4, 4, [0.1; 3]), 50, 0),
            Err(SensorError::InvalidTruth { .. })
        ));
        let empty = truth.expose(&LinearImage::new(0, 5), 50, 0).unwrap();
        assert_eq!(empty.dimensions(), (0, 5));
    }

    #[test]
    fn sensor_saturates_and_shows_black_level() {
        let truth = SensorTruth::nominal();
        for iso in [50, 400] {
            let bright = truth
                .expose(&uniform(64, 64, [1e3, 2.0, f32::INFINITY]), iso, 3)
                .unwrap();
            assert!(
                bright.as_raw().iter().all(|&c| c == 255),
                "ISO{iso} not saturated"
            );

            let dark = truth.expose(&uniform(128, 128, [0.0; 3]), iso, 4).unwrap();
            let black = truth.black_level(iso).unwrap();
            for c in 0..3 {
                // Expected code value of the black level, before rounding.
                let black_code = CODE_MAX * truth.response[c].apply(black);
                let codes: Vec<f64> = dark.pixels().map(|p| f64::from(p.0[c])).collect();
                let mean = codes.iter().sum::<f64>() / codes.len() as f64;
                assert!(
                    (mean - black_code).abs() < 0.25,
                    "ISO{iso} channel {c}: mean dark code {mean}, black level code {black_code}"
                );
                // Read noise in codes; no pixel strays more than 5σ (plus rounding) from black.
                let sigma_codes =
                    CODE_MAX * truth.response[c].slope(black) * truth.read_noise_sigma(iso).unwrap();
                let worst = codes.iter().map(|k| (k - black_code).abs()).fold(0.0, f64::max);
                assert!(
                    worst <= 0.5 + 5.0 * sigma_codes,
                    "ISO{iso} channel {c}: dark code {worst} codes from black, σ = {sigma_codes} codes"
                );
                eprintln!("ISO{iso} channel {c}: mean dark code {mean:.3}, black level code {black_code:.3}");
            }
        }
    }

    /// Photon transfer: fits variance = a + b · mean of the linearised signal over 8 levels
    /// and returns (measured b, model b = 1 / electrons per full scale).
    ///
    /// Quantisation: an 8-bit code is `round(255 g(x))`; with noise of at least about a code
    /// (true at every level here: σ ≥ 1.1 codes at ISO50, more at ISO400), the rounding
    /// error is uniform over one code step and independent of the signal, so it adds
    /// Δv²/12 in code value, Δv = 1/255. Linearised, that is Δx²/12 with
    /// Δx = g⁻¹(v + Δv/2) − g⁻¹(v − Δv/2) the linear width of the code step at the level
    /// (Sheppard's correction). Because Δx ∝ 1/g'(x) ∝ x^(1 − 1/γ), Δx²/12 grows almost in
    /// proportion to the mean and at ISO50 would add ≈ 8 % to the slope; it is subtracted.
    fn photon_transfer_slope(truth: &SensorTruth, iso: u16) -> (f64, f64) {
        let levels = [0.02, 0.04, 0.08, 0.15, 0.25, 0.35, 0.45, 0.6];
        let black = truth.black_level(iso).unwrap();
        let mut points = Vec::new();
        for (i, &level) in levels.iter().enumerate() {
            let radiance = uniform(256, 256, radiance_for_signal(truth, iso, level));
            let frame = truth.expose(&radiance, iso, 100 + i as u64).unwrap();
            for c in 0..3 {
                let curve = truth.response[c];
                let (mean, variance) = mean_and_variance(&linearised(truth, &frame, c));
                let v = curve.apply(mean);
                let code_width = curve.invert(v + 0.5 / CODE_MAX) - curve.invert(v - 0.5 / CODE_MAX);
                let quantisation = code_width * code_width / 12.0;
                points.push((mean - black, variance - quantisation));
            }
        }
        // Least squares for variance = a + b · mean.
        let n = points.len() as f64;
        let mean_x = points.iter().map(|p| p.0).sum::<f64>() / n;
        let mean_y = points.iter().map(|p| p.1).sum::<f64>() / n;
        let sxy: f64 = points.iter().map(|p| (p.0 - mean_x) * (p.1 - mean_y)).sum();
        let sxx: f64 = points.iter().map(|p| (p.0 - mean_x).powi(2)).sum();
        let slope = sxy / sxx;
        let model = 1.0 / truth.electrons_per_full_scale(iso).unwrap();
        eprintln!(
            "photon transfer ISO{iso}: slope {slope:.6e}, model {model:.6e}, ratio {:.4}",
            slope / model
        );
        (slope, model)
    }

    #[test]
    fn sensor_noise_follows_photon_transfer() {
        let truth = SensorTruth::perturbed(11, 77);
        for iso in [50, 400] {
            let (slope, model) = photon_transfer_slope(&truth, iso);
            assert!(
                (slope / model - 1.0).abs() < 0.05,
                "ISO{iso}: slope {slope:e}, model {model:e}"
            );
        }
    }

    #[test]
    fn sensor_iso_ratio_matches_true_gain() {
        let truth = SensorTruth::perturbed(11, 78);
        // Mid grey: 5 % of full scale at ISO50, ≈ 40 % at ISO400.
        let radiance = uniform(128, 128, radiance_for_signal(&truth, 50, 0.05));
        let signal = |iso: u16, seed: u64| -> [f64; 3] {
            let frame = truth.expose(&radiance, iso, seed).unwrap();
            let black = truth.black_level(iso).unwrap();
            std::array::from_fn(|c| mean_and_variance(&linearised(&truth, &frame, c)).0 - black)
        };
        let (low, high) = (signal(50, 1), signal(400, 2));
        let gain = truth.iso_gain(400).unwrap() / truth.iso_gain(50).unwrap();
        for c in 0..3 {
            let ratio = high[c] / low[c];
            eprintln!("ISO400/ISO50 channel {c}: measured {ratio:.5}, true {gain:.5}");
            assert!(
                (ratio / gain - 1.0).abs() < 0.01,
                "channel {c}: ratio {ratio}, gain {gain}"
            );
        }
    }

    #[test]
    fn sensor_noise_free_helpers_agree_with_mean() {
        let truth = SensorTruth::perturbed(2, 9);
        let px = [0.1f32, 0.2, 0.3];
        let signal = truth.expected_signal(px, 400).unwrap();
        let codes = truth.mean_code(px, 400).unwrap();
        let frame = truth.expose_noise_free(&uniform(3, 2, px), 400).unwrap();
        for c in 0..3 {
            let x =
                f64::from(px[c]) * truth.sensitivity * truth.channel_gain[c] * truth.iso_gain(400).unwrap()
                    + truth.black_level(400).unwrap();
            assert!((signal[c] - x).abs() < 1e-12);
            assert_eq!(codes[c], truth.response[c].code(x));
        }
        assert!(frame.pixels().all(|p| p.0 == codes));
    }

    #[test]
    fn sensor_png_round_trips_and_garbage_fails() {
        let truth = SensorTruth::perturbed(3, 5);
        let mut radiance = LinearImage::new(37, 23);
        for (i, px) in radiance.pixels.iter_mut().enumerate() {
            *px = [(i % 13) as f32 / 13.0, (i % 7) as f32 / 14.0, 0.02];
        }
        let frame = truth.expose(&radiance, 50, 8).unwrap();
        let png = encode(&frame, ImageEncoding::Png).unwrap();
        assert_eq!(decode(&png).unwrap(), frame);

        let jpeg = encode(&frame, ImageEncoding::Jpeg).unwrap();
        let back = decode(&jpeg).unwrap();
        assert_eq!(back.dimensions(), frame.dimensions());

        assert!(matches!(
            decode(b"not an image at all"),
            Err(SensorError::Decode { .. })
        ));
        let mut truncated = png.clone();
        truncated.truncate(png.len() / 2);
        assert!(matches!(decode(&truncated), Err(SensorError::Decode { .. })));
        assert!(matches!(decode(&[]), Err(SensorError::Decode { .. })));
    }

    #[test]
    fn sensor_truth_serde_round_trips() {
        let truth = SensorTruth::perturbed(4, 120);
        let text = toml::to_string(&truth).unwrap();
        let back: SensorTruth = toml::from_str(&text).unwrap();
        assert_eq!(back, truth);
    }
}
