//! The learner's chunks through the real iceoryx2 services: held in place up to the borrow limit,
//! copied out past it, and every one intact either way.

use policy::layout::PolicyLayout;
use policy::rollout::Rollout;
use protocol::wire::ChunkHeader;
use transport::{
    ActorLink, ActorPorts, ChunkRules, ClientPorts, LearnerLink, LearnerPorts, Limits,
    OrchestratorPorts, ReceivedChunk, Side,
};

const OBS: usize = 5;
const ACT: usize = 2;
const STEPS: usize = 16;

/// Chunk `seq` of one actor: every float tells which chunk and step it is.
fn chunk(seq: usize) -> Rollout {
    let mut r = Rollout::new(0, 0, OBS, ACT);
    let at = |t: usize, k: usize| (seq * 1000 + t * 10 + k) as f32;
    for t in 0..STEPS {
        r.obs.extend((0..OBS).map(|k| at(t, k)));
        r.actions.extend((0..ACT).map(|k| -at(t, k)));
        r.log_probs.push(-(seq as f32));
        r.rewards.push(at(t, 9));
        r.terminated.push(t == 7);
        r.truncated.push(t == 11);
    }
    r.final_obs = (0..OBS).map(|k| at(99, k)).collect();
    r.next_obs = (0..OBS).map(|k| at(STEPS, k)).collect();
    r.episode_returns = vec![seq as f64, 2.0];
    r.episode_lengths = vec![8, 4];
    r
}

#[test]
fn chunks_past_the_borrow_limit_are_copied_and_all_arrive_intact() {
    let run = format!("held-{}", std::process::id());
    let layout = PolicyLayout::new(OBS, ACT, policy::Activation::Tanh);
    // The learner may borrow 4 samples per publisher: it holds 3, and copies the rest.
    let limits = Limits {
        max_actors: 2,
        chunk_buffer: 4,
        chunk_floats: STEPS * (OBS + ACT + 4) + 2 * OBS + 4,
    };
    let rules = ChunkRules {
        layout,
        max_steps: STEPS,
    };
    let _owner = OrchestratorPorts::create(&run, &limits).expect("services");
    let learner = LearnerPorts::join(ClientPorts::open(&run, Side::Learner).expect("learner"), 1)
        .expect("learner ports");
    let actor = ActorPorts::join(ClientPorts::open(&run, Side::Actor).expect("actor"))
        .expect("actor ports");
    learner.refresh().expect("connect the publisher");

    let header = ChunkHeader {
        layout_hash: layout.layout_hash(),
        learner_instance: 1,
        ..ChunkHeader::default()
    };
    let mut kept: Vec<ReceivedChunk> = Vec::new();
    for round in 0..4 {
        // Three at a time: the subscriber's buffer holds four.
        for seq in round * 3..round * 3 + 3 {
            let h = ChunkHeader {
                seq: seq as u64,
                ..header
            };
            actor.publish_chunk(&chunk(seq), h).expect("publish");
        }
        for c in learner.receive_chunks(&rules).expect("receive") {
            kept.push(c.expect("a valid chunk"));
        }
    }
    assert_eq!(kept.len(), 12, "every chunk arrived while 12 were kept");
    for c in &kept {
        assert_eq!(
            c.to_rollout(),
            chunk(c.header.seq as usize),
            "chunk {} intact",
            c.header.seq
        );
    }
    // Released when dropped: as many again can be held and received.
    drop(kept);
    for seq in 12..15 {
        let h = ChunkHeader {
            seq: seq as u64,
            ..header
        };
        actor.publish_chunk(&chunk(seq), h).expect("publish");
    }
    let again = learner.receive_chunks(&rules).expect("receive");
    assert_eq!(again.len(), 3);
    for c in again {
        let c = c.expect("a valid chunk");
        assert_eq!(c.to_rollout(), chunk(c.header.seq as usize));
    }
}
