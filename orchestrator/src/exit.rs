//! How the orchestrator's commands end: every failure carries the exit code docs/USAGE.md documents
//! (its "Exit codes"): 2 for usage, configuration and refusals (nothing was started or written),
//! 1 for an error or an incomplete run, 3 for a run that failed and cannot go on.
//!
//! A leaf: every command module may use it; it uses none of them.

/// An error with its exit code.
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

/// Bad arguments or configuration, or a refusal: exit 2.
pub fn usage(error: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 2,
        error: error.into(),
    }
}

/// An error while working, or a run stopped before completing: exit 1.
pub fn error(error: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 1,
        error: error.into(),
    }
}

/// The run (or this host's part of it) failed and cannot go on: exit 3.
pub fn failed(error: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 3,
        error: error.into(),
    }
}
