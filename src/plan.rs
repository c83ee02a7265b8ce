//! The capture plan: exposure loops × flashes × cameras, in capture order.
//!
//! For each exposure loop (darkest first), for each flash L, one shot: flash L fires while
//! every camera exposes, giving one frame per camera. Indices are 0-based in rig order.
//! A shot's position in the plan is its [`ShotIndex`]; a capture engine resumes from one.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::rig::{ExposureLoop, Rig};

/// An exposure loop, 0 = darkest (FQ2/ISO50 on the Bonn rig).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct LoopId(pub u8);

/// A flash: the built-in flash of the camera with the same index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct FlashId(pub u16);

impl FlashId {
    /// No flash fired: a dark exposure, such as a frame of the LED target.
    pub const NONE: FlashId = FlashId(u16::MAX);
}

/// A camera, by its 0-based position in the rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct CameraId(pub u16);

impl fmt::Display for LoopId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "loop{}", self.0)
    }
}

impl fmt::Display for FlashId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if *self == FlashId::NONE {
            return f.write_str("no-flash");
        }
        write!(f, "L{:03}", self.0)
    }
}

impl fmt::Display for CameraId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "C{:03}", self.0)
    }
}

/// One shot: a loop's exposure settings, one flash firing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ShotId {
    pub exposure_loop: LoopId,
    pub flash: FlashId,
}

impl fmt::Display for ShotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.exposure_loop, self.flash)
    }
}

/// One frame: what one camera saw during one shot. Its name, e.g. `loop2/L017/C103`, is
/// stable and is the frame's path (without extension) in a session directory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct FrameId {
    pub shot: ShotId,
    pub camera: CameraId,
}

impl fmt::Display for FrameId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.shot, self.camera)
    }
}

/// A frame name that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("invalid frame name {name:?}: expected loopK/LNNN/CNNN, e.g. loop2/L017/C103")]
pub struct FrameNameError {
    pub name: String,
}

impl FromStr for FrameId {
    type Err = FrameNameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || FrameNameError { name: s.to_string() };
        let mut parts = s.split('/');
        let (Some(l), Some(f), Some(c), None) = (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(err());
        };
        let num = |part: &str, prefix: &str| -> Option<u32> {
            let digits = part.strip_prefix(prefix)?;
            (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()))
                .then(|| digits.parse().ok())
                .flatten()
        };
        let l = num(l, "loop")
            .and_then(|v| u8::try_from(v).ok())
            .ok_or_else(err)?;
        let f = num(f, "L").and_then(|v| u16::try_from(v).ok()).ok_or_else(err)?;
        let c = num(c, "C").and_then(|v| u16::try_from(v).ok()).ok_or_else(err)?;
        Ok(FrameId {
            shot: ShotId {
                exposure_loop: LoopId(l),
                flash: FlashId(f),
            },
            camera: CameraId(c),
        })
    }
}

/// A shot's position in the plan: 0 is the first shot taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ShotIndex(pub usize);

/// The full capture schedule derived from a rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CapturePlan {
    /// The loops in capture order (darkest first), as the rig defines them.
    pub loops: Vec<ExposureLoop>,
    pub flash_count: u16,
    pub camera_count: u16,
}

impl CapturePlan {
    /// Every loop × every flash × every camera of the rig.
    pub fn from_rig(rig: &Rig) -> CapturePlan {
        let n = u16::try_from(rig.cameras.len()).expect("a rig holds at most 65535 cameras");
        CapturePlan {
            loops: rig.loops.clone(),
            flash_count: n,
            camera_count: n,
        }
    }

    pub fn shot_count(&self) -> usize {
        self.loops.len() * usize::from(self.flash_count)
    }

    pub fn frame_count(&self) -> usize {
        self.shot_count() * usize::from(self.camera_count)
    }

    /// HDR images after merging the loops: one per (camera, flash).
    pub fn hdr_image_count(&self) -> usize {
        usize::from(self.flash_count) * usize::from(self.camera_count)
    }

    /// The shot at a plan position; loops outermost, flashes inner.
    pub fn shot_at(&self, index: ShotIndex) -> Option<ShotId> {
        let per_loop = usize::from(self.flash_count);
        if index.0 >= self.shot_count() || per_loop == 0 {
            return None;
        }
        Some(ShotId {
            exposure_loop: LoopId(u8::try_from(index.0 / per_loop).ok()?),
            flash: FlashId(u16::try_from(index.0 % per_loop).ok()?),
        })
    }

    /// The plan position of a shot, if the shot belongs to the plan.
    pub fn index_of(&self, shot: ShotId) -> Option<ShotIndex> {
        let l = usize::from(shot.exposure_loop.0);
        let f = usize::from(shot.flash.0);
        (l < self.loops.len() && f < usize::from(self.flash_count))
            .then_some(ShotIndex(l * usize::from(self.flash_count) + f))
    }

    /// The loop's settings for a shot.
    pub fn exposure_loop(&self, id: LoopId) -> Option<&ExposureLoop> {
        self.loops.get(usize::from(id.0))
    }

    /// Every shot from `start` to the end, in capture order.
    pub fn shots_from(&self, start: ShotIndex) -> impl Iterator<Item = (ShotIndex, ShotId)> + '_ {
        (start.0..self.shot_count()).filter_map(move |i| Some((ShotIndex(i), self.shot_at(ShotIndex(i))?)))
    }

    /// Every shot, in capture order.
    pub fn shots(&self) -> impl Iterator<Item = (ShotIndex, ShotId)> + '_ {
        self.shots_from(ShotIndex(0))
    }

    /// The frames of one shot, one per camera, in rig order.
    pub fn frames_of(&self, shot: ShotId) -> impl Iterator<Item = FrameId> {
        (0..self.camera_count).map(move |c| FrameId {
            shot,
            camera: CameraId(c),
        })
    }

    /// Frames taken before the shot at `index` starts.
    pub fn frames_before(&self, index: ShotIndex) -> usize {
        index.0.min(self.shot_count()) * usize::from(self.camera_count)
    }

    /// Whether a frame belongs to the plan.
    pub fn contains(&self, frame: &FrameId) -> bool {
        self.index_of(frame.shot).is_some() && frame.camera.0 < self.camera_count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_names_round_trip() {
        let f = FrameId {
            shot: ShotId {
                exposure_loop: LoopId(2),
                flash: FlashId(17),
            },
            camera: CameraId(103),
        };
        assert_eq!(f.to_string(), "loop2/L017/C103");
        assert_eq!("loop2/L017/C103".parse::<FrameId>().unwrap(), f);
        for bad in [
            "",
            "loop2/L017",
            "loop2/L017/C103/x",
            "loopX/L017/C103",
            "loop2/L/C1",
            "loop2/L-1/C1",
        ] {
            assert!(bad.parse::<FrameId>().is_err(), "{bad}");
        }
    }
}
