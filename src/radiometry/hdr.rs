//! The HDR image file: OpenEXR, f32 samples (136 dB is a ratio of about 6·10⁶, beyond
//! half float's precision), one file per (camera, flash), `HDR/LNNN/CNNN.exr`.
//!
//! Channels (one layer, scan lines, ZIP compression):
//! - `R`, `G`, `B` (f32): the merged value; with white balance, the BRDF in sr⁻¹ (a
//!   Lambertian standard of reflectance ρ reads ρ/π); without, the camera-linear signal
//!   at loop 0's exposure (`units` says which);
//! - `valid.R`, `valid.G`, `valid.B` (u32): the number of loops that were neither clipped
//!   nor in the noise floor; 0 where none was (the value is then a bound: see
//!   [`merge_group`](super::merge::merge_group));
//! - `flash_geometry` (f32): `G = cos θ_e·cos θ_i / r²` (m⁻²) of the flash at the plane
//!   point of the pixel, from the nominal geometry; radiance ∝ f_r·G, so the
//!   camera-linear value is `gain·G·f_r + offset`.
//!
//! Attributes (text unless noted): `paintdome.format_version` (i32, 1), `paintdome.camera`
//! (i32), `paintdome.flash` (i32), `paintdome.loops` (the loops merged, e.g. "0 1 2 3"),
//! `paintdome.relative_exposure` (per loop), `paintdome.units` ("brdf-per-sr" or
//! "camera-linear"), `paintdome.wb_gain` and `paintdome.wb_offset` (R G B),
//! `paintdome.calibration`, `paintdome.session`.

use std::collections::BTreeMap;
use std::path::Path;

use exr::prelude::*;

use super::{RadiometryError, io_err};

/// The HDR file format version this build writes.
pub const HDR_FORMAT_VERSION: i32 = 1;

/// The contents of one HDR file.
#[derive(Clone, Debug, PartialEq)]
pub struct HdrFile {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<[f32; 3]>,
    pub valid: Vec<[u32; 3]>,
    pub flash_geometry: Vec<f32>,
    /// The `paintdome.*` attributes (without the prefix), as text.
    pub attributes: BTreeMap<String, String>,
}

fn exr_err(path: &Path) -> impl FnOnce(exr::error::Error) -> RadiometryError + '_ {
    move |source| RadiometryError::Exr {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes an HDR file (through a temporary file renamed into place).
pub fn write_hdr(path: &Path, file: &HdrFile) -> std::result::Result<(), RadiometryError> {
    let n = file.width as usize * file.height as usize;
    if file.rgb.len() != n || file.valid.len() != n || file.flash_geometry.len() != n {
        return Err(RadiometryError::HdrFile {
            path: path.to_path_buf(),
            message: format!(
                "image of {}×{} with mismatched channel lengths",
                file.width, file.height
            ),
        });
    }
    // Nothing non-finite is ever written: the merge marks such pixels invalid instead.
    let bad_rgb = file.rgb.iter().position(|p| p.iter().any(|v| !v.is_finite()));
    let bad_geometry = file.flash_geometry.iter().position(|v| !v.is_finite());
    if let Some((what, i)) = bad_rgb
        .map(|i| ("R, G or B", i))
        .or(bad_geometry.map(|i| ("flash_geometry", i)))
    {
        let w = file.width.max(1) as usize;
        return Err(RadiometryError::HdrFile {
            path: path.to_path_buf(),
            message: format!(
                "{what} of pixel ({}, {}) is not finite: non-finite values are never written",
                i % w,
                i / w
            ),
        });
    }
    let mut channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::new();
    for (c, name) in ["R", "G", "B"].iter().enumerate() {
        channels.push(AnyChannel::new(
            *name,
            FlatSamples::F32(file.rgb.iter().map(|p| p[c]).collect()),
        ));
        channels.push(AnyChannel::new(
            format!("valid.{name}").as_str(),
            FlatSamples::U32(file.valid.iter().map(|p| p[c]).collect()),
        ));
    }
    channels.push(AnyChannel::new(
        "flash_geometry",
        FlatSamples::F32(file.flash_geometry.clone()),
    ));
    let mut attributes = LayerAttributes::default();
    attributes.other.insert(
        Text::from("paintdome.format_version"),
        AttributeValue::I32(HDR_FORMAT_VERSION),
    );
    for (k, v) in &file.attributes {
        let key = Text::new_or_none(format!("paintdome.{k}"));
        let value = Text::new_or_none(v);
        let (Some(key), Some(value)) = (key, value) else {
            return Err(RadiometryError::HdrFile {
                path: path.to_path_buf(),
                message: format!("attribute {k:?} = {v:?} is not representable in OpenEXR text"),
            });
        };
        attributes.other.insert(key, AttributeValue::Text(value));
    }
    let layer = Layer::new(
        (file.width as usize, file.height as usize),
        attributes,
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(channels),
    );
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    Image::from_layer(layer)
        .write()
        .to_file(&tmp)
        .map_err(exr_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Reads an HDR file written by [`write_hdr`].
pub fn read_hdr(path: &Path) -> std::result::Result<HdrFile, RadiometryError> {
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(exr_err(path))?;
    let layer = &image.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let n = w * h;
    let bad = |message: String| RadiometryError::HdrFile {
        path: path.to_path_buf(),
        message,
    };
    let channel = |name: &str| {
        layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == name)
            .ok_or_else(|| bad(format!("no channel {name:?}")))
    };
    let mut rgb = vec![[0f32; 3]; n];
    let mut valid = vec![[0u32; 3]; n];
    for (c, name) in ["R", "G", "B"].iter().enumerate() {
        for (i, v) in channel(name)?.sample_data.values_as_f32().enumerate().take(n) {
            rgb[i][c] = v;
        }
        match &channel(&format!("valid.{name}"))?.sample_data {
            FlatSamples::U32(v) => {
                for (i, x) in v.iter().enumerate().take(n) {
                    valid[i][c] = *x;
                }
            }
            _ => return Err(bad(format!("channel valid.{name} is not u32"))),
        }
    }
    let flash_geometry = channel("flash_geometry")?.sample_data.values_as_f32().collect();
    let mut attributes = BTreeMap::new();
    for (k, v) in &layer.attributes.other {
        let key = k.to_string();
        if let Some(key) = key.strip_prefix("paintdome.") {
            let value = match v {
                AttributeValue::Text(t) => t.to_string(),
                AttributeValue::I32(i) => i.to_string(),
                other => format!("{other:?}"),
            };
            attributes.insert(key.to_string(), value);
        }
    }
    Ok(HdrFile {
        width: u32::try_from(w).unwrap_or(u32::MAX),
        height: u32::try_from(h).unwrap_or(u32::MAX),
        rgb,
        valid,
        flash_geometry,
        attributes,
    })
}
