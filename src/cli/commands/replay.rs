//! `tether replay LOG`: the loop re-run on a log's own samples.
//!
//! Verify (the default) rebuilds the experiment from the plan, config and
//! model the log carries, feeds it each logged raw sample with the
//! platform motion and flow logged beside it, re-applies the operator
//! commands and external faults at the samples they struck, and compares
//! every state and command with the logged ones bit for bit. `--model` and
//! `--config` fly the same samples with something else and log that run;
//! `--to-platform` plays the logged flight back on the platform (class 2).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use firmware_proto::{BalanceSample, SampleStatus};

use crate::cli::commands::run::{Execution, execute, log_header};
use crate::cli::{ReplayArgs, TransportArg};
use crate::compensation::PlatformKinematics;
use crate::control::{
    Experiment, ExperimentClass, ExperimentInputs, ExperimentPlan, PlatformCommand, SampleInput,
    build_experiment,
};
use crate::log::schema as pb;
use crate::log::writer::trial_end_from_code;
use crate::log::{
    EventDetail, EventKind, EventRecord, LogContents, LogOptions, LogRecord, LogWriter,
    StateRecord, read_log, topics,
};

/// The inputs a log carries, as `tether run` logged them.
pub fn inputs_from_log(log: &LogContents) -> Result<ExperimentInputs> {
    let text = |name: &str| -> Result<Option<String>> {
        log.attachment(name)
            .map(|a| {
                String::from_utf8(a.data.clone())
                    .map_err(|_| anyhow!("{}: attachment {name} is not UTF-8", log.path.display()))
            })
            .transpose()
    };
    let required = |name: &str| -> Result<String> {
        text(name)?.ok_or_else(|| {
            anyhow!(
                "{}: no attachment {name}; was the log written by tether run?",
                log.path.display()
            )
        })
    };
    let plan_text = required("plan.toml")?;
    let plan: ExperimentPlan = toml::from_str(&plan_text)
        .with_context(|| format!("{}: attachment plan.toml", log.path.display()))?;
    Ok(ExperimentInputs {
        plan,
        config_text: required("rig-config.toml")?,
        config_name: format!("{} (attachment rig-config.toml)", log.path.display()),
        model_text: Some(required("model.toml")?),
        protocol_text: text("protocol.toml")?,
        playback_text: text("playback.csv")?,
    })
}

/// One logged sample as the loop received it, and what the live loop made
/// of it.
#[derive(Default)]
struct LoggedSample {
    sample: u64,
    raw: Option<pb::RawSample>,
    feedback: Option<pb::PlatformFeedback>,
    state: Option<pb::State>,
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
) -> Result<(BalanceSample, PlatformKinematics, (f64, f64))> {
    let counts: [i32; 6] = raw
        .counts
        .as_slice()
        .try_into()
        .map_err(|_| anyhow!("sample {}: {} counts, not 6", raw.sample, raw.counts.len()))?;
    let status = u8::try_from(raw.status)
        .map_err(|_| anyhow!("sample {}: status {} out of range", raw.sample, raw.status))?;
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
fn replay_sample(
    experiment: &mut Experiment,
    raw: &pb::RawSample,
    feedback: &pb::PlatformFeedback,
) -> Result<crate::control::SampleOutcome> {
    let (balance_sample, kinematics, achieved) = decoded(raw, feedback)?;
    Ok(experiment.on_sample(&SampleInput {
        sample: raw.sample,
        raw: &balance_sample,
        sequence: raw.sequence,
        host_receive_ns: raw.host_receive_ns,
        kinematics,
        achieved,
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
            detail: EventDetail::Text("stop"),
        }),
        pb::event::Kind::Fault => Some(EventRecord {
            sample: e.sample,
            kind: EventKind::Fault { external: true },
            detail: EventDetail::TrialEnd(trial_end_from_code(e.code)?),
        }),
        _ => None,
    }
}

/// Walks a log's samples in order: each raw sample with its feedback, the
/// logged state and command, and the external events before it. `step`
/// gets the sample, the logged state and the logged command.
fn walk_samples(
    log: &LogContents,
    mut on_event: impl FnMut(EventRecord),
    mut step: impl FnMut(&LoggedSample, &pb::PlatformCommand) -> Result<()>,
) -> Result<()> {
    let index_of = |t: (&str, &str)| topics::ALL.iter().position(|x| *x == t);
    let (raw_i, feedback_i, state_i, command_i, events_i) = (
        index_of(topics::RAW),
        index_of(topics::FEEDBACK),
        index_of(topics::STATE),
        index_of(topics::COMMAND),
        index_of(topics::EVENTS),
    );
    let mut current = LoggedSample::default();
    let mut counts = [0u64; topics::ALL.len()];
    log.for_each_message(|m| -> Result<()> {
        let n = counts[m.topic];
        counts[m.topic] += 1;
        let topic = Some(m.topic);
        if topic == raw_i {
            let raw: pb::RawSample = log.decode(&m, n)?;
            current = LoggedSample {
                sample: raw.sample,
                raw: Some(raw),
                feedback: None,
                state: None,
            };
        } else if topic == feedback_i {
            current.feedback = Some(log.decode(&m, n)?);
        } else if topic == state_i {
            current.state = Some(log.decode(&m, n)?);
        } else if topic == command_i {
            let command: pb::PlatformCommand = log.decode(&m, n)?;
            if command.sample != current.sample || current.raw.is_none() {
                bail!(
                    "{}: the command of sample {} has no raw sample before it",
                    log.path.display(),
                    command.sample
                );
            }
            step(&current, &command)?;
        } else if topic == events_i {
            let event: pb::Event = log.decode(&m, n)?;
            if let Some(e) = external_event(&event) {
                on_event(e);
            }
        }
        Ok(())
    })
}

/// Re-runs the loop on the log's samples and compares bit for bit; the
/// error names the first sample that differs.
pub fn verify(log: &LogContents, progress: &indicatif::ProgressBar) -> Result<ReplayReport> {
    let inputs = inputs_from_log(log)?;
    let (mut experiment, _) = build_experiment(&inputs)?;
    let mut report = ReplayReport::default();
    let externals = std::cell::RefCell::new(Vec::<EventRecord>::new());
    let mut next_sample = 0u64;
    walk_samples(
        log,
        |e| externals.borrow_mut().push(e),
        |logged, command| {
            let raw = logged.raw.as_ref().expect("walk_samples checks it");
            let feedback = logged
                .feedback
                .as_ref()
                .ok_or_else(|| anyhow!("sample {}: no platform feedback logged", logged.sample))?;
            if raw.sample != next_sample {
                bail!(
                    "sample {next_sample} is missing from the log (the next is {}): it was refused by a full queue or lost, so the run cannot be replayed past it",
                    raw.sample
                );
            }
            for event in externals.borrow_mut().drain(..) {
                if event.sample <= raw.sample {
                    experiment.apply_external(&event);
                    report.external_events += 1;
                }
            }
            let outcome = replay_sample(&mut experiment, raw, feedback)?;
            match (&outcome.record.state, &logged.state) {
                (Some(replayed), Some(state)) => {
                    if let Some(problem) = state_mismatch(replayed, state) {
                        bail!("MISMATCH at sample {}: state {problem}", raw.sample);
                    }
                    report.states += 1;
                }
                (None, None) => {}
                (Some(_), None) => bail!(
                    "MISMATCH at sample {}: replay flew a trial, the log has no state",
                    raw.sample
                ),
                (None, Some(_)) => bail!(
                    "MISMATCH at sample {}: the log has a state, replay flew no trial",
                    raw.sample
                ),
            }
            if let Some(problem) = command_mismatch(&outcome.command, command) {
                bail!("MISMATCH at sample {}: {problem}", raw.sample);
            }
            report.commands += 1;
            report.samples += 1;
            next_sample += 1;
            if report.samples.is_multiple_of(65_536) {
                progress.set_position(report.samples);
            }
            Ok(())
        },
    )?;
    progress.finish_and_clear();
    Ok(report)
}

/// A what-if run: the logged samples flown with another model or config,
/// logged to `out`.
fn what_if(log: &LogContents, args: &ReplayArgs, out: &Path) -> Result<()> {
    let mut inputs = inputs_from_log(log)?;
    if let Some(path) = &args.config {
        inputs.config_text = crate::files::read_text(path)?;
        inputs.config_name = path.display().to_string();
        inputs.model_text = None;
    }
    if let Some(path) = &args.model {
        inputs.model_text = Some(crate::files::read_text(path)?);
    }
    let (mut experiment, setup) = build_experiment(&inputs)?;
    let header = log_header(&inputs, &setup, "replay of a log's samples (what-if)")?;
    let (writer, mut sink) =
        LogWriter::start(out, header, LogOptions::default()).map_err(|e| anyhow!(e))?;
    sink.wait_when_full(true);
    let externals = std::cell::RefCell::new(Vec::<EventRecord>::new());
    let mut done = false;
    let walked = walk_samples(
        log,
        |e| externals.borrow_mut().push(e),
        |logged, _| {
            if done {
                return Ok(());
            }
            let raw = logged.raw.as_ref().expect("walk_samples checks it");
            let feedback = logged
                .feedback
                .as_ref()
                .ok_or_else(|| anyhow!("sample {}: no platform feedback logged", logged.sample))?;
            for event in externals.borrow_mut().drain(..) {
                experiment.apply_external(&event);
                let _ = sink.push(LogRecord::Event(event));
            }
            let outcome = replay_sample(&mut experiment, raw, feedback)?;
            let _ = sink.push(LogRecord::Sample(outcome.record));
            for e in outcome.events.iter() {
                let _ = sink.push(LogRecord::Event(*e));
            }
            done = outcome.done;
            Ok(())
        },
    );
    let report = writer.finish(sink);
    walked?;
    if let Some(e) = report.error {
        bail!(e);
    }
    if let Experiment::ClosedLoop(closed) = &experiment {
        for t in &closed.session.trials {
            println!(
                "what-if trial {}: {:.4} s, ended by {}",
                t.index + 1,
                t.duration,
                crate::cli::commands::run::trial_end_label(t.end)
            );
        }
    }
    println!(
        "what-if run on {} logged samples (the insect's forces as measured, not as it would have reacted): wrote {}",
        report.samples,
        out.display()
    );
    Ok(())
}

/// Class 2 from a log: the logged flow of the first trial as a playback.
fn to_platform(log: &LogContents, out_dir: &Path, name: &str) -> Result<PathBuf> {
    let mut inputs = inputs_from_log(log)?;
    let states: Vec<pb::State> = log.decode_all(topics::STATE)?;
    let Some(first) = states.first() else {
        bail!("{}: no flight state to play back", log.path.display());
    };
    let mut csv = String::from("t_s,alpha_rad,U_m_per_s\n");
    let t0 = first.time_s;
    for s in states.iter().filter(|s| s.trial == first.trial) {
        csv.push_str(&format!(
            "{:?},{:?},{:?}\n",
            s.time_s - t0,
            s.alpha_rad,
            s.speed_m_per_s
        ));
    }
    inputs.plan.class = ExperimentClass::Playback;
    inputs.playback_text = Some(csv);
    execute(
        &inputs,
        &Execution {
            transport: TransportArg::InProcess,
            cpu: None,
            out_dir: out_dir.to_owned(),
            name: name.to_string(),
            log: LogOptions::default(),
        },
    )
}

pub fn run(args: ReplayArgs) -> Result<()> {
    let log = read_log(&args.log)?;
    if let Some(t) = &log.truncation {
        println!(
            "{} is truncated ({} trailing bytes lost): replaying its complete records",
            args.log.display(),
            t.trailing_bytes
        );
    }
    let stem = args
        .log
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    let dir = args
        .log
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_owned);
    if args.to_platform {
        to_platform(&log, &dir, &format!("{stem}-playback"))?;
        return Ok(());
    }
    if args.model.is_some() || args.config.is_some() {
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| dir.join(format!("{stem}-whatif.mcap")));
        return what_if(&log, &args, &out);
    }
    let progress = indicatif::ProgressBar::new_spinner();
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} replay: {pos} samples verified, {per_sec}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    let started = std::time::Instant::now();
    let report = verify(&log, &progress)?;
    let seconds = started.elapsed().as_secs_f64();
    let rate: f64 = log
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse().ok())
        .unwrap_or(10_000.0);
    println!(
        "replay: {} samples, {} states and {} commands identical bit for bit, {} external events re-applied; 0 mismatches ({:.3} s, {:.0}x real time)",
        report.samples,
        report.states,
        report.commands,
        report.external_events,
        seconds,
        report.samples as f64 / rate / seconds.max(1e-9)
    );
    Ok(())
}
