//! The distributed runtime: `orchestrator up` spawning the real learner and actor binaries, each
//! test with its own run id, a watchdog and a config that runs in seconds on 2 cores. The tests
//! take a lock so they run one at a time (two runs at once would starve a 2-core machine).

use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{
    Guarded, Run, TempDir, WALL_CLOCK_COLUMNS, WATCHDOG, bin, field, iceoryx_files,
    iceoryx_files_since, pgrep, pkill, read_metrics,
};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_learner_and_one_actor_exchange_chunks_and_weights() {
    let _one = lock();
    let run = Run::new("one-actor");
    let mut child = run.start(1, 3 * 1024, &[]);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert_eq!(rows.len(), 3);
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(field(&header, row, "iteration") as usize, i + 1);
        assert_eq!(field(&header, row, "global_step") as usize, (i + 1) * 1024);
        assert_eq!(
            field(&header, row, "chunks_received"),
            4.0,
            "1024 steps in 256-step chunks"
        );
        assert_eq!(field(&header, row, "policy_lag"), 0.0);
    }
    let s = run.summary();
    assert_eq!(s["chunks_per_actor"]["0"], 12);
    assert_eq!(s["completed"], true);
    integration_tests::assert_events_match_metrics(&run.dir);
}

#[test]
fn up_with_two_actors_trains_and_leaves_no_shared_memory() {
    let _one = lock();
    let before = iceoryx_files();
    let run = Run::new("two-actors");
    let mut child = run.start(2, 20 * 1024, &[]);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert_eq!(rows.len(), 20, "one row per iteration");
    let last = rows.last().expect("rows");
    assert_eq!(field(&header, last, "global_step"), 20.0 * 1024.0);
    assert_eq!(field(&header, last, "actors_alive"), 2.0);
    let s = run.summary();
    let (c0, c1) = (
        s["chunks_per_actor"]["0"].as_u64().unwrap_or(0),
        s["chunks_per_actor"]["1"].as_u64().unwrap_or(0),
    );
    assert!(c0 >= 20 && c1 >= 20, "both actors contributed: {c0}, {c1}");
    assert_eq!(
        s["iterations"], 20,
        "the policy version advanced every iteration"
    );
    assert!(run.dir.join(protocol::run_dir::CHECKPOINT).is_file());
    assert!(
        run.dir.join(protocol::run_dir::MODEL).is_file(),
        "the final model is written"
    );
    // The policy learned something: Hopper's random policy scores ~20.
    assert!(field(&header, last, "episode_return_mean") > 50.0);
    let leftover = iceoryx_files_since(&before);
    assert!(
        leftover.is_empty(),
        "iceoryx2 files left behind: {leftover:?}"
    );
}

#[test]
fn a_tiny_max_kl_divergence_stops_epochs_early_and_is_recorded() {
    let _one = lock();
    let run = Run::new("kl-stop");
    let mut child = run.start(2, 4 * 1024, &["--set", "max_kl_divergence=1e-7"]);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    for row in &rows {
        assert_eq!(
            field(&header, row, "epochs_run"),
            1.0,
            "every iteration stops after its first epoch"
        );
    }
    assert_eq!(run.summary()["kl_early_stops"], 4);
    assert!(
        run.log().contains("KL early stop"),
        "the orchestrator logs each early stop"
    );
}

#[test]
fn an_actor_attached_mid_run_contributes() {
    let _one = lock();
    let run = Run::new("attach");
    // Long enough (60 iterations) that both newcomers join well before the end on a busy machine.
    let mut child = run.start(1, 60 * 1024, &[]);
    run.wait_rows(2);
    let out = Command::new(bin("orchestrator"))
        .args(["attach", "--run", &run.id, "--actors", "1"])
        .args(["--token-file", run.token_file().to_str().expect("utf8")])
        .output()
        .expect("attach");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("attached actors [1]"));
    // And one started by hand in another shell.
    let mut by_hand = Guarded(
        Command::new(bin("actor"))
            .args(["--run", &run.id])
            .args(["--token-file", run.token_file().to_str().expect("utf8")])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("actor"),
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    by_hand.wait_for(Duration::from_secs(20));
    let s = run.summary();
    assert!(
        s["chunks_per_actor"]["1"].as_u64().unwrap_or(0) > 0,
        "the attached actor contributed: {s}"
    );
    assert!(
        s["chunks_per_actor"]["2"].as_u64().unwrap_or(0) > 0,
        "the hand-started actor contributed: {s}"
    );
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert!(
        rows.iter()
            .any(|r| field(&header, r, "actors_alive") >= 2.0)
    );
}

#[test]
fn attaching_to_a_run_that_does_not_exist_is_a_clear_error() {
    let out = Command::new(bin("orchestrator"))
        .args(["attach", "--run", "no-such-run-xyz", "--actors", "1"])
        .output()
        .expect("attach");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no run 'no-such-run-xyz' is live"), "{err}");
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_completes() {
    let _one = lock();
    let run = Run::new("kill-actor");
    let mut child = run.start(2, 30 * 1024, &[]);
    run.wait_rows(3);
    // While it runs: its shared memory and sockets are owner-only (iceoryx2 without its
    // `dev_permissions` feature), so another user can neither read nor inject trajectories.
    use std::os::unix::fs::PermissionsExt;
    let files = iceoryx_files();
    assert!(!files.is_empty());
    for f in &files {
        if let Ok(meta) = std::fs::metadata(f) {
            let mode = meta.permissions().mode() & 0o777;
            assert_eq!(mode & 0o066, 0, "{} is mode {mode:o}", f.display());
        }
    }
    assert!(
        pkill("-KILL", &format!("actor --run {} --index 0", run.id)),
        "actor 0 not found"
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["actor_restarts"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(s["completed"], true);
    assert!(
        run.log().contains("actor 0 exited"),
        "the restart is logged"
    );
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint() {
    let _one = lock();
    let run = Run::new("kill-learner");
    let mut child = run.start(2, 30 * 1024, &[]);
    run.wait_rows(3);
    assert!(
        pkill("-KILL", &format!("learner --run {}", run.id)),
        "learner not found"
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["learner_restarts"].as_u64().unwrap_or(0) >= 1, "{s}");
    run.assert_steps_rise_to(30 * 1024);
}

/// A checkpoint write that meets ENOSPC (its temp file planted as a link to /dev/full): the
/// learner fails loudly and exits with the code for what a restart cannot cure; the run stops
/// (exit 3) naming the cause instead of restarting it into the same disk; nothing is lost: the
/// temp file is removed, the last checkpoint is intact and `up --resume` completes the run.
#[test]
fn a_disk_full_while_checkpointing_loses_nothing_and_the_run_recovers() {
    let _one = lock();
    let run = Run::new("disk-full");
    let mut child = run.start(2, 30 * 1024, &[]);
    run.wait_rows(2);
    let tmp = run.dir.join("checkpoint.bin.tmp");
    let start = Instant::now();
    while std::os::unix::fs::symlink("/dev/full", &tmp).is_err() {
        assert!(start.elapsed() < WATCHDOG, "could not plant the full disk");
        std::thread::sleep(Duration::from_millis(1));
    }
    let status = child.wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(3), "{}", run.log());
    let s = run.summary();
    assert_eq!(s["learner_restarts"], 0, "{s}");
    let why = s["stopped"]["failed"].as_str().unwrap_or_default();
    assert!(
        why.contains("cannot write checkpoint") && why.contains("No space left"),
        "{s}"
    );
    assert!(!tmp.exists(), "the failed temp file is removed");
    run.resume_to(30 * 1024);
    run.assert_steps_rise_to(30 * 1024);
}

/// A run's metrics.csv rows without the wall-clock columns.
fn timeless(run: &Run) -> Vec<Vec<String>> {
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !WALL_CLOCK_COLUMNS.contains(&header[i].as_str()))
        .collect();
    rows.iter()
        .map(|r| keep.iter().map(|&i| r[i].clone()).collect::<Vec<_>>())
        .collect::<Vec<_>>()
}

#[test]
fn same_seed_and_actor_count_give_identical_metrics_alone_or_beside_another_run() {
    let _one = lock();
    let strip = timeless;
    let a = Run::new("det-a");
    assert!(
        a.start(2, 6 * 1024, &["--seed", "5"])
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        a.log()
    );
    let b = Run::new("det-b");
    assert!(
        b.start(2, 6 * 1024, &["--seed", "5"])
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        b.log()
    );
    assert_eq!(strip(&a), strip(&b));
    // Two runs side by side on one machine don't meet: the same run beside another (different
    // seed, same actor count) gives the same metrics as alone. Any crossed chunk or weights
    // would change them.
    let c = Run::new("det-c");
    let other = Run::new("det-other");
    let mut c_child = c.start(2, 6 * 1024, &["--seed", "5"]);
    let mut other_child = other.start(2, 6 * 1024, &["--seed", "6"]);
    assert!(c_child.wait_for(WATCHDOG).success(), "{}", c.log());
    assert!(other_child.wait_for(WATCHDOG).success(), "{}", other.log());
    assert_eq!(strip(&a), strip(&c), "a run beside another changed");
    assert_ne!(strip(&c), strip(&other));
    assert_eq!(other.summary()["completed"], true);
}

/// The learner_threads a run's config.toml recorded.
fn recorded_learner_threads(run: &Run) -> usize {
    let text = std::fs::read_to_string(run.dir.join(protocol::run_dir::CONFIG)).expect("config");
    protocol::config::PpoConfig::from_toml(&text)
        .expect("a valid config.toml")
        .learner_threads
}

#[test]
fn a_data_parallel_learner_is_reproducible_and_its_thread_count_is_recorded() {
    let _one = lock();
    let start = |name: &str, sets: &[&str]| {
        let run = Run::new(name);
        let mut extra = vec!["--seed", "5"];
        extra.extend(sets);
        assert!(
            run.start(2, 6 * 1024, &extra).wait_for(WATCHDOG).success(),
            "{}",
            run.log()
        );
        run
    };
    let three = ["--set", "learner_threads=3"];
    let (a, b) = (start("threads-3a", &three), start("threads-3b", &three));
    assert_eq!(timeless(&a), timeless(&b), "3 threads, twice");
    assert_eq!(recorded_learner_threads(&a), 3);
    // Another thread count sums the gradients in another order: other numbers.
    let split = start("threads-2", &["--set", "learner_threads=2"]);
    assert_ne!(timeless(&a)[1..], timeless(&split)[1..]);
    // 0 is resolved before the learner starts: synchronous rounds get the host's cores.
    let auto = start("threads-auto", &[]);
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    assert_eq!(recorded_learner_threads(&auto), cores);
}

#[test]
fn a_second_up_with_the_name_of_a_live_run_is_refused_and_sigterm_then_resume_completes() {
    let _one = lock();
    let run = Run::new("live-name");
    let mut child = run.start(1, 40 * 1024, &[]);
    run.wait_rows(1);
    let other = TempDir::new("live-name-2");
    let out = Command::new(bin("orchestrator"))
        .args([
            "up",
            "--task",
            "Hopper",
            "--name",
            &run.id,
            "--run-dir",
            other.path().join("r").to_str().expect("utf8"),
        ])
        .output()
        .expect("second up");
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("already live"));
    assert!(
        !other.path().join("r").exists(),
        "a refused up leaves no file behind"
    );
    pkill(
        "-TERM",
        &format!(
            "orchestrator up --task Hopper --actors 1 --total-steps 40960 --name {}",
            run.id
        ),
    );
    let status = child.wait_for(WATCHDOG);
    assert!(!status.success(), "a stopped run is not a completed one");
    assert!(
        run.dir.join(protocol::run_dir::CHECKPOINT).is_file(),
        "SIGTERM leaves a checkpoint to resume from"
    );
    assert_eq!(run.summary()["completed"], false);
    let (_, before) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));

    // `up --resume D` continues it to the end, appending to metrics.csv.
    let total = (before.len() as u64 + 3) * 1024;
    let mut resumed = Guarded(
        Command::new(bin("orchestrator"))
            .args([
                "up",
                "--resume",
                run.dir.to_str().expect("utf8"),
                "--total-steps",
                &total.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("resume"),
    );
    assert!(
        resumed.wait_for(WATCHDOG).success(),
        "resume failed; see {}/logs",
        run.dir.display()
    );
    let (_, after) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert!(after.len() > before.len(), "the resumed run appended rows");
    run.assert_steps_rise_to(total);
    assert_eq!(run.summary()["completed"], true);
    // The resume wrote a second event file; together they hold every row once.
    integration_tests::assert_events_match_metrics(&run.dir);
}

#[test]
fn sigterm_midway_then_the_same_command_again_learns_as_an_uninterrupted_run() {
    let _one = lock();
    let total = 40 * 1024;
    let extra = ["--seed", "4", "--set", "max_policy_lag=0"];
    let whole = Run::new("whole");
    let status = whole.start(2, total, &extra).wait_for(WATCHDOG);
    assert!(status.success(), "{}", whole.log());
    // As a scheduler stops a job (SIGTERM), then starts the same command again.
    let cut = Run::new("cut");
    let mut first = cut.start(2, total, &extra);
    cut.wait_rows(12);
    let ok = Command::new("kill")
        .args(["-TERM", &first.0.id().to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill -TERM");
    assert_eq!(first.wait_for(WATCHDOG).code(), Some(1), "{}", cut.log());
    let (_, stopped) = read_metrics(&cut.dir.join(protocol::run_dir::METRICS));
    assert!(
        stopped.len() < 40,
        "the run ended before the stop; make it longer"
    );
    let status = cut.start(2, total, &extra).wait_for(WATCHDOG);
    assert!(status.success(), "{}", cut.log());
    for i in 0..2 {
        let log = std::fs::read_to_string(cut.dir.join(format!("logs/actor-{i}.log")))
            .unwrap_or_default();
        assert!(
            log.contains("continuing the stopped actor's episodes"),
            "actor {i}: {log}"
        );
    }
    assert_eq!(
        timeless(&whole),
        timeless(&cut),
        "the stopped and resumed run learned otherwise than the uninterrupted one"
    );
}

#[test]
fn a_peer_of_another_protocol_version_is_refused_and_the_run_goes_on() {
    use protocol::wire::{Request, Response, Role, build_id};
    let _one = lock();
    let run = Run::new("old-peer");
    let mut child = run.start(1, 12 * 1024, &[]);
    run.wait_rows(1);
    use transport::Control;
    let ports =
        transport::ClientPorts::open(&run.id, transport::Side::Client).expect("open the run");
    let hello = Request::Hello {
        protocol_version: protocol::PROTOCOL_VERSION + 1,
        build_id: build_id(),
        token: run.token(),
        role: Role::Actor { index: None },
        instance: 42,
        pid: std::process::id(),
        host: None,
    };
    match ports
        .request(&hello, Duration::from_secs(20))
        .expect("an answer")
    {
        Response::Refused { reason } => assert!(reason.contains("protocol version"), "{reason}"),
        other => panic!("a peer of another protocol version was let in: {other:?}"),
    }
    drop(ports);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(
        run.summary()["completed"],
        true,
        "the run was not disturbed"
    );
}

#[test]
fn a_damaged_checkpoint_is_refused_on_resume_and_kept() {
    let _one = lock();
    let run = Run::new("bad-ckpt");
    assert!(
        run.start(1, 2 * 1024, &[]).wait_for(WATCHDOG).success(),
        "{}",
        run.log()
    );
    let ckpt = run.dir.join(protocol::run_dir::CHECKPOINT);
    let bytes = std::fs::read(&ckpt).expect("checkpoint");
    std::fs::write(&ckpt, &bytes[..bytes.len() / 2]).expect("truncate");
    let out = Command::new(bin("orchestrator"))
        .args([
            "up",
            "--resume",
            run.dir.to_str().expect("utf8"),
            "--total-steps",
            "8192",
        ])
        .output()
        .expect("resume");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not a valid checkpoint") && err.contains("truncated"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&ckpt).expect("still there").len(),
        bytes.len() / 2,
        "nothing overwritten"
    );
}

#[test]
fn children_die_with_a_sigkilled_orchestrator_and_clean_removes_what_is_left() {
    let _one = lock();
    let before = iceoryx_files();
    let run = Run::new("sigkill-all");
    let mut child = run.start(2, 200 * 1024, &[]);
    run.wait_rows(1);
    // The orchestrator dies at once, as a crash or the OOM killer would do it.
    let _ = child.0.kill();
    let _ = child.0.wait();
    let killed = Instant::now();
    let pattern = format!("--run {}", run.id);
    while pgrep(&pattern) {
        assert!(
            killed.elapsed() < Duration::from_secs(2),
            "children still alive 2 s after their orchestrator died"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The learner stopped in order: a checkpoint and the model to resume or use.
    let learner_log = std::fs::read_to_string(run.dir.join("logs/learner.log")).unwrap_or_default();
    assert!(
        run.dir.join(protocol::run_dir::CHECKPOINT).is_file(),
        "{learner_log}"
    );
    assert!(
        run.dir.join(protocol::run_dir::MODEL).is_file(),
        "{learner_log}\n{}\n{:?}",
        run.log(),
        std::fs::read_dir(&run.dir).map(|d| d.flatten().map(|e| e.file_name()).collect::<Vec<_>>())
    );
    let out = Command::new(bin("orchestrator"))
        .arg("clean")
        .output()
        .expect("clean");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("removed the stale resources of"));
    let left = iceoryx_files_since(&before);
    assert!(left.is_empty(), "left after clean: {left:?}");
}

#[test]
fn an_overlapped_run_trains_on_stale_chunks_with_the_statistics_they_were_collected_with() {
    let _one = lock();
    let run = Run::new("lag-1");
    let mut child = run.start(2, 20 * 1024, &["--set", "max_policy_lag=1"]);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let lagged = rows
        .iter()
        .filter(|r| field(&header, r, "policy_lag") == 1.0)
        .count();
    assert!(
        lagged > 0,
        "no iteration trained on chunks of the previous policy"
    );
    for r in &rows {
        assert!(field(&header, r, "policy_lag") <= 1.0);
        assert!(field(&header, r, "value_loss").is_finite());
    }
    let learner_log =
        std::fs::read_to_string(run.dir.join("logs/learner.log")).expect("learner.log");
    assert!(
        !learner_log.contains("no statistics of policy version"),
        "a stale chunk was normalized with other statistics: {learner_log}"
    );
    run.assert_steps_rise_to(20 * 1024);
}

#[test]
fn the_serial_runner_equals_a_one_actor_distributed_run() {
    let _one = lock();
    assert_serial_equals_one_actor("serial-vs-one", &[]);
}

const PIPELINED: [&str; 4] = ["--set", "max_policy_lag=1", "--set", "pipelined=true"];

#[test]
fn a_pipelined_run_collects_each_round_one_version_behind_deterministically() {
    let _one = lock();
    let runs: Vec<Run> = ["pipe-a", "pipe-b"].iter().map(|n| Run::new(n)).collect();
    for run in &runs {
        let mut extra = vec!["--seed", "5"];
        extra.extend(PIPELINED);
        assert!(
            run.start(2, 6 * 1024, &extra).wait_for(WATCHDOG).success(),
            "{}",
            run.log()
        );
    }
    assert_eq!(timeless(&runs[0]), timeless(&runs[1]));
    // Round 0 is collected with version 0 and so is round 1; round k after that with k − 1.
    let (header, rows) = read_metrics(&runs[0].dir.join(protocol::run_dir::METRICS));
    let lags: Vec<f64> = rows
        .iter()
        .map(|r| field(&header, r, "policy_lag"))
        .collect();
    assert_eq!(lags, [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
    // Where the actors' time went: physics and policy in every round, never more than two
    // actors' share of the run's wall time.
    let sum = |c: &str| rows.iter().map(|r| field(&header, r, c)).sum::<f64>();
    for r in &rows {
        assert!(field(&header, r, "actor_physics_s") > 0.0);
        assert!(field(&header, r, "actor_inference_s") > 0.0);
    }
    let wall = field(&header, rows.last().expect("rows"), "wall_s");
    let busy = sum("actor_physics_s") + sum("actor_inference_s") + sum("actor_publish_s");
    assert!(
        busy < 2.0 * wall,
        "{busy} actor-seconds in {wall} s with 2 actors"
    );
    // Not the synchronous run under another name.
    let sync = Run::new("pipe-sync");
    assert!(
        sync.start(2, 6 * 1024, &["--seed", "5"])
            .wait_for(WATCHDOG)
            .success()
    );
    assert_ne!(timeless(&sync)[1..], timeless(&runs[0])[1..]);
    assert_serial_equals_one_actor("pipe-serial", &PIPELINED);
}

/// `up --serial` and `up --actors 1` with the same seed and `extra` settings write the same
/// metrics.csv, bit for bit but for wall-clock columns and returns (f32 in the chunk payload).
fn assert_serial_equals_one_actor(name: &str, extra: &[&str]) {
    let run = Run::new(name);
    let mut args = vec!["--seed", "5"];
    args.extend(extra);
    assert!(
        run.start(1, 6 * 1024, &args).wait_for(WATCHDOG).success(),
        "{}",
        run.log()
    );
    let serial_dir = run.dir.with_extension("serial");
    let out = Command::new(bin("orchestrator"))
        .args(["up", "--serial", "--task", "Hopper", "--seed", "5"])
        .args(["--total-steps", "6144", "--run-dir"])
        .arg(&serial_dir)
        .args(["--set", "rollout_len=1024", "--set", "chunk_len=256"])
        .args(["--set", "batch_size=256"])
        .args(extra)
        .output()
        .expect("serial");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (sh, srows) = read_metrics(&serial_dir.join(protocol::run_dir::METRICS));
    let (dh, drows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert_eq!(srows.len(), drows.len());
    for (s, d) in srows.iter().zip(&drows) {
        for column in sh
            .iter()
            .filter(|c| !WALL_CLOCK_COLUMNS.contains(&c.as_str()))
        {
            let (a, b) = (field(&sh, s, column), field(&dh, d, column));
            if column.contains("return") {
                // Episode returns cross processes as f32 in the chunk payload.
                let close = (a - b).abs() <= 1e-6 * a.abs().max(1.0);
                assert!(close || (a.is_nan() && b.is_nan()), "{column}: {a} vs {b}");
            } else {
                assert_eq!(a.to_bits(), b.to_bits(), "{name}: {column}: {a} vs {b}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&serial_dir);
}

#[test]
fn networks_of_any_shape_train_export_evaluate_and_resume() {
    let _one = lock();
    let run = Run::new("shapes");
    let shape = [
        "--set",
        "policy_hidden=[32, 32, 32]",
        "--set",
        "value_hidden=[16]",
    ];
    assert!(
        run.start(2, 3 * 1024, &shape).wait_for(WATCHDOG).success(),
        "{}",
        run.log()
    );
    let model = std::fs::read(run.dir.join(protocol::run_dir::MODEL)).expect("model");
    let text = String::from_utf8_lossy(&model);
    assert!(
        text.contains("\"policy_hidden\":\"32,32,32\"") && text.contains("\"value_hidden\":\"16\""),
        "the model file carries the shapes"
    );
    let out = Command::new(bin("orchestrator"))
        .args(["eval", "--run"])
        .arg(&run.dir)
        .args(["--episodes", "2"])
        .output()
        .expect("eval");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("return_mean"));
    run.resume_to(5 * 1024);
    run.assert_steps_rise_to(5 * 1024);
}

/// `up --video-every 2`: the learner keeps iterations 2 and 4's policies, each rendered to an MP4
/// that decodes (the last iteration's always), no render is left running, and learning is the
/// same as without videos.
#[test]
fn videos_every_n_iterations_leave_learning_unchanged() {
    if integration_tests::rendering_missing("videos_every_n_iterations_leave_learning_unchanged") {
        return;
    }
    let _one = lock();
    let plain = Run::new("video-off");
    assert!(
        plain
            .start(2, 4 * 1024, &["--seed", "9"])
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        plain.log()
    );
    let video = Run::new("video-on");
    assert!(
        video
            .start(2, 4 * 1024, &["--seed", "9", "--video-every", "2"])
            .wait_for(WATCHDOG)
            .success(),
        "{}",
        video.log()
    );
    assert_eq!(timeless(&plain), timeless(&video));
    let videos = video.dir.join("videos");
    for iteration in [2, 4] {
        let model = videos.join(format!("iter-{iteration:06}.safetensors"));
        assert!(model.is_file(), "{} missing", model.display());
    }
    assert!(!videos.join("iter-000001.safetensors").exists());
    let mp4 = videos.join("iter-000004.mp4");
    let probe = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-show_entries",
            "stream=nb_read_frames",
        ])
        .args(["-of", "csv=p=0"])
        .arg(&mp4)
        .output()
        .expect("ffprobe");
    let frames: usize = String::from_utf8_lossy(&probe.stdout)
        .trim()
        .parse()
        .unwrap_or(0);
    assert!(frames >= 2, "{} has {frames} frames", mp4.display());
    assert!(!pgrep("orchestrator render"), "a render is still running");
}

#[test]
fn kept_policies_give_an_eval_curve_whose_last_point_is_the_final_model() {
    let _one = lock();
    let run = Run::new("eval-curve");
    let mut child = run.start(2, 6 * 1024, &["--set", "policy_every=2"]);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let eval = |extra: &[&str]| {
        Command::new(bin("orchestrator"))
            .args(["eval", "--run"])
            .arg(&run.dir)
            .args(["--episodes", "2"])
            .args(extra)
            .output()
            .expect("run eval")
    };
    let out = eval(&["--curve"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (header, rows) = read_metrics(&run.dir.join("eval_curve.csv"));
    let iterations: Vec<f64> = rows
        .iter()
        .map(|r| field(&header, r, "iteration"))
        .collect();
    let steps: Vec<f64> = rows
        .iter()
        .map(|r| field(&header, r, "global_step"))
        .collect();
    assert_eq!(iterations, [2.0, 4.0, 6.0], "policies every 2 iterations");
    assert_eq!(steps, [2048.0, 4096.0, 6144.0]);
    // The last kept policy is the final model: the same episodes give the same return.
    let last = field(&header, rows.last().expect("rows"), "return_mean");
    let out = eval(&[]);
    let text = String::from_utf8(out.stdout).expect("utf8");
    let final_eval: serde_json::Value =
        serde_json::from_str(text.lines().last().expect("json line")).expect("json");
    assert_eq!(final_eval["return_mean"].as_f64(), Some(last));
    // `results` on a suite holding the run adds the eval curve's table.
    let suite = run.dir.with_file_name("suite");
    std::fs::create_dir_all(&suite).expect("suite dir");
    std::os::unix::fs::symlink(&run.dir, suite.join("Hopper-s1")).expect("symlink");
    let out = Command::new(bin("orchestrator"))
        .arg("results")
        .arg(&suite)
        .output()
        .expect("run results");
    let table = String::from_utf8(out.stdout).expect("utf8");
    assert!(out.status.success(), "{table}");
    assert!(
        table.contains("best of the mean eval curve") && table.contains("| Hopper | 1/1 |"),
        "{table}"
    );
    // Without kept policies there is no curve, and the message says how to keep them.
    std::fs::remove_dir_all(run.dir.join("policies")).expect("remove policies");
    let out = eval(&["--curve"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("policy_every"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_wall_budget_ends_the_run_whole_records_its_thresholds_and_a_larger_one_resumes_it() {
    let _one = lock();
    let run = Run::new("wall-budget");
    let mut child = run.start(
        2,
        100_000_000,
        &[
            "--max-wall-s",
            "4",
            "--set",
            "score_thresholds=[-1e9, 1e9]",
            "--set",
            "lr_schedule=\"adaptive\"",
        ],
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert_eq!(s["stopped"], "wall_budget", "{s}");
    assert_eq!(s["completed"], false);
    for file in [protocol::run_dir::CHECKPOINT, protocol::run_dir::MODEL] {
        assert!(run.dir.join(file).is_file(), "{file} is written");
    }
    let metrics = run.dir.join(protocol::run_dir::METRICS);
    let (header, rows) = read_metrics(&metrics);
    let wall = |r: &Vec<String>| field(&header, r, "wall_s");
    assert!(
        wall(rows.last().expect("rows")) > 4.0,
        "it ran to its budget"
    );
    assert_eq!(s["iterations"].as_u64(), Some(rows.len() as u64));
    // The first crossing of -1e9, found here from the rows: the first with 100 episodes ended.
    let first = rows
        .iter()
        .find(|r| field(&header, r, "episodes") >= 100.0)
        .expect("100 episodes ended");
    let crossed = &s["thresholds"][0];
    assert_eq!(crossed["value"], -1e9);
    assert_eq!(crossed["training"]["wall_s"].as_f64(), Some(wall(first)));
    assert_eq!(
        crossed["training"]["step"].as_f64(),
        Some(field(&header, first, "global_step"))
    );
    assert!(s["thresholds"][1]["training"].is_null(), "{s}");
    assert!(
        s["thresholds"][0].get("evaluation").is_none(),
        "no evaluations, no field"
    );

    // The same budget again: nothing to do, nothing touched.
    let again = |budget: &str| {
        Command::new(bin("orchestrator"))
            .args(["up", "--resume"])
            .arg(&run.dir)
            .args(["--max-wall-s", budget])
            .output()
            .expect("resume")
    };
    let out = again("4");
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && said.contains("its wall budget"),
        "{said}"
    );
    assert_eq!(read_metrics(&metrics).1.len(), rows.len());

    // A larger one continues the curve, the adaptive lr from where it was.
    let out = again("8");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (header, more) = read_metrics(&metrics);
    assert!(more.len() > rows.len(), "the resumed run went on");
    assert_eq!(more[..rows.len()], rows[..]);
    let steps: Vec<f64> = more
        .iter()
        .map(|r| field(&header, r, "global_step"))
        .collect();
    assert!(steps.windows(2).all(|w| w[1] > w[0]), "{steps:?}");
    assert!(field(&header, more.last().expect("rows"), "wall_s") > 8.0);
    let at = rows.len();
    let (lr, kl) = (
        field(&header, &more[at - 1], "lr"),
        field(&header, &more[at - 1], "approx_kl"),
    );
    let next = field(&header, &more[at], "lr");
    let want = integration_tests::adapted_lr(lr, kl, 0.008);
    assert!((next - want).abs() <= 1e-12 * want, "{lr} {kl} {next}");
    assert_eq!(run.summary()["stopped"], "wall_budget");
}
