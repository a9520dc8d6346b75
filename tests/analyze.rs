//! `tether analyze`: the seed's fixed points (§5.3) from the model files,
//! and the command as a user runs it.

use crate::common;

use std::path::Path;
use std::process::Command;

use tether_rig::analysis::{AnalysisOptions, FixedPointKind, analyze};
use tether_rig::model::load_builtin;

#[test]
fn fixed_points_are_classified_as_the_seed_finds_them() {
    // §5.3: for R and B both fixed points are unstable foci; for G, F1 is
    // unstable and F2 a stable focus. In four dimensions a point with a
    // spiralling pair and roots of both signs is strictly a saddle-focus;
    // the seed, reading 3-D plots, calls every spiralling point a focus,
    // so that is what is compared, and the strict class is reported.
    for name in ["R", "G", "B"] {
        let model = load_builtin(name).unwrap();
        let a = analyze(&model, &AnalysisOptions::default()).unwrap();
        for label in ["F1", "F2"] {
            let f = a.fixed_point(label).unwrap();
            println!(
                "{name} {label}: {} ({}-D unstable manifold)",
                f.class.label(),
                f.class.unstable_manifold_dimension
            );
        }
        let f1 = &a.fixed_point("F1").unwrap().class;
        let f2 = &a.fixed_point("F2").unwrap().class;
        assert!(a.equilibria[0].forward_flight && !a.equilibria[1].forward_flight);
        assert!(!f1.stable && f1.spiralling, "{name} F1: {f1:?}");
        assert!(f1.unstable_manifold_dimension >= 1);
        if name == "G" {
            assert!(f2.stable, "G F2: {f2:?}");
            assert_eq!(f2.kind, FixedPointKind::Focus, "G F2: {f2:?}");
            assert_eq!(f2.stable_manifold_dimension, 4);
        } else {
            assert!(!f2.stable && f2.spiralling, "{name} F2: {f2:?}");
        }
    }
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    common::fresh_dir(&format!("analyze-{name}"))
}

fn tether(args: &[&str], out_dir: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("analyze")
        .args(args)
        .arg("--out-dir")
        .arg(out_dir)
        .output()
        .expect("run tether")
}

#[test]
fn tether_analyze_writes_the_report_json_and_figures() {
    let dir = temp_dir("g");
    let out = tether(
        &[
            "--locust",
            "G",
            "--steps",
            "4",
            "--sweep-t0",
            "8",
            "--sweep-du",
            "0,0.01",
            "--sweep-duration",
            "1",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for section in [
        "F1 (forward flight)",
        "short period",
        "NLTI fixed points",
        "near F2: asymptotically orbitally stable",
        "Continuation of the orbit near F1 in M_q",
        "most persistent t0",
    ] {
        assert!(stdout.contains(section), "missing {section:?} in\n{stdout}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("analyze.json")).unwrap()).unwrap();
    let g = &json["locusts"][0];
    assert_eq!(g["model"]["name"], "G");
    // The JSON carries what the library computes.
    let library = analyze(&load_builtin("G").unwrap(), &AnalysisOptions::default()).unwrap();
    let orbit = library.orbit_near("F2").unwrap();
    let json_orbit = g["orbits"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["near"] == "F2")
        .unwrap();
    assert_eq!(
        json_orbit["asymptotically_stable"],
        orbit.asymptotically_stable
    );
    for (m, j) in orbit
        .moduli
        .iter()
        .zip(json_orbit["moduli"].as_array().unwrap())
    {
        assert!((m - j.as_f64().unwrap()).abs() < 1e-12);
    }
    assert_eq!(g["continuation"]["points"].as_array().unwrap().len(), 5);
    assert_eq!(g["sweep"]["rows"].as_array().unwrap().len(), 2);
    let figures = g["figures"].as_array().unwrap();
    assert_eq!(figures.len(), 3, "{figures:?}");
    for f in figures {
        let png = std::fs::read(f.as_str().unwrap()).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = temp_dir("bad");
    let out = tether(&["--locust", "Q", "--no-figures"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("no built-in locust") && stderr.contains("\"Q\""),
        "{stderr}"
    );
    let out = tether(&["--model", "/nonexistent/locust.toml"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("/nonexistent/locust.toml"),
        "{stderr}"
    );
    let out = tether(&["--continuation", "x-q", "--no-figures"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--to"), "{stderr}");
    let out = tether(&["--from=1e-6", "--to=1e-6", "--no-figures"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("range is empty"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
