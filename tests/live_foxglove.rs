//! The Foxglove live view of `tether run --live` (issue 11), checked with
//! a client nobody here wrote: the protocol's reference client
//! (`@foxglove/ws-protocol`) and a generic protobuf decoder (`protobufjs`)
//! in `tests/foxglove/client.mjs`, decoding from the schemas the server
//! advertises.
//!
//! The tests that need Node and `npm ci` in tests/foxglove, and the one
//! that needs a network namespace (root and iproute2), are `#[ignore]`d
//! with that reason, so a plain `cargo test` lists them as ignored rather
//! than passing them unrun; `-- --include-ignored` runs them (as `.ci/run`
//! does), and then a missing client or namespace is a failure.

use crate::common;

use std::io::{BufRead, BufReader};
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tether_rig::live::foxglove as foxglove_view;
use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::model::Envelope;

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");
const CLIENT_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/foxglove");

/// The tests here measure the loop's latency or hold the default port:
/// one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// Why an ignored test of the Node client is ignored.
const NEEDS_NODE: &str = "needs Node and `npm ci` in tests/foxglove; run with -- --include-ignored";

/// Fails, saying why, unless the Node client can run.
fn require_client() {
    let modules = Path::new(CLIENT_DIR).join("node_modules/@foxglove/ws-protocol");
    let node = Command::new("node").arg("--version").output();
    let problem = match node {
        Err(e) => format!("node is not installed ({e})"),
        Ok(_) if !modules.exists() => {
            format!("{} is missing: run `npm ci` there", modules.display())
        }
        Ok(_) => return,
    };
    panic!("the Foxglove client cannot run ({NEEDS_NODE}): {problem}");
}

/// A `tether run` whose stdout is read line by line as it comes.
struct Run {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
    dir: PathBuf,
}

impl Run {
    fn start(extra: &[&str], name: &str) -> Self {
        Self::start_with(Path::new(SIM_IDEAL), extra, name)
    }

    fn start_with(config: &Path, extra: &[&str], name: &str) -> Self {
        let dir = common::fresh_dir(&format!("foxglove-{name}"));
        // In process as fast as it computes, as these runs always flew; a
        // mock process keeps its own time, and is refused the flag.
        let pace: &[&str] = if extra.contains(&"--transport") {
            &[]
        } else {
            &["--as-fast-as-possible"]
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--name", "run", "--rig", &common::unique_rig()])
            .args(pace)
            .arg("--config")
            .arg(config)
            .args(extra)
            .arg("--out-dir")
            .arg(&dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Both streams into one, so a failure's message is in the output.
        let (tx, lines) = std::sync::mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        let tx_err = tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx_err.send(line).is_err() {
                    break;
                }
            }
        });
        Self {
            child,
            lines,
            seen: Vec::new(),
            dir,
        }
    }

    /// Waits for a line containing `needle` and returns it.
    fn wait_for(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => panic!(
                    "no line with {needle:?} within {timeout:?}; output so far:\n{}",
                    self.seen.join("\n")
                ),
            }
        }
    }

    /// The live view's address, from its announcement.
    fn live_address(&mut self) -> SocketAddr {
        let line = self.wait_for(
            "live view: Foxglove WebSocket on ws://",
            Duration::from_secs(60),
        );
        line.split("ws://")
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .and_then(|a| a.parse().ok())
            .unwrap_or_else(|| panic!("no address in {line:?}"))
    }

    /// Waits for the run to end by itself; its whole output.
    fn wait(mut self) -> (bool, String, PathBuf) {
        let status = self.child.wait().unwrap();
        self.seen.extend(self.lines.iter());
        (status.success(), self.seen.join("\n"), self.dir)
    }

    fn interrupt(&self) {
        kill(Pid::from_raw(self.child.id() as i32), Signal::SIGINT).unwrap();
    }
}

/// The Node client, started on `address`.
fn client(address: SocketAddr, extra: &[&str]) -> Child {
    let envelope = Envelope::free_flight();
    Command::new("node")
        .current_dir(CLIENT_DIR)
        .arg("client.mjs")
        .args(["--url", &format!("ws://{address}")])
        .args(["--speed-min", &envelope.speed_min.to_string()])
        .args(["--speed-max", &envelope.speed_max.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

/// The client's channel lines and its JSON summary.
fn client_result(child: Child) -> (bool, Vec<String>, serde_json::Value) {
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let channels = stdout
        .lines()
        .filter(|l| l.starts_with("channel "))
        .map(str::to_string)
        .collect();
    let summary = stdout
        .lines()
        .find_map(|l| l.strip_prefix("summary "))
        .and_then(|s| serde_json::from_str(s).ok())
        .unwrap_or_else(|| panic!("the client printed no summary:\n{stdout}"));
    (out.status.success(), channels, summary)
}

#[test]
#[ignore = "needs Node and `npm ci` in tests/foxglove; run with -- --include-ignored"]
fn the_reference_client_lists_subscribes_and_decodes_the_live_state() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    require_client();
    let mut run = Run::start(
        &[
            "--live",
            "127.0.0.1:0",
            "--trials",
            "100000",
            "--trial-time",
            "0.5",
        ],
        "decode",
    );
    let address = run.live_address();
    let (ok, channels, summary) = client_result(client(address, &["--min-states", "100"]));
    run.interrupt();
    let (run_ok, output, dir) = run.wait();
    assert!(ok, "the client's checks failed: {summary:#}");
    assert!(run_ok, "{output}");
    eprintln!("client: {}", channels.join("\n"));
    eprintln!(
        "client decoded {} states; U {} m/s; counts {}",
        summary["states"], summary["speedRange"], summary["counts"]
    );

    // Every channel of the log, with the log's schema, and the Foxglove
    // natives beside them.
    let advertised: Vec<(String, String)> = summary["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!(c["encoding"], "protobuf");
            assert_eq!(c["schemaEncoding"], "protobuf");
            (
                c["topic"].as_str().unwrap().to_string(),
                c["schemaName"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let wanted = topics::ALL
        .iter()
        .map(|(t, s)| (t.to_string(), s.to_string()))
        .chain([
            ("/tf".to_string(), "foxglove.FrameTransform".to_string()),
            ("/log".to_string(), "foxglove.Log".to_string()),
        ]);
    for channel in wanted {
        assert!(
            advertised.contains(&channel),
            "{channel:?} not in {advertised:?}"
        );
    }
    assert!(summary["states"].as_u64().unwrap() >= 100);
    let speed = summary["speedRange"].as_array().unwrap();
    let envelope = Envelope::free_flight();
    assert!(
        speed[0].as_f64().unwrap() >= envelope.speed_min - 0.05,
        "{speed:?}"
    );
    assert!(
        speed[1].as_f64().unwrap() <= envelope.speed_max + 0.05,
        "{speed:?}"
    );
    // The 3-D and log panels' messages came too, decoded.
    assert!(summary["poses"].as_u64().unwrap() > 0, "{summary:#}");
    assert!(summary["counts"]["/flight/detector"].as_u64().unwrap() > 0);

    // The states the client saw are the log's own, decimated: its last
    // state is in the log, field for field.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let logged: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    let last = summary["lastSample"].as_u64().unwrap();
    assert!(
        logged.iter().any(|s| s.sample == last),
        "sample {last} not in the log"
    );
    assert_eq!(last % 50, 0, "200 of 10 000 samples a second: every 50th");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The summary's figure after `label` (e.g. "p99 "), µs.
fn figure(line: &str, label: &str) -> f64 {
    line.split(label)
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.trim_end_matches(',').parse().ok())
        .unwrap_or_else(|| panic!("no {label:?} in {line:?}"))
}

/// What a run on the real-time path says of its loop.
#[derive(Debug)]
struct LoopFigures {
    samples: u64,
    wire_lost: u64,
    log_dropped: u64,
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    max_us: f64,
    /// The worst second's p99 in the log's LoopStats, as the upper edge of
    /// its histogram bucket, µs.
    worst_second_p99_us: f64,
    late: u64,
    /// Each second's slowest sample, arrival to command, ms.
    per_second_max_ms: Vec<f64>,
}

fn loop_figures(output: &str, dir: &Path) -> LoopFigures {
    let latency = output
        .lines()
        .find(|l| l.starts_with("sample arrival to command:"))
        .unwrap_or_else(|| panic!("no latency line in\n{output}"))
        .to_string();
    let log = read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete());
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let stats: Vec<pb::LoopStats> = log.decode_all(topics::STATS).unwrap();
    let last = stats.last().expect("per-second loop statistics");
    let mut worst_second_p99_us = 0.0f64;
    for second in &stats {
        let Some(h) = &second.arrival_to_command else {
            continue;
        };
        let total: u64 = h.counts.iter().sum();
        let mut seen = 0;
        for (i, count) in h.counts.iter().enumerate() {
            seen += count;
            if total > 0 && seen as f64 >= 0.99 * total as f64 {
                // The bucket's upper edge (its lower one for the last).
                let edge = h
                    .edges_ns
                    .get(i)
                    .or(h.edges_ns.last())
                    .copied()
                    .unwrap_or(0);
                worst_second_p99_us = worst_second_p99_us.max(edge as f64 / 1e3);
                break;
            }
        }
    }
    // The sequence numbers have no gap: no sample lost anywhere.
    for pair in raw.windows(2) {
        assert_eq!(pair[1].sample, pair[0].sample + 1);
    }
    LoopFigures {
        samples: raw.len() as u64,
        wire_lost: last.wire_lost,
        log_dropped: last.log_dropped,
        p50_us: figure(&latency, "p50 "),
        p99_us: figure(&latency, "p99 "),
        p999_us: figure(&latency, "p99.9 "),
        max_us: figure(&latency, "max "),
        worst_second_p99_us,
        late: stats.iter().map(|s| s.late).sum(),
        per_second_max_ms: stats
            .iter()
            .map(|s| {
                s.arrival_to_command
                    .as_ref()
                    .map_or(0.0, |h| h.max_ns as f64 / 1e6)
            })
            .collect(),
    }
}

/// One run of the real-time path (the mock balance as a process over
/// ptys, lockstep at 10 kHz) with the live view on.
/// The lockstep mock's own failure on a starved machine: it happens
/// with the live view off as well (3 runs of 16 s under a compile, one
/// failed so), so a run that ends so is run again, once, and says so.
const MOCK_STARVED: &str = "lockstep: no platform setpoint for sample";

fn real_time_run(
    name: &str,
    seconds: u32,
    rate_hz: u32,
    with_client: Option<Duration>,
) -> (LoopFigures, Option<serde_json::Value>) {
    match real_time_attempt(name, seconds, rate_hz, with_client) {
        Ok(result) => result,
        Err(output) if output.contains(MOCK_STARVED) => {
            eprintln!(
                "\n*** {name}: the mock balance was starved ({MOCK_STARVED} ...): RETRIED once ***\n"
            );
            real_time_attempt(name, seconds, rate_hz, with_client)
                .unwrap_or_else(|output| panic!("{name} failed twice:\n{output}"))
        }
        Err(output) => panic!("{name} failed:\n{output}"),
    }
}

fn real_time_attempt(
    name: &str,
    seconds: u32,
    rate_hz: u32,
    with_client: Option<Duration>,
) -> Result<(LoopFigures, Option<serde_json::Value>), String> {
    let (duration, rate) = (seconds.to_string(), rate_hz.to_string());
    let mut run = Run::start(
        &[
            "--transport",
            "mock-serial",
            "--stream-watchdog-ms",
            "10000",
            "--trials",
            "100000",
            "--duration",
            &duration,
            "--live",
            "127.0.0.1:0",
            "--live-rate-hz",
            &rate,
        ],
        name,
    );
    let address = run.live_address();
    let client = with_client.map(|stall| {
        let child = client(
            address,
            &["--until-close", "--min-states", "100", "--timeout-s", "120"],
        );
        let pid = Pid::from_raw(child.id() as i32);
        // Reading for 3 s, then not at all for `stall`.
        std::thread::sleep(Duration::from_secs(3));
        kill(pid, Signal::SIGSTOP).unwrap();
        std::thread::sleep(stall);
        kill(pid, Signal::SIGCONT).unwrap();
        child
    });
    let (ok, output, dir) = run.wait();
    let summary = client.map(|c| client_result(c).2);
    if !ok {
        return Err(output);
    }
    let figures = loop_figures(&output, &dir);
    eprintln!("{name}: {figures:?}");
    for line in output.lines().filter(|l| {
        l.starts_with("live view:") || l.starts_with("log:") || l.starts_with("loop compute")
    }) {
        eprintln!("{name}: {line}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok((figures, summary))
}

#[test]
#[ignore = "needs Node and `npm ci` in tests/foxglove; run with -- --include-ignored"]
fn a_stalled_client_costs_the_loop_no_sample_and_no_latency() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    require_client();
    // 1000 samples a second, five times the default, so that ten
    // seconds of a stalled client's messages (about 10 MB) overflow the
    // kernel's socket buffers and the server must drop for it.
    let (seconds, rate) = (16, 1000);
    let (alone, _) = real_time_run("no-client", seconds, rate, None);
    let (stalled, client) = real_time_run(
        "stalled-client",
        seconds,
        rate,
        Some(Duration::from_secs(10)),
    );
    // A second run without a client, for the noise between runs.
    let (again, _) = real_time_run("no-client-again", seconds, rate, None);
    let client = client.unwrap();
    eprintln!(
        "stalled client: {} states decoded, largest step between them {} samples, counts {}, problems {}",
        client["states"], client["maxStateGap"], client["counts"], client["problems"]
    );
    for (what, f) in [
        ("without a client", &alone),
        ("with a client stalled 10 s", &stalled),
        ("without a client, again", &again),
    ] {
        eprintln!(
            "{what}: {} samples, lost {}, log refused {}; arrival to command p50 {} us, p99 {} us, p99.9 {} us, max {} us; worst second's p99 < {} us; late (> 1 ms) {}",
            f.samples,
            f.wire_lost,
            f.log_dropped,
            f.p50_us,
            f.p99_us,
            f.p999_us,
            f.max_us,
            f.worst_second_p99_us,
            f.late
        );
        let maxima: Vec<String> = f
            .per_second_max_ms
            .iter()
            .map(|m| format!("{m:.2}"))
            .collect();
        eprintln!(
            "{what}: each second's slowest sample, ms: {}",
            maxima.join(" ")
        );
    }
    for figures in [&alone, &stalled, &again] {
        assert_eq!(figures.samples, u64::from(seconds) * 10_000, "{figures:?}");
        assert_eq!(figures.wire_lost, 0, "{figures:?}");
        assert_eq!(figures.log_dropped, 0, "{figures:?}");
    }
    // The client did read before and after its stall.
    assert!(client["states"].as_u64().unwrap() >= 100, "{client:#}");
    // Beyond noise: this machine's two cores are shared with compilers,
    // so a run's p99 moves by tens of microseconds on its own; a loop
    // that waited on the server would show milliseconds.
    let bound = |a: f64, b: f64| (2.0 * a.max(b)).max(a.max(b) + 200.0);
    assert!(
        stalled.p50_us <= bound(alone.p50_us, again.p50_us),
        "{alone:?}\n{stalled:?}\n{again:?}"
    );
    assert!(
        stalled.p99_us <= bound(alone.p99_us, again.p99_us),
        "{alone:?}\n{stalled:?}\n{again:?}"
    );
}

/// The kernel's table of listening TCP sockets on `port`: local address
/// as the hex of /proc/net/tcp{,6}.
fn listeners(port: u16) -> Vec<String> {
    let mut found = Vec::new();
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        let Ok(text) = std::fs::read_to_string(table) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let fields: Vec<&str> = line.split_whitespace().collect();
            // st 0A: LISTEN.
            if fields.len() > 3
                && fields[3] == "0A"
                && let Some((address, hex_port)) = fields[1].rsplit_once(':')
                && u16::from_str_radix(hex_port, 16) == Ok(port)
            {
                found.push(address.to_string());
            }
        }
    }
    found
}

/// A network namespace of this test's own, joined to this machine by a
/// veth pair: the host's end is a non-loopback address of the machine,
/// reachable from inside the namespace as from any other host, and
/// nothing leaves the machine.
struct PeerNamespace {
    name: String,
    host_link: String,
    host_address: Ipv4Addr,
}

impl PeerNamespace {
    fn create() -> Result<Self, String> {
        let tag = std::process::id() % 100_000;
        let ns = Self {
            name: format!("tether-fox-{tag}"),
            host_link: format!("tfx{tag}a"),
            host_address: Ipv4Addr::new(10, 213, 77, 1),
        };
        let peer_link = format!("tfx{tag}b");
        let steps: [Vec<&str>; 7] = [
            vec!["netns", "add", &ns.name],
            vec![
                "link",
                "add",
                &ns.host_link,
                "type",
                "veth",
                "peer",
                "name",
                &peer_link,
            ],
            vec!["link", "set", &peer_link, "netns", &ns.name],
            vec!["addr", "add", "10.213.77.1/30", "dev", &ns.host_link],
            vec!["link", "set", &ns.host_link, "up"],
            vec![
                "-n",
                &ns.name,
                "addr",
                "add",
                "10.213.77.2/30",
                "dev",
                &peer_link,
            ],
            vec!["-n", &ns.name, "link", "set", &peer_link, "up"],
        ];
        for step in steps {
            let out = Command::new("ip")
                .args(&step)
                .output()
                .map_err(|e| format!("ip: {e}"))?;
            if !out.status.success() {
                return Err(format!(
                    "ip {}: {}",
                    step.join(" "),
                    String::from_utf8_lossy(&out.stderr).trim()
                ));
            }
        }
        Ok(ns)
    }

    /// Whether a TCP connection from inside the namespace to the host's
    /// address on `port` is accepted.
    fn connects(&self, port: u16) -> bool {
        let script = format!("exec 3<>/dev/tcp/{}/{port}", self.host_address);
        Command::new("ip")
            .args([
                "netns", "exec", &self.name, "timeout", "5", "bash", "-c", &script,
            ])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    }
}

impl Drop for PeerNamespace {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["link", "del", &self.host_link])
            .status();
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .status();
    }
}

#[test]
fn by_default_the_server_listens_on_loopback_only() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(
        &["--live", "--trials", "100000", "--trial-time", "0.5"],
        "loopback",
    );
    let address = run.live_address();
    assert_eq!(
        address,
        SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::LOCALHOST, 8765))
    );

    // The kernel's word: one listener on port 8765, on 127.0.0.1, not on
    // a wildcard (0.0.0.0 or ::) that every interface would reach.
    let found = listeners(8765);
    assert_eq!(
        found,
        vec!["0100007F".to_string()],
        "listeners on 8765: {found:?}"
    );
    // Reachable on 127.0.0.1, refused on another loopback address, which a
    // wildcard socket would accept.
    let timeout = Duration::from_secs(2);
    assert!(TcpStream::connect_timeout(&address, timeout).is_ok());
    let other = SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::new(127, 0, 0, 2), 8765));
    assert!(TcpStream::connect_timeout(&other, timeout).is_err());

    run.interrupt();
    let (ok, output, dir) = run.wait();
    assert!(ok, "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// From another host's side: a namespace of our own that reaches this
/// machine on a non-loopback address, and finds no live view there.
#[test]
#[ignore = "needs root and iproute2 (ip netns) for a peer namespace; run with -- --include-ignored"]
fn no_other_host_reaches_the_default_live_view() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(
        &["--live", "--trials", "100000", "--trial-time", "0.5"],
        "peer",
    );
    assert_eq!(
        run.live_address(),
        SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::LOCALHOST, 8765))
    );
    match PeerNamespace::create() {
        Ok(peer) => {
            // The probe works: a wildcard listener is reached through it.
            let control = std::net::TcpListener::bind("0.0.0.0:0").unwrap();
            let control_port = control.local_addr().unwrap().port();
            assert!(
                peer.connects(control_port),
                "the probe reaches no wildcard listener: the check below would prove nothing"
            );
            assert!(
                !peer.connects(8765),
                "the live view was reached on {}:8765, a non-loopback address",
                peer.host_address
            );
        }
        Err(e) => panic!("no network namespace for the non-loopback probe: {e}"),
    }
    run.interrupt();
    let (ok, output, dir) = run.wait();
    assert!(ok, "{output}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every message path the layout plots or shows names a topic the run
/// publishes and, on the log's topics, a field its schema has: the same
/// layout then works live and on a recorded log.
#[test]
fn the_layout_names_real_topics_and_fields() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/foxglove-layout.json"
    );
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let pool = prost_reflect::DescriptorPool::decode(tether_rig::log::FILE_DESCRIPTOR_SET).unwrap();
    let mut paths = Vec::new();
    for (id, config) in layout["configById"].as_object().unwrap() {
        for p in config["paths"].as_array().into_iter().flatten() {
            paths.push((id.clone(), p["value"].as_str().unwrap().to_string()));
        }
        for key in ["topicPath", "topicToRender"] {
            if let Some(topic) = config[key].as_str() {
                paths.push((id.clone(), topic.to_string()));
            }
        }
    }
    let mut panels = std::collections::BTreeSet::new();
    for (id, path) in &paths {
        panels.insert(id.split('!').next().unwrap().to_string());
        let (topic, fields) = match path[1..].find('.') {
            Some(i) => (&path[..=i], Some(&path[i + 2..])),
            None => (path.as_str(), None),
        };
        if topic == foxglove_view::POSE_TOPIC || topic == foxglove_view::LOG_TOPIC {
            assert!(fields.is_none(), "{id}: {path}");
            continue;
        }
        let (_, schema) = topics::ALL
            .iter()
            .find(|(t, _)| *t == topic)
            .unwrap_or_else(|| panic!("{id}: {topic} is not a topic of the log"));
        let mut message = pool.get_message_by_name(schema).unwrap();
        for name in fields.into_iter().flat_map(|f| f.split('.')) {
            let field = message
                .get_field_by_name(name)
                .unwrap_or_else(|| panic!("{id}: {path}: {schema} has no field {name}"));
            if let prost_reflect::Kind::Message(inner) = field.kind() {
                message = inner;
            }
        }
    }
    // States, forces, cueing error and flight status are plotted.
    for wanted in [
        "/flight/state.alpha_rad",
        "/flight/state.speed_m_per_s",
        "/flight/state.theta_rad",
        "/body/wrench.z_n",
        "/cueing/error.alpha_rad",
        "/flight/detector.flying",
    ] {
        assert!(
            paths.iter().any(|(_, p)| p == wanted),
            "{wanted} is not plotted"
        );
    }
    // And the 3-D view follows the body frame the pose is published in.
    let three_d = layout["configById"]
        .as_object()
        .unwrap()
        .iter()
        .find(|(id, _)| id.starts_with("3D!"))
        .expect("a 3-D panel");
    assert_eq!(three_d.1["followTf"], foxglove_view::BODY_FRAME);
    assert!(panels.contains("RosOut"), "a log panel on /log: {panels:?}");
}

/// `[run.live]` in the rig config starts the view as `--live` does, and a
/// bad address there is refused naming the key, before anything runs.
#[test]
fn the_config_key_starts_the_live_view_and_a_bad_address_is_named() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let base = std::fs::read_to_string(SIM_IDEAL).unwrap();
    let dir = common::fresh_dir("foxglove-configs");
    let good = dir.join("live.toml");
    std::fs::write(
        &good,
        format!("{base}\n[run.live]\naddress = \"127.0.0.1:0\"\nrate_hz = 100.0\n"),
    )
    .unwrap();
    let mut run = Run::start_with(&good, &["--duration", "0.5"], "config");
    let line = run.wait_for(
        "live view: Foxglove WebSocket on ws://127.0.0.1:",
        Duration::from_secs(60),
    );
    assert!(line.contains("100 samples/s"), "{line}");
    let (ok, output, out) = run.wait();
    assert!(ok, "{output}");
    assert!(output.contains("records published"), "{output}");
    let _ = std::fs::remove_dir_all(&out);

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, format!("{base}\n[run.live]\naddress = \"nowhere\"\n")).unwrap();
    let (ok, output, out) = Run::start_with(&bad, &["--duration", "0.5"], "bad-config").wait();
    assert!(!ok, "{output}");
    assert!(output.contains("address"), "{output}");
    assert!(!output.contains("live view:"), "{output}");
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A client that has stopped reading when the run ends does not hold the
/// run up: the server's shutdown gives it a moment, not its socket's
/// time-out (which had kept a run waiting some 40 s).
#[test]
#[ignore = "needs Node and `npm ci` in tests/foxglove; run with -- --include-ignored"]
fn a_client_stalled_at_the_end_does_not_hold_the_run_up() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    require_client();
    // Every sample, on the fast in-process rig: far more than the socket
    // buffers of a client that does not read.
    let mut run = Run::start(
        &[
            "--live",
            "127.0.0.1:0",
            "--live-rate-hz",
            "10000",
            "--trials",
            "100000",
            "--trial-time",
            "0.5",
            "--duration",
            "60",
        ],
        "end-stall",
    );
    let address = run.live_address();
    let child = client(
        address,
        &["--until-close", "--min-states", "1", "--timeout-s", "300"],
    );
    let pid = Pid::from_raw(child.id() as i32);
    std::thread::sleep(Duration::from_millis(1000));
    kill(pid, Signal::SIGSTOP).unwrap();
    run.wait_for("log: ", Duration::from_secs(120));
    let summary_seen = Instant::now();
    let line = run.wait_for("records published", Duration::from_secs(120));
    let shutdown = summary_seen.elapsed();
    kill(pid, Signal::SIGCONT).unwrap();
    let (ok, output, dir) = run.wait();
    let _ = client_result(child);
    eprintln!("{line}; the server's shutdown took {shutdown:?}");
    assert!(ok, "{output}");
    assert!(
        shutdown < Duration::from_secs(5),
        "shutdown took {shutdown:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
