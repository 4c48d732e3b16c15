//! Evaluation during training (`eval_every`), on the real binaries: it leaves training bit for bit
//! as it is, reports to metrics.csv, TensorBoard and summary.json, keeps the best policy (also
//! across a resume), and the evaluator process is supervised like an actor (killed: restarted;
//! frozen: evicted, then restarted). One test at a time (a run is what 2 cores hold).

use std::collections::BTreeSet;
use std::process::Command;
use std::sync::Mutex;
use std::time::Duration;

use integration_tests::{
    Run, TempDir, WALL_CLOCK_COLUMNS, WATCHDOG, bin, field, pkill, read_events, read_metrics,
};
use protocol::run_dir::RunDir;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn eval_sets(every: u64, episodes: u64) -> Vec<String> {
    vec![
        "--set".into(),
        format!("eval_every={every}"),
        "--set".into(),
        format!("eval_episodes={episodes}"),
    ]
}

fn args(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// The training columns of a run's metrics.csv: all but the wall-clock and eval_* columns.
fn training_columns(run: &Run) -> (Vec<String>, Vec<Vec<String>>) {
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !WALL_CLOCK_COLUMNS.contains(&header[i].as_str()))
        .filter(|&i| !header[i].starts_with("eval_"))
        .collect();
    let pick = |r: &Vec<String>| keep.iter().map(|&i| r[i].clone()).collect::<Vec<_>>();
    (pick(&header), rows.iter().map(pick).collect())
}

#[test]
fn evaluation_leaves_training_bit_for_bit_and_keeps_the_best_policy() {
    let _one = lock();
    let off = Run::new("eval-off");
    let sets = ["--seed", "5"];
    assert!(
        off.start(2, 12 * 1024, &sets).wait_for(WATCHDOG).success(),
        "{}",
        off.log()
    );
    let on = Run::new("eval-on");
    let mut with_eval = vec!["--seed".to_string(), "5".into()];
    with_eval.extend(eval_sets(3, 2));
    assert!(
        on.start(2, 12 * 1024, &args(&with_eval))
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        on.log()
    );
    let (off_header, _) = read_metrics(&off.dir.join(protocol::run_dir::METRICS));
    assert!(
        !off_header.iter().any(|c| c.starts_with("eval_")),
        "{off_header:?}"
    );
    assert_eq!(
        training_columns(&off),
        training_columns(&on),
        "evaluation changed training"
    );

    // metrics.csv: each evaluation in the row after it arrived, of a policy every 3 iterations.
    let (header, rows) = read_metrics(&on.dir.join(protocol::run_dir::METRICS));
    let evaluated: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| {
            (
                field(&header, r, "eval_global_step"),
                field(&header, r, "eval_return_mean"),
            )
        })
        .filter(|(step, _)| step.is_finite())
        .collect();
    assert!(!evaluated.is_empty(), "no evaluation in metrics.csv");
    for (step, ret) in &evaluated {
        assert!(
            (*step as u64).is_multiple_of(3 * 1024) && ret.is_finite(),
            "{step} {ret}"
        );
    }
    // summary.json: the last policy (iteration 12) was scored, the best is the highest score.
    let s = on.summary();
    assert_eq!(s["last_evaluation"]["iteration"], 12, "{s}");
    assert_eq!(s["last_evaluation"]["episodes"], 2, "{s}");
    let best = &s["best"];
    let best_return = best["return_mean"].as_f64().expect("best return");
    for (_, ret) in &evaluated {
        assert!(*ret <= best_return, "{ret} beats the best {best_return}");
    }
    // TensorBoard: eval/ scalars at the scored policies' steps.
    let eval_steps: BTreeSet<u64> = read_events(&on.dir.join("tb"))
        .iter()
        .filter(|e| e.scalars.iter().any(|(t, _)| t == "eval/return_mean"))
        .map(|e| e.step)
        .collect();
    assert!(eval_steps.contains(&(12 * 1024)), "{eval_steps:?}");
    for (step, _) in &evaluated {
        assert!(
            eval_steps.contains(&(*step as u64)),
            "{step} not in {eval_steps:?}"
        );
    }
    // best.safetensors and best.onnx: the policy of that iteration with its figures.
    let dir = RunDir::new(&on.dir);
    let (_, _, info) = policy::export::load_model(&dir.best()).expect("best.safetensors");
    assert_eq!(
        info.global_step,
        best["global_step"].as_u64().expect("step")
    );
    let e = info
        .evaluation
        .expect("best.safetensors records its evaluation");
    assert_eq!(e.return_mean, best_return);
    let onnx = policy::onnx::read_onnx(&dir.best_onnx()).expect("best.onnx");
    let meta = |k: &str| {
        (onnx.metadata_props.iter())
            .find(|p| p.key == k)
            .map(|p| p.value.clone())
    };
    assert_eq!(meta("global_step"), Some(info.global_step.to_string()));
    assert_eq!(meta("eval_return_mean"), Some(best_return.to_string()));
    assert!(
        !dir.eval_candidates().exists(),
        "eval/ is removed at the end"
    );
    assert!(dir.log("evaluator").is_file());
    assert!(dir.model_onnx().is_file() && RunDir::new(&off.dir).model_onnx().is_file());
}

#[test]
fn a_killed_or_frozen_evaluator_is_restarted_and_the_run_goes_on() {
    let _one = lock();
    let run = Run::new("eval-faults");
    let mut sets = vec!["--set".to_string(), "lease_s=1".into()];
    sets.extend(eval_sets(1, 5));
    let mut child = run.start(1, 80 * 1024, &args(&sets));
    run.wait_rows(3);
    let who = format!("actor --run {} --evaluate", run.id);
    assert!(pkill("-KILL", &who), "the evaluator is not running");
    run.wait_rows(12);
    assert!(
        pkill("-STOP", &who),
        "the restarted evaluator is not running"
    );
    // After a lease (1 s) it is evicted and killed, and a new one takes its seat.
    std::thread::sleep(Duration::from_millis(3000));
    pkill("-CONT", &who);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["evaluator_restarts"].as_u64().unwrap_or(0) >= 2, "{s}");
    assert!(s["evictions"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(s["actor_restarts"], 0, "{s}");
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["last_evaluation"]["iteration"], 80, "{s}");
    run.assert_steps_rise_to(80 * 1024);
}

#[test]
fn a_resumed_run_keeps_its_best_policy() {
    let _one = lock();
    let run = Run::new("eval-resume");
    let sets = eval_sets(2, 2);
    assert!(
        run.start(1, 6 * 1024, &args(&sets))
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        run.log()
    );
    // A best no later policy can beat: the resumed run must keep it, not start a best anew.
    let best = RunDir::new(&run.dir).best();
    let (snapshot, rms, mut info) = policy::export::load_model(&best).expect("best");
    let mut e = info.evaluation.expect("its evaluation");
    e.return_mean = 1e9;
    info.evaluation = Some(e);
    policy::export::save_model(&best, &snapshot, &rms, &info).expect("rewrite best");
    run.resume_to(12 * 1024);
    let s = run.summary();
    assert!(s["evaluations"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(s["best"]["return_mean"], 1e9, "{s}");
    assert_eq!(s["best"]["iteration"], info.policy_version, "{s}");
    let (_, _, kept) = policy::export::load_model(&best).expect("best");
    assert_eq!(kept, info);
}

#[test]
fn the_serial_runner_refuses_eval_every_before_making_anything() {
    let tmp = TempDir::new("eval-serial");
    let run = tmp.path().join("run");
    let out = Command::new(bin("orchestrator"))
        .args(["up", "--serial", "--set", "eval_every=5", "--run-dir"])
        .arg(&run)
        .output()
        .expect("run orchestrator");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("eval_every") && err.contains("--serial"),
        "{err}"
    );
    assert!(!run.exists());
}
