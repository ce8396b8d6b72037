//! A multicopter flying a survey mission: it tilts its thrust to make the
//! acceleration its mission asks for, against drag in a gusting wind.

use std::f64::consts::{PI, TAU};

use nalgebra::Vector3;

use super::{Truth, COPTER_AUTO, COPTER_LAND};
use crate::estimator::angle;
use crate::estimator::rng::{GaussMarkov, Xoshiro256};
use crate::sim::kinematics::{self, MoveProfile, NoiseOscillator, Tracker2, G};

#[derive(Debug, Clone, Copy)]
enum Motion {
    Ground {
        armed: bool,
    },
    /// Along the down axis; `sign` −1 climbs.
    Vertical {
        sign: f64,
    },
    /// Along a horizontal unit vector (north, east), nose held.
    Horizontal {
        dir_n: f64,
        dir_e: f64,
    },
    /// A level turn at constant speed round (center_n, center_e), starting at
    /// polar angle `theta0` (atan2(east, north) from the centre); `sign` +1
    /// turns right. The nose follows the tangent.
    Arc {
        center_n: f64,
        center_e: f64,
        radius: f64,
        theta0: f64,
        sign: f64,
    },
    /// Hover turn: yaw ramps by the profile, `sign` +1 clockwise.
    Spin {
        sign: f64,
    },
}

#[derive(Debug, Clone, Copy)]
struct Segment {
    t0: f64,
    duration: f64,
    motion: Motion,
    profile: MoveProfile,
    pos0: Vector3<f64>,
    yaw0: f64,
    custom_mode: u32,
    /// Set on the survey legs, to count them.
    is_leg: bool,
}

impl Segment {
    /// (position, velocity, acceleration, yaw reference, yaw-rate reference).
    fn eval(&self, tau: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, f64, f64) {
        let z = Vector3::zeros();
        let (u, v, a) = self.profile.eval(tau);
        match self.motion {
            Motion::Ground { .. } => (self.pos0, z, z, self.yaw0, 0.0),
            Motion::Vertical { sign } => {
                let e = Vector3::new(0.0, 0.0, sign);
                (self.pos0 + e * u, e * v, e * a, self.yaw0, 0.0)
            }
            Motion::Horizontal { dir_n, dir_e } => {
                let e = Vector3::new(dir_n, dir_e, 0.0);
                (self.pos0 + e * u, e * v, e * a, self.yaw0, 0.0)
            }
            Motion::Arc {
                center_n,
                center_e,
                radius,
                theta0,
                sign,
            } => {
                let theta = theta0 + sign * u / radius;
                let (s, c) = theta.sin_cos();
                let radial = Vector3::new(c, s, 0.0);
                let tangent = Vector3::new(-s, c, 0.0) * sign;
                let pos = Vector3::new(center_n, center_e, self.pos0.z) + radial * radius;
                let acc = tangent * a - radial * (v * v / radius);
                (
                    pos,
                    tangent * v,
                    acc,
                    self.yaw0 + sign * u / radius,
                    sign * v / radius,
                )
            }
            Motion::Spin { sign } => (self.pos0, z, z, self.yaw0 + sign * u, sign * v),
        }
    }
}

struct MissionBuilder {
    t: f64,
    pos: Vector3<f64>,
    yaw: f64,
    segs: Vec<Segment>,
}

impl MissionBuilder {
    fn push(
        &mut self,
        duration: f64,
        motion: Motion,
        profile: MoveProfile,
        mode: u32,
        is_leg: bool,
    ) {
        if duration <= 0.0 {
            return;
        }
        self.segs.push(Segment {
            t0: self.t,
            duration,
            motion,
            profile,
            pos0: self.pos,
            yaw0: self.yaw,
            custom_mode: mode,
            is_leg,
        });
        self.t += duration;
    }

    fn ground(&mut self, duration: f64, armed: bool) {
        let profile = MoveProfile::new(0.0, 0.0, 1.0);
        self.push(
            duration,
            Motion::Ground { armed },
            profile,
            COPTER_AUTO,
            false,
        );
    }

    fn vertical(&mut self, to_down_m: f64, speed: f64, ramp_s: f64, mode: u32) {
        let d = to_down_m - self.pos.z;
        let profile = MoveProfile::new(d, speed, ramp_s);
        let sign = if d < 0.0 { -1.0 } else { 1.0 };
        self.push(
            profile.duration_s(),
            Motion::Vertical { sign },
            profile,
            mode,
            false,
        );
        self.pos.z = to_down_m;
    }

    /// A straight move, entering at `v_in` and leaving at `v_out`.
    fn fly(&mut self, to: [f64; 2], v_in: f64, speed: f64, v_out: f64, is_leg: bool) {
        let (dn, de) = (to[0] - self.pos.x, to[1] - self.pos.y);
        let dist = dn.hypot(de);
        if dist <= 0.0 {
            return;
        }
        let profile = MoveProfile::flying(dist, v_in, speed, v_out, COPTER_ACCEL);
        let motion = Motion::Horizontal {
            dir_n: dn / dist,
            dir_e: de / dist,
        };
        self.push(profile.duration_s(), motion, profile, COPTER_AUTO, is_leg);
        self.pos.x = to[0];
        self.pos.y = to[1];
    }

    /// A 180° turn at `speed` to the side `sign` (+1 right) of the current
    /// nose, ending `2·radius` across, nose reversed.
    fn u_turn(&mut self, sign: f64, radius: f64, speed: f64) {
        let (s, c) = self.yaw.sin_cos();
        // Right of a heading χ is (−sin χ, cos χ).
        let center_n = self.pos.x - sign * radius * s;
        let center_e = self.pos.y + sign * radius * c;
        let theta0 = (self.pos.y - center_e).atan2(self.pos.x - center_n);
        let profile = MoveProfile::flying(PI * radius, speed, speed, speed, COPTER_ACCEL);
        let motion = Motion::Arc {
            center_n,
            center_e,
            radius,
            theta0,
            sign,
        };
        self.push(profile.duration_s(), motion, profile, COPTER_AUTO, false);
        let end = theta0 + sign * PI;
        self.pos.x = center_n + radius * end.cos();
        self.pos.y = center_e + radius * end.sin();
        self.yaw += sign * PI;
    }

    /// Turns in place to `yaw`, adding `extra_turns` full turns (signed).
    fn face(&mut self, yaw: f64, extra_turns: f64) {
        let delta = angle::diff(yaw, self.yaw) + extra_turns * TAU;
        let profile = MoveProfile::new(delta, SPIN_RATE, 1.0);
        let sign = if delta < 0.0 { -1.0 } else { 1.0 };
        self.push(
            profile.duration_s(),
            Motion::Spin { sign },
            profile,
            COPTER_AUTO,
            false,
        );
        self.yaw += delta;
    }
}

/// Mission and airframe draws for the copter.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CopterParams {
    /// Length of one mission, padded with ground time; repeats after.
    pub(crate) cycle_s: f64,
    pub(crate) survey_heading_rad: f64,
    pub(crate) initial_yaw_rad: f64,
    pub(crate) wind_ned_m_s: [f64; 2],
    pub(crate) hover_current_a: f64,
}

#[derive(Debug, Clone)]
pub(crate) struct Copter {
    p: CopterParams,
    segs: Vec<Segment>,
    t: f64,
    cycle_start: f64,
    idx: usize,
    pub(super) legs_done: u64,
    yaw: Tracker2,
    /// Whole turns added to the mission's yaw reference when it is flown
    /// again, so that it goes on from where the spins left the vehicle.
    yaw_turns_rad: f64,
    roll: Tracker2,
    pitch: Tracker2,
    turb_roll: NoiseOscillator,
    turb_pitch: NoiseOscillator,
    gust_n: GaussMarkov,
    gust_e: GaussMarkov,
    current_noise: GaussMarkov,
    ground_tilt: [f64; 2],
}

/// Rotor drag per unit mass = DRAG·v_air (multicopter drag is mostly linear
/// in airspeed): 16° of tilt at 8 m/s in still air.
const COPTER_DRAG: f64 = 0.35;
/// Peak horizontal acceleration, ArduPilot's default WPNAV_ACCEL.
const COPTER_ACCEL: f64 = 2.5;
const SURVEY_ALT_M: f64 = 30.0;
/// The survey area is a square of side SURVEY_LEG_M flown twice, crosswise.
const SURVEY_LEG_M: f64 = 220.0;
const LEGS_PER_GRID: usize = 5;
const SURVEY_SPACING_M: f64 = SURVEY_LEG_M / (LEGS_PER_GRID - 1) as f64;
const SURVEY_SPEED_M_S: f64 = 8.0;
/// Speed through the banked U-turns between legs.
const TURN_SPEED_M_S: f64 = 5.0;
const SIDESTEP_SPEED_M_S: f64 = 5.0;
const SPIN_RATE: f64 = 60.0 * PI / 180.0;
/// Fastest yaw the copter turns at (ArduPilot's pilot yaw rate, PILOT_Y_RATE 202°/s).
const COPTER_MAX_YAW_RATE: f64 = 202.0 * PI / 180.0;

impl Copter {
    pub(crate) fn new(p: CopterParams, dt: f64, rng: &mut Xoshiro256) -> Self {
        let gust_n = GaussMarkov::stationary(0.8, 6.0, dt, rng);
        let gust_e = GaussMarkov::stationary(0.8, 6.0, dt, rng);
        let current_noise = GaussMarkov::stationary(0.6, 0.5, dt, rng);
        // Standing on uneven ground: the attitude starts there, not level.
        let ground_tilt = [
            rng.signed(0.2, 1.0).to_radians(),
            rng.signed(0.2, 1.0).to_radians(),
        ];
        Copter {
            p,
            segs: Self::mission(&p),
            t: 0.0,
            cycle_start: 0.0,
            idx: 0,
            legs_done: 0,
            yaw: Tracker2::new(p.initial_yaw_rad, 6.0, 1.0),
            yaw_turns_rad: 0.0,
            roll: Tracker2::new(ground_tilt[0], 12.0, 0.8),
            pitch: Tracker2::new(ground_tilt[1], 12.0, 0.8),
            turb_roll: NoiseOscillator::new(0.5_f64.to_radians(), 1.2, 0.4),
            turb_pitch: NoiseOscillator::new(0.5_f64.to_radians(), 1.0, 0.4),
            gust_n,
            gust_e,
            current_noise,
            ground_tilt,
        }
    }

    /// Take-off; a crosshatch survey of a square centred on home (five legs
    /// one way, five across), nose forward on the legs; between legs either a
    /// banked U-turn at speed or a stop, a hover turn (a full extra turn,
    /// alternating direction) and a sideways step; return, landing, disarm.
    fn mission(p: &CopterParams) -> Vec<Segment> {
        let mut b = MissionBuilder {
            t: 0.0,
            pos: Vector3::zeros(),
            yaw: p.initial_yaw_rad,
            segs: Vec::new(),
        };
        let beta = p.survey_heading_rad;
        let along = [beta.cos(), beta.sin()];
        let lat = [-beta.sin(), beta.cos()];
        let half = 0.5 * SURVEY_LEG_M;
        let origin = [-half * (along[0] + lat[0]), -half * (along[1] + lat[1])];

        b.ground(3.0, false);
        b.ground(4.0, true);
        // A brisk take-off: the current peaks near 40 A.
        b.vertical(-SURVEY_ALT_M, 3.0, 1.0, COPTER_AUTO);
        b.face(origin[1].atan2(origin[0]), 0.0);
        b.fly(origin, 0.0, SURVEY_SPEED_M_S, 0.0, false);
        let mut spin_sign = 1.0;
        // Grid 1 flies along the survey heading stepping right; grid 2 flies
        // across it, stepping back, and ends where grid 1 began.
        let neg = |v: [f64; 2]| [-v[0], -v[1]];
        for (leg_dir, step) in [(along, lat), (neg(lat), neg(along))] {
            let mut v_in = 0.0;
            for k in 0..LEGS_PER_GRID {
                let dir = if k % 2 == 0 { leg_dir } else { neg(leg_dir) };
                let u_turn_next = k + 1 < LEGS_PER_GRID && k % 2 == 0;
                if v_in == 0.0 {
                    let extra = if b.segs.iter().any(|s| s.is_leg) {
                        spin_sign
                    } else {
                        0.0
                    };
                    spin_sign = -spin_sign;
                    b.face(dir[1].atan2(dir[0]), extra);
                }
                let end = [
                    b.pos.x + SURVEY_LEG_M * dir[0],
                    b.pos.y + SURVEY_LEG_M * dir[1],
                ];
                let v_out = if u_turn_next { TURN_SPEED_M_S } else { 0.0 };
                b.fly(end, v_in, SURVEY_SPEED_M_S, v_out, true);
                if k + 1 == LEGS_PER_GRID {
                    break;
                }
                if u_turn_next {
                    // Turn towards the next leg: right if the step is to the right.
                    let right = [-dir[1], dir[0]];
                    let sign = if right[0] * step[0] + right[1] * step[1] > 0.0 {
                        1.0
                    } else {
                        -1.0
                    };
                    b.u_turn(sign, 0.5 * SURVEY_SPACING_M, TURN_SPEED_M_S);
                    v_in = TURN_SPEED_M_S;
                } else {
                    // Sideways to the next leg, nose still along the old one.
                    let to = [
                        b.pos.x + SURVEY_SPACING_M * step[0],
                        b.pos.y + SURVEY_SPACING_M * step[1],
                    ];
                    b.fly(to, 0.0, SIDESTEP_SPEED_M_S, 0.0, false);
                    v_in = 0.0;
                }
            }
        }
        b.face((-b.pos.y).atan2(-b.pos.x), 0.0);
        b.fly([0.0, 0.0], 0.0, SURVEY_SPEED_M_S, 0.0, false);
        b.vertical(0.0, 1.2, 2.0, COPTER_LAND);
        b.ground(3.0, true);
        let pad = (p.cycle_s - b.t).max(0.0);
        b.ground(pad, false);
        b.segs
    }

    fn cycle_len(&self) -> f64 {
        self.segs
            .last()
            .map(|s| s.t0 + s.duration)
            .unwrap_or(self.p.cycle_s)
            .max(1.0)
    }

    pub(super) fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
        let cycle = self.cycle_len();
        if self.t - self.cycle_start >= cycle {
            self.cycle_start += cycle;
            self.idx = 0;
            // Flown again from the yaw the vehicle stands at now.
            let yaw_now = self.yaw.value();
            let wrapped = angle::wrap_pi(yaw_now);
            self.segs = Self::mission(&CopterParams {
                initial_yaw_rad: wrapped,
                ..self.p
            });
            self.yaw_turns_rad = yaw_now - wrapped;
        }
        let tc = self.t - self.cycle_start;
        while self.idx + 1 < self.segs.len() && tc >= self.segs[self.idx + 1].t0 {
            if self.segs[self.idx].is_leg {
                self.legs_done += 1;
            }
            self.idx += 1;
        }
        let Some(seg) = self.segs.get(self.idx).copied() else {
            // An empty mission cannot be built, but stay on the ground if it were.
            return self.ground_truth(dt);
        };
        let (pos, vel, acc, yaw_ref, yaw_rate_ref) = seg.eval(tc - seg.t0);
        let (airborne, armed) = match seg.motion {
            Motion::Ground { armed } => (false, armed),
            _ => (true, true),
        };
        // The gust and noise processes run always, so their streams stay aligned.
        let gust = Vector3::new(self.gust_n.step(rng), self.gust_e.step(rng), 0.0);
        let i_noise = self.current_noise.step(rng);
        let (yaw, yaw_rate) = self.yaw.advance_limited(
            yaw_ref + self.yaw_turns_rad,
            yaw_rate_ref,
            dt,
            COPTER_MAX_YAW_RATE,
        );

        // Thrust per unit mass: T/m = a − g + DRAG·v_air.
        let wind = Vector3::new(self.p.wind_ned_m_s[0], self.p.wind_ned_m_s[1], 0.0) + gust;
        let v_air = vel - wind;
        let thrust = acc - Vector3::new(0.0, 0.0, G) + v_air * COPTER_DRAG;
        let (roll_t, pitch_t) = if airborne {
            let (s, c) = yaw.sin_cos();
            let t_f = c * thrust.x + s * thrust.y;
            let t_r = -s * thrust.x + c * thrust.y;
            let norm = thrust.norm().max(1e-6);
            (
                (t_r / norm).clamp(-1.0, 1.0).asin(),
                (-t_f).atan2(-thrust.z),
            )
        } else {
            (self.ground_tilt[0], self.ground_tilt[1])
        };
        let (roll_c, roll_c_rate) = self.roll.advance(roll_t, 0.0, dt);
        let (pitch_c, pitch_c_rate) = self.pitch.advance(pitch_t, 0.0, dt);
        let gain = if airborne { 1.0 } else { 0.0 };
        let (roll_n, roll_n_rate) = self.turb_roll.advance(dt, gain, rng);
        let (pitch_n, pitch_n_rate) = self.turb_pitch.advance(dt, gain, rng);
        let euler = [roll_c + roll_n, pitch_c + pitch_n, yaw];
        let euler_rate = [
            roll_c_rate + roll_n_rate,
            pitch_c_rate + pitch_n_rate,
            yaw_rate,
        ];
        let r = kinematics::body_rates(euler, euler_rate).z;
        let current = if airborne {
            // Power grows with thrust squared; yawing needs differential thrust.
            let load = thrust.norm() / G;
            self.p.hover_current_a * load * load + 6.0 * r.abs() + i_noise
        } else if armed {
            5.0 + 0.3 * i_noise
        } else {
            0.4 + 0.02 * i_noise
        };
        let truth = Truth {
            t_s: self.t,
            pos_ned_m: pos,
            vel_ned_m_s: vel,
            acc_ned_m_s2: acc,
            euler_rad: euler,
            euler_rate_rad_s: euler_rate,
            current_a: current.max(0.0),
            armed,
            custom_mode: seg.custom_mode,
        };
        self.t += dt;
        truth
    }

    fn ground_truth(&mut self, dt: f64) -> Truth {
        let z = Vector3::zeros();
        let truth = Truth {
            t_s: self.t,
            pos_ned_m: z,
            vel_ned_m_s: z,
            acc_ned_m_s2: z,
            euler_rad: [0.0, 0.0, self.p.initial_yaw_rad],
            euler_rate_rad_s: [0.0; 3],
            current_a: 0.0,
            armed: false,
            custom_mode: COPTER_AUTO,
        };
        self.t += dt;
        truth
    }

    /// End of the mission proper (landed, disarmed), before the ground padding.
    #[cfg(test)]
    fn mission_end_s(&self) -> f64 {
        self.segs.last().map(|s| s.t0).unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::stream::Stream;

    #[test]
    fn copter_mission_fits_its_cycle() {
        let mut rng = Stream::Params.rng(1);
        let p = CopterParams {
            cycle_s: 600.0,
            survey_heading_rad: 0.5,
            initial_yaw_rad: 0.0,
            wind_ned_m_s: [1.0, 2.0],
            hover_current_a: 16.0,
        };
        let c = Copter::new(p, 0.005, &mut rng);
        assert!(
            c.mission_end_s() > 500.0 && c.mission_end_s() < 598.0,
            "{}",
            c.mission_end_s()
        );
        assert!((c.cycle_len() - 600.0).abs() < 1e-9);
        let legs = c.segs.iter().filter(|s| s.is_leg).count();
        assert_eq!(legs, 2 * LEGS_PER_GRID);
        // Position, velocity and yaw reference are continuous across segments.
        for w in c.segs.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            let end = a.eval(a.duration);
            let start = b.eval(0.0);
            assert!((end.0 - start.0).norm() < 1e-6, "position jump at {}", b.t0);
            assert!((end.1 - start.1).norm() < 1e-6, "velocity jump at {}", b.t0);
            assert!((end.3 - start.3).abs() < 1e-6, "yaw jump at {}", b.t0);
        }
        let last = c.segs.last().unwrap();
        assert!(last.pos0.norm() < 1e-6, "lands at home");
    }
}
