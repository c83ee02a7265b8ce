//! The hardware trait a capture engine drives, and its backends.
//!
//! A shot is: [`Dome::set_exposure`] on every camera, [`Dome::arm`] every camera, then
//! [`Dome::fire_flash`] once, then [`Dome::fetch_frame`] from every camera. Every per-camera
//! call takes `&self` and returns a `Send` future, so an engine drives all cameras of a
//! shot concurrently. Backends: [`fake::FakeDome`] for unit tests, [`sim`] for the
//! simulated dome; the PTP backends implement the same trait.
//!
//! - [`ptp`]: the PTP wire formats, session client and an in-memory camera.

use std::fmt;
use std::future::Future;
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::plan::{CameraId, FlashId, LoopId};

pub mod fake;
pub mod ptp;
pub mod sim;

/// The exposure of one loop, as the engine asks a camera for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ExposureSetting {
    pub exposure_loop: LoopId,
    /// Flash quantity step of the camera's own flash (0 = full).
    pub flash_quantity: u8,
    pub iso: u16,
}

impl ExposureSetting {
    pub fn from_loop(l: &crate::rig::ExposureLoop) -> ExposureSetting {
        ExposureSetting {
            exposure_loop: LoopId(l.index),
            flash_quantity: l.flash_quantity,
            iso: l.iso,
        }
    }
}

/// How a frame's bytes are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    Png,
    Jpeg,
}

impl ImageEncoding {
    pub fn extension(self) -> &'static str {
        match self {
            ImageEncoding::Png => "png",
            ImageEncoding::Jpeg => "jpg",
        }
    }
}

/// A frame as a camera delivers it, with what the backend knows about how it was taken.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub camera: CameraId,
    pub flash: FlashId,
    /// The settings the camera reports it actually applied.
    pub applied: ExposureSetting,
    pub timestamp: SystemTime,
    pub encoding: ImageEncoding,
    pub bytes: Vec<u8>,
}

/// A camera's state as the backend sees it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "lowercase")]
pub enum CameraHealth {
    /// Answering normally.
    Ok,
    /// Answering, but recently failed and recovered.
    Degraded { reason: String },
    /// Not usable until reset or reconnected.
    Failed { reason: String },
    /// Not connected.
    Offline,
}

/// One camera as enumerated by a backend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraStatus {
    pub camera: CameraId,
    /// The USB serial (or network identity) of the device at this position.
    pub serial: String,
    pub health: CameraHealth,
}

/// A failed hardware operation. Each names the camera (or flash) involved.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DomeError {
    #[error("camera {camera}: {operation} timed out")]
    Timeout { camera: CameraId, operation: Operation },
    #[error("camera {camera}: busy during {operation}")]
    Busy { camera: CameraId, operation: Operation },
    #[error("camera {camera}: bad image: {reason}")]
    BadImage { camera: CameraId, reason: String },
    #[error("camera {camera}: not armed for this shot")]
    NotArmed { camera: CameraId },
    #[error("camera {camera}: disconnected")]
    Disconnected { camera: CameraId },
    #[error("camera {camera}: {operation} failed: {reason}")]
    Device {
        camera: CameraId,
        operation: Operation,
        reason: String,
    },
    #[error("flash {flash}: did not fire: {reason}")]
    Flash { flash: FlashId, reason: String },
    #[error("camera {camera}: no such camera in this dome")]
    NoSuchCamera { camera: CameraId },
    #[error("{operation} is not supported by this backend")]
    Unsupported { operation: Operation },
}

impl DomeError {
    /// Whether retrying the same operation may succeed.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            DomeError::Timeout { .. } | DomeError::Busy { .. } | DomeError::BadImage { .. }
        )
    }
}

/// The operations of [`Dome`], for error messages and fault injection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Operation {
    SetExposure,
    Arm,
    FireFlash,
    FetchFrame,
    Reset,
    ExposeDark,
}

impl fmt::Display for Operation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Operation::SetExposure => "set exposure",
            Operation::Arm => "arm",
            Operation::FireFlash => "fire flash",
            Operation::FetchFrame => "fetch frame",
            Operation::Reset => "reset",
            Operation::ExposeDark => "expose without flash",
        })
    }
}

/// A dome: cameras whose built-in flashes are the light sources.
pub trait Dome: Send + Sync {
    /// Every camera position of the rig, with the device found there and its health.
    fn cameras(&self) -> Vec<CameraStatus>;

    /// Sets ISO and flash quantity on one camera.
    fn set_exposure(
        &self,
        camera: CameraId,
        setting: ExposureSetting,
    ) -> impl Future<Output = Result<ExposureSetting, DomeError>> + Send;

    /// Opens one camera's shutter for the next flash.
    fn arm(&self, camera: CameraId) -> impl Future<Output = Result<(), DomeError>> + Send;

    /// Fires one flash while the armed cameras expose.
    fn fire_flash(&self, flash: FlashId) -> impl Future<Output = Result<(), DomeError>> + Send;

    /// Downloads the frame one camera took during the last flash.
    fn fetch_frame(&self, camera: CameraId) -> impl Future<Output = Result<Frame, DomeError>> + Send;

    /// Resets one camera to a known state (closes and reopens its session).
    fn reset(&self, camera: CameraId) -> impl Future<Output = Result<(), DomeError>> + Send;

    /// Exposes the armed cameras with no flash fired: the frames of the LED target, taken
    /// in darkness. Their frames then report [`FlashId::NONE`].
    fn expose_dark(&self) -> impl Future<Output = Result<(), DomeError>> + Send {
        std::future::ready(Err(DomeError::Unsupported {
            operation: Operation::ExposeDark,
        }))
    }
}
