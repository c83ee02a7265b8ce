//! The simulated dome against its own ground truth: radiometry, highlight geometry,
//! dynamic range, noise, determinism.
#![allow(clippy::needless_range_loop)] // RGB channel loops read clearer indexed

use std::path::Path;

use image::RgbImage;
use nalgebra::{Point2, Point3, Vector3};
use paintdome::dome::sim::image::LinearImage;
use paintdome::dome::sim::sensor::{self, SensorTruth};
use paintdome::dome::sim::truth::CameraTruth;
use paintdome::dome::sim::{SimConfig, SimDome, SimScene};
use paintdome::dome::{Dome, ExposureSetting};
use paintdome::geometry::{self, CameraModel};
use paintdome::model::Paint;
use paintdome::plan::{CameraId, FlashId};
use paintdome::rig::{ExposureLoop, Rig};

const RES: (u32, u32) = (256, 192);

fn mini_rig() -> Rig {
    Rig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml")).unwrap()
}

fn scene(paint: &str, seed: u64) -> SimScene {
    scene_at(mini_rig(), paint, seed, RES)
}

fn scene_at(rig: Rig, paint: &str, seed: u64, resolution: (u32, u32)) -> SimScene {
    let config = SimConfig {
        seed,
        resolution,
        ..SimConfig::default()
    };
    SimScene::new(rig, &Paint::preset(paint).unwrap(), config)
}

fn setting(l: &ExposureLoop) -> ExposureSetting {
    ExposureSetting::from_loop(l)
}

/// A frame for (camera, flash, loop) and the camera's true model.
fn shot(s: &SimScene, camera: u16, flash: u16, l: usize) -> (RgbImage, CameraModel) {
    let lp = &s.rig.loops[l];
    let img = s.frame(camera, flash, lp.flash_quantity, &setting(lp)).unwrap();
    (
        img,
        s.truth.cameras[usize::from(camera)].camera_model(Some(s.config.resolution)),
    )
}

/// Linear signal (full-scale units, black removed) of every pixel, by the TRUE response.
fn linearise(img: &RgbImage, sensor: &SensorTruth, iso: u16) -> Vec<[f64; 3]> {
    let black = sensor.black_level(iso).unwrap();
    img.pixels()
        .map(|p| std::array::from_fn(|c| sensor.response[c].invert_code(p[c]) - black))
        .collect()
}

/// The flash window centre, axes and normal of a true camera, computed here from the
/// truth file's fields (independently of the renderer's emitter).
fn flash_geometry(cam: &CameraTruth) -> (Point3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let r = cam.rotation;
    let col = |j: usize| Vector3::new(r[0][j], r[1][j], r[2][j]);
    let o = cam.flash_offset_m;
    let c = Point3::from(cam.position_m) + col(0) * o[0] + col(1) * o[1] + col(2) * o[2];
    (c, col(0), col(1), col(2))
}

/// Irradiance at a plane point from a Lambertian window of on-axis intensity `i`, by a
/// dense midpoint rule over the window: E = Σ (I/A)·cos θ_e·cos θ_i·ΔA / r².
fn irradiance_dense(cam: &CameraTruth, i: f64, p: &Point3<f64>) -> f64 {
    let (c, ax, ay, n) = flash_geometry(cam);
    let [w, h] = cam.flash_window_m;
    let k = 48;
    let da = w * h / f64::from(k * k);
    let mut e = 0.0;
    for a in 0..k {
        for b in 0..k {
            let u = ((f64::from(a) + 0.5) / f64::from(k) - 0.5) * w;
            let v = ((f64::from(b) + 0.5) / f64::from(k) - 0.5) * h;
            let q = c + ax * u + ay * v;
            let d = q - p;
            let r2 = d.norm_squared();
            let wi = d / r2.sqrt();
            e += i / (w * h) * (-wi).dot(&n).max(0.0) * wi.z.max(0.0) * da / r2;
        }
    }
    e
}

/// Pixels whose whole footprint lies on the standard `name`, shrunk by `margin_m`.
fn standard_pixels(
    s: &SimScene,
    model: &CameraModel,
    name: &str,
    margin_m: f64,
) -> Vec<(u32, u32, Point3<f64>)> {
    let st = s.rig.standards.iter().find(|st| st.name == name).unwrap();
    let half = st.size_m / 2.0 - margin_m;
    let inside = |p: &Point3<f64>| (p.x - st.center_m[0]).abs() < half && (p.y - st.center_m[1]).abs() < half;
    let mut out = Vec::new();
    for y in 0..model.height_px {
        for x in 0..model.width_px {
            let corners = [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)];
            let all = corners.iter().all(|&(dx, dy)| {
                model
                    .sample_point(&Point2::new(f64::from(x) + dx, f64::from(y) + dy))
                    .is_some_and(|p| inside(&p))
            });
            if all {
                out.push((
                    x,
                    y,
                    model
                        .sample_point(&Point2::new(f64::from(x), f64::from(y)))
                        .unwrap(),
                ));
            }
        }
    }
    out
}

/// Furnace check: the 96.9 % standard, linearised with the true response and divided
/// by the true sensor gains, reads c_L·E·ρ/π within 1 %, E integrated independently.
/// At 640×480 the standard covers 300–1900 pixels, so shot noise moves the mean by
/// at most about 0.4 % (1σ, grazing light) and 1 % is a real bound on the radiometry.
#[test]
fn furnace_check_on_the_white_standard() {
    let s = scene_at(mini_rig(), "silver-metallic", 11, (640, 480));
    let white = s
        .rig
        .standards
        .iter()
        .find(|st| st.name == "white-96.9")
        .unwrap()
        .clone();
    let l = 3;
    let lp = s.rig.loops[l].clone();
    for (camera, flash) in [(0u16, 0u16), (1, 3), (5, 2), (6, 0), (9, 0), (12, 10)] {
        let (img, model) = shot(&s, camera, flash, l);
        let cam = &s.truth.cameras[usize::from(camera)];
        let ft = &s.truth.flashes[usize::from(flash)];
        let fc = &s.truth.cameras[usize::from(flash)];
        let sensor = &cam.sensor;
        let lin = linearise(&img, sensor, lp.iso);
        let gain = sensor.sensitivity * sensor.iso_gain(lp.iso).unwrap();
        let intensity = ft.intensity_fq0 * ft.quantity_ratio[usize::from(lp.flash_quantity)];
        let pixels = standard_pixels(&s, &model, &white.name, 0.001);
        assert!(
            pixels.len() >= 250,
            "camera {camera}: {} pixels on the standard",
            pixels.len()
        );
        for c in 0..3 {
            let (mut measured, mut expected) = (0.0, 0.0);
            for &(x, y, p) in &pixels {
                assert!(img.get_pixel(x, y)[c] < 255, "clipped");
                measured += lin[(y * model.width_px + x) as usize][c] / (gain * sensor.channel_gain[c]);
                expected += ft.colour_rgb[c] * irradiance_dense(fc, intensity, &p) * white.reflectance
                    / std::f64::consts::PI;
            }
            let ratio = measured / expected;
            println!(
                "camera {camera} flash {flash} channel {c}: {} px, measured/expected = {ratio:.5}",
                pixels.len()
            );
            assert!(
                (ratio - 1.0).abs() < 0.01,
                "camera {camera} flash {flash} channel {c}: ratio {ratio}"
            );
        }
    }
}

fn intensity_image(lin: &[[f64; 3]]) -> Vec<f64> {
    lin.iter().map(|p| (p[0] + p[1] + p[2]) / 3.0).collect()
}

/// Camera/flash pairs whose mirror point lies on the sample, at least `margin_m` inside:
/// the given pairs, plus for each camera in `search` the flash whose mirror point is
/// nearest the centre.
fn mirror_pairs(s: &SimScene, search: &[u16], margin_m: f64) -> Vec<(u16, u16, Point2<f64>)> {
    let h = s.rig.sample.size_m / 2.0 - margin_m;
    let mirror = |camera: u16, flash: u16| {
        let model = s.truth.cameras[usize::from(camera)].camera_model(Some(RES));
        let (fc, ..) = flash_geometry(&s.truth.cameras[usize::from(flash)]);
        let m = geometry::mirror_point(&fc, &model.pose.center)?;
        (m.x.abs() < h && m.y.abs() < h).then(|| (m.x.hypot(m.y), model.project(&m).unwrap()))
    };
    search
        .iter()
        .filter_map(|&c| {
            (0..s.rig.cameras.len() as u16)
                .filter(|&f| f != c)
                .filter_map(|f| mirror(c, f).map(|(r, px)| (r, f, px)))
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, f, px)| (c, f, px))
        })
        .collect()
}

/// The mini rig with cameras 11 and 12 moved (a few cm, staying on the θ ≈ 75° ring) so
/// that their flashes mirror into cameras 9 and 10 at the sample centre. With the flash
/// 3.5 cm above the lens, a grazing mirror point moves about 6 cm along the sample, so
/// neither rig file has a grazing pair whose highlight falls on the sample.
fn rig_with_grazing_mirror_pairs() -> Rig {
    let mut rig = mini_rig();
    for (viewer, lit) in [(9usize, 11usize), (10, 12)] {
        let c = Point3::from(rig.cameras[viewer].position_m);
        let target = Point3::new(-c.x, -c.y, c.z);
        // Solve position p with flash_centre(p) = target; the pose varies slowly with p.
        for _ in 0..20 {
            let cam = &rig.cameras[lit];
            let offset = cam.flash_center() - Point3::from(cam.position_m);
            rig.cameras[lit].position_m = (target - offset).coords.into();
        }
    }
    assert!(rig.problems().is_empty(), "{:?}", rig.problems());
    rig
}

/// Highlight position: in specular-blue shots the highlight centre lies within 1 px of
/// the mirror position predicted from the true geometry, for pairs from normal to
/// grazing (θ = 75°).
#[test]
fn highlight_lies_at_the_predicted_mirror_position() {
    let s = scene_at(rig_with_grazing_mirror_pairs(), "specular-blue", 3, RES);
    let pairs = mirror_pairs(&s, &(0..13).collect::<Vec<_>>(), 0.004);
    let mut checked = Vec::new();
    for (camera, flash, predicted) in pairs {
        let cam = &s.truth.cameras[usize::from(camera)];
        let model = cam.camera_model(Some(RES));
        // The darkest loop in which the highlight is not clipped: loop 1 if possible.
        let (img, l) = [1usize, 0]
            .iter()
            .map(|&l| (shot(&s, camera, flash, l).0, l))
            .find(|(img, _)| img.pixels().all(|p| p.0.iter().all(|&c| c < 255)))
            .expect("highlight unclipped in loop 0");
        let lin = linearise(&img, &cam.sensor, s.rig.loops[l].iso);
        let i = intensity_image(&lin);
        let w = model.width_px as usize;
        let (peak_idx, peak) = i
            .iter()
            .enumerate()
            .fold((0, 0.0), |a, (k, &v)| if v > a.1 { (k, v) } else { a });
        let (px, py) = ((peak_idx % w) as f64, (peak_idx / w) as f64);
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for (k, &v) in i.iter().enumerate() {
            let (x, y) = ((k % w) as f64, (k / w) as f64);
            if (x - px).abs() <= 20.0 && (y - py).abs() <= 20.0 && v > 0.05 * peak {
                sx += x * v;
                sy += y * v;
                sw += v;
            }
        }
        let centre = Point2::new(sx / sw, sy / sw);
        let err = (centre - predicted).norm();
        let theta = s.rig.cameras[usize::from(camera)].theta_phi_deg().0;
        println!(
            "camera {camera} (θ {theta:.1}°) flash {flash}, loop {l}: centroid {centre:.3?} predicted {predicted:.3?}, error {err:.3} px"
        );
        assert!(
            err < 1.0,
            "camera {camera} flash {flash}: highlight {err} px from the mirror position"
        );
        checked.push(theta);
    }
    assert!(
        checked.len() >= 6,
        "too few pairs with the highlight on the sample: {checked:?}"
    );
    assert!(
        checked.iter().filter(|&&t| t >= 70.0).count() >= 2,
        "no grazing pair checked: {checked:?}"
    );
}

/// Dynamic range: the gloss highlight saturates at FQ0/ISO400 and is unclipped at
/// FQ2/ISO50; the dark diffuse tail sits in the noise floor of FQ2/ISO50 and is well
/// exposed at FQ0/ISO400. No single loop captures both.
#[test]
fn no_single_loop_covers_highlight_and_diffuse_tail() {
    let s = scene("specular-blue", 4);
    let (darkest, brightest) = (0, s.rig.loops.len() - 1);
    // Highlight: camera 1 sees flash 3 mirrored.
    let (hi_dark, _) = shot(&s, 1, 3, darkest);
    let (hi_bright, _) = shot(&s, 1, 3, brightest);
    let peak = |img: &RgbImage| {
        img.pixels()
            .map(|p| p.0.iter().map(|&c| u32::from(c)).sum::<u32>())
            .max()
            .unwrap()
    };
    assert_eq!(
        peak(&hi_bright),
        3 * 255,
        "highlight saturates in the brightest loop"
    );
    assert!(
        hi_dark.pixels().all(|p| p.0.iter().all(|&c| c < 250)),
        "highlight unclipped in the darkest loop"
    );
    let black_dark = (0..3)
        .map(|c| {
            u32::from(
                s.truth.cameras[1].sensor.response[c].code(
                    s.truth.cameras[1]
                        .sensor
                        .black_level(s.rig.loops[darkest].iso)
                        .unwrap(),
                ),
            )
        })
        .sum::<u32>();
    assert!(
        peak(&hi_dark) > black_dark + 3 * 20,
        "and well above black there: {} (black {black_dark})",
        peak(&hi_dark)
    );

    // Diffuse tail: the grazing camera 9 under the zenith flash, far from specular.
    let cam = &s.truth.cameras[9];
    let model = cam.camera_model(Some(RES));
    let lp0 = &s.rig.loops[darkest];
    let lp3 = &s.rig.loops[brightest];
    let radiance = s.radiance(9, 0, lp0.flash_quantity).unwrap();
    let sample: Vec<usize> = (0..radiance.pixels.len())
        .filter(|&k| {
            let (x, y) = (
                (k as u32 % model.width_px) as f64,
                (k as u32 / model.width_px) as f64,
            );
            model
                .sample_point(&Point2::new(x, y))
                .is_some_and(|p| p.x.abs() < 0.03 && p.y.abs() < 0.03)
        })
        .collect();
    assert!(sample.len() > 100);
    let mean_signal = |img: &LinearImage, iso: u16| {
        let black = cam.sensor.black_level(iso).unwrap();
        sample
            .iter()
            .map(|&k| {
                let e = cam.sensor.expected_signal(img.pixels[k], iso).unwrap();
                (e[0] + e[1] + e[2]) / 3.0 - black
            })
            .sum::<f64>()
            / sample.len() as f64
    };
    let dark_signal = mean_signal(&radiance, lp0.iso);
    let read0 = cam.sensor.read_noise_sigma(lp0.iso).unwrap();
    let bright_radiance = s.radiance(9, 0, lp3.flash_quantity).unwrap();
    let bright_signal = mean_signal(&bright_radiance, lp3.iso);
    let read3 = cam.sensor.read_noise_sigma(lp3.iso).unwrap();
    println!(
        "diffuse tail: darkest {dark_signal:.3e} FS (read noise {read0:.1e}), brightest {bright_signal:.3e} FS (read noise {read3:.1e})"
    );
    assert!(
        dark_signal < read0,
        "tail is below the read noise in the darkest loop"
    );
    assert!(
        bright_signal > 40.0 * read3,
        "tail is well exposed in the brightest loop"
    );
    // And in the delivered frames: within a code of black, against tens of codes above it.
    let mean_code = |img: &RgbImage| {
        sample
            .iter()
            .map(|&k| {
                let p = img.get_pixel(k as u32 % model.width_px, k as u32 / model.width_px);
                (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0
            })
            .sum::<f64>()
            / sample.len() as f64
    };
    let black_code = |iso| {
        let b = cam.sensor.black_level(iso).unwrap();
        (0..3)
            .map(|c| f64::from(cam.sensor.response[c].code(b)))
            .sum::<f64>()
            / 3.0
    };
    let (tail_dark, _) = shot(&s, 9, 0, darkest);
    let (tail_bright, _) = shot(&s, 9, 0, brightest);
    let above_dark = mean_code(&tail_dark) - black_code(lp0.iso);
    let above_bright = mean_code(&tail_bright) - black_code(lp3.iso);
    println!("diffuse tail codes above black: darkest {above_dark:.2}, brightest {above_bright:.2}");
    assert!(above_dark.abs() < 1.0 && above_bright > 20.0);
}

/// Photon transfer on delivered frames: on the four standards (uniform, four levels) the
/// variance of the residual against the noise-free signal grows with the mean at the
/// model's slope 1/electrons-per-full-scale, within 5 %.
#[test]
fn frame_noise_matches_the_sensor_model() {
    let s = scene("silver-metallic", 9);
    let l = s.rig.loops.len() - 1;
    let lp = s.rig.loops[l].clone();
    let camera = 0u16;
    let cam = &s.truth.cameras[usize::from(camera)];
    let model = cam.camera_model(Some(RES));
    let mut points = Vec::new();
    for flash in 0..5u16 {
        let radiance = s.radiance(camera, flash, lp.flash_quantity).unwrap();
        let (img, _) = shot(&s, camera, flash, l);
        for st in &s.rig.standards {
            let px = standard_pixels(&s, &model, &st.name, 0.0005);
            for c in 0..3 {
                let mut vals = Vec::new();
                for &(x, y, _) in &px {
                    let code = img.get_pixel(x, y)[c];
                    if code == 255 {
                        continue;
                    }
                    let k = (y * model.width_px + x) as usize;
                    let expected = cam.sensor.expected_signal(radiance.pixels[k], lp.iso).unwrap()[c];
                    let measured = cam.sensor.response[c].invert_code(code);
                    // Quantisation noise: a code step's linear width Δ at this level, Δ²/12.
                    let step = cam.sensor.response[c].invert_code(code.saturating_add(1))
                        - cam.sensor.response[c].invert_code(code.saturating_sub(1));
                    vals.push((
                        expected - cam.sensor.black_level(lp.iso).unwrap(),
                        measured - expected,
                        (step / 2.0).powi(2) / 12.0,
                    ));
                }
                if vals.len() < 30 {
                    continue;
                }
                let n = vals.len() as f64;
                let mean = vals.iter().map(|v| v.0).sum::<f64>() / n;
                let bias = vals.iter().map(|v| v.1).sum::<f64>() / n;
                let var = vals.iter().map(|v| (v.1 - bias).powi(2)).sum::<f64>() / (n - 1.0);
                let quant = vals.iter().map(|v| v.2).sum::<f64>() / n;
                points.push((mean, var - quant));
            }
        }
    }
    assert!(points.len() >= 40);
    let n = points.len() as f64;
    let (mx, my) = (
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let slope = sxy / sxx;
    let model_slope = 1.0 / cam.sensor.electrons_per_full_scale(lp.iso).unwrap();
    println!(
        "{} levels from {:.3} to {:.3} FS: slope {slope:.4e}, model {model_slope:.4e}, ratio {:.4}",
        points.len(),
        points.iter().map(|p| p.0).fold(f64::MAX, f64::min),
        points.iter().map(|p| p.0).fold(0.0, f64::max),
        slope / model_slope
    );
    assert!(
        (slope / model_slope - 1.0).abs() < 0.05,
        "slope {slope} vs model {model_slope}"
    );
}

/// Frames depend only on (seed, camera, flash, loop): the Dome backend, driven
/// concurrently, delivers the bytes the scene renders directly; another seed differs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_are_deterministic_through_the_dome_trait() {
    let rig = mini_rig();
    let paint = Paint::preset("green-blue-flip-flop").unwrap();
    let config = SimConfig {
        seed: 21,
        resolution: (96, 72),
        ..SimConfig::default()
    };
    let dome = std::sync::Arc::new(SimDome::new(rig.clone(), &paint, config.clone()));
    let lp = rig.loops[2].clone();
    let set = ExposureSetting::from_loop(&lp);
    for c in 0..rig.cameras.len() as u16 {
        dome.set_exposure(CameraId(c), set).await.unwrap();
        dome.arm(CameraId(c)).await.unwrap();
    }
    dome.fire_flash(FlashId(4)).await.unwrap();
    let fetches = (0..rig.cameras.len() as u16).map(|c| {
        let d = dome.clone();
        tokio::spawn(async move { d.fetch_frame(CameraId(c)).await })
    });
    let frames: Vec<_> = futures::future::join_all(fetches)
        .await
        .into_iter()
        .map(|r| r.unwrap().unwrap())
        .collect();
    let direct = SimScene::new(rig.clone(), &paint, config);
    for f in &frames {
        assert_eq!(f.flash, FlashId(4));
        let img = direct.frame(f.camera.0, 4, lp.flash_quantity, &set).unwrap();
        assert_eq!(sensor::decode(&f.bytes).unwrap(), img, "camera {}", f.camera);
    }
    let other = SimScene::new(
        rig,
        &paint,
        SimConfig {
            seed: 22,
            resolution: (96, 72),
            ..SimConfig::default()
        },
    );
    assert_ne!(
        other.frame(3, 4, lp.flash_quantity, &set).unwrap(),
        direct.frame(3, 4, lp.flash_quantity, &set).unwrap()
    );
}

/// The truth file round-trips and holds what later stages are checked against.
#[test]
fn truth_file_round_trips() {
    let s = scene("green-blue-flip-flop", 2);
    let text = s.truth.to_toml();
    let back = paintdome::dome::sim::truth::SimTruth::from_toml(&text).unwrap();
    assert_eq!(back, s.truth);
    // True cameras deviate from nominal by the documented amounts, and not at all is wrong.
    for (t, n) in s.truth.cameras.iter().zip(&s.rig.cameras) {
        let d = (Point3::from(t.position_m) - Point3::from(n.position_m)).amax();
        assert!(d > 0.0 && d <= 0.003 + 1e-12);
        let f = t.intrinsics.fx_px / n.intrinsics.fx_px - 1.0;
        assert!(f != 0.0 && f.abs() <= 0.01 + 1e-12);
        let angle = t
            .camera_model(None)
            .pose
            .forward()
            .dot(&n.pose().forward())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(angle > 0.0 && angle < 0.3 * 3f64.sqrt() + 1e-9);
    }
    // True loop exposures sit off the nominal ones.
    let e = s.truth.relative_exposure(0, 0, 3).unwrap();
    assert!(e != 2048.0 && (e / 2048.0 - 1.0).abs() < 0.1, "{e}");
}
