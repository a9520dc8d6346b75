//! The loop core allocates nothing per sample: a counting global
//! allocator watches a running loop (DESIGN invariant 3).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use tether_rig::control::{LoopConfig, LoopCore};
use tether_rig::model::{forward_flight, load_builtin};
use tether_rig::sim::{RigConfig, SimulatedRig};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call unchanged to the system allocator; the
// counter has no effect on the memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller's layout contract is passed on as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut checksum = 0.0;
    for (sample, truth) in &recorded {
        let out = core.step(&sample.counts, &truth.kinematics);
        checksum += out.state[0];
    }
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert!(checksum.is_finite());
    assert_eq!(
        allocations, 0,
        "{allocations} allocations in 20000 loop steps"
    );
}
