//! PNG figures in the style of the seed's Figs 8–12: u, w, q and theta
//! against time since release, one panel each, one line per run.
//!
//! Fonts are embedded (plotters' `ab_glyph` backend with a bundled TTF),
//! so figures render on a bare machine with no fontconfig.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::model::BodyState;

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

pub fn time_histories(path: &Path, title: &str, curves: &[Curve<'_>]) -> Result<(), PlotError> {
    register_font();
    let fail = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let root = BitMapBackend::new(path, (1000, 1400)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let root = root.titled(title, (FONT, 24)).map_err(|e| fail(&e))?;
    let panels = root.split_evenly((4, 1));
    let t_max = curves
        .iter()
        .filter_map(|c| c.times.last())
        .fold(0.0f64, |a, &b| a.max(b))
        .max(1e-3);
    for (area, (label, index, scale)) in panels.iter().zip(PANELS) {
        let values = curves
            .iter()
            .flat_map(|c| c.states.iter().map(move |s| s[index] * scale));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = ((hi - lo) * 0.05).max(1e-9);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .x_desc("time since release (s)")
            .y_desc(label)
            .label_style((FONT, 16))
            .axis_desc_style((FONT, 18))
            .draw()
            .map_err(|e| fail(&e))?;
        for curve in curves {
            let colour = COLOURS[curve.group % COLOURS.len()];
            let points = curve
                .times
                .iter()
                .zip(curve.states)
                .map(|(t, s)| (*t, s[index] * scale));
            let style = ShapeStyle {
                color: colour.to_rgba(),
                filled: false,
                stroke_width: 2,
            };
            let series = if curve.dashed {
                chart.draw_series(DashedLineSeries::new(points, 8, 5, style))
            } else {
                chart.draw_series(LineSeries::new(points, style))
            }
            .map_err(|e| fail(&e))?;
            if index == 0 {
                series.label(curve.label).legend(move |(x, y)| {
                    PathElement::new(
                        vec![(x, y), (x + 20, y)],
                        ShapeStyle {
                            color: colour.to_rgba(),
                            filled: false,
                            stroke_width: 2,
                        },
                    )
                });
            }
        }
        if index == 0 {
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
