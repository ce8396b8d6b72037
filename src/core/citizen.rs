//! Being a MAVLink citizen, sans-I/O: our heartbeat, the stream requests and
//! the EKF source-set switch with their COMMAND_ACK handling and retries, and
//! the watch on arriving rates. Time here is wall seconds since the start,
//! passed in, so the state machines are tested without a runtime.

// REQUEST_DATA_STREAM is deprecated in the XML, but it is the fallback that
// older ArduPilot firmware still honours.
#![allow(deprecated)]

use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavDataStream, MavMessage, MavModeFlag, MavResult, MavState, MavType,
    COMMAND_LONG_DATA, HEARTBEAT_DATA, REQUEST_DATA_STREAM_DATA,
};

use crate::config::Config;

/// How long to wait for a COMMAND_ACK before sending the command again.
pub const COMMAND_RETRY_S: f64 = 1.0;
/// Attempts of one command before giving up on it.
pub const COMMAND_ATTEMPTS: u32 = 3;
/// Attempts of the source-set switch: it matters more than a stream rate.
pub const SOURCE_SET_ATTEMPTS: u32 = 5;

pub const RAW_IMU_ID: u32 = 27;
pub const ATTITUDE_ID: u32 = 30;
pub const GPS_RAW_INT_ID: u32 = 24;
pub const SYS_STATUS_ID: u32 = 1;

/// Our HEARTBEAT: an onboard controller that is not an autopilot.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn command_long(target: (u8, u8), command: MavCmd, p1: f32, p2: f32, attempt: u32) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p1,
        param2: p2,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command,
        target_system: target.0,
        target_component: target.1,
        // MAVLink's command protocol: 0 on the first send, counting retries.
        confirmation: attempt.min(255) as u8,
    })
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RequestState {
    Waiting,
    InFlight { attempts: u32, next_s: f64 },
    Acked,
    Failed,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamRequest {
    pub msg_id: u32,
    pub rate_hz: f64,
    pub state: RequestState,
}

/// MAV_CMD_SET_MESSAGE_INTERVAL for each stream, one in flight at a time
/// (COMMAND_ACK does not say which message it answers), then
/// REQUEST_DATA_STREAM for whatever was not acknowledged.
#[derive(Debug, Clone)]
pub struct StreamRequests {
    pub items: Vec<StreamRequest>,
    pub fallback_sent: bool,
}

impl StreamRequests {
    pub fn new(cfg: &Config) -> Self {
        let r = &cfg.link.rates_hz;
        let items = [
            (RAW_IMU_ID, r.raw_imu),
            (ATTITUDE_ID, r.attitude),
            (GPS_RAW_INT_ID, r.gps_raw_int),
            (SYS_STATUS_ID, r.sys_status),
        ]
        .into_iter()
        .map(|(msg_id, rate_hz)| StreamRequest {
            msg_id,
            rate_hz,
            state: RequestState::Waiting,
        })
        .collect();
        StreamRequests {
            items,
            fallback_sent: false,
        }
    }

    pub fn asked_hz(&self, msg_id: u32) -> Option<f64> {
        self.items
            .iter()
            .find(|i| i.msg_id == msg_id)
            .map(|i| i.rate_hz)
    }

    pub fn done(&self) -> bool {
        self.items
            .iter()
            .all(|i| matches!(i.state, RequestState::Acked | RequestState::Failed))
    }

    /// Commands due at `wall_s` for the autopilot `target`.
    pub fn poll(&mut self, wall_s: f64, target: (u8, u8), out: &mut Vec<MavMessage>) {
        if let Some(i) = self
            .items
            .iter_mut()
            .find(|i| matches!(i.state, RequestState::InFlight { .. }))
        {
            if let RequestState::InFlight { attempts, next_s } = i.state {
                if wall_s < next_s {
                    return;
                }
                if attempts >= COMMAND_ATTEMPTS {
                    tracing::warn!(
                        msg_id = i.msg_id,
                        "no COMMAND_ACK for SET_MESSAGE_INTERVAL after {attempts} attempts"
                    );
                    i.state = RequestState::Failed;
                } else {
                    out.push(interval_command(target, i, attempts));
                    i.state = RequestState::InFlight {
                        attempts: attempts + 1,
                        next_s: wall_s + COMMAND_RETRY_S,
                    };
                    return;
                }
            }
        }
        if let Some(i) = self
            .items
            .iter_mut()
            .find(|i| i.state == RequestState::Waiting)
        {
            out.push(interval_command(target, i, 0));
            i.state = RequestState::InFlight {
                attempts: 1,
                next_s: wall_s + COMMAND_RETRY_S,
            };
            return;
        }
        if self.done() && !self.fallback_sent {
            self.fallback_sent = true;
            self.fallback(target, out);
        }
    }

    /// ArduPilot's stream groups for what SET_MESSAGE_INTERVAL did not set:
    /// RAW_SENS (RAW_IMU), EXT_STAT (GPS_RAW_INT, SYS_STATUS), EXTRA1 (ATTITUDE).
    fn fallback(&self, target: (u8, u8), out: &mut Vec<MavMessage>) {
        let groups = [
            (
                MavDataStream::MAV_DATA_STREAM_RAW_SENSORS,
                &[RAW_IMU_ID][..],
            ),
            (
                MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS,
                &[GPS_RAW_INT_ID, SYS_STATUS_ID][..],
            ),
            (MavDataStream::MAV_DATA_STREAM_EXTRA1, &[ATTITUDE_ID][..]),
        ];
        for (stream, ids) in groups {
            let rate = self
                .items
                .iter()
                .filter(|i| ids.contains(&i.msg_id) && i.state == RequestState::Failed)
                .map(|i| i.rate_hz)
                .fold(0.0, f64::max);
            if rate <= 0.0 {
                continue;
            }
            tracing::info!(?stream, rate, "falling back to REQUEST_DATA_STREAM");
            out.push(MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
                req_message_rate: rate.ceil().clamp(1.0, 400.0) as u16,
                target_system: target.0,
                target_component: target.1,
                req_stream_id: stream,
                start_stop: 1,
            }));
        }
    }

    /// A COMMAND_ACK for SET_MESSAGE_INTERVAL answers the one in flight.
    pub fn on_ack(&mut self, result: MavResult) {
        let Some(i) = self
            .items
            .iter_mut()
            .find(|i| matches!(i.state, RequestState::InFlight { .. }))
        else {
            return;
        };
        match result {
            MavResult::MAV_RESULT_ACCEPTED => i.state = RequestState::Acked,
            MavResult::MAV_RESULT_IN_PROGRESS => {}
            other => {
                tracing::warn!(msg_id = i.msg_id, ?other, "SET_MESSAGE_INTERVAL refused");
                i.state = RequestState::Failed;
            }
        }
    }
}

fn interval_command(target: (u8, u8), i: &StreamRequest, attempt: u32) -> MavMessage {
    command_long(
        target,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        i.msg_id as f32,
        (1e6 / i.rate_hz) as f32,
        attempt,
    )
}

/// MAV_CMD_SET_EKF_SOURCE_SET with retries until acknowledged.
#[derive(Debug, Clone, Default)]
pub struct SourceSwitch {
    /// The set the autopilot acknowledged last.
    pub confirmed: Option<u8>,
    /// (set, attempts so far, next send at) while waiting for the ACK.
    pending: Option<(u8, u32, f64)>,
    /// Every set commanded and when it was acknowledged: (wall s, set, accepted).
    pub history: Vec<(f64, u8, bool)>,
}

impl SourceSwitch {
    /// The set we want now (or are waiting to have).
    pub fn target(&self) -> Option<u8> {
        self.pending.map(|p| p.0).or(self.confirmed)
    }

    pub fn request(&mut self, set: u8) {
        if self.target() == Some(set) {
            return;
        }
        self.pending = Some((set, 0, f64::NEG_INFINITY));
    }

    pub fn poll(&mut self, wall_s: f64, target: (u8, u8), out: &mut Vec<MavMessage>) {
        let Some((set, attempts, next_s)) = self.pending else {
            return;
        };
        if wall_s < next_s {
            return;
        }
        if attempts >= SOURCE_SET_ATTEMPTS {
            tracing::warn!(
                set,
                "no COMMAND_ACK for SET_EKF_SOURCE_SET after {attempts} attempts: giving up"
            );
            self.pending = None;
            self.history.push((wall_s, set, false));
            return;
        }
        out.push(command_long(
            target,
            MavCmd::MAV_CMD_SET_EKF_SOURCE_SET,
            f32::from(set),
            0.0,
            attempts,
        ));
        self.pending = Some((set, attempts + 1, wall_s + COMMAND_RETRY_S));
    }

    pub fn on_ack(&mut self, wall_s: f64, result: MavResult) {
        let Some((set, _, _)) = self.pending else {
            return;
        };
        match result {
            MavResult::MAV_RESULT_ACCEPTED => {
                tracing::info!(set, "EKF source set switched");
                self.confirmed = Some(set);
                self.pending = None;
                self.history.push((wall_s, set, true));
            }
            MavResult::MAV_RESULT_IN_PROGRESS => {}
            other => {
                tracing::warn!(set, ?other, "SET_EKF_SOURCE_SET refused");
                self.pending = None;
                self.history.push((wall_s, set, false));
            }
        }
    }
}

/// Counts the autopilot's messages per id over a window of wall time and
/// says when fewer arrive than were asked.
#[derive(Debug, Clone)]
pub struct RateMonitor {
    window_start_s: Option<f64>,
    counts: [u64; 4],
    /// The rates measured over the last full window, Hz (RAW_IMU, ATTITUDE, GPS_RAW_INT, SYS_STATUS).
    pub measured_hz: [Option<f64>; 4],
}

pub const WATCHED: [u32; 4] = [RAW_IMU_ID, ATTITUDE_ID, GPS_RAW_INT_ID, SYS_STATUS_ID];
pub const RATE_WINDOW_S: f64 = 10.0;
/// Below this share of the asked rate the rate counts as low.
pub const RATE_TOLERANCE: f64 = 0.8;

impl Default for RateMonitor {
    fn default() -> Self {
        RateMonitor {
            window_start_s: None,
            counts: [0; 4],
            measured_hz: [None; 4],
        }
    }
}

impl RateMonitor {
    pub fn count(&mut self, msg_id: u32) {
        if let Some(k) = WATCHED.iter().position(|&w| w == msg_id) {
            self.counts[k] += 1;
        }
    }

    /// Starts (or restarts, after a silence) the measurement.
    pub fn restart(&mut self, wall_s: f64) {
        self.window_start_s = Some(wall_s);
        self.counts = [0; 4];
    }

    /// Closes a window that is complete; returns the (msg id, measured, asked) that fell short.
    pub fn check(&mut self, wall_s: f64, asked: &StreamRequests) -> Vec<(u32, f64, f64)> {
        let Some(start) = self.window_start_s else {
            return Vec::new();
        };
        let span = wall_s - start;
        if span < RATE_WINDOW_S {
            return Vec::new();
        }
        let mut low = Vec::new();
        for (k, &id) in WATCHED.iter().enumerate() {
            let hz = self.counts[k] as f64 / span;
            self.measured_hz[k] = Some(hz);
            if let Some(want) = asked.asked_hz(id) {
                if hz < RATE_TOLERANCE * want {
                    low.push((id, hz, want));
                }
            }
        }
        self.restart(wall_s);
        low
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmds(out: &[MavMessage]) -> Vec<(MavCmd, f32, f32, u8)> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => {
                    Some((c.command, c.param1, c.param2, c.confirmation))
                }
                _ => None,
            })
            .collect()
    }

    #[test]
    fn given_acks_when_polled_then_each_stream_is_asked_once_in_order() {
        let mut s = StreamRequests::new(&Config::default());
        let mut out = Vec::new();
        for k in 0..4 {
            s.poll(k as f64 * 0.1, (1, 1), &mut out);
            s.on_ack(MavResult::MAV_RESULT_ACCEPTED);
        }
        s.poll(1.0, (1, 1), &mut out);
        let c = cmds(&out);
        assert_eq!(c.len(), 4);
        assert_eq!(
            c[0],
            (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 27.0, 100_000.0, 0)
        );
        assert_eq!(c[2].1, 24.0);
        assert!(s.done() && s.fallback_sent);
        assert_eq!(
            out.len(),
            4,
            "no REQUEST_DATA_STREAM when all were acknowledged"
        );
    }

    #[test]
    fn given_no_acks_then_retries_then_falls_back_to_request_data_stream() {
        let mut s = StreamRequests::new(&Config::default());
        let mut out = Vec::new();
        let mut t = 0.0;
        while !s.fallback_sent && t < 100.0 {
            s.poll(t, (1, 1), &mut out);
            t += 0.25;
        }
        let c = cmds(&out);
        assert_eq!(c.len(), 4 * COMMAND_ATTEMPTS as usize);
        assert_eq!(c[1].3, 1, "the retry counts in confirmation");
        let streams: Vec<_> = out
            .iter()
            .filter_map(|m| match m {
                MavMessage::REQUEST_DATA_STREAM(r) => Some((r.req_stream_id, r.req_message_rate)),
                _ => None,
            })
            .collect();
        assert_eq!(
            streams,
            vec![
                (MavDataStream::MAV_DATA_STREAM_RAW_SENSORS, 10),
                (MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS, 5),
                (MavDataStream::MAV_DATA_STREAM_EXTRA1, 10)
            ]
        );
    }

    #[test]
    fn given_a_source_set_request_when_unacknowledged_then_retried_then_abandoned() {
        let mut s = SourceSwitch::default();
        s.request(2);
        let mut out = Vec::new();
        for k in 0..20 {
            s.poll(k as f64 * 0.5, (1, 1), &mut out);
        }
        assert_eq!(cmds(&out).len(), SOURCE_SET_ATTEMPTS as usize);
        assert_eq!(s.target(), None);
        assert_eq!(s.history.last().map(|h| (h.1, h.2)), Some((2, false)));
    }

    #[test]
    fn given_an_ack_then_the_set_is_confirmed_and_not_sent_again() {
        let mut s = SourceSwitch::default();
        s.request(2);
        let mut out = Vec::new();
        s.poll(0.0, (1, 1), &mut out);
        s.on_ack(0.1, MavResult::MAV_RESULT_ACCEPTED);
        s.request(2);
        s.poll(5.0, (1, 1), &mut out);
        assert_eq!(
            cmds(&out),
            vec![(MavCmd::MAV_CMD_SET_EKF_SOURCE_SET, 2.0, 0.0, 0)]
        );
        assert_eq!(s.confirmed, Some(2));
        s.request(1);
        s.poll(6.0, (1, 1), &mut out);
        assert_eq!(cmds(&out)[1].1, 1.0);
    }

    #[test]
    fn a_rate_below_what_was_asked_is_reported() {
        let asked = StreamRequests::new(&Config::default());
        let mut m = RateMonitor::default();
        m.restart(0.0);
        for _ in 0..100 {
            m.count(RAW_IMU_ID);
            m.count(ATTITUDE_ID);
        }
        for _ in 0..50 {
            m.count(GPS_RAW_INT_ID);
            m.count(SYS_STATUS_ID);
        }
        assert!(m.check(5.0, &asked).is_empty(), "window not complete");
        let low = m.check(10.0, &asked);
        assert!(low.is_empty(), "{low:?}");
        for _ in 0..10 {
            m.count(RAW_IMU_ID);
        }
        let low: Vec<u32> = m.check(20.0, &asked).iter().map(|l| l.0).collect();
        assert_eq!(
            low,
            vec![RAW_IMU_ID, ATTITUDE_ID, GPS_RAW_INT_ID, SYS_STATUS_ID]
        );
    }
}
