//! The analysis figures: Fig. 13 analogues (NLTI trajectories about both
//! fixed points; NLTP trajectories with the orbits found) and the
//! continuation plot of |multiplier| against the parameter.

use std::path::{Path, PathBuf};

use super::{ControlledFlight, LocustAnalysis};
use crate::model::{BodyState, FlightModel, LocustModel};
use crate::ode::{AdaptiveOptions, Method, OdeSystem, Output, integrate};
use crate::plot::{
    Line, LineColour, LineStyle, Panel, PhaseCurve, PhaseMarker, PlotError, panels, phase_portrait,
};

#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// Paths end where they leave a box around both fixed points (the models
/// run off to an unbounded spin, §5.3), or after `duration`.
fn trajectory<S: OdeSystem<4>>(
    system: &S,
    t0: f64,
    x0: BodyState,
    duration: f64,
    inside: &dyn Fn(f64, &BodyState) -> f64,
) -> Vec<BodyState> {
    let options = AdaptiveOptions::new(Method::Dopri5, 1e-9, 1e-11);
    integrate(
        system,
        t0,
        x0,
        t0 + duration,
        &options,
        Output::Every(2e-4),
        Some(inside),
    )
    .map(|t| t.states)
    .unwrap_or_default()
}

/// The box: the span of both fixed points (and the orbits) again on each
/// side in u and w, |q| up to `q_max`, theta within 2 turns.
fn region(a: &LocustAnalysis) -> impl Fn(f64, &BodyState) -> f64 + use<> {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut q_max = 20.0f64;
    let mut theta_mid = 0.0;
    for f in &a.fixed_points {
        for i in 0..2 {
            lo[i] = lo[i].min(f.state[i]);
            hi[i] = hi[i].max(f.state[i]);
        }
        theta_mid += f.state[3] / a.fixed_points.len() as f64;
    }
    for o in a.orbits.iter().filter_map(|o| o.range.as_ref()) {
        q_max = q_max.max(2.0 * o.min[2].abs()).max(2.0 * o.max[2].abs());
    }
    let span = [(hi[0] - lo[0]).max(1.0), (hi[1] - lo[1]).max(1.0)];
    move |_t, s: &BodyState| {
        let mut m = f64::INFINITY;
        for i in 0..2 {
            m = m
                .min((s[i] - (lo[i] - span[i])) / span[i])
                .min(((hi[i] + span[i]) - s[i]) / span[i]);
        }
        m.min((q_max - s[2].abs()) / q_max)
            .min((4.0 * std::f64::consts::PI - (s[3] - theta_mid).abs()) / 12.0)
    }
}

/// Writes the figures of one locust's analysis into `dir`; returns their
/// paths.
pub fn write_figures(
    model: &LocustModel,
    analysis: &LocustAnalysis,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>, FigureError> {
    let mut written = Vec::new();
    let inside = region(analysis);
    let markers: Vec<PhaseMarker> = analysis
        .fixed_points
        .iter()
        .map(|f| PhaseMarker {
            label: f.label.clone(),
            state: f.state,
            stable: f.class.stable,
        })
        .collect();

    // NLTI: small disturbances in u, w and q about each fixed point.
    let nlti = FlightModel::nlti(model);
    let mut nlti_paths = Vec::new();
    for f in &analysis.fixed_points {
        for d in [
            [1e-3, 0.0, 0.0, 0.0],
            [-1e-3, 0.0, 0.0, 0.0],
            [0.0, 0.05, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, -1.0, 0.0],
        ] {
            let x0 = std::array::from_fn(|i| f.state[i] + d[i]);
            nlti_paths.push(trajectory(&nlti, 0.0, x0, 8.0, &inside));
        }
    }
    let curves: Vec<PhaseCurve<'_>> = nlti_paths
        .iter()
        .map(|s| PhaseCurve {
            states: s,
            emphasis: false,
        })
        .collect();
    let path = dir.join(format!("{stem}-nlti-phase.png"));
    phase_portrait(
        &path,
        &format!(
            "locust {}: NLTI paths about both fixed points (open: unstable, filled: stable)",
            model.name
        ),
        &curves,
        &markers,
    )?;
    written.push(path);

    // NLTP: released at each fixed point, at the most persistent t0 where
    // a sweep found one, with the T-periodic orbits drawn thick.
    let nltp = ControlledFlight::new(FlightModel::nltp(model));
    let t0 = analysis
        .sweep
        .as_ref()
        .and_then(|s| s.rows.iter().find(|r| r.du == 0.0))
        .and_then(|r| r.most_persistent_t0)
        .unwrap_or(0.0);
    let nltp_paths: Vec<Vec<BodyState>> = analysis
        .fixed_points
        .iter()
        .map(|f| trajectory(&nltp, t0, f.state, 5.0, &inside))
        .collect();
    let mut curves: Vec<PhaseCurve<'_>> = nltp_paths
        .iter()
        .map(|s| PhaseCurve {
            states: s,
            emphasis: false,
        })
        .collect();
    for o in analysis.orbits.iter().filter(|o| o.found) {
        curves.push(PhaseCurve {
            states: &o.samples,
            emphasis: true,
        });
    }
    let path = dir.join(format!("{stem}-nltp-phase.png"));
    phase_portrait(
        &path,
        &format!(
            "locust {}: NLTP paths from F1 and F2 at t0 = {t0:.4} s; T-periodic orbits thick",
            model.name
        ),
        &curves,
        &markers,
    )?;
    written.push(path);

    if let Some(c) = &analysis.continuation {
        let points = &c.result.points;
        // Plot the parameter in a unit whose numbers the axis can print.
        let largest = c.from.abs().max(c.to.abs());
        let exponent = if largest > 0.0 {
            (largest.log10().floor() as i32).div_euclid(3) * 3
        } else {
            0
        };
        let scale = 10f64.powi(-exponent);
        let axis = if exponent == 0 {
            c.label.clone()
        } else {
            format!("{} x 1e{exponent}", c.label)
        };
        let count = points.iter().map(|p| p.moduli.len()).max().unwrap_or(0);
        let series: Vec<Vec<(f64, f64)>> = (0..count)
            .map(|k| {
                points
                    .iter()
                    .filter_map(|p| p.moduli.get(k).map(|m| (p.parameter * scale, *m)))
                    .collect()
            })
            .collect();
        let unit: Vec<(f64, f64)> = [c.from, c.to].iter().map(|&p| (p * scale, 1.0)).collect();
        // Moduli a line's width apart everywhere (a complex pair's, or two
        // near zero): one line, labelled for both, since the second would
        // lie hidden under the first. A width is a 300th of the range.
        let top = series.iter().flatten().map(|p| p.1).fold(1.0f64, f64::max);
        let same = |a: &[(f64, f64)], b: &[(f64, f64)]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(p, q)| (p.1 - q.1).abs() <= top / 300.0)
        };
        let mut drawn: Vec<(usize, String)> = Vec::new();
        for k in 0..count {
            match drawn.last_mut() {
                Some((first, label)) if same(&series[*first], &series[k]) => {
                    *label = format!("{label}, |mu_{}| (one line)", k + 1);
                }
                _ => drawn.push((k, format!("|mu_{}|", k + 1))),
            }
        }
        let mut lines: Vec<Line<'_>> = drawn
            .iter()
            .enumerate()
            .map(|(colour, (k, label))| Line {
                label,
                points: &series[*k],
                colour: LineColour::Group(colour),
                style: LineStyle::Solid,
            })
            .collect();
        lines.push(Line {
            label: "unit circle",
            points: &unit,
            colour: LineColour::Reference,
            style: LineStyle::Dashed,
        });
        let path = dir.join(format!("{stem}-continuation.png"));
        panels(
            &path,
            &format!(
                "locust {}: Floquet multipliers of the orbit near {} against {}",
                model.name, c.started_near, c.label
            ),
            axis.as_str(),
            &[Panel {
                y_label: "|multiplier|",
                lines,
                legend: true,
                y_range: None,
            }],
        )?;
        written.push(path);
    }
    Ok(written)
}
