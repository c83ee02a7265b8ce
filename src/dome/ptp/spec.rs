//! Choosing a PTP backend: [`PtpBackendSpec`], the serde description a session manifest,
//! the CLI and the daemon config carry, and [`open_ptp_dome`], the one constructor that
//! opens a [`PtpDome`] for a rig from it.
//!
//! | transport | cameras | matched to rig positions by |
//! |---|---|---|
//! | `usb` | every still-image-class device on the bus | USB iSerialNumber = the rig's `usb.serial` |
//! | `ptpip` | one address per networked camera | DeviceInfo SerialNumber = `usb.serial` |
//! | `sim-loopback` | simulated cameras over the in-memory transport, with faults | serial (the sim camera takes the rig's) |
//! | `sim-ptpip` | simulated cameras, each behind its own PTP/IP server on 127.0.0.1 | serial |
//!
//! Whatever the transport, the dome is a `PtpDome<`[`PtpLink`]`>`: the real USB path
//! differs from the simulated ones only in the link.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tracing::warn;

use super::backend::{AssembleError, Assembly, AttachedCamera, ExposureControls, PtpDome, PtpDomeConfig};
use super::client::{ClientConfig, PtpClient};
use super::codec::{Command, DeviceStatus, Event, OperationCode, TransactionId};
use super::loopback::{Fault, LoopbackConfig, LoopbackTransport};
use super::ptpip::{PtpIpConfig, PtpIpTransport};
use super::ptpip_server::{PtpIpServer, ServerConfig};
use super::sim_camera::{SimBoard, sim_responders_with_board};
use super::transport::{DataDirection, Incoming, PtpTransport, TransportError};
use super::usb::{UsbConfig, UsbTransport};
use super::usb_bus::BusWatch;
use crate::dome::sim::{SimConfig, SimScene};
use crate::model::{Paint, PaintError};
use crate::rig::Rig;

/// Which PTP cameras a dome talks to, and through what.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "transport", rename_all = "kebab-case", deny_unknown_fields)]
pub enum PtpBackendSpec {
    /// Cameras on USB.
    Usb,
    /// Networked cameras, one PTP/IP address each (port 15740 unless given), any order.
    #[serde(rename = "ptpip")]
    PtpIp { addresses: Vec<SocketAddr> },
    /// Simulated cameras rendering the session's paint, over the in-memory USB-like
    /// transport; `faults` are injected into every camera's link once its session is open.
    SimLoopback {
        seed: u64,
        resolution: [u32; 2],
        supersample: u32,
        #[serde(default)]
        faults: Vec<InjectedFault>,
    },
    /// Simulated cameras rendering the session's paint, each served over PTP/IP on
    /// 127.0.0.1.
    #[serde(rename = "sim-ptpip")]
    SimPtpIp {
        seed: u64,
        resolution: [u32; 2],
        supersample: u32,
    },
}

/// A misbehaviour injected into a simulated camera's link: `count` times, on `operation`
/// (a PTP operation code) or on any operation.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InjectedFault {
    #[serde(default)]
    pub operation: Option<u16>,
    pub fault: FaultKind,
    pub count: usize,
}

/// The loopback's [`Fault`]s, as a manifest names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum FaultKind {
    Busy,
    NoResponse,
    StallData {
        after: usize,
    },
    ShiftTransaction {
        by: u32,
    },
    DuplicateResponse,
    DropCaptureComplete,
    /// Replies held back for `ms` milliseconds.
    Delay {
        ms: u64,
    },
}

impl From<FaultKind> for Fault {
    fn from(kind: FaultKind) -> Fault {
        match kind {
            FaultKind::Busy => Fault::Busy,
            FaultKind::NoResponse => Fault::NoResponse,
            FaultKind::StallData { after } => Fault::StallData { after },
            FaultKind::ShiftTransaction { by } => Fault::ShiftTransaction(by),
            FaultKind::DuplicateResponse => Fault::DuplicateResponse,
            FaultKind::DropCaptureComplete => Fault::DropCaptureComplete,
            FaultKind::Delay { ms } => Fault::Delay(Duration::from_millis(ms)),
        }
    }
}

impl PtpBackendSpec {
    /// The simulator's settings, for the simulated transports.
    pub fn sim_config(&self) -> Option<SimConfig> {
        let (seed, resolution, supersample) = match self {
            PtpBackendSpec::SimLoopback {
                seed,
                resolution,
                supersample,
                ..
            }
            | PtpBackendSpec::SimPtpIp {
                seed,
                resolution,
                supersample,
            } => (*seed, *resolution, *supersample),
            PtpBackendSpec::Usb | PtpBackendSpec::PtpIp { .. } => return None,
        };
        Some(SimConfig {
            seed,
            resolution: (resolution[0], resolution[1]),
            supersample,
            ..SimConfig::default()
        })
    }
}

/// A PTP link of any transport, so that one dome type serves them all. A simulated
/// PTP/IP link owns the server it talks to.
// One link per camera, made once: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum PtpLink {
    Loopback(Box<LoopbackTransport>),
    PtpIp {
        transport: PtpIpTransport,
        server: Option<PtpIpServer>,
    },
    Usb(UsbTransport),
}

macro_rules! on_link {
    ($self:ident, $t:ident => $e:expr) => {
        match $self {
            PtpLink::Loopback($t) => $e,
            PtpLink::PtpIp { transport: $t, .. } => $e,
            PtpLink::Usb($t) => $e,
        }
    };
}

impl PtpTransport for PtpLink {
    async fn send_command(
        &mut self,
        command: &Command,
        direction: DataDirection,
        limit: Duration,
    ) -> Result<(), TransportError> {
        on_link!(self, t => t.send_command(command, direction, limit).await)
    }

    async fn send_data(
        &mut self,
        code: OperationCode,
        transaction: TransactionId,
        payload: &[u8],
        limit: Duration,
    ) -> Result<(), TransportError> {
        on_link!(self, t => t.send_data(code, transaction, payload, limit).await)
    }

    async fn receive(&mut self, limit: Duration) -> Result<Incoming, TransportError> {
        on_link!(self, t => t.receive(limit).await)
    }

    async fn receive_data(&mut self, limit: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        on_link!(self, t => t.receive_data(limit).await)
    }

    async fn receive_event(&mut self, limit: Duration) -> Result<Event, TransportError> {
        on_link!(self, t => t.receive_event(limit).await)
    }

    async fn drain(&mut self, limit: Duration) -> Result<usize, TransportError> {
        on_link!(self, t => t.drain(limit).await)
    }

    async fn cancel(&mut self, transaction: TransactionId, limit: Duration) -> Result<(), TransportError> {
        on_link!(self, t => t.cancel(transaction, limit).await)
    }

    async fn reset(&mut self, limit: Duration) -> Result<(), TransportError> {
        on_link!(self, t => t.reset(limit).await)
    }

    async fn port_reset(&mut self, limit: Duration) -> Result<(), TransportError> {
        on_link!(self, t => t.port_reset(limit).await)
    }

    async fn status(&mut self, limit: Duration) -> Result<DeviceStatus, TransportError> {
        on_link!(self, t => t.status(limit).await)
    }
}

/// Why a PTP dome could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum PtpBackendError {
    #[error("the simulated cameras' paint: {0}")]
    Paint(#[from] PaintError),
    #[error("USB: {0}")]
    Usb(TransportError),
    #[error("simulated camera for {serial:?}: cannot serve PTP/IP on 127.0.0.1: {reason}")]
    Serve { serial: String, reason: String },
    #[error(transparent)]
    Assemble(#[from] AssembleError),
}

/// A dome opened from a [`PtpBackendSpec`].
pub struct OpenedPtpDome {
    pub dome: PtpDome<PtpLink>,
    /// Devices at no rig position, and positions without a device.
    pub assembly: Assembly,
    /// Devices that were found but could not be opened: (what, why).
    pub failed: Vec<(String, String)>,
    /// For simulated cameras: where their LED board stands (the operator's hand in a
    /// geometric calibration). `None` for real cameras.
    pub board: Option<SimBoard>,
}

/// How long the servers of simulated PTP/IP cameras live: longer than any session.
const SIM_SERVER_LIFETIME: Duration = Duration::from_secs(30 * 24 * 3600);

/// Opens the PTP cameras `spec` describes and places them at the positions of `rig` by
/// serial. `paint` (a preset name or file, as in a session manifest) is what simulated
/// cameras render; the real transports ignore it. A device that is found but cannot be
/// opened is reported in [`OpenedPtpDome::failed`] and its position stays offline.
pub async fn open_ptp_dome(
    rig: &Rig,
    spec: &PtpBackendSpec,
    paint: &str,
    client: ClientConfig,
) -> Result<OpenedPtpDome, PtpBackendError> {
    // Links that connected, with what they are and their USB serial; and failures.
    let mut links: Vec<(PtpLink, String, Option<String>)> = Vec::new();
    let mut failed = Vec::new();
    let mut board = None;
    match spec {
        PtpBackendSpec::Usb => {
            let wanted: Vec<String> = rig.cameras.iter().map(|c| c.usb.serial.clone()).collect();
            let opened = tokio::task::spawn_blocking(move || open_usb(&wanted))
                .await
                .map_err(|e| PtpBackendError::Usb(TransportError::Io(e.to_string())))??;
            for (serial, link) in opened {
                match link {
                    Ok(t) => links.push((PtpLink::Usb(t), format!("USB {serial}"), Some(serial))),
                    Err(e) => {
                        warn!(serial, error = %e, "could not open a USB camera");
                        failed.push((format!("USB {serial}"), e.to_string()));
                    }
                }
            }
        }
        PtpBackendSpec::PtpIp { addresses } => {
            for &address in addresses {
                match PtpIpTransport::connect(address, PtpIpConfig::default()).await {
                    Ok(transport) => {
                        let link = PtpLink::PtpIp {
                            transport,
                            server: None,
                        };
                        links.push((link, format!("PTP/IP {address}"), None));
                    }
                    Err(e) => failed.push((format!("PTP/IP {address}"), e.to_string())),
                }
            }
        }
        PtpBackendSpec::SimLoopback { .. } => {
            let scene = sim_scene(rig, spec, paint)?;
            let b = board.insert(SimBoard::default());
            for camera in sim_responders_with_board(&scene, ExposureControls::for_profile, b) {
                let serial = camera.spec().serial_number.clone();
                let config = LoopbackConfig {
                    event_delay: Duration::from_millis(1),
                    ..LoopbackConfig::default()
                };
                let transport = LoopbackTransport::new(camera, config);
                links.push((PtpLink::Loopback(Box::new(transport)), serial, None));
            }
        }
        PtpBackendSpec::SimPtpIp { .. } => {
            let scene = sim_scene(rig, spec, paint)?;
            let b = board.insert(SimBoard::default());
            for camera in sim_responders_with_board(&scene, ExposureControls::for_profile, b) {
                let serial = camera.spec().serial_number.clone();
                let config = ServerConfig {
                    lifetime: SIM_SERVER_LIFETIME,
                    ..ServerConfig::default()
                };
                let server = PtpIpServer::bind(camera, config)
                    .await
                    .map_err(|e| PtpBackendError::Serve {
                        serial: serial.clone(),
                        reason: e.to_string(),
                    })?;
                match PtpIpTransport::connect(server.local_addr(), PtpIpConfig::default()).await {
                    Ok(transport) => {
                        let link = PtpLink::PtpIp {
                            transport,
                            server: Some(server),
                        };
                        links.push((link, serial, None));
                    }
                    Err(e) => failed.push((serial, e.to_string())),
                }
            }
        }
    }
    let mut attached = Vec::new();
    for (link, what, usb_serial) in links {
        match PtpClient::open(link, client.clone()).await {
            Ok(mut client) => {
                // Faults start once the session is open: the session runs under them.
                if let (PtpLink::Loopback(t), PtpBackendSpec::SimLoopback { faults, .. }) =
                    (client.transport_mut(), spec)
                {
                    for f in faults {
                        t.inject(f.operation.map(OperationCode), f.fault.into(), f.count);
                    }
                }
                attached.push(AttachedCamera { usb_serial, client });
            }
            Err(e) => {
                warn!(device = %what, error = %e, "could not open a PTP session");
                failed.push((what, e.to_string()));
            }
        }
    }
    let (dome, assembly) = PtpDome::assemble(rig, attached, PtpDomeConfig::default())?;
    Ok(OpenedPtpDome {
        dome,
        assembly,
        failed,
        board,
    })
}

fn sim_scene(rig: &Rig, spec: &PtpBackendSpec, paint: &str) -> Result<Arc<SimScene>, PtpBackendError> {
    let config = spec.sim_config().expect("a simulated transport");
    let paint: Paint = Paint::resolve(paint)?;
    Ok(Arc::new(SimScene::new(rig.clone(), &paint, config)))
}

/// How often the USB buses are rescanned for cameras that re-enumerated, where libusb has
/// no hotplug (and as a backstop where it has).
pub const USB_RESCAN: Duration = Duration::from_secs(2);

/// Every USB camera whose iSerialNumber is one of `wanted`, opened, each followed by serial
/// when it re-enumerates. Blocking.
type UsbOpened = Vec<(String, Result<UsbTransport, TransportError>)>;

fn open_usb(wanted: &[String]) -> Result<UsbOpened, PtpBackendError> {
    // The watch logs the cameras at no rig position, and lives as long as the transports.
    let watch = Arc::new(BusWatch::libusb(wanted.iter().cloned(), USB_RESCAN).map_err(PtpBackendError::Usb)?);
    let mut opened = Vec::new();
    for serial in wanted {
        if let Some(camera) = watch.locate(serial) {
            let link = UsbTransport::open_watched(&camera, UsbConfig::default(), Arc::clone(&watch));
            opened.push((serial.clone(), link));
        }
    }
    Ok(opened)
}
