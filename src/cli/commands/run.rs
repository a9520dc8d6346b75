//! `tether run`: closed-loop virtual free flight in trials.
//!
//! The rig is the simulated one: in this process on the sample clock, or
//! as a separate `tether mock-balance` process over real ptys in lockstep
//! (the real serial balance and platform drivers). The platform's motion
//! for compensation is the ideal stage's, estimated from the commands
//! sent; a realistic stage needs its feedback (next, with the real-time
//! loop thread and MCAP logging).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};

use crate::balance::{BalanceSource, SerialBalance};
use crate::cli::{HoldArg, RunArgs, TransportArg};
use crate::compensation::PlatformKinematics;
use crate::control::{
    Coupling, FlightDetector, FlightDetectorConfig, ForceHold, IdealStageEstimate, LoopConfig,
    LoopCore, Phase, PlatformCommand, Protocol, ProtocolRunner, Session, SessionConfig,
    SessionStep, TrialEnd,
};
use crate::control::{FlowTrajectory, step_toward};
use crate::model::forward_flight;
use crate::platform::{Platform, SerialPlatform, as_sent};
use crate::plot::{Curve, time_histories};
use crate::sim::{PlatformPose, SimRigSpec, SimulatedRig};

const EMBEDDED_SIM: &str = include_str!("../../../rig-config/sim.toml");

/// Per-sample record keeping shared by every transport.
struct Recorder {
    rate: f64,
    csv: std::io::BufWriter<std::fs::File>,
    compute_ns: Vec<u32>,
    cueing_alpha: Vec<f64>,
    cueing_speed: Vec<f64>,
    curves: Vec<(Vec<f64>, Vec<[f64; 4]>)>,
    desired: (f64, f64),
    saturated_in_trials: u64,
}

impl Recorder {
    fn new(path: &Path, rate: u32, trim: (f64, f64)) -> Result<Self> {
        let mut csv = std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?,
        );
        writeln!(
            csv,
            "sample,trial,t_s,u_m_per_s,w_m_per_s,q_rad_per_s,theta_rad,alpha_rad,U_m_per_s,X_N,Z_N,M_N_m,\
             cmd_pitch_rad,cmd_tunnel_m_per_s,achieved_alpha_rad,achieved_U_m_per_s"
        )?;
        Ok(Self {
            rate: f64::from(rate),
            csv,
            compute_ns: Vec::new(),
            cueing_alpha: Vec::new(),
            cueing_speed: Vec::new(),
            curves: Vec::new(),
            desired: trim,
            saturated_in_trials: 0,
        })
    }

    /// Records sample `k`; `achieved` is the flow the insect actually got
    /// (known in process, the command's over an ideal link).
    fn record(
        &mut self,
        k: u64,
        step: &SessionStep,
        achieved: (f64, f64),
        saturated: bool,
        compute_ns: u32,
    ) -> Result<()> {
        self.compute_ns.push(compute_ns);
        let Some((out, trial, since)) = step.flight else {
            self.desired = (step.command.pose.pitch, step.command.tunnel_speed);
            return Ok(());
        };
        if saturated {
            self.saturated_in_trials += 1;
        }
        // Cueing error: the flow the insect got against the flow the
        // equations asked for at this sample.
        self.cueing_alpha.push(achieved.0 - self.desired.0);
        self.cueing_speed.push(achieved.1 - self.desired.1);
        let t = (k + 1 - since) as f64 / self.rate;
        while self.curves.len() <= trial as usize {
            self.curves.push((Vec::new(), Vec::new()));
        }
        if k.is_multiple_of(10) {
            let curve = &mut self.curves[trial as usize];
            curve.0.push(t);
            curve.1.push(out.state);
        }
        let [u, w, q, theta] = out.state;
        writeln!(
            self.csv,
            "{k},{trial},{t:.6},{u:.9e},{w:.9e},{q:.9e},{theta:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
            out.alpha,
            out.speed,
            out.forces.x,
            out.forces.z,
            out.forces.m,
            out.command.pose.pitch,
            out.command.tunnel_speed,
            achieved.0,
            achieved.1
        )?;
        self.desired = (out.alpha, out.speed);
        Ok(())
    }
}

fn timed(
    session: &mut Session,
    sample: &firmware_proto::BalanceSample,
    kinematics: &PlatformKinematics,
) -> (SessionStep, u32) {
    let start = Instant::now();
    let step = session.step(&sample.counts, sample.status, kinematics);
    (
        step,
        start.elapsed().as_nanos().min(u128::from(u32::MAX)) as u32,
    )
}

/// What a transport drives: one balance sample in, the next command out.
trait Controller {
    fn command(&self) -> PlatformCommand;
    /// Handles sample `k`; returns the command for the next sample and
    /// whether the run is over. `achieved` is the flow the insect got.
    fn on_sample(
        &mut self,
        k: u64,
        sample: &firmware_proto::BalanceSample,
        kinematics: &PlatformKinematics,
        achieved: (f64, f64),
    ) -> Result<(PlatformCommand, bool)>;
    fn stop(&mut self);
    fn stop_on_fault(&mut self, reason: TrialEnd);
}

/// Class 3: the session of closed-loop trials.
struct ClosedLoop {
    session: Session,
    recorder: Recorder,
}

impl Controller for ClosedLoop {
    fn command(&self) -> PlatformCommand {
        self.session.command()
    }
    fn on_sample(
        &mut self,
        k: u64,
        sample: &firmware_proto::BalanceSample,
        kinematics: &PlatformKinematics,
        achieved: (f64, f64),
    ) -> Result<(PlatformCommand, bool)> {
        let (step, ns) = timed(&mut self.session, sample, kinematics);
        self.recorder
            .record(k, &step, achieved, sample.status.any_saturated(), ns)?;
        Ok((
            step.command,
            matches!(step.phase, Phase::Done | Phase::Fault { .. }),
        ))
    }
    fn stop(&mut self) {
        self.session.stop();
    }
    fn stop_on_fault(&mut self, reason: TrialEnd) {
        self.session.stop_on_fault(reason);
    }
}

/// What the open-loop classes share: each sample's force measured,
/// flight tracked, and logged with where in the experiment it fell.
struct OpenLoopLog {
    core: LoopCore,
    detector: FlightDetector,
    csv: std::io::BufWriter<std::fs::File>,
    rate: f64,
    faulted: bool,
}

impl OpenLoopLog {
    /// The log's columns after the experiment's own.
    const COLUMNS: &'static str = "alpha_rad,U_m_per_s,X_N,Z_N,M_N_m,flying,wingbeat_hz";

    fn new(path: &Path, leading_columns: &str, core: LoopCore, rate: u32) -> Result<Self> {
        let mut csv = std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?,
        );
        writeln!(csv, "{leading_columns},{}", Self::COLUMNS)?;
        Ok(Self {
            core,
            detector: FlightDetector::new(FlightDetectorConfig::default(), rate),
            csv,
            rate: f64::from(rate),
            faulted: false,
        })
    }

    /// Measures sample `k`; logs it after `leading` (the experiment's own
    /// columns) when that is given. A sensor fault stops the experiment.
    fn record(
        &mut self,
        k: u64,
        sample: &firmware_proto::BalanceSample,
        kinematics: &PlatformKinematics,
        achieved: (f64, f64),
        leading: Option<std::fmt::Arguments<'_>>,
    ) -> Result<()> {
        let forces = self.core.measure(&sample.counts, kinematics);
        let flight = self.detector.update(forces.z);
        if let Some(leading) = leading {
            writeln!(
                self.csv,
                "{leading},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{},{:.3}",
                achieved.0,
                achieved.1,
                forces.x,
                forces.z,
                forces.m,
                u8::from(flight.flying),
                flight.frequency_hz
            )?;
        }
        if sample.status.any_saturated() || sample.status.adc_fault() {
            println!("SENSOR FAULT at sample {k}: motion stopped");
            self.faulted = true;
        }
        Ok(())
    }
}

/// Class 1: a prescribed protocol, every sample's measured force logged
/// with the segment it belongs to.
struct Prescribed {
    runner: ProtocolRunner,
    log: OpenLoopLog,
}

impl Controller for Prescribed {
    fn command(&self) -> PlatformCommand {
        self.runner.command()
    }
    fn on_sample(
        &mut self,
        k: u64,
        sample: &firmware_proto::BalanceSample,
        kinematics: &PlatformKinematics,
        achieved: (f64, f64),
    ) -> Result<(PlatformCommand, bool)> {
        let (segment, command) = self.runner.step();
        let t = k as f64 / self.log.rate;
        match segment {
            Some(segment) => self.log.record(
                k,
                sample,
                kinematics,
                achieved,
                Some(format_args!("{k},{segment},{t:.6}")),
            )?,
            None => self.log.record(k, sample, kinematics, achieved, None)?,
        }
        Ok((command, self.runner.done() || self.log.faulted))
    }
    fn stop(&mut self) {}
    fn stop_on_fault(&mut self, _reason: TrialEnd) {
        self.log.faulted = true;
    }
}

/// Class 2: a recorded flow played back, open loop; every sample's
/// measured force is logged with the flow the insect was given.
struct Playback {
    trajectory: FlowTrajectory,
    log: OpenLoopLog,
    /// First sample of the playback, once the stage reached its start.
    started: Option<u64>,
    command: PlatformCommand,
}

impl Controller for Playback {
    fn command(&self) -> PlatformCommand {
        self.command
    }
    fn on_sample(
        &mut self,
        k: u64,
        sample: &firmware_proto::BalanceSample,
        kinematics: &PlatformKinematics,
        achieved: (f64, f64),
    ) -> Result<(PlatformCommand, bool)> {
        match self.started {
            Some(start) => {
                let t = (k - start) as f64 / self.log.rate;
                self.log.record(
                    k,
                    sample,
                    kinematics,
                    achieved,
                    Some(format_args!("{k},{t:.6}")),
                )?;
            }
            None => self.log.record(k, sample, kinematics, achieved, None)?,
        }
        if self.log.faulted {
            return Ok((self.command, true));
        }
        let finished = match self.started {
            None => {
                // Move to where the trajectory starts, at limited rates.
                let (alpha, speed) = self
                    .trajectory
                    .at(0.0)
                    .unwrap_or((self.command.pose.pitch, self.command.tunnel_speed));
                let dt = 1.0 / self.log.rate;
                self.command.pose.pitch =
                    step_toward(self.command.pose.pitch, alpha, 20f64.to_radians(), dt);
                self.command.tunnel_speed = step_toward(self.command.tunnel_speed, speed, 0.5, dt);
                if self.command.pose.pitch == alpha && self.command.tunnel_speed == speed {
                    self.started = Some(k + 1);
                }
                false
            }
            Some(start) => match self.trajectory.at((k + 1 - start) as f64 / self.log.rate) {
                Some((alpha, speed)) => {
                    self.command.pose.pitch = alpha;
                    self.command.tunnel_speed = speed;
                    false
                }
                None => true,
            },
        };
        Ok((self.command, finished))
    }
    fn stop(&mut self) {}
    fn stop_on_fault(&mut self, _reason: TrialEnd) {
        self.log.faulted = true;
    }
}

/// Set by Ctrl-C or SIGTERM: the loop ends the session cleanly, the log is
/// flushed and the summary printed.
static STOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn stop_requested() -> bool {
    STOP_REQUESTED.load(std::sync::atomic::Ordering::Relaxed)
}

pub fn run(args: RunArgs) -> Result<()> {
    // A second handler cannot be installed; ignoring that keeps a repeated
    // call (in tests) harmless.
    let _ = ctrlc::set_handler(|| STOP_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed));
    for (name, v) in [("trial-time", args.trial_time), ("rest", args.rest)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("--{name} must be positive and finite, got {v}");
        }
    }
    for (name, v) in [
        ("coupling-alpha", args.coupling_alpha),
        ("coupling-speed", args.coupling_speed),
    ] {
        if !(0.0..=1.0).contains(&v) {
            bail!("--{name} must be in [0, 1], got {v}");
        }
    }
    let (config_text, config_path) = match &args.config {
        Some(path) => (crate::files::read_text(path)?, path.clone()),
        None => (
            EMBEDDED_SIM.to_string(),
            PathBuf::from("rig-config/sim.toml (embedded)"),
        ),
    };
    let spec = SimRigSpec::parse(&config_text, &config_path)?;
    let model = spec.locust;
    let trim = forward_flight(&model)?;
    let mut rig_config = spec.rig;
    rig_config.initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = trim.speed;
    let rate = rig_config.sample_rate_hz;
    // The host's calibration: the balance's matrix and the true bias (a
    // tare with the insect at rest belongs to the payload-calibration
    // phase, which is still to be wired in).
    let calibration = SimulatedRig::new(&model, rig_config.clone())
        .sensor()
        .calibration()
        .clone();
    let loop_config = LoopConfig {
        force_hold: match args.hold {
            HoldArg::Linear => ForceHold::Linear,
            HoldArg::Zero => ForceHold::ZeroOrder,
        },
        coupling: Coupling {
            alpha: args.coupling_alpha,
            speed: args.coupling_speed,
        },
        ..LoopConfig::trimmed_free_flight(
            &model,
            &trim,
            rate,
            calibration,
            rig_config.payload,
            rig_config.mount,
        )
    };
    let core = LoopCore::new(loop_config.clone());
    let session_core = LoopCore::new(loop_config);
    let session = Session::new(
        core,
        SessionConfig {
            trials: args.trials,
            trial_time_limit: args.trial_time,
            rest_time: args.rest,
            return_pitch_rate: 1.0,
            return_pitch_acceleration: 1000.0,
            return_speed_rate: 2.0,
        },
    );
    let experiment = if args.playback.is_some() {
        "class 2 playback".to_string()
    } else if args.protocol.is_some() {
        "class 1 protocol".to_string()
    } else {
        format!(
            "closed-loop virtual free flight (class 3), {} trials",
            args.trials
        )
    };
    println!(
        "tether run: {experiment} with locust {} on the simulated rig ({} actuators, {rate} Hz, {})",
        model.name,
        if rig_config.ideal_actuators {
            "ideal"
        } else {
            "realistic"
        },
        match args.transport {
            TransportArg::InProcess => "in process",
            TransportArg::MockSerial => "mock process over ptys, lockstep",
        }
    );
    println!(
        "trim: forward-flight equilibrium alpha {:.2} deg, U {:.3} m/s, theta {:.2} deg",
        trim.alpha.to_degrees(),
        trim.speed,
        trim.theta.to_degrees()
    );
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    if let Some(path) = &args.playback {
        let trajectory = FlowTrajectory::load_csv(path)?;
        let csv_path = args.out_dir.join(format!("{}.csv", args.name));
        let log = OpenLoopLog::new(&csv_path, "sample,t_s", session_core, rate)?;
        println!(
            "playback of {} ({:.3} s), open loop: class 2",
            path.display(),
            trajectory.duration()
        );
        let limit = ((trajectory.duration() + 5.0) * f64::from(rate)) as u64;
        let mut playback = Playback {
            trajectory,
            log,
            started: None,
            command: session.command(),
        };
        let lost = drive(
            &mut playback,
            &args,
            &model,
            &rig_config,
            &config_text,
            limit,
            trim.alpha,
        )?;
        playback.log.csv.flush()?;
        println!(
            "played {} s from sample {}; lost or rejected {lost}{}",
            playback.trajectory.duration(),
            playback.started.map_or("-".to_string(), |s| s.to_string()),
            if playback.log.faulted {
                "; STOPPED ON A FAULT"
            } else {
                ""
            }
        );
        println!("wrote {}", csv_path.display());
        return Ok(());
    }
    if let Some(path) = &args.protocol {
        let protocol = Protocol::load(path)?.time_scaled(args.time_scale);
        let csv_path = args.out_dir.join(format!("{}.csv", args.name));
        let log = OpenLoopLog::new(&csv_path, "sample,segment,t_s", session_core, rate)?;
        println!(
            "protocol {} ({} segments, recording times x{}), open loop: class 1",
            protocol.name,
            protocol.segments.len(),
            args.time_scale
        );
        let total: f64 = protocol.segments.iter().map(|s| s.duration + 5.0).sum();
        let limit = (total * f64::from(rate)) as u64;
        let start = session.command();
        let mut prescribed = Prescribed {
            runner: ProtocolRunner::new(protocol, rate, start),
            log,
        };
        let lost = drive(
            &mut prescribed,
            &args,
            &model,
            &rig_config,
            &config_text,
            limit,
            trim.alpha,
        )?;
        prescribed.log.csv.flush()?;
        println!(
            "{:<4} {:<14} {:>10} {:>10} {:>12} {:>10}",
            "seg", "label", "alpha (deg)", "U (m/s)", "first sample", "duration"
        );
        for r in &prescribed.runner.records {
            println!(
                "{:<4} {:<14} {:>10.1} {:>10.2} {:>12} {:>9.3}s",
                r.index,
                r.label,
                r.alpha.to_degrees(),
                r.speed,
                r.first_sample,
                r.samples as f64 / f64::from(rate)
            );
        }
        println!("lost or rejected {lost}");
        println!("wrote {}", csv_path.display());
        return Ok(());
    }
    let csv_path = args.out_dir.join(format!("{}.csv", args.name));
    let recorder = Recorder::new(&csv_path, rate, (trim.alpha, trim.speed))?;
    let limit =
        (f64::from(args.trials) * (args.trial_time + args.rest + 2.0) * f64::from(rate)) as u64;
    let mut closed = ClosedLoop { session, recorder };
    let lost = drive(
        &mut closed,
        &args,
        &model,
        &rig_config,
        &config_text,
        limit,
        trim.alpha,
    )?;
    let ClosedLoop {
        session,
        mut recorder,
    } = closed;
    recorder.csv.flush()?;
    print_summary(&session, &mut recorder, lost);
    println!("wrote {}", csv_path.display());
    let labels: Vec<String> = (1..=recorder.curves.len())
        .map(|i| format!("trial {i}"))
        .collect();
    let plot: Vec<Curve<'_>> = recorder
        .curves
        .iter()
        .zip(&labels)
        .enumerate()
        .map(|(i, ((times, states), label))| Curve {
            label,
            times,
            states,
            group: i,
            dashed: false,
        })
        .collect();
    let png = args.out_dir.join(format!("{}.png", args.name));
    time_histories(
        &png,
        "tether run: closed-loop virtual free flight, simulated rig",
        &plot,
    )?;
    println!("wrote {}", png.display());
    Ok(())
}

/// Runs `controller` against the rig the arguments name; returns the
/// samples lost or rejected on the wire.
fn drive(
    controller: &mut (dyn Controller + Send),
    args: &RunArgs,
    model: &crate::model::LocustModel,
    rig_config: &crate::sim::RigConfig,
    config_text: &str,
    limit: u64,
    trim_pitch: f64,
) -> Result<u64> {
    match args.transport {
        TransportArg::InProcess => {
            let mut rig = SimulatedRig::new(model, rig_config.clone());
            let mut command = controller.command();
            for k in 0..limit {
                if stop_requested() {
                    controller.stop();
                    println!("stopped by the operator");
                    break;
                }
                let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
                let (next, done) = controller.on_sample(
                    k,
                    &sample,
                    &truth.kinematics,
                    (truth.alpha, truth.speed),
                )?;
                command = next;
                if done {
                    break;
                }
            }
            Ok(0)
        }
        TransportArg::MockSerial => {
            let config_copy = args.out_dir.join(format!("{}.rig.toml", args.name));
            std::fs::write(&config_copy, config_text)
                .with_context(|| format!("cannot write {}", config_copy.display()))?;
            let link = MockLink {
                config: &config_copy,
                rate: rig_config.sample_rate_hz,
                limit,
                trim_pitch,
            };
            drive_mock_serial(controller, &link, args.cpu)
        }
    }
}

/// Kills the mock when the run ends, however it ends.
struct MockProcess(Child);

impl Drop for MockProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Samples without a new platform heartbeat before motion stops: 30 ms
/// at 10 kHz, three beats of a 100 Hz heartbeat.
const HEARTBEAT_WATCHDOG_SAMPLES: u64 = 300;

/// How long the loop waits for a sample before it stops motion.
const STREAM_WATCHDOG: Duration = Duration::from_millis(500);

struct MockLink<'a> {
    config: &'a Path,
    rate: u32,
    limit: u64,
    trim_pitch: f64,
}

/// Runs the loop against the mock over ptys. The loop runs on a thread of
/// its own, real-time where the machine allows; returns the samples lost
/// or rejected on the wire.
fn drive_mock_serial(
    controller: &mut (dyn Controller + Send),
    link: &MockLink<'_>,
    cpu: Option<usize>,
) -> Result<u64> {
    let exe = std::env::current_exe()
        .context("cannot find the tether binary to start the mock balance")?;
    let seconds = format!("{}", link.limit as f64 / f64::from(link.rate) + 1.0);
    let mut command = Command::new(exe);
    // Lockstep: the ideal stage's motion is then exactly the commands in
    // force, which the loop knows. A free-running rig needs the stage's
    // measured motion from its feedback, which is still to come.
    command
        .args([
            "mock-balance",
            "--serial",
            "--lockstep",
            "--trim-equilibrium",
            "--duration",
            &seconds,
            "--config",
        ])
        .arg(link.config);
    let mut child = command
        .stdout(Stdio::piped())
        .spawn()
        .context("cannot start tether mock-balance")?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| anyhow!("mock balance has no stdout"))?;
    let mock = MockProcess(child);
    let mut lines = BufReader::new(stdout).lines();
    let mut announced = |prefix: &str| -> Result<String> {
        let line = lines
            .next()
            .ok_or_else(|| anyhow!("mock balance exited before announcing its ports"))??;
        line.strip_prefix(prefix)
            .map(str::to_string)
            .ok_or_else(|| anyhow!("unexpected mock output {line:?}"))
    };
    let balance_path = announced("serial: ")?;
    let platform_path = announced("platform: ")?;
    let mut balance = SerialBalance::open(&balance_path, 3_000_000)?;
    let mut platform = SerialPlatform::open(&platform_path, 3_000_000)?;
    let (rate, limit) = (link.rate, link.limit);
    let mut stage = IdealStageEstimate::new(1.0 / f64::from(rate), link.trim_pitch);
    let outcome = std::thread::scope(|scope| {
        scope
            .spawn(|| -> Result<LoopStats> {
                let realtime = crate::rt::enter_realtime(80, cpu);
                println!("loop thread: {realtime}");
                balance.send(&firmware_proto::Message::BalanceCommand(
                    firmware_proto::BalanceCommand::StartStream,
                ))?;
                let mut stats = LoopStats::default();
                let mut in_force: PlatformCommand = controller.command();
                let mut k: u64 = 0;
                let mut batch = Vec::with_capacity(4096);
                let mut last_arrival: Option<u64> = None;
                let deadline = Instant::now()
                    + Duration::from_secs_f64(limit as f64 / f64::from(rate) * 20.0 + 30.0);
                let mut last_sample_at = Instant::now();
                // (counter, sample it was first seen at)
                let mut last_heartbeat: (u32, u64) = (u32::MAX, 0);
                'run: while k < limit && Instant::now() < deadline {
                    if stop_requested() {
                        controller.stop();
                        println!("stopped by the operator");
                        break;
                    }
                    batch.clear();
                    balance.poll(Duration::from_millis(10), &mut |s, _| batch.push(s))?;
                    let Some(newest) = batch.last().copied() else {
                        // The stream watchdog: in lockstep the next sample
                        // comes straight after our command, so silence means
                        // the device or its link has failed.
                        if last_sample_at.elapsed() > STREAM_WATCHDOG {
                            controller.stop_on_fault(TrialEnd::StreamStall);
                            println!(
                                "STREAM STALL: no balance sample for {} ms after {k} samples: motion stopped",
                                STREAM_WATCHDOG.as_millis()
                            );
                            break;
                        }
                        continue;
                    };
                    last_sample_at = Instant::now();
                    if let Some(previous) = last_arrival
                        && newest.host_receive_ns.saturating_sub(previous) > 2_000_000
                        && batch.len() > 1
                    {
                        stats.stalls += 1;
                        stats.longest_stall_ns = stats
                            .longest_stall_ns
                            .max(newest.host_receive_ns - previous);
                    }
                    last_arrival = Some(newest.host_receive_ns);
                    // Every queued sample in order (catch-up), a command after
                    // each: the lockstep device waits for it.
                    let mut done = false;
                    for received in &batch {
                        let (position, tunnel) = as_sent(&in_force);
                        let kinematics = stage.apply(f64::from(position[0]));
                        let (next, finished) = controller.on_sample(
                            k,
                            &received.sample,
                            &kinematics,
                            (f64::from(position[0]), f64::from(tunnel)),
                        )?;
                        in_force = next;
                        platform.command(received.sample.sequence, &next)?;
                        k += 1;
                        if finished {
                            done = true;
                            break;
                        }
                    }
                    let sent = crate::clock::monotonic_ns();
                    for received in &batch {
                        stats
                            .arrival_to_command_ns
                            .push(sent.saturating_sub(received.host_receive_ns));
                    }
                    // The platform watchdog: a drive fault, or a heartbeat
                    // that stops, stops motion.
                    let status = platform.poll()?;
                    if let Some(heartbeat) = status.heartbeat {
                        if heartbeat.counter != last_heartbeat.0 {
                            last_heartbeat = (heartbeat.counter, k);
                        }
                        if heartbeat.state == firmware_proto::DriveState::Fault {
                            controller.stop_on_fault(TrialEnd::PlatformFault);
                            println!("PLATFORM FAULT (code {:#06x}) after {k} samples: motion stopped", heartbeat.fault_code);
                            break 'run;
                        }
                    }
                    if k.saturating_sub(last_heartbeat.1) > HEARTBEAT_WATCHDOG_SAMPLES {
                        controller.stop_on_fault(TrialEnd::PlatformFault);
                        println!(
                            "PLATFORM HEARTBEAT LOST: none for {HEARTBEAT_WATCHDOG_SAMPLES} samples after {k} samples: motion stopped"
                        );
                        break 'run;
                    }
                    if done {
                        break 'run;
                    }
                }
                let _ = balance.send(&firmware_proto::Message::BalanceCommand(
                    firmware_proto::BalanceCommand::StopStream,
                ));
                stats.lost = balance.stats().missing_samples + balance.stats().rejected_frames();
                Ok(stats)
            })
            .join()
            .map_err(|_| anyhow!("the loop thread panicked"))?
    })?;
    drop(mock);
    let mut latency = outcome.arrival_to_command_ns;
    latency.sort_unstable();
    let p = |q: f64| {
        latency
            .get(((latency.len().max(1) - 1) as f64 * q) as usize)
            .copied()
            .unwrap_or(0) as f64
            / 1e3
    };
    println!(
        "sample arrival to command: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us; stalls {} (longest {:.1} ms)",
        p(0.5),
        p(0.99),
        p(0.999),
        p(1.0),
        outcome.stalls,
        outcome.longest_stall_ns as f64 / 1e6
    );
    Ok(outcome.lost)
}

#[derive(Default)]
struct LoopStats {
    arrival_to_command_ns: Vec<u64>,
    stalls: u64,
    longest_stall_ns: u64,
    lost: u64,
}

fn print_summary(session: &Session, recorder: &mut Recorder, lost: u64) {
    match session.phase() {
        Phase::Done => {}
        Phase::Fault { sample } => {
            println!("STOPPED ON A FAULT at sample {sample}: motion frozen, session ended")
        }
        other => println!("the run ended with the session {other:?} (sample budget spent)"),
    }
    println!(
        "{:<6} {:>10} {:>16} {:>18} {:>18}",
        "trial", "duration", "ended by", "alpha range (deg)", "U range (m/s)"
    );
    for t in &session.trials {
        let ended = match t.end {
            TrialEnd::LeftEnvelope => "envelope exit",
            TrialEnd::TimeLimit => "time limit",
            TrialEnd::NonFiniteMeasurement => "bad measurement",
            TrialEnd::StoppedFlying => "stopped flying",
            TrialEnd::SensorFault => "SENSOR FAULT",
            TrialEnd::StreamStall => "STREAM STALL",
            TrialEnd::PlatformFault => "PLATFORM FAULT",
        };
        println!(
            "{:<6} {:>9.4}s {:>16} {:>8.2} .. {:>6.2} {:>8.3} .. {:>6.3}",
            t.index + 1,
            t.duration,
            ended,
            t.alpha_range.0.to_degrees(),
            t.alpha_range.1.to_degrees(),
            t.speed_range.0,
            t.speed_range.1
        );
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let max_abs = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    println!(
        "cueing error: alpha RMS {:.3} deg, max {:.3} deg; U RMS {:.4} m/s, max {:.4} m/s",
        rms(&recorder.cueing_alpha).to_degrees(),
        max_abs(&recorder.cueing_alpha).to_degrees(),
        rms(&recorder.cueing_speed),
        max_abs(&recorder.cueing_speed)
    );
    let compute = &mut recorder.compute_ns;
    compute.sort_unstable();
    let pct = |p: f64| {
        compute
            .get(((compute.len().max(1) - 1) as f64 * p) as usize)
            .copied()
            .unwrap_or(0)
    };
    println!(
        "loop compute per sample: p50 {:.2} us, p99 {:.2} us, max {:.2} us over {} samples; lost or rejected {lost}; saturated samples in trials {}",
        f64::from(pct(0.5)) / 1e3,
        f64::from(pct(0.99)) / 1e3,
        f64::from(pct(1.0)) / 1e3,
        compute.len(),
        recorder.saturated_in_trials
    );
}
