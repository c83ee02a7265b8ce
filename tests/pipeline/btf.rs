//! The flake BTF against the simulator: residual, per-view PCA, MIP levels, `.btf` files.
//!
//! Input path: "ideal radiometry". The HDR files are written directly from the
//! simulator's noise-free radiance, divided by the true flash's point-light irradiance
//! and colour: the BRDF in sr⁻¹ that a perfect merge and white balance produce. This
//! bypasses the sensor, the merge and the white balance (tested in tests/pipeline/radiometry.rs).
//! The calibration file holds the true cameras. The "fitted" paint is the simulator's
//! true preset paint.
//!
//! Rig and resolution: the Bonn rig (151 flashes) with 4 of its cameras as views
//! (θ = 0°, 23.5°, 45°, 67.5°), rendered at the scale of an 800 × 600 readout and cropped
//! to the 72 × 72 pixels around the sample centre (a region of interest; the calibration
//! describes the crop). Patch: 32 × 32 texels over 1.2 cm (0.375 mm texels, about
//! 1.65 px at the nadir). Each view's matrix is 1024 × 453.
#![allow(clippy::needless_range_loop)] // channel loops read clearer indexed

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;

use nalgebra::{Point2, Point3};
use rayon::prelude::*;

use paintdome::btf::compress::BtfInput;
use paintdome::btf::file::{BtfHeader, Scalar};
use paintdome::btf::pca::{ComponentCount, PcaMethod, factorise, relative_rms};
use paintdome::btf::residual::{Filter, TexelGrid};
use paintdome::btf::{BtfError, BtfFile, CompressOptions, compress_session, compress_stage};
use paintdome::calibration::file::{CalibrationFile, CameraRecord};
use paintdome::calibration::geometric::CalibrationStage;
use paintdome::capture::{self, BackendSpec, CameraFailurePolicy, Session};
use paintdome::dome::ImageEncoding;
use paintdome::dome::sim::render::{FlashEmitter, ShotScene};
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::geometry::CameraModel;
use paintdome::model::Paint;
use paintdome::radiometry::hdr::{HdrFile, write_hdr};
use paintdome::radiometry::merge::hdr_path;
use paintdome::rig::Rig;

use crate::support::repo;

const SEED: u64 = 11;
const FULL_RES: (u32, u32) = (800, 600);
const CROP: u32 = 72;
const SUPERSAMPLE: u32 = 2;
const VIEWS: [u16; 4] = [0, 7, 43, 103];
const TEXELS: u32 = 32;
const PATCH_M: f64 = 0.012;

struct Fixture {
    _tmp: tempfile::TempDir,
    session: PathBuf,
    paint: Paint,
}

/// The true camera `id`, read out at `FULL_RES · scale` and cropped to the
/// `CROP · scale` pixels centred on the sample centre.
fn cropped_camera(scene: &SimScene, id: u16, scale: u32) -> CameraModel {
    let res = (FULL_RES.0 * scale, FULL_RES.1 * scale);
    let crop = CROP * scale;
    let mut m = scene.truth.cameras[usize::from(id)].camera_model(Some(res));
    let c = m
        .project(&Point3::origin())
        .expect("the sample centre is in view");
    let x0 = (c.x.round() - f64::from(crop / 2)).max(0.0);
    let y0 = (c.y.round() - f64::from(crop / 2)).max(0.0);
    m.intrinsics.cx_px -= x0;
    m.intrinsics.cy_px -= y0;
    m.width_px = crop;
    m.height_px = crop;
    m
}

/// One ideal-radiometry HDR image: radiance / (flash colour · point irradiance).
fn ideal_hdr(scene: &SimScene, camera: &CameraModel, flash: u16, supersample: u32) -> HdrFile {
    let truth = &scene.truth;
    let emitter = FlashEmitter::from_truth(
        &truth.cameras[usize::from(flash)],
        &truth.flashes[usize::from(flash)],
        0,
    );
    let shot = ShotScene {
        camera: *camera,
        flash: emitter.clone(),
        paint: &truth.paint,
        flakes: scene.flakes.as_ref(),
        sample_size_m: scene.rig.sample.size_m,
        standards: &scene.rig.standards,
        supersample,
        window_samples: scene.config.window_samples,
    };
    let img = shot.render();
    let n = (camera.width_px * camera.height_px) as usize;
    let (mut rgb, mut valid, mut geometry) = (vec![[0f32; 3]; n], vec![[0u32; 3]; n], vec![0f32; n]);
    for i in 0..n {
        let px = Point2::new(
            f64::from(i as u32 % camera.width_px),
            f64::from(i as u32 / camera.width_px),
        );
        let Some(p) = camera.sample_point(&px) else {
            continue;
        };
        let (e, _) = emitter.irradiance_point(&p);
        if e <= 0.0 {
            continue;
        }
        for c in 0..3 {
            rgb[i][c] = (f64::from(img.pixels[i][c]) / (e * emitter.colour[c])) as f32;
            valid[i][c] = 4;
        }
        geometry[i] = (e / emitter.intensity) as f32;
    }
    let mut attributes = BTreeMap::new();
    attributes.insert("units".to_string(), "brdf-per-sr".to_string());
    attributes.insert("camera".to_string(), camera.width_px.to_string());
    HdrFile {
        width: camera.width_px,
        height: camera.height_px,
        rgb,
        valid,
        flash_geometry: geometry,
        attributes,
    }
}

fn build(paint_name: &str) -> Fixture {
    let t = std::time::Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let session = tmp.path().join("session");
    let rig = Rig::load(&repo("rigs/bonn-dome-151.toml")).unwrap();
    let paint = Paint::preset(paint_name).unwrap();
    let config = SimConfig {
        seed: SEED,
        resolution: FULL_RES,
        supersample: SUPERSAMPLE,
        window_samples: [12, 8],
        encoding: ImageEncoding::Png,
    };
    let scene = SimScene::new(rig.clone(), &paint, config);
    let backend = BackendSpec::Sim {
        seed: SEED,
        resolution: [FULL_RES.0, FULL_RES.1],
        supersample: SUPERSAMPLE,
    };
    let manifest = capture::new_manifest(
        rig.clone(),
        paint_name,
        "btf test",
        backend,
        CameraFailurePolicy::Stop,
    );
    Session::create(&session, manifest).unwrap();
    let cameras: Vec<CameraRecord> = (0..rig.cameras.len() as u16)
        .map(|id| {
            let m = cropped_camera(&scene, id, 1);
            let truth = &scene.truth.cameras[usize::from(id)];
            CameraRecord {
                id,
                resolution_px: [m.width_px, m.height_px],
                intrinsics: m.intrinsics,
                rotation: truth.rotation,
                center_m: truth.position_m,
                rms_px: 0.0,
                point_count: 0,
            }
        })
        .collect();
    let calibration = CalibrationFile {
        format_version: 1,
        rig: rig.name.clone(),
        target: "simulator truth".into(),
        stage: CalibrationStage::PerCameraIntrinsics,
        rms_px: 0.0,
        point_count: 0,
        cameras,
    };
    std::fs::create_dir_all(session.join("calibration")).unwrap();
    calibration
        .save(&session.join("calibration/geometric.toml"))
        .unwrap();
    let hdr_dir = session.join("HDR");
    for &v in &VIEWS {
        let cam = cropped_camera(&scene, v, 1);
        (0..rig.cameras.len() as u16).into_par_iter().for_each(|l| {
            let hdr = ideal_hdr(&scene, &cam, l, SUPERSAMPLE);
            write_hdr(&hdr_path(&hdr_dir, v, l), &hdr).unwrap();
        });
    }
    eprintln!(
        "{paint_name}: {} HDR images ({}×{} crops of {}×{}) rendered in {:.1} s",
        VIEWS.len() * rig.cameras.len(),
        CROP,
        CROP,
        FULL_RES.0,
        FULL_RES.1,
        t.elapsed().as_secs_f64()
    );
    Fixture {
        _tmp: tmp,
        session,
        paint: scene.truth.paint.clone(),
    }
}

fn flip_flop() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| build("green-blue-flip-flop"))
}

fn silver() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| build("silver-metallic"))
}

fn options() -> CompressOptions {
    CompressOptions {
        grid: TexelGrid {
            texels: TEXELS,
            size_m: PATCH_M,
            center_m: [0.0, 0.0],
        },
        components: ComponentCount::Fixed(25),
        ..Default::default()
    }
}

#[test]
fn all_components_reconstruct_the_input_to_float_precision() {
    let fx = flip_flop();
    let input = BtfInput::open(&fx.session, fx.paint.clone(), &options()).unwrap();
    let r = input.view_residual(1).unwrap();
    for method in [PcaMethod::Gram, PcaMethod::ThinSvd] {
        let pca = factorise(&r.matrix, r.rows, r.cols, ComponentCount::Fixed(r.cols), method).unwrap();
        let e = relative_rms(&r.matrix, r.cols, &pca, pca.k);
        eprintln!(
            "view camera {}: {} × {}, all {} components ({}): relative RMS {e:.2e}",
            r.camera,
            r.rows,
            r.cols,
            pca.k,
            method.name()
        );
        assert_eq!(pca.k, r.cols.min(r.rows));
        assert!(
            e < 1e-5,
            "{}: relative RMS {e} with every component",
            method.name()
        );
    }
    // Through an f32 file as well: the reader's eval gives back the residual.
    let out = fx.session.join("btf/all-f32.btf");
    let mut o = options();
    o.components = ComponentCount::Fixed(3 * 151);
    o.scalar = Scalar::F32;
    compress_session(&fx.session, fx.paint.clone(), &out, &o).unwrap();
    let btf = BtfFile::open(&out).unwrap();
    let (mut err, mut norm) = (0f64, 0f64);
    for t in 0..r.rows {
        let texel = [(t % TEXELS as usize) as u32, (t / TEXELS as usize) as u32];
        for l in 0..151 {
            let v = btf.eval(texel, 0, l, 1);
            for c in 0..3 {
                let x = f64::from(r.matrix[t * r.cols + 3 * l + c]);
                err += (f64::from(v[c]) - x).powi(2);
                norm += x * x;
            }
        }
    }
    let e = (err / norm).sqrt();
    eprintln!("f32 file, every component, eval against the residual: relative RMS {e:.2e}");
    assert!(e < 1e-5);
}

fn error_table(fx: &Fixture, name: &str) {
    let input = BtfInput::open(&fx.session, fx.paint.clone(), &options()).unwrap();
    let ks = [1usize, 2, 4, 8, 12, 16, 20, 25, 32, 40, 50];
    eprintln!("{name}: relative RMS ‖X − X̂_k‖/‖X‖ and captured energy, per view (1024 × 453)");
    for v in 0..input.views.len() {
        let r = input.view_residual(v).unwrap();
        let pca = factorise(
            &r.matrix,
            r.rows,
            r.cols,
            ComponentCount::Fixed(50),
            PcaMethod::Gram,
        )
        .unwrap();
        let errors: Vec<f64> = ks
            .iter()
            .map(|&k| relative_rms(&r.matrix, r.cols, &pca, k))
            .collect();
        let energy = |k: usize| pca.eigenvalues[..k].iter().sum::<f64>() / pca.total_energy;
        for w in errors.windows(2) {
            assert!(
                w[1] <= w[0] * (1.0 + 1e-9),
                "{name} view {v}: error rose with k: {errors:?}"
            );
        }
        assert!(
            errors[ks.len() - 1] < errors[0],
            "{name} view {v}: no gain from 1 to 50 components"
        );
        let at = |k: usize| errors[ks.iter().position(|&x| x == k).unwrap()];
        eprintln!(
            "  view camera {:3}: k=8 {:.4} ({:.4}), k=16 {:.4} ({:.4}), k=25 {:.4} ({:.4}), k=50 {:.4} ({:.4})",
            r.camera,
            at(8),
            energy(8),
            at(16),
            energy(16),
            at(25),
            energy(25),
            at(50),
            energy(50)
        );
        // The energy identity: the centred error² is the energy not captured.
        let centred_norm: f64 = r.matrix.iter().map(|v| f64::from(*v).powi(2)).sum();
        let predicted = ((1.0 - energy(25)) * pca.total_energy / centred_norm).sqrt();
        assert!(
            (predicted - at(25)).abs() < 0.02 * at(25) + 1e-6,
            "{name} view {v}: error {} vs uncaptured energy {}",
            at(25),
            predicted
        );
    }
}

#[test]
fn error_falls_with_k_flip_flop() {
    error_table(flip_flop(), "green-blue-flip-flop");
}

#[test]
fn error_falls_with_k_silver() {
    error_table(silver(), "silver-metallic");
}

#[test]
fn residual_has_near_zero_mean_per_view() {
    for (name, fx) in [
        ("green-blue-flip-flop", flip_flop()),
        ("silver-metallic", silver()),
    ] {
        let input = BtfInput::open(&fx.session, fx.paint.clone(), &options()).unwrap();
        // The same measurement minus a model without its glitter lobes: what a fit that
        // missed the homogeneous glitter would leave.
        let mut no_glitter = fx.paint.clone();
        let gloss = no_glitter.lobes.pop().unwrap();
        no_glitter.lobes = vec![gloss];
        let wrong = BtfInput::open(&fx.session, no_glitter, &options()).unwrap();
        for v in 0..input.views.len() {
            let r = input.view_residual(v).unwrap();
            let w = wrong.view_residual(v).unwrap();
            let ratio = r.residual_mean / r.measured_mean;
            let wrong_ratio = w.residual_mean / w.measured_mean;
            eprintln!(
                "{name} view camera {:3}: mean residual / mean measurement {ratio:+.4} (worst light {:.3}); without the glitter lobes {wrong_ratio:+.4}; invalid {}; {}² sub-samples per texel",
                r.camera, r.worst_light_mean_ratio, r.invalid, r.subsamples
            );
            assert!(ratio.abs() < 0.05, "{name} view {v}: residual mean {ratio}");
            assert!(
                wrong_ratio > 4.0 * ratio.abs(),
                "{name} view {v}: the check cannot tell"
            );
        }
    }
}

#[test]
fn storage_against_raw_and_the_papers_figures() {
    let fx = silver();
    let out = fx.session.join("btf/paint.btf");
    let report = compress_session(&fx.session, fx.paint.clone(), &out, &options()).unwrap();
    let btf = BtfFile::open(&out).unwrap();
    assert_eq!(btf.file_bytes, report.file_bytes);
    assert_eq!(btf.levels(), 6);
    assert_eq!(btf.texels(), TEXELS);
    assert!((btf.patch_size_m() - PATCH_M).abs() < 1e-12);
    eprintln!(
        "test file ({} views × {} lights, {}² texels, k = 25, f16): {:.3} MB with MIP, {:.3} MB without; raw level 0 {:.3} MB f16, {:.3} MB f32",
        report.views,
        report.lights,
        TEXELS,
        report.file_bytes as f64 / 1e6,
        report.bytes_without_mip as f64 / 1e6,
        report.raw_f16_bytes as f64 / 1e6,
        report.raw_f32_bytes as f64 / 1e6
    );
    assert!(report.file_bytes < report.raw_f16_bytes);
    // The Bonn layout at the paper's size, from the same block formula the writer uses.
    let mut full = btf.header.clone();
    full.texels = 128;
    full.light_ids = (0..151).collect();
    full.light_directions = vec![nalgebra::Vector3::z(); 151];
    full.view_ids = (0..151).collect();
    full.view_directions = vec![nalgebra::Vector3::z(); 151];
    for (scalar, name) in [(Scalar::F16, "f16"), (Scalar::F32, "f32")] {
        let size = |h: &BtfHeader, levels: u32| {
            let mut h = h.clone();
            h.levels = levels;
            h.scalar = scalar;
            151 * h.view_block_bytes(25)
        };
        eprintln!(
            "Bonn size (128² texels, 151 × 151, k = 25, {name}): {:.0} MB with 8 MIP levels, {:.0} MB level 0 only; raw {:.0} MB ({:.0} MB as f32); paper: > 2 GB → about 500 MB",
            size(&full, 8) as f64 / 1e6,
            size(&full, 1) as f64 / 1e6,
            {
                let mut h = full.clone();
                h.scalar = scalar;
                h.raw_bytes(scalar.bytes() as u64) as f64 / 1e6
            },
            full.raw_bytes(4) as f64 / 1e6
        );
    }
    // MIP level 1 is the box mean of level 0 (up to f16 rounding).
    let mut worst: f32 = 0.0;
    for (x, y) in [(0u32, 0u32), (5, 9), (15, 15)] {
        for l in [0usize, 70, 150] {
            let up = btf.eval([x, y], 1, l, 2);
            let mut mean = [0f32; 3];
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let v = btf.eval([2 * x + dx, 2 * y + dy], 0, l, 2);
                for c in 0..3 {
                    mean[c] += v[c] / 4.0;
                }
            }
            for c in 0..3 {
                worst = worst.max((up[c] - mean[c]).abs() / (mean[c].abs() + 1e-3));
            }
        }
    }
    eprintln!("MIP level 1 against the 2×2 mean of level 0: worst relative difference {worst:.2e}");
    assert!(worst < 0.02);
    // `btf info` text.
    let text = btf.describe();
    assert!(
        text.contains("32 × 32 texels") && text.contains("151 lights × 4 views"),
        "{text}"
    );
}

#[test]
fn corrupt_and_truncated_files_are_refused() {
    let fx = flip_flop();
    let out = fx.session.join("btf/refuse.btf");
    let mut o = options();
    o.components = ComponentCount::Fixed(8);
    compress_session(&fx.session, fx.paint.clone(), &out, &o).unwrap();
    let bytes = std::fs::read(&out).unwrap();
    BtfFile::open(&out).unwrap();
    let dir = fx.session.join("btf");
    // A flipped byte in the middle (inside a view block).
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x40;
    let p = dir.join("flipped.btf");
    std::fs::write(&p, &flipped).unwrap();
    let e = BtfFile::open(&p).unwrap_err();
    eprintln!("flipped byte: {e}");
    assert!(
        matches!(e, BtfError::Checksum { .. }) && e.to_string().contains("view"),
        "{e}"
    );
    // A flipped byte in the header.
    let mut head = bytes.clone();
    head[40] ^= 0x01;
    std::fs::write(&p, &head).unwrap();
    let e = BtfFile::open(&p).unwrap_err();
    eprintln!("header byte: {e}");
    assert!(
        matches!(e, BtfError::Checksum { ref what, .. } if what == "header"),
        "{e}"
    );
    // Truncated anywhere.
    for cut in [4, 30, bytes.len() / 3, bytes.len() - 9, bytes.len() - 1] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = BtfFile::open(&p).unwrap_err();
        if cut == bytes.len() / 3 {
            eprintln!("truncated at {cut} bytes: {e}");
        }
        assert!(
            matches!(e, BtfError::Truncated { .. } | BtfError::Magic { .. }),
            "cut at {cut}: {e}"
        );
    }
    // Trailing bytes and a wrong magic.
    let mut long = bytes.clone();
    long.extend_from_slice(b"xx");
    std::fs::write(&p, &long).unwrap();
    assert!(matches!(BtfFile::open(&p).unwrap_err(), BtfError::Format { .. }));
    let mut magic = bytes.clone();
    magic[0] = b'X';
    std::fs::write(&p, &magic).unwrap();
    assert!(matches!(BtfFile::open(&p).unwrap_err(), BtfError::Magic { .. }));
}

#[test]
fn direction_interpolation_hits_the_samples_and_blends_between() {
    let fx = flip_flop();
    let out = fx.session.join("btf/interp.btf");
    compress_session(&fx.session, fx.paint.clone(), &out, &options()).unwrap();
    let btf = BtfFile::open(&out).unwrap();
    let h = btf.header.clone();
    for (l, v) in [(0usize, 0usize), (40, 1), (150, 3)] {
        let a = btf.eval([3, 4], 0, l, v);
        let b = btf.eval_directions([3, 4], 0, &h.light_directions[l], &h.view_directions[v]);
        for c in 0..3 {
            assert!(
                (a[c] - b[c]).abs() <= 1e-5 * (1.0 + a[c].abs()),
                "light {l} view {v}: {a:?} vs {b:?}"
            );
        }
    }
    // Halfway between two lights: within the range of the two samples.
    let (la, lb) = (1usize, 2usize);
    // The midpoint of the edge in the triangulation's projection θ·(cos φ, sin φ).
    let proj = |d: &nalgebra::Vector3<f64>| {
        let rho = d.x.hypot(d.y);
        nalgebra::Vector2::new(d.x, d.y) * (rho.atan2(d.z) / rho)
    };
    let p = (proj(&h.light_directions[la]) + proj(&h.light_directions[lb])) / 2.0;
    let theta = p.norm();
    let mid = nalgebra::Vector3::new(p.x / theta * theta.sin(), p.y / theta * theta.sin(), theta.cos());
    let m = btf.eval_directions([3, 4], 0, &mid, &h.view_directions[0]);
    let (a, b) = (btf.eval([3, 4], 0, la, 0), btf.eval([3, 4], 0, lb, 0));
    eprintln!("interpolated between lights {la} and {lb}: {a:?} / {b:?} → {m:?}");
    for c in 0..3 {
        let (lo, hi) = (a[c].min(b[c]), a[c].max(b[c]));
        assert!(
            m[c] >= lo - 1e-4 && m[c] <= hi + 1e-4,
            "channel {c}: {m:?} outside {a:?}..{b:?}"
        );
    }
}

#[test]
fn box_filtering_aliases_less_than_nearest() {
    // One (light, view) rendered at 4× the resolution: its box-resampled texels are the
    // reference for the texels resampled from the 1× image.
    let rig = Rig::load(&repo("rigs/bonn-dome-151.toml")).unwrap();
    let paint = Paint::preset("silver-metallic").unwrap();
    let config = SimConfig {
        seed: SEED,
        resolution: FULL_RES,
        supersample: SUPERSAMPLE,
        window_samples: [12, 8],
        encoding: ImageEncoding::Png,
    };
    let scene = SimScene::new(rig, &paint, config);
    let grid = TexelGrid {
        texels: TEXELS,
        size_m: PATCH_M,
        center_m: [0.0, 0.0],
    };
    let (view, light) = (7u16, 12u16);
    let fine_cam = cropped_camera(&scene, view, 4);
    let fine = ideal_hdr(&scene, &fine_cam, light, 1);
    let reference = paintdome::btf::residual::ViewGeometry::new(fine_cam, grid, "4×")
        .unwrap()
        .resample(&fine, Filter::Box);
    let cam = cropped_camera(&scene, view, 1);
    let coarse = ideal_hdr(&scene, &cam, light, SUPERSAMPLE);
    let g = paintdome::btf::residual::ViewGeometry::new(cam, grid, "1×").unwrap();
    let err = |f: Filter| {
        let v = g.resample(&coarse, f);
        let (mut e, mut n) = (0f64, 0f64);
        for (a, b) in v.iter().zip(&reference) {
            for c in 0..3 {
                e += (f64::from(a[c]) - f64::from(b[c])).powi(2);
                n += f64::from(b[c]).powi(2);
            }
        }
        (e / n).sqrt()
    };
    let (e_box, e_nearest) = (err(Filter::Box), err(Filter::Nearest));
    eprintln!(
        "texels from the 1× image against the 4× reference: box-bilinear {e_box:.4}, nearest {e_nearest:.4} (relative RMS)"
    );
    assert!(e_box < e_nearest, "box {e_box} vs nearest {e_nearest}");
}

#[test]
fn the_stage_reads_the_fitted_paint_and_writes_the_session_btf() {
    let fx = flip_flop();
    std::fs::create_dir_all(fx.session.join("fit")).unwrap();
    // The stage's defaults (128 texels over 1.2 cm) need a patch the crops contain, and
    // they do: only the texel count differs from the other tests.
    std::fs::write(fx.session.join("fit/paint.toml"), fx.paint.to_toml()).unwrap();
    let summary = compress_stage(&fx.session).unwrap();
    eprintln!("stage: {summary}");
    let btf = BtfFile::open(&fx.session.join("btf/paint.btf")).unwrap();
    assert_eq!(btf.texels(), 128);
    assert_eq!(btf.levels(), 8);
    assert!(fx.session.join("btf/report.json").is_file());
    // A missing paint is an error that names the file.
    let e = compress_stage(&silver().session).unwrap_err();
    assert!(e.to_string().contains("paint.toml"), "{e}");
}

/// The benchmark of `paintdome bench btf`, from the test binary (`cargo test --test pipeline
/// btf::bench -- --ignored --nocapture`): 151 views of 16384 × 453 at k = 25, and numpy.
#[test]
#[ignore]
fn bench_per_view_pca_at_the_bonn_size() {
    let tmp = tempfile::tempdir().unwrap();
    let report = paintdome::btf::bench::run(
        &paintdome::btf::bench::BenchOptions {
            views: 151,
            texels: 16384,
            k: 25,
            method_views: 3,
            numpy_script: Some(repo("benches/btf_numpy.py")),
            python: "python3".into(),
        },
        tmp.path(),
    )
    .unwrap();
    for line in report.lines {
        eprintln!("{line}");
    }
}
