//! `tether run`: the three experiment classes on the rig a config
//! describes, every sample logged to MCAP. This file maps the command
//! line onto a run (`crate::run`) and prints what it reports.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};

use crate::cli::exit::{BadArgument, RecordingExists, RunReport};
use crate::cli::{FirstTrialArg, HoldArg, LogOverflowArg, RunArgs, TransportArg};
use crate::control::{
    Experiment, ExperimentClass, ExperimentInputs, ExperimentPlan, ForceHoldSetting,
    MODEL_DIVERGENCE_RAD, Phase, RunSetup, TrialEnd, build_experiment,
};
use crate::control::{FirstTrial, OperatorCommand};
use crate::log::{
    LogHeader, LogOptions, LogSink, LogWriter, OverflowPolicy, RecordTap, TapFactory, WriterReport,
};
use crate::rig::{ConfigTransport, Hardware};
use crate::run::{
    DriveOutcome, LinkReport, LinkStop, MockLink, Operator, Route, RunNote, check_in_process,
    drive_devices, drive_in_process, drive_mock,
};

const EMBEDDED_SIM: &str = include_str!("../../../rig-config/sim.toml");

/// Set by Ctrl-C or SIGTERM: the loop ends the session cleanly, the log is
/// flushed and the summary printed.
static STOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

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
    };
    plan.validate()
        .map_err(|e| BadArgument::new("the plan's arguments", e))?;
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
}

/// The shortest part `--log-split-s` may ask for, s: a split bounds the
/// writer's index over minutes; a part of a few samples is a file a few
/// dozen samples long (0.001 s made 5,500 files, 639 MB, of 5.5 s).
const MIN_LOG_SPLIT_S: f64 = 0.1;

/// The longest, s: a year.
const MAX_LOG_SPLIT_S: f64 = 3.2e7;

/// A run's name stem, checked: it names files in `--out-dir`.
fn check_name(name: &str) -> Result<(), BadArgument> {
    if name.is_empty() || name == "." || name == ".." || name.contains(['/', '\\', '\0']) {
        return Err(BadArgument::new(
            "--name",
            format!("{name:?} is not a file name stem (non-empty, no '/')"),
        ));
    }
    Ok(())
}

/// The default name: `run-` and the UTC date and time the run started,
/// `run-2026-12-24T03-40-12` (no `:`, which some file systems refuse).
fn default_run_name(now: std::time::SystemTime) -> String {
    let seconds = now
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (year, month, day, hour, minute, second) = crate::clock::utc_date_time(seconds);
    format!("run-{year:04}-{month:02}-{day:02}T{hour:02}-{minute:02}-{second:02}")
}

/// The files a run named `name` writes in `dir`: its log (and the log's
/// parts, `name.002.mcap`, ...), its figure and its config copy.
fn existing_recording(dir: &Path, name: &str) -> Option<PathBuf> {
    // A file, or a link to one (a directory is no recording, and nothing
    // can be created over it either).
    let taken = |path: &Path| path.symlink_metadata().is_ok_and(|m| !m.is_dir());
    let fixed = ["mcap", "png", "rig.toml"]
        .iter()
        .map(|ext| dir.join(format!("{name}.{ext}")))
        .find(|path| taken(path));
    fixed.or_else(|| {
        let prefix = format!("{name}.");
        std::fs::read_dir(dir).ok()?.flatten().find_map(|entry| {
            let file = entry.file_name().to_string_lossy().into_owned();
            let part = file.strip_prefix(&prefix)?.strip_suffix(".mcap")?;
            let numbered = part.len() == 3 && part.bytes().all(|b| b.is_ascii_digit());
            (numbered && taken(&entry.path())).then(|| entry.path())
        })
    })
}

/// This run's name: `--name`, or the date and time; a default name
/// already taken (two runs started in one second) gets `-2`, `-3`, ...
fn run_name(args: &RunArgs) -> Result<String> {
    if let Some(name) = &args.name {
        check_name(name)?;
        return Ok(name.clone());
    }
    let stem = default_run_name(std::time::SystemTime::now());
    let mut name = stem.clone();
    for n in 2.. {
        if existing_recording(&args.out_dir, &name).is_none() {
            break;
        }
        name = format!("{stem}-{n}");
    }
    if name != stem {
        say!(
            "a recording named {stem} exists in {}: this run is {name}",
            args.out_dir.display()
        );
    }
    Ok(name)
}

pub fn run(args: RunArgs) -> Result<RunReport> {
    // A second handler cannot be installed; ignoring that keeps a repeated
    // call (in tests) harmless.
    let _ = ctrlc::set_handler(|| STOP_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed));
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
            Route::InProcess(rig)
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

/// The operator at the terminal: Ctrl-C or SIGTERM, `tether ctl`, and
/// the run's notes printed as they come.
struct CliOperator;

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
fn say_link_stop(stop: &LinkStop) {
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
fn say_link_report(report: &LinkReport, rate: u32) {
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
        Route::InProcess(rig) => {
            sink.add_metadata(
                "scheduling",
                [(
                    "loop".to_string(),
                    "in process, on the sample clock".to_string(),
                )]
                .into(),
            );
            // The simulated clock waits for the log; a real rig cannot.
            sink.wait_when_full(true);
            drive_in_process(experiment, setup, rig, &mut sink, &CliOperator)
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

fn print_summary(experiment: &Experiment, report: &WriterReport, rate: u32, drive: &DriveOutcome) {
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
                other => {
                    say!("the run ended with the session {other:?} (sample budget spent)")
                }
            }
            // A trial waits for steady flight (or a payload calibration):
            // when the first began says how long that took.
            match session.trials.first() {
                Some(first) => say!(
                    "trial 1 began at sample {} ({:.4} s)",
                    first.first_sample,
                    first.first_sample as f64 / f64::from(rate)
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
            say_payload_calibration(&playback.measure);
            say!(
                "played {} s from sample {}{}",
                playback.trajectory.duration(),
                playback.started.map_or("-".to_string(), |s| s.to_string()),
                if playback.measure.faulted {
                    format!(
                        "; STOPPED ON A FAULT{}",
                        sensor_fault_text(&playback.measure)
                    )
                } else {
                    String::new()
                }
            )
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
    match &measure.payload_calibration {
        Some(Ok(fit)) => say!(
            "payload calibration: mass {:.4} g, centre of mass ({:.2}, {:.2}, {:.2}) mm; bias and payload applied before the first sample recorded",
            fit.mass * 1e3,
            fit.centre_of_mass.x * 1e3,
            fit.centre_of_mass.y * 1e3,
            fit.centre_of_mass.z * 1e3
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
