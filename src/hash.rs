//! 64-bit FNV-1a, the hash every target prints over its outputs so that a
//! run on the device can be compared with the host bit for bit (see
//! `docs/EMBEDDED.md`). Not cryptographic; chosen because it is tiny, has no
//! tables and is trivially identical everywhere.
//!
//! `h = 0xcbf29ce484222325`; for each byte `b`: `h ^= b; h *= 0x100000001b3`
//! (mod 2^64).

/// FNV-1a 64 offset basis (the hash of no bytes).
pub const OFFSET_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64 prime.
pub const PRIME: u64 = 0x0000_0100_0000_01b3;

/// Continues a hash `h` over `bytes` (`const` so compile-time tables can use it).
// Indexing cannot panic: i < bytes.len().
const fn step(mut h: u64, bytes: &[u8]) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(PRIME);
        i += 1;
    }
    h
}

/// FNV-1a 64 of `bytes`.
pub const fn fnv1a64(bytes: &[u8]) -> u64 {
    step(OFFSET_BASIS, bytes)
}

/// Incremental FNV-1a 64: feeding bytes in any split gives [`fnv1a64`] of
/// their concatenation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fnv1a64 {
    h: u64,
}

impl Default for Fnv1a64 {
    fn default() -> Self {
        Self::new()
    }
}

impl Fnv1a64 {
    /// A hasher that has seen no bytes.
    pub const fn new() -> Self {
        Self { h: OFFSET_BASIS }
    }

    /// Feeds `bytes`.
    pub fn write(&mut self, bytes: &[u8]) {
        self.h = step(self.h, bytes);
    }

    /// The hash of everything fed so far (the hasher stays usable).
    pub const fn finish(&self) -> u64 {
        self.h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_test_vectors() {
        // FNV-1a 64 vectors of the reference test suite (isthe.com/chongo/tech/comp/fnv).
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn incremental_equals_one_shot_for_every_split() {
        let data = b"foobar";
        for cut in 0..=data.len() {
            let (a, b) = data.split_at(cut);
            let mut h = Fnv1a64::new();
            h.write(a);
            h.write(b);
            assert_eq!(h.finish(), 0x8594_4171_f739_67e8, "split at {cut}");
        }
        assert_eq!(Fnv1a64::default().finish(), fnv1a64(b""));
    }

    #[test]
    fn usable_at_compile_time() {
        const H: u64 = fnv1a64(b"a");
        assert_eq!(H, 0xaf63_dc4c_8601_ec8c);
    }
}
