//! Durable file writes behind a small trait, so tests can inject a full disk.
//!
//! A frame is durable once it is written to a temporary file in its directory, the file
//! is fsynced, renamed over its final name, and the directory is fsynced. The rename is
//! atomic, so a reader never sees a partial frame under a frame name. A write that fails
//! removes its temporary file.
//!
//! A full disk is told apart by [`is_disk_full`] (ENOSPC, EDQUOT). [`SpaceLimit`]
//! simulates one inside [`DiskStorage`]'s real write path, for tests.

use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Suffix of temporary files; anything ending in it is incomplete by definition.
pub const TEMP_SUFFIX: &str = ".partial";

/// Where and how frames are written.
pub trait Storage: Send + Sync + 'static {
    /// Writes `bytes` to `path` via a fsynced temporary file and a rename. The directory
    /// entry is durable only after [`Storage::sync_dir`].
    fn write_durable(&self, path: &Path, bytes: &[u8]) -> io::Result<()>;

    /// Fsyncs a directory, making its renames durable.
    fn sync_dir(&self, dir: &Path) -> io::Result<()>;

    /// Bytes available to an unprivileged writer on the filesystem holding `dir`.
    fn available_bytes(&self, dir: &Path) -> io::Result<u64>;

    /// Deletes a file, freeing its space.
    fn remove_file(&self, path: &Path) -> io::Result<()> {
        std::fs::remove_file(path)
    }
}

/// Whether an I/O error says the disk (or the writer's quota) is full: ENOSPC or EDQUOT.
pub fn is_disk_full(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::StorageFull | io::ErrorKind::QuotaExceeded
    )
}

/// ENOSPC, as the kernel reports it (Linux).
fn no_space() -> io::Error {
    io::Error::from_raw_os_error(28)
}

/// A simulated amount of free space, for tests of full disks. A [`DiskStorage`] given one
/// writes a file only as far as the space allows, then fails with ENOSPC, leaving the
/// partly written temporary file to its own cleanup as a full filesystem would; replacing
/// or removing a file gives its bytes back. Counts file contents only, not blocks or
/// directories, and only of writes made through storages that share it.
#[derive(Debug)]
pub struct SpaceLimit {
    free: AtomicU64,
}

impl SpaceLimit {
    pub fn new(free: u64) -> SpaceLimit {
        SpaceLimit {
            free: AtomicU64::new(free),
        }
    }

    /// Bytes still free.
    pub fn free(&self) -> u64 {
        self.free.load(Ordering::SeqCst)
    }

    /// Sets the free space, as another writer filling or freeing the disk would.
    pub fn set_free(&self, bytes: u64) {
        self.free.store(bytes, Ordering::SeqCst);
    }

    /// Takes up to `wanted` bytes; returns how many it got.
    fn take(&self, wanted: u64) -> u64 {
        let mut got = 0;
        let _ = self
            .free
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |free| {
                got = free.min(wanted);
                Some(free - got)
            });
        got
    }

    fn give(&self, bytes: u64) {
        self.free.fetch_add(bytes, Ordering::SeqCst);
    }
}

/// The temporary name used while writing `path`.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(TEMP_SUFFIX);
    path.with_file_name(name)
}

/// The real filesystem.
#[derive(Default)]
pub struct DiskStorage {
    crash: CrashHook,
    limit: Option<Arc<SpaceLimit>>,
}

impl DiskStorage {
    pub fn new() -> DiskStorage {
        DiskStorage {
            crash: CrashHook::from_env(),
            limit: None,
        }
    }

    /// The real filesystem with no more free space than `limit` says (for tests).
    pub fn with_space_limit(limit: Arc<SpaceLimit>) -> DiskStorage {
        DiskStorage {
            crash: CrashHook::default(),
            limit: Some(limit),
        }
    }

    fn write_and_rename(&self, tmp: &Path, path: &Path, bytes: &[u8]) -> io::Result<()> {
        let mut f = std::fs::File::create(tmp)?;
        if self.crash.hit(CrashPoint::MidFrame) {
            f.write_all(&bytes[..bytes.len() / 2])?;
            f.sync_all()?;
            crash_now();
        }
        if let Some(limit) = &self.limit {
            let got = limit.take(bytes.len() as u64) as usize;
            if got < bytes.len() {
                f.write_all(&bytes[..got])?;
                return Err(no_space());
            }
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        let replaced = match &self.limit {
            Some(_) => std::fs::metadata(path).map_or(0, |m| m.len()),
            None => 0,
        };
        std::fs::rename(tmp, path)?;
        if let Some(limit) = &self.limit {
            limit.give(replaced);
        }
        if self.crash.hit(CrashPoint::AfterFrame) {
            crash_now();
        }
        Ok(())
    }
}

impl Storage for DiskStorage {
    fn write_durable(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = temp_path(path);
        let written = self.write_and_rename(&tmp, path, bytes);
        if written.is_err() {
            // A full disk must not keep the partial file: it holds space and misleads.
            match self.remove_file(&tmp) {
                Err(e) if e.kind() != io::ErrorKind::NotFound => {
                    tracing::warn!(path = %tmp.display(), error = %e, "temporary file not removed");
                }
                _ => {}
            }
        }
        written
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        std::fs::File::open(dir)?.sync_all()
    }

    fn available_bytes(&self, dir: &Path) -> io::Result<u64> {
        let real = fs4::available_space(dir)?;
        Ok(self.limit.as_ref().map_or(real, |l| real.min(l.free())))
    }

    fn remove_file(&self, path: &Path) -> io::Result<()> {
        let len = match &self.limit {
            Some(_) => std::fs::metadata(path)?.len(),
            None => 0,
        };
        std::fs::remove_file(path)?;
        if let Some(limit) = &self.limit {
            limit.give(len);
        }
        Ok(())
    }
}

/// Test hooks: with `PAINTDOME_CRASH_AT=POINT:N` in the environment, the process kills
/// itself with SIGKILL the N-th time (1-based) it reaches POINT, where POINT is
/// `mid-frame` (half a frame written to its temporary file), `after-frame` (renamed, not
/// yet journaled) or `mid-journal` (half a journal record written). Used by the crash
/// tests; unset in normal use.
#[derive(Default)]
pub struct CrashHook {
    point: Option<(CrashPoint, usize)>,
    count: AtomicUsize,
}

/// Where a [`CrashHook`] can fire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CrashPoint {
    MidFrame,
    AfterFrame,
    MidJournal,
}

impl CrashHook {
    pub fn from_env() -> CrashHook {
        let point = std::env::var("PAINTDOME_CRASH_AT").ok().and_then(|v| {
            let (p, n) = v.split_once(':')?;
            let p = match p {
                "mid-frame" => CrashPoint::MidFrame,
                "after-frame" => CrashPoint::AfterFrame,
                "mid-journal" => CrashPoint::MidJournal,
                _ => return None,
            };
            Some((p, n.parse().ok()?))
        });
        CrashHook {
            point,
            count: AtomicUsize::new(0),
        }
    }

    /// Whether this call at `point` is the one to crash at.
    pub fn hit(&self, point: CrashPoint) -> bool {
        match self.point {
            Some((p, n)) if p == point => self.count.fetch_add(1, Ordering::SeqCst) + 1 == n,
            _ => false,
        }
    }
}

/// Dies as `kill -9` would: no destructors, no flushing.
pub fn crash_now() -> ! {
    let _ = std::process::Command::new("kill")
        .args(["-9", &std::process::id().to_string()])
        .status();
    std::process::abort()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durable_write_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a/b/C001.png");
        let s = DiskStorage::new();
        s.write_durable(&path, b"hello").unwrap();
        s.sync_dir(path.parent().unwrap()).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"hello");
        assert!(!temp_path(&path).exists());
        s.write_durable(&path, b"again").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"again");
        assert!(s.available_bytes(dir.path()).unwrap() > 0);
    }
}
