//! The weight loader: never a panic, and a blob that loads can plan.
//!
//! Two modes (bit 0 of the first byte):
//! * raw — the rest of the input is the blob (parser on arbitrary bytes,
//!   aligned or not);
//! * patch — the input edits the shipped float blob: (u32 offset, u8 value)
//!   pairs, aimed at the header and tensor table when bit 1 is set,
//!   optionally a truncation (bit 2), and with bit 3 the header and payload
//!   CRCs are recomputed afterwards, so mutations get past the checksums into
//!   the table decoder, the tensor lookups and the network's shape checks.
#![no_main]

use diffrefiner::config::RASTER_LEN;
use diffrefiner::format::crc32::crc32;
use diffrefiner::format::{header_field as hf, HEADER_LEN};
use diffrefiner::{plan, Command, EgoStatus, Model, PlanOptions, Workspace};
use libfuzzer_sys::fuzz_target;

static WEIGHTS: &[u8] = diffrefiner::aligned_bytes!("../../weights/diffrefiner-f32.bin");

fn u32_at(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]) as usize
}

fn try_plan(blob: &[u8]) {
    if let Ok(model) = Model::from_bytes(blob) {
        let mut ws = Box::new(Workspace::new());
        let ego = EgoStatus {
            velocity: [5.0, 0.0],
            acceleration: [0.0; 2],
            command: Command::Straight,
            signal: diffrefiner::Signal::default(),
        };
        if let Ok(p) = plan(
            &model,
            &mut ws,
            &[0u8; RASTER_LEN],
            &ego,
            &PlanOptions::default(),
        ) {
            assert!(p.selected < p.candidates.len());
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let len = if mode & 1 == 0 {
        rest.len()
    } else {
        WEIGHTS.len()
    };
    // 16-byte aligned storage (tensors are read in place); raw mode may start
    // one byte off to exercise the misalignment errors.
    let shift = usize::from(mode & 1 == 0 && mode & 2 != 0);
    let mut buf = vec![0u128; (len + shift).div_ceil(16) + 1];
    // SAFETY: u128 storage viewed as bytes (no padding, any pattern valid).
    let bytes: &mut [u8] =
        unsafe { std::slice::from_raw_parts_mut(buf.as_mut_ptr().cast::<u8>(), buf.len() * 16) };
    let blob = &mut bytes[shift..shift + len];
    if mode & 1 == 0 {
        blob.copy_from_slice(rest);
        try_plan(blob);
        return;
    }
    blob.copy_from_slice(WEIGHTS);
    let table_end = u32_at(WEIGHTS, hf::TABLE_OFFSET) + u32_at(WEIGHTS, hf::TABLE_LEN);
    let span = if mode & 2 != 0 { table_end } else { len };
    let mut edits = rest.chunks_exact(5);
    for e in edits.by_ref() {
        let at = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % span;
        blob[at] = e[4];
    }
    let mut cut = len;
    if mode & 4 != 0 {
        let r = edits.remainder();
        let v = r.iter().fold(0usize, |a, &b| a * 256 + usize::from(b));
        cut = v % (len + 1);
    }
    let blob = &mut blob[..cut];
    if mode & 8 != 0 && blob.len() >= HEADER_LEN {
        let plen = u32_at(blob, hf::PAYLOAD_LEN);
        if let Some(payload) = blob.get(HEADER_LEN..HEADER_LEN.saturating_add(plen)) {
            let c = crc32(payload).to_le_bytes();
            blob[hf::PAYLOAD_CRC..hf::PAYLOAD_CRC + 4].copy_from_slice(&c);
        }
        let h = crc32(&blob[..hf::HEADER_CRC]).to_le_bytes();
        blob[hf::HEADER_CRC..hf::HEADER_CRC + 4].copy_from_slice(&h);
    }
    try_plan(blob);
});
