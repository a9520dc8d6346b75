//! The loop core and the CiA 402 master allocate nothing per sample
//! (DESIGN.md invariant 3: nothing allocated in the loop): a counting
//! global allocator (`counting_alloc`) watches them run; the simulated
//! drive the master talks to is not under test, and runs unwatched. The
//! SocketCAN bus under the master is watched in the VM
//! (`tests/cia402_vcan.rs`).

mod counting_alloc;

use std::collections::VecDeque;
use std::io;
use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use tether_rig::canopen::bus::CanBus;
use tether_rig::canopen::cia301::{CanFrame, Emcy, NodeId, heartbeat_id};
use tether_rig::clock::monotonic_ns;
use tether_rig::control::{LoopConfig, LoopCore, PlatformCommand};
use tether_rig::model::{forward_flight, load_builtin};
use tether_rig::platform::cia402::{Cia402Config, Cia402Platform};
use tether_rig::platform::{Delivery, Platform};
use tether_rig::simulated_rig::cia402_drive::{DriveConfig, SimDrive, vendor};
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::PlatformPose;

use counting_alloc::{allocations_in, unwatched};

/// The counter sees what it is meant to, and only while watching.
#[test]
fn the_counter_counts_a_watched_allocation_only() {
    let ((), watched) = allocations_in(|| {
        std::hint::black_box(vec![0u8; 16]);
    });
    assert_eq!(watched, 1);
    let ((), skipped) = allocations_in(|| {
        unwatched(|| std::hint::black_box(vec![0u8; 16]));
    });
    assert_eq!(skipped, 0);
}

#[test]
fn the_loop_core_does_not_allocate_per_sample() {
    let model = load_builtin("G").unwrap();
    let eq = forward_flight(&model).unwrap();
    let config = RigConfig::reference(&model);
    let mut rig = SimulatedRig::new(&model, config.clone());
    // Record the samples first: the simulator is not the thing under test.
    let recorded: Vec<_> = (0..20_000)
        .map(|_| rig.step(config.initial_pose, config.tunnel_speed))
        .collect();
    let mut core = LoopCore::new(LoopConfig::trimmed_free_flight(
        &model,
        &eq,
        10_000,
        rig.sensor().calibration().clone(),
        config.payload,
        config.mount,
    ));
    let (checksum, allocations) = allocations_in(|| {
        let mut checksum = 0.0;
        for (sample, truth) in &recorded {
            let out = core.step(&sample.counts, &truth.kinematics);
            checksum += out.state[0];
        }
        checksum
    });
    assert!(checksum.is_finite());
    assert_eq!(
        allocations, 0,
        "{allocations} allocations in 20000 loop steps"
    );
}

/// What the test and the bus share once the master owns the bus.
#[derive(Default)]
struct Wiring {
    /// The drive's clock, 0 for the monotonic clock: a paced clock gives
    /// heartbeats at the drive's rate to samples taken faster than real
    /// time.
    drive_now_ns: AtomicU64,
    heartbeats_delivered: AtomicU64,
    /// Has the drive announce an error reset (EMCY 0x0000), which the
    /// master counts without stopping.
    send_error_reset: AtomicBool,
}

/// The simulated drive on the master's own thread: it answers each frame
/// as it is sent, unwatched, into a queue the master reads from without
/// allocating. (The in-memory bus's channel allocates as it grows.)
struct DriveOnThisThread {
    drive: SimDrive,
    to_master: VecDeque<CanFrame>,
    wiring: Arc<Wiring>,
}

impl DriveOnThisThread {
    fn now(&self) -> u64 {
        match self.wiring.drive_now_ns.load(Ordering::Relaxed) {
            0 => monotonic_ns(),
            paced => paced,
        }
    }

    fn answer(&mut self, frames: impl FnOnce(&mut SimDrive) -> Vec<CanFrame>) {
        unwatched(|| {
            let out = frames(&mut self.drive);
            self.to_master.extend(out);
        });
    }
}

impl CanBus for DriveOnThisThread {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        let now = self.now();
        self.answer(|drive| drive.on_frame(frame, now));
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        let deadline = monotonic_ns() + timeout.as_nanos() as u64;
        let node = self.drive.node();
        if self.wiring.send_error_reset.swap(false, Ordering::Relaxed) {
            let reset = Emcy {
                error_code: 0,
                error_register: 0,
                manufacturer: [0; 5],
            };
            unwatched(|| self.to_master.push_back(reset.frame(node)));
        }
        loop {
            let now = self.now();
            self.answer(|drive| drive.tick(now));
            if let Some(frame) = self.to_master.pop_front() {
                if frame.id == heartbeat_id(node) {
                    self.wiring
                        .heartbeats_delivered
                        .fetch_add(1, Ordering::Relaxed);
                }
                return Ok(Some(frame));
            }
            if monotonic_ns() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_micros(50));
        }
    }
}

/// The master's work per sample, as the loop thread does it: a poll, then
/// a command, with a CSP cycle every tenth sample (the 10 kHz balance and
/// 1 kHz cycle of rig-config/rig-can.toml) and velocity feed-forward, so
/// SYNC, RPDO1, RPDO2, TPDO1, TPDO2, heartbeats and an EMCY all pass; then
/// the same through a drive fault, its EMCY, the stop it latches and the
/// quick stop that holds the drive. The drive's clock is paced at the
/// balance's 10 kHz.
#[test]
fn the_cia402_master_does_not_allocate_per_sample() {
    let node = NodeId::new(5).unwrap();
    let wiring = Arc::new(Wiring::default());
    let bus = DriveOnThisThread {
        drive: SimDrive::new(DriveConfig::new(node)),
        to_master: VecDeque::with_capacity(1024),
        wiring: wiring.clone(),
    };
    let mut config = Cia402Config::pitch(node, 100_000.0);
    config.commands_per_cycle = 10;
    config.velocity_feed_forward = true;
    let mut platform = Cia402Platform::start(bus, "this thread", config).unwrap();
    let commands: Vec<PlatformCommand> = (0..40_000)
        .map(|k| PlatformCommand {
            pose: PlatformPose {
                pitch: 0.2 * (k as f64 * 2e-3).sin(),
                surge: 0.0,
                heave: 0.0,
            },
            tunnel_speed: 0.0,
            horizon_theta: 0.0,
        })
        .collect();
    let paced_from = monotonic_ns();
    let run = |platform: &mut Cia402Platform<DriveOnThisThread>, samples: Range<usize>| {
        let mut synced = 0u32;
        for k in samples {
            let drive_now = paced_from + k as u64 * 100_000;
            wiring.drive_now_ns.store(drive_now, Ordering::Relaxed);
            if k == 5_005 {
                wiring.send_error_reset.store(true, Ordering::Relaxed);
            }
            platform.poll().unwrap();
            if let Delivery::Synced { .. } = platform.command(k as u32, &commands[k]).unwrap() {
                synced += 1;
            }
        }
        platform.poll().unwrap();
        synced
    };
    let syncs_before = platform.syncs_sent();
    let heartbeats_before = wiring.heartbeats_delivered.load(Ordering::Relaxed);
    let (synced, allocations) = allocations_in(|| run(&mut platform, 0..20_000));
    // The path was the working one: every cycle sent and answered, the
    // drive's heartbeats (50 ms, 2 s of its clock) and the EMCY taken in.
    assert_eq!(synced, 2000);
    assert_eq!(platform.syncs_sent() - syncs_before, 2000);
    assert_eq!(platform.stopped(), None);
    assert_eq!(platform.view().tpdos, platform.syncs_sent());
    assert_ne!(platform.view().following_error_counts, 0);
    let heartbeats = wiring.heartbeats_delivered.load(Ordering::Relaxed) - heartbeats_before;
    assert!(heartbeats >= 38, "{heartbeats} heartbeats");
    assert_eq!(platform.view().emcys, 1);
    assert_eq!(
        allocations, 0,
        "{allocations} allocations in 20000 samples of the CiA 402 master"
    );
    // A fault at the next SYNC, set up unwatched over SDO.
    let _ = platform.write_object(vendor::INJECT_FAULT, 0, &0x2310u16.to_le_bytes());
    let (synced, allocations) = allocations_in(|| run(&mut platform, 20_000..40_000));
    assert_eq!(synced, 2000, "the stopped drive is still cycled");
    let (_, reason) = platform.stopped().expect("the fault latched a stop");
    assert_eq!(reason.code(), 0x2310, "{reason}");
    assert_eq!(platform.view().tpdos, platform.syncs_sent());
    assert_eq!(
        allocations, 0,
        "{allocations} allocations in 20000 samples of a stopped CiA 402 master"
    );
}
