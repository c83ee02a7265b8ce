//! Rig description files: the dome's cameras, flashes, sample, standards and exposure loops.
//!
//! A rig is a TOML file (format in README.md, "Rig files"). [`Rig::load`] parses it with
//! `deny_unknown_fields` and validates it; every problem names the file, the line, the
//! field path and, where there is one, the camera. [`bonn`] generates the 151-camera
//! layout of the paper's dome; [`target`] reads the LED board the cameras are
//! geometrically calibrated with.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::geometry::{self, CameraModel, Intrinsics, Pose};

pub mod bonn;
pub mod target;
pub mod toml_file;

pub use toml_file::FieldProblem;
use toml_file::{Rejected, camera_suffix, format_problems};

/// The rig file format version this build reads and writes.
pub const RIG_FORMAT_VERSION: u32 = 1;

/// Largest image side (sensor or read-out) this build processes, pixels. The paper's
/// Canon G9 is 4000×3000; 16384 leaves room for any current camera.
pub const MAX_IMAGE_SIDE_PX: u32 = 16384;

/// Largest image (sensor or read-out) this build processes, pixels: 2^28 (a 16384² image
/// is 2^28), so that `width·height` and its 3 bytes (RGB) or 12 bytes (f32 RGB) per
/// pixel stay far from `u32` and memory limits (an f32 RGB image of 2^28 pixels is 3 GiB).
pub const MAX_IMAGE_PIXELS: u64 = 1 << 28;

/// Most cameras (and so flashes) in a rig: Bonn's dome has 151; a plan has
/// loops × cameras² frames, 10⁶ per loop at this limit.
pub const MAX_CAMERAS: usize = 1024;

/// Most exposure loops in a rig: the paper uses 4 to reach 136 dB.
pub const MAX_LOOPS: usize = 16;

/// Most reflectance standards in a rig: the paper's dome has 4; they are checked
/// pairwise for overlap.
pub const MAX_STANDARDS: usize = 64;

/// Why a `width`×`height` image is outside what this build processes, if it is.
pub fn image_size_problem(width: u32, height: u32) -> Option<String> {
    if width == 0 || height == 0 {
        return Some(format!("{width}×{height} is empty"));
    }
    let pixels = u64::from(width) * u64::from(height);
    (width > MAX_IMAGE_SIDE_PX || height > MAX_IMAGE_SIDE_PX || pixels > MAX_IMAGE_PIXELS).then(|| {
        format!(
            "{width}×{height} exceeds the limit of {MAX_IMAGE_SIDE_PX} px per side and {MAX_IMAGE_PIXELS} px in all"
        )
    })
}

/// A validated rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    /// Must be [`RIG_FORMAT_VERSION`].
    pub format_version: u32,
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Dome radius: the nominal camera distance from the sample centre, metres.
    pub radius_m: f64,
    pub sample: SampleSpec,
    /// Near-Lambertian reflectance standards lying in the sample plane beside the sample.
    #[serde(default)]
    pub standards: Vec<ReflectanceStandard>,
    /// Exposure loops in capture order, darkest first.
    #[serde(default)]
    pub loops: Vec<ExposureLoop>,
    /// Cameras in rig order; `id` equals the position.
    #[serde(default)]
    pub cameras: Vec<CameraSpec>,
}

/// The planar paint sample, centred at the origin in the plane z = 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleSpec {
    /// Edge length of the square sample, metres.
    pub size_m: f64,
}

/// A white reflectance standard: a square of certified diffuse reflectance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReflectanceStandard {
    pub name: String,
    /// Certified hemispherical reflectance, 0–1.
    pub reflectance: f64,
    /// Centre of the square, metres; z must be 0.
    pub center_m: [f64; 3],
    /// Edge length, metres.
    pub size_m: f64,
}

/// One exposure loop: a flash quantity and an ISO for every shot of the loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExposureLoop {
    /// 0-based, darkest first.
    pub index: u8,
    /// Flash quantity step: 0 is full power, higher is less (FQ2 < FQ1 < FQ0).
    pub flash_quantity: u8,
    pub iso: u16,
    /// Exposure relative to loop 0, nominal: the true ratio is calibrated (radiometry).
    pub nominal_relative_exposure: f64,
}

impl ExposureLoop {
    /// The paper's notation, e.g. "FQ2/ISO50".
    pub fn label(&self) -> String {
        format!("FQ{}/ISO{}", self.flash_quantity, self.iso)
    }
}

/// How a camera's flash output and ISO are controlled over PTP.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VendorProfile {
    /// Canon PowerShot remote-release family (flash 0xD00A, ISO 0xD01C).
    CanonPowershot,
    /// Canon EOS (0x910F family).
    CanonEos,
    /// Nikon, FlashModeManualPower 0xD16D.
    Nikon,
    /// Standard PTP properties only: no flash-quantity control.
    Generic,
}

impl fmt::Display for VendorProfile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            VendorProfile::CanonPowershot => "canon-powershot",
            VendorProfile::CanonEos => "canon-eos",
            VendorProfile::Nikon => "nikon",
            VendorProfile::Generic => "generic",
        })
    }
}

/// How a physical camera is recognised: by USB serial, never by port path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UsbIdentity {
    pub vendor_id: u16,
    pub product_id: u16,
    pub serial: String,
}

/// Sensor readout size at full resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub width_px: u32,
    pub height_px: u32,
}

/// A camera's built-in flash, the light source of its flash id.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlashSpec {
    /// Centre of the flash window in the camera frame (x right, y down, z forward), metres.
    pub offset_m: [f64; 3],
    /// Width (camera x) and height (camera y) of the emitting window, metres. The window
    /// faces along the optical axis.
    pub window_m: [f64; 2],
}

/// One camera of the rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// 0-based position in the rig; also the id of its flash.
    pub id: u16,
    /// Nominal projection centre, metres.
    pub position_m: [f64; 3],
    /// A point on the optical axis (normally the sample centre), metres.
    pub aim_m: [f64; 3],
    /// Rotation about the optical axis, degrees; 0 puts image "up" towards world +z.
    #[serde(default)]
    pub roll_deg: f64,
    pub usb: UsbIdentity,
    pub vendor_profile: VendorProfile,
    pub sensor: SensorSpec,
    /// Nominal intrinsics at full sensor resolution.
    pub intrinsics: Intrinsics,
    pub flash: FlashSpec,
}

impl CameraSpec {
    /// The nominal pose. Valid for a validated rig.
    pub fn pose(&self) -> Pose {
        Pose::look_at(
            Point3::from(self.position_m),
            Point3::from(self.aim_m),
            self.roll_deg,
        )
        .expect("validated rig: camera position differs from its aim point")
    }

    /// The nominal camera at full resolution, or read out at `resolution` (w, h).
    pub fn camera_model(&self, resolution: Option<(u32, u32)>) -> CameraModel {
        let full = (self.sensor.width_px, self.sensor.height_px);
        let (w, h) = resolution.unwrap_or(full);
        CameraModel {
            pose: self.pose(),
            intrinsics: self.intrinsics.scaled(full, (w, h)),
            width_px: w,
            height_px: h,
        }
    }

    /// Nominal flash window centre in world coordinates.
    pub fn flash_center(&self) -> Point3<f64> {
        self.pose().to_world(&Point3::from(self.flash.offset_m))
    }

    /// (θ, φ) of the camera position in degrees, seen from the sample centre.
    pub fn theta_phi_deg(&self) -> (f64, f64) {
        geometry::spherical_from_direction(&Point3::from(self.position_m).coords)
    }

    pub fn distance_m(&self) -> f64 {
        Point3::from(self.position_m).coords.norm()
    }
}

impl SampleSpec {
    /// The four corners of the sample square in the plane z = 0.
    pub fn corners(&self) -> [Point3<f64>; 4] {
        let h = self.size_m / 2.0;
        [(-h, -h), (h, -h), (h, h), (-h, h)].map(|(x, y)| Point3::new(x, y, 0.0))
    }

    pub fn contains(&self, x: f64, y: f64) -> bool {
        let h = self.size_m / 2.0;
        x.abs() <= h && y.abs() <= h
    }
}

/// One problem found in a rig file.
pub type RigProblem = FieldProblem;

/// A rig file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("{}: cannot read rig file: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}:{line}:{column}: {message}{}", path.display(), camera_suffix(*camera))]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        camera: Option<u16>,
        message: String,
    },
    #[error("{}: invalid rig ({} problem{}):\n{}", path.display(), problems.len(),
        if problems.len() == 1 { "" } else { "s" }, format_problems(path, problems))]
    Invalid {
        path: PathBuf,
        problems: Vec<RigProblem>,
    },
}

impl RigError {
    /// The individual validation problems (empty for read and parse errors).
    pub fn problems(&self) -> &[RigProblem] {
        match self {
            RigError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

impl Rig {
    /// Reads, parses and validates a rig file.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        let text = std::fs::read_to_string(path).map_err(|source| RigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Rig::from_toml(&text, path)
    }

    /// Parses and validates rig TOML; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Rig, RigError> {
        let path = path.to_path_buf();
        toml_file::parse_validated(text, |l, line| l.camera_index_at_line(line), Rig::problems).map_err(|r| {
            match r {
                Rejected::Parse {
                    line,
                    column,
                    camera,
                    message,
                } => RigError::Parse {
                    path,
                    line,
                    column,
                    camera,
                    message,
                },
                Rejected::Invalid(problems) => RigError::Invalid { path, problems },
            }
        })
    }

    /// Everything wrong with the rig; empty if it is valid. Lines are not yet set.
    pub fn problems(&self) -> Vec<RigProblem> {
        let mut out: Vec<RigProblem> =
            toml_file::format_version_problem(self.format_version, RIG_FORMAT_VERSION)
                .into_iter()
                .collect();
        let mut bad = |field: String, camera: Option<u16>, message: String| {
            out.push(FieldProblem::new(field, camera, message))
        };
        if !(self.radius_m.is_finite() && self.radius_m > 0.0) {
            bad(
                "radius_m".into(),
                None,
                format!("dome radius must be positive, got {}", self.radius_m),
            );
        }
        let s = self.sample.size_m;
        if !(s.is_finite() && s > 0.0 && s < self.radius_m) {
            bad(
                "sample.size_m".into(),
                None,
                format!("sample size must be positive and below the dome radius, got {s}"),
            );
        }

        // Exposure loops.
        if self.loops.is_empty() {
            bad(
                "loops".into(),
                None,
                "no exposure loops: at least one [[loops]] entry is required".into(),
            );
        }
        if self.loops.len() > MAX_LOOPS {
            bad(
                "loops".into(),
                None,
                format!(
                    "{} exposure loops exceed the limit of {MAX_LOOPS}",
                    self.loops.len()
                ),
            );
            return out;
        }
        if self.standards.len() > MAX_STANDARDS {
            bad(
                "standards".into(),
                None,
                format!(
                    "{} reflectance standards exceed the limit of {MAX_STANDARDS}",
                    self.standards.len()
                ),
            );
            return out;
        }
        if self.cameras.len() > MAX_CAMERAS {
            bad(
                "cameras".into(),
                None,
                format!("{} cameras exceed the limit of {MAX_CAMERAS}", self.cameras.len()),
            );
            return out;
        }
        let n_loops = self.loops.len();
        for k in 0..n_loops {
            if !self.loops.iter().any(|l| usize::from(l.index) == k) {
                bad(
                    "loops".into(),
                    None,
                    format!(
                        "exposure loop {k} is missing (loops are numbered 0..{})",
                        n_loops - 1
                    ),
                );
            }
        }
        for (i, l) in self.loops.iter().enumerate() {
            if let Some(j) = self.loops[..i].iter().position(|o| o.index == l.index) {
                bad(
                    format!("loops[{i}].index"),
                    None,
                    format!("exposure loop {} is defined twice (also entry {j})", l.index),
                );
            } else if usize::from(l.index) != i {
                bad(
                    format!("loops[{i}].index"),
                    None,
                    format!(
                        "loop entries must be in index order: entry {i} has index {}",
                        l.index
                    ),
                );
            }
            if l.iso == 0 {
                bad(format!("loops[{i}].iso"), None, "ISO must be positive".into());
            }
            let e = l.nominal_relative_exposure;
            if !(e.is_finite() && e > 0.0) {
                bad(
                    format!("loops[{i}].nominal_relative_exposure"),
                    None,
                    format!("must be positive, got {e}"),
                );
            }
            if i > 0 && e <= self.loops[i - 1].nominal_relative_exposure {
                bad(
                    format!("loops[{i}].nominal_relative_exposure"),
                    None,
                    format!(
                        "loops run darkest first: {e} is not above loop {}'s {}",
                        i - 1,
                        self.loops[i - 1].nominal_relative_exposure
                    ),
                );
            }
        }

        // Reflectance standards.
        for (i, st) in self.standards.iter().enumerate() {
            if !(st.reflectance > 0.0 && st.reflectance < 1.0) {
                bad(
                    format!("standards[{i}].reflectance"),
                    None,
                    format!("reflectance must lie in (0, 1), got {}", st.reflectance),
                );
            }
            if !(st.size_m > 0.0 && st.size_m.is_finite()) {
                bad(
                    format!("standards[{i}].size_m"),
                    None,
                    format!("size must be positive, got {}", st.size_m),
                );
            }
            if st.center_m[2].abs() > 1e-6 {
                bad(
                    format!("standards[{i}].center_m"),
                    None,
                    "standards lie in the sample plane: z must be 0".into(),
                );
            }
            let reach = (s + st.size_m) / 2.0;
            if st.center_m[0].abs() < reach && st.center_m[1].abs() < reach {
                bad(
                    format!("standards[{i}].center_m"),
                    None,
                    format!("standard {:?} overlaps the sample", st.name),
                );
            }
            for (j, other) in self.standards.iter().enumerate().take(i) {
                let reach = (st.size_m + other.size_m) / 2.0;
                if (st.center_m[0] - other.center_m[0]).abs() < reach
                    && (st.center_m[1] - other.center_m[1]).abs() < reach
                {
                    bad(
                        format!("standards[{i}].center_m"),
                        None,
                        format!("standard {:?} overlaps standard {j} {:?}", st.name, other.name),
                    );
                }
            }
        }

        // Cameras.
        if self.cameras.is_empty() {
            bad(
                "cameras".into(),
                None,
                "no cameras: at least one [[cameras]] entry is required".into(),
            );
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            let at = |f: &str| format!("cameras[{i}].{f}");
            let id = Some(cam.id);
            if let Some(j) = self.cameras[..i].iter().position(|o| o.id == cam.id) {
                bad(
                    at("id"),
                    id,
                    format!("duplicate camera id {} (also entry {j})", cam.id),
                );
            } else if usize::from(cam.id) != i {
                bad(
                    at("id"),
                    id,
                    format!("camera ids are 0-based in rig order: entry {i} has id {}", cam.id),
                );
            }
            if cam.usb.serial.trim().is_empty() {
                bad(
                    at("usb.serial"),
                    id,
                    "USB serial is empty: cameras are matched to positions by serial".into(),
                );
            } else if let Some(j) = self.cameras[..i]
                .iter()
                .position(|o| o.usb.serial == cam.usb.serial)
            {
                bad(
                    at("usb.serial"),
                    id,
                    format!(
                        "duplicate USB serial {:?} (also camera {})",
                        cam.usb.serial, self.cameras[j].id
                    ),
                );
            }
            let p = Point3::from(cam.position_m);
            if !p.coords.iter().all(|v| v.is_finite()) || !cam.aim_m.iter().all(|v| v.is_finite()) {
                bad(at("position_m"), id, "position and aim must be finite".into());
                continue;
            }
            if p.z <= 0.0 {
                bad(
                    at("position_m"),
                    id,
                    format!("camera is below the horizon (z = {} m)", p.z),
                );
                continue;
            }
            let dist = p.coords.norm();
            if self.radius_m > 0.0 && (dist - self.radius_m).abs() > 0.25 * self.radius_m {
                bad(
                    at("position_m"),
                    id,
                    format!(
                        "camera is {dist:.3} m from the sample centre, off the dome radius {} m by more than 25 %",
                        self.radius_m
                    ),
                );
            }
            let Some(pose) = Pose::look_at(p, Point3::from(cam.aim_m), cam.roll_deg) else {
                bad(at("aim_m"), id, "aim point equals the camera position".into());
                continue;
            };
            let axis = geometry::Ray {
                origin: p,
                direction: pose.forward(),
            };
            match axis.hit_sample_plane() {
                Some(hit) if self.sample.contains(hit.x, hit.y) => {}
                Some(hit) => bad(
                    at("aim_m"),
                    id,
                    format!(
                        "camera is not aimed at the sample: its optical axis meets the sample plane at ({:.4}, {:.4}) m, outside the {} m sample",
                        hit.x, hit.y, s
                    ),
                ),
                None => bad(
                    at("aim_m"),
                    id,
                    "camera is not aimed at the sample: its optical axis never meets the sample plane".into(),
                ),
            }

            let sensor = cam.sensor;
            if let Some(problem) = image_size_problem(sensor.width_px, sensor.height_px) {
                bad(at("sensor"), id, format!("sensor {problem}"));
                continue;
            }
            let k = &cam.intrinsics;
            if !(k.fx_px > 0.0 && k.fy_px > 0.0 && k.fx_px.is_finite() && k.fy_px.is_finite()) {
                bad(at("intrinsics"), id, "focal lengths must be positive".into());
                continue;
            }
            if !(0.0..=f64::from(sensor.width_px)).contains(&k.cx_px)
                || !(0.0..=f64::from(sensor.height_px)).contains(&k.cy_px)
            {
                bad(
                    at("intrinsics"),
                    id,
                    format!(
                        "principal point ({}, {}) lies outside the {}×{} sensor",
                        k.cx_px, k.cy_px, sensor.width_px, sensor.height_px
                    ),
                );
            }
            if k.k1.abs() >= 1.0 || k.k2.abs() >= 1.0 {
                bad(
                    at("intrinsics"),
                    id,
                    format!(
                        "radial distortion k1 = {}, k2 = {} is implausibly large",
                        k.k1, k.k2
                    ),
                );
            }
            let model = cam.camera_model(None);
            let in_view = |q: &Point3<f64>| {
                model.project(q).is_some_and(|px: Point2<f64>| {
                    px.x >= -0.5
                        && px.y >= -0.5
                        && px.x <= f64::from(sensor.width_px) - 0.5
                        && px.y <= f64::from(sensor.height_px) - 0.5
                })
            };
            if !self.sample.corners().iter().all(in_view) {
                bad(
                    at("intrinsics"),
                    id,
                    "the whole sample is not in the camera's field of view".into(),
                );
            }

            let off = nalgebra::Vector3::from(cam.flash.offset_m);
            let r = off.norm();
            if !(0.005..=0.15).contains(&r) || off.z.abs() > 0.05 {
                bad(
                    at("flash.offset_m"),
                    id,
                    format!(
                        "flash offset {:?} m is out of range: 5 mm to 15 cm from the lens, |z| ≤ 5 cm",
                        cam.flash.offset_m
                    ),
                );
            }
            let [w, h] = cam.flash.window_m;
            if !(w > 0.0 && h > 0.0 && w <= 0.05 && h <= 0.05) {
                bad(
                    at("flash.window_m"),
                    id,
                    format!("flash window {w} × {h} m is out of range (0, 5 cm]"),
                );
            }
        }
        out
    }

    /// The rig as TOML in the layout `paintdome rig generate` writes: one inline table per
    /// field group, so that one camera reads as one block.
    pub fn to_toml(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let f = |v: f64| format!("{v:?}");
        let v3 = |v: [f64; 3]| format!("[{}, {}, {}]", f(v[0]), f(v[1]), f(v[2]));
        let _ = writeln!(s, "format_version = {}", self.format_version);
        let _ = writeln!(s, "name = {}", toml_str(&self.name));
        let _ = writeln!(s, "description = {}", toml_str(&self.description));
        let _ = writeln!(s, "radius_m = {}", f(self.radius_m));
        let _ = writeln!(s, "\n[sample]\nsize_m = {}", f(self.sample.size_m));
        for st in &self.standards {
            let _ = writeln!(
                s,
                "\n[[standards]]\nname = {}\nreflectance = {}\ncenter_m = {}\nsize_m = {}",
                toml_str(&st.name),
                f(st.reflectance),
                v3(st.center_m),
                f(st.size_m)
            );
        }
        for l in &self.loops {
            let _ = writeln!(
                s,
                "\n[[loops]]\nindex = {}\nflash_quantity = {}\niso = {}\nnominal_relative_exposure = {}",
                l.index,
                l.flash_quantity,
                l.iso,
                f(l.nominal_relative_exposure)
            );
        }
        for c in &self.cameras {
            let k = &c.intrinsics;
            let _ = writeln!(
                s,
                "\n[[cameras]]\nid = {}\nposition_m = {}\naim_m = {}\nroll_deg = {}\n\
                 usb = {{ vendor_id = 0x{:04x}, product_id = 0x{:04x}, serial = {} }}\n\
                 vendor_profile = \"{}\"\nsensor = {{ width_px = {}, height_px = {} }}\n\
                 intrinsics = {{ fx_px = {}, fy_px = {}, cx_px = {}, cy_px = {}, k1 = {}, k2 = {} }}\n\
                 flash = {{ offset_m = {}, window_m = [{}, {}] }}",
                c.id,
                v3(c.position_m),
                v3(c.aim_m),
                f(c.roll_deg),
                c.usb.vendor_id,
                c.usb.product_id,
                toml_str(&c.usb.serial),
                c.vendor_profile,
                c.sensor.width_px,
                c.sensor.height_px,
                f(k.fx_px),
                f(k.fy_px),
                f(k.cx_px),
                f(k.cy_px),
                f(k.k1),
                f(k.k2),
                v3(c.flash.offset_m),
                f(c.flash.window_m[0]),
                f(c.flash.window_m[1]),
            );
        }
        s
    }
}

fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

impl Rig {
    /// A readable description: cameras, standards, loops and the plan's size.
    pub fn describe(&self) -> String {
        use std::fmt::Write;
        let plan = crate::plan::CapturePlan::from_rig(self);
        let mut s = String::new();
        let _ = writeln!(s, "rig {}: {}", self.name, self.description);
        let _ = writeln!(
            s,
            "dome radius {} m, sample {} m square",
            self.radius_m, self.sample.size_m
        );
        let _ = writeln!(s, "\ncameras ({}):", self.cameras.len());
        let _ = writeln!(
            s,
            "  {:>4}  {:>6}  {:>8}  {:>8}  {:<18}  {:<16}  sensor",
            "id", "θ (°)", "φ (°)", "dist (m)", "serial", "profile"
        );
        for c in &self.cameras {
            let (t, p) = c.theta_phi_deg();
            let _ = writeln!(
                s,
                "  {:>4}  {:>6.2}  {:>8.2}  {:>8.4}  {:<18}  {:<16}  {}×{}",
                c.id,
                t,
                p,
                c.distance_m(),
                c.usb.serial,
                c.vendor_profile.to_string(),
                c.sensor.width_px,
                c.sensor.height_px
            );
        }
        let _ = writeln!(s, "\nreflectance standards ({}):", self.standards.len());
        for st in &self.standards {
            let _ = writeln!(
                s,
                "  {:<12} ρ = {:>6.1} %  at ({:+.4}, {:+.4}) m, {} mm square",
                st.name,
                st.reflectance * 100.0,
                st.center_m[0],
                st.center_m[1],
                st.size_m * 1000.0
            );
        }
        let _ = writeln!(s, "\nexposure loops ({}), darkest first:", self.loops.len());
        for l in &self.loops {
            let _ = writeln!(
                s,
                "  loop{}  {:<12} nominal relative exposure {}",
                l.index,
                l.label(),
                l.nominal_relative_exposure
            );
        }
        let _ = writeln!(
            s,
            "\nplan: {} loops × {} flashes = {} shots, {} frames, {} HDR images",
            plan.loops.len(),
            plan.flash_count,
            plan.shot_count(),
            plan.frame_count(),
            plan.hdr_image_count()
        );
        s
    }
}
