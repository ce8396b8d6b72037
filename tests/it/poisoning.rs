//! A poisoned reference cannot teach it nonsense.
//!
//! The bundled simulator log of the car loop is replayed clean and with one
//! kind of poison at a time, built here from the clean log (nothing big is
//! committed): attitude glitches, a lasting 90° step of the autopilot's yaw,
//! a compass that reads zero, a GPS that claims a good fix while its position
//! jumps or while its accuracy is bad. Training runs for 480 s, then an outage
//! is forced; the heading the model gives in the outage (scored against the
//! simulator's truth, which the poison never touches) must stay within a
//! stated bound of the clean run's, for the default model and for "field".

use std::f32::consts::PI;
use std::path::{Path, PathBuf};

use magbridge::config::Config;
use magbridge::replay::report::Report;
use magbridge::replay::{replay, ReplayOptions};
use magbridge::tlog::{Frame, TlogReader, TlogWriter};
use mavlink::dialects::ardupilotmega::MavMessage;

fn bundled(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(name)
}

fn config(model: &str) -> Config {
    let text = format!("[compensator]\nmodel = \"{model}\"\n");
    match Config::from_toml_str(&text, Path::new("test.toml")) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    }
}

fn wrap(a: f32) -> f32 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Copies the clean log through `poison(log_s, message)`; a message it
/// changes is re-encoded, every other record is copied byte for byte.
fn poisoned(
    dir: &Path,
    name: &str,
    mut poison: impl FnMut(f64, &mut MavMessage) -> bool,
) -> PathBuf {
    let bytes = std::fs::read(bundled("car-loop_seed1.tlog")).unwrap();
    let mut w = TlogWriter::new(Vec::new());
    let mut first = None;
    for rec in TlogReader::new(&bytes[..]) {
        let rec = rec.unwrap();
        let t0 = *first.get_or_insert(rec.time_usec);
        let log_s = (rec.time_usec - t0) as f64 * 1e-6;
        let frame = match rec.frame.parse() {
            Ok(mut msg) => {
                if poison(log_s, &mut msg) {
                    Frame::encode(rec.frame.version(), rec.frame.header(), &msg)
                } else {
                    rec.frame
                }
            }
            Err(_) => rec.frame,
        };
        w.write_frame(rec.time_usec, &frame).unwrap();
    }
    let path = dir.join(name);
    std::fs::write(&path, w.finish().unwrap()).unwrap();
    path
}

/// Train 480 s, then the outage the model is scored on.
const OUTAGE: (f64, f64) = (480.0, 600.0);

fn run(model: &str, log: &Path) -> Report {
    let opts = ReplayOptions {
        outages: vec![OUTAGE],
        ..Default::default()
    };
    match replay(&config(model), log, &opts) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

/// Compensated heading RMS over the outage, and the sent heading's RMS and max.
fn scores(r: &Report) -> (f64, f64, f64) {
    let s = r.sent_heading_error_deg.summary;
    (
        r.heading_error_deg
            .compensated
            .outage
            .rms
            .unwrap_or(f64::INFINITY),
        s.rms.unwrap_or(f64::INFINITY),
        s.max_abs.unwrap_or(f64::INFINITY),
    )
}

/// What poison may cost: the outage RMS of the compensated and of the sent
/// heading may grow by this much over the clean run's, degrees, and the worst
/// sent heading by [`MAX_WORSE_DEG`].
const RMS_WORSE_DEG: f64 = 0.3;
const MAX_WORSE_DEG: f64 = 1.0;

type Poison = fn(f64, &mut MavMessage) -> bool;

/// One ATTITUDE every 20 s from 100 s to 460 s has its yaw thrown 60–120°
/// off (alternating sign): single-sample glitches of the reference.
fn attitude_glitches(log_s: f64, msg: &mut MavMessage) -> bool {
    let MavMessage::ATTITUDE(a) = msg else {
        return false;
    };
    if !(100.0..460.0).contains(&log_s) {
        return false;
    }
    let k = ((log_s - 100.0) / 20.0).floor();
    let into = log_s - 100.0 - 20.0 * k;
    // The first ATTITUDE of each 20 s (they come at 10 Hz).
    if into >= 0.1 {
        return false;
    }
    let size = (60.0 + 6.0 * k as f32).to_radians();
    a.yaw = wrap(a.yaw + if k as i64 % 2 == 0 { size } else { -size });
    true
}

/// From 300 s on the autopilot's yaw is 90° off and stays so (a yaw reset of
/// its EKF that the vehicle did not make: the gyro and the compass say so).
fn yaw_step(log_s: f64, msg: &mut MavMessage) -> bool {
    match msg {
        MavMessage::ATTITUDE(a) if log_s >= 300.0 => {
            a.yaw = wrap(a.yaw + PI / 2.0);
            true
        }
        _ => false,
    }
}

/// The compass reads exactly zero for 30 s, then almost zero (a few mG of
/// noise, a dead sensor's offset) for 30 s more.
fn compass_zero(log_s: f64, msg: &mut MavMessage) -> bool {
    let MavMessage::RAW_IMU(m) = msg else {
        return false;
    };
    if (200.0..230.0).contains(&log_s) {
        (m.xmag, m.ymag, m.zmag) = (0, 0, 0);
        true
    } else if (230.0..260.0).contains(&log_s) {
        let k = (log_s * 10.0) as i16 % 5;
        (m.xmag, m.ymag, m.zmag) = (k - 2, 1 - k, 2);
        true
    } else {
        false
    }
}

/// From 150 s to 250 s GPS claims a 3D fix with good accuracy while every
/// third receiver report, and every seventh position of the autopilot's,
/// lands on another continent (30° of latitude and 60–90° of longitude away,
/// where the declination differs by tens of degrees); from 320 s to 330 s it claims a fix with 30 m of
/// horizontal accuracy.
fn gps_jumps(log_s: f64, msg: &mut MavMessage) -> bool {
    let k = (log_s * 5.0).round() as i64;
    match msg {
        MavMessage::GPS_RAW_INT(g) if (150.0..250.0).contains(&log_s) && k % 3 == 0 => {
            g.lat += 300_000_000 + 100_000 * (k as i32 % 100);
            g.lon -= 600_000_000;
            g.h_acc = 800;
            true
        }
        MavMessage::GPS_RAW_INT(g) if (320.0..330.0).contains(&log_s) => {
            g.h_acc = 30_000;
            true
        }
        MavMessage::GLOBAL_POSITION_INT(p) if (150.0..250.0).contains(&log_s) && k % 7 == 0 => {
            p.lat += 250_000_000;
            p.lon += 900_000_000;
            true
        }
        _ => false,
    }
}

const POISONS: [(&str, Poison); 4] = [
    ("attitude glitches", attitude_glitches),
    ("90° yaw step", yaw_step),
    ("compass reads zero", compass_zero),
    ("GPS jumps", gps_jumps),
];

fn check_model(model: &str) {
    let dir = tempfile::tempdir().unwrap();
    let clean = run(model, &bundled("car-loop_seed1.tlog"));
    let (c_comp, c_rms, c_max) = scores(&clean);
    eprintln!("{model} clean: compensated {c_comp:.2}°, sent {c_rms:.2}° RMS / {c_max:.2}° max");
    let mut failures = Vec::new();
    for (name, poison) in POISONS {
        let log = poisoned(
            dir.path(),
            &format!("{}.tlog", name.replace(' ', "_")),
            poison,
        );
        let r = run(model, &log);
        let (comp, rms, max) = scores(&r);
        let c = &r.counters;
        eprintln!(
            "{model} {name}: compensated {comp:.2}°, sent {rms:.2}° RMS / {max:.2}° max \
             (attitude jumps {}, suspect {}, steps followed/ignored {}/{}, \
             implausible field {}, GPS jumps {}, suspect GPS {}, trained {})",
            c.attitude_jumps,
            c.training_skipped_attitude_jump,
            c.reference_steps_followed,
            c.reference_steps_ignored,
            c.mag_skipped_implausible_field,
            c.gps_position_jumps,
            c.training_skipped_gps_jump,
            c.training_samples,
        );
        if !(comp <= c_comp + RMS_WORSE_DEG
            && rms <= c_rms + RMS_WORSE_DEG
            && max <= c_max + MAX_WORSE_DEG)
        {
            failures.push(format!(
                "{name}: compensated {comp:.2}° (clean {c_comp:.2}°), sent {rms:.2}° / {max:.2}° (clean {c_rms:.2}° / {c_max:.2}°)"
            ));
        }
        // What was refused is counted, poison by poison.
        match name {
            "attitude glitches" => assert!(
                c.attitude_jumps >= 30 && c.training_skipped_attitude_jump > 0,
                "{c:?}"
            ),
            "90° yaw step" => assert_eq!(
                (c.attitude_jumps, c.reference_steps_ignored),
                (1, 1),
                "{c:?}"
            ),
            "compass reads zero" => assert!(c.mag_skipped_implausible_field >= 290, "{c:?}"),
            _ => assert!(
                c.gps_position_jumps > 0 && c.training_skipped_gps_jump > 0,
                "{c:?}"
            ),
        }
        assert!(
            r.sent_heading_error_deg.summary.n >= 1190,
            "{name}: {:?}",
            r.sent_heading_error_deg.summary
        );
    }
    assert!(failures.is_empty(), "{model}: {failures:#?}");
}

#[test]
fn a_poisoned_reference_leaves_the_default_model_near_the_clean_one() {
    check_model("paper");
}

#[test]
fn a_poisoned_reference_leaves_the_field_model_near_the_clean_one() {
    check_model("field");
}

/// On the clean log the gate refuses nothing: what it catches is poison.
#[test]
fn the_gate_refuses_nothing_on_the_clean_log() {
    for model in ["paper", "field"] {
        let c = run(model, &bundled("car-loop_seed1.tlog")).counters;
        assert_eq!(
            (
                c.attitude_jumps,
                c.training_skipped_attitude_jump,
                c.mag_skipped_implausible_field,
                c.gps_position_jumps,
                c.training_skipped_gps_jump
            ),
            (0, 0, 0, 0, 0),
            "{model}: {c:?}"
        );
    }
}
