//! A run's task: its bundle written into the run dir when the run begins, and read back (and
//! checked against its manifest) whenever a run dir is used again: resume, eval, render, attach.

use std::path::Path;
use std::sync::Arc;

use actor::task::{TaskSpec, bundle, find_task_in};
use anyhow::{Context, bail};
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;
use protocol::task_bundle::short;

/// Writes `config`'s task bundle (`spec`, found from `config.task`) into `run_dir` (a task file's copy with its model's files, and
/// task/manifest.json; a built-in's manifest alone) and points `config.task` at the copy, named
/// relative to the run dir. Returns the task's hash.
pub fn install(
    config: &mut PpoConfig,
    spec: &TaskSpec,
    run_dir: &Path,
    assets: Option<&Path>,
) -> anyhow::Result<String> {
    let bundle = bundle::collect(spec, &config.task_params, assets)?;
    let files = RunDir::new(run_dir);
    bundle
        .write(&files.task(), &files.task_manifest())
        .with_context(|| format!("copying the task's files into {}", files.task().display()))?;
    if !bundle.manifest.builtin {
        config.task = format!("{}/{}", protocol::run_dir::TASK, bundle.manifest.task_file);
    }
    Ok(bundle.manifest.hash)
}

/// The task `task` of a run dir (its config's), a task file's copy checked file by file against
/// the manifest. A run dir from before manifests has none: its (built-in) task is used as named.
/// Returns the recorded hash too.
pub fn of_run(task: &str, run_dir: &Path) -> anyhow::Result<(Arc<TaskSpec>, Option<String>)> {
    let files = RunDir::new(run_dir);
    let manifest = files.task_manifest();
    let hash = if manifest.exists() {
        Some(
            bundle::verify(&files.task(), &manifest)
                .map_err(anyhow::Error::msg)?
                .hash,
        )
    } else {
        None
    };
    Ok((find_task_in(task, Some(run_dir))?, hash))
}

/// A model or checkpoint that records a task hash must be run on that task: the same task file
/// and model files (a changed reward, mesh or parameter default is another task). `trained_on`
/// is the task as its run's config named it.
pub fn check_hash(
    what: &Path,
    trained_on: &str,
    recorded: Option<&str>,
    spec: &TaskSpec,
    now: &str,
) -> anyhow::Result<()> {
    match recorded {
        Some(h) if h != now => bail!(
            "{} was trained on {trained_on} (task hash {}), but {} resolves to task hash {}: its \
             task file or model files differ; use the task it was trained on (its run dir's task/ \
             holds a copy)",
            what.display(),
            short(h),
            spec.name,
            short(now)
        ),
        _ => Ok(()),
    }
}
