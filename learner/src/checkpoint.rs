//! Checkpoints: the learner's whole state in one file, written atomically (temp file, fsync,
//! rename) and checked on reading (magic, length, checksum), so a crash mid-write never leaves a
//! half checkpoint behind and a damaged file is refused with a clear error. During a run a
//! [`Writer`] thread writes them, so training does not wait for the disk.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};

use policy::normalizer::RunningMeanStd;
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;
use rand_pcg::Pcg64;

use crate::adam::Adam;
use crate::ppo::Learner;
use crate::reward_scale::RewardScaler;

/// Version 2 appends the return statistics (normalize_value) after the version-1 body, so a
/// version-1 checkpoint still loads (with fresh return statistics: its runs could not use them).
/// Version 3 appends the task's hash after those; older checkpoints load without one.
/// Version 4 appends the adaptive schedule's learning rate; older ones start it at lr (their
/// runs could not use it).
const MAGIC: &[u8; 8] = b"PPOCKPT4";
const MAGIC_V3: &[u8; 8] = b"PPOCKPT3";
const MAGIC_V2: &[u8; 8] = b"PPOCKPT2";
const MAGIC_V1: &[u8; 8] = b"PPOCKPT1";

/// The stored form: the configuration as TOML (it has optional keys, which bincode cannot skip).
#[derive(serde::Serialize, serde::Deserialize)]
struct Stored {
    config_toml: String,
    /// The dimensions; the widths come from the configuration (so checkpoints of runs from
    /// before widths could be chosen still load, as 64 → 64).
    layout: StoredLayout,
    params: Vec<f32>,
    adam: Adam,
    obs_rms: RunningMeanStd,
    reward_scaler: RewardScaler,
    rng: Pcg64,
    iteration: u64,
    global_step: u64,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct StoredLayout {
    obs_dim: usize,
    act_dim: usize,
    activation: policy::Activation,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(
        "cannot write checkpoint {path} (is the disk full or the run dir read-only?); the previous \
         checkpoint is intact: free space, then `orchestrator up --resume` the run dir"
    )]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read checkpoint {path}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{path} is not a valid checkpoint ({why}); restore it from a backup or start a new run"
    )]
    Corrupt { path: PathBuf, why: String },
}

/// The checkpoint file's bytes: magic, body length, body checksum, body.
fn encode(mut l: Learner) -> Vec<u8> {
    let return_rms = std::mem::replace(&mut l.return_rms, RunningMeanStd::new(1));
    let task_hash = l.task_hash.take();
    let adaptive_lr = l.adaptive_lr;
    let mut body = version1_body(l);
    bincode::serde::encode_into_std_write(&return_rms, &mut body, bincode::config::standard())
        .expect("return statistics encode");
    bincode::serde::encode_into_std_write(&task_hash, &mut body, bincode::config::standard())
        .expect("the task hash encodes");
    bincode::serde::encode_into_std_write(adaptive_lr, &mut body, bincode::config::standard())
        .expect("the learning rate encodes");
    framed(MAGIC, &body)
}

/// The body of a version-1 checkpoint: everything but the return statistics.
fn version1_body(l: Learner) -> Vec<u8> {
    let stored = Stored {
        config_toml: l.config.to_toml(),
        layout: StoredLayout {
            obs_dim: l.layout.obs_dim,
            act_dim: l.layout.act_dim,
            activation: l.layout.activation,
        },
        params: l.params,
        adam: l.adam,
        obs_rms: l.obs_rms,
        reward_scaler: l.reward_scaler,
        rng: l.rng,
        iteration: l.iteration,
        global_step: l.global_step,
    };
    bincode::serde::encode_to_vec(&stored, bincode::config::standard())
        .expect("learner state encodes")
}

/// Magic, body length, body checksum, body.
fn framed(magic: &[u8; 8], body: &[u8]) -> Vec<u8> {
    let mut file = Vec::with_capacity(24 + body.len());
    file.extend_from_slice(magic);
    file.extend_from_slice(&(body.len() as u64).to_le_bytes());
    file.extend_from_slice(&protocol::wire::fnv1a(body).to_le_bytes());
    file.extend_from_slice(body);
    file
}

/// Writes `bytes` to `path` atomically: a temp file, fsync, rename ([`protocol::file`]).
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    protocol::file::write_atomic(path, bytes).map_err(|source| CheckpointError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes a learner's checkpoints to one file on a thread of its own, in order, so the fsync
/// (milliseconds each iteration, longer on a busy disk) stays off the path between one update and
/// the next.
/// Only the newest checkpoint waiting to be written is kept: a newer one supersedes it. A failed
/// write is returned by the next [`Writer::submit`] or [`Writer::flush`]; dropping the writer
/// finishes what is pending.
pub struct Writer {
    path: PathBuf,
    shared: Arc<(Mutex<Slot>, Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct Slot {
    pending: Option<Learner>,
    writing: bool,
    failed: Option<CheckpointError>,
    closed: bool,
}

impl Writer {
    /// A writer of checkpoints to `path`.
    pub fn new(path: &Path) -> Writer {
        let shared = Arc::new((Mutex::new(Slot::default()), Condvar::new()));
        let (theirs, to) = (Arc::clone(&shared), path.to_path_buf());
        let thread = std::thread::Builder::new()
            .name("checkpoint".into())
            .spawn(move || Writer::write_pending(&to, &theirs))
            .expect("spawning the checkpoint writer thread");
        Writer {
            path: path.to_path_buf(),
            shared,
            thread: Some(thread),
        }
    }

    /// The checkpoint file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_pending(path: &Path, shared: &(Mutex<Slot>, Condvar)) {
        let (slot, wake) = shared;
        let mut s = slot.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(learner) = s.pending.take() {
                s.writing = true;
                drop(s);
                let written = write_file(path, &encode(learner));
                s = slot.lock().unwrap_or_else(|e| e.into_inner());
                s.writing = false;
                if let Err(e) = written {
                    s.failed.get_or_insert(e);
                }
                wake.notify_all();
            } else if s.closed {
                return;
            } else {
                s = wake.wait(s).unwrap_or_else(|e| e.into_inner());
            }
        }
    }

    /// Queues `learner`'s checkpoint; fails if an earlier write failed.
    pub fn submit(&self, learner: &Learner) -> Result<(), CheckpointError> {
        let copy = learner.clone();
        let (slot, wake) = &*self.shared;
        let mut s = slot.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(e) = s.failed.take() {
            return Err(e);
        }
        s.pending = Some(copy);
        wake.notify_all();
        Ok(())
    }

    /// Waits until every queued checkpoint is on disk; the first failed write, if any.
    pub fn flush(&self) -> Result<(), CheckpointError> {
        let (slot, wake) = &*self.shared;
        let mut s = slot.lock().unwrap_or_else(|e| e.into_inner());
        while s.pending.is_some() || s.writing {
            // A writer thread that died (a panic) would never finish: say so instead of waiting.
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return Err(CheckpointError::Write {
                    path: self.path.clone(),
                    source: std::io::Error::other("the checkpoint writer thread stopped"),
                });
            }
            s = wake
                .wait_timeout(s, std::time::Duration::from_millis(100))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        s.failed.take().map_or(Ok(()), Err)
    }

    /// Writes `learner`'s checkpoint and waits until it and everything before it is on disk.
    pub fn save(&self, learner: &Learner) -> Result<(), CheckpointError> {
        self.submit(learner)?;
        self.flush()
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        {
            let (slot, wake) = &*self.shared;
            slot.lock().unwrap_or_else(|e| e.into_inner()).closed = true;
            wake.notify_all();
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

pub fn load(path: &Path) -> Result<Learner, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let corrupt = |why: &str| CheckpointError::Corrupt {
        path: path.to_path_buf(),
        why: why.to_string(),
    };
    let magic = bytes.get(..8).unwrap_or_default();
    if bytes.len() < 24
        || ![MAGIC, MAGIC_V3, MAGIC_V2, MAGIC_V1]
            .iter()
            .any(|m| magic == *m)
    {
        return Err(corrupt("no checkpoint header"));
    }
    let len = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
    let sum = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
    let body = &bytes[24..];
    if body.len() != len {
        return Err(corrupt(&format!(
            "truncated: {} of {len} bytes",
            body.len()
        )));
    }
    if protocol::wire::fnv1a(body) != sum {
        return Err(corrupt("checksum mismatch"));
    }
    let (s, used): (Stored, usize) =
        bincode::serde::decode_from_slice(body, bincode::config::standard())
            .map_err(|e| corrupt(&e.to_string()))?;
    // The magic's last byte is the version's digit, '1' to '4' (checked above).
    let version = magic[7] - b'0';
    let mut rest = &body[used..];
    let config = PpoConfig::from_toml(&s.config_toml)
        .map_err(|e| corrupt(&format!("its configuration: {e}")))?;
    let return_rms: RunningMeanStd = if version >= 2 {
        take(&mut rest).map_err(|e| corrupt(&e))?
    } else {
        RunningMeanStd::new(1)
    };
    let task_hash: Option<String> = if version >= 3 {
        take(&mut rest).map_err(|e| corrupt(&e))?
    } else {
        None
    };
    let adaptive_lr: f64 = if version >= 4 {
        take(&mut rest).map_err(|e| corrupt(&e))?
    } else {
        config.lr
    };
    let layout = transport::run_layout(&config, s.layout.obs_dim, s.layout.act_dim)
        .map_err(|e| corrupt(&format!("its configuration: {e}")))?;
    if layout.activation != s.layout.activation
        || s.params.len() != layout.param_count()
        || s.adam.m.len() != s.params.len()
        || s.obs_rms.dim() != layout.obs_dim
        || return_rms.dim() != 1
    {
        return Err(corrupt("sizes do not match its layout"));
    }
    Ok(Learner {
        threads: crate::Threads::of(config.learner_threads),
        config,
        layout,
        params: s.params,
        adam: s.adam,
        obs_rms: s.obs_rms,
        reward_scaler: s.reward_scaler,
        return_rms,
        rng: s.rng,
        iteration: s.iteration,
        global_step: s.global_step,
        adaptive_lr,
        task_hash,
    })
}

/// Decodes the next appended item of a checkpoint's body and moves past it.
fn take<T: serde::de::DeserializeOwned>(rest: &mut &[u8]) -> Result<T, String> {
    let (value, used) = bincode::serde::decode_from_slice(rest, bincode::config::standard())
        .map_err(|e| e.to_string())?;
    *rest = &rest[used..];
    Ok(value)
}

/// Writes the current policy where `video_every`, `policy_every` and `eval_every` (for the
/// evaluator) want it after this iteration. A failure is logged, not raised: neither is worth a run.
pub fn save_policies_if_due(learner: &Learner, run_dir: &Path) {
    let run_dir = RunDir::new(run_dir);
    let due = [
        (
            learner.config.video_every,
            "video",
            run_dir.video_model(learner.iteration),
        ),
        (
            learner.config.policy_every,
            "kept policy",
            run_dir.policy(learner.iteration),
        ),
        (
            learner.config.eval_every,
            "policy to evaluate",
            run_dir.eval_candidate(learner.iteration),
        ),
    ];
    for (every, what, path) in due {
        if every == 0 || !learner.iteration.is_multiple_of(every) {
            continue;
        }
        let written = path
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .map_err(|e| e.to_string())
            .and_then(|_| save_model(learner, &path).map_err(|e| e.to_string()));
        if let Err(e) = written {
            tracing::warn!(
                "no {what} of iteration {}: writing {}: {e}",
                learner.iteration,
                path.display()
            );
        }
    }
}

fn model_info(learner: &Learner) -> policy::export::ModelInfo {
    policy::export::ModelInfo {
        task: learner.config.task.clone(),
        policy_version: learner.iteration,
        global_step: learner.global_step,
        config_hash: protocol::wire::fnv1a(learner.config.to_toml().as_bytes()),
        task_hash: learner.task_hash.clone(),
        evaluation: None,
    }
}

/// Writes the learner's current policy as a model file (see [`policy::export`]).
pub fn save_model(learner: &Learner, path: &Path) -> Result<(), policy::export::ModelError> {
    policy::export::save_model(
        path,
        &learner.snapshot(),
        &learner.obs_rms,
        &model_info(learner),
    )
}

/// The run's trained policy: `model.safetensors` and its ONNX twin `model.onnx`, in `run_dir`.
pub fn save_run_model(learner: &Learner, run_dir: &Path) -> Result<(), policy::export::ModelError> {
    let dir = RunDir::new(run_dir);
    save_model(learner, &dir.model())?;
    policy::onnx::save_onnx(
        &dir.model_onnx(),
        &learner.snapshot(),
        &model_info(learner),
        false,
    )
}

#[cfg(test)]
mod tests {
    use super::{CheckpointError, MAGIC_V1, Writer, framed, load, version1_body};
    use crate::ppo::Learner;
    use protocol::config::PpoConfig;
    use protocol::run_dir::RunDir;

    fn learner_at(iteration: u64) -> Learner {
        let mut l = Learner::new(&PpoConfig::default(), 3, 2);
        l.iteration = iteration;
        l.params[0] = iteration as f32;
        l
    }

    #[test]
    fn the_writer_leaves_the_newest_checkpoint_whole_on_disk() {
        let dir = std::env::temp_dir().join(format!("ckpt-writer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = RunDir::new(&dir).checkpoint();
        let writer = Writer::new(&path);
        for k in 1..=20 {
            writer.submit(&learner_at(k)).expect("queued");
        }
        writer.flush().expect("written");
        let got = load(&path).expect("a whole checkpoint");
        assert_eq!((got.iteration, got.params[0]), (20, 20.0));
        writer.save(&learner_at(21)).expect("written");
        assert_eq!(load(&path).expect("loads").iteration, 21);
        drop(writer);
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn the_return_statistics_round_trip_and_a_version_1_checkpoint_still_loads() {
        let dir = std::env::temp_dir().join(format!("ckpt-v1-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = RunDir::new(&dir).checkpoint();
        let mut l = learner_at(7);
        l.return_rms.update(&[3.0, 5.0, 10.0]);
        l.adaptive_lr = 1.25e-5;
        Writer::new(&path).save(&l).expect("written");
        assert_eq!(load(&path).expect("loads"), l, "the adaptive lr too");
        std::fs::write(&path, framed(MAGIC_V1, &version1_body(l.clone()))).expect("written");
        let old = load(&path).expect("a version-1 checkpoint loads");
        assert_eq!(old.return_rms, policy::normalizer::RunningMeanStd::new(1));
        assert_eq!(
            old.adaptive_lr, old.config.lr,
            "an older run's starts at lr"
        );
        assert_eq!((old.params, old.iteration), (l.params, 7));
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn a_failed_write_is_reported_by_the_next_call() {
        let path = std::env::temp_dir()
            .join(format!("ckpt-missing-{}", std::process::id()))
            .join(protocol::run_dir::CHECKPOINT);
        let writer = Writer::new(&path);
        writer.submit(&learner_at(1)).expect("queued");
        match writer.flush() {
            Err(CheckpointError::Write { path: p, .. }) => assert_eq!(p, path),
            other => panic!("expected a write error, got {other:?}"),
        }
        // Reported once; a later write that fails again reports again.
        assert!(writer.save(&learner_at(2)).is_err());
        assert!(!path.exists());
    }
}
