//! An in-memory [`PtpTransport`] to a [`CameraResponder`], shaped like a USB PTP device.
//!
//! Everything crosses the "wire" encoded: commands and data-out are encoded by the codec
//! and decoded again on the device side, and replies are queued as encoded bulk-IN
//! transfers, split at `transfer_size` with a zero-length packet when a container ends on a
//! transfer boundary (libgphoto2 `camlibs/ptp2/usb.c`; docs/hardware.md, "PTP over USB").
//! A data phase ends at its announced length, or, for a length of 0xFFFFFFFF, at the first
//! short transfer. Events come from a separate queue, like the interrupt endpoint, after
//! `event_delay`.
//!
//! Faults are queued per operation with [`LoopbackTransport::inject`] and consumed one per
//! matching command. Every call the host makes is logged as a [`WireCall`].

use std::collections::VecDeque;
use std::time::Duration;

use tokio::time::Instant;

use super::codec::{
    Command, ContainerHeader, ContainerKind, DataContainer, DeviceStatus, Event, EventCode, OperationCode,
    Response, ResponseCode, TransactionId, UNBOUNDED_LENGTH,
};
use super::responder::{CameraResponder, Reply};
use super::transport::{DataDirection, DataPhase, Incoming, PtpTransport, TransportError};

/// A misbehaviour of the device, for one command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Answer DeviceBusy without running the operation.
    Busy,
    /// Run the operation and never answer.
    NoResponse,
    /// Stop the data phase after this many payload bytes. The rest, and the response, stay
    /// queued and arrive on the host's next reads: the stale tail of an aborted transfer.
    StallData { after: usize },
    /// Answer with the transaction id shifted by this much.
    ShiftTransaction(u32),
    /// Send the response twice; the second copy is stale for the next transaction.
    DuplicateResponse,
    /// Raise the operation's events but not its CaptureComplete.
    DropCaptureComplete,
    /// Run the operation, and hold its data and response back for this long: a camera
    /// that is slow to confirm.
    Delay(Duration),
}

/// One call the host made, as the device saw it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WireCall {
    Command(OperationCode, TransactionId),
    DataOut(OperationCode, TransactionId, usize),
    /// A drain, with the bytes it discarded.
    Drain(usize),
    Cancel(TransactionId),
    Reset,
    /// A USB port reset (the device re-enumerates as if replugged).
    PortReset,
    Status(ResponseCode),
}

/// How the loopback shapes its transfers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoopbackConfig {
    /// Bytes per bulk-IN transfer (at least 64).
    pub transfer_size: usize,
    /// Announce every data phase with length 0xFFFFFFFF, as for objects over 4 GiB.
    pub unbounded_data: bool,
    /// Delay between a command and the events it raises.
    pub event_delay: Duration,
}

impl Default for LoopbackConfig {
    fn default() -> LoopbackConfig {
        LoopbackConfig {
            transfer_size: 16 * 1024,
            unbounded_data: false,
            event_delay: Duration::from_millis(5),
        }
    }
}

/// A queued bulk-IN item.
enum InItem {
    Transfer(Vec<u8>),
    /// The device stops sending: a read reaching this never completes.
    Hang,
    /// Nothing after this arrives before the instant.
    Until(Instant),
}

/// The data phase the host is reading.
struct DataIn {
    /// The first transfer, header included, not yet handed out.
    first: Option<Vec<u8>>,
    /// Payload bytes still to come; `None` for an unbounded phase.
    remaining: Option<u64>,
    /// A zero-length transfer follows the last one (container ends on a boundary).
    zlp_after: bool,
    done: bool,
}

/// The host end of an in-memory USB-like link to a [`CameraResponder`].
pub struct LoopbackTransport {
    camera: CameraResponder,
    config: LoopbackConfig,
    bulk_in: VecDeque<InItem>,
    data_in: Option<DataIn>,
    events: VecDeque<(Instant, Vec<u8>)>,
    /// A data-out command waiting for its data phase.
    pending: Option<Command>,
    faults: Vec<(Option<OperationCode>, Fault)>,
    cancel_failures: u32,
    reset_failures: u32,
    busy_status_polls: u32,
    calls: Vec<WireCall>,
}

impl LoopbackTransport {
    /// Drops what the device and the link held: the camera's session, queued packets,
    /// the transfer in progress and pending events.
    fn forget_device_state(&mut self) {
        self.camera.reset();
        self.bulk_in.clear();
        self.data_in = None;
        self.pending = None;
        self.events.clear();
        self.busy_status_polls = 0;
    }

    pub fn new(camera: CameraResponder, config: LoopbackConfig) -> LoopbackTransport {
        LoopbackTransport {
            camera,
            config: LoopbackConfig {
                transfer_size: config.transfer_size.max(64),
                ..config
            },
            bulk_in: VecDeque::new(),
            data_in: None,
            events: VecDeque::new(),
            pending: None,
            faults: Vec::new(),
            cancel_failures: 0,
            reset_failures: 0,
            busy_status_polls: 0,
            calls: Vec::new(),
        }
    }

    pub fn camera(&self) -> &CameraResponder {
        &self.camera
    }

    pub fn camera_mut(&mut self) -> &mut CameraResponder {
        &mut self.camera
    }

    /// Queues `count` faults for the next commands of `operation` (`None`: any operation).
    pub fn inject(&mut self, operation: Option<OperationCode>, fault: Fault, count: usize) {
        self.faults.extend(std::iter::repeat_n((operation, fault), count));
    }

    /// Makes the next `count` class Cancel requests fail.
    pub fn fail_cancel(&mut self, count: u32) {
        self.cancel_failures += count;
    }

    /// Makes the next `count` class Device Reset requests fail.
    pub fn fail_reset(&mut self, count: u32) {
        self.reset_failures += count;
    }

    pub fn calls(&self) -> &[WireCall] {
        &self.calls
    }

    pub fn clear_calls(&mut self) {
        self.calls.clear();
    }

    /// The commands the device received, in order.
    pub fn commands(&self) -> Vec<(OperationCode, TransactionId)> {
        self.calls
            .iter()
            .filter_map(|c| match c {
                WireCall::Command(op, tid) => Some((*op, *tid)),
                _ => None,
            })
            .collect()
    }

    fn take_fault(&mut self, operation: OperationCode) -> Option<Fault> {
        let i = self
            .faults
            .iter()
            .position(|(op, _)| op.is_none_or(|op| op == operation))?;
        Some(self.faults.remove(i).1)
    }

    /// Splits `bytes` into transfers, with a trailing zero-length one on a boundary.
    fn queue_transfers(&mut self, bytes: &[u8]) {
        let n = self.config.transfer_size;
        for chunk in bytes.chunks(n) {
            self.bulk_in.push_back(InItem::Transfer(chunk.to_vec()));
        }
        if bytes.len() % n == 0 {
            self.bulk_in.push_back(InItem::Transfer(Vec::new()));
        }
    }

    fn queue_data(&mut self, command: &Command, payload: &[u8], stall_after: Option<usize>) {
        let mut bytes = if self.config.unbounded_data {
            let header = ContainerHeader {
                length: UNBOUNDED_LENGTH,
                kind: ContainerKind::Data,
                code: command.code.0,
                transaction: command.transaction,
            };
            header.encode().to_vec()
        } else {
            super::codec::encode_data_header(command.code, command.transaction, payload.len() as u64).to_vec()
        };
        bytes.extend_from_slice(payload);
        match stall_after {
            None => self.queue_transfers(&bytes),
            Some(after) => {
                let cut = (ContainerHeader::LEN + after).min(bytes.len());
                let n = self.config.transfer_size;
                for chunk in bytes[..cut].chunks(n) {
                    self.bulk_in.push_back(InItem::Transfer(chunk.to_vec()));
                }
                self.bulk_in.push_back(InItem::Hang);
                for chunk in bytes[cut..].chunks(n) {
                    self.bulk_in.push_back(InItem::Transfer(chunk.to_vec()));
                }
            }
        }
    }

    /// The device side of one command.
    fn process(&mut self, command: Command, data: Option<&[u8]>) {
        let fault = self.take_fault(command.code);
        if fault == Some(Fault::Busy) {
            let busy = Response {
                code: ResponseCode::DEVICE_BUSY,
                transaction: command.transaction,
                params: Default::default(),
            };
            self.queue_transfers(&busy.encode());
            return;
        }
        let Reply {
            data: reply_data,
            mut response,
            events,
        } = self.camera.handle(&command, data);
        if let Some(Fault::Delay(delay)) = fault {
            self.bulk_in.push_back(InItem::Until(Instant::now() + delay));
        }
        if fault == Some(Fault::NoResponse) {
            self.bulk_in.push_back(InItem::Hang);
            return;
        }
        if let Some(payload) = reply_data {
            let stall = match fault {
                Some(Fault::StallData { after }) => Some(after),
                _ => None,
            };
            self.queue_data(&command, &payload, stall);
        }
        if let Some(Fault::ShiftTransaction(by)) = fault {
            response.transaction = TransactionId(response.transaction.0.wrapping_add(by));
        }
        let encoded = response.encode();
        self.queue_transfers(&encoded);
        if fault == Some(Fault::DuplicateResponse) {
            self.queue_transfers(&encoded);
        }
        let at = Instant::now() + self.config.event_delay;
        for e in events {
            if fault == Some(Fault::DropCaptureComplete) && e.code == EventCode::CAPTURE_COMPLETE {
                continue;
            }
            if let Ok(bytes) = e.encode() {
                self.events.push_back((at, bytes));
            }
        }
    }

    /// The next bulk-IN transfer; never completes if there is none, or at a [`InItem::Hang`].
    async fn next_transfer(&mut self) -> Vec<u8> {
        while let Some(&InItem::Until(at)) = self.bulk_in.front() {
            // Popped only once reached: a read given up on meanwhile leaves the wait queued.
            tokio::time::sleep_until(at).await;
            self.bulk_in.pop_front();
        }
        match self.bulk_in.pop_front() {
            Some(InItem::Transfer(t)) => t,
            Some(InItem::Hang | InItem::Until(_)) | None => std::future::pending().await,
        }
    }
}

impl PtpTransport for LoopbackTransport {
    async fn send_command(
        &mut self,
        command: &Command,
        direction: DataDirection,
        _limit: Duration,
    ) -> Result<(), TransportError> {
        let command = Command::decode(&command.encode())?;
        self.calls
            .push(WireCall::Command(command.code, command.transaction));
        if direction == DataDirection::Out {
            self.pending = Some(command);
        } else {
            self.pending = None;
            self.process(command, None);
        }
        Ok(())
    }

    async fn send_data(
        &mut self,
        code: OperationCode,
        transaction: TransactionId,
        payload: &[u8],
        _limit: Duration,
    ) -> Result<(), TransportError> {
        let container = DataContainer {
            code,
            transaction,
            payload: payload.to_vec(),
        };
        let container = DataContainer::decode(&container.encode())?;
        self.calls.push(WireCall::DataOut(
            container.code,
            container.transaction,
            container.payload.len(),
        ));
        match self.pending.take() {
            Some(command)
                if command.transaction == container.transaction && command.code == container.code =>
            {
                self.process(command, Some(&container.payload));
                Ok(())
            }
            _ => Err(TransportError::Protocol(
                "data phase without its command".to_string(),
            )),
        }
    }

    async fn receive(&mut self, _limit: Duration) -> Result<Incoming, TransportError> {
        // A host that abandoned a data phase reads on from wherever the pipe is.
        self.data_in = None;
        let transfer = self.next_transfer().await;
        let header = ContainerHeader::decode(&transfer)?;
        match header.kind {
            ContainerKind::Data => {
                let payload_len = header.payload_len();
                self.data_in = Some(DataIn {
                    first: Some(transfer),
                    remaining: payload_len,
                    zlp_after: payload_len.is_some()
                        && header.length as usize % self.config.transfer_size == 0,
                    done: false,
                });
                Ok(Incoming::Data(DataPhase {
                    code: OperationCode(header.code),
                    transaction: header.transaction,
                    payload_len,
                }))
            }
            ContainerKind::Response => Ok(Incoming::Response(Response::decode(&transfer)?)),
            kind => Err(TransportError::Protocol(format!("{kind} container on bulk IN"))),
        }
    }

    async fn receive_data(&mut self, _limit: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        loop {
            let Some(mut state) = self.data_in.take() else {
                return Err(TransportError::Protocol("no data phase in progress".to_string()));
            };
            if state.done {
                return Ok(None);
            }
            let (transfer_len, payload) = match state.first.take() {
                Some(first) => (first.len(), first[ContainerHeader::LEN..].to_vec()),
                // If this read never completes, the phase is lost with `state`, as a host
                // that gave up on it would lose it.
                None => {
                    let t = self.next_transfer().await;
                    (t.len(), t)
                }
            };
            match state.remaining {
                Some(remaining) => {
                    let n = payload.len() as u64;
                    if n > remaining {
                        return Err(TransportError::Protocol(
                            "data phase longer than announced".to_string(),
                        ));
                    }
                    state.remaining = Some(remaining - n);
                    if remaining == n {
                        state.done = true;
                        if state.zlp_after
                            && matches!(self.bulk_in.front(), Some(InItem::Transfer(t)) if t.is_empty())
                        {
                            self.bulk_in.pop_front();
                        }
                    }
                }
                None => state.done = transfer_len < self.config.transfer_size,
            }
            self.data_in = Some(state);
            if !payload.is_empty() {
                return Ok(Some(payload));
            }
        }
    }

    async fn receive_event(&mut self, _limit: Duration) -> Result<Event, TransportError> {
        let Some(&(at, _)) = self.events.front() else {
            return std::future::pending().await;
        };
        tokio::time::sleep_until(at).await;
        match self.events.pop_front() {
            Some((_, bytes)) => Ok(Event::decode(&bytes)?),
            None => std::future::pending().await,
        }
    }

    async fn drain(&mut self, _limit: Duration) -> Result<usize, TransportError> {
        let bytes = self
            .bulk_in
            .drain(..)
            .map(|item| match item {
                InItem::Transfer(t) => t.len(),
                InItem::Hang | InItem::Until(_) => 0,
            })
            .sum();
        self.data_in = None;
        self.calls.push(WireCall::Drain(bytes));
        Ok(bytes)
    }

    async fn cancel(&mut self, transaction: TransactionId, _limit: Duration) -> Result<(), TransportError> {
        self.calls.push(WireCall::Cancel(transaction));
        if self.cancel_failures > 0 {
            self.cancel_failures -= 1;
            return Err(TransportError::Stalled);
        }
        self.camera.cancel(transaction);
        self.bulk_in.clear();
        self.data_in = None;
        self.pending = None;
        self.busy_status_polls = 1;
        Ok(())
    }

    async fn reset(&mut self, _limit: Duration) -> Result<(), TransportError> {
        self.calls.push(WireCall::Reset);
        if self.reset_failures > 0 {
            self.reset_failures -= 1;
            return Err(TransportError::Stalled);
        }
        self.forget_device_state();
        Ok(())
    }

    /// A port reset: everything the device held is gone, as after replugging it.
    async fn port_reset(&mut self, _limit: Duration) -> Result<(), TransportError> {
        self.calls.push(WireCall::PortReset);
        self.forget_device_state();
        self.cancel_failures = 0;
        self.reset_failures = 0;
        Ok(())
    }

    async fn status(&mut self, _limit: Duration) -> Result<DeviceStatus, TransportError> {
        let code = if self.busy_status_polls > 0 {
            self.busy_status_polls -= 1;
            ResponseCode::DEVICE_BUSY
        } else {
            ResponseCode::OK
        };
        self.calls.push(WireCall::Status(code));
        let status = DeviceStatus {
            code,
            params: Vec::new(),
        };
        Ok(DeviceStatus::decode(&status.encode()?)?)
    }
}
