//! `orchestrator export`: a model file (a run's model.safetensors, or any model file) as an ONNX
//! model with the observation normalization inside (`policy::onnx` is the contract).

use std::path::PathBuf;

use anyhow::Context;
use protocol::run_dir::RunDir;
use serde_json::json;

#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// A run directory: its model.safetensors (use --model DIR/best.safetensors for its best).
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "model",
        required_unless_present = "model"
    )]
    pub run: Option<PathBuf>,
    /// A model file (model.safetensors, best.safetensors, a kept policy).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// The ONNX file to write: input `obs` [batch, obs_dim] (raw observations), output `action`
    /// [batch, act_dim] (the mean action).
    #[arg(long, value_name = "OUT")]
    pub onnx: PathBuf,
    /// Also output `log_std` [act_dim], the policy's log standard deviation (for sampling).
    #[arg(long)]
    pub stochastic_head: bool,
}

/// Writes the ONNX file; returns the JSON line `export` prints.
pub fn run(args: &ExportArgs) -> anyhow::Result<serde_json::Value> {
    let model = match (&args.run, &args.model) {
        (_, Some(m)) => m.clone(),
        (Some(dir), None) => RunDir::new(dir).model(),
        (None, None) => anyhow::bail!("pass --run DIR or --model FILE"),
    };
    let (snapshot, _, info) = policy::export::load_model(&model)?;
    if args.onnx.is_dir() {
        anyhow::bail!(
            "--onnx {} is a directory; name the file to write (e.g. policy.onnx)",
            args.onnx.display()
        );
    }
    policy::onnx::save_onnx(&args.onnx, &snapshot, &info, args.stochastic_head)
        .with_context(|| format!("exporting {}", model.display()))?;
    Ok(json!({
        "onnx": args.onnx,
        "model": model,
        "task": info.task,
        "obs_dim": snapshot.layout.obs_dim,
        "act_dim": snapshot.layout.act_dim,
        "global_step": info.global_step,
        "opset": policy::onnx::OPSET,
        "stochastic_head": args.stochastic_head,
    }))
}
