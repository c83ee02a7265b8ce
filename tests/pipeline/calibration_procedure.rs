//! The geometric calibration run end to end on the simulated mini dome: the LED board
//! placed at each suggested placement, dark frames captured through the hardware trait,
//! detected, solved and graded; then the same frames damaged, to show that the run
//! degrades gracefully with per-camera flags.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use paintdome::calibration::procedure::{
    ProcedureOptions, QualityFlag, calibrate_from_frames, suggested_placements,
};
use paintdome::daemon::recalibration::{LedRun, recalibrate_geometric};
use paintdome::dome::sim::{SimConfig, SimDome};
use paintdome::model::Paint;
use paintdome::rig::Rig;
use paintdome::rig::target::LedTarget;

use crate::support::repo;

const RES: (u32, u32) = (640, 480);
const PLACEMENTS: usize = 4;

struct Fixture {
    rig: Rig,
    target: LedTarget,
    dome: SimDome,
    dir: tempfile::TempDir,
}

/// One capture of the mini dome's LED frames, shared by the tests (they copy it).
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let rig = Rig::load(&repo("rigs/mini-dome.toml")).expect("rig");
        let target = LedTarget::load(&repo("calibration/led-target-11x11.toml")).expect("target");
        let paint = Paint::preset("silver-metallic").expect("preset");
        let dome = SimDome::new(
            rig.clone(),
            &paint,
            SimConfig {
                resolution: RES,
                seed: 3,
                ..SimConfig::default()
            },
        );
        let dir = tempfile::tempdir().expect("tempdir");
        let poses = suggested_placements();
        let mut progress = Vec::new();
        let runtime = tokio::runtime::Runtime::new().expect("runtime");
        let done = runtime
            .block_on(recalibrate_geometric(
                &dome,
                LedRun {
                    rig: &rig,
                    target: &target,
                    placements: PLACEMENTS,
                    out: dir.path(),
                    options: &ProcedureOptions::default(),
                },
                |k| {
                    dome.place_board(Some((target.clone(), poses[k])));
                    Ok(())
                },
                |p| progress.push(p.frames_done),
            ))
            .expect("the mini dome calibrates");
        assert_eq!(progress, vec![13, 26, 39, 52]);
        assert!(done.file.exists() && dir.path().join("quality.json").exists());
        print!("{}", done.run.quality_table());
        Fixture {
            rig,
            target,
            dome,
            dir,
        }
    })
}

/// Worst camera-centre error against the simulator's true cameras, mm, and the cameras
/// the calibration covers.
fn centre_errors(cal: &paintdome::calibration::GeometricCalibration) -> (f64, Vec<u16>) {
    let truth = &fixture().dome.scene().truth;
    let worst = cal
        .cameras
        .iter()
        .map(|c| {
            let t = truth.cameras[usize::from(c.camera)].camera_model(Some(RES));
            (c.pose.center - t.pose.center).norm() * 1e3
        })
        .fold(0.0, f64::max);
    (worst, cal.cameras.iter().map(|c| c.camera).collect())
}

fn copy_frames(to: &Path) {
    for entry in walk(fixture().dir.path()) {
        let rel = entry.strip_prefix(fixture().dir.path()).expect("inside");
        let dest = to.join(rel);
        std::fs::create_dir_all(dest.parent().expect("parent")).expect("mkdir");
        std::fs::copy(&entry, dest).expect("copy");
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("read_dir") {
        let p = e.expect("entry").path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "png") {
            out.push(p);
        }
    }
    out
}

fn solve(dir: &Path) -> paintdome::calibration::procedure::GeometricRun {
    let f = fixture();
    let run = calibrate_from_frames(dir, PLACEMENTS, &f.rig, &f.target, &ProcedureOptions::default())
        .expect("a calibration");
    print!("{}", run.quality_table());
    run
}

#[test]
fn the_run_captures_through_the_dome_and_recovers_the_true_cameras() {
    let f = fixture();
    let run = solve(f.dir.path());
    let (worst, cameras) = centre_errors(&run.calibration);
    println!(
        "mini dome, {PLACEMENTS} placements at {}×{}: worst centre {worst:.3} mm; detection {:.1} ms/frame; solve {:.2} s",
        RES.0,
        RES.1,
        run.detect_seconds_per_frame * 1e3,
        run.solve_seconds
    );
    assert_eq!(cameras.len(), 13);
    assert!(worst < 1.0, "worst centre {worst:.3} mm");
    assert!(run.cameras.iter().all(|q| q.is_good()), "{}", run.quality_table());
    assert!(run.calibration.rms_px < 0.05, "RMS {}", run.calibration.rms_px);
}

#[test]
fn missing_frames_and_leds_are_flagged_and_the_rest_calibrates() {
    let tmp = tempfile::tempdir().expect("tempdir");
    copy_frames(tmp.path());
    // Camera 2: one frame gone (a camera that stopped answering), another one unreadable.
    std::fs::remove_file(tmp.path().join("P1/C002.png")).expect("rm");
    std::fs::write(tmp.path().join("P2/C002.png"), b"not a png").expect("write");
    // Camera 6: all but one placement dark (LEDs blocked): too few LEDs.
    for k in 1..PLACEMENTS {
        let p = tmp.path().join(format!("P{k}/C006.png"));
        let img = image::open(&p).expect("png").to_rgb8();
        image::RgbImage::new(img.width(), img.height())
            .save(&p)
            .expect("save");
    }
    let options = ProcedureOptions {
        min_leds_per_camera: 200,
        ..ProcedureOptions::default()
    };
    let f = fixture();
    let run = calibrate_from_frames(tmp.path(), PLACEMENTS, &f.rig, &f.target, &options).expect("calibrates");
    print!("{}", run.quality_table());
    let q = |id: u16| run.cameras.iter().find(|q| q.camera == id).expect("row");
    let c2 = q(2);
    assert!(
        c2.flags
            .iter()
            .filter(|f| matches!(f, QualityFlag::FrameMissing { .. }))
            .count()
            == 2,
        "{c2:?}"
    );
    assert!(
        c2.rms_px.is_some(),
        "camera 2 still calibrates from two placements"
    );
    let c6 = q(6);
    assert!(
        c6.flags
            .iter()
            .any(|f| matches!(f, QualityFlag::FewLeds { found: 121, .. })),
        "{c6:?}"
    );
    assert!(!c6.is_good());
    // The unflagged cameras keep their accuracy; camera 6, from one view, is worse (a
    // few mm) and flagged for it.
    let mut good = run.calibration.clone();
    good.cameras.retain(|c| q(c.camera).is_good());
    let (worst, cameras) = centre_errors(&good);
    assert_eq!(cameras, vec![0, 1, 3, 4, 5, 7, 8, 9, 10, 11, 12]);
    assert!(worst < 1.0, "worst centre {worst:.3} mm");
}

#[test]
fn a_badly_off_camera_is_excluded_and_the_others_keep_their_accuracy() {
    let tmp = tempfile::tempdir().expect("tempdir");
    copy_frames(tmp.path());
    // Camera 5 is bumped: its frames are those of its neighbour, camera 4, which sits
    // ~45° away, so its detections fit no pose near camera 5's nominal one.
    for k in 0..PLACEMENTS {
        std::fs::copy(
            tmp.path().join(format!("P{k}/C004.png")),
            tmp.path().join(format!("P{k}/C005.png")),
        )
        .expect("copy");
    }
    let run = solve(tmp.path());
    let c5 = run.cameras.iter().find(|q| q.camera == 5).expect("row");
    assert!(!c5.is_good(), "{c5:?}");
    assert!(
        c5.flags
            .iter()
            .any(|f| matches!(f, QualityFlag::Excluded { .. } | QualityFlag::HighRms { .. })),
        "{c5:?}"
    );
    let (worst, cameras) = centre_errors(&run.calibration);
    assert!(!cameras.contains(&5) || c5.rms_px.is_some_and(|r| r > 0.1));
    let others: Vec<_> = run.cameras.iter().filter(|q| q.camera != 5).collect();
    assert!(others.iter().all(|q| q.is_good()), "{}", run.quality_table());
    if !cameras.contains(&5) {
        assert!(worst < 1.0, "worst centre {worst:.3} mm");
    }
}

#[test]
fn an_empty_directory_is_refused_by_name() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let f = fixture();
    let e = calibrate_from_frames(
        tmp.path(),
        PLACEMENTS,
        &f.rig,
        &f.target,
        &ProcedureOptions::default(),
    )
    .expect_err("no frames");
    assert!(e.to_string().contains(&tmp.path().display().to_string()), "{e}");
}
