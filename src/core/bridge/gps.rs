//! GPS: its health changing, the base track switching, positions.

use crate::estimator::gps::{GpsFail, GpsState};
use crate::estimator::reference_guard::PositionSource;

use super::{Bridge, Event, Observer, Refusal};

impl Bridge {
    pub(super) fn gps_changed(
        &mut self,
        was: GpsState,
        reason: Option<GpsFail>,
        obs: &mut dyn Observer,
    ) {
        let now = self.gps.state();
        if now == was {
            return;
        }
        let ready = self.readiness.verdict();
        let t_s = self.clock.now_s();
        match (now, &ready) {
            (GpsState::Lost, Ok(())) => {
                tracing::info!(t_s, ?reason, "GPS lost: sending compensated heading");
            }
            (GpsState::Lost, Err(why)) => {
                tracing::warn!(
                    t_s,
                    ?reason,
                    "GPS lost: no heading output, model not ready: {why}"
                );
            }
            (GpsState::Healthy, _) => tracing::info!(t_s, "GPS healthy: training"),
            _ => {}
        }
        if now == GpsState::Healthy {
            // Output stops; the next outage starts sending at once.
            self.next_send_s = f64::NEG_INFINITY;
        }
        self.switch_base(now == GpsState::Healthy);
        obs.event(&Event::Gps {
            t_s,
            state: now,
            reason,
            ready,
        });
    }

    /// The fused heading's track follows ATTITUDE while GPS is healthy and
    /// the gyro from the moment it is not (the autopilot may then be fusing
    /// what we send), each hand-over continuous at the newest ATTITUDE.
    fn switch_base(&mut self, healthy: bool) {
        let t_s = self.clock.now_s();
        let forced = self.forced();
        self.inertial.set_gps_healthy(t_s, healthy, forced);
        let Some(att) = self.latest_attitude else {
            return;
        };
        self.base_choice.reset();
        let (t_att, inertial) = (self.latest_attitude_t_s, &self.inertial);
        // Without GPS the configured carry holds: a gyro chosen while GPS
        // checked its bias has no check left.
        if healthy || self.cfg.output.carry == crate::config::Carry::Attitude {
            self.base
                .to_attitude(t_att, att.yaw_rad, |a, t| inertial.carry(a, t));
        } else {
            self.base.to_gyro(t_att, att.yaw_rad);
        }
    }

    /// A position reported by `source`: used unless it jumped (see
    /// [`PositionGuard`](crate::estimator::reference_guard::PositionGuard)), which is counted and stops training for a while.
    pub(super) fn on_position(
        &mut self,
        source: PositionSource,
        lat_deg: f64,
        lon_deg: f64,
        alt_m: f64,
        obs: &mut dyn Observer,
    ) {
        let t_s = self.clock.now_s();
        if let Err(jump) = self.positions.check(source, t_s, lat_deg, lon_deg) {
            self.counters.gps_position_jumps += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::GpsJump {
                    distance_m: jump.distance_m,
                    dt_s: jump.dt_s,
                },
            });
            return;
        }
        self.position = Some((lat_deg, lon_deg, alt_m));
    }
}
