//! A class 1 protocol waits for flight (seed §3: locusts stop without
//! warning): `tether run --protocol` on the simulated rig in process, with
//! the insect's rest bouts as the truth the log is checked against. Every
//! segment is recorded in flight, one that a rest bout interrupts is
//! recorded again (or, with no repeats allowed, lost and said), and `fit`
//! reads every recorded segment. A class 2 playback waits for flight
//! the same way.

use std::path::{Path, PathBuf};
use std::process::Command;

use tether_rig::control::SegmentMark;
use tether_rig::fit::logs::recordings_from_logs;
use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;

const RATE: f64 = 10_000.0;
/// The insect rests until 8 s (the payload calibration needs it still),
/// flies, and rests again for 0.5 s from 9.0 s: inside the first segment,
/// which cannot start before 8 s and lasts 1 s.
const BOUTS: [(f64, f64); 2] = [(0.0, 8.0), (9.0, 9.5)];

/// Removes the directory when the test ends, pass or fail.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(name: &str) -> TempDir {
    let dir = common::fresh_dir(name);
    TempDir(dir)
}

/// A speed series of four 1 s segments, with this many repeats allowed.
fn protocol(max_repeats: u32) -> String {
    let mut text = format!(
        "name = \"short\"\ntransition_pitch_rate_deg_per_s = 20.0\ntransition_speed_rate_m_per_s2 = 2.0\nmax_repeats = {max_repeats}\n"
    );
    for (i, speed) in [3.5, 3.0, 4.0, 3.25].into_iter().enumerate() {
        text += &format!(
            "[[segments]]\nlabel = \"speed {i}\"\nalpha_deg = 7.0\nspeed_m_per_s = {speed}\nduration_s = 1.0\n"
        );
    }
    text
}

/// `tether run` in process on sim.toml with [`BOUTS`] (written into
/// `dir`), given the experiment's option and file; the log's path.
fn run_with_bouts(dir: &Path, name: &str, (option, file): (&str, &Path)) -> PathBuf {
    let config =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
            .unwrap();
    let bouts = "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]";
    assert!(config.contains(bouts), "sim.toml's rest bouts changed");
    let config = config.replace(bouts, "rest_bouts_s = [[0.0, 8.0], [9.0, 9.5]]");
    let config_path = dir.join("sim.toml");
    std::fs::write(&config_path, config).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--as-fast-as-possible", "--rig", &unique_rig()])
        .arg("--config")
        .arg(&config_path)
        .arg(option)
        .arg(file)
        .arg("--out-dir")
        .arg(dir)
        .args(["--name", name])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.join(format!("{name}.mcap"))
}

/// Flies the protocol on sim.toml with [`BOUTS`]; the log's path.
fn fly(dir: &Path, max_repeats: u32) -> PathBuf {
    let protocol_path = dir.join("short.toml");
    std::fs::write(&protocol_path, protocol(max_repeats)).unwrap();
    run_with_bouts(dir, "short", ("--protocol", &protocol_path))
}

/// A segment event: its sample, segment index and mark word.
fn segment_events(log: &tether_rig::log::LogContents) -> Vec<(u64, usize, String)> {
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .map(|e| {
            let word = SegmentMark::word_of(&e.text).unwrap_or("?").to_string();
            (e.sample, e.code as usize, word)
        })
        .collect()
}

fn resting(sample: u64) -> bool {
    let t = sample as f64 / RATE;
    BOUTS.iter().any(|&(from, to)| t >= from && t < to)
}

#[test]
fn every_segment_is_recorded_in_flight_and_one_a_rest_interrupted_is_repeated() {
    let dir = temp_dir("protocol-flight");
    let log_path = fly(&dir.0, 3);
    let log = read_log(&log_path).unwrap();
    let marks = segment_events(&log);
    println!("{marks:?}");
    let flight: Vec<pb::Flight> = log.decode_all(topics::FLIGHT).unwrap();
    let flying: std::collections::HashMap<u64, bool> =
        flight.iter().map(|f| (f.sample, f.flying)).collect();
    // Each start is closed by its end or an interruption.
    let mut recorded = Vec::new();
    let mut interrupted = Vec::new();
    for pair in marks.windows(2) {
        let ((start, index, first), (end, index_end, second)) = (&pair[0], &pair[1]);
        if first != "start" {
            continue;
        }
        assert_eq!(index, index_end, "{marks:?}");
        match second.as_str() {
            "end" => recorded.push((*index, *start, *end)),
            "interrupted" => interrupted.push((*index, *start, *end)),
            other => panic!("segment {index} start followed by {other}: {marks:?}"),
        }
    }
    // Every segment recorded once, in order, each sample of it flying by
    // the detector and, by the simulated insect's truth, outside its rests.
    assert_eq!(
        recorded.iter().map(|r| r.0).collect::<Vec<_>>(),
        vec![0, 1, 2, 3],
        "{marks:?}"
    );
    for &(index, start, end) in &recorded {
        assert_eq!(end - start, RATE as u64, "segment {index} length");
        for k in start..end {
            assert!(flying[&k], "segment {index}: not flying at sample {k}");
            assert!(
                !resting(k),
                "segment {index}: the insect rested at sample {k}"
            );
        }
    }
    // The rest from 9.0 s interrupted the first segment within the flight
    // detector's reaction (its own test allows 0.4 s: the amplitude's mean,
    // the overdue beat and the hold-off), and it was recorded again after
    // the rest.
    assert_eq!(interrupted.len(), 1, "{marks:?}");
    let (index, start, stopped) = interrupted[0];
    let bout = (BOUTS[1].0 * RATE) as u64;
    assert_eq!(index, 0);
    assert!(start < bout, "the interrupted attempt began at {start}");
    assert!(
        stopped > bout && stopped < bout + (0.4 * RATE) as u64,
        "flight stop seen at sample {stopped}, the rest began at {bout}"
    );
    assert!(recorded[0].1 >= (BOUTS[1].1 * RATE) as u64);
    // The fit reads all four, and leaves none out.
    let inputs = recordings_from_logs(&[log_path]).unwrap();
    assert!(inputs.skipped.is_empty(), "{:?}", inputs.skipped);
    assert_eq!(inputs.recordings.len(), 4);
    let mut speeds: Vec<f64> = inputs.recordings.iter().map(|r| r.speed).collect();
    speeds.sort_by(f64::total_cmp);
    assert_eq!(speeds, vec![3.0, 3.25, 3.5, 4.0]);
}

/// With no repeats allowed, the interrupted segment is lost: the log marks
/// it, the others are recorded, and `fit` says which was lost.
#[test]
fn a_segment_interrupted_past_its_repeats_is_lost_and_said() {
    let dir = temp_dir("protocol-lost");
    let log_path = fly(&dir.0, 0);
    let log = read_log(&log_path).unwrap();
    let marks = segment_events(&log);
    let lost: Vec<&(u64, usize, String)> = marks.iter().filter(|m| m.2 == "lost").collect();
    assert_eq!(lost.len(), 1, "{marks:?}");
    assert_eq!(lost[0].1, 0);
    assert!(!marks.iter().any(|m| m.2 == "interrupted"), "{marks:?}");
    let ended: Vec<usize> = marks.iter().filter(|m| m.2 == "end").map(|m| m.1).collect();
    assert_eq!(ended, vec![1, 2, 3]);
    let inputs = recordings_from_logs(&[log_path]).unwrap();
    assert_eq!(inputs.recordings.len(), 3);
    assert_eq!(inputs.skipped.len(), 1, "{:?}", inputs.skipped);
    assert!(
        inputs.skipped[0].contains("segment 0") && inputs.skipped[0].contains("lost"),
        "{:?}",
        inputs.skipped
    );
}

/// Class 2 by the same rule: a 1.5 s playback on sim.toml with
/// [`BOUTS`] starts once the insect flies steadily after its first rest,
/// the rest from 9.0 s interrupts it, and it is played again, whole,
/// after the rest; every sample of the played attempt in flight.
#[test]
fn a_playback_waits_for_flight_and_one_a_rest_interrupted_is_played_again() {
    let dir = temp_dir("playback-flight");
    let playback = dir.0.join("flow.csv");
    let mut csv = String::from("t_s,alpha_rad,U_m_per_s\n");
    for i in 0..=150 {
        let t = f64::from(i) * 0.01;
        csv += &format!("{t},{},{}\n", 0.15 + 0.02 * t, 3.0 + 0.2 * t);
    }
    std::fs::write(&playback, csv).unwrap();
    let log_path = run_with_bouts(&dir.0, "played", ("--playback", &playback));
    let log = read_log(&log_path).unwrap();
    let marks = segment_events(&log);
    let words: Vec<&str> = marks.iter().map(|m| m.2.as_str()).collect();
    assert_eq!(words, ["start", "interrupted", "start", "end"], "{marks:?}");
    let flight: Vec<pb::Flight> = log.decode_all(topics::FLIGHT).unwrap();
    let flying: std::collections::HashMap<u64, bool> =
        flight.iter().map(|f| (f.sample, f.flying)).collect();
    let (first, stopped, again, end) = (marks[0].0, marks[1].0, marks[2].0, marks[3].0);
    let (rest_ends, bout) = ((BOUTS[0].1 * RATE) as u64, (BOUTS[1].0 * RATE) as u64);
    // Not before the first rest ended and 0.5 s of flight was seen.
    assert!(first >= rest_ends + (0.5 * RATE) as u64, "{marks:?}");
    assert!(first < bout, "{marks:?}");
    assert!(
        stopped > bout && stopped < bout + (0.4 * RATE) as u64,
        "flight stop seen at sample {stopped}, the rest began at {bout}"
    );
    assert!(again >= (BOUTS[1].1 * RATE) as u64 + (0.5 * RATE) as u64);
    // Played whole: 1.5 s of the trajectory, each sample in flight and,
    // by the simulated insect's truth, outside its rests.
    assert_eq!(end - again, (1.5 * RATE) as u64 + 1, "{marks:?}");
    for k in again..end {
        assert!(flying[&k], "not flying at sample {k}");
        assert!(!resting(k), "the insect rested at sample {k}");
    }
    // What the platform was commanded in the played attempt is the
    // trajectory, from its start: sample `again + i` is sent the flow of
    // time (i + 1) / rate, in force from the next sample.
    let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
    let at = |k: u64| commands.iter().find(|c| c.sample == k).unwrap();
    for i in [0u64, 5_000, 10_000] {
        let c = at(again + i);
        let t = (i + 1) as f64 / RATE;
        assert!(
            (c.pitch_rad - (0.15 + 0.02 * t)).abs() < 1e-6,
            "{c:?} at {t} s"
        );
        assert!(
            (c.tunnel_m_per_s - (3.0 + 0.2 * t)).abs() < 1e-6,
            "{c:?} at {t} s"
        );
    }
    common::replay_report(&log_path);
}
