//! The transport a [`PtpClient`](super::client::PtpClient) talks through: USB bulk and
//! interrupt pipes, a PTP/IP connection pair, or the in-memory
//! [`LoopbackTransport`](super::loopback::LoopbackTransport).
//!
//! The trait moves phases, not bytes: the client never sees USB packets or PTP/IP packet
//! framing. Each method takes a time limit the transport passes to its own I/O; the client
//! also bounds every call with `tokio::time::timeout`, so a transport that ignores the limit
//! cannot hang it. A future dropped part-way (a timeout) may leave the transport mid-phase:
//! the client then recovers with [`drain`](PtpTransport::drain), the class requests and a
//! new session before its next transaction.

use std::future::Future;
use std::time::Duration;

use super::codec::{CodecError, Command, DeviceStatus, Event, OperationCode, Response, TransactionId};

/// A transport-level failure.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TransportError {
    #[error("timed out")]
    Timeout,
    #[error("device disconnected")]
    Disconnected,
    #[error("endpoint stalled")]
    Stalled,
    #[error("malformed container: {0}")]
    Codec(#[from] CodecError),
    #[error("protocol violation: {0}")]
    Protocol(String),
    /// A PTP/IP packet that does not hold what its layout says.
    #[error("malformed PTP/IP packet: {0}")]
    Packet(#[from] super::ptpip::PacketError),
    /// The device refused the connection (PTP/IP InitFail).
    #[error("device refused the connection: {0}")]
    Refused(String),
    #[error("I/O error: {0}")]
    Io(String),
    /// The transport has no such request (a port reset over PTP/IP).
    #[error("not supported by this transport: {0}")]
    Unsupported(&'static str),
}

/// The start of a data phase from the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DataPhase {
    pub code: OperationCode,
    pub transaction: TransactionId,
    /// Payload bytes announced; `None` when the length did not fit (USB 0xFFFFFFFF: read
    /// until a short packet).
    pub payload_len: Option<u64>,
}

/// Which way an operation's data phase goes. PTP/IP announces it in the CmdRequest
/// (libgphoto2 ptpip.c `ptp_ptpip_sendreq`: 2 when sending data, 1 otherwise); USB needs
/// it only to know whether a data-out container follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DataDirection {
    /// No data phase, or one from the device to the host.
    NoneOrIn,
    /// A data phase from the host to the device follows the command.
    Out,
}

/// What the device sends after a command: a data phase, or the response.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Incoming {
    Data(DataPhase),
    Response(Response),
}

/// Moves PTP phases between host and device, plus the class requests.
pub trait PtpTransport: Send {
    /// Sends an operation request; `direction` says whether [`send_data`](Self::send_data)
    /// follows.
    fn send_command(
        &mut self,
        command: &Command,
        direction: DataDirection,
        limit: Duration,
    ) -> impl Future<Output = Result<(), TransportError>> + Send;

    /// Sends the whole host-to-device data phase of `command`.
    fn send_data(
        &mut self,
        code: OperationCode,
        transaction: TransactionId,
        payload: &[u8],
        limit: Duration,
    ) -> impl Future<Output = Result<(), TransportError>> + Send;

    /// Receives the start of the device's next phase.
    fn receive(&mut self, limit: Duration) -> impl Future<Output = Result<Incoming, TransportError>> + Send;

    /// Receives the next chunk of the data phase [`receive`](Self::receive) started; `None`
    /// once the phase has ended.
    fn receive_data(
        &mut self,
        limit: Duration,
    ) -> impl Future<Output = Result<Option<Vec<u8>>, TransportError>> + Send;

    /// Receives the next event (USB interrupt endpoint, PTP/IP event connection).
    fn receive_event(
        &mut self,
        limit: Duration,
    ) -> impl Future<Output = Result<Event, TransportError>> + Send;

    /// Reads and discards whatever the device has queued for the host, until it is quiet.
    /// Returns the bytes discarded.
    fn drain(&mut self, limit: Duration) -> impl Future<Output = Result<usize, TransportError>> + Send;

    /// Class request Cancel (USB 0x64, PTP/IP Cancel packet) for a transaction.
    fn cancel(
        &mut self,
        transaction: TransactionId,
        limit: Duration,
    ) -> impl Future<Output = Result<(), TransportError>> + Send;

    /// Class request Device Reset (USB 0x66); PTP/IP, which has none, reconnects. Closes
    /// the session on the device.
    fn reset(&mut self, limit: Duration) -> impl Future<Output = Result<(), TransportError>> + Send;

    /// A USB port reset (libusb `libusb_reset_device`): the last resort after the class
    /// requests, which re-initialises the device as replugging it would; the device may
    /// come back at a new address, which the transport follows by serial. Closes the
    /// session. Transports without ports answer [`TransportError::Unsupported`].
    fn port_reset(&mut self, limit: Duration) -> impl Future<Output = Result<(), TransportError>> + Send {
        let _ = limit;
        async { Err(TransportError::Unsupported("USB port reset")) }
    }

    /// Class request Get Device Status (USB 0x67). PTP/IP has no such request: its
    /// transport answers from its own state.
    fn status(
        &mut self,
        limit: Duration,
    ) -> impl Future<Output = Result<DeviceStatus, TransportError>> + Send;
}
