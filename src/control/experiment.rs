//! The three classes of experiment behind one per-sample interface, and
//! the plan that builds them: `tether run` builds one from its arguments
//! and logs the plan; `tether replay` builds the same one from the log and
//! feeds it the logged samples, so live and replayed runs share every line
//! of the loop.

use std::path::Path;

use firmware_proto::BalanceSample;
use serde::{Deserialize, Serialize};

use super::record::{EventDetail, EventKind, EventRecord, SampleRecord, SegmentMark, StateRecord};
use super::{
    BiasMonitor, CalibrationProgress, Coupling, FirstTrial, FlightDetector, FlightDetectorConfig,
    FlightRule, FlightStatus, FlowTrajectory, ForceHold, LoopConfig, LoopCore, PayloadCalibration,
    PayloadCalibrationPlan, Phase, PlatformCommand, Protocol, ProtocolRunner, Ramp, SegmentChange,
    SegmentLoss, Session, SessionConfig, TrialEnd, step_toward,
};
use crate::compensation::PlatformKinematics;
use crate::cueing::CueingConfig;
use crate::files::FileError;
use crate::model::{Equilibrium, LocustModel, forward_flight};
use crate::rig::{Hardware, HostRig, RigSpec};
use crate::stages::PlatformPose;

/// The share of the balance's range one pitch setpoint may spend on the
/// payload's inertial answer to it. The flight's own loads take up to a
/// third of the range late in a trial (measured on sim.toml), and this
/// leaves the rest for them with margin; the nominal command steps stay
/// below it (p99.9 0.0029 rad against 0.005 rad on the reference rig).
const ACCELERATION_STEP_SHARE: f64 = 0.25;

/// Which experiment, and its settings: everything a run needs besides the
/// rig config and the files it names. Logged as TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentPlan {
    pub class: ExperimentClass,
    pub trials: u32,
    pub trial_time_s: f64,
    pub rest_s: f64,
    pub force_hold: ForceHoldSetting,
    pub coupling_alpha: f64,
    pub coupling_speed: f64,
    /// Multiplies a protocol's recording times.
    pub protocol_time_scale: f64,
    /// Ends the run after this much time on the sample clock, s, whatever
    /// the experiment's own length.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// When a closed loop's first trial starts. Absent in logs written
    /// before it was a choice, which all started at the first sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_trial: Option<FirstTrial>,
    /// A protocol's segments wait for steady flight, and one that flight
    /// interrupts is recorded again. Absent (false) in logs written before
    /// they did, which recorded each segment on arrival.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub segments_wait_for_flight: bool,
    /// Each trial's model time starts at 0, its release. Absent (false) in
    /// logs written before it did, whose trials continued the clock of
    /// the trial before; their replay keeps that.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clock_per_trial: bool,
    /// A playback starts on steady flight, and one that flight interrupts
    /// is played again (the rule of a protocol's segments). Absent (false)
    /// in logs written before it did, which played on arrival.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub playback_waits_for_flight: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExperimentClass {
    /// Class 3: closed-loop virtual free flight in trials.
    ClosedLoop,
    /// Class 1: a prescribed protocol of flow angles and speeds.
    Protocol,
    /// Class 2: a recorded flow played back.
    Playback,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceHoldSetting {
    Linear,
    ZeroOrder,
}

/// The plan and the texts it runs on: what a log carries, so that it
/// replays without the files it was made from.
#[derive(Clone, Debug)]
pub struct ExperimentInputs {
    pub plan: ExperimentPlan,
    pub config_text: String,
    /// Names the config in errors.
    pub config_name: String,
    /// The model as text, overriding the one the config names (replay).
    pub model_text: Option<String>,
    /// The model the loop flies, when not the config's (`run --model`):
    /// on the simulated rig the insect is still the config's.
    pub flight_model_text: Option<String>,
    pub protocol_text: Option<String>,
    pub playback_text: Option<String>,
}

/// The rig and model a plan runs on.
pub struct RunSetup {
    /// The model the loop flies, and its text.
    pub model: LocustModel,
    pub model_text: String,
    /// The config's model and its text, when the loop flies another
    /// (`run --model`): on the simulated rig, the insect simulated.
    pub insect: Option<(LocustModel, String)>,
    /// The simulated rig's truth (its stages starting at trim), or the
    /// devices to open.
    pub hardware: Hardware,
    pub host: HostRig,
    /// Where the stages are taken to start: trim.
    pub initial_pose: PlatformPose,
    pub tunnel_speed: f64,
    pub trim: Equilibrium,
    pub sample_rate_hz: u32,
    /// Samples after which the run ends even if the experiment has not.
    pub sample_budget: u64,
    /// What the loop does about samples that never arrive.
    pub stream: crate::balance::StreamPolicy,
}

impl ExperimentPlan {
    /// A class-3 closed loop, fully coupled, forces held linearly, its
    /// first trial when the run starts, and no length but the trials'.
    pub fn closed_loop(trials: u32, trial_time_s: f64, rest_s: f64) -> Self {
        ExperimentPlan {
            class: ExperimentClass::ClosedLoop,
            trials,
            trial_time_s,
            rest_s,
            force_hold: ForceHoldSetting::Linear,
            coupling_alpha: 1.0,
            coupling_speed: 1.0,
            protocol_time_scale: 1.0,
            duration_s: None,
            first_trial: None,
            segments_wait_for_flight: false,
            clock_per_trial: true,
            playback_waits_for_flight: false,
        }
    }

    pub fn validate(&self) -> Result<(), PlanError> {
        let refuse = |key, value, rule| Err(PlanError { key, value, rule });
        for (key, v) in [
            ("trial_time_s", self.trial_time_s),
            ("rest_s", self.rest_s),
            ("protocol_time_scale", self.protocol_time_scale),
            ("duration_s", self.duration_s.unwrap_or(1.0)),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return refuse(key, v, "positive and finite");
            }
        }
        for (key, v) in [
            ("coupling_alpha", self.coupling_alpha),
            ("coupling_speed", self.coupling_speed),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return refuse(key, v, "in [0, 1]");
            }
        }
        Ok(())
    }
}

/// A plan's value out of its range.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("{key} must be {rule}, got {value}")]
pub struct PlanError {
    pub key: &'static str,
    pub value: f64,
    pub rule: &'static str,
}

/// Builds the experiment a plan describes, on the rig its config
/// describes. Opens nothing: a replay builds the same experiment.
pub fn build_experiment(inputs: &ExperimentInputs) -> Result<(Experiment, RunSetup), FileError> {
    let plan = &inputs.plan;
    let config_path = Path::new(&inputs.config_name);
    plan.validate()
        .map_err(|problem| FileError::invalid(config_path, "plan", problem.to_string()))?;
    let model_path = Path::new("model.toml (from the log)");
    let spec = RigSpec::parse_with_model(
        &inputs.config_text,
        config_path,
        inputs.model_text.as_deref().map(|text| (text, model_path)),
    )?;
    if plan.class == ExperimentClass::ClosedLoop
        && plan.coupling_speed > 0.0
        && !spec.hardware.commands_flow_speed()
    {
        return Err(FileError::invalid(
            config_path,
            "platform.cia402",
            "the drive moves the pitch stage only, and nothing here sets the tunnel or the \
             surge stage: a closed loop must hold the flow speed (--coupling-speed 0)",
        ));
    }
    let (model, model_text, insect) = match &inputs.flight_model_text {
        Some(text) => (
            LocustModel::parse(text, Path::new("flight-model.toml (--model)"))?,
            text.clone(),
            Some((spec.model, spec.model_text)),
        ),
        None => (spec.model, spec.model_text, None),
    };
    let payload_calibration = spec.payload_calibration;
    if payload_calibration.is_some() && plan.first_trial == Some(FirstTrial::AtFirstSample) {
        return Err(FileError::invalid(
            config_path,
            "payload_calibration",
            "the payload calibration needs the insect still, so the first trial cannot start \
             at the first sample (--first-trial at-first-sample): drop one of the two",
        ));
    }
    let trim = forward_flight(&model)
        .map_err(|e| FileError::invalid(config_path, "model", e.to_string()))?;
    let initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    let mut hardware = spec.hardware;
    if let Hardware::Simulated(rig) = &mut hardware {
        rig.initial_pose = initial_pose;
        rig.tunnel_speed = trim.speed;
    }
    let rate = spec.sample_rate_hz;
    let host = spec.host;
    // The host's calibration: the balance's matrix and its bias. With a
    // payload-calibration phase (any class) the run measures the bias and
    // the payload itself, starting from none; otherwise both are taken as
    // configured (on the simulated rig, its truth, as if calibrated).
    let mut calibration = host.calibration.clone();
    if payload_calibration.is_some() {
        calibration.bias = nalgebra::Vector6::zeros();
    }
    let mut cueing = CueingConfig::for_stages(&host.stages, rate);
    if let Some(pitch) = host.pitch_stage {
        cueing.pitch = Some(pitch);
    }
    // A latch that holds setpoints longer than lockstep's one sample is
    // transport delay the cueing extrapolates over.
    let latched = f64::from(host.setpoint_latency_samples.saturating_sub(1)) / f64::from(rate);
    for stage in [&mut cueing.pitch, &mut cueing.surge].into_iter().flatten() {
        stage.delay_s += latched;
    }
    // No one setpoint may jerk the pitch stage by more than a share of the
    // acceleration whose inertial load would fill the balance's range.
    if let Some(pitch) = &mut cueing.pitch {
        pitch.acceleration_step_limit = ACCELERATION_STEP_SHARE
            * host
                .payload
                .pitch_acceleration_at_full_scale(&host.balance_full_scale);
    }
    let loop_config = LoopConfig {
        force_hold: match plan.force_hold {
            ForceHoldSetting::Linear => ForceHold::Linear,
            ForceHoldSetting::ZeroOrder => ForceHold::ZeroOrder,
        },
        coupling: Coupling {
            alpha: plan.coupling_alpha,
            speed: plan.coupling_speed,
        },
        cueing,
        clock_per_trial: plan.clock_per_trial,
        ..LoopConfig::trimmed_free_flight(
            &model,
            &trim,
            rate,
            calibration,
            host.payload,
            host.mount,
        )
    };
    let session = Session::new(
        LoopCore::new(loop_config.clone()),
        SessionConfig {
            trials: plan.trials,
            trial_time_limit: plan.trial_time_s,
            rest_time: plan.rest_s,
            return_pitch_rate: 1.0,
            return_pitch_acceleration: 2500.0,
            return_speed_rate: 2.0,
            first_trial: plan.first_trial.unwrap_or(FirstTrial::AtFirstSample),
        },
    );
    let session = match &payload_calibration {
        Some(plan) => session.with_payload_calibration(PayloadCalibration::new(
            plan,
            trim.alpha,
            rate,
            model.gravity,
        )),
        None => session,
    };
    let start = session.command();
    let first_phase = session.phase();
    let measure = OpenLoopMeasure {
        core: LoopCore::new(loop_config),
        detector: FlightDetector::new(FlightDetectorConfig::default(), rate),
        bias: BiasMonitor::new(rate),
        faulted: false,
        sensor_fault: None,
        fault_cause: None,
        last_flying: None,
        calibration: payload_calibration.as_ref().map(|plan| {
            Box::new(PayloadCalibration::new(
                plan,
                trim.alpha,
                rate,
                model.gravity,
            ))
        }),
        payload_calibration: None,
    };
    let calibration_allowance = payload_calibration
        .as_ref()
        .map_or(0.0, PayloadCalibrationPlan::allowance_s);
    let seconds_to_samples = |s: f64| (s * f64::from(rate)) as u64;
    let missing =
        |what: &str| FileError::invalid(config_path, "plan.class", format!("needs {what}"));
    let (experiment, budget) = match plan.class {
        ExperimentClass::ClosedLoop => (
            Experiment::ClosedLoop(ClosedLoop {
                session,
                bias: BiasMonitor::new(rate),
                desired: (trim.alpha, trim.speed),
                previous_phase: first_phase,
                last_flying: None,
            }),
            seconds_to_samples(
                f64::from(plan.trials) * (plan.trial_time_s + plan.rest_s + 2.0)
                    + payload_calibration
                        .as_ref()
                        .map_or(0.0, PayloadCalibrationPlan::allowance_s),
            ),
        ),
        ExperimentClass::Protocol => {
            let text = inputs
                .protocol_text
                .as_deref()
                .ok_or_else(|| missing("a protocol"))?;
            let protocol = Protocol::parse(text, Path::new("protocol.toml"))?
                .time_scaled(plan.protocol_time_scale);
            // Each attempt at a segment: the move, the wait for flight and
            // the recording.
            let attempts = if plan.segments_wait_for_flight {
                f64::from(protocol.flight.max_repeats) + 1.0
            } else {
                1.0
            };
            let wait = if plan.segments_wait_for_flight {
                protocol.flight.max_wait
            } else {
                0.0
            };
            let total: f64 = protocol
                .segments
                .iter()
                .map(|s| (s.duration + 5.0 + wait) * attempts)
                .sum::<f64>()
                + calibration_allowance;
            let runner = ProtocolRunner::new(protocol, rate, start);
            (
                Experiment::Prescribed(Prescribed {
                    runner: if plan.segments_wait_for_flight {
                        runner
                    } else {
                        runner.without_waiting_for_flight()
                    },
                    start,
                    measure,
                }),
                seconds_to_samples(total),
            )
        }
        ExperimentClass::Playback => {
            let text = inputs
                .playback_text
                .as_deref()
                .ok_or_else(|| missing("a playback trajectory"))?;
            let trajectory = FlowTrajectory::parse_csv(text, Path::new("playback.csv"))?;
            // Each attempt: the move, the wait for flight and the playback.
            let attempt = trajectory.duration() + 5.0;
            let budget = seconds_to_samples(if plan.playback_waits_for_flight {
                let rule = FlightRule::default();
                (attempt + rule.max_wait) * f64::from(rule.max_repeats + 1) + calibration_allowance
            } else {
                attempt + calibration_allowance
            });
            (
                Experiment::Playback(Playback::new(
                    trajectory,
                    measure,
                    start,
                    f64::from(rate),
                    plan.playback_waits_for_flight.then(FlightRule::default),
                )),
                budget,
            )
        }
    };
    let budget = match plan.duration_s {
        Some(d) => budget.min(seconds_to_samples(d)),
        None => budget,
    };
    Ok((
        experiment,
        RunSetup {
            model,
            model_text,
            insect,
            hardware,
            host,
            initial_pose,
            tunnel_speed: trim.speed,
            trim,
            sample_rate_hz: rate,
            sample_budget: budget,
            stream: spec.stream,
        },
    ))
}

/// What an operator asks of a running experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OperatorCommand {
    /// End the trial, return to trim and hold there.
    Hold,
    /// Let trials start again.
    Resume,
    /// End the session: return to rest, flush the log, exit.
    Stop,
}

impl OperatorCommand {
    pub fn code(self) -> u32 {
        match self {
            Self::Hold => 1,
            Self::Resume => 2,
            Self::Stop => 3,
        }
    }

    pub fn from_code(code: u32) -> Option<Self> {
        [Self::Hold, Self::Resume, Self::Stop]
            .into_iter()
            .find(|c| c.code() == code)
    }
}

/// One balance sample as the loop receives it, with the platform's state
/// at that instant.
#[derive(Clone, Copy, Debug)]
pub struct SampleInput<'a> {
    pub sample: u64,
    pub raw: &'a BalanceSample,
    /// The device sequence, widened over wraps.
    pub sequence: u64,
    pub host_receive_ns: u64,
    pub kinematics: PlatformKinematics,
    /// The flow the insect got: angle (rad), speed (m/s).
    pub achieved: (f64, f64),
    /// Not received: stands in for a lost sample under the gap policy.
    pub filled: bool,
}

/// Up to four events a sample can cause, without allocating.
#[derive(Clone, Copy, Debug, Default)]
pub struct Events {
    items: [Option<EventRecord>; 4],
}

impl Events {
    fn push(&mut self, event: EventRecord) {
        if let Some(slot) = self.items.iter_mut().find(|slot| slot.is_none()) {
            *slot = Some(event);
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = &EventRecord> {
        self.items.iter().flatten()
    }
}

/// What the loop did with one sample.
#[derive(Clone, Copy, Debug)]
pub struct SampleOutcome {
    pub command: PlatformCommand,
    /// The experiment is over; the driver stops.
    pub done: bool,
    pub record: SampleRecord,
    pub events: Events,
}

// One per run, owned by the loop thread: its size costs nothing, and a
// box would add an indirection to every sample.
#[allow(clippy::large_enum_variant)]
pub enum Experiment {
    ClosedLoop(ClosedLoop),
    Prescribed(Prescribed),
    Playback(Playback),
}

impl Experiment {
    /// The command in force before the first sample.
    pub fn command(&self) -> PlatformCommand {
        match self {
            Self::ClosedLoop(c) => c.session.command(),
            Self::Prescribed(p) => p.runner.command(),
            Self::Playback(p) => p.command,
        }
    }

    #[inline]
    pub fn on_sample(&mut self, input: &SampleInput<'_>) -> SampleOutcome {
        match self {
            Self::ClosedLoop(c) => c.on_sample(input),
            Self::Prescribed(p) => p.on_sample(input),
            Self::Playback(p) => p.on_sample(input),
        }
    }

    /// [`on_sample`](Self::on_sample), with its compute time in the
    /// record: what the live loop calls (replay has no use for the clock).
    #[inline]
    pub fn on_sample_timed(&mut self, input: &SampleInput<'_>) -> SampleOutcome {
        let started = crate::clock::monotonic_ns();
        let mut outcome = self.on_sample(input);
        outcome.record.compute_ns = crate::clock::monotonic_ns()
            .saturating_sub(started)
            .min(u64::from(u32::MAX)) as u32;
        outcome
    }

    /// Applies an event from outside the samples, as live or as logged.
    pub fn apply_external(&mut self, event: &EventRecord) {
        match (event.kind, event.detail) {
            (EventKind::Operator, EventDetail::Operator(command)) => match command {
                OperatorCommand::Stop => self.stop(),
                OperatorCommand::Hold => self.hold(true),
                OperatorCommand::Resume => self.hold(false),
            },
            (EventKind::LinkHold, EventDetail::Operator(command)) => {
                if let Self::ClosedLoop(c) = self {
                    c.session.hold_for_link(command == OperatorCommand::Hold);
                }
            }
            // A gap on the platform's link ends the trial, not the session.
            (EventKind::Fault { external: true }, EventDetail::TrialEnd(TrialEnd::LinkGap)) => {
                if let Self::ClosedLoop(c) = self {
                    c.session.end_trial(TrialEnd::LinkGap);
                }
            }
            (EventKind::Fault { external: true }, EventDetail::TrialEnd(reason)) => {
                self.stop_on_fault(reason)
            }
            _ => {}
        }
    }

    /// An operator's stop: the session ends, the platform comes to rest.
    pub fn stop(&mut self) {
        match self {
            Self::ClosedLoop(c) => c.session.stop(),
            Self::Prescribed(p) => p.measure.faulted = true,
            Self::Playback(p) => p.measure.faulted = true,
        }
    }

    /// An operator's hold (end the trial, return, wait) or its release.
    /// Only closed-loop trials hold; a protocol or playback runs on.
    pub fn hold(&mut self, held: bool) {
        if let Self::ClosedLoop(c) = self {
            c.session.hold(held);
        }
    }

    /// A fault from outside the samples: motion stops at once.
    pub fn stop_on_fault(&mut self, reason: TrialEnd) {
        match self {
            Self::ClosedLoop(c) => c.session.stop_on_fault(reason),
            Self::Prescribed(p) => p.measure.stop_on_fault(reason),
            Self::Playback(p) => p.measure.stop_on_fault(reason),
        }
    }

    /// The phase the session starts in, for live monitors: a closed
    /// loop's; an open-loop class's payload calibration when it has one
    /// (`None`: it runs from the first sample).
    pub fn starting_phase(&self) -> Option<Phase> {
        match self {
            Self::ClosedLoop(c) => Some(c.session.phase()),
            Self::Prescribed(Prescribed { measure, .. })
            | Self::Playback(Playback { measure, .. }) => measure
                .calibration
                .is_some()
                .then_some(Phase::Calibrating { hold: 0 }),
        }
    }

    /// How the session ended, from its state once the drive is over.
    pub fn end(&self) -> SessionEnd {
        let (cause, calibration) = match self {
            Self::ClosedLoop(c) => match c.session.phase() {
                Phase::Fault { .. } => (c.session.fault_cause(), c.session.payload_calibration()),
                _ => return SessionEnd::AsPlanned,
            },
            Self::Prescribed(Prescribed { measure, .. })
            | Self::Playback(Playback { measure, .. }) => {
                (measure.fault_cause, measure.payload_calibration)
            }
        };
        match (cause, calibration) {
            (Some(cause), _) => SessionEnd::Fault(cause),
            (None, Some(Err(_))) => SessionEnd::CalibrationFailed,
            (None, _) => SessionEnd::AsPlanned,
        }
    }
}

/// How a session ended: as planned (its trials, protocol, playback or
/// duration done, or an operator's stop), or stopped by a fault.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SessionEnd {
    AsPlanned,
    /// Motion stopped on this fault and the session ended.
    Fault(TrialEnd),
    /// The payload-calibration phase could not fit the payload.
    CalibrationFailed,
}

/// A record of sample `input` with the loop's common part filled in.
fn base_record(
    input: &SampleInput<'_>,
    forces: crate::model::LongitudinalForces,
    flight: FlightStatus,
    command: PlatformCommand,
) -> SampleRecord {
    SampleRecord {
        sample: input.sample,
        raw: *input.raw,
        sequence: input.sequence,
        filled: input.filled,
        host_receive_ns: input.host_receive_ns,
        feedback: input.kinematics,
        achieved: input.achieved,
        forces,
        flight,
        state: None,
        command,
        cueing_error: None,
        truth: None,
        compute_ns: 0,
        arrival_to_command_ns: 0,
    }
}

/// The warning a suspected bias jump logs; motion goes on.
fn bias_warning(sample: u64, jump: super::BiasJump) -> EventRecord {
    EventRecord {
        sample,
        kind: EventKind::Warning,
        detail: EventDetail::BiasJump(jump),
    }
}

/// An event when the flying flag changes.
fn flight_change(
    last: &mut Option<bool>,
    flight: &FlightStatus,
    sample: u64,
) -> Option<EventRecord> {
    let changed = *last != Some(flight.flying);
    *last = Some(flight.flying);
    changed.then_some(EventRecord {
        sample,
        kind: EventKind::Flight,
        detail: EventDetail::Flight {
            flying: flight.flying,
        },
    })
}

/// Class 3: the session of closed-loop trials.
pub struct ClosedLoop {
    pub session: Session,
    bias: BiasMonitor,
    /// The flow the equations asked for at the previous sample.
    desired: (f64, f64),
    previous_phase: Phase,
    last_flying: Option<bool>,
}

impl ClosedLoop {
    fn on_sample(&mut self, input: &SampleInput<'_>) -> SampleOutcome {
        let k = input.sample;
        let step = self
            .session
            .step(&input.raw.counts, input.raw.status, &input.kinematics);
        let mut events = Events::default();
        if let Some(e) = flight_change(&mut self.last_flying, &step.flight_status, k) {
            events.push(e);
        }
        let mut record = base_record(input, step.forces, step.flight_status, step.command);
        if let Some(jump) = self
            .bias
            .update(&step.forces, input.achieved, &step.flight_status)
        {
            events.push(bias_warning(k, jump));
        }
        match step.flight {
            Some((out, trial, since)) => {
                if since == k {
                    events.push(EventRecord {
                        sample: k,
                        kind: EventKind::TrialStart,
                        detail: EventDetail::Text("trial start"),
                    });
                }
                record.state = Some(StateRecord {
                    trial,
                    time: out.time,
                    state: out.state,
                    alpha: out.alpha,
                    speed: out.speed,
                    position: out.position,
                    inside_envelope: out.inside_envelope,
                    extrapolating: out.extrapolating,
                });
                // Cueing error: the flow the insect got against the flow
                // the equations asked for at this sample.
                record.cueing_error = Some((
                    input.achieved.0 - self.desired.0,
                    input.achieved.1 - self.desired.1,
                ));
                self.desired = (out.alpha, out.speed);
            }
            None => self.desired = (step.command.pose.pitch, step.command.tunnel_speed),
        }
        if std::mem::discriminant(&step.phase) != std::mem::discriminant(&self.previous_phase) {
            if matches!(self.previous_phase, Phase::Running { .. })
                && let Some(trial) = self.session.trials.last()
            {
                let fault = matches!(
                    trial.end,
                    TrialEnd::SensorFault | TrialEnd::NonFiniteMeasurement
                );
                events.push(EventRecord {
                    sample: k,
                    kind: if fault {
                        EventKind::Fault { external: false }
                    } else {
                        EventKind::TrialEnd
                    },
                    detail: EventDetail::TrialEnd(trial.end),
                });
            }
            if matches!(self.previous_phase, Phase::Calibrating { .. })
                && let Some(result) = self.session.payload_calibration()
            {
                events.push(EventRecord {
                    sample: k,
                    kind: match result {
                        Ok(_) => EventKind::Note,
                        Err(_) => EventKind::Fault { external: false },
                    },
                    detail: EventDetail::PayloadCalibration(result),
                });
            }
            // A sensor fault outside a trial (on a return, at rest) stops
            // motion as one inside does, and is logged as one.
            let fault_logged = events
                .iter()
                .any(|e| matches!(e.kind, EventKind::Fault { .. }));
            let sensor_fault = input.raw.status.any_saturated() || input.raw.status.adc_fault();
            if matches!(step.phase, Phase::Fault { .. }) && sensor_fault && !fault_logged {
                events.push(EventRecord {
                    sample: k,
                    kind: EventKind::Fault { external: false },
                    detail: EventDetail::TrialEnd(TrialEnd::SensorFault),
                });
            }
            events.push(EventRecord {
                sample: k,
                kind: EventKind::Phase,
                detail: EventDetail::Phase(step.phase),
            });
            if matches!(self.previous_phase, Phase::Calibrating { .. }) {
                // The calibration's bias replaces the one assumed so far.
                self.bias.restart();
            }
            self.previous_phase = step.phase;
        }
        SampleOutcome {
            command: step.command,
            done: matches!(step.phase, Phase::Done | Phase::Fault { .. }),
            record,
            events,
        }
    }
}

/// What the open-loop classes share: each sample's force measured and
/// flight tracked; a sensor fault stops the experiment. With a
/// payload-calibration phase, it runs first, the stages resting at the
/// experiment's start between its holds.
pub struct OpenLoopMeasure {
    core: LoopCore,
    detector: FlightDetector,
    bias: BiasMonitor,
    pub faulted: bool,
    /// The sample that ended the measurement on a sensor fault, and what
    /// the balance flagged in it.
    pub sensor_fault: Option<(u64, firmware_proto::SampleStatus)>,
    /// What stopped the measurement on a fault (`None`: no fault, an
    /// operator's stop, or a failed payload calibration).
    pub fault_cause: Option<TrialEnd>,
    last_flying: Option<bool>,
    calibration: Option<Box<PayloadCalibration>>,
    /// What the payload-calibration phase found, once it has finished.
    pub payload_calibration:
        Option<Result<crate::compensation::PayloadFit, crate::compensation::PayloadFitError>>,
}

impl OpenLoopMeasure {
    fn stop_on_fault(&mut self, reason: TrialEnd) {
        self.faulted = true;
        self.fault_cause.get_or_insert(reason);
    }

    /// The sample's outcome while the payload calibration lasts.
    fn while_calibrating(
        &mut self,
        input: &SampleInput<'_>,
        rest: &PlatformCommand,
    ) -> Option<SampleOutcome> {
        let mut events = Events::default();
        let command = self.calibrating(input, rest, &mut events)?;
        let record = self.measure(input, command, &mut events);
        Some(SampleOutcome {
            command,
            done: self.faulted,
            record,
            events,
        })
    }

    /// One sample of the payload-calibration phase while it lasts: the
    /// command that moves the stages through its holds (`rest` between
    /// and after them). `None` once it is over, or when there is none.
    fn calibrating(
        &mut self,
        input: &SampleInput<'_>,
        rest: &PlatformCommand,
        events: &mut Events,
    ) -> Option<PlatformCommand> {
        let calibration = self.calibration.as_mut()?;
        if input.sample == 0 {
            events.push(EventRecord {
                sample: 0,
                kind: EventKind::Phase,
                detail: EventDetail::Phase(Phase::Calibrating { hold: 0 }),
            });
        }
        // The last sample's flight status: a flapping insect spoils a hold.
        let flying = self.last_flying.unwrap_or(false);
        let raw = self.core.raw_wrench(&input.raw.counts);
        Some(match calibration.step(&raw, &input.kinematics, flying) {
            CalibrationProgress::Moving {
                pitch,
                velocity,
                acceleration,
            } => {
                let planned = PlatformPose { pitch, ..rest.pose };
                let command = PlatformCommand {
                    pose: self.core.cueing().drive_stages(
                        &planned,
                        (velocity, acceleration),
                        (0.0, 0.0),
                    ),
                    ..*rest
                };
                // The cueing's next step starts from the command sent.
                self.core.cueing_mut().follow(&command);
                command
            }
            CalibrationProgress::Done(result) => {
                self.calibration = None;
                self.payload_calibration = Some(result);
                events.push(EventRecord {
                    sample: input.sample,
                    kind: match result {
                        Ok(_) => EventKind::Note,
                        Err(_) => EventKind::Fault { external: false },
                    },
                    detail: EventDetail::PayloadCalibration(result),
                });
                match result {
                    Ok(fit) => {
                        self.core.apply_payload_fit(&fit);
                        self.bias.restart();
                        events.push(EventRecord {
                            sample: input.sample,
                            kind: EventKind::Phase,
                            detail: EventDetail::Phase(Phase::Armed),
                        });
                    }
                    Err(_) => self.faulted = true,
                }
                *rest
            }
        })
    }

    fn measure(
        &mut self,
        input: &SampleInput<'_>,
        command: PlatformCommand,
        events: &mut Events,
    ) -> SampleRecord {
        let forces = self.core.measure(&input.raw.counts, &input.kinematics);
        let flight = self.detector.update(forces.z);
        if let Some(e) = flight_change(&mut self.last_flying, &flight, input.sample) {
            events.push(e);
        }
        if let Some(jump) = self.bias.update(&forces, input.achieved, &flight) {
            events.push(bias_warning(input.sample, jump));
        }
        if !self.faulted && (input.raw.status.any_saturated() || input.raw.status.adc_fault()) {
            self.faulted = true;
            self.sensor_fault = Some((input.sample, input.raw.status));
            self.fault_cause.get_or_insert(TrialEnd::SensorFault);
            events.push(EventRecord {
                sample: input.sample,
                kind: EventKind::Fault { external: false },
                detail: EventDetail::TrialEnd(TrialEnd::SensorFault),
            });
        }
        base_record(input, forces, flight, command)
    }
}

/// Class 1: a prescribed protocol; segments are marked by events.
pub struct Prescribed {
    pub runner: ProtocolRunner,
    pub measure: OpenLoopMeasure,
    /// Where the stages rest before the protocol: trim.
    start: PlatformCommand,
}

impl Prescribed {
    fn on_sample(&mut self, input: &SampleInput<'_>) -> SampleOutcome {
        if let Some(outcome) = self.measure.while_calibrating(input, &self.start) {
            self.runner.wait();
            return outcome;
        }
        let mut events = Events::default();
        // This sample's flight verdict decides the segment at this sample.
        let mut record = self
            .measure
            .measure(input, self.runner.command(), &mut events);
        let (_, command, change) = self.runner.step(record.flight.flying);
        record.command = command;
        if let Some(change) = change {
            events.push(self.segment_event(input.sample, change));
        }
        SampleOutcome {
            command,
            done: self.runner.done() || self.measure.faulted,
            record,
            events,
        }
    }

    /// The log's event for what became of a segment at sample `k`.
    fn segment_event(&self, k: u64, change: SegmentChange) -> EventRecord {
        let segments = &self.runner.protocol().segments;
        let at = |index: usize, sample: u64, mark: SegmentMark| {
            let (alpha, speed) = segments
                .get(index)
                .map_or((f64::NAN, f64::NAN), |s| (s.alpha, s.speed));
            EventRecord {
                sample,
                kind: EventKind::Segment,
                detail: EventDetail::Segment {
                    index: index as u32,
                    mark,
                    alpha,
                    speed,
                },
            }
        };
        match change {
            SegmentChange::Started(index) => at(index, k, SegmentMark::Start),
            // Stamped with the first sample after it, so [start, end) are
            // its samples.
            SegmentChange::Ended {
                index,
                first_sample,
                samples,
            } => at(index, first_sample + samples, SegmentMark::End),
            SegmentChange::Interrupted { index, repeat, .. } => {
                at(index, k, SegmentMark::Interrupted { repeat })
            }
            SegmentChange::Lost { index, why } => at(index, k, SegmentMark::Lost(why)),
        }
    }
}

/// Class 2: a recorded flow played back, open loop. Like a protocol's
/// segment, it starts on steady flight, and one that flight interrupts
/// is played again from its start (a plan from before this waited for
/// nothing: `wait` is `None`, and its logs replay as they ran).
pub struct Playback {
    pub trajectory: FlowTrajectory,
    pub measure: OpenLoopMeasure,
    /// First sample of the playback, once the stage reached its start
    /// (and, waiting for flight, the insect flew steadily there).
    pub started: Option<u64>,
    /// How it ended: played whole, lost, or neither (the run ended first).
    pub outcome: Option<PlaybackOutcome>,
    /// Attempts that flight interrupted.
    pub interrupted: u32,
    wait: Option<FlightRule>,
    stage: PlaybackStage,
    /// The first sample of the flight under way, while waiting.
    flying_since: Option<u64>,
    command: PlatformCommand,
    /// The approach to the trajectory's start: rate and acceleration
    /// limited.
    pitch_ramp: Ramp,
    rate: f64,
}

/// How a playback ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PlaybackOutcome {
    /// Played whole, from `first_sample` for `samples`.
    Played {
        first_sample: u64,
        samples: u64,
    },
    Lost(SegmentLoss),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum PlaybackStage {
    /// To the trajectory's start, at limited rates.
    Approaching,
    /// At its start, for steady flight, since this sample.
    Waiting {
        since: u64,
    },
    Playing {
        start: u64,
    },
}

impl Playback {
    fn new(
        trajectory: FlowTrajectory,
        measure: OpenLoopMeasure,
        start: PlatformCommand,
        rate: f64,
        wait: Option<FlightRule>,
    ) -> Self {
        Self {
            trajectory,
            measure,
            started: None,
            outcome: None,
            interrupted: 0,
            wait,
            stage: PlaybackStage::Approaching,
            flying_since: None,
            command: start,
            pitch_ramp: Ramp::default(),
            rate,
        }
    }

    fn on_sample(&mut self, input: &SampleInput<'_>) -> SampleOutcome {
        let k = input.sample;
        if let Some(outcome) = self.measure.while_calibrating(input, &self.command) {
            return outcome;
        }
        let mut events = Events::default();
        let record = self.measure.measure(input, self.command, &mut events);
        if self.measure.faulted {
            return SampleOutcome {
                command: self.command,
                done: true,
                record,
                events,
            };
        }
        let flying = record.flight.flying;
        if flying {
            self.flying_since.get_or_insert(k);
        } else {
            self.flying_since = None;
        }
        let (alpha0, speed0) = self
            .trajectory
            .at(0.0)
            .unwrap_or((self.command.pose.pitch, self.command.tunnel_speed));
        let mark = |sample: u64, mark: SegmentMark| EventRecord {
            sample,
            kind: EventKind::Segment,
            detail: EventDetail::Segment {
                index: 0,
                mark,
                alpha: alpha0,
                speed: speed0,
            },
        };
        match self.stage {
            PlaybackStage::Approaching => {
                let dt = 1.0 / self.rate;
                self.command.pose.pitch = self.pitch_ramp.step(
                    self.command.pose.pitch,
                    alpha0,
                    20f64.to_radians(),
                    500f64.to_radians(),
                    dt,
                );
                self.command.tunnel_speed = step_toward(self.command.tunnel_speed, speed0, 0.5, dt);
                if self.command.pose.pitch == alpha0 && self.command.tunnel_speed == speed0 {
                    self.stage = PlaybackStage::Waiting { since: k + 1 };
                }
            }
            PlaybackStage::Waiting { .. } | PlaybackStage::Playing { .. } => {}
        }
        // Arrived at the start: a plan that waits for nothing starts at
        // the next sample, as it always did.
        match self.stage {
            PlaybackStage::Approaching => {}
            PlaybackStage::Waiting { since } => {
                let steady = self.wait.is_none_or(|rule| {
                    let needed = (rule.steady_flight * self.rate).round().max(1.0) as u64;
                    self.flying_since.is_some_and(|f| k + 1 - f >= needed)
                });
                if steady {
                    self.stage = PlaybackStage::Playing { start: k + 1 };
                    self.started = Some(k + 1);
                    events.push(mark(k + 1, SegmentMark::Start));
                } else if let Some(rule) = self.wait
                    && (k + 1 - since) as f64 >= rule.max_wait * self.rate
                {
                    self.outcome = Some(PlaybackOutcome::Lost(SegmentLoss::NoFlight));
                    events.push(mark(k, SegmentMark::Lost(SegmentLoss::NoFlight)));
                }
            }
            PlaybackStage::Playing { start } => {
                if self.wait.is_some() && !flying {
                    // The attempt is void: back to the start, to wait again.
                    let repeat = self.interrupted;
                    self.interrupted += 1;
                    events.push(mark(k, SegmentMark::Interrupted { repeat }));
                    let rule = self.wait.unwrap_or_default();
                    if self.interrupted > rule.max_repeats {
                        self.outcome = Some(PlaybackOutcome::Lost(SegmentLoss::Interrupted));
                        events.push(mark(k, SegmentMark::Lost(SegmentLoss::Interrupted)));
                    } else {
                        self.stage = PlaybackStage::Approaching;
                    }
                } else {
                    match self.trajectory.at((k + 1 - start) as f64 / self.rate) {
                        Some((alpha, speed)) => {
                            self.command.pose.pitch = alpha;
                            self.command.tunnel_speed = speed;
                        }
                        None => {
                            let samples = k + 1 - start;
                            self.outcome = Some(PlaybackOutcome::Played {
                                first_sample: start,
                                samples,
                            });
                            // Old plans marked only the start.
                            if self.wait.is_some() {
                                events.push(mark(start + samples, SegmentMark::End));
                            }
                        }
                    }
                }
            }
        }
        SampleOutcome {
            command: self.command,
            done: self.outcome.is_some(),
            record: SampleRecord {
                command: self.command,
                ..record
            },
            events,
        }
    }
}
