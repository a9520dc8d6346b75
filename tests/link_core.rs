//! The loop over a link (`tether_rig::run::LinkCore`) driven in process
//! with a fake clock and a fake platform: the balance's samples come from
//! the simulated sensor, delivered as a device on its own clock would
//! deliver them, and every decision is read off the core's typed report,
//! the platform's record of what it was sent, and the log. No sleeps, no
//! wall-clock bounds: the clock only moves when the test moves it.

use crate::common;

use std::cell::Cell;
use std::time::Duration;

use firmware_proto::{BalanceSample, DriveState, PlatformHeartbeat};
use tether_rig::balance::ReceivedSample;
use tether_rig::control::{
    Experiment, ExperimentInputs, ExperimentPlan, FirstTrial, PlatformCommand, RunSetup,
    build_experiment,
};
use tether_rig::log::{LogHeader, LogOptions, LogSink, LogWriter};
use tether_rig::platform::{Delivery, Platform, PlatformError, PlatformStatus};
use tether_rig::run::{LinkCore, LinkKind, LinkStop};
use tether_rig::simulated_rig::SimulatedRig;

const RATE: u32 = 10_000;
const LATCH: u32 = 20;
const PERIOD_NS: u64 = 100_000;
/// Where the device's tick 0 lies on the fake host clock.
const ORIGIN_NS: u64 = 1_000_000_000;

/// A platform that takes every command and remembers it, and reports a
/// heartbeat the test advances.
#[derive(Default)]
struct RecordingPlatform {
    sent: Vec<(u32, PlatformCommand)>,
    controls: Vec<firmware_proto::PlatformCommand>,
    status: PlatformStatus,
}

impl RecordingPlatform {
    fn beat(&mut self, state: DriveState) {
        let counter = self.status.heartbeat.map_or(0, |h| h.counter + 1);
        self.status.heartbeat = Some(PlatformHeartbeat {
            counter,
            state,
            fault_code: if state == DriveState::Fault {
                0x2310
            } else {
                0
            },
        });
    }

    fn sent_for(&self, sequence: u32) -> bool {
        self.sent.iter().any(|(s, _)| *s == sequence)
    }
}

impl Platform for RecordingPlatform {
    fn command(
        &mut self,
        sequence: u32,
        command: &PlatformCommand,
    ) -> Result<Delivery, PlatformError> {
        self.sent.push((sequence, *command));
        Ok(Delivery::Latched)
    }

    fn poll(&mut self) -> Result<&PlatformStatus, PlatformError> {
        Ok(&self.status)
    }

    fn control(&mut self, command: firmware_proto::PlatformCommand) -> Result<(), PlatformError> {
        self.controls.push(command);
        Ok(())
    }
}

/// A closed loop on the ideal simulated rig, its first trial at the first
/// sample, with its log in a directory removed when the test ends.
struct Bench {
    _dir: common::TempDir,
    experiment: Experiment,
    setup: RunSetup,
    sink: Option<LogSink>,
    writer: Option<LogWriter>,
    rig: SimulatedRig,
    /// The fake host clock, ns.
    now: Cell<u64>,
}

impl Bench {
    fn closed_loop() -> Self {
        Self::closed_loop_for(3.0)
    }

    /// The same, ending after `seconds` on the sample clock.
    fn closed_loop_for(seconds: f64) -> Self {
        let config_text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sim-ideal.toml"
        ))
        .expect("rig-config/sim-ideal.toml");
        let inputs = ExperimentInputs {
            plan: ExperimentPlan {
                duration_s: Some(seconds),
                first_trial: Some(FirstTrial::AtFirstSample),
                ..ExperimentPlan::closed_loop(3, 2.0, 0.2)
            },
            config_text,
            config_name: "rig-config/sim-ideal.toml".into(),
            model_text: None,
            flight_model_text: None,
            protocol_text: None,
            playback_text: None,
        };
        let (experiment, mut setup) = build_experiment(&inputs).expect("the plan builds");
        assert_eq!(setup.sample_rate_hz, RATE);
        // A latch as a real rig's serial platform has it (rig-serial.toml):
        // the in-process rig's single tick leaves a link no time.
        setup.host.setpoint_latency_samples = LATCH;
        let rig = match &setup.hardware {
            tether_rig::rig::Hardware::Simulated(config) => {
                SimulatedRig::new(&setup.model, (**config).clone())
            }
            tether_rig::rig::Hardware::Devices(_) => panic!("sim-ideal.toml is simulated"),
        };
        let dir = common::TempDir::new("link-core");
        let header = LogHeader {
            sample_rate_hz: RATE,
            ..LogHeader::default()
        };
        let (writer, sink) = LogWriter::start(
            &dir.path().join("link.mcap"),
            header,
            LogOptions::default(),
            None,
        )
        .expect("the log opens");
        Self {
            _dir: dir,
            experiment,
            setup,
            sink: Some(sink),
            writer: Some(writer),
            rig,
            now: Cell::new(ORIGIN_NS),
        }
    }

    fn core(&mut self, kind: LinkKind) -> LinkCore {
        let now = self.now.get();
        LinkCore::start(
            &mut self.experiment,
            &self.setup,
            kind,
            None,
            self.sink.as_mut().unwrap(),
            now,
        )
    }

    /// The next sample of the simulated sensor, at the trim pose.
    fn next_sample(&mut self) -> BalanceSample {
        let pose = self.setup.initial_pose;
        self.rig.step(pose, self.setup.tunnel_speed).0
    }

    /// Samples `from..to` of the device, each received `delay_ns` after
    /// its tick.
    fn samples(&mut self, range: std::ops::Range<u64>, delay_ns: u64) -> Vec<ReceivedSample> {
        range
            .map(|sequence| {
                let mut sample = self.next_sample();
                sample.sequence = sequence as u32;
                ReceivedSample {
                    sample,
                    host_receive_ns: ORIGIN_NS + sequence * PERIOD_NS + delay_ns,
                }
            })
            .collect()
    }

    /// Delivers `batch` to `core` at host time `at_ns`.
    fn deliver(
        &mut self,
        core: &mut LinkCore,
        platform: &mut RecordingPlatform,
        batch: &[ReceivedSample],
        at_ns: u64,
    ) -> tether_rig::run::BatchStep {
        self.now.set(at_ns);
        let now = &self.now;
        core.on_batch(
            &mut self.experiment,
            batch,
            platform,
            self.sink.as_mut().unwrap(),
            &|| now.get(),
        )
        .expect("the fake platform takes every command")
    }

    fn finish(mut self) -> tether_rig::log::WriterReport {
        let sink = self.sink.take().unwrap();
        self.writer.take().unwrap().finish(sink)
    }
}

fn free_running() -> LinkKind {
    LinkKind {
        lockstep: false,
        stream_watchdog: Duration::from_millis(500),
        drops_late: true,
        on_sample_clock: true,
        lifecycle: false,
        feedback_tolerance_rad: tether_rig::run::link::DEFAULT_FEEDBACK_TOLERANCE_RAD,
    }
}

/// Samples that each reach the host 50 µs after their tick, one a batch,
/// are in time: every command goes out, none is withheld, and the closed
/// loop is released exactly when the link has kept up for 0.2 s.
#[test]
fn a_link_that_keeps_up_sends_every_command_and_releases_the_held_loop_after_0_2_s() {
    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    assert!(
        core.held_for_link(),
        "a free-running closed loop starts held"
    );
    let mut released = None;
    for sequence in 0..3000u64 {
        let batch = bench.samples(sequence..sequence + 1, 50_000);
        let at = batch[0].host_receive_ns;
        let step = bench.deliver(&mut core, &mut platform, &batch, at);
        assert_eq!(step.stop, None, "at sample {sequence}");
        if let Some(sample) = step.released_at {
            released.get_or_insert(sample);
        }
    }
    // The streak counts samples in time; the 2000th is sample 1999, and
    // the release is taken after its batch, at the loop's sample 2000.
    assert_eq!(released, Some(2000));
    let report = core.report();
    assert_eq!(report.samples, 3000);
    assert_eq!(report.withheld, 0);
    assert_eq!(platform.sent.len(), 3000);
    assert!((0..3000).all(|s| platform.sent_for(s)));
    let log = bench.finish();
    assert_eq!(log.error, None);
}

/// A backlog: 40 samples delivered at once, 1 ms after the last was
/// made. With a latch of L samples, those whose tick q + L has passed by
/// the time their setpoint would arrive are withheld; the rest go out.
/// The split is checked against the device clock's arithmetic.
#[test]
fn setpoints_that_would_miss_their_tick_are_withheld_and_the_rest_sent() {
    let mut bench = Bench::closed_loop();
    let latency = u64::from(bench.setup.host.setpoint_latency_samples);
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    // The device clock learns the link from 100 samples in time.
    for sequence in 0..100u64 {
        let batch = bench.samples(sequence..sequence + 1, 20_000);
        let at = batch[0].host_receive_ns;
        bench.deliver(&mut core, &mut platform, &batch, at);
    }
    let before = platform.sent.len();
    let backlog = bench.samples(100..140, 0);
    // The whole backlog reaches the host 1 ms after tick 139.
    let at = ORIGIN_NS + 139 * PERIOD_NS + 1_000_000;
    let step = bench.deliver(&mut core, &mut platform, &backlog, at);
    assert_eq!(step.stop, None);
    // A setpoint for sample q is due at tick q + L; it arrives at `at`
    // plus the transit allowance, at tick (arrival - origin) / period; the
    // earliest arrival places the origin, and the backlog's samples, made
    // as they were received, put it at tick 0's own time.
    let arrival_tick =
        (at + tether_rig::run::link::SETPOINT_TRANSIT_NS - ORIGIN_NS) as f64 / PERIOD_NS as f64;
    let expected_sent: Vec<u32> = (100..140u64)
        .filter(|q| (q + latency) as f64 > arrival_tick)
        .map(|q| q as u32)
        .collect();
    let sent: Vec<u32> = platform.sent[before..].iter().map(|(s, _)| *s).collect();
    assert!(!expected_sent.is_empty() && expected_sent.len() < 40);
    assert_eq!(sent, expected_sent);
    assert_eq!(core.report().withheld, 40 - expected_sent.len() as u64);
    bench.finish();
}

/// Three samples lost on the link are filled under the gap policy: the
/// loop's clock counts them, their commands are never sent, and the
/// stream goes on.
#[test]
fn lost_samples_are_filled_on_the_sample_clock_and_their_commands_never_sent() {
    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    for sequence in (0..1000u64).filter(|s| !(500..503).contains(s)) {
        let batch = bench.samples(sequence..sequence + 1, 20_000);
        let at = batch[0].host_receive_ns;
        let step = bench.deliver(&mut core, &mut platform, &batch, at);
        assert_eq!(step.stop, None);
    }
    assert_eq!(core.samples(), 1000, "the three lost samples are filled");
    assert_eq!(platform.sent.len(), 997);
    assert!(!(500..503).any(|s| platform.sent_for(s)));
    assert!(platform.sent_for(503));
    bench.finish();
}

/// A gap longer than the policy fills stops the run at once, naming it.
#[test]
fn a_gap_longer_than_the_policy_fills_stops_the_run() {
    let mut bench = Bench::closed_loop();
    let max_gap = (bench.setup.stream.max_gap_s * f64::from(RATE)) as u64;
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    let first = bench.samples(0..100, 20_000);
    bench.deliver(&mut core, &mut platform, &first, first[99].host_receive_ns);
    let resumed = 100 + max_gap + 1;
    let late = bench.samples(resumed..resumed + 1, 20_000);
    let step = bench.deliver(&mut core, &mut platform, &late, late[0].host_receive_ns);
    assert_eq!(
        step.stop,
        Some(LinkStop::StreamGap {
            after: 99,
            missing: max_gap + 1
        })
    );
    bench.finish();
}

/// Silence on the stream: nothing at 499 ms, a stall at 501 ms, decided
/// at the sample the loop had reached.
#[test]
fn silence_past_the_watchdog_stops_the_run_at_the_sample_reached() {
    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    let batch = bench.samples(0..10, 20_000);
    let last = batch[9].host_receive_ns;
    bench.deliver(&mut core, &mut platform, &batch, last);
    let sink = bench.sink.as_mut().unwrap();
    assert_eq!(
        core.on_silence(&mut bench.experiment, sink, last + 499_000_000, 0),
        None
    );
    assert_eq!(
        core.on_silence(&mut bench.experiment, sink, last + 501_000_000, 0),
        Some(LinkStop::StreamStall {
            samples: 10,
            silent: Duration::from_millis(500)
        })
    );
    bench.finish();
}

/// A storm in which no frame survives: silence while the decoder keeps
/// rejecting frames stops the run once the gap policy's window (0.1 s)
/// has passed with no good sample, at the poll that sees it, not when
/// the storm ends. The same silence with nothing rejected is a stall,
/// left to the watchdog.
#[test]
fn a_storm_with_no_good_frame_stops_the_run_within_the_good_fraction_window() {
    let mut bench = Bench::closed_loop();
    let window_ns = (bench.setup.stream.good_fraction_window_s * 1e9) as u64;
    assert_eq!(window_ns, 100_000_000, "rig-config/sim-ideal.toml's window");
    let due = (bench.setup.stream.good_fraction_window_s * f64::from(RATE)) as u64;
    let mut platform = RecordingPlatform::default();
    let mut stalled = bench.core(free_running());
    let mut stormed = bench.core(free_running());
    let batch = bench.samples(0..10, 20_000);
    let last = batch[9].host_receive_ns;
    bench.deliver(&mut stalled, &mut platform, &batch, last);
    bench.deliver(&mut stormed, &mut platform, &batch, last);
    let sink = bench.sink.as_mut().unwrap();
    // Polls every 10 ms: 3 frames rejected in each while storming.
    let mut storm_stop = None;
    for poll in 1..=20u64 {
        let at = last + poll * 10_000_000;
        assert_eq!(
            stalled.on_silence(&mut bench.experiment, sink, at, 7),
            None,
            "nothing rejected, {poll} polls in"
        );
        if storm_stop.is_none() {
            storm_stop = stormed
                .on_silence(&mut bench.experiment, sink, at, 7 + 3 * poll)
                .map(|stop| (poll, stop));
        }
    }
    assert_eq!(
        storm_stop,
        Some((
            10,
            LinkStop::StreamDegraded {
                until: 9 + due,
                good: 0,
                due
            }
        )),
        "decided at the first poll {window_ns} ns into the storm"
    );
    bench.finish();
}

/// The platform watchdog: a heartbeat that stops for more than 0.25 s of
/// samples stops the run; a heartbeat in Fault stops it at once with its
/// code.
#[test]
fn a_stopped_heartbeat_and_a_platform_fault_each_stop_the_run() {
    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    let window = (tether_rig::run::link::HEARTBEAT_WATCHDOG_S * f64::from(RATE)) as u64;
    let mut stopped = None;
    for sequence in 0..5000u64 {
        // The heartbeat beats for the first 1000 samples, then stops.
        if sequence < 1000 && sequence % 100 == 0 {
            platform.beat(DriveState::Enabled);
        }
        let batch = bench.samples(sequence..sequence + 1, 20_000);
        let at = batch[0].host_receive_ns;
        bench.deliver(&mut core, &mut platform, &batch, at);
        let status = platform.status;
        if let Some(stop) = core.on_platform_status(
            &mut bench.experiment,
            &status,
            None,
            bench.sink.as_mut().unwrap(),
        ) {
            stopped = Some(stop);
            break;
        }
    }
    // The last new beat was seen after sample 900's batch, at k = 901.
    assert_eq!(
        stopped,
        Some(LinkStop::HeartbeatLost {
            samples: 901 + window + 1,
            window_samples: window
        })
    );
    bench.finish();

    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(free_running());
    let batch = bench.samples(0..50, 20_000);
    bench.deliver(&mut core, &mut platform, &batch, batch[49].host_receive_ns);
    platform.beat(DriveState::Fault);
    let status = platform.status;
    let stop = core.on_platform_status(
        &mut bench.experiment,
        &status,
        Some("over-temperature".into()),
        bench.sink.as_mut().unwrap(),
    );
    assert_eq!(
        stop,
        Some(LinkStop::PlatformFault {
            samples: 50,
            code: 0x2310,
            text: Some("over-temperature".into())
        })
    );
    bench.finish();
}

/// In lockstep each command goes out as its sample is stepped, and the
/// closed loop is never held.
#[test]
fn in_lockstep_every_command_goes_out_at_once() {
    let mut bench = Bench::closed_loop();
    let mut platform = RecordingPlatform::default();
    let mut core = bench.core(LinkKind {
        lockstep: true,
        ..free_running()
    });
    assert!(!core.held_for_link());
    // Even a batch delivered long after its ticks: lockstep has no
    // deadline but the device's wait.
    let batch = bench.samples(0..20, 0);
    bench.deliver(&mut core, &mut platform, &batch, ORIGIN_NS + 1_000_000_000);
    assert_eq!(
        platform.sent.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        (0..20).collect::<Vec<u32>>()
    );
    assert_eq!(core.report().withheld, 0);
    bench.finish();
}

/// A stage found at pitch 0 is moved to trim slowly before the experiment
/// takes a sample: the setpoints sent follow a smooth profile whose
/// steps and step changes stay within the move's speed and the payload's
/// share of the balance, the experiment's first sample comes after the
/// move's last, and flight begins there.
#[test]
fn a_stage_found_away_from_trim_is_moved_there_slowly_before_the_experiment_starts() {
    let mut bench = Bench::closed_loop();
    let trim = bench.setup.initial_pose;
    assert!(trim.pitch > 0.1, "trim pitch {}", trim.pitch);
    let mut platform = RecordingPlatform::default();
    let start = tether_rig::stages::PlatformPose {
        pitch: 0.0,
        surge: 0.0,
        heave: 0.0,
    };
    let now = bench.now.get();
    let mut core = LinkCore::start(
        &mut bench.experiment,
        &bench.setup,
        LinkKind {
            lockstep: true,
            ..free_running()
        },
        Some(start),
        bench.sink.as_mut().unwrap(),
        now,
    );
    let mut flown_from = None;
    for sequence in 0..40_000u64 {
        let batch = bench.samples(sequence..sequence + 1, 20_000);
        bench.deliver(&mut core, &mut platform, &batch, batch[0].host_receive_ns);
        if core.samples() == 1 && flown_from.is_none() {
            flown_from = Some(sequence);
            break;
        }
    }
    let report = core.report().trim_move.expect("a move was made");
    let flown_from = flown_from.expect("the experiment took its first sample");
    assert_eq!(report.flight_from, Some(flown_from));
    // The move's duration: pitch binds on speed, 1.875 d / 0.2 rad/s.
    let expected_s = 1.875 * trim.pitch / tether_rig::run::trim_move::MOVE_SPEED[0];
    assert!(
        (report.plan.duration_s - expected_s).abs() < 1e-9 || report.plan.duration_s > expected_s
    );
    assert_eq!(report.first, 0);
    let moved: Vec<f64> = platform.sent[..flown_from as usize]
        .iter()
        .map(|(_, c)| c.pose.pitch)
        .collect();
    assert_eq!(moved[0], 0.0);
    assert!((moved.last().unwrap() - trim.pitch).abs() < 1e-12);
    let dt = 1.0 / f64::from(RATE);
    let most_speed = moved
        .windows(2)
        .map(|w| (w[1] - w[0]).abs() / dt)
        .fold(0.0, f64::max);
    assert!(
        most_speed <= tether_rig::run::trim_move::MOVE_SPEED[0] * 1.0001,
        "{most_speed}"
    );
    let most_acceleration = moved
        .windows(3)
        .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs() / (dt * dt))
        .fold(0.0, f64::max);
    let host = &bench.setup.host;
    let balance_bound = tether_rig::run::trim_move::MOVE_BALANCE_SHARE
        * host
            .payload
            .pitch_acceleration_at_full_scale(&host.balance_full_scale);
    assert!(
        most_acceleration <= balance_bound * 1.001,
        "{most_acceleration} > {balance_bound}"
    );
    // The profile is monotonic: no overshoot past trim.
    assert!(moved.windows(2).all(|w| w[1] >= w[0]));
    bench.finish();
}

/// A balance 1 % slow against its configured 10 kHz, its samples read in
/// batches of ten, 50 µs and a jittered 0–0.5 ms after the batch's newest
/// tick, with a 140 ms host stall at 1.5 s: the run stops as BALANCE OFF
/// ITS RATE once the rate is measured over 2 s, at the device's own rate.
/// The same link at the configured rate runs its 5 s to the end.
#[test]
fn a_balance_off_its_rate_stops_the_run_once_measured_and_one_on_it_runs_on() {
    for share in [0.99, 1.0] {
        let mut bench = Bench::closed_loop_for(5.0);
        let mut platform = RecordingPlatform::default();
        let mut core = bench.core(free_running());
        let device_period_ns = PERIOD_NS as f64 / share;
        let mut jitter = 42u64;
        let mut stop = None;
        for first in (0..60_000u64).step_by(10) {
            let newest_tick_ns = ORIGIN_NS as f64 + (first + 9) as f64 * device_period_ns;
            jitter = jitter
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let mut read_ns = newest_tick_ns + 50_000.0 + ((jitter >> 33) % 500_000) as f64;
            if (1.5e9..1.64e9).contains(&(newest_tick_ns - ORIGIN_NS as f64)) {
                read_ns = read_ns.max(ORIGIN_NS as f64 + 1.64e9);
            }
            let mut batch = bench.samples(first..first + 10, 0);
            for r in &mut batch {
                r.host_receive_ns = read_ns as u64;
            }
            let step = bench.deliver(&mut core, &mut platform, &batch, read_ns as u64);
            if step.stop.is_some() {
                stop = step.stop;
                break;
            }
            if core.budget_spent() {
                break;
            }
        }
        let want_hz = f64::from(RATE) * share;
        if share == 1.0 {
            assert!(core.budget_spent(), "{stop:?}");
            assert_eq!(stop, None);
            let measured = core.report().arrival_rate_hz.unwrap();
            assert!((measured / want_hz - 1.0).abs() < 1e-4, "{measured}");
            continue;
        }
        let Some(LinkStop::BalanceOffRate {
            samples,
            measured_hz,
            configured_hz,
            span_s,
        }) = stop
        else {
            panic!("{stop:?}");
        };
        assert_eq!(configured_hz, RATE);
        assert!((measured_hz / want_hz - 1.0).abs() < 1e-4, "{measured_hz}");
        assert!(span_s >= tether_rig::run::link::RATE_CHECK_SPAN_S);
        // Decided in the first batch of the window after 2 s of them
        // (the first window, 0.5 s, left out): 3 s of the device's.
        let decided_s = samples as f64 / want_hz;
        assert!((3.0..3.01).contains(&decided_s), "{decided_s}");
        let log = bench.finish();
        assert_eq!(log.error, None);
    }
}
