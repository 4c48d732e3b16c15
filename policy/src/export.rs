//! The model file every run writes (`D/model.safetensors`), in PyTorch's `nn.Linear` layout so a
//! PyTorch user loads it with the `safetensors` package alone.
//!
//! Tensors (f32 unless noted):
//! - `policy.{0,2,…,2L}.weight` `[out, in]` and `.bias` `[out]`: the policy MLP with L hidden
//!   layers (metadata `policy_hidden`, "64,64" by default), as an
//!   `nn.Sequential(Linear, Tanh|ReLU, …, Linear)` whose output is the action mean;
//! - `log_std` `[act_dim]`: the state-independent log standard deviation;
//! - `value.{0,2,…}.weight` / `.bias`: the value MLP (metadata `value_hidden`), one output;
//! - `obs_norm.mean`, `obs_norm.var` `[obs_dim]` and `obs_norm.count` `[1]` (f64): observations are
//!   fed as `clip((obs − mean) / sqrt(var + 1e-8), −10, 10)` when metadata `normalize_obs` is
//!   "true".
//!
//! Metadata (strings): `format` ("ppo-iox/1"), `task`, `obs_dim`, `act_dim`, `activation`
//! ("tanh" | "relu"), `policy_hidden`, `value_hidden` (widths, comma-separated), `normalize_obs`,
//! `policy_version`, `global_step`, `config_hash`, `task_hash`. A file without the widths is 64,64
//! (older runs). A policy the evaluator scored (best.safetensors) also has `eval_return_mean`,
//! `eval_return_std`, `eval_length_mean` and `eval_episodes`.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::layout::{PolicyLayout, Widths};
use crate::mlp::{Activation, MlpShape};
use crate::normalizer::RunningMeanStd;
use crate::snapshot::PolicySnapshot;

pub const FORMAT: &str = "ppo-iox/1";

/// What a model file holds besides the tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub task: String,
    pub policy_version: u64,
    pub global_step: u64,
    pub config_hash: u64,
    /// The hash of the task's bundle (`protocol::task_bundle`); absent in older models.
    pub task_hash: Option<String>,
    /// How the evaluator scored this policy, when it did (best.safetensors).
    pub evaluation: Option<Evaluation>,
}

/// A policy's score over deterministic evaluation episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub episodes: u32,
}

impl Evaluation {
    /// Its metadata entries (f64 written shortest-exact, so they read back equal).
    pub fn metadata(&self) -> [(&'static str, String); 4] {
        [
            ("eval_return_mean", self.return_mean.to_string()),
            ("eval_return_std", self.return_std.to_string()),
            ("eval_length_mean", self.length_mean.to_string()),
            ("eval_episodes", self.episodes.to_string()),
        ]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot write model {path}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot read model {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not a model file of this project ({why})")]
    Invalid { path: String, why: String },
}

fn le_bytes_f32(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The MLP's layers as PyTorch `[out, in]` row-major weights and biases.
pub(crate) fn torch_layers(
    shape: &MlpShape,
    params: &[f32],
) -> Vec<(Vec<f32>, Vec<f32>, usize, usize)> {
    shape
        .layers()
        .iter()
        .map(|l| {
            // Ours: (o, i) at o + i·out (column-major); PyTorch's: o·in + i.
            let mut w = vec![0.0f32; l.outputs * l.inputs];
            for o in 0..l.outputs {
                for i in 0..l.inputs {
                    w[o * l.inputs + i] = params[l.weight + o + i * l.outputs];
                }
            }
            (
                w,
                params[l.bias..l.bias + l.outputs].to_vec(),
                l.outputs,
                l.inputs,
            )
        })
        .collect()
}

/// The metadata a model file and its ONNX twin share: what the policy is and where it came from.
pub(crate) fn described(
    snapshot: &PolicySnapshot,
    info: &ModelInfo,
) -> impl Iterator<Item = (&'static str, String)> {
    let layout = &snapshot.layout;
    let activation = match layout.activation {
        Activation::Tanh => "tanh",
        Activation::Relu => "relu",
    };
    [
        ("task", info.task.clone()),
        ("obs_dim", layout.obs_dim.to_string()),
        ("act_dim", layout.act_dim.to_string()),
        ("activation", activation.to_string()),
        ("policy_hidden", layout.policy_hidden.to_string()),
        ("normalize_obs", snapshot.obs.enabled.to_string()),
        ("policy_version", info.policy_version.to_string()),
        ("global_step", info.global_step.to_string()),
    ]
    .into_iter()
    .chain(info.task_hash.clone().map(|h| ("task_hash", h)))
    .chain(info.evaluation.iter().flat_map(Evaluation::metadata))
}

/// Writes `bytes` to `path` whole or not at all ([`protocol::file::write_atomic`]).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    protocol::file::write_atomic(path, bytes).map_err(|source| ModelError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `snapshot` (its parameters) and the observation statistics to `path`, atomically.
pub fn save_model(
    path: &Path,
    snapshot: &PolicySnapshot,
    obs_rms: &RunningMeanStd,
    info: &ModelInfo,
) -> Result<(), ModelError> {
    let layout = &snapshot.layout;
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (prefix, shape, range) in [
        ("policy", layout.policy_shape(), layout.policy_range()),
        ("value", layout.value_shape(), layout.value_range()),
    ] {
        for (k, (w, b, out, inp)) in torch_layers(&shape, &snapshot.params[range])
            .into_iter()
            .enumerate()
        {
            owned.push((
                format!("{prefix}.{}.weight", 2 * k),
                Dtype::F32,
                vec![out, inp],
                le_bytes_f32(&w),
            ));
            owned.push((
                format!("{prefix}.{}.bias", 2 * k),
                Dtype::F32,
                vec![out],
                le_bytes_f32(&b),
            ));
        }
    }
    owned.push((
        "log_std".into(),
        Dtype::F32,
        vec![layout.act_dim],
        le_bytes_f32(snapshot.log_std()),
    ));
    let f64s = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    owned.push((
        "obs_norm.mean".into(),
        Dtype::F64,
        vec![layout.obs_dim],
        f64s(&obs_rms.mean),
    ));
    owned.push((
        "obs_norm.var".into(),
        Dtype::F64,
        vec![layout.obs_dim],
        f64s(&obs_rms.var),
    ));
    owned.push((
        "obs_norm.count".into(),
        Dtype::F64,
        vec![1],
        f64s(&[obs_rms.count]),
    ));
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                TensorView::new(*d, s.clone(), b).expect("shape matches bytes"),
            )
        })
        .collect();
    let metadata: HashMap<String, String> = [
        ("format", FORMAT.to_string()),
        ("value_hidden", layout.value_hidden.to_string()),
        ("config_hash", format!("{:016x}", info.config_hash)),
    ]
    .into_iter()
    .chain(described(snapshot, info))
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let bytes = safetensors::serialize(views, Some(metadata)).map_err(|e| ModelError::Write {
        path: path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })?;
    write_atomic(path, &bytes)
}

/// A model file being read: its metadata and tensors, each check's error naming the file.
struct ModelReader<'a> {
    path: String,
    meta: HashMap<String, String>,
    tensors: SafeTensors<'a>,
}

impl ModelReader<'_> {
    fn invalid(&self, why: String) -> ModelError {
        ModelError::Invalid {
            path: self.path.clone(),
            why,
        }
    }

    fn get(&self, k: &str) -> Result<String, ModelError> {
        (self.meta.get(k).cloned()).ok_or_else(|| self.invalid(format!("no metadata key {k}")))
    }

    /// The evaluation figures, when the file has them.
    fn evaluation(&self) -> Result<Option<Evaluation>, ModelError> {
        if !self.meta.contains_key("eval_return_mean") {
            return Ok(None);
        }
        let real = |k: &str| {
            (self.get(k)?.parse::<f64>())
                .map_err(|_| self.invalid(format!("metadata {k} is not a number")))
        };
        Ok(Some(Evaluation {
            return_mean: real("eval_return_mean")?,
            return_std: real("eval_return_std")?,
            length_mean: real("eval_length_mean")?,
            episodes: self.num("eval_episodes")? as u32,
        }))
    }

    fn num(&self, k: &str) -> Result<u64, ModelError> {
        (self.get(k)?.parse::<u64>())
            .map_err(|_| self.invalid(format!("metadata {k} is not a number")))
    }

    /// A network's hidden widths; files from before widths were recorded have the default.
    fn widths(&self, k: &str) -> Result<Widths, ModelError> {
        let Some(text) = self.meta.get(k) else {
            return Ok(Widths::DEFAULT);
        };
        let list: Result<Vec<usize>, _> = text.split(',').map(|w| w.trim().parse()).collect();
        list.map_err(|_| self.invalid(format!("metadata {k} = {text:?} is not a list of widths")))
            .and_then(|l| Widths::new(&l).map_err(|e| self.invalid(format!("metadata {k}: {e}"))))
    }

    fn layout(&self) -> Result<PolicyLayout, ModelError> {
        let activation = match self.get("activation")?.as_str() {
            "tanh" => Activation::Tanh,
            "relu" => Activation::Relu,
            other => return Err(self.invalid(format!("unknown activation {other}"))),
        };
        Ok(PolicyLayout {
            obs_dim: self.num("obs_dim")? as usize,
            act_dim: self.num("act_dim")? as usize,
            activation,
            policy_hidden: self.widths("policy_hidden")?,
            value_hidden: self.widths("value_hidden")?,
        })
    }

    /// Tensor `name`'s bytes, checked to be of `dtype` and `shape`.
    fn read(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<Vec<u8>, ModelError> {
        let t =
            (self.tensors.tensor(name)).map_err(|_| self.invalid(format!("no tensor {name}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(self.invalid(format!(
                "tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}",
                t.dtype(),
                t.shape()
            )));
        }
        Ok(t.data().to_vec())
    }

    fn f32s(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, ModelError> {
        let bytes = self.read(name, Dtype::F32, shape)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    fn f64s(&self, name: &str, shape: &[usize]) -> Result<Vec<f64>, ModelError> {
        let bytes = self.read(name, Dtype::F64, shape)?;
        Ok(bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// The flat parameter vector: each `nn.Linear`'s `[out, in]` weight back into our
    /// column-major layout, its bias, and log_std.
    fn params(&self, layout: &PolicyLayout) -> Result<Vec<f32>, ModelError> {
        let mut params = vec![0.0f32; layout.param_count()];
        for (prefix, shape, range) in [
            ("policy", layout.policy_shape(), layout.policy_range()),
            ("value", layout.value_shape(), layout.value_range()),
        ] {
            let base = range.start;
            for (k, l) in shape.layers().iter().enumerate() {
                let w = self.f32s(
                    &format!("{prefix}.{}.weight", 2 * k),
                    &[l.outputs, l.inputs],
                )?;
                let b = self.f32s(&format!("{prefix}.{}.bias", 2 * k), &[l.outputs])?;
                for o in 0..l.outputs {
                    for i in 0..l.inputs {
                        params[base + l.weight + o + i * l.outputs] = w[o * l.inputs + i];
                    }
                }
                params[base + l.bias..base + l.bias + l.outputs].copy_from_slice(&b);
            }
        }
        let log_std = self.f32s("log_std", &[layout.act_dim])?;
        params[layout.log_std_range()].copy_from_slice(&log_std);
        Ok(params)
    }
}

/// Reads a model file back into a snapshot (and its statistics and info).
pub fn load_model(path: &Path) -> Result<(PolicySnapshot, RunningMeanStd, ModelInfo), ModelError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| ModelError::Read {
        path: p.clone(),
        source,
    })?;
    let invalid = |why: String| ModelError::Invalid {
        path: p.clone(),
        why,
    };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| invalid(e.to_string()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(invalid(match meta.get("format") {
            None => "no metadata key format".to_string(),
            found => format!("format {found:?}, expected {FORMAT}"),
        }));
    }
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| invalid(e.to_string()))?;
    let r = ModelReader {
        path: p.clone(),
        meta,
        tensors,
    };
    let layout = r.layout()?;
    let params = r.params(&layout)?;
    let obs_rms = RunningMeanStd {
        mean: r.f64s("obs_norm.mean", &[layout.obs_dim])?,
        var: r.f64s("obs_norm.var", &[layout.obs_dim])?,
        count: r.f64s("obs_norm.count", &[1])?[0],
    };
    let normalize = r.get("normalize_obs")? == "true";
    let info = ModelInfo {
        task: r.get("task")?,
        policy_version: r.num("policy_version")?,
        global_step: r.num("global_step")?,
        config_hash: u64::from_str_radix(&r.get("config_hash")?, 16)
            .map_err(|_| r.invalid("config_hash".into()))?,
        task_hash: r.meta.get("task_hash").cloned(),
        evaluation: r.evaluation()?,
    };
    let snapshot = PolicySnapshot {
        version: info.policy_version,
        layout,
        params,
        obs: obs_rms.obs_stats(normalize),
    };
    Ok((snapshot, obs_rms, info))
}
