//! The daemon's configuration file (`paintdome.toml`), validated like a rig file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::capture::CameraFailurePolicy;
use crate::rig::toml_file::{Locator, line_col_suffix};
use crate::rig::{Rig, RigError};

/// `paintdome.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonConfig {
    /// Address to serve on; loopback by default.
    #[serde(default = "default_listen")]
    pub listen: String,
    /// Bearer token required by every control request.
    pub token: String,
    /// Sessions and calibration runs live under this directory.
    pub data_dir: PathBuf,
    /// The rig file, relative to the config file's directory if relative.
    pub rig: PathBuf,
    pub backend: BackendConfig,
    #[serde(default)]
    pub defaults: SessionDefaults,
    /// The pipeline stages run after a capture, by name; all of them if absent.
    #[serde(default)]
    pub stages: Option<Vec<String>>,
}

fn default_listen() -> String {
    "127.0.0.1:8151".into()
}

/// Which dome the daemon drives.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BackendConfig {
    /// The simulated dome.
    Sim {
        #[serde(default = "default_resolution")]
        resolution: [u32; 2],
        #[serde(default = "default_supersample")]
        supersample: u32,
        #[serde(default = "default_seed")]
        seed: u64,
        /// Frame size of the LED frames of a geometric recalibration.
        #[serde(default = "default_led_resolution")]
        led_resolution: [u32; 2],
    },
    /// PTP cameras: on USB, over PTP/IP, or simulated (`[backend.ptp]`, as in a session
    /// manifest).
    Ptp {
        ptp: crate::dome::ptp::spec::PtpBackendSpec,
    },
}

fn default_led_resolution() -> [u32; 2] {
    [640, 480]
}

fn default_resolution() -> [u32; 2] {
    [128, 96]
}
fn default_supersample() -> u32 {
    2
}
fn default_seed() -> u64 {
    1
}

/// Defaults for `POST /api/sessions` fields a request leaves out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionDefaults {
    #[serde(default)]
    pub on_camera_failure: CameraFailurePolicy,
}

impl Default for SessionDefaults {
    fn default() -> Self {
        SessionDefaults {
            on_camera_failure: CameraFailurePolicy::Stop,
        }
    }
}

/// A configuration that cannot be used. Each names the file, and the line or field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: cannot read config: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}:{line}:{column}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{}{}: {field}: {message}", path.display(), line_col_suffix(*at))]
    Invalid {
        path: PathBuf,
        /// 1-based (line, column) of the field's key, where the text has it.
        at: Option<(usize, usize)>,
        field: String,
        message: String,
    },
    #[error("{}: rig: {source}", path.display())]
    Rig { path: PathBuf, source: RigError },
}

/// A loaded configuration with its rig.
#[derive(Clone, Debug)]
pub struct LoadedConfig {
    pub config: DaemonConfig,
    pub listen: SocketAddr,
    pub rig: Rig,
    /// `data_dir`, resolved against the config file's directory.
    pub data_dir: PathBuf,
}

impl DaemonConfig {
    /// Reads, parses and validates a config file, and loads its rig.
    pub fn load(path: &Path) -> Result<LoadedConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        DaemonConfig::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<LoadedConfig, ConfigError> {
        let config: DaemonConfig = toml::from_str(text).map_err(|e| {
            let offset = e.span().map(|s| s.start).unwrap_or(0).min(text.len());
            ConfigError::Parse {
                path: path.into(),
                line: text[..offset].matches('\n').count() + 1,
                column: offset - text[..offset].rfind('\n').map_or(0, |i| i + 1) + 1,
                message: e.message().trim().into(),
            }
        })?;
        let invalid = |field: &str, message: String| ConfigError::Invalid {
            path: path.into(),
            at: Locator::new(text).locate_at(field),
            field: field.into(),
            message,
        };
        let listen: SocketAddr = config
            .listen
            .parse()
            .map_err(|_| invalid("listen", format!("{:?} is not an address:port", config.listen)))?;
        if config.token.trim().len() < 8 {
            return Err(invalid("token", "must be at least 8 characters".into()));
        }
        match &config.backend {
            BackendConfig::Sim {
                resolution,
                supersample,
                led_resolution,
                ..
            } => {
                for (field, r) in [
                    ("backend.resolution", resolution),
                    ("backend.led_resolution", led_resolution),
                ] {
                    if r[0] == 0 || r[1] == 0 || r[0] > 8192 || r[1] > 8192 {
                        return Err(invalid(field, format!("{r:?} must be 1..8192 each")));
                    }
                }
                if *supersample == 0 || *supersample > 16 {
                    return Err(invalid("backend.supersample", "must be 1..16".into()));
                }
            }
            BackendConfig::Ptp { ptp } => {
                use crate::dome::ptp::spec::PtpBackendSpec;
                if let PtpBackendSpec::PtpIp { addresses } = ptp
                    && addresses.is_empty()
                {
                    return Err(invalid(
                        "backend.ptp.addresses",
                        "name at least one camera".into(),
                    ));
                }
                if let Some(sim) = ptp.sim_config() {
                    let (w, h) = sim.resolution;
                    if w == 0 || h == 0 || w > 8192 || h > 8192 {
                        return Err(invalid(
                            "backend.ptp.resolution",
                            format!("{w}x{h} must be 1..8192 each"),
                        ));
                    }
                    if sim.supersample == 0 || sim.supersample > 16 {
                        return Err(invalid("backend.ptp.supersample", "must be 1..16".into()));
                    }
                }
            }
        }
        if let Some(stages) = &config.stages {
            let known: Vec<&str> = super::jobs::STAGES.iter().map(|s| s.name).collect();
            if let Some(bad) = stages.iter().find(|n| !known.contains(&n.as_str())) {
                return Err(invalid(
                    "stages",
                    format!("no stage {bad:?}; stages are {}", known.join(", ")),
                ));
            }
        }
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &Path| {
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                base.join(p)
            }
        };
        let rig = Rig::load(&resolve(&config.rig)).map_err(|source| ConfigError::Rig {
            path: path.into(),
            source,
        })?;
        let data_dir = resolve(&config.data_dir);
        std::fs::create_dir_all(&data_dir)
            .map_err(|e| invalid("data_dir", format!("cannot create {}: {e}", data_dir.display())))?;
        Ok(LoadedConfig {
            config,
            listen,
            rig,
            data_dir,
        })
    }
}
