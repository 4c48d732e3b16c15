//! The float topics' contents, apart from how they move: a chunk is a [`ChunkHeader`] and an
//! `[f32]` payload laid out as [`ChunkLayout`] says; weights are a [`WeightsHeader`] and params,
//! obs mean, obs 1/std. Encoding writes into a payload slice (a loaned sample, or a buffer a
//! network backend sends); decoding checks everything a buggy or hostile peer could get wrong
//! before any of it is used. No transport in here.

use std::mem::MaybeUninit;

use policy::layout::{PolicyLayout, Widths};
use policy::mlp::Activation;
use policy::normalizer::ObsStats;
use policy::rollout::{Flags, Rollout, Steps};
use policy::snapshot::PolicySnapshot;
use protocol::PROTOCOL_VERSION;
use protocol::wire::{ChunkHeader, ChunkLayout, WeightsHeader, build_id};

/// The policy layout every process of a run derives from its configuration and the task's
/// dimensions.
pub fn run_layout(
    config: &protocol::config::PpoConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<PolicyLayout, String> {
    let activation = if config.tanh_acts {
        Activation::Tanh
    } else {
        Activation::Relu
    };
    Ok(PolicyLayout {
        policy_hidden: Widths::new(&config.policy_hidden)
            .map_err(|e| format!("policy_hidden: {e}"))?,
        value_hidden: Widths::new(&config.value_hidden)
            .map_err(|e| format!("value_hidden: {e}"))?,
        ..PolicyLayout::new(obs_dim, act_dim, activation)
    })
}

/// What a received chunk must agree with: the run's policy layout and chunk length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkRules {
    pub layout: PolicyLayout,
    /// `chunk_len`: no chunk holds more steps.
    pub max_steps: usize,
}

/// Where a received chunk's floats are: still in the shared-memory sample they arrived in (held
/// until the chunk is dropped), or an owned copy.
pub trait ChunkPayload {
    fn floats(&self) -> &[f32];
}

impl ChunkPayload for Vec<f32> {
    fn floats(&self) -> &[f32] {
        self
    }
}

/// A chunk that passed every check of [`check_chunk`], read in place: the learner builds its
/// batch from these without another copy.
pub struct ReceivedChunk {
    pub header: ChunkHeader,
    /// The reward-scaling stream it continues: its actor index unless the learner assigns
    /// another (a restarted actor's stream is a new one).
    pub stream: u32,
    layout: ChunkLayout,
    payload: Box<dyn ChunkPayload>,
}

impl std::fmt::Debug for ReceivedChunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReceivedChunk")
            .field("header", &self.header)
            .field("stream", &self.stream)
            .finish_non_exhaustive()
    }
}

impl ReceivedChunk {
    /// `payload` must have passed [`check_chunk`] with header `h`.
    fn checked(h: &ChunkHeader, payload: Box<dyn ChunkPayload>) -> ReceivedChunk {
        ReceivedChunk {
            header: *h,
            stream: h.actor,
            layout: ChunkLayout::of(h),
            payload,
        }
    }

    /// `r` as a chunk with `header`'s routing fields, as a local peer would have sent it (tests,
    /// benchmarks: no checks).
    pub fn of_rollout(r: &Rollout, header: ChunkHeader) -> ReceivedChunk {
        let (h, payload) = encode_chunk(r, header);
        let mut c = ReceivedChunk::checked(&h, Box::new(payload));
        c.stream = r.actor;
        c
    }

    /// Its steps.
    pub fn len(&self) -> usize {
        self.header.steps as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Its steps, borrowed from the payload.
    pub fn steps(&self) -> Steps<'_> {
        let (p, l) = (self.payload.floats(), &self.layout);
        Steps {
            obs_dim: self.header.obs_dim as usize,
            act_dim: self.header.act_dim as usize,
            obs: &p[l.obs..l.actions],
            actions: &p[l.actions..l.log_probs],
            log_probs: &p[l.log_probs..l.rewards],
            rewards: &p[l.rewards..l.terminated],
            terminated: Flags::Floats(&p[l.terminated..l.truncated]),
            truncated: Flags::Floats(&p[l.truncated..l.final_obs]),
            final_obs: &p[l.final_obs..l.next_obs],
            next_obs: &p[l.next_obs..l.episode_returns],
        }
    }

    /// Return and length of the episodes that finished inside it, in step order.
    pub fn episodes(&self) -> impl Iterator<Item = (f64, u32)> + '_ {
        let (p, l) = (self.payload.floats(), &self.layout);
        let returns = &p[l.episode_returns..l.episode_lengths];
        let lengths = &p[l.episode_lengths..l.len];
        returns
            .iter()
            .zip(lengths)
            .map(|(&r, &n)| (r as f64, n as u32))
    }

    /// An owned copy, as the actor had it (tests, tools).
    pub fn to_rollout(&self) -> Rollout {
        let s = self.steps();
        let (episode_returns, episode_lengths) = self.episodes().unzip();
        Rollout {
            actor: self.stream,
            policy_version: self.header.policy_version,
            obs_dim: s.obs_dim,
            act_dim: s.act_dim,
            obs: s.obs.to_vec(),
            actions: s.actions.to_vec(),
            log_probs: s.log_probs.to_vec(),
            rewards: s.rewards.to_vec(),
            terminated: s.terminated.to_vec(),
            truncated: s.truncated.to_vec(),
            final_obs: s.final_obs.to_vec(),
            next_obs: s.next_obs.to_vec(),
            episode_returns,
            episode_lengths,
        }
    }
}

/// Why a chunk was not accepted.
#[derive(Debug, Clone, PartialEq)]
pub enum ChunkRejection {
    /// Another protocol version or build.
    Incompatible(String),
    /// Dimensions, layout, counts or payload length do not match the run or each other.
    Malformed(String),
    /// A NaN or infinity in the payload.
    NonFinite(String),
}

impl std::fmt::Display for ChunkRejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ChunkRejection::Incompatible(why) => write!(f, "incompatible peer: {why}"),
            ChunkRejection::Malformed(why) => write!(f, "malformed: {why}"),
            ChunkRejection::NonFinite(why) => write!(f, "not finite: {why}"),
        }
    }
}

/// Checks a peer's header fields against ours; the message names the first difference.
pub fn check_peer(protocol_version: u32, peer_build: u64) -> Result<(), String> {
    if protocol_version != PROTOCOL_VERSION {
        return Err(format!(
            "protocol version {protocol_version}, ours is {PROTOCOL_VERSION}"
        ));
    }
    if peer_build != build_id() {
        return Err(format!(
            "build {peer_build:016x}, ours is {:016x}",
            build_id()
        ));
    }
    Ok(())
}

/// Where the first NaN or infinity is. The common case (none) is one branch-free pass over the
/// exponent bits, which vectorizes; only a bad payload is searched element by element.
fn first_non_finite(values: &[f32]) -> Option<usize> {
    const EXPONENT: u32 = 0x7f80_0000;
    let any = values
        .iter()
        .fold(false, |bad, x| bad | (x.to_bits() & EXPONENT == EXPONENT));
    if any {
        values.iter().position(|x| !x.is_finite())
    } else {
        None
    }
}

/// `header` with the fields that describe `r` filled in (version, build, dims, counts).
pub fn chunk_header(r: &Rollout, mut header: ChunkHeader) -> ChunkHeader {
    header.protocol_version = PROTOCOL_VERSION;
    header.build_id = build_id();
    header.obs_dim = r.obs_dim as u32;
    header.act_dim = r.act_dim as u32;
    header.steps = r.len() as u32;
    header.truncations = r.truncated.iter().filter(|&&x| x).count() as u32;
    header.episodes = r.episode_returns.len() as u32;
    header
}

/// Writes `values` into `dst`; they must be exactly as many (a rollout's arrays agree with the
/// header computed from them).
fn fill(dst: &mut [MaybeUninit<f32>], values: impl ExactSizeIterator<Item = f32>) {
    assert_eq!(dst.len(), values.len(), "chunk segment length");
    for (d, v) in dst.iter_mut().zip(values) {
        d.write(v);
    }
}

/// Writes `r` into `payload`, which is `ChunkLayout::of(h).len` long for `h = chunk_header(r, _)`.
/// Every element is written (segment by segment: plain copies, which vectorize).
pub fn write_chunk(r: &Rollout, l: &ChunkLayout, payload: &mut [MaybeUninit<f32>]) {
    assert_eq!(payload.len(), l.len, "chunk payload length");
    let flag = |b: &bool| if *b { 1.0 } else { 0.0 };
    fill(&mut payload[l.obs..l.actions], r.obs.iter().copied());
    fill(
        &mut payload[l.actions..l.log_probs],
        r.actions.iter().copied(),
    );
    fill(
        &mut payload[l.log_probs..l.rewards],
        r.log_probs.iter().copied(),
    );
    fill(
        &mut payload[l.rewards..l.terminated],
        r.rewards.iter().copied(),
    );
    fill(
        &mut payload[l.terminated..l.truncated],
        r.terminated.iter().map(flag),
    );
    fill(
        &mut payload[l.truncated..l.final_obs],
        r.truncated.iter().map(flag),
    );
    fill(
        &mut payload[l.final_obs..l.next_obs],
        r.final_obs.iter().copied(),
    );
    fill(
        &mut payload[l.next_obs..l.episode_returns],
        r.next_obs.iter().copied(),
    );
    fill(
        &mut payload[l.episode_returns..l.episode_lengths],
        r.episode_returns.iter().map(|&x| x as f32),
    );
    fill(
        &mut payload[l.episode_lengths..l.len],
        r.episode_lengths.iter().map(|&n| n as f32),
    );
}

/// An owned payload of `len` floats filled by `write`, one of this module's writers, which
/// write every element (they check the lengths).
fn owned(len: usize, write: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut payload = vec![MaybeUninit::<f32>::uninit(); len];
    write(&mut payload);
    // SAFETY: the writers of this module write every element of the slice they are given.
    payload
        .into_iter()
        .map(|x| unsafe { x.assume_init() })
        .collect()
}

/// `r` as a header and an owned payload (tests; backends that send a buffer).
pub fn encode_chunk(r: &Rollout, header: ChunkHeader) -> (ChunkHeader, Vec<f32>) {
    let h = chunk_header(r, header);
    let l = ChunkLayout::of(&h);
    (h, owned(l.len, |p| write_chunk(r, &l, p)))
}

/// Checks a received chunk completely, then takes it in as an owned copy (a sample that must be
/// released at once, tests).
pub fn decode_chunk(
    h: &ChunkHeader,
    payload: &[f32],
    rules: &ChunkRules,
) -> Result<ReceivedChunk, ChunkRejection> {
    check_chunk(h, payload, rules)?;
    Ok(ReceivedChunk::checked(h, Box::new(payload.to_vec())))
}

/// Checks a received chunk completely, then takes it in where it is: `payload` (a held sample)
/// is read in place from then on.
pub fn accept_chunk(
    h: &ChunkHeader,
    payload: Box<dyn ChunkPayload>,
    rules: &ChunkRules,
) -> Result<ReceivedChunk, ChunkRejection> {
    check_chunk(h, payload.floats(), rules)?;
    Ok(ReceivedChunk::checked(h, payload))
}

/// Everything a buggy or hostile peer could get wrong in a chunk, checked before any of it is
/// used: version and build, dimensions, counts, payload length, finiteness, flags, episode
/// lengths.
pub fn check_chunk(
    h: &ChunkHeader,
    payload: &[f32],
    rules: &ChunkRules,
) -> Result<(), ChunkRejection> {
    use ChunkRejection::{Malformed, NonFinite};
    check_peer(h.protocol_version, h.build_id).map_err(ChunkRejection::Incompatible)?;
    let layout = &rules.layout;
    if h.layout_hash != layout.layout_hash()
        || h.obs_dim as usize != layout.obs_dim
        || h.act_dim as usize != layout.act_dim
    {
        return Err(Malformed(format!(
            "dims {}×{} / layout {:016x}, the run's are {}×{} / {:016x}",
            h.obs_dim,
            h.act_dim,
            h.layout_hash,
            layout.obs_dim,
            layout.act_dim,
            layout.layout_hash()
        )));
    }
    let t = h.steps as usize;
    if t == 0 || t > rules.max_steps {
        return Err(Malformed(format!(
            "{t} steps, a chunk holds 1 to {} (chunk_len)",
            rules.max_steps
        )));
    }
    if h.truncations > h.steps || h.episodes > h.steps {
        return Err(Malformed(format!(
            "{} truncations and {} episodes in {t} steps",
            h.truncations, h.episodes
        )));
    }
    let l = ChunkLayout::of(h);
    if payload.len() != l.len {
        return Err(Malformed(format!(
            "payload of {} floats, header says {}",
            payload.len(),
            l.len
        )));
    }
    if let Some(i) = first_non_finite(payload) {
        return Err(NonFinite(format!("payload[{i}] = {}", payload[i])));
    }
    let flags = &payload[l.terminated..l.final_obs];
    if let Some(&x) = flags.iter().find(|&&x| x != 0.0 && x != 1.0) {
        return Err(Malformed(format!("a flag of {x}, not 0 or 1")));
    }
    let (terminated, truncated) = flags.split_at(t);
    let trunc = truncated.iter().filter(|&&x| x == 1.0).count();
    if trunc != h.truncations as usize {
        return Err(Malformed(format!(
            "{trunc} truncated steps, header says {}",
            h.truncations
        )));
    }
    let ends = (0..t)
        .filter(|&i| terminated[i] == 1.0 || truncated[i] == 1.0)
        .count();
    if ends != h.episodes as usize {
        return Err(Malformed(format!(
            "{ends} episode ends, header says {} episodes",
            h.episodes
        )));
    }
    let lengths = &payload[l.episode_lengths..l.len];
    if let Some(&n) = lengths
        .iter()
        .find(|&&n| n < 1.0 || n.fract() != 0.0 || n > u32::MAX as f32)
    {
        return Err(Malformed(format!("an episode length of {n}")));
    }
    Ok(())
}

/// Weights as an actor receives them.
#[derive(Debug, Clone)]
pub struct ReceivedWeights {
    pub header: WeightsHeader,
    pub snapshot: PolicySnapshot,
}

/// The header of `snapshot` published by learner `learner_instance` for collection round `round`.
pub fn weights_header(
    snapshot: &PolicySnapshot,
    learner_instance: u64,
    round: u64,
    steps_per_actor: u64,
) -> WeightsHeader {
    let layout = &snapshot.layout;
    WeightsHeader {
        protocol_version: PROTOCOL_VERSION,
        activation: match layout.activation {
            Activation::Tanh => 1,
            Activation::Relu => 2,
        },
        build_id: build_id(),
        layout_hash: layout.layout_hash(),
        learner_instance,
        policy_version: snapshot.version,
        steps_per_actor,
        param_count: snapshot.params.len() as u64,
        obs_dim: layout.obs_dim as u32,
        act_dim: layout.act_dim as u32,
        normalize_obs: snapshot.obs.enabled as u32,
        _reserved: 0,
        round,
    }
}

/// Writes `snapshot` (params, obs mean, obs 1/std) into `payload` of `header.payload_len()`.
pub fn write_weights(snapshot: &PolicySnapshot, payload: &mut [MaybeUninit<f32>]) {
    let values = snapshot
        .params
        .iter()
        .chain(&snapshot.obs.mean)
        .chain(&snapshot.obs.inv_std);
    assert_eq!(payload.len(), values.clone().count(), "weights length");
    for (d, &v) in payload.iter_mut().zip(values) {
        d.write(v);
    }
}

/// Checks received weights completely against the run's `layout`, then unpacks them.
pub fn decode_weights(
    h: &WeightsHeader,
    payload: &[f32],
    layout: &PolicyLayout,
) -> Result<ReceivedWeights, String> {
    check_peer(h.protocol_version, h.build_id)?;
    let activation = match h.activation {
        1 => Activation::Tanh,
        2 => Activation::Relu,
        other => return Err(format!("activation code {other}, not 1 (tanh) or 2 (ReLU)")),
    };
    let layout = *layout;
    if activation != layout.activation
        || (h.obs_dim as usize, h.act_dim as usize) != (layout.obs_dim, layout.act_dim)
        || layout.layout_hash() != h.layout_hash
        || layout.param_count() != h.param_count as usize
    {
        return Err(format!(
            "weights of dims {}×{} with {} params / layout {:016x}, the run's are {}×{} with {} / {:016x}",
            h.obs_dim,
            h.act_dim,
            h.param_count,
            h.layout_hash,
            layout.obs_dim,
            layout.act_dim,
            layout.param_count(),
            layout.layout_hash()
        ));
    }
    if payload.len() != h.payload_len() {
        return Err(format!(
            "weights of {} floats, header says {}",
            payload.len(),
            h.payload_len()
        ));
    }
    if let Some(i) = first_non_finite(payload) {
        return Err(format!("weights[{i}] = {} is not finite", payload[i]));
    }
    let (o, p) = (layout.obs_dim, layout.param_count());
    Ok(ReceivedWeights {
        header: *h,
        snapshot: PolicySnapshot {
            version: h.policy_version,
            layout,
            params: payload[..p].to_vec(),
            obs: ObsStats {
                enabled: h.normalize_obs != 0,
                mean: payload[p..p + o].to_vec(),
                inv_std: payload[p + o..p + 2 * o].to_vec(),
            },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: PolicyLayout = PolicyLayout {
        obs_dim: 3,
        act_dim: 2,
        activation: Activation::Tanh,
        policy_hidden: Widths::DEFAULT,
        value_hidden: Widths::DEFAULT,
    };
    const RULES: ChunkRules = ChunkRules {
        layout: LAYOUT,
        max_steps: 8,
    };

    /// Five steps: a termination at 1, a truncation at 3.
    fn rollout() -> Rollout {
        let t = 5;
        Rollout {
            actor: 4,
            policy_version: 9,
            obs_dim: 3,
            act_dim: 2,
            obs: (0..t * 3).map(|i| i as f32 * 0.5).collect(),
            actions: (0..t * 2).map(|i| -(i as f32)).collect(),
            log_probs: vec![-1.0, -1.5, -2.0, -2.5, -3.0],
            rewards: vec![1.0, 2.0, 3.0, 4.0, 5.0],
            terminated: vec![false, true, false, false, false],
            truncated: vec![false, false, false, true, false],
            final_obs: vec![7.0, 8.0, 9.0],
            next_obs: vec![0.1, 0.2, 0.3],
            episode_returns: vec![3.0, 7.0],
            episode_lengths: vec![2, 2],
        }
    }

    fn header() -> ChunkHeader {
        ChunkHeader {
            actor: 4,
            layout_hash: LAYOUT.layout_hash(),
            policy_version: 9,
            round: 3,
            ..ChunkHeader::default()
        }
    }

    #[test]
    fn a_chunk_round_trips() {
        let r = rollout();
        let (h, payload) = encode_chunk(&r, header());
        assert_eq!((h.steps, h.truncations, h.episodes), (5, 1, 2));
        let got = decode_chunk(&h, &payload, &RULES).expect("valid");
        assert_eq!(got.to_rollout(), r);
        assert_eq!(got.header, h);
    }

    fn rejected(h: &ChunkHeader, payload: &[f32]) -> ChunkRejection {
        decode_chunk(h, payload, &RULES).expect_err("must be refused")
    }

    #[test]
    fn a_non_finite_float_anywhere_is_refused() {
        let (h, payload) = encode_chunk(&rollout(), header());
        for i in 0..payload.len() {
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut p = payload.clone();
                p[i] = bad;
                assert!(
                    matches!(rejected(&h, &p), ChunkRejection::NonFinite(_)),
                    "{bad} at {i} passed"
                );
            }
        }
    }

    #[test]
    fn header_counts_that_disagree_with_the_payload_are_refused() {
        let (h, payload) = encode_chunk(&rollout(), header());
        let cases: Vec<(&str, ChunkHeader)> = vec![
            ("zero steps", ChunkHeader { steps: 0, ..h }),
            ("more than chunk_len", ChunkHeader { steps: 9, ..h }),
            ("steps off by one", ChunkHeader { steps: 4, ..h }),
            (
                "truncations",
                ChunkHeader {
                    truncations: 2,
                    ..h
                },
            ),
            ("episodes", ChunkHeader { episodes: 1, ..h }),
            (
                "huge counts",
                ChunkHeader {
                    episodes: u32::MAX,
                    ..h
                },
            ),
            ("obs dim", ChunkHeader { obs_dim: 4, ..h }),
            (
                "layout",
                ChunkHeader {
                    layout_hash: 1,
                    ..h
                },
            ),
        ];
        for (what, bad) in cases {
            assert!(
                matches!(rejected(&bad, &payload), ChunkRejection::Malformed(_)),
                "{what} passed"
            );
        }
        assert!(matches!(
            rejected(&h, &payload[1..]),
            ChunkRejection::Malformed(_)
        ));
        let other = ChunkHeader {
            protocol_version: PROTOCOL_VERSION + 1,
            ..h
        };
        assert!(matches!(
            rejected(&other, &payload),
            ChunkRejection::Incompatible(_)
        ));
    }

    #[test]
    fn flags_and_lengths_must_be_what_they_claim() {
        let (h, payload) = encode_chunk(&rollout(), header());
        let l = ChunkLayout::of(&h);
        let mut p = payload.clone();
        p[l.terminated] = 0.5;
        assert!(matches!(rejected(&h, &p), ChunkRejection::Malformed(_)));
        let mut p = payload.clone();
        p[l.terminated + 1] = 0.0; // an episode end the counts no longer match
        assert!(matches!(rejected(&h, &p), ChunkRejection::Malformed(_)));
        for bad in [0.0, 2.5, -1.0] {
            let mut p = payload.clone();
            p[l.episode_lengths] = bad;
            assert!(
                matches!(rejected(&h, &p), ChunkRejection::Malformed(_)),
                "length {bad}"
            );
        }
    }

    fn snapshot() -> PolicySnapshot {
        let params: Vec<f32> = (0..LAYOUT.param_count()).map(|i| i as f32 * 1e-3).collect();
        PolicySnapshot {
            version: 5,
            layout: LAYOUT,
            params,
            obs: ObsStats {
                enabled: true,
                mean: vec![0.5, -0.5, 1.0],
                inv_std: vec![1.0, 2.0, 4.0],
            },
        }
    }

    fn encode_weights(s: &PolicySnapshot) -> (WeightsHeader, Vec<f32>) {
        let h = weights_header(s, 77, 6, 1024);
        (h, owned(h.payload_len(), |p| write_weights(s, p)))
    }

    #[test]
    fn weights_round_trip_and_bad_ones_are_refused() {
        let s = snapshot();
        let (h, payload) = encode_weights(&s);
        let got = decode_weights(&h, &payload, &LAYOUT).expect("valid");
        assert_eq!(got.snapshot, s);
        assert_eq!((got.header.learner_instance, got.header.round), (77, 6));
        let mut p = payload.clone();
        p[3] = f32::NAN;
        assert!(
            decode_weights(&h, &p, &LAYOUT)
                .unwrap_err()
                .contains("not finite")
        );
        assert!(decode_weights(&h, &payload[1..], &LAYOUT).is_err());
        let wrong = WeightsHeader {
            param_count: h.param_count - 1,
            ..h
        };
        assert!(decode_weights(&wrong, &payload[1..], &LAYOUT).is_err());
        let relu = WeightsHeader { activation: 3, ..h };
        assert!(decode_weights(&relu, &payload, &LAYOUT).is_err());
    }
}
