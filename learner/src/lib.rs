//! The learner: turns rollouts into a new policy. [`ppo`] holds the update (read it top to
//! bottom); [`advantage`], [`adam`], [`backward`] and [`reward_scale`] are its parts; [`bench`]
//! measures it.

pub mod adam;
pub mod advantage;
pub mod backward;
pub mod bench;
pub mod checkpoint;
pub mod crew;
pub mod ppo;
pub mod process;
pub mod reward_scale;

pub use ppo::{Behaviour, EpochGate, EpochReport, KlLimit, Learner, Threads, UpdateStats};
