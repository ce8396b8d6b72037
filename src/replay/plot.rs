//! The `--plot` SVG, after the paper's figures 6 and 7: reference, raw and
//! compensated heading over time, and their errors against the truth, with
//! outages shaded.

use std::path::Path;

use plotters::prelude::*;

use crate::estimator::angle;

/// One magnetometer sample, degrees.
#[derive(Debug, Clone, Copy)]
pub struct PlotPoint {
    pub log_s: f64,
    pub reference_deg: f64,
    pub raw_deg: f64,
    pub compensated_deg: f64,
    pub truth_deg: f64,
}

/// The series to plot, decimated as they arrive so memory stays bounded.
#[derive(Debug, Clone)]
pub struct PlotData {
    points: Vec<PlotPoint>,
    stride: usize,
    seen: usize,
    /// Outage windows, seconds from the first record.
    pub outages: Vec<(f64, f64)>,
}

impl PlotData {
    const MAX_POINTS: usize = 6000;

    pub fn new(outages: Vec<(f64, f64)>) -> Self {
        PlotData {
            points: Vec::with_capacity(Self::MAX_POINTS),
            stride: 1,
            seen: 0,
            outages,
        }
    }

    pub fn push(&mut self, p: PlotPoint) {
        if self.seen % self.stride == 0 {
            if self.points.len() == Self::MAX_POINTS {
                // Keep every other point and take half as many from now on.
                let mut i = 0;
                self.points.retain(|_| {
                    i += 1;
                    i % 2 == 1
                });
                self.stride *= 2;
            }
            if self.seen % self.stride == 0 {
                self.points.push(p);
            }
        }
        self.seen += 1;
    }

    /// Writes the figure.
    ///
    /// # Errors
    /// The drawing backend failed (for example, the file cannot be written).
    pub fn write_svg(&self, path: &Path, title: &str) -> Result<(), Box<dyn std::error::Error>> {
        let root = SVGBackend::new(path, (1200, 800)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 18))?;
        let (top, bottom) = root.split_vertically(440);
        let t_end = self
            .points
            .last()
            .map(|p| p.log_s)
            .unwrap_or(1.0)
            .max(self.outages.iter().map(|o| o.1).fold(0.0, f64::max))
            .max(1.0);
        let wrap360 = |d: f64| angle::wrap_2pi(d.to_radians()).to_degrees();

        let mut h = ChartBuilder::on(&top)
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .caption("heading (°)", ("sans-serif", 14))
            .build_cartesian_2d(0.0..t_end, 0.0..360.0)?;
        h.configure_mesh().x_desc("s").y_labels(7).draw()?;
        self.shade(&mut h, 0.0, 360.0)?;
        let series: [(&str, RGBColor, fn(&PlotPoint) -> f64); 3] = [
            ("reference (ATTITUDE.yaw)", BLACK, |p| p.reference_deg),
            ("raw", RED, |p| p.raw_deg),
            ("compensated", BLUE, |p| p.compensated_deg),
        ];
        for (name, color, f) in series {
            h.draw_series(
                self.points
                    .iter()
                    .map(|p| Circle::new((p.log_s, wrap360(f(p))), 1, color.filled())),
            )?
            .label(name)
            .legend(move |(x, y)| Circle::new((x, y), 3, color.filled()));
        }
        h.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;

        let err = |a: f64, b: f64| angle::diff(a.to_radians(), b.to_radians()).to_degrees();
        let lim = self
            .points
            .iter()
            .map(|p| err(p.raw_deg, p.truth_deg).abs())
            .fold(2.0, f64::max)
            .min(180.0);
        let mut e = ChartBuilder::on(&bottom)
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .caption("error against truth (°)", ("sans-serif", 14))
            .build_cartesian_2d(0.0..t_end, -lim..lim)?;
        e.configure_mesh().x_desc("s").draw()?;
        self.shade(&mut e, -lim, lim)?;
        e.draw_series(LineSeries::new(
            self.points
                .iter()
                .map(|p| (p.log_s, err(p.raw_deg, p.truth_deg))),
            RED,
        ))?
        .label("raw")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
        e.draw_series(LineSeries::new(
            self.points
                .iter()
                .map(|p| (p.log_s, err(p.compensated_deg, p.truth_deg))),
            BLUE,
        ))?
        .label("compensated")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
        e.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    }

    fn shade<DB: DrawingBackend>(
        &self,
        chart: &mut ChartContext<
            '_,
            DB,
            Cartesian2d<
                plotters::coord::types::RangedCoordf64,
                plotters::coord::types::RangedCoordf64,
            >,
        >,
        lo: f64,
        hi: f64,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        chart.draw_series(self.outages.iter().map(|&(a, b)| {
            Rectangle::new(
                [(a, lo), (b, hi)],
                RGBColor(255, 200, 120).mix(0.35).filled(),
            )
        }))?;
        Ok(())
    }
}
