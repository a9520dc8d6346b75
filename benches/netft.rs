//! The RDT path's costs: the decoder's throughput against the serial
//! decoder's on the same samples (side by side, one run), and the latency
//! from a box's send to the sample's delivery to the loop, over a real UDP
//! socket on loopback at 7 kHz with the driver's poll as the loop uses it.
//! `cargo bench --bench netft [-- SECONDS]`.

mod common;

use std::net::UdpSocket;
use std::time::Duration;

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceSample, Message, SampleStatus};
use tether_rig::balance::{
    BalanceSource, RDT_RECORD_LEN, RdtBalance, RdtDecoder, RdtRecord, RdtSocketOptions,
    SerialSampleDecoder,
};
use tether_rig::clock::monotonic_ns;

const SAMPLES: u32 = 200_000;

fn throughput() {
    let records: Vec<[u8; RDT_RECORD_LEN]> = (0..SAMPLES)
        .map(|k| {
            RdtRecord {
                rdt_sequence: k + 1,
                ft_sequence: k,
                status: 0,
                counts: [k as i32, 2, 3, 4, 5, 6],
            }
            .encode()
        })
        .collect();
    let buffered: Vec<Vec<u8>> = records.chunks(10).map(|c| c.concat()).collect();
    let mut serial = Vec::new();
    for k in 0..SAMPLES {
        let sample = BalanceSample {
            sequence: k,
            device_time_us: u64::from(k) * 100,
            counts: [k as i32, 2, 3, 4, 5, 6],
            status: SampleStatus::default(),
        };
        let mut frame = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&Message::BalanceSample(sample), &mut frame).unwrap();
        serial.extend_from_slice(&frame[..n]);
    }
    let mut check = 0u64;
    let one = common::median_seconds(7, || {
        let mut d = RdtDecoder::new(7000, 1);
        for r in &records {
            d.feed(r, 0, |s, _| check += u64::from(s.sample.sequence & 1));
        }
    });
    let ten = common::median_seconds(7, || {
        let mut d = RdtDecoder::new(7000, 1);
        for r in &buffered {
            d.feed(r, 0, |s, _| check += u64::from(s.sample.sequence & 1));
        }
    });
    let cobs = common::median_seconds(7, || {
        let mut d = SerialSampleDecoder::new();
        d.feed(
            &serial,
            0,
            |s, _| check += u64::from(s.sample.sequence & 1),
            |_| {},
        );
    });
    let rate = |t: f64| f64::from(SAMPLES) / t / 1e6;
    println!("decode, {SAMPLES} samples, median of 7 (check {check}):");
    println!(
        "  RDT, 1 record a datagram    {:>7.1} M samples/s ({:.1} ns a sample)",
        rate(one),
        one / f64::from(SAMPLES) * 1e9
    );
    println!(
        "  RDT, 10 records a datagram  {:>7.1} M samples/s ({:.1} ns a sample)",
        rate(ten),
        ten / f64::from(SAMPLES) * 1e9
    );
    println!(
        "  serial COBS+CRC frames      {:>7.1} M samples/s ({:.1} ns a sample)",
        rate(cobs),
        cobs / f64::from(SAMPLES) * 1e9
    );
    println!(
        "  RDT (1 a datagram) / serial: {:.2}x the throughput",
        cobs / one
    );
}

fn latency(seconds: f64) {
    let device = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut balance = RdtBalance::open(
        device.local_addr().unwrap(),
        7000,
        1,
        RdtSocketOptions::default(),
    )
    .unwrap();
    let host = balance.local_address().unwrap();
    let count = (seconds * 7000.0) as u32;
    let sender = std::thread::spawn(move || {
        let period = 1_000_000_000 / 7000;
        let start = monotonic_ns();
        for k in 0..count {
            tether_rig::clock::sleep_until_ns(start + u64::from(k) * period);
            // The send instant rides in Fx/Fy (low and high halves).
            let now = monotonic_ns();
            let record = RdtRecord {
                rdt_sequence: k + 1,
                ft_sequence: k,
                status: 0,
                counts: [now as u32 as i32, (now >> 32) as i32, 0, 0, 0, 0],
            };
            device.send_to(&record.encode(), host).unwrap();
        }
    });
    let mut latency_ns = Vec::with_capacity(count as usize);
    let deadline = std::time::Instant::now() + Duration::from_secs_f64(seconds + 5.0);
    while (latency_ns.len() as u32) < count && std::time::Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(10), &mut |s, _| {
                let sent = u64::from(s.sample.counts[0] as u32)
                    | (u64::from(s.sample.counts[1] as u32) << 32);
                latency_ns.push(monotonic_ns().saturating_sub(sent));
            })
            .unwrap();
    }
    sender.join().unwrap();
    latency_ns.sort_unstable();
    let p = |q: f64| latency_ns[((latency_ns.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
    let stats = balance.stats();
    println!(
        "send to delivery over loopback UDP at 7 kHz, {seconds} s: {} of {count} samples, gaps {}: p50 {:.1} us  p99 {:.1} us  p99.9 {:.1} us  max {:.1} us (SO_RCVBUF granted {} bytes)",
        latency_ns.len(),
        stats.gaps,
        p(0.5),
        p(0.99),
        p(0.999),
        p(1.0),
        balance.granted_receive_buffer()
    );
}

fn main() {
    let seconds: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(5.0);
    throughput();
    latency(seconds);
}
