//! PTP over TCP/IP (CIPA DC-X005, "PTP/IP"): the packet layer and a client transport.
//!
//! Every packet is `u32 length (including this 8-byte header), u32 type`, then a payload,
//! all little-endian (docs/hardware.md, "PTP/IP"; libgphoto2 `camlibs/ptp2/ptpip.c` and
//! `PTPIP.TXT`).
//! An initiator opens two TCP connections to the same port: command/data first
//! (InitCommandRequest → InitCommandAck), then events (InitEventRequest carrying the
//! connection number from the ack → InitEventAck), as `ptp_ptpip_connect` does.
//!
//! [`PtpIpTransport`] maps the PTP phases onto packets: a command is a CmdRequest whose
//! data-phase field says whether data goes out; a data phase is StartData (transaction id,
//! u64 total length), then Data packets, the last one an EndData; the response is a
//! CmdResponse; events arrive on the event connection. Cancel is the Cancel packet on the
//! command connection. PTP/IP has no Device Reset or Get Device Status: reset reconnects
//! both connections (which ends the session on the device), and status reports OK while
//! the connections work.
//!
//! Reads are framed by [`PacketStream`], which buffers what it has read, so a read
//! abandoned by a timeout loses no bytes and packet framing survives it. A write abandoned
//! part-way does break the framing the device sees; the stream then refuses further I/O
//! until [`reset`](super::transport::PtpTransport::reset) reconnects. Every read and write
//! runs under the caller's time limit. Malformed packets give a [`PacketError`]; nothing
//! here panics on wire data.

use std::fmt;
use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::time::Instant;
use tracing::{debug, warn};

use super::codec::{
    Command, DeviceStatus, Event, EventCode, OperationCode, Params, Response, ResponseCode, TransactionId,
};
use super::transport::{DataDirection, DataPhase, Incoming, PtpTransport, TransportError};

/// The PTP/IP TCP port (CIPA DC-X005; libgphoto2 `camlibs/ptp2/ptpip.c`).
pub const PTPIP_PORT: u16 = 15740;
/// The protocol version an InitCommandRequest carries: u16 minor 0, then u16 major 1
/// (libgphoto2 ptpip.c `ptp_ptpip_init_command_request`).
pub const PTPIP_VERSION: u32 = 0x0001_0000;
/// The packet header: u32 length, u32 type.
pub const HEADER_LEN: usize = 8;
/// The total length that StartData uses for "unknown": read until EndData.
pub const UNKNOWN_TOTAL_LENGTH: u64 = u64::MAX;

/// A packet type (table in docs/hardware.md, "PTP/IP"; libgphoto2 ptp.h `PTPIP_*`, `PTPIP.TXT`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PacketType {
    InitCommandRequest = 1,
    InitCommandAck = 2,
    InitEventRequest = 3,
    InitEventAck = 4,
    InitFail = 5,
    CmdRequest = 6,
    CmdResponse = 7,
    Event = 8,
    StartData = 9,
    Data = 10,
    Cancel = 11,
    EndData = 12,
    ProbeRequest = 13,
    ProbeResponse = 14,
}

impl PacketType {
    pub fn from_code(code: u32) -> Result<PacketType, PacketError> {
        use PacketType as P;
        Ok(match code {
            1 => P::InitCommandRequest,
            2 => P::InitCommandAck,
            3 => P::InitEventRequest,
            4 => P::InitEventAck,
            5 => P::InitFail,
            6 => P::CmdRequest,
            7 => P::CmdResponse,
            8 => P::Event,
            9 => P::StartData,
            10 => P::Data,
            11 => P::Cancel,
            12 => P::EndData,
            13 => P::ProbeRequest,
            14 => P::ProbeResponse,
            _ => return Err(PacketError::UnknownType { code }),
        })
    }

    pub fn code(self) -> u32 {
        self as u32
    }
}

impl fmt::Display for PacketType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self:?} ({})", self.code())
    }
}

/// A packet that does not hold what its layout says, or one that cannot be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PacketError {
    #[error("length {length} is shorter than the 8-byte header")]
    LengthTooSmall { length: u32 },
    #[error("length {length} exceeds the {max}-byte packet limit")]
    TooLong { length: u64, max: u32 },
    #[error("length {length} but {actual} bytes given")]
    LengthMismatch { length: u32, actual: usize },
    #[error("unknown packet type {code:#x}")]
    UnknownType { code: u32 },
    #[error("{packet}: payload of {len} bytes, expected {expected}")]
    BadPayloadLength {
        packet: PacketType,
        len: usize,
        expected: &'static str,
    },
    #[error("{packet}: {count} parameters, at most {max} allowed")]
    TooManyParams {
        packet: PacketType,
        count: usize,
        max: usize,
    },
    #[error("{packet}: name is not NUL-terminated UTF-16")]
    BadName { packet: PacketType },
    #[error("CmdRequest data-phase field {value}, expected 0, 1 or 2")]
    BadDataPhase { value: u32 },
}

/// The data-phase field of a CmdRequest (CIPA DC-X005; libgphoto2 sends 1 or 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DataPhaseInfo {
    /// 0: not stated (seen from some initiators).
    Unknown,
    /// 1: no data phase, or data from the device.
    NoneOrIn,
    /// 2: data from the host follows.
    Out,
}

impl DataPhaseInfo {
    fn code(self) -> u32 {
        match self {
            DataPhaseInfo::Unknown => 0,
            DataPhaseInfo::NoneOrIn => 1,
            DataPhaseInfo::Out => 2,
        }
    }
}

impl From<DataDirection> for DataPhaseInfo {
    fn from(d: DataDirection) -> DataPhaseInfo {
        match d {
            DataDirection::NoneOrIn => DataPhaseInfo::NoneOrIn,
            DataDirection::Out => DataPhaseInfo::Out,
        }
    }
}

/// One PTP/IP packet. Payload layouts: libgphoto2 ptpip.c (the `ptpip_*` offsets).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Packet {
    /// 16-byte GUID, UCS-2 host name with NUL, u32 version.
    InitCommandRequest {
        guid: [u8; 16],
        name: String,
        version: u32,
    },
    /// u32 connection number, 16-byte GUID, UCS-2 name with NUL, then (CIPA; libgphoto2 does not
    /// read it) an optional u32 version.
    InitCommandAck {
        connection: u32,
        guid: [u8; 16],
        name: String,
        version: Option<u32>,
    },
    /// u32 connection number from the InitCommandAck.
    InitEventRequest {
        connection: u32,
    },
    InitEventAck,
    /// u32 reason (libgphoto2 reads it as access denied); absent counts as 0.
    InitFail {
        reason: u32,
    },
    /// u32 data-phase info, u16 operation, u32 transaction id, up to 5 u32 parameters.
    CmdRequest {
        data_phase: DataPhaseInfo,
        command: Command,
    },
    /// u16 response code, u32 transaction id, up to 5 u32 parameters.
    CmdResponse(Response),
    /// u16 event code, u32 transaction id, up to 3 u32 parameters.
    Event(Event),
    /// u32 transaction id, u64 total payload length.
    StartData {
        transaction: TransactionId,
        total_len: u64,
    },
    /// u32 transaction id, payload.
    Data {
        transaction: TransactionId,
        payload: Vec<u8>,
    },
    /// u32 transaction id.
    Cancel {
        transaction: TransactionId,
    },
    /// u32 transaction id, the last payload bytes.
    EndData {
        transaction: TransactionId,
        payload: Vec<u8>,
    },
    ProbeRequest,
    ProbeResponse,
}

/// A bounds-checked little-endian reader over a payload.
struct Fields<'a> {
    packet: PacketType,
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn new(packet: PacketType, buf: &'a [u8]) -> Fields<'a> {
        Fields { packet, buf, pos: 0 }
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize, expected: &'static str) -> Result<&'a [u8], PacketError> {
        if self.left() < n {
            return Err(PacketError::BadPayloadLength {
                packet: self.packet,
                len: self.buf.len(),
                expected,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, expected: &'static str) -> Result<[u8; N], PacketError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, expected)?);
        Ok(a)
    }

    fn u16(&mut self, expected: &'static str) -> Result<u16, PacketError> {
        Ok(u16::from_le_bytes(self.array(expected)?))
    }

    fn u32(&mut self, expected: &'static str) -> Result<u32, PacketError> {
        Ok(u32::from_le_bytes(self.array(expected)?))
    }

    fn u64(&mut self, expected: &'static str) -> Result<u64, PacketError> {
        Ok(u64::from_le_bytes(self.array(expected)?))
    }

    fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
    }

    /// UCS-2LE units up to and including a 0 unit.
    fn name(&mut self) -> Result<String, PacketError> {
        let bad = PacketError::BadName { packet: self.packet };
        let mut units = Vec::new();
        loop {
            let Ok(unit) = self.u16("") else {
                return Err(bad);
            };
            if unit == 0 {
                break;
            }
            units.push(unit);
        }
        char::decode_utf16(units)
            .collect::<Result<String, _>>()
            .map_err(|_| bad)
    }

    fn end(&self, expected: &'static str) -> Result<(), PacketError> {
        match self.left() {
            0 => Ok(()),
            _ => Err(PacketError::BadPayloadLength {
                packet: self.packet,
                len: self.buf.len(),
                expected,
            }),
        }
    }

    /// The rest as whole u32 parameters, at most `max`.
    fn params(&mut self, max: usize) -> Result<Params, PacketError> {
        let rest = self.rest();
        if rest.len() % 4 != 0 {
            return Err(PacketError::BadPayloadLength {
                packet: self.packet,
                len: self.buf.len(),
                expected: "whole u32 parameters",
            });
        }
        let count = rest.len() / 4;
        if count > max {
            return Err(PacketError::TooManyParams {
                packet: self.packet,
                count,
                max,
            });
        }
        let values: Vec<u32> = rest
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Params::new(&values).map_err(|_| PacketError::TooManyParams {
            packet: self.packet,
            count,
            max,
        })
    }
}

fn put_name(out: &mut Vec<u8>, name: &str) {
    for unit in name.encode_utf16() {
        out.extend_from_slice(&unit.to_le_bytes());
    }
    out.extend_from_slice(&[0, 0]);
}

/// The 8-byte header of a packet of `payload_len` bytes.
fn header(kind: PacketType, payload_len: usize) -> Result<[u8; 8], PacketError> {
    let total = payload_len as u64 + HEADER_LEN as u64;
    let length = u32::try_from(total).map_err(|_| PacketError::TooLong {
        length: total,
        max: u32::MAX,
    })?;
    let mut h = [0u8; 8];
    h[..4].copy_from_slice(&length.to_le_bytes());
    h[4..].copy_from_slice(&kind.code().to_le_bytes());
    Ok(h)
}

/// Reads a header: (length, type). The length is checked against the header size only.
pub fn decode_header(bytes: &[u8; 8]) -> Result<(u32, PacketType), PacketError> {
    let length = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    if (length as usize) < HEADER_LEN {
        return Err(PacketError::LengthTooSmall { length });
    }
    let kind = PacketType::from_code(u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]))?;
    Ok((length, kind))
}

impl Packet {
    pub fn kind(&self) -> PacketType {
        use PacketType as P;
        match self {
            Packet::InitCommandRequest { .. } => P::InitCommandRequest,
            Packet::InitCommandAck { .. } => P::InitCommandAck,
            Packet::InitEventRequest { .. } => P::InitEventRequest,
            Packet::InitEventAck => P::InitEventAck,
            Packet::InitFail { .. } => P::InitFail,
            Packet::CmdRequest { .. } => P::CmdRequest,
            Packet::CmdResponse(_) => P::CmdResponse,
            Packet::Event(_) => P::Event,
            Packet::StartData { .. } => P::StartData,
            Packet::Data { .. } => P::Data,
            Packet::Cancel { .. } => P::Cancel,
            Packet::EndData { .. } => P::EndData,
            Packet::ProbeRequest => P::ProbeRequest,
            Packet::ProbeResponse => P::ProbeResponse,
        }
    }

    /// The payload after the header.
    fn encode_payload(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let params = |out: &mut Vec<u8>, p: &Params| {
            for v in p.as_slice() {
                out.extend_from_slice(&v.to_le_bytes());
            }
        };
        match self {
            Packet::InitCommandRequest { guid, name, version } => {
                out.extend_from_slice(guid);
                put_name(&mut out, name);
                out.extend_from_slice(&version.to_le_bytes());
            }
            Packet::InitCommandAck {
                connection,
                guid,
                name,
                version,
            } => {
                out.extend_from_slice(&connection.to_le_bytes());
                out.extend_from_slice(guid);
                put_name(&mut out, name);
                if let Some(v) = version {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            Packet::InitEventRequest { connection } => out.extend_from_slice(&connection.to_le_bytes()),
            Packet::InitEventAck | Packet::ProbeRequest | Packet::ProbeResponse => {}
            Packet::InitFail { reason } => out.extend_from_slice(&reason.to_le_bytes()),
            Packet::CmdRequest { data_phase, command } => {
                out.extend_from_slice(&data_phase.code().to_le_bytes());
                out.extend_from_slice(&command.code.0.to_le_bytes());
                out.extend_from_slice(&command.transaction.0.to_le_bytes());
                params(&mut out, &command.params);
            }
            Packet::CmdResponse(r) => {
                out.extend_from_slice(&r.code.0.to_le_bytes());
                out.extend_from_slice(&r.transaction.0.to_le_bytes());
                params(&mut out, &r.params);
            }
            Packet::Event(e) => {
                out.extend_from_slice(&e.code.0.to_le_bytes());
                out.extend_from_slice(&e.transaction.0.to_le_bytes());
                params(&mut out, &e.params);
            }
            Packet::StartData {
                transaction,
                total_len,
            } => {
                out.extend_from_slice(&transaction.0.to_le_bytes());
                out.extend_from_slice(&total_len.to_le_bytes());
            }
            Packet::Data { transaction, payload } | Packet::EndData { transaction, payload } => {
                out.reserve(4 + payload.len());
                out.extend_from_slice(&transaction.0.to_le_bytes());
                out.extend_from_slice(payload);
            }
            Packet::Cancel { transaction } => out.extend_from_slice(&transaction.0.to_le_bytes()),
        }
        out
    }

    /// The whole packet, header included. Fails only for an event of more than three
    /// parameters or a packet longer than 4 GiB.
    pub fn encode(&self) -> Result<Vec<u8>, PacketError> {
        if let Packet::Event(e) = self {
            if e.params.len() > Event::MAX_PARAMS {
                return Err(PacketError::TooManyParams {
                    packet: PacketType::Event,
                    count: e.params.len(),
                    max: Event::MAX_PARAMS,
                });
            }
        }
        let payload = self.encode_payload();
        let mut out = header(self.kind(), payload.len())?.to_vec();
        out.extend_from_slice(&payload);
        Ok(out)
    }

    /// Decodes one whole packet; its length field must equal `bytes.len()`.
    pub fn decode(bytes: &[u8]) -> Result<Packet, PacketError> {
        let Some(head) = bytes.first_chunk::<HEADER_LEN>() else {
            return Err(PacketError::LengthMismatch {
                length: 0,
                actual: bytes.len(),
            });
        };
        let (length, kind) = decode_header(head)?;
        if length as usize != bytes.len() {
            return Err(PacketError::LengthMismatch {
                length,
                actual: bytes.len(),
            });
        }
        Packet::decode_payload(kind, &bytes[HEADER_LEN..])
    }

    /// Decodes a payload of a packet of type `kind`.
    pub fn decode_payload(kind: PacketType, payload: &[u8]) -> Result<Packet, PacketError> {
        use PacketType as P;
        let mut f = Fields::new(kind, payload);
        let packet = match kind {
            P::InitCommandRequest => {
                let guid = f.array("a 16-byte GUID")?;
                let name = f.name()?;
                let version = f.u32("GUID, name and a u32 version")?;
                f.end("GUID, name and a u32 version")?;
                Packet::InitCommandRequest { guid, name, version }
            }
            P::InitCommandAck => {
                let connection = f.u32("a connection number, GUID and name")?;
                let guid = f.array("a connection number, GUID and name")?;
                let name = f.name()?;
                let version = match f.left() {
                    0 => None,
                    _ => Some(f.u32("nothing or a u32 version after the name")?),
                };
                f.end("nothing or a u32 version after the name")?;
                Packet::InitCommandAck {
                    connection,
                    guid,
                    name,
                    version,
                }
            }
            P::InitEventRequest => {
                let connection = f.u32("4 (connection number)")?;
                f.end("4 (connection number)")?;
                Packet::InitEventRequest { connection }
            }
            P::InitFail => {
                let reason = match f.left() {
                    0 => 0,
                    _ => f.u32("0 or 4 (reason)")?,
                };
                f.end("0 or 4 (reason)")?;
                Packet::InitFail { reason }
            }
            P::InitEventAck | P::ProbeRequest | P::ProbeResponse => {
                f.end("0")?;
                match kind {
                    P::InitEventAck => Packet::InitEventAck,
                    P::ProbeRequest => Packet::ProbeRequest,
                    _ => Packet::ProbeResponse,
                }
            }
            P::CmdRequest => {
                let expected = "at least 10 (data phase, operation, transaction id)";
                let value = f.u32(expected)?;
                let data_phase = match value {
                    0 => DataPhaseInfo::Unknown,
                    1 => DataPhaseInfo::NoneOrIn,
                    2 => DataPhaseInfo::Out,
                    value => return Err(PacketError::BadDataPhase { value }),
                };
                let code = OperationCode(f.u16(expected)?);
                let transaction = TransactionId(f.u32(expected)?);
                let params = f.params(Params::MAX)?;
                Packet::CmdRequest {
                    data_phase,
                    command: Command {
                        code,
                        transaction,
                        params,
                    },
                }
            }
            P::CmdResponse => {
                let expected = "at least 6 (response code, transaction id)";
                let code = ResponseCode(f.u16(expected)?);
                let transaction = TransactionId(f.u32(expected)?);
                let params = f.params(Params::MAX)?;
                Packet::CmdResponse(Response {
                    code,
                    transaction,
                    params,
                })
            }
            P::Event => {
                let expected = "at least 6 (event code, transaction id)";
                let code = EventCode(f.u16(expected)?);
                let transaction = TransactionId(f.u32(expected)?);
                let params = f.params(Event::MAX_PARAMS)?;
                Packet::Event(Event {
                    code,
                    transaction,
                    params,
                })
            }
            P::StartData => {
                let expected = "12 (transaction id, u64 total length)";
                let transaction = TransactionId(f.u32(expected)?);
                let total_len = f.u64(expected)?;
                f.end(expected)?;
                Packet::StartData {
                    transaction,
                    total_len,
                }
            }
            P::Data | P::EndData => {
                let transaction = TransactionId(f.u32("at least 4 (transaction id)")?);
                let payload = f.rest().to_vec();
                match kind {
                    P::Data => Packet::Data { transaction, payload },
                    _ => Packet::EndData { transaction, payload },
                }
            }
            P::Cancel => {
                let transaction = TransactionId(f.u32("4 (transaction id)")?);
                f.end("4 (transaction id)")?;
                Packet::Cancel { transaction }
            }
        };
        Ok(packet)
    }
}

fn io_error(e: std::io::Error) -> TransportError {
    use std::io::ErrorKind as K;
    match e.kind() {
        K::TimedOut | K::WouldBlock => TransportError::Timeout,
        K::ConnectionReset | K::ConnectionAborted | K::BrokenPipe | K::UnexpectedEof | K::NotConnected => {
            TransportError::Disconnected
        }
        _ => TransportError::Io(e.to_string()),
    }
}

/// Runs `f` under `limit`; a deadline passed is [`TransportError::Timeout`].
async fn within<R>(
    limit: Duration,
    f: impl Future<Output = Result<R, TransportError>>,
) -> Result<R, TransportError> {
    tokio::time::timeout(limit, f)
        .await
        .unwrap_or(Err(TransportError::Timeout))
}

/// A framed packet's header: its length is sound; its type may be unknown.
struct FrontHeader {
    length: u32,
    kind: Result<PacketType, PacketError>,
}

/// Bytes read per refill of the buffer.
const READ_CHUNK: usize = 64 * 1024;

/// Packets over a byte stream, framed from a buffer so that an abandoned read loses
/// nothing (see the module docs). Both ends of PTP/IP use it.
pub struct PacketStream<S> {
    io: S,
    buf: Vec<u8>,
    /// Start of the unparsed bytes in `buf`.
    start: usize,
    /// Bytes of a packet a drain discarded that are still to arrive.
    skip: u64,
    max_packet: u32,
    /// A write stopped part-way: the peer's framing is lost.
    write_broken: bool,
}

impl<S: AsyncRead + AsyncWrite + Unpin + Send> PacketStream<S> {
    /// Frames `io`, refusing packets longer than `max_packet` bytes.
    pub fn new(io: S, max_packet: u32) -> PacketStream<S> {
        PacketStream {
            io,
            buf: Vec::new(),
            start: 0,
            skip: 0,
            max_packet: max_packet.max(HEADER_LEN as u32 + 64),
            write_broken: false,
        }
    }

    pub fn get_ref(&self) -> &S {
        &self.io
    }

    fn buffered(&self) -> &[u8] {
        &self.buf[self.start..]
    }

    fn consume(&mut self, n: usize) {
        self.start += n;
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > READ_CHUNK && self.start * 2 > self.buf.len() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
    }

    /// Drops the bytes a drain left to skip, as far as they have arrived.
    fn apply_skip(&mut self) {
        let n = (self.buffered().len() as u64).min(self.skip) as usize;
        self.skip -= n as u64;
        self.consume(n);
    }

    /// The header of the packet at the front, once it is in. A length that cannot frame a
    /// packet is an error that leaves the bytes in place: framing is lost.
    fn front_header(&self) -> Result<Option<FrontHeader>, PacketError> {
        let Some(head) = self.buffered().first_chunk::<HEADER_LEN>() else {
            return Ok(None);
        };
        let length = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        if (length as usize) < HEADER_LEN {
            return Err(PacketError::LengthTooSmall { length });
        }
        let kind = PacketType::from_code(u32::from_le_bytes([head[4], head[5], head[6], head[7]]));
        Ok(Some(FrontHeader { length, kind }))
    }

    /// The next whole packet in the buffer. A packet too long or of unknown type is
    /// consumed (its length still frames it) and reported.
    fn parse_buffered(&mut self) -> Result<Option<Packet>, PacketError> {
        self.apply_skip();
        if self.skip > 0 {
            return Ok(None);
        }
        let Some(FrontHeader { length, kind }) = self.front_header()? else {
            return Ok(None);
        };
        if length > self.max_packet {
            self.skip = u64::from(length);
            self.apply_skip();
            return Err(PacketError::TooLong {
                length: u64::from(length),
                max: self.max_packet,
            });
        }
        let length = length as usize;
        if self.buffered().len() < length {
            return Ok(None);
        }
        let result = kind.and_then(|kind| {
            Packet::decode_payload(kind, &self.buf[self.start + HEADER_LEN..self.start + length])
        });
        self.consume(length);
        result.map(Some)
    }

    /// Reads more bytes into the buffer. Cancel-safe: an abandoned read has read nothing.
    async fn fill(&mut self) -> Result<(), TransportError> {
        let want = match self.front_header() {
            Ok(Some(h)) => (h.length as usize).saturating_sub(self.buffered().len()),
            _ => 0,
        };
        self.buf.reserve(want.clamp(READ_CHUNK, 16 * READ_CHUNK));
        match self.io.read_buf(&mut self.buf).await {
            Ok(0) => Err(TransportError::Disconnected),
            Ok(_) => Ok(()),
            Err(e) => Err(io_error(e)),
        }
    }

    /// The next packet. Cancel-safe.
    pub async fn read_packet(&mut self) -> Result<Packet, TransportError> {
        loop {
            if let Some(p) = self.parse_buffered()? {
                return Ok(p);
            }
            self.fill().await?;
        }
    }

    /// Writes bytes that make whole packets. Not cancel-safe: abandoned part-way, it marks
    /// the stream broken.
    pub async fn write_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        if self.write_broken {
            return Err(TransportError::Protocol(
                "an interrupted write broke the packet framing; reconnect".to_string(),
            ));
        }
        self.write_broken = true;
        self.io.write_all(bytes).await.map_err(io_error)?;
        self.write_broken = false;
        Ok(())
    }

    pub async fn write_packet(&mut self, packet: &Packet) -> Result<(), TransportError> {
        let bytes = packet.encode()?;
        self.write_raw(&bytes).await
    }

    /// Discards buffered and arriving bytes until nothing arrives for `quiet` (or until
    /// `deadline`), keeping packet framing: a packet cut off is skipped as the rest of it
    /// arrives. Returns the bytes discarded.
    pub async fn drain(&mut self, quiet: Duration, deadline: Instant) -> Result<usize, TransportError> {
        let mut discarded = 0usize;
        loop {
            // Drop whole and partial packets; keep a partial header, which frames the next.
            loop {
                let before = self.buffered().len();
                self.apply_skip();
                discarded += before - self.buffered().len();
                match self.front_header()? {
                    Some(h) => self.skip = u64::from(h.length),
                    None => break,
                }
            }
            let wait = quiet.min(deadline.saturating_duration_since(Instant::now()));
            if wait.is_zero() {
                return Ok(discarded);
            }
            match tokio::time::timeout(wait, self.fill()).await {
                Err(_) => return Ok(discarded),
                Ok(result) => result?,
            }
        }
    }
}

/// How a [`PtpIpTransport`] connects and frames.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PtpIpConfig {
    /// The initiator's GUID in InitCommandRequest.
    pub guid: [u8; 16],
    /// The initiator's name in InitCommandRequest.
    pub host_name: String,
    /// The limit of each TCP connect and each handshake exchange.
    pub handshake_timeout: Duration,
    /// The longest packet accepted.
    pub max_packet: u32,
    /// Payload bytes per outgoing Data packet (libgphoto2 ptpip.c `WRITE_BLOCKSIZE`: 64 KiB).
    pub data_packet_size: usize,
    /// How long the command connection must stay silent for a drain to end.
    pub drain_quiet: Duration,
}

impl Default for PtpIpConfig {
    fn default() -> PtpIpConfig {
        PtpIpConfig {
            guid: *b"paintdome-ptpip!",
            host_name: "paintdome".to_string(),
            handshake_timeout: Duration::from_millis(2500),
            max_packet: 64 << 20,
            data_packet_size: 64 * 1024,
            drain_quiet: Duration::from_millis(50),
        }
    }
}

/// What the responder said about itself in its InitCommandAck.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResponderIdentity {
    /// The connection number the event connection was opened with.
    pub connection: u32,
    pub guid: [u8; 16],
    pub name: String,
    pub version: Option<u32>,
}

/// The data phase being read.
struct DataIn {
    transaction: TransactionId,
    ended: bool,
}

/// The client side of PTP/IP over two TCP connections, as a [`PtpTransport`].
pub struct PtpIpTransport {
    command_address: SocketAddr,
    event_address: SocketAddr,
    config: PtpIpConfig,
    cmd: PacketStream<TcpStream>,
    evt: PacketStream<TcpStream>,
    identity: ResponderIdentity,
    /// The last command sent: StartData names only the transaction, DataPhase the code too.
    last_command: Option<(TransactionId, OperationCode)>,
    data_in: Option<DataIn>,
    /// A response that cut a data phase short; the next `receive` returns it.
    early_response: Option<Response>,
}

async fn connect_tcp(address: SocketAddr, limit: Duration) -> Result<TcpStream, TransportError> {
    let stream = within(limit, async {
        TcpStream::connect(address).await.map_err(|e| match e.kind() {
            std::io::ErrorKind::ConnectionRefused => TransportError::Io(format!("{address}: {e}")),
            _ => io_error(e),
        })
    })
    .await?;
    // Commands are small and latency-bound.
    stream.set_nodelay(true).map_err(io_error)?;
    Ok(stream)
}

fn refused(what: &str, reason: u32) -> TransportError {
    TransportError::Refused(format!("InitFail (reason {reason:#x}) to {what}"))
}

/// The handshake of libgphoto2's `ptp_ptpip_connect`: command connection and its
/// InitCommandRequest/Ack, then the event connection and its InitEventRequest/Ack.
async fn handshake(
    command_address: SocketAddr,
    event_address: SocketAddr,
    config: &PtpIpConfig,
) -> Result<
    (
        PacketStream<TcpStream>,
        PacketStream<TcpStream>,
        ResponderIdentity,
    ),
    TransportError,
> {
    let limit = config.handshake_timeout;
    let mut cmd = PacketStream::new(connect_tcp(command_address, limit).await?, config.max_packet);
    let request = Packet::InitCommandRequest {
        guid: config.guid,
        name: config.host_name.clone(),
        version: PTPIP_VERSION,
    };
    within(limit, cmd.write_packet(&request)).await?;
    let identity = match within(limit, cmd.read_packet()).await? {
        Packet::InitCommandAck {
            connection,
            guid,
            name,
            version,
        } => ResponderIdentity {
            connection,
            guid,
            name,
            version,
        },
        Packet::InitFail { reason } => return Err(refused("InitCommandRequest", reason)),
        other => {
            return Err(TransportError::Protocol(format!(
                "{} in answer to InitCommandRequest",
                other.kind()
            )));
        }
    };
    let mut evt = PacketStream::new(connect_tcp(event_address, limit).await?, config.max_packet);
    let request = Packet::InitEventRequest {
        connection: identity.connection,
    };
    within(limit, evt.write_packet(&request)).await?;
    match within(limit, evt.read_packet()).await? {
        Packet::InitEventAck => {}
        Packet::InitFail { reason } => return Err(refused("InitEventRequest", reason)),
        other => {
            return Err(TransportError::Protocol(format!(
                "{} in answer to InitEventRequest",
                other.kind()
            )));
        }
    }
    debug!(%command_address, name = %identity.name, connection = identity.connection, "PTP/IP connected");
    Ok((cmd, evt, identity))
}

impl PtpIpTransport {
    /// Connects both connections to `address` (events on the same port, as libgphoto2
    /// does by default).
    pub async fn connect(address: SocketAddr, config: PtpIpConfig) -> Result<PtpIpTransport, TransportError> {
        PtpIpTransport::connect_with_event_port(address, address, config).await
    }

    /// Connects commands to `command_address` and events to `event_address`.
    pub async fn connect_with_event_port(
        command_address: SocketAddr,
        event_address: SocketAddr,
        config: PtpIpConfig,
    ) -> Result<PtpIpTransport, TransportError> {
        let (cmd, evt, identity) = handshake(command_address, event_address, &config).await?;
        Ok(PtpIpTransport {
            command_address,
            event_address,
            config,
            cmd,
            evt,
            identity,
            last_command: None,
            data_in: None,
            early_response: None,
        })
    }

    /// The responder's InitCommandAck.
    pub fn responder(&self) -> &ResponderIdentity {
        &self.identity
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.cmd.get_ref().local_addr().ok()
    }

    /// Answers a ProbeRequest on the command connection.
    async fn answer_probe_on_command(&mut self) -> Result<(), TransportError> {
        self.cmd.write_packet(&Packet::ProbeResponse).await
    }

    async fn receive_inner(&mut self) -> Result<Incoming, TransportError> {
        if let Some(response) = self.early_response.take() {
            return Ok(Incoming::Response(response));
        }
        // A phase the host abandoned: its remaining Data packets are skipped below.
        self.data_in = None;
        loop {
            match self.cmd.read_packet().await? {
                Packet::CmdResponse(response) => return Ok(Incoming::Response(response)),
                Packet::StartData {
                    transaction,
                    total_len,
                } => {
                    let code = match self.last_command {
                        Some((_, code)) => code,
                        None => OperationCode(0),
                    };
                    self.data_in = Some(DataIn {
                        transaction,
                        ended: false,
                    });
                    return Ok(Incoming::Data(DataPhase {
                        code,
                        transaction,
                        payload_len: (total_len != UNKNOWN_TOTAL_LENGTH).then_some(total_len),
                    }));
                }
                Packet::Data { transaction, payload } | Packet::EndData { transaction, payload } => {
                    // libgphoto2 `ptp_ptpip_getresp` skips a stray EndData the same way.
                    debug!(
                        tid = transaction.0,
                        bytes = payload.len(),
                        "skipping data of an abandoned phase"
                    );
                }
                Packet::ProbeRequest => self.answer_probe_on_command().await?,
                Packet::ProbeResponse => {}
                other => {
                    return Err(TransportError::Protocol(format!(
                        "{} on the command connection",
                        other.kind()
                    )));
                }
            }
        }
    }

    async fn receive_data_inner(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
        loop {
            let Some(phase) = &self.data_in else {
                return Err(TransportError::Protocol("no data phase in progress".to_string()));
            };
            if phase.ended {
                return Ok(None);
            }
            let expected = phase.transaction;
            let (transaction, payload, last) = match self.cmd.read_packet().await? {
                Packet::Data { transaction, payload } => (transaction, payload, false),
                Packet::EndData { transaction, payload } => (transaction, payload, true),
                Packet::CmdResponse(response) => {
                    // The device ended the phase early (an error, a cancel): the client's
                    // length check reports the short phase; the response waits for
                    // the next receive.
                    self.early_response = Some(response);
                    self.data_in = Some(DataIn {
                        transaction: expected,
                        ended: true,
                    });
                    return Ok(None);
                }
                Packet::ProbeRequest => {
                    self.answer_probe_on_command().await?;
                    continue;
                }
                Packet::ProbeResponse => continue,
                other => {
                    return Err(TransportError::Protocol(format!(
                        "{} inside the data phase of {expected}",
                        other.kind()
                    )));
                }
            };
            if transaction != expected {
                return Err(TransportError::Protocol(format!(
                    "data packet of {transaction} inside the data phase of {expected}"
                )));
            }
            if last {
                self.data_in = Some(DataIn {
                    transaction: expected,
                    ended: true,
                });
            }
            if !payload.is_empty() {
                return Ok(Some(payload));
            }
        }
    }

    async fn receive_event_inner(&mut self) -> Result<Event, TransportError> {
        loop {
            match self.evt.read_packet().await? {
                Packet::Event(event) => return Ok(event),
                Packet::ProbeRequest => self.evt.write_packet(&Packet::ProbeResponse).await?,
                Packet::ProbeResponse => {}
                Packet::Cancel { transaction } => {
                    debug!(tid = transaction.0, "device cancelled a transaction");
                }
                other => {
                    return Err(TransportError::Protocol(format!(
                        "{} on the event connection",
                        other.kind()
                    )));
                }
            }
        }
    }

    async fn send_data_inner(
        &mut self,
        transaction: TransactionId,
        payload: &[u8],
    ) -> Result<(), TransportError> {
        let start = Packet::StartData {
            transaction,
            total_len: payload.len() as u64,
        };
        self.cmd.write_packet(&start).await?;
        let size = self.config.data_packet_size.max(1);
        let mut chunks = payload.chunks(size).peekable();
        if chunks.peek().is_none() {
            return self
                .cmd
                .write_packet(&Packet::EndData {
                    transaction,
                    payload: Vec::new(),
                })
                .await;
        }
        while let Some(chunk) = chunks.next() {
            let payload = chunk.to_vec();
            let packet = match chunks.peek() {
                Some(_) => Packet::Data { transaction, payload },
                None => Packet::EndData { transaction, payload },
            };
            self.cmd.write_packet(&packet).await?;
        }
        Ok(())
    }
}

impl PtpTransport for PtpIpTransport {
    async fn send_command(
        &mut self,
        command: &Command,
        direction: DataDirection,
        limit: Duration,
    ) -> Result<(), TransportError> {
        self.data_in = None;
        self.last_command = Some((command.transaction, command.code));
        let packet = Packet::CmdRequest {
            data_phase: direction.into(),
            command: *command,
        };
        within(limit, self.cmd.write_packet(&packet)).await
    }

    async fn send_data(
        &mut self,
        _code: OperationCode,
        transaction: TransactionId,
        payload: &[u8],
        limit: Duration,
    ) -> Result<(), TransportError> {
        within(limit, self.send_data_inner(transaction, payload)).await
    }

    async fn receive(&mut self, limit: Duration) -> Result<Incoming, TransportError> {
        within(limit, self.receive_inner()).await
    }

    async fn receive_data(&mut self, limit: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        within(limit, self.receive_data_inner()).await
    }

    async fn receive_event(&mut self, limit: Duration) -> Result<Event, TransportError> {
        within(limit, self.receive_event_inner()).await
    }

    async fn drain(&mut self, limit: Duration) -> Result<usize, TransportError> {
        self.data_in = None;
        self.early_response = None;
        let deadline = Instant::now() + limit;
        let quiet = self.config.drain_quiet;
        within(limit, self.cmd.drain(quiet, deadline)).await
    }

    async fn cancel(&mut self, transaction: TransactionId, limit: Duration) -> Result<(), TransportError> {
        within(limit, self.cmd.write_packet(&Packet::Cancel { transaction })).await
    }

    async fn reset(&mut self, limit: Duration) -> Result<(), TransportError> {
        warn!(address = %self.command_address, "PTP/IP reset: reconnecting");
        let (cmd, evt, identity) = within(
            limit,
            handshake(self.command_address, self.event_address, &self.config),
        )
        .await?;
        self.cmd = cmd;
        self.evt = evt;
        self.identity = identity;
        self.data_in = None;
        self.early_response = None;
        self.last_command = None;
        Ok(())
    }

    async fn status(&mut self, _limit: Duration) -> Result<DeviceStatus, TransportError> {
        if self.cmd.write_broken {
            return Err(TransportError::Protocol(
                "an interrupted write broke the packet framing; reconnect".to_string(),
            ));
        }
        Ok(DeviceStatus {
            code: ResponseCode::OK,
            params: Vec::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tid(n: u32) -> TransactionId {
        TransactionId(n)
    }

    fn samples() -> Vec<Packet> {
        vec![
            Packet::InitCommandRequest {
                guid: [7; 16],
                name: "host".into(),
                version: PTPIP_VERSION,
            },
            Packet::InitCommandAck {
                connection: 1,
                guid: [9; 16],
                name: "cam é".into(),
                version: None,
            },
            Packet::InitCommandAck {
                connection: 2,
                guid: [9; 16],
                name: String::new(),
                version: Some(PTPIP_VERSION),
            },
            Packet::InitEventRequest { connection: 1 },
            Packet::InitEventAck,
            Packet::InitFail { reason: 0x1F },
            Packet::CmdRequest {
                data_phase: DataPhaseInfo::Out,
                command: Command {
                    code: OperationCode::SET_DEVICE_PROP_VALUE,
                    transaction: tid(4),
                    params: Params::from([0x500F]),
                },
            },
            Packet::CmdResponse(Response {
                code: ResponseCode::OK,
                transaction: tid(4),
                params: Params::from([1, 2, 3, 4, 5]),
            }),
            Packet::Event(Event {
                code: EventCode::OBJECT_ADDED,
                transaction: tid(5),
                params: Params::from([9]),
            }),
            Packet::StartData {
                transaction: tid(6),
                total_len: 5 << 32,
            },
            Packet::Data {
                transaction: tid(6),
                payload: vec![1, 2, 3],
            },
            Packet::EndData {
                transaction: tid(6),
                payload: Vec::new(),
            },
            Packet::Cancel { transaction: tid(6) },
            Packet::ProbeRequest,
            Packet::ProbeResponse,
        ]
    }

    #[test]
    fn every_packet_round_trips() {
        for p in samples() {
            let bytes = p.encode().unwrap();
            let length = u32::from_le_bytes(bytes[..4].try_into().unwrap());
            assert_eq!(length as usize, bytes.len(), "{p:?}");
            assert_eq!(Packet::decode(&bytes), Ok(p));
        }
    }

    #[test]
    fn layouts_match_libgphoto2_offsets() {
        // ptpip.c: cmd dataphase at 8, code at 12, transid at 14, param1 at 18.
        let bytes = samples()[6].encode().unwrap();
        assert_eq!(bytes.len(), 22);
        assert_eq!(&bytes[4..8], &6u32.to_le_bytes());
        assert_eq!(&bytes[8..12], &2u32.to_le_bytes());
        assert_eq!(&bytes[12..14], &0x1016u16.to_le_bytes());
        assert_eq!(&bytes[14..18], &4u32.to_le_bytes());
        assert_eq!(&bytes[18..22], &0x500Fu32.to_le_bytes());
        // Init command request: GUID at 8, name at 24, version after the NUL.
        let bytes = samples()[0].encode().unwrap();
        assert_eq!(&bytes[8..24], &[7; 16]);
        assert_eq!(&bytes[24..34], b"h\0o\0s\0t\0\0\0");
        assert_eq!(&bytes[34..38], &[0, 0, 1, 0], "minor 0, then major 1");
        // StartData: tid at 8, u64 length at 12 (libgphoto2 writes it as two u32s).
        let bytes = samples()[9].encode().unwrap();
        assert_eq!(bytes.len(), 20);
        assert_eq!(&bytes[12..20], &(5u64 << 32).to_le_bytes());
        // Response: code at 8, transid at 10, param1 at 14.
        let bytes = samples()[7].encode().unwrap();
        assert_eq!(&bytes[8..10], &0x2001u16.to_le_bytes());
        assert_eq!(&bytes[10..14], &4u32.to_le_bytes());
        assert_eq!(&bytes[14..18], &1u32.to_le_bytes());
    }

    #[test]
    fn malformed_packets_give_typed_errors() {
        assert_eq!(
            decode_header(&[7, 0, 0, 0, 6, 0, 0, 0]),
            Err(PacketError::LengthTooSmall { length: 7 })
        );
        assert_eq!(
            decode_header(&[8, 0, 0, 0, 99, 0, 0, 0]),
            Err(PacketError::UnknownType { code: 99 })
        );
        let mut long = samples()[4].encode().unwrap();
        long.push(0);
        assert!(matches!(
            Packet::decode(&long),
            Err(PacketError::LengthMismatch { .. })
        ));
        assert!(matches!(
            Packet::decode_payload(PacketType::InitEventAck, &[0]),
            Err(PacketError::BadPayloadLength { .. })
        ));
        assert_eq!(
            Packet::decode_payload(PacketType::CmdRequest, &[3, 0, 0, 0, 1, 0x10, 0, 0, 0, 0]),
            Err(PacketError::BadDataPhase { value: 3 })
        );
        let six = [0u8; 6 + 24];
        assert_eq!(
            Packet::decode_payload(PacketType::CmdResponse, &six),
            Err(PacketError::TooManyParams {
                packet: PacketType::CmdResponse,
                count: 6,
                max: 5
            })
        );
        assert!(matches!(
            Packet::decode_payload(PacketType::Event, &[0u8; 6 + 16]),
            Err(PacketError::TooManyParams { max: 3, .. })
        ));
        assert!(matches!(
            Packet::decode_payload(PacketType::CmdResponse, &[1, 0x20, 0, 0, 0, 0, 1]),
            Err(PacketError::BadPayloadLength { .. })
        ));
        // A name without its NUL, and one with an unpaired surrogate.
        let mut ack = vec![1, 0, 0, 0];
        ack.extend_from_slice(&[0; 16]);
        ack.extend_from_slice(&[b'a', 0]);
        assert_eq!(
            Packet::decode_payload(PacketType::InitCommandAck, &ack),
            Err(PacketError::BadName {
                packet: PacketType::InitCommandAck
            })
        );
        ack.truncate(20);
        ack.extend_from_slice(&[0x00, 0xD8, 0, 0]);
        assert!(matches!(
            Packet::decode_payload(PacketType::InitCommandAck, &ack),
            Err(PacketError::BadName { .. })
        ));
    }

    #[test]
    fn truncations_and_corruptions_never_panic() {
        let mut cases = 0;
        for p in samples() {
            let bytes = p.encode().unwrap();
            for cut in 0..bytes.len() {
                let r = std::panic::catch_unwind(|| Packet::decode(&bytes[..cut]));
                assert!(r.expect("no panic").is_err(), "{p:?} cut at {cut}");
                cases += 1;
            }
            for at in 0..bytes.len() {
                for v in [0x00, 0xFF, bytes[at] ^ 0x80] {
                    let mut m = bytes.clone();
                    m[at] = v;
                    assert!(std::panic::catch_unwind(|| Packet::decode(&m)).is_ok());
                    // A payload decoder alone must not panic either.
                    if let Ok(kind) = PacketType::from_code(u32::from(m[4])) {
                        let r = std::panic::catch_unwind(|| Packet::decode_payload(kind, &m[8..]));
                        assert!(r.is_ok());
                    }
                    cases += 1;
                }
            }
        }
        assert!(cases > 500, "{cases}");
    }

    /// Splits a byte string over a duplex pipe at awkward points and frames it back.
    #[tokio::test]
    async fn stream_frames_packets_split_anywhere() {
        let (a, mut b) = tokio::io::duplex(64);
        let mut stream = PacketStream::new(a, 1 << 20);
        let packets = samples();
        let bytes: Vec<u8> = packets.iter().flat_map(|p| p.encode().unwrap()).collect();
        let writer = tokio::spawn(async move {
            for chunk in bytes.chunks(5) {
                b.write_all(chunk).await.unwrap();
            }
            b
        });
        for p in &packets {
            assert_eq!(&stream.read_packet().await.unwrap(), p);
        }
        drop(writer.await.unwrap());
        assert_eq!(stream.read_packet().await, Err(TransportError::Disconnected));
    }

    #[tokio::test]
    async fn abandoned_reads_lose_no_bytes() {
        let (a, mut b) = tokio::io::duplex(1 << 16);
        let mut stream = PacketStream::new(a, 1 << 20);
        let packet = Packet::Data {
            transaction: tid(3),
            payload: vec![5; 1000],
        };
        let bytes = packet.encode().unwrap();
        b.write_all(&bytes[..300]).await.unwrap();
        let cut = tokio::time::timeout(Duration::from_millis(20), stream.read_packet()).await;
        assert!(cut.is_err(), "half a packet does not complete a read");
        b.write_all(&bytes[300..]).await.unwrap();
        assert_eq!(stream.read_packet().await.unwrap(), packet);
    }

    #[tokio::test]
    async fn oversized_and_unknown_packets_are_skipped_by_their_length() {
        let (a, mut b) = tokio::io::duplex(1 << 16);
        let mut stream = PacketStream::new(a, 1024);
        let big = Packet::Data {
            transaction: tid(1),
            payload: vec![0; 4000],
        };
        b.write_all(&big.encode().unwrap()).await.unwrap();
        b.write_all(&[12, 0, 0, 0, 0x77, 0, 0, 0, 1, 2, 3, 4])
            .await
            .unwrap();
        b.write_all(&Packet::ProbeRequest.encode().unwrap())
            .await
            .unwrap();
        assert_eq!(
            stream.read_packet().await,
            Err(TransportError::Packet(PacketError::TooLong {
                length: 4012,
                max: 1024
            }))
        );
        assert_eq!(
            stream.read_packet().await,
            Err(TransportError::Packet(PacketError::UnknownType { code: 0x77 }))
        );
        assert_eq!(stream.read_packet().await.unwrap(), Packet::ProbeRequest);
        // A length below the header cannot be framed: it stays an error.
        b.write_all(&[3, 0, 0, 0, 1, 0, 0, 0]).await.unwrap();
        for _ in 0..2 {
            assert_eq!(
                stream.read_packet().await,
                Err(TransportError::Packet(PacketError::LengthTooSmall { length: 3 }))
            );
        }
    }

    #[tokio::test]
    async fn drain_keeps_framing_across_a_cut_packet() {
        let (a, mut b) = tokio::io::duplex(1 << 16);
        let mut stream = PacketStream::new(a, 1 << 20);
        let stale = Packet::Data {
            transaction: tid(2),
            payload: vec![1; 5000],
        };
        let bytes = stale.encode().unwrap();
        b.write_all(&Packet::ProbeRequest.encode().unwrap())
            .await
            .unwrap();
        b.write_all(&bytes[..2000]).await.unwrap();
        let deadline = Instant::now() + Duration::from_secs(1);
        let n = stream.drain(Duration::from_millis(20), deadline).await.unwrap();
        assert_eq!(n, 8 + 2000);
        // The rest of the cut packet arrives after the drain, then a fresh packet.
        b.write_all(&bytes[2000..]).await.unwrap();
        let fresh = Packet::Cancel { transaction: tid(9) };
        b.write_all(&fresh.encode().unwrap()).await.unwrap();
        assert_eq!(stream.read_packet().await.unwrap(), fresh);
    }
}
