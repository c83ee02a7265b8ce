//! The simulated dome: a synthetic paint sample rendered as the real cameras would see it.
//!
//! - [`truth`]: the ground truth (true cameras, flashes, sensors), drawn from a seed.
//! - [`flakes`]: the glitter lobes realised as flakes under the clear coat.
//! - [`render`]: one camera's view of one flash shot, as linear radiance.
//! - [`sensor`]: response curve, black level, noise, ISO gain, 8-bit output, encoding.
//! - [`led`]: the 11×11 LED calibration board seen in darkness.
//! - [`image`]: linear radiance images, the renderer's output and the sensor's input.
//!
//! [`SimDome`] puts them behind the [`Dome`](super::Dome) trait. Everything is
//! deterministic from the seed: a frame depends only on (seed, camera, flash, loop), not on
//! the order or concurrency of the calls.

use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use super::{CameraHealth, CameraStatus, Dome, DomeError, ExposureSetting, Frame, ImageEncoding, Operation};
use crate::geometry::Pose;
use crate::model::Paint;
use crate::plan::{CameraId, FlashId};
use crate::rig::Rig;
use crate::rig::target::LedTarget;

pub mod flakes;
pub mod image;
pub mod led;
pub mod render;
pub mod sensor;
pub mod truth;

use flakes::FlakeField;
use render::{FlashEmitter, ShotScene};
use truth::SimTruth;

/// How the simulator renders.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Seeds the truth, the flakes and the noise.
    pub seed: u64,
    /// Output frame size (w, h); intrinsics scale from the rig's sensor size.
    pub resolution: (u32, u32),
    /// Rays per pixel along each axis.
    pub supersample: u32,
    /// Flash window grid for sharp gloss lobes.
    pub window_samples: [u32; 2],
    pub encoding: ImageEncoding,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            seed: 1,
            resolution: (256, 192),
            supersample: 3,
            window_samples: [12, 8],
            encoding: ImageEncoding::Png,
        }
    }
}

/// A rendering failure of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("camera {camera}: no such camera in rig {rig}")]
    NoSuchCamera { camera: u16, rig: String },
    #[error("flash {flash}: no such flash in rig {rig}")]
    NoSuchFlash { flash: u16, rig: String },
    #[error("camera {camera}: {source}")]
    Sensor {
        camera: u16,
        source: sensor::SensorError,
    },
}

/// The immutable part of a simulated dome, shared with rendering tasks.
pub struct SimScene {
    pub rig: Rig,
    pub truth: SimTruth,
    pub flakes: Option<FlakeField>,
    pub config: SimConfig,
}

impl SimScene {
    /// Draws the truth and the flake field.
    pub fn new(rig: Rig, paint: &Paint, config: SimConfig) -> SimScene {
        let truth = SimTruth::generate(&rig, paint, config.seed);
        let flakes = FlakeField::generate(&truth.paint, rig.sample.size_m, config.seed);
        SimScene {
            rig,
            truth,
            flakes,
            config,
        }
    }

    /// The true camera at position `camera`.
    fn camera_truth(&self, camera: u16) -> Result<&truth::CameraTruth, SimError> {
        self.truth
            .cameras
            .get(usize::from(camera))
            .ok_or_else(|| SimError::NoSuchCamera {
                camera,
                rig: self.rig.name.clone(),
            })
    }

    /// Linear radiance seen by `camera` when `flash` fires at flash-quantity step `fq`.
    pub fn radiance(&self, camera: u16, flash: u16, fq: u8) -> Result<image::LinearImage, SimError> {
        let cam = self.camera_truth(camera)?;
        let flash_cam = self.truth.cameras.get(usize::from(flash));
        let flash_truth = self.truth.flashes.get(usize::from(flash));
        let (Some(fc), Some(ft)) = (flash_cam, flash_truth) else {
            return Err(SimError::NoSuchFlash {
                flash,
                rig: self.rig.name.clone(),
            });
        };
        let scene = ShotScene {
            camera: cam.camera_model(Some(self.config.resolution)),
            flash: FlashEmitter::from_truth(fc, ft, fq),
            paint: &self.truth.paint,
            flakes: self.flakes.as_ref(),
            sample_size_m: self.rig.sample.size_m,
            standards: &self.rig.standards,
            supersample: self.config.supersample,
            window_samples: self.config.window_samples,
        };
        Ok(scene.render())
    }

    /// The 8-bit frame `camera` delivers for a shot: radiance through its sensor, with noise
    /// seeded by (seed, camera, flash, loop).
    pub fn frame(
        &self,
        camera: u16,
        flash: u16,
        fq: u8,
        setting: &ExposureSetting,
    ) -> Result<::image::RgbImage, SimError> {
        let radiance = self.radiance(camera, flash, fq)?;
        let sensor = &self.truth.cameras[usize::from(camera)].sensor;
        let noise_seed = frame_seed(self.config.seed, camera, flash, setting.exposure_loop.0);
        sensor
            .expose(&radiance, setting.iso, noise_seed)
            .map_err(|source| SimError::Sensor { camera, source })
    }
}

/// The noise seed of one frame: SplitMix64 finalisation of the packed ids.
pub fn frame_seed(seed: u64, camera: u16, flash: u16, exposure_loop: u8) -> u64 {
    let mut z = seed ^ (u64::from(camera) << 40 | u64::from(flash) << 16 | u64::from(exposure_loop));
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[derive(Clone, Default)]
struct CameraState {
    setting: Option<ExposureSetting>,
    armed: bool,
    /// The flash and its flash-quantity step that fired while armed.
    exposed_to: Option<(FlashId, u8)>,
}

/// The simulated dome as a [`Dome`] backend.
pub struct SimDome {
    scene: Arc<SimScene>,
    state: Mutex<Vec<CameraState>>,
    /// The LED target and where it stands (board → world), if it is in the dome.
    board: Mutex<Option<(LedTarget, Pose)>>,
}

impl SimDome {
    pub fn new(rig: Rig, paint: &Paint, config: SimConfig) -> SimDome {
        let n = rig.cameras.len();
        SimDome {
            scene: Arc::new(SimScene::new(rig, paint, config)),
            state: Mutex::new(vec![CameraState::default(); n]),
            board: Mutex::new(None),
        }
    }

    pub fn scene(&self) -> &Arc<SimScene> {
        &self.scene
    }

    /// Puts the LED target into the dome at `board_to_world` (or takes it out): what a lab
    /// operator does by hand between the dark exposures of a geometric calibration.
    pub fn place_board(&self, board: Option<(LedTarget, Pose)>) {
        *self.board.lock().expect("sim board lock") = board;
    }

    fn with_camera<T>(
        &self,
        camera: CameraId,
        f: impl FnOnce(&mut CameraState) -> Result<T, DomeError>,
    ) -> Result<T, DomeError> {
        let mut s = self.state.lock().expect("sim state lock");
        let c = s
            .get_mut(usize::from(camera.0))
            .ok_or(DomeError::NoSuchCamera { camera })?;
        f(c)
    }
}

impl Dome for SimDome {
    fn cameras(&self) -> Vec<CameraStatus> {
        self.scene
            .rig
            .cameras
            .iter()
            .map(|c| CameraStatus {
                camera: CameraId(c.id),
                serial: c.usb.serial.clone(),
                health: CameraHealth::Ok,
            })
            .collect()
    }

    async fn set_exposure(
        &self,
        camera: CameraId,
        setting: ExposureSetting,
    ) -> Result<ExposureSetting, DomeError> {
        let sensor = &self
            .scene
            .truth
            .cameras
            .get(usize::from(camera.0))
            .ok_or(DomeError::NoSuchCamera { camera })?
            .sensor;
        if let Err(e) = sensor.iso_gain(setting.iso) {
            return Err(DomeError::Device {
                camera,
                operation: Operation::SetExposure,
                reason: e.to_string(),
            });
        }
        let flashes = &self.scene.truth.flashes[usize::from(camera.0)];
        if usize::from(setting.flash_quantity) >= flashes.quantity_ratio.len() {
            return Err(DomeError::Device {
                camera,
                operation: Operation::SetExposure,
                reason: format!("flash quantity FQ{} is not available", setting.flash_quantity),
            });
        }
        self.with_camera(camera, |c| {
            c.setting = Some(setting);
            Ok(setting)
        })
    }

    async fn arm(&self, camera: CameraId) -> Result<(), DomeError> {
        self.with_camera(camera, |c| {
            if c.setting.is_none() {
                return Err(DomeError::Device {
                    camera,
                    operation: Operation::Arm,
                    reason: "no exposure set".into(),
                });
            }
            c.armed = true;
            c.exposed_to = None;
            Ok(())
        })
    }

    async fn fire_flash(&self, flash: FlashId) -> Result<(), DomeError> {
        let mut s = self.state.lock().expect("sim state lock");
        let fq = s
            .get(usize::from(flash.0))
            .ok_or(DomeError::Flash {
                flash,
                reason: "no such flash".into(),
            })?
            .setting
            .map(|st| st.flash_quantity)
            .ok_or(DomeError::Flash {
                flash,
                reason: "its camera has no exposure set".into(),
            })?;
        for c in s.iter_mut().filter(|c| c.armed) {
            c.armed = false;
            c.exposed_to = Some((flash, fq));
        }
        Ok(())
    }

    async fn fetch_frame(&self, camera: CameraId) -> Result<Frame, DomeError> {
        let (flash, fq, setting) = self.with_camera(camera, |c| match (c.exposed_to.take(), c.setting) {
            (Some((flash, fq)), Some(setting)) => Ok((flash, fq, setting)),
            _ => Err(DomeError::NotArmed { camera }),
        })?;
        let scene = Arc::clone(&self.scene);
        let encoding = scene.config.encoding;
        let board = if flash == FlashId::NONE {
            self.board.lock().expect("sim board lock").clone()
        } else {
            None
        };
        let rendered = tokio::task::spawn_blocking(move || {
            let img = if flash == FlashId::NONE {
                scene.dark_frame(camera.0, board.as_ref(), setting.iso)
            } else {
                scene.frame(camera.0, flash.0, fq, &setting)
            }
            .map_err(|e| e.to_string())?;
            sensor::encode(&img, encoding).map_err(|e| e.to_string())
        })
        .await;
        let bytes = match rendered {
            Ok(Ok(bytes)) => bytes,
            Ok(Err(reason)) => {
                return Err(DomeError::Device {
                    camera,
                    operation: Operation::FetchFrame,
                    reason,
                });
            }
            Err(join) => {
                return Err(DomeError::Device {
                    camera,
                    operation: Operation::FetchFrame,
                    reason: format!("render task failed: {join}"),
                });
            }
        };
        Ok(Frame {
            camera,
            flash,
            applied: setting,
            timestamp: SystemTime::now(),
            encoding,
            bytes,
        })
    }

    async fn reset(&self, camera: CameraId) -> Result<(), DomeError> {
        self.with_camera(camera, |c| {
            *c = CameraState::default();
            Ok(())
        })
    }

    async fn expose_dark(&self) -> Result<(), DomeError> {
        let mut s = self.state.lock().expect("sim state lock");
        for c in s.iter_mut().filter(|c| c.armed) {
            c.armed = false;
            c.exposed_to = Some((FlashId::NONE, 0));
        }
        Ok(())
    }
}

impl SimScene {
    /// Renders every camera's frame of one shot and writes them as encoded images under
    /// `dir`, named like a session's frames (`loop2/L017/C003.png`). Returns the paths.
    pub fn write_shot(
        &self,
        exposure_loop: u8,
        flash: u16,
        dir: &std::path::Path,
    ) -> Result<Vec<std::path::PathBuf>, WriteShotError> {
        use crate::plan::{FrameId, LoopId, ShotId};
        let l = self
            .rig
            .loops
            .get(usize::from(exposure_loop))
            .ok_or(WriteShotError::NoSuchLoop { exposure_loop })?;
        let setting = ExposureSetting::from_loop(l);
        let mut paths = Vec::new();
        for cam in &self.rig.cameras {
            let img = self.frame(cam.id, flash, l.flash_quantity, &setting)?;
            let id = FrameId {
                shot: ShotId {
                    exposure_loop: LoopId(exposure_loop),
                    flash: FlashId(flash),
                },
                camera: CameraId(cam.id),
            };
            let path = dir.join(format!("{id}.{}", self.config.encoding.extension()));
            let bytes = sensor::encode(&img, self.config.encoding).map_err(|source| SimError::Sensor {
                camera: cam.id,
                source,
            })?;
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|source| WriteShotError::Io {
                    path: parent.to_path_buf(),
                    source,
                })?;
            }
            std::fs::write(&path, bytes).map_err(|source| WriteShotError::Io {
                path: path.clone(),
                source,
            })?;
            paths.push(path);
        }
        Ok(paths)
    }
}

/// Full-scale signal of a full-brightness LED spot at ISO50: bright, and unclipped.
pub const LED_EXPOSURE: f64 = 0.6;

impl SimScene {
    /// The 8-bit frame `camera` delivers of the LED board at `board_to_world`, seen in
    /// darkness (no flash) at `iso`; noise seeded by (seed, camera).
    pub fn led_frame(
        &self,
        camera: u16,
        target: &crate::rig::target::LedTarget,
        board_to_world: &crate::geometry::Pose,
        iso: u16,
    ) -> Result<::image::RgbImage, SimError> {
        let cam = self.camera_truth(camera)?;
        let model = cam.camera_model(Some(self.config.resolution));
        let mut radiance =
            led::render_led_board(target, board_to_world, &model, self.config.supersample.max(4));
        let scale = (LED_EXPOSURE / target.radiance) as f32;
        for p in &mut radiance.pixels {
            for c in p.iter_mut() {
                *c *= scale;
            }
        }
        cam.sensor
            .expose(
                &radiance,
                iso,
                frame_seed(self.config.seed, camera, u16::MAX, u8::MAX),
            )
            .map_err(|source| SimError::Sensor { camera, source })
    }

    /// The frame of a dark exposure: the LED board if one stands in the dome, else
    /// nothing but sensor noise and black level.
    pub fn dark_frame(
        &self,
        camera: u16,
        board: Option<&(LedTarget, Pose)>,
        iso: u16,
    ) -> Result<::image::RgbImage, SimError> {
        if let Some((target, pose)) = board {
            return self.led_frame(camera, target, pose, iso);
        }
        let cam = self.camera_truth(camera)?;
        let (w, h) = self.config.resolution;
        cam.sensor
            .expose(
                &image::LinearImage::new(w, h),
                iso,
                frame_seed(self.config.seed, camera, u16::MAX, u8::MAX),
            )
            .map_err(|source| SimError::Sensor { camera, source })
    }

    /// Renders `shots` shots (every camera, flashes 0, 1, …, loop = the last) through
    /// sensor and encoder and reports the throughput.
    pub fn bench(&self, shots: u16) -> Result<BenchReport, SimError> {
        let lp = self.rig.loops.last().expect("a validated rig has loops").clone();
        let setting = ExposureSetting::from_loop(&lp);
        let start = std::time::Instant::now();
        let mut frames = 0usize;
        let mut bytes = 0usize;
        for flash in 0..shots {
            let flash = flash % self.rig.cameras.len() as u16;
            for cam in &self.rig.cameras {
                let img = self.frame(cam.id, flash, lp.flash_quantity, &setting)?;
                bytes += sensor::encode(&img, self.config.encoding)
                    .map_err(|source| SimError::Sensor {
                        camera: cam.id,
                        source,
                    })?
                    .len();
                frames += 1;
            }
        }
        Ok(BenchReport {
            frames,
            seconds: start.elapsed().as_secs_f64(),
            encoded_bytes: bytes,
        })
    }
}

/// Simulator throughput.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchReport {
    pub frames: usize,
    pub seconds: f64,
    pub encoded_bytes: usize,
}

impl BenchReport {
    pub fn frames_per_second(&self) -> f64 {
        self.frames as f64 / self.seconds
    }
}

/// Why `write_shot` failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteShotError {
    #[error("exposure loop {exposure_loop} is not in the rig")]
    NoSuchLoop { exposure_loop: u8 },
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}
