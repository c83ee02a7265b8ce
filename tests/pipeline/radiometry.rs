//! Radiometry against the simulator's ground truth: response curves, black levels and
//! exposure ratios from a simulated session; HDR merge; white balance.
#![allow(clippy::needless_range_loop)] // RGB channel loops read clearer indexed

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, RunOutcome, Session,
};
use paintdome::dome::sim::SimScene;
use paintdome::dome::sim::image as image_sim;
use paintdome::dome::sim::truth::SimTruth;
use paintdome::radiometry::calibration::{
    CALIBRATION_FORMAT_VERSION, CALIBRATION_KIND, CameraCalibration, CameraFit, FitSummary, FlashCalibration,
    InverseResponseTables, IsoCalibration, LoopSettings, QuantityRatio,
};
use paintdome::radiometry::frames::{GroupFrames, SessionFrames};
use paintdome::radiometry::merge::{MergeOptions, merge_group};
use paintdome::radiometry::standards::{LocateOptions, locate_standards};
use paintdome::radiometry::{self, CalibrateOptions, RadiometricCalibration};
use paintdome::rig::Rig;

use crate::support::repo;

/// The frame size of the simulated session. At 256×192 the mini rig's cameras see every
/// standard with tens to hundreds of eroded pixels even at θ = 75° (at 128×96 the grazing
/// cameras keep none); the paper's 10-megapixel cameras see them with thousands.
const RES: [u32; 2] = [256, 192];
const SEED: u64 = 7;
const PAINT: &str = "specular-blue";

struct SessionFixture {
    /// Holds `session/` and what the tests derive from it.
    root: PathBuf,
    /// The temporary directory that is `root`, removed on drop (`None`: a kept session).
    _tmp: Option<tempfile::TempDir>,
    session: PathBuf,
    scene: Arc<SimScene>,
}

struct Fixture {
    scene: Arc<SimScene>,
    calibration: RadiometricCalibration,
    calibration_file: PathBuf,
}

/// One simulated mini-rig session (4 loops × 13 flashes × 13 cameras at [`RES`]), shared
/// by the tests of this file.
fn session_fixture() -> &'static SessionFixture {
    static SESSION: OnceLock<SessionFixture> = OnceLock::new();
    SESSION.get_or_init(|| capture_session(RES, SEED))
}

/// Captures a simulated mini-rig session at `resolution`.
fn capture_session(resolution: [u32; 2], seed: u64) -> SessionFixture {
    let tmp = tempfile::tempdir().unwrap();
    let session_dir = tmp.path().join("session");
    let rig = Rig::load(&repo("rigs/mini-dome.toml")).unwrap();
    let backend = BackendSpec::Sim {
        seed,
        resolution,
        supersample: 1,
    };
    let manifest = capture::new_manifest(rig, PAINT, "radiometry test", backend, CameraFailurePolicy::Stop);
    let session = Session::create(&session_dir, manifest).unwrap();
    let dome = Arc::new(capture::sim_dome_for(&session.manifest).unwrap());
    let scene = Arc::clone(dome.scene());
    let settings = capture::settings_for(&session.manifest);
    let t = std::time::Instant::now();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let outcome = runtime.block_on(async {
        CaptureEngine::new(
            dome,
            Arc::new(DiskStorage::new()),
            session,
            settings,
            CaptureControl::default(),
        )
        .run()
        .await
    });
    assert!(matches!(outcome, Ok(RunOutcome::Complete)), "{outcome:?}");
    println!(
        "session captured at {}×{} in {:.1} s",
        resolution[0],
        resolution[1],
        t.elapsed().as_secs_f64()
    );
    SessionFixture {
        root: tmp.path().to_path_buf(),
        _tmp: Some(tmp),
        session: session_dir,
        scene,
    }
}

/// A session captured earlier (`ROOT/session`, e.g. of a run that was stopped), with the
/// simulated scene its manifest describes.
fn kept_session(root: &Path) -> SessionFixture {
    let session = root.join("session");
    let manifest = Session::open(&session).unwrap().manifest;
    let dome = capture::sim_dome_for(&manifest).unwrap();
    SessionFixture {
        root: root.to_path_buf(),
        _tmp: None,
        scene: Arc::clone(dome.scene()),
        session,
    }
}

/// The session and its calibration.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let sfx = session_fixture();
        let t = std::time::Instant::now();
        let calibration_file = sfx.root.join("calibration/radiometric.toml");
        let report =
            radiometry::calibrate_session(&sfx.session, &calibration_file, &CalibrateOptions::default())
                .unwrap();
        println!(
            "calibrated in {:.1} s: {} iterations, converged {}, last change {:.2e} ({:.3} standard errors)",
            t.elapsed().as_secs_f64(),
            report.calibration.fit.iterations,
            report.calibration.fit.converged,
            report.calibration.fit.last_change,
            report.calibration.fit.last_change_standard_errors
        );
        Fixture {
            scene: Arc::clone(&sfx.scene),
            calibration: report.calibration,
            calibration_file,
        }
    })
}

/// The simulator's truth written as a calibration: true curves (h(255) = 1 as the
/// sensor's), black levels, ISO gains and flash-quantity ratios. It tests the merge and
/// the white balance on their own.
fn truth_calibration(truth: &SimTruth, rig: &Rig) -> RadiometricCalibration {
    let cameras = truth
        .cameras
        .iter()
        .zip(&rig.cameras)
        .map(|(c, spec)| {
            let s = &c.sensor;
            let table = |ch: usize| (0..=255u8).map(|z| s.response[ch].invert_code(z)).collect();
            CameraCalibration {
                id: c.id,
                serial: spec.usb.serial.clone(),
                inverse_response: InverseResponseTables {
                    r: table(0),
                    g: table(1),
                    b: table(2),
                },
                iso: s
                    .iso
                    .iter()
                    .map(|e| IsoCalibration {
                        iso: e.iso,
                        gain: e.gain,
                        gain_standard_error: 0.0,
                        black_level: [e.black_level; 3],
                        black_code: std::array::from_fn(|ch| 255.0 * s.response[ch].apply(e.black_level)),
                    })
                    .collect(),
                fit: CameraFit {
                    samples: 0,
                    observations: 0,
                    rms_codes: 0.0,
                    standards_located: 0,
                    standard_pixels: Vec::new(),
                    registration_residual_px: 0.0,
                    uncalibrated_channels: Vec::new(),
                },
            }
        })
        .collect();
    let flashes = truth
        .flashes
        .iter()
        .map(|f| FlashCalibration {
            id: f.id,
            quantity: f
                .quantity_ratio
                .iter()
                .enumerate()
                .map(|(q, &r)| QuantityRatio {
                    flash_quantity: q as u8,
                    ratio: r,
                    standard_error: 0.0,
                    measured: true,
                })
                .collect(),
        })
        .collect();
    RadiometricCalibration {
        format_version: CALIBRATION_FORMAT_VERSION,
        kind: CALIBRATION_KIND.into(),
        rig: rig.name.clone(),
        software: "test".into(),
        created: "2026-01-01T00:00:00Z".into(),
        source_session: "simulator truth".into(),
        loops: rig.loops.iter().map(LoopSettings::from).collect(),
        cameras,
        flashes,
        fit: FitSummary {
            iterations: 0,
            converged: true,
            last_change: 0.0,
            last_change_standard_errors: 0.0,
            max_code: 250,
            noise_floor_codes: 3.0,
            smoothness: 0.0,
        },
    }
}

/// The truth calibration, written once.
fn truth_calibration_file() -> &'static PathBuf {
    static FILE: OnceLock<PathBuf> = OnceLock::new();
    FILE.get_or_init(|| {
        let sfx = session_fixture();
        let path = sfx.root.join("calibration/truth.toml");
        truth_calibration(&sfx.scene.truth, &sfx.scene.rig)
            .save(&path)
            .unwrap();
        path
    })
}

/// Stage 1 against the truth: curves, black levels and exposure ratios recovered from
/// the session. Prints the measured errors. The curves meet the bounds, 1 % of
/// full scale from black to code 250 and 3 % relative above 5 % of full scale (measured
/// 0.88 % and 0.92 %, at the top codes, which few pixels reach); the exposures are
/// asserted at what the solver achieves (median 0.54 %, worst 2.3 %).
#[test]
fn calibration_recovers_curves_black_levels_and_exposures() {
    let fx = fixture();
    let truth = &fx.scene.truth;
    let cal = &fx.calibration;
    // The file round-trips and fits the session's rig.
    let back = RadiometricCalibration::load(&fx.calibration_file).unwrap();
    assert_eq!(&back, cal);
    back.check_rig(&fx.scene.rig, &fx.calibration_file).unwrap();

    // Response curves against the truth g⁻¹(z/255). Only the signal above black,
    // `h(z) − b(ISO50)`, is defined by the data (an offset of h below the noise floor is
    // unobservable, and the merge uses h − b), and it carries one free scale (absorbed by
    // the white balance), fitted by least squares on the relative errors above 5 % of full
    // scale. Figures: the absolute error over the codes from the black level up to the
    // clipping code 250 as a fraction of full scale, and the relative error above 5 % of
    // full scale.
    let mut worst_abs = 0.0f64;
    let mut worst_rel = 0.0f64;
    let mut worst_scale = 0.0f64;
    // The same over the cameras up to θ = 60° (ids 0–8), whose images reach the top codes
    // with more highlight pixels than the θ = 75° cameras'.
    let (mut steep_abs, mut steep_rel) = (0.0f64, 0.0f64);
    for c in &cal.cameras {
        let s = &truth.cameras[usize::from(c.id)].sensor;
        let (b_fit, b_true) = (c.iso(50).unwrap().black_level, s.black_level(50).unwrap());
        for ch in 0..3 {
            let h = c.response(ch);
            let hb: Vec<f64> = h.h.iter().map(|v| v - b_fit[ch]).collect();
            let t: Vec<f64> = (0..=255u8)
                .map(|z| s.response[ch].invert_code(z) - b_true)
                .collect();
            let above: Vec<usize> = (0..=250).filter(|&z| t[z] > 0.05).collect();
            let core: Vec<usize> = (0..=240).filter(|&z| t[z] > 0.05).collect();
            let unclipped: Vec<usize> = (0..=250).filter(|&z| t[z] >= 0.0).collect();
            let alpha = core.iter().map(|&z| t[z] / hb[z]).sum::<f64>() / core.len() as f64;
            worst_scale = worst_scale.max((alpha - 1.0).abs());
            let abs = unclipped
                .iter()
                .map(|&z| (alpha * hb[z] - t[z]).abs())
                .fold(0.0, f64::max);
            let rel = above
                .iter()
                .map(|&z| (alpha * hb[z] / t[z] - 1.0).abs())
                .fold(0.0, f64::max);
            let h = &hb;
            if abs > 0.01 || rel > 0.03 {
                let profile: Vec<String> = [10usize, 20, 30, 45, 60, 80, 100, 130, 160, 190, 220, 240, 250]
                    .iter()
                    .map(|&z| format!("{z}:{:+.3}", alpha * h[z] / t[z] - 1.0))
                    .collect();
                println!(
                    "  camera {} ch {ch}: scale {alpha:.4}, error {abs:.4} of full scale, relative {rel:.4}; {profile:?}",
                    c.id
                );
            }
            worst_abs = worst_abs.max(abs);
            worst_rel = worst_rel.max(rel);
            if c.id < 9 {
                steep_abs = steep_abs.max(abs);
                steep_rel = steep_rel.max(rel);
            }
        }
    }
    println!(
        "response curves (h − b): worst error {worst_abs:.4} of full scale from black to code 250, worst relative error {worst_rel:.4} above 5 % of full scale, worst scale |α − 1| {worst_scale:.4}; cameras up to θ = 60°: {steep_abs:.4} of full scale, relative {steep_rel:.4}"
    );

    // Exposure ratios against SimTruth::relative_exposure, where the calibration says the
    // flash steps were measured.
    let mut errs = Vec::new();
    let mut per_loop = [(0.0f64, 0.0f64); 4];
    for c in 0..13u16 {
        for f in 0..13u16 {
            for k in 1..4 {
                let t = truth.relative_exposure(c, f, k as u8).unwrap();
                let r = cal.relative_exposure(c, f, k).unwrap();
                errs.push((r / t - 1.0).abs());
                per_loop[k].0 += r / t - 1.0;
                per_loop[k].1 += (r / t - 1.0).powi(2);
            }
        }
    }
    for f in 0..13u16 {
        let line: Vec<String> = (1..3)
            .map(|k| {
                let t = truth.relative_exposure(0, f, k as u8).unwrap();
                let nominal = 16f64.powi(k as i32);
                let r = cal.relative_exposure(0, f, k).unwrap();
                format!(
                    "loop {k}: true/nominal {:+.4} fitted/true {:+.4}",
                    t / nominal - 1.0,
                    r / t - 1.0
                )
            })
            .collect();
        println!("flash {f}: {}", line.join(", "));
    }
    for (k, (s, s2)) in per_loop.iter().enumerate().skip(1) {
        let mean = s / 169.0;
        println!(
            "loop {k} exposure (relative to loop 0): mean error {mean:+.4}, spread {:.4}",
            (s2 / 169.0 - mean * mean).max(0.0).sqrt()
        );
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    let worst = errs[errs.len() - 1];
    println!("exposure ratios: median error {median:.4}, worst {worst:.4}");
    let gains: Vec<String> = cal
        .cameras
        .iter()
        .map(|c| {
            let t = truth.cameras[usize::from(c.id)].sensor.iso_gain(400).unwrap();
            format!("{:+.3}", c.iso(400).unwrap().gain / t - 1.0)
        })
        .collect();
    println!("ISO400 gain errors: {gains:?}");
    // Black levels against the truth in code widths at the black code, on the curve's
    // scale (the fitted `h − b` against the true one over codes 40–200): what a reading
    // a few codes above black inherits. The unlit surround's and the dark standard's
    // means over their pixels fix them; with single pixels alone they were up to 6.3
    // code widths off (RMS 2.6).
    let mut black_errors = Vec::new();
    for c in &cal.cameras {
        let s = &truth.cameras[usize::from(c.id)].sensor;
        for iso in [50u16, 400] {
            let b_true = s.black_level(iso).unwrap();
            for ch in 0..3 {
                let curve = &s.response[ch];
                let h = c.response(ch).h;
                let b_fit = c.iso(iso).unwrap().black_level[ch];
                let (mut sxy, mut sxx) = (0.0, 0.0);
                for z in 40..=200u8 {
                    let t = curve.invert_code(z) - b_true;
                    sxy += (h[usize::from(z)] - b_fit) * t;
                    sxx += t * t;
                }
                let alpha = sxy / sxx;
                let zb = curve.code(b_true);
                let width = (curve.invert_code(zb + 1) - curve.invert_code(zb - 1)) / 2.0;
                black_errors.push(((b_fit / alpha - b_true) / width).abs());
            }
        }
    }
    let worst_black = black_errors.iter().copied().fold(0.0f64, f64::max);
    let rms_black = (black_errors.iter().map(|e| e * e).sum::<f64>() / black_errors.len() as f64).sqrt();
    println!("black levels: worst {worst_black:.2} code widths off the truth, RMS {rms_black:.2}");
    // ISO400 black level above ISO50's, in the curve's scale, against the truth.
    for c in cal.cameras.iter().take(3) {
        let s = &truth.cameras[usize::from(c.id)].sensor;
        let db = c.iso(400).unwrap().black_level[1] - c.iso(50).unwrap().black_level[1];
        println!(
            "camera {}: black step ISO50→400 {db:.5}, true {:.5}; black codes {:?} / {:?}",
            c.id,
            s.black_level(400).unwrap() - s.black_level(50).unwrap(),
            c.iso(50).unwrap().black_code,
            c.iso(400).unwrap().black_code
        );
    }
    assert!(cal.cameras.len() == 13 && cal.flashes.len() == 13);
    // Measured (256×192, seed 7): curves 0.0085 of full scale and 0.0089 relative worst
    // (0.0084 / 0.0088 up to θ = 60°); exposures 0.70 % median, 2.5 % worst. The curve
    // bounds are the issue's.
    assert!(worst_abs < 0.01, "response error {worst_abs} of full scale");
    assert!(worst_rel < 0.03, "relative response error {worst_rel}");
    assert!(
        steep_rel < 0.015,
        "relative response error {steep_rel} up to θ = 60°"
    );
    assert!(median < 0.009, "median exposure error {median}");
    assert!(worst < 0.035, "worst exposure error {worst}");
    // Measured (256×192, seed 7): worst 0.76, RMS 0.30 code widths.
    assert!(worst_black < 1.2, "black level {worst_black} code widths off");
    assert!(rms_black < 0.45, "black levels {rms_black} code widths RMS off");
}

/// The noise-free signal above black of every pixel of (camera, flash) at loop 0's exposure.
fn true_signal_at_loop0(sfx: &SessionFixture, camera: u16, flash: u16) -> Vec<[f64; 3]> {
    let l0 = &sfx.scene.rig.loops[0];
    let sensor = &sfx.scene.truth.cameras[usize::from(camera)].sensor;
    let radiance = sfx.scene.radiance(camera, flash, l0.flash_quantity).unwrap();
    let black = sensor.black_level(l0.iso).unwrap();
    radiance
        .pixels
        .iter()
        .map(|p| sensor.expected_signal(*p, l0.iso).unwrap().map(|e| e - black))
        .collect()
}

/// Which pixels of a `width`×`height` image of `camera` see the paint sample (its inner
/// 56 mm square, clear of the edge).
fn pixels_on_sample(rig: &Rig, camera: u16, width: u32, height: u32) -> Vec<bool> {
    let model = rig.cameras[usize::from(camera)].camera_model(Some((width, height)));
    (0..width * height)
        .map(|i| {
            let (x, y) = (f64::from(i % width), f64::from(i / width));
            model
                .sample_point(&nalgebra::Point2::new(x, y))
                .is_some_and(|p| p.x.abs() < 0.028 && p.y.abs() < 0.028)
        })
        .collect()
}

/// Means of `values` over index sets.
fn mean_over(values: &[f64], idx: &[usize]) -> f64 {
    idx.iter().map(|&i| values[i]).sum::<f64>() / idx.len() as f64
}

/// Stage 2 with the true calibration: the merged signal matches the noise-free
/// simulated signal at loop 0's exposure within a few percent, on the white standard and
/// on the paint across the dynamic range, including the highlight (clipped in the bright
/// loops) and the dark tail (in the noise floor of the dark loops).
#[test]
fn hdr_merge_matches_noise_free_radiance() {
    let sfx = session_fixture();
    let cal = RadiometricCalibration::load(truth_calibration_file()).unwrap();
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let rig = &sfx.scene.rig;
    let options = MergeOptions::default();
    let mut checked_highlight = false;
    let mut checked_tail = false;
    for (camera, flash) in [(1u16, 3u16), (3, 1), (0, 0), (5, 7), (9, 0), (12, 0)] {
        let group = sf.read_group(camera, flash).unwrap();
        let hdr = merge_group(&group, &cal, &options).unwrap();
        let truth = true_signal_at_loop0(sfx, camera, flash);
        // The white standard.
        let white = white_standard_pixels(rig, camera, &group);
        for ch in 0..3 {
            let m: Vec<f64> = hdr.rgb.iter().map(|p| f64::from(p[ch])).collect();
            let t: Vec<f64> = truth.iter().map(|p| p[ch]).collect();
            if !white.is_empty() {
                let ratio = mean_over(&m, &white) / mean_over(&t, &white);
                println!(
                    "camera {camera} flash {flash} ch {ch}: white standard {} px, merged/true {ratio:.4}",
                    white.len()
                );
                assert!((ratio - 1.0).abs() < 0.02, "white standard ratio {ratio}");
            }
            // The paint, binned by true signal (decades), only pixels seen on the sample.
            let on_sample = pixels_on_sample(rig, camera, hdr.width, hdr.height);
            let mut bins: std::collections::BTreeMap<i32, Vec<usize>> = Default::default();
            for (i, &tv) in t.iter().enumerate() {
                if on_sample[i] && tv > 0.0 {
                    bins.entry(tv.log10().floor() as i32).or_default().push(i);
                }
            }
            for (decade, idx) in &bins {
                // Enough pixels, and above the noise floor of the brightest loop for most.
                let counted = idx.iter().filter(|&&i| hdr.valid[i][ch] > 0).count();
                if idx.len() < if *decade >= -3 { 5 } else { 20 } || 2 * counted < idx.len() {
                    continue;
                }
                let ratio = mean_over(&m, idx) / mean_over(&t, idx);
                let clipped_bright = idx
                    .iter()
                    .filter(|&&i| hdr.valid[i][ch] < group.loops_present().len() as u32)
                    .count();
                println!(
                    "  paint ch {ch} signal 1e{decade}: {} px, merged/true {ratio:.4}, {} px with fewer valid loops than frames",
                    idx.len(),
                    clipped_bright
                );
                assert!(
                    (ratio - 1.0).abs() < 0.05,
                    "camera {camera} flash {flash} ch {ch} 1e{decade}: {ratio}"
                );
                if *decade <= -5 {
                    checked_tail = true;
                }
                if *decade >= -3 {
                    checked_highlight = true;
                }
            }
        }
    }
    assert!(
        checked_highlight && checked_tail,
        "highlight {checked_highlight}, tail {checked_tail}"
    );
}

/// A misfired (dark) flash frame is flagged by the loop check, and the healthy groups
/// are not: the merge then writes that group without white balance.
#[test]
fn misfired_flash_frame_is_flagged() {
    let fx = fixture();
    let sfx = session_fixture();
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let options = MergeOptions::default();
    let mut flagged_healthy = Vec::new();
    for (camera, flash) in [(0u16, 0u16), (1, 3), (3, 1), (5, 7), (9, 0)] {
        let group = sf.read_group(camera, flash).unwrap();
        let hdr = merge_group(&group, &fx.calibration, &options).unwrap();
        if let Some(p) = radiometry::merge::check_loops(&group, &hdr, &fx.calibration, &options) {
            flagged_healthy.push((camera, flash, p));
        }
    }
    assert!(flagged_healthy.is_empty(), "{flagged_healthy:?}");
    // Loop 2 of (camera 1, flash 3): the flash did not fire, the sensor saw darkness.
    let (camera, flash) = (1u16, 3u16);
    let mut group = sf.read_group(camera, flash).unwrap();
    let (w, h) = group.dimensions().unwrap();
    let sensor = &sfx.scene.truth.cameras[usize::from(camera)].sensor;
    let dark = paintdome::dome::sim::image::LinearImage::new(w, h);
    group.frames[2] = Some(sensor.expose(&dark, fx.scene.rig.loops[2].iso, 99).unwrap());
    let hdr = merge_group(&group, &fx.calibration, &options).unwrap();
    let problem = radiometry::merge::check_loops(&group, &hdr, &fx.calibration, &options);
    println!("misfire: {problem:?}");
    assert!(
        problem.as_deref().is_some_and(|p| p.contains("loop 2")),
        "{problem:?}"
    );
}

/// Where [`fitted_merge`] writes.
fn fitted_hdr_dir() -> PathBuf {
    session_fixture().root.join("hdr-fitted")
}

/// The session merged and white-balanced with the fitted calibration, once.
fn fitted_merge() -> &'static radiometry::MergeReport {
    static REPORT: OnceLock<radiometry::MergeReport> = OnceLock::new();
    REPORT.get_or_init(|| {
        let fx = fixture();
        let sfx = session_fixture();
        let t = std::time::Instant::now();
        // Calls per pass: every group merged, then every balanced one written.
        let calls = [0, 1].map(|_| std::sync::atomic::AtomicUsize::new(0));
        let report = radiometry::merge_session(
            &sfx.session,
            &fx.calibration_file,
            &fitted_hdr_dir(),
            &MergeOptions::default(),
            &|p| {
                let pass = usize::from(p.pass == radiometry::MergePass::Write);
                let done = calls[pass].fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                assert!(done <= p.total, "{p:?}");
            },
        )
        .unwrap();
        println!(
            "merged with the fitted calibration in {:.1} s",
            t.elapsed().as_secs_f64()
        );
        let [merged, written] = calls.map(|c| c.into_inner());
        assert_eq!(merged, report.written);
        let balanced = report.groups.iter().filter(|g| g.white_balance.is_some()).count();
        assert_eq!(written, balanced);
        report
    })
}

/// The (camera, flash, note) of every group without a white balance.
fn unbalanced_groups(report: &radiometry::MergeReport) -> Vec<(u16, u16, String)> {
    report
        .groups
        .iter()
        .filter(|g| g.white_balance.is_none())
        .map(|g| (g.camera, g.flash, g.note.clone()))
        .collect()
}

/// Read-back errors of the white-balanced standards, per standard: (relative errors
/// `read/ρ − 1`, absolute errors `read − ρ`) over every balanced (camera, flash) and
/// channel.
fn read_back_errors(report: &radiometry::MergeReport, rig: &Rig) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut errs = vec![(Vec::new(), Vec::new()); rig.standards.len()];
    for wb in report.groups.iter().filter_map(|g| g.white_balance.as_ref()) {
        for st in &wb.standards {
            let s = rig.standards.iter().position(|x| x.name == st.name).unwrap();
            for ch in 0..3 {
                errs[s].0.push(st.read_back[ch] / st.reflectance - 1.0);
                errs[s].1.push(st.read_back[ch] - st.reflectance);
            }
        }
    }
    errs
}

/// Mean and worst absolute value.
fn mean_worst(e: &[f64]) -> (f64, f64) {
    let mean = e.iter().sum::<f64>() / e.len().max(1) as f64;
    (mean, e.iter().fold(0.0f64, |a, v| a.max(v.abs())))
}

/// The per-flash drift left after white balance, at the flash step where the standards
/// are measured (loop `k`, FQ0). The merged value is `X = S_k/t_k` (t_k the calibration's
/// exposure of loop k relative to loop 0) and the white balance turns it into
/// `f_r = X/(a·G_nom(p))`, while the true signal at the sample centre p₀ is
/// `S_k = K·I_f·c_f·G_true(p₀)·f_r` (K the camera's fixed sensitivity, I_f and c_f the
/// flash's injected FQ0 energy and colour, G_true its true geometry). So
/// `a·t_k·G_nom(p₀) / (I_f·c_f·G_true(p₀))` must be the same for every flash of a camera
/// and channel. Returns the worst and the RMS relative deviation from that
/// camera-channel's mean, and the number of (camera, flash) compared. (An error of the
/// loop-0 exposure t_k itself scales every X of the group alike; it shows in the merge
/// against the truth, [`merged_against_truth`], not here.) For a merge in the nominal
/// geometry; [`residual_drift_in`] takes the G the merge used.
fn residual_drift(
    report: &radiometry::MergeReport,
    cal: &RadiometricCalibration,
    scene: &SimScene,
    k: usize,
) -> (f64, f64, usize) {
    residual_drift_in(report, cal, scene, k, &|flash, p| {
        radiometry::standards::irradiance_factor(&scene.rig, flash, p)
    })
}

/// The pipeline end to end with the fitted calibration: every (camera, flash) is
/// white-balanced, the standards read their certified reflectance, and the injected
/// per-flash energy and colour drift is gone.
#[test]
fn fitted_calibration_white_balance_and_drift() {
    let sfx = session_fixture();
    let rig = &sfx.scene.rig;
    let report = fitted_merge();
    let unbalanced = unbalanced_groups(report);
    println!(
        "fitted calibration: {} of {} groups without white balance: {unbalanced:?}",
        unbalanced.len(),
        report.groups.len()
    );
    assert!(unbalanced.is_empty());
    assert_eq!(report.written, 169);
    let mut worst_abs_all = Vec::new();
    for (s, mean, worst_abs) in print_read_back(report, rig, "fitted calibration") {
        // Unbiased: the mean over all (camera, flash, channel) within 0.3 % (measured
        // 256×192, seed 7: at most 0.04 %, every standard read from loop 3 in every
        // image; read from the merged pixels, the 2.3 % standard had no reading in 51
        // images and the camera offsets absorbed its noise-floor bias).
        assert!(
            mean.abs() < 0.003,
            "{}: mean read-back error {mean}",
            rig.standards[s].name
        );
        worst_abs_all.push(worst_abs);
    }
    // The offsets as fitted and as applied: the shrinkage narrows their spread.
    assert_eq!(report.camera_offsets.len(), 13);
    for ch in 0..3 {
        let spread = |pick: fn(&radiometry::whitebalance::CameraOffsets) -> [f64; 3]| {
            let v: Vec<f64> = report.camera_offsets.iter().map(|o| pick(o)[ch]).collect();
            v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
        };
        let (fitted, applied) = (spread(|o| o.fitted), spread(|o| o.applied));
        println!(
            "fitted calibration, channel {ch}: camera offsets spread {fitted:.2e} as fitted, {applied:.2e} as applied"
        );
        assert!(applied <= fitted * (1.0 + 1e-9), "{applied} > {fitted}");
        assert!(
            report
                .camera_offsets
                .iter()
                .all(|o| o.error[ch].is_finite() && o.error[ch] > 0.0)
        );
    }
    let outliers = readings_beyond_their_noise(report);
    let mut worst_reading = (0.0f64, String::new());
    for g in &report.groups {
        for st in &g.white_balance.as_ref().unwrap().standards {
            for ch in 0..3 {
                let e = (st.read_back[ch] / st.reflectance - 1.0).abs();
                let sigma = st.signal_error[ch] / st.signal[ch].abs().max(f64::MIN_POSITIVE);
                if st.reflectance > 0.9 && e > worst_reading.0 {
                    worst_reading = (
                        e,
                        format!(
                            "camera {} flash {} ch {ch}: {} px, standard error {sigma:.4}",
                            g.camera, g.flash, st.pixels
                        ),
                    );
                }
            }
        }
    }
    println!(
        "fitted calibration: worst white-standard reading {:.4} ({}); {} readings beyond 1 % + 4 standard errors: {outliers:?}",
        worst_reading.0,
        worst_reading.1,
        outliers.len()
    );
    let fx = fixture();
    // Loop 2 (FQ0/ISO50) carries the standards well above the noise floor.
    let (drift, rms, groups) = residual_drift(report, &fx.calibration, &sfx.scene, 2);
    println!(
        "fitted calibration: per-flash energy × colour left after white balance (at FQ0): worst {drift:.4}, RMS {rms:.4} over {groups} (camera, flash)"
    );
    let (drift0, rms0, _) = residual_drift(report, &fx.calibration, &sfx.scene, 0);
    println!(
        "  the same referred to loop 0 (FQ2, through the fitted FQ2/FQ0 ratio): worst {drift0:.4}, RMS {rms0:.4}"
    );
    // Every reading within 3.5 % of reflectance units (absolute; measured 256×192, seed
    // 7: at most 2.8 %, the white standard at a θ = 75° camera, 33 pixels).
    for (s, worst_abs) in worst_abs_all.iter().enumerate() {
        assert!(
            *worst_abs < 0.035,
            "{}: worst absolute error {worst_abs}",
            rig.standards[s].name
        );
    }
    assert!(outliers.is_empty(), "{outliers:?}");
    // Under 0.5 % in every (camera, flash): the flash factors pool every camera's
    // standards (measured 256×192, seed 7: worst 0.27 %, RMS 0.08 %; one image's own
    // line alone gave worst 1.9 %, RMS 0.38 %).
    assert!(drift < 0.005, "{drift}");
    assert!(rms < 0.002, "{rms}");

    // One file: metadata, validity, and the white standard at ρ/π in the pixels.
    let file = radiometry::hdr::read_hdr(&fitted_hdr_dir().join("L003/C001.exr")).unwrap();
    assert_eq!(file.attributes["camera"], "1");
    assert_eq!(file.attributes["flash"], "3");
    assert_eq!(file.attributes["loops"], "0 1 2 3");
    assert_eq!(file.attributes["units"], "brdf-per-sr");
    assert_eq!(file.attributes["format_version"], "1");
    assert!(
        file.valid.iter().any(|v| v.contains(&0)) && file.valid.iter().any(|v| v.iter().all(|&n| n >= 2))
    );
    let group = report
        .groups
        .iter()
        .find(|g| g.camera == 1 && g.flash == 3)
        .unwrap();
    // The sample and the standards (about a fifth of the frame) are valid; the unlit
    // surround is noise floor in every loop.
    assert!(group.valid_fraction > 0.15, "{}", group.valid_fraction);
    assert!(fitted_hdr_dir().join("hdr.toml").is_file());
}

/// Prints each standard's read-back figures; returns (standard, mean relative error,
/// worst absolute error).
fn print_read_back(report: &radiometry::MergeReport, rig: &Rig, label: &str) -> Vec<(usize, f64, f64)> {
    let mut out = Vec::new();
    for (s, (rel, abs)) in read_back_errors(report, rig).iter().enumerate() {
        let (mean, worst) = mean_worst(rel);
        let (_, worst_abs) = mean_worst(abs);
        let within = rel.iter().filter(|e| e.abs() <= 0.01).count();
        let min_px = report
            .groups
            .iter()
            .filter_map(|g| g.white_balance.as_ref())
            .flat_map(|wb| wb.standards.iter().filter(|st| st.name == rig.standards[s].name))
            .map(|st| st.pixels)
            .min()
            .unwrap_or(0);
        println!(
            "{label}, {}: {} readings, relative read-back error mean {mean:+.4}, worst {worst:.4}, {within} within 1 %; worst absolute {worst_abs:.5}; fewest pixels {min_px}",
            rig.standards[s].name,
            rel.len()
        );
        // Per loop the standard was read from.
        let mut per_loop: std::collections::BTreeMap<usize, Vec<(f64, f64)>> = Default::default();
        for st in report
            .groups
            .iter()
            .filter_map(|g| g.white_balance.as_ref())
            .flat_map(|wb| wb.standards.iter().filter(|st| st.name == rig.standards[s].name))
        {
            for ch in 0..3 {
                per_loop
                    .entry(st.exposure_loop.unwrap_or(usize::MAX))
                    .or_default()
                    .push((
                        st.read_back[ch] / st.reflectance - 1.0,
                        st.signal_error[ch] / st.signal[ch].abs().max(f64::MIN_POSITIVE),
                    ));
            }
        }
        for (k, v) in &per_loop {
            let e: Vec<f64> = v.iter().map(|f| f.0).collect();
            let (lmean, lworst) = mean_worst(&e);
            println!(
                "  read from loop {k}: {}, mean {lmean:+.4}, worst {lworst:.4}, {} within 1 %; mean standard error {:.4}, mean pull {:+.2}",
                v.len(),
                e.iter().filter(|e| e.abs() <= 0.01).count(),
                v.iter().map(|f| f.1).sum::<f64>() / v.len() as f64,
                v.iter().map(|f| f.0 / f.1).sum::<f64>() / v.len() as f64,
            );
        }
        out.push((s, mean, worst_abs));
    }
    out
}

/// Readings farther from their reflectance than 1 % plus 4 standard errors of the
/// standard's mean (the shot noise of its pixels, which at 256×192 is up to 1.5 % on a
/// standard): (camera, flash, standard, channel, relative error, standard error).
fn readings_beyond_their_noise(report: &radiometry::MergeReport) -> Vec<(u16, u16, String, usize, f64, f64)> {
    let mut outliers = Vec::new();
    for g in &report.groups {
        for st in g.white_balance.iter().flat_map(|wb| &wb.standards) {
            for ch in 0..3 {
                let e = (st.read_back[ch] / st.reflectance - 1.0).abs();
                let sigma = st.signal_error[ch] / st.signal[ch].abs().max(f64::MIN_POSITIVE);
                if e > 0.01 + 4.0 * sigma {
                    outliers.push((g.camera, g.flash, st.name.clone(), ch, e, sigma));
                }
            }
        }
    }
    outliers
}

/// Pixels of the uniform patch through which [`expected_read_back`] takes a reading's
/// expectation: its noise is that of a standard 300 to 2,000 times larger than the
/// mini rig's at 256×192.
const EXPECTATION_PIXELS: u32 = 256;

/// The expectation of every white-balanced reading of `report` (merged with `cal`) in
/// the many-pixel limit, against the certified reflectance. For each (camera, flash) and
/// standard: the noise-free radiance of its pixels (the simulator's render, averaged over
/// the layout the merge locates) is exposed through the camera's true sensor, shot and
/// read noise and 8-bit quantisation included, on a uniform 256×256 patch at the loop the
/// reading came from; the patch is read as the pipeline reads a standard, the mean of
/// `(h(Z) − b)/t_k` under `cal`, and balanced with the image's own gain, offset and mean
/// G. What is left is the pipeline's systematic error (curves, black levels, exposures,
/// the balance), without the finite standard's shot noise. Returns per standard the worst
/// relative error with where it is, and the worst over the cameras up to θ = 60°.
fn expected_read_back(
    sfx: &SessionFixture,
    report: &radiometry::MergeReport,
    cal: &RadiometricCalibration,
) -> Vec<(f64, String, f64)> {
    let rig = &sfx.scene.rig;
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let bright_loop = rig.loops.len() - 1;
    let mut out = vec![(0.0f64, String::new(), 0.0f64); rig.standards.len()];
    for camera in 0..rig.cameras.len() as u16 {
        let frames: Vec<image::RgbImage> = (0..rig.cameras.len() as u16)
            .filter_map(|f| sf.read_frame(camera, f, bright_loop).unwrap())
            .collect();
        let refs: Vec<&image::RgbImage> = frames.iter().collect();
        let layout = locate_standards(rig, camera, &refs, &LocateOptions::default()).unwrap();
        let sensor = &sfx.scene.truth.cameras[usize::from(camera)].sensor;
        let cam = cal.camera(camera).unwrap();
        for g in report.groups.iter().filter(|g| g.camera == camera) {
            let wb = g.white_balance.as_ref().unwrap();
            let mut radiance: BTreeMap<usize, image_sim::LinearImage> = BTreeMap::new();
            for (s, st) in rig.standards.iter().enumerate() {
                let reading = wb.standards.iter().find(|r| r.name == st.name).unwrap();
                let k = reading.exposure_loop.unwrap();
                let l = &rig.loops[k];
                let frame = radiance
                    .entry(k)
                    .or_insert_with(|| sfx.scene.radiance(camera, g.flash, l.flash_quantity).unwrap());
                let lit: Vec<[f32; 3]> = layout
                    .pixels_of(s)
                    .filter(|p| {
                        layout
                            .irradiance_factor(g.flash, &nalgebra::Point3::from(p.point))
                            .is_some()
                    })
                    .map(|p| frame.pixels[p.index as usize])
                    .collect();
                let mean: [f32; 3] = std::array::from_fn(|ch| {
                    (lit.iter().map(|p| f64::from(p[ch])).sum::<f64>() / lit.len() as f64) as f32
                });
                let mut patch = image_sim::LinearImage::new(EXPECTATION_PIXELS, EXPECTATION_PIXELS);
                patch.pixels.fill(mean);
                let seed = (u64::from(camera) << 32) | (u64::from(g.flash) << 8) | s as u64;
                let codes = sensor.expose(&patch, l.iso, seed).unwrap();
                let t = cal.relative_exposure(camera, g.flash, k).unwrap();
                let black = cam.iso(l.iso).unwrap().black_level;
                for ch in 0..3 {
                    let h = cam.response(ch).h;
                    let x = codes
                        .pixels()
                        .map(|px| h[usize::from(px[ch])] - black[ch])
                        .sum::<f64>()
                        / f64::from(EXPECTATION_PIXELS * EXPECTATION_PIXELS)
                        / t;
                    let read = std::f64::consts::PI * (x - wb.offset[ch]) / (wb.gain[ch] * reading.geometry);
                    let e = (read / st.reflectance - 1.0).abs();
                    if camera < 9 {
                        out[s].2 = out[s].2.max(e);
                    }
                    if e > out[s].0 {
                        out[s].0 = e;
                        out[s].1 = format!(
                            "camera {camera} flash {} ch {ch}: {:+.4}, loop {k}",
                            g.flash,
                            read / st.reflectance - 1.0
                        );
                    }
                }
            }
        }
    }
    for (s, (e, at, steep)) in out.iter().enumerate() {
        println!(
            "expected reading, {}: worst {e:.4} ({at}); cameras up to θ = 60°: {steep:.4}",
            rig.standards[s].name
        );
    }
    out
}

/// The whole pipeline with the fitted calibration, in the many-pixel limit
/// ([`expected_read_back`]): the 20 %, 50 % and 96.9 % standards' expected readings are
/// within 1 % of their certified reflectance in every camera × flash and channel. The
/// 2.3 % standard's are not at this frame size: under grazing flashes it reads 4–7
/// codes above the ISO400 black level, where 0.1 code is 2 % of its signal, and the
/// curve's shape over those codes rests on this session's own dim standards (34–60
/// pixels each at a θ = 75° camera), whose shot noise stays in the curve (measured
/// 256×192, seed 7: 20 / 50 / 96.9 % worst 0.74 / 0.70 / 0.57 %; 2.3 % worst 2.5 % at
/// camera 9, 1.8 % up to θ = 60°; without the unlit surround's black level 6.3 % and
/// 2.9 %; with single pixels alone 7.1 % and 4.8 %; with the true calibration the
/// balance leaves 1.1 %, see
/// [`white_balance_on_the_noise_free_standards_against_the_truth`]). The readings scatter
/// about their expectation by their pixels' shot noise
/// ([`fitted_calibration_white_balance_and_drift`]).
#[test]
fn fitted_calibration_expected_readings_against_the_certified_reflectance() {
    let sfx = session_fixture();
    let worst = expected_read_back(sfx, fitted_merge(), &fixture().calibration);
    for (s, (e, at, _)) in worst.iter().enumerate().skip(1) {
        assert!(*e < 0.01, "{}: {at}", sfx.scene.rig.standards[s].name);
    }
    assert!(worst[0].0 < 0.035, "white-2.3: {}", worst[0].1);
    assert!(worst[0].2 < 0.025, "white-2.3 up to θ = 60°: {}", worst[0].2);
}

/// The standards' readings against their pixel count: the whole fitted-calibration
/// pipeline (calibrate, merge, white balance) on a session at 2048×1536, 64 times the
/// pixels of [`RES`] (or at `PAINTDOME_STANDARDS_RES`, e.g. `1024x768`, and the seed
/// `PAINTDOME_STANDARDS_SEED`), with every
/// reading's expectation ([`expected_read_back`]). Measured at 2048×1536, seed 7 (about
/// 30 minutes on 2 cores, fewest pixels on a standard 4864): every expectation within
/// 1 %, worst 0.67 / 0.50 / 0.30 / 0.29 % for the 2.3 / 20 / 50 / 96.9 % standards
/// (2.3 %: 0.49 % up to θ = 60°); every 20 / 50 / 96.9 % reading within 1 % (worst
/// 0.53 / 0.32 / 0.33 %); the 2.3 % standard's readings 506 of 507 within 1 %, worst
/// 1.42 %, none beyond 1 % + 4 standard errors (mean standard error 0.26 %). With the
/// 1-px erosion alone (no [`LocateOptions::erode_fraction`]): 2.3 % expectation 0.98 %,
/// 500 of 507 readings within 1 % (seed 11: 0.72 %, 506 of 507); at 4000×3000, 482 of
/// 507 and the others' worst 0.8–0.92 %, all at camera 10, whose edge pixels took in
/// the surround ([`erosion_keeps_the_pixels_inside_the_true_standards_at_high_resolution`]).
/// At the rig's 4000×3000 with the erosion (seed 7, fewest pixels 18796; about 2.5 h on
/// a shared machine, reusable with `PAINTDOME_STANDARDS_KEEP`): every reading of every
/// standard within 1 %, worst 0.77 / 0.35 / 0.23 / 0.28 %; expectations within
/// 0.60 / 0.38 / 0.25 / 0.30 %.
/// Before the calibration took the standards' and the surround's means (single pixels
/// only): 2.3 % expectation 3.9 %, 477 of 507 readings within 1 %.
#[test]
#[ignore = "64 times the pixels of the other tests: about 30 minutes on 2 cores"]
fn standards_read_back_at_high_resolution() {
    let resolution = match std::env::var("PAINTDOME_STANDARDS_RES") {
        Ok(v) => {
            let (w, h) = v
                .split_once('x')
                .expect("PAINTDOME_STANDARDS_RES is WIDTHxHEIGHT");
            [w.parse().unwrap(), h.parse().unwrap()]
        }
        Err(_) => [2048, 1536],
    };
    let seed = std::env::var("PAINTDOME_STANDARDS_SEED").map_or(SEED, |v| {
        v.parse().expect("PAINTDOME_STANDARDS_SEED is an integer")
    });
    let label = format!("{}×{}, seed {seed}", resolution[0], resolution[1]);
    // PAINTDOME_STANDARDS_KEEP=ROOT: the session in ROOT/session, and its calibration
    // ROOT/calibration/radiometric.toml if that exists, from an earlier run.
    let sfx = match std::env::var("PAINTDOME_STANDARDS_KEEP") {
        Ok(root) => kept_session(Path::new(&root)),
        Err(_) => capture_session(resolution, seed),
    };
    let rig = &sfx.scene.rig;
    let calibration_file = sfx.root.join("calibration/radiometric.toml");
    if !calibration_file.is_file() {
        let t = std::time::Instant::now();
        radiometry::calibrate_session(&sfx.session, &calibration_file, &CalibrateOptions::default()).unwrap();
        println!("calibrated in {:.1} s", t.elapsed().as_secs_f64());
    }
    let t = std::time::Instant::now();
    let report = radiometry::merge_session(
        &sfx.session,
        &calibration_file,
        &sfx.root.join("hdr"),
        &MergeOptions::default(),
        &|_| {},
    )
    .unwrap();
    println!("merged in {:.1} s", t.elapsed().as_secs_f64());
    assert!(report.groups.iter().all(|g| g.white_balance.is_some()));
    for (s, mean, _) in print_read_back(&report, rig, &label) {
        assert!(
            mean.abs() < 0.003,
            "{}: mean read-back error {mean}",
            rig.standards[s].name
        );
    }
    let outliers = readings_beyond_their_noise(&report);
    println!(
        "{label}: {} readings beyond 1 % + 4 standard errors: {outliers:?}",
        outliers.len()
    );
    let calibration = RadiometricCalibration::load(&calibration_file).unwrap();
    let expected = expected_read_back(&sfx, &report, &calibration);
    // Every reading within 1 % + 4 standard errors, every expectation within 1 %.
    assert!(outliers.is_empty(), "{outliers:?}");
    for (s, (e, at, _)) in expected.iter().enumerate() {
        assert!(*e < 0.01, "{}: {at}", rig.standards[s].name);
    }
}

/// Stage 2 with the fitted calibration: the merged signal against the noise-free
/// simulated signal at loop 0's exposure, over the sample's pixels binned by decade of
/// true signal, from the glossy highlight to the diffuse tail. The fitted curves carry
/// one free scale per camera and channel (the white balance divides it out), taken here
/// from the white standard of the same image. Returns the decades checked.
fn merged_against_truth(cal: &RadiometricCalibration, groups: &[(u16, u16)], bound: f64) -> Vec<i32> {
    let sfx = session_fixture();
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let rig = &sfx.scene.rig;
    let options = MergeOptions::default();
    let mut decades = std::collections::BTreeSet::new();
    let mut worst = (0.0f64, String::new());
    for &(camera, flash) in groups {
        let group = sf.read_group(camera, flash).unwrap();
        let hdr = merge_group(&group, cal, &options).unwrap();
        let truth = true_signal_at_loop0(sfx, camera, flash);
        let white = white_standard_pixels(rig, camera, &group);
        assert!(
            white.len() >= 10,
            "camera {camera}: {} white-standard pixels",
            white.len()
        );
        let on_sample = pixels_on_sample(rig, camera, hdr.width, hdr.height);
        for ch in 0..3 {
            let m: Vec<f64> = hdr.rgb.iter().map(|p| f64::from(p[ch])).collect();
            let t: Vec<f64> = truth.iter().map(|p| p[ch]).collect();
            let scale = mean_over(&m, &white) / mean_over(&t, &white);
            let mut bins: std::collections::BTreeMap<i32, Vec<usize>> = Default::default();
            for (i, &tv) in t.iter().enumerate() {
                if on_sample[i] && tv > 0.0 {
                    bins.entry(tv.log10().floor() as i32).or_default().push(i);
                }
            }
            let mut line = Vec::new();
            for (decade, idx) in &bins {
                let counted = idx.iter().filter(|&&i| hdr.valid[i][ch] > 0).count();
                // Enough pixels for the mean to beat the shot noise (a tail pixel alone is
                // noisy by tens of percent), and valid in some loop for most.
                if idx.len() < if *decade >= -3 { 5 } else { 100 } || 2 * counted < idx.len() {
                    continue;
                }
                let ratio = mean_over(&m, idx) / mean_over(&t, idx) / scale;
                line.push(format!("1e{decade}: {ratio:.4} ({} px)", idx.len()));
                if (ratio - 1.0).abs() > worst.0 {
                    worst = (
                        (ratio - 1.0).abs(),
                        format!("camera {camera} flash {flash} ch {ch} 1e{decade}"),
                    );
                }
                decades.insert(*decade);
            }
            println!(
                "camera {camera} flash {flash} ch {ch}: scale {scale:.4}; {}",
                line.join(", ")
            );
        }
    }
    println!(
        "merged/true worst deviation {:.4} ({}) over decades {decades:?}",
        worst.0, worst.1
    );
    assert!(
        worst.0 < bound,
        "merged/true off by {:.4} at {}",
        worst.0,
        worst.1
    );
    decades.into_iter().collect()
}

/// The fitted calibration merges over at least 5 decades (1e-6 to 1e-2 of full scale at
/// loop 0's exposure) within 2 % of the true signal at the cameras up to θ = 60°
/// (measured 256×192, seed 7: 0.93 % worst); in the noise-floor tail of the θ = 75°
/// cameras within 5 % (measured 1.4 %).
#[test]
fn hdr_merge_with_fitted_calibration_matches_noise_free_radiance() {
    let fx = fixture();
    let decades = merged_against_truth(&fx.calibration, &[(1, 3), (3, 1), (0, 0), (5, 7)], 0.02);
    assert!(decades.len() >= 5, "{decades:?}");
    let grazing = merged_against_truth(&fx.calibration, &[(9, 0), (12, 0)], 0.05);
    assert!(!grazing.is_empty());
}

/// The true calibration merges within 2 % over the same 5 decades.
#[test]
fn hdr_merge_with_true_calibration_matches_noise_free_radiance_within_2_percent() {
    let cal = RadiometricCalibration::load(truth_calibration_file()).unwrap();
    let decades = merged_against_truth(&cal, &[(1, 3), (3, 1), (0, 0), (5, 7), (9, 0), (12, 0)], 0.02);
    assert!(decades.len() >= 5, "{decades:?}");
}

/// Pixel indices of the white (96.9 %) standard in a group, located in its brightest frame.
fn white_standard_pixels(rig: &Rig, camera: u16, group: &GroupFrames) -> Vec<usize> {
    let bright: Vec<&image::RgbImage> = group.frames.iter().flatten().collect();
    let layout = locate_standards(
        rig,
        camera,
        &bright[bright.len() - 1..],
        &LocateOptions::default(),
    )
    .unwrap();
    layout.pixels_of(3).map(|p| p.index as usize).collect()
}

/// The white balance's correction against the truth, apart from each image's own shot
/// noise: the session merged with the true calibration (so the merged signal is the
/// sensor's true signal), white-balanced, and each image's balance `(a, c)` applied to
/// the noise-free signal of its standards' pixels. Every standard must read its certified
/// reflectance within 1 % in every camera × flash and channel. (The noisy readings
/// themselves scatter by their pixels' shot noise: [`fitted_calibration_white_balance_and_drift`].)
/// The noise-free signal of every pixel at loop 0's exposure, as a loop to read the
/// standards from.
struct NoiseFree(Vec<[f64; 3]>);

impl radiometry::whitebalance::LoopSignal for NoiseFree {
    fn exposure_loop(&self) -> usize {
        0
    }

    fn signal(&self, index: usize) -> Option<[f64; 3]> {
        self.0.get(index).copied()
    }
}

/// A loop that clips wherever a channel of [`NoiseFree`] exceeds `limit`.
struct ClippedAbove<'a> {
    loop_index: usize,
    inner: &'a NoiseFree,
    limit: f64,
}

impl radiometry::whitebalance::LoopSignal for ClippedAbove<'_> {
    fn exposure_loop(&self) -> usize {
        self.loop_index
    }

    fn signal(&self, index: usize) -> Option<[f64; 3]> {
        self.inner
            .0
            .get(index)
            .copied()
            .filter(|v| v.iter().all(|&x| x <= self.limit))
    }
}

/// A standard is read from the brightest loop in which none of its pixels clips: where
/// the bright loop clips the white standard, that one comes from the darker loop and
/// the others stay in the bright one, with the same values.
#[test]
fn each_standard_is_read_from_the_brightest_loop_in_which_it_does_not_clip() {
    use radiometry::whitebalance::read_standards;
    let sfx = session_fixture();
    let rig = &sfx.scene.rig;
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let (camera, flash) = (1u16, 3u16);
    let frames: Vec<image::RgbImage> = (0..13u16)
        .filter_map(|f| sf.read_frame(camera, f, rig.loops.len() - 1).unwrap())
        .collect();
    let refs: Vec<&image::RgbImage> = frames.iter().collect();
    let layout = locate_standards(rig, camera, &refs, &LocateOptions::default()).unwrap();
    let dark = NoiseFree(true_signal_at_loop0(sfx, camera, flash));
    let plain = read_standards(rig, flash, &layout, &[&dark]);
    assert_eq!(plain.len(), 4);
    // Between the 50 % and the 96.9 % standard's signals (ratio 1.9).
    let limit = 0.75 * plain[3].signal[1].min(plain[3].signal[0]).min(plain[3].signal[2]);
    assert!(plain[2].signal.iter().all(|&v| v < 0.9 * limit), "{plain:?}");
    let bright = ClippedAbove {
        loop_index: 3,
        inner: &dark,
        limit,
    };
    let read = read_standards(rig, flash, &layout, &[&bright, &dark]);
    assert_eq!(read.len(), 4);
    for (r, p) in read.iter().zip(&plain) {
        assert_eq!(r.signal, p.signal);
        assert_eq!(r.pixels, p.pixels);
    }
    let loops: Vec<Option<usize>> = read.iter().map(|r| r.exposure_loop).collect();
    assert_eq!(loops, vec![Some(3), Some(3), Some(3), Some(0)]);
    // Clipped in every loop: no reading.
    let none = read_standards(rig, flash, &layout, &[&bright]);
    assert_eq!(
        none.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(),
        ["white-2.3", "white-20", "white-50"]
    );
}

#[test]
fn white_balance_on_the_noise_free_standards_against_the_truth() {
    let sfx = session_fixture();
    let rig = &sfx.scene.rig;
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let out = sfx.root.join("hdr-truth");
    let report = radiometry::merge_session(
        &sfx.session,
        truth_calibration_file(),
        &out,
        &MergeOptions::default(),
        &|_| {},
    )
    .unwrap();
    let bright_loop = rig.loops.len() - 1;
    let mut worst = vec![(0.0f64, String::new()); rig.standards.len()];
    let mut checked = 0usize;
    let mut unread = vec![0usize; rig.standards.len()];
    // The same over the cameras up to θ = 60° (ids 0–8).
    let mut steep = vec![0.0f64; rig.standards.len()];
    for camera in 0..13u16 {
        // The standards located as the merge locates them, in the brightest loop.
        let frames: Vec<image::RgbImage> = (0..13u16)
            .filter_map(|f| sf.read_frame(camera, f, bright_loop).unwrap())
            .collect();
        let refs: Vec<&image::RgbImage> = frames.iter().collect();
        let layout = locate_standards(rig, camera, &refs, &LocateOptions::default()).unwrap();
        for g in report.groups.iter().filter(|g| g.camera == camera) {
            let wb = g
                .white_balance
                .as_ref()
                .unwrap_or_else(|| panic!("camera {camera} flash {}: {}", g.flash, g.note));
            let truth = true_signal_at_loop0(sfx, camera, g.flash);
            let noise_free =
                radiometry::whitebalance::read_standards(rig, g.flash, &layout, &[&NoiseFree(truth)]);
            assert_eq!(
                noise_free.len(),
                rig.standards.len(),
                "camera {camera} flash {}",
                g.flash
            );
            for (s, st) in noise_free.iter().enumerate() {
                // A standard clipped in every loop has no reading in this image.
                if !wb.standards.iter().any(|r| r.name == st.name) {
                    unread[s] += 1;
                    continue;
                }
                for ch in 0..3 {
                    let read =
                        std::f64::consts::PI * (st.signal[ch] - wb.offset[ch]) / (wb.gain[ch] * st.geometry);
                    let e = read / st.reflectance - 1.0;
                    if camera < 9 {
                        steep[s] = steep[s].max(e.abs());
                    }
                    if e.abs() > worst[s].0 {
                        worst[s] = (
                            e.abs(),
                            format!(
                                "camera {camera} flash {} ch {ch}: {e:+.4}, {} px",
                                g.flash, st.pixels
                            ),
                        );
                    }
                    checked += 1;
                }
            }
        }
    }
    for (s, (e, at)) in worst.iter().enumerate() {
        println!(
            "true calibration, white balance on the noise-free signal, {}: worst {e:.4} ({at}); cameras up to θ = 60°: {:.4}",
            rig.standards[s].name, steep[s]
        );
    }
    println!(
        "checked {checked} (camera, flash, standard, channel); images without a reading, per standard: {unread:?}"
    );
    println!(
        "flash factors Φ_f (R G B): {:?}",
        report
            .flash_gains
            .iter()
            .map(|f| format!("{}: {:.3} {:.3} {:.3}", f.id, f.gain[0], f.gain[1], f.gain[2]))
            .collect::<Vec<_>>()
    );
    // Every standard is read in every image: from the brightest loop, over all its
    // pixels, also where they are in the noise floor one by one.
    assert_eq!(unread, vec![0; rig.standards.len()]);
    assert_eq!(checked, 169 * 4 * 3);
    // 20 %, 50 % and 96.9 %: within 1 % in every image (measured 256×192, seed 7: 0.61 %).
    for (s, (e, at)) in worst.iter().enumerate().skip(1) {
        assert!(*e < 0.01, "{}: {at}", rig.standards[s].name);
    }
    // 2.3 %: its reading is what fixes each camera's offset, and under a grazing flash
    // its signal is a quarter of a frontal one's, so the offsets' noise weighs most
    // there. Shrunk towards the cameras' common offset, it leaves 0.93 % up to θ = 60°
    // and 1.08 % overall, at a θ = 75° camera with 34 pixels (measured 256×192, seed 7;
    // each camera's own offset left 1.7 % and 3.6 % on the standards the merge resolved).
    assert!(steep[0] < 0.01, "white-2.3 up to θ = 60°: {}", steep[0]);
    assert!(worst[0].0 < 0.015, "white-2.3: {}", worst[0].1);
}

/// A resumed merge (`overwrite = false`) keeps the files that exist, merges only the
/// missing ones, and pools the readings the kept files recorded: the white balance is the
/// same as the uninterrupted merge's.
#[test]
fn resumed_merge_keeps_files_and_gives_the_same_white_balance() {
    let full = fitted_merge();
    let fx = fixture();
    let sfx = session_fixture();
    let dir = sfx.root.join("hdr-resumed");
    for g in &full.groups {
        let to = dir.join(&g.file);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(fitted_hdr_dir().join(&g.file), &to).unwrap();
    }
    // Interrupted before (camera 4, flash 6) was merged.
    std::fs::remove_file(dir.join("L006/C004.exr")).unwrap();
    // (camera 2, flash 5) kept under another balance: the same camera-linear values as
    // BRDF × 2 under half the gain. The resumed merge must take it back and rebalance it.
    let other = dir.join("L005/C002.exr");
    let mut file = radiometry::hdr::read_hdr(&other).unwrap();
    let gains: Vec<f64> = file.attributes["wb_gain"]
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    for px in &mut file.rgb {
        *px = px.map(|v| 2.0 * v);
    }
    file.attributes.insert(
        "wb_gain".into(),
        gains
            .iter()
            .map(|g| format!("{:e}", g / 2.0))
            .collect::<Vec<_>>()
            .join(" "),
    );
    radiometry::hdr::write_hdr(&other, &file).unwrap();
    let options = MergeOptions {
        overwrite: false,
        ..MergeOptions::default()
    };
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let resumed = radiometry::merge_session(&sfx.session, &fx.calibration_file, &dir, &options, &|p| {
        // Merged, of every group (the others are kept); then balanced and written.
        let total = if p.pass == radiometry::MergePass::Merge {
            169
        } else {
            1
        };
        assert_eq!((p.camera, p.flash, p.done, p.total), (4, 6, 1, total));
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.into_inner(), 2);
    assert_eq!(resumed.skipped, 168);
    for (a, b) in full.groups.iter().zip(&resumed.groups) {
        assert_eq!((a.camera, a.flash), (b.camera, b.flash));
        let (wa, wb) = (
            a.white_balance.as_ref().unwrap(),
            b.white_balance.as_ref().unwrap(),
        );
        for ch in 0..3 {
            assert!((wa.gain[ch] / wb.gain[ch] - 1.0).abs() < 1e-9, "{a:?} {b:?}");
            assert!((wa.offset[ch] - wb.offset[ch]).abs() <= 1e-9 * wa.gain[ch]);
        }
    }
    // The re-merged file is balanced like the others.
    let file = radiometry::hdr::read_hdr(&dir.join("L006/C004.exr")).unwrap();
    let before = radiometry::hdr::read_hdr(&fitted_hdr_dir().join("L006/C004.exr")).unwrap();
    assert_eq!(file.attributes["units"], "brdf-per-sr");
    assert_eq!(file.rgb, before.rgb);
    let file = radiometry::hdr::read_hdr(&other).unwrap();
    let before = radiometry::hdr::read_hdr(&fitted_hdr_dir().join("L005/C002.exr")).unwrap();
    assert_eq!(file.attributes["wb_gain"], before.attributes["wb_gain"]);
    let worst = file
        .rgb
        .iter()
        .zip(&before.rgb)
        .zip(&file.valid)
        .filter(|(_, v)| !v.contains(&0))
        .flat_map(|((a, b), _)| (0..3).map(move |ch| (a[ch] - b[ch]).abs() / b[ch].abs().max(1e-6)))
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "rebalanced file off by {worst}");
}

/// [`residual_drift`] for a merge whose flash geometry at a plane point is `g_used`.
fn residual_drift_in(
    report: &radiometry::MergeReport,
    cal: &RadiometricCalibration,
    scene: &SimScene,
    k: usize,
    g_used: &dyn Fn(u16, &nalgebra::Point3<f64>) -> Option<f64>,
) -> (f64, f64, usize) {
    use paintdome::dome::sim::render::FlashEmitter;
    let truth = &scene.truth;
    let fq = scene.rig.loops[k].flash_quantity;
    let p0 = nalgebra::Point3::origin();
    let (mut worst, mut sum2, mut count) = (0.0f64, 0.0f64, 0usize);
    for c in 0..truth.cameras.len() as u16 {
        for ch in 0..3 {
            let r: Vec<f64> = report
                .groups
                .iter()
                .filter(|g| g.camera == c)
                .filter_map(|g| {
                    let wb = g.white_balance.as_ref()?;
                    let f = usize::from(g.flash);
                    let emitter = FlashEmitter::from_truth(&truth.cameras[f], &truth.flashes[f], fq);
                    let g_true = emitter.irradiance_point(&p0).0;
                    let t_k = cal.relative_exposure(c, g.flash, k)?;
                    Some(wb.gain[ch] * t_k * g_used(g.flash, &p0)? / (g_true * emitter.colour[ch]))
                })
                .collect();
            if r.len() < 2 {
                continue;
            }
            let mean = r.iter().sum::<f64>() / r.len() as f64;
            for v in &r {
                let d = v / mean - 1.0;
                worst = worst.max(d.abs());
                sum2 += d * d;
                count += 1;
            }
        }
    }
    (worst, (sum2 / count.max(1) as f64).sqrt(), count / 3)
}

/// A copy of the session (frames hard-linked) with the simulator's true cameras as its
/// geometric calibration, `calibration/geometric.toml`, made once. The shared session
/// keeps none, so the other tests run in the nominal geometry.
fn calibrated_session() -> &'static PathBuf {
    fn link_tree(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let (src, dst) = (entry.path(), to.join(entry.file_name()));
            if entry.file_type().unwrap().is_dir() {
                link_tree(&src, &dst);
            } else if std::fs::hard_link(&src, &dst).is_err() {
                std::fs::copy(&src, &dst).unwrap();
            }
        }
    }
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let sfx = session_fixture();
        let dir = sfx.root.join("session-calibrated");
        link_tree(&sfx.session, &dir);
        let path = radiometry::standards::session_geometric_calibration(&dir);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        paintdome::fit::ideal::calibration_from_truth(&sfx.scene)
            .save(&path)
            .unwrap();
        dir
    })
}

/// How a layout places the standards against the true camera: the largest distance
/// between the layout's and the true projection of a standard's corners and centre
/// (pixels), the eroded pixels whose footprint (grown by the erosion) is not inside
/// their standard under the true camera, and the largest error of a pixel's plane point
/// (metres).
fn placement_against_truth(
    layout: &radiometry::standards::StandardLayout,
    truth: &paintdome::geometry::CameraModel,
    rig: &Rig,
) -> (f64, usize, f64) {
    let mut worst_px = 0.0f64;
    for st in &rig.standards {
        let h = st.size_m / 2.0;
        for (dx, dy) in [(-h, -h), (h, -h), (h, h), (-h, h), (0.0, 0.0)] {
            let p = nalgebra::Point3::new(st.center_m[0] + dx, st.center_m[1] + dy, 0.0);
            let a = layout.view.project(&p).unwrap();
            let b = truth.project(&p).unwrap();
            worst_px = worst_px.max((a[0] - b.x).hypot(a[1] - b.y));
        }
    }
    let e = 0.5 + LocateOptions::default().erode_px;
    let (mut bad, mut worst_m) = (0usize, 0.0f64);
    for px in &layout.pixels {
        let st = &rig.standards[usize::from(px.standard)];
        let (x, y) = (
            f64::from(px.index % layout.width),
            f64::from(px.index / layout.width),
        );
        let inside = [(-e, -e), (e, -e), (e, e), (-e, e)].iter().all(|&(dx, dy)| {
            truth
                .sample_point(&nalgebra::Point2::new(x + dx, y + dy))
                .is_some_and(|p| {
                    (p.x - st.center_m[0]).abs() < st.size_m / 2.0
                        && (p.y - st.center_m[1]).abs() < st.size_m / 2.0
                })
        });
        bad += usize::from(!inside);
        let q = truth.sample_point(&nalgebra::Point2::new(x, y)).unwrap();
        worst_m = worst_m.max((q - nalgebra::Point3::from(px.point)).norm());
    }
    (worst_px, bad, worst_m)
}

/// Issue #6 Deliver 3 through the geometric calibration: with the simulator's true
/// cameras as the session's `calibration/geometric.toml` (picked up by default), the
/// standards are placed where the true cameras see them and the image correction is
/// only a check; the merge records the geometry, stores the calibrated G, and removes the
/// injected per-flash drift, compared with the nominal geometry + image correction.
#[test]
fn calibrated_geometry_locates_the_standards_and_removes_the_drift() {
    use paintdome::radiometry::standards::{DomeGeometry, GeometrySource, locate_standards_in};
    let fx = fixture();
    let sfx = session_fixture();
    let rig = &sfx.scene.rig;
    let dir = calibrated_session();
    let start = std::time::Instant::now();
    let cal_path = radiometry::standards::session_geometric_calibration(dir);
    let geometry = Arc::new(DomeGeometry::for_session(dir, rig, &GeometrySource::Session).unwrap());
    assert_eq!(geometry.calibration.as_deref(), Some(cal_path.as_path()));

    // The rig's nominal cameras posing as a calibration: wrong by the true cameras'
    // deviations, a few pixels.
    let nominal_cal = {
        let mut c = paintdome::fit::ideal::calibration_from_truth(&sfx.scene);
        for (record, spec) in c.cameras.iter_mut().zip(&rig.cameras) {
            let pose = spec.pose();
            record.resolution_px = [spec.sensor.width_px, spec.sensor.height_px];
            record.intrinsics = spec.intrinsics;
            record.rotation = pose.rotation_rows();
            record.center_m = pose.center.coords.into();
        }
        c
    };
    let wrong_path = sfx.root.join("nominal-as-calibration.toml");
    let wrong = Arc::new(DomeGeometry::from_calibration(rig, &nominal_cal, &wrong_path, None).unwrap());
    let (mut refused, mut accepted) = (Vec::new(), Vec::new());

    // The standards, located as the merge locates them (the brightest loop, every flash).
    let sf = SessionFrames::open(dir).unwrap();
    let bright_loop = rig.loops.len() - 1;
    let (mut cal_centroid_sq, mut cal_centroids) = (0.0f64, 0usize);
    let (mut worst_residual, mut worst_shift) = (0.0f64, 0.0f64);
    let (mut worst_nominal_px, mut nominal_bad, mut worst_nominal_m) = (0.0f64, 0usize, 0.0f64);
    let mut nominal_residual = 0.0f64;
    for camera in 0..rig.cameras.len() as u16 {
        let frames: Vec<image::RgbImage> = (0..rig.cameras.len() as u16)
            .filter_map(|f| sf.read_frame(camera, f, bright_loop).unwrap())
            .collect();
        let refs: Vec<&image::RgbImage> = frames.iter().collect();
        let calibrated =
            locate_standards_in(rig, &geometry, camera, &refs, &LocateOptions::default()).unwrap();
        let nominal = locate_standards(rig, camera, &refs, &LocateOptions::default()).unwrap();
        // A calibration that does not fit the images is refused, naming the file, where
        // its centroids are more than 10 % of a standard's side off.
        if let Err(e) = locate_standards_in(rig, &wrong, camera, &refs, &LocateOptions::default()) {
            let e = e.to_string();
            assert!(e.contains(&wrong_path.display().to_string()), "{e}");
            refused.push((camera, nominal.correction_shift_px));
        } else {
            accepted.push((camera, nominal.correction_shift_px));
        }
        let (w, h) = frames[0].dimensions();
        let truth = sfx.scene.truth.cameras[usize::from(camera)].camera_model(Some((w, h)));
        // The calibrated geometry places every standard and pixel as the true camera does.
        let (cal_px, cal_bad, cal_m) = placement_against_truth(&calibrated, &truth, rig);
        assert!(
            cal_px < 1e-6 && cal_bad == 0 && cal_m < 1e-9,
            "camera {camera}: {cal_px} px, {cal_bad} pixels, {cal_m} m"
        );
        assert_eq!(
            calibrated.view.correction,
            radiometry::standards::ImageCorrection::IDENTITY
        );
        let (nom_px, nom_bad, nom_m) = placement_against_truth(&nominal, &truth, rig);
        worst_nominal_px = worst_nominal_px.max(nom_px);
        nominal_bad += nom_bad;
        worst_nominal_m = worst_nominal_m.max(nom_m);
        nominal_residual = nominal_residual.max(nominal.residual_px);
        // The measured centroids against the true projection.
        for (s, st) in rig.standards.iter().enumerate() {
            let m = calibrated.located[s].unwrap_or_else(|| panic!("camera {camera}: {} not found", st.name));
            let t = radiometry::standards::projected_centroid(st, |p| truth.project(p).map(|q| [q.x, q.y]))
                .unwrap();
            cal_centroid_sq += (m[0] - t[0]).powi(2) + (m[1] - t[1]).powi(2);
            cal_centroids += 1;
        }
        worst_residual = worst_residual.max(calibrated.residual_px);
        worst_shift = worst_shift.max(calibrated.correction_shift_px);
        eprintln!(
            "camera {camera}: calibrated: centroid residual {:.3} px, the correction would move a standard {:.3} px; nominal + correction: residual {:.3} px, placement error {nom_px:.3} px, {nom_bad} of {} pixels off their standard, plane points off by up to {:.3} mm",
            calibrated.residual_px,
            calibrated.correction_shift_px,
            nominal.residual_px,
            nominal.pixels.len(),
            nom_m * 1e3
        );
    }
    let centroid_rms = (cal_centroid_sq / cal_centroids as f64).sqrt();
    eprintln!(
        "the nominal cameras as a calibration: refused at {} of {} cameras (camera, how far the nominal geometry's correction moves the standards, px): {refused:?}; accepted: {accepted:?}",
        refused.len(),
        rig.cameras.len()
    );
    // Every camera whose nominal prediction is off by more than 3 px is refused.
    assert!(accepted.iter().all(|&(_, shift)| shift < 3.0), "{accepted:?}");
    eprintln!(
        "standards at {}×{}: calibrated: measured centroids {centroid_rms:.3} px RMS from the true projection, worst camera residual {worst_residual:.3} px, the fitted correction would move them up to {worst_shift:.3} px; nominal + correction: worst residual {nominal_residual:.3} px, placement up to {worst_nominal_px:.3} px off the true camera, {nominal_bad} eroded pixels off their standard, plane points up to {:.3} mm off",
        RES[0],
        RES[1],
        worst_nominal_m * 1e3
    );
    // The measured centroids carry their own bias (measured 256×192, seed 7: 0.22 px RMS,
    // one camera's 0.34 px); a correction fitted to them would move a perfect
    // calibration's standards by as much (0.43 px), which is why it is not applied.
    assert!(centroid_rms < 0.35, "{centroid_rms}");
    assert!(
        worst_residual < 0.5 && worst_shift < 0.6,
        "{worst_residual} {worst_shift}"
    );

    // The merge picks the calibration up by default and records it.
    let out = dir.join("HDR");
    let merge_start = std::time::Instant::now();
    let report =
        radiometry::merge_session(dir, &fx.calibration_file, &out, &MergeOptions::default(), &|_| {})
            .unwrap();
    let merge_seconds = merge_start.elapsed().as_secs_f64();
    let label = cal_path.display().to_string();
    assert_eq!(report.geometry, label);
    let toml_back: radiometry::MergeReport =
        toml::from_str(&std::fs::read_to_string(out.join("hdr.toml")).unwrap()).unwrap();
    assert_eq!(toml_back.geometry, label);
    assert_eq!(report.standards.len(), rig.cameras.len());
    assert!(
        report
            .standards
            .iter()
            .all(|s| s.located == rig.standards.len() && s.note.is_empty()),
        "{:?}",
        report.standards
    );
    let unbalanced = unbalanced_groups(&report);
    assert!(unbalanced.is_empty(), "{unbalanced:?}");
    // The file's G is the calibrated flash's at the true camera's plane point.
    let (camera, flash) = (5u16, 7u16);
    let file = radiometry::hdr::read_hdr(&out.join(format!("L{flash:03}/C{camera:03}.exr"))).unwrap();
    assert_eq!(file.attributes["geometry"], label);
    let truth = sfx.scene.truth.cameras[usize::from(camera)].camera_model(Some((file.width, file.height)));
    let (mut g_checked, mut g_worst) = (0usize, 0.0f64);
    for i in (0..file.rgb.len()).step_by(97) {
        let (x, y) = ((i % file.width as usize) as f64, (i / file.width as usize) as f64);
        if let Some(g) = truth
            .sample_point(&nalgebra::Point2::new(x, y))
            .and_then(|p| geometry.irradiance_factor(flash, &p))
        {
            g_worst = g_worst.max((f64::from(file.flash_geometry[i]) / g - 1.0).abs());
            g_checked += 1;
        }
    }
    assert!(g_checked > 100 && g_worst < 1e-6, "{g_checked} pixels, {g_worst}");

    // The injected per-flash energy × colour, after white balance: calibrated against
    // nominal + correction (the shared merge of the same frames).
    let (drift, rms, groups) = residual_drift_in(&report, &fx.calibration, &sfx.scene, 2, &|f, p| {
        geometry.irradiance_factor(f, p)
    });
    let (drift0, rms0, _) = residual_drift_in(&report, &fx.calibration, &sfx.scene, 0, &|f, p| {
        geometry.irradiance_factor(f, p)
    });
    let (nominal_drift, nominal_rms, _) = residual_drift(fitted_merge(), &fx.calibration, &sfx.scene, 2);
    let (nominal_drift0, nominal_rms0, _) = residual_drift(fitted_merge(), &fx.calibration, &sfx.scene, 0);
    // What is left of G: calibrated and nominal G over the true one at the sample centre
    // (the true flash sits up to 1 mm off its nominal offset in its camera's frame).
    let p0 = nalgebra::Point3::origin();
    let g_ratio = |g: &dyn Fn(u16) -> Option<f64>| {
        let r: Vec<f64> = (0..rig.cameras.len() as u16)
            .map(|f| {
                let i = usize::from(f);
                let e = paintdome::dome::sim::render::FlashEmitter::from_truth(
                    &sfx.scene.truth.cameras[i],
                    &sfx.scene.truth.flashes[i],
                    0,
                );
                g(f).unwrap() * e.intensity / e.irradiance_point(&p0).0 - 1.0
            })
            .collect();
        r.iter().fold(0.0f64, |a, v| a.max(v.abs()))
    };
    let g_cal = g_ratio(&|f| geometry.irradiance_factor(f, &p0));
    let g_nom = g_ratio(&|f| radiometry::standards::irradiance_factor(rig, f, &p0));
    let read_back = |r: &radiometry::MergeReport| -> Vec<String> {
        read_back_errors(r, rig)
            .iter()
            .zip(&rig.standards)
            .map(|((rel, _), st)| {
                let (mean, worst) = mean_worst(rel);
                format!("{} mean {mean:+.4} worst {worst:.4}", st.name)
            })
            .collect()
    };
    eprintln!(
        "per-flash energy × colour left after white balance (at FQ0) over {groups} (camera, flash): calibrated geometry worst {drift:.4}, RMS {rms:.4} (at FQ2: {drift0:.4}, {rms0:.4}); nominal + correction worst {nominal_drift:.4}, RMS {nominal_rms:.4} (at FQ2: {nominal_drift0:.4}, {nominal_rms0:.4})"
    );
    eprintln!(
        "G at the sample centre against the true flash: calibrated worst {g_cal:.4}, nominal worst {g_nom:.4}"
    );
    eprintln!("read-back, calibrated: {:?}", read_back(&report));
    eprintln!("read-back, nominal + correction: {:?}", read_back(fitted_merge()));
    eprintln!(
        "calibrated-geometry test: {:.1} s (merge {merge_seconds:.1} s)",
        start.elapsed().as_secs_f64()
    );
    assert!(drift < 0.005, "{drift}");
    assert!(rms < 0.002, "{rms}");
    assert!(g_cal < g_nom, "calibrated G {g_cal}, nominal {g_nom}");
}

/// A geometric calibration that cannot be used stops the merge and the radiometric
/// calibration with an error naming the file, before any image is written.
#[test]
fn unusable_geometric_calibration_names_the_file() {
    use paintdome::radiometry::standards::GeometrySource;
    let sfx = session_fixture();
    let dir = sfx.root.join("foreign-geometry");
    std::fs::create_dir_all(&dir).unwrap();
    let mut foreign = paintdome::fit::ideal::calibration_from_truth(&sfx.scene);
    foreign.rig = "another-dome".into();
    let foreign_path = dir.join("foreign.toml");
    foreign.save(&foreign_path).unwrap();
    let broken_path = dir.join("broken.toml");
    std::fs::write(&broken_path, "format_version = 1\ncameras = 3\n").unwrap();
    for path in [&foreign_path, &broken_path] {
        let out = dir.join("HDR");
        let merge = MergeOptions {
            geometry: GeometrySource::File(path.clone()),
            ..MergeOptions::default()
        };
        let e = radiometry::merge_session(&sfx.session, truth_calibration_file(), &out, &merge, &|_| {})
            .unwrap_err()
            .to_string();
        eprintln!("merge: {e}");
        assert!(e.contains(&path.display().to_string()), "{e}");
        assert!(!out.exists());
        let calibrate = CalibrateOptions {
            geometry: GeometrySource::File(path.clone()),
            ..CalibrateOptions::default()
        };
        let e = radiometry::calibrate_session(&sfx.session, &dir.join("radiometric.toml"), &calibrate)
            .unwrap_err()
            .to_string();
        assert!(e.contains(&path.display().to_string()), "{e}");
    }
}

/// The erosion at high resolution: the located standards sit off their true place by a
/// fraction of their size, so the pixels kept must stay that fraction inside
/// ([`LocateOptions::erode_fraction`]), not a fixed pixel. Camera 10 of the mini rig
/// (θ = 75°, the largest centroid residual at 4000×3000) at 2048×1536, nominal geometry,
/// bright-loop frames of all 13 flashes: with 1 px alone, eroded pixels whose footprint
/// leaves the true standard let the surround or the next standard into a reading; with
/// the default erosion none does.
#[test]
fn erosion_keeps_the_pixels_inside_the_true_standards_at_high_resolution() {
    let resolution = [2048, 1536];
    let camera = 10u16;
    let rig = Rig::load(&repo("rigs/mini-dome.toml")).unwrap();
    let backend = BackendSpec::Sim {
        seed: SEED,
        resolution,
        supersample: 1,
    };
    let manifest = capture::new_manifest(rig, PAINT, "erosion test", backend, CameraFailurePolicy::Stop);
    let dome = capture::sim_dome_for(&manifest).unwrap();
    let scene = dome.scene();
    let rig = &scene.rig;
    let bright = rig.loops.last().unwrap();
    let sensor = &scene.truth.cameras[usize::from(camera)].sensor;
    let frames: Vec<image::RgbImage> = (0..rig.cameras.len() as u16)
        .map(|f| {
            let radiance = scene.radiance(camera, f, bright.flash_quantity).unwrap();
            sensor.expose(&radiance, bright.iso, u64::from(f)).unwrap()
        })
        .collect();
    let refs: Vec<&image::RgbImage> = frames.iter().collect();
    let truth = scene.truth.cameras[usize::from(camera)].camera_model(Some((resolution[0], resolution[1])));
    let fixed_pixel = LocateOptions {
        erode_fraction: 0.0,
        ..LocateOptions::default()
    };
    let mut off = Vec::new();
    for options in [&fixed_pixel, &LocateOptions::default()] {
        let layout = locate_standards(rig, camera, &refs, options).unwrap();
        let (placement_px, bad, _) = placement_against_truth(&layout, &truth, rig);
        println!(
            "camera {camera} at 2048×1536, erode_fraction {}: residual {:.3} px, placement error {placement_px:.2} px, {bad} of {} pixels off their standard",
            options.erode_fraction,
            layout.residual_px,
            layout.pixels.len()
        );
        off.push((bad, layout.pixels.len()));
    }
    assert!(off[0].0 > 0, "{off:?}");
    assert_eq!(off[1].0, 0, "{off:?}");
    // The margin costs a fraction of the pixels, not the standards.
    assert!(off[1].1 * 10 > off[0].1 * 7, "{off:?}");
}

/// The 1-based line of the first line starting with `start`.
fn first_line(text: &str, start: &str) -> usize {
    text.lines().position(|l| l.starts_with(start)).expect(start) + 1
}

/// A calibration file with a NaN or negative black level or a falling inverse response
/// is refused on load, naming the file, the line and the field.
#[test]
fn calibration_files_with_bad_numbers_are_refused_naming_file_line_and_field() {
    let sfx = session_fixture();
    let good = truth_calibration(&sfx.scene.truth, &sfx.scene.rig);
    let path = Path::new("calibration/radiometric.toml");
    let refused = |cal: &RadiometricCalibration, start: &str, expect: &str| {
        let text = cal.to_toml().unwrap();
        let e = RadiometricCalibration::from_toml(&text, path)
            .unwrap_err()
            .to_string();
        let line = first_line(&text, start);
        println!("{e}");
        assert!(
            e.contains(&format!("calibration/radiometric.toml:{line}: {expect}")),
            "line {line}: {e}"
        );
    };
    let mut nan = good.clone();
    nan.cameras[0].iso[0].black_level[1] = f64::NAN;
    refused(
        &nan,
        "black_level = ",
        "cameras[0].iso[0].black_level: camera 0: G: must be finite, ≥ 0",
    );
    let mut negative = good.clone();
    negative.cameras[0].iso[0].black_level[0] = -0.01;
    refused(
        &negative,
        "black_level = ",
        "cameras[0].iso[0].black_level: camera 0: R: must be finite, ≥ 0",
    );
    let mut falling = good.clone();
    let g = &mut falling.cameras[0].inverse_response.g;
    g[100] = g[99] - 0.01;
    refused(
        &falling,
        "g = ",
        "cameras[0].inverse_response.g: camera 0: not monotone: h(100)",
    );
    let mut gain = good.clone();
    gain.cameras[0].iso[0].gain = f64::INFINITY;
    refused(
        &gain,
        "gain = ",
        "cameras[0].iso[0].gain: camera 0: must be finite and > 0",
    );
    assert!(good.problems().is_empty(), "{:?}", good.problems());
}

/// Relative exposures of 10⁻³⁰ for the bright loops pass the file's checks, but their
/// weights `(t/s)²` underflowed f32 to 0, so that a pixel counted only in those loops
/// merged to 0/0 = NaN and was written so. Now every value written is finite; and a
/// calibration with a NaN black level (refused as a file) fails the merge naming it.
#[test]
fn merge_never_writes_non_finite_values() {
    let sfx = session_fixture();
    let rig = &sfx.scene.rig;
    let mut cal = truth_calibration(&sfx.scene.truth, rig);
    let fq0 = rig.loops[0].flash_quantity;
    for q in cal.flashes.iter_mut().flat_map(|f| &mut f.quantity) {
        if q.flash_quantity != fq0 {
            q.ratio *= 1e-30;
        }
    }
    let file = sfx.root.join("calibration/tiny-exposures.toml");
    cal.save(&file).unwrap();
    RadiometricCalibration::load(&file).expect("finite, positive ratios are valid");
    // The case occurs: pixels in the noise floor of loop 0 that the bright loops count.
    let sf = SessionFrames::open(&sfx.session).unwrap();
    let options = MergeOptions::default();
    let group = sf.read_group(0, 0).unwrap();
    let hdr = merge_group(&group, &cal, &options).unwrap();
    let iso0 = cal.camera(0).unwrap().iso(rig.loops[0].iso).unwrap();
    let frame0 = group.frames[0].as_ref().unwrap();
    let only_bright = (0..hdr.rgb.len() * 3)
        .filter(|&i| {
            let floor = iso0.black_code[i % 3] + options.noise_floor_codes;
            f64::from(frame0.as_raw()[i]) <= floor && hdr.valid[i / 3][i % 3] > 0
        })
        .count();
    println!("camera 0, flash 0: {only_bright} pixel channels counted in the bright loops only");
    assert!(only_bright > 100, "{only_bright}");

    let out = sfx.root.join("hdr-tiny-exposures");
    let no_wb = MergeOptions {
        white_balance: false,
        ..MergeOptions::default()
    };
    let report = radiometry::merge_session(&sfx.session, &file, &out, &no_wb, &|_| {}).unwrap();
    assert_eq!(report.written, 13 * 13);
    let mut values = 0usize;
    for g in &report.groups {
        let back = radiometry::hdr::read_hdr(&out.join(&g.file)).unwrap();
        let bad = back.rgb.iter().flatten().filter(|v| !v.is_finite()).count();
        assert_eq!(
            bad, 0,
            "camera {} flash {}: {bad} non-finite values",
            g.camera, g.flash
        );
        values += back.rgb.len() * 3;
    }
    println!("{values} values read back, all finite");

    let mut nan = truth_calibration(&sfx.scene.truth, rig);
    for e in &mut nan.cameras[0].iso {
        e.black_level = [f64::NAN; 3];
    }
    let e = merge_group(&group, &nan, &options).unwrap_err().to_string();
    assert!(
        e.contains("camera 0") && e.contains("black level") && e.contains("NaN"),
        "{e}"
    );
}
