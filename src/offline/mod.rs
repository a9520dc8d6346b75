//! `tether sim`: the seed's offline experiments (§5.2, Figs 8–12) as
//! plain functions, so tests, the CLI and later `analyze` share them.

mod figures;

pub use figures::{
    FigureSpec, default_integrator, most_persistent_t0, persistence_over_a_beat, seed_figure,
};

use std::io::Write;
use std::path::Path;

use crate::model::{
    BodyState, Dynamics, Envelope, Equilibrium, EquilibriumError, FlightModel, LinearModel,
    LocustModel, ModelFileError, flow_angle_and_speed, forward_flight,
};
use crate::ode::{AdaptiveOptions, OdeError, OdeSystem, Output, StopReason, Trajectory, integrate};

/// One offline run: a model, an initial state relative to forward-flight
/// equilibrium, a start time (wing-beat phase) and a stop envelope.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub label: String,
    pub model: LocustModel,
    pub dynamics: Dynamics,
    /// Added to `(u_e, w_e, 0, theta_e)`.
    pub perturbation: BodyState,
    /// Model time at release; sets the wing-beat phase `ω t0`.
    pub t0: f64,
    pub duration: f64,
    pub envelope: Option<Envelope>,
    pub integrator: AdaptiveOptions,
    pub output: Output,
}

#[derive(Clone, Debug)]
pub struct SimulationRun {
    pub label: String,
    pub t0: f64,
    pub equilibrium: Equilibrium,
    pub trajectory: Trajectory<4>,
    /// Time after release at which the state left the envelope.
    pub exit_after: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Model(#[from] ModelFileError),
    #[error(transparent)]
    Equilibrium(#[from] EquilibriumError),
    #[error(
        "there is no seed figure {0} to simulate; the simulation figures are 8, 9, 10, 11 and 12"
    )]
    UnknownFigure(u32),
    #[error("{label}: {cause}")]
    Integration { label: String, cause: OdeError },
    #[error("{label}: the initial state is already outside the envelope")]
    StartsOutside { label: String },
    #[error("cannot write {path}: {cause}")]
    Write { path: String, cause: std::io::Error },
}

/// NLTP, NLTI or LTI behind one [`OdeSystem`]. Built once per run, so
/// the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
pub enum FlightSystem {
    Nonlinear(FlightModel),
    Linear(LinearModel),
}

impl FlightSystem {
    pub fn new(model: &LocustModel, dynamics: Dynamics) -> Result<Self, EquilibriumError> {
        Ok(match dynamics {
            Dynamics::Nltp => Self::Nonlinear(FlightModel::nltp(model)),
            Dynamics::Nlti => Self::Nonlinear(FlightModel::nlti(model)),
            Dynamics::Lti => {
                let equilibrium = forward_flight(model)?.state();
                Self::Linear(LinearModel::about(&FlightModel::nlti(model), equilibrium))
            }
        })
    }
}

impl OdeSystem<4> for FlightSystem {
    #[inline]
    fn derivative(&self, t: f64, y: &BodyState, dydt: &mut BodyState) {
        match self {
            Self::Nonlinear(m) => m.derivative(t, y, dydt),
            Self::Linear(m) => m.derivative(t, y, dydt),
        }
    }
}

pub fn simulate(scenario: &Scenario) -> Result<SimulationRun, SimError> {
    let equilibrium = forward_flight(&scenario.model)?;
    let system = FlightSystem::new(&scenario.model, scenario.dynamics)?;
    let mut y0 = equilibrium.state();
    for (y, d) in y0.iter_mut().zip(scenario.perturbation) {
        *y += d;
    }
    let envelope = scenario.envelope;
    let margin = move |_t: f64, y: &BodyState| envelope.map_or(1.0, |e| e.margin(y));
    if margin(scenario.t0, &y0) <= 0.0 {
        return Err(SimError::StartsOutside {
            label: scenario.label.clone(),
        });
    }
    let trajectory = integrate(
        &system,
        scenario.t0,
        y0,
        scenario.t0 + scenario.duration,
        &scenario.integrator,
        scenario.output,
        envelope
            .is_some()
            .then_some(&margin as &dyn Fn(f64, &BodyState) -> f64),
    )
    .map_err(|cause| SimError::Integration {
        label: scenario.label.clone(),
        cause,
    })?;
    let exit_after =
        (trajectory.stop == StopReason::Event).then(|| trajectory.final_time() - scenario.t0);
    Ok(SimulationRun {
        label: scenario.label.clone(),
        t0: scenario.t0,
        equilibrium,
        trajectory,
        exit_after,
    })
}

/// Persistence against release phase: for `points` values of t0 spread
/// over one wing beat, how long the run stays inside the envelope (the
/// seed's search for the most persistent t0, Fig. 12). The runs are
/// independent, so they share out over all cores.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SweepPoint {
    pub t0: f64,
    pub time_inside: f64,
    pub left_envelope: bool,
}

pub fn sweep_t0(base: &Scenario, points: usize) -> Result<Vec<SweepPoint>, SimError> {
    use rayon::prelude::*;
    let period = base.model.wingbeat_period();
    (0..points)
        .into_par_iter()
        .map(|i| {
            let mut scenario = base.clone();
            scenario.t0 = base.t0 + period * i as f64 / points as f64;
            scenario.output = Output::EndOnly;
            let run = simulate(&scenario)?;
            Ok(SweepPoint {
                t0: scenario.t0,
                time_inside: run.exit_after.unwrap_or(scenario.duration),
                left_envelope: run.exit_after.is_some(),
            })
        })
        .collect()
}

/// The sweep point that stays inside longest.
pub fn most_persistent(sweep: &[SweepPoint]) -> Option<SweepPoint> {
    sweep
        .iter()
        .copied()
        .max_by(|a, b| a.time_inside.total_cmp(&b.time_inside))
}

/// Writes a run as CSV in SI units, one row per output time.
pub fn write_csv(path: &Path, run: &SimulationRun) -> Result<(), SimError> {
    let write_error = |cause| SimError::Write {
        path: path.display().to_string(),
        cause,
    };
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(write_error)?);
    let mut body = || -> std::io::Result<()> {
        writeln!(
            out,
            "t_s,time_since_release_s,u_m_per_s,w_m_per_s,q_rad_per_s,theta_rad,alpha_rad,U_m_per_s"
        )?;
        for (t, y) in run.trajectory.times.iter().zip(&run.trajectory.states) {
            let (alpha, speed) = flow_angle_and_speed(y);
            writeln!(
                out,
                "{t:.9},{:.9},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e}",
                t - run.t0,
                y[0],
                y[1],
                y[2],
                y[3],
                alpha,
                speed
            )?;
        }
        out.flush()
    };
    body().map_err(write_error)
}
