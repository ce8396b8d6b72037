//! The attitude and IMU handlers.

use crate::core::telemetry::{self, CompassId, ImuSample};
use crate::estimator::align::Attitude;
use crate::estimator::gps::GpsState;
use crate::estimator::propagation::Check;

use super::{Bridge, Event, Observer, Refusal};

impl Bridge {
    /// RAW_IMU's gyro and accelerometer (HIGHRES_IMU's on PX4 without one).
    pub(super) fn on_imu(&mut self, id: CompassId, imu: ImuSample) {
        let wanted = id == CompassId::RawImu || (self.px4() && !self.raw_imu_seen);
        let Some(boot_s) = imu.boot_s.filter(|_| wanted) else {
            return;
        };
        let t_s = self.clock.map(boot_s, self.recv_us);
        let tilt = self.latest_attitude.map(|a| (a.roll_rad, a.pitch_rad));
        self.inertial.on_imu(t_s, &imu, tilt);
        let inertial = &self.inertial;
        self.base.maintain(t_s, |a, t| inertial.carry(a, t));
    }

    pub(super) fn on_attitude(&mut self, a: telemetry::AttitudeSample, obs: &mut dyn Observer) {
        let t_s = self.clock.map(a.boot_s, self.recv_us);
        if ![a.roll_rad, a.pitch_rad, a.yaw_rad]
            .iter()
            .all(|v| v.is_finite())
        {
            return;
        }
        let hold_s = self.cfg.input.max_attitude_age_s;
        let jump = self
            .reference
            .on_attitude(t_s, a.yaw_rad, a.euler_yaw_rate_rad_s, hold_s);
        // The fused heading is carried with motion, not with the autopilot's
        // corrections: checked against the gyro without GPS, and at a jump
        // (a reset of its yaw) always; the gyro alone while the autopilot
        // realigns on a GPS that came back.
        let check = if self.gps.returning() {
            Check::Gyro
        } else if self.gps.state() != GpsState::Healthy || jump.is_some() {
            Check::Bounded
        } else {
            Check::Follow
        };
        self.base
            .propagation
            .on_attitude(t_s, a.yaw_rad, a.euler_yaw_rate_rad_s, check);
        if let Some(jump) = jump {
            self.counters.attitude_jumps += 1;
            let ready = self.readiness.verdict().is_ok();
            self.reference.on_jump(jump, ready);
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::AttitudeJump {
                    unexplained_rad: jump,
                },
            });
        }
        self.attitudes.push(Attitude {
            t_s,
            roll_rad: a.roll_rad,
            pitch_rad: a.pitch_rad,
            yaw_rad: a.yaw_rad,
        });
        self.latest_attitude = Some(a);
        self.latest_attitude_t_s = t_s;
        obs.event(&Event::Attitude {
            t_s,
            yaw_rad: a.yaw_rad,
        });
        self.drain_pending(false, obs);
    }
}
