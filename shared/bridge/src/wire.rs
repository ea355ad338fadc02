//! What crosses the bridge: a bridged message as bytes, its header (one of `salt_shared::ipc`'s
//! plain-data message types, whose bytes are their wire form) followed by its f32 payload. Both
//! ends run the same binary on little-endian x86-64, so no field needs converting; lengths are
//! checked on the way in, and a message that does not fit is an error for the caller to count.

use bytemuck::Pod;

/// Why a message from the other side was not taken.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    /// Shorter than its header, or a payload that is not whole f32s.
    Malformed { bytes: usize, header: usize },
    /// A payload of another length than this run's model implies.
    WrongLength { floats: usize, expected: usize },
}

impl std::fmt::Display for WireError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WireError::Malformed { bytes, header } => write!(f, "a message of {bytes} bytes does not hold a {header}-byte header and whole floats"),
            WireError::WrongLength { floats, expected } => write!(f, "a payload of {floats} floats where this run's model has {expected}"),
        }
    }
}

pub fn encode<H: Pod>(header: &H, payload: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(size_of::<H>() + 4 * payload.len());
    out.extend_from_slice(bytemuck::bytes_of(header));
    out.extend_from_slice(bytemuck::cast_slice(payload));
    out
}

/// The header and payload of `bytes`; `expected`: the payload length the model implies, if any.
pub fn decode<H: Pod>(bytes: &[u8], expected: Option<usize>) -> Result<(H, Vec<f32>), WireError> {
    let h = size_of::<H>();
    if bytes.len() < h || !(bytes.len() - h).is_multiple_of(4) {
        return Err(WireError::Malformed { bytes: bytes.len(), header: h });
    }
    let floats = (bytes.len() - h) / 4;
    if let Some(expected) = expected.filter(|&e| e != floats) {
        return Err(WireError::WrongLength { floats, expected });
    }
    let header: H = bytemuck::pod_read_unaligned(&bytes[..h]);
    // One copy into aligned floats (the bytes may sit at any address).
    let mut payload = vec![0f32; floats];
    bytemuck::cast_slice_mut::<f32, u8>(&mut payload).copy_from_slice(&bytes[h..]);
    Ok((header, payload))
}

#[cfg(test)]
mod tests {
    use super::*;
    use salt_shared::ipc::{ChunkAck, ChunkHeader};

    #[test]
    fn messages_round_trip_and_bad_ones_are_named() {
        let h = ChunkHeader { worker: 3, seq: 1 << 41, len: 40, goal: [1.5, -2.0], episode_final_distance: 0.25, ..Default::default() };
        let payload: Vec<f32> = (0..7).map(|i| i as f32 * 0.5).collect();
        let bytes = encode(&h, &payload);
        assert_eq!(decode::<ChunkHeader>(&bytes, Some(7)), Ok((h, payload.clone())));
        assert_eq!(decode::<ChunkHeader>(&bytes, Some(8)), Err(WireError::WrongLength { floats: 7, expected: 8 }));
        assert!(matches!(decode::<ChunkHeader>(&bytes[..10], None), Err(WireError::Malformed { .. })));
        assert!(matches!(decode::<ChunkHeader>(&bytes[..bytes.len() - 1], None), Err(WireError::Malformed { .. })));
        let ack = ChunkAck { worker: 1, incarnation: 2, seq: 3 };
        assert_eq!(decode::<ChunkAck>(&encode(&ack, &[]), Some(0)).unwrap().0, ack);
    }
}
