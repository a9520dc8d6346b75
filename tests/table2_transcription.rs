//! Every number of Table 2 in `rig-config/models/` against the seed text
//! itself: 3 locusts × 9 harmonics × 9 series × (c_n, phi_n) = 486.
//!
//! The seed lives in `../shared/seed/` beside the checkout (as in CI).
//! Elsewhere, `TETHER_SEED` may point at it; without it the test says so
//! and passes, except under CI, where a missing seed is a failure.

use std::path::PathBuf;

use tether_rig::model::{SERIES_NAMES, load_builtin};

fn seed_path() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("TETHER_SEED") {
        return Some(PathBuf::from(p));
    }
    let beside =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/seed/000_239e79b5197cc6e5.txt");
    beside.exists().then_some(beside)
}

/// One printed row: `(c_n, phi_n)` for each of the nine series.
type PrintedRow = Vec<(f64, Option<f64>)>;

/// Table 2's rows for each locust, split on the seed's tabs: `(c, phi)`
/// per series, with `None` for the printed dash.
fn seed_table_2(text: &str) -> Vec<(String, Vec<PrintedRow>)> {
    let start = text
        .find("Table 2. Fourier series coefficients")
        .expect("Table 2 caption in the seed");
    let mut locusts: Vec<(String, Vec<PrintedRow>)> = Vec::new();
    for line in text[start..].lines() {
        let trimmed = line.trim();
        if ["R", "G", "B"].contains(&trimmed) {
            locusts.push((trimmed.to_string(), Vec::new()));
            continue;
        }
        let Some((_, rows)) = locusts.last_mut() else {
            continue;
        };
        let cells: Vec<&str> = line
            .split('\t')
            .map(str::trim)
            .filter(|c| !c.is_empty())
            .collect();
        if cells.len() != 19 || cells[0].parse::<usize>().ok() != Some(rows.len()) {
            if rows.len() == 9 && locusts.len() == 3 {
                break;
            }
            continue;
        }
        let number = |s: &str| {
            s.replace('−', "-")
                .parse::<f64>()
                .unwrap_or_else(|_| panic!("bad cell {s:?}"))
        };
        rows.push(
            (0..9)
                .map(|s| {
                    let phi = cells[2 + 2 * s];
                    (number(cells[1 + 2 * s]), (phi != "—").then(|| number(phi)))
                })
                .collect(),
        );
    }
    locusts
}

#[test]
fn model_files_hold_table_2_exactly_as_printed() {
    let Some(path) = seed_path() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must have the seed beside the checkout"
        );
        eprintln!("seed paper not found beside the checkout; set TETHER_SEED to check Table 2");
        return;
    };
    let text = std::fs::read_to_string(&path).unwrap();
    let table = seed_table_2(&text);
    assert_eq!(table.len(), 3, "three locusts in Table 2");
    let scale = [1e-3, 1e-3, 1e-6, 1e-3, 1e-3, 1e-6, 1e-3, 1e-3, 1e-6];
    let mut checked = 0;
    for (name, rows) in &table {
        assert_eq!(rows.len(), 9, "locust {name}: harmonics 0..8");
        let model = load_builtin(name).unwrap();
        assert_eq!(model.table.harmonics, 8);
        for (n, row) in rows.iter().enumerate() {
            for (s, (c_printed, phi_printed)) in row.iter().enumerate() {
                let where_ = format!("locust {name}, {} n = {n}", SERIES_NAMES[s]);
                let c = model.table.c[s][n] / scale[s];
                assert!(
                    (c - c_printed).abs() < 1e-9,
                    "{where_}: c = {c}, seed prints {c_printed}"
                );
                checked += 1;
                match phi_printed {
                    None => assert_eq!(n, 0, "{where_}: only phi_0 is a dash"),
                    Some(p) => {
                        assert!((model.table.phi[s][n] - p).abs() < 1e-12, "{where_}: phi");
                    }
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 486);
}
