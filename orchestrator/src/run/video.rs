//! `up --video-every N`: after every N-th iteration the learner writes its policy into
//! `<run dir>/videos/`, and this renders one deterministic episode of it there as an MP4, in a
//! child `orchestrator render` (as CleanRL's capture_video records evaluation episodes). One
//! render runs at a time, and only the newest iteration waits for it (an older waiting one is
//! skipped), so videos never hold the run back or pile up, and the last iteration gets its video.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use protocol::run_dir::RunDir;

pub struct VideoRecorder {
    every: u64,
    run_dir: PathBuf,
    seed: u64,
    running: Option<(u64, Child)>,
    /// The newest iteration waiting for the running render.
    pending: Option<u64>,
    pub recorded: u64,
    pub skipped: u64,
}

/// How long the end of a run waits for the last video before it stops the render.
const FINISH_WAIT: Duration = Duration::from_secs(60);

impl VideoRecorder {
    pub fn new(every: u64, run_dir: &Path, seed: u64) -> VideoRecorder {
        VideoRecorder {
            every,
            run_dir: run_dir.to_path_buf(),
            seed,
            running: None,
            pending: None,
            recorded: 0,
            skipped: 0,
        }
    }

    /// Called once per completed iteration, after the learner wrote its policy.
    pub fn on_iteration(&mut self, iteration: u64) {
        if self.every == 0 || !iteration.is_multiple_of(self.every) {
            return;
        }
        self.poll();
        if self.running.is_some() {
            if let Some(older) = self.pending.replace(iteration) {
                self.skipped += 1;
                tracing::info!("no video of iteration {older}: iteration {iteration} came first");
            }
            return;
        }
        self.start(iteration);
    }

    fn start(&mut self, iteration: u64) {
        let model = RunDir::new(&self.run_dir).video_model(iteration);
        if !model.is_file() {
            tracing::warn!(
                "no video of iteration {iteration}: {} is missing",
                model.display()
            );
            return;
        }
        match self.spawn(&model, iteration) {
            Ok(child) => self.running = Some((iteration, child)),
            Err(e) => tracing::warn!("no video of iteration {iteration}: {e:#}"),
        }
    }

    fn spawn(&self, model: &Path, iteration: u64) -> anyhow::Result<Child> {
        use anyhow::Context;
        let exe = std::env::current_exe().context("finding the orchestrator binary")?;
        let run_dir = RunDir::new(&self.run_dir);
        let log_path = run_dir.log("video");
        std::fs::create_dir_all(run_dir.logs())?;
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        Command::new(exe)
            .arg("render")
            .arg("--run")
            .arg(&self.run_dir)
            .arg("--model")
            .arg(model)
            .args(["--episodes", "1", "--seed"])
            .arg(self.seed.wrapping_add(iteration).to_string())
            .arg("--out")
            .arg(model.with_extension("mp4"))
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("starting orchestrator render")
    }

    /// Reaps a finished render and starts the waiting one.
    pub fn poll(&mut self) {
        if let Some((iteration, child)) = &mut self.running {
            match child.try_wait() {
                Ok(None) => {}
                Ok(Some(status)) => {
                    if status.success() {
                        self.recorded += 1;
                    } else {
                        tracing::warn!(
                            "the video of iteration {iteration} failed ({status}); see logs/video.log"
                        );
                    }
                    self.running = None;
                }
                Err(e) => {
                    tracing::warn!("waiting for the video of iteration {iteration}: {e}");
                    self.running = None;
                }
            }
        }
        if self.running.is_none()
            && let Some(iteration) = self.pending.take()
        {
            self.start(iteration);
        }
    }

    /// The run is over: give the running and the waiting render a bounded time, then stop.
    pub fn finish(&mut self) {
        let deadline = Instant::now() + FINISH_WAIT;
        while (self.running.is_some() || self.pending.is_some()) && Instant::now() < deadline {
            self.poll();
            std::thread::sleep(Duration::from_millis(50));
        }
        if let Some(iteration) = self.pending.take() {
            tracing::warn!("no video of iteration {iteration}: the run ended first");
        }
        if let Some((iteration, mut child)) = self.running.take() {
            tracing::warn!("stopping the unfinished video of iteration {iteration}");
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for VideoRecorder {
    fn drop(&mut self) {
        if let Some((_, mut child)) = self.running.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}
