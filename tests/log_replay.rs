//! The log's promise: `tether replay` re-runs a logged minute of
//! closed-loop flight (noise, injected faults, a rest bout) and finds every
//! state and command identical bit for bit, and a log with one count
//! changed is caught at that sample.

use std::path::{Path, PathBuf};
use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;

fn tether(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(args)
        .output()
        .unwrap()
}

fn text(out: &std::process::Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// A minute on the simulated rig: sensor noise, turbulence, wing-beat
/// wander, a rest bout at 20–22 s, bias jumps at 30 s and 40 s (a following
/// error needs the mock's link) and a saturated channel at 59 s (which ends the session).
fn noisy_faulty_minute(dir: &Path) -> PathBuf {
    let ideal = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap();
    assert!(ideal.contains("rest_bouts_s = []"));
    let config = ideal.replace("rest_bouts_s = []", "rest_bouts_s = [[20.0, 22.0]]")
        + r#"
[[sim.faults]]
kind = "bias_jump"
step = [1e-3, 0.0, -1e-3, 0.0, 2e-5, 0.0]
at_s = 30.0

[[sim.faults]]
kind = "bias_jump"
step = [-5e-4, 0.0, 5e-4, 0.0, -1e-5, 0.0]
at_s = 40.0

[[sim.faults]]
kind = "saturate_channel"
channel = 2
duration_s = 0.1
at_s = 59.0
"#;
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("faulty.toml");
    std::fs::write(&path, config).unwrap();
    let out = tether(&[
        "run",
        "--name",
        "run",
        "--rig",
        unique_rig().as_str(),
        "--config",
        path.to_str().unwrap(),
        "--trials",
        "100000",
        "--duration",
        "60",
        "--out-dir",
        dir.to_str().unwrap(),
    ]);
    // The saturated channel at 59 s stops the session: a sensor fault's
    // exit status.
    assert_eq!(
        out.status.code(),
        Some(tether_rig::cli::exit::ExitStatus::SensorFault as i32),
        "{}",
        text(&out)
    );
    dir.join("run.mcap")
}

/// A copy of `log` with one raw count of sample `sample` changed by one.
fn with_one_count_changed(log: &Path, copy: &Path, sample: u64) {
    let contents = read_log(log).unwrap();
    let bytes = std::fs::read(log).unwrap();
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(std::io::BufWriter::new(
            std::fs::File::create(copy).unwrap(),
        ))
        .unwrap();
    for a in &contents.attachments {
        writer
            .attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                data: std::borrow::Cow::Borrowed(&a.data),
            })
            .unwrap();
    }
    for (name, metadata) in &contents.metadata {
        writer
            .write_metadata(&mcap::records::Metadata {
                name: name.clone(),
                metadata: metadata.clone(),
            })
            .unwrap();
    }
    let mut changed = 0;
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let mut message = message.unwrap();
        if message.channel.topic == topics::RAW.0 {
            let mut raw: pb::RawSample = prost::Message::decode(&message.data[..]).unwrap();
            if raw.sample == sample {
                raw.fz_counts += 1;
                message.data = std::borrow::Cow::Owned(prost::Message::encode_to_vec(&raw));
                changed += 1;
            }
        }
        writer.write(&message).unwrap();
    }
    writer.finish().unwrap();
    assert_eq!(changed, 1);
}

#[test]
fn replay_reproduces_a_noisy_faulty_minute_bit_for_bit_and_catches_one_changed_count() {
    let dir = common::fresh_dir("replay");
    let log = noisy_faulty_minute(&dir);

    // What the log holds: nearly a minute, the rest bout, the faults.
    let contents = read_log(&log).unwrap();
    assert!(contents.is_complete());
    let raw: Vec<pb::RawSample> = contents.decode_all(topics::RAW).unwrap();
    let states: Vec<pb::State> = contents.decode_all(topics::STATE).unwrap();
    let events: Vec<pb::Event> = contents.decode_all(topics::EVENTS).unwrap();
    assert!(raw.len() > 590_000, "{} samples", raw.len());
    let of_kind = |kind: pb::event::Kind| events.iter().filter(move |e| e.kind == kind as i32);
    assert_eq!(of_kind(pb::event::Kind::InjectedFault).count(), 3);
    let landings: Vec<u64> = of_kind(pb::event::Kind::Flight)
        .filter(|e| e.code == 0)
        .map(|e| e.sample)
        .collect();
    assert!(
        landings.iter().any(|&k| (200_000..206_000).contains(&k)),
        "the rest bout at 20 s is not in the log: {landings:?}"
    );
    assert!(
        of_kind(pb::event::Kind::Fault).any(|e| e.text.contains("SensorFault")),
        "the saturation ended the session"
    );

    // Every sample and state of the log re-run, and identical.
    let report = common::replay_report(&log);
    let replayed = common::replayed(&log);
    assert_eq!(
        (replayed.samples, replayed.states),
        (raw.len() as u64, states.len() as u64),
        "{replayed:?}\n{report}"
    );

    // One count changed, inside a trial after the bias jump: replay names
    // that very sample.
    let target = states
        .iter()
        .find(|s| s.sample > 300_500)
        .expect("a trial after the bias jump")
        .sample;
    let copy = dir.join("changed.mcap");
    with_one_count_changed(&log, &copy, target);
    let out = tether(&["replay", copy.to_str().unwrap()]);
    let report = text(&out);
    assert!(!out.status.success(), "{report}");
    let changed = tether_rig::run::replay::verify(&read_log(&copy).unwrap(), |_| {});
    assert!(
        matches!(
            changed,
            Err(tether_rig::run::replay::ReplayError::Mismatch { sample, .. }) if sample == target
        ),
        "{changed:?}\n{report}"
    );
    // What-if: the same samples through locust R's model, to a new log
    // that itself replays bit for bit.
    let whatif = dir.join("whatif.mcap");
    let model_r = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/models/locust-R.toml"
    );
    let out = tether(&[
        "replay",
        log.to_str().unwrap(),
        "--model",
        model_r,
        "--out",
        whatif.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let other = read_log(&whatif).unwrap();
    let other_states: Vec<pb::State> = other.decode_all(topics::STATE).unwrap();
    assert!(!other_states.is_empty());
    assert_ne!(
        other_states.len(),
        states.len(),
        "another model flies other trials from the same samples"
    );
    common::replay_report(&whatif);
    common::replayed(&whatif);

    // Class 2 from the log: the first trial's flow played to the platform.
    let out = tether(&["replay", log.to_str().unwrap(), "--to-platform"]);
    assert!(out.status.success(), "{}", text(&out));
    let played = read_log(&dir.join("run-playback.mcap")).unwrap();
    let feedback: Vec<pb::PlatformFeedback> = played.decode_all(topics::FEEDBACK).unwrap();
    let events: Vec<pb::Event> = played.decode_all(topics::EVENTS).unwrap();
    let start = events
        .iter()
        .find(|e| e.kind == pb::event::Kind::Segment as i32)
        .expect("the playback's start is marked")
        .sample;
    let first_trial: Vec<&pb::State> = states.iter().filter(|s| s.trial == 0).collect();
    // Sample start + i was given the flow of the trial's state i (the
    // ideal stage follows at once).
    for (i, state) in first_trial.iter().enumerate().step_by(97) {
        let f = &feedback[(start + i as u64) as usize];
        assert!(
            (f.achieved_alpha_rad - state.alpha_rad).abs() < 1e-9
                && (f.achieved_speed_m_per_s - state.speed_m_per_s).abs() < 1e-9,
            "playback sample {i}: {f:?} against {state:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
