//! The controller's loop core: one balance sample in, one platform
//! command out, on the sample clock.
//!
//! For each sample, in order: calibrate → compensate → EOM step → cueing
//! → safety. The EOM step is RK4 over one sample interval with the
//! measured X, Z, M held; time is `k / rate`, never a wall clock, so a run
//! is a pure function of its samples and its config (replay reproduces it
//! bit for bit). Nothing here allocates, locks or does I/O: the loop
//! thread, replay and tests drive the same core.

mod bias;
mod calibration;
mod experiment;
mod flight;
mod kinematics;
mod playback;
mod protocol;
pub mod record;
mod session;

pub use bias::{BiasJump, BiasMonitor};
pub use calibration::{CalibrationProgress, MAX_HOLDS, PayloadCalibration, PayloadCalibrationPlan};
pub use experiment::{
    ClosedLoop, Events, Experiment, ExperimentClass, ExperimentInputs, ExperimentPlan,
    ForceHoldSetting, OpenLoopMeasure, OperatorCommand, Playback, PlaybackOutcome, Prescribed,
    RunSetup, SampleInput, SampleOutcome, SessionEnd, build_experiment,
};
pub use flight::{FlightDetector, FlightDetectorConfig, FlightStatus};
pub use kinematics::{
    Compared, DivergenceReport, IdealStageEstimate, MODEL_DIVERGENCE_RAD, ModelAgainstFeedback,
    SetpointBridge, SetpointLatch, StageEstimate, stage_setpoint,
};
pub use playback::FlowTrajectory;
pub use protocol::{
    FlightRule, Protocol, ProtocolRunner, Segment, SegmentChange, SegmentLoss, SegmentRecord,
};
pub use record::{
    EventDetail, EventKind, EventRecord, LogRecord, SampleRecord, SegmentMark, StateRecord,
    TruthRecord,
};

pub use session::{FirstTrial, Phase, Session, SessionConfig, SessionStep, TrialEnd, TrialSummary};

pub use crate::cueing::PlatformCommand;

use crate::balance::{Calibration, SensorMount};
use crate::compensation::{PayloadModel, PlatformKinematics};
use crate::cueing::{Cueing, CueingConfig, DesiredFlow};
use crate::model::{
    BodyState, Envelope, HeldForces, LongitudinalForces, RigidBody, flow_angle_and_speed,
};
use crate::ode::rk4_step;
use crate::stages::PlatformPose;

/// How much of each simulated channel reaches the insect: 0 holds it at
/// the reference, 1 is full virtual free flight (as a visual arena's
/// closed-loop gain).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Coupling {
    pub alpha: f64,
    pub speed: f64,
}

impl Coupling {
    pub const FREE_FLIGHT: Self = Self {
        alpha: 1.0,
        speed: 1.0,
    };
}

/// How the measured force is held over a sample interval.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ForceHold {
    /// The latest sample's force, constant: first-order accurate.
    ZeroOrder,
    /// Extrapolated along the line through the last two samples:
    /// second-order accurate (as Adams–Bashforth 2 is).
    Linear,
}

#[derive(Clone, Debug)]
pub struct LoopConfig {
    pub force_hold: ForceHold,
    pub sample_rate_hz: u32,
    pub calibration: Calibration,
    pub payload: PayloadModel,
    pub mount: SensorMount,
    pub body: RigidBody,
    pub coupling: Coupling,
    /// Where a coupling of 0 holds the flow: angle (rad) and speed (m/s).
    pub reference_alpha: f64,
    pub reference_speed: f64,
    pub envelope: Envelope,
    pub initial_state: BodyState,
    /// Model time of sample 0, s (the simulation's t0).
    pub start_time: f64,
    /// A trial's reset restarts model time at `start_time`; otherwise it
    /// runs on from the trial before (as logs before it did).
    pub clock_per_trial: bool,
    /// The rig's stages as the cueing drives them.
    pub cueing: CueingConfig,
}

impl LoopConfig {
    /// Free flight of `model` from its forward-flight `trim`, on a balance
    /// with this calibration carrying this payload: linear force hold, full
    /// coupling, the free-flight envelope. Callers change what differs.
    pub fn trimmed_free_flight(
        model: &crate::model::LocustModel,
        trim: &crate::model::Equilibrium,
        sample_rate_hz: u32,
        calibration: Calibration,
        payload: PayloadModel,
        mount: SensorMount,
    ) -> Self {
        Self {
            force_hold: ForceHold::Linear,
            sample_rate_hz,
            calibration,
            payload,
            mount,
            body: RigidBody::of(model),
            coupling: Coupling::FREE_FLIGHT,
            reference_alpha: trim.alpha,
            reference_speed: trim.speed,
            envelope: Envelope::free_flight(),
            initial_state: trim.state(),
            start_time: 0.0,
            clock_per_trial: true,
            cueing: CueingConfig::ideal(sample_rate_hz),
        }
    }
}

/// One sample's step from `from` toward `to` at no more than `rate` per
/// second: the rate limit every ramp of the stage and tunnel uses.
#[inline]
pub fn step_toward(from: f64, to: f64, rate: f64, dt: f64) -> f64 {
    from + (to - from).clamp(-rate * dt, rate * dt)
}

/// A move of a stage axis toward a target within a rate and an
/// acceleration limit: a trapezoidal velocity profile that brakes in time
/// to stop on the target, so the stage (and the payload on the balance)
/// never sees a step in velocity.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Ramp {
    /// The axis's commanded velocity, per second.
    pub velocity: f64,
}

impl Ramp {
    /// One sample from `from` toward `to`; exactly `to` once there.
    #[inline]
    pub fn step(&mut self, from: f64, to: f64, rate: f64, acceleration: f64, dt: f64) -> f64 {
        let error = to - from;
        let dv = acceleration * dt;
        // The fastest speed from which the axis still stops on the
        // target, one sample's braking in hand.
        let stoppable =
            (2.0 * acceleration * (error.abs() - self.velocity.abs() * dt).max(0.0)).sqrt();
        let wanted = error.signum() * stoppable.min(rate);
        self.velocity += (wanted - self.velocity).clamp(-dv, dv);
        let next = from + self.velocity * dt;
        let overshoots = (to - next) * error < 0.0;
        if error == 0.0 || overshoots || (error.abs() <= dv * dt && self.velocity.abs() <= dv) {
            self.velocity = 0.0;
            return to;
        }
        next
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopOutput {
    pub sequence: u64,
    /// Model time at the end of the step, s.
    pub time: f64,
    /// The insect's force in body axes at its CoM, as measured.
    pub forces: LongitudinalForces,
    /// State at the end of the step.
    pub state: BodyState,
    pub alpha: f64,
    pub speed: f64,
    pub command: PlatformCommand,
    pub inside_envelope: bool,
    /// Outside the range the forces were measured in (Figs 8–9): the model
    /// extrapolates, as the seed's Fig. 10 does. A soft bound, only logged.
    pub extrapolating: bool,
    /// Earth-frame x (forward) and z (down) since the trial began, m.
    pub position: [f64; 2],
    /// A non-finite measurement was refused; the state was held.
    pub rejected_non_finite: bool,
}

pub struct LoopCore {
    config: LoopConfig,
    dt: f64,
    sequence: u64,
    state: BodyState,
    position: [f64; 2],
    previous_forces: Option<LongitudinalForces>,
    cueing: Cueing,
}

/// Earth-frame velocity (x forward, z down) of a body state, m/s.
#[inline]
fn earth_velocity(state: &BodyState) -> [f64; 2] {
    let [u, w, _, theta] = *state;
    let (sin, cos) = theta.sin_cos();
    [u * cos + w * sin, -u * sin + w * cos]
}

/// The rigid body driven by a force that changes linearly over the step.
struct ExtrapolatedForces {
    body: RigidBody,
    at: f64,
    forces: LongitudinalForces,
    slope: LongitudinalForces,
}

impl crate::ode::OdeSystem<4> for ExtrapolatedForces {
    #[inline]
    fn derivative(&self, t: f64, y: &BodyState, dydt: &mut BodyState) {
        let s = t - self.at;
        let f = LongitudinalForces {
            x: self.forces.x + self.slope.x * s,
            z: self.forces.z + self.slope.z * s,
            m: self.forces.m + self.slope.m * s,
        };
        *dydt = self.body.derivative(y, &f);
    }
}

impl LoopCore {
    pub fn new(config: LoopConfig) -> Self {
        let mut core = Self {
            dt: 1.0 / f64::from(config.sample_rate_hz.max(1)),
            sequence: 0,
            state: config.initial_state,
            position: [0.0; 2],
            previous_forces: None,
            cueing: Cueing::new(config.cueing, PlatformPose::default(), 0.0),
            config,
        };
        let rest = core.initial_command();
        core.cueing = Cueing::new(core.config.cueing, rest.pose, rest.tunnel_speed);
        core
    }

    pub fn state(&self) -> BodyState {
        self.state
    }

    pub fn sample_interval(&self) -> f64 {
        self.dt
    }

    /// Back to the initial (trim) state for a new trial; the sample clock
    /// runs on.
    pub fn reset(&mut self) {
        self.state = self.config.initial_state;
        self.position = [0.0; 2];
        self.previous_forces = None;
        if self.config.clock_per_trial {
            self.sequence = 0;
        }
    }

    /// The command for the state the loop starts from (before sample 0):
    /// the stages at rest there.
    pub fn initial_command(&self) -> PlatformCommand {
        let desired = self.desired_flow(&self.config.initial_state, None);
        PlatformCommand {
            pose: PlatformPose {
                pitch: desired.alpha,
                surge: 0.0,
                heave: 0.0,
            },
            tunnel_speed: desired.speed,
            horizon_theta: desired.theta,
        }
    }

    /// The balance's wrench before any bias, sensor frame.
    pub fn raw_wrench(&self, counts: &[i32; 6]) -> nalgebra::Vector6<f64> {
        self.config.calibration.raw_wrench(counts)
    }

    /// The payload-calibration phase's result replaces the balance's bias
    /// and the payload's mass and centre of mass (its pitch inertia stays
    /// as configured: static holds cannot see it).
    pub fn apply_payload_fit(&mut self, fit: &crate::compensation::PayloadFit) {
        self.config.calibration.bias = fit.bias.to_vector();
        self.config.payload.mass = fit.mass;
        self.config.payload.centre_of_mass = fit.centre_of_mass;
    }

    /// The cueing, with its model of the stages.
    pub fn cueing(&self) -> &Cueing {
        &self.cueing
    }

    pub fn cueing_mut(&mut self) -> &mut Cueing {
        &mut self.cueing
    }

    /// The flow `state` asks for, through the channels' couplings; its
    /// angle's rate from the equations of motion under `forces`.
    fn desired_flow(&self, state: &BodyState, forces: Option<&LongitudinalForces>) -> DesiredFlow {
        let (alpha, speed) = flow_angle_and_speed(state);
        let c = &self.config;
        let alpha_rate = forces.map_or(0.0, |forces| {
            let [u, w, _, _] = *state;
            let rate = c.body.derivative(state, forces);
            (u * rate[1] - w * rate[0]) / (u * u + w * w)
        });
        DesiredFlow {
            alpha: c.reference_alpha + c.coupling.alpha * (alpha - c.reference_alpha),
            alpha_rate: c.coupling.alpha * alpha_rate,
            speed: c.reference_speed + c.coupling.speed * (speed - c.reference_speed),
            theta: state[3],
        }
    }

    /// The insect's force in body axes from raw counts: calibrated, the
    /// payload compensated for the stage's motion, moved to the CoM.
    #[inline]
    pub fn measure(
        &self,
        counts: &[i32; 6],
        kinematics: &PlatformKinematics,
    ) -> LongitudinalForces {
        let c = &self.config;
        let sensor = c.calibration.wrench(counts);
        let body = c.mount.to_body(&c.payload.compensate(&sensor, kinematics));
        LongitudinalForces {
            x: body.force.x,
            z: body.force.z,
            m: body.moment.y,
        }
    }

    /// Runs one sample: raw counts and the platform's kinematics at the
    /// instant the sample was taken.
    #[inline]
    pub fn step(&mut self, counts: &[i32; 6], kinematics: &PlatformKinematics) -> LoopOutput {
        let forces = self.measure(counts, kinematics);
        self.step_measured(forces)
    }

    /// Runs one sample whose force is already measured (by
    /// [`measure`](Self::measure)).
    #[inline]
    pub fn step_measured(&mut self, forces: LongitudinalForces) -> LoopOutput {
        let c = &self.config;
        let t = c.start_time + self.sequence as f64 * self.dt;
        let finite = forces.x.is_finite() && forces.z.is_finite() && forces.m.is_finite();
        let velocity_before = earth_velocity(&self.state);
        if finite {
            match (c.force_hold, self.previous_forces) {
                (ForceHold::Linear, Some(previous)) => {
                    let slope = LongitudinalForces {
                        x: (forces.x - previous.x) / self.dt,
                        z: (forces.z - previous.z) / self.dt,
                        m: (forces.m - previous.m) / self.dt,
                    };
                    let system = ExtrapolatedForces {
                        body: c.body,
                        at: t,
                        forces,
                        slope,
                    };
                    rk4_step(&system, t, &mut self.state, self.dt);
                }
                _ => rk4_step(
                    &HeldForces {
                        body: c.body,
                        forces,
                    },
                    t,
                    &mut self.state,
                    self.dt,
                ),
            }
            self.previous_forces = Some(forces);
        }
        // Position by the trapezoid rule: it only feeds the log and the
        // cueing of surge and heave, never the dynamics.
        let velocity_after = earth_velocity(&self.state);
        for axis in 0..2 {
            self.position[axis] += 0.5 * self.dt * (velocity_before[axis] + velocity_after[axis]);
        }
        self.sequence += 1;
        let (alpha, speed) = flow_angle_and_speed(&self.state);
        let desired = self.desired_flow(&self.state, finite.then_some(&forces));
        let home = PlatformPose {
            pitch: self.config.reference_alpha,
            surge: 0.0,
            heave: 0.0,
        };
        let command = self.cueing.cue(&desired, &home);
        LoopOutput {
            sequence: self.sequence - 1,
            time: t + self.dt,
            forces,
            state: self.state,
            alpha,
            speed,
            command,
            inside_envelope: self.config.envelope.contains(&self.state),
            extrapolating: !Envelope::fitted().contains(&self.state),
            position: self.position,
            rejected_non_finite: !finite,
        }
    }
}
