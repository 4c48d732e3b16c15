//! What can go wrong in finding, reading, compiling and stepping a task.

use std::path::PathBuf;

use super::assets::ASSETS_ENV;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(
        "unknown task '{name}'; known tasks: {known} (a -v5 suffix is accepted), or a task \
         file's path ending in .toml"
    )]
    UnknownTask { name: String, known: String },
    #[error("{file}: {message}")]
    TaskFile { file: String, message: String },
    #[error("task parameter: {0}")]
    Param(String),
    #[error(
        "model file {path} not found; run scripts/setup.sh, or pass --assets DIR / set {ASSETS_ENV}"
    )]
    MissingModel { path: PathBuf },
    #[error("MuJoCo could not load {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("action has {got} numbers, {task} takes {want}")]
    ActionLen {
        task: String,
        got: usize,
        want: usize,
    },
    #[error("max_episode_len must be ≥ 1")]
    EpisodeLen,
}

impl EnvError {
    /// Whether the user's input is at fault (a name, a file, a parameter): exit code 2.
    pub fn is_usage(&self) -> bool {
        !matches!(self, EnvError::MissingModel { .. })
    }
}
