//! The policy as both the actor and the learner read it: the flat parameter layout of the policy
//! and value networks ([`layout`]), their batched forward pass ([`mlp`]), the diagonal Gaussian
//! ([`gaussian`]), observation normalization ([`normalizer`]), the rollout the actor hands the
//! learner ([`rollout`]) and the snapshot the learner publishes ([`snapshot`]). Gradients are the
//! learner's business; nothing here computes them.

pub mod export;
pub mod gaussian;
pub mod layout;
pub mod linalg;
pub mod mlp;
pub mod normalizer;
pub mod onnx;
pub mod rollout;
pub mod simd;
pub mod snapshot;

pub use layout::PolicyLayout;
pub use mlp::Activation;
pub use snapshot::PolicySnapshot;
