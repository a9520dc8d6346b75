//! The log's speed and size: `cargo bench --bench log`.
//!
//! - writer throughput on one core: the mcap crate alone with 64-byte
//!   messages (the reference figure), and tether's writer thread with real
//!   sample records from the simulated rig, side by side;
//! - file size per minute at the full 10 kHz rate;
//! - replay speed: a 10-minute 10 kHz log verified bit for bit, as a
//!   multiple of real time, for an LZ4 log and a zstd one side by side;
//! - `tether inspect` and `tether export` the same way, as a user runs
//!   them (reading the file included).
//!
//! Medians of repeated passes in one process; the machine is shared, so
//! the spread is printed too.

use std::time::Instant;

use tether_rig::control::LogRecord;
use tether_rig::log::{LogHeader, LogOptions, LogWriter, read_log};

#[path = "common.rs"]
mod common;
use common::sample_records;

const RATE: f64 = 10_000.0;

fn median_and_spread(mut values: Vec<f64>) -> (f64, f64, f64) {
    values.sort_by(f64::total_cmp);
    (
        values[values.len() / 2],
        values[0],
        values[values.len() - 1],
    )
}

fn mcap_crate_alone(messages: u64, path: &std::path::Path) -> f64 {
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .compression_threads(0)
        .create(std::io::BufWriter::new(
            std::fs::File::create(path).unwrap(),
        ))
        .unwrap();
    let schema = writer.add_schema("bench", "protobuf", b"").unwrap();
    let channel = writer
        .add_channel(schema, "/bench", "protobuf", &Default::default())
        .unwrap();
    let mut payload = [0u8; 64];
    let start = Instant::now();
    for i in 0..messages {
        payload[..8].copy_from_slice(&i.to_le_bytes());
        payload[8..16].copy_from_slice(&(i as f64).sin().to_le_bytes());
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: i * 100_000,
                    publish_time: i * 100_000,
                },
                &payload,
            )
            .unwrap();
    }
    writer.finish().unwrap();
    messages as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    // The bench's own scratch folder, emptied first: the writer never
    // overwrites a log, so an earlier pass's files would refuse this one.
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("bench-log");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();

    // 1. Writer throughput, side by side.
    let crate_rates: Vec<f64> = (0..5)
        .map(|_| mcap_crate_alone(1_000_000, &dir.join("crate.mcap")))
        .collect();
    let (crate_median, lo, hi) = median_and_spread(crate_rates);
    println!(
        "mcap crate alone, 64-byte messages, LZ4 on one thread: median {:.2} M msg/s (range {:.2}..{:.2})",
        crate_median / 1e6,
        lo / 1e6,
        hi / 1e6
    );
    let minute = 600_000;
    let records = sample_records(minute);
    let mut rates = Vec::new();
    let mut messages_per_sample = 0.0;
    let mut bytes = 0;
    for _ in 0..3 {
        let header = LogHeader {
            sample_rate_hz: RATE as u32,
            ..LogHeader::default()
        };
        let path = dir.join("writer.mcap");
        let _ = std::fs::remove_file(&path);
        let (writer, mut sink) =
            LogWriter::start(&path, header, LogOptions::default(), None).unwrap();
        sink.wait_when_full(true);
        let start = Instant::now();
        for record in &records {
            sink.push(LogRecord::Sample(*record)).unwrap();
        }
        let report = writer.finish(sink);
        let seconds = start.elapsed().as_secs_f64();
        assert!(report.error.is_none());
        rates.push(report.messages as f64 / seconds);
        messages_per_sample = report.messages as f64 / records.len() as f64;
        bytes = report.bytes;
    }
    let (writer_median, lo, hi) = median_and_spread(rates);
    println!(
        "tether writer thread, real sample records ({messages_per_sample:.2} messages a sample): median {:.2} M msg/s (range {:.2}..{:.2}), {:.0} k samples/s = {:.1}x the 10 kHz rate; {:.2}x the crate alone",
        writer_median / 1e6,
        lo / 1e6,
        hi / 1e6,
        writer_median / messages_per_sample / 1e3,
        writer_median / messages_per_sample / RATE,
        writer_median / crate_median
    );
    // 2. Size: that minute at 10 kHz.
    println!(
        "file size: {:.1} MB per minute at 10 kHz ({:.0} bytes a sample)",
        bytes as f64 / 1e6,
        bytes as f64 / minute as f64
    );

    // 3. Replay: ten minutes at 10 kHz through `tether run`, then verified,
    // once for each compression. Made afresh each time: a log of an older
    // schema would not decode.
    for compression in ["lz4", "zstd"] {
        let name = format!("ten-minutes-{compression}");
        let log = dir.join(format!("{name}.mcap"));
        run_sim(&dir, &name, 600, compression);
        let start = Instant::now();
        let contents = read_log(&log).unwrap();
        let read_s = start.elapsed().as_secs_f64();
        let mut times = Vec::new();
        let mut samples = 0;
        for _ in 0..3 {
            let start = Instant::now();
            let report = tether_rig::run::replay::verify(&contents, |_| {}).unwrap();
            times.push(start.elapsed().as_secs_f64());
            samples = report.samples;
        }
        let (median, lo, hi) = median_and_spread(times);
        let real_time = samples as f64 / RATE;
        println!(
            "replay verify, {compression} log, {:.0} s at 10 kHz ({samples} samples, {:.0} MB): median {median:.2} s (range {lo:.2}..{hi:.2}) = {:.0}x real time, {:.0} ns a sample; reading the file {read_s:.2} s more",
            real_time,
            contents.bytes as f64 / 1e6,
            real_time / median,
            median / samples as f64 * 1e9
        );
        drop(contents);
        // `tether inspect` as a user runs it: reading included.
        let (median, lo, hi) = median_and_spread(
            (0..3)
                .map(|_| {
                    timed(
                        std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
                            .arg("inspect")
                            .arg(&log),
                    )
                })
                .collect(),
        );
        println!(
            "tether inspect, {compression} log of {real_time:.0} s: median {median:.2} s (range {lo:.2}..{hi:.2}) = {:.0}x real time",
            real_time / median
        );
        std::fs::remove_file(&log).unwrap();
    }

    // 4. Export: one minute to CSV (ten would be gigabytes of text).
    let name = "one-minute";
    run_sim(&dir, name, 60, "lz4");
    let log = dir.join(format!("{name}.mcap"));
    let mut times = Vec::new();
    for pass in 0..3 {
        let csv = dir.join(format!("csv-{pass}"));
        times.push(timed(
            std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
                .arg("export")
                .arg("--csv")
                .arg(&csv)
                .arg(&log),
        ));
        std::fs::remove_dir_all(&csv).unwrap();
    }
    let (median, lo, hi) = median_and_spread(times);
    println!(
        "tether export --csv, lz4 log of 60 s: median {median:.2} s (range {lo:.2}..{hi:.2}) = {:.0}x real time",
        60.0 / median
    );
}

/// `tether run` on the simulated rig, as fast as it computes.
fn run_sim(dir: &std::path::Path, name: &str, seconds: u32, compression: &str) {
    timed(
        std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--as-fast-as-possible", "--config"])
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/rig-config/sim-ideal.toml"
            ))
            .args(["--trials", "1000000", "--log-compression", compression])
            .args(["--duration", &seconds.to_string(), "--name", name])
            .arg("--out-dir")
            .arg(dir),
    );
}

/// Wall time of a command that must succeed, in seconds.
fn timed(command: &mut std::process::Command) -> f64 {
    let start = Instant::now();
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    start.elapsed().as_secs_f64()
}
