//! The MAVLink parameter protocol as our component, sans-I/O: the settings
//! of [`crate::config::overrides`] listed, read and set from the ground
//! station.
//!
//! PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET addressed to us (or
//! to every component of our system) are answered with PARAM_VALUE, which
//! carries `param_count` and `param_index`. Values are encoded as the
//! autopilot's own ground stations expect ([`check::encode`]): the value
//! cast to float on ArduPilot (Mission Planner, MAVProxy, QGroundControl's
//! ArduPilot plugin), the integer's bytes on PX4 (QGroundControl's PX4
//! plugin), as the autopilot we are part of encodes its own.
//!
//! A refused PARAM_SET is answered with the value kept and a STATUSTEXT
//! saying why; an accepted one changes what is reported and is kept as an
//! override, for the session to apply and save.

use mavlink::dialects::ardupilotmega::{MavMessage, MavParamType, PARAM_VALUE_DATA};

use crate::config::overrides::{by_name, Kind, Overrides, Setting, SETTINGS};
use crate::config::Config;
use crate::core::check;
use crate::core::notices::{Notice, Severity};
use crate::core::output::Firmware;

/// An accepted PARAM_SET.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accepted {
    pub setting: &'static Setting,
    pub value: f64,
}

/// The parameters' values as stored (config file and overrides), and the
/// overrides not yet saved.
#[derive(Debug, Clone)]
pub struct ParamServer {
    stored: Config,
    overrides: Overrides,
    unsaved: bool,
}

fn param_type(kind: Kind) -> MavParamType {
    match kind {
        Kind::Float => MavParamType::MAV_PARAM_TYPE_REAL32,
        Kind::Int => MavParamType::MAV_PARAM_TYPE_INT32,
        // ArduPilot's enums and switches are AP_Int8.
        Kind::Bool | Kind::Choice(_) => MavParamType::MAV_PARAM_TYPE_INT8,
    }
}

impl ParamServer {
    /// `stored`: the config with `overrides` already laid over it.
    pub fn new(stored: Config, overrides: Overrides) -> Self {
        ParamServer {
            stored,
            overrides,
            unsaved: false,
        }
    }

    /// The values as a restart would start with them.
    pub fn stored(&self) -> &Config {
        &self.stored
    }

    /// The overrides' file text, once after each accepted PARAM_SET.
    pub fn take_unsaved(&mut self) -> Option<String> {
        std::mem::take(&mut self.unsaved).then(|| self.overrides.to_toml())
    }

    fn value(&self, index: usize, firmware: Firmware) -> Option<MavMessage> {
        let s = SETTINGS.get(index)?;
        let v = s.get(&self.stored)?;
        let t = param_type(s.kind);
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: check::encode(firmware, t, v),
            param_count: SETTINGS.len() as u16,
            param_index: index as u16,
            param_id: s.name.into(),
            param_type: t,
        }))
    }

    /// A message for `ours` (system, component): the answers go to `out`,
    /// and an accepted PARAM_SET is returned for the session to apply.
    pub fn on_message(
        &mut self,
        msg: &MavMessage,
        ours: (u8, u8),
        firmware: Firmware,
        out: &mut Vec<MavMessage>,
    ) -> Option<Accepted> {
        let for_us =
            |sys: u8, comp: u8| (sys == 0 || sys == ours.0) && (comp == 0 || comp == ours.1);
        match msg {
            MavMessage::PARAM_REQUEST_LIST(r) if for_us(r.target_system, r.target_component) => {
                out.extend((0..SETTINGS.len()).filter_map(|i| self.value(i, firmware)));
                None
            }
            MavMessage::PARAM_REQUEST_READ(r) if for_us(r.target_system, r.target_component) => {
                let index = match usize::try_from(r.param_index) {
                    Ok(i) => Some(i),
                    Err(_) => r.param_id.to_str().ok().and_then(by_name).map(|(i, _)| i),
                };
                out.extend(index.and_then(|i| self.value(i, firmware)));
                None
            }
            MavMessage::PARAM_SET(p) if for_us(p.target_system, p.target_component) => {
                let (index, setting) = p.param_id.to_str().ok().and_then(by_name)?;
                let v = check::decode(firmware, p.param_type, p.param_value);
                let accepted = match setting.with(&self.stored, v) {
                    Ok(cfg) => {
                        self.stored = cfg;
                        self.overrides.set(setting, v);
                        self.unsaved = true;
                        Some(Accepted { setting, value: v })
                    }
                    Err(e) => {
                        let why = match setting.kind {
                            Kind::Choice(names) => {
                                format!("0 to {}", names.len().saturating_sub(1))
                            }
                            _ => e.accepted.trim_start_matches("must be ").to_string(),
                        };
                        out.push(
                            Notice::new(
                                Severity::Warning,
                                format!("{} {} refused: {why}", setting.name, e.value),
                            )
                            .unprefixed_statustext(),
                        );
                        None
                    }
                };
                out.extend(self.value(index, firmware));
                accepted
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use mavlink::dialects::ardupilotmega::{
        PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA,
    };

    use super::*;

    const OURS: (u8, u8) = (1, 197);

    fn server() -> ParamServer {
        ParamServer::new(Config::default(), Overrides::default())
    }

    fn values(out: &[MavMessage]) -> Vec<PARAM_VALUE_DATA> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::PARAM_VALUE(v) => Some(v.clone()),
                _ => None,
            })
            .collect()
    }

    fn read(id: &str, param_index: i16) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index,
            target_system: 1,
            target_component: 197,
            param_id: id.into(),
        })
    }

    fn set(name: &str, value: f32, param_type: MavParamType, target: (u8, u8)) -> MavMessage {
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: target.0,
            target_component: target.1,
            param_id: name.into(),
            param_type,
        })
    }

    #[test]
    fn the_list_has_every_index_once_with_the_count() {
        let mut s = server();
        let mut out = Vec::new();
        let list = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 0,
        });
        s.on_message(&list, OURS, Firmware::ArduPilot, &mut out);
        let v = values(&out);
        assert_eq!(v.len(), SETTINGS.len());
        for (i, p) in v.iter().enumerate() {
            assert_eq!(p.param_index as usize, i);
            assert_eq!(p.param_count as usize, SETTINGS.len());
            assert_eq!(p.param_id.to_str().ok(), Some(SETTINGS[i].name));
        }
        // Another component's list, or another system's, is not ours.
        out.clear();
        let other = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        });
        s.on_message(&other, OURS, Firmware::ArduPilot, &mut out);
        let other_system = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 2,
            target_component: 0,
        });
        s.on_message(&other_system, OURS, Firmware::ArduPilot, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn read_by_name_and_by_index_give_the_same_value() {
        let mut s = server();
        let mut out = Vec::new();
        let (i, _) = by_name("MB_RATE_HZ").unwrap();
        for (id, index) in [("MB_RATE_HZ", -1), ("", i as i16)] {
            s.on_message(&read(id, index), OURS, Firmware::ArduPilot, &mut out);
        }
        let v = values(&out);
        assert_eq!(v.len(), 2);
        assert_eq!(v[0], v[1]);
        assert_eq!(v[0].param_value, 10.0);
        assert_eq!(v[0].param_type, MavParamType::MAV_PARAM_TYPE_REAL32);
        // An unknown name and an index past the end get no answer.
        out.clear();
        for (id, index) in [("MB_NOPE", -1), ("", SETTINGS.len() as i16)] {
            s.on_message(&read(id, index), OURS, Firmware::ArduPilot, &mut out);
        }
        assert!(out.is_empty());
    }

    #[test]
    fn an_accepted_set_changes_the_value_and_is_kept_as_an_override() {
        let mut s = server();
        let mut out = Vec::new();
        let a = s.on_message(
            &set(
                "MB_RATE_HZ",
                5.0,
                MavParamType::MAV_PARAM_TYPE_REAL32,
                (1, 197),
            ),
            OURS,
            Firmware::ArduPilot,
            &mut out,
        );
        assert_eq!(
            a.map(|a| (a.setting.name, a.value)),
            Some(("MB_RATE_HZ", 5.0))
        );
        assert_eq!(values(&out)[0].param_value, 5.0);
        assert_eq!(s.stored().output.rate_hz, 5.0);
        let text = s.take_unsaved().unwrap();
        assert!(text.contains("rate_hz = 5.0"), "{text}");
        assert_eq!(s.take_unsaved(), None);
    }

    #[test]
    fn a_refused_set_answers_the_kept_value_and_says_why() {
        let mut s = server();
        let mut out = Vec::new();
        let a = s.on_message(
            &set(
                "MB_RATE_HZ",
                80.0,
                MavParamType::MAV_PARAM_TYPE_REAL32,
                (1, 0),
            ),
            OURS,
            Firmware::ArduPilot,
            &mut out,
        );
        assert_eq!(a, None);
        assert_eq!(values(&out)[0].param_value, 10.0);
        let text: Vec<String> = out
            .iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(t) => t.text.to_str().ok().map(str::to_string),
                _ => None,
            })
            .collect();
        assert_eq!(text, ["MB_RATE_HZ 80 refused: between 1 and 50"]);
        assert_eq!(s.take_unsaved(), None);
    }

    #[test]
    fn px4_values_are_the_integer_bytes_and_ardupilot_values_the_cast() {
        let mut s = server();
        let (i, _) = by_name("MB_SEND").unwrap();
        let mut out = Vec::new();
        // PX4's ground station sends "always" (2) as the integer's bytes.
        let bytes = f32::from_bits(2);
        let a = s.on_message(
            &set(
                "MB_SEND",
                bytes,
                MavParamType::MAV_PARAM_TYPE_INT8,
                (1, 197),
            ),
            OURS,
            Firmware::Px4,
            &mut out,
        );
        assert_eq!(a.map(|a| a.value), Some(2.0));
        let v = values(&out);
        assert_eq!(v[0].param_value.to_bits(), 2);
        assert_eq!(v[0].param_index as usize, i);
        out.clear();
        s.on_message(&read("", i as i16), OURS, Firmware::ArduPilot, &mut out);
        assert_eq!(values(&out)[0].param_value, 2.0);
    }

    fn any_type() -> impl proptest::strategy::Strategy<Value = MavParamType> {
        use proptest::prelude::*;
        prop_oneof![
            Just(MavParamType::MAV_PARAM_TYPE_UINT8),
            Just(MavParamType::MAV_PARAM_TYPE_INT8),
            Just(MavParamType::MAV_PARAM_TYPE_INT16),
            Just(MavParamType::MAV_PARAM_TYPE_UINT32),
            Just(MavParamType::MAV_PARAM_TYPE_INT32),
            Just(MavParamType::MAV_PARAM_TYPE_REAL32),
            Just(MavParamType::MAV_PARAM_TYPE_REAL64),
        ]
    }

    proptest::proptest! {
        /// Any PARAM_SET (every bit pattern of the value, any type, either
        /// encoding) leaves a config that validates, answers with one
        /// PARAM_VALUE, and never panics.
        #[test]
        fn any_set_leaves_a_valid_config_and_one_answer(
            index in 0..SETTINGS.len(),
            bits in proptest::prelude::any::<u32>(),
            t in any_type(),
            px4 in proptest::prelude::any::<bool>(),
        ) {
            let mut s = server();
            let firmware = if px4 { Firmware::Px4 } else { Firmware::ArduPilot };
            let mut out = Vec::new();
            let msg = set(SETTINGS[index].name, f32::from_bits(bits), t, (1, 197));
            let accepted = s.on_message(&msg, OURS, firmware, &mut out);
            proptest::prop_assert!(s.stored().validate().is_ok());
            proptest::prop_assert_eq!(values(&out).len(), 1);
            proptest::prop_assert_eq!(accepted.is_some(), s.take_unsaved().is_some());
        }
    }
}
