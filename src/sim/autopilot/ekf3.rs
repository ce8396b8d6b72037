//! [`Ekf3Yaw`]: the model itself. See the module documentation of
//! [`crate::sim::autopilot`].

use std::collections::VecDeque;
use std::f64::consts::PI;

use super::learner::CompassBiasLearner;
use super::noise::GaussMarkov;
use super::params::sanitise;
use super::{
    finite_or, ArmRefusal, Attitude, CommandResult, Ekf3Params, Ekf3Status, Odometry, SourceSet,
    StepInput, Vpe, VpeCounts, VpeOutcome, YawSource, ALIGN_ERR_MIN_RAD, BIAS_VAR_MAX,
    BIAS_VAR_MIN, DEG, EXT_NAV_YAW_FLOOR_RAD, HISTORY_S, INNOVATION_CLAMP_RAD, MAX_STEP_S,
    MIN_COMPASS_INTERVAL_S, ODOMETRY_CHILD_FRAME_ID, ODOMETRY_FRAME_ID, VISO_YAW_ERR_MAX_RAD,
    YAW_VAR_MAX, YAW_VAR_MIN,
};
use crate::estimator::angle::{diff, lerp, wrap_pi};
use crate::estimator::rng::SplitMix64;

/// Where the source-change reset will take the yaw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PendingReset {
    None,
    ToExternalNav,
    ToCompass,
}

/// The EKF3 model. See the module documentation.
#[derive(Debug, Clone)]
pub struct Ekf3Yaw {
    params: Ekf3Params,
    rng: SplitMix64,
    /// Time of the last step, s; `None` before the first.
    t_s: Option<f64>,
    last_true_yaw_rad: f64,
    /// Yaw estimate and yaw-axis gyro bias estimate, and their covariance.
    yaw_rad: f64,
    bias_rad_s: f64,
    p: [[f64; 2]; 2],
    /// (time, yaw estimate) for placing delayed measurements.
    history: VecDeque<(f64, f64)>,
    /// Roll and pitch gyro bias as the EKF has them.
    bias_xy_rad_s: [f64; 2],
    tilt_err: [GaussMarkov; 2],
    aided_yaw_err: GaussMarkov,
    learner: CompassBiasLearner,
    last_compass_s: Option<f64>,
    information: f64,
    observability: f64,
    gps_aided: bool,
    source_set: u8,
    pending_reset: PendingReset,
    yaw_resets: u32,
    last_vpe_handled_s: Option<f64>,
    last_ext_nav_s: Option<f64>,
    last_vpe: Option<VpeOutcome>,
    counts: VpeCounts,
    last_innovation_rad: f64,
    last_test_ratio: f64,
    armed_at_s: Option<f64>,
    attitude: Attitude,
    bad_steps: u64,
    long_gaps: u64,
    bad_compass: u64,
}

impl Ekf3Yaw {
    /// A model on source set 1, disarmed, aligned at its first step.
    pub fn new(params: Ekf3Params, seed: u64) -> Ekf3Yaw {
        let params = sanitise(params);
        let b0 = params.tuning.bias_sigma_init_rad_s;
        let learner = CompassBiasLearner::new(params.tuning.mag_second_harmonic_share);
        Ekf3Yaw {
            params,
            rng: SplitMix64::new(seed),
            t_s: None,
            last_true_yaw_rad: 0.0,
            yaw_rad: 0.0,
            bias_rad_s: 0.0,
            p: [[(10.0 * DEG).powi(2), 0.0], [0.0, b0 * b0]],
            history: VecDeque::new(),
            bias_xy_rad_s: [0.0; 2],
            tilt_err: [GaussMarkov { value: 0.0 }; 2],
            aided_yaw_err: GaussMarkov { value: 0.0 },
            learner,
            last_compass_s: None,
            information: 0.0,
            observability: 0.0,
            gps_aided: false,
            source_set: 1,
            pending_reset: PendingReset::None,
            yaw_resets: 0,
            last_vpe_handled_s: None,
            last_ext_nav_s: None,
            last_vpe: None,
            counts: VpeCounts::default(),
            last_innovation_rad: 0.0,
            last_test_ratio: 0.0,
            armed_at_s: None,
            attitude: Attitude {
                roll_rad: 0.0,
                pitch_rad: 0.0,
                yaw_rad: 0.0,
                rollspeed_rad_s: 0.0,
                pitchspeed_rad_s: 0.0,
                yawspeed_rad_s: 0.0,
            },
            bad_steps: 0,
            long_gaps: 0,
            bad_compass: 0,
        }
    }

    pub fn params(&self) -> &Ekf3Params {
        &self.params
    }

    fn active(&self) -> SourceSet {
        self.params.sources[usize::from(self.source_set.clamp(1, 3) - 1)]
    }

    fn now_s(&self) -> f64 {
        self.t_s.unwrap_or(0.0)
    }

    /// Advances the model to `input.t_s` and returns the ATTITUDE it would
    /// send. A time that does not advance (or is not a number) changes
    /// nothing and returns the previous attitude.
    pub fn step(&mut self, input: &StepInput) -> Attitude {
        let t = input.t_s;
        let true_yaw = input.true_yaw_rad;
        if !t.is_finite() || !true_yaw.is_finite() {
            self.bad_steps += 1;
            return self.attitude;
        }
        let compass = match input.compass_yaw_rad {
            Some(c) if c.is_finite() => Some(wrap_pi(c)),
            Some(_) => {
                self.bad_compass += 1;
                None
            }
            None => None,
        };
        let Some(t_prev) = self.t_s else {
            self.initialise(input, compass);
            return self.attitude;
        };
        let raw_dt = t - t_prev;
        if raw_dt <= 0.0 {
            self.bad_steps += 1;
            return self.attitude;
        }
        if raw_dt > MAX_STEP_S {
            self.long_gaps += 1;
        }
        let dt = raw_dt.min(MAX_STEP_S);
        self.t_s = Some(t);

        let true_rates = input.true_body_rates_rad_s.map(|r| finite_or(r, 0.0));
        let gyro = [0, 1, 2].map(|i| finite_or(input.gyro_rad_s[i], true_rates[i]));
        let gyro_err = [0, 1, 2].map(|i| gyro[i] - true_rates[i]);

        self.predict(diff(true_yaw, self.last_true_yaw_rad), gyro_err[2], dt);
        self.last_true_yaw_rad = true_yaw;
        self.learn_xy_bias(gyro_err, dt);

        let set = self.active();
        self.gps_aided = set.velxy_gps && input.gps_healthy;
        self.update_observability(input.horizontal_accel_m_s2, dt);
        self.step_errors(dt);

        if let Some(c) = compass {
            let interval = self
                .last_compass_s
                .map_or(dt, |tc| (t - tc).clamp(MIN_COMPASS_INTERVAL_S, MAX_STEP_S));
            self.last_compass_s = Some(t);
            self.on_compass(c, true_yaw, set.yaw, interval);
        }

        self.push_history(t);
        self.attitude = self.make_attitude(input, gyro);
        self.attitude
    }

    fn initialise(&mut self, input: &StepInput, compass: Option<f64>) {
        self.t_s = Some(input.t_s);
        self.last_true_yaw_rad = input.true_yaw_rad;
        self.yaw_rad = wrap_pi(compass.unwrap_or(input.true_yaw_rad));
        self.history.clear();
        self.push_history(input.t_s);
        let rates = input.true_body_rates_rad_s.map(|r| finite_or(r, 0.0));
        self.attitude = self.make_attitude(input, rates);
    }

    /// Gyro propagation: the estimate moves with the truth plus what the
    /// gyro's bias and the bias estimate get wrong.
    fn predict(&mut self, true_yaw_change: f64, gyro_z_err: f64, dt: f64) {
        self.yaw_rad =
            wrap_pi(self.yaw_rad + true_yaw_change + (gyro_z_err - self.bias_rad_s) * dt);
        let tu = &self.params.tuning;
        let [[p00, p01], [_, p11]] = self.p;
        // P = F P Fᵀ + Q with F = [[1, −dt], [0, 1]].
        let n00 = p00 - 2.0 * dt * p01 + dt * dt * p11 + tu.yaw_process_var_rate * dt;
        let n01 = p01 - dt * p11;
        let n11 = p11 + tu.bias_process_var_rate * dt;
        self.set_covariance(n00, n01, n11);
    }

    fn set_covariance(&mut self, p00: f64, p01: f64, p11: f64) {
        let p00 = finite_or(p00, YAW_VAR_MAX).clamp(YAW_VAR_MIN, YAW_VAR_MAX);
        let p11 = finite_or(p11, BIAS_VAR_MAX).clamp(BIAS_VAR_MIN, BIAS_VAR_MAX);
        let lim = (p00 * p11).sqrt() * 0.999;
        let p01 = finite_or(p01, 0.0).clamp(-lim, lim);
        self.p = [[p00, p01], [p01, p11]];
    }

    fn learn_xy_bias(&mut self, gyro_err: [f64; 3], dt: f64) {
        let a = (dt / 60.0).min(1.0);
        for i in 0..2 {
            self.bias_xy_rad_s[i] += a * (gyro_err[i] - self.bias_xy_rad_s[i]);
        }
    }

    fn update_observability(&mut self, accel_m_s2: f64, dt: f64) {
        let tu = &self.params.tuning;
        let a = finite_or(accel_m_s2, 0.0).abs().min(100.0);
        let info = if self.gps_aided {
            (a / tu.manoeuvre_accel_ref_m_s2).powi(2)
        } else {
            0.0
        };
        let k = (dt / tu.observability_tau_s).min(1.0);
        self.information += k * (info - self.information);
        self.observability = if self.gps_aided {
            self.information / (1.0 + self.information)
        } else {
            0.0
        };
    }

    fn step_errors(&mut self, dt: f64) {
        let tu = &self.params.tuning;
        let (s, tau) = if self.gps_aided {
            (tu.aided_tilt_sigma_rad, tu.aided_tilt_tau_s)
        } else {
            (tu.unaided_tilt_sigma_rad, tu.unaided_tilt_tau_s)
        };
        let (ys, ytau) = (tu.aided_yaw_sigma_rad, tu.aided_yaw_tau_s);
        for e in &mut self.tilt_err {
            e.step(s, tau, dt, &mut self.rng);
        }
        self.aided_yaw_err.step(ys, ytau, dt, &mut self.rng);
    }

    /// One compass sample: bias learning while GPS aids, the yaw reset of a
    /// change to the compass, and compass yaw fusion.
    fn on_compass(&mut self, compass: f64, true_yaw: f64, source: YawSource, interval_s: f64) {
        let tu = &self.params.tuning;
        let compass_error = diff(compass, true_yaw);
        if self.gps_aided {
            // The smoothed information, not this sample's: one hard sample
            // is not a full observation.
            let gain = tu.mag_learn_rate_per_s * self.information * interval_s;
            self.learner.learn(self.yaw_rad, compass_error, gain);
        }
        if source != YawSource::Compass {
            return;
        }
        let residual = wrap_pi(compass_error - self.learner.correction(self.yaw_rad));
        let solution = wrap_pi(true_yaw + residual);
        if self.pending_reset == PendingReset::ToCompass {
            self.reset_yaw_to(solution, tu.compass_yaw_noise_rad.max(ALIGN_ERR_MIN_RAD));
            return;
        }
        let aided_part = if self.gps_aided {
            self.aided_yaw_err.value
        } else {
            0.0
        };
        let target = wrap_pi(true_yaw + (1.0 - self.observability) * residual + aided_part);
        let r = tu.compass_yaw_noise_rad.powi(2);
        let t = self.now_s();
        // The compass is not gated here: EKF3's magnetometer gate is not what
        // this model is calibrated on.
        self.fuse(target, r, t, false);
    }

    fn reset_yaw_to(&mut self, yaw_rad: f64, err_rad: f64) {
        let jump = diff(yaw_rad, self.yaw_rad);
        self.yaw_rad = wrap_pi(yaw_rad);
        for h in &mut self.history {
            h.1 = wrap_pi(h.1 + jump);
        }
        let p11 = self.p[1][1];
        self.set_covariance(err_rad * err_rad, 0.0, p11);
        self.pending_reset = PendingReset::None;
        self.yaw_resets += 1;
    }

    fn yaw_at(&self, t_s: f64) -> f64 {
        let mut prev: Option<(f64, f64)> = None;
        for &(th, yh) in self.history.iter().rev() {
            if th <= t_s {
                return match prev {
                    Some((tn, yn)) if tn > th => lerp(yh, yn, (t_s - th) / (tn - th)),
                    _ => yh,
                };
            }
            prev = Some((th, yh));
        }
        // Older than the buffer: EKF3 holds it at its oldest IMU sample.
        self.history.front().map(|h| h.1).unwrap_or(self.yaw_rad)
    }

    fn push_history(&mut self, t_s: f64) {
        self.history.push_back((t_s, self.yaw_rad));
        while self
            .history
            .front()
            .is_some_and(|&(th, _)| th < t_s - HISTORY_S)
            && self.history.len() > 1
        {
            self.history.pop_front();
        }
    }

    /// Kalman update of yaw and bias with a yaw measurement valid at `t_s`;
    /// returns false when the gate rejects it.
    fn fuse(&mut self, z_rad: f64, r: f64, t_s: f64, gated: bool) -> bool {
        let predicted = self.yaw_at(t_s);
        let nu = diff(z_rad, predicted);
        let [[p00, p01], [_, p11]] = self.p;
        let s = p00 + r;
        let gate = (f64::from(self.params.ek3_yaw_i_gate) / 100.0).max(1.0);
        let ratio = nu * nu / (gate * gate * s);
        if gated {
            self.last_innovation_rad = nu;
            self.last_test_ratio = ratio;
            if ratio > 1.0 && self.in_flight() {
                return false;
            }
        }
        let (k0, k1) = (p00 / s, p01 / s);
        let nu_c = nu.clamp(-INNOVATION_CLAMP_RAD, INNOVATION_CLAMP_RAD);
        let dyaw = k0 * nu_c;
        self.yaw_rad = wrap_pi(self.yaw_rad + dyaw);
        self.bias_rad_s += k1 * nu_c;
        for h in &mut self.history {
            h.1 = wrap_pi(h.1 + dyaw);
        }
        // P − K H P, H = [1, 0].
        self.set_covariance(p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01);
        true
    }

    fn in_flight(&self) -> bool {
        match (self.armed_at_s, self.t_s) {
            (Some(a), Some(t)) => t - a >= self.params.tuning.in_flight_after_arm_s,
            _ => false,
        }
    }

    fn make_attitude(&self, input: &StepInput, gyro: [f64; 3]) -> Attitude {
        let roll = finite_or(input.true_roll_rad, 0.0) + self.tilt_err[0].value;
        let pitch = finite_or(input.true_pitch_rad, 0.0) + self.tilt_err[1].value;
        Attitude {
            roll_rad: wrap_pi(roll),
            pitch_rad: pitch.clamp(-PI / 2.0, PI / 2.0),
            yaw_rad: wrap_pi(self.yaw_rad),
            rollspeed_rad_s: gyro[0] - self.bias_xy_rad_s[0],
            pitchspeed_rad_s: gyro[1] - self.bias_xy_rad_s[1],
            yawspeed_rad_s: gyro[2] - self.bias_rad_s,
        }
    }

    /// The yaw error EKF3 ends up with for a VPE, rad: GCS_Common's
    /// `cbrt(c15² + c18² + c20²)` (the parameter when `covariance[0]` is NaN
    /// or the field is absent), AP_VisualOdom's clamp to
    /// `VISO_YAW_M_NSE..1.5` (a NaN becomes the middle of that range, as
    /// ArduPilot's `constrain_float` does), then EKF3's 5° floor.
    pub fn vpe_yaw_error_rad(&self, covariance: Option<&[f64; 21]>) -> f64 {
        let floor = self.params.viso_yaw_m_nse;
        let raw = match covariance {
            Some(c) if !c[0].is_nan() => (c[15] * c[15] + c[18] * c[18] + c[20] * c[20]).cbrt(),
            _ => f64::NAN,
        };
        let clamped = if raw.is_nan() {
            if covariance.is_some_and(|c| !c[0].is_nan()) {
                (floor + VISO_YAW_ERR_MAX_RAD) / 2.0
            } else {
                floor
            }
        } else {
            raw.clamp(floor.min(VISO_YAW_ERR_MAX_RAD), VISO_YAW_ERR_MAX_RAD)
        };
        clamped.max(EXT_NAV_YAW_FLOOR_RAD)
    }

    /// Handles a VISION_POSITION_ESTIMATE.
    pub fn on_vpe(&mut self, vpe: &Vpe) -> VpeOutcome {
        let outcome = self.handle_vpe(vpe);
        self.count(outcome)
    }

    /// Handles an ODOMETRY: GCS_Common's frame check, the health it
    /// refreshes, `VISO_QUAL_MIN`, then the pose as a VPE's.
    pub fn on_odometry(&mut self, odo: &Odometry) -> VpeOutcome {
        let outcome = self.handle_odometry(odo);
        self.count(outcome)
    }

    fn handle_odometry(&mut self, odo: &Odometry) -> VpeOutcome {
        if self.params.viso_type == 0 {
            return VpeOutcome::VisOdomDisabled;
        }
        if odo.frame_id != ODOMETRY_FRAME_ID || odo.child_frame_id != ODOMETRY_CHILD_FRAME_ID {
            return VpeOutcome::WrongFrame;
        }
        let t = if odo.t_s.is_finite() {
            odo.t_s
        } else {
            self.now_s()
        };
        self.last_vpe_handled_s = Some(t);
        if odo.quality < self.params.viso_qual_min {
            return VpeOutcome::BelowQualityMin;
        }
        let [w, x, y, z] = odo.q;
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        let pose = Vpe {
            t_s: t,
            x_m: odo.x_m,
            y_m: odo.y_m,
            z_m: odo.z_m,
            roll_rad: roll,
            pitch_rad: pitch,
            yaw_rad: yaw,
            covariance: Some(odo.pose_covariance),
        };
        self.consume_pose(t, &pose)
    }

    fn count(&mut self, outcome: VpeOutcome) -> VpeOutcome {
        let c = &mut self.counts;
        match outcome {
            VpeOutcome::VisOdomDisabled => c.disabled += 1,
            VpeOutcome::WrongFrame => c.wrong_frame += 1,
            VpeOutcome::BelowQualityMin => c.below_quality_min += 1,
            VpeOutcome::DroppedNan => c.dropped_nan += 1,
            VpeOutcome::TooSoon => c.too_soon += 1,
            VpeOutcome::NoYaw => c.no_yaw += 1,
            VpeOutcome::Ignored => c.ignored += 1,
            VpeOutcome::Aligned => c.aligned += 1,
            VpeOutcome::Fused => c.fused += 1,
            VpeOutcome::Rejected => c.rejected += 1,
        }
        self.last_vpe = Some(outcome);
        outcome
    }

    fn handle_vpe(&mut self, vpe: &Vpe) -> VpeOutcome {
        if self.params.viso_type == 0 {
            return VpeOutcome::VisOdomDisabled;
        }
        // The message's own time can be garbage; the autopilot handles it now.
        let t = if vpe.t_s.is_finite() {
            vpe.t_s
        } else {
            self.now_s()
        };
        // AP_VisualOdom counts every message it hands on, whatever EKF3 does.
        self.last_vpe_handled_s = Some(t);
        self.consume_pose(t, vpe)
    }

    /// A pose AP_VisualOdom passes on to EKF3, handled at `t`.
    fn consume_pose(&mut self, t: f64, vpe: &Vpe) -> VpeOutcome {
        if vpe.x_m.is_nan() || vpe.y_m.is_nan() || vpe.z_m.is_nan() {
            return VpeOutcome::DroppedNan;
        }
        if let Some(last) = self.last_ext_nav_s {
            if t - last < self.params.tuning.ext_nav_min_interval_s {
                return VpeOutcome::TooSoon;
            }
        }
        self.last_ext_nav_s = Some(t);
        if !(vpe.roll_rad.is_finite() && vpe.pitch_rad.is_finite() && vpe.yaw_rad.is_finite()) {
            return VpeOutcome::NoYaw;
        }
        if self.active().yaw != YawSource::ExternalNav {
            return VpeOutcome::Ignored;
        }
        let err = self.vpe_yaw_error_rad(vpe.covariance.as_ref());
        let tu = &self.params.tuning;
        let placed = t - f64::from(self.params.viso_delay_ms) * 1e-3 - tu.filter_step_s / 2.0;
        let z = wrap_pi(vpe.yaw_rad);
        if self.pending_reset == PendingReset::ToExternalNav {
            let jump = diff(z, self.yaw_at(placed));
            self.reset_yaw_to(wrap_pi(self.yaw_rad + jump), err.max(ALIGN_ERR_MIN_RAD));
            return VpeOutcome::Aligned;
        }
        if self.fuse(z, err * err, placed, true) {
            VpeOutcome::Fused
        } else {
            VpeOutcome::Rejected
        }
    }

    /// MAV_CMD_SET_EKF_SOURCE_SET with its `param1`.
    pub fn on_set_source_set(&mut self, param1: f32) -> CommandResult {
        if !(param1.is_finite() && (1.0..4.0).contains(&param1)) {
            return CommandResult::Failed;
        }
        let new = param1 as u8;
        let before = self.active().yaw;
        self.source_set = new;
        let after = self.active().yaw;
        if after != before {
            self.pending_reset = match after {
                YawSource::ExternalNav => PendingReset::ToExternalNav,
                YawSource::Compass => PendingReset::ToCompass,
                _ => PendingReset::None,
            };
        }
        CommandResult::Accepted
    }

    pub fn visodom_healthy(&self) -> bool {
        if self.params.viso_type == 0 {
            return false;
        }
        match self.last_vpe_handled_s {
            Some(last) => self.now_s() - last < self.params.tuning.visodom_timeout_s,
            None => false,
        }
    }

    fn arm_check(&self) -> Result<(), ArmRefusal> {
        if self.params.arming_check && self.params.viso_type != 0 && !self.visodom_healthy() {
            return Err(ArmRefusal::VisOdomNotHealthy);
        }
        Ok(())
    }

    /// An arm request at the current time.
    ///
    /// # Errors
    /// [`ArmRefusal::VisOdomNotHealthy`] with `VISO_TYPE ≠ 0` and no VPE in
    /// the last 300 ms (unless `ARMING_CHECK` is off).
    pub fn on_arm_request(&mut self) -> Result<(), ArmRefusal> {
        self.arm_check()?;
        if self.armed_at_s.is_none() {
            self.armed_at_s = Some(self.now_s());
        }
        Ok(())
    }

    pub fn disarm(&mut self) {
        self.armed_at_s = None;
    }

    pub fn attitude(&self) -> Attitude {
        self.attitude
    }

    pub fn status(&self) -> Ekf3Status {
        Ekf3Status {
            source_set: self.source_set,
            yaw_source: self.active().yaw,
            last_vpe: self.last_vpe,
            vpe_counts: self.counts,
            yaw_resets: self.yaw_resets,
            yaw_reset_pending: self.pending_reset != PendingReset::None,
            visodom_healthy: self.visodom_healthy(),
            armable: self.arm_check().is_ok(),
            armed: self.armed_at_s.is_some(),
            in_flight: self.in_flight(),
            gps_aided: self.gps_aided,
            observability: self.observability,
            yaw_variance_rad2: self.p[0][0],
            gyro_bias_estimate_rad_s: self.bias_rad_s,
            last_innovation_rad: self.last_innovation_rad,
            last_test_ratio: self.last_test_ratio,
            bad_steps: self.bad_steps,
            long_gaps: self.long_gaps,
            bad_compass: self.bad_compass,
        }
    }
}
