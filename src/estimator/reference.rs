//! The yaw the models train on, and how good it is.
//!
//! With GPS healthy the autopilot's yaw is GPS-aided, but on ArduPilot it is
//! also the compass's: while the vehicle manoeuvres little, GPS velocity says
//! little about yaw and ATTITUDE keeps much of the compass's
//! heading-dependent error. A model trained on it learns that error back.
//! The compass-free yaws (the EKF-GSF's from GPS velocity and the IMU, and a
//! rover's course over ground while it drives straight) owe nothing to the
//! compass; where they are confident they check ATTITUDE.
//!
//! ATTITUDE's variance starts at a prior (about 1°²). In each 30° sector of
//! heading it is raised to what the confident compass-free yaws show it to
//! be off there: the mean of `(ψ_att − ψ_cf)² − σ²_cf` over the recent
//! comparisons in that sector. Where that has raised it, the reference is
//! the inverse-variance mean of ATTITUDE and every compass-free yaw at hand,
//! with its variance; elsewhere ATTITUDE at its prior with the rover's track
//! yaw only. EKF3's yaw and the GSF's both come from the same GPS velocity
//! where the compass is not in error: averaging them there adds the GSF's own
//! errors (its timing, its linearisation) and no information. The track yaw
//! also knows that the wheels do not slip sideways, which EKF3 does not use.
//! A sample whose reference σ is above `max_reference_sigma_deg` is not
//! trained on.

use serde::{Deserialize, Serialize};

use crate::estimator::angle;
use crate::estimator::config_check::{ConfigError, Section};
use crate::estimator::inertial::CompassFree;

/// The `[training]` section.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// A sample whose reference yaw is less certain than this is not trained on, degrees.
    pub max_reference_sigma_deg: f64,
    /// The autopilot's yaw σ with GPS healthy before anything has checked it, degrees.
    pub attitude_sigma_deg: f64,
    /// Whether the compass-free yaws (EKF-GSF, a rover's course) enter the reference.
    pub compass_free: bool,
    /// How much older GPS_RAW_INT's velocity is than the RAW_IMU it arrives
    /// with, ms: the GSF compares it with its own velocity that long ago.
    pub gps_velocity_delay_ms: f64,
}

impl Default for TrainingConfig {
    fn default() -> Self {
        TrainingConfig {
            max_reference_sigma_deg: 2.0,
            attitude_sigma_deg: 1.0,
            compass_free: true,
            gps_velocity_delay_ms: 0.0,
        }
    }
}

impl TrainingConfig {
    /// # Errors
    /// A value out of its range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let s = Section("training");
        s.check_range(
            "max_reference_sigma_deg",
            self.max_reference_sigma_deg,
            0.1,
            180.0,
        )?;
        s.check_range("attitude_sigma_deg", self.attitude_sigma_deg, 0.05, 30.0)?;
        s.check_range(
            "gps_velocity_delay_ms",
            self.gps_velocity_delay_ms,
            0.0,
            500.0,
        )?;
        Ok(())
    }
}

/// Heading sectors ATTITUDE's error is learned in.
const SECTORS: usize = 12;
/// A compass-free yaw checks ATTITUDE only when at least this certain: a
/// less certain one's own error would swamp a degree of ATTITUDE's.
const CONFIDENT_SIGMA_RAD: f64 = 6.0 * std::f64::consts::PI / 180.0;
/// Comparisons a sector's mean remembers (about).
const SECTOR_MEMORY: f64 = 100.0;
/// A single comparison counts at most this far (a glitch does not make a
/// sector's ATTITUDE unusable for long).
const MAX_EXCESS_RAD2: f64 =
    (20.0 * std::f64::consts::PI / 180.0) * (20.0 * std::f64::consts::PI / 180.0);

/// A reference yaw with its variance and what it was made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub yaw_rad: f64,
    pub variance_rad2: f64,
    /// ATTITUDE's variance as judged here.
    pub attitude_variance_rad2: f64,
    pub gsf_used: bool,
    pub course_used: bool,
    /// This reference less the rover's track yaw, where that is confident:
    /// the reference's error, as far as the track has not already taken its
    /// share of it, that owes nothing to the model.
    pub track_gap_rad: Option<f64>,
}

impl Reference {
    pub fn sigma_rad(&self) -> f64 {
        self.variance_rad2.sqrt()
    }
}

/// Per heading sector: the mean excess squared disagreement and its weight.
#[derive(Debug, Clone, Copy, Default)]
struct Sector {
    excess_rad2: f64,
    n: f64,
}

/// Combines ATTITUDE with the compass-free yaws (see the module docs).
#[derive(Debug, Clone)]
pub struct TrainingReference {
    cfg: TrainingConfig,
    sectors: [Sector; SECTORS],
}

impl TrainingReference {
    pub fn new(cfg: &TrainingConfig) -> Self {
        TrainingReference {
            cfg: cfg.clone(),
            sectors: [Sector::default(); SECTORS],
        }
    }

    fn prior_rad2(&self) -> f64 {
        self.cfg.attitude_sigma_deg.to_radians().powi(2)
    }

    /// ATTITUDE's variance at heading `yaw_rad`.
    pub fn attitude_variance_rad2(&self, yaw_rad: f64) -> f64 {
        let s = self.sectors[angle::sector(yaw_rad, SECTORS)];
        // Few comparisons say little: blend from the prior.
        let w = s.n / (s.n + 10.0);
        self.prior_rad2()
            .max(w * s.excess_rad2 + (1.0 - w) * self.prior_rad2())
    }

    /// The reference at one magnetometer sample: ATTITUDE's yaw there and the
    /// compass-free yaws carried to the same time.
    pub fn combine(&mut self, attitude_yaw_rad: f64, free: &CompassFree) -> Reference {
        let others: Vec<(f64, f64, bool)> = if self.cfg.compass_free {
            [(free.gsf, true), (free.course, false)]
                .into_iter()
                .filter_map(|(y, gsf)| {
                    y.filter(|y| {
                        y.yaw_rad.is_finite()
                            && y.variance_rad2.is_finite()
                            && y.variance_rad2 > 0.0
                    })
                    .map(|y| (y.yaw_rad, y.variance_rad2, gsf))
                })
                .collect()
        } else {
            Vec::new()
        };
        self.learn(attitude_yaw_rad, &others);
        let track = others
            .iter()
            .find(|o| !o.2 && o.1 <= CONFIDENT_SIGMA_RAD.powi(2))
            .map(|o| o.0);
        let att_var = self.attitude_variance_rad2(attitude_yaw_rad);
        let mut weight = 1.0 / att_var;
        let mut shift = 0.0;
        let (mut gsf_used, mut course_used) = (false, false);
        // ATTITUDE shown off in this sector (its variance above the prior by
        // more than a tenth): the compass-free yaws take their share.
        let shown_off = att_var > 1.1 * self.prior_rad2();
        // A rover's track is information EKF3 does not use (that the wheels
        // do not slip sideways): it always takes its share.
        for &(yaw, var, gsf) in others.iter().filter(|o| shown_off || !o.2) {
            let w = 1.0 / var;
            weight += w;
            shift += w * angle::diff(yaw, attitude_yaw_rad);
            if gsf {
                gsf_used = true;
            } else {
                course_used = true;
            }
        }
        let yaw_rad = angle::wrap_pi(attitude_yaw_rad + shift / weight);
        Reference {
            yaw_rad,
            variance_rad2: 1.0 / weight,
            attitude_variance_rad2: att_var,
            gsf_used,
            course_used,
            track_gap_rad: track.map(|k| angle::diff(yaw_rad, k)),
        }
    }

    /// Each confident compass-free yaw tells how far ATTITUDE is off in its sector.
    fn learn(&mut self, attitude_yaw_rad: f64, others: &[(f64, f64, bool)]) {
        let confident: Vec<(f64, f64)> = others
            .iter()
            .filter(|o| o.1 <= CONFIDENT_SIGMA_RAD.powi(2))
            .map(|o| (o.0, o.1))
            .collect();
        if confident.is_empty() {
            return;
        }
        // The confident ones together, as one yaw.
        let w: f64 = confident.iter().map(|o| 1.0 / o.1).sum();
        let mean = attitude_yaw_rad
            + confident
                .iter()
                .map(|o| angle::diff(o.0, attitude_yaw_rad) / o.1)
                .sum::<f64>()
                / w;
        let gap = angle::diff(attitude_yaw_rad, mean);
        // Unclamped below (down to minus the compass-free variance): a mean
        // of clamped excesses would find ATTITUDE off wherever the
        // compass-free yaw is noisy.
        let excess = (gap * gap - 1.0 / w).clamp(-1.0 / w, MAX_EXCESS_RAD2);
        let s = &mut self.sectors[angle::sector(attitude_yaw_rad, SECTORS)];
        s.n = (s.n + 1.0).min(SECTOR_MEMORY);
        s.excess_rad2 += (excess - s.excess_rad2) / s.n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::gyro_yaw::YawAt;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    fn free(gsf: Option<(f64, f64)>) -> CompassFree {
        CompassFree {
            gsf: gsf.map(|(y, s)| YawAt {
                t_s: 0.0,
                yaw_rad: deg(y),
                variance_rad2: deg(s).powi(2),
            }),
            course: None,
        }
    }

    #[test]
    fn given_attitude_alone_when_combined_then_it_is_the_reference_at_its_prior() {
        let mut r = TrainingReference::new(&TrainingConfig::default());
        let c = r.combine(deg(30.0), &free(None));
        assert_eq!(c.yaw_rad, deg(30.0));
        assert!((c.sigma_rad() - deg(1.0)).abs() < 1e-12);
        assert!(!c.gsf_used);
    }

    #[test]
    fn given_a_confident_gsf_that_disagrees_when_combined_then_attitude_counts_less_there() {
        let mut r = TrainingReference::new(&TrainingConfig::default());
        // ATTITUDE 6° off near 90°, the GSF right to 1°.
        let mut last = None;
        for _ in 0..200 {
            last = Some(r.combine(deg(96.0), &free(Some((90.0, 1.0)))));
        }
        let c = last.unwrap();
        assert!(
            c.attitude_variance_rad2.sqrt() > deg(5.0),
            "{}",
            c.attitude_variance_rad2.sqrt().to_degrees()
        );
        // 6° off at σ 5.7°, the GSF at 1°: 0.18° left of the 6°.
        assert!(angle::diff(c.yaw_rad, deg(90.0)).abs() < deg(0.25));
        assert!(c.sigma_rad() < deg(1.0));
        // In that sector without the GSF, ATTITUDE alone is above the threshold.
        let alone = r.combine(deg(96.0), &free(None));
        assert!(alone.sigma_rad() > deg(2.0));
        // Another sector is still at the prior.
        let other = r.combine(deg(-90.0), &free(None));
        assert!((other.sigma_rad() - deg(1.0)).abs() < 1e-9);
    }

    #[test]
    fn given_a_gsf_that_agrees_when_combined_then_attitude_stays_at_its_prior() {
        let mut r = TrainingReference::new(&TrainingConfig::default());
        for _ in 0..200 {
            r.combine(deg(10.0), &free(Some((10.5, 1.0))));
        }
        assert!((r.attitude_variance_rad2(deg(10.0)).sqrt() - deg(1.0)).abs() < 1e-9);
    }

    #[test]
    fn given_nonsense_compass_free_yaws_when_combined_then_they_are_left_out() {
        let mut r = TrainingReference::new(&TrainingConfig::default());
        let c = r.combine(deg(10.0), &free(Some((f64::NAN, 1.0))));
        assert_eq!(c.yaw_rad, deg(10.0));
        let c = r.combine(deg(10.0), &free(Some((20.0, f64::INFINITY))));
        assert_eq!(c.yaw_rad, deg(10.0));
    }

    #[test]
    fn given_a_confident_track_the_gap_is_what_is_left_of_attitudes_error_in_the_reference() {
        let mut r = TrainingReference::new(&TrainingConfig::default());
        // ATTITUDE 0.8° off, once: its sector stays at the prior (1°); the
        // rover's course right to 1°, so it takes half the reference.
        let c = r.combine(
            deg(30.8),
            &CompassFree {
                gsf: None,
                course: Some(YawAt {
                    t_s: 0.0,
                    yaw_rad: deg(30.0),
                    variance_rad2: deg(1.0).powi(2),
                }),
            },
        );
        assert!(c.course_used);
        assert!((c.yaw_rad - deg(30.4)).abs() < deg(0.01));
        // The model learns the reference: 0.4° of ATTITUDE's error is left in it.
        let gap = c.track_gap_rad.unwrap();
        assert!((gap - deg(0.4)).abs() < deg(0.01), "{}°", gap.to_degrees());
        // Without a track there is no gap to tell.
        assert_eq!(r.combine(deg(30.8), &free(None)).track_gap_rad, None);
    }
}
