//! The run directory's layout: every file and folder name a run writes, in one place. The
//! orchestrator, learner, replay and report code ask [`RunDir`] for a path; none spells a name.
//!
//! Owns names only: it creates and writes nothing (the file's owner does; it only lists a folder
//! of kept policies by their names), so any process may use it on any run directory, live or
//! finished.

use std::path::PathBuf;

/// The resolved configuration (`PpoConfig::to_toml`); resumed runs re-read it.
pub const CONFIG: &str = "config.toml";
/// What `--resume` and `attach` need to find the run again (run id, actors, assets).
pub const RUN_INFO: &str = "run.json";
/// One row per iteration.
pub const METRICS: &str = "metrics.csv";
/// The run's totals, written when it stops.
pub const SUMMARY: &str = "summary.json";
/// The learner's resumable state.
pub const CHECKPOINT: &str = "checkpoint.bin";
/// The trained policy (safetensors), written whenever the learner stops in order.
pub const MODEL: &str = "model.safetensors";
/// The trained policy as ONNX, normalization inside (`policy::onnx`), written with MODEL.
pub const MODEL_ONNX: &str = "model.onnx";
/// `eval_every`: the policy with the best evaluation so far, and its ONNX twin.
pub const BEST: &str = "best.safetensors";
pub const BEST_ONNX: &str = "best.onnx";
/// `eval_every`: the policies the learner hands the evaluator, until it has scored them.
pub const EVAL_CANDIDATES: &str = "eval";
/// `orchestrator eval`'s last line, as `scripts/suite.sh` keeps it.
pub const EVAL: &str = "eval.json";
/// `orchestrator eval --curve`: the kept policies' deterministic returns.
pub const EVAL_CURVE: &str = "eval_curve.csv";
/// TensorBoard event files.
pub const TENSORBOARD: &str = "tb";
/// One log per child process (`learner.log`, `actor-N.log`, `video.log`).
pub const LOGS: &str = "logs";
/// `--video-every`: the policies kept for videos and their MP4s.
pub const VIDEOS: &str = "videos";
/// `policy_every`: the policies kept along the way.
pub const POLICIES: &str = "policies";
/// `up --listen`: the credentials a joining host needs, and the listener's address.
pub const REMOTE: &str = "remote";
/// In remote/, and in a folder `orchestrator credentials` makes before a run: what a joining host
/// needs (run id, token, its side's TLS certificate) and the listener's TLS material.
pub const CREDENTIALS: &str = "credentials.toml";
pub const LISTENER: &str = "listener.toml";
/// The run token every peer presents (owner-only).
pub const TOKEN: &str = "token";
/// Each local actor's episodes in progress when it stopped (`actor-<index>.json`), which the
/// actors of a resumed run continue.
pub const ACTORS: &str = "actors";
/// The orchestrator's window of recent episodes when the run stopped, for a resumed run's rows.
pub const EPISODES: &str = "episodes.json";
/// The task's bundle: a task file's copy with its model's files, and `manifest.json` (a
/// built-in's manifest alone). The run's config names a task file's copy relative to the run dir.
pub const TASK: &str = "task";

/// A run directory and the paths in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    pub fn new(path: impl Into<PathBuf>) -> RunDir {
        RunDir(path.into())
    }

    /// The run directory itself.
    pub fn path(&self) -> &std::path::Path {
        &self.0
    }

    fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    pub fn config(&self) -> PathBuf {
        self.join(CONFIG)
    }

    pub fn run_info(&self) -> PathBuf {
        self.join(RUN_INFO)
    }

    pub fn metrics(&self) -> PathBuf {
        self.join(METRICS)
    }

    pub fn summary(&self) -> PathBuf {
        self.join(SUMMARY)
    }

    pub fn checkpoint(&self) -> PathBuf {
        self.join(CHECKPOINT)
    }

    pub fn model(&self) -> PathBuf {
        self.join(MODEL)
    }

    pub fn model_onnx(&self) -> PathBuf {
        self.join(MODEL_ONNX)
    }

    pub fn best(&self) -> PathBuf {
        self.join(BEST)
    }

    pub fn best_onnx(&self) -> PathBuf {
        self.join(BEST_ONNX)
    }

    pub fn eval_candidates(&self) -> PathBuf {
        self.join(EVAL_CANDIDATES)
    }

    /// The policy of an iteration waiting for its evaluation (`eval_every`).
    pub fn eval_candidate(&self, iteration: u64) -> PathBuf {
        self.eval_candidates().join(iteration_file(iteration))
    }

    /// The iteration of a policy file named by [`RunDir::policy`] and its kin.
    pub fn iteration_of(path: &std::path::Path) -> Option<u64> {
        let name = path.file_name()?.to_str()?;
        name.strip_prefix("iter-")?
            .strip_suffix(".safetensors")?
            .parse()
            .ok()
    }

    /// The policy files in `dir` named as [`RunDir::policy`] names them, with their iterations,
    /// in iteration order; none when `dir` cannot be read (not made yet). Other files, such as
    /// one being written, are left out.
    pub fn iteration_files(dir: &std::path::Path) -> Vec<(u64, PathBuf)> {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return Vec::new();
        };
        let mut files: Vec<(u64, PathBuf)> = (entries.flatten())
            .map(|e| e.path())
            .filter_map(|p| RunDir::iteration_of(&p).map(|i| (i, p)))
            .collect();
        files.sort();
        files
    }

    pub fn eval(&self) -> PathBuf {
        self.join(EVAL)
    }

    pub fn eval_curve(&self) -> PathBuf {
        self.join(EVAL_CURVE)
    }

    pub fn tensorboard(&self) -> PathBuf {
        self.join(TENSORBOARD)
    }

    pub fn token(&self) -> PathBuf {
        self.join(TOKEN)
    }

    pub fn logs(&self) -> PathBuf {
        self.join(LOGS)
    }

    /// The log of child process `name` (`learner`, `actor-3`, `video`).
    pub fn log(&self, name: &str) -> PathBuf {
        self.logs().join(format!("{name}.log"))
    }

    pub fn videos(&self) -> PathBuf {
        self.join(VIDEOS)
    }

    /// The policy of an iteration kept for its video; the video is the same name with `.mp4`.
    pub fn video_model(&self, iteration: u64) -> PathBuf {
        self.videos().join(iteration_file(iteration))
    }

    pub fn policies(&self) -> PathBuf {
        self.join(POLICIES)
    }

    /// The policy kept at an iteration (`policy_every`).
    pub fn policy(&self, iteration: u64) -> PathBuf {
        self.policies().join(iteration_file(iteration))
    }

    pub fn remote(&self) -> PathBuf {
        self.join(REMOTE)
    }

    /// Actor `index`'s episodes in progress, kept when it stopped.
    pub fn actor_state(&self, index: u32) -> PathBuf {
        self.join(ACTORS).join(format!("actor-{index}.json"))
    }

    pub fn episodes(&self) -> PathBuf {
        self.join(EPISODES)
    }

    /// What a joining host needs: the run token and its side's TLS certificate.
    pub fn credentials(&self) -> PathBuf {
        self.remote().join(CREDENTIALS)
    }

    /// Where the run listens for other hosts.
    pub fn listener(&self) -> PathBuf {
        self.remote().join(LISTENER)
    }

    pub fn task(&self) -> PathBuf {
        self.join(TASK)
    }

    /// The task's manifest: its files, their hashes, and the task's hash.
    pub fn task_manifest(&self) -> PathBuf {
        self.task().join(crate::task_bundle::MANIFEST)
    }

    /// The files `up` writes before any process starts; a refused `up` removes them again.
    pub fn launch_files(&self) -> [PathBuf; 3] {
        [self.config(), self.run_info(), self.token()]
    }
}

/// A policy kept at an iteration: zero-padded, so the names sort in iteration order.
fn iteration_file(iteration: u64) -> String {
    format!("iter-{iteration:06}.safetensors")
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn kept_policies_sort_in_iteration_order() {
        let dir = RunDir::new("/r");
        assert_eq!(
            dir.policy(12),
            Path::new("/r/policies/iter-000012.safetensors")
        );
        assert!(dir.policy(9) < dir.policy(10) && dir.video_model(99) < dir.video_model(100));
        assert_eq!(dir.log("actor-3"), Path::new("/r/logs/actor-3.log"));
        assert_eq!(RunDir::iteration_of(&dir.eval_candidate(40)), Some(40));
        let empty = RunDir::iteration_files(Path::new("/nonexistent-run-dir/eval"));
        assert!(empty.is_empty(), "a folder not made yet holds no policy");
        assert_eq!(
            RunDir::iteration_of(Path::new("/r/eval/x.safetensors")),
            None
        );
    }
}
