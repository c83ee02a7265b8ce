//! Geometric calibration (Rump et al. 2008, §4.1) against the simulator's true cameras:
//! LED frames of the mini dome rendered at 640×480 with sensor noise, detected, calibrated
//! (step I, step II), compared with the truth; the 151-camera solve on synthetic
//! detections; the calibration file; the flash-highlight check (§5.1.1).
//!
//! The simulator's true cameras differ from nominal by a few mm, a few tenths of a degree
//! and ~1 % in focal length, each camera differently: step I's shared intrinsics cannot fit
//! them all, which is what the per-camera stages are for.

use std::path::Path;
use std::sync::OnceLock;
use std::time::Instant;

use image::RgbImage;
use nalgebra::{Point2, Point3, Rotation3, Vector3};
use paintdome::calibration::detect::{DetectParams, detect_leds};
use paintdome::calibration::highlight::{
    HighlightParams, check_highlight, find_highlight, flash_position, predicted_highlight,
};
use paintdome::calibration::{
    BoardView, CalibrationError, CalibrationFile, CalibrationFileError, CalibrationOptions, CalibrationStage,
    CameraCalibration, CameraObservations, GeometricCalibration, Initialisation, LedPoint, SolverOptions,
    Zoom, calibrate, refine_intrinsics,
};
use paintdome::dome::ExposureSetting;
use paintdome::dome::sim::led::led_projections;
use paintdome::dome::sim::truth::SimTruth;
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::geometry::{CameraModel, Pose};
use paintdome::model::Paint;
use paintdome::rig::Rig;
use paintdome::rig::target::LedTarget;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::support::repo;

const VGA: (u32, u32) = (640, 480);
/// ISO of the dark frames of the board.
const ISO: u16 = 50;
/// The focal length at the target zoom of step II over that of step I, nominal.
const ZOOM: f64 = 1.2;

fn target() -> LedTarget {
    LedTarget::load(&repo("calibration/led-target-11x11.toml")).expect("the committed LED target is valid")
}

fn rig(name: &str) -> Rig {
    Rig::load(&repo(&format!("rigs/{name}.toml"))).expect("the committed rig is valid")
}

/// The board's placements: 0 in the sample plane (it defines the sample frame), then
/// tilted by 20° about three different axes, turned in plane and moved by millimetres.
fn placements() -> Vec<Pose> {
    paintdome::calibration::procedure::suggested_placements()[..4].to_vec()
}

/// All seven suggested placements, for the 151-camera dome's grazing cameras.
fn all_placements() -> Vec<Pose> {
    paintdome::calibration::procedure::suggested_placements()
}

/// Every camera's detections of every placement it sees. A view whose detection fails
/// (the board behind the camera, or its mark out of the frame) is left out, as a
/// calibration run would.
fn observe(scene: &SimScene, target: &LedTarget) -> Vec<CameraObservations> {
    let params = DetectParams::default();
    (0..scene.rig.cameras.len() as u16)
        .map(|camera| CameraObservations {
            camera,
            resolution: scene.config.resolution,
            views: placements()
                .iter()
                .enumerate()
                .filter_map(|(j, pose)| {
                    let frame = scene.led_frame(camera, target, pose, ISO).expect("a sim camera");
                    let d = detect_leds(&frame, target, &params).ok()?;
                    Some(BoardView::from_detections(j, &d))
                })
                .collect(),
        })
        .collect()
}

struct Fixture {
    scene: SimScene,
    /// The same cameras at the target zoom: focal lengths × [`ZOOM`] × (1 ± 0.5 %), the
    /// principal point moved by up to 6 px and k1 by 0.01, as a zoom lens moves them.
    zoomed: SimScene,
    target: LedTarget,
    observations: Vec<CameraObservations>,
    zoomed_observations: Vec<CameraObservations>,
    /// Step I as the paper has it, and with per-camera intrinsics released after it.
    shared: GeometricCalibration,
    per_camera: GeometricCalibration,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let config = SimConfig {
            seed: 41,
            resolution: VGA,
            ..SimConfig::default()
        };
        let paint = Paint::preset("silver-metallic").expect("a preset");
        let scene = SimScene::new(rig("mini-dome"), &paint, config.clone());
        let mut zoomed = SimScene::new(rig("mini-dome"), &paint, config);
        for (i, cam) in zoomed.truth.cameras.iter_mut().enumerate() {
            let k = &mut cam.intrinsics;
            let wobble = (i as f64 * 0.7).sin();
            let zoom = ZOOM * (1.0 + 0.005 * (i as f64 * 1.3).cos());
            k.fx_px *= zoom;
            k.fy_px *= zoom;
            k.cx_px += 6.0 * wobble;
            k.cy_px -= 4.0 * wobble;
            k.k1 += 0.01;
        }
        let target = target();
        let observations = observe(&scene, &target);
        let zoomed_observations = observe(&zoomed, &target);
        let mini = rig("mini-dome");
        let shared = calibrate(&observations, &target, &mini, &CalibrationOptions::default())
            .expect("step I calibrates the mini dome");
        let per_camera_options = CalibrationOptions {
            per_camera_intrinsics: true,
            ..CalibrationOptions::default()
        };
        let per_camera = calibrate(&observations, &target, &mini, &per_camera_options)
            .expect("per-camera step I calibrates");
        Fixture {
            scene,
            zoomed,
            target,
            observations,
            zoomed_observations,
            shared,
            per_camera,
        }
    })
}

/// A calibrated camera's errors against its true model (the library's check, so that
/// the CLI's `--truth` report is the same).
type Errors = paintdome::calibration::check::CameraErrors;

fn errors(cal: &CameraCalibration, truth: &CameraModel, sample_size_m: f64) -> Errors {
    paintdome::calibration::check::camera_errors(cal, truth, sample_size_m).expect("the sample is in view")
}

fn truth_model(scene: &SimScene, camera: u16) -> CameraModel {
    scene.truth.cameras[usize::from(camera)].camera_model(Some(scene.config.resolution))
}

/// Prints a calibration against the truth; returns each camera's errors.
fn report(what: &str, scene: &SimScene, c: &GeometricCalibration) -> Vec<(CameraCalibration, Errors)> {
    println!(
        "{what}: {:?}, started from {:?}, RMS {:.4} px over {} LEDs, solver {:?}",
        c.stage, c.initialisation, c.rms_px, c.point_count, c.solver
    );
    if let Some(k) = c.shared_intrinsics {
        println!("  shared intrinsics {k:?}");
    }
    c.cameras
        .iter()
        .map(|cam| {
            let e = errors(cam, &truth_model(scene, cam.camera), scene.rig.sample.size_m);
            let u = cam.uncertainty.unwrap_or_default();
            println!(
                "  camera {:2}: rms {:.4} (max {:.4}) px | centre {:6.3} mm (σ {:.3}) rot {:.4}° (σ {:.4}) | \
                 fx {:+.3} % fy {:+.3} % (σ {:.3} %) cx {:+.2} cy {:+.2} px (σ {:.2}, {:.2}) k1 {:+.4} (σ {:.4}) | \
                 sample {:.3} mm",
                cam.camera,
                cam.rms_px,
                cam.max_error_px,
                e.centre_mm,
                u.center_m * 1000.0,
                e.rotation_deg,
                u.rotation_deg,
                e.fx_pct,
                e.fy_pct,
                u.fx_px / cam.intrinsics.fx_px * 100.0,
                e.cx_px,
                e.cy_px,
                u.cx_px,
                u.cy_px,
                e.k1,
                u.k1,
                e.sample_mm,
            );
            (*cam, e)
        })
        .collect()
}

fn max_of(errors: &[(CameraCalibration, Errors)], f: impl Fn(&Errors) -> f64) -> f64 {
    errors.iter().map(|(_, e)| f(e).abs()).fold(0.0, f64::max)
}

// ---------------------------------------------------------------------------------------
// Step I and step II on rendered, detected frames of the mini dome.

/// Step I as the paper has it: shared intrinsics fit every camera to about the detection
/// noise, but each camera's ~1 % focal-length deviation from the shared value is absorbed
/// by moving the camera along its axis, ~1 cm per % at 1 m.
#[test]
fn step_one_shared_intrinsics_fit_and_the_poses_absorb_the_focal_spread() {
    let f = fixture();
    let c = &f.shared;
    let errs = report("step I, shared intrinsics", &f.scene, c);
    assert_eq!(c.stage, CalibrationStage::SharedIntrinsics);
    assert_ne!(
        c.initialisation,
        Initialisation::Nominal,
        "Zhang's closed form starts it"
    );
    assert!(c.solver.iter().all(|r| r.converged), "{:?}", c.solver);
    assert_eq!(c.cameras.len(), 13);
    assert!(c.rms_px < 0.04, "RMS {:.4} px", c.rms_px);
    for (cam, e) in &errs {
        assert!(
            cam.rms_px < 0.05,
            "camera {}: RMS {:.4} px",
            cam.camera,
            cam.rms_px
        );
        assert!(!cam.own_intrinsics);
        // The focal error moves the camera along its axis: Δd ≈ (f̂/f − 1)·d, d ≈ 1 m.
        let along_axis_mm = e.fx_pct.abs() * 10.0;
        assert!(
            (e.centre_mm - along_axis_mm).abs() < 0.25 * along_axis_mm + 1.5,
            "camera {}: centre off by {:.2} mm, focal by {:.3} %",
            cam.camera,
            e.centre_mm,
            e.fx_pct
        );
        assert!(
            e.rotation_deg < 0.1,
            "camera {}: {:.4}°",
            cam.camera,
            e.rotation_deg
        );
    }
    // The shared focal length lies within the spread of the true ones.
    let shared = c.shared_intrinsics.expect("step I has shared intrinsics");
    let true_fx: Vec<f64> = (0..13)
        .map(|i| truth_model(&f.scene, i).intrinsics.fx_px)
        .collect();
    let (lo, hi) = true_fx
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        (lo..=hi).contains(&shared.fx_px),
        "shared fx {} outside [{lo}, {hi}]",
        shared.fx_px
    );
    println!(
        "max centre error {:.2} mm, max |focal error| {:.3} %",
        max_of(&errs, |e| e.centre_mm),
        max_of(&errs, |e| e.fx_pct)
    );
}

/// Step I, then each camera's own intrinsics released jointly with all poses and
/// placements: every camera sees the board at 3–4 placements, which fixes them.
#[test]
fn per_camera_intrinsics_recover_the_true_cameras() {
    let f = fixture();
    let c = &f.per_camera;
    let errs = report("step I, then per-camera intrinsics", &f.scene, c);
    assert_eq!(c.stage, CalibrationStage::PerCameraIntrinsics);
    assert!(c.solver.iter().all(|r| r.converged), "{:?}", c.solver);
    assert!(c.rms_px < 0.015, "RMS {:.4} px", c.rms_px);
    for (cam, e) in &errs {
        let id = cam.camera;
        assert!(cam.own_intrinsics, "camera {id} saw ≥ 2 placements");
        // Detection noise: 0.005 px at θ = 0, 0.02 px at θ = 75° (calibration::detect).
        assert!(cam.rms_px < 0.025, "camera {id}: RMS {:.4} px", cam.rms_px);
        assert!(e.centre_mm < 1.5, "camera {id}: centre {:.3} mm", e.centre_mm);
        assert!(e.fx_pct.abs() < 0.2 && e.fy_pct.abs() < 0.2, "camera {id}: {e:?}");
        // A principal point offset of Δc px trades against a rotation of Δc/f (f = 3520 px):
        // 1 px ≈ 0.016°. The grazing cameras (θ = 75°) see the board foreshortened along
        // image y and fix cy, hence the rotation, least well.
        assert!(e.cx_px.abs() < 3.0 && e.cy_px.abs() < 8.0, "camera {id}: {e:?}");
        assert!(
            e.rotation_deg < 0.12,
            "camera {id}: rotation {:.4}°",
            e.rotation_deg
        );
        assert!(e.k1.abs() < 0.01, "camera {id}: k1 off by {:.4}", e.k1);
        // What the measurement uses: where each pixel looks on the sample.
        assert!(
            e.sample_mm < 0.05,
            "camera {id}: sample point {:.3} mm",
            e.sample_mm
        );
    }
    let well_determined = errs.iter().filter(|(_, e)| e.rotation_deg < 0.05).count();
    assert!(
        well_determined >= 10,
        "{well_determined} of 13 cameras within 0.05°"
    );
}

/// Step II at the zoom level: the poses held, each camera's intrinsics refitted from
/// frames taken at the target zoom, starting from step I's × the nominal zoom factor.
#[test]
fn step_two_refits_each_camera_at_the_zoom_level() {
    let f = fixture();
    for (what, one) in [("per-camera step I", &f.per_camera), ("shared step I", &f.shared)] {
        let two = refine_intrinsics(
            one,
            &f.zoomed_observations,
            &f.target,
            &Zoom::Uniform(ZOOM),
            &SolverOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{what}: {e}"));
        let errs = report(&format!("step II after {what}"), &f.zoomed, &two);
        let solver = two.solver[0];
        let start_rms = (solver.initial_cost_px2 / two.point_count as f64).sqrt();
        println!(
            "  RMS {start_rms:.3} px with step I × zoom, {:.4} px after step II",
            two.rms_px
        );
        assert_eq!(two.stage, CalibrationStage::FixedExtrinsics);
        assert!(solver.converged);
        assert!(
            start_rms > 0.5,
            "the nominal zoom factor leaves {start_rms:.3} px"
        );
        assert!(two.rms_px < 0.04, "{what}: RMS {:.4} px", two.rms_px);
        for (cam, e) in &errs {
            let id = cam.camera;
            let one_cam = one.camera(id).expect("calibrated in step I");
            assert_eq!(cam.pose, one_cam.pose, "step II holds the poses");
            assert!(cam.rms_px < 0.05, "{what}: camera {id}: RMS {:.4} px", cam.rms_px);
            if one.stage == CalibrationStage::PerCameraIntrinsics {
                assert!(e.fx_pct.abs() < 0.2, "{what}: camera {id}: {e:?}");
                assert!(e.k1.abs() < 0.012, "{what}: camera {id}: {e:?}");
                assert!(e.sample_mm < 0.05, "{what}: camera {id}: {e:?}");
            } else {
                // Held poses carry step I's axial errors; the focal length compensates
                // them (f/d is what the frames fix), so its error stays as in step I.
                let step_one = errors(one_cam, &truth_model(&f.scene, id), f.scene.rig.sample.size_m);
                assert!(
                    (e.fx_pct - step_one.fx_pct).abs() < 0.15,
                    "{what}: camera {id}: focal error {:.3} % after step II, {:.3} % in step I",
                    e.fx_pct,
                    step_one.fx_pct
                );
            }
        }
    }
}

/// Step II on the frames of step I (zoom 1): with the shared step I it lowers each
/// camera's residuals, but cannot undo the pose errors the shared intrinsics caused.
#[test]
fn step_two_at_zoom_one_lowers_the_shared_residuals() {
    let f = fixture();
    let two = refine_intrinsics(
        &f.shared,
        &f.observations,
        &f.target,
        &Zoom::Uniform(1.0),
        &SolverOptions::default(),
    )
    .expect("step II");
    report("step II at zoom 1 after shared step I", &f.scene, &two);
    assert!(
        two.rms_px < f.shared.rms_px,
        "{} vs {}",
        two.rms_px,
        f.shared.rms_px
    );
    for cam in &two.cameras {
        let one = f.shared.camera(cam.camera).expect("in step I");
        assert!(cam.rms_px <= one.rms_px + 1e-9, "camera {}", cam.camera);
    }
}

// ---------------------------------------------------------------------------------------
// The 151-camera dome: synthetic detections, the sparse solve's size and time.

/// True LED projections of every camera and placement, plus Gaussian noise of σ px; views
/// with fewer than 40 LEDs in the frame are left out.
fn synthetic_observations(
    boards: &[Pose],
    truth: &SimTruth,
    target: &LedTarget,
    sigma_px: f64,
    seed: u64,
) -> Vec<CameraObservations> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma_px).expect("σ > 0");
    truth
        .cameras
        .iter()
        .map(|cam| {
            let model = cam.camera_model(Some(VGA));
            let views = boards
                .iter()
                .enumerate()
                .filter_map(|(j, pose)| {
                    let leds: Vec<LedPoint> = led_projections(target, pose, &model)
                        .into_iter()
                        .map(|(row, col, px)| LedPoint {
                            row,
                            col,
                            pixel: px
                                + nalgebra::Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng)),
                        })
                        .collect();
                    (leds.len() >= 40 && view_angle_deg(pose, &model) < 78.0)
                        .then_some(BoardView { placement: j, leds })
                })
                .collect();
            CameraObservations {
                camera: cam.id,
                resolution: VGA,
                views,
            }
        })
        .collect()
}

/// The angle between the board's normal and the direction to the camera, degrees.
fn view_angle_deg(board: &Pose, camera: &CameraModel) -> f64 {
    let normal = board.rotation * Vector3::z();
    let to_camera = (camera.pose.center - board.center).normalize();
    normal.dot(&to_camera).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Detection noise of the synthetic Bonn observations, px per coordinate: ‖e‖ has an RMS
/// of 0.014 px, as detection has at 640×480 (0.005 px at θ = 0°, 0.023 px at 75°).
const BONN_NOISE_PX: f64 = 0.01;

struct BonnFixture {
    rig: Rig,
    truth: SimTruth,
    observations: Vec<CameraObservations>,
    calibration: GeometricCalibration,
    seconds: f64,
}

/// The Bonn dome's 151 cameras calibrated (step I, then per-camera intrinsics) from
/// synthetic detections of the 7 suggested placements.
fn bonn_fixture() -> &'static BonnFixture {
    static FIXTURE: OnceLock<BonnFixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let bonn = rig("bonn-dome-151");
        let paint = Paint::preset("silver-metallic").expect("a preset");
        let truth = SimTruth::generate(&bonn, &paint, 7);
        let t = target();
        let observations = synthetic_observations(&all_placements(), &truth, &t, BONN_NOISE_PX, 9);
        let options = CalibrationOptions {
            per_camera_intrinsics: true,
            ..CalibrationOptions::default()
        };
        let start = Instant::now();
        let calibration = calibrate(&observations, &t, &bonn, &options).expect("the Bonn dome calibrates");
        let seconds = start.elapsed().as_secs_f64();
        BonnFixture {
            rig: bonn,
            truth,
            observations,
            calibration,
            seconds,
        }
    })
}

/// The 151-camera dome: steps I and the per-camera release solve in seconds (the normal
/// equations grow linearly with the cameras; a dense Jacobian would have ~130 000 rows ×
/// ~1 700 columns) and recover every camera as well as its uncertainty says.
#[test]
fn the_solve_scales_to_the_151_camera_dome() {
    let f = bonn_fixture();
    let c = &f.calibration;
    let leds: usize = f
        .observations
        .iter()
        .flat_map(|o| &o.views)
        .map(|v| v.leds.len())
        .sum();
    println!(
        "151 cameras, {leds} LEDs: step I + per-camera in {:.2} s; solver {:?}; RMS {:.4} px",
        f.seconds, c.solver, c.rms_px
    );
    assert_eq!(c.cameras.len(), 151);
    assert!(c.solver.iter().all(|r| r.converged), "{:?}", c.solver);
    // RMS of ‖e‖ ≈ σ·√2·√(1 − unknowns/residuals).
    let expected = BONN_NOISE_PX * 2f64.sqrt();
    assert!(
        (0.95 * expected..1.02 * expected).contains(&c.rms_px),
        "RMS {:.4} px",
        c.rms_px
    );
    let (mut within_1mm, mut worst) = (0, (0.0_f64, 0.0_f64, 0.0_f64));
    let (mut worst_image_px, mut worst_omega_o_deg) = (0.0_f64, 0.0_f64);
    for cam in &c.cameras {
        let id = cam.camera;
        let e = errors(
            cam,
            &f.truth.cameras[usize::from(id)].camera_model(Some(VGA)),
            f.rig.sample.size_m,
        );
        let u = cam.uncertainty.expect("determined");
        let views = f.observations[usize::from(id)].views.len();
        worst = (
            worst.0.max(e.centre_mm),
            worst.1.max(e.fx_pct.abs()),
            worst.2.max(e.sample_mm),
        );
        within_1mm += usize::from(e.centre_mm < 1.0);
        if e.centre_mm > 1.0 {
            println!(
                "  camera {id} ({views} views): centre {:.2} mm (σ {:.2}), fx {:+.3} % (σ {:.3} %), rot {:.3}° (σ {:.3}), cy {:+.1} px (σ {:.1}), sample {:.4} mm",
                e.centre_mm,
                u.center_m * 1e3,
                e.fx_pct,
                u.fx_px / cam.intrinsics.fx_px * 100.0,
                e.rotation_deg,
                u.rotation_deg,
                e.cy_px,
                u.cy_px,
                e.sample_mm
            );
        }
        assert!(cam.own_intrinsics, "camera {id}: {views} views");
        assert!(
            e.centre_mm < (4.0 * u.center_m * 1e3).max(1.0),
            "camera {id}: {e:?} {u:?}"
        );
        let fx_sigma_pct = u.fx_px / cam.intrinsics.fx_px * 100.0;
        assert!(
            e.fx_pct.abs() < (4.0 * fx_sigma_pct).max(0.1),
            "camera {id}: {e:?} {u:?}"
        );
        assert!(e.sample_mm < 0.02, "camera {id}: {e:?}");
        // What the fit uses: per-pixel positions and outgoing directions.
        worst_image_px = worst_image_px.max(e.image_px);
        worst_omega_o_deg = worst_omega_o_deg.max(e.omega_o_deg);
        assert!(e.image_px <= 0.2, "camera {id}: held-out image error {e:?}");
        assert!(e.omega_o_deg <= 0.02, "camera {id}: ω_o error {e:?}");
    }
    println!(
        "held-out 21×21 sample points: worst image position {worst_image_px:.4} px, worst ω_o {worst_omega_o_deg:.5}°"
    );
    println!(
        "{within_1mm} of 151 cameras within 1 mm; worst centre {:.3} mm, focal {:.3} %, sample point {:.4} mm",
        worst.0, worst.1, worst.2
    );
    // With the seven suggested placements every grazing camera sees the board in three or
    // more views (with four, six of them saw two and missed 1 mm by up to 0.9 mm).
    assert_eq!(within_1mm, 151, "{within_1mm} cameras within 1 mm");
    assert!(worst.1 < 0.2, "focal length {:.3} %", worst.1);
    // Generous: 2 shared cores; measured ≈ 2 s.
    assert!(f.seconds < 120.0, "{:.1} s", f.seconds);
}

// ---------------------------------------------------------------------------------------
// Refused observations name the camera (and placement).

fn small_observations() -> (Rig, LedTarget, Vec<CameraObservations>) {
    let mini = rig("mini-dome");
    let paint = Paint::preset("silver-metallic").expect("a preset");
    let truth = SimTruth::generate(&mini, &paint, 5);
    let t = target();
    let obs = synthetic_observations(&placements(), &truth, &t, 0.01, 3);
    (mini, t, obs)
}

#[test]
fn bad_observations_are_refused_naming_the_camera() {
    let (mini, t, obs) = small_observations();
    let options = CalibrationOptions::default();
    let run = |obs: &[CameraObservations]| calibrate(obs, &t, &mini, &options);
    assert!(run(&obs).is_ok());
    let expect = |obs: Vec<CameraObservations>, check: &dyn Fn(&CalibrationError) -> bool, what: &str| {
        let e = run(&obs).expect_err(what);
        println!("{what}: {e}");
        assert!(check(&e), "{what}: {e:?}");
    };
    expect(
        Vec::new(),
        &|e| matches!(e, CalibrationError::NoObservations),
        "empty",
    );

    let mut twice = obs.clone();
    twice.push(obs[4].clone());
    expect(
        twice,
        &|e| matches!(e, CalibrationError::DuplicateCamera { camera: 4 }),
        "duplicate camera",
    );

    let mut unknown = obs.clone();
    unknown[2].camera = 99;
    expect(
        unknown,
        &|e| {
            matches!(e, CalibrationError::UnknownCamera { camera: 99, .. })
                && e.to_string().contains("mini-dome")
        },
        "unknown camera",
    );

    let mut outside = obs.clone();
    outside[3].views[1].leds[0].row = 11;
    expect(
        outside,
        &|e| {
            matches!(
                e,
                CalibrationError::LedOutsideBoard {
                    camera: 3,
                    row: 11,
                    ..
                }
            )
        },
        "LED outside the board",
    );

    let mut few = obs.clone();
    few[5].views[0].leds.truncate(5);
    expect(
        few,
        &|e| {
            matches!(
                e,
                CalibrationError::TooFewLeds {
                    camera: 5,
                    placement: 0,
                    found: 5,
                    ..
                }
            )
        },
        "too few LEDs",
    );

    let mut mixed = obs.clone();
    mixed[6].resolution = (320, 240);
    expect(
        mixed,
        &|e| matches!(e, CalibrationError::MixedResolutions { camera: 6, .. }),
        "mixed resolutions",
    );

    // Placement 1 dropped everywhere: placement 2 and 3 remain, 1 is a gap.
    let mut gap = obs.clone();
    for o in &mut gap {
        o.views.retain(|v| v.placement != 1);
    }
    expect(
        gap,
        &|e| matches!(e, CalibrationError::PlacementNotObserved { placement: 1, .. }),
        "unobserved placement",
    );

    // Camera 7 sees only a placement nobody else sees.
    let mut island = obs.clone();
    island[7].views.retain(|v| v.placement == 0);
    island[7].views[0].placement = 4;
    expect(
        island,
        &|e| matches!(e, CalibrationError::Disconnected { cameras } if cameras == &[7]),
        "disconnected",
    );

    // Cameras 1 and 3 swapped (e.g. two USB serials exchanged in the rig file).
    let mut swapped = obs.clone();
    swapped[1].camera = 3;
    swapped[3].camera = 1;
    expect(
        swapped,
        &|e| matches!(e, CalibrationError::FarFromNominal { camera: 1 | 3, .. }),
        "swapped cameras",
    );
}

#[test]
fn step_two_refuses_unknown_cameras_and_bad_zoom() {
    let (mini, t, obs) = small_observations();
    let one = calibrate(&obs[..12], &t, &mini, &CalibrationOptions::default()).expect("step I");
    let opts = SolverOptions::default();
    let e = refine_intrinsics(&one, &obs, &t, &Zoom::Uniform(1.0), &opts).expect_err("camera 12 is new");
    assert!(
        matches!(e, CalibrationError::NotInStepOne { camera: 12 }),
        "{e:?}"
    );
    let e = refine_intrinsics(&one, &obs[..12], &t, &Zoom::Uniform(0.0), &opts).expect_err("zoom 0");
    assert!(
        matches!(e, CalibrationError::InvalidZoom { camera: 0, .. }),
        "{e:?}"
    );
    let partial = Zoom::PerCamera((0..11).map(|c| (c, 1.0)).collect());
    let e = refine_intrinsics(&one, &obs[..12], &t, &partial, &opts).expect_err("camera 11 has no zoom");
    assert!(
        matches!(
            e,
            CalibrationError::InvalidZoom {
                camera: 11,
                zoom: None
            }
        ),
        "{e:?}"
    );
    // Placement 3 seen again under a new index, 4: step II estimates it from the held
    // cameras, where step I put placement 3.
    let renamed: Vec<CameraObservations> = obs[..12]
        .iter()
        .map(|o| CameraObservations {
            views: o
                .views
                .iter()
                .filter(|v| v.placement == 0 || v.placement == 3)
                .map(|v| BoardView {
                    placement: if v.placement == 3 { 4 } else { 0 },
                    leds: v.leds.clone(),
                })
                .collect(),
            ..o.clone()
        })
        .collect();
    let two = refine_intrinsics(&one, &renamed, &t, &Zoom::Uniform(1.0), &opts).expect("a new placement");
    assert_eq!(two.placements.len(), 5);
    let (new, old) = (&two.placements[4], &one.placements[3]);
    let (d_mm, a_deg) = (
        (new.center - old.center).norm() * 1000.0,
        new.rotation.angle_to(&old.rotation).to_degrees(),
    );
    println!("placement 4 in step II vs placement 3 in step I: {d_mm:.4} mm, {a_deg:.5}°");
    assert!(d_mm < 0.2 && a_deg < 0.01, "{d_mm} mm {a_deg}°");
    // A gap among the new placements is refused.
    let mut gap = renamed.clone();
    gap[0].views[0].placement = 6;
    let e = refine_intrinsics(&one, &gap, &t, &Zoom::Uniform(1.0), &opts).expect_err("placement 5 unseen");
    assert!(
        matches!(e, CalibrationError::PlacementNotObserved { placement: 5, .. }),
        "{e:?}"
    );
}

// ---------------------------------------------------------------------------------------
// The calibration file.

fn calibration_file() -> CalibrationFile {
    let (mini, t, obs) = small_observations();
    let c = calibrate(&obs, &t, &mini, &CalibrationOptions::default()).expect("step I");
    CalibrationFile::from_calibration(&c, &mini.name, &t.name)
}

#[test]
fn calibration_file_round_trips_exactly() {
    let file = calibration_file();
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("calibration.toml");
    file.save(&path).expect("saved");
    let back = CalibrationFile::load(&path).expect("loads");
    assert_eq!(back, file);
    assert!(back.problems_against_rig(&rig("mini-dome")).is_empty());
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("listable")
        .map(|e| e.expect("an entry").file_name())
        .collect();
    assert_eq!(names, ["calibration.toml"], "no temporary file left");
    // The stored models are the calibrated ones, at any readout.
    let record = back.camera(4).expect("camera 4");
    let model = record.camera_model(Some((4000, 3000)));
    assert_eq!(model.width_px, 4000);
    assert!((model.intrinsics.fx_px / record.intrinsics.fx_px - 6.25).abs() < 1e-12);
    println!("{}", &file.to_toml()[..900]);
}

/// The 1-based line of the first line containing `needle` at or after line `from`.
fn line_of(text: &str, needle: &str, from: usize) -> usize {
    text.lines()
        .enumerate()
        .skip(from.saturating_sub(1))
        .find(|(_, l)| l.contains(needle))
        .map(|(i, _)| i + 1)
        .unwrap_or_else(|| panic!("{needle:?} not in the file"))
}

/// The 1-based line of camera `id`'s `[[cameras]]` header (cameras are stored in id order).
fn camera_block(text: &str, id: u16) -> usize {
    let mut line = 0;
    for _ in 0..=id {
        line = line_of(text, "[[cameras]]", line + 1);
    }
    line
}

/// `text` with its 1-based line `line` replaced by `f(line)`.
fn edit_line(text: &str, line: usize, f: impl Fn(&str) -> String) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| if i + 1 == line { f(l) } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n")
}

/// `line` with the value after `key = ` (up to the next `,`, ` }` or the end) replaced.
fn set_value(line: &str, key: &str, value: &str) -> String {
    let start = line
        .find(&format!("{key} = "))
        .unwrap_or_else(|| panic!("{key} not in {line:?}"))
        + key.len()
        + 3;
    let end = line[start..].find([',', '}']).map_or(line.len(), |e| start + e);
    format!(
        "{}{}{}",
        &line[..start],
        value,
        &line[end..].trim_start_matches(|c| c != ',' && c != '}')
    )
}

#[test]
fn broken_calibration_files_name_file_line_and_camera() {
    let text = calibration_file().to_toml();
    let path = Path::new("/calib/dome.toml");
    let check = |broken: String, camera: Option<u16>, line: usize, what: &str| {
        let e = CalibrationFile::from_toml(&broken, path).expect_err(what);
        let msg = e.to_string();
        println!("{what}: {msg}");
        assert!(msg.contains(&format!("/calib/dome.toml:{line}")), "{what}: {msg}");
        if let Some(c) = camera {
            assert!(msg.contains(&format!("camera {c}")), "{what}: {msg}");
        }
        match &e {
            CalibrationFileError::Invalid { problems, .. } => assert!(
                problems
                    .iter()
                    .any(|p| p.camera == camera && p.line == Some(line)),
                "{what}: {problems:?}"
            ),
            CalibrationFileError::Parse {
                camera: c, line: l, ..
            } => assert_eq!((*c, *l), (camera, line), "{what}"),
            other => panic!("{what}: {other:?}"),
        }
    };

    check(
        edit_line(&text, 2, |_| "format_version = 2".into()),
        None,
        2,
        "future format version",
    );

    let rotation3 = line_of(&text, "rotation = ", camera_block(&text, 3));
    let squashed = |_: &str| "rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.9]]".to_string();
    check(
        edit_line(&text, rotation3, squashed),
        Some(3),
        rotation3,
        "non-orthonormal rotation",
    );

    let intrinsics5 = line_of(&text, "intrinsics = ", camera_block(&text, 5));
    check(
        edit_line(&text, intrinsics5, |l| set_value(l, "fx_px", "\"wide\"")),
        Some(5),
        intrinsics5,
        "a string for a focal length",
    );

    let intrinsics10 = line_of(&text, "intrinsics = ", camera_block(&text, 10));
    check(
        edit_line(&text, intrinsics10, |l| set_value(l, "cx_px", "9000.0")),
        Some(10),
        intrinsics10,
        "principal point outside the image",
    );

    let rms2 = line_of(&text, "rms_px = ", camera_block(&text, 2));
    check(
        edit_line(&text, rms2, |l| format!("colour = 1\n{l}")),
        Some(2),
        rms2,
        "unknown field",
    );

    let centre7 = line_of(&text, "center_m = ", camera_block(&text, 7));
    check(
        edit_line(&text, centre7, |_| "center_m = [0.1, 0.0, -0.9]".into()),
        Some(7),
        centre7,
        "camera below the sample",
    );

    // Entry 8 renamed 9: the second camera 9 (entry 9) is the duplicate.
    let id8 = camera_block(&text, 8) + 1;
    let id9 = camera_block(&text, 9) + 1;
    check(
        edit_line(&text, id8, |_| "id = 9".into()),
        Some(9),
        id9,
        "duplicate id",
    );

    let intrinsics6 = line_of(&text, "intrinsics = ", camera_block(&text, 6));
    check(
        edit_line(&text, intrinsics6, |l| set_value(l, "fx_px", "nan")),
        Some(6),
        intrinsics6,
        "a NaN focal length",
    );

    let resolution4 = line_of(&text, "resolution_px = ", camera_block(&text, 4));
    let huge = |_: &str| "resolution_px = [4000000000, 4000000000]".to_string();
    let e = CalibrationFile::from_toml(&edit_line(&text, resolution4, huge), path).expect_err("huge");
    assert!(
        e.to_string().contains(&format!(
            "/calib/dome.toml:{resolution4}: cameras[4].resolution_px: camera 4: resolution 4000000000×4000000000 exceeds the limit of 16384 px per side"
        )),
        "{e}"
    );

    let missing = CalibrationFile::load(Path::new("/nonexistent/calibration.toml")).expect_err("no file");
    assert!(
        missing.to_string().contains("/nonexistent/calibration.toml"),
        "{missing}"
    );

    // Against another rig: its name and the cameras it lacks.
    let mut bonn = rig("bonn-dome-151");
    bonn.cameras.truncate(12);
    let problems = calibration_file().problems_against_rig(&bonn);
    assert!(problems.iter().any(|p| p.field == "rig"), "{problems:?}");
    assert!(
        problems
            .iter()
            .any(|p| p.camera == Some(12) && p.field == "cameras[12].id"),
        "{problems:?}"
    );
}

// ---------------------------------------------------------------------------------------
// The flash-highlight check (§5.1.1, Fig. 7).

/// For each of `viewers`, the flash whose mirror point (by the calibration) is nearest the
/// sample centre, at least `margin_m` inside its edge, and a specular frame of the pair
/// (silver metallic, 30 % flake coverage, darkest loop). The highlight must lie within
/// `threshold_px` of the mirror position predicted from the calibrated camera and flash
/// positions, and a 0.3° error in the viewer's pose must fail the check. Returns the
/// number of pairs checked.
fn check_mirror_pairs(
    scene: &SimScene,
    cal: &GeometricCalibration,
    viewers: &[u16],
    margin_m: f64,
    threshold_px: f64,
) -> usize {
    let rig = &scene.rig;
    let resolution = scene.config.resolution;
    let flash_at = |cam: &CameraCalibration| {
        flash_position(&cam.pose, rig.cameras[usize::from(cam.camera)].flash.offset_m)
    };
    let half = rig.sample.size_m / 2.0 - margin_m;
    let params = HighlightParams::default();
    let darkest = &rig.loops[0];
    let mut checked = 0;
    for viewer in viewers.iter().filter_map(|&id| cal.camera(id)) {
        let model = viewer.camera_model(Some(resolution));
        let best = cal
            .cameras
            .iter()
            .filter_map(|fl| {
                let m = paintdome::geometry::mirror_point(&flash_at(fl), &model.pose.center)?;
                (m.x.abs() < half && m.y.abs() < half).then_some((m.x.hypot(m.y), fl))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let Some((_, flash)) = best else { continue };
        let frame: RgbImage = scene
            .frame(
                viewer.camera,
                flash.camera,
                darkest.flash_quantity,
                &ExposureSetting::from_loop(darkest),
            )
            .expect("a sim frame");
        let check =
            check_highlight(&frame, &model, &flash_at(flash), &params, threshold_px).expect("a mirror point");
        let found = check.found.expect("a highlight");
        let true_flash = &scene.truth.cameras[usize::from(flash.camera)];
        let truth_px = predicted_highlight(
            &truth_model(scene, viewer.camera),
            &flash_position(&true_flash.pose(), true_flash.flash_offset_m),
        )
        .expect("a true mirror point");
        let theta = rig.cameras[usize::from(viewer.camera)].theta_phi_deg().0;
        println!(
            "camera {:3} (θ {theta:4.1}°) flash {:3}: highlight {:.2?} ({} px, {} sparkles skipped{}), \
             predicted {:.2?}, from the true geometry {:.2?}: error {:.3} px",
            viewer.camera,
            flash.camera,
            found.centre,
            found.area_px,
            found.sparkles_skipped,
            if found.saturated { ", saturated" } else { "" },
            check.predicted,
            truth_px,
            check.error_px.unwrap_or(f64::NAN)
        );
        assert!(
            check.accurate,
            "camera {} flash {}: {check:?}",
            viewer.camera, flash.camera
        );
        let mut wrong = model;
        wrong.pose.rotation *= Rotation3::from_axis_angle(&Vector3::x_axis(), 0.3f64.to_radians());
        let bad =
            check_highlight(&frame, &wrong, &flash_at(flash), &params, threshold_px).expect("a mirror point");
        assert!(
            !bad.accurate,
            "camera {}: a 0.3° error passes: {bad:?}",
            viewer.camera
        );
        checked += 1;
    }
    checked
}

/// Resolution of the specular frames: the calibration (at 640×480) is rescaled to it.
const SPECULAR: (u32, u32) = (256, 192);

/// Accepted distance of the highlight from its predicted position at 256×192. The found
/// highlight lies within 0.03 px of the mirror point of the true geometry; the prediction
/// uses the calibrated cameras and the rig's nominal flash offsets, which the simulator
/// perturbs by up to 1 mm per axis (~0.7 px here). A 0.3° pose error moves it ~7 px.
const HIGHLIGHT_PX: f64 = 1.5;

fn specular_scene(rig: Rig, seed: u64) -> SimScene {
    let paint = Paint::preset("silver-metallic").expect("a preset");
    SimScene::new(
        rig,
        &paint,
        SimConfig {
            seed,
            resolution: SPECULAR,
            ..SimConfig::default()
        },
    )
}

/// The mini dome calibrated from its rendered LED frames: the camera pairs whose mirror
/// point falls on the sample (the θ = 23.5° ring with the opposite flashes, and the
/// nadir camera with its own flash) pass the highlight check.
#[test]
fn highlights_confirm_the_mini_dome_calibration() {
    let f = fixture();
    let scene = specular_scene(rig("mini-dome"), 41);
    let checked = check_mirror_pairs(
        &scene,
        &f.per_camera,
        &(0..13).collect::<Vec<_>>(),
        0.004,
        HIGHLIGHT_PX,
    );
    assert!(
        checked >= 8,
        "only {checked} cameras have a flash mirrored on the sample"
    );
}

/// The Bonn dome calibrated from synthetic detections: every 8th camera, from nadir to
/// θ = 75°, with the flash mirrored nearest the sample centre.
#[test]
fn highlights_confirm_the_bonn_dome_calibration() {
    let f = bonn_fixture();
    let scene = specular_scene(f.rig.clone(), 7);
    assert_eq!(scene.truth, f.truth, "one seed, one truth");
    let viewers: Vec<u16> = (0..151).step_by(8).collect();
    let checked = check_mirror_pairs(&scene, &f.calibration, &viewers, 0.006, HIGHLIGHT_PX);
    // From θ ≈ 67° on, no flash mirrors onto the sample.
    assert!(
        checked >= 10,
        "only {checked} of {} cameras checked",
        viewers.len()
    );
}

/// Flake glints brighter than the highlight: without the area threshold the search takes
/// one for the highlight; with it, it skips them and reaches the gloss highlight.
#[test]
fn the_area_threshold_rejects_flake_sparkles() {
    let mini = rig("mini-dome");
    let paint = Paint::preset("silver-metallic").expect("a preset");
    let scene = SimScene::new(
        mini.clone(),
        &paint,
        SimConfig {
            seed: 43,
            resolution: SPECULAR,
            ..SimConfig::default()
        },
    );
    let darkest = &mini.loops[0];
    // Camera 1 (θ = 23.5°, φ = 0°) lit by the opposite camera 3's flash.
    let mut frame = scene
        .frame(1, 3, darkest.flash_quantity, &ExposureSetting::from_loop(darkest))
        .expect("a sim frame");
    let truth = truth_model(&scene, 1);
    let flash = flash_position(
        &scene.truth.cameras[3].pose(),
        scene.truth.cameras[3].flash_offset_m,
    );
    let predicted: Point2<f64> = predicted_highlight(&truth, &flash).expect("mirrored on the sample");
    let clean = find_highlight(&frame, &HighlightParams::default()).expect("a highlight");
    println!("highlight {clean:?}, predicted {predicted:.2?}");
    assert!((clean.centre - predicted).norm() < 1.0, "{clean:?}");
    // Three saturated glints of 1–2 px on the sample, away from the highlight.
    let sample_px = |x: f64, y: f64| truth.project(&Point3::new(x, y, 0.0)).expect("in view");
    for (k, (x, y)) in [(-0.02, -0.02), (0.02, 0.015), (-0.015, 0.02)]
        .into_iter()
        .enumerate()
    {
        let p = sample_px(x, y);
        let (u, v) = (p.x.round() as u32, p.y.round() as u32);
        for du in 0..=(k as u32 % 2) {
            frame.put_pixel(u + du, v, image::Rgb([255, 255, 255]));
        }
    }
    let with = find_highlight(&frame, &HighlightParams::default()).expect("a highlight");
    println!("with glints: {with:?}");
    assert!(with.sparkles_skipped >= 3, "{with:?}");
    assert!(
        (with.centre - clean.centre).norm() < 1e-9,
        "{with:?} vs {clean:?}"
    );
    let any = HighlightParams {
        min_area_px: 1,
        ..HighlightParams::default()
    };
    let first = find_highlight(&frame, &any).expect("a bright region");
    assert!(
        first.area_px <= 2 && (first.centre - predicted).norm() > 10.0,
        "{first:?}"
    );
}
