//! Truth trajectories: position, velocity, acceleration, attitude and its
//! rates, battery current, stepped at the simulator's internal rate.
//!
//! Every model keeps its attitude as integrated ZYX Euler angles: the value
//! it reports for a tick plus `dt` times the rate it reports is exactly the
//! value of the next tick. Body rates follow from those rates, so the gyro
//! integrates back to the attitude; the accelerometer is the specific force
//! of the reported acceleration. What moves the vehicle is physical for its
//! kind: a car's yaw rate is curvature × speed and it leans out of the turn;
//! a plane turns because it banks (χ̇ = g·tanφ·cosθ / V, coordinated); a
//! multicopter tilts its thrust to make the acceleration its mission asks for,
//! against drag in a gusting wind.

use std::f64::consts::{PI, TAU};

use nalgebra::Vector3;

use super::kinematics::{self, MoveProfile, NoiseOscillator, Tracker2, G};
use crate::estimator::angle;
use crate::estimator::rng::{GaussMarkov, Xoshiro256};

/// The true state at one tick.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Truth {
    pub(crate) t_s: f64,
    pub(crate) pos_ned_m: Vector3<f64>,
    pub(crate) vel_ned_m_s: Vector3<f64>,
    pub(crate) acc_ned_m_s2: Vector3<f64>,
    /// Roll, pitch, yaw (yaw unwrapped: wrap before comparing).
    pub(crate) euler_rad: [f64; 3],
    /// Rates of the Euler angles over the step that starts at this tick.
    pub(crate) euler_rate_rad_s: [f64; 3],
    /// Battery current, A; 0 where the vehicle has no current path modelled.
    pub(crate) current_a: f64,
    pub(crate) armed: bool,
    /// ArduPilot flight mode number for HEARTBEAT.custom_mode.
    pub(crate) custom_mode: u32,
}

impl Truth {
    pub(crate) fn body_rates(&self) -> Vector3<f64> {
        kinematics::body_rates(self.euler_rad, self.euler_rate_rad_s)
    }

    pub(crate) fn specific_force_body(&self) -> Vector3<f64> {
        kinematics::specific_force_body(self.euler_rad, self.acc_ned_m_s2)
    }

    pub(crate) fn yaw(&self) -> f64 {
        angle::wrap_pi(self.euler_rad[2])
    }

    pub(crate) fn ground_speed(&self) -> f64 {
        self.vel_ned_m_s.x.hypot(self.vel_ned_m_s.y)
    }
}

/// ArduPilot mode numbers used in HEARTBEAT.custom_mode.
const ROVER_AUTO: u32 = 10;
const COPTER_AUTO: u32 = 3;
const COPTER_LAND: u32 = 9;
const PLANE_AUTO: u32 = 10;

/// One of the vehicle models.
#[derive(Debug, Clone)]
pub(crate) enum Vehicle {
    Ground(Box<GroundVehicle>),
    Copter(Box<Copter>),
    Plane(Box<Plane>),
}

impl Vehicle {
    /// The truth at the current tick; then steps the state by `dt`.
    pub(crate) fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
        match self {
            Vehicle::Ground(v) => v.advance(dt, rng),
            Vehicle::Copter(v) => v.advance(dt, rng),
            Vehicle::Plane(v) => v.advance(dt, rng),
        }
    }

    /// Laps of the track, figure-eights, survey legs flown or orbits turned.
    pub(crate) fn progress(&self) -> f64 {
        match self {
            Vehicle::Ground(v) => v.s / v.p.track.length(),
            Vehicle::Copter(v) => v.legs_done as f64,
            Vehicle::Plane(v) => v.turned_rad / TAU,
        }
    }
}

// ---------------------------------------------------------------- ground

/// A closed track given by its curvature along the arc length (positive:
/// turning right, course increasing).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Track {
    /// Straights long, short, long, short, joined by right-hand 90° corners
    /// whose curvature rises and falls as sin² (no jump in steering). Closes
    /// exactly by its four-fold symmetry.
    RoundedRect {
        long_m: f64,
        short_m: f64,
        corner_m: f64,
    },
    /// Two 360° loops, the first turning right and the second left, each
    /// with curvature κ0·sin²(2πu/L): zero where the loops meet, and the
    /// loop displacement vanishes, so the eight closes exactly.
    FigureEight { lobe_m: f64 },
    /// S-curves and loops, not closed: `s_waves` sine periods of curvature
    /// ±`s_curvature` over `s_wave_m` each, then a loop whose curvature rises
    /// and falls as sin² and turns `loop_turn_rad` in all. Loops that turn
    /// past 360° walk the S-curves round the compass, lap after lap.
    Course {
        s_wave_m: f64,
        s_curvature: f64,
        s_waves: u32,
        loop_m: f64,
        loop_turn_rad: f64,
    },
}

impl Track {
    pub(crate) fn length(&self) -> f64 {
        match *self {
            Track::RoundedRect {
                long_m,
                short_m,
                corner_m,
            } => 2.0 * (long_m + short_m) + 4.0 * corner_m,
            Track::FigureEight { lobe_m } => 2.0 * lobe_m,
            Track::Course {
                s_wave_m,
                s_waves,
                loop_m,
                ..
            } => f64::from(s_waves) * s_wave_m + loop_m,
        }
    }

    fn peak_curvature(&self) -> f64 {
        match *self {
            Track::RoundedRect { corner_m, .. } => PI / corner_m,
            Track::FigureEight { lobe_m } => 4.0 * PI / lobe_m,
            Track::Course {
                s_curvature,
                loop_m,
                loop_turn_rad,
                ..
            } => s_curvature
                .abs()
                .max(Self::loop_peak(loop_m, loop_turn_rad)),
        }
    }

    /// ∫ κ0·sin²(πu/L) du over [0, L] = κ0·L/2 = the loop's turn.
    fn loop_peak(loop_m: f64, turn_rad: f64) -> f64 {
        2.0 * turn_rad.abs() / loop_m
    }

    fn curvature(&self, s: f64) -> f64 {
        match *self {
            Track::RoundedRect {
                long_m,
                short_m,
                corner_m,
            } => {
                // A 90° corner: ∫ (π/L)·sin²(πu/L) du over [0, L] = π/2.
                let corner = |u: f64| PI / corner_m * (PI * u / corner_m).sin().powi(2);
                let mut u = s.rem_euclid(self.length());
                for straight in [long_m, short_m, long_m, short_m] {
                    if u < straight {
                        return 0.0;
                    }
                    u -= straight;
                    if u < corner_m {
                        return corner(u);
                    }
                    u -= corner_m;
                }
                0.0
            }
            Track::FigureEight { lobe_m } => {
                let k0 = 4.0 * PI / lobe_m;
                let u = s.rem_euclid(2.0 * lobe_m);
                if u < lobe_m {
                    k0 * (TAU * u / lobe_m).sin().powi(2)
                } else {
                    -k0 * (TAU * (u - lobe_m) / lobe_m).sin().powi(2)
                }
            }
            Track::Course {
                s_wave_m,
                s_curvature,
                s_waves,
                loop_m,
                loop_turn_rad,
            } => {
                let u = s.rem_euclid(self.length());
                let s_len = f64::from(s_waves) * s_wave_m;
                if u < s_len {
                    s_curvature * (TAU * u / s_wave_m).sin()
                } else {
                    let k0 = Self::loop_peak(loop_m, loop_turn_rad) * loop_turn_rad.signum();
                    k0 * (PI * (u - s_len) / loop_m).sin().powi(2)
                }
            }
        }
    }
}

/// What distinguishes the car on its loop from the rover doing eights.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GroundParams {
    pub(crate) track: Track,
    /// Course at the start of the track (turns the whole track on the map).
    pub(crate) course0_rad: f64,
    /// Standing still before driving off (the accelerometer at rest).
    pub(crate) start_delay_s: f64,
    pub(crate) cruise_m_s: f64,
    /// Speed given up at the tightest point of a turn.
    pub(crate) turn_slowdown_m_s: f64,
    /// Body roll per m/s² of lateral acceleration (leaning out of the turn).
    pub(crate) roll_per_lat_acc: f64,
    /// Body pitch per m/s² of longitudinal acceleration (squat and dive).
    pub(crate) pitch_per_long_acc: f64,
    /// Standard deviation of road-induced roll and pitch at speed, rad.
    pub(crate) road_roll_rad: f64,
    pub(crate) road_pitch_rad: f64,
    pub(crate) road_hz: f64,
}

#[derive(Debug, Clone)]
pub(crate) struct GroundVehicle {
    p: GroundParams,
    t: f64,
    /// Arc length travelled along the track.
    s: f64,
    v: f64,
    a_long: f64,
    course: f64,
    pos: Vector3<f64>,
    roll: Tracker2,
    pitch: Tracker2,
    road_roll: NoiseOscillator,
    road_pitch: NoiseOscillator,
}

impl GroundVehicle {
    pub(crate) fn new(p: GroundParams) -> Self {
        GroundVehicle {
            p,
            t: 0.0,
            s: 0.0,
            v: 0.0,
            a_long: 0.0,
            course: p.course0_rad,
            pos: Vector3::zeros(),
            // Suspension: about 1.3 Hz, well damped.
            roll: Tracker2::new(0.0, 8.0, 0.7),
            pitch: Tracker2::new(0.0, 8.0, 0.7),
            road_roll: NoiseOscillator::new(p.road_roll_rad, p.road_hz, 0.3),
            road_pitch: NoiseOscillator::new(p.road_pitch_rad, p.road_hz * 1.2, 0.3),
        }
    }

    fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
        let p = self.p;
        let k = p.track.curvature(self.s);
        let k_peak = p.track.peak_curvature();
        // Slow down ahead of the bends: look 2 s up the track.
        let ahead = p.track.curvature(self.s + 2.0 * self.v).abs().max(k.abs());
        let v_target = if self.t < p.start_delay_s {
            0.0
        } else {
            p.cruise_m_s - p.turn_slowdown_m_s * ahead / k_peak
        };
        let a_cmd = ((v_target - self.v) / 1.5).clamp(-2.0, 1.2);
        // The drivetrain answers with a lag, so the acceleration has no jumps.
        self.a_long += (a_cmd - self.a_long) * (dt / 0.6);
        if self.v + self.a_long * dt < 0.0 {
            self.a_long = -self.v / dt;
        }
        let a = self.a_long;
        let v = self.v;
        let course_rate = k * v;
        let (sc, cc) = self.course.sin_cos();
        let vel = Vector3::new(v * cc, v * sc, 0.0);
        let acc = Vector3::new(
            a * cc - v * course_rate * sc,
            a * sc + v * course_rate * cc,
            0.0,
        );
        let lat_acc = v * course_rate;
        let road_gain = (v / 8.0).min(1.0);
        let (roll_l, roll_l_rate) = self.roll.advance(-p.roll_per_lat_acc * lat_acc, 0.0, dt);
        let (pitch_l, pitch_l_rate) = self.pitch.advance(p.pitch_per_long_acc * a, 0.0, dt);
        let (roll_n, roll_n_rate) = self.road_roll.advance(dt, road_gain, rng);
        let (pitch_n, pitch_n_rate) = self.road_pitch.advance(dt, road_gain, rng);
        let truth = Truth {
            t_s: self.t,
            pos_ned_m: self.pos,
            vel_ned_m_s: vel,
            acc_ned_m_s2: acc,
            euler_rad: [roll_l + roll_n, pitch_l + pitch_n, self.course],
            euler_rate_rad_s: [
                roll_l_rate + roll_n_rate,
                pitch_l_rate + pitch_n_rate,
                course_rate,
            ],
            current_a: 0.0,
            armed: true,
            custom_mode: ROVER_AUTO,
        };
        self.pos += vel * dt + acc * (0.5 * dt * dt);
        self.s += v * dt + 0.5 * a * dt * dt;
        self.v += a * dt;
        self.course += course_rate * dt;
        self.t += dt;
        truth
    }
}

// ---------------------------------------------------------------- copter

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
    legs_done: u64,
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

    fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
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

// ---------------------------------------------------------------- plane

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
    turned_rad: f64,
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

    fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::stream::Stream;

    fn integrate_track(track: Track, n: usize) -> (f64, f64, f64) {
        let l = track.length();
        let ds = l / n as f64;
        let (mut x, mut y, mut chi) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let k = track.curvature((i as f64 + 0.5) * ds);
            let mid = chi + 0.5 * k * ds;
            x += mid.cos() * ds;
            y += mid.sin() * ds;
            chi += k * ds;
        }
        (x, y, chi)
    }

    #[test]
    fn tracks_close_and_turn_a_full_circle() {
        let (x, y, chi) = integrate_track(
            Track::RoundedRect {
                long_m: 200.0,
                short_m: 100.0,
                corner_m: 150.0,
            },
            200_000,
        );
        assert!(x.hypot(y) < 0.01, "loop gap {x} {y}");
        assert!((chi - TAU).abs() < 1e-6);
        let (x, y, chi) = integrate_track(Track::FigureEight { lobe_m: 130.0 }, 200_000);
        assert!(x.hypot(y) < 0.01, "eight gap {x} {y}");
        assert!(chi.abs() < 1e-6);
    }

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
