//! Heading from a magnetometer: tilt compensation (body FRD → levelled),
//! magnetic heading, and the declination that turns it into a true heading.

use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::{degree, radian};
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;
use world_magnetic_model::uom::si::magnetic_flux_density::nanotesla;
use world_magnetic_model::GeomagneticField;

use crate::estimator::angle;

/// Levels a body-frame (FRD) field with roll and pitch (ZYX Euler angles):
/// returns the horizontal components (north-ish Xh, east-ish Yh) and the
/// vertical one (down), in the field's unit.
pub fn level_field(field_body: [f64; 3], roll_rad: f64, pitch_rad: f64) -> [f64; 3] {
    let [mx, my, mz] = field_body;
    let (sr, cr) = roll_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    let xh = mx * cp + my * sr * sp + mz * cr * sp;
    let yh = my * cr - mz * sr;
    let zv = -mx * sp + my * sr * cp + mz * cr * cp;
    [xh, yh, zv]
}

/// The body-frame (FRD) view of an NED vector at the given attitude (ZYX
/// Euler angles): `R_bnᵀ · v` with `R_bn = Rz(yaw) Ry(pitch) Rx(roll)`.
pub fn ned_to_body(v_ned: [f64; 3], roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [f64; 3] {
    let (sr, cr) = roll_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    let (sy, cy) = yaw_rad.sin_cos();
    let [n, e, d] = v_ned;
    [
        cp * cy * n + cp * sy * e - sp * d,
        (sr * sp * cy - cr * sy) * n + (sr * sp * sy + cr * cy) * e + sr * cp * d,
        (cr * sp * cy + sr * sy) * n + (cr * sp * sy - sr * cy) * e + cr * cp * d,
    ]
}

/// Earth-frame yaw rate ψ̇ = (q sin φ + r cos φ) / cos θ from the body FRD
/// rates q, r (ZYX Euler kinematics); `None` for non-finite input, or where
/// cos θ is below `min_cos_pitch`, near ±90° pitch, where it is undefined.
pub fn euler_yaw_rate_rad_s(
    q_rad_s: f64,
    r_rad_s: f64,
    roll_rad: f64,
    pitch_rad: f64,
    min_cos_pitch: f64,
) -> Option<f64> {
    let cos_pitch = pitch_rad.cos();
    if !(cos_pitch.is_finite() && cos_pitch >= min_cos_pitch) {
        return None;
    }
    let rate = (q_rad_s * roll_rad.sin() + r_rad_s * roll_rad.cos()) / cos_pitch;
    rate.is_finite().then_some(rate)
}

/// Magnetic heading of a body-frame field at the given roll and pitch, in (−π, π].
pub fn magnetic_heading(field_body: [f64; 3], roll_rad: f64, pitch_rad: f64) -> f64 {
    let [xh, yh, _] = level_field(field_body, roll_rad, pitch_rad);
    angle::wrap_pi((-yh).atan2(xh))
}

/// The WMM's view of the field at one place and date.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EarthField {
    pub declination_rad: f64,
    pub inclination_rad: f64,
    /// Total intensity, milligauss.
    pub total_mgauss: f64,
    /// North, east, down components, milligauss.
    pub ned_mgauss: [f64; 3],
    /// True when the date was outside the model's validity and was clamped to it.
    pub date_clamped: bool,
}

/// Unix seconds → (year, day of year) in UTC.
fn civil_date(unix_s: f64) -> Option<Date> {
    let days = (unix_s / 86_400.0).floor();
    if !days.is_finite() || days.abs() > 3.0e6 {
        return None;
    }
    // Howard Hinnant's days-from-civil inverse.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u8;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u8;
    let y = (yoe + era * 400 + i64::from(m <= 2)) as i32;
    Date::from_calendar_date(y, Month::try_from(m).ok()?, d).ok()
}

/// The WMM field at a place and UNIX time. A date outside the model's
/// validity (2020–2029 for the bundled coefficients) is clamped to its nearest
/// end: the secular change of declination is a fraction of a degree a year,
/// and the compensator learns any constant offset left.
///
/// Returns `None` for a position the model rejects (latitude out of range,
/// height far outside −1..850 km).
pub fn earth_field(lat_deg: f64, lon_deg: f64, alt_m: f64, unix_s: f64) -> Option<EarthField> {
    let date = civil_date(unix_s)?;
    let alt = alt_m.clamp(-900.0, 849_000.0);
    let compute = |d: Date| {
        GeomagneticField::new(
            Length::new::<meter>(alt as f32),
            Angle::new::<degree>(lat_deg as f32),
            Angle::new::<degree>(lon_deg as f32),
            d,
        )
    };
    let (field, clamped) = match compute(date) {
        Ok(f) => (f, false),
        Err(world_magnetic_model::Error::DateOutsideOfValidityRange { min_date, max_date }) => {
            let d = if date < min_date { min_date } else { max_date };
            (compute(d).ok()?, true)
        }
        Err(_) => return None,
    };
    let nt_to_mg = |b: world_magnetic_model::uom::si::f32::MagneticFluxDensity| {
        b.get::<nanotesla>() as f64 / 100.0
    };
    Some(EarthField {
        declination_rad: field.declination().get::<radian>() as f64,
        inclination_rad: field.inclination().get::<radian>() as f64,
        total_mgauss: nt_to_mg(field.f()),
        ned_mgauss: [
            nt_to_mg(field.x()),
            nt_to_mg(field.y()),
            nt_to_mg(field.z()),
        ],
        date_clamped: clamped,
    })
}

/// Great-circle-ish distance between two nearby points, metres.
pub fn distance_m(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    let r = 6_371_000.0;
    let dlat = (lat2 - lat1).to_radians();
    let dlon = (lon2 - lon1).to_radians() * ((lat1 + lat2) * 0.5).to_radians().cos();
    r * (dlat * dlat + dlon * dlon).sqrt()
}

/// Whether a field of `magnitude` mG can be a compass reading: within a
/// factor of four of the Earth's field where it is known (hard and soft iron
/// change the magnitude, but not by that much on a vehicle that can navigate
/// by compass), else between 20 and 20 000 mG. A stuck-at-zero or saturated
/// compass falls outside.
pub fn field_is_plausible(magnitude: f64, earth_ned_mgauss: Option<[f64; 3]>) -> bool {
    let earth = earth_ned_mgauss
        .map(|f| f.iter().map(|v| v * v).sum::<f64>().sqrt())
        .filter(|e| e.is_finite() && *e > 1.0);
    let (lo, hi) = match earth {
        Some(e) => (0.25 * e, 4.0 * e),
        None => (20.0, 20_000.0),
    };
    magnitude >= lo && magnitude <= hi
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    /// Body field of an earth field (north, 0, down) seen by a vehicle at (roll, pitch, yaw).
    fn body_field(n: f64, d: f64, roll: f64, pitch: f64, yaw: f64) -> [f64; 3] {
        // R_bn^T · [n, 0, d] with R = Rz(yaw) Ry(pitch) Rx(roll).
        let (sr, cr) = roll.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        let (sy, cy) = yaw.sin_cos();
        let r = [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ];
        let e = [n, 0.0, d];
        let mut b = [0.0; 3];
        for (i, bi) in b.iter_mut().enumerate() {
            *bi = (0..3).map(|k| r[k][i] * e[k]).sum();
        }
        b
    }

    #[test]
    fn level_vehicle_pointing_east_reads_east() {
        let b = body_field(200.0, 400.0, 0.0, 0.0, FRAC_PI_2);
        assert!((magnetic_heading(b, 0.0, 0.0) - FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn tilt_compensation_recovers_heading_at_known_attitudes() {
        for &(r, p, y) in &[
            (20.0, 0.0, 30.0),
            (0.0, -25.0, -120.0),
            (15.0, 20.0, 179.0),
            (-30.0, 10.0, -179.5),
        ] {
            let b = body_field(180.0, 450.0, deg(r), deg(p), deg(y));
            let h = magnetic_heading(b, deg(r), deg(p));
            assert!(
                angle::diff(h, deg(y)).abs() < 1e-9,
                "{r} {p} {y}: {}",
                h.to_degrees()
            );
        }
    }

    #[test]
    fn ned_to_body_agrees_with_the_rotation_matrix() {
        for &(r, p, y) in &[(20.0, -10.0, 30.0), (-35.0, 25.0, -170.0)] {
            let (r, p, y) = (deg(r), deg(p), deg(y));
            let want = body_field(180.0, 450.0, r, p, y);
            let got = ned_to_body([180.0, 0.0, 450.0], r, p, y);
            for k in 0..3 {
                assert!((got[k] - want[k]).abs() < 1e-9, "{got:?} vs {want:?}");
            }
            assert!(angle::diff(magnetic_heading(got, r, p), y).abs() < 1e-9);
        }
    }

    #[test]
    fn tilt_matters_without_compensation() {
        let b = body_field(180.0, 450.0, deg(20.0), 0.0, deg(45.0));
        let h = magnetic_heading(b, 0.0, 0.0);
        assert!(angle::diff(h, deg(45.0)).abs() > deg(10.0));
    }

    #[test]
    fn civil_dates() {
        assert_eq!(
            civil_date(0.0),
            Date::from_calendar_date(1970, Month::January, 1).ok()
        );
        assert_eq!(
            civil_date(1_748_736_000.0),
            Date::from_calendar_date(2025, Month::June, 1).ok()
        );
    }

    #[test]
    fn wmm_declination_at_a_known_place_and_clamped_dates() {
        // Canberra (ArduPilot SITL home), mid-2025: declination about +12°.
        let f = earth_field(-35.3632, 149.1652, 584.0, 1_748_736_000.0).unwrap();
        assert!(
            (f.declination_rad.to_degrees() - 12.0).abs() < 1.5,
            "{}",
            f.declination_rad.to_degrees()
        );
        assert!(!f.date_clamped);
        assert!((f.total_mgauss - 580.0).abs() < 30.0, "{}", f.total_mgauss);
        // 2013 is outside the bundled models: clamped, still an answer.
        let old = earth_field(-35.3632, 149.1652, 584.0, 1_381_700_000.0).unwrap();
        assert!(old.date_clamped);
        assert!(earth_field(95.0, 0.0, 0.0, 1_748_736_000.0).is_none());
    }

    #[test]
    fn a_field_near_zero_or_far_beyond_the_earths_is_no_compass_reading() {
        let earth = Some([200.0, 0.0, 400.0]);
        assert!(field_is_plausible(450.0, earth));
        assert!(field_is_plausible(200.0, earth));
        assert!(!field_is_plausible(3.0, earth));
        assert!(!field_is_plausible(5000.0, earth));
        assert!(!field_is_plausible(f64::NAN, earth));
        assert!(field_is_plausible(450.0, None));
        assert!(!field_is_plausible(5.0, None));
    }
}
