//! A global allocator that counts what a watched thread allocates, for
//! the tests that hold code to allocating nothing per sample (DESIGN.md
//! invariant 3). Only allocations on the thread under test, while it is
//! watched, count: tests of one binary run side by side.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    /// Whether this thread's allocations are being counted, and how many
    /// were: the tests of this binary run side by side.
    static WATCHED: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count_this_thread() {
    // Const-initialised and without destructors, these need no allocation
    // on first use; a thread being torn down has none, and is not watched.
    if WATCHED.try_with(Cell::get).unwrap_or(false) {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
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

/// The allocations `f` makes on this thread.
pub fn allocations_in<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCATIONS.get();
    WATCHED.set(true);
    let out = f();
    WATCHED.set(false);
    (out, ALLOCATIONS.get() - before)
}

/// Runs `f` unwatched, restoring whatever was set.
pub fn unwatched<R>(f: impl FnOnce() -> R) -> R {
    let was = WATCHED.replace(false);
    let out = f();
    WATCHED.set(was);
    out
}
