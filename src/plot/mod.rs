//! PNG figures in the style of the seed's Figs 8–12: u, w, q and theta
//! against time since release, one panel each, one line per run.
//!
//! Fonts are embedded (plotters' `ab_glyph` backend with a bundled TTF),
//! so figures render on a bare machine with no fontconfig.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::model::BodyState;

mod phase;
pub use phase::{PhaseCurve, PhaseMarker, phase_portrait};

#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    pub path: String,
    pub message: String,
}

/// One line of a figure.
pub struct Curve<'a> {
    pub label: &'a str,
    /// Time since release, s.
    pub times: &'a [f64],
    pub states: &'a [BodyState],
    /// Curves sharing a group share a colour (e.g. one locust).
    pub group: usize,
    pub dashed: bool,
}

const FONT: &str = "sans-serif";
const COLOURS: [RGBColor; 6] = [
    RGBColor(200, 30, 30),
    RGBColor(20, 140, 40),
    RGBColor(30, 60, 200),
    RGBColor(200, 120, 0),
    RGBColor(120, 0, 160),
    RGBColor(0, 150, 160),
];

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is a compile-time constant that plotters parses; a
        // failure here would be a build defect, surfaced on first draw.
        let _ = plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

/// Panels: (axis label, state index, scale from SI to the plotted unit).
const PANELS: [(&str, usize, f64); 4] = [
    ("u (m/s)", 0, 1.0),
    ("w (m/s)", 1, 1.0),
    ("q (rad/s)", 2, 1.0),
    ("theta (deg)", 3, 180.0 / std::f64::consts::PI),
];

/// u, w, q and theta against time since release, a panel each.
pub fn time_histories(path: &Path, title: &str, curves: &[Curve<'_>]) -> Result<(), PlotError> {
    let points: Vec<Vec<Vec<(f64, f64)>>> = PANELS
        .iter()
        .map(|&(_, index, scale)| {
            curves
                .iter()
                .map(|c| {
                    c.times
                        .iter()
                        .zip(c.states)
                        .map(|(t, s)| (*t, s[index] * scale))
                        .collect()
                })
                .collect()
        })
        .collect();
    let stacked: Vec<Panel<'_>> = PANELS
        .iter()
        .zip(&points)
        .enumerate()
        .map(|(i, ((label, _, _), per_curve))| Panel {
            y_label: label,
            legend: i == 0,
            lines: curves
                .iter()
                .zip(per_curve)
                .map(|(c, points)| Line {
                    label: c.label,
                    points,
                    group: c.group,
                    style: if c.dashed {
                        LineStyle::Dashed
                    } else {
                        LineStyle::Solid
                    },
                })
                .collect(),
        })
        .collect();
    panels(path, title, "time since release (s)", &stacked)
}

/// One line (or cloud of dots) of a [`panels`] figure.
pub struct Line<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
    /// Lines sharing a group share a colour (e.g. one locust).
    pub group: usize,
    pub style: LineStyle,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LineStyle {
    Solid,
    Dashed,
    /// Dots: forces against wing-beat phase, as the seed's Figs 2–7
    /// scatter them.
    Dots,
}

/// A panel: its y-axis label and its lines.
pub struct Panel<'a> {
    pub y_label: &'a str,
    pub lines: Vec<Line<'a>>,
    pub legend: bool,
}

/// Panels stacked over one shared x axis.
pub fn panels(
    path: &Path,
    title: &str,
    x_label: &str,
    stacked: &[Panel<'_>],
) -> Result<(), PlotError> {
    register_font();
    let fail = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let height = 120 + 330 * stacked.len().max(1) as u32;
    let root = BitMapBackend::new(path, (1000, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let root = root.titled(title, (FONT, 24)).map_err(|e| fail(&e))?;
    let areas = root.split_evenly((stacked.len().max(1), 1));
    let bounds = |pick: fn(&(f64, f64)) -> f64, lines: &mut dyn Iterator<Item = &Line<'_>>| {
        let (lo, hi) = lines
            .flat_map(|l| l.points.iter().map(pick))
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        if lo.is_finite() && hi > lo {
            let pad = (hi - lo) * 0.03;
            (lo - pad, hi + pad)
        } else if lo.is_finite() {
            (lo - 1.0, lo + 1.0)
        } else {
            (0.0, 1.0)
        }
    };
    let x_range = bounds(|p| p.0, &mut stacked.iter().flat_map(|p| p.lines.iter()));
    for (area, panel) in areas.iter().zip(stacked) {
        let y_range = bounds(|p| p.1, &mut panel.lines.iter());
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(80)
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(panel.y_label)
            .label_style((FONT, 16))
            .axis_desc_style((FONT, 18))
            .draw()
            .map_err(|e| fail(&e))?;
        for line in &panel.lines {
            let colour = COLOURS[line.group % COLOURS.len()];
            let style = ShapeStyle {
                color: colour.to_rgba(),
                filled: true,
                stroke_width: if line.style == LineStyle::Dots { 1 } else { 2 },
            };
            let points = line.points.iter().copied();
            let series = match line.style {
                LineStyle::Dots => chart.draw_series(points.map(|p| Circle::new(p, 1, style))),
                LineStyle::Dashed => chart.draw_series(DashedLineSeries::new(points, 8, 5, style)),
                LineStyle::Solid => chart.draw_series(LineSeries::new(points, style)),
            }
            .map_err(|e| fail(&e))?;
            series
                .label(line.label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
        if panel.legend {
            chart
                .configure_series_labels()
                .label_font((FONT, 15))
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| fail(&e))?;
        }
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
