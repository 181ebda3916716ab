//! Hostile weight blobs with correct CRCs (issue 17, defects 2, 5 and 8):
//! values the format allows but the network cannot use, and tables built
//! to make loading slow. Each is rejected at load with an error naming
//! the tensor, or loads within a stated bound of work.

use diffrefiner::backend::{ACT_SCALE_RANGE, SHIFT_RANGE};
use diffrefiner::format::{
    crc32, f16, Blob, DType, FormatError, Header, TableEntry, ALIGN, HEADER_LEN,
    MAX_LOOKUP_DECODES, MAX_TENSORS, VERSION,
};
use diffrefiner::model::PROBE_NAME;
use diffrefiner::{Error, Model};

mod common;
use common::{aligned, edit_f32, edit_i32, edit_raw, view, weights};

const INT8: &str = "diffrefiner-int8.bin";
const F32: &str = "diffrefiner-f32.bin";
const F16: &str = "diffrefiner-f16.bin";

/// The load result of `bytes` (copied to 16-byte-aligned memory).
fn load(bytes: &[u8]) -> Result<(), Error> {
    let buf = aligned(bytes);
    Model::from_bytes(view(&buf, bytes.len())).map(|_| ())
}

/// The format error of loading `bytes`, which must not load.
fn load_err(bytes: &[u8], what: &str) -> FormatError {
    match load(bytes) {
        Ok(()) => panic!("{what}: loaded"),
        Err(Error::Format(e)) => e,
        Err(e) => panic!("{what}: not a format error: {e}"),
    }
}

fn bad_quant(e: FormatError) -> String {
    match e {
        FormatError::BadQuantParam { name } => name.as_str().to_string(),
        e => panic!("not BadQuantParam: {e}"),
    }
}

/// Names of the tensors of `bytes` with dtype `dtype`.
fn names(bytes: &[u8], dtype: DType) -> Vec<String> {
    let blob = Blob::parse(bytes).unwrap();
    blob.tensors()
        .filter(|t| t.dtype() == dtype)
        .map(|t| t.name().to_string())
        .collect()
}

/// Defect 2: requantisation multipliers and shifts outside the kernels'
/// ranges (multiplier ≥ 0, shift −31..=31), weight scales and activation
/// scales outside the supported ranges, on a convolution and on linear
/// layers: `BadQuantParam` naming the tensor, at load. The range edges
/// load.
#[test]
fn int8_requantisation_parameters_are_checked_at_load() {
    let bytes = weights(INT8);
    load(&bytes).expect("the committed int8 blob loads");
    let i8s = names(&bytes, DType::I8);
    // A convolution, and linear layers of each stage (including layers
    // whose output is dequantised, whose mult / shift were never used).
    let linears: Vec<&String> = i8s
        .iter()
        .filter(|n| {
            ["ego_encoder", "deform.offsets", "score_head", "ffn"]
                .iter()
                .any(|k| n.contains(k))
        })
        .collect();
    assert!(linears.len() >= 4, "{linears:?}");
    let mut layers = vec![PROBE_NAME.to_string()];
    layers.extend(linears.into_iter().cloned());
    for w in &layers {
        let mult = format!("{w}.mult");
        let shift = format!("{w}.shift");
        let scale = format!("{w}.scale");
        for m in [-1, i32::MIN] {
            let b = edit_i32(&bytes, &mult, |v| v[0] = m);
            assert_eq!(bad_quant(load_err(&b, &mult)), mult, "mult {m}");
        }
        for s in [
            *SHIFT_RANGE.start() - 1,
            *SHIFT_RANGE.end() + 1,
            i32::MIN,
            i32::MAX,
        ] {
            let last = |v: &mut [i32]| *v.last_mut().unwrap() = s;
            let b = edit_i32(&bytes, &shift, last);
            assert_eq!(bad_quant(load_err(&b, &shift)), shift, "shift {s}");
        }
        for s in [0.0, -1.0, 1e-45, 3e38] {
            let b = common::edit4(&bytes, &scale, f32::from_le_bytes, f32::to_le_bytes, |v| {
                v[0] = s
            });
            assert_eq!(bad_quant(load_err(&b, &scale)), scale, "scale {s}");
        }
        // The edges of the kernels' ranges are accepted.
        let b = edit_i32(&bytes, &mult, |v| v[0] = 0);
        load(&b).unwrap_or_else(|e| panic!("{mult} = 0: {e}"));
        for s in [*SHIFT_RANGE.start(), *SHIFT_RANGE.end()] {
            let b = edit_i32(&bytes, &shift, |v| v[0] = s);
            load(&b).unwrap_or_else(|e| panic!("{shift} = {s}: {e}"));
        }
    }
    // Activation points: 1e-45 (subnormal) and 3e38 are finite, positive
    // and unusable.
    let acts: Vec<String> = names(&bytes, DType::F32)
        .into_iter()
        .filter(|n| n.starts_with("act.") && n.ends_with(".scale"))
        .collect();
    assert_eq!(acts.len(), diffrefiner::backend::Point::COUNT);
    for name in acts.iter().step_by(7) {
        for s in [1e-45, 3e38, 0.0, -0.5] {
            let b = edit_f32(&bytes, name, 1, |v| v[0] = s);
            assert_eq!(bad_quant(load_err(&b, name)), *name, "{name} = {s:e}");
        }
        for s in [*ACT_SCALE_RANGE.start(), *ACT_SCALE_RANGE.end()] {
            let b = edit_f32(&bytes, name, 1, |v| v[0] = s);
            load(&b).unwrap_or_else(|e| panic!("{name} = {s:e}: {e}"));
        }
    }
}

fn non_finite(e: FormatError) -> (String, u32) {
    match e {
        FormatError::NonFinite { name, element } => (name.as_str().to_string(), element),
        e => panic!("not NonFinite: {e}"),
    }
}

/// Defect 5: a NaN or an infinity in any float tensor, on every path (F32
/// and F16 blobs; the int8 blob's F32 tensors: norms, tables, anchors,
/// weight and activation scales) is `NonFinite` naming the tensor and the
/// element. Before, NaN seg-head and deformable-offset weights gave OK
/// plans and int8 tables quantised NaN to the zero point.
#[test]
fn non_finite_float_weights_are_rejected_at_load_naming_the_tensor() {
    let mut checked = 0;
    for file in [F32, F16, INT8] {
        let bytes = weights(file);
        load(&bytes).unwrap_or_else(|e| panic!("{file}: {e}"));
        let blob = Blob::parse(&bytes).unwrap();
        let floats: Vec<(String, DType, usize)> = blob
            .tensors()
            .filter(|t| matches!(t.dtype(), DType::F32 | DType::F16) && !t.is_empty())
            .map(|t| (t.name().to_string(), t.dtype(), t.len()))
            .collect();
        // The seg head and the deformable offsets (the defect's cases),
        // and a sample of the rest (every float tensor of the int8 blob).
        let step = if file == INT8 { 1 } else { 9 };
        let picked = floats.iter().enumerate().filter(|(i, (n, _, _))| {
            i % step == 0 || n.contains("seg") || n.contains("deform.offsets")
        });
        for (k, (name, dtype, len)) in picked {
            let element = (k * 7919) % len;
            let bad: &[u32] = if *dtype == DType::F32 {
                &[
                    f32::NAN.to_bits(),
                    f32::INFINITY.to_bits(),
                    f32::NEG_INFINITY.to_bits(),
                    0xFFC0_0001,
                ]
            } else {
                &[0x7E00, 0x7C00, 0xFC00, 0x7C01]
            };
            let v = bad[k % bad.len()];
            let b = edit_raw(&bytes, name, |raw| {
                if *dtype == DType::F32 {
                    raw[4 * element..4 * element + 4].copy_from_slice(&v.to_le_bytes());
                } else {
                    raw[2 * element..2 * element + 2].copy_from_slice(&(v as u16).to_le_bytes());
                }
            });
            let what = format!("{file}: {name}[{element}] = {v:#x}");
            assert_eq!(
                non_finite(load_err(&b, &what)),
                (name.clone(), element as u32),
                "{what}"
            );
            checked += 1;
        }
        // The largest finite values load (finite is the rule, not a range).
        // (Not a scale: those have a range, tested above.)
        let (name, dtype, _) = floats
            .iter()
            .find(|(n, _, _)| !n.ends_with(".scale"))
            .unwrap();
        let b = edit_raw(&bytes, name, |raw| {
            if *dtype == DType::F32 {
                raw[..4].copy_from_slice(&f32::MAX.to_le_bytes());
            } else {
                raw[..2].copy_from_slice(&f16::MAX.to_le_bytes());
            }
        });
        load(&b).unwrap_or_else(|e| panic!("{file}: {name} = MAX: {e}"));
    }
    println!("{checked} single-value non-finite blobs rejected");
    assert!(checked > 250);
}

/// One table entry to write: name, dtype code, shape, data.
type Entry = (String, u8, Vec<u32>, Vec<u8>);

/// A blob of `entries` (sorted by the caller) written by an independent
/// writer: data first, each on a 16-byte boundary, table last (as
/// docs/WEIGHT_FORMAT.md's Python sketch does).
fn build(entries: &[Entry]) -> Vec<u8> {
    let mut out = vec![0u8; HEADER_LEN];
    let mut offsets = Vec::with_capacity(entries.len());
    for (_, _, _, data) in entries {
        out.resize(out.len().next_multiple_of(ALIGN), 0);
        offsets.push(out.len() as u32);
        out.extend_from_slice(data);
    }
    let table_offset = out.len();
    let mut buf = [0u8; 128];
    for ((name, dtype, shape, data), &offset) in entries.iter().zip(&offsets) {
        let mut dims = [0u32; 4];
        dims[..shape.len()].copy_from_slice(shape);
        let e = TableEntry {
            name,
            dtype: *dtype,
            rank: shape.len() as u8,
            dims,
            offset,
            len: data.len() as u32,
        };
        out.extend_from_slice(postcard::to_slice(&e, &mut buf).unwrap());
    }
    let header = Header {
        version: VERSION,
        fingerprint: diffrefiner::config::FINGERPRINT,
        payload_len: (out.len() - HEADER_LEN) as u32,
        payload_crc: crc32(&out[HEADER_LEN..]),
        tensor_count: entries.len() as u32,
        table_offset: table_offset as u32,
        table_len: (out.len() - table_offset) as u32,
    };
    out[..HEADER_LEN].copy_from_slice(&header.to_bytes());
    out
}

/// A zero-length F32 tensor named `name`.
fn empty(name: String) -> Entry {
    (name, DType::F32.code(), vec![0], Vec::new())
}

/// `bytes` with `extra` zero-length F32 tensors added, named after every
/// real one (`~` sorts after every letter) so the real tensors keep their
/// places, rebuilt by [`build`].
fn with_dummy_entries(bytes: &[u8], extra: usize) -> Vec<u8> {
    let blob = Blob::parse(bytes).unwrap();
    let mut entries: Vec<Entry> = blob
        .tensors()
        .map(|t| {
            (
                t.name().to_string(),
                t.dtype().code(),
                t.shape().dims().to_vec(),
                t.bytes().to_vec(),
            )
        })
        .collect();
    entries.extend((0..extra).map(|i| empty(format!("~dummy.{i:06}"))));
    build(&entries)
}

/// The indexed lookup on tables of every size around the stride
/// boundaries: each stored name is found (the right entry), each name
/// between, before or after them is not, and no lookup decodes more than
/// the 7 probes plus one stride.
#[test]
fn indexed_lookup_finds_exactly_the_stored_names_at_every_table_size() {
    for n in [
        0usize, 1, 2, 3, 63, 64, 65, 100, 127, 128, 129, 191, 640, 641, 1000, 4097,
    ] {
        // Even codes stored, odd ones are the gaps between them.
        let entries: Vec<Entry> = (0..n).map(|i| empty(format!("t{:06}", 2 * i))).collect();
        let bytes = build(&entries);
        let blob = Blob::parse(&bytes).unwrap_or_else(|e| panic!("{n}: {e}"));
        let bound = 7 + n.div_ceil(diffrefiner::format::LOOKUP_MARKS).max(1);
        for i in 0..=2 * n {
            let name = format!("t{i:06}");
            let t = blob.tensor(&name);
            if i % 2 == 0 && i < 2 * n {
                let t = t.unwrap_or_else(|e| panic!("{n}: {name}: {e}"));
                assert_eq!((t.name(), t.index()), (name.as_str(), i / 2));
            } else {
                assert!(t.is_err(), "{n}: {name} found");
            }
            let d = blob.lookup_decodes(&name);
            assert!(d <= bound, "{n}: {name}: {d} decodes > {bound}");
            // The suffix form agrees.
            let (base, suffix) = name.split_at(3);
            assert_eq!(
                blob.tensor_with_suffix(base, suffix)
                    .map(|t| t.index())
                    .ok(),
                blob.tensor(&name).map(|t| t.index()).ok()
            );
        }
        for name in ["", "a", "t", "t0000000", "u", "~"] {
            assert!(blob.tensor(name).is_err(), "{n}: {name:?} found");
        }
    }
}

/// Defect 8: 50 000 dummy table entries took a load from ~20 ms to ~2 s
/// (every lookup scanned the table). A table above `MAX_TENSORS` is now
/// rejected from the header alone, before any table entry is decoded.
#[test]
fn a_table_above_the_entry_bound_is_rejected_from_the_header() {
    for file in [INT8, F32] {
        let bytes = weights(file);
        let n = Blob::parse(&bytes).unwrap().tensor_count();
        let b = with_dummy_entries(&bytes, 50_000);
        assert_eq!(
            load_err(&b, file),
            FormatError::TooManyTensors {
                count: (n + 50_000) as u32,
                max: MAX_TENSORS,
            }
        );
        // Exactly one entry too many.
        let b = with_dummy_entries(&bytes, MAX_TENSORS as usize + 1 - n);
        assert!(matches!(
            load_err(&b, file),
            FormatError::TooManyTensors { .. }
        ));
    }
}

/// Defect 8, within the bound: a table of exactly `MAX_TENSORS` entries
/// loads, and every lookup — each tensor of the network, and names that
/// are missing — decodes at most `MAX_LOOKUP_DECODES` entries (a linear
/// scan decoded up to 16 384).
#[test]
fn lookups_in_a_full_table_decode_a_bounded_number_of_entries() {
    let bytes = weights(INT8);
    let n = Blob::parse(&bytes).unwrap().tensor_count();
    let full = with_dummy_entries(&bytes, MAX_TENSORS as usize - n);
    load(&full).expect("a table of MAX_TENSORS entries loads");
    let blob = Blob::parse(&full).unwrap();
    assert_eq!(blob.tensor_count(), MAX_TENSORS as usize);
    let mut most = 0;
    let stored: std::collections::HashSet<String> =
        blob.tensors().map(|t| t.name().to_string()).collect();
    let mut names: Vec<String> = blob.tensors().map(|t| t.name().to_string()).collect();
    names.extend(["", "a", "act.", "zzz", "~", "~dummy.99", "\u{10FFFF}"].map(String::from));
    for name in &names {
        let d = blob.lookup_decodes(name);
        assert!(
            d <= MAX_LOOKUP_DECODES,
            "{name}: {d} entries decoded, bound {MAX_LOOKUP_DECODES}"
        );
        most = most.max(d);
        // The lookup finds exactly the tensors that exist.
        let found = blob.tensor(name).map(|t| t.name() == name);
        assert_eq!(found.is_ok(), stored.contains(name), "{name}");
        assert!(found.unwrap_or(true), "{name}");
    }
    // The committed blob itself: a handful of decodes per lookup.
    let own = Blob::parse(&bytes).unwrap();
    let own_most = own
        .tensors()
        .map(|t| own.lookup_decodes(t.name()))
        .max()
        .unwrap();
    println!(
        "{MAX_TENSORS} entries: at most {most} decodes per lookup (bound {MAX_LOOKUP_DECODES}); committed int8 blob ({n} entries): {own_most}"
    );
    assert!(own_most <= 7 + n.div_ceil(diffrefiner::format::LOOKUP_MARKS));
}
