//! Helpers shared by the stage modules: repository files, the committed rigs and the LED
//! target, board poses.

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Rotation3};
use paintdome::geometry::Pose;
use paintdome::rig::Rig;
use paintdome::rig::target::LedTarget;

/// The committed LED calibration target.
pub const TARGET_FILE: &str = "calibration/led-target-11x11.toml";

/// A file of the repository, by its path from the root.
pub fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

pub fn target() -> LedTarget {
    LedTarget::load(&repo(TARGET_FILE)).expect("the committed LED target is valid")
}

pub fn mini_dome() -> Rig {
    Rig::load(&repo("rigs/mini-dome.toml")).expect("the committed mini dome is valid")
}

/// The board on the sample plane, centred.
pub fn identity() -> Pose {
    Pose {
        rotation: Rotation3::identity(),
        center: Point3::origin(),
    }
}

/// The board turned 25° about its normal, tilted by 2–3° and moved by millimetres off the
/// sample plane.
pub fn tilted() -> Pose {
    Pose {
        rotation: Rotation3::from_euler_angles(3f64.to_radians(), -2f64.to_radians(), 25f64.to_radians()),
        center: Point3::new(0.004, -0.003, 0.002),
    }
}
