//! The layout of Bonn's "Dome 1", the device of the paper, and a small rig for tests.
//!
//! Directions follow btflib's `create_ubo_dome1_sampling.m`: rings of constant θ, each
//! with n cameras at φ = offset + k·360°/n, wrapped to [−180°, 180°). The same set
//! serves as view and light directions. Dome radius, sample size and the flash position
//! relative to the lens are not published; the values here are nominal and documented in
//! README.md.

use super::*;

/// One ring of cameras at constant polar angle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ring {
    pub theta_deg: f64,
    pub count: u16,
    pub phi_offset_deg: f64,
}

const fn ring(theta_deg: f64, count: u16, phi_offset_deg: f64) -> Ring {
    Ring {
        theta_deg,
        count,
        phi_offset_deg,
    }
}

/// The ten rings of Dome 1: 151 directions.
pub const DOME1_RINGS: [Ring; 10] = [
    ring(0.0, 1, 0.0),
    ring(11.0, 6, 15.0),
    ring(23.5, 12, 0.0),
    ring(30.0, 12, 15.0),
    ring(37.5, 12, 0.0),
    ring(45.0, 18, 0.0),
    ring(52.5, 18, 7.5),
    ring(60.0, 24, 0.0),
    ring(67.5, 24, 7.5),
    ring(75.0, 24, 0.0),
];

/// A 13-camera rig over the same θ range; every off-zenith camera has its mirror partner
/// (φ + 180°) in its ring, so specular configurations exist.
pub const MINI_RINGS: [Ring; 4] = [
    ring(0.0, 1, 0.0),
    ring(23.5, 4, 0.0),
    ring(45.0, 4, 45.0),
    ring(75.0, 4, 0.0),
];

/// (ring index, θ, φ) of every direction, in rig order.
pub fn ring_directions(rings: &[Ring]) -> Vec<(usize, f64, f64)> {
    let mut out = Vec::new();
    for (r, ring) in rings.iter().enumerate() {
        for k in 0..ring.count {
            let mut phi = ring.phi_offset_deg + f64::from(k) * 360.0 / f64::from(ring.count);
            while phi >= 180.0 {
                phi -= 360.0;
            }
            out.push((r, ring.theta_deg, phi));
        }
    }
    out
}

/// Everything about a generated rig except its directions.
#[derive(Clone, Debug)]
pub struct Layout {
    pub name: String,
    pub description: String,
    pub radius_m: f64,
    pub sample_size_m: f64,
    pub sensor: SensorSpec,
    pub intrinsics: Intrinsics,
    pub flash: FlashSpec,
    pub usb_vendor_id: u16,
    pub usb_product_id: u16,
    pub vendor_profile: VendorProfile,
}

impl Layout {
    /// Canon PowerShot G9 cameras (USB 04a9:315a, PTP mode, per libgphoto2's model
    /// table) at a nominal 1 m radius, zoomed so that an 18 × 13.6 cm field covers the
    /// 6.5 cm sample and the four standards.
    pub fn powershot_g9(name: &str, description: &str) -> Layout {
        Layout {
            name: name.into(),
            description: description.into(),
            radius_m: 1.0,
            sample_size_m: 0.065,
            sensor: SensorSpec {
                width_px: 4000,
                height_px: 3000,
            },
            intrinsics: Intrinsics {
                fx_px: 22000.0,
                fy_px: 22000.0,
                cx_px: 1999.5,
                cy_px: 1499.5,
                k1: -0.03,
                k2: 0.0,
            },
            flash: FlashSpec {
                offset_m: [0.03, -0.035, -0.005],
                window_m: [0.012, 0.007],
            },
            usb_vendor_id: 0x04a9,
            usb_product_id: 0x315a,
            vendor_profile: VendorProfile::CanonPowershot,
        }
    }

    /// The rig with one camera per direction, each aimed at the sample centre.
    pub fn build(&self, rings: &[Ring]) -> Rig {
        let cameras = ring_directions(rings)
            .into_iter()
            .enumerate()
            .map(|(i, (_, theta, phi))| {
                let d = geometry::direction_from_spherical(theta, phi).into_inner() * self.radius_m;
                let id = u16::try_from(i).expect("fewer than 65536 cameras");
                CameraSpec {
                    id,
                    position_m: [round_um(d.x), round_um(d.y), round_um(d.z)],
                    aim_m: [0.0, 0.0, 0.0],
                    roll_deg: 0.0,
                    usb: UsbIdentity {
                        vendor_id: self.usb_vendor_id,
                        product_id: self.usb_product_id,
                        serial: format!("UNASSIGNED-{id:03}"),
                    },
                    vendor_profile: self.vendor_profile,
                    sensor: self.sensor,
                    intrinsics: self.intrinsics,
                    flash: self.flash,
                }
            })
            .collect();
        Rig {
            format_version: RIG_FORMAT_VERSION,
            name: self.name.clone(),
            description: self.description.clone(),
            radius_m: self.radius_m,
            sample: SampleSpec {
                size_m: self.sample_size_m,
            },
            standards: default_standards(),
            loops: default_loops(),
            cameras,
        }
    }
}

/// Positions are written to 1 nm: exact enough, and stable text across platforms.
fn round_um(v: f64) -> f64 {
    (v * 1e9).round() / 1e9
}

/// Four standards of 2.3 %, 20 %, 50 % and 96.9 %, 15 mm squares at the sample's corners.
pub fn default_standards() -> Vec<ReflectanceStandard> {
    [
        ("white-2.3", 0.023, [-0.05, -0.05]),
        ("white-20", 0.20, [0.05, -0.05]),
        ("white-50", 0.50, [0.05, 0.05]),
        ("white-96.9", 0.969, [-0.05, 0.05]),
    ]
    .into_iter()
    .map(|(name, reflectance, [x, y])| ReflectanceStandard {
        name: name.into(),
        reflectance,
        center_m: [x, y, 0.0],
        size_m: 0.015,
    })
    .collect()
}

/// The paper's four loops, darkest first. Nominal exposures: each flash-quantity step is
/// 1/16 of the next (4 stops), and ISO400 is 8× ISO50, so the loops span 2048× (66 dB).
/// With a compressive 8-bit response resolving about 70 dB per frame, that reaches the
/// paper's 136 dB.
pub fn default_loops() -> Vec<ExposureLoop> {
    [(2, 50, 1.0), (1, 50, 16.0), (0, 50, 256.0), (0, 400, 2048.0)]
        .into_iter()
        .enumerate()
        .map(|(i, (fq, iso, e))| ExposureLoop {
            index: i as u8,
            flash_quantity: fq,
            iso,
            nominal_relative_exposure: e,
        })
        .collect()
}

/// `rigs/bonn-dome-151.toml`.
pub fn bonn_dome_151() -> Rig {
    Layout::powershot_g9(
        "bonn-dome-151",
        "Bonn Dome 1: 151 Canon PowerShot G9 cameras on a hemisphere; their flashes are the light sources.",
    )
    .build(&DOME1_RINGS)
}

/// `rigs/mini-dome.toml`.
pub fn mini_dome() -> Rig {
    Layout::powershot_g9(
        "mini-dome",
        "13 cameras over the Bonn dome's θ range, for fast tests.",
    )
    .build(&MINI_RINGS)
}

/// The generated rigs by name, as `paintdome rig generate` offers them.
pub fn generated(name: &str) -> Option<Rig> {
    match name {
        "bonn-dome-151" => Some(bonn_dome_151()),
        "mini-dome" => Some(mini_dome()),
        _ => None,
    }
}

/// Names accepted by [`generated`].
pub const GENERATED_NAMES: [&str; 2] = ["bonn-dome-151", "mini-dome"];
