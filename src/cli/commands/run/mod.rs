//! `tether run`: the three experiment classes on the rig a config
//! describes, every sample logged to MCAP. This file maps the command
//! line onto a run (`crate::run`); `naming` keeps every recording it
//! finds, and `terminal` is what the operator reads and commands.

mod naming;
mod terminal;

use naming::{check_name, existing_recording, run_name};
pub use terminal::trial_end_label;
use terminal::{CliOperator, print_summary, say_link_report, say_link_stop};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};

use crate::cli::exit::{BadArgument, RecordingExists, RunReport};
use crate::cli::{
    FirstTrialArg, HoldArg, LogCompressionArg, LogOverflowArg, RunArgs, TransportArg,
};
use crate::control::{
    Experiment, ExperimentClass, ExperimentInputs, ExperimentPlan, FirstTrial, ForceHoldSetting,
    RunSetup, build_experiment,
};
use crate::log::{
    LogCompression, LogHeader, LogOptions, LogSink, LogWriter, OverflowPolicy, RecordTap,
    TapFactory,
};
use crate::rig::{ConfigTransport, Hardware};
use crate::run::{
    MockLink, Pace, Route, check_in_process, drive_devices, drive_in_process, drive_mock,
};

const EMBEDDED_SIM: &str = include_str!("../../../../rig-config/sim.toml");

/// The plan and texts a run's arguments describe.
fn inputs_from_args(args: &RunArgs) -> Result<ExperimentInputs> {
    let (config_text, config_name) = match &args.config {
        Some(path) => (crate::files::read_text(path)?, path.display().to_string()),
        None => (
            EMBEDDED_SIM.to_string(),
            "rig-config/sim.toml (embedded)".to_string(),
        ),
    };
    let class = if args.playback.is_some() {
        ExperimentClass::Playback
    } else if args.protocol.is_some() {
        ExperimentClass::Protocol
    } else {
        ExperimentClass::ClosedLoop
    };
    let read = |path: &Option<PathBuf>| -> Result<Option<String>> {
        Ok(match path {
            Some(p) => Some(crate::files::read_text(p)?),
            None => None,
        })
    };
    let plan = ExperimentPlan {
        class,
        trials: args.trials,
        trial_time_s: args.trial_time,
        rest_s: args.rest,
        force_hold: match args.hold {
            HoldArg::Linear => ForceHoldSetting::Linear,
            HoldArg::Zero => ForceHoldSetting::ZeroOrder,
        },
        coupling_alpha: args.coupling_alpha,
        coupling_speed: args.coupling_speed,
        protocol_time_scale: args.time_scale,
        duration_s: args.duration,
        first_trial: Some(match args.first_trial {
            FirstTrialArg::OnSteadyFlight => FirstTrial::OnSteadyFlight,
            FirstTrialArg::AtFirstSample => FirstTrial::AtFirstSample,
        }),
        segments_wait_for_flight: true,
        clock_per_trial: true,
        playback_waits_for_flight: true,
    };
    plan.validate().map_err(|e| {
        let option = match e.key {
            "trial_time_s" => "--trial-time",
            "rest_s" => "--rest",
            "protocol_time_scale" => "--time-scale",
            "duration_s" => "--duration",
            "coupling_alpha" => "--coupling-alpha",
            "coupling_speed" => "--coupling-speed",
            other => other,
        };
        BadArgument::new(option, format!("must be {}, got {}", e.rule, e.value))
    })?;
    let protocol_text = read(&args.protocol)?;
    let playback_text = read(&args.playback)?;
    // Checked here, so an error names the file given; the log carries
    // their texts under fixed names.
    if let (Some(path), Some(text)) = (&args.protocol, &protocol_text) {
        crate::control::Protocol::parse(text, path)?;
    }
    if let (Some(path), Some(text)) = (&args.playback, &playback_text) {
        crate::control::FlowTrajectory::parse_csv(text, path)?;
    }
    let flight_model_text = read(&args.model)?;
    if let (Some(path), Some(text)) = (&args.model, &flight_model_text) {
        crate::model::LocustModel::parse(text, path)?;
    }
    // The model as the config resolves it, so the log carries its text.
    Ok(ExperimentInputs {
        plan,
        config_text,
        config_name,
        model_text: None,
        flight_model_text,
        protocol_text,
        playback_text,
    })
}

/// Everything a log needs to replay its run: the plan, the config, the
/// model and the files they name, and where and how it ran.
pub fn log_header(
    inputs: &ExperimentInputs,
    setup: &RunSetup,
    transport: &str,
) -> Result<LogHeader> {
    let start_unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let plan_toml = toml::to_string(&inputs.plan).context("cannot write the plan as TOML")?;
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map_or_else(|_| "unknown".to_string(), |h| h.trim().to_string());
    let pairs = |entries: &[(&str, String)]| -> BTreeMap<String, String> {
        entries
            .iter()
            .map(|(k, v)| ((*k).to_string(), v.clone()))
            .collect()
    };
    let mut attachments = vec![
        (
            "plan.toml".to_string(),
            "application/toml".to_string(),
            plan_toml.clone().into_bytes(),
        ),
        (
            "rig-config.toml".to_string(),
            "application/toml".to_string(),
            inputs.config_text.clone().into_bytes(),
        ),
        (
            "model.toml".to_string(),
            "application/toml".to_string(),
            setup
                .insect
                .as_ref()
                .map_or(&setup.model_text, |(_, text)| text)
                .clone()
                .into_bytes(),
        ),
    ];
    // The model flown, when not the config's (`--model`).
    if setup.insect.is_some() {
        attachments.push((
            "flight-model.toml".into(),
            "application/toml".into(),
            setup.model_text.clone().into_bytes(),
        ));
    }
    if let Some(text) = &inputs.protocol_text {
        attachments.push((
            "protocol.toml".into(),
            "application/toml".into(),
            text.clone().into_bytes(),
        ));
    }
    if let Some(text) = &inputs.playback_text {
        attachments.push((
            "playback.csv".into(),
            "text/csv".into(),
            text.clone().into_bytes(),
        ));
    }
    Ok(LogHeader {
        sample_rate_hz: setup.sample_rate_hz,
        start_unix_ns,
        metadata: vec![
            (
                "tether".to_string(),
                pairs(&[
                    ("version", env!("CARGO_PKG_VERSION").to_string()),
                    ("git_revision", crate::log::GIT_REVISION.to_string()),
                    ("host", host),
                    ("start_unix_ns", start_unix_ns.to_string()),
                    (
                        "command_line",
                        std::env::args().collect::<Vec<_>>().join(" "),
                    ),
                    ("transport", transport.to_string()),
                ]),
            ),
            (
                "run".to_string(),
                pairs(&[
                    ("config", inputs.config_name.clone()),
                    ("locust", setup.model.name.clone()),
                    (
                        "config_locust",
                        setup
                            .insect
                            .as_ref()
                            .map_or(setup.model.name.clone(), |(m, _)| m.name.clone()),
                    ),
                    ("sample_rate_hz", setup.sample_rate_hz.to_string()),
                    ("actuators", setup.host.stages.label().to_string()),
                    ("trim_alpha_rad", setup.trim.alpha.to_string()),
                    ("trim_speed_m_per_s", setup.trim.speed.to_string()),
                    ("plan", plan_toml),
                ]),
            ),
        ],
        attachments,
    })
}

/// How and where a run executes: what `tether run`'s arguments say, and
/// what a replay to the platform sets.
pub struct Execution {
    /// Publishes live state and takes operator commands on the services
    /// of this rig name (`None`: neither).
    pub rig: Option<String>,
    /// How to reach the simulated rig (`None`: in process, or the devices
    /// of a real rig's config).
    pub transport: Option<TransportArg>,
    /// The SocketCAN interface of `TransportArg::MockCan`.
    pub can_interface: String,
    pub cpu: Option<usize>,
    pub out_dir: PathBuf,
    pub name: String,
    pub log: LogOptions,
    /// Silence on the balance stream for longer than this stops motion.
    pub stream_watchdog: Duration,
    /// Where the mock balance writes its ground truth (tests).
    pub mock_truth: Option<PathBuf>,
    /// Serve the Foxglove live view (`None`: no server).
    pub live: Option<crate::live::foxglove::LiveViewOptions>,
    /// How the simulated rig in process keeps time.
    pub pace: Pace,
}

/// The shortest part `--log-split-s` may ask for, s: a split bounds the
/// writer's index over minutes; a part of a few samples is a file a few
/// dozen samples long (0.001 s made 5,500 files, 639 MB, of 5.5 s).
const MIN_LOG_SPLIT_S: f64 = 0.1;

/// The longest, s: a year.
const MAX_LOG_SPLIT_S: f64 = 3.2e7;

pub fn run(args: RunArgs) -> Result<RunReport> {
    terminal::stop_on_ctrl_c();
    let split = args.log_split_s;
    if !(split == 0.0 || (MIN_LOG_SPLIT_S..=MAX_LOG_SPLIT_S).contains(&split)) {
        return Err(BadArgument::new(
            "--log-split-s",
            format!(
                "must be 0 (one file) or {MIN_LOG_SPLIT_S} to {MAX_LOG_SPLIT_S:e} s, found {split}"
            ),
        )
        .into());
    }
    let name = run_name(&args)?;
    let inputs = inputs_from_args(&args)?;
    // The config's [run] section, unless the command line overrides it.
    let section =
        crate::rig::RigSpec::parse(&inputs.config_text, Path::new(&inputs.config_name))?.run;
    let transport = args.transport.or(match section.transport {
        Some(ConfigTransport::MockSerial) => Some(TransportArg::MockSerial),
        Some(ConfigTransport::MockCan) => Some(TransportArg::MockCan),
        Some(ConfigTransport::InProcess) => Some(TransportArg::InProcess),
        None => None,
    });
    let live = (args.live.is_some() || section.live.is_some()).then(|| {
        let config = section.live.clone().unwrap_or_default();
        let defaults = crate::live::foxglove::LiveViewOptions::default();
        crate::live::foxglove::LiveViewOptions {
            address: args
                .live
                .flatten()
                .or(config.address)
                .unwrap_or(defaults.address),
            rate_hz: args
                .live_rate_hz
                .or(config.rate_hz)
                .unwrap_or(defaults.rate_hz),
            ..defaults
        }
    });
    // The address from the command line or the config's [run.live].
    if let Some(options) = &live
        && !options.address.ip().is_loopback()
    {
        say!(
            "WARNING: the live view on {} is not loopback, and its server has no authentication: anyone who reaches that address sees the rig's state",
            options.address
        );
    }
    let execution = Execution {
        live,
        pace: if args.as_fast_as_possible {
            Pace::AsFastAsPossible
        } else {
            Pace::WallClock
        },
        rig: Some(args.rig.clone()),
        transport,
        can_interface: args
            .can_interface
            .clone()
            .or(section.can_interface)
            .unwrap_or_else(|| "vcan0".to_string()),
        cpu: args.cpu,
        stream_watchdog: Duration::from_millis(args.stream_watchdog_ms),
        mock_truth: args.mock_truth.clone(),
        out_dir: args.out_dir.clone(),
        name,
        log: LogOptions {
            queue_capacity: args.log_queue,
            overflow: match args.log_overflow {
                LogOverflowArg::Stop => OverflowPolicy::Stop,
                LogOverflowArg::Continue => OverflowPolicy::Continue,
            },
            throttle: (args.log_throttle_us > 0)
                .then(|| Duration::from_micros(args.log_throttle_us)),
            fail_after_bytes: args.log_fail_after_bytes,
            split_every_s: (args.log_split_s > 0.0).then_some(args.log_split_s),
            compression: match args.log_compression {
                LogCompressionArg::Lz4 => LogCompression::Lz4,
                LogCompressionArg::Zstd => LogCompression::Zstd { level: 0 },
            },
            ..LogOptions::default()
        },
    };
    execute(&inputs, &execution)
}

/// Runs an experiment on the simulated rig, logs it and prints its
/// summary; returns how it ended and where its log is. A recording of
/// that name that exists is never replaced: the run is refused.
pub fn execute(inputs: &ExperimentInputs, execution: &Execution) -> Result<RunReport> {
    let (mut experiment, setup) = build_experiment(inputs)?;
    let rate = setup.sample_rate_hz;
    let route = route_of(&setup.hardware, execution, &inputs.config_name)?;
    let what = match inputs.plan.class {
        ExperimentClass::ClosedLoop => format!(
            "closed-loop virtual free flight (class 3), {} trials",
            inputs.plan.trials
        ),
        ExperimentClass::Protocol => "class 1 protocol".to_string(),
        ExperimentClass::Playback => "class 2 playback".to_string(),
    };
    let stages = setup.host.stages.label();
    let transport = route.describe();
    match route {
        Route::Devices(_) => say!(
            "tether run: {what} with locust {} on the rig's devices ({stages} stages, {rate} Hz, {transport})",
            setup.model.name
        ),
        _ => say!(
            "tether run: {what} with locust {} on the simulated rig ({stages} actuators, {rate} Hz, {transport})",
            setup.model.name
        ),
    }
    if let Some((insect, _)) = &setup.insect {
        say!(
            "the loop flies model {} (--model); the config's locust {} is {}",
            setup.model.name,
            insect.name,
            if matches!(setup.hardware, Hardware::Simulated(_)) {
                "the insect simulated"
            } else {
                "not flown"
            }
        );
    }
    say!(
        "trim: forward-flight equilibrium alpha {:.2} deg, U {:.3} m/s, theta {:.2} deg",
        setup.trim.alpha.to_degrees(),
        setup.trim.speed,
        setup.trim.theta.to_degrees()
    );
    let out_dir = &execution.out_dir;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    check_name(&execution.name)?;
    if let Some(path) = existing_recording(out_dir, &execution.name) {
        return Err(RecordingExists { path }.into());
    }
    let log_path = out_dir.join(format!("{}.mcap", execution.name));
    if let Some(rig) = &execution.rig
        && crate::live::rig_in_use(rig).map_err(|e| anyhow!(e))?
    {
        bail!(
            "rig '{rig}' is already running: another tether run publishes tether/{rig}/state; give this run its own --rig"
        );
    }
    let header = log_header(inputs, &setup, &transport)?;
    // The live view binds before the loop starts, so a taken port stops
    // the run here rather than leaving the operator without a view.
    let (view, foxglove_tap) = match &execution.live {
        Some(options) => {
            let (view, tap) = crate::live::foxglove::LiveView::start(
                options,
                header.start_unix_ns,
                setup.sample_rate_hz,
            )?;
            say!(
                "live view: Foxglove WebSocket on ws://{} (Open connection > Foxglove WebSocket; layout rig-config/foxglove-layout.json), {} samples/s",
                view.address(),
                options.rate_hz
            );
            (Some(view), Some(tap))
        }
        None => (None, None),
    };
    let rig = execution.rig.clone();
    let starting_phase = experiment.starting_phase();
    if rig.is_some() {
        crate::live::remove_dead_nodes();
    }
    let tap: Option<TapFactory> =
        (rig.is_some() || foxglove_tap.is_some()).then(|| -> TapFactory {
            Box::new(move || {
                let mut taps: Vec<Box<dyn RecordTap>> = Vec::new();
                if let Some(rig) = rig {
                    match crate::live::LiveTap::new(&rig) {
                        Ok(tap) => taps.push(Box::new(tap.starting_in(starting_phase))),
                        Err(e) => say!("live state not published: {e}"),
                    }
                }
                if let Some(tap) = foxglove_tap {
                    taps.push(Box::new(tap));
                }
                (!taps.is_empty()).then(|| Box::new(taps) as Box<dyn RecordTap>)
            })
        });
    let (writer, sink) =
        LogWriter::start(&log_path, header, execution.log.clone(), tap).map_err(|e| anyhow!(e))?;
    // Operator commands from `tether ctl`, for as long as the run lasts.
    let listener_done = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<RunReport> {
        if let Some(rig) = &execution.rig {
            let done = &listener_done;
            scope.spawn(move || {
                if let Err(e) = crate::live::listen_for_commands(rig, done) {
                    say!("operator commands not taken: {e}");
                }
            });
            say!("live: state on tether/{rig}/state; `tether ctl --rig {rig} hold|resume|stop`");
        }
        let result = drive_and_report(
            inputs,
            execution,
            &route,
            &setup,
            &mut experiment,
            (writer, sink, view),
            &log_path,
        );
        listener_done.store(true, std::sync::atomic::Ordering::Relaxed);
        result
    })
}

/// The config's hardware, reached as the command line says.
fn route_of<'a>(hardware: &'a Hardware, execution: &Execution, config: &str) -> Result<Route<'a>> {
    Ok(match (hardware, execution.transport) {
        (Hardware::Simulated(rig), None | Some(TransportArg::InProcess)) => {
            check_in_process(rig)
                .map_err(|e| BadArgument::new("--transport", format!("{config}: {e}")))?;
            Route::InProcess(rig, execution.pace)
        }
        _ if execution.pace == Pace::AsFastAsPossible => {
            return Err(BadArgument::new(
                "--as-fast-as-possible",
                format!(
                    "{config}: only the simulated rig in process can fly faster than its \
                     balance's rate; a mock process or real devices run at theirs"
                ),
            )
            .into());
        }
        (Hardware::Simulated(_), Some(TransportArg::MockSerial)) => Route::Mock(MockLink::Serial),
        (Hardware::Simulated(_), Some(TransportArg::MockCan)) => {
            Route::Mock(MockLink::Can(execution.can_interface.clone()))
        }
        (Hardware::Devices(devices), None) => Route::Devices(devices),
        (Hardware::Devices(_), Some(_)) => bail!(
            "{config} describes real devices, and --transport chooses how to reach the simulated rig: drop --transport, or use a config with [sim]"
        ),
    })
}

/// Drives the experiment on the rig, closes the log and reports.
fn drive_and_report(
    inputs: &ExperimentInputs,
    execution: &Execution,
    route: &Route<'_>,
    setup: &RunSetup,
    experiment: &mut Experiment,
    (writer, mut sink, view): (LogWriter, LogSink, Option<crate::live::foxglove::LiveView>),
    log_path: &Path,
) -> Result<RunReport> {
    let (rate, out_dir) = (setup.sample_rate_hz, &execution.out_dir);
    let config_copy = out_dir.join(format!("{}.rig.toml", execution.name));
    let driven = match route {
        Route::InProcess(rig, pace) => {
            sink.add_metadata(
                "scheduling",
                [("loop".to_string(), route.describe())].into(),
            );
            // The simulated clock waits for the log; a real rig cannot.
            sink.wait_when_full(true);
            drive_in_process(experiment, setup, (rig, *pace), &mut sink, &CliOperator)
        }
        Route::Mock(link) => {
            write_new(&config_copy, inputs.config_text.as_bytes())?;
            drive_mock(
                experiment,
                setup,
                &config_copy,
                link,
                (execution.cpu, execution.stream_watchdog),
                execution.mock_truth.as_deref(),
                &mut sink,
                &CliOperator,
            )
        }
        Route::Devices(devices) => drive_devices(
            experiment,
            setup,
            devices,
            (execution.cpu, execution.stream_watchdog),
            &mut sink,
            &CliOperator,
        ),
    };
    let report = writer.finish(sink);
    let outcome = match driven {
        Ok(outcome) => outcome,
        Err(error) if report.samples == 0 => {
            // Nothing recorded: the files are this run's own (created
            // new), and a log with no sample would only shadow the name.
            let mut created = report.parts.clone();
            if created.is_empty() {
                created.push(log_path.to_owned());
            }
            if matches!(route, Route::Mock(_)) {
                created.push(config_copy);
            }
            for path in &created {
                match std::fs::remove_file(path) {
                    Ok(()) => say!("no sample was recorded: removed {}", path.display()),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => say!("cannot remove {}: {e}", path.display()),
                }
            }
            return Err(error);
        }
        Err(error) => return Err(error),
    };
    if let Some(stop) = &outcome.stop {
        say_link_stop(stop);
    }
    if let Some(link) = &outcome.link {
        say_link_report(link, rate);
    }
    print_summary(experiment, &report, rate, &outcome);
    // The writer has ended and dropped its tap, so the publisher drains
    // what it has and stops.
    if let Some(view) = view {
        let live = view.finish();
        say!(
            "live view: {} records published, {} dropped by its full queue (the log is unaffected)",
            live.forwarded,
            live.dropped
        );
    }
    match &report.error {
        Some(error) => say!(
            "LOG WRITE FAILED: {error}; motion was stopped; {} holds what was written before ({:.1} MB)",
            log_path.display(),
            report.bytes as f64 / 1e6
        ),
        None => say!(
            "wrote {} ({} messages, {:.1} MB{})",
            log_path.display(),
            report.messages,
            report.bytes as f64 / 1e6,
            match report.parts.len() {
                0 | 1 => String::new(),
                n => format!(", in {n} parts to {}", report.parts[n - 1].display()),
            }
        ),
    }
    if inputs.plan.class == ExperimentClass::ClosedLoop && report.error.is_none() {
        let png = out_dir.join(format!("{}.png", execution.name));
        if crate::cli::commands::plot_log::state_figure(log_path, &png)? {
            say!("wrote {}", png.display());
        }
        if let Experiment::ClosedLoop(closed) = &*experiment {
            let simulated = matches!(setup.hardware, Hardware::Simulated(_));
            terminal::say_outcome(&closed.session, &setup.model, simulated, log_path);
        }
    }
    Ok(RunReport {
        log: log_path.to_owned(),
        end: experiment.end(),
        operator_stop: outcome.operator_stop,
        log_failure: report.error.clone(),
    })
}

/// Writes a file that must not exist yet: a run never replaces one.
fn write_new(path: &Path, contents: &[u8]) -> Result<()> {
    use std::io::Write as _;
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .and_then(|mut file| file.write_all(contents))
        .with_context(|| format!("cannot write {}", path.display()))
}
