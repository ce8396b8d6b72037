//! The ground vehicle's ten-state filter
//! `[roll, pitch, bias_p, bias_q, bias_r, speed, bias_ax, bias_ay, lever_arm, bias_az]`:
//! the no-slip and no-lift constraints on the sideways and vertical forces,
//! the speed observations, and the standstill detector.

use super::matrix::*;
use super::{
    SpeedAid, TiltFilter, TiltStep, GRAVITY_M_S2, MAX_ANGLE_VARIANCE_RAD2, MIN_ANGLE_VARIANCE_RAD2,
    MIN_BIAS_VARIANCE, MIN_COS_PITCH,
};
use crate::estimator::angle;

pub(super) const ROLL: usize = 0;
pub(super) const PITCH: usize = 1;
pub(super) const BIAS_P: usize = 2;
pub(super) const BIAS_Q: usize = 3;
pub(super) const BIAS_R: usize = 4;
pub(super) const SPEED: usize = 5;
pub(super) const BIAS_AX: usize = 6;
pub(super) const BIAS_AY: usize = 7;
pub(super) const LEVER_ARM: usize = 8;
pub(super) const BIAS_AZ: usize = 9;
const GROUND_STATES: usize = 10;
const MIN_SPEED_VARIANCE: f64 = 1e-6;
const MAX_SPEED_VARIANCE: f64 = 1e4;
const MIN_ACCEL_BIAS_VARIANCE: f64 = 1e-8;
/// Moving, the wheel constraints rejected this long mean the speed is lost.
const MOVING_REJECTION_PATIENCE_S: f64 = 2.0;
/// A centimetre: the IMU's position is never known better.
const MIN_LEVER_ARM_VARIANCE: f64 = 1e-4;

type GroundVector = [f64; GROUND_STATES];
type GroundMatrix = [[f64; GROUND_STATES]; GROUND_STATES];

#[derive(Debug, Clone)]
pub(super) struct GroundState {
    /// `[roll, pitch, bias_p, bias_q, bias_r, speed, bias_ax, bias_ay, lever_arm, bias_az]`:
    /// rad, rad/s, m/s, m/s², m, m/s².
    pub(super) x: GroundVector,
    pub(super) p: GroundMatrix,
}

/// What the standstill detector has seen.
#[derive(Debug, Clone, Default)]
pub(super) struct Stillness {
    /// Mean square of the bias-corrected rates, smoothed, rad²/s².
    rate_ms: Option<f64>,
    force_mean: Option<[f64; 3]>,
    /// Half the mean square of sample-to-sample accelerometer changes per
    /// axis: the white noise and vibration, not the manoeuvre.
    vibration_ms: Option<[f64; 3]>,
    still_for_s: f64,
    /// The last sample was taken as a standstill.
    pub(super) believed: bool,
}

/// One scalar measurement: `z − h(x)` with Jacobian `h`, noise `r` (the
/// gate's) and `r_weight` (the fusion's, larger for a correlated error).
struct Scalar {
    h: GroundVector,
    nu: f64,
    r_gate: f64,
    r_weight: f64,
}

impl TiltFilter {
    pub(super) fn update_ground(
        &mut self,
        dt_s: f64,
        gyro_rad_s: [f64; 3],
        specific_force_m_s2: [f64; 3],
        aid: SpeedAid,
    ) -> TiltStep {
        let observed = match aid {
            SpeedAid::Known { sigma_m_s, .. } if !(sigma_m_s.is_finite() && sigma_m_s >= 0.0) => {
                None
            }
            // GPS gives a magnitude: the sign is the lateral force's business.
            SpeedAid::Known { sigma_m_s, .. } => {
                aid.usable_speed_m_s().map(|v| (v.abs(), sigma_m_s))
            }
            SpeedAid::Unknown => None,
        };
        let dt_clock = dt_s.min(self.config.max_dt_s * 10.0);
        self.clock_s += dt_clock;
        self.speed_obs_age_s += dt_clock;
        let previous_gyro = self.last_gyro.replace(gyro_rad_s);
        let previous_force = self.last_force.replace(specific_force_m_s2);
        let biases = self
            .ground
            .as_ref()
            .map_or([0.0; 3], |g| [g.x[BIAS_P], g.x[BIAS_Q], g.x[BIAS_R]]);
        let looks_still = self.track_stillness(
            dt_s,
            gyro_rad_s,
            biases,
            specific_force_m_s2,
            previous_force,
            observed.map(|o| o.0),
        );
        let Some(mut s) = self.ground.take() else {
            return self.start_ground(dt_s, gyro_rad_s, specific_force_m_s2, observed, looks_still);
        };

        let step = if dt_s > self.config.max_dt_s {
            self.widen_ground_for_gap(&mut s, dt_s);
            self.counters.gaps += 1;
            TiltStep::Gap
        } else {
            let mean_rate = match previous_gyro {
                Some(g0) => [0, 1, 2].map(|i| 0.5 * (g0[i] + gyro_rad_s[i])),
                None => gyro_rad_s,
            };
            let mean_fx = previous_force.map_or(specific_force_m_s2[0], |f0| {
                0.5 * (f0[0] + specific_force_m_s2[0])
            });
            self.predict_ground(&mut s, dt_s, mean_rate, mean_fx);
            TiltStep::Propagated
        };

        // Backward difference: half a step late, against a yaw acceleration
        // that changes over seconds.
        let yaw_accel = match previous_gyro {
            Some(g0) if dt_s <= self.config.max_dt_s => (gyro_rad_s[2] - g0[2]) / dt_s,
            _ => 0.0,
        };
        let mut outcome = self.fuse_constraints(
            &mut s,
            dt_s,
            gyro_rad_s,
            yaw_accel,
            specific_force_m_s2,
            step,
        );
        if let Some((v, sigma)) = observed {
            self.fuse_observed_speed(&mut s, dt_s, v, sigma, specific_force_m_s2[0]);
        }
        self.stillness.believed = false;
        if looks_still
            && self.fuse_standstill(&mut s, dt_s, gyro_rad_s)
            && outcome == TiltStep::Rejected
        {
            outcome = TiltStep::Fused;
        }
        if outcome == TiltStep::Rejected {
            outcome = self.after_rejection(&mut s, dt_s, specific_force_m_s2, looks_still);
        } else if outcome == TiltStep::Fused {
            self.rejected_for_s = 0.0;
        }
        if s.x.iter().all(|v| v.is_finite()) {
            self.ground = Some(s);
        } else {
            self.counters.invalid += 1;
        }
        outcome
    }

    /// Updates the standstill detector; true when the IMU looks parked.
    fn track_stillness(
        &mut self,
        dt: f64,
        gyro: [f64; 3],
        bias: [f64; 3],
        f: [f64; 3],
        previous_f: Option<[f64; 3]>,
        observed_speed: Option<f64>,
    ) -> bool {
        let c = self.config.ground;
        let st = &mut self.stillness;
        if dt > self.config.max_dt_s {
            *st = Stillness::default();
            return false;
        }
        let ema = |old: Option<f64>, new: f64, tau: f64| match old {
            Some(m) => m + (dt / tau).min(1.0) * (new - m),
            None => new,
        };
        let dev = [0, 1, 2].map(|i| gyro[i] - bias[i]);
        let dev2 = dev.iter().map(|d| d * d).sum::<f64>();
        st.rate_ms = Some(ema(st.rate_ms, dev2, 0.5));
        let fm = st.force_mean.unwrap_or(f);
        let fm = [0, 1, 2].map(|i| ema(Some(fm[i]), f[i], 0.3));
        st.force_mean = Some(fm);
        if let Some(f0) = previous_f {
            let vib = st.vibration_ms;
            st.vibration_ms = Some([0, 1, 2].map(|i| {
                let d2 = 0.5 * (f[i] - f0[i]).powi(2);
                ema(vib.map(|v| v[i]), d2, 1.0)
            }));
        }
        let rate_ok = st
            .rate_ms
            .is_some_and(|m| m.sqrt() < c.still_max_rate_rad_s)
            && dev2.sqrt() < 3.0 * c.still_max_rate_rad_s;
        let force_ok = (norm(fm) - GRAVITY_M_S2).abs() < c.still_max_force_error_m_s2;
        let vibration_ok = st
            .vibration_ms
            .is_some_and(|v| v.iter().all(|m| m.sqrt() < c.still_max_vibration_m_s2));
        let observed_ok = observed_speed.is_none_or(|v| v < c.still_max_observed_speed_m_s);
        if rate_ok && force_ok && vibration_ok && observed_ok {
            st.still_for_s += dt;
        } else {
            st.still_for_s = 0.0;
        }
        st.still_for_s >= c.still_min_s
    }

    fn start_ground(
        &mut self,
        dt: f64,
        gyro: [f64; 3],
        f: [f64; 3],
        observed: Option<(f64, f64)>,
        looks_still: bool,
    ) -> TiltStep {
        let (q, r) = (gyro[1], gyro[2]);
        let v = observed.map_or(0.0, |o| o.0);
        let fg = [f[0], f[1] - r * v, f[2] + q * v];
        let n = norm(fg);
        let near_g = (n / GRAVITY_M_S2 - 1.0).abs() < 0.03;
        let quiet = near_g && norm(gyro) < 0.1;
        if !(quiet && (observed.is_some() || looks_still))
            && self.waiting_s < self.config.max_wait_for_quiet_s
            || !(n > 0.3 * GRAVITY_M_S2 && n < 3.0 * GRAVITY_M_S2)
        {
            self.waiting_s += dt;
            return TiltStep::Waiting;
        }
        let gc = self.config.ground;
        let sigma0 = if quiet {
            2.0_f64.to_radians()
        } else {
            10.0_f64.to_radians()
        };
        let speed_var = match observed {
            Some((v, sigma)) => self.speed_obs_variance(v, sigma, 0.0),
            None if looks_still => gc.zero_speed_sigma_m_s.powi(2).max(0.1),
            None => gc.initial_speed_sigma_m_s.powi(2),
        };
        let b0 = self.config.initial_bias_sigma_rad_s.powi(2);
        let mut p = [[0.0; GROUND_STATES]; GROUND_STATES];
        p[ROLL][ROLL] = sigma0 * sigma0;
        p[PITCH][PITCH] = sigma0 * sigma0;
        for b in [BIAS_P, BIAS_Q, BIAS_R] {
            p[b][b] = b0;
        }
        p[SPEED][SPEED] = speed_var;
        p[BIAS_AX][BIAS_AX] = gc.initial_accel_bias_sigma_m_s2.powi(2);
        p[BIAS_AY][BIAS_AY] = gc.initial_accel_bias_sigma_m_s2.powi(2);
        p[BIAS_AZ][BIAS_AZ] = gc.initial_accel_bias_sigma_m_s2.powi(2);
        p[LEVER_ARM][LEVER_ARM] = gc.lever_arm_sigma_m.powi(2);
        let mut x = [0.0; GROUND_STATES];
        x[ROLL] = (-fg[1]).atan2(-fg[2]);
        x[PITCH] = fg[0].atan2(fg[1].hypot(fg[2]));
        x[SPEED] = v;
        x[LEVER_ARM] = gc.lever_arm_m;
        self.ground = Some(GroundState { x, p });
        self.waiting_s = 0.0;
        self.rejected_for_s = 0.0;
        TiltStep::Initialised
    }

    /// Euler kinematics as for the air, and `v̇ = f_x − b_ax + l·(q² + r²) − g·sinθ`.
    fn predict_ground(&self, s: &mut GroundState, dt: f64, rate: [f64; 3], fx: f64) {
        let c = &self.config;
        let gc = &c.ground;
        let (phi, theta) = (s.x[ROLL], s.x[PITCH]);
        let p = rate[0] - s.x[BIAS_P];
        let q = rate[1] - s.x[BIAS_Q];
        let r = rate[2] - s.x[BIAS_R];
        let (sf, cf) = phi.sin_cos();
        let (st, ct_raw) = theta.sin_cos();
        let ct = ct_raw.max(MIN_COS_PITCH);
        let tt = st / ct;
        let phi_dot = p + (q * sf + r * cf) * tt;
        let theta_dot = q * cf - r * sf;
        let turning2 = q * q + r * r;
        let speed_dot = fx - s.x[BIAS_AX] + s.x[LEVER_ARM] * turning2 - GRAVITY_M_S2 * st;
        // F = I + A·dt.
        let mut f = identity::<GROUND_STATES>();
        f[ROLL][ROLL] += (q * cf - r * sf) * tt * dt;
        f[ROLL][PITCH] += (q * sf + r * cf) / (ct * ct) * dt;
        f[ROLL][BIAS_P] -= dt;
        f[ROLL][BIAS_Q] -= sf * tt * dt;
        f[ROLL][BIAS_R] -= cf * tt * dt;
        f[PITCH][ROLL] -= (q * sf + r * cf) * dt;
        f[PITCH][BIAS_Q] -= cf * dt;
        f[PITCH][BIAS_R] += sf * dt;
        f[SPEED][PITCH] -= GRAVITY_M_S2 * ct_raw * dt;
        f[SPEED][BIAS_AX] -= dt;
        f[SPEED][LEVER_ARM] += turning2 * dt;
        f[SPEED][BIAS_Q] -= 2.0 * s.x[LEVER_ARM] * q * dt;
        f[SPEED][BIAS_R] -= 2.0 * s.x[LEVER_ARM] * r * dt;
        let mut pn = mul_abt(&mul(&f, &s.p), &f);
        let qa = c.gyro_arw_rad_sqrt_s.powi(2) * dt;
        let qb = c.gyro_bias_walk_rad_s_sqrt_s.powi(2) * dt;
        pn[ROLL][ROLL] += qa;
        pn[PITCH][PITCH] += qa;
        for b in [BIAS_P, BIAS_Q, BIAS_R] {
            pn[b][b] += qb;
        }
        // The forward accelerometer's noise, or its vibration if that is larger.
        let fx_var = self
            .stillness
            .vibration_ms
            .map_or(0.0, |v| v[0])
            .max(c.accel_noise_m_s2.powi(2));
        pn[SPEED][SPEED] += fx_var * dt * dt + gc.speed_walk_m_s_sqrt_s.powi(2) * dt;
        pn[BIAS_AX][BIAS_AX] += gc.accel_bias_walk_m_s2_sqrt_s.powi(2) * dt;
        pn[BIAS_AY][BIAS_AY] += gc.accel_bias_walk_m_s2_sqrt_s.powi(2) * dt;
        pn[BIAS_AZ][BIAS_AZ] += gc.accel_bias_walk_m_s2_sqrt_s.powi(2) * dt;
        s.p = pn;
        s.x[ROLL] = angle::wrap_pi(phi + phi_dot * dt);
        s.x[PITCH] = (theta + theta_dot * dt).clamp(-1.5, 1.5);
        s.x[SPEED] = (s.x[SPEED] + speed_dot * dt).clamp(-200.0, 200.0);
        tidy_ground(&mut s.p);
    }

    fn widen_ground_for_gap(&self, s: &mut GroundState, dt: f64) {
        let widen = (0.5 * dt).powi(2);
        for i in [ROLL, PITCH] {
            s.p[i][i] = (s.p[i][i] + widen).min(MAX_ANGLE_VARIANCE_RAD2);
        }
        // Up to 3 m/s² of unknown acceleration over the gap.
        s.p[SPEED][SPEED] += (3.0 * dt).powi(2).min(MAX_SPEED_VARIANCE);
        let qb = self.config.gyro_bias_walk_rad_s_sqrt_s.powi(2) * dt.min(3600.0);
        for b in [BIAS_P, BIAS_Q, BIAS_R] {
            s.p[b][b] += qb;
        }
        tidy_ground(&mut s.p);
    }

    /// The sideways and vertical forces against `r·v + l·ṙ + b_ay − g·sinφ·cosθ`
    /// and `−q·v − g·cosφ·cosθ + b_az`.
    fn fuse_constraints(
        &mut self,
        s: &mut GroundState,
        dt: f64,
        gyro: [f64; 3],
        yaw_accel: f64,
        f: [f64; 3],
        step: TiltStep,
    ) -> TiltStep {
        let c = self.config;
        let gc = c.ground;
        let n = norm(f);
        // Free fall or an impact: no constraint holds.
        if !(n > 0.3 * GRAVITY_M_S2 && n < 3.0 * GRAVITY_M_S2) {
            return step;
        }
        let white = self.stillness.vibration_ms.unwrap_or([0.0; 3]);
        let correlated = (gc.model_correlation_s / dt).max(1.0);
        let mut fused = 0;
        let mut rejected = 0;
        for axis in [1usize, 2] {
            let (phi, theta) = (s.x[ROLL], s.x[PITCH]);
            let (sf, cf) = phi.sin_cos();
            let (st, ct) = theta.sin_cos();
            let q = gyro[1] - s.x[BIAS_Q];
            let r = gyro[2] - s.x[BIAS_R];
            let v = s.x[SPEED];
            let mut h = [0.0; GROUND_STATES];
            let (predicted, model) = if axis == 1 {
                h[ROLL] = -GRAVITY_M_S2 * cf * ct;
                h[PITCH] = GRAVITY_M_S2 * sf * st;
                h[BIAS_R] = -v;
                h[SPEED] = r;
                h[BIAS_AY] = 1.0;
                h[LEVER_ARM] = yaw_accel;
                (
                    r * v - GRAVITY_M_S2 * sf * ct + s.x[BIAS_AY] + s.x[LEVER_ARM] * yaw_accel,
                    gc.lateral_model_sigma_m_s2,
                )
            } else {
                h[ROLL] = GRAVITY_M_S2 * sf * ct;
                h[PITCH] = GRAVITY_M_S2 * cf * st;
                h[BIAS_Q] = v;
                // Not the speed: on a rough road the body pitches on its
                // springs (0.2° at 1–2 Hz is 0.45 m/s² of `q·v` at 11 m/s)
                // while the path does not, and that `q` is in the innovation
                // and in this slope alike. Every update then pulled the speed
                // towards zero (by `q²·v`): 14 m/s lost in a minute without
                // GPS on a straight. The speed has the forward accelerometer,
                // the turns and the speed observations.
                h[BIAS_AZ] = 1.0;
                (
                    -q * v - GRAVITY_M_S2 * cf * ct + s.x[BIAS_AZ],
                    gc.vertical_model_sigma_m_s2,
                )
            };
            let noise = c.accel_noise_m_s2.powi(2).max(white[axis]);
            let m = Scalar {
                h,
                nu: f[axis] - predicted,
                r_gate: noise + model * model,
                r_weight: noise + model * model * correlated,
            };
            match fuse_scalar(s, &m, gc.gate_chi2_1dof) {
                Some(true) => fused += 1,
                Some(false) => rejected += 1,
                None => {}
            }
        }
        if fused > 0 {
            self.counters.fused += 1;
            TiltStep::Fused
        } else if rejected > 0 {
            self.counters.rejected += 1;
            TiltStep::Rejected
        } else {
            step
        }
    }

    /// Observed speeds are floored to the configured accuracy, and widened
    /// by the lag times the current acceleration.
    fn speed_obs_variance(&self, v: f64, sigma: f64, accel: f64) -> f64 {
        let gc = &self.config.ground;
        let floor = sigma
            .max(self.config.aid_speed_rel_sigma * v.abs())
            .max(gc.min_speed_sigma_m_s);
        floor * floor + (accel * gc.speed_lag_s).powi(2)
    }

    /// A new speed observation (a horizontal speed): `z = |v|·cosθ`.
    fn fuse_observed_speed(&mut self, s: &mut GroundState, dt: f64, z: f64, sigma: f64, fx: f64) {
        let repeated = self.last_speed_obs == Some(z) && self.speed_obs_age_s < 1.0;
        if repeated {
            return;
        }
        self.last_speed_obs = Some(z);
        let since = self.speed_obs_age_s;
        self.speed_obs_age_s = 0.0;
        let theta = s.x[PITCH];
        let v = s.x[SPEED];
        let sign = if v < 0.0 { -1.0 } else { 1.0 };
        let accel = fx - s.x[BIAS_AX] - GRAVITY_M_S2 * theta.sin();
        let r = self.speed_obs_variance(z, sigma, accel);
        let mut h = [0.0; GROUND_STATES];
        h[SPEED] = sign * theta.cos();
        h[PITCH] = -v.abs() * theta.sin();
        let m = Scalar {
            h,
            nu: z - v.abs() * theta.cos(),
            r_gate: r,
            r_weight: r,
        };
        match fuse_scalar(s, &m, self.config.ground.gate_chi2_1dof) {
            Some(true) => {
                self.counters.speed_fused += 1;
                self.speed_rejected_for_s = 0.0;
            }
            Some(false) => {
                self.counters.speed_rejected += 1;
                self.speed_rejected_for_s += since.max(dt);
                if self.speed_rejected_for_s > self.config.ground.speed_reset_after_s {
                    // Our speed has lost track: take the observation's.
                    for i in 0..GROUND_STATES {
                        s.p[SPEED][i] = 0.0;
                        s.p[i][SPEED] = 0.0;
                    }
                    s.x[SPEED] = sign * z / theta.cos().max(MIN_COS_PITCH);
                    s.p[SPEED][SPEED] = r;
                    tidy_ground(&mut s.p);
                    self.counters.speed_resets += 1;
                    self.speed_rejected_for_s = 0.0;
                }
            }
            None => {}
        }
    }

    /// Speed 0 and rates equal to the biases, if the speed estimate allows
    /// a standstill; true when fused.
    fn fuse_standstill(&mut self, s: &mut GroundState, dt: f64, gyro: [f64; 3]) -> bool {
        let gc = self.config.ground;
        let v = s.x[SPEED];
        let allowed = (0.3 + 3.0 * s.p[SPEED][SPEED].sqrt()).min(gc.still_max_speed_m_s);
        if v.abs() > allowed {
            self.counters.zero_speed_refused += 1;
            return false;
        }
        let mut h = [0.0; GROUND_STATES];
        h[SPEED] = 1.0;
        let r = gc.zero_speed_sigma_m_s.powi(2);
        let zero = Scalar {
            h,
            nu: -v,
            r_gate: r,
            r_weight: r,
        };
        // Not gated: the estimate was already checked against a standstill.
        fuse_scalar(s, &zero, f64::INFINITY);
        let r_rate = self.config.gyro_arw_rad_sqrt_s.powi(2) / dt;
        for (axis, b) in [BIAS_P, BIAS_Q, BIAS_R].into_iter().enumerate() {
            let mut h = [0.0; GROUND_STATES];
            h[b] = 1.0;
            let m = Scalar {
                h,
                nu: gyro[axis] - s.x[b],
                r_gate: r_rate,
                r_weight: r_rate,
            };
            fuse_scalar(s, &m, self.config.ground.gate_chi2_1dof);
        }
        self.stillness.believed = true;
        self.counters.zero_speed += 1;
        true
    }

    /// Constraints rejected: after long enough at a standstill, restart
    /// the attitude from gravity (the biases kept); while moving, admit
    /// that speed and tilt are lost rather than hold a wrong certainty.
    fn after_rejection(
        &mut self,
        s: &mut GroundState,
        dt: f64,
        f: [f64; 3],
        looks_still: bool,
    ) -> TiltStep {
        self.rejected_for_s += dt;
        let patience = if looks_still {
            self.config.reinit_after_rejected_s
        } else {
            MOVING_REJECTION_PATIENCE_S
        };
        if self.rejected_for_s <= patience {
            return TiltStep::Rejected;
        }
        self.rejected_for_s = 0.0;
        if looks_still {
            self.counters.reinitialised += 1;
            let (fx, fy, fz) = (
                f[0] - s.x[BIAS_AX],
                f[1] - s.x[BIAS_AY],
                f[2] - s.x[BIAS_AZ],
            );
            s.x[ROLL] = (-fy).atan2(-fz);
            s.x[PITCH] = fx.atan2(fy.hypot(fz));
            s.x[SPEED] = 0.0;
            for i in [ROLL, PITCH, SPEED] {
                for j in 0..GROUND_STATES {
                    s.p[i][j] = 0.0;
                    s.p[j][i] = 0.0;
                }
            }
            let a0 = 2.0_f64.to_radians().powi(2);
            s.p[ROLL][ROLL] = a0;
            s.p[PITCH][PITCH] = a0;
            s.p[SPEED][SPEED] = self.config.ground.zero_speed_sigma_m_s.powi(2);
            tidy_ground(&mut s.p);
            return TiltStep::Initialised;
        }
        let a = 2.0_f64.to_radians().powi(2);
        s.p[ROLL][ROLL] += a;
        s.p[PITCH][PITCH] += a;
        s.p[SPEED][SPEED] += 1.0;
        tidy_ground(&mut s.p);
        TiltStep::Rejected
    }
}

/// One scalar EKF update, gated; `None` if the innovation variance is degenerate,
/// `Some(false)` if rejected. Joseph form: `P = (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ`.
fn fuse_scalar(s: &mut GroundState, m: &Scalar, gate_chi2: f64) -> Option<bool> {
    let mut ph = [0.0; GROUND_STATES];
    for (i, v) in ph.iter_mut().enumerate() {
        *v = (0..GROUND_STATES).map(|j| s.p[i][j] * m.h[j]).sum();
    }
    let hph: f64 = (0..GROUND_STATES).map(|i| m.h[i] * ph[i]).sum();
    let s_gate = hph + m.r_gate;
    let s_weight = hph + m.r_weight;
    if !(s_gate.is_finite()
        && s_gate > 0.0
        && s_weight.is_finite()
        && s_weight > 0.0
        && m.nu.is_finite())
    {
        return None;
    }
    if !(m.nu * m.nu / s_gate <= gate_chi2) {
        return Some(false);
    }
    let k = ph.map(|v| v / s_weight);
    for i in 0..GROUND_STATES {
        s.x[i] += k[i] * m.nu;
    }
    s.x[ROLL] = angle::wrap_pi(s.x[ROLL]);
    s.x[PITCH] = s.x[PITCH].clamp(-1.5, 1.5);
    let mut ikh = identity::<GROUND_STATES>();
    for i in 0..GROUND_STATES {
        for j in 0..GROUND_STATES {
            ikh[i][j] -= k[i] * m.h[j];
        }
    }
    let mut pn = mul_abt(&mul(&ikh, &s.p), &ikh);
    for i in 0..GROUND_STATES {
        for j in 0..GROUND_STATES {
            pn[i][j] += m.r_weight * k[i] * k[j];
        }
    }
    s.p = pn;
    tidy_ground(&mut s.p);
    Some(true)
}

/// As [`tidy`], for the ground state.
fn tidy_ground(p: &mut GroundMatrix) {
    for i in 0..GROUND_STATES {
        for j in (i + 1)..GROUND_STATES {
            let m = 0.5 * (p[i][j] + p[j][i]);
            p[i][j] = m;
            p[j][i] = m;
        }
    }
    for i in [ROLL, PITCH] {
        p[i][i] = p[i][i].clamp(MIN_ANGLE_VARIANCE_RAD2, MAX_ANGLE_VARIANCE_RAD2);
    }
    for i in [BIAS_P, BIAS_Q, BIAS_R] {
        p[i][i] = p[i][i].max(MIN_BIAS_VARIANCE);
    }
    p[SPEED][SPEED] = p[SPEED][SPEED].clamp(MIN_SPEED_VARIANCE, MAX_SPEED_VARIANCE);
    for i in [BIAS_AX, BIAS_AY, BIAS_AZ] {
        p[i][i] = p[i][i].max(MIN_ACCEL_BIAS_VARIANCE);
    }
    p[LEVER_ARM][LEVER_ARM] = p[LEVER_ARM][LEVER_ARM].max(MIN_LEVER_ARM_VARIANCE);
    if p.iter().flatten().any(|v| !v.is_finite()) {
        *p = [[0.0; GROUND_STATES]; GROUND_STATES];
        p[ROLL][ROLL] = MAX_ANGLE_VARIANCE_RAD2;
        p[PITCH][PITCH] = MAX_ANGLE_VARIANCE_RAD2;
        for i in [BIAS_P, BIAS_Q, BIAS_R] {
            p[i][i] = 1e-4;
        }
        p[SPEED][SPEED] = MAX_SPEED_VARIANCE;
        p[BIAS_AX][BIAS_AX] = 0.01;
        p[BIAS_AY][BIAS_AY] = 0.01;
        p[BIAS_AZ][BIAS_AZ] = 0.01;
        p[LEVER_ARM][LEVER_ARM] = 1.0;
    }
}
