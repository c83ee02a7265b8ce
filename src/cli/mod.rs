//! The `paintdome` commands, one file per command family, each calling into the library;
//! `main.rs` parses the arguments and dispatches here.

pub mod bench;
pub mod btf;
pub mod calibrate;
pub mod capture;
pub mod demo;
pub mod fit;
pub mod radiometry;
pub mod render;
pub mod rig;
pub mod serve;
pub mod session;
pub mod sim;

/// A `WxH` frame or image size, each side 1..8192.
pub fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?}: expected WxH, e.g. 256x192"))?;
    let w: u32 = w.parse().map_err(|_| format!("{s:?}: bad width"))?;
    let h: u32 = h.parse().map_err(|_| format!("{s:?}: bad height"))?;
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(format!("{s:?}: width and height must be 1..8192"));
    }
    Ok((w, h))
}

/// `--geometric-calibration`: a file, `nominal`, or (absent) the session's default.
pub fn geometry_source(arg: Option<&str>) -> paintdome::radiometry::standards::GeometrySource {
    arg.map(paintdome::radiometry::standards::GeometrySource::from_arg)
        .unwrap_or_default()
}
