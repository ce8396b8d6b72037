//! A ground vehicle (car, rover) on a closed track: its yaw rate is curvature
//! × speed, and it leans out of the turn.

use std::f64::consts::{PI, TAU};

use nalgebra::Vector3;

use super::{Truth, ROVER_AUTO};
use crate::estimator::rng::Xoshiro256;
use crate::sim::kinematics::{NoiseOscillator, Tracker2};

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
    pub(super) p: GroundParams,
    t: f64,
    /// Arc length travelled along the track.
    pub(super) s: f64,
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

    pub(super) fn advance(&mut self, dt: f64, rng: &mut Xoshiro256) -> Truth {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
