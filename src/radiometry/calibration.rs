//! The radiometric calibration file (TOML, `format_version = 1`), which sessions refer to
//! and [`merge_session`](super::merge_session) reads. Format in README.md, "Radiometric
//! calibration"; in short:
//!
//! ```toml
//! format_version = 1
//! kind = "paintdome-radiometric"
//! rig = "mini-dome"                # must match the session's rig
//! software = "paintdome 0.1.0"
//! created = "2026-12-13T12:00:00Z"
//! source_session = "/data/sessions/calib-01"
//! loops = [{ index = 0, flash_quantity = 2, iso = 50 }, …]   # as calibrated
//!
//! [[cameras]]
//! id = 0
//! serial = "UNASSIGNED-000"       # the camera at this position when calibrated
//! [cameras.inverse_response]      # h(z): linear signal (full scale = 1) at code z = 0…255
//! r = [0.0, …, 1.0]                 # h(0) = 0, h(255) = 1 by convention
//! g = […]
//! b = […]
//! [[cameras.iso]]
//! iso = 400
//! gain = 8.05                      # K_c(iso) / K_c(lowest iso)
//! gain_standard_error = 0.0004     # relative
//! black_level = [0.0041, 0.0043, 0.0040]   # b(iso) per channel, units of h
//! black_code = [14.3, 14.6, 14.2]  # mean code of unlit pixels
//! [cameras.fit]                    # diagnostics
//! …
//!
//! [[flashes]]
//! id = 0
//! [[flashes.quantity]]
//! flash_quantity = 1
//! ratio = 0.0641                   # Q_f(fq) / Q_f(strongest step in the loops)
//! standard_error = 0.0005          # relative
//! measured = true                  # false: no frame carried the step above the noise floor
//! ```
//!
//! The relative exposure of loop k for (camera c, flash f) is
//! `t = Q_f(fq_k)·K_c(iso_k) / (Q_f(fq_0)·K_c(iso_0))` ([`RadiometricCalibration::relative_exposure`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::response::InverseResponse;
use super::{CODES, RadiometryError, io_err};
use crate::rig::toml_file::{self, FieldProblem, Rejected};
use crate::rig::{ExposureLoop, MAX_CAMERAS, MAX_LOOPS, Rig};

/// The calibration file format version this build reads and writes.
pub const CALIBRATION_FORMAT_VERSION: u32 = 1;

/// The `kind` field of a radiometric calibration file.
pub const CALIBRATION_KIND: &str = "paintdome-radiometric";

/// A loop's settings as calibrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    pub index: u8,
    pub flash_quantity: u8,
    pub iso: u16,
}

impl From<&ExposureLoop> for LoopSettings {
    fn from(l: &ExposureLoop) -> Self {
        LoopSettings {
            index: l.index,
            flash_quantity: l.flash_quantity,
            iso: l.iso,
        }
    }
}

/// Per-channel inverse response tables, 256 values each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InverseResponseTables {
    pub r: Vec<f64>,
    pub g: Vec<f64>,
    pub b: Vec<f64>,
}

impl InverseResponseTables {
    pub fn channel(&self, ch: usize) -> &[f64] {
        match ch {
            0 => &self.r,
            1 => &self.g,
            _ => &self.b,
        }
    }
}

/// One ISO of one camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IsoCalibration {
    pub iso: u16,
    /// Gain relative to the camera's lowest ISO in the loops, K_c(iso) / K_c(iso_min).
    pub gain: f64,
    /// Relative standard error of `gain`.
    pub gain_standard_error: f64,
    /// Black level b(iso) per channel, in the units of the inverse response: only
    /// `h(Z) − b` is measured; b itself rests on the convention h(0) = 0 and on the
    /// curve's extrapolation below the lowest usable code (differences between ISOs are
    /// measured).
    pub black_level: [f64; 3],
    /// Mean code of unlit pixels per channel (the black level in codes, measured in the
    /// frames); the noise floor lies `noise_floor_codes` above it.
    pub black_code: [f64; 3],
}

/// Diagnostics of one camera's fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFit {
    /// Pixel samples (standards and others) and observations (sample × loop × channel).
    pub samples: usize,
    pub observations: usize,
    /// RMS residual of the weighted fit, 8-bit codes.
    pub rms_codes: f64,
    /// Standards located in the images, and their eroded pixel counts.
    pub standards_located: usize,
    pub standard_pixels: Vec<usize>,
    /// RMS distance of the standards' centroids from the corrected nominal prediction.
    pub registration_residual_px: f64,
    /// Channels without usable samples: they keep the generic starting curve.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub uncalibrated_channels: Vec<String>,
}

/// One camera's calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCalibration {
    pub id: u16,
    /// The USB serial of the camera at this position when calibrated.
    pub serial: String,
    pub inverse_response: InverseResponseTables,
    pub iso: Vec<IsoCalibration>,
    pub fit: CameraFit,
}

impl CameraCalibration {
    /// The inverse response of one channel.
    pub fn response(&self, ch: usize) -> InverseResponse {
        let t = self.inverse_response.channel(ch);
        InverseResponse {
            h: std::array::from_fn(|z| t.get(z).copied().unwrap_or(f64::NAN)),
        }
    }

    pub fn iso(&self, iso: u16) -> Option<&IsoCalibration> {
        self.iso.iter().find(|e| e.iso == iso)
    }
}

/// One flash-quantity step of one flash.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantityRatio {
    pub flash_quantity: u8,
    /// Energy relative to the strongest step in the loops, Q_f(fq) / Q_f(fq_min).
    pub ratio: f64,
    /// Relative standard error of `ratio`.
    pub standard_error: f64,
    /// Whether frames carried the step above the noise floor; if not, `ratio` is the
    /// mean of the measured flashes.
    pub measured: bool,
}

/// One flash's calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlashCalibration {
    pub id: u16,
    pub quantity: Vec<QuantityRatio>,
}

impl FlashCalibration {
    pub fn ratio(&self, fq: u8) -> Option<f64> {
        self.quantity
            .iter()
            .find(|q| q.flash_quantity == fq)
            .map(|q| q.ratio)
    }
}

fn unrecorded() -> f64 {
    f64::NAN
}

/// How the calibration was fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSummary {
    pub iterations: usize,
    pub converged: bool,
    /// Largest change of any log exposure in the last iteration.
    pub last_change: f64,
    /// The same in units of that exposure's standard error (the other parameters held);
    /// `converged` when it fell below the tolerance (0.1 by default). NaN in files
    /// written before it was recorded.
    #[serde(default = "unrecorded")]
    pub last_change_standard_errors: f64,
    pub max_code: u8,
    pub noise_floor_codes: f64,
    pub smoothness: f64,
}

/// A radiometric calibration: response curves, black levels, ISO gains and flash ratios.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadiometricCalibration {
    /// Must be [`CALIBRATION_FORMAT_VERSION`].
    pub format_version: u32,
    /// Must be [`CALIBRATION_KIND`].
    pub kind: String,
    /// The rig's name.
    pub rig: String,
    pub software: String,
    /// RFC 3339, UTC.
    pub created: String,
    pub source_session: String,
    pub loops: Vec<LoopSettings>,
    pub cameras: Vec<CameraCalibration>,
    pub flashes: Vec<FlashCalibration>,
    pub fit: FitSummary,
}

impl RadiometricCalibration {
    pub fn camera(&self, id: u16) -> Option<&CameraCalibration> {
        self.cameras.iter().find(|c| c.id == id)
    }

    pub fn flash(&self, id: u16) -> Option<&FlashCalibration> {
        self.flashes.iter().find(|f| f.id == id)
    }

    /// The relative exposure of loop `k` for (camera, flash), relative to loop 0:
    /// `Q_f(fq_k)·K_c(iso_k) / (Q_f(fq_0)·K_c(iso_0))` (the factorisation of §4.2's loops
    /// into flash quantity and ISO gain).
    pub fn relative_exposure(&self, camera: u16, flash: u16, exposure_loop: usize) -> Option<f64> {
        let l = self.loops.get(exposure_loop)?;
        let l0 = self.loops.first()?;
        let c = self.camera(camera)?;
        let f = self.flash(flash)?;
        let e = |l: &LoopSettings| Some(f.ratio(l.flash_quantity)? * c.iso(l.iso)?.gain);
        Some(e(l)? / e(l0)?)
    }

    pub fn to_toml(&self) -> Result<String, String> {
        toml::to_string(self).map_err(|e| e.to_string())
    }

    /// Parses and validates a calibration; `path` names the file in errors, which carry
    /// the line, the field and the camera like a rig file's.
    pub fn from_toml(text: &str, path: &Path) -> Result<RadiometricCalibration, RadiometryError> {
        let path = path.to_path_buf();
        toml_file::parse_validated(text, |l, line| l.camera_id_at_line(line), Self::problems).map_err(|r| {
            match r {
                Rejected::Parse {
                    line,
                    column,
                    camera,
                    message,
                } => RadiometryError::CalibrationParse {
                    path,
                    line,
                    column,
                    camera,
                    message,
                },
                Rejected::Invalid(problems) => RadiometryError::CalibrationInvalid { path, problems },
            }
        })
    }

    /// Reads and validates a calibration file.
    pub fn load(path: &Path) -> Result<RadiometricCalibration, RadiometryError> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::from_toml(&text, path)
    }

    /// Writes the file atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), RadiometryError> {
        let text = self
            .to_toml()
            .map_err(|message| RadiometryError::CalibrationFile {
                path: path.to_path_buf(),
                message,
            })?;
        write_atomic(path, text.as_bytes())
    }

    /// Everything wrong with a parsed file; empty if it is valid. Lines are not set.
    pub fn problems(&self) -> Vec<FieldProblem> {
        let mut out: Vec<FieldProblem> =
            toml_file::format_version_problem(self.format_version, CALIBRATION_FORMAT_VERSION)
                .into_iter()
                .collect();
        let mut bad = |field: String, camera: Option<u16>, message: String| {
            out.push(FieldProblem::new(field, camera, message))
        };
        if self.kind != CALIBRATION_KIND {
            bad(
                "kind".into(),
                None,
                format!("kind {:?} is not {CALIBRATION_KIND:?}", self.kind),
            );
        }
        if self.loops.is_empty() || self.loops.len() > MAX_LOOPS {
            bad(
                "loops".into(),
                None,
                format!("{} loops: 1 to {MAX_LOOPS} are required", self.loops.len()),
            );
        }
        for (i, l) in self.loops.iter().enumerate() {
            if usize::from(l.index) != i {
                bad(
                    format!("loops[{i}].index"),
                    None,
                    format!(
                        "loops are numbered 0, 1, … in order: entry {i} has index {}",
                        l.index
                    ),
                );
            }
            if l.iso == 0 {
                bad(format!("loops[{i}].iso"), None, "ISO must be positive".into());
            }
        }
        if self.cameras.len() > MAX_CAMERAS || self.flashes.len() > MAX_CAMERAS {
            bad(
                "cameras".into(),
                None,
                format!(
                    "{} cameras and {} flashes: at most {MAX_CAMERAS} each",
                    self.cameras.len(),
                    self.flashes.len()
                ),
            );
            return out;
        }
        for (i, c) in self.cameras.iter().enumerate() {
            let id = Some(c.id);
            if self.cameras[..i].iter().any(|o| o.id == c.id) {
                bad(
                    format!("cameras[{i}].id"),
                    id,
                    format!("duplicate camera id {}", c.id),
                );
            }
            // h(255) of each channel, where its table is usable: the white level.
            let mut white = [None; 3];
            for (ch, name) in ["r", "g", "b"].into_iter().enumerate() {
                let field = format!("cameras[{i}].inverse_response.{name}");
                let h = c.inverse_response.channel(ch);
                if h.len() != CODES {
                    bad(field, id, format!("{} values, expected {CODES}", h.len()));
                } else if let Some(z) = h.iter().position(|v| !v.is_finite()) {
                    bad(field, id, format!("h({z}) = {} is not finite", h[z]));
                } else if let Some(z) = (1..CODES).find(|&z| h[z] < h[z - 1]) {
                    bad(
                        field,
                        id,
                        format!(
                            "not monotone: h({z}) = {} is below h({}) = {}",
                            h[z],
                            z - 1,
                            h[z - 1]
                        ),
                    );
                } else if h[CODES - 1] <= h[0] {
                    bad(
                        field,
                        id,
                        format!("flat: h(255) = {} ≤ h(0) = {}", h[CODES - 1], h[0]),
                    );
                } else {
                    white[ch] = Some(h[CODES - 1]);
                }
            }
            for (j, e) in c.iso.iter().enumerate() {
                let at = |f: &str| format!("cameras[{i}].iso[{j}].{f}");
                if e.iso == 0 || c.iso[..j].iter().any(|o| o.iso == e.iso) {
                    bad(at("iso"), id, format!("ISO{} is zero or listed twice", e.iso));
                }
                if !(e.gain.is_finite() && e.gain > 0.0) {
                    bad(at("gain"), id, format!("must be finite and > 0, got {}", e.gain));
                }
                if e.gain_standard_error.is_nan() || e.gain_standard_error < 0.0 {
                    bad(
                        at("gain_standard_error"),
                        id,
                        format!("must be ≥ 0, got {}", e.gain_standard_error),
                    );
                }
                for (ch, white) in white.iter().enumerate() {
                    let b = e.black_level[ch];
                    let below_white = white.is_none_or(|w| b < w);
                    if !(b.is_finite() && b >= 0.0 && below_white) {
                        bad(
                            at("black_level"),
                            id,
                            format!(
                                "{}: must be finite, ≥ 0 and below the white level h(255), got {b}",
                                super::CHANNELS[ch]
                            ),
                        );
                    }
                    let z = e.black_code[ch];
                    if !(z.is_finite() && (0.0..f64::from(super::CODE_MAX)).contains(&z)) {
                        bad(
                            at("black_code"),
                            id,
                            format!("{}: must be a code in [0, 255), got {z}", super::CHANNELS[ch]),
                        );
                    }
                }
            }
            for l in &self.loops {
                if c.iso(l.iso).is_none() {
                    bad(
                        format!("cameras[{i}].iso"),
                        id,
                        format!("no entry for ISO{} of loop {}", l.iso, l.index),
                    );
                }
            }
        }
        for (i, f) in self.flashes.iter().enumerate() {
            if self.flashes[..i].iter().any(|o| o.id == f.id) {
                bad(
                    format!("flashes[{i}].id"),
                    None,
                    format!("duplicate flash id {}", f.id),
                );
            }
            for (j, q) in f.quantity.iter().enumerate() {
                let at = |s: &str| format!("flashes[{i}].quantity[{j}].{s}");
                if f.quantity[..j]
                    .iter()
                    .any(|o| o.flash_quantity == q.flash_quantity)
                {
                    bad(
                        at("flash_quantity"),
                        None,
                        format!("flash {}: FQ{} listed twice", f.id, q.flash_quantity),
                    );
                }
                if !(q.ratio.is_finite() && q.ratio > 0.0) {
                    bad(
                        at("ratio"),
                        None,
                        format!("flash {}: must be finite and > 0, got {}", f.id, q.ratio),
                    );
                }
                if q.standard_error.is_nan() || q.standard_error < 0.0 {
                    bad(
                        at("standard_error"),
                        None,
                        format!("flash {}: must be ≥ 0, got {}", f.id, q.standard_error),
                    );
                }
            }
            for l in &self.loops {
                if f.ratio(l.flash_quantity).is_none() {
                    bad(
                        format!("flashes[{i}].quantity"),
                        None,
                        format!(
                            "flash {}: no ratio for FQ{} of loop {}",
                            f.id, l.flash_quantity, l.index
                        ),
                    );
                }
            }
        }
        let fit = &self.fit;
        if !(fit.noise_floor_codes.is_finite() && fit.noise_floor_codes >= 0.0) {
            bad(
                "fit.noise_floor_codes".into(),
                None,
                format!("must be finite and ≥ 0, got {}", fit.noise_floor_codes),
            );
        }
        out
    }

    /// Checks that the calibration fits a rig: same name, cameras, serials and loops.
    pub fn check_rig(&self, rig: &Rig, path: &Path) -> Result<(), RadiometryError> {
        let bad = |message: String| RadiometryError::Mismatch {
            path: path.to_path_buf(),
            message,
        };
        if self.rig != rig.name {
            return Err(bad(format!(
                "calibrated for rig {:?}, the session's rig is {:?}",
                self.rig, rig.name
            )));
        }
        let loops: Vec<LoopSettings> = rig.loops.iter().map(LoopSettings::from).collect();
        if loops != self.loops {
            return Err(bad(format!(
                "calibrated loops {:?} differ from the session's {:?}",
                self.loops, loops
            )));
        }
        for cam in &rig.cameras {
            let c = self
                .camera(cam.id)
                .ok_or_else(|| bad(format!("camera {} is not calibrated", cam.id)))?;
            if c.serial != cam.usb.serial {
                return Err(bad(format!(
                    "camera {}: calibrated serial {:?}, the session's camera is {:?}",
                    cam.id, c.serial, cam.usb.serial
                )));
            }
            if self.flash(cam.id).is_none() {
                return Err(bad(format!("flash {} is not calibrated", cam.id)));
            }
        }
        Ok(())
    }
}

/// Writes `bytes` to a temporary file beside `path`, fsyncs it and renames it into place.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RadiometryError> {
    use std::io::Write;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io_err(path))
}
