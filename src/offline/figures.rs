//! The seed's simulation figures (§5.2) as ready-made scenario sets.

use super::{Scenario, SimError, SweepPoint, most_persistent, sweep_t0};
use crate::model::{Dynamics, Envelope, LocustModel, load_builtin};
use crate::ode::{AdaptiveOptions, Method, Output};

pub struct FigureSpec {
    pub number: u32,
    pub title: String,
    pub scenarios: Vec<Scenario>,
    /// What differs from the seed's own figure, if anything.
    pub note: Option<String>,
}

/// Tight enough that the answer no longer changes with tolerance (the
/// models diverge at ~10/s, so ode45's 1e-4 is not).
pub fn default_integrator() -> AdaptiveOptions {
    AdaptiveOptions::new(Method::Dopri5, 1e-10, 1e-12)
}

/// Output step for figures: 250 points per 20 Hz wing beat.
pub const FIGURE_OUTPUT_STEP: f64 = 2e-4;
const MAX_DURATION: f64 = 5.0;
/// Resolution of the t0 search that replaces the seed's t0 = −0.003 s,
/// which was tuned to the authors' own wing-beat frequency.
const T0_SWEEP_POINTS: usize = 100;

fn scenario(
    model: &LocustModel,
    dynamics: Dynamics,
    perturbation: [f64; 4],
    t0: f64,
    envelope: Envelope,
    label: String,
) -> Scenario {
    Scenario {
        label,
        model: model.clone(),
        dynamics,
        perturbation,
        t0,
        duration: MAX_DURATION,
        envelope: Some(envelope),
        integrator: default_integrator(),
        output: Output::Every(FIGURE_OUTPUT_STEP),
    }
}

fn seed_locusts() -> Result<Vec<LocustModel>, SimError> {
    ["R", "G", "B"]
        .iter()
        .map(|n| Ok(load_builtin(n)?))
        .collect()
}

/// `model`'s NLTP flight from trim in the free-flight envelope, released
/// at `points` phases across one wing beat.
fn release_sweep(model: &LocustModel, points: usize) -> Result<Vec<SweepPoint>, SimError> {
    let base = scenario(
        model,
        Dynamics::Nltp,
        [0.0; 4],
        0.0,
        Envelope::free_flight(),
        "sweep".into(),
    );
    sweep_t0(&base, points)
}

/// How long `model`'s NLTP flight from trim stays in the free-flight
/// envelope, released at `points` phases across one wing beat: the
/// shortest and longest times inside, and how many of the flights left.
pub fn persistence_over_a_beat(
    model: &LocustModel,
    points: usize,
) -> Result<(f64, f64, usize), SimError> {
    let sweep = release_sweep(model, points)?;
    let inside = || sweep.iter().map(|p| p.time_inside);
    Ok((
        inside().fold(f64::INFINITY, f64::min),
        inside().fold(0.0, f64::max),
        sweep.iter().filter(|p| p.left_envelope).count(),
    ))
}

/// The most persistent release time of locust G's NLTP model within one
/// wing beat, from equilibrium, in the free-flight envelope.
pub fn most_persistent_t0(model: &LocustModel) -> Result<f64, SimError> {
    let sweep = release_sweep(model, T0_SWEEP_POINTS)?;
    Ok(most_persistent(&sweep).map_or(0.0, |p| p.t0))
}

pub fn seed_figure(number: u32) -> Result<FigureSpec, SimError> {
    let locusts = seed_locusts()?;
    let g = &locusts[1];
    let mut scenarios = Vec::new();
    let mut note = None;
    let title;
    match number {
        8 => {
            title = "Fig. 8: NLTI, u0 = u_e ± 0.001 m/s (du), fitted envelope".to_string();
            for m in &locusts {
                for du in [-0.001, 0.001] {
                    scenarios.push(scenario(
                        m,
                        Dynamics::Nlti,
                        [du, 0.0, 0.0, 0.0],
                        0.0,
                        Envelope::fitted(),
                        format!("{} NLTI du={du:+}", m.name),
                    ));
                }
            }
        }
        9 | 10 => {
            let (envelope, which) = if number == 9 {
                (Envelope::fitted(), "fitted")
            } else {
                (Envelope::free_flight(), "free-flight")
            };
            title = format!(
                "Fig. {number}: NLTP from equilibrium, t0 = 0 and pi/omega, {which} envelope"
            );
            for m in &locusts {
                for (t0, tag) in [(0.0, "t0=0"), (0.5 * m.wingbeat_period(), "t0=T/2")] {
                    scenarios.push(scenario(
                        m,
                        Dynamics::Nltp,
                        [0.0; 4],
                        t0,
                        envelope,
                        format!("{} NLTP {tag}", m.name),
                    ));
                }
            }
        }
        11 => {
            let t0 = most_persistent_t0(g)?;
            title = "Fig. 11: locust G, w0 = w_e + 0.1 m/s, NLTI and NLTP".to_string();
            note = Some(format!(
                "t0 = {t0:.5} s, the most persistent release phase at f = {} Hz (the seed's -0.003 s was tuned to its own f)",
                g.wingbeat_frequency.value
            ));
            for dynamics in [Dynamics::Nlti, Dynamics::Nltp] {
                scenarios.push(scenario(
                    g,
                    dynamics,
                    [0.0, 0.1, 0.0, 0.0],
                    t0,
                    Envelope::free_flight(),
                    format!("G {} w0=w_e+0.1", dynamics.label()),
                ));
            }
        }
        12 => {
            let t0 = most_persistent_t0(g)?;
            title = "Fig. 12: locust G NLTP at the most persistent t0, u0 = u_e and u_e ± 0.01 m/s (du)"
                .to_string();
            note = Some(format!(
                "t0 = {t0:.5} s, the most persistent release phase at f = {} Hz (the seed's -0.003 s was tuned to its own f)",
                g.wingbeat_frequency.value
            ));
            for du in [0.0, 0.01, -0.01] {
                scenarios.push(scenario(
                    g,
                    Dynamics::Nltp,
                    [du, 0.0, 0.0, 0.0],
                    t0,
                    Envelope::free_flight(),
                    format!("G NLTP du={du:+}"),
                ));
            }
        }
        other => return Err(SimError::UnknownFigure(other)),
    }
    Ok(FigureSpec {
        number,
        title,
        scenarios,
        note,
    })
}
