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

#[cfg(test)]
mod props {
    use super::*;
    use proptest::prelude::*;

    /// Angles up to a few thousand turns either way: far enough to test the
    /// wrapping, near enough that `sin` and `rem_euclid` agree to 1e-9.
    fn angle() -> impl Strategy<Value = f64> {
        prop_oneof![
            -1e4..1e4f64,
            -4.0 * PI..4.0 * PI,
            Just(PI),
            Just(-PI),
            Just(0.0),
            Just(TAU),
        ]
    }

    fn same_direction(a: f64, b: f64) -> bool {
        (a.sin() - b.sin()).abs() < 1e-9 && (a.cos() - b.cos()).abs() < 1e-9
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn wrap_lands_in_range_and_keeps_the_direction(a in angle()) {
            let w = wrap_pi(a);
            prop_assert!(w > -PI && w <= PI, "{w}");
            prop_assert!(same_direction(w, a));
            let z = wrap_2pi(a);
            prop_assert!((0.0..TAU).contains(&z), "{z}");
            prop_assert!(same_direction(z, a));
            prop_assert_eq!(wrap_pi(w), w);
        }

        #[test]
        fn difference_is_the_short_signed_way(a in angle(), b in angle(), k in -3i32..=3) {
            let d = diff(a, b);
            prop_assert!(d > -PI && d <= PI, "{d}");
            prop_assert!(same_direction(b + d, a));
            // Antisymmetric away from the half turn, where both signs are the same arc.
            if d.abs() < PI - 1e-9 {
                prop_assert!((diff(b, a) + d).abs() < 1e-9);
            }
            // Whole turns added to either side change nothing.
            let turned = diff(a + f64::from(k) * TAU, b);
            prop_assert!(same_direction(turned, d) && (turned.abs() - d.abs()).abs() < 1e-9);
            prop_assert!(diff(a, a).abs() < 1e-9);
        }

        #[test]
        fn interpolation_stays_on_the_short_arc(a in angle(), b in angle(), t in 0.0..=1.0f64) {
            let m = lerp(a, b, t);
            prop_assert!(m > -PI && m <= PI);
            prop_assert!(same_direction(lerp(a, b, 0.0), a));
            prop_assert!(same_direction(lerp(a, b, 1.0), b));
            let whole = diff(b, a).abs();
            let (to_a, to_b) = (diff(m, a).abs(), diff(b, m).abs());
            prop_assert!((to_a + to_b - whole).abs() < 1e-9, "{to_a} + {to_b} vs {whole}");
            prop_assert!((to_a - t * whole).abs() < 1e-9);
        }

        #[test]
        fn circular_mean_turns_with_its_inputs(
            centre in -PI..PI,
            spread in prop::collection::vec(-1.5..1.5f64, 1..50),
            turn in -10.0..10.0f64,
            k in prop::collection::vec(-2i32..=2, 50),
        ) {
            // Angles within ±1.5 rad of a centre, some given whole extra turns.
            let angles: Vec<f64> = spread
                .iter()
                .zip(&k)
                .map(|(s, k)| centre + s + f64::from(*k) * TAU)
                .collect();
            let m = circular_mean(angles.iter().copied()).unwrap();
            prop_assert!(m > -PI && m <= PI);
            // Inside the arc the angles span, so within 1.5 rad of the centre.
            prop_assert!(diff(m, centre).abs() <= 1.5 + 1e-9);
            let turned = circular_mean(angles.iter().map(|a| a + turn)).unwrap();
            prop_assert!(same_direction(turned, m + turn), "{turned} vs {m} + {turn}");
            let mut reversed = angles.clone();
            reversed.reverse();
            prop_assert!(diff(circular_mean(reversed).unwrap(), m).abs() < 1e-9);
            prop_assert!(diff(circular_mean([centre; 7]).unwrap(), centre).abs() < 1e-9);
        }

        #[test]
        fn sectors_partition_the_circle(a in angle(), n in 1usize..=360) {
            let s = sector(a, n);
            prop_assert!(s < n);
            let width = TAU / n as f64;
            let start = s as f64 * width;
            let z = wrap_2pi(a);
            prop_assert!(z >= start - 1e-9 && z < start + width + 1e-9, "{z} not in sector {s} of {n}");
        }
    }
}
