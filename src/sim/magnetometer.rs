//! Magnetometer error model: what RAW_IMU reports for a true body field.
//!
//! m = S·B_body + h + c·I + drift(t) + noise, with
//! S = N·R_mᵀ·(I₃ + W): W soft iron (symmetric, a few %), R_m the mounting
//! misalignment (a yaw error of 1–3° and a fraction of a degree of tilt), N
//! the sensor's axis non-orthogonality (strictly lower-triangular, well under
//! 1 %); h hard iron; c the current coefficient (mG/A per axis); drift a slow
//! Gauss–Markov offset per axis; noise white per axis.
//!
//! The shapes are drawn from the seed within per-scenario ranges; then one
//! factor k scales W, N, the horizontal hard iron and c together so that the
//! heading error of a level vehicle swept through all headings hits the
//! scenario's target (a peak for the car, an RMS for the others). The vertical
//! hard iron and the mounting are left as drawn: a level vehicle barely sees
//! them. That keeps every seed inside the error band the scenario promises.

use nalgebra::{Matrix3, Vector3};

use super::kinematics::{rot_x, rot_y, rot_z, tilt_compensated_heading};
use crate::estimator::angle;
use crate::estimator::rng::{GaussMarkov, Xoshiro256};

/// Which statistic of the level heading sweep the scaling aims at.
#[derive(Debug, Clone, Copy)]
pub(crate) enum ErrorTarget {
    /// Peak |error| over all headings, drawn uniformly in [lo, hi) degrees.
    PeakDeg(f64, f64),
    /// RMS error over all headings, drawn uniformly in [lo, hi) degrees.
    RmsDeg(f64, f64),
}

/// Per-scenario ranges of the error model (before the common scaling k).
#[derive(Debug, Clone, Copy)]
pub(crate) struct MagRanges {
    /// |h_x|, |h_y| in [lo, hi) mG, random signs.
    pub(crate) hard_xy_mg: (f64, f64),
    /// |h_z| in [lo, hi) mG, random sign.
    pub(crate) hard_z_mg: (f64, f64),
    /// W_xx, W_yy, W_zz uniform in ±this.
    pub(crate) soft_diag: f64,
    /// W_xy = W_yx uniform in ±this.
    pub(crate) soft_xy: f64,
    /// W_xz = W_zx and W_yz = W_zy: |·| in [lo, hi), random signs. These couple
    /// the vertical field into the horizontal: dominant at high inclination.
    pub(crate) soft_z: (f64, f64),
    /// Lower-triangular entries of N uniform in ±this.
    pub(crate) nonortho: f64,
    /// |mounting yaw error| in [lo, hi) degrees, random sign.
    pub(crate) mount_yaw_deg: (f64, f64),
    /// Mounting roll and pitch errors uniform in ±this, degrees.
    pub(crate) mount_tilt_deg: f64,
    /// |c| per axis in [lo, hi) mG/A, random signs; (0, 0) for none.
    pub(crate) current_mg_per_a: (f64, f64),
    /// Current at which the sweep is evaluated, A.
    pub(crate) nominal_current_a: f64,
    /// White noise per axis, as the heading noise it gives in the local
    /// horizontal field, degrees.
    pub(crate) noise_heading_deg: f64,
    /// Drift: σ per axis (mG) and correlation time (s); starts from zero.
    pub(crate) drift_sigma_mg: f64,
    pub(crate) drift_tau_s: f64,
    pub(crate) target: ErrorTarget,
    /// Largest sweep RMS / peak accepted (1 for any): below ≈ 0.55 the error
    /// curve is more peaked than one harmonic with random phases gives.
    pub(crate) max_rms_to_peak: f64,
}

/// The local geomagnetic field.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Field {
    /// North, east, down, mG.
    pub(crate) ned_mg: Vector3<f64>,
    pub(crate) declination_rad: f64,
    pub(crate) inclination_rad: f64,
}

impl Field {
    pub(crate) fn horizontal_mg(&self) -> f64 {
        self.ned_mg.x.hypot(self.ned_mg.y)
    }
}

/// The drawn shapes, before scaling.
#[derive(Debug, Clone, Copy)]
struct Shape {
    w: Matrix3<f64>,
    n_lower: Matrix3<f64>,
    mount_t: Matrix3<f64>,
    hard: Vector3<f64>,
    current: Vector3<f64>,
}

impl Shape {
    /// Draws a shape and returns it with the mounting angles (roll, pitch, yaw °).
    fn draw(r: &MagRanges, rng: &mut Xoshiro256) -> (Shape, [f64; 3]) {
        let mut sym = |a: f64| rng.uniform(-a, a);
        let (d1, d2, d3, xy) = (
            sym(r.soft_diag),
            sym(r.soft_diag),
            sym(r.soft_diag),
            sym(r.soft_xy),
        );
        let (l21, l31, l32) = (sym(r.nonortho), sym(r.nonortho), sym(r.nonortho));
        let mount_roll = sym(r.mount_tilt_deg);
        let mount_pitch = sym(r.mount_tilt_deg);
        let xz = rng.signed(r.soft_z.0, r.soft_z.1);
        let yz = rng.signed(r.soft_z.0, r.soft_z.1);
        let mount_yaw = rng.signed(r.mount_yaw_deg.0, r.mount_yaw_deg.1);
        let hard = Vector3::new(
            rng.signed(r.hard_xy_mg.0, r.hard_xy_mg.1),
            rng.signed(r.hard_xy_mg.0, r.hard_xy_mg.1),
            rng.signed(r.hard_z_mg.0, r.hard_z_mg.1),
        );
        let current = if r.current_mg_per_a.1 > 0.0 {
            Vector3::new(
                rng.signed(r.current_mg_per_a.0, r.current_mg_per_a.1),
                rng.signed(r.current_mg_per_a.0, r.current_mg_per_a.1),
                rng.signed(r.current_mg_per_a.0, r.current_mg_per_a.1),
            )
        } else {
            Vector3::zeros()
        };
        let shape = Shape {
            w: Matrix3::new(d1, xy, xz, xy, d2, yz, xz, yz, d3),
            n_lower: Matrix3::new(0.0, 0.0, 0.0, l21, 0.0, 0.0, l31, l32, 0.0),
            // B_sensor = R_mᵀ·B_body: a positive mounting yaw reads the heading high.
            mount_t: (rot_z(mount_yaw.to_radians())
                * rot_y(mount_pitch.to_radians())
                * rot_x(mount_roll.to_radians()))
            .transpose(),
            hard,
            current,
        };
        (shape, [mount_roll, mount_pitch, mount_yaw])
    }

    /// Constant offset at scale k and current i: h + c·i.
    fn offset(&self, k: f64, current_a: f64) -> Vector3<f64> {
        self.hard(k) + self.current * (k * current_a)
    }

    fn s(&self, k: f64) -> Matrix3<f64> {
        (Matrix3::identity() + self.n_lower * k) * self.mount_t * (Matrix3::identity() + self.w * k)
    }

    fn hard(&self, k: f64) -> Vector3<f64> {
        Vector3::new(self.hard.x * k, self.hard.y * k, self.hard.z)
    }
}

/// Shapes tried before settling for the most peaked one.
const MAX_SHAPE_DRAWS: usize = 200;

/// The scale k at which the level sweep meets `target`. The statistic grows
/// (convex-like) with k from the mounting error alone, so bisection finds the
/// single crossing.
fn fit_scale(shape: &Shape, r: &MagRanges, target: f64, field: &Field) -> f64 {
    let metric = |k: f64| {
        let (peak, rms) = sweep(&shape.s(k), &shape.offset(k, r.nominal_current_a), field);
        match r.target {
            ErrorTarget::PeakDeg(..) => peak,
            ErrorTarget::RmsDeg(..) => rms,
        }
    };
    if metric(0.0) >= target {
        return 0.0;
    }
    let mut hi = 1.0;
    while metric(hi) < target && hi < 16.0 {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if metric(mid) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// Heading-error statistics of a level vehicle swept through 360 headings.
fn sweep(s: &Matrix3<f64>, offset: &Vector3<f64>, field: &Field) -> (f64, f64) {
    let (mut peak, mut sum2) = (0.0f64, 0.0);
    for deg in 0..360 {
        let yaw = (deg as f64).to_radians();
        let b_body = rot_z(yaw).transpose() * field.ned_mg;
        let m = s * b_body + offset;
        let heading = tilt_compensated_heading(m, 0.0, 0.0) + field.declination_rad;
        let e = angle::diff(heading, yaw).to_degrees();
        peak = peak.max(e.abs());
        sum2 += e * e;
    }
    (peak, (sum2 / 360.0).sqrt())
}

/// A drawn, scaled error model and its running drift.
#[derive(Debug, Clone)]
pub(crate) struct MagModel {
    pub(crate) s: Matrix3<f64>,
    pub(crate) hard_mg: Vector3<f64>,
    pub(crate) current_mg_per_a: Vector3<f64>,
    /// Mounting roll, pitch, yaw error, degrees.
    pub(crate) mount_deg: [f64; 3],
    pub(crate) noise_mg: f64,
    pub(crate) drift_sigma_mg: f64,
    /// Level-sweep peak and RMS heading error of the final model, degrees.
    pub(crate) sweep_peak_deg: f64,
    pub(crate) sweep_rms_deg: f64,
    drift: [GaussMarkov; 3],
    pub(crate) drift_max_mg: [f64; 3],
}

impl MagModel {
    pub(crate) fn draw(r: &MagRanges, field: &Field, dt_s: f64, rng: &mut Xoshiro256) -> Self {
        let target = match r.target {
            ErrorTarget::PeakDeg(lo, hi) | ErrorTarget::RmsDeg(lo, hi) => rng.uniform(lo, hi),
        };
        // Redraw the shape (from the same stream, so still deterministic) until
        // the error curve is as peaked as the scenario asks; keep the best.
        let mut best: Option<(f64, Shape, [f64; 3], f64)> = None;
        for _ in 0..MAX_SHAPE_DRAWS {
            let (shape, mount) = Shape::draw(r, rng);
            let k = fit_scale(&shape, r, target, field);
            let (peak, rms) = sweep(&shape.s(k), &shape.offset(k, r.nominal_current_a), field);
            let ratio = if peak > 0.0 { rms / peak } else { 0.0 };
            if best.as_ref().is_none_or(|b| ratio < b.0) {
                best = Some((ratio, shape, mount, k));
            }
            if ratio <= r.max_rms_to_peak {
                break;
            }
        }
        let Some((_, shape, mount_deg, k)) = best else {
            return MagModel::perfect(dt_s);
        };
        let s = shape.s(k);
        let hard_mg = shape.hard(k);
        let current_mg_per_a = shape.current * k;
        let (sweep_peak_deg, sweep_rms_deg) =
            sweep(&s, &shape.offset(k, r.nominal_current_a), field);
        let drift = [
            GaussMarkov::new(r.drift_sigma_mg, r.drift_tau_s, dt_s, 0.0),
            GaussMarkov::new(r.drift_sigma_mg, r.drift_tau_s, dt_s, 0.0),
            GaussMarkov::new(r.drift_sigma_mg, r.drift_tau_s, dt_s, 0.0),
        ];
        MagModel {
            s,
            hard_mg,
            current_mg_per_a,
            mount_deg,
            noise_mg: field.horizontal_mg() * r.noise_heading_deg.to_radians(),
            drift_sigma_mg: r.drift_sigma_mg,
            sweep_peak_deg,
            sweep_rms_deg,
            drift,
            drift_max_mg: [0.0; 3],
        }
    }

    /// A perfect magnetometer (tests: the declination alone).
    pub(crate) fn perfect(dt_s: f64) -> Self {
        MagModel {
            s: Matrix3::identity(),
            hard_mg: Vector3::zeros(),
            current_mg_per_a: Vector3::zeros(),
            mount_deg: [0.0; 3],
            noise_mg: 0.0,
            drift_sigma_mg: 0.0,
            sweep_peak_deg: 0.0,
            sweep_rms_deg: 0.0,
            drift: [
                GaussMarkov::new(0.0, 1.0, dt_s, 0.0),
                GaussMarkov::new(0.0, 1.0, dt_s, 0.0),
                GaussMarkov::new(0.0, 1.0, dt_s, 0.0),
            ],
            drift_max_mg: [0.0; 3],
        }
    }

    /// Advances the drift by one tick.
    pub(crate) fn step_drift(&mut self, rng: &mut Xoshiro256) {
        for (d, max) in self.drift.iter_mut().zip(self.drift_max_mg.iter_mut()) {
            let x = d.step(rng);
            *max = max.max(x.abs());
        }
    }

    /// The field the sensor reports, mG, before quantisation.
    pub(crate) fn measure(
        &self,
        b_body_mg: Vector3<f64>,
        current_a: f64,
        rng: &mut Xoshiro256,
    ) -> Vector3<f64> {
        let drift = Vector3::new(
            self.drift[0].value(),
            self.drift[1].value(),
            self.drift[2].value(),
        );
        let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * self.noise_mg;
        self.s * b_body_mg + self.hard_mg + self.current_mg_per_a * current_a + drift + noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::stream::Stream;

    fn munich() -> Field {
        Field {
            ned_mg: Vector3::new(210.0, 15.0, 440.0),
            declination_rad: (15.0f64).atan2(210.0),
            inclination_rad: 1.1,
        }
    }

    #[test]
    fn scaling_hits_the_target_for_every_seed() {
        let r = MagRanges {
            hard_xy_mg: (15.0, 60.0),
            hard_z_mg: (40.0, 150.0),
            soft_diag: 0.05,
            soft_xy: 0.03,
            soft_z: (0.0, 0.03),
            nonortho: 0.005,
            mount_yaw_deg: (1.0, 3.0),
            mount_tilt_deg: 0.3,
            current_mg_per_a: (0.0, 0.0),
            nominal_current_a: 0.0,
            noise_heading_deg: 0.25,
            drift_sigma_mg: 2.0,
            drift_tau_s: 300.0,
            target: ErrorTarget::PeakDeg(13.0, 15.0),
            max_rms_to_peak: 1.0,
        };
        for seed in 0..50 {
            let mut rng = Stream::Params.rng(seed);
            let m = MagModel::draw(&r, &munich(), 0.005, &mut rng);
            assert!(
                m.sweep_peak_deg > 12.99 && m.sweep_peak_deg < 15.01,
                "seed {seed}: {}",
                m.sweep_peak_deg
            );
        }
    }

    #[test]
    fn a_perfect_sensor_reads_the_field() {
        let m = MagModel::perfect(0.005);
        let mut rng = Stream::Mag.rng(1);
        let b = Vector3::new(100.0, -50.0, 400.0);
        assert!((m.measure(b, 10.0, &mut rng) - b).norm() < 1e-12);
    }
}
