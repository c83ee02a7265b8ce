//! The simulated dome: a synthetic paint sample rendered as the real cameras would see it.
//!
//! - [`image`]: linear radiance images, the renderer's output and the sensor's input.
//! - [`sensor`]: response curve, black level, noise, ISO gain, 8-bit output, encoding.
//! - [`led`]: the 11×11 LED calibration board seen in darkness.

pub mod image;
pub mod led;
