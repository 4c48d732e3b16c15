//! The ONNX export, checked by runtimes nobody here wrote: tract (in Rust) and onnxruntime (a
//! throwaway venv, tests/onnx/) load what a run and `orchestrator export` write, and their actions
//! equal the policy's forward pass (`orchestrator eval`'s) on observations recorded from the run's
//! own policy; onnxruntime driving Gymnasium's Hopper-v5 scores what `orchestrator eval` scores.

use std::path::{Path, PathBuf};
use std::process::Command;

use integration_tests::{TempDir, bin, python_venv, repo_root};
use orchestrator::replay::eval::PolicyRunner;
use policy::snapshot::Sampler;
use tract_onnx::prelude::*;

/// A short serial run of `task` with `sets`; its run dir.
fn train(tmp: &TempDir, task: &str, sets: &[&str]) -> PathBuf {
    let run = tmp.path().join("run");
    let mut cmd = Command::new(bin("orchestrator"));
    cmd.args(["up", "--serial", "--task", task, "--total-steps", "4096"])
        .args(["--run-dir", run.to_str().expect("utf8")])
        .args(["--set", "rollout_len=1024", "--set", "batch_size=256"]);
    for s in sets {
        cmd.args(["--set", s]);
    }
    let out = cmd.output().expect("run orchestrator");
    assert!(
        out.status.success(),
        "training {task}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    run
}

/// `n` observations the run's own policy visits (deterministic episodes from seed 7), as f32 rows.
fn record_observations(run: &Path, n: usize) -> Vec<Vec<f32>> {
    let source = orchestrator::replay::source::PolicySource {
        run: Some(run.to_path_buf()),
        model: None,
        task: None,
    };
    let mut runner = PolicyRunner::load(&source, None, 7, false, None, None).expect("load the run");
    let mut rows = Vec::new();
    while rows.len() < n {
        runner
            .episode(|env| {
                if rows.len() < n {
                    rows.push(env.obs().iter().map(|&x| x as f32).collect());
                }
                Ok(())
            })
            .expect("episode");
    }
    rows
}

/// The policy's mean action for each row, one at a time, as `orchestrator eval` computes it.
fn policy_actions(model: &Path, rows: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let (snapshot, _, _) = policy::export::load_model(model).expect("model file");
    let mut sampler = Sampler::new(&snapshot.layout);
    rows.iter()
        .map(|r| {
            let obs: Vec<f64> = r.iter().map(|&x| x as f64).collect();
            sampler.mean(&snapshot, &obs).to_vec()
        })
        .collect()
}

/// tract's outputs for the whole batch at once: the action, and log_std when the file has it.
fn tract_outputs(onnx: &Path, rows: &[Vec<f32>]) -> (Vec<Vec<f32>>, Option<Vec<f32>>) {
    let (n, d) = (rows.len(), rows[0].len());
    let model = tract_onnx::onnx()
        .model_for_path(onnx)
        .expect("tract loads the file")
        .with_input_fact(0, f32::fact([n, d]).into())
        .expect("input fact")
        .into_optimized()
        .expect("optimize")
        .into_runnable()
        .expect("runnable");
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    let input = tract_ndarray::Array2::from_shape_vec((n, d), flat).expect("shape");
    let outputs = model
        .run(tvec!(Tensor::from(input).into()))
        .expect("tract runs the policy");
    let action = outputs[0].to_plain_array_view::<f32>().expect("f32 action");
    let act: Vec<Vec<f32>> = action
        .outer_iter()
        .map(|r| r.iter().copied().collect())
        .collect();
    let log_std = outputs.get(1).map(|t| {
        t.to_plain_array_view::<f32>()
            .expect("f32")
            .iter()
            .copied()
            .collect()
    });
    (act, log_std)
}

fn max_deviation(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            assert_eq!(x.len(), y.len());
            x.iter().zip(y).map(|(p, q)| (p - q).abs() as f64)
        })
        .fold(0.0, f64::max)
}

/// The venv with onnxruntime and Gymnasium (tests/onnx/requirements.txt).
fn venv() -> PathBuf {
    python_venv("onnx", &repo_root().join("tests/onnx/requirements.txt"))
}

/// onnxruntime's outputs for the batch: the action, and log_std when the file has it.
fn onnxruntime_outputs(onnx: &Path, rows: &[Vec<f32>]) -> (Vec<Vec<f32>>, Option<Vec<f32>>) {
    use std::io::Write;
    let mut child = Command::new(venv())
        .arg(repo_root().join("tests/onnx/ort_actions.py"))
        .arg(onnx)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run onnxruntime");
    let input = serde_json::to_vec(rows).expect("json");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(&input)
        .expect("feed");
    let out = child.wait_with_output().expect("onnxruntime");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let rows_of = |v: &serde_json::Value| -> Vec<f32> {
        (v.as_array().expect("row").iter())
            .map(|x| x.as_f64().expect("number") as f32)
            .collect()
    };
    let action = (v["action"].as_array().expect("action rows").iter())
        .map(rows_of)
        .collect();
    (action, v.get("log_std").map(rows_of))
}

/// The file's metadata as tract reads it (its own decoding of onnx.proto).
fn metadata(onnx: &Path) -> std::collections::BTreeMap<String, String> {
    let proto = tract_onnx::onnx()
        .proto_model_for_path(onnx)
        .expect("tract decodes the file");
    assert_eq!(
        proto
            .opset_import
            .iter()
            .map(|o| o.version)
            .collect::<Vec<_>>(),
        [policy::onnx::OPSET]
    );
    let graph = proto.graph.expect("a graph");
    let inputs: Vec<_> = graph.input.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(inputs, [policy::onnx::INPUT]);
    proto
        .metadata_props
        .into_iter()
        .map(|e| (e.key, e.value))
        .collect()
}

/// The run's model.onnx and `export --stochastic-head` of its model file, against the policy, in
/// tract and in onnxruntime; the largest deviations of each.
fn check_run(name: &str, task: &str, sets: &[&str]) -> (f64, f64) {
    let tmp = TempDir::new(name);
    let run = train(&tmp, task, sets);
    let model = run.join(protocol::run_dir::MODEL);
    let rows = record_observations(&run, 1000);
    let want = policy_actions(&model, &rows);

    let onnx = run.join(protocol::run_dir::MODEL_ONNX);
    let (got, log_std) = tract_outputs(&onnx, &rows);
    assert!(log_std.is_none(), "model.onnx has the action output only");
    let deviation = max_deviation(&want, &got);
    assert!(deviation <= 1e-5, "{task}: tract deviates by {deviation:e}");
    let (got, log_std) = onnxruntime_outputs(&onnx, &rows);
    assert!(log_std.is_none());
    let ort_deviation = max_deviation(&want, &got);
    assert!(
        ort_deviation <= 1e-5,
        "{task}: onnxruntime deviates by {ort_deviation:e}"
    );

    let exported = tmp.path().join("policy.onnx");
    let out = Command::new(bin("orchestrator"))
        .args(["export", "--model", model.to_str().expect("utf8"), "--onnx"])
        .arg(&exported)
        .arg("--stochastic-head")
        .output()
        .expect("run export");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line: serde_json::Value = serde_json::from_slice(
        out.stdout
            .split(|&b| b == b'\n')
            .rfind(|l| !l.is_empty())
            .expect("json"),
    )
    .expect("json line");
    let (snapshot, _, info) = policy::export::load_model(&model).expect("model");
    assert_eq!(line["obs_dim"], snapshot.layout.obs_dim);
    let (got, log_std) = tract_outputs(&exported, &rows);
    assert!(max_deviation(&want, &got) <= 1e-5);
    assert_eq!(log_std.as_deref(), Some(snapshot.log_std()));
    let (got, log_std) = onnxruntime_outputs(&exported, &rows);
    assert!(max_deviation(&want, &got) <= 1e-5);
    assert_eq!(log_std.as_deref(), Some(snapshot.log_std()));

    let meta = metadata(&exported);
    for key in policy::onnx::METADATA_KEYS {
        assert!(
            meta.contains_key(key),
            "{task}: metadata {key} missing: {meta:?}"
        );
    }
    assert_eq!(
        meta["task_hash"],
        info.task_hash.clone().expect("a task hash")
    );
    assert_eq!(meta["obs_dim"], snapshot.layout.obs_dim.to_string());
    assert_eq!(meta["act_dim"], snapshot.layout.act_dim.to_string());
    assert_eq!(meta["global_step"], info.global_step.to_string());
    assert_eq!(
        meta["policy_hidden"],
        snapshot.layout.policy_hidden.to_string()
    );
    assert_eq!(meta["stochastic_head"], "true");
    (deviation, ort_deviation)
}

#[test]
fn tract_and_onnxruntime_run_a_built_in_tasks_policy_as_the_policy_does() {
    let (t, o) = check_run("onnx-hopper", "Hopper", &[]);
    eprintln!("Hopper (tanh 64,64): max |Δaction| tract {t:e}, onnxruntime {o:e}");
}

#[test]
fn tract_and_onnxruntime_run_any_depth_width_and_activation_on_a_task_file() {
    let task = repo_root().join("examples/tasks/cheetah_run.toml");
    let sets = [
        "tanh_acts=false",
        "policy_hidden=[32, 48, 16]",
        "value_hidden=[16]",
    ];
    let (t, o) = check_run("onnx-taskfile", task.to_str().expect("utf8"), &sets);
    eprintln!("cheetah_run.toml (relu 32,48,16): max |Δaction| tract {t:e}, onnxruntime {o:e}");
}

#[test]
fn without_observation_normalization_the_graph_is_the_mlp_alone() {
    let (t, o) = check_run("onnx-raw", "InvertedPendulum", &["normalize_obs=false"]);
    eprintln!("InvertedPendulum (raw observations): max |Δaction| tract {t:e}, onnxruntime {o:e}");
}

#[test]
fn export_refuses_what_is_not_a_model() {
    let tmp = TempDir::new("onnx-bad");
    let bogus = tmp.path().join("model.safetensors");
    std::fs::write(&bogus, b"not a model").expect("write");
    let out = Command::new(bin("orchestrator"))
        .args(["export", "--model", bogus.to_str().expect("utf8"), "--onnx"])
        .arg(tmp.path().join("x.onnx"))
        .output()
        .expect("run export");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a model file"), "{err}");
    assert!(!tmp.path().join("x.onnx").exists());
}

/// docs/USAGE.md's deployment snippet, as written: the first Python block of "Deploying a policy".
fn deployment_snippet() -> String {
    let text = std::fs::read_to_string(repo_root().join("docs/USAGE.md")).expect("USAGE.md");
    let section = &text[text.find("## Deploying a policy").expect("the section")..];
    let start = section.find("```python\n").expect("a python block") + "```python\n".len();
    let len = section[start..].find("```").expect("its end");
    section[start..start + len].to_string()
}

#[test]
fn the_deployment_snippet_on_gymnasiums_hopper_scores_what_eval_scores() {
    let tmp = TempDir::new("onnx-snippet");
    let run = tmp.path().join("run");
    let out = Command::new(bin("orchestrator"))
        .args([
            "up",
            "--serial",
            "--task",
            "Hopper",
            "--total-steps",
            "61440",
            "--run-dir",
        ])
        .arg(&run)
        .output()
        .expect("train");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let script = tmp.path().join("deploy.py");
    std::fs::write(&script, deployment_snippet()).expect("write the snippet");
    let last_json = |out: &std::process::Output| -> serde_json::Value {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        serde_json::from_str(text.lines().last().expect("a line")).expect("json")
    };
    let gym = last_json(
        &Command::new(venv())
            .arg(&script)
            .arg(run.join(protocol::run_dir::MODEL_ONNX))
            .arg("10")
            .output()
            .expect("the snippet"),
    );
    let ours = last_json(
        &Command::new(bin("orchestrator"))
            .args(["eval", "--run"])
            .arg(&run)
            .args(["--episodes", "10"])
            .output()
            .expect("eval"),
    );
    assert_eq!(gym["task"], "Hopper-v5");
    assert_eq!(gym["global_step"], 61440);
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().expect(k);
    let (a, b) = (f(&gym, "return_mean"), f(&ours, "return_mean"));
    let (sa, sb) = (f(&gym, "return_std"), f(&ours, "return_std"));
    // Other initial states (NumPy's generator and ours), so the means agree within their spread.
    let tolerance = 3.0 * ((sa * sa + sb * sb) / 10.0).sqrt() + 0.01 * b.abs();
    eprintln!(
        "Hopper-v5, 10 episodes: onnxruntime on Gymnasium {a:.2} ± {sa:.2}, eval {b:.2} ± {sb:.2}"
    );
    assert!(
        (a - b).abs() <= tolerance,
        "Gymnasium {a} vs eval {b} (tolerance {tolerance})"
    );
    let (la, lb) = (f(&gym, "length_mean"), f(&ours, "length_mean"));
    assert!((la - lb).abs() <= 0.05 * lb + 2.0, "lengths {la} vs {lb}");
}
