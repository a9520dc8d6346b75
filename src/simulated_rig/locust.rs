//! The simulated locust: eq (4.10) driven by the relative flow it
//! actually receives, with the variability of a live insect.
//!
//! - The wing-beat frequency wanders slowly (an Ornstein–Uhlenbeck walk;
//!   the seed saw the period stay within 6%, §4.6), and the phase is its
//!   integral, so the forcing is never exactly periodic.
//! - Band-limited noise stands in for tunnel turbulence.
//! - The quasi-static level (the c_0 terms) drifts slowly, the temporal
//!   variation the seed had to correct for (§4.4).
//! - The insect stops and resumes flying; its forces then decay to those
//!   of a non-flying body in the flow.
//!
//! All randomness comes from one seeded generator: the same seed gives
//! the same forces, bit for bit.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::model::{ForceModel, LocustModel, LongitudinalForces};

#[derive(Clone, Debug, PartialEq)]
pub struct LocustSimConfig {
    /// RMS of the wing-beat frequency's wander, as a fraction of its mean.
    pub frequency_wander: f64,
    /// Hard bound on the wander, as a fraction (the seed's 6%): the walk
    /// is squashed through `bound · tanh(x / bound)`, smooth and bounded.
    pub frequency_bound: f64,
    /// Correlation time of the wander, s.
    pub frequency_wander_time: f64,
    /// RMS of the turbulence noise on X, Z (N) and M (N m).
    pub turbulence_rms: [f64; 3],
    /// Cut-off of the turbulence noise (first-order), Hz.
    pub turbulence_cutoff_hz: f64,
    /// RMS drift of the quasi-static X, Z (N) and M (N m).
    pub drift_rms: [f64; 3],
    /// Correlation time of the drift, s.
    pub drift_time: f64,
    /// Scheduled non-flying bouts, `(stop, resume)` times in s.
    pub bouts: Vec<(f64, f64)>,
    /// Random bouts: mean flying and resting durations (s); `None` for
    /// scheduled bouts only.
    pub random_bouts: Option<(f64, f64)>,
    /// Time constant of flight stopping or resuming, s.
    pub flight_transition_time: f64,
    /// Drag area (S·C_D, m²) of the body when not flying.
    pub body_drag_area: f64,
    pub air_density: f64,
    /// Wing-beat phase at t = 0, rad.
    pub initial_phase: f64,
}

impl Default for LocustSimConfig {
    /// A steady insect: no wander, noise, drift or bouts. Rig configs
    /// switch each on; tests switch on what they test.
    fn default() -> Self {
        Self {
            frequency_wander: 0.0,
            frequency_bound: 0.06,
            frequency_wander_time: 2.0,
            turbulence_rms: [0.0; 3],
            turbulence_cutoff_hz: 50.0,
            drift_rms: [0.0; 3],
            drift_time: 30.0,
            bouts: Vec::new(),
            random_bouts: None,
            flight_transition_time: 0.03,
            body_drag_area: 2.5e-5,
            air_density: 1.2,
            initial_phase: 0.0,
        }
    }
}

/// What the simulated insect did at one step: the ground truth a test or
/// a log compares the controller's estimates against.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocustTruth {
    pub phase: f64,
    pub frequency_hz: f64,
    pub flying: bool,
    /// 0 (not flying) to 1 (flying): how far the forces have gone over.
    pub activation: f64,
    /// The insect's aerodynamic forces in body axes at its CoM.
    pub forces: LongitudinalForces,
}

/// One OU process, advanced exactly over `dt` (stationary RMS `sigma`).
#[derive(Clone, Debug)]
struct Wander {
    value: f64,
    sigma: f64,
    time: f64,
}

impl Wander {
    fn step(&mut self, dt: f64, rng: &mut Xoshiro256PlusPlus) -> f64 {
        if self.sigma == 0.0 {
            return 0.0;
        }
        let decay = (-dt / self.time).exp();
        let kick: f64 = StandardNormal.sample(rng);
        self.value = self.value * decay + self.sigma * (1.0 - decay * decay).sqrt() * kick;
        self.value
    }
}

pub struct SimulatedLocust {
    forces: ForceModel,
    config: LocustSimConfig,
    mean_frequency: f64,
    rng: Xoshiro256PlusPlus,
    time: f64,
    phase: f64,
    frequency_offset: Wander,
    turbulence: [Wander; 3],
    drift: [Wander; 3],
    activation: f64,
    random_flying: bool,
    next_random_switch: f64,
}

impl SimulatedLocust {
    pub fn new(model: &LocustModel, config: LocustSimConfig, seed: u64) -> Self {
        let mean_frequency = model.wingbeat_frequency.value;
        let wander = |sigma: f64, time: f64| Wander {
            value: 0.0,
            sigma,
            time,
        };
        let turbulence_time =
            1.0 / (2.0 * std::f64::consts::PI * config.turbulence_cutoff_hz.max(1e-6));
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let next_random_switch = match config.random_bouts {
            Some((flying, _)) => exponential(&mut rng, flying),
            None => f64::INFINITY,
        };
        Self {
            forces: ForceModel::periodic(model),
            mean_frequency,
            frequency_offset: wander(
                config.frequency_wander * mean_frequency,
                config.frequency_wander_time,
            ),
            turbulence: config.turbulence_rms.map(|s| wander(s, turbulence_time)),
            drift: config.drift_rms.map(|s| wander(s, config.drift_time)),
            phase: config.initial_phase,
            config,
            rng,
            time: 0.0,
            activation: 1.0,
            random_flying: true,
            next_random_switch,
        }
    }

    fn flying_at(&mut self, t: f64) -> bool {
        if t >= self.next_random_switch {
            self.random_flying = !self.random_flying;
            let (flying, resting) = self
                .config
                .random_bouts
                .unwrap_or((f64::INFINITY, f64::INFINITY));
            let mean = if self.random_flying { flying } else { resting };
            self.next_random_switch = t + exponential(&mut self.rng, mean);
        }
        let scheduled_rest = self
            .config
            .bouts
            .iter()
            .any(|(stop, resume)| t >= *stop && t < *resume);
        self.random_flying && !scheduled_rest
    }

    /// Advances by `dt` in the relative flow `(alpha, speed)` with pitch
    /// rate `q`, and returns the forces over that step.
    pub fn step(&mut self, dt: f64, alpha: f64, speed: f64, q: f64) -> LocustTruth {
        let walk = self.frequency_offset.step(dt, &mut self.rng) / self.mean_frequency;
        let bound = self.config.frequency_bound.max(1e-9);
        let frequency = self.mean_frequency * (1.0 + bound * (walk / bound).tanh());
        let flying = self.flying_at(self.time);
        let target = if flying { 1.0 } else { 0.0 };
        self.activation +=
            (target - self.activation) * (1.0 - (-dt / self.config.flight_transition_time).exp());
        let wings = self.forces.forces_at_phase(self.phase, alpha, speed, q);
        let drift: [f64; 3] = std::array::from_fn(|i| self.drift[i].step(dt, &mut self.rng));
        let turbulence: [f64; 3] =
            std::array::from_fn(|i| self.turbulence[i].step(dt, &mut self.rng));
        let drag = -0.5 * self.config.air_density * speed * speed * self.config.body_drag_area;
        let a = self.activation;
        let forces = LongitudinalForces {
            x: a * (wings.x + drift[0]) + (1.0 - a) * drag + turbulence[0],
            z: a * (wings.z + drift[1]) + turbulence[1],
            m: a * (wings.m + drift[2]) + turbulence[2],
        };
        let truth = LocustTruth {
            phase: self.phase,
            frequency_hz: frequency,
            flying,
            activation: a,
            forces,
        };
        self.phase = (self.phase + 2.0 * std::f64::consts::PI * frequency * dt)
            % (2.0 * std::f64::consts::PI);
        self.time += dt;
        truth
    }
}

fn exponential(rng: &mut Xoshiro256PlusPlus, mean: f64) -> f64 {
    let u: f64 = rand::Rng::random(rng);
    -mean * (1.0 - u).ln()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::load_builtin;

    #[test]
    fn a_steady_locust_reproduces_eq_4_10_exactly() {
        let model = load_builtin("G").unwrap();
        let mut sim = SimulatedLocust::new(&model, LocustSimConfig::default(), 1);
        let forces = ForceModel::periodic(&model);
        let dt = 1e-4;
        for k in 0..2000 {
            let truth = sim.step(dt, 0.2, 3.1, 0.5);
            let expected = forces.forces(k as f64 * dt, 0.2, 3.1, 0.5);
            assert!((truth.forces.x - expected.x).abs() < 1e-12);
            assert!((truth.forces.m - expected.m).abs() < 1e-15);
        }
    }

    #[test]
    fn the_wing_beat_wanders_within_the_seeds_six_percent() {
        let model = load_builtin("R").unwrap();
        let config = LocustSimConfig {
            frequency_wander: 0.02,
            ..Default::default()
        };
        let mut sim = SimulatedLocust::new(&model, config, 42);
        let (mut lo, mut hi, mut sum, n) = (f64::INFINITY, 0.0f64, 0.0, 600_000);
        for _ in 0..n {
            let f = sim.step(1e-4, 0.12, 3.5, 0.0).frequency_hz;
            lo = lo.min(f);
            hi = hi.max(f);
            sum += f;
        }
        let mean = sum / n as f64;
        assert!((mean - 20.0).abs() < 0.4, "mean {mean}");
        assert!(hi < 20.0 * 1.06 && lo > 20.0 * 0.94, "{lo}..{hi}");
        assert!(hi - lo > 0.5, "the frequency did not wander: {lo}..{hi}");
    }

    #[test]
    fn a_rest_bout_decays_the_forces_and_flight_resumes() {
        let model = load_builtin("G").unwrap();
        let config = LocustSimConfig {
            bouts: vec![(0.5, 1.5)],
            ..Default::default()
        };
        let mut sim = SimulatedLocust::new(&model, config, 3);
        let mut at = |t_end: f64| {
            let mut last = None;
            while sim.time < t_end - 1e-9 {
                last = Some(sim.step(1e-4, model.alpha_ref, model.speed_ref, 0.0));
            }
            last.unwrap()
        };
        assert!(at(0.4).flying);
        let resting = at(1.4);
        assert!(!resting.flying && resting.activation < 1e-6);
        // Only body drag remains: a fraction of a millinewton, no lift.
        assert!(
            resting.forces.x < 0.0 && resting.forces.x > -1e-3 && resting.forces.z.abs() < 1e-9
        );
        let back = at(2.0);
        assert!(back.flying && back.activation > 0.999);
    }

    #[test]
    fn the_same_seed_gives_the_same_forces() {
        let model = load_builtin("B").unwrap();
        let config = LocustSimConfig {
            frequency_wander: 0.02,
            turbulence_rms: [1e-4, 1e-4, 1e-6],
            drift_rms: [1e-3, 1e-3, 1e-5],
            random_bouts: Some((0.3, 0.1)),
            ..Default::default()
        };
        let run = |seed| {
            let mut sim = SimulatedLocust::new(&model, config.clone(), seed);
            (0..20_000)
                .map(|_| sim.step(1e-4, 0.15, 4.0, 0.0))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(9), run(9));
        assert_ne!(run(9), run(10));
    }
}
