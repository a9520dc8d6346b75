//! Where a long run's heap goes when its log is split into parts. The
//! soak's resident memory grew in steps with no live heap behind them
//! (free arena memory rose instead), and under `mlockall` an arena's pages
//! stay resident for good. This feeds tether's real writer thread an hour
//! of real sample records (a minute of the closed loop on the simulated
//! rig, repeated, renumbered) as fast as it takes them, the log split
//! every 600 s of samples, and reads what the allocator holds from the
//! kernel (in use, mapped blocks included, plus free in its arenas) each
//! second of samples. Each mmap threshold runs in a child
//! process of its own, alternating A B A B, so they are compared side by
//! side. `cargo bench --bench log_arena` (`TETHER_ARENA_SECONDS`,
//! `TETHER_ARENA_SPLIT_S`, `TETHER_ARENA_THRESHOLDS` as bytes, comma
//! separated, `TETHER_ARENA_ROUNDS`).

use std::path::{Path, PathBuf};
use std::process::Command;

use tether_rig::control::LogRecord;
use tether_rig::log::{LogHeader, LogOptions, LogWriter};
use tether_rig::rt::{HeapUsage, heap_usage};

#[path = "common.rs"]
mod common;
use common::sample_records;

const RATE: u64 = 10_000;
const MIB: f64 = 1048576.0;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// The finished parts of the log in `dir`: all but the newest, which the
/// writer is filling. Removed as the run goes, so an hour needs one
/// part's disk space, not ten.
fn remove_finished_parts(dir: &Path) {
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect()
        })
        .unwrap_or_default();
    // run.mcap, run.002.mcap, run.003.mcap, ...: the first sorts last.
    parts.sort_by_key(|p| {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name == "run.mcap" {
            String::new()
        } else {
            name
        }
    });
    parts.pop();
    for part in parts {
        let _ = std::fs::remove_file(part);
    }
}

fn held(h: &HeapUsage) -> f64 {
    (h.in_use + h.free_in_arenas) as f64 / MIB
}

/// One threshold's run; prints its readings and a `RESULT` line.
fn child(threshold: i32, seconds: u64, split_s: f64, dir: &Path) {
    tether_rig::rt::hold_mmap_threshold(threshold).expect("mallopt");
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).unwrap();
    let minute = sample_records(60 * RATE);
    let header = LogHeader {
        sample_rate_hz: RATE as u32,
        ..LogHeader::default()
    };
    let options = LogOptions {
        split_every_s: Some(split_s),
        ..LogOptions::default()
    };
    let (writer, mut sink) =
        LogWriter::start(&dir.join("run.mcap"), header, options, None).unwrap();
    sink.wait_when_full(true);
    let started = std::time::Instant::now();
    let mut readings: Vec<HeapUsage> = Vec::with_capacity(seconds as usize);
    for k in 0..seconds * RATE {
        let mut record = minute[(k % minute.len() as u64) as usize];
        record.sample = k;
        record.sequence = k;
        sink.push(LogRecord::Sample(record)).unwrap();
        if (k + 1) % RATE == 0 {
            readings.push(heap_usage());
            if (k + 1) % (10 * RATE) == 0 {
                remove_finished_parts(dir);
            }
        }
    }
    let report = writer.finish(sink);
    assert!(report.error.is_none(), "{:?}", report.error);
    let wall = started.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(dir);
    let split = split_s.round() as usize;
    println!(
        "  threshold {} KiB: {} s of samples in {wall:.0} s, {} messages",
        threshold / 1024,
        seconds,
        report.messages
    );
    let warm = 60.min(readings.len() - 1);
    for (label, at) in std::iter::once(("after the first minute".to_string(), warm))
        .chain(
            (1..)
                .map(|p| p * split - 1)
                .take_while(|&s| s < readings.len() - 1)
                .map(|s| (format!("at {} s, a part's last second", s + 1), s)),
        )
        .chain(std::iter::once((
            "at the last second".to_string(),
            readings.len() - 1,
        )))
    {
        let h = &readings[at];
        println!(
            "    {label}: held {:.3} MiB (in use {:.3}, free {:.3})",
            held(h),
            h.in_use as f64 / MIB,
            h.free_in_arenas as f64 / MIB
        );
    }
    let (first, last) = (&readings[warm], &readings[readings.len() - 1]);
    let peak = readings[warm..]
        .iter()
        .map(held)
        .fold(f64::NEG_INFINITY, f64::max);
    println!(
        "RESULT {threshold} {:.6} {:.6} {:.6}",
        held(last) - held(first),
        peak - held(first),
        (last.in_use as f64 - first.in_use as f64) / MIB
    );
}

fn main() {
    let seconds: u64 = env_or("TETHER_ARENA_SECONDS", 3600);
    let split_s: f64 = env_or("TETHER_ARENA_SPLIT_S", 600.0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("log-arena");
    if let Ok(threshold) = std::env::var("TETHER_ARENA_CHILD") {
        child(threshold.parse().unwrap(), seconds, split_s, &dir);
        return;
    }
    let thresholds: Vec<i32> = std::env::var("TETHER_ARENA_THRESHOLDS")
        .unwrap_or_else(|_| format!("{},{}", tether_rig::rt::MMAP_THRESHOLD_BYTES, 16 * 1024))
        .split(',')
        .map(|t| t.trim().parse().expect("thresholds in bytes"))
        .collect();
    let rounds: usize = env_or("TETHER_ARENA_ROUNDS", 2);
    println!(
        "the writer fed {seconds} s of 10 kHz samples, split every {split_s} s; held = heap in use (mapped blocks included) + free in the allocator's arenas; the minute of records fed is ~254 MiB of it"
    );
    let mut results: Vec<(i32, Vec<[f64; 3]>)> =
        thresholds.iter().map(|&t| (t, Vec::new())).collect();
    for _ in 0..rounds {
        for (threshold, runs) in &mut results {
            let out = Command::new(std::env::current_exe().unwrap())
                .env("TETHER_ARENA_CHILD", threshold.to_string())
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success(),
                "{text}{}",
                String::from_utf8_lossy(&out.stderr)
            );
            for line in text.lines() {
                match line.strip_prefix("RESULT ") {
                    Some(rest) => {
                        let v: Vec<f64> = rest
                            .split(' ')
                            .skip(1)
                            .map(|x| x.parse().unwrap())
                            .collect();
                        runs.push([v[0], v[1], v[2]]);
                    }
                    None => println!("{line}"),
                }
            }
        }
    }
    println!("growth after the first minute, each run in order:");
    for (threshold, runs) in &results {
        let list = |i: usize| {
            runs.iter()
                .map(|r| format!("{:+.3}", r[i]))
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!(
            "  threshold {:>4} KiB: held at the end {} MiB; held at its peak {} MiB; heap in use at the end {} MiB",
            threshold / 1024,
            list(0),
            list(1),
            list(2)
        );
    }
}
