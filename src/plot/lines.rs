//! Line charts: a training loss curve and stacked time-series panels.

use super::{number, render, text};
use crate::ensure;
use crate::error::Result;
use plotters::prelude::*;
use std::path::Path;

type Drawn = std::result::Result<(), Box<dyn std::error::Error>>;

/// The size of [`loss_curve`]'s picture.
pub const LOSS_SIZE: (u32, u32) = (800, 450);

/// One curve of a panel: `values[i]` at time `i · dt`.
pub struct Series {
    pub name: String,
    pub colour: [u8; 3],
    pub values: Vec<f64>,
}

/// One panel of [`time_panels`]: its y axis label (with the unit), the
/// range it shows (values outside are clipped to it) and its curves.
pub struct Panel {
    pub label: String,
    pub range: (f64, f64),
    pub series: Vec<Series>,
}

/// A training loss curve, `points` = (step, loss), on a log scale around
/// the finite positive losses (see [`log_axis`]), with a running mean over
/// 2 % of the steps drawn over the raw values (a per-step loss is noisy).
/// 800 × 450 pixels.
pub fn loss_curve(title: &str, points: &[(u64, f32)], path: &Path) -> Result<()> {
    let kept: Vec<(f64, f64)> = points
        .iter()
        .filter(|(_, l)| l.is_finite() && *l > 0.0)
        .map(|&(s, l)| (s as f64, l as f64))
        .collect();
    let (x0, x1) = match (kept.first(), kept.last()) {
        (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0),
        (Some(a), _) => (a.0, a.0 + 1.0),
        _ => (0.0, 1.0),
    };
    let (lo, hi) = kept
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
    let axis = if kept.is_empty() {
        log_axis(0.1, 1.0)
    } else {
        log_axis(lo, hi)
    };
    let window = (kept.len() / 50).max(1);
    let mean = running_mean(&kept, window);
    render(path, LOSS_SIZE, |root| -> Drawn {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(root)
            .caption(title, text(22))
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(78)
            .build_cartesian_2d(
                x0..x1,
                (axis.lo / 1.01..axis.hi * 1.01)
                    .log_scale()
                    .with_key_points(axis.labelled.clone())
                    .with_light_points(axis.light.clone()),
            )?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss (log scale)")
            .label_style(text(14))
            .axis_desc_style(text(16))
            .x_label_formatter(&|v| number(*v))
            .y_label_formatter(&|v| number(*v))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        if kept.is_empty() {
            root.draw_text(
                "no finite positive loss to plot",
                &text(16),
                (LOSS_SIZE.0 as i32 / 2 - 110, LOSS_SIZE.1 as i32 / 2),
            )?;
            return Ok(());
        }
        let raw = RGBColor(158, 202, 225);
        chart
            .draw_series(LineSeries::new(kept.iter().copied(), raw.stroke_width(1)))?
            .label("per step")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], raw.stroke_width(2)));
        let dark = RGBColor(8, 81, 156);
        chart
            .draw_series(LineSeries::new(mean, dark.stroke_width(2)))?
            .label(format!("mean of {window} steps"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], dark.stroke_width(2))
            });
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .label_font(text(14))
            .draw()?;
        Ok(())
    })
}

/// A log axis around the losses: its ends and labelled ticks are 1, 2 or 5
/// times a power of ten (only the powers of ten over more than three
/// decades), grid lines at every integer multiple of a power of ten.
struct LogAxis {
    lo: f64,
    hi: f64,
    labelled: Vec<f64>,
    light: Vec<f64>,
}

fn log_axis(lo: f64, hi: f64) -> LogAxis {
    let (k0, k1) = (lo.log10().floor() as i32 - 1, hi.log10().ceil() as i32 + 1);
    let nice: Vec<f64> = (k0..=k1)
        .flat_map(|k| [1.0, 2.0, 5.0].map(|m| m * 10f64.powi(k)))
        .collect();
    let eps = 1e-9;
    let a = nice.iter().rev().find(|&&c| c <= lo * (1.0 + eps)).copied();
    let a = a.unwrap_or(nice[0]);
    let b = nice
        .iter()
        .find(|&&c| c >= hi * (1.0 - eps) && c > a)
        .copied();
    let b = b.unwrap_or(a * 10.0);
    let within = |c: &f64| *c >= a * (1.0 - eps) && *c <= b * (1.0 + eps);
    let mut labelled: Vec<f64> = nice.iter().copied().filter(within).collect();
    if b / a > 1e3 {
        labelled.retain(|c| (c.log10() - c.log10().round()).abs() < 1e-6);
    }
    let light = (k0..=k1)
        .flat_map(|k| (1..10).map(move |m| m as f64 * 10f64.powi(k)))
        .filter(within)
        .collect();
    LogAxis {
        lo: a,
        hi: b,
        labelled,
        light,
    }
}

/// The mean of each point's `window` predecessors (itself included).
fn running_mean(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= points[i - window].1;
        }
        out.push((x, sum / (i + 1).min(window) as f64));
    }
    out
}

/// The size of [`time_panels`]' picture for `n` panels.
pub fn panels_size(n: usize) -> (u32, u32) {
    (900, 50 + 210 * n as u32)
}

/// Panels stacked top to bottom over one time axis (`time_label`, e.g.
/// "time (s)"), sample `i` of every series at `i · dt`; each panel has its
/// own y axis and a legend. 900 × (50 + 210 · panels) pixels.
pub fn time_panels(
    title: &str,
    dt: f64,
    time_label: &str,
    panels: &[Panel],
    path: &Path,
) -> Result<()> {
    ensure!(
        (1..=16).contains(&panels.len()),
        "{}: {} panels, expected 1 to 16",
        path.display(),
        panels.len()
    );
    ensure!(
        dt.is_finite() && dt > 0.0,
        "{}: time step {dt} is not positive",
        path.display()
    );
    let mut n = 0;
    for p in panels {
        ensure!(
            p.range.0.is_finite() && p.range.1.is_finite() && p.range.0 < p.range.1,
            "{}: panel '{}' has range {:?}, expected low < high",
            path.display(),
            p.label,
            p.range
        );
        for s in &p.series {
            n = n.max(s.values.len());
        }
    }
    ensure!(n > 0, "{}: no values to plot", path.display());
    let t_max = (n.max(2) - 1) as f64 * dt;
    render(path, panels_size(panels.len()), |root| -> Drawn {
        root.fill(&WHITE)?;
        let body = root.titled(title, text(22))?;
        let areas = body.split_evenly((panels.len(), 1));
        for (i, (p, area)) in panels.iter().zip(&areas).enumerate() {
            let last = i + 1 == panels.len();
            let mut chart = ChartBuilder::on(area)
                .margin_left(14)
                .margin_right(14)
                .margin_top(8)
                .x_label_area_size(if last { 46 } else { 26 })
                .y_label_area_size(78)
                .build_cartesian_2d(0.0..t_max, p.range.0..p.range.1)?;
            let mut mesh = chart.configure_mesh();
            mesh.y_desc(p.label.as_str())
                .label_style(text(14))
                .axis_desc_style(text(16))
                .x_label_formatter(&|v| number(*v))
                .y_label_formatter(&|v| number(*v))
                .light_line_style(RGBColor(238, 238, 238));
            if last {
                mesh.x_desc(time_label);
            }
            mesh.draw()?;
            let (lo, hi) = p.range;
            for s in &p.series {
                let c = RGBColor(s.colour[0], s.colour[1], s.colour[2]);
                // Non-finite samples are left out rather than drawn at an edge.
                let pts = s
                    .values
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, v)| (i as f64 * dt, v.clamp(lo, hi)));
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .label_font(text(14))
                .draw()?;
        }
        Ok(())
    })
}

/// One curve of an [`XyPanel`]: (x, y) points drawn as a line with markers.
pub struct XySeries {
    pub name: String,
    pub colour: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// One panel of [`xy_panels`]: its x axis label (with the unit) and its curves.
pub struct XyPanel {
    pub x_label: String,
    pub series: Vec<XySeries>,
}

/// Panels side by side, each with its own x axis and the shared y axis
/// `y_label` over `y_range`. (360 · panels + 60) × 420 pixels.
pub fn xy_panels(
    title: &str,
    y_label: &str,
    y_range: (f64, f64),
    panels: &[XyPanel],
    path: &Path,
) -> Result<()> {
    ensure!(
        (1..=8).contains(&panels.len()),
        "{}: {} panels, expected 1 to 8",
        path.display(),
        panels.len()
    );
    let size = (60 + 360 * panels.len() as u32, 420);
    render(path, size, |root| -> Drawn {
        root.fill(&WHITE)?;
        let body = root.titled(title, text(22))?;
        let areas = body.split_evenly((1, panels.len()));
        for (p, area) in panels.iter().zip(&areas) {
            let pts = p.series.iter().flat_map(|s| s.points.iter());
            let (x0, x1) = pts.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(x, _)| {
                (a.min(x), b.max(x))
            });
            let (x0, x1) = match (x0.is_finite(), x1 > x0) {
                (true, true) => (x0 - 0.05 * (x1 - x0), x1 + 0.05 * (x1 - x0)),
                (true, false) => (x0 - 1.0, x0 + 1.0),
                _ => (0.0, 1.0),
            };
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(46)
                .y_label_area_size(60)
                .build_cartesian_2d(x0..x1, y_range.0..y_range.1)?;
            chart
                .configure_mesh()
                .x_desc(p.x_label.as_str())
                .y_desc(y_label)
                .label_style(text(14))
                .axis_desc_style(text(16))
                .x_label_formatter(&|v| number(*v))
                .y_label_formatter(&|v| number(*v))
                .light_line_style(RGBColor(238, 238, 238))
                .draw()?;
            for s in &p.series {
                let c = RGBColor(s.colour[0], s.colour[1], s.colour[2]);
                let points = &s.points;
                chart
                    .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2)))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    });
                chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .label_font(text(14))
                .draw()?;
        }
        Ok(())
    })
}
