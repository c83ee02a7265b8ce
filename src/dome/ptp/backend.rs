//! The PTP dome: [`PtpDome`] implements [`Dome`] over one [`PtpClient`] per camera, on any
//! transport (USB, PTP/IP, the in-memory loopback).
//!
//! # Cameras and rig positions
//!
//! Each device is matched to its rig position by serial, never by port path or bus address,
//! which change when a device re-enumerates (docs/hardware.md, "Cameras and rig positions"): the
//! USB iSerialNumber where the transport has one, else the DeviceInfo's SerialNumber. Rig
//! positions without a device are [`CameraHealth::Offline`] and answer
//! [`DomeError::Disconnected`].
//!
//! # Exposure
//!
//! The flash quantity has no standard PTP property (ISO 15740's property list has none), so
//! the rig's `vendor_profile` selects one ([`ExposureControls::for_profile`]):
//!
//! | profile | flash-quantity property | FQ0, FQ1, FQ2 |
//! |---|---|---|
//! | `nikon` | FlashModeManualPower 0xD16D, UINT8 (libgphoto2 ptp.h `PTP_DPC_NIKON_FlashModeManualPower`) | 0 Full, 1 1/2, 2 1/4 (then 3 1/8, 4 1/16, 5 1/32; libgphoto2 `config.c`) |
//! | `canon-powershot` | FlashCompensation 0xD020, UINT8 (ptp.h `PTP_DPC_CANON_FlashCompensation`) | 0x18 0 EV, 0x20 −1 EV, 0x28 −2 EV (then 0x30 −3 EV), in the code table of `canon_expcompensation` in `config.c` |
//! | `canon-eos` | none mapped | EOS bodies set properties with SetDevicePropValueEx 0x9110 and report them through GetEvent 0x9116, not through 0x1016; 0x910F is the remote-release operation |
//! | `generic` | none: standard PTP has no such property | only FQ0 |
//!
//! Each step halves the flash output (1 EV), which is the order the paper's loops need
//! (FQ2 darkest); the real ratios are calibrated, never trusted (radiometry). The
//! PowerShot encoding is taken from libgphoto2's exposure-compensation table (libgphoto2
//! lists 0xD020 beside 0xD01F without a table of its own): check it on the camera with
//! `gphoto2 --get-config` before a measurement. A Nikon Speedlight-less body and a
//! PowerShot in manual flash mode may ignore these properties.
//!
//! ISO is ExposureIndex 0x500F (UINT16, the ISO number) for every profile. PowerShots
//! also have ISOSpeed 0xD01C (`PTP_DPC_CANON_ISOSpeed`, UINT16: 0x40 ISO50, 0x48 100,
//! 0x50 200, 0x58 400, 0x60 800, 0x68 1600, libgphoto2 `canon_isospeed`), which is not
//! used.
//!
//! A profile without a mapping refuses FQ≠0 with an error that says so; a mapping can be
//! supplied in [`PtpDomeConfig::controls`] once checked against a camera.
//!
//! # The shot model, and its limits
//!
//! - [`arm`](Dome::arm): FlashMode 0x500C Off, then InitiateOpenCapture (0x101C): the
//!   shutter opens and stays open.
//! - [`fire_flash`](Dome::fire_flash)`(F)`: on camera F, FlashMode Fill, then
//!   TerminateOpenCapture. The camera fires its flash as the shutter closes (rear-curtain
//!   sync) and every shutter still open sees it. A camera F that is not armed (its frame of
//!   the shot was taken on an earlier try) takes a complete InitiateCapture instead, whose
//!   frame is deleted.
//! - [`expose_dark`](Dome::expose_dark): TerminateOpenCapture on every armed camera with
//!   the flash still off: the LED frames of a geometric calibration, taken in darkness.
//! - [`fetch_frame`](Dome::fetch_frame)`(c)`: TerminateOpenCapture with the flash off (F's
//!   capture is already closed), wait for ObjectAdded and CaptureComplete, GetObjectInfo,
//!   GetObject, DeleteObject.
//!
//! # Trigger skew
//!
//! Every shot is measured ([`TriggerSkew`]), on the host's monotonic clock:
//!
//! - *arm spread*: from the first to the last armed camera whose InitiateOpenCapture was
//!   confirmed (its OK response received), i.e. the window in which the shutters opened,
//!   with the earliest and latest camera named;
//! - *flash lead*: from that last confirmation to the flash trigger (TerminateOpenCapture,
//!   or InitiateCapture for a flash camera that is not armed, sent to the flash camera).
//!   Every shutter was confirmed open before the flash when the shot exists at all;
//! - *flash confirmation*: from the trigger to the flash camera's CaptureComplete, an upper
//!   bound on when the flash fired.
//!
//! Each shot's skew is logged (`tracing` info, target `paintdome::dome::ptp::backend`) and
//! kept: [`PtpDome::last_trigger_skew`], [`PtpDome::trigger_skew_summary`].
//!
//! This is the model the simulated [`CameraResponder`](super::responder::CameraResponder)
//! implements. It is sound only when every shutter is open before the flash fires and
//! stays open through it: software triggering does not synchronise shutters (a PTP trigger
//! has 0.3–1.2 s of latency, a working figure with no published source: docs/hardware.md,
//! "The shot"), which is why the exposure is held open across the flash instead of being
//! triggered with it. On real hardware it needs cameras that support InitiateOpenCapture
//! (bulb) over PTP, in a dark dome, so that the open time adds only dark signal. The consumer compacts of the Bonn dome do not offer it; they would
//! need timed long exposures started ahead of the flash (Canon remote release
//! 0x9008/0x901A, EOS 0x910F), which this backend does not implement: `arm` refuses a
//! camera without InitiateOpenCapture, naming the operation.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, SystemTime};

use serde::Serialize;
use tokio::time::Instant;
use tracing::{debug, info, warn};

use super::client::{PtpClient, PtpError};
use super::codec::{
    DataType, DevicePropDesc, FlashMode, ObjectFormat, ObjectHandle, OperationCode, PropForm, PropValue,
    PropertyCode, TransactionId,
};
use super::transport::{PtpTransport, TransportError};
use crate::dome::{
    CameraHealth, CameraStatus, Dome, DomeError, ExposureSetting, Frame, ImageEncoding, Operation,
};
use crate::plan::{CameraId, FlashId};
use crate::rig::{Rig, VendorProfile};

/// Nikon FlashModeManualPower (libgphoto2 ptp.h `PTP_DPC_NIKON_FlashModeManualPower`).
pub const NIKON_FLASH_MODE_MANUAL_POWER: PropertyCode = PropertyCode(0xD16D);
/// Canon FlashMode (libgphoto2 ptp.h `PTP_DPC_CANON_FlashMode`); named, not mapped.
pub const CANON_FLASH_MODE: PropertyCode = PropertyCode(0xD00A);
/// Canon PowerShot FlashCompensation (libgphoto2 ptp.h `PTP_DPC_CANON_FlashCompensation`).
pub const CANON_FLASH_COMPENSATION: PropertyCode = PropertyCode(0xD020);
/// Canon exposure-compensation codes for 0 EV, −1 EV, −2 EV, −3 EV (libgphoto2 config.c
/// `canon_expcompensation`).
pub const CANON_COMPENSATION_0_TO_MINUS_3_EV: [u8; 4] = [0x18, 0x20, 0x28, 0x30];

/// How a profile sets the flash quantity: one property, one value per step.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FlashQuantityControl {
    pub property: PropertyCode,
    /// `values[k]` is FQk; all of one data type.
    pub values: Vec<PropValue>,
}

impl FlashQuantityControl {
    /// The value that selects step `step`.
    pub fn value(&self, step: u8) -> Option<&PropValue> {
        self.values.get(usize::from(step))
    }

    /// The step a value selects.
    pub fn step_of(&self, value: &PropValue) -> Option<u8> {
        let i = self.values.iter().position(|v| v == value)?;
        u8::try_from(i).ok()
    }

    pub fn data_type(&self) -> Option<DataType> {
        self.values.first().map(PropValue::data_type)
    }

    /// The property as a camera offering these steps would describe it, at full power: for
    /// simulated cameras.
    pub fn descriptor(&self) -> Option<DevicePropDesc> {
        let first = self.values.first()?.clone();
        Some(DevicePropDesc {
            code: self.property,
            data_type: first.data_type(),
            writable: true,
            factory_default: first.clone(),
            current: first,
            form: PropForm::Enumeration(self.values.clone()),
        })
    }
}

/// The PTP properties a profile sets an exposure through.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExposureControls {
    /// ISO, as UINT16.
    pub iso: PropertyCode,
    /// Flash quantity; `None`: only FQ0 (full power) can be had.
    pub flash_quantity: Option<FlashQuantityControl>,
}

impl ExposureControls {
    /// The mapping of the module docs' table.
    pub fn for_profile(profile: VendorProfile) -> ExposureControls {
        let flash_quantity = match profile {
            VendorProfile::Nikon => Some(FlashQuantityControl {
                property: NIKON_FLASH_MODE_MANUAL_POWER,
                values: (0..=5).map(PropValue::UInt8).collect(),
            }),
            VendorProfile::CanonPowershot => Some(FlashQuantityControl {
                property: CANON_FLASH_COMPENSATION,
                values: CANON_COMPENSATION_0_TO_MINUS_3_EV
                    .into_iter()
                    .map(PropValue::UInt8)
                    .collect(),
            }),
            VendorProfile::CanonEos | VendorProfile::Generic => None,
        };
        ExposureControls {
            iso: PropertyCode::EXPOSURE_INDEX,
            flash_quantity,
        }
    }
}

/// How a [`PtpDome`] drives its cameras.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PtpDomeConfig {
    /// Exposure controls per profile; a profile missing here uses
    /// [`ExposureControls::for_profile`].
    pub controls: HashMap<VendorProfile, ExposureControls>,
}

impl Default for PtpDomeConfig {
    fn default() -> PtpDomeConfig {
        let profiles = [
            VendorProfile::CanonPowershot,
            VendorProfile::CanonEos,
            VendorProfile::Nikon,
            VendorProfile::Generic,
        ];
        PtpDomeConfig {
            controls: profiles
                .into_iter()
                .map(|p| (p, ExposureControls::for_profile(p)))
                .collect(),
        }
    }
}

/// A connected camera, before it is matched to a rig position.
pub struct AttachedCamera<T> {
    /// The USB iSerialNumber, where the transport has one; it takes precedence over the
    /// DeviceInfo serial.
    pub usb_serial: Option<String>,
    /// A client with its session open and DeviceInfo read ([`PtpClient::open`]).
    pub client: PtpClient<T>,
}

impl<T> AttachedCamera<T> {
    pub fn new(client: PtpClient<T>) -> AttachedCamera<T> {
        AttachedCamera {
            usb_serial: None,
            client,
        }
    }
}

/// Cameras that could not be placed.
#[derive(Debug, thiserror::Error)]
pub enum AssembleError {
    #[error("device {index} has no serial: no USB serial given and no DeviceInfo read")]
    NoSerial { index: usize },
    #[error("two devices report serial {serial:?}")]
    DuplicateSerial { serial: String },
}

/// How the devices were matched to the rig.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Assembly {
    /// Serials of devices that are at no rig position (left unused).
    pub unknown_serials: Vec<String>,
    /// Rig positions without a device.
    pub missing: Vec<CameraId>,
}

/// The per-camera state behind its lock.
struct Device<T> {
    client: PtpClient<T>,
    /// The setting read back after the last set_exposure.
    setting: Option<ExposureSetting>,
    /// FlashMode as last set (saves a transaction per shot).
    flash_mode: Option<FlashMode>,
    /// The open capture started by arm.
    open: Option<TransactionId>,
    /// The flash count when this camera was armed.
    armed_at: Option<u64>,
    /// The capture this camera's own flash closed, waiting for fetch_frame.
    closed: Option<ClosedCapture>,
}

/// An exposure that has ended.
struct ClosedCapture {
    objects: Vec<ObjectHandle>,
    /// Flashes fired between arm and close.
    flashes_seen: u64,
    /// The last flash fired before the close.
    last: Option<FlashId>,
    /// Closed by [`Dome::expose_dark`]: no flash may have fired.
    dark: bool,
}

struct Position<T> {
    camera: CameraId,
    serial: String,
    profile: VendorProfile,
    controls: ExposureControls,
    health: Mutex<CameraHealth>,
    device: Option<tokio::sync::Mutex<Device<T>>>,
}

#[derive(Default)]
struct FlashLog {
    /// Flashes fired so far.
    fired: u64,
    last: Option<FlashId>,
    /// The instant each camera's open capture was confirmed since the last flash.
    arms: Vec<(CameraId, Instant)>,
    /// The skew of every shot so far (the newest [`SKEW_HISTORY`]), and the summary of all.
    skews: std::collections::VecDeque<TriggerSkew>,
    summary: TriggerSkewSummary,
}

/// How many shots' [`TriggerSkew`]s a [`PtpDome`] keeps.
pub const SKEW_HISTORY: usize = 1024;

/// The trigger skew of one shot (module docs, "Trigger skew").
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TriggerSkew {
    pub flash: FlashId,
    /// Cameras whose open capture was confirmed for this shot.
    pub armed: usize,
    /// The camera confirmed first and last; `None` when no camera was armed.
    pub earliest: Option<CameraId>,
    pub latest: Option<CameraId>,
    /// From the first to the last confirmation.
    pub arm_spread: Duration,
    /// From the last confirmation to the flash trigger.
    pub flash_lead: Duration,
    /// From the trigger to the flash camera's CaptureComplete.
    pub flash_confirmation: Duration,
}

/// Trigger skews over every shot of a dome.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TriggerSkewSummary {
    pub shots: u64,
    pub max_arm_spread: Duration,
    /// The latest camera of the shot with the largest arm spread.
    pub max_arm_spread_latest: Option<CameraId>,
    /// Sum of the arm spreads, for the mean.
    pub total_arm_spread: Duration,
    /// The shortest flash lead seen: how close a flash came to a shutter still opening.
    pub min_flash_lead: Option<Duration>,
    pub max_flash_confirmation: Duration,
}

impl TriggerSkewSummary {
    pub fn mean_arm_spread(&self) -> Duration {
        match u32::try_from(self.shots) {
            Ok(n) if n > 0 => self.total_arm_spread / n,
            _ => Duration::ZERO,
        }
    }

    fn add(&mut self, skew: &TriggerSkew) {
        self.shots += 1;
        if skew.arm_spread >= self.max_arm_spread {
            self.max_arm_spread = skew.arm_spread;
            self.max_arm_spread_latest = skew.latest;
        }
        self.total_arm_spread += skew.arm_spread;
        self.min_flash_lead = Some(
            self.min_flash_lead
                .map_or(skew.flash_lead, |m| m.min(skew.flash_lead)),
        );
        self.max_flash_confirmation = self.max_flash_confirmation.max(skew.flash_confirmation);
    }
}

impl TriggerSkew {
    /// The skew of a shot from its arm confirmations, the trigger and the confirmation.
    fn measure(
        flash: FlashId,
        arms: &[(CameraId, Instant)],
        trigger: Instant,
        confirmed: Instant,
    ) -> TriggerSkew {
        let earliest = arms.iter().min_by_key(|(_, t)| *t);
        let latest = arms.iter().max_by_key(|(_, t)| *t);
        let arm_spread = match (earliest, latest) {
            (Some((_, a)), Some((_, b))) => b.saturating_duration_since(*a),
            _ => Duration::ZERO,
        };
        TriggerSkew {
            flash,
            armed: arms.len(),
            earliest: earliest.map(|(c, _)| *c),
            latest: latest.map(|(c, _)| *c),
            arm_spread,
            flash_lead: latest.map_or(Duration::ZERO, |(_, t)| trigger.saturating_duration_since(*t)),
            flash_confirmation: confirmed.saturating_duration_since(trigger),
        }
    }
}

/// A dome of PTP cameras; see the module docs.
pub struct PtpDome<T> {
    positions: Vec<Position<T>>,
    flashes: Mutex<FlashLog>,
}

fn lock<X>(m: &Mutex<X>) -> MutexGuard<'_, X> {
    // Each update under these locks is one assignment: a poisoned lock is consistent.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A PTP failure as the Dome reports it, naming the camera.
fn dome_error(camera: CameraId, operation: Operation, e: PtpError) -> DomeError {
    match e {
        PtpError::Timeout { .. } => DomeError::Timeout { camera, operation },
        PtpError::Busy { .. } => DomeError::Busy { camera, operation },
        PtpError::Transport {
            source: TransportError::Disconnected,
            ..
        } => DomeError::Disconnected { camera },
        e => DomeError::Device {
            camera,
            operation,
            reason: e.to_string(),
        },
    }
}

fn device_error(camera: CameraId, operation: Operation, reason: impl Into<String>) -> DomeError {
    DomeError::Device {
        camera,
        operation,
        reason: reason.into(),
    }
}

fn encoding_of(format: ObjectFormat) -> Option<ImageEncoding> {
    match format {
        ObjectFormat::EXIF_JPEG => Some(ImageEncoding::Jpeg),
        ObjectFormat::PNG => Some(ImageEncoding::Png),
        _ => None,
    }
}

impl<T: PtpTransport> Device<T> {
    async fn set_flash_mode(&mut self, mode: FlashMode) -> Result<(), PtpError> {
        if self.flash_mode != Some(mode) {
            self.client
                .set_device_prop_value(PropertyCode::FLASH_MODE, &PropValue::UInt16(mode.0))
                .await?;
            self.flash_mode = Some(mode);
        }
        Ok(())
    }

    /// Closes an open capture and deletes what it stored; best effort.
    async fn discard_open_capture(&mut self) {
        if let Some(open) = self.open.take() {
            let closed = async {
                self.client.terminate_open_capture(open).await?;
                self.client.wait_for_capture(open).await
            }
            .await;
            match closed {
                Ok(capture) => self.delete_all(&capture.objects).await,
                Err(e) => warn!(error = %e, "could not close a stale open capture"),
            }
        }
        if let Some(closed) = self.closed.take() {
            self.delete_all(&closed.objects).await;
        }
        self.armed_at = None;
    }

    async fn delete_all(&mut self, objects: &[ObjectHandle]) {
        for &object in objects {
            if let Err(e) = self.client.delete_object(object).await {
                warn!(error = %e, object = object.0, "could not delete an object");
            }
        }
    }
}

impl<T: PtpTransport> PtpDome<T> {
    /// Places each camera at the rig position whose `usb.serial` it reports. Devices at no
    /// position are listed in the [`Assembly`] and dropped.
    pub fn assemble(
        rig: &Rig,
        cameras: Vec<AttachedCamera<T>>,
        config: PtpDomeConfig,
    ) -> Result<(PtpDome<T>, Assembly), AssembleError> {
        let mut by_serial: HashMap<String, PtpClient<T>> = HashMap::new();
        for (index, attached) in cameras.into_iter().enumerate() {
            let serial = attached
                .usb_serial
                .clone()
                .or_else(|| attached.client.device_info().map(|i| i.serial_number.clone()))
                .ok_or(AssembleError::NoSerial { index })?;
            if by_serial.contains_key(&serial) {
                return Err(AssembleError::DuplicateSerial { serial });
            }
            by_serial.insert(serial, attached.client);
        }
        let mut assembly = Assembly::default();
        let positions = rig
            .cameras
            .iter()
            .map(|spec| {
                let camera = CameraId(spec.id);
                let client = by_serial.remove(&spec.usb.serial);
                if client.is_none() {
                    assembly.missing.push(camera);
                }
                let controls = config
                    .controls
                    .get(&spec.vendor_profile)
                    .cloned()
                    .unwrap_or_else(|| ExposureControls::for_profile(spec.vendor_profile));
                Position {
                    camera,
                    serial: spec.usb.serial.clone(),
                    profile: spec.vendor_profile,
                    controls,
                    health: Mutex::new(match client {
                        Some(_) => CameraHealth::Ok,
                        None => CameraHealth::Offline,
                    }),
                    device: client.map(|client| {
                        tokio::sync::Mutex::new(Device {
                            client,
                            setting: None,
                            flash_mode: None,
                            open: None,
                            armed_at: None,
                            closed: None,
                        })
                    }),
                }
            })
            .collect();
        assembly.unknown_serials = by_serial.into_keys().collect();
        assembly.unknown_serials.sort();
        Ok((
            PtpDome {
                positions,
                flashes: Mutex::new(FlashLog::default()),
            },
            assembly,
        ))
    }

    fn position(&self, camera: CameraId) -> Result<&Position<T>, DomeError> {
        self.positions
            .get(usize::from(camera.0))
            .ok_or(DomeError::NoSuchCamera { camera })
    }

    /// The device at a position, locked.
    async fn device(
        &self,
        camera: CameraId,
    ) -> Result<(&Position<T>, tokio::sync::MutexGuard<'_, Device<T>>), DomeError> {
        let position = self.position(camera)?;
        let device = position
            .device
            .as_ref()
            .ok_or(DomeError::Disconnected { camera })?;
        Ok((position, device.lock().await))
    }

    /// Records the outcome of a device operation in the camera's health.
    fn note<R>(position: &Position<T>, result: Result<R, DomeError>) -> Result<R, DomeError> {
        if let Err(e) = &result {
            let health = match e {
                DomeError::Disconnected { .. } => CameraHealth::Failed {
                    reason: e.to_string(),
                },
                DomeError::NotArmed { .. } | DomeError::NoSuchCamera { .. } => return result,
                _ => CameraHealth::Degraded {
                    reason: e.to_string(),
                },
            };
            *lock(&position.health) = health;
        }
        result
    }

    async fn set_exposure_on(
        position: &Position<T>,
        device: &mut Device<T>,
        setting: ExposureSetting,
    ) -> Result<ExposureSetting, DomeError> {
        let camera = position.camera;
        let op = Operation::SetExposure;
        let fq = setting.flash_quantity;
        let flash_value = match (&position.controls.flash_quantity, fq) {
            (None, 0) => None,
            (None, _) => {
                return Err(device_error(
                    camera,
                    op,
                    format!(
                        "vendor profile {} has no flash-quantity property: FQ{fq} cannot be set, only \
                         FQ0 (full power); see the profile table in dome::ptp::backend",
                        position.profile
                    ),
                ));
            }
            (Some(control), _) => Some(control.value(fq).cloned().ok_or_else(|| {
                device_error(
                    camera,
                    op,
                    format!(
                        "FQ{fq} is beyond the {} flash-quantity steps of profile {}",
                        control.values.len(),
                        position.profile
                    ),
                )
            })?),
        };
        device.setting = None;
        let iso = position.controls.iso;
        let client = &mut device.client;
        let e = |e| dome_error(camera, op, e);
        client
            .set_device_prop_value(iso, &PropValue::UInt16(setting.iso))
            .await
            .map_err(e)?;
        let applied_iso = match client.device_prop_value(iso, DataType::UInt16).await.map_err(e)? {
            PropValue::UInt16(v) => v,
            other => return Err(device_error(camera, op, format!("ISO read back as {other:?}"))),
        };
        let mut applied_fq = 0;
        if let (Some(control), Some(value)) = (&position.controls.flash_quantity, flash_value) {
            client
                .set_device_prop_value(control.property, &value)
                .await
                .map_err(e)?;
            let data_type = value.data_type();
            let now = client
                .device_prop_value(control.property, data_type)
                .await
                .map_err(e)?;
            applied_fq = control.step_of(&now).ok_or_else(|| {
                device_error(
                    camera,
                    op,
                    format!("flash quantity read back as {now:?}, which is no step of the profile"),
                )
            })?;
        }
        let applied = ExposureSetting {
            exposure_loop: setting.exposure_loop,
            flash_quantity: applied_fq,
            iso: applied_iso,
        };
        device.setting = Some(applied);
        Ok(applied)
    }

    async fn arm_on(&self, position: &Position<T>, device: &mut Device<T>) -> Result<(), DomeError> {
        let camera = position.camera;
        let op = Operation::Arm;
        if device.setting.is_none() {
            return Err(device_error(camera, op, "no exposure set"));
        }
        let can_open = device
            .client
            .device_info()
            .is_some_and(|i| i.supports(OperationCode::INITIATE_OPEN_CAPTURE));
        if !can_open {
            return Err(device_error(
                camera,
                op,
                "the camera cannot hold its shutter open: it lacks InitiateOpenCapture (0x101C), \
                 and timed remote-release exposures are not implemented",
            ));
        }
        device.discard_open_capture().await;
        let e = |e| dome_error(camera, op, e);
        device.set_flash_mode(FlashMode::OFF).await.map_err(e)?;
        let armed_at = lock(&self.flashes).fired;
        let open = device.client.initiate_open_capture().await.map_err(e)?;
        let confirmed = Instant::now();
        {
            let mut log = lock(&self.flashes);
            log.arms.retain(|(c, _)| *c != camera);
            log.arms.push((camera, confirmed));
        }
        device.open = Some(open);
        device.armed_at = Some(armed_at);
        debug!(%camera, tid = open.0, "armed");
        Ok(())
    }

    async fn fire_on(&self, flash: FlashId, device: &mut Device<T>) -> Result<(), DomeError> {
        let failed = |reason: String| DomeError::Flash { flash, reason };
        device
            .set_flash_mode(FlashMode::FILL)
            .await
            .map_err(|e| failed(e.to_string()))?;
        let trigger = Instant::now();
        match device.open.take() {
            Some(open) => {
                let closed = async {
                    device.client.terminate_open_capture(open).await?;
                    device.client.wait_for_capture(open).await
                }
                .await;
                let capture = closed.map_err(|e| failed(e.to_string()))?;
                let fired = self.log_flash(flash, trigger);
                device.closed = Some(ClosedCapture {
                    objects: capture.objects,
                    flashes_seen: device.armed_at.map_or(0, |at| fired.saturating_sub(at)),
                    last: Some(flash),
                    dark: false,
                });
            }
            None => {
                let capture = device.client.capture().await.map_err(|e| failed(e.to_string()))?;
                self.log_flash(flash, trigger);
                device.delete_all(&capture.objects).await;
            }
        }
        Ok(())
    }

    /// Counts a flash that fired (triggered at `trigger`, confirmed now) and records the
    /// shot's trigger skew; returns the count.
    fn log_flash(&self, flash: FlashId, trigger: Instant) -> u64 {
        let confirmed = Instant::now();
        let mut log = lock(&self.flashes);
        log.fired += 1;
        log.last = Some(flash);
        let arms = std::mem::take(&mut log.arms);
        let skew = TriggerSkew::measure(flash, &arms, trigger, confirmed);
        info!(
            flash = flash.0,
            armed = skew.armed,
            earliest = ?skew.earliest.map(|c| c.0),
            latest = ?skew.latest.map(|c| c.0),
            arm_spread_ms = skew.arm_spread.as_secs_f64() * 1e3,
            flash_lead_ms = skew.flash_lead.as_secs_f64() * 1e3,
            flash_confirmation_ms = skew.flash_confirmation.as_secs_f64() * 1e3,
            "trigger skew"
        );
        log.summary.add(&skew);
        if log.skews.len() == SKEW_HISTORY {
            log.skews.pop_front();
        }
        log.skews.push_back(skew);
        log.fired
    }

    /// The trigger skew of the last shot that fired.
    pub fn last_trigger_skew(&self) -> Option<TriggerSkew> {
        lock(&self.flashes).skews.back().cloned()
    }

    /// The trigger skews of the newest shots (at most [`SKEW_HISTORY`]), oldest first.
    pub fn trigger_skews(&self) -> Vec<TriggerSkew> {
        lock(&self.flashes).skews.iter().cloned().collect()
    }

    /// Trigger skews over every shot so far.
    pub fn trigger_skew_summary(&self) -> TriggerSkewSummary {
        lock(&self.flashes).summary.clone()
    }

    /// The flashes seen since `armed_at`, and the last of them, as of now.
    fn flashes_since(&self, armed_at: Option<u64>) -> (u64, Option<FlashId>) {
        let log = lock(&self.flashes);
        (armed_at.map_or(0, |at| log.fired.saturating_sub(at)), log.last)
    }

    async fn fetch_on(&self, position: &Position<T>, device: &mut Device<T>) -> Result<Frame, DomeError> {
        let camera = position.camera;
        let op = Operation::FetchFrame;
        let e = |e| dome_error(camera, op, e);
        let closed = match (device.closed.take(), device.open.take()) {
            (Some(closed), _) => closed,
            (None, Some(open)) => {
                device.client.terminate_open_capture(open).await.map_err(e)?;
                let objects = device.client.wait_for_capture(open).await.map_err(e)?.objects;
                let (flashes_seen, last) = self.flashes_since(device.armed_at);
                ClosedCapture {
                    objects,
                    flashes_seen,
                    last,
                    dark: false,
                }
            }
            (None, None) => return Err(DomeError::NotArmed { camera }),
        };
        device.armed_at = None;
        let ClosedCapture {
            objects,
            flashes_seen,
            last,
            dark,
        } = closed;
        let flash = match (flashes_seen, last) {
            (0, _) if dark => FlashId::NONE,
            (n, _) if dark => {
                device.delete_all(&objects).await;
                return Err(device_error(
                    camera,
                    op,
                    format!("{n} flashes fired during the dark exposure"),
                ));
            }
            (1, Some(flash)) => flash,
            (0, _) | (_, None) => {
                device.delete_all(&objects).await;
                return Err(DomeError::NotArmed { camera });
            }
            (n, _) => {
                device.delete_all(&objects).await;
                return Err(device_error(
                    camera,
                    op,
                    format!("the exposure saw {n} flashes since it was armed"),
                ));
            }
        };
        let Some(&object) = objects.first() else {
            return Err(DomeError::BadImage {
                camera,
                reason: "the capture stored no object".into(),
            });
        };
        let result = async {
            let info = device.client.object_info(object).await.map_err(e)?;
            let encoding = encoding_of(info.object_format).ok_or_else(|| DomeError::BadImage {
                camera,
                reason: format!("object format {} is neither JPEG nor PNG", info.object_format),
            })?;
            let bytes = device.client.get_object(object).await.map_err(e)?;
            if info.compressed_size != u32::MAX && bytes.len() as u64 != u64::from(info.compressed_size) {
                return Err(DomeError::BadImage {
                    camera,
                    reason: format!(
                        "{} bytes received, ObjectInfo says {}",
                        bytes.len(),
                        info.compressed_size
                    ),
                });
            }
            Ok((encoding, bytes))
        }
        .await;
        device.delete_all(&objects).await;
        let (encoding, bytes) = result?;
        let applied = device
            .setting
            .ok_or_else(|| device_error(camera, op, "no exposure set"))?;
        Ok(Frame {
            camera,
            flash,
            applied,
            timestamp: SystemTime::now(),
            encoding,
            bytes,
        })
    }
}

impl<T: PtpTransport + 'static> Dome for PtpDome<T> {
    fn cameras(&self) -> Vec<CameraStatus> {
        self.positions
            .iter()
            .map(|p| CameraStatus {
                camera: p.camera,
                serial: p.serial.clone(),
                health: lock(&p.health).clone(),
            })
            .collect()
    }

    async fn set_exposure(
        &self,
        camera: CameraId,
        setting: ExposureSetting,
    ) -> Result<ExposureSetting, DomeError> {
        let (position, mut device) = self.device(camera).await?;
        let result = Self::set_exposure_on(position, &mut device, setting).await;
        Self::note(position, result)
    }

    async fn arm(&self, camera: CameraId) -> Result<(), DomeError> {
        let (position, mut device) = self.device(camera).await?;
        let result = self.arm_on(position, &mut device).await;
        Self::note(position, result)
    }

    async fn fire_flash(&self, flash: FlashId) -> Result<(), DomeError> {
        let camera = CameraId(flash.0);
        let (position, mut device) = match self.device(camera).await {
            Ok(d) => d,
            Err(e) => {
                return Err(DomeError::Flash {
                    flash,
                    reason: e.to_string(),
                });
            }
        };
        let result = self.fire_on(flash, &mut device).await;
        Self::note(position, result)
    }

    async fn fetch_frame(&self, camera: CameraId) -> Result<Frame, DomeError> {
        let (position, mut device) = self.device(camera).await?;
        let result = self.fetch_on(position, &mut device).await;
        Self::note(position, result)
    }

    /// Closes every armed camera's exposure with no flash fired: `arm` set FlashMode Off,
    /// so TerminateOpenCapture ends the exposure dark. Each frame reports
    /// [`FlashId::NONE`].
    async fn expose_dark(&self) -> Result<(), DomeError> {
        let op = Operation::ExposeDark;
        let mut first_error = None;
        for position in &self.positions {
            let Some(device) = &position.device else {
                continue;
            };
            let mut device = device.lock().await;
            let Some(open) = device.open.take() else {
                continue;
            };
            let camera = position.camera;
            let result = async {
                device.client.terminate_open_capture(open).await?;
                device.client.wait_for_capture(open).await
            }
            .await
            .map_err(|e| dome_error(camera, op, e));
            let (flashes_seen, last) = self.flashes_since(device.armed_at);
            match Self::note(position, result) {
                Ok(capture) => {
                    device.closed = Some(ClosedCapture {
                        objects: capture.objects,
                        flashes_seen,
                        last,
                        dark: true,
                    });
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    async fn reset(&self, camera: CameraId) -> Result<(), DomeError> {
        let (position, mut device) = self.device(camera).await?;
        if let Err(e) = device.client.close().await {
            debug!(%camera, error = %e, "CloseSession before a reset failed");
        }
        device.setting = None;
        device.flash_mode = None;
        device.open = None;
        device.armed_at = None;
        device.closed = None;
        let result = device
            .client
            .connect()
            .await
            .map(drop)
            .map_err(|e| dome_error(camera, Operation::Reset, e));
        if result.is_ok() {
            *lock(&position.health) = CameraHealth::Ok;
        }
        Self::note(position, result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_table() {
        let nikon = ExposureControls::for_profile(VendorProfile::Nikon);
        assert_eq!(nikon.iso, PropertyCode(0x500F));
        let fq = nikon.flash_quantity.unwrap();
        assert_eq!(fq.property, PropertyCode(0xD16D));
        assert_eq!(fq.value(0), Some(&PropValue::UInt8(0)), "full power");
        assert_eq!(fq.value(2), Some(&PropValue::UInt8(2)), "1/4");
        assert_eq!(fq.value(6), None);
        assert_eq!(fq.step_of(&PropValue::UInt8(4)), Some(4));
        assert_eq!(fq.step_of(&PropValue::UInt16(4)), None, "wrong type");
        let desc = fq.descriptor().unwrap();
        assert_eq!(desc.data_type, DataType::UInt8);
        assert!(desc.allows(&PropValue::UInt8(5)));
        assert!(!desc.allows(&PropValue::UInt8(6)));
        let canon = ExposureControls::for_profile(VendorProfile::CanonPowershot);
        assert_eq!(canon.iso, PropertyCode(0x500F));
        let fq = canon.flash_quantity.unwrap();
        assert_eq!(fq.property, PropertyCode(0xD020));
        assert_eq!(fq.value(0), Some(&PropValue::UInt8(0x18)), "0 EV");
        assert_eq!(fq.value(1), Some(&PropValue::UInt8(0x20)), "-1 EV");
        assert_eq!(fq.value(2), Some(&PropValue::UInt8(0x28)), "-2 EV");
        assert_eq!(fq.step_of(&PropValue::UInt8(0x28)), Some(2));
        assert_eq!(fq.step_of(&PropValue::UInt8(0x19)), None, "no step");
        for profile in [VendorProfile::Generic, VendorProfile::CanonEos] {
            let c = ExposureControls::for_profile(profile);
            assert_eq!(c.iso, PropertyCode::EXPOSURE_INDEX);
            assert_eq!(c.flash_quantity, None, "{profile}");
        }
    }

    #[test]
    fn errors_name_the_camera() {
        let camera = CameraId(7);
        let op = Operation::FetchFrame;
        let timeout = PtpError::Timeout {
            operation: OperationCode::GET_OBJECT,
            phase: super::super::client::Phase::DataIn,
        };
        assert_eq!(
            dome_error(camera, op, timeout),
            DomeError::Timeout {
                camera,
                operation: op
            }
        );
        let gone = PtpError::Transport {
            operation: OperationCode::GET_OBJECT,
            phase: super::super::client::Phase::DataIn,
            source: TransportError::Disconnected,
        };
        assert_eq!(dome_error(camera, op, gone), DomeError::Disconnected { camera });
        let refused = PtpError::Response {
            operation: OperationCode::GET_OBJECT,
            code: super::super::codec::ResponseCode::INVALID_OBJECT_HANDLE,
        };
        let e = dome_error(camera, op, refused);
        assert!(
            e.to_string().starts_with("camera C007: fetch frame failed"),
            "{e}"
        );
    }
}
