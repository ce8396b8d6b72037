//! A fixed-wing flying straight legs and banked orbits: it turns because it
//! banks (χ̇ = g·tanφ·cosθ / V, coordinated).

use std::f64::consts::{PI, TAU};

use nalgebra::Vector3;

use super::{Truth, PLANE_AUTO};
use crate::estimator::rng::{GaussMarkov, Xoshiro256};
use crate::sim::kinematics::{NoiseOscillator, Tracker2, G};

#[derive(Debug, Clone, Copy)]
struct PlaneLeg {
    t0: f64,
    /// Commanded bank, rad (0 on the straight legs; positive: right turn).
    bank_rad: f64,
    /// Commanded vertical speed, down positive.
    vd_m_s: f64,
    speed_m_s: f64,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct PlaneParams {
    pub(crate) course0_rad: f64,
    pub(crate) altitude_agl_m: f64,
    /// Length of the schedule to build, s (the run length).
    pub(crate) duration_s: f64,
}

#[derive(Debug, Clone)]
pub(crate) struct Plane {
    legs: Vec<PlaneLeg>,
    idx: usize,
    t: f64,
    v: f64,
    vd: f64,
    course: f64,
    pos: Vector3<f64>,
    roll: Tracker2,
    pitch: Tracker2,
    turb_roll: NoiseOscillator,
    turb_pitch: NoiseOscillator,
    current_noise: GaussMarkov,
    pub(super) turned_rad: f64,
}

/// Angle of attack in level 1-g flight.
const PLANE_ALPHA0: f64 = 2.5 * PI / 180.0;
const PLANE_CRUISE_M_S: f64 = 20.0;

impl Plane {
    pub(crate) fn new(p: PlaneParams, dt: f64, rng: &mut Xoshiro256) -> Self {
        let mut legs = Vec::new();
        let mut t = 0.0;
        let mut i = 0usize;
        while t < p.duration_s + 60.0 {
            // Straight leg: climb, level, descend, level.
            let vd = match i % 4 {
                0 => -2.0,
                2 => 2.0,
                _ => 0.0,
            };
            let speed = rng.uniform(19.0, 22.0);
            legs.push(PlaneLeg {
                t0: t,
                bank_rad: 0.0,
                vd_m_s: vd,
                speed_m_s: speed,
            });
            t += rng.uniform(15.0, 25.0);
            // Orbit: right, right, left, left; 1.5 or 2.5 turns, so each orbit
            // reverses the course and the pattern stays over the field.
            let sign = if (i / 2).is_multiple_of(2) { 1.0 } else { -1.0 };
            let bank = rng.uniform(30.0, 45.0).to_radians();
            let turns = if i % 3 == 1 { 2.5 } else { 1.5 };
            let omega = G * bank.tan() * PLANE_ALPHA0.cos() / speed;
            legs.push(PlaneLeg {
                t0: t,
                bank_rad: sign * bank,
                vd_m_s: 0.0,
                speed_m_s: speed,
            });
            t += turns * TAU / omega;
            i += 1;
        }
        let first_speed = legs
            .first()
            .map(|l| l.speed_m_s)
            .unwrap_or(PLANE_CRUISE_M_S);
        Plane {
            legs,
            idx: 0,
            t: 0.0,
            v: first_speed,
            vd: 0.0,
            course: p.course0_rad,
            pos: Vector3::new(0.0, 0.0, -p.altitude_agl_m),
            roll: Tracker2::new(0.0, 2.5, 0.9),
            pitch: Tracker2::new(PLANE_ALPHA0, 3.0, 0.9),
            turb_roll: NoiseOscillator::new(0.4_f64.to_radians(), 0.8, 0.3),
            turb_pitch: NoiseOscillator::new(0.25_f64.to_radians(), 1.0, 0.3),
            current_noise: GaussMarkov::stationary(0.4, 1.0, dt, rng),
            turned_rad: 0.0,
        }
    }

    pub(super) fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
        while self.idx + 1 < self.legs.len() && self.t >= self.legs[self.idx + 1].t0 {
            self.idx += 1;
        }
        let leg = self.legs.get(self.idx).copied().unwrap_or(PlaneLeg {
            t0: 0.0,
            bank_rad: 0.0,
            vd_m_s: 0.0,
            speed_m_s: PLANE_CRUISE_M_S,
        });
        let i_noise = self.current_noise.step(rng);
        let (roll_c, roll_c_rate) = self.roll.advance(leg.bank_rad, 0.0, dt);
        let ad = ((leg.vd_m_s - self.vd) / 4.0).clamp(-1.5, 1.5);
        let av = ((leg.speed_m_s - self.v) / 5.0).clamp(-1.0, 1.0);
        let gamma = (-self.vd).atan2(self.v);
        let (pitch_c, pitch_c_rate) =
            self.pitch
                .advance(gamma + PLANE_ALPHA0 / roll_c.cos(), 0.0, dt);
        let (roll_n, roll_n_rate) = self.turb_roll.advance(dt, 1.0, rng);
        let (pitch_n, pitch_n_rate) = self.turb_pitch.advance(dt, 1.0, rng);
        // Coordinated turn from the commanded bank: χ̇ = g·tanφ·cosθ / V.
        let course_rate = G * roll_c.tan() * pitch_c.cos() / self.v;
        let (v, vd) = (self.v, self.vd);
        let (sc, cc) = self.course.sin_cos();
        let vel = Vector3::new(v * cc, v * sc, vd);
        let acc = Vector3::new(
            av * cc - v * course_rate * sc,
            av * sc + v * course_rate * cc,
            ad,
        );
        let load = 1.0 / roll_c.cos();
        let current =
            9.0 + 2.0 * (-vd) + 8.0 * (load - 1.0) + 0.8 * (v - PLANE_CRUISE_M_S) + i_noise;
        let truth = Truth {
            t_s: self.t,
            pos_ned_m: self.pos,
            vel_ned_m_s: vel,
            acc_ned_m_s2: acc,
            euler_rad: [roll_c + roll_n, pitch_c + pitch_n, self.course],
            euler_rate_rad_s: [
                roll_c_rate + roll_n_rate,
                pitch_c_rate + pitch_n_rate,
                course_rate,
            ],
            current_a: current.clamp(2.0, 40.0),
            armed: true,
            custom_mode: PLANE_AUTO,
        };
        self.pos += vel * dt + acc * (0.5 * dt * dt);
        self.v += av * dt;
        self.vd += ad * dt;
        self.course += course_rate * dt;
        self.turned_rad += course_rate.abs() * dt;
        self.t += dt;
        truth
    }
}
