//! The magnetometer path: pending samples, the Earth's field, the model
//! and the fused heading, and what is trained on.

use crate::core::telemetry::{self, MagSample};
use crate::estimator::align::{Attitude, Lookup};
use crate::estimator::angle;
use crate::estimator::anomaly::{self, Verdict};
use crate::estimator::compensator::field::Calibration;
use crate::estimator::compensator::{CompInput, Estimate};
use crate::estimator::fusion::{Systematic, Trained};
use crate::estimator::gps::GpsState;
use crate::estimator::heading::{self, field_is_plausible, EarthField};
use crate::estimator::mag_timing;
use crate::estimator::reference::Reference;

use super::{Bridge, Event, MagEvent, Observer, Refusal};

/// A magnetometer sample waiting for an attitude that brackets it.
#[derive(Debug, Clone, Copy)]
pub(super) struct PendingMag {
    /// When the field was measured: its stamp less the magnetometer's delay.
    t_s: f64,
    stamp_s: f64,
    field: [f64; 3],
}

impl Bridge {
    /// While GPS is healthy, hands the fused heading's track to the gyro
    /// when ATTITUDE's yaw changes are the worse (it keeps the compass's
    /// error), and back when they are not; each hand-over is continuous.
    fn choose_base(&mut self, t_s: f64, compensated_rad: f64, attitude_yaw_rad: f64) {
        let inertial = &self.inertial;
        self.base_choice
            .observe(t_s, compensated_rad, attitude_yaw_rad, |a, b| {
                inertial.gyro_increment(a, b)
            });
        match (self.base_choice.gyro_preferred(), self.base.on_gyro()) {
            (true, false) => {
                tracing::info!(
                    t_s,
                    scores_deg = ?self.base_choice.scores_deg(),
                    "the gyro carries the heading: ATTITUDE's yaw turns with the compass"
                );
                self.base.to_gyro(t_s, attitude_yaw_rad);
            }
            (false, true) => {
                tracing::info!(t_s, "ATTITUDE carries the heading again");
                self.base
                    .to_attitude(t_s, attitude_yaw_rad, |a, t| inertial.carry(a, t));
            }
            _ => {}
        }
    }

    pub(super) fn on_mag(&mut self, m: MagSample, obs: &mut dyn Observer) {
        if m.compass == telemetry::CompassId::RawImu {
            self.raw_imu_seen = true;
        }
        if !telemetry::compass_matches(
            self.cfg.input.compass,
            m.compass,
            self.px4(),
            self.raw_imu_seen,
        ) {
            return;
        }
        if self.compass_in_use != Some(m.compass) {
            if let Some(want) = self.expect_compass.take() {
                if want != m.compass {
                    self.forget(&format!(
                        "saved state is for compass {want:?}, this one is {:?}",
                        m.compass
                    ));
                }
            }
            self.compass_in_use = Some(m.compass);
        }
        let stamp_s = match m.boot_s {
            Some(b) => self.clock.map(b, self.recv_us),
            None => self.clock.now_s(),
        };
        match self.inertial.classify_mag(stamp_s, m.field_body_mgauss) {
            mag_timing::MagSample::Repeat => {
                self.counters.mag_repeated += 1;
                return;
            }
            mag_timing::MagSample::Invalid => {
                self.counters.mag_samples += 1;
                self.counters.mag_skipped_invalid += 1;
                return;
            }
            // Held: the same field for long, a still vehicle: a sample.
            mag_timing::MagSample::Fresh | mag_timing::MagSample::Held => {}
        }
        self.counters.mag_samples += 1;
        let t_s = self.inertial.mag_time_s(stamp_s);
        let mut field = m.field_body_mgauss;
        if let Some(d) = self.denoisers.as_mut() {
            for (v, den) in field.iter_mut().zip(d.iter_mut()) {
                *v = den.push(*v);
            }
        }
        if self.pending.len() == Self::MAX_PENDING {
            self.drain_pending(true, obs);
        }
        self.pending.push_back(PendingMag {
            t_s,
            stamp_s,
            field,
        });
        self.drain_pending(false, obs);
    }

    /// Processes waiting samples that an attitude now brackets; with `force`,
    /// or once a sample has waited longer than the allowed attitude age, the
    /// newest attitude is used if it is recent enough, else the sample is skipped.
    pub(super) fn drain_pending(&mut self, force: bool, obs: &mut dyn Observer) {
        let max_age = self.cfg.input.max_attitude_age_s;
        while let Some(p) = self.pending.front().copied() {
            let waited_out = force || self.clock.now_s() - p.t_s > max_age;
            let att = match self.attitudes.at(p.t_s) {
                Lookup::Found(a) => Some(a),
                Lookup::NotYet if waited_out => self.attitudes.nearest_recent(p.t_s),
                Lookup::NotYet => return,
                Lookup::TooOld => None,
            };
            self.pending.pop_front();
            match att {
                Some(a) => self.process_mag(p, a, obs),
                None => self.counters.mag_skipped_no_attitude += 1,
            }
        }
    }

    fn earth_field(&mut self) -> Option<EarthField> {
        let (lat, lon, alt) = self.position?;
        let unix_s = self.recv_us as f64 * 1e-6;
        let stale = match &self.earth {
            None => true,
            Some((_, elat, elon, eunix)) => {
                heading::distance_m(*elat, *elon, lat, lon) > 5_000.0
                    || (unix_s - eunix).abs() > 30.0 * 86_400.0
            }
        };
        if stale {
            if let Some(f) = heading::earth_field(lat, lon, alt, unix_s) {
                if f.date_clamped && self.earth.is_none() {
                    tracing::info!(
                        "log date outside the World Magnetic Model's validity: date clamped"
                    );
                }
                self.earth = Some((f, lat, lon, unix_s));
            }
        }
        self.earth.as_ref().map(|e| e.0)
    }

    fn process_mag(&mut self, p: PendingMag, att: Attitude, obs: &mut dyn Observer) {
        let wmm = self.earth_field();
        let declination = match (self.cfg.heading.declination_deg, wmm) {
            (Some(d), _) => d.to_radians(),
            (None, Some(f)) => f.declination_rad,
            (None, None) => {
                self.counters.mag_skipped_no_declination += 1;
                return;
            }
        };
        let magnitude = p.field.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !field_is_plausible(magnitude, wmm.map(|f| f.ned_mgauss)) {
            self.counters.mag_skipped_implausible_field += 1;
            obs.event(&Event::Refused {
                t_s: p.t_s,
                why: Refusal::ImplausibleField {
                    magnitude_mgauss: magnitude,
                },
            });
            return;
        }
        // Levelled with our tilt or the autopilot's, whichever is more
        // certain now; a tilt less certain than training's adds its heading
        // error at this inclination to the sample's variance.
        let Some(tilt) = self
            .inertial
            .tilt_choice(p.t_s, (att.roll_rad, att.pitch_rad))
        else {
            self.counters.mag_skipped_invalid += 1;
            return;
        };
        let (roll, pitch) = (tilt.roll_rad, tilt.pitch_rad);
        let magnetic = heading::magnetic_heading(p.field, roll, pitch);
        let raw = angle::wrap_pi(magnetic + declination);
        if !raw.is_finite() {
            self.counters.mag_skipped_invalid += 1;
            return;
        }
        self.inertial.observe_mag_heading(p.stamp_s, raw);
        let tilt_variance_rad2 = wmm.map_or(0.0, |f| {
            self.inertial
                .tilt_heading_variance_rad2(&tilt, magnetic, f.inclination_rad)
        });
        // A configured declination overrides the WMM's: turn the horizontal
        // field to it, so field models and the raw heading agree on north.
        let earth_ned = wmm.map(|f| {
            let [n, e, d] = f.ned_mgauss;
            let horizontal = n.hypot(e);
            [
                horizontal * declination.cos(),
                horizontal * declination.sin(),
                d,
            ]
        });
        let x = CompInput {
            t_s: p.t_s,
            raw_heading_rad: raw,
            roll_rad: roll,
            pitch_rad: pitch,
            field_body_mgauss: p.field,
            current_a: self.current_a,
            declination_rad: declination,
            earth_field_ned_mgauss: earth_ned,
        };
        let mut compensated = self.model.predict(&x);
        let predicted = self.model.predicted_uncertainty(&x);
        match self.readiness.at_input(compensated.heading_rad, &predicted) {
            Some(Ok(())) => tracing::info!(t_s = p.t_s, "model ready at this heading and attitude"),
            Some(Err(why)) => tracing::warn!(t_s = p.t_s, "heading withheld: {why}"),
            None => {}
        }
        let gps = self.gps.state();
        let cal = earth_ned.and_then(|_| self.model.calibration());
        let departure = earth_ned.and_then(|ned| {
            anomaly::departure(p.field, roll, pitch, self.current_a, ned, cal.as_ref())
        });
        let verdict = self
            .anomaly
            .assess(p.t_s, departure, gps == GpsState::Healthy);
        // A disturbed field says nothing about whose tilt is off.
        if gps != GpsState::Healthy && verdict == Verdict::Normal {
            self.weigh_tilts_by_the_field(&p, att, earth_ned, cal.as_ref());
        }
        // The heading error an anomalous field can cause is not noise: it
        // is added after the fusion, not averaged by it.
        let mut anomaly_variance_rad2 = 0.0;
        match verdict {
            Verdict::Normal => {}
            Verdict::Inflate {
                extra_variance_rad2,
            } => {
                self.counters.anomaly_inflated += 1;
                anomaly_variance_rad2 = extra_variance_rad2;
            }
            Verdict::Stop => self.counters.anomaly_stopped += 1,
        }
        self.anomaly_stop = verdict == Verdict::Stop;
        let healthy = gps == GpsState::Healthy;
        if healthy && verdict != Verdict::Normal {
            self.counters.training_skipped_anomaly += 1;
        }
        let reference = if healthy && verdict == Verdict::Normal {
            self.training_reference(p.t_s, att.yaw_rad, &compensated, obs)
        } else {
            None
        };
        let trained = reference.is_some();
        let mut accepted = None;
        if let Some(r) = reference {
            let reference = r.yaw_rad;
            if self.readiness.settled() {
                self.ageing.on_trained(
                    p.t_s,
                    &x,
                    self.model.as_ref(),
                    self.cfg.output.fusion_tau_s,
                );
                self.fusion.set_ageing(self.ageing.curve());
            }
            let outcome = self.model.train(&x, reference);
            if outcome.accepted {
                accepted = Some(Trained {
                    reference_rad: reference,
                    track_gap_rad: r.track_gap_rad,
                });
                self.counters.training_samples += 1;
                self.readiness.record(reference, outcome.innovation_rad);
            } else {
                self.counters.training_rejected += 1;
            }
        }
        // A stopped sample's heading is not believed: the fusion keeps what
        // it had, and nothing is sent until the field is normal again.
        if !self.anomaly_stop {
            // Scored and switched only on samples the training gate let
            // through: a glitching ATTITUDE is neither judged nor anchored on.
            if trained {
                self.choose_base(p.t_s, compensated.heading_rad, att.yaw_rad);
            }
            // Without GPS the gyro's bias is checked by the heading we have
            // earned: not by ATTITUDE, which follows what we send.
            if !healthy && self.readiness.verdict().is_ok() {
                self.inertial.check_gyro_with_heading(
                    p.t_s,
                    compensated.heading_rad,
                    compensated.variance_rad2 + anomaly_variance_rad2 + tilt_variance_rad2,
                );
            }
            let inertial = &self.inertial;
            let base = self
                .base
                .yaw(p.t_s, att.yaw_rad, |a, t| inertial.carry(a, t));
            let horizontal_mg = earth_ned.map_or_else(
                || {
                    let [n, e, _] = heading::level_field(p.field, roll, pitch);
                    n.hypot(e)
                },
                |[n, e, _]| n.hypot(e),
            );
            self.fusion.set_horizontal_field_mg(horizontal_mg);
            self.fusion.update(
                p.t_s,
                &compensated,
                base,
                accepted,
                self.readiness.standing(),
                Systematic {
                    anomaly_variance_rad2,
                    tilt_variance_rad2,
                    yaw_rate_rad_s: self.inertial.yaw_rate_rad_s().unwrap_or(0.0),
                    delay_variance_s2: self.inertial.mag_delay_variance_s2(),
                },
            );
        }
        compensated.variance_rad2 += anomaly_variance_rad2 + tilt_variance_rad2;
        obs.event(&Event::Mag(MagEvent {
            t_s: p.t_s,
            raw_rad: raw,
            compensated,
            reference_rad: att.yaw_rad,
            tilt,
            gps,
            trained,
            anomaly: verdict,
        }));
    }

    /// Without GPS: how far the field levelled with our tilt, and with the
    /// autopilot's, is from its normal inclination, for the next tilt choice.
    fn weigh_tilts_by_the_field(
        &mut self,
        p: &PendingMag,
        att: Attitude,
        earth_ned: Option<[f64; 3]>,
        cal: Option<&Calibration>,
    ) {
        // An uncalibrated field's inclination turns with the iron as the
        // vehicle turns: it tells too little of the tilt.
        let (Some(ned), Some(cal)) = (earth_ned, cal) else {
            return;
        };
        let offset = |(roll, pitch): (f64, f64)| {
            anomaly::departure(p.field, roll, pitch, self.current_a, ned, Some(cal))
                .and_then(|d| self.anomaly.inclination_offset_rad(&d))
        };
        let own = self.inertial.own_roll_pitch(p.t_s).and_then(offset);
        let autopilot = offset((att.roll_rad, att.pitch_rad));
        self.inertial
            .observe_field_inclination(p.t_s, own, autopilot);
    }

    /// The training gate: the reference to train a sample at `t_s` on, or
    /// `None` (counted, with an event) when GPS positions were jumping or the
    /// attitude's yaw is suspect around this time.
    fn training_reference(
        &mut self,
        t_s: f64,
        yaw_rad: f64,
        predicted: &Estimate,
        obs: &mut dyn Observer,
    ) -> Option<Reference> {
        if self.positions.suspect(t_s) {
            self.counters.training_skipped_gps_jump += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::SuspectGps,
            });
            return None;
        }
        let (reference, judged) = self
            .reference
            .reference(t_s, yaw_rad, predicted.heading_rad);
        if let Some((step_rad, followed)) = judged {
            if followed {
                self.counters.reference_steps_followed += 1;
            } else {
                self.counters.reference_steps_ignored += 1;
            }
            tracing::warn!(
                t_s,
                step_deg = step_rad.to_degrees(),
                followed,
                "the autopilot's yaw stepped without turning: {}",
                if followed {
                    "the magnetometer agrees with the new yaw, following it"
                } else {
                    "the magnetometer does not agree, training on the yaw without the step"
                }
            );
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::ReferenceStep { step_rad, followed },
            });
        }
        let Some(attitude_yaw) = reference else {
            self.counters.training_skipped_attitude_jump += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::SuspectReference,
            });
            return None;
        };
        let free = self.inertial.compass_free_at(t_s);
        let r = self.training.combine(attitude_yaw, &free);
        if !(r.sigma_rad() <= self.cfg.training.max_reference_sigma_deg.to_radians()) {
            self.counters.training_skipped_reference_sigma += 1;
            obs.event(&Event::Refused {
                t_s,
                why: Refusal::UncertainReference {
                    sigma_rad: r.sigma_rad(),
                },
            });
            return None;
        }
        self.inertial.learn_gyro(t_s, r.yaw_rad, r.variance_rad2);
        Some(r)
    }
}
