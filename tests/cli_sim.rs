//! `tether sim` as a user runs it: the real binary, real files.

use crate::common;

use std::path::Path;
use std::process::Command;

fn tether(args: &[&str], out_dir: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(args)
        .arg("--out-dir")
        .arg(out_dir)
        .output()
        .expect("run tether")
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    common::fresh_dir(&format!("cli-{name}"))
}

#[test]
fn figure_8_writes_csv_and_png_consistent_with_the_library() {
    let dir = temp_dir("fig8");
    let out = tether(&["sim", "--figure", "8"], &dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let png = std::fs::read(dir.join("sim-fig8.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let csvs: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    assert_eq!(csvs.len(), 6, "R, G, B at u_e ± 0.001");
    // Each CSV ends where the run left the fitted envelope (U in 2–5.5
    // m/s, alpha in 0–14°): its last row is on the boundary.
    for csv in &csvs {
        let text = std::fs::read_to_string(csv).unwrap();
        let last: Vec<f64> = text
            .lines()
            .last()
            .unwrap()
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        let (alpha_deg, speed) = (last[6].to_degrees(), last[7]);
        let on_boundary = [
            alpha_deg.abs(),
            (alpha_deg - 14.0).abs(),
            (speed - 2.0).abs(),
            (speed - 5.5).abs(),
        ]
        .iter()
        .any(|d| *d < 1e-6);
        assert!(
            on_boundary,
            "{}: last row alpha {alpha_deg} deg, U {speed}",
            csv.display()
        );
    }
    // The log holds the same states as the CSVs, one trial a run, on the
    // channel a rig's log uses; the CSVs are in run order by their names.
    let log = tether_rig::log::read_log(&dir.join("sim-fig8.mcap")).unwrap();
    let states: Vec<tether_rig::log::schema::State> =
        log.decode_all(tether_rig::log::topics::STATE).unwrap();
    let mut csvs = csvs;
    csvs.sort();
    for (trial, csv) in csvs.iter().enumerate() {
        let rows: Vec<Vec<f64>> = std::fs::read_to_string(csv)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        let logged: Vec<_> = states.iter().filter(|s| s.trial == trial as u32).collect();
        assert_eq!(rows.len(), logged.len(), "{}", csv.display());
        // The CSV prints 13 significant digits; the log keeps every bit.
        for (row, state) in rows.iter().zip(logged) {
            let logged = [
                state.u_m_per_s,
                state.w_m_per_s,
                state.q_rad_per_s,
                state.theta_rad,
            ];
            for (printed, exact) in row[2..6].iter().zip(logged) {
                assert!(
                    (printed - exact).abs() <= 1e-12 * exact.abs().max(1.0),
                    "{}: {printed} against {exact}",
                    csv.display()
                );
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sweep_over_t0_reports_persistence_for_each_release_phase() {
    let dir = temp_dir("sweep");
    let out = tether(
        &[
            "sim",
            "--locust",
            "G",
            "--sweep-t0",
            "10",
            "--duration",
            "3",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("most persistent: t0 ="), "{stdout}");
    let csv = std::fs::read_to_string(dir.join("sim-sweep-t0.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 10);
    // t0 spans one 50 ms wing beat in steps of 5 ms.
    let t0s: Vec<f64> = rows
        .iter()
        .map(|r| r.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    for (i, t0) in t0s.iter().enumerate() {
        assert!((t0 - 0.005 * i as f64).abs() < 1e-9);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_a_clear_error_not_a_panic() {
    let dir = temp_dir("bad");
    let out = tether(&["sim", "--locust", "Q"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("no built-in locust \"Q\""), "{stderr}");

    let model = dir.with_extension("toml");
    std::fs::write(&model, "name = \"X\"\n[reference]\nalpha_ref_deg = 7.0\n").unwrap();
    let out = tether(&["sim", "--model", model.to_str().unwrap()], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(model.to_str().unwrap()) && stderr.contains("U_ref_m_per_s"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"));

    let out = tether(&["sim", "--duration=-1"], &dir);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--duration must be positive"));
    let _ = std::fs::remove_file(&model);
    let _ = std::fs::remove_dir_all(&dir);
}
