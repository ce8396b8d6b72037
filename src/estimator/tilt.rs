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
//! vertical forces become measurements of roll, pitch and speed at every
//! sample, turning or not; the yaw rate's variation in S-curves tells the
//! speed from the roll, and through a turn a pitch error becomes a roll
//! error, which tells the pitch from the forward accelerometer's bias.
//! GPS speed, while there is one, and a detected standstill (speed 0, rates
//! are the biases) correct the speed. The state is then
//! `[roll, pitch, bias_p, bias_q, bias_r, speed, bias_ax, bias_ay, lever_arm]`:
//! the sideways accelerometer's bias would otherwise be read as roll, or
//! (times the speed) as a yaw-rate bias. The lever arm `l` is how far ahead
//! of the point that does not slip (a car's rear axle) the IMU sits: there
//! the body velocity is `(v, l·r, 0)`, which adds `l·ṙ` sideways and
//! `−l·r²` forward; 0.1 m unmodelled is half a degree of roll in S-curves.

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

const ROLL: usize = 0;
const PITCH: usize = 1;
const BIAS_P: usize = 2;
const BIAS_Q: usize = 3;
const BIAS_R: usize = 4;
const SPEED: usize = 5;
const BIAS_AX: usize = 6;
const BIAS_AY: usize = 7;
const LEVER_ARM: usize = 8;
const GROUND_STATES: usize = 9;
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
struct GroundState {
    /// `[roll, pitch, bias_p, bias_q, bias_r, speed, bias_ax, bias_ay, lever_arm]`:
    /// rad, rad/s, m/s, m/s², m.
    x: GroundVector,
    p: GroundMatrix,
}

/// What the standstill detector has seen.
#[derive(Debug, Clone, Default)]
struct Stillness {
    /// Mean square of the bias-corrected rates, smoothed, rad²/s².
    rate_ms: Option<f64>,
    force_mean: Option<[f64; 3]>,
    /// Half the mean square of sample-to-sample accelerometer changes per
    /// axis: the white noise and vibration, not the manoeuvre.
    vibration_ms: Option<[f64; 3]>,
    still_for_s: f64,
    /// The last sample was taken as a standstill.
    believed: bool,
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
    fn update_ground(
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
    /// and `−q·v − g·cosφ·cosθ`.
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
                h[SPEED] = -q;
                (
                    -q * v - GRAVITY_M_S2 * cf * ct,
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
            let (fx, fy, fz) = (f[0] - s.x[BIAS_AX], f[1] - s.x[BIAS_AY], f[2]);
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
    for i in [BIAS_AX, BIAS_AY] {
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
        p[LEVER_ARM][LEVER_ARM] = 1.0;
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

    fn ground() -> TiltFilter {
        TiltFilter::new(TiltConfig::ground())
    }

    #[test]
    fn given_a_parked_tilted_ground_vehicle_when_updated_then_it_reads_tilt_speed_zero_and_rate_biases(
    ) {
        let mut f = ground();
        let bias = [deg(0.4), deg(-0.3), deg(0.5)];
        let rest = at_rest(deg(4.0), deg(-3.0));
        for _ in 0..(120 * 50) {
            f.update(0.02, bias, rest, SpeedAid::Unknown);
        }
        let t = f.attitude().unwrap();
        assert!(
            (t.roll_rad - deg(4.0)).abs() < deg(0.1),
            "{}",
            t.roll_rad.to_degrees()
        );
        assert!(
            (t.pitch_rad - deg(-3.0)).abs() < deg(0.1),
            "{}",
            t.pitch_rad.to_degrees()
        );
        let v = f.speed().unwrap();
        assert!(
            v.still && v.speed_m_s.abs() < 0.01 && v.variance_m2_s2.sqrt() < 0.05,
            "{v:?}"
        );
        let b = f.bias_rad_s().unwrap();
        let (br, _) = f.ground_biases().unwrap();
        for (got, want) in [b[0], b[1], br].into_iter().zip(bias) {
            assert!(
                (got - want).abs() < deg(0.02),
                "{} vs {}",
                got.to_degrees(),
                want.to_degrees()
            );
        }
        assert!(f.counters().zero_speed > 5000, "{:?}", f.counters());
    }

    #[test]
    fn given_a_ground_vehicle_cruising_straight_without_gps_when_it_looks_parked_then_its_speed_is_kept(
    ) {
        let mut f = ground();
        let level = at_rest(0.0, 0.0);
        for _ in 0..(20 * 50) {
            f.update(
                0.02,
                [0.0; 3],
                level,
                SpeedAid::Known {
                    speed_m_s: 6.0,
                    sigma_m_s: 0.1,
                },
            );
        }
        // Constant speed, no rotation, no vibration: an IMU cannot tell this from parked.
        for _ in 0..(60 * 50) {
            f.update(0.02, [0.0; 3], level, SpeedAid::Unknown);
        }
        let v = f.speed().unwrap();
        assert!((v.speed_m_s - 6.0).abs() < 0.1 && !v.still, "{v:?}");
        let c = f.counters();
        assert_eq!(c.zero_speed, 0, "{c:?}");
        assert!(c.zero_speed_refused > 2900, "{c:?}");
        assert!(f.attitude().unwrap().roll_rad.abs() < deg(0.05));
    }

    #[test]
    fn given_a_repeated_gps_speed_when_ground_then_it_is_fused_once_per_change() {
        let mut f = ground();
        for k in 0..(10 * 50) {
            // A 5 Hz receiver read at 50 Hz: each value ten times.
            let v = 2.0 + 0.01 * f64::from(k / 10 % 2);
            let force = [0.0, 0.3 * v, -GRAVITY_M_S2];
            f.update(
                0.02,
                [0.0, 0.0, 0.3],
                force,
                SpeedAid::Known {
                    speed_m_s: v,
                    sigma_m_s: 0.1,
                },
            );
        }
        // Turning from the start, it starts after `max_wait_for_quiet_s` (2 s):
        // the 40 changes of the last 8 s, not the 400 samples.
        let c = f.counters();
        assert!(c.speed_fused >= 39 && c.speed_fused <= 41, "{c:?}");
        let v = f.speed().unwrap();
        assert!((v.speed_m_s - 2.005).abs() < 0.05, "{v:?}");
    }

    #[test]
    fn given_bad_inputs_when_ground_then_nothing_panics_and_outputs_stay_finite() {
        let mut f = ground();
        for _ in 0..100 {
            f.update(0.02, [0.0; 3], at_rest(deg(3.0), 0.0), SpeedAid::Unknown);
        }
        let before = f.attitude().unwrap();
        assert_eq!(
            f.update(0.0, [0.0; 3], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(
            f.update(0.02, [f64::NAN, 0.0, 0.0], at_rest(0.0, 0.0), None),
            TiltStep::Invalid
        );
        assert_eq!(f.attitude().unwrap(), before);
        let nasty = [f64::NAN, f64::INFINITY, -1.0, 1e300, -1e300, 0.0];
        for (i, &a) in nasty.iter().enumerate() {
            for &b in &nasty {
                let aid = SpeedAid::Known {
                    speed_m_s: a,
                    sigma_m_s: b,
                };
                let dt = if i == 3 { 1e300 } else { 0.02 };
                f.update(dt, [0.1, -0.2, 0.3], [1.0, 2.0, -9.0], aid);
                f.update(0.02, [0.0; 3], [0.0; 3], aid);
                f.update(0.02, [10.0, -10.0, 30.0], [100.0, -100.0, 300.0], aid);
                let t = f.attitude().unwrap();
                let v = f.speed().unwrap();
                assert!(t.roll_rad.is_finite() && t.pitch_rad.is_finite());
                assert!(t.variance_rad2.is_finite() && t.variance_rad2 > 0.0);
                assert!(v.speed_m_s.is_finite() && v.variance_m2_s2.is_finite());
                assert!(v.variance_m2_s2 > 0.0);
            }
        }
        f.reset();
        assert!(f.attitude().is_none() && f.speed().is_none());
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
