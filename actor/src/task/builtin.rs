//! The eleven Gymnasium-v5 tasks, each a task file in actor/tasks/ embedded in the binary, so
//! `--task Hopper` needs nothing on disk but Gymnasium's model files. Adding a built-in task is
//! one file and one line here.

use std::sync::{Arc, LazyLock};

use super::error::EnvError;
use super::spec::{Origin, TaskSpec};

/// (file name, text), in the order `actor tasks` lists them.
pub const FILES: [(&str, &str); 11] = [
    ("hopper.toml", include_str!("../../tasks/hopper.toml")),
    (
        "half_cheetah.toml",
        include_str!("../../tasks/half_cheetah.toml"),
    ),
    ("walker2d.toml", include_str!("../../tasks/walker2d.toml")),
    ("swimmer.toml", include_str!("../../tasks/swimmer.toml")),
    ("reacher.toml", include_str!("../../tasks/reacher.toml")),
    (
        "inverted_pendulum.toml",
        include_str!("../../tasks/inverted_pendulum.toml"),
    ),
    (
        "inverted_double_pendulum.toml",
        include_str!("../../tasks/inverted_double_pendulum.toml"),
    ),
    ("ant.toml", include_str!("../../tasks/ant.toml")),
    ("humanoid.toml", include_str!("../../tasks/humanoid.toml")),
    (
        "humanoid_standup.toml",
        include_str!("../../tasks/humanoid_standup.toml"),
    ),
    ("pusher.toml", include_str!("../../tasks/pusher.toml")),
];

static TASKS: LazyLock<Vec<Arc<TaskSpec>>> = LazyLock::new(|| {
    FILES
        .iter()
        .map(
            |(file, text)| match TaskSpec::parse(text, Origin::Builtin) {
                Ok(spec) => Arc::new(spec),
                // The files are part of the source; tests parse every one.
                Err(e) => panic!("the built-in task file {file} does not parse: {e}"),
            },
        )
        .collect()
});

/// Every built-in task, in `actor tasks` order.
pub fn all() -> &'static [Arc<TaskSpec>] {
    &TASKS
}

/// A built-in task by `Hopper` or `Hopper-v5`, case-insensitive.
pub fn find(name: &str) -> Result<Arc<TaskSpec>, EnvError> {
    let key = protocol::config::task_key(name);
    all()
        .iter()
        .find(|t| t.name.to_ascii_lowercase() == key)
        .cloned()
        .ok_or_else(|| EnvError::UnknownTask {
            name: name.to_string(),
            known: all()
                .iter()
                .map(|t| t.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// The text of a built-in's task file, to start a task of one's own from (`actor tasks --show`).
pub fn text(name: &str) -> Result<&'static str, EnvError> {
    file(name).map(|(_, text)| text)
}

/// The embedded file name of a built-in task, e.g. `hopper.toml`.
pub fn file_name(name: &str) -> Option<&'static str> {
    file(name).ok().map(|(file, _)| file)
}

/// A built-in's (file name, text): FILES and [`all`] are in the same order.
fn file(name: &str) -> Result<(&'static str, &'static str), EnvError> {
    let spec = find(name)?;
    let i = all()
        .iter()
        .position(|t| t.name == spec.name)
        .expect("find returns one of all()");
    Ok(FILES[i])
}
