//! Rig files, the Bonn layout, the capture plan and per-pixel geometry.

use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3, Vector3};
use paintdome::geometry::{self, PointDirections};
use paintdome::plan::{CameraId, CapturePlan, FlashId, FrameId, LoopId, ShotId, ShotIndex};
use paintdome::rig::{Rig, RigError, bonn};

use crate::support::repo;

fn bonn_rig() -> Rig {
    Rig::load(&repo("rigs/bonn-dome-151.toml")).expect("the committed Bonn rig is valid")
}

#[test]
fn committed_rigs_are_reproducible_from_the_generator() {
    for (file, rig) in [
        ("rigs/bonn-dome-151.toml", bonn::bonn_dome_151()),
        ("rigs/mini-dome.toml", bonn::mini_dome()),
    ] {
        let committed = std::fs::read_to_string(repo(file)).unwrap();
        assert!(
            committed == rig.to_toml(),
            "{file} differs from `paintdome rig generate`: regenerate it"
        );
        assert_eq!(Rig::from_toml(&committed, Path::new(file)).unwrap(), rig);
    }
}

#[test]
fn bonn_plan_has_604_shots_and_91204_frames() {
    let plan = CapturePlan::from_rig(&bonn_rig());
    assert_eq!(plan.shot_count(), 604);
    assert_eq!(plan.frame_count(), 91_204);
    assert_eq!(plan.hdr_image_count(), 22_801);
    // Iteration visits every shot once, loops outermost and darkest first.
    let shots: Vec<_> = plan.shots().collect();
    assert_eq!(shots.len(), 604);
    assert_eq!(
        shots[0].1,
        ShotId {
            exposure_loop: LoopId(0),
            flash: FlashId(0)
        }
    );
    assert_eq!(
        shots[151].1,
        ShotId {
            exposure_loop: LoopId(1),
            flash: FlashId(0)
        }
    );
    assert_eq!(
        shots[603].1,
        ShotId {
            exposure_loop: LoopId(3),
            flash: FlashId(150)
        }
    );
    for (i, (idx, shot)) in shots.iter().enumerate() {
        assert_eq!(idx.0, i);
        assert_eq!(plan.index_of(*shot), Some(*idx));
    }
    let frames: usize = shots.iter().map(|(_, s)| plan.frames_of(*s).count()).sum();
    assert_eq!(frames, 91_204);
    // Resume: the shots from a position are the tail of the full sequence.
    let tail: Vec<_> = plan.shots_from(ShotIndex(400)).collect();
    assert_eq!(tail, shots[400..]);
    assert_eq!(plan.frames_before(ShotIndex(400)), 400 * 151);
    let l = &plan.loops;
    assert!(
        l.windows(2)
            .all(|w| w[0].nominal_relative_exposure < w[1].nominal_relative_exposure)
    );
    assert_eq!(
        l.iter().map(|l| l.label()).collect::<Vec<_>>(),
        ["FQ2/ISO50", "FQ1/ISO50", "FQ0/ISO50", "FQ0/ISO400"]
    );
    let f = FrameId {
        shot: shots[2 * 151 + 17].1,
        camera: CameraId(103),
    };
    assert_eq!(f.to_string(), "loop2/L017/C103");
}

#[test]
fn bonn_directions_match_the_reference_list() {
    let rig = bonn_rig();
    let csv = std::fs::read_to_string(repo("tests/data/dome1-directions.csv")).unwrap();
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 151);
    assert_eq!(rig.cameras.len(), 151);
    for (cam, row) in rig.cameras.iter().zip(&rows) {
        assert_eq!(f64::from(cam.id), row[0]);
        let d = Vector3::from(cam.position_m) / rig.radius_m;
        let want = Vector3::new(row[4], row[5], row[6]);
        assert!((d - want).amax() < 1e-6, "camera {}: {d:?} vs {want:?}", cam.id);
        let (t, p) = cam.theta_phi_deg();
        assert!((t - row[2]).abs() < 1e-6, "camera {} θ", cam.id);
        if row[2] > 0.0 {
            assert!((p - row[3]).abs() < 1e-6, "camera {} φ {p} vs {}", cam.id, row[3]);
        }
        assert!((cam.distance_m() - rig.radius_m).abs() < 1e-8);
    }
}

#[test]
fn every_optical_axis_passes_through_the_sample_centre() {
    for rig in [bonn_rig(), Rig::load(&repo("rigs/mini-dome.toml")).unwrap()] {
        for cam in &rig.cameras {
            let pose = cam.pose();
            let to_centre = (Point3::origin() - pose.center).normalize();
            let angle = pose
                .forward()
                .dot(&to_centre)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees();
            assert!(
                angle < 0.1,
                "{} camera {}: axis misses the centre by {angle}°",
                rig.name,
                cam.id
            );
            // The nominal camera also images the centre at the principal point.
            let model = cam.camera_model(None);
            let px = model.project(&Point3::origin()).unwrap();
            assert!((px.x - cam.intrinsics.cx_px).abs() < 1e-6 && (px.y - cam.intrinsics.cy_px).abs() < 1e-6);
        }
    }
}

/// Per-pixel directions from the library (pixel → undistorted ray → sample plane →
/// ω_i, ω_o) against a brute-force computation that uses only the forward projection:
/// a plane point X is projected to a pixel, the pixel is fed to the library, and the
/// library's point and directions are compared with those computed directly from X.
#[test]
fn per_pixel_directions_agree_with_brute_force_rays() {
    let rig = bonn_rig();
    let mut rng = 0x1234_5678_u64;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut checked = 0;
    for cam in rig.cameras.iter().step_by(7) {
        for res in [None, Some((256, 192))] {
            let model = cam.camera_model(res);
            let flash = cam.flash_center();
            for _ in 0..20 {
                let h = rig.sample.size_m / 2.0;
                let x = Point3::new((2.0 * uniform() - 1.0) * h, (2.0 * uniform() - 1.0) * h, 0.0);
                let px: Point2<f64> = model.project(&x).unwrap();
                let hit = model.sample_point(&px).unwrap();
                assert!((hit - x).norm() < 1e-9, "camera {}: {hit:?} vs {x:?}", cam.id);

                let d = PointDirections::at(&hit, &flash, &model.pose.center);
                let (li, lo) = (flash - x, model.pose.center - x);
                let wi = li / (li.x * li.x + li.y * li.y + li.z * li.z).sqrt();
                let wo = lo / (lo.x * lo.x + lo.y * lo.y + lo.z * lo.z).sqrt();
                assert!((d.omega_i.into_inner() - wi).amax() < 1e-9);
                assert!((d.omega_o.into_inner() - wo).amax() < 1e-9);
                let h = (wi + wo).normalize();
                assert!((d.theta_h() - h.z.acos()).abs() < 1e-9);
                checked += 1;
            }
        }
    }
    assert!(checked >= 800);
}

#[test]
fn directions_vary_across_the_sample() {
    // The near field is what the fit exploits: across the 6.5 cm sample ω_o of the
    // zenith camera spans about ±1.8°.
    let rig = bonn_rig();
    let cam = &rig.cameras[0];
    let c = cam.pose().center;
    let h = rig.sample.size_m / 2.0;
    let a = PointDirections::at(&Point3::new(-h, 0.0, 0.0), &cam.flash_center(), &c);
    let b = PointDirections::at(&Point3::new(h, 0.0, 0.0), &cam.flash_center(), &c);
    let spread = a.omega_o.dot(&b.omega_o).acos().to_degrees();
    assert!((spread - 2.0 * (h / 1.0f64).atan().to_degrees()).abs() < 1e-6);
    // The mirror point of the zenith flash seen by the zenith camera lies on the sample.
    let m = geometry::mirror_point(&cam.flash_center(), &c).unwrap();
    assert!(rig.sample.contains(m.x, m.y));
}

/// Applies `edit` to the mini rig's text, writes it to a temporary file, loads it.
fn broken(name: &str, edit: impl FnOnce(&str) -> String) -> (PathBuf, String, RigError) {
    let good = std::fs::read_to_string(repo("rigs/mini-dome.toml")).unwrap();
    let text = edit(&good);
    assert_ne!(text, good, "{name}: the edit changed nothing");
    let dir = std::env::temp_dir().join(format!("paintdome-rig-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, &text).unwrap();
    let err = Rig::load(&path).expect_err(name);
    (path, text, err)
}

/// Replaces the `n`-th line (1-based) that starts with `prefix` within camera `cam`'s entry.
fn edit_camera(text: &str, cam: usize, prefix: &str, new_line: &str) -> String {
    let mut seen = None;
    let mut done = false;
    text.lines()
        .map(|l| {
            if l.starts_with("[[cameras]]") {
                seen = Some(seen.map_or(0, |s| s + 1));
            }
            if !done && seen == Some(cam) && l.starts_with(prefix) {
                done = true;
                new_line.to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The 1-based line of `needle` in the text.
fn line_of(text: &str, needle: &str) -> usize {
    text.lines().position(|l| l.contains(needle)).expect(needle) + 1
}

fn assert_names(err: &RigError, path: &Path, needles: &[&str]) {
    let msg = err.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "no file name in: {msg}"
    );
    for n in needles {
        assert!(msg.contains(n), "{n:?} missing from: {msg}");
    }
}

#[test]
fn duplicate_serial_names_file_line_and_camera() {
    let (path, text, err) = broken("dup-serial", |t| {
        let l = t
            .lines()
            .find(|l| l.contains("UNASSIGNED-009"))
            .unwrap()
            .replace("UNASSIGNED-009", "UNASSIGNED-004");
        edit_camera(t, 9, "usb = ", &l)
    });
    let line = text
        .lines()
        .enumerate()
        .filter(|(_, l)| l.contains("UNASSIGNED-004"))
        .nth(1)
        .unwrap()
        .0
        + 1;
    assert_names(
        &err,
        &path,
        &[
            "camera 9",
            "duplicate USB serial",
            &format!(":{line}:"),
            "cameras[9].usb.serial",
        ],
    );
    assert_eq!(err.problems().len(), 1);
}

#[test]
fn duplicate_and_misordered_ids_are_errors() {
    let (path, text, err) = broken("dup-id", |t| edit_camera(t, 5, "id = ", "id = 4"));
    let line = text
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "id = 4")
        .nth(1)
        .unwrap()
        .0
        + 1;
    assert_names(
        &err,
        &path,
        &["camera 4", "duplicate camera id 4", &format!(":{line}:")],
    );
    let (path, _, err) = broken("order-id", |t| edit_camera(t, 5, "id = ", "id = 20"));
    assert_names(&err, &path, &["camera 20", "0-based in rig order"]);
}

#[test]
fn camera_below_the_horizon_is_an_error() {
    let (path, text, err) = broken("horizon", |t| {
        edit_camera(t, 10, "position_m = ", "position_m = [0.0, 0.96, -0.26]")
    });
    assert_names(
        &err,
        &path,
        &[
            "camera 10",
            "below the horizon",
            &format!(":{}:", line_of(&text, "[0.0, 0.96, -0.26]")),
        ],
    );
}

#[test]
fn camera_not_aimed_at_the_sample_is_an_error() {
    let (path, text, err) = broken("aim", |t| {
        edit_camera(t, 6, "aim_m = ", "aim_m = [0.2, 0.0, 0.0]")
    });
    assert_names(
        &err,
        &path,
        &[
            "camera 6",
            "not aimed at the sample",
            &format!(":{}:", line_of(&text, "[0.2, 0.0, 0.0]")),
        ],
    );
}

#[test]
fn flash_offset_out_of_range_is_an_error() {
    let (path, _, err) = broken("flash", |t| {
        edit_camera(
            t,
            3,
            "flash = ",
            "flash = { offset_m = [0.3, 0.0, 0.0], window_m = [0.012, 0.007] }",
        )
    });
    assert_names(
        &err,
        &path,
        &[
            "camera 3",
            "flash offset",
            "out of range",
            "cameras[3].flash.offset_m",
        ],
    );
}

#[test]
fn missing_loop_is_an_error() {
    let (path, _, err) = broken("loop", |t| t.replacen("index = 2\n", "index = 4\n", 1));
    assert_names(&err, &path, &["exposure loop 2 is missing"]);
    let (path, _, err) = broken("no-loops", |t| {
        let start = t.find("[[loops]]").unwrap();
        let end = t.find("[[cameras]]").unwrap();
        format!("{}{}", &t[..start], &t[end..])
    });
    assert_names(&err, &path, &["no exposure loops"]);
}

#[test]
fn unknown_field_and_bad_type_name_line_and_camera() {
    let (path, text, err) = broken("unknown", |t| edit_camera(t, 7, "roll_deg = ", "rol_deg = 0.0"));
    let line = line_of(&text, "rol_deg");
    assert!(
        matches!(err, RigError::Parse { line: l, camera: Some(7), .. } if l == line),
        "{err}"
    );
    assert_names(&err, &path, &["rol_deg", &format!(":{line}:"), "(camera 7)"]);
    let (path, text, err) = broken("type", |t| edit_camera(t, 2, "id = ", "id = \"two\""));
    assert_names(
        &err,
        &path,
        &[&format!(":{}:", line_of(&text, "\"two\"")), "(camera 2)"],
    );
}

#[test]
fn several_problems_are_all_reported() {
    let (_, _, err) = broken("several", |t| {
        let t = edit_camera(t, 1, "aim_m = ", "aim_m = [0.5, 0.5, 0.0]");
        edit_camera(
            &t,
            12,
            "flash = ",
            "flash = { offset_m = [0.0, 0.0, 0.0], window_m = [0.012, 0.007] }",
        )
    });
    let mut cams: Vec<_> = err.problems().iter().map(|p| p.camera).collect();
    cams.dedup();
    assert_eq!(cams, [Some(1), Some(12)], "{err}");
    assert!(err.problems().iter().all(|p| p.line.is_some()));
}

#[test]
fn rig_check_exits_nonzero_with_the_errors() {
    let exe = env!("CARGO_BIN_EXE_paintdome");
    let ok = std::process::Command::new(exe)
        .args(["rig", "check"])
        .arg(repo("rigs/mini-dome.toml"))
        .output()
        .unwrap();
    assert!(ok.status.success());
    let (path, _, _) = broken("cli", |t| {
        edit_camera(t, 6, "aim_m = ", "aim_m = [0.2, 0.0, 0.0]")
    });
    let out = std::process::Command::new(exe)
        .args(["rig", "check"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("camera 6") && stderr.contains(&path.display().to_string()),
        "{stderr}"
    );
}

/// A 4·10⁹ × 4·10⁹ sensor, and more cameras than the limit, are refused naming the limit.
#[test]
fn oversized_sensors_and_camera_counts_are_refused_naming_the_limit() {
    let huge = "sensor = { width_px = 4000000000, height_px = 4000000000 }";
    let (path, text, err) = broken("huge-sensor", |t| edit_camera(t, 3, "sensor = ", huge));
    assert_names(
        &err,
        &path,
        &[
            &format!(":{}: cameras[3].sensor: camera 3:", line_of(&text, huge)),
            "4000000000×4000000000 exceeds the limit of 16384 px per side and 268435456 px in all",
        ],
    );
    // Within each side's limit, but 2^28 + 1 pixels in all is still too many.
    let wide = "sensor = { width_px = 16384, height_px = 16385 }";
    let (path, _, err) = broken("wide-sensor", |t| edit_camera(t, 0, "sensor = ", wide));
    assert_names(
        &err,
        &path,
        &["cameras[0].sensor", "16384×16385 exceeds the limit"],
    );

    let mut rig = Rig::load(&repo("rigs/mini-dome.toml")).unwrap();
    let first = rig.cameras[0].clone();
    rig.cameras = (0..=paintdome::rig::MAX_CAMERAS as u16)
        .map(|id| paintdome::rig::CameraSpec { id, ..first.clone() })
        .collect();
    let problems = rig.problems();
    assert!(
        problems
            .iter()
            .any(|p| p.field == "cameras" && p.message == "1025 cameras exceed the limit of 1024"),
        "{problems:?}"
    );
}
