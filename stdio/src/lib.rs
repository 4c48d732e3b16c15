//! A process's standard streams, the same in every binary: its log on stderr (tracing, filtered
//! by RUST_LOG) and its results on stdout.

use std::io::Write;

/// Logging to stderr, filtered by RUST_LOG (default info, and warnings only from the Zenoh
/// crates). Call it once, first in `main` (after installing any signal handler). A line that
/// cannot be written (the log's disk is full) is lost, and nothing else: tracing would report it
/// with `eprintln!`, which panics on that same stderr.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .log_internal_errors(false)
        .init();
}

/// Writes `text` and a newline to stderr; one that cannot be written (a full disk, a closed
/// pipe) is lost instead of panicking as `eprintln!` does.
pub fn print_stderr(text: &str) {
    let mut err = std::io::stderr().lock();
    let _ = err
        .write_all(text.as_bytes())
        .and_then(|_| err.write_all(b"\n"))
        .and_then(|_| err.flush());
}

/// Writes `text` to stdout; a closed stdout (`| head`) ends the output quietly instead of
/// panicking as `println!` does.
pub fn print_stdout(text: &str) {
    let mut out = std::io::stdout().lock();
    let _ = out.write_all(text.as_bytes()).and_then(|_| out.flush());
}

/// Log lines for an event that may repeat without bound (refusals of what a peer sends): the
/// first at once, then at most one per `every`, each saying how many were left out since. A
/// flood costs a counter, not a line (and a write) per event.
pub struct Throttle {
    every: std::time::Duration,
    last: Option<std::time::Instant>,
    left_out: u64,
}

impl Throttle {
    pub fn new(every: std::time::Duration) -> Throttle {
        Throttle {
            every,
            last: None,
            left_out: 0,
        }
    }

    /// `Some(n)` when this event is to be logged, `n` being how many were left out before it;
    /// `None` when it is to be left out.
    pub fn admit(&mut self) -> Option<u64> {
        let now = std::time::Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.every)
        {
            self.left_out += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.left_out))
    }
}

/// How a throttled line ends: nothing, or how many like it were left out.
pub fn left_out(n: u64) -> String {
    if n == 0 {
        String::new()
    } else {
        format!(" ({n} more like it since the last such line)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_throttle_admits_the_first_then_one_per_interval_counting_the_rest() {
        let mut t = Throttle::new(std::time::Duration::from_millis(200));
        assert_eq!(t.admit(), Some(0));
        assert_eq!((0..5).filter_map(|_| t.admit()).count(), 0);
        std::thread::sleep(std::time::Duration::from_millis(250));
        assert_eq!(t.admit(), Some(5));
        assert_eq!(t.admit(), None);
        assert_eq!(left_out(0), "");
        assert_eq!(left_out(3), " (3 more like it since the last such line)");
    }
}
