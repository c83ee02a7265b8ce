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
    /// Must be `true` to listen on a non-loopback address: the API then reaches the
    /// network, which needs TLS in front (docs/daemon.md, "Threat model").
    #[serde(default)]
    pub allow_remote: bool,
    /// Bearer token required by every control request (and the reads `[access]` guards).
    /// Exactly one of `token` and `token_file` is set.
    #[serde(default)]
    pub token: Option<String>,
    /// A file holding the token, relative to the config file's directory if relative.
    /// Generated (32 random bytes, hex, mode 0600) on the first start if absent.
    #[serde(default)]
    pub token_file: Option<PathBuf>,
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
    #[serde(default)]
    pub access: AccessConfig,
    #[serde(default)]
    pub limits: LimitsConfig,
}

/// Who may read what: `public` (no token) or `token`. Control requests (every POST and
/// PUT) always need the token; `/`, `/livez`, `/readyz` and `/api/openapi.json` are always
/// public, since they carry no measurement data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessConfig {
    /// `/api/status`, `/api/sessions…` (views and events), `/api/calibration`,
    /// `/api/paints`, `/metrics`.
    #[serde(default = "Access::public")]
    pub status: Access,
    /// `/api/sessions/{id}/artifacts/…`: frames, HDR images, fits, BTFs, previews.
    #[serde(default = "Access::token")]
    pub artifacts: Access,
}

impl Default for AccessConfig {
    fn default() -> Self {
        AccessConfig {
            status: Access::Public,
            artifacts: Access::Token,
        }
    }
}

/// Whether a group of reads needs the token.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Access {
    Public,
    Token,
}

impl Access {
    fn public() -> Access {
        Access::Public
    }
    fn token() -> Access {
        Access::Token
    }
}

/// Resource bounds of the daemon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// A new session is refused (507) while the data directory's filesystem has less free
    /// space than this, or than the plan's first shot needs.
    #[serde(default = "default_min_free_mb")]
    pub min_free_mb: u64,
    /// How long a shutdown waits for running jobs to stop (a capture pauses after its
    /// current shot) before the process exits anyway; an interrupted stage is rerun.
    #[serde(default = "default_shutdown_seconds")]
    pub shutdown_seconds: u64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            min_free_mb: default_min_free_mb(),
            shutdown_seconds: default_shutdown_seconds(),
        }
    }
}

fn default_min_free_mb() -> u64 {
    64
}
fn default_shutdown_seconds() -> u64 {
    30
}

/// Tokens that example configs and habits put in place; the daemon refuses them.
const PLACEHOLDER_TOKENS: &[&str] = &[
    "change-this-token",
    "change-me",
    "changeme",
    "password",
    "secret",
    "token",
    "test",
    "example",
    "placeholder",
];

/// The shortest token accepted.
pub const MIN_TOKEN_CHARS: usize = 12;

/// Why `token` is unfit, if it is.
fn token_problem(token: &str) -> Option<String> {
    let t = token.trim();
    let lower = t.to_ascii_lowercase();
    if t.is_empty() {
        return Some("is empty".into());
    }
    if t != token || token.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Some("must not contain white space".into());
    }
    if PLACEHOLDER_TOKENS.contains(&lower.as_str())
        || lower.contains("change-this")
        || lower.contains("changeme")
        || lower.contains("placeholder")
    {
        return Some(format!(
            "{t:?} is a placeholder: set a secret of your own, or use `token_file` to have one generated"
        ));
    }
    if t.chars().count() < MIN_TOKEN_CHARS {
        return Some(format!("must be at least {MIN_TOKEN_CHARS} characters"));
    }
    if let Some(first) = t.chars().next()
        && t.chars().all(|c| c == first)
    {
        return Some("must not be one repeated character".into());
    }
    None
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
    /// The bearer token, from `token` or `token_file`.
    pub token: String,
    /// The token file written on this load, if `token_file` named a missing file.
    pub token_generated: Option<PathBuf>,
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
        if !listen.ip().is_loopback() && !config.allow_remote {
            return Err(invalid(
                "listen",
                format!(
                    "{listen} is not a loopback address: set `allow_remote = true` to serve the network (behind TLS; see docs/daemon.md)"
                ),
            ));
        }
        if config.limits.shutdown_seconds == 0 || config.limits.shutdown_seconds > 3600 {
            return Err(invalid("limits.shutdown_seconds", "must be 1..3600".into()));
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
            if let Some(e) = stages
                .iter()
                .find_map(|n| n.parse::<crate::pipeline::StageName>().err())
            {
                return Err(invalid("stages", e.to_string()));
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
        let (token, token_generated) = match (&config.token, &config.token_file) {
            (Some(_), Some(_)) => {
                return Err(invalid(
                    "token_file",
                    "set `token` or `token_file`, not both".into(),
                ));
            }
            (None, None) => {
                return Err(invalid(
                    "token",
                    "missing: set `token`, or `token_file` to have one generated".into(),
                ));
            }
            (Some(t), None) => (t.clone(), None),
            (None, Some(file)) => {
                let file = resolve(file);
                read_or_generate_token(&file).map_err(|m| invalid("token_file", m))?
            }
        };
        if let Some(problem) = token_problem(&token) {
            let field = if config.token.is_some() {
                "token"
            } else {
                "token_file"
            };
            return Err(invalid(field, format!("the token {problem}")));
        }
        let data_dir = resolve(&config.data_dir);
        std::fs::create_dir_all(&data_dir)
            .map_err(|e| invalid("data_dir", format!("cannot create {}: {e}", data_dir.display())))?;
        Ok(LoadedConfig {
            config,
            listen,
            token,
            token_generated,
            rig,
            data_dir,
        })
    }
}

/// Reads the token in `file`, or writes a new random one there (mode 0600) if the file
/// does not exist. A token file that others can read is refused.
fn read_or_generate_token(file: &Path) -> Result<(String, Option<PathBuf>), String> {
    use std::io::{Read, Write};
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    match std::fs::symlink_metadata(file) {
        Ok(meta) => {
            if !meta.is_file() {
                return Err(format!("{} is not a regular file", file.display()));
            }
            if meta.permissions().mode() & 0o077 != 0 {
                return Err(format!(
                    "{} is readable or writable by others (mode {:o}): chmod 600 it",
                    file.display(),
                    meta.permissions().mode() & 0o777
                ));
            }
            let mut text = String::new();
            std::fs::File::open(file)
                .and_then(|f| f.take(4096).read_to_string(&mut text))
                .map_err(|e| format!("cannot read {}: {e}", file.display()))?;
            Ok((text.trim().to_string(), None))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let mut bytes = [0u8; 32];
            rand::TryRngCore::try_fill_bytes(&mut rand::rngs::OsRng, &mut bytes)
                .map_err(|e| format!("no randomness from the OS: {e}"))?;
            let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
            if let Some(dir) = file.parent() {
                std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
            }
            std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .mode(0o600)
                .open(file)
                .and_then(|mut f| {
                    f.write_all(format!("{token}\n").as_bytes())?;
                    f.sync_all()
                })
                .map_err(|e| format!("cannot write {}: {e}", file.display()))?;
            Ok((token, Some(file.to_path_buf())))
        }
        Err(e) => Err(format!("cannot read {}: {e}", file.display())),
    }
}
