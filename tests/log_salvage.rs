//! Logs that every MCAP reader opens, and damage that costs only what it
//! touched (issue 29): message indexes that the `mcap` crate's own reader
//! checks against every chunk's messages; `tether recover` of a killed
//! run, read back by the `mcap` crate's summary reader; a flipped bit in a
//! chunk, swapped chunks, damaged metadata and an attachment, and bytes
//! after the footer, each reported by `inspect`, `export`, `replay` and
//! `plot`, with the lost samples as the intact file's chunks give them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use tether_rig::log::recover::{RecoverError, recover};
use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

/// A folder removed when the test ends, however it ends.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = common::fresh_dir(name);
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn tether(args: &[&str], paths: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(args)
        .args(paths)
        .output()
        .unwrap()
}

/// A finished in-process log of a few chunks (0.5 s of samples each).
fn small_log(dir: &Path) -> PathBuf {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--config",
            SIM_IDEAL,
            "--name",
            "run",
        ])
        .args(["--trials", "2", "--trial-time", "0.6", "--rest", "0.3"])
        .args(["--rig", &unique_rig(), "--out-dir"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.join("run.mcap")
}

/// Each chunk of a finished file as the `mcap` crate reads it: its
/// index, and the first and last balance sample in it.
fn chunks_by_the_mcap_crate(bytes: &[u8]) -> Vec<(mcap::records::ChunkIndex, Option<(u64, u64)>)> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("a summary");
    summary
        .chunk_indexes
        .iter()
        .map(|index| {
            let mut samples: Option<(u64, u64)> = None;
            for message in summary.stream_chunk(bytes, index).unwrap() {
                let message = message.unwrap();
                if message.channel.topic == topics::RAW.0 {
                    let raw: pb::RawSample = prost::Message::decode(&message.data[..]).unwrap();
                    samples =
                        Some(samples.map_or((raw.sample, raw.sample), |(f, _)| (f, raw.sample)));
                }
            }
            (index.clone(), samples)
        })
        .collect()
}

/// Raw sample numbers our reader reads, salvaging.
/// `inspect`, `export`, `replay` and `plot` of the damaged `path` each
/// exit non-zero, saying `what`, and none panics; the export's and the
/// plots' folders (in `dir`) are returned.
fn every_tool_says(path: &Path, dir: &Path, what: &str) -> (PathBuf, PathBuf) {
    let csv = dir.join("csv");
    let plots = dir.join("plots");
    for (name, args) in [
        ("inspect", vec!["inspect"]),
        ("export", vec!["export", "--csv", csv.to_str().unwrap()]),
        ("replay", vec!["replay"]),
        ("plot", vec!["plot", "--out-dir", plots.to_str().unwrap()]),
    ] {
        let out = tether(&args, &[path]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name} exited 0: {stderr}");
        assert!(stderr.contains(what), "{name}: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
    }
    (csv, plots)
}

fn samples_read(path: &Path) -> (Vec<u64>, tether_rig::log::reader::Salvage) {
    let log = read_log(path).unwrap().salvaging();
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    (raw.iter().map(|r| r.sample).collect(), log.salvage())
}

#[test]
fn every_chunk_has_message_indexes_that_list_its_messages() {
    let dir = TempDir::new("msg-index");
    let bytes = std::fs::read(small_log(&dir.0)).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert!(
        summary.chunk_indexes.len() >= 3,
        "{} chunks",
        summary.chunk_indexes.len()
    );
    let mut indexed = 0u64;
    for index in &summary.chunk_indexes {
        let in_chunk = summary.stream_chunk(&bytes, index).unwrap().count() as u64;
        // (The crate refuses to read a chunk's indexes when there are none.)
        let entries: u64 = if index.message_index_offsets.is_empty() {
            0
        } else {
            summary
                .read_message_indexes(&bytes, index)
                .unwrap()
                .values()
                .map(|e| e.len() as u64)
                .sum()
        };
        // The schema-and-channel chunk holds no message and needs none.
        assert_eq!(
            entries, in_chunk,
            "chunk at byte {}",
            index.chunk_start_offset
        );
        assert_eq!(
            index.message_index_offsets.is_empty(),
            in_chunk == 0,
            "chunk at byte {}",
            index.chunk_start_offset
        );
        indexed += entries;
    }
    let stats = summary.stats.expect("statistics");
    assert_eq!(indexed, stats.message_count);
}

/// A run on the serial mock, killed with SIGKILL once its log has grown
/// past `bytes`: the log is unfinished, as a crash leaves it.
fn killed_log(dir: &Path, bytes: u64) -> PathBuf {
    let log = dir.join("killed.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--transport", "mock-serial", "--config", SIM_IDEAL])
        .args(["--duration", "60", "--stream-watchdog-ms", "5000"])
        .args(["--rig", &unique_rig(), "--name", "killed", "--out-dir"])
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Synchronised on the file growing: the writer's chunks land as the
    // run goes, and the poll only looks at the size.
    loop {
        if std::fs::metadata(&log).is_ok_and(|m| m.len() > bytes) {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        std::thread::yield_now();
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    log
}

#[test]
fn a_killed_run_is_recovered_into_a_finished_file_that_the_mcap_crate_reads() {
    let dir = TempDir::new("recover");
    let log = killed_log(&dir.0, 3 << 20);
    let input = std::fs::read(&log).unwrap();
    let killed = read_log(&log).unwrap();
    assert!(!killed.is_complete(), "the killed log has a footer");
    // Our reader's count of the killed file's complete chunks.
    let (samples, salvage) = samples_read(&log);
    assert!(salvage.is_clean(), "{salvage:?}");
    assert!(samples.len() > 5_000);
    let mut messages = 0u64;
    killed
        .for_each_message(|_| Ok::<(), tether_rig::log::LogReadError>(()))
        .unwrap();
    killed
        .for_each_message(|_| {
            messages += 1;
            Ok::<(), tether_rig::log::LogReadError>(())
        })
        .unwrap();

    // inspect names the command; the killed file stays as it was.
    let inspect = tether(&["inspect"], &[&log]);
    assert!(String::from_utf8_lossy(&inspect.stdout).contains("tether recover"));
    let out = tether(&["recover"], &[&log]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        std::fs::read(&log).unwrap(),
        input,
        "recover changed its input"
    );
    let recovered = dir.0.join("killed-recovered.mcap");

    // The mcap crate's summary reader: statistics, chunk indexes and
    // message indexes, all equal to what the chunks hold.
    let bytes = std::fs::read(&recovered).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished file");
    let stats = summary.stats.clone().expect("statistics");
    assert_eq!(stats.message_count, messages);
    let mut streamed = 0u64;
    let mut raw = Vec::new();
    for index in &summary.chunk_indexes {
        let entries: usize = if index.message_index_offsets.is_empty() {
            0
        } else {
            summary
                .read_message_indexes(&bytes, index)
                .unwrap()
                .values()
                .map(Vec::len)
                .sum()
        };
        let mut in_chunk = 0;
        for message in summary.stream_chunk(&bytes, index).unwrap() {
            let message = message.unwrap();
            if message.channel.topic == topics::RAW.0 {
                let r: pb::RawSample = prost::Message::decode(&message.data[..]).unwrap();
                raw.push(r.sample);
            }
            in_chunk += 1;
        }
        assert_eq!(entries, in_chunk);
        streamed += in_chunk as u64;
    }
    assert_eq!(streamed, messages);
    assert_eq!(
        raw, samples,
        "the recovered samples are not the killed log's"
    );
    assert_eq!(raw, (0..raw.len() as u64).collect::<Vec<_>>());
    // Our reader: whole, and the run's attachments and metadata kept.
    let copy = read_log(&recovered).unwrap();
    assert!(copy.is_complete() && copy.damaged_records.is_empty());
    assert!(copy.attachment("plan.toml").is_some() && copy.attachment("rig-config.toml").is_some());
    assert_eq!(copy.meta("run", "plan"), killed.meta("run", "plan"));
    assert_eq!(copy.meta("recovered", "input_finished"), Some("false"));

    // Never over an existing file: the copy, or any other.
    let before = std::fs::read(&recovered).unwrap();
    assert!(!tether(&["recover"], &[&log]).status.success());
    assert!(matches!(
        recover(&log, &recovered),
        Err(RecoverError::Exists { .. })
    ));
    assert!(matches!(
        recover(&log, &log),
        Err(RecoverError::Exists { .. })
    ));
    assert_eq!(std::fs::read(&recovered).unwrap(), before);
    assert_eq!(std::fs::read(&log).unwrap(), input);
}

/// Offset of the compressed data of the chunk at `index`.
fn chunk_data_offset(bytes: &[u8], index: &mcap::records::ChunkIndex) -> usize {
    // opcode, length, then the header: three u64, a u32, the compression
    // string (u32 length, bytes) and a u64.
    let at = index.chunk_start_offset as usize + 9;
    let name_len = u32::from_le_bytes(bytes[at + 28..at + 32].try_into().unwrap()) as usize;
    at + 32 + name_len + 8
}

#[test]
fn a_flipped_bit_in_a_chunk_loses_that_chunk_alone_and_every_tool_says_which_samples() {
    let dir = TempDir::new("salvage-flip");
    let log = small_log(&dir.0);
    let original = std::fs::read(&log).unwrap();
    let chunks = chunks_by_the_mcap_crate(&original);
    let with_samples: Vec<_> = chunks.iter().filter(|c| c.1.is_some()).collect();
    assert!(
        with_samples.len() >= 4,
        "{} chunks of samples",
        with_samples.len()
    );
    // A chunk in the middle.
    let (index, lost) = with_samples[with_samples.len() / 2].clone();
    let (first_lost, last_lost) = lost.unwrap();
    let mut damaged = original.clone();
    let at = chunk_data_offset(&original, &index) + (index.compressed_size / 2) as usize;
    damaged[at] ^= 0x10;
    let path = dir.0.join("flipped.mcap");
    std::fs::write(&path, &damaged).unwrap();

    let (samples, salvage) = samples_read(&path);
    let (all, _) = samples_read(&log);
    let expected: Vec<u64> = all
        .iter()
        .copied()
        .filter(|s| !(first_lost..=last_lost).contains(s))
        .collect();
    assert_eq!(samples, expected);
    assert_eq!(salvage.damaged.len(), 1, "{salvage:?}");
    assert_eq!(salvage.damaged[0].offset, index.chunk_start_offset);
    assert_eq!(salvage.damaged[0].lost, Some((first_lost, Some(last_lost))));

    // Every tool reads past it, says what was lost, and exits non-zero.
    let (csv, plots) = every_tool_says(
        &path,
        &dir.0,
        &format!("samples {first_lost}..={last_lost} lost"),
    );
    // The export holds every intact row.
    let rows = std::fs::read_to_string(csv.join("balance_raw.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(rows, expected.len());
    assert!(plots.join("flipped-states.png").exists());
}

#[test]
fn swapped_chunks_are_read_in_time_order_or_reported_out_of_order() {
    let dir = TempDir::new("salvage-swap");
    let log = small_log(&dir.0);
    let original = std::fs::read(&log).unwrap();
    let (all, _) = samples_read(&log);
    let chunks = chunks_by_the_mcap_crate(&original);
    let with_samples: Vec<_> = chunks.iter().filter(|c| c.1.is_some()).collect();
    // Two neighbouring chunks (with their message indexes) change places.
    let (a, b) = (&with_samples[1].0, &with_samples[2].0);
    let span = |c: &mcap::records::ChunkIndex| {
        c.chunk_start_offset as usize
            ..(c.chunk_start_offset + c.chunk_length + c.message_index_length) as usize
    };
    let (ra, rb) = (span(a), span(b));
    assert_eq!(ra.end, rb.start);
    let mut swapped = original[..ra.start].to_vec();
    swapped.extend_from_slice(&original[rb.clone()]);
    swapped.extend_from_slice(&original[ra.clone()]);
    swapped.extend_from_slice(&original[rb.end..]);
    let path = dir.0.join("swapped.mcap");
    std::fs::write(&path, &swapped).unwrap();

    // The chunk headers' times put them back: every sample, in order,
    // and a warning that the file stores them out of order.
    let (samples, salvage) = samples_read(&path);
    assert_eq!(samples, all);
    assert!(salvage.is_clean(), "{salvage:?}");
    assert_eq!(salvage.reordered.len(), 1, "{salvage:?}");
    let out = tether(&["inspect"], &[&path]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("out of time order"));
    // Read in time order, the log replays bit for bit.
    let out = tether(&["replay"], &[&path]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // With the headers' last times equal too, only the samples tell:
    // reported. (message_end_time follows the opcode, the length and
    // message_start_time.)
    let mut blind = swapped.clone();
    for start in [ra.start, ra.start + rb.len()] {
        blind[start + 17..start + 25].copy_from_slice(&b.message_end_time.to_le_bytes());
    }
    let path = dir.0.join("blind.mcap");
    std::fs::write(&path, &blind).unwrap();
    let (_, salvage) = samples_read(&path);
    assert_eq!(salvage.out_of_order.len(), 1, "{salvage:?}");
    let (first, last) = with_samples[1].1.unwrap();
    assert_eq!(
        (
            salvage.out_of_order[0].first_sample,
            salvage.out_of_order[0].last_sample
        ),
        (first, last)
    );
    // Every tool says so and exits non-zero: none counts the swapped
    // samples as lost.
    every_tool_says(&path, &dir.0, "CHUNK OUT OF ORDER");
}

#[test]
fn damaged_metadata_and_attachments_are_named_and_bytes_after_the_footer_reported() {
    let dir = TempDir::new("salvage-meta");
    let log = small_log(&dir.0);
    let original = std::fs::read(&log).unwrap();
    // The metadata record that holds the plan, as the summary indexes it.
    let run = summary_metadata_offset(&original, "run");
    let plan_key = find(&original[run..], b"trim_speed_m_per_s").unwrap() + run;
    let mut damaged = original.clone();
    damaged[plan_key + 30] ^= 0x01;
    let path = dir.0.join("meta.mcap");
    std::fs::write(&path, &damaged).unwrap();
    let read = read_log(&path).unwrap();
    assert_eq!(read.damaged_records.len(), 1, "{:?}", read.damaged_records);
    assert_eq!(read.damaged_records[0].offset, run as u64);
    assert!(
        read.meta("run", "plan").is_none(),
        "a damaged plan was used"
    );
    let out = tether(&["inspect"], &[&path]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("metadata \"run\""));

    // An attachment: MCAP's own CRC-32 over it.
    let config = find(&original, b"[balance]").expect("the config attachment");
    let mut damaged = original.clone();
    damaged[config + 1] ^= 0x04;
    std::fs::write(&path, &damaged).unwrap();
    let read = read_log(&path).unwrap();
    assert!(read.attachment("rig-config.toml").is_none());
    assert_eq!(read.damaged_records.len(), 1, "{:?}", read.damaged_records);
    assert!(!tether(&["inspect"], &[&path]).status.success());

    // Bytes after the footer: said, not ignored; the log itself is whole.
    let mut longer = original.clone();
    longer.extend_from_slice(b"appended by something else");
    std::fs::write(&path, &longer).unwrap();
    let read = read_log(&path).unwrap();
    assert_eq!(
        read.after_footer,
        vec![(path.clone(), original.len() as u64, 26)]
    );
    let out = tether(&["inspect"], &[&path]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("AFTER THE FOOTER: 26 bytes"));
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// The offset of the metadata record `name`, from the summary's metadata
/// index (read by the `mcap` crate).
fn summary_metadata_offset(bytes: &[u8], name: &str) -> usize {
    let footer = mcap::read::footer(bytes).unwrap();
    let mut at = footer.summary_start as usize;
    let end = bytes.len() - 8 - 9 - 20;
    while at < end {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        let body = &bytes[at + 9..at + 9 + len];
        if let Ok(mcap::records::Record::MetadataIndex(m)) = mcap::read::parse_record(op, body)
            && m.name == name
        {
            return m.offset as usize;
        }
        at += 9 + len;
    }
    panic!("no metadata index for {name}");
}

#[test]
fn plot_warns_of_a_cut_log() {
    let dir = TempDir::new("plot-cut");
    let log = small_log(&dir.0);
    let mut bytes = std::fs::read(&log).unwrap();
    bytes.truncate(bytes.len() * 2 / 3);
    let path = dir.0.join("cut.mcap");
    std::fs::write(&path, &bytes).unwrap();
    assert!(read_log(&path).unwrap().warnings()[0].starts_with("TRUNCATED"));
    let out = tether(&["plot", "--out-dir", dir.0.to_str().unwrap()], &[&path]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("TRUNCATED"));
}
