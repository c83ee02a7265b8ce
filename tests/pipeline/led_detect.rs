//! LED detection and numbering on simulated frames of the calibration board: every camera
//! of the mini dome, the board in the sample plane, a perturbed sensor with noise.

use std::collections::BTreeMap;

use image::RgbImage;
use nalgebra::{Point2, Point3, Rotation3, Vector3};
use paintdome::calibration::detect::{
    CentreMethod, DetectError, DetectParams, LedDetections, RejectReason, detect_leds,
};
use paintdome::dome::sim::image::LinearImage;
use paintdome::dome::sim::led::{led_projections, render_led_board};
use paintdome::dome::sim::sensor::SensorTruth;
use paintdome::geometry::{CameraModel, Pose};
use paintdome::rig::target::LedTarget;
use paintdome::rig::{CameraSpec, Rig};

use crate::support::{identity, mini_dome, repo, target, tilted};

const VGA: (u32, u32) = (640, 480);
const SMALL: (u32, u32) = (256, 192);
/// ISO of the dark frames.
const ISO: u16 = 50;
/// Linear image scale: a fully covered pixel of a full-brightness LED reaches half of full
/// scale (the board's radiance 1 would reach full scale).
const EXPOSURE: f32 = 0.5;
/// Seed of the simulated sensors.
const SENSOR_SEED: u64 = 2008;
/// Largest distance between a numbered LED and the true projection of that LED, px.
const NUMBERING_TOLERANCE_PX: f64 = 0.5;

/// The board turned by `quarters` × 90° (plus 4°) about its normal and moved by millimetres.
fn quarter_turn(quarters: u32) -> Pose {
    let angle = f64::from(quarters) * 90.0 + 4.0;
    Pose {
        rotation: Rotation3::from_axis_angle(&Vector3::z_axis(), angle.to_radians()),
        center: Point3::new(-0.003, 0.002, 0.0),
    }
}

/// θ of a camera, rounded to the ring it belongs to, degrees.
fn ring(cam: &CameraSpec) -> u32 {
    cam.theta_phi_deg().0.round() as u32
}

/// One simulated frame and what it shows.
struct Shot {
    frame: RgbImage,
    camera: CameraModel,
    /// (row, col, true projection) of every LED whose centre is inside the frame.
    truth: Vec<(usize, usize, Point2<f64>)>,
}

/// Something bright that is not an LED, added to the radiance image before exposure.
#[derive(Clone, Copy, Debug)]
enum Stray {
    /// A line from `from` to `to`, `width_px` wide.
    Streak {
        from: Point2<f64>,
        to: Point2<f64>,
        width_px: f64,
        radiance: f32,
    },
    /// One pixel.
    HotPixel { at: (u32, u32), radiance: f32 },
    /// A disk.
    Disk {
        centre: Point2<f64>,
        radius_px: f64,
        radiance: f32,
    },
}

/// Adds `stray` to `image`, box-filtered by 8×8 supersampling.
fn add_stray(image: &mut LinearImage, stray: &Stray) {
    let (w, h) = (image.width, image.height);
    let mut paint = |inside: &dyn Fn(Point2<f64>) -> bool, radiance: f32| {
        for y in 0..h {
            for x in 0..w {
                let mut covered = 0;
                for j in 0..8 {
                    for i in 0..8 {
                        let p = Point2::new(
                            f64::from(x) - 0.5 + (f64::from(i) + 0.5) / 8.0,
                            f64::from(y) - 0.5 + (f64::from(j) + 0.5) / 8.0,
                        );
                        covered += u32::from(inside(p));
                    }
                }
                if covered > 0 {
                    let px = image.get_mut(x, y);
                    for c in px.iter_mut() {
                        *c += radiance * covered as f32 / 64.0;
                    }
                }
            }
        }
    };
    match *stray {
        Stray::Streak {
            from,
            to,
            width_px,
            radiance,
        } => {
            let d = to - from;
            let inside = move |p: Point2<f64>| {
                let t = ((p - from).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
                (p - (from + d * t)).norm() <= width_px / 2.0
            };
            paint(&inside, radiance);
        }
        Stray::HotPixel { at, radiance } => {
            let px = image.get_mut(at.0, at.1);
            for c in px.iter_mut() {
                *c += radiance;
            }
        }
        Stray::Disk {
            centre,
            radius_px,
            radiance,
        } => paint(&move |p: Point2<f64>| (p - centre).norm() <= radius_px, radiance),
    }
}

/// The board at `pose` seen by `cam` at `resolution`, exposed at `exposure` through the
/// camera's perturbed sensor with noise, `strays` added.
fn shoot_with(
    t: &LedTarget,
    cam: &CameraSpec,
    resolution: (u32, u32),
    pose: &Pose,
    exposure: f32,
    strays: &[Stray],
) -> Shot {
    let camera = cam.camera_model(Some(resolution));
    let mut radiance = render_led_board(t, pose, &camera, 4);
    for px in &mut radiance.pixels {
        for c in px.iter_mut() {
            *c *= exposure;
        }
    }
    for stray in strays {
        add_stray(&mut radiance, stray);
    }
    let sensor = SensorTruth::perturbed(SENSOR_SEED, cam.id);
    let seed = u64::from(cam.id) * 1_000 + u64::from(resolution.0);
    let frame = sensor
        .expose(&radiance, ISO, seed)
        .expect("ISO50 is in the table");
    Shot {
        frame,
        camera,
        truth: led_projections(t, pose, &camera),
    }
}

fn shoot(t: &LedTarget, cam: &CameraSpec, resolution: (u32, u32), pose: &Pose) -> Shot {
    shoot_with(t, cam, resolution, pose, EXPOSURE, &[])
}

/// Per found LED: (row, col, detected − true projection).
fn errors(d: &LedDetections, shot: &Shot) -> Vec<(usize, usize, nalgebra::Vector2<f64>)> {
    d.found()
        .map(|(row, col, led)| {
            let truth = shot
                .truth
                .iter()
                .find(|&&(r, c, _)| (r, c) == (row, col))
                .unwrap_or_else(|| panic!("LED ({row}, {col}) numbered but not in the frame"))
                .2;
            (row, col, led.centre - truth)
        })
        .collect()
}

/// Asserts that every found LED is numbered as the LED whose true projection it is.
fn assert_numbered_right(d: &LedDetections, shot: &Shot, what: &str) {
    for (row, col, e) in errors(d, shot) {
        assert!(
            e.norm() < NUMBERING_TOLERANCE_PX,
            "{what}: LED ({row}, {col}) found {:.2} px from its true projection",
            e.norm()
        );
    }
}

/// Asserts that all 121 LEDs are found and numbered right.
fn assert_complete(d: &LedDetections, shot: &Shot, what: &str) {
    assert_eq!(shot.truth.len(), 121, "{what}: the whole board is in the frame");
    assert_eq!(
        d.found_count(),
        121,
        "{what}: missing {:?}, rejected {:?}",
        d.missing(),
        d.rejected
    );
    assert_numbered_right(d, shot, what);
}

/// RMS, max and mean of error vectors.
#[derive(Default)]
struct Stats {
    sum_sq: f64,
    max: f64,
    sum: nalgebra::Vector2<f64>,
    n: usize,
}

impl Stats {
    fn add(&mut self, e: nalgebra::Vector2<f64>) {
        self.sum_sq += e.norm_squared();
        self.max = self.max.max(e.norm());
        self.sum += e;
        self.n += 1;
    }

    fn rms(&self) -> f64 {
        (self.sum_sq / self.n as f64).sqrt()
    }

    fn mean(&self) -> nalgebra::Vector2<f64> {
        self.sum / self.n as f64
    }
}

fn params(centre: CentreMethod) -> DetectParams {
    DetectParams {
        centre,
        ..DetectParams::default()
    }
}

// ---------------------------------------------------------------------------------------

#[test]
fn every_led_is_found_and_numbered_from_every_camera() {
    let t = target();
    let rig = mini_dome();
    for resolution in [VGA, SMALL] {
        for cam in &rig.cameras {
            for (name, pose) in [("identity", identity()), ("tilted", tilted())] {
                let shot = shoot(&t, cam, resolution, &pose);
                let what = format!("{}×{} camera {} {name}", resolution.0, resolution.1, cam.id);
                let d = detect_leds(&shot.frame, &t, &DetectParams::default())
                    .unwrap_or_else(|e| panic!("{what}: {e}"));
                assert_complete(&d, &shot, &what);
                assert!(d.rejected.is_empty(), "{what}: {:?}", d.rejected);
                let ratio = d.mark_flux_ratio;
                // 0.35 of the flux, times the mark's projected area over the median LED's,
                // read through the nominal gamma instead of the camera's true response.
                assert!(
                    (0.25..0.45).contains(&ratio),
                    "{what}: mark flux ratio {ratio:.3}"
                );
                let elongation = d.found().map(|(_, _, l)| l.elongation).fold(0.0, f64::max);
                let areas = d.found().map(|(_, _, l)| l.area_px);
                let (min_area, max_area) = areas.fold((usize::MAX, 0), |(lo, hi), a| (lo.min(a), hi.max(a)));
                println!(
                    "{what}: 121 found, grid rms {:.3} px, mark ratio {ratio:.3}, areas {min_area}–{max_area} px, \
                     max elongation {elongation:.2}, threshold {:.4} over background {:.4}",
                    d.grid_rms_px,
                    d.threshold - d.background,
                    d.background
                );
            }
        }
    }
}

#[test]
fn numbering_follows_the_mark_through_quarter_turns() {
    let t = target();
    let rig = mini_dome();
    for cam in &rig.cameras {
        for quarters in 0..4 {
            let shot = shoot(&t, cam, VGA, &quarter_turn(quarters));
            let what = format!("camera {} turned {}°", cam.id, quarters * 90 + 4);
            let d = detect_leds(&shot.frame, &t, &DetectParams::default())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_complete(&d, &shot, &what);
            // The mark is where the board's (0, 0) is, whatever the turn.
            let mark = t.mark();
            let truth = shot
                .camera
                .project(&quarter_turn(quarters).to_world(&t.led_position(mark.row, mark.col)));
            let found = d.get(mark.row, mark.col).unwrap().centre;
            assert!((found - truth.unwrap()).norm() < NUMBERING_TOLERANCE_PX, "{what}");
        }
    }
}

#[test]
fn sub_pixel_accuracy_per_theta_ring() {
    let t = target();
    let rig = mini_dome();
    // Measured (see the printout), with a modest margin: (resolution, θ) → (RMS, max) bound.
    let bounds: BTreeMap<((u32, u32), u32), (f64, f64)> = [
        ((VGA, 0), (0.008, 0.017)),
        ((VGA, 24), (0.008, 0.025)),
        ((VGA, 45), (0.009, 0.022)),
        ((VGA, 75), (0.032, 0.065)),
        ((SMALL, 0), (0.027, 0.045)),
        ((SMALL, 24), (0.024, 0.042)),
        ((SMALL, 45), (0.033, 0.065)),
        ((SMALL, 75), (0.16, 0.36)),
    ]
    .into_iter()
    .collect();
    let poses = [identity(), tilted(), quarter_turn(1), quarter_turn(2)];
    for resolution in [VGA, SMALL] {
        let mut rings: BTreeMap<u32, Stats> = BTreeMap::new();
        for cam in &rig.cameras {
            for pose in &poses {
                let shot = shoot(&t, cam, resolution, pose);
                let d = detect_leds(&shot.frame, &t, &DetectParams::default()).unwrap();
                assert_complete(&d, &shot, &format!("camera {}", cam.id));
                let stats = rings.entry(ring(cam)).or_default();
                for (_, _, e) in errors(&d, &shot) {
                    stats.add(e);
                }
            }
        }
        for (theta, s) in &rings {
            let (rms_bound, max_bound) = bounds[&(resolution, *theta)];
            println!(
                "{}×{} θ = {theta:>2}°: {} LEDs, error RMS {:.4} px, max {:.4} px, mean ({:+.4}, {:+.4}) px",
                resolution.0,
                resolution.1,
                s.n,
                s.rms(),
                s.max,
                s.mean().x,
                s.mean().y
            );
            assert!(s.rms() < rms_bound, "θ = {theta}°: RMS {:.4} px", s.rms());
            assert!(s.max < max_bound, "θ = {theta}°: max {:.4} px", s.max);
        }
    }
}

/// The reason for [`CentreMethod::Centroid`] as the default: at 640×480 it beats the
/// pixel-integrated Gaussian fit in every θ ring, in RMS and in max. A 2 mm LED is a
/// uniform disk, not a Gaussian. Only at 256×192 and θ = 75°, where the spot is 0.7 px
/// across, has the fit the lower RMS (0.092 against 0.108 px), but still the larger max
/// (0.29 against 0.25 px).
#[test]
fn centroid_and_gaussian_fit_compared_per_theta_ring() {
    let t = target();
    let rig = mini_dome();
    assert_eq!(DetectParams::default().centre, CentreMethod::Centroid);
    for resolution in [VGA, SMALL] {
        let mut by_method: BTreeMap<(u32, &str), Stats> = BTreeMap::new();
        for cam in &rig.cameras {
            for pose in [identity(), tilted()] {
                let shot = shoot(&t, cam, resolution, &pose);
                for (name, method) in [
                    ("centroid", CentreMethod::Centroid),
                    ("gaussian", CentreMethod::GaussianFit),
                ] {
                    let d = detect_leds(&shot.frame, &t, &params(method)).unwrap();
                    assert_complete(&d, &shot, &format!("camera {} {name}", cam.id));
                    assert!(
                        d.found().all(|(_, _, l)| l.method == method),
                        "{name}: fit fell back"
                    );
                    let stats = by_method.entry((ring(cam), name)).or_default();
                    for (_, _, e) in errors(&d, &shot) {
                        stats.add(e);
                    }
                }
            }
        }
        for ((theta, name), s) in &by_method {
            println!(
                "{}×{} θ = {theta:>2}° {name:<8}: RMS {:.4} px, max {:.4} px, mean ({:+.4}, {:+.4}) px",
                resolution.0,
                resolution.1,
                s.rms(),
                s.max,
                s.mean().x,
                s.mean().y
            );
        }
        for theta in [0, 24, 45, 75] {
            let (c, g) = (&by_method[&(theta, "centroid")], &by_method[&(theta, "gaussian")]);
            let what = format!("{}×{} θ = {theta}°", resolution.0, resolution.1);
            if resolution == SMALL && theta == 75 {
                // The one exception, within 25 %; the centroid keeps the smaller max.
                assert!(
                    c.rms() < 1.25 * g.rms(),
                    "{what}: RMS {:.4} vs {:.4}",
                    c.rms(),
                    g.rms()
                );
            } else {
                assert!(c.rms() < g.rms(), "{what}: RMS {:.4} vs {:.4}", c.rms(), g.rms());
            }
            assert!(c.max < g.max, "{what}: max {:.4} vs {:.4}", c.max, g.max);
        }
    }
}

/// The image-space bounding box of the true LED projections.
fn board_box(shot: &Shot) -> (Point2<f64>, Point2<f64>) {
    shot.truth.iter().fold(
        (Point2::new(f64::MAX, f64::MAX), Point2::new(f64::MIN, f64::MIN)),
        |(lo, hi), (_, _, p)| (lo.inf(p), hi.sup(p)),
    )
}

/// The true projection of LED (row, col).
fn truth_of(shot: &Shot, row: usize, col: usize) -> Point2<f64> {
    shot.truth
        .iter()
        .find(|&&(r, c, _)| (r, c) == (row, col))
        .unwrap()
        .2
}

#[test]
fn stray_light_is_rejected_and_numbering_survives() {
    let t = target();
    let rig = mini_dome();
    for id in [0usize, 5, 9, 12] {
        let cam = &rig.cameras[id];
        for (name, pose) in [("identity", identity()), ("tilted", tilted())] {
            let clean = shoot(&t, cam, VGA, &pose);
            let (lo, hi) = board_box(&clean);
            // A glint of an LED's area, so that only its position gives it away.
            let reference = detect_leds(&clean.frame, &t, &DetectParams::default()).unwrap();
            let mut areas: Vec<usize> = reference.found().map(|(_, _, l)| l.area_px).collect();
            areas.sort_unstable();
            let glint_radius = (areas[areas.len() / 2] as f64 / std::f64::consts::PI).sqrt();
            let mid = |a: Point2<f64>, b: Point2<f64>| Point2::from((a.coords + b.coords) / 2.0);
            // Between four LEDs: as far from each as the grid allows.
            let between = |r: usize, c: usize| mid(truth_of(&clean, r, c), truth_of(&clean, r + 1, c + 1));
            let hot = between(5, 5);
            let strays = [
                // A flash reflection: a bright streak beside the board.
                Stray::Streak {
                    from: Point2::new(lo.x, hi.y + 12.0),
                    to: Point2::new(lo.x + 45.0, hi.y + 20.0),
                    width_px: 1.5,
                    radiance: 0.9,
                },
                Stray::HotPixel {
                    at: (hot.x.round() as u32, hot.y.round() as u32),
                    radiance: 1.0,
                },
                // Stray light on a large patch, beside the board.
                Stray::Disk {
                    centre: Point2::new(hi.x + 40.0, (lo.y + hi.y) / 2.0),
                    radius_px: 14.0,
                    radiance: 0.6,
                },
                // A flake-sized glint inside the grid, off the LED positions.
                Stray::Disk {
                    centre: between(2, 7),
                    radius_px: glint_radius,
                    radiance: 0.5,
                },
            ];
            let shot = shoot_with(&t, cam, VGA, &pose, EXPOSURE, &strays);
            let what = format!("camera {id} {name}");
            let d = detect_leds(&shot.frame, &t, &DetectParams::default())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_complete(&d, &shot, &what);
            let reasons: Vec<RejectReason> = d.rejected.iter().map(|r| r.reason).collect();
            println!("{what}: rejected {:?}", d.rejected);
            assert_eq!(reasons.len(), 4, "{what}: {reasons:?}");
            let has = |f: fn(&RejectReason) -> bool| reasons.iter().any(f);
            assert!(
                has(|r| matches!(r, RejectReason::Elongated { .. })),
                "{what}: streak"
            );
            assert!(
                has(|r| matches!(r, RejectReason::TooSmall { area_px: 1, .. })),
                "{what}: hot pixel"
            );
            assert!(
                has(|r| matches!(r, RejectReason::TooLarge { .. })),
                "{what}: patch"
            );
            assert!(has(|r| matches!(r, RejectReason::OffGrid)), "{what}: glint");
        }
    }
}

/// The board moved in the sample plane along the camera's image x axis until its centre
/// projects onto the frame's right (`side` = 1) or left (`side` = −1) edge.
fn half_out(cam: &CameraSpec, pose: &Pose, side: f64) -> Pose {
    let camera = cam.camera_model(Some(VGA));
    let x_axis = camera.pose.rotation * Vector3::x();
    let along = Vector3::new(x_axis.x, x_axis.y, 0.0).normalize() * side;
    let edge = if side > 0.0 { f64::from(VGA.0) - 0.5 } else { -0.5 };
    let mut moved = *pose;
    for mm in 0..300 {
        moved.center = pose.center + along * (f64::from(mm) * 0.001);
        let x = camera.project(&moved.center).unwrap().x;
        if (x - edge) * side >= 0.0 {
            break;
        }
    }
    moved
}

#[test]
fn half_board_reports_missing_leds_and_never_misnumbers() {
    let t = target();
    let rig = mini_dome();
    let mark = *t.mark();
    let mut with_mark = 0;
    let mut without_mark = 0;
    for id in [0usize, 1, 9] {
        let cam = &rig.cameras[id];
        for (name, pose) in [("identity", identity()), ("tilted", tilted())] {
            for side in [1.0, -1.0] {
                let moved = half_out(cam, &pose, side);
                let shot = shoot(&t, cam, VGA, &moved);
                let what = format!("camera {id} {name} side {side}");
                let seen = shot.truth.len();
                assert!(
                    (30..=90).contains(&seen),
                    "{what}: {seen} LED centres in the frame"
                );
                let mark_seen = shot.truth.iter().any(|&(r, c, _)| (r, c) == (mark.row, mark.col));
                match detect_leds(&shot.frame, &t, &DetectParams::default()) {
                    Ok(d) => {
                        assert!(mark_seen, "{what}: numbered without the mark in view");
                        with_mark += 1;
                        assert_numbered_right(&d, &shot, &what);
                        // Every LED wholly inside the frame is found; the rest are reported.
                        let inside = |p: &Point2<f64>| {
                            p.x > 6.0
                                && p.y > 6.0
                                && p.x < f64::from(VGA.0) - 7.0
                                && p.y < f64::from(VGA.1) - 7.0
                        };
                        for &(row, col, p) in &shot.truth {
                            if inside(&p) {
                                assert!(d.get(row, col).is_some(), "{what}: ({row}, {col}) not found");
                            }
                        }
                        let missing = d.missing();
                        assert_eq!(missing.len(), 121 - d.found_count());
                        // Missing LEDs are predicted where they truly are (in or out of view).
                        for &(row, col, predicted) in &missing {
                            let truth = shot
                                .camera
                                .project(&moved.to_world(&t.led_position(row, col)))
                                .unwrap();
                            let p = predicted.expect("the grid homography predicts every LED");
                            assert!(
                                (p - truth).norm() < 1.0,
                                "{what}: ({row}, {col}) predicted {p} for {truth}"
                            );
                        }
                        // Those predicted in view are the ones cut by the frame border.
                        for (row, col, p) in d.missing_in_view() {
                            assert!(!inside(&p), "{what}: ({row}, {col}) at {p} missing");
                        }
                        println!(
                            "{what}: {} found of {seen} centres in view, {} missing ({} predicted in view)",
                            d.found_count(),
                            missing.len(),
                            d.missing_in_view().len()
                        );
                    }
                    Err(e) => {
                        println!("{what}: {e}");
                        assert!(!mark_seen, "{what}: the mark is in view, yet {e}");
                        assert!(matches!(e, DetectError::MarkNotFound { .. }), "{what}: {e}");
                        without_mark += 1;
                    }
                }
            }
        }
    }
    // Both cases occur.
    assert!(
        with_mark >= 4 && without_mark >= 4,
        "{with_mark} with, {without_mark} without the mark"
    );
}

#[test]
fn frames_without_a_board_or_without_a_dim_mark_fail_with_clear_errors() {
    let t = target();
    let rig = mini_dome();
    let cam = &rig.cameras[5];
    // The board moved out of view: a dark frame.
    let away = Pose {
        center: Point3::new(0.5, 0.0, 0.0),
        ..identity()
    };
    let shot = shoot(&t, cam, VGA, &away);
    assert!(shot.truth.is_empty());
    let err = detect_leds(&shot.frame, &t, &DetectParams::default()).unwrap_err();
    assert!(matches!(err, DetectError::TooFewBlobs { found: 0, .. }), "{err}");
    assert!(err.to_string().starts_with("too few LED-like blobs"), "{err}");

    // A board whose mark is as bright as the others, read as the real target.
    let mut no_mark = t.clone();
    no_mark.mark.relative_emission = 0.999;
    let shot = shoot(&no_mark, cam, VGA, &tilted());
    let err = detect_leds(&shot.frame, &t, &DetectParams::default()).unwrap_err();
    assert!(
        matches!(err, DetectError::MarkNotFound { corners: 4, .. }),
        "{err}"
    );
}

#[test]
fn detection_tolerates_exposure_from_a_fifth_to_full_scale() {
    let t = target();
    let rig = mini_dome();
    for id in [0usize, 5, 9] {
        for exposure in [0.2, 1.0] {
            let shot = shoot_with(&t, &rig.cameras[id], VGA, &tilted(), exposure, &[]);
            let what = format!("camera {id} exposure {exposure}");
            let d = detect_leds(&shot.frame, &t, &DetectParams::default())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_complete(&d, &shot, &what);
            let worst = errors(&d, &shot)
                .iter()
                .map(|(_, _, e)| e.norm())
                .fold(0.0, f64::max);
            println!(
                "{what}: worst error {worst:.4} px, mark ratio {:.3}",
                d.mark_flux_ratio
            );
        }
    }
}

#[test]
fn every_camera_of_the_bonn_dome_numbers_the_board() {
    // 151 cameras at every azimuth up to θ = 75°: at grazing views and azimuths off the
    // board's axes the image of the grid is strongly sheared.
    let t = target();
    let rig = Rig::load(&repo("rigs/bonn-dome-151.toml")).expect("the committed Bonn dome is valid");
    let mut worst: BTreeMap<u32, f64> = BTreeMap::new();
    for cam in &rig.cameras {
        for (name, pose) in [("identity", identity()), ("tilted", tilted())] {
            let shot = shoot(&t, cam, VGA, &pose);
            let what = format!(
                "Bonn camera {} (θ = {:.1}°) {name}",
                cam.id,
                cam.theta_phi_deg().0
            );
            let d = detect_leds(&shot.frame, &t, &DetectParams::default())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_complete(&d, &shot, &what);
            let max = errors(&d, &shot)
                .iter()
                .map(|(_, _, e)| e.norm())
                .fold(0.0, f64::max);
            let theta = (cam.theta_phi_deg().0 / 15.0).round() as u32 * 15;
            let w = worst.entry(theta).or_default();
            *w = w.max(max);
        }
    }
    for (theta, max) in &worst {
        println!("Bonn dome θ ≈ {theta:>2}°: worst error {max:.4} px");
        assert!(*max < 0.065, "θ ≈ {theta}°: {max:.4} px");
    }
}
