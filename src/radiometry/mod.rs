//! Radiometry: response curves, exposure calibration, HDR merge and white balance
//! (Rump et al. 2008, §4.2 "Dynamic Range" and §4.3 "Radiometric Calibration").
//!
//! The dome measures each (camera, flash) pair in several exposure loops, darkest first
//! (the paper's FQ2/ISO50, FQ1/ISO50, FQ0/ISO50, FQ0/ISO400). The stages, each a `pub fn`
//! that reads files and writes files:
//!
//! 1. [`calibrate_session`]: from the frames of a session, recover for every camera and
//!    channel the inverse response `h(z)` (linear signal at 8-bit code z), the black level
//!    of every ISO, and the true relative exposure of every loop, factorised into a
//!    flash-quantity ratio per flash and an ISO gain per camera. Written as a versioned
//!    TOML [`RadiometricCalibration`] file.
//! 2. [`merge_session`]: for every (camera, flash), merge the loops into one linear image
//!    ([`merge::merge_group`]), white-balance it against the reflectance standards
//!    ([`whitebalance`]), and write an OpenEXR f32 file ([`hdr`]).
//!
//! Signal model (the one every stage inverts), for camera c, flash f, loop k, channel ch:
//!
//! `h_c,ch(Z) = b_c,ch(iso_k) + t_c,f,k · X`,   `t_c,f,k = Q_f(fq_k)·K_c(iso_k) / (Q_f(fq_0)·K_c(iso_0))`
//!
//! with Z the recorded code, b the black level (it shifts with the ISO gain), X the
//! linear signal loop 0 would record (the merged HDR value, before white balance), Q_f
//! the energy of flash f at a flash-quantity step and K_c the gain of camera c at an ISO.
//!
//! Modules:
//! - [`response`]: hat weights and the Debevec–Malik-style solve of one camera's curves.
//! - [`calibration`]: the calibration file.
//! - [`calibrate`]: sample extraction from a session and the alternating solve.
//! - [`standards`]: where the reflectance standards are in a camera's image.
//! - [`merge`]: the HDR merge of one (camera, flash) and of a whole session.
//! - [`whitebalance`]: the empirical-line fit per camera × flash.
//! - [`hdr`]: the HDR file (OpenEXR) writer and reader.
//! - [`frames`]: reading a session's frames.

use std::path::PathBuf;

pub mod calibrate;
pub mod calibration;
pub mod frames;
pub mod hdr;
pub mod joint;
pub mod merge;
pub mod response;
pub mod standards;
pub mod whitebalance;

pub use calibrate::{CalibrateOptions, CalibrationReport, calibrate_session};
pub use calibration::{CameraCalibration, FlashCalibration, RadiometricCalibration};
pub use merge::{MergeOptions, MergeProgress, MergeReport, merge_session};

/// Number of 8-bit codes.
pub const CODES: usize = 256;

/// Largest 8-bit code.
pub const CODE_MAX: u8 = 255;

/// Channel names, in the order of every `[_; 3]` in this module.
pub const CHANNELS: [&str; 3] = ["R", "G", "B"];

/// A radiometric stage that failed. Every variant names the file, camera or frame.
#[derive(Debug, thiserror::Error)]
pub enum RadiometryError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Session(#[from] crate::capture::session::SessionError),
    #[error(transparent)]
    Journal(#[from] crate::capture::journal::JournalError),
    #[error("{}: frame {frame}: cannot decode: {source}", path.display())]
    Decode {
        path: PathBuf,
        frame: String,
        source: image::ImageError,
    },
    #[error("{}: frame {frame} decodes to {color:?}, expected 8-bit RGB", path.display())]
    NotRgb8 {
        path: PathBuf,
        frame: String,
        color: image::ColorType,
    },
    #[error("{}: frame {frame} is {width}×{height}, but camera {camera}'s other frames are {expected_width}×{expected_height}", path.display())]
    FrameSize {
        path: PathBuf,
        frame: String,
        camera: u16,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("camera {camera}: reflectance standards: {reason}")]
    Standards { camera: u16, reason: String },
    #[error("camera {camera}: response fit: {reason}")]
    Fit { camera: u16, reason: String },
    #[error("exposure fit: {reason}")]
    ExposureFit { reason: String },
    #[error("{}: {message}", path.display())]
    CalibrationFile { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    Mismatch { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Exr {
        path: PathBuf,
        source: exr::error::Error,
    },
    #[error("{}: {message}", path.display())]
    HdrFile { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    NoData { path: PathBuf, message: String },
}

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> RadiometryError + '_ {
    move |source| RadiometryError::Io {
        path: path.to_path_buf(),
        source,
    }
}
