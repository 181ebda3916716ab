//! CRC-32/IEEE (the zlib / PNG / Ethernet CRC: reflected polynomial
//! 0xEDB88320, initial value and final xor 0xFFFFFFFF), slicing-by-8: eight
//! 1 KiB tables built at compile time, 8 bytes per step (loading a blob
//! checks its whole payload; this is several times faster than a byte at a
//! time, on every target, with the same result).

const POLY: u32 = 0xEDB8_8320;

/// `TABLES[0]`: the byte-at-a-time table; `TABLES[k][i]`: the CRC state
/// after byte `i` followed by `k` zero bytes.
const TABLES: [[u32; 256]; 8] = make_tables();

const fn make_tables() -> [[u32; 256]; 8] {
    let mut t = [[0u32; 256]; 8];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { POLY ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        t[0][i] = c;
        i += 1;
    }
    let mut k = 1;
    while k < 8 {
        let mut i = 0;
        while i < 256 {
            let prev = t[k - 1][i];
            t[k][i] = t[0][(prev & 0xFF) as usize] ^ (prev >> 8);
            i += 1;
        }
        k += 1;
    }
    t
}

/// One byte through the table (the index is masked to 0..=255).
#[inline]
fn byte_step(c: u32, b: u8) -> u32 {
    TABLES[0][((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8)
}

/// Incremental CRC-32/IEEE, for callers that checksum data in pieces.
#[derive(Clone, Copy, Debug)]
pub struct Crc32 {
    state: u32,
}

impl Default for Crc32 {
    fn default() -> Self {
        Self::new()
    }
}

impl Crc32 {
    /// A fresh checksum (of zero bytes so far).
    pub const fn new() -> Self {
        Self { state: 0xFFFF_FFFF }
    }

    /// Feeds `bytes`.
    pub fn update(&mut self, bytes: &[u8]) {
        let mut c = self.state;
        let (blocks, tail) = bytes.as_chunks::<8>();
        for b in blocks {
            // Every index is a byte (masked or shifted to 0..=255).
            let lo = c ^ u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            c = TABLES[7][(lo & 0xFF) as usize]
                ^ TABLES[6][((lo >> 8) & 0xFF) as usize]
                ^ TABLES[5][((lo >> 16) & 0xFF) as usize]
                ^ TABLES[4][(lo >> 24) as usize]
                ^ TABLES[3][usize::from(b[4])]
                ^ TABLES[2][usize::from(b[5])]
                ^ TABLES[1][usize::from(b[6])]
                ^ TABLES[0][usize::from(b[7])];
        }
        for &b in tail {
            c = byte_step(c, b);
        }
        self.state = c;
    }

    /// The CRC of everything fed so far.
    pub const fn finish(&self) -> u32 {
        !self.state
    }
}

/// CRC-32/IEEE of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut c = Crc32::new();
    c.update(bytes);
    c.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit-at-a-time reference straight from the polynomial definition,
    /// independent of the table.
    fn crc32_bitwise(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                let lsb = c & 1;
                c >>= 1;
                if lsb != 0 {
                    c ^= POLY;
                }
            }
        }
        !c
    }

    #[test]
    fn known_vectors() {
        // The standard check value of CRC-32/IEEE (the "123456789" vector).
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
        // zlib.crc32(b"a") and zlib.crc32(b"The quick brown fox jumps over the lazy dog").
        assert_eq!(crc32(b"a"), 0xE8B7_BE43);
        assert_eq!(
            crc32(b"The quick brown fox jumps over the lazy dog"),
            0x414F_A339
        );
    }

    #[test]
    fn table_matches_bitwise_and_incremental_matches_oneshot() {
        let mut data = [0u8; 300];
        let mut x = 0x1234_5678u32;
        for b in data.iter_mut() {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            *b = x as u8;
        }
        for n in [0, 1, 7, 8, 9, 15, 16, 17, 64, 255, 299, 300] {
            assert_eq!(crc32(&data[..n]), crc32_bitwise(&data[..n]), "n = {n}");
        }
        let mut c = Crc32::new();
        c.update(&data[..100]);
        c.update(&data[100..]);
        assert_eq!(c.finish(), crc32(&data));
        // Pieces that split the 8-byte blocks anywhere.
        for cut in 0..=17 {
            let mut c = Crc32::new();
            c.update(&data[..cut]);
            c.update(&data[cut..]);
            assert_eq!(c.finish(), crc32_bitwise(&data), "cut = {cut}");
        }
    }
}
