//! An update's epochs: [`plan`] holds what every strategy shares and the seam
//! ([`plan::EpochStrategy`]); [`threads`] picks the strategy `learner_threads` asks for:
//! [`one_thread`], [`two_threads`] or [`data_parallel`] (whose shared parameters are the unsafe
//! part, in [`shared`]).

pub(super) mod data_parallel;
pub(super) mod one_thread;
pub(super) mod plan;
mod shared;
pub(super) mod threads;
pub(super) mod two_threads;
