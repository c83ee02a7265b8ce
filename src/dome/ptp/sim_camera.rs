//! Simulated PTP cameras of a simulated dome: [`CameraResponder`]s that share one
//! [`SharedLight`] and render their frames with the simulator ([`SimScene::frame`], then
//! [`sensor::encode`]), so a [`PtpDome`](super::backend::PtpDome) over them delivers the
//! frames a [`SimDome`](crate::dome::sim::SimDome) of the same scene delivers.
//!
//! The simulator renders one flash per frame, identified by (camera, flash, exposure loop).
//! A camera knows its ISO and its own flash-quantity step, not the loop: the loop is the
//! first of the rig whose flash quantity and ISO match the camera's (unique in the
//! committed rigs). An exposure that saw no flash, or several, cannot be rendered and
//! answers GeneralError when its object is asked for.
//!
//! A dark exposure shows the LED board where a [`SimBoard`] says it stands: the operator's
//! step of a geometric calibration, as [`SimDome::place_board`](crate::dome::sim::SimDome::place_board)
//! is for the direct simulated dome.

use std::sync::{Arc, Mutex};

use super::backend::ExposureControls;
use super::codec::ObjectFormat;
use super::responder::{CameraResponder, CameraSpec, Exposure, FrameSource, SharedLight};
use crate::dome::sim::{SimScene, sensor};
use crate::dome::{ExposureSetting, ImageEncoding};
use crate::geometry::Pose;
use crate::rig::VendorProfile;
use crate::rig::target::LedTarget;

/// Where the LED board stands in a simulated dome (board → world), if it is in; shared by
/// every simulated camera of the dome.
#[derive(Clone, Default)]
pub struct SimBoard(Arc<Mutex<Option<(LedTarget, Pose)>>>);

impl SimBoard {
    /// Puts the board into the dome at `board_to_world`, or takes it out.
    pub fn place(&self, board: Option<(LedTarget, Pose)>) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = board;
    }

    pub fn current(&self) -> Option<(LedTarget, Pose)> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// Renders a camera's captures with the simulator.
pub struct SimFrames {
    scene: Arc<SimScene>,
    camera: u16,
    board: SimBoard,
}

impl SimFrames {
    pub fn new(scene: Arc<SimScene>, camera: u16, board: SimBoard) -> SimFrames {
        SimFrames { scene, camera, board }
    }
}

impl FrameSource for SimFrames {
    fn format(&self) -> ObjectFormat {
        match self.scene.config.encoding {
            ImageEncoding::Png => ObjectFormat::PNG,
            ImageEncoding::Jpeg => ObjectFormat::EXIF_JPEG,
        }
    }

    fn render(&mut self, exposure: &Exposure) -> Result<Vec<u8>, String> {
        if exposure.flashes.is_empty() {
            // A dark exposure: the LED board if it stands in the dome, else the sensor's
            // dark frame, at the camera's ISO.
            let board = self.board.current();
            let image = self
                .scene
                .dark_frame(self.camera, board.as_ref(), exposure.iso)
                .map_err(|e| e.to_string())?;
            return sensor::encode(&image, self.scene.config.encoding).map_err(|e| e.to_string());
        }
        let [flash] = exposure.flashes[..] else {
            return Err(format!(
                "the simulator renders one flash per frame; this exposure saw {}",
                exposure.flashes.len()
            ));
        };
        let rig = &self.scene.rig;
        let lp = rig
            .loops
            .iter()
            .find(|l| l.flash_quantity == exposure.flash_quantity && l.iso == exposure.iso)
            .ok_or_else(|| {
                format!(
                    "no exposure loop of rig {} has FQ{} at ISO{}",
                    rig.name, exposure.flash_quantity, exposure.iso
                )
            })?;
        let setting = ExposureSetting::from_loop(lp);
        let image = self
            .scene
            .frame(self.camera, flash.flash, flash.quantity, &setting)
            .map_err(|e| e.to_string())?;
        sensor::encode(&image, self.scene.config.encoding).map_err(|e| e.to_string())
    }
}

/// One responder per rig camera, in rig order: serial = the rig's `usb.serial`, flash id =
/// its position, the flash-quantity property of `controls(profile)`, one light shared by
/// all, frames from `scene`, no LED board.
pub fn sim_responders(
    scene: &Arc<SimScene>,
    controls: impl Fn(VendorProfile) -> ExposureControls,
) -> Vec<CameraResponder> {
    sim_responders_with_board(scene, controls, &SimBoard::default())
}

/// As [`sim_responders`], with the LED board where `board` places it.
pub fn sim_responders_with_board(
    scene: &Arc<SimScene>,
    controls: impl Fn(VendorProfile) -> ExposureControls,
    board: &SimBoard,
) -> Vec<CameraResponder> {
    let light = SharedLight::new();
    scene
        .rig
        .cameras
        .iter()
        .map(|cam| {
            let spec = CameraSpec {
                model: "simulated dome camera".to_string(),
                serial_number: cam.usb.serial.clone(),
                flash_id: cam.id,
                flash_quantity: controls(cam.vendor_profile)
                    .flash_quantity
                    .and_then(|c| c.descriptor()),
                ..CameraSpec::default()
            };
            CameraResponder::new(spec)
                .with_light(light.clone())
                .with_frames(Box::new(SimFrames::new(Arc::clone(scene), cam.id, board.clone())))
        })
        .collect()
}
