//! Exclusive advisory locks, so that two processes never write one session, serve one
//! data directory or drive one dome at once.
//!
//! A [`Lock`] is a `flock(2)` exclusive lock on a lock file, taken without blocking and
//! held until the [`Lock`] is dropped. The file holds one line naming the holder,
//! `pid 1234: paintdome capture --resume /data/s1`, rewritten by every new holder and
//! emptied on release; a second acquirer fails at once with [`LockError::Held`], which
//! quotes that line. The kernel releases the lock when its holder dies (even by SIGKILL),
//! so a lock file left behind by a dead process is free to take: no pid-liveness checks.
//! Lock files are never deleted (deleting one would let a process holding the old file
//! and one creating a new file both think they hold the lock).
//!
//! The locks in use:
//! - a session's writer: `SESSION/lock` ([`Lock::session`]), taken by
//!   [`Session::create`](super::Session::create) and [`Session::open`](super::Session::open)
//!   and held by the [`Session`](super::Session). Readers (`verify`, `read_manifest`) take none.
//! - the daemon's data directory: `DATA_DIR/daemon.lock` ([`Lock::data_dir`]).
//! - a real dome: `/run/lock/paintdome-dome-RIG.lock` ([`Lock::dome`]), for backends
//!   that drive hardware; the caller decides ([`super::drives_hardware`]).

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The lock file of a session, in its directory.
pub const SESSION_LOCK_FILE: &str = "lock";

/// The lock file of the daemon's data directory.
pub const DATA_DIR_LOCK_FILE: &str = "daemon.lock";

/// A lock that could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another process holds it.
    #[error(
        "{}: locked by {holder}; only one process may use this at a time: wait for that process to finish or stop it, then try again",
        path.display()
    )]
    Held { path: PathBuf, holder: String },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
}

impl LockError {
    /// Whether the lock file could not be written for a full disk.
    pub fn is_disk_full(&self) -> bool {
        matches!(self, LockError::Io { source, .. } if super::storage::is_disk_full(source))
    }
}

/// An exclusive lock on a lock file, released on drop.
#[derive(Debug)]
pub struct Lock {
    path: PathBuf,
    file: File,
}

impl Lock {
    /// Takes the lock on `path` (created if absent) without blocking, and writes
    /// `pid PID: WHAT` into it.
    pub fn acquire(path: &Path, what: &str) -> Result<Lock, LockError> {
        let io = |source| LockError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io)?;
        // The trait's method, not `File::try_lock` (Rust 1.89, newer than this crate's MSRV).
        match fs4::FileExt::try_lock(&file) {
            Ok(()) => {}
            Err(fs4::TryLockError::WouldBlock) => {
                return Err(LockError::Held {
                    path: path.to_path_buf(),
                    holder: read_holder(&mut file),
                });
            }
            Err(fs4::TryLockError::Error(e)) => return Err(io(e)),
        }
        let line = format!("pid {}: {what}\n", std::process::id());
        file.set_len(0)
            .and_then(|()| file.write_all(line.as_bytes()))
            .map_err(io)?;
        Ok(Lock {
            path: path.to_path_buf(),
            file,
        })
    }

    /// The writer's lock of the session in `dir`: `dir/lock`, naming this process's
    /// command line as the holder.
    pub fn session(dir: &Path) -> Result<Lock, LockError> {
        Lock::acquire(&dir.join(SESSION_LOCK_FILE), &this_process())
    }

    /// The lock of a data directory: `dir/daemon.lock` (`dir` is created if absent).
    pub fn data_dir(dir: &Path, what: &str) -> Result<Lock, LockError> {
        std::fs::create_dir_all(dir).map_err(|source| LockError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        Lock::acquire(&dir.join(DATA_DIR_LOCK_FILE), what)
    }

    /// The lock of the dome of rig `rig_name`, at [`dome_lock_path`].
    pub fn dome(rig_name: &str, what: &str) -> Result<Lock, LockError> {
        Lock::acquire(&dome_lock_path(rig_name), what)
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        // Empty the holder line while still holding the lock; closing the file releases it.
        let _ = self.file.set_len(0);
    }
}

/// The holder line of a lock file someone else holds. The holder writes it just after
/// taking the lock, so for a moment the file may be empty or still name a previous holder
/// that died without emptying it (SIGKILL): such a line is read again before giving up.
fn read_holder(file: &mut File) -> String {
    let mut stale = None;
    for _ in 0..50 {
        let mut text = String::new();
        if file.seek(SeekFrom::Start(0)).is_ok() && file.read_to_string(&mut text).is_ok() {
            if let Some(line) = text.lines().next().filter(|l| !l.trim().is_empty()) {
                let line = line.trim().to_string();
                match holder_pid(&line) {
                    Some(pid) if !process_exists(pid) => stale = Some(pid),
                    _ => return line,
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(4));
    }
    match stale {
        Some(pid) => format!("another process (its lock file still names pid {pid}, which has exited)"),
        None => "another process (its lock file names none)".into(),
    }
}

/// The pid of a holder line `pid N: …`.
fn holder_pid(line: &str) -> Option<i32> {
    line.strip_prefix("pid ")?.split(':').next()?.trim().parse().ok()
}

/// Whether a process with `pid` exists (signal 0 checks without sending).
fn process_exists(pid: i32) -> bool {
    // SAFETY: kill with signal 0 sends nothing; it only checks the pid.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Where the lock of rig `rig_name`'s dome lives: `paintdome-dome-NAME.lock` in
/// `/run/lock` where that directory exists, else in [`std::env::temp_dir`]. The choice
/// depends on the machine only, not on permissions, so that every process on a machine
/// uses the same file.
pub fn dome_lock_path(rig_name: &str) -> PathBuf {
    let run_lock = Path::new("/run/lock");
    let dir = if run_lock.is_dir() {
        run_lock.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    let name: String = rig_name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let name = if name.is_empty() { "unnamed".into() } else { name };
    dir.join(format!("paintdome-dome-{name}.lock"))
}

/// This process's command line (program file name and arguments, at most 200
/// characters), to name it as a lock's holder.
pub fn this_process() -> String {
    let mut args = std::env::args_os();
    let program = args
        .next()
        .map(|p| {
            Path::new(&p).file_name().map_or_else(
                || p.to_string_lossy().into_owned(),
                |n| n.to_string_lossy().into_owned(),
            )
        })
        .unwrap_or_else(|| "unknown program".into());
    let mut line = program;
    for a in args {
        line.push(' ');
        line.push_str(&a.to_string_lossy());
    }
    if line.chars().count() > 200 {
        line = line.chars().take(199).collect::<String>() + "…";
    }
    line.replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A holder line left by a process that died is not reported as the holder: the live
    /// holder may not have written its own line yet.
    #[test]
    fn a_stale_holder_line_is_not_named_as_the_holder() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("lock");
        let held = Lock::acquire(&path, "the live holder").unwrap();
        let e = Lock::acquire(&path, "second").unwrap_err().to_string();
        assert!(
            e.contains(&format!("pid {}: the live holder", std::process::id())),
            "{e}"
        );
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        std::fs::write(&path, format!("pid {dead}: paintdome capture (killed)\n")).unwrap();
        let e = Lock::acquire(&path, "second").unwrap_err().to_string();
        assert!(
            e.contains(&format!("still names pid {dead}, which has exited")) && !e.contains("killed"),
            "{e}"
        );
        drop(held);
        Lock::acquire(&path, "third").unwrap();
    }
}
