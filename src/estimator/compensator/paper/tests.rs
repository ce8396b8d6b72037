use super::network::{output, output_and_jacobian};
use super::*;
use crate::estimator::rng::SplitMix64;
use std::f64::consts::PI;

fn deg(d: f64) -> f64 {
    d.to_radians()
}

fn input(m: f64) -> CompInput {
    CompInput {
        t_s: 0.0,
        raw_heading_rad: m,
        roll_rad: 0.0,
        pitch_rad: 0.0,
        field_body_mgauss: [0.0; 3],
        current_a: None,
        declination_rad: 0.0,
        earth_field_ned_mgauss: None,
    }
}

/// The synthetic deviation: raw = θ + 12° sin(θ + 0.5) + 5° cos 2θ + 3°.
fn deviation(theta: f64) -> f64 {
    deg(12.0) * (theta + 0.5).sin() + deg(5.0) * (2.0 * theta).cos() + deg(3.0)
}

fn raw(theta: f64, rng: &mut SplitMix64) -> f64 {
    angle::wrap_pi(theta + deviation(theta) + deg(0.3) * rng.normal())
}

const LAP: usize = 1200;

/// Headings of one lap, starting at `start`, offset by `phase` of a step.
fn lap_headings(start: f64, phase: f64) -> impl Iterator<Item = f64> {
    (0..LAP).map(move |k| {
        angle::wrap_pi(start + std::f64::consts::TAU * (k as f64 + phase) / LAP as f64)
    })
}

fn trained(laps: usize, rng: &mut SplitMix64) -> PaperNet {
    let mut net = PaperNet::new(&PaperConfig::default());
    for _ in 0..laps {
        for theta in lap_headings(-3.0, 0.0) {
            net.train(&input(raw(theta, rng)), theta);
        }
    }
    net
}

struct LapScore {
    rms_deg: f64,
    raw_rms_deg: f64,
    within_1_sigma: f64,
}

/// Scores `predict` on a fresh lap (new noise, headings between the
/// training ones), without training.
fn score_fresh_lap(net: &PaperNet, rng: &mut SplitMix64) -> LapScore {
    let (mut se, mut se_raw, mut inside) = (0.0, 0.0, 0usize);
    for theta in lap_headings(-3.0, 0.5) {
        let m = raw(theta, rng);
        let est = net.predict(&input(m));
        let err = angle::diff(est.heading_rad, theta);
        se += err * err;
        se_raw += angle::diff(m, theta).powi(2);
        if err.abs() <= est.variance_rad2.sqrt() {
            inside += 1;
        }
    }
    LapScore {
        rms_deg: (se / LAP as f64).sqrt().to_degrees(),
        raw_rms_deg: (se_raw / LAP as f64).sqrt().to_degrees(),
        within_1_sigma: inside as f64 / LAP as f64,
    }
}

fn random_weights(s: usize, rng: &mut SplitMix64) -> Vec<f64> {
    (0..3 * s + 1).map(|_| rng.uniform(-3.0, 3.0)).collect()
}

#[test]
fn analytic_jacobian_matches_finite_differences() {
    let mut rng = SplitMix64::new(11);
    for s in [1, 3, 10] {
        for _ in 0..20 {
            let w = random_weights(s, &mut rng);
            let u = rng.uniform(-1.0, 1.0);
            let mut jac = vec![0.0; 3 * s + 1];
            let y = output_and_jacobian(&w, s, u, &mut jac);
            assert!((y - output(&w, s, u)).abs() < 1e-12);
            for i in 0..w.len() {
                let step = 1e-6 * w[i].abs().max(1.0);
                let (mut wp, mut wm) = (w.clone(), w.clone());
                wp[i] += step;
                wm[i] -= step;
                let fd = (output(&wp, s, u) - output(&wm, s, u)) / (2.0 * step);
                assert!(
                    (fd - jac[i]).abs() < 1e-7 * (1.0 + jac[i].abs()),
                    "s = {s}, weight {i}: analytic {} vs finite difference {fd}",
                    jac[i]
                );
            }
        }
    }
}

fn assert_symmetric_positive_definite(net: &PaperNet) {
    let n = net.weights().len();
    let p = net.covariance();
    for i in 0..n {
        let d = p[i * n + i];
        assert!(d >= net.cfg.p_min && d <= net.cfg.p0, "P[{i}][{i}] = {d}");
        for j in 0..i {
            assert_eq!(p[i * n + j], p[j * n + i], "P not symmetric at ({i}, {j})");
        }
    }
    let m = nalgebra::DMatrix::from_row_slice(n, n, p);
    assert!(m.cholesky().is_some(), "P is not positive definite");
}

#[test]
fn covariance_stays_symmetric_positive_definite() {
    // Random headings in random order, each learned and revisited.
    let mut rng = SplitMix64::new(5);
    let mut net = PaperNet::new(&PaperConfig::default());
    for k in 0..30_000 {
        let theta = rng.uniform(-PI, PI);
        let out = net.train(&input(raw(theta, &mut rng)), theta);
        assert!(out.accepted || net.stats().rejected_gate > 0);
        if k % 1000 == 999 {
            assert_symmetric_positive_definite(&net);
        }
    }
    assert!(net.stats().accepted > 29_000);
    assert_eq!(net.stats().numeric_skipped, 0);
}

#[test]
fn the_seam_is_two_degrees_wide_not_358() {
    // Untrained, the net returns about the raw heading: 179° against a
    // reference of −179° is 2° off.
    let mut net = PaperNet::new(&PaperConfig::default());
    let est = net.predict(&input(deg(179.0)));
    assert!(angle::diff(est.heading_rad, deg(179.0)).abs() < deg(1.0));
    let out = net.train(&input(deg(179.0)), deg(-179.0));
    let expected = angle::diff(deg(-179.0), est.heading_rad);
    assert!((out.innovation_rad - expected).abs() < 1e-12);
    assert!(
        out.innovation_rad.abs() < deg(3.0),
        "{}",
        out.innovation_rad
    );
    assert!(out.accepted);
}

#[test]
fn learns_across_the_seam() {
    // Back and forth over south, 150°..210°, the reference crossing ±180°
    // every pass, with the raw heading crossing it a little elsewhere.
    let mut rng = SplitMix64::new(3);
    let mut net = PaperNet::new(&PaperConfig::default());
    let sweep = |k: usize| {
        let phase = (k as f64 / 200.0) * std::f64::consts::TAU;
        angle::wrap_pi(PI + deg(30.0) * phase.sin())
    };
    for k in 0..4000 {
        let theta = sweep(k);
        net.train(&input(raw(theta, &mut rng)), theta);
    }
    let (mut se, mut se_raw) = (0.0, 0.0);
    let mut crossed = (false, false);
    for k in 0..400 {
        let theta = sweep(k) + deg(0.1);
        let m = raw(theta, &mut rng);
        let est = net.predict(&input(m));
        assert!(est.heading_rad > -PI && est.heading_rad <= PI);
        crossed.0 |= est.heading_rad > deg(170.0);
        crossed.1 |= est.heading_rad < deg(-170.0);
        se += angle::diff(est.heading_rad, theta).powi(2);
        se_raw += angle::diff(m, theta).powi(2);
    }
    let rms = (se / 400.0).sqrt().to_degrees();
    let raw_rms = (se_raw / 400.0).sqrt().to_degrees();
    assert!(
        crossed.0 && crossed.1,
        "the outputs should lie on both sides"
    );
    assert!(rms < 0.5, "RMS {rms:.3}° (raw {raw_rms:.3}°)");
    assert!(raw_rms > 3.0);
    assert_eq!(net.stats().numeric_skipped, 0);
}

#[test]
fn what_is_learned_below_minus_180_carries_over_above_plus_180() {
    // Given only raw headings in [−175°, −160°] with a constant +30°
    // deviation (true = raw + 30°), when asked at raw +178°, then the net
    // answers within 2° of 208° ≡ −152°: the seam image of the training
    // range lies 7° away, on the extended domain.
    let mut rng = SplitMix64::new(12);
    let mut net = PaperNet::new(&PaperConfig::default());
    for _ in 0..2000 {
        let m = deg(rng.uniform(-175.0, -160.0));
        net.train(&input(m), angle::wrap_pi(m + deg(30.0)));
    }
    assert!(net.stats().seam_images > 1000);
    let truth = angle::wrap_pi(deg(178.0 + 30.0));
    let (y, _) = net.output_with_variance(deg(178.0));
    let err = angle::diff(y, truth).to_degrees();
    assert!(err.abs() < 2.0, "net at raw 178°: {err:.2}° off");
    // Without the extension, the far end of the ramp is untrained.
    let plain = PaperConfig {
        seam_overlap_deg: 0.0,
        ..PaperConfig::default()
    };
    let mut net = PaperNet::new(&plain);
    for _ in 0..2000 {
        let m = deg(rng.uniform(-175.0, -160.0));
        net.train(&input(m), angle::wrap_pi(m + deg(30.0)));
    }
    let (y, _) = net.output_with_variance(deg(178.0));
    assert!(angle::diff(y, truth).to_degrees().abs() > 5.0);
}

/// A net trained back and forth over raw headings in [−40°, 50°] only,
/// with the synthetic deviation.
fn trained_in_three_sectors(rng: &mut SplitMix64) -> PaperNet {
    let mut net = PaperNet::new(&PaperConfig::default());
    for k in 0..3000 {
        let phase = k as f64 / 300.0 * std::f64::consts::TAU;
        let theta = deg(5.0 + 45.0 * phase.sin());
        net.train(&input(raw(theta, rng)), theta);
    }
    net
}

#[test]
fn far_from_trained_headings_predict_falls_back_to_raw_plus_the_constant() {
    // Given training in three sectors only, when asked 180° away, then
    // the answer is the fallback, raw + the circular mean of the raw
    // error, with the fallback's variance; near the data it is the net's.
    let mut rng = SplitMix64::new(21);
    let net = trained_in_three_sectors(&mut rng);
    let m = deg(-175.0);
    let est = net.predict(&input(m));
    assert_eq!(net.confidence(m), 0.0);
    assert!(angle::diff(est.heading_rad, net.fallback(m)).abs() < 1e-12);
    let floor = net.cfg.variance_floor_rad2();
    assert!((est.variance_rad2 - net.fallback_var.max(floor)).abs() < 1e-15);
    // The raw error over [−40°, 50°] averages about 3° + 5° cos 2θ + 12° sin(θ + ½).
    assert!(net.fallback_offset.to_degrees().abs() < 25.0);
    let theta = deg(10.0);
    let m = raw(theta, &mut rng);
    assert_eq!(net.confidence(m), 1.0);
    let err = angle::diff(net.predict(&input(m)).heading_rad, theta);
    assert!(err.abs() < deg(1.5), "{:.2}°", err.to_degrees());
}

#[test]
fn the_blend_is_continuous_in_heading_and_in_training() {
    let mut rng = SplitMix64::new(22);
    let mut net = trained_in_three_sectors(&mut rng);
    // Round the circle in 0.01° steps: no jumps, also across ±180° (the
    // untrained net itself may be steep: ten times the raw slope at most).
    let mut worst = 0.0f64;
    let mut last = net.predict(&input(deg(-180.0))).heading_rad;
    for k in 1..=36_000 {
        let h = net
            .predict(&input(deg(-180.0 + k as f64 * 0.01)))
            .heading_rad;
        let m = deg(-180.0 + k as f64 * 0.01);
        // Where the untrained net is about opposite to the fallback, the
        // short way between them flips: an inherent seam of any blend on
        // the circle, weighted by the small `c` such a region has.
        let gap = angle::diff(net.output_with_variance(m).0, net.fallback(m)).abs();
        if gap < deg(170.0) {
            worst = worst.max(angle::diff(h, last).abs());
        }
        last = h;
    }
    assert!(worst < deg(0.1), "largest step {:.3}°", worst.to_degrees());
    // A count that ticks moves the net's weight by at most 2 / n_full,
    // and the output by that share of the net–fallback gap, not a jump.
    let full = net.cfg.blend_full_after as f64;
    for m in [deg(100.0), deg(150.0), deg(-120.0)] {
        let bin = angle::sector(m, BLEND_BINS);
        let (c0, h0) = (net.confidence(m), net.predict(&input(m)).heading_rad);
        net.blend_counts[bin] += 1;
        net.trust = trust_at_bins(&net.cfg, &net.blend_counts);
        let (c1, h1) = (net.confidence(m), net.predict(&input(m)).heading_rad);
        let gap = angle::diff(net.output_with_variance(m).0, net.fallback(m)).abs();
        assert!(
            (0.0..=2.0 / full + 1e-12).contains(&(c1 - c0)),
            "{c0} → {c1}"
        );
        assert!(angle::diff(h1, h0).abs() <= (c1 - c0) * gap + 1e-9);
    }
}

#[test]
fn learns_the_deviation_curve_in_three_laps() {
    let mut rng = SplitMix64::new(2008);
    let net = trained(3, &mut rng);
    let score = score_fresh_lap(&net, &mut rng);
    assert!(
        score.rms_deg <= 0.5,
        "RMS after 3 laps {:.3}° (raw {:.3}°)",
        score.rms_deg,
        score.raw_rms_deg
    );
    assert!(score.raw_rms_deg > 5.0, "raw RMS {:.3}°", score.raw_rms_deg);
    assert_eq!(net.stats().accepted, 3 * LAP as u64);
}

#[test]
fn reported_variance_is_calibrated() {
    let mut rng = SplitMix64::new(1);
    let net = trained(3, &mut rng);
    let score = score_fresh_lap(&net, &mut rng);
    assert!(
        (0.5..=0.9).contains(&score.within_1_sigma),
        "{:.1} % of errors within 1σ",
        100.0 * score.within_1_sigma
    );
}

#[test]
fn untrained_net_returns_about_the_raw_heading() {
    let net = PaperNet::new(&PaperConfig::default());
    let (mut worst, mut sum) = (0.0f64, 0.0);
    for k in 0..720 {
        let m = angle::wrap_pi(deg(k as f64 * 0.5));
        let err = angle::diff(net.predict(&input(m)).heading_rad, m).abs();
        worst = worst.max(err);
        sum += err;
    }
    assert!(
        sum / 720.0 < deg(0.3),
        "mean {:.3}°",
        (sum / 720.0).to_degrees()
    );
    assert!(worst < deg(2.0), "worst {:.3}°", worst.to_degrees());
}

#[test]
fn initialisation_is_deterministic_in_the_seed() {
    let cfg = PaperConfig::default();
    assert_eq!(PaperNet::new(&cfg), PaperNet::new(&cfg));
    let other = PaperConfig {
        seed: cfg.seed + 1,
        ..cfg.clone()
    };
    assert_ne!(
        PaperNet::new(&cfg).weights(),
        PaperNet::new(&other).weights()
    );
}

#[test]
fn a_90_degree_outlier_is_gated_once_trained() {
    let mut rng = SplitMix64::new(9);
    let mut net = trained(3, &mut rng);
    let before = net.clone();
    let probes: Vec<f64> = (0..36).map(|k| deg(k as f64 * 10.0 - 175.0)).collect();
    let theta = deg(40.0);
    let out = net.train(&input(raw(theta, &mut rng)), theta + deg(90.0));
    assert!(!out.accepted);
    assert!((out.innovation_rad - deg(90.0)).abs() < deg(2.0));
    assert_eq!(net.stats().rejected_gate, before.stats().rejected_gate + 1);
    for &m in &probes {
        let (a, b) = (net.predict(&input(m)), before.predict(&input(m)));
        assert!(angle::diff(a.heading_rad, b.heading_rad).abs() < deg(0.01));
    }
    // A good sample right after is accepted.
    assert!(net.train(&input(raw(theta, &mut rng)), theta).accepted);
}

#[test]
fn early_samples_are_not_gated() {
    // 20° off from the start: an untrained net is this wrong, and learns.
    let mut net = PaperNet::new(&PaperConfig::default());
    for k in 0..40 {
        let m = deg(k as f64);
        assert!(net.train(&input(m), m + deg(20.0)).accepted);
    }
    assert_eq!(net.stats().rejected_gate, 0);
}

#[test]
fn a_lasting_change_reopens_the_gate_and_is_relearned() {
    let mut rng = SplitMix64::new(4);
    let mut net = trained(3, &mut rng);
    // The deviation jumps by 30° (say, a new payload) and stays.
    for _ in 0..3 {
        for theta in lap_headings(-3.0, 0.0) {
            let m = angle::wrap_pi(raw(theta, &mut rng) + deg(30.0));
            net.train(&input(m), theta);
        }
    }
    assert!(net.stats().gate_reopened >= 1);
    let mut se = 0.0;
    for theta in lap_headings(-3.0, 0.5) {
        let m = angle::wrap_pi(raw(theta, &mut rng) + deg(30.0));
        se += angle::diff(net.predict(&input(m)).heading_rad, theta).powi(2);
    }
    let rms = (se / LAP as f64).sqrt().to_degrees();
    assert!(rms < 1.0, "RMS after the change {rms:.3}°");
}

#[test]
fn non_finite_samples_are_skipped_and_counted() {
    let mut rng = SplitMix64::new(6);
    let mut net = trained(1, &mut rng);
    let before = net.clone();
    for (m, d) in [
        (f64::NAN, 0.0),
        (0.0, f64::NAN),
        (f64::INFINITY, 1.0),
        (1.0, f64::NEG_INFINITY),
    ] {
        let out = net.train(&input(m), d);
        assert!(!out.accepted);
        assert!(out.innovation_rad.is_nan());
    }
    assert_eq!(net.stats().non_finite, 4);
    assert_eq!(net.weights(), before.weights());
    assert_eq!(net.covariance(), before.covariance());
    let est = net.predict(&input(f64::NAN));
    assert!(est.heading_rad.is_nan() && est.variance_rad2 == f64::INFINITY);
}

#[test]
fn an_unvalidated_config_does_not_panic() {
    let cfg = PaperConfig {
        hidden: 0,
        buffer_sectors: 0,
        buffer: usize::MAX,
        innovation_window: 0,
        r_deg: 0.0,
        p0: -1.0,
        ..PaperConfig::default()
    };
    assert!(cfg.validate().is_err());
    let mut net = PaperNet::new(&cfg);
    for k in 0..100 {
        let m = deg(k as f64 * 7.0);
        net.train(&input(m), m);
        assert!(net.weights().iter().all(|w| w.is_finite()));
    }
    let _ = net.predict(&input(1.0));
}

#[test]
fn revisits_cycle_through_every_buffered_sample() {
    let mut buf = ReplayBuffer::new(12, 3);
    // Sector 0: 4 samples (ring of 4, one overwritten); sector 2: 2.
    for k in 0..5 {
        buf.push(
            0,
            Sample {
                u: k as f64,
                reference_rad: 0.0,
            },
        );
    }
    for k in 0..2 {
        buf.push(
            2,
            Sample {
                u: 10.0 + k as f64,
                reference_rad: 0.0,
            },
        );
    }
    let mut seen: Vec<f64> = (0..12)
        .filter_map(|_| buf.next_revisit())
        .map(|s| s.u)
        .collect();
    seen.sort_by(f64::total_cmp);
    assert_eq!(
        seen,
        [1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 10.0, 10.0, 11.0, 11.0]
    );
    assert!(ReplayBuffer::new(0, 12).next_revisit().is_none());
}

#[test]
fn config_defaults_validate_and_errors_name_the_key() {
    assert_eq!(PaperConfig::default().validate(), Ok(()));
    let bad = PaperConfig {
        hidden: 0,
        ..PaperConfig::default()
    };
    assert_eq!(
        bad.validate().map_err(|e| e.to_string()),
        Err("compensator.paper.hidden = 0: must be between 1 and 64".to_string())
    );
    let bad = PaperConfig {
        r_deg: f64::NAN,
        ..PaperConfig::default()
    };
    assert_eq!(
        bad.validate().map_err(|e| e.key),
        Err("compensator.paper.r_deg".to_string())
    );
    let bad = PaperConfig {
        buffer: 5,
        ..PaperConfig::default()
    };
    assert!(bad.validate().is_err());
}

#[test]
fn config_reads_partial_toml_and_refuses_unknown_keys() {
    let cfg: PaperConfig = toml::from_str("hidden = 12\nr_deg = 0.5").unwrap();
    assert_eq!(cfg.hidden, 12);
    assert_eq!(cfg.buffer, PaperConfig::default().buffer);
    assert!(toml::from_str::<PaperConfig>("hiden = 12").is_err());
}

#[test]
fn state_round_trips_through_serde_and_bad_state_is_refused() {
    let mut rng = SplitMix64::new(8);
    let mut net = trained(1, &mut rng);
    let json = serde_json::to_string(&net).unwrap();
    let mut back: PaperNet = serde_json::from_str(&json).unwrap();
    // serde_json parses floats to within an ulp (exact with its
    // `float_roundtrip` feature), so compare closely, not bit for bit.
    let close = |a: &[f64], b: &[f64]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= 1e-15 * x.abs().max(1e-300))
    };
    assert!(close(back.weights(), net.weights()));
    assert!(close(back.covariance(), net.covariance()));
    assert_eq!(back.buffer.len, net.buffer.len);
    assert_eq!(back.buffer.cursor, net.buffer.cursor);
    assert_eq!(back.stats(), net.stats());
    assert_symmetric_positive_definite(&back);
    // Both go on alike.
    let theta = deg(33.0);
    let m = raw(theta, &mut rng);
    let (a, b) = (net.train(&input(m), theta), back.train(&input(m), theta));
    assert!((a.innovation_rad - b.innovation_rad).abs() < 1e-12);
    let (a, b) = (net.predict(&input(m)), back.predict(&input(m)));
    assert!((a.heading_rad - b.heading_rad).abs() < 1e-12);

    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["p"].as_array_mut().unwrap().pop();
    assert!(serde_json::from_value::<PaperNet>(value).is_err());
    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["buffer"]["cursor"] = serde_json::json!(1_000_000);
    assert!(serde_json::from_value::<PaperNet>(value).is_err());
}

mod props {
    use super::*;
    use proptest::prelude::*;

    /// A training sample: heading and reference anywhere (seam, repeats,
    /// 180° outliers), now and then a non-finite one.
    fn sample() -> impl Strategy<Value = (f64, f64)> {
        let heading = || {
            prop_oneof![
                8 => -PI..=PI,
                1 => Just(PI),
                1 => Just(-PI + 1e-12),
                1 => Just(f64::NAN),
                1 => -1e6..1e6f64,
            ]
        };
        (heading(), heading())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// For any sequence of samples, accepted or gated, and any network
        /// size: the weight covariance stays symmetric positive definite
        /// with its diagonal in [p_min, p0], and the weights finite.
        #[test]
        fn covariance_stays_spd_for_any_samples(
            samples in prop::collection::vec(sample(), 1..400),
            hidden in 1usize..=12,
            gate_after in 0u64..60,
            revisits in 0usize..=3,
        ) {
            let cfg = PaperConfig {
                hidden,
                gate_after,
                revisit_per_sample: revisits,
                ..PaperConfig::default()
            };
            prop_assume!(cfg.validate().is_ok());
            let mut net = PaperNet::new(&cfg);
            for (k, &(m, d)) in samples.iter().enumerate() {
                net.train(&input(m), d);
                if k % 50 == 49 {
                    assert_symmetric_positive_definite(&net);
                }
            }
            assert_symmetric_positive_definite(&net);
            prop_assert!(net.weights().iter().all(|w| w.is_finite()));
            let est = net.predict(&input(0.3));
            prop_assert!(est.heading_rad.is_finite() && est.variance_rad2 > 0.0);
        }
    }
}
