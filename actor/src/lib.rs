//! The actor: owns one MuJoCo environment. Today it holds the Gymnasium-v5 tasks ([`task`]) and the
//! `actor step` / `actor bench` tools ([`cli`]); the distributed rollout loop arrives with the runtime.

pub mod cli;
pub mod task;
