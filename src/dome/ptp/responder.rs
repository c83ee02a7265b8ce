//! A minimal PTP responder: the camera side of a session, as a synchronous state machine
//! from decoded commands to replies. It knows one storage, its objects, and three
//! standard properties (FlashMode 0x500C, ExposureTime 0x500D, ExposureIndex/ISO 0x500F),
//! plus an optional flash-quantity property.
//!
//! It identifies as a neutral device (VendorExtensionID 0, no vendor manufacturer name), so
//! libgphoto2 would take no vendor code path (it switches on the Manufacturer string,
//! `camlibs/ptp2/library.c`; docs/hardware.md, "PTP/IP"). The
//! [`LoopbackTransport`](super::loopback::LoopbackTransport) and the
//! [`PtpIpServer`](super::ptpip_server::PtpIpServer) put it behind a transport.
//!
//! # The exposure model
//!
//! The shutter and the flash are simulated; light is shared through a [`SharedLight`]
//! that every camera of one simulated dome holds:
//!
//! - InitiateCapture (0x100E) is a complete capture: the shutter opens, the camera's own
//!   flash fires unless FlashMode is Off, the shutter closes.
//! - InitiateOpenCapture (0x101C) opens the shutter and leaves it open (a bulb exposure).
//!   Every flash that fires anywhere on the shared light while it is open is in the frame.
//! - TerminateOpenCapture (0x1018) closes it. Unless FlashMode is Off, the camera fires its
//!   own flash just before the shutter closes (rear-curtain sync), so the flash is in its
//!   own frame and in every other frame still open.
//!
//! Both captures answer at once and then report ObjectAdded, then CaptureComplete, naming
//! the capture's transaction (libgphoto2 times PTP/IP reads out after 2.5 s:
//! `PTPIP_DEFAULT_TIMEOUT_S` 2 + `PTPIP_DEFAULT_TIMEOUT_MS` 500, `camlibs/ptp2`).
//! The frame is rendered by the camera's [`FrameSource`] when the host first asks for
//! the object (GetObjectInfo or GetObject), from the [`Exposure`] recorded at capture.
//! A shutter that is open while a capture is asked for answers DeviceBusy.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};

use super::codec::{
    CodecError, Command, DataType, DeviceInfo, DevicePropDesc, Event, EventCode, FlashMode, ObjectFormat,
    ObjectHandle, ObjectInfo, OperationCode, Params, PropForm, PropValue, PropertyCode, Response,
    ResponseCode, StorageId, StorageInfo, TransactionId, encode_u32_array,
};

/// The responder's only storage.
pub const STORAGE: StorageId = StorageId(0x0001_0001);

/// What the simulated camera reports about itself, and how it is built.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraSpec {
    pub manufacturer: String,
    pub model: String,
    pub serial_number: String,
    /// Bytes of each captured image from the default [`PatternFrames`] source.
    pub image_len: usize,
    /// The id of this camera's flash on the [`SharedLight`] (its rig position).
    pub flash_id: u16,
    /// The flash-quantity property: an enumeration whose k-th value selects step FQk
    /// (0 = full power), or a range whose value is the step; `None`: the flash always
    /// fires at full power.
    pub flash_quantity: Option<DevicePropDesc>,
}

impl Default for CameraSpec {
    fn default() -> CameraSpec {
        CameraSpec {
            manufacturer: "paintdome".to_string(),
            model: "simulated PTP camera".to_string(),
            serial_number: "SIM00001".to_string(),
            image_len: 64 * 1024,
            flash_id: 0,
            flash_quantity: None,
        }
    }
}

/// What the device sends back for one command: an optional data phase, the response, and
/// events to raise afterwards.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reply {
    pub data: Option<Vec<u8>>,
    pub response: Response,
    pub events: Vec<Event>,
}

/// A flash that fired while a shutter was open.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FlashFired {
    /// The flash id (the firing camera's [`CameraSpec::flash_id`]).
    pub flash: u16,
    /// Its flash-quantity step (0 = full power).
    pub quantity: u8,
}

/// An open shutter on a [`SharedLight`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ShutterId(u64);

#[derive(Default)]
struct LightState {
    open: BTreeMap<ShutterId, Vec<FlashFired>>,
    next: u64,
}

/// The light the cameras of one simulated dome share: which shutters are open, and the
/// flashes each has seen. Cloning shares it.
#[derive(Clone, Default)]
pub struct SharedLight(Arc<Mutex<LightState>>);

impl SharedLight {
    pub fn new() -> SharedLight {
        SharedLight::default()
    }

    fn state(&self) -> MutexGuard<'_, LightState> {
        // The state stays consistent under a panic elsewhere: every update is one step.
        self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Opens a shutter.
    pub fn open(&self) -> ShutterId {
        let mut s = self.state();
        let id = ShutterId(s.next);
        s.next += 1;
        s.open.insert(id, Vec::new());
        id
    }

    /// A flash fires: every open shutter sees it.
    pub fn fire(&self, flash: FlashFired) {
        for seen in self.state().open.values_mut() {
            seen.push(flash);
        }
    }

    /// Closes a shutter; returns the flashes it saw, in order.
    pub fn close(&self, shutter: ShutterId) -> Vec<FlashFired> {
        self.state().open.remove(&shutter).unwrap_or_default()
    }

    /// Shutters open now.
    pub fn open_shutters(&self) -> usize {
        self.state().open.len()
    }
}

/// One exposure as the sensor took it, for a [`FrameSource`] to render.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Exposure {
    pub handle: ObjectHandle,
    /// ExposureIndex (ISO) at capture.
    pub iso: u16,
    /// The camera's own flash-quantity step at capture.
    pub flash_quantity: u8,
    /// The flashes that fired while the shutter was open, in order.
    pub flashes: Vec<FlashFired>,
}

/// Renders the bytes of a captured object.
pub trait FrameSource: Send {
    /// The object format of every frame.
    fn format(&self) -> ObjectFormat;

    /// The encoded frame of one exposure.
    fn render(&mut self, exposure: &Exposure) -> Result<Vec<u8>, String>;
}

/// The default source: [`image_bytes`] of the handle, `len` bytes, as EXIF/JPEG.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatternFrames {
    pub len: usize,
}

impl FrameSource for PatternFrames {
    fn format(&self) -> ObjectFormat {
        ObjectFormat::EXIF_JPEG
    }

    fn render(&mut self, exposure: &Exposure) -> Result<Vec<u8>, String> {
        Ok(image_bytes(exposure.handle, self.len))
    }
}

enum Content {
    Ready(Vec<u8>),
    /// Captured; rendered when first asked for.
    Pending(Exposure),
}

struct StoredObject {
    info: ObjectInfo,
    content: Content,
}

struct OpenCapture {
    transaction: TransactionId,
    shutter: ShutterId,
}

/// The camera side of a PTP session.
pub struct CameraResponder {
    spec: CameraSpec,
    session: Option<u32>,
    /// The highest transaction id seen in this session; a new one must exceed it.
    last_transaction: u32,
    objects: BTreeMap<ObjectHandle, StoredObject>,
    next_handle: u32,
    props: BTreeMap<PropertyCode, DevicePropDesc>,
    captures: u32,
    cancelled: Vec<TransactionId>,
    light: SharedLight,
    frames: Box<dyn FrameSource>,
    open_capture: Option<OpenCapture>,
}

const OPERATIONS: [OperationCode; 15] = [
    OperationCode::GET_DEVICE_INFO,
    OperationCode::OPEN_SESSION,
    OperationCode::CLOSE_SESSION,
    OperationCode::GET_STORAGE_IDS,
    OperationCode::GET_STORAGE_INFO,
    OperationCode::GET_OBJECT_HANDLES,
    OperationCode::GET_OBJECT_INFO,
    OperationCode::GET_OBJECT,
    OperationCode::DELETE_OBJECT,
    OperationCode::INITIATE_CAPTURE,
    OperationCode::GET_DEVICE_PROP_DESC,
    OperationCode::GET_DEVICE_PROP_VALUE,
    OperationCode::SET_DEVICE_PROP_VALUE,
    OperationCode::TERMINATE_OPEN_CAPTURE,
    OperationCode::INITIATE_OPEN_CAPTURE,
];

fn u16_enumeration(values: &[u16]) -> PropForm {
    PropForm::Enumeration(values.iter().map(|&v| PropValue::UInt16(v)).collect())
}

fn initial_props(spec: &CameraSpec) -> BTreeMap<PropertyCode, DevicePropDesc> {
    let iso = DevicePropDesc {
        code: PropertyCode::EXPOSURE_INDEX,
        data_type: DataType::UInt16,
        writable: true,
        factory_default: PropValue::UInt16(100),
        current: PropValue::UInt16(100),
        form: u16_enumeration(&[50, 100, 200, 400, 800, 1600]),
    };
    let flash = DevicePropDesc {
        code: PropertyCode::FLASH_MODE,
        data_type: DataType::UInt16,
        writable: true,
        factory_default: PropValue::UInt16(FlashMode::AUTO.0),
        current: PropValue::UInt16(FlashMode::AUTO.0),
        form: u16_enumeration(&[FlashMode::AUTO.0, FlashMode::OFF.0, FlashMode::FILL.0]),
    };
    // 0.1 ms units: 0.1 ms to 15 s.
    let exposure = DevicePropDesc {
        code: PropertyCode::EXPOSURE_TIME,
        data_type: DataType::UInt32,
        writable: true,
        factory_default: PropValue::UInt32(100),
        current: PropValue::UInt32(100),
        form: PropForm::Range {
            min: PropValue::UInt32(1),
            max: PropValue::UInt32(150_000),
            step: PropValue::UInt32(1),
        },
    };
    [iso, flash, exposure]
        .into_iter()
        .chain(spec.flash_quantity.clone())
        .map(|d| (d.code, d))
        .collect()
}

/// Deterministic image bytes: JPEG start and end markers around a pattern of the handle.
pub fn image_bytes(handle: ObjectHandle, len: usize) -> Vec<u8> {
    let mut x = u64::from(handle.0).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut out: Vec<u8> = (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect();
    if len >= 4 {
        out[..2].copy_from_slice(&[0xFF, 0xD8]);
        out[len - 2..].copy_from_slice(&[0xFF, 0xD9]);
    }
    out
}

fn object_info(filename: &str, format: ObjectFormat, size: usize) -> ObjectInfo {
    ObjectInfo {
        storage_id: STORAGE,
        object_format: format,
        protection_status: 0,
        compressed_size: u32::try_from(size).unwrap_or(u32::MAX),
        thumb_format: ObjectFormat::UNDEFINED,
        thumb_compressed_size: 0,
        thumb_pix_width: 0,
        thumb_pix_height: 0,
        image_pix_width: 700,
        image_pix_height: 700,
        image_bit_depth: 24,
        parent_object: ObjectHandle(0),
        association_type: 0,
        association_desc: 0,
        sequence_number: 0,
        filename: filename.to_string(),
        capture_date: "20260101T120000".to_string(),
        modification_date: "20260101T120000".to_string(),
        keywords: String::new(),
    }
}

impl CameraResponder {
    /// A camera with its own light (it sees only its own flash) and [`PatternFrames`].
    pub fn new(spec: CameraSpec) -> CameraResponder {
        let frames = Box::new(PatternFrames { len: spec.image_len });
        CameraResponder {
            props: initial_props(&spec),
            spec,
            session: None,
            last_transaction: 0,
            objects: BTreeMap::new(),
            next_handle: 1,
            captures: 0,
            cancelled: Vec::new(),
            light: SharedLight::new(),
            frames,
            open_capture: None,
        }
    }

    /// Shares `light` with other cameras.
    pub fn with_light(mut self, light: SharedLight) -> CameraResponder {
        self.light = light;
        self
    }

    /// Renders captures with `frames`.
    pub fn with_frames(mut self, frames: Box<dyn FrameSource>) -> CameraResponder {
        self.frames = frames;
        self
    }

    pub fn spec(&self) -> &CameraSpec {
        &self.spec
    }

    /// Whether an operation has a host-to-device data phase.
    pub fn takes_data(operation: OperationCode) -> bool {
        operation == OperationCode::SET_DEVICE_PROP_VALUE
    }

    pub fn device_info(&self) -> DeviceInfo {
        DeviceInfo {
            standard_version: 100,
            vendor_extension_id: 0,
            vendor_extension_version: 0,
            vendor_extension_desc: String::new(),
            functional_mode: 0,
            operations_supported: OPERATIONS.to_vec(),
            events_supported: vec![
                EventCode::OBJECT_ADDED,
                EventCode::DEVICE_PROP_CHANGED,
                EventCode::STORE_FULL,
                EventCode::CAPTURE_COMPLETE,
            ],
            device_properties_supported: self.props.keys().copied().collect(),
            capture_formats: vec![self.frames.format()],
            image_formats: vec![self.frames.format()],
            manufacturer: self.spec.manufacturer.clone(),
            model: self.spec.model.clone(),
            device_version: "1.0".to_string(),
            serial_number: self.spec.serial_number.clone(),
        }
    }

    pub fn storage_info(&self) -> StorageInfo {
        let used: u64 = self
            .objects
            .values()
            .map(|o| u64::from(o.info.compressed_size))
            .sum();
        let capacity = 1u64 << 30;
        StorageInfo {
            storage_type: 0x0004,    // removable RAM
            filesystem_type: 0x0002, // generic hierarchical
            access_capability: 0x0000,
            max_capacity: capacity,
            free_space_bytes: capacity.saturating_sub(used),
            free_space_images: u32::try_from(
                capacity.saturating_sub(used) / self.spec.image_len.max(1) as u64,
            )
            .unwrap_or(u32::MAX),
            description: "simulated card".to_string(),
            volume_label: "PAINTDOME".to_string(),
        }
    }

    /// The open session's id.
    pub fn session(&self) -> Option<u32> {
        self.session
    }

    /// Transactions the host cancelled, in order.
    pub fn cancelled(&self) -> &[TransactionId] {
        &self.cancelled
    }

    pub fn prop(&self, code: PropertyCode) -> Option<&DevicePropDesc> {
        self.props.get(&code)
    }

    /// Whether an open capture is exposing.
    pub fn shutter_open(&self) -> bool {
        self.open_capture.is_some()
    }

    /// The bytes of an object, rendering it first if it was not yet asked for.
    pub fn object_bytes(&mut self, handle: ObjectHandle) -> Option<&[u8]> {
        match &self.materialise(handle).ok()?.content {
            Content::Ready(bytes) => Some(bytes),
            Content::Pending(_) => None,
        }
    }

    /// The exposure an object was captured with, if it was captured here.
    pub fn object_exposure(&self, handle: ObjectHandle) -> Option<&Exposure> {
        match &self.objects.get(&handle)?.content {
            Content::Pending(e) => Some(e),
            Content::Ready(_) => None,
        }
    }

    pub fn object_count(&self) -> usize {
        self.objects.len()
    }

    /// Stores an object as if the camera had taken it.
    pub fn add_object(&mut self, filename: &str, bytes: Vec<u8>) -> ObjectHandle {
        let handle = self.take_handle();
        let info = object_info(filename, ObjectFormat::EXIF_JPEG, bytes.len());
        self.objects.insert(
            handle,
            StoredObject {
                info,
                content: Content::Ready(bytes),
            },
        );
        handle
    }

    fn take_handle(&mut self) -> ObjectHandle {
        let handle = ObjectHandle(self.next_handle);
        self.next_handle += 1;
        handle
    }

    /// Class request Cancel. Nothing runs asynchronously here, so it only records it.
    pub fn cancel(&mut self, transaction: TransactionId) {
        self.cancelled.push(transaction);
    }

    /// Class request Device Reset: closes the session (and an open shutter).
    pub fn reset(&mut self) {
        self.end_session();
    }

    fn end_session(&mut self) {
        self.session = None;
        self.last_transaction = 0;
        if let Some(open) = self.open_capture.take() {
            self.light.close(open.shutter);
        }
    }

    /// Runs one command (with its data phase, for operations that [take
    /// data](Self::takes_data)).
    pub fn handle(&mut self, command: &Command, data: Option<&[u8]>) -> Reply {
        let tid = command.transaction;
        let op = command.code;
        if op == OperationCode::GET_DEVICE_INFO {
            if self.session.is_some() {
                self.last_transaction = self.last_transaction.max(tid.0);
            }
            return self.data_reply(tid, self.device_info().encode());
        }
        if op == OperationCode::OPEN_SESSION {
            return self.open_session(command);
        }
        if self.session.is_none() {
            return status(tid, ResponseCode::SESSION_NOT_OPEN);
        }
        if tid.0 <= self.last_transaction {
            return status(tid, ResponseCode::INVALID_TRANSACTION_ID);
        }
        self.last_transaction = tid.0;
        let p = |i: usize| command.params.get(i).unwrap_or(0);
        match op {
            OperationCode::CLOSE_SESSION => {
                self.end_session();
                status(tid, ResponseCode::OK)
            }
            OperationCode::GET_STORAGE_IDS => self.data_reply(tid, encode_u32_array(&[STORAGE.0])),
            OperationCode::GET_STORAGE_INFO if StorageId(p(0)) == STORAGE => {
                self.data_reply(tid, self.storage_info().encode())
            }
            OperationCode::GET_STORAGE_INFO => status(tid, ResponseCode::INVALID_STORAGE_ID),
            OperationCode::GET_OBJECT_HANDLES => self.object_handles(tid, p(0), p(1)),
            OperationCode::GET_OBJECT_INFO => match self.materialise(ObjectHandle(p(0))) {
                Ok(o) => {
                    let info = o.info.encode();
                    self.data_reply(tid, info)
                }
                Err(code) => status(tid, code),
            },
            OperationCode::GET_OBJECT => match self.materialise(ObjectHandle(p(0))) {
                Ok(StoredObject {
                    content: Content::Ready(bytes),
                    ..
                }) => {
                    let bytes = bytes.clone();
                    self.data_reply(tid, Ok(bytes))
                }
                Ok(_) => status(tid, ResponseCode::GENERAL_ERROR),
                Err(code) => status(tid, code),
            },
            OperationCode::DELETE_OBJECT => {
                if p(0) == 0xFFFF_FFFF {
                    self.objects.clear();
                    status(tid, ResponseCode::OK)
                } else if self.objects.remove(&ObjectHandle(p(0))).is_some() {
                    status(tid, ResponseCode::OK)
                } else {
                    status(tid, ResponseCode::INVALID_OBJECT_HANDLE)
                }
            }
            OperationCode::INITIATE_CAPTURE => self.initiate_capture(tid, p(0), p(1)),
            OperationCode::INITIATE_OPEN_CAPTURE => self.initiate_open_capture(tid, p(0), p(1)),
            OperationCode::TERMINATE_OPEN_CAPTURE => self.terminate_open_capture(tid, TransactionId(p(0))),
            OperationCode::GET_DEVICE_PROP_DESC => match self.props.get(&PropertyCode(p(0) as u16)) {
                Some(d) => self.data_reply(tid, d.encode()),
                None => status(tid, ResponseCode::DEVICE_PROP_NOT_SUPPORTED),
            },
            OperationCode::GET_DEVICE_PROP_VALUE => match self.props.get(&PropertyCode(p(0) as u16)) {
                Some(d) => self.data_reply(tid, d.current.encode()),
                None => status(tid, ResponseCode::DEVICE_PROP_NOT_SUPPORTED),
            },
            OperationCode::SET_DEVICE_PROP_VALUE => self.set_prop(tid, PropertyCode(p(0) as u16), data),
            _ => status(tid, ResponseCode::OPERATION_NOT_SUPPORTED),
        }
    }

    fn open_session(&mut self, command: &Command) -> Reply {
        let tid = command.transaction;
        match command.params.get(0) {
            None | Some(0) => status(tid, ResponseCode::INVALID_PARAMETER),
            Some(_) if self.session.is_some() => status(tid, ResponseCode::SESSION_ALREADY_OPENED),
            Some(_) if tid.0 != 0 => status(tid, ResponseCode::INVALID_TRANSACTION_ID),
            Some(id) => {
                self.session = Some(id);
                self.last_transaction = 0;
                status(tid, ResponseCode::OK)
            }
        }
    }

    fn object_handles(&self, tid: TransactionId, storage: u32, format: u32) -> Reply {
        if storage != StorageId::ALL.0 && StorageId(storage) != STORAGE {
            return status(tid, ResponseCode::INVALID_STORAGE_ID);
        }
        let handles: Vec<u32> = self
            .objects
            .iter()
            .filter(|(_, o)| format == 0 || u32::from(o.info.object_format.0) == format)
            .map(|(h, _)| h.0)
            .collect();
        self.data_reply(tid, encode_u32_array(&handles))
    }

    /// Renders a pending object. A failed render answers GeneralError and stays pending.
    fn materialise(&mut self, handle: ObjectHandle) -> Result<&StoredObject, ResponseCode> {
        let object = self
            .objects
            .get_mut(&handle)
            .ok_or(ResponseCode::INVALID_OBJECT_HANDLE)?;
        if let Content::Pending(exposure) = &object.content {
            let bytes = self
                .frames
                .render(exposure)
                .map_err(|_| ResponseCode::GENERAL_ERROR)?;
            object.info.compressed_size = u32::try_from(bytes.len()).unwrap_or(u32::MAX);
            object.content = Content::Ready(bytes);
        }
        Ok(object)
    }

    /// Checks InitiateCapture's and InitiateOpenCapture's parameters: storage (0 = default)
    /// and format (0 = default).
    fn check_capture_params(&self, storage: u32, format: u32) -> Result<(), ResponseCode> {
        if storage != 0 && StorageId(storage) != STORAGE {
            return Err(ResponseCode::INVALID_STORAGE_ID);
        }
        if format != 0 && format != u32::from(self.frames.format().0) {
            return Err(ResponseCode::INVALID_PARAMETER);
        }
        if self.open_capture.is_some() {
            return Err(ResponseCode::DEVICE_BUSY);
        }
        Ok(())
    }

    fn initiate_capture(&mut self, tid: TransactionId, storage: u32, format: u32) -> Reply {
        if let Err(code) = self.check_capture_params(storage, format) {
            return status(tid, code);
        }
        let shutter = self.light.open();
        self.fire_own_flash();
        self.store_capture(tid, shutter)
    }

    fn initiate_open_capture(&mut self, tid: TransactionId, storage: u32, format: u32) -> Reply {
        if let Err(code) = self.check_capture_params(storage, format) {
            return status(tid, code);
        }
        let shutter = self.light.open();
        self.open_capture = Some(OpenCapture {
            transaction: tid,
            shutter,
        });
        status(tid, ResponseCode::OK)
    }

    fn terminate_open_capture(&mut self, tid: TransactionId, capture: TransactionId) -> Reply {
        match &self.open_capture {
            None => return status(tid, ResponseCode::CAPTURE_ALREADY_TERMINATED),
            Some(open) if open.transaction != capture => {
                return status(tid, ResponseCode::INVALID_PARAMETER);
            }
            Some(_) => {}
        }
        let Some(open) = self.open_capture.take() else {
            return status(tid, ResponseCode::CAPTURE_ALREADY_TERMINATED);
        };
        // Rear-curtain sync: the flash fires just before the shutter closes.
        self.fire_own_flash();
        let mut reply = self.store_capture(open.transaction, open.shutter);
        reply.response.transaction = tid;
        reply
    }

    /// The camera's flash-quantity step (0 when it has no such property): the index of
    /// the current value in the property's enumeration (FQ0 first), or for a range the
    /// value itself.
    fn flash_quantity_step(&self) -> u8 {
        let Some(desc) = self.spec.flash_quantity.as_ref() else {
            return 0;
        };
        let Some(current) = self.props.get(&desc.code).map(|d| &d.current) else {
            return 0;
        };
        let step = match &desc.form {
            PropForm::Enumeration(values) => values.iter().position(|v| v == current).map(|i| i as i128),
            _ => current.as_i128(),
        };
        step.and_then(|v| u8::try_from(v).ok()).unwrap_or(0)
    }

    fn fire_own_flash(&self) {
        let mode = self.props.get(&PropertyCode::FLASH_MODE).map(|d| &d.current);
        if mode != Some(&PropValue::UInt16(FlashMode::OFF.0)) {
            self.light.fire(FlashFired {
                flash: self.spec.flash_id,
                quantity: self.flash_quantity_step(),
            });
        }
    }

    /// Closes `shutter`, stores the exposure as a pending object and raises ObjectAdded,
    /// then CaptureComplete, both naming `capture`.
    fn store_capture(&mut self, capture: TransactionId, shutter: ShutterId) -> Reply {
        let flashes = self.light.close(shutter);
        self.captures += 1;
        let format = self.frames.format();
        let extension = if format == ObjectFormat::PNG { "PNG" } else { "JPG" };
        let name = format!("IMG_{:04}.{extension}", self.captures);
        let handle = self.take_handle();
        let iso = match self.props.get(&PropertyCode::EXPOSURE_INDEX).map(|d| &d.current) {
            Some(PropValue::UInt16(iso)) => *iso,
            _ => 0,
        };
        let exposure = Exposure {
            handle,
            iso,
            flash_quantity: self.flash_quantity_step(),
            flashes,
        };
        self.objects.insert(
            handle,
            StoredObject {
                info: object_info(&name, format, 0),
                content: Content::Pending(exposure),
            },
        );
        let mut reply = status(capture, ResponseCode::OK);
        reply.events = vec![
            event(EventCode::OBJECT_ADDED, capture, handle.0),
            event(EventCode::CAPTURE_COMPLETE, capture, capture.0),
        ];
        reply
    }

    fn set_prop(&mut self, tid: TransactionId, code: PropertyCode, data: Option<&[u8]>) -> Reply {
        let Some(desc) = self.props.get_mut(&code) else {
            return status(tid, ResponseCode::DEVICE_PROP_NOT_SUPPORTED);
        };
        let Some(data) = data else {
            return status(tid, ResponseCode::INVALID_PARAMETER);
        };
        let Ok(value) = PropValue::decode(desc.data_type, data) else {
            return status(tid, ResponseCode::INVALID_DEVICE_PROP_FORMAT);
        };
        if !desc.writable {
            return status(tid, ResponseCode::ACCESS_DENIED);
        }
        if !desc.allows(&value) {
            return status(tid, ResponseCode::INVALID_DEVICE_PROP_VALUE);
        }
        desc.current = value;
        let mut reply = status(tid, ResponseCode::OK);
        reply.events = vec![event(EventCode::DEVICE_PROP_CHANGED, tid, u32::from(code.0))];
        reply
    }

    fn data_reply(&self, tid: TransactionId, data: Result<Vec<u8>, CodecError>) -> Reply {
        match data {
            Ok(data) => Reply {
                data: Some(data),
                ..status(tid, ResponseCode::OK)
            },
            Err(_) => status(tid, ResponseCode::GENERAL_ERROR),
        }
    }
}

fn status(transaction: TransactionId, code: ResponseCode) -> Reply {
    Reply {
        data: None,
        response: Response {
            code,
            transaction,
            params: Params::default(),
        },
        events: Vec::new(),
    }
}

fn event(code: EventCode, transaction: TransactionId, param: u32) -> Event {
    Event {
        code,
        transaction,
        params: Params::from([param]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(code: OperationCode, tid: u32, params: &[u32]) -> Command {
        Command {
            code,
            transaction: TransactionId(tid),
            params: Params::new(params).unwrap(),
        }
    }

    fn open(camera: &mut CameraResponder) {
        let r = camera.handle(&command(OperationCode::OPEN_SESSION, 0, &[1]), None);
        assert_eq!(r.response.code, ResponseCode::OK);
    }

    #[test]
    fn session_rules() {
        let mut camera = CameraResponder::new(CameraSpec::default());
        let r = camera.handle(&command(OperationCode::GET_STORAGE_IDS, 1, &[]), None);
        assert_eq!(r.response.code, ResponseCode::SESSION_NOT_OPEN);
        let r = camera.handle(&command(OperationCode::OPEN_SESSION, 0, &[0]), None);
        assert_eq!(r.response.code, ResponseCode::INVALID_PARAMETER, "session id 0");
        let r = camera.handle(&command(OperationCode::OPEN_SESSION, 3, &[1]), None);
        assert_eq!(
            r.response.code,
            ResponseCode::INVALID_TRANSACTION_ID,
            "OpenSession needs tid 0"
        );
        open(&mut camera);
        let r = camera.handle(&command(OperationCode::OPEN_SESSION, 0, &[1]), None);
        assert_eq!(r.response.code, ResponseCode::SESSION_ALREADY_OPENED);
        let r = camera.handle(&command(OperationCode::GET_STORAGE_IDS, 1, &[]), None);
        assert_eq!(r.response.code, ResponseCode::OK);
        let r = camera.handle(&command(OperationCode::GET_STORAGE_IDS, 1, &[]), None);
        assert_eq!(
            r.response.code,
            ResponseCode::INVALID_TRANSACTION_ID,
            "reused tid"
        );
        camera.reset();
        assert_eq!(camera.session(), None);
    }

    #[test]
    fn capture_adds_an_object_and_raises_events_in_order() {
        let mut camera = CameraResponder::new(CameraSpec {
            image_len: 100,
            ..CameraSpec::default()
        });
        open(&mut camera);
        let r = camera.handle(&command(OperationCode::INITIATE_CAPTURE, 1, &[0, 0]), None);
        assert_eq!(r.response.code, ResponseCode::OK);
        let codes: Vec<EventCode> = r.events.iter().map(|e| e.code).collect();
        assert_eq!(codes, [EventCode::OBJECT_ADDED, EventCode::CAPTURE_COMPLETE]);
        let handle = ObjectHandle(r.events[0].params.get(0).unwrap());
        assert_eq!(
            r.events[1].params.get(0),
            Some(1),
            "CaptureComplete names the transaction"
        );
        let bytes = camera.object_bytes(handle).unwrap();
        assert_eq!(bytes.len(), 100);
        assert_eq!(&bytes[..2], &[0xFF, 0xD8]);
        assert_eq!(bytes, image_bytes(handle, 100));
    }

    #[test]
    fn set_prop_checks_type_form_and_raises_prop_changed() {
        let mut camera = CameraResponder::new(CameraSpec::default());
        open(&mut camera);
        let set = |camera: &mut CameraResponder, tid, code: PropertyCode, data: &[u8]| {
            camera
                .handle(
                    &command(OperationCode::SET_DEVICE_PROP_VALUE, tid, &[u32::from(code.0)]),
                    Some(data),
                )
                .response
                .code
        };
        let iso = PropertyCode::EXPOSURE_INDEX;
        assert_eq!(
            set(&mut camera, 1, iso, &[0x90, 0x01]),
            ResponseCode::OK,
            "ISO 400"
        );
        assert_eq!(camera.prop(iso).unwrap().current, PropValue::UInt16(400));
        assert_eq!(
            set(&mut camera, 2, iso, &[123, 0]),
            ResponseCode::INVALID_DEVICE_PROP_VALUE
        );
        assert_eq!(
            set(&mut camera, 3, iso, &[1]),
            ResponseCode::INVALID_DEVICE_PROP_FORMAT
        );
        let exposure = PropertyCode::EXPOSURE_TIME;
        assert_eq!(
            set(&mut camera, 4, exposure, &150_001u32.to_le_bytes()),
            ResponseCode::INVALID_DEVICE_PROP_VALUE
        );
        assert_eq!(
            set(&mut camera, 5, exposure, &2_000u32.to_le_bytes()),
            ResponseCode::OK
        );
        assert_eq!(
            set(&mut camera, 6, PropertyCode(0x5001), &[1]),
            ResponseCode::DEVICE_PROP_NOT_SUPPORTED
        );
    }

    fn capture_events(r: &Reply) -> Vec<(EventCode, u32, Option<u32>)> {
        r.events
            .iter()
            .map(|e| (e.code, e.transaction.0, e.params.get(0)))
            .collect()
    }

    fn set_u16(camera: &mut CameraResponder, tid: u32, code: PropertyCode, v: u16) {
        let r = camera.handle(
            &command(OperationCode::SET_DEVICE_PROP_VALUE, tid, &[u32::from(code.0)]),
            Some(&v.to_le_bytes()),
        );
        assert_eq!(r.response.code, ResponseCode::OK);
    }

    #[test]
    fn open_captures_see_every_flash_on_the_shared_light() {
        let light = SharedLight::new();
        let camera = |flash_id: u16| {
            let spec = CameraSpec {
                flash_id,
                image_len: 16,
                ..CameraSpec::default()
            };
            let mut c = CameraResponder::new(spec).with_light(light.clone());
            open(&mut c);
            c
        };
        let (mut a, mut b, mut c) = (camera(0), camera(1), camera(2));
        let r = a.handle(&command(OperationCode::INITIATE_OPEN_CAPTURE, 1, &[0, 0]), None);
        assert_eq!(r.response.code, ResponseCode::OK);
        assert!(r.events.is_empty(), "nothing is stored while the shutter is open");
        b.handle(&command(OperationCode::INITIATE_OPEN_CAPTURE, 1, &[0, 0]), None);
        assert_eq!(light.open_shutters(), 2);
        let busy = a.handle(&command(OperationCode::INITIATE_CAPTURE, 2, &[0, 0]), None);
        assert_eq!(busy.response.code, ResponseCode::DEVICE_BUSY);

        // c takes a complete capture with its flash: the open shutters see it too.
        let r = c.handle(&command(OperationCode::INITIATE_CAPTURE, 1, &[0, 0]), None);
        let c_handle = ObjectHandle(r.events[0].params.get(0).unwrap());
        let flash2 = FlashFired {
            flash: 2,
            quantity: 0,
        };
        assert_eq!(c.object_exposure(c_handle).unwrap().flashes, [flash2]);

        // b closes with its flash off; a closes with it on (rear-curtain sync).
        set_u16(&mut b, 3, PropertyCode::FLASH_MODE, FlashMode::OFF.0);
        let r = b.handle(&command(OperationCode::TERMINATE_OPEN_CAPTURE, 4, &[1]), None);
        assert_eq!(r.response.transaction, TransactionId(4));
        let b_handle = ObjectHandle(r.events[0].params.get(0).unwrap());
        assert_eq!(
            capture_events(&r),
            [
                (EventCode::OBJECT_ADDED, 1, Some(b_handle.0)),
                (EventCode::CAPTURE_COMPLETE, 1, Some(1))
            ],
            "the events name the open capture's transaction"
        );
        let r = a.handle(&command(OperationCode::TERMINATE_OPEN_CAPTURE, 3, &[1]), None);
        let a_handle = ObjectHandle(r.events[0].params.get(0).unwrap());
        let flash0 = FlashFired {
            flash: 0,
            quantity: 0,
        };
        assert_eq!(b.object_exposure(b_handle).unwrap().flashes, [flash2]);
        assert_eq!(a.object_exposure(a_handle).unwrap().flashes, [flash2, flash0]);
        assert_eq!(light.open_shutters(), 0);
        assert_eq!(b.object_bytes(b_handle).unwrap().len(), 16, "rendered on demand");
        assert!(b.object_exposure(b_handle).is_none());
    }

    #[test]
    fn terminate_open_capture_checks_its_transaction() {
        let mut camera = CameraResponder::new(CameraSpec::default());
        open(&mut camera);
        let r = camera.handle(&command(OperationCode::TERMINATE_OPEN_CAPTURE, 1, &[1]), None);
        assert_eq!(r.response.code, ResponseCode::CAPTURE_ALREADY_TERMINATED);
        camera.handle(&command(OperationCode::INITIATE_OPEN_CAPTURE, 2, &[0, 0]), None);
        let r = camera.handle(&command(OperationCode::TERMINATE_OPEN_CAPTURE, 3, &[7]), None);
        assert_eq!(r.response.code, ResponseCode::INVALID_PARAMETER);
        assert!(camera.shutter_open());
        camera.reset();
        assert!(!camera.shutter_open(), "a reset closes the shutter");
    }

    #[test]
    fn flash_quantity_property_sets_the_fired_step() {
        let code = PropertyCode(0xD16D);
        let desc = DevicePropDesc {
            code,
            data_type: DataType::UInt8,
            writable: true,
            factory_default: PropValue::UInt8(0),
            current: PropValue::UInt8(0),
            form: PropForm::Enumeration((0..=4).map(PropValue::UInt8).collect()),
        };
        let spec = CameraSpec {
            flash_id: 5,
            flash_quantity: Some(desc),
            ..CameraSpec::default()
        };
        let mut camera = CameraResponder::new(spec);
        open(&mut camera);
        assert!(camera.device_info().device_properties_supported.contains(&code));
        let r = camera.handle(
            &command(OperationCode::SET_DEVICE_PROP_VALUE, 1, &[u32::from(code.0)]),
            Some(&[2]),
        );
        assert_eq!(r.response.code, ResponseCode::OK);
        let r = camera.handle(&command(OperationCode::INITIATE_CAPTURE, 2, &[0, 0]), None);
        let handle = ObjectHandle(r.events[0].params.get(0).unwrap());
        let exposure = camera.object_exposure(handle).unwrap();
        assert_eq!(
            exposure.flashes,
            [FlashFired {
                flash: 5,
                quantity: 2
            }]
        );
        assert_eq!((exposure.flash_quantity, exposure.iso), (2, 100));
    }
}
