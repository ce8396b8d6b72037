//! Sending: the heading and how it is carried, and what is told.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::core::notices::Facts;
use crate::core::output::{self, Firmware, Transmit};
use crate::core::telemetry;
use crate::estimator::gps::GpsState;

use super::{Bridge, Event, Observer, Outgoing};

impl Bridge {
    pub(super) fn maybe_send(&mut self, out: &mut Vec<Outgoing>, obs: &mut dyn Observer) {
        let gps = self.gps.state();
        let now = self.clock.now_s();
        if now < self.next_send_s {
            return;
        }
        let earned = self.readiness.verdict().is_ok() && !self.anomaly_stop;
        let heading = if earned { self.heading_now(now) } else { None };
        let firmware = self.firmware;
        let send = output::decide(
            self.cfg.output.send,
            firmware,
            gps == GpsState::Healthy,
            heading.is_some(),
        );
        if send == Transmit::Nothing {
            return;
        }
        let period = 1.0 / self.cfg.output.rate_hz;
        self.next_send_s = if now - self.next_send_s > period {
            now + period
        } else {
            self.next_send_s + period
        };
        if self.autopilot.is_none() {
            return;
        }
        let boot_us = (self.clock.to_boot_s(now).max(0.0) * 1e6) as u64;
        let msg = match (send, heading) {
            (Transmit::Heading, Some((att, yaw, var))) => {
                let encoding = output::encoding_for(self.cfg.output.covariance, firmware);
                output::vision_position_estimate(
                    boot_us,
                    att.roll_rad,
                    att.pitch_rad,
                    yaw,
                    var,
                    self.reset_counter,
                    encoding,
                )
            }
            _ => {
                let attitude = self
                    .latest_attitude
                    .map(|a| (a.roll_rad, a.pitch_rad, a.yaw_rad));
                let keepalive = output::odometry_keepalive(boot_us, attitude, self.reset_counter);
                self.push_out(out, keepalive);
                self.counters.keepalive_sent += 1;
                return;
            }
        };
        let Some((_, yaw, var)) = heading else {
            return;
        };
        self.push_out(out, msg);
        self.counters.sent += 1;
        self.last_sigma_deg = Some(var.max(0.0).sqrt().to_degrees());
        self.following.on_sent(now, yaw, var);
        if gps != GpsState::Healthy {
            self.sent_in_outage = true;
            // PX4 has no source sets: it fuses our yaw as soon as it gets it.
            if firmware != Some(Firmware::ArduPilot) {
                self.following.start(now);
            }
        }
        obs.event(&Event::Sent {
            t_s: now,
            yaw_rad: yaw,
            variance_rad2: var,
        });
    }

    /// The fused heading carried to `now` and the attitude it goes out with.
    fn heading_now(&self, now: f64) -> Option<(telemetry::AttitudeSample, f64, f64)> {
        let att = self.latest_attitude?;
        // The newest attitude, carried to now with its yaw rate; a rate no
        // gyro measures (NaN, ±∞, beyond 2000°/s) carries nothing: the yaw
        // goes out as it was at the ATTITUDE's time.
        let dt = (now - self.latest_attitude_t_s).clamp(0.0, self.cfg.input.max_attitude_age_s);
        let rate = Some(att.yaw_rate_rad_s)
            .filter(|r| r.abs() <= MAX_GYRO_RATE_RAD_S)
            .unwrap_or(0.0);
        let inertial = &self.inertial;
        let (yaw_now, by_gyro) = self
            .base
            .yaw_by(now, att.yaw_rad + rate * dt, |a, t| inertial.carry(a, t));
        let (yaw, var) = self.fusion.heading(now, yaw_now)?;
        // The fused offset is a mean of heading minus track weighted over
        // τ, and its rate follows a constant drift: a gyro carrying the
        // track brings what else it does over those lags into it; ATTITUDE
        // carrying it, what the track did not follow of its increments.
        let tau = self.cfg.output.fusion_tau_s;
        let carry = if by_gyro && tau > 0.0 {
            inertial
                .gyro_fused_wander_variance(now, tau)
                .filter(|v| v.is_finite() && *v >= 0.0)
                .unwrap_or(0.0)
        } else {
            self.base.propagation.unfollowed_variance_rad2(now)
        };
        Some((att, yaw, var + carry))
    }

    fn push_out(&mut self, out: &mut Vec<Outgoing>, msg: MavMessage) {
        let Some((sys, _)) = self.autopilot else {
            return;
        };
        out.push(Outgoing {
            header: MavHeader {
                system_id: sys as u32,
                component_id: self.cfg.output.component_id,
                sequence: self.sequence,
            },
            msg,
        });
        self.sequence = self.sequence.wrapping_add(1);
    }

    /// The following check fed with the newest attitude, and what the
    /// ground station is told (notices, values).
    pub(super) fn narrate(&mut self, out: &mut Vec<Outgoing>) {
        let now = self.clock.now_s();
        if self.gps.state() == GpsState::Healthy && self.following.running() {
            self.following.stop();
        }
        if self.latest_attitude_t_s > self.followed_attitude_t_s {
            self.followed_attitude_t_s = self.latest_attitude_t_s;
            if let Some(a) = self.latest_attitude {
                self.following
                    .on_attitude(self.latest_attitude_t_s, a.yaw_rad);
            }
        }
        let facts = Facts {
            ready: self.readiness.verdict(),
            gps: self.gps.state(),
            heading_sent_in_outage: std::mem::take(&mut self.sent_in_outage),
            sigma_deg: self.last_sigma_deg,
            innovation_rms_deg: self.innovation_rms_deg(),
            anomaly_stop: self.anomaly_stop,
            following: self.following.verdict(),
            mag_delay_ms: Some(self.mag_delay_ms()),
        };
        self.narrator.observe(now, &facts);
        if !self.cfg.output.notices || self.autopilot.is_none() {
            return;
        }
        let boot_ms = (self.clock.to_boot_s(now).max(0.0) * 1e3) as u32;
        let mut msgs = Vec::new();
        self.narrator.poll(now, boot_ms, &facts, &mut msgs);
        for m in msgs {
            match m {
                MavMessage::STATUSTEXT(_) => self.counters.notices_sent += 1,
                _ => self.counters.values_sent += 1,
            }
            self.push_out(out, m);
        }
    }
}

/// A gyro's full scale (2000°/s): a yaw rate beyond it is not a measurement.
const MAX_GYRO_RATE_RAD_S: f64 = 34.9;
