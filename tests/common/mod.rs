//! What the end-to-end tests share.

/// A rig name of this test's own: runs in parallel must not share one
/// (a second run on a rig refuses to start).
#[allow(dead_code)]
pub fn unique_rig() -> String {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("test-{}-{n}", std::process::id())
}

/// A child process (a mock device) killed and reaped when the test is
/// done with it, however the test ends.
#[allow(dead_code)]
pub struct KilledOnDrop(pub std::process::Child);

impl Drop for KilledOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// What a mock announces on its first two lines after `first` and
/// `second` (its ports, say); the rest of its output is drained, so that
/// it never blocks on a full pipe.
#[allow(dead_code)]
pub fn announced(child: &mut std::process::Child, first: &str, second: &str) -> (String, String) {
    use std::io::BufRead;
    let stdout = child.stdout.take().expect("the mock's stdout is not piped");
    let mut lines = std::io::BufReader::new(stdout).lines();
    let mut next = |prefix: &str| {
        let line = lines.next().expect("mock announced nothing").unwrap();
        line.strip_prefix(prefix)
            .unwrap_or_else(|| panic!("unexpected announcement {line:?}"))
            .to_string()
    };
    let pair = (next(first), next(second));
    std::thread::spawn(move || for _ in lines {});
    pair
}

/// An empty directory of this test's own, removed with everything in it
/// when dropped, however the test ends.
#[allow(dead_code)]
pub struct TempDir(std::path::PathBuf);

#[allow(dead_code)]
impl TempDir {
    pub fn new(label: &str) -> Self {
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Self(fresh_dir(&format!("{label}-{n}")))
    }

    pub fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// How a child process ended by itself; a child still running after
/// `hang` fails the test (the bound only catches a hang: it is never what
/// a test measures).
#[allow(dead_code)]
pub fn exit_status_within(
    child: &mut std::process::Child,
    hang: std::time::Duration,
) -> std::process::ExitStatus {
    let deadline = std::time::Instant::now() + hang;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the child (pid {}) did not exit within {hang:?}",
            child.id()
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// An empty directory of this test's own, under this process's scratch
/// root (see `scratch_root`).
#[allow(dead_code)]
pub fn fresh_dir(label: &str) -> std::path::PathBuf {
    let dir = scratch_root().join(label);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Where this test process keeps its files: a folder named for its pid in
/// cargo's scratch space for tests (inside `target/`), not the system's
/// temp dir. The folders of processes that have ended are removed the first
/// time a test asks, so however a run ended (a panic, a fit's logs held in
/// a static for the whole binary), what it left is bounded by one run.
/// A fit test alone flies 0.8 GB of logs; left in /tmp run after run,
/// such files filled a shared disk and CI's linker died of SIGBUS.
#[allow(dead_code)]
pub fn scratch_root() -> &'static std::path::Path {
    static ROOT: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    ROOT.get_or_init(|| {
        let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("tether-tests");
        for entry in std::fs::read_dir(&base).into_iter().flatten().flatten() {
            let owner = entry
                .file_name()
                .to_str()
                .and_then(|n| n.parse::<u32>().ok());
            if let Some(pid) = owner
                && !std::path::Path::new(&format!("/proc/{pid}")).exists()
            {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
        let root = base.join(std::process::id().to_string());
        std::fs::create_dir_all(&root).unwrap();
        root
    })
}

/// One lockstep pair (host and mock balance) at a time within a test
/// binary: the mock is not real-time, and several pairs on two cores
/// starve each other's mock past its timeouts.
#[allow(dead_code)]
pub fn one_mock_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// The stream watchdog for runs over the mock whose subject is not the
/// watchdog. A loaded machine starves the mock process of the CPU, and the
/// default of 500 ms then calls it failed: CI once saw a 487 ms silence,
/// and a run stopped on STREAM STALL in its 4,550th sample. Lockstep
/// results are clocked by samples, so the wait costs nothing else.
#[allow(dead_code)]
pub const STARVED_MOCK_WATCHDOG: [&str; 2] = ["--stream-watchdog-ms", "3000"];

/// A run's standard output, once its exit status says it succeeded (else
/// a panic with both of its outputs).
#[allow(dead_code)]
pub fn succeeded(out: &std::process::Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// A free-running closed loop's output, once it ended as planned (exit
/// 0) or on the end issue 27 leaves open: a SENSOR FAULT (exit 10) within
/// 10 ms of samples after the log's warning that setpoints were withheld
/// or that the platform's stages left the host's model (a setpoint it
/// dropped). Such a link event on this loaded machine steps the stages
/// off the line the platform's latch continues, and the step can clip
/// the balance (docs/2026-12-25-wire-v3-latch-braking.md, "What is
/// left"). A SENSOR FAULT with no such warning before it, or any other
/// end, is a failure, with both outputs.
#[allow(dead_code)]
pub fn ended_as_planned_or_on_a_link_event(
    out: &std::process::Output,
    log: &std::path::Path,
) -> String {
    use tether_rig::log::schema::event::Kind;
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let after_a_link_event = || {
        let events = tether_rig::log::read_log(log)
            .ok()?
            .decode_all::<tether_rig::log::schema::Event>(tether_rig::log::topics::EVENTS)
            .ok()?;
        let fault = events
            .iter()
            .find(|e| e.kind == Kind::Fault as i32 && e.text == "SensorFault")?;
        let link_event = |e: &&tether_rig::log::schema::Event| {
            e.kind == Kind::Warning as i32
                && (e.text == tether_rig::run::link::WITHHELD
                    || e.text == tether_rig::run::link::OFF_MODEL)
        };
        let warned = events
            .iter()
            .filter(link_event)
            .rfind(|e| e.sample <= fault.sample)?;
        Some(fault.sample - warned.sample <= 100)
    };
    assert!(
        out.status.success()
            || (out.status.code() == Some(10) && after_a_link_event() == Some(true)),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// `tether replay` on a log: it must rebuild the run from the log alone
/// and find every state and command identical. Returns its report.
#[allow(dead_code)]
pub fn replay_report(log: &std::path::Path) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("replay")
        .arg(log)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() && report.contains(" 0 mismatches"),
        "{report}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    report
}

/// How fast a run reacted to a fault that began after sample `onset`:
/// the first fault event's sample, and the wall time from the host's
/// receipt of `onset` to the loop's raising of the event, ms. Printed, so
/// the fault matrix's timings are on record in the test output.
#[allow(dead_code)]
pub fn reaction(log: &std::path::Path, onset: u64) -> (u64, f64) {
    reaction_of(log, onset, tether_rig::log::schema::event::Kind::Fault, "")
}

/// As [`reaction`], for the first event of `kind` whose text contains
/// `text` at or after `onset`.
#[allow(dead_code)]
pub fn reaction_of(
    log: &std::path::Path,
    onset: u64,
    kind: tether_rig::log::schema::event::Kind,
    text: &str,
) -> (u64, f64) {
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};
    let contents = read_log(log).unwrap();
    let raw: Vec<pb::RawSample> = contents.decode_all(topics::RAW).unwrap();
    let events: Vec<pb::Event> = contents.decode_all(topics::EVENTS).unwrap();
    let reaction = events
        .iter()
        .find(|e| e.kind == kind as i32 && e.sample >= onset && e.text.contains(text))
        .unwrap_or_else(|| panic!("no {kind:?} event {text:?} in the log after sample {onset}"));
    let received = raw
        .iter()
        .find(|r| r.sample == onset)
        .expect("the onset sample is not in the log")
        .host_receive_ns;
    let wall_ms = reaction.host_ns.saturating_sub(received) as f64 / 1e6;
    println!(
        "{}: {:?} at sample {} ({} after the onset at {onset}), {wall_ms:.2} ms of wall time after the host received sample {onset}",
        log.display(),
        reaction.text,
        reaction.sample,
        reaction.sample.saturating_sub(onset)
    );
    (reaction.sample, wall_ms)
}

/// A run's standard output, once its exit status is `status` (else a
/// panic with both of its outputs): the exit status contract
/// (docs/exit-codes.md).
#[allow(dead_code)]
pub fn exited(out: &std::process::Output, status: tether_rig::cli::exit::ExitStatus) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert_eq!(
        out.status.code(),
        Some(status as i32),
        "expected exit status {} ({status:?})\n{stdout}\n{}",
        status as u8,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The stages table docs/hardware.md writes out as the preset
/// "realistic", keyed under `section` (`platform.stages`, or
/// `sim.actuators` for the simulated rig).
#[allow(dead_code)]
pub fn documented_stages_table(section: &str) -> String {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/hardware.md")).unwrap();
    let from = doc
        .find("The preset `\"realistic\"` is exactly this table")
        .expect("docs/hardware.md no longer writes out the preset");
    let block = doc[from..]
        .split("```toml\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("the preset's toml block");
    block.replace("[platform.stages.", &format!("[{section}."))
}

/// `config` with its line `stages_line` (`stages = "realistic"`) replaced
/// by `table` at its end, where TOML lets a table go.
#[allow(dead_code)]
pub fn with_stages_table(config: &str, stages_line: &str, table: &str) -> String {
    let line = format!("{stages_line}\n");
    assert!(config.contains(&line), "no {stages_line:?} to replace");
    format!("{}\n{table}", config.replacen(&line, "", 1))
}

/// A pitch stage that is not the reference rig's (60 Hz, ζ 0.5, 1 ms
/// delay; surge, heave and fan the reference's), as a table keyed under
/// `section`.
#[allow(dead_code)]
pub fn third_party_stages_table(section: &str) -> String {
    let mut table = documented_stages_table(section);
    // The pitch stage's keys come first in the table.
    for (from, to) in [
        ("bandwidth_hz = 100.0", "bandwidth_hz = 60.0"),
        ("damping = 0.7", "damping = 0.5"),
        ("delay_s = 0.0005", "delay_s = 0.001"),
    ] {
        assert!(table.contains(from), "{from:?}");
        table = table.replacen(from, to, 1);
    }
    table
}

/// A run's events from its log, in the order written (a log that cannot
/// be read panics with its error).
#[allow(dead_code)]
pub fn events(log: &std::path::Path) -> Vec<tether_rig::log::schema::Event> {
    tether_rig::log::read_log(log)
        .and_then(|contents| contents.decode_all(tether_rig::log::topics::EVENTS))
        .unwrap_or_else(|e| panic!("{}: {e}", log.display()))
}

/// How each trial of a run's log ended, in order, from its TRIAL_END
/// events: what the summary's table prints, read from the log.
#[allow(dead_code)]
pub fn trial_ends(log: &std::path::Path) -> Vec<tether_rig::control::TrialEnd> {
    use tether_rig::log::schema as pb;
    let events = events(log);
    events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::TrialEnd as i32)
        .filter_map(|e| tether_rig::log::writer::trial_end_from_code(e.code))
        .collect()
}

/// What a run's summary prints as "lost or rejected N", read from its
/// log: the samples the wire lost or rejected (missing from the sequence,
/// or filled by the gap policy), as the loop's per-second statistics
/// count them so far, in the window of the run's last samples (the file
/// need not hold the windows in order: the last, written at the log's
/// end, can come first).
#[allow(dead_code)]
pub fn lost_or_rejected(log: &std::path::Path) -> u64 {
    use tether_rig::log::schema as pb;
    let contents = tether_rig::log::read_log(log).unwrap();
    let stats: Vec<pb::LoopStats> = contents.decode_all(tether_rig::log::topics::STATS).unwrap();
    stats
        .iter()
        .max_by_key(|s| s.first_sample)
        .unwrap_or_else(|| panic!("{}: no loop statistics", log.display()))
        .wire_lost
}

/// The host's stage model held against the platform's feedback, from the
/// log's `stage_model` metadata (what the summary prints as "stage model
/// against the platform's feedback"): the frames compared, the worst
/// divergence (mrad) and the count beyond the threshold.
#[allow(dead_code)]
pub fn stage_model_in_log(log: &std::path::Path) -> (f64, f64, f64) {
    let contents = tether_rig::log::read_log(log).unwrap();
    let value = |key: &str| -> f64 {
        contents
            .meta("stage_model", key)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{}: no stage_model.{key}", log.display()))
    };
    let figures = (
        value("feedback_frames"),
        1e3 * value("worst_pitch_rad"),
        value("beyond_threshold"),
    );
    println!(
        "{}: stage model against the platform's feedback: {} frames, worst {:.3} mrad, {} beyond the threshold",
        log.display(),
        figures.0,
        figures.1,
        figures.2
    );
    figures
}

/// What `tether replay` reports of `log`, as its typed report: the loop
/// re-run on the log's samples, every state and command compared bit for
/// bit (a mismatch, or any other failure, panics with its error).
#[allow(dead_code)]
pub fn replayed(log: &std::path::Path) -> tether_rig::run::replay::ReplayReport {
    let contents = tether_rig::log::read_log(log).unwrap();
    tether_rig::run::replay::verify(&contents, |_| {})
        .unwrap_or_else(|e| panic!("{}: replay failed: {e}", log.display()))
}

/// Whatever a run's summary would print as a FAULT, from its log: its
/// fault events, and the trials it says a fault ended (a sensor, stream,
/// platform or log fault).
#[allow(dead_code)]
pub fn faults_in_log(log: &std::path::Path) -> Vec<tether_rig::log::schema::Event> {
    use tether_rig::control::TrialEnd;
    use tether_rig::log::schema as pb;
    let events = events(log);
    events
        .into_iter()
        .filter(|e| {
            e.kind == pb::event::Kind::Fault as i32
                || (e.kind == pb::event::Kind::TrialEnd as i32
                    && matches!(
                        tether_rig::log::writer::trial_end_from_code(e.code),
                        Some(
                            TrialEnd::SensorFault
                                | TrialEnd::StreamStall
                                | TrialEnd::StreamGap
                                | TrialEnd::StreamDegraded
                                | TrialEnd::PlatformFault
                                | TrialEnd::LogLost
                        )
                    ))
        })
        .collect()
}

/// What a run's summary prints as "saturated samples in trials N", from
/// its log: the samples with a state (in a trial) whose raw status marks
/// a saturated channel (bits 0 to 5).
#[allow(dead_code)]
pub fn saturated_samples_in_trials(log: &std::path::Path) -> usize {
    use tether_rig::log::schema as pb;
    use tether_rig::log::topics;
    let log = tether_rig::log::read_log(log).unwrap();
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let saturated: std::collections::HashSet<u64> = raw
        .iter()
        .filter(|r| r.status & 0x3f != 0)
        .map(|r| r.sample)
        .collect();
    states
        .iter()
        .filter(|s| saturated.contains(&s.sample))
        .count()
}

/// What a run's summary prints as "closed loop released at sample N",
/// from its log: the samples of the link's own holds and releases, with
/// each one's operator command code and whether replay re-applies it.
#[allow(dead_code)]
pub fn link_holds(log: &std::path::Path) -> Vec<(u64, i64, bool)> {
    use tether_rig::log::schema as pb;
    let events = events(log);
    events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::LinkHold as i32)
        .map(|e| (e.sample, e.code, e.external))
        .collect()
}

/// What a run's summary prints as "stopped by the operator", from its
/// log: the samples of its external operator events whose code is the
/// operator's stop.
#[allow(dead_code)]
pub fn operator_stops(log: &std::path::Path) -> Vec<u64> {
    use tether_rig::log::schema as pb;
    let stop = i64::from(tether_rig::control::OperatorCommand::Stop.code());
    let events = events(log);
    events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Operator as i32 && e.external && e.code == stop)
        .map(|e| e.sample)
        .collect()
}
