//! Where a replayed policy comes from: `--run DIR`, `--model FILE` and `--task`, declared once for
//! `eval`, `render` and `export` and resolved by one set of rules.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use actor::task::{TaskParams, TaskSpec};
use anyhow::Context;
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;

#[derive(Debug, Clone, clap::Args)]
pub struct PolicySource {
    /// A run directory: its model.safetensors, on its config's task, parameters and time limit.
    #[arg(long, value_name = "DIR", required_unless_present = "model")]
    pub run: Option<PathBuf>,
    /// A model file (model.safetensors, best.safetensors, a kept policy): with --task, or with
    /// --run instead of the run's model.
    #[arg(long, value_name = "FILE", required_unless_present = "run")]
    pub model: Option<PathBuf>,
    /// The task: a built-in's name or a task file's path [with --run: the run's, its copy in the
    /// run dir].
    #[arg(long)]
    pub task: Option<String>,
}

/// A [`PolicySource`] resolved: the model file, and the task with what the run set for it.
pub struct Resolved {
    pub model: PathBuf,
    /// `--task`, else the run's task (its copy in the run dir, checked against its manifest);
    /// none for `--model` alone.
    pub task: Option<Arc<TaskSpec>>,
    /// The run's task parameters (defaults without --run).
    pub params: TaskParams,
    /// The run's time limit, if its config set one.
    pub max_episode_len: Option<usize>,
}

impl PolicySource {
    /// The model file (`model`, else `--model`, else the run's model.safetensors) and its task.
    pub fn resolve(&self, model: Option<&Path>) -> anyhow::Result<Resolved> {
        let config = match &self.run {
            Some(dir) => Some(
                PpoConfig::load(Some(&RunDir::new(dir).config()), &[])
                    .with_context(|| format!("{} is not a run dir", dir.display()))?,
            ),
            None => None,
        };
        let model = match (model.or(self.model.as_deref()), &self.run) {
            (Some(file), _) => file.to_path_buf(),
            (None, Some(dir)) => RunDir::new(dir).model(),
            (None, None) => anyhow::bail!("pass --run DIR or --model FILE"),
        };
        let task = match (&self.task, &self.run, &config) {
            (Some(name), _, _) => Some(actor::task::find_task(name)?),
            (None, Some(dir), Some(config)) => Some(crate::run::task::of_run(&config.task, dir)?.0),
            _ => None,
        };
        let (params, max_episode_len) = config
            .map(|c| (c.task_params, c.max_episode_len))
            .unwrap_or_default();
        Ok(Resolved {
            model,
            task,
            params,
            max_episode_len,
        })
    }
}

impl Resolved {
    /// The task, which `eval` and `render` need.
    pub fn task(&self) -> anyhow::Result<&Arc<TaskSpec>> {
        self.task
            .as_ref()
            .context("pass --task with --model (or --run DIR for a run's task)")
    }
}
