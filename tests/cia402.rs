//! The CiA 402 master against the simulated drive in process, over the
//! in-memory bus: the same code as on SocketCAN (tests/cia402_vcan.rs),
//! on a kernel without it.

mod cia402_support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use tether_rig::canopen::bus::{CanBus, MemoryBus, memory_bus_pair};
use tether_rig::canopen::cia301::{AbortCode, Address, CanFrame, NmtState, NodeId};
use tether_rig::canopen::cia402::State;
use tether_rig::clock::{monotonic_ns, sleep_until_ns};
use tether_rig::control::PlatformCommand;
use tether_rig::platform::cia402::{Cia402Config, Cia402Error, Cia402Platform, StopReason};
use tether_rig::platform::{Delivery, Platform};
use tether_rig::simulated_rig::cia402_drive::{
    DriveConfig, DriveCounts, ServeLimits, SimDrive, serve, vendor,
};
use tether_rig::stages::PlatformPose;

use cia402_support::{DISABLE_WALK, closed_loop_pitch, replay_servo};

const COUNTS_PER_RAD: f64 = 100_000.0;

fn node() -> NodeId {
    NodeId::new(5).unwrap()
}

fn spawn_drive(config: DriveConfig) -> (MemoryBus, JoinHandle<DriveCounts>) {
    let (master, mut drive_end) = memory_bus_pair();
    let handle = std::thread::spawn(move || {
        let mut drive = SimDrive::new(config);
        let limits = ServeLimits {
            duration: Some(Duration::from_secs(120)),
            idle_exit: Some(Duration::from_millis(300)),
        };
        serve(&mut drive_end, &mut drive, limits).unwrap()
    });
    (master, handle)
}

fn command(pitch: f64) -> PlatformCommand {
    PlatformCommand {
        pose: PlatformPose {
            pitch,
            surge: 0.0,
            heave: 0.0,
        },
        tunnel_speed: 0.0,
        horizon_theta: 0.0,
    }
}

/// In process the drive is a thread that a loaded machine may starve for
/// longer than a cycle or a heartbeat: these tests wait for its answer to
/// each SYNC and allow 3 s of silence, so they check the logic, not the
/// scheduler. The VM tests (tests/cia402_vcan.rs) keep real timing.
fn config() -> Cia402Config {
    let mut c = Cia402Config::pitch(node(), COUNTS_PER_RAD);
    c.heartbeat_consumer_ms = 3000;
    c.sdo_timeout = Duration::from_secs(3);
    c
}

fn settle<B: CanBus>(platform: &mut Cia402Platform<B>) {
    let until = monotonic_ns() + 3_000_000_000;
    while platform.view().tpdos < platform.syncs_sent() && monotonic_ns() < until {
        std::thread::sleep(Duration::from_micros(50));
        platform.receive().unwrap();
    }
}

/// Runs `targets` at the cycle rate through the Platform trait. Each
/// command is a cycle, whose SYNC applies the target of the one before
/// (what the host's model of the stage takes in), as the encoder rounds it.
fn fly<B: CanBus>(platform: &mut Cia402Platform<B>, targets: &[f64]) {
    let period = (platform.config().cycle_s * 1e9) as u64;
    let t0 = monotonic_ns();
    let mut last: Option<(f64, u64)> = None;
    for (k, t) in targets.iter().enumerate() {
        sleep_until_ns(t0 + period * k as u64);
        platform.poll().unwrap();
        match platform.command(k as u32, &command(*t)).unwrap() {
            Delivery::Synced {
                axis,
                position,
                sync,
                interpolated_over,
            } => {
                assert_eq!(axis, 0, "the pitch axis");
                assert_eq!(interpolated_over, platform.config().commands_per_cycle);
                if let Some((before, last_sync)) = last {
                    assert!(
                        (position - before).abs() <= 0.5 / COUNTS_PER_RAD,
                        "cycle {k}: SYNC applied {position}, the last target was {before}"
                    );
                    assert_eq!(sync, last_sync + 1, "cycle {k}");
                }
                last = Some((*t, sync));
            }
            other => panic!("cycle {k}: one command a cycle, got {other:?}"),
        }
        settle(platform);
    }
    sleep_until_ns(t0 + period * (targets.len() as u64 + 2));
    platform.poll().unwrap();
}

#[test]
fn start_up_csp_and_disable_track_the_servo_model_with_no_missed_sync() {
    let mut drive = DriveConfig::new(node());
    drive.initial_counts = 25_000; // 0.25 rad
    let (servo_hz, damping) = (drive.servo_hz, drive.damping);
    let (bus, handle) = spawn_drive(drive);
    let config = config();
    let mut platform = Cia402Platform::start(bus, "memory", config.clone()).unwrap();
    for note in &platform.notes {
        println!("{note}");
    }
    assert!(
        platform.notes.iter().any(
            |n| n.contains("[SwitchOnDisabled, ReadyToSwitchOn, SwitchedOn, OperationEnabled]")
        )
    );
    assert!(
        platform
            .notes
            .iter()
            .any(|n| n.contains("tether simulated CiA 402 drive"))
    );
    // The drive holds where it stood: enable made no jump.
    assert_eq!(platform.view().position_counts, 25_000);
    platform.record();
    let first_sync = platform.syncs_sent() as usize;
    let pitch = closed_loop_pitch(1000, 2.0);
    let start = platform.position();
    // Ease from where the stage stands onto the trajectory over 0.2 s.
    let targets: Vec<f64> = pitch
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let w = (k as f64 / 200.0).min(1.0);
            start + (p - start) * w * w * (3.0 - 2.0 * w)
        })
        .collect();
    let (lo, hi) = targets
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), t| (a.min(*t), b.max(*t)));
    let vmax = targets
        .windows(2)
        .map(|w| (w[1] - w[0]).abs() * 1e3)
        .fold(0.0, f64::max);
    println!(
        "closed-loop pitch from {lo:.4} to {hi:.4} rad, first {:.4}, max rate {vmax:.2} rad/s",
        pitch[0]
    );
    fly(&mut platform, &targets);
    println!("stop: {:?}", platform.stopped());
    let counts_sent: Vec<i32> = targets
        .iter()
        .map(|t| (t * COUNTS_PER_RAD).round() as i32)
        .collect();
    let history = platform.view().history.clone().unwrap();
    let expected = replay_servo(&counts_sent, 25_000.0, servo_hz, damping, config.cycle_s);
    let from = first_sync - platform.view().history_from as usize;
    let seen = &history[from..from + targets.len()];
    let mut worst_model = 0.0f64;
    let mut worst_tracking = 0.0f64;
    for k in 0..targets.len() {
        worst_model = worst_model.max((f64::from(seen[k]) - expected[k]).abs());
        if k >= 2 {
            let commanded = f64::from(counts_sent[k - 2]);
            worst_tracking = worst_tracking.max((f64::from(seen[k]) - commanded).abs());
        }
    }
    println!(
        "{} cycles: drive within {worst_model:.2} counts of its servo model; \
         tracking error max {:.3e} rad",
        targets.len(),
        worst_tracking / COUNTS_PER_RAD
    );
    assert!(worst_model <= 0.5 + 1e-6, "{worst_model}");
    assert!(platform.stopped().is_none());
    // The drive's own counters, read over SDO.
    let syncs = platform.read_object(vendor::SYNCS, 0).unwrap();
    let missed = platform.read_object(vendor::MISSED_SYNCS, 0).unwrap();
    let stale = platform.read_object(vendor::STALE_SETPOINTS, 0).unwrap();
    assert_eq!(u64::from(syncs), platform.syncs_sent());
    assert_eq!((missed, stale), (0, 0));
    let seen = platform.disable().unwrap();
    assert_eq!(seen, DISABLE_WALK);
    let counts = handle.join().unwrap();
    assert_eq!(u64::from(counts.syncs), platform.syncs_sent());
    assert_eq!(
        (counts.missed_syncs, counts.stale_setpoints, counts.faults),
        (0, 0, 0)
    );
}

#[test]
fn an_injected_fault_stops_within_a_cycle_and_recovers() {
    let mut drive = DriveConfig::new(node());
    let (bus, handle) = spawn_drive(drive.clone());
    drive.faults.clear();
    let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
    // Inject through the vendor object: the fault strikes at the next SYNC.
    platform
        .read_object(vendor::SYNCS, 0)
        .expect("SDO works while enabled");
    let stopped_at = cycle_until_fault(&mut platform, false, |platform| inject(platform, 0x4310));
    assert!(stopped_at.is_some(), "no stop");
    let (stop_sync, reason) = platform.stopped().unwrap().clone();
    let StopReason::Emcy(emcy) = reason else {
        panic!("{reason:?}")
    };
    assert_eq!(emcy.error_code, 0x4310);
    let text = emcy.to_string();
    assert!(text.contains("excess temperature (drive)"), "{text}");
    let fault_sync = u64::from(u32::from_le_bytes(
        emcy.manufacturer[..4].try_into().unwrap(),
    ));
    let latency = stop_sync - fault_sync;
    println!(
        "fault at drive SYNC {fault_sync}, stop latched at master SYNC {stop_sync}: {latency} cycle(s); {text}"
    );
    assert!(latency <= 1, "{latency}");
    // The drive here answers each SYNC before the next: at the latch at
    // most the fault's own SYNC is unanswered (its EMCY comes before its
    // TPDO). The VM test leans on this count to split latency between
    // master and drive.
    assert!(
        platform.unanswered_at_stop() <= 1,
        "{}",
        platform.unanswered_at_stop()
    );
    assert_eq!(
        platform.poll().unwrap().heartbeat.unwrap().fault_code,
        0x4310
    );
    // Fault reset and re-enable, observed step by step.
    let seen = platform.enable().unwrap();
    assert_eq!(
        seen,
        [
            State::Fault,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled
        ]
    );
    fly(&mut platform, &[0.02; 100]);
    assert!(platform.stopped().is_none());
    // The fault's EMCY, then the reset's, announced with EMCY 0x0000.
    let view = platform.view();
    assert_eq!(view.emcys, 2);
    assert!(view.last_emcy.is_some_and(|(_, e)| e.is_error_reset()));
    platform.disable().unwrap();
    let counts = handle.join().unwrap();
    assert_eq!(counts.faults, 1);
}

/// 300 CSP cycles at 1 kHz on a slow ramp, with `at_100` done before
/// cycle 100's command: the first cycle whose status shows the drive in
/// fault. `through` runs every cycle; otherwise the run ends there.
fn cycle_until_fault(
    platform: &mut Cia402Platform<MemoryBus>,
    through: bool,
    mut at_100: impl FnMut(&mut Cia402Platform<MemoryBus>),
) -> Option<u64> {
    let period = 1_000_000u64;
    let t0 = monotonic_ns();
    let mut stopped_at = None;
    for k in 0..300u64 {
        sleep_until_ns(t0 + period * k);
        let status = *platform.poll().unwrap();
        if stopped_at.is_none()
            && status.heartbeat.unwrap().state == firmware_proto::DriveState::Fault
        {
            stopped_at = Some(k);
            if !through {
                break;
            }
        }
        if k == 100 {
            at_100(platform);
        }
        let _ = platform
            .command(k as u32, &command(0.01 * (k as f64 / 100.0)))
            .unwrap();
        settle(platform);
    }
    stopped_at
}

fn inject(platform: &mut Cia402Platform<MemoryBus>, code: u16) {
    // A plain SDO write of the vendor object, as a test bench would.
    let _ = platform.write_object(vendor::INJECT_FAULT, 0, &code.to_le_bytes());
}

fn start_error(drive: DriveConfig) -> (String, DriveCounts) {
    let (bus, handle) = spawn_drive(drive);
    let err = match Cia402Platform::start(bus, "memory", config()) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("start-up succeeded"),
    };
    (err, handle.join().unwrap())
}

#[test]
fn an_sdo_abort_and_a_refused_mapping_stop_start_up_before_motion() {
    let mut drive = DriveConfig::new(node());
    drive.abort_writes = vec![(Address::new(0x6065, 0), AbortCode::VALUE_TOO_HIGH)];
    let (err, counts) = start_error(drive);
    println!("{err}");
    assert_eq!(
        err,
        "start-up stopped before motion: setting the following-error window 0x6065: SDO 0x6065:00: \
         the drive answered with abort 0x06090031 (value of parameter written too high)"
    );
    assert_eq!(counts.syncs, 0);

    let mut drive = DriveConfig::new(node());
    drive.refuse_mapping = vec![0x60f4];
    let (err, counts) = start_error(drive);
    println!("{err}");
    assert_eq!(
        err,
        "start-up stopped before motion: mapping TPDO2 entry 1 (0x1a01:01 = 0x60f4:00, 32 bits): \
         SDO 0x1a01:01: the drive answered with abort 0x06040041 (object cannot be mapped to the PDO)"
    );
    assert_eq!(counts.syncs, 0, "no SYNC, so no motion");

    let mut drive = DriveConfig::new(node());
    drive.ignore_mode = true;
    let (err, _) = start_error(drive);
    assert_eq!(
        err,
        "mode of operation: 0x6060 was set to 8 (cyclic synchronous position), but 0x6061 shows 0 (no mode)"
    );
}

#[test]
fn no_drive_no_boot_up_and_an_oversubscribed_bus_is_refused_first() {
    let (bus, _other) = memory_bus_pair();
    let mut config = config();
    config.boot_timeout = Duration::from_millis(200);
    let err = Cia402Platform::start(bus, "memory", config.clone())
        .err()
        .unwrap();
    assert!(
        matches!(err, Cia402Error::NoBootUp { node: 5, .. }),
        "{err}"
    );
    let (bus, other) = memory_bus_pair();
    config.bit_rate = 250_000;
    let err = Cia402Platform::start(bus, "memory", config)
        .err()
        .unwrap()
        .to_string();
    println!("{err}");
    assert!(err.contains("over-subscribed"), "{err}");
    assert!(
        err.contains("1 axes x [115 (6 B) + 115 (6 B) + 95 (4 B)] = 325 bits + SYNC 65 bits"),
        "{err}"
    );
    assert!(
        err.contains("156.5% of the bus, limit 50%; at most 0 axes fit"),
        "{err}"
    );
    // Refused before a single frame went out.
    let mut other = other;
    use tether_rig::canopen::bus::CanBus;
    assert!(!matches!(other.recv(Duration::ZERO), Ok(Some(_))));
}

#[test]
fn a_silent_drive_stops_the_run_on_its_heartbeat() {
    let (master, mut drive_end) = memory_bus_pair();
    let handle = std::thread::spawn(move || {
        let mut drive = SimDrive::new(DriveConfig::new(node()));
        let limits = ServeLimits {
            duration: Some(Duration::from_millis(1500)),
            idle_exit: None,
        };
        serve(&mut drive_end, &mut drive, limits).unwrap();
        // The drive is gone but the bus stays up.
        std::thread::sleep(Duration::from_secs(2));
        drop(drive_end);
    });
    let mut hb_config = config();
    hb_config.heartbeat_consumer_ms = 250;
    let mut platform = Cia402Platform::start(master, "memory", hb_config).unwrap();
    let period = 1_000_000u64;
    let t0 = monotonic_ns();
    let mut stopped = false;
    for k in 0..4000u64 {
        sleep_until_ns(t0 + period * k);
        if platform.poll().unwrap().heartbeat.unwrap().state == firmware_proto::DriveState::Fault {
            stopped = true;
            break;
        }
        let _ = platform.command(k as u32, &command(0.0)).unwrap();
    }
    assert!(stopped);
    let (_, reason) = platform.stopped().unwrap();
    assert!(
        matches!(reason, StopReason::HeartbeatLost { .. }),
        "{reason:?}"
    );
    assert_eq!(
        platform.poll().unwrap().heartbeat.unwrap().fault_code,
        0x8130
    );
    handle.join().unwrap();
}

#[test]
fn the_platform_trait_runs_one_cycle_every_commands_per_cycle() {
    let (bus, handle) = spawn_drive(DriveConfig::new(node()));
    let mut config = config();
    // A 10 kHz loop on a 1 kHz CSP bus.
    config.commands_per_cycle = 10;
    let mut platform = Cia402Platform::start(bus, "memory", config).unwrap();
    let before = platform.syncs_sent();
    let period = 100_000u64;
    let t0 = monotonic_ns();
    for k in 0..1000u64 {
        sleep_until_ns(t0 + period * k);
        platform.poll().unwrap();
        let _ = platform.command(k as u32, &command(0.01)).unwrap();
    }
    assert_eq!(platform.syncs_sent() - before, 100);
    // A loop catching up sends only the newest of each batch: the cycles
    // keep to the samples (100 more), not to the 334 commands (34).
    let before = platform.syncs_sent();
    let t0 = monotonic_ns();
    for k in (1000..2000u64).step_by(3) {
        sleep_until_ns(t0 + period * (k - 1000));
        platform.poll().unwrap();
        let _ = platform.command(k as u32, &command(0.01)).unwrap();
    }
    assert_eq!(platform.syncs_sent() - before, 100);
    sleep_until_ns(monotonic_ns() + 5_000_000);
    let status = *platform.poll().unwrap();
    // The feedback is in radians, from the counts per radian of the config.
    let fb = status.feedback.unwrap();
    assert!((f64::from(fb.position[0]) - 0.01).abs() < 1e-4, "{fb:?}");
    assert_eq!(
        status.heartbeat.unwrap().state,
        firmware_proto::DriveState::Enabled
    );
    platform.disable().unwrap();
    handle.join().unwrap();
}

/// Lag behind a ramp of `v` rad/s, in rad, at the end of 0.4 s, measured
/// against the setpoint that took effect (sent two TPDOs before).
fn ramp_lag(feed_forward: bool, v: f64) -> f64 {
    let (bus, handle) = spawn_drive(DriveConfig::new(node()));
    let mut config = config();
    config.velocity_feed_forward = feed_forward;
    let mut platform = Cia402Platform::start(bus, "memory", config).unwrap();
    platform.record();
    let first = platform.syncs_sent() as usize - platform.view().history_from as usize;
    let targets: Vec<f64> = (0..400).map(|k| v * k as f64 * 1e-3).collect();
    fly(&mut platform, &targets);
    let history = platform.view().history.clone().unwrap();
    let k = targets.len() - 1;
    let lag = targets[k - 2] - f64::from(history[first + k]) / COUNTS_PER_RAD;
    platform.disable().unwrap();
    handle.join().unwrap();
    lag
}

#[test]
fn velocity_feed_forward_removes_the_ramp_lag() {
    let v = 1.0;
    let without = ramp_lag(false, v);
    let with = ramp_lag(true, v);
    // Without: the type-1 lag 2 zeta v / wn of the 100 Hz, zeta 0.7 servo.
    // Each setpoint is held for its cycle at the ramp's value at the
    // cycle's end, half a cycle ahead: v dt / 2 less. With feed-forward
    // the velocity term cancels and only that half cycle remains.
    let analytic = 2.0 * 0.7 * v / (2.0 * std::f64::consts::PI * 100.0);
    let hold = v * 1e-3 / 2.0;
    println!(
        "ramp lag at 1 rad/s: {without:.4e} rad without feed-forward (2 zeta v / wn - v dt / 2 = {:.4e}), \
         {with:.4e} rad with (-v dt / 2 = {:.4e})",
        analytic - hold,
        -hold
    );
    assert!(
        (without - (analytic - hold)).abs() < 2e-5,
        "{without} vs {analytic}"
    );
    assert!((with + hold).abs() < 2e-5, "{with}");
}

#[test]
fn a_sync_without_counter_runs_and_costs_less_bus() {
    let (bus, handle) = spawn_drive(DriveConfig::new(node()));
    let mut c = config();
    assert_eq!(c.bus_plan().check().unwrap().sync_bits, 65);
    c.sync_counter = None;
    assert_eq!(c.bus_plan().check().unwrap().sync_bits, 55);
    let mut platform = Cia402Platform::start(bus, "memory", c).unwrap();
    fly(&mut platform, &[0.01; 200]);
    assert!(platform.stopped().is_none());
    let syncs = platform.read_object(vendor::SYNCS, 0).unwrap();
    assert_eq!(u64::from(syncs), platform.syncs_sent());
    platform.disable().unwrap();
    handle.join().unwrap();
    let mut bad = config();
    bad.sync_counter = Some(241);
    let (bus, _other) = memory_bus_pair();
    assert!(matches!(
        Cia402Platform::start(bus, "memory", bad),
        Err(Cia402Error::Config(_))
    ));
}

#[test]
fn the_cueing_stage_model_carries_the_one_cycle_latency_and_the_interpolation() {
    // At 10 kHz a 1 ms cycle is 10 commands: the target sent after the
    // SYNC at sample s acts from the SYNC at s + 10 and is reached,
    // interpolated, at s + 20, less the position loop's one update of
    // lead (a sample, the loop no faster than the samples).
    let mut ten_khz = config();
    ten_khz.commands_per_cycle = 10;
    let model = ten_khz.stage_model(100.0, 0.7, 20_000.0, 10_000.0);
    assert!((model.delay_s - 19e-4).abs() < 1e-15, "{}", model.delay_s);
    assert!((model.update_period_s - 1e-4).abs() < 1e-15);
    // At 1 kHz the same drive ramps over ten updates a cycle; a drive
    // whose loop runs no faster than the cycle holds each target.
    let model = config().stage_model(100.0, 0.7, 20_000.0, 10_000.0);
    assert!((model.delay_s - 19e-4).abs() < 1e-15, "{}", model.delay_s);
    let model = config().stage_model(100.0, 0.7, 20_000.0, 1_000.0);
    assert!((model.delay_s - 1e-3).abs() < 1e-15, "{}", model.delay_s);
    assert!((model.update_period_s - 1e-3).abs() < 1e-15);
    assert_eq!((model.position_min, model.position_max), (-0.6, 0.6));
    assert_eq!(tether_rig::platform::cia402::LATENCY_CYCLES, 1);
}

/// A bus end that loses the next frame it receives once told to, as a
/// socket whose queue overflowed, and counts it as the kernel would.
struct LossyBus {
    inner: MemoryBus,
    lose_next: Arc<AtomicBool>,
    dropped: u64,
}

impl CanBus for LossyBus {
    fn send(&mut self, frame: &CanFrame) -> std::io::Result<()> {
        self.inner.send(frame)
    }
    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<CanFrame>> {
        let frame = self.inner.recv(timeout)?;
        if frame.is_some() && self.lose_next.swap(false, Ordering::Relaxed) {
            self.dropped += 1;
            return self.inner.recv(timeout);
        }
        Ok(frame)
    }
    fn frames_dropped(&self) -> u64 {
        self.dropped
    }
}

/// A frame the master's queue lost might have been a TPDO, and every
/// later position would then be credited to the SYNC after its own: the
/// stop comes at once, as for an EMCY.
#[test]
fn a_frame_lost_by_the_masters_receive_queue_stops_the_drive() {
    let (bus, handle) = spawn_drive(DriveConfig::new(node()));
    let lose_next = Arc::new(AtomicBool::new(false));
    let lossy = LossyBus {
        inner: bus,
        lose_next: lose_next.clone(),
        dropped: 0,
    };
    let mut platform = Cia402Platform::start(lossy, "memory", config()).unwrap();
    let period = (platform.config().cycle_s * 1e9) as u64;
    let t0 = monotonic_ns();
    let mut stopped_at = None;
    for k in 0..400u64 {
        sleep_until_ns(t0 + period * k);
        if platform.poll().unwrap().heartbeat.unwrap().state == firmware_proto::DriveState::Fault {
            stopped_at = Some(k);
            break;
        }
        if k == 200 {
            lose_next.store(true, Ordering::Relaxed);
        }
        let target = 0.01 * (k as f64 * 0.02).sin();
        platform.command(k as u32, &command(target)).unwrap();
        // Each SYNC answered (or the stop latched) before the next.
        let until = monotonic_ns() + 3_000_000_000;
        while platform.view().tpdos < platform.syncs_sent()
            && platform.stopped().is_none()
            && monotonic_ns() < until
        {
            std::thread::sleep(Duration::from_micros(50));
            platform.receive().unwrap();
        }
    }
    // Lost while answering SYNC 201, seen before the next command.
    assert_eq!(stopped_at, Some(201));
    assert!(!lose_next.load(Ordering::Relaxed), "a frame was lost");
    let (_, reason) = platform.stopped().unwrap();
    assert_eq!(*reason, StopReason::FramesLost { total: 1 });
    assert_eq!(
        platform.poll().unwrap().heartbeat.unwrap().fault_code,
        0x8110
    );
    let text = platform.fault_text().unwrap();
    assert!(text.contains("dropped 1 frame"), "{text}");
    drop(platform);
    handle.join().unwrap();
}

/// A drive that leaves operation enabled by itself (its quick-stop input
/// tripped, no fault) stops the run within a cycle or two, and the master
/// then holds it in quick stop: sending enable operation on would take it
/// back to operation enabled, jumping it to the target.
#[test]
fn a_drive_that_leaves_operation_enabled_by_itself_stops_the_run_and_stays_stopped() {
    let (bus, handle) = spawn_drive(DriveConfig::new(node()));
    let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
    let stopped_at = cycle_until_fault(&mut platform, true, |platform| {
        platform
            .write_object(vendor::QUICK_STOP_INPUT, 0, &[1])
            .unwrap()
    });
    let k = stopped_at.expect("no stop");
    assert!((101..=103).contains(&k), "stopped at cycle {k}");
    let (_, reason) = platform.stopped().unwrap();
    assert!(
        matches!(
            reason,
            StopReason::LeftOperationEnabled {
                state: Some(State::QuickStopActive),
                ..
            }
        ),
        "{reason:?}"
    );
    // 200 cycles on, the drive is where its input put it.
    assert_eq!(platform.view().state, Some(State::QuickStopActive));
    platform.disable().unwrap();
    handle.join().unwrap();
}

/// The drive in a thread on a fresh in-memory bus, handed back when the
/// master's end is gone: a second master can then find it as the first
/// left it.
fn serve_until_dropped(mut drive: SimDrive) -> (MemoryBus, JoinHandle<SimDrive>) {
    let (master, mut drive_end) = memory_bus_pair();
    let handle = std::thread::spawn(move || {
        let limits = ServeLimits {
            duration: Some(Duration::from_secs(120)),
            idle_exit: Some(Duration::from_millis(300)),
        };
        serve(&mut drive_end, &mut drive, limits).unwrap();
        drive
    });
    (master, handle)
}

/// A master started on a drive that an earlier one left enabled (a run
/// that ended without disabling, a host that crashed) takes it over where
/// it stands. A reset of communication leaves the drive enabled, so the
/// walk must not send a target or a controlword before a TPDO has told
/// it the drive's position and state: target 0 would be a jump of
/// 0.3 rad, controlword 0 would switch the drive off under the run. The
/// velocity offset the first master's feed-forward left is cleared.
#[test]
fn a_master_takes_over_a_drive_left_enabled_where_it_stands() {
    let mut drive = DriveConfig::new(node());
    drive.initial_counts = 30_000; // 0.3 rad
    let (bus, handle) = serve_until_dropped(SimDrive::new(drive));
    let mut first = config();
    first.velocity_feed_forward = true;
    let mut platform = Cia402Platform::start(bus, "memory", first).unwrap();
    // Leaves while moving: the last RPDO2 carried 0.2 rad/s.
    let ramp: Vec<f64> = (0..100).map(|k| 0.28 + 2e-4 * k as f64).collect();
    fly(&mut platform, &ramp);
    assert_ne!(platform.read_object(0x60b1, 0).unwrap(), 0);
    drop(platform);
    let left = handle.join().unwrap();
    assert_eq!(left.state(), State::OperationEnabled);

    let (bus, handle) = serve_until_dropped(left);
    let mut second = config();
    second.velocity_feed_forward = true;
    let mut platform = Cia402Platform::start(bus, "memory", second).unwrap();
    let walked = platform.notes.last().cloned().unwrap_or_default();
    assert!(walked.contains("[OperationEnabled]"), "{walked}");
    assert_eq!(platform.read_object(0x60b1, 0).unwrap(), 0);
    platform.record();
    // The first cycle starts from where the drive stands: its SYNC
    // applies that position, and its RPDO2 the velocity from there, not
    // from 0 (0.3 rad in a cycle, 300 rad/s). Sample u32::MAX is the one
    // before `fly`'s first.
    platform.poll().unwrap();
    let Delivery::Synced { position, .. } = platform.command(u32::MAX, &command(0.3)).unwrap()
    else {
        panic!("the first command is a cycle");
    };
    assert!(
        (position - 0.3).abs() < 1e-3,
        "the first SYNC applied {position}"
    );
    settle(&mut platform);
    let offset = platform.read_object(0x60b1, 0).unwrap() as i32;
    assert!(offset.abs() < 100_000, "velocity offset {offset} counts/s");
    fly(&mut platform, &[0.3; 200]);
    assert_eq!(platform.stopped(), None);
    let history = platform.view().history.clone().unwrap();
    let worst = history
        .iter()
        .map(|c| (f64::from(*c) / COUNTS_PER_RAD - 0.3).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 5e-4,
        "the drive strayed {worst} rad from where it stood"
    );
    platform.disable().unwrap();
    drop(platform);
    assert_eq!(handle.join().unwrap().state(), State::SwitchOnDisabled);
}

/// At a run's end the platform disables the drive through its observed
/// transitions and leaves it pre-operational; a drive in fault is left in
/// fault, not reset, with the fault named.
#[test]
fn finishing_disables_an_enabled_drive_and_leaves_a_faulted_one_in_fault() {
    let (bus, handle) = serve_until_dropped(SimDrive::new(DriveConfig::new(node())));
    let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
    fly(&mut platform, &[0.01; 50]);
    let note = platform.finish().unwrap().unwrap();
    assert_eq!(
        note,
        "the drive is disabled through [OperationEnabled, SwitchedOn, ReadyToSwitchOn, \
         SwitchOnDisabled], and pre-operational"
    );
    drop(platform);
    let drive = handle.join().unwrap();
    assert_eq!(
        (drive.state(), drive.nmt()),
        (State::SwitchOnDisabled, NmtState::PreOperational)
    );

    let (bus, handle) = serve_until_dropped(SimDrive::new(DriveConfig::new(node())));
    let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
    let stopped_at = cycle_until_fault(&mut platform, false, |p| inject(p, 0x4310));
    assert!(stopped_at.is_some(), "the injected fault stops the run");
    let note = platform.finish().unwrap().unwrap();
    assert!(
        note.starts_with("the drive is left in fault, and pre-operational: EMCY 0x4310"),
        "{note}"
    );
    drop(platform);
    let drive = handle.join().unwrap();
    assert_eq!((drive.state(), drive.counts().faults), (State::Fault, 1));
}

/// A drive that dropped out of NMT operational by itself on a
/// communication error (0x1029 = 0, pre-operational; 2, stopped) takes no
/// SYNC and sends no TPDO, so the run's end finds no answer to its
/// disable walk. It then sends NMT pre-operational, which a stopped drive
/// takes too, and disables the drive over SDO, each state read back from
/// 0x6041. A drive no frame reaches any more is reported not left safe,
/// with both walks' reasons.
#[test]
fn finishing_a_drive_that_left_operational_disables_it_over_sdo() {
    for behaviour in [0, 2] {
        let (bus, handle) = serve_until_dropped(SimDrive::new(DriveConfig::new(node())));
        let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
        fly(&mut platform, &[0.01; 50]);
        platform
            .write_object(vendor::COMMUNICATION_ERROR, 0, &[behaviour])
            .unwrap();
        let note = platform.finish().unwrap().unwrap();
        assert_eq!(
            note,
            "the drive is disabled over SDO through [OperationEnabled, SwitchedOn, \
             ReadyToSwitchOn, SwitchOnDisabled], and pre-operational (over PDO: the drive did \
             not reach Disabled within 800 cycles; no TPDO answered its SYNCs)",
            "0x1029 = {behaviour}"
        );
        drop(platform);
        let drive = handle.join().unwrap();
        assert_eq!(
            (drive.state(), drive.nmt()),
            (State::SwitchOnDisabled, NmtState::PreOperational),
            "0x1029 = {behaviour}"
        );
    }

    let (bus, handle) = serve_until_dropped(SimDrive::new(DriveConfig::new(node())));
    let cut = Arc::new(AtomicBool::new(false));
    let bus = CuttableBus {
        inner: bus,
        cut: Arc::clone(&cut),
    };
    let mut platform = Cia402Platform::start(bus, "memory", config()).unwrap();
    fly(&mut platform, &[0.01; 50]);
    cut.store(true, Ordering::Relaxed);
    let error = platform.finish().unwrap_err().to_string();
    assert!(
        error.ends_with(
            "no TPDO answered its SYNCs; over SDO then: reading the statusword: \
             SDO 0x6041:00: no answer within 3000 ms"
        ),
        "{error}"
    );
    drop(platform);
    let drive = handle.join().unwrap();
    assert_eq!(
        (drive.state(), drive.nmt()),
        (State::OperationEnabled, NmtState::Operational),
        "nothing reached the drive"
    );
}

/// The master's end of a cable a test can pull: once cut, what is sent is
/// lost and nothing arrives.
struct CuttableBus {
    inner: MemoryBus,
    cut: Arc<AtomicBool>,
}

impl CanBus for CuttableBus {
    fn send(&mut self, frame: &CanFrame) -> std::io::Result<()> {
        if self.cut.load(Ordering::Relaxed) {
            return Ok(());
        }
        self.inner.send(frame)
    }
    fn recv(&mut self, timeout: Duration) -> std::io::Result<Option<CanFrame>> {
        if self.cut.load(Ordering::Relaxed) {
            std::thread::sleep(timeout);
            return Ok(None);
        }
        self.inner.recv(timeout)
    }
}
