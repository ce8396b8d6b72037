//! The magnetometer's own time.
//!
//! ArduPilot reads the compass at about 10 Hz but sends RAW_IMU faster, each
//! message stamped with its send time: half or more of the field vectors are
//! repeats of the previous one, and the field is 40–130 ms older than the
//! stamp. Two parts:
//!
//! - [`MagFreshness`]: a vector identical to the previous one is not a new
//!   sample, unless it comes when the compass's own rate says a new reading
//!   is due (a still vehicle's quantised field can read the same twice). The
//!   first message that carries a new vector is the sample; its stamp is the
//!   stamp of that first message.
//! - [`DelayEstimator`]: how much older than that stamp the field is,
//!   learned from turning. For each candidate lag `D` (0–250 ms) it keeps the
//!   squared difference between the magnetometer heading's change from one
//!   fresh sample to another a span `Δt` later and a reference yaw's change
//!   over the same span shifted by `D`. A change over a short span cancels
//!   the heading-dependent compass error to first order (what is left is a
//!   scale error on the change, `e'(ψ)·Δψ`, which averages out over turns in
//!   both directions), and a constant offset entirely. The lag is told by
//!   the change of the turn rate across the span: a wrong lag `D + ε` adds
//!   `ε·(ψ̇(t_b) − ψ̇(t_a))`. A steady turn or a straight line says nothing, and
//!   the estimate says so ("unknown") by the curvature of the sums at their
//!   minimum.
//!
//! The reference is best the gyro-integrated yaw (time-true and independent
//! of the compass); ATTITUDE.yaw works too while the autopilot is on its own
//! sources. The lag found is relative to the reference's time.

use std::collections::VecDeque;

use crate::estimator::angle;

/// Whether a RAW_IMU field vector is a new compass sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MagSample {
    /// A new sample: its time is this message's stamp (less the delay).
    Fresh,
    /// The same vector as the previous message: not a sample.
    Repeat,
    /// Unchanged for longer than the hold time: the vehicle is still (a
    /// quantised field can stay the same), or the compass stopped.
    Held,
    /// Not finite, or stamped before the previous message.
    Invalid,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FreshnessCounters {
    pub fresh: u64,
    pub repeat: u64,
    pub held: u64,
    pub invalid: u64,
}

/// Sorts RAW_IMU field vectors into new samples and repeats, and tracks the
/// compass's own rate.
#[derive(Debug, Clone)]
pub struct MagFreshness {
    /// A repeat this long after the last fresh sample is reported as held.
    hold_s: f64,
    last_field: Option<[f64; 3]>,
    last_t_s: Option<f64>,
    last_fresh_s: Option<f64>,
    /// Smoothed interval between fresh samples, s.
    interval_s: Option<f64>,
    /// Smoothed interval between messages, s.
    message_interval_s: Option<f64>,
    counters: FreshnessCounters,
}

/// Where messages come no faster than this share of the compass's interval,
/// and a vector comes this share of it after the last reading, it is a
/// reading of its own even if it is the same.
const DUE_SHARE: f64 = 0.9;

impl Default for MagFreshness {
    fn default() -> Self {
        Self::new(0.5)
    }
}

impl MagFreshness {
    pub fn new(hold_s: f64) -> Self {
        Self {
            hold_s: if hold_s.is_finite() && hold_s > 0.0 {
                hold_s
            } else {
                0.5
            },
            last_field: None,
            last_t_s: None,
            last_fresh_s: None,
            interval_s: None,
            message_interval_s: None,
            counters: FreshnessCounters::default(),
        }
    }

    /// One RAW_IMU field vector at its stamp `t_s`.
    pub fn classify(&mut self, t_s: f64, field: [f64; 3]) -> MagSample {
        if !(t_s.is_finite() && field.iter().all(|c| c.is_finite()))
            || self.last_t_s.is_some_and(|t0| t_s < t0)
        {
            self.counters.invalid += 1;
            return MagSample::Invalid;
        }
        // Exact equality is the point: a re-sent vector is bit for bit the
        // same. Where every message is a reading (RAW_IMU no faster than the
        // compass), an equal one is a reading that happens to be the same.
        let since = self.last_fresh_s.map(|t0| t_s - t0);
        let step = self.last_t_s.map(|t0| t_s - t0);
        if let Some(dt) = step.filter(|dt| *dt > 0.0 && *dt < self.hold_s) {
            self.message_interval_s = Some(match self.message_interval_s {
                Some(i) => i + 0.05 * (dt - i),
                None => dt,
            });
        }
        // Messages no faster than the compass: each one is a reading.
        let due = match (since, self.interval_s, self.message_interval_s) {
            (Some(dt), Some(i), Some(m)) => m >= DUE_SHARE * i && dt >= DUE_SHARE * i,
            _ => false,
        };
        self.last_t_s = Some(t_s);
        if self.last_field == Some(field) {
            if since.is_some_and(|dt| dt > self.hold_s) {
                self.counters.held += 1;
                return MagSample::Held;
            }
            if due {
                self.last_fresh_s = Some(t_s);
                self.counters.fresh += 1;
                return MagSample::Fresh;
            }
            self.counters.repeat += 1;
            return MagSample::Repeat;
        }
        self.last_field = Some(field);
        if let Some(t0) = self.last_fresh_s.replace(t_s) {
            let dt = t_s - t0;
            // Intervals across a hold or a dropout are not the compass's rate.
            if dt > 0.0 && dt < self.hold_s {
                self.interval_s = Some(match self.interval_s {
                    Some(i) => i + 0.05 * (dt - i),
                    None => dt,
                });
            }
        }
        self.counters.fresh += 1;
        MagSample::Fresh
    }

    /// The compass's own update rate, Hz.
    pub fn rate_hz(&self) -> Option<f64> {
        self.interval_s.filter(|i| *i > 0.0).map(|i| 1.0 / i)
    }

    /// Fraction of valid messages that repeated the previous vector (held included).
    pub fn repeat_fraction(&self) -> Option<f64> {
        let c = self.counters;
        let total = c.fresh + c.repeat + c.held;
        (total > 0).then(|| (c.repeat + c.held) as f64 / total as f64)
    }

    pub fn counters(&self) -> FreshnessCounters {
        self.counters
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DelayMode {
    /// Learn the delay from turning.
    Estimate,
    /// Use this delay, s (a configured value; still reports what it learns).
    Fixed(f64),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayConfig {
    pub mode: DelayMode,
    /// Largest candidate lag, s.
    pub max_lag_s: f64,
    /// Spacing of the candidate lags, s.
    pub lag_step_s: f64,
    /// Span between the two fresh samples whose heading change is compared:
    /// long enough for the turn rate to change across it, short enough that
    /// the compass's heading-dependent error does not.
    pub span_s: f64,
    /// Only spans turning at least this fast (somewhere among the lags) count, rad/s.
    pub min_turn_rate_rad_s: f64,
    /// Sums forget with this time constant, s: a delay that changes is followed.
    pub memory_s: f64,
    /// At least this many pairs (after forgetting) before an estimate.
    pub min_pairs: f64,
    /// An estimate at least this certain is the delay, s.
    pub max_sigma_s: f64,
    /// One less certain, up to this, is used provisionally (it is far nearer
    /// the truth than no delay at all); beyond it the delay is unknown, s.
    pub max_provisional_sigma_s: f64,
    /// Residuals beyond this count linearly (Huber): a disturbed sample or a
    /// missed wrap does not decide the lag.
    pub huber_rad: f64,
}

impl Default for DelayConfig {
    fn default() -> Self {
        Self {
            mode: DelayMode::Estimate,
            max_lag_s: 0.25,
            lag_step_s: 0.01,
            span_s: 0.3,
            min_turn_rate_rad_s: 5.0_f64.to_radians(),
            memory_s: 300.0,
            min_pairs: 100.0,
            max_sigma_s: 0.01,
            max_provisional_sigma_s: 0.02,
            huber_rad: 3.0_f64.to_radians(),
        }
    }
}

/// Why there is no estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Unknown {
    /// Not enough turning seen yet (pairs counted so far).
    NotEnoughTurning { pairs: f64 },
    /// The sums do not single out a lag (a steady turn: the rate did not change).
    Flat { sigma_s: f64 },
    /// The best lag is the largest candidate: the delay may be longer still.
    AtLimit,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DelayEstimate {
    Fixed {
        delay_s: f64,
    },
    Estimated {
        delay_s: f64,
        sigma_s: f64,
        pairs: f64,
    },
    /// The turns point at a lag, not yet as surely as an estimate needs.
    Provisional {
        delay_s: f64,
        sigma_s: f64,
        pairs: f64,
    },
    Unknown(Unknown),
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DelayCounters {
    pub pairs: u64,
    /// Spans not turning fast enough.
    pub straight: u64,
    /// Fresh samples with no partner or no reference around them.
    pub unpaired: u64,
    pub invalid: u64,
}

/// Learns how far the magnetometer field lags its time stamp.
#[derive(Debug, Clone)]
pub struct DelayEstimator {
    config: DelayConfig,
    lags: usize,
    /// Reference yaw history `(t, unwrapped yaw)`.
    reference: VecDeque<(f64, f64)>,
    /// Fresh magnetometer samples `(t, heading)` waiting for a partner.
    recent: VecDeque<(f64, f64)>,
    /// Fresh samples the reference has not reached yet.
    pending: VecDeque<(f64, f64)>,
    /// Σ ρ(residual) per candidate lag, forgotten with `memory_s`.
    sums: Vec<f64>,
    pairs: f64,
    last_pair_s: Option<f64>,
    counters: DelayCounters,
}

impl DelayEstimator {
    pub fn new(config: DelayConfig) -> Self {
        let mut config = config;
        let d = DelayConfig::default();
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(config.lag_step_s)
            || !positive(config.max_lag_s)
            || config.max_lag_s / config.lag_step_s > 1000.0
        {
            config.lag_step_s = d.lag_step_s;
            config.max_lag_s = d.max_lag_s;
        }
        if !positive(config.span_s) {
            config.span_s = d.span_s;
        }
        let lags = (config.max_lag_s / config.lag_step_s).round() as usize + 1;
        Self {
            config,
            lags,
            reference: VecDeque::new(),
            recent: VecDeque::new(),
            pending: VecDeque::new(),
            sums: vec![0.0; lags],
            pairs: 0.0,
            last_pair_s: None,
            counters: DelayCounters::default(),
        }
    }

    pub fn counters(&self) -> DelayCounters {
        self.counters
    }

    /// A reference yaw at `t_s` (gyro-integrated, or the autopilot's).
    pub fn observe_reference(&mut self, t_s: f64, yaw_rad: f64) {
        if !(t_s.is_finite() && yaw_rad.is_finite()) {
            self.counters.invalid += 1;
            return;
        }
        match self.reference.back().copied() {
            Some((t0, _)) if t_s <= t0 => {
                self.counters.invalid += 1;
                return;
            }
            // A hole in the reference: interpolating across it would be invented motion.
            Some((t0, _)) if t_s - t0 > 0.25 => self.reference.clear(),
            _ => {}
        }
        let unwrapped = match self.reference.back() {
            Some(&(_, y0)) => y0 + angle::diff(yaw_rad, angle::wrap_pi(y0)),
            None => angle::wrap_pi(yaw_rad),
        };
        self.reference.push_back((t_s, unwrapped));
        let keep = self.config.span_s * 2.0 + self.config.max_lag_s + 1.0;
        while self
            .reference
            .front()
            .is_some_and(|&(t0, _)| t_s - t0 > keep)
        {
            self.reference.pop_front();
        }
        self.drain_pending();
    }

    /// The heading of a fresh magnetometer sample (see [`MagFreshness`]) at
    /// its RAW_IMU stamp `t_s`, levelled with any reasonable tilt.
    pub fn observe_mag(&mut self, t_s: f64, heading_rad: f64) {
        if !(t_s.is_finite() && heading_rad.is_finite()) {
            self.counters.invalid += 1;
            return;
        }
        self.pending.push_back((t_s, heading_rad));
        while self.pending.len() > 64 {
            self.pending.pop_front();
            self.counters.unpaired += 1;
        }
        self.drain_pending();
    }

    fn drain_pending(&mut self) {
        let Some(&(t_ref, _)) = self.reference.back() else {
            return;
        };
        while let Some(&(t, h)) = self.pending.front() {
            if t > t_ref {
                break;
            }
            self.pending.pop_front();
            self.pair(t, h);
        }
    }

    fn pair(&mut self, t_b: f64, h_b: f64) {
        let c = self.config;
        let partner = self
            .recent
            .iter()
            .copied()
            .filter(|&(t, _)| {
                let dt = t_b - t;
                dt > 0.5 * c.span_s && dt < 1.5 * c.span_s
            })
            .min_by(|a, b| {
                let da = (t_b - a.0 - c.span_s).abs();
                let db = (t_b - b.0 - c.span_s).abs();
                da.total_cmp(&db)
            });
        self.recent.push_back((t_b, h_b));
        while self
            .recent
            .front()
            .is_some_and(|&(t, _)| t_b - t > 2.0 * c.span_s)
        {
            self.recent.pop_front();
        }
        let Some((t_a, h_a)) = partner else {
            self.counters.unpaired += 1;
            return;
        };
        let dh = angle::diff(h_b, h_a);
        let mut changes = Vec::with_capacity(self.lags);
        for k in 0..self.lags {
            let lag = k as f64 * c.lag_step_s;
            match (self.reference_at(t_b - lag), self.reference_at(t_a - lag)) {
                (Some(yb), Some(ya)) => changes.push(yb - ya),
                _ => {
                    self.counters.unpaired += 1;
                    return;
                }
            }
        }
        let span = t_b - t_a;
        let fastest = changes.iter().fold(0.0f64, |m, d| m.max(d.abs())) / span;
        if fastest < c.min_turn_rate_rad_s {
            self.counters.straight += 1;
            return;
        }
        let keep = match self.last_pair_s {
            Some(t0) if t_b > t0 && c.memory_s.is_finite() && c.memory_s > 0.0 => {
                (-(t_b - t0) / c.memory_s).exp()
            }
            _ => 1.0,
        };
        self.last_pair_s = Some(t_b);
        let hub = c.huber_rad.max(1e-6);
        for (sum, change) in self.sums.iter_mut().zip(&changes) {
            let r = angle::diff(dh, *change).abs();
            let loss = if r <= hub {
                r * r
            } else {
                hub * (2.0 * r - hub)
            };
            *sum = *sum * keep + loss;
        }
        self.pairs = self.pairs * keep + 1.0;
        self.counters.pairs += 1;
    }

    fn reference_at(&self, t_s: f64) -> Option<f64> {
        let first = self.reference.front()?;
        let last = self.reference.back()?;
        if t_s < first.0 || t_s > last.0 {
            return None;
        }
        let i = self.reference.partition_point(|&(t, _)| t < t_s);
        let (t1, y1) = *self.reference.get(i)?;
        if i == 0 || t1 == t_s {
            return Some(y1);
        }
        let (t0, y0) = *self.reference.get(i - 1)?;
        Some(y0 + (y1 - y0) * (t_s - t0) / (t1 - t0))
    }

    /// What is known of the delay: a fixed one, an estimate, or why neither.
    pub fn estimate(&self) -> DelayEstimate {
        if let DelayMode::Fixed(d) = self.config.mode {
            return DelayEstimate::Fixed { delay_s: d };
        }
        self.learned()
    }

    /// The estimate from the data alone, whatever the mode.
    pub fn learned(&self) -> DelayEstimate {
        let c = self.config;
        if self.pairs < c.min_pairs {
            return DelayEstimate::Unknown(Unknown::NotEnoughTurning { pairs: self.pairs });
        }
        let (k, s_min) = self
            .sums
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, 0.0));
        if k + 1 >= self.lags {
            return DelayEstimate::Unknown(Unknown::AtLimit);
        }
        // A parabola through the minimum and its neighbours (one-sided at zero lag).
        let mid = k.max(1).min(self.lags.saturating_sub(2));
        let (Some(&s0), Some(&s1), Some(&s2)) = (
            self.sums.get(mid - 1),
            self.sums.get(mid),
            self.sums.get(mid + 1),
        ) else {
            return DelayEstimate::Unknown(Unknown::AtLimit);
        };
        let h = c.lag_step_s;
        let second = s0 - 2.0 * s1 + s2;
        let flat = |sigma_s| DelayEstimate::Unknown(Unknown::Flat { sigma_s });
        if !(second > 0.0) {
            return flat(f64::INFINITY);
        }
        let vertex = (mid as f64 + 0.5 * (s0 - s2) / second) * h;
        let curvature = second / (2.0 * h * h);
        // S(D) ≈ S_min + a (D − D*)²: σ_D² = (mean residual²) / a per pair.
        let sigma_s = ((s_min / self.pairs).max(0.0) / curvature).sqrt();
        let delay_s = vertex.clamp(0.0, c.max_lag_s);
        if sigma_s <= c.max_sigma_s {
            DelayEstimate::Estimated {
                delay_s,
                sigma_s,
                pairs: self.pairs,
            }
        } else if sigma_s <= c.max_provisional_sigma_s {
            DelayEstimate::Provisional {
                delay_s,
                sigma_s,
                pairs: self.pairs,
            }
        } else {
            flat(sigma_s)
        }
    }

    /// The delay to use, `None` while unknown.
    pub fn delay_s(&self) -> Option<f64> {
        match self.estimate() {
            DelayEstimate::Fixed { delay_s }
            | DelayEstimate::Estimated { delay_s, .. }
            | DelayEstimate::Provisional { delay_s, .. } => Some(delay_s),
            DelayEstimate::Unknown(_) => None,
        }
    }

    /// The time the field of a fresh sample stamped `t_s` was measured, with
    /// `fallback_s` as the delay while it is unknown.
    pub fn sample_time_s(&self, t_s: f64, fallback_s: f64) -> f64 {
        t_s - self.delay_s().unwrap_or(fallback_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn given_a_vector_sent_three_times_when_classified_then_only_the_first_is_fresh() {
        let mut f = MagFreshness::default();
        let mut kinds = Vec::new();
        for k in 0..50 {
            let t = f64::from(k) * 0.02;
            let field = [200.0 + f64::from(k / 5), 10.0, -400.0];
            kinds.push(f.classify(t, field));
        }
        assert_eq!(kinds.iter().filter(|k| **k == MagSample::Fresh).count(), 10);
        assert_eq!(f.counters().repeat, 40);
        assert!((f.rate_hz().unwrap() - 10.0).abs() < 1e-6);
        assert!((f.repeat_fraction().unwrap() - 0.8).abs() < 1e-12);
        // Unchanged for longer than the hold: held, not fresh.
        assert_eq!(f.classify(1.7, [209.0, 10.0, -400.0]), MagSample::Held);
        // Messages at the compass's own rate: an equal vector is a reading.
        let mut g = MagFreshness::default();
        for k in 0..20 {
            assert_eq!(
                g.classify(f64::from(k) * 0.1, [1.0, 2.0, f64::from(k)]),
                MagSample::Fresh
            );
        }
        assert_eq!(g.classify(2.0, [1.0, 2.0, 19.0]), MagSample::Fresh);
        assert_eq!(g.classify(2.02, [1.0, 2.0, 19.0]), MagSample::Repeat);
        assert_eq!(f.classify(1.0, [1.0, 1.0, 1.0]), MagSample::Invalid);
        assert_eq!(f.classify(1.8, [f64::NAN, 1.0, 1.0]), MagSample::Invalid);
    }

    #[test]
    fn given_a_fixed_delay_when_asked_then_it_is_used_before_any_data() {
        let est = DelayEstimator::new(DelayConfig {
            mode: DelayMode::Fixed(0.09),
            ..DelayConfig::default()
        });
        assert_eq!(est.delay_s(), Some(0.09));
        assert!((est.sample_time_s(10.0, 0.0) - 9.91).abs() < 1e-12);
        assert!(matches!(
            est.learned(),
            DelayEstimate::Unknown(Unknown::NotEnoughTurning { .. })
        ));
    }

    #[test]
    fn given_bad_config_and_inputs_when_fed_then_nothing_panics() {
        let mut est = DelayEstimator::new(DelayConfig {
            lag_step_s: 0.0,
            span_s: f64::NAN,
            max_lag_s: f64::INFINITY,
            ..DelayConfig::default()
        });
        est.observe_reference(f64::NAN, 0.0);
        est.observe_reference(0.0, f64::INFINITY);
        est.observe_mag(0.0, f64::NAN);
        est.observe_reference(1.0, 0.0);
        est.observe_reference(0.5, 0.0);
        assert_eq!(est.counters().invalid, 4);
        assert_eq!(est.delay_s(), None);
    }
}
