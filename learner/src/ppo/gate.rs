//! The KL early-stop's seam: after each epoch the learner reports, and a gate (a [`KlLimit`] in
//! one process, the orchestrator in a distributed run) answers whether another epoch runs.

/// What the learner reports after each epoch; the gate answers whether to run another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochReport {
    /// 0-based iteration (the version of the policy that collected the rollout).
    pub iteration: u64,
    /// 1-based epoch just finished.
    pub epoch: usize,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

/// Decides after each epoch whether the iteration's epochs go on. In one process this is a
/// [`KlLimit`]; in the distributed runtime the orchestrator answers.
pub trait EpochGate {
    fn keep_going(&mut self, report: &EpochReport) -> bool;
}

/// Stops once approx_kl exceeds the limit (`max_kl_divergence`).
#[derive(Debug, Clone, Copy)]
pub struct KlLimit(pub f64);

impl KlLimit {
    /// The KL rule: another epoch may run while the approximate KL is at most the limit.
    pub fn allows(&self, approx_kl: f64) -> bool {
        approx_kl <= self.0
    }
}

impl EpochGate for KlLimit {
    fn keep_going(&mut self, report: &EpochReport) -> bool {
        self.allows(report.approx_kl)
    }
}
