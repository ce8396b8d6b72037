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
//!
//! That is all an aircraft allows ([`VehicleKind::Air`]). A ground vehicle
//! ([`VehicleKind::Ground`]) allows more: it moves along its nose, so its
//! body velocity is `(v, 0, 0)` and its specific force (FRD) is
//! `f = (v̇ + g·sinθ, r·v − g·sinφ·cosθ, −q·v − g·cosφ·cosθ)`. With the speed
//! `v` a state, propagated by `v̇ = f_x − b_ax − g·sinθ`, the sideways and
//! vertical forces become measurements of roll and pitch at every sample,
//! turning or not, and the sideways one of the speed too (the vertical one's
//! `q` is mostly the body pitching on its springs, which the path does not
//! do, so it is kept away from the speed); the yaw rate's variation in S-curves tells the
//! speed from the roll, and through a turn a pitch error becomes a roll
//! error, which tells the pitch from the forward accelerometer's bias.
//! GPS speed, while there is one, and a detected standstill (speed 0, rates
//! are the biases) correct the speed. The state is then
//! `[roll, pitch, bias_p, bias_q, bias_r, speed, bias_ax, bias_ay, lever_arm, bias_az]`:
//! the sideways accelerometer's bias would otherwise be read as roll, or
//! (times the speed) as a yaw-rate bias, and the vertical one (times the
//! speed) as a pitch-rate bias, which without GPS walks the pitch and with
//! it the speed. The lever arm `l` is how far ahead
//! of the point that does not slip (a car's rear axle) the IMU sits: there
//! the body velocity is `(v, l·r, 0)`, which adds `l·ṙ` sideways and
//! `−l·r²` forward; 0.1 m unmodelled is half a degree of roll in S-curves.

mod air;
mod ground;
mod matrix;
#[cfg(test)]
mod tests;

use crate::estimator::angle;
use air::State;
use ground::{
    GroundState, Stillness, BIAS_AX, BIAS_AY, BIAS_P, BIAS_Q, BIAS_R, LEVER_ARM, PITCH, ROLL, SPEED,
};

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

/// What the caller knows of the speed along the nose, for [`TiltFilter::update`].
///
/// Pass the latest value at every sample while it is valid (GPS ground
/// speed, `vel_acc` as its σ): an aircraft's filter uses it at every sample,
/// a ground vehicle's only when it changes (a repeated GPS value is one
/// observation, not fifty). `Option<CentripetalAid>` converts into it, with
/// no σ of its own.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum SpeedAid {
    #[default]
    Unknown,
    /// `sigma_m_s` below the configured floors (`aid_speed_rel_sigma·|v|`,
    /// `ground.min_speed_sigma_m_s`) is raised to them; 0 means "no σ given".
    Known { speed_m_s: f64, sigma_m_s: f64 },
}

impl From<Option<CentripetalAid>> for SpeedAid {
    fn from(aid: Option<CentripetalAid>) -> Self {
        aid.map_or(SpeedAid::Unknown, SpeedAid::from)
    }
}

impl From<CentripetalAid> for SpeedAid {
    fn from(aid: CentripetalAid) -> Self {
        SpeedAid::Known {
            speed_m_s: aid.speed_m_s,
            sigma_m_s: 0.0,
        }
    }
}

impl SpeedAid {
    /// The speed, if it is one a vehicle can have (finite, below 200 m/s).
    fn usable_speed_m_s(self) -> Option<f64> {
        match self {
            SpeedAid::Known { speed_m_s, .. }
                if speed_m_s.is_finite() && speed_m_s.abs() < 200.0 =>
            {
                Some(speed_m_s)
            }
            _ => None,
        }
    }
}

/// Which kinematics the filter may assume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VehicleKind {
    /// Anything: gravity only, the speed (if given) removes the centripetal part.
    #[default]
    Air,
    /// Wheels on the ground: no sideslip, no velocity along the body's down
    /// axis (the IMU near the rear axle of a car, or the centre of a skid-steer).
    Ground,
}

/// The ground vehicle's model: what the no-slip, no-lift constraints and
/// the forward accelerometer are trusted to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundConfig {
    /// Prior σ of the forward and sideways accelerometers' biases, m/s²
    /// (0.1 is 0.6° of tilt).
    pub initial_accel_bias_sigma_m_s2: f64,
    pub accel_bias_walk_m_s2_sqrt_s: f64,
    /// What the speed does beyond the forward accelerometer: wheel hop,
    /// bumps, the body pitching on its springs, m/s/√s.
    pub speed_walk_m_s_sqrt_s: f64,
    /// Where the IMU is thought to sit ahead of the no-slip point (a car's
    /// rear axle; a skid-steer's centre), m, and how well that is known.
    pub lever_arm_m: f64,
    pub lever_arm_sigma_m: f64,
    /// σ of the speed when started without one, m/s.
    pub initial_speed_sigma_m_s: f64,
    /// Sideways force the model does not explain (sideslip, the IMU's lever
    /// arm times the yaw acceleration), m/s², correlated over `model_correlation_s`.
    pub lateral_model_sigma_m_s2: f64,
    /// Vertical force it does not explain (suspension, road), m/s².
    pub vertical_model_sigma_m_s2: f64,
    pub model_correlation_s: f64,
    /// Floor on a speed observation's σ, m/s: receivers' own figures are optimistic.
    pub min_speed_sigma_m_s: f64,
    /// How late a speed observation is, s: while accelerating it is off by `v̇·lag`.
    pub speed_lag_s: f64,
    /// χ² gate (one degree of freedom) on each scalar innovation.
    pub gate_chi2_1dof: f64,
    /// After this long with every speed observation rejected, the speed is reset to it.
    pub speed_reset_after_s: f64,
    /// Standstill: the bias-corrected rates' RMS below this, rad/s,
    pub still_max_rate_rad_s: f64,
    /// the smoothed |f| within this of g, m/s²,
    pub still_max_force_error_m_s2: f64,
    /// the sample-to-sample accelerometer noise below this, m/s² (an engine
    /// or a road shakes the IMU; a parked vehicle does not),
    pub still_max_vibration_m_s2: f64,
    /// a speed observation, if any, below this, m/s,
    pub still_max_observed_speed_m_s: f64,
    /// all of it for this long, s.
    pub still_min_s: f64,
    /// A standstill is only believed where the speed estimate allows it:
    /// within `0.3 m/s + 3σ`, but never more than this, m/s. A vehicle
    /// cruising straight and smooth looks parked to an IMU, and after a
    /// long straight without GPS the speed's σ alone would allow anything.
    pub still_max_speed_m_s: f64,
    /// σ of "speed is zero" at a standstill, m/s.
    pub zero_speed_sigma_m_s: f64,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            initial_accel_bias_sigma_m_s2: 0.1,
            accel_bias_walk_m_s2_sqrt_s: 2e-4,
            speed_walk_m_s_sqrt_s: 0.05,
            lever_arm_m: 0.0,
            lever_arm_sigma_m: 0.5,
            initial_speed_sigma_m_s: 10.0,
            lateral_model_sigma_m_s2: 0.05,
            vertical_model_sigma_m_s2: 0.2,
            model_correlation_s: 1.0,
            min_speed_sigma_m_s: 0.05,
            speed_lag_s: 0.2,
            // 99.9 % for one degree of freedom.
            gate_chi2_1dof: 10.8,
            speed_reset_after_s: 5.0,
            still_max_rate_rad_s: 0.02,
            still_max_force_error_m_s2: 0.25,
            still_max_vibration_m_s2: 0.3,
            still_max_observed_speed_m_s: 0.3,
            still_min_s: 0.5,
            still_max_speed_m_s: 1.3,
            zero_speed_sigma_m_s: 0.02,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltConfig {
    /// Ground vehicles get the speed state and the wheel constraints.
    pub vehicle: VehicleKind,
    /// Used only for [`VehicleKind::Ground`].
    pub ground: GroundConfig,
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
            vehicle: VehicleKind::Air,
            ground: GroundConfig::default(),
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

impl TiltConfig {
    /// The defaults for a ground vehicle.
    pub fn ground() -> Self {
        Self {
            vehicle: VehicleKind::Ground,
            ..Self::default()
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
    /// Ground only: speed observations fused, rejected by the gate, and
    /// speed resets after a run of rejections.
    pub speed_fused: u64,
    pub speed_rejected: u64,
    pub speed_resets: u64,
    /// Ground only: samples taken as a standstill (speed 0, rates = biases).
    pub zero_speed: u64,
    /// Ground only: a standstill seen by the IMU that the speed estimate did not allow.
    pub zero_speed_refused: u64,
}

/// A ground vehicle's speed along its nose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedEstimate {
    pub speed_m_s: f64,
    pub variance_m2_s2: f64,
    /// The IMU says it stands still and the speed estimate agrees.
    pub still: bool,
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
    /// The ground vehicle's filter (used instead of `state`).
    ground: Option<GroundState>,
    stillness: Stillness,
    last_force: Option<[f64; 3]>,
    /// The last speed observation fused and how long ago: a repeat is not new.
    last_speed_obs: Option<f64>,
    speed_obs_age_s: f64,
    speed_rejected_for_s: f64,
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
            ground: None,
            stillness: Stillness::default(),
            last_force: None,
            last_speed_obs: None,
            speed_obs_age_s: 0.0,
            speed_rejected_for_s: 0.0,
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
        if let Some(g) = &self.ground {
            return Some(Tilt {
                roll_rad: g.x[ROLL],
                pitch_rad: g.x[PITCH],
                variance_rad2: g.p[ROLL][ROLL].max(g.p[PITCH][PITCH]),
            });
        }
        let s = self.state.as_ref()?;
        Some(Tilt {
            roll_rad: s.x[0],
            pitch_rad: s.x[1],
            variance_rad2: s.p[0][0].max(s.p[1][1]),
        })
    }

    /// The learned roll- and pitch-axis gyro biases, rad/s.
    pub fn bias_rad_s(&self) -> Option<[f64; 2]> {
        if let Some(g) = &self.ground {
            return Some([g.x[BIAS_P], g.x[BIAS_Q]]);
        }
        self.state.as_ref().map(|s| [s.x[2], s.x[3]])
    }

    /// Ground only: the speed along the nose.
    pub fn speed(&self) -> Option<SpeedEstimate> {
        let g = self.ground.as_ref()?;
        Some(SpeedEstimate {
            speed_m_s: g.x[SPEED],
            variance_m2_s2: g.p[SPEED][SPEED],
            still: self.stillness.believed,
        })
    }

    /// Ground only: how far ahead of the no-slip point the IMU sits, m.
    pub fn lever_arm_m(&self) -> Option<f64> {
        self.ground.as_ref().map(|g| g.x[LEVER_ARM])
    }

    /// Ground only: the yaw-axis gyro bias (rad/s) and the forward and
    /// sideways accelerometers' biases (m/s²).
    pub fn ground_biases(&self) -> Option<(f64, [f64; 2])> {
        self.ground
            .as_ref()
            .map(|g| (g.x[BIAS_R], [g.x[BIAS_AX], g.x[BIAS_AY]]))
    }

    /// One IMU sample: `dt_s` since the previous one, body rates (FRD, rad/s),
    /// specific force (FRD, m/s²; at rest level it is `(0, 0, −g)`), and the
    /// speed along the nose where the vehicle moves where it points:
    /// `None` / `Some(CentripetalAid { .. })` as before, or a [`SpeedAid`]
    /// with its σ.
    pub fn update(
        &mut self,
        dt_s: f64,
        gyro_rad_s: [f64; 3],
        specific_force_m_s2: [f64; 3],
        aid: impl Into<SpeedAid>,
    ) -> TiltStep {
        let aid = aid.into();
        let within = |v: &[f64; 3], max: f64| v.iter().all(|c| c.abs() <= max);
        if !(dt_s.is_finite()
            && dt_s > 0.0
            && within(&gyro_rad_s, MAX_RATE_RAD_S)
            && within(&specific_force_m_s2, MAX_SPECIFIC_FORCE_M_S2))
        {
            self.counters.invalid += 1;
            return TiltStep::Invalid;
        }
        if self.config.vehicle == VehicleKind::Ground {
            return self.update_ground(dt_s, gyro_rad_s, specific_force_m_s2, aid);
        }
        // A speed that is not finite is no aid; a reversing vehicle has a negative one.
        let speed = aid.usable_speed_m_s();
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
