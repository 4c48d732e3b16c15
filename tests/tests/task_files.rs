//! A task of one's own, through the real binaries: the run dir keeps the task file and every
//! file its model loads, with their hashes; eval and resume use that copy, refuse it once a file
//! of it changed, and a model is refused on a task whose files differ.

use std::process::Command;

use integration_tests::{Run, WATCHDOG, bin, write_hopper_task_file};

fn orchestrator(args: &[&str]) -> (i32, String) {
    let out = Command::new(bin("orchestrator"))
        .args(args)
        .output()
        .expect("orchestrator");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

#[test]
fn a_task_file_run_is_self_contained_and_checked_by_hash() {
    let robot = integration_tests::TempDir::new("task-file-robot");
    let task = write_hopper_task_file(robot.path());
    let run = Run::with_task("task-file-run", task.to_str().expect("utf8"));
    let mut up = run.start(1, 2048, &[]);
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    let dir = run.dir.to_str().expect("utf8");

    // The copy and its manifest; the config names the copy.
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.dir.join("task/manifest.json")).expect("manifest"),
    )
    .expect("json");
    let paths: Vec<&str> = manifest["files"]
        .as_array()
        .expect("files")
        .iter()
        .map(|f| f["path"].as_str().expect("path"))
        .collect();
    assert_eq!(
        paths,
        ["my_hopper.toml", "models/hopper.xml", "models/visual.xml"]
    );
    for p in &paths {
        assert!(run.dir.join("task").join(p).is_file(), "{p} copied");
    }
    let config = std::fs::read_to_string(run.dir.join("config.toml")).expect("config");
    assert!(
        config.contains("task = \"task/my_hopper.toml\""),
        "{config}"
    );
    let s = run.summary();
    assert_eq!(s["task"], "MyHopper", "{s}");
    let (_, meta) = policy::export::load_model(&run.dir.join("model.safetensors"))
        .map(|(_, _, info)| ((), info))
        .expect("model");
    assert_eq!(
        meta.task_hash.as_deref(),
        manifest["hash"].as_str(),
        "the model records the hash"
    );

    // The robot's own folder gone: the run dir is enough.
    drop(robot);
    let (code, out) = orchestrator(&["eval", "--run", dir, "--episodes", "1"]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("\"task\":\"MyHopper\""), "{out}");
    let (code, out) = orchestrator(&["up", "--resume", dir, "--total-steps", "3072"]);
    assert_eq!(code, 0, "{out}");

    // A model on another task (Hopper's built-in: the same numbers, other files) is refused.
    let model = run.dir.join("model.safetensors");
    let model = model.to_str().expect("utf8");
    let (code, out) = orchestrator(&["eval", "--model", model, "--task", "Hopper"]);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.contains("was trained on task/my_hopper.toml (task hash"),
        "{out}"
    );

    // A file of the copy changed: eval and resume refuse, and the run dir is left as it was.
    let metrics = std::fs::read(run.dir.join("metrics.csv")).expect("metrics");
    let visual = run.dir.join("task/models/visual.xml");
    let text = std::fs::read_to_string(&visual).expect("visual.xml");
    std::fs::write(&visual, text.replace("2048", "1024")).expect("write");
    let (code, out) = orchestrator(&["eval", "--run", dir, "--episodes", "1"]);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.contains("visual.xml has changed since the run began"),
        "{out}"
    );
    let (code, out) = orchestrator(&["up", "--resume", dir, "--total-steps", "4096"]);
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("has changed since the run began"), "{out}");
    assert_eq!(
        std::fs::read(run.dir.join("metrics.csv")).expect("metrics"),
        metrics
    );
}

/// `up` checks a task file before it writes anything: a misspelt name is exit 2, no run dir.
#[test]
fn up_refuses_a_broken_task_file_before_writing_anything() {
    let robot = integration_tests::TempDir::new("task-file-broken");
    let task = write_hopper_task_file(robot.path());
    let text = std::fs::read_to_string(&task).expect("task");
    std::fs::write(
        &task,
        text.replace("joint = \"rootz\"", "joint = \"root_z\""),
    )
    .expect("write");
    let run = Run::with_task("task-file-broken-run", task.to_str().expect("utf8"));
    let dir = run.dir.to_str().expect("utf8");
    let (code, out) = orchestrator(&[
        "up",
        "--task",
        &run.task,
        "--run-dir",
        dir,
        "--total-steps",
        "4096",
    ]);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.contains("health.require[1]") && out.contains("no joint named 'root_z'"),
        "{out}"
    );
    assert!(!run.dir.exists(), "nothing written");
}
