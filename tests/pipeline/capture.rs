//! Capture sessions: crash safety and resume (SIGKILL at several points), full disks,
//! retries and unhealthy cameras, pause and abort, one writer at a time.

use std::io;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use paintdome::capture::engine::RunState;
use paintdome::capture::journal::FrameRecord;
use paintdome::capture::session::{self, SessionError, verify};
use paintdome::capture::storage::{DiskStorage, SpaceLimit, Storage};
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, CaptureError, EngineSettings,
    Lock, LockError, RunOutcome, Session, SessionStatus,
};
use paintdome::dome::Operation;
use paintdome::dome::fake::{FakeDome, Fault};
use paintdome::plan::CameraId;
use paintdome::rig::Rig;

use crate::support::repo;

fn mini_rig() -> Rig {
    Rig::load(&repo("rigs/mini-dome.toml")).unwrap()
}

fn exe() -> Command {
    Command::new(env!("CARGO_BIN_EXE_paintdome"))
}

const SIM_ARGS: [&str; 10] = [
    "--paint",
    "specular-blue",
    "--resolution",
    "32x24",
    "--supersample",
    "1",
    "--seed",
    "5",
    "--on-camera-failure",
    "stop",
];

fn start_capture(out: &Path) -> Command {
    let mut c = exe();
    c.arg("capture")
        .arg("--rig")
        .arg(repo("rigs/mini-dome.toml"))
        .arg("--out")
        .arg(out)
        .args(SIM_ARGS)
        .arg("--quiet");
    c
}

fn resume(dir: &Path) -> Command {
    let mut c = exe();
    c.arg("capture").arg("--resume").arg(dir).arg("--quiet");
    c
}

fn killed_by_sigkill(status: std::process::ExitStatus) -> bool {
    use std::os::unix::process::ExitStatusExt;
    status.signal() == Some(9)
}

/// Files under frames/ (relative), with their bytes.
fn frame_files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.join("frames")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

/// After any crash: every journaled frame is intact, nothing is recorded twice, and at
/// most one shot's worth of work (13 frames) is on disk without a journal record.
fn check_after_crash(dir: &Path) -> usize {
    let r = verify(dir).unwrap();
    assert!(
        r.corrupt.is_empty(),
        "a journaled frame is damaged: {:?}",
        r.corrupt
    );
    assert!(r.duplicates.is_empty() && r.outside_plan.is_empty());
    let unjournaled = r.extra.len();
    assert!(
        unjournaled <= 13,
        "{unjournaled} files without journal records: more than the shot in flight"
    );
    assert!(r.frames_ok + r.missing.len() == 676);
    r.frames_ok
}

/// The must-show crash test: a full mini-rig session (4 loops × 13 flashes × 13 cameras)
/// killed with SIGKILL inside a frame write, between a frame's rename and its journal
/// record, inside a journal append, and at an arbitrary moment from outside; resumed each
/// time. The result verifies clean and is bit-identical to an uninterrupted run.
#[test]
fn sigkill_at_any_point_then_resume_gives_the_uninterrupted_session() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("reference");
    let out = start_capture(&reference).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reference_frames = frame_files(&reference);
    assert_eq!(reference_frames.len(), 676);

    let dir = tmp.path().join("crashed");
    // 1. Killed halfway through writing the 40th frame's temporary file.
    let status = start_capture(&dir)
        .env("PAINTDOME_CRASH_AT", "mid-frame:40")
        .status()
        .unwrap();
    assert!(killed_by_sigkill(status), "{status:?}");
    let partials: Vec<_> = frame_files(&dir)
        .into_iter()
        .filter(|(p, _)| p.to_string_lossy().ends_with(".partial"))
        .collect();
    assert!(!partials.is_empty(), "the crash left a partial frame file");
    let done1 = check_after_crash(&dir);
    assert_eq!(done1 % 13, 0, "journal commits whole shots");
    assert!(done1 < 40);

    // 2. Killed after a frame's rename, before its shot was journaled.
    let status = resume(&dir)
        .env("PAINTDOME_CRASH_AT", "after-frame:150")
        .status()
        .unwrap();
    assert!(killed_by_sigkill(status));
    let done2 = check_after_crash(&dir);
    assert!(done2 > done1);
    assert!(
        !verify(&dir).unwrap().extra.is_empty(),
        "renamed but unjournaled frames exist"
    );

    // 3. Killed halfway through appending a shot's journal records.
    let status = resume(&dir)
        .env("PAINTDOME_CRASH_AT", "mid-journal:5")
        .status()
        .unwrap();
    assert!(killed_by_sigkill(status));
    let done3 = check_after_crash(&dir);
    assert!(done3 > done2);

    // 4. Killed from outside at an arbitrary moment.
    let mut child = resume(&dir).spawn().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let _ = child.kill(); // SIGKILL
    let status = child.wait().unwrap();
    let done4 = check_after_crash(&dir);
    assert!(killed_by_sigkill(status) || done4 == 676);

    // 5. The final resume completes.
    let out = resume(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = exe().args(["session", "verify"]).arg(&dir).output().unwrap();
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stdout));
    let r = verify(&dir).unwrap();
    assert!(r.is_clean() && r.frames_ok == 676, "{r:?}");
    let m = session::read_manifest(&dir).unwrap();
    assert_eq!(m.status, SessionStatus::Complete);
    let frames = frame_files(&dir);
    assert_eq!(frames.len(), reference_frames.len());
    for ((p, a), (q, b)) in frames.iter().zip(&reference_frames) {
        assert_eq!(p, q);
        assert!(a == b, "{} differs from the uninterrupted run", p.display());
    }
}

#[test]
fn verify_reports_missing_corrupt_and_extra_files() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    assert!(start_capture(&dir).status().unwrap().success());
    let frame = dir.join("frames/loop1/L002/C003.png");
    let mut bytes = std::fs::read(&frame).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&frame, bytes).unwrap();
    std::fs::remove_file(dir.join("frames/loop3/L012/C012.png")).unwrap();
    std::fs::write(dir.join("frames/loop0/L000/stray.png"), b"x").unwrap();
    let r = verify(&dir).unwrap();
    assert_eq!(r.corrupt.len(), 2, "{:?}", r.corrupt);
    assert!(
        r.corrupt
            .iter()
            .any(|(f, why)| f.to_string() == "loop1/L002/C003" && why.contains("checksum"))
    );
    assert_eq!(r.extra.len(), 1);
    let out = exe().args(["session", "verify"]).arg(&dir).output().unwrap();
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("loop1/L002/C003") && text.contains("stray.png"),
        "{text}"
    );
}

fn fake_session(dir: &Path, policy: CameraFailurePolicy) -> Session {
    let backend = BackendSpec::Sim {
        seed: 1,
        resolution: [8, 6],
        supersample: 1,
    };
    Session::create(
        dir,
        capture::new_manifest(mini_rig(), "fake", "fake", backend, policy),
    )
    .unwrap()
}

fn settings(policy: CameraFailurePolicy) -> EngineSettings {
    EngineSettings {
        max_attempts: 3,
        backoff: std::time::Duration::from_millis(1),
        on_camera_failure: policy,
        expected_frame_bytes: 2000,
        ..EngineSettings::default()
    }
}

/// Storage that reports a full disk (ENOSPC) once `limit` frames have been written.
struct FillingDisk {
    inner: DiskStorage,
    written: AtomicUsize,
    limit: usize,
}

impl Storage for FillingDisk {
    fn write_durable(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        if self.written.fetch_add(1, Ordering::SeqCst) >= self.limit {
            return Err(io::Error::from_raw_os_error(28)); // ENOSPC
        }
        self.inner.write_durable(path, bytes)
    }
    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        self.inner.sync_dir(dir)
    }
    fn available_bytes(&self, dir: &Path) -> io::Result<u64> {
        self.inner.available_bytes(dir)
    }
}

/// Storage whose free space shrinks as frames are written, from `start` bytes.
struct ShrinkingDisk {
    inner: DiskStorage,
    used: AtomicUsize,
    start: u64,
}

impl Storage for ShrinkingDisk {
    fn write_durable(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        self.used.fetch_add(bytes.len(), Ordering::SeqCst);
        self.inner.write_durable(path, bytes)
    }
    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        self.inner.sync_dir(dir)
    }
    fn available_bytes(&self, _dir: &Path) -> io::Result<u64> {
        Ok(self.start.saturating_sub(self.used.load(Ordering::SeqCst) as u64))
    }
}

#[tokio::test]
async fn a_write_error_stops_cleanly_and_the_session_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    let disk = Arc::new(FillingDisk {
        inner: DiskStorage::new(),
        written: AtomicUsize::new(0),
        limit: 100,
    });
    let mut engine = CaptureEngine::new(
        dome.clone(),
        disk,
        session,
        settings(CameraFailurePolicy::Stop),
        CaptureControl::default(),
    );
    let err = engine.run().await.unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, CaptureError::Write { .. }), "{msg}");
    assert!(
        msg.contains("No space left on device") && msg.contains("resumable") && msg.contains("frame loop"),
        "{msg}"
    );
    drop(engine);
    let m = session::read_manifest(&dir).unwrap();
    assert_eq!(m.status, SessionStatus::Failed);
    assert!(m.message.contains("No space left"));
    // Nothing written before the failure is lost: the completed part of the shot is journaled.
    let r = verify(&dir).unwrap();
    assert!(r.corrupt.is_empty() && r.frames_ok >= 91, "{} ok", r.frames_ok);
    // Space freed: the resume completes.
    let session = Session::open(&dir).unwrap();
    let mut engine = CaptureEngine::new(
        dome,
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        CaptureControl::default(),
    );
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    assert!(verify(&dir).unwrap().is_clean());
}

#[tokio::test]
async fn free_space_is_checked_before_the_run_and_before_each_shot() {
    let tmp = tempfile::tempdir().unwrap();
    // Too little for the whole plan: refused before any frame.
    let dir = tmp.path().join("a");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let small = Arc::new(ShrinkingDisk {
        inner: DiskStorage::new(),
        used: AtomicUsize::new(0),
        start: 3 << 20,
    });
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    let mut s = settings(CameraFailurePolicy::Stop);
    s.expected_frame_bytes = 10_000;
    let mut engine = CaptureEngine::new(dome.clone(), small, session, s.clone(), CaptureControl::default());
    let err = engine.run().await.unwrap_err();
    assert!(
        err.to_string().contains("not enough free disk space")
            && err.to_string().contains("676 remaining frames"),
        "{err}"
    );
    assert_eq!(verify(&dir).unwrap().frames_ok, 0);

    // Enough at the start, running short mid-session: stops before a shot, resumable.
    let dir = tmp.path().join("b");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let frame = FakeDome::frame_bytes(
        CameraId(0),
        paintdome::plan::FlashId(0),
        paintdome::dome::ExposureSetting {
            exposure_loop: paintdome::plan::LoopId(0),
            flash_quantity: 0,
            iso: 50,
        },
        8,
        6,
    )
    .len() as u64;
    s.expected_frame_bytes = frame;
    let start = (1 << 20) + 676 * frame + 10;
    let shrinking = Arc::new(ShrinkingDisk {
        inner: DiskStorage::new(),
        used: AtomicUsize::new(0),
        start,
    });
    let mut engine = CaptureEngine::new(dome, shrinking, session, s, CaptureControl::default());
    let err = engine.run().await.unwrap_err();
    assert!(
        matches!(err, CaptureError::DiskFull { .. }) && err.to_string().contains("shot loop"),
        "{err}"
    );
    let r = verify(&dir).unwrap();
    assert!(r.frames_ok > 0 && r.frames_ok % 13 == 0 && r.corrupt.is_empty());
    assert_eq!(
        session::read_manifest(&dir).unwrap().status,
        SessionStatus::Failed
    );
}

#[tokio::test]
async fn transient_faults_are_retried_and_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    dome.inject(CameraId(3), Operation::FetchFrame, Fault::Busy, 2);
    dome.inject(CameraId(4), Operation::Arm, Fault::Timeout, 1);
    dome.inject(CameraId(6), Operation::FetchFrame, Fault::BadImage, 1);
    let mut engine = CaptureEngine::new(
        dome.clone(),
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        CaptureControl::default(),
    );
    let progress = engine.progress();
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    let p = progress.borrow().clone();
    assert_eq!(p.state, RunState::Complete);
    assert_eq!(p.cameras[3].retries, 2);
    assert_eq!(p.cameras[4].retries, 1);
    assert_eq!(p.cameras[6].retries, 1);
    assert!(p.cameras.iter().all(|c| c.healthy));
    assert!(verify(&dir).unwrap().is_clean());
    // 52 shots, plus re-fires for the retried frames of the first shot.
    assert!(dome.calls(Operation::FireFlash) >= 52 && dome.calls(Operation::FireFlash) <= 55);
}

#[tokio::test]
async fn a_failing_camera_is_skipped_with_gaps_when_the_policy_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let session = fake_session(&dir, CameraFailurePolicy::Skip);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    // Camera 5 stops answering; its flash still fires (the fake's flash needs no arming).
    dome.inject(CameraId(5), Operation::Arm, Fault::Timeout, 1000);
    let mut engine = CaptureEngine::new(
        dome.clone(),
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Skip),
        CaptureControl::default(),
    );
    let progress = engine.progress();
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    let p = progress.borrow().clone();
    assert!(!p.cameras[5].healthy);
    assert_eq!(p.cameras.iter().filter(|c| !c.healthy).count(), 1);
    assert_eq!(p.gaps, 52, "every frame of camera 5, and no other, is a gap");
    // Given up after the first shot's attempts: later shots do not try camera 5 again.
    assert_eq!(dome.calls(Operation::Arm), 3 + (676 - 52));
    let r = verify(&dir).unwrap();
    assert_eq!(r.gaps.len(), 52);
    assert!(r.gaps.iter().all(|(f, _)| f.camera == CameraId(5)));
    assert!(r.gaps[0].1.contains("camera C005"), "{}", r.gaps[0].1);
    assert_eq!(r.frames_ok, 676 - 52);
    assert!(r.missing.is_empty());
    assert!(!r.is_clean(), "gaps are reported");
}

#[tokio::test]
async fn a_failing_camera_stops_the_session_by_default_and_resume_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    dome.inject(CameraId(7), Operation::FetchFrame, Fault::Timeout, 3);
    let mut engine = CaptureEngine::new(
        dome.clone(),
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        CaptureControl::default(),
    );
    let err = engine.run().await.unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            CaptureError::CameraFailed {
                camera: CameraId(7),
                attempts: 3,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("camera C007") && msg.contains("loop0/L000/C007"),
        "{msg}"
    );
    drop(engine);
    // The other 12 frames of that shot were kept.
    let r = verify(&dir).unwrap();
    assert_eq!(r.frames_ok, 12);
    // The camera recovers; resume completes and recaptures only what is missing.
    let session = Session::open(&dir).unwrap();
    let before = dome.calls(Operation::FetchFrame);
    let mut engine = CaptureEngine::new(
        dome.clone(),
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        CaptureControl::default(),
    );
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    assert_eq!(
        dome.calls(Operation::FetchFrame) - before,
        676 - 12,
        "no completed frame is re-captured"
    );
    assert!(verify(&dir).unwrap().is_clean());
}

#[tokio::test]
async fn pause_resume_and_abort() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let session = fake_session(&dir, CameraFailurePolicy::Stop);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    let control = CaptureControl::default();
    control.pause();
    let mut engine = CaptureEngine::new(
        dome.clone(),
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        control.clone(),
    );
    let mut progress = engine.progress();
    let run = tokio::spawn(async move { engine.run().await });
    // Paused before the first shot.
    progress.wait_for(|p| p.state == RunState::Paused).await.unwrap();
    assert_eq!(
        session::read_manifest(&dir).unwrap().status,
        SessionStatus::Paused
    );
    assert_eq!(dome.calls(Operation::FireFlash), 0);
    // Abort from pause: returns promptly, resumable.
    control.abort();
    assert_eq!(run.await.unwrap().unwrap(), RunOutcome::Aborted);
    assert_eq!(
        session::read_manifest(&dir).unwrap().status,
        SessionStatus::Aborted
    );
    // Resume runs to the end.
    let session = Session::open(&dir).unwrap();
    let control = CaptureControl::default();
    let mut engine = CaptureEngine::new(
        dome,
        Arc::new(DiskStorage::new()),
        session,
        settings(CameraFailurePolicy::Stop),
        control,
    );
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    let r = verify(&dir).unwrap();
    assert!(r.is_clean() && r.frames_ok == 676);
    assert!(matches!(
        paintdome::capture::journal::Journal::read_only(&dir.join("journal.log"))
            .unwrap()
            .records()
            .values()
            .next(),
        Some(FrameRecord::Captured { .. })
    ));
}

/// `pid N: ` of this process, as a lock file names its holder.
fn this_pid() -> String {
    format!("pid {}: ", std::process::id())
}

#[test]
fn a_second_writer_of_a_session_is_refused_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let first = fake_session(&dir, CameraFailurePolicy::Stop);
    let err = Session::open(&dir).err().expect("a second writer is refused");
    let msg = err.to_string();
    assert!(
        matches!(&err, SessionError::Locked(LockError::Held { path, .. }) if *path == dir.join("lock")),
        "{msg}"
    );
    assert!(
        msg.contains(&format!("locked by {}", this_pid()))
            && msg.contains("/s/lock")
            && msg.contains("try again"),
        "{msg}"
    );
    // Readers take no lock.
    assert_eq!(session::read_manifest(&dir).unwrap(), first.manifest);
    assert_eq!(verify(&dir).unwrap().missing.len(), 676);
    drop(first);
    assert_eq!(
        std::fs::read_to_string(dir.join("lock")).unwrap(),
        "",
        "emptied on release"
    );
    let second = Session::open(&dir).unwrap();
    let holder = std::fs::read_to_string(dir.join("lock")).unwrap();
    assert!(holder.starts_with(&this_pid()), "{holder}");
    drop(second);
}

#[test]
fn two_capture_processes_on_one_session_one_captures_the_other_names_its_pid() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    // A session to resume: its first capture killed after one frame.
    let status = start_capture(&dir)
        .env("PAINTDOME_CRASH_AT", "after-frame:1")
        .status()
        .unwrap();
    assert!(killed_by_sigkill(status), "{status:?}");
    let spawn = || {
        resume(&dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(), spawn());
    let runs: Vec<(u32, std::process::Output)> = [a, b]
        .into_iter()
        .map(|c| (c.id(), c.wait_with_output().unwrap()))
        .collect();
    let (won, lost): (Vec<_>, Vec<_>) = runs.iter().partition(|(_, o)| o.status.success());
    assert_eq!(
        (won.len(), lost.len()),
        (1, 1),
        "{:?}",
        runs.iter()
            .map(|(_, o)| String::from_utf8_lossy(&o.stderr).into_owned())
            .collect::<Vec<_>>()
    );
    let (winner, loser) = (won[0].0, &lost[0].1);
    let err = String::from_utf8_lossy(&loser.stderr);
    assert!(
        err.contains(&format!(
            "{}: locked by pid {winner}: ",
            dir.join("lock").display()
        )),
        "{err}"
    );
    let r = verify(&dir).unwrap();
    assert!(r.duplicates.is_empty(), "{:?}", r.duplicates);
    assert!(r.is_clean() && r.frames_ok == 676, "{r:?}");
}

#[test]
fn the_data_directory_and_dome_locks_are_exclusive_until_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let lock = Lock::data_dir(&data, "paintdome serve").unwrap();
    assert_eq!(lock.path(), data.join("daemon.lock"));
    let err = Lock::data_dir(&data, "paintdome serve").unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, LockError::Held { .. }), "{msg}");
    assert!(
        msg.contains(&format!("daemon.lock: locked by {}paintdome serve", this_pid())),
        "{msg}"
    );
    drop(lock);
    let again = Lock::data_dir(&data, "paintdome serve --listen 127.0.0.1:0").unwrap();
    assert_eq!(
        std::fs::read_to_string(again.path()).unwrap(),
        format!("{}paintdome serve --listen 127.0.0.1:0\n", this_pid())
    );

    let rig = format!("lock test {}", std::process::id());
    let dome = Lock::dome(&rig, "paintdome capture").unwrap();
    let path = dome.path().to_path_buf();
    assert!(
        path.to_string_lossy()
            .ends_with(&format!("paintdome-dome-lock_test_{}.lock", std::process::id()))
    );
    let err = Lock::dome(&rig, "paintdome serve").unwrap_err().to_string();
    assert!(
        err.contains(&format!("locked by {}paintdome capture", this_pid())),
        "{err}"
    );
    let other = Lock::dome(&format!("{rig} other"), "paintdome serve").unwrap();
    let other_path = other.path().to_path_buf();
    drop((dome, other));
    for p in [path, other_path] {
        std::fs::remove_file(p).unwrap();
    }
}

/// Passes frames to a space-limited disk, and fills that disk up before the frame
/// numbered `fill_at` (0-based), as another writer would.
struct FillsUp {
    inner: Arc<DiskStorage>,
    limit: Arc<SpaceLimit>,
    frames: AtomicUsize,
    fill_at: usize,
}

impl Storage for FillsUp {
    fn write_durable(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        if self.frames.fetch_add(1, Ordering::SeqCst) == self.fill_at {
            self.limit.set_free(10);
        }
        self.inner.write_durable(path, bytes)
    }
    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        self.inner.sync_dir(dir)
    }
    fn available_bytes(&self, dir: &Path) -> io::Result<u64> {
        self.inner.available_bytes(dir)
    }
}

/// Every file under `dir` whose name ends in `.partial`.
fn partial_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.to_string_lossy().ends_with(".partial") {
                out.push(p);
            }
        }
    }
    out
}

fn fake_manifest() -> capture::SessionManifest {
    let backend = BackendSpec::Sim {
        seed: 1,
        resolution: [8, 6],
        supersample: 1,
    };
    capture::new_manifest(mini_rig(), "fake", "fake", backend, CameraFailurePolicy::Stop)
}

#[tokio::test]
async fn a_full_disk_mid_run_leaves_a_true_manifest_and_no_partial_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let limit = Arc::new(SpaceLimit::new(1 << 40));
    let disk = Arc::new(DiskStorage::with_space_limit(Arc::clone(&limit)));
    let session = Session::create_on(&dir, fake_manifest(), disk.clone()).unwrap();
    let reserve = dir.join(".reserve");
    let reserve_len = std::fs::metadata(&reserve).unwrap().len();
    assert!(reserve_len >= 64 << 10);
    let dome = Arc::new(FakeDome::new(13, 8, 6));
    let filling = Arc::new(FillsUp {
        inner: disk.clone(),
        limit: Arc::clone(&limit),
        frames: AtomicUsize::new(0),
        fill_at: 100,
    });
    let s = settings(CameraFailurePolicy::Stop);
    let mut engine = CaptureEngine::new(
        dome.clone(),
        filling,
        session,
        s.clone(),
        CaptureControl::default(),
    );
    let err = engine.run().await.unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, CaptureError::Write { .. }) && err.is_disk_full(),
        "{msg}"
    );
    let source = std::error::Error::source(&err).and_then(|e| e.downcast_ref::<io::Error>());
    assert_eq!(source.and_then(io::Error::raw_os_error), Some(28), "{msg}");
    drop(engine);
    // The disk was full, yet the manifest tells the truth: the reserve made room.
    assert!(limit.free() < reserve_len);
    let m = session::read_manifest(&dir).unwrap();
    assert_eq!(m.status, SessionStatus::Failed);
    assert!(
        m.message.starts_with("disk full: ") && m.message.contains("No space left"),
        "{}",
        m.message
    );
    assert!(!reserve.exists(), "the reserve was spent");
    assert_eq!(partial_files(&dir), Vec::<PathBuf>::new());
    let r = verify(&dir).unwrap();
    assert!(r.corrupt.is_empty() && r.frames_ok >= 91, "{r:?}");

    // Space returns: the resume makes the reserve again and completes.
    limit.set_free(1 << 40);
    let session = Session::open_on(&dir, disk.clone()).unwrap();
    assert!(reserve.exists());
    let mut engine = CaptureEngine::new(dome, disk, session, s, CaptureControl::default());
    assert_eq!(engine.run().await.unwrap(), RunOutcome::Complete);
    drop(engine);
    let r = verify(&dir).unwrap();
    assert!(r.is_clean() && r.frames_ok == 676, "{r:?}");
    assert_eq!(
        session::read_manifest(&dir).unwrap().status,
        SessionStatus::Complete
    );
    assert_eq!(partial_files(&dir), Vec::<PathBuf>::new());
}

#[test]
fn creating_a_session_on_a_full_disk_leaves_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let on_disk_with = |free: u64| -> Arc<dyn Storage> {
        Arc::new(DiskStorage::with_space_limit(Arc::new(SpaceLimit::new(free))))
    };
    // No room for the manifest (the journal is already made): the new directories go,
    // parents included.
    let dir = tmp.path().join("new/s");
    let err = Session::create_on(&dir, fake_manifest(), on_disk_with(100))
        .err()
        .expect("no room for the manifest");
    assert!(err.is_disk_full(), "{err}");
    assert!(err.to_string().contains("session.toml"), "{err}");
    let source = std::error::Error::source(&err).and_then(|e| e.downcast_ref::<io::Error>());
    assert_eq!(
        source.map(io::Error::kind),
        Some(io::ErrorKind::StorageFull),
        "{err}"
    );
    assert!(!tmp.path().join("new").exists(), "{err}");

    // Room for the manifest but not the reserve, in a directory that existed empty: it is
    // left empty.
    let dir = tmp.path().join("empty");
    std::fs::create_dir(&dir).unwrap();
    let manifest_len = toml::to_string(&fake_manifest()).unwrap().len() as u64;
    let err = Session::create_on(&dir, fake_manifest(), on_disk_with(manifest_len + 100))
        .err()
        .expect("no room for the reserve");
    assert!(
        err.is_disk_full() && err.to_string().contains(".reserve"),
        "{err}"
    );
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);

    // With room, the same directory takes the session.
    let _session = Session::create_on(&dir, fake_manifest(), on_disk_with(1 << 30)).unwrap();
    assert!(session::read_manifest(&dir).is_ok() && dir.join(".reserve").is_file());
}

/// `paintdome run` runs the pipeline's stages on a captured session as the daemon does:
/// the named ones in the pipeline's order, stopping at the first failure, and refuses an
/// unknown stage or a directory that is no session.
#[test]
fn run_runs_the_pipelines_stages_on_a_session() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let out = start_capture(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run = |args: &[&str]| exe().arg("run").arg(&dir).args(args).output().unwrap();
    let out = run(&["--stages", "verify"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("1. verify") && stdout.contains("676 frames intact"),
        "{stdout}"
    );
    // Later stages need what earlier ones write: fit before hdr fails, and nothing after it runs.
    let out = run(&["--stages", "btf,fit"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{stdout}");
    assert!(
        stdout.contains("1. fit FAILED") && !stdout.contains("btf"),
        "{stdout}"
    );
    let out = run(&["--stages", "polish"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no stage \"polish\""));
    let out = exe().arg("run").arg(tmp.path()).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a session directory"));
}

/// Progress written to a log (stderr piped) is whole lines, about one per 10 % of the
/// frames, not one endless line of carriage-return updates.
#[test]
fn progress_in_a_log_is_a_few_plain_lines() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let mut c = exe();
    c.arg("capture")
        .arg("--rig")
        .arg(repo("rigs/mini-dome.toml"))
        .arg("--out")
        .arg(&dir)
        .args(SIM_ARGS);
    let out = c.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains('\r'), "carriage returns in a log: {stderr:?}");
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("captured ")).collect();
    println!("{} progress lines:\n{}", lines.len(), lines.join("\n"));
    // One per 10 % step and perhaps one at the end; a slow run adds one per 10 s.
    assert!((2..=13).contains(&lines.len()), "{stderr}");
    assert!(lines.last().unwrap().contains(" frames (100 %"), "{stderr}");
}

/// A missing file is reported with its OS error once, not once per layer that wraps it.
#[test]
fn a_missing_path_names_its_os_error_once() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("missing");
    // "No such file or directory (os error 2)", as the OS words it.
    let os_error = std::fs::read(&missing).unwrap_err().to_string();
    assert!(os_error.contains("os error 2"), "{os_error}");
    let rig = missing.join("rig.toml");
    let cases: [(&str, Vec<&std::ffi::OsStr>); 4] = [
        ("hdr", vec!["hdr".as_ref(), missing.as_os_str()]),
        ("rig show", vec!["rig".as_ref(), "show".as_ref(), rig.as_os_str()]),
        (
            "capture --resume",
            vec!["capture".as_ref(), "--resume".as_ref(), missing.as_os_str()],
        ),
        (
            "capture --rig",
            vec![
                "capture".as_ref(),
                "--rig".as_ref(),
                rig.as_os_str(),
                "--out".as_ref(),
                missing.as_os_str(),
                "--paint".as_ref(),
                "specular-blue".as_ref(),
            ],
        ),
    ];
    for (what, args) in cases {
        let out = exe().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: {stderr}");
        println!("{what}: {}", stderr.trim_end());
        assert_eq!(stderr.matches(&os_error).count(), 1, "{what}: {stderr}");
    }
}
