//! The simulator's ground truth: everything the pipeline must recover, drawn from a seed.
//!
//! The true cameras deviate from the rig's nominal ones (a few mm, a few tenths of a
//! degree, about 1 % in focal length); each flash's energy, colour and flash-quantity
//! ratios sit a few percent off nominal; each sensor has its own response, gains and black
//! levels ([`SensorTruth`]). [`SimTruth::to_toml`] writes it all to the file that
//! `paintdome sim truth` produces (format in README.md, "Simulator ground truth").

use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::sensor::SensorTruth;
use crate::geometry::{CameraModel, Intrinsics, Pose};
use crate::model::Paint;
use crate::rig::{ExposureLoop, Rig};

/// The truth file format version.
pub const TRUTH_FORMAT_VERSION: u32 = 1;

/// Radiant intensity of a flash at FQ0 along its axis, in the simulator's units (with
/// sensitivity 1, a Lambertian white at 1 m on the flash axis reads ρ·I/π of full scale
/// at ISO50). Chosen so that the 96.9 % standard sits near 6 % of full scale at FQ0/ISO50
/// and 50 % at FQ0/ISO400, and the sharpest gloss highlight stays unclipped at FQ2/ISO50.
pub const FLASH_INTENSITY_FQ0: f64 = 0.2;

/// Ranges of the deviations from nominal, all uniform.
pub mod deviation {
    /// Camera centre, per axis, metres.
    pub const POSITION_M: f64 = 0.003;
    /// Camera orientation, per rotation-vector component, degrees.
    pub const ROTATION_DEG: f64 = 0.3;
    /// Focal length, relative.
    pub const FOCAL: f64 = 0.01;
    /// Principal point, pixels at full resolution.
    pub const PRINCIPAL_PX: f64 = 8.0;
    /// Added to the nominal k1 and k2.
    pub const K1: f64 = 0.01;
    pub const K2: f64 = 0.005;
    /// Flash window centre, per axis, metres.
    pub const FLASH_OFFSET_M: f64 = 0.001;
    /// Flash intensity, relative.
    pub const FLASH_INTENSITY: f64 = 0.04;
    /// Flash colour, per channel before normalising to mean 1.
    pub const FLASH_COLOUR: f64 = 0.03;
    /// Each flash-quantity step's energy ratio, relative.
    pub const FLASH_QUANTITY: f64 = 0.03;
}

/// One camera as it really is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTruth {
    pub id: u16,
    /// True projection centre, metres.
    pub position_m: [f64; 3],
    /// True world-from-camera rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// True intrinsics at full sensor resolution.
    pub intrinsics: Intrinsics,
    pub sensor_px: [u32; 2],
    /// True flash window centre in the camera frame, metres.
    pub flash_offset_m: [f64; 3],
    pub flash_window_m: [f64; 2],
    pub sensor: SensorTruth,
}

impl CameraTruth {
    pub fn pose(&self) -> Pose {
        Pose::from_row_major(&self.rotation, self.position_m)
    }

    /// The true camera read out at `resolution` (w, h), or at full resolution.
    pub fn camera_model(&self, resolution: Option<(u32, u32)>) -> CameraModel {
        let full = (self.sensor_px[0], self.sensor_px[1]);
        let (w, h) = resolution.unwrap_or(full);
        CameraModel {
            pose: self.pose(),
            intrinsics: self.intrinsics.scaled(full, (w, h)),
            width_px: w,
            height_px: h,
        }
    }
}

/// One flash as it really is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlashTruth {
    pub id: u16,
    /// Radiant intensity along the flash axis at FQ0; the window emits as a Lambertian.
    pub intensity_fq0: f64,
    /// Relative colour, mean 1.
    pub colour_rgb: [f64; 3],
    /// Energy at each flash-quantity step relative to FQ0; index = step.
    pub quantity_ratio: Vec<f64>,
}

/// A reflectance standard's true reflectance (the rig's certified value).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandardTruth {
    pub name: String,
    pub reflectance: f64,
}

/// The whole ground truth of one simulated dome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimTruth {
    pub format_version: u32,
    pub seed: u64,
    pub rig: String,
    pub paint: Paint,
    /// The rig's loops with their nominal exposures.
    pub loops: Vec<ExposureLoop>,
    pub standards: Vec<StandardTruth>,
    pub cameras: Vec<CameraTruth>,
    pub flashes: Vec<FlashTruth>,
}

fn uniform(rng: &mut ChaCha8Rng, half_range: f64) -> f64 {
    (rng.random::<f64>() * 2.0 - 1.0) * half_range
}

/// Nominal energy of each flash-quantity step relative to FQ0, from the rig's loops: a
/// loop's nominal exposure divided by its ISO gain (nominally ISO / lowest ISO).
pub fn nominal_quantity_ratios(loops: &[ExposureLoop]) -> Vec<f64> {
    let iso_min = loops.iter().map(|l| l.iso).min().unwrap_or(50).max(1);
    let energy = |q: u8| {
        loops
            .iter()
            .find(|l| l.flash_quantity == q)
            .map(|l| l.nominal_relative_exposure / (f64::from(l.iso) / f64::from(iso_min)))
    };
    let max_q = loops.iter().map(|l| l.flash_quantity).max().unwrap_or(0);
    let full = energy(0).unwrap_or(1.0);
    (0..=max_q)
        .map(|q| energy(q).map_or(16f64.powi(-i32::from(q)), |e| e / full))
        .collect()
}

impl SimTruth {
    /// Draws the truth for a rig and paint, deterministically from `seed`. Its paint is
    /// [`Paint::as_simulated`]: a paint without `[flakes]` gets the default flakes the
    /// simulator renders its glitter lobes with.
    pub fn generate(rig: &Rig, paint: &Paint, seed: u64) -> SimTruth {
        let nominal_q = nominal_quantity_ratios(&rig.loops);
        let cameras = rig
            .cameras
            .iter()
            .map(|c| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xCA11_B8A7_0000_0000 ^ u64::from(c.id) << 16);
                let nominal = c.pose();
                let dp = Vector3::from_fn(|_, _| uniform(&mut rng, deviation::POSITION_M));
                let rv = Vector3::from_fn(|_, _| uniform(&mut rng, deviation::ROTATION_DEG).to_radians());
                let rotation = Rotation3::from_scaled_axis(rv) * nominal.rotation;
                let k = c.intrinsics;
                let f = 1.0 + uniform(&mut rng, deviation::FOCAL);
                let intrinsics = Intrinsics {
                    fx_px: k.fx_px * f,
                    fy_px: k.fy_px * f * (1.0 + uniform(&mut rng, 0.001)),
                    cx_px: k.cx_px + uniform(&mut rng, deviation::PRINCIPAL_PX),
                    cy_px: k.cy_px + uniform(&mut rng, deviation::PRINCIPAL_PX),
                    k1: k.k1 + uniform(&mut rng, deviation::K1),
                    k2: k.k2 + uniform(&mut rng, deviation::K2),
                };
                let off = c.flash.offset_m;
                CameraTruth {
                    id: c.id,
                    position_m: (nominal.center + dp).coords.into(),
                    rotation: Pose {
                        rotation,
                        center: nominal.center,
                    }
                    .rotation_rows(),
                    intrinsics,
                    sensor_px: [c.sensor.width_px, c.sensor.height_px],
                    flash_offset_m: off.map(|v| v + uniform(&mut rng, deviation::FLASH_OFFSET_M)),
                    flash_window_m: c.flash.window_m,
                    sensor: SensorTruth::perturbed(seed, c.id),
                }
            })
            .collect();
        let flashes = rig
            .cameras
            .iter()
            .map(|c| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xF1A5_0000_0000_0000 ^ u64::from(c.id) << 16);
                let intensity_fq0 =
                    FLASH_INTENSITY_FQ0 * (1.0 + uniform(&mut rng, deviation::FLASH_INTENSITY));
                let colour = [0; 3].map(|_| 1.0 + uniform(&mut rng, deviation::FLASH_COLOUR));
                let quantity_ratio = nominal_q
                    .iter()
                    .enumerate()
                    .map(|(q, r)| {
                        if q == 0 {
                            1.0
                        } else {
                            r * (1.0 + uniform(&mut rng, deviation::FLASH_QUANTITY))
                        }
                    })
                    .collect();
                FlashTruth {
                    id: c.id,
                    intensity_fq0,
                    colour_rgb: crate::model::normalise_mean(colour),
                    quantity_ratio,
                }
            })
            .collect();
        SimTruth {
            format_version: TRUTH_FORMAT_VERSION,
            seed,
            rig: rig.name.clone(),
            // The paint as rendered: with the flakes that realise its glitter lobes.
            paint: paint.as_simulated(),
            loops: rig.loops.clone(),
            standards: rig
                .standards
                .iter()
                .map(|s| StandardTruth {
                    name: s.name.clone(),
                    reflectance: s.reflectance,
                })
                .collect(),
            cameras,
            flashes,
        }
    }

    /// The true exposure of a loop for one camera and flash, relative to loop 0: the
    /// flash-quantity energy ratio times the sensor's ISO gain ratio.
    pub fn relative_exposure(&self, camera: u16, flash: u16, exposure_loop: u8) -> Option<f64> {
        let l = self.loops.get(usize::from(exposure_loop))?;
        let l0 = self.loops.first()?;
        let f = self.flashes.get(usize::from(flash))?;
        let s = &self.cameras.get(usize::from(camera))?.sensor;
        let e = |l: &ExposureLoop| -> Option<f64> {
            Some(f.quantity_ratio.get(usize::from(l.flash_quantity))? * s.iso_gain(l.iso).ok()?)
        };
        Some(e(l)? / e(l0)?)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the truth serialises to TOML")
    }

    pub fn from_toml(text: &str) -> Result<SimTruth, toml::de::Error> {
        toml::from_str(text)
    }
}
