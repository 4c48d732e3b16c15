//! Helpers for the integration tests in `tests/tests/`.

use std::path::{Path, PathBuf};

pub use orchestrator::run::metrics::{PLACEMENT_COLUMNS, WALL_CLOCK_COLUMNS};

/// Path of a workspace binary (`actor`, `learner`, `orchestrator`) built next to this test.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile> dir");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first (`cargo build --workspace --bins`; `make test` does)",
        path.display()
    );
    path
}

/// Whether rendering's system packages (scripts/render-packages.txt: EGL and ffmpeg) are missing
/// here, so a rendering test must be skipped: only where set-up could not install them (not
/// root). In CI (`CI` set) they must be there, and a missing one fails the test instead.
pub fn rendering_missing(test: &str) -> bool {
    let ffmpeg = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    let listed = |ldconfig: &str| {
        let out = std::process::Command::new(ldconfig).arg("-p").output();
        out.is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("libEGL.so.1"))
    };
    let egl = listed("ldconfig") || listed("/sbin/ldconfig");
    if ffmpeg && egl {
        return false;
    }
    let missing = format!(
        "rendering's system packages are missing (ffmpeg runs: {ffmpeg}, libEGL.so.1: {egl}); \
         as root: apt-get install -y {}",
        include_str!("../../scripts/render-packages.txt").trim()
    );
    assert!(std::env::var_os("CI").is_none(), "{test}: {missing}");
    eprintln!("{test}: skipped: {missing}");
    true
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

/// One recorded Gymnasium trace (see tests/gymnasium/make_fixtures.py).
#[derive(Debug, serde::Deserialize)]
pub struct Fixture {
    pub task: String,
    pub max_episode_len: usize,
    /// The task as Gymnasium itself reports it (`gym.make(id)` with its own time limit).
    pub gymnasium_facts: GymnasiumFacts,
    pub actions: Vec<Vec<f64>>,
    pub transcript: Vec<Line>,
}

/// A line of `actor step`'s output: a reset, or a step.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct Line {
    #[serde(default)]
    pub reset: bool,
    pub obs: Vec<f64>,
    #[serde(default)]
    pub reward: Option<f64>,
    #[serde(default)]
    pub terminated: Option<bool>,
    #[serde(default)]
    pub truncated: Option<bool>,
}

#[derive(Debug, Clone, serde::Deserialize)]
pub struct GymnasiumFacts {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    pub dt: f64,
    pub frame_skip: usize,
    pub max_episode_steps: usize,
    pub render_fps: u32,
}

pub fn fixture_paths() -> Vec<PathBuf> {
    let dir = repo_root().join("tests/fixtures/gymnasium");
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|entry| entry.expect("dir entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    paths.sort();
    paths
}

pub fn load_fixture(path: &Path) -> Fixture {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Largest absolute deviation between two transcripts; panics on a structural difference
/// (line count, reset placement, termination or truncation flags, observation length).
pub fn max_deviation(task: &str, want: &[Line], got: &[Line]) -> f64 {
    assert_eq!(want.len(), got.len(), "{task}: transcript lengths differ");
    let mut worst: f64 = 0.0;
    for (i, (w, g)) in want.iter().zip(got).enumerate() {
        assert_eq!(w.reset, g.reset, "{task} line {i}: reset differs");
        assert_eq!(
            w.terminated, g.terminated,
            "{task} line {i}: terminated differs"
        );
        assert_eq!(
            w.truncated, g.truncated,
            "{task} line {i}: truncated differs"
        );
        assert_eq!(
            w.obs.len(),
            g.obs.len(),
            "{task} line {i}: obs length differs"
        );
        for (a, b) in w.obs.iter().zip(&g.obs) {
            worst = worst.max((a - b).abs());
        }
        if let (Some(a), Some(b)) = (w.reward, g.reward) {
            worst = worst.max((a - b).abs());
        }
        assert!(!worst.is_nan(), "{task} line {i}: NaN");
    }
    worst
}

/// A fresh, empty temp directory for one test (removed by [`TempDir`]'s drop).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!("ppo-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create temp dir");
        TempDir(dir)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// metrics.csv as a header and rows of fields.
pub fn read_metrics(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    (header, rows)
}

/// The value of `column` in `row`, as a number.
pub fn field(header: &[String], row: &[String], column: &str) -> f64 {
    let i = header
        .iter()
        .position(|h| h == column)
        .unwrap_or_else(|| panic!("no column {column}"));
    row[i]
        .parse()
        .unwrap_or_else(|e| panic!("{column} = {:?}: {e}", row[i]))
}

/// iceoryx2's files on this machine (shared memory and its /tmp/iceoryx2 tree), minus the one
/// global management segment it keeps for the machine's lifetime.
pub fn iceoryx_files() -> std::collections::BTreeSet<PathBuf> {
    let mut files = std::collections::BTreeSet::new();
    let mut walk = vec![PathBuf::from("/tmp/iceoryx2")];
    while let Some(dir) = walk.pop() {
        if let Ok(entries) = std::fs::read_dir(&dir) {
            for e in entries.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk.push(p)
                } else {
                    files.insert(p);
                }
            }
        }
    }
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("iox2_") && !name.ends_with("global_mgmt") {
                files.insert(e.path());
            }
        }
    }
    files
}

/// iceoryx2's files now that were not among `before` (an earlier [`iceoryx_files`]).
pub fn iceoryx_files_since(before: &std::collections::BTreeSet<PathBuf>) -> Vec<PathBuf> {
    iceoryx_files().difference(before).cloned().collect()
}

/// A unique run id for one test.
pub fn run_id(name: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t-{name}-{}-{nanos}", std::process::id())
}

/// A child process killed (with its group of one) when dropped: a test's watchdog.
pub struct Guarded(pub std::process::Child);

impl Guarded {
    /// Waits up to `limit` for the child to exit; kills it and panics past that.
    pub fn wait_for(&mut self, limit: std::time::Duration) -> std::process::ExitStatus {
        self.wait_or_report(limit, String::new)
    }

    /// [`Guarded::wait_for`], and past the limit the panic also shows `report()` (the run's
    /// log, a peer's output), read after the child is killed.
    pub fn wait_or_report(
        &mut self,
        limit: std::time::Duration,
        report: impl FnOnce() -> String,
    ) -> std::process::ExitStatus {
        let start = std::time::Instant::now();
        loop {
            if let Some(status) = self.0.try_wait().expect("try_wait") {
                return status;
            }
            if start.elapsed() > limit {
                let _ = self.0.kill();
                let _ = self.0.wait();
                panic!(
                    "watchdog: process still running after {limit:?}\n{}",
                    report()
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// The pids of the processes whose command line contains `pattern` (pgrep -f).
pub fn pids(pattern: &str) -> Vec<u32> {
    std::process::Command::new("pgrep")
        .args(["-f", "--", pattern])
        .output()
        .map(|out| {
            String::from_utf8_lossy(&out.stdout)
                .split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// Whether a process whose command line contains `pattern` runs.
pub fn pgrep(pattern: &str) -> bool {
    !pids(pattern).is_empty()
}

/// Kills every process whose command line contains `pattern` (pkill -f), with `signal`.
pub fn pkill(signal: &str, pattern: &str) -> bool {
    std::process::Command::new("pkill")
        .args([signal, "-f", pattern])
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// CRC-32C, bit by bit from the Castagnoli polynomial (independent of the writer's table crate).
fn crc32c_bitwise(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82f6_3b78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// A protocol-buffer field: (number, varint or fixed value, length-delimited bytes).
fn proto_fields(mut b: &[u8]) -> Vec<(u64, u64, Vec<u8>)> {
    fn varint(b: &mut &[u8]) -> u64 {
        let (mut v, mut shift) = (0u64, 0);
        loop {
            let byte = b[0];
            *b = &b[1..];
            v |= ((byte & 0x7f) as u64) << shift;
            if byte & 0x80 == 0 {
                return v;
            }
            shift += 7;
        }
    }
    let mut fields = Vec::new();
    while !b.is_empty() {
        let key = varint(&mut b);
        let (number, wire) = (key >> 3, key & 7);
        match wire {
            0 => fields.push((number, varint(&mut b), Vec::new())),
            1 => {
                fields.push((
                    number,
                    u64::from_le_bytes(b[..8].try_into().expect("8")),
                    Vec::new(),
                ));
                b = &b[8..];
            }
            2 => {
                let n = varint(&mut b) as usize;
                fields.push((number, 0, b[..n].to_vec()));
                b = &b[n..];
            }
            5 => {
                fields.push((
                    number,
                    u32::from_le_bytes(b[..4].try_into().expect("4")) as u64,
                    Vec::new(),
                ));
                b = &b[4..];
            }
            w => panic!("unexpected wire type {w}"),
        }
    }
    fields
}

/// One TensorBoard event: its step, file_version (the first event) and scalars.
#[derive(Debug)]
pub struct Event {
    pub step: u64,
    pub file_version: Option<String>,
    pub scalars: Vec<(String, f32)>,
}

/// Every event of every `events.out.tfevents.*` file in `dir`, in file-name order, with every
/// record's length and data CRC checked.
pub fn read_events(dir: &Path) -> Vec<Event> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("dir entry").path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().contains("tfevents"))
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no event file in {}", dir.display());
    let mut events = Vec::new();
    for file in files {
        let bytes = std::fs::read(&file).expect("event file");
        let mut b = &bytes[..];
        while !b.is_empty() {
            let len_bytes = &b[..8];
            let len = u64::from_le_bytes(len_bytes.try_into().expect("8")) as usize;
            let len_crc = u32::from_le_bytes(b[8..12].try_into().expect("4"));
            assert_eq!(len_crc, masked(crc32c_bitwise(len_bytes)), "length CRC");
            let data = &b[12..12 + len];
            let data_crc = u32::from_le_bytes(b[12 + len..16 + len].try_into().expect("4"));
            assert_eq!(data_crc, masked(crc32c_bitwise(data)), "data CRC");
            b = &b[16 + len..];
            let mut event = Event {
                step: 0,
                file_version: None,
                scalars: Vec::new(),
            };
            for (number, value, bytes) in proto_fields(data) {
                match number {
                    2 => event.step = value,
                    3 => event.file_version = Some(String::from_utf8(bytes).expect("utf8")),
                    5 => {
                        for (n, _, v) in proto_fields(&bytes) {
                            assert_eq!(n, 1, "Summary.value");
                            let (mut tag, mut x) = (String::new(), f32::NAN);
                            for (n, value, bytes) in proto_fields(&v) {
                                match n {
                                    1 => tag = String::from_utf8(bytes).expect("utf8"),
                                    2 => x = f32::from_bits(value as u32),
                                    _ => {}
                                }
                            }
                            event.scalars.push((tag, x));
                        }
                    }
                    _ => {}
                }
            }
            events.push(event);
        }
    }
    events
}

/// The run's TensorBoard events hold every metrics.csv row: one event per row at its global_step,
/// with a `group/column` scalar for each finite column.
pub fn assert_events_match_metrics(run_dir: &Path) {
    let (header, rows) = read_metrics(&run_dir.join(protocol::run_dir::METRICS));
    let events = read_events(&run_dir.join("tb"));
    let versions: Vec<&Event> = events.iter().filter(|e| e.file_version.is_some()).collect();
    assert!(!versions.is_empty());
    assert!(
        versions
            .iter()
            .all(|e| e.file_version.as_deref() == Some("brain.Event:2"))
    );
    let scalar_events: Vec<&Event> = events.iter().filter(|e| !e.scalars.is_empty()).collect();
    assert_eq!(scalar_events.len(), rows.len(), "one event per metrics row");
    for (row, event) in rows.iter().zip(&scalar_events) {
        assert_eq!(event.step as f64, field(&header, row, "global_step"));
        let numeric =
            |c: &&String| c.as_str() != "global_step" && !PLACEMENT_COLUMNS.contains(&c.as_str());
        for column in header.iter().filter(numeric) {
            let want = field(&header, row, column);
            let got = event
                .scalars
                .iter()
                .find(|(tag, _)| tag.rsplit('/').next() == Some(column.as_str()))
                .map(|s| s.1);
            if !want.is_finite() {
                assert!(
                    got.is_none(),
                    "{column}: non-finite {want} written as {got:?}"
                );
                continue;
            }
            let got =
                got.unwrap_or_else(|| panic!("no scalar for {column} at step {}", event.step));
            // metrics.csv rounds the wall-clock columns; the rest are written in full.
            let tol = match column.as_str() {
                c if WALL_CLOCK_COLUMNS.contains(&c) => 0.051 + 1e-6 * want.abs(),
                _ => 0.0,
            };
            assert!(
                (got as f64 - (want as f32) as f64).abs() <= tol,
                "{column} at step {}: {got} in tb, {want} in metrics.csv",
                event.step
            );
        }
    }
}

/// How long any one test process may run before its watchdog kills it.
pub const WATCHDOG: std::time::Duration = std::time::Duration::from_secs(120);

/// One `orchestrator up` of a test: its run id, run dir and a log of the orchestrator's stderr.
pub struct Run {
    pub id: String,
    pub dir: std::path::PathBuf,
    /// What `--task` it starts with (Hopper unless [`Run::with_task`]).
    pub task: String,
    _tmp: TempDir,
}

impl Run {
    pub fn new(name: &str) -> Run {
        Run::with_task(name, "Hopper")
    }

    /// A run of `task`: a built-in's name or a task file's path.
    pub fn with_task(name: &str, task: &str) -> Run {
        let tmp = TempDir::new(name);
        let dir = tmp.path().join("run");
        Run {
            id: run_id(name),
            dir,
            task: task.to_string(),
            _tmp: tmp,
        }
    }

    /// This run's temp folder, beside its run dir.
    pub fn tmp(&self) -> &Path {
        self._tmp.path()
    }

    pub fn start(&self, actors: u32, total: u64, extra: &[&str]) -> Guarded {
        Guarded(
            self.command(&[], actors, total, extra)
                .spawn()
                .expect("spawn orchestrator"),
        )
    }

    /// [`Run::start`] under `wrapper` (a command that runs the rest of its arguments, such as
    /// [`Hosts::on_learner_host`]).
    pub fn start_in(&self, wrapper: &[String], actors: u32, total: u64, extra: &[&str]) -> Guarded {
        Guarded(
            self.command(wrapper, actors, total, extra)
                .spawn()
                .expect("spawn orchestrator"),
        )
    }

    /// [`Run::start`] as a shell starts a job: the orchestrator leads a process group of its own,
    /// the terminal's foreground group (signal it with `kill -INT -PID`).
    pub fn start_as_a_job(&self, actors: u32, total: u64, extra: &[&str]) -> Guarded {
        use std::os::unix::process::CommandExt;
        let mut cmd = self.command(&[], actors, total, extra);
        Guarded(cmd.process_group(0).spawn().expect("spawn orchestrator"))
    }

    fn command(
        &self,
        wrapper: &[String],
        actors: u32,
        total: u64,
        extra: &[&str],
    ) -> std::process::Command {
        let orchestrator = bin("orchestrator");
        let mut cmd = match wrapper.split_first() {
            Some((program, args)) => {
                let mut c = std::process::Command::new(program);
                c.args(args).arg(orchestrator);
                c
            }
            None => std::process::Command::new(orchestrator),
        };
        cmd.args([
            "up",
            "--task",
            &self.task,
            "--actors",
            &actors.to_string(),
            "--total-steps",
            &total.to_string(),
        ])
        .args([
            "--name",
            &self.id,
            "--run-dir",
            self.dir.to_str().expect("utf8"),
        ])
        .args([
            "--set",
            "rollout_len=1024",
            "--set",
            "chunk_len=256",
            "--set",
            "batch_size=256",
        ])
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(self.dir.with_extension("log")).expect("log file"));
        cmd
    }

    /// `orchestrator up --resume D --total-steps total` to its end; panics with its stderr when
    /// it fails.
    pub fn resume_to(&self, total: u64) {
        resume_to(&self.dir, total);
    }

    pub fn summary(&self) -> serde_json::Value {
        let text = std::fs::read_to_string(self.dir.join(protocol::run_dir::SUMMARY))
            .expect("summary.json");
        serde_json::from_str(&text).expect("summary json")
    }

    pub fn token_file(&self) -> std::path::PathBuf {
        self.dir.join("token")
    }

    pub fn token(&self) -> String {
        std::fs::read_to_string(self.token_file()).expect("the run token")
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.with_extension("log")).unwrap_or_default()
    }

    /// metrics.csv's global_step rises strictly, row by row (across restarts and resumes), and
    /// ends at `total`.
    pub fn assert_steps_rise_to(&self, total: u64) {
        let (header, rows) = read_metrics(&self.dir.join(protocol::run_dir::METRICS));
        let steps: Vec<f64> = rows
            .iter()
            .map(|r| field(&header, r, "global_step"))
            .collect();
        assert!(
            steps.windows(2).all(|w| w[1] > w[0]),
            "global_step must rise strictly: {steps:?}"
        );
        assert_eq!(*steps.last().expect("rows"), total as f64);
    }

    /// Waits until metrics.csv has at least `rows` rows.
    pub fn wait_rows(&self, rows: usize) {
        let start = std::time::Instant::now();
        while start.elapsed() < WATCHDOG {
            if let Ok(text) = std::fs::read_to_string(self.dir.join(protocol::run_dir::METRICS))
                && text.lines().count() > rows
            {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        panic!("metrics.csv never reached {rows} rows:\n{}", self.log());
    }
}

/// A task of one's own in `dir`: Hopper's built-in task file renamed to `MyHopper`, over a copy
/// of Gymnasium's hopper.xml in `models/` that includes a second file (`models/visual.xml`),
/// as a robot's folder would be. Learns exactly as the built-in Hopper does. Returns the file.
pub fn write_hopper_task_file(dir: &Path) -> PathBuf {
    let models = dir.join("models");
    std::fs::create_dir_all(&models).expect("models dir");
    let xml = std::fs::read_to_string(actor::task::assets_dir(None).join("hopper.xml"))
        .expect("Gymnasium's hopper.xml (scripts/setup.sh)");
    let xml = xml.replacen(
        "<mujoco model=\"hopper\">",
        "<mujoco model=\"hopper\">\n  <include file=\"visual.xml\"/>",
        1,
    );
    assert!(xml.contains("visual.xml"), "hopper.xml's root changed");
    std::fs::write(models.join("hopper.xml"), xml).expect("model");
    std::fs::write(
        models.join("visual.xml"),
        "<mujoco>\n  <visual>\n    <quality shadowsize=\"2048\"/>\n  </visual>\n</mujoco>\n",
    )
    .expect("included file");
    let text = actor::task::builtin::text("Hopper")
        .expect("built-in")
        .replace("name = \"Hopper\"", "name = \"MyHopper\"")
        .replace("gym_id = \"Hopper-v5\"\n", "")
        .replace(
            "xml_file = \"hopper.xml\"",
            "xml_file = \"models/hopper.xml\"",
        );
    assert!(
        text.contains("models/hopper.xml"),
        "Hopper's task file changed"
    );
    let file = dir.join("my_hopper.toml");
    std::fs::write(&file, text).expect("task file");
    file
}

/// `orchestrator up --resume DIR --total-steps total` to its end (a run dir, whoever made it);
/// panics with its stderr when it fails.
pub fn resume_to(dir: &Path, total: u64) {
    let out = std::process::Command::new(bin("orchestrator"))
        .args(["up", "--resume"])
        .arg(dir)
        .args(["--total-steps", &total.to_string()])
        .output()
        .expect("resume");
    assert!(
        out.status.success(),
        "resume failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A throwaway Python venv with `requirements` (a file under the repo, pinned versions) from
/// PyPI, made once under target/test-venvs/<name> and remade when the file changes; its python.
/// Panics naming what failed (PyPI must be reachable, as for scripts/setup.sh).
pub fn python_venv(name: &str, requirements: &Path) -> PathBuf {
    static MAKING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = MAKING.lock().unwrap_or_else(|e| e.into_inner());
    let want = std::fs::read_to_string(requirements)
        .unwrap_or_else(|e| panic!("{}: {e}", requirements.display()));
    let dir = repo_root().join("target/test-venvs").join(name);
    let (python, stamp) = (dir.join("bin/python"), dir.join("requirements.txt"));
    if python.is_file() && std::fs::read_to_string(&stamp).ok().as_deref() == Some(&want) {
        return python;
    }
    let _ = std::fs::remove_dir_all(&dir);
    let run = |cmd: &mut std::process::Command, what: &str| {
        let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(
            out.status.success(),
            "{what} failed (is PyPI reachable?): {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(
        std::process::Command::new("python3")
            .args(["-m", "venv"])
            .arg(&dir),
        "python3 -m venv",
    );
    run(
        std::process::Command::new(dir.join("bin/pip"))
            .args(["install", "--quiet", "--disable-pip-version-check", "-r"])
            .arg(requirements),
        &format!("pip install -r {}", requirements.display()),
    );
    std::fs::write(&stamp, want).expect("venv stamp");
    python
}

/// Two hosts of one machine with a real network between them that a test can cut while both
/// stay up: network namespaces for the learner's host and the joining host, each with one veth
/// port into a third, the switch, whose bridge joins them. Addresses stay in the loopback range
/// (127.1.0.1 and 127.1.0.2, routed over the veth ports with `route_localnet`), and exist only
/// inside these namespaces. A cut takes the switch's bridge down: both hosts' ports stay up and
/// packets vanish, as when a switch reboots or a cable is pulled between them; nothing is
/// refused or reset. Needs root; everything is removed on drop.
pub struct Hosts {
    names: [String; 3],
}

impl Hosts {
    pub const LEARNER_ADDR: &str = "127.1.0.1";
    pub const JOIN_ADDR: &str = "127.1.0.2";

    pub fn new(tag: &str) -> Hosts {
        let base = format!("ppo-{}-{tag}", std::process::id());
        let names = ["l", "j", "s"].map(|side| format!("{base}-{side}"));
        let hosts = Hosts { names };
        let [l, j, s] = &hosts.names;
        let ip = |args: &str| {
            let args: Vec<&str> = args.split_whitespace().collect();
            let ok = std::process::Command::new("ip")
                .args(&args)
                .status()
                .is_ok_and(|st| st.success());
            assert!(
                ok,
                "ip {} failed (the network tests need root and iproute2)",
                args.join(" ")
            );
        };
        for ns in &hosts.names {
            ip(&format!("netns add {ns}"));
            ip(&format!("-n {ns} link set lo up"));
        }
        ip(&format!("-n {s} link add br0 type bridge"));
        for (ns, port, addr, peer) in [
            (l, "vl", Self::LEARNER_ADDR, Self::JOIN_ADDR),
            (j, "vj", Self::JOIN_ADDR, Self::LEARNER_ADDR),
        ] {
            ip(&format!(
                "link add {port} netns {ns} type veth peer name s{port} netns {s}"
            ));
            ip(&format!("-n {s} link set s{port} master br0"));
            ip(&format!("-n {s} link set s{port} up"));
            for key in ["all", port] {
                let ok = std::process::Command::new("ip")
                    .args(["netns", "exec", ns, "sysctl", "-qw"])
                    .arg(format!("net.ipv4.conf.{key}.route_localnet=1"))
                    .status()
                    .is_ok_and(|st| st.success());
                assert!(ok, "sysctl route_localnet in {ns}");
            }
            ip(&format!("-n {ns} addr add {addr}/32 dev {port}"));
            ip(&format!("-n {ns} link set {port} up"));
            ip(&format!("-n {ns} route add {peer}/32 dev {port}"));
        }
        ip(&format!("-n {s} link set br0 up"));
        hosts
    }

    fn exec_in(ns: &str) -> Vec<String> {
        ["ip", "netns", "exec", ns].map(String::from).to_vec()
    }

    /// A command prefix that runs its command on the learner's host.
    pub fn on_learner_host(&self) -> Vec<String> {
        Self::exec_in(&self.names[0])
    }

    /// `cmd` moved onto the joining host's network.
    pub fn on_join_host(&self, cmd: &std::process::Command) -> std::process::Command {
        let mut wrapped = std::process::Command::new("ip");
        wrapped
            .args(&Self::exec_in(&self.names[1])[1..])
            .arg(cmd.get_program())
            .args(cmd.get_args());
        for (k, v) in cmd.get_envs() {
            match v {
                Some(v) => wrapped.env(k, v),
                None => wrapped.env_remove(k),
            };
        }
        wrapped
    }

    fn switch(&self, state: &str) {
        let ok = std::process::Command::new("ip")
            .args(["-n", &self.names[2], "link", "set", "br0", state])
            .status()
            .is_ok_and(|st| st.success());
        assert!(ok, "setting the switch {state}");
    }

    /// Cuts the link: packets between the hosts vanish from now on.
    pub fn cut(&self) {
        self.switch("down");
    }

    pub fn heal(&self) {
        self.switch("up");
    }

    /// The joining host's network is gone for good (its namespace deleted: its port, and the
    /// switch's port to it, vanish once nothing runs inside).
    pub fn destroy_join_host(&self) {
        let ok = std::process::Command::new("ip")
            .args(["netns", "del", &self.names[1]])
            .status()
            .is_ok_and(|st| st.success());
        assert!(ok, "deleting the joining host's network");
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in &self.names {
            let _ = std::process::Command::new("ip")
                .args(["netns", "del", ns])
                .status();
        }
    }
}

/// `scripts/dist.sh` into `out`; the tarball's path. It packs the debug build `make test` has
/// (`PPO_DIST_PROFILE=release`: the release build, for timings as closing notes quote them).
pub fn release_tarball(out: &Path) -> PathBuf {
    let profile = std::env::var("PPO_DIST_PROFILE").unwrap_or_else(|_| "debug".to_string());
    let status = std::process::Command::new(repo_root().join("scripts/dist.sh"))
        .args(["--profile", &profile, "--out"])
        .arg(out)
        .stdout(std::process::Stdio::null())
        .status()
        .expect("scripts/dist.sh");
    assert!(status.success(), "scripts/dist.sh failed");
    let tarballs: Vec<std::path::PathBuf> = std::fs::read_dir(out)
        .expect("dist out")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with("-x86_64-linux.tar.gz"))
        .collect();
    assert_eq!(tarballs.len(), 1, "one tarball: {tarballs:?}");
    tarballs[0].clone()
}

/// A free port on 127.0.0.1.
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
    l.local_addr().expect("local addr").port()
}

/// A finished command's exit code, and its stdout and stderr for an assertion's message.
pub fn exit_and_output(out: &std::process::Output) -> (i32, String) {
    let text = format!(
        "{}\n--- stderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

/// One environment stream's steps as the update reference fixtures write them
/// (tests/fixtures/ppo/, tests/fixtures/sb3/).
#[derive(serde::Deserialize)]
pub struct FixtureStream {
    pub actor: u32,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub final_obs: Vec<f32>,
    pub next_obs: Vec<f32>,
}

impl FixtureStream {
    /// The stream as a rollout collected by `policy_version`.
    pub fn rollout(
        &self,
        obs_dim: usize,
        act_dim: usize,
        policy_version: u64,
    ) -> policy::rollout::Rollout {
        policy::rollout::Rollout {
            actor: self.actor,
            policy_version,
            obs_dim,
            act_dim,
            obs: self.obs.clone(),
            actions: self.actions.clone(),
            log_probs: self.log_probs.clone(),
            rewards: self.rewards.clone(),
            terminated: self.terminated.clone(),
            truncated: self.truncated.clone(),
            final_obs: self.final_obs.clone(),
            next_obs: self.next_obs.clone(),
            episode_returns: Vec::new(),
            episode_lengths: Vec::new(),
        }
    }
}

/// The adaptive schedule's rule, written here from docs/CONFIG.md: ÷1.5 past 2 × target_kl,
/// ×1.5 under target_kl / 2, within [1e-6, 1e-2].
pub fn adapted_lr(lr: f64, kl: f64, target: f64) -> f64 {
    let next = if kl > 2.0 * target {
        lr / 1.5
    } else if kl < target / 2.0 {
        lr * 1.5
    } else {
        lr
    };
    next.clamp(1e-6, 1e-2)
}
