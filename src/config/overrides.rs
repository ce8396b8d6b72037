//! The settings a user tunes from the ground station, and the file that
//! keeps what was set there.
//!
//! Each setting is a config key under a MAVLink parameter name of at most
//! 16 characters (`MB_RATE_HZ` is `output.rate_hz`). What a ground station
//! sets is kept in the state directory as `overrides.toml`, in the config
//! file's own shape, and laid over the config file at start:
//! defaults < config file < overrides < command-line flags.
//!
//! Values go through the config file's serde and its checks, so a value a
//! parameter can set is exactly one the file could hold.

use std::path::{Path, PathBuf};

use super::{Config, ConfigError, ConfigLoadError};

/// The overrides' file name inside the state directory.
pub const OVERRIDES_FILE: &str = "overrides.toml";

/// How a setting's value is held, and sent as a parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Float,
    /// A whole number.
    Int,
    /// 0 or 1.
    Bool,
    /// The index of one of the names, in the config file's spelling.
    Choice(&'static [&'static str]),
}

/// When an accepted value takes effect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applies {
    /// At once, in the running bridge.
    Live,
    /// At the next start: it changes what was learned (the model) or what
    /// is read (the compass), which a running bridge does not swap.
    AtStart,
}

/// One setting: its parameter name and the config key it stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Setting {
    pub name: &'static str,
    pub key: &'static str,
    pub kind: Kind,
    pub applies: Applies,
}

const fn setting(name: &'static str, key: &'static str, kind: Kind, applies: Applies) -> Setting {
    Setting {
        name,
        key,
        kind,
        applies,
    }
}

/// The settings, in parameter index order.
pub const SETTINGS: &[Setting] = &[
    setting(
        "MB_MODEL",
        "compensator.model",
        Kind::Choice(&["raw", "paper", "deviation5", "field", "hybrid", "residual"]),
        Applies::AtStart,
    ),
    setting(
        "MB_COMPASS",
        "input.compass",
        Kind::Choice(&[
            "auto",
            "raw_imu",
            "scaled_imu2",
            "scaled_imu3",
            "highres_imu",
        ]),
        Applies::AtStart,
    ),
    setting(
        "MB_SEND",
        "output.send",
        Kind::Choice(&["auto", "outage", "always"]),
        Applies::Live,
    ),
    setting("MB_RATE_HZ", "output.rate_hz", Kind::Float, Applies::Live),
    setting(
        "MB_CARRY",
        "output.carry",
        Kind::Choice(&["attitude", "gyro"]),
        Applies::Live,
    ),
    setting(
        "MB_COV",
        "output.covariance",
        Kind::Choice(&["auto", "ardupilot", "px4"]),
        Applies::Live,
    ),
    setting(
        "MB_FUSE_TAU",
        "output.fusion_tau_s",
        Kind::Float,
        Applies::Live,
    ),
    setting("MB_NOTICES", "output.notices", Kind::Bool, Applies::Live),
    setting(
        "MB_SW_SRC",
        "output.switch_source_set",
        Kind::Bool,
        Applies::Live,
    ),
    setting(
        "MB_SRC_OUT",
        "output.source_set_outage",
        Kind::Int,
        Applies::Live,
    ),
    setting(
        "MB_SRC_GPS",
        "output.source_set_gps",
        Kind::Int,
        Applies::Live,
    ),
    setting(
        "MB_RDY_SAMP",
        "readiness.min_samples",
        Kind::Int,
        Applies::Live,
    ),
    setting(
        "MB_RDY_INNOV",
        "readiness.max_innovation_rms_deg",
        Kind::Float,
        Applies::Live,
    ),
    setting(
        "MB_RDY_SIG",
        "readiness.max_sigma_deg",
        Kind::Float,
        Applies::Live,
    ),
];

/// The setting called `name`.
pub fn by_name(name: &str) -> Option<(usize, &'static Setting)> {
    SETTINGS.iter().enumerate().find(|(_, s)| s.name == name)
}

fn by_key(key: &str) -> Option<&'static Setting> {
    SETTINGS.iter().find(|s| s.key == key)
}

fn as_table(cfg: &Config) -> Result<toml::Table, String> {
    toml::Table::try_from(cfg).map_err(|e| e.to_string())
}

fn lookup<'a>(t: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
    let (section, name) = key.split_once('.')?;
    t.get(section)?.as_table()?.get(name)
}

impl Setting {
    /// The setting's value in `cfg`, as a parameter holds it.
    pub fn get(&self, cfg: &Config) -> Option<f64> {
        let t = as_table(cfg).ok()?;
        self.number(lookup(&t, self.key)?)
    }

    fn number(&self, v: &toml::Value) -> Option<f64> {
        match (self.kind, v) {
            (Kind::Float, toml::Value::Float(f)) => Some(*f),
            (Kind::Float | Kind::Int, toml::Value::Integer(i)) => Some(*i as f64),
            (Kind::Bool, toml::Value::Boolean(b)) => Some(f64::from(u8::from(*b))),
            (Kind::Choice(names), toml::Value::String(s)) => {
                names.iter().position(|n| n == s).map(|i| i as f64)
            }
            _ => None,
        }
    }

    /// What a parameter may hold, phrased to follow a colon.
    fn accepted(&self) -> String {
        match self.kind {
            Kind::Float => "must be a number".into(),
            Kind::Int => "must be a whole number".into(),
            Kind::Bool => "must be 0 or 1".into(),
            Kind::Choice(names) => {
                let list: Vec<String> = names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| format!("{i} {n}"))
                    .collect();
                list.join(", ")
            }
        }
    }

    /// The TOML value a parameter's `v` stands for.
    ///
    /// # Errors
    /// `v` is not a value of this kind (a fraction for a whole number, an
    /// index past the choices).
    pub fn toml_value(&self, v: f64) -> Result<toml::Value, ConfigError> {
        let bad = || ConfigError::new(self.key, v, self.accepted());
        if !v.is_finite() {
            return Err(bad());
        }
        let whole = v.fract() == 0.0 && v.abs() < 1e15;
        Ok(match self.kind {
            Kind::Float => toml::Value::Float(v),
            Kind::Int if whole => toml::Value::Integer(v as i64),
            Kind::Bool if v == 0.0 || v == 1.0 => toml::Value::Boolean(v == 1.0),
            Kind::Choice(names) if whole && v >= 0.0 => {
                toml::Value::String((*names.get(v as usize).ok_or_else(bad)?).to_string())
            }
            _ => return Err(bad()),
        })
    }

    /// `cfg` with this setting at `v`, checked as a config file would be.
    ///
    /// # Errors
    /// `v` is not a value of the setting's kind, or out of its range.
    pub fn with(&self, cfg: &Config, v: f64) -> Result<Config, ConfigError> {
        let value = self.toml_value(v)?;
        let mut t = as_table(cfg).map_err(|e| ConfigError::new(self.key, v, e))?;
        set_key(&mut t, self.key, value);
        let out: Config = t
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::new(self.key, v, e.message().to_string()))?;
        out.validate()?;
        Ok(out)
    }
}

fn set_key(t: &mut toml::Table, key: &str, value: toml::Value) {
    let Some((section, name)) = key.split_once('.') else {
        return;
    };
    let entry = t
        .entry(section.to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(s) = entry {
        s.insert(name.to_string(), value);
    }
}

/// The settings set from the ground station, in the config file's shape.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    table: toml::Table,
}

impl Overrides {
    /// The overrides in `dir` (none when the file is not there).
    ///
    /// # Errors
    /// The file cannot be read, or does not parse as overrides.
    pub fn load(dir: &Path) -> Result<Overrides, ConfigLoadError> {
        let path = dir.join(OVERRIDES_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => Overrides::parse(&text, &path),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Overrides::default()),
            Err(source) => Err(ConfigLoadError::Io { path, source }),
        }
    }

    /// Parses overrides; `path` names them in errors. Only the settings'
    /// keys may appear, each with a value of its kind.
    ///
    /// # Errors
    /// Not TOML, a key that is not a setting's, or a value of the wrong kind.
    pub fn parse(text: &str, path: &Path) -> Result<Overrides, ConfigLoadError> {
        let table: toml::Table =
            text.parse()
                .map_err(|e: toml::de::Error| ConfigLoadError::Parse {
                    path: path.to_owned(),
                    message: e.to_string().trim().replace('\n', " "),
                })?;
        let settable: Vec<&str> = SETTINGS.iter().map(|s| s.key).collect();
        let bad = |key: String, value: String, accepted: String| ConfigLoadError::Value {
            path: path.to_owned(),
            source: ConfigError::new(key, value, accepted),
        };
        for (section, v) in &table {
            let Some(inner) = v.as_table() else {
                return Err(bad(
                    section.clone(),
                    v.to_string(),
                    "must be a section such as [output]".into(),
                ));
            };
            for (name, value) in inner {
                let key = format!("{section}.{name}");
                let Some(s) = by_key(&key) else {
                    return Err(bad(
                        key,
                        value.to_string(),
                        format!("is not a setting; settable: {}", settable.join(", ")),
                    ));
                };
                if s.number(value).is_none() {
                    return Err(bad(key, value.to_string(), s.accepted()));
                }
            }
        }
        Ok(Overrides { table })
    }

    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    /// `cfg` with the overrides laid over it; `path` names them in errors.
    ///
    /// # Errors
    /// An override out of its range.
    pub fn apply(&self, cfg: &Config, path: &Path) -> Result<Config, ConfigLoadError> {
        let mut out = cfg.clone();
        for (section, v) in &self.table {
            for (name, value) in v.as_table().into_iter().flatten() {
                let key = format!("{section}.{name}");
                let Some(s) = by_key(&key) else { continue };
                let Some(n) = s.number(value) else { continue };
                out = s.with(&out, n).map_err(|source| ConfigLoadError::Value {
                    path: path.to_owned(),
                    source,
                })?;
            }
        }
        Ok(out)
    }

    /// Records `s` at `v` (already checked with [`Setting::with`]).
    pub fn set(&mut self, s: &Setting, v: f64) {
        if let Ok(value) = s.toml_value(v) {
            set_key(&mut self.table, s.key, value);
        }
    }

    /// The file's text.
    pub fn to_toml(&self) -> String {
        format!(
            "# Set from the ground station (MAVLink parameters MB_*); laid over the config file at start.\n{}",
            toml::to_string(&self.table).unwrap_or_default()
        )
    }

    /// `cfg` as `run` starts with it: the overrides of its `state.dir`
    /// laid over it (none without one).
    ///
    /// # Errors
    /// The overrides file cannot be read, or holds a bad value.
    pub fn applied_from_state_dir(cfg: &Config) -> Result<Config, ConfigLoadError> {
        match &cfg.state.dir {
            Some(dir) => Overrides::load(dir)?.apply(cfg, &Overrides::path_in(dir)),
            None => Ok(cfg.clone()),
        }
    }

    /// Where the overrides of the state directory `dir` are kept.
    pub fn path_in(dir: &Path) -> PathBuf {
        dir.join(OVERRIDES_FILE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_fit_mavlink_and_every_setting_reads_its_default() {
        let cfg = Config::default();
        let mut names = std::collections::BTreeSet::new();
        for s in SETTINGS {
            assert!(
                s.name.len() <= 16 && s.name.starts_with("MB_"),
                "{}",
                s.name
            );
            assert!(names.insert(s.name), "{} twice", s.name);
            let v = s.get(&cfg);
            assert!(
                v.is_some(),
                "{} ({}) not read from the defaults",
                s.name,
                s.key
            );
            // Setting the default again changes nothing.
            assert_eq!(
                s.with(&cfg, v.unwrap_or(f64::NAN)).as_ref(),
                Ok(&cfg),
                "{}",
                s.name
            );
        }
    }

    #[test]
    fn every_choice_is_a_value_the_config_file_takes() {
        let cfg = Config::default();
        for s in SETTINGS {
            if let Kind::Choice(names) = s.kind {
                for i in 0..names.len() {
                    let c = s.with(&cfg, i as f64);
                    assert!(c.is_ok(), "{} = {i}: {c:?}", s.name);
                    assert_eq!(c.ok().and_then(|c| s.get(&c)), Some(i as f64));
                }
            }
        }
    }

    #[test]
    fn values_out_of_range_or_of_the_wrong_kind_are_refused_with_what_is_accepted() {
        let cfg = Config::default();
        let (_, rate) = by_name("MB_RATE_HZ").unwrap();
        assert_eq!(
            rate.with(&cfg, 80.0).unwrap_err().to_string(),
            "output.rate_hz = 80: must be between 1 and 50"
        );
        let (_, send) = by_name("MB_SEND").unwrap();
        assert_eq!(
            send.with(&cfg, 3.0).unwrap_err().to_string(),
            "output.send = 3: 0 auto, 1 outage, 2 always"
        );
        assert!(send.with(&cfg, 1.5).is_err());
        assert!(send.with(&cfg, f64::NAN).is_err());
        let (_, sw) = by_name("MB_SW_SRC").unwrap();
        assert_eq!(
            sw.with(&cfg, 2.0).unwrap_err().to_string(),
            "output.switch_source_set = 2: must be 0 or 1"
        );
        let (_, samples) = by_name("MB_RDY_SAMP").unwrap();
        assert!(samples.with(&cfg, 0.0).is_err());
        assert!(samples.with(&cfg, 20.5).is_err());
        assert_eq!(
            samples.with(&cfg, 40.0).map(|c| c.readiness.min_samples),
            Ok(40)
        );
    }

    #[test]
    fn overrides_round_trip_through_their_file_and_lie_over_the_config() {
        let base = Config::default();
        let mut o = Overrides::default();
        let (_, rate) = by_name("MB_RATE_HZ").unwrap();
        let (_, send) = by_name("MB_SEND").unwrap();
        o.set(rate, 5.0);
        o.set(send, 2.0);
        let text = o.to_toml();
        let back = Overrides::parse(&text, Path::new("s/overrides.toml")).unwrap();
        assert_eq!(back, o);
        let cfg = back.apply(&base, Path::new("s/overrides.toml")).unwrap();
        assert_eq!(cfg.output.rate_hz, 5.0);
        assert_eq!(cfg.output.send, super::super::SendPolicy::Always);
        assert_eq!(cfg.output.carry, base.output.carry);
    }

    #[test]
    fn the_state_dirs_overrides_are_what_run_and_check_start_with() {
        let d = tempfile::tempdir().unwrap();
        let mut cfg = Config::default();
        assert_eq!(Overrides::applied_from_state_dir(&cfg).unwrap(), cfg);
        cfg.state.dir = Some(d.path().to_owned());
        // A state dir without overrides changes nothing.
        assert_eq!(Overrides::applied_from_state_dir(&cfg).unwrap(), cfg);
        std::fs::write(
            Overrides::path_in(d.path()),
            "[output]\nswitch_source_set = true\n",
        )
        .unwrap();
        let c = Overrides::applied_from_state_dir(&cfg).unwrap();
        assert!(c.output.switch_source_set && !cfg.output.switch_source_set);
    }

    #[test]
    fn a_bad_overrides_file_names_the_file_the_key_and_what_is_accepted() {
        let p = Path::new("/var/lib/magbridge/overrides.toml");
        let e = Overrides::parse("[output]\nrate_hz = \"fast\"\n", p)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "/var/lib/magbridge/overrides.toml: output.rate_hz = \"fast\": must be a number"
        );
        let e = Overrides::parse("[output]\ncomponent_id = 5\n", p)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("/var/lib/magbridge/overrides.toml: output.component_id = 5: is not a setting; settable: compensator.model"),
            "{e}"
        );
        let e = Overrides::parse("[output\n", p).unwrap_err().to_string();
        assert!(e.starts_with("/var/lib/magbridge/overrides.toml: "), "{e}");
        let o = Overrides::parse("[output]\nrate_hz = 500.0\n", p).unwrap();
        assert_eq!(
            o.apply(&Config::default(), p).unwrap_err().to_string(),
            "/var/lib/magbridge/overrides.toml: output.rate_hz = 500: must be between 1 and 50"
        );
    }
}
