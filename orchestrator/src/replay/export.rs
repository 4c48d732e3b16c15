//! `orchestrator export`: a model file (a run's model.safetensors, or any model file) as an ONNX
//! model with the observation normalization inside (`policy::onnx` is the contract).

use std::path::PathBuf;

use anyhow::Context;
use serde_json::json;

#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// With --task (or --run), a model trained on another task is refused.
    #[command(flatten)]
    pub source: super::source::PolicySource,
    #[command(flatten)]
    pub assets: actor::cli::Assets,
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
    let resolved = args.source.resolve(None)?;
    let model = resolved.model.clone();
    let (snapshot, _, info) = policy::export::load_model(&model)?;
    if let Some(spec) = &resolved.task {
        let assets = args.assets.dir.as_deref();
        super::eval::check_trained_on(&model, &info, spec, &resolved.params, assets)?;
    }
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
