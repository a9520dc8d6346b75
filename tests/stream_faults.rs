//! The fault matrix's stream rows, end to end: `tether run` against the
//! mock balance as its own process over real ptys, with the fault
//! scheduled in the mock. The mock writes every sample it made, before the
//! fault touched it (`--mock-truth`): the independent truth that every
//! logged sample that was not filled is exactly a sample the device made,
//! so nothing corrupt reached the integrator.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::simulated_rig::parse_truth;

use crate::common;
use common::{one_mock_at_a_time, unique_rig};
use tether_rig::cli::exit::ExitStatus;

/// `TrialEnd` codes as events carry them (src/log/writer.rs).
const STREAM_GAP: i64 = 10;
const STREAM_DEGRADED: i64 = 11;

struct Run {
    log: PathBuf,
    stdout: String,
    raw: Vec<pb::RawSample>,
    events: Vec<pb::Event>,
    truth: HashMap<u32, ([i32; 6], u8)>,
}

fn test_dir(name: &str) -> PathBuf {
    common::fresh_dir(&format!("stream-{name}"))
}

/// `seconds` of closed-loop trials over the serial mock with `extra`
/// appended to the simulated rig's config (without rest bouts or a
/// payload calibration, so the first trial starts at once).
fn fly(dir: &Path, extra: &str, seconds: f64) -> Run {
    let _turn = one_mock_at_a_time();
    let base = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap()
    // Stages of finite bandwidth: an ideal stage would jump to the
    // command after a gap in one sample, and the payload's inertia would
    // saturate the balance (which the loop then stops on, safely).
    .replace("actuators = \"ideal\"", "actuators = \"realistic\"");
    let config = dir.join("rig.toml");
    std::fs::write(&config, format!("{base}\n{extra}\n")).unwrap();
    let truth_path = dir.join("truth.bin");
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--name", "run", "--rig", unique_rig().as_str()])
        .args([
            "--transport",
            "mock-serial",
            "--trials",
            "1000",
            "--rest",
            "0.2",
        ])
        .args(["--duration", &seconds.to_string()])
        .args(common::STARVED_MOCK_WATCHDOG)
        .arg("--config")
        .arg(&config)
        .arg("--out-dir")
        .arg(dir)
        .arg("--mock-truth")
        .arg(&truth_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let log = read_log(&dir.join("run.mcap")).unwrap();
    // The exit status says what the log says: a stream fault stopped the
    // session, or nothing did.
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let stopped = events.iter().any(|e| {
        e.kind == pb::event::Kind::Fault as i32 && [STREAM_GAP, STREAM_DEGRADED].contains(&e.code)
    });
    common::exited(
        &out,
        if stopped {
            ExitStatus::StreamFault
        } else {
            ExitStatus::Success
        },
    );
    let truth = parse_truth(&std::fs::read(&truth_path).unwrap())
        .into_iter()
        .map(|s| (s.sequence, (s.counts, s.status.0)))
        .collect();
    Run {
        log: dir.join("run.mcap"),
        stdout,
        raw: log.decode_all(topics::RAW).unwrap(),
        events,
        truth,
    }
}

impl Run {
    /// The log is every sample of the sample clock, in sequence, and each
    /// one not filled is the device's sample bit for bit.
    fn check_every_sample_is_true_or_filled(&self) -> usize {
        let first = self.raw.first().expect("no samples logged").sequence;
        let mut checked = 0;
        for (k, r) in self.raw.iter().enumerate() {
            assert_eq!(r.sample, k as u64, "the log skips a sample");
            assert_eq!(
                r.sequence,
                first + k as u64,
                "a sequence is missing at sample {k}"
            );
            if r.filled {
                continue;
            }
            // The truth file may end a flush short of the run.
            if let Some(&(truth_counts, status)) = self.truth.get(&(r.sequence as u32)) {
                assert_eq!(
                    (r.counts(), r.status),
                    (truth_counts, u32::from(status)),
                    "logged sample {k} (sequence {}) is not the one the device made",
                    r.sequence
                );
                checked += 1;
            }
        }
        checked
    }

    /// The log replays bit for bit: filled samples are loop inputs like
    /// any other, with the stage motion they were compensated with.
    fn check_replay(&self) {
        common::replay_report(&self.log);
    }

    fn filled(&self) -> Vec<&pb::RawSample> {
        self.raw.iter().filter(|r| r.filled).collect()
    }

    fn fault_codes(&self) -> Vec<i64> {
        self.events
            .iter()
            .filter(|e| e.kind == pb::event::Kind::Fault as i32)
            .map(|e| e.code)
            .collect()
    }

    fn fault_samples(&self) -> Vec<u64> {
        self.events
            .iter()
            .filter(|e| e.kind == pb::event::Kind::Fault as i32)
            .map(|e| e.sample)
            .collect()
    }
}

/// A burst of 20 dropped frames (2 ms at 10 kHz, under the 5 ms default):
/// the loop fills them by holding the last good sample, logs each filled
/// sample as filled, counts them as lost, and flies on. The burst comes
/// in the first trial (from 0.68 s, once the locust flies steadily), so
/// the stages are moving through it.
#[test]
fn a_burst_of_dropped_frames_is_held_counted_and_flown_through() {
    let dir = test_dir("burst");
    let run = fly(
        &dir,
        "[[sim.faults]]\nkind = \"drop_frames\"\ncount = 20\nat_s = 0.8",
        1.5,
    );
    let checked = run.check_every_sample_is_true_or_filled();
    assert!(
        checked > 14_000,
        "only {checked} samples checked against truth"
    );
    let filled = run.filled();
    assert_eq!(filled.len(), 20, "{}", run.stdout);
    // One run of 20, starting at the fault's sample, each the sample
    // before the gap held.
    let start = filled[0].sample;
    assert_eq!(start, 8000, "the drop was scheduled at 0.8 s");
    let before = &run.raw[start as usize - 1];
    for (i, f) in filled.iter().enumerate() {
        assert_eq!(f.sample, start + i as u64);
        assert_eq!(f.counts(), before.counts());
    }
    // Nothing stopped motion (`fly` has checked the exit status says so
    // too), and the 20 lost are the 20 filled: the sequence has no gap.
    assert!(run.fault_codes().is_empty(), "{}", run.stdout);
    assert_eq!(common::lost_or_rejected(&run.log), 20, "{}", run.stdout);
    // Through the gap the stages moved as the host modelled them: the
    // missed tick continued the line. (A mock that held the last
    // setpoint there was 0.029 mrad from the model, 5 frames beyond.)
    let (frames, _, beyond) = common::stage_model_in_log(&run.log);
    assert!(frames > 1000.0 && beyond == 0.0, "{}", run.stdout);
    run.check_replay();
    let _ = std::fs::remove_dir_all(&dir);
}

/// 200 dropped frames (20 ms) are past the 5 ms the policy fills: motion
/// stops at once with the gap named, nothing is filled, and the log ends
/// at the last good sample.
#[test]
fn a_gap_past_the_threshold_stops_motion() {
    let dir = test_dir("gap");
    let run = fly(
        &dir,
        "[[sim.faults]]\nkind = \"drop_frames\"\ncount = 200\nat_s = 0.5",
        1.5,
    );
    run.check_every_sample_is_true_or_filled();
    assert!(run.filled().is_empty());
    // Motion stopped on the gap (`fly` has checked the exit status says
    // so too), at the first sample after it, the last logged being the
    // device's sequence 4999. The gap's size is not in the log (the
    // sample after it is never logged): the line that stopped motion
    // says it.
    assert_eq!(run.fault_codes(), [STREAM_GAP]);
    assert_eq!(run.fault_samples(), [5000]);
    assert_eq!(run.raw.last().map(|r| r.sequence), Some(4999));
    assert!(
        run.stdout
            .contains("STREAM GAP: 200 samples lost after sequence 4999"),
        "{}",
        run.stdout
    );
    run.check_replay();
    // Detected on the first sample after the gap: the log holds exactly
    // the 5000 samples before it; in wall time, once the next sample came.
    assert_eq!(run.raw.len(), 5000);
    let (_, wall_ms) = common::reaction(&run.log, 4999);
    assert!(wall_ms < 1000.0, "{wall_ms} ms");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A CRC storm: 1% of bytes corrupted for 1 s. About a third of the frames
/// fail their CRC; every one is rejected and counted, the gaps are filled
/// (here by interpolation), and with the default good-sample threshold
/// (1/2) the run flies on. With a threshold of 9/10 the same storm stops
/// motion.
#[test]
fn a_crc_storm_is_flown_through_above_the_good_rate_and_stops_below_it() {
    let storm = "[[sim.faults]]\nkind = \"corrupt_bytes\"\nprobability = 0.01\nduration_s = 1.0\nat_s = 0.3";
    let dir = test_dir("storm");
    let run = fly(
        &dir,
        &format!("[stream]\ngap_fill = \"interpolate\"\n\n{storm}"),
        1.6,
    );
    let checked = run.check_every_sample_is_true_or_filled();
    assert!(
        checked > 10_000,
        "only {checked} samples checked against truth"
    );
    let filled = run.filled();
    // The storm's frames are some 30 bytes: 1 - 0.99^30 of them, ~26%, fail.
    let lost = filled.len() as f64 / 10_000.0;
    assert!(
        (0.15..0.45).contains(&lost),
        "{} filled in a 10,000-sample storm",
        filled.len()
    );
    assert!(filled.iter().all(|f| (3000..13_100).contains(&f.sample)));
    // Interpolated: every filled sample lies between its good neighbours.
    let mut k = 0;
    while k < run.raw.len() {
        if !run.raw[k].filled {
            k += 1;
            continue;
        }
        let end = (k..run.raw.len()).find(|&j| !run.raw[j].filled).unwrap();
        let (a, b) = (run.raw[k - 1].counts(), run.raw[end].counts());
        for j in k..end {
            let f = run.raw[j].counts();
            for c in 0..6 {
                let (lo, hi) = (a[c].min(b[c]), a[c].max(b[c]));
                assert!((lo..=hi).contains(&f[c]), "sample {j} channel {c}");
            }
        }
        k = end;
    }
    assert!(run.fault_codes().is_empty(), "{}", run.stdout);
    // The host's model of the stages agrees with the platform's own
    // feedback through the storm: at a tick whose setpoint never came (its
    // sample was lost) both continue the line, as the firmware's latch
    // does. (A lockstep mock that held the last setpoint there was 22 mrad
    // from the model, and the run stopped on SENSOR FAULT.)
    let (frames, _, beyond) = common::stage_model_in_log(&run.log);
    assert!(frames > 1000.0 && beyond == 0.0, "{}", run.stdout);
    // Every sample lost or rejected was filled: the sequence has no gap.
    assert_eq!(
        common::lost_or_rejected(&run.log),
        filled.len() as u64,
        "{}",
        run.stdout
    );
    run.check_replay();
    let _ = std::fs::remove_dir_all(&dir);

    let dir = test_dir("storm-strict");
    let run = fly(
        &dir,
        &format!("[stream]\nmin_good_fraction = 0.9\n\n{storm}"),
        1.6,
    );
    run.check_every_sample_is_true_or_filled();
    // Motion stopped on the degraded stream (`fly` has checked the exit
    // status says so too), at the sample after the last logged.
    assert_eq!(run.fault_codes(), [STREAM_DEGRADED]);
    assert_eq!(run.fault_samples(), [run.raw.len() as u64]);
    // The first 0.1 s window inside the storm ends it.
    assert!(
        (3000..4200).contains(&run.raw.len()),
        "stopped after {} samples",
        run.raw.len()
    );
    // From the storm's start (sample 3000) to the stop: about the window.
    let (_, wall_ms) = common::reaction(&run.log, 3000);
    assert!(wall_ms < 2000.0, "{wall_ms} ms");
    let _ = std::fs::remove_dir_all(&dir);
}
