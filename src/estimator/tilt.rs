//! Roll and pitch from the IMU alone, for tilt compensation that holds
//! without GPS.
//!
//! The autopilot's roll and pitch are GPS-aided: without a velocity source
//! EKF3 lets them drift by degrees (3–4.4° measured), and at a steep
//! inclination every degree of tilt error is up to `|tan I|` degrees of
//! heading error. Gravity alone does better whenever the vehicle is not
//! accelerating, and the gyro carries the attitude in between.
//!
//! The filter is a four-state EKF on `[roll, pitch, bias_p, bias_q]`: the
//! Euler angles are propagated with the body rates less the roll- and
//! pitch-axis biases, and corrected with the direction of the specific force.
//! Whatever acceleration is not gravity makes that direction wrong. Where it
//! can be explained it is removed (a ground vehicle moving at `v` along its
//! nose with body rates `q`, `r` feels `ω × v = (0, r·v, −q·v)`, and `v̇`
//! along the nose). What is left is bounded by how far `|f|` departs from
//! `g` and, without a speed, by the rates times an assumed speed; that bound
//! sets the measurement noise. Such an error stays the same for as long as a
//! manoeuvre lasts, so the noise is also scaled for the correlation time:
//! a second of a turn is worth one measurement, not fifty. While it is
//! large, the biases are not learned from gravity (they would learn the
//! turn).

use crate::estimator::angle;

/// Standard gravity, m/s²: also the scale of RAW_IMU's accelerometer (mG × 9.80665e-3).
pub const GRAVITY_M_S2: f64 = 9.80665;

/// How wrong the autopilot's roll and pitch are with GPS (0.15° measured on
/// ArduPilot Rover, doubled for other vehicles and tunings).
pub const AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD: f64 = 0.3 * std::f64::consts::PI / 180.0;
/// How wrong they get without a velocity source (4.4° measured on the rover,
/// 3.1° on the copter).
pub const AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD: f64 = 4.4 * std::f64::consts::PI / 180.0;

/// Inclinations are clamped to this for the heading's sensitivity: closer to
/// a magnetic pole the horizontal field vanishes and no heading is meaningful.
const MAX_INCLINATION_RAD: f64 = 89.0 * std::f64::consts::PI / 180.0;
/// `cos(pitch)` is floored here in the Euler kinematics (pitch ±84°).
const MIN_COS_PITCH: f64 = 0.1;
const MIN_ANGLE_VARIANCE_RAD2: f64 = 1e-10;
/// A roll/pitch bias learned from gravity is never known better than
/// 0.02°/s: gravity is never quite gravity, and the yaw axis leaks in
/// through `r·tan θ`.
const MIN_BIAS_VARIANCE: f64 = 1.2e-7;
/// Angle variances are capped here: beyond it the attitude is simply unknown.
const MAX_ANGLE_VARIANCE_RAD2: f64 = 1.0;
/// Beyond any gyro's range (2000°/s is 35 rad/s): a corrupt sample.
const MAX_RATE_RAD_S: f64 = 50.0;
/// Beyond any accelerometer's range (32 g).
const MAX_SPECIFIC_FORCE_M_S2: f64 = 320.0;

/// Roll and pitch with the variance of each (the larger of the two axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tilt {
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// Per-axis variance: the larger of roll's and pitch's, rad².
    pub variance_rad2: f64,
}

/// The vehicle's speed along its nose, for removing the centripetal and the
/// along-track acceleration from the specific force. Only for vehicles that
/// move where they point (cars, boats, fixed wings in coordinated flight).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentripetalAid {
    pub speed_m_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltConfig {
    /// Angle random walk of each gyro axis, rad/√s: the rate noise density
    /// plus what integrating 25–50 Hz samples of a turning vehicle adds.
    pub gyro_arw_rad_sqrt_s: f64,
    /// Random walk of the roll- and pitch-axis biases, rad/s/√s.
    pub gyro_bias_walk_rad_s_sqrt_s: f64,
    /// Prior σ of those biases, rad/s.
    pub initial_bias_sigma_rad_s: f64,
    /// White noise of each accelerometer axis per sample, m/s².
    pub accel_noise_m_s2: f64,
    /// Without an aid, the unexplained acceleration is bounded by the pitch
    /// and yaw rates times this speed.
    pub unaided_speed_m_s: f64,
    /// Relative error of the aid's speed.
    pub aid_speed_rel_sigma: f64,
    /// How long an unexplained acceleration keeps its value, s.
    pub accel_correlation_s: f64,
    /// Above this σ of the unexplained acceleration (as an angle), the
    /// biases are held.
    pub bias_learning_max_dyn_rad: f64,
    /// Gravity is not used while the unexplained acceleration's σ is more
    /// than this many times the tilt's own σ: it would add little, and its
    /// error persists through a turn however long, so fusing it a second at
    /// a time would walk the tilt towards it (a 60 s turn is 60 "independent"
    /// seconds of the same error).
    pub max_dyn_to_tilt_sigma: f64,
    /// χ² gate (2 degrees of freedom) on the gravity innovation.
    pub gate_chi2: f64,
    /// A longer step is a gap: the gyro does not bridge it.
    pub max_dt_s: f64,
    /// After gravity has been rejected this long while the vehicle looks
    /// still, the filter restarts from gravity.
    pub reinit_after_rejected_s: f64,
    /// Without a quiet sample for this long, the filter starts from the
    /// accelerometer as it is, with a wide variance.
    pub max_wait_for_quiet_s: f64,
}

impl Default for TiltConfig {
    fn default() -> Self {
        Self {
            gyro_arw_rad_sqrt_s: 2e-3,
            gyro_bias_walk_rad_s_sqrt_s: 2e-5,
            initial_bias_sigma_rad_s: 1.0_f64.to_radians(),
            accel_noise_m_s2: 0.1,
            unaided_speed_m_s: 5.0,
            aid_speed_rel_sigma: 0.03,
            accel_correlation_s: 1.0,
            bias_learning_max_dyn_rad: 1.0_f64.to_radians(),
            max_dyn_to_tilt_sigma: 5.0,
            // 99.9 % for two degrees of freedom.
            gate_chi2: 13.8,
            max_dt_s: 0.5,
            reinit_after_rejected_s: 10.0,
            max_wait_for_quiet_s: 2.0,
        }
    }
}

/// What one `update` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TiltStep {
    /// A non-finite input or `dt <= 0`: nothing changed.
    Invalid,
    /// Waiting for a quiet sample to start from.
    Waiting,
    /// Started (or restarted) from gravity.
    Initialised,
    /// Gyro propagation and a gravity correction.
    Fused,
    /// Gyro propagation; gravity was rejected by the gate.
    Rejected,
    /// Gyro propagation only: the specific force is far from 1 g (free fall,
    /// an impact), or its unexplained acceleration too large to help.
    Propagated,
    /// A step longer than `max_dt_s`: not bridged by the gyro, variance widened.
    Gap,
}

/// Counts of what the filter did, for the status report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TiltCounters {
    pub fused: u64,
    pub rejected: u64,
    pub invalid: u64,
    pub gaps: u64,
    pub reinitialised: u64,
    /// Gravity left out for its unexplained acceleration.
    pub coasted: u64,
}

#[derive(Debug, Clone)]
struct State {
    /// `[roll, pitch, bias_p, bias_q]`, rad and rad/s.
    x: [f64; 4],
    p: [[f64; 4]; 4],
}

/// Estimates roll and pitch from body rates and specific force.
#[derive(Debug, Clone)]
pub struct TiltFilter {
    config: TiltConfig,
    state: Option<State>,
    last_gyro: Option<[f64; 3]>,
    waiting_s: f64,
    rejected_for_s: f64,
    /// The last two speeds of the aid that differ in time by enough to
    /// difference: `(time, speed)` and the along-track acceleration from them.
    speed_anchor: Option<(f64, f64)>,
    along_accel_m_s2: f64,
    /// How much that acceleration changed over the last difference: the
    /// difference is half a window late, so it may be off by about this.
    along_accel_change_m_s2: f64,
    /// |f| smoothed over a few samples, m/s²: the accelerometer noise
    /// averaged down, so that a horizontal acceleration (which moves |f|
    /// only by a²/2g) shows.
    force_norm_m_s2: Option<f64>,
    /// |f| at rest as this accelerometer reads it (its scale error
    /// included), learned slowly while the vehicle is still.
    rest_norm_m_s2: f64,
    /// Time since the filter started, s (only to difference the aid's speed).
    clock_s: f64,
    counters: TiltCounters,
}

impl Default for TiltFilter {
    fn default() -> Self {
        Self::new(TiltConfig::default())
    }
}

impl TiltFilter {
    pub fn new(config: TiltConfig) -> Self {
        Self {
            config,
            state: None,
            last_gyro: None,
            waiting_s: 0.0,
            rejected_for_s: 0.0,
            speed_anchor: None,
            along_accel_m_s2: 0.0,
            along_accel_change_m_s2: 0.0,
            force_norm_m_s2: None,
            rest_norm_m_s2: GRAVITY_M_S2,
            clock_s: 0.0,
            counters: TiltCounters::default(),
        }
    }

    /// Forgets the attitude and the learned biases.
    pub fn reset(&mut self) {
        *self = Self::new(self.config);
    }

    pub fn counters(&self) -> TiltCounters {
        self.counters
    }

    /// The current roll and pitch, `None` until started.
    pub fn attitude(&self) -> Option<Tilt> {
        let s = self.state.as_ref()?;
        Some(Tilt {
            roll_rad: s.x[0],
            pitch_rad: s.x[1],
            variance_rad2: s.p[0][0].max(s.p[1][1]),
        })
    }

    /// The learned roll- and pitch-axis gyro biases, rad/s.
    pub fn bias_rad_s(&self) -> Option<[f64; 2]> {
        self.state.as_ref().map(|s| [s.x[2], s.x[3]])
    }

    /// One IMU sample: `dt_s` since the previous one, body rates (FRD, rad/s),
    /// specific force (FRD, m/s²; at rest level it is `(0, 0, −g)`), and the
    /// speed along the nose where the vehicle moves where it points.
    pub fn update(
        &mut self,
        dt_s: f64,
        gyro_rad_s: [f64; 3],
        specific_force_m_s2: [f64; 3],
        aid: Option<CentripetalAid>,
    ) -> TiltStep {
        let within = |v: &[f64; 3], max: f64| v.iter().all(|c| c.abs() <= max);
        if !(dt_s.is_finite()
            && dt_s > 0.0
            && within(&gyro_rad_s, MAX_RATE_RAD_S)
            && within(&specific_force_m_s2, MAX_SPECIFIC_FORCE_M_S2))
        {
            self.counters.invalid += 1;
            return TiltStep::Invalid;
        }
        // A speed that is not finite is no aid; a reversing vehicle has a negative one.
        let speed = aid
            .map(|a| a.speed_m_s)
            .filter(|v| v.is_finite() && v.abs() < 200.0);
        self.clock_s += dt_s.min(self.config.max_dt_s * 10.0);
        self.track_along_accel(speed);

        let previous_gyro = self.last_gyro.replace(gyro_rad_s);
        let Some(mut state) = self.state.take() else {
            return self.try_start(dt_s, gyro_rad_s, specific_force_m_s2, speed);
        };

        let step = if dt_s > self.config.max_dt_s {
            self.widen_for_gap(&mut state, dt_s);
            self.counters.gaps += 1;
            TiltStep::Gap
        } else {
            // Trapezoid over the step: the rates are samples, not averages.
            let mean_rate = match previous_gyro {
                Some(g0) => [0, 1, 2].map(|i| 0.5 * (g0[i] + gyro_rad_s[i])),
                None => gyro_rad_s,
            };
            self.predict(&mut state, dt_s, mean_rate);
            TiltStep::Propagated
        };

        let corrected = [
            gyro_rad_s[0] - state.x[2],
            gyro_rad_s[1] - state.x[3],
            gyro_rad_s[2],
        ];
        let outcome = match self.gravity(dt_s, specific_force_m_s2, corrected, speed) {
            None => step,
            Some(g) => match self.correct(&mut state, dt_s, g, step) {
                TiltStep::Fused | TiltStep::Rejected if step == TiltStep::Gap => TiltStep::Gap,
                other => other,
            },
        };
        // Inputs are bounded, so this is only a guard: never hand out a non-finite attitude.
        if state.x.iter().all(|v| v.is_finite()) {
            self.state = Some(state);
        } else {
            self.counters.invalid += 1;
        }
        outcome
    }

    fn try_start(
        &mut self,
        dt_s: f64,
        gyro_rad_s: [f64; 3],
        specific_force_m_s2: [f64; 3],
        speed: Option<f64>,
    ) -> TiltStep {
        let Some(g) = self.gravity(dt_s, specific_force_m_s2, gyro_rad_s, speed) else {
            self.waiting_s += dt_s;
            return TiltStep::Waiting;
        };
        let rate = norm(gyro_rad_s);
        let quiet = g.dyn_sigma_rad < 1.0_f64.to_radians() && rate < 0.1;
        if !quiet && self.waiting_s < self.config.max_wait_for_quiet_s {
            self.waiting_s += dt_s;
            return TiltStep::Waiting;
        }
        let sigma0 = if quiet {
            2.0_f64.to_radians()
        } else {
            10.0_f64.to_radians()
        };
        self.state = Some(self.started(g, sigma0));
        self.waiting_s = 0.0;
        self.rejected_for_s = 0.0;
        TiltStep::Initialised
    }

    fn started(&self, g: Gravity, sigma0_rad: f64) -> State {
        let a0 = sigma0_rad * sigma0_rad + g.dyn_sigma_rad * g.dyn_sigma_rad;
        let b0 = self.config.initial_bias_sigma_rad_s.powi(2);
        let mut p = [[0.0; 4]; 4];
        p[0][0] = a0;
        p[1][1] = a0;
        p[2][2] = b0;
        p[3][3] = b0;
        State {
            x: [g.roll_rad, g.pitch_rad, 0.0, 0.0],
            p,
        }
    }

    fn track_along_accel(&mut self, speed: Option<f64>) {
        // Speeds arrive slower than the IMU and repeat: difference them over
        // at least 0.2 s, and forget the slope without an aid.
        let Some(v) = speed else {
            self.speed_anchor = None;
            self.along_accel_m_s2 = 0.0;
            self.along_accel_change_m_s2 = 0.0;
            return;
        };
        match self.speed_anchor {
            Some((t0, v0)) if self.clock_s - t0 >= 0.2 => {
                let dt = self.clock_s - t0;
                let a = if dt < 2.0 { (v - v0) / dt } else { 0.0 };
                self.along_accel_change_m_s2 = (a - self.along_accel_m_s2).abs();
                self.along_accel_m_s2 = a;
                self.speed_anchor = Some((self.clock_s, v));
            }
            Some(_) => {}
            None => self.speed_anchor = Some((self.clock_s, v)),
        }
    }

    /// Smooths |f| (less what the aid explains) and learns its rest value.
    fn track_force_norm(&mut self, dt: f64, n: f64, gyro: [f64; 3]) -> f64 {
        let smoothed = match self.force_norm_m_s2 {
            Some(m) if dt < self.config.max_dt_s => m + (dt / 0.3).min(1.0) * (n - m),
            _ => n,
        };
        self.force_norm_m_s2 = Some(smoothed);
        // Within 3 % of g and hardly rotating: still, or cruising straight.
        let quiet = (smoothed / GRAVITY_M_S2 - 1.0).abs() < 0.03 && norm(gyro) < 0.05;
        if quiet {
            self.rest_norm_m_s2 += (dt / 60.0).min(1.0) * (smoothed - self.rest_norm_m_s2);
        }
        smoothed
    }

    /// Euler kinematics (ZYX): `φ̇ = p + (q sinφ + r cosφ) tanθ`, `θ̇ = q cosφ − r sinφ`.
    fn predict(&self, s: &mut State, dt: f64, rate: [f64; 3]) {
        let c = &self.config;
        let (phi, theta) = (s.x[0], s.x[1]);
        let (p, q, r) = (rate[0] - s.x[2], rate[1] - s.x[3], rate[2]);
        let (sf, cf) = phi.sin_cos();
        let ct = theta.cos().max(MIN_COS_PITCH);
        let tt = theta.sin() / ct;
        let phi_dot = p + (q * sf + r * cf) * tt;
        let theta_dot = q * cf - r * sf;
        // F = I + A·dt, A = ∂[φ̇, θ̇, 0, 0]/∂x.
        let mut f = identity::<4>();
        f[0][0] += (q * cf - r * sf) * tt * dt;
        f[0][1] += (q * sf + r * cf) / (ct * ct) * dt;
        f[0][2] -= dt;
        f[0][3] -= sf * tt * dt;
        f[1][0] -= (q * sf + r * cf) * dt;
        f[1][3] -= cf * dt;
        let mut pn = mul_abt(&mul(&f, &s.p), &f);
        let qa = c.gyro_arw_rad_sqrt_s.powi(2) * dt;
        let qb = c.gyro_bias_walk_rad_s_sqrt_s.powi(2) * dt;
        pn[0][0] += qa;
        pn[1][1] += qa;
        pn[2][2] += qb;
        pn[3][3] += qb;
        s.p = pn;
        s.x[0] = angle::wrap_pi(phi + phi_dot * dt);
        s.x[1] = (theta + theta_dot * dt).clamp(-1.5, 1.5);
        tidy(&mut s.p);
    }

    fn widen_for_gap(&self, s: &mut State, dt: f64) {
        // Unknown motion in between: half a radian a second, up to unknown.
        let widen = (0.5 * dt).powi(2);
        for i in 0..2 {
            s.p[i][i] = (s.p[i][i] + widen).min(MAX_ANGLE_VARIANCE_RAD2);
        }
        let qb = self.config.gyro_bias_walk_rad_s_sqrt_s.powi(2) * dt.min(3600.0);
        s.p[2][2] += qb;
        s.p[3][3] += qb;
        tidy(&mut s.p);
    }

    /// The gravity direction the specific force says, with the σ of what
    /// non-gravitational acceleration is left in it; `None` when the force
    /// is too far from 1 g to say anything.
    fn gravity(
        &mut self,
        dt: f64,
        f: [f64; 3],
        rate: [f64; 3],
        speed: Option<f64>,
    ) -> Option<Gravity> {
        let c = self.config;
        let (q, r) = (rate[1], rate[2]);
        let turn_rate = q.hypot(r);
        let (fg, explained_sigma) = match speed {
            Some(v) => {
                // f = a − g, a = v̇ x̂ + ω × (v x̂) for a body moving along its nose.
                let a = [self.along_accel_m_s2, r * v, -q * v];
                let fg = [f[0] - a[0], f[1] - a[1], f[2] - a[2]];
                let residual = c.aid_speed_rel_sigma * v.abs() * turn_rate
                    + 0.1 * self.along_accel_m_s2.abs()
                    + self.along_accel_change_m_s2;
                (fg, residual)
            }
            None => (f, c.unaided_speed_m_s * turn_rate),
        };
        let n = norm(fg);
        let smoothed = self.track_force_norm(dt, n, rate);
        if !(n > 0.3 * GRAVITY_M_S2 && n < 3.0 * GRAVITY_M_S2) {
            return None;
        }
        // |f| off its rest value is acceleration that is not gravity: along
        // gravity it shows one for one, across it (a car speeding up or
        // turning) only as a²/2g, so the smoothed |f| is read back as the
        // horizontal acceleration that would explain it. The threshold is
        // the noise left after smoothing.
        let rest = self.rest_norm_m_s2;
        let excess = smoothed - rest;
        let threshold = 0.5 * c.accel_noise_m_s2;
        let off_g = if excess > threshold {
            (smoothed * smoothed - (rest + threshold).powi(2))
                .max(0.0)
                .sqrt()
        } else {
            (-excess - threshold).max(0.0)
        };
        let dyn_sigma_rad = (off_g + explained_sigma) / GRAVITY_M_S2;
        Some(Gravity {
            roll_rad: (-fg[1]).atan2(-fg[2]),
            pitch_rad: fg[0].atan2(fg[1].hypot(fg[2])),
            base_sigma_rad: c.accel_noise_m_s2 / GRAVITY_M_S2,
            dyn_sigma_rad,
        })
    }

    fn correct(&mut self, s: &mut State, dt: f64, g: Gravity, step: TiltStep) -> TiltStep {
        let c = self.config;
        let tilt_sigma = s.p[0][0].max(s.p[1][1]).sqrt();
        if g.dyn_sigma_rad > c.max_dyn_to_tilt_sigma * tilt_sigma {
            self.counters.coasted += 1;
            return step;
        }
        let nu = [angle::diff(g.roll_rad, s.x[0]), g.pitch_rad - s.x[1]];
        let base = g.base_sigma_rad.powi(2);
        let dynv = g.dyn_sigma_rad.powi(2);
        // Gate on how far off gravity may be right now.
        let gate_s = [
            [s.p[0][0] + base + dynv, s.p[0][1]],
            [s.p[1][0], s.p[1][1] + base + dynv],
        ];
        let Some(gate_inv) = inv2(gate_s) else {
            return step;
        };
        let d2 = quad2(&gate_inv, nu);
        if !(d2 <= c.gate_chi2) {
            self.counters.rejected += 1;
            self.rejected_for_s += dt;
            let still = g.dyn_sigma_rad < 0.5_f64.to_radians();
            if still && self.rejected_for_s > c.reinit_after_rejected_s {
                self.counters.reinitialised += 1;
                self.rejected_for_s = 0.0;
                let biases = [s.x[2], s.x[3]];
                *s = self.started(g, 2.0_f64.to_radians());
                s.x[2] = biases[0];
                s.x[3] = biases[1];
                return TiltStep::Initialised;
            }
            return TiltStep::Rejected;
        }
        self.rejected_for_s = 0.0;
        // Weigh by information: a correlated error counts once per correlation time.
        let r = base + dynv * (c.accel_correlation_s / dt).max(1.0);
        let sm = [[s.p[0][0] + r, s.p[0][1]], [s.p[1][0], s.p[1][1] + r]];
        let Some(si) = inv2(sm) else {
            return step;
        };
        // K = P Hᵀ S⁻¹ with H = [I₂ 0].
        let mut k = [[0.0; 2]; 4];
        for (i, row) in k.iter_mut().enumerate() {
            for j in 0..2 {
                row[j] = s.p[i][0] * si[0][j] + s.p[i][1] * si[1][j];
            }
        }
        if g.dyn_sigma_rad > c.bias_learning_max_dyn_rad {
            k[2] = [0.0; 2];
            k[3] = [0.0; 2];
        }
        for (i, row) in k.iter().enumerate() {
            s.x[i] += row[0] * nu[0] + row[1] * nu[1];
        }
        s.x[0] = angle::wrap_pi(s.x[0]);
        s.x[1] = s.x[1].clamp(-1.5, 1.5);
        // Joseph form, valid for the held (suboptimal) gain too:
        // P = (I − K H) P (I − K H)ᵀ + K R Kᵀ.
        let mut ikh = identity::<4>();
        for i in 0..4 {
            ikh[i][0] -= k[i][0];
            ikh[i][1] -= k[i][1];
        }
        let mut pn = mul_abt(&mul(&ikh, &s.p), &ikh);
        for i in 0..4 {
            for j in 0..4 {
                pn[i][j] += r * (k[i][0] * k[j][0] + k[i][1] * k[j][1]);
            }
        }
        s.p = pn;
        tidy(&mut s.p);
        self.counters.fused += 1;
        TiltStep::Fused
    }
}

#[derive(Debug, Clone, Copy)]
struct Gravity {
    roll_rad: f64,
    pitch_rad: f64,
    /// White accelerometer noise as an angle.
    base_sigma_rad: f64,
    /// Unexplained acceleration as an angle: correlated over a manoeuvre.
    dyn_sigma_rad: f64,
}

/// The first-order heading error of a tilt-compensated magnetometer when
/// the roll and pitch used are off by `d_roll_rad` and `d_pitch_rad`.
///
/// Levelling with `φ + dφ`, `θ + dθ` rotates the levelled field by
/// `w = dφ·(cos θ, 0, −sin θ) + dθ·(0, 1, 0)` (the roll axis seen from the
/// level frame; the roll itself cancels). With the levelled field
/// `(H cos ψ, −H sin ψ, H tan I)` and `ψ = atan2(−Yh, Xh)`,
/// `dψ = (Yh·δXh − Xh·δYh)/H²` with `δm = w × m`, which is
/// `dψ = dφ·(sin θ + cos θ·tan I·cos ψ) − dθ·tan I·sin ψ`,
/// ψ the magnetic heading, I the inclination (negative south of the magnetic equator).
pub fn heading_error_from_tilt(
    d_roll_rad: f64,
    d_pitch_rad: f64,
    pitch_rad: f64,
    magnetic_heading_rad: f64,
    inclination_rad: f64,
) -> f64 {
    let (a, b) = tilt_sensitivity(pitch_rad, magnetic_heading_rad, inclination_rad);
    a * d_roll_rad + b * d_pitch_rad
}

/// σ of the tilt-compensated heading from a tilt σ (the same on both axes,
/// independent): `σψ = σt·√(a² + b²)` with the sensitivities of
/// [`heading_error_from_tilt`]. Roll does not enter to first order.
/// Infinite for an input that is not finite or a negative σ.
pub fn heading_sigma_from_tilt(
    tilt_sigma_rad: f64,
    _roll_rad: f64,
    pitch_rad: f64,
    magnetic_heading_rad: f64,
    inclination_rad: f64,
) -> f64 {
    let ok = tilt_sigma_rad.is_finite()
        && tilt_sigma_rad >= 0.0
        && pitch_rad.is_finite()
        && magnetic_heading_rad.is_finite()
        && inclination_rad.is_finite();
    if !ok {
        return f64::INFINITY;
    }
    let (a, b) = tilt_sensitivity(pitch_rad, magnetic_heading_rad, inclination_rad);
    tilt_sigma_rad * a.hypot(b)
}

fn tilt_sensitivity(pitch_rad: f64, heading_rad: f64, inclination_rad: f64) -> (f64, f64) {
    let tan_i = inclination_rad
        .clamp(-MAX_INCLINATION_RAD, MAX_INCLINATION_RAD)
        .tan();
    let (st, ct) = pitch_rad.sin_cos();
    let (sh, ch) = heading_rad.sin_cos();
    (st + ct * tan_i * ch, -tan_i * sh)
}

/// Whose roll and pitch the heading is levelled with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TiltSource {
    Own,
    Autopilot,
}

/// Why that source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TiltReason {
    /// Ours is not available (not started, or not finite).
    OwnUnavailable,
    /// The autopilot's is not finite (or its σ is not).
    AutopilotUnavailable,
    /// Both available, this one has the smaller σ.
    MoreCertain,
    /// Both available but further apart than 3σ of their combined
    /// uncertainty: the more certain one is used with its σ widened to the gap.
    Disagree { gap_rad: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltChoice {
    pub source: TiltSource,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub sigma_rad: f64,
    pub reason: TiltReason,
}

/// Picks our tilt or the autopilot's (`(roll, pitch)` with its σ, e.g.
/// [`AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD`] or
/// [`AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD`]), whichever is more certain;
/// `None` when neither is usable.
pub fn choose(
    own: Option<Tilt>,
    autopilot: (f64, f64),
    autopilot_sigma_rad: f64,
) -> Option<TiltChoice> {
    let own = own.filter(|t| {
        t.roll_rad.is_finite()
            && t.pitch_rad.is_finite()
            && t.variance_rad2.is_finite()
            && t.variance_rad2 >= 0.0
    });
    let (ap_roll, ap_pitch) = autopilot;
    let ap_ok = ap_roll.is_finite()
        && ap_pitch.is_finite()
        && autopilot_sigma_rad.is_finite()
        && autopilot_sigma_rad >= 0.0;
    let ap = |reason| TiltChoice {
        source: TiltSource::Autopilot,
        roll_rad: ap_roll,
        pitch_rad: ap_pitch,
        sigma_rad: autopilot_sigma_rad,
        reason,
    };
    let mine = |t: Tilt, reason| TiltChoice {
        source: TiltSource::Own,
        roll_rad: t.roll_rad,
        pitch_rad: t.pitch_rad,
        sigma_rad: t.variance_rad2.sqrt(),
        reason,
    };
    match (own, ap_ok) {
        (None, false) => None,
        (None, true) => Some(ap(TiltReason::OwnUnavailable)),
        (Some(t), false) => Some(mine(t, TiltReason::AutopilotUnavailable)),
        (Some(t), true) => {
            let own_sigma = t.variance_rad2.sqrt();
            let gap = angle::diff(t.roll_rad, ap_roll)
                .abs()
                .max((t.pitch_rad - ap_pitch).abs());
            let combined = own_sigma.hypot(autopilot_sigma_rad);
            let mut best = if own_sigma <= autopilot_sigma_rad {
                mine(t, TiltReason::MoreCertain)
            } else {
                ap(TiltReason::MoreCertain)
            };
            if gap > 3.0 * combined {
                best.reason = TiltReason::Disagree { gap_rad: gap };
                best.sigma_rad = best.sigma_rad.max(gap);
            }
            Some(best)
        }
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn identity<const N: usize>() -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

fn mul<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            m[i][j] = (0..N).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// `A Bᵀ`.
fn mul_abt<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut m = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            m[i][j] = (0..N).map(|k| a[i][k] * b[j][k]).sum();
        }
    }
    m
}

/// Symmetric, variances floored and capped, and reset to wide if anything went non-finite.
fn tidy(p: &mut [[f64; 4]; 4]) {
    for i in 0..4 {
        for j in (i + 1)..4 {
            let m = 0.5 * (p[i][j] + p[j][i]);
            p[i][j] = m;
            p[j][i] = m;
        }
    }
    for i in 0..2 {
        p[i][i] = p[i][i].clamp(MIN_ANGLE_VARIANCE_RAD2, MAX_ANGLE_VARIANCE_RAD2);
    }
    for i in 2..4 {
        p[i][i] = p[i][i].max(MIN_BIAS_VARIANCE);
    }
    if p.iter().flatten().any(|v| !v.is_finite()) {
        *p = [[0.0; 4]; 4];
        p[0][0] = MAX_ANGLE_VARIANCE_RAD2;
        p[1][1] = MAX_ANGLE_VARIANCE_RAD2;
        p[2][2] = 1e-4;
        p[3][3] = 1e-4;
    }
}

fn inv2(m: [[f64; 2]; 2]) -> Option<[[f64; 2]; 2]> {
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    if !(det.is_finite() && det > 0.0) {
        return None;
    }
    Some([
        [m[1][1] / det, -m[0][1] / det],
        [-m[1][0] / det, m[0][0] / det],
    ])
}

fn quad2(m: &[[f64; 2]; 2], v: [f64; 2]) -> f64 {
    v[0] * (m[0][0] * v[0] + m[0][1] * v[1]) + v[1] * (m[1][0] * v[0] + m[1][1] * v[1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::heading::{magnetic_heading, ned_to_body};

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    /// Specific force at rest at this attitude.
    fn at_rest(roll: f64, pitch: f64) -> [f64; 3] {
        ned_to_body([0.0, 0.0, -GRAVITY_M_S2], roll, pitch, 0.0)
    }

    #[test]
    fn given_a_still_tilted_vehicle_when_updated_then_it_reads_its_tilt() {
        let mut f = TiltFilter::default();
        for _ in 0..500 {
            f.update(0.02, [0.0; 3], at_rest(deg(10.0), deg(-5.0)), None);
        }
        let t = f.attitude().unwrap();
        assert!(
            (t.roll_rad - deg(10.0)).abs() < 1e-3,
            "{}",
            t.roll_rad.to_degrees()
        );
        assert!((t.pitch_rad - deg(-5.0)).abs() < 1e-3);
        assert!(t.variance_rad2 < deg(0.5).powi(2));
    }

    #[test]
    fn given_a_constant_roll_gyro_bias_when_still_then_the_bias_is_learned() {
        let mut f = TiltFilter::default();
        let bias = deg(0.5);
        for _ in 0..(300 * 50) {
            f.update(0.02, [bias, -bias, 0.0], at_rest(0.0, 0.0), None);
        }
        let b = f.bias_rad_s().unwrap();
        assert!((b[0] - bias).abs() < deg(0.02), "{}", b[0].to_degrees());
        assert!((b[1] + bias).abs() < deg(0.02), "{}", b[1].to_degrees());
        assert!(f.attitude().unwrap().roll_rad.abs() < deg(0.1));
    }

    #[test]
    fn given_a_sustained_forward_acceleration_when_unaided_then_gravity_is_left_out() {
        let mut f = TiltFilter::default();
        for _ in 0..(60 * 50) {
            f.update(0.02, [0.0; 3], at_rest(0.0, 0.0), None);
        }
        // 2 m/s² forward with no rotation: gravity would say 11.5° nose up.
        let mut force = at_rest(0.0, 0.0);
        force[0] += 2.0;
        for _ in 0..(5 * 50) {
            f.update(0.02, [0.0; 3], force, None);
        }
        assert!(f.attitude().unwrap().pitch_rad.abs() < deg(1.0));
        let c = f.counters();
        assert!(c.rejected + c.coasted >= 240, "{c:?}");
    }

    #[test]
    fn given_bad_inputs_when_updated_then_nothing_changes_and_they_are_counted() {
        let mut f = TiltFilter::default();
        for _ in 0..100 {
            f.update(0.02, [0.0; 3], at_rest(deg(3.0), 0.0), None);
        }
        let before = f.attitude().unwrap();
        let nan = f64::NAN;
        let inf = f64::INFINITY;
        assert_eq!(
            f.update(0.0, [0.0; 3], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(
            f.update(-1.0, [0.0; 3], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(
            f.update(nan, [0.0; 3], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(
            f.update(0.02, [nan, 0.0, 0.0], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(
            f.update(0.02, [0.0; 3], [0.0, inf, 0.0], None),
            TiltStep::Invalid
        );
        assert_eq!(f.attitude().unwrap(), before);
        assert_eq!(f.counters().invalid, 5);
        // A non-finite speed is no aid, free fall is no gravity, a huge dt is a gap.
        let s = f.update(
            0.02,
            [0.0; 3],
            at_rest(deg(3.0), 0.0),
            Some(CentripetalAid { speed_m_s: nan }),
        );
        assert_eq!(s, TiltStep::Fused);
        assert_eq!(
            f.update(0.02, [0.0; 3], [0.0; 3], None),
            TiltStep::Propagated
        );
        assert_eq!(
            f.update(1e300, [10.0; 3], at_rest(deg(3.0), 0.0), None),
            TiltStep::Gap
        );
        assert_eq!(
            f.update(0.02, [1e3; 3], at_rest(deg(3.0), 0.0), None),
            TiltStep::Invalid
        );
        let t = f.attitude().unwrap();
        assert!(t.roll_rad.is_finite() && t.variance_rad2.is_finite() && t.variance_rad2 > 0.0);
        f.reset();
        assert!(f.attitude().is_none());
    }

    /// The first-order formula against levelling a field with perturbed angles.
    #[test]
    fn given_a_small_tilt_error_when_levelling_then_the_heading_moves_as_derived() {
        let incl = deg(-66.0);
        let h = 240.0;
        let field_ned = [h, 0.0, h * incl.tan()];
        let e = deg(0.01);
        let mut worst = 0.0f64;
        for &(roll, pitch) in &[(0.0, 0.0), (deg(15.0), deg(-10.0)), (deg(-30.0), deg(25.0))] {
            for k in 0..24 {
                let yaw = deg(f64::from(k) * 15.0 - 172.0);
                let b = ned_to_body(field_ned, roll, pitch, yaw);
                for &(dr, dp) in &[(e, 0.0), (0.0, e), (e, -e)] {
                    let got = angle::diff(magnetic_heading(b, roll + dr, pitch + dp), yaw);
                    let want = heading_error_from_tilt(dr, dp, pitch, yaw, incl);
                    worst = worst.max((got - want).abs() / e);
                }
            }
        }
        // Second-order terms only: about a thousandth of the error itself at 0.01°.
        assert!(worst < 2e-3, "worst relative mismatch {worst}");
        // Level at −66°: a tilt σ becomes |tan I| = 2.25× as much heading σ at most.
        let s = heading_sigma_from_tilt(1.0, 0.0, 0.0, deg(30.0), incl);
        assert!((s - incl.tan().abs()).abs() < 1e-12, "{s}");
        assert!(heading_sigma_from_tilt(f64::NAN, 0.0, 0.0, 0.0, incl).is_infinite());
        assert!(heading_sigma_from_tilt(1.0, 0.0, 0.0, 0.0, deg(90.0)).is_finite());
    }

    #[test]
    fn given_two_tilts_when_choosing_then_the_more_certain_wins_and_says_why() {
        let own = Tilt {
            roll_rad: deg(2.0),
            pitch_rad: deg(1.0),
            variance_rad2: deg(0.3).powi(2),
        };
        let c = choose(
            Some(own),
            (deg(3.0), deg(1.0)),
            AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD,
        )
        .unwrap();
        assert_eq!(
            (c.source, c.reason),
            (TiltSource::Own, TiltReason::MoreCertain)
        );
        let c = choose(Some(own), (deg(2.1), deg(1.0)), deg(0.15)).unwrap();
        assert_eq!(c.source, TiltSource::Autopilot);
        let c = choose(Some(own), (deg(8.0), deg(1.0)), deg(0.15)).unwrap();
        assert_eq!(c.source, TiltSource::Autopilot);
        assert!(matches!(c.reason, TiltReason::Disagree { .. }));
        assert!((c.sigma_rad - deg(6.0)).abs() < 1e-9);
        let c = choose(None, (0.0, 0.0), deg(4.4)).unwrap();
        assert_eq!(c.reason, TiltReason::OwnUnavailable);
        let c = choose(Some(own), (f64::NAN, 0.0), deg(1.0)).unwrap();
        assert_eq!(c.reason, TiltReason::AutopilotUnavailable);
        assert!(choose(None, (f64::NAN, 0.0), 1.0).is_none());
    }
}
