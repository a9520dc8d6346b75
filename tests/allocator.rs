//! The allocator setting that keeps resident memory flat across log
//! splits, against glibc itself, and the process-wide memory readings the
//! soak relies on. Its own test binary: no other test's allocations share
//! its arenas, and its tests take turns, since each reads the whole
//! process.

use std::sync::{Mutex, MutexGuard};

use tether_rig::rt::{MMAP_THRESHOLD_BYTES, heap_usage, hold_mmap_threshold, resident_memory};

/// One reading test at a time: another's frees would move this one's.
fn alone() -> MutexGuard<'static, ()> {
    static TURN: Mutex<()> = Mutex::new(());
    TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A large block freed, then a smaller large one made and freed: with
/// glibc's dynamic threshold the first free raises the threshold past the
/// second block, which then comes from the arena and stays there (the
/// +3 MiB a 2-minute soak showed at its log splits). Held fixed, both are
/// mapped and unmapped, and the arena keeps nothing of them.
#[test]
fn with_the_threshold_held_a_freed_large_block_leaves_no_free_arena_memory() {
    let _turn = alone();
    hold_mmap_threshold(MMAP_THRESHOLD_BYTES).expect("glibc takes M_MMAP_THRESHOLD");
    let touch = |bytes: usize| {
        let block = vec![1u8; bytes];
        std::hint::black_box(&block);
    };
    touch(8 << 20);
    let before = heap_usage().free_in_arenas;
    for _ in 0..4 {
        touch(2 << 20);
    }
    let after = heap_usage().free_in_arenas;
    let kept = after.saturating_sub(before);
    println!("free arena memory {before} -> {after} bytes after four 2 MiB blocks");
    assert!(kept < 256 << 10, "the arena kept {kept} bytes");
}

/// A second method: touching a fresh block raises resident memory, and
/// the high-water mark, by about its size.
#[test]
fn resident_memory_grows_by_a_touched_block() {
    let _turn = alone();
    let before = resident_memory().expect("/proc/self/status");
    let block = vec![1u8; 16 << 20];
    let during = resident_memory().expect("/proc/self/status");
    assert!(
        during.now >= before.now + (15 << 20) && during.peak >= during.now,
        "{before:?} then {during:?}"
    );
    drop(std::hint::black_box(block));
}

/// A second method: a live allocation moves the allocator's own count of
/// bytes in use by at least its size.
#[test]
fn the_heap_in_use_grows_by_what_is_allocated() {
    let _turn = alone();
    let before = heap_usage();
    let block = vec![1u8; 8 << 20];
    let during = heap_usage();
    assert!(
        during.in_use >= before.in_use + (8 << 20),
        "{before:?} then {during:?}"
    );
    drop(std::hint::black_box(block));
}
