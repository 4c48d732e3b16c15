//! Supervision of child processes: spawning a real binary with the run token in its
//! environment, reaping it, and restarting it with backoff until it crash-loops. The run's
//! orchestrator supervises its learner and actors this way, and `join` the actors of its host.

use std::fs::OpenOptions;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

/// A restart loop gives up after this many restarts within [`CRASH_WINDOW`].
pub const MAX_RESTARTS: usize = 5;
pub const CRASH_WINDOW: Duration = Duration::from_secs(60);

/// `bin --run RUN ARGS…`, its output appended to `log`, the run token in its environment (not on
/// its command line), and SIGTERM when this process dies.
pub fn spawn_child(
    bin: &Path,
    run: &str,
    args: &[&str],
    token: &str,
    log: &Path,
) -> anyhow::Result<Child> {
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let parent = std::process::id();
    let mut cmd = Command::new(bin);
    cmd.args(["--run", run])
        .args(args)
        .env(protocol::token::TOKEN_ENV, token)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    // SAFETY: prctl, getppid and raise are async-signal-safe system calls; nothing is
    // allocated between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            // The parent died before prctl: nobody would signal us.
            if libc::getppid() as u32 != parent {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("spawning {}", bin.display()))
}

/// One supervised child process.
pub struct Slot {
    pub child: Option<Child>,
    pub pid: u32,
    pub spawned_at: Instant,
    /// It said hello since it was spawned.
    pub joined: bool,
    pub evicted: bool,
    restarts: Vec<Instant>,
    pub restart_at: Option<Instant>,
    pub given_up: bool,
}

impl Default for Slot {
    fn default() -> Slot {
        Slot::new()
    }
}

impl Slot {
    pub fn new() -> Slot {
        Slot {
            child: None,
            pid: 0,
            spawned_at: Instant::now(),
            joined: false,
            evicted: false,
            restarts: Vec::new(),
            restart_at: None,
            given_up: false,
        }
    }

    pub fn alive(&self) -> bool {
        self.child.is_some()
    }

    pub fn set(&mut self, child: Child) {
        self.pid = child.id();
        self.child = Some(child);
        self.spawned_at = Instant::now();
        self.joined = false;
        self.evicted = false;
    }

    /// Reaps an exited child; returns its exit status text.
    pub fn reap(&mut self) -> Option<String> {
        let child = self.child.as_mut()?;
        match child.try_wait() {
            Ok(Some(status)) => {
                self.child = None;
                Some(status.to_string())
            }
            _ => None,
        }
    }

    /// Schedules a restart with backoff; false when it restarted too often (crash loop).
    pub fn schedule_restart(&mut self) -> bool {
        let now = Instant::now();
        self.restarts
            .retain(|t| now.duration_since(*t) <= CRASH_WINDOW);
        if self.restarts.len() >= MAX_RESTARTS {
            self.given_up = true;
            self.restart_at = None;
            return false;
        }
        let backoff = Duration::from_millis(250 << self.restarts.len().min(4));
        self.restarts.push(now);
        self.restart_at = Some(now + backoff);
        true
    }

    pub fn signal(&self, signal: i32) {
        if self.child.is_some() {
            // SAFETY: kill(2) on our own child's pid (not yet reaped, so not reused).
            unsafe { libc::kill(self.pid as i32, signal) };
        }
    }

    /// Kills a child that shows no sign of life; the reap then restarts it.
    pub fn evict(&mut self) {
        self.evicted = true;
        self.signal(libc::SIGKILL);
    }
}
