//! Geometric calibration of the dome's cameras from frames of the LED board, photographed
//! in darkness (Rump et al. 2008, §4.1).
//!
//! Data flows one way: this module reads frames (`image::RgbImage`) and the board's
//! description ([`crate::rig::target::LedTarget`]), never the dome that took them.
//!
//! - [`detect`]: find the LEDs in a frame, with sub-pixel centres, numbered on the grid.
//! - [`homography`]: plane-to-plane homographies (grid prediction, planar calibration).

pub mod detect;
pub mod homography;
