//! PTP/IP end to end on the loopback interface: the session client over
//! [`PtpIpTransport`] against [`PtpIpServer`], with faults injected by the server; and,
//! where Debian's `gphoto2` is installed, libgphoto2 against the same server.

use std::net::SocketAddr;
use std::time::Duration;

use paintdome::dome::ptp::client::{
    BusyRetry, ClientConfig, Phase, PtpClient, PtpError, SessionId, Timeouts,
};
use paintdome::dome::ptp::codec::{
    DataType, EventCode, ObjectFormat, ObjectHandle, OperationCode, PropValue, PropertyCode, ResponseCode,
    StorageId, TransactionId,
};
use paintdome::dome::ptp::ptpip::{PacketError, PtpIpConfig, PtpIpTransport};
use paintdome::dome::ptp::ptpip_server::{PtpIpServer, ServerConfig, ServerFault, ServerLog};
use paintdome::dome::ptp::responder::{
    CameraResponder, CameraSpec, Exposure, FrameSource, PatternFrames, STORAGE, image_bytes,
};
use paintdome::dome::ptp::transport::{PtpTransport, TransportError};

/// Serves a neutral camera on 127.0.0.1:`PAINTDOME_PTPIP_PORT` (default 15740) for
/// `PAINTDOME_PTPIP_SECONDS` (default 60), for trying gphoto2 by hand:
/// `cargo test --test ptp ip::serve_for_manual_interop -- --ignored --nocapture`, then
/// `gphoto2 --port ptpip:127.0.0.1 --summary` (another port: `ptpip:127.0.0.1:P:P`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "serves until its lifetime ends; run by hand"]
async fn serve_for_manual_interop() {
    let env = |k: &str, d: u64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let port = env("PAINTDOME_PTPIP_PORT", 15740) as u16;
    let seconds = env("PAINTDOME_PTPIP_SECONDS", 60);
    let config = ServerConfig {
        lifetime: Duration::from_secs(seconds),
        ..ServerConfig::default()
    };
    let mut camera = CameraResponder::new(CameraSpec::default());
    camera.add_object("PRELOAD.JPG", image_bytes(ObjectHandle(77), 300_000));
    let mut server = PtpIpServer::bind_to(SocketAddr::from(([127, 0, 0, 1], port)), camera, config)
        .await
        .unwrap();
    println!("serving on {} for {seconds} s", server.local_addr());
    server.finished().await;
    for entry in server.log() {
        println!("{entry:?}");
    }
}

fn config() -> ClientConfig {
    ClientConfig {
        session: SessionId::FIRST,
        timeouts: Timeouts {
            command: Duration::from_millis(400),
            data: Duration::from_millis(400),
            capture: Duration::from_millis(800),
            recovery: Duration::from_millis(400),
        },
        busy: BusyRetry {
            attempts: 4,
            first_delay: Duration::from_millis(5),
            max_delay: Duration::from_millis(20),
        },
    }
}

fn server_config() -> ServerConfig {
    ServerConfig {
        data_packet_size: 64 * 1024,
        // Every test server stops itself, whatever the test does.
        lifetime: Duration::from_secs(30),
        ..ServerConfig::default()
    }
}

async fn serve(image_len: usize) -> PtpIpServer {
    let spec = CameraSpec {
        image_len,
        ..CameraSpec::default()
    };
    PtpIpServer::bind(CameraResponder::new(spec), server_config())
        .await
        .expect("bind on 127.0.0.1")
}

async fn connect(server: &PtpIpServer) -> PtpClient<PtpIpTransport> {
    let transport = PtpIpTransport::connect(server.local_addr(), PtpIpConfig::default())
        .await
        .expect("PTP/IP handshake");
    PtpClient::open(transport, config()).await.expect("session opens")
}

fn tids(server: &PtpIpServer) -> Vec<(OperationCode, u32)> {
    server.commands().into_iter().map(|(op, t)| (op, t.0)).collect()
}

const OPEN: OperationCode = OperationCode::OPEN_SESSION;
const CLOSE: OperationCode = OperationCode::CLOSE_SESSION;
const INFO: OperationCode = OperationCode::GET_DEVICE_INFO;
const IDS: OperationCode = OperationCode::GET_STORAGE_IDS;
const SINFO: OperationCode = OperationCode::GET_STORAGE_INFO;
const GET: OperationCode = OperationCode::GET_OBJECT;

#[tokio::test]
async fn full_session_over_tcp() {
    let server = serve(1000).await;
    let a = server.with_camera(|c| c.add_object("A.JPG", vec![1, 2, 3]));
    let b = server.with_camera(|c| c.add_object("B.JPG", image_bytes(ObjectHandle(9), 40_000)));
    let mut client = connect(&server).await;
    let who = client.transport().responder().clone();
    assert_eq!(who.name, "paintdome camera");
    assert_eq!(who.connection, 1);
    let info = client.device_info().unwrap();
    assert_eq!(info.vendor_extension_id, 0, "neutral vendor");
    assert_eq!(info.manufacturer, "paintdome");

    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    assert_eq!(
        client.storage_info(STORAGE).await.unwrap().volume_label,
        "PAINTDOME"
    );
    assert_eq!(client.object_handles(StorageId::ALL, None).await.unwrap(), [a, b]);
    assert_eq!(client.object_info(b).await.unwrap().filename, "B.JPG");
    assert_eq!(client.get_object(a).await.unwrap(), [1, 2, 3]);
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
    // A data-out phase: StartData and EndData from the host.
    let iso = PropertyCode::EXPOSURE_INDEX;
    client
        .set_device_prop_value(iso, &PropValue::UInt16(400))
        .await
        .unwrap();
    assert_eq!(
        client.device_prop_value(iso, DataType::UInt16).await.unwrap(),
        PropValue::UInt16(400)
    );
    assert_eq!(
        client.set_device_prop_value(iso, &PropValue::UInt16(123)).await,
        Err(PtpError::Response {
            operation: OperationCode::SET_DEVICE_PROP_VALUE,
            code: ResponseCode::INVALID_DEVICE_PROP_VALUE
        })
    );
    client.close().await.unwrap();
    assert_eq!(server.with_camera(|c| c.session()), None);
    use OperationCode as O;
    let expected = [
        (OPEN, 0),
        (INFO, 1),
        (IDS, 2),
        (SINFO, 3),
        (O::GET_OBJECT_HANDLES, 4),
        (O::GET_OBJECT_INFO, 5),
        (GET, 6),
        (GET, 7),
        (O::DELETE_OBJECT, 8),
        (O::GET_OBJECT_HANDLES, 9),
        (O::SET_DEVICE_PROP_VALUE, 10),
        (O::GET_DEVICE_PROP_VALUE, 11),
        (O::SET_DEVICE_PROP_VALUE, 12),
        (CLOSE, 13),
    ];
    assert_eq!(tids(&server), expected);
}

#[tokio::test]
async fn captures_report_object_added_then_capture_complete_on_the_event_connection() {
    let len = 30_000;
    let server = serve(len).await;
    let mut client = connect(&server).await;
    let capture = client.capture().await.unwrap();
    assert_eq!(capture.transaction, TransactionId(2));
    assert_eq!(capture.objects.len(), 1);
    let handle = capture.objects[0];
    assert_eq!(
        client.object_info(handle).await.unwrap().compressed_size,
        len as u32
    );
    assert_eq!(client.get_object(handle).await.unwrap(), image_bytes(handle, len));

    // An open capture: nothing until TerminateOpenCapture, then the events name the opener.
    let open = client.initiate_open_capture().await.unwrap();
    assert!(server.with_camera(|c| c.shutter_open()));
    let early = client.next_event(Duration::from_millis(100)).await;
    assert!(matches!(early, Err(PtpError::Timeout { .. })), "{early:?}");
    client.terminate_open_capture(open).await.unwrap();
    let closed = client.wait_for_capture(open).await.unwrap();
    assert_eq!(closed.objects.len(), 1);
    assert_ne!(closed.objects[0], handle);

    // Events raised meanwhile are collected on the way.
    let iso = PropertyCode::EXPOSURE_INDEX;
    client
        .set_device_prop_value(iso, &PropValue::UInt16(200))
        .await
        .unwrap();
    let third = client.capture().await.unwrap();
    let codes: Vec<EventCode> = third.other_events.iter().map(|e| e.code).collect();
    assert_eq!(codes, [EventCode::DEVICE_PROP_CHANGED]);
}

#[tokio::test]
async fn multi_megabyte_object_streams_in_packets() {
    let server = serve(100).await;
    let len = 6 * 1024 * 1024 + 12_345;
    let bytes = image_bytes(ObjectHandle(3), len);
    let handle = server.with_camera(|c| c.add_object("BIG.JPG", bytes.clone()));
    let mut client = connect(&server).await;
    let mut got = Vec::with_capacity(len);
    let mut chunks = 0usize;
    let mut sink = |c: &[u8]| {
        chunks += 1;
        got.extend_from_slice(c);
    };
    let n = client.get_object_into(handle, &mut sink).await.unwrap();
    assert_eq!(n, len as u64);
    assert!(got == bytes, "content of {len} bytes");
    assert_eq!(chunks, len.div_ceil(64 * 1024), "one chunk per Data packet");
    // The phase ended cleanly: the next transaction needs no recovery.
    assert!(!client.needs_recovery());
    client.storage_ids().await.unwrap();
    assert!(!server.log().iter().any(|e| matches!(e, ServerLog::Cancel(_))));
}

#[tokio::test]
async fn busy_is_retried_as_new_transactions() {
    let server = serve(100).await;
    server.inject(Some(IDS), ServerFault::Busy, 3);
    let mut client = connect(&server).await;
    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    assert_eq!(tids(&server)[2..], [(IDS, 2), (IDS, 3), (IDS, 4), (IDS, 5)]);
    server.inject(Some(IDS), ServerFault::Busy, 4);
    assert_eq!(
        client.storage_ids().await,
        Err(PtpError::Busy {
            operation: IDS,
            attempts: 4
        })
    );
    assert!(!client.needs_recovery(), "a busy answer finishes its transaction");
    client.storage_ids().await.unwrap();
}

#[tokio::test]
async fn silent_device_times_out_then_is_cancelled_and_reopened() {
    let server = serve(100).await;
    server.inject(Some(SINFO), ServerFault::NoResponse, 1);
    let mut client = connect(&server).await;
    let start = tokio::time::Instant::now();
    assert_eq!(
        client.storage_info(STORAGE).await,
        Err(PtpError::Timeout {
            operation: SINFO,
            phase: Phase::Response
        })
    );
    assert!(start.elapsed() >= config().timeouts.command);
    assert!(client.needs_recovery());
    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    let log = server.log();
    let after: Vec<&ServerLog> = log
        .iter()
        .skip_while(|e| **e != ServerLog::Command(SINFO, TransactionId(2)))
        .collect();
    assert_eq!(
        after[1..],
        [
            &ServerLog::Cancel(TransactionId(2)),
            &ServerLog::Command(CLOSE, TransactionId(3)),
            &ServerLog::Command(OPEN, TransactionId(0)),
            &ServerLog::Command(IDS, TransactionId(1)),
        ]
    );
}

#[tokio::test]
async fn stalled_data_phase_is_drained_cancelled_and_the_session_reopened() {
    let server = serve(100).await;
    let len = 3 * 1024 * 1024;
    let bytes = image_bytes(ObjectHandle(5), len);
    let handle = server.with_camera(|c| c.add_object("X.JPG", bytes.clone()));
    let stall = Duration::from_secs(20);
    server.inject(
        Some(GET),
        ServerFault::StallData {
            after: 1024 * 1024,
            stall,
        },
        1,
    );
    let mut client = connect(&server).await;
    let start = tokio::time::Instant::now();
    assert_eq!(
        client.get_object(handle).await,
        Err(PtpError::Timeout {
            operation: GET,
            phase: Phase::DataIn
        })
    );
    // The retry drains, cancels (which cuts the stall short), closes and reopens.
    assert!(client.get_object(handle).await.unwrap() == bytes);
    assert!(start.elapsed() < stall / 4, "{:?}", start.elapsed());
    let log = server.log();
    assert!(log.contains(&ServerLog::Cancel(TransactionId(2))), "{log:?}");
    assert_eq!(
        tids(&server)[2..],
        [(GET, 2), (CLOSE, 3), (OPEN, 0), (GET, 1)],
        "the TransactionCanceled answer was skipped as stale"
    );
}

#[tokio::test]
async fn abandoned_transfer_tail_is_skipped_by_its_transaction() {
    // The caller drops the future mid-phase; the framing survives, and the next
    // transaction recovers and reads cleanly.
    let server = serve(100).await;
    let len = 2 * 1024 * 1024;
    let handle = server.with_camera(|c| c.add_object("X.JPG", vec![7; len]));
    server.inject(
        Some(GET),
        ServerFault::StallData {
            after: 100_000,
            stall: Duration::from_millis(150),
        },
        1,
    );
    let mut client = connect(&server).await;
    let abandoned = tokio::time::timeout(Duration::from_millis(50), client.get_object(handle)).await;
    assert!(abandoned.is_err());
    assert!(client.needs_recovery());
    assert_eq!(client.get_object(handle).await.unwrap().len(), len);
    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
}

#[tokio::test]
async fn duplicate_and_shifted_responses() {
    let server = serve(100).await;
    server.inject(Some(IDS), ServerFault::DuplicateResponse, 1);
    let mut client = connect(&server).await;
    client.storage_ids().await.unwrap();
    assert_eq!(client.storage_info(STORAGE).await.unwrap().storage_type, 4);
    assert!(!client.needs_recovery(), "the stale copy was skipped");

    server.inject(Some(IDS), ServerFault::ShiftTransaction(5), 1);
    assert_eq!(
        client.storage_ids().await,
        Err(PtpError::TransactionMismatch {
            operation: IDS,
            expected: TransactionId(4),
            found: TransactionId(9)
        })
    );
    assert!(client.needs_recovery());
    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    assert_eq!(
        client.next_transaction(),
        TransactionId(2),
        "restarted after OpenSession"
    );
}

#[tokio::test]
async fn malformed_packets_are_typed_errors_and_recovered_from() {
    let server = serve(100).await;
    server.inject(Some(IDS), ServerFault::UnknownPacket, 1);
    server.inject(Some(SINFO), ServerFault::TruncatedResponse, 1);
    let mut client = connect(&server).await;
    assert_eq!(
        client.storage_ids().await,
        Err(PtpError::Transport {
            operation: IDS,
            phase: Phase::Response,
            source: TransportError::Packet(PacketError::UnknownType { code: 0x77 })
        })
    );
    assert_eq!(client.storage_ids().await.unwrap(), [STORAGE]);
    let truncated = client.storage_info(STORAGE).await;
    assert!(
        matches!(
            truncated,
            Err(PtpError::Transport {
                source: TransportError::Packet(PacketError::BadPayloadLength { .. }),
                ..
            })
        ),
        "{truncated:?}"
    );
    assert_eq!(
        client.storage_info(STORAGE).await.unwrap().volume_label,
        "PAINTDOME"
    );
}

#[tokio::test]
async fn capture_without_completion_times_out_on_the_event_phase() {
    let server = serve(100).await;
    server.inject(
        Some(OperationCode::INITIATE_CAPTURE),
        ServerFault::DropCaptureComplete,
        1,
    );
    let mut client = connect(&server).await;
    assert_eq!(
        client.capture().await,
        Err(PtpError::Timeout {
            operation: OperationCode::INITIATE_CAPTURE,
            phase: Phase::Event
        })
    );
    assert!(!client.needs_recovery(), "the command connection is in step");
    client.storage_ids().await.unwrap();
}

#[tokio::test]
async fn reset_reconnects_and_ends_the_device_session() {
    let server = serve(100).await;
    let client = connect(&server).await;
    assert!(server.with_camera(|c| c.session()).is_some());
    let mut transport = client.into_transport();
    transport.reset(Duration::from_secs(2)).await.unwrap();
    assert_eq!(transport.responder().connection, 2);
    assert_eq!(
        server.with_camera(|c| c.session()),
        None,
        "the new link closed the old session"
    );
    let mut client = PtpClient::open(transport, config()).await.unwrap();
    client.storage_ids().await.unwrap();
    let connects: Vec<ServerLog> = server
        .log()
        .into_iter()
        .filter(|e| matches!(e, ServerLog::Connected(_)))
        .collect();
    assert_eq!(connects, [ServerLog::Connected(1), ServerLog::Connected(2)]);
}

/// A listener that answers each connection with `reply` (raw bytes) after its first read.
async fn fake_responder(reply: Vec<u8>) -> SocketAddr {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        let deadline = tokio::time::sleep(Duration::from_secs(10));
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                _ = &mut deadline => return,
                Ok((mut s, _)) = listener.accept() => {
                    let reply = reply.clone();
                    tokio::spawn(async move {
                        let mut buf = [0u8; 256];
                        let _ = s.read(&mut buf).await;
                        let _ = s.write_all(&reply).await;
                        tokio::time::sleep(Duration::from_secs(3)).await;
                    });
                }
            }
        }
    });
    addr
}

#[tokio::test]
async fn handshake_failures_are_typed() {
    let quick = PtpIpConfig {
        handshake_timeout: Duration::from_millis(200),
        ..PtpIpConfig::default()
    };
    let refused = fake_responder(vec![12, 0, 0, 0, 5, 0, 0, 0, 0x1F, 0x20, 0, 0]).await;
    let r = PtpIpTransport::connect(refused, quick.clone()).await.map(drop);
    assert!(
        matches!(r, Err(TransportError::Refused(ref why)) if why.contains("0x201f")),
        "{r:?}"
    );

    let silent = fake_responder(Vec::new()).await;
    let start = tokio::time::Instant::now();
    let r = PtpIpTransport::connect(silent, quick.clone()).await.map(drop);
    assert_eq!(r, Err(TransportError::Timeout));
    assert!(start.elapsed() < Duration::from_secs(1));

    // An InitCommandAck whose name has no NUL.
    let mut ack = vec![0u8; 8];
    ack.extend_from_slice(&1u32.to_le_bytes());
    ack.extend_from_slice(&[0; 16]);
    ack.extend_from_slice(&[b'x', 0]);
    let len = ack.len() as u32;
    ack[..4].copy_from_slice(&len.to_le_bytes());
    ack[4..8].copy_from_slice(&2u32.to_le_bytes());
    let bad = fake_responder(ack).await;
    let r = PtpIpTransport::connect(bad, quick.clone()).await.map(drop);
    assert!(
        matches!(r, Err(TransportError::Packet(PacketError::BadName { .. }))),
        "{r:?}"
    );

    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let r = PtpIpTransport::connect(closed, quick).await.map(drop);
    assert!(matches!(r, Err(TransportError::Io(_))), "nothing listens: {r:?}");
}

#[tokio::test]
async fn server_stops_itself_after_its_lifetime() {
    let config = ServerConfig {
        lifetime: Duration::from_millis(150),
        ..ServerConfig::default()
    };
    let mut server = PtpIpServer::bind(CameraResponder::new(CameraSpec::default()), config)
        .await
        .unwrap();
    let addr = server.local_addr();
    assert!(server.is_running());
    tokio::time::timeout(Duration::from_secs(5), server.finished())
        .await
        .unwrap();
    assert!(!server.is_running());
    let quick = PtpIpConfig {
        handshake_timeout: Duration::from_millis(200),
        ..PtpIpConfig::default()
    };
    assert!(PtpIpTransport::connect(addr, quick).await.is_err());
}

/// Every frame the camera rendered, as it served it.
#[derive(Clone, Default)]
struct Served(std::sync::Arc<std::sync::Mutex<Vec<Vec<u8>>>>);

impl FrameSource for Served {
    fn format(&self) -> ObjectFormat {
        ObjectFormat::EXIF_JPEG
    }

    fn render(&mut self, exposure: &Exposure) -> Result<Vec<u8>, String> {
        let bytes = PatternFrames { len: 50_000 }.render(exposure)?;
        self.0.lock().unwrap().push(bytes.clone());
        Ok(bytes)
    }
}

/// Whether Debian's `gphoto2` runs here. CI installs it and sets
/// `PAINTDOME_REQUIRE_GPHOTO2=1`, so that there the interoperability test cannot be skipped.
fn gphoto2_installed() -> bool {
    let found = std::process::Command::new("gphoto2")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !found && std::env::var_os("PAINTDOME_REQUIRE_GPHOTO2").is_some() {
        panic!("PAINTDOME_REQUIRE_GPHOTO2 is set but gphoto2 is not installed");
    }
    found
}

/// libgphoto2 against the server, if Debian's `gphoto2` is installed: summary, file
/// listing, download, capture with download (compared byte for byte with what the camera
/// served) and delete, and a property set. The port is given twice
/// (`ptpip:HOST:CMDPORT:EVENTPORT`): libgphoto2's `ptp_ptpip_connect` opens the event
/// connection on 15740 unless told otherwise.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gphoto2_interoperates_if_installed() {
    if !gphoto2_installed() {
        eprintln!("gphoto2 is not installed: skipping the interoperability check");
        return;
    }
    let served = Served::default();
    let mut camera = CameraResponder::new(CameraSpec::default()).with_frames(Box::new(served.clone()));
    let preload = image_bytes(ObjectHandle(77), 300_000);
    camera.add_object("PRELOAD.JPG", preload.clone());
    let server = PtpIpServer::bind(camera, server_config()).await.unwrap();
    // libgphoto2 2.5.30 sends events to 15740 unless a second port is given.
    let port = format!("ptpip:127.0.0.1:{0}:{0}", server.local_addr().port());
    let home = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let mut cmd = std::process::Command::new("gphoto2");
        cmd.arg("--port").arg(&port).args(args);
        cmd.env("HOME", home.path()).current_dir(work.path());
        async move {
            tokio::task::spawn_blocking(move || run_bounded(cmd, Duration::from_secs(30)))
                .await
                .unwrap()
        }
    };
    let version = std::process::Command::new("gphoto2")
        .arg("--version")
        .output()
        .unwrap();
    let version = String::from_utf8_lossy(&version.stdout);
    eprintln!("{}", version.lines().next().unwrap_or_default());
    let summary = run(&["--summary"]).await;
    assert!(summary.contains("Manufacturer: paintdome"), "{summary}");
    assert!(summary.contains("Serial Number: SIM00001"), "{summary}");
    let files = run(&["--list-files"]).await;
    assert!(files.contains("PRELOAD.JPG"), "{files}");
    run(&["--get-file", "1"]).await;
    assert!(std::fs::read(work.path().join("PRELOAD.JPG")).unwrap() == preload);
    let captured = run(&["--capture-image-and-download", "--filename", "cap.jpg"]).await;
    assert!(captured.contains("IMG_0001.JPG"), "{captured}");
    let cap = std::fs::read(work.path().join("cap.jpg")).unwrap();
    let frames = served.0.lock().unwrap().clone();
    assert_eq!(frames.len(), 1, "the camera rendered one capture");
    assert_eq!(cap.len(), frames[0].len());
    assert!(
        cap == frames[0],
        "the downloaded capture differs from the served object"
    );
    eprintln!("gphoto2 downloaded the {}-byte capture intact", cap.len());
    assert_eq!(
        server.with_camera(|c| c.object_count()),
        1,
        "gphoto2 deleted the capture"
    );
    run(&["--set-config-value", "/main/other/500f=400"]).await;
    let iso = server.with_camera(|c| c.prop(PropertyCode::EXPOSURE_INDEX).unwrap().current.clone());
    assert_eq!(iso, PropValue::UInt16(400));
}

/// Runs a command, killing it after `limit`; returns stdout and stderr.
fn run_bounded(mut cmd: std::process::Command, limit: Duration) -> String {
    use std::io::Read;
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("gphoto2 starts");
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("gphoto2 {:?} did not finish in {limit:?}", cmd.get_args());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    if let Some(mut s) = child.stdout.take() {
        let _ = s.read_to_string(&mut out);
    }
    if let Some(mut s) = child.stderr.take() {
        let _ = s.read_to_string(&mut out);
    }
    assert!(status.success(), "gphoto2 {:?} failed: {out}", cmd.get_args());
    out
}
