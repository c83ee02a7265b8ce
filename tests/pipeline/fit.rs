//! The fit of the homogeneous BRDF (§5.1) against the simulator's ground truth.
//!
//! Inputs are ideal radiometry — HDR files written straight from the simulator's
//! noise-free radiance for just the pairs the sample sets use, bypassing the 8-bit sensor
//! (`fit::ideal`), with the true cameras as calibration — on the Bonn rig for the fidelity
//! checks and on the mini rig for the error cases and determinism. The path through the
//! sensor, radiometry and a solved calibration runs in `paintdome demo`.

use std::f64::consts::PI;
use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Vector3;
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::fit::objective::model_means;
use paintdome::fit::samples::{SampleSet, planned_pairs};
use paintdome::fit::{self, FitError, FitOptions, OptimiseOptions, ideal};
use paintdome::geometry::direction_from_spherical;
use paintdome::model::{ColourTable, Paint};
use paintdome::rig::Rig;
use rand::{Rng, SeedableRng};

use crate::support::repo;

/// Bonn-rig resolution of the ideal sessions.
const BONN_RES: (u32, u32) = (128, 96);

fn bonn_scene(paint: &Paint, seed: u64) -> SimScene {
    let rig = Rig::load(&repo("rigs/bonn-dome-151.toml")).unwrap();
    SimScene::new(
        rig,
        paint,
        SimConfig {
            seed,
            resolution: BONN_RES,
            supersample: 2,
            ..SimConfig::default()
        },
    )
}

/// An ideal-radiometry Bonn session of `preset` in a new temporary directory.
fn ideal_session(preset: &str, options: &FitOptions) -> (tempfile::TempDir, PathBuf, Arc<SimScene>) {
    let paint = Paint::preset(preset).unwrap();
    let scene = Arc::new(bonn_scene(&paint, 3));
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("session");
    let cal = ideal::calibration_from_truth(&scene);
    let pairs = planned_pairs(&scene.rig, &cal, &options.samples);
    let t = std::time::Instant::now();
    ideal::write_ideal_session(&dir, &scene, preset, &pairs, true).unwrap();
    eprintln!(
        "{preset}: ideal session of {} pairs at {}×{} written in {:.1} s",
        pairs.len(),
        BONN_RES.0,
        BONN_RES.1,
        t.elapsed().as_secs_f64()
    );
    (tmp, dir, scene)
}

fn log_rms(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().max(1) as f64;
    (a.iter().zip(b).map(|(x, y)| (x / y).ln().powi(2)).sum::<f64>() / n).sqrt()
}

/// log-RMS of fitted against true M̄ on the measured pairs of `set`.
fn set_log_rms(set: &SampleSet, fitted: &Paint, truth: &Paint) -> f64 {
    log_rms(&model_means(set, fitted), &model_means(set, truth))
}

/// Direction pairs uniform in solid angle with θ_i, θ_o ≤ 75°.
fn held_out_pairs(n: usize, seed: u64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cos_max = 75f64.to_radians().cos();
    let mut dir = || {
        let z = cos_max + (1.0 - cos_max) * rng.random::<f64>();
        let phi = 360.0 * rng.random::<f64>() - 180.0;
        direction_from_spherical(z.acos().to_degrees(), phi).into_inner()
    };
    (0..n).map(|_| (dir(), dir())).collect()
}

fn chroma_error(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    d / (b.iter().map(|v| v * v).sum::<f64>()).sqrt()
}

struct Figures {
    measured_diffuse: f64,
    measured_gloss: f64,
    held_out: f64,
    k_d: f64,
    gloss_m: f64,
    chi_rms: f64,
    chi_max: f64,
}

fn figures(outcome: &fit::FitOutcome, truth: &Paint) -> Figures {
    let fitted = &outcome.paint;
    let held = held_out_pairs(20_000, 11);
    let (f, t): (Vec<f64>, Vec<f64>) = held
        .iter()
        .map(|(wi, wo)| (fitted.eval_intensity(wi, wo), truth.eval_intensity(wi, wo)))
        .unzip();
    // χ on the measured diffuse/glitter directions (where the table has data).
    let errs: Vec<f64> = outcome
        .sets
        .diffuse
        .samples
        .iter()
        .map(|s| {
            chroma_error(
                fitted.chi.chi(&s.omega_i, &s.omega_o),
                truth.chi.chi(&s.omega_i, &s.omega_o),
            )
        })
        .collect();
    let gloss_f = fitted.gloss_lobe().unwrap();
    let gloss_t = truth.gloss_lobe().unwrap();
    Figures {
        measured_diffuse: set_log_rms(&outcome.sets.diffuse, fitted, truth),
        measured_gloss: set_log_rms(&outcome.sets.gloss, fitted, truth),
        held_out: log_rms(&f, &t),
        k_d: fitted.k_d / truth.k_d - 1.0,
        gloss_m: gloss_f.m / gloss_t.m - 1.0,
        chi_rms: (errs.iter().map(|e| e * e).sum::<f64>() / errs.len().max(1) as f64).sqrt(),
        chi_max: errs.iter().copied().fold(0.0, f64::max),
    }
}

fn print_params(fitted: &Paint, truth: &Paint) {
    eprintln!("  k_d fitted {:.6} true {:.6}", fitted.k_d, truth.k_d);
    for (i, l) in fitted.lobes.iter().enumerate() {
        eprintln!("  fitted lobe {i}: k_s {:.5} m {:.5} F0 {:.4}", l.k_s, l.m, l.f0);
    }
    for (i, l) in truth.lobes.iter().enumerate() {
        eprintln!("  true   lobe {i}: k_s {:.5} m {:.5} F0 {:.4}", l.k_s, l.m, l.f0);
    }
}

fn must_show(preset: &str) {
    let truth = Paint::preset(preset).unwrap();
    let options = FitOptions {
        lobes: truth.lobes.len(),
        ..FitOptions::default()
    };
    let (_tmp, dir, _scene) = ideal_session(preset, &options);
    let outcome = fit::fit_session(&dir, &options).unwrap();
    eprintln!("{preset}: {}", outcome.report.summary());
    print_params(&outcome.paint, &truth);
    let f = figures(&outcome, &truth);
    eprintln!(
        "{preset}: log-RMS vs truth: measured diffuse/glitter {:.4}, measured gloss {:.4}, held-out (θ ≤ 75°) {:.4}; k_d {:+.2} %, gloss m {:+.2} %; χ error RMS {:.3} %, max {:.3} %",
        f.measured_diffuse,
        f.measured_gloss,
        f.held_out,
        100.0 * f.k_d,
        100.0 * f.gloss_m,
        100.0 * f.chi_rms,
        100.0 * f.chi_max
    );
    assert!(dir.join("fit/paint.toml").is_file() && dir.join("fit/fit.png").is_file());
    let reloaded = Paint::load(&dir.join("fit/paint.toml")).unwrap();
    assert!(matches!(reloaded.chi, ColourTable::Tabulated { .. }));
    assert_eq!(reloaded.k_d, outcome.paint.k_d);
    assert!(
        f.measured_diffuse <= 0.05 && f.measured_gloss <= 0.05,
        "measured pairs"
    );
    assert!(f.held_out <= 0.10, "held-out");
    assert!(f.k_d.abs() <= 0.05, "k_d");
    assert!(f.gloss_m.abs() <= 0.10, "gloss m");
    assert!(f.chi_max <= 0.02, "χ");
    let _ = PI;
}

#[test]
fn green_blue_flip_flop_matches_truth() {
    must_show("green-blue-flip-flop");
}

#[test]
fn silver_metallic_matches_truth() {
    must_show("silver-metallic");
}

#[test]
fn specular_blue_matches_truth() {
    must_show("specular-blue");
}

/// A cheap ideal-radiometry session on the mini rig with the pairs `keep` selects.
fn mini_session(keep: impl Fn(&(u16, u16)) -> bool, with_calibration: bool) -> (tempfile::TempDir, PathBuf) {
    let rig = Rig::load(&repo("rigs/mini-dome.toml")).unwrap();
    let paint = Paint::preset("specular-blue").unwrap();
    let scene = SimScene::new(
        rig,
        &paint,
        SimConfig {
            seed: 5,
            resolution: (96, 72),
            supersample: 1,
            ..SimConfig::default()
        },
    );
    let cal = ideal::calibration_from_truth(&scene);
    let pairs: Vec<(u16, u16)> = planned_pairs(&scene.rig, &cal, &FitOptions::default().samples)
        .into_iter()
        .filter(|p| keep(p))
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("session");
    ideal::write_ideal_session(&dir, &scene, "specular-blue", &pairs, with_calibration).unwrap();
    (tmp, dir)
}

fn quick_options(seed: u64) -> FitOptions {
    FitOptions {
        lobes: 3,
        optimise: OptimiseOptions {
            starts: 2,
            rounds: 2,
            max_iters: 40,
            seed,
            ..OptimiseOptions::default()
        },
        plot: false,
        ..FitOptions::default()
    }
}

#[test]
fn missing_calibration_is_a_clear_error() {
    let (_tmp, dir) = mini_session(|_| true, false);
    let Err(e) = fit::fit_session(&dir, &quick_options(1)) else {
        panic!("a session without calibration was fitted");
    };
    eprintln!("{e}");
    assert!(matches!(e, FitError::NoCalibration { .. }), "{e:?}");
    assert!(e.to_string().contains("calibration/geometric.toml") && e.to_string().contains("--calibration"));
    assert!(!dir.join("fit/paint.toml").exists(), "no paint written");
    // An explicit file that does not exist names that file.
    let options = FitOptions {
        calibration: Some(dir.join("elsewhere.toml")),
        ..quick_options(1)
    };
    let Err(e) = fit::fit_session(&dir, &options) else {
        panic!("a missing calibration file was accepted");
    };
    assert!(e.to_string().contains("elsewhere.toml"), "{e}");
}

#[test]
fn session_without_gloss_frames_is_a_clear_error() {
    let rig = Rig::load(&repo("rigs/mini-dome.toml")).unwrap();
    // The same truth (seed) as `mini_session`, so the same calibration.
    let probe = SimScene::new(
        rig,
        &Paint::preset("specular-blue").unwrap(),
        SimConfig {
            seed: 5,
            ..SimConfig::default()
        },
    );
    let cal = ideal::calibration_from_truth(&probe);
    let all: std::collections::BTreeSet<(u16, u16)> =
        (0..13).flat_map(|c| (0..13).map(move |f| (c, f))).collect();
    // Every pair that sees the mirror reflection on the sample, not only those kept.
    let every = fit::SampleOptions {
        max_gloss_frames: usize::MAX,
        ..fit::SampleOptions::default()
    };
    let gloss: std::collections::BTreeSet<(u16, u16)> =
        fit::samples::select_gloss_pairs(&probe.rig, &cal, &all, &every)
            .into_iter()
            .collect();
    assert!(!gloss.is_empty());
    let (_tmp, dir) = mini_session(|p| !gloss.contains(p), true);
    let Err(e) = fit::fit_session(&dir, &quick_options(1)) else {
        panic!("a session without gloss frames was fitted");
    };
    eprintln!("{e}");
    assert!(matches!(e, FitError::NoGlossFrames { .. }), "{e:?}");
    assert!(e.to_string().contains("no usable gloss frames"));
    assert!(!dir.join("fit/paint.toml").exists(), "no paint written");
}

#[test]
fn fit_is_deterministic_for_a_seed() {
    let (_tmp, dir) = mini_session(|_| true, true);
    let a = fit::fit_session(&dir, &quick_options(9)).unwrap();
    let b = fit::fit_session(&dir, &quick_options(9)).unwrap();
    eprintln!("seed 9 twice: k_d {} and {}", a.paint.k_d, b.paint.k_d);
    assert_eq!(a.paint, b.paint);
    let ColourTable::Tabulated { table, .. } = &b.paint.chi else {
        panic!("the fit tabulates χ");
    };
    assert_eq!(
        std::fs::read_to_string(dir.join("fit/paint.chi.toml")).unwrap(),
        table.to_toml()
    );
}
