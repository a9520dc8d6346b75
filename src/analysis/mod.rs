//! `tether analyze`: equilibria (§4.8), LTI modes, NLTI fixed points
//! (§5.3), and the NLTP's T-periodic orbits with their Floquet
//! multipliers (§5.3, §6.4), continued in a parameter.
//!
//! Why orbits and multipliers. The NLTP equations (5.1)–(5.4) are forced
//! at the wing-beat period T, so, as §5.3 says, they "contain no fixed
//! points of equilibrium": a state that is stationary at one phase of the
//! beat is pushed off it at the next. What replaces the fixed point is
//! the T-periodic solution, the seed's "closed curve trajectory", and the
//! steady state its §6.4 argues flapping flight must tend to. Its
//! stability is read from the stroboscopic map, which samples the flow
//! once per beat: the orbit is a fixed point of that map, and the
//! eigenvalues of the map's Jacobian (the monodromy matrix) are the
//! Floquet multipliers. A disturbance is multiplied by them each wing
//! beat, so the orbit is asymptotically orbitally stable when all lie
//! inside the unit circle, and each one outside adds a dimension to its
//! unstable manifold. Unlike an autonomous limit cycle there is no
//! neutral multiplier at 1: the forcing fixes the phase. As the forcing
//! amplitude tends to zero the multipliers tend to `exp(λ T)` of the NLTI
//! fixed point, the seed's "stable orbit will tend to degenerate to a
//! stable focus".

mod continuation;
mod figures;
mod floquet;
mod linear;
mod report;

pub use continuation::{BranchEnd, Continuation, ContinuationPoint, Crossing, continue_orbit};
pub use figures::{FigureError, write_figures};
pub use floquet::{
    FloquetSpectrum, PeriodicOrbit, PeriodicSystem, ShootingError, ShootingOptions, Variational,
    default_integrator, eigenvalues, eigenvector, find_periodic_orbit, flow, flow_with_monodromy,
};
pub use linear::{C64, FixedPointClass, FixedPointKind, Mode, classify_fixed_point, modes};
pub use report::print_report;

use rayon::prelude::*;
use serde::Serialize;

use crate::model::{
    BodyState, Dynamics, Envelope, EquilibriumError, FlightModel, LinearModel, LocustModel,
    equilibria, flow_angle_and_speed,
};
use crate::ode::{OdeSystem, Output, integrate};
use crate::offline::{Scenario, SimError, most_persistent, sweep_t0};

/// A locust model with an optional speed feedback `X += −k (u − u_ref)`:
/// the "moderate feedback to counteract the steady divergence in u" of
/// §6.4, as a force the insect adds along its body axis.
#[derive(Clone, Debug)]
pub struct ControlledFlight {
    pub flight: FlightModel,
    /// `k`, N per m/s.
    pub speed_gain: f64,
    pub speed_ref: f64,
}

impl ControlledFlight {
    pub fn new(flight: FlightModel) -> Self {
        Self {
            flight,
            speed_gain: 0.0,
            speed_ref: 0.0,
        }
    }
}

impl OdeSystem<4> for ControlledFlight {
    #[inline]
    fn derivative(&self, t: f64, y: &BodyState, dydt: &mut BodyState) {
        self.flight.derivative(t, y, dydt);
        dydt[0] -= self.speed_gain * (y[0] - self.speed_ref) / self.flight.body.mass;
    }
}

impl PeriodicSystem<4> for ControlledFlight {
    fn period(&self) -> f64 {
        2.0 * std::f64::consts::PI / self.flight.forces.omega()
    }
    fn jacobian(&self, t: f64, x: &BodyState) -> [[f64; 4]; 4] {
        let mut j = self.flight.jacobian(t, x);
        j[0][0] -= self.speed_gain / self.flight.body.mass;
        j
    }
}

/// What a continuation varies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Parameter {
    /// Pitch-rate damping M_q, N m per rad/s (§6.1).
    MQ,
    /// X_q, N per rad/s.
    XQ,
    /// Z_q, N per rad/s.
    ZQ,
    /// The speed-feedback gain k of [`ControlledFlight`], N per m/s.
    SpeedGain,
}

impl Parameter {
    pub fn label(self) -> &'static str {
        match self {
            Self::MQ => "M_q (N m s/rad)",
            Self::XQ => "X_q (N s/rad)",
            Self::ZQ => "Z_q (N s/rad)",
            Self::SpeedGain => "k_u (N s/m)",
        }
    }

    /// The NLTP system of `model` with this parameter set to `value`, the
    /// speed feedback (if any) about the forward-flight `u_e`.
    pub fn system(self, model: &LocustModel, u_e: f64, value: f64) -> ControlledFlight {
        let mut m = model.clone();
        let mut gain = 0.0;
        match self {
            Self::MQ => m.extra.m_q = value,
            Self::XQ => m.extra.x_q = value,
            Self::ZQ => m.extra.z_q = value,
            Self::SpeedGain => gain = value,
        }
        ControlledFlight {
            flight: FlightModel::nltp(&m),
            speed_gain: gain,
            speed_ref: u_e,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ContinuationSpec {
    pub parameter: Parameter,
    pub from: f64,
    pub to: f64,
    pub steps: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SweepSpec {
    /// Release times over one wing beat.
    pub t0_points: usize,
    /// Perturbations of u from equilibrium, m/s.
    pub du: Vec<f64>,
    pub duration: f64,
}

#[derive(Clone, Debug)]
pub struct AnalysisOptions {
    pub shooting: ShootingOptions,
    pub continuation: Option<ContinuationSpec>,
    pub sweep: Option<SweepSpec>,
    /// States kept per orbit for ranges and figures.
    pub orbit_samples: usize,
}

impl Default for AnalysisOptions {
    fn default() -> Self {
        Self {
            shooting: ShootingOptions::default(),
            continuation: None,
            sweep: None,
            orbit_samples: 400,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AnalysisError {
    #[error(transparent)]
    Equilibrium(#[from] EquilibriumError),
    #[error(transparent)]
    Sweep(#[from] SimError),
    #[error("{what}: {cause}")]
    Integration {
        what: String,
        cause: crate::ode::OdeError,
    },
    #[error("{0}")]
    Invalid(String),
}

#[derive(Clone, Debug, Serialize)]
pub struct ModelSummary {
    pub name: String,
    pub source: Option<String>,
    pub mass_kg: f64,
    pub pitch_inertia_kg_m2: f64,
    pub wingbeat_frequency_hz: f64,
    pub period_s: f64,
    pub x_q: f64,
    pub z_q: f64,
    pub m_q: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EquilibriumReport {
    /// "F1" is forward flight, "F2" the other exact solution.
    pub label: String,
    pub forward_flight: bool,
    pub alpha_deg: f64,
    pub theta_deg: f64,
    pub speed_m_s: f64,
    pub u_m_s: f64,
    pub w_m_s: f64,
    pub state: BodyState,
}

#[derive(Clone, Debug, Serialize)]
pub struct LtiReport {
    /// A of eq (2.5a) at forward flight, over (u, w, q, theta).
    pub a: [[f64; 4]; 4],
    pub modes: Vec<Mode>,
}

#[derive(Clone, Debug, Serialize)]
pub struct FixedPointReport {
    pub label: String,
    pub state: BodyState,
    pub class: FixedPointClass,
}

/// Per-state extremes and mean over one period (SI; alpha in degrees).
#[derive(Clone, Debug, Serialize)]
pub struct OrbitRange {
    pub min: BodyState,
    pub max: BodyState,
    pub mean: BodyState,
    pub alpha_deg: [f64; 2],
    pub speed_m_s: [f64; 2],
}

#[derive(Clone, Debug, Serialize)]
pub struct OrbitReport {
    /// The NLTI fixed point the search started from.
    pub near: String,
    pub t0: f64,
    pub guess: BodyState,
    pub found: bool,
    pub error: Option<String>,
    pub x0: Option<BodyState>,
    pub newton_residuals: Vec<f64>,
    pub newton_steps: Vec<f64>,
    pub range: Option<OrbitRange>,
    /// Max-norm distance of the orbit's mean from each fixed point.
    pub mean_distance_from: Vec<(String, f64)>,
    pub multipliers: Vec<C64>,
    pub moduli: Vec<f64>,
    pub exponents: Vec<C64>,
    pub asymptotically_stable: bool,
    pub unstable_dimension: usize,
    pub classification: String,
    /// One period of the orbit, for figures.
    #[serde(skip)]
    pub samples: Vec<BodyState>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ContinuationReport {
    pub parameter: Parameter,
    pub label: String,
    pub from: f64,
    pub to: f64,
    pub steps: usize,
    pub started_near: String,
    #[serde(flatten)]
    pub result: Continuation,
}

#[derive(Clone, Debug, Serialize)]
pub struct SweepRow {
    pub du: f64,
    pub most_persistent_t0: Option<f64>,
    pub longest_inside_s: f64,
    pub shortest_inside_s: f64,
    /// (t0, time inside, left the envelope) per release time.
    pub points: Vec<(f64, f64, bool)>,
}

#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    pub envelope: String,
    pub duration_s: f64,
    pub rows: Vec<SweepRow>,
}

#[derive(Clone, Debug, Serialize)]
pub struct LocustAnalysis {
    pub model: ModelSummary,
    pub equilibria: Vec<EquilibriumReport>,
    pub lti: LtiReport,
    pub fixed_points: Vec<FixedPointReport>,
    pub orbits: Vec<OrbitReport>,
    pub continuation: Option<ContinuationReport>,
    pub sweep: Option<SweepReport>,
    pub figures: Vec<String>,
}

impl LocustAnalysis {
    pub fn fixed_point(&self, label: &str) -> Option<&FixedPointReport> {
        self.fixed_points.iter().find(|f| f.label == label)
    }
    pub fn orbit_near(&self, label: &str) -> Option<&OrbitReport> {
        self.orbits.iter().find(|o| o.near == label)
    }
}

fn validate(options: &AnalysisOptions) -> Result<(), AnalysisError> {
    let bad = |m: String| Err(AnalysisError::Invalid(m));
    if let Some(c) = &options.continuation {
        if !(c.from.is_finite() && c.to.is_finite()) || c.from == c.to {
            return bad(format!(
                "continuation range must be two different finite values, got {} to {}",
                c.from, c.to
            ));
        }
        if c.steps < 1 {
            return bad("continuation needs at least one step".into());
        }
    }
    if let Some(s) = &options.sweep {
        if s.t0_points == 0 {
            return bad("a t0 sweep needs at least one release time".into());
        }
        if !(s.duration.is_finite() && s.duration > 0.0) {
            return bad(format!(
                "sweep duration must be positive, got {}",
                s.duration
            ));
        }
        if let Some(d) = s.du.iter().find(|d| !d.is_finite()) {
            return bad(format!("sweep perturbation must be finite, got {d}"));
        }
    }
    if options.orbit_samples < 2 {
        return bad("an orbit needs at least two samples".into());
    }
    Ok(())
}

pub fn analyze(
    model: &LocustModel,
    options: &AnalysisOptions,
) -> Result<LocustAnalysis, AnalysisError> {
    validate(options)?;
    let roots = equilibria(model)?;
    let labels = ["F1", "F2"];
    let equilibria_report: Vec<EquilibriumReport> = roots
        .iter()
        .zip(labels)
        .map(|(e, label)| EquilibriumReport {
            label: label.to_string(),
            forward_flight: e.forward_flight,
            alpha_deg: e.alpha.to_degrees(),
            theta_deg: e.theta.to_degrees(),
            speed_m_s: e.speed,
            u_m_s: e.u(),
            w_m_s: e.w(),
            state: e.state(),
        })
        .collect();
    let nlti = FlightModel::nlti(model);
    let forward = roots[0].state();
    let lti = LinearModel::about(&nlti, forward);
    let fixed_points: Vec<FixedPointReport> = roots
        .iter()
        .zip(labels)
        .map(|(e, label)| FixedPointReport {
            label: label.to_string(),
            state: e.state(),
            class: classify_fixed_point(&nlti.jacobian(0.0, &e.state())),
        })
        .collect();
    let system = ControlledFlight::new(FlightModel::nltp(model));
    let orbits: Vec<OrbitReport> = fixed_points
        .par_iter()
        .map(|f| orbit_report(&system, &f.label, 0.0, f.state, &fixed_points, options))
        .collect();
    let continuation = options.continuation.as_ref().map(|spec| {
        let values: Vec<f64> = (0..=spec.steps)
            .map(|i| spec.from + (spec.to - spec.from) * i as f64 / spec.steps as f64)
            .collect();
        let start = orbits
            .first()
            .and_then(|o| o.x0)
            .unwrap_or(fixed_points[0].state);
        let u_e = forward[0];
        let mut result = continue_orbit(
            |p| spec.parameter.system(model, u_e, p),
            0.0,
            start,
            fixed_points[0].state,
            &values,
            &options.shooting,
        );
        // Whether each orbit flies inside the free-flight envelope: a
        // stable orbit only helps the seed's argument if it is lifelike.
        let envelope = Envelope::free_flight();
        let inside = |p: &mut ContinuationPoint| {
            let system = spec.parameter.system(model, u_e, p.parameter);
            let period = system.period();
            p.inside_envelope = integrate(
                &system,
                0.0,
                p.x0,
                period,
                &options.shooting.integrator,
                Output::Every(period / 100.0),
                None,
            )
            .ok()
            .map(|t| t.states.iter().all(|s| envelope.contains(s)));
        };
        result.points.par_iter_mut().for_each(inside);
        for end in &mut result.branch_ends {
            end.partner.par_iter_mut().for_each(inside);
        }
        ContinuationReport {
            parameter: spec.parameter,
            label: spec.parameter.label().to_string(),
            from: spec.from,
            to: spec.to,
            steps: spec.steps,
            started_near: "F1".into(),
            result,
        }
    });
    let sweep = options
        .sweep
        .as_ref()
        .map(|spec| sweep_release(model, spec))
        .transpose()?;
    Ok(LocustAnalysis {
        model: ModelSummary {
            name: model.name.clone(),
            source: model.source.as_ref().map(|p| p.display().to_string()),
            mass_kg: model.mass.value,
            pitch_inertia_kg_m2: model.pitch_inertia.value,
            wingbeat_frequency_hz: model.wingbeat_frequency.value,
            period_s: model.wingbeat_period(),
            x_q: model.extra.x_q,
            z_q: model.extra.z_q,
            m_q: model.extra.m_q,
        },
        equilibria: equilibria_report,
        lti: LtiReport {
            a: lti.a,
            modes: modes(&lti.a, &forward),
        },
        fixed_points,
        orbits,
        continuation,
        sweep,
        figures: Vec::new(),
    })
}

/// Shoots for the orbit from a fixed point and describes it.
fn orbit_report(
    system: &ControlledFlight,
    near: &str,
    t0: f64,
    guess: BodyState,
    fixed_points: &[FixedPointReport],
    options: &AnalysisOptions,
) -> OrbitReport {
    let mut report = OrbitReport {
        near: near.to_string(),
        t0,
        guess,
        found: false,
        error: None,
        x0: None,
        newton_residuals: Vec::new(),
        newton_steps: Vec::new(),
        range: None,
        mean_distance_from: Vec::new(),
        multipliers: Vec::new(),
        moduli: Vec::new(),
        exponents: Vec::new(),
        asymptotically_stable: false,
        unstable_dimension: 0,
        classification: "no orbit found".into(),
        samples: Vec::new(),
    };
    let orbit = match find_periodic_orbit::<4, 20, _>(system, t0, guess, &options.shooting) {
        Ok(orbit) => orbit,
        Err(e) => {
            report.error = Some(e.to_string());
            return report;
        }
    };
    let spectrum = FloquetSpectrum::from_multipliers(orbit.multipliers(), orbit.period);
    let samples = match integrate(
        system,
        t0,
        orbit.x0,
        t0 + orbit.period,
        &options.shooting.integrator,
        Output::Every(orbit.period / options.orbit_samples as f64),
        None,
    ) {
        Ok(traj) => traj.states,
        Err(e) => {
            report.error = Some(format!("sampling the orbit: {e}"));
            return report;
        }
    };
    let range = orbit_range(&samples);
    report.mean_distance_from = fixed_points
        .iter()
        .map(|f| {
            let d = (0..4).fold(0.0f64, |m, i| m.max((range.mean[i] - f.state[i]).abs()));
            (f.label.clone(), d)
        })
        .collect();
    report.found = true;
    report.x0 = Some(orbit.x0);
    report.newton_residuals = orbit.residuals.clone();
    report.newton_steps = orbit.step_lengths.clone();
    report.range = Some(range);
    report.multipliers = spectrum.multipliers.iter().map(|&m| m.into()).collect();
    report.moduli = spectrum.multipliers.iter().map(|m| m.norm()).collect();
    report.exponents = spectrum.exponents.iter().map(|&m| m.into()).collect();
    report.asymptotically_stable = spectrum.asymptotically_stable;
    report.unstable_dimension = spectrum.unstable_dimension;
    report.classification = if spectrum.asymptotically_stable {
        "asymptotically orbitally stable".into()
    } else {
        format!(
            "unstable: {} multiplier(s) outside the unit circle, unstable manifold of dimension {}",
            spectrum.unstable_dimension, spectrum.unstable_dimension
        )
    };
    report.samples = samples;
    report
}

fn orbit_range(samples: &[BodyState]) -> OrbitRange {
    let mut min = [f64::INFINITY; 4];
    let mut max = [f64::NEG_INFINITY; 4];
    let mut mean = [0.0; 4];
    let (mut alpha, mut speed) = (
        [f64::INFINITY, f64::NEG_INFINITY],
        [f64::INFINITY, f64::NEG_INFINITY],
    );
    // The last sample repeats the first (one full period): leave it out
    // of the mean.
    let n = samples.len().saturating_sub(1).max(1);
    for (k, s) in samples.iter().enumerate() {
        for i in 0..4 {
            min[i] = min[i].min(s[i]);
            max[i] = max[i].max(s[i]);
            if k < n {
                mean[i] += s[i] / n as f64;
            }
        }
        let (a, u) = flow_angle_and_speed(s);
        alpha = [alpha[0].min(a.to_degrees()), alpha[1].max(a.to_degrees())];
        speed = [speed[0].min(u), speed[1].max(u)];
    }
    OrbitRange {
        min,
        max,
        mean,
        alpha_deg: alpha,
        speed_m_s: speed,
    }
}

/// Time inside the free-flight envelope against release phase and
/// perturbation (the seed's search for the most persistent t0, Fig. 12),
/// every run on its own core.
fn sweep_release(model: &LocustModel, spec: &SweepSpec) -> Result<SweepReport, AnalysisError> {
    let rows: Result<Vec<SweepRow>, SimError> = spec
        .du
        .par_iter()
        .map(|&du| {
            let base = Scenario {
                label: format!("{} NLTP du={du:+}", model.name),
                model: model.clone(),
                dynamics: Dynamics::Nltp,
                perturbation: [du, 0.0, 0.0, 0.0],
                t0: 0.0,
                duration: spec.duration,
                envelope: Some(Envelope::free_flight()),
                integrator: crate::offline::default_integrator(),
                output: Output::EndOnly,
            };
            let points = sweep_t0(&base, spec.t0_points)?;
            let best = most_persistent(&points);
            Ok(SweepRow {
                du,
                most_persistent_t0: best.map(|p| p.t0),
                longest_inside_s: best.map_or(0.0, |p| p.time_inside),
                shortest_inside_s: points
                    .iter()
                    .map(|p| p.time_inside)
                    .fold(f64::INFINITY, f64::min),
                points: points
                    .iter()
                    .map(|p| (p.t0, p.time_inside, p.left_envelope))
                    .collect(),
            })
        })
        .collect();
    Ok(SweepReport {
        envelope: "free flight: 2.0-5.5 m/s, -5 to 30 deg".into(),
        duration_s: spec.duration,
        rows: rows?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::load_builtin;

    #[test]
    fn nlti_orbits_are_the_fixed_points_with_multipliers_exp_lambda_t() {
        // With the harmonics dropped the stroboscopic map's fixed point is
        // the NLTI equilibrium and its multipliers are exp(λT) of the LTI
        // roots: the variational equations checked against eq (2.5).
        let model = load_builtin("G").unwrap();
        let nlti = ControlledFlight::new(FlightModel::nlti(&model));
        let period = nlti.period();
        for e in equilibria(&model).unwrap() {
            let start = [e.u() + 1e-3, e.w() - 1e-3, 0.1, e.theta + 1e-3];
            let orbit =
                find_periodic_orbit::<4, 20, _>(&nlti, 0.0, start, &ShootingOptions::default())
                    .unwrap();
            for i in 0..4 {
                assert!((orbit.x0[i] - e.state()[i]).abs() < 1e-9, "{:?}", orbit.x0);
            }
            let expected: Vec<_> = eigenvalues(&nlti.jacobian(0.0, &e.state()))
                .into_iter()
                .map(|l| (l * period).exp())
                .collect();
            let found = orbit.multipliers();
            for mu in &expected {
                let nearest = found
                    .iter()
                    .map(|f| (f - mu).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(nearest < 1e-8 * mu.norm().max(1.0), "{mu} not in {found:?}");
            }
        }
    }

    #[test]
    fn the_orbit_and_its_multipliers_do_not_depend_on_the_phase_it_is_found_at() {
        // One closed curve: shot at phase 0 and at 0.3 T from the same
        // guess, the second point is the first carried along the flow, and
        // the monodromy matrices are similar (Φ(t1 + T, t1) = Φ(t1, t0)
        // Φ(t0 + T, t0) Φ(t1, t0)⁻¹), so the multipliers agree.
        let model = load_builtin("G").unwrap();
        let system = ControlledFlight::new(FlightModel::nltp(&model));
        let f2 = equilibria(&model).unwrap()[1].state();
        let options = ShootingOptions::default();
        let t1 = 0.3 * system.period();
        let at_0 = find_periodic_orbit::<4, 20, _>(&system, 0.0, f2, &options).unwrap();
        let at_t1 = find_periodic_orbit::<4, 20, _>(&system, t1, f2, &options).unwrap();
        let carried = flow(&system, 0.0, &at_0.x0, t1, &options.integrator).unwrap();
        for i in 0..4 {
            assert!(
                (carried[i] - at_t1.x0[i]).abs() < 1e-8,
                "{carried:?} vs {:?}",
                at_t1.x0
            );
        }
        for (a, b) in at_0.multipliers().iter().zip(at_t1.multipliers()) {
            assert!((a - b).norm() < 1e-8, "{a} vs {b}");
        }
    }

    #[test]
    fn disturbances_of_locust_g_orbits_grow_or_decay_by_the_largest_multiplier() {
        // Independent of the monodromy: disturb each orbit, fly the NLTP
        // model on, and watch the stroboscopic distance. The stable orbit
        // near F2 must draw the state back at |μ|max per beat, the orbit
        // near F1 must shed it at its unstable multiplier.
        let model = load_builtin("G").unwrap();
        let system = ControlledFlight::new(FlightModel::nltp(&model));
        let options = ShootingOptions::default();
        let period = system.period();
        for e in equilibria(&model).unwrap() {
            let orbit = find_periodic_orbit::<4, 20, _>(&system, 0.0, e.state(), &options).unwrap();
            let spectrum = FloquetSpectrum::from_multipliers(orbit.multipliers(), period);
            let mut x = orbit.x0;
            x[0] += 1e-7;
            x[1] -= 1e-7;
            let distance =
                |x: &BodyState| (0..4).fold(0.0f64, |m, i| m.max((x[i] - orbit.x0[i]).abs()));
            let mut d = Vec::new();
            for _ in 0..30 {
                x = flow(&system, 0.0, &x, period, &options.integrator).unwrap();
                d.push(distance(&x));
            }
            // Over the last 10 beats the slowest mode dominates.
            let rate = (d[29] / d[19]).powf(0.1);
            let expected = spectrum.largest_modulus();
            assert!(
                (rate - expected).abs() < 0.02 * expected,
                "{}: observed {rate} per beat, multiplier {expected}",
                if e.forward_flight { "F1" } else { "F2" }
            );
            assert_eq!(spectrum.asymptotically_stable, !e.forward_flight);
        }
    }

    #[test]
    fn variational_multipliers_agree_with_finite_differences_of_the_flow() {
        // Acceptance 5: the monodromy matrix from the variational
        // equations against central differences of the stroboscopic map,
        // each column from two tight-tolerance integrations.
        let model = load_builtin("G").unwrap();
        let system = ControlledFlight::new(FlightModel::nltp(&model));
        let start = equilibria(&model).unwrap()[0].state();
        let x = find_periodic_orbit::<4, 20, _>(&system, 0.0, start, &ShootingOptions::default())
            .unwrap()
            .x0;
        let integrator =
            crate::ode::AdaptiveOptions::new(crate::ode::Method::Extrapolation, 1e-14, 1e-15);
        let (_, phi) = flow_with_monodromy::<4, 20, _>(&system, 0.0, &x, &integrator).unwrap();
        // Fourth-order central differences, at the orbit near F1: steps
        // long enough that the integrator's round-off (~1e-11), divided by
        // the step, stays near 1e-8.
        const H: f64 = 1e-3;
        let mut fd = [[0.0; 4]; 4];
        for j in 0..4 {
            let h = H * x[j].abs().max(0.1);
            let at = |k: f64| {
                let mut y = x;
                y[j] += k * h;
                flow(&system, 0.0, &y, system.period(), &integrator).unwrap()
            };
            let (p2, p1, m1, m2) = (at(2.0), at(1.0), at(-1.0), at(-2.0));
            for i in 0..4 {
                fd[i][j] = (-p2[i] + 8.0 * p1[i] - 8.0 * m1[i] + m2[i]) / (12.0 * h);
            }
        }
        let (from_variational, from_fd) = (eigenvalues(&phi), eigenvalues(&fd));
        let mut worst = 0.0f64;
        for mu in &from_variational {
            let nearest = from_fd
                .iter()
                .map(|f| (f - mu).norm())
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(nearest);
        }
        println!(
            "variational {from_variational:?}\nfinite differences {from_fd:?}\nworst {worst:e}"
        );
        assert!(worst < 1e-6, "multipliers differ by {worst:e}");
    }
}
