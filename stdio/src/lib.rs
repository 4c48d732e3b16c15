//! A process's standard streams, the same in every binary: its log on stderr (tracing, filtered
//! by RUST_LOG) and its results on stdout.

use std::io::Write;

/// Logging to stderr, filtered by RUST_LOG (default info, and warnings only from the Zenoh
/// crates). Call it once, first in `main` (after installing any signal handler).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Writes `text` to stdout; a closed stdout (`| head`) ends the output quietly instead of
/// panicking as `println!` does.
pub fn print_stdout(text: &str) {
    let mut out = std::io::stdout().lock();
    let _ = out.write_all(text.as_bytes()).and_then(|_| out.flush());
}
