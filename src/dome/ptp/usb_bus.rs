//! Finding USB cameras again: a camera that re-enumerates (a port reset, a replugged cable,
//! a hub that power-cycled) comes back at a new bus address, and is matched to its rig
//! position by serial number again, never by port path or bus address
//! (docs/hardware.md, "Cameras and rig positions").
//!
//! - [`CameraBus`]: what is on the bus now. [`LibusbBus`] asks libusb ([`list_cameras`]);
//!   tests give a fake list.
//! - [`CameraMap`]: where each wanted serial is, updated from one scan to the next, with
//!   the [`BusChange`]s a scan found (pure, unit-tested).
//! - [`BusWatch`]: keeps a [`CameraMap`] current in a background thread. Where libusb has
//!   hotplug ([`rusb::has_hotplug`]) an arrival or departure triggers a rescan (the
//!   hotplug callback may not read descriptors itself, so it only flags one); otherwise,
//!   or as a fallback, the bus is rescanned periodically. A [`UsbTransport`] that lost its
//!   device waits here for its serial to reappear ([`BusWatch::wait_for`]).
//!
//! [`UsbTransport`]: super::usb::UsbTransport

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tracing::{info, warn};

use super::transport::TransportError;
use super::usb::{PTP_CLASS, UsbCamera, list_cameras};

/// The still-image cameras on a bus, now.
pub trait CameraBus: Send + Sync {
    /// Blocking: call it from a blocking thread.
    fn cameras(&self) -> Result<Vec<UsbCamera>, TransportError>;
}

/// The host's USB buses, through libusb.
pub struct LibusbBus;

impl CameraBus for LibusbBus {
    fn cameras(&self) -> Result<Vec<UsbCamera>, TransportError> {
        list_cameras()
    }
}

/// What one scan found changed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BusChange {
    /// A wanted camera seen for the first time, or again after a scan missed it.
    Appeared { serial: String, bus: u8, address: u8 },
    /// A wanted camera at another address than in the last scan: it re-enumerated.
    Moved {
        serial: String,
        from: (u8, u8),
        to: (u8, u8),
    },
    /// A wanted camera the last scan saw and this one did not.
    Vanished { serial: String },
    /// A camera at no rig position, or without a serial; reported once per address.
    Stranger {
        bus: u8,
        address: u8,
        serial: Option<String>,
    },
}

/// Where each wanted serial is on the bus.
#[derive(Clone, Debug, Default)]
pub struct CameraMap {
    wanted: BTreeSet<String>,
    at: BTreeMap<String, UsbCamera>,
    /// Addresses of strangers already reported.
    strangers: BTreeSet<(u8, u8)>,
}

impl CameraMap {
    pub fn new(wanted: impl IntoIterator<Item = String>) -> CameraMap {
        CameraMap {
            wanted: wanted.into_iter().collect(),
            ..CameraMap::default()
        }
    }

    /// Where `serial` was in the last scan.
    pub fn locate(&self, serial: &str) -> Option<&UsbCamera> {
        self.at.get(serial)
    }

    /// Takes in a scan of the bus; returns what changed since the last one. A serial seen
    /// twice in one scan is a configuration error: the first is kept, the second reported
    /// as a stranger.
    pub fn update(&mut self, cameras: &[UsbCamera]) -> Vec<BusChange> {
        let mut changes = Vec::new();
        let mut now: BTreeMap<String, UsbCamera> = BTreeMap::new();
        let mut strangers = BTreeSet::new();
        for camera in cameras {
            let wanted = camera
                .serial
                .as_ref()
                .filter(|s| self.wanted.contains(*s) && !now.contains_key(*s));
            match wanted {
                Some(serial) => {
                    now.insert(serial.clone(), camera.clone());
                }
                None => {
                    let address = (camera.bus, camera.address);
                    strangers.insert(address);
                    if !self.strangers.contains(&address) {
                        changes.push(BusChange::Stranger {
                            bus: camera.bus,
                            address: camera.address,
                            serial: camera.serial.clone(),
                        });
                    }
                }
            }
        }
        for (serial, camera) in &now {
            let to = (camera.bus, camera.address);
            match self.at.get(serial) {
                None => changes.push(BusChange::Appeared {
                    serial: serial.clone(),
                    bus: camera.bus,
                    address: camera.address,
                }),
                Some(before) if (before.bus, before.address) != to => changes.push(BusChange::Moved {
                    serial: serial.clone(),
                    from: (before.bus, before.address),
                    to,
                }),
                Some(_) => {}
            }
        }
        for serial in self.at.keys().filter(|s| !now.contains_key(*s)) {
            changes.push(BusChange::Vanished {
                serial: serial.clone(),
            });
        }
        self.at = now;
        self.strangers = strangers;
        changes
    }
}

/// How a [`BusWatch`] learns of changes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WatchMode {
    /// libusb hotplug events trigger a rescan; a periodic rescan backs them up.
    Hotplug,
    /// A rescan every interval.
    Rescan,
}

struct Watched {
    bus: Arc<dyn CameraBus>,
    map: Mutex<CameraMap>,
    /// A hotplug event arrived since the last scan.
    dirty: AtomicBool,
    stop: AtomicBool,
    interval: Duration,
}

fn lock(m: &Mutex<CameraMap>) -> MutexGuard<'_, CameraMap> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Watched {
    /// Scans the bus and updates the map; logs and returns the changes.
    fn rescan(&self) -> Result<Vec<BusChange>, TransportError> {
        self.dirty.store(false, Ordering::SeqCst);
        let cameras = self.bus.cameras()?;
        let changes = lock(&self.map).update(&cameras);
        for change in &changes {
            match change {
                BusChange::Stranger { bus, address, serial } => {
                    warn!(bus, address, serial = ?serial, "a PTP camera that is at no rig position: left alone")
                }
                change => info!(?change, "USB camera"),
            }
        }
        Ok(changes)
    }
}

/// A [`CameraMap`] kept current in the background; see the module docs.
pub struct BusWatch {
    watched: Arc<Watched>,
    mode: WatchMode,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BusWatch {
    /// Scans `bus` once for the `wanted` serials, then keeps watching it in `mode`, with a
    /// rescan every `interval`.
    pub fn start(
        bus: Arc<dyn CameraBus>,
        wanted: impl IntoIterator<Item = String>,
        mode: WatchMode,
        interval: Duration,
    ) -> Result<BusWatch, TransportError> {
        let watched = Arc::new(Watched {
            bus,
            map: Mutex::new(CameraMap::new(wanted)),
            dirty: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            interval,
        });
        watched.rescan()?;
        let w = Arc::clone(&watched);
        let thread = std::thread::Builder::new()
            .name("usb-bus-watch".into())
            .spawn(move || watch(&w, mode))
            .map_err(|e| TransportError::Io(format!("cannot start the USB watch thread: {e}")))?;
        Ok(BusWatch {
            watched,
            mode,
            thread: Some(thread),
        })
    }

    /// The host's buses: hotplug where libusb has it, else a rescan every `interval`.
    pub fn libusb(
        wanted: impl IntoIterator<Item = String>,
        interval: Duration,
    ) -> Result<BusWatch, TransportError> {
        let mode = if rusb::has_hotplug() {
            WatchMode::Hotplug
        } else {
            WatchMode::Rescan
        };
        BusWatch::start(Arc::new(LibusbBus), wanted, mode, interval)
    }

    pub fn mode(&self) -> WatchMode {
        self.mode
    }

    /// Where `serial` is, as of the last scan.
    pub fn locate(&self, serial: &str) -> Option<UsbCamera> {
        lock(&self.watched.map).locate(serial).cloned()
    }

    /// Scans now. Blocking.
    pub fn rescan(&self) -> Result<Vec<BusChange>, TransportError> {
        self.watched.rescan()
    }

    /// Waits up to `limit` for `serial` to be on the bus at another address than
    /// `not_at` (the one it was lost at), rescanning every interval; the camera, once there.
    pub async fn wait_for(
        &self,
        serial: &str,
        not_at: Option<(u8, u8)>,
        limit: Duration,
    ) -> Option<UsbCamera> {
        let deadline = tokio::time::Instant::now() + limit;
        loop {
            let w = Arc::clone(&self.watched);
            let scanned = tokio::task::spawn_blocking(move || w.rescan()).await;
            if let Ok(Err(e)) = &scanned {
                warn!(error = %e, "USB rescan failed");
            }
            if let Some(camera) = self.locate(serial).filter(|c| not_at != Some((c.bus, c.address))) {
                return Some(camera);
            }
            let now = tokio::time::Instant::now();
            if now >= deadline {
                return None;
            }
            tokio::time::sleep(self.watched.interval.min(deadline - now)).await;
        }
    }
}

impl Drop for BusWatch {
    fn drop(&mut self) {
        self.watched.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Flags a rescan on every arrival and departure of a still-image device.
struct HotplugFlag(Arc<Watched>);

impl rusb::Hotplug<rusb::GlobalContext> for HotplugFlag {
    fn device_arrived(&mut self, _: rusb::Device<rusb::GlobalContext>) {
        self.0.dirty.store(true, Ordering::SeqCst);
    }

    fn device_left(&mut self, _: rusb::Device<rusb::GlobalContext>) {
        self.0.dirty.store(true, Ordering::SeqCst);
    }
}

/// The watch thread: until stopped, rescans when flagged or every interval.
fn watch(w: &Arc<Watched>, mode: WatchMode) {
    use rusb::UsbContext;
    // Short ticks, so that a drop of the watch is not held up.
    let tick = Duration::from_millis(100).min(w.interval);
    let registration = match mode {
        WatchMode::Hotplug => {
            let context = rusb::GlobalContext::default();
            match rusb::HotplugBuilder::new()
                .class(PTP_CLASS.0)
                .enumerate(false)
                .register(context, Box::new(HotplugFlag(Arc::clone(w))))
            {
                Ok(r) => Some((context, r)),
                Err(e) => {
                    warn!(error = %e, "USB hotplug unavailable: rescanning periodically");
                    None
                }
            }
        }
        WatchMode::Rescan => None,
    };
    let mut since_scan = Duration::ZERO;
    while !w.stop.load(Ordering::SeqCst) {
        match &registration {
            Some((context, _)) => {
                if let Err(e) = context.handle_events(Some(tick)) {
                    warn!(error = %e, "libusb event handling failed");
                    std::thread::sleep(tick);
                }
            }
            None => std::thread::sleep(tick),
        }
        since_scan += tick;
        if w.dirty.load(Ordering::SeqCst) || since_scan >= w.interval {
            since_scan = Duration::ZERO;
            if let Err(e) = w.rescan() {
                warn!(error = %e, "USB rescan failed");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dome::ptp::usb::{EndpointDirection, EndpointInfo, EndpointKind, PtpInterface};

    fn endpoint(address: u8, kind: EndpointKind, max_packet: u16) -> EndpointInfo {
        let direction = if address & 0x80 != 0 {
            EndpointDirection::In
        } else {
            EndpointDirection::Out
        };
        EndpointInfo {
            address,
            direction,
            kind,
            max_packet,
        }
    }

    fn camera(serial: Option<&str>, bus: u8, address: u8) -> UsbCamera {
        UsbCamera {
            bus,
            address,
            port_path: vec![1, address],
            vendor_id: 0x04a9,
            product_id: 0x3175,
            serial: serial.map(str::to_string),
            interface: PtpInterface {
                number: 0,
                alt_setting: 0,
                bulk_in: endpoint(0x81, EndpointKind::Bulk, 512),
                bulk_out: endpoint(0x02, EndpointKind::Bulk, 512),
                interrupt_in: endpoint(0x83, EndpointKind::Interrupt, 16),
            },
        }
    }

    fn wanted() -> Vec<String> {
        ["A", "B"].map(String::from).to_vec()
    }

    #[test]
    fn vanished_camera_is_found_again_at_its_new_address() {
        let mut map = CameraMap::new(wanted());
        let first = map.update(&[camera(Some("A"), 1, 4), camera(Some("B"), 1, 5)]);
        assert_eq!(
            first,
            [
                BusChange::Appeared {
                    serial: "A".into(),
                    bus: 1,
                    address: 4
                },
                BusChange::Appeared {
                    serial: "B".into(),
                    bus: 1,
                    address: 5
                },
            ]
        );
        assert_eq!(
            map.update(&[camera(Some("B"), 1, 5)]),
            [BusChange::Vanished { serial: "A".into() }]
        );
        assert_eq!(map.locate("A"), None);
        // Back, re-enumerated on another bus and address.
        assert_eq!(
            map.update(&[camera(Some("B"), 1, 5), camera(Some("A"), 2, 9)]),
            [BusChange::Appeared {
                serial: "A".into(),
                bus: 2,
                address: 9
            }]
        );
        assert_eq!(map.locate("A").map(|c| (c.bus, c.address)), Some((2, 9)));
        assert_eq!(
            map.update(&[camera(Some("B"), 1, 5), camera(Some("A"), 2, 9)]),
            []
        );
    }

    #[test]
    fn a_reset_between_scans_is_a_move() {
        let mut map = CameraMap::new(wanted());
        map.update(&[camera(Some("A"), 1, 4)]);
        assert_eq!(
            map.update(&[camera(Some("A"), 1, 7)]),
            [BusChange::Moved {
                serial: "A".into(),
                from: (1, 4),
                to: (1, 7)
            }]
        );
        assert_eq!(map.locate("A").map(|c| c.address), Some(7));
    }

    #[test]
    fn strangers_are_reported_once_and_never_placed() {
        let mut map = CameraMap::new(wanted());
        let scan = [
            camera(Some("A"), 1, 4),
            camera(Some("Z"), 1, 6),
            camera(None, 1, 8),
        ];
        assert_eq!(
            map.update(&scan),
            [
                BusChange::Stranger {
                    bus: 1,
                    address: 6,
                    serial: Some("Z".into())
                },
                BusChange::Stranger {
                    bus: 1,
                    address: 8,
                    serial: None
                },
                BusChange::Appeared {
                    serial: "A".into(),
                    bus: 1,
                    address: 4
                },
            ]
        );
        assert_eq!(map.update(&scan), [], "reported once");
        assert_eq!(map.locate("Z"), None);
        // The same serial twice: the second is a stranger, the first stays placed.
        let twice = [camera(Some("A"), 1, 4), camera(Some("A"), 1, 10)];
        assert_eq!(
            map.update(&twice),
            [BusChange::Stranger {
                bus: 1,
                address: 10,
                serial: Some("A".into())
            }]
        );
        assert_eq!(map.locate("A").map(|c| c.address), Some(4));
    }

    #[test]
    fn two_cameras_that_swap_addresses_keep_their_serials() {
        let mut map = CameraMap::new(wanted());
        map.update(&[camera(Some("A"), 1, 4), camera(Some("B"), 1, 5)]);
        assert_eq!(
            map.update(&[camera(Some("A"), 1, 5), camera(Some("B"), 1, 4)]),
            [
                BusChange::Moved {
                    serial: "A".into(),
                    from: (1, 4),
                    to: (1, 5)
                },
                BusChange::Moved {
                    serial: "B".into(),
                    from: (1, 5),
                    to: (1, 4)
                },
            ]
        );
        assert_eq!(map.locate("A").map(|c| c.address), Some(5));
        assert_eq!(map.locate("B").map(|c| c.address), Some(4));
    }

    /// A bus whose device list the test sets.
    struct FakeBus(Mutex<Vec<UsbCamera>>);

    impl CameraBus for FakeBus {
        fn cameras(&self) -> Result<Vec<UsbCamera>, TransportError> {
            Ok(self.0.lock().unwrap().clone())
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn watch_waits_for_a_camera_to_come_back() {
        let bus = Arc::new(FakeBus(Mutex::new(vec![camera(Some("A"), 1, 4)])));
        let interval = Duration::from_millis(20);
        let watch = BusWatch::start(bus.clone(), wanted(), WatchMode::Rescan, interval).unwrap();
        assert_eq!(watch.locate("A").map(|c| c.address), Some(4));
        // Unplugged: not there within the limit.
        bus.0.lock().unwrap().clear();
        assert_eq!(
            watch
                .wait_for("A", Some((1, 4)), Duration::from_millis(100))
                .await,
            None
        );
        // Replugged 150 ms later at address 11: the waiting transport gets it.
        let replug = {
            let bus = Arc::clone(&bus);
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(150)).await;
                bus.0.lock().unwrap().push(camera(Some("A"), 1, 11));
            })
        };
        let back = watch.wait_for("A", Some((1, 4)), Duration::from_secs(5)).await;
        replug.await.unwrap();
        assert_eq!(back.map(|c| (c.bus, c.address)), Some((1, 11)));
        // The background rescans see a stranger arrive without anyone asking.
        bus.0.lock().unwrap().push(camera(Some("Z"), 1, 12));
        tokio::time::sleep(interval * 10).await;
        assert_eq!(
            watch.rescan().unwrap(),
            [],
            "the watch thread already took the scan in"
        );
        drop(watch);
    }
}
