//! Rigid-body kinematics for the simulator: ZYX Euler angles, body rates,
//! specific force, tilt compensation, flat-earth geodetic conversion, and the
//! small dynamic elements (trackers, noise oscillators) the vehicles are built
//! from. Body axes FRD, earth axes NED.

use nalgebra::{Matrix3, Vector3};

use crate::estimator::rng::Xoshiro256;

/// Standard gravity, m/s².
pub(crate) const G: f64 = 9.80665;

/// Active rotation about x by `a`.
pub(crate) fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

pub(crate) fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

pub(crate) fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// R_bn, body to NED, for ZYX Euler angles: R = Rz(ψ)·Ry(θ)·Rx(φ).
pub(crate) fn body_to_ned(euler: [f64; 3]) -> Matrix3<f64> {
    rot_z(euler[2]) * rot_y(euler[1]) * rot_x(euler[0])
}

/// Body rates (p, q, r) from Euler angles and their rates:
/// p = φ̇ − ψ̇ sinθ, q = θ̇ cosφ + ψ̇ cosθ sinφ, r = −θ̇ sinφ + ψ̇ cosθ cosφ.
pub(crate) fn body_rates(euler: [f64; 3], euler_rate: [f64; 3]) -> Vector3<f64> {
    let (sphi, cphi) = euler[0].sin_cos();
    let (sth, cth) = euler[1].sin_cos();
    let [dphi, dth, dpsi] = euler_rate;
    Vector3::new(
        dphi - dpsi * sth,
        dth * cphi + dpsi * cth * sphi,
        -dth * sphi + dpsi * cth * cphi,
    )
}

/// What an accelerometer measures, in body axes: R_bnᵀ·(a − g), g = (0, 0, G).
pub(crate) fn specific_force_body(euler: [f64; 3], acc_ned: Vector3<f64>) -> Vector3<f64> {
    body_to_ned(euler).transpose() * (acc_ned - Vector3::new(0.0, 0.0, G))
}

/// Magnetic heading of a body-frame field, levelled with roll and pitch: the
/// same tilt compensation the bridge uses.
pub(crate) fn tilt_compensated_heading(m: Vector3<f64>, roll: f64, pitch: f64) -> f64 {
    crate::estimator::heading::magnetic_heading([m.x, m.y, m.z], roll, pitch)
}

/// Local flat-earth conversion from NED metres around a home point to
/// WGS-84 latitude, longitude and height (good to centimetres over a few km).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geodetic {
    pub(crate) lat0_deg: f64,
    pub(crate) lon0_deg: f64,
    pub(crate) alt0_m: f64,
    m_per_rad_lat: f64,
    m_per_rad_lon: f64,
}

impl Geodetic {
    pub(crate) fn new(lat0_deg: f64, lon0_deg: f64, alt0_m: f64) -> Self {
        const A: f64 = 6_378_137.0;
        const E2: f64 = 6.694_379_990_14e-3;
        let phi = lat0_deg.to_radians();
        let w = 1.0 - E2 * phi.sin().powi(2);
        let r_meridian = A * (1.0 - E2) / w.powf(1.5);
        let r_normal = A / w.sqrt();
        Geodetic {
            lat0_deg,
            lon0_deg,
            alt0_m,
            m_per_rad_lat: r_meridian + alt0_m,
            m_per_rad_lon: (r_normal + alt0_m) * phi.cos(),
        }
    }

    /// (latitude °, longitude °, altitude m) of a NED offset from home.
    pub(crate) fn lla_of(&self, ned: Vector3<f64>) -> (f64, f64, f64) {
        (
            self.lat0_deg + (ned.x / self.m_per_rad_lat).to_degrees(),
            self.lon0_deg + (ned.y / self.m_per_rad_lon).to_degrees(),
            self.alt0_m - ned.z,
        )
    }
}

/// Second-order tracker: ẍ = ωn²(x* − x) + 2ζωn(ẋ* − ẋ). Stands for a
/// suspension, an attitude loop or a yaw controller. Integrated
/// semi-implicitly; `advance` returns the value at the start of the step and
/// the rate that carries it to the next step, so x[k+1] = x[k] + dt·rate[k]
/// holds exactly.
#[derive(Debug, Clone)]
pub(crate) struct Tracker2 {
    x: f64,
    v: f64,
    wn: f64,
    zeta: f64,
}

impl Tracker2 {
    pub(crate) fn new(x0: f64, wn: f64, zeta: f64) -> Self {
        Tracker2 {
            x: x0,
            v: 0.0,
            wn,
            zeta,
        }
    }

    pub(crate) fn advance(&mut self, target: f64, target_rate: f64, dt: f64) -> (f64, f64) {
        self.advance_limited(target, target_rate, dt, f64::INFINITY)
    }

    /// [`Tracker2::advance`] with the rate held within ±`max_rate`.
    pub(crate) fn advance_limited(
        &mut self,
        target: f64,
        target_rate: f64,
        dt: f64,
        max_rate: f64,
    ) -> (f64, f64) {
        let x0 = self.x;
        let a = self.wn * self.wn * (target - self.x)
            + 2.0 * self.zeta * self.wn * (target_rate - self.v);
        self.v = (self.v + a * dt).clamp(-max_rate, max_rate);
        self.x += self.v * dt;
        (x0, self.v)
    }

    /// The tracked value now.
    pub(crate) fn value(&self) -> f64 {
        self.x
    }
}

/// A lightly damped oscillator driven by band-limited noise:
/// ẍ = −ω²x − 2ζωẋ + f, with f a Gauss–Markov force of correlation time
/// τf = 1/(2π·2 f₀). Road roughness on a suspension, turbulence on an
/// airframe. The force is smooth (not white), so the rate ẋ is too, as a
/// real body's is: sampled at 10 Hz it still integrates to the angle.
/// Same stepping contract as [`Tracker2`].
#[derive(Debug, Clone)]
pub(crate) struct NoiseOscillator {
    x: f64,
    v: f64,
    f: f64,
    w: f64,
    zeta: f64,
    tau_f: f64,
    sigma_f: f64,
}

impl NoiseOscillator {
    /// An oscillator at `freq_hz` whose angle has standard deviation ≈ `sigma`.
    pub(crate) fn new(sigma: f64, freq_hz: f64, zeta: f64) -> Self {
        let w = std::f64::consts::TAU * freq_hz;
        let tau_f = 1.0 / (2.0 * w);
        // White forcing of intensity q² gives σx² = q²/(4ζω³); a Gauss–Markov
        // force has, near ω, the intensity 2σf²τf / (1 + ω²τf²).
        let q = sigma * (4.0 * zeta * w * w * w).sqrt();
        let sigma_f = q * ((1.0 + w * w * tau_f * tau_f) / (2.0 * tau_f)).sqrt();
        NoiseOscillator {
            x: 0.0,
            v: 0.0,
            f: 0.0,
            w,
            zeta,
            tau_f,
            sigma_f,
        }
    }

    /// `gain` scales the excitation (0 at rest: the oscillation dies out).
    pub(crate) fn advance(&mut self, dt: f64, gain: f64, rng: &mut Xoshiro256) -> (f64, f64) {
        let x0 = self.x;
        let phi = (-dt / self.tau_f).exp();
        self.f = phi * self.f + self.sigma_f * (1.0 - phi * phi).sqrt() * rng.normal();
        let a = -self.w * self.w * self.x - 2.0 * self.zeta * self.w * self.v + gain * self.f;
        self.v += a * dt;
        self.x += self.v * dt;
        (x0, self.v)
    }
}

/// Smooth motion along one coordinate: a raised-cosine acceleration ramp
/// from the entry speed to the cruise speed, cruise, and a ramp down to the
/// exit speed, so position, speed and acceleration are all continuous (also
/// across consecutive moves whose speeds match).
#[derive(Debug, Clone, Copy)]
pub(crate) struct MoveProfile {
    dist: f64,
    v_in: f64,
    speed: f64,
    v_out: f64,
    ramp_in_s: f64,
    ramp_out_s: f64,
    duration_s: f64,
}

impl MoveProfile {
    /// From rest to rest over `dist`; a move too short to reach `max_speed`
    /// keeps its two full ramps and goes slower.
    pub(crate) fn new(dist: f64, max_speed: f64, ramp_s: f64) -> Self {
        let dist = dist.abs();
        if dist <= 0.0 || max_speed <= 0.0 || ramp_s <= 0.0 {
            return MoveProfile::still();
        }
        let speed = max_speed.min(dist / ramp_s);
        MoveProfile {
            dist,
            v_in: 0.0,
            speed,
            v_out: 0.0,
            ramp_in_s: ramp_s,
            ramp_out_s: ramp_s,
            duration_s: dist / speed + ramp_s,
        }
    }

    /// Entering at `v_in`, leaving at `v_out` (both ≤ `speed`), with ramps
    /// whose peak acceleration is `accel` (shortened if the move is short).
    pub(crate) fn flying(dist: f64, v_in: f64, speed: f64, v_out: f64, accel: f64) -> Self {
        let dist = dist.abs();
        if dist <= 0.0 || speed <= 0.0 || accel <= 0.0 {
            return MoveProfile::still();
        }
        let (v_in, v_out) = (v_in.clamp(0.0, speed), v_out.clamp(0.0, speed));
        // Raised cosine from va to vb over T peaks at π·|vb − va| / (2T).
        let ramp = |dv: f64| std::f64::consts::PI * dv / (2.0 * accel);
        let (mut t_in, mut t_out) = (ramp(speed - v_in), ramp(speed - v_out));
        let ramp_dist = 0.5 * (v_in + speed) * t_in + 0.5 * (v_out + speed) * t_out;
        if ramp_dist > dist {
            let k = dist / ramp_dist;
            t_in *= k;
            t_out *= k;
        }
        let cruise_dist = dist - 0.5 * (v_in + speed) * t_in - 0.5 * (v_out + speed) * t_out;
        MoveProfile {
            dist,
            v_in,
            speed,
            v_out,
            ramp_in_s: t_in,
            ramp_out_s: t_out,
            duration_s: t_in + cruise_dist.max(0.0) / speed + t_out,
        }
    }

    fn still() -> Self {
        MoveProfile {
            dist: 0.0,
            v_in: 0.0,
            speed: 0.0,
            v_out: 0.0,
            ramp_in_s: 0.0,
            ramp_out_s: 0.0,
            duration_s: 0.0,
        }
    }

    pub(crate) fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Raised-cosine ramp from `va` to `vb` over `t_ramp`, `t` into it.
    fn ramp(va: f64, vb: f64, t_ramp: f64, t: f64) -> (f64, f64, f64) {
        if t_ramp <= 0.0 {
            return (va * t, va, 0.0);
        }
        let w = std::f64::consts::PI / t_ramp;
        let (s, c) = (w * t).sin_cos();
        let dv = vb - va;
        (
            va * t + 0.5 * dv * (t - s / w),
            va + 0.5 * dv * (1.0 - c),
            0.5 * dv * w * s,
        )
    }

    /// Distance, speed and acceleration `t` seconds into the move.
    pub(crate) fn eval(&self, t: f64) -> (f64, f64, f64) {
        if self.duration_s <= 0.0 {
            return (0.0, 0.0, 0.0);
        }
        let t = t.clamp(0.0, self.duration_s);
        let t_down = self.duration_s - self.ramp_out_s;
        if t < self.ramp_in_s {
            Self::ramp(self.v_in, self.speed, self.ramp_in_s, t)
        } else if t <= t_down {
            let u_in = 0.5 * (self.v_in + self.speed) * self.ramp_in_s;
            (u_in + self.speed * (t - self.ramp_in_s), self.speed, 0.0)
        } else {
            // Mirror of a ramp from v_out up to the cruise speed, run backwards.
            let (u, v, a) =
                Self::ramp(self.v_out, self.speed, self.ramp_out_s, self.duration_s - t);
            (self.dist - u, v, -a)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    #[test]
    fn level_vehicle_at_rest_feels_one_g_up() {
        let f = specific_force_body([0.0, 0.0, 1.2], Vector3::zeros());
        assert!((f - Vector3::new(0.0, 0.0, -G)).norm() < 1e-12);
        // Nose up 90°: the body x axis points up, along the reaction to gravity.
        let f = specific_force_body([0.0, FRAC_PI_2, 0.0], Vector3::zeros());
        assert!((f - Vector3::new(G, 0.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn body_rates_of_a_pure_yaw_turn_at_bank() {
        let w = body_rates([deg(30.0), 0.0, 0.0], [0.0, 0.0, 1.0]);
        assert!((w - Vector3::new(0.0, 0.5, 3f64.sqrt() / 2.0)).norm() < 1e-12);
    }

    #[test]
    fn tilt_compensation_recovers_heading_at_known_attitudes() {
        let b_ned = Vector3::new(200.0, 0.0, 430.0);
        for &(roll, pitch, yaw) in &[
            (0.0, 0.0, 0.0),
            (deg(20.0), deg(-10.0), deg(135.0)),
            (deg(-35.0), deg(15.0), deg(-100.0)),
            (deg(5.0), deg(40.0), deg(179.0)),
        ] {
            let e = [roll, pitch, yaw];
            let m = body_to_ned(e).transpose() * b_ned;
            let h = tilt_compensated_heading(m, roll, pitch);
            assert!(
                crate::estimator::angle::diff(h, yaw).abs() < 1e-9,
                "{e:?} gives {h}"
            );
        }
    }

    #[test]
    fn geodetic_offsets_are_metres() {
        let g = Geodetic::new(48.1, 11.6, 520.0);
        let (lat, lon, alt) = g.lla_of(Vector3::new(1000.0, 1000.0, -10.0));
        // 1 km north ≈ 0.008993°, 1 km east at 48.1° ≈ 0.013446°.
        assert!((lat - 48.1 - 0.008_993).abs() < 2e-5, "{lat}");
        assert!((lon - 11.6 - 0.013_446).abs() < 3e-5, "{lon}");
        assert!((alt - 530.0).abs() < 1e-9);
    }

    #[test]
    fn move_profile_is_continuous_and_arrives() {
        let cases = [
            (MoveProfile::new(200.0, 8.0, 3.0), 200.0, 0.0, 0.0),
            (MoveProfile::new(5.0, 8.0, 3.0), 5.0, 0.0, 0.0),
            (MoveProfile::new(24.0, 8.0, 3.0), 24.0, 0.0, 0.0),
            (
                MoveProfile::flying(220.0, 5.0, 8.0, 0.0, 2.5),
                220.0,
                5.0,
                0.0,
            ),
            (
                MoveProfile::flying(220.0, 0.0, 8.0, 5.0, 2.5),
                220.0,
                0.0,
                5.0,
            ),
            (
                MoveProfile::flying(10.0, 5.0, 8.0, 5.0, 2.5),
                10.0,
                5.0,
                5.0,
            ),
            (
                MoveProfile::flying(80.0, 5.0, 5.0, 5.0, 2.5),
                80.0,
                5.0,
                5.0,
            ),
        ];
        for (p, d, v_in, v_out) in cases {
            let (u0, v0, _) = p.eval(0.0);
            assert!(u0.abs() < 1e-12 && (v0 - v_in).abs() < 1e-9);
            let (u_end, v_end, a_end) = p.eval(p.duration_s());
            assert!(
                (u_end - d).abs() < 1e-9 && (v_end - v_out).abs() < 1e-9 && a_end.abs() < 1e-9,
                "{p:?}"
            );
            let dt = 1e-3;
            let mut prev = p.eval(0.0);
            let mut t = dt;
            while t <= p.duration_s() {
                let cur = p.eval(t);
                // Speed is the derivative of distance, acceleration of speed.
                assert!(((cur.0 - prev.0) / dt - 0.5 * (cur.1 + prev.1)).abs() < 1e-3);
                assert!(((cur.1 - prev.1) / dt - 0.5 * (cur.2 + prev.2)).abs() < 1e-2);
                prev = cur;
                t += dt;
            }
        }
    }
}
