//! A minimal PTP responder: the camera side of a session, as a synchronous state machine
//! from decoded commands to replies. It knows one storage, its objects, and three
//! properties (FlashMode 0x500C, ExposureTime 0x500D, ExposureIndex/ISO 0x500F), and
//! InitiateCapture adds a JPEG-like object and reports ObjectAdded, then CaptureComplete.
//!
//! It identifies as a neutral device (VendorExtensionID 0, no vendor manufacturer name), so
//! libgphoto2 would take no vendor code path (NOTES.md, PTP/IP). The
//! [`LoopbackTransport`](super::loopback::LoopbackTransport) puts it behind the transport
//! trait; a PTP/IP or USB-gadget front end can reuse it.

use std::collections::BTreeMap;

use super::codec::{
    CodecError, Command, DataType, DeviceInfo, DevicePropDesc, Event, EventCode, FlashMode, ObjectFormat,
    ObjectHandle, ObjectInfo, OperationCode, Params, PropForm, PropValue, PropertyCode, Response,
    ResponseCode, StorageId, StorageInfo, TransactionId, encode_u32_array,
};

/// The responder's only storage.
pub const STORAGE: StorageId = StorageId(0x0001_0001);

/// What the simulated camera reports about itself.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraSpec {
    pub manufacturer: String,
    pub model: String,
    pub serial_number: String,
    /// Bytes of each captured image.
    pub image_len: usize,
}

impl Default for CameraSpec {
    fn default() -> CameraSpec {
        CameraSpec {
            manufacturer: "paintdome".to_string(),
            model: "simulated PTP camera".to_string(),
            serial_number: "SIM00001".to_string(),
            image_len: 64 * 1024,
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

struct StoredObject {
    info: ObjectInfo,
    bytes: Vec<u8>,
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
}

const OPERATIONS: [OperationCode; 13] = [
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
];

fn u16_enumeration(values: &[u16]) -> PropForm {
    PropForm::Enumeration(values.iter().map(|&v| PropValue::UInt16(v)).collect())
}

fn initial_props() -> BTreeMap<PropertyCode, DevicePropDesc> {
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
    [iso, flash, exposure].into_iter().map(|d| (d.code, d)).collect()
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

impl CameraResponder {
    pub fn new(spec: CameraSpec) -> CameraResponder {
        CameraResponder {
            spec,
            session: None,
            last_transaction: 0,
            objects: BTreeMap::new(),
            next_handle: 1,
            props: initial_props(),
            captures: 0,
            cancelled: Vec::new(),
        }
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
            capture_formats: vec![ObjectFormat::EXIF_JPEG],
            image_formats: vec![ObjectFormat::EXIF_JPEG],
            manufacturer: self.spec.manufacturer.clone(),
            model: self.spec.model.clone(),
            device_version: "1.0".to_string(),
            serial_number: self.spec.serial_number.clone(),
        }
    }

    pub fn storage_info(&self) -> StorageInfo {
        let used: u64 = self.objects.values().map(|o| o.bytes.len() as u64).sum();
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

    pub fn object_bytes(&self, handle: ObjectHandle) -> Option<&[u8]> {
        self.objects.get(&handle).map(|o| o.bytes.as_slice())
    }

    pub fn object_count(&self) -> usize {
        self.objects.len()
    }

    /// Stores an object as if the camera had taken it.
    pub fn add_object(&mut self, filename: &str, bytes: Vec<u8>) -> ObjectHandle {
        let handle = ObjectHandle(self.next_handle);
        self.next_handle += 1;
        let info = ObjectInfo {
            storage_id: STORAGE,
            object_format: ObjectFormat::EXIF_JPEG,
            protection_status: 0,
            compressed_size: u32::try_from(bytes.len()).unwrap_or(u32::MAX),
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
        };
        self.objects.insert(handle, StoredObject { info, bytes });
        handle
    }

    /// Class request Cancel. Nothing runs asynchronously here, so it only records it.
    pub fn cancel(&mut self, transaction: TransactionId) {
        self.cancelled.push(transaction);
    }

    /// Class request Device Reset: closes the session.
    pub fn reset(&mut self) {
        self.session = None;
        self.last_transaction = 0;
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
                self.session = None;
                self.last_transaction = 0;
                status(tid, ResponseCode::OK)
            }
            OperationCode::GET_STORAGE_IDS => self.data_reply(tid, encode_u32_array(&[STORAGE.0])),
            OperationCode::GET_STORAGE_INFO if StorageId(p(0)) == STORAGE => {
                self.data_reply(tid, self.storage_info().encode())
            }
            OperationCode::GET_STORAGE_INFO => status(tid, ResponseCode::INVALID_STORAGE_ID),
            OperationCode::GET_OBJECT_HANDLES => self.object_handles(tid, p(0), p(1)),
            OperationCode::GET_OBJECT_INFO => match self.objects.get(&ObjectHandle(p(0))) {
                Some(o) => self.data_reply(tid, o.info.encode()),
                None => status(tid, ResponseCode::INVALID_OBJECT_HANDLE),
            },
            OperationCode::GET_OBJECT => match self.objects.get(&ObjectHandle(p(0))) {
                Some(o) => self.data_reply(tid, Ok(o.bytes.clone())),
                None => status(tid, ResponseCode::INVALID_OBJECT_HANDLE),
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

    fn initiate_capture(&mut self, tid: TransactionId, storage: u32, format: u32) -> Reply {
        if storage != 0 && StorageId(storage) != STORAGE {
            return status(tid, ResponseCode::INVALID_STORAGE_ID);
        }
        if format != 0 && format != u32::from(ObjectFormat::EXIF_JPEG.0) {
            return status(tid, ResponseCode::INVALID_PARAMETER);
        }
        self.captures += 1;
        let name = format!("IMG_{:04}.JPG", self.captures);
        let handle = ObjectHandle(self.next_handle);
        let handle = self.add_object(&name, image_bytes(handle, self.spec.image_len));
        let mut reply = status(tid, ResponseCode::OK);
        reply.events = vec![
            event(EventCode::OBJECT_ADDED, tid, handle.0),
            event(EventCode::CAPTURE_COMPLETE, tid, tid.0),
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
}
