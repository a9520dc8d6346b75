//! The RDT balance over real UDP sockets on loopback: a test box sends
//! records with injected loss, reordering, duplicates and bad datagrams,
//! and the driver's counts are compared with a second, independent
//! classification of what was sent; a stalled reader loses nothing; the
//! driver allocates nothing per datagram; and a closed loop flies on the
//! simulated Net F/T (`tether mock-balance --netft`) with
//! rig-config/rig-netft.toml, its log replaying bit for bit.

mod common;
mod counting_alloc;

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use tether_rig::balance::{
    BalanceSource, RDT_RECORD_LEN, RdtBalance, RdtCommand, RdtRecord, RdtRequest, RdtSocketOptions,
    StreamStats,
};

use common::{STARVED_MOCK_WATCHDOG, one_mock_at_a_time, unique_rig};
use counting_alloc::allocations_in;

/// A deterministic xorshift.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// A box on loopback, and the driver connected to it.
fn pair(rate: u32, ft_per_sample: u32) -> (UdpSocket, RdtBalance, SocketAddr) {
    let device = UdpSocket::bind("127.0.0.1:0").unwrap();
    let balance = RdtBalance::open(
        device.local_addr().unwrap(),
        rate,
        ft_per_sample,
        RdtSocketOptions::default(),
    )
    .unwrap();
    let host = balance.local_address().unwrap();
    (device, balance, host)
}

fn record(ft: u32, status: u32) -> [u8; RDT_RECORD_LEN] {
    RdtRecord {
        rdt_sequence: 0,
        ft_sequence: ft,
        status,
        counts: [ft as i32, -(ft as i32), 7, -7, 1, 2],
    }
    .encode()
}

/// What the box received, as a request.
fn request_at(device: &UdpSocket) -> RdtRequest {
    device
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let mut buf = [0u8; 64];
    let (n, _) = device.recv_from(&mut buf).unwrap();
    RdtRequest::decode(&buf[..n]).expect("an RDT request")
}

/// Reads until `datagrams` have been taken in (or 10 s pass).
fn drain(balance: &mut RdtBalance, datagrams: u64, delivered: &mut Vec<(u32, [i32; 6])>) {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while balance.rdt_stats().datagrams < datagrams && std::time::Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(50), &mut |s, _| {
                delivered.push((s.sample.sequence, s.sample.counts))
            })
            .unwrap();
    }
    assert_eq!(
        balance.rdt_stats().datagrams,
        datagrams,
        "datagrams lost on loopback"
    );
}

#[test]
fn loss_reordering_duplicates_and_bad_datagrams_are_counted_exactly() {
    let (device, mut balance, host) = pair(7000, 7);
    balance
        .send(&firmware_proto::Message::BalanceCommand(
            firmware_proto::BalanceCommand::StartStream,
        ))
        .unwrap();
    assert_eq!(
        request_at(&device),
        RdtRequest {
            command: RdtCommand::StartRealTime,
            sample_count: 0
        }
    );
    // The stream a box sends: samples k at ft_sequence origin + 7k,
    // crossing the u32 wrap, with faults drawn at random.
    let origin = u32::MAX - 7 * 3000;
    let ft = |k: u32| origin.wrapping_add(7 * k);
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let mut sent: Vec<Vec<u8>> = Vec::new();
    // The sent records' samples in arrival order (for the second count).
    let mut arrivals: Vec<u32> = Vec::new();
    let mut bad = 0u64;
    let mut k = 0u32;
    while k < 20_000 {
        match rng.next() % 20 {
            // Lost.
            0 => k += 1,
            // A duplicate of the last record sent.
            1 if k > 0 => {
                sent.push(record(ft(k - 1), 0).to_vec());
                arrivals.push(k - 1);
            }
            // Two swapped.
            2 => {
                sent.push(record(ft(k + 1), 0).to_vec());
                sent.push(record(ft(k), 0).to_vec());
                arrivals.extend([k + 1, k]);
                k += 2;
            }
            // A buffered datagram of three records.
            3 => {
                let mut d = Vec::new();
                for i in 0..3 {
                    d.extend_from_slice(&record(ft(k + i), 0));
                    arrivals.push(k + i);
                }
                sent.push(d);
                k += 3;
            }
            // Bad: short, a request's 0x1234 header, garbage of a wrong
            // length, an empty datagram.
            4 => {
                let len = (rng.next() % 80) as usize;
                let d = match rng.next() % 4 {
                    0 => record(ft(k), 0)[..1 + len % 35].to_vec(),
                    1 => RdtRequest {
                        command: RdtCommand::StartRealTime,
                        sample_count: 0,
                    }
                    .encode()
                    .to_vec(),
                    2 => {
                        let n = if len.is_multiple_of(RDT_RECORD_LEN) {
                            len + 1
                        } else {
                            len
                        };
                        (0..n).map(|_| rng.next() as u8).collect()
                    }
                    _ => Vec::new(),
                };
                sent.push(d);
                bad += 1;
            }
            _ => {
                sent.push(record(ft(k), 0).to_vec());
                arrivals.push(k);
                k += 1;
            }
        }
    }
    // The second count: newest-so-far classification of the arrivals.
    let mut expected = StreamStats::default();
    let mut expected_delivered = Vec::new();
    let mut newest: Option<u32> = None;
    for &s in &arrivals {
        match newest {
            None => expected_delivered.push(s),
            Some(n) if s == n => expected.duplicates += 1,
            Some(n) if s < n => expected.stale += 1,
            Some(n) => {
                if s > n + 1 {
                    expected.gaps += 1;
                    expected.missing_samples += u64::from(s - n - 1);
                }
                expected_delivered.push(s);
            }
        }
        newest = Some(newest.map_or(s, |n| n.max(s)));
    }
    // Sent in bursts the reader takes in before the next, so loopback
    // itself loses nothing (its count is checked too).
    let mut delivered = Vec::new();
    for (i, burst) in sent.chunks(500).enumerate() {
        for d in burst {
            device.send_to(d, host).unwrap();
        }
        drain(&mut balance, (i * 500 + burst.len()) as u64, &mut delivered);
    }
    let stats = *balance.stats();
    let sequences: Vec<u32> = delivered.iter().map(|d| d.0).collect();
    assert_eq!(sequences, expected_delivered);
    for (s, counts) in &delivered {
        assert_eq!(
            counts[0],
            ft(*s) as i32,
            "sample {s} carries another's counts"
        );
    }
    assert_eq!(
        (
            stats.gaps,
            stats.missing_samples,
            stats.duplicates,
            stats.stale
        ),
        (
            expected.gaps,
            expected.missing_samples,
            expected.duplicates,
            expected.stale
        )
    );
    assert_eq!(stats.framing_errors, bad);
    assert_eq!(stats.payload_errors, 0);
    assert!(expected.gaps > 500 && expected.duplicates > 500 && expected.stale > 500 && bad > 500);
    // Every sample up to the last is delivered or counted missing.
    let last = *sequences.last().unwrap();
    assert_eq!(
        delivered.len() as u64 + stats.missing_samples,
        u64::from(last) + 1
    );

    // A run's end stops the stream; so does dropping the driver mid-run.
    balance
        .send(&firmware_proto::Message::BalanceCommand(
            firmware_proto::BalanceCommand::StopStream,
        ))
        .unwrap();
    assert_eq!(request_at(&device).command, RdtCommand::Stop);
    balance
        .send(&firmware_proto::Message::BalanceCommand(
            firmware_proto::BalanceCommand::StartStream,
        ))
        .unwrap();
    assert_eq!(request_at(&device).command, RdtCommand::StartRealTime);
    drop(balance);
    assert_eq!(request_at(&device).command, RdtCommand::Stop);
}

#[test]
fn a_stalled_reader_costs_latency_not_records() {
    let (device, mut balance, host) = pair(7000, 1);
    println!(
        "SO_RCVBUF granted: {} bytes (asked {})",
        balance.granted_receive_buffer(),
        RdtSocketOptions::default().receive_buffer_bytes
    );
    // A second of records at 7 kHz, sent while nobody reads.
    for k in 0..7000u32 {
        device.send_to(&record(k, 0), host).unwrap();
    }
    std::thread::sleep(Duration::from_millis(200));
    let mut delivered = Vec::new();
    drain(&mut balance, 7000, &mut delivered);
    assert_eq!(delivered.len(), 7000);
    assert_eq!(balance.stats().missing_samples, 0);
}

#[test]
fn the_driver_allocates_nothing_per_datagram() {
    let (device, mut balance, host) = pair(7000, 1);
    // Warm up: the first poll's lazily built state.
    device.send_to(&record(0, 0), host).unwrap();
    let mut delivered = 0u64;
    let mut sum = 0i64;
    while delivered < 1 {
        balance
            .poll(Duration::from_millis(50), &mut |_, _| delivered += 1)
            .unwrap();
    }
    for k in 1..=5000u32 {
        let mut d = record(k, if k % 100 == 0 { 0x8002_0000 } else { 0 }).to_vec();
        if k % 50 == 0 {
            d.truncate(20);
        }
        device.send_to(&d, host).unwrap();
    }
    let ((), allocations) = allocations_in(|| {
        while balance.rdt_stats().datagrams < 5001 {
            balance
                .poll(Duration::from_millis(50), &mut |s, _| {
                    delivered += 1;
                    sum += i64::from(s.sample.counts[0]);
                })
                .unwrap();
        }
    });
    assert_eq!(allocations, 0);
    assert_eq!(delivered, 1 + 5000 - 100);
    assert!(sum > 0);
}

struct Mock(Child);

impl Drop for Mock {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn test_dir(name: &str) -> PathBuf {
    common::fresh_dir(&format!("netft-{name}"))
}

/// The simulated rig of rig-config/sim.toml as a free-running Net F/T at
/// 7 kHz on loopback, the insect flying from the start.
fn start_netft(dir: &Path, seconds: f64, extra: &[&str]) -> (Mock, String, String) {
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    let flying = sim.replace(
        "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
        "rest_bouts_s = []",
    );
    assert_ne!(flying, sim, "sim.toml's rest bouts changed");
    let config = dir.join("device.toml");
    std::fs::write(&config, flying).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["mock-balance", "--netft", "127.0.0.1:0", "--rate", "7000"])
        .args(["--trim-equilibrium", "--setpoint-latency-samples", "20"])
        .args(["--duration", &seconds.to_string()])
        .args(extra)
        .arg("--config")
        .arg(&config)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut announced = |prefix: &str| {
        let line = lines.next().expect("mock announced nothing").unwrap();
        line.strip_prefix(prefix)
            .unwrap_or_else(|| panic!("unexpected announcement {line:?}"))
            .to_string()
    };
    let address = announced("netft: ");
    let platform = announced("platform: ");
    std::thread::spawn(move || for _ in lines {});
    (Mock(child), address, platform)
}

/// rig-netft.toml as shipped, with its address and port pointed at the
/// mock's, and its .cal file beside it.
fn rig_config(dir: &Path, address: &str, platform: &str) -> PathBuf {
    let shipped = include_str!("../rig-config/rig-netft.toml");
    let text = shipped
        .replace("\"192.168.1.1:49152\"", &format!("{address:?}"))
        .replace("\"/dev/ttyUSB1\"", &format!("{platform:?}"));
    assert!(text.contains(address) && text.contains(platform));
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/FT-sim-netft.cal"),
        dir.join("FT-sim-netft.cal"),
    )
    .unwrap();
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_closed_loop_on_the_simulated_netft_flies_and_its_log_replays() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("closed");
    let (device, address, platform) = start_netft(&dir, 60.0, &[]);
    let config = rig_config(&dir, &address, &platform);
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--trials",
            "3",
        ])
        .args(STARVED_MOCK_WATCHDOG)
        .arg("--config")
        .arg(&config)
        .arg("--out-dir")
        .arg(&dir)
        .output()
        .unwrap();
    drop(device);
    let stdout = common::ended_as_planned_or_on_a_link_event(&out, &dir.join("run.mcap"));
    // Held by the link from the start, then released, once.
    let (hold, resume) = (
        i64::from(tether_rig::control::OperatorCommand::Hold.code()),
        i64::from(tether_rig::control::OperatorCommand::Resume.code()),
    );
    let holds = common::link_holds(&dir.join("run.mcap"));
    assert!(
        matches!(holds[..], [(0, h, true), (_, r, true)] if h == hold && r == resume),
        "{holds:?}\n{stdout}"
    );
    // The balance was the Net F/T at the config's address.
    let log = tether_rig::log::read_log(&dir.join("run.mcap")).unwrap();
    let transport = log.meta("tether", "transport").unwrap_or_default();
    assert!(
        address.starts_with("127.0.0.1:")
            && transport.starts_with(&format!(
                "balance on a Net F/T at {address} (RDT over UDP), "
            )),
        "{transport:?}\n{stdout}"
    );
    // Not in the log: the receive buffer the kernel granted is a note of
    // the balance's start-up, printed only.
    assert!(stdout.contains("bytes granted by the kernel"), "{stdout}");
    // A trial flew: it began, and ended by the flight, a link gap, or the
    // SENSOR FAULT just after a link event that the helper above accepted
    // (CI and a fresh clone each met it once in the first trial, after a
    // 3 ms stall: issue 27's open end), as run_devices counts.
    let flown = common::events(&dir.join("run.mcap"))
        .iter()
        .filter(|e| e.kind == tether_rig::log::schema::event::Kind::TrialStart as i32)
        .count();
    assert!(flown >= 1, "{stdout}");
    let report = common::replay_report(&dir.join("run.mcap"));
    println!("{flown} trials flown; {report}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_netft_config_parses_and_bad_ones_name_their_key() {
    use tether_rig::rig::{BalanceDevice, Hardware, RigSpec};
    let dir = test_dir("config");
    let shipped = include_str!("../rig-config/rig-netft.toml");
    std::fs::copy(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/FT-sim-netft.cal"),
        dir.join("FT-sim-netft.cal"),
    )
    .unwrap();
    let path = dir.join("rig-netft.toml");
    let spec = RigSpec::parse(shipped, &path).unwrap();
    let Hardware::Devices(devices) = &spec.hardware else {
        panic!("rig-netft.toml is a real rig")
    };
    assert_eq!(
        devices.balance,
        BalanceDevice::Netft {
            address: "192.168.1.1:49152".parse().unwrap(),
            ft_sequence_per_sample: 1,
            receive_buffer_bytes: 8 << 20,
        }
    );
    // 1e6 counts per N and per N-mm: 1e9 per N m; the box applied the
    // matrix, so the host's is the identity.
    let calibration = &spec.host.calibration;
    assert_eq!(
        calibration.counts_per_unit.as_slice(),
        &[1e6, 1e6, 1e6, 1e9, 1e9, 1e9]
    );
    assert_eq!(calibration.matrix, nalgebra::Matrix6::identity());
    assert_eq!(spec.host.balance_full_scale.force, 0.419);
    for (from, to, key) in [
        (
            "counts_per_torque = 1000000",
            "counts_per_torque = 2000000",
            "balance.calibration.ati_file",
        ),
        // The box's F/T counts per unit do not belong to raw gauges.
        (
            "output = \"ft\"",
            "output = \"gauges\"",
            "balance.netft.counts_per_force",
        ),
        (
            "torque_unit = \"N-mm\"",
            "torque_unit = \"N-furlong\"",
            "balance.netft.torque_unit",
        ),
        (
            "force_N = 0.419",
            "force_N = 0.6",
            "balance.full_scale.force_N",
        ),
        (
            "ati_file = \"FT-sim-netft.cal\"",
            "ati_file = \"FT-sim-netft.cal\"\nmatrix = [[1.0]]",
            "balance.calibration.matrix",
        ),
        (
            "ati_file = \"FT-sim-netft.cal\"",
            "ati_file = \"nowhere.cal\"",
            "balance.calibration.ati_file",
        ),
        (
            "address = \"192.168.1.1:49152\"",
            "address = \"not an address:x\"",
            "balance.netft.address",
        ),
    ] {
        let text = shipped.replace(from, to);
        assert_ne!(text, shipped, "{from}");
        let e = RigSpec::parse(&text, &path).err().unwrap().to_string();
        assert!(e.contains(key) && e.contains("rig-netft.toml"), "{to}: {e}");
    }
    // Raw gauges with the F/T keys gone need their own counts per unit.
    let ft_keys = "counts_per_force = 1000000\nforce_unit = \"N\"\ncounts_per_torque = 1000000\ntorque_unit = \"N-mm\"\n";
    assert!(shipped.contains(ft_keys));
    let gauges = shipped
        .replace(ft_keys, "")
        .replace("output = \"ft\"", "output = \"gauges\"");
    let e = RigSpec::parse(&gauges, &path).err().unwrap().to_string();
    assert!(
        e.contains("balance.netft.counts_per_gauge_unit") && e.contains("rig-netft.toml"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `tether check --json` on a Net F/T keeps stdout for its JSON: the
/// receive buffer the kernel granted is in the report, not a line before
/// it.
#[test]
fn check_json_on_a_netft_is_json_alone_with_the_receive_buffer_in_it() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("check");
    let (device, address, platform) = start_netft(&dir, 30.0, &[]);
    let config = rig_config(&dir, &address, &platform);
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["check", "--json", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    drop(device);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let report: serde_json::Value = serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("stdout is not JSON alone ({e}): {stdout}"));
    let notes = report["balance_notes"].as_array().expect("balance_notes");
    assert!(
        notes.iter().any(|n| n
            .as_str()
            .is_some_and(|n| n.contains("UDP receive buffer") && n.contains("granted"))),
        "{report:#}"
    );
    assert_eq!(out.status.code(), Some(0), "{report:#}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Waits for a mock to exit by itself; the bound only catches a hang.
fn exit_status_of(mock: &mut Mock) -> std::process::ExitStatus {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(status) = mock.0.try_wait().unwrap() {
            return status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the idle mock never exited"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The simulated Net F/T, like the serial mock, ends by itself after
/// --idle-exit-s and exits 0: when no host ever asks it to stream, and
/// when its host streamed past the limit and then stopped.
#[test]
fn an_idle_netft_mock_exits_after_its_idle_limit() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("idle");
    let idle = ["--idle-exit-s", "0.3"];
    let (mut never, _, _) = start_netft(&dir, 3600.0, &idle);
    assert!(exit_status_of(&mut never).success());

    let (mut served, address, _) = start_netft(&dir, 3600.0, &idle);
    let mut balance = RdtBalance::open(
        address.parse().unwrap(),
        7000,
        1,
        RdtSocketOptions::default(),
    )
    .unwrap();
    let command = |c| firmware_proto::Message::BalanceCommand(c);
    balance
        .send(&command(firmware_proto::BalanceCommand::StartStream))
        .unwrap();
    // Half a second of samples at 7 kHz: longer than the limit.
    let mut received = 0u32;
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while received < 3_500 && std::time::Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(100), &mut |_, _| received += 1)
            .expect("the streaming mock");
    }
    assert!(received >= 3_500, "{received} samples");
    assert!(
        served.0.try_wait().unwrap().is_none(),
        "it quit while streaming"
    );
    balance
        .send(&command(firmware_proto::BalanceCommand::StopStream))
        .unwrap();
    assert!(exit_status_of(&mut served).success());
}
