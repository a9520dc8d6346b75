//! `tether export LOG --csv DIR`: one CSV per channel, units in the
//! headers, and every value reads back to the bits the log holds.

use crate::common;

use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

#[test]
fn export_writes_a_csv_per_channel_whose_values_read_back_bit_for_bit() {
    let dir = common::fresh_dir("export");
    let tether = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    tether(&[
        "run",
        "--name",
        "run",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
        "--trials",
        "1",
        "--rig",
        &format!("export-{}", std::process::id()),
        "--out-dir",
        dir.to_str().unwrap(),
    ]);
    let csv_dir = dir.join("csv");
    tether(&[
        "export",
        dir.join("run.mcap").to_str().unwrap(),
        "--csv",
        csv_dir.to_str().unwrap(),
    ]);
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let read = |name: &str| -> (Vec<String>, Vec<Vec<String>>) {
        let text = std::fs::read_to_string(csv_dir.join(name)).unwrap();
        let mut lines = text.lines();
        let header = lines
            .next()
            .unwrap()
            .split(',')
            .map(str::to_string)
            .collect();
        let rows = lines
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect();
        (header, rows)
    };
    let column = |header: &[String], name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name:?} in {header:?}"))
    };

    // Every channel has its file, with as many rows as the log messages.
    for (topic, _) in topics::ALL {
        let name = format!("{}.csv", topic.trim_start_matches('/').replace('/', "_"));
        assert!(csv_dir.join(&name).exists(), "{name}");
    }
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    let (header, rows) = read("flight_state.csv");
    assert_eq!(rows.len(), states.len());
    let (u, alpha, t) = (
        column(&header, "u_m_per_s (m/s)"),
        column(&header, "alpha_rad (rad)"),
        column(&header, "time_s (s)"),
    );
    for (row, state) in rows.iter().zip(&states) {
        for (cell, value) in [
            (u, state.u_m_per_s),
            (alpha, state.alpha_rad),
            (t, state.time_s),
        ] {
            let parsed: f64 = row[cell].parse().unwrap();
            assert_eq!(parsed.to_bits(), value.to_bits(), "{row:?}");
        }
    }
    // Trials from 1, as the summary numbers them; the log counts from 0.
    let trial = column(&header, "trial");
    assert!(
        rows.iter()
            .zip(&states)
            .all(|(row, state)| row[trial].parse::<u32>().unwrap() == state.trial + 1)
    );
    // An event's kind by its name in the schema, not its number.
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let (header, rows) = read("events.csv");
    assert_eq!(rows.len(), events.len());
    assert!(!events.is_empty());
    let kind = column(&header, "kind");
    for (row, event) in rows.iter().zip(&events) {
        let name = pb::event::Kind::try_from(event.kind).unwrap().as_str_name();
        assert_eq!(row[kind], name, "{row:?}");
    }
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let (header, rows) = read("balance_raw.csv");
    assert_eq!(rows.len(), raw.len());
    let fz = column(&header, "fz_counts");
    assert!(
        rows.iter()
            .zip(&raw)
            .all(|(row, r)| row[fz].parse::<i32>().unwrap() == r.fz_counts)
    );
    let (header, _) = read("body_wrench.csv");
    assert!(header.contains(&"m_n_m (N m)".to_string()), "{header:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
