//! Attitude at the magnetometer's time. ATTITUDE and the magnetometer arrive
//! at different times and rates (1 to 50 Hz); the attitude is interpolated to
//! each magnetometer sample's time, on the circle for the angles.

use std::collections::VecDeque;

use crate::estimator::angle;

/// An attitude on the core's clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Attitude {
    pub t_s: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
}

/// What became of a lookup.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lookup {
    /// Interpolated between two attitudes, or taken from one within the allowed age.
    Found(Attitude),
    /// The newest attitude is older than `t` but not by more than the allowed
    /// age: a later ATTITUDE may still bracket it.
    NotYet,
    /// No attitude close enough in time: the sample is skipped.
    TooOld,
}

/// A short history of attitudes, oldest first.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct AttitudeHistory {
    buf: VecDeque<Attitude>,
    max_age_s: f64,
}

impl AttitudeHistory {
    const CAPACITY: usize = 256;

    pub fn new(max_age_s: f64) -> Self {
        AttitudeHistory {
            buf: VecDeque::with_capacity(Self::CAPACITY),
            max_age_s,
        }
    }

    /// Adds an attitude; one older than the newest is dropped (reordered input).
    pub fn push(&mut self, a: Attitude) {
        if let Some(last) = self.buf.back() {
            if a.t_s < last.t_s {
                return;
            }
            if a.t_s == last.t_s {
                self.buf.pop_back();
            }
        }
        if self.buf.len() == Self::CAPACITY {
            self.buf.pop_front();
        }
        self.buf.push_back(a);
    }

    pub fn latest(&self) -> Option<&Attitude> {
        self.buf.back()
    }

    /// Attitude at time `t_s`.
    pub fn at(&self, t_s: f64) -> Lookup {
        let Some(last) = self.buf.back() else {
            return Lookup::TooOld;
        };
        if t_s >= last.t_s {
            return if t_s - last.t_s <= self.max_age_s {
                if t_s == last.t_s {
                    Lookup::Found(*last)
                } else {
                    Lookup::NotYet
                }
            } else {
                Lookup::TooOld
            };
        }
        // First attitude at or after t (the buffer is sorted by time).
        let i = self.buf.partition_point(|a| a.t_s < t_s);
        let after = self.buf[i];
        if i == 0 {
            return if after.t_s - t_s <= self.max_age_s {
                Lookup::Found(Attitude { t_s, ..after })
            } else {
                Lookup::TooOld
            };
        }
        let before = self.buf[i - 1];
        let span = after.t_s - before.t_s;
        if span > 2.0 * self.max_age_s {
            // A gap: use the nearer end if it is close enough.
            let (near, age) = if t_s - before.t_s <= after.t_s - t_s {
                (before, t_s - before.t_s)
            } else {
                (after, after.t_s - t_s)
            };
            return if age <= self.max_age_s {
                Lookup::Found(Attitude { t_s, ..near })
            } else {
                Lookup::TooOld
            };
        }
        let f = if span > 0.0 {
            (t_s - before.t_s) / span
        } else {
            0.0
        };
        Lookup::Found(Attitude {
            t_s,
            roll_rad: angle::lerp(before.roll_rad, after.roll_rad, f),
            pitch_rad: before.pitch_rad + f * (after.pitch_rad - before.pitch_rad),
            yaw_rad: angle::lerp(before.yaw_rad, after.yaw_rad, f),
        })
    }

    /// The newest attitude if it is no older than the allowed age at `t_s`:
    /// the fallback once waiting for a bracketing attitude is over.
    pub fn nearest_recent(&self, t_s: f64) -> Option<Attitude> {
        let last = self.buf.back()?;
        (t_s - last.t_s <= self.max_age_s).then_some(Attitude { t_s, ..*last })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn att(t: f64, yaw_deg: f64) -> Attitude {
        Attitude {
            t_s: t,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: yaw_deg.to_radians(),
        }
    }

    #[test]
    fn interpolates_yaw_across_the_seam() {
        let mut h = AttitudeHistory::new(0.5);
        h.push(att(1.0, 170.0));
        h.push(att(1.2, -170.0));
        let Lookup::Found(a) = h.at(1.1) else {
            panic!()
        };
        assert!((a.yaw_rad.abs().to_degrees() - 180.0).abs() < 1e-9);
    }

    #[test]
    fn newer_than_the_newest_waits_then_is_too_old() {
        let mut h = AttitudeHistory::new(0.5);
        h.push(att(1.0, 10.0));
        assert_eq!(h.at(1.3), Lookup::NotYet);
        assert_eq!(h.at(1.6), Lookup::TooOld);
        assert!(h.nearest_recent(1.3).is_some());
        assert!(h.nearest_recent(1.6).is_none());
    }

    #[test]
    fn a_gap_uses_the_nearer_end_or_skips() {
        let mut h = AttitudeHistory::new(0.5);
        h.push(att(1.0, 10.0));
        h.push(att(5.0, 50.0));
        let Lookup::Found(a) = h.at(1.2) else {
            panic!()
        };
        assert!((a.yaw_rad.to_degrees() - 10.0).abs() < 1e-9);
        assert_eq!(h.at(3.0), Lookup::TooOld);
    }

    #[test]
    fn empty_history_skips() {
        assert_eq!(AttitudeHistory::new(0.5).at(0.0), Lookup::TooOld);
    }
}
