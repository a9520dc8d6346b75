//! `tether mock-balance` as a separate process, through the real drivers:
//! transport faults (a stall, an unplug) as the host sees them, and the
//! lockstep clock.

use crate::common;

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceCommand, Message, PlatformSetpoint};
use tether_rig::balance::{BalanceError, BalanceSource, SerialBalance};

fn start(args: &[&str]) -> (Child, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("mock-balance")
        .arg("--serial")
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start tether mock-balance");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut next = |prefix: &str| {
        lines
            .next()
            .unwrap()
            .unwrap()
            .strip_prefix(prefix)
            .expect(prefix)
            .to_string()
    };
    let balance = next("serial: ");
    let platform = next("platform: ");
    (child, balance, platform)
}

#[test]
fn a_stall_delays_samples_and_an_unplug_loses_them_countably() {
    let dir = common::fresh_dir("mock");
    let link = dir.join("balance");
    let (mut child, path, _) = start(&[
        "--rate",
        "10000",
        "--duration",
        "1.2",
        "--link",
        link.to_str().unwrap(),
        "--fault",
        r#"{ kind = "stall", duration_s = 0.2, at_s = 0.3 }"#,
        "--fault",
        r#"{ kind = "disconnect", duration_s = 0.1, at_s = 0.7 }"#,
    ]);
    assert_eq!(path, link.to_str().unwrap());
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    let mut arrivals: Vec<(u32, u64, u64)> = Vec::new();
    let mut disconnects = 0;
    let deadline = Instant::now() + Duration::from_secs(10);
    while arrivals.last().is_none_or(|(s, _, _)| *s < 11_999) && Instant::now() < deadline {
        match balance.poll(Duration::from_millis(50), &mut |s, _| {
            arrivals.push((
                s.sample.sequence,
                s.host_receive_ns,
                s.sample.device_time_us,
            ))
        }) {
            Ok(_) => {}
            Err(BalanceError::Disconnected { .. }) => {
                disconnects += 1;
                balance
                    .reconnect(100, Duration::from_millis(5))
                    .expect("the device comes back under its link");
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(child.wait().unwrap().success());
    let stats = *balance.stats();
    // The stall: samples 3000..5000 held back, then delivered, none lost.
    // Sample 3000 cannot leave before the stall ends, 0.2 s after it was
    // taken, however far behind a loaded machine runs: its delay from
    // sample instant to arrival (both on the host clock) shows the hold.
    let held = arrivals.iter().position(|(s, _, _)| *s == 3000).unwrap();
    let burst_ns = arrivals[held].1 - arrivals[held].2 * 1000;
    assert!(
        burst_ns > 150_000_000,
        "no stall seen: sample 3000 arrived {} ms after it was taken",
        burst_ns / 1_000_000
    );
    assert!(arrivals.iter().any(|(s, _, _)| *s == 4999));
    // The unplug: 7000..8000 were sampled while nobody could read them,
    // and whatever the device sent on its new port before the host had
    // reopened it (opening a port flushes its input) is lost too: one gap,
    // at least 1000 missing, and every sample either delivered or counted.
    assert_eq!(disconnects, 1);
    assert_eq!(stats.gaps, 1, "{stats:?}");
    assert!(
        stats.missing_samples >= 1000 && stats.missing_samples < 1500,
        "{stats:?}"
    );
    assert_eq!(arrivals.len() as u64 + stats.missing_samples, 12_000);
    assert!(arrivals.windows(2).all(|w| w[1].0 > w[0].0));
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "stall: samples held {} ms then delivered; unplug: disconnect seen, reconnected, 1000 samples counted missing",
        burst_ns / 1_000_000
    );
}

#[test]
fn lockstep_makes_a_sample_only_after_the_setpoint_from_the_previous_one() {
    let (mut child, path, platform_path) =
        start(&["--rate", "10000", "--duration", "0.01", "--lockstep"]);
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    let mut platform = serialport::new(&platform_path, 3_000_000)
        .timeout(Duration::from_millis(10))
        .open()
        .unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    let mut frame = [0u8; MAX_FRAME_LEN];
    for k in 0..100u32 {
        let mut got = Vec::new();
        let wait_until = Instant::now() + Duration::from_millis(if k == 0 { 2000 } else { 500 });
        while got.is_empty() && Instant::now() < wait_until {
            balance
                .poll(Duration::from_millis(20), &mut |s, _| {
                    got.push(s.sample.sequence)
                })
                .unwrap();
        }
        assert_eq!(got, vec![k], "sample {k}");
        // Nothing more comes until the setpoint for sample k is sent.
        let mut early = Vec::new();
        balance
            .poll(
                Duration::from_millis(if k < 3 { 150 } else { 2 }),
                &mut |s, _| early.push(s.sample.sequence),
            )
            .unwrap();
        assert!(
            early.is_empty(),
            "sample {early:?} came before the setpoint for {k}"
        );
        let setpoint = Message::PlatformSetpoint(PlatformSetpoint {
            sample_sequence: k,
            position: [0.12, 0.0, 0.0],
        });
        let n = encode_frame(&setpoint, &mut frame).unwrap();
        platform.write_all(&frame[..n]).unwrap();
    }
    assert!(child.wait().unwrap().success());
}

#[test]
fn the_balance_answers_set_rate_and_identity() {
    let (mut child, path, _) = start(&["--rate", "10000", "--duration", "0.2"]);
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    for command in [
        BalanceCommand::SetRate { hz: 5000 },
        BalanceCommand::RequestIdentity,
        BalanceCommand::StartStream,
    ] {
        balance.send(&Message::BalanceCommand(command)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut samples = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while samples.len() < 2000 && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(50), &mut |s, _| {
                samples.push(s.sample)
            })
            .unwrap();
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(balance.identity().map(|i| i.sample_rate_hz), Some(5000));
    // The budget is 2000 samples (0.2 s at the starting 10 kHz), now
    // taken 200 us apart by the balance's own clock.
    assert_eq!(samples.len(), 2000);
    assert!(
        samples
            .windows(2)
            .all(|w| w[1].device_time_us - w[0].device_time_us == 200)
    );
}

/// A mock started for a host that never comes, and one whose host
/// streamed and then stopped, end by themselves after --idle-exit-s and
/// exit 0, having served what was asked in between.
#[test]
fn an_idle_mock_exits_after_its_idle_limit() {
    // The limit itself is 0.3 s.
    let wait = |child: &mut Child| common::exit_status_within(child, Duration::from_secs(60));
    let (mut never, _, _) = start(&["--idle-exit-s", "0.3"]);
    assert!(wait(&mut never).success());

    let (mut served, path, _) = start(&["--idle-exit-s", "0.3"]);
    let mut balance = SerialBalance::open(&path, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    // Half a second of samples: longer than the limit.
    let mut received = 0u32;
    while received < 5_000 {
        balance
            .poll(Duration::from_millis(100), &mut |_, _| received += 1)
            .expect("the streaming mock");
    }
    // Streaming held it past its limit; stopped, it ends.
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StopStream))
        .unwrap();
    assert!(wait(&mut served).success());
}
