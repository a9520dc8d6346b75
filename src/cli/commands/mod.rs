pub mod analyze;
pub mod export;
pub mod fit;
pub mod inspect;
pub mod live;
pub mod mock_balance;
pub mod mock_cia402;
pub mod plot_log;
pub mod replay;
pub mod run;
pub mod sim;

use std::path::PathBuf;

use crate::model::{LocustModel, load_builtin};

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
