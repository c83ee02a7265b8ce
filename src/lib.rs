//! paintdome: control and acquisition for a 151-camera flash dome, and the processing
//! core that turns a measurement into a renderable metallic car paint, after Rump et al.,
//! "Photo-realistic Rendering of Metallic Car Paint from Image-Based Measurements" (2008).
//!
//! Data flows one way, and the modules read in that order:
//!
//! - [`rig`]: rig description files (TOML): parse, validate, generate the Bonn layout.
//! - [`geometry`]: directions, poses, the sample frame, per-point ω_i/ω_o, θ_H.
//! - [`plan`]: exposure loops × flashes × cameras, frame names, resume positions.
//! - [`model`]: the reflectance formulas (paper eq. 1, 5, 6) and paint files.
//! - [`dome`]: the hardware trait, a fake backend, and the simulated dome.
//! - [`capture`]: capture sessions on disk: engine, journal, resume, verify.
//! - [`calibration`]: geometric calibration from the LED target: detection, numbering.
//! - [`radiometry`]: response curves, exposure ratios, HDR merge, white balance (§4.2–4.3).
//! - [`btf`]: the flake BTF: measurement minus model, per-view PCA, MIP levels, `.btf` files (§5.2, §6).
//! - [`render`]: patch synthesis, environment lighting with MIS, response tone mapping (§6).
//! - [`pipeline`]: the stages after capture (verify, hdr, fit, btf, preview) as typed values
//!   over a session directory, run alike by the daemon, `paintdome run` and the demo.
//! - [`fit`]: the homogeneous BRDF (§5.1): sample sets, eq. 7–8, SR1, χ, report, plot.
//! - [`progress`]: long commands' progress on standard error: a bar, or lines in a log.
//! - [`daemon`]: the HTTP API, jobs, pipeline stages and dashboard, on top of everything.

pub mod btf;
pub mod calibration;
pub mod capture;
pub mod daemon;
pub mod dome;
pub mod fit;
pub mod geometry;
pub mod model;
pub mod pipeline;
pub mod plan;
pub mod progress;
pub mod radiometry;
pub mod render;
pub mod rig;
