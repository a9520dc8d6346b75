//! The real serial driver reading a real pseudo-terminal: the balance
//! side writes framed samples into the pty master, the driver opens the
//! slave path as it would a USB-CDC device.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceCommand, BalanceSample, Message, SampleStatus};
use serialport::{SerialPort, TTYPort};
use tether_rig::balance::{BalanceError, BalanceSource, SerialBalance};

fn frame(sequence: u32, device_time_us: u64) -> Vec<u8> {
    let sample = BalanceSample {
        sequence,
        device_time_us,
        counts: [sequence as i32, -7, 1 << 20, -(1 << 22), 0, 12_345],
        status: SampleStatus::default(),
    };
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(&Message::BalanceSample(sample), &mut buf).unwrap();
    buf[..n].to_vec()
}

/// A child spawned by one test inherits the pty descriptors another test
/// holds open (the pty crate does not set close-on-exec), which would keep
/// a "vanished" device alive: the tests here run one at a time.
static PTY_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn percentile(sorted: &[u64], p: f64) -> u64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// `tether mock-balance --serial` in its own process, the real driver in
/// this one: 10 kHz for `TETHER_PTY_SECONDS` (2 s by default; `.ci/run`
/// runs 60 s), started by the host's command, every sample accounted for.
#[test]
fn ten_khz_from_a_separate_mock_process_arrives_without_gaps() {
    let _serial = PTY_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let seconds: u32 = std::env::var("TETHER_PTY_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let total = 10_000 * seconds;
    let mut mock = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "mock-balance",
            "--serial",
            "--rate",
            "10000",
            "--duration",
            &seconds.to_string(),
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start tether mock-balance");
    let mut lines = BufReader::new(mock.stdout.take().unwrap()).lines();
    let announced = lines.next().unwrap().unwrap();
    let path = announced
        .strip_prefix("serial: ")
        .expect("the mock announces its pty")
        .to_string();
    let platform = lines.next().unwrap().unwrap();
    assert!(platform.starts_with("platform: /dev/pts/"), "{platform}");
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::RequestIdentity))
        .unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    let mut next = 0u32;
    let mut latency_ns = Vec::with_capacity(total as usize);
    let deadline = Instant::now() + Duration::from_secs(u64::from(seconds) * 3 + 20);
    while next < total && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(100), &mut |s, _| {
                assert_eq!(s.sample.sequence, next);
                latency_ns.push(
                    s.host_receive_ns
                        .saturating_sub(s.sample.device_time_us * 1000),
                );
                next += 1;
            })
            .unwrap();
    }
    let stats = *balance.stats();
    let report = lines.next().and_then(Result::ok).unwrap_or_default();
    assert!(mock.wait().unwrap().success());
    assert_eq!(next, total, "{stats:?}");
    assert_eq!(
        (
            stats.gaps,
            stats.missing_samples,
            stats.rejected_frames(),
            stats.duplicates
        ),
        (0, 0, 0, 0)
    );
    let identity = balance
        .identity()
        .expect("the mock answered RequestIdentity");
    assert_eq!(identity.sample_rate_hz, 10_000);
    latency_ns.sort_unstable();
    println!(
        "pty from a separate process, 10 kHz x {seconds} s: {total} samples, 0 gaps; sample-to-decode latency \
         p50 {} us, p99 {} us, p99.9 {} us, max {} us; late (>2 ms over best) {}; mock: {report}",
        percentile(&latency_ns, 0.5) / 1000,
        percentile(&latency_ns, 0.99) / 1000,
        percentile(&latency_ns, 0.999) / 1000,
        latency_ns.last().unwrap() / 1000,
        stats.late
    );
}

#[test]
fn a_vanished_device_is_an_error_not_a_panic() {
    let _serial = PTY_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let (mut master, slave) = TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    let mut balance = SerialBalance::open(&path, 115_200).unwrap();
    master.write_all(&frame(0, 0)).unwrap();
    let mut got = 0;
    for _ in 0..20 {
        got += balance
            .poll(Duration::from_millis(20), &mut |_, _| {})
            .unwrap();
        if got == 1 {
            break;
        }
    }
    assert_eq!(got, 1);
    drop(master);
    drop(slave);
    let mut outcome = Ok(0);
    for _ in 0..50 {
        outcome = balance.poll(Duration::from_millis(20), &mut |_, _| {});
        if outcome.is_err() {
            break;
        }
    }
    match outcome {
        Err(BalanceError::Disconnected { path: p }) => assert_eq!(p, path),
        other => panic!("expected a disconnect, got {other:?}"),
    }
    match SerialBalance::open("/dev/nonexistent-balance", 115_200) {
        Err(e) => assert!(e.to_string().contains("/dev/nonexistent-balance"), "{e}"),
        Ok(_) => panic!("opened a device that does not exist"),
    }
}

/// A device that goes away and comes back under the same (symlinked) name,
/// as USB serial devices do under `/dev/serial/by-id`: the driver reports
/// the disconnect, reconnects, and counts the samples it missed as a gap.
#[test]
fn a_device_that_comes_back_is_reconnected_and_the_gap_counted() {
    let _serial = PTY_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let dir = common::fresh_dir("reconnect");
    let link = dir.join("balance");
    let plug = |first: u32, count: u32| {
        let (mut master, slave) = TTYPort::pair().unwrap();
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink(slave.name().unwrap(), &link).unwrap();
        std::thread::spawn(move || {
            // Time for the host to (re)open the port first, even on a
            // loaded machine: opening a port flushes its input.
            std::thread::sleep(Duration::from_millis(300));
            for k in first..first + count {
                master.write_all(&frame(k, u64::from(k) * 100)).unwrap();
            }
            std::thread::sleep(Duration::from_millis(300));
            drop(slave);
            drop(master);
        })
    };
    let path = link.to_str().unwrap().to_string();
    let first_device = plug(0, 100);
    let mut balance = SerialBalance::open(&path, 115_200).unwrap();
    let mut got = Vec::new();
    let disconnected = loop {
        match balance.poll(Duration::from_millis(20), &mut |s, _| {
            got.push(s.sample.sequence)
        }) {
            Ok(_) => continue,
            Err(BalanceError::Disconnected { .. }) => break true,
            Err(e) => panic!("{e}"),
        }
    };
    first_device.join().unwrap();
    assert!(disconnected && got.len() == 100);
    // Gone: reconnecting fails, with the path in the error.
    let _ = std::fs::remove_file(&link);
    let err = balance
        .reconnect(2, Duration::from_millis(10))
        .unwrap_err()
        .to_string();
    assert!(err.contains(&path), "{err}");
    // Back, having sampled on while away: 100..150 were never sent to us.
    let second_device = plug(150, 50);
    balance.reconnect(10, Duration::from_millis(20)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while got.len() < 150 && Instant::now() < deadline {
        let _ = balance.poll(Duration::from_millis(20), &mut |s, _| {
            got.push(s.sample.sequence)
        });
    }
    second_device.join().unwrap();
    assert_eq!(got.len(), 150);
    assert_eq!(got[100], 150);
    let stats = balance.stats();
    assert_eq!((stats.gaps, stats.missing_samples), (1, 50));
    let _ = std::fs::remove_dir_all(&dir);
}
