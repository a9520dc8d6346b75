//! A run's name: checked, dated by default, and never one a recording in
//! the output folder already has (a run refuses to replace a recording).

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::cli::RunArgs;
use crate::cli::exit::BadArgument;

/// A run's name stem, checked: it names files in `--out-dir`.
pub(super) fn check_name(name: &str) -> Result<(), BadArgument> {
    if name.is_empty() || name == "." || name == ".." || name.contains(['/', '\\', '\0']) {
        return Err(BadArgument::new(
            "--name",
            format!("{name:?} is not a file name stem (non-empty, no '/')"),
        ));
    }
    Ok(())
}

/// The default name: `run-` and the UTC date and time the run started,
/// `run-2026-12-24T03-40-12` (no `:`, which some file systems refuse).
fn default_run_name(now: std::time::SystemTime) -> String {
    let seconds = now
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (year, month, day, hour, minute, second) = crate::clock::utc_date_time(seconds);
    format!("run-{year:04}-{month:02}-{day:02}T{hour:02}-{minute:02}-{second:02}")
}

/// The files a run named `name` writes in `dir`: its log (and the log's
/// parts, `name.002.mcap`, ...), its figure and its config copy.
pub(super) fn existing_recording(dir: &Path, name: &str) -> Option<PathBuf> {
    // A file, or a link to one (a directory is no recording, and nothing
    // can be created over it either).
    let taken = |path: &Path| path.symlink_metadata().is_ok_and(|m| !m.is_dir());
    let fixed = ["mcap", "png", "rig.toml"]
        .iter()
        .map(|ext| dir.join(format!("{name}.{ext}")))
        .find(|path| taken(path));
    fixed.or_else(|| {
        let prefix = format!("{name}.");
        std::fs::read_dir(dir).ok()?.flatten().find_map(|entry| {
            let file = entry.file_name().to_string_lossy().into_owned();
            let part = file.strip_prefix(&prefix)?.strip_suffix(".mcap")?;
            let numbered = part.len() == 3 && part.bytes().all(|b| b.is_ascii_digit());
            (numbered && taken(&entry.path())).then(|| entry.path())
        })
    })
}

/// This run's name: `--name`, or the date and time; a default name
/// already taken (two runs started in one second) gets `-2`, `-3`, ...
pub(super) fn run_name(args: &RunArgs) -> Result<String> {
    if let Some(name) = &args.name {
        check_name(name)?;
        return Ok(name.clone());
    }
    let stem = default_run_name(std::time::SystemTime::now());
    let mut name = stem.clone();
    for n in 2.. {
        if existing_recording(&args.out_dir, &name).is_none() {
            break;
        }
        name = format!("{stem}-{n}");
    }
    if name != stem {
        say!(
            "a recording named {stem} exists in {}: this run is {name}",
            args.out_dir.display()
        );
    }
    Ok(name)
}
