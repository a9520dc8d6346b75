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
mod text;
pub use phase::{PhaseCurve, PhaseMarker, phase_portrait};
use text::{draw_centred, draw_text, draw_title, text_width};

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
    pub colour: LineColour,
    pub style: LineStyle,
}

const FONT: &str = "sans-serif";
/// Categorical colours: red, green and blue first (the seed's locusts R, G
/// and B), then seven more that stay apart from them and each other.
const COLOURS: [RGBColor; 10] = [
    RGBColor(200, 30, 30),
    RGBColor(20, 140, 40),
    RGBColor(30, 60, 200),
    RGBColor(230, 130, 0),
    RGBColor(130, 40, 170),
    RGBColor(0, 160, 170),
    RGBColor(140, 80, 40),
    RGBColor(230, 90, 170),
    RGBColor(110, 110, 110),
    RGBColor(150, 150, 0),
];

/// How a line is coloured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LineColour {
    /// One of ten categorical colours (wrapping past ten): lines of one
    /// group (a locust) share it. 0, 1 and 2 are red, green and blue.
    Group(usize),
    /// A place in [0, 1] along an ordered scale (dark blue to yellow-green):
    /// for an ordered set such as trials or the conditions of a series,
    /// which no count exhausts.
    Ramp(f64),
    /// Reference lines: limits, the unit circle.
    Reference,
}

impl LineColour {
    fn rgb(self) -> RGBColor {
        match self {
            Self::Group(i) => COLOURS[i % COLOURS.len()],
            Self::Ramp(s) => ramp(s),
            Self::Reference => RGBColor(70, 70, 70),
        }
    }
}

/// A viridis-like ordered scale, stopped short of the yellow that vanishes
/// on white.
fn ramp(s: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (70.0, 185.0, 100.0),
        (170.0, 200.0, 30.0),
    ];
    let s = if s.is_finite() {
        s.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = s * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let mix = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The ramp colour of item `k` of `n`.
pub fn ramp_of(k: usize, n: usize) -> LineColour {
    LineColour::Ramp(if n > 1 {
        k as f64 / (n - 1) as f64
    } else {
        0.0
    })
}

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

/// u, w, q and theta against time since release, a panel each, with any
/// `more` panels (of the same curves) below.
pub fn time_histories(
    path: &Path,
    title: &str,
    curves: &[Curve<'_>],
    more: Vec<Panel<'_>>,
) -> Result<(), PlotError> {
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
    let mut stacked: Vec<Panel<'_>> = PANELS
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
                    colour: c.colour,
                    style: c.style,
                })
                .collect(),
            y_range: None,
        })
        .collect();
    stacked.extend(more);
    panels(path, title, "time since release (s)", &stacked)
}

/// One line (or cloud of dots) of a [`panels`] figure.
pub struct Line<'a> {
    /// Its legend entry; lines with an empty label have none, and lines
    /// with the same label share one.
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
    pub colour: LineColour,
    pub style: LineStyle,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LineStyle {
    Solid,
    Dashed,
    Dotted,
    /// Long dashes: a fourth run of one colour.
    LongDashed,
    /// A dense measured trace (a wing beat's forces), 1 px: it reverses
    /// at nearly every point, and a 2 px line's joins spike out of its
    /// panel.
    Trace,
    /// Dots: forces against wing-beat phase, as the seed's Figs 2–7
    /// scatter them.
    Dots,
}

/// The column right of the panels that holds their legends, px.
const LEGEND_WIDTH: u32 = 220;

impl Line<'_> {
    fn shape(&self) -> ShapeStyle {
        ShapeStyle {
            color: self.colour.rgb().to_rgba(),
            filled: true,
            stroke_width: match (self.style, self.colour) {
                (LineStyle::Dots | LineStyle::Trace, _) => 1,
                (_, LineColour::Reference) => 1,
                _ => 2,
            },
        }
    }
}

/// A legend in its own column: one entry per label, each with a swatch
/// drawn in the line's own colour and style; what does not fit is counted.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    lines: &[Line<'_>],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut entries: Vec<&Line<'_>> = Vec::new();
    for line in lines.iter().filter(|l| !l.label.is_empty()) {
        if !entries.iter().any(|e| e.label == line.label) {
            entries.push(line);
        }
    }
    let row = 19;
    let (top, left) = (14, 8);
    let fits = ((area.dim_in_pixel().1 as i32 - top) / row).max(1) as usize;
    let shown = if entries.len() > fits {
        fits - 1
    } else {
        entries.len()
    };
    for (k, line) in entries.iter().take(shown).enumerate() {
        let y = top + row * k as i32;
        let style = line.shape();
        let x = left;
        match line.style {
            LineStyle::Solid | LineStyle::Trace => {
                area.draw(&PathElement::new(vec![(x, y), (x + 30, y)], style))?
            }
            LineStyle::Dashed => {
                for from in [x, x + 12, x + 24] {
                    area.draw(&PathElement::new(vec![(from, y), (from + 7, y)], style))?;
                }
            }
            LineStyle::Dotted => {
                for from in (x..x + 30).step_by(6) {
                    area.draw(&PathElement::new(vec![(from, y), (from + 2, y)], style))?;
                }
            }
            LineStyle::LongDashed => {
                for from in [x, x + 17] {
                    area.draw(&PathElement::new(vec![(from, y), (from + 13, y)], style))?;
                }
            }
            LineStyle::Dots => {
                for from in (x + 3..x + 30).step_by(8) {
                    area.draw(&Circle::new((from, y), 2, style))?;
                }
            }
        }
        draw_text(area, line.label, (x + 38, y - 8), 14.0, false)?;
    }
    if shown < entries.len() {
        let y = top + row * shown as i32;
        draw_text(
            area,
            &format!("... and {} more", entries.len() - shown),
            (left + 38, y - 8),
            14.0,
            false,
        )?;
    }
    Ok(())
}

/// A panel: its y-axis label and its lines.
pub struct Panel<'a> {
    pub y_label: &'a str,
    pub lines: Vec<Line<'a>>,
    pub legend: bool,
    /// The y axis's range, where its lines' own would mislead (a flag
    /// that stays 0 drawn on −1…1); `None`: the lines' range.
    pub y_range: Option<(f64, f64)>,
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
    let with_legend = stacked.iter().any(|p| p.legend);
    let width = if with_legend {
        1000 + LEGEND_WIDTH
    } else {
        1000
    };
    let height = 120 + 330 * stacked.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (title_area, root) = root.split_vertically(40);
    draw_title(
        &title_area,
        title,
        (width as i32 / 2, 10, width as i32),
        (22.0, 40),
    )
    .map_err(|e| fail(&e))?;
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
        let (area, legend_area) = if with_legend {
            let (chart, legend) = area.split_horizontally(1000);
            (chart, Some(legend))
        } else {
            (area.clone(), None)
        };
        let y_range = panel
            .y_range
            .unwrap_or_else(|| bounds(|p| p.1, &mut panel.lines.iter()));
        let (margin, x_area, y_area) = (12, 48, 90);
        let mut chart = ChartBuilder::on(&area)
            .margin(margin)
            .x_label_area_size(x_area)
            .y_label_area_size(y_area)
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .label_style((FONT, 16))
            .draw()
            .map_err(|e| fail(&e))?;
        // The axis titles, drawn a glyph at a time (see text.rs).
        let (w, h) = area.dim_in_pixel();
        let (w, h) = (w as i32, h as i32);
        let plot_left = margin + y_area;
        let plot_width = w - plot_left - margin;
        let plot_height = h - 2 * margin - x_area;
        draw_centred(
            &area,
            x_label,
            (plot_left + plot_width / 2, h - margin - 20),
            18.0,
        )
        .map_err(|e| fail(&e))?;
        draw_text(
            &area,
            panel.y_label,
            (
                margin,
                margin + plot_height / 2 + text_width(panel.y_label, 18.0) / 2,
            ),
            18.0,
            true,
        )
        .map_err(|e| fail(&e))?;
        for line in &panel.lines {
            let style = line.shape();
            let points = line.points.iter().copied();
            match line.style {
                LineStyle::Dots => chart.draw_series(points.map(|p| Circle::new(p, 1, style))),
                LineStyle::Dashed => chart.draw_series(DashedLineSeries::new(points, 8, 5, style)),
                LineStyle::Dotted => chart.draw_series(DashedLineSeries::new(points, 2, 4, style)),
                LineStyle::LongDashed => {
                    chart.draw_series(DashedLineSeries::new(points, 16, 5, style))
                }
                LineStyle::Solid | LineStyle::Trace => {
                    chart.draw_series(LineSeries::new(points, style))
                }
            }
            .map_err(|e| fail(&e))?;
        }
        if let Some(legend_area) = legend_area.filter(|_| panel.legend) {
            draw_legend(&legend_area, &panel.lines).map_err(|e| fail(&e))?;
        }
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
