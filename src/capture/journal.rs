//! The session journal: an append-only, checksummed record of what completed.
//!
//! One record per line, `KIND FIELDS #CRC`, where CRC is the CRC-32 (hex) of everything
//! before ` #`. The first line is the header `paintdome-journal 1`. A frame record
//! `frame loop2/L017/C103 len=81234 crc32=1a2b3c4d` is appended, and the journal fsynced,
//! only after the frame's file is durable; so a frame counts as captured exactly when its
//! record is in the journal. A gap record `gap loop2/L017/C103 reason…` marks a frame the
//! session decided to go without. A torn last line (a crash mid-append) fails its CRC; on
//! open it is cut off, and its frame counts as not captured.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use super::storage::{CrashHook, CrashPoint, crash_now};
use crate::plan::FrameId;

const HEADER: &str = "paintdome-journal 1";

/// What the journal says about one frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameRecord {
    /// Captured: the file's length and CRC-32.
    Captured { len: u64, crc32: u32 },
    /// Deliberately skipped.
    Gap { reason: String },
}

/// A journal that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
    #[error("{}:{line}: {message}", path.display())]
    Corrupt {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

impl JournalError {
    /// Whether a full disk (ENOSPC, EDQUOT) caused it; the `io::Error` is its source.
    pub fn is_disk_full(&self) -> bool {
        matches!(self, JournalError::Io { source, .. } if super::storage::is_disk_full(source))
    }
}

/// An open journal, with the records read so far.
pub struct Journal {
    path: PathBuf,
    file: File,
    records: BTreeMap<FrameId, FrameRecord>,
    /// Records that name a frame already recorded (must never happen).
    duplicates: Vec<(usize, FrameId)>,
    /// Bytes of a torn tail cut off on open.
    pub truncated_bytes: u64,
    crash: CrashHook,
}

fn crc_line(body: &str) -> String {
    format!("{body} #{:08x}\n", crc32fast::hash(body.as_bytes()))
}

impl Journal {
    /// Creates a new journal; fails if one exists.
    pub fn create(path: &Path) -> Result<Journal, JournalError> {
        let io = |source| JournalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut file = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        file.write_all(crc_line(HEADER).as_bytes()).map_err(io)?;
        file.sync_all().map_err(io)?;
        if let Some(dir) = path.parent() {
            File::open(dir).and_then(|d| d.sync_all()).map_err(io)?;
        }
        Ok(Journal {
            path: path.to_path_buf(),
            file,
            records: BTreeMap::new(),
            duplicates: Vec::new(),
            truncated_bytes: 0,
            crash: CrashHook::from_env(),
        })
    }

    /// Opens an existing journal for appending, cutting off a torn last record. A bad
    /// record anywhere but at the end is corruption, reported with its line.
    pub fn open(path: &Path) -> Result<Journal, JournalError> {
        let mut j = Journal::read(path, true)?;
        j.crash = CrashHook::from_env();
        Ok(j)
    }

    /// Reads a journal without changing it (for verification).
    pub fn read_only(path: &Path) -> Result<Journal, JournalError> {
        Journal::read(path, false)
    }

    fn read(path: &Path, repair: bool) -> Result<Journal, JournalError> {
        let io = |source| JournalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::read(path).map_err(io)?;
        let mut records = BTreeMap::new();
        let mut duplicates = Vec::new();
        let mut good_len = 0usize;
        let mut offset = 0usize;
        let mut line_no = 0usize;
        let corrupt = |line: usize, message: String| JournalError::Corrupt {
            path: path.to_path_buf(),
            line,
            message,
        };
        while offset < bytes.len() {
            line_no += 1;
            let Some(nl) = bytes[offset..].iter().position(|&b| b == b'\n') else {
                break; // torn: no newline
            };
            let line = &bytes[offset..offset + nl];
            let is_last = offset + nl + 1 == bytes.len();
            let parsed = std::str::from_utf8(line).ok().and_then(|l| {
                let (body, crc) = l.rsplit_once(" #")?;
                (u32::from_str_radix(crc, 16).ok()? == crc32fast::hash(body.as_bytes())).then_some(body)
            });
            let Some(body) = parsed else {
                if is_last {
                    break; // a torn final record
                }
                return Err(corrupt(line_no, "record fails its checksum".into()));
            };
            if line_no == 1 {
                if body != HEADER {
                    return Err(corrupt(1, format!("not a paintdome journal (header {body:?})")));
                }
            } else {
                let (frame, record) = parse_record(body).map_err(|m| corrupt(line_no, m))?;
                if records.insert(frame, record).is_some() {
                    duplicates.push((line_no, frame));
                }
            }
            offset += nl + 1;
            good_len = offset;
        }
        if good_len == 0 {
            return Err(corrupt(1, "empty journal: missing header".into()));
        }
        let truncated_bytes = (bytes.len() - good_len) as u64;
        let file = if repair {
            let f = OpenOptions::new().write(true).open(path).map_err(io)?;
            if truncated_bytes > 0 {
                f.set_len(good_len as u64).map_err(io)?;
                f.sync_all().map_err(io)?;
            }
            drop(f);
            OpenOptions::new().append(true).open(path).map_err(io)?
        } else {
            File::open(path).map_err(io)?
        };
        Ok(Journal {
            path: path.to_path_buf(),
            file,
            records,
            duplicates,
            truncated_bytes,
            crash: CrashHook::default(),
        })
    }

    pub fn records(&self) -> &BTreeMap<FrameId, FrameRecord> {
        &self.records
    }

    pub fn get(&self, frame: &FrameId) -> Option<&FrameRecord> {
        self.records.get(frame)
    }

    /// (line, frame) of every record naming a frame recorded before it.
    pub fn duplicates(&self) -> &[(usize, FrameId)] {
        &self.duplicates
    }

    /// Appends records and fsyncs: after this returns they survive a crash.
    pub fn append(&mut self, entries: &[(FrameId, FrameRecord)]) -> Result<(), JournalError> {
        let mut text = String::new();
        for (frame, record) in entries {
            let body = match record {
                FrameRecord::Captured { len, crc32 } => format!("frame {frame} len={len} crc32={crc32:08x}"),
                FrameRecord::Gap { reason } => format!("gap {frame} {}", reason.replace('\n', " ")),
            };
            text.push_str(&crc_line(&body));
        }
        let io = |source| JournalError::Io {
            path: self.path.clone(),
            source,
        };
        if self.crash.hit(CrashPoint::MidJournal) {
            let half = &text.as_bytes()[..text.len() / 2];
            self.file.write_all(half).map_err(io)?;
            self.file.sync_all().map_err(io)?;
            crash_now();
        }
        self.file.write_all(text.as_bytes()).map_err(io)?;
        self.file.sync_data().map_err(io)?;
        for (frame, record) in entries {
            self.records.insert(*frame, record.clone());
        }
        Ok(())
    }
}

fn parse_record(body: &str) -> Result<(FrameId, FrameRecord), String> {
    let mut parts = body.splitn(3, ' ');
    let kind = parts.next().unwrap_or_default();
    let frame: FrameId = parts
        .next()
        .ok_or("record without a frame")?
        .parse()
        .map_err(|e| format!("{e}"))?;
    let rest = parts.next().unwrap_or_default();
    match kind {
        "frame" => {
            let field = |key: &str| {
                rest.split(' ')
                    .find_map(|kv| kv.strip_prefix(key))
                    .ok_or_else(|| format!("frame record without {key}"))
            };
            let len = field("len=")?.parse().map_err(|_| "bad len".to_string())?;
            let crc32 = u32::from_str_radix(field("crc32=")?, 16).map_err(|_| "bad crc32".to_string())?;
            Ok((frame, FrameRecord::Captured { len, crc32 }))
        }
        "gap" => Ok((
            frame,
            FrameRecord::Gap {
                reason: rest.to_string(),
            },
        )),
        other => Err(format!("unknown record kind {other:?}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(s: &str) -> FrameId {
        s.parse().unwrap()
    }

    #[test]
    fn records_survive_reopen_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.log");
        let mut j = Journal::create(&path).unwrap();
        j.append(&[
            (
                frame("loop0/L000/C000"),
                FrameRecord::Captured {
                    len: 10,
                    crc32: 0xdeadbeef,
                },
            ),
            (
                frame("loop0/L000/C001"),
                FrameRecord::Gap {
                    reason: "camera unhealthy".into(),
                },
            ),
        ])
        .unwrap();
        drop(j);
        // A torn record at the end.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"frame loop0/L000/C002 len=5 crc").unwrap();
        drop(f);
        let mut j = Journal::open(&path).unwrap();
        assert_eq!(j.records().len(), 2);
        assert!(j.truncated_bytes > 0);
        j.append(&[(
            frame("loop0/L000/C002"),
            FrameRecord::Captured { len: 5, crc32: 1 },
        )])
        .unwrap();
        let j = Journal::read_only(&path).unwrap();
        assert_eq!(j.records().len(), 3);
        assert_eq!(j.truncated_bytes, 0);
        assert_eq!(
            j.get(&frame("loop0/L000/C000")),
            Some(&FrameRecord::Captured {
                len: 10,
                crc32: 0xdeadbeef
            })
        );
    }

    #[test]
    fn corruption_before_the_end_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.log");
        let mut j = Journal::create(&path).unwrap();
        for c in 0..3 {
            j.append(&[(
                frame(&format!("loop0/L000/C00{c}")),
                FrameRecord::Captured { len: 1, crc32: 2 },
            )])
            .unwrap();
        }
        drop(j);
        let text = std::fs::read_to_string(&path)
            .unwrap()
            .replacen("len=1", "len=7", 1);
        std::fs::write(&path, text).unwrap();
        let e = Journal::open(&path).err().unwrap().to_string();
        assert!(e.contains("journal.log:2:") && e.contains("checksum"), "{e}");
    }
}
