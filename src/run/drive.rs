//! The thin edges of a run: the three routes a run's samples take (the
//! simulated rig in process, the mock as its own process over ptys or
//! CAN, a real rig's devices), each opening what it needs and handing the
//! samples to the loop. Over a link the loop is [`LinkCore`]; this file
//! only reads the devices and the clock for it, on a real-time thread.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};

use firmware_proto::{DriveState, PlatformHeartbeat};

use super::link::{
    BatchStep, HEARTBEAT_WATCHDOG_S, LinkCore, LinkKind, LinkReport, LinkStop, external,
    log_outcome,
};
use crate::balance::BalanceSource;
use crate::control::{
    EventDetail, EventKind, EventRecord, Experiment, LogRecord, OperatorCommand, RunSetup,
    SetpointLatch, TrialEnd, TruthRecord,
};
use crate::log::LogSink;
use crate::platform::Platform;
use crate::rig::{BalanceDevice, Devices, PlatformDevice};
use crate::simulated_rig::{RigConfig, SimulatedRig};

/// What a run tells its operator as it goes, for the CLI to print. The
/// loop thread says nothing else until the loop has ended.
#[derive(Clone, Debug, PartialEq)]
pub enum RunNote {
    /// How the loop thread was scheduled.
    LoopThread(String),
    /// A closed loop over a free-running link is held until it keeps up.
    HeldForLink,
    /// ... and released at this sample.
    Released { sample: u64 },
    /// A note of the balance's start-up (a Net F/T's receive buffer).
    BalanceStart(String),
    /// A note of the platform's start-up.
    PlatformStart(String),
    /// The operator's command, taken at this sample.
    Operator {
        command: OperatorCommand,
        sample: u64,
    },
    /// The loop has ended; what follows is teardown (the soak measures up
    /// to here).
    LoopEnded,
    /// What was done to leave the platform safe.
    PlatformFinish(String),
}

/// Where the operator's notes go, and where its commands come from.
pub trait Operator: Sync {
    fn note(&self, note: RunNote);
    /// The operator's command now, if any.
    fn command(&self) -> Option<OperatorCommand>;
}

/// A device that did not open: attached as context to the opener's
/// error, so the exit status says so.
#[derive(Debug, thiserror::Error)]
#[error("cannot open {device}")]
pub struct DeviceOpenFailed {
    pub device: String,
}

/// How a drive ended, beyond what the experiment knows.
#[derive(Debug, Default)]
pub struct DriveOutcome {
    pub operator_stop: bool,
    /// The log refused a record and the policy is to stop, or failed.
    pub log_stopped: bool,
    /// Why the loop over a link stopped, if it stopped early.
    pub stop: Option<LinkStop>,
    /// What the loop over a link did (none in process).
    pub link: Option<LinkReport>,
}

/// Where a run's samples come from and its commands go.
pub enum Route<'a> {
    InProcess(&'a RigConfig, Pace),
    Mock(MockLink),
    Devices(&'a Devices),
}

/// How the simulated rig in process keeps time. Either way the samples,
/// and so the log, are the same: they are made on the sample clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pace {
    /// No sample before its time on the wall clock, counted from the
    /// run's start, as a balance makes them: `tether monitor`, `tether
    /// ctl` and the live view see the run as they would a rig's. A stall
    /// of this process costs latency: the samples behind are made at once.
    WallClock,
    /// As fast as the loop computes (batch work, tests).
    AsFastAsPossible,
}

/// Holds the in-process loop to the wall clock, a millisecond of samples
/// at a time (a sleep a sample would cost more than the sample).
struct WallClockPacer {
    start_ns: u64,
    period_ns: f64,
    samples_per_wait: u64,
}

impl WallClockPacer {
    fn new(sample_rate_hz: u32) -> Self {
        Self {
            start_ns: crate::clock::monotonic_ns(),
            period_ns: 1e9 / f64::from(sample_rate_hz.max(1)),
            samples_per_wait: u64::from(sample_rate_hz / 1000).max(1),
        }
    }

    /// Before sample `k` is made: waits until its time, if it has not come.
    fn before_sample(&self, k: u64) {
        if !k.is_multiple_of(self.samples_per_wait) {
            return;
        }
        let due = self.start_ns + (k as f64 * self.period_ns) as u64;
        let now = crate::clock::monotonic_ns();
        if due > now {
            std::thread::sleep(Duration::from_nanos(due - now));
        }
    }
}

/// Where the mock process serves the rig.
pub enum MockLink {
    /// On two new ptys (balance and platform).
    Serial,
    /// On this SocketCAN interface, CAN FD.
    Can(String),
}

impl Route<'_> {
    /// For the log and the banner.
    pub fn describe(&self) -> String {
        match self {
            Self::InProcess(_, Pace::WallClock) => "in process, in real time".into(),
            Self::InProcess(_, Pace::AsFastAsPossible) => {
                "in process, as fast as it computes".into()
            }
            Self::Mock(MockLink::Serial) => "mock process over ptys, lockstep".into(),
            Self::Mock(MockLink::Can(_)) => "mock process over CAN FD, lockstep".into(),
            Self::Devices(d) => format!(
                "balance on {}, platform on {}, free-running",
                describe_balance(&d.balance),
                describe_platform(&d.platform)
            ),
        }
    }
}

/// A fault in the rig config that acts on a link, which a run in process
/// does not have: refused, rather than logged as injected while it
/// changes nothing.
#[derive(Debug, thiserror::Error)]
#[error(
    "sim.faults[{index}] (kind = \"{kind}\") acts on, or is seen through, the link between the rig and the host, and a run in process has none; fly it over the mock's link (--transport mock-serial or mock-can), where it acts on the wire"
)]
pub struct FaultNeedsALink {
    pub index: usize,
    pub kind: &'static str,
}

/// Whether the simulated rig's faults all act in process.
pub fn check_in_process(rig_config: &RigConfig) -> Result<(), FaultNeedsALink> {
    match rig_config
        .faults
        .iter()
        .position(|f| f.fault.needs_a_link())
    {
        Some(index) => Err(FaultNeedsALink {
            index,
            kind: rig_config.faults[index].fault.kind_name(),
        }),
        None => Ok(()),
    }
}

/// The platform's heartbeat in process, watched as the link core watches
/// a device's: a drive fault, or no heartbeat for the watchdog's window,
/// stops the run.
struct HeartbeatWatch {
    last_beat_sample: u64,
    window_samples: u64,
}

impl HeartbeatWatch {
    fn new(sample_rate_hz: u32) -> Self {
        Self {
            last_beat_sample: 0,
            window_samples: (HEARTBEAT_WATCHDOG_S * f64::from(sample_rate_hz)) as u64,
        }
    }

    /// After sample `k`, what the platform's heartbeat says.
    fn after_sample(&mut self, k: u64, heartbeat: Option<PlatformHeartbeat>) -> Option<LinkStop> {
        match heartbeat {
            Some(beat) if beat.state == DriveState::Fault => Some(LinkStop::PlatformFault {
                samples: k + 1,
                code: beat.fault_code,
                text: None,
            }),
            Some(_) => {
                self.last_beat_sample = k;
                None
            }
            None if k - self.last_beat_sample > self.window_samples => {
                Some(LinkStop::HeartbeatLost {
                    samples: k + 1,
                    window_samples: self.window_samples,
                })
            }
            None => None,
        }
    }
}

/// The simulated rig in this process, on the sample clock.
pub fn drive_in_process(
    experiment: &mut Experiment,
    setup: &RunSetup,
    (rig_config, pace): (&RigConfig, Pace),
    sink: &mut LogSink,
    operator: &dyn Operator,
) -> Result<DriveOutcome> {
    // The simulated insect: the config's locust, whatever model the loop
    // flies (`tether run --model`).
    let insect = setup
        .insect
        .as_ref()
        .map_or(&setup.model, |(model, _)| model);
    check_in_process(rig_config)?;
    let mut rig = SimulatedRig::new(insect, rig_config.clone());
    let mut latch = SetpointLatch::for_platform(
        rig_config.setpoint_latency_samples,
        setup.sample_rate_hz,
        experiment.command(),
    );
    let mut drive = DriveOutcome::default();
    let mut heartbeat = HeartbeatWatch::new(setup.sample_rate_hz);
    let mut injected_seen = 0;
    let pacer = (pace == Pace::WallClock).then(|| WallClockPacer::new(setup.sample_rate_hz));
    for k in 0..setup.sample_budget {
        if let Some(pacer) = &pacer {
            pacer.before_sample(k);
        }
        if let Some(command) = operator.command().filter(|_| !drive.operator_stop) {
            // A stop lets the session wind down on the samples that follow.
            drive.operator_stop |= command == OperatorCommand::Stop;
            operator.note(RunNote::Operator { command, sample: k });
            external(
                sink,
                experiment,
                k,
                EventKind::Operator,
                EventDetail::Operator(command),
            );
        }
        let command = *latch.in_force_at(k);
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        // The mock's ground truth: each injected fault as it begins.
        for fault in &rig.faults().log[injected_seen..] {
            let _ = sink.push(LogRecord::event(EventRecord {
                sample: fault.start_sample,
                kind: EventKind::InjectedFault,
                detail: EventDetail::Injected {
                    fault: fault.fault,
                    end_sample: fault.end_sample,
                },
            }));
        }
        injected_seen = rig.faults().log.len();
        let input = truth.sample_input(k, &sample);
        let mut outcome = experiment.on_sample_timed(&input);
        outcome.record.truth = Some(TruthRecord {
            wingbeat_phase: truth.locust.phase,
            forces: truth.locust.forces,
            alpha: truth.alpha,
            speed: truth.speed,
        });
        latch.sent(k, outcome.command);
        drive.log_stopped |= log_outcome(sink, experiment, &outcome, drive.log_stopped);
        if outcome.done || drive.log_stopped {
            break;
        }
        if let Some(stop) = heartbeat.after_sample(k, rig.platform_heartbeat()) {
            if let LinkStop::PlatformFault { code, .. } = stop {
                sink.add_metadata(
                    "platform_fault",
                    [
                        ("sample".to_string(), (k + 1).to_string()),
                        ("code".to_string(), format!("{code:#06x}")),
                        ("text".to_string(), String::new()),
                    ]
                    .into(),
                );
            }
            external(
                sink,
                experiment,
                k + 1,
                EventKind::Fault { external: true },
                EventDetail::TrialEnd(TrialEnd::PlatformFault),
            );
            drive.stop = Some(stop);
            break;
        }
    }
    operator.note(RunNote::LoopEnded);
    Ok(drive)
}

/// Kills the mock when the run ends, however it ends.
struct MockProcess(Child);

impl Drop for MockProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the loop against the mock as a separate process, over ptys or
/// CAN, lockstep.
#[allow(clippy::too_many_arguments)]
pub fn drive_mock(
    experiment: &mut Experiment,
    setup: &RunSetup,
    config: &Path,
    link: &MockLink,
    (cpu, stream_watchdog): (Option<usize>, Duration),
    mock_truth: Option<&Path>,
    sink: &mut LogSink,
    operator: &dyn Operator,
) -> Result<DriveOutcome> {
    let rate = setup.sample_rate_hz;
    let limit = setup.sample_budget;
    let exe = std::env::current_exe()
        .context("cannot find the tether binary to start the mock balance")?;
    let seconds = format!("{}", limit as f64 / f64::from(rate) + 1.0);
    let mut command = Command::new(exe);
    command.arg("mock-balance");
    match link {
        MockLink::Serial => command.arg("--serial"),
        MockLink::Can(interface) => command.args(["--can", interface]),
    };
    // Lockstep: each sample waits for the command from the one before, so
    // the stages' motion is exactly what their model makes of the commands
    // in force, whatever the OS does.
    command
        .args([
            "--lockstep",
            "--trim-equilibrium",
            "--duration",
            &seconds,
            "--exit-with-parent",
            &std::process::id().to_string(),
            "--config",
        ])
        .arg(config);
    if let Some(path) = mock_truth {
        command.arg("--truth").arg(path);
    }
    let mut child = command
        .stdout(Stdio::piped())
        .spawn()
        .context("cannot start tether mock-balance")?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| anyhow!("mock balance has no stdout"))?;
    let mut mock = MockProcess(child);
    let mut lines = BufReader::new(stdout).lines();
    let mock_device = || DeviceOpenFailed {
        device: match link {
            MockLink::Serial => "the mock balance's ptys".to_string(),
            MockLink::Can(interface) => format!("the mock balance on {interface}"),
        },
    };
    let mut announced = |prefix: &str| -> Result<String> {
        let line = lines
            .next()
            .ok_or_else(|| anyhow!("mock balance exited before announcing its ports"))
            .with_context(mock_device)??;
        line.strip_prefix(prefix)
            .map(str::to_string)
            .ok_or_else(|| anyhow!("unexpected mock output {line:?}"))
    };
    // The mock's ports, opened as a real rig's devices are.
    let devices = match link {
        MockLink::Serial => {
            let balance_path = announced("serial: ")?;
            let platform_path = announced("platform: ")?;
            Devices {
                balance: BalanceDevice::Serial {
                    path: balance_path,
                    baud: 3_000_000,
                },
                platform: PlatformDevice::Serial {
                    path: platform_path,
                    baud: 3_000_000,
                },
            }
        }
        MockLink::Can(interface) => {
            announced("can: ")?;
            Devices {
                balance: BalanceDevice::Can {
                    interface: interface.clone(),
                    layout: crate::balance::CanLayout::Fd,
                    timing: firmware_proto::can::BusTiming {
                        nominal_bps: 1_000_000,
                        data_bps: Some(8_000_000),
                    },
                    max_bus_load: 0.9,
                },
                platform: PlatformDevice::Can {
                    interface: interface.clone(),
                },
            }
        }
    };
    let OpenDevices {
        mut balance,
        mut platform,
        ..
    } = open_devices(&devices, rate)?;
    let outcome = drive_link(
        experiment,
        setup,
        (balance.as_mut(), platform.as_mut()),
        true,
        (cpu, stream_watchdog),
        sink,
        operator,
    );
    finish_platform(platform.as_mut(), &outcome, sink, operator);
    // A link that fails is often the device gone: say so, and how.
    let outcome = outcome.map_err(|e| match mock.0.try_wait() {
        Ok(Some(status)) => e.context(format!("the mock balance had exited ({status})")),
        _ => e,
    });
    drop(mock);
    outcome
}

/// The balance and the platform a link names, opened, with what each
/// driver noted as it opened it.
pub(super) struct OpenDevices {
    pub balance: Box<dyn BalanceSource + Send>,
    pub platform: Box<dyn Platform + Send>,
    pub balance_notes: Vec<String>,
    pub platform_notes: Vec<String>,
}

/// Opens the devices; a failure is a device that did not open.
pub(super) fn open_devices(devices: &Devices, rate: u32) -> Result<OpenDevices> {
    let (balance, balance_notes) =
        crate::rig::open_balance(&devices.balance, rate).with_context(|| DeviceOpenFailed {
            device: format!("the balance on {}", describe_balance(&devices.balance)),
        })?;
    let (platform, platform_notes) =
        crate::rig::open_platform(&devices.platform).with_context(|| DeviceOpenFailed {
            device: format!("the platform on {}", describe_platform(&devices.platform)),
        })?;
    Ok(OpenDevices {
        balance,
        platform,
        balance_notes,
        platform_notes,
    })
}

pub(super) fn describe_balance(device: &BalanceDevice) -> String {
    match device {
        BalanceDevice::Serial { path, baud } => format!("{path} at {baud} Bd"),
        BalanceDevice::Can {
            interface, layout, ..
        } => format!("{interface} ({layout:?})"),
        BalanceDevice::Netft { address, .. } => {
            format!("a Net F/T at {address} (RDT over UDP)")
        }
    }
}

pub(super) fn describe_platform(device: &PlatformDevice) -> String {
    match device {
        PlatformDevice::Serial { path, baud } => format!("{path} at {baud} Bd"),
        PlatformDevice::Can { interface } => interface.clone(),
        PlatformDevice::Cia402 { interface, config } => {
            format!(
                "{interface} (CiA 402 pitch drive, node {})",
                config.node.get()
            )
        }
    }
}

/// Runs the loop on a real rig's devices: the balance free-runs on its
/// own clock and the platform latches each command for its tick.
pub fn drive_devices(
    experiment: &mut Experiment,
    setup: &RunSetup,
    devices: &Devices,
    (cpu, stream_watchdog): (Option<usize>, Duration),
    sink: &mut LogSink,
    operator: &dyn Operator,
) -> Result<DriveOutcome> {
    let OpenDevices {
        mut balance,
        mut platform,
        balance_notes,
        platform_notes: notes,
    } = open_devices(devices, setup.sample_rate_hz)?;
    for note in balance_notes {
        operator.note(RunNote::BalanceStart(note));
    }
    for note in &notes {
        operator.note(RunNote::PlatformStart(note.clone()));
    }
    sink.add_metadata(
        "platform_start",
        notes
            .iter()
            .enumerate()
            .map(|(i, n)| (format!("{i:02}"), n.clone()))
            .collect(),
    );
    let outcome = drive_link(
        experiment,
        setup,
        (balance.as_mut(), platform.as_mut()),
        false,
        (cpu, stream_watchdog),
        sink,
        operator,
    );
    finish_platform(platform.as_mut(), &outcome, sink, operator);
    outcome
}

/// Leaves the platform safe once the loop is over, however it ended, and
/// says what was done to the operator and in the log.
fn finish_platform(
    platform: &mut (dyn Platform + Send),
    outcome: &Result<DriveOutcome>,
    sink: &LogSink,
    operator: &dyn Operator,
) {
    let note = if platform.has_lifecycle() {
        // A run that ended on anything but its plan quick-stops first.
        let after_fault = match outcome {
            Ok(drive) => drive
                .stop
                .as_ref()
                .is_some_and(|stop| !matches!(stop, LinkStop::Done | LinkStop::Operator)),
            Err(_) => true,
        };
        match super::lifecycle::wind_down(platform, after_fault, &crate::clock::monotonic_ns) {
            Ok(done) => done,
            Err(e) => format!("NOT LEFT SAFE at the end: {e}"),
        }
    } else {
        match platform.finish() {
            Ok(None) => return,
            Ok(Some(note)) => note,
            Err(e) => format!("NOT LEFT SAFE at the end: {e}"),
        }
    };
    operator.note(RunNote::PlatformFinish(note.clone()));
    sink.add_metadata("platform_finish", [("note".to_string(), note)].into());
}

/// The loop over a balance and a platform link, on a thread of its own,
/// real-time where the machine allows: the devices read, the clock read,
/// and everything decided by [`LinkCore`].
fn drive_link(
    experiment: &mut Experiment,
    setup: &RunSetup,
    (balance, platform): (&mut (dyn BalanceSource + Send), &mut (dyn Platform + Send)),
    lockstep: bool,
    (cpu, stream_watchdog): (Option<usize>, Duration),
    sink: &mut LogSink,
    operator: &dyn Operator,
) -> Result<DriveOutcome> {
    let rate = setup.sample_rate_hz;
    let limit = setup.sample_budget;
    std::thread::scope(|scope| {
        scope
            .spawn(|| -> Result<DriveOutcome> {
                let realtime = crate::rt::enter_realtime(80, cpu);
                operator.note(RunNote::LoopThread(realtime.to_string()));
                sink.add_metadata(
                    "scheduling",
                    [("loop".to_string(), realtime.to_string())].into(),
                );
                let now = crate::clock::monotonic_ns;
                // Identify, find the pose, enable: each observed, before
                // the balance streams.
                let start_pose = if platform.has_lifecycle() {
                    let up = super::lifecycle::bring_up(balance, platform, setup, &now)?;
                    let balance_said = up.balance.map_or_else(
                        || "balance (no identity in its protocol: checked against its config)".to_string(),
                        |b| {
                            format!(
                                "balance {} (firmware {:?}, {} Hz)",
                                b.serial_number, b.firmware_version, b.sample_rate_hz
                            )
                        },
                    );
                    let note = format!(
                        "{balance_said} and platform {} (firmware {:?}, latch {} ticks) identified as the rig config says; the stage stood at pitch {:.4} rad, surge {:.4} m, heave {:.4} m, {:?}{}",
                        up.platform.serial_number,
                        up.platform.firmware_version,
                        up.platform.latch_ticks,
                        up.start_pose.pitch,
                        up.start_pose.surge,
                        up.start_pose.heave,
                        up.found,
                        if up.found == firmware_proto::DriveState::Enabled {
                            ""
                        } else {
                            "; enabled"
                        }
                    );
                    operator.note(RunNote::PlatformStart(note.clone()));
                    sink.add_metadata(
                        "platform_lifecycle",
                        [
                            ("bring_up".to_string(), note),
                            ("found".to_string(), format!("{:?}", up.found)),
                        ]
                        .into(),
                    );
                    Some(up.start_pose)
                } else {
                    None
                };
                let start_stream = firmware_proto::Message::BalanceCommand(
                    firmware_proto::BalanceCommand::StartStream,
                );
                balance.send(&start_stream)?;
                let mut last_start_sent = Instant::now();
                let mut drive = DriveOutcome::default();
                let kind = LinkKind::of(platform, lockstep, stream_watchdog);
                let mut core = LinkCore::start(experiment, setup, kind, start_pose, sink, now());
                if core.held_for_link() {
                    operator.note(RunNote::HeldForLink);
                }
                let mut batch = Vec::with_capacity(4096);
                let deadline = Instant::now()
                    + Duration::from_secs_f64(limit as f64 / f64::from(rate) * 20.0 + 30.0);
                while !core.budget_spent() && Instant::now() < deadline {
                    if let Some(command) = operator.command().filter(|_| !drive.operator_stop) {
                        drive.operator_stop |= command == OperatorCommand::Stop;
                        operator.note(RunNote::Operator {
                            command,
                            sample: core.samples(),
                        });
                        if core.obey(experiment, command, sink) {
                            drive.stop = Some(LinkStop::Operator);
                            break;
                        }
                    }
                    batch.clear();
                    balance.poll(Duration::from_millis(10), &mut |s, _| batch.push(s))?;
                    if batch.is_empty() {
                        if core.samples() == 0
                            && last_start_sent.elapsed() > Duration::from_millis(100)
                        {
                            // A device may not have been listening yet.
                            balance.send(&start_stream)?;
                            last_start_sent = Instant::now();
                        }
                        if let Some(stop) = core.on_silence(
                            experiment,
                            sink,
                            now(),
                            balance.stats().rejected_frames(),
                        ) {
                            drive.stop = Some(stop);
                            break;
                        }
                        continue;
                    }
                    let BatchStep { stop, released_at } =
                        core.on_batch(experiment, &batch, platform, sink, &now)?;
                    if let Some(sample) = released_at {
                        operator.note(RunNote::Released { sample });
                    }
                    match stop {
                        Some(LinkStop::Done) | None => {}
                        Some(stop) => {
                            drive.log_stopped = matches!(stop, LinkStop::LogLost { .. });
                            drive.stop = Some(stop);
                            break;
                        }
                    }
                    let status = *platform.poll()?;
                    let fault_text = status
                        .heartbeat
                        .filter(|h| h.state == firmware_proto::DriveState::Fault)
                        .and_then(|_| platform.fault_text());
                    if let Some(stop) =
                        core.on_platform_status(experiment, &status, fault_text, sink)
                    {
                        drive.stop = Some(stop);
                        break;
                    }
                    if stop == Some(LinkStop::Done) {
                        drive.stop = stop;
                        break;
                    }
                }
                operator.note(RunNote::LoopEnded);
                let _ = balance.send(&firmware_proto::Message::BalanceCommand(
                    firmware_proto::BalanceCommand::StopStream,
                ));
                let report = core.report();
                write_link_metadata(&report, sink);
                drive.link = Some(report);
                Ok(drive)
            })
            .join()
            .map_err(|_| anyhow!("the loop thread panicked"))?
    })
}

/// The link's report in the log's metadata, where a reader of the log
/// (and the tests) find it.
fn write_link_metadata(report: &LinkReport, sink: &LogSink) {
    if let Some(arrivals_hz) = report.arrival_rate_hz {
        sink.add_metadata(
            "balance_rate",
            [("arrival_rate_hz".to_string(), arrivals_hz.to_string())].into(),
        );
    }
    if let Some(cycles) = report.csp_cycles {
        sink.add_metadata(
            "csp_cycles",
            [
                ("syncs".to_string(), cycles.syncs.to_string()),
                ("first_sample".to_string(), cycles.first.to_string()),
                ("last_sample".to_string(), cycles.last.to_string()),
                (
                    "samples_per_cycle".to_string(),
                    cycles.samples_per_cycle.to_string(),
                ),
                (
                    "mean_late_samples".to_string(),
                    cycles.mean_lateness().to_string(),
                ),
                ("max_late_samples".to_string(), cycles.late_max.to_string()),
            ]
            .into(),
        );
    }
    let r = &report.against_feedback;
    sink.add_metadata(
        "stage_model",
        [
            ("feedback_frames".to_string(), r.compared.to_string()),
            ("worst_pitch_rad".to_string(), r.worst.0.to_string()),
            ("worst_at_sequence".to_string(), r.worst.1.to_string()),
            ("beyond_threshold".to_string(), r.over.to_string()),
        ]
        .into(),
    );
    if !report.lockstep {
        sink.add_metadata(
            "setpoint_link",
            [
                ("withheld".to_string(), report.withheld.to_string()),
                ("bridged".to_string(), report.bridged.to_string()),
                (
                    "link_gap_trials".to_string(),
                    report.link_gap_trials.to_string(),
                ),
            ]
            .into(),
        );
    }
}

/// The trial end a link stop logged, for a summary.
pub fn stop_trial_end(stop: &LinkStop) -> Option<TrialEnd> {
    Some(match stop {
        LinkStop::Done => return None,
        LinkStop::Operator => TrialEnd::Operator,
        LinkStop::StreamStall { .. } => TrialEnd::StreamStall,
        LinkStop::StreamGap { .. } => TrialEnd::StreamGap,
        LinkStop::StreamDegraded { .. } | LinkStop::BalanceOffRate { .. } => {
            TrialEnd::StreamDegraded
        }
        LinkStop::LogLost { .. } => TrialEnd::LogLost,
        LinkStop::PlatformFault { .. }
        | LinkStop::HeartbeatLost { .. }
        | LinkStop::PlatformNotEnabled { .. }
        | LinkStop::StageOffModel { .. } => TrialEnd::PlatformFault,
    })
}
