//! The PTP dome end to end: a [`PtpDome`] of simulated cameras, over the in-memory loopback
//! and over PTP/IP on 127.0.0.1, driven through the [`Dome`] trait as the capture engine
//! drives it, delivers byte for byte the frames the [`SimDome`] of the same scene delivers.
//! Then serial matching, the generic profile's refusal of FQ≠0, and errors that name the
//! camera.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use futures::future::join_all;
use paintdome::dome::ptp::backend::{
    AssembleError, AttachedCamera, ExposureControls, PtpDome, PtpDomeConfig,
};
use paintdome::dome::ptp::client::{BusyRetry, ClientConfig, PtpClient, SessionId, Timeouts};
use paintdome::dome::ptp::codec::OperationCode;
use paintdome::dome::ptp::loopback::{Fault, LoopbackConfig, LoopbackTransport};
use paintdome::dome::ptp::ptpip::{PtpIpConfig, PtpIpTransport};
use paintdome::dome::ptp::ptpip_server::{PtpIpServer, ServerConfig};
use paintdome::dome::ptp::responder::CameraResponder;
use paintdome::dome::ptp::sim_camera::sim_responders;
use paintdome::dome::sim::{SimConfig, SimDome, SimScene};
use paintdome::dome::{CameraHealth, Dome, DomeError, ExposureSetting, ImageEncoding, Operation};
use paintdome::model::Paint;
use paintdome::plan::{CameraId, FlashId};
use paintdome::rig::{Rig, VendorProfile};

fn rig(profile: VendorProfile) -> Rig {
    let mut rig = Rig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml")).unwrap();
    for cam in &mut rig.cameras {
        cam.vendor_profile = profile;
        cam.usb.serial = format!("SIM-{:03}", cam.id);
    }
    rig
}

fn sim_config() -> SimConfig {
    SimConfig {
        seed: 7,
        resolution: (48, 36),
        supersample: 2,
        window_samples: [4, 3],
        ..SimConfig::default()
    }
}

/// A preset without its glitter lobes, so without the flakes that would realise them:
/// they take most of a scene's setup time.
fn paint() -> Paint {
    let preset = Paint::preset("specular-blue").unwrap();
    Paint {
        lobes: vec![*preset.gloss_lobe().unwrap()],
        flakes: None,
        ..preset
    }
}

fn client_config() -> ClientConfig {
    ClientConfig {
        session: SessionId::FIRST,
        timeouts: Timeouts {
            command: Duration::from_secs(5),
            data: Duration::from_secs(5),
            capture: Duration::from_secs(5),
            recovery: Duration::from_secs(1),
        },
        busy: BusyRetry::default(),
    }
}

fn loopback(camera: CameraResponder) -> LoopbackTransport {
    let config = LoopbackConfig {
        event_delay: Duration::from_millis(1),
        ..LoopbackConfig::default()
    };
    LoopbackTransport::new(camera, config)
}

/// Simulated cameras for every rig position, connected over the loopback, attached in
/// reverse order so that placing them depends on their serials.
async fn loopback_dome(rig: &Rig) -> PtpDome<LoopbackTransport> {
    let scene = Arc::new(SimScene::new(rig.clone(), &paint(), sim_config()));
    let mut attached = Vec::new();
    for camera in sim_responders(&scene, ExposureControls::for_profile)
        .into_iter()
        .rev()
    {
        let client = PtpClient::open(loopback(camera), client_config()).await.unwrap();
        attached.push(AttachedCamera::new(client));
    }
    let (dome, assembly) = PtpDome::assemble(rig, attached, PtpDomeConfig::default()).unwrap();
    assert!(
        assembly.missing.is_empty() && assembly.unknown_serials.is_empty(),
        "{assembly:?}"
    );
    dome
}

/// One shot as the capture engine drives it: set every camera's exposure, arm them, fire
/// one flash, fetch every frame. Returns (camera, bytes, encoding) per camera.
async fn shot(
    dome: &impl Dome,
    cameras: &[CameraId],
    setting: ExposureSetting,
    flash: FlashId,
) -> Vec<(CameraId, Vec<u8>, ImageEncoding)> {
    for (c, r) in cameras
        .iter()
        .zip(join_all(cameras.iter().map(|&c| dome.set_exposure(c, setting))).await)
    {
        assert_eq!(r.unwrap(), setting, "{c}: applied as asked");
    }
    for r in join_all(cameras.iter().map(|&c| dome.arm(c))).await {
        r.unwrap();
    }
    dome.fire_flash(flash).await.unwrap();
    let frames = join_all(cameras.iter().map(|&c| dome.fetch_frame(c))).await;
    cameras
        .iter()
        .zip(frames)
        .map(|(&c, f)| {
            let f = f.unwrap_or_else(|e| panic!("{c}: {e}"));
            assert_eq!((f.camera, f.flash, f.applied), (c, flash, setting));
            (c, f.bytes, f.encoding)
        })
        .collect()
}

/// Shots over several loops and flashes, with the flash camera also armed or not.
const SHOTS: [(usize, u16); 3] = [(0, 3), (3, 0), (1, 12)];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn loopback_ptp_dome_delivers_the_sim_domes_frames() {
    let rig = rig(VendorProfile::Nikon);
    let ptp = loopback_dome(&rig).await;
    let sim = SimDome::new(rig.clone(), &paint(), sim_config());
    let all: Vec<CameraId> = rig.cameras.iter().map(|c| CameraId(c.id)).collect();
    assert_eq!(all.len(), 13);
    let status = ptp.cameras();
    assert!(status.iter().all(|s| s.health == CameraHealth::Ok));
    assert_eq!(status[5].serial, "SIM-005");
    let mut brightest_by_loop = Vec::new();
    for (l, flash) in SHOTS {
        let setting = ExposureSetting::from_loop(&rig.loops[l]);
        let flash = FlashId(flash);
        let got = shot(&ptp, &all, setting, flash).await;
        let want = shot(&sim, &all, setting, flash).await;
        for ((c, a, ea), (_, b, eb)) in got.iter().zip(&want) {
            assert_eq!(ea, eb);
            assert!(a == b, "{c}, loop {l}, {flash}: frames differ");
        }
        // Frames differ between cameras: each camera rendered its own view, lit.
        assert_ne!(got[0].1, got[1].1);
        let brightest = got
            .iter()
            .map(|(_, bytes, _)| {
                let img = image::load_from_memory(bytes).unwrap().to_rgb8();
                img.pixels().flat_map(|p| p.0).max().unwrap_or(0)
            })
            .max();
        brightest_by_loop.push((l, brightest.unwrap_or(0)));
    }
    // FQ0 at ISO400 is far brighter than FQ2 at ISO50: the flash and gain reached the frames.
    let [(0, dark), (3, bright), _] = brightest_by_loop[..] else {
        panic!("{brightest_by_loop:?}");
    };
    assert!(bright > dark + 50, "{brightest_by_loop:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ptpip_ptp_dome_delivers_the_sim_domes_frames() {
    // Four cameras of the rig behind their own PTP/IP servers; the others are offline.
    let rig = rig(VendorProfile::Nikon);
    let scene = Arc::new(SimScene::new(rig.clone(), &paint(), sim_config()));
    let used = [0u16, 3, 7, 12];
    let mut servers = Vec::new();
    let mut attached = Vec::new();
    for (id, camera) in sim_responders(&scene, ExposureControls::for_profile)
        .into_iter()
        .enumerate()
    {
        if !used.contains(&(id as u16)) {
            continue;
        }
        let config = ServerConfig {
            lifetime: Duration::from_secs(60),
            ..ServerConfig::default()
        };
        let server = PtpIpServer::bind(camera, config).await.unwrap();
        let transport = PtpIpTransport::connect(server.local_addr(), PtpIpConfig::default())
            .await
            .unwrap();
        attached.push(AttachedCamera::new(
            PtpClient::open(transport, client_config()).await.unwrap(),
        ));
        servers.push(server);
    }
    let (ptp, assembly) = PtpDome::assemble(&rig, attached, PtpDomeConfig::default()).unwrap();
    assert_eq!(assembly.missing.len(), 9);
    let status = ptp.cameras();
    assert_eq!(status[1].health, CameraHealth::Offline);
    assert_eq!(status[3].health, CameraHealth::Ok);
    assert_eq!(
        ptp.arm(CameraId(1)).await,
        Err(DomeError::Disconnected { camera: CameraId(1) })
    );
    let sim = SimDome::new(rig.clone(), &paint(), sim_config());
    let cams: Vec<CameraId> = used.iter().map(|&c| CameraId(c)).collect();
    for (l, flash) in SHOTS {
        let setting = ExposureSetting::from_loop(&rig.loops[l]);
        let got = shot(&ptp, &cams, setting, FlashId(flash)).await;
        let want = shot(&sim, &cams, setting, FlashId(flash)).await;
        for ((c, a, _), (_, b, _)) in got.iter().zip(&want) {
            assert!(a == b, "{c}, loop {l}, flash {flash}: frames differ");
        }
    }
    // Every exposure was closed and every frame deleted from the cameras' cards.
    for server in &servers {
        assert_eq!(
            server.with_camera(|c| (c.object_count(), c.shutter_open())),
            (0, false)
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flash_camera_that_is_not_armed_still_fires() {
    // A retry of a shot arms only the cameras still missing their frame.
    let rig = rig(VendorProfile::Nikon);
    let ptp = loopback_dome(&rig).await;
    let sim = SimDome::new(rig.clone(), &paint(), sim_config());
    let setting = ExposureSetting::from_loop(&rig.loops[2]);
    let flash = FlashId(4);
    ptp.set_exposure(CameraId(4), setting).await.unwrap();
    sim.set_exposure(CameraId(4), setting).await.unwrap();
    let cams = [CameraId(2), CameraId(9)];
    let got = shot(&ptp, &cams, setting, flash).await;
    let want = shot(&sim, &cams, setting, flash).await;
    assert!(got.iter().zip(&want).all(|(a, b)| a.1 == b.1));
}

#[tokio::test]
async fn generic_profile_refuses_flash_quantities_it_cannot_set() {
    let rig = rig(VendorProfile::Generic);
    let dome = loopback_dome(&rig).await;
    let camera = CameraId(2);
    let dark = ExposureSetting::from_loop(&rig.loops[0]);
    assert_eq!(dark.flash_quantity, 2);
    let e = dome.set_exposure(camera, dark).await.unwrap_err();
    match &e {
        DomeError::Device {
            camera: c,
            operation: Operation::SetExposure,
            reason,
        } => {
            assert_eq!(*c, camera);
            assert!(reason.contains("generic") && reason.contains("FQ2"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    assert!(
        e.to_string().starts_with("camera C002: set exposure failed"),
        "{e}"
    );
    let full = ExposureSetting::from_loop(&rig.loops[3]);
    assert_eq!(full.flash_quantity, 0);
    assert_eq!(dome.set_exposure(camera, full).await.unwrap(), full);
}

#[tokio::test]
async fn devices_are_placed_by_serial() {
    let rig = rig(VendorProfile::Nikon);
    let scene = Arc::new(SimScene::new(rig.clone(), &paint(), sim_config()));
    let mut responders = sim_responders(&scene, ExposureControls::for_profile);
    let open = |c| async { PtpClient::open(loopback(c), client_config()).await.unwrap() };
    let stray = CameraResponder::new(Default::default());
    let c5 = responders.swap_remove(5);
    let c1 = responders.swap_remove(1);
    let attached = vec![
        // The USB serial takes precedence over the DeviceInfo's (SIM-005).
        AttachedCamera {
            usb_serial: Some("SIM-009".into()),
            client: open(c5).await,
        },
        AttachedCamera::new(open(c1).await),
        AttachedCamera::new(open(stray).await),
    ];
    let (dome, assembly) = PtpDome::assemble(&rig, attached, PtpDomeConfig::default()).unwrap();
    assert_eq!(assembly.unknown_serials, ["SIM00001"]);
    assert_eq!(assembly.missing.len(), 11);
    assert!(!assembly.missing.contains(&CameraId(1)) && !assembly.missing.contains(&CameraId(9)));
    let health: Vec<CameraHealth> = dome.cameras().into_iter().map(|s| s.health).collect();
    assert_eq!((&health[1], &health[9]), (&CameraHealth::Ok, &CameraHealth::Ok));
    assert_eq!(health[5], CameraHealth::Offline);

    let twice = vec![
        AttachedCamera::new(open(responders.swap_remove(0)).await),
        AttachedCamera {
            usb_serial: Some("SIM-000".into()),
            client: open(responders.swap_remove(0)).await,
        },
    ];
    assert!(matches!(
        PtpDome::assemble(&rig, twice, PtpDomeConfig::default()),
        Err(AssembleError::DuplicateSerial { serial }) if serial == "SIM-000"
    ));
    let unconnected = vec![AttachedCamera::new(PtpClient::new(
        loopback(responders.swap_remove(0)),
        client_config(),
    ))];
    assert!(matches!(
        PtpDome::assemble(&rig, unconnected, PtpDomeConfig::default()),
        Err(AssembleError::NoSerial { index: 0 })
    ));
}

#[tokio::test]
async fn failures_name_the_camera_and_reset_recovers() {
    let rig = rig(VendorProfile::Nikon);
    let scene = Arc::new(SimScene::new(rig.clone(), &paint(), sim_config()));
    let quick = ClientConfig {
        timeouts: Timeouts {
            command: Duration::from_millis(200),
            data: Duration::from_millis(200),
            capture: Duration::from_millis(300),
            recovery: Duration::from_millis(200),
        },
        ..client_config()
    };
    let mut attached = Vec::new();
    for camera in sim_responders(&scene, ExposureControls::for_profile) {
        let client = PtpClient::open(loopback(camera), quick.clone()).await.unwrap();
        attached.push(AttachedCamera::new(client));
    }
    // Camera 3 will not answer its TerminateOpenCapture.
    attached[3].client.transport_mut().inject(
        Some(OperationCode::TERMINATE_OPEN_CAPTURE),
        Fault::NoResponse,
        1,
    );
    let (dome, _) = PtpDome::assemble(&rig, attached, PtpDomeConfig::default()).unwrap();
    let setting = ExposureSetting::from_loop(&rig.loops[1]);
    let (c3, c4) = (CameraId(3), CameraId(4));
    assert!(matches!(
        dome.arm(c3).await,
        Err(DomeError::Device { camera, reason, .. }) if camera == c3 && reason == "no exposure set"
    ));
    assert_eq!(
        dome.fetch_frame(c3).await,
        Err(DomeError::NotArmed { camera: c3 })
    );
    for c in [c3, c4] {
        dome.set_exposure(c, setting).await.unwrap();
        dome.arm(c).await.unwrap();
    }
    dome.fire_flash(FlashId(4)).await.unwrap();
    assert_eq!(
        dome.fetch_frame(c3).await,
        Err(DomeError::Timeout {
            camera: c3,
            operation: Operation::FetchFrame
        })
    );
    assert!(matches!(dome.cameras()[3].health, CameraHealth::Degraded { .. }));
    let own = dome.fetch_frame(c4).await.unwrap();
    assert_eq!((own.camera, own.flash), (c4, FlashId(4)));
    dome.reset(c3).await.unwrap();
    assert_eq!(dome.cameras()[3].health, CameraHealth::Ok);
    // After the reset the camera takes the next shot normally.
    for c in [c3, c4] {
        dome.set_exposure(c, setting).await.unwrap();
        dome.arm(c).await.unwrap();
    }
    dome.fire_flash(FlashId(3)).await.unwrap();
    for c in [c3, c4] {
        assert_eq!(dome.fetch_frame(c).await.unwrap().flash, FlashId(3));
    }
    // Two flashes into one open exposure cannot be one frame.
    for c in [c3, c4] {
        dome.arm(c).await.unwrap();
    }
    dome.fire_flash(FlashId(3)).await.unwrap();
    dome.fire_flash(FlashId(4)).await.unwrap();
    assert_eq!(
        dome.fetch_frame(c3).await.unwrap().flash,
        FlashId(3),
        "its own flash closed it"
    );
    let e = dome.fetch_frame(c4).await.unwrap_err();
    assert!(e.to_string().contains("camera C004"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dark_exposures_match_the_sim_domes() {
    // Geometric calibration's exposures: every camera armed, no flash, frames of darkness.
    let rig = rig(VendorProfile::CanonPowershot);
    let ptp = loopback_dome(&rig).await;
    let sim = SimDome::new(rig.clone(), &paint(), sim_config());
    let cams = [CameraId(0), CameraId(5), CameraId(11)];
    let setting = ExposureSetting::from_loop(&rig.loops[3]);
    let frames = [
        dark_shot(&ptp, &cams, setting).await,
        dark_shot(&sim, &cams, setting).await,
    ];
    for ((c, a), (_, b)) in frames[0].iter().zip(&frames[1]) {
        assert!(a == b, "{c}: dark frames differ");
    }
    // A flash during a dark exposure cannot be a dark frame.
    for &c in &cams {
        ptp.arm(c).await.unwrap();
    }
    ptp.fire_flash(FlashId(5)).await.unwrap();
    ptp.expose_dark().await.unwrap();
    let e = ptp.fetch_frame(CameraId(0)).await.unwrap_err();
    assert!(e.to_string().contains("dark exposure"), "{e}");
    eprintln!(
        "dark frames of {} cameras identical to the sim dome's",
        cams.len()
    );
}

/// One dark exposure through the Dome trait, as the LED capture takes it.
async fn dark_shot(
    dome: &impl Dome,
    cameras: &[CameraId],
    setting: ExposureSetting,
) -> Vec<(CameraId, Vec<u8>)> {
    for &c in cameras {
        dome.set_exposure(c, setting).await.unwrap();
        dome.arm(c).await.unwrap();
    }
    dome.expose_dark().await.unwrap();
    let mut out = Vec::new();
    for &c in cameras {
        let f = dome.fetch_frame(c).await.unwrap_or_else(|e| panic!("{c}: {e}"));
        assert_eq!(f.flash, FlashId::NONE);
        out.push((c, f.bytes));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trigger_skew_names_the_slow_camera() {
    let rig = rig(VendorProfile::Nikon);
    let scene = Arc::new(SimScene::new(rig.clone(), &paint(), sim_config()));
    let mut attached = Vec::new();
    for camera in sim_responders(&scene, ExposureControls::for_profile) {
        let client = PtpClient::open(loopback(camera), client_config()).await.unwrap();
        attached.push(AttachedCamera::new(client));
    }
    // Camera 5 confirms its open capture 250 ms late.
    let delay = Duration::from_millis(250);
    attached[5].client.transport_mut().inject(
        Some(OperationCode::INITIATE_OPEN_CAPTURE),
        Fault::Delay(delay),
        1,
    );
    let (dome, _) = PtpDome::assemble(&rig, attached, PtpDomeConfig::default()).unwrap();
    let cameras: Vec<CameraId> = rig.cameras.iter().map(|c| CameraId(c.id)).collect();
    let setting = ExposureSetting::from_loop(&rig.loops[0]);
    for r in join_all(cameras.iter().map(|&c| dome.set_exposure(c, setting))).await {
        r.unwrap();
    }
    for r in join_all(cameras.iter().map(|&c| dome.arm(c))).await {
        r.unwrap();
    }
    dome.fire_flash(FlashId(2)).await.unwrap();
    let skew = dome.last_trigger_skew().expect("a shot fired");
    eprintln!("slow camera C005: {skew:?}");
    assert_eq!(skew.flash, FlashId(2));
    assert_eq!(skew.armed, cameras.len());
    assert_eq!(skew.latest, Some(CameraId(5)), "the delayed camera is the latest");
    assert_ne!(skew.earliest, Some(CameraId(5)));
    assert!(skew.arm_spread >= delay, "{:?} < {delay:?}", skew.arm_spread);
    // The next shot, without the delay: the spread is the loopback's own, below it.
    for r in join_all(cameras.iter().map(|&c| dome.fetch_frame(c))).await {
        r.unwrap();
    }
    for r in join_all(cameras.iter().map(|&c| dome.arm(c))).await {
        r.unwrap();
    }
    dome.fire_flash(FlashId(0)).await.unwrap();
    let quick = dome.last_trigger_skew().unwrap();
    eprintln!("no delay: {quick:?}");
    assert!(quick.arm_spread < skew.arm_spread, "{quick:?}");
    let summary = dome.trigger_skew_summary();
    eprintln!("summary: {summary:?}");
    assert_eq!(summary.shots, 2);
    assert_eq!(summary.max_arm_spread, skew.arm_spread);
    assert_eq!(summary.max_arm_spread_latest, Some(CameraId(5)));
    assert_eq!(dome.trigger_skews(), vec![skew, quick]);
}
