//! The real serial driver reading a real pseudo-terminal: the balance
//! side writes framed samples into the pty master, the driver opens the
//! slave path as it would a USB-CDC device.

use std::io::Write;
use std::time::{Duration, Instant};

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceSample, Message, SampleStatus};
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

fn percentile(sorted: &[u64], p: f64) -> u64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn ten_khz_stream_over_a_pty_arrives_without_gaps() {
    const SAMPLES: u32 = 20_000; // 2 s at 10 kHz
    let (mut master, slave) = TTYPort::pair().expect("open a pty pair");
    let path = slave.name().expect("pty slave path");
    let epoch = Instant::now();
    let mut balance = SerialBalance::open(&path, 3_000_000, epoch).unwrap();
    let writer = std::thread::spawn(move || {
        // Paced by the sample clock: sample k is due at k × 100 µs.
        for k in 0..SAMPLES {
            let due = Duration::from_micros(100 * u64::from(k));
            if let Some(wait) = due.checked_sub(epoch.elapsed()) {
                std::thread::sleep(wait);
            }
            let now_us = epoch.elapsed().as_micros() as u64;
            master.write_all(&frame(k, now_us)).unwrap();
        }
        master.flush().unwrap();
        std::thread::sleep(Duration::from_millis(200));
        drop(slave);
        master
    });
    let mut sequences = Vec::with_capacity(SAMPLES as usize);
    let mut latency_ns = Vec::with_capacity(SAMPLES as usize);
    let deadline = Instant::now() + Duration::from_secs(30);
    while sequences.len() < SAMPLES as usize && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(50), &mut |s, _| {
                sequences.push(s.sample.sequence);
                latency_ns.push(
                    s.host_receive_ns
                        .saturating_sub(s.sample.device_time_us * 1000),
                );
            })
            .unwrap();
    }
    let _master = writer.join().unwrap();
    let stats = *balance.stats();
    assert_eq!(sequences.len(), SAMPLES as usize, "{stats:?}");
    assert!(sequences.iter().enumerate().all(|(i, s)| *s == i as u32));
    assert_eq!(
        (
            stats.gaps,
            stats.missing_samples,
            stats.rejected_frames(),
            stats.duplicates
        ),
        (0, 0, 0, 0)
    );
    latency_ns.sort_unstable();
    println!(
        "pty, 10 kHz x {SAMPLES}: write-to-decode latency p50 {} us, p99 {} us, max {} us; {} bytes, 0 gaps",
        percentile(&latency_ns, 0.5) / 1000,
        percentile(&latency_ns, 0.99) / 1000,
        latency_ns.last().unwrap() / 1000,
        stats.bytes
    );
}

#[test]
fn a_vanished_device_is_an_error_not_a_panic() {
    let (mut master, slave) = TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    let mut balance = SerialBalance::open(&path, 115_200, Instant::now()).unwrap();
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
    match SerialBalance::open("/dev/nonexistent-balance", 115_200, Instant::now()) {
        Err(e) => assert!(e.to_string().contains("/dev/nonexistent-balance"), "{e}"),
        Ok(_) => panic!("opened a device that does not exist"),
    }
}
