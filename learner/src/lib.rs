//! The learner. Its PPO update (networks, advantages, clipped epochs, Adam) is the next piece of
//! work; until it exists the binary says so instead of pretending to train.
