//! The orchestrator. Training runs (`orchestrator up`) arrive with the PPO core and the distributed
//! runtime; until then the binary says so instead of pretending to train.
