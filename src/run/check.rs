//! `tether check`: a new rig's bring-up, with no insect and nothing fast.
//! The balance streams alone at rest (its rate against its identity, each
//! channel's mean, noise and margin to full scale); then the platform is
//! identified, its heartbeat timed, its pose read, and, only if all that
//! passed, it is enabled and moved slowly out in pitch and back with its
//! feedback held against the host's stage model, and left disabled. The
//! lifecycle and the move are the run's own (`lifecycle`, `trim_move`),
//! so a rig that passes here brings up the same way under `tether run`.

use std::time::Duration;

use anyhow::Result;
use firmware_proto::{
    BalanceCommand, BalanceIdentity, DriveState, Message, PlatformCommand as Lifecycle,
};
use serde::Serialize;

use super::drive::{OpenDevices, describe_balance, describe_platform, open_devices};
use super::lifecycle::{
    Identified, IdentityMismatch, LifecycleError, check_balance, check_platform,
    command_and_observe, identify, wind_down,
};
use super::link::{DEFAULT_FEEDBACK_TOLERANCE_RAD, HEARTBEAT_WATCHDOG_S, SETPOINT_TRANSIT_NS};
use super::trim_move::TrimMove;
use crate::balance::{
    BalanceSource, GapFiller, ReceivedSample, StreamPolicy, StreamVerdict, extend_sequence_32,
};
use crate::clock::{SampleClock, monotonic_ns};
use crate::control::{
    ModelAgainstFeedback, PlatformCommand, SetpointLatch, StageEstimate, stage_setpoint,
};
use crate::platform::Platform;
use crate::rig::{Devices, HostRig};
use crate::stages::PlatformPose;

/// How long the balance streams at rest, in its own samples, s.
pub const REST_S: f64 = 1.0;

/// How far the measured rate may be from the identity's, as a fraction:
/// a crystal is off by 1e-4 at most; a balance ticking on the wrong
/// divider, or dropping whole frames, is off by far more.
pub const RATE_TOLERANCE: f64 = 0.01;

/// The share of each channel's full scale that must stay free at rest:
/// the cueing may spend a quarter of the range on the payload's inertial
/// loads (rig config, `balance.full_scale`) and the insect's own forces
/// need the rest.
pub const MIN_REST_MARGIN: f64 = 0.5;

/// The largest pitch move `--move-rad` may ask for, rad.
pub const MAX_MOVE_RAD: f64 = 0.2;

/// How long the stream may stay silent before the check calls it
/// stopped, s.
const STREAM_SILENCE_S: f64 = 1.0;

const CHANNELS: [(&str, &str); 6] = [
    ("Fx", "N"),
    ("Fy", "N"),
    ("Fz", "N"),
    ("Mx", "N m"),
    ("My", "N m"),
    ("Mz", "N m"),
];

/// What the check is asked to do.
#[derive(Clone, Copy, Debug)]
pub struct CheckPlan {
    /// The pitch move out and back, rad (positive: nose up).
    pub move_rad: f64,
}

/// Which part of the rig a failed check is about, and so the exit status
/// (docs/exit-codes.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureKind {
    /// A device's identity differs from the rig config.
    Identity,
    /// The balance's stream: silent, off its rate, losing samples.
    Stream,
    /// The balance's converter: saturated, flagged, too little margin.
    Sensor,
    /// The platform: silent, its heartbeat stopped, a state never
    /// reached, its feedback off the model.
    Platform,
}

/// One check that did not pass, naming the device and the field.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckFailure {
    pub kind: FailureKind,
    /// "balance" or "platform".
    pub device: &'static str,
    /// The message field, or the rig config key, that was off.
    pub field: String,
    pub message: String,
}

/// One balance channel at rest, in SI units (N or N m), the calibration
/// matrix applied and the tare not subtracted.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ChannelAtRest {
    pub name: &'static str,
    pub unit: &'static str,
    pub mean: f64,
    /// Sample standard deviation: the noise.
    pub std: f64,
    pub max_abs: f64,
    /// The config's full scale for the channel.
    pub full_scale: f64,
    /// `1 - max_abs / full_scale`.
    pub margin: f64,
    /// The config's tare for the channel (`balance.calibration.bias_*`).
    pub config_bias: f64,
}

/// What the balance said and did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BalanceCheck {
    pub device: String,
    pub config_rate_hz: u32,
    /// `None` for a balance whose protocol has no identity (RDT).
    pub identity_rate_hz: Option<u32>,
    pub serial_number: Option<u32>,
    pub firmware_version: Option<[u8; 3]>,
    /// From the earliest arrivals at each end of the rest window.
    pub measured_rate_hz: Option<f64>,
    pub samples: u64,
    pub missing: u64,
    /// Frames rejected by CRC or framing.
    pub rejected: u64,
    pub channels: Vec<ChannelAtRest>,
}

/// What the platform said and did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlatformCheck {
    pub device: String,
    /// From its PlatformIdentity; `None` for a CiA 402 drive, whose
    /// identity objects the start-up notes give.
    pub serial_number: Option<u32>,
    pub firmware_version: Option<[u8; 3]>,
    pub latch_ticks: Option<u32>,
    pub sample_rate_hz: Option<u32>,
    /// Its heartbeat's state when found, and its pose by its feedback
    /// (pitch rad, surge m, heave m).
    pub found_state: String,
    pub pose: [f64; 3],
    /// Heartbeats per second of the balance's samples, and the longest
    /// wait between two, s.
    pub heartbeat_hz: Option<f64>,
    pub longest_heartbeat_gap_s: Option<f64>,
    pub moved: Option<MoveCheck>,
}

/// The slow move out and back.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MoveCheck {
    pub move_rad: f64,
    /// Each way, s.
    pub duration_s: f64,
    /// What the feedback was held against: the host's stage model, or a
    /// CiA 402 drive's own following error.
    pub held_against: &'static str,
    /// Feedback frames held against the model, the largest difference
    /// (rad) and the bound.
    pub compared: u64,
    pub worst_rad: f64,
    pub tolerance_rad: f64,
    /// The pitch the feedback reported furthest out, and last, rad.
    pub peak_pitch_rad: f64,
    pub end_pitch_rad: f64,
    pub setpoints_sent: u64,
    pub setpoints_withheld: u64,
}

/// The check's report: what each device said, what was measured, what
/// failed and what was not done.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CheckReport {
    pub balance: Option<BalanceCheck>,
    pub platform: Option<PlatformCheck>,
    pub failures: Vec<CheckFailure>,
    pub skipped: Vec<String>,
    /// What the balance's driver said as it opened it (a Net F/T's
    /// receive buffer).
    pub balance_notes: Vec<String>,
    /// What the platform's driver said as it opened it (a CiA 402
    /// drive's start-up).
    pub platform_notes: Vec<String>,
    /// What was done to leave the platform safe.
    pub platform_left: Option<String>,
}

impl CheckReport {
    /// Whether every check passed.
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }

    fn fail(&mut self, kind: FailureKind, device: &'static str, field: &str, message: String) {
        self.failures.push(CheckFailure {
            kind,
            device,
            field: field.to_string(),
            message,
        });
    }

    fn lifecycle_failed(&mut self, error: &LifecycleError) {
        let (kind, device, field) = match error {
            LifecycleError::NoBalanceIdentity { .. } => {
                (FailureKind::Stream, "balance", "BalanceIdentity")
            }
            LifecycleError::NoPlatformIdentity { .. } => {
                (FailureKind::Platform, "platform", "PlatformIdentity")
            }
            LifecycleError::NoHeartbeat { .. } => {
                (FailureKind::Platform, "platform", "PlatformHeartbeat")
            }
            LifecycleError::NoPose { .. } => {
                (FailureKind::Platform, "platform", "PlatformFeedback")
            }
            LifecycleError::FaultAtStart { .. } | LifecycleError::StateTimeout { .. } => {
                (FailureKind::Platform, "platform", "PlatformHeartbeat.state")
            }
            LifecycleError::Mismatch(m) => {
                self.mismatch(m);
                return;
            }
            LifecycleError::Platform(_) => (FailureKind::Platform, "platform", "link"),
            LifecycleError::Balance(_) => (FailureKind::Stream, "balance", "link"),
        };
        self.fail(kind, device, field, error.to_string());
    }

    fn mismatch(&mut self, m: &IdentityMismatch) {
        let (device, field) = match m {
            IdentityMismatch::Protocol { device, .. } => (*device, "protocol_version".to_string()),
            IdentityMismatch::BalanceRate { .. } => ("balance", "balance.sample_rate_hz".into()),
            IdentityMismatch::CountsPerUnit { key, .. } => {
                ("balance", format!("balance.calibration.{key}"))
            }
            IdentityMismatch::Matrix { .. } => ("balance", "balance.calibration.matrix".into()),
            IdentityMismatch::Latch { .. } => {
                ("platform", "platform.setpoint_latency_samples".into())
            }
            IdentityMismatch::PlatformRate { .. } => ("platform", "balance.sample_rate_hz".into()),
        };
        self.fail(FailureKind::Identity, device, &field, m.to_string());
    }
}

/// Runs the check on the devices `devices` names, as the rig config
/// describes them. An error is a device that would not open or a link
/// that failed outright; everything else is in the report.
pub fn check_rig(
    devices: &Devices,
    sample_rate_hz: u32,
    host: &HostRig,
    stream: &StreamPolicy,
    plan: CheckPlan,
) -> Result<CheckReport> {
    let OpenDevices {
        mut balance,
        mut platform,
        balance_notes,
        platform_notes,
    } = open_devices(devices, sample_rate_hz)?;
    let mut report = CheckReport {
        balance_notes,
        platform_notes,
        ..CheckReport::default()
    };
    let now = monotonic_ns;
    let lifecycle = platform.has_lifecycle();
    let seen = if lifecycle {
        match identify(balance.as_mut(), platform.as_mut(), &now) {
            Ok(seen) => Some(seen),
            Err(e) => {
                report.lifecycle_failed(&e);
                return Ok(report);
            }
        }
    } else {
        report.skipped.push(format!(
            "the platform on {} walks no firmware-proto lifecycle: the balance's identity is not checked{}",
            describe_platform(&devices.platform),
            if platform.reports_on_sample_clock() {
                ", nor the platform's identity, heartbeat and move"
            } else {
                "; the drive's identity is its start-up's (its notes), and its move is held against its own following error"
            }
        ));
        None
    };
    if let Some(seen) = &seen {
        if let Some(b) = &seen.balance
            && let Err(m) = check_balance(b, sample_rate_hz, host)
        {
            report.mismatch(&m);
        }
        if let Err(m) = check_platform(&seen.platform, sample_rate_hz, host) {
            report.mismatch(&m);
        }
        if seen.found == DriveState::Fault {
            report.lifecycle_failed(&LifecycleError::FaultAtStart {
                code: seen.fault_code,
            });
        }
    }
    let identity = seen.as_ref().and_then(|s| s.balance.as_ref());
    let mut heartbeat = HeartbeatWatch::default();
    let balance_check = rest_stream(
        balance.as_mut(),
        platform.as_mut(),
        (describe_balance(&devices.balance), identity, sample_rate_hz),
        (host, stream),
        &mut heartbeat,
        &mut report,
    );
    let rate = balance_check
        .identity_rate_hz
        .unwrap_or(balance_check.config_rate_hz);
    report.balance = Some(balance_check);
    let Some(seen) = seen else {
        // A CiA 402 drive, enabled as it opened: its move, on its SYNCs.
        if !platform.reports_on_sample_clock() {
            let check = if report.passed() {
                synced_move_and_back(
                    balance.as_mut(),
                    platform.as_mut(),
                    (describe_platform(&devices.platform), rate, host),
                    plan,
                    &mut report,
                )
            } else {
                report.skipped.push(
                    "the move: nothing is moved on a rig that failed a check before it".into(),
                );
                None
            };
            report.platform = check;
        }
        // Its driver leaves it disabled.
        report.platform_left = Some(match platform.finish() {
            Ok(done) => done.unwrap_or_else(|| "as its driver leaves it".into()),
            Err(e) => {
                report.fail(
                    FailureKind::Platform,
                    "platform",
                    "state",
                    format!("NOT LEFT SAFE: {e}"),
                );
                format!("NOT LEFT SAFE: {e}")
            }
        });
        return Ok(report);
    };
    let mut platform_check = PlatformCheck {
        device: describe_platform(&devices.platform),
        serial_number: Some(seen.platform.serial_number),
        firmware_version: Some(seen.platform.firmware_version),
        latch_ticks: Some(seen.platform.latch_ticks),
        sample_rate_hz: Some(seen.platform.sample_rate_hz),
        found_state: format!("{:?}", seen.found),
        pose: [
            seen.start_pose.pitch,
            seen.start_pose.surge,
            seen.start_pose.heave,
        ],
        heartbeat_hz: None,
        longest_heartbeat_gap_s: None,
        moved: None,
    };
    if report.passed() {
        let moved = move_and_back(
            balance.as_mut(),
            platform.as_mut(),
            (&seen, rate, host),
            plan,
            &mut heartbeat,
            &mut report,
        );
        let moved = match moved {
            Ok(moved) => moved,
            Err(e) => {
                report.lifecycle_failed(&e);
                None
            }
        };
        platform_check.moved = moved;
    } else {
        report.skipped.push(
            "the move: nothing is enabled or moved on a rig that failed a check before it".into(),
        );
    }
    platform_check.heartbeat_hz = heartbeat.rate_hz(rate);
    platform_check.longest_heartbeat_gap_s = heartbeat.longest_gap_s(rate);
    report.platform = Some(platform_check);
    let after_fault = !report.passed();
    report.platform_left = Some(match wind_down(platform.as_mut(), after_fault, &now) {
        Ok(done) => done,
        Err(e) => {
            report.lifecycle_failed(&e);
            format!("NOT LEFT SAFE: {e}")
        }
    });
    Ok(report)
}

/// New heartbeats, timed in the balance's samples while it streams (a
/// platform beats on while the stream pauses; those beats are not
/// counted).
#[derive(Default)]
struct HeartbeatWatch {
    /// Beats and ticks of the streams before this one.
    beats_before: u32,
    ticks_before: u64,
    /// (counter, tick) of the first and of the newest heartbeat of this
    /// stream.
    first: Option<(u32, u64)>,
    last: Option<(u32, u64)>,
    /// The first tick this stream was observed at.
    since: Option<u64>,
    longest_gap_ticks: u64,
    lost_reported: bool,
}

impl HeartbeatWatch {
    /// The stream starts again: time without a stream is not counted.
    fn resume(&mut self) {
        if let (Some((c0, t0)), Some((c1, t1))) = (self.first, self.last) {
            self.beats_before += c1.wrapping_sub(c0);
            self.ticks_before += t1 - t0;
        }
        (self.first, self.last, self.since) = (None, None, None);
    }

    /// What the platform reported by the balance's tick (its heartbeat's
    /// counter) while `doing`; whether the heartbeat has newly stopped,
    /// which goes into `report`.
    fn observe(
        &mut self,
        counter: Option<u32>,
        (tick, rate): (u64, u32),
        doing: &str,
        report: &mut CheckReport,
    ) -> bool {
        let since = *self.since.get_or_insert(tick);
        if let Some(c) = counter
            && self.last.is_none_or(|(last, _)| last != c)
        {
            // A counter already seen when the stream began dates from
            // before it.
            let at = if self.last.is_none() { since } else { tick };
            self.first.get_or_insert((c, at));
            self.last = Some((c, at));
        }
        let heard = self.last.map_or(since, |(_, at)| at);
        let gap = tick.saturating_sub(heard);
        self.longest_gap_ticks = self.longest_gap_ticks.max(gap);
        let window = (HEARTBEAT_WATCHDOG_S * f64::from(rate)) as u64;
        let lost = gap > window && !self.lost_reported;
        self.lost_reported |= lost;
        if lost {
            report.fail(
                FailureKind::Platform,
                "platform",
                "PlatformHeartbeat",
                format!(
                    "the platform sent no heartbeat for {HEARTBEAT_WATCHDOG_S} s while {doing} (by sample {tick})"
                ),
            );
        }
        lost
    }

    fn rate_hz(&self, rate: u32) -> Option<f64> {
        let (mut beats, mut ticks) = (self.beats_before, self.ticks_before);
        if let (Some((c0, t0)), Some((c1, t1))) = (self.first, self.last) {
            beats += c1.wrapping_sub(c0);
            ticks += t1 - t0;
        }
        (ticks > 0).then(|| f64::from(beats) * f64::from(rate) / ticks as f64)
    }

    fn longest_gap_s(&self, rate: u32) -> Option<f64> {
        (self.first.is_some() || self.ticks_before > 0)
            .then(|| self.longest_gap_ticks as f64 / f64::from(rate.max(1)))
    }
}

/// Streams the balance for [`REST_S`] of its samples, the platform
/// untouched (a CiA 402 drive held where it stands), and measures each channel; its rate is held against its
/// identity's (the config's, for a balance with none). Failures go into
/// `report`.
fn rest_stream(
    balance: &mut dyn BalanceSource,
    platform: &mut dyn Platform,
    (device, identity, config_rate_hz): (String, Option<&BalanceIdentity>, u32),
    (host, policy): (&HostRig, &StreamPolicy),
    heartbeat: &mut HeartbeatWatch,
    report: &mut CheckReport,
) -> BalanceCheck {
    let rate = identity.map_or(config_rate_hz, |b| b.sample_rate_hz);
    let wanted = (REST_S * f64::from(rate)).round() as u64;
    let mut gaps = GapFiller::new(policy, rate);
    let mut readings: Vec<[f64; 6]> = Vec::with_capacity(wanted as usize + 64);
    let mut arrivals: Vec<(u64, u64)> = Vec::with_capacity(wanted as usize + 64);
    let mut sequence = None;
    let mut first = None;
    let mut stream_failed = false;
    let mut sensor_failed = false;
    let stats_before = *balance.stats();
    let lifecycle = platform.has_lifecycle();
    // A drive on its SYNCs (CiA 402), enabled at start-up, is cycled
    // meanwhile with its target where it stands: without SYNCs it would
    // take the master for gone.
    let hold = (!platform.reports_on_sample_clock())
        .then(|| platform.poll().ok().and_then(|s| s.feedback))
        .flatten()
        .map(|f| PlatformCommand {
            pose: PlatformPose::from_setpoint(f.position),
            tunnel_speed: 0.0,
            horizon_theta: 0.0,
        });
    let mut hold_failed = false;
    let mut batch = Vec::with_capacity(4096);
    let result = stream_until(balance, STREAM_SILENCE_S, &mut batch, &mut |batch| {
        for received in batch {
            if let Some(hold) = &hold
                && !hold_failed
                && let Err(e) = platform.command(received.sample.sequence, hold)
            {
                hold_failed = true;
                report.fail(FailureKind::Platform, "platform", "link", e.to_string());
            }
            let wide = extend_sequence_32(sequence, received.sample.sequence);
            sequence = Some(wide);
            let start = *first.get_or_insert(wide);
            if !stream_failed
                && let Err(verdict) = gaps.admit(wide, &received.sample, &mut |_, _, _| {})
            {
                stream_failed = true;
                let message = match verdict {
                    StreamVerdict::GapTooLong { after, missing } => format!(
                        "the balance lost {missing} samples in a row after sequence {after}, more than the config's stream.max_gap_s fills"
                    ),
                    StreamVerdict::TooFewGood { until, good, due } => format!(
                        "only {good} of {due} balance samples came good before sequence {until} (stream.min_good_fraction)"
                    ),
                };
                report.fail(
                    FailureKind::Stream,
                    "balance",
                    "BalanceSample.sequence",
                    message,
                );
            }
            let status = received.sample.status;
            if !sensor_failed && (status.any_saturated() || status.adc_fault()) {
                sensor_failed = true;
                let what = if status.adc_fault() {
                    "its converter's fault flag".to_string()
                } else {
                    let channels: Vec<&str> = (0..6)
                        .filter(|&c| status.saturated(c))
                        .map(|c| CHANNELS[c].0)
                        .collect();
                    format!("saturation on {}", channels.join(", "))
                };
                report.fail(
                    FailureKind::Sensor,
                    "balance",
                    "BalanceSample.status",
                    format!("at rest, sample {wide} reports {what}"),
                );
            }
            let w = host.calibration.raw_wrench(&received.sample.counts);
            readings.push(std::array::from_fn(|i| w[i]));
            arrivals.push((wide, received.host_receive_ns));
            if wide >= start + wanted {
                return true;
            }
        }
        if lifecycle
            && let Some(tick) = sequence
            && let Ok(status) = platform.poll()
        {
            let counter = status.heartbeat.map(|h| h.counter);
            heartbeat.observe(
                counter,
                (tick, rate),
                "the balance streamed at rest",
                report,
            );
        }
        false
    });
    if let Err(silence) = result {
        report.fail(FailureKind::Stream, "balance", "BalanceSample", silence);
    }
    let stats = *balance.stats();
    let full_scale = &host.balance_full_scale;
    let channels = (0..6)
        .map(|c| {
            let values = readings.iter().map(|r| r[c]);
            let n = readings.len() as f64;
            let mean = values.clone().sum::<f64>() / n;
            let std = (values.clone().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let max_abs = values.map(f64::abs).fold(0.0, f64::max);
            let scale = if c < 3 {
                full_scale.force
            } else {
                full_scale.moment
            };
            ChannelAtRest {
                name: CHANNELS[c].0,
                unit: CHANNELS[c].1,
                mean,
                std,
                max_abs,
                full_scale: scale,
                margin: 1.0 - max_abs / scale,
                config_bias: host.calibration.bias[c],
            }
        })
        .collect::<Vec<_>>();
    if !readings.is_empty() {
        for ch in &channels {
            if ch.margin < MIN_REST_MARGIN || ch.margin.is_nan() {
                let key = if ch.unit == "N" {
                    "force_N"
                } else {
                    "moment_N_m"
                };
                report.fail(
                    FailureKind::Sensor,
                    "balance",
                    &format!("balance.full_scale.{key}"),
                    format!(
                        "{} reads up to {:.4e} {} at rest, {:.0} % of its full scale {:.4e}: less than {:.0} % of the range is left for the flight",
                        ch.name,
                        ch.max_abs,
                        ch.unit,
                        100.0 * (1.0 - ch.margin),
                        ch.full_scale,
                        100.0 * MIN_REST_MARGIN
                    ),
                );
            }
        }
    }
    let measured_rate_hz = lower_envelope_rate(&arrivals, rate);
    match measured_rate_hz {
        Some(measured) if (measured / f64::from(rate) - 1.0).abs() > RATE_TOLERANCE => report.fail(
            FailureKind::Stream,
            "balance",
            "BalanceIdentity.sample_rate_hz",
            format!(
                "the balance streams at {measured:.1} Hz by its samples' arrivals; its identity says {rate} Hz"
            ),
        ),
        None if !readings.is_empty() => report.fail(
            FailureKind::Stream,
            "balance",
            "BalanceSample",
            format!("{} samples at rest are too few to measure the rate", readings.len()),
        ),
        _ => {}
    }
    BalanceCheck {
        device,
        config_rate_hz,
        identity_rate_hz: identity.map(|b| b.sample_rate_hz),
        serial_number: identity.map(|b| b.serial_number),
        firmware_version: identity.map(|b| b.firmware_version),
        measured_rate_hz,
        samples: readings.len() as u64,
        missing: stats.missing_samples - stats_before.missing_samples,
        rejected: (stats.crc_failures + stats.framing_errors)
            - (stats_before.crc_failures + stats_before.framing_errors),
        channels,
    }
}

/// Starts the stream, hands each batch to `take` until it says done,
/// then stops the stream. `Err` says the stream fell silent.
fn stream_until(
    balance: &mut dyn BalanceSource,
    silence_s: f64,
    batch: &mut Vec<ReceivedSample>,
    take: &mut dyn FnMut(&[ReceivedSample]) -> bool,
) -> Result<(), String> {
    let start = Message::BalanceCommand(BalanceCommand::StartStream);
    let stop = Message::BalanceCommand(BalanceCommand::StopStream);
    let send = |balance: &mut dyn BalanceSource, m: &Message| {
        balance
            .send(m)
            .map_err(|e| format!("cannot command the balance: {e}"))
    };
    send(balance, &start)?;
    let silence = Duration::from_secs_f64(silence_s);
    let mut heard = std::time::Instant::now();
    let mut asked = heard;
    let mut any = false;
    let outcome = loop {
        batch.clear();
        if let Err(e) = balance.poll(Duration::from_millis(10), &mut |s, _| batch.push(s)) {
            break Err(format!("the balance's link failed: {e}"));
        }
        if batch.is_empty() {
            if heard.elapsed() > silence {
                break Err(format!(
                    "the balance sent no sample for {silence_s} s{}",
                    if any { "" } else { " after StartStream" }
                ));
            }
            // A device may not have been listening yet.
            if !any && asked.elapsed() > Duration::from_millis(100) {
                send(balance, &start)?;
                asked = std::time::Instant::now();
            }
            continue;
        }
        any = true;
        heard = std::time::Instant::now();
        if take(batch) {
            break Ok(());
        }
    };
    let _ = balance.send(&stop);
    outcome
}

/// The rate samples were made at, from their arrivals: the earliest
/// arrival (least delayed) in the first and in the last quarter of the
/// window bound the link's delay from below, so a stall or a burst in
/// between moves neither. `None` for fewer than 100 samples.
fn lower_envelope_rate(arrivals: &[(u64, u64)], nominal_hz: u32) -> Option<f64> {
    if arrivals.len() < 100 {
        return None;
    }
    let period = 1e9 / f64::from(nominal_hz.max(1));
    let offset = |&(s, t): &(u64, u64)| t as f64 - s as f64 * period;
    let earliest = |part: &[(u64, u64)]| {
        part.iter()
            .copied()
            .min_by(|a, b| offset(a).total_cmp(&offset(b)))
    };
    let quarter = arrivals.len() / 4;
    let a = earliest(&arrivals[..quarter])?;
    let b = earliest(&arrivals[arrivals.len() - quarter..])?;
    let samples = b.0.checked_sub(a.0).filter(|&d| d > 0)? as f64;
    let true_period = period + (offset(&b) - offset(&a)) / samples;
    Some(1e9 / true_period)
}

/// Enables the platform (observed), moves it `plan.move_rad` out in pitch
/// and back on the trim move's quintic within its limits, on the balance's
/// sample clock, with every feedback frame held against the host's stage
/// model. Failures go into `report`; the caller leaves the platform safe.
fn move_and_back(
    balance: &mut dyn BalanceSource,
    platform: &mut dyn Platform,
    (seen, rate, host): (&Identified, u32, &HostRig),
    plan: CheckPlan,
    heartbeat: &mut HeartbeatWatch,
    report: &mut CheckReport,
) -> Result<Option<MoveCheck>, LifecycleError> {
    let now = monotonic_ns;
    if seen.found != DriveState::Enabled {
        command_and_observe(platform, Lifecycle::Enable, DriveState::Enabled, &now)?;
    }
    let from = platform
        .poll()?
        .feedback
        .map_or(seen.start_pose, |f| PlatformPose::from_setpoint(f.position));
    let to = PlatformPose {
        pitch: from.pitch + plan.move_rad,
        ..from
    };
    let out = TrimMove::within_limits(from, to, host);
    let back = TrimMove::within_limits(to, from, host);
    let latency = host.setpoint_latency_samples;
    // Until the last setpoint has taken effect and its feedback come.
    let settle = f64::from(latency + 20) / f64::from(rate) + 0.05;
    let total = out.duration_s + back.duration_s + settle;
    // The tunnel stays off: nothing but the pitch stage moves.
    let command_at = |pose| PlatformCommand {
        pose,
        tunnel_speed: 0.0,
        horizon_theta: 0.0,
    };
    let dt = 1.0 / f64::from(rate);
    let mut stage = StageEstimate::new(&host.stages, host.pitch_stage.as_ref(), dt, from, 0.0);
    let mut latch = SetpointLatch::for_platform(latency, rate, stage_setpoint(&command_at(from)));
    let mut against = ModelAgainstFeedback::default();
    let mut clock = SampleClock::new(rate);
    let mut moved = MoveCheck {
        move_rad: plan.move_rad,
        duration_s: out.duration_s,
        held_against: "the host's stage model",
        compared: 0,
        worst_rad: 0.0,
        tolerance_rad: DEFAULT_FEEDBACK_TOLERANCE_RAD,
        peak_pitch_rad: from.pitch,
        end_pitch_rad: from.pitch,
        setpoints_sent: 0,
        setpoints_withheld: 0,
    };
    let (mut sequence, mut first, mut modelled) = (None::<u64>, None::<u64>, None::<u64>);
    let mut last_feedback = None;
    let mut link_error = None;
    let mut batch = Vec::with_capacity(4096);
    heartbeat.resume();
    let streamed = stream_until(balance, STREAM_SILENCE_S, &mut batch, &mut |batch| {
        let mut t = 0.0;
        for received in batch {
            let wide = extend_sequence_32(sequence, received.sample.sequence);
            sequence = Some(wide);
            clock.observe(wide, received.host_receive_ns);
            let start = *first.get_or_insert(wide);
            // The model steps every tick, those lost on the link included.
            for s in modelled.map_or(wide, |m| m + 1)..=wide {
                let in_force = *latch.in_force_at(s);
                let (kinematics, _) = stage.apply(in_force.position, in_force.tunnel_m_per_s);
                against.modelled(s, kinematics.pitch);
            }
            modelled = Some(wide);
            t = wide.saturating_sub(start) as f64 * dt;
            let pose = if t <= out.duration_s {
                out.at(t)
            } else {
                back.at(t - out.duration_s)
            };
            let command = command_at(pose);
            let due = wide + u64::from(latency);
            let in_time = clock
                .tick_at(now() + SETPOINT_TRANSIT_NS)
                .is_none_or(|tick| (due as f64) > tick);
            if !in_time {
                moved.setpoints_withheld += 1;
                continue;
            }
            if let Err(e) = platform.command(received.sample.sequence, &command) {
                link_error = Some(e);
                return true;
            }
            latch.sent(wide, stage_setpoint(&command));
            moved.setpoints_sent += 1;
        }
        let status = match platform.poll() {
            Ok(status) => *status,
            Err(e) => {
                link_error = Some(e);
                return true;
            }
        };
        if let Some(f) = status.feedback
            && last_feedback != Some(f.sequence)
        {
            last_feedback = Some(f.sequence);
            let pitch = f64::from(f.position[0]);
            moved.end_pitch_rad = pitch;
            if (pitch - from.pitch).abs() > (moved.peak_pitch_rad - from.pitch).abs() {
                moved.peak_pitch_rad = pitch;
            }
            against.reported(extend_sequence_32(sequence, f.sequence), pitch);
        }
        let compared = against.report();
        moved.compared = compared.compared;
        moved.worst_rad = compared.worst.0;
        if let Some(c) = against.latest()
            && let off = (c.reported - c.modelled).abs()
            && (off > DEFAULT_FEEDBACK_TOLERANCE_RAD || off.is_nan())
        {
            report.fail(
                FailureKind::Platform,
                "platform",
                "PlatformFeedback.position[0]",
                format!(
                    "the platform reports pitch {:.5} rad at sample {}, where the host's stage model has {:.5} rad: {:.5} rad apart, beyond the bound of {DEFAULT_FEEDBACK_TOLERANCE_RAD} rad",
                    c.reported,
                    c.sequence,
                    c.modelled,
                    off
                ),
            );
            return true;
        }
        let tick = sequence.unwrap_or(0);
        let counter = status.heartbeat.map(|h| h.counter);
        if heartbeat.observe(counter, (tick, rate), "it moved", report) {
            return true;
        }
        if let Some(h) = status.heartbeat
            && h.state != DriveState::Enabled
        {
            report.fail(
                FailureKind::Platform,
                "platform",
                "PlatformHeartbeat.state",
                format!(
                    "the platform reports {:?} (code {:#06x}) while it moved, not Enabled",
                    h.state, h.fault_code
                ),
            );
            return true;
        }
        t > total
    });
    if let Some(e) = link_error {
        return Err(e.into());
    }
    if let Err(silence) = streamed {
        report.fail(FailureKind::Stream, "balance", "BalanceSample", silence);
    } else if moved.compared == 0 {
        report.fail(
            FailureKind::Platform,
            "platform",
            "PlatformFeedback",
            "the platform sent no feedback while it moved".into(),
        );
    }
    Ok(Some(moved))
}

/// The move for a drive whose feedback counts its SYNCs, not the
/// balance's samples (a CiA 402 drive, enabled at start-up): the same
/// quintic out and back on the balance's clock, each sample's target sent
/// to the drive's next SYNC, with the following error the drive reports
/// (TPDO2, 0x60F4) held to the feedback bound, and the position it
/// reports required to reach the move's end and to come back. Failures
/// go into `report`; the caller leaves the drive disabled.
fn synced_move_and_back(
    balance: &mut dyn BalanceSource,
    platform: &mut dyn Platform,
    (device, rate, host): (String, u32, &HostRig),
    plan: CheckPlan,
    report: &mut CheckReport,
) -> Option<PlatformCheck> {
    let tolerance = DEFAULT_FEEDBACK_TOLERANCE_RAD;
    let first = match platform.poll() {
        Ok(status) => *status,
        Err(e) => {
            report.fail(FailureKind::Platform, "platform", "link", e.to_string());
            return None;
        }
    };
    let (Some(feedback), Some(heartbeat)) = (first.feedback, first.heartbeat) else {
        report.fail(
            FailureKind::Platform,
            "platform",
            "TPDO1",
            "the drive reported neither its statusword nor its position".into(),
        );
        return None;
    };
    let from = PlatformPose::from_setpoint(feedback.position);
    let mut check = PlatformCheck {
        device,
        serial_number: None,
        firmware_version: None,
        latch_ticks: None,
        sample_rate_hz: None,
        found_state: format!("{:?}", heartbeat.state),
        pose: [from.pitch, from.surge, from.heave],
        heartbeat_hz: None,
        longest_heartbeat_gap_s: None,
        moved: None,
    };
    if heartbeat.state != DriveState::Enabled {
        report.fail(
            FailureKind::Platform,
            "platform",
            "statusword (0x6041)",
            format!(
                "the drive is {:?} after its start-up, not operation enabled{}",
                heartbeat.state,
                platform
                    .fault_text()
                    .map_or_else(String::new, |t| format!(": {t}"))
            ),
        );
        return Some(check);
    }
    let to = PlatformPose {
        pitch: from.pitch + plan.move_rad,
        ..from
    };
    let out = TrimMove::within_limits(from, to, host);
    let back = TrimMove::within_limits(to, from, host);
    let settle = 0.1;
    let total = out.duration_s + back.duration_s + settle;
    let mut moved = MoveCheck {
        move_rad: plan.move_rad,
        duration_s: out.duration_s,
        held_against: "the drive's following error (0x60F4)",
        compared: 0,
        worst_rad: 0.0,
        tolerance_rad: tolerance,
        peak_pitch_rad: from.pitch,
        end_pitch_rad: from.pitch,
        setpoints_sent: 0,
        setpoints_withheld: 0,
    };
    let dt = 1.0 / f64::from(rate);
    let (mut sequence, mut start) = (None::<u64>, None::<u64>);
    let mut last_feedback = Some(feedback.sequence);
    let mut problem = None;
    let mut batch = Vec::with_capacity(4096);
    let streamed = stream_until(balance, STREAM_SILENCE_S, &mut batch, &mut |batch| {
        let mut t = 0.0;
        for received in batch {
            let wide = extend_sequence_32(sequence, received.sample.sequence);
            sequence = Some(wide);
            t = wide.saturating_sub(*start.get_or_insert(wide)) as f64 * dt;
            let pose = if t <= out.duration_s {
                out.at(t)
            } else {
                back.at(t - out.duration_s)
            };
            let command = PlatformCommand {
                pose,
                tunnel_speed: 0.0,
                horizon_theta: 0.0,
            };
            if let Err(e) = platform.command(received.sample.sequence, &command) {
                problem = Some(("link", e.to_string()));
                return true;
            }
            moved.setpoints_sent += 1;
        }
        let status = match platform.poll() {
            Ok(status) => *status,
            Err(e) => {
                problem = Some(("link", e.to_string()));
                return true;
            }
        };
        if let Some(h) = status.heartbeat
            && h.state != DriveState::Enabled
        {
            problem = Some((
                "statusword (0x6041)",
                format!(
                    "the drive left operation enabled while it moved: {:?}{}",
                    h.state,
                    platform
                        .fault_text()
                        .map_or_else(String::new, |t| format!(": {t}"))
                ),
            ));
            return true;
        }
        if let Some(f) = status.feedback
            && last_feedback != Some(f.sequence)
        {
            last_feedback = Some(f.sequence);
            moved.compared += 1;
            let pitch = f64::from(f.position[0]);
            moved.end_pitch_rad = pitch;
            if (pitch - from.pitch).abs() > (moved.peak_pitch_rad - from.pitch).abs() {
                moved.peak_pitch_rad = pitch;
            }
            let following = f64::from(f.following_error[0]).abs();
            moved.worst_rad = moved.worst_rad.max(following);
            if following > tolerance || following.is_nan() {
                problem = Some((
                    "following error (0x60F4)",
                    format!(
                        "the drive reports a following error of {following:.5} rad at SYNC {}, beyond the bound of {tolerance} rad",
                        f.sequence
                    ),
                ));
                return true;
            }
        }
        t > total
    });
    if let Some((field, message)) = problem {
        report.fail(FailureKind::Platform, "platform", field, message);
    } else if let Err(silence) = streamed {
        report.fail(FailureKind::Stream, "balance", "BalanceSample", silence);
    } else if moved.compared == 0 {
        report.fail(
            FailureKind::Platform,
            "platform",
            "TPDO1",
            "the drive sent no position while it moved".into(),
        );
    } else if (moved.peak_pitch_rad - to.pitch).abs() > tolerance {
        report.fail(
            FailureKind::Platform,
            "platform",
            "position actual (0x6064)",
            format!(
                "the drive reached pitch {:.5} rad at most, where the move went to {:.5} rad",
                moved.peak_pitch_rad, to.pitch
            ),
        );
    } else if (moved.end_pitch_rad - from.pitch).abs() > tolerance {
        report.fail(
            FailureKind::Platform,
            "platform",
            "position actual (0x6064)",
            format!(
                "the drive ended at pitch {:.5} rad, not back at {:.5} rad",
                moved.end_pitch_rad, from.pitch
            ),
        );
    }
    check.moved = Some(moved);
    Some(check)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Arrivals of a 10 kHz device 20 ppm fast, each delayed by a floor
    /// plus a pseudo-random jitter, with a 50 ms stall and its burst in
    /// the middle: the estimate is the device's true rate, to the floor's
    /// spread over the window.
    #[test]
    fn the_rate_from_the_earliest_arrivals_ignores_jitter_and_stalls() {
        let true_period = 1e9 / (10_000.0 * (1.0 + 20e-6));
        let mut state = 1u64;
        let arrivals: Vec<(u64, u64)> = (0..10_000u64)
            .map(|s| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                let jitter = (state >> 33) as f64 / (1u64 << 31) as f64 * 200_000.0;
                let made = s as f64 * true_period;
                let stalled = if (4000..4500).contains(&s) {
                    4500.0 * true_period - made
                } else {
                    0.0
                };
                (s, (1e9 + made + 50_000.0 + jitter + stalled) as u64)
            })
            .collect();
        let rate = lower_envelope_rate(&arrivals, 10_000).unwrap();
        assert!((rate - 10_000.2).abs() < 0.05, "{rate}");
        let naive = 9999.0 * 1e9 / (arrivals[9999].1 - arrivals[0].1) as f64;
        assert!(
            (naive - rate).abs() > 0.05,
            "the jitter should move the naive estimate: {naive}"
        );
        assert_eq!(lower_envelope_rate(&arrivals[..99], 10_000), None);
    }

    #[test]
    fn a_heartbeat_that_stops_is_reported_once_its_gap_passes_the_window() {
        let mut watch = HeartbeatWatch::default();
        let mut report = CheckReport::default();
        let mut lost_at = Vec::new();
        for tick in 0..10_000u64 {
            // One every 100 ticks until tick 3000, then none.
            let counter = (tick < 3000).then_some((tick / 100) as u32);
            if watch.observe(counter, (tick, 10_000), "testing", &mut report) {
                lost_at.push(tick);
            }
        }
        // The window is 0.25 s: 2500 ticks after the last beat, at 2900.
        assert_eq!(lost_at, vec![2900 + 2500 + 1]);
        assert_eq!(report.failures.len(), 1);
        assert_eq!(report.failures[0].field, "PlatformHeartbeat");
        assert_eq!(watch.rate_hz(10_000), Some(100.0));
    }
}
