//! What the IMU and the GPS velocity tell without the compass, kept in one
//! place for the core: the magnetometer's own time ([`mag_timing`]), our
//! roll and pitch ([`tilt`]) and whose to level the field with, the yaw the
//! gyro carries ([`gyro_yaw`]), and the compass-free yaws that check the
//! training reference ([`gsf_yaw`], [`course_yaw`]).
//!
//! Times are the core's clock, seconds. The IMU's own stamp is the time of
//! its gyro and accelerometer; the magnetometer's field is older than its
//! stamp by the delay estimated here.

use std::collections::VecDeque;

use crate::estimator::angle;
use crate::estimator::course_yaw::{earth_yaw_rate_rad_s, CourseSample, CourseYaw};
use crate::estimator::gsf_yaw::{GsfConfig, GsfYaw};
use crate::estimator::gyro_yaw::{GyroYaw, GyroYawConfig, YawAt};
use crate::estimator::mag_timing::{
    DelayConfig, DelayEstimate, DelayEstimator, DelayMode, MagFreshness, MagSample,
};
use crate::estimator::samples::{GpsReport, ImuSample, VehicleKind};
use crate::estimator::tilt::{
    self, CentripetalAid, SpeedAid, Tilt, TiltChoice, TiltConfig, TiltFilter,
    AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD, AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD,
};

/// How long our tilt is kept, to pair it with a magnetometer sample's time.
const TILT_HISTORY_S: f64 = 2.0;
/// A GPS speed older than this is no aid to the tilt.
const MAX_AID_AGE_S: f64 = 1.0;
/// A course yaw older than this is not offered for a magnetometer sample
/// (longer than a 1 Hz receiver's period; the gyro carries it meanwhile).
const MAX_COURSE_AGE_S: f64 = 1.5;
/// Without a velocity source the autopilot's roll and pitch drift apart from
/// the truth over about this long (3–4.4° after one to two minutes measured).
const AUTOPILOT_TILT_DEGRADE_S: f64 = 60.0;
/// Memory of the gap between the autopilot's tilt and ours without GPS, s:
/// EKF3's roll and pitch, unaided, move by a degree and more within seconds
/// of GPS loss in a turn; a drift must be seen that soon.
const OUTAGE_GAP_MEMORY_S: f64 = 3.0;
/// The increment the gyro may be asked for past its last sample (it
/// extrapolates with the last rate that far; see the gyro's own limit).
const MAX_CARRY_AHEAD_S: f64 = 0.5;
/// How far back the gyro's increments reach: past the oldest magnetometer
/// sample waiting for its attitude and the base track's anchor (moved up
/// every 20 s).
const GYRO_HISTORY_S: f64 = 40.0;
/// The autopilot's tilt counts as drifted once it is this far (RMS per
/// axis) beyond how far ours was from it with GPS and beyond our own σ: at
/// an inclination of 60° and more, half a degree of tilt is a degree
/// of heading.
const MIN_SHOWN_DRIFT_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// Speed assumed for the centripetal error of our unaided tilt in a turn
/// when GPS never gave one, m/s.
const UNAIDED_SPEED_M_S: f64 = 5.0;
/// Memory of how far our tilt was from the autopilot's GPS-aided one, s.
const OWN_TILT_CHECK_S: f64 = 120.0;
/// Memory of how far the field levelled with each tilt is from its
/// inclination with GPS, s: long enough for a turning vehicle to show both
/// axes of a tilt error (the inclination sees only the one about magnetic
/// east), short enough to follow a braking or a turn.
const FIELD_TILT_MEMORY_S: f64 = 5.0;
/// A delay not known, for a compass read more slowly than RAW_IMU is sent,
/// is anywhere up to this, s: ArduPilot's 10 Hz compass reaches RAW_IMU
/// 40–130 ms late (measured in its simulator).
const UNKNOWN_DELAY_MAX_S: f64 = 0.15;
/// The share of repeated vectors that shows a compass read more slowly
/// than RAW_IMU is sent (ArduPilot's: 43–68 %).
const SLOW_COMPASS_REPEATS: f64 = 0.25;
/// The least σ the autopilot's GPS-aided roll and pitch are taken to have.
const MIN_AIDED_TILT_SIGMA_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;

/// The compass-free yaws at one time, each with its variance.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CompassFree {
    pub gsf: Option<YawAt>,
    pub course: Option<YawAt>,
}

/// The IMU-fed estimators.
#[derive(Debug, Clone)]
pub struct Inertial {
    vehicle: VehicleKind,
    tilt: TiltFilter,
    /// (time, our tilt, how far an unexplained centripetal acceleration
    /// may tilt it then as a variance).
    tilt_history: VecDeque<(f64, Tilt, f64)>,
    gyro: GyroYaw,
    gsf: GsfYaw,
    course: CourseYaw,
    course_yaw: Option<YawAt>,
    freshness: MagFreshness,
    delay: DelayEstimator,
    last_imu_s: Option<f64>,
    /// The last GPS ground speed while GPS was healthy: (time, m/s).
    speed: Option<(f64, f64)>,
    /// Since when GPS has not been healthy.
    lost_since_s: Option<f64>,
    /// Mean square of our tilt's distance from the autopilot's while GPS was
    /// healthy (the autopilot's is then within a few tenths of a degree):
    /// how good ours really is, braking and turning included, rad².
    own_tilt_ms_rad2: Option<f64>,
    /// The same without GPS: what it grew to says how far the autopilot's drifted.
    outage_gap_ms_rad2: Option<f64>,
    /// Without GPS, the mean squares of the field's inclination offset from
    /// what was normal with GPS, levelled with our tilt and with the
    /// autopilot's, rad², and the time of the last.
    field_tilt_ms: Option<(f64, f64, f64)>,
    /// GPS is lost to us but not to the autopilot.
    autopilot_aided: bool,
    /// The earth-frame yaw rate of the last IMU sample, rad/s.
    yaw_rate_rad_s: Option<f64>,
}

impl Inertial {
    /// `mag_delay_s`: a fixed magnetometer delay, or `None` to estimate it;
    /// `gps_velocity_delay_s`: how much older GPS velocity is than the IMU
    /// sample it arrives with.
    pub fn new(mag_delay_s: Option<f64>, gps_velocity_delay_s: f64) -> Self {
        let mode = match mag_delay_s {
            Some(d) if d.is_finite() && d >= 0.0 => DelayMode::Fixed(d),
            _ => DelayMode::Estimate,
        };
        Inertial {
            vehicle: VehicleKind::Other,
            tilt: TiltFilter::default(),
            tilt_history: VecDeque::new(),
            gyro: GyroYaw::new(GyroYawConfig {
                history_s: GYRO_HISTORY_S,
                ..GyroYawConfig::default()
            }),
            gsf: GsfYaw::new(GsfConfig {
                gps_delay_s: gps_velocity_delay_s,
                ..GsfConfig::default()
            }),
            course: CourseYaw::default(),
            course_yaw: None,
            freshness: MagFreshness::default(),
            // A lag is believed only when the sums single it out to 5 ms:
            // on the simulated copter, whose compass error follows the
            // battery current and so the manoeuvres, a looser bound took a
            // 27 ms lag for a field without any.
            delay: DelayEstimator::new(DelayConfig {
                mode,
                max_sigma_s: 0.005,
                ..DelayConfig::default()
            }),
            last_imu_s: None,
            speed: None,
            lost_since_s: None,
            own_tilt_ms_rad2: None,
            outage_gap_ms_rad2: None,
            field_tilt_ms: None,
            autopilot_aided: false,
            yaw_rate_rad_s: None,
        }
    }

    /// A rover's tilt filter also carries its speed, so that a turn's
    /// sideways force is told from a tilt without GPS too.
    pub fn set_vehicle(&mut self, vehicle: VehicleKind) {
        if vehicle == VehicleKind::Ground && self.vehicle != VehicleKind::Ground {
            self.tilt = TiltFilter::new(TiltConfig::ground());
        }
        self.vehicle = vehicle;
    }

    pub fn vehicle(&self) -> VehicleKind {
        self.vehicle
    }

    /// GPS became healthy, or stopped being healthy, at `t_s`.
    /// `autopilot_aided`: the autopilot still has its GPS (an outage forced
    /// on a recording), so its tilt does not degrade.
    pub fn set_gps_healthy(&mut self, t_s: f64, healthy: bool, autopilot_aided: bool) {
        self.autopilot_aided = !healthy && autopilot_aided;
        match (healthy, self.lost_since_s) {
            (true, _) => {
                self.lost_since_s = None;
                self.outage_gap_ms_rad2 = None;
                self.field_tilt_ms = None;
            }
            (false, None) => self.lost_since_s = Some(t_s),
            (false, Some(_)) => {}
        }
    }

    fn gps_healthy(&self) -> bool {
        self.lost_since_s.is_none()
    }

    /// One IMU sample at `t_s`; `autopilot_tilt`: the autopilot's roll and
    /// pitch now, if known.
    pub fn on_imu(&mut self, t_s: f64, imu: &ImuSample, autopilot_tilt: Option<(f64, f64)>) {
        if !t_s.is_finite() {
            return;
        }
        let dt = match self.last_imu_s {
            Some(t0) if t_s <= t0 => return,
            Some(t0) => Some(t_s - t0),
            None => None,
        };
        self.last_imu_s = Some(t_s);
        let aid = self
            .speed
            .filter(|&(ts, _)| self.gps_healthy() && t_s - ts <= MAX_AID_AGE_S)
            .filter(|_| self.vehicle.moves_where_it_points())
            .map(|(_, v)| CentripetalAid { speed_m_s: v });
        if let Some(dt) = dt {
            self.tilt.update(
                dt,
                imu.gyro_rad_s,
                imu.specific_force_m_s2,
                SpeedAid::from(aid),
            );
        }
        if let Some(t) = self.tilt.attitude() {
            let rate = norm(imu.gyro_rad_s);
            // A turn's force the filter cannot explain: none with a speed
            // aid; a ground filter's own speed state explains it to within
            // that speed's σ; otherwise an assumed speed.
            let unexplained_speed = if aid.is_some() {
                0.0
            } else if let Some(v) = self.tilt.speed() {
                v.variance_m2_s2.max(0.0).sqrt()
            } else {
                self.speed
                    .map_or(UNAIDED_SPEED_M_S, |s| s.1.max(UNAIDED_SPEED_M_S))
            };
            let turning = (rate * unexplained_speed / tilt::GRAVITY_M_S2)
                .atan()
                .powi(2);
            let own_variance = t.variance_rad2.max(turning);
            if let (Some((r, p)), Some(dt)) = (autopilot_tilt, dt) {
                // Per axis, as the tilt's variance is.
                let gap2 = 0.5 * (angle::diff(t.roll_rad, r).powi(2) + (t.pitch_rad - p).powi(2));
                // With GPS the gap is how far ours is from a good tilt.
                // Without it, what ours cannot explain by its own variance
                // is the autopilot's drift (the ground filter's tilt without
                // GPS on the simulated car loop: 0.35–0.55° per axis at a
                // claimed 0.55–0.65°); the mean starts from where it was
                // with GPS: one sample is no evidence of a drift.
                let (ms, memory_s, start, gap2) = if self.gps_healthy() {
                    (&mut self.own_tilt_ms_rad2, OWN_TILT_CHECK_S, gap2, gap2)
                } else {
                    let start = self.own_tilt_ms_rad2.unwrap_or(gap2);
                    let excess = (gap2 - own_variance).max(0.0);
                    (
                        &mut self.outage_gap_ms_rad2,
                        OUTAGE_GAP_MEMORY_S,
                        start,
                        excess,
                    )
                };
                if gap2.is_finite() {
                    let w = (dt / memory_s).min(1.0);
                    let ms = ms.get_or_insert(start);
                    *ms += w * (gap2 - *ms);
                }
            }
            self.tilt_history.push_back((t_s, t, turning));
            while self
                .tilt_history
                .front()
                .is_some_and(|&(t0, _, _)| t_s - t0 > TILT_HISTORY_S)
            {
                self.tilt_history.pop_front();
            }
        }
        // The gyro is projected on the yaw axis with the tilt trusted now.
        let Some(choice) = self.tilt_choice(t_s, autopilot_tilt.unwrap_or((f64::NAN, f64::NAN)))
        else {
            return;
        };
        let (roll, pitch) = (choice.roll_rad, choice.pitch_rad);
        self.gyro.propagate(t_s, imu.gyro_rad_s, roll, pitch);
        if let Some(dt) = dt {
            self.gsf
                .predict(dt, imu.gyro_rad_s, imu.specific_force_m_s2, roll, pitch);
        }
        self.yaw_rate_rad_s = earth_yaw_rate_rad_s(imu.gyro_rad_s, roll, pitch);
        if let Some(rate) = self.yaw_rate_rad_s {
            self.course.push_yaw_rate(t_s, rate);
        }
        if let Some(yaw) = self.gyro.integrated_yaw_rad() {
            self.delay.observe_reference(t_s, yaw);
        }
    }

    /// One GPS report at `t_s`; its velocity is used while GPS is healthy.
    /// `reference_yaw_rad`: a yaw right to within tens of degrees (the
    /// autopilot's), against which a reversing rover's course is refused.
    pub fn on_gps(&mut self, t_s: f64, r: &GpsReport, reference_yaw_rad: Option<f64>) {
        if !self.gps_healthy() {
            return;
        }
        let Some(speed) = r.speed_m_s.filter(|v| v.is_finite() && *v >= 0.0) else {
            return;
        };
        self.speed = Some((t_s, speed));
        let Some(course) = r.course_rad.filter(|c| c.is_finite()) else {
            return;
        };
        let (s, c) = course.sin_cos();
        self.gsf
            .fuse_velocity([speed * c, speed * s], r.vel_acc_m_s.unwrap_or(f64::NAN));
        if self.vehicle == VehicleKind::Ground {
            if let Some(reference) = reference_yaw_rad {
                let sample = CourseSample {
                    speed_m_s: speed,
                    course_rad: course,
                    speed_accuracy_m_s: r.vel_acc_m_s,
                };
                // A refused course leaves the gyro's carry of the yaw.
                let _ = self.course.update(t_s, sample, reference);
                self.course_yaw = self
                    .course
                    .yaw()
                    .zip(self.course.yaw_time_s())
                    .map(|(e, t)| YawAt {
                        t_s: t,
                        yaw_rad: e.yaw_rad,
                        variance_rad2: e.variance_rad2,
                    });
            }
        }
    }

    /// The σ of the autopilot's roll and pitch: small with GPS; without it
    /// as far as it has drifted from ours beyond how far ours was from it
    /// with GPS, and never more than it can drift in the time since GPS was
    /// lost (degrees over the first minute).
    pub fn autopilot_tilt_sigma_rad(&self, t_s: f64) -> f64 {
        let aided = self.aided_tilt_sigma_rad();
        let Some(t0) = self.lost_since_s.filter(|_| !self.autopilot_aided) else {
            return aided;
        };
        let degraded = ((t_s - t0) / AUTOPILOT_TILT_DEGRADE_S).clamp(0.0, 1.0);
        let most = aided.hypot(AUTOPILOT_TILT_SIGMA_WITHOUT_GPS_RAD * degraded);
        // The gap the field puts on our tilt is not the autopilot's drift;
        // what it puts on the autopilot's is.
        let field = self.field_tilt_evidence_rad2();
        let excess = self.outage_gap_ms_rad2.unwrap_or(0.0)
            - self.own_tilt_ms_rad2.unwrap_or(0.0)
            - field.max(0.0);
        let drift = if excess > MIN_SHOWN_DRIFT_RAD.powi(2) {
            excess.sqrt()
        } else {
            0.0
        };
        let shown = aided.hypot(drift).max((-field).max(0.0).sqrt());
        if shown.is_finite() {
            shown.min(most)
        } else {
            most
        }
    }

    /// The σ of the autopilot's GPS-aided roll and pitch: the prior
    /// `AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD`, or less where ours was shown
    /// nearer it than that with GPS (the two filters' distance bounds what
    /// is not common to them; what is common, an accelerometer's bias, stays
    /// the same without GPS and the model has learned it), at least
    /// `MIN_AIDED_TILT_SIGMA_RAD`.
    fn aided_tilt_sigma_rad(&self) -> f64 {
        let shown = self
            .own_tilt_ms_rad2
            .filter(|v| v.is_finite())
            .map_or(f64::INFINITY, |v| v.max(0.0).sqrt());
        AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD
            .min(shown)
            .max(MIN_AIDED_TILT_SIGMA_RAD)
    }

    /// Our roll and pitch nearest `t_s` in the recent history, rad.
    pub fn own_roll_pitch(&self, t_s: f64) -> Option<(f64, f64)> {
        self.own_tilt_at(t_s).map(|t| (t.roll_rad, t.pitch_rad))
    }

    /// Our tilt nearest `t_s` in the recent history, its variance at least
    /// what an unexplained turn could do to it then.
    fn own_tilt_at(&self, t_s: f64) -> Option<Tilt> {
        self.tilt_history
            .iter()
            .min_by(|a, b| (a.0 - t_s).abs().total_cmp(&(b.0 - t_s).abs()))
            .filter(|(t, _, _)| (t - t_s).abs() <= TILT_HISTORY_S)
            .map(|&(_, t, turning)| Tilt {
                variance_rad2: t.variance_rad2.max(turning),
                ..t
            })
    }

    /// The field at `t_s` levelled with our tilt and with the autopilot's:
    /// how far each one's inclination is from what was normal with GPS
    /// (`None` where not known), rad. Only without GPS: a tilt error about
    /// magnetic east turns the levelled field's inclination by as much, so
    /// the magnetometer tells which of two disagreeing tilts is off.
    pub fn observe_field_inclination(
        &mut self,
        t_s: f64,
        own_rad: Option<f64>,
        autopilot_rad: Option<f64>,
    ) {
        if self.gps_healthy() || !t_s.is_finite() {
            return;
        }
        let (Some(own), Some(ap)) = (own_rad, autopilot_rad) else {
            return;
        };
        if !(own.is_finite() && ap.is_finite()) {
            return;
        }
        let (o2, a2) = (own * own, ap * ap);
        let (mo, ma, t0) = self.field_tilt_ms.unwrap_or((o2, a2, t_s));
        let w = ((t_s - t0).max(0.0) / FIELD_TILT_MEMORY_S).min(1.0);
        self.field_tilt_ms = Some((mo + w * (o2 - mo), ma + w * (a2 - ma), t_s));
    }

    /// How much more the field disagrees with our tilt than with the
    /// autopilot's (positive) or the other way (negative), as a tilt
    /// variance per axis, rad²: what the two share (the field's own
    /// scatter, a calibration's residual) cancels.
    fn field_tilt_evidence_rad2(&self) -> f64 {
        self.field_tilt_ms.map_or(0.0, |(o, a, _)| o - a)
    }

    /// Whose roll and pitch to level the field with at `t_s`: the
    /// autopilot's (`autopilot`) while GPS is healthy; without it ours or the
    /// autopilot's, whichever is more certain then. Ours is taken to be no
    /// better than it was against the autopilot's GPS-aided tilt.
    pub fn tilt_choice(&self, t_s: f64, autopilot: (f64, f64)) -> Option<TiltChoice> {
        let sigma_ap = self.autopilot_tilt_sigma_rad(t_s);
        let field = self.field_tilt_evidence_rad2().max(0.0);
        let own = self.own_tilt_at(t_s).map(|t| Tilt {
            variance_rad2: t
                .variance_rad2
                .max(self.own_tilt_ms_rad2.unwrap_or(0.0))
                .max(field),
            ..t
        });
        let ap_ok = autopilot.0.is_finite() && autopilot.1.is_finite();
        if self.gps_healthy() && ap_ok {
            return tilt::choose(None, autopilot, sigma_ap);
        }
        tilt::choose(own, autopilot, sigma_ap)
    }

    /// The variance a tilt choice adds to a heading beyond what training
    /// saw (levelled with the autopilot's GPS-aided tilt, of the σ
    /// `aided_tilt_sigma_rad` gives): the model's own variance already
    /// holds that much. `magnetic_heading_rad` and `inclination_rad` where
    /// the vehicle is.
    pub fn tilt_heading_variance_rad2(
        &self,
        choice: &TiltChoice,
        magnetic_heading_rad: f64,
        inclination_rad: f64,
    ) -> f64 {
        let sigma = |s| {
            tilt::heading_sigma_from_tilt(
                s,
                choice.roll_rad,
                choice.pitch_rad,
                magnetic_heading_rad,
                inclination_rad,
            )
        };
        let extra = sigma(choice.sigma_rad).powi(2) - sigma(self.aided_tilt_sigma_rad()).powi(2);
        if extra.is_finite() {
            extra.max(0.0)
        } else {
            0.0
        }
    }

    /// Whether a magnetometer vector stamped `stamp_s` is a new sample.
    pub fn classify_mag(&mut self, stamp_s: f64, field: [f64; 3]) -> MagSample {
        self.freshness.classify(stamp_s, field)
    }

    /// When the field of a fresh sample stamped `stamp_s` was measured: its
    /// stamp less the delay (a provisional one once the turns point at it,
    /// none while it is unknown).
    pub fn mag_time_s(&self, stamp_s: f64) -> f64 {
        stamp_s - self.mag_delay_in_use_s()
    }

    /// The delay in use, s.
    fn mag_delay_in_use_s(&self) -> f64 {
        self.delay_in_use().map_or(0.0, |(d, _)| d)
    }

    /// The delay in use, s, and the mean square of its error, s²; `None`
    /// while it is unknown. A provisional estimate is used on ground
    /// vehicles only: an aircraft banks with every change of its turn rate,
    /// and the tilt's heading error then leaks into the lag (27 ± 6 ms found
    /// on the simulated copter survey, whose field is on time).
    fn delay_in_use(&self) -> Option<(f64, f64)> {
        match self.delay.estimate() {
            DelayEstimate::Fixed { delay_s } => Some((delay_s, 0.0)),
            DelayEstimate::Estimated {
                delay_s, sigma_s, ..
            } => Some((delay_s, sigma_s * sigma_s)),
            DelayEstimate::Provisional {
                delay_s, sigma_s, ..
            } if self.vehicle == VehicleKind::Ground => Some((delay_s, sigma_s * sigma_s)),
            DelayEstimate::Provisional { .. } | DelayEstimate::Unknown(_) => None,
        }
    }

    /// The levelled heading of a fresh sample at its stamp, for the delay estimate.
    pub fn observe_mag_heading(&mut self, stamp_s: f64, heading_rad: f64) {
        self.delay.observe_mag(stamp_s, heading_rad);
    }

    pub fn mag_delay(&self) -> DelayEstimate {
        self.delay.estimate()
    }

    /// The delay in use, ms (0 while it is not known and none is configured).
    pub fn mag_delay_ms(&self) -> f64 {
        self.mag_delay_in_use_s() * 1e3
    }

    /// The earth-frame yaw rate of the last IMU sample, rad/s.
    pub fn yaw_rate_rad_s(&self) -> Option<f64> {
        self.yaw_rate_rad_s.filter(|r| r.is_finite())
    }

    /// How uncertain the field's time is, as the mean square of the error
    /// in the delay in use, s²: none for a configured delay; an estimate's
    /// variance where one is in use; without one, none for a compass read
    /// as often as RAW_IMU is sent, and for one read more slowly (its
    /// vectors repeat) any delay up to `UNKNOWN_DELAY_MAX_S`, uniformly.
    pub fn mag_delay_variance_s2(&self) -> f64 {
        match self.delay_in_use() {
            Some((_, variance_s2)) => variance_s2,
            None if self.compass_slower_than_messages() => {
                UNKNOWN_DELAY_MAX_S * UNKNOWN_DELAY_MAX_S / 3.0
            }
            None => 0.0,
        }
    }

    /// Whether the compass is read more slowly than RAW_IMU is sent: a
    /// share of its vectors repeat the one before (not counting a still
    /// vehicle's held field).
    fn compass_slower_than_messages(&self) -> bool {
        let c = self.freshness.counters();
        let seen = c.fresh + c.repeat;
        seen > 0 && c.repeat as f64 >= SLOW_COMPASS_REPEATS * seen as f64
    }

    /// The compass's own update rate, Hz.
    pub fn mag_rate_hz(&self) -> Option<f64> {
        self.freshness.rate_hz()
    }

    /// A reference yaw at `t_s` the gyro learns its bias and scale from:
    /// only while it is independent of what we send (GPS healthy).
    pub fn learn_gyro(&mut self, t_s: f64, yaw_rad: f64, variance_rad2: f64) {
        if self.gps_healthy() {
            self.gyro.observe_reference(t_s, yaw_rad, variance_rad2);
        }
    }

    /// Without GPS, our own compensated heading at `t_s` keeps the gyro's
    /// bias in check: it owes nothing to the gyro, and the autopilot that
    /// follows what we send does not enter it.
    pub fn check_gyro_with_heading(&mut self, t_s: f64, yaw_rad: f64, variance_rad2: f64) {
        if !self.gps_healthy() {
            self.gyro.observe_reference(t_s, yaw_rad, variance_rad2);
        }
    }

    /// A yaw known at `anchor.t_s` carried by the gyro to `t_s` (at most a
    /// little past the last gyro sample); `None` where the gyro does not
    /// reach.
    pub fn carry(&self, anchor: YawAt, t_s: f64) -> Option<YawAt> {
        let last = self.gyro.last_time_s()?;
        self.gyro
            .carry(anchor, t_s.min(last + MAX_CARRY_AHEAD_S))
            .map(|y| YawAt { t_s, ..y })
    }

    /// The gyro's yaw change from `t0_s` to `t1_s`, within its history.
    pub fn gyro_increment(&self, t0_s: f64, t1_s: f64) -> Option<f64> {
        self.gyro.increment(t0_s, t1_s).map(|i| i.yaw_rad)
    }

    /// What a constant drift does not explain of the gyro's yaw carried to
    /// `t_s`, as a heading fusion of time constant `tau_s` sees it, rad²
    /// (see [`GyroYaw::fused_wander_variance`]).
    pub fn gyro_fused_wander_variance(&self, t_s: f64, tau_s: f64) -> Option<f64> {
        self.gyro.fused_wander_variance(t_s, tau_s)
    }

    /// The compass-free yaws carried to `t_s`.
    pub fn compass_free_at(&self, t_s: f64) -> CompassFree {
        let at = |y: YawAt| {
            self.gyro.increment(y.t_s, t_s).map(|inc| YawAt {
                t_s,
                yaw_rad: angle::wrap_pi(y.yaw_rad + inc.yaw_rad),
                variance_rad2: y.variance_rad2 + inc.variance_rad2,
            })
        };
        let gsf = self.gyro.last_time_s().and_then(|t_imu| {
            let e = self.gsf.yaw()?;
            at(YawAt {
                t_s: t_imu,
                yaw_rad: e.yaw_rad,
                variance_rad2: e.variance_rad2,
            })
        });
        let course = self
            .course_yaw
            .filter(|c| (t_s - c.t_s).abs() <= MAX_COURSE_AGE_S)
            .and_then(at);
        CompassFree { gsf, course }
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu_at_rest() -> ImuSample {
        ImuSample {
            boot_s: None,
            gyro_rad_s: [0.0, 0.0, 0.01],
            specific_force_m_s2: [0.0, 0.0, -tilt::GRAVITY_M_S2],
        }
    }

    #[test]
    fn given_gps_lost_when_our_heading_holds_still_then_the_gyros_bias_is_learned_from_it_and_not_before(
    ) {
        // At rest, the gyro reads 0.01 rad/s: all of it bias.
        let mut i = Inertial::new(None, 0.0);
        let mut t = 0.0;
        let mut run = |i: &mut Inertial, until: f64| {
            while t < until {
                t += 0.04;
                i.on_imu(t, &imu_at_rest(), Some((0.0, 0.0)));
                if (t % 1.0) < 0.04 {
                    i.check_gyro_with_heading(t, 0.0, 1e-4);
                }
            }
        };
        run(&mut i, 60.0);
        assert!(i.gyro.bias_rad_s().abs() < 1e-6, "{}", i.gyro.bias_rad_s());
        i.set_gps_healthy(60.0, false, false);
        run(&mut i, 300.0);
        let b = i.gyro.bias_rad_s();
        assert!((b - 0.01).abs() < 1e-3, "{b}");
    }

    #[test]
    fn given_gps_lost_when_the_autopilots_tilt_drifts_from_ours_then_ours_is_chosen() {
        let mut i = Inertial::new(None, 0.0);
        for k in 0..300 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        let with_gps = i.tilt_choice(12.0, (0.0, 0.0)).unwrap();
        assert_eq!(with_gps.source, tilt::TiltSource::Autopilot);
        i.set_gps_healthy(12.0, false, false);
        // Without GPS the autopilot's roll walks 4° away while the vehicle sits level.
        let drift = |t: f64| (4.0 * ((t - 12.0) / 60.0).min(1.0)).to_radians();
        for k in 300..2000 {
            let t = f64::from(k) * 0.04;
            i.on_imu(t, &imu_at_rest(), Some((drift(t), 0.0)));
        }
        let early = i.tilt_choice(14.0, (drift(14.0), 0.0)).unwrap();
        assert_eq!(early.source, tilt::TiltSource::Autopilot, "{early:?}");
        let later = i.tilt_choice(80.0, (drift(80.0), 0.0)).unwrap();
        assert_eq!(later.source, tilt::TiltSource::Own, "{later:?}");
        assert!(i.autopilot_tilt_sigma_rad(80.0) > 1.5_f64.to_radians());
    }

    #[test]
    fn given_gps_lost_when_ours_drifts_and_the_field_agrees_with_the_autopilot_then_the_autopilots_is_kept(
    ) {
        let mut i = Inertial::new(None, 0.0);
        for k in 0..300 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        i.set_gps_healthy(12.0, false, false);
        // The same 4° gap as above, but the field levelled with our tilt is
        // off by it and levelled with the autopilot's is not: ours is off.
        let gap = |t: f64| (4.0 * ((t - 12.0) / 60.0).min(1.0)).to_radians();
        for k in 300..2000 {
            let t = f64::from(k) * 0.04;
            i.on_imu(t, &imu_at_rest(), Some((gap(t), 0.0)));
            if k % 2 == 0 {
                i.observe_field_inclination(t, Some(gap(t)), Some(0.0));
            }
        }
        let c = i.tilt_choice(80.0, (gap(80.0), 0.0)).unwrap();
        assert_eq!(c.source, tilt::TiltSource::Autopilot, "{c:?}");
        assert!(i.autopilot_tilt_sigma_rad(80.0) < 0.5_f64.to_radians());
        // And the other way: the field sides with ours, the autopilot's is
        // taken to be at least as far off as the field shows.
        let mut j = Inertial::new(None, 0.0);
        for k in 0..300 {
            j.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        j.set_gps_healthy(12.0, false, false);
        for k in 300..2000 {
            let t = f64::from(k) * 0.04;
            j.on_imu(t, &imu_at_rest(), Some((gap(t), 0.0)));
            if k % 2 == 0 {
                j.observe_field_inclination(t, Some(0.0), Some(gap(t)));
            }
        }
        let c = j.tilt_choice(80.0, (gap(80.0), 0.0)).unwrap();
        assert_eq!(c.source, tilt::TiltSource::Own, "{c:?}");
        assert!(j.autopilot_tilt_sigma_rad(80.0) > 3.5_f64.to_radians());
    }

    #[test]
    fn given_gps_lost_when_the_autopilots_tilt_agrees_with_ours_then_it_is_kept() {
        let mut i = Inertial::new(None, 0.0);
        for k in 0..300 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        i.set_gps_healthy(12.0, false, false);
        for k in 300..2000 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        assert!(i.autopilot_tilt_sigma_rad(80.0) < 0.5_f64.to_radians());
    }

    /// At rest with GPS, the autopilot's roll `roll_deg` off ours: its
    /// GPS-aided σ then, degrees.
    fn aided_sigma_with_the_autopilot_off_by(roll_deg: f64) -> f64 {
        let mut i = Inertial::new(None, 0.0);
        for k in 0..3000 {
            i.on_imu(
                f64::from(k) * 0.04,
                &imu_at_rest(),
                Some((roll_deg.to_radians(), 0.0)),
            );
        }
        i.autopilot_tilt_sigma_rad(120.0).to_degrees()
    }

    #[test]
    fn given_ours_near_the_autopilots_tilt_with_gps_then_its_aided_sigma_is_no_more_than_their_distance(
    ) {
        // 0.1° in roll, none in pitch: 0.07° per axis.
        let near = aided_sigma_with_the_autopilot_off_by(0.1);
        assert!((near - 0.1 / 2f64.sqrt()).abs() < 0.01, "{near}°");
        // Farther apart than the prior: the prior.
        let far = aided_sigma_with_the_autopilot_off_by(2.0);
        assert!(
            (far - AUTOPILOT_TILT_SIGMA_WITH_GPS_RAD.to_degrees()).abs() < 1e-9,
            "{far}°"
        );
    }

    #[test]
    fn given_an_outage_forced_on_a_recording_when_the_tilts_part_then_the_autopilots_stays_trusted()
    {
        let mut i = Inertial::new(None, 0.0);
        for k in 0..300 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        let aided = i.autopilot_tilt_sigma_rad(12.0);
        // The recording's autopilot still had GPS: a gap is ours to explain.
        i.set_gps_healthy(12.0, false, true);
        for k in 300..2000 {
            i.on_imu(
                f64::from(k) * 0.04,
                &imu_at_rest(),
                Some((3f64.to_radians(), 0.0)),
            );
        }
        assert_eq!(i.autopilot_tilt_sigma_rad(80.0), aided);
    }

    #[test]
    fn given_a_rover_turning_without_gps_when_its_tilt_filter_knows_the_speed_then_ours_is_chosen_over_a_drifting_autopilot(
    ) {
        let mut i = Inertial::new(None, 0.0);
        i.set_vehicle(VehicleKind::Ground);
        // Turning on the spot: a yaw rate an assumed 5 m/s would make a
        // 3° centripetal tilt error of, but the filter's speed is near 0.
        let turning = ImuSample {
            gyro_rad_s: [0.0, 0.0, 0.1],
            ..imu_at_rest()
        };
        let standing = GpsReport {
            boot_s: None,
            fix_type: 3,
            satellites: Some(12),
            hdop: Some(0.8),
            h_acc_m: None,
            vel_acc_m_s: Some(0.2),
            speed_m_s: Some(0.0),
            course_rad: None,
            lat_deg: 48.0,
            lon_deg: 11.0,
            alt_m: 500.0,
        };
        for k in 0..300 {
            let t = f64::from(k) * 0.04;
            i.on_imu(t, &turning, Some((0.0, 0.0)));
            if k % 5 == 0 {
                i.on_gps(t, &standing, Some(0.0));
            }
        }
        i.set_gps_healthy(12.0, false, false);
        let drift = |t: f64| (4.0 * ((t - 12.0) / 60.0).min(1.0)).to_radians();
        for k in 300..2000 {
            let t = f64::from(k) * 0.04;
            i.on_imu(t, &turning, Some((drift(t), 0.0)));
        }
        let c = i.tilt_choice(80.0, (drift(80.0), 0.0)).unwrap();
        assert_eq!(c.source, tilt::TiltSource::Own, "{c:?}");
        assert!(c.sigma_rad < 1f64.to_radians(), "{c:?}");
        assert!(c.roll_rad.abs() < 0.5f64.to_radians(), "{c:?}");
    }

    #[test]
    fn given_a_gyro_turning_when_carrying_a_yaw_then_it_moves_with_the_turn() {
        let mut i = Inertial::new(Some(0.05), 0.0);
        for k in 0..=100 {
            i.on_imu(f64::from(k) * 0.04, &imu_at_rest(), Some((0.0, 0.0)));
        }
        let anchor = YawAt {
            t_s: 1.0,
            yaw_rad: 0.5,
            variance_rad2: 0.0,
        };
        let y = i.carry(anchor, 3.0).unwrap();
        assert!((y.yaw_rad - 0.52).abs() < 1e-6, "{}", y.yaw_rad);
        assert!(y.variance_rad2 > 0.0);
        assert!((i.mag_time_s(10.0) - 9.95).abs() < 1e-12);
        assert!(
            i.carry(anchor, 30.0).is_some(),
            "clamped to the gyro's reach"
        );
    }

    #[test]
    fn given_non_finite_or_backward_times_when_fed_then_nothing_panics() {
        let mut i = Inertial::new(None, 0.0);
        i.on_imu(f64::NAN, &imu_at_rest(), None);
        i.on_imu(1.0, &imu_at_rest(), None);
        i.on_imu(0.5, &imu_at_rest(), Some((f64::NAN, 0.0)));
        let bad = ImuSample {
            boot_s: None,
            gyro_rad_s: [f64::INFINITY, 0.0, 0.0],
            specific_force_m_s2: [f64::NAN; 3],
        };
        i.on_imu(2.0, &bad, None);
        assert_eq!(i.compass_free_at(2.0), CompassFree::default());
    }
}
