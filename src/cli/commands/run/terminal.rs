//! What the operator at the terminal reads as a run goes and at its end,
//! and what they command: Ctrl-C, SIGTERM and `tether ctl`.

use crate::control::{Experiment, MODEL_DIVERGENCE_RAD, OperatorCommand, Phase, TrialEnd};
use crate::log::WriterReport;
use crate::run::{DriveOutcome, LinkReport, LinkStop, Operator, RunNote};

/// Set by Ctrl-C or SIGTERM: the loop ends the session cleanly, the log is
/// flushed and the summary printed.
static STOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes Ctrl-C and SIGTERM end the session cleanly. A second handler
/// cannot be installed; ignoring that keeps a repeated call (in tests)
/// harmless.
pub(super) fn stop_on_ctrl_c() {
    let _ = ctrlc::set_handler(|| STOP_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed));
}

/// The operator at the terminal: Ctrl-C or SIGTERM, `tether ctl`, and
/// the run's notes printed as they come.
pub(super) struct CliOperator;

impl Operator for CliOperator {
    fn note(&self, note: RunNote) {
        match note {
            RunNote::LoopThread(how) => say!("loop thread: {how}"),
            RunNote::HeldForLink => say!(
                "closed loop held until the link keeps up for {} s",
                crate::run::link::LINK_SETTLE_S
            ),
            RunNote::Released { sample } => {
                say!("the link keeps up: closed loop released at sample {sample}")
            }
            RunNote::BalanceStart(note) => say!("balance: {note}"),
            RunNote::PlatformStart(note) | RunNote::PlatformFinish(note) => {
                say!("platform: {note}")
            }
            RunNote::Operator { command, sample } => match command {
                OperatorCommand::Stop => say!("stopped by the operator"),
                OperatorCommand::Hold => say!("held by the operator at sample {sample}"),
                OperatorCommand::Resume => say!("resumed by the operator at sample {sample}"),
            },
            RunNote::LoopEnded => say!("loop ended"),
        }
    }

    fn command(&self) -> Option<OperatorCommand> {
        if STOP_REQUESTED.swap(false, std::sync::atomic::Ordering::Relaxed) {
            return Some(OperatorCommand::Stop);
        }
        crate::live::take_operator_request()
    }
}

/// How far the balance's rate, as its samples arrive over a run, may be
/// off the configured one before the run says so: far above a crystal's
/// error and the arrival jitter over a second, far below a wrong rate.
const DEVICE_RATE_TOLERANCE: f64 = 0.01;

/// Why the loop over a link stopped, as the operator reads it.
pub(super) fn say_link_stop(stop: &LinkStop) {
    match stop {
        LinkStop::Done | LinkStop::Operator => {}
        LinkStop::StreamStall { samples, silent } => say!(
            "STREAM STALL: no balance sample for {} ms after {samples} samples: motion stopped",
            silent.as_millis()
        ),
        LinkStop::StreamGap { after, missing } => say!(
            "STREAM GAP: {missing} samples lost after sequence {after}, more than the gap policy fills: motion stopped"
        ),
        LinkStop::StreamDegraded { until, good, due } => say!(
            "STREAM DEGRADED: {good} of {due} samples arrived good before sequence {until}: motion stopped"
        ),
        LinkStop::BalanceOffRate {
            samples,
            measured_hz,
            configured_hz,
            span_s,
        } => say!(
            "BALANCE OFF ITS RATE: its samples came at {measured_hz:.1} Hz over {span_s:.1} s, {:+.2} % against the configured {configured_hz} Hz (at most {} % is followed), after {samples} samples: motion stopped; the host places the platform's ticks on the configured rate; check the balance's rate setting, or whether the device keeps it",
            100.0 * (measured_hz / f64::from(*configured_hz) - 1.0),
            100.0 * crate::run::link::RATE_STOP_SHARE
        ),
        LinkStop::LogLost { samples } => say!("LOG LOST after {samples} samples: motion stopped"),
        LinkStop::PlatformFault {
            samples,
            code,
            text,
        } => say!(
            "PLATFORM FAULT (code {code:#06x}{}) after {samples} samples: motion stopped",
            text.as_deref().map_or(String::new(), |t| format!(": {t}"))
        ),
        LinkStop::HeartbeatLost {
            samples,
            window_samples,
        } => say!(
            "PLATFORM HEARTBEAT LOST: none for {window_samples} samples after {samples} samples: motion stopped"
        ),
        LinkStop::PlatformNotEnabled { samples, state } => say!(
            "PLATFORM FAULT: the platform's heartbeat says {state:?} while the host flies, after {samples} samples: motion stopped"
        ),
        LinkStop::StageOffModel {
            sequence,
            modelled,
            reported,
            tolerance,
        } => say!(
            "PLATFORM FAULT: at sample {sequence} the platform reports pitch {reported:.4} rad where the stage model has {modelled:.4} rad, beyond the {tolerance} rad bound: the stage is not doing what it was told; motion stopped"
        ),
    }
}

/// What the loop over a link did, for the operator.
pub(super) fn say_link_report(report: &LinkReport, rate: u32) {
    if let Some(streak) = report.never_released {
        say!(
            "the link never kept up for {} s (at the end, {:.3} s on end): the closed loop was held throughout; {} setpoints withheld",
            crate::run::link::LINK_SETTLE_S,
            streak as f64 / f64::from(rate),
            report.withheld
        );
    }
    if let Some(arrivals_hz) = report.arrival_rate_hz {
        let off = arrivals_hz / f64::from(rate) - 1.0;
        say!(
            "balance samples came at {arrivals_hz:.1} Hz ({:+.3} % against the configured {rate} Hz)",
            100.0 * off
        );
        if off.abs() > DEVICE_RATE_TOLERANCE {
            say!(
                "BALANCE OFF ITS RATE: the host places the platform's ticks on the configured rate, so every setpoint's timing was off; check the balance's rate setting, or whether the device keeps it"
            );
        }
    }
    if let Some(cycles) = report.csp_cycles {
        let spacing = cycles.mean_spacing().unwrap_or(f64::NAN);
        say!(
            "CSP cycles: {} SYNCs from sample {} to {}, one every {spacing:.3} samples (the cycle is {}); each reached the drive a mean {:.3} and at most {} samples after the sample following its command's, delay the cueing does not lead by",
            cycles.syncs,
            cycles.first,
            cycles.last,
            cycles.samples_per_cycle,
            cycles.mean_lateness(),
            cycles.late_max
        );
    }
    let r = &report.against_feedback;
    say!(
        "stage model against the platform's feedback: {} frames, worst {:.3} mrad at sequence {}, {} beyond {} mrad{}",
        r.compared,
        1e3 * r.worst.0,
        r.worst.1,
        r.over,
        1e3 * MODEL_DIVERGENCE_RAD,
        r.first_over
            .map_or(String::new(), |s| format!(" (first at sequence {s})"))
    );
    if !report.lockstep {
        say!(
            "setpoints withheld (they would have reached the platform after their tick): {}; sent catching the plan after them: {}; trials ended by a gap longer than the latch rides out: {}",
            report.withheld,
            report.bridged,
            report.link_gap_trials
        );
    }
}

/// Phases across a wing beat at which the summary's comparison releases
/// the model from trim.
const COMPARISON_PHASES: usize = 32;

/// The closed loop's outcome in words: how its trials ended against what
/// `tether sim` makes of the model flown, and where to look next.
pub(super) fn say_outcome(
    session: &crate::control::Session,
    model: &crate::model::LocustModel,
    simulated: bool,
    log: &std::path::Path,
) {
    let trials = &session.trials;
    let left: Vec<f64> = trials
        .iter()
        .filter(|t| t.end == TrialEnd::LeftEnvelope)
        .map(|t| t.duration)
        .collect();
    if !left.is_empty() {
        let (first, last) = left
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &d| (a.min(d), b.max(d)));
        say!(
            "outcome: {} of {} trials left the flight envelope, after {first:.2} to {last:.2} s.",
            left.len(),
            trials.len()
        );
        match crate::offline::persistence_over_a_beat(model, COMPARISON_PHASES) {
            Ok((shortest, longest, exits)) => {
                say!(
                    "  `tether sim` of model {} from trim, released at {COMPARISON_PHASES} phases across a wing beat, left it {exits} times, after {shortest:.2} to {longest:.2} s: the seed's models are unstable in pitch (§5.3, `tether analyze`), so leaving the envelope is the expected end of a free flight.",
                    model.name
                );
                if first < shortest - 0.01 || last > longest + 0.01 {
                    say!(
                        "  Some trials fall outside that range: {}; on a model this unstable that moves the exit.",
                        if simulated {
                            "the simulated insect's forces are the model's with a wandering wing-beat frequency, turbulence and drift ([sim.locust_behaviour] in the config)"
                        } else {
                            "a real insect's forces are not the model's, and the stages' cueing error adds its own"
                        }
                    );
                }
            }
            Err(e) => say!("  (the comparison with `tether sim` failed: {e})"),
        }
    }
    let log = log.display();
    say!(
        "next: `tether inspect {log}` lists its trials and events; `tether replay {log}` checks the log re-runs bit for bit; `tether export --csv DIR {log}` writes it as CSV."
    );
}

/// What a session was doing in `phase`, as the summary says it (trials
/// numbered from 1, as everywhere the operator reads them).
fn phase_in_words(phase: Phase) -> String {
    match phase {
        Phase::Calibrating { hold } => format!("calibrating the payload (hold {})", hold + 1),
        Phase::Armed => "waiting for steady flight".to_string(),
        Phase::Running { trial, .. } => format!("flying trial {}", trial + 1),
        Phase::Returning { trial } => format!("returning to trim after trial {}", trial + 1),
        Phase::Resting { trial, .. } => format!("resting after trial {}", trial + 1),
        Phase::Done => "done".to_string(),
        Phase::Fault { sample } => format!("stopped on a fault at sample {sample}"),
    }
}

/// The summary at a run's end: how the session ended, its trials or
/// segments, the cueing error, the loop's timing and the log.
pub(super) fn print_summary(
    experiment: &Experiment,
    report: &WriterReport,
    rate: u32,
    drive: &DriveOutcome,
) {
    match experiment {
        Experiment::ClosedLoop(closed) => {
            let session = &closed.session;
            match session.phase() {
                Phase::Done => {}
                Phase::Fault { sample } => {
                    let cause = match (session.fault_cause(), session.payload_calibration()) {
                        (Some(end), _) => trial_end_label(end).to_string(),
                        (None, Some(Err(e))) => format!("payload calibration failed: {e}"),
                        (None, _) => "a fault".to_string(),
                    };
                    say!(
                        "STOPPED ON A FAULT at sample {sample} ({cause}): motion frozen, session ended"
                    )
                }
                other => say!(
                    "the run's samples ran out (its budget spent) while {}",
                    phase_in_words(other)
                ),
            }
            // A trial waits for steady flight (or a payload calibration):
            // when the first began says how long that took.
            let calibration = session.payload_calibration();
            say_payload_fit(calibration.as_ref());
            match session.trials.first() {
                Some(first) => say!(
                    "trial 1 began at sample {} ({:.4} s){}",
                    first.first_sample,
                    first.first_sample as f64 / f64::from(rate),
                    match (&calibration, session.config().first_trial) {
                        (Some(_), _) =>
                            ", after the payload calibration, once the insect flew steadily; each later trial after its rest, on steady flight",
                        (None, crate::control::FirstTrial::OnSteadyFlight) =>
                            ", once the insect flew steadily; each later trial after its rest, on steady flight",
                        (None, crate::control::FirstTrial::AtFirstSample) =>
                            ", at the first sample (--first-trial at-first-sample)",
                    }
                ),
                // Only a session still armed was waiting for flight; a
                // fault, a failed calibration or a stop ends it sooner.
                None if session.phase() == Phase::Armed && session.is_held() => {
                    say!("no trial began: the closed loop was held")
                }
                None if session.phase() == Phase::Armed => {
                    say!("no trial began: the session was still waiting for steady flight")
                }
                None => say!("no trial began"),
            }
            if !session.trials.is_empty() {
                say!(
                    "{:<6} {:>10} {:>16} {:>18} {:>18}",
                    "trial",
                    "duration",
                    "ended by",
                    "alpha range (deg)",
                    "U range (m/s)"
                );
            }
            for t in &session.trials {
                say!(
                    "{:<6} {:>9.4}s {:>16} {:>8.2} .. {:>6.2} {:>8.3} .. {:>6.3}",
                    t.index + 1,
                    t.duration,
                    trial_end_label(t.end),
                    t.alpha_range.0.to_degrees(),
                    t.alpha_range.1.to_degrees(),
                    t.speed_range.0,
                    t.speed_range.1
                );
            }
            say!(
                "cueing error: alpha RMS {:.3} deg, max {:.3} deg; U RMS {:.4} m/s, max {:.4} m/s",
                report.cueing_rms(0).to_degrees(),
                report.cueing[0].1.to_degrees(),
                report.cueing_rms(1),
                report.cueing[1].1
            );
        }
        Experiment::Prescribed(prescribed) => {
            say_payload_calibration(&prescribed.measure);
            say_segments(&prescribed.runner, rate);
            if prescribed.measure.faulted {
                say!(
                    "STOPPED ON A FAULT{}",
                    sensor_fault_text(&prescribed.measure)
                );
            }
        }
        Experiment::Playback(playback) => {
            use crate::control::{PlaybackOutcome, SegmentLoss};
            say_payload_calibration(&playback.measure);
            let repeats = match playback.interrupted {
                0 => String::new(),
                n => format!(", after {n} attempt(s) that flight interrupted"),
            };
            let seconds = |samples: u64| samples as f64 / f64::from(rate);
            match playback.outcome {
                Some(PlaybackOutcome::Played {
                    first_sample,
                    samples,
                }) => say!(
                    "played {:.3} s from sample {first_sample}{repeats}",
                    seconds(samples)
                ),
                Some(PlaybackOutcome::Lost(SegmentLoss::NoFlight)) => say!(
                    "PLAYBACK LOST: the insect did not fly steadily at its start within the wait{repeats}"
                ),
                Some(PlaybackOutcome::Lost(SegmentLoss::Interrupted)) => {
                    say!("PLAYBACK LOST: flight stopped in every attempt{repeats}")
                }
                None => say!(
                    "playback NOT FINISHED: the run ended {}{repeats}",
                    playback
                        .started
                        .map_or("before it started".to_string(), |s| {
                            format!("during the attempt from sample {s}")
                        })
                ),
            }
            if playback.measure.faulted {
                say!("STOPPED ON A FAULT{}", sensor_fault_text(&playback.measure));
            }
        }
    }
    let compute = &report.compute_ns;
    say!(
        "loop compute per sample: p50 {:.2} us, p99 {:.2} us, max {:.2} us over {} samples; lost or rejected {} (filled {}); saturated samples in trials {}",
        compute.quantile(0.5) / 1e3,
        compute.quantile(0.99) / 1e3,
        compute.quantile(1.0) / 1e3,
        compute.len(),
        report.wire_lost,
        report.filled,
        report.saturated_in_trials
    );
    if !report.arrival_to_command_ns.is_empty() {
        let latency = &report.arrival_to_command_ns;
        say!(
            "sample arrival to command: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us; stalls {} (longest {:.1} ms)",
            latency.quantile(0.5) / 1e3,
            latency.quantile(0.99) / 1e3,
            latency.quantile(0.999) / 1e3,
            latency.quantile(1.0) / 1e3,
            report.stalls,
            report.longest_stall_ns as f64 / 1e6
        );
    }
    say!(
        "log: {} samples{}, {} records refused by a full queue{}",
        report.samples,
        if report.unwritten_samples > 0 {
            format!(
                " in the file ({} more were lost with the chunk whose write failed)",
                report.unwritten_samples
            )
        } else {
            String::new()
        },
        report.dropped,
        if drive.log_stopped {
            "; the experiment was STOPPED for its log"
        } else {
            ""
        }
    );
}

/// A protocol's segments as recorded, then those flight interrupted (and
/// recorded again) and those lost or never reached.
fn say_segments(runner: &crate::control::ProtocolRunner, rate: u32) {
    use crate::control::SegmentLoss;
    let seconds = |samples: u64| samples as f64 / f64::from(rate);
    say!(
        "{:<4} {:<14} {:>10} {:>10} {:>12} {:>10} {:>8}",
        "seg",
        "label",
        "alpha (deg)",
        "U (m/s)",
        "first sample",
        "duration",
        "repeats"
    );
    for r in &runner.records {
        say!(
            "{:<4} {:<14} {:>10.1} {:>10.2} {:>12} {:>9.3}s {:>8}",
            r.index,
            r.label,
            r.alpha.to_degrees(),
            r.speed,
            r.first_sample,
            seconds(r.samples),
            r.repeats
        );
    }
    let segments = &runner.protocol().segments;
    for &(index, first, stopped) in &runner.interruptions {
        say!(
            "segment {index} ({}) INTERRUPTED: flight stopped at sample {stopped}, {:.3} s into its recording; that attempt is void",
            segments[index].label,
            seconds(stopped - first)
        );
    }
    for &(index, why) in &runner.lost {
        say!(
            "segment {index} ({}) LOST: {}",
            segments[index].label,
            match why {
                SegmentLoss::Interrupted => "flight stopped in every attempt",
                SegmentLoss::NoFlight => "no steady flight within the protocol's wait",
            }
        );
    }
    let reached = runner.records.len() + runner.lost.len();
    if reached < segments.len() {
        say!(
            "{} of {} segments NOT RECORDED: the run ended first",
            segments.len() - reached,
            segments.len()
        );
    } else {
        say!(
            "{} of {} segments recorded, {} repeated after flight stopped, {} lost",
            runner.records.len(),
            segments.len(),
            runner.records.iter().filter(|r| r.repeats > 0).count(),
            runner.lost.len()
        );
    }
}

/// An open-loop run's payload calibration, when it had one.
fn say_payload_calibration(measure: &crate::control::OpenLoopMeasure) {
    say_payload_fit(measure.payload_calibration.as_ref());
}

fn say_payload_fit(
    calibration: Option<
        &Result<crate::compensation::PayloadFit, crate::compensation::PayloadFitError>,
    >,
) {
    match calibration {
        Some(Ok(fit)) => say!(
            "payload calibration: mass {:.4} g, centre of mass ({:.2}, {:.2}, {:.2}) mm (x ± {:.3}, z ± {:.3} mm); bias and payload applied before the first sample recorded",
            fit.mass * 1e3,
            fit.centre_of_mass.x * 1e3,
            fit.centre_of_mass.y * 1e3,
            fit.centre_of_mass.z * 1e3,
            fit.centre_of_mass_uncertainty[0] * 1e3,
            fit.centre_of_mass_uncertainty[1] * 1e3
        ),
        Some(Err(e)) => say!("PAYLOAD CALIBRATION FAILED: {e}; nothing was recorded"),
        None => {}
    }
}

/// A sensor fault names its sample and flags; a fault from outside the
/// samples was announced where it happened.
fn sensor_fault_text(measure: &crate::control::OpenLoopMeasure) -> String {
    measure
        .sensor_fault
        .map_or(String::new(), |(sample, status)| {
            format!(": SENSOR FAULT at sample {sample} ({status})")
        })
}

pub fn trial_end_label(end: TrialEnd) -> &'static str {
    match end {
        TrialEnd::LeftEnvelope => "envelope exit",
        TrialEnd::TimeLimit => "time limit",
        TrialEnd::NonFiniteMeasurement => "bad measurement",
        TrialEnd::StoppedFlying => "stopped flying",
        TrialEnd::SensorFault => "SENSOR FAULT",
        TrialEnd::StreamStall => "STREAM STALL",
        TrialEnd::StreamGap => "STREAM GAP",
        TrialEnd::StreamDegraded => "STREAM DEGRADED",
        TrialEnd::PlatformFault => "PLATFORM FAULT",
        TrialEnd::LogLost => "LOG LOST",
        TrialEnd::Operator => "operator stop",
        TrialEnd::LinkGap => "LINK GAP",
    }
}
