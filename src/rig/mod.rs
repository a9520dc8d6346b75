//! The rig config (`rig-config/*.toml`): which balance and platform a run
//! talks to, and what the host knows about them.
//!
//! A config with `[sim]` describes the simulated rig (in this process or
//! as the mock over a link); one with a device under `[balance]` and
//! `[platform]` describes real hardware. Both give the loop the same
//! [`HostRig`], so the controller cannot tell them apart past the drivers.
//! Errors name the file and the key, before anything is opened.

mod devices;
mod netft;
mod stages;

pub use devices::{open_balance, open_platform};
pub(crate) use stages::{RawStages, stages};

use std::path::Path;

use nalgebra::{Matrix6, Vector3, Vector6};
use serde::Deserialize;

use crate::balance::{Calibration, CanLayout, SensorMount, StreamPolicy};
use crate::canopen::cia301::SYNC_COUNTER_OVERFLOWS;
use crate::compensation::{BalanceFullScale, PayloadModel};
use crate::control::PayloadCalibrationPlan;
use crate::files::FileError;
use crate::model::{LocustModel, builtin_model_text, load_builtin};
use crate::platform::cia402::Cia402Config;
use crate::simulated_rig::{RawSim, RigConfig, SimulatedRig};
use crate::stages::Stages;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    balance: RawBalance,
    sim: Option<RawSim>,
    flight: Option<RawFlight>,
    payload: Option<RawPayload>,
    mount: Option<RawMount>,
    platform: Option<RawPlatform>,
    #[serde(default)]
    run: RunSection,
    payload_calibration: Option<PayloadCalibrationPlan>,
    #[serde(default)]
    stream: StreamPolicy,
}

/// How `tether run` reaches the simulated rig, unless its command line
/// says otherwise.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    pub transport: Option<ConfigTransport>,
    /// The SocketCAN interface of the `mock-can` transport.
    pub can_interface: Option<String>,
    /// `[run.live]`: its presence starts the Foxglove live view.
    pub live: Option<LiveSection>,
}

/// The Foxglove live view of `tether run` (`--live` on the command line).
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveSection {
    /// Where the server listens (default 127.0.0.1:8765, loopback only).
    pub address: Option<std::net::SocketAddr>,
    /// Samples a second published (default 200).
    pub rate_hz: Option<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConfigTransport {
    /// The simulated rig in the controller's process, on the sample clock.
    InProcess,
    /// The mock as a child process over ptys (the real serial drivers).
    MockSerial,
    /// The mock as a child process over CAN FD.
    MockCan,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBalance {
    sample_rate_hz: u32,
    serial: Option<RawSerialPort>,
    can: Option<RawCanBalance>,
    netft: Option<netft::RawNetft>,
    calibration: Option<RawCalibration>,
    full_scale: Option<RawFullScale>,
}

/// The balance's rated range, from its certificate.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawFullScale {
    force_N: f64,
    moment_N_m: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSerialPort {
    path: String,
    baud: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCanBalance {
    interface: String,
    layout: RawCanLayout,
    nominal_bps: u32,
    data_bps: Option<u32>,
    #[serde(default = "default_max_bus_load")]
    max_bus_load: f64,
}

fn default_sync_counter_overflow() -> u8 {
    crate::platform::cia402::SYNC_OVERFLOW
}

fn default_max_bus_load() -> f64 {
    0.9
}

#[derive(Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum RawCanLayout {
    Fd,
    Classic,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawCalibration {
    /// Required unless the counts come from `ati_file` or `[balance.netft]`.
    counts_per_N: Option<f64>,
    counts_per_N_m: Option<f64>,
    /// ATI's calibration file for the transducer, relative to this config.
    ati_file: Option<String>,
    /// Rows of the certificate's matrix (Fx Fy Fz Mx My Mz); identity if absent.
    matrix: Option<Vec<Vec<f64>>>,
    #[serde(default, deserialize_with = "crate::files::exact_array")]
    bias_force_N: [f64; 3],
    #[serde(default, deserialize_with = "crate::files::exact_array")]
    bias_moment_N_m: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFlight {
    model: String,
}

/// The payload as the balance carries it, in the sensor frame
/// (`[payload]`, or `[sim.payload]` for the simulated truth).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPayload {
    mass_kg: f64,
    #[serde(deserialize_with = "crate::files::exact_array")]
    centre_of_mass_m: [f64; 3],
    pitch_inertia_kg_m2: f64,
}

/// The insect's body axes against the sensor's (`[mount]`, `[sim.mount]`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawMount {
    pitch_deg: f64,
    #[serde(deserialize_with = "crate::files::exact_array")]
    centre_of_mass_m: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlatform {
    stages: RawStages,
    /// The firmware latches the setpoint from sample q for sample q + this.
    setpoint_latency_samples: Option<u32>,
    serial: Option<RawSerialPort>,
    can: Option<RawCanPlatform>,
    cia402: Option<RawCia402>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCanPlatform {
    interface: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCia402 {
    interface: String,
    node: u8,
    counts_per_rad: f64,
    cycle_s: f64,
    #[serde(deserialize_with = "crate::files::exact_array")]
    limits_rad: [f64; 2],
    following_error_window_rad: f64,
    heartbeat_producer_ms: u16,
    heartbeat_consumer_ms: u16,
    bit_rate: u32,
    max_bus_load: f64,
    velocity_feed_forward: bool,
    /// 0x1019: the SYNC counter's overflow (2..=240), or 0 for SYNCs
    /// without data; absent (configs before the key), 240.
    #[serde(default = "default_sync_counter_overflow")]
    sync_counter_overflow: u8,
    /// The drive's position loop, as its tuning sheet gives it.
    servo_bandwidth_hz: f64,
    servo_damping: f64,
    acceleration_limit_rad_per_s2: f64,
    servo_update_rate_hz: f64,
}

/// A validated rig config.
pub struct RigSpec {
    /// The model whose equations of motion the loop integrates (on the
    /// simulated rig, also the insect simulated).
    pub model: LocustModel,
    /// The model file's text, so a log carries the model it flew.
    pub model_text: String,
    pub sample_rate_hz: u32,
    pub host: HostRig,
    pub hardware: Hardware,
    pub run: RunSection,
    /// The controller's payload-calibration phase; without it the
    /// balance's bias and the payload are taken as configured.
    pub payload_calibration: Option<PayloadCalibrationPlan>,
    /// What the loop does about samples that never arrive.
    pub stream: StreamPolicy,
}

/// What the controller knows of the rig: the balance's calibration, the
/// payload and mount it compensates, and the model of its stages.
#[derive(Clone, Debug)]
pub struct HostRig {
    pub calibration: Calibration,
    pub payload: PayloadModel,
    pub mount: SensorMount,
    /// The balance's range: how much of it the stages' motion may spend.
    pub balance_full_scale: BalanceFullScale,
    /// What the loop assumes of the stages: the cueing's inverse models and
    /// the estimate of their motion.
    pub stages: Stages,
    /// The pitch stage's model when it is a CiA 402 drive's.
    pub pitch_stage: Option<crate::cueing::StageModel>,
    /// The setpoint computed from sample q drives the stages from sample
    /// q + this on: 1 in lockstep, the firmware's latch on a real rig.
    pub setpoint_latency_samples: u32,
}

impl HostRig {
    /// The stages' accelerations (pitch rad/s², surge and heave m/s²) at
    /// which the payload's inertial load alone reaches the balance's full
    /// scale: what a share of the range allows a move.
    pub fn acceleration_at_full_scale(&self) -> [f64; 3] {
        let pitch = self
            .payload
            .pitch_acceleration_at_full_scale(&self.balance_full_scale);
        let linear = self
            .payload
            .linear_acceleration_at_full_scale(&self.balance_full_scale);
        [pitch, linear, linear]
    }
}

pub enum Hardware {
    /// The simulated rig: its truth, which the host side is given as if
    /// calibrated.
    Simulated(Box<RigConfig>),
    Devices(Devices),
}

/// Real hardware, opened only when a run starts.
#[derive(Clone, Debug, PartialEq)]
pub struct Devices {
    pub balance: BalanceDevice,
    pub platform: PlatformDevice,
}

#[derive(Clone, Debug, PartialEq)]
pub enum BalanceDevice {
    Serial {
        path: String,
        baud: u32,
    },
    Can {
        interface: String,
        layout: CanLayout,
        timing: firmware_proto::can::BusTiming,
        max_bus_load: f64,
    },
    /// An ATI Net F/T or Axia streaming RDT over UDP.
    Netft {
        address: std::net::SocketAddr,
        /// `ft_sequence` counts per sample at the configured rate.
        ft_sequence_per_sample: u32,
        receive_buffer_bytes: usize,
    },
}

impl Hardware {
    /// Whether the commands reach the tunnel and the surge stage, which
    /// carry the flow speed. A CiA 402 drive moves its one axis only.
    pub fn commands_flow_speed(&self) -> bool {
        match self {
            Self::Simulated(_) => true,
            Self::Devices(d) => !matches!(d.platform, PlatformDevice::Cia402 { .. }),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum PlatformDevice {
    /// `firmware-proto` platform firmware on a serial port.
    Serial { path: String, baud: u32 },
    /// `firmware-proto` platform firmware on CAN FD.
    Can { interface: String },
    /// A CiA 402 servo drive in CSP mode, on the pitch axis.
    Cia402 {
        interface: String,
        config: Cia402Config,
    },
}

impl RigSpec {
    pub fn load(path: &Path) -> Result<Self, FileError> {
        let text = crate::files::read_text(path)?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, FileError> {
        Self::parse_with_model(text, path, None)
    }

    /// As [`parse`](Self::parse), but with the model given as text (from a
    /// log, or a what-if replay's `--model`) instead of the one it names.
    pub fn parse_with_model(
        text: &str,
        path: &Path,
        model: Option<(&str, &Path)>,
    ) -> Result<Self, FileError> {
        let raw: RawFile = crate::files::parse_toml(text, path)?;
        let invalid = |key: &str, problem: String| FileError::invalid(path, key, problem);
        let rate = raw.balance.sample_rate_hz;
        if !(1..=100_000).contains(&rate) {
            return Err(invalid(
                "balance.sample_rate_hz",
                format!("must be 1..=100000 Hz, found {rate}"),
            ));
        }
        if let Some((key, problem)) = raw
            .payload_calibration
            .as_ref()
            .and_then(PayloadCalibrationPlan::problem)
        {
            return Err(invalid(&format!("payload_calibration.{key}"), problem));
        }
        if let Some((key, problem)) = raw.stream.problem() {
            return Err(invalid(key, problem));
        }
        let (model, model_text, host, hardware) = match raw.sim {
            Some(sim) => {
                // The simulated rig flies the insect it simulates, and the
                // host knows its truth; real-rig keys would be ignored.
                for (present, key) in [
                    (raw.flight.is_some(), "flight"),
                    (raw.payload.is_some(), "payload"),
                    (raw.mount.is_some(), "mount"),
                    (raw.platform.is_some(), "platform"),
                    (raw.balance.serial.is_some(), "balance.serial"),
                    (raw.balance.can.is_some(), "balance.can"),
                    (raw.balance.netft.is_some(), "balance.netft"),
                    (raw.balance.calibration.is_some(), "balance.calibration"),
                    (raw.balance.full_scale.is_some(), "balance.full_scale"),
                ] {
                    if present {
                        return Err(invalid(
                            key,
                            "describes a real rig, and this config has [sim]: the simulated rig's own is under [sim]".into(),
                        ));
                    }
                }
                let (locust, model_text, rig) =
                    crate::simulated_rig::simulated_rig(sim, rate, path, model)?;
                let host = HostRig {
                    balance_full_scale: rig.sensor.full_scale(),
                    calibration: SimulatedRig::new(&locust, rig.clone())
                        .sensor()
                        .calibration()
                        .clone(),
                    payload: rig.payload,
                    mount: rig.mount,
                    stages: rig.stages(),
                    pitch_stage: None,
                    setpoint_latency_samples: rig.setpoint_latency_samples,
                };
                (locust, model_text, host, Hardware::Simulated(Box::new(rig)))
            }
            None => {
                if raw.run.transport.is_some() || raw.run.can_interface.is_some() {
                    return Err(invalid(
                        "run.transport",
                        "chooses how to reach the simulated rig, and this config has no [sim]"
                            .into(),
                    ));
                }
                let flight = raw.flight.ok_or_else(|| {
                    invalid(
                        "flight.model",
                        "missing: a real rig's config names the model it flies (or has [sim])"
                            .into(),
                    )
                })?;
                let (locust, model_text) =
                    resolve_model(&flight.model, "flight.model", path, model)?;
                let balance = balance_device(&raw.balance, rate, &invalid)?;
                let ati = netft::ati_file(raw.balance.calibration.as_ref(), path, &invalid)?;
                let calibration = match &raw.balance.netft {
                    Some(box_config) => netft::calibration(
                        raw.balance.calibration.as_ref(),
                        box_config,
                        ati.as_ref(),
                        &invalid,
                    )?,
                    None => calibration(raw.balance.calibration.as_ref(), ati.as_ref(), &invalid)?,
                };
                let balance_full_scale = match (raw.balance.full_scale.as_ref(), &ati) {
                    (None, Some(ati)) => ati.full_scale(),
                    (None, None) => {
                        return Err(invalid(
                            "balance.full_scale",
                            "missing: the balance's rated range (force_N, moment_N_m), from its certificate (or balance.calibration.ati_file)".into(),
                        ));
                    }
                    (Some(full_scale), ati) => {
                        // From an insect balance's mN to a bird's hundreds of N.
                        let stated = BalanceFullScale {
                            force: plausible(
                                &invalid,
                                "balance.full_scale.force_N",
                                full_scale.force_N,
                                (1e-4, 1e4),
                                "N",
                            )?,
                            moment: plausible(
                                &invalid,
                                "balance.full_scale.moment_N_m",
                                full_scale.moment_N_m,
                                (1e-7, 1e3),
                                "N m",
                            )?,
                        };
                        if let Some(ati) = ati {
                            netft::within_rating(&stated, &ati.full_scale(), &invalid)?;
                        }
                        stated
                    }
                };
                let payload = payload_model(
                    raw.payload.as_ref().ok_or_else(|| {
                        invalid(
                            "payload",
                            "missing: the payload's mass, centre of mass and pitch inertia".into(),
                        )
                    })?,
                    "payload",
                    locust.gravity,
                    &invalid,
                )?;
                let mount = sensor_mount(
                    raw.mount.as_ref().ok_or_else(|| {
                        invalid(
                            "mount",
                            "missing: the body axes' pitch and centre of mass".into(),
                        )
                    })?,
                    "mount",
                    &invalid,
                )?;
                let platform = raw.platform.ok_or_else(|| {
                    invalid("platform", "missing: the platform's link and stages".into())
                })?;
                let (platform_device, pitch_stage) = platform_device(&platform, rate, &invalid)?;
                let stages = stages(&platform.stages, "platform.stages", &invalid)?;
                if pitch_stage.is_some() && matches!(platform.stages, RawStages::Table(_)) {
                    return Err(invalid(
                        "platform.stages",
                        "is a table, and a CiA 402 drive's pitch stage is its servo keys under [platform.cia402] (it moves no other stage): use \"realistic\" or \"ideal\"".into(),
                    ));
                }
                let latency_key = "platform.setpoint_latency_samples";
                let setpoint_latency_samples = match (
                    &platform_device,
                    platform.setpoint_latency_samples,
                ) {
                    // CSP: a setpoint sent after SYNC k applies at SYNC k + 1,
                    // which the drive's stage model carries as its delay.
                    (PlatformDevice::Cia402 { .. }, None) => 1,
                    (PlatformDevice::Cia402 { .. }, Some(_)) => {
                        return Err(invalid(
                            latency_key,
                            "is for firmware-proto platforms; a CiA 402 drive latches at SYNC"
                                .into(),
                        ));
                    }
                    (_, Some(d)) if (1..=1000).contains(&d) => d,
                    (_, Some(d)) => {
                        return Err(invalid(
                            latency_key,
                            format!("must be 1..=1000 samples, found {d}"),
                        ));
                    }
                    (_, None) => {
                        return Err(invalid(
                            latency_key,
                            "missing: the samples after which the platform firmware applies a setpoint (its latch)".into(),
                        ));
                    }
                };
                let host = HostRig {
                    calibration,
                    payload,
                    mount,
                    balance_full_scale,
                    stages,
                    pitch_stage,
                    setpoint_latency_samples,
                };
                (
                    locust,
                    model_text,
                    host,
                    Hardware::Devices(Devices {
                        balance,
                        platform: platform_device,
                    }),
                )
            }
        };
        Ok(Self {
            model,
            model_text,
            sample_rate_hz: rate,
            host,
            hardware,
            run: raw.run,
            payload_calibration: raw.payload_calibration,
            stream: raw.stream,
        })
    }

    /// The simulated rig's truth, or an error naming the config: for the
    /// tools that need one (`mock-balance`, in-process runs).
    pub fn simulated(&self, path: &Path) -> Result<&RigConfig, FileError> {
        match &self.hardware {
            Hardware::Simulated(rig) => Ok(rig),
            Hardware::Devices(_) => Err(FileError::invalid(
                path,
                "sim",
                "missing: this config describes real devices, not the simulated rig".to_string(),
            )),
        }
    }
}

/// A built-in locust (R, G, B) or a model file relative to the config, or
/// the text given in its place.
pub(crate) fn resolve_model(
    name: &str,
    key: &str,
    config: &Path,
    given: Option<(&str, &Path)>,
) -> Result<(LocustModel, String), FileError> {
    if let Some((text, model_path)) = given {
        return Ok((LocustModel::parse(text, model_path)?, text.to_string()));
    }
    if let Some(builtin) = builtin_model_text(name) {
        return Ok((load_builtin(name)?, builtin.to_string()));
    }
    // The model's own error names its file and key; this says which
    // config and key sent us there.
    let relative = config.parent().unwrap_or(Path::new(".")).join(name);
    let referenced = |e: FileError| FileError::invalid(config, key, e.to_string());
    let text = crate::files::read_text(&relative).map_err(referenced)?;
    Ok((LocustModel::load(&relative).map_err(referenced)?, text))
}

pub(crate) fn finite3(
    invalid: &impl Fn(&str, String) -> FileError,
    key: &str,
    v: [f64; 3],
) -> Result<Vector3<f64>, FileError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::from(v))
    } else {
        Err(invalid(key, format!("must be finite, found {v:?}")))
    }
}

/// A magnitude within the range real hardware has: a value far outside
/// it is a typo (an exponent too many), not a rig, and would run (a
/// calibration never ending, a sensor reading nothing) rather than fail.
pub(crate) fn plausible(
    invalid: &impl Fn(&str, String) -> FileError,
    key: &str,
    v: f64,
    (low, high): (f64, f64),
    unit: &str,
) -> Result<f64, FileError> {
    if v.is_finite() && (low..=high).contains(&v) {
        Ok(v)
    } else {
        Err(invalid(
            key,
            format!("must be within the plausible range {low:e} to {high:e} {unit}, found {v:e}"),
        ))
    }
}

/// A balance's sensitivities, counts per N and per N m: gauges with 16-
/// to 32-bit converters over full scales of mN to kN.
pub(crate) const COUNTS_PER_N_RANGE: (f64, f64) = (1.0, 1e12);
pub(crate) const COUNTS_PER_N_M_RANGE: (f64, f64) = (1.0, 1e15);

fn positive(
    invalid: &impl Fn(&str, String) -> FileError,
    key: &str,
    v: f64,
) -> Result<f64, FileError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid(key, format!("must be positive, found {v}")))
    }
}

pub(crate) fn payload_model(
    raw: &RawPayload,
    section: &str,
    gravity: f64,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<PayloadModel, FileError> {
    Ok(PayloadModel {
        mass: positive(invalid, &format!("{section}.mass_kg"), raw.mass_kg)?,
        centre_of_mass: finite3(
            invalid,
            &format!("{section}.centre_of_mass_m"),
            raw.centre_of_mass_m,
        )?,
        pitch_inertia: positive(
            invalid,
            &format!("{section}.pitch_inertia_kg_m2"),
            raw.pitch_inertia_kg_m2,
        )?,
        gravity,
    })
}

pub(crate) fn sensor_mount(
    raw: &RawMount,
    section: &str,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<SensorMount, FileError> {
    if !(raw.pitch_deg.is_finite() && raw.pitch_deg.abs() <= 90.0) {
        return Err(invalid(
            &format!("{section}.pitch_deg"),
            format!("must be within ±90°, found {}", raw.pitch_deg),
        ));
    }
    Ok(SensorMount::pitched(
        raw.pitch_deg.to_radians(),
        finite3(
            invalid,
            &format!("{section}.centre_of_mass_m"),
            raw.centre_of_mass_m,
        )?,
    ))
}

fn calibration(
    raw: Option<&RawCalibration>,
    ati: Option<&crate::balance::AtiCalibration>,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<Calibration, FileError> {
    let raw = raw.ok_or_else(|| {
        invalid(
            "balance.calibration",
            "missing: the balance's sensitivities (counts_per_N, counts_per_N_m)".into(),
        )
    })?;
    let (per_n, per_nm) =
        netft::counts_per_unit(raw, ati.and_then(|a| a.counts_per_si()), invalid)?;
    let per_n = plausible(
        invalid,
        "balance.calibration.counts_per_N",
        per_n,
        COUNTS_PER_N_RANGE,
        "counts/N",
    )?;
    let per_nm = plausible(
        invalid,
        "balance.calibration.counts_per_N_m",
        per_nm,
        COUNTS_PER_N_M_RANGE,
        "counts/(N m)",
    )?;
    let matrix = match (&raw.matrix, ati) {
        (None, Some(ati)) => ati.matrix_si(),
        (Some(_), Some(_)) => {
            return Err(invalid(
                "balance.calibration.matrix",
                "and ati_file both give the matrix: keep one".into(),
            ));
        }
        (None, None) => Matrix6::identity(),
        (Some(rows), None) => {
            if rows.len() != 6 || rows.iter().any(|r| r.len() != 6) {
                return Err(invalid(
                    "balance.calibration.matrix",
                    "needs 6 rows of 6 values (Fx Fy Fz Mx My Mz)".into(),
                ));
            }
            let m = Matrix6::from_fn(|i, j| rows[i][j]);
            if m.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    "balance.calibration.matrix",
                    "must be finite".into(),
                ));
            }
            // A singular matrix loses a component of the wrench for good.
            if m.try_inverse().is_none() {
                return Err(invalid(
                    "balance.calibration.matrix",
                    "is singular: some wrench would read as zero".into(),
                ));
            }
            m
        }
    };
    let mut calibration = Calibration::new([per_n, per_n, per_n, per_nm, per_nm, per_nm], matrix);
    set_bias(&mut calibration, raw, invalid)?;
    Ok(calibration)
}

/// The configured tare, subtracted after the matrix.
fn set_bias(
    calibration: &mut Calibration,
    raw: &RawCalibration,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<(), FileError> {
    let force = finite3(
        invalid,
        "balance.calibration.bias_force_N",
        raw.bias_force_N,
    )?;
    let moment = finite3(
        invalid,
        "balance.calibration.bias_moment_N_m",
        raw.bias_moment_N_m,
    )?;
    calibration.bias = Vector6::new(force.x, force.y, force.z, moment.x, moment.y, moment.z);
    Ok(())
}

fn balance_device(
    raw: &RawBalance,
    rate: u32,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<BalanceDevice, FileError> {
    if let Some(box_config) = &raw.netft {
        if raw.serial.is_some() || raw.can.is_some() {
            return Err(invalid(
                "balance",
                "has [balance.netft] and another link: one balance, one link".into(),
            ));
        }
        return netft::device(box_config, invalid);
    }
    match (&raw.serial, &raw.can) {
        (Some(serial), None) => Ok(BalanceDevice::Serial {
            path: non_empty(invalid, "balance.serial.path", &serial.path)?,
            baud: baud(invalid, "balance.serial.baud", serial.baud)?,
        }),
        (None, Some(can)) => {
            let layout = match can.layout {
                RawCanLayout::Fd => CanLayout::Fd,
                RawCanLayout::Classic => CanLayout::Classic,
            };
            if (layout == CanLayout::Fd) != can.data_bps.is_some() {
                return Err(invalid(
                    "balance.can.data_bps",
                    "is needed for layout \"fd\" and meaningless for \"classic\"".into(),
                ));
            }
            if !(can.max_bus_load > 0.0 && can.max_bus_load <= 1.0) {
                return Err(invalid(
                    "balance.can.max_bus_load",
                    format!("must be in (0, 1], found {}", can.max_bus_load),
                ));
            }
            let timing = firmware_proto::can::BusTiming {
                nominal_bps: can.nominal_bps,
                data_bps: can.data_bps,
            };
            crate::balance::check_can_rate(timing, rate, can.max_bus_load)
                .map_err(|e| invalid("balance.can", e.to_string()))?;
            Ok(BalanceDevice::Can {
                interface: non_empty(invalid, "balance.can.interface", &can.interface)?,
                layout,
                timing,
                max_bus_load: can.max_bus_load,
            })
        }
        (Some(_), Some(_)) => Err(invalid(
            "balance",
            "has both [balance.serial] and [balance.can]: one balance, one link".into(),
        )),
        (None, None) => Err(invalid(
            "balance",
            "needs [balance.serial], [balance.can] or [balance.netft] (or the config needs [sim])"
                .into(),
        )),
    }
}

fn platform_device(
    raw: &RawPlatform,
    rate: u32,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<(PlatformDevice, Option<crate::cueing::StageModel>), FileError> {
    match (&raw.serial, &raw.can, &raw.cia402) {
        (Some(serial), None, None) => Ok((
            PlatformDevice::Serial {
                path: non_empty(invalid, "platform.serial.path", &serial.path)?,
                baud: baud(invalid, "platform.serial.baud", serial.baud)?,
            },
            None,
        )),
        (None, Some(can), None) => Ok((
            PlatformDevice::Can {
                interface: non_empty(invalid, "platform.can.interface", &can.interface)?,
            },
            None,
        )),
        (None, None, Some(c)) => {
            let key = |k: &str| format!("platform.cia402.{k}");
            let node = crate::canopen::cia301::NodeId::new(c.node).ok_or_else(|| {
                invalid(
                    &key("node"),
                    format!("must be a CANopen node ID 1..=127, found {}", c.node),
                )
            })?;
            let cycle = positive(invalid, &key("cycle_s"), c.cycle_s)?;
            // The loop sends one CSP cycle every so many samples, so the
            // cycle must be a whole number of sample periods.
            let per_cycle = cycle * f64::from(rate);
            if (per_cycle - per_cycle.round()).abs() > 1e-6 || per_cycle.round() < 1.0 {
                return Err(invalid(
                    &key("cycle_s"),
                    format!(
                        "must be a whole number of sample periods (1/{rate} s), found {cycle} s"
                    ),
                ));
            }
            let [low, high] = c.limits_rad;
            if !(low.is_finite() && high.is_finite() && low < high) {
                return Err(invalid(
                    &key("limits_rad"),
                    format!("needs [low, high] with low < high, found [{low}, {high}]"),
                ));
            }
            if c.heartbeat_producer_ms == 0 {
                return Err(invalid(
                    &key("heartbeat_producer_ms"),
                    "must be positive: 0 tells the drive to send no heartbeat, and the master \
                     sees the drive operational in it at start-up and stops the run when it stops"
                        .into(),
                ));
            }
            if c.heartbeat_consumer_ms <= c.heartbeat_producer_ms {
                return Err(invalid(
                    &key("heartbeat_consumer_ms"),
                    format!(
                        "must exceed heartbeat_producer_ms ({}), or every beat is late",
                        c.heartbeat_producer_ms
                    ),
                ));
            }
            if !(c.max_bus_load > 0.0 && c.max_bus_load <= 1.0) {
                return Err(invalid(
                    &key("max_bus_load"),
                    format!("must be in (0, 1], found {}", c.max_bus_load),
                ));
            }
            if c.bit_rate == 0 {
                return Err(invalid(&key("bit_rate"), "must be positive".into()));
            }
            let sync_counter = match c.sync_counter_overflow {
                0 => None,
                n if SYNC_COUNTER_OVERFLOWS.contains(&n) => Some(n),
                n => {
                    return Err(invalid(
                        &key("sync_counter_overflow"),
                        format!("must be 0 (SYNCs without data) or 2..=240, found {n}"),
                    ));
                }
            };
            let config = Cia402Config {
                cycle_s: cycle,
                limits: c.limits_rad,
                following_error_window: positive(
                    invalid,
                    &key("following_error_window_rad"),
                    c.following_error_window_rad,
                )?,
                heartbeat_producer_ms: c.heartbeat_producer_ms,
                heartbeat_consumer_ms: c.heartbeat_consumer_ms,
                bit_rate: c.bit_rate,
                max_bus_load: c.max_bus_load,
                commands_per_cycle: per_cycle.round() as u32,
                velocity_feed_forward: c.velocity_feed_forward,
                sync_counter,
                ..Cia402Config::pitch(
                    node,
                    positive(invalid, &key("counts_per_rad"), c.counts_per_rad)?,
                )
            };
            let load = config.bus_plan().check();
            if let Err(problem) = load {
                return Err(invalid("platform.cia402", problem.to_string()));
            }
            let stage = config.stage_model(
                positive(invalid, &key("servo_bandwidth_hz"), c.servo_bandwidth_hz)?,
                positive(invalid, &key("servo_damping"), c.servo_damping)?,
                positive(
                    invalid,
                    &key("acceleration_limit_rad_per_s2"),
                    c.acceleration_limit_rad_per_s2,
                )?,
                positive(
                    invalid,
                    &key("servo_update_rate_hz"),
                    c.servo_update_rate_hz,
                )?,
            );
            Ok((
                PlatformDevice::Cia402 {
                    interface: non_empty(invalid, &key("interface"), &c.interface)?,
                    config,
                },
                Some(stage),
            ))
        }
        (None, None, None) => Err(invalid(
            "platform",
            "needs [platform.serial], [platform.can] or [platform.cia402]".into(),
        )),
        _ => Err(invalid(
            "platform",
            "names more than one link: one of [platform.serial], [platform.can], [platform.cia402]"
                .into(),
        )),
    }
}

fn non_empty(
    invalid: &impl Fn(&str, String) -> FileError,
    key: &str,
    v: &str,
) -> Result<String, FileError> {
    if v.trim().is_empty() {
        Err(invalid(key, "must not be empty".into()))
    } else {
        Ok(v.to_string())
    }
}

fn baud(invalid: &impl Fn(&str, String) -> FileError, key: &str, v: u32) -> Result<u32, FileError> {
    if (300..=20_000_000).contains(&v) {
        Ok(v)
    } else {
        Err(invalid(
            key,
            format!("must be 300..=20000000 baud, found {v}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_real_rigs_name_their_devices() {
        let serial = RigSpec::parse(
            include_str!("../../rig-config/rig-serial.toml"),
            Path::new("rig-serial.toml"),
        )
        .unwrap();
        let Hardware::Devices(devices) = &serial.hardware else {
            panic!("rig-serial.toml is a real rig");
        };
        assert_eq!(
            devices.balance,
            BalanceDevice::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 3_000_000
            }
        );
        assert!(
            matches!(&devices.platform, PlatformDevice::Serial { path, .. } if path == "/dev/ttyUSB1")
        );
        assert_eq!(serial.host.setpoint_latency_samples, 20);
        assert_eq!(serial.host.calibration.counts_per_unit[0], 2e7);
        assert_eq!(serial.model.name, "G");

        let can = RigSpec::parse(
            include_str!("../../rig-config/rig-can.toml"),
            Path::new("rig-can.toml"),
        )
        .unwrap();
        let Hardware::Devices(devices) = &can.hardware else {
            panic!("rig-can.toml is a real rig");
        };
        assert!(matches!(
            devices.balance,
            BalanceDevice::Can {
                layout: CanLayout::Fd,
                ..
            }
        ));
        let PlatformDevice::Cia402 { interface, config } = &devices.platform else {
            panic!("rig-can.toml's platform is a CiA 402 drive");
        };
        assert_eq!((interface.as_str(), config.node.get()), ("can1", 1));
        // 10 kHz samples on a 1 kHz CSP cycle: one cycle every 10 commands.
        assert_eq!(config.commands_per_cycle, 10);
        // The cueing's pitch model is the drive's: the target acts a cycle
        // late and is reached, interpolated, a cycle on, less the one
        // sample a one-sample latch takes anyway.
        let stage = can.host.pitch_stage.unwrap();
        assert_eq!(stage.bandwidth_hz, 100.0);
        assert!((stage.delay_s - 1.9e-3).abs() < 1e-15, "{}", stage.delay_s);
        assert_eq!(config.sync_counter, Some(240));
        // 0 sends SYNCs without data; a config from before the key counts
        // to 240, as its runs did.
        let text = include_str!("../../rig-config/rig-can.toml");
        for (edited, expected) in [
            (
                text.replace("sync_counter_overflow = 240", "sync_counter_overflow = 0"),
                None,
            ),
            (text.replace("sync_counter_overflow = 240", ""), Some(240)),
        ] {
            let spec = RigSpec::parse(&edited, Path::new("rig-can.toml")).unwrap();
            let Hardware::Devices(devices) = &spec.hardware else {
                panic!()
            };
            let PlatformDevice::Cia402 { config, .. } = &devices.platform else {
                panic!()
            };
            assert_eq!(config.sync_counter, expected);
        }
    }
}
