//! Blocking port reads in the loop thread against tokio-serial's async
//! reads, side by side on the same machine: a `tether mock-balance`
//! process streams 10 kHz over a pty to each in turn, and the latency from
//! the sample instant to its decode is measured on the shared monotonic
//! clock. `cargo bench --bench serial_latency [-- SECONDS]`.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceCommand, Message};
use tether_rig::balance::{BalanceSource, SerialBalance, SerialSampleDecoder};
use tether_rig::clock::monotonic_ns;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

fn start_mock(seconds: u32) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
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
    let mut line = String::new();
    BufReader::new(child.stdout.as_mut().unwrap())
        .read_line(&mut line)
        .unwrap();
    let path = line
        .trim()
        .strip_prefix("serial: ")
        .expect("pty path")
        .to_string();
    (child, path)
}

fn start_frame() -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(
        &Message::BalanceCommand(BalanceCommand::StartStream),
        &mut buf,
    )
    .unwrap();
    buf[..n].to_vec()
}

fn report(name: &str, mut latency_ns: Vec<u64>, expected: usize, gaps: u64) {
    latency_ns.sort_unstable();
    let p = |q: f64| latency_ns[((latency_ns.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
    println!(
        "  {name:<28} {:>7} samples ({expected} sent), gaps {gaps}: p50 {:>6.1} us  p99 {:>7.1} us  p99.9 {:>7.1} us  max {:>8.1} us",
        latency_ns.len(),
        p(0.5),
        p(0.99),
        p(0.999),
        p(1.0)
    );
}

fn blocking(seconds: u32) {
    let (mut child, path) = start_mock(seconds);
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    let total = 10_000 * seconds as usize;
    let mut latency = Vec::with_capacity(total);
    while latency.len() < total {
        match balance.poll(Duration::from_millis(200), &mut |s, _| {
            latency.push(
                s.host_receive_ns
                    .saturating_sub(s.sample.device_time_us * 1000),
            )
        }) {
            Ok(_) => {}
            Err(_) => break,
        }
    }
    let gaps = balance.stats().missing_samples;
    child.wait().unwrap();
    report("blocking read (loop thread)", latency, total, gaps);
}

fn asynchronous(seconds: u32) {
    let (mut child, path) = start_mock(seconds);
    let total = 10_000 * seconds as usize;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (latency, gaps) = runtime.block_on(async {
        let mut port =
            tokio_serial::SerialStream::open(&tokio_serial::new(&path, 3_000_000)).unwrap();
        port.write_all(&start_frame()).await.unwrap();
        let mut decoder = SerialSampleDecoder::new();
        let mut latency = Vec::with_capacity(total);
        let mut buf = [0u8; 4096];
        while latency.len() < total {
            let n = match tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf)).await {
                Ok(Ok(n)) if n > 0 => n,
                _ => break,
            };
            let now = monotonic_ns();
            decoder.feed(
                &buf[..n],
                now,
                |s, _| latency.push(now.saturating_sub(s.sample.device_time_us * 1000)),
                |_| {},
            );
        }
        (latency, decoder.stats().missing_samples)
    });
    child.wait().unwrap();
    report("tokio-serial (current thread)", latency, total, gaps);
}

fn main() {
    let seconds: u32 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(10);
    println!(
        "serial sample-to-decode latency over a pty, 10 kHz for {seconds} s each, mock in its own process"
    );
    blocking(seconds);
    asynchronous(seconds);
    blocking(seconds);
    asynchronous(seconds);
}
