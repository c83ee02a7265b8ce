//! Backend selection: a mini-rig capture session whose manifest names simulated PTP
//! cameras (in-memory transport with faults injected, and PTP/IP on 127.0.0.1), run by the
//! capture engine on the dome [`capture::dome_for`] opens, writes frames byte-identical to
//! the session of the simulated dome; its manifest round-trips, so a resume rebuilds the
//! same backend.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, RunOutcome, Session, SessionDome,
};
use paintdome::dome::Dome;
use paintdome::dome::ptp::spec::{FaultKind, InjectedFault, PtpBackendSpec};
use paintdome::rig::Rig;

const RES: [u32; 2] = [24, 18];
const SEED: u64 = 3;
const PAINT: &str = "specular-blue";

fn mini_rig() -> Rig {
    let mut rig = Rig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/mini-dome.toml")).unwrap();
    // Serials as the cameras would report them; the rig's profile (canon-powershot) stays.
    for cam in &mut rig.cameras {
        cam.usb.serial = format!("G9-{:03}", cam.id);
    }
    rig
}

/// Captures a whole session with `backend` into `dir`; returns its frames by relative path.
fn capture(dir: &Path, backend: BackendSpec) -> BTreeMap<PathBuf, Vec<u8>> {
    let manifest = capture::new_manifest(
        mini_rig(),
        PAINT,
        "backend test",
        backend,
        CameraFailurePolicy::Stop,
    );
    let session = Session::create(dir, manifest).unwrap();
    // Read back as a reader does: the session's writer (this one) holds its lock.
    let reread = capture::session::read_manifest(dir).unwrap();
    assert_eq!(
        reread.backend, session.manifest.backend,
        "the manifest round-trips"
    );
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let t = std::time::Instant::now();
    let outcome = runtime.block_on(async {
        let dome = Arc::new(capture::dome_for(&session.manifest).await.unwrap());
        if let SessionDome::Ptp(ptp) = dome.as_ref() {
            assert!(
                ptp.cameras()
                    .iter()
                    .all(|c| c.health == paintdome::dome::CameraHealth::Ok)
            );
        }
        let settings = capture::settings_for(&session.manifest);
        CaptureEngine::new(
            dome,
            Arc::new(DiskStorage::new()),
            session,
            settings,
            CaptureControl::default(),
        )
        .run()
        .await
    });
    assert!(matches!(outcome, Ok(RunOutcome::Complete)), "{outcome:?}");
    eprintln!(
        "{}: captured in {:.1} s",
        dir.display(),
        t.elapsed().as_secs_f64()
    );
    let frames_dir = dir.join(capture::session::FRAMES_DIR);
    let mut frames = BTreeMap::new();
    let mut stack = vec![frames_dir.clone()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(&frames_dir).unwrap().to_path_buf();
                frames.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    frames
}

#[test]
fn ptp_sim_sessions_write_the_sim_domes_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = capture(
        &tmp.path().join("sim"),
        BackendSpec::Sim {
            seed: SEED,
            resolution: RES,
            supersample: 1,
        },
    );
    let plan_frames = 4 * 13 * 13;
    assert_eq!(sim.len(), plan_frames);
    let faults = vec![
        InjectedFault {
            operation: None,
            fault: FaultKind::Busy,
            count: 3,
        },
        InjectedFault {
            operation: Some(0x1008), // GetObjectInfo
            fault: FaultKind::Busy,
            count: 2,
        },
        InjectedFault {
            operation: Some(0x1016), // SetDevicePropValue
            fault: FaultKind::DuplicateResponse,
            count: 1,
        },
    ];
    let backends = [
        (
            "ptp-loopback",
            PtpBackendSpec::SimLoopback {
                seed: SEED,
                resolution: RES,
                supersample: 1,
                faults,
            },
        ),
        (
            "ptp-ptpip",
            PtpBackendSpec::SimPtpIp {
                seed: SEED,
                resolution: RES,
                supersample: 1,
            },
        ),
    ];
    for (name, ptp) in backends {
        let got = capture(&tmp.path().join(name), BackendSpec::Ptp { ptp });
        assert_eq!(got.len(), plan_frames, "{name}");
        let differing: Vec<_> = sim
            .iter()
            .filter(|(p, b)| got.get(*p) != Some(*b))
            .map(|(p, _)| p)
            .collect();
        eprintln!(
            "{name}: {} frames, {} differ from the sim dome's",
            got.len(),
            differing.len()
        );
        assert!(differing.is_empty(), "{name}: {differing:?}");
    }
}

#[test]
fn backend_spec_reads_from_a_manifest() {
    let toml = r#"
        kind = "ptp"
        [ptp]
        transport = "sim-loopback"
        seed = 1
        resolution = [32, 24]
        supersample = 1
        faults = [{ operation = 0x1009, fault = { stall-data = { after = 100 } }, count = 1 }]
    "#;
    let spec: BackendSpec = toml::from_str(toml).unwrap();
    let BackendSpec::Ptp {
        ptp: PtpBackendSpec::SimLoopback { faults, .. },
    } = &spec
    else {
        panic!("{spec:?}");
    };
    assert_eq!(faults[0].fault, FaultKind::StallData { after: 100 });
    for toml in [
        "kind = \"ptp\"\n[ptp]\ntransport = \"usb\"\n",
        "kind = \"ptp\"\n[ptp]\ntransport = \"ptpip\"\naddresses = [\"192.168.1.20:15740\"]\n",
    ] {
        let spec: BackendSpec = toml::from_str(toml).unwrap();
        let back: BackendSpec = toml::from_str(&toml::to_string(&spec).unwrap()).unwrap();
        assert_eq!(back, spec);
    }
    let unknown = "kind = \"ptp\"\n[ptp]\ntransport = \"firewire\"\n";
    let e = toml::from_str::<BackendSpec>(unknown).unwrap_err().to_string();
    assert!(e.contains("firewire"), "{e}");
}
