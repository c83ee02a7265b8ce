//! A PTP session client: the initiator side of ISO 15740 over any [`PtpTransport`].
//!
//! Transaction ids follow libgphoto2 `camlibs/ptp2/ptp.c`: OpenSession carries 0, the operations
//! after it 1, 2, …; GetDeviceInfo is sent inside the session. Every transport call is
//! bounded by `tokio::time::timeout`. A DeviceBusy answer is retried as a new transaction
//! after a doubling, capped delay. A reply whose transaction id is older than the current
//! one is a stale leftover and is skipped (at most [`MAX_STALE_REPLIES`] times, as
//! libgphoto2's `ptp_transaction_new` does); a newer one is a [`PtpError::TransactionMismatch`].
//!
//! A transaction that did not end with its response (a timeout, a transport error, a
//! mismatch, a cancelled future) leaves the device in an unknown state. The next transaction
//! first runs [`PtpClient::recover`], in libgphoto2's order: drain the stale tail, class
//! Cancel (then poll Get Device Status until idle) or, failing that, class Reset, and if
//! even that fails a USB port reset ([`PtpTransport::port_reset`], libgphoto2's
//! `gp_port_reset` as the last step), then reopen the session. OpenSession failing is
//! answered with a reset (class, then port), up to [`OPEN_SESSION_RESETS`] times.

use std::fmt;
use std::future::Future;
use std::num::NonZeroU32;
use std::time::Duration;

use tokio::time::Instant;
use tracing::{debug, info, warn};

use super::codec::{
    CodecError, Command, DataType, DeviceInfo, DevicePropDesc, Event, EventCode, ObjectFormat, ObjectHandle,
    ObjectInfo, OperationCode, Params, PropValue, PropertyCode, Response, ResponseCode, StorageId,
    StorageInfo, TransactionId, decode_u32_array,
};
use super::transport::{DataDirection, DataPhase, Incoming, PtpTransport, TransportError};

/// Stale replies (older transaction id) skipped within one transaction.
pub const MAX_STALE_REPLIES: usize = 3;
/// Class resets (0x66) tried when OpenSession fails: up to 3, as libgphoto2's `camera_init`
/// does (`camlibs/ptp2/library.c`, `ptp_usb_control_device_reset_request` while `tries < 3`).
pub const OPEN_SESSION_RESETS: usize = 3;
/// Get Device Status polls after a Cancel before giving up and resetting.
const STATUS_POLLS: u32 = 10;

/// A session id: any value but 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SessionId(pub NonZeroU32);

impl SessionId {
    pub const FIRST: SessionId = SessionId(NonZeroU32::MIN);
}

/// Time limits of the phases.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Timeouts {
    /// Sending a command, and waiting for the device's next phase.
    pub command: Duration,
    /// Each chunk of a data phase, in either direction.
    pub data: Duration,
    /// From InitiateCapture's response to CaptureComplete.
    pub capture: Duration,
    /// Each step of recovery (drain, class request).
    pub recovery: Duration,
}

impl Default for Timeouts {
    /// libgphoto2's USB timeouts: 8 s per transfer, 20 s for a capture.
    fn default() -> Timeouts {
        Timeouts {
            command: Duration::from_secs(8),
            data: Duration::from_secs(8),
            capture: Duration::from_secs(20),
            recovery: Duration::from_secs(2),
        }
    }
}

/// How DeviceBusy is retried: `attempts` tries in all, the delay doubling from
/// `first_delay` up to `max_delay`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BusyRetry {
    pub attempts: u32,
    pub first_delay: Duration,
    pub max_delay: Duration,
}

impl BusyRetry {
    /// The delay before retry number `retry` (0-based).
    pub fn delay(&self, retry: u32) -> Duration {
        let factor = 1u32.checked_shl(retry.min(31)).unwrap_or(u32::MAX);
        self.first_delay.saturating_mul(factor).min(self.max_delay)
    }
}

impl Default for BusyRetry {
    fn default() -> BusyRetry {
        BusyRetry {
            attempts: 10,
            first_delay: Duration::from_millis(20),
            max_delay: Duration::from_millis(500),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClientConfig {
    pub session: SessionId,
    pub timeouts: Timeouts,
    pub busy: BusyRetry,
}

impl Default for ClientConfig {
    fn default() -> ClientConfig {
        ClientConfig {
            session: SessionId::FIRST,
            timeouts: Timeouts::default(),
            busy: BusyRetry::default(),
        }
    }
}

/// The phase of a transaction an error happened in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Command,
    DataOut,
    DataIn,
    Response,
    Event,
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Phase::Command => "command",
            Phase::DataOut => "data-out",
            Phase::DataIn => "data-in",
            Phase::Response => "response",
            Phase::Event => "event",
        })
    }
}

/// A step of [`PtpClient::recover`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecoveryStep {
    Drain,
    Cancel,
    Status,
    Reset,
    PortReset,
}

impl fmt::Display for RecoveryStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RecoveryStep::Drain => "drain",
            RecoveryStep::Cancel => "class cancel",
            RecoveryStep::Status => "class get device status",
            RecoveryStep::Reset => "class device reset",
            RecoveryStep::PortReset => "USB port reset",
        })
    }
}

/// A failed PTP operation.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PtpError {
    #[error("{operation}: timed out in the {phase} phase")]
    Timeout { operation: OperationCode, phase: Phase },
    #[error("{operation}: transport failed in the {phase} phase: {source}")]
    Transport {
        operation: OperationCode,
        phase: Phase,
        source: TransportError,
    },
    /// The device answered with an error code (also when the response came in place of
    /// the data phase).
    #[error("{operation}: device answered {code}")]
    Response {
        operation: OperationCode,
        code: ResponseCode,
    },
    #[error("{operation}: device still busy after {attempts} attempts")]
    Busy { operation: OperationCode, attempts: u32 },
    #[error("{operation}: device answered OK without the data phase")]
    MissingData { operation: OperationCode },
    #[error("{operation}: device sent a data phase the operation does not have")]
    UnexpectedData { operation: OperationCode },
    #[error("{operation}: data phase carries operation code {found:#06x}")]
    DataCodeMismatch { operation: OperationCode, found: u16 },
    #[error("{operation}: expected {expected}, device answered {found}")]
    TransactionMismatch {
        operation: OperationCode,
        expected: TransactionId,
        found: TransactionId,
    },
    #[error("{operation}: data phase announced {expected} bytes and carried {received}")]
    DataLength {
        operation: OperationCode,
        expected: u64,
        received: u64,
    },
    #[error("{operation}: malformed dataset: {source}")]
    Dataset {
        operation: OperationCode,
        source: CodecError,
    },
    #[error("{operation}: cannot encode the request: {source}")]
    Encode {
        operation: OperationCode,
        source: CodecError,
    },
    #[error("capture ({transaction}) failed: device sent {event}")]
    CaptureFailed {
        transaction: TransactionId,
        event: EventCode,
    },
    #[error("recovery: {step} failed: {reason}")]
    Recovery { step: RecoveryStep, reason: String },
    #[error("no session is open")]
    NoSession,
}

impl PtpError {
    /// Whether retrying (after the automatic recovery) may succeed.
    pub fn is_transient(&self) -> bool {
        match self {
            PtpError::Timeout { .. }
            | PtpError::Busy { .. }
            | PtpError::TransactionMismatch { .. }
            | PtpError::DataLength { .. }
            | PtpError::UnexpectedData { .. }
            | PtpError::DataCodeMismatch { .. } => true,
            PtpError::Transport { source, .. } => *source != TransportError::Disconnected,
            _ => false,
        }
    }
}

/// What a capture produced.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Capture {
    /// The InitiateCapture transaction.
    pub transaction: TransactionId,
    /// The objects ObjectAdded reported, in order.
    pub objects: Vec<ObjectHandle>,
    /// Other events that arrived meanwhile (DevicePropChanged, …).
    pub other_events: Vec<Event>,
}

/// Where a data-in phase goes.
type Sink<'r, 'f> = &'r mut (dyn FnMut(&[u8]) + Send + 'f);

/// Runs one transport call under `limit`, mapping its failure to the operation and phase.
async fn bounded<R>(
    operation: OperationCode,
    phase: Phase,
    limit: Duration,
    call: impl Future<Output = Result<R, TransportError>>,
) -> Result<R, PtpError> {
    match tokio::time::timeout(limit, call).await {
        Err(_) | Ok(Err(TransportError::Timeout)) => Err(PtpError::Timeout { operation, phase }),
        Ok(Err(source)) => Err(PtpError::Transport {
            operation,
            phase,
            source,
        }),
        Ok(Ok(v)) => Ok(v),
    }
}

/// The least time a port reset gets: the device leaves the bus and enumerates again.
pub const PORT_RESET_TIME: Duration = Duration::from_secs(5);

/// Runs one recovery call under `limit`.
async fn recovery_call<R>(
    step: RecoveryStep,
    limit: Duration,
    call: impl Future<Output = Result<R, TransportError>>,
) -> Result<R, PtpError> {
    match tokio::time::timeout(limit, call).await {
        Err(_) => Err(PtpError::Recovery {
            step,
            reason: TransportError::Timeout.to_string(),
        }),
        Ok(Err(e)) => Err(PtpError::Recovery {
            step,
            reason: e.to_string(),
        }),
        Ok(Ok(v)) => Ok(v),
    }
}

/// A PTP session with one device.
pub struct PtpClient<T> {
    transport: T,
    config: ClientConfig,
    /// The transaction id the next in-session operation gets.
    next: u32,
    session_open: bool,
    /// The transaction that started but did not end with its response.
    unfinished: Option<TransactionId>,
    device_info: Option<DeviceInfo>,
}

impl<T: PtpTransport> PtpClient<T> {
    /// A client with no session yet; [`connect`](Self::connect) opens one.
    pub fn new(transport: T, config: ClientConfig) -> PtpClient<T> {
        PtpClient {
            transport,
            config,
            next: 1,
            session_open: false,
            unfinished: None,
            device_info: None,
        }
    }

    /// Opens a session and reads the DeviceInfo inside it.
    pub async fn open(transport: T, config: ClientConfig) -> Result<PtpClient<T>, PtpError> {
        let mut client = PtpClient::new(transport, config);
        client.connect().await?;
        Ok(client)
    }

    /// OpenSession (resetting the device if it fails), then GetDeviceInfo.
    pub async fn connect(&mut self) -> Result<&DeviceInfo, PtpError> {
        self.open_session().await?;
        let info = self.get_device_info().await?;
        Ok(self.device_info.insert(info))
    }

    /// The DeviceInfo read by [`connect`](Self::connect).
    pub fn device_info(&self) -> Option<&DeviceInfo> {
        self.device_info.as_ref()
    }

    pub fn session_open(&self) -> bool {
        self.session_open
    }

    /// The transaction id the next operation will carry.
    pub fn next_transaction(&self) -> TransactionId {
        TransactionId(self.next)
    }

    /// Whether the next operation will first run [`recover`](Self::recover).
    pub fn needs_recovery(&self) -> bool {
        self.unfinished.is_some()
    }

    pub fn transport(&self) -> &T {
        &self.transport
    }

    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    pub fn into_transport(self) -> T {
        self.transport
    }

    /// CloseSession.
    pub async fn close(&mut self) -> Result<(), PtpError> {
        self.transact(OperationCode::CLOSE_SESSION, &[], None, None)
            .await?;
        self.session_open = false;
        Ok(())
    }

    pub async fn get_device_info(&mut self) -> Result<DeviceInfo, PtpError> {
        let op = OperationCode::GET_DEVICE_INFO;
        let data = self.transact_in(op, &[]).await?;
        DeviceInfo::decode(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })
    }

    pub async fn storage_ids(&mut self) -> Result<Vec<StorageId>, PtpError> {
        let op = OperationCode::GET_STORAGE_IDS;
        let data = self.transact_in(op, &[]).await?;
        let ids = decode_u32_array(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })?;
        Ok(ids.into_iter().map(StorageId).collect())
    }

    pub async fn storage_info(&mut self, storage: StorageId) -> Result<StorageInfo, PtpError> {
        let op = OperationCode::GET_STORAGE_INFO;
        let data = self.transact_in(op, &[storage.0]).await?;
        StorageInfo::decode(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })
    }

    /// The objects on `storage` ([`StorageId::ALL`] for every storage), of `format` if
    /// given, in any folder.
    pub async fn object_handles(
        &mut self,
        storage: StorageId,
        format: Option<ObjectFormat>,
    ) -> Result<Vec<ObjectHandle>, PtpError> {
        let op = OperationCode::GET_OBJECT_HANDLES;
        let format = format.map_or(0, |f| u32::from(f.0));
        let data = self.transact_in(op, &[storage.0, format, 0]).await?;
        let handles = decode_u32_array(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })?;
        Ok(handles.into_iter().map(ObjectHandle).collect())
    }

    pub async fn object_info(&mut self, object: ObjectHandle) -> Result<ObjectInfo, PtpError> {
        let op = OperationCode::GET_OBJECT_INFO;
        let data = self.transact_in(op, &[object.0]).await?;
        ObjectInfo::decode(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })
    }

    /// GetObject into memory.
    pub async fn get_object(&mut self, object: ObjectHandle) -> Result<Vec<u8>, PtpError> {
        self.transact_in(OperationCode::GET_OBJECT, &[object.0]).await
    }

    /// GetObject, handing each chunk to `sink` as it arrives. Returns the bytes received.
    pub async fn get_object_into(
        &mut self,
        object: ObjectHandle,
        sink: Sink<'_, '_>,
    ) -> Result<u64, PtpError> {
        let mut total = 0u64;
        let mut counting = |chunk: &[u8]| {
            total += chunk.len() as u64;
            sink(chunk);
        };
        self.transact(OperationCode::GET_OBJECT, &[object.0], None, Some(&mut counting))
            .await?;
        Ok(total)
    }

    pub async fn delete_object(&mut self, object: ObjectHandle) -> Result<(), PtpError> {
        self.transact(OperationCode::DELETE_OBJECT, &[object.0, 0], None, None)
            .await
            .map(drop)
    }

    pub async fn device_prop_desc(&mut self, property: PropertyCode) -> Result<DevicePropDesc, PtpError> {
        let op = OperationCode::GET_DEVICE_PROP_DESC;
        let data = self.transact_in(op, &[u32::from(property.0)]).await?;
        DevicePropDesc::decode(&data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })
    }

    /// GetDevicePropValue; the caller names the type (from the property's description).
    pub async fn device_prop_value(
        &mut self,
        property: PropertyCode,
        data_type: DataType,
    ) -> Result<PropValue, PtpError> {
        let op = OperationCode::GET_DEVICE_PROP_VALUE;
        let data = self.transact_in(op, &[u32::from(property.0)]).await?;
        PropValue::decode(data_type, &data).map_err(|source| PtpError::Dataset {
            operation: op,
            source,
        })
    }

    pub async fn set_device_prop_value(
        &mut self,
        property: PropertyCode,
        value: &PropValue,
    ) -> Result<(), PtpError> {
        let op = OperationCode::SET_DEVICE_PROP_VALUE;
        let data = value.encode().map_err(|source| PtpError::Encode {
            operation: op,
            source,
        })?;
        self.transact(op, &[u32::from(property.0)], Some(&data), None)
            .await
            .map(drop)
    }

    /// InitiateCapture on the default storage in the default format. Returns the
    /// transaction the completion events refer to.
    pub async fn initiate_capture(&mut self) -> Result<TransactionId, PtpError> {
        let response = self
            .transact(OperationCode::INITIATE_CAPTURE, &[0, 0], None, None)
            .await?;
        Ok(response.transaction)
    }

    /// InitiateOpenCapture on the default storage in the default format: the shutter stays
    /// open until [`terminate_open_capture`](Self::terminate_open_capture). Returns the
    /// transaction the completion events will name.
    pub async fn initiate_open_capture(&mut self) -> Result<TransactionId, PtpError> {
        let response = self
            .transact(OperationCode::INITIATE_OPEN_CAPTURE, &[0, 0], None, None)
            .await?;
        Ok(response.transaction)
    }

    /// TerminateOpenCapture of the open capture `capture`. Its ObjectAdded and
    /// CaptureComplete events follow: collect them with
    /// [`wait_for_capture`](Self::wait_for_capture)`(capture)`.
    pub async fn terminate_open_capture(&mut self, capture: TransactionId) -> Result<(), PtpError> {
        self.transact(OperationCode::TERMINATE_OPEN_CAPTURE, &[capture.0], None, None)
            .await
            .map(drop)
    }

    /// Waits up to the capture timeout for the CaptureComplete of `capture`, collecting the
    /// ObjectAdded handles before it.
    pub async fn wait_for_capture(&mut self, capture: TransactionId) -> Result<Capture, PtpError> {
        let op = OperationCode::INITIATE_CAPTURE;
        let deadline = Instant::now() + self.config.timeouts.capture;
        let mut objects = Vec::new();
        let mut other_events = Vec::new();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let event = bounded(op, Phase::Event, left, self.transport.receive_event(left)).await?;
            debug!(code = %event.code, tid = event.transaction.0, "event");
            match event.code {
                EventCode::OBJECT_ADDED => objects.extend(event.params.get(0).map(ObjectHandle)),
                EventCode::CAPTURE_COMPLETE
                    if event.transaction == capture || event.params.get(0) == Some(capture.0) =>
                {
                    return Ok(Capture {
                        transaction: capture,
                        objects,
                        other_events,
                    });
                }
                EventCode::STORE_FULL => {
                    return Err(PtpError::CaptureFailed {
                        transaction: capture,
                        event: event.code,
                    });
                }
                _ => other_events.push(event),
            }
        }
    }

    /// InitiateCapture, then wait for its completion.
    pub async fn capture(&mut self) -> Result<Capture, PtpError> {
        let tid = self.initiate_capture().await?;
        self.wait_for_capture(tid).await
    }

    /// The next event, whatever it is.
    pub async fn next_event(&mut self, limit: Duration) -> Result<Event, PtpError> {
        let op = OperationCode::INITIATE_CAPTURE;
        bounded(op, Phase::Event, limit, self.transport.receive_event(limit)).await
    }

    /// Brings device and client back in step after an unfinished transaction: drain, class
    /// Cancel and wait for the device to be idle (or class Reset if that fails), then close
    /// and reopen the session so transaction ids restart at 0.
    pub async fn recover(&mut self) -> Result<(), PtpError> {
        let aborted = self
            .unfinished
            .take()
            .unwrap_or(TransactionId(self.next.wrapping_sub(1)));
        let limit = self.config.timeouts.recovery;
        info!(aborted = aborted.0, "recovering the PTP session");
        let cancelled = match recovery_call(RecoveryStep::Drain, limit, self.transport.drain(limit)).await {
            Ok(bytes) => {
                debug!(bytes, "drained");
                self.cancel_and_wait(aborted).await
            }
            Err(e) => Err(e),
        };
        match cancelled {
            Ok(()) if self.session_open => {
                // A Cancel leaves the session open: close it, so the reopen starts clean.
                if let Err(e) = self.close_session_once().await {
                    warn!(error = %e, "CloseSession after cancel failed; resetting");
                    self.class_reset().await?;
                }
            }
            Ok(()) => {}
            Err(e) => {
                warn!(error = %e, "cancel failed; resetting");
                self.class_reset().await?;
            }
        }
        self.session_open = false;
        self.open_session().await
    }

    async fn cancel_and_wait(&mut self, aborted: TransactionId) -> Result<(), PtpError> {
        let limit = self.config.timeouts.recovery;
        recovery_call(RecoveryStep::Cancel, limit, self.transport.cancel(aborted, limit)).await?;
        for poll in 0..STATUS_POLLS {
            let status = recovery_call(RecoveryStep::Status, limit, self.transport.status(limit)).await?;
            match status.code {
                ResponseCode::OK => return Ok(()),
                ResponseCode::DEVICE_BUSY | ResponseCode::TRANSACTION_CANCELED => {
                    tokio::time::sleep(self.config.busy.delay(poll)).await;
                }
                code => {
                    return Err(PtpError::Recovery {
                        step: RecoveryStep::Status,
                        reason: format!("device status {code}"),
                    });
                }
            }
        }
        Err(PtpError::Recovery {
            step: RecoveryStep::Status,
            reason: format!("device still busy after {STATUS_POLLS} polls"),
        })
    }

    /// Class Reset, which also closes the session, or if it fails a port reset; then a
    /// drain of what the reset left.
    async fn class_reset(&mut self) -> Result<(), PtpError> {
        let limit = self.config.timeouts.recovery;
        if let Err(e) = recovery_call(RecoveryStep::Reset, limit, self.transport.reset(limit)).await {
            warn!(error = %e, "class reset failed; resetting the port");
            // Re-enumeration takes the device off the bus for a while: a longer limit.
            let port_limit = limit.max(PORT_RESET_TIME);
            match tokio::time::timeout(port_limit, self.transport.port_reset(port_limit)).await {
                Ok(Ok(())) => info!("port reset"),
                // No port to reset (PTP/IP): the class reset's failure stands.
                Ok(Err(TransportError::Unsupported(_))) => return Err(e),
                Ok(Err(port)) => {
                    return Err(PtpError::Recovery {
                        step: RecoveryStep::PortReset,
                        reason: port.to_string(),
                    });
                }
                Err(_) => {
                    return Err(PtpError::Recovery {
                        step: RecoveryStep::PortReset,
                        reason: TransportError::Timeout.to_string(),
                    });
                }
            }
        }
        self.session_open = false;
        self.unfinished = None;
        if let Err(e) = recovery_call(RecoveryStep::Drain, limit, self.transport.drain(limit)).await {
            warn!(error = %e, "drain after reset failed");
        }
        Ok(())
    }

    /// OpenSession with transaction id 0; on failure a class Reset and another try, up to
    /// [`OPEN_SESSION_RESETS`] resets.
    async fn open_session(&mut self) -> Result<(), PtpError> {
        let mut resets = 0;
        loop {
            match self.open_session_once().await {
                Ok(()) => return Ok(()),
                Err(e) if resets < OPEN_SESSION_RESETS => {
                    warn!(error = %e, resets, "OpenSession failed; resetting the device");
                    resets += 1;
                    self.class_reset().await?;
                }
                Err(e) => return Err(e),
            }
        }
    }

    async fn open_session_once(&mut self) -> Result<(), PtpError> {
        let operation = OperationCode::OPEN_SESSION;
        self.session_open = false;
        let command = Command {
            code: operation,
            transaction: TransactionId(0),
            params: Params::from([self.config.session.0.get()]),
        };
        let (response, _) = self.exchange(command, None, None).await?;
        match response.code {
            ResponseCode::OK => {
                self.session_open = true;
                self.next = 1;
                Ok(())
            }
            code => Err(PtpError::Response { operation, code }),
        }
    }

    async fn close_session_once(&mut self) -> Result<(), PtpError> {
        let operation = OperationCode::CLOSE_SESSION;
        let command = Command {
            code: operation,
            transaction: self.take_transaction(),
            params: Params::default(),
        };
        let (response, _) = self.exchange(command, None, None).await?;
        self.session_open = false;
        match response.code {
            ResponseCode::OK | ResponseCode::SESSION_NOT_OPEN => Ok(()),
            code => Err(PtpError::Response { operation, code }),
        }
    }

    fn take_transaction(&mut self) -> TransactionId {
        let tid = self.next;
        // 0 belongs to OpenSession and 0xFFFFFFFF is reserved: wrap to 1.
        self.next = if tid >= 0xFFFF_FFFE { 1 } else { tid + 1 };
        TransactionId(tid)
    }

    /// A transaction with a data-in phase, collected in memory.
    async fn transact_in(&mut self, operation: OperationCode, params: &[u32]) -> Result<Vec<u8>, PtpError> {
        let mut data = Vec::new();
        let mut sink = |chunk: &[u8]| data.extend_from_slice(chunk);
        self.transact(operation, params, None, Some(&mut sink)).await?;
        Ok(data)
    }

    /// One operation inside the session: recovery first if the last transaction did not
    /// finish, DeviceBusy retried, error codes turned into [`PtpError::Response`].
    async fn transact(
        &mut self,
        operation: OperationCode,
        params: &[u32],
        data_out: Option<&[u8]>,
        mut data_in: Option<Sink<'_, '_>>,
    ) -> Result<Response, PtpError> {
        let params = Params::new(params).map_err(|source| PtpError::Encode { operation, source })?;
        if self.unfinished.is_some() {
            self.recover().await?;
        }
        if !self.session_open {
            return Err(PtpError::NoSession);
        }
        let busy = self.config.busy.clone();
        let mut attempt = 0;
        loop {
            attempt += 1;
            let command = Command {
                code: operation,
                transaction: self.take_transaction(),
                params,
            };
            let (response, got_data) = self.exchange(command, data_out, data_in.as_deref_mut()).await?;
            match response.code {
                ResponseCode::OK if data_in.is_some() && !got_data => {
                    return Err(PtpError::MissingData { operation });
                }
                ResponseCode::OK => return Ok(response),
                ResponseCode::DEVICE_BUSY if attempt < busy.attempts => {
                    let delay = busy.delay(attempt - 1);
                    debug!(%operation, attempt, ?delay, "device busy; retrying");
                    tokio::time::sleep(delay).await;
                }
                ResponseCode::DEVICE_BUSY => {
                    return Err(PtpError::Busy {
                        operation,
                        attempts: attempt,
                    });
                }
                code => return Err(PtpError::Response { operation, code }),
            }
        }
    }

    /// One transaction on the wire: command, optional data-out, optional data-in, response.
    /// Returns the response and whether a data-in phase came. Marks the transaction
    /// unfinished until its response has arrived.
    async fn exchange(
        &mut self,
        command: Command,
        data_out: Option<&[u8]>,
        mut data_in: Option<Sink<'_, '_>>,
    ) -> Result<(Response, bool), PtpError> {
        let op = command.code;
        let tid = command.transaction;
        let t = self.config.timeouts.clone();
        let direction = match data_out {
            Some(_) => DataDirection::Out,
            None => DataDirection::NoneOrIn,
        };
        debug!(%op, tid = tid.0, "transaction");
        self.unfinished = Some(tid);
        bounded(
            op,
            Phase::Command,
            t.command,
            self.transport.send_command(&command, direction, t.command),
        )
        .await?;
        if let Some(payload) = data_out {
            bounded(
                op,
                Phase::DataOut,
                t.data,
                self.transport.send_data(op, tid, payload, t.data),
            )
            .await?;
        }
        let mut got_data = false;
        let mut stale = 0;
        loop {
            let incoming = bounded(op, Phase::Response, t.command, self.transport.receive(t.command)).await?;
            let found = match incoming {
                Incoming::Data(phase) => phase.transaction,
                Incoming::Response(response) => response.transaction,
            };
            if found != tid {
                if found < tid && stale < MAX_STALE_REPLIES {
                    stale += 1;
                    warn!(%op, expected = tid.0, found = found.0, "skipping a stale reply");
                    if let Incoming::Data(_) = incoming {
                        self.discard_data(op).await?;
                    }
                    continue;
                }
                return Err(PtpError::TransactionMismatch {
                    operation: op,
                    expected: tid,
                    found,
                });
            }
            match incoming {
                Incoming::Data(phase) => {
                    let sink = match data_in.as_deref_mut() {
                        Some(sink) if !got_data => sink,
                        _ => return Err(PtpError::UnexpectedData { operation: op }),
                    };
                    if phase.code != op {
                        return Err(PtpError::DataCodeMismatch {
                            operation: op,
                            found: phase.code.0,
                        });
                    }
                    self.receive_payload(op, phase, sink).await?;
                    got_data = true;
                }
                Incoming::Response(response) => {
                    self.unfinished = None;
                    return Ok((response, got_data));
                }
            }
        }
    }

    /// Reads a data phase to its end into `sink`, checking the announced length.
    async fn receive_payload(
        &mut self,
        op: OperationCode,
        phase: DataPhase,
        sink: Sink<'_, '_>,
    ) -> Result<u64, PtpError> {
        let limit = self.config.timeouts.data;
        let mut received = 0u64;
        let too_long = |received: u64| phase.payload_len.is_some_and(|expected| received > expected);
        while let Some(chunk) = bounded(op, Phase::DataIn, limit, self.transport.receive_data(limit)).await? {
            received += chunk.len() as u64;
            if too_long(received) {
                break;
            }
            sink(&chunk);
        }
        match phase.payload_len {
            Some(expected) if expected != received => Err(PtpError::DataLength {
                operation: op,
                expected,
                received,
            }),
            _ => Ok(received),
        }
    }

    /// Reads a stale data phase to its end and drops it.
    async fn discard_data(&mut self, op: OperationCode) -> Result<(), PtpError> {
        let limit = self.config.timeouts.data;
        while bounded(op, Phase::DataIn, limit, self.transport.receive_data(limit))
            .await?
            .is_some()
        {}
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dome::ptp::codec::{FlashMode, PropForm};
    use crate::dome::ptp::loopback::{Fault, LoopbackConfig, LoopbackTransport, WireCall};
    use crate::dome::ptp::responder::{CameraResponder, CameraSpec, STORAGE, image_bytes};

    const OP: OperationCode = OperationCode::OPEN_SESSION;
    const CLOSE: OperationCode = OperationCode::CLOSE_SESSION;
    const INFO: OperationCode = OperationCode::GET_DEVICE_INFO;
    const IDS: OperationCode = OperationCode::GET_STORAGE_IDS;
    const SINFO: OperationCode = OperationCode::GET_STORAGE_INFO;
    const GET: OperationCode = OperationCode::GET_OBJECT;

    fn config() -> ClientConfig {
        ClientConfig {
            session: SessionId::FIRST,
            timeouts: Timeouts {
                command: Duration::from_millis(250),
                data: Duration::from_millis(250),
                capture: Duration::from_millis(300),
                recovery: Duration::from_millis(250),
            },
            busy: BusyRetry {
                attempts: 4,
                first_delay: Duration::from_millis(5),
                max_delay: Duration::from_millis(20),
            },
        }
    }

    fn transport(image_len: usize, loopback: LoopbackConfig) -> LoopbackTransport {
        let spec = CameraSpec {
            image_len,
            ..CameraSpec::default()
        };
        LoopbackTransport::new(CameraResponder::new(spec), loopback)
    }

    async fn open(t: LoopbackTransport) -> PtpClient<LoopbackTransport> {
        PtpClient::open(t, config()).await.expect("session opens")
    }

    fn tids(client: &PtpClient<LoopbackTransport>) -> Vec<(OperationCode, u32)> {
        client
            .transport()
            .commands()
            .into_iter()
            .map(|(op, t)| (op, t.0))
            .collect()
    }

    fn drains(client: &PtpClient<LoopbackTransport>) -> usize {
        let calls = client.transport().calls();
        calls.iter().filter(|c| matches!(c, WireCall::Drain(_))).count()
    }

    #[tokio::test]
    async fn full_session_uses_transaction_ids_0_then_1_2_3() {
        let mut t = transport(1000, LoopbackConfig::default());
        let a = t.camera_mut().add_object("A.JPG", vec![1, 2, 3]);
        let b = t
            .camera_mut()
            .add_object("B.JPG", image_bytes(ObjectHandle(9), 40_000));
        let mut client = open(t).await;
        assert_eq!(
            tids(&client),
            [(OP, 0), (INFO, 1)],
            "GetDeviceInfo inside the session"
        );
        let info = client.device_info().unwrap();
        assert_eq!(info.model, "simulated PTP camera");
        assert_eq!(info.vendor_extension_id, 0, "neutral vendor");
        assert!(info.supports(OperationCode::INITIATE_CAPTURE));

        assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
        assert_eq!(
            client.storage_info(STORAGE).await.unwrap().description,
            "simulated card"
        );
        assert_eq!(client.object_handles(StorageId::ALL, None).await.unwrap(), [a, b]);
        assert_eq!(client.object_info(b).await.unwrap().filename, "B.JPG");
        assert_eq!(
            client.get_object(b).await.unwrap(),
            image_bytes(ObjectHandle(9), 40_000)
        );
        client.delete_object(a).await.unwrap();
        assert_eq!(
            client
                .object_handles(STORAGE, Some(ObjectFormat::EXIF_JPEG))
                .await
                .unwrap(),
            [b]
        );
        client.close().await.unwrap();
        assert!(!client.session_open());
        assert_eq!(client.transport().camera().session(), None);

        use OperationCode as O;
        let expected = [
            (OP, 0),
            (INFO, 1),
            (IDS, 2),
            (SINFO, 3),
            (O::GET_OBJECT_HANDLES, 4),
            (O::GET_OBJECT_INFO, 5),
            (GET, 6),
            (O::DELETE_OBJECT, 7),
            (O::GET_OBJECT_HANDLES, 8),
            (CLOSE, 9),
        ];
        assert_eq!(tids(&client), expected);
        assert_eq!(client.close().await, Err(PtpError::NoSession));
    }

    #[tokio::test]
    async fn device_properties_iso_and_flash_mode() {
        let mut client = open(transport(100, LoopbackConfig::default())).await;
        let iso = PropertyCode::EXPOSURE_INDEX;
        let desc = client.device_prop_desc(iso).await.unwrap();
        assert_eq!(desc.data_type, DataType::UInt16);
        assert!(matches!(&desc.form, PropForm::Enumeration(v) if v.contains(&PropValue::UInt16(400))));
        client
            .set_device_prop_value(iso, &PropValue::UInt16(400))
            .await
            .unwrap();
        assert_eq!(
            client.device_prop_value(iso, desc.data_type).await.unwrap(),
            PropValue::UInt16(400)
        );
        assert_eq!(
            client.set_device_prop_value(iso, &PropValue::UInt16(123)).await,
            Err(PtpError::Response {
                operation: OperationCode::SET_DEVICE_PROP_VALUE,
                code: ResponseCode::INVALID_DEVICE_PROP_VALUE
            })
        );
        let calls = client.transport().calls();
        assert!(calls.contains(&WireCall::DataOut(
            OperationCode::SET_DEVICE_PROP_VALUE,
            TransactionId(3),
            2
        )));

        let flash = PropertyCode::FLASH_MODE;
        assert_eq!(
            client.device_prop_value(flash, DataType::UInt16).await.unwrap(),
            PropValue::UInt16(FlashMode::AUTO.0)
        );
        client
            .set_device_prop_value(flash, &PropValue::UInt16(FlashMode::OFF.0))
            .await
            .unwrap();
        let desc = client.device_prop_desc(flash).await.unwrap();
        assert_eq!(desc.current, PropValue::UInt16(FlashMode::OFF.0));

        let exposure = client
            .device_prop_desc(PropertyCode::EXPOSURE_TIME)
            .await
            .unwrap();
        assert!(matches!(exposure.form, PropForm::Range { .. }));
        assert!(!exposure.allows(&PropValue::UInt32(150_001)));
        assert_eq!(
            client
                .device_prop_value(PropertyCode(0x5001), DataType::UInt8)
                .await,
            Err(PtpError::Response {
                operation: OperationCode::GET_DEVICE_PROP_VALUE,
                code: ResponseCode::DEVICE_PROP_NOT_SUPPORTED
            })
        );
    }

    #[tokio::test]
    async fn capture_reports_object_added_then_capture_complete() {
        let len = 30_000;
        let mut client = open(transport(len, LoopbackConfig::default())).await;
        let capture = client.capture().await.unwrap();
        assert_eq!(
            capture.transaction,
            TransactionId(2),
            "InitiateCapture is the first operation"
        );
        assert_eq!(capture.objects.len(), 1);
        assert!(capture.other_events.is_empty());
        let handle = capture.objects[0];
        assert_eq!(
            client.object_info(handle).await.unwrap().compressed_size,
            len as u32
        );
        assert_eq!(client.get_object(handle).await.unwrap(), image_bytes(handle, len));

        // A property change raises an event that a later capture collects on the way.
        let iso = PropertyCode::EXPOSURE_INDEX;
        client
            .set_device_prop_value(iso, &PropValue::UInt16(200))
            .await
            .unwrap();
        let second = client.capture().await.unwrap();
        assert_eq!(second.objects.len(), 1);
        assert_ne!(second.objects[0], handle);
        let codes: Vec<EventCode> = second.other_events.iter().map(|e| e.code).collect();
        assert_eq!(codes, [EventCode::DEVICE_PROP_CHANGED]);
        assert_eq!(second.other_events[0].params.get(0), Some(u32::from(iso.0)));
    }

    #[tokio::test]
    async fn capture_without_completion_times_out_on_the_event_phase() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(
            Some(OperationCode::INITIATE_CAPTURE),
            Fault::DropCaptureComplete,
            1,
        );
        let mut client = open(t).await;
        let start = Instant::now();
        assert_eq!(
            client.capture().await,
            Err(PtpError::Timeout {
                operation: OperationCode::INITIATE_CAPTURE,
                phase: Phase::Event
            })
        );
        assert!(start.elapsed() >= config().timeouts.capture);
        // The bulk pipes are still in step: no recovery needed.
        assert!(!client.needs_recovery());
        client.storage_ids().await.unwrap();
        assert_eq!(drains(&client), 0);
    }

    #[tokio::test]
    async fn busy_is_retried_as_new_transactions_with_backoff() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(IDS), Fault::Busy, 3);
        let mut client = open(t).await;
        let start = Instant::now();
        assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
        // Delays 5, 10, 20 ms.
        assert!(
            start.elapsed() >= Duration::from_millis(35),
            "{:?}",
            start.elapsed()
        );
        assert_eq!(tids(&client)[2..], [(IDS, 2), (IDS, 3), (IDS, 4), (IDS, 5)]);

        client.transport_mut().inject(Some(IDS), Fault::Busy, 4);
        assert_eq!(
            client.storage_ids().await,
            Err(PtpError::Busy {
                operation: IDS,
                attempts: 4
            })
        );
        assert!(
            !client.needs_recovery(),
            "a busy answer is a finished transaction"
        );
        assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    }

    #[test]
    fn busy_delay_doubles_up_to_the_cap() {
        let busy = config().busy;
        let delays: Vec<u64> = (0..5).map(|r| busy.delay(r).as_millis() as u64).collect();
        assert_eq!(delays, [5, 10, 20, 20, 20]);
        assert_eq!(busy.delay(u32::MAX), busy.max_delay);
    }

    #[tokio::test]
    async fn silent_device_times_out_then_recovers() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(SINFO), Fault::NoResponse, 1);
        let mut client = open(t).await;
        let start = Instant::now();
        assert_eq!(
            client.storage_info(STORAGE).await,
            Err(PtpError::Timeout {
                operation: SINFO,
                phase: Phase::Response
            })
        );
        assert!(start.elapsed() >= config().timeouts.command);
        assert!(client.needs_recovery());
        client.transport_mut().clear_calls();
        assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
        let expected = [
            WireCall::Drain(0),
            WireCall::Cancel(TransactionId(2)),
            WireCall::Status(ResponseCode::DEVICE_BUSY),
            WireCall::Status(ResponseCode::OK),
            WireCall::Command(CLOSE, TransactionId(3)),
            WireCall::Command(OP, TransactionId(0)),
            WireCall::Command(IDS, TransactionId(1)),
        ];
        assert_eq!(client.transport().calls(), expected);
        assert_eq!(client.transport().camera().cancelled(), [TransactionId(2)]);
    }

    #[tokio::test]
    async fn aborted_transfer_is_drained_cancelled_and_session_reopened() {
        let len = 200_000;
        let mut client = open(transport(len, LoopbackConfig::default())).await;
        let handle = client.capture().await.unwrap().objects[0];
        client
            .transport_mut()
            .inject(Some(GET), Fault::StallData { after: 50_000 }, 1);
        assert_eq!(
            client.get_object(handle).await,
            Err(PtpError::Timeout {
                operation: GET,
                phase: Phase::DataIn
            })
        );
        client.transport_mut().clear_calls();
        assert_eq!(client.get_object(handle).await.unwrap(), image_bytes(handle, len));
        let calls = client.transport().calls();
        let WireCall::Drain(stale) = calls[0] else {
            panic!("recovery starts with a drain: {calls:?}");
        };
        assert!(
            stale >= len - 50_000,
            "the stale tail was discarded: {stale} bytes"
        );
        assert_eq!(calls[1], WireCall::Cancel(TransactionId(3)));
        let after_status: Vec<&WireCall> = calls
            .iter()
            .filter(|c| !matches!(c, WireCall::Status(_)))
            .collect();
        assert_eq!(
            after_status[2..],
            [
                &WireCall::Command(CLOSE, TransactionId(4)),
                &WireCall::Command(OP, TransactionId(0)),
                &WireCall::Command(GET, TransactionId(1)),
            ]
        );
    }

    #[tokio::test]
    async fn stale_tail_is_garbage_without_a_drain() {
        // Why recovery drains first: the transport reads on into the old data phase.
        let mut t = transport(100_000, LoopbackConfig::default());
        let handle = t.camera_mut().add_object("X.JPG", vec![0x55; 100_000]);
        t.inject(Some(GET), Fault::StallData { after: 20_000 }, 1);
        let mut client = open(t).await;
        assert!(client.get_object(handle).await.is_err());
        let mut t = client.into_transport();
        let limit = Duration::from_millis(50);
        let command = Command {
            code: IDS,
            transaction: TransactionId(9),
            params: Params::default(),
        };
        t.send_command(&command, DataDirection::NoneOrIn, limit)
            .await
            .unwrap();
        let next = tokio::time::timeout(limit, t.receive(limit)).await.unwrap();
        assert!(
            !matches!(next, Ok(Incoming::Data(DataPhase { code: IDS, .. }))),
            "the old tail, not the new reply: {next:?}"
        );
    }

    #[tokio::test]
    async fn transaction_mismatch_is_detected_and_recovered() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(IDS), Fault::ShiftTransaction(5), 1);
        let mut client = open(t).await;
        assert_eq!(
            client.storage_ids().await,
            Err(PtpError::TransactionMismatch {
                operation: IDS,
                expected: TransactionId(2),
                found: TransactionId(7)
            })
        );
        assert!(client.needs_recovery());
        assert_eq!(
            client.storage_info(STORAGE).await.unwrap().volume_label,
            "PAINTDOME"
        );
        assert_eq!(drains(&client), 1);
        assert_eq!(
            client.next_transaction(),
            TransactionId(2),
            "restarted after OpenSession"
        );
    }

    #[tokio::test]
    async fn stale_duplicate_response_is_skipped() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(IDS), Fault::DuplicateResponse, 1);
        let mut client = open(t).await;
        client.storage_ids().await.unwrap();
        // The second copy (tid 2) is waiting in front of GetStorageInfo's data (tid 3).
        assert_eq!(client.storage_info(STORAGE).await.unwrap().storage_type, 4);
        assert_eq!(drains(&client), 0, "skipped without recovery");
        assert_eq!(tids(&client)[2..], [(IDS, 2), (SINFO, 3)]);
    }

    #[tokio::test]
    async fn response_in_place_of_data_is_an_error_reply() {
        let mut client = open(transport(100, LoopbackConfig::default())).await;
        assert_eq!(
            client.object_info(ObjectHandle(99)).await,
            Err(PtpError::Response {
                operation: OperationCode::GET_OBJECT_INFO,
                code: ResponseCode::INVALID_OBJECT_HANDLE
            })
        );
        assert!(!client.needs_recovery());
        client.storage_ids().await.unwrap();
        assert_eq!(drains(&client), 0);
    }

    async fn stream_and_check(loopback: LoopbackConfig, len: usize) {
        let transfer = loopback.transfer_size;
        let mut t = transport(len, loopback);
        let bytes = image_bytes(ObjectHandle(1), len);
        let handle = t.camera_mut().add_object("BIG.JPG", bytes.clone());
        let mut client = open(t).await;
        let mut got = Vec::new();
        let mut chunks = 0;
        let mut sink = |c: &[u8]| {
            chunks += 1;
            got.extend_from_slice(c);
        };
        let n = client.get_object_into(handle, &mut sink).await.unwrap();
        assert_eq!(n, len as u64);
        assert!(got == bytes, "content of {len} bytes");
        assert!(chunks >= len / transfer, "{chunks} chunks of {transfer}");
        // The zero-length packet was consumed: the next transaction reads cleanly.
        client.storage_ids().await.unwrap();
        assert_eq!(drains(&client), 0);
    }

    #[tokio::test]
    async fn unbounded_large_object_streams_in_chunks() {
        let loopback = LoopbackConfig {
            transfer_size: 4096,
            unbounded_data: true,
            ..LoopbackConfig::default()
        };
        // Header and payload end exactly on a transfer boundary, then off it.
        stream_and_check(loopback.clone(), 4096 * 700 - 12).await;
        stream_and_check(loopback, 4096 * 700 + 5).await;
    }

    #[tokio::test]
    async fn bounded_object_on_a_transfer_boundary() {
        let loopback = LoopbackConfig {
            transfer_size: 4096,
            ..LoopbackConfig::default()
        };
        stream_and_check(loopback.clone(), 4096 * 64 - 12).await;
        stream_and_check(loopback, 1).await;
    }

    /// The wire calls of the recovery after a request that got no response, on a
    /// transport whose Cancel fails once and, with `fail_reset`, whose class Reset too.
    async fn recovery_calls(fail_reset: bool) -> Vec<WireCall> {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(IDS), Fault::NoResponse, 1);
        t.fail_cancel(1);
        if fail_reset {
            t.fail_reset(1);
        }
        let mut client = open(t).await;
        assert!(client.storage_ids().await.is_err());
        client.transport_mut().clear_calls();
        client.storage_ids().await.unwrap();
        client.transport().calls().to_vec()
    }

    #[tokio::test]
    async fn failed_cancel_falls_back_to_reset() {
        let expected = [
            WireCall::Drain(0),
            WireCall::Cancel(TransactionId(2)),
            WireCall::Reset,
            WireCall::Drain(0),
            WireCall::Command(OP, TransactionId(0)),
            WireCall::Command(IDS, TransactionId(1)),
        ];
        assert_eq!(recovery_calls(false).await, expected);
    }

    #[tokio::test]
    async fn failed_class_reset_falls_back_to_a_port_reset() {
        let expected = [
            WireCall::Drain(0),
            WireCall::Cancel(TransactionId(2)),
            WireCall::Reset,
            WireCall::PortReset,
            WireCall::Drain(0),
            WireCall::Command(OP, TransactionId(0)),
            WireCall::Command(IDS, TransactionId(1)),
        ];
        assert_eq!(recovery_calls(true).await, expected);
    }

    #[tokio::test]
    async fn session_left_open_is_reset_and_reopened() {
        let client = open(transport(100, LoopbackConfig::default())).await;
        let mut t = client.into_transport();
        t.clear_calls();
        let client = open(t).await;
        let expected = [
            WireCall::Command(OP, TransactionId(0)),
            WireCall::Reset,
            WireCall::Drain(0),
            WireCall::Command(OP, TransactionId(0)),
            WireCall::Command(INFO, TransactionId(1)),
        ];
        assert_eq!(client.transport().calls(), expected);
    }

    #[tokio::test]
    async fn open_session_gives_up_after_three_resets() {
        let mut t = transport(100, LoopbackConfig::default());
        t.inject(Some(OP), Fault::Busy, 10);
        let mut client = PtpClient::new(t, config());
        assert_eq!(
            client.connect().await.map(drop),
            Err(PtpError::Response {
                operation: OP,
                code: ResponseCode::DEVICE_BUSY
            })
        );
        let calls = client.transport().calls();
        assert_eq!(
            calls.iter().filter(|c| **c == WireCall::Reset).count(),
            OPEN_SESSION_RESETS
        );
        assert_eq!(client.transport().commands().len(), OPEN_SESSION_RESETS + 1);
        assert!(!client.session_open());
    }

    #[tokio::test]
    async fn dropped_future_is_recovered_before_the_next_transaction() {
        let mut t = transport(100_000, LoopbackConfig::default());
        let handle = t.camera_mut().add_object("X.JPG", vec![7; 100_000]);
        t.inject(Some(GET), Fault::StallData { after: 10_000 }, 1);
        let mut client = open(t).await;
        // The caller gives up before the client's own data timeout.
        let abandoned = tokio::time::timeout(Duration::from_millis(20), client.get_object(handle)).await;
        assert!(abandoned.is_err());
        assert!(client.needs_recovery());
        assert_eq!(client.get_object(handle).await.unwrap(), vec![7; 100_000]);
        assert_eq!(drains(&client), 1);
    }

    /// The Dome backend drives cameras from spawned tasks: the futures must be `Send`.
    #[test]
    fn client_futures_are_send() {
        fn send<F: Future + Send>(_: F) {}
        let mut client = PtpClient::new(transport(1, LoopbackConfig::default()), config());
        send(client.connect());
        send(client.get_object(ObjectHandle(1)));
        send(client.capture());
        send(client.recover());
        send(PtpClient::open(transport(1, LoopbackConfig::default()), config()));
    }

    #[test]
    fn transient_errors() {
        let timeout = PtpError::Timeout {
            operation: GET,
            phase: Phase::DataIn,
        };
        assert!(timeout.is_transient());
        let gone = PtpError::Transport {
            operation: GET,
            phase: Phase::Command,
            source: TransportError::Disconnected,
        };
        assert!(!gone.is_transient());
        let refused = PtpError::Response {
            operation: GET,
            code: ResponseCode::INVALID_OBJECT_HANDLE,
        };
        assert!(!refused.is_transient());
        assert_eq!(
            timeout.to_string(),
            "GetObject (0x1009): timed out in the data-in phase"
        );
    }
}
