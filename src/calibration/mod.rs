//! Geometric calibration of the dome's cameras from frames of the LED board, photographed
//! in darkness (Rump et al. 2008, §4.1), and its check against the flash highlight
//! (§5.1.1).
//!
//! Data flows one way: this module reads frames (`image::RgbImage`) and the board's
//! description ([`crate::rig::target::LedTarget`]), never the dome that took them.
//!
//! - [`detect`]: find the LEDs in a frame, with sub-pixel centres, numbered on the grid.
//! - [`homography`]: plane-to-plane homographies (grid prediction, planar calibration).
//! - [`zhang`]: Zhang's closed-form intrinsics and per-view extrinsics.
//! - `bundle`: the joint Levenberg–Marquardt refinement over sparse normal equations.
//! - [`geometric`]: the paper's step I (shared intrinsics) and step II (per-camera
//!   intrinsics, poses held), with reprojection statistics and uncertainties.
//! - [`file`](mod@file): the calibration file (TOML): load, validate, save.
//! - [`highlight`]: the flash-highlight check of a calibration.
//! - [`check`]: a calibration against known true cameras, on held-out sample points.
//! - [`procedure`]: the whole run from a directory of LED frames: detect, solve, reject
//!   outlying cameras, grade every camera.

mod bundle;
pub mod check;
pub mod detect;
pub mod file;
pub mod geometric;
pub mod highlight;
pub mod homography;
pub mod procedure;
pub mod zhang;

pub use bundle::SolverReport;
pub use file::{
    CALIBRATION_FORMAT_VERSION, CalibrationFile, CalibrationFileError, CalibrationFileProblem, CameraRecord,
};
pub use geometric::{
    BoardView, CalibrationError, CalibrationOptions, CalibrationStage, CameraCalibration, CameraObservations,
    CameraUncertainty, GeometricCalibration, Initialisation, LedPoint, NominalTolerance, SolverOptions, Zoom,
    calibrate, refine_intrinsics,
};
