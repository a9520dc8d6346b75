//! The folders' import directions, read from the source: the controller
//! never imports the simulated rig, the vocabulary below both imports
//! neither, and `control` and `log` do not import each other both ways.
//! A change that breaks one of these has put a stage's code in another
//! stage's folder.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file under `dir`.
fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    out
}

/// The top-level module a file under `src/` belongs to: `src/control/x.rs`
/// is `control`, `src/faults.rs` is `faults`.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    first.trim_end_matches(".rs").to_string()
}

/// The top-level modules `text` names as `crate::<module>`, outside
/// comments.
fn imported_modules(text: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            let after = &rest[at + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            // `crate::{a, b}` names several at once.
            if name.is_empty() && after.starts_with('{') {
                let inner = after[1..].split('}').next().unwrap_or("");
                for part in inner.split(',') {
                    let part = part.trim();
                    let head: String = part
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                        .collect();
                    if !head.is_empty() {
                        found.insert(head);
                    }
                }
            } else if !name.is_empty() {
                found.insert(name);
            }
            rest = after;
        }
    }
    found
}

/// Which top-level modules each module imports, and from which file.
fn import_graph() -> BTreeMap<String, BTreeMap<String, Vec<String>>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut graph: BTreeMap<String, BTreeMap<String, Vec<String>>> = BTreeMap::new();
    for file in sources(&src) {
        let from = module_of(&src, &file);
        let text = std::fs::read_to_string(&file).unwrap();
        for to in imported_modules(&text) {
            if to != from {
                graph
                    .entry(from.clone())
                    .or_default()
                    .entry(to)
                    .or_default()
                    .push(file.strip_prefix(&src).unwrap().display().to_string());
            }
        }
    }
    graph
}

fn importers<'a>(
    graph: &'a BTreeMap<String, BTreeMap<String, Vec<String>>>,
    from: &str,
    to: &str,
) -> &'a [String] {
    graph
        .get(from)
        .and_then(|m| m.get(to))
        .map(Vec::as_slice)
        .unwrap_or(&[])
}

#[test]
fn the_reader_sees_every_import_the_graph_is_built_from() {
    // The parser against a hand-written text: names in `use` lists, in
    // paths, and none from comments.
    let text = "use crate::{control, log::LogSink};\n\
                let x = crate::cueing::CueingConfig::ideal(1); // crate::simulated_rig\n\
                /// crate::plot in a doc\n";
    let found = imported_modules(text);
    assert_eq!(
        found.into_iter().collect::<Vec<_>>(),
        ["control", "cueing", "log"]
    );
    // And on the tree: the loop over a link imports the loop core.
    let graph = import_graph();
    assert!(!importers(&graph, "run", "control").is_empty());
}

#[test]
fn the_controller_never_imports_the_simulated_rig() {
    let graph = import_graph();
    for stage in [
        "control",
        "cueing",
        "platform",
        "log",
        "balance",
        "compensation",
        "stages",
        "canopen",
        "model",
    ] {
        let files = importers(&graph, stage, "simulated_rig");
        assert!(files.is_empty(), "{stage} imports sim in {files:?}");
    }
}

#[test]
fn control_and_log_do_not_import_each_other() {
    let graph = import_graph();
    let files = importers(&graph, "control", "log");
    assert!(
        files.is_empty(),
        "control imports log in {files:?}: the records live beside the loop"
    );
    let files = importers(&graph, "log", "run");
    assert!(
        files.is_empty(),
        "log imports run in {files:?}: replay lives beside the run, log/ stores"
    );
}

#[test]
fn the_shared_vocabulary_imports_neither_side() {
    let graph = import_graph();
    for (below, above) in [
        ("stages", "cueing"),
        ("stages", "control"),
        ("stages", "simulated_rig"),
        ("stages", "platform"),
        ("canopen", "platform"),
        ("canopen", "simulated_rig"),
        ("canopen", "run"),
    ] {
        let files = importers(&graph, below, above);
        assert!(files.is_empty(), "{below} imports {above} in {files:?}");
    }
}
