//! PTP over USB (the still-image class, ISO 15740 annex D) through libusb, via `rusb`.
//!
//! A camera is an interface of class 6 / subclass 1 / protocol 1 with a bulk-IN, a
//! bulk-OUT and an interrupt-IN endpoint, all found from the descriptors, never
//! hard-coded (docs/hardware.md, "PTP over USB"; libgphoto2 `camlibs/ptp2/usb.c`). Opening
//! it detaches a kernel driver that holds the interface and claims it. Containers go whole
//! over the bulk pipes:
//!
//! - OUT: a container that fills its last packet exactly is followed by a zero-length
//!   packet ([`out_needs_zlp`]; libgphoto2 `ptp_usb_senddata`).
//! - IN: a data phase ends at its announced length, or, for a length of 0xFFFFFFFF, at the
//!   first short packet ([`InPhase`]). Reads ask for whole packets and never beyond the
//!   announced end, so they cannot run into the next container; the zero-length packet a
//!   device sends after a container that ends on a packet boundary is skipped when the next
//!   phase starts (libgphoto2 `ptp_usb_getpacket`).
//! - Events come from the interrupt endpoint, one packet per read, reassembled by their
//!   length field ([`take_event`]).
//! - Class requests to the interface: 0x64 Cancel, 0x66 Device Reset, 0x67 Get Device
//!   Status.
//! - A stalled endpoint is cleared (CLEAR_FEATURE ENDPOINT_HALT) and the transfer retried
//!   once (libgphoto2 `ptp_usb_getdata`).
//!
//! libusb calls block: each runs on tokio's blocking pool. A read abandoned by its caller
//! keeps running there; its transfer is not lost but handed to the next read, so the
//! bulk-IN stream stays in order.
//!
//! # What is tested
//!
//! Without hardware only the pure parts are: packet boundaries and zero-length packets
//! ([`out_needs_zlp`], [`out_writes`], [`InPhase`]), event reassembly ([`take_event`]) and
//! interface selection ([`find_ptp_interface`]). [`UsbTransport`], [`list_cameras`] and
//! [`UsbTransport::open`] compile but have not run against a camera.

use std::ops::Range;
use std::sync::Arc;
use std::time::Duration;

use rusb::{DeviceHandle, Direction, GlobalContext, Recipient, RequestType, TransferType};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tracing::{debug, info, warn};

use super::codec::{
    CancelRequest, CodecError, Command, ContainerHeader, ContainerKind, DeviceStatus, Event, OperationCode,
    Response, TransactionId, UNBOUNDED_LENGTH, encode_data_header,
};
use super::transport::{DataDirection, DataPhase, Incoming, PtpTransport, TransportError};
use super::usb_bus::BusWatch;

/// The still-image interface (ISO 15740 annex D; libgphoto2 ptp.h `USB_CLASS_PTP`).
pub const PTP_CLASS: (u8, u8, u8) = (6, 1, 1);
/// Class request Cancel (libgphoto2 usb.c `ptp_usb_control_cancel_request`).
pub const REQUEST_CANCEL: u8 = 0x64;
/// Class request Device Reset.
pub const REQUEST_DEVICE_RESET: u8 = 0x66;
/// Class request Get Device Status.
pub const REQUEST_GET_DEVICE_STATUS: u8 = 0x67;

// ---------------------------------------------------------------------------------------
// Pure packetisation
// ---------------------------------------------------------------------------------------

/// Whether a bulk-OUT container of `len` bytes must be followed by a zero-length packet:
/// it ends exactly on a packet boundary, so nothing else would tell the device it ended.
pub fn out_needs_zlp(len: usize, max_packet: usize) -> bool {
    max_packet > 0 && len > 0 && len % max_packet == 0
}

/// The writes that send a container of `len` bytes: ranges of at most `chunk` bytes
/// (rounded down to whole packets), then an empty range for the zero-length packet if one
/// is needed.
pub fn out_writes(len: usize, chunk: usize, max_packet: usize) -> Vec<Range<usize>> {
    let max_packet = max_packet.max(1);
    let chunk = (chunk - chunk % max_packet).max(max_packet);
    let mut writes: Vec<Range<usize>> = (0..len)
        .step_by(chunk)
        .map(|start| start..(start + chunk).min(len))
        .collect();
    if out_needs_zlp(len, max_packet) {
        writes.push(len..len);
    }
    writes
}

/// A data phase read over a bulk-IN endpoint that ended badly.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum InFramingError {
    #[error("data container announced {announced} bytes, {received} arrived")]
    Overrun { announced: u64, received: u64 },
    #[error("a short packet ended the data container after {received} of {announced} bytes")]
    ShortPacket { announced: u64, received: u64 },
}

/// What a completed transfer means for its data phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InStep {
    /// More transfers follow.
    More,
    /// The container is complete. `zlp_follows`: it ended on a packet boundary, so the
    /// device sends a zero-length packet next.
    Done { zlp_follows: bool },
}

/// The framing of one bulk-IN data container: how much to ask for, and when it ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InPhase {
    /// The container length, header included; `None` for 0xFFFFFFFF.
    length: Option<u64>,
    /// Container bytes received so far, header included.
    received: u64,
    max_packet: usize,
    done: bool,
}

impl InPhase {
    /// A phase whose header carries `length_field`.
    pub fn new(length_field: u32, max_packet: usize) -> InPhase {
        InPhase {
            length: (length_field != UNBOUNDED_LENGTH).then_some(u64::from(length_field)),
            received: 0,
            max_packet: max_packet.max(1),
            done: false,
        }
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Container bytes received so far.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Bytes to ask for next: whole packets, at most `chunk`, and for a bounded container
    /// no further than its end (the last, short packet included).
    pub fn next_request(&self, chunk: usize) -> usize {
        let mp = self.max_packet;
        let chunk = (chunk - chunk % mp).max(mp);
        match self.length {
            None => chunk,
            Some(length) => {
                let left = length.saturating_sub(self.received);
                let whole = left.div_ceil(mp as u64) * mp as u64;
                usize::try_from(whole).map_or(chunk, |w| w.min(chunk))
            }
        }
    }

    /// Accounts a completed transfer of `got` bytes that asked for `requested`.
    pub fn on_transfer(&mut self, got: usize, requested: usize) -> Result<InStep, InFramingError> {
        self.received += got as u64;
        let short = got < requested || got % self.max_packet != 0;
        let step = match self.length {
            Some(length) if self.received > length => {
                return Err(InFramingError::Overrun {
                    announced: length,
                    received: self.received,
                });
            }
            Some(length) if self.received == length => InStep::Done {
                zlp_follows: length % self.max_packet as u64 == 0,
            },
            Some(length) if short => {
                return Err(InFramingError::ShortPacket {
                    announced: length,
                    received: self.received,
                });
            }
            Some(_) => InStep::More,
            None if short => InStep::Done { zlp_follows: false },
            None => InStep::More,
        };
        self.done = matches!(step, InStep::Done { .. });
        Ok(step)
    }
}

/// Takes one whole event container off the front of `buf`, once its length has arrived.
pub fn take_event(buf: &mut Vec<u8>) -> Option<Result<Event, CodecError>> {
    let length = u32::from_le_bytes(buf.get(..4)?.try_into().ok()?) as usize;
    // A length that cannot be a container: hand all of it to the decoder to report.
    let take = if length < ContainerHeader::LEN {
        buf.len()
    } else {
        length
    };
    if buf.len() < take {
        return None;
    }
    let container: Vec<u8> = buf.drain(..take).collect();
    Some(Event::decode(&container))
}

// ---------------------------------------------------------------------------------------
// Descriptors
// ---------------------------------------------------------------------------------------

/// An endpoint, as the descriptors give it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EndpointInfo {
    pub address: u8,
    pub direction: EndpointDirection,
    pub kind: EndpointKind,
    /// wMaxPacketSize, without the high-bandwidth multiplier bits.
    pub max_packet: u16,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EndpointDirection {
    In,
    Out,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EndpointKind {
    Control,
    Isochronous,
    Bulk,
    Interrupt,
}

/// One alternate setting of an interface, as the descriptors give it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InterfaceInfo {
    pub number: u8,
    pub alt_setting: u8,
    pub class: (u8, u8, u8),
    pub endpoints: Vec<EndpointInfo>,
}

/// The still-image interface of a device and its three endpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PtpInterface {
    pub number: u8,
    pub alt_setting: u8,
    pub bulk_in: EndpointInfo,
    pub bulk_out: EndpointInfo,
    pub interrupt_in: EndpointInfo,
}

/// The first interface of class 6/1/1 that has a bulk-IN, a bulk-OUT and an interrupt-IN
/// endpoint.
pub fn find_ptp_interface(interfaces: &[InterfaceInfo]) -> Option<PtpInterface> {
    interfaces.iter().filter(|i| i.class == PTP_CLASS).find_map(|i| {
        let find = |direction, kind| {
            i.endpoints
                .iter()
                .find(|e| e.direction == direction && e.kind == kind && e.max_packet > 0)
                .copied()
        };
        Some(PtpInterface {
            number: i.number,
            alt_setting: i.alt_setting,
            bulk_in: find(EndpointDirection::In, EndpointKind::Bulk)?,
            bulk_out: find(EndpointDirection::Out, EndpointKind::Bulk)?,
            interrupt_in: find(EndpointDirection::In, EndpointKind::Interrupt)?,
        })
    })
}

fn interfaces_of(device: &rusb::Device<GlobalContext>) -> Result<Vec<InterfaceInfo>, rusb::Error> {
    let config = device.active_config_descriptor()?;
    let mut out = Vec::new();
    for interface in config.interfaces() {
        for d in interface.descriptors() {
            let endpoints = d
                .endpoint_descriptors()
                .map(|e| EndpointInfo {
                    address: e.address(),
                    direction: match e.direction() {
                        Direction::In => EndpointDirection::In,
                        Direction::Out => EndpointDirection::Out,
                    },
                    kind: match e.transfer_type() {
                        TransferType::Control => EndpointKind::Control,
                        TransferType::Isochronous => EndpointKind::Isochronous,
                        TransferType::Bulk => EndpointKind::Bulk,
                        TransferType::Interrupt => EndpointKind::Interrupt,
                    },
                    max_packet: e.max_packet_size() & 0x07FF,
                })
                .collect();
            out.push(InterfaceInfo {
                number: d.interface_number(),
                alt_setting: d.setting_number(),
                class: (d.class_code(), d.sub_class_code(), d.protocol_code()),
                endpoints,
            });
        }
    }
    Ok(out)
}

/// A PTP camera found on the bus.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UsbCamera {
    pub bus: u8,
    pub address: u8,
    /// The port path, for messages only: cameras are identified by serial.
    pub port_path: Vec<u8>,
    pub vendor_id: u16,
    pub product_id: u16,
    /// iSerialNumber; `None` when the device has none or could not be opened to read it.
    pub serial: Option<String>,
    pub interface: PtpInterface,
}

fn usb_error(e: rusb::Error) -> TransportError {
    match e {
        rusb::Error::Timeout => TransportError::Timeout,
        rusb::Error::NoDevice => TransportError::Disconnected,
        rusb::Error::Pipe => TransportError::Stalled,
        e => TransportError::Io(e.to_string()),
    }
}

/// Every still-image camera on the bus. Blocking: call it from a blocking thread.
pub fn list_cameras() -> Result<Vec<UsbCamera>, TransportError> {
    let mut cameras = Vec::new();
    for device in rusb::devices().map_err(usb_error)?.iter() {
        let Ok(interfaces) = interfaces_of(&device) else {
            continue;
        };
        let Some(interface) = find_ptp_interface(&interfaces) else {
            continue;
        };
        let Ok(descriptor) = device.device_descriptor() else {
            continue;
        };
        let serial = device
            .open()
            .ok()
            .and_then(|h| h.read_serial_number_string_ascii(&descriptor).ok());
        cameras.push(UsbCamera {
            bus: device.bus_number(),
            address: device.address(),
            port_path: device.port_numbers().unwrap_or_default(),
            vendor_id: descriptor.vendor_id(),
            product_id: descriptor.product_id(),
            serial,
            interface,
        });
    }
    Ok(cameras)
}

// ---------------------------------------------------------------------------------------
// The transport
// ---------------------------------------------------------------------------------------

/// How a [`UsbTransport`] sizes its transfers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UsbConfig {
    /// The largest bulk transfer, in bytes (rounded down to whole packets).
    pub chunk: usize,
    /// How long bulk IN must stay silent for a drain to end.
    pub drain_quiet: Duration,
}

impl Default for UsbConfig {
    fn default() -> UsbConfig {
        UsbConfig {
            chunk: 1 << 20,
            drain_quiet: Duration::from_millis(50),
        }
    }
}

/// A transfer in flight on the blocking pool.
struct PendingRead {
    requested: usize,
    task: JoinHandle<Result<Vec<u8>, rusb::Error>>,
}

/// A data phase being read: its framing, and the payload of its first transfer.
struct DataIn {
    framing: InPhase,
    first: Option<Vec<u8>>,
}

/// A PTP camera over USB, as a [`PtpTransport`]. Untested against hardware.
pub struct UsbTransport {
    handle: Arc<DeviceHandle<GlobalContext>>,
    interface: PtpInterface,
    config: UsbConfig,
    /// Where the device was opened, and its serial: what a reattach looks for.
    at: (u8, u8),
    serial: Option<String>,
    /// The bus watch that finds the device again after it re-enumerated.
    watch: Option<Arc<BusWatch>>,
    bulk_in: Option<PendingRead>,
    interrupt_in: Option<PendingRead>,
    data_in: Option<DataIn>,
    events: Vec<u8>,
}

/// One transfer, with CLEAR_FEATURE(ENDPOINT_HALT) and one retry on a stall.
fn with_stall_retry<R>(
    handle: &DeviceHandle<GlobalContext>,
    endpoint: u8,
    mut transfer: impl FnMut() -> Result<R, rusb::Error>,
) -> Result<R, rusb::Error> {
    match transfer() {
        Err(rusb::Error::Pipe) => {
            debug!(endpoint, "endpoint stalled: clearing the halt and retrying once");
            handle.clear_halt(endpoint)?;
            transfer()
        }
        other => other,
    }
}

fn limit_ms(limit: Duration) -> Duration {
    // libusb reads a timeout of 0 as "forever".
    limit.max(Duration::from_millis(1))
}

async fn within<R>(
    limit: Duration,
    f: impl Future<Output = Result<R, TransportError>>,
) -> Result<R, TransportError> {
    tokio::time::timeout(limit, f)
        .await
        .unwrap_or(Err(TransportError::Timeout))
}

impl UsbTransport {
    /// Opens `camera`: detaches a kernel driver from its interface, claims it and selects
    /// its alternate setting. Blocking.
    pub fn open(camera: &UsbCamera, config: UsbConfig) -> Result<UsbTransport, TransportError> {
        let device = rusb::devices()
            .map_err(usb_error)?
            .iter()
            .find(|d| d.bus_number() == camera.bus && d.address() == camera.address)
            .ok_or(TransportError::Disconnected)?;
        let handle = device.open().map_err(usb_error)?;
        let number = camera.interface.number;
        // Reattaches the kernel driver on release where libusb supports it.
        if handle.set_auto_detach_kernel_driver(true).is_err()
            && handle.kernel_driver_active(number) == Ok(true)
        {
            handle.detach_kernel_driver(number).map_err(usb_error)?;
        }
        handle.claim_interface(number).map_err(usb_error)?;
        if camera.interface.alt_setting != 0 {
            handle
                .set_alternate_setting(number, camera.interface.alt_setting)
                .map_err(usb_error)?;
        }
        Ok(UsbTransport {
            handle: Arc::new(handle),
            interface: camera.interface,
            config,
            at: (camera.bus, camera.address),
            serial: camera.serial.clone(),
            watch: None,
            bulk_in: None,
            interrupt_in: None,
            data_in: None,
            events: Vec::new(),
        })
    }

    /// Opens `camera`, and follows it by serial through `watch` when it re-enumerates (a
    /// port reset, a replug). Blocking.
    pub fn open_watched(
        camera: &UsbCamera,
        config: UsbConfig,
        watch: Arc<BusWatch>,
    ) -> Result<UsbTransport, TransportError> {
        let mut t = UsbTransport::open(camera, config)?;
        t.watch = Some(watch);
        Ok(t)
    }

    /// Finds the device again by serial after it left the bus, and opens it afresh; the
    /// old handle is released. Without a serial or a watch the device is lost.
    async fn reattach(&mut self, limit: Duration) -> Result<(), TransportError> {
        let (Some(serial), Some(watch)) = (self.serial.clone(), self.watch.clone()) else {
            return Err(TransportError::Disconnected);
        };
        let camera = watch
            .wait_for(&serial, Some(self.at), limit)
            .await
            .ok_or(TransportError::Disconnected)?;
        info!(
            serial,
            from = ?self.at,
            to = ?(camera.bus, camera.address),
            "USB camera re-enumerated: reopening it"
        );
        let config = self.config.clone();
        let fresh = tokio::task::spawn_blocking(move || UsbTransport::open_watched(&camera, config, watch))
            .await
            .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))??;
        *self = fresh;
        Ok(())
    }

    /// Opens the camera whose iSerialNumber is `serial`. Blocking.
    pub fn open_by_serial(serial: &str, config: UsbConfig) -> Result<UsbTransport, TransportError> {
        let camera = list_cameras()?
            .into_iter()
            .find(|c| c.serial.as_deref() == Some(serial))
            .ok_or(TransportError::Disconnected)?;
        UsbTransport::open(&camera, config)
    }

    pub fn interface(&self) -> &PtpInterface {
        &self.interface
    }

    fn bulk_max_packet(&self) -> usize {
        usize::from(self.interface.bulk_in.max_packet)
    }

    /// Writes a whole container to bulk OUT, with its zero-length packet if needed.
    async fn write_container(&mut self, bytes: Vec<u8>, limit: Duration) -> Result<(), TransportError> {
        let handle = Arc::clone(&self.handle);
        let endpoint = self.interface.bulk_out.address;
        let max_packet = usize::from(self.interface.bulk_out.max_packet);
        let chunk = self.config.chunk;
        let timeout = limit_ms(limit);
        let task = tokio::task::spawn_blocking(move || {
            for range in out_writes(bytes.len(), chunk, max_packet) {
                let part = &bytes[range];
                let written =
                    with_stall_retry(&handle, endpoint, || handle.write_bulk(endpoint, part, timeout))?;
                if written != part.len() {
                    return Err(rusb::Error::Io);
                }
            }
            Ok(())
        });
        within(limit, async {
            task.await
                .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?
                .map_err(usb_error)
        })
        .await
    }

    /// The next bulk-IN transfer, asking for `requested` bytes; a transfer an abandoned
    /// call started is returned first. Cancel-safe.
    async fn read_bulk(
        &mut self,
        requested: usize,
        timeout: Duration,
    ) -> Result<(Vec<u8>, usize), TransportError> {
        if self.bulk_in.is_none() {
            let handle = Arc::clone(&self.handle);
            let endpoint = self.interface.bulk_in.address;
            let timeout = limit_ms(timeout);
            let task = tokio::task::spawn_blocking(move || {
                let mut buf = vec![0u8; requested];
                let n = with_stall_retry(&handle, endpoint, || {
                    handle.read_bulk(endpoint, &mut buf, timeout)
                })?;
                buf.truncate(n);
                Ok(buf)
            });
            self.bulk_in = Some(PendingRead { requested, task });
        }
        let Some(pending) = self.bulk_in.as_mut() else {
            return Err(TransportError::Io("no bulk-IN read in flight".into()));
        };
        let result = (&mut pending.task).await;
        let requested = pending.requested;
        self.bulk_in = None;
        let data = result
            .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?
            .map_err(usb_error)?;
        Ok((data, requested))
    }

    /// The next interrupt-IN packet. Cancel-safe, like [`read_bulk`](Self::read_bulk).
    async fn read_interrupt(&mut self, timeout: Duration) -> Result<Vec<u8>, TransportError> {
        if self.interrupt_in.is_none() {
            let handle = Arc::clone(&self.handle);
            let endpoint = self.interface.interrupt_in.address;
            let requested = usize::from(self.interface.interrupt_in.max_packet).max(1);
            let timeout = limit_ms(timeout);
            let task = tokio::task::spawn_blocking(move || {
                let mut buf = vec![0u8; requested];
                let n = with_stall_retry(&handle, endpoint, || {
                    handle.read_interrupt(endpoint, &mut buf, timeout)
                })?;
                buf.truncate(n);
                Ok(buf)
            });
            self.interrupt_in = Some(PendingRead { requested, task });
        }
        let Some(pending) = self.interrupt_in.as_mut() else {
            return Err(TransportError::Io("no interrupt-IN read in flight".into()));
        };
        let result = (&mut pending.task).await;
        self.interrupt_in = None;
        result
            .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?
            .map_err(usb_error)
    }

    async fn control_out(&self, request: u8, data: Vec<u8>, limit: Duration) -> Result<(), TransportError> {
        let handle = Arc::clone(&self.handle);
        let index = u16::from(self.interface.number);
        let timeout = limit_ms(limit);
        let task = tokio::task::spawn_blocking(move || {
            let kind = rusb::request_type(Direction::Out, RequestType::Class, Recipient::Interface);
            handle.write_control(kind, request, 0, index, &data, timeout)
        });
        within(limit, async {
            task.await
                .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?
                .map(drop)
                .map_err(usb_error)
        })
        .await
    }

    async fn receive_inner(&mut self, limit: Duration) -> Result<Incoming, TransportError> {
        // A phase the host abandoned is left to the drain.
        self.data_in = None;
        let max_packet = self.bulk_max_packet();
        let first_request = max_packet.max(ContainerHeader::LEN);
        let (mut transfer, mut requested) = self.read_bulk(first_request, limit).await?;
        if transfer.is_empty() {
            // The zero-length packet after the previous container (libgphoto2 usb.c).
            (transfer, requested) = self.read_bulk(first_request, limit).await?;
        }
        let header = ContainerHeader::decode(&transfer)?;
        match header.kind {
            ContainerKind::Data => {
                let mut framing = InPhase::new(header.length, max_packet);
                framing
                    .on_transfer(transfer.len(), requested)
                    .map_err(|e| TransportError::Protocol(e.to_string()))?;
                let payload_len = header.payload_len();
                self.data_in = Some(DataIn {
                    framing,
                    first: Some(transfer.split_off(ContainerHeader::LEN)),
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

    async fn receive_data_inner(&mut self, limit: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        loop {
            let Some(phase) = self.data_in.as_mut() else {
                return Err(TransportError::Protocol("no data phase in progress".into()));
            };
            if let Some(first) = phase.first.take() {
                if !first.is_empty() {
                    return Ok(Some(first));
                }
            }
            if phase.framing.is_done() {
                return Ok(None);
            }
            let requested = phase.framing.next_request(self.config.chunk);
            let (transfer, requested) = self.read_bulk(requested, limit).await?;
            let Some(phase) = self.data_in.as_mut() else {
                return Err(TransportError::Protocol("data phase lost".into()));
            };
            phase
                .framing
                .on_transfer(transfer.len(), requested)
                .map_err(|e| TransportError::Protocol(e.to_string()))?;
            if !transfer.is_empty() {
                return Ok(Some(transfer));
            }
        }
    }

    async fn receive_event_inner(&mut self, limit: Duration) -> Result<Event, TransportError> {
        loop {
            if let Some(event) = take_event(&mut self.events) {
                return Ok(event?);
            }
            let packet = self.read_interrupt(limit).await?;
            self.events.extend_from_slice(&packet);
        }
    }

    async fn drain_inner(&mut self, limit: Duration) -> Result<usize, TransportError> {
        self.data_in = None;
        let deadline = Instant::now() + limit;
        let chunk = self.config.chunk;
        let mut discarded = 0;
        loop {
            let quiet = self
                .config
                .drain_quiet
                .min(deadline.saturating_duration_since(Instant::now()));
            if quiet.is_zero() {
                return Ok(discarded);
            }
            let chunk = (chunk - chunk % self.bulk_max_packet().max(1)).max(self.bulk_max_packet());
            match self.read_bulk(chunk, quiet).await {
                Ok((transfer, _)) => discarded += transfer.len(),
                Err(TransportError::Timeout) => return Ok(discarded),
                Err(e) => return Err(e),
            }
        }
    }
}

impl Drop for UsbTransport {
    fn drop(&mut self) {
        if let Err(e) = self.handle.release_interface(self.interface.number) {
            warn!(error = %e, "could not release the PTP interface");
        }
    }
}

impl PtpTransport for UsbTransport {
    async fn send_command(
        &mut self,
        command: &Command,
        _direction: DataDirection,
        limit: Duration,
    ) -> Result<(), TransportError> {
        self.write_container(command.encode(), limit).await
    }

    async fn send_data(
        &mut self,
        code: OperationCode,
        transaction: TransactionId,
        payload: &[u8],
        limit: Duration,
    ) -> Result<(), TransportError> {
        let mut bytes = encode_data_header(code, transaction, payload.len() as u64).to_vec();
        bytes.extend_from_slice(payload);
        self.write_container(bytes, limit).await
    }

    async fn receive(&mut self, limit: Duration) -> Result<Incoming, TransportError> {
        within(limit, self.receive_inner(limit)).await
    }

    async fn receive_data(&mut self, limit: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        within(limit, self.receive_data_inner(limit)).await
    }

    async fn receive_event(&mut self, limit: Duration) -> Result<Event, TransportError> {
        within(limit, self.receive_event_inner(limit)).await
    }

    async fn drain(&mut self, limit: Duration) -> Result<usize, TransportError> {
        within(limit, self.drain_inner(limit)).await
    }

    async fn cancel(&mut self, transaction: TransactionId, limit: Duration) -> Result<(), TransportError> {
        let data = CancelRequest { transaction }.encode().to_vec();
        self.control_out(REQUEST_CANCEL, data, limit).await
    }

    /// Class Device Reset; a device that is gone from its address is looked for again by
    /// serial (it re-enumerated), and reopened.
    async fn reset(&mut self, limit: Duration) -> Result<(), TransportError> {
        self.data_in = None;
        self.events.clear();
        match self.control_out(REQUEST_DEVICE_RESET, Vec::new(), limit).await {
            Err(TransportError::Disconnected) => self.reattach(limit).await,
            other => other,
        }
    }

    /// `libusb_reset_device`. A device that re-enumerates at a new address on the reset
    /// (libusb answers NOT_FOUND) is found again by serial and reopened.
    async fn port_reset(&mut self, limit: Duration) -> Result<(), TransportError> {
        // Reads in flight on the old state are abandoned; they end with the reset.
        self.bulk_in = None;
        self.interrupt_in = None;
        self.data_in = None;
        self.events.clear();
        let handle = Arc::clone(&self.handle);
        let reset = tokio::task::spawn_blocking(move || handle.reset())
            .await
            .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?;
        match reset {
            Ok(()) => Ok(()),
            Err(rusb::Error::NotFound | rusb::Error::NoDevice) => self.reattach(limit).await,
            Err(e) => Err(usb_error(e)),
        }
    }

    async fn status(&mut self, limit: Duration) -> Result<DeviceStatus, TransportError> {
        let handle = Arc::clone(&self.handle);
        let index = u16::from(self.interface.number);
        let timeout = limit_ms(limit);
        let task = tokio::task::spawn_blocking(move || {
            let kind = rusb::request_type(Direction::In, RequestType::Class, Recipient::Interface);
            let mut buf = vec![0u8; 64];
            let n = handle.read_control(kind, REQUEST_GET_DEVICE_STATUS, 0, index, &mut buf, timeout)?;
            buf.truncate(n);
            Ok(buf)
        });
        let bytes = within(limit, async {
            task.await
                .map_err(|e| TransportError::Io(format!("USB task failed: {e}")))?
                .map_err(usb_error)
        })
        .await?;
        Ok(DeviceStatus::decode(&bytes)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dome::ptp::codec::{EventCode, Params};

    #[test]
    fn zero_length_packet_only_on_a_packet_boundary() {
        assert!(out_needs_zlp(512, 512));
        assert!(out_needs_zlp(1024, 512));
        assert!(!out_needs_zlp(513, 512));
        assert!(!out_needs_zlp(12, 512));
        assert!(out_needs_zlp(2048, 1024), "SuperSpeed");
        assert!(!out_needs_zlp(0, 512), "no container is empty");
    }

    #[test]
    fn out_writes_split_at_whole_packets_and_end_with_the_zlp() {
        let one = out_writes(16, 1 << 20, 512);
        assert_eq!((one.len(), &one[0]), (1, &(0..16)));
        assert_eq!(out_writes(1024, 1 << 20, 512), [0..1024, 1024..1024]);
        // A chunk that is not whole packets is rounded down.
        assert_eq!(out_writes(2500, 1100, 512), [0..1024, 1024..2048, 2048..2500]);
        assert_eq!(
            out_writes(3072, 1024, 512),
            [0..1024, 1024..2048, 2048..3072, 3072..3072]
        );
        let writes = out_writes(12 + 5 * 512 - 12, 4096, 512);
        assert_eq!(writes.last(), Some(&(2560..2560)));
        for w in &writes[..writes.len() - 1] {
            assert!(w.len() % 512 == 0 || w.end == 2560);
        }
    }

    #[test]
    fn bounded_phase_ends_at_its_length() {
        // 12 + 1000 bytes: one full packet, then the rest as a short one.
        let mut p = InPhase::new(1012, 512);
        assert_eq!(p.on_transfer(512, 512), Ok(InStep::More));
        assert_eq!(p.next_request(1 << 20), 512, "no further than the end");
        assert_eq!(p.on_transfer(500, 512), Ok(InStep::Done { zlp_follows: false }));
        assert!(p.is_done());
    }

    #[test]
    fn bounded_phase_on_a_boundary_expects_the_zlp() {
        let mut p = InPhase::new(2048, 512);
        assert_eq!(p.on_transfer(512, 512), Ok(InStep::More));
        assert_eq!(p.next_request(1 << 20), 1536);
        assert_eq!(p.on_transfer(1536, 1536), Ok(InStep::Done { zlp_follows: true }));
        // Chunked.
        let mut p = InPhase::new(4096, 1024);
        assert_eq!(p.on_transfer(1024, 1024), Ok(InStep::More));
        assert_eq!(p.next_request(2000), 1024, "chunk rounded down to packets");
        assert_eq!(p.on_transfer(1024, 1024), Ok(InStep::More));
        assert_eq!(p.next_request(8192), 2048);
        assert_eq!(p.on_transfer(2048, 2048), Ok(InStep::Done { zlp_follows: true }));
    }

    #[test]
    fn bounded_phase_errors() {
        let mut p = InPhase::new(2000, 512);
        p.on_transfer(512, 512).unwrap();
        assert_eq!(
            p.on_transfer(100, 1536),
            Err(InFramingError::ShortPacket {
                announced: 2000,
                received: 612
            })
        );
        let mut p = InPhase::new(600, 512);
        p.on_transfer(512, 512).unwrap();
        assert_eq!(
            p.on_transfer(512, 512),
            Err(InFramingError::Overrun {
                announced: 600,
                received: 1024
            })
        );
    }

    #[test]
    fn unbounded_phase_ends_at_the_first_short_packet() {
        let mut p = InPhase::new(UNBOUNDED_LENGTH, 512);
        assert_eq!(p.next_request(1 << 20), 1 << 20);
        assert_eq!(p.on_transfer(512, 512), Ok(InStep::More));
        assert_eq!(p.on_transfer(1 << 20, 1 << 20), Ok(InStep::More));
        assert_eq!(
            p.on_transfer(4096, 1 << 20),
            Ok(InStep::Done { zlp_follows: false })
        );
        // Ending on a boundary: the device's zero-length packet is the short one.
        let mut p = InPhase::new(UNBOUNDED_LENGTH, 512);
        assert_eq!(p.on_transfer(512, 512), Ok(InStep::More));
        assert_eq!(p.on_transfer(0, 1 << 20), Ok(InStep::Done { zlp_follows: false }));
        assert_eq!(p.received(), 512);
    }

    fn event(params: &[u32]) -> Vec<u8> {
        Event {
            code: EventCode::OBJECT_ADDED,
            transaction: TransactionId(4),
            params: Params::new(params).unwrap(),
        }
        .encode()
        .unwrap()
    }

    #[test]
    fn events_are_reassembled_from_interrupt_packets() {
        // An 8-byte interrupt endpoint splits a 16-byte event in two; a 24-byte one follows.
        let mut stream = event(&[7]);
        stream.extend(event(&[1, 2, 3]));
        let mut buf = Vec::new();
        let mut got = Vec::new();
        for packet in stream.chunks(8) {
            buf.extend_from_slice(packet);
            while let Some(e) = take_event(&mut buf) {
                got.push(e.unwrap().params.as_slice().to_vec());
            }
        }
        assert_eq!(got, [vec![7], vec![1, 2, 3]]);
        assert!(buf.is_empty());
        let mut short = vec![3, 0, 0, 0, 4, 0];
        assert!(
            matches!(take_event(&mut short), Some(Err(_))),
            "a bad length is reported"
        );
        assert!(
            take_event(&mut vec![16, 0]).is_none(),
            "waits for the length field"
        );
    }

    fn ep(address: u8, direction: EndpointDirection, kind: EndpointKind) -> EndpointInfo {
        EndpointInfo {
            address,
            direction,
            kind,
            max_packet: 512,
        }
    }

    #[test]
    fn the_still_image_interface_is_found_by_class_and_endpoints() {
        use EndpointDirection::{In, Out};
        use EndpointKind::{Bulk, Interrupt};
        let mass_storage = InterfaceInfo {
            number: 0,
            alt_setting: 0,
            class: (8, 6, 0x50),
            endpoints: vec![ep(0x81, In, Bulk), ep(0x02, Out, Bulk)],
        };
        let ptp = InterfaceInfo {
            number: 1,
            alt_setting: 0,
            class: (6, 1, 1),
            endpoints: vec![ep(0x83, In, Interrupt), ep(0x84, In, Bulk), ep(0x05, Out, Bulk)],
        };
        let found = find_ptp_interface(&[mass_storage.clone(), ptp.clone()]).unwrap();
        assert_eq!(found.number, 1);
        assert_eq!(
            (
                found.bulk_in.address,
                found.bulk_out.address,
                found.interrupt_in.address
            ),
            (0x84, 0x05, 0x83)
        );
        let no_interrupt = InterfaceInfo {
            endpoints: vec![ep(0x84, In, Bulk), ep(0x05, Out, Bulk)],
            ..ptp.clone()
        };
        assert_eq!(find_ptp_interface(&[mass_storage, no_interrupt]), None);
        let vendor_class = InterfaceInfo {
            class: (0xFF, 0xFF, 0),
            ..ptp
        };
        assert_eq!(find_ptp_interface(&[vendor_class]), None);
    }
}
