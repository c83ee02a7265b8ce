//! PTP (ISO 15740) camera control: the wire formats, a session client over a small
//! transport trait, and an in-memory camera to test it against.
//!
//! - [`codec`]: containers, datasets and property values, encoded and decoded as bytes.
//! - [`transport`]: the [`PtpTransport`](transport::PtpTransport) trait a client talks through.
//! - [`client`]: [`PtpClient`](client::PtpClient), a session with transaction ids, timeouts,
//!   busy retry and recovery after an aborted transfer.
//! - [`responder`]: the camera side of a session, as a state machine.
//! - [`loopback`]: an in-memory, USB-shaped transport to a responder, with fault injection.
//! - [`ptpip`]: PTP/IP packets and the client transport over TCP.
//! - [`ptpip_server`]: a PTP/IP front end for responders, on the loopback interface.
//! - [`bench`]: GetObject throughput over each transport, and gphoto2's.
//! - [`backend`]: [`PtpDome`](backend::PtpDome), the [`Dome`](super::Dome) over PTP cameras.
//! - [`sim_camera`]: responders that render with the simulator, for a simulated PTP dome.
//! - [`spec`]: the backend description a session or config names, and the one
//!   constructor of a [`PtpDome`](backend::PtpDome) from it.
//! - [`usb`]: the USB still-image class through libusb (compile-checked; its pure framing
//!   logic is unit-tested, the rest has not run against a camera).
//! - [`usb_bus`]: finding USB cameras again by serial after they re-enumerate: hotplug or
//!   periodic rescan, over a device list that tests can fake.

pub mod backend;
pub mod bench;
pub mod client;
pub mod codec;
pub mod loopback;
pub mod ptpip;
pub mod ptpip_server;
pub mod responder;
pub mod sim_camera;
pub mod spec;
pub mod transport;
pub mod usb;
pub mod usb_bus;
