//! GPS health, as a state machine that mirrors ArduPilot EKF3's GPS checks.
//!
//! Healthy needs `healthy_after_s` of passing reports; the first failing report,
//! a forced outage, or `timeout_s` without a report makes it lost at once.

use serde::{Deserialize, Serialize};

use crate::estimator::config_check::{check_range, ConfigError};
use crate::estimator::samples::GpsReport;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GpsConfig {
    /// Seconds of passing reports before GPS counts as healthy (EKF3: 10 s).
    pub healthy_after_s: f64,
    /// Seconds of message time without GPS_RAW_INT before GPS counts as lost.
    pub timeout_s: f64,
    pub min_fix_type: u8,
    pub min_satellites: u8,
    pub max_hdop: f64,
    pub max_h_acc_m: f64,
    pub max_vel_acc_m_s: f64,
}

impl Default for GpsConfig {
    fn default() -> Self {
        GpsConfig {
            healthy_after_s: 10.0,
            timeout_s: 1.5,
            min_fix_type: 3,
            min_satellites: 6,
            max_hdop: 2.5,
            max_h_acc_m: 5.0,
            max_vel_acc_m_s: 1.0,
        }
    }
}

impl GpsConfig {
    /// Checks every value against its accepted range.
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range("gps.healthy_after_s", self.healthy_after_s, 0.0, 600.0)?;
        check_range("gps.timeout_s", self.timeout_s, 0.1, 60.0)?;
        check_range("gps.min_fix_type", self.min_fix_type as f64, 2.0, 6.0)?;
        check_range("gps.min_satellites", self.min_satellites as f64, 0.0, 64.0)?;
        check_range("gps.max_hdop", self.max_hdop, 0.5, 100.0)?;
        check_range("gps.max_h_acc_m", self.max_h_acc_m, 0.01, 1000.0)?;
        check_range("gps.max_vel_acc_m_s", self.max_vel_acc_m_s, 0.01, 100.0)?;
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GpsState {
    /// Never been healthy yet (start-up).
    Acquiring,
    Healthy,
    /// Was healthy, is not now: an outage.
    Lost,
}

impl GpsState {
    pub fn as_str(self) -> &'static str {
        match self {
            GpsState::Acquiring => "acquiring",
            GpsState::Healthy => "healthy",
            GpsState::Lost => "lost",
        }
    }
}

/// Why a report did not pass, for logs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GpsFail {
    Fix(u8),
    Satellites(u8),
    Hdop(f64),
    HorizontalAccuracy(f64),
    SpeedAccuracy(f64),
    Forced,
    Timeout,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct GpsHealth {
    cfg: GpsConfig,
    state: GpsState,
    /// Core time since which every report has passed.
    passing_since_s: Option<f64>,
    last_report_s: Option<f64>,
}

impl GpsHealth {
    pub fn new(cfg: &GpsConfig) -> Self {
        GpsHealth {
            cfg: cfg.clone(),
            state: GpsState::Acquiring,
            passing_since_s: None,
            last_report_s: None,
        }
    }

    pub fn state(&self) -> GpsState {
        self.state
    }

    /// Reports pass again after an outage, not yet for long enough to be
    /// trusted: the autopilot is realigning its estimate on them.
    pub fn returning(&self) -> bool {
        self.state == GpsState::Lost && self.passing_since_s.is_some()
    }

    /// The checks one report must pass (EKF3's, where the field is reported).
    pub fn check(&self, r: &GpsReport) -> Result<(), GpsFail> {
        let c = &self.cfg;
        if r.fix_type < c.min_fix_type {
            return Err(GpsFail::Fix(r.fix_type));
        }
        if let Some(s) = r.satellites {
            if s < c.min_satellites {
                return Err(GpsFail::Satellites(s));
            }
        }
        if let Some(h) = r.hdop {
            if !(h <= c.max_hdop) {
                return Err(GpsFail::Hdop(h));
            }
        }
        if let Some(a) = r.h_acc_m {
            if !(a <= c.max_h_acc_m) {
                return Err(GpsFail::HorizontalAccuracy(a));
            }
        }
        if let Some(a) = r.vel_acc_m_s {
            if !(a <= c.max_vel_acc_m_s) {
                return Err(GpsFail::SpeedAccuracy(a));
            }
        }
        Ok(())
    }

    fn fail(&mut self) {
        self.passing_since_s = None;
        if self.state == GpsState::Healthy {
            self.state = GpsState::Lost;
        }
    }

    /// Feeds one GPS_RAW_INT at core time `t_s`; `forced` marks a forced outage.
    /// Returns the verdict on the report.
    pub fn on_report(&mut self, t_s: f64, r: &GpsReport, forced: bool) -> Result<(), GpsFail> {
        self.last_report_s = Some(t_s);
        let verdict = if forced {
            Err(GpsFail::Forced)
        } else {
            self.check(r)
        };
        match verdict {
            Ok(()) => {
                let since = *self.passing_since_s.get_or_insert(t_s);
                if t_s - since >= self.cfg.healthy_after_s {
                    self.state = GpsState::Healthy;
                }
            }
            Err(_) => self.fail(),
        }
        verdict
    }

    /// Advances time without a report: a timeout or a forced outage makes GPS lost.
    pub fn on_time(&mut self, now_s: f64, forced: bool) -> Option<GpsFail> {
        if forced {
            if self.state == GpsState::Healthy || self.passing_since_s.is_some() {
                self.fail();
            }
            return Some(GpsFail::Forced);
        }
        match self.last_report_s {
            Some(last) if now_s - last > self.cfg.timeout_s => {
                self.fail();
                Some(GpsFail::Timeout)
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> GpsReport {
        GpsReport {
            boot_s: None,
            fix_type: 3,
            satellites: Some(12),
            hdop: Some(0.9),
            h_acc_m: Some(1.2),
            vel_acc_m_s: Some(0.2),
            speed_m_s: Some(5.0),
            course_rad: Some(0.3),
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        }
    }

    fn feed(g: &mut GpsHealth, from: f64, to: f64, r: &GpsReport) {
        let mut t = from;
        while t <= to + 1e-9 {
            g.on_report(t, r, false).ok();
            g.on_time(t, false);
            t += 0.2;
        }
    }

    #[test]
    fn given_good_reports_when_ten_seconds_pass_then_healthy() {
        let mut g = GpsHealth::new(&GpsConfig::default());
        feed(&mut g, 0.0, 9.8, &good());
        assert_eq!(g.state(), GpsState::Acquiring);
        feed(&mut g, 10.0, 10.0, &good());
        assert_eq!(g.state(), GpsState::Healthy);
    }

    #[test]
    fn given_healthy_when_one_report_fails_then_lost_at_once() {
        let mut g = GpsHealth::new(&GpsConfig::default());
        feed(&mut g, 0.0, 12.0, &good());
        let bad = GpsReport {
            fix_type: 1,
            ..good()
        };
        assert_eq!(g.on_report(12.2, &bad, false), Err(GpsFail::Fix(1)));
        assert_eq!(g.state(), GpsState::Lost);
        // Healthy again only after another ten seconds of passing reports.
        feed(&mut g, 12.4, 22.2, &good());
        assert_eq!(g.state(), GpsState::Lost);
        feed(&mut g, 22.4, 22.6, &good());
        assert_eq!(g.state(), GpsState::Healthy);
    }

    #[test]
    fn each_check_fails_on_its_own() {
        let g = GpsHealth::new(&GpsConfig::default());
        assert!(g
            .check(&GpsReport {
                satellites: Some(5),
                ..good()
            })
            .is_err());
        assert!(g
            .check(&GpsReport {
                satellites: None,
                ..good()
            })
            .is_ok());
        assert!(g
            .check(&GpsReport {
                hdop: Some(2.6),
                ..good()
            })
            .is_err());
        assert!(g
            .check(&GpsReport {
                hdop: Some(f64::NAN),
                ..good()
            })
            .is_err());
        assert!(g
            .check(&GpsReport {
                h_acc_m: Some(5.1),
                ..good()
            })
            .is_err());
        assert!(g
            .check(&GpsReport {
                vel_acc_m_s: Some(1.1),
                ..good()
            })
            .is_err());
        assert!(g
            .check(&GpsReport {
                h_acc_m: None,
                vel_acc_m_s: None,
                ..good()
            })
            .is_ok());
    }

    #[test]
    fn given_healthy_when_reports_stop_then_lost_after_the_timeout() {
        let mut g = GpsHealth::new(&GpsConfig::default());
        feed(&mut g, 0.0, 12.0, &good());
        assert_eq!(g.on_time(13.4, false), None);
        assert_eq!(g.state(), GpsState::Healthy);
        assert_eq!(g.on_time(13.6, false), Some(GpsFail::Timeout));
        assert_eq!(g.state(), GpsState::Lost);
    }

    #[test]
    fn forced_outage_overrides_good_reports() {
        let mut g = GpsHealth::new(&GpsConfig::default());
        feed(&mut g, 0.0, 12.0, &good());
        assert_eq!(g.on_report(12.2, &good(), true), Err(GpsFail::Forced));
        assert_eq!(g.state(), GpsState::Lost);
    }
}

#[cfg(test)]
mod props {
    use super::*;
    use proptest::prelude::*;

    #[derive(Debug, Clone)]
    enum Step {
        Report {
            dt_s: f64,
            report: GpsReport,
            forced: bool,
        },
        Time {
            dt_s: f64,
            forced: bool,
        },
    }

    fn report() -> impl Strategy<Value = GpsReport> {
        let float = || {
            prop_oneof![
                4 => 0.0..8.0f64,
                1 => Just(f64::NAN),
                1 => Just(f64::INFINITY),
                1 => Just(-1.0),
            ]
        };
        (
            0u8..=8,
            prop::option::of(0u8..=20),
            prop::option::of(float()),
            prop::option::of(float()),
            prop::option::of(float()),
        )
            .prop_map(
                |(fix_type, satellites, hdop, h_acc_m, vel_acc_m_s)| GpsReport {
                    boot_s: None,
                    fix_type,
                    satellites,
                    hdop,
                    h_acc_m,
                    vel_acc_m_s,
                    speed_m_s: None,
                    course_rad: None,
                    lat_deg: 0.0,
                    lon_deg: 0.0,
                    alt_m: 0.0,
                },
            )
    }

    fn step() -> impl Strategy<Value = Step> {
        prop_oneof![
            4 => (0.0..2.0f64, report(), prop::bool::weighted(0.05))
                .prop_map(|(dt_s, report, forced)| Step::Report { dt_s, report, forced }),
            1 => (0.0..3.0f64, prop::bool::weighted(0.05))
                .prop_map(|(dt_s, forced)| Step::Time { dt_s, forced }),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        /// Whatever the reports and their timing: healthy only while the last
        /// report passed, no timeout or forced outage came after it, and every
        /// report for `healthy_after_s` before it passed too; once it has been
        /// healthy it is never "acquiring" again.
        #[test]
        fn never_healthy_while_the_last_report_fails(
            steps in prop::collection::vec(step(), 1..300),
            healthy_after_s in prop_oneof![Just(0.0), Just(2.0), Just(10.0)],
        ) {
            let cfg = GpsConfig { healthy_after_s, ..GpsConfig::default() };
            let mut g = GpsHealth::new(&cfg);
            let mut t = 0.0;
            let mut last_passed = false;
            let mut passing_since: Option<f64> = None;
            let mut was_healthy = false;
            for s in steps {
                match s {
                    Step::Report { dt_s, report, forced } => {
                        t += dt_s;
                        let verdict = g.on_report(t, &report, forced);
                        prop_assert_eq!(verdict.is_ok(), !forced && g.check(&report).is_ok());
                        last_passed = verdict.is_ok();
                        passing_since = if last_passed { passing_since.or(Some(t)) } else { None };
                    }
                    Step::Time { dt_s, forced } => {
                        t += dt_s;
                        if g.on_time(t, forced).is_some() {
                            last_passed = false;
                            passing_since = None;
                        }
                    }
                }
                let state = g.state();
                if state == GpsState::Healthy {
                    prop_assert!(last_passed, "healthy after a failing report at {t}");
                    let since = passing_since.unwrap_or(f64::INFINITY);
                    prop_assert!(t - since >= healthy_after_s - 1e-9, "healthy after {} s", t - since);
                    was_healthy = true;
                } else if was_healthy {
                    prop_assert_eq!(state, GpsState::Lost);
                }
            }
        }
    }
}
