//! The command line. Clap types live here; each subcommand has its own
//! file under `commands/`; only [`main`] turns results into exit codes.
//! Arguments are validated before any file or port is touched.

/// `println!` that never panics: a controller whose stdout was closed
/// (piped into `head`, a closed terminal) must keep flying and stop
/// safely, not die on a failed print.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

mod commands;
pub mod exit;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

#[derive(Parser, Debug)]
#[command(
    name = "tether",
    version,
    about = "Hardware-in-the-loop controller for tethered-insect flight rigs",
    long_about = "Hardware-in-the-loop controller for tethered-insect flight rigs: a locust \
on a six-axis force balance, its measured forces fed through the seed paper's equations of \
motion, and a motion platform moving it along the trajectory it would fly free. The same \
tool records the forces (class 1), plays a flow back (class 2), flies the closed loop \
(class 3), fits, simulates and analyses the models.\n\nStart with `tether run --config \
rig-config/sim-ideal.toml` (closed-loop flight on the simulated rig). The words used here \
(class 1/2/3, NLTP/NLTI/LTI, F1, lockstep, latch, trim, envelope) are explained in \
docs/glossary.md.",
    after_help = exit::exit_status_help()
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Offline simulation of the seed's models (NLTP: nonlinear time-periodic, the
    /// forces beating with the wings; NLTI: their wing-beat average; LTI: linearised at
    /// forward flight), §5.2, Figs 8–12.
    Sim(SimArgs),
    /// The simulated rig (balance, platform, locust) as its own process, speaking the
    /// real wire protocol over ptys or SocketCAN.
    #[command(
        after_help = "Fault kinds and their fields (for --fault and a rig config's \
[[sim.faults]]): docs/faults.md. Each fault takes exactly one of at_s or at_sample, e.g. \
'{ kind = \"stall\", duration_s = 0.2, at_s = 5.0 }'. Kinds: drop_frames, corrupt_bytes, \
stall, duplicate_frames, reorder_frames, saturate_channel, adc_fault, bias_jump, disconnect, \
drive_fault, lost_heartbeat, late_setpoints, following_error."
    )]
    MockBalance(MockBalanceArgs),
    /// A simulated CANopen CiA 402 servo drive on a SocketCAN interface.
    MockCia402(MockCia402Args),
    /// Bring-up of a new rig, no insect needed: the balance at rest (rate, noise, bias,
    /// margin), then the platform (identity, heartbeat, pose, a slow small pitch move and
    /// back against the model), left disabled. Exits non-zero if any check fails.
    Check(CheckArgs),
    /// Closed-loop virtual free flight (the seed's third class, §6.2), in trials; or,
    /// with --protocol, class 1 force recordings; with --playback, a class 2 playback.
    Run(RunArgs),
    /// What a run log holds: channels, counts, gaps, faults, segments, timing.
    Inspect(InspectArgs),
    /// One CSV per channel of a run log, units in the header.
    Export(ExportArgs),
    /// A finished copy of a log a killed run left unfinished: every intact
    /// chunk, with summary, indexes and footer, in a new file.
    Recover(RecoverArgs),
    /// PNG figures of a run log's states and forces.
    Plot(PlotArgs),
    /// Live state, mode, flight and loop health of a running `tether run`.
    Monitor(MonitorArgs),
    /// An operator command to a running `tether run`: hold, resume or stop.
    Ctl(CtlArgs),
    /// Re-runs a log's loop on its logged samples and checks it bit for bit.
    Replay(ReplayArgs),
    /// Equilibria, LTI modes, NLTI fixed points, NLTP periodic orbits and
    /// their Floquet multipliers, continued in a parameter (§4.8, §5.3, §6.4).
    Analyze(AnalyzeArgs),
    /// Identify a force model from class-1 logs (seed §4): model file, report, figures.
    Fit(FitArgs),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ContinuationArg {
    /// Pitch-rate damping M_q, N m s/rad (default range: 0 to -200 I_yy).
    #[value(name = "m-q", alias = "M_q", alias = "mq")]
    MQ,
    /// X_q, N s/rad (needs --to).
    #[value(name = "x-q", alias = "X_q", alias = "xq")]
    XQ,
    /// Z_q, N s/rad (needs --to).
    #[value(name = "z-q", alias = "Z_q", alias = "zq")]
    ZQ,
    /// A speed feedback X += -k (u - u_e), k in N s/m (default range: 0 to 20 m).
    SpeedGain,
    /// No continuation.
    None,
}

#[derive(Args, Debug)]
pub struct AnalyzeArgs {
    /// Built-in locust(s) from Table 2: R, G or B. Repeat or comma-separate.
    #[arg(long, value_delimiter = ',')]
    pub locust: Vec<String>,
    /// Model file(s) in the `rig-config/models` format (e.g. from `tether fit`).
    #[arg(long)]
    pub model: Vec<PathBuf>,
    /// The parameter to continue the orbit near forward flight in.
    #[arg(long, value_enum, default_value_t = ContinuationArg::MQ)]
    pub continuation: ContinuationArg,
    /// Start of the continuation range, SI (default: the model's own value;
    /// 0 for the speed gain).
    #[arg(long, allow_negative_numbers = true)]
    pub from: Option<f64>,
    /// End of the continuation range, SI. A negative value in e-notation
    /// needs `=`: `--to=-1e-3` (or write `--to -0.001`).
    #[arg(long, allow_negative_numbers = true)]
    pub to: Option<f64>,
    /// Continuation steps (crossings are then bisected to 1e-6 of the range).
    #[arg(long, default_value_t = 40)]
    pub steps: usize,
    /// Release times over one wing beat for the time-in-envelope sweep (0: none).
    #[arg(long, default_value_t = 64)]
    pub sweep_t0: usize,
    /// Perturbations of u for the sweep, m/s.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,0.001,-0.001,0.01,-0.01"
    )]
    pub sweep_du: Vec<f64>,
    /// Longest sweep run, s.
    #[arg(long, default_value_t = 5.0)]
    pub sweep_duration: f64,
    /// Newton tolerance on |P(x) - x| (state units).
    #[arg(long, default_value = "1e-10")]
    pub tolerance: f64,
    /// Relative tolerance of the shooting integrator (extrapolation).
    #[arg(long, default_value = "1e-12")]
    pub rtol: f64,
    /// Directory for the JSON report and figures.
    #[arg(long, default_value = "logs")]
    pub out_dir: PathBuf,
    /// JSON report (default: <out-dir>/analyze.json).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Directory for the PNG figures (default: the out dir).
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Skip the figures.
    #[arg(long, conflicts_with = "figures")]
    pub no_figures: bool,
}

#[derive(Args, Debug)]
pub struct FitArgs {
    /// Logs of `tether run --protocol`: an angle series (with references)
    /// and a speed series.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// The insect's body mass, weighed, kg.
    #[arg(long)]
    pub mass_kg: f64,
    /// The insect's pitching moment of inertia, measured, kg m^2.
    #[arg(long)]
    pub pitch_inertia_kg_m2: f64,
    /// The model's name, and the stem of the files written.
    #[arg(long, default_value = "fitted")]
    pub name: String,
    /// Directory for the model file, the report and the figures.
    #[arg(long, default_value = "logs")]
    pub out_dir: PathBuf,
    /// Refit the linear periodic model without the outlier conditions.
    #[arg(long)]
    pub drop_outliers: bool,
    /// Skip the §4.4 zeroth-coefficient correction (to see what it does).
    #[arg(long)]
    pub no_zeroth_correction: bool,
    /// Harmonics of the fit carried forward (the seed's 8; 10 are fitted first).
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u8).range(1..=10))]
    pub harmonics: u8,
    /// The reference condition's flow angle, degrees: the angle series' reference
    /// recordings and the speed series are flown there (the seed's 7°).
    #[arg(long, default_value_t = 7.0, allow_negative_numbers = true)]
    pub alpha_ref_deg: f64,
    /// The reference condition's flow speed, m/s (the seed's 3.5).
    #[arg(long, default_value_t = 3.5)]
    pub speed_ref_m_per_s: f64,
    /// Also write recording K's phase vector, forces and coefficient
    /// statistics as CSV (for an independent check).
    #[arg(long, value_name = "K")]
    pub export_recording: Option<usize>,
}

#[derive(Args, Debug)]
pub struct MonitorArgs {
    /// The rig whose run to watch (`tether run --rig`).
    #[arg(long, default_value = "sim", value_parser = clap::builder::NonEmptyStringValueParser::new())]
    pub rig: String,
    /// Stop after receiving this many states (default: until Ctrl-C).
    #[arg(long)]
    pub samples: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub seconds: Option<f64>,
}

#[derive(Args, Debug)]
pub struct CtlArgs {
    /// What to tell the run.
    #[arg(value_enum)]
    pub command: CtlCommand,
    /// The rig whose run to command (`tether run --rig`).
    #[arg(long, default_value = "sim", value_parser = clap::builder::NonEmptyStringValueParser::new())]
    pub rig: String,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CtlCommand {
    /// End the trial, return to trim and hold there.
    Hold,
    /// Let trials start again.
    Resume,
    /// End the session cleanly.
    Stop,
}

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// A run's MCAP log (the first part of a split log); a truncated one is read up to
    /// its damage.
    pub log: PathBuf,
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// The rig config naming the real devices (e.g. rig-config/rig-serial.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// The pitch move out and back, rad (nose up positive; at most 0.2).
    #[arg(long, default_value_t = 0.05, allow_negative_numbers = true)]
    pub move_rad: f64,
    /// Print the report as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct RecoverArgs {
    /// The log (its first part, for a split log: the copy joins the parts).
    pub log: PathBuf,
    /// The copy's path (default: LOG's name with `-recovered`); never an
    /// existing file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A run's MCAP log (the first part of a split log).
    pub log: PathBuf,
    /// Directory for the CSV files.
    #[arg(long)]
    pub csv: PathBuf,
}

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// A run's MCAP log (the first part of a split log).
    pub log: PathBuf,
    /// Directory for the PNG files (default: beside the log).
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A run's MCAP log (the first part of a split log).
    pub log: PathBuf,
    /// What-if: fly the logged samples with this model file instead.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// What-if: fly the logged samples with this rig config instead.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The log of a what-if run (default: beside the input, `-whatif`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Class 2 from a log: drive the simulated platform along the logged
    /// flow, open loop, and log the new run.
    #[arg(long, conflicts_with_all = ["model", "config"])]
    pub to_platform: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum HoldArg {
    /// Force extrapolated linearly over the sample (second order).
    Linear,
    /// Force held constant over the sample (first order).
    Zero,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FirstTrialArg {
    /// Once the flight detector has seen 0.5 s of steady flight, at a wing beat's start.
    OnSteadyFlight,
    /// At sample 0, the insect taken to fly from there.
    AtFirstSample,
}

#[derive(Args, Debug)]
#[command(after_help = exit::exit_status_help())]
pub struct RunArgs {
    /// Rig config (default: the embedded rig-config/sim.toml, the simulated rig in process).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Closed-loop trials to fly (each from trim until it leaves the envelope or
    /// reaches --trial-time, then a return to trim and a rest).
    #[arg(long, default_value_t = 3, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub trials: u32,
    /// Longest trial, s.
    #[arg(long, default_value_t = 5.0, value_name = "SECONDS")]
    pub trial_time: f64,
    /// Rest at the trim pose between trials, s.
    #[arg(long, default_value_t = 0.5, value_name = "SECONDS")]
    pub rest: f64,
    /// End the run after this many seconds of samples.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// How the measured force is held over a sample while the equations of motion
    /// are stepped (RK4).
    #[arg(long = "force-hold", value_enum, value_name = "METHOD", default_value_t = HoldArg::Linear)]
    pub hold: HoldArg,
    /// Coupling of the flow angle: 0 holds it at trim, 1 is free flight.
    #[arg(long, default_value_t = 1.0, value_name = "FRACTION")]
    pub coupling_alpha: f64,
    /// Coupling of the flow speed: 0 holds it at trim, 1 is free flight.
    #[arg(long, default_value_t = 1.0, value_name = "FRACTION")]
    pub coupling_speed: f64,
    /// When the first trial starts: once the flight detector has seen
    /// steady flight, or at the first sample with the insect taken to fly
    /// from there (to line up with `tether sim`). A payload calibration
    /// needs the former.
    #[arg(long, value_enum, default_value_t = FirstTrialArg::OnSteadyFlight)]
    pub first_trial: FirstTrialArg,
    /// Where the rig is: the simulated rig in this process, or the mock
    /// balance as a separate process over real ptys or CAN (lockstep).
    /// Default: the config's `run.transport`, else in process.
    #[arg(long, value_enum)]
    pub transport: Option<TransportArg>,
    /// The SocketCAN interface for `--transport mock-can` (default: the
    /// config's `run.can_interface`, else vcan0).
    #[arg(long, value_name = "INTERFACE")]
    pub can_interface: Option<String>,
    /// Pin the loop thread to this CPU.
    #[arg(long, value_name = "CPU")]
    pub cpu: Option<usize>,
    /// Fly the simulated rig in process as fast as it computes, not at its
    /// balance's rate (batch work, tests). The log is the same, sample for
    /// sample; only monitor, ctl and the live view have less to watch.
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// The model the loop flies (a `tether fit` model file), instead of the
    /// one the config names; on the simulated rig the insect stays the
    /// config's `[sim] locust`, so a fitted model is rehearsed against it.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Run a class 1 protocol (rig-config/protocols/) instead of closed-loop trials.
    #[arg(long, value_name = "FILE")]
    pub protocol: Option<PathBuf>,
    /// Class 2: move the insect along this recorded flow (a CSV with
    /// time, alpha_rad and U_m_per_s, as `tether sim` writes).
    #[arg(long, conflicts_with = "protocol", value_name = "CSV")]
    pub playback: Option<PathBuf>,
    /// Multiply the protocol's recording times (rehearsals: 0.01 turns 15 s into 0.15 s).
    #[arg(long, default_value_t = 1.0, value_name = "FACTOR")]
    pub time_scale: f64,
    /// Directory for the log, the summary's figure and any CSV.
    #[arg(long, default_value = "logs", value_name = "DIR")]
    pub out_dir: PathBuf,
    /// The log's name stem: NAME.mcap, NAME.png (default: the UTC date
    /// and time, run-2026-12-24T03-40-12). A recording of that name that
    /// exists is never replaced: the run is refused.
    #[arg(long, value_name = "STEM")]
    pub name: Option<String>,
    /// What a full log queue does: stop the experiment, or count and go on.
    #[arg(long, value_enum, default_value_t = LogOverflowArg::Stop)]
    pub log_overflow: LogOverflowArg,
    /// The rig's name for live state and operator commands (iceoryx2
    /// services tether/<rig>/...).
    #[arg(long, default_value = "sim", value_name = "NAME", value_parser = clap::builder::NonEmptyStringValueParser::new())]
    pub rig: String,
    /// Serve a live view to Foxglove on this address (default
    /// 127.0.0.1:8765, loopback only); the config's `[run.live]` does too.
    #[arg(long, value_name = "ADDR", num_args = 0..=1)]
    pub live: Option<Option<std::net::SocketAddr>>,
    /// Samples a second the live view publishes (default: the config's
    /// `run.live.rate_hz`, else 200).
    #[arg(long, value_name = "HZ")]
    pub live_rate_hz: Option<f64>,
    /// Records the log queue holds.
    #[arg(long, default_value_t = 1 << 16, value_name = "RECORDS")]
    pub log_queue: usize,
    /// How the log's chunks are compressed: lz4 replays faster (1.4x);
    /// zstd makes files 12 % smaller.
    #[arg(long, value_enum, default_value_t = LogCompressionArg::Lz4)]
    pub log_compression: LogCompressionArg,
    /// Start a new part of the log (run.002.mcap, …) every this many
    /// seconds of samples, so the writer's index stays bounded (0: one
    /// file). Every part is a whole MCAP file; `inspect`, `replay` and
    /// `fit` read the parts from the first on.
    #[arg(long, default_value_t = 600.0, value_name = "SECONDS")]
    pub log_split_s: f64,
    /// Silence on the balance stream for longer than this stops motion, ms.
    /// (Tests on a loaded machine, whose subject is not the watchdog,
    /// raise it: there the simulated device is starved, not failed.)
    #[arg(long, default_value_t = 500, value_name = "MS")]
    pub stream_watchdog_ms: u64,
    /// Slow the log writer by this much per record (tests of overflow).
    #[arg(long, default_value_t = 0, hide = true)]
    pub log_throttle_us: u64,
    /// Make log writes fail after this many bytes, as a full disk would
    /// (tests of the write-failure path).
    #[arg(long, hide = true)]
    pub log_fail_after_bytes: Option<u64>,
    /// Have the mock balance write every sample it makes to this file, as
    /// ground truth for tests of what the wire lost or corrupted.
    #[arg(long, hide = true, value_name = "FILE")]
    pub mock_truth: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogCompressionArg {
    Lz4,
    /// zstd at its default level (3).
    Zstd,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogOverflowArg {
    /// Stop the experiment: the log would lose records.
    Stop,
    /// Count the lost records, log the count, and go on.
    Continue,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TransportArg {
    /// The simulated rig in this process, on the sample clock.
    InProcess,
    /// `tether mock-balance` as its own process over two ptys (lockstep).
    MockSerial,
    /// The mock over SocketCAN (CAN FD), on `--can-interface`.
    MockCan,
}

#[derive(Args, Debug)]
pub struct MockCia402Args {
    /// The SocketCAN interface (classic CAN frames).
    #[arg(long, value_name = "INTERFACE")]
    pub can: String,
    /// The drive's CANopen node ID, 1..=127.
    #[arg(long, default_value_t = 1)]
    pub node: u8,
    /// The servo's natural frequency, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub servo_hz: f64,
    /// The servo's damping ratio.
    #[arg(long, default_value_t = 0.7)]
    pub damping: f64,
    /// Where the motor stands at power-up, encoder counts.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    pub initial_counts: i32,
    /// A fault to inject: SYNC:CODE, e.g. 3000:0x4310 (repeatable).
    #[arg(long)]
    pub fault: Vec<String>,
    /// An object the drive refuses to map into a PDO, e.g. 0x60F4 (repeatable).
    #[arg(long)]
    pub refuse_map: Vec<String>,
    /// An SDO write the drive aborts: INDEX:SUB:CODE, e.g. 0x6065:0:0x06090031.
    #[arg(long)]
    pub abort_write: Vec<String>,
    /// Exit after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Exit after this many seconds without a frame, once one was received.
    #[arg(long, default_value_t = 2.0)]
    pub idle_exit: f64,
}

#[derive(Args, Debug)]
pub struct MockBalanceArgs {
    /// Serve on new pseudo-terminals (balance and platform) and print
    /// their paths.
    #[arg(long, required_unless_present_any = ["can", "netft"], conflicts_with_all = ["can", "netft"])]
    pub serial: bool,
    /// Serve the balance as a simulated ATI Net F/T speaking RDT on this
    /// loopback UDP address (port 0: any free one, announced); the
    /// platform on a pty, as with --serial.
    #[arg(long, value_name = "ADDRESS", conflicts_with = "can")]
    pub netft: Option<std::net::SocketAddr>,
    /// The simulated Net F/T's output: calibrated F/T or raw gauges.
    #[arg(long, value_enum, default_value_t = NetftOutputArg::Ft, requires = "netft")]
    pub netft_output: NetftOutputArg,
    /// Its calibrated output's counts per N (force) ...
    #[arg(long, default_value_t = 1e6, requires = "netft")]
    pub netft_counts_per_n: f64,
    /// ... and per N m (torque).
    #[arg(long, default_value_t = 1e9, requires = "netft")]
    pub netft_counts_per_n_m: f64,
    /// Its "RDT output buffer": records per datagram.
    #[arg(long, default_value_t = 1, requires = "netft")]
    pub netft_buffer: u32,
    /// ft_sequence steps per sample (the box's internal rate over its
    /// output rate).
    #[arg(long, default_value_t = 1, requires = "netft")]
    pub netft_ft_per_sample: u32,
    /// Serve the balance on this SocketCAN interface instead.
    #[arg(long, value_name = "INTERFACE")]
    pub can: Option<String>,
    /// The CAN frame layout: one CAN FD frame a sample, or three classic.
    #[arg(long, value_enum, default_value_t = CanLayoutArg::Fd)]
    pub can_layout: CanLayoutArg,
    /// Also serve a simulated CiA 402 drive with this node ID, whose
    /// position loop moves this balance's pitch stage: a rig whose stage
    /// is a servo drive (`[platform.cia402]`), for closed loops. Its
    /// servo is the realistic pitch stage's, with no delay of its own.
    #[arg(long, requires = "can")]
    pub cia402_node: Option<u8>,
    /// The drive's bus (default: the balance's, `--can`).
    #[arg(long, requires = "cia402_node")]
    pub cia402_interface: Option<String>,
    /// The drive's encoder counts per radian.
    #[arg(long, default_value_t = 100_000.0)]
    pub cia402_counts_per_rad: f64,
    /// The drive's position loop: natural frequency, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub cia402_servo_hz: f64,
    /// The drive's position loop: damping ratio.
    #[arg(long, default_value_t = 0.7)]
    pub cia402_damping: f64,
    /// A drive fault to inject: SYNC:CODE, e.g. 3000:0x4310 (repeatable).
    #[arg(long, requires = "cia402_node")]
    pub cia402_fault: Vec<String>,
    /// The simulated rig to serve (the `[sim]` section of a rig config);
    /// the options below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sample rate, Hz (default 10000).
    #[arg(long)]
    pub rate: Option<u32>,
    /// Stop after this many seconds of samples (default: until killed). Samples
    /// are counted once a host has started the stream (or with --autostart).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Exit after this many seconds with no host streaming: before the
    /// first start, or since the last stop (default: wait for a host for
    /// good). For scripts whose host may never come.
    #[arg(long, value_name = "SECONDS")]
    pub idle_exit_s: Option<f64>,
    /// Built-in locust whose forces the balance reads (default G).
    #[arg(long)]
    pub locust: Option<String>,
    /// Noise seed: the same seed gives the same stream, bit for bit.
    #[arg(long)]
    pub seed: Option<u64>,
    /// White measurement noise, counts RMS (default 20).
    #[arg(long)]
    pub noise_counts: Option<f64>,
    /// Stream at once instead of waiting for the host's StartStream.
    #[arg(long)]
    pub autostart: bool,
    /// Make sample k+1 only after the platform setpoint from sample k.
    #[arg(long)]
    pub lockstep: bool,
    /// The platform latches the setpoint computed from sample q for sample
    /// q + N, as firmware on the balance's sample clock does (a real rig
    /// config's `platform.setpoint_latency_samples`; default: the config's
    /// `sim.setpoint_latency_samples`). Without either, a lockstep device
    /// latches for the next sample and a free-running one for 20 samples
    /// on, as `rig-config/rig-serial.toml` states the reference firmware's
    /// latch.
    #[arg(long, value_name = "N")]
    pub setpoint_latency_samples: Option<u32>,
    /// Write every sample made, before any stream fault, to this file:
    /// per sample the sequence (u32), six counts (i32) and the status
    /// (u8), little-endian. The ground truth of what the host should see.
    #[arg(long, value_name = "FILE")]
    pub truth: Option<PathBuf>,
    /// Start the stages and tunnel at the locust's forward-flight
    /// equilibrium (a closed loop's trim) instead of its reference.
    #[arg(long)]
    pub trim_equilibrium: bool,
    /// The simulated platform starts Enabled (`=true`: a device that
    /// never heard of the lifecycle). By default it powers up Disabled, as
    /// the wire spec says, and takes setpoints only once the host's Enable
    /// has taken it to Enabled.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub platform_enabled_at_start: bool,
    /// Realistic stages (bandwidth, delay, limits) instead of ideal ones.
    #[arg(long, conflicts_with = "ideal")]
    pub realistic: bool,
    /// Ideal stages: every command followed exactly and at once.
    #[arg(long)]
    pub ideal: bool,
    /// The balance clock's error, ppm.
    #[arg(long, allow_negative_numbers = true)]
    pub clock_ppm: Option<f64>,
    /// A stable symlink for the balance pty, re-pointed when a disconnect
    /// fault replugs it.
    #[arg(long)]
    pub link: Option<PathBuf>,
    /// A scheduled fault as a TOML inline table, e.g.
    /// '{ kind = "drop_frames", count = 10, at_s = 1.0 }'. Repeatable. The kinds
    /// and their fields are listed below and in docs/faults.md.
    #[arg(long)]
    pub fault: Vec<String>,
    /// Exit (SIGTERM) when the process with this PID, the parent, dies:
    /// `tether run` passes its own, so a killed run leaves no mock behind.
    #[arg(long, hide = true, value_name = "PID")]
    pub exit_with_parent: Option<u32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DynamicsArg {
    /// Nonlinear time-periodic: the forces beat with the wings (eq 4.10).
    Nltp,
    /// Nonlinear time-invariant: the forces averaged over a wing beat.
    Nlti,
    /// Linear time-invariant: the NLTI linearised at forward flight (F1).
    Lti,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EnvelopeArg {
    /// 2.0–5.5 m/s, 0–14°: where the forces were measured (Figs 8–9).
    Fitted,
    /// 2.0–5.5 m/s, −5–30°: free-flying locusts (Figs 10–12).
    Free,
    /// Run for the full duration.
    None,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum NetftOutputArg {
    Ft,
    Gauges,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CanLayoutArg {
    /// One CAN FD frame a sample.
    Fd,
    /// Three classic CAN frames a sample.
    Classic,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Dormand–Prince 5(4), adaptive, with dense output.
    Dopri5,
    /// Gragg–Bulirsch–Stoer extrapolation (for tight tolerances).
    Extrapolation,
}

#[derive(Args, Debug)]
pub struct SimArgs {
    /// Reproduce one of the seed's figures (8, 9, 10, 11 or 12).
    #[arg(long, value_parser = clap::value_parser!(u32).range(8..=12),
          conflicts_with_all = ["locust", "model", "dynamics", "du", "dw", "dq", "dtheta_deg", "t0", "envelope"])]
    pub figure: Option<u32>,
    /// Built-in locust(s) from Table 2: R, G or B. Repeat or comma-separate.
    #[arg(long, value_delimiter = ',')]
    pub locust: Vec<String>,
    /// Model file(s) in the `rig-config/models` format.
    #[arg(long)]
    pub model: Vec<PathBuf>,
    /// Model(s) to integrate.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub dynamics: Vec<DynamicsArg>,
    /// Perturbation(s) of u from equilibrium, m/s.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub du: Vec<f64>,
    /// Perturbation of w from equilibrium, m/s.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub dw: f64,
    /// Initial pitch rate, rad/s.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub dq: f64,
    /// Perturbation of theta from equilibrium, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub dtheta_deg: f64,
    /// Release time(s) t0, s: the wing-beat phase is 2 pi f t0.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub t0: Vec<f64>,
    /// Longest run, s.
    #[arg(long, default_value_t = 5.0)]
    pub duration: f64,
    /// Envelope that ends a run.
    #[arg(long, value_enum)]
    pub envelope: Option<EnvelopeArg>,
    /// The integrator.
    #[arg(long, value_enum, default_value_t = MethodArg::Dopri5)]
    pub method: MethodArg,
    /// The integrator's relative tolerance. The NLTP models diverge at ~10/s, so
    /// loose tolerances give plausible wrong answers after ~1 s.
    #[arg(long, default_value = "1e-10")]
    pub rtol: f64,
    /// The integrator's absolute tolerance (state units: m/s, rad/s, rad).
    #[arg(long, default_value = "1e-12")]
    pub atol: f64,
    /// Spacing of the written states, s.
    #[arg(long, default_value_t = 2e-4)]
    pub output_step: f64,
    /// Instead of single runs, report time inside the envelope for N
    /// release times spread over one wing beat.
    #[arg(long, value_name = "N")]
    pub sweep_t0: Option<usize>,
    /// Directory for CSV and PNG output.
    #[arg(long, default_value = "logs")]
    pub out_dir: PathBuf,
    /// File stem for the outputs (default: from the figure or "sim").
    #[arg(long)]
    pub name: Option<String>,
}

/// Parses the command line and runs the command; `src/main.rs` turns
/// the result into the exit status ([`exit::ExitStatus::of`]).
pub fn main() -> anyhow::Result<exit::Outcome> {
    let cli = Cli::parse();
    // Before any thread: memory freed from large blocks goes back to the
    // kernel instead of staying resident (and locked) in an arena.
    if let Err(e) = crate::rt::hold_mmap_threshold(crate::rt::MMAP_THRESHOLD_BYTES) {
        eprintln!("warning: {e}; freed large blocks may stay resident");
    }
    // Reports end quietly when piped into `head`. Never for the processes
    // of a running rig: a closed stdout must not kill the controller.
    if matches!(
        cli.command,
        Command::Inspect(_) | Command::Export(_) | Command::Recover(_)
    ) {
        crate::rt::restore_default_sigpipe();
    }
    let done = |result: anyhow::Result<()>| result.map(|()| exit::Outcome::Done);
    match cli.command {
        Command::Sim(args) => done(commands::sim::run(args)),
        Command::MockBalance(args) => done(commands::mock_balance::run(args)),
        Command::MockCia402(args) => done(commands::mock_cia402::run(args)),
        Command::Check(args) => commands::check::run(args),
        Command::Run(args) => commands::run::run(args).map(exit::Outcome::Run),
        Command::Inspect(args) => done(commands::inspect::run(args)),
        Command::Export(args) => done(commands::export::run(args)),
        Command::Recover(args) => done(commands::recover::run(args)),
        Command::Plot(args) => done(commands::plot_log::run(args)),
        Command::Monitor(args) => commands::live::monitor(args),
        Command::Ctl(args) => done(commands::live::ctl(args)),
        Command::Replay(args) => commands::replay::run(args),
        Command::Analyze(args) => done(commands::analyze::run(args)),
        Command::Fit(args) => done(commands::fit::run(args)),
    }
}
