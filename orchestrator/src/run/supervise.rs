//! Supervision of child processes, for `up` (the learner and the actors of the run) and `join`
//! (the actors of its host) alike: spawning a real binary with the run token in its environment,
//! and the restart loop ([`Supervisor::tick`]): reap, restart with backoff or give up on a crash
//! loop, respawn when due.
//!
//! Owns the children's processes and their restart history. Membership, leases and what an exit
//! means for the run are the caller's ([`Policy`]); this module never talks to a peer.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

/// A restart loop gives up after this many restarts within [`CRASH_WINDOW`].
pub const MAX_RESTARTS: usize = 5;
pub const CRASH_WINDOW: Duration = Duration::from_secs(60);
/// After a stop begins, children get this long to stop in order before they are signalled, and
/// again before they are killed.
pub const STOP_GRACE: Duration = Duration::from_secs(15);

/// The folder with the learner and actor binaries (this executable's).
pub fn bins() -> anyhow::Result<PathBuf> {
    let bins = std::env::current_exe()
        .context("locating this executable")?
        .parent()
        .context("executable directory")?
        .to_path_buf();
    for bin in ["learner", "actor"] {
        if !bins.join(bin).is_file() {
            bail!(
                "{} is missing next to the orchestrator; build all binaries (make build)",
                bins.join(bin).display()
            );
        }
    }
    Ok(bins)
}

/// `bin --run RUN ARGS…`, its output appended to `log`, the run token in its environment (not on
/// its command line), SIGTERM when this process dies, and a process group of its own: a
/// terminal's Ctrl-C (SIGINT to the foreground group) reaches this process alone, which then stops
/// the children in order instead of finding them dead and restarting them.
pub fn spawn_child(
    bin: &Path,
    run: &str,
    args: &[String],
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
        .stderr(file)
        .process_group(0);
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

/// How large a child's log grows before it is rotated ([`bound_log`]): each log takes at most
/// twice this on disk, however long the run.
pub const LOG_CAP_BYTES: u64 = 64 << 20;

/// Where [`bound_log`] keeps a log's older part: `<name>.log.1`.
pub fn rotated(log: &Path) -> PathBuf {
    let mut name = log.as_os_str().to_owned();
    name.push(".1");
    PathBuf::from(name)
}

/// Rotates `log` once it is larger than `cap`: its content moves to [`rotated`] (replacing the
/// older part kept there) and the file is emptied in place, so children writing to it (opened
/// for appending) go on writing at its new start. Lines written between the copy and the
/// truncation, a few microseconds, are lost.
pub fn bound_log(log: &Path, cap: u64) -> std::io::Result<bool> {
    if std::fs::metadata(log)?.len() <= cap {
        return Ok(false);
    }
    std::fs::copy(log, rotated(log))?;
    OpenOptions::new().write(true).open(log)?.set_len(0)?;
    Ok(true)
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
    /// Its log file, whose last line says why when it exits [`protocol::exit::INCURABLE`].
    log: PathBuf,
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
            log: PathBuf::new(),
            restarts: Vec::new(),
            restart_at: None,
            given_up: false,
        }
    }

    pub fn alive(&self) -> bool {
        self.child.is_some()
    }

    /// Its live child is process `pid`.
    pub fn runs(&self, pid: u32) -> bool {
        self.alive() && self.pid == pid
    }

    fn set(&mut self, child: Child) {
        self.pid = child.id();
        self.child = Some(child);
        self.spawned_at = Instant::now();
        self.joined = false;
        self.evicted = false;
    }

    /// Reaps an exited child; returns how it ended.
    fn reap(&mut self) -> Option<std::process::ExitStatus> {
        let child = self.child.as_mut()?;
        match child.try_wait() {
            Ok(Some(status)) => {
                self.child = None;
                Some(status)
            }
            _ => None,
        }
    }

    /// The last line of its log (empty when there is none), without terminal colour codes: a
    /// child's own one-line error, as a rule.
    fn last_line(&self) -> String {
        // Just after a rotation the line is in the older file.
        let line = [self.log.clone(), rotated(&self.log)]
            .iter()
            .find_map(|path| {
                let text = std::fs::read_to_string(path).unwrap_or_default();
                let line = text.lines().rev().find(|l| !l.trim().is_empty())?;
                Some(without_colours(line).trim().to_string())
            });
        line.unwrap_or_default()
    }

    /// Why a child that exited [`protocol::exit::INCURABLE`] stopped: its log's last line.
    fn incurable_reason(&self) -> String {
        match self.last_line() {
            line if line.is_empty() => {
                format!("a file could not be written (see {})", self.log.display())
            }
            line => line,
        }
    }

    /// Schedules a restart with backoff; false when it restarted too often (crash loop).
    fn schedule_restart(&mut self) -> bool {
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

/// How a child ended, as the logs say it: "exited (STATUS)"; a SIGBUS says what it almost
/// always means here — shared memory the process had mapped could not be backed, /dev/shm is
/// full — with /dev/shm's free space.
pub fn describe(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    if status.signal() == Some(libc::SIGBUS) {
        return format!(
            "died of SIGBUS: out of shared memory? {} (a container has 64 MB unless given more, as Docker's --shm-size)",
            shm_space()
        );
    }
    format!("exited ({status})")
}

/// "/dev/shm has X MB free of Y MB".
fn shm_space() -> String {
    match shm_bytes() {
        Some((free, total)) => format!(
            "/dev/shm has {:.1} MB free of {:.1} MB",
            free as f64 / 1e6,
            total as f64 / 1e6
        ),
        None => "/dev/shm could not be read".to_string(),
    }
}

/// /dev/shm's free and total bytes (where iceoryx2 keeps a run's shared memory).
pub fn shm_bytes() -> Option<(u64, u64)> {
    let path = c"/dev/shm";
    // SAFETY: statvfs fills the zeroed struct it is given; the path is a valid C string.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return None;
    }
    let bytes = |blocks: libc::fsblkcnt_t| blocks * st.f_frsize;
    Some((bytes(st.f_bavail), bytes(st.f_blocks)))
}

/// `line` without ANSI colour sequences (ESC [ … m), which tracing writes into log files.
fn without_colours(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // Skip to the sequence's final letter.
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// How to start a child: which binary, its arguments after `--run RUN`, and its log file.
pub struct Launch {
    pub bin: &'static str,
    pub args: Vec<String>,
    pub log: PathBuf,
}

/// A child that exited.
pub struct Exit {
    pub pid: u32,
    /// "was evicted" or "exited (STATUS)".
    pub why: String,
}

/// What to do after a child exits.
pub enum Restart {
    /// Leave it stopped (the run or join is ending).
    Never,
    /// Restart it with backoff; too many within [`CRASH_WINDOW`] give up on it.
    Backoff,
    /// Try again after this long without counting a crash (its seat is still held elsewhere).
    After(Duration),
}

/// The caller's side of the restart loop.
pub trait Policy<K> {
    /// Child `key` exited (already reaped): what next.
    fn exited(&mut self, key: K, exit: &Exit) -> Restart;
    /// How to start `key` again.
    fn relaunch(&self, key: K) -> Launch;
}

/// What one pass of the restart loop did, for the caller to log and count.
pub enum Event<K> {
    /// It exited and restarts after a backoff.
    Restarting { key: K, why: String },
    /// It exited and is tried again later, not counted as a crash.
    Waiting { key: K, after: Duration },
    /// It exited and stays stopped.
    Stopped { key: K, why: String },
    /// It restarted [`MAX_RESTARTS`] times within [`CRASH_WINDOW`]: given up. `said`: the last
    /// line of its log (its own error, as a rule), for the stop line.
    GaveUp { key: K, why: String, said: String },
    /// It exited [`protocol::exit::INCURABLE`]: a restart would meet the same failure, so it is
    /// not restarted. `why` is its own last log line.
    CannotGoOn { key: K, why: String },
    /// A due restart could not spawn it (tried again with backoff unless [`Event::GaveUp`]
    /// follows).
    SpawnFailed { key: K, error: anyhow::Error },
}

/// The children of one supervisor, by key (a run's seats, or join's local actors).
pub struct Supervisor<K> {
    bins: PathBuf,
    run: String,
    token: String,
    children: BTreeMap<K, Slot>,
}

impl<K: Ord + Copy> Supervisor<K> {
    pub fn new(bins: PathBuf, run: &str, token: &str) -> Supervisor<K> {
        Supervisor {
            bins,
            run: run.to_string(),
            token: token.to_string(),
            children: BTreeMap::new(),
        }
    }

    /// Spawns `key` now (keeping its restart history, if it ran before).
    pub fn start(&mut self, key: K, launch: &Launch) -> anyhow::Result<()> {
        let child = spawn_child(
            &self.bins.join(launch.bin),
            &self.run,
            &launch.args,
            &self.token,
            &launch.log,
        )?;
        let slot = self.children.entry(key).or_default();
        slot.set(child);
        slot.log = launch.log.clone();
        Ok(())
    }

    /// `key` could not be started: try again after a backoff; false when it crash-looped and
    /// was given up instead.
    pub fn retry_later(&mut self, key: K) -> bool {
        self.children.entry(key).or_default().schedule_restart()
    }

    /// Rotates every child's log larger than `cap` ([`bound_log`]); errors (a full disk) are
    /// left for the next call.
    pub fn bound_logs(&self, cap: u64) {
        for slot in self.children.values() {
            match bound_log(&slot.log, cap) {
                Ok(true) => tracing::info!(
                    "{} rotated to {}",
                    slot.log.display(),
                    rotated(&slot.log).display()
                ),
                Ok(false) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!("rotating {}: {e}", slot.log.display()),
            }
        }
    }

    /// The child whose live process is `pid`.
    pub fn key_of(&self, pid: u32) -> Option<K> {
        self.slots().find(|(_, s)| s.runs(pid)).map(|(k, _)| k)
    }

    pub fn get(&self, key: K) -> Option<&Slot> {
        self.children.get(&key)
    }

    pub fn get_mut(&mut self, key: K) -> Option<&mut Slot> {
        self.children.get_mut(&key)
    }

    pub fn contains(&self, key: K) -> bool {
        self.children.contains_key(&key)
    }

    pub fn slots(&self) -> impl Iterator<Item = (K, &Slot)> {
        self.children.iter().map(|(&k, s)| (k, s))
    }

    pub fn slots_mut(&mut self) -> impl Iterator<Item = (K, &mut Slot)> {
        self.children.iter_mut().map(|(&k, s)| (k, s))
    }

    pub fn any_alive(&self) -> bool {
        self.children.values().any(Slot::alive)
    }

    /// A child is alive or waits for its restart.
    pub fn any_pending(&self) -> bool {
        self.children
            .values()
            .any(|s| s.alive() || s.restart_at.is_some())
    }

    /// One pass of the restart loop: reap what exited and ask `policy` what next, then respawn
    /// whatever is due (unless `ending`, which cancels due restarts).
    pub fn tick(&mut self, ending: bool, policy: &mut impl Policy<K>) -> Vec<Event<K>> {
        let mut events = Vec::new();
        for (&key, slot) in self.children.iter_mut() {
            let Some(status) = slot.reap() else { continue };
            let why = if slot.evicted {
                "was evicted".to_string()
            } else {
                describe(status)
            };
            let exit = Exit { pid: slot.pid, why };
            let restart = policy.exited(key, &exit);
            if !slot.evicted && status.code() == Some(i32::from(protocol::exit::INCURABLE)) {
                slot.given_up = true;
                slot.restart_at = None;
                let why = slot.incurable_reason();
                events.push(Event::CannotGoOn { key, why });
                continue;
            }
            events.push(match restart {
                Restart::Never => Event::Stopped { key, why: exit.why },
                Restart::After(after) => {
                    slot.restart_at = Some(Instant::now() + after);
                    Event::Waiting { key, after }
                }
                Restart::Backoff if slot.schedule_restart() => {
                    Event::Restarting { key, why: exit.why }
                }
                Restart::Backoff => Event::GaveUp {
                    key,
                    why: exit.why,
                    said: slot.last_line(),
                },
            });
        }
        let now = Instant::now();
        let due: Vec<K> = self
            .children
            .iter_mut()
            .filter(|(_, s)| s.restart_at.is_some_and(|t| now >= t))
            .map(|(&k, s)| {
                s.restart_at = None;
                k
            })
            .collect();
        for key in due.into_iter().filter(|_| !ending) {
            if let Err(error) = self.start(key, &policy.relaunch(key)) {
                let why = format!("could not be started: {error:#}");
                events.push(Event::SpawnFailed { key, error });
                if !self.retry_later(key) {
                    let said = String::new();
                    events.push(Event::GaveUp { key, why, said });
                }
            }
        }
        events
    }

    /// Cancels every restart and sends `signal` to every live child.
    pub fn signal_all(&mut self, signal: i32) {
        for slot in self.children.values_mut() {
            slot.restart_at = None;
            slot.signal(signal);
        }
    }

    /// Stops every child: SIGTERM, up to `grace` to exit, then SIGKILL; all are reaped.
    pub fn stop_all(&mut self, grace: Duration) {
        self.signal_all(libc::SIGTERM);
        let deadline = Instant::now() + grace;
        while self.any_alive() && Instant::now() < deadline {
            for slot in self.children.values_mut() {
                slot.reap();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        for slot in self.children.values_mut() {
            slot.signal(libc::SIGKILL);
            if let Some(mut child) = slot.child.take() {
                let _ = child.wait();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child that exits at once (`false` ignores `--run RUN`), restarted as `policy` says.
    struct Failing {
        restart: fn(usize) -> Restart,
        exits: usize,
        log: PathBuf,
    }

    impl Policy<u32> for Failing {
        fn exited(&mut self, _: u32, exit: &Exit) -> Restart {
            assert!(exit.why.starts_with("exited ("), "{}", exit.why);
            self.exits += 1;
            (self.restart)(self.exits)
        }
        fn relaunch(&self, _: u32) -> Launch {
            Launch {
                bin: "false",
                args: vec![],
                log: self.log.clone(),
            }
        }
    }

    #[test]
    fn a_sigbus_names_shared_memory_and_its_free_space() {
        use std::os::unix::process::ExitStatusExt;
        let why = describe(std::process::ExitStatus::from_raw(libc::SIGBUS));
        assert!(
            why.starts_with("died of SIGBUS: out of shared memory? /dev/shm has "),
            "{why}"
        );
        assert!(why.contains("--shm-size"), "{why}");
        let why = describe(std::process::ExitStatus::from_raw(libc::SIGKILL));
        assert_eq!(why, "exited (signal: 9 (SIGKILL))");
    }

    fn supervisor(test: &str) -> (Supervisor<u32>, Failing) {
        let log = std::env::temp_dir().join(format!("supervise-{test}-{}.log", std::process::id()));
        let mut s = Supervisor::new(PathBuf::from("/usr/bin"), "test", "0");
        let f = Failing {
            restart: |_| Restart::Backoff,
            exits: 0,
            log,
        };
        s.start(0, &f.relaunch(0)).expect("spawn false");
        (s, f)
    }

    /// Ticks until `done` holds of the events so far, or `limit` passes.
    fn tick_until(
        s: &mut Supervisor<u32>,
        p: &mut Failing,
        ending: bool,
        limit: Duration,
        done: impl Fn(&[Event<u32>]) -> bool,
    ) -> Vec<Event<u32>> {
        let start = Instant::now();
        let mut events = Vec::new();
        while !done(&events) && start.elapsed() < limit {
            events.extend(s.tick(ending, p));
            std::thread::sleep(Duration::from_millis(10));
        }
        events
    }

    #[test]
    fn a_crash_loop_is_restarted_with_backoff_then_given_up() {
        let (mut s, mut p) = supervisor("loop");
        let gave_up = |e: &[Event<u32>]| e.iter().any(|e| matches!(e, Event::GaveUp { .. }));
        let events = tick_until(&mut s, &mut p, false, Duration::from_secs(30), gave_up);
        let restarts = events
            .iter()
            .filter(|e| matches!(e, Event::Restarting { .. }))
            .count();
        assert_eq!(restarts, MAX_RESTARTS, "restarts before giving up");
        assert!(gave_up(&events), "never gave up");
        assert!(s.get(0).is_some_and(|slot| slot.given_up && !slot.alive()));
        assert!(!s.any_pending(), "a given-up child is not restarted");
        let _ = std::fs::remove_file(&p.log);
    }

    #[test]
    fn a_wait_is_not_counted_and_ending_cancels_a_due_restart() {
        let (mut s, mut p) = supervisor("wait");
        p.restart = |_| Restart::After(Duration::from_millis(20));
        let many = |e: &[Event<u32>]| e.len() > MAX_RESTARTS + 2;
        let events = tick_until(&mut s, &mut p, false, Duration::from_secs(30), many);
        assert!(many(&events), "{} exits", events.len());
        assert!(
            events.iter().all(|e| matches!(e, Event::Waiting { .. })),
            "waiting never counts as a crash"
        );
        // The next exit waits; a run that is ending never starts it again.
        let pending = |_: &[Event<u32>]| false;
        tick_until(&mut s, &mut p, true, Duration::from_millis(300), pending);
        assert!(!s.any_alive() && !s.any_pending());
        let _ = std::fs::remove_file(&p.log);
    }

    #[test]
    fn a_log_past_its_cap_is_rotated_and_its_writer_goes_on_at_the_start() {
        use std::io::Write;
        let log = std::env::temp_dir().join(format!("rotate-{}.log", std::process::id()));
        let _ = std::fs::remove_file(rotated(&log));
        // As a child holds it: opened for appending.
        let mut child = OpenOptions::new()
            .create(true)
            .truncate(false)
            .append(true)
            .open(&log)
            .expect("log");
        let old = "an old line\n".repeat(300);
        child.write_all(old.as_bytes()).expect("write");
        assert!(!bound_log(&log, 1 << 20).expect("under the cap"));
        assert!(bound_log(&log, 1024).expect("over the cap"));
        assert_eq!(
            std::fs::read_to_string(rotated(&log)).expect("rotated"),
            old
        );
        child.write_all(b"error: the last line\n").expect("write");
        assert_eq!(
            std::fs::read_to_string(&log).expect("log"),
            "error: the last line\n",
            "no hole where the old content was"
        );
        let mut slot = Slot::new();
        slot.log = log.clone();
        assert_eq!(slot.last_line(), "error: the last line");
        std::fs::write(&log, "").expect("empty");
        assert_eq!(slot.last_line(), "an old line", "just after a rotation");
        let _ = std::fs::remove_file(rotated(&log));
        let _ = std::fs::remove_file(&log);
    }

    #[test]
    fn a_log_line_loses_its_colours_and_keeps_its_words() {
        let line =
            "\u{1b}[2m2026-12-25T01:10:25Z\u{1b}[0m \u{1b}[31mERROR\u{1b}[0m learner: no space";
        assert_eq!(
            super::without_colours(line),
            "2026-12-25T01:10:25Z ERROR learner: no space"
        );
    }
}
