//! The allocator setting that keeps resident memory flat across log
//! splits, against glibc itself. Its own test binary: no other test's
//! allocations share its arenas.

use tether_rig::rt::{MMAP_THRESHOLD_BYTES, heap_usage, hold_mmap_threshold};

/// A large block freed, then a smaller large one made and freed: with
/// glibc's dynamic threshold the first free raises the threshold past the
/// second block, which then comes from the arena and stays there (the
/// +3 MiB a 2-minute soak showed at its log splits). Held fixed, both are
/// mapped and unmapped, and the arena keeps nothing of them.
#[test]
fn with_the_threshold_held_a_freed_large_block_leaves_no_free_arena_memory() {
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
