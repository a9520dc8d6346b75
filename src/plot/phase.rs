//! 3-D phase portraits in the style of the seed's Fig. 13: (u, w, q) drawn
//! in space, theta as the line colour (blue low, red high).

use std::path::Path;

use plotters::prelude::*;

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
    let (u, w, q, theta) = (range(0), range(1), range(2), range(3));
    let root = BitMapBackend::new(path, (1100, 950)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let caption = format!(
        "{title}\nx: u (m/s) {:.2}..{:.2}, y: q (rad/s) {:.1}..{:.1}, z: w (m/s) {:.2}..{:.2}; colour: theta {:.1} deg (blue) to {:.1} deg (red)",
        u.0,
        u.1,
        q.0,
        q.1,
        w.0,
        w.1,
        theta.0.to_degrees(),
        theta.1.to_degrees()
    );
    let mut lines = caption.lines();
    let root = root
        .titled(lines.next().unwrap_or(""), (FONT, 22))
        .map_err(|e| fail(&e))?;
    let (header, body) = root.split_vertically(30);
    header
        .draw_text(
            lines.next().unwrap_or(""),
            &(FONT, 15).into_text_style(&header),
            (20, 5),
        )
        .map_err(|e| fail(&e))?;
    // plotters' 3-D y axis is vertical: put q there, as Fig. 13 does.
    let mut chart = ChartBuilder::on(&body)
        .margin(30)
        .build_cartesian_3d(u.0..u.1, q.0..q.1, w.0..w.1)
        .map_err(|e| fail(&e))?;
    chart.with_projection(|mut p| {
        p.yaw = 0.6;
        p.pitch = 0.35;
        p.scale = 0.85;
        p.into_matrix()
    });
    chart
        .configure_axes()
        .label_style((FONT, 13))
        .max_light_lines(3)
        .draw()
        .map_err(|e| fail(&e))?;
    let shade = |t: f64| theta_colour((t - theta.0) / (theta.1 - theta.0));
    for curve in curves {
        let width = if curve.emphasis { 4 } else { 1 };
        let segments = curve
            .states
            .windows(2)
            .filter(|p| p.iter().all(|s| s.iter().all(|v| v.is_finite())));
        chart
            .draw_series(segments.map(|p| {
                let colour = shade(0.5 * (p[0][3] + p[1][3]));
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
        // The label sits beside the marker, in pixels, not on it.
        let marker = EmptyElement::at(at)
            + Circle::new((0, 0), 7, style)
            + Text::new(m.label.clone(), (10, -22), (FONT, 18).into_font());
        chart
            .draw_series(std::iter::once(marker))
            .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
