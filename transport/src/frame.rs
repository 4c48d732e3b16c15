//! The bytes of a chunk or a weights snapshot between hosts: explicit little-endian, whatever the
//! hosts' byte order. A frame is a 4-byte tag, the header's fields in declaration order, then the
//! payload's `f32`s. Encoding copies a received sample into one buffer (the network hop's one copy
//! on the sending side); reading checks the frame's length against its header's layout, and the
//! payload is copied straight into a loaned sample on the far side. The payload's contents are
//! then checked by [`crate::codec`] where they are used, exactly as for a local peer's.

use std::mem::MaybeUninit;

use protocol::wire::{ChunkHeader, ChunkLayout, WeightsHeader};

const CHUNK_TAG: [u8; 4] = *b"PPC1";
const WEIGHTS_TAG: [u8; 4] = *b"PPW1";

/// Writes or reads each listed field of a header, in order, little-endian.
macro_rules! le_fields {
    ($h:ident { $($f:ident: $t:ty),* $(,)? }) => {
        pub(super) fn put(h: &$h, out: &mut Vec<u8>) {
            $(out.extend_from_slice(&h.$f.to_le_bytes());)*
        }
        pub(super) fn take(bytes: &[u8]) -> Option<($h, &[u8])> {
            let mut rest = bytes;
            let mut h = $h::default();
            $(
                let (field, tail) = rest.split_first_chunk::<{ std::mem::size_of::<$t>() }>()?;
                h.$f = <$t>::from_le_bytes(*field);
                rest = tail;
            )*
            Some((h, rest))
        }
        pub(super) const SIZE: usize = 0 $(+ std::mem::size_of::<$t>())*;
    };
}

mod chunk {
    use super::ChunkHeader;
    le_fields!(ChunkHeader {
        protocol_version: u32,
        actor: u32,
        build_id: u64,
        layout_hash: u64,
        actor_instance: u64,
        learner_instance: u64,
        policy_version: u64,
        seq: u64,
        obs_dim: u32,
        act_dim: u32,
        steps: u32,
        truncations: u32,
        episodes: u32,
        _reserved: u32,
        round: u64,
        physics_ns: u64,
        inference_ns: u64,
        publish_ns: u64,
        wait_ns: u64,
    });
}

mod weights {
    use super::WeightsHeader;
    le_fields!(WeightsHeader {
        protocol_version: u32,
        activation: u32,
        build_id: u64,
        layout_hash: u64,
        learner_instance: u64,
        policy_version: u64,
        steps_per_actor: u64,
        param_count: u64,
        obs_dim: u32,
        act_dim: u32,
        normalize_obs: u32,
        _reserved: u32,
        round: u64,
    });
}

fn frame(
    tag: [u8; 4],
    header_size: usize,
    payload: &[f32],
    put: impl FnOnce(&mut Vec<u8>),
) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + header_size + 4 * payload.len());
    out.extend_from_slice(&tag);
    put(&mut out);
    for v in payload {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// A chunk as one frame.
pub fn chunk_frame(header: &ChunkHeader, payload: &[f32]) -> Vec<u8> {
    frame(CHUNK_TAG, chunk::SIZE, payload, |out| {
        chunk::put(header, out)
    })
}

/// Weights as one frame.
pub fn weights_frame(header: &WeightsHeader, payload: &[f32]) -> Vec<u8> {
    frame(WEIGHTS_TAG, weights::SIZE, payload, |out| {
        weights::put(header, out)
    })
}

/// The bytes of the largest chunk frame an actor sends for a task of `obs_dim` and `act_dim`
/// with `chunk_len`: `chunk_len` steps, each one ending a truncated episode (what a chunk from
/// another host may be at most).
pub fn max_chunk_frame(obs_dim: u32, act_dim: u32, chunk_len: usize) -> usize {
    let steps = u32::try_from(chunk_len).unwrap_or(u32::MAX);
    let h = ChunkHeader {
        obs_dim,
        act_dim,
        steps,
        truncations: steps,
        episodes: steps,
        ..ChunkHeader::default()
    };
    let floats = ChunkLayout::checked_len(&h).unwrap_or(isize::MAX as usize / 4);
    (4 + chunk::SIZE).saturating_add(floats.saturating_mul(4))
}

/// A frame's header and its payload bytes (a whole number of `f32`s of the header's length).
#[derive(Debug)]
pub struct Frame<'a, H> {
    pub header: H,
    payload: &'a [u8],
}

impl<H> Frame<'_, H> {
    /// Payload length in `f32`s.
    pub fn len(&self) -> usize {
        self.payload.len() / 4
    }

    pub fn is_empty(&self) -> bool {
        self.payload.is_empty()
    }

    /// Copies the payload into `out` (a loaned sample of exactly [`Frame::len`] floats).
    pub fn write_payload(&self, out: &mut [MaybeUninit<f32>]) {
        assert_eq!(
            out.len(),
            self.len(),
            "a frame's payload fills its sample exactly"
        );
        for (dst, src) in out.iter_mut().zip(self.payload.chunks_exact(4)) {
            dst.write(f32::from_le_bytes([src[0], src[1], src[2], src[3]]));
        }
    }
}

/// Reads a header off the front of a frame, returning the rest.
type Take<H> = fn(&[u8]) -> Option<(H, &[u8])>;

fn read<'a, H>(
    bytes: &'a [u8],
    tag: [u8; 4],
    what: &str,
    take: Take<H>,
    payload_len: impl FnOnce(&H) -> Option<usize>,
) -> Result<Frame<'a, H>, String> {
    let rest = bytes
        .strip_prefix(&tag)
        .ok_or_else(|| format!("not a {what} frame (another build, or another key's data?)"))?;
    let (header, payload) = take(rest).ok_or_else(|| {
        format!(
            "a {what} frame of {} bytes is shorter than its header",
            bytes.len()
        )
    })?;
    let want = payload_len(&header).and_then(|n| n.checked_mul(4));
    if want != Some(payload.len()) {
        return Err(format!(
            "a {what} frame's payload is {} bytes, its header says {}",
            payload.len(),
            want.map_or("more than fits".to_string(), |n| n.to_string())
        ));
    }
    Ok(Frame { header, payload })
}

/// Reads a chunk frame; the payload length must be what the header's layout says.
pub fn read_chunk(bytes: &[u8]) -> Result<Frame<'_, ChunkHeader>, String> {
    read(
        bytes,
        CHUNK_TAG,
        "chunk",
        chunk::take,
        ChunkLayout::checked_len,
    )
}

/// Reads a weights frame; the payload length must be what the header says.
pub fn read_weights(bytes: &[u8]) -> Result<Frame<'_, WeightsHeader>, String> {
    read(bytes, WEIGHTS_TAG, "weights", weights::take, |h| {
        (h.param_count as usize).checked_add(2 * h.obs_dim as usize)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    impl<H> Frame<'_, H> {
        /// The payload as floats.
        fn payload(&self) -> Vec<f32> {
            let mut out = vec![MaybeUninit::uninit(); self.len()];
            self.write_payload(&mut out);
            // SAFETY: write_payload initialised every element.
            out.into_iter()
                .map(|v| unsafe { v.assume_init() })
                .collect()
        }
    }

    fn header() -> ChunkHeader {
        ChunkHeader {
            protocol_version: 0x0102_0304,
            actor: 7,
            build_id: 0x1122_3344_5566_7788,
            steps: 2,
            obs_dim: 3,
            act_dim: 1,
            truncations: 1,
            episodes: 1,
            round: 9,
            wait_ns: u64::MAX - 1,
            ..ChunkHeader::default()
        }
    }

    #[test]
    fn the_frames_carry_every_header_field() {
        // The headers are repr(C) without padding: a field missing from the lists shows here.
        assert_eq!(chunk::SIZE, std::mem::size_of::<ChunkHeader>());
        assert_eq!(weights::SIZE, std::mem::size_of::<WeightsHeader>());
    }

    #[test]
    fn the_largest_chunk_an_actor_sends_is_exactly_the_bound_and_one_step_more_is_over_it() {
        let (obs, act, len) = (17u32, 6u32, 512usize);
        let chunk = |steps: u32| {
            let h = ChunkHeader {
                obs_dim: obs,
                act_dim: act,
                steps,
                truncations: steps,
                episodes: steps,
                ..ChunkHeader::default()
            };
            chunk_frame(&h, &vec![0.0; ChunkLayout::of(&h).len]).len()
        };
        assert_eq!(chunk(len as u32), max_chunk_frame(obs, act, len));
        assert!(chunk(len as u32 + 1) > max_chunk_frame(obs, act, len));
    }

    #[test]
    fn a_chunk_frame_is_little_endian_and_round_trips() {
        let h = header();
        let payload: Vec<f32> = (0..ChunkLayout::of(&h).len)
            .map(|i| i as f32 * 0.5 - 3.0)
            .collect();
        let bytes = chunk_frame(&h, &payload);
        // Written by hand: the tag, then protocol_version's bytes lowest first.
        assert_eq!(&bytes[..8], b"PPC1\x04\x03\x02\x01");
        assert_eq!(
            bytes.len(),
            4 + std::mem::size_of::<ChunkHeader>() + 4 * payload.len()
        );
        let f = read_chunk(&bytes).unwrap();
        assert_eq!(f.header, h);
        assert_eq!(f.payload(), payload);
        let last = &bytes[bytes.len() - 4..];
        assert_eq!(last, payload.last().unwrap().to_le_bytes());
    }

    #[test]
    fn frames_that_lie_about_their_length_or_kind_are_refused() {
        let h = header();
        let payload = vec![1.0f32; ChunkLayout::of(&h).len];
        let bytes = chunk_frame(&h, &payload);
        assert!(
            read_chunk(&bytes[..bytes.len() - 4])
                .unwrap_err()
                .contains("payload")
        );
        assert!(read_chunk(&bytes[..20]).unwrap_err().contains("shorter"));
        assert!(
            read_weights(&bytes)
                .unwrap_err()
                .contains("not a weights frame")
        );
        let mut more = bytes.clone();
        more.extend_from_slice(&[0; 4]);
        assert!(read_chunk(&more).is_err());
        let huge = ChunkHeader {
            steps: u32::MAX,
            obs_dim: u32::MAX,
            ..h
        };
        assert!(read_chunk(&chunk_frame(&huge, &payload)).is_err());
    }

    #[test]
    fn a_weights_frame_round_trips() {
        let h = WeightsHeader {
            param_count: 5,
            obs_dim: 2,
            round: 3,
            steps_per_actor: 1024,
            ..WeightsHeader::default()
        };
        let payload: Vec<f32> = (0..9).map(|i| i as f32).collect();
        let f = read_weights(&weights_frame(&h, &payload))
            .map(|f| (f.header, f.payload()))
            .unwrap();
        assert_eq!(f, (h, payload));
    }
}
