//! The actor: owns one MuJoCo environment. It holds the Gymnasium-v5 tasks ([`task`]), rollout
//! collection with a policy snapshot ([`rollout`]), the actor process of a run ([`process`]),
//! deterministic evaluation and the run's evaluator process ([`evaluate`]) and the
//! `actor step` / `actor bench` tools ([`cli`]).

pub mod cli;
pub mod evaluate;
pub mod process;
pub mod rollout;
pub mod task;
