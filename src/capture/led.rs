//! Frames of the LED target for geometric calibration (paper §4.1): with the board at one
//! placement, every camera exposes in darkness, no flash fired.
//!
//! On disk, under a calibration capture directory: `PK/CNNN.png` for placement K and
//! camera NNN, written through a temporary file and renamed, so a frame is whole or absent.
//! A camera that fails is reported and skipped; the others' frames are kept.

use std::path::{Path, PathBuf};

use futures::future::join_all;

use crate::dome::{Dome, DomeError, ExposureSetting};
use crate::plan::CameraId;

/// What happened to one camera's frame of one placement.
#[derive(Clone, Debug, PartialEq)]
pub struct LedFrameOutcome {
    pub camera: CameraId,
    /// The stored frame, or why there is none.
    pub result: Result<PathBuf, String>,
}

/// A placement that could not be exposed at all.
#[derive(Debug, thiserror::Error)]
pub enum LedCaptureError {
    #[error("placement {placement}: the dark exposure failed: {source}")]
    Expose { placement: usize, source: DomeError },
    #[error("placement {placement}: no camera could be armed")]
    NothingArmed { placement: usize },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
}

/// The path of one LED frame in a calibration capture directory.
pub fn led_frame_path(dir: &Path, placement: usize, camera: CameraId, extension: &str) -> PathBuf {
    dir.join(format!("P{placement}"))
        .join(format!("{camera}.{extension}"))
}

/// Transient errors (busy, timeout, bad image) are retried this often per operation.
const RETRIES: usize = 2;

async fn retry<T, F, Fut>(mut op: F) -> Result<T, DomeError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, DomeError>>,
{
    let mut attempt = 0;
    loop {
        match op().await {
            Err(e) if e.is_transient() && attempt < RETRIES => attempt += 1,
            r => return r,
        }
    }
}

/// Exposes `cameras` in darkness with the board at `placement` (placed beforehand) and
/// stores their frames under `dir`. Each camera's outcome is returned in `cameras` order.
pub async fn capture_led_placement<D: Dome>(
    dome: &D,
    cameras: &[CameraId],
    setting: ExposureSetting,
    placement: usize,
    dir: &Path,
) -> Result<Vec<LedFrameOutcome>, LedCaptureError> {
    let prepared = join_all(cameras.iter().map(|&camera| async move {
        retry(|| dome.set_exposure(camera, setting)).await?;
        retry(|| dome.arm(camera)).await
    }))
    .await;
    if prepared.iter().all(Result::is_err) && !cameras.is_empty() {
        return Err(LedCaptureError::NothingArmed { placement });
    }
    dome.expose_dark()
        .await
        .map_err(|source| LedCaptureError::Expose { placement, source })?;
    let fetched = join_all(cameras.iter().zip(prepared).map(|(&camera, armed)| async move {
        match armed {
            Err(e) => Err(e),
            Ok(()) => dome.fetch_frame(camera).await,
        }
    }))
    .await;
    let mut out = Vec::with_capacity(cameras.len());
    for (&camera, frame) in cameras.iter().zip(fetched) {
        let result = match frame {
            Err(e) => Err(e.to_string()),
            Ok(frame) => {
                let path = led_frame_path(dir, placement, camera, frame.encoding.extension());
                write_atomically(&path, &frame.bytes)?;
                Ok(path)
            }
        };
        out.push(LedFrameOutcome { camera, result });
    }
    Ok(out)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), LedCaptureError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LedCaptureError::Io { path, source }
    };
    let parent = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let tmp = path.with_extension("part");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dome::sim::{SimConfig, SimDome};
    use crate::geometry::Pose;
    use crate::model::Paint;
    use crate::rig::target::LedTarget;

    #[tokio::test]
    async fn the_sim_dome_photographs_the_board_in_darkness() {
        let rig = crate::rig::bonn::mini_dome();
        let paint = Paint::preset("silver-metallic").expect("preset");
        let config = SimConfig {
            resolution: (160, 120),
            supersample: 1,
            ..SimConfig::default()
        };
        let dome = SimDome::new(rig.clone(), &paint, config);
        let target = LedTarget::from_toml(
            include_str!("../../calibration/led-target-11x11.toml"),
            Path::new("led-target-11x11.toml"),
        )
        .expect("target");
        let dir = tempfile::tempdir().expect("tempdir");
        let cameras: Vec<CameraId> = rig.cameras.iter().map(|c| CameraId(c.id)).collect();
        let setting = ExposureSetting::from_loop(&rig.loops[0]);
        // Without the board: dark frames, nothing but black level and noise.
        let dark = capture_led_placement(&dome, &cameras[..1], setting, 0, dir.path())
            .await
            .expect("dark");
        let img = image::open(dark[0].result.as_ref().expect("stored"))
            .expect("png")
            .to_rgb8();
        let max_dark = img.pixels().map(|p| p.0[1]).max().unwrap_or(0);
        let flat = Pose {
            rotation: nalgebra::Rotation3::identity(),
            center: nalgebra::Point3::origin(),
        };
        dome.place_board(Some((target, flat)));
        let lit = capture_led_placement(&dome, &cameras, setting, 1, dir.path())
            .await
            .expect("lit");
        assert_eq!(lit.len(), cameras.len());
        let img = image::open(lit[0].result.as_ref().expect("stored"))
            .expect("png")
            .to_rgb8();
        let max_lit = img.pixels().map(|p| p.0[1]).max().unwrap_or(0);
        assert!(max_dark < 40 && max_lit > 100, "dark {max_dark}, lit {max_lit}");
        assert_eq!(
            lit[3].result.as_ref().expect("stored"),
            &dir.path().join("P1").join("C003.png")
        );
        // A flash shot after the dark exposure still renders the paint, not the board.
        assert!(dome.fetch_frame(cameras[0]).await.is_err(), "not armed again");
    }
}
