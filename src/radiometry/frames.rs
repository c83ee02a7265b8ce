//! Reading a capture session's frames: the manifest, the journal's captured frames, and
//! the 8-bit RGB images of one (camera, flash) across the loops.

use std::collections::BTreeSet;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::{RadiometryError, io_err};
use crate::capture::journal::{FrameRecord, Journal};
use crate::capture::session::{self, JOURNAL_FILE, SessionManifest};
use crate::plan::{CameraId, FlashId, FrameId, LoopId, ShotId};

/// A session opened read-only for processing.
pub struct SessionFrames {
    pub dir: PathBuf,
    pub manifest: SessionManifest,
    /// Frames with a `Captured` journal record (gaps and missing frames are absent).
    pub captured: BTreeSet<FrameId>,
}

/// The frames of one (camera, flash): one entry per loop of the plan, `None` where the
/// session has no frame.
pub struct GroupFrames {
    pub camera: u16,
    pub flash: u16,
    pub frames: Vec<Option<RgbImage>>,
}

impl GroupFrames {
    /// (width, height) of the group's frames, if it has any.
    pub fn dimensions(&self) -> Option<(u32, u32)> {
        self.frames.iter().flatten().next().map(|f| f.dimensions())
    }

    /// Loops with a frame.
    pub fn loops_present(&self) -> Vec<usize> {
        (0..self.frames.len())
            .filter(|&k| self.frames[k].is_some())
            .collect()
    }
}

impl SessionFrames {
    /// Reads the manifest and the journal of `dir`; never writes.
    pub fn open(dir: &Path) -> Result<SessionFrames, RadiometryError> {
        let manifest = session::read_manifest(dir)?;
        let journal = Journal::read_only(&dir.join(JOURNAL_FILE))?;
        let captured = journal
            .records()
            .iter()
            .filter(|(_, r)| matches!(r, FrameRecord::Captured { .. }))
            .map(|(f, _)| *f)
            .collect();
        Ok(SessionFrames {
            dir: dir.to_path_buf(),
            manifest,
            captured,
        })
    }

    pub fn loop_count(&self) -> usize {
        self.manifest.rig.loops.len()
    }

    pub fn camera_count(&self) -> u16 {
        self.manifest.plan.cameras
    }

    pub fn flash_count(&self) -> u16 {
        self.manifest.plan.flashes
    }

    /// The id of a frame of the plan.
    pub fn frame_id(camera: u16, flash: u16, exposure_loop: usize) -> FrameId {
        FrameId {
            shot: ShotId {
                exposure_loop: LoopId(u8::try_from(exposure_loop).unwrap_or(u8::MAX)),
                flash: FlashId(flash),
            },
            camera: CameraId(camera),
        }
    }

    /// Whether the journal records the frame as captured.
    pub fn has_frame(&self, camera: u16, flash: u16, exposure_loop: usize) -> bool {
        self.captured
            .contains(&Self::frame_id(camera, flash, exposure_loop))
    }

    /// Whether any loop of (camera, flash) was captured.
    pub fn has_group(&self, camera: u16, flash: u16) -> bool {
        (0..self.loop_count()).any(|k| self.has_frame(camera, flash, k))
    }

    /// Reads one frame, if captured.
    pub fn read_frame(
        &self,
        camera: u16,
        flash: u16,
        exposure_loop: usize,
    ) -> Result<Option<RgbImage>, RadiometryError> {
        let id = Self::frame_id(camera, flash, exposure_loop);
        if !self.captured.contains(&id) {
            return Ok(None);
        }
        let path = session::frame_path(&self.dir, &id, self.manifest.frame_encoding);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        decode_rgb8(&bytes, &path, &id.to_string()).map(Some)
    }

    /// Reads every captured loop of (camera, flash) and checks they share one size.
    pub fn read_group(&self, camera: u16, flash: u16) -> Result<GroupFrames, RadiometryError> {
        let mut frames = Vec::with_capacity(self.loop_count());
        let mut size: Option<(u32, u32)> = None;
        for k in 0..self.loop_count() {
            let frame = self.read_frame(camera, flash, k)?;
            if let Some(img) = &frame {
                let dims = img.dimensions();
                match size {
                    None => size = Some(dims),
                    Some(expected) if expected != dims => {
                        let id = Self::frame_id(camera, flash, k);
                        return Err(RadiometryError::FrameSize {
                            path: session::frame_path(&self.dir, &id, self.manifest.frame_encoding),
                            frame: id.to_string(),
                            camera,
                            width: dims.0,
                            height: dims.1,
                            expected_width: expected.0,
                            expected_height: expected.1,
                        });
                    }
                    Some(_) => {}
                }
            }
            frames.push(frame);
        }
        Ok(GroupFrames {
            camera,
            flash,
            frames,
        })
    }
}

/// Decodes a PNG or JPEG frame (format from its magic bytes); it must be 8-bit RGB.
pub fn decode_rgb8(bytes: &[u8], path: &Path, frame: &str) -> Result<RgbImage, RadiometryError> {
    let decode_err = |source| RadiometryError::Decode {
        path: path.to_path_buf(),
        frame: frame.to_string(),
        source,
    };
    let decoded = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| decode_err(image::ImageError::IoError(e)))?
        .decode()
        .map_err(decode_err)?;
    match decoded {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => Err(RadiometryError::NotRgb8 {
            path: path.to_path_buf(),
            frame: frame.to_string(),
            color: other.color(),
        }),
    }
}
