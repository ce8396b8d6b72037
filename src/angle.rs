//! Angle arithmetic on the circle. Every yaw that is compared, averaged or
//! interpolated goes through here. Radians throughout.

use std::f64::consts::{PI, TAU};

/// Wraps an angle to (−π, π].
#[inline]
pub fn wrap_pi(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let mut w = a.rem_euclid(TAU);
    if w > PI {
        w -= TAU;
    }
    w
}

/// Wraps an angle to [0, 2π).
#[inline]
pub fn wrap_2pi(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let w = a.rem_euclid(TAU);
    // rem_euclid can return TAU itself for tiny negative inputs.
    if w >= TAU {
        0.0
    } else {
        w
    }
}

/// Signed shortest difference `a − b`, in (−π, π]: 179° against −179° is −2°.
#[inline]
pub fn diff(a: f64, b: f64) -> f64 {
    wrap_pi(a - b)
}

/// Interpolates on the circle from `a` (at `t = 0`) to `b` (at `t = 1`) along
/// the shorter arc. `t` outside [0, 1] extrapolates.
#[inline]
pub fn lerp(a: f64, b: f64, t: f64) -> f64 {
    wrap_pi(a + t * diff(b, a))
}

/// Circular mean of the angles; `None` for an empty input or when the
/// resultant vanishes (angles spread evenly round the circle).
pub fn circular_mean<I: IntoIterator<Item = f64>>(angles: I) -> Option<f64> {
    let (mut s, mut c, mut n) = (0.0, 0.0, 0usize);
    for a in angles {
        s += a.sin();
        c += a.cos();
        n += 1;
    }
    if n == 0 || (s * s + c * c).sqrt() < 1e-9 * n as f64 {
        return None;
    }
    Some(s.atan2(c))
}

/// Index 0..sectors of the sector that holds `a`, sectors counted from 0 rad
/// (north) clockwise.
#[inline]
pub fn sector(a: f64, sectors: usize) -> usize {
    let s = (wrap_2pi(a) / TAU * sectors as f64) as usize;
    s.min(sectors.saturating_sub(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    #[test]
    fn difference_across_the_seam_is_short() {
        assert!((diff(deg(179.0), deg(-179.0)) - deg(-2.0)).abs() < 1e-12);
        assert!((diff(deg(-179.0), deg(179.0)) - deg(2.0)).abs() < 1e-12);
        assert!((diff(deg(1.0), deg(359.0)) - deg(2.0)).abs() < 1e-12);
    }

    #[test]
    fn wrap_ranges() {
        assert!((wrap_pi(deg(540.0)) - PI).abs() < 1e-12);
        assert!((wrap_pi(deg(-540.0)) - PI).abs() < 1e-12);
        assert!(wrap_pi(-PI) == PI);
        assert!((wrap_2pi(deg(-90.0)) - deg(270.0)).abs() < 1e-12);
        assert!(wrap_2pi(-1e-18) < TAU);
        assert!(wrap_pi(f64::NAN).is_nan());
    }

    #[test]
    fn interpolation_takes_the_short_arc() {
        let m = lerp(deg(170.0), deg(-170.0), 0.5);
        assert!((m.abs() - PI).abs() < 1e-12);
        let q = lerp(deg(170.0), deg(-170.0), 0.25);
        assert!((q - deg(175.0)).abs() < 1e-12);
    }

    #[test]
    fn mean_across_the_seam() {
        let m = circular_mean([deg(179.0), deg(-179.0), deg(180.0)]).unwrap();
        assert!(diff(m, PI).abs() < 1e-9);
        assert!(circular_mean(std::iter::empty()).is_none());
        assert!(circular_mean([0.0, PI]).is_none());
    }

    #[test]
    fn sectors_cover_the_circle() {
        assert_eq!(sector(0.0, 12), 0);
        assert_eq!(sector(deg(-1.0), 12), 11);
        assert_eq!(sector(deg(31.0), 12), 1);
        assert_eq!(sector(PI, 12), 6);
    }
}
