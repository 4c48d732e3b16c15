//! Helpers for the integration tests in `tests/tests/`.

use std::path::{Path, PathBuf};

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
        let start = std::time::Instant::now();
        loop {
            if let Some(status) = self.0.try_wait().expect("try_wait") {
                return status;
            }
            if start.elapsed() > limit {
                let _ = self.0.kill();
                panic!("watchdog: process still running after {limit:?}");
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

/// Kills every process whose command line contains `pattern` (pkill -f), with `signal`.
pub fn pkill(signal: &str, pattern: &str) -> bool {
    std::process::Command::new("pkill")
        .args([signal, "-f", pattern])
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}
