//! The simulated rig as a device: the balance on one pty and the platform
//! on another, speaking the real wire protocol, on the sample clock.
//!
//! Free-running, sample k goes out at its due time whatever the host
//! does; after a stall the backlog goes out at once, as a device FIFO
//! drains, so a stall costs latency, never a sample. In lockstep, sample
//! k+1 is made only once the platform setpoint computed from sample k has
//! arrived (and not before its due time), which makes a closed loop
//! deterministic whatever the OS does.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;

use firmware_proto::latch::{LineRule, Receipt, SetpointLatch, StageSetpoint};
use firmware_proto::serial::{FrameDecoder, MAX_FRAME_LEN, encode_frame};
use firmware_proto::{
    BalanceCommand, BalanceIdentity, BalanceSample, Message, PROTOCOL_VERSION, PlatformCommand,
    PlatformFeedback, PlatformIdentity,
};
use serialport::{SerialPort, TTYPort};

#[path = "mock_netft.rs"]
mod netft;
pub use netft::{NetftOptions, NetftOutput, NetftReport, serve_netft};

use super::platform_lifecycle::{PlatformLifecycle, Transition};
use super::rig::{RigConfig, SimulatedRig};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::model::LocustModel;
use crate::stages::PlatformPose;

#[derive(Clone, Debug)]
pub struct MockBalanceOptions {
    pub rig: RigConfig,
    pub locust: LocustModel,
    /// Stop after this many samples; `None` streams until stopped.
    pub samples: Option<u64>,
    /// Stream without waiting for `StartStream`.
    pub autostart: bool,
    pub lockstep: bool,
    /// The platform latches the setpoint computed from sample q for its
    /// tick at sample q + this (it shares the balance's sample clock, as
    /// CiA 402's SYNC does); `None` latches for the next sample in
    /// lockstep, and free-running applies each on arrival.
    pub setpoint_latency_samples: Option<u32>,
    /// A stable name for the balance pty (a symlink, re-pointed when a
    /// disconnect fault replugs the device), as udev gives USB serial.
    pub link: Option<PathBuf>,
    /// Every sample made, before stream faults, as ground truth.
    pub truth: Option<PathBuf>,
    /// A simulated CiA 402 drive that moves this balance's pitch stage
    /// (over CAN only): the platform of a rig whose stage is a servo drive.
    pub drive: Option<SharedDrive>,
    /// The platform starts Enabled, as before the host sent Enable; when
    /// false it starts Disabled and obeys the lifecycle of the wire spec.
    pub platform_enabled_at_start: bool,
    /// End after this long with no host streaming, ns (before the first
    /// start, or since the last stop); `None` waits for a host for good.
    pub idle_exit_ns: Option<u64>,
}

/// How long the device has been without a host streaming, against its
/// limit: a script that started the mock for a host that never came must
/// not leave it running.
#[derive(Clone, Copy, Debug)]
struct IdleLimit {
    limit_ns: Option<u64>,
    since_ns: Option<u64>,
}

impl IdleLimit {
    fn new(limit_ns: Option<u64>) -> Self {
        Self {
            limit_ns,
            since_ns: None,
        }
    }

    /// Idle at `now_ns`: whether the limit has passed.
    fn expired(&mut self, now_ns: u64) -> bool {
        let since = *self.since_ns.get_or_insert(now_ns);
        self.limit_ns
            .is_some_and(|limit| now_ns.saturating_sub(since) >= limit)
    }

    /// A host is streaming.
    fn reset(&mut self) {
        self.since_ns = None;
    }
}

impl MockBalanceOptions {
    /// The latch the platform runs. In lockstep always one: a setpoint
    /// applied on arrival is the same as a latch of 1 only while every
    /// sample reaches the host. At a tick whose sample was lost (a CRC
    /// storm) the firmware's latch continues the line, as the host models.
    fn platform_latch(&self) -> Option<u32> {
        self.setpoint_latency_samples
            .or(self.lockstep.then_some(self.rig.setpoint_latency_samples))
    }
}

/// The pitch stage as a CiA 402 drive's: the drive runs on its own CAN
/// socket in this process, and its position loop is the rig's pitch
/// stage, ticking with the balance's samples toward the target of its
/// last SYNC, interpolated over the cycle. The insect then feels the
/// drive's motion, as on a real rig, where the balance sits on the stage
/// the drive moves.
#[derive(Clone, Debug)]
pub struct SharedDrive {
    /// The drive; its servo and its power-up position are the rig's.
    pub config: super::cia402_drive::DriveConfig,
    pub interface: String,
    pub counts_per_rad: f64,
}

impl SharedDrive {
    /// The stage the drive's position loop makes: its bandwidth and
    /// damping, no delay beyond the SYNC's (which the drive's latch is),
    /// the reference pitch stage's travel and limits.
    pub fn pitch_stage(&self) -> crate::stages::ServoConfig {
        crate::stages::ServoConfig {
            bandwidth_hz: self.config.servo_hz,
            damping: self.config.damping,
            delay_s: 0.0,
            ..crate::stages::ServoConfig::pitch_stage()
        }
    }
}

/// The shared drive while the balance runs. Its frames are taken in on
/// the balance's sample thread, each before the first sample made after
/// the kernel received it, so that the stage sees every SYNC's ramp where
/// it fell on the sample clock. A drive on a thread of its own took SYNCs
/// in wall time while the stage ticked on samples: when the VM stalled one
/// of the two, the SYNCs of tens of milliseconds fell on one sample and
/// the stage jumped (its inertial load saturated the balance's My).
struct DriveOnStage {
    drive: super::cia402_drive::SimDrive,
    bus: crate::canopen::bus::SocketCanBus,
    /// A frame read that came after the sample being made: it waits for
    /// the sample it came before.
    early: Option<(crate::canopen::cia301::CanFrame, u64)>,
    counts_per_rad: f64,
}

impl DriveOnStage {
    fn start(shared: &SharedDrive, rig: &RigConfig) -> std::io::Result<Self> {
        use super::cia402_drive::SimDrive;
        let mut config = shared.config.clone();
        config.external_stage = true;
        let initial = (rig.initial_pose.pitch * shared.counts_per_rad).round();
        config.initial_counts = initial.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let bus = crate::canopen::bus::SocketCanBus::open(&shared.interface)?;
        bus.enable_receive_times()?;
        Ok(Self {
            drive: SimDrive::new(config),
            bus,
            early: None,
            counts_per_rad: shared.counts_per_rad,
        })
    }

    /// Takes in, in order, every frame the kernel received by `until_ns`
    /// (a sample's due time, or now between streams), and sends what the
    /// drive answers.
    fn take_frames_until(&mut self, until_ns: u64) -> std::io::Result<()> {
        use crate::canopen::bus::CanBus;
        let mut out = self.drive.tick(until_ns);
        loop {
            let next = match self.early.take() {
                Some(frame) => Some(frame),
                None => self.bus.try_recv_stamped()?,
            };
            let Some((frame, received)) = next else { break };
            if received > until_ns {
                self.early = Some((frame, received));
                break;
            }
            out.extend(self.drive.on_frame(&frame, received));
        }
        for frame in &out {
            self.bus.send(frame)?;
        }
        Ok(())
    }

    /// Where the drive's position loop, ticking with the balance's
    /// samples (`tick_s` apart), drives the stage for the next sample; or,
    /// unpowered, where the stage stands.
    fn pitch_command(&mut self, tick_s: f64, standing: f64) -> f64 {
        self.drive
            .position_loop_tick(tick_s)
            .map_or(standing, |c| c / self.counts_per_rad)
    }

    /// The stage after the sample, as the drive's encoder reads it.
    fn stage_moved(&mut self, (position, velocity): (f64, f64)) {
        self.drive.set_stage(
            position * self.counts_per_rad,
            velocity * self.counts_per_rad,
        );
    }

    fn report(
        &self,
    ) -> (
        super::cia402_drive::DriveCounts,
        crate::canopen::cia402::State,
    ) {
        (self.drive.counts(), self.drive.state())
    }
}

/// The mock's record of every sample it made (the `--truth` file).
pub struct TruthWriter(Option<std::io::BufWriter<std::fs::File>>);

/// Bytes per sample in a truth file.
pub const TRUTH_RECORD_LEN: usize = 4 + 6 * 4 + 1;

/// The samples of a truth file (a cut last record is left out).
pub fn parse_truth(bytes: &[u8]) -> Vec<BalanceSample> {
    bytes
        .chunks_exact(TRUTH_RECORD_LEN)
        .map(|r| {
            let word = |i: usize| [r[i], r[i + 1], r[i + 2], r[i + 3]];
            BalanceSample {
                sequence: u32::from_le_bytes(word(0)),
                device_time_us: 0,
                counts: std::array::from_fn(|c| i32::from_le_bytes(word(4 + 4 * c))),
                status: firmware_proto::SampleStatus(r[TRUTH_RECORD_LEN - 1]),
            }
        })
        .collect()
}

impl TruthWriter {
    pub fn create(path: &Option<PathBuf>) -> std::io::Result<Self> {
        path.as_ref()
            .map(|p| std::fs::File::create(p).map(std::io::BufWriter::new))
            .transpose()
            .map(Self)
    }

    pub fn write(&mut self, sample: &BalanceSample) -> std::io::Result<()> {
        let Some(out) = &mut self.0 else {
            return Ok(());
        };
        out.write_all(&sample.sequence.to_le_bytes())?;
        for c in sample.counts {
            out.write_all(&c.to_le_bytes())?;
        }
        out.write_all(&[sample.status.0])?;
        // The host kills the mock when its run ends: flush often enough
        // that little truth is lost with it.
        if sample.sequence.is_multiple_of(1024) {
            out.flush()?;
        }
        Ok(())
    }

    pub fn finish(self) -> std::io::Result<()> {
        match self.0 {
            Some(mut out) => out.flush(),
            None => Ok(()),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MockReport {
    pub samples_made: u64,
    /// Samples sent after their due time (the writer stalled), still sent.
    pub sent_late: u64,
    pub commands: u64,
    pub setpoints: u64,
    /// Platform frames dropped because nobody read the platform port.
    pub platform_frames_dropped: u64,
    /// Setpoints that reached the latch after their tick: dropped.
    pub setpoints_late: u64,
    /// Ticks the latch continued along the line, without a setpoint of
    /// their own.
    pub ticks_extrapolated: u64,
    /// Setpoints that came while the platform was not Enabled: ignored.
    pub setpoints_ignored: u64,
    /// Lifecycle commands taken (Enable, Disable, QuickStop, FaultReset,
    /// RequestIdentity).
    pub platform_commands: u64,
}

/// What the platform has been told: the stages' and tunnel's setpoints,
/// and the balance sample the last setpoint was computed from.
struct PlatformInputs {
    pose: PlatformPose,
    tunnel: f64,
    last_setpoint: Option<u32>,
    /// The platform firmware's latch (`firmware_proto::latch`), if it has
    /// one; without, a setpoint applies as it comes.
    latch: Option<Box<SetpointLatch<StageSetpoint>>>,
    /// Setpoints come over the link, not yet at the latch: a link fault
    /// holds them back.
    arrived: VecDeque<(u32, StageSetpoint)>,
    /// The tunnel's setpoint, which goes with the next platform setpoint.
    tunnel_setpoint: f32,
    /// The platform's states (`platform_lifecycle`).
    lifecycle: PlatformLifecycle,
    /// Lifecycle commands come, taken at the next tick.
    lifecycle_commands: Vec<PlatformCommand>,
    /// What the platform answers (its identity), for the caller to send.
    replies: Vec<Message>,
    identity: PlatformIdentity,
}

impl PlatformInputs {
    fn new(rig: &RigConfig, latency: Option<u32>, enabled_at_start: bool) -> Self {
        let initial = StageSetpoint {
            position: [
                rig.initial_pose.pitch as f32,
                rig.initial_pose.surge as f32,
                rig.initial_pose.heave as f32,
            ],
            tunnel_m_per_s: rig.tunnel_speed as f32,
        };
        Self {
            pose: rig.initial_pose,
            tunnel: rig.tunnel_speed,
            last_setpoint: None,
            latch: latency.map(|d| {
                Box::new(SetpointLatch::new(
                    d,
                    LineRule::platform(d, rig.sample_rate_hz),
                    initial,
                ))
            }),
            arrived: VecDeque::with_capacity(64),
            tunnel_setpoint: rig.tunnel_speed as f32,
            lifecycle: PlatformLifecycle::new(
                enabled_at_start,
                &rig.stage_dynamics,
                rig.initial_pose,
            ),
            lifecycle_commands: Vec::new(),
            replies: Vec::new(),
            identity: PlatformIdentity {
                serial_number: 0x5118,
                firmware_version: [0, 3, 0],
                protocol_version: PROTOCOL_VERSION,
                sample_rate_hz: rig.sample_rate_hz,
                // 0: no latch, a setpoint applies on arrival (the
                // free-running mock without a configured latency only).
                latch_ticks: latency.unwrap_or(0),
            },
        }
    }

    /// The lifecycle commands that came, then the rig's injected drive
    /// fault, with the stages where `stage` says. Entering Enabled starts
    /// the latch afresh from where the stages stand: no line through
    /// setpoints from before is continued.
    fn take_lifecycle(&mut self, stage: &PlatformFeedback, drive_fault: Option<u16>) {
        let position = stage.position.map(f64::from);
        let velocity = stage.velocity.map(f64::from);
        let mut transitions: Vec<Transition> = self
            .lifecycle_commands
            .drain(..)
            .map(|command| self.lifecycle.command(command, position, velocity))
            .collect();
        transitions.push(self.lifecycle.drive_fault(drive_fault, position));
        for transition in transitions {
            match transition {
                Transition::Enabled => {
                    self.arrived.clear();
                    self.pose = PlatformPose::from_setpoint(stage.position);
                    if let Some(latch) = &mut self.latch {
                        let initial = StageSetpoint {
                            position: stage.position,
                            tunnel_m_per_s: self.tunnel as f32,
                        };
                        **latch = SetpointLatch::new(latch.latency(), latch.rule(), initial);
                    }
                }
                Transition::LeftEnabled => self.arrived.clear(),
                Transition::None => {}
            }
        }
    }

    /// Before making sample `k`: what came over the link reaches the latch
    /// (unless the link holds it back), and the latch gives tick k's
    /// setpoint. Until a setpoint took effect the stages stay where they
    /// started.
    fn tick(&mut self, k: u64, held: bool, dt: f64, report: &mut MockReport) {
        if let Some(pose) = self.lifecycle.pose(dt) {
            self.pose = pose;
            return;
        }
        let Some(latch) = &mut self.latch else {
            return;
        };
        if !held {
            for (from, setpoint) in self.arrived.drain(..) {
                if let Receipt::Late { due, tick } = latch.receive(from, setpoint) {
                    report.setpoints_late += 1;
                    // A firmware's diagnostic port: the first few, then a count.
                    if report.setpoints_late <= 20 {
                        eprintln!(
                            "mock platform: the setpoint from sample {from}, due at {due}, came after tick {tick}: dropped"
                        );
                    }
                }
            }
        }
        let setpoint = *latch.tick(k as u32);
        report.ticks_extrapolated = latch.counts().extrapolated;
        if latch.started() {
            self.pose = PlatformPose::from_setpoint(setpoint.position);
            self.tunnel = f64::from(setpoint.tunnel_m_per_s);
        }
    }

    /// The rig's heartbeat (`None` while a fault suppresses it), with the
    /// state and fault code the lifecycle is in.
    fn heartbeat(&self, rig: &mut SimulatedRig) -> Option<firmware_proto::PlatformHeartbeat> {
        rig.platform_heartbeat()
            .map(|h| firmware_proto::PlatformHeartbeat {
                state: self.lifecycle.state(),
                fault_code: self.lifecycle.fault_code(),
                ..h
            })
    }

    /// Takes in a platform message, whatever the transport.
    fn apply(&mut self, message: &Message, report: &mut MockReport) {
        match message {
            Message::PlatformSetpoint(s) if !self.lifecycle.accepts_setpoints() => {
                // Seen (a lockstep device advances on it), never applied.
                self.last_setpoint = Some(s.sample_sequence);
                report.setpoints_ignored += 1;
            }
            Message::PlatformSetpoint(s) => {
                match &self.latch {
                    Some(_) => {
                        if self.arrived.len() == self.arrived.capacity() {
                            // A link holding back more than it can: the oldest is lost.
                            self.arrived.pop_front();
                        }
                        self.arrived.push_back((
                            s.sample_sequence,
                            StageSetpoint {
                                position: s.position,
                                tunnel_m_per_s: self.tunnel_setpoint,
                            },
                        ));
                    }
                    None => self.pose = PlatformPose::from_setpoint(s.position),
                }
                self.last_setpoint = Some(s.sample_sequence);
                report.setpoints += 1;
            }
            Message::TunnelSetpoint(t) => match self.latch {
                // It goes with the platform setpoint that follows it.
                Some(_) => self.tunnel_setpoint = t.speed_m_per_s,
                None => self.tunnel = f64::from(t.speed_m_per_s),
            },
            Message::PlatformCommand(PlatformCommand::RequestIdentity) => {
                report.platform_commands += 1;
                self.replies.push(Message::PlatformIdentity(self.identity));
            }
            Message::PlatformCommand(command) => {
                report.platform_commands += 1;
                self.lifecycle_commands.push(*command);
            }
            _ => {}
        }
    }
}

/// The run's report with the faults it injected: the ground truth a
/// test of the controller compares against.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MockOutcome {
    pub report: MockReport,
    pub injected: Vec<super::fault_injection::InjectedFault>,
    /// The shared CiA 402 drive's counts and its state at the end.
    pub drive: Option<(
        super::cia402_drive::DriveCounts,
        crate::canopen::cia402::State,
    )>,
}

fn pty() -> std::io::Result<(TTYPort, TTYPort, String)> {
    let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
    let path = slave
        .name()
        .ok_or_else(|| std::io::Error::other("pty has no name"))?;
    master
        .set_timeout(Duration::from_secs(2))
        .map_err(std::io::Error::other)?;
    Ok((master, slave, path))
}

/// Reads frames from `port` on a thread and forwards the messages.
/// SCHED_FIFO priorities of the simulated firmware's threads: a device's
/// clock and its link do not wait for the host's scheduler, so the mock's
/// do not either where the system allows it (below the host's loop, 80).
const MOCK_SAMPLE_PRIORITY: i32 = 75;
const MOCK_READER_PRIORITY: i32 = 70;

fn spawn_reader(mut port: TTYPort, tx: mpsc::Sender<Message>) -> std::io::Result<()> {
    // The reader blocks in poll until bytes come. (A clone inherits the
    // writer's zero timeout, with which this thread spun a core whole:
    // under load that starved the rest of the rig.)
    port.set_timeout(Duration::from_millis(100))
        .map_err(std::io::Error::other)?;
    std::thread::spawn(move || {
        // A firmware takes its UART's bytes in an interrupt: the reader
        // runs real-time where the system allows, below the sample loop.
        let _ = crate::rt::enter_realtime(MOCK_READER_PRIORITY, None);
        let mut decoder = FrameDecoder::new();
        let mut buf = [0u8; 512];
        loop {
            match port.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    for b in &buf[..n] {
                        if let Some(Ok(m)) = decoder.push(*b)
                            && tx.send(m).is_err()
                        {
                            return;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => break,
            }
        }
    });
    Ok(())
}

/// [`send`] for a platform report nobody may be reading yet: a port the
/// host has not drained for 2 s times out, and the report is dropped.
fn send_or_drop(port: &mut TTYPort, message: &Message) -> std::io::Result<()> {
    match send(port, message) {
        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(()),
        other => other,
    }
}

fn send(port: &mut TTYPort, message: &Message) -> std::io::Result<()> {
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n =
        encode_frame(message, &mut frame).map_err(|e| std::io::Error::other(format!("{e:?}")))?;
    port.write_all(&frame[..n])
}

/// The balance's pty. Commands are read here, not on a thread, so that
/// dropping it really closes the pty: an unplug the host can see.
struct Balance {
    master: TTYPort,
    _slave: TTYPort,
    decoder: FrameDecoder,
}

impl Balance {
    /// Commands that have arrived, without waiting.
    fn commands(&mut self, out: &mut Vec<BalanceCommand>) -> std::io::Result<()> {
        let waiting = self.master.bytes_to_read().map_err(std::io::Error::other)? as usize;
        if waiting == 0 {
            return Ok(());
        }
        let mut buf = [0u8; 512];
        let n = self.master.read(&mut buf[..waiting.min(512)])?;
        for b in &buf[..n] {
            if let Some(Ok(Message::BalanceCommand(c))) = self.decoder.push(*b) {
                out.push(c);
            }
        }
        Ok(())
    }

    fn plug(link: &Option<PathBuf>) -> std::io::Result<(Self, String)> {
        let (master, slave, path) = pty()?;
        let name = match link {
            Some(link) => {
                let _ = std::fs::remove_file(link);
                std::os::unix::fs::symlink(&path, link)?;
                link.display().to_string()
            }
            None => path,
        };
        Ok((
            Self {
                master,
                _slave: slave,
                decoder: FrameDecoder::new(),
            },
            name,
        ))
    }
}

fn identity(rig: &SimulatedRig) -> BalanceIdentity {
    let sensor = &rig.config().sensor;
    BalanceIdentity {
        serial_number: 0x5117,
        firmware_version: [0, 2, 0],
        protocol_version: PROTOCOL_VERSION,
        sample_rate_hz: rig.config().sample_rate_hz,
        counts_per_unit: sensor.counts_per_unit.map(|v| v as f32),
        calibration: Some(std::array::from_fn(|i| {
            std::array::from_fn(|j| sensor.matrix[(i, j)] as f32)
        })),
    }
}

/// Serves the simulated rig: announces the balance and platform ptys
/// (`announce("serial", path)`, `announce("platform", path)`), then
/// streams until the sample budget is spent.
pub fn serve_serial(
    options: &MockBalanceOptions,
    mut announce: impl FnMut(&str, &str),
) -> std::io::Result<MockOutcome> {
    let (mut balance, name) = Balance::plug(&options.link)?;
    let mut commands = Vec::new();
    let (mut platform, platform_slave, platform_path) = pty()?;
    // A UART does not wait for its listener: platform frames nobody reads
    // are dropped (and counted), never allowed to stall the balance.
    platform
        .set_timeout(Duration::ZERO)
        .map_err(std::io::Error::other)?;
    let (platform_tx, platform_rx) = mpsc::channel();
    spawn_reader(
        platform.try_clone_native().map_err(std::io::Error::other)?,
        platform_tx,
    )?;
    announce("serial", &name);
    announce("platform", &platform_path);
    let _keep_platform_open = platform_slave;
    let realtime = crate::rt::enter_realtime(MOCK_SAMPLE_PRIORITY, None);
    eprintln!("mock sample loop: {realtime}");

    let mut rig = SimulatedRig::new(&options.locust, options.rig.clone());
    let mut truth = TruthWriter::create(&options.truth)?;
    let mut report = MockReport::default();
    let mut streaming = options.autostart;
    let mut period_ns = (1e9 * rig.sample_interval()) as u64;
    let mut next_due_ns = monotonic_ns();
    rig.set_device_clock_origin_us(next_due_ns / 1000);
    let mut inputs = PlatformInputs::new(
        &options.rig,
        options.platform_latch(),
        options.platform_enabled_at_start,
    );
    let mut pending = Vec::new();
    // The newest sample put into `pending` intact, and the newest written
    // out intact: a lockstep device waits for the answer to the latter
    // only, since the host never sees a frame it dropped or corrupted.
    let mut pending_intact: Option<u64> = None;
    let mut written_intact: Option<u64> = None;
    let mut unplugged = false;
    let mut idle_report_ns = 0;
    let mut idle = IdleLimit::new(options.idle_exit_ns);
    let mut k: u64 = 0;
    loop {
        while let Ok(m) = platform_rx.try_recv() {
            inputs.apply(&m, &mut report);
        }
        if let Err(e) = balance.commands(&mut commands)
            && !unplugged
        {
            return Err(e);
        }
        for command in commands.drain(..) {
            report.commands += 1;
            match command {
                BalanceCommand::StartStream if !streaming => {
                    streaming = true;
                    next_due_ns = monotonic_ns();
                    if k == 0 {
                        rig.set_device_clock_origin_us(next_due_ns / 1000);
                    }
                }
                BalanceCommand::StopStream => streaming = false,
                BalanceCommand::RequestIdentity => send(
                    &mut balance.master,
                    &Message::BalanceIdentity(identity(&rig)),
                )?,
                BalanceCommand::SetRate { hz } if (1..=100_000).contains(&hz) => {
                    rig.set_sample_rate(hz);
                    period_ns = (1e9 * rig.sample_interval()) as u64;
                }
                // Out-of-range rates are ignored; the identity tells the truth.
                BalanceCommand::SetRate { .. } | BalanceCommand::StartStream => {}
            }
        }
        if options.samples.is_some_and(|limit| k >= limit) {
            break;
        }
        if !streaming {
            if idle.expired(monotonic_ns()) {
                break;
            }
            idle_platform(&mut inputs, &mut rig, &mut idle_report_ns, &mut |m| {
                send_or_drop(&mut platform, m)
            })?;
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        idle.reset();
        if options.lockstep
            && let Some(awaited) = written_intact
        {
            // Wait for the setpoint computed from the last sample the host
            // got (k - 1, unless a fault lost it on the way).
            let deadline = monotonic_ns() + 5_000_000_000;
            while inputs.last_setpoint.is_none_or(|s| u64::from(s) < awaited) {
                // The platform still reports itself, and takes its
                // lifecycle commands, while it waits (the host's Disable
                // at a run's end comes with no setpoint).
                idle_platform(&mut inputs, &mut rig, &mut idle_report_ns, &mut |m| {
                    send_or_drop(&mut platform, m)
                })?;
                let m = match platform_rx.recv_timeout(Duration::from_millis(10)) {
                    Ok(m) => m,
                    Err(mpsc::RecvTimeoutError::Disconnected) => {
                        // The host closed the platform link: it has gone.
                        return Err(std::io::Error::new(
                            std::io::ErrorKind::BrokenPipe,
                            format!(
                                "lockstep: the host closed the platform link after sample {awaited}"
                            ),
                        ));
                    }
                    Err(mpsc::RecvTimeoutError::Timeout) => {
                        if monotonic_ns() > deadline {
                            return Err(no_setpoint(awaited));
                        }
                        continue;
                    }
                };
                inputs.apply(&m, &mut report);
            }
        }
        // Paced at the sample rate either way: in lockstep a sample waits
        // for its setpoint as well, never for less than its period.
        if monotonic_ns() > next_due_ns + 1_000_000 {
            report.sent_late += 1;
        }
        sleep_until_ns(next_due_ns);
        next_due_ns += period_ns;
        // What came during the wait is in time for this tick.
        while let Ok(m) = platform_rx.try_recv() {
            inputs.apply(&m, &mut report);
        }
        inputs.take_lifecycle(
            &rig.platform_feedback(),
            rig.faults().platform_faults(k).drive_fault,
        );
        inputs.tick(
            k,
            rig.faults().platform_faults(k).setpoints_held,
            rig.sample_interval(),
            &mut report,
        );
        let (sample, _truth) = rig.step(inputs.pose, inputs.tunnel);
        truth.write(&sample)?;
        if rig.emit(&sample, &mut pending) {
            pending_intact = Some(k);
        }
        report.samples_made += 1;
        // A disconnect unplugs the device: with a stable link it comes
        // back as a new pty under the same name.
        let down = rig.faults().disconnected(k);
        if down && !unplugged && options.link.is_some() {
            if let Some(link) = &options.link {
                let _ = std::fs::remove_file(link);
            }
            balance = Balance::plug(&None)?.0;
            unplugged = true;
        } else if !down && unplugged {
            balance = Balance::plug(&options.link)?.0;
            unplugged = false;
        }
        if !rig.faults().stalled(k) && !pending.is_empty() {
            if !unplugged {
                balance.master.write_all(&pending).map_err(|e| {
                    if e.kind() == std::io::ErrorKind::TimedOut {
                        std::io::Error::new(e.kind(), "no host has read the balance port for 2 s")
                    } else {
                        e
                    }
                })?;
                written_intact = pending_intact.or(written_intact);
            }
            pending_intact = None;
            pending.clear();
        }
        let mut platform_send = |m: &Message| match send(&mut platform, m) {
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                report.platform_frames_dropped += 1;
                Ok(())
            }
            other => other,
        };
        for reply in inputs.replies.drain(..) {
            platform_send(&reply)?;
        }
        if k.is_multiple_of(10) {
            platform_send(&Message::PlatformFeedback(rig.platform_feedback()))?;
        }
        if k.is_multiple_of(u64::from(rig.config().sample_rate_hz / 100).max(1))
            && let Some(heartbeat) = inputs.heartbeat(&mut rig)
        {
            platform_send(&Message::PlatformHeartbeat(heartbeat))?;
        }
        k += 1;
    }
    if !pending.is_empty() && !unplugged {
        balance.master.write_all(&pending)?;
    }
    balance.master.flush()?;
    // Let the reader drain the pty before its slave end closes.
    std::thread::sleep(Duration::from_millis(200));
    truth.finish()?;
    Ok(MockOutcome {
        report,
        injected: rig.faults().log.clone(),
        drive: None,
    })
}

/// How often a platform that is not ticking reports itself, ns: its
/// heartbeat's nominal 100 Hz.
const IDLE_REPORT_NS: u64 = 10_000_000;

/// The platform reports itself in every state, streaming or not
/// (WIRE-FORMAT.md §4.2, §4.3): while the balance does not stream it
/// takes its lifecycle commands, answers them, and sends its feedback
/// and heartbeat at 100 Hz on its own clock, so the host can identify
/// it, find its pose and enable it before the first sample.
fn idle_platform(
    inputs: &mut PlatformInputs,
    rig: &mut SimulatedRig,
    next_report_ns: &mut u64,
    send: &mut dyn FnMut(&Message) -> std::io::Result<()>,
) -> std::io::Result<()> {
    inputs.take_lifecycle(&rig.platform_feedback(), None);
    for reply in inputs.replies.drain(..) {
        send(&reply)?;
    }
    let now = monotonic_ns();
    if now >= *next_report_ns {
        *next_report_ns = now + IDLE_REPORT_NS;
        send(&Message::PlatformFeedback(rig.platform_feedback()))?;
        if let Some(heartbeat) = inputs.heartbeat(rig) {
            send(&Message::PlatformHeartbeat(heartbeat))?;
        }
    }
    Ok(())
}

/// A lockstep device that waited 5 s for the setpoint of `sample`.
fn no_setpoint(sample: u64) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::TimedOut,
        format!("lockstep: no platform setpoint for sample {sample} within 5 s"),
    )
}

/// Serves the simulated rig on a SocketCAN interface (free-running, or in
/// lockstep as on the serial path): the balance's samples in the given layout and its commands on
/// `BALANCE_COMMAND`, and the platform as CAN FD messages (setpoints in,
/// feedback at 1 kHz and heartbeat at 100 Hz out).
pub fn serve_can(
    options: &MockBalanceOptions,
    interface: &str,
    layout: crate::balance::CanLayout,
) -> std::io::Result<MockOutcome> {
    use firmware_proto::can::{decode_fd_message, id};
    use socketcan::{
        CanAnyFrame, CanFdSocket, CanFilter, EmbeddedFrame, Frame, Socket, SocketOptions,
    };

    let writer = crate::balance::CanSampleWriter::open(interface, layout)?;
    let socket = CanFdSocket::open(interface)?;
    let inbound = [
        id::BALANCE_COMMAND,
        id::PLATFORM_SETPOINT,
        id::PLATFORM_COMMAND,
        id::TUNNEL_SETPOINT,
    ];
    socket.set_filters(&inbound.map(|i| CanFilter::new(u32::from(i), 0x7ff)))?;
    socket.set_nonblocking(true)?;
    let send = |message: &Message| crate::platform::send_fd_message(&socket, message);
    let mut rig_config = options.rig.clone();
    let mut drive = match &options.drive {
        Some(shared) => {
            rig_config.ideal_actuators = false;
            rig_config.stage_dynamics.pitch = shared.pitch_stage();
            Some(DriveOnStage::start(shared, &rig_config)?)
        }
        None => None,
    };
    let mut rig = SimulatedRig::new(&options.locust, rig_config);
    let mut truth = TruthWriter::create(&options.truth)?;
    let period_ns = (1e9 * rig.sample_interval()) as u64;
    let rate = u64::from(rig.config().sample_rate_hz.max(1));
    let mut report = MockReport::default();
    let mut streaming = options.autostart;
    let mut next_due_ns = monotonic_ns();
    rig.set_device_clock_origin_us(next_due_ns / 1000);
    let mut inputs = PlatformInputs::new(
        &options.rig,
        options.platform_latch(),
        options.platform_enabled_at_start,
    );
    let mut idle_report_ns = 0;
    let mut idle = IdleLimit::new(options.idle_exit_ns);
    let mut k: u64 = 0;
    while options.samples.is_none_or(|limit| k < limit) {
        while let Ok(frame) = socket.read_frame() {
            let CanAnyFrame::Fd(f) = &frame else { continue };
            let Ok(message) = decode_fd_message(f.raw_id() as u16, f.data()) else {
                continue;
            };
            match message {
                Message::BalanceCommand(command) => {
                    report.commands += 1;
                    match command {
                        BalanceCommand::StartStream if !streaming => {
                            streaming = true;
                            next_due_ns = monotonic_ns();
                        }
                        BalanceCommand::StopStream => streaming = false,
                        // The FD identity frame carries no matrix.
                        BalanceCommand::RequestIdentity => {
                            send(&Message::BalanceIdentity(BalanceIdentity {
                                calibration: None,
                                ..identity(&rig)
                            }))?
                        }
                        _ => {}
                    }
                }
                other => inputs.apply(&other, &mut report),
            }
        }
        if !streaming {
            if idle.expired(monotonic_ns()) {
                break;
            }
            if let Some(drive) = &mut drive {
                drive.take_frames_until(monotonic_ns())?;
            } else {
                idle_platform(&mut inputs, &mut rig, &mut idle_report_ns, &mut |m| send(m))?;
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        idle.reset();
        if options.lockstep && k > 0 {
            // Wait for the setpoint computed from sample k - 1.
            let deadline = monotonic_ns() + 5_000_000_000;
            while inputs.last_setpoint.is_none_or(|s| u64::from(s) + 1 < k) {
                match socket.read_frame() {
                    Ok(CanAnyFrame::Fd(f)) => {
                        if let Ok(message) = decode_fd_message(f.raw_id() as u16, f.data()) {
                            inputs.apply(&message, &mut report);
                        }
                    }
                    Ok(_) => {}
                    Err(_) => {
                        if monotonic_ns() > deadline {
                            return Err(no_setpoint(k - 1));
                        }
                        if drive.is_none() {
                            idle_platform(&mut inputs, &mut rig, &mut idle_report_ns, &mut |m| {
                                send(m)
                            })?;
                        }
                        std::thread::sleep(Duration::from_micros(20));
                    }
                }
            }
        }
        if monotonic_ns() > next_due_ns + 1_000_000 {
            report.sent_late += 1;
        }
        sleep_until_ns(next_due_ns);
        let due_ns = next_due_ns;
        next_due_ns += period_ns;
        inputs.take_lifecycle(
            &rig.platform_feedback(),
            rig.faults().platform_faults(k).drive_fault,
        );
        inputs.tick(
            k,
            rig.faults().platform_faults(k).setpoints_held,
            rig.sample_interval(),
            &mut report,
        );
        if let Some(drive) = &mut drive {
            // What reached the drive before this sample's conversion, even
            // when this thread is catching up after a stall.
            drive.take_frames_until(due_ns)?;
            inputs.pose.pitch = drive.pitch_command(rig.sample_interval(), rig.pitch_stage().0);
        }
        let (sample, _) = rig.step(inputs.pose, inputs.tunnel);
        if let Some(drive) = &mut drive {
            drive.stage_moved(rig.pitch_stage());
        }
        truth.write(&sample)?;
        // Stream faults that make sense on a bus: drops and unplugs.
        if !rig.faults().disconnected(k) {
            writer.send(&sample)?;
        }
        // With a CiA 402 drive on the stage, the drive is the platform
        // and speaks for itself.
        if drive.is_some() {
            report.samples_made += 1;
            k += 1;
            continue;
        }
        for reply in inputs.replies.drain(..) {
            send(&reply)?;
        }
        if k.is_multiple_of((rate / 1000).max(1)) {
            send(&Message::PlatformFeedback(rig.platform_feedback()))?;
        }
        if k.is_multiple_of((rate / 100).max(1))
            && let Some(heartbeat) = inputs.heartbeat(&mut rig)
        {
            send(&Message::PlatformHeartbeat(heartbeat))?;
        }
        report.samples_made += 1;
        k += 1;
    }
    truth.finish()?;
    Ok(MockOutcome {
        report,
        injected: rig.faults().log.clone(),
        drive: drive.as_ref().map(DriveOnStage::report),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_proto::PlatformSetpoint;

    fn setpoint(from: u32, pitch: f32) -> Message {
        Message::PlatformSetpoint(PlatformSetpoint {
            sample_sequence: from,
            position: [pitch, 0.0, 0.0],
        })
    }

    #[test]
    fn the_latch_applies_a_setpoint_at_its_tick_and_drops_a_held_one() {
        let model = crate::model::load_builtin("G").unwrap();
        let rig = RigConfig::reference(&model);
        let mut report = MockReport::default();
        let mut inputs = PlatformInputs::new(&rig, Some(3), true);
        let start = inputs.pose.pitch;
        inputs.apply(&setpoint(10, 0.1), &mut report);
        inputs.apply(&setpoint(11, 0.2), &mut report);
        inputs.tick(12, false, 1e-4, &mut report);
        assert_eq!(inputs.pose.pitch, start, "not due before sample 13");
        inputs.tick(13, false, 1e-4, &mut report);
        assert_eq!(inputs.pose.pitch, f64::from(0.1f32));
        // The link holds the next back past its tick: the latch continues
        // the line through 0.1 and 0.2, and drops it when it comes.
        inputs.apply(&setpoint(12, 0.9), &mut report);
        inputs.tick(14, true, 1e-4, &mut report);
        assert_eq!(inputs.pose.pitch, f64::from(0.2f32));
        inputs.tick(15, true, 1e-4, &mut report);
        let line = |ahead: f32| f64::from(0.2f32 + (0.2f32 - 0.1f32) * ahead);
        assert_eq!(inputs.pose.pitch, line(1.0));
        inputs.tick(16, false, 1e-4, &mut report);
        assert_eq!(report.setpoints_late, 1);
        assert_eq!(inputs.pose.pitch, line(2.0));
        assert_eq!(report.ticks_extrapolated, 2);
    }
}
