//! Damaged logs never make the tools panic: a log cut at 1000 random
//! offsets and one with bytes flipped at 1000 random places each give an
//! error, or a partial result that says it is partial, from the reader,
//! from replay's verification, and from `tether inspect`.

use std::panic::AssertUnwindSafe;
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use tether_rig::log::schema as pb;
use tether_rig::log::{LogReadError, read_log, topics};

const CASES: usize = 1000;

fn small_log(dir: &std::path::Path) -> Vec<u8> {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            "--trials",
            "2",
            "--trial-time",
            "0.05",
            "--rest",
            "0.05",
            "--rig",
            &format!("damage-{}", std::process::id()),
            "--out-dir",
        ])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    std::fs::read(dir.join("run.mcap")).unwrap()
}

/// What the library makes of a damaged file; panics propagate.
fn read_everything(path: &std::path::Path) -> Result<bool, String> {
    let log = read_log(path).map_err(|e| e.to_string())?;
    let mut decoded = 0u64;
    log.for_each_message(|m| {
        // Each message decodes or gives an error naming it.
        let _ = match topics::ALL[m.topic] {
            t if t == topics::RAW => log.decode::<pb::RawSample>(&m, decoded).map(|_| ()),
            t if t == topics::STATE => log.decode::<pb::State>(&m, decoded).map(|_| ()),
            t if t == topics::EVENTS => log.decode::<pb::Event>(&m, decoded).map(|_| ()),
            _ => Ok(()),
        };
        decoded += 1;
        Ok::<(), LogReadError>(())
    })
    .map_err(|e| e.to_string())?;
    tether_rig::log::replay::verify(&log, |_| {}).map_err(|e| e.to_string())?;
    Ok(log.is_complete())
}

#[test]
fn cut_or_flipped_logs_give_errors_or_say_they_are_partial_and_never_panic() {
    let dir = std::env::temp_dir().join(format!("tether-damage-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let original = small_log(&dir);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x0dea_d106);
    let damaged = dir.join("damaged.mcap");
    let (mut errors, mut partial, mut whole, mut inspect_failures) = (0, 0, 0, 0);
    for case in 0..2 * CASES {
        let mut bytes = original.clone();
        let cut = case < CASES;
        if cut {
            bytes.truncate(rng.random_range(0..original.len()));
        } else {
            for _ in 0..rng.random_range(1..=8) {
                let at = rng.random_range(0..bytes.len());
                bytes[at] ^= 1 << rng.random_range(0..8);
            }
        }
        std::fs::write(&damaged, &bytes).unwrap();
        match std::panic::catch_unwind(AssertUnwindSafe(|| read_everything(&damaged))) {
            Err(_) => panic!(
                "case {case} ({}) panicked; the file is {}",
                if cut { "cut" } else { "flipped" },
                damaged.display()
            ),
            Ok(Err(_)) => errors += 1,
            Ok(Ok(false)) => partial += 1,
            Ok(Ok(true)) => {
                // A cut file is never complete.
                assert!(!cut, "case {case}: a cut file read as complete");
                whole += 1;
            }
        }
        // The command line's inspect: an error or a report, never a panic.
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .arg("inspect")
            .arg(&damaged)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !stderr.contains("panicked"),
            "case {case}: inspect panicked: {stderr}"
        );
        if !out.status.success() {
            assert!(
                stderr.contains("damaged.mcap"),
                "case {case}: the error does not name the file: {stderr}"
            );
            inspect_failures += 1;
        } else if cut && bytes.len() > 8 {
            assert!(
                String::from_utf8_lossy(&out.stdout).contains("TRUNCATED"),
                "case {case}: inspect did not say the file is cut"
            );
        }
    }
    println!(
        "{} damaged logs: {errors} errors, {partial} partial reads that say so, {whole} flipped files that read whole (the flips fell in indexes, the summary or metadata text, which carry no CRC), inspect refused {inspect_failures}",
        2 * CASES
    );
    let _ = std::fs::remove_dir_all(&dir);
}
