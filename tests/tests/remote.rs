//! Actors on another host: `orchestrator join` in its own mount and PID namespace, with private
//! /dev/shm and /tmp (it cannot see the learner's shared memory or processes), over Zenoh on
//! 127.0.0.1 only. Needs root for `unshare`, as CI runs.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use integration_tests::{
    Guarded, Hosts, PLACEMENT_COLUMNS, Run, WALL_CLOCK_COLUMNS, WATCHDOG, bin, field, free_port,
    iceoryx_files, iceoryx_files_since, pgrep, read_metrics,
};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// Where a [`Host`] runs: on the joining side of `network` (else the learner's network), after
/// the shell lines of `prelude` (inside its namespaces).
#[derive(Default)]
struct Place<'a> {
    network: Option<&'a Hosts>,
    prelude: &'a str,
}

/// One joined "host": `orchestrator join` as PID 1's child in fresh namespaces. Its stdout (a
/// file) ends with what the namespace held after join exited.
struct Host {
    child: Guarded,
    out: PathBuf,
    pattern: String,
}

impl Host {
    fn start(run: &Run, name: &str, endpoint: &str, credentials: &Path, extra: &[&str]) -> Host {
        Host::start_for(
            run,
            &run.id,
            name,
            endpoint,
            credentials,
            extra,
            Place::default(),
        )
    }

    /// A join on the joining host of `hosts`, linked to the learner's host by their network.
    fn start_on(hosts: &Hosts, run: &Run, name: &str, endpoint: &str, extra: &[&str]) -> Host {
        let creds = run.dir.join("remote/credentials.toml");
        let place = Place {
            network: Some(hosts),
            ..Place::default()
        };
        Host::start_for(run, &run.id, name, endpoint, &creds, extra, place)
    }

    /// A join for run `id` (another run's id, to test refusals).
    fn start_for(
        run: &Run,
        id: &str,
        name: &str,
        endpoint: &str,
        credentials: &Path,
        extra: &[&str],
        place: Place<'_>,
    ) -> Host {
        let creds = std::fs::read_to_string(credentials).expect("credentials file");
        let join = bin("orchestrator");
        let script = format!(
            "{prelude}\n\
             {join} join --connect {endpoint} --run {id} --credentials /tmp/credentials.toml \
               --host {name} --logs /tmp/logs {extra}\n\
             rc=$?\n\
             echo \"join exit $rc\"\n\
             echo \"iceoryx2 files left: $(ls /dev/shm | grep iox2_ | grep -vc global_mgmt)\"\n\
             echo \"processes left: $(cat /proc/[0-9]*/comm 2>/dev/null | grep -cE '^(actor|orchestrator)$')\"\n\
             cat /tmp/logs/*.log >&2 2>/dev/null\n\
             exit $rc\n",
            join = join.display(),
            extra = extra.join(" "),
            prelude = place.prelude,
        );
        let out = run.dir.with_extension(format!("{name}.out"));
        let err = run.dir.with_extension(format!("{name}.err"));
        let cmd =
            orchestrator::remote::other_host(join.parent().expect("bin dir"), &creds, &script);
        let child = match place.network {
            Some(hosts) => hosts.on_join_host(&cmd),
            None => cmd,
        }
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).expect("out file"))
        .stderr(std::fs::File::create(&err).expect("err file"))
        .spawn()
        .expect("unshare (the remote tests need root)");
        Host {
            child: Guarded(child),
            out,
            pattern: format!("^{} join --connect {endpoint} --run {id}", join.display()),
        }
    }

    fn output(&self) -> String {
        let err = std::fs::read_to_string(self.out.with_extension("err")).unwrap_or_default();
        format!(
            "{}\n--- stderr:\n{err}",
            std::fs::read_to_string(&self.out).unwrap_or_default()
        )
    }

    /// Waits for join to end; its exit code, checking that nothing was left inside.
    fn finish(&mut self) -> i32 {
        let status = self.child.wait_for(WATCHDOG);
        let out = self.output();
        assert!(out.contains("iceoryx2 files left: 0"), "{out}");
        assert!(out.contains("processes left: 0"), "{out}");
        status.code().unwrap_or(-1)
    }

    /// Sends `signal` to the join process itself (not its namespace's PID 1).
    fn signal(&self, signal: &str) {
        let ok = Command::new("pkill")
            .args([signal, "-f", &self.pattern])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "no join process to signal {signal}");
    }
}

/// `up` with a listener, waiting for `remote` actors, on `endpoint`.
fn start_listening(
    run: &Run,
    local: u32,
    remote: u32,
    total: u64,
    endpoint: &str,
    extra: &[&str],
) -> Guarded {
    start_listening_in(&[], run, local, remote, total, endpoint, extra)
}

/// [`start_listening`] under `wrapper` ([`Run::start_in`]): on the learner's host of a
/// [`Hosts`], or with a failpoint set.
fn start_listening_in(
    wrapper: &[String],
    run: &Run,
    local: u32,
    remote: u32,
    total: u64,
    endpoint: &str,
    extra: &[&str],
) -> Guarded {
    let mut args = vec!["--listen", endpoint, "--seed", "3"];
    let remote = remote.to_string();
    if remote != "0" {
        args.extend(["--remote-actors", &remote]);
    }
    args.extend(extra);
    let child = run.start_in(wrapper, local, total, &args);
    let creds = run.dir.join("remote/credentials.toml");
    let start = Instant::now();
    while !creds.exists() {
        assert!(
            start.elapsed() < WATCHDOG,
            "no credentials file:\n{}",
            run.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The file is renamed into place complete; the listener starts right after.
    std::thread::sleep(Duration::from_millis(300));
    child
}

/// metrics.csv without the wall-clock, placement and evaluation columns.
fn learning_columns(dir: &Path) -> Vec<Vec<String>> {
    let (header, rows) = read_metrics(&dir.join(protocol::run_dir::METRICS));
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| {
            let c = header[i].as_str();
            !WALL_CLOCK_COLUMNS.contains(&c)
                && !PLACEMENT_COLUMNS.contains(&c)
                && !c.starts_with("eval_")
        })
        .collect();
    std::iter::once(header)
        .chain(rows)
        .map(|r| keep.iter().map(|&i| r[i].clone()).collect())
        .collect()
}

/// Listening TCP sockets of the processes whose command line holds `pattern`.
fn listening_sockets(pattern: &str) -> usize {
    let out = Command::new("pgrep")
        .args(["-f", pattern])
        .output()
        .expect("pgrep");
    let mut inodes = std::collections::BTreeSet::new();
    for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
        for fd in std::fs::read_dir(format!("/proc/{pid}/fd"))
            .into_iter()
            .flatten()
            .flatten()
        {
            if let Ok(link) = std::fs::read_link(fd.path()) {
                let link = link.to_string_lossy().into_owned();
                if let Some(inode) = link
                    .strip_prefix("socket:[")
                    .and_then(|l| l.strip_suffix(']'))
                {
                    inodes.insert(inode.to_string());
                }
            }
        }
    }
    ["/proc/net/tcp", "/proc/net/tcp6"]
        .iter()
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .flat_map(|t| t.lines().skip(1).map(str::to_string).collect::<Vec<_>>())
        .filter(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            f.get(3) == Some(&"0A") && f.get(9).is_some_and(|i| inodes.contains(*i))
        })
        .count()
}

/// The last metrics row's actors_per_host.
fn placement(run: &Run) -> String {
    let Ok(text) = std::fs::read_to_string(run.dir.join(protocol::run_dir::METRICS)) else {
        return String::new();
    };
    text.lines()
        .last()
        .and_then(|l| l.rsplit(',').next())
        .unwrap_or("")
        .to_string()
}

/// Waits until the newest row's placement satisfies `want`.
fn wait_placement(run: &Run, what: &str, want: impl Fn(&str) -> bool) {
    let start = Instant::now();
    while start.elapsed() < WATCHDOG {
        if want(&placement(run)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!(
        "metrics never showed {what} (last: {}):\n{}",
        placement(run),
        run.log()
    );
}

#[test]
fn a_remote_actor_contributes_and_the_run_learns_as_on_one_host() {
    let _one = lock();
    let before = iceoryx_files();
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let run = Run::new("remote-one");
    // With evaluation on: the evaluator runs on the learner's host, and learning is unchanged.
    let eval = ["--set", "eval_every=4", "--set", "eval_episodes=2"];
    let mut up = start_listening(&run, 1, 1, 12 * 1024, &endpoint, &eval);
    let creds = run.dir.join("remote/credentials.toml");
    let mode = std::fs::metadata(&creds)
        .expect("credentials")
        .permissions();
    assert_eq!(
        std::os::unix::fs::PermissionsExt::mode(&mode) & 0o077,
        0,
        "owner-only"
    );
    let mut host = Host::start(
        &run,
        "remote1",
        &endpoint,
        &creds,
        &["--actors", "1", "--index-base", "1"],
    );
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(host.finish(), 0, "{}", host.output());
    assert!(host.output().contains("the run ended"), "{}", host.output());
    let s = run.summary();
    assert_eq!(s["completed"], true);
    for actor in ["0", "1"] {
        assert!(
            s["chunks_per_actor"][actor].as_u64().unwrap_or(0) > 0,
            "actor {actor}: {s}"
        );
    }
    assert_eq!(
        s["actors_per_host"]["remote1"],
        serde_json::json!([1]),
        "{s}"
    );
    assert_eq!(s["last_evaluation"]["iteration"], 12, "{s}");
    assert!(run.dir.join(protocol::run_dir::BEST_ONNX).is_file(), "{s}");
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let col = header
        .iter()
        .position(|h| h == "actors_per_host")
        .expect("column");
    assert!(
        rows.iter().all(|r| r[col].ends_with(";remote1=1")),
        "{rows:?}"
    );

    // The same seed on one host, two actors: the same learning, bit for bit.
    let local = Run::new("remote-one-local");
    let mut up = local.start(2, 12 * 1024, &["--seed", "3"]);
    let start = Instant::now();
    while !local.dir.join(protocol::run_dir::METRICS).exists() && start.elapsed() < WATCHDOG {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        listening_sockets(&local.id),
        0,
        "nothing listens without --listen"
    );
    assert!(up.wait_for(WATCHDOG).success(), "{}", local.log());
    assert_eq!(learning_columns(&run.dir), learning_columns(&local.dir));

    assert!(
        !pgrep(&run.id) && !pgrep(&local.id),
        "processes left behind"
    );
    let left = iceoryx_files_since(&before);
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}

#[test]
fn a_killed_or_frozen_host_is_evicted_and_comes_back() {
    let _one = lock();
    let before = iceoryx_files();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let run = Run::new("remote-faults");
    let mut up = start_listening(&run, 1, 0, 4000 * 1024, &endpoint, &["--set", "lease_s=1"]);
    let creds = run.dir.join("remote/credentials.toml");
    let has = |host: &'static str| move |p: &str| p.contains(&format!("{host}=1"));
    let lacks = |host: &'static str| move |p: &str| !p.is_empty() && !p.contains(host);

    // (c) SIGKILL of the whole host: evicted, the run goes on; a new join takes part again.
    let mut host = Host::start(&run, "hosta", &endpoint, &creds, &["--actors", "1"]);
    wait_placement(&run, "hosta's actor", has("hosta"));
    drop(host.child);
    wait_placement(&run, "hosta's actor evicted", lacks("hosta"));
    let rows = read_metrics(&run.dir.join(protocol::run_dir::METRICS))
        .1
        .len();
    host = Host::start(&run, "hostb", &endpoint, &creds, &["--actors", "1"]);
    wait_placement(&run, "hostb's actor", has("hostb"));
    assert!(
        read_metrics(&run.dir.join(protocol::run_dir::METRICS))
            .1
            .len()
            > rows,
        "the run went on"
    );

    // (d) SIGSTOP longer than the lease, then SIGCONT: evicted, then back.
    host.signal("-STOP");
    wait_placement(&run, "hostb's actor evicted while stopped", lacks("hostb"));
    std::thread::sleep(Duration::from_secs(2));
    host.signal("-CONT");
    wait_placement(&run, "hostb's actor back", has("hostb"));

    // A frozen actor on the joined host: evicted by the run, killed and restarted by join.
    let actor = format!("^{} --run {}$", bin("actor").display(), run.id);
    assert!(
        Command::new("pkill")
            .args(["-STOP", "-f", &actor])
            .status()
            .is_ok_and(|s| s.success()),
        "no remote actor to stop"
    );
    wait_placement(&run, "hostb's frozen actor evicted", lacks("hostb"));
    wait_placement(&run, "hostb's actor restarted", has("hostb"));

    // Ctrl-C on join removes its actors at once and leaves nothing.
    host.signal("-INT");
    assert_eq!(host.finish(), 0, "{}", host.output());
    wait_placement(&run, "hostb's actor gone", lacks("hostb"));
    let s_evictions = {
        // The learner keeps going on its own actor.
        let rows = read_metrics(&run.dir.join(protocol::run_dir::METRICS))
            .1
            .len();
        run.wait_rows(rows + 2);
        Command::new("kill")
            .args(["-TERM", &up.0.id().to_string()])
            .status()
            .expect("kill");
        up.wait_for(WATCHDOG);
        run.summary()["evictions"].as_u64().unwrap_or(0)
    };
    assert!(
        s_evictions >= 2,
        "the killed and the frozen host were evicted"
    );
    let s = run.summary();
    assert!(
        s["actors_per_host"]["hosta"].is_array() && s["actors_per_host"]["hostb"].is_array(),
        "{s}"
    );
    assert!(!pgrep(&run.id), "processes left behind");
    let left = iceoryx_files_since(&before);
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}

#[test]
fn wrong_credentials_plain_tcp_and_another_run_are_refused_and_the_run_goes_on() {
    let _one = lock();
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let run = Run::new("remote-refusals");
    let mut up = start_listening(&run, 1, 0, 150 * 1024, &endpoint, &[]);
    let creds_path = run.dir.join("remote/credentials.toml");
    let creds = std::fs::read_to_string(&creds_path).expect("credentials");
    let write = |name: &str, text: String| {
        let p = run.dir.with_extension(name);
        std::fs::write(&p, text).expect("write");
        p
    };
    let token_line = creds
        .lines()
        .find(|l| l.starts_with("token"))
        .expect("token line");
    let wrong_token = write(
        "wrong-token.toml",
        creds.replace(token_line, &format!("token = \"{}\"", "0".repeat(32))),
    );
    let run_line = creds
        .lines()
        .find(|l| l.starts_with("run"))
        .expect("run line");
    let plain = creds.split("[tls]").next().expect("text").to_string();
    let other = write(
        "other.toml",
        creds.replace(run_line, "run = \"another-run\""),
    );
    let cases: Vec<(&str, &str, PathBuf, String, &str)> = vec![
        (
            "token",
            &run.id,
            wrong_token,
            endpoint.clone(),
            "wrong run token",
        ),
        // Valid credentials, but for a run this listener does not have.
        (
            "other",
            "another-run",
            other,
            endpoint.clone(),
            "no run 'another-run' answers",
        ),
        // No certificate at all, over plain TCP, at the TLS listener: the handshake never completes.
        (
            "plain",
            &run.id,
            write("plain.toml", plain),
            format!("tcp/127.0.0.1:{port}"),
            "could not connect",
        ),
    ];
    run.wait_rows(1);
    let rows = read_metrics(&run.dir.join(protocol::run_dir::METRICS))
        .1
        .len();
    for (name, id, file, ep, why) in cases {
        let one = ["--actors", "1"];
        let mut host = Host::start_for(&run, id, name, &ep, &file, &one, Place::default());
        assert_eq!(host.finish(), 2, "{name}: {}", host.output());
        assert!(host.output().contains(why), "{name}: {}", host.output());
    }
    let after = read_metrics(&run.dir.join(protocol::run_dir::METRICS))
        .1
        .len();
    assert!(
        after > rows,
        "the run went on while refusing ({rows} → {after} rows)"
    );
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert_eq!(s["completed"], true);
    assert!(s["hellos_refused"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(
        s["actors_per_host"].as_object().map(|o| o.len()),
        Some(1),
        "{s}"
    );
}

#[test]
fn a_join_whose_run_vanishes_stops_after_its_patience() {
    let _one = lock();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let run = Run::new("remote-vanish");
    let mut up = start_listening(&run, 1, 0, 4000 * 1024, &endpoint, &["--set", "lease_s=1"]);
    let creds = run.dir.join("remote/credentials.toml");
    let mut host = Host::start(
        &run,
        "hostc",
        &endpoint,
        &creds,
        &["--actors", "1", "--patience", "3"],
    );
    wait_placement(&run, "hostc's actor", |p| p.contains("hostc=1"));
    // The learner's host vanishes at once (its children follow it).
    let _ = up.0.kill();
    let _ = up.0.wait();
    let start = Instant::now();
    assert_eq!(host.finish(), 3, "{}", host.output());
    assert!(
        start.elapsed() < Duration::from_secs(30),
        "join gave up after {:?}",
        start.elapsed()
    );
    assert!(
        host.output().contains("stopped answering"),
        "{}",
        host.output()
    );
    let start = Instant::now();
    while pgrep(&run.id) && start.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(!pgrep(&run.id), "processes left behind");
    let _ = transport::cleanup_stale();
}

/// A task file's run: the joining host (whose /tmp is its own, so it cannot see the robot's
/// folder) gets the task bundle over the link, checked by hash; its actor trains on it, and the
/// run learns exactly as the same task built in does on one host.
#[test]
fn a_task_files_bundle_goes_to_the_joining_host_and_learns_as_the_built_in() {
    let _one = lock();
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let robot = integration_tests::TempDir::new("remote-task-robot");
    let task = integration_tests::write_hopper_task_file(robot.path());
    let run = Run::with_task("remote-task", task.to_str().expect("utf8"));
    // configs/default.toml's [per_task.Hopper] keys by the built-in's name: set by hand here.
    let hopper = ["--set", "gamma=0.995", "--set", "gae_lambda=0.97"];
    let mut up = start_listening(&run, 1, 1, 8 * 1024, &endpoint, &hopper);
    let creds = run.dir.join("remote/credentials.toml");
    let mut host = Host::start(
        &run,
        "remote1",
        &endpoint,
        &creds,
        &["--actors", "1", "--index-base", "1"],
    );
    // (CI once saw this run outlive the watchdog: the report says where it stood.)
    let report = || format!("{}\n--- join:\n{}", run.log(), host.output());
    assert!(
        up.wait_or_report(WATCHDOG, report).success(),
        "{}",
        run.log()
    );
    assert_eq!(host.finish(), 0, "{}", host.output());
    let out = host.output();
    assert!(
        out.contains("task MyHopper (3 files, hash"),
        "join received no bundle:\n{out}"
    );
    let s = run.summary();
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["task"], "MyHopper", "{s}");
    assert!(
        s["chunks_per_actor"]["1"].as_u64().unwrap_or(0) > 0,
        "the remote actor trained: {s}"
    );
    let local = Run::new("remote-task-local");
    let mut up = local.start(2, 8 * 1024, &["--seed", "3"]);
    assert!(up.wait_for(WATCHDOG).success(), "{}", local.log());
    assert_eq!(learning_columns(&run.dir), learning_columns(&local.dir));
}

/// A run with one local actor on the learner's host of `hosts` and one on its joining host
/// (`hostb`, index 1), seed 3 and `lease_s`; returns once hostb's actor is in the run.
fn across_the_link(hosts: &Hosts, name: &str, total: u64, lease_s: u32) -> (Run, Guarded, Host) {
    across_the_link_on(hosts, "tcp", name, total, lease_s)
}

/// [`across_the_link`] over `scheme` (`tcp` or `tls`).
fn across_the_link_on(
    hosts: &Hosts,
    scheme: &str,
    name: &str,
    total: u64,
    lease_s: u32,
) -> (Run, Guarded, Host) {
    let endpoint = format!("{scheme}/{}:{}", Hosts::LEARNER_ADDR, free_port());
    let run = Run::new(name);
    let lease = format!("lease_s={lease_s}");
    let wrapper = hosts.on_learner_host();
    let up = start_listening_in(&wrapper, &run, 1, 1, total, &endpoint, &["--set", &lease]);
    let host = Host::start_on(
        hosts,
        &run,
        "hostb",
        &endpoint,
        &["--actors", "1", "--index-base", "1"],
    );
    wait_placement(&run, "hostb's actor", |p| p.contains("hostb=1"));
    (run, up, host)
}

/// SIGTERM to `up`, as a user stops a run; waits for it to end.
fn stop(up: &mut Guarded) {
    Command::new("kill")
        .args(["-TERM", &up.0.id().to_string()])
        .status()
        .expect("kill");
    up.wait_for(WATCHDOG);
}

/// Stops a run [`across_the_link`] and checks both sides ended in order: join exits 0 seeing
/// the run end, having killed none of its actors; nothing restarted the learner; every row is
/// one rollout (chunks refused only from evicted senders); no process is left. Returns how long
/// the stop took.
fn stop_across_the_link(up: &mut Guarded, host: &mut Host, run: &Run) -> Duration {
    let stopping = Instant::now();
    stop(up);
    assert_eq!(host.finish(), 0, "{}", host.output());
    let took = stopping.elapsed();
    assert!(host.output().contains("the run ended"), "{}", host.output());
    assert_join_killed_nothing(host);
    let s = run.summary();
    assert_eq!(s["learner_restarts"], 0, "{s}");
    assert_each_row_is_one_rollout(run, true);
    assert!(!pgrep(&run.id), "processes left behind");
    took
}

/// Each metrics row adds one rollout (1024 steps, as [`Run`] sets it): no chunk counted twice,
/// none missing; and every chunk the learner refused came from an evicted actor (`evicted`:
/// whether the run evicted any), none failed a check.
fn assert_each_row_is_one_rollout(run: &Run, evicted: bool) {
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let steps: Vec<f64> = rows
        .iter()
        .map(|r| field(&header, r, "global_step"))
        .collect();
    assert!(
        steps.windows(2).all(|w| w[1] - w[0] == 1024.0),
        "global_step must rise by rollout_len each row: {steps:?}"
    );
    let invalid: f64 = rows
        .iter()
        .map(|r| field(&header, r, "chunks_invalid"))
        .sum();
    let log = std::fs::read_to_string(run.dir.join("logs/learner.log")).unwrap_or_default();
    let refused: Vec<&str> = log.lines().filter(|l| l.contains("refused")).collect();
    assert_eq!(invalid as usize, refused.len(), "{log}");
    assert!(
        refused
            .iter()
            .all(|l| evicted && l.contains("which is no live member")),
        "chunks refused:\n{}",
        refused.join("\n")
    );
}

/// Rows of metrics.csv so far.
fn rows(run: &Run) -> usize {
    read_metrics(&run.dir.join(protocol::run_dir::METRICS))
        .1
        .len()
}

/// Join's log says none of its actors was killed for silence or given up: they only waited.
fn assert_join_killed_nothing(host: &Host) {
    let out = host.output();
    for sign in ["showed no sign of life", "giving up", "killing them"] {
        assert!(!out.contains(sign), "join: {sign}:\n{out}");
    }
}

/// Cuts shorter than a lease (2 s of lease_s = 6; one as weights go out, one as chunks do)
/// change nothing: no eviction, and the run learns bit for bit as on one host, so no chunk was
/// lost or counted twice.
#[test]
fn a_link_cut_shorter_than_a_lease_changes_nothing() {
    let _one = lock();
    let hosts = Hosts::new("short");
    let total = 60 * 1024;
    let (run, mut up, mut host) = across_the_link(&hosts, "cut-short", total, 6);
    // As a row appears the weights go out; 50 ms later the remote actor's chunks do.
    for (at, after) in [(15, Duration::ZERO), (30, Duration::from_millis(50))] {
        run.wait_rows(at);
        std::thread::sleep(after);
        hosts.cut();
        std::thread::sleep(Duration::from_secs(2));
        hosts.heal();
    }
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(host.finish(), 0, "{}", host.output());
    assert_join_killed_nothing(&host);
    let s = run.summary();
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["evictions"], 0, "{s}");
    assert_each_row_is_one_rollout(&run, false);

    let local = Run::new("cut-short-local");
    let mut up = local.start(2, total, &["--seed", "3", "--set", "lease_s=6"]);
    assert!(up.wait_for(WATCHDOG).success(), "{}", local.log());
    assert_eq!(learning_columns(&run.dir), learning_columns(&local.dir));
}

/// A cut of four leases (lease_s = 2): the remote actor is evicted within a lease and a little,
/// the learner goes on with its local actor, and once the link heals the same join brings its
/// actor back within two leases, without killing it while it waited and without a restart of
/// anything on the learner's host.
#[test]
fn a_link_cut_for_several_leases_evicts_the_remote_actor_and_the_same_join_brings_it_back() {
    let _one = lock();
    let hosts = Hosts::new("long");
    let lease = Duration::from_secs(2);
    let (run, mut up, mut host) = across_the_link(&hosts, "cut-long", 4000 * 1024, 2);
    let has = |p: &str| p.contains("hostb=1");
    let lacks = |p: &str| !p.is_empty() && !p.contains("hostb");
    run.wait_rows(rows(&run) + 5);

    let cut = Instant::now();
    hosts.cut();
    wait_placement(&run, "hostb's actor evicted", lacks);
    let evicted = cut.elapsed();
    let during = rows(&run);
    std::thread::sleep((4 * lease).saturating_sub(cut.elapsed()));
    let went_on = rows(&run) - during;
    let healed = Instant::now();
    hosts.heal();
    wait_placement(&run, "hostb's actor back", has);
    let back = healed.elapsed();
    run.wait_rows(rows(&run) + 5);
    eprintln!(
        "evicted {evicted:?} after the cut, {went_on} rows during it, back {back:?} after the heal"
    );
    assert!(
        evicted < lease + Duration::from_millis(1500),
        "evicted {evicted:?} after the cut (lease {lease:?})"
    );
    assert!(
        went_on >= 5,
        "the learner went on alone: {went_on} rows in the cut's last {:?}",
        4 * lease - evicted
    );
    assert!(
        back < 2 * lease,
        "back {back:?} after the heal (lease {lease:?}):\n{}",
        host.output()
    );

    stop_across_the_link(&mut up, &mut host, &run);
    assert!(
        host.output().contains("the run answers again"),
        "{}",
        host.output()
    );
    let s = run.summary();
    assert_eq!(s["evictions"], 1, "{s}");
    assert_eq!(s["actor_restarts"], 0, "{s}");
}

/// A link that flaps (down and up every 1–3 s for a minute, lease_s = 2): the run never stops, the
/// remote actor is back within two leases of the last heal, and both sides end on time when the
/// run ends.
#[test]
fn a_flapping_link_never_stops_the_run_and_both_sides_end_in_order() {
    let _one = lock();
    let hosts = Hosts::new("flap");
    let lease = Duration::from_secs(2);
    let (run, mut up, mut host) = across_the_link(&hosts, "flap", 4000 * 1024, 2);
    let has = |p: &str| p.contains("hostb=1");
    // Down and up for 1–3 s each for a minute, from a fixed sequence: the same flaps every run.
    // The last cut is longer than a lease, so the host is evicted before the final heal.
    let some = [1.0, 2.5, 1.5, 1.0, 3.0, 1.2, 2.0, 1.0, 1.8, 2.2, 1.0, 1.4];
    let flaps: Vec<f64> = (some.iter().chain(&some).chain(&some))
        .copied()
        .chain([3.0])
        .collect();
    let start = Instant::now();
    // The longest time without a new row: a cut holds the round until the remote actor is
    // evicted (a lease after its last heartbeat got through), and a heal followed at once by the
    // next cut can hold the round it rejoined once more: two leases and a row at most.
    let (mut last_row, mut last_rise, mut longest_stall) = (rows(&run), start, Duration::ZERO);
    for (i, secs) in flaps.iter().enumerate() {
        if i % 2 == 0 {
            hosts.cut();
        } else {
            hosts.heal();
        }
        let until = Instant::now() + Duration::from_secs_f64(*secs);
        while Instant::now() < until {
            std::thread::sleep(Duration::from_millis(50));
            let now = rows(&run);
            if now > last_row {
                (last_row, last_rise) = (now, Instant::now());
            }
            longest_stall = longest_stall.max(last_rise.elapsed());
        }
    }
    let flapped = start.elapsed();
    wait_placement(&run, "hostb's actor evicted", |p| {
        !p.is_empty() && !p.contains("hostb")
    });
    hosts.heal();
    let healed = Instant::now();
    wait_placement(&run, "hostb's actor back", has);
    let back = healed.elapsed();
    run.wait_rows(rows(&run) + 5);
    eprintln!(
        "flapped {flapped:?}: {last_row} rows, longest stall {longest_stall:?}; back {back:?} after the last heal"
    );
    assert!(
        longest_stall < 2 * lease + Duration::from_millis(1500),
        "the run stood still for {longest_stall:?} while the link flapped (lease {lease:?})"
    );
    assert!(back < 2 * lease, "back {back:?} after the last heal");

    let took = stop_across_the_link(&mut up, &mut host, &run);
    assert!(
        took < Duration::from_secs(20),
        "the run and join took {took:?} to end"
    );
}

/// A joined host lost for good (the link cut, then its processes and its network destroyed):
/// evicted, and the run completes on its own actors with nothing left behind.
#[test]
fn a_host_lost_for_good_is_evicted_and_the_run_completes_without_it() {
    let _one = lock();
    let before = iceoryx_files();
    let hosts = Hosts::new("lost");
    let total = 60 * 1024;
    let (run, mut up, host) = across_the_link(&hosts, "lost-host", total, 2);
    run.wait_rows(10);
    hosts.cut();
    drop(host.child);
    hosts.destroy_join_host();
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    let s = run.summary();
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["evictions"], 1, "{s}");
    assert_eq!(s["learner_restarts"], 0, "{s}");
    run.assert_steps_rise_to(total);
    assert_each_row_is_one_rollout(&run, true);
    assert!(!pgrep(&run.id), "processes left behind");
    let left = iceoryx_files_since(&before);
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}

/// `up --listen` on a port another process holds, or resuming a listening run whose TLS files
/// are broken, is refused before anything runs or is written (exit 2), naming what to do.
#[test]
fn a_taken_port_or_broken_credentials_at_resume_are_refused_before_anything_runs() {
    let _one = lock();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let endpoint = format!("tcp/{}", taken.local_addr().expect("addr"));
    let run = Run::new("listen-taken");
    let status = run
        .start(1, 2048, &["--listen", &endpoint])
        .wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(2), "{}", run.log());
    assert!(run.log().contains("cannot listen on"), "{}", run.log());
    assert!(!run.dir.exists(), "a refused up wrote its run dir");

    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let run = Run::new("listen-resume");
    let mut up = run.start(1, 2048, &["--listen", &endpoint]);
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    let files = protocol::run_dir::RunDir::new(&run.dir);
    std::fs::write(files.listener(), "not = [toml").expect("write");
    let checkpoint = std::fs::read(files.checkpoint()).expect("checkpoint");
    let out = Command::new(bin("orchestrator"))
        .args(["up", "--resume"])
        .arg(&run.dir)
        .args(["--total-steps", "4096", "--listen", &endpoint])
        .output()
        .expect("resume");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("listener.toml") && err.contains("delete"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(files.listener()).expect("listener.toml"),
        "not = [toml"
    );
    assert_eq!(
        std::fs::read(files.checkpoint()).expect("checkpoint"),
        checkpoint
    );
}

/// A listener thread that dies (a failpoint makes the control thread panic once) is started
/// again and counted, and a joined host takes part as usual; one that keeps dying stops the run
/// with its checkpoint and the reason (exit 3), never a run whose link half works.
#[test]
fn a_listener_thread_that_dies_is_started_again_and_one_that_keeps_dying_stops_the_run() {
    let _one = lock();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let run = Run::new("listener-revive");
    let once = ["env".to_string(), "PPO_FAILPOINT=net-control".to_string()];
    let mut up = start_listening_in(&once, &run, 1, 1, 8 * 1024, &endpoint, &[]);
    let creds = run.dir.join("remote/credentials.toml");
    // The thread dies as it starts; the host joins once it runs again.
    let start = Instant::now();
    while !run.log().contains("started again") && start.elapsed() < WATCHDOG {
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut host = Host::start(
        &run,
        "remote1",
        &endpoint,
        &creds,
        &["--actors", "1", "--index-base", "1"],
    );
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(host.finish(), 0, "{}", host.output());
    let s = run.summary();
    assert_eq!(s["completed"], true, "{s}");
    assert!(s["chunks_per_actor"]["1"].as_u64().unwrap_or(0) > 0, "{s}");
    assert_eq!(s["errors"], 1, "{s}");
    assert!(
        run.log().contains("started again: net-control (failpoint"),
        "{}",
        run.log()
    );

    let run = Run::new("listener-dies");
    let always = [
        "env".to_string(),
        "PPO_FAILPOINT=net-control:always".to_string(),
    ];
    let mut up = run.start_in(&always, 1, 4000 * 1024, &["--listen", &endpoint]);
    let status = up.wait_for(WATCHDOG);
    assert_eq!(status.code(), Some(3), "{}", run.log());
    let s = run.summary();
    let why = s["stopped"].to_string();
    assert!(why.contains("net-control thread died 3 times"), "{s}");
    assert!(
        run.dir.join(protocol::run_dir::CHECKPOINT).is_file(),
        "no checkpoint:\n{}",
        run.log()
    );
    assert!(!pgrep(&run.id), "processes left behind");
}

/// One schedule of cuts across the link: each `(cut_s, heal_s)` cuts the link for `cut_s`, then
/// heals it for `heal_s` (the last heal lasts until the remote actor is back). Returns how long
/// after the last heal hostb's actor was back in the run, having checked that nothing on the
/// learner's host restarted and join killed none of its actors.
fn cut_schedule(name: &str, lease_s: u32, cuts: &[(f64, f64)]) -> Duration {
    let hosts = Hosts::new(name);
    let scheme = std::env::var("CUTS_SCHEME").unwrap_or_else(|_| "tls".into());
    let (run, mut up, mut host) = across_the_link_on(&hosts, &scheme, name, 4000 * 1024, lease_s);
    let has = |p: &str| p.contains("hostb=1");
    run.wait_rows(rows(&run) + 3);
    for (i, &(cut, heal)) in cuts.iter().enumerate() {
        hosts.cut();
        std::thread::sleep(Duration::from_secs_f64(cut));
        hosts.heal();
        if i + 1 < cuts.len() {
            std::thread::sleep(Duration::from_secs_f64(heal));
        }
    }
    let healed = Instant::now();
    wait_placement(&run, "hostb's actor back", has);
    let back = healed.elapsed();
    run.wait_rows(rows(&run) + 3);
    eprintln!("{name}: lease_s {lease_s}, cuts {cuts:?}: back {back:?} after the last heal");
    stop_across_the_link(&mut up, &mut host, &run);
    let lease = Duration::from_secs(lease_s.into());
    assert!(
        back < 2 * lease,
        "{name}: back {back:?} after the last heal (lease {lease:?}):\n{}",
        host.output()
    );
    back
}

/// Cut after cut (lease_s = 2): a short cut, a few seconds, a long cut; a long cut, a heal, a
/// cut within one lease; a short, a long and a long cut. After the last heal the remote actor
/// is back within two leases, every time, and nothing on the learner's host restarted.
/// `scripts/cuts.sh` runs all three (`CUTS_ONLY=all`) with lease_s 5 too, and repeats them.
#[test]
fn cut_after_cut_the_remote_actor_is_back_within_two_leases_of_the_last_heal() {
    let _one = lock();
    let lease_s: u32 = std::env::var("CUTS_LEASE_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let l = f64::from(lease_s);
    let schedules: [(&str, Vec<(f64, f64)>); 3] = [
        ("short-long", vec![(l * 0.4, l * 0.8), (l * 3.0, 0.0)]),
        ("long-long", vec![(l * 3.0, l * 0.5), (l * 3.0, 0.0)]),
        (
            "short-long-long",
            vec![(l * 0.4, l * 0.8), (l * 3.0, l * 0.5), (l * 3.0, 0.0)],
        ),
    ];
    // make test runs the three-cut schedule, which holds the other two's patterns (a short cut
    // then a long one; a long cut, a heal within a lease, a long cut); scripts/cuts.sh all three.
    let only = std::env::var("CUTS_ONLY").unwrap_or_else(|_| "short-long-long".into());
    for (name, cuts) in schedules
        .iter()
        .filter(|(n, _)| only == "all" || only == *n)
    {
        cut_schedule(name, lease_s, cuts);
    }
}

/// A peer holding the run's joiner credentials, with a Zenoh session of its own (not our
/// transport): what a host with the credentials and bad intent can send.
struct Hostile {
    session: zenoh::Session,
    run: String,
    token: String,
}

impl Hostile {
    fn connect(endpoint: &str, credentials: &Path) -> Hostile {
        use base64::Engine;
        use zenoh::Wait;
        let text = std::fs::read_to_string(credentials).expect("credentials");
        let creds = transport::net::Credentials::from_toml(&text).expect("credentials");
        let tls = creds.tls.expect("TLS credentials");
        let b64 = |pem: &str| base64::engine::general_purpose::STANDARD.encode(pem);
        let mut c = zenoh::Config::default();
        for (key, value) in [
            ("mode", serde_json::json!("client")),
            ("scouting/multicast/enabled", false.into()),
            ("connect/endpoints", serde_json::json!([endpoint])),
            ("transport/shared_memory/enabled", false.into()),
            (
                "transport/link/tls/root_ca_certificate_base64",
                b64(&tls.ca).into(),
            ),
            ("transport/link/tls/enable_mtls", true.into()),
            ("transport/link/tls/verify_name_on_connect", false.into()),
            (
                "transport/link/tls/connect_certificate_base64",
                b64(&tls.cert).into(),
            ),
            (
                "transport/link/tls/connect_private_key_base64",
                b64(&tls.key).into(),
            ),
        ] {
            c.insert_json5(key, &value.to_string()).expect(key);
        }
        Hostile {
            session: zenoh::open(c)
                .wait()
                .expect("mutual TLS with the run's credentials"),
            run: creds.run,
            token: creds.token,
        }
    }

    /// Sends `req` to the run's control queryable; the answer, or the error the listener sent.
    fn ask(&self, bytes: Vec<u8>) -> zenoh::handlers::FifoChannelHandler<zenoh::query::Reply> {
        use zenoh::Wait;
        self.session
            .get(transport::net::keys::control(&self.run))
            .payload(bytes)
            .timeout(Duration::from_secs(10))
            .wait()
            .expect("query")
    }

    fn put(&self, key: String, bytes: Vec<u8>) {
        use zenoh::Wait;
        self.session.put(key, bytes).wait().expect("put");
    }
}

/// Decoded answers to the queries of `pending` (each waited for): responses, and errors.
fn answers(
    pending: Vec<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>>,
) -> (Vec<protocol::wire::Response>, Vec<String>) {
    let (mut ok, mut err) = (Vec::new(), Vec::new());
    for replies in pending {
        let mut n = 0;
        for reply in replies.iter() {
            n += 1;
            match reply.into_result() {
                Ok(sample) => ok.extend(protocol::wire::decode(&sample.payload().to_bytes())),
                Err(e) => err.push(String::from_utf8_lossy(&e.payload().to_bytes()).into()),
            }
        }
        if n == 0 {
            err.push("no reply".into());
        }
    }
    (ok, err)
}

/// A peer that completes mutual TLS with valid joiner credentials and then floods Hellos, asks
/// for the learner's and attach's roles, sends chunks for indices it does not hold, replays old
/// weights to the other hosts, answers control queries itself, and sends oversize frames: each
/// is refused and counted, the other host's actor is never disturbed, and the learner trains on
/// exactly what it would without the peer (bit for bit as the same seed on one host).
#[test]
fn a_peer_with_credentials_and_bad_intent_changes_nothing_the_learner_trains_on() {
    use protocol::wire::{ChunkHeader, ChunkLayout, Request, Response, Role, encode};
    use zenoh::Wait;
    let _one = lock();
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let run = Run::new("hostile");
    let total = 120 * 1024;
    let mut up = start_listening(&run, 1, 1, total, &endpoint, &[]);
    let creds = run.dir.join("remote/credentials.toml");
    let args = ["--actors", "1", "--index-base", "1"];
    let mut host = Host::start(&run, "honest", &endpoint, &creds, &args);
    wait_placement(&run, "the honest host's actor", |p| p.contains("honest=1"));

    let evil = Hostile::connect(&endpoint, &creds);
    // Another host's view of the weights: what the honest join's subscriber would be sent.
    let observer = Hostile::connect(&endpoint, &creds);
    let seen: std::sync::Arc<Mutex<Vec<Vec<u8>>>> = Default::default();
    let sink = seen.clone();
    let _watch = observer
        .session
        .declare_subscriber(transport::net::keys::weights(&run.id))
        .callback(move |s| {
            sink.lock()
                .unwrap()
                .push(s.payload().to_bytes().into_owned())
        })
        .wait()
        .expect("subscriber");
    let weights_key = transport::net::keys::weights(&run.id);
    let old = evil
        .session
        .declare_subscriber(weights_key.clone())
        .wait()
        .expect("subscriber")
        .recv_timeout(WATCHDOG)
        .expect("weights")
        .expect("weights")
        .payload()
        .to_bytes()
        .into_owned();
    let current = transport::frame::read_weights(&old)
        .expect("a weights frame")
        .header;
    run.wait_rows(rows(&run) + 3);
    let (rows_before, clock) = (rows(&run), Instant::now());
    run.wait_rows(rows_before + 6);
    let rate_before = (rows(&run) - rows_before) as f64 / clock.elapsed().as_secs_f64();

    // Flood: Hellos for a seat nobody frees, roles another host may not take, garbage.
    let flood = Instant::now();
    let rows_flood = rows(&run);
    let hello = |role: Role, k: u64| Request::Hello {
        protocol_version: protocol::PROTOCOL_VERSION,
        build_id: protocol::wire::build_id(),
        token: evil.token.clone(),
        role,
        instance: 0xbad0_0000 + k,
        pid: 4_000_000,
        host: Some("evil".into()),
    };
    // For the seats the run's actors hold (a free seat is the credentials' to take: see
    // docs/FAILURES.md), each sent as soon as the one before is answered.
    let hellos = 2000u64;
    let mut answered = (Vec::new(), Vec::new());
    for k in 0..hellos {
        let index = Some((k % 2) as u32);
        let (ok, err) = answers(vec![evil.ask(encode(&hello(Role::Actor { index }, k)))]);
        answered.0.extend(ok);
        answered.1.extend(err);
    }
    let mut pending = Vec::new();
    let not_for_hosts = [
        encode(&hello(Role::Learner, 1000)),
        encode(&hello(Role::Evaluator, 1001)),
        encode(&Request::Attach {
            token: evil.token.clone(),
            actors: 8,
        }),
        encode(&Request::Finished {
            instance: current.learner_instance,
            global_step: 0,
        }),
        b"\xff\x00 not a request".to_vec(),
    ];
    pending.extend(not_for_hosts.iter().map(|b| evil.ask(b.clone())));
    let (ok, err) = answers(pending);
    let (ok, err) = ([answered.0, ok].concat(), [answered.1, err].concat());
    let flood_s = flood.elapsed().as_secs_f64();
    let rate_flood = (rows(&run) - rows_flood) as f64 / flood_s.max(1e-3);
    assert_eq!(
        (ok.len() as u64, err.len()),
        (hellos, not_for_hosts.len()),
        "every request answered in {flood_s:.1} s: {err:?}\n{}",
        run.log()
    );
    assert!(
        ok.iter().all(|r| matches!(r, Response::Refused { .. })),
        "a Hello was welcomed: {ok:?}"
    );

    // Chunks for indices it does not hold (the honest host's 1, the local 0), as plausible as
    // the newest weights make them; a malformed one; one larger than the run's largest chunk;
    // one larger than the listener reassembles at all.
    let steps = 64u32;
    let forged = |actor: u32, seq: u64| {
        let h = ChunkHeader {
            protocol_version: protocol::PROTOCOL_VERSION,
            actor,
            build_id: protocol::wire::build_id(),
            layout_hash: current.layout_hash,
            actor_instance: 0xbad1_0000 + u64::from(actor),
            learner_instance: current.learner_instance,
            policy_version: current.policy_version,
            seq,
            obs_dim: current.obs_dim,
            act_dim: current.act_dim,
            steps,
            round: current.round,
            ..ChunkHeader::default()
        };
        let len = ChunkLayout::of(&h).len;
        transport::frame::chunk_frame(&h, &vec![0.5; len])
    };
    let chunks_key = transport::net::keys::chunks(&run.id);
    let forged_chunks = 6u64;
    for seq in 0..forged_chunks / 2 {
        for actor in [0, 1] {
            evil.put(chunks_key.clone(), forged(actor, seq));
        }
    }
    let mut big = forged(1, 9);
    big.resize(3 << 20, 0);
    let frames_refused = [b"CHNK garbage".to_vec(), big];
    for bytes in &frames_refused {
        evil.put(chunks_key.clone(), bytes.clone());
    }
    evil.put(chunks_key.clone(), vec![0u8; 64 << 20]);

    // Old weights replayed to the other hosts, a forged answer to their control queries, a
    // stale weights id asked for (answered with the newest, which is harmless).
    run.wait_rows(rows(&run) + 2);
    let times_seen = |frame: &Vec<u8>| seen.lock().unwrap().iter().filter(|f| *f == frame).count();
    let seen_before = times_seen(&old);
    evil.put(weights_key.clone(), old.clone());
    evil.put(format!("{weights_key}/latest"), old.clone());
    let _fake = evil
        .session
        .declare_queryable(transport::net::keys::control(&run.id))
        .callback(|q| {
            let welcome = encode(&Response::Refused {
                reason: "forged".into(),
            });
            let _ = q.reply(q.key_expr().clone(), welcome).wait();
        })
        .wait()
        .expect("queryable");
    let newest = evil
        .session
        .get(transport::net::keys::weights_latest(&run.id))
        .payload(vec![0u8; 24])
        .wait()
        .expect("query")
        .recv()
        .expect("the newest weights")
        .into_result()
        .expect("the newest weights");
    let newest = transport::frame::read_weights(&newest.payload().to_bytes())
        .expect("a weights frame")
        .header;
    assert!(newest.policy_version > current.policy_version);
    let observer_asks = observer.ask(encode(&Request::Heartbeat { instance: 7 }));
    let (asked, _) = answers(vec![observer_asks]);
    assert!(
        !asked.is_empty() && asked.iter().all(|r| matches!(r, Response::Evicted { .. })),
        "another host's query was answered by the peer: {asked:?}"
    );

    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(host.finish(), 0, "{}", host.output());
    assert_join_killed_nothing(&host);
    let after_replay = seen.lock().unwrap().len();
    assert_eq!(
        times_seen(&old),
        seen_before,
        "the replayed weights reached another host"
    );
    let s = run.summary();
    eprintln!(
        "rows/s before {rate_before:.1}, during the flood of {} requests {rate_flood:.1} ({flood_s:.2} s); \
         {after_replay} weights frames seen by another host, none replayed; summary: \
         hellos_refused {}, network_refused {}, evictions {}",
        hellos as usize + not_for_hosts.len(),
        s["hellos_refused"],
        s["network_refused"],
        s["evictions"],
    );
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["evictions"], 0, "{s}");
    assert_eq!(s["actor_restarts"], 0, "{s}");
    assert_eq!(s["hellos_refused"], hellos, "{s}");
    assert_eq!(
        s["network_refused"],
        serde_json::json!({"chunks": frames_refused.len(), "requests": not_for_hosts.len()}),
        "{s}"
    );
    let (header, rows) = read_metrics(&run.dir.join(protocol::run_dir::METRICS));
    let invalid: f64 = rows
        .iter()
        .map(|r| field(&header, r, "chunks_invalid"))
        .sum();
    assert_eq!(invalid as u64, forged_chunks, "{s}");

    // What the learner trained on: the same as the same seed on one host, bit for bit (all but
    // the count of chunks it refused).
    let local = Run::new("hostile-local");
    let mut up = local.start(2, total, &["--seed", "3"]);
    assert!(up.wait_for(WATCHDOG).success(), "{}", local.log());
    let trained_on = |dir: &Path| {
        let mut table = learning_columns(dir);
        let refused = table[0].iter().position(|c| c == "chunks_invalid");
        for row in &mut table {
            row.remove(refused.expect("a chunks_invalid column"));
        }
        table
    };
    assert_eq!(trained_on(&run.dir), trained_on(&local.dir));
}

/// A join with credentials whose certificate expired (a site's own short-lived ones, or a
/// host's clock far off) is refused before it tries the link, with a message saying so and what
/// to do, exit 2; ours (`up --listen`, `orchestrator credentials`) are valid 1975–4096.
#[test]
fn a_join_with_expired_credentials_is_refused_saying_so() {
    let day = Duration::from_secs(86_400);
    let now = std::time::SystemTime::now();
    let run = "expired-run";
    let (_, tls) =
        transport::net::generate_tls_valid(run, now - 90 * day, now - day).expect("certificates");
    let creds = transport::net::Credentials {
        run: run.into(),
        token: "0".repeat(32),
        tls: Some(tls),
    };
    let dir = integration_tests::TempDir::new("expired-credentials");
    let file = dir.path().join("credentials.toml");
    std::fs::write(&file, creds.to_toml()).expect("credentials");
    let out = Command::new(bin("orchestrator"))
        .args(["join", "--connect"])
        .arg(format!("tls/127.0.0.1:{}", free_port()))
        .args(["--run", run, "--credentials"])
        .arg(&file)
        .args(["--actors", "1", "--logs"])
        .arg(dir.path().join("logs"))
        .output()
        .expect("join");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("is expired: valid from") && err.contains("orchestrator credentials"),
        "{err}"
    );
}

/// A joining host whose logs folder is a full disk (a 64 KB tmpfs filled before join starts):
/// its actor's log lines are lost, nothing else — the actor joins, contributes and stops in
/// order, join exits 0, and the run completes.
#[test]
fn a_joining_host_whose_log_disk_is_full_still_contributes() {
    let _one = lock();
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let run = Run::new("remote-logs-full");
    let mut up = start_listening(&run, 1, 1, 12 * 1024, &endpoint, &[]);
    let creds = run.dir.join("remote/credentials.toml");
    let place = Place {
        prelude: "mkdir -p /tmp/logs && mount -t tmpfs -o size=64k tmpfs /tmp/logs || exit 9\n\
                  cat /dev/zero > /tmp/logs/filler 2>/dev/null",
        ..Place::default()
    };
    let args = ["--actors", "1", "--index-base", "1"];
    let mut host = Host::start_for(&run, &run.id, "full", &endpoint, &creds, &args, place);
    assert!(up.wait_for(WATCHDOG).success(), "{}", run.log());
    assert_eq!(host.finish(), 0, "{}", host.output());
    let s = run.summary();
    assert_eq!(s["completed"], true, "{s}");
    assert!(s["chunks_per_actor"]["1"].as_u64().unwrap_or(0) > 0, "{s}");
    assert_eq!(s["actors_per_host"]["full"], serde_json::json!([1]), "{s}");
}
