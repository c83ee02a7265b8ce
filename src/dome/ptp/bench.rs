//! `paintdome bench ptp`: GetObject throughput of the session client over the in-memory
//! loopback and over PTP/IP on 127.0.0.1, and Debian's `gphoto2 --get-file` downloading the
//! same object from the same server in the same run. And the trigger skew of a
//! [`PtpDome`] of simulated cameras at a rig's positions, shot after shot, over both
//! transports.

use std::path::Path;
use std::time::{Duration, Instant};

use super::backend::{
    AssembleError, AttachedCamera, ExposureControls, PtpDome, PtpDomeConfig, TriggerSkewSummary,
};
use super::client::{ClientConfig, PtpClient, PtpError};
use super::codec::ObjectHandle;
use super::loopback::{LoopbackConfig, LoopbackTransport};
use super::ptpip::{PtpIpConfig, PtpIpTransport};
use super::ptpip_server::{PtpIpServer, ServerConfig};
use super::responder::SharedLight;
use super::responder::{CameraResponder, CameraSpec, image_bytes};
use super::transport::{PtpTransport, TransportError};
use crate::dome::{Dome, DomeError, ExposureSetting};
use crate::plan::{CameraId, FlashId};
use crate::rig::Rig;

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Object sizes, in bytes.
    pub sizes: Vec<usize>,
    /// Downloads per size and path; the best is reported, and the mean.
    pub repeat: usize,
    /// The gphoto2 executable; `None` skips it.
    pub gphoto2: Option<String>,
    /// Where gphoto2 writes its files.
    pub scratch: std::path::PathBuf,
}

/// One path's figures for one size.
#[derive(Clone, Debug)]
pub struct Throughput {
    pub path: &'static str,
    pub bytes: usize,
    pub best: Duration,
    pub mean: Duration,
}

impl Throughput {
    /// MB/s (10⁶ bytes) of the best run.
    pub fn best_mb_s(&self) -> f64 {
        self.bytes as f64 / self.best.as_secs_f64() / 1e6
    }

    pub fn mean_mb_s(&self) -> f64 {
        self.bytes as f64 / self.mean.as_secs_f64() / 1e6
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("PTP: {0}")]
    Ptp(#[from] PtpError),
    #[error("PTP/IP: {0}")]
    Transport(#[from] TransportError),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("{path}: the {got}-byte download differs from the {want}-byte object")]
    Corrupt {
        path: &'static str,
        got: usize,
        want: usize,
    },
    #[error("gphoto2 failed: {0}")]
    Gphoto2(String),
    #[error(transparent)]
    Assemble(#[from] AssembleError),
    #[error(transparent)]
    Dome(#[from] DomeError),
}

fn summarise(path: &'static str, bytes: usize, times: &[Duration]) -> Throughput {
    let best = times.iter().copied().min().unwrap_or_default();
    let mean = times.iter().sum::<Duration>() / u32::try_from(times.len().max(1)).unwrap_or(1);
    Throughput {
        path,
        bytes,
        best,
        mean,
    }
}

/// A camera holding one object of `len` bytes, and that object.
fn camera_with(len: usize) -> (CameraResponder, ObjectHandle, Vec<u8>) {
    let mut camera = CameraResponder::new(CameraSpec::default());
    let bytes = image_bytes(ObjectHandle(1), len);
    let handle = camera.add_object("BENCH.JPG", bytes.clone());
    (camera, handle, bytes)
}

async fn time_downloads<T: super::transport::PtpTransport>(
    path: &'static str,
    client: &mut PtpClient<T>,
    handle: ObjectHandle,
    want: &[u8],
    repeat: usize,
) -> Result<Throughput, BenchError> {
    let mut times = Vec::new();
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let got = client.get_object(handle).await?;
        times.push(t.elapsed());
        if got != want {
            return Err(BenchError::Corrupt {
                path,
                got: got.len(),
                want: want.len(),
            });
        }
    }
    Ok(summarise(path, want.len(), &times))
}

/// Runs the benchmark; one row per size and path.
pub async fn run(options: &BenchOptions) -> Result<Vec<Throughput>, BenchError> {
    let mut rows = Vec::new();
    for &len in &options.sizes {
        // In-memory loopback, USB-shaped: 16 KiB bulk transfers.
        let (camera, handle, want) = camera_with(len);
        let transport = LoopbackTransport::new(camera, LoopbackConfig::default());
        let mut client = PtpClient::open(transport, ClientConfig::default()).await?;
        rows.push(time_downloads("loopback", &mut client, handle, &want, options.repeat).await?);

        // PTP/IP on 127.0.0.1: the client, then gphoto2, against one server.
        let (camera, handle, want) = camera_with(len);
        let server = PtpIpServer::bind(camera, ServerConfig::default()).await?;
        {
            let transport = PtpIpTransport::connect(server.local_addr(), PtpIpConfig::default()).await?;
            let mut client = PtpClient::open(transport, ClientConfig::default()).await?;
            rows.push(time_downloads("ptpip", &mut client, handle, &want, options.repeat).await?);
            client.close().await?;
        }
        if let Some(gphoto2) = &options.gphoto2 {
            let port = server.local_addr().port();
            let mut times = Vec::new();
            for i in 0..options.repeat.max(1) {
                let file = options.scratch.join(format!("bench-{len}-{i}.jpg"));
                let t = Instant::now();
                run_gphoto2(gphoto2, port, &options.scratch, &file).await?;
                times.push(t.elapsed());
                let got = std::fs::read(&file)?;
                std::fs::remove_file(&file)?;
                if got != want {
                    return Err(BenchError::Corrupt {
                        path: "gphoto2",
                        got: got.len(),
                        want: want.len(),
                    });
                }
            }
            rows.push(summarise("gphoto2", len, &times));
        }
    }
    Ok(rows)
}

/// `gphoto2 --port ptpip:127.0.0.1:P:P --get-file 1 --filename FILE`: a whole process,
/// connection, session and download.
async fn run_gphoto2(gphoto2: &str, port: u16, scratch: &Path, file: &Path) -> Result<(), BenchError> {
    let out = tokio::process::Command::new(gphoto2)
        .arg("--port")
        .arg(format!("ptpip:127.0.0.1:{port}:{port}"))
        .args(["--get-file", "1", "--filename"])
        .arg(file)
        .env("HOME", scratch)
        .current_dir(scratch)
        .kill_on_drop(true)
        .output();
    let out = tokio::time::timeout(Duration::from_secs(120), out)
        .await
        .map_err(|_| BenchError::Gphoto2("no answer in 120 s".into()))??;
    if !out.status.success() {
        return Err(BenchError::Gphoto2(format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    Ok(())
}

/// The trigger skew of one transport's dome over its shots.
#[derive(Clone, Debug)]
pub struct SkewRow {
    pub path: &'static str,
    pub cameras: usize,
    pub summary: TriggerSkewSummary,
    /// Wall time per shot (exposure set once; arm all, fire, fetch all).
    pub per_shot: Duration,
}

/// Pattern-image cameras at the positions of `rig`, sharing one light, with the flash
/// property of each position's profile.
fn rig_responders(rig: &Rig) -> Vec<CameraResponder> {
    let light = SharedLight::new();
    rig.cameras
        .iter()
        .map(|cam| {
            let spec = CameraSpec {
                serial_number: cam.usb.serial.clone(),
                flash_id: cam.id,
                flash_quantity: ExposureControls::for_profile(cam.vendor_profile)
                    .flash_quantity
                    .and_then(|c| c.descriptor()),
                ..CameraSpec::default()
            };
            CameraResponder::new(spec).with_light(light.clone())
        })
        .collect()
}

async fn skew_shots<T: PtpTransport + 'static>(
    path: &'static str,
    rig: &Rig,
    clients: Vec<PtpClient<T>>,
    shots: usize,
) -> Result<SkewRow, BenchError> {
    let attached = clients.into_iter().map(AttachedCamera::new).collect();
    let (dome, _) = PtpDome::assemble(rig, attached, PtpDomeConfig::default())?;
    let cameras: Vec<CameraId> = rig.cameras.iter().map(|c| CameraId(c.id)).collect();
    let lp = rig
        .loops
        .iter()
        .find(|l| l.flash_quantity == 0)
        .unwrap_or(&rig.loops[0]);
    let setting = ExposureSetting::from_loop(lp);
    for r in futures::future::join_all(cameras.iter().map(|&c| dome.set_exposure(c, setting))).await {
        r?;
    }
    let t = Instant::now();
    for shot in 0..shots {
        for r in futures::future::join_all(cameras.iter().map(|&c| dome.arm(c))).await {
            r?;
        }
        dome.fire_flash(FlashId(cameras[shot % cameras.len()].0)).await?;
        for r in futures::future::join_all(cameras.iter().map(|&c| dome.fetch_frame(c))).await {
            r?;
        }
    }
    Ok(SkewRow {
        path,
        cameras: cameras.len(),
        summary: dome.trigger_skew_summary(),
        per_shot: t.elapsed() / u32::try_from(shots.max(1)).unwrap_or(u32::MAX),
    })
}

/// Trigger skew over `shots` shots of a dome of simulated cameras at `rig`'s positions,
/// over the loopback and over PTP/IP on 127.0.0.1 (one server per camera).
pub async fn trigger_skew(rig: &Rig, shots: usize) -> Result<Vec<SkewRow>, BenchError> {
    let mut clients = Vec::new();
    for camera in rig_responders(rig) {
        let transport = LoopbackTransport::new(camera, LoopbackConfig::default());
        clients.push(PtpClient::open(transport, ClientConfig::default()).await?);
    }
    let mut rows = vec![skew_shots("loopback", rig, clients, shots).await?];
    let mut servers = Vec::new();
    let mut clients = Vec::new();
    for camera in rig_responders(rig) {
        let server = PtpIpServer::bind(camera, ServerConfig::default()).await?;
        let transport = PtpIpTransport::connect(server.local_addr(), PtpIpConfig::default()).await?;
        clients.push(PtpClient::open(transport, ClientConfig::default()).await?);
        servers.push(server);
    }
    rows.push(skew_shots("ptpip", rig, clients, shots).await?);
    drop(servers);
    Ok(rows)
}
