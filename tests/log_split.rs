//! A log split into parts, as a long run writes it to keep the MCAP
//! writer's index bounded: every part a whole MCAP file that the `mcap`
//! crate's own reader opens alone, the parts together every sample once,
//! in order, and the tools reading the parts as one log.

use crate::common;

use std::path::Path;
use std::process::Command;

use prost::Message;
use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use common::{replay_report, unique_rig};
use tether_rig::cli::exit::ExitStatus;

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

fn run(dir: &Path, extra: &[&str]) -> String {
    run_exiting(dir, extra, ExitStatus::Success)
}

/// `run`, whose exit status must be `status`.
fn run_exiting(dir: &Path, extra: &[&str], status: ExitStatus) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--config",
            SIM_IDEAL,
        ])
        .args(extra)
        .arg("--out-dir")
        .arg(dir)
        .output()
        .unwrap();
    common::exited(&out, status)
}

/// The samples of one part, read with the `mcap` crate (not ours), and
/// the chunk count its summary indexes.
fn samples_by_the_mcap_crate(path: &Path) -> (Vec<u64>, usize) {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap_or_else(|| panic!("{}: no summary", path.display()));
    let mut samples = Vec::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic == topics::RAW.0 {
            samples.push(pb::RawSample::decode(&message.data[..]).unwrap().sample);
        }
    }
    (samples, summary.chunk_indexes.len())
}

#[test]
fn a_split_log_is_whole_files_that_read_and_replay_as_one() {
    let dir = common::fresh_dir("log-split");
    // 3 s at 10 kHz in parts of 0.5 s: six files.
    run(
        &dir,
        &[
            "--duration",
            "3",
            "--trials",
            "1000",
            "--log-split-s",
            "0.5",
        ],
    );
    let first = dir.join("run.mcap");
    let parts: Vec<_> = std::iter::once(first.clone())
        .chain((2..=6).map(|n| dir.join(format!("run.{n:03}.mcap"))))
        .collect();
    // Six and no more (our reader, below, follows exactly these).
    assert!(parts.iter().all(|p| p.exists()));
    assert!(!dir.join("run.007.mcap").exists());

    // Each part alone: a complete file with its own chunk index, holding
    // the next 5 000 samples.
    let mut next = 0u64;
    for part in &parts {
        let (samples, chunks) = samples_by_the_mcap_crate(part);
        assert!(chunks > 0, "{}", part.display());
        assert_eq!(samples.len(), 5_000, "{}", part.display());
        assert!(
            samples.iter().zip(next..).all(|(&s, k)| s == k),
            "{}",
            part.display()
        );
        next += 5_000;
    }

    // Our reader follows the parts from the first: one log, its header
    // from the first part, every sample once.
    let log = read_log(&first).unwrap();
    assert!(log.is_complete());
    assert_eq!(log.part_paths().collect::<Vec<_>>(), parts);
    assert_eq!(log.meta("run", "sample_rate_hz"), Some("10000"));
    assert!(log.meta("log_part", "first").is_none());
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    assert_eq!(raw.len(), 30_000);
    assert!(raw.iter().enumerate().all(|(k, r)| r.sample == k as u64));
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    assert!(!states.is_empty(), "the closed loop flew");
    let report = replay_report(&first);
    assert!(report.contains("replay: 30000 samples"), "{report}");
    // Every second's figures carry the process's resident memory, the
    // splits included, with its high-water mark. The kernel sums both
    // from per-CPU counters it reads without locking, which lag by up to
    // a batch of pages a CPU: a mark may read a little below a figure.
    let stats: Vec<pb::LoopStats> = log.decode_all(topics::STATS).unwrap();
    assert!(stats.len() >= 3, "{}", stats.len());
    const SLACK: u64 = 512 << 10;
    assert!(
        stats.iter().all(
            |s| s.resident_bytes > 1 << 20 && s.resident_peak_bytes + SLACK >= s.resident_bytes
        ),
        "{stats:?}"
    );
    assert!(
        stats
            .windows(2)
            .all(|w| w[1].resident_peak_bytes + SLACK >= w[0].resident_peak_bytes),
        "{stats:?}"
    );
    // A part other than the first is refused, naming the first.
    let err = read_log(&parts[2]).err().unwrap().to_string();
    assert_eq!(
        err,
        format!(
            "{} is part 3 of a split log: read it from its first part, run.mcap",
            parts[2].display()
        )
    );
    // A missing part: what comes before it reads, and the log says where
    // it stops.
    std::fs::rename(&parts[3], dir.join("elsewhere.mcap")).unwrap();
    let log = read_log(&first).unwrap();
    let cut = log.truncation.clone().unwrap();
    assert!(
        cut.unread.as_deref() == Some("is missing") && cut.path == parts[3],
        "{cut:?}"
    );
    assert_eq!(
        log.decode_all::<pb::RawSample>(topics::RAW).unwrap().len(),
        15_000
    );
    let inspect = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("inspect")
        .arg(&first)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&inspect.stdout);
    assert!(
        text.contains(&format!(
            "TRUNCATED: the log continues in {}, which is missing",
            parts[3].display()
        )),
        "{text}"
    );
    // An empty file in its place (a disk that filled as the part was
    // begun), or another run's part 4: read up to it, and said.
    std::fs::write(&parts[3], b"").unwrap();
    let cut = read_log(&first).unwrap().truncation.unwrap();
    assert!(
        cut.unread
            .as_deref()
            .is_some_and(|why| why.starts_with("cannot be read: ") && why.contains("not an MCAP")),
        "{cut:?}"
    );
    let other = dir.join("other");
    run(&other, &["--duration", "2", "--log-split-s", "0.5"]);
    std::fs::copy(other.join("run.004.mcap"), &parts[3]).unwrap();
    let log = read_log(&first).unwrap();
    let cut = log.truncation.clone().unwrap();
    assert_eq!(
        cut.to_string(),
        format!(
            "the log continues in {}, which is not part 4 of this log (another run's file?)",
            parts[3].display()
        )
    );
    assert_eq!(
        log.decode_all::<pb::RawSample>(topics::RAW).unwrap().len(),
        15_000
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The parts share the disk: a write budget (a disk that fills) counts
/// every part's bytes, and the run stops on it as with one file.
#[test]
fn a_full_disk_stops_a_split_log_at_its_budget_across_parts() {
    let dir = common::fresh_dir("log-split-full");
    let budget = 3_000_000u64;
    let stdout = run_exiting(
        &dir,
        &[
            "--duration",
            "5",
            "--log-split-s",
            "0.2",
            "--log-fail-after-bytes",
            &budget.to_string(),
        ],
        ExitStatus::LogLost,
    );
    assert!(
        stdout.contains("LOG WRITE FAILED") && stdout.contains("No space left on device"),
        "{stdout}"
    );
    // The error names the part the disk filled in, not the first.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let last = log.part_paths().last().unwrap().to_owned();
    assert!(last != dir.join("run.mcap"));
    assert!(
        stdout.contains(&format!("cannot write {}", last.display())),
        "{stdout}"
    );
    let written: u64 = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        .map(|e| e.metadata().unwrap().len())
        .sum();
    println!(
        "{} parts, {written} bytes against a budget of {budget}",
        log.part_paths().count()
    );
    assert!(log.part_paths().count() > 1);
    assert!(written <= budget, "{written} bytes written");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A part that cannot be created ends the log at the part before it: the
/// run stops on the error that names the file, and what was written
/// before is a whole log that replays.
#[test]
fn a_part_that_cannot_be_created_ends_the_log_whole_at_the_part_before() {
    let dir = common::fresh_dir("log-split-create");
    // A directory where the second part's file should go.
    let blocked = tether_rig::log::writer::part_path(&dir.join("run.mcap"), 2);
    std::fs::create_dir_all(&blocked).unwrap();
    let stdout = run_exiting(
        &dir,
        &["--duration", "2", "--log-split-s", "0.5"],
        ExitStatus::LogLost,
    );
    assert!(
        stdout.contains("LOG WRITE FAILED")
            && stdout.contains(&format!("cannot create {}", blocked.display())),
        "{stdout}"
    );
    let log = read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete());
    assert_eq!(log.part_paths().count(), 1);
    // Every sample up to the split (0.5 s at 10 kHz), once and in order.
    let (samples, chunks) = samples_by_the_mcap_crate(&dir.join("run.mcap"));
    assert!(chunks > 0);
    assert!(
        samples.iter().copied().eq(0..5_000),
        "{} samples",
        samples.len()
    );
    let report = replay_report(&dir.join("run.mcap"));
    assert!(report.contains("0 mismatches"), "{report}");
    let _ = std::fs::remove_dir_all(&dir);
}
