//! Decode throughput of the wire protocol, medians of repeated passes in
//! one process: `cargo bench --bench decode`.

use std::hint::black_box;
use std::time::Instant;

use firmware_proto::can::{
    ClassicReassembler, decode_fd_sample, encode_classic_sample, encode_fd_sample,
};
use firmware_proto::serial::{FrameDecoder, MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceSample, Message, SampleStatus};
use tether_rig::balance::SerialSampleDecoder;

const FRAMES: usize = 100_000;

fn sample(k: u32) -> BalanceSample {
    let c = k as i32;
    BalanceSample {
        sequence: k,
        device_time_us: 100 * u64::from(k),
        counts: [
            3_000_000 + c % 1000,
            -(c % 5000),
            1_200_000,
            -800_000 + c % 77,
            40_000,
            -c % 3_000_000,
        ],
        status: SampleStatus::default(),
    }
}

fn median_rate(items: usize, mut pass: impl FnMut()) -> f64 {
    let mut rates: Vec<f64> = (0..15)
        .map(|_| {
            let start = Instant::now();
            pass();
            items as f64 / start.elapsed().as_secs_f64()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    rates[rates.len() / 2]
}

fn main() {
    let mut stream = Vec::new();
    let mut frame = [0u8; MAX_FRAME_LEN];
    for k in 0..FRAMES as u32 {
        let n = encode_frame(&Message::BalanceSample(sample(k)), &mut frame).unwrap();
        stream.extend_from_slice(&frame[..n]);
    }
    let fd: Vec<[u8; 24]> = (0..FRAMES as u32)
        .map(|k| encode_fd_sample(&sample(k)).unwrap())
        .collect();
    let classic: Vec<[[u8; 8]; 3]> = (0..FRAMES as u32)
        .map(|k| encode_classic_sample(&sample(k)).unwrap())
        .collect();

    let serial_core = median_rate(FRAMES, || {
        let mut d = FrameDecoder::new();
        for b in &stream {
            black_box(d.push(*b));
        }
    });
    let serial_host = median_rate(FRAMES, || {
        let mut d = SerialSampleDecoder::new();
        d.feed(
            &stream,
            0,
            |s, _| {
                black_box(s);
            },
            |_| {},
        );
    });
    let fd_rate = median_rate(FRAMES, || {
        for f in &fd {
            black_box(decode_fd_sample(black_box(f), 10_000).unwrap());
        }
    });
    let classic_rate = median_rate(FRAMES, || {
        let mut r = ClassicReassembler::new();
        for parts in &classic {
            for (p, data) in parts.iter().enumerate() {
                black_box(r.push(p as u8, data));
            }
        }
    });
    let bytes_per_frame = stream.len() as f64 / FRAMES as f64;
    println!("wire decode throughput, median of 15 passes over {FRAMES} balance samples");
    println!(
        "  serial frames (COBS + CRC-32C + postcard), core decoder: {:>6.2} M frames/s ({:.0} MB/s, {bytes_per_frame:.1} B/frame)",
        serial_core / 1e6,
        serial_core * bytes_per_frame / 1e6
    );
    println!(
        "  serial, host decoder with loss accounting:             {:>6.2} M frames/s",
        serial_host / 1e6
    );
    println!(
        "  CAN FD sample frames:                                  {:>6.2} M frames/s",
        fd_rate / 1e6
    );
    println!(
        "  classic CAN samples (3 frames each, reassembled):      {:>6.2} M samples/s ({:.2} M frames/s)",
        classic_rate / 1e6,
        3.0 * classic_rate / 1e6
    );
    println!("  (10 kHz needs 0.01 M samples/s)");
}
