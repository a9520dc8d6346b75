//! `tether run --model FILE`: the loop flies the given model while the
//! simulated insect stays the config's `[sim] locust`, so a fitted model is
//! rehearsed against locust G. Checked on a class 1 segment, where the
//! insect's forces depend on the flow and the insect only: flown with R's
//! model, the simulated G's true forces are G's (as a run without
//! `--model`), not R's (as a run of a config whose locust is R), while
//! the trim the run starts from is R's, from R's model file.

use std::path::{Path, PathBuf};
use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::model::{forward_flight, load_builtin};

use crate::common;
use common::{replay_report, unique_rig};

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const PROTOCOL: &str = "name = \"one\"\ntransition_pitch_rate_deg_per_s = 20.0\ntransition_speed_rate_m_per_s2 = 2.0\n[[segments]]\nlabel = \"speed 0\"\nalpha_deg = 7.0\nspeed_m_per_s = 3.5\nduration_s = 2.0\n";

/// One run of the protocol; the log's path.
fn fly(dir: &Path, name: &str, locust: &str, model: Option<&str>) -> PathBuf {
    let config = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap();
    assert!(config.contains("locust = \"G\""));
    let config_path = dir.join(format!("{name}.toml"));
    std::fs::write(
        &config_path,
        config.replace("locust = \"G\"", &format!("locust = \"{locust}\"")),
    )
    .unwrap();
    let protocol_path = dir.join("one.toml");
    std::fs::write(&protocol_path, PROTOCOL).unwrap();
    let mut command = Command::new(env!("CARGO_BIN_EXE_tether"));
    command
        .args([
            "run",
            "--as-fast-as-possible",
            "--rig",
            &unique_rig(),
            "--config",
        ])
        .arg(&config_path)
        .arg("--protocol")
        .arg(&protocol_path)
        .arg("--out-dir")
        .arg(dir)
        .args(["--name", name]);
    if let Some(model) = model {
        command.arg("--model").arg(format!(
            "{}/rig-config/models/locust-{model}.toml",
            env!("CARGO_MANIFEST_DIR")
        ));
    }
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.join(format!("{name}.mcap"))
}

/// The simulated insect's mean true X and Z over the recorded segment, N.
fn mean_true_force(log: &Path) -> (f64, f64) {
    let contents = read_log(log).unwrap();
    let events: Vec<pb::Event> = contents.decode_all(topics::EVENTS).unwrap();
    let segment: Vec<u64> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .map(|e| e.sample)
        .collect();
    assert_eq!(segment.len(), 2, "one segment, start and end");
    let truth: Vec<pb::Truth> = contents.decode_all(topics::TRUTH).unwrap();
    let inside: Vec<&pb::Truth> = truth
        .iter()
        .filter(|t| t.sample >= segment[0] && t.sample < segment[1])
        .collect();
    assert_eq!(inside.len() as u64, segment[1] - segment[0]);
    let n = inside.len() as f64;
    (
        inside.iter().map(|t| t.x_n).sum::<f64>() / n,
        inside.iter().map(|t| t.z_n).sum::<f64>() / n,
    )
}

#[test]
fn a_model_given_is_flown_against_the_configs_insect() {
    let dir = TempDir(common::fresh_dir("run-model"));
    std::fs::create_dir_all(&dir.0).unwrap();
    let g = fly(&dir.0, "g", "G", None);
    let g_flown_as_r = fly(&dir.0, "g-flown-as-r", "G", Some("R"));
    let r = fly(&dir.0, "r", "R", None);

    let contents = read_log(&g_flown_as_r).unwrap();
    assert_eq!(contents.meta("run", "locust"), Some("R"));
    assert_eq!(contents.meta("run", "config_locust"), Some("G"));
    assert!(contents.attachment("flight-model.toml").is_some());
    let trim_r = forward_flight(&load_builtin("R").unwrap()).unwrap();
    let trim_g = forward_flight(&load_builtin("G").unwrap()).unwrap();
    let logged: f64 = contents
        .meta("run", "trim_alpha_rad")
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(logged, trim_r.alpha);
    assert!((trim_r.alpha - trim_g.alpha).abs() > 1e-3);

    let (a, b, c) = (
        mean_true_force(&g),
        mean_true_force(&g_flown_as_r),
        mean_true_force(&r),
    );
    println!("mean true (X, Z): G {a:?}, G flown as R {b:?}, R {c:?}");
    for (name, pick) in [("X", 0), ("Z", 1)] {
        let get = |f: (f64, f64)| if pick == 0 { f.0 } else { f.1 };
        let (insect, flown, other) = (get(a), get(b), get(c));
        assert!(
            (flown - insect).abs() < 0.1 * (other - insect).abs(),
            "{name}: G flown as R {flown}, G {insect}, R {other}"
        );
    }
    // The log replays as flown: both models are in it.
    replay_report(&g_flown_as_r);
}
