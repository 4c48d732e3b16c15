//! `orchestrator up --serial`, the real binary: learning, determinism, the run directory, errors.

use std::process::{Command, Output};

use integration_tests::{TempDir, WALL_CLOCK_COLUMNS, adapted_lr, bin, field, read_metrics};

fn up(args: &[&str]) -> Output {
    Command::new(bin("orchestrator"))
        .arg("up")
        .args(args)
        .output()
        .expect("run orchestrator")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn inverted_pendulum_is_solved_within_100k_steps() {
    let tmp = TempDir::new("ip-learns");
    let run = tmp.path().join("run");
    let out = up(&[
        "--serial",
        "--task",
        "InvertedPendulum",
        "--total-steps",
        "100000",
        "--run-dir",
        run.to_str().expect("utf8"),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (header, rows) = read_metrics(&run.join(protocol::run_dir::METRICS));
    let last = rows.last().expect("rows");
    assert!(field(&header, last, "global_step") <= 100_000.0);
    // recent_return_mean: the last 10 episodes (the 100-episode window spans 100k steps of
    // 1000-step episodes, so it trails the policy by the whole budget).
    let recent = field(&header, last, "recent_return_mean");
    assert!(
        recent >= 950.0,
        "InvertedPendulum recent return {recent} < 950"
    );
    // The exported model, evaluated deterministically, balances too.
    let eval = |args: &[&str]| {
        Command::new(bin("orchestrator"))
            .arg("eval")
            .args(args)
            .output()
            .expect("run eval")
    };
    let out = eval(&["--run", run.to_str().expect("utf8"), "--episodes", "3"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).expect("utf8");
    let result: serde_json::Value =
        serde_json::from_str(text.lines().last().expect("json line")).expect("json");
    assert_eq!(result["episodes"], 3);
    assert!(result["length_mean"].as_f64().is_some() && result["return_std"].as_f64().is_some());
    assert!(
        result["return_mean"].as_f64().expect("return_mean") >= 950.0,
        "{result}"
    );
    // A model for another task, and a file that is not a model, are refused.
    let bad = tmp.path().join("bad.safetensors");
    std::fs::write(&bad, "garbage").expect("write");
    for (model, needle) in [
        (
            run.join(protocol::run_dir::MODEL),
            "was trained on InvertedPendulum",
        ),
        (bad, "not a model file"),
    ] {
        let out = eval(&["--model", model.to_str().expect("utf8"), "--task", "Hopper"]);
        assert_eq!(out.status.code(), Some(2));
        assert!(stderr(&out).contains(needle), "{}", stderr(&out));
    }
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join(protocol::run_dir::SUMMARY)).expect("summary"),
    )
    .expect("json");
    for key in [
        "total_steps",
        "wall_s",
        "final_episode_return_mean",
        "kl_early_stops",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    let columns = [
        "iteration",
        "global_step",
        "wall_s",
        "episode_return_mean",
        "episode_length_mean",
        "approx_kl",
        "epochs_run",
        "clip_frac",
        "policy_loss",
        "value_loss",
        "entropy",
        "lr",
        "std",
        "steps_per_s",
    ];
    for c in columns {
        assert!(header.iter().any(|h| h == c), "metrics.csv lacks {c}");
    }
}

fn small_run(dir: &std::path::Path, seed: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let out = up(&[
        "--serial",
        "--task",
        "Hopper",
        "--seed",
        seed,
        "--total-steps",
        "4096",
        "--set",
        "rollout_len=1024",
        "--set",
        "batch_size=128",
        "--set",
        "max_kl_divergence=0.02",
        "--run-dir",
        dir.to_str().expect("utf8"),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    read_metrics(&dir.join(protocol::run_dir::METRICS))
}

#[test]
fn the_same_seed_gives_identical_metrics_apart_from_wall_clock() {
    let tmp = TempDir::new("determinism");
    let (h1, a) = small_run(&tmp.path().join("a"), "7");
    let (_, b) = small_run(&tmp.path().join("b"), "7");
    let (_, c) = small_run(&tmp.path().join("c"), "8");
    let keep: Vec<usize> = (0..h1.len())
        .filter(|&i| !WALL_CLOCK_COLUMNS.contains(&h1[i].as_str()))
        .collect();
    let strip = |rows: &[Vec<String>]| -> Vec<Vec<String>> {
        rows.iter()
            .map(|r| keep.iter().map(|&i| r[i].clone()).collect())
            .collect()
    };
    assert_eq!(a.len(), 4);
    assert_eq!(strip(&a), strip(&b), "same seed, different metrics");
    assert_ne!(strip(&a), strip(&c), "different seeds, same metrics");
}

#[test]
fn tensorboard_events_hold_every_metrics_row() {
    let tmp = TempDir::new("tensorboard");
    let (_, rows) = small_run(&tmp.path().join("a"), "3");
    assert_eq!(rows.len(), 4);
    integration_tests::assert_events_match_metrics(&tmp.path().join("a"));
}

#[test]
fn plot_draws_one_panel_per_task_and_refuses_what_is_not_a_run() {
    let tmp = TempDir::new("plot");
    let runs = tmp.path().join("default");
    small_run(&runs.join("Hopper-s1"), "1");
    small_run(&runs.join("Hopper-s2"), "2");
    let png = tmp.path().join("fig.png");
    let dir = |name: &str| runs.join(name).to_str().expect("utf8").to_string();
    let out = Command::new(bin("orchestrator"))
        .args(["plot", &dir("Hopper-s1"), &dir("Hopper-s2"), "--out"])
        .arg(&png)
        .output()
        .expect("plot");
    assert!(out.status.success(), "{}", stderr(&out));
    let bytes = std::fs::read(&png).expect("png written");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "a PNG file");
    let (w, h) = (
        u32::from_be_bytes(bytes[16..20].try_into().expect("4")),
        u32::from_be_bytes(bytes[20..24].try_into().expect("4")),
    );
    assert_eq!((w, h), (430, 340), "one task: one panel");

    // Not a run dir, and a column that does not exist: one-line errors, exit 2, nothing written.
    let missing = Command::new(bin("orchestrator"))
        .args(["plot", tmp.path().to_str().expect("utf8"), "--out"])
        .arg(tmp.path().join("no.png"))
        .output()
        .expect("plot");
    assert_eq!(missing.status.code(), Some(2), "{}", stderr(&missing));
    assert!(
        stderr(&missing).contains("is not a run directory"),
        "{}",
        stderr(&missing)
    );
    let column = Command::new(bin("orchestrator"))
        .args(["plot", &dir("Hopper-s1"), "--metric", "reward", "--out"])
        .arg(tmp.path().join("no.png"))
        .output()
        .expect("plot");
    assert_eq!(column.status.code(), Some(2));
    assert!(
        stderr(&column).contains("no column reward"),
        "{}",
        stderr(&column)
    );
    assert!(!tmp.path().join("no.png").exists());
}

#[test]
fn the_resolved_config_is_written_to_the_run_dir() {
    let tmp = TempDir::new("config-written");
    let run = tmp.path().join("run");
    let out = up(&[
        "--serial",
        "--config",
        &integration_tests::repo_root()
            .join("configs/optimized.toml")
            .display()
            .to_string(),
        "--task",
        "Swimmer",
        "--total-steps",
        "4096",
        "--set",
        "rollout_len=2048",
        "--set",
        "gamma=0.9999",
        "--run-dir",
        run.to_str().expect("utf8"),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = std::fs::read_to_string(run.join(protocol::run_dir::CONFIG)).expect("config.toml");
    let config = protocol::config::PpoConfig::from_toml(&text).expect("valid config.toml");
    assert_eq!(
        (
            config.task.as_str(),
            config.gamma,
            config.rollout_len,
            config.lr
        ),
        ("Swimmer", 0.9999, 2048, 5e-3)
    );
    assert!(!config.learn_std && !config.tanh_acts);
}

#[test]
fn bad_input_is_a_one_line_error_with_exit_code_2() {
    let tmp = TempDir::new("bad-input");
    let run = tmp.path().join("run");
    let run_s = run.to_str().expect("utf8");
    let per_task = tmp.path().join("per_task.toml");
    std::fs::write(&per_task, "[per_task.Humanoid-v4]\ngamma = 0.9\n").expect("write");
    let per_task_s = per_task.to_str().expect("utf8");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--serial", "--config", per_task_s, "--run-dir", run_s],
            "[per_task.Humanoid-v4] names no task",
        ),
        (
            vec!["--serial", "--set", "lr=nan", "--run-dir", run_s],
            "lr",
        ),
        (
            vec!["--serial", "--set", "clip=inf", "--run-dir", run_s],
            "clip",
        ),
        (
            vec!["--serial", "--set", "batch_size=4096", "--run-dir", run_s],
            "batch_size",
        ),
        (
            // A config path that cannot be read as a file (root reads any file, so a directory
            // stands in for an unreadable one).
            vec!["--serial", "--config", "/tmp", "--run-dir", run_s],
            "/tmp",
        ),
        (
            vec!["--serial", "--task", "Humanoid-v4", "--run-dir", run_s],
            "unknown task 'Humanoid-v4'",
        ),
        (
            vec!["--serial", "--set", "gamma=2", "--run-dir", run_s],
            "gamma = 2",
        ),
        (
            vec!["--serial", "--set", "lerning_rate=1", "--run-dir", run_s],
            "lerning_rate",
        ),
        (
            vec![
                "--serial",
                "--config",
                "/nonexistent/x.toml",
                "--run-dir",
                run_s,
            ],
            "/nonexistent/x.toml",
        ),
        (
            vec![
                "--serial",
                "--set",
                "task_params.healthy_z_range=[1,2]",
                "--task",
                "Reacher",
                "--run-dir",
                run_s,
            ],
            "has no parameter",
        ),
        (
            vec!["--task", "Hopper", "--actors", "0", "--run-dir", run_s],
            "--actors 0",
        ),
        (
            vec!["--task", "Hopper", "--actors", "100000", "--run-dir", run_s],
            "max_actors",
        ),
        (
            vec!["--serial", "--actors", "2", "--run-dir", run_s],
            "cannot be used with",
        ),
        (
            vec![
                "--task",
                "Hopper",
                "--name",
                "bad name!",
                "--run-dir",
                run_s,
            ],
            "run id",
        ),
    ];
    for (args, needle) in cases {
        let out = up(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        let err = stderr(&out);
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn an_existing_run_is_never_overwritten() {
    let tmp = TempDir::new("no-overwrite");
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).expect("dir");
    std::fs::write(run.join(protocol::run_dir::METRICS), "precious").expect("write");
    let out = up(&[
        "--serial",
        "--task",
        "Hopper",
        "--total-steps",
        "2048",
        "--run-dir",
        run.to_str().expect("utf8"),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("already holds files"),
        "{}",
        stderr(&out)
    );
    assert_eq!(
        std::fs::read_to_string(run.join(protocol::run_dir::METRICS)).expect("read"),
        "precious"
    );
}

#[test]
fn a_run_dir_that_cannot_be_created_is_a_clear_error() {
    let tmp = TempDir::new("bad-dir");
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "").expect("write");
    let out = up(&[
        "--serial",
        "--task",
        "Hopper",
        "--run-dir",
        file.join("run").to_str().expect("utf8"),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("cannot create run dir"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn the_adaptive_lr_moves_by_each_iterations_kl_down_and_up_to_its_bounds() {
    for (target, moved) in [("1e-6", "falls"), ("100", "rises")] {
        let tmp = TempDir::new("adaptive-lr");
        let run = tmp.path().join("run");
        let out = up(&[
            "--serial",
            "--total-steps",
            "12288",
            "--run-dir",
            run.to_str().expect("utf8"),
            "--set",
            "rollout_len=1024",
            "--set",
            "batch_size=256",
            "--set",
            "lr_schedule=\"adaptive\"",
            "--set",
            &format!("target_kl={target}"),
        ]);
        assert!(out.status.success(), "{}", stderr(&out));
        let (header, rows) = read_metrics(&run.join(protocol::run_dir::METRICS));
        let lr: Vec<f64> = rows.iter().map(|r| field(&header, r, "lr")).collect();
        let kl: Vec<f64> = rows
            .iter()
            .map(|r| field(&header, r, "approx_kl"))
            .collect();
        assert_eq!(lr[0], 3e-4, "it starts at lr");
        let t: f64 = target.parse().expect("number");
        for i in 1..lr.len() {
            let want = adapted_lr(lr[i - 1], kl[i - 1], t);
            assert!(
                (lr[i] - want).abs() <= 1e-12 * want,
                "row {}: lr {} after lr {} and KL {}, want {want}",
                i + 1,
                lr[i],
                lr[i - 1],
                kl[i - 1]
            );
        }
        let last = *lr.last().expect("rows");
        match moved {
            "falls" => assert!(last < 3e-4 / 1.5f64.powi(10), "{lr:?}"),
            _ => assert_eq!(last, 1e-2, "it rises to its ceiling: {lr:?}"),
        }
    }
}
