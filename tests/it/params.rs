//! What the field model learned, given back to the autopilot: the composed
//! COMPASS_* parameters applied to the log's own field (ArduPilot's
//! correction `P·(raw + o) + mot·I`, through `distort`) must leave a raw
//! heading as good as the model's own, but for the mounting rotation a
//! symmetric matrix cannot hold.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use magbridge::config::Config;
use magbridge::core::compass_cal::{self, ApCompassCal, Composed};
use magbridge::estimator::samples::CompassId;
use magbridge::replay::{replay, replay_and_learn, ReplayOptions};
use magbridge::tlog::distort::distort_with_current;
use nalgebra::{Matrix3, Rotation3, Vector3};

fn log(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl-logs")
        .join(name)
}

/// The raw heading's error (RMS °, GPS healthy) of a log.
fn raw_rms(path: &Path) -> f64 {
    let r = replay(&Config::embedded(), path, &ReplayOptions::default()).unwrap();
    r.heading_error_deg.raw.train.rms.unwrap()
}

/// ArduPilot's correction with `composed`, optionally turned by the rotation
/// it left out, applied to `input`'s field.
fn corrected(input: &Path, out: &Path, composed: &Composed, with_rotation: bool) {
    let c = &composed.cal;
    let [xy, xz, yz] = c.offdiagonals;
    let d = c.diagonals;
    let p = Matrix3::new(d[0], xy, xz, xy, d[1], yz, xz, yz, d[2]);
    let [roll, pitch, yaw] = composed.left_out_deg.map(f64::to_radians);
    let r = if with_rotation {
        *Rotation3::from_euler_angles(roll, pitch, yaw).matrix()
    } else {
        Matrix3::identity()
    };
    let soft = r * p;
    let hard = soft * Vector3::from(c.offsets_mgauss);
    let mot = if c.motor_comp_type == 2 {
        r * Vector3::from(c.motor)
    } else {
        Vector3::zeros()
    };
    distort_with_current(
        BufReader::new(File::open(input).unwrap()),
        BufWriter::new(File::create(out).unwrap()),
        [hard[0], hard[1], hard[2]],
        std::array::from_fn(|i| std::array::from_fn(|j| soft[(i, j)])),
        [mot[0], mot[1], mot[2]],
    )
    .unwrap();
}

#[test]
fn given_a_learned_field_when_its_parameters_are_applied_to_the_logs_field_then_the_raw_heading_is_as_good_as_the_model(
) {
    let dir = tempfile::tempdir().unwrap();
    for name in ["car-loop_seed1.tlog", "copter-survey_seed1.tlog"] {
        let (report, state) =
            replay_and_learn(&Config::embedded(), &log(name), &ReplayOptions::default()).unwrap();
        let model = report.heading_error_deg.compensated.train.rms.unwrap();
        let field = state
            .model
            .field()
            .expect("the default model learns a field");
        let (learned, vertical) = field.learned_where_observed().unwrap();
        let composed =
            compass_cal::compose(&ApCompassCal::NONE, &learned, field.current_learned()).unwrap();
        let text = compass_cal::param_file(CompassId::RawImu, &composed, &[]);

        let plain = dir.path().join(format!("plain_{name}"));
        corrected(&log(name), &plain, &composed, false);
        let turned = dir.path().join(format!("turned_{name}"));
        corrected(&log(name), &turned, &composed, true);
        let (before, after, with_rotation) =
            (raw_rms(&log(name)), raw_rms(&plain), raw_rms(&turned));
        let left_yaw = composed.left_out_deg[2];
        println!(
            "{name}: raw heading {before:.2}° RMS, with the parameters {after:.2}°, and the rotation left out ({left_yaw:.2}° yaw) {with_rotation:.2}°; the model {model:.2}°; vertical learned: {vertical}; current learned: {}\n{text}",
            field.current_learned()
        );
        assert!(with_rotation <= model + 0.3, "{with_rotation} vs {model}");
        assert!(
            after <= model + left_yaw.abs() + 0.3,
            "{after} vs {model} + {left_yaw}"
        );
        assert!(after < before / 2.0, "{after} vs {before}");
    }
}

/// A copy of `input` with the autopilot's COMPASS_* parameters sent after its
/// first heartbeat, as a ground station's parameter download records them.
fn with_parameters(input: &Path, out: &Path, params: &[(&str, f32)]) {
    use magbridge::tlog::{Frame, TlogReader, TlogWriter};
    use mavlink::dialects::ardupilotmega::{MavMessage, MavParamType, PARAM_VALUE_DATA};
    let mut reader = TlogReader::new(BufReader::new(File::open(input).unwrap()));
    let mut writer = TlogWriter::new(BufWriter::new(File::create(out).unwrap()));
    let mut sent = false;
    while let Some(rec) = reader.next_record().unwrap() {
        writer.write_frame(rec.time_usec, &rec.frame).unwrap();
        let is_autopilot_heartbeat = matches!(rec.frame.parse(), Ok(MavMessage::HEARTBEAT(h))
            if h.autopilot != mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_INVALID);
        if !sent && is_autopilot_heartbeat {
            for (i, &(name, value)) in params.iter().enumerate() {
                let msg = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                    param_value: value,
                    param_count: params.len() as u16,
                    param_index: i as u16,
                    param_id: name.into(),
                    param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                });
                let frame = Frame::encode(rec.frame.version(), rec.frame.header(), &msg);
                writer.write_frame(rec.time_usec, &frame).unwrap();
            }
            sent = true;
        }
    }
    writer.finish().unwrap();
}

#[test]
fn given_a_log_with_the_autopilots_calibration_when_replayed_then_params_composes_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let calibrated = dir.path().join("with_params.tlog");
    let mut autopilot = crate::common::compass_calibration([25.0, -40.0, 10.0], 0.0);
    autopilot.push(("VISO_TYPE", 1.0));
    with_parameters(&log("car-loop_seed1.tlog"), &calibrated, &autopilot);
    let (_, state) =
        replay_and_learn(&Config::embedded(), &calibrated, &ReplayOptions::default()).unwrap();
    assert_eq!(state.compass_params.len(), 14, "{:?}", state.compass_params);
    let current = compass_cal::from_params(CompassId::RawImu, &state.compass_params).unwrap();
    assert_eq!(current.offsets_mgauss, [25.0, -40.0, 10.0]);

    let field = state.model.field().unwrap();
    let (learned, _) = field.learned_where_observed().unwrap();
    let on_top = compass_cal::compose(&current, &learned, false).unwrap();
    let alone = compass_cal::compose(&ApCompassCal::NONE, &learned, false).unwrap();
    // RAW_IMU's field already had the autopilot's offsets added: the raw
    // sensor needs ours on top of them (DIA = 0 reads as 1).
    for i in 0..3 {
        let expected = alone.cal.offsets_mgauss[i] + current.offsets_mgauss[i];
        assert!(
            (on_top.cal.offsets_mgauss[i] - expected).abs() < 1e-9,
            "{on_top:?}"
        );
    }
    assert_eq!(on_top.cal.diagonals, alone.cal.diagonals);
}
