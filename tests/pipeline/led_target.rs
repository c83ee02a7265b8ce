//! The LED calibration target: its file, and the board rendered in darkness.

use std::path::Path;

use nalgebra::{Point2, Point3, Rotation3, Vector3};
use paintdome::dome::sim::image::LinearImage;
use paintdome::dome::sim::led::{led_projections, render_led_board};
use paintdome::geometry::{CameraModel, Pose};
use paintdome::rig::target::{LedTarget, TargetError};

use crate::support::{TARGET_FILE, identity, mini_dome, repo, target, tilted};

/// One LED as measured in a rendered image.
#[derive(Debug)]
struct Blob {
    row: usize,
    col: usize,
    truth: Point2<f64>,
    centroid: Point2<f64>,
    /// Summed pixel values (red channel; all channels are equal).
    flux: f64,
    /// Area of the projected spot outline, px².
    projected_area: f64,
}

impl Blob {
    fn error(&self) -> f64 {
        (self.centroid - self.truth).norm()
    }
}

/// The projection of an LED's disk outline: a polygon with `n` vertices, pixels.
fn projected_outline(
    t: &LedTarget,
    pose: &Pose,
    cam: &CameraModel,
    row: usize,
    col: usize,
    n: usize,
) -> Vec<Point2<f64>> {
    let c = t.led_position(row, col);
    let r = t.spot_diameter_m / 2.0;
    (0..n)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            let rim = c + Vector3::new(r * a.cos(), r * a.sin(), 0.0);
            cam.project(&pose.to_world(&rim))
                .expect("LED in front of the camera")
        })
        .collect()
}

/// Shoelace area of a polygon, corrected for the inscribed polygon's shortfall against the
/// ellipse it samples: n·sin(2π/n)/(2π).
fn outline_area(outline: &[Point2<f64>]) -> f64 {
    let n = outline.len();
    let twice: f64 = (0..n)
        .map(|k| {
            let (a, b) = (outline[k], outline[(k + 1) % n]);
            a.x * b.y - a.y * b.x
        })
        .sum();
    let inscribed = n as f64 * (std::f64::consts::TAU / n as f64).sin() / std::f64::consts::TAU;
    twice.abs() / 2.0 / inscribed
}

/// Measures every LED whose spot lies wholly inside the image: centroid and flux over the
/// pixels near its true projection that are nearer to it than to any other LED's.
fn measure(t: &LedTarget, pose: &Pose, cam: &CameraModel, image: &LinearImage) -> Vec<Blob> {
    let truths: Vec<(usize, usize, Point2<f64>)> = t
        .leds()
        .map(|l| (l.row, l.col, cam.project(&pose.to_world(&l.position)).unwrap()))
        .collect();
    let (w, h) = (f64::from(image.width), f64::from(image.height));
    let mut blobs = Vec::new();
    for &(row, col, truth) in &truths {
        let outline = projected_outline(t, pose, cam, row, col, 1024);
        let reach = outline.iter().map(|p| (p - truth).norm()).fold(0.0, f64::max) + 1.5;
        let (x0, x1) = ((truth.x - reach).round(), (truth.x + reach).round());
        let (y0, y1) = ((truth.y - reach).round(), (truth.y + reach).round());
        if x0 < 0.0 || y0 < 0.0 || x1 > w - 1.0 || y1 > h - 1.0 {
            continue;
        }
        let (mut flux, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for y in y0 as u32..=y1 as u32 {
            for x in x0 as u32..=x1 as u32 {
                let p = Point2::new(f64::from(x), f64::from(y));
                let d = (p - truth).norm_squared();
                if truths.iter().any(|&(_, _, o)| (p - o).norm_squared() < d) {
                    continue;
                }
                let v = f64::from(image.get(x, y)[0]);
                flux += v;
                sx += v * p.x;
                sy += v * p.y;
            }
        }
        blobs.push(Blob {
            row,
            col,
            truth,
            centroid: Point2::new(sx / flux, sy / flux),
            flux,
            projected_area: outline_area(&outline),
        });
    }
    blobs
}

fn with_spot(t: &LedTarget, diameter_m: f64) -> LedTarget {
    LedTarget {
        spot_diameter_m: diameter_m,
        ..t.clone()
    }
}

/// The 1-based line of the first line of `text` containing `needle`.
fn line_of(text: &str, needle: &str) -> usize {
    text.lines()
        .position(|l| l.contains(needle))
        .expect("needle in text")
        + 1
}

// ---------------------------------------------------------------------------------------
// The target file.

#[test]
fn committed_target_has_121_leds_on_an_8_mm_grid_and_one_dim_corner() {
    let t = target();
    assert_eq!((t.rows, t.cols), (11, 11));
    assert_eq!(t.pitch_m, 0.008);
    assert!(t.spot_diameter_m > 0.0 && t.spot_diameter_m < t.pitch_m / 2.0);
    let leds: Vec<_> = t.leds().collect();
    assert_eq!(leds.len(), 121);
    for led in &leds {
        let expected = Point3::new(
            (led.col as f64 - 5.0) * 0.008,
            (led.row as f64 - 5.0) * 0.008,
            0.0,
        );
        assert!((led.position - expected).norm() < 1e-15, "{led:?}");
        assert_eq!(led.position, t.led_position(led.row, led.col));
    }
    // The grid is centred and its neighbours are one pitch apart.
    assert!(
        leds.iter()
            .map(|l| l.position.coords)
            .sum::<Vector3<f64>>()
            .norm()
            < 1e-12
    );
    assert!(((t.led_position(3, 4) - t.led_position(3, 3)).norm() - 0.008).abs() < 1e-15);
    assert!(((t.led_position(4, 3) - t.led_position(3, 3)).norm() - 0.008).abs() < 1e-15);
    // Exactly one LED is dimmer: the mark at (0, 0), at 0.35 of the others.
    let dim: Vec<_> = leds.iter().filter(|l| l.relative_emission != 1.0).collect();
    assert_eq!(dim.len(), 1);
    assert_eq!((dim[0].row, dim[0].col, dim[0].relative_emission), (0, 0, 0.35));
    let mark = t.mark();
    assert_eq!((mark.row, mark.col, mark.relative_emission), (0, 0, 0.35));
    assert_eq!(t.led_position(0, 0), Point3::new(-0.04, -0.04, 0.0));
}

#[test]
fn broken_target_files_name_the_file_line_and_field() {
    let path = Path::new("calibration/broken.toml");
    let good = std::fs::read_to_string(repo(TARGET_FILE)).unwrap();
    // (replace, with, expected field, text on the offending line)
    let cases = [
        ("rows = 11", "rows = 2", "rows", "rows = 2"),
        ("cols = 11", "cols = 0", "cols", "cols = 0"),
        (
            "pitch_m = 0.008",
            "pitch_m = -0.008",
            "pitch_m",
            "pitch_m = -0.008",
        ),
        (
            "spot_diameter_m = 0.002",
            "spot_diameter_m = 0.0",
            "spot_diameter_m",
            "spot_diameter_m = 0.0",
        ),
        // Half the pitch: spots would touch.
        (
            "spot_diameter_m = 0.002",
            "spot_diameter_m = 0.004",
            "spot_diameter_m",
            "spot_diameter_m = 0.004",
        ),
        ("radiance = 1.0", "radiance = nan", "radiance", "radiance = nan"),
        (
            "format_version = 1",
            "format_version = 2",
            "format_version",
            "format_version = 2",
        ),
        ("row = 0", "row = 11", "mark.row", "row = 11"),
        ("col = 0", "col = 12", "mark.col", "col = 12"),
        // Inside the grid but not a corner.
        ("row = 0", "row = 5", "mark", "[mark]"),
        (
            "relative_emission = 0.35",
            "relative_emission = 1.0",
            "mark.relative_emission",
            "relative_emission = 1.0",
        ),
        (
            "relative_emission = 0.35",
            "relative_emission = 0.0",
            "mark.relative_emission",
            "relative_emission = 0.0",
        ),
    ];
    for (from, to, field, line_text) in cases {
        assert!(good.contains(from), "{from}");
        let text = good.replacen(from, to, 1);
        let err = LedTarget::from_toml(&text, path).expect_err(to);
        let problems = err.problems();
        assert_eq!(problems.len(), 1, "{to}: {err}");
        let line = line_of(&text, line_text);
        assert_eq!(problems[0].field, field, "{to}");
        assert_eq!(problems[0].line, Some(line), "{to}");
        let shown = err.to_string();
        assert!(
            shown.contains(&format!("calibration/broken.toml:{line}: {field}: ")),
            "{to}: {shown}"
        );
    }

    // Several problems are all reported.
    let text = good
        .replacen("rows = 11", "rows = 1", 1)
        .replacen("radiance = 1.0", "radiance = -1.0", 1);
    let err = LedTarget::from_toml(&text, path).unwrap_err();
    let fields: Vec<_> = err.problems().iter().map(|p| p.field.as_str()).collect();
    // The mark is checked only against a valid grid: no follow-on problem.
    assert_eq!(fields, ["rows", "radiance"], "{err}");

    // Unknown fields, wrong types and missing fields fail to parse, at their line.
    for (text, line_text, says) in [
        (
            good.replacen("radiance = 1.0", "radiance = 1.0\ncolour = \"red\"", 1),
            "colour",
            "colour",
        ),
        (
            good.replacen("rows = 11", "rows = \"eleven\"", 1),
            "rows = ",
            "invalid type",
        ),
        (
            good.replacen("relative_emission = 0.35", "emission = 0.35", 1),
            "emission = 0.35",
            "emission",
        ),
    ] {
        let err = LedTarget::from_toml(&text, path).expect_err(line_text);
        let TargetError::Parse { line, .. } = &err else {
            panic!("expected a parse error, got {err}");
        };
        assert_eq!(*line, line_of(&text, line_text), "{err}");
        let shown = err.to_string();
        assert!(
            shown.starts_with(&format!("calibration/broken.toml:{line}:")),
            "{shown}"
        );
        assert!(shown.contains(says), "{shown}");
    }
    let missing = good.replacen("pitch_m = 0.008\n", "", 1);
    let err = LedTarget::from_toml(&missing, path).unwrap_err();
    assert!(err.to_string().contains("pitch_m"), "{err}");

    let err = LedTarget::load(Path::new("/nonexistent/target.toml")).unwrap_err();
    assert!(matches!(err, TargetError::Read { .. }));
    assert!(
        err.to_string()
            .starts_with("/nonexistent/target.toml: cannot read"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------
// Rendering.

const RESOLUTIONS: [(u32, u32); 2] = [(256, 192), (640, 480)];
const NADIR: usize = 0;
/// The mini dome's θ = 75° cameras.
const GRAZING: [usize; 4] = [9, 10, 11, 12];

/// Centroid error statistics over all LEDs of one image, pixels.
struct CentroidErrors {
    max: f64,
    rms: f64,
    mean: nalgebra::Vector2<f64>,
}

fn centroid_errors(blobs: &[Blob]) -> CentroidErrors {
    let n = blobs.len() as f64;
    CentroidErrors {
        max: blobs.iter().map(Blob::error).fold(0.0, f64::max),
        rms: (blobs.iter().map(|b| b.error().powi(2)).sum::<f64>() / n).sqrt(),
        mean: blobs
            .iter()
            .map(|b| b.centroid - b.truth)
            .sum::<nalgebra::Vector2<f64>>()
            / n,
    }
}

#[test]
fn rendered_centroids_match_the_true_projections() {
    let rig = mini_dome();
    let t = target();
    for res in RESOLUTIONS {
        let mut worst_nadir: f64 = 0.0;
        let mut worst_grazing: f64 = 0.0;
        for cam in &rig.cameras {
            let model = cam.camera_model(Some(res));
            let (theta, _) = cam.theta_phi_deg();
            for (pose_name, pose) in [("identity", identity()), ("tilted", tilted())] {
                let image = render_led_board(&t, &pose, &model, 4);
                let blobs = measure(&t, &pose, &model, &image);
                assert_eq!(
                    blobs.len(),
                    121,
                    "camera {} {pose_name}: every LED measured",
                    cam.id
                );
                let e = centroid_errors(&blobs);
                println!(
                    "{}×{} camera {:>2} θ = {theta:4.1}° {pose_name:<8}: centroid error max {:.4} px, rms {:.4} px, mean ({:+.4}, {:+.4}) px",
                    res.0, res.1, cam.id, e.max, e.rms, e.mean.x, e.mean.y
                );
                if usize::from(cam.id) == NADIR {
                    worst_nadir = worst_nadir.max(e.max);
                } else if GRAZING.contains(&usize::from(cam.id)) {
                    worst_grazing = worst_grazing.max(e.max);
                } else {
                    // θ = 23.5° and 45°: the spot still spans ≥ 2 px in both directions.
                    assert!(e.max < 0.06, "camera {} {pose_name}: {:.4} px", cam.id, e.max);
                }
            }
        }
        println!(
            "{}×{}: worst nadir {worst_nadir:.4} px, worst grazing {worst_grazing:.4} px",
            res.0, res.1
        );
        assert!(worst_nadir < 0.05, "nadir centroid error {worst_nadir:.4} px");
        // At θ = 75° the 2 mm spot is foreshortened to D = 0.73 px (256×192) or 1.8 px
        // (640×480) across, and to 0.6 px or 1.5 px on the tilted board (θ ≈ 78°): its
        // box-filtered centroid is pixel-locked along that axis. The first harmonic of that
        // error has amplitude |2·J1(πD)/(πD)|/π: 0.15–0.20 px at 256×192, 0.04 px at
        // 640×480; higher harmonics and the other axis add a little.
        let grazing_bound = if res.0 < 400 { 0.3 } else { 0.07 };
        assert!(
            worst_grazing < grazing_bound,
            "grazing centroid error {worst_grazing:.4} px over {grazing_bound}"
        );
    }
}

#[test]
fn led_flux_equals_radiance_times_projected_spot_area() {
    let rig = mini_dome();
    let t = target();
    for res in RESOLUTIONS {
        let mut worst: f64 = 0.0;
        let mut worst_total: f64 = 0.0;
        for cam in &rig.cameras {
            let model = cam.camera_model(Some(res));
            for pose in [identity(), tilted()] {
                let image = render_led_board(&t, &pose, &model, 4);
                let mut expected_total = 0.0;
                for b in measure(&t, &pose, &model, &image) {
                    let expected = t.radiance * t.relative_emission(b.row, b.col) * b.projected_area;
                    expected_total += expected;
                    let err = b.flux / expected - 1.0;
                    worst = worst.max(err.abs());
                    assert!(
                        err.abs() < 0.01,
                        "camera {} LED ({}, {}): flux off by {err:+.2e}",
                        cam.id,
                        b.row,
                        b.col
                    );
                }
                // No light anywhere else, in any channel.
                let total: [f64; 3] =
                    std::array::from_fn(|c| image.pixels.iter().map(|p| f64::from(p[c])).sum());
                for c in total {
                    let err = c / expected_total - 1.0;
                    worst_total = worst_total.max(err.abs());
                    assert!(
                        err.abs() < 1e-3,
                        "camera {}: total {c} vs {expected_total}",
                        cam.id
                    );
                }
            }
        }
        println!(
            "{}×{}: worst per-LED flux error {worst:.2e}, worst whole-image flux error {worst_total:.2e}",
            res.0, res.1
        );
    }
}

#[test]
fn mark_flux_is_the_documented_fraction_of_a_neighbour() {
    let rig = mini_dome();
    let t = target();
    let m = *t.mark();
    let mut worst: f64 = 0.0;
    for res in RESOLUTIONS {
        for cam in &rig.cameras {
            let model = cam.camera_model(Some(res));
            let image = render_led_board(&t, &identity(), &model, 4);
            let blobs = measure(&t, &identity(), &model, &image);
            let find = |row, col| blobs.iter().find(|b| (b.row, b.col) == (row, col)).unwrap();
            let (mark, next) = (find(m.row, m.col), find(m.row, m.col + 1));
            let ratio = mark.flux / next.flux;
            // Seen from the side the neighbour's spot projects slightly larger or smaller.
            let area_ratio = mark.projected_area / next.projected_area;
            if usize::from(cam.id) == NADIR {
                println!("{}×{} nadir: mark/neighbour flux ratio {ratio:.6}", res.0, res.1);
                assert!((ratio / 0.35 - 1.0).abs() < 0.01, "nadir flux ratio {ratio}");
            }
            let err = ratio / area_ratio / m.relative_emission - 1.0;
            worst = worst.max(err.abs());
            assert!(
                err.abs() < 0.01,
                "camera {}: flux ratio {ratio}, area ratio {area_ratio}",
                cam.id
            );
        }
    }
    println!("worst area-corrected mark ratio error {worst:.2e}");
}

#[test]
fn camera_behind_the_board_sees_nothing() {
    let t = target();
    let rig = mini_dome();
    let nadir = rig.cameras[NADIR].camera_model(Some((256, 192)));
    let lit = render_led_board(&t, &identity(), &nadir, 2);
    assert!(lit.pixels.iter().any(|p| p[0] > 0.0), "the front side is lit");

    // The same camera looking up at the board from below.
    let below = CameraModel {
        pose: Pose::look_at(Point3::new(0.0, 0.0, -1.0), Point3::origin(), 0.0).unwrap(),
        ..nadir
    };
    // The board turned over under the nadir camera.
    let flipped = Pose {
        rotation: Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        center: Point3::origin(),
    };
    for (camera, pose) in [(below, identity()), (nadir, flipped)] {
        // The LEDs do project into the image: only the side decides.
        assert!(
            t.leds()
                .all(|l| camera.project(&pose.to_world(&l.position)).is_some())
        );
        let image = render_led_board(&t, &pose, &camera, 2);
        assert!(image.pixels.iter().all(|p| *p == [0.0; 3]));
        assert!(led_projections(&t, &pose, &camera).is_empty());
    }
}

#[test]
fn led_projections_are_the_visible_led_centres() {
    let t = target();
    let rig = mini_dome();
    let cam = rig.cameras[5].camera_model(Some((640, 480)));
    let all = led_projections(&t, &tilted(), &cam);
    assert_eq!(all.len(), 121);
    for (row, col, px) in &all {
        let truth = cam
            .project(&tilted().to_world(&t.led_position(*row, *col)))
            .unwrap();
        assert!((px - truth).norm() < 1e-12);
    }
    // Moved 7 cm along x, the board's right columns leave the image and are not listed.
    let shifted = Pose {
        center: Point3::new(0.07, 0.0, 0.0),
        ..identity()
    };
    let nadir = rig.cameras[NADIR].camera_model(Some((256, 192)));
    let seen = led_projections(&t, &shifted, &nadir);
    assert!(!seen.is_empty() && seen.len() < 121, "{} seen", seen.len());
    for (_, _, px) in &seen {
        assert!((-0.5..=255.5).contains(&px.x) && (-0.5..=191.5).contains(&px.y));
    }
}

#[test]
fn box_filter_keeps_a_point_like_spot_in_its_pixel() {
    // A 0.05 mm spot is 0.07 px across: all its light falls into the pixel that contains its
    // projection, unless that lies within 0.05 px of a pixel border. No blur, no leakage.
    let t = with_spot(&target(), 0.000_05);
    let rig = mini_dome();
    let cam = rig.cameras[NADIR].camera_model(Some((256, 192)));
    let image = render_led_board(&t, &tilted(), &cam, 4);
    let mut checked = 0;
    for b in measure(&t, &tilted(), &cam, &image) {
        let frac = |v: f64| (v - v.round()).abs();
        if frac(b.truth.x).max(frac(b.truth.y)) > 0.45 {
            continue;
        }
        let own = f64::from(image.get(b.truth.x.round() as u32, b.truth.y.round() as u32)[0]);
        assert!(
            (own / b.flux - 1.0).abs() < 1e-6,
            "LED ({}, {}): {own} of {}",
            b.row,
            b.col,
            b.flux
        );
        checked += 1;
    }
    assert!(checked > 80, "{checked} LEDs away from pixel borders");
}

#[test]
fn supersampling_converges_and_rendering_is_deterministic() {
    let t = target();
    let rig = mini_dome();
    for id in [NADIR, GRAZING[0]] {
        let cam = rig.cameras[id].camera_model(Some((256, 192)));
        let reference_image = render_led_board(&t, &tilted(), &cam, 16);
        let reference = measure(&t, &tilted(), &cam, &reference_image);
        for s in [1, 2, 4, 8] {
            let blobs = measure(&t, &tilted(), &cam, &render_led_board(&t, &tilted(), &cam, s));
            let flux = blobs
                .iter()
                .zip(&reference)
                .map(|(b, r)| (b.flux / r.flux - 1.0).abs())
                .fold(0.0, f64::max);
            let centroid = blobs
                .iter()
                .zip(&reference)
                .map(|(b, r)| (b.centroid - r.centroid).norm())
                .fold(0.0, f64::max);
            println!("camera {id} supersample {s}: flux {flux:.2e}, centroid {centroid:.2e} px");
            // Second order in the cell size: 1.6e-3 and 1.6e-3 px at 1, 4.5e-5 and 8e-5 px at 4
            // for θ = 75°.
            let cell = 1.0 / f64::from(s * s);
            assert!(
                flux < 2e-3 * cell,
                "camera {id} supersample {s}: flux off by {flux:.2e}"
            );
            assert!(
                centroid < 3e-3 * cell,
                "camera {id} supersample {s}: centroid off by {centroid:.2e} px"
            );
        }
        assert_eq!(reference_image, render_led_board(&t, &tilted(), &cam, 16));
    }
}
