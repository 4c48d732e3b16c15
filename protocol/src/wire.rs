//! What crosses between processes: service names, the `#[repr(C)]` headers of the float topics
//! (trajectory chunks, weights) and the bincode control messages.
//!
//! Float payloads are `[f32]` slices in shared memory whose layout the header fully determines
//! ([`ChunkLayout`], [`WeightsLayout`]); they are never serialized.

#[cfg(feature = "iceoryx2")]
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use crate::PROTOCOL_VERSION;

/// Identifies this build's wire contract: the protocol version, the package version and the sizes
/// of the headers. Two processes with different ids refuse each other.
pub fn build_id() -> u64 {
    let text = format!(
        "{PROTOCOL_VERSION}/{}/{}/{}",
        env!("CARGO_PKG_VERSION"),
        std::mem::size_of::<ChunkHeader>(),
        std::mem::size_of::<WeightsHeader>()
    );
    fnv1a(text.as_bytes())
}

/// FNV-1a, 64 bit: a stable fingerprint (not a security measure).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// A fresh, non-zero id for one process start of `role` (an actor or learner instance): a header's
/// default 0 never matches a live process.
pub fn instance_id(role: &str) -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    fnv1a(format!("{role}/{nanos}/{}", std::process::id()).as_bytes()) | 1
}

/// Service names of run `run` (an id of `[A-Za-z0-9_-]`, checked by [`valid_run_id`]).
pub mod services {
    /// Trajectory chunks, actors → learner (pub/sub `[f32]` + [`super::ChunkHeader`]).
    pub fn chunks(run: &str) -> String {
        format!("ppo/{run}/chunks")
    }
    /// Policy snapshots, learner → actors (pub/sub `[f32]` + [`super::WeightsHeader`], history 1).
    pub fn weights(run: &str) -> String {
        format!("ppo/{run}/weights")
    }
    /// Requests to the orchestrator (request/response of bincode [`super::Request`] /
    /// [`super::Response`]).
    pub fn control(run: &str) -> String {
        format!("ppo/{run}/control")
    }
    /// Wakes the learner: a chunk or a control response is waiting.
    pub fn learner_wake(run: &str) -> String {
        format!("ppo/{run}/wake/learner")
    }
    /// Wakes actors and other clients: new weights or a control response.
    pub fn actor_wake(run: &str) -> String {
        format!("ppo/{run}/wake/actors")
    }
    /// Wakes the orchestrator: a control request is waiting.
    pub fn orchestrator_wake(run: &str) -> String {
        format!("ppo/{run}/wake/orchestrator")
    }
}

/// A run id is 1–64 characters of letters, digits, `-` and `_` (it becomes part of file names).
pub fn valid_run_id(run: &str) -> bool {
    !run.is_empty()
        && run.len() <= 64
        && run
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Header of one trajectory chunk. The payload is laid out as [`ChunkLayout`] says.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "iceoryx2",
    derive(ZeroCopySend),
    type_name("ppo::ChunkHeader")
)]
#[repr(C)]
pub struct ChunkHeader {
    pub protocol_version: u32,
    pub actor: u32,
    pub build_id: u64,
    /// [`crate::config`]-independent fingerprint of the policy layout the chunk was collected with.
    pub layout_hash: u64,
    /// Random per actor process start: tells a restarted actor's chunks from its predecessor's.
    pub actor_instance: u64,
    /// The learner process whose weights were used, and their version.
    pub learner_instance: u64,
    pub policy_version: u64,
    /// 0, 1, 2, … per actor instance.
    pub seq: u64,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub steps: u32,
    pub truncations: u32,
    pub episodes: u32,
    pub _reserved: u32,
    /// The collection round (iteration) this chunk belongs to.
    pub round: u64,
    /// Where the actor's time went since its previous chunk, in nanoseconds: stepping the
    /// physics, the policy (forward pass and sampling), publishing the previous chunk, and
    /// waiting for weights. Informational: metrics.csv sums them per iteration.
    pub physics_ns: u64,
    pub inference_ns: u64,
    pub publish_ns: u64,
    pub wait_ns: u64,
}

/// Offsets of a chunk's arrays in its `[f32]` payload, in this order: obs (steps × obs_dim),
/// actions (steps × act_dim), log_probs, rewards, terminated (0/1), truncated (0/1) (steps each),
/// final_obs (truncations × obs_dim), next_obs (obs_dim), episode_returns, episode_lengths
/// (episodes each).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkLayout {
    pub obs: usize,
    pub actions: usize,
    pub log_probs: usize,
    pub rewards: usize,
    pub terminated: usize,
    pub truncated: usize,
    pub final_obs: usize,
    pub next_obs: usize,
    pub episode_returns: usize,
    pub episode_lengths: usize,
    pub len: usize,
}

impl ChunkLayout {
    /// The payload length a header claims, or `None` when it does not fit in memory (a header
    /// from the network may claim anything; [`ChunkLayout::of`] expects sane counts).
    pub fn checked_len(h: &ChunkHeader) -> Option<usize> {
        let (t, o, a) = (h.steps as u128, h.obs_dim as u128, h.act_dim as u128);
        let len = t * (o + a + 4) + h.truncations as u128 * o + o + 2 * h.episodes as u128;
        usize::try_from(len)
            .ok()
            .filter(|&n| n <= isize::MAX as usize / 4)
    }

    pub fn of(h: &ChunkHeader) -> ChunkLayout {
        let (t, o, a) = (h.steps as usize, h.obs_dim as usize, h.act_dim as usize);
        let obs = 0;
        let actions = obs + t * o;
        let log_probs = actions + t * a;
        let rewards = log_probs + t;
        let terminated = rewards + t;
        let truncated = terminated + t;
        let final_obs = truncated + t;
        let next_obs = final_obs + h.truncations as usize * o;
        let episode_returns = next_obs + o;
        let episode_lengths = episode_returns + h.episodes as usize;
        let len = episode_lengths + h.episodes as usize;
        ChunkLayout {
            obs,
            actions,
            log_probs,
            rewards,
            terminated,
            truncated,
            final_obs,
            next_obs,
            episode_returns,
            episode_lengths,
            len,
        }
    }
}

/// Header of a policy snapshot. Payload: params (param_count), obs mean (obs_dim), obs 1/std
/// (obs_dim).
#[derive(Debug, Default, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "iceoryx2",
    derive(ZeroCopySend),
    type_name("ppo::WeightsHeader")
)]
#[repr(C)]
pub struct WeightsHeader {
    pub protocol_version: u32,
    /// 1 = tanh, 2 = ReLU.
    pub activation: u32,
    pub build_id: u64,
    pub layout_hash: u64,
    /// Random per learner process start; versions restart from a checkpoint with a new instance.
    pub learner_instance: u64,
    pub policy_version: u64,
    /// Steps each actor collects with this version before waiting for the next (synchronous mode);
    /// 0 = collect continuously (max_policy_lag > 0).
    pub steps_per_actor: u64,
    pub param_count: u64,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// 1 when observations are normalized.
    pub normalize_obs: u32,
    pub _reserved: u32,
    /// The collection round (iteration) actors collect for with this snapshot.
    pub round: u64,
}

impl WeightsHeader {
    pub fn payload_len(&self) -> usize {
        self.param_count as usize + 2 * self.obs_dim as usize
    }
}

/// Who is saying hello.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Role {
    Learner,
    /// `index: None` asks the orchestrator for a free index (an actor started by hand).
    Actor {
        index: Option<u32>,
    },
    /// `orchestrator attach`.
    Attacher,
    /// The evaluation process (`eval_every`): scores the learner's policies, never trains.
    Evaluator,
}

/// The figures of one PPO update that are metrics.csv columns, in their column order. Losses are
/// means over the minibatches of the last epoch run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateFigures {
    /// Approximate KL of the last epoch run, over the whole rollout.
    pub approx_kl: f64,
    pub epochs_run: u32,
    pub clip_frac: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub lr: f64,
    /// Mean policy std during the collected rollout.
    pub std: f64,
}

/// What one PPO update returns: its figures, and what the run's summary counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub figures: UpdateFigures,
    /// The gate stopped the epochs before n_updates_per_iteration.
    pub kl_early_stop: bool,
    /// Minibatch steps skipped because the loss or gradient was not finite.
    pub skipped_steps: u32,
}

/// Figures of one iteration the learner reports; the orchestrator writes them to metrics.csv.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    pub iteration: u64,
    pub global_step: u64,
    pub episode_returns: Vec<f64>,
    pub episode_lengths: Vec<u32>,
    pub update: UpdateStats,
    /// Chunks used, chunks dropped as too old, chunks refused as invalid, and per actor index the
    /// chunks used.
    pub chunks_received: u64,
    pub chunks_stale: u64,
    pub chunks_invalid: u64,
    pub chunks_per_actor: Vec<(u32, u64)>,
    /// Largest (learner version − chunk version) among the chunks used.
    pub policy_lag: u64,
    pub steps_collected: u64,
    /// Seconds the update took and the whole iteration took.
    pub update_s: f64,
    pub iteration_s: f64,
    /// Actor seconds behind the chunks used, summed over actors (see [`ChunkHeader`]).
    pub actor_time: ActorTime,
}

/// One evaluation of the policy of an iteration: deterministic episodes on the evaluator's seeds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub iteration: u64,
    pub global_step: u64,
    pub episodes: u32,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
}

/// Seconds of actor time, by what it was spent on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorTime {
    pub physics_s: f64,
    pub inference_s: f64,
    pub publish_s: f64,
    pub wait_s: f64,
}

impl ActorTime {
    /// Adds one chunk's figures.
    pub fn add(&mut self, h: &ChunkHeader) {
        self.physics_s += h.physics_ns as f64 * 1e-9;
        self.inference_s += h.inference_ns as f64 * 1e-9;
        self.publish_s += h.publish_ns as f64 * 1e-9;
        self.wait_s += h.wait_ns as f64 * 1e-9;
    }
}

/// Requests to the orchestrator's control service. Every request but Hello and Attach names the
/// member instance it comes from; the orchestrator answers one that is not a member with
/// [`Response::Evicted`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// Joining the run: the run token (from the run dir, never on a command line), the role and
    /// this process start's instance id.
    Hello {
        protocol_version: u32,
        build_id: u64,
        token: String,
        role: Role,
        instance: u64,
        pid: u32,
        /// The host the process runs on, when it is not the orchestrator's (`orchestrator join`
        /// fills it in for the actors it bridges).
        host: Option<String>,
    },
    /// A sign of life; the answer renews the lease.
    Heartbeat { instance: u64 },
    /// After each epoch: may the learner run another?
    Epoch {
        instance: u64,
        iteration: u64,
        epoch: u32,
        approx_kl: f64,
        clip_frac: f64,
    },
    /// After each iteration (and its checkpoint, when due).
    Iteration {
        instance: u64,
        report: IterationReport,
    },
    /// The learner reached total_timesteps, or was told to stop, and wrote its final model and
    /// checkpoint.
    Finished { instance: u64, global_step: u64 },
    /// Add actors to the run, supervised by the running orchestrator.
    Attach { token: String, actors: u32 },
    /// The evaluator scored the policy of an iteration.
    Evaluation { instance: u64, report: EvalReport },
    /// Member `instance` stopped in order (an actor on another host, whose exit the orchestrator
    /// cannot see): its seat is free at once instead of at its lease's end.
    Leave { instance: u64 },
}

impl Request {
    /// Why another host may not send this request, or `None` if it may. Other hosts run actors
    /// only, through `orchestrator join`, which names its host in every Hello (its own, as an
    /// attacher, fetches the run's spec and takes no seat): the learner, the evaluator, adding
    /// actors and the learner's reports are the learner host's own, so a peer holding the
    /// credentials can take a free actor seat and nothing more.
    pub fn refused_from_another_host(&self) -> Option<&'static str> {
        match self {
            Request::Hello { host: None, .. } => Some("a Hello from another host names no host"),
            Request::Hello {
                role: Role::Actor { .. } | Role::Attacher,
                ..
            }
            | Request::Heartbeat { .. }
            | Request::Leave { .. } => None,
            Request::Hello { .. } => Some("only actors join from another host"),
            Request::Attach { .. } => Some("actors are added on the learner's host only"),
            Request::Epoch { .. }
            | Request::Iteration { .. }
            | Request::Finished { .. }
            | Request::Evaluation { .. } => {
                Some("the learner's and the evaluator's reports come from the learner's host only")
            }
        }
    }

    /// This process's Hello: this build, its pid, and `instance` (from [`instance_id`]). `host`
    /// names the host of a process that is not on the orchestrator's.
    pub fn hello(token: String, role: Role, instance: u64, host: Option<String>) -> Request {
        Request::Hello {
            protocol_version: crate::PROTOCOL_VERSION,
            build_id: build_id(),
            token,
            role,
            instance,
            pid: std::process::id(),
            host,
        }
    }
}

/// A live actor as the orchestrator's membership has it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Member {
    pub index: u32,
    pub instance: u64,
}

/// The run as every process needs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    pub run: String,
    pub run_dir: String,
    /// The resolved configuration as TOML (`PpoConfig::to_toml`).
    pub config_toml: String,
    /// The task's observation and action sizes.
    pub obs_dim: u32,
    pub act_dim: u32,
    /// Folder with the model files, when the orchestrator was given one.
    pub assets: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Response {
    /// Hello accepted; for an actor, its index; the actors the run has now. `generation`: how
    /// often this orchestrator welcomed the seat before (restarts); `iteration`: the iterations
    /// the run had recorded then. Both 0 for the actors and learner a fresh run starts with; a
    /// restarted or resumed process folds them into its seeds.
    Welcome {
        spec: RunSpec,
        actor_index: Option<u32>,
        actors: u32,
        generation: u32,
        iteration: u64,
    },
    Refused {
        reason: String,
    },
    /// Answer to Epoch.
    Continue(bool),
    /// Answer to Iteration: actors alive now (the next quota is split among them) and whether the
    /// run is stopping (the learner then writes its final checkpoint and exits).
    Ack {
        actors: u32,
        stop: bool,
    },
    Attached {
        indices: Vec<u32>,
    },
    /// Answer to Heartbeat: the lease is renewed; for the learner, the live actors (in index
    /// order; empty for everyone else); whether the run is stopping.
    Lease {
        members: Vec<Member>,
        stop: bool,
    },
    /// The instance is not (or no longer) a member: its lease ran out, or another holds its role.
    /// It must stop without writing anything the run owns.
    Evicted {
        reason: String,
    },
}

/// bincode with the standard configuration (control messages only).
pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    bincode::serde::encode_to_vec(value, bincode::config::standard())
        .expect("control messages encode")
}

/// The most a decoded control message may hold: far above any real one (a Welcome's config, an
/// iteration's list of episodes), far below what a forged length prefix would otherwise make the
/// receiver allocate (bincode reserves a string's or list's claimed length before reading it).
pub const CONTROL_LIMIT: usize = 4 << 20;

/// Decodes a control message; `None` for bytes that are not one (a peer of another build, or a
/// message claiming more than [`CONTROL_LIMIT`]).
pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Option<T> {
    let config = bincode::config::standard().with_limit::<CONTROL_LIMIT>();
    bincode::serde::decode_from_slice(bytes, config)
        .ok()
        .map(|(v, _)| v)
}

#[cfg(test)]
mod tests {
    use super::{Request, Response, Role, decode, encode};

    #[test]
    fn another_host_may_send_only_an_actors_and_joins_requests() {
        let hello = |role: Role, host: Option<&str>| Request::Hello {
            protocol_version: 0,
            build_id: 0,
            token: String::new(),
            role,
            instance: 1,
            pid: 1,
            host: host.map(str::to_string),
        };
        let (h, actor) = (Some("b"), Role::Actor { index: Some(3) });
        let allowed = [
            hello(actor.clone(), h),
            hello(Role::Actor { index: None }, h),
            hello(Role::Attacher, h),
            Request::Heartbeat { instance: 1 },
            Request::Leave { instance: 1 },
        ];
        assert!(
            allowed
                .iter()
                .all(|r| r.refused_from_another_host().is_none())
        );
        let refused = [
            hello(actor, None),
            hello(Role::Learner, h),
            hello(Role::Evaluator, h),
            Request::Attach {
                token: String::new(),
                actors: 1,
            },
            Request::Finished {
                instance: 1,
                global_step: 0,
            },
        ];
        assert!(
            refused
                .iter()
                .all(|r| r.refused_from_another_host().is_some())
        );
    }

    /// Found by tests/tests/fuzz.rs: a length prefix claiming gigabytes made the decoder reserve
    /// them (648 MB for a 343-byte message), or panic with a capacity overflow.
    #[test]
    fn a_forged_length_is_refused_without_reserving_it() {
        let real = encode(&Response::Refused {
            reason: "no".into(),
        });
        assert_eq!(
            decode::<Response>(&real),
            Some(Response::Refused {
                reason: "no".into()
            })
        );
        // The variant, then bincode's varint marker for a u32 (252) or u64 (253) length.
        let u32_len = [&real[..1], &[252, 0x00, 0x5e, 0xd0, 0xb2], b"no"].concat();
        let u64_len = [&real[..1], &[253], &u64::MAX.to_le_bytes()[..], b"no"].concat();
        assert_eq!(decode::<Response>(&u32_len), None);
        assert_eq!(decode::<Response>(&u64_len), None);
    }
}
