//! Wire contract between the actor, learner and orchestrator processes: the run configuration
//! every process reads ([`config`]), and the service names, `#[repr(C)]` headers and control
//! messages of the topics between them ([`wire`]), the run directory's layout ([`run_dir`]), a task's bundle of files ([`task_bundle`]) and a
//! release's layout ([`install`]).

pub mod config;
pub mod exit;
pub mod file;
pub mod install;
pub mod run_dir;
pub mod task_bundle;
pub mod token;
pub mod wire;

/// Bumped on any change to a wire type or service name, or to the configuration's keys (the
/// Welcome carries the run's config.toml, which a peer without a key would refuse); processes of
/// different versions refuse to talk. 8: learner_threads. 9: the task bundle's manifest carries
/// the edited model's hash. 10: lr_schedule "adaptive", target_kl, max_wall_s, score_thresholds,
/// obs_norm_window.
pub const PROTOCOL_VERSION: u32 = 10;

/// What every binary's `--version` prints after its name: the release, the commit it was built
/// from (the binary's build script gives it) and the protocol version, which decides who can
/// talk to whom: `0.1.0 (commit 1a2b3c4d5e6f, protocol 10)`.
pub fn long_version(commit: &'static str) -> &'static str {
    let text = format!(
        "{} (commit {commit}, protocol {PROTOCOL_VERSION})",
        env!("CARGO_PKG_VERSION")
    );
    Box::leak(text.into_boxed_str())
}
