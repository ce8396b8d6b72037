//! Configuration: one TOML file, every key optional (defaults are those of
//! `config/default.toml`, which is embedded in the binary). Values are checked
//! once, at load, and a bad one is reported as `FILE: key = value: accepted`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

mod error;
pub mod overrides;

pub use crate::estimator::compensator::{CompensatorConfig, ModelKind};
pub use crate::estimator::config_check::{check_range, ConfigError, Section};
pub use crate::estimator::gps::GpsConfig;
pub use crate::estimator::readiness::ReadinessConfig;
pub use crate::estimator::reference::TrainingConfig;
use crate::estimator::wavelet::WaveletDenoiser;
pub use error::ConfigLoadError;

/// The configuration shipped with the binary.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub input: InputConfig,
    pub heading: HeadingConfig,
    pub gps: GpsConfig,
    pub compensator: CompensatorConfig,
    pub readiness: ReadinessConfig,
    pub training: TrainingConfig,
    pub output: OutputConfig,
    pub link: LinkConfig,
    pub state: StateConfig,
    pub anomaly: crate::estimator::anomaly::AnomalyConfig,
}

/// Which magnetometer the bridge reads.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum CompassSource {
    /// RAW_IMU when the autopilot sends a non-zero field there, else HIGHRES_IMU (PX4).
    #[default]
    Auto,
    RawImu,
    ScaledImu2,
    ScaledImu3,
    HighresImu,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InputConfig {
    pub compass: CompassSource,
    /// The autopilot's system id; 0 adopts the first autopilot heartbeat.
    pub system_id: u8,
    /// The autopilot's component id; 0 adopts the one of that heartbeat.
    pub component_id: u8,
    /// A magnetometer sample whose nearest attitude is older than this is skipped.
    pub max_attitude_age_s: f64,
    /// The paper's causal wavelet denoising of the field (3-level Daubechies).
    pub wavelet: bool,
    pub wavelet_window: usize,
    /// How much older than its time stamp the magnetometer's field is, ms;
    /// `None` estimates it from turning.
    pub mag_delay_ms: Option<f64>,
}

impl Default for InputConfig {
    fn default() -> Self {
        InputConfig {
            compass: CompassSource::Auto,
            system_id: 0,
            component_id: 0,
            max_attitude_age_s: 0.6,
            wavelet: false,
            wavelet_window: 32,
            mag_delay_ms: None,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct HeadingConfig {
    /// A fixed declination (degrees, east positive) that overrides the World Magnetic Model.
    pub declination_deg: Option<f64>,
}

/// When heading is sent.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum SendPolicy {
    /// By autopilot: on ArduPilot a stream from the first heartbeat (a
    /// keep-alive EKF3 counts but never fuses until the model is ready, then
    /// the heading); elsewhere as `Outage`.
    #[default]
    Auto,
    /// Only while GPS is not healthy (and the model is ready).
    Outage,
    /// Whenever the model is ready.
    Always,
}

/// What carries the fused heading between magnetometer samples without GPS.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Carry {
    /// ATTITUDE's yaw increments, as far as its yaw rate explains them.
    /// Once the autopilot fuses our heading they carry part of our own error
    /// back; better only where the gyro's bias wanders faster than our
    /// heading can check it (tens of degrees an hour).
    Attitude,
    /// The gyro alone (RAW_IMU, its yaw-axis bias learned while GPS was
    /// healthy and checked by our compensated heading without it): no part
    /// of an autopilot that follows our heading comes back. Measured in the
    /// closed loop (`cargo test --release --test it closed_loop -- --nocapture`).
    #[default]
    Gyro,
}

/// How the heading's uncertainty is written into the pose covariance.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceEncoding {
    /// From the heartbeat's autopilot field (ArduPilot, else PX4's, which is
    /// MAVLink's own meaning).
    #[default]
    Auto,
    /// Yaw σ^1.5 at index 20 and no roll/pitch terms: what ArduPilot's error
    /// formula turns back into σ.
    Ardupilot,
    /// Yaw variance σ² at index 20.
    Px4,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// VISION_POSITION_ESTIMATE rate, Hz of message time.
    pub rate_hz: f64,
    pub send: SendPolicy,
    pub covariance: CovarianceEncoding,
    pub carry: Carry,
    /// STATUSTEXT notices and NAMED_VALUE_FLOAT values for the ground station
    /// (and the autopilot's log).
    pub notices: bool,
    /// Our component id (197: MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// Time constant of the filter that fuses successive compensated
    /// magnetometer headings with the autopilot's short-term yaw change; 0
    /// carries the latest sample forward alone.
    pub fusion_tau_s: f64,
    /// The hard iron's assumed stability, for the σ sent once training has
    /// stopped: each axis a Gauss–Markov process of this σ (mG) and time
    /// constant (s). 0 mG assumes none.
    pub iron_drift_mg: f64,
    pub iron_drift_tau_s: f64,
    /// Switch ArduPilot's EKF3 source set on outages (MAV_CMD_SET_EKF_SOURCE_SET).
    /// Off by default: it changes how the autopilot navigates, so the user opts in.
    pub switch_source_set: bool,
    /// The source set (its yaw from ExternalNav) selected when an outage starts.
    pub source_set_outage: u8,
    /// The source set selected again when GPS is healthy.
    pub source_set_gps: u8,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            rate_hz: 10.0,
            send: SendPolicy::Auto,
            covariance: CovarianceEncoding::Auto,
            carry: Carry::Gyro,
            notices: true,
            component_id: 197,
            fusion_tau_s: 15.0,
            iron_drift_mg: 2.0,
            iron_drift_tau_s: 300.0,
            switch_source_set: false,
            source_set_outage: 2,
            source_set_gps: 1,
        }
    }
}

/// The live link to the autopilot (`magbridge run`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// A connection URL as the `mavlink` crate spells it: `udpin:HOST:PORT`,
    /// `udpout:HOST:PORT`, `tcpin:`, `tcpout:`, `serial:PATH:BAUD`.
    pub connect: String,
    /// Seconds of wall time without a message from the autopilot before the
    /// link counts as silent (nothing is sent until it talks again).
    pub timeout_s: f64,
    /// Stream rates asked of the autopilot.
    pub rates_hz: RatesConfig,
    /// MAVLink 2 message signing.
    pub signing: SigningConfig,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            connect: "udpin:0.0.0.0:14550".into(),
            timeout_s: 3.0,
            rates_hz: RatesConfig::default(),
            signing: SigningConfig::default(),
        }
    }
}

/// MAVLink 2 message signing on the link (`[link.signing]`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SigningConfig {
    /// The secret: a file holding 64 hex digits (the 32-byte key) or a
    /// passphrase whose SHA-256 is the key (MAVProxy's `signing setup`).
    /// Unset: nothing is signed and nothing is checked.
    pub key_file: Option<PathBuf>,
    /// The link id put in every signature we send.
    pub link_id: u8,
    /// Drop every packet that is not signed with the key (counted).
    pub require: bool,
}

/// Rates (Hz) requested with MAV_CMD_SET_MESSAGE_INTERVAL.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RatesConfig {
    pub raw_imu: f64,
    pub attitude: f64,
    pub gps_raw_int: f64,
    pub sys_status: f64,
}

impl Default for RatesConfig {
    fn default() -> Self {
        RatesConfig {
            raw_imu: 10.0,
            attitude: 10.0,
            gps_raw_int: 5.0,
            sys_status: 2.0,
        }
    }
}

/// Where the bridge keeps what it learned and what it reports.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StateConfig {
    /// Directory for the saved state; none keeps nothing across runs.
    pub dir: Option<PathBuf>,
    /// Seconds of wall time between saves.
    pub save_every_s: f64,
    /// A JSON status file rewritten (atomically) with every status line.
    pub status_file: Option<PathBuf>,
}

impl Default for StateConfig {
    fn default() -> Self {
        StateConfig {
            dir: None,
            save_every_s: 30.0,
            status_file: None,
        }
    }
}

impl Config {
    /// The embedded defaults.
    pub fn embedded() -> Config {
        // The embedded file is tested to parse and validate (see the tests below).
        Self::from_toml_str(DEFAULT_TOML, Path::new("config/default.toml")).unwrap_or_default()
    }

    /// Reads and checks a config file.
    ///
    /// # Errors
    /// The file cannot be read, does not parse, has an unknown key, or a value is out of range.
    pub fn load(path: &Path) -> Result<Config, ConfigLoadError> {
        if path.is_dir() {
            return Err(ConfigLoadError::Parse {
                path: path.to_owned(),
                message: "is a directory, expected a TOML file".into(),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| ConfigLoadError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and checks TOML text; `path` names it in errors.
    ///
    /// # Errors
    /// As [`Config::load`].
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Config, ConfigLoadError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigLoadError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim().replace('\n', " "),
        })?;
        cfg.validate().map_err(|source| ConfigLoadError::Value {
            path: path.to_owned(),
            source,
        })?;
        Ok(cfg)
    }

    /// Checks every value against its accepted range.
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let i = &self.input;
        check_range("input.max_attitude_age_s", i.max_attitude_age_s, 0.01, 10.0)?;
        if let Err(e) = WaveletDenoiser::new(i.wavelet_window) {
            return Err(ConfigError {
                key: "input.wavelet_window".into(),
                ..e
            });
        }
        if let Some(d) = i.mag_delay_ms {
            check_range("input.mag_delay_ms", d, 0.0, 1000.0)?;
        }
        if let Some(d) = self.heading.declination_deg {
            check_range("heading.declination_deg", d, -180.0, 180.0)?;
        }
        self.gps.validate()?;
        self.compensator.paper.validate()?;
        self.compensator.deviation5.validate()?;
        self.compensator.field.validate()?;
        self.compensator.hybrid.validate()?;
        self.compensator.residual.validate()?;
        self.anomaly.validate()?;
        self.readiness.validate()?;
        self.training.validate()?;
        let o = &self.output;
        check_range("output.rate_hz", o.rate_hz, 1.0, 50.0)?;
        check_range("output.component_id", o.component_id as f64, 1.0, 255.0)?;
        check_range("output.fusion_tau_s", o.fusion_tau_s, 0.0, 60.0)?;
        check_range("output.iron_drift_mg", o.iron_drift_mg, 0.0, 100.0)?;
        check_range("output.iron_drift_tau_s", o.iron_drift_tau_s, 1.0, 86_400.0)?;
        check_range("output.source_set_outage", o.source_set_outage, 1, 3)?;
        check_range("output.source_set_gps", o.source_set_gps, 1, 3)?;
        let l = &self.link;
        if l.connect.trim().is_empty() {
            return Err(ConfigError::new(
                "link.connect",
                "\"\"",
                "must be a connection URL such as udpin:0.0.0.0:14550",
            ));
        }
        check_range("link.timeout_s", l.timeout_s, 0.1, 600.0)?;
        check_range("link.rates_hz.raw_imu", l.rates_hz.raw_imu, 0.1, 400.0)?;
        check_range("link.rates_hz.attitude", l.rates_hz.attitude, 0.1, 400.0)?;
        check_range(
            "link.rates_hz.gps_raw_int",
            l.rates_hz.gps_raw_int,
            0.1,
            100.0,
        )?;
        check_range(
            "link.rates_hz.sys_status",
            l.rates_hz.sys_status,
            0.1,
            100.0,
        )?;
        if l.signing.require && l.signing.key_file.is_none() {
            return Err(ConfigError::new(
                "link.signing.require",
                "true",
                "needs link.signing.key_file (the secret to check signatures with)",
            ));
        }
        check_range("state.save_every_s", self.state.save_every_s, 0.1, 86_400.0)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_parses_and_equals_the_code_defaults() {
        let cfg = Config::from_toml_str(DEFAULT_TOML, Path::new("config/default.toml")).unwrap();
        assert_eq!(cfg, Config::default());
    }

    #[test]
    fn the_example_configs_load_and_say_what_their_vehicle_needs() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples");
        let load = |name: &str| match Config::load(&dir.join(name)) {
            Ok(c) => c,
            Err(e) => panic!("{e}"),
        };
        let rover = load("ardupilot-rover.toml");
        let copter = load("ardupilot-copter.toml");
        let plane = load("ardupilot-plane.toml");
        let px4 = load("px4-copter.toml");
        for c in [&rover, &copter, &plane, &px4] {
            // The stream from start-up that lets an ArduPilot arm (as outage on PX4).
            assert_eq!(c.output.send, SendPolicy::Auto);
            assert_eq!(
                c.state.dir.as_deref(),
                Some(Path::new("/var/lib/magbridge"))
            );
            assert!(c.link.connect.starts_with("serial:"), "{}", c.link.connect);
        }
        // ArduPilot switches EKF3 source sets; PX4 has none.
        assert!(
            rover.output.switch_source_set
                && copter.output.switch_source_set
                && plane.output.switch_source_set
        );
        assert!(!px4.output.switch_source_set);
        // PX4 stops fusing external vision after ~400 ms of silence.
        assert!(px4.output.rate_hz >= 10.0);
        let count = std::fs::read_dir(&dir).map_or(0, |d| d.count());
        assert_eq!(count, 4, "a new example gets a check here");
    }

    #[test]
    fn out_of_range_value_names_file_key_value_and_range() {
        let e = Config::from_toml_str("[output]\nrate_hz = -3\n", Path::new("config/x.toml"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "config/x.toml: output.rate_hz = -3: must be between 1 and 50"
        );
    }

    #[test]
    fn unknown_key_is_an_error_naming_it() {
        let e = Config::from_toml_str("[output]\nrat_hz = 5\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("c.toml: "), "{e}");
        assert!(e.contains("rat_hz"), "{e}");
    }

    #[test]
    fn link_and_state_values_are_checked() {
        let e = Config::from_toml_str("[link]\ntimeout_s = 0\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "c.toml: link.timeout_s = 0: must be between 0.1 and 600");
        let e = Config::from_toml_str("[output]\nsource_set_outage = 4\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "c.toml: output.source_set_outage = 4: must be between 1 and 3"
        );
        let c = Config::from_toml_str(
            "[link]\nconnect = \"serial:/dev/ttyACM0:115200\"\n[link.rates_hz]\nraw_imu = 50\n[state]\ndir = \"/var/lib/magbridge\"\n",
            Path::new("c.toml"),
        )
        .unwrap();
        assert_eq!(c.link.rates_hz.raw_imu, 50.0);
        assert_eq!(c.link.rates_hz.attitude, 10.0);
        assert_eq!(c.state.dir, Some(PathBuf::from("/var/lib/magbridge")));
    }

    #[test]
    fn every_model_is_named_in_snake_case_and_builds() {
        for (name, kind) in [
            ("raw", ModelKind::Raw),
            ("paper", ModelKind::Paper),
            ("deviation5", ModelKind::Deviation5),
            ("field", ModelKind::Field),
            ("hybrid", ModelKind::Hybrid),
            ("residual", ModelKind::Residual),
        ] {
            let text = format!("[compensator]\nmodel = \"{name}\"\n");
            let cfg = Config::from_toml_str(&text, Path::new("c.toml")).unwrap();
            assert_eq!(cfg.compensator.model, kind);
            assert_eq!(
                crate::estimator::compensator::build(&cfg.compensator).name(),
                name
            );
        }
        let e = Config::from_toml_str("[compensator.field]\nforgetting = 2\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "c.toml: compensator.field.forgetting = 2: must be between 0.9 and 1"
        );
    }

    #[test]
    fn enum_values_are_checked() {
        let e = Config::from_toml_str("[output]\nsend = \"never\"\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("never") && e.contains("outage"), "{e}");
    }
}
