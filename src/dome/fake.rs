//! A fake dome for unit tests: instant, deterministic frames and scripted faults.
//!
//! Each frame is a real PNG whose pixels are a deterministic function of (camera, flash,
//! loop), so tests can check that the right frame landed in the right place; or, for
//! overhead benchmarks, one precomputed PNG per camera. Faults are queued per camera and
//! operation with [`FakeDome::inject`] and consumed one per call.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;
use std::time::SystemTime;

use super::*;

/// A fault to return instead of doing an operation.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Fault {
    Timeout,
    Busy,
    BadImage,
    Disconnected,
}

#[derive(Default)]
struct CameraState {
    setting: Option<ExposureSetting>,
    armed: bool,
    /// The flash that fired while this camera was armed.
    exposed_to: Option<FlashId>,
    failed: bool,
}

#[derive(Default)]
struct State {
    cameras: Vec<CameraState>,
    faults: HashMap<(CameraId, Operation), VecDeque<Fault>>,
    calls: HashMap<Operation, usize>,
}

/// An in-memory dome of `n` cameras.
pub struct FakeDome {
    state: Mutex<State>,
    size: (u32, u32),
    /// One frame per camera, delivered for every shot, if set.
    precomputed: Option<Vec<Vec<u8>>>,
}

impl FakeDome {
    /// Frames of `width × height` noise pixels, generated per shot.
    pub fn new(cameras: u16, width: u32, height: u32) -> FakeDome {
        let state = State {
            cameras: (0..cameras).map(|_| CameraState::default()).collect(),
            ..State::default()
        };
        FakeDome {
            state: Mutex::new(state),
            size: (width, height),
            precomputed: None,
        }
    }

    /// As [`FakeDome::new`], but every shot delivers the same precomputed frame per
    /// camera: a backend with no cost of its own, for measuring engine overhead.
    pub fn precomputed(cameras: u16, width: u32, height: u32) -> FakeDome {
        let mut d = FakeDome::new(cameras, width, height);
        let setting = ExposureSetting {
            exposure_loop: LoopId(0),
            flash_quantity: 0,
            iso: 50,
        };
        d.precomputed = Some(
            (0..cameras)
                .map(|c| FakeDome::frame_bytes(CameraId(c), FlashId(0), setting, width, height))
                .collect(),
        );
        d
    }

    /// Queues `count` faults for the next calls of `operation` on `camera`.
    pub fn inject(&self, camera: CameraId, operation: Operation, fault: Fault, count: usize) {
        let mut s = self.state.lock().unwrap();
        let q = s.faults.entry((camera, operation)).or_default();
        q.extend(std::iter::repeat_n(fault, count));
    }

    /// How many times an operation was called, over all cameras.
    pub fn calls(&self, operation: Operation) -> usize {
        self.state
            .lock()
            .unwrap()
            .calls
            .get(&operation)
            .copied()
            .unwrap_or(0)
    }

    /// The PNG the fake delivers for a frame: xorshift noise seeded by the frame's ids.
    pub fn frame_bytes(
        camera: CameraId,
        flash: FlashId,
        setting: ExposureSetting,
        width: u32,
        height: u32,
    ) -> Vec<u8> {
        let seed = u64::from(camera.0) << 32 | u64::from(flash.0) << 8 | u64::from(setting.exposure_loop.0);
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let img = image::RgbImage::from_fn(width, height, |_, _| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            image::Rgb([(x >> 24) as u8, (x >> 32) as u8, (x >> 40) as u8])
        });
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .expect("encoding a PNG in memory cannot fail");
        out
    }

    fn enter(&self, camera: CameraId, op: Operation) -> Result<std::sync::MutexGuard<'_, State>, DomeError> {
        let mut s = self.state.lock().unwrap();
        *s.calls.entry(op).or_default() += 1;
        if usize::from(camera.0) >= s.cameras.len() {
            return Err(DomeError::NoSuchCamera { camera });
        }
        if s.cameras[usize::from(camera.0)].failed && op != Operation::Reset {
            return Err(DomeError::Disconnected { camera });
        }
        if let Some(fault) = s.faults.get_mut(&(camera, op)).and_then(VecDeque::pop_front) {
            return Err(match fault {
                Fault::Timeout => DomeError::Timeout {
                    camera,
                    operation: op,
                },
                Fault::Busy => DomeError::Busy {
                    camera,
                    operation: op,
                },
                Fault::BadImage => DomeError::BadImage {
                    camera,
                    reason: "truncated image data".into(),
                },
                Fault::Disconnected => {
                    s.cameras[usize::from(camera.0)].failed = true;
                    DomeError::Disconnected { camera }
                }
            });
        }
        Ok(s)
    }
}

impl Dome for FakeDome {
    fn cameras(&self) -> Vec<CameraStatus> {
        let s = self.state.lock().unwrap();
        s.cameras
            .iter()
            .enumerate()
            .map(|(i, c)| CameraStatus {
                camera: CameraId(i as u16),
                serial: format!("FAKE-{i:03}"),
                health: if c.failed {
                    CameraHealth::Failed {
                        reason: "disconnected".into(),
                    }
                } else {
                    CameraHealth::Ok
                },
            })
            .collect()
    }

    async fn set_exposure(
        &self,
        camera: CameraId,
        setting: ExposureSetting,
    ) -> Result<ExposureSetting, DomeError> {
        let mut s = self.enter(camera, Operation::SetExposure)?;
        s.cameras[usize::from(camera.0)].setting = Some(setting);
        Ok(setting)
    }

    async fn arm(&self, camera: CameraId) -> Result<(), DomeError> {
        let mut s = self.enter(camera, Operation::Arm)?;
        let c = &mut s.cameras[usize::from(camera.0)];
        c.armed = true;
        c.exposed_to = None;
        Ok(())
    }

    async fn fire_flash(&self, flash: FlashId) -> Result<(), DomeError> {
        let mut s = self.state.lock().unwrap();
        *s.calls.entry(Operation::FireFlash).or_default() += 1;
        if usize::from(flash.0) >= s.cameras.len() {
            return Err(DomeError::Flash {
                flash,
                reason: "no such flash".into(),
            });
        }
        for c in s.cameras.iter_mut().filter(|c| c.armed) {
            c.armed = false;
            c.exposed_to = Some(flash);
        }
        Ok(())
    }

    async fn fetch_frame(&self, camera: CameraId) -> Result<Frame, DomeError> {
        let mut s = self.enter(camera, Operation::FetchFrame)?;
        let c = &mut s.cameras[usize::from(camera.0)];
        let (Some(flash), Some(setting)) = (c.exposed_to.take(), c.setting) else {
            return Err(DomeError::NotArmed { camera });
        };
        Ok(Frame {
            camera,
            flash,
            applied: setting,
            timestamp: SystemTime::now(),
            encoding: ImageEncoding::Png,
            bytes: match &self.precomputed {
                Some(frames) => frames[usize::from(camera.0)].clone(),
                None => FakeDome::frame_bytes(camera, flash, setting, self.size.0, self.size.1),
            },
        })
    }

    async fn reset(&self, camera: CameraId) -> Result<(), DomeError> {
        let mut s = self.enter(camera, Operation::Reset)?;
        s.cameras[usize::from(camera.0)] = CameraState::default();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setting() -> ExposureSetting {
        ExposureSetting {
            exposure_loop: LoopId(1),
            flash_quantity: 1,
            iso: 50,
        }
    }

    #[tokio::test]
    async fn a_shot_delivers_one_frame_per_armed_camera() {
        let dome = FakeDome::new(3, 8, 6);
        for c in 0..3 {
            dome.set_exposure(CameraId(c), setting()).await.unwrap();
            dome.arm(CameraId(c)).await.unwrap();
        }
        dome.fire_flash(FlashId(2)).await.unwrap();
        let f = dome.fetch_frame(CameraId(1)).await.unwrap();
        assert_eq!(
            (f.camera, f.flash, f.applied),
            (CameraId(1), FlashId(2), setting())
        );
        let img = image::load_from_memory(&f.bytes).unwrap();
        assert_eq!((img.width(), img.height()), (8, 6));
        // The frame is consumed: a second fetch without a new shot fails.
        assert_eq!(
            dome.fetch_frame(CameraId(1)).await,
            Err(DomeError::NotArmed { camera: CameraId(1) })
        );
    }

    #[tokio::test]
    async fn injected_faults_are_consumed_in_order_and_reset_recovers() {
        let dome = FakeDome::new(2, 4, 4);
        dome.inject(CameraId(0), Operation::Arm, Fault::Busy, 1);
        dome.inject(CameraId(0), Operation::Arm, Fault::Disconnected, 1);
        let busy = dome.arm(CameraId(0)).await.unwrap_err();
        assert!(busy.is_transient());
        assert!(busy.to_string().contains("camera C000"));
        assert!(!dome.arm(CameraId(0)).await.unwrap_err().is_transient());
        assert!(matches!(dome.cameras()[0].health, CameraHealth::Failed { .. }));
        assert!(dome.arm(CameraId(0)).await.is_err());
        dome.reset(CameraId(0)).await.unwrap();
        dome.arm(CameraId(0)).await.unwrap();
        assert_eq!(dome.calls(Operation::Arm), 4);
    }
}
