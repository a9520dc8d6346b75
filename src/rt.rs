//! Real-time scheduling for the loop thread: SCHED_FIFO, locked memory,
//! optional CPU pinning. Each is tried, and refusal is reported, never
//! fatal: the loop runs either way and the log says how it ran.
//!
//! The crate's `unsafe` blocks are here: `sched_setscheduler`, which
//! neither std nor nix wraps, restoring SIGPIPE's default action,
//! asking the C allocator what it holds and holding its mmap threshold,
//! and a parent-death signal (`prctl`, which nix wraps only behind a
//! feature this crate does not build).

use nix::errno::Errno;
use nix::sched::{CpuSet, sched_setaffinity};
use nix::sys::mman::{MlockAllFlags, mlockall};
use nix::unistd::Pid;

/// Why the kernel or the C library refused a call here.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RtError {
    #[error("{call}: {errno}")]
    Refused { call: &'static str, errno: Errno },
    #[error("mallopt(M_MMAP_THRESHOLD) refused")]
    MalloptRefused,
    #[error("the parent process {0} has already exited")]
    ParentGone(u32),
}

impl RtError {
    /// `call` failed, with the errno it left.
    fn last(call: &'static str) -> Self {
        Self::Refused {
            call,
            errno: Errno::last(),
        }
    }
}

/// What the calling thread actually got.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RealtimeReport {
    /// `Ok(priority)` under SCHED_FIFO, or why not.
    pub fifo: Result<i32, RtError>,
    pub memory_locked: Result<(), RtError>,
    /// `Some(Ok(cpu))` when pinned, `None` when not asked.
    pub pinned: Option<Result<usize, RtError>>,
}

impl std::fmt::Display for RealtimeReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.fifo {
            Ok(p) => write!(f, "SCHED_FIFO priority {p}")?,
            Err(e) => write!(f, "normal scheduling (SCHED_FIFO refused: {e})")?,
        }
        match &self.memory_locked {
            Ok(()) => write!(f, ", memory locked")?,
            Err(e) => write!(f, ", memory not locked ({e})")?,
        }
        match &self.pinned {
            Some(Ok(cpu)) => write!(f, ", pinned to CPU {cpu}"),
            Some(Err(e)) => write!(f, ", not pinned ({e})"),
            None => Ok(()),
        }
    }
}

impl RealtimeReport {
    pub fn is_realtime(&self) -> bool {
        self.fifo.is_ok() && self.memory_locked.is_ok()
    }
}

/// Tries SCHED_FIFO at `priority`, `mlockall`, and pinning to `cpu`, for
/// the calling thread.
pub fn enter_realtime(priority: i32, cpu: Option<usize>) -> RealtimeReport {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `sched_setscheduler` reads the `sched_param` we pass by
    // reference for the duration of the call only; pid 0 is the calling
    // thread. It has no other memory effects.
    let status = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    let fifo = if status == 0 {
        Ok(priority)
    } else {
        Err(RtError::last("sched_setscheduler"))
    };
    let refused = |call| move |errno| RtError::Refused { call, errno };
    let memory_locked = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE)
        .map_err(refused("mlockall"));
    let pinned = cpu.map(|cpu| {
        let mut set = CpuSet::new();
        set.set(cpu).map_err(refused("CPU_SET"))?;
        sched_setaffinity(Pid::from_raw(0), &set)
            .map(|()| cpu)
            .map_err(refused("sched_setaffinity"))
    });
    RealtimeReport {
        fifo,
        memory_locked,
        pinned,
    }
}

/// Lowers the calling thread's priority to `nice` (0..=19): for threads
/// that are best effort beside the loop, such as the live view's.
pub fn lower_thread_priority(nice: i32) -> Result<(), RtError> {
    // SAFETY: `setpriority` takes plain integers; on Linux, who 0 with
    // PRIO_PROCESS is the calling thread. It has no memory effects.
    let status = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice.clamp(0, 19)) };
    if status == 0 {
        Ok(())
    } else {
        Err(RtError::last("setpriority"))
    }
}

/// What the process's heap holds, bytes: in use by allocations, and
/// free but kept in the allocator's arenas (resident once touched, and
/// all of it with locked memory).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeapUsage {
    pub in_use: u64,
    pub free_in_arenas: u64,
}

/// The heap's figures from glibc, summed over its arenas. It takes the
/// arenas' locks: for a best-effort thread, never the loop's.
pub fn heap_usage() -> HeapUsage {
    // SAFETY: `mallinfo2` takes no arguments and returns a plain struct by
    // value; glibc locks each arena while it reads it.
    let info = unsafe { libc::mallinfo2() };
    HeapUsage {
        in_use: (info.uordblks + info.hblkhd) as u64,
        free_in_arenas: info.fordblks as u64,
    }
}

/// The process's resident memory, bytes: now (`VmRSS`) and the most it
/// has held (`VmHWM`). The high-water mark catches a peak that comes and
/// goes between two readings, such as a log split's. Both are the
/// kernel's per-CPU counters read without locking: good to a batch of
/// pages a CPU (a few hundred KiB).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ResidentMemory {
    pub now: u64,
    pub peak: u64,
}

/// Reads [`ResidentMemory`] from `/proc/self/status`; `None` where the
/// file or its lines are missing (not Linux, or a kernel without them).
pub fn resident_memory() -> Option<ResidentMemory> {
    resident_memory_at("/proc/self/status")
}

/// The same for another process, read from outside: a soak bench watches
/// the controller it started.
pub fn resident_memory_of(pid: u32) -> Option<ResidentMemory> {
    resident_memory_at(&format!("/proc/{pid}/status"))
}

fn resident_memory_at(status_path: &str) -> Option<ResidentMemory> {
    let status = std::fs::read_to_string(status_path).ok()?;
    let kib = |key: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line[key.len()..].split_whitespace().next()?.parse().ok()
    };
    Some(ResidentMemory {
        now: kib("VmRSS:")? * 1024,
        peak: kib("VmHWM:")? * 1024,
    })
}

/// Blocks at least this large are mapped on their own and unmapped when
/// freed: glibc's default (128 KiB), held fixed.
pub const MMAP_THRESHOLD_BYTES: i32 = 128 * 1024;

/// Holds glibc's mmap threshold fixed, so memory freed from large blocks
/// goes back to the kernel. By default glibc raises the threshold to the
/// largest block freed so far, after which blocks such as a log part's
/// write buffer and compressor come from an arena, whose freed memory it
/// keeps: resident for good under `mlockall`. Call before threads start.
pub fn hold_mmap_threshold(bytes: i32) -> Result<(), RtError> {
    // SAFETY: `mallopt` takes two integers and changes allocator settings;
    // called before other threads exist, nothing allocates concurrently.
    let status = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, bytes) };
    if status == 1 {
        Ok(())
    } else {
        Err(RtError::MalloptRefused)
    }
}

/// Restores SIGPIPE's default action, which Rust's runtime sets to ignore:
/// `tether inspect LOG | head` then ends quietly, as Unix tools do, instead
/// of failing on the closed pipe.
pub fn restore_default_sigpipe() {
    use nix::sys::signal::{SigHandler, Signal, signal};
    // SAFETY: SIG_DFL installs no Rust code as a handler, so nothing can
    // run in signal context; it is called once, before any thread starts.
    let _ = unsafe { signal(Signal::SIGPIPE, SigHandler::SigDfl) };
}

/// Has the kernel send this process SIGTERM when its parent, `parent`,
/// dies (strictly: when the parent's thread that started it ends), so a
/// mock balance never outlives the `tether run` that started it, even one
/// killed with `kill -9`. `Err` if the parent is already gone.
pub fn exit_with_parent(parent: u32) -> Result<(), RtError> {
    // SAFETY: prctl(PR_SET_PDEATHSIG) takes integer arguments and sets
    // only this process's death signal; no memory is passed.
    let status = unsafe {
        libc::prctl(
            libc::PR_SET_PDEATHSIG,
            libc::SIGTERM as libc::c_ulong,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
        )
    };
    if status != 0 {
        return Err(RtError::last("prctl(PR_SET_PDEATHSIG)"));
    }
    // A parent that died before the call left no one to signal the death.
    let now = nix::unistd::getppid().as_raw();
    if u32::try_from(now).ok() != Some(parent) {
        return Err(RtError::ParentGone(parent));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realtime_is_tried_and_reported_whatever_the_machine_allows() {
        // On a thread of its own, so the test harness keeps its policy.
        let report = std::thread::spawn(|| enter_realtime(10, Some(0)))
            .join()
            .unwrap();
        let text = report.to_string();
        assert!(
            text.contains("SCHED_FIFO") && text.contains("memory"),
            "{text}"
        );
        assert!(report.pinned.is_some());
        println!("real-time here: {text}");
    }
}
