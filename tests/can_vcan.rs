//! The real SocketCAN path on a vcan interface. This kernel has no
//! SocketCAN, so these tests are ignored in the plain suite and `.ci/run`
//! runs them inside a small VM: `tests/vcan/run.sh` (see its README). On a
//! machine with vcan0 they run natively with `-- --ignored`.

mod common;

use std::time::{Duration, Instant};

use tether_rig::clock::{monotonic_ns, sleep_until_ns};

use firmware_proto::can::BusTiming;
use firmware_proto::{BalanceSample, SampleStatus};
use socketcan::{EmbeddedFrame, Socket, SocketOptions};
use tether_rig::balance::{BalanceSource, CanBalance, CanLayout, CanSampleWriter};

const INTERFACE: &str = "vcan0";

fn sample(sequence: u32) -> BalanceSample {
    let c = sequence as i32;
    BalanceSample {
        sequence,
        device_time_us: 0,
        counts: [c % 8_000_000, -(c % 77), 1 << 22, -(1 << 23), 0, 4242],
        status: SampleStatus(sequence.is_multiple_of(3) as u8),
    }
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Streams `seconds` of samples at `rate_hz` through the layout and
/// checks that every one arrives, in order and intact.
fn stream(layout: CanLayout, timing: BusTiming, rate_hz: u32, max_load: f64, seconds: u32) {
    let total = rate_hz * seconds;
    let mut balance =
        CanBalance::open(INTERFACE, layout, timing, rate_hz, max_load).expect("open vcan0");
    let start_ns = monotonic_ns() + 50_000_000;
    let started = Instant::now();
    let writer = CanSampleWriter::open(INTERFACE, layout).unwrap();
    let sender = std::thread::spawn(move || {
        let period_ns = 1_000_000_000 / u64::from(rate_hz);
        for k in 0..total {
            sleep_until_ns(start_ns + period_ns * u64::from(k));
            writer.send(&sample(k)).unwrap();
        }
    });
    let mut received = 0u32;
    let mut latency_ns = Vec::with_capacity(total as usize);
    let period_ns = 1_000_000_000 / u64::from(rate_hz);
    let deadline = Instant::now() + Duration::from_secs(u64::from(seconds) * 10 + 30);
    while received < total && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(100), &mut |s, _| {
                let expected = sample(received);
                assert_eq!(s.sample.sequence, received);
                assert_eq!(
                    (s.sample.counts, s.sample.status),
                    (expected.counts, expected.status)
                );
                latency_ns.push(
                    s.host_receive_ns
                        .saturating_sub(start_ns + period_ns * u64::from(received)),
                );
                received += 1;
            })
            .unwrap();
    }
    sender.join().unwrap();
    let stats = *balance.stats();
    let elapsed = started.elapsed().as_secs_f64();
    assert_eq!(received, total, "{stats:?}");
    assert_eq!(
        (
            stats.gaps,
            stats.missing_samples,
            stats.framing_errors,
            balance.incomplete_samples()
        ),
        (0, 0, 0, 0)
    );
    latency_ns.sort_unstable();
    println!(
        "{layout:?} at {rate_hz} Hz for {seconds} s: {total} samples, 0 gaps, in {elapsed:.1} s; \
         send-schedule-to-decode latency p50 {} us, p99 {} us, max {} us; bus errors {}",
        percentile(&latency_ns, 0.5) / 1000,
        percentile(&latency_ns, 0.99) / 1000,
        latency_ns.last().unwrap() / 1000,
        stats.bus_errors
    );
}

#[test]
#[ignore = "needs vcan0: run through tests/vcan/run.sh"]
fn can_fd_carries_10_khz_for_10_s_without_gaps() {
    let fd = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(8_000_000),
    };
    stream(CanLayout::Fd, fd, 10_000, 0.9, 10);
}

#[test]
#[ignore = "needs vcan0: run through tests/vcan/run.sh"]
fn classic_can_carries_its_highest_rate_for_10_s_without_gaps() {
    // 3 frames x 135 bits = 405 us a sample at 1 Mbit/s: at most 2469 Hz.
    let classic = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: None,
    };
    stream(CanLayout::Classic, classic, 2469, 1.0, 10);
}

#[test]
fn a_rate_the_bus_cannot_carry_is_refused_before_opening() {
    let classic = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: None,
    };
    let err = match CanBalance::open(INTERFACE, CanLayout::Classic, classic, 10_000, 1.0) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("10 kHz over classic CAN at 1 Mbit/s was accepted"),
    };
    for part in [
        "10000 Hz",
        "3 frame(s) of 135 bits at 1000000 bit/s",
        "405.0 us",
        "405%",
        "2469 Hz",
    ] {
        assert!(err.contains(part), "{err}\nmissing {part:?}");
    }
    let fd = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(5_000_000),
    };
    let err = match CanBalance::open(INTERFACE, CanLayout::Fd, fd, 10_000, 0.8) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("89% load accepted under an 80% limit"),
    };
    assert!(
        err.contains("33 bits at 1000000 bit/s + 279 bits at 5000000 bit/s") && err.contains("89%"),
        "{err}"
    );
}

/// `tether mock-balance --can vcan0` as its own process in the VM (the
/// runner copies the binary in with `TETHER_VCAN_FILES`), read by the real
/// CAN driver: the simulated rig over SocketCAN, every sample accounted for.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn the_mock_balance_process_streams_the_simulated_rig_over_can_fd() {
    let fd = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(8_000_000),
    };
    let mut balance =
        CanBalance::open(INTERFACE, CanLayout::Fd, fd, 10_000, 0.9).expect("open vcan0");
    let mut mock = std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "mock-balance",
            "--can",
            INTERFACE,
            "--rate",
            "10000",
            "--duration",
            "3",
            "--autostart",
            "--realistic",
        ])
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("start tether mock-balance in the VM");
    // The platform on the same bus: a setpoint in, feedback out.
    let platform = socketcan::CanFdSocket::open(INTERFACE).unwrap();
    platform
        .set_filters(&[socketcan::CanFilter::new(
            u32::from(firmware_proto::can::id::PLATFORM_FEEDBACK),
            0x7ff,
        )])
        .unwrap();
    platform.set_nonblocking(true).unwrap();
    let mut sent_setpoint = false;
    let mut sent_enable = false;
    let mut pitch_seen = Vec::new();
    let mut next = 0u32;
    let deadline = Instant::now() + Duration::from_secs(60);
    while next < 30_000 && Instant::now() < deadline {
        if next > 1000 && !sent_enable {
            // The platform powers up Disabled (WIRE-FORMAT.md §4.1): it
            // takes setpoints once Enable has taken it to Enabled.
            let enable =
                firmware_proto::Message::PlatformCommand(firmware_proto::PlatformCommand::Enable);
            let mut data = [0u8; 64];
            let (id, len) = firmware_proto::can::encode_fd_message(&enable, &mut data).unwrap();
            let frame =
                socketcan::CanFdFrame::new(socketcan::StandardId::new(id).unwrap(), &data[..len])
                    .unwrap();
            platform.write_frame_insist(&frame).unwrap();
            sent_enable = true;
        }
        if next > 5000 && !sent_setpoint {
            let setpoint =
                firmware_proto::Message::PlatformSetpoint(firmware_proto::PlatformSetpoint {
                    sample_sequence: next,
                    position: [0.13, 0.0, 0.0],
                });
            let mut data = [0u8; 64];
            let (id, len) = firmware_proto::can::encode_fd_message(&setpoint, &mut data).unwrap();
            let frame =
                socketcan::CanFdFrame::new(socketcan::StandardId::new(id).unwrap(), &data[..len])
                    .unwrap();
            platform.write_frame_insist(&frame).unwrap();
            sent_setpoint = true;
        }
        while let Ok(socketcan::CanAnyFrame::Fd(f)) = platform.read_frame() {
            if let Ok(firmware_proto::Message::PlatformFeedback(fb)) =
                firmware_proto::can::decode_fd_message(
                    firmware_proto::can::id::PLATFORM_FEEDBACK,
                    f.data(),
                )
            {
                pitch_seen.push(fb.position[0]);
            }
        }
        balance
            .poll(Duration::from_millis(200), &mut |s, _| {
                assert_eq!(s.sample.sequence, next);
                assert!(
                    !s.sample.status.any_saturated(),
                    "sample {} saturated: {:?} {:?}",
                    s.sample.sequence,
                    s.sample.status,
                    s.sample.counts
                );
                next += 1;
            })
            .unwrap();
    }
    assert!(mock.wait().unwrap().success());
    let stats = *balance.stats();
    assert_eq!(next, 30_000, "{stats:?}");
    assert_eq!(
        (stats.gaps, stats.missing_samples, stats.framing_errors),
        (0, 0, 0)
    );
    // Feedback came at about 1 kHz and shows the realistic pitch stage
    // settling on the 0.13 rad setpoint.
    assert!(
        pitch_seen.len() > 2000,
        "{} feedback frames",
        pitch_seen.len()
    );
    assert!(
        (pitch_seen.last().unwrap() - 0.13).abs() < 1e-4,
        "pitch {:?}",
        pitch_seen.last()
    );
    println!(
        "mock-balance process over CAN FD: 30000 samples of the simulated rig, 0 gaps; {} platform feedback frames, setpoint followed",
        pitch_seen.len()
    );
}

/// `mock-balance --idle-exit-s` on CAN, as on serial: a mock no host
/// starts exits 0 after its limit, and so does one that streamed longer
/// than the limit and was then stopped by the host's StopStream.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn an_idle_mock_on_can_exits_after_its_idle_limit() {
    use firmware_proto::{BalanceCommand, Message};
    let start = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["mock-balance", "--can", INTERFACE, "--rate", "10000"])
            .args(["--idle-exit-s", "0.3"])
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("start tether mock-balance in the VM")
    };
    // The limit itself is 0.3 s.
    let wait = |child: &mut std::process::Child| {
        common::exit_status_within(child, Duration::from_secs(60))
    };
    let mut never = start();
    assert!(wait(&mut never).success());

    let fd = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(8_000_000),
    };
    let mut balance =
        CanBalance::open(INTERFACE, CanLayout::Fd, fd, 10_000, 0.9).expect("open vcan0");
    let mut served = start();
    // The mock listens once it is up: StartStream until samples come.
    let mut received = 0u32;
    let deadline = Instant::now() + Duration::from_secs(60);
    while received == 0 && Instant::now() < deadline {
        balance
            .send(&Message::BalanceCommand(BalanceCommand::StartStream))
            .unwrap();
        balance
            .poll(Duration::from_millis(100), &mut |_, _| received += 1)
            .unwrap();
    }
    // Half a second of samples: longer than the limit.
    while received < 5_000 && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(100), &mut |_, _| received += 1)
            .expect("the streaming mock");
    }
    assert!(received >= 5_000, "{received} samples");
    assert!(
        served.try_wait().unwrap().is_none(),
        "streaming held the mock past its limit"
    );
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StopStream))
        .unwrap();
    assert!(wait(&mut served).success());
    println!("idle mock on CAN: exited 0 unstarted, and after {received} samples and a StopStream");
}

/// `tether run` on the same seeded rig over CAN FD and over the serial
/// path: the sample stream is the same, so every state and command must
/// be too, bit for bit.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn a_closed_loop_over_can_fd_equals_the_serial_one_bit_for_bit() {
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};
    let dir = common::fresh_dir("can-vs-serial");
    // The ideal rig with all its noise: both runs draw the same stream.
    let config = dir.join("rig.toml");
    std::fs::write(&config, include_str!("../rig-config/sim-ideal.toml")).unwrap();
    let run = |transport: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--transport", transport, "--trials", "1", "--config"])
            .arg(&config)
            // One emulated CPU runs the host, the mock and the guest kernel.
            .args(common::STARVED_MOCK_WATCHDOG)
            .args(["--rig", transport, "--name", transport, "--out-dir"])
            .arg(&dir)
            .output()
            .expect("start tether run in the VM");
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{transport}: {stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            stdout.contains("lost or rejected 0"),
            "{transport}: {stdout}"
        );
        let log = read_log(&dir.join(format!("{transport}.mcap"))).unwrap();
        let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
        let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
        let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
        (states, commands, raw)
    };
    let (serial_states, serial_commands, serial_raw) = run("mock-serial");
    let (can_states, can_commands, can_raw) = run("mock-can");
    // The counts, not the clocks: host receive times differ, of course.
    let counts = |r: &pb::RawSample| (r.sample, r.sequence, r.status, r.counts());
    assert_eq!(serial_raw.len(), can_raw.len());
    assert!(serial_raw.iter().map(counts).eq(can_raw.iter().map(counts)));
    // Compared as encoded bytes: every double bit for bit.
    fn encoded<M: prost::Message>(messages: &[M]) -> Vec<Vec<u8>> {
        messages.iter().map(M::encode_to_vec).collect()
    }
    assert!(!serial_states.is_empty());
    assert_eq!(encoded(&serial_states), encoded(&can_states));
    assert_eq!(encoded(&serial_commands), encoded(&can_commands));
    println!(
        "CAN FD against serial: {} samples, {} states and {} commands identical",
        serial_raw.len(),
        serial_states.len(),
        serial_commands.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
