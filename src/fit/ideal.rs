//! A synthetic session with ideal radiometry: HDR files written straight from the
//! simulator's noise-free radiance ([`SimScene::radiance`]) for chosen (camera, flash)
//! pairs, bypassing the 8-bit sensor, the response calibration and the merge. The values
//! have the units of the radiometry output (BRDF in sr⁻¹): per channel
//! `Ψ = L / (I_f·c_f) / G_file`, with I_f and c_f the flash's true intensity and colour
//! (what white balance against the standards estimates) and `G_file` the nominal
//! point-flash geometry of the pixel's plane point, as the merge stores it without a
//! geometric calibration (the fit divides out whichever G the file holds).
//!
//! With [`calibration_from_truth`], the geometric calibration equals the true cameras, so
//! the fit is tested alone.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Point2;
use rayon::prelude::*;

use super::FitError;
use crate::calibration::file::{CALIBRATION_FORMAT_VERSION, CalibrationFile, CameraRecord};
use crate::calibration::geometric::CalibrationStage;
use crate::capture::{self, BackendSpec, CameraFailurePolicy, Session};
use crate::dome::sim::SimScene;
use crate::radiometry::hdr::{HdrFile, write_hdr};
use crate::radiometry::merge::hdr_path;
use crate::radiometry::standards::irradiance_factor;

/// The simulator's true cameras as a calibration file.
pub fn calibration_from_truth(scene: &SimScene) -> CalibrationFile {
    CalibrationFile {
        format_version: CALIBRATION_FORMAT_VERSION,
        rig: scene.rig.name.clone(),
        target: "simulator truth".into(),
        stage: CalibrationStage::PerCameraIntrinsics,
        rms_px: 0.0,
        point_count: 0,
        cameras: scene
            .truth
            .cameras
            .iter()
            .map(|c| CameraRecord {
                id: c.id,
                resolution_px: c.sensor_px,
                intrinsics: c.intrinsics,
                rotation: c.rotation,
                center_m: c.position_m,
                rms_px: 0.0,
                point_count: 0,
            })
            .collect(),
    }
}

/// The HDR file of one pair with ideal radiometry.
pub fn ideal_hdr(scene: &SimScene, camera: u16, flash: u16) -> Result<HdrFile, FitError> {
    let radiance = scene
        .radiance(camera, flash, 0)
        .map_err(|e| FitError::Optimiser(format!("simulator: {e}")))?;
    let model = scene.truth.cameras[usize::from(camera)].camera_model(Some(scene.config.resolution));
    let ft = &scene.truth.flashes[usize::from(flash)];
    let (w, h) = (radiance.width, radiance.height);
    let n = (w * h) as usize;
    let mut rgb = vec![[0.0f32; 3]; n];
    let mut valid = vec![[0u32; 3]; n];
    let mut flash_geometry = vec![0.0f32; n];
    for i in 0..n {
        let (x, y) = ((i % w as usize) as f64, (i / w as usize) as f64);
        let Some(p) = model.sample_point(&Point2::new(x, y)) else {
            continue;
        };
        let Some(g) = irradiance_factor(&scene.rig, flash, &p) else {
            continue;
        };
        for (c, v) in rgb[i].iter_mut().enumerate() {
            *v = (f64::from(radiance.pixels[i][c]) / (ft.intensity_fq0 * ft.colour_rgb[c]) / g) as f32;
        }
        valid[i] = [1; 3];
        flash_geometry[i] = g as f32;
    }
    let attributes = BTreeMap::from([
        ("camera".to_string(), camera.to_string()),
        ("flash".to_string(), flash.to_string()),
        ("loops".to_string(), "0".to_string()),
        ("units".to_string(), "brdf-per-sr".to_string()),
        (
            "session".to_string(),
            "ideal radiometry (simulator radiance)".to_string(),
        ),
    ]);
    Ok(HdrFile {
        width: w,
        height: h,
        rgb,
        valid,
        flash_geometry,
        attributes,
    })
}

/// Creates a session in `dir` (manifest with the scene's rig) and writes the HDR files
/// of `pairs` under `dir/HDR`, and, if `with_calibration`, the true cameras as
/// `dir/calibration/geometric.toml`.
pub fn write_ideal_session(
    dir: &Path,
    scene: &SimScene,
    paint: &str,
    pairs: &[(u16, u16)],
    with_calibration: bool,
) -> Result<(), FitError> {
    let backend = BackendSpec::Sim {
        seed: scene.config.seed,
        resolution: [scene.config.resolution.0, scene.config.resolution.1],
        supersample: scene.config.supersample,
    };
    let manifest = capture::new_manifest(
        scene.rig.clone(),
        paint,
        "ideal radiometry",
        backend,
        CameraFailurePolicy::Stop,
    );
    Session::create(dir, manifest)?;
    if with_calibration {
        let cal_dir = crate::capture::session::SessionLayout::new(dir).calibration_dir();
        std::fs::create_dir_all(&cal_dir).map_err(|source| FitError::Io {
            path: cal_dir.clone(),
            source,
        })?;
        calibration_from_truth(scene).save(&cal_dir.join("geometric.toml"))?;
    }
    let hdr_dir = crate::capture::session::SessionLayout::new(dir).hdr_dir();
    pairs.par_iter().try_for_each(|&(c, f)| {
        let file = ideal_hdr(scene, c, f)?;
        write_hdr(&hdr_path(&hdr_dir, c, f), &file)?;
        Ok(())
    })
}
