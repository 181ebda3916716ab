//! Helpers shared by the integration tests that craft weight blobs
//! (tests/robustness.rs, tests/hostile_weights.rs): 16-byte-aligned
//! copies, a fixed-seed random stream, and in-place tensor edits with the
//! CRCs recomputed (valid blobs with hostile values); and the reference
//! scenes' inputs (tests/int8.rs, tests/slice.rs).

// Each test crate uses a subset.
#![allow(dead_code)]

use diffrefiner::config::{EGO_STATUS_LEN, RASTER_LEN};
use diffrefiner::format::{crc32, Blob, Header, HEADER_LEN};
use diffrefiner::EgoStatus;
use std::path::Path;

/// splitmix64: a fixed-seed stream for the test cases (no dependency).
pub struct Rng(pub u64);
impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// A committed weight file of `weights/`.
pub fn weights(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The sensor raster of the shipped demo scene `weights/demo/NAME.bin`.
pub fn demo_raster(name: &str) -> Vec<u8> {
    let b = weights(&format!("demo/{name}.bin"));
    let blob = Blob::parse(&b).unwrap_or_else(|e| panic!("demo/{name}.bin: {e}"));
    let raster = blob
        .tensor("raster")
        .unwrap_or_else(|e| panic!("demo/{name}.bin: {e}"));
    raster.bytes().to_vec()
}

/// 16-byte aligned copy (the blob's tensors are read in place).
pub fn aligned(bytes: &[u8]) -> Vec<u128> {
    let mut v = vec![0u128; bytes.len().div_ceil(16)];
    for (d, s) in bytemuck_bytes(&mut v).iter_mut().zip(bytes) {
        *d = *s;
    }
    v
}

pub fn bytemuck_bytes(v: &mut [u128]) -> &mut [u8] {
    // SAFETY: u128 has no padding and every byte pattern is a valid u8; the
    // slice covers exactly the vector's memory.
    #[allow(unsafe_code)]
    unsafe {
        std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<u8>(), v.len() * 16)
    }
}

pub fn view(v: &[u128], len: usize) -> &[u8] {
    // SAFETY: as in `bytemuck_bytes`, read-only, len ≤ the vector's bytes.
    #[allow(unsafe_code)]
    unsafe {
        std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), len.min(v.len() * 16))
    }
}

/// Recomputes the payload CRC (and so the header CRC) after an edit.
pub fn reseal(out: &mut [u8]) {
    let mut h = Header::from_bytes(out).unwrap();
    h.payload_crc = crc32(&out[HEADER_LEN..]);
    out[..HEADER_LEN].copy_from_slice(&h.to_bytes());
}

/// `bytes` with the raw data of tensor `name` passed to `edit`, CRCs
/// recomputed: a valid blob with whatever values `edit` wrote.
pub fn edit_raw(bytes: &[u8], name: &str, edit: impl FnOnce(&mut [u8])) -> Vec<u8> {
    let blob = Blob::parse(bytes).unwrap();
    let t = blob.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let at = t.bytes().as_ptr() as usize - bytes.as_ptr() as usize;
    let len = t.bytes().len();
    let mut out = bytes.to_vec();
    edit(&mut out[at..at + len]);
    reseal(&mut out);
    out
}

/// [`edit_raw`] on the little-endian 4-byte elements (F32 or I32) of
/// `name`, decoded by `get`, edited, encoded by `put`.
pub fn edit4<T>(
    bytes: &[u8],
    name: &str,
    get: fn([u8; 4]) -> T,
    put: fn(T) -> [u8; 4],
    edit: impl FnOnce(&mut [T]),
) -> Vec<u8> {
    edit_raw(bytes, name, |raw| {
        let mut v: Vec<T> = raw
            .chunks_exact(4)
            .map(|c| get(c.try_into().unwrap()))
            .collect();
        edit(&mut v);
        for (d, x) in raw.chunks_exact_mut(4).zip(v) {
            d.copy_from_slice(&put(x));
        }
    })
}

/// The F32 tensor `name` (which must have `len` values) edited.
pub fn edit_f32(bytes: &[u8], name: &str, len: usize, edit: impl FnOnce(&mut [f32])) -> Vec<u8> {
    {
        let blob = Blob::parse(bytes).unwrap();
        let t = blob.tensor(name).unwrap();
        assert_eq!(
            (t.dtype(), t.bytes().len()),
            (diffrefiner::format::DType::F32, 4 * len),
            "{name}"
        );
    }
    edit4(bytes, name, f32::from_le_bytes, f32::to_le_bytes, edit)
}

/// The I32 tensor `name` edited.
pub fn edit_i32(bytes: &[u8], name: &str, edit: impl FnOnce(&mut [i32])) -> Vec<u8> {
    edit4(bytes, name, i32::from_le_bytes, i32::to_le_bytes, edit)
}

/// The inputs (raster, ego status) of every scene of `weights/reference.bin`.
pub fn reference_inputs(bytes: &[u8]) -> Vec<(Vec<u8>, EgoStatus)> {
    let r = Blob::parse(bytes).unwrap();
    let scenes = r
        .tensor("meta.scenes")
        .unwrap()
        .i32()
        .unwrap()
        .get(0)
        .unwrap() as usize;
    (0..scenes)
        .map(|s| {
            let raster = r.tensor(&format!("scene{s:03}.raster")).unwrap();
            assert_eq!(raster.bytes().len(), RASTER_LEN);
            let ego: Vec<f32> = r
                .tensor(&format!("scene{s:03}.ego"))
                .unwrap()
                .f32()
                .unwrap()
                .iter()
                .collect();
            let ego: [f32; EGO_STATUS_LEN] = ego.try_into().unwrap();
            (
                raster.bytes().to_vec(),
                EgoStatus::from_features(&ego).unwrap(),
            )
        })
        .collect()
}
