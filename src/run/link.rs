//! The loop over a link, as a core with no I/O: what the host decides for
//! each batch of balance samples a device on its own clock delivers.
//!
//! A sample's route from the wire to the platform runs through here: the
//! sequence widened over wraps and placed on the device's clock, lost
//! samples filled under the gap policy, the stages' motion estimated
//! through the platform's latch as the host models it, the experiment
//! stepped, and each command either sent (when it reaches the platform in
//! time for its tick) or withheld and bridged. The watchdogs (stream
//! silence, platform heartbeat and fault) and the closed loop's hold until
//! the link keeps up are decided here too. The caller owns the devices
//! and the clock: it reads the balance, passes the time in, and hands the
//! platform over for the commands to go out on, so a test drives this
//! core with a fake clock and fake devices, sample for sample.

use std::time::Duration;

use firmware_proto::latch::{LineRule, StageSetpoint};
use firmware_proto::{BalanceSample, DriveState};

use crate::balance::{GapFiller, ReceivedSample, StreamVerdict, extend_sequence_32};
use crate::clock::{ArrivalRate, SampleClock};
use crate::compensation::PlatformKinematics;
use crate::control::{
    DivergenceReport, EventDetail, EventKind, EventRecord, Experiment, LogRecord,
    ModelAgainstFeedback, OperatorCommand, Phase, PlatformCommand, RunSetup, SampleInput,
    SampleOutcome, SetpointBridge, SetpointLatch, StageEstimate, TrialEnd, stage_setpoint,
};
use crate::log::LogSink;
use crate::platform::{Platform, PlatformError, PlatformStatus};

use super::csp::{CspCycles, CspTargets};
use super::trim_move::TrimMove;
use crate::stages::PlatformPose;

/// How long without a new platform heartbeat before motion stops, s,
/// counted in balance samples: 25 beats of a 100 Hz heartbeat, the
/// consumer time the rig's CiA 402 drives are given. The platform's port
/// is its own path through the kernel; under load its frames were seen
/// to trail the balance's by up to 27 ms (three beats, the old window),
/// and this machine's stalls reach 140 ms.
pub const HEARTBEAT_WATCHDOG_S: f64 = 0.25;

/// How long a setpoint may take from the host's write to the platform's
/// latch, beyond the balance sample's own delay to the host (which the
/// device clock already counts): a frame's time on a 3 Mbaud line, a
/// reader's wake-up at the platform, and the host's next sends.
pub const SETPOINT_TRANSIT_NS: u64 = 300_000;

/// The share of the balance's range (as the payload's inertial load) a
/// setpoint may spend catching the plan after withheld ticks: above the
/// NLTP flight's own pitch acceleration (about a third), so the catch-up
/// ends in flight, and short of the range with the insect's own load on
/// top.
pub const CATCH_UP_ACCELERATION_SHARE: f64 = 0.5;

/// How far a free-running balance's rate, as its least-delayed samples
/// arrive, may be off the configured one before a firmware-proto run
/// stops: 25 times the drift the device clock follows
/// ([`SampleClock::CREEP`]), and far above a crystal's error, so only a
/// device that does not keep its rate is stopped. Off by more, the host
/// places the platform's ticks, and so every setpoint, on a clock the
/// device is not on, and the flight is integrated on k / rate for a rate
/// that is not the samples'.
pub const RATE_STOP_SHARE: f64 = 0.005;

/// How much of the run the rate is measured over before it is held to
/// [`RATE_STOP_SHARE`], s.
pub const RATE_CHECK_SPAN_S: f64 = 2.0;

/// How long a free-running link must keep up before a closed loop may fly
/// on it, s.
pub const LINK_SETTLE_S: f64 = 0.2;

/// How far the stage model may be from the platform's feedback on pitch
/// before the run stops, rad: far above the reference rig's agreement
/// (a thousandth of a milliradian), below a dropped setpoint's or a
/// stage that stopped obeying.
pub const DEFAULT_FEEDBACK_TOLERANCE_RAD: f64 = 0.02;

/// Below this on every axis (rad, m) the stage stands at trim already, to
/// the f32 its feedback carries: no move.
const AT_TRIM: f64 = 1e-6;

/// What kind of link the loop runs over.
#[derive(Clone, Copy, Debug)]
pub struct LinkKind {
    /// The device makes its next sample only after the command for the
    /// last: each command goes out at once.
    pub lockstep: bool,
    /// Silence on the balance stream for longer than this stops motion.
    pub stream_watchdog: Duration,
    /// The platform keeps `firmware_proto::latch`'s rule (a late setpoint
    /// dropped, a missed tick continued); a CiA 402 drive does not.
    pub drops_late: bool,
    /// The platform's feedback names the balance sample it was made at.
    pub on_sample_clock: bool,
    /// The platform reports its lifecycle state in its heartbeat
    /// (firmware-proto): one that is not Enabled while the host flies
    /// stops the run.
    pub lifecycle: bool,
    /// The most the stage model may differ from the platform's feedback
    /// on pitch before the run stops, rad.
    pub feedback_tolerance_rad: f64,
}

impl LinkKind {
    /// The link to `platform`, whose properties it reads.
    pub fn of(platform: &dyn Platform, lockstep: bool, stream_watchdog: Duration) -> Self {
        Self {
            lockstep,
            stream_watchdog,
            drops_late: platform.drops_late_setpoints(),
            on_sample_clock: platform.reports_on_sample_clock(),
            lifecycle: platform.has_lifecycle(),
            feedback_tolerance_rad: DEFAULT_FEEDBACK_TOLERANCE_RAD,
        }
    }
}

/// Why the loop over a link stopped before its sample budget ran out.
/// Each stop that is a fault has been applied to the experiment and
/// logged as an event at the sample it was decided at.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkStop {
    /// The experiment ended as planned.
    Done,
    /// The operator stopped the run.
    Operator,
    /// No balance sample for `silent` after `samples` samples.
    StreamStall { samples: u64, silent: Duration },
    /// `missing` samples lost after sequence `after`, more than the gap
    /// policy fills.
    StreamGap { after: u64, missing: u64 },
    /// Only `good` of `due` samples came good before sequence `until`.
    StreamDegraded { until: u64, good: u64, due: u64 },
    /// The balance's samples came at `measured_hz` over `span_s` of the
    /// run, off the configured rate by more than [`RATE_STOP_SHARE`].
    BalanceOffRate {
        samples: u64,
        measured_hz: f64,
        configured_hz: u32,
        span_s: f64,
    },
    /// The log refused a record and motion was stopped.
    LogLost { samples: u64 },
    /// The platform reported a fault (its code, and its text where the
    /// protocol says more).
    PlatformFault {
        samples: u64,
        code: u16,
        text: Option<String>,
    },
    /// No new platform heartbeat for `window_samples` samples.
    HeartbeatLost { samples: u64, window_samples: u64 },
    /// The platform reports `state` while the host flies (or moves it).
    PlatformNotEnabled { samples: u64, state: DriveState },
    /// The stage model and the platform's feedback disagree beyond the
    /// bound at sample `sequence` (pitch, rad).
    StageOffModel {
        sequence: u64,
        modelled: f64,
        reported: f64,
        tolerance: f64,
    },
}

/// What happened at one batch, beyond its samples.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchStep {
    /// Set when the loop must end.
    pub stop: Option<LinkStop>,
    /// The closed loop held until the link kept up was released at this
    /// sample.
    pub released_at: Option<u64>,
}

/// What a run over a link did, for its summary and the log's metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct LinkReport {
    /// Samples the loop took in, filled ones included.
    pub samples: u64,
    pub lockstep: bool,
    /// The closed loop's hold was never released: samples on end the link
    /// kept up at the end.
    pub never_released: Option<u64>,
    pub withheld: u64,
    pub bridged: u64,
    pub link_gap_trials: u64,
    /// The balance's rate as its samples arrived, Hz.
    pub arrival_rate_hz: Option<f64>,
    pub csp_cycles: Option<CspCycles>,
    pub against_feedback: DivergenceReport,
    /// The slow move to trim before the loop flew: from where, how long,
    /// and the sample sequence flight began at.
    pub trim_move: Option<TrimMoveReport>,
}

/// The move to trim as it went.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrimMoveReport {
    pub plan: TrimMove,
    /// Sequences of its first sample and of the first the loop flew.
    pub first: u64,
    pub flight_from: Option<u64>,
}

/// The loop over a link's state: everything the old closure kept in
/// locals, now in one place a test can drive.
pub struct LinkCore {
    limit: u64,
    kind: LinkKind,
    latency: u32,
    stage: StageEstimate,
    latch: SetpointLatch<StageSetpoint>,
    drive_latch: CspTargets,
    device_clock: SampleClock,
    /// The balance's rate as its least-delayed samples arrive.
    arrival_rate: ArrivalRate,
    bridge: SetpointBridge,
    withheld: u64,
    /// Whether the last setpoint due was withheld, and whether the last
    /// feedback compared was off the model: each run of either is logged
    /// once, as a warning at its first sample.
    withholding: bool,
    off_model: bool,
    link_gap_trials: u64,
    settle_samples: u64,
    transit_ticks: f64,
    /// Samples on end the link has kept up, while a closed loop is held.
    in_time_streak: Option<u64>,
    /// Commands computed but not yet sent: (sequence widened, sequence as
    /// sent, command).
    unsent: Vec<(u64, u32, PlatformCommand)>,
    pending: Vec<SampleOutcome>,
    k: u64,
    sequence: Option<u64>,
    gaps: GapFiller,
    fills: Vec<(u64, BalanceSample, f64)>,
    stage_steps: Vec<(PlatformKinematics, (f64, f64))>,
    last_kinematics: PlatformKinematics,
    last_sample_ns: u64,
    /// (counter, device tick it was first seen at)
    last_heartbeat: (u32, u64),
    against_feedback: ModelAgainstFeedback,
    last_feedback: Option<u32>,
    heartbeat_watchdog_samples: u64,
    log_stopped: bool,
    /// Set while the stages move to trim from where they stood.
    moving: Option<TrimMove>,
    trim_move: Option<TrimMoveReport>,
    tunnel_speed: f64,
    rate: u32,
    /// The last sequence the move stepped the stage model at.
    last_modelled: Option<u64>,
    /// The last feedback frame held against the bound.
    last_compared: Option<u64>,
    /// (the last sample's receive time, the decoder's rejections counted
    /// at the first silent poll after it)
    rejected_at_silence: Option<(u64, u64)>,
    /// Silence with frames rejected for this long is a storm (none where
    /// the gap policy asks for no good fraction).
    storm_window: Option<Duration>,
}

impl LinkCore {
    /// A link for `experiment` as `setup` describes it, started at
    /// `now_ns`, the stages standing at `start_pose` by their feedback
    /// (`None`: taken to stand at trim). A stage away from trim is moved
    /// there slowly before the experiment takes its first sample. A
    /// closed loop over a free-running link begins held: the hold is
    /// applied and logged here.
    pub fn start(
        experiment: &mut Experiment,
        setup: &RunSetup,
        kind: LinkKind,
        start_pose: Option<PlatformPose>,
        sink: &mut LogSink,
        now_ns: u64,
    ) -> Self {
        let rate = setup.sample_rate_hz;
        let host = &setup.host;
        let latency = host.setpoint_latency_samples;
        let line_rule = if kind.drops_late {
            LineRule::platform(latency, rate)
        } else {
            LineRule::hold_after(0)
        };
        let trim = experiment.command();
        let moving = start_pose.filter(|pose| {
            let (from, to) = (pose_array(pose), pose_array(&trim.pose));
            (0..3).any(|axis| (from[axis] - to[axis]).abs() > AT_TRIM)
        });
        let stands_at = moving.unwrap_or(setup.initial_pose);
        let initial = stage_setpoint(&PlatformCommand {
            pose: stands_at,
            ..trim
        });
        // What goes out after withheld ticks catches the plan from where
        // the latch left the stages, within a share of the balance's range.
        let bridge = SetpointBridge::new(
            &experiment.command(),
            host.acceleration_at_full_scale()
                .map(|a| CATCH_UP_ACCELERATION_SHARE * a),
            1.0 / f64::from(rate),
            line_rule,
        );
        let most_filled = (setup.stream.max_gap_s * f64::from(rate)) as usize + 1;
        let moving = moving.map(|from| TrimMove::within_limits(from, trim.pose, host));
        // A closed loop over a free-running link is held, as an operator
        // would hold it, until the link keeps up: samples arrive soon
        // enough for their setpoints to make their ticks, for
        // LINK_SETTLE_S on end. A start-up's backlog and its first stalls
        // then cost waiting, not a trial. The hold and its release are
        // logged, so replay re-applies them. A CiA 402 drive waits too: it
        // takes a late target at its next SYNC, but the backlog's targets
        // are withheld all the same (their SYNCs have passed).
        let in_time_streak =
            (!kind.lockstep && matches!(experiment, Experiment::ClosedLoop(_))).then_some(0);
        let core = Self {
            limit: setup.sample_budget,
            kind,
            latency,
            stage: StageEstimate::new(
                &host.stages,
                host.pitch_stage.as_ref(),
                1.0 / f64::from(rate),
                stands_at,
                setup.tunnel_speed,
            ),
            latch: SetpointLatch::new(latency, line_rule, initial),
            drive_latch: CspTargets::new(initial),
            device_clock: SampleClock::new(rate),
            arrival_rate: ArrivalRate::new(rate),
            bridge,
            withheld: 0,
            withholding: false,
            off_model: false,
            link_gap_trials: 0,
            settle_samples: (LINK_SETTLE_S * f64::from(rate)) as u64,
            transit_ticks: SETPOINT_TRANSIT_NS as f64 * f64::from(rate) / 1e9,
            in_time_streak,
            unsent: Vec::with_capacity(4096),
            pending: Vec::with_capacity(4096),
            k: 0,
            sequence: None,
            gaps: GapFiller::new(&setup.stream, rate),
            fills: Vec::with_capacity(most_filled),
            stage_steps: Vec::with_capacity(most_filled + 1),
            last_kinematics: PlatformKinematics::default(),
            last_sample_ns: now_ns,
            last_heartbeat: (u32::MAX, 0),
            against_feedback: ModelAgainstFeedback::default(),
            last_feedback: None,
            heartbeat_watchdog_samples: (HEARTBEAT_WATCHDOG_S * f64::from(rate)) as u64,
            log_stopped: false,
            moving,
            trim_move: None,
            tunnel_speed: setup.tunnel_speed,
            rate,
            last_modelled: None,
            last_compared: None,
            rejected_at_silence: None,
            storm_window: (setup.stream.min_good_fraction > 0.0)
                .then(|| Duration::from_secs_f64(setup.stream.good_fraction_window_s)),
        };
        if core.in_time_streak.is_some() {
            external(
                sink,
                experiment,
                0,
                EventKind::LinkHold,
                EventDetail::Operator(OperatorCommand::Hold),
            );
        }
        core
    }

    /// Samples taken in so far, filled ones included: the next sample's
    /// index on the loop's clock.
    pub fn samples(&self) -> u64 {
        self.k
    }

    /// Whether the sample budget is spent.
    pub fn budget_spent(&self) -> bool {
        self.k >= self.limit
    }

    /// Whether the closed loop is still held until the link keeps up.
    pub fn held_for_link(&self) -> bool {
        self.in_time_streak.is_some()
    }

    /// A poll that brought no sample, at `now_ns`, the balance's decoder
    /// having rejected `rejected_frames` frames in all: the stream
    /// watchdog. In lockstep the next sample comes straight after our
    /// command, so silence means the device or its link has failed.
    ///
    /// Silence while frames keep failing their checks is a storm: with no
    /// good frame for the gap policy's window, the stream is below any
    /// good fraction, and the stop is decided now, not when the storm
    /// ends (its samples, lost, would have shown it only then).
    pub fn on_silence(
        &mut self,
        experiment: &mut Experiment,
        sink: &mut LogSink,
        now_ns: u64,
        rejected_frames: u64,
    ) -> Option<LinkStop> {
        let silent = Duration::from_nanos(now_ns.saturating_sub(self.last_sample_ns));
        // The rejections counted at the first silent poll after a sample.
        let since = *self
            .rejected_at_silence
            .get_or_insert((self.last_sample_ns, rejected_frames));
        if since.0 != self.last_sample_ns {
            self.rejected_at_silence = Some((self.last_sample_ns, rejected_frames));
        } else if let Some(window) = self.storm_window
            && silent >= window
            && rejected_frames > since.1
        {
            self.fault(experiment, sink, TrialEnd::StreamDegraded);
            let due = (window.as_secs_f64() * f64::from(self.rate)) as u64;
            return Some(LinkStop::StreamDegraded {
                until: self.sequence.map_or(due, |s| s + due),
                good: 0,
                due,
            });
        }
        (silent > self.kind.stream_watchdog).then(|| {
            self.fault(experiment, sink, TrialEnd::StreamStall);
            LinkStop::StreamStall {
                samples: self.k,
                silent: self.kind.stream_watchdog,
            }
        })
    }

    /// A batch of samples as the balance delivered them, in order. Each
    /// is stepped (lost ones before it filled), its command sent at once
    /// in lockstep or, free-running, after the batch if still in time for
    /// its tick. `now` reads the host's clock; every record is logged.
    pub fn on_batch(
        &mut self,
        experiment: &mut Experiment,
        batch: &[ReceivedSample],
        platform: &mut dyn Platform,
        sink: &mut LogSink,
        now: &dyn Fn() -> u64,
    ) -> Result<BatchStep, PlatformError> {
        let mut step = BatchStep::default();
        if batch.is_empty() {
            return Ok(step);
        }
        self.last_sample_ns = now();
        self.pending.clear();
        let mut done = false;
        'samples: for received in batch {
            let wide = extend_sequence_32(self.sequence, received.sample.sequence);
            self.sequence = Some(wide);
            self.device_clock.observe(wide, received.host_receive_ns);
            self.arrival_rate.observe(wide, received.host_receive_ns);
            if let (Some(streak), Some(tick)) = (
                &mut self.in_time_streak,
                self.device_clock.tick_at(received.host_receive_ns),
            ) {
                let behind = tick - wide as f64 + self.transit_ticks;
                *streak = if behind < f64::from(self.latency) {
                    *streak + 1
                } else {
                    0
                };
            }
            if self.moving.is_some() {
                if let Some(stop) =
                    self.move_to_trim(experiment, wide, received, platform, sink, now)?
                {
                    step.stop = Some(stop);
                    break 'samples;
                }
                continue;
            }
            // A stall the latch could not ride out: the stages have stood
            // on its hold since its line ended, while the trial's plan flew
            // on in samples not yet stepped. The trial ends at the first of
            // them, named for the link, and its return starts from the
            // plan a few ticks after the stages last followed it (stepped
            // on to the end of the backlog, it started from a flight the
            // insect never had, and ran to the end of the stroke).
            if self.kind.drops_late && !self.kind.lockstep && self.latch_ran_out(now()) {
                self.end_trial_on_link_gap(experiment, sink);
            }
            // Lost samples first, filled under the gap policy: the loop
            // runs on the sample clock. Their commands are never sent
            // (they would arrive late); the stages meanwhile ran on the
            // last one sent.
            self.fills.clear();
            let fills = &mut self.fills;
            if let Err(verdict) = self.gaps.admit(wide, &received.sample, &mut |s, f, at| {
                fills.push((s, f, at))
            }) {
                let (end, stop) = match verdict {
                    StreamVerdict::GapTooLong { after, missing } => {
                        (TrialEnd::StreamGap, LinkStop::StreamGap { after, missing })
                    }
                    StreamVerdict::TooFewGood { until, good, due } => (
                        TrialEnd::StreamDegraded,
                        LinkStop::StreamDegraded { until, good, due },
                    ),
                };
                self.fault(experiment, sink, end);
                step.stop = Some(stop);
                break 'samples;
            }
            // The stages through the gap and at this sample, each under
            // the command the platform's latch had in force for it.
            self.stage_steps.clear();
            let sequences = self
                .fills
                .iter()
                .map(|(s, ..)| *s)
                .chain(std::iter::once(wide));
            for sequence in sequences {
                let setpoint = self.latch.in_force_at(sequence);
                self.stage_steps
                    .push(self.stage.apply(setpoint.position, setpoint.tunnel_m_per_s));
            }
            let (after, _) = self.stage_steps[self.fills.len()];
            for i in 0..=self.fills.len() {
                let (wide, raw, gap_fraction) = match self.fills.get(i) {
                    Some((s, f, at)) => (*s, *f, Some(*at)),
                    None => (wide, received.sample, None),
                };
                let (stage_kinematics, achieved) = self.stage_steps[i];
                self.against_feedback.modelled(wide, stage_kinematics.pitch);
                let filled = gap_fraction.is_some();
                let kinematics = match gap_fraction {
                    Some(at) => {
                        self.gaps
                            .fill()
                            .compensation_kinematics(&self.last_kinematics, &after, at)
                    }
                    None => {
                        self.last_kinematics = stage_kinematics;
                        stage_kinematics
                    }
                };
                let input = SampleInput {
                    sample: self.k,
                    raw: &raw,
                    sequence: wide,
                    host_receive_ns: received.host_receive_ns,
                    kinematics,
                    achieved,
                    filled,
                };
                let outcome = experiment.on_sample_timed(&input);
                if !filled {
                    if self.kind.lockstep {
                        let delivery =
                            platform.command(received.sample.sequence, &outcome.command)?;
                        self.drive_latch.took(
                            &mut self.latch,
                            delivery,
                            (wide, wide),
                            &outcome.command,
                            (&self.device_clock, now()),
                        );
                    } else {
                        self.unsent
                            .push((wide, received.sample.sequence, outcome.command));
                    }
                }
                self.pending.push(outcome);
                self.k += 1;
                if outcome.done {
                    done = true;
                    break 'samples;
                }
            }
        }
        self.send_in_time(experiment, platform, sink, now)?;
        if self
            .in_time_streak
            .is_some_and(|streak| streak >= self.settle_samples)
        {
            self.in_time_streak = None;
            step.released_at = Some(self.k);
            external(
                sink,
                experiment,
                self.k,
                EventKind::LinkHold,
                EventDetail::Operator(OperatorCommand::Resume),
            );
        }
        if step.stop.is_none() {
            step.stop = self.off_rate(experiment, sink);
        }
        let sent = now();
        for i in 0..self.pending.len() {
            let mut outcome = self.pending[i];
            outcome.record.arrival_to_command_ns =
                sent.saturating_sub(outcome.record.host_receive_ns).max(1);
            self.log_outcome(sink, experiment, &outcome);
        }
        if self.log_stopped {
            step.stop = Some(LinkStop::LogLost { samples: self.k });
        } else if step.stop.is_none() && done {
            step.stop = Some(LinkStop::Done);
        }
        Ok(step)
    }

    /// A firmware-proto platform's balance measured off its rate: the
    /// stop, decided at the current sample.
    fn off_rate(&mut self, experiment: &mut Experiment, sink: &mut LogSink) -> Option<LinkStop> {
        if !self.kind.drops_late || self.kind.lockstep {
            return None;
        }
        let (measured_hz, span_s) = self.arrival_rate.rate_hz()?;
        let off = measured_hz / f64::from(self.rate) - 1.0;
        (span_s >= RATE_CHECK_SPAN_S && off.abs() > RATE_STOP_SHARE).then(|| {
            self.fault(experiment, sink, TrialEnd::StreamDegraded);
            LinkStop::BalanceOffRate {
                samples: self.k,
                measured_hz,
                configured_hz: self.rate,
                span_s,
            }
        })
    }

    /// The latch held the stages through a gap: a closed-loop trial under
    /// way ends at the current sample as LINK GAP, counted.
    fn end_trial_on_link_gap(&mut self, experiment: &mut Experiment, sink: &mut LogSink) {
        if let Experiment::ClosedLoop(closed) = &*experiment
            && matches!(closed.session.phase(), Phase::Running { .. })
        {
            self.link_gap_trials += 1;
            self.fault(experiment, sink, TrialEnd::LinkGap);
        }
    }

    /// Whether, at host time `now_ns`, the platform's latch has run past
    /// the line it continues after the last setpoint sent: it holds the
    /// stages there.
    fn latch_ran_out(&self, now_ns: u64) -> bool {
        self.device_clock
            .tick_at(now_ns + SETPOINT_TRANSIT_NS)
            .is_some_and(|tick| {
                let line = self.bridge.line_rule().extrapolation_ticks;
                tick > (self.bridge.last_due() + u64::from(line)) as f64
            })
    }

    /// One sample of the slow move to trim: the experiment takes no
    /// sample yet. The stages' model follows the setpoints the latch put
    /// in force, so it stands where the platform does when flight begins.
    fn move_to_trim(
        &mut self,
        experiment: &mut Experiment,
        wide: u64,
        received: &ReceivedSample,
        platform: &mut dyn Platform,
        sink: &mut LogSink,
        now: &dyn Fn() -> u64,
    ) -> Result<Option<LinkStop>, PlatformError> {
        let Some(plan) = self.moving else {
            return Ok(None);
        };
        let report = self.trim_move.get_or_insert(TrimMoveReport {
            plan,
            first: wide,
            flight_from: None,
        });
        let first = report.first;
        // The model steps every tick, those lost on the link included.
        let from = self.last_modelled.map_or(wide, |last| last + 1);
        for sequence in from..=wide {
            let in_force = *self.latch.in_force_at(sequence);
            let (kinematics, _) = self.stage.apply(in_force.position, in_force.tunnel_m_per_s);
            self.against_feedback.modelled(sequence, kinematics.pitch);
            self.last_kinematics = kinematics;
        }
        self.last_modelled = Some(wide);
        let t = (wide - first) as f64 / f64::from(self.rate);
        let command = PlatformCommand {
            pose: plan.at(t),
            tunnel_speed: self.tunnel_speed,
            ..experiment.command()
        };
        let due = wide + u64::from(self.latency);
        let in_time = self.kind.lockstep
            || self
                .device_clock
                .tick_at(now() + SETPOINT_TRANSIT_NS)
                .is_none_or(|tick| (due as f64) > tick);
        if in_time {
            platform.command(received.sample.sequence, &command)?;
            self.latch.sent(wide, stage_setpoint(&command));
            self.bridge.sent_directly(due, &command);
        }
        if plan.finished(t) {
            self.moving = None;
            report.flight_from = Some(wide + 1);
            sink.add_metadata(
                "trim_move",
                [
                    ("from_pitch_rad".to_string(), plan.from[0].to_string()),
                    ("from_surge_m".to_string(), plan.from[1].to_string()),
                    ("from_heave_m".to_string(), plan.from[2].to_string()),
                    ("duration_s".to_string(), plan.duration_s.to_string()),
                    ("first_sequence".to_string(), first.to_string()),
                    ("flight_from_sequence".to_string(), (wide + 1).to_string()),
                ]
                .into(),
            );
        }
        Ok(None)
    }

    /// Free-running: every command still in time for its tick goes out,
    /// in order, so the stages see what the cueing planned. One that would
    /// reach the platform after its tick (a catch-up after a stall) is
    /// withheld: a firmware-proto platform would drop it, and the model
    /// continues the line as the platform does. Its tick is judged on the
    /// device's clock, placed from the earliest arrivals; a CiA 402 drive,
    /// which takes a late target at its next SYNC, gets every command
    /// whose tick no sample has passed.
    fn send_in_time(
        &mut self,
        experiment: &mut Experiment,
        platform: &mut dyn Platform,
        sink: &mut LogSink,
        now: &dyn Fn() -> u64,
    ) -> Result<(), PlatformError> {
        let newest = self.unsent.last().map(|(wide, ..)| *wide);
        for i in 0..self.unsent.len() {
            let (wide, sequence, command) = self.unsent[i];
            let due = wide + u64::from(self.latency);
            let in_time = if self.kind.drops_late {
                let arrives = now() + SETPOINT_TRANSIT_NS;
                self.device_clock
                    .tick_at(arrives)
                    .is_none_or(|tick| (due as f64) > tick)
            } else {
                newest.is_some_and(|n| due > n)
            };
            if in_time {
                let gaps_before = self.bridge.gaps_beyond_extrapolation();
                let sent = self.bridge.send(due, &command);
                let delivery = platform.command(sequence, &sent)?;
                let newest = newest.unwrap_or(wide);
                self.drive_latch.took(
                    &mut self.latch,
                    delivery,
                    (wide, newest),
                    &sent,
                    (&self.device_clock, now()),
                );
                // A firmware-proto latch held the stages through that gap:
                // a trial under way no longer moves the insect as it would
                // fly, so it ends.
                if self.kind.drops_late && self.bridge.gaps_beyond_extrapolation() > gaps_before {
                    self.end_trial_on_link_gap(experiment, sink);
                }
                self.withholding = false;
            } else {
                self.bridge.withheld(&command);
                self.withheld += 1;
                self.in_time_streak = self.in_time_streak.map(|_| 0);
                if !self.withholding {
                    warn(sink, self.k, WITHHELD);
                }
                self.withholding = true;
            }
        }
        self.unsent.clear();
        Ok(())
    }

    /// What the platform reported since the last batch: its feedback held
    /// against the model, and the platform watchdog (a fault, or a
    /// heartbeat that stops, stops motion). `fault_text` decodes a fault
    /// where the platform's protocol says more than a code.
    pub fn on_platform_status(
        &mut self,
        experiment: &mut Experiment,
        status: &PlatformStatus,
        fault_text: Option<String>,
        sink: &mut LogSink,
    ) -> Option<LinkStop> {
        if let Some(feedback) = status.feedback
            && self.last_feedback != Some(feedback.sequence)
        {
            self.last_feedback = Some(feedback.sequence);
            let at = if self.kind.on_sample_clock {
                Some(extend_sequence_32(self.sequence, feedback.sequence))
            } else {
                self.drive_latch.reported_at(feedback.sequence)
            };
            if let Some(at) = at {
                self.against_feedback
                    .reported(at, f64::from(feedback.position[0]));
            }
        }
        if let Some(compared) = self.against_feedback.latest()
            && self.last_compared != Some(compared.sequence)
        {
            self.last_compared = Some(compared.sequence);
            let off = compared.difference();
            let beyond = compared.off_model();
            if beyond && !self.off_model {
                warn(sink, self.k, OFF_MODEL);
            }
            self.off_model = beyond;
            // Held to the bound where the platform runs the wire protocol's
            // latch on the balance's ticks. A CiA 402 drive's report is
            // placed through its SYNCs, and a balance off its rate (the
            // VM's runs at two thirds of it) moves that model by more.
            if self.kind.lifecycle && (off > self.kind.feedback_tolerance_rad || off.is_nan()) {
                self.fault(experiment, sink, TrialEnd::PlatformFault);
                return Some(LinkStop::StageOffModel {
                    sequence: compared.sequence,
                    modelled: compared.modelled,
                    reported: compared.reported,
                    tolerance: self.kind.feedback_tolerance_rad,
                });
            }
        }
        let k = self.k;
        // Counted in device ticks, which go on through the move to trim.
        let tick = self.sequence.unwrap_or(0);
        if let Some(heartbeat) = status.heartbeat {
            if heartbeat.counter != self.last_heartbeat.0 {
                self.last_heartbeat = (heartbeat.counter, tick);
            }
            if self.kind.lifecycle
                && !matches!(heartbeat.state, DriveState::Enabled | DriveState::Fault)
            {
                self.fault(experiment, sink, TrialEnd::PlatformFault);
                return Some(LinkStop::PlatformNotEnabled {
                    samples: k,
                    state: heartbeat.state,
                });
            }
            if heartbeat.state == DriveState::Fault {
                let code = heartbeat.fault_code;
                // The log keeps the decoded cause beside the event.
                sink.add_metadata(
                    "platform_fault",
                    [
                        ("sample".to_string(), k.to_string()),
                        ("code".to_string(), format!("{code:#06x}")),
                        ("text".to_string(), fault_text.clone().unwrap_or_default()),
                    ]
                    .into(),
                );
                self.fault(experiment, sink, TrialEnd::PlatformFault);
                return Some(LinkStop::PlatformFault {
                    samples: k,
                    code,
                    text: fault_text,
                });
            }
        }
        if tick.saturating_sub(self.last_heartbeat.1) > self.heartbeat_watchdog_samples {
            self.fault(experiment, sink, TrialEnd::PlatformFault);
            return Some(LinkStop::HeartbeatLost {
                samples: k,
                window_samples: self.heartbeat_watchdog_samples,
            });
        }
        None
    }

    /// The operator's command at the next sample, applied and logged;
    /// whether it ends the run.
    pub fn obey(
        &mut self,
        experiment: &mut Experiment,
        command: OperatorCommand,
        sink: &mut LogSink,
    ) -> bool {
        external(
            sink,
            experiment,
            self.k,
            EventKind::Operator,
            EventDetail::Operator(command),
        );
        command == OperatorCommand::Stop
    }

    /// What the run over the link did.
    pub fn report(&self) -> LinkReport {
        LinkReport {
            samples: self.k,
            lockstep: self.kind.lockstep,
            never_released: self.in_time_streak,
            withheld: self.withheld,
            bridged: self.bridge.bridged(),
            link_gap_trials: self.link_gap_trials,
            arrival_rate_hz: (!self.kind.lockstep)
                .then(|| {
                    self.arrival_rate
                        .rate_hz()
                        .map(|(hz, _)| hz)
                        .or_else(|| self.device_clock.arrival_rate_hz())
                })
                .flatten(),
            csp_cycles: self.drive_latch.cycles,
            against_feedback: self.against_feedback.report(),
            trim_move: self.trim_move,
        }
    }

    /// A fault decided at the current sample, applied and logged there.
    fn fault(&mut self, experiment: &mut Experiment, sink: &mut LogSink, end: TrialEnd) {
        external(
            sink,
            experiment,
            self.k,
            EventKind::Fault { external: true },
            EventDetail::TrialEnd(end),
        );
    }

    /// Queues an outcome's record and events; a log that must stop the
    /// experiment stops it (motion halts at once).
    fn log_outcome(
        &mut self,
        sink: &mut LogSink,
        experiment: &mut Experiment,
        outcome: &SampleOutcome,
    ) {
        self.log_stopped |= log_outcome(sink, experiment, outcome, self.log_stopped);
    }
}

fn pose_array(pose: &PlatformPose) -> [f64; 3] {
    [pose.pitch, pose.surge, pose.heave]
}

/// Queues an outcome's record and events; a log that must stop the
/// experiment stops it (motion halts at once). Returns whether it did;
/// once `already_stopped`, it stops nothing more.
pub fn log_outcome(
    sink: &mut LogSink,
    experiment: &mut Experiment,
    outcome: &SampleOutcome,
    already_stopped: bool,
) -> bool {
    let mut trouble = sink.push(LogRecord::Sample(outcome.record)).err();
    for event in outcome.events.iter() {
        if let Err(t) = sink.push(LogRecord::event(*event)) {
            trouble = Some(t);
        }
    }
    match trouble {
        Some(trouble) if !already_stopped => {
            let event = EventRecord {
                sample: outcome.record.sample + 1,
                kind: EventKind::Fault { external: true },
                detail: EventDetail::TrialEnd(trouble.trial_end()),
            };
            experiment.apply_external(&event);
            // The queue may be full; the writer logs the refusal count
            // anyway.
            let _ = sink.push(LogRecord::event(event));
            true
        }
        _ => false,
    }
}

/// The warning a run of withheld setpoints starts with, at the loop's
/// sample when the first was withheld. (Stamped with the device's
/// sequence instead, a warning put its log chunk out of time order: the
/// sequence runs ahead of the loop's samples by the move to trim.)
pub const WITHHELD: &str =
    "setpoints withheld from here: they would have reached the platform after their tick";

/// The warning a run of feedback off the model starts with, at the loop's
/// sample when the first came: the platform dropped a setpoint the host
/// sent in time (it came after its tick), and compensation was off by
/// the difference.
pub const OFF_MODEL: &str =
    "the platform's stages left the host's model from here: a setpoint it dropped";

/// A warning of the link's in the log: it stops nothing.
fn warn(sink: &mut LogSink, sample: u64, text: &'static str) {
    let _ = sink.push(LogRecord::event(EventRecord {
        sample,
        kind: EventKind::Warning,
        detail: EventDetail::Text(text),
    }));
}

/// An event from outside the samples, applied and logged.
pub fn external(
    sink: &mut LogSink,
    experiment: &mut Experiment,
    sample: u64,
    kind: EventKind,
    detail: EventDetail,
) {
    let event = EventRecord {
        sample,
        kind,
        detail,
    };
    experiment.apply_external(&event);
    let _ = sink.push(LogRecord::event(event));
}
