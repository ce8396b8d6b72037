//! What the `field` model learned, as ArduPilot's own compass calibration.
//!
//! ArduPilot corrects each compass reading (`AP_Compass_Backend::correct_field`)
//! as `m_ap = M·s·(raw + o) + mot·I`: `o` = `COMPASS_OFS_*` (mG), `s` =
//! `COMPASS_SCALE` (0 or out of 0.8–1.3: none), `M` the symmetric matrix of
//! `COMPASS_DIA_*` and `COMPASS_ODI_*`, `mot` = `COMPASS_MOT_*` (mG/A) with
//! `COMPASS_MOTCT = 2` (current). RAW_IMU carries `m_ap`. The field model
//! learned `B = A·(m_ap − h − c·I)` with `A = S⁻¹` (see
//! [`crate::estimator::compensator::field`]), so the whole chain is
//!
//! ```text
//! B = M'·(raw + o') + mot'·I     M' = A·M·s,  o' = o − (M·s)⁻¹·h,  mot' = A·(mot − c)
//! ```
//!
//! ArduPilot's matrix is symmetric; `M'` need not be (a mounting rotation is
//! part of the fit). `M' = R·P` (polar decomposition): `P` is written, and
//! the rotation `R` is left out and reported: the corrected field is then `Rᵀ·B`,
//! so the compass heading keeps R's yaw as an error. `mot'` is written
//! rotated by `Rᵀ` to match.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use nalgebra::{Matrix3, Vector3};

use crate::estimator::compensator::field::Calibration;
use crate::estimator::samples::CompassId;

/// `COMPASS_SCALE` outside this is ignored by ArduPilot (`have_scale_factor`).
const SCALE_RANGE: std::ops::RangeInclusive<f64> = 0.8..=1.3;
/// ArduPilot's pre-arm check refuses offsets longer than this by default
/// (`COMPASS_OFFS_MAX`), mG.
const OFFSETS_MAX_MGAUSS: f64 = 1800.0;
/// The range ArduPilot's own calibration accepts for the diagonal.
const DIAGONAL_RANGE: std::ops::RangeInclusive<f64> = 0.8..=1.2;
/// ... and for the off-diagonal.
const OFFDIAGONAL_MAX: f64 = 0.2;

/// One compass's calibration as ArduPilot holds it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApCompassCal {
    pub offsets_mgauss: [f64; 3],
    /// `COMPASS_DIA_X/Y/Z`; all zero means 1 (ArduPilot's reading).
    pub diagonals: [f64; 3],
    /// `COMPASS_ODI_X/Y/Z`: the (x,y), (x,z), (y,z) elements.
    pub offdiagonals: [f64; 3],
    pub scale: f64,
    /// `COMPASS_MOT_X/Y/Z`, mG per ampere (with `motor_comp_type` 2) or per
    /// unit throttle (1).
    pub motor: [f64; 3],
    /// `COMPASS_MOTCT`: 0 none, 1 throttle, 2 current.
    pub motor_comp_type: u8,
}

impl ApCompassCal {
    /// An autopilot that applies no calibration.
    pub const NONE: ApCompassCal = ApCompassCal {
        offsets_mgauss: [0.0; 3],
        diagonals: [1.0; 3],
        offdiagonals: [0.0; 3],
        scale: 0.0,
        motor: [0.0; 3],
        motor_comp_type: 0,
    };

    fn matrix(&self) -> Matrix3<f64> {
        let d = if self.diagonals == [0.0; 3] {
            [1.0; 3]
        } else {
            self.diagonals
        };
        let [xy, xz, yz] = self.offdiagonals;
        let s = if SCALE_RANGE.contains(&self.scale) {
            self.scale
        } else {
            1.0
        };
        Matrix3::new(d[0], xy, xz, xy, d[1], yz, xz, yz, d[2]) * s
    }
}

/// The parameter-name infix of a compass instance: `COMPASS_OFS_X`,
/// `COMPASS_OFS2_X`, `COMPASS_OFS3_X`. `None` for a compass that is not
/// ArduPilot's.
pub fn instance_suffix(compass: CompassId) -> Option<&'static str> {
    match compass {
        CompassId::RawImu => Some(""),
        CompassId::ScaledImu2 => Some("2"),
        CompassId::ScaledImu3 => Some("3"),
        CompassId::HighresImu => None,
    }
}

/// `(group, axis)` names of one instance: `COMPASS_OFS{n}_{X,Y,Z}` etc.
fn names(suffix: &str) -> Vec<String> {
    let mut v = Vec::new();
    for group in ["OFS", "DIA", "ODI", "MOT"] {
        for axis in ["X", "Y", "Z"] {
            v.push(format!("COMPASS_{group}{suffix}_{axis}"));
        }
    }
    v.push(format!("COMPASS_SCALE{suffix}"));
    v.push("COMPASS_MOTCT".into());
    v
}

/// The parameters that make up a compass instance's calibration.
pub fn wanted(compass: CompassId) -> Vec<String> {
    instance_suffix(compass).map(names).unwrap_or_default()
}

/// The instance's calibration from parameter values read from the
/// autopilot, or the names still missing.
///
/// # Errors
/// The names of the parameters that were not read.
pub fn from_params(
    compass: CompassId,
    values: &BTreeMap<String, f64>,
) -> Result<ApCompassCal, Vec<String>> {
    let Some(suffix) = instance_suffix(compass) else {
        return Err(Vec::new());
    };
    let missing: Vec<String> = names(suffix)
        .into_iter()
        .filter(|n| !values.contains_key(n))
        .collect();
    if !missing.is_empty() {
        return Err(missing);
    }
    let get = |n: String| values.get(&n).copied().unwrap_or(0.0);
    let axes = |group: &str| ["X", "Y", "Z"].map(|a| get(format!("COMPASS_{group}{suffix}_{a}")));
    Ok(ApCompassCal {
        offsets_mgauss: axes("OFS"),
        diagonals: axes("DIA"),
        offdiagonals: axes("ODI"),
        scale: get(format!("COMPASS_SCALE{suffix}")),
        motor: axes("MOT"),
        // A small integer parameter: its float is exact.
        motor_comp_type: get("COMPASS_MOTCT".into()).round().clamp(0.0, 255.0) as u8,
    })
}

/// The learned calibration composed with the autopilot's.
#[derive(Debug, Clone, PartialEq)]
pub struct Composed {
    pub cal: ApCompassCal,
    /// The rotation that ArduPilot's symmetric matrix cannot hold, as roll,
    /// pitch and yaw, degrees: the corrected field stays turned by it.
    pub left_out_deg: [f64; 3],
    /// Why a value is outside what ArduPilot's own checks accept, or what
    /// could not be composed; empty when all is well.
    pub warnings: Vec<String>,
}

/// Why there is nothing to compose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ComposeError {
    #[error("the learned soft-iron matrix is singular, not finite, or a reflection")]
    Singular,
    #[error("the autopilot's COMPASS_DIA/ODI matrix is singular")]
    AutopilotSingular,
}

/// `learned` (`m_ap = S·B + h + c·I`) on top of the autopilot's `current`
/// calibration. `current_learned`: the model has seen the current vary
/// enough to know its coefficient.
///
/// # Errors
/// A matrix that cannot be inverted.
pub fn compose(
    current: &ApCompassCal,
    learned: &Calibration,
    current_learned: bool,
) -> Result<Composed, ComposeError> {
    let s = Matrix3::from_fn(|r, c| learned.soft_iron[r][c]);
    let a = s.try_inverse().ok_or(ComposeError::Singular)?;
    let m = current.matrix();
    let m_inv = m.try_inverse().ok_or(ComposeError::AutopilotSingular)?;
    let h = Vector3::from(learned.hard_iron_mgauss);
    let c = Vector3::from(learned.current_mgauss_per_a);
    let o = Vector3::from(current.offsets_mgauss);
    let full = a * m;
    if !full.iter().all(|v| v.is_finite()) {
        return Err(ComposeError::Singular);
    }
    let (r, p) = polar(&full).ok_or(ComposeError::Singular)?;
    let offsets = o - m_inv * h;
    let mut warnings = Vec::new();

    let (motor, motor_comp_type) = match current.motor_comp_type {
        // Throttle-based: ours is per ampere, theirs per throttle; theirs
        // is kept and ours not written.
        1 => {
            if current_learned {
                warnings.push(
                    "COMPASS_MOTCT = 1 (throttle) is kept: the current term learned is not written"
                        .into(),
                );
            }
            (r.transpose() * a * Vector3::from(current.motor), 1)
        }
        t => {
            let mot = if t == 2 {
                Vector3::from(current.motor)
            } else {
                Vector3::zeros()
            };
            let k = if current_learned { c } else { Vector3::zeros() };
            let written = r.transpose() * a * (mot - k);
            if t == 2 || current_learned {
                (written, 2)
            } else {
                (Vector3::zeros(), 0)
            }
        }
    };
    // ArduPilot scales by COMPASS_SCALE after the offsets: kept as it is,
    // the matrix written without it.
    let scale = if SCALE_RANGE.contains(&current.scale) {
        current.scale
    } else {
        0.0
    };
    let p = if scale > 0.0 { p / scale } else { p };
    let cal = ApCompassCal {
        offsets_mgauss: [offsets[0], offsets[1], offsets[2]],
        diagonals: [p[(0, 0)], p[(1, 1)], p[(2, 2)]],
        offdiagonals: [p[(0, 1)], p[(0, 2)], p[(1, 2)]],
        scale,
        motor: [motor[0], motor[1], motor[2]],
        motor_comp_type,
    };
    if offsets.norm() > OFFSETS_MAX_MGAUSS {
        warnings.push(format!(
            "offsets {:.0} mG long: above ArduPilot's default COMPASS_OFFS_MAX ({OFFSETS_MAX_MGAUSS:.0})",
            offsets.norm()
        ));
    }
    if cal.diagonals.iter().any(|d| !DIAGONAL_RANGE.contains(d)) {
        warnings.push(format!(
            "a diagonal outside {:.1}–{:.1}, the range ArduPilot's calibration accepts",
            DIAGONAL_RANGE.start(),
            DIAGONAL_RANGE.end()
        ));
    }
    if cal.offdiagonals.iter().any(|o| o.abs() > OFFDIAGONAL_MAX) {
        warnings.push(format!(
            "an off-diagonal beyond ±{OFFDIAGONAL_MAX}, the range ArduPilot's calibration accepts"
        ));
    }
    Ok(Composed {
        cal,
        left_out_deg: euler_deg(&r),
        warnings,
    })
}

/// `m = R·P`, `R` a rotation and `P` symmetric positive definite.
fn polar(m: &Matrix3<f64>) -> Option<(Matrix3<f64>, Matrix3<f64>)> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        // A reflection is not a mounting; it stays in P.
        return None;
    }
    // Guard the rounding of an exact rotation.
    r = (r + r.try_inverse()?.transpose()) * 0.5;
    let p = r.transpose() * m;
    let p = (p + p.transpose()) * 0.5;
    Some((r, p))
}

/// Roll, pitch, yaw (ZYX) of a body-to-body rotation, degrees.
fn euler_deg(r: &Matrix3<f64>) -> [f64; 3] {
    let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let roll = r[(2, 1)].atan2(r[(2, 2)]);
    let yaw = r[(1, 0)].atan2(r[(0, 0)]);
    [roll, pitch, yaw].map(f64::to_degrees)
}

/// The `.param` file Mission Planner reads and writes (`NAME,VALUE` lines,
/// `#` comments): the composed calibration of a compass instance.
pub fn param_file(compass: CompassId, composed: &Composed, header: &[String]) -> String {
    let suffix = instance_suffix(compass).unwrap_or("");
    let mut out = String::new();
    for line in header {
        let _ = writeln!(out, "# {line}");
    }
    let [roll, pitch, yaw] = composed.left_out_deg;
    let _ = writeln!(
        out,
        "# left out (ArduPilot's iron matrix is symmetric): a rotation of roll {roll:.2}°, pitch {pitch:.2}°, yaw {yaw:.2}°"
    );
    for w in &composed.warnings {
        let _ = writeln!(out, "# warning: {w}");
    }
    let c = &composed.cal;
    let put = |out: &mut String, name: String, v: f64| {
        let _ = writeln!(out, "{name},{v:.6}");
    };
    for (group, values) in [
        ("OFS", c.offsets_mgauss),
        ("DIA", c.diagonals),
        ("ODI", c.offdiagonals),
    ] {
        for (axis, v) in ["X", "Y", "Z"].iter().zip(values) {
            put(&mut out, format!("COMPASS_{group}{suffix}_{axis}"), v);
        }
    }
    if c.scale > 0.0 {
        put(&mut out, format!("COMPASS_SCALE{suffix}"), c.scale);
    }
    if c.motor_comp_type != 0 {
        let _ = writeln!(out, "COMPASS_MOTCT,{}", c.motor_comp_type);
        for (axis, v) in ["X", "Y", "Z"].iter().zip(c.motor) {
            put(&mut out, format!("COMPASS_MOT{suffix}_{axis}"), v);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot_z(deg: f64) -> Matrix3<f64> {
        let (s, c) = deg.to_radians().sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }

    fn apply(cal: &ApCompassCal, raw: Vector3<f64>, current_a: f64) -> Vector3<f64> {
        let mot = if cal.motor_comp_type == 2 {
            Vector3::from(cal.motor) * current_a
        } else {
            Vector3::zeros()
        };
        cal.matrix() * (raw + Vector3::from(cal.offsets_mgauss)) + mot
    }

    /// A raw reading from the true field through the autopilot's own
    /// calibration and the iron the model learned.
    struct World {
        autopilot: ApCompassCal,
        learned: Calibration,
    }

    impl World {
        fn raw(&self, b: Vector3<f64>, current_a: f64) -> Vector3<f64> {
            let s = Matrix3::from_fn(|r, c| self.learned.soft_iron[r][c]);
            let m_ap = s * b
                + Vector3::from(self.learned.hard_iron_mgauss)
                + Vector3::from(self.learned.current_mgauss_per_a) * current_a;
            let ap = &self.autopilot;
            let mot = if ap.motor_comp_type == 2 {
                Vector3::from(ap.motor) * current_a
            } else {
                Vector3::zeros()
            };
            ap.matrix().try_inverse().unwrap() * (m_ap - mot) - Vector3::from(ap.offsets_mgauss)
        }
    }

    fn world(soft: Matrix3<f64>) -> World {
        World {
            autopilot: ApCompassCal {
                offsets_mgauss: [30.0, -12.0, 55.0],
                diagonals: [1.02, 0.97, 1.01],
                offdiagonals: [0.01, -0.02, 0.015],
                scale: 0.0,
                motor: [0.5, -0.3, 1.2],
                motor_comp_type: 2,
            },
            learned: Calibration {
                soft_iron: std::array::from_fn(|r| std::array::from_fn(|c| soft[(r, c)])),
                hard_iron_mgauss: [80.0, -60.0, 40.0],
                current_mgauss_per_a: [1.5, -0.8, 2.0],
            },
        }
    }

    const SYMMETRIC: [f64; 9] = [1.06, 0.04, 0.02, 0.04, 0.95, -0.03, 0.02, -0.03, 1.01];

    #[test]
    fn given_symmetric_iron_when_composed_then_ardupilots_correction_of_the_raw_field_gives_the_earths(
    ) {
        let mut w = world(Matrix3::from_row_slice(&SYMMETRIC));
        // Offsets and a motor term of its own, no matrix: A·M stays symmetric.
        w.autopilot.diagonals = [1.0; 3];
        w.autopilot.offdiagonals = [0.0; 3];
        let c = compose(&w.autopilot, &w.learned, true).unwrap();
        assert_eq!(c.cal.motor_comp_type, 2);
        assert!(
            c.left_out_deg.iter().all(|d| d.abs() < 1e-6),
            "{:?}",
            c.left_out_deg
        );
        for (b, amps) in [
            ([240.0, 50.0, -520.0], 0.0),
            ([-100.0, 200.0, -500.0], 25.0),
        ] {
            let b = Vector3::from(b);
            let got = apply(&c.cal, w.raw(b, amps), amps);
            assert!((got - b).norm() < 1e-6, "{got} vs {b}");
        }
        assert!(c.warnings.is_empty(), "{:?}", c.warnings);
    }

    #[test]
    fn given_a_mounting_yaw_when_composed_then_it_is_left_out_and_said() {
        let w = world(Matrix3::from_row_slice(&SYMMETRIC) * rot_z(3.0));
        let c = compose(&w.autopilot, &w.learned, true).unwrap();
        // S contains R(3°): A = S⁻¹ turns back by −3° (and the product with
        // the autopilot's own symmetric matrix by a little more).
        let yaw = c.left_out_deg[2];
        assert!((yaw + 3.0).abs() < 0.2, "{:?}", c.left_out_deg);
        let heading = |v: Vector3<f64>| v[1].atan2(v[0]).to_degrees();
        for (b, amps) in [([240.0, 50.0, 0.0], 10.0), ([-100.0, 200.0, 0.0], 0.0)] {
            let b = Vector3::from(b);
            let got = apply(&c.cal, w.raw(b, amps), amps);
            let rotated = heading(got) - heading(b);
            assert!((rotated + yaw).abs() < 0.05, "{rotated} vs {yaw}");
            assert!(
                (got.norm() - b.norm()).abs() < 1e-6 * b.norm(),
                "{got} vs {b}"
            );
        }
    }

    #[test]
    fn given_an_autopilot_without_calibration_and_no_current_learned_then_no_motor_term_is_written()
    {
        let mut w = world(Matrix3::from_row_slice(&SYMMETRIC));
        w.autopilot = ApCompassCal::NONE;
        let c = compose(&w.autopilot, &w.learned, false).unwrap();
        assert_eq!(c.cal.motor_comp_type, 0);
        let text = param_file(CompassId::RawImu, &c, &["test".into()]);
        assert!(text.contains("COMPASS_OFS_X,"), "{text}");
        assert!(!text.contains("COMPASS_MOT"), "{text}");
        assert!(text.lines().filter(|l| !l.starts_with('#')).all(|l| {
            let (n, v) = l.split_once(',').unwrap();
            n.len() <= 16 && v.parse::<f64>().is_ok()
        }));
        // The offsets undo the learned hard iron through the learned matrix.
        assert!((c.cal.offsets_mgauss[0] + 80.0).abs() < 1e-9);
    }

    #[test]
    fn given_parameters_read_when_one_is_missing_then_it_is_named() {
        let mut v: BTreeMap<String, f64> = wanted(CompassId::ScaledImu2)
            .into_iter()
            .map(|n| (n, 0.0))
            .collect();
        assert!(v.contains_key("COMPASS_OFS2_X") && v.contains_key("COMPASS_MOTCT"));
        assert_eq!(
            from_params(CompassId::ScaledImu2, &v).unwrap().diagonals,
            [0.0; 3]
        );
        v.remove("COMPASS_DIA2_Y");
        assert_eq!(
            from_params(CompassId::ScaledImu2, &v),
            Err(vec!["COMPASS_DIA2_Y".to_string()])
        );
        assert!(wanted(CompassId::HighresImu).is_empty());
    }

    #[test]
    fn given_a_singular_or_reflecting_learned_matrix_then_nothing_is_composed() {
        let mut w = world(Matrix3::zeros());
        w.learned.soft_iron = [[0.0; 3]; 3];
        assert_eq!(
            compose(&ApCompassCal::NONE, &w.learned, false),
            Err(ComposeError::Singular)
        );
        // An axis turned inside out is no mounting: nothing to write.
        w.learned.soft_iron = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        assert_eq!(
            compose(&ApCompassCal::NONE, &w.learned, false),
            Err(ComposeError::Singular)
        );
    }
}
