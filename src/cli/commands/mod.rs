pub mod analyze;
pub mod check;
pub mod export;
pub mod fit;
pub mod inspect;
pub mod live;
pub mod mock_balance;
pub mod mock_cia402;
pub mod plot_log;
pub mod recover;
pub mod replay;
pub mod run;
pub mod sim;

use std::path::PathBuf;

use crate::log::LogContents;
use crate::model::{LocustModel, load_builtin};

/// Says on stderr what a salvaging read of `log` found: warnings (a cut
/// file, bytes after a footer) and problems (damaged records or chunks,
/// chunks out of order). Problems are an error, so the exit status shows
/// them; what the command wrote stands, partial.
pub(crate) fn report_salvage(log: &LogContents, what: &str) -> anyhow::Result<()> {
    for line in log.warnings() {
        eprintln!("warning: {line}");
    }
    let problems = log.problems();
    for line in &problems {
        eprintln!("damaged: {line}");
    }
    if problems.is_empty() {
        Ok(())
    } else {
        anyhow::bail!(
            "{}: {} problem(s) found; {what} holds only what could be read",
            log.path.display(),
            problems.len()
        )
    }
}

/// The models a command names: built-in locusts, then model files;
/// locust G if none.
pub(crate) fn load_models(
    locusts: &[String],
    files: &[PathBuf],
) -> anyhow::Result<Vec<LocustModel>> {
    let mut models: Vec<LocustModel> = Vec::new();
    for name in locusts {
        models.push(load_builtin(name.trim())?);
    }
    for path in files {
        models.push(LocustModel::load(path)?);
    }
    if models.is_empty() {
        models.push(load_builtin("G")?);
    }
    Ok(models)
}
