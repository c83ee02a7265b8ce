//! PTP (ISO 15740) wire formats: containers, datasets and property values, as pure functions
//! over bytes.
//!
//! Everything is little-endian. Layouts follow libgphoto2 `camlibs/ptp2/ptp.h` (codes, the
//! bulk container) and `ptp-pack.c` (`ptp_unpack_DI`, `_OI`, `_SI`, `_DPD`, `_DPV`, the
//! string and array helpers); each type below names the function its layout was checked
//! against. Decoding never panics: every read is bounds-checked and a malformed buffer gives
//! a [`CodecError`]. Decoding is strict about the fields ISO 15740 lists (all must be
//! present), and a dataset ignores bytes after its last field, since later PTP versions and
//! vendors append fields. A lone property value must fill its buffer exactly.

use std::fmt;

/// A buffer that does not hold what its layout says, or a value that cannot be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    #[error("{what}: needs {needed} bytes at offset {offset}, {available} left")]
    Truncated {
        what: &'static str,
        offset: usize,
        needed: usize,
        available: usize,
    },
    #[error("container length {length} is shorter than the 12-byte header")]
    LengthTooSmall { length: u32 },
    #[error("container length {length} runs past the {available} bytes received")]
    LengthPastEnd { length: u32, available: usize },
    #[error("container length {length} but {actual} bytes received")]
    LengthMismatch { length: u32, actual: usize },
    #[error("container length {length} leaves a parameter area that is not whole u32s")]
    BadParamLength { length: u32 },
    #[error("{count} parameters, at most {max} allowed")]
    TooManyParams { count: usize, max: usize },
    #[error("unknown container type {code:#06x}")]
    UnknownContainerType { code: u16 },
    #[error("expected a {expected} container, found a {found} container")]
    WrongContainerType {
        expected: ContainerKind,
        found: ContainerKind,
    },
    #[error("string at offset {offset} is not valid UTF-16 (unpaired surrogate)")]
    BadUtf16 { offset: usize },
    #[error("string at offset {offset} does not end with a NUL")]
    StringNotTerminated { offset: usize },
    #[error("string of {units} UTF-16 units does not fit the 254 a PTP string holds")]
    StringTooLong { units: usize },
    #[error(
        "array at offset {offset} counts {count} elements of {element_size} bytes, {available} bytes left"
    )]
    ArrayPastEnd {
        offset: usize,
        count: u32,
        element_size: usize,
        available: usize,
    },
    #[error("{what} of {count} elements does not fit its count field")]
    CountTooLarge { what: &'static str, count: usize },
    #[error("unknown data type {code:#06x}")]
    UnknownDataType { code: u16 },
    #[error("unknown property form flag {flag:#04x}")]
    UnknownFormFlag { flag: u8 },
    #[error("property GetSet byte {value:#04x} is neither 0 (get) nor 1 (get/set)")]
    BadGetSet { value: u8 },
    #[error("value of type {found} where the property is {expected}")]
    TypeMismatch { expected: DataType, found: DataType },
    #[error("{extra} bytes after the value")]
    TrailingBytes { extra: usize },
    #[error("device status length {length} is not 4 + 4·n")]
    BadStatusLength { length: u16 },
    #[error("cancel request code {code:#06x}, expected 0x4001")]
    BadCancelCode { code: u16 },
}

// ---------------------------------------------------------------------------------------
// Codes
// ---------------------------------------------------------------------------------------

/// Declares a `u16` code newtype whose Display shows the standard name and the hex value.
macro_rules! code_type {
    ($(#[$meta:meta])* $name:ident { $($(#[$cmeta:meta])* $konst:ident = $value:literal, $text:literal;)* }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub struct $name(pub u16);

        impl $name {
            $($(#[$cmeta])* pub const $konst: $name = $name($value);)*

            /// The ISO 15740 name, if this is a standard code.
            pub fn name(self) -> Option<&'static str> {
                match self.0 {
                    $($value => Some($text),)*
                    _ => None,
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                match self.name() {
                    Some(name) => write!(f, "{name} ({:#06x})", self.0),
                    None => write!(f, "{:#06x}", self.0),
                }
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                fmt::Display::fmt(self, f)
            }
        }
    };
}

code_type! {
    /// An operation code (ptp.h `PTP_OC_*`).
    OperationCode {
        GET_DEVICE_INFO = 0x1001, "GetDeviceInfo";
        OPEN_SESSION = 0x1002, "OpenSession";
        CLOSE_SESSION = 0x1003, "CloseSession";
        GET_STORAGE_IDS = 0x1004, "GetStorageIDs";
        GET_STORAGE_INFO = 0x1005, "GetStorageInfo";
        GET_OBJECT_HANDLES = 0x1007, "GetObjectHandles";
        GET_OBJECT_INFO = 0x1008, "GetObjectInfo";
        GET_OBJECT = 0x1009, "GetObject";
        DELETE_OBJECT = 0x100B, "DeleteObject";
        INITIATE_CAPTURE = 0x100E, "InitiateCapture";
        GET_DEVICE_PROP_DESC = 0x1014, "GetDevicePropDesc";
        GET_DEVICE_PROP_VALUE = 0x1015, "GetDevicePropValue";
        SET_DEVICE_PROP_VALUE = 0x1016, "SetDevicePropValue";
        /// Ends the open capture whose transaction id is parameter 1.
        TERMINATE_OPEN_CAPTURE = 0x1018, "TerminateOpenCapture";
        /// Starts a capture that lasts until TerminateOpenCapture (a bulb exposure).
        INITIATE_OPEN_CAPTURE = 0x101C, "InitiateOpenCapture";
    }
}

code_type! {
    /// A response code (ptp.h `PTP_RC_*`).
    ResponseCode {
        OK = 0x2001, "OK";
        GENERAL_ERROR = 0x2002, "GeneralError";
        SESSION_NOT_OPEN = 0x2003, "SessionNotOpen";
        INVALID_TRANSACTION_ID = 0x2004, "InvalidTransactionID";
        OPERATION_NOT_SUPPORTED = 0x2005, "OperationNotSupported";
        INVALID_STORAGE_ID = 0x2008, "InvalidStorageID";
        INVALID_OBJECT_HANDLE = 0x2009, "InvalidObjectHandle";
        DEVICE_PROP_NOT_SUPPORTED = 0x200A, "DevicePropNotSupported";
        STORE_FULL = 0x200C, "StoreFull";
        ACCESS_DENIED = 0x200F, "AccessDenied";
        CAPTURE_ALREADY_TERMINATED = 0x2018, "CaptureAlreadyTerminated";
        DEVICE_BUSY = 0x2019, "DeviceBusy";
        INVALID_DEVICE_PROP_FORMAT = 0x201B, "InvalidDevicePropFormat";
        INVALID_DEVICE_PROP_VALUE = 0x201C, "InvalidDevicePropValue";
        INVALID_PARAMETER = 0x201D, "InvalidParameter";
        SESSION_ALREADY_OPENED = 0x201E, "SessionAlreadyOpened";
        TRANSACTION_CANCELED = 0x201F, "TransactionCanceled";
    }
}

code_type! {
    /// An event code (ptp.h `PTP_EC_*`).
    EventCode {
        OBJECT_ADDED = 0x4002, "ObjectAdded";
        DEVICE_PROP_CHANGED = 0x4006, "DevicePropChanged";
        STORE_FULL = 0x400A, "StoreFull";
        CAPTURE_COMPLETE = 0x400D, "CaptureComplete";
    }
}

code_type! {
    /// A device property code (ptp.h `PTP_DPC_*`).
    PropertyCode {
        /// UINT16, see [`FlashMode`].
        FLASH_MODE = 0x500C, "FlashMode";
        /// UINT32, in units of 0.1 ms.
        EXPOSURE_TIME = 0x500D, "ExposureTime";
        /// UINT16, the ISO speed.
        EXPOSURE_INDEX = 0x500F, "ExposureIndex";
    }
}

code_type! {
    /// An object format code (ptp.h `PTP_OFC_*`).
    ObjectFormat {
        UNDEFINED = 0x3000, "Undefined";
        ASSOCIATION = 0x3001, "Association";
        EXIF_JPEG = 0x3801, "EXIF/JPEG";
        PNG = 0x380B, "PNG";
    }
}

code_type! {
    /// A value of the FlashMode property 0x500C (ptp.h `PTP_FLASH_*`).
    FlashMode {
        AUTO = 0x0001, "Auto";
        OFF = 0x0002, "Off";
        FILL = 0x0003, "Fill";
    }
}

/// A transaction id. OpenSession uses 0; the operations after it 1, 2, ….
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TransactionId(pub u32);

impl fmt::Display for TransactionId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "tid {}", self.0)
    }
}

/// A storage id, as GetStorageIDs lists them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct StorageId(pub u32);

impl StorageId {
    /// In GetObjectHandles: every storage.
    pub const ALL: StorageId = StorageId(0xFFFF_FFFF);
}

/// An object handle, as GetObjectHandles and ObjectAdded report them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ObjectHandle(pub u32);

// ---------------------------------------------------------------------------------------
// Reading and writing
// ---------------------------------------------------------------------------------------

/// A bounds-checked little-endian cursor.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8]) -> Reader<'a> {
        Reader { buf, pos: 0 }
    }

    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CodecError> {
        if self.remaining() < n {
            return Err(CodecError::Truncated {
                what,
                offset: self.pos,
                needed: n,
                available: self.remaining(),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn bytes<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CodecError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }

    fn u8(&mut self, what: &'static str) -> Result<u8, CodecError> {
        Ok(self.bytes::<1>(what)?[0])
    }

    fn u16(&mut self, what: &'static str) -> Result<u16, CodecError> {
        Ok(u16::from_le_bytes(self.bytes(what)?))
    }

    fn u32(&mut self, what: &'static str) -> Result<u32, CodecError> {
        Ok(u32::from_le_bytes(self.bytes(what)?))
    }

    fn u64(&mut self, what: &'static str) -> Result<u64, CodecError> {
        Ok(u64::from_le_bytes(self.bytes(what)?))
    }

    /// A PTP string: `u8` count of UTF-16 units including the NUL, then the units (count 0
    /// is the empty string). Layout: ptp-pack.c `ptp_unpack_string`. libgphoto2 decodes
    /// UCS-2; surrogate pairs are accepted here, unpaired surrogates rejected.
    fn string(&mut self, what: &'static str) -> Result<String, CodecError> {
        let offset = self.pos;
        let count = usize::from(self.u8(what)?);
        if count == 0 {
            return Ok(String::new());
        }
        let raw = self.take(count * 2, what)?;
        let units: Vec<u16> = raw
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        let Some((&0, text)) = units.split_last() else {
            return Err(CodecError::StringNotTerminated { offset });
        };
        char::decode_utf16(text.iter().copied())
            .collect::<Result<String, _>>()
            .map_err(|_| CodecError::BadUtf16 { offset })
    }

    /// A PTP array: `u32` count, then the elements. Layout: ptp-pack.c
    /// `ptp_unpack_uint16_t_array` and the `RARR` macro. The count is checked against the
    /// bytes left before anything is allocated.
    fn array<T>(
        &mut self,
        what: &'static str,
        element_size: usize,
        mut element: impl FnMut(&mut Reader<'a>) -> Result<T, CodecError>,
    ) -> Result<Vec<T>, CodecError> {
        let offset = self.pos;
        let count = self.u32(what)?;
        let needed = u64::from(count) * element_size as u64;
        if needed > self.remaining() as u64 {
            return Err(CodecError::ArrayPastEnd {
                offset,
                count,
                element_size,
                available: self.remaining(),
            });
        }
        (0..count).map(|_| element(self)).collect()
    }
}

fn put_u16(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

/// Writes a PTP string (see [`Reader::string`]). The empty string is the single byte 0, as
/// ISO 15740 writes it.
fn put_string(out: &mut Vec<u8>, s: &str) -> Result<(), CodecError> {
    let units: Vec<u16> = s.encode_utf16().collect();
    if units.is_empty() {
        out.push(0);
        return Ok(());
    }
    let count =
        u8::try_from(units.len() + 1).map_err(|_| CodecError::StringTooLong { units: units.len() })?;
    out.push(count);
    for u in units {
        put_u16(out, u);
    }
    put_u16(out, 0);
    Ok(())
}

fn put_count(out: &mut Vec<u8>, what: &'static str, count: usize) -> Result<(), CodecError> {
    let n = u32::try_from(count).map_err(|_| CodecError::CountTooLarge { what, count })?;
    put_u32(out, n);
    Ok(())
}

fn put_u16_array(
    out: &mut Vec<u8>,
    what: &'static str,
    values: impl ExactSizeIterator<Item = u16>,
) -> Result<(), CodecError> {
    put_count(out, what, values.len())?;
    for v in values {
        put_u16(out, v);
    }
    Ok(())
}

/// Encodes a `u32` array (GetStorageIDs, GetObjectHandles data). Layout: ptp-pack.c
/// `ptp_pack_uint32_t_array`.
pub fn encode_u32_array(values: &[u32]) -> Result<Vec<u8>, CodecError> {
    let mut out = Vec::with_capacity(4 + 4 * values.len());
    put_count(&mut out, "u32 array", values.len())?;
    for &v in values {
        put_u32(&mut out, v);
    }
    Ok(out)
}

/// Decodes a `u32` array (GetStorageIDs, GetObjectHandles data). Layout: ptp-pack.c
/// `ptp_unpack_uint32_t_array`.
pub fn decode_u32_array(bytes: &[u8]) -> Result<Vec<u32>, CodecError> {
    Reader::new(bytes).array("u32 array", 4, |r| r.u32("u32 array element"))
}

// ---------------------------------------------------------------------------------------
// Containers
// ---------------------------------------------------------------------------------------

/// The container type field (ptp.h `PTP_USB_CONTAINER_*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ContainerKind {
    Command = 1,
    Data = 2,
    Response = 3,
    Event = 4,
}

impl ContainerKind {
    pub fn from_code(code: u16) -> Result<ContainerKind, CodecError> {
        match code {
            1 => Ok(ContainerKind::Command),
            2 => Ok(ContainerKind::Data),
            3 => Ok(ContainerKind::Response),
            4 => Ok(ContainerKind::Event),
            _ => Err(CodecError::UnknownContainerType { code }),
        }
    }

    pub fn code(self) -> u16 {
        self as u16
    }
}

impl fmt::Display for ContainerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ContainerKind::Command => "command",
            ContainerKind::Data => "data",
            ContainerKind::Response => "response",
            ContainerKind::Event => "event",
        })
    }
}

/// The length a data container declares when its payload needs more than 32 bits: the
/// receiver reads until a short packet (libgphoto2 `camlibs/ptp2/usb.c`; docs/hardware.md).
pub const UNBOUNDED_LENGTH: u32 = 0xFFFF_FFFF;

/// The 12-byte header every container starts with: `u32 length, u16 type, u16 code, u32
/// transaction id` (ptp.h `PTPUSBBulkContainer`). `length` counts the header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ContainerHeader {
    pub length: u32,
    pub kind: ContainerKind,
    pub code: u16,
    pub transaction: TransactionId,
}

impl ContainerHeader {
    pub const LEN: usize = 12;

    /// Decodes the header at the start of `bytes`, which may hold more (a transport's first
    /// packet of a data phase). Checks the type and that the length covers the header.
    pub fn decode(bytes: &[u8]) -> Result<ContainerHeader, CodecError> {
        let mut r = Reader::new(bytes);
        let length = r.u32("container length")?;
        let kind = r.u16("container type")?;
        let code = r.u16("container code")?;
        let transaction = TransactionId(r.u32("container transaction id")?);
        if (length as usize) < Self::LEN {
            return Err(CodecError::LengthTooSmall { length });
        }
        Ok(ContainerHeader {
            length,
            kind: ContainerKind::from_code(kind)?,
            code,
            transaction,
        })
    }

    pub fn encode(&self) -> [u8; 12] {
        let mut out = [0u8; 12];
        out[0..4].copy_from_slice(&self.length.to_le_bytes());
        out[4..6].copy_from_slice(&self.kind.code().to_le_bytes());
        out[6..8].copy_from_slice(&self.code.to_le_bytes());
        out[8..12].copy_from_slice(&self.transaction.0.to_le_bytes());
        out
    }

    /// Payload bytes after the header; `None` for [`UNBOUNDED_LENGTH`].
    pub fn payload_len(&self) -> Option<u64> {
        (self.length != UNBOUNDED_LENGTH).then(|| u64::from(self.length) - Self::LEN as u64)
    }

    /// Checks a whole container's length field against the bytes received.
    fn check_length(&self, bytes: &[u8]) -> Result<(), CodecError> {
        let length = self.length;
        if self.kind == ContainerKind::Data && length == UNBOUNDED_LENGTH {
            return Ok(());
        }
        match (length as usize).cmp(&bytes.len()) {
            std::cmp::Ordering::Greater => Err(CodecError::LengthPastEnd {
                length,
                available: bytes.len(),
            }),
            std::cmp::Ordering::Less => Err(CodecError::LengthMismatch {
                length,
                actual: bytes.len(),
            }),
            std::cmp::Ordering::Equal => Ok(()),
        }
    }
}

/// Up to five `u32` parameters of a command or response (three of an event).
#[derive(Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct Params {
    len: u8,
    values: [u32; 5],
}

impl Params {
    pub const MAX: usize = 5;

    pub fn new(values: &[u32]) -> Result<Params, CodecError> {
        if values.len() > Self::MAX {
            return Err(CodecError::TooManyParams {
                count: values.len(),
                max: Self::MAX,
            });
        }
        let mut p = Params {
            len: values.len() as u8,
            values: [0; 5],
        };
        p.values[..values.len()].copy_from_slice(values);
        Ok(p)
    }

    pub fn as_slice(&self) -> &[u32] {
        &self.values[..usize::from(self.len)]
    }

    pub fn get(&self, index: usize) -> Option<u32> {
        self.as_slice().get(index).copied()
    }

    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Decodes the parameter area after a header whose length was already checked.
    fn decode(header: &ContainerHeader, bytes: &[u8], max: usize) -> Result<Params, CodecError> {
        let area = header.length as usize - ContainerHeader::LEN;
        if area % 4 != 0 {
            return Err(CodecError::BadParamLength {
                length: header.length,
            });
        }
        let count = area / 4;
        if count > max {
            return Err(CodecError::TooManyParams { count, max });
        }
        let mut r = Reader::new(&bytes[ContainerHeader::LEN..]);
        let mut values = [0u32; 5];
        for v in values.iter_mut().take(count) {
            *v = r.u32("parameter")?;
        }
        Params::new(&values[..count])
    }

    fn encode_into(&self, out: &mut Vec<u8>) {
        for &v in self.as_slice() {
            put_u32(out, v);
        }
    }
}

impl fmt::Debug for Params {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list()
            .entries(self.as_slice().iter().map(|v| format!("{v:#x}")))
            .finish()
    }
}

macro_rules! params_from_array {
    ($($n:literal),*) => {
        $(impl From<[u32; $n]> for Params {
            fn from(values: [u32; $n]) -> Params {
                let mut p = Params { len: $n, values: [0; 5] };
                p.values[..$n].copy_from_slice(&values);
                p
            }
        })*
    };
}
params_from_array!(0, 1, 2, 3, 4, 5);

fn encode_with_params(
    kind: ContainerKind,
    code: u16,
    transaction: TransactionId,
    params: &Params,
) -> Vec<u8> {
    let length = (ContainerHeader::LEN + 4 * params.len()) as u32;
    let header = ContainerHeader {
        length,
        kind,
        code,
        transaction,
    };
    let mut out = header.encode().to_vec();
    params.encode_into(&mut out);
    out
}

/// Decodes a whole parameter container of the given kind.
fn decode_with_params(
    bytes: &[u8],
    expected: ContainerKind,
    max: usize,
) -> Result<(ContainerHeader, Params), CodecError> {
    let header = ContainerHeader::decode(bytes)?;
    if header.kind != expected {
        return Err(CodecError::WrongContainerType {
            expected,
            found: header.kind,
        });
    }
    header.check_length(bytes)?;
    let params = Params::decode(&header, bytes, max)?;
    Ok((header, params))
}

/// An operation request (container type 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Command {
    pub code: OperationCode,
    pub transaction: TransactionId,
    pub params: Params,
}

impl Command {
    pub fn encode(&self) -> Vec<u8> {
        encode_with_params(
            ContainerKind::Command,
            self.code.0,
            self.transaction,
            &self.params,
        )
    }

    pub fn decode(bytes: &[u8]) -> Result<Command, CodecError> {
        let (h, params) = decode_with_params(bytes, ContainerKind::Command, Params::MAX)?;
        Ok(Command {
            code: OperationCode(h.code),
            transaction: h.transaction,
            params,
        })
    }
}

/// An operation response (container type 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Response {
    pub code: ResponseCode,
    pub transaction: TransactionId,
    pub params: Params,
}

impl Response {
    pub fn encode(&self) -> Vec<u8> {
        encode_with_params(
            ContainerKind::Response,
            self.code.0,
            self.transaction,
            &self.params,
        )
    }

    pub fn decode(bytes: &[u8]) -> Result<Response, CodecError> {
        let (h, params) = decode_with_params(bytes, ContainerKind::Response, Params::MAX)?;
        Ok(Response {
            code: ResponseCode(h.code),
            transaction: h.transaction,
            params,
        })
    }
}

/// An event (container type 4), at most three parameters: 24 bytes on the interrupt
/// endpoint (ISO 15740 annex D; ptp.h `PTPUSBEventContainer`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Event {
    pub code: EventCode,
    pub transaction: TransactionId,
    pub params: Params,
}

impl Event {
    pub const MAX_PARAMS: usize = 3;

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        if self.params.len() > Self::MAX_PARAMS {
            return Err(CodecError::TooManyParams {
                count: self.params.len(),
                max: Self::MAX_PARAMS,
            });
        }
        Ok(encode_with_params(
            ContainerKind::Event,
            self.code.0,
            self.transaction,
            &self.params,
        ))
    }

    pub fn decode(bytes: &[u8]) -> Result<Event, CodecError> {
        let (h, params) = decode_with_params(bytes, ContainerKind::Event, Self::MAX_PARAMS)?;
        Ok(Event {
            code: EventCode(h.code),
            transaction: h.transaction,
            params,
        })
    }
}

/// A data phase in one piece (container type 2). The code is the operation's.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DataContainer {
    pub code: OperationCode,
    pub transaction: TransactionId,
    pub payload: Vec<u8>,
}

/// The header of a data container carrying `payload_len` bytes; [`UNBOUNDED_LENGTH`] when
/// header and payload exceed what the 32-bit length field can count.
pub fn encode_data_header(code: OperationCode, transaction: TransactionId, payload_len: u64) -> [u8; 12] {
    // A total of exactly 0xFFFFFFFF is itself the unbounded marker.
    let length =
        u32::try_from(payload_len.saturating_add(ContainerHeader::LEN as u64)).unwrap_or(UNBOUNDED_LENGTH);
    ContainerHeader {
        length,
        kind: ContainerKind::Data,
        code: code.0,
        transaction,
    }
    .encode()
}

impl DataContainer {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = encode_data_header(self.code, self.transaction, self.payload.len() as u64).to_vec();
        out.extend_from_slice(&self.payload);
        out
    }

    /// Decodes a whole data container. With [`UNBOUNDED_LENGTH`], everything after the
    /// header is the payload.
    pub fn decode(bytes: &[u8]) -> Result<DataContainer, CodecError> {
        let header = ContainerHeader::decode(bytes)?;
        if header.kind != ContainerKind::Data {
            return Err(CodecError::WrongContainerType {
                expected: ContainerKind::Data,
                found: header.kind,
            });
        }
        header.check_length(bytes)?;
        Ok(DataContainer {
            code: OperationCode(header.code),
            transaction: header.transaction,
            payload: bytes[ContainerHeader::LEN..].to_vec(),
        })
    }
}

/// Any container.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Container {
    Command(Command),
    Data(DataContainer),
    Response(Response),
    Event(Event),
}

impl Container {
    pub fn kind(&self) -> ContainerKind {
        match self {
            Container::Command(_) => ContainerKind::Command,
            Container::Data(_) => ContainerKind::Data,
            Container::Response(_) => ContainerKind::Response,
            Container::Event(_) => ContainerKind::Event,
        }
    }

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        Ok(match self {
            Container::Command(c) => c.encode(),
            Container::Data(d) => d.encode(),
            Container::Response(r) => r.encode(),
            Container::Event(e) => e.encode()?,
        })
    }

    pub fn decode(bytes: &[u8]) -> Result<Container, CodecError> {
        Ok(match ContainerHeader::decode(bytes)?.kind {
            ContainerKind::Command => Container::Command(Command::decode(bytes)?),
            ContainerKind::Data => Container::Data(DataContainer::decode(bytes)?),
            ContainerKind::Response => Container::Response(Response::decode(bytes)?),
            ContainerKind::Event => Container::Event(Event::decode(bytes)?),
        })
    }
}

// ---------------------------------------------------------------------------------------
// USB still-image class requests (libgphoto2 usb.c `ptp_usb_control_*`; docs/hardware.md)
// ---------------------------------------------------------------------------------------

/// The data of class request 0x64 Cancel: `u16 0x4001, u32 transaction id`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CancelRequest {
    pub transaction: TransactionId,
}

impl CancelRequest {
    pub const CODE: u16 = 0x4001;

    pub fn encode(&self) -> [u8; 6] {
        let mut out = [0u8; 6];
        out[0..2].copy_from_slice(&Self::CODE.to_le_bytes());
        out[2..6].copy_from_slice(&self.transaction.0.to_le_bytes());
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<CancelRequest, CodecError> {
        let mut r = Reader::new(bytes);
        let code = r.u16("cancel code")?;
        if code != Self::CODE {
            return Err(CodecError::BadCancelCode { code });
        }
        Ok(CancelRequest {
            transaction: TransactionId(r.u32("cancel transaction id")?),
        })
    }
}

/// The answer to class request 0x67 Get Device Status: `u16 length, u16 code`, then `u32`
/// parameters (length counts all of it).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceStatus {
    pub code: ResponseCode,
    pub params: Vec<u32>,
}

impl DeviceStatus {
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let length = u16::try_from(4 + 4 * self.params.len()).map_err(|_| CodecError::CountTooLarge {
            what: "device status",
            count: self.params.len(),
        })?;
        let mut out = Vec::with_capacity(usize::from(length));
        put_u16(&mut out, length);
        put_u16(&mut out, self.code.0);
        for &p in &self.params {
            put_u32(&mut out, p);
        }
        Ok(out)
    }

    /// Decodes a status; bytes past its length field are ignored (the host asks for a
    /// fixed-size buffer).
    pub fn decode(bytes: &[u8]) -> Result<DeviceStatus, CodecError> {
        let mut r = Reader::new(bytes);
        let length = r.u16("status length")?;
        let code = ResponseCode(r.u16("status code")?);
        if length < 4 || (length - 4) % 4 != 0 {
            return Err(CodecError::BadStatusLength { length });
        }
        let params = (0..(length - 4) / 4)
            .map(|_| r.u32("status parameter"))
            .collect::<Result<_, _>>()?;
        Ok(DeviceStatus { code, params })
    }
}

// ---------------------------------------------------------------------------------------
// Data types and property values
// ---------------------------------------------------------------------------------------

/// A fixed-size scalar of a property value.
trait Scalar: Sized + Copy {
    const SIZE: usize;
    fn read(r: &mut Reader<'_>) -> Result<Self, CodecError>;
    fn write(self, out: &mut Vec<u8>);
}

macro_rules! scalar {
    ($($t:ty),*) => {
        $(impl Scalar for $t {
            const SIZE: usize = size_of::<$t>();
            fn read(r: &mut Reader<'_>) -> Result<Self, CodecError> {
                Ok(<$t>::from_le_bytes(r.bytes(stringify!($t))?))
            }
            fn write(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        })*
    };
}
scalar!(i8, u8, i16, u16, i32, u32, i64, u64);

/// INT128 and UINT128 are kept as their 16 little-endian bytes.
impl Scalar for [u8; 16] {
    const SIZE: usize = 16;
    fn read(r: &mut Reader<'_>) -> Result<Self, CodecError> {
        r.bytes("128-bit value")
    }
    fn write(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self);
    }
}

fn write_scalar_array<T: Scalar>(out: &mut Vec<u8>, values: &[T]) -> Result<(), CodecError> {
    put_count(out, "array value", values.len())?;
    for &v in values {
        v.write(out);
    }
    Ok(())
}

/// Declares [`DataType`] and [`PropValue`] together: one scalar and one array variant per
/// element type, plus the string. Codes: ptp.h `PTP_DTC_*` (array = 0x4000 | element).
macro_rules! data_types {
    ($($scalar:ident / $array:ident : $t:ty = $code:literal, $text:literal;)*) => {
        /// A property's data type (ptp.h `PTP_DTC_*`).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum DataType {
            $($scalar, $array,)*
            String,
        }

        impl DataType {
            /// Every data type, scalars and arrays in code order, then the string.
            pub const ALL: [DataType; 21] = [$(DataType::$scalar,)* $(DataType::$array,)* DataType::String];

            pub fn from_code(code: u16) -> Result<DataType, CodecError> {
                match code {
                    $($code => Ok(DataType::$scalar),)*
                    $(c if c == 0x4000 | $code => Ok(DataType::$array),)*
                    0xFFFF => Ok(DataType::String),
                    _ => Err(CodecError::UnknownDataType { code }),
                }
            }

            pub fn code(self) -> u16 {
                match self {
                    $(DataType::$scalar => $code, DataType::$array => 0x4000 | $code,)*
                    DataType::String => 0xFFFF,
                }
            }

            fn name(self) -> String {
                match self {
                    $(DataType::$scalar => $text.to_string(), DataType::$array => format!("A{}", $text),)*
                    DataType::String => "STR".to_string(),
                }
            }
        }

        /// A property value of any standard data type.
        #[derive(Clone, Debug, PartialEq, Eq, Hash)]
        pub enum PropValue {
            $($scalar($t), $array(Vec<$t>),)*
            String(String),
        }

        impl PropValue {
            pub fn data_type(&self) -> DataType {
                match self {
                    $(PropValue::$scalar(_) => DataType::$scalar, PropValue::$array(_) => DataType::$array,)*
                    PropValue::String(_) => DataType::String,
                }
            }

            /// Reads one value. Layout: ptp-pack.c `ptp_unpack_DPV`.
            fn read(data_type: DataType, r: &mut Reader<'_>) -> Result<PropValue, CodecError> {
                Ok(match data_type {
                    $(DataType::$scalar => PropValue::$scalar(<$t as Scalar>::read(r)?),
                      DataType::$array => PropValue::$array(r.array("array value", <$t as Scalar>::SIZE, |r| <$t as Scalar>::read(r))?),)*
                    DataType::String => PropValue::String(r.string("string value")?),
                })
            }

            fn write(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
                match self {
                    $(PropValue::$scalar(v) => { v.write(out); Ok(()) }
                      PropValue::$array(v) => write_scalar_array(out, v),)*
                    PropValue::String(s) => put_string(out, s),
                }
            }
        }
    };
}

data_types! {
    Int8 / Int8Array: i8 = 0x0001, "INT8";
    UInt8 / UInt8Array: u8 = 0x0002, "UINT8";
    Int16 / Int16Array: i16 = 0x0003, "INT16";
    UInt16 / UInt16Array: u16 = 0x0004, "UINT16";
    Int32 / Int32Array: i32 = 0x0005, "INT32";
    UInt32 / UInt32Array: u32 = 0x0006, "UINT32";
    Int64 / Int64Array: i64 = 0x0007, "INT64";
    UInt64 / UInt64Array: u64 = 0x0008, "UINT64";
    Int128 / Int128Array: [u8; 16] = 0x0009, "INT128";
    UInt128 / UInt128Array: [u8; 16] = 0x000A, "UINT128";
}

impl fmt::Display for DataType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({:#06x})", self.name(), self.code())
    }
}

impl PropValue {
    /// The value alone, as GetDevicePropValue's data phase carries it.
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let mut out = Vec::new();
        self.write(&mut out)?;
        Ok(out)
    }

    /// Decodes a value that must fill `bytes` exactly.
    pub fn decode(data_type: DataType, bytes: &[u8]) -> Result<PropValue, CodecError> {
        let mut r = Reader::new(bytes);
        let v = PropValue::read(data_type, &mut r)?;
        match r.remaining() {
            0 => Ok(v),
            extra => Err(CodecError::TrailingBytes { extra }),
        }
    }

    /// The value of an integer scalar up to 64 bits, widened; `None` for other types.
    pub fn as_i128(&self) -> Option<i128> {
        Some(match *self {
            PropValue::Int8(v) => v.into(),
            PropValue::UInt8(v) => v.into(),
            PropValue::Int16(v) => v.into(),
            PropValue::UInt16(v) => v.into(),
            PropValue::Int32(v) => v.into(),
            PropValue::UInt32(v) => v.into(),
            PropValue::Int64(v) => v.into(),
            PropValue::UInt64(v) => v.into(),
            _ => return None,
        })
    }
}

// ---------------------------------------------------------------------------------------
// Datasets
// ---------------------------------------------------------------------------------------

/// The DeviceInfo dataset (GetDeviceInfo). Layout: ptp-pack.c `ptp_unpack_DI`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// PTP version × 100 (100 for 1.00).
    pub standard_version: u16,
    /// 0 for a neutral device; vendor ids switch libgphoto2 into vendor paths.
    pub vendor_extension_id: u32,
    pub vendor_extension_version: u16,
    pub vendor_extension_desc: String,
    pub functional_mode: u16,
    pub operations_supported: Vec<OperationCode>,
    pub events_supported: Vec<EventCode>,
    pub device_properties_supported: Vec<PropertyCode>,
    pub capture_formats: Vec<ObjectFormat>,
    pub image_formats: Vec<ObjectFormat>,
    pub manufacturer: String,
    pub model: String,
    pub device_version: String,
    pub serial_number: String,
}

impl DeviceInfo {
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let mut out = Vec::new();
        put_u16(&mut out, self.standard_version);
        put_u32(&mut out, self.vendor_extension_id);
        put_u16(&mut out, self.vendor_extension_version);
        put_string(&mut out, &self.vendor_extension_desc)?;
        put_u16(&mut out, self.functional_mode);
        put_u16_array(
            &mut out,
            "operations",
            self.operations_supported.iter().map(|c| c.0),
        )?;
        put_u16_array(&mut out, "events", self.events_supported.iter().map(|c| c.0))?;
        put_u16_array(
            &mut out,
            "properties",
            self.device_properties_supported.iter().map(|c| c.0),
        )?;
        put_u16_array(
            &mut out,
            "capture formats",
            self.capture_formats.iter().map(|c| c.0),
        )?;
        put_u16_array(&mut out, "image formats", self.image_formats.iter().map(|c| c.0))?;
        put_string(&mut out, &self.manufacturer)?;
        put_string(&mut out, &self.model)?;
        put_string(&mut out, &self.device_version)?;
        put_string(&mut out, &self.serial_number)?;
        Ok(out)
    }

    pub fn decode(bytes: &[u8]) -> Result<DeviceInfo, CodecError> {
        let mut r = Reader::new(bytes);
        Ok(DeviceInfo {
            standard_version: r.u16("StandardVersion")?,
            vendor_extension_id: r.u32("VendorExtensionID")?,
            vendor_extension_version: r.u16("VendorExtensionVersion")?,
            vendor_extension_desc: r.string("VendorExtensionDesc")?,
            functional_mode: r.u16("FunctionalMode")?,
            operations_supported: r.array("OperationsSupported", 2, |r| {
                Ok(OperationCode(r.u16("operation")?))
            })?,
            events_supported: r.array("EventsSupported", 2, |r| Ok(EventCode(r.u16("event")?)))?,
            device_properties_supported: r.array("DevicePropertiesSupported", 2, |r| {
                Ok(PropertyCode(r.u16("property")?))
            })?,
            capture_formats: r.array("CaptureFormats", 2, |r| Ok(ObjectFormat(r.u16("format")?)))?,
            image_formats: r.array("ImageFormats", 2, |r| Ok(ObjectFormat(r.u16("format")?)))?,
            manufacturer: r.string("Manufacturer")?,
            model: r.string("Model")?,
            device_version: r.string("DeviceVersion")?,
            serial_number: r.string("SerialNumber")?,
        })
    }

    pub fn supports(&self, operation: OperationCode) -> bool {
        self.operations_supported.contains(&operation)
    }
}

/// The StorageInfo dataset (GetStorageInfo). Layout: ptp-pack.c `ptp_unpack_SI`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StorageInfo {
    pub storage_type: u16,
    pub filesystem_type: u16,
    pub access_capability: u16,
    pub max_capacity: u64,
    pub free_space_bytes: u64,
    pub free_space_images: u32,
    pub description: String,
    pub volume_label: String,
}

impl StorageInfo {
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let mut out = Vec::new();
        put_u16(&mut out, self.storage_type);
        put_u16(&mut out, self.filesystem_type);
        put_u16(&mut out, self.access_capability);
        put_u64(&mut out, self.max_capacity);
        put_u64(&mut out, self.free_space_bytes);
        put_u32(&mut out, self.free_space_images);
        put_string(&mut out, &self.description)?;
        put_string(&mut out, &self.volume_label)?;
        Ok(out)
    }

    pub fn decode(bytes: &[u8]) -> Result<StorageInfo, CodecError> {
        let mut r = Reader::new(bytes);
        Ok(StorageInfo {
            storage_type: r.u16("StorageType")?,
            filesystem_type: r.u16("FilesystemType")?,
            access_capability: r.u16("AccessCapability")?,
            max_capacity: r.u64("MaxCapability")?,
            free_space_bytes: r.u64("FreeSpaceInBytes")?,
            free_space_images: r.u32("FreeSpaceInImages")?,
            description: r.string("StorageDescription")?,
            volume_label: r.string("VolumeLabel")?,
        })
    }
}

/// The ObjectInfo dataset (GetObjectInfo). Layout: ptp-pack.c `ptp_unpack_OI` and
/// `ptp_pack_OI` (which writes the three trailing strings: capture date, modification date,
/// keywords). Dates are ISO 8601 strings ("YYYYMMDDThhmmss"), kept as text. The 64-bit
/// compressed size some Samsung phones send (libgphoto2 `ocs64`) is not handled.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ObjectInfo {
    pub storage_id: StorageId,
    pub object_format: ObjectFormat,
    pub protection_status: u16,
    /// 0xFFFFFFFF for objects of 4 GiB or more.
    pub compressed_size: u32,
    pub thumb_format: ObjectFormat,
    pub thumb_compressed_size: u32,
    pub thumb_pix_width: u32,
    pub thumb_pix_height: u32,
    pub image_pix_width: u32,
    pub image_pix_height: u32,
    pub image_bit_depth: u32,
    pub parent_object: ObjectHandle,
    pub association_type: u16,
    pub association_desc: u32,
    pub sequence_number: u32,
    pub filename: String,
    pub capture_date: String,
    pub modification_date: String,
    pub keywords: String,
}

impl ObjectInfo {
    /// Offset of the filename's count byte (ptp-pack.c `PTP_oi_filenamelen`).
    pub const FILENAME_OFFSET: usize = 52;

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let mut out = Vec::new();
        put_u32(&mut out, self.storage_id.0);
        put_u16(&mut out, self.object_format.0);
        put_u16(&mut out, self.protection_status);
        put_u32(&mut out, self.compressed_size);
        put_u16(&mut out, self.thumb_format.0);
        put_u32(&mut out, self.thumb_compressed_size);
        put_u32(&mut out, self.thumb_pix_width);
        put_u32(&mut out, self.thumb_pix_height);
        put_u32(&mut out, self.image_pix_width);
        put_u32(&mut out, self.image_pix_height);
        put_u32(&mut out, self.image_bit_depth);
        put_u32(&mut out, self.parent_object.0);
        put_u16(&mut out, self.association_type);
        put_u32(&mut out, self.association_desc);
        put_u32(&mut out, self.sequence_number);
        put_string(&mut out, &self.filename)?;
        put_string(&mut out, &self.capture_date)?;
        put_string(&mut out, &self.modification_date)?;
        put_string(&mut out, &self.keywords)?;
        Ok(out)
    }

    pub fn decode(bytes: &[u8]) -> Result<ObjectInfo, CodecError> {
        let mut r = Reader::new(bytes);
        Ok(ObjectInfo {
            storage_id: StorageId(r.u32("StorageID")?),
            object_format: ObjectFormat(r.u16("ObjectFormat")?),
            protection_status: r.u16("ProtectionStatus")?,
            compressed_size: r.u32("ObjectCompressedSize")?,
            thumb_format: ObjectFormat(r.u16("ThumbFormat")?),
            thumb_compressed_size: r.u32("ThumbCompressedSize")?,
            thumb_pix_width: r.u32("ThumbPixWidth")?,
            thumb_pix_height: r.u32("ThumbPixHeight")?,
            image_pix_width: r.u32("ImagePixWidth")?,
            image_pix_height: r.u32("ImagePixHeight")?,
            image_bit_depth: r.u32("ImageBitDepth")?,
            parent_object: ObjectHandle(r.u32("ParentObject")?),
            association_type: r.u16("AssociationType")?,
            association_desc: r.u32("AssociationDesc")?,
            sequence_number: r.u32("SequenceNumber")?,
            filename: r.string("Filename")?,
            capture_date: r.string("CaptureDate")?,
            modification_date: r.string("ModificationDate")?,
            keywords: r.string("Keywords")?,
        })
    }
}

/// The values a property accepts (ptp.h `PTP_DPFF_*`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PropForm {
    /// Flag 0: any value of the type.
    None,
    /// Flag 1: minimum, maximum, step.
    Range {
        min: PropValue,
        max: PropValue,
        step: PropValue,
    },
    /// Flag 2: a `u16` count, then the values.
    Enumeration(Vec<PropValue>),
}

/// The DevicePropDesc dataset (GetDevicePropDesc): `u16 code, u16 type, u8 GetSet`, factory
/// default, current value, `u8` form flag, form. Layout: ptp-pack.c `ptp_unpack_DPD`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DevicePropDesc {
    pub code: PropertyCode,
    pub data_type: DataType,
    /// GetSet: 0 read-only, 1 read/write.
    pub writable: bool,
    pub factory_default: PropValue,
    pub current: PropValue,
    pub form: PropForm,
}

impl DevicePropDesc {
    /// Every value of the description, for type checks.
    fn values(&self) -> impl Iterator<Item = &PropValue> {
        let form: Vec<&PropValue> = match &self.form {
            PropForm::None => vec![],
            PropForm::Range { min, max, step } => vec![min, max, step],
            PropForm::Enumeration(values) => values.iter().collect(),
        };
        [&self.factory_default, &self.current].into_iter().chain(form)
    }

    /// Whether `value` has the property's type and its form allows it.
    pub fn allows(&self, value: &PropValue) -> bool {
        if value.data_type() != self.data_type {
            return false;
        }
        match &self.form {
            PropForm::None => true,
            PropForm::Enumeration(values) => values.contains(value),
            PropForm::Range { min, max, step } => {
                match (value.as_i128(), min.as_i128(), max.as_i128(), step.as_i128()) {
                    (Some(v), Some(lo), Some(hi), Some(st)) => {
                        lo <= v && v <= hi && (st == 0 || (v - lo) % st == 0)
                    }
                    _ => false,
                }
            }
        }
    }

    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        if let Some(v) = self.values().find(|v| v.data_type() != self.data_type) {
            return Err(CodecError::TypeMismatch {
                expected: self.data_type,
                found: v.data_type(),
            });
        }
        let mut out = Vec::new();
        put_u16(&mut out, self.code.0);
        put_u16(&mut out, self.data_type.code());
        out.push(u8::from(self.writable));
        self.factory_default.write(&mut out)?;
        self.current.write(&mut out)?;
        match &self.form {
            PropForm::None => out.push(0),
            PropForm::Range { min, max, step } => {
                out.push(1);
                min.write(&mut out)?;
                max.write(&mut out)?;
                step.write(&mut out)?;
            }
            PropForm::Enumeration(values) => {
                out.push(2);
                let n = u16::try_from(values.len()).map_err(|_| CodecError::CountTooLarge {
                    what: "enumeration",
                    count: values.len(),
                })?;
                put_u16(&mut out, n);
                for v in values {
                    v.write(&mut out)?;
                }
            }
        }
        Ok(out)
    }

    pub fn decode(bytes: &[u8]) -> Result<DevicePropDesc, CodecError> {
        let mut r = Reader::new(bytes);
        let code = PropertyCode(r.u16("DevicePropertyCode")?);
        let data_type = DataType::from_code(r.u16("DataType")?)?;
        let writable = match r.u8("GetSet")? {
            0 => false,
            1 => true,
            value => return Err(CodecError::BadGetSet { value }),
        };
        let factory_default = PropValue::read(data_type, &mut r)?;
        let current = PropValue::read(data_type, &mut r)?;
        let form = match r.u8("FormFlag")? {
            0 => PropForm::None,
            1 => PropForm::Range {
                min: PropValue::read(data_type, &mut r)?,
                max: PropValue::read(data_type, &mut r)?,
                step: PropValue::read(data_type, &mut r)?,
            },
            2 => {
                let n = r.u16("NumberOfValues")?;
                let values = (0..n)
                    .map(|_| PropValue::read(data_type, &mut r))
                    .collect::<Result<_, _>>()?;
                PropForm::Enumeration(values)
            }
            flag => return Err(CodecError::UnknownFormFlag { flag }),
        };
        Ok(DevicePropDesc {
            code,
            data_type,
            writable,
            factory_default,
            current,
            form,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tid(n: u32) -> TransactionId {
        TransactionId(n)
    }

    fn sample_device_info() -> DeviceInfo {
        DeviceInfo {
            standard_version: 100,
            vendor_extension_id: 0,
            vendor_extension_version: 0,
            vendor_extension_desc: "ext".to_string(),
            functional_mode: 0,
            operations_supported: vec![OperationCode::GET_DEVICE_INFO, OperationCode::INITIATE_CAPTURE],
            events_supported: vec![EventCode::OBJECT_ADDED, EventCode::CAPTURE_COMPLETE],
            device_properties_supported: vec![PropertyCode::FLASH_MODE, PropertyCode::EXPOSURE_INDEX],
            capture_formats: vec![ObjectFormat::EXIF_JPEG],
            image_formats: vec![],
            manufacturer: "paintdome".to_string(),
            model: "Kamera «Ω»".to_string(),
            device_version: "1.0".to_string(),
            serial_number: "SN0001".to_string(),
        }
    }

    fn sample_storage_info() -> StorageInfo {
        StorageInfo {
            storage_type: 4,
            filesystem_type: 2,
            access_capability: 0,
            max_capacity: 1 << 33,
            free_space_bytes: 123_456_789_012,
            free_space_images: 999,
            description: "card".to_string(),
            volume_label: String::new(),
        }
    }

    fn sample_object_info() -> ObjectInfo {
        ObjectInfo {
            storage_id: StorageId(0x0001_0001),
            object_format: ObjectFormat::EXIF_JPEG,
            protection_status: 0,
            compressed_size: 4_000_000,
            thumb_format: ObjectFormat::EXIF_JPEG,
            thumb_compressed_size: 8000,
            thumb_pix_width: 160,
            thumb_pix_height: 120,
            image_pix_width: 4000,
            image_pix_height: 3000,
            image_bit_depth: 24,
            parent_object: ObjectHandle(0),
            association_type: 0,
            association_desc: 0,
            sequence_number: 7,
            filename: "IMG_0001.JPG".to_string(),
            capture_date: "20260101T120000".to_string(),
            modification_date: "20260101T120001".to_string(),
            keywords: "dome".to_string(),
        }
    }

    fn iso_desc() -> DevicePropDesc {
        DevicePropDesc {
            code: PropertyCode::EXPOSURE_INDEX,
            data_type: DataType::UInt16,
            writable: true,
            factory_default: PropValue::UInt16(100),
            current: PropValue::UInt16(100),
            form: PropForm::Enumeration(vec![
                PropValue::UInt16(100),
                PropValue::UInt16(200),
                PropValue::UInt16(400),
            ]),
        }
    }

    fn range_desc() -> DevicePropDesc {
        DevicePropDesc {
            code: PropertyCode::EXPOSURE_TIME,
            data_type: DataType::UInt32,
            writable: false,
            factory_default: PropValue::UInt32(100),
            current: PropValue::UInt32(250),
            form: PropForm::Range {
                min: PropValue::UInt32(1),
                max: PropValue::UInt32(150_000),
                step: PropValue::UInt32(1),
            },
        }
    }

    fn string_desc() -> DevicePropDesc {
        DevicePropDesc {
            code: PropertyCode(0x501E),
            data_type: DataType::String,
            writable: true,
            factory_default: PropValue::String(String::new()),
            current: PropValue::String("Rump".to_string()),
            form: PropForm::None,
        }
    }

    /// One value of every data type, with non-trivial contents.
    fn value_of(data_type: DataType) -> PropValue {
        let wide: [u8; 16] = std::array::from_fn(|i| i as u8 * 17);
        match data_type {
            DataType::Int8 => PropValue::Int8(-5),
            DataType::UInt8 => PropValue::UInt8(200),
            DataType::Int16 => PropValue::Int16(-3000),
            DataType::UInt16 => PropValue::UInt16(400),
            DataType::Int32 => PropValue::Int32(-70_000),
            DataType::UInt32 => PropValue::UInt32(0xDEAD_BEEF),
            DataType::Int64 => PropValue::Int64(-1 << 40),
            DataType::UInt64 => PropValue::UInt64(u64::MAX - 1),
            DataType::Int128 => PropValue::Int128(wide),
            DataType::UInt128 => PropValue::UInt128(wide),
            DataType::Int8Array => PropValue::Int8Array(vec![-1, 0, 1]),
            DataType::UInt8Array => PropValue::UInt8Array(vec![1, 2, 3, 255]),
            DataType::Int16Array => PropValue::Int16Array(vec![-2, 2]),
            DataType::UInt16Array => PropValue::UInt16Array(vec![50, 100, 200]),
            DataType::Int32Array => PropValue::Int32Array(vec![i32::MIN, i32::MAX]),
            DataType::UInt32Array => PropValue::UInt32Array(vec![]),
            DataType::Int64Array => PropValue::Int64Array(vec![i64::MIN]),
            DataType::UInt64Array => PropValue::UInt64Array(vec![1, u64::MAX]),
            DataType::Int128Array => PropValue::Int128Array(vec![wide, [0; 16]]),
            DataType::UInt128Array => PropValue::UInt128Array(vec![wide]),
            DataType::String => PropValue::String("ISO 100 ✓".to_string()),
        }
    }

    fn command(code: OperationCode, t: u32, params: &[u32]) -> Command {
        Command {
            code,
            transaction: tid(t),
            params: Params::new(params).unwrap(),
        }
    }

    /// Every container kind, with 0 to 5 parameters (3 for events) and data payloads.
    fn sample_containers() -> Vec<Container> {
        let mut out = Vec::new();
        for n in 0..=5 {
            let params: Vec<u32> = (0..n).map(|i| 0x1111_1111 * (i + 1)).collect();
            out.push(Container::Command(command(OperationCode::GET_OBJECT, 7, &params)));
            out.push(Container::Response(Response {
                code: ResponseCode::OK,
                transaction: tid(7),
                params: Params::new(&params).unwrap(),
            }));
            if n <= 3 {
                out.push(Container::Event(Event {
                    code: EventCode::OBJECT_ADDED,
                    transaction: tid(8),
                    params: Params::new(&params).unwrap(),
                }));
            }
        }
        for len in [0usize, 1, 500] {
            out.push(Container::Data(DataContainer {
                code: OperationCode::GET_OBJECT,
                transaction: tid(9),
                payload: (0..len).map(|i| i as u8).collect(),
            }));
        }
        out
    }

    // -- layouts, checked byte by byte against ptp.h / ptp-pack.c ---------------------

    #[test]
    fn open_session_command_layout() {
        let bytes = command(OperationCode::OPEN_SESSION, 0, &[1]).encode();
        assert_eq!(bytes, [16, 0, 0, 0, 1, 0, 0x02, 0x10, 0, 0, 0, 0, 1, 0, 0, 0]);
    }

    #[test]
    fn response_and_event_layouts() {
        let r = Response {
            code: ResponseCode::DEVICE_BUSY,
            transaction: tid(0x0102_0304),
            params: Params::default(),
        };
        assert_eq!(r.encode(), [12, 0, 0, 0, 3, 0, 0x19, 0x20, 4, 3, 2, 1]);
        let e = Event {
            code: EventCode::CAPTURE_COMPLETE,
            transaction: tid(5),
            params: Params::from([5]),
        };
        assert_eq!(
            e.encode().unwrap(),
            [16, 0, 0, 0, 4, 0, 0x0D, 0x40, 5, 0, 0, 0, 5, 0, 0, 0]
        );
        let full = Event {
            params: Params::from([1, 2, 3]),
            ..e
        };
        assert_eq!(
            full.encode().unwrap().len(),
            24,
            "the interrupt endpoint's 24 bytes"
        );
    }

    #[test]
    fn data_layout_and_unbounded_length() {
        let d = DataContainer {
            code: OperationCode::GET_DEVICE_INFO,
            transaction: tid(1),
            payload: vec![0xAA, 0xBB],
        };
        assert_eq!(
            d.encode(),
            [14, 0, 0, 0, 2, 0, 0x01, 0x10, 1, 0, 0, 0, 0xAA, 0xBB]
        );

        let op = OperationCode::GET_OBJECT;
        let largest = u64::from(u32::MAX) - 13;
        assert_eq!(
            &encode_data_header(op, tid(2), largest)[..4],
            &0xFFFF_FFFEu32.to_le_bytes()
        );
        for len in [largest + 1, 5 << 30, u64::MAX] {
            let h = ContainerHeader::decode(&encode_data_header(op, tid(2), len)).unwrap();
            assert_eq!(h.length, UNBOUNDED_LENGTH, "{len} bytes");
            assert_eq!(h.payload_len(), None);
        }
        // An unbounded container's payload is everything after the header.
        let mut bytes = encode_data_header(op, tid(2), 5 << 30).to_vec();
        bytes.extend_from_slice(&[1, 2, 3]);
        let d = DataContainer::decode(&bytes).unwrap();
        assert_eq!(d.payload, [1, 2, 3]);
        assert_eq!(Container::decode(&bytes).unwrap(), Container::Data(d));
    }

    #[test]
    fn string_layout() {
        let mut out = Vec::new();
        put_string(&mut out, "Hi").unwrap();
        assert_eq!(out, [3, b'H', 0, b'i', 0, 0, 0], "count includes the NUL");
        out.clear();
        put_string(&mut out, "").unwrap();
        assert_eq!(out, [0]);
        // libgphoto2 packs the empty string as count 1 and a NUL: both read as "".
        assert_eq!(Reader::new(&[1, 0, 0]).string("s").unwrap(), "");
        assert_eq!(Reader::new(&[0]).string("s").unwrap(), "");
        // A non-BMP character takes a surrogate pair.
        out.clear();
        put_string(&mut out, "𝄞").unwrap();
        assert_eq!(out, [3, 0x34, 0xD8, 0x1E, 0xDD, 0, 0]);
        assert_eq!(Reader::new(&out).string("s").unwrap(), "𝄞");
    }

    #[test]
    fn string_limits() {
        let mut out = Vec::new();
        let longest = "x".repeat(254);
        put_string(&mut out, &longest).unwrap();
        assert_eq!(out[0], 255);
        assert_eq!(Reader::new(&out).string("s").unwrap(), longest);
        assert_eq!(
            put_string(&mut Vec::new(), &"x".repeat(255)),
            Err(CodecError::StringTooLong { units: 255 })
        );
    }

    #[test]
    fn dataset_offsets_match_ptp_pack() {
        // ptp_unpack_DI: VendorExtensionDesc at offset 8.
        let di = sample_device_info().encode().unwrap();
        assert_eq!(di[8], 4, "\"ext\" + NUL");
        assert_eq!(&di[9..11], &[b'e', 0]);
        // ptp_unpack_OI: PTP_oi_filenamelen = 52.
        let oi = sample_object_info().encode().unwrap();
        assert_eq!(
            usize::from(oi[ObjectInfo::FILENAME_OFFSET]),
            "IMG_0001.JPG".len() + 1
        );
        assert_eq!(
            &oi[8..12],
            &4_000_000u32.to_le_bytes(),
            "PTP_oi_ObjectCompressedSize = 8"
        );
        assert_eq!(&oi[48..52], &7u32.to_le_bytes(), "PTP_oi_SequenceNumber = 48");
        // ptp_unpack_SI: FreeSpaceInImages at 22, StorageDescription at 26.
        let si = sample_storage_info().encode().unwrap();
        assert_eq!(
            &si[6..14],
            &(1u64 << 33).to_le_bytes(),
            "PTP_si_MaxCapability = 6"
        );
        assert_eq!(&si[22..26], &999u32.to_le_bytes());
        assert_eq!(si[26], 5, "\"card\" + NUL");
    }

    #[test]
    fn device_prop_desc_layout() {
        // ptp_unpack_DPD: code, type, GetSet, default, current, form flag, form.
        let bytes = iso_desc().encode().unwrap();
        #[rustfmt::skip]
        let expected = [
            0x0F, 0x50, 0x04, 0x00, 0x01, 100, 0, 100, 0,
            0x02, 3, 0, 100, 0, 200, 0, 0x90, 0x01,
        ];
        assert_eq!(bytes, expected);
        let bytes = range_desc().encode().unwrap();
        assert_eq!(&bytes[..5], &[0x0D, 0x50, 0x06, 0x00, 0x00]);
        assert_eq!(bytes[13], 1, "range form flag");
        assert_eq!(bytes.len(), 5 + 4 + 4 + 1 + 12);
        let bytes = string_desc().encode().unwrap();
        assert_eq!(&bytes[2..4], &[0xFF, 0xFF]);
        assert_eq!(*bytes.last().unwrap(), 0, "form none");
    }

    #[test]
    fn value_layouts() {
        assert_eq!(PropValue::UInt16(100).encode().unwrap(), [100, 0]);
        assert_eq!(PropValue::Int32(-2).encode().unwrap(), [0xFE, 0xFF, 0xFF, 0xFF]);
        assert_eq!(
            PropValue::UInt16Array(vec![1, 2]).encode().unwrap(),
            [2, 0, 0, 0, 1, 0, 2, 0],
            "u32 count, then elements"
        );
        assert_eq!(PropValue::UInt128([7; 16]).encode().unwrap(), [7; 16]);
    }

    #[test]
    fn class_request_layouts() {
        let cancel = CancelRequest {
            transaction: tid(0x0A0B_0C0D),
        };
        assert_eq!(cancel.encode(), [0x01, 0x40, 0x0D, 0x0C, 0x0B, 0x0A]);
        assert_eq!(CancelRequest::decode(&cancel.encode()).unwrap(), cancel);
        assert_eq!(
            CancelRequest::decode(&[0x02, 0x40, 0, 0, 0, 0]),
            Err(CodecError::BadCancelCode { code: 0x4002 })
        );
        let status = DeviceStatus {
            code: ResponseCode::OK,
            params: vec![],
        };
        assert_eq!(status.encode().unwrap(), [4, 0, 0x01, 0x20]);
        let busy = DeviceStatus {
            code: ResponseCode::DEVICE_BUSY,
            params: vec![3],
        };
        let mut bytes = busy.encode().unwrap();
        assert_eq!(DeviceStatus::decode(&bytes).unwrap(), busy);
        bytes.extend_from_slice(&[0; 8]);
        assert_eq!(
            DeviceStatus::decode(&bytes).unwrap(),
            busy,
            "a larger buffer is fine"
        );
        assert_eq!(
            DeviceStatus::decode(&[6, 0, 1, 0x20, 0, 0]),
            Err(CodecError::BadStatusLength { length: 6 })
        );
    }

    // -- round trips -----------------------------------------------------------------

    #[test]
    fn containers_round_trip() {
        let samples = sample_containers();
        assert_eq!(samples.len(), 6 + 6 + 4 + 3);
        for c in samples {
            let bytes = c.encode().unwrap();
            assert_eq!(Container::decode(&bytes).unwrap(), c, "{c:?}");
            let header = ContainerHeader::decode(&bytes).unwrap();
            assert_eq!(header.kind, c.kind());
            assert_eq!(header.length as usize, bytes.len());
            assert_eq!(ContainerHeader::decode(&header.encode()).unwrap(), header);
        }
    }

    #[test]
    fn datasets_round_trip() {
        let di = sample_device_info();
        assert_eq!(DeviceInfo::decode(&di.encode().unwrap()).unwrap(), di);
        let si = sample_storage_info();
        assert_eq!(StorageInfo::decode(&si.encode().unwrap()).unwrap(), si);
        let oi = sample_object_info();
        assert_eq!(ObjectInfo::decode(&oi.encode().unwrap()).unwrap(), oi);
        for d in [iso_desc(), range_desc(), string_desc()] {
            assert_eq!(DevicePropDesc::decode(&d.encode().unwrap()).unwrap(), d);
        }
        let ids = [0x0001_0001, 0x0002_0001];
        assert_eq!(decode_u32_array(&encode_u32_array(&ids).unwrap()).unwrap(), ids);
        assert_eq!(
            decode_u32_array(&encode_u32_array(&[]).unwrap()).unwrap(),
            Vec::<u32>::new()
        );
    }

    #[test]
    fn datasets_ignore_trailing_fields() {
        let mut bytes = sample_device_info().encode().unwrap();
        bytes.extend_from_slice(&[1, 2, 3]);
        assert_eq!(DeviceInfo::decode(&bytes).unwrap(), sample_device_info());
    }

    #[test]
    fn every_data_type_round_trips() {
        let mut codes = Vec::new();
        for data_type in DataType::ALL {
            let value = value_of(data_type);
            assert_eq!(value.data_type(), data_type);
            let bytes = value.encode().unwrap();
            assert_eq!(
                PropValue::decode(data_type, &bytes).unwrap(),
                value,
                "{data_type}"
            );
            assert_eq!(DataType::from_code(data_type.code()).unwrap(), data_type);
            // In a description too, with the value in every slot of an enumeration.
            let desc = DevicePropDesc {
                code: PropertyCode(0xD000),
                data_type,
                writable: true,
                factory_default: value.clone(),
                current: value.clone(),
                form: PropForm::Enumeration(vec![value.clone(), value.clone()]),
            };
            assert_eq!(DevicePropDesc::decode(&desc.encode().unwrap()).unwrap(), desc);
            codes.push(data_type.code());
        }
        let mut expected: Vec<u16> = (1..=10).chain((1..=10).map(|c| 0x4000 | c)).collect();
        expected.push(0xFFFF);
        assert_eq!(codes, expected);
    }

    #[test]
    fn code_display_shows_name_and_hex() {
        assert_eq!(
            OperationCode::GET_DEVICE_INFO.to_string(),
            "GetDeviceInfo (0x1001)"
        );
        assert_eq!(ResponseCode::DEVICE_BUSY.to_string(), "DeviceBusy (0x2019)");
        assert_eq!(
            EventCode::CAPTURE_COMPLETE.to_string(),
            "CaptureComplete (0x400d)"
        );
        assert_eq!(PropertyCode::EXPOSURE_INDEX.to_string(), "ExposureIndex (0x500f)");
        assert_eq!(
            OperationCode(0x9008).to_string(),
            "0x9008",
            "vendor codes have no name"
        );
        assert_eq!(DataType::UInt16Array.to_string(), "AUINT16 (0x4004)");
        assert_eq!(DataType::String.to_string(), "STR (0xffff)");
    }

    #[test]
    fn codes_match_notes() {
        let ops = [
            (OperationCode::GET_DEVICE_INFO, 0x1001),
            (OperationCode::OPEN_SESSION, 0x1002),
            (OperationCode::CLOSE_SESSION, 0x1003),
            (OperationCode::GET_STORAGE_IDS, 0x1004),
            (OperationCode::GET_STORAGE_INFO, 0x1005),
            (OperationCode::GET_OBJECT_HANDLES, 0x1007),
            (OperationCode::GET_OBJECT_INFO, 0x1008),
            (OperationCode::GET_OBJECT, 0x1009),
            (OperationCode::DELETE_OBJECT, 0x100B),
            (OperationCode::INITIATE_CAPTURE, 0x100E),
            (OperationCode::GET_DEVICE_PROP_DESC, 0x1014),
            (OperationCode::GET_DEVICE_PROP_VALUE, 0x1015),
            (OperationCode::SET_DEVICE_PROP_VALUE, 0x1016),
        ];
        assert!(ops.iter().all(|(c, v)| c.0 == *v));
        let responses = [
            (ResponseCode::OK, 0x2001),
            (ResponseCode::GENERAL_ERROR, 0x2002),
            (ResponseCode::SESSION_NOT_OPEN, 0x2003),
            (ResponseCode::INVALID_TRANSACTION_ID, 0x2004),
            (ResponseCode::OPERATION_NOT_SUPPORTED, 0x2005),
            (ResponseCode::INVALID_OBJECT_HANDLE, 0x2009),
            (ResponseCode::DEVICE_PROP_NOT_SUPPORTED, 0x200A),
            (ResponseCode::STORE_FULL, 0x200C),
            (ResponseCode::DEVICE_BUSY, 0x2019),
            (ResponseCode::INVALID_DEVICE_PROP_VALUE, 0x201C),
            (ResponseCode::INVALID_PARAMETER, 0x201D),
            (ResponseCode::SESSION_ALREADY_OPENED, 0x201E),
            (ResponseCode::TRANSACTION_CANCELED, 0x201F),
        ];
        assert!(responses.iter().all(|(c, v)| c.0 == *v));
        let events = [
            (EventCode::OBJECT_ADDED, 0x4002),
            (EventCode::DEVICE_PROP_CHANGED, 0x4006),
            (EventCode::STORE_FULL, 0x400A),
            (EventCode::CAPTURE_COMPLETE, 0x400D),
        ];
        assert!(events.iter().all(|(c, v)| c.0 == *v));
        assert_eq!(
            [
                PropertyCode::FLASH_MODE.0,
                PropertyCode::EXPOSURE_TIME.0,
                PropertyCode::EXPOSURE_INDEX.0
            ],
            [0x500C, 0x500D, 0x500F]
        );
        assert_eq!(
            [FlashMode::AUTO.0, FlashMode::OFF.0, FlashMode::FILL.0],
            [1, 2, 3]
        );
    }

    #[test]
    fn range_and_enumeration_allow() {
        let iso = iso_desc();
        assert!(iso.allows(&PropValue::UInt16(200)));
        assert!(!iso.allows(&PropValue::UInt16(300)));
        assert!(!iso.allows(&PropValue::UInt32(200)), "wrong type");
        let mut exposure = range_desc();
        assert!(exposure.allows(&PropValue::UInt32(150_000)));
        assert!(!exposure.allows(&PropValue::UInt32(0)));
        assert!(!exposure.allows(&PropValue::UInt32(150_001)));
        exposure.form = PropForm::Range {
            min: PropValue::UInt32(10),
            max: PropValue::UInt32(100),
            step: PropValue::UInt32(10),
        };
        assert!(exposure.allows(&PropValue::UInt32(40)));
        assert!(!exposure.allows(&PropValue::UInt32(45)), "off the step");
    }

    // -- malformed input: each class gives its own error -----------------------------

    #[test]
    fn short_packets_are_truncated() {
        for n in 0..12 {
            let bytes = vec![0u8; n];
            assert!(
                matches!(ContainerHeader::decode(&bytes), Err(CodecError::Truncated { .. })),
                "{n} bytes"
            );
        }
    }

    #[test]
    fn bad_lengths() {
        let good = command(OperationCode::GET_OBJECT, 3, &[9]).encode();
        let with_length = |length: u32| {
            let mut b = good.clone();
            b[..4].copy_from_slice(&length.to_le_bytes());
            b
        };
        assert_eq!(
            Command::decode(&with_length(11)),
            Err(CodecError::LengthTooSmall { length: 11 })
        );
        assert_eq!(
            Command::decode(&with_length(20)),
            Err(CodecError::LengthPastEnd {
                length: 20,
                available: 16
            })
        );
        assert_eq!(
            Command::decode(&with_length(0xFFFF_FFFF)),
            Err(CodecError::LengthPastEnd {
                length: 0xFFFF_FFFF,
                available: 16
            }),
            "only data may be unbounded"
        );
        let mut long = good.clone();
        long.push(0);
        assert_eq!(
            Command::decode(&long),
            Err(CodecError::LengthMismatch {
                length: 16,
                actual: 17
            })
        );
        let mut odd = with_length(15);
        odd.truncate(15);
        assert_eq!(
            Command::decode(&odd),
            Err(CodecError::BadParamLength { length: 15 })
        );
        let mut data = DataContainer {
            code: OperationCode::GET_OBJECT,
            transaction: tid(3),
            payload: vec![1, 2, 3],
        }
        .encode();
        data.pop();
        assert_eq!(
            DataContainer::decode(&data),
            Err(CodecError::LengthPastEnd {
                length: 15,
                available: 14
            })
        );
    }

    #[test]
    fn too_many_params() {
        let six = {
            let mut b = command(OperationCode::GET_OBJECT, 1, &[1, 2, 3, 4, 5]).encode();
            b.extend_from_slice(&6u32.to_le_bytes());
            b[..4].copy_from_slice(&36u32.to_le_bytes());
            b
        };
        assert_eq!(
            Command::decode(&six),
            Err(CodecError::TooManyParams { count: 6, max: 5 })
        );
        assert_eq!(
            Params::new(&[0; 6]),
            Err(CodecError::TooManyParams { count: 6, max: 5 })
        );
        let four = Event {
            code: EventCode::OBJECT_ADDED,
            transaction: tid(1),
            params: Params::from([1, 2, 3, 4]),
        };
        assert_eq!(four.encode(), Err(CodecError::TooManyParams { count: 4, max: 3 }));
        let mut bytes = command(OperationCode(0x4002), 1, &[1, 2, 3, 4]).encode();
        bytes[4] = 4;
        assert_eq!(
            Event::decode(&bytes),
            Err(CodecError::TooManyParams { count: 4, max: 3 })
        );
    }

    #[test]
    fn wrong_and_unknown_container_types() {
        let cmd = command(OperationCode::GET_OBJECT, 1, &[1]).encode();
        assert_eq!(
            Response::decode(&cmd),
            Err(CodecError::WrongContainerType {
                expected: ContainerKind::Response,
                found: ContainerKind::Command
            })
        );
        assert!(matches!(
            DataContainer::decode(&cmd),
            Err(CodecError::WrongContainerType { .. })
        ));
        assert!(matches!(
            Event::decode(&cmd),
            Err(CodecError::WrongContainerType { .. })
        ));
        for kind in [0u16, 5, 0xFFFF] {
            let mut b = cmd.clone();
            b[4..6].copy_from_slice(&kind.to_le_bytes());
            assert_eq!(
                Container::decode(&b),
                Err(CodecError::UnknownContainerType { code: kind })
            );
        }
    }

    #[test]
    fn bad_strings() {
        // An unpaired high surrogate, and a lone low one.
        for unit in [0xD800u16, 0xDC00] {
            let [lo, hi] = unit.to_le_bytes();
            let bytes = [2, lo, hi, 0, 0];
            assert_eq!(
                Reader::new(&bytes).string("s"),
                Err(CodecError::BadUtf16 { offset: 0 }),
                "{unit:#x}"
            );
        }
        assert_eq!(
            Reader::new(&[2, b'a', 0, b'b', 0]).string("s"),
            Err(CodecError::StringNotTerminated { offset: 0 })
        );
        assert!(matches!(
            Reader::new(&[5, b'a', 0]).string("s"),
            Err(CodecError::Truncated {
                needed: 10,
                available: 2,
                ..
            })
        ));
        // In a dataset: the model string of a DeviceInfo gets a lone surrogate.
        let mut info = sample_device_info();
        info.model = "ab".to_string();
        let mut bytes = info.encode().unwrap();
        let at = bytes.windows(4).position(|w| w == [b'a', 0, b'b', 0]).unwrap();
        bytes[at..at + 2].copy_from_slice(&0xDBFFu16.to_le_bytes());
        assert!(matches!(
            DeviceInfo::decode(&bytes),
            Err(CodecError::BadUtf16 { .. })
        ));
    }

    #[test]
    fn arrays_past_the_data() {
        // A count of 2^32-1 with no elements must fail without allocating for them.
        let bytes = [0xFF, 0xFF, 0xFF, 0xFF, 1, 0];
        assert_eq!(
            decode_u32_array(&bytes),
            Err(CodecError::ArrayPastEnd {
                offset: 0,
                count: u32::MAX,
                element_size: 4,
                available: 2
            })
        );
        assert!(matches!(
            PropValue::decode(DataType::UInt64Array, &[3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]),
            Err(CodecError::ArrayPastEnd {
                count: 3,
                element_size: 8,
                ..
            })
        ));
        let mut info = sample_device_info().encode().unwrap();
        // OperationsSupported's count follows desc (1 + 4·2 bytes) and FunctionalMode.
        let at = 8 + 9 + 2;
        info[at..at + 4].copy_from_slice(&1000u32.to_le_bytes());
        assert!(matches!(
            DeviceInfo::decode(&info),
            Err(CodecError::ArrayPastEnd { count: 1000, .. })
        ));
    }

    #[test]
    fn unknown_types_flags_and_getset() {
        for code in [0x0000, 0x000B, 0x4000, 0x400B, 0x8001, 0xFFFE] {
            assert_eq!(
                DataType::from_code(code),
                Err(CodecError::UnknownDataType { code })
            );
        }
        let mut bytes = iso_desc().encode().unwrap();
        bytes[2..4].copy_from_slice(&0x0011u16.to_le_bytes());
        assert_eq!(
            DevicePropDesc::decode(&bytes),
            Err(CodecError::UnknownDataType { code: 0x0011 })
        );
        let mut bytes = iso_desc().encode().unwrap();
        bytes[4] = 2;
        assert_eq!(
            DevicePropDesc::decode(&bytes),
            Err(CodecError::BadGetSet { value: 2 })
        );
        let mut bytes = iso_desc().encode().unwrap();
        bytes[9] = 3;
        assert_eq!(
            DevicePropDesc::decode(&bytes),
            Err(CodecError::UnknownFormFlag { flag: 3 })
        );
        let mut mixed = iso_desc();
        mixed.form = PropForm::Enumeration(vec![PropValue::UInt32(1)]);
        assert_eq!(
            mixed.encode(),
            Err(CodecError::TypeMismatch {
                expected: DataType::UInt16,
                found: DataType::UInt32
            })
        );
        assert_eq!(
            PropValue::decode(DataType::UInt16, &[1, 0, 0]),
            Err(CodecError::TrailingBytes { extra: 1 })
        );
    }

    // -- mutation: truncate and corrupt every valid encoding at every offset -----------

    type Decoder = Box<dyn Fn(&[u8]) -> Result<(), CodecError> + std::panic::RefUnwindSafe>;

    /// Every valid encoding, with the decoder that reads it.
    fn corpus() -> Vec<(String, Vec<u8>, Decoder)> {
        let mut out: Vec<(String, Vec<u8>, Decoder)> = Vec::new();
        for c in sample_containers() {
            out.push((
                format!("{c:?}"),
                c.encode().unwrap(),
                Box::new(|b| Container::decode(b).map(drop)),
            ));
        }
        out.push((
            "DeviceInfo".into(),
            sample_device_info().encode().unwrap(),
            Box::new(|b| DeviceInfo::decode(b).map(drop)),
        ));
        out.push((
            "StorageInfo".into(),
            sample_storage_info().encode().unwrap(),
            Box::new(|b| StorageInfo::decode(b).map(drop)),
        ));
        out.push((
            "ObjectInfo".into(),
            sample_object_info().encode().unwrap(),
            Box::new(|b| ObjectInfo::decode(b).map(drop)),
        ));
        for d in [iso_desc(), range_desc(), string_desc()] {
            out.push((
                format!("{:?}", d.code),
                d.encode().unwrap(),
                Box::new(|b| DevicePropDesc::decode(b).map(drop)),
            ));
        }
        for t in DataType::ALL {
            out.push((
                format!("{t}"),
                value_of(t).encode().unwrap(),
                Box::new(move |b| PropValue::decode(t, b).map(drop)),
            ));
        }
        out.push((
            "u32 array".into(),
            encode_u32_array(&[1, 2, 3]).unwrap(),
            Box::new(|b| decode_u32_array(b).map(drop)),
        ));
        out.push((
            "DeviceStatus".into(),
            DeviceStatus {
                code: ResponseCode::OK,
                params: vec![1],
            }
            .encode()
            .unwrap(),
            Box::new(|b| DeviceStatus::decode(b).map(drop)),
        ));
        out.push((
            "CancelRequest".into(),
            CancelRequest { transaction: tid(3) }.encode().to_vec(),
            Box::new(|b| CancelRequest::decode(b).map(drop)),
        ));
        out
    }

    #[test]
    fn mutations_never_panic_and_truncations_always_fail() {
        let mut cases = 0usize;
        for (name, bytes, decode) in corpus() {
            assert_eq!(decode(&bytes), Ok(()), "{name} must decode unmutated");
            // Every encoding is exactly its fields, so every strict prefix lacks one.
            for cut in 0..bytes.len() {
                let r = std::panic::catch_unwind(|| decode(&bytes[..cut]));
                let r = r.unwrap_or_else(|_| panic!("{name}: panic on a {cut}-byte prefix"));
                assert!(r.is_err(), "{name}: a {cut}-byte prefix decoded");
                cases += 1;
            }
            // Corrupt each byte in turn.
            for at in 0..bytes.len() {
                for mutate in [|b: u8| b ^ 0x01, |b: u8| b ^ 0x80, |_| 0x00, |_| 0xFF] {
                    let mut m = bytes.clone();
                    m[at] = mutate(m[at]);
                    let r = std::panic::catch_unwind(|| decode(&m));
                    assert!(r.is_ok(), "{name}: panic with byte {at} corrupted");
                    cases += 1;
                }
            }
            // And with garbage appended.
            let mut m = bytes.clone();
            m.extend_from_slice(&[0xFF; 7]);
            assert!(
                std::panic::catch_unwind(|| decode(&m)).is_ok(),
                "{name}: panic with a tail"
            );
        }
        assert!(cases > 5000, "{cases} cases");
    }

    #[test]
    fn truncated_containers_report_length_errors() {
        for c in sample_containers() {
            let bytes = c.encode().unwrap();
            for cut in ContainerHeader::LEN..bytes.len() {
                assert!(
                    matches!(
                        Container::decode(&bytes[..cut]),
                        Err(CodecError::LengthPastEnd { .. })
                    ),
                    "{c:?} cut at {cut}"
                );
            }
        }
    }
}
