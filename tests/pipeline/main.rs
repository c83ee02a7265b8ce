//! Integration tests of the pipeline against the simulator, stage by stage (rig, simulated
//! dome, capture, geometric calibration, radiometry, fit, BTF, render), and the daemon on
//! top over real HTTP.
//!
//! One test binary: each integration-test binary links the whole crate, so folding the
//! stages into one keeps the test build short. Run one stage with its module path, e.g.
//! `cargo test --test pipeline radiometry::`.

mod btf;
mod calibration;
mod calibration_procedure;
mod capture;
mod daemon;
mod daemon_probe;
mod fit;
mod led_detect;
mod led_target;
mod radiometry;
mod render;
mod rig;
mod sim;
mod sim_flakes;
mod support;
