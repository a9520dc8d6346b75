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

use anyhow::{Result, anyhow, bail};

use crate::cli::commands::run::{Execution, execute, log_header};
use crate::cli::exit::{Outcome, RunReport};
use crate::cli::{ReplayArgs, TransportArg};
use crate::control::{Experiment, ExperimentClass, LogRecord, build_experiment};
use crate::log::schema as pb;
use crate::log::{LogContents, LogOptions, LogWriter, read_log, topics};
use crate::run::Pace;
use crate::run::replay::{inputs_from_log, replay_sample, verify, walk_samples};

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
        let text = Some(crate::files::read_text(path)?);
        // The model flown, where the log's run flew one not its config's.
        if inputs.flight_model_text.is_some() {
            inputs.flight_model_text = text;
        } else {
            inputs.model_text = text;
        }
    }
    let (mut experiment, setup) = build_experiment(&inputs)?;
    let header = log_header(&inputs, &setup, "replay of a log's samples (what-if)")?;
    let (writer, mut sink) =
        LogWriter::start(out, header, LogOptions::default(), None).map_err(|e| anyhow!(e))?;
    sink.wait_when_full(true);
    let mut done = false;
    let walked = walk_samples(log, |logged| {
        if done {
            return Ok(());
        }
        for event in &logged.external {
            experiment.apply_external(event);
            let _ = sink.push(LogRecord::event(*event));
        }
        let outcome = replay_sample(&mut experiment, &logged.raw, &logged.feedback)?;
        let _ = sink.push(LogRecord::Sample(outcome.record));
        for e in outcome.events.iter() {
            let _ = sink.push(LogRecord::event(*e));
        }
        done = outcome.done;
        Ok(())
    });
    let report = writer.finish(sink);
    walked?;
    if let Some(e) = report.error {
        bail!(e);
    }
    if let Experiment::ClosedLoop(closed) = &experiment {
        for t in &closed.session.trials {
            say!(
                "what-if trial {}: {:.4} s, ended by {}",
                t.index + 1,
                t.duration,
                crate::cli::commands::run::trial_end_label(t.end)
            );
        }
    }
    say!(
        "what-if run on {} logged samples (the insect's forces as measured, not as it would have reacted): wrote {}",
        report.samples,
        out.display()
    );
    Ok(())
}

/// Class 2 from a log: the logged flow of the first trial as a playback.
fn to_platform(log: &LogContents, out_dir: &Path, name: &str) -> Result<RunReport> {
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
    // A new session: it plays once the insect flies steadily.
    inputs.plan.class = ExperimentClass::Playback;
    inputs.plan.playback_waits_for_flight = true;
    inputs.playback_text = Some(csv);
    execute(
        &inputs,
        &Execution {
            rig: None,
            transport: Some(TransportArg::InProcess),
            can_interface: String::new(),
            cpu: None,
            stream_watchdog: std::time::Duration::from_millis(500),
            mock_truth: None,
            out_dir: out_dir.to_owned(),
            name: name.to_string(),
            log: LogOptions::default(),
            live: None,
            pace: Pace::AsFastAsPossible,
        },
    )
}

pub fn run(args: ReplayArgs) -> Result<Outcome> {
    let log = read_log(&args.log)?.salvaging();
    if let Some(t) = &log.truncation {
        say!(
            "{} is truncated ({t}): replaying its complete records",
            args.log.display(),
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
        let outcome = to_platform(&log, &dir, &format!("{stem}-playback")).map(Outcome::Run)?;
        crate::cli::commands::report_salvage(&log, "the playback")?;
        return Ok(outcome);
    }
    if args.model.is_some() || args.config.is_some() {
        let out = args
            .out
            .clone()
            .unwrap_or_else(|| dir.join(format!("{stem}-whatif.mcap")));
        what_if(&log, &args, &out)?;
        crate::cli::commands::report_salvage(&log, "the what-if run")?;
        return Ok(Outcome::Done);
    }
    let progress = indicatif::ProgressBar::new_spinner();
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} replay: {pos} samples verified, {per_sec}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    let started = std::time::Instant::now();
    let verified = verify(&log, |samples| progress.set_position(samples));
    progress.finish_and_clear();
    if verified.is_err() {
        // The check stops at the first sample it cannot take: read the
        // rest, so that damage or a chunk out of order past it is named as
        // such, not reported as samples lost.
        let _ = log.decode_all::<pb::RawSample>(topics::RAW);
    }
    // Damage read past ends the check at the first lost sample: say what
    // was lost before the verdict.
    if !log.salvage().is_clean() || !log.damaged_records.is_empty() {
        if let Err(e) = &verified {
            eprintln!("replay stopped: {e}");
        }
        return crate::cli::commands::report_salvage(&log, "the replay").map(|()| Outcome::Done);
    }
    let report = verified?;
    let seconds = started.elapsed().as_secs_f64();
    let rate: f64 = log
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse().ok())
        .unwrap_or(10_000.0);
    say!(
        "replay: {} samples, {} states and {} commands identical bit for bit, {} external events re-applied; 0 mismatches ({:.3} s, {:.0}x real time)",
        report.samples,
        report.states,
        report.commands,
        report.external_events,
        seconds,
        report.samples as f64 / rate / seconds.max(1e-9)
    );
    Ok(Outcome::Done)
}
