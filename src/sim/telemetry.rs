//! From truth to telemetry: the autopilot's estimate errors (attitude, EKF
//! position), the GPS receiver, the IMU and the battery monitor, and the
//! MAVLink messages built from them.

use std::f64::consts::TAU;

use mavlink::dialects::ardupilotmega::{
    GpsFixType, MavAutopilot, MavModeFlag, MavState, MavSysStatusSensor,
    MavSysStatusSensorExtended, MavType, ATTITUDE_DATA, GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA,
    HEARTBEAT_DATA, RAW_IMU_DATA, SIMSTATE_DATA, SYS_STATUS_DATA,
};
use nalgebra::Vector3;

use super::kinematics::{Geodetic, G};
use super::scenario::{BatterySpec, ImuSpec};
use super::vehicles::Truth;
use crate::estimator::angle;
use crate::estimator::rng::{GaussMarkov, Xoshiro256};

/// Internal simulation rate; every message rate divides it.
pub(crate) const TICK_HZ: u32 = 200;
pub(crate) const DT: f64 = 1.0 / TICK_HZ as f64;
pub(crate) const TICK_US: u64 = 1_000_000 / TICK_HZ as u64;

const fn deg(d: f64) -> f64 {
    d * (std::f64::consts::PI / 180.0)
}

/// Rounds into an i16 field, saturating (NaN gives 0).
pub(crate) fn to_i16(x: f64) -> i16 {
    x.round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
}

fn deg_e7(d: f64) -> i32 {
    (d * 1e7).round() as i32
}

/// 0..35999 centidegrees.
fn cdeg(rad: f64) -> u16 {
    ((angle::wrap_2pi(rad).to_degrees() * 100.0).round() as u32 % 36_000) as u16
}

/// Errors of the autopilot's attitude estimate (what ATTITUDE reports minus
/// the truth). Slowly varying Gauss–Markov errors while GPS is healthy; while
/// it is out the yaw drifts like an uncorrected gyro bias (a few degrees a
/// minute), and when GPS returns the drift decays back.
/// `yaw_sigma_rad`: σ of the yaw's Gauss–Markov error while GPS is healthy.
#[derive(Debug, Clone)]
pub(crate) struct AttitudeEstimator {
    roll: GaussMarkov,
    pitch: GaussMarkov,
    yaw: GaussMarkov,
    drift_rad: f64,
    drift_rate: f64,
    was_out: bool,
}

const YAW_RECOVERY_TAU_S: f64 = 6.0;

impl AttitudeEstimator {
    pub(crate) fn new(dt: f64, yaw_sigma_rad: f64, rng: &mut Xoshiro256) -> Self {
        AttitudeEstimator {
            roll: GaussMarkov::stationary(deg(0.12), 3.0, dt, rng),
            pitch: GaussMarkov::stationary(deg(0.12), 3.0, dt, rng),
            yaw: GaussMarkov::stationary(yaw_sigma_rad, 20.0, dt, rng),
            drift_rad: 0.0,
            drift_rate: 0.0,
            was_out: false,
        }
    }

    pub(crate) fn step(
        &mut self,
        dt: f64,
        gps_out: bool,
        rng: &mut Xoshiro256,
        outage_rng: &mut Xoshiro256,
    ) {
        self.roll.step(rng);
        self.pitch.step(rng);
        self.yaw.step(rng);
        let w = rng.normal();
        if gps_out {
            if !self.was_out {
                self.drift_rate = outage_rng.signed(deg(0.035), deg(0.08));
            }
            self.drift_rad += self.drift_rate * dt + deg(0.02) * dt.sqrt() * w;
        } else {
            self.drift_rad *= (-dt / YAW_RECOVERY_TAU_S).exp();
        }
        self.was_out = gps_out;
    }

    /// Roll, pitch, yaw error, rad (without the per-message white noise).
    pub(crate) fn errors(&self) -> [f64; 3] {
        [
            self.roll.value(),
            self.pitch.value(),
            self.yaw.value() + self.drift_rad,
        ]
    }
}

/// The EKF's position error: small while GPS is healthy; dead reckoning with
/// a constant velocity error while it is out; converging back after.
#[derive(Debug, Clone)]
pub(crate) struct EkfPosition {
    err: [GaussMarkov; 3],
    dr_pos: Vector3<f64>,
    dr_vel: Vector3<f64>,
    was_out: bool,
}

impl EkfPosition {
    pub(crate) fn new(dt: f64, rng: &mut Xoshiro256) -> Self {
        EkfPosition {
            err: [
                GaussMarkov::stationary(0.25, 20.0, dt, rng),
                GaussMarkov::stationary(0.25, 20.0, dt, rng),
                GaussMarkov::stationary(0.4, 20.0, dt, rng),
            ],
            dr_pos: Vector3::zeros(),
            dr_vel: Vector3::zeros(),
            was_out: false,
        }
    }

    pub(crate) fn step(
        &mut self,
        dt: f64,
        gps_out: bool,
        rng: &mut Xoshiro256,
        outage_rng: &mut Xoshiro256,
    ) {
        for e in &mut self.err {
            e.step(rng);
        }
        if gps_out {
            if !self.was_out {
                let dir = outage_rng.uniform(0.0, TAU);
                let speed = outage_rng.uniform(0.1, 0.4);
                self.dr_vel = Vector3::new(speed * dir.cos(), speed * dir.sin(), 0.0);
            }
            self.dr_pos += self.dr_vel * dt;
        } else {
            self.dr_vel = Vector3::zeros();
            self.dr_pos *= (-dt / 5.0).exp();
        }
        self.was_out = gps_out;
    }

    pub(crate) fn message(
        &self,
        truth: &Truth,
        geo: &Geodetic,
        time_boot_ms: u32,
        yaw_estimate: f64,
    ) -> GLOBAL_POSITION_INT_DATA {
        let e = Vector3::new(
            self.err[0].value(),
            self.err[1].value(),
            self.err[2].value(),
        );
        let pos = truth.pos_ned_m + e + self.dr_pos;
        let vel = truth.vel_ned_m_s + self.dr_vel;
        let (lat, lon, alt) = geo.lla_of(pos);
        GLOBAL_POSITION_INT_DATA {
            time_boot_ms,
            lat: deg_e7(lat),
            lon: deg_e7(lon),
            alt: (alt * 1000.0).round() as i32,
            relative_alt: (-pos.z * 1000.0).round() as i32,
            vx: to_i16(vel.x * 100.0),
            vy: to_i16(vel.y * 100.0),
            vz: to_i16(vel.z * 100.0),
            hdg: cdeg(yaw_estimate),
        }
    }
}

/// A u-blox-like receiver: 3D fix with 10–14 satellites, HDOP 0.8–1.2,
/// h_acc 0.8–1.5 m while healthy; NO_FIX inside the outage windows; the
/// accuracy figures take a few seconds to settle after the fix returns.
#[derive(Debug, Clone)]
pub(crate) struct GpsReceiver {
    err: [GaussMarkov; 3],
    hdop: GaussMarkov,
    sats: GaussMarkov,
    vel_acc: GaussMarkov,
    last_fix: Option<(i32, i32, i32, i32)>,
    last_cog: u16,
    was_out: bool,
    recovered_at_s: Option<f64>,
}

impl GpsReceiver {
    pub(crate) fn new(dt: f64, rng: &mut Xoshiro256) -> Self {
        GpsReceiver {
            err: [
                GaussMarkov::stationary(0.5, 40.0, dt, rng),
                GaussMarkov::stationary(0.5, 40.0, dt, rng),
                GaussMarkov::stationary(0.9, 60.0, dt, rng),
            ],
            hdop: GaussMarkov::stationary(10.0, 60.0, dt, rng),
            sats: GaussMarkov::stationary(1.2, 45.0, dt, rng),
            vel_acc: GaussMarkov::stationary(40.0, 30.0, dt, rng),
            last_fix: None,
            last_cog: 0,
            was_out: false,
            recovered_at_s: None,
        }
    }

    pub(crate) fn step(&mut self, rng: &mut Xoshiro256) {
        for e in &mut self.err {
            e.step(rng);
        }
        self.hdop.step(rng);
        self.sats.step(rng);
        self.vel_acc.step(rng);
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn message(
        &mut self,
        truth: &Truth,
        geo: &Geodetic,
        geoid_m: f64,
        time_usec: u64,
        t_s: f64,
        no_fix: bool,
        rng: &mut Xoshiro256,
    ) -> GPS_RAW_INT_DATA {
        // The same draws in both branches keep the stream aligned.
        let vel_noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05;
        let u_sats = rng.next_f64();
        if no_fix {
            self.was_out = true;
            let (lat, lon, alt, alt_ellipsoid) = self.last_fix.unwrap_or_else(|| {
                let (lat, lon, alt) = geo.lla_of(Vector3::zeros());
                let alt_mm = (alt * 1000.0).round() as i32;
                (
                    deg_e7(lat),
                    deg_e7(lon),
                    alt_mm,
                    alt_mm + (geoid_m * 1000.0) as i32,
                )
            });
            return GPS_RAW_INT_DATA {
                time_usec,
                lat,
                lon,
                alt,
                eph: 9999,
                epv: 9999,
                vel: 0,
                cog: 0,
                fix_type: GpsFixType::GPS_FIX_TYPE_NO_FIX,
                satellites_visible: (u_sats * 4.0) as u8,
                alt_ellipsoid,
                h_acc: 999_999,
                v_acc: 999_999,
                vel_acc: 99_999,
                hdg_acc: 0,
                yaw: 0,
            };
        }
        if self.was_out {
            self.recovered_at_s = Some(t_s);
            self.was_out = false;
        }
        let settle = self
            .recovered_at_s
            .map(|t0| (-(t_s - t0) / 8.0).exp())
            .unwrap_or(0.0);
        let e = Vector3::new(
            self.err[0].value(),
            self.err[1].value(),
            self.err[2].value(),
        );
        let (lat, lon, alt) = geo.lla_of(truth.pos_ned_m + e);
        let vel = truth.vel_ned_m_s + vel_noise;
        let speed = vel.x.hypot(vel.y);
        // Course over ground is meaningless at walking pace: hold the last one.
        if speed > 0.5 {
            self.last_cog = cdeg(vel.y.atan2(vel.x));
        }
        let hdop = (100.0 + self.hdop.value()).clamp(80.0, 120.0);
        let h_acc = 800.0 + (hdop - 80.0) / 40.0 * 700.0 + 2500.0 * settle;
        let alt_mm = (alt * 1000.0).round() as i32;
        let alt_ellipsoid = alt_mm + (geoid_m * 1000.0).round() as i32;
        let fix = (deg_e7(lat), deg_e7(lon), alt_mm, alt_ellipsoid);
        self.last_fix = Some(fix);
        GPS_RAW_INT_DATA {
            time_usec,
            lat: fix.0,
            lon: fix.1,
            alt: fix.2,
            eph: hdop.round() as u16,
            epv: (hdop * 1.5).round() as u16,
            vel: (speed * 100.0).round().min(65_534.0) as u16,
            cog: self.last_cog,
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            satellites_visible: (12.0 + self.sats.value()).round().clamp(10.0, 14.0) as u8,
            alt_ellipsoid,
            h_acc: h_acc.round() as u32,
            v_acc: (1.6 * h_acc).round() as u32,
            vel_acc: ((180.0 + self.vel_acc.value()).clamp(100.0, 300.0) + 300.0 * settle).round()
                as u32,
            hdg_acc: 0,
            yaw: 0,
        }
    }
}

/// Accelerometer and gyro: truth plus a fixed residual bias and white noise.
#[derive(Debug, Clone)]
pub(crate) struct Imu {
    pub(crate) gyro_bias_mrad_s: Vector3<f64>,
    pub(crate) accel_bias_mg: Vector3<f64>,
    gyro_noise: f64,
    accel_noise: f64,
}

impl Imu {
    pub(crate) fn draw(spec: &ImuSpec, rng: &mut Xoshiro256) -> Self {
        let mut b = |m: f64| rng.uniform(-m, m);
        Imu {
            gyro_bias_mrad_s: Vector3::new(
                b(spec.gyro_bias_mrad_s),
                b(spec.gyro_bias_mrad_s),
                b(spec.gyro_bias_mrad_s),
            ),
            accel_bias_mg: Vector3::new(
                b(spec.accel_bias_mg),
                b(spec.accel_bias_mg),
                b(spec.accel_bias_mg),
            ),
            gyro_noise: spec.gyro_noise_mrad_s,
            accel_noise: spec.accel_noise_mg,
        }
    }

    /// (specific force mG, body rates mrad/s).
    pub(crate) fn measure(
        &self,
        truth: &Truth,
        rng: &mut Xoshiro256,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let na = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let ng = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let acc =
            truth.specific_force_body() * (1000.0 / G) + self.accel_bias_mg + na * self.accel_noise;
        let gyro = truth.body_rates() * 1000.0 + self.gyro_bias_mrad_s + ng * self.gyro_noise;
        (acc, gyro)
    }
}

/// Battery monitor: voltage under load and, where fitted, current and charge.
#[derive(Debug, Clone)]
pub(crate) struct Battery {
    spec: Option<BatterySpec>,
    used_mah: f64,
}

impl Battery {
    pub(crate) fn new(spec: Option<BatterySpec>) -> Self {
        Battery {
            spec,
            used_mah: 0.0,
        }
    }

    pub(crate) fn has_current(&self) -> bool {
        self.spec.is_some()
    }

    pub(crate) fn step(&mut self, current_a: f64, dt: f64) {
        self.used_mah += current_a * dt / 3.6;
    }

    /// (voltage mV, current cA or −1, remaining % or −1).
    fn status(&self, measured_current_a: f64) -> (u16, i16, i8) {
        match self.spec {
            Some(b) => {
                let frac = (self.used_mah / b.capacity_mah).clamp(0.0, 1.0);
                let volts = b.cells * (4.15 - 0.6 * frac) - b.internal_ohm * measured_current_a;
                (
                    (volts * 1000.0).round().clamp(0.0, 65_534.0) as u16,
                    to_i16(measured_current_a * 100.0),
                    (100.0 * (1.0 - frac)).round() as i8,
                )
            }
            // A voltage-only monitor on the rovers.
            None => (12_450, -1, -1),
        }
    }
}

fn sensors(battery: bool) -> MavSysStatusSensor {
    let mut s = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_YAW_POSITION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        | MavSysStatusSensor::MAV_SYS_STATUS_AHRS
        | MavSysStatusSensor::MAV_SYS_STATUS_LOGGING
        | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
    if battery {
        s |= MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY;
    }
    s
}

pub(crate) fn sys_status(
    battery: &Battery,
    measured_current_a: f64,
    gps_out: bool,
    load: u16,
) -> SYS_STATUS_DATA {
    let present = sensors(battery.has_current());
    let mut health = present;
    if gps_out {
        health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS);
    }
    let (voltage_battery, current_battery, battery_remaining) = battery.status(measured_current_a);
    SYS_STATUS_DATA {
        onboard_control_sensors_present: present,
        onboard_control_sensors_enabled: present,
        onboard_control_sensors_health: health,
        load,
        voltage_battery,
        current_battery,
        drop_rate_comm: 0,
        errors_comm: 0,
        errors_count1: 0,
        errors_count2: 0,
        errors_count3: 0,
        errors_count4: 0,
        battery_remaining,
        onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
    }
}

pub(crate) fn heartbeat(mav_type: MavType, truth: &Truth) -> HEARTBEAT_DATA {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
    if truth.armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    HEARTBEAT_DATA {
        custom_mode: truth.custom_mode,
        mavtype: mav_type,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status: if truth.armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
        mavlink_version: 3,
    }
}

/// ATTITUDE: truth + estimate errors + a little white noise; rates from the
/// bias-corrected gyro.
pub(crate) fn attitude(
    truth: &Truth,
    errors: [f64; 3],
    time_boot_ms: u32,
    rng: &mut Xoshiro256,
) -> ATTITUDE_DATA {
    let white = [rng.normal(), rng.normal(), rng.normal()];
    let rate_noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 3e-4;
    let w = truth.body_rates() + rate_noise;
    let e = truth.euler_rad;
    ATTITUDE_DATA {
        time_boot_ms,
        roll: angle::wrap_pi(e[0] + errors[0] + deg(0.03) * white[0]) as f32,
        pitch: (e[1] + errors[1] + deg(0.03) * white[1]) as f32,
        yaw: angle::wrap_pi(e[2] + errors[2] + deg(0.05) * white[2]) as f32,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
    }
}

/// SIMSTATE: the truth, as ArduPilot's SITL reports it.
pub(crate) fn simstate(truth: &Truth, geo: &Geodetic) -> SIMSTATE_DATA {
    let f = truth.specific_force_body();
    let w = truth.body_rates();
    let (lat, lon, _) = geo.lla_of(truth.pos_ned_m);
    SIMSTATE_DATA {
        roll: truth.euler_rad[0] as f32,
        pitch: truth.euler_rad[1] as f32,
        yaw: truth.yaw() as f32,
        xacc: f.x as f32,
        yacc: f.y as f32,
        zacc: f.z as f32,
        xgyro: w.x as f32,
        ygyro: w.y as f32,
        zgyro: w.z as f32,
        lat: deg_e7(lat),
        lng: deg_e7(lon),
    }
}

pub(crate) fn raw_imu(
    time_usec: u64,
    acc_mg: Vector3<f64>,
    gyro_mrad_s: Vector3<f64>,
    mag_mg: [i16; 3],
    temperature_cdeg: i16,
) -> RAW_IMU_DATA {
    RAW_IMU_DATA {
        time_usec,
        xacc: to_i16(acc_mg.x),
        yacc: to_i16(acc_mg.y),
        zacc: to_i16(acc_mg.z),
        xgyro: to_i16(gyro_mrad_s.x),
        ygyro: to_i16(gyro_mrad_s.y),
        zgyro: to_i16(gyro_mrad_s.z),
        xmag: mag_mg[0],
        ymag: mag_mg[1],
        zmag: mag_mg[2],
        id: 0,
        temperature: temperature_cdeg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_conversions_saturate_and_wrap() {
        assert_eq!(to_i16(1e9), i16::MAX);
        assert_eq!(to_i16(-1e9), i16::MIN);
        assert_eq!(to_i16(f64::NAN), 0);
        assert_eq!(cdeg(-1e-9), 0);
        assert_eq!(cdeg(deg(359.999)), 0);
        assert_eq!(cdeg(deg(-90.0)), 27_000);
    }
}
