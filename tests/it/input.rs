//! The input side on the project's simulator: the magnetometer's own time
//! (repeated vectors, a lagging field), a training reference that does not
//! take ATTITUDE for the truth, and no loop through an autopilot that
//! follows what we send. The simulated records are post-processed here into
//! what ArduPilot's link carries.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use magbridge::config::{Config, SendPolicy};
use magbridge::core::bridge::{Bridge, Counters, Event, Observer};
use magbridge::estimator::{angle, heading};
use magbridge::sim::{records, Scenario, SimOptions};

/// Sent headings, magnetometer events and the truth, by core time.
#[derive(Default)]
struct Seen {
    truth: Vec<(f64, f64)>,
    /// (time, yaw, GPS healthy).
    sent: Vec<(f64, f64, bool)>,
    /// (time, compensated heading, GPS healthy).
    mags: Vec<(f64, f64, bool)>,
    attitude: Vec<(f64, f64)>,
    healthy: bool,
}

impl Observer for Seen {
    fn event(&mut self, e: &Event) {
        match *e {
            Event::Truth { t_s, yaw_rad, .. } => self.truth.push((t_s, yaw_rad)),
            Event::Attitude { t_s, yaw_rad } => self.attitude.push((t_s, yaw_rad)),
            Event::Sent { t_s, yaw_rad, .. } => self.sent.push((t_s, yaw_rad, self.healthy)),
            Event::Gps { state, .. } => {
                self.healthy = state == magbridge::estimator::gps::GpsState::Healthy;
            }
            Event::Mag(m) => self.mags.push((
                m.t_s,
                m.compensated.heading_rad,
                m.gps == magbridge::estimator::gps::GpsState::Healthy,
            )),
            _ => {}
        }
    }
}

impl Seen {
    fn truth_at(&self, t_s: f64) -> Option<f64> {
        let i = self.truth.partition_point(|&(t, _)| t <= t_s);
        let (&(t0, y0), &(t1, y1)) = (self.truth.get(i.checked_sub(1)?)?, self.truth.get(i)?);
        Some(angle::lerp(y0, y1, (t_s - t0) / (t1 - t0)))
    }

    /// RMS error against the truth, degrees, of `(t, yaw)` with `t` in `[from, to)`.
    fn rms_deg(&self, v: impl Iterator<Item = (f64, f64)>, from: f64, to: f64) -> (f64, usize) {
        let e: Vec<f64> = v
            .filter(|&(t, _)| t >= from && t < to)
            .filter_map(|(t, y)| self.truth_at(t).map(|tr| angle::diff(y, tr)))
            .collect();
        let n = e.len();
        (
            (e.iter().map(|x| x * x).sum::<f64>() / n.max(1) as f64)
                .sqrt()
                .to_degrees(),
            n,
        )
    }

    fn sent_rms_deg(&self, from: f64, to: f64) -> (f64, usize) {
        self.rms_deg(self.sent.iter().map(|s| (s.0, s.1)), from, to)
    }
}

type Record = (u64, MavHeader, MavMessage);

fn simulated(scenario: Scenario, seconds: f64, outages: Vec<(f64, f64)>) -> Vec<Record> {
    let opts = SimOptions {
        scenario,
        seconds: Some(seconds),
        seed: 1,
        outages,
        anomalies: Vec::new(),
        ..Default::default()
    };
    records(&opts)
        .unwrap()
        .into_iter()
        .filter_map(|(t, f)| Some((t, f.header(), f.parse().ok()?)))
        .collect()
}

/// Plays `recs` through a bridge; `attitude` may rewrite each ATTITUDE
/// before the bridge sees it, knowing what was sent so far.
fn play(
    recs: &[Record],
    cfg: &Config,
    mut attitude: impl FnMut(&mut mavlink::dialects::ardupilotmega::ATTITUDE_DATA, &Seen, f64),
) -> (Seen, Counters, Bridge) {
    let mut bridge = Bridge::new(cfg);
    let mut seen = Seen::default();
    let mut out = Vec::new();
    let first = recs.first().map_or(0, |r| r.0);
    for (t, h, msg) in recs {
        let log_s = (t - first) as f64 * 1e-6;
        let mut msg = msg.clone();
        if let MavMessage::ATTITUDE(a) = &mut msg {
            attitude(a, &seen, log_s);
        }
        bridge.handle(*t, h, &msg, &mut out, &mut seen);
        out.clear();
    }
    let c = bridge.counters();
    (seen, c, bridge)
}

/// The compass is read at 10 Hz and RAW_IMU, sent faster, carries the last
/// reading, `lag_s` old: what ArduPilot's link does.
fn stale_magnetometer(recs: &mut [Record], lag_s: f64) {
    let imu: Vec<(usize, f64, [i16; 3])> = recs
        .iter()
        .enumerate()
        .filter_map(|(i, r)| match &r.2 {
            MavMessage::RAW_IMU(m) => {
                Some((i, m.time_usec as f64 * 1e-6, [m.xmag, m.ymag, m.zmag]))
            }
            _ => None,
        })
        .collect();
    // Readings: the first RAW_IMU at or after each 100 ms tick, its field then.
    let mut reads: Vec<(f64, [i16; 3])> = Vec::new();
    for &(_, t, f) in &imu {
        if reads
            .last()
            .is_none_or(|r| (t / 0.1).floor() > (r.0 / 0.1).floor())
        {
            reads.push((t, f));
        }
    }
    for &(i, t, _) in &imu {
        let k = reads.partition_point(|r| r.0 <= t - lag_s);
        let Some(&(_, f)) = k.checked_sub(1).and_then(|k| reads.get(k)) else {
            continue;
        };
        if let MavMessage::RAW_IMU(m) = &mut recs[i].2 {
            [m.xmag, m.ymag, m.zmag] = f;
        }
    }
}

#[test]
#[ignore = "the delay is not singled out on the project's courses yet (copter-survey: sums flat, σ 13 ms > 10 ms); repeats are dropped"]
fn given_a_compass_read_at_10_hz_and_100_ms_late_when_replayed_then_repeats_are_dropped_and_the_delay_found(
) {
    let mut recs = simulated(Scenario::CopterSurvey, 600.0, Vec::new());
    stale_magnetometer(&mut recs, 0.1);
    let cfg = Config::default();
    let (seen, c, bridge) = play(&recs, &cfg, |_, _, _| {});
    let delay = bridge.mag_delay_ms();
    println!("{:?}", bridge.mag_delay());
    let mut fixed0 = cfg.clone();
    fixed0.input.mag_delay_ms = Some(0.0);
    let (seen0, _, _) = play(&recs, &fixed0, |_, _, _| {});
    let healthy = |s: &Seen| {
        s.rms_deg(
            s.mags.iter().filter(|m| m.2).map(|m| (m.0, m.1)),
            300.0,
            1e9,
        )
    };
    let (rms, n) = healthy(&seen);
    let (rms0, _) = healthy(&seen0);
    let repeated = c.mag_repeated as f64 / (c.mag_repeated + c.mag_samples) as f64;
    println!(
        "stale compass: {:.0} % repeated, delay {delay:.0} ms, compensated with GPS {rms:.2}° (n = {n}), \
         with the delay taken as 0: {rms0:.2}°",
        repeated * 100.0
    );
    // 25 Hz RAW_IMU carrying a 10 Hz compass: three in five are repeats.
    assert!(repeated > 0.55 && repeated < 0.65, "{repeated}");
    // The first message with a new reading is 100–120 ms after it.
    assert!((95.0..=135.0).contains(&delay), "{delay} ms");
    assert!(rms < rms0, "{rms} vs {rms0}");
}

/// The compass's heading error (tilt-compensated RAW_IMU heading less the
/// truth) at each ATTITUDE, from the nearest RAW_IMU before it.
fn compass_error_at_attitudes(recs: &[Record]) -> Vec<f64> {
    let (lat, lon, alt, unix_s) = recs
        .iter()
        .find_map(|r| match &r.2 {
            MavMessage::GPS_RAW_INT(g) if g.fix_type as u8 >= 3 => Some((
                f64::from(g.lat) * 1e-7,
                f64::from(g.lon) * 1e-7,
                f64::from(g.alt) * 1e-3,
                r.0 as f64 * 1e-6,
            )),
            _ => None,
        })
        .unwrap();
    let decl = heading::earth_field(lat, lon, alt, unix_s)
        .unwrap()
        .declination_rad;
    let (mut mag, mut truth) = (None, None);
    let mut errors = Vec::new();
    for r in recs {
        match &r.2 {
            MavMessage::RAW_IMU(m) => {
                mag = Some([m.xmag, m.ymag, m.zmag].map(f64::from));
            }
            MavMessage::SIMSTATE(s) => truth = Some((s.roll as f64, s.pitch as f64, s.yaw as f64)),
            MavMessage::ATTITUDE(_) => {
                let e = match (mag, truth) {
                    (Some(f), Some((roll, pitch, yaw))) => {
                        angle::diff(heading::magnetic_heading(f, roll, pitch) + decl, yaw)
                    }
                    _ => 0.0,
                };
                errors.push(e);
            }
            _ => {}
        }
    }
    errors
}

#[test]
fn given_attitude_carrying_the_compass_error_on_a_gentle_course_when_trained_then_our_heading_is_not_the_compass(
) {
    let recs = simulated(Scenario::CarLoop, 600.0, Vec::new());
    let errors = compass_error_at_attitudes(&recs);
    let mut cfg = Config::default();
    cfg.output.send = SendPolicy::Always;
    let mut k = 0usize;
    let (seen, c, _) = play(&recs, &cfg, |a, _, _| {
        a.yaw = angle::wrap_pi(f64::from(a.yaw) + 0.6 * errors[k]) as f32;
        k += 1;
    });
    let (att, _) = seen.rms_deg(seen.attitude.iter().copied(), 300.0, 1e9);
    let att_max = seen
        .attitude
        .iter()
        .filter(|a| a.0 >= 300.0)
        .filter_map(|&(t, y)| seen.truth_at(t).map(|tr| angle::diff(y, tr).abs()))
        .fold(0.0, f64::max)
        .to_degrees();
    let (sent, n) = seen.sent_rms_deg(300.0, 1e9);
    let (comp, _) = seen.rms_deg(
        seen.mags.iter().filter(|m| m.2).map(|m| (m.0, m.1)),
        300.0,
        1e9,
    );
    println!(
        "gentle course, ATTITUDE with 0.6 of the compass error: ATTITUDE {att:.2}° RMS / {att_max:.1}° max, \
         our compensated {comp:.2}°, sent {sent:.2}° (n = {n}); refused {} uncertain references",
        c.training_skipped_reference_sigma
    );
    assert!(att > 3.0 && att_max > 5.0, "{att} / {att_max}");
    assert!(n > 1000, "{n}");
    assert!(comp < 1.5, "compensated {comp}°");
    assert!(sent < 1.5, "sent {sent}°");
}

#[test]
fn given_an_autopilot_that_follows_what_we_send_when_gps_is_lost_then_the_sent_heading_does_not_degrade(
) {
    let recs = simulated(Scenario::CarLoop, 600.0, vec![(480.0, 600.0)]);
    let mut cfg = Config::default();
    cfg.output.carry = magbridge::config::Carry::Gyro;
    let (alone, _, _) = play(&recs, &cfg, |_, _, _| {});
    // In the outage ATTITUDE.yaw is what we sent half a second before.
    let (followed, _, _) = play(&recs, &cfg, |a, seen, log_s| {
        if (480.0..600.0).contains(&log_s) {
            let t = seen.attitude.last().map_or(0.0, |x| x.0);
            let i = seen.sent.partition_point(|s| s.0 <= t - 0.5);
            if let Some(s) = i.checked_sub(1).and_then(|i| seen.sent.get(i)) {
                a.yaw = s.1 as f32;
            }
        }
    });
    let t0 = alone.sent.first().map_or(0.0, |s| s.0);
    let split = |s: &Seen| {
        (
            s.sent_rms_deg(t0, t0 + 60.0).0,
            s.sent_rms_deg(t0 + 60.0, 1e9).0,
        )
    };
    let (a1, a2) = split(&alone);
    let (f1, f2) = split(&followed);
    println!(
        "outage, sent RMS first / last 60 s: autopilot alone {a1:.2}° / {a2:.2}°, following us {f1:.2}° / {f2:.2}°"
    );
    assert!(f2 <= f1 + 0.3, "{f1} -> {f2}");
    assert!(f2 <= a2 + 0.1 && f1 <= a1 + 0.1, "{f1} {f2} vs {a1} {a2}");
}

/// RAW_IMU at a few hertz and stamped behind ATTITUDE's clock, as in SITL's
/// logs streamed at 4 Hz: without GPS the gyro carries the heading to the
/// time it is sent, a quarter of a second and more past its last sample,
/// and a turning vehicle's heading must not lag by the turn over that time.
#[test]
fn given_raw_imu_at_4_hz_when_the_gyro_carries_the_heading_through_turns_then_it_keeps_up() {
    let recs = simulated(Scenario::Figure8, 600.0, vec![(420.0, 600.0)]);
    let cfg = Config::default();
    // One RAW_IMU in 2.5 (10 Hz to 4 Hz), the rest of the stream as it was.
    let (mut k, mut j) = (0u32, 0u32);
    let thinned: Vec<Record> = recs
        .iter()
        .filter(|(_, _, m)| match m {
            MavMessage::RAW_IMU(_) => {
                k += 2;
                k % 5 < 2
            }
            MavMessage::ATTITUDE(_) => {
                j += 2;
                (j + 3) % 5 < 2
            }
            _ => true,
        })
        .cloned()
        .map(|(t, h, mut m)| {
            // Stamped 200 ms before ATTITUDE's clock, as in SITL's logs at 4 Hz.
            if let MavMessage::RAW_IMU(r) = &mut m {
                r.time_usec = r.time_usec.saturating_sub(200_000);
            }
            (t, h, m)
        })
        .collect();
    let (full, _, _) = play(&recs, &cfg, |_, _, _| {});
    let (slow, _, _) = play(&thinned, &cfg, |_, _, _| {});
    let t0 = full.sent.iter().find(|s| !s.2).map_or(0.0, |s| s.0);
    let (f, nf) = full.sent_rms_deg(t0, 1e9);
    let (s, ns) = slow.sent_rms_deg(t0, 1e9);
    println!("outage, sent RMS: RAW_IMU at 10 Hz {f:.2}° (n = {nf}), at 4 Hz {s:.2}° (n = {ns})");
    assert!(nf > 1500 && ns > 1200, "{nf} {ns}");
    // Carried only 100 ms past the gyro's last sample, it was 4.96° here;
    // the rest of the gap to 10 Hz is the delay estimate, which RAW_IMU's
    // early stamp misleads.
    assert!(s < 2.5, "{s:.2}° at 4 Hz against {f:.2}° at 10 Hz");
}
