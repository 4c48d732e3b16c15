//! `actor step` and `actor bench` as a user runs them: the real binary, stdin/stdout, exit codes.

use std::io::Write;
use std::process::{Command, Output, Stdio};

use integration_tests::bin;

fn actor(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(bin("actor"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn actor");
    let mut pipe = child.stdin.take().expect("stdin");
    let input = stdin.to_string();
    let writer = std::thread::spawn(move || {
        let _ = pipe.write_all(input.as_bytes()); // the child may exit early on bad input
    });
    let output = child.wait_with_output().expect("actor output");
    writer.join().expect("writer");
    output
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn step_writes_reset_then_steps_then_reset_after_episode_end() {
    let out = actor(
        &[
            "step",
            "--task",
            "HalfCheetah-v5",
            "--max-episode-len",
            "2",
            "--seed",
            "3",
        ],
        "[0,0,0,0,0,0]\n[0.5,0.5,0.5,0.5,0.5,0.5]\n[1,1,1,1,1,1]\n",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .expect("utf8")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    assert_eq!(lines.len(), 5, "reset, step, step(truncated), reset, step");
    assert_eq!(lines[0]["reset"], true);
    assert_eq!(lines[0]["obs"].as_array().expect("obs").len(), 17);
    assert_eq!(lines[1]["truncated"], false);
    assert_eq!(lines[2]["truncated"], true);
    assert_eq!(lines[2]["terminated"], false);
    assert_eq!(lines[3]["reset"], true);
    assert!(lines[4]["reward"].is_f64());
}

#[test]
fn step_keys_come_in_the_documented_order() {
    let out = actor(&["step", "--task", "Hopper"], "[0,0,0]\n");
    let text = String::from_utf8(out.stdout).expect("utf8");
    let mut lines = text.lines();
    assert!(
        lines
            .next()
            .expect("reset line")
            .starts_with("{\"reset\":true,\"obs\":[")
    );
    let step = lines.next().expect("step line");
    assert!(step.starts_with("{\"obs\":["), "{step}");
    let (r, te, tr) = (
        step.find("\"reward\""),
        step.find("\"terminated\""),
        step.find("\"truncated\""),
    );
    assert!(r < te && te < tr, "{step}");
}

#[test]
fn garbage_on_stdin_names_the_line_and_exits_2() {
    for (input, needle) in [
        ("[0,0,0]\nnot json\n", "stdin line 2"),
        ("[0,0,0]\n[0,0,0]\n{\"a\":1}\n", "stdin line 3"),
        ("[0, \"x\", 0]\n", "stdin line 1"),
        ("[0,0]\n", "action has 2 numbers, Hopper-v5 takes 3"),
    ] {
        let out = actor(&["step", "--task", "hopper"], input);
        assert_eq!(out.status.code(), Some(2), "{input:?}: {}", stderr(&out));
        let err = stderr(&out);
        assert!(err.contains(needle), "{input:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn unknown_task_lists_the_known_ones_and_exits_2() {
    let out = actor(&["step", "--task", "Humanoid-v4"], "");
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("unknown task 'Humanoid-v4'") && err.contains("InvertedDoublePendulum"),
        "{err}"
    );
}

/// `actor tasks` prints the task table for scripts: every task, its sizes and parameters.
#[test]
fn tasks_lists_every_task_with_sizes_and_parameters() {
    let out = actor(&["tasks", "--names"], "");
    assert!(out.status.success(), "{}", stderr(&out));
    let names: Vec<String> = String::from_utf8(out.stdout)
        .expect("utf8")
        .lines()
        .map(str::to_string)
        .collect();
    let table: Vec<&str> = actor::task::builtin::all()
        .iter()
        .map(|t| t.name.as_str())
        .collect();
    assert_eq!(names, table);
    let out = actor(&["tasks", "--json"], "");
    assert!(out.status.success(), "{}", stderr(&out));
    let rows: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .expect("utf8")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(rows.len(), table.len());
    let humanoid = rows
        .iter()
        .find(|r| r["task"] == "Humanoid")
        .expect("Humanoid");
    assert_eq!(
        (humanoid["obs_dim"].as_u64(), humanoid["act_dim"].as_u64()),
        (Some(348), Some(17))
    );
    assert_eq!(humanoid["params"]["healthy_z_range"], "[1, 2]");
    let out = actor(&["tasks"], "");
    let text = String::from_utf8(out.stdout).expect("utf8");
    assert!(
        text.contains("Pusher-v5") && text.contains("reward_near_weight = 0.5"),
        "{text}"
    );
}

#[test]
fn zero_max_episode_len_is_a_usage_error() {
    let out = actor(&["step", "--task", "Hopper", "--max-episode-len", "0"], "");
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
}

#[test]
fn bench_ends_with_a_json_line_of_figures() {
    let out = actor(&["bench", "--task", "Hopper", "--steps", "300"], "");
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).expect("utf8");
    let last = text.lines().last().expect("a line");
    let v: serde_json::Value = serde_json::from_str(last).expect("last line is JSON");
    assert_eq!(v["task"], "Hopper-v5");
    for key in ["env_steps_per_s", "bare_steps_per_s", "ratio"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key}: {v}");
    }
}
