//! The loop thread allocates nothing per sample: a counting global
//! allocator watches the loop core and the CiA 402 master running
//! (DESIGN invariant 3). Only allocations on the thread under test, while
//! it is being watched, count: the tests of this binary run side by side,
//! and the simulated drive the master talks to is not under test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::VecDeque;
use std::io;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use tether_rig::clock::monotonic_ns;
use tether_rig::control::{LoopConfig, LoopCore, PlatformCommand};
use tether_rig::model::{forward_flight, load_builtin};
use tether_rig::platform::cia402::bus::CanBus;
use tether_rig::platform::cia402::cia301::{CanFrame, NodeId};
use tether_rig::platform::cia402::{Cia402Config, Cia402Platform};
use tether_rig::platform::{Delivery, Platform};
use tether_rig::sim::cia402_drive::{DriveConfig, SimDrive};
use tether_rig::sim::{PlatformPose, RigConfig, SimulatedRig};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Whether this thread's allocations are being counted.
    static WATCHED: Cell<bool> = const { Cell::new(false) };
}

fn count_this_thread() {
    // A thread being torn down has no flag left, and is not watched.
    if WATCHED.try_with(Cell::get).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards every call unchanged to the system allocator; the
// counter has no effect on the memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_this_thread();
        // SAFETY: the caller's layout contract is passed on as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_this_thread();
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The allocations `f` makes on this thread (other tests run alongside).
fn allocations_in<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    WATCHED.set(true);
    let out = f();
    WATCHED.set(false);
    (out, ALLOCATIONS.load(Ordering::Relaxed) - before)
}

/// Runs `f` unwatched, restoring whatever was set.
fn unwatched<R>(f: impl FnOnce() -> R) -> R {
    let was = WATCHED.replace(false);
    let out = f();
    WATCHED.set(was);
    out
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

/// The simulated drive on the master's own thread: it answers each frame
/// as it is sent, unwatched, into a queue the master reads from without
/// allocating. (The in-memory bus's channel allocates per frame.)
struct DriveOnThisThread {
    drive: SimDrive,
    to_master: VecDeque<CanFrame>,
}

impl DriveOnThisThread {
    fn answer(&mut self, frames: impl FnOnce(&mut SimDrive) -> Vec<CanFrame>) {
        unwatched(|| {
            let out = frames(&mut self.drive);
            self.to_master.extend(out);
        });
    }
}

impl CanBus for DriveOnThisThread {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        let now = monotonic_ns();
        self.answer(|drive| drive.on_frame(frame, now));
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        let deadline = monotonic_ns() + timeout.as_nanos() as u64;
        loop {
            let now = monotonic_ns();
            self.answer(|drive| drive.tick(now));
            if let Some(frame) = self.to_master.pop_front() {
                return Ok(Some(frame));
            }
            if now >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_micros(50));
        }
    }
}

/// The master's work per sample, as the loop thread does it: a poll, then
/// a command, with a CSP cycle every tenth sample (the 10 kHz balance and
/// 1 kHz cycle of rig-config/rig-can.toml) and velocity feed-forward, so
/// SYNC, RPDO1, RPDO2, TPDO1, TPDO2 and heartbeats all pass.
#[test]
fn the_cia402_master_does_not_allocate_per_sample() {
    let node = NodeId::new(5).unwrap();
    let bus = DriveOnThisThread {
        drive: SimDrive::new(DriveConfig::new(node)),
        to_master: VecDeque::with_capacity(1024),
    };
    let mut config = Cia402Config::pitch(node, 100_000.0);
    config.commands_per_cycle = 10;
    config.velocity_feed_forward = true;
    let mut platform = Cia402Platform::start(bus, "this thread", config).unwrap();
    let commands: Vec<PlatformCommand> = (0..20_000)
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
    let syncs_before = platform.syncs_sent();
    let (synced, allocations) = allocations_in(|| {
        let mut synced = 0u32;
        for (k, command) in commands.iter().enumerate() {
            platform.poll().unwrap();
            if let Delivery::Synced { .. } = platform.command(k as u32, command).unwrap() {
                synced += 1;
            }
        }
        platform.poll().unwrap();
        synced
    });
    // The path was the working one: every cycle sent and answered.
    assert_eq!(synced, 2000);
    assert_eq!(platform.syncs_sent() - syncs_before, 2000);
    assert_eq!(platform.stopped(), None);
    assert_eq!(platform.view().tpdos, platform.syncs_sent());
    assert_ne!(platform.view().following_error_counts, 0);
    assert_eq!(
        allocations, 0,
        "{allocations} allocations in 20000 samples of the CiA 402 master"
    );
}
