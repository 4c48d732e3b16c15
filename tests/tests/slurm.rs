//! The Slurm job scripts on a real Slurm: a one-node cluster (Debian's slurm-wlm and munge)
//! started by tests/slurm/cluster.sh in a temp dir. deploy/slurm/ppo.sbatch runs a short run
//! whose join step is another "host" of this machine (tests/slurm/other-host.sh: private
//! /dev/shm and /tmp/iceoryx2); both contribute, `scontrol requeue` stops it midway, and the
//! job, started again by Slurm with the same command, resumes and completes. Then
//! deploy/slurm/submit-suite.sh runs a job array of tasks × seeds and `orchestrator results`
//! over it. Needs root; every daemon started is stopped.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use integration_tests::{TempDir, bin, free_port, repo_root};

/// One cluster at a time: they share this host's name and munged.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The cluster's daemons, stopped on drop.
struct Cluster {
    dir: PathBuf,
    _one: std::sync::MutexGuard<'static, ()>,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let status = Command::new(repo_root().join("tests/slurm/cluster.sh"))
            .arg("start")
            .arg(dir)
            .status()
            .expect("tests/slurm/cluster.sh (the Slurm test needs root and slurm-wlm)");
        let cluster = Cluster {
            dir: dir.to_path_buf(),
            _one: one,
        };
        assert!(status.success(), "the one-node Slurm cluster did not start");
        cluster
    }

    fn command(&self, program: &str) -> Command {
        let mut cmd = Command::new(program);
        cmd.env("SLURM_CONF", self.dir.join("slurm.conf"));
        cmd
    }

    fn output(&self, program: &str, args: &[&str]) -> String {
        let out = self.command(program).args(args).output().expect(program);
        assert!(
            out.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// The daemons' logs' last lines, for a failure's message.
    fn logs(&self) -> String {
        let mut out = String::new();
        for name in ["ctld.log", "d.log"] {
            let text = std::fs::read_to_string(self.dir.join("log").join(name)).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            out += &format!(
                "--- {name}:\n{}\n",
                lines[lines.len().saturating_sub(30)..].join("\n")
            );
        }
        out
    }

    /// The job's state (`scontrol show job`), "" once Slurm forgot it.
    fn state(&self, job: &str) -> String {
        let out = self
            .command("scontrol")
            .args(["show", "job", job])
            .output()
            .expect("scontrol");
        let text = String::from_utf8_lossy(&out.stdout);
        text.split_whitespace()
            .find_map(|w| w.strip_prefix("JobState="))
            .unwrap_or_default()
            .to_string()
    }

    fn wait_state(&self, job: &str, done: impl Fn(&str) -> bool, log: &Path) -> String {
        let start = Instant::now();
        loop {
            let state = self.state(job);
            if done(&state) {
                return state;
            }
            assert!(
                start.elapsed() < Duration::from_secs(240),
                "job {job} stuck in {state}:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(repo_root().join("tests/slurm/cluster.sh"))
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

#[test]
fn a_slurm_job_runs_learner_and_join_steps_and_a_requeue_resumes_it() {
    let tmp = TempDir::new("slurm");
    let cluster = Cluster::start(&tmp.path().join("cluster"));
    let bins = bin("orchestrator").parent().expect("bin dir").to_path_buf();
    let shared = tmp.path().join("shared");
    let log = tmp.path().join("job.out");
    let script = repo_root().join("deploy/slurm/ppo.sbatch");
    let out = cluster
        .command("sbatch")
        .args(["--parsable", "--output"])
        .arg(&log)
        .arg(&script)
        .args(["--task", "Hopper", "--seed", "3", "--total-steps", "61440"])
        .args(["--remote-actors", "1", "--set", "rollout_len=1024"])
        .args(["--set", "chunk_len=256", "--set", "batch_size=256"])
        .env("PPO_BIN", &bins)
        // The jobs' temp files (join's logs) in the test's folder, removed with it.
        .env("TMPDIR", tmp.path())
        .env("PPO_SHARED", &shared)
        .env("PPO_PORT", free_port().to_string())
        .env("PPO_LISTEN_HOST", "127.0.0.1")
        .env("PPO_CONNECT_HOST", "127.0.0.1")
        .env("PPO_LOCAL_ACTORS", "1")
        .env("PPO_NODE_ACTORS", "1")
        .env(
            "PPO_HOST_WRAPPER",
            repo_root().join("tests/slurm/other-host.sh"),
        )
        .output()
        .expect("sbatch");
    assert!(
        out.status.success(),
        "sbatch: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let job = String::from_utf8_lossy(&out.stdout).trim().to_string();
    // Both hosts in the run: the placement column names the join step's host.
    let metrics = shared.join("run").join(protocol::run_dir::METRICS);
    let start = Instant::now();
    let rows = loop {
        let text = std::fs::read_to_string(&metrics).unwrap_or_default();
        let both = text
            .lines()
            .skip(1)
            .any(|l| l.ends_with(";vm-b=1") || l.contains("-b=1"));
        let rows = text.lines().count().saturating_sub(1);
        if both && rows >= 10 {
            break rows;
        }
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "the job's two hosts never trained together:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        rows < 60,
        "the run ended before the requeue; make it longer"
    );
    cluster.output("scontrol", &["requeue", &job]);
    // Slurm holds a requeued job back for a while (BeginTime); start it as soon as it is free.
    cluster.wait_state(&job, |s| s == "PENDING", &log);
    cluster.output(
        "scontrol",
        &["update", &format!("JobId={job}"), "StartTime=now"],
    );
    let state = cluster.wait_state(
        &job,
        |s| matches!(s, "COMPLETED" | "FAILED" | "CANCELLED"),
        &log,
    );
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(state, "COMPLETED", "{text}\n{}", cluster.logs());
    assert!(text.contains(&format!("job {job} (restart 1)")), "{text}");
    assert!(text.contains("holds this run: resuming it"), "{text}");
    assert!(
        text.contains("stopped early; continue with --resume"),
        "{text}"
    );
    // Stopped by the requeue, it restarted nothing (the children's SIGTERM is the run's stop).
    let first = text.split("(restart 1)").next().unwrap_or_default();
    assert!(first.contains("0 actor and 0 learner restarts"), "{first}");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(shared.join("run").join(protocol::run_dir::SUMMARY))
            .expect("summary"),
    )
    .expect("summary json");
    assert_eq!(summary["completed"], true, "{summary}");
    let steps: Vec<u64> = std::fs::read_to_string(&metrics)
        .expect("metrics")
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(1)?.parse().ok())
        .collect();
    assert_eq!(
        steps,
        (1..=60).map(|i| i * 1024).collect::<Vec<u64>>(),
        "one row per iteration across the requeue"
    );
}

#[test]
fn a_slurm_job_array_runs_a_suite_and_tabulates_it() {
    let tmp = TempDir::new("slurm-suite");
    let cluster = Cluster::start(&tmp.path().join("cluster"));
    let bins = bin("orchestrator").parent().expect("bin dir").to_path_buf();
    let suite = tmp.path().join("suite");
    let out = cluster
        .command(
            repo_root()
                .join("deploy/slurm/submit-suite.sh")
                .to_str()
                .expect("utf8"),
        )
        .arg(&suite)
        .args(["Hopper InvertedPendulum", "1 2", "--"])
        .args(["--total-steps", "2048", "--set", "rollout_len=1024"])
        .env("PPO_BIN", &bins)
        // The jobs' temp files (join's logs) in the test's folder, removed with it.
        .env("TMPDIR", tmp.path())
        .output()
        .expect("submit-suite.sh");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let results = text
        .split("results job ")
        .nth(1)
        .and_then(|t| t.split(';').next())
        .expect("the results job's id")
        .to_string();
    let log = suite.join(format!("slurm-results-{results}.out"));
    let state = cluster.wait_state(
        &results,
        |s| matches!(s, "COMPLETED" | "FAILED" | "CANCELLED"),
        &log,
    );
    assert_eq!(
        state,
        "COMPLETED",
        "{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    let md = std::fs::read_to_string(suite.join("results.md")).expect("results.md");
    for task in ["Hopper", "InvertedPendulum"] {
        let row = md
            .lines()
            .find(|l| l.starts_with(&format!("| {task} | 2/2 |")))
            .unwrap_or_else(|| panic!("{task}: both seeds in results.md:\n{md}"));
        assert!(row.ends_with("| — |"), "every seed completed: {row}");
    }
    let csv = std::fs::read_to_string(suite.join("results.csv")).expect("results.csv");
    assert_eq!(csv.lines().count(), 5, "four runs: {csv}");
}
