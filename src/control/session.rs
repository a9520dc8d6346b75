//! A closed-loop run as a sequence of trials (issue: the controller).
//!
//! Each trial starts trimmed at the model's forward-flight equilibrium and
//! runs the loop core until the state leaves the envelope or the trial's
//! time limit. The platform then returns to the trim pose at a limited
//! rate and rests before the next trial. Like the core, a session is a
//! pure function of its samples: no clocks, no I/O.

use firmware_proto::SampleStatus;
use serde::{Deserialize, Serialize};

use super::calibration::{CalibrationProgress, PayloadCalibration};
use super::{
    FlightDetector, FlightDetectorConfig, FlightStatus, LoopCore, LoopOutput, PlatformCommand,
    Ramp, step_toward,
};
use crate::compensation::{PayloadFit, PayloadFitError, PlatformKinematics};
use crate::stages::PlatformPose;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SessionConfig {
    pub trials: u32,
    /// Longest trial, s.
    pub trial_time_limit: f64,
    /// Rest between trials once back at the trim pose, s.
    pub rest_time: f64,
    /// Return rates to the trim pose: pitch (rad/s) and tunnel (m/s per s).
    pub return_pitch_rate: f64,
    /// Pitch acceleration allowed on the way back, rad/s².
    pub return_pitch_acceleration: f64,
    pub return_speed_rate: f64,
    pub first_trial: FirstTrial,
}

/// When the first trial starts, on a session without a payload calibration
/// (one with it starts the first trial on steady flight after it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FirstTrial {
    /// Once the flight detector has seen steady flight, at a wing beat's
    /// start: nothing moves the insect before it flies.
    #[default]
    OnSteadyFlight,
    /// At the first sample, the insect taken to fly from there: a trial
    /// that lines up with `tether sim` from the same state and wing-beat
    /// phase. If no flight follows within the detector's hold-off, the
    /// trial ends as stopped flying.
    AtFirstSample,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrialEnd {
    LeftEnvelope,
    TimeLimit,
    NonFiniteMeasurement,
    /// The insect stopped flying: hold, return, and wait for flight.
    StoppedFlying,
    /// A saturated channel or the ADC fault flag: motion stops at once and
    /// the session ends in fault.
    SensorFault,
    /// No sample within the stream watchdog: motion stops at once.
    StreamStall,
    /// More samples lost in a row than the gap policy fills.
    StreamGap,
    /// Too few good samples per sample due (a CRC storm, a failing link).
    StreamDegraded,
    /// The platform reported a drive fault or its heartbeat stopped.
    PlatformFault,
    /// The log could not keep up or could not write: motion stops, since
    /// a gap in the data ruins the experiment.
    LogLost,
    /// An operator's stop.
    Operator,
    /// Setpoints lost on the platform's link for longer than its latch
    /// rides out: the stages stood while the flight moved on, so the
    /// trial no longer moved the insect as it would fly. Return and rest,
    /// as for an envelope exit.
    LinkGap,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrialSummary {
    pub index: u32,
    pub first_sample: u64,
    pub duration: f64,
    pub end: TrialEnd,
    /// Ranges over the trial: alpha (rad) and U (m/s).
    pub alpha_range: (f64, f64),
    pub speed_range: (f64, f64),
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Phase {
    /// The payload-calibration phase: holds at pitch angles, the insect
    /// not flying (`hold` is the one under way).
    Calibrating {
        hold: u32,
    },
    /// Calibrated and at rest at trim: the first trial waits for flight.
    Armed,
    Running {
        trial: u32,
        since: u64,
    },
    /// Ramping back to the trim pose, then resting until `rest_until`.
    Returning {
        trial: u32,
    },
    Resting {
        trial: u32,
        until: u64,
    },
    Done,
    /// Stopped at once on a fault; the command is frozen.
    Fault {
        sample: u64,
    },
}

/// What a session did with one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SessionStep {
    pub phase: Phase,
    pub command: PlatformCommand,
    /// The insect's force at this sample, body axes, as measured.
    pub forces: crate::model::LongitudinalForces,
    /// The loop's output when a trial was running, with the trial's index
    /// and first sample.
    pub flight: Option<(LoopOutput, u32, u64)>,
    pub flight_status: FlightStatus,
}

/// The most trial summaries a session keeps (an hour of short trials is a
/// few thousand; reserving for a `--trials` of 10^8 would lock gigabytes).
pub const MAX_TRIAL_SUMMARIES: usize = 1 << 16;

/// How close to trim the fan's modelled speed must be before a trial, m/s.
const FAN_TOLERANCE: f64 = 0.005;

/// How long the insect must have flown before a trial starts, s. (Flight
/// assumed from the first sample, [`FirstTrial::AtFirstSample`], counts
/// as steady.)
const STEADY_FLIGHT_S: f64 = 0.5;

/// The time a return's pitch acceleration takes to swing by its limit,
/// s: the command's lead extrapolates the plan's acceleration over the
/// delay (h²/2 + 1/ωn², about 1.2e-5 s² at a 4 ms latch), so a jump of
/// the limit in one sample would step the command by 30 mrad.
const RETURN_JERK_TIME: f64 = 0.002;

fn rate_hz(sample_interval: f64) -> u32 {
    (1.0 / sample_interval).round() as u32
}

pub struct Session {
    core: LoopCore,
    config: SessionConfig,
    dt: f64,
    trim: PlatformCommand,
    phase: Phase,
    command: PlatformCommand,
    sample: u64,
    current: Option<TrialSummary>,
    detector: FlightDetector,
    /// The commanded pitch rate, rad/s: where a return starts from.
    pitch_velocity: f64,
    /// The return's pitch acceleration, rad/s², changed a little a sample:
    /// the commands lead the plan by the stages' delay and the latch's,
    /// extrapolating its acceleration, so a step in it is a command step.
    pitch_acceleration: f64,
    /// The surge's return, from its velocity when the trial ended.
    surge_ramp: Ramp,
    /// Where a return has the stages (their commands lead this).
    planned: PlatformPose,
    /// Boxed: it is large, and only the first seconds of a session use it.
    calibration: Option<Box<PayloadCalibration>>,
    /// The sample since which the insect has flown without a break.
    flying_since: Option<u64>,
    steady_flight_samples: u64,
    payload_calibration: Option<Result<PayloadFit, PayloadFitError>>,
    /// What stopped the session in [`Phase::Fault`], where a trigger
    /// stopped it (a failed payload calibration leaves it `None`).
    fault_cause: Option<TrialEnd>,
    /// An operator's hold: no trial starts while it lasts.
    held: bool,
    /// The link's own hold, until it keeps up: no trial starts while it
    /// lasts either, and an operator's hold outlives its release.
    held_for_link: bool,
    /// Every trial's summary, up to [`MAX_TRIAL_SUMMARIES`]: reserved up
    /// front, so the loop never allocates for it.
    pub trials: Vec<TrialSummary>,
    /// Trials past that bound: counted, their summaries not kept.
    pub trials_not_kept: u64,
}

impl Session {
    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    pub fn new(core: LoopCore, config: SessionConfig) -> Self {
        let trim = core.initial_command();
        let dt = core.sample_interval();
        let rate_hz = rate_hz(dt);
        // Flight is assumed only for a trial that starts at once.
        let detector = match config.first_trial {
            FirstTrial::AtFirstSample if config.trials > 0 => {
                FlightDetector::assuming_flight(FlightDetectorConfig::default(), rate_hz)
            }
            _ => FlightDetector::new(FlightDetectorConfig::default(), rate_hz),
        };
        let phase = match config.first_trial {
            _ if config.trials == 0 => Phase::Done,
            FirstTrial::OnSteadyFlight => Phase::Armed,
            FirstTrial::AtFirstSample => Phase::Running { trial: 0, since: 0 },
        };
        Self {
            core,
            config,
            dt,
            trim,
            phase,
            command: trim,
            sample: 0,
            current: None,
            pitch_velocity: 0.0,
            pitch_acceleration: 0.0,
            surge_ramp: Ramp::default(),
            planned: trim.pose,
            calibration: None,
            flying_since: None,
            steady_flight_samples: (STEADY_FLIGHT_S / dt).round() as u64,
            payload_calibration: None,
            fault_cause: None,
            held: false,
            held_for_link: false,
            detector,
            trials: Vec::with_capacity((config.trials as usize).min(MAX_TRIAL_SUMMARIES)),
            trials_not_kept: 0,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The session starts with the payload-calibration phase: the balance's
    /// bias and the payload's mass and centre of mass come from it. It
    /// needs the insect still, so flight is not assumed, whatever
    /// [`FirstTrial`] says: the first trial starts on steady flight after.
    pub fn with_payload_calibration(mut self, calibration: PayloadCalibration) -> Self {
        if self.phase != Phase::Done {
            self.phase = Phase::Calibrating { hold: 0 };
            self.detector = FlightDetector::new(FlightDetectorConfig::default(), rate_hz(self.dt));
        }
        self.calibration = Some(Box::new(calibration));
        self
    }

    /// What stopped the session, when a fault did: the trigger, or `None`
    /// for a payload calibration that failed (see
    /// [`payload_calibration`](Self::payload_calibration)).
    pub fn fault_cause(&self) -> Option<TrialEnd> {
        self.fault_cause
    }

    /// What the payload-calibration phase found, once it has finished.
    pub fn payload_calibration(&self) -> Option<Result<PayloadFit, PayloadFitError>> {
        self.payload_calibration
    }

    /// A fault seen outside the samples (a stalled stream, a platform
    /// fault): motion stops at once, the command freezes, the session ends.
    pub fn stop_on_fault(&mut self, reason: TrialEnd) {
        if let Some(mut trial) = self.current.take() {
            trial.end = reason;
            self.record_trial(trial);
        }
        self.fault_cause.get_or_insert(reason);
        self.phase = Phase::Fault {
            sample: self.sample,
        };
    }

    /// An operator's stop: the trial in progress is recorded and the session
    /// ends; the caller brings the platform to rest.
    pub fn stop(&mut self) {
        if let Some(mut trial) = self.current.take() {
            trial.end = TrialEnd::Operator;
            self.record_trial(trial);
        }
        self.phase = Phase::Done;
    }

    /// An operator's hold: a running trial ends now (as an operator's),
    /// the platform returns to trim and rests there until released.
    pub fn hold(&mut self, held: bool) {
        self.held = held;
        if held {
            self.end_trial(TrialEnd::Operator);
        }
    }

    /// The link's hold until it keeps up (a closed loop over a
    /// free-running link): no trial starts while it lasts.
    pub fn hold_for_link(&mut self, held: bool) {
        self.held_for_link = held;
        if held {
            self.end_trial(TrialEnd::LinkGap);
        }
    }

    /// Ends the trial under way for `reason`, found outside the samples:
    /// the stages return to trim and rest, and the next trial follows.
    pub fn end_trial(&mut self, reason: TrialEnd) {
        if let Phase::Running { trial, .. } = self.phase {
            match self.current.take() {
                Some(mut summary) => {
                    summary.end = reason;
                    self.record_trial(summary);
                }
                // The first trial had not begun: it waits, and keeps its
                // number.
                None if trial == 0 => {
                    self.phase = Phase::Armed;
                    return;
                }
                None => {}
            }
            self.start_return();
            self.phase = Phase::Returning { trial };
        }
    }

    pub fn is_held(&self) -> bool {
        self.held || self.held_for_link
    }

    /// The command before any sample: the trim pose.
    pub fn command(&self) -> PlatformCommand {
        self.command
    }

    pub fn step(
        &mut self,
        counts: &[i32; 6],
        status: SampleStatus,
        kinematics: &PlatformKinematics,
    ) -> SessionStep {
        let k = self.sample;
        self.sample += 1;
        let mut flight = None;
        let forces = self.core.measure(counts, kinematics);
        let flight_status = self.detector.update(forces.z);
        let sensor_fault = status.any_saturated() || status.adc_fault();
        let mut cued = false;
        // A trial starts only on steady flight: not on the first beats of
        // a bout.
        if !flight_status.flying {
            self.flying_since = None;
        } else if self.flying_since.is_none() {
            self.flying_since = Some(k);
        }
        // ... and at a wing beat's start, where Z is at its mean: the trim
        // state's rates are then near their means too, so the stages start
        // moving without an impulse (an ideal stage would take one, and
        // the balance would clip it).
        let steady_flight = flight_status.beat_start
            && self
                .flying_since
                .is_some_and(|since| since == 0 || k - since >= self.steady_flight_samples);
        // A trial may start: the insect flies steadily, no hold, and the
        // stages (the fan is slow) are at rest at trim.
        let ready_for_trial = steady_flight
            && !self.is_held()
            && self
                .core
                .cueing()
                .fan_settled_at(self.trim.tunnel_speed, FAN_TOLERANCE);
        match self.phase {
            Phase::Calibrating { .. } => {
                self.calibrate(k, counts, kinematics, flight_status.flying)
            }
            Phase::Armed => {
                if ready_for_trial {
                    self.core.reset();
                    self.phase = Phase::Running {
                        trial: 0,
                        since: k + 1,
                    };
                }
            }
            Phase::Running { trial, since } => {
                let out = self.core.step_measured(forces);
                let summary = self.current.get_or_insert(TrialSummary {
                    index: trial,
                    first_sample: since,
                    duration: 0.0,
                    end: TrialEnd::TimeLimit,
                    alpha_range: (out.alpha, out.alpha),
                    speed_range: (out.speed, out.speed),
                });
                summary.duration = (k + 1 - since) as f64 * self.dt;
                summary.alpha_range = (
                    summary.alpha_range.0.min(out.alpha),
                    summary.alpha_range.1.max(out.alpha),
                );
                summary.speed_range = (
                    summary.speed_range.0.min(out.speed),
                    summary.speed_range.1.max(out.speed),
                );
                let end = if sensor_fault {
                    Some(TrialEnd::SensorFault)
                } else if out.rejected_non_finite {
                    Some(TrialEnd::NonFiniteMeasurement)
                } else if !flight_status.flying {
                    Some(TrialEnd::StoppedFlying)
                } else if !out.inside_envelope {
                    Some(TrialEnd::LeftEnvelope)
                } else if summary.duration >= self.config.trial_time_limit {
                    Some(TrialEnd::TimeLimit)
                } else {
                    None
                };
                if let Some(end) = end {
                    summary.end = end;
                    if let Some(done) = self.current.take() {
                        self.record_trial(done);
                    }
                    // The reaction: on a sensor fault or a non-finite
                    // value, stop at once (the command freezes). Otherwise
                    // this sample's command stands, and from the next the
                    // stages brake from the motion it continues and ramp
                    // home: a state outside the envelope moves the insect
                    // no further than the one sample it took to see it.
                    if matches!(end, TrialEnd::SensorFault | TrialEnd::NonFiniteMeasurement) {
                        self.fault_cause.get_or_insert(end);
                        self.phase = Phase::Fault { sample: k };
                    } else {
                        self.command = out.command;
                        cued = true;
                        self.start_return();
                        self.phase = Phase::Returning { trial };
                    }
                } else {
                    self.command = out.command;
                    cued = true;
                }
                flight = Some((out, trial, since));
            }
            Phase::Returning { trial } => {
                if self.ramp_to_trim() {
                    let until = k + (self.config.rest_time / self.dt).round() as u64;
                    self.phase = Phase::Resting { trial, until };
                }
            }
            Phase::Resting { trial, until } => {
                if k >= until && ready_for_trial {
                    if trial + 1 >= self.config.trials {
                        self.phase = Phase::Done;
                    } else {
                        self.core.reset();
                        self.phase = Phase::Running {
                            trial: trial + 1,
                            since: k + 1,
                        };
                    }
                }
            }
            Phase::Done | Phase::Fault { .. } => {}
        }
        if sensor_fault && !matches!(self.phase, Phase::Fault { .. } | Phase::Done) {
            self.fault_cause.get_or_insert(TrialEnd::SensorFault);
            self.phase = Phase::Fault { sample: k };
        }
        if !cued {
            self.core.cueing_mut().follow(&self.command);
        }
        SessionStep {
            phase: self.phase,
            command: self.command,
            forces,
            flight,
            flight_status,
        }
    }

    /// One sample of the payload-calibration phase.
    fn calibrate(
        &mut self,
        k: u64,
        counts: &[i32; 6],
        kinematics: &PlatformKinematics,
        flying: bool,
    ) {
        let Some(calibration) = &mut self.calibration else {
            self.phase = Phase::Armed;
            return;
        };
        match calibration.step(&self.core.raw_wrench(counts), kinematics, flying) {
            CalibrationProgress::Moving {
                pitch,
                velocity,
                acceleration,
            } => {
                self.planned = PlatformPose {
                    pitch,
                    ..self.trim.pose
                };
                self.command = PlatformCommand {
                    pose: self.core.cueing().drive_stages(
                        &self.planned,
                        (velocity, acceleration),
                        (0.0, 0.0),
                    ),
                    ..self.trim
                };
                self.phase = Phase::Calibrating {
                    hold: calibration.hold_index() as u32,
                };
            }
            CalibrationProgress::Done(result) => {
                self.payload_calibration = Some(result);
                self.command = self.trim;
                self.phase = match result {
                    Ok(fit) => {
                        self.core.apply_payload_fit(&fit);
                        Phase::Armed
                    }
                    Err(_) => Phase::Fault { sample: k },
                };
            }
        }
    }

    fn record_trial(&mut self, trial: TrialSummary) {
        if self.trials.len() < self.trials.capacity() {
            self.trials.push(trial);
        } else {
            self.trials_not_kept += 1;
        }
    }

    /// A return begins from where the stages were planned to be and how
    /// they were planned to move (their commands lead that), the fan's
    /// command from where the fan is. The trial's pitch acceleration is
    /// taken only within the return's own limit: a trial can end at
    /// several times it (8,600 rad/s² against 2,500, seen after a link
    /// gap), and turning that round at the return's jerk first ran the
    /// plan away at 50 rad/s into the stage's end stop, which the balance
    /// felt at full scale. The command's step limit spreads the cut over
    /// a sample or two.
    fn start_return(&mut self) {
        let motion = self.core.cueing().planned_motion();
        let a_max = self.config.return_pitch_acceleration;
        self.pitch_velocity = motion.pitch_rate;
        // (max and min, not clamp: a value that is not a number must not
        // panic the loop.)
        self.pitch_acceleration = motion.pitch_acceleration.max(-a_max).min(a_max);
        self.surge_ramp.velocity = motion.surge_velocity;
        self.planned = PlatformPose {
            pitch: motion.pitch,
            surge: motion.surge,
            heave: self.command.pose.heave,
        };
        self.command.tunnel_speed = motion.fan_speed;
    }

    /// The pitch acceleration that stops the return within the stage's
    /// stroke, where its own limit `a_max` would not: a trial can end
    /// fast near an end of it. Up to half the stage's acceleration limit
    /// (as the cueing brakes the surge), from a margin of a hundredth of
    /// the stroke and of the time the return's jerk takes to reach it (a
    /// wider margin braked sooner and harder: 6,600 rad/s² from 22 rad/s
    /// at 31°, which the balance felt at full scale with the insect's
    /// load).
    /// `None` where `a_max` brakes in time, or the stage is ideal.
    fn stroke_braking(&self, velocity: f64, a_max: f64) -> Option<f64> {
        let stage = self.core.cueing().config().pitch?;
        let margin = 0.01 * (stage.position_max - stage.position_min);
        let room = if velocity > 0.0 {
            stage.position_max - margin - self.planned.pitch
        } else {
            self.planned.pitch - (stage.position_min + margin)
        } - velocity.abs() * RETURN_JERK_TIME;
        let needed = velocity * velocity / (2.0 * room.max(1e-9));
        (needed > a_max).then(|| -velocity.signum() * needed.min(0.5 * stage.acceleration_limit))
    }

    /// Moves the command one sample toward the trim pose at the return
    /// rates; `true` once there.
    fn ramp_to_trim(&mut self) -> bool {
        // Pitch: a critically damped approach from the stage's present
        // velocity, within the return rate and acceleration, so the stage
        // never stops dead (an ideal stage would, with an inertial impulse
        // the balance clips).
        const RETURN_NATURAL_FREQUENCY: f64 = 30.0;
        const RETURN_SURGE_RATE: f64 = 0.05;
        const RETURN_SURGE_ACCELERATION: f64 = 10.0;
        let wn = RETURN_NATURAL_FREQUENCY;
        let a_max = self.config.return_pitch_acceleration;
        let error = self.trim.pose.pitch - self.planned.pitch;
        // Within the acceleration limit, and within the return rate by the
        // next sample where the limit allows it: above the rate (a trial
        // can end at 20 rad/s) the stage brakes into it, and at the rate it
        // stays there. Switching between braking and the approach instead
        // chattered, one sample of full acceleration among braking ones,
        // and the servo's inverse made each a command spike.
        let rate = self.config.return_pitch_rate;
        let v = self.pitch_velocity;
        let approach = wn * wn * error - 2.0 * wn * v;
        let mut wanted = approach
            .max((-rate - v) / self.dt)
            .min((rate - v) / self.dt)
            .clamp(-a_max, a_max);
        let mut a_limit = a_max;
        if let Some(braking) = self.stroke_braking(v, a_max) {
            wanted = braking;
            a_limit = braking.abs();
        }
        // From the trial's own acceleration at the exit (within the
        // limit), changed by at most the limit per RETURN_JERK_TIME.
        let jerk_step = a_limit / RETURN_JERK_TIME * self.dt;
        let accel = self.pitch_acceleration
            + (wanted - self.pitch_acceleration).clamp(-jerk_step, jerk_step);
        self.pitch_acceleration = accel;
        self.pitch_velocity += accel * self.dt;
        let mut pitch = self.planned.pitch + self.pitch_velocity * self.dt;
        if error.abs() < 1e-7 && self.pitch_velocity.abs() < 1e-5 {
            pitch = self.trim.pose.pitch;
            self.pitch_velocity = 0.0;
            self.pitch_acceleration = 0.0;
        }
        let dt = self.dt;
        let surge_velocity = self.surge_ramp.velocity;
        self.planned = PlatformPose {
            pitch,
            surge: self.surge_ramp.step(
                self.planned.surge,
                self.trim.pose.surge,
                RETURN_SURGE_RATE,
                RETURN_SURGE_ACCELERATION,
                dt,
            ),
            heave: step_toward(self.planned.heave, self.trim.pose.heave, 0.05, dt),
        };
        // The stages are driven through the cueing's model of them, as in
        // a trial: a return's commands lead its plan as a trial's did.
        let surge_acceleration = (self.surge_ramp.velocity - surge_velocity) / dt;
        let c = &mut self.command;
        c.pose = self.core.cueing().drive_stages(
            &self.planned,
            (self.pitch_velocity, accel),
            (self.surge_ramp.velocity, surge_acceleration),
        );
        c.tunnel_speed = step_toward(
            c.tunnel_speed,
            self.trim.tunnel_speed,
            self.config.return_speed_rate,
            dt,
        );
        c.horizon_theta = self.trim.horizon_theta;
        c.pose == self.trim.pose && c.tunnel_speed == self.trim.tunnel_speed
    }
}
