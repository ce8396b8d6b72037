//! Magnetic anomalies: a field whose magnitude or
//! inclination departs from the World Magnetic Model, and from what was
//! learned while GPS was healthy, by more than a margin (a steel bridge,
//! another vehicle, a power line).
//!
//! # What is compared
//! The measured field, corrected by the model's calibration where it has
//! one (`B = S⁻¹(m − h − c·I)`, else the raw field), levelled with roll and
//! pitch, against the WMM at the vehicle:
//!
//! ```text
//! r_F = |B| / F_wmm − 1          relative magnitude error
//! r_I = I(B) − I_wmm             inclination error, rad
//! ```
//!
//! While GPS is healthy and the field is within the stop margin, the running
//! mean `μ` and standard deviation `σ` of each are learned (what is normal for this
//! vehicle and calibration), per 30° sector of the field's heading: an
//! uncorrected field's departure turns with the iron, so with heading; a
//! sector with too few samples uses the band of all headings. A
//! sample's excess is how far it lies outside the learned band,
//! `e = |r − μ| − 3σ`, in percent of the magnitude and degrees of
//! inclination.
//!
//! # Verdicts
//! - `e` above `inflate_margin_*`: the heading may be off. An extra field
//!   `ΔB` shows only two of its three components in `r_F` and `r_I` (the
//!   one that turns the horizontal field is invisible), so its size is
//!   taken from those two, `|ΔB| / F ≈ √(d_F² + d_I²)` with `d = |r − μ|`,
//!   and the heading variance grows by `(|ΔB| / H)²` (`H` the horizontal
//!   intensity): the error such a field can cause.
//! - `e` above `stop_margin_*`: no heading is sent.
//!
//! Each verdict holds for `hold_s` after the last sample that earned it (the
//! largest inflation in that time is kept; after a stop, the inflation holds
//! for another `hold_s` once output resumes), so output resumes only once the
//! field has been normal for a while, and the output smoothing (about a
//! second) has forgotten the anomalous samples.
//!
//! Before `min_samples` have been learned the detector says nothing: what
//! is normal is not known yet. After `relearn_after` samples in a row beyond
//! the stop margin with GPS healthy, learning starts afresh: a lasting change (a new
//! payload) is the new normal, not an anomaly forever.

use serde::{Deserialize, Serialize};

use crate::estimator::compensator::field::Calibration;
use crate::estimator::config_check::{check_range, ConfigError};
use crate::estimator::heading;

const KEY: &str = "anomaly";

/// Half-width of the learned normal band, standard deviations.
const BAND_SIGMA: f64 = 3.0;

/// `[anomaly]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnomalyConfig {
    /// Off: no sample is ever judged anomalous.
    pub enabled: bool,
    /// Excess of the field magnitude (percent of the WMM's) that inflates the variance.
    pub inflate_margin_pct: f64,
    /// Excess of the inclination (degrees) that inflates the variance.
    pub inflate_margin_deg: f64,
    /// Excess of the magnitude (percent) above which no heading is sent.
    pub stop_margin_pct: f64,
    /// Excess of the inclination (degrees) above which no heading is sent.
    pub stop_margin_deg: f64,
    /// Seconds a verdict holds after the last sample that earned it.
    pub hold_s: f64,
    /// Samples learned before the detector judges.
    pub min_samples: u32,
    /// Length, in samples, of the running mean and variance.
    pub window: u32,
    /// Samples in a row beyond the stop margin with GPS healthy after which
    /// learning starts afresh.
    pub relearn_after: u32,
}

impl Default for AnomalyConfig {
    fn default() -> Self {
        AnomalyConfig {
            enabled: true,
            inflate_margin_pct: 1.5,
            inflate_margin_deg: 1.0,
            stop_margin_pct: 10.0,
            stop_margin_deg: 6.0,
            hold_s: 3.0,
            min_samples: 1000,
            window: 20_000,
            relearn_after: 600,
        }
    }
}

impl AnomalyConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// The first bad value, with its full key and what would be accepted.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let k = |name: &str| format!("{KEY}.{name}");
        check_range(
            &k("inflate_margin_pct"),
            self.inflate_margin_pct,
            0.1,
            100.0,
        )?;
        check_range(&k("inflate_margin_deg"), self.inflate_margin_deg, 0.1, 90.0)?;
        check_range(
            &k("stop_margin_pct"),
            self.stop_margin_pct,
            self.inflate_margin_pct,
            100.0,
        )?;
        check_range(
            &k("stop_margin_deg"),
            self.stop_margin_deg,
            self.inflate_margin_deg,
            90.0,
        )?;
        check_range(&k("hold_s"), self.hold_s, 0.0, 600.0)?;
        check_range(&k("min_samples"), self.min_samples, 1, 1_000_000)?;
        check_range(&k("window"), self.window, 1, 1_000_000)?;
        check_range(&k("relearn_after"), self.relearn_after, 1, u32::MAX)?;
        Ok(())
    }
}

/// The field of one sample against the WMM.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Departure {
    /// `|B| / F_wmm − 1`.
    pub magnitude_rel: f64,
    /// Inclination of the levelled field minus the WMM's, rad.
    pub inclination_rad: f64,
    /// `F_wmm / H_wmm`: how much a field error turns into heading error.
    pub total_over_horizontal: f64,
    /// Magnetic heading of the (corrected) field: the normal band is learned
    /// per heading sector.
    pub heading_rad: f64,
}

/// The measured field (corrected by `cal` when given) against the Earth's
/// field `earth_ned_mgauss`; `None` when either is unusable.
pub fn departure(
    field_body_mgauss: [f64; 3],
    roll_rad: f64,
    pitch_rad: f64,
    current_a: Option<f64>,
    earth_ned_mgauss: [f64; 3],
    cal: Option<&Calibration>,
) -> Option<Departure> {
    let b = match cal {
        Some(c) => corrected(field_body_mgauss, current_a.unwrap_or(0.0), c)?,
        None => field_body_mgauss,
    };
    let [xh, yh, zv] = heading::level_field(b, roll_rad, pitch_rad);
    let [n, e, d] = earth_ned_mgauss;
    let horizontal = n.hypot(e);
    let total = horizontal.hypot(d);
    let measured = xh.hypot(yh).hypot(zv);
    let dep = Departure {
        magnitude_rel: measured / total - 1.0,
        inclination_rad: zv.atan2(xh.hypot(yh)) - d.atan2(horizontal),
        total_over_horizontal: total / horizontal,
        heading_rad: (-yh).atan2(xh),
    };
    (horizontal > 1.0
        && dep.magnitude_rel.is_finite()
        && dep.inclination_rad.is_finite()
        && dep.total_over_horizontal.is_finite())
    .then_some(dep)
}

/// `S⁻¹(m − h − c·I)`; `None` when `S` is singular.
fn corrected(m: [f64; 3], current_a: f64, c: &Calibration) -> Option<[f64; 3]> {
    let s = nalgebra::Matrix3::from_fn(|r, col| c.soft_iron[r][col]);
    let v = nalgebra::Vector3::from_fn(|r, _| {
        m[r] - c.hard_iron_mgauss[r] - c.current_mgauss_per_a[r] * current_a
    });
    let b = s.try_inverse()? * v;
    Some([b[0], b[1], b[2]])
}

/// What to do with a sample's heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    Normal,
    /// Add this to the heading's variance, rad².
    Inflate {
        extra_variance_rad2: f64,
    },
    /// Send no heading.
    Stop,
}

/// Running mean and variance over about `window` samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Running {
    n: u64,
    mean: f64,
    var: f64,
}

impl Running {
    fn push(&mut self, v: f64, window: u32) {
        self.n += 1;
        let len = self.n.min(u64::from(window.max(1))) as f64;
        let d = v - self.mean;
        self.mean += d / len;
        self.var += (d * (v - self.mean) - self.var) / len;
    }

    fn sigma(&self) -> f64 {
        self.var.max(0.0).sqrt()
    }
}

/// The normal band of both departures.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Band {
    magnitude: Running,
    inclination: Running,
}

impl Band {
    fn push(&mut self, d: &Departure, window: u32) {
        self.magnitude.push(d.magnitude_rel, window);
        self.inclination.push(d.inclination_rad, window);
    }
}

/// Heading sectors the band is learned in: an uncorrected field's departure
/// from the WMM turns with the vehicle (the iron does), so it is mostly a
/// function of heading.
const SECTORS: usize = 12;

/// Counts of what the detector judged.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AnomalyCounters {
    /// Samples whose variance was inflated.
    pub inflated: u64,
    /// Samples during which no heading was to be sent.
    pub stopped: u64,
    /// Times the learned field was started afresh (`relearn_after`).
    pub relearned: u64,
}

/// The detector: learns what is normal, judges each sample.
#[derive(Debug, Clone)]
pub struct AnomalyDetector {
    cfg: AnomalyConfig,
    /// Over all headings, and per `SECTORS` sector of heading.
    all: Band,
    sectors: [Band; SECTORS],
    anomalous_in_a_row: u32,
    /// Time of the last sample above the stop margin.
    stop_until_s: f64,
    /// Until when, and how much, the variance stays inflated.
    inflate_until_s: f64,
    inflate_rad2: f64,
    counters: AnomalyCounters,
}

impl AnomalyDetector {
    pub fn new(cfg: &AnomalyConfig) -> AnomalyDetector {
        AnomalyDetector {
            cfg: cfg.clone(),
            all: Band::default(),
            sectors: [Band::default(); SECTORS],
            anomalous_in_a_row: 0,
            stop_until_s: f64::NEG_INFINITY,
            inflate_until_s: f64::NEG_INFINITY,
            inflate_rad2: 0.0,
            counters: AnomalyCounters::default(),
        }
    }

    pub fn counters(&self) -> AnomalyCounters {
        self.counters
    }

    /// Whether enough has been learned to judge.
    pub fn armed(&self) -> bool {
        self.cfg.enabled && self.all.magnitude.n >= u64::from(self.cfg.min_samples)
    }

    /// The verdict for a sample at `t_s` (`None`: no field to compare, only
    /// a held verdict applies); with `learn` (GPS healthy) a normal sample
    /// is learned.
    pub fn assess(&mut self, t_s: f64, dep: Option<Departure>, learn: bool) -> Verdict {
        if !self.cfg.enabled {
            return Verdict::Normal;
        }
        if let Some(d) = dep {
            self.judge(t_s, &d, learn);
        }
        let verdict = if t_s < self.stop_until_s {
            Verdict::Stop
        } else if t_s < self.inflate_until_s {
            Verdict::Inflate {
                extra_variance_rad2: self.inflate_rad2,
            }
        } else {
            self.inflate_rad2 = 0.0;
            Verdict::Normal
        };
        match verdict {
            Verdict::Stop => self.counters.stopped += 1,
            Verdict::Inflate { .. } => self.counters.inflated += 1,
            Verdict::Normal => {}
        }
        verdict
    }

    /// How far `d`'s inclination is from what was learned normal at its
    /// heading, rad; `None` before the detector is armed.
    pub fn inclination_offset_rad(&self, d: &Departure) -> Option<f64> {
        if !(self.cfg.enabled && self.armed()) {
            return None;
        }
        let band = self.band_for(d);
        Some(d.inclination_rad - band.inclination.mean)
    }

    /// The learned band at `d`'s heading sector, or all headings' where the
    /// sector has too few samples.
    fn band_for(&self, d: &Departure) -> Band {
        let sector = crate::estimator::angle::sector(d.heading_rad, SECTORS);
        let per_sector = u64::from(self.cfg.min_samples).div_ceil(SECTORS as u64);
        match self.sectors.get(sector) {
            Some(b) if b.magnitude.n >= per_sector => *b,
            _ => self.all,
        }
    }

    fn judge(&mut self, t_s: f64, d: &Departure, learn: bool) {
        let armed = self.armed();
        let sector = crate::estimator::angle::sector(d.heading_rad, SECTORS);
        let band = self.band_for(d);
        let dm = (d.magnitude_rel - band.magnitude.mean).abs();
        let di = (d.inclination_rad - band.inclination.mean).abs();
        let excess_pct = 100.0 * (dm - BAND_SIGMA * band.magnitude.sigma());
        let excess_deg = (di - BAND_SIGMA * band.inclination.sigma()).to_degrees();
        let stop = excess_pct > self.cfg.stop_margin_pct || excess_deg > self.cfg.stop_margin_deg;
        let inflate =
            excess_pct > self.cfg.inflate_margin_pct || excess_deg > self.cfg.inflate_margin_deg;
        let anomalous = armed && (stop || inflate);
        if anomalous {
            let hold = self.cfg.hold_s;
            if stop {
                self.stop_until_s = t_s + hold;
            }
            let extra = (dm * dm + di * di) * d.total_over_horizontal.powi(2);
            if t_s >= self.inflate_until_s {
                self.inflate_rad2 = 0.0;
            }
            self.inflate_rad2 = self.inflate_rad2.max(extra);
            // A zero hold still covers this sample; after a stop the variance
            // stays inflated for another hold once output resumes.
            let until = t_s + if stop { 2.0 * hold } else { hold }.max(1e-9);
            self.inflate_until_s = self.inflate_until_s.max(until);
        }
        if !learn {
            return;
        }
        // With GPS healthy, what is merely inflated is learned: the band must
        // grow to cover the vehicle's own manoeuvres (tilt, current), or the
        // first minutes' narrow band would flag them forever.
        if armed && stop {
            self.anomalous_in_a_row = self.anomalous_in_a_row.saturating_add(1);
            if self.anomalous_in_a_row < self.cfg.relearn_after {
                return;
            }
            // Start learning afresh from this sample on.
            self.counters.relearned += 1;
            self.all = Band::default();
            self.sectors = [Band::default(); SECTORS];
        }
        self.anomalous_in_a_row = 0;
        let window = self.cfg.window;
        self.all.push(d, window);
        if let Some(b) = self.sectors.get_mut(sector) {
            b.push(d, window.div_ceil(SECTORS as u32));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::rng::SplitMix64;

    const NED: [f64; 3] = [240.0, 50.0, -520.0];

    fn dep(extra_ned: [f64; 3], yaw: f64, rng: &mut SplitMix64) -> Option<Departure> {
        let ned: [f64; 3] = std::array::from_fn(|i| NED[i] + extra_ned[i]);
        let mut b = heading::ned_to_body(ned, 0.1, -0.05, yaw);
        for v in &mut b {
            *v += rng.normal();
        }
        departure(b, 0.1, -0.05, None, NED, None)
    }

    fn learned(rng: &mut SplitMix64) -> AnomalyDetector {
        let mut a = AnomalyDetector::new(&AnomalyConfig::default());
        for k in 0..1500 {
            let t = k as f64 * 0.1;
            assert_eq!(a.assess(t, dep([0.0; 3], t, rng), true), Verdict::Normal);
        }
        assert!(a.armed());
        a
    }

    #[test]
    fn the_true_field_departs_by_nothing_and_a_calibration_is_undone() {
        let b = heading::ned_to_body(NED, 0.3, -0.2, 1.0);
        let d = departure(b, 0.3, -0.2, None, NED, None).unwrap();
        assert!(d.magnitude_rel.abs() < 1e-12 && d.inclination_rad.abs() < 1e-12);
        let cal = Calibration {
            soft_iron: [[1.1, 0.05, 0.0], [0.05, 0.9, 0.0], [0.0, 0.0, 1.0]],
            hard_iron_mgauss: [50.0, -30.0, 20.0],
            current_mgauss_per_a: [1.0, 0.0, -1.0],
        };
        let s = nalgebra::Matrix3::from_fn(|r, c| cal.soft_iron[r][c]);
        let m = s * nalgebra::Vector3::from(b)
            + nalgebra::Vector3::from(cal.hard_iron_mgauss)
            + nalgebra::Vector3::from(cal.current_mgauss_per_a) * 12.0;
        let d = departure([m[0], m[1], m[2]], 0.3, -0.2, Some(12.0), NED, Some(&cal)).unwrap();
        assert!(d.magnitude_rel.abs() < 1e-9 && d.inclination_rad.abs() < 1e-9);
        assert!(departure(b, 0.3, -0.2, None, [0.0, 0.0, -500.0], None).is_none());
    }

    #[test]
    fn given_a_learned_field_when_a_bridge_passes_then_inflate_stop_and_resume() {
        let mut rng = SplitMix64::new(1);
        let mut a = learned(&mut rng);
        // 46 mG from the east and above (5 % of the magnitude, 2.4° of
        // inclination): inflated, not stopped; its variance covers the
        // heading error such a field can cause.
        let v = a.assess(60.0, dep([0.0, 30.0, 35.0], 0.5, &mut rng), false);
        let Verdict::Inflate {
            extra_variance_rad2,
        } = v
        else {
            panic!("{v:?}")
        };
        let worst = (46.0f64 / 245.0).atan();
        assert!(
            extra_variance_rad2.sqrt() > 0.5 * worst,
            "{extra_variance_rad2}"
        );
        // 100 mG: stopped, and it holds after the field is back.
        assert_eq!(
            a.assess(61.0, dep([0.0, 60.0, 80.0], 0.5, &mut rng), false),
            Verdict::Stop
        );
        assert_eq!(
            a.assess(62.0, dep([0.0; 3], 0.5, &mut rng), false),
            Verdict::Stop
        );
        assert!(matches!(
            a.assess(64.5, dep([0.0; 3], 0.5, &mut rng), false),
            Verdict::Inflate { .. }
        ));
        assert_eq!(
            a.assess(67.0, dep([0.0; 3], 0.5, &mut rng), false),
            Verdict::Normal
        );
        let c = a.counters();
        assert_eq!((c.inflated, c.stopped), (2, 2));
    }

    #[test]
    fn nothing_is_judged_before_it_is_learned_and_a_lasting_change_is_relearned() {
        let mut rng = SplitMix64::new(2);
        let mut a = AnomalyDetector::new(&AnomalyConfig::default());
        assert_eq!(
            a.assess(0.0, dep([0.0, 0.0, 200.0], 0.0, &mut rng), true),
            Verdict::Normal
        );
        let mut a = learned(&mut rng);
        let relearn = AnomalyConfig::default().relearn_after as usize;
        let mut last = Verdict::Normal;
        for k in 0..relearn + 200 {
            let t = 100.0 + k as f64 * 0.1;
            last = a.assess(t, dep([0.0, 0.0, 80.0], t, &mut rng), true);
        }
        assert_eq!(a.counters().relearned, 1);
        assert_eq!(last, Verdict::Normal, "{:?}", a.counters());
    }

    #[test]
    fn config_errors_name_the_key() {
        assert!(AnomalyConfig::default().validate().is_ok());
        let bad = AnomalyConfig {
            stop_margin_pct: 1.0,
            ..Default::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "anomaly.stop_margin_pct = 1: must be between 1.5 and 100"
        );
    }
}
