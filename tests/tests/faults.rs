//! What a peer, a user or the filesystem can do to a live run, each on the real binaries: the run
//! goes on, or stops with a checkpoint, the model, a one-line reason and a documented exit code.
//! One test at a time (a run is what 2 cores hold).

use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{
    Guarded, Run, TempDir, WATCHDOG, bin, field, iceoryx_files, iceoryx_files_since, pgrep, pids,
    pkill, read_metrics,
};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// One test at a time; when it ends, the check that it left nothing: no iceoryx2 file in
/// /tmp/iceoryx2 or /dev/shm that was not there before it, no process of its runs.
struct Clean {
    _one: std::sync::MutexGuard<'static, ()>,
    before: std::collections::BTreeSet<std::path::PathBuf>,
    /// A test that SIGKILLs a process again and again as it starts cannot check the files: a
    /// process killed while iceoryx2 creates its node or ports leaves files (node files, a
    /// connection segment) that iceoryx2 0.10 cannot remove (docs/FAILURES.md). Its processes
    /// must still be gone.
    files_may_remain: bool,
}

fn lock() -> Clean {
    let one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    Clean {
        _one: one,
        before: iceoryx_files(),
        files_may_remain: false,
    }
}

impl Drop for Clean {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return;
        }
        // Children stop within a second of their run.
        let start = Instant::now();
        if !self.files_may_remain {
            loop {
                let left = iceoryx_files_since(&self.before);
                if left.is_empty() {
                    break;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(5),
                    "iceoryx2 files left behind: {left:?}"
                );
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        let ours = format!("--run t-[^ ]*-{}-", std::process::id());
        assert!(
            !pgrep(&ours),
            "a test run's process is left: {:?}",
            pids(&ours)
        );
    }
}

fn rows(run: &Run) -> usize {
    read_metrics(&run.dir.join(protocol::run_dir::METRICS))
        .1
        .len()
}

fn signal(sig: &str, pid: u32) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill {sig} {pid}");
}

/// A peer started by hand in another shell, with the run's token.
fn by_hand(run: &Run, bin_name: &str, args: &[&str]) -> std::process::Output {
    Command::new(bin(bin_name))
        .args(["--run", &run.id, "--token-file"])
        .arg(run.dir.join("token"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("spawn")
}

#[test]
fn a_frozen_actor_is_evicted_and_the_others_carry_the_run() {
    let _one = lock();
    let run = Run::new("sigstop-actor");
    let mut child = run.start(2, 80 * 1024, &["--set", "lease_s=1"]);
    run.wait_rows(2);
    assert!(
        pkill("-STOP", &format!("actor --run {} --index 1", run.id)),
        "actor 1 not found"
    );
    // After one lease (1 s) actor 1 is evicted; from then on the run must move without it.
    std::thread::sleep(Duration::from_millis(2000));
    let (a, t) = (rows(&run), Instant::now());
    std::thread::sleep(Duration::from_millis(2500));
    let b = rows(&run);
    pkill("-CONT", &format!("actor --run {} --index 1", run.id));
    assert!(
        b > a,
        "no iteration in {:?} while actor 1 was stopped ({a} rows)",
        t.elapsed()
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["evictions"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert!(s["actor_restarts"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(s["completed"], true);
    assert!(
        run.log().contains("showed no sign of life"),
        "{}",
        run.log()
    );
    run.assert_steps_rise_to(80 * 1024);
}

#[test]
fn a_second_actor_for_a_held_index_and_a_wrong_token_are_refused() {
    let _one = lock();
    let run = Run::new("dup-actor");
    let mut child = run.start(2, 40 * 1024, &[]);
    run.wait_rows(1);
    // Index 0 is the orchestrator's own actor.
    let out = by_hand(&run, "actor", &["--index", "0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second actor 0 was let in");
    assert!(
        err.contains("index 0 is supervised by the orchestrator"),
        "{err}"
    );
    // A hand-started actor holds index 7; a second one for it is refused, naming the holder.
    let mut first = Guarded(
        Command::new(bin("actor"))
            .args(["--run", &run.id, "--index", "7", "--token-file"])
            .arg(run.dir.join("token"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("actor 7"),
    );
    let start = Instant::now();
    let second = loop {
        std::thread::sleep(Duration::from_millis(300));
        let out = by_hand(&run, "actor", &["--index", "7"]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        if err.contains("actor 7 is held by instance") || start.elapsed() > Duration::from_secs(20)
        {
            break (out.status, err);
        }
    };
    assert!(
        !second.0.success() && second.1.contains("pid"),
        "{}",
        second.1
    );
    // Another run's token.
    let other = TempDir::new("dup-actor-token");
    std::fs::write(
        other.path().join("token"),
        "0123456789abcdef0123456789abcdef",
    )
    .expect("token");
    let out = Command::new(bin("actor"))
        .args(["--run", &run.id, "--token-file"])
        .arg(other.path().join("token"))
        .output()
        .expect("actor");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("wrong run token"),
        "{err}"
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    first.wait_for(Duration::from_secs(20));
    let s = run.summary();
    assert!(s["hellos_refused"].as_u64().unwrap_or(0) >= 3, "{s}");
    let chunks = |i: &str| s["chunks_per_actor"][i].as_u64().unwrap_or(0);
    assert!(
        chunks("0").abs_diff(chunks("1")) <= 4,
        "actor 0 and 1 contributed alike: {s}"
    );
    assert_eq!(s["completed"], true);
}

#[test]
fn a_learner_started_by_hand_is_refused_and_the_run_is_undisturbed() {
    let _one = lock();
    let run = Run::new("dup-learner");
    let mut child = run.start(1, 20 * 1024, &[]);
    run.wait_rows(1);
    let out = by_hand(&run, "learner", &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a second learner was let in");
    assert!(err.contains("started by hand"), "{err}");
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert_eq!(s["iterations_redone"], 0, "{s}");
    assert_eq!(s["learner_restarts"], 0, "{s}");
    assert!(s["hellos_refused"].as_u64().unwrap_or(0) >= 1, "{s}");
    run.assert_steps_rise_to(20 * 1024);
}

#[test]
fn a_run_whose_every_actor_is_given_up_stops_with_exit_3_and_keeps_checkpoint_and_model() {
    let mut _one = lock();
    // Actor 0 is killed every 100 ms, also while it creates its node and ports.
    _one.files_may_remain = true;
    let run = Run::new("give-up");
    let mut child = run.start(1, 400 * 1024, &[]);
    run.wait_rows(1);
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.0.try_wait().expect("try_wait") {
            break status;
        }
        assert!(
            start.elapsed() < WATCHDOG,
            "the run never stopped:\n{}",
            run.log()
        );
        pkill("-KILL", &format!("actor --run {} --index 0", run.id));
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(status.code(), Some(3), "{}", run.log());
    assert!(
        run.log().contains("every actor was given up"),
        "{}",
        run.log()
    );
    assert!(run.dir.join(protocol::run_dir::CHECKPOINT).is_file());
    assert!(run.dir.join(protocol::run_dir::MODEL).is_file());
    let s = run.summary();
    assert_eq!(s["actors_given_up"], serde_json::json!([0]));
    assert_eq!(s["completed"], false);
    assert!(s["stopped"]["failed"].is_string(), "{s}");
}

/// A /dev/shm too small for the run, in a mount namespace of its own: 6 MB for four Humanoid
/// actors (11 MB of chunk samples each at the tests' rollout_len) is refused before anything
/// runs (exit 2), saying what the run needs; 64 MB for one, filled up once the run goes, makes
/// the actor die of SIGBUS when it starts again, and the run stops (exit 3) saying so, with the
/// free space and what to do.
#[test]
fn a_dev_shm_too_small_for_the_run_is_refused_or_named_when_it_runs_out() {
    let _one = lock();
    let run = Run::with_task("small-shm", "Humanoid");
    let small_shm = |script: &str| ["unshare", "--mount", "sh", "-c", script].map(String::from);
    let six = small_shm("mount -t tmpfs -o size=6m tmpfs /dev/shm && exec \"$0\" \"$@\"");
    let status = run.start_in(&six, 4, 100 * 1024, &[]).wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(2), "{}", run.log());
    assert!(
        run.log()
            .contains("the run needs 44.0 MB of shared memory (4 actor(s) × 11.01 MB")
            && run.log().contains("--shm-size"),
        "{}",
        run.log()
    );
    assert!(!run.dir.exists(), "a refused up wrote its run dir");

    // Pages once touched stay backed: the actor killed after the fill must map its memory anew.
    let metrics = run.dir.join(protocol::run_dir::METRICS);
    let fill = small_shm(&format!(
        "mount -t tmpfs -o size=64m tmpfs /dev/shm || exit 9; \"$0\" \"$@\" & up=$!; \
         while [ ! -s '{}' ] && kill -0 $up; do sleep 0.2; done; \
         dd if=/dev/zero of=/dev/shm/fill bs=1M 2>/dev/null; \
         pkill -KILL -f '[a]ctor --run {} --index 0'; wait $up",
        metrics.display(),
        run.id
    ));
    let status = run.start_in(&fill, 1, 4000 * 1024, &[]).wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(3), "{}", run.log());
    // Which process touches a page the fill left unbacked first is a race: the restarted actor
    // mapping its memory, or the learner publishing weights into a slot it had not used yet
    // (then actors restarted meanwhile find no run). Either way the stop names SIGBUS, the free
    // space and what to do.
    let why = run.summary()["stopped"]["failed"].to_string();
    assert!(
        (why.contains("every actor was given up") || why.contains("the learner died of SIGBUS"))
            && why.contains("died of SIGBUS: out of shared memory? /dev/shm has")
            && why.contains("--shm-size"),
        "{why}"
    );
}

#[test]
fn sigterm_inside_a_long_update_leaves_checkpoint_and_model_and_resume_completes() {
    let _one = lock();
    let run = Run::new("term-update");
    let slow = [
        "--set",
        "n_updates_per_iteration=100",
        "--set",
        "checkpoint_every=1000",
    ];
    let mut child = run.start(2, 100 * 1024, &slow);
    run.wait_rows(1);
    // Iterations are mostly update now; no checkpoint exists before the stop writes one.
    std::thread::sleep(Duration::from_millis(150));
    assert!(!run.dir.join(protocol::run_dir::CHECKPOINT).exists());
    let t = Instant::now();
    signal("-TERM", child.0.id());
    let status = child.wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(1), "{}", run.log());
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "stopping took {:?}",
        t.elapsed()
    );
    assert!(
        run.dir.join(protocol::run_dir::CHECKPOINT).is_file(),
        "{}",
        run.log()
    );
    assert!(
        run.dir.join(protocol::run_dir::MODEL).is_file(),
        "{}",
        run.log()
    );
    assert_eq!(run.summary()["stopped"], "signal");
    let done = rows(&run) as u64;
    let total = (done + 2) * 1024;
    let mut resumed = Guarded(
        Command::new(bin("orchestrator"))
            .args(["up", "--resume"])
            .arg(&run.dir)
            .args(["--total-steps", &total.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("resume"),
    );
    assert!(resumed.wait_for(WATCHDOG).success(), "resume failed");
    run.assert_steps_rise_to(total);
}

#[test]
fn resuming_a_finished_run_with_more_steps_replans_the_lr_schedule() {
    let _one = lock();
    let run = Run::new("extend");
    assert!(
        run.start(1, 2 * 1024, &[]).wait_for(WATCHDOG).success(),
        "{}",
        run.log()
    );
    run.resume_to(4096);
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    assert_eq!(rows.len(), 4);
    // Iteration i of N = 4 anneals lr 3e-4 → 0 as 3e-4 · (1 − i/4): iterations 2 and 3 train.
    for (row, want) in rows[2..].iter().zip([1.5e-4, 0.75e-4]) {
        let lr = field(&header, row, "lr");
        assert!((lr - want).abs() < 1e-12, "lr {lr}, want {want}");
    }
    assert!(run.dir.join(protocol::run_dir::CONFIG).is_file());
    let config = std::fs::read_to_string(run.dir.join(protocol::run_dir::CONFIG)).expect("config");
    assert!(config.contains("total_timesteps = 4096"), "{config}");
}

#[test]
fn an_attach_the_orchestrator_cannot_serve_is_refused_and_the_run_goes_on() {
    let _one = lock();
    let run = Run::new("attach-nolog");
    let mut child = run.start(1, 40 * 1024, &[]);
    run.wait_rows(1);
    // A directory where actor 1's log file belongs: it cannot be opened.
    std::fs::create_dir_all(run.dir.join("logs/actor-1.log")).expect("plant");
    let t = Instant::now();
    let out = Command::new(bin("orchestrator"))
        .args(["attach", "--run", &run.id, "--actors", "1", "--token-file"])
        .arg(run.dir.join("token"))
        .output()
        .expect("attach");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("cannot start actor 1"), "{err}");
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "attach took {:?}",
        t.elapsed()
    );
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["errors"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(s["completed"], true);
}

#[test]
fn three_actors_train_on_exactly_rollout_len_samples_per_iteration() {
    let _one = lock();
    let run = Run::new("three-actors");
    // 1024 over 3 actors: shares of 342 make 1026 steps, cut to 1024.
    assert!(
        run.start(3, 6 * 1024, &[]).wait_for(WATCHDOG).success(),
        "{}",
        run.log()
    );
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(field(&header, row, "global_step") as usize, (i + 1) * 1024);
        assert_eq!(field(&header, row, "chunks_invalid"), 0.0);
    }
}

#[test]
fn a_frozen_learner_is_evicted_and_restarted_from_its_checkpoint() {
    let _one = lock();
    let run = Run::new("sigstop-learner");
    let mut child = run.start(2, 40 * 1024, &["--set", "lease_s=1"]);
    run.wait_rows(2);
    assert!(
        pkill("-STOP", &format!("learner --run {}", run.id)),
        "learner not found"
    );
    std::thread::sleep(Duration::from_millis(3000));
    // Killed by the orchestrator by now; if not, the run would stay frozen.
    pkill("-CONT", &format!("learner --run {}", run.id));
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["evictions"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert!(s["learner_restarts"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert!(run.log().contains("the learner (instance"), "{}", run.log());
    run.assert_steps_rise_to(40 * 1024);
}

#[test]
fn a_stop_shorter_than_the_lease_changes_nothing() {
    let _one = lock();
    let run = Run::new("short-stop");
    let mut child = run.start(2, 30 * 1024, &["--set", "lease_s=3"]);
    run.wait_rows(2);
    for who in [
        format!("actor --run {} --index 0", run.id),
        format!("learner --run {}", run.id),
    ] {
        assert!(pkill("-STOP", &who), "{who} not found");
        std::thread::sleep(Duration::from_millis(1000));
        // SIGCONT interrupts whatever the process was waiting in: that is no request to stop.
        assert!(pkill("-CONT", &who), "{who} not found");
        std::thread::sleep(Duration::from_millis(300));
    }
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    for key in ["evictions", "actor_restarts", "learner_restarts"] {
        assert_eq!(s[key], 0, "{key}: {s}");
    }
    run.assert_steps_rise_to(30 * 1024);
}

#[test]
fn a_buggy_peers_chunks_are_refused_and_counted_and_the_run_stays_finite() {
    use policy::rollout::Rollout;
    use protocol::wire::{ChunkHeader, Request, Response, Role};
    use transport::{ActorLink, ActorPorts, ClientPorts, Control, Side};
    let _one = lock();
    let run = Run::new("buggy-peer");
    // A short lease: the fake member stops heartbeating and is evicted, so the run goes on.
    let mut child = run.start(1, 20 * 1024, &["--set", "lease_s=1"]);
    run.wait_rows(1);
    let control = ClientPorts::open(&run.id, Side::Actor).expect("open the run");
    let instance = 0x0bad_c0de;
    let token = std::fs::read_to_string(run.dir.join(protocol::run_dir::TOKEN)).expect("token");
    let hello = Request::hello(token, Role::Actor { index: None }, instance, None);
    let index = match control
        .request(&hello, Duration::from_secs(20))
        .expect("hello")
    {
        Response::Welcome {
            actor_index: Some(i),
            ..
        } => i,
        other => panic!("not welcomed: {other:?}"),
    };
    let ports = ActorPorts::join(control).expect("join");
    // Weights published after this peer joined: the learner's subscriber is connected to it.
    let start = Instant::now();
    let mut first_round = None;
    let weights = loop {
        let layout = policy::layout::PolicyLayout::new(11, 3, policy::Activation::Tanh);
        if let Some(w) = ports.latest_weights(&layout).expect("weights") {
            match first_round {
                None => first_round = Some(w.header.round),
                Some(r) if w.header.round > r => break w,
                Some(_) => {}
            }
        }
        assert!(start.elapsed() < WATCHDOG, "no new weights");
        ports.wait(Duration::from_millis(20)).expect("wait");
    };
    let chunk = |steps: usize| {
        let mut r = Rollout::new(index, weights.header.policy_version, 11, 3);
        r.obs = vec![0.1; steps * 11];
        r.actions = vec![0.0; steps * 3];
        r.log_probs = vec![-1.0; steps];
        r.rewards = vec![1.0; steps];
        r.terminated = vec![false; steps];
        r.truncated = vec![false; steps];
        r.next_obs = vec![0.1; 11];
        r
    };
    let header = |seq: u64, round: u64| ChunkHeader {
        actor: index,
        layout_hash: weights.snapshot.layout.layout_hash(),
        actor_instance: instance,
        learner_instance: weights.header.learner_instance,
        policy_version: weights.header.policy_version,
        seq,
        round,
        ..ChunkHeader::default()
    };
    let round = weights.header.round;
    let mut nan = chunk(8);
    nan.obs[5] = f32::NAN;
    let mut inf = chunk(8);
    inf.rewards[2] = f32::INFINITY;
    for (seq, (r, round)) in [
        (nan, round),
        (inf, round),
        (chunk(300), round),   // more steps than chunk_len = 256
        (chunk(8), round + 5), // a round not yet released
    ]
    .into_iter()
    .enumerate()
    {
        ports
            .publish_chunk(&r, header(seq as u64, round))
            .expect("publish");
    }
    // Samples of a dropped publisher are lost: stay until the learner has read them.
    std::thread::sleep(Duration::from_millis(1500));
    drop(ports);
    assert!(child.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert!(s["chunks_invalid"].as_u64().unwrap_or(0) >= 4, "{s}");
    assert_eq!(s["completed"], true);
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let last = rows.last().expect("rows");
    for column in [
        "episode_return_mean",
        "value_loss",
        "policy_loss",
        "approx_kl",
    ] {
        assert!(
            field(&header, last, column).is_finite(),
            "{column} is not finite"
        );
    }
    run.assert_steps_rise_to(20 * 1024);
}

/// A process's group, from /proc/PID/stat (the field after state; the name may hold spaces).
fn process_group(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after_name = &stat[stat.rfind(')')? + 1..];
    after_name.split_whitespace().nth(2)?.parse().ok()
}

#[test]
fn ctrl_c_at_a_terminal_stops_the_run_in_order_and_restarts_nothing() {
    let _one = lock();
    let run = Run::new("ctrl-c");
    // As a shell runs a job: the orchestrator leads the terminal's foreground process group.
    let mut child = run.start_as_a_job(2, 200 * 1024, &[]);
    run.wait_rows(2);
    let leader = child.0.id();
    let children = pids(&format!("--run {}", run.id));
    assert!(children.len() >= 3, "learner and two actors: {children:?}");
    for pid in &children {
        if let Some(group) = process_group(*pid) {
            assert_ne!(group, leader, "child {pid} is in the terminal's group");
        }
    }
    // Ctrl-C: SIGINT to the whole foreground group.
    let sent = Command::new("kill")
        .args(["-INT", "--", &format!("-{leader}")])
        .status()
        .is_ok_and(|s| s.success());
    assert!(sent, "kill -INT -{leader}");
    let status = child.wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(1), "stopped by a signal: exit 1");
    let s = run.summary();
    assert_eq!(s["completed"], false);
    assert_eq!(s["stopped"], "signal", "{s}");
    assert_eq!(
        (&s["actor_restarts"], &s["learner_restarts"]),
        (&serde_json::json!(0), &serde_json::json!(0)),
        "nothing restarted during the stop: {s}"
    );
    assert!(run.dir.join(protocol::run_dir::CHECKPOINT).is_file());
    assert!(run.dir.join(protocol::run_dir::MODEL).is_file());
    assert!(
        pids(&format!("--run {}", run.id)).is_empty(),
        "children left running"
    );
}

/// A wrapper ([`Run::start_in`]) that runs `run` on a disk of its own: a tmpfs of `size` mounted
/// on its run dir in a mount namespace, `meanwhile` (shell, in the background) beside it, and
/// the run dir copied to `copy` when it ends (the tmpfs goes with the namespace).
fn on_a_small_disk(run: &Run, size: &str, meanwhile: &str, copy: &std::path::Path) -> [String; 5] {
    let dir = run.dir.display().to_string();
    let script = format!(
        "mkdir -p '{dir}' && mount -t tmpfs -o size={size} tmpfs '{dir}' || exit 9; {meanwhile} \
         \"$0\" \"$@\"; rc=$?; cp -a '{dir}' '{}'; exit $rc",
        copy.display()
    );
    ["unshare", "--mount", "sh", "-c", &script].map(String::from)
}

/// A run dir on a disk that fills up (a 256 KB tmpfs mounted on it in a mount namespace of its
/// own): the learner's next checkpoint meets ENOSPC, it exits with the code for what a restart
/// cannot cure, and the run stops (exit 3) at once — no restart into the same full disk — with the
/// learner's own line (what could not be written, and why) on the user's screen and in
/// summary.json. What was written before is whole: copied out of the tmpfs, the checkpoint loads
/// and `up --resume` continues it.
#[test]
fn a_full_run_dir_stops_the_run_with_the_cause_instead_of_restarting_into_it() {
    let _one = lock();
    let run = Run::new("disk-full");
    let saved = TempDir::new("disk-full-copy");
    let copy = saved.path().join("run");
    let wrapper = on_a_small_disk(&run, "256k", "", &copy);
    let status = run
        .start_in(&wrapper, 1, 400 * 1024, &["--set", "checkpoint_every=1"])
        .wait_for(WATCHDOG);
    let log = run.log();
    assert_eq!(status.code(), Some(3), "{log}");
    assert!(
        log.contains("the learner cannot go on, and a restart would not help")
            && log.contains("cannot write checkpoint")
            && log.contains("No space left on device"),
        "{log}"
    );
    assert!(
        !log.contains("restarting from the last checkpoint"),
        "the learner was restarted into the full disk:\n{log}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(copy.join(protocol::run_dir::SUMMARY)).expect("summary.json"),
    )
    .expect("summary json");
    let why = summary["stopped"]["failed"].as_str().unwrap_or_default();
    assert!(why.contains("No space left on device"), "{summary}");
    assert_eq!(summary["learner_restarts"], 0, "{summary}");
    let ckpt = copy.join(protocol::run_dir::CHECKPOINT);
    let kept = learner::checkpoint::load(&ckpt).expect("the checkpoint before the full disk");
    assert!(kept.iteration >= 1, "no iteration was kept");
    integration_tests::resume_to(&copy, kept.global_step + 2048);
}

/// Every record of a TensorBoard event file whole: length, its masked CRC, data, its CRC, to the
/// last byte. The number of records.
fn whole_event_records(path: &std::path::Path) -> usize {
    use orchestrator::run::tensorboard::masked_crc32c;
    let bytes = std::fs::read(path).expect("event file");
    let (mut at, mut records) = (0usize, 0usize);
    let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
    while at < bytes.len() {
        assert!(
            at + 12 <= bytes.len(),
            "{}: a torn record header",
            path.display()
        );
        let len = u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes")) as usize;
        assert_eq!(
            masked_crc32c(&bytes[at..at + 8]),
            u32_at(at + 8),
            "length CRC"
        );
        let data = at + 12;
        assert!(
            data + len + 4 <= bytes.len(),
            "{}: a torn record",
            path.display()
        );
        assert_eq!(
            masked_crc32c(&bytes[data..data + len]),
            u32_at(data + len),
            "data CRC"
        );
        at = data + len + 4;
        records += 1;
    }
    records
}

/// A run dir that fills up mid-run (a 4 MB tmpfs in a mount namespace of its own; once ten rows
/// are in, a file takes what is left): whichever file meets the full disk first — a metrics row,
/// a TensorBoard event, a checkpoint, an evaluation's policy or best.* — the run stops (exit 3)
/// with the cause on the screen instead of going on without its records or restarting into the
/// disk, and every file written before is whole: metrics.csv ends with a whole row, the event
/// file with a whole record, summary.json and the checkpoint load, best.* and the model load, no
/// temp file is left; with the space freed, `up --resume` completes the run.
#[test]
fn a_run_dir_that_fills_mid_run_keeps_every_file_whole_and_resumes() {
    let _one = lock();
    // An evaluation's best.* (written every other iteration), then a metrics row or its event.
    // Which write meets the full disk first is a race (the evaluator runs beside the loop, and
    // a row's event can come first), so the best.* case gets three tries, each checked whole.
    let mut reasons = Vec::new();
    while reasons.len() < 3 && !reasons.last().is_some_and(|r: &String| r.contains("best")) {
        reasons.push(fill_mid_run(&[
            "--set",
            "checkpoint_every=3",
            "--set",
            "eval_every=2",
        ]));
    }
    assert!(
        reasons.iter().any(|r| r.contains("best")),
        "best.* never met the full disk first: {reasons:#?}"
    );
    let without = fill_mid_run(&["--set", "checkpoint_every=5"]);
    assert!(
        without.contains("metrics.csv") || without.contains("tfevents"),
        "{without}"
    );
}

/// The run of [`a_run_dir_that_fills_mid_run_keeps_every_file_whole_and_resumes`] with
/// `settings`; the line saying why it stopped.
fn fill_mid_run(settings: &[&str]) -> String {
    let run = Run::new("disk-fills");
    let saved = TempDir::new("disk-fills-copy");
    let copy = saved.path().join("run");
    let dir = run.dir.display().to_string();
    let fill = format!(
        "( while [ \"$(cat '{dir}/metrics.csv' 2>/dev/null | wc -l)\" -lt 11 ]; do sleep 0.05; done; \
           cat /dev/zero > '{dir}/filler' 2>/dev/null ) &"
    );
    let wrapper = on_a_small_disk(&run, "4m", &fill, &copy);
    let status = run
        .start_in(&wrapper, 1, 400 * 1024, settings)
        .wait_for(WATCHDOG);
    let log = run.log();
    assert_eq!(status.code(), Some(3), "{log}");
    assert!(
        log.contains("a restart would not help") && log.contains("No space left on device"),
        "{log}"
    );
    assert!(
        !log.contains("restarting from the last checkpoint"),
        "restarted into the full disk:\n{log}"
    );
    let why = log.lines().find(|l| l.contains("stopping the run"));
    let why = why.unwrap_or_default().to_string();
    eprintln!("{settings:?}: {why}");
    std::fs::remove_file(copy.join("filler")).expect("the filler");

    let (header, rows) = read_metrics(&copy.join(protocol::run_dir::METRICS));
    assert!(rows.len() >= 10, "{} rows", rows.len());
    let text = std::fs::read_to_string(copy.join(protocol::run_dir::METRICS)).expect("csv");
    assert!(text.ends_with('\n'), "metrics.csv ends with a torn row");
    assert!(rows.iter().all(|r| r.len() == header.len()), "a torn row");
    let tb = std::fs::read_dir(copy.join(protocol::run_dir::TENSORBOARD)).expect("tb");
    for event_file in tb.flatten() {
        assert!(whole_event_records(&event_file.path()) >= 1);
    }
    let ckpt = learner::checkpoint::load(&copy.join(protocol::run_dir::CHECKPOINT))
        .expect("the checkpoint before the full disk");
    for model in [protocol::run_dir::MODEL, protocol::run_dir::BEST] {
        let path = copy.join(model);
        if path.exists() {
            policy::export::load_model(&path).expect(model);
        }
    }
    let tmp = Command::new("find")
        .arg(&copy)
        .args(["-name", "*.tmp"])
        .output()
        .expect("find");
    assert!(
        tmp.stdout.is_empty(),
        "temp files left: {}",
        String::from_utf8_lossy(&tmp.stdout)
    );
    if let Ok(text) = std::fs::read_to_string(copy.join(protocol::run_dir::SUMMARY)) {
        serde_json::from_str::<serde_json::Value>(&text).expect("summary.json");
    }

    integration_tests::resume_to(&copy, ckpt.global_step + 4096);
    let (_, after) = read_metrics(&copy.join(protocol::run_dir::METRICS));
    let iterations: Vec<f64> = after
        .iter()
        .map(|r| r[0].parse().expect("iteration"))
        .collect();
    assert!(
        iterations.windows(2).all(|w| w[1] == w[0] + 1.0),
        "the resumed rows go on from the last whole one: {iterations:?}"
    );
    why
}
