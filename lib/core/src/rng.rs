//! Seeded random streams derived from (seed, row key).
//!
//! Every row (an object, a grasp) draws from its own stream, so results are the same whatever
//! the thread count or the order rows are processed in. The derivation (FNV-1a of the key mixed
//! with the seed by SplitMix64, expanded into a ChaCha8 key) is fixed: changing it changes every
//! dataset, so it is pinned by a test.

pub use rand::{Rng, RngExt, SeedableRng};
pub use rand_chacha::ChaCha8Rng;

/// The generator every stage uses.
pub type StreamRng = ChaCha8Rng;

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The random stream for row `key` under `seed`.
pub fn stream(seed: u64, key: &str) -> StreamRng {
    let a = splitmix64(seed ^ splitmix64(fnv1a(key.as_bytes())));
    let mut bytes = [0u8; 32];
    let mut z = a;
    for chunk in bytes.chunks_mut(8) {
        z = splitmix64(z);
        chunk.copy_from_slice(&z.to_le_bytes());
    }
    ChaCha8Rng::from_seed(bytes)
}

/// The random stream for a row keyed by several parts (e.g. object id and grasp id).
pub fn stream_of(seed: u64, parts: &[&dyn std::fmt::Display]) -> StreamRng {
    let key = parts
        .iter()
        .map(|p| p.to_string())
        .collect::<Vec<_>>()
        .join("\u{1f}");
    stream(seed, &key)
}

#[cfg(test)]
mod tests {
    use super::*;

    const PINNED: u64 = 11_311_168_605_867_127_377;

    #[test]
    fn streams_are_stable_and_distinct() {
        let a: u64 = stream(0, "cuboid-01").random();
        let b: u64 = stream(0, "cuboid-01").random();
        let c: u64 = stream(1, "cuboid-01").random();
        let d: u64 = stream(0, "cuboid-02").random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
        // pinned: a change here silently changes every dataset
        assert_eq!(stream(42, "x").random::<u64>(), PINNED);
        assert_eq!(
            stream_of(3, &[&"obj", &7u32]).random::<u32>(),
            stream(3, "obj\u{1f}7").random::<u32>()
        );
    }
}
