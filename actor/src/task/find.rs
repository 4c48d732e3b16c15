//! A task by a built-in's name or a task file's path.

use std::path::Path;
use std::sync::Arc;

use super::builtin;
use super::error::EnvError;
use super::spec::TaskSpec;

/// Whether `task` names a task file (a path ending in `.toml`) rather than a built-in task.
pub fn is_task_file(task: &str) -> bool {
    task.trim().ends_with(".toml")
}

/// A task by a built-in's name (`Hopper` or `Hopper-v5`, case-insensitive) or a task file's path.
pub fn find_task(task: &str) -> Result<Arc<TaskSpec>, EnvError> {
    find_task_in(task, None)
}

/// [`find_task`], with a relative task file path taken from `base` (a run dir, whose config names
/// its copy of the task file relative to itself).
pub fn find_task_in(task: &str, base: Option<&Path>) -> Result<Arc<TaskSpec>, EnvError> {
    if !is_task_file(task) {
        return builtin::find(task);
    }
    let path = Path::new(task.trim());
    let path = match base {
        Some(base) if path.is_relative() => base.join(path),
        _ => path.to_path_buf(),
    };
    TaskSpec::load(&path).map(Arc::new)
}
