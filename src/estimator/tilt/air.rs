//! The aircraft's four-state filter on `[roll, pitch, bias_p, bias_q]`:
//! gyro propagation, and the gravity correction with what acceleration the
//! specific force leaves unexplained.

use super::matrix::*;
use super::{TiltFilter, TiltStep, GRAVITY_M_S2, MAX_ANGLE_VARIANCE_RAD2, MIN_COS_PITCH};
use crate::estimator::angle;

#[derive(Debug, Clone)]
pub(super) struct State {
    /// `[roll, pitch, bias_p, bias_q]`, rad and rad/s.
    pub(super) x: [f64; 4],
    pub(super) p: [[f64; 4]; 4],
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Gravity {
    roll_rad: f64,
    pitch_rad: f64,
    /// White accelerometer noise as an angle.
    base_sigma_rad: f64,
    /// Unexplained acceleration as an angle: correlated over a manoeuvre.
    dyn_sigma_rad: f64,
}

impl TiltFilter {
    pub(super) fn try_start(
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

    pub(super) fn started(&self, g: Gravity, sigma0_rad: f64) -> State {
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

    pub(super) fn track_along_accel(&mut self, speed: Option<f64>) {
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
    pub(super) fn track_force_norm(&mut self, dt: f64, n: f64, gyro: [f64; 3]) -> f64 {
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
    pub(super) fn predict(&self, s: &mut State, dt: f64, rate: [f64; 3]) {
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

    pub(super) fn widen_for_gap(&self, s: &mut State, dt: f64) {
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
    pub(super) fn gravity(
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

    pub(super) fn correct(
        &mut self,
        s: &mut State,
        dt: f64,
        g: Gravity,
        step: TiltStep,
    ) -> TiltStep {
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
