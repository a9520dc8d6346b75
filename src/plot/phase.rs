//! 3-D phase portraits in the style of the seed's Fig. 13: (u, w, q) drawn
//! in space, theta as the line colour (blue low, red high) with a colour
//! bar. Theta's colour range is the paths' central 96%: the spin a path
//! ends in would otherwise set it, and leave the rest one colour.

use std::path::Path;

use std::f64::consts::{PI, TAU};

use plotters::prelude::*;

use plotters::coord::CoordTranslate;

use super::text::{draw_centred, draw_text, draw_title};
use super::{FONT, PlotError, register_font};
use crate::model::BodyState;

/// A path through state space.
pub struct PhaseCurve<'a> {
    pub states: &'a [BodyState],
    /// Drawn thicker, for periodic orbits.
    pub emphasis: bool,
}

/// A marked point: open if unstable, filled if stable (as Fig. 13).
pub struct PhaseMarker {
    pub label: String,
    pub state: BodyState,
    pub stable: bool,
}

/// Blue → red along `s` in [0, 1].
fn theta_colour(s: f64) -> RGBColor {
    let s = s.clamp(0.0, 1.0);
    RGBColor(
        (30.0 + 205.0 * s) as u8,
        (40.0 + 60.0 * (1.0 - (2.0 * s - 1.0).abs())) as u8,
        (235.0 - 205.0 * s) as u8,
    )
}

/// Where theta's colours wrap, rad: mid-way across the widest arc between
/// the markers' attitudes, so that a path spinning to a fixed point a
/// turn away arrives in the fixed point's colour, and no fixed point sits
/// at the wrap.
fn colour_cut(markers: &[PhaseMarker]) -> f64 {
    let mut at: Vec<f64> = markers
        .iter()
        .map(|m| m.state[3])
        .filter(|t| t.is_finite())
        .map(|t| t.rem_euclid(TAU))
        .collect();
    at.sort_by(f64::total_cmp);
    let Some(&first) = at.first() else {
        return PI;
    };
    let mut widest = (first + TAU - at[at.len() - 1], at[at.len() - 1]);
    for pair in at.windows(2) {
        if pair[1] - pair[0] > widest.0 {
            widest = (pair[1] - pair[0], pair[0]);
        }
    }
    widest.1 + widest.0 / 2.0
}

/// An attitude within the turn that ends at `cut`, [cut − 2π, cut).
fn attitude(theta: f64, cut: f64) -> f64 {
    cut - TAU + (theta - cut).rem_euclid(TAU)
}

/// Theta's colour range, rad, over attitudes within the turn ending at
/// `cut`: the central 96% of the paths' samples (and
/// every marker), so a path's final spin does not stretch it.
fn theta_range(curves: &[PhaseCurve<'_>], markers: &[PhaseMarker], cut: f64) -> (f64, f64) {
    let mut thetas: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.states.iter().map(|s| attitude(s[3], cut)))
        .filter(|t| t.is_finite())
        .collect();
    thetas.sort_by(f64::total_cmp);
    let quantile = |p: f64| -> Option<f64> {
        let last = thetas.len().checked_sub(1)?;
        thetas.get((p * last as f64).round() as usize).copied()
    };
    let (mut lo, mut hi) = (
        quantile(0.02).unwrap_or(f64::INFINITY),
        quantile(0.98).unwrap_or(f64::NEG_INFINITY),
    );
    for m in markers.iter().filter(|m| m.state[3].is_finite()) {
        lo = lo.min(attitude(m.state[3], cut));
        hi = hi.max(attitude(m.state[3], cut));
    }
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-6 {
        (lo - 0.05, hi + 0.05)
    } else {
        (lo, hi)
    }
}

/// A vertical bar of theta's colours with its values in degrees; beyond
/// its ends the colours stay at the ends'.
fn draw_colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    theta: (f64, f64),
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (top, bottom, left, width) = (90, 760, 20, 24);
    let steps = 200;
    for k in 0..steps {
        let s = k as f64 / (steps - 1) as f64;
        let y0 = bottom - ((bottom - top) as f64 * (k + 1) as f64 / steps as f64) as i32;
        let y1 = bottom - ((bottom - top) as f64 * k as f64 / steps as f64) as i32;
        area.draw(&Rectangle::new(
            [(left, y0), (left + width, y1)],
            theta_colour(s).filled(),
        ))?;
    }
    area.draw(&Rectangle::new(
        [(left, top), (left + width, bottom)],
        BLACK.stroke_width(1),
    ))?;
    for k in 0..=4 {
        let s = k as f64 / 4.0;
        let y = bottom - ((bottom - top) as f64 * s) as i32;
        area.draw(&PathElement::new(
            vec![(left + width, y), (left + width + 5, y)],
            BLACK.stroke_width(1),
        ))?;
        let value = (theta.0 + s * (theta.1 - theta.0)).to_degrees();
        draw_text(
            area,
            &format!("{value:.1}"),
            (left + width + 8, y - 7),
            14.0,
            false,
        )?;
    }
    // Clear of the top tick's value, which sits at `top - 7`.
    draw_text(area, "theta (deg)", (left - 14, top - 66), 16.0, false)?;
    draw_text(area, "2-98% of", (left - 10, top - 46), 13.0, false)?;
    draw_text(area, "samples", (left - 8, top - 32), 13.0, false)?;
    Ok(())
}

pub fn phase_portrait(
    path: &Path,
    title: &str,
    curves: &[PhaseCurve<'_>],
    markers: &[PhaseMarker],
) -> Result<(), PlotError> {
    register_font();
    let fail = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let all = || {
        curves
            .iter()
            .flat_map(|c| c.states.iter())
            .chain(markers.iter().map(|m| &m.state))
            .filter(|s| s.iter().all(|v| v.is_finite()))
    };
    let range = |i: usize| {
        let (lo, hi) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
            (lo.min(s[i]), hi.max(s[i]))
        });
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-9 {
            (lo - 0.5, hi + 0.5)
        } else {
            (lo - 0.03 * (hi - lo), hi + 0.03 * (hi - lo))
        }
    };
    let (u, w, q) = (range(0), range(1), range(2));
    let cut = colour_cut(markers);
    let theta = theta_range(curves, markers, cut);
    let root = BitMapBackend::new(path, (1100, 950)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (header, body) = root.split_vertically(70);
    draw_title(&header, title, (550, 10, 1100), (22.0, 38)).map_err(|e| fail(&e))?;
    draw_centred(
        &header,
        "body-axis states: u and w velocities, q pitch rate; line colour: theta, a turn away drawn alike (bar, right)",
        (550, 42),
        15.0,
    )
    .map_err(|e| fail(&e))?;
    let (body, bar) = body.split_horizontally(960);
    draw_colour_bar(&bar, theta).map_err(|e| fail(&e))?;
    // plotters' 3-D y axis is vertical: put q there, as Fig. 13 does.
    let mut chart = ChartBuilder::on(&body)
        .margin(40)
        .build_cartesian_3d(u.0..u.1, q.0..q.1, w.0..w.1)
        .map_err(|e| fail(&e))?;
    chart.with_projection(|mut p| {
        p.yaw = 0.6;
        p.pitch = 0.35;
        p.scale = 0.8;
        p.into_matrix()
    });
    chart
        .configure_axes()
        .label_style((FONT, 13))
        .max_light_lines(3)
        .draw()
        .map_err(|e| fail(&e))?;
    // Axis titles beside the middle of an outer edge of each axis, placed
    // in pixels where the projection puts that point.
    let mid = |r: (f64, f64)| 0.5 * (r.0 + r.1);
    let whole = chart.plotting_area().strip_coord_spec();
    for (text, at, offset) in [
        ("u (m/s)", (mid(u), q.0, w.1), (-30, 30)),
        // Above the vertical axis: beside it, the tick labels are.
        ("q (rad/s)", (u.0, q.1, w.1), (-40, -34)),
        ("w (m/s)", (u.1, q.0, mid(w)), (30, 20)),
    ] {
        let (x, y) = chart.as_coord_spec().translate(&at);
        let (left, top) = chart.plotting_area().get_base_pixel();
        draw_text(
            &whole,
            text,
            (x - left + offset.0, y - top + offset.1),
            18.0,
            false,
        )
        .map_err(|e| fail(&e))?;
    }
    let shade = |t: f64| theta_colour((attitude(t, cut) - theta.0) / (theta.1 - theta.0));
    for curve in curves {
        let width = if curve.emphasis { 4 } else { 1 };
        let segments = curve
            .states
            .windows(2)
            .filter(|p| p.iter().all(|s| s.iter().all(|v| v.is_finite())));
        chart
            .draw_series(segments.map(|p| {
                // The mean of the two ends, across the wrap the short way.
                let colour = shade(p[0][3] + 0.5 * attitude(p[1][3] - p[0][3], PI));
                PathElement::new(
                    vec![(p[0][0], p[0][2], p[0][1]), (p[1][0], p[1][2], p[1][1])],
                    ShapeStyle {
                        color: colour.to_rgba(),
                        filled: false,
                        stroke_width: width,
                    },
                )
            }))
            .map_err(|e| fail(&e))?;
    }
    for m in markers {
        let at = (m.state[0], m.state[2], m.state[1]);
        let style = ShapeStyle {
            color: BLACK.to_rgba(),
            filled: m.stable,
            stroke_width: 2,
        };
        // The label sits beside the marker, in pixels, not on it, on a
        // white box so that the paths crossing it do not hide it.
        let width = super::text::text_width(&m.label, 18.0);
        let marker = EmptyElement::at(at)
            + Rectangle::new([(7, -25), (13 + width, -3)], WHITE.filled())
            + Circle::new((0, 0), 7, style)
            + Text::new(m.label.clone(), (10, -22), (FONT, 18).into_font());
        chart
            .draw_series(std::iter::once(marker))
            .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn marker(theta_deg: f64) -> PhaseMarker {
        PhaseMarker {
            label: String::new(),
            state: [0.0, 0.0, 0.0, theta_deg.to_radians()],
            stable: false,
        }
    }

    /// Locust G's fixed points (F1 at 4.6°, F2 at 163.0°): the colours wrap
    /// mid-way across the wider arc between them, 263.8°, and a path that
    /// arrives at F2 a turn below it (−197°) is drawn in F2's colour.
    #[test]
    fn a_path_a_turn_from_a_fixed_point_gets_its_colour() {
        let markers = [marker(4.6), marker(163.0)];
        let cut = colour_cut(&markers);
        assert!(
            (cut.to_degrees() - 263.8).abs() < 1e-9,
            "{}",
            cut.to_degrees()
        );
        let f2 = attitude(163f64.to_radians(), cut);
        let arriving = attitude((-197f64).to_radians(), cut);
        assert!((f2 - arriving).abs() < 1e-12);
        assert!((attitude(4.6f64.to_radians(), cut) - 4.6f64.to_radians()).abs() < 1e-12);
        // Every attitude lands in the turn ending at the cut.
        for k in -20..20 {
            let a = attitude(f64::from(k) * 0.9, cut);
            assert!(a >= cut - TAU && a < cut, "{a}");
        }
        // No markers: the usual (−180°, 180°) turn.
        assert_eq!(colour_cut(&[]), PI);
    }
}
