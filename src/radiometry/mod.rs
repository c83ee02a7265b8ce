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

use crate::capture::session::SessionLayout;
use crate::rig::toml_file::{camera_suffix, format_problems};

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
pub use merge::{MergeOptions, MergePass, MergeProgress, MergeReport, merge_session};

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
    #[error("{}:{line}:{column}: {message}{}", path.display(), camera_suffix(*camera))]
    CalibrationParse {
        path: PathBuf,
        line: usize,
        column: usize,
        camera: Option<u16>,
        message: String,
    },
    #[error("{}: invalid radiometric calibration ({} problem{}):\n{}", path.display(), problems.len(),
        if problems.len() == 1 { "" } else { "s" }, format_problems(path, problems))]
    CalibrationInvalid {
        path: PathBuf,
        problems: Vec<crate::rig::FieldProblem>,
    },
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
    #[error("geometric calibration: {0}")]
    Geometry(#[from] crate::calibration::file::CalibrationFileError),
}

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> RadiometryError + '_ {
    move |source| RadiometryError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where a session finds its radiometric calibration: `SESSION/calibration/radiometric.toml`
/// (written by [`calibrate_stage`], or copied there from a calibration capture with
/// `paintdome calibrate radiometric --session CAPTURE --out SESSION/calibration/radiometric.toml`).
pub fn session_calibration_file(session_dir: &std::path::Path) -> PathBuf {
    SessionLayout::new(session_dir).radiometric_calibration()
}

/// Where a session's HDR images go: `SESSION/HDR` (`HDR/LNNN/CNNN.exr`, `HDR/hdr.toml`).
pub fn session_hdr_dir(session_dir: &std::path::Path) -> PathBuf {
    SessionLayout::new(session_dir).hdr_dir()
}

/// Pipeline stage: HDR merge and white balance of the session in `session_dir` with its
/// calibration ([`session_calibration_file`]), written under [`session_hdr_dir`]. Returns
/// a one-line summary.
pub fn hdr_stage(session_dir: &std::path::Path) -> Result<String, RadiometryError> {
    let calibration = session_calibration_file(session_dir);
    if !calibration.is_file() {
        return Err(RadiometryError::NoData {
            path: calibration,
            message: "no radiometric calibration: run `paintdome calibrate radiometric` on a calibration capture and write it here".into(),
        });
    }
    let out = session_hdr_dir(session_dir);
    let report = merge_session(session_dir, &calibration, &out, &MergeOptions::default(), &|_| {})?;
    Ok(merge_summary(&report, &out))
}

/// One line about a merge.
pub fn merge_summary(report: &MergeReport, out: &std::path::Path) -> String {
    let balanced = report.groups.iter().filter(|g| g.white_balance.is_some()).count();
    let flagged = report
        .groups
        .iter()
        .filter(|g| g.white_balance.is_none() && !g.note.starts_with("skipped"))
        .count();
    // The flashes' emissions relative to their geometric mean: an operator's view of
    // the flash drift that the white balance removed.
    let spread = (0..3)
        .map(|ch| {
            let g = report.flash_gains.iter().map(|f| f.gain[ch]);
            let (lo, hi) = g.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
            format!("{} {lo:.3}–{hi:.3}", CHANNELS[ch])
        })
        .collect::<Vec<_>>()
        .join(", ");
    let flashes = if report.flash_gains.is_empty() {
        String::new()
    } else {
        format!("; flash emissions {spread} of their mean")
    };
    format!(
        "HDR: {} (camera, flash) merged, {} skipped, {balanced} white-balanced, {flagged} without white balance{flashes}; geometry {}; {}",
        report.written,
        report.skipped,
        report.geometry,
        out.display()
    )
}

/// Recalibration stage: radiometric calibration from the (calibration) capture in
/// `session_dir`, written to [`session_calibration_file`]. Returns a one-line summary.
pub fn calibrate_stage(session_dir: &std::path::Path) -> Result<String, RadiometryError> {
    let out = session_calibration_file(session_dir);
    let report = calibrate_session(session_dir, &out, &CalibrateOptions::default())?;
    Ok(calibration_summary(&report.calibration, &out))
}

/// One line about a calibration.
pub fn calibration_summary(c: &RadiometricCalibration, out: &std::path::Path) -> String {
    let unmeasured = c
        .flashes
        .iter()
        .flat_map(|f| f.quantity.iter())
        .filter(|q| !q.measured)
        .count();
    format!(
        "radiometric calibration: {} cameras, {} flashes, {} rounds (converged {}, last change {:.2} standard errors), {unmeasured} flash steps unmeasured; {}",
        c.cameras.len(),
        c.flashes.len(),
        c.fit.iterations,
        c.fit.converged,
        c.fit.last_change_standard_errors,
        out.display()
    )
}
