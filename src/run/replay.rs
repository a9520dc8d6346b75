//! Replay: the loop re-run on a log's own samples.
//!
//! The experiment is rebuilt from the plan, config and model the log
//! carries and fed each logged raw sample with the platform motion and
//! flow logged beside it; operator commands and external faults are
//! re-applied at the samples they struck. Every state and command must
//! then equal the logged ones bit for bit: the loop is a pure function of
//! its samples, and this is the check that it stays one.

use std::path::PathBuf;

use firmware_proto::{BalanceSample, SampleStatus};

use crate::compensation::PlatformKinematics;
use crate::control::{
    EventDetail, EventKind, EventRecord, Experiment, ExperimentInputs, ExperimentPlan,
    OperatorCommand, PlatformCommand, SampleInput, StateRecord, build_experiment,
};
use crate::log::reader::RawMessage;
use crate::log::schema as pb;
use crate::log::writer::trial_end_from_code;
use crate::log::{LogContents, LogReadError, topics};

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Log(#[from] LogReadError),
    #[error("{path}: {problem}")]
    Inputs { path: PathBuf, problem: String },
    #[error("sample {sample}: {problem}")]
    BadSample { sample: u64, problem: String },
    #[error(
        "sample {sample} is missing from the log (the next is {next}): refused by a full queue or lost, so the run cannot be replayed past it"
    )]
    Missing { sample: u64, next: u64 },
    #[error("MISMATCH at sample {sample}: {what}")]
    Mismatch { sample: u64, what: String },
}

/// The inputs a log carries, as `tether run` logged them.
pub fn inputs_from_log(log: &LogContents) -> Result<ExperimentInputs, ReplayError> {
    let inputs = |problem: String| ReplayError::Inputs {
        path: log.path.clone(),
        problem,
    };
    let text = |name: &str| -> Result<Option<String>, ReplayError> {
        log.attachment(name)
            .map(|a| {
                String::from_utf8(a.data.clone())
                    .map_err(|_| inputs(format!("attachment {name} is not UTF-8")))
            })
            .transpose()
    };
    let required = |name: &str| -> Result<String, ReplayError> {
        text(name)?.ok_or_else(|| {
            inputs(format!(
                "no attachment {name}; was the log written by tether run?"
            ))
        })
    };
    let plan_text = required("plan.toml")?;
    let plan: ExperimentPlan =
        toml::from_str(&plan_text).map_err(|e| inputs(format!("attachment plan.toml: {e}")))?;
    Ok(ExperimentInputs {
        plan,
        config_text: required("rig-config.toml")?,
        config_name: format!("{} (attachment rig-config.toml)", log.path.display()),
        model_text: Some(required("model.toml")?),
        flight_model_text: text("flight-model.toml")?,
        protocol_text: text("protocol.toml")?,
        playback_text: text("playback.csv")?,
    })
}

/// One logged sample as the loop received it, and what the live loop made
/// of it.
pub struct LoggedSample {
    pub sample: u64,
    pub raw: pb::RawSample,
    pub feedback: pb::PlatformFeedback,
    pub state: Option<pb::State>,
    pub command: pb::PlatformCommand,
    /// The external events (operator commands, injected faults) that
    /// struck just before it.
    pub external: Vec<EventRecord>,
}

/// What replay found.
#[derive(Debug, Default)]
pub struct ReplayReport {
    pub samples: u64,
    pub states: u64,
    pub commands: u64,
    pub external_events: u64,
}

/// The balance sample and platform state a logged sample gave the loop.
fn decoded(
    raw: &pb::RawSample,
    feedback: &pb::PlatformFeedback,
) -> Result<(BalanceSample, PlatformKinematics, (f64, f64)), ReplayError> {
    let bad = |problem: String| ReplayError::BadSample {
        sample: raw.sample,
        problem,
    };
    let counts = raw.counts();
    let status =
        u8::try_from(raw.status).map_err(|_| bad(format!("status {} out of range", raw.status)))?;
    let sample = BalanceSample {
        // The wire's 32 bits of the widened sequence.
        sequence: raw.sequence as u32,
        device_time_us: raw.device_time_us,
        counts,
        status: SampleStatus(status),
    };
    let kinematics = PlatformKinematics {
        pitch: feedback.pitch_rad,
        pitch_rate: feedback.pitch_rate_rad_per_s,
        pitch_acceleration: feedback.pitch_acceleration_rad_per_s2,
        linear_acceleration: nalgebra::Vector3::new(
            feedback.acceleration_x_m_per_s2,
            feedback.acceleration_y_m_per_s2,
            feedback.acceleration_z_m_per_s2,
        ),
    };
    Ok((
        sample,
        kinematics,
        (feedback.achieved_alpha_rad, feedback.achieved_speed_m_per_s),
    ))
}

/// Runs one logged sample through the experiment.
pub fn replay_sample(
    experiment: &mut Experiment,
    raw: &pb::RawSample,
    feedback: &pb::PlatformFeedback,
) -> Result<crate::control::SampleOutcome, ReplayError> {
    let (balance_sample, kinematics, achieved) = decoded(raw, feedback)?;
    Ok(experiment.on_sample(&SampleInput {
        sample: raw.sample,
        raw: &balance_sample,
        sequence: raw.sequence,
        host_receive_ns: raw.host_receive_ns,
        kinematics,
        achieved,
        filled: raw.filled,
    }))
}

fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

/// The first field where a replayed state differs from the logged one.
fn state_mismatch(replayed: &StateRecord, logged: &pb::State) -> Option<String> {
    let fields = [
        ("time_s", replayed.time, logged.time_s),
        ("u", replayed.state[0], logged.u_m_per_s),
        ("w", replayed.state[1], logged.w_m_per_s),
        ("q", replayed.state[2], logged.q_rad_per_s),
        ("theta", replayed.state[3], logged.theta_rad),
        ("alpha", replayed.alpha, logged.alpha_rad),
        ("U", replayed.speed, logged.speed_m_per_s),
        ("x", replayed.position[0], logged.x_m),
        ("z", replayed.position[1], logged.z_m),
    ];
    if replayed.trial != logged.trial {
        return Some(format!("trial {} against {}", replayed.trial, logged.trial));
    }
    if replayed.inside_envelope != logged.inside_envelope
        || replayed.extrapolating != logged.extrapolating
    {
        return Some("envelope flags".to_string());
    }
    fields
        .iter()
        .find(|(_, a, b)| !same(*a, *b))
        .map(|(name, a, b)| format!("{name} {a:e} against logged {b:e}"))
}

fn command_mismatch(replayed: &PlatformCommand, logged: &pb::PlatformCommand) -> Option<String> {
    [
        ("pitch", replayed.pose.pitch, logged.pitch_rad),
        ("surge", replayed.pose.surge, logged.surge_m),
        ("heave", replayed.pose.heave, logged.heave_m),
        ("tunnel", replayed.tunnel_speed, logged.tunnel_m_per_s),
        ("horizon", replayed.horizon_theta, logged.horizon_theta_rad),
    ]
    .iter()
    .find(|(_, a, b)| !same(*a, *b))
    .map(|(name, a, b)| format!("command {name} {a:e} against logged {b:e}"))
}

/// An external event as logged, in the form the experiment applies.
fn external_event(e: &pb::Event) -> Option<EventRecord> {
    if !e.external {
        return None;
    }
    let kind = pb::event::Kind::try_from(e.kind).ok()?;
    match kind {
        pb::event::Kind::Operator => Some(EventRecord {
            sample: e.sample,
            kind: EventKind::Operator,
            detail: EventDetail::Operator(OperatorCommand::from_code(u32::try_from(e.code).ok()?)?),
        }),
        pb::event::Kind::LinkHold => Some(EventRecord {
            sample: e.sample,
            kind: EventKind::LinkHold,
            detail: EventDetail::Operator(OperatorCommand::from_code(u32::try_from(e.code).ok()?)?),
        }),
        pb::event::Kind::Fault => Some(EventRecord {
            sample: e.sample,
            kind: EventKind::Fault { external: true },
            detail: EventDetail::TrialEnd(trial_end_from_code(e.code)?),
        }),
        _ => None,
    }
}

/// A log's messages gathered into samples, on the walker's thread.
#[derive(Default)]
struct Gather {
    raw: Option<pb::RawSample>,
    feedback: Option<pb::PlatformFeedback>,
    state: Option<pb::State>,
    // External events wait for their sample: a free-running loop logs an
    // event raised after a batch before that batch's samples.
    waiting: Vec<EventRecord>,
}

impl Gather {
    /// The sample a command completes, with the events due at it.
    fn command(&mut self, command: pb::PlatformCommand) -> Result<LoggedSample, ReplayError> {
        let bad = |problem: &str| ReplayError::BadSample {
            sample: command.sample,
            problem: problem.to_string(),
        };
        let raw = match self.raw.take() {
            Some(raw) if raw.sample == command.sample => raw,
            _ => return Err(bad("its command has no raw sample before it")),
        };
        let feedback = self
            .feedback
            .take()
            .ok_or_else(|| bad("no platform feedback logged"))?;
        let mut external = Vec::new();
        self.waiting.retain(|e| {
            let due = e.sample <= raw.sample;
            if due {
                external.push(*e);
            }
            !due
        });
        Ok(LoggedSample {
            sample: raw.sample,
            raw,
            feedback,
            state: self.state.take(),
            command,
            external,
        })
    }
}

/// Walks a log's samples in order, calling `step` with each: the raw
/// sample, the platform feedback the loop used with it, the logged state
/// and command, and the external events due just before it.
///
/// The messages are decoded and gathered into samples on another thread,
/// ahead of `step` ([`LogContents::for_each_decoded`]).
pub fn walk_samples(
    log: &LogContents,
    mut step: impl FnMut(&LoggedSample) -> Result<(), ReplayError>,
) -> Result<(), ReplayError> {
    let index_of = |t: (&str, &str)| topics::ALL.iter().position(|x| *x == t);
    let (raw_i, feedback_i, state_i, command_i, events_i) = (
        index_of(topics::RAW),
        index_of(topics::FEEDBACK),
        index_of(topics::STATE),
        index_of(topics::COMMAND),
        index_of(topics::EVENTS),
    );
    let mut gather = Gather::default();
    let decode = move |m: &RawMessage<'_>,
                       n: u64|
          -> Result<Option<Result<LoggedSample, ReplayError>>, LogReadError> {
        let topic = Some(m.topic);
        if topic == raw_i {
            gather.raw = Some(log.decode_flat(m, n)?);
            gather.feedback = None;
            gather.state = None;
        } else if topic == feedback_i {
            gather.feedback = Some(log.decode_flat(m, n)?);
        } else if topic == state_i {
            gather.state = Some(log.decode_flat(m, n)?);
        } else if topic == command_i {
            return Ok(Some(gather.command(log.decode_flat(m, n)?)));
        } else if topic == events_i
            && let Some(e) = external_event(&log.decode(m, n)?)
        {
            gather.waiting.push(e);
        }
        Ok(None)
    };
    log.for_each_decoded(decode, |logged| step(&logged?))
}

/// Re-runs the loop on the log's samples and compares bit for bit; the
/// error names the first sample that differs.
pub fn verify(
    log: &LogContents,
    mut progress: impl FnMut(u64),
) -> Result<ReplayReport, ReplayError> {
    let inputs = inputs_from_log(log)?;
    let (mut experiment, _) = build_experiment(&inputs).map_err(|e| ReplayError::Inputs {
        path: log.path.clone(),
        problem: e.to_string(),
    })?;
    let mut report = ReplayReport::default();
    let mut next_sample = 0u64;
    walk_samples(log, |logged| {
        if logged.sample != next_sample {
            return Err(ReplayError::Missing {
                sample: next_sample,
                next: logged.sample,
            });
        }
        for event in &logged.external {
            experiment.apply_external(event);
            report.external_events += 1;
        }
        let outcome = replay_sample(&mut experiment, &logged.raw, &logged.feedback)?;
        let raw = &logged.raw;
        let mismatch = |what: String| ReplayError::Mismatch {
            sample: raw.sample,
            what,
        };
        match (&outcome.record.state, &logged.state) {
            (Some(replayed), Some(state)) => {
                if let Some(problem) = state_mismatch(replayed, state) {
                    return Err(mismatch(format!("state {problem}")));
                }
                report.states += 1;
            }
            (None, None) => {}
            (Some(_), None) => {
                return Err(mismatch("replay flew a trial, the log has no state".into()));
            }
            (None, Some(_)) => {
                return Err(mismatch("the log has a state, replay flew no trial".into()));
            }
        }
        if let Some(problem) = command_mismatch(&outcome.command, &logged.command) {
            return Err(mismatch(problem));
        }
        report.commands += 1;
        report.samples += 1;
        next_sample += 1;
        if report.samples.is_multiple_of(65_536) {
            progress(report.samples);
        }
        Ok(())
    })?;
    Ok(report)
}
