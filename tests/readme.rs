//! The README's commands, run as a new user would: in order, from the top,
//! in a fresh directory holding only `rig-config/`, with the built
//! `tether` first on the PATH. A ```sh block runs when the line before
//! it is a marker, `<!-- readme-test [slow] [writes: FILE ...] -->`; it
//! must exit 0, and each file it names must then exist and not be empty.
//! The blocks marked slow run only in the ignored test, after the others
//! in their README order; by default they are skipped, so a fast block
//! that needs a slow block's output fails.
//!
//! The first block is the README's two commands: `cargo run --release --`
//! is run as the `tether` it builds, and `cargo test` (this suite) is not
//! run from inside itself.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

use tether_rig::faults::{Fault, ScheduledFault};
use tether_rig::stages::PlatformAxis;

/// Read when the test runs, so that the test of an edited README needs no
/// rebuild.
fn readme() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap()
}
const MAIN_JOB: &str = "cargo run --release -- run --config rig-config/sim-ideal.toml";
const TESTS: &str = "cargo test --workspace --release";

/// The README's runs use the default rig name and the default live port:
/// one test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

#[derive(Debug)]
struct Block {
    /// The README's line of the block's first command, 1-based.
    line: usize,
    slow: bool,
    writes: Vec<String>,
    script: String,
}

/// The marked ```sh blocks; a marker that does not precede one is an error.
fn marked_blocks(readme: &str) -> Vec<Block> {
    let lines: Vec<&str> = readme.lines().collect();
    let mut blocks = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let Some(marker) = line
            .trim()
            .strip_prefix("<!-- readme-test")
            .and_then(|m| m.strip_suffix("-->"))
        else {
            continue;
        };
        assert_eq!(
            lines.get(i + 1).map(|l| l.trim()),
            Some("```sh"),
            "README line {}: a readme-test marker must come just before a ```sh block",
            i + 1
        );
        let (flags, writes) = marker.split_once("writes:").unwrap_or((marker, ""));
        let flags: Vec<&str> = flags.split_whitespace().collect();
        assert!(
            flags.iter().all(|f| *f == "slow"),
            "README line {}: unknown marker flag in {flags:?}",
            i + 1
        );
        let body: Vec<&str> = lines[i + 2..]
            .iter()
            .take_while(|l| l.trim() != "```")
            .copied()
            .collect();
        assert!(
            i + 2 + body.len() < lines.len(),
            "README line {}: unclosed block",
            i + 2
        );
        blocks.push(Block {
            line: i + 3,
            slow: flags.contains(&"slow"),
            writes: writes.split_whitespace().map(String::from).collect(),
            script: body.join("\n"),
        });
    }
    blocks
}

/// A directory removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(label: &str) -> Self {
        let dir = common::fresh_dir(&format!("readme-{label}"));
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The first block's script as it runs here: the main job as `tether`.
fn first_block_script(block: &Block) -> String {
    let commands: Vec<&str> = block
        .script
        .lines()
        .map(|l| l.split(" #").next().unwrap().trim())
        .collect();
    assert_eq!(
        commands,
        [MAIN_JOB, TESTS],
        "README line {}: the README opens with the main job and the tests",
        block.line
    );
    MAIN_JOB.replacen("cargo run --release --", "tether", 1)
}

fn run_blocks(include_slow: bool) -> usize {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let blocks = marked_blocks(&readme());
    assert!(blocks.len() >= 8, "the README's marked blocks: {blocks:#?}");
    let dir = TempDir::new(if include_slow { "all" } else { "fast" });
    std::os::unix::fs::symlink(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-config"),
        dir.0.join("rig-config"),
    )
    .unwrap();
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_tether")).parent().unwrap();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut ran = 0;
    for (k, block) in blocks.iter().enumerate() {
        if block.slow && !include_slow {
            continue;
        }
        let script = if k == 0 {
            first_block_script(block)
        } else {
            block.script.clone()
        };
        // A block that hangs fails in bounded time rather than holding
        // the suite up.
        let out = Command::new("timeout")
            .args(["600", "bash", "-euo", "pipefail", "-c", &script])
            .current_dir(&dir.0)
            .env("PATH", &path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "README block at line {} failed ({}):\n{script}\n--- stdout\n{}\n--- stderr\n{}",
            block.line,
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        for file in &block.writes {
            let size = written_size(&dir.0, file);
            assert!(
                size > 0,
                "README block at line {}: {file} was not written",
                block.line
            );
        }
        ran += 1;
    }
    ran
}

#[test]
fn the_readme_fast_blocks_run_as_written_in_order() {
    let ran = run_blocks(false);
    let fast = marked_blocks(&readme()).iter().filter(|b| !b.slow).count();
    assert_eq!(ran, fast);
}

#[test]
#[ignore = "slow: the README's fit rehearsal flies both class 1 series (about 90 s); run with -- --include-ignored"]
fn every_readme_block_runs_as_written_in_order() {
    let ran = run_blocks(true);
    assert_eq!(ran, marked_blocks(&readme()).len());
}

/// Every fault kind the simulated rig knows is in docs/faults.md, with an
/// example that parses (as the rig config and `--fault` parse it) to that
/// kind.
#[test]
fn every_fault_kind_is_documented_with_an_example_that_parses() {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/faults.md")).unwrap();
    // Every code span that is a fault: `{ kind = ... }`.
    let examples: Vec<&str> = doc
        .lines()
        .flat_map(|l| l.split('`').skip(1).step_by(2))
        .filter(|span| span.starts_with("{ kind ="))
        .collect();
    let mut documented = std::collections::BTreeSet::new();
    for example in &examples {
        let fault = ScheduledFault::parse(example)
            .unwrap_or_else(|e| panic!("docs/faults.md: {e}"))
            .fault;
        let name = fault.kind_name();
        assert!(
            example.contains(&format!("kind = \"{name}\"")),
            "{example} parsed as {name}"
        );
        assert!(documented.insert(name), "{name} has two examples");
    }
    // One of each kind, by the exhaustive match: a variant per example.
    let every_kind = [
        Fault::DropFrames { count: 1 },
        Fault::CorruptBytes {
            probability: 0.1,
            duration_s: 1.0,
        },
        Fault::Stall { duration_s: 1.0 },
        Fault::DuplicateFrames { count: 1 },
        Fault::ReorderFrames { count: 1 },
        Fault::SaturateChannel {
            channel: 0,
            duration_s: 1.0,
        },
        Fault::AdcFault { duration_s: 1.0 },
        Fault::BiasJump { step: [0.0; 6] },
        Fault::Disconnect { duration_s: 1.0 },
        Fault::DriveFault { code: 1 },
        Fault::LostHeartbeat { duration_s: 1.0 },
        Fault::LateSetpoints { samples: 1 },
        Fault::FollowingError {
            axis: PlatformAxis::Pitch,
            offset: 0.0,
            duration_s: 1.0,
        },
    ];
    for fault in &every_kind {
        assert!(
            documented.contains(fault.kind_name()),
            "docs/faults.md has no example of {}",
            fault.kind_name()
        );
    }
    assert_eq!(documented.len(), every_kind.len());
}

/// The README stays a manual of at most 300 lines, and every relative
/// link in it and in docs/ names a file of the clone (nothing beside it).
#[test]
fn the_readme_is_short_and_its_links_stay_inside_the_clone() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = readme();
    assert!(
        readme.lines().count() <= 300,
        "README.md has {} lines",
        readme.lines().count()
    );
    let mut documents = vec![root.join("README.md")];
    for entry in std::fs::read_dir(root.join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            documents.push(path);
        }
    }
    let clone = root.canonicalize().unwrap();
    let mut checked = 0;
    for document in &documents {
        let text = std::fs::read_to_string(document).unwrap();
        for link in text.split("](").skip(1) {
            let target = link.split(')').next().unwrap();
            if target.starts_with("http") || target.starts_with('#') {
                continue;
            }
            let file = target.split('#').next().unwrap();
            let resolved = document.parent().unwrap().join(file);
            assert!(
                resolved.exists() && resolved.canonicalize().unwrap().starts_with(&clone),
                "{}: the link {target} names no file of the clone",
                document.display()
            );
            checked += 1;
        }
    }
    assert!(checked > 10, "only {checked} links checked");
}

/// The size of the file a block wrote, `*` in its name standing for any
/// run of characters (a run named by its start time); 0 if none.
fn written_size(dir: &std::path::Path, file: &str) -> u64 {
    let path = dir.join(file);
    let Some((prefix, suffix)) = file
        .rsplit('/')
        .next()
        .and_then(|name| name.split_once('*'))
    else {
        return std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    };
    let folder = path.parent().unwrap_or(dir);
    std::fs::read_dir(folder)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|entry| {
            let name = entry.file_name().to_string_lossy().into_owned();
            name.len() >= prefix.len() + suffix.len()
                && name.starts_with(prefix)
                && name.ends_with(suffix)
        })
        .filter_map(|entry| entry.metadata().ok().map(|m| m.len()))
        .max()
        .unwrap_or(0)
}
