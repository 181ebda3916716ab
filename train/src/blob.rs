//! Writer of the weight blob defined in `diffrefiner::format` (the core owns
//! the header, the table entry type and every constant; this module only
//! lays them out). Spec: `docs/WEIGHT_FORMAT.md`.
//!
//! ```
//! use diffrefiner_train::blob::BlobWriter;
//! let mut w = BlobWriter::new();
//! w.add_f32("head.weight", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])?
//!     .add_i32("head.bias", &[2], &[7, -8])?;
//! let bytes = w.finish();
//! let blob = diffrefiner::format::Blob::parse(&bytes)?;
//! assert_eq!(blob.tensor("head.bias")?.i32()?.get(1), Some(-8));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Output is canonical: the same tensors give the same bytes whatever the
//! order they were added in (entries sorted by name, data in table order).

use diffrefiner::config;
use diffrefiner::format::{
    crc32, f16, DType, Header, TableEntry, ALIGN, HEADER_LEN, MAX_NAME_LEN, MAX_RANK, MAX_TENSORS,
    SUFFIX_MULT, SUFFIX_SCALE, SUFFIX_SHIFT, VERSION,
};
use std::collections::BTreeMap;
use std::fmt;

/// Why a tensor was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WriteError {
    /// Empty, or longer than `MAX_NAME_LEN` bytes.
    BadName(String),
    /// A tensor of that name was already added.
    Duplicate(String),
    /// More than `MAX_RANK` dimensions.
    RankTooHigh {
        /// Tensor name.
        name: String,
        /// Its rank.
        rank: usize,
    },
    /// Element count of the shape differs from the data length.
    LengthMismatch {
        /// Tensor name.
        name: String,
        /// Declared shape.
        shape: Vec<usize>,
        /// Elements given.
        got: usize,
    },
    /// The blob would exceed the format's 32-bit offsets.
    TooLarge(String),
    /// The table would hold more than `MAX_TENSORS` entries (the reader's
    /// bound); the tensor named was refused.
    TooManyTensors(String),
}

impl fmt::Display for WriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadName(n) => write!(f, "tensor name {n:?} must be 1..={MAX_NAME_LEN} bytes"),
            Self::Duplicate(n) => write!(f, "tensor {n:?} added twice"),
            Self::RankTooHigh { name, rank } => {
                write!(f, "tensor {name:?}: rank {rank} above {MAX_RANK}")
            }
            Self::LengthMismatch { name, shape, got } => {
                write!(f, "tensor {name:?}: shape {shape:?} but {got} elements")
            }
            Self::TooLarge(n) => write!(f, "tensor {n:?}: blob would exceed 4 GiB"),
            Self::TooManyTensors(n) => {
                write!(
                    f,
                    "tensor {n:?}: a blob holds at most {MAX_TENSORS} tensors"
                )
            }
        }
    }
}

impl std::error::Error for WriteError {}

struct Pending {
    dtype: DType,
    dims: [u32; MAX_RANK],
    rank: u8,
    data: Vec<u8>,
}

/// Collects named tensors and lays them out as one blob.
pub struct BlobWriter {
    fingerprint: u64,
    tensors: BTreeMap<String, Pending>,
    /// Upper bound of the blob size so far, so `finish` cannot overflow u32.
    bound: u64,
}

impl fmt::Debug for BlobWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("BlobWriter")
            .field("fingerprint", &format_args!("{:#018x}", self.fingerprint))
            .field("tensors", &self.tensors.keys().collect::<Vec<_>>())
            .finish()
    }
}

impl Default for BlobWriter {
    fn default() -> Self {
        Self::new()
    }
}

/// Worst-case encoded size of one table entry (name + 2 bytes + 6 varints).
const MAX_ENTRY_LEN: u64 = 1 + MAX_NAME_LEN as u64 + 2 + 6 * 5;

fn align_up(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

impl BlobWriter {
    /// A writer for this build's configuration (`config::FINGERPRINT`).
    pub fn new() -> Self {
        Self::with_fingerprint(config::FINGERPRINT)
    }

    /// A writer stamping another fingerprint (tests, cross-config tools).
    pub fn with_fingerprint(fingerprint: u64) -> Self {
        Self {
            fingerprint,
            tensors: BTreeMap::new(),
            bound: HEADER_LEN as u64 + ALIGN as u64,
        }
    }

    /// Number of tensors added.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True before the first tensor.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    fn add(
        &mut self,
        name: &str,
        shape: &[usize],
        dtype: DType,
        count: usize,
        data: Vec<u8>,
    ) -> Result<&mut Self, WriteError> {
        if name.is_empty() || name.len() > MAX_NAME_LEN {
            return Err(WriteError::BadName(name.to_owned()));
        }
        if shape.len() > MAX_RANK {
            return Err(WriteError::RankTooHigh {
                name: name.to_owned(),
                rank: shape.len(),
            });
        }
        let elements = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if elements != Some(count) {
            return Err(WriteError::LengthMismatch {
                name: name.to_owned(),
                shape: shape.to_vec(),
                got: count,
            });
        }
        let bound = self.bound + MAX_ENTRY_LEN + 2 * ALIGN as u64 + data.len() as u64;
        if bound > u64::from(u32::MAX) {
            return Err(WriteError::TooLarge(name.to_owned()));
        }
        let mut dims = [0u32; MAX_RANK];
        for (d, &s) in dims.iter_mut().zip(shape) {
            // A zero-sized tensor can have one huge dimension: check each.
            *d = u32::try_from(s).map_err(|_| WriteError::TooLarge(name.to_owned()))?;
        }
        if self.tensors.contains_key(name) {
            return Err(WriteError::Duplicate(name.to_owned()));
        }
        if self.tensors.len() >= MAX_TENSORS as usize {
            return Err(WriteError::TooManyTensors(name.to_owned()));
        }
        self.bound = bound;
        self.tensors.insert(
            name.to_owned(),
            Pending {
                dtype,
                dims,
                rank: shape.len() as u8,
                data,
            },
        );
        Ok(self)
    }

    /// Adds an `F32` tensor.
    pub fn add_f32(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<&mut Self, WriteError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.add(name, shape, DType::F32, data.len(), bytes)
    }

    /// Adds an `F16` tensor.
    pub fn add_f16(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f16],
    ) -> Result<&mut Self, WriteError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.add(name, shape, DType::F16, data.len(), bytes)
    }

    /// Adds `f32` values stored as `F16` (round to nearest even, as `half` does).
    pub fn add_f32_as_f16(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<&mut Self, WriteError> {
        let h: Vec<f16> = data.iter().map(|&v| f16::from_f32(v)).collect();
        self.add_f16(name, shape, &h)
    }

    /// Adds an `I8` tensor.
    pub fn add_i8(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[i8],
    ) -> Result<&mut Self, WriteError> {
        let bytes = data.iter().map(|&v| v as u8).collect();
        self.add(name, shape, DType::I8, data.len(), bytes)
    }

    /// Adds an `I32` tensor.
    pub fn add_i32(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[i32],
    ) -> Result<&mut Self, WriteError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.add(name, shape, DType::I32, data.len(), bytes)
    }

    /// Adds a per-output-channel quantised weight as the format's four
    /// tensors: `name` (I8, `shape`, output channels = `shape[0]`),
    /// `name.scale` (F32), `name.mult` and `name.shift` (I32), each of
    /// `[shape[0]]` elements. Either all four are added or none.
    pub fn add_quantized(
        &mut self,
        name: &str,
        shape: &[usize],
        q: &[i8],
        scale: &[f32],
        mult: &[i32],
        shift: &[i32],
    ) -> Result<&mut Self, WriteError> {
        let channels = shape.first().copied().unwrap_or(1);
        let scale_name = format!("{name}{SUFFIX_SCALE}");
        let mult_name = format!("{name}{SUFFIX_MULT}");
        let shift_name = format!("{name}{SUFFIX_SHIFT}");
        // Validate everything on a scratch writer first so a failure adds nothing.
        let mut scratch = Self {
            fingerprint: self.fingerprint,
            tensors: BTreeMap::new(),
            bound: self.bound,
        };
        scratch
            .add_i8(name, shape, q)?
            .add_f32(&scale_name, &[channels], scale)?
            .add_i32(&mult_name, &[channels], mult)?
            .add_i32(&shift_name, &[channels], shift)?;
        for n in scratch.tensors.keys() {
            if self.tensors.contains_key(n) {
                return Err(WriteError::Duplicate(n.clone()));
            }
        }
        if self.tensors.len() + scratch.tensors.len() > MAX_TENSORS as usize {
            return Err(WriteError::TooManyTensors(name.to_owned()));
        }
        self.bound = scratch.bound;
        self.tensors.append(&mut scratch.tensors);
        Ok(self)
    }

    /// Table entries and the encoded table for data laid out from `data_start`.
    fn layout(&self, data_start: usize) -> (Vec<TableEntry<'_>>, Vec<u8>) {
        let mut pos = data_start;
        let mut entries = Vec::with_capacity(self.tensors.len());
        let mut table = Vec::new();
        for (name, t) in &self.tensors {
            pos = align_up(pos);
            let e = TableEntry {
                name,
                dtype: t.dtype.code(),
                rank: t.rank,
                dims: t.dims,
                offset: pos as u32,
                len: t.data.len() as u32,
            };
            table = postcard::to_extend(&e, table).expect("postcard into a Vec cannot fail");
            entries.push(e);
            pos += t.data.len();
        }
        (entries, table)
    }

    /// The blob: header, table (at offset 64), then each tensor's data on a
    /// 16-byte boundary in table order, zero padding, total a multiple of 16.
    pub fn finish(&self) -> Vec<u8> {
        // Offsets are varints in the table, so the table's length depends on
        // where the data start, which depends on the table's length: iterate
        // to the fixed point (lengths only grow, so this ends within a few rounds).
        let mut data_start = align_up(HEADER_LEN);
        let (entries, table) = loop {
            let (entries, table) = self.layout(data_start);
            let need = align_up(HEADER_LEN + table.len());
            if need <= data_start {
                break (entries, table);
            }
            data_start = need;
        };
        let end = entries
            .last()
            .map_or(data_start, |e| (e.offset + e.len) as usize);
        let mut out = vec![0u8; align_up(end)];
        out[HEADER_LEN..HEADER_LEN + table.len()].copy_from_slice(&table);
        for (e, t) in entries.iter().zip(self.tensors.values()) {
            let at = e.offset as usize;
            out[at..at + t.data.len()].copy_from_slice(&t.data);
        }
        let header = Header {
            version: VERSION,
            fingerprint: self.fingerprint,
            payload_len: (out.len() - HEADER_LEN) as u32,
            payload_crc: crc32(&out[HEADER_LEN..]),
            tensor_count: entries.len() as u32,
            table_offset: HEADER_LEN as u32,
            table_len: table.len() as u32,
        };
        out[..HEADER_LEN].copy_from_slice(&header.to_bytes());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use diffrefiner::format::{header_field, Blob, FormatError, TensorName};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A blob with every dtype, a quantised tensor, a scalar, an empty tensor
    /// and a maximal name, plus the values that went in.
    struct Sample {
        bytes: Vec<u8>,
        f32s: Vec<f32>,
        f16s: Vec<f32>,
        i8s: Vec<i8>,
        i32s: Vec<i32>,
    }

    const LONG: &str = "a_name_of_exactly_forty_eight_bytes_0123456789ab";

    fn sample() -> Sample {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut f32s: Vec<f32> = (0..24).map(|_| rng.gen_range(-4.0..4.0)).collect();
        // Special values must survive bit for bit.
        f32s[0] = f32::NAN;
        f32s[1] = -0.0;
        f32s[2] = f32::INFINITY;
        f32s[3] = f32::MIN_POSITIVE / 2.0; // subnormal
        let f16s: Vec<f32> = (0..6).map(|i| (i as f32 - 2.5) * 0.75).collect(); // exact in f16
        let i8s: Vec<i8> = (0..12).map(|_| rng.gen()).collect();
        let i32s: Vec<i32> = vec![i32::MIN, -1, 0, 1, i32::MAX];
        let mut w = BlobWriter::new();
        // Added out of name order on purpose.
        w.add_f32("perception.conv1.weight", &[2, 3, 2, 2], &f32s)
            .unwrap()
            .add_i32("perception.conv1.bias", &[5], &i32s)
            .unwrap()
            .add_f32_as_f16("half.w", &[2, 3], &f16s)
            .unwrap()
            .add_quantized(
                "q.w",
                &[3, 4],
                &i8s,
                &[0.5, 0.25, 0.125],
                &[1 << 30, 3, -4],
                &[-1, 0, 5],
            )
            .unwrap()
            .add_f32("scalar", &[], &[42.0])
            .unwrap()
            .add_i8("empty", &[0, 7], &[])
            .unwrap()
            .add_i8(LONG, &[1], &[-3])
            .unwrap();
        Sample {
            bytes: w.finish(),
            f32s,
            f16s,
            i8s,
            i32s,
        }
    }

    fn header(b: &[u8]) -> Header {
        Header::from_bytes(b).unwrap()
    }

    /// Recomputes the payload CRC and writes `h` (with it) back.
    fn reseal(b: &mut [u8], mut h: Header) {
        h.payload_crc = crc32(&b[HEADER_LEN..]);
        b[..HEADER_LEN].copy_from_slice(&h.to_bytes());
    }

    /// Decodes the table with the core's entry type, lets `edit` change the
    /// entries, re-encodes them in place (the table may shrink or grow into
    /// the padding before the data) and reseals the blob.
    fn edit_table(bytes: &[u8], edit: impl FnOnce(&mut Vec<TableEntry<'_>>)) -> Vec<u8> {
        let h = header(bytes);
        let table_end = HEADER_LEN + h.table_len as usize;
        let mut rest = &bytes[HEADER_LEN..table_end];
        let mut entries = Vec::new();
        while !rest.is_empty() {
            let (e, tail) = postcard::take_from_bytes::<TableEntry>(rest).unwrap();
            entries.push(e);
            rest = tail;
        }
        let first_data = entries.iter().map(|e| e.offset as usize).min().unwrap();
        edit(&mut entries);
        let mut table = Vec::new();
        for e in &entries {
            table = postcard::to_extend(e, table).unwrap();
        }
        assert!(
            HEADER_LEN + table.len() <= first_data,
            "edited table overruns data"
        );
        let mut out = bytes.to_vec();
        out[HEADER_LEN..first_data].fill(0);
        out[HEADER_LEN..HEADER_LEN + table.len()].copy_from_slice(&table);
        let mut h2 = h;
        h2.table_len = table.len() as u32;
        h2.tensor_count = entries.len() as u32;
        reseal(&mut out, h2);
        out
    }

    #[test]
    fn round_trip_reads_every_tensor_exactly() {
        let s = sample();
        let blob = Blob::parse(&s.bytes).unwrap();
        assert_eq!(blob.tensor_count(), 10);
        assert_eq!(s.bytes.len() % ALIGN, 0);

        let w = blob.tensor("perception.conv1.weight").unwrap();
        w.shape_check(&[2, 3, 2, 2]).unwrap();
        let got: Vec<u32> = w.f32().unwrap().iter().map(f32::to_bits).collect();
        let want: Vec<u32> = s.f32s.iter().map(|v| v.to_bits()).collect();
        assert_eq!(got, want);

        let b = blob.tensor("perception.conv1.bias").unwrap();
        assert_eq!(b.i32().unwrap().iter().collect::<Vec<_>>(), s.i32s);

        let h = blob.tensor("half.w").unwrap();
        h.shape_check(&[2, 3]).unwrap();
        assert_eq!(
            h.f16().unwrap().iter().map(f16::to_f32).collect::<Vec<_>>(),
            s.f16s
        );

        let q = blob.quantized("q.w").unwrap();
        assert_eq!(q.weight, &s.i8s[..]);
        assert_eq!(q.shape.dims(), &[3, 4]);
        assert_eq!(q.scale.iter().collect::<Vec<_>>(), [0.5, 0.25, 0.125]);
        assert_eq!(q.mult.iter().collect::<Vec<_>>(), [1 << 30, 3, -4]);
        assert_eq!(q.shift.iter().collect::<Vec<_>>(), [-1, 0, 5]);

        assert_eq!(
            blob.tensor("scalar").unwrap().f32().unwrap().get(0),
            Some(42.0)
        );
        let e = blob.tensor("empty").unwrap();
        assert!(e.is_empty());
        e.shape_check(&[0, 7]).unwrap();
        assert_eq!(blob.tensor(LONG).unwrap().as_i8().unwrap(), &[-3]);

        // Table in bytewise name order; every tensor 16-aligned from the blob start.
        let names: Vec<&str> = blob.tensors().map(|t| t.name()).collect();
        let mut sorted = names.clone();
        sorted.sort_unstable();
        assert_eq!(names, sorted);
        let base = s.bytes.as_ptr() as usize;
        for t in blob.tensors() {
            assert_eq!(
                (t.bytes().as_ptr() as usize - base) % ALIGN,
                0,
                "{}",
                t.name()
            );
        }
    }

    #[test]
    fn crcs_match_an_independent_implementation() {
        let s = sample();
        let h = header(&s.bytes);
        assert_eq!(h.payload_crc, crc32fast::hash(&s.bytes[HEADER_LEN..]));
        let stored = u32::from_le_bytes(s.bytes[60..64].try_into().unwrap());
        assert_eq!(stored, crc32fast::hash(&s.bytes[..60]));
        assert_eq!(&s.bytes[..4], b"DFRW");
        assert_eq!(u16::from_le_bytes([s.bytes[4], s.bytes[5]]), 1);
        assert_eq!(
            u64::from_le_bytes(s.bytes[8..16].try_into().unwrap()),
            config::FINGERPRINT
        );
    }

    /// The reader rejects a table above `MAX_TENSORS` entries (issue 17.8),
    /// so the writer refuses the entry that would exceed it, and a full
    /// writer's blob parses.
    #[test]
    fn the_writer_refuses_more_tensors_than_the_reader_accepts() {
        let mut w = BlobWriter::new();
        for i in 0..MAX_TENSORS - 2 {
            w.add_i8(&format!("t{i:05}"), &[0], &[]).unwrap();
        }
        // A quantised weight adds four entries: all or none.
        let q = w.add_quantized("w", &[1], &[1], &[1.0], &[1 << 30], &[0]);
        assert_eq!(q.unwrap_err(), WriteError::TooManyTensors("w".into()));
        assert_eq!(w.len(), MAX_TENSORS as usize - 2);
        w.add_i8("y", &[0], &[])
            .unwrap()
            .add_i8("z", &[0], &[])
            .unwrap();
        assert_eq!(
            w.add_i8("zz", &[0], &[]).unwrap_err(),
            WriteError::TooManyTensors("zz".into())
        );
        let bytes = w.finish();
        assert_eq!(
            Blob::parse(&bytes).unwrap().tensor_count(),
            MAX_TENSORS as usize
        );
    }

    #[test]
    fn output_is_canonical() {
        let mut a = BlobWriter::new();
        a.add_i8("x", &[2], &[1, 2])
            .unwrap()
            .add_f32("y", &[1], &[3.0])
            .unwrap();
        let mut b = BlobWriter::new();
        b.add_f32("y", &[1], &[3.0])
            .unwrap()
            .add_i8("x", &[2], &[1, 2])
            .unwrap();
        assert_eq!(a.finish(), b.finish());
        assert_eq!(a.finish(), a.finish());
    }

    #[test]
    fn empty_writer_is_a_valid_blob() {
        let bytes = BlobWriter::new().finish();
        assert_eq!(bytes.len(), HEADER_LEN);
        let blob = Blob::parse(&bytes).unwrap();
        assert_eq!(blob.tensor_count(), 0);
        assert!(matches!(
            blob.tensor("x"),
            Err(FormatError::NotFound { .. })
        ));
    }

    #[test]
    fn large_offsets_reach_the_table_fixed_point() {
        // 300 tensors of 1000 f32: offsets up to ~1.2 MB need 3-byte varints,
        // so the table grows as the data move; the layout must still hold.
        let mut w = BlobWriter::new();
        for i in 0..300 {
            let v: Vec<f32> = (0..1000).map(|k| (i * 1000 + k) as f32).collect();
            w.add_f32(&format!("layer{i:03}.w"), &[10, 100], &v)
                .unwrap();
        }
        let bytes = w.finish();
        let blob = Blob::parse(&bytes).unwrap();
        assert_eq!(blob.tensor_count(), 300);
        for (i, t) in blob.tensors().enumerate() {
            assert_eq!(t.name(), format!("layer{i:03}.w"));
            assert_eq!(t.f32().unwrap().get(999), Some((i * 1000 + 999) as f32));
        }
        // The data start right after the table, padded to 16.
        let h = header(&bytes);
        let first = blob.tensors().next().unwrap();
        let first_off = first.bytes().as_ptr() as usize - bytes.as_ptr() as usize;
        assert_eq!(first_off, align_up(HEADER_LEN + h.table_len as usize));
    }

    #[test]
    fn writer_rejects_bad_tensors() {
        let mut w = BlobWriter::new();
        w.add_i8("a", &[1], &[0]).unwrap();
        assert_eq!(
            w.add_i8("a", &[1], &[0]).unwrap_err(),
            WriteError::Duplicate("a".into())
        );
        assert_eq!(
            w.add_i8("", &[1], &[0]).unwrap_err(),
            WriteError::BadName(String::new())
        );
        let long = "x".repeat(MAX_NAME_LEN + 1);
        assert_eq!(
            w.add_i8(&long, &[1], &[0]).unwrap_err(),
            WriteError::BadName(long.clone())
        );
        assert!(matches!(
            w.add_i8("r", &[1, 1, 1, 1, 1], &[0]),
            Err(WriteError::RankTooHigh { rank: 5, .. })
        ));
        assert!(matches!(
            w.add_f32("m", &[2, 2], &[0.0; 3]),
            Err(WriteError::LengthMismatch { got: 3, .. })
        ));
        assert!(matches!(
            w.add_i8("z", &[0, 1 << 33], &[]),
            Err(WriteError::TooLarge(_))
        ));
        // A quantised tensor whose companion collides adds nothing.
        w.add_f32("q.scale", &[1], &[1.0]).unwrap();
        assert_eq!(
            w.add_quantized("q", &[1], &[1], &[1.0], &[1], &[0])
                .unwrap_err(),
            WriteError::Duplicate("q.scale".into())
        );
        assert!(matches!(
            w.add_quantized("p", &[2], &[1, 2], &[1.0], &[1, 1], &[0, 0]),
            Err(WriteError::LengthMismatch { .. })
        ));
        assert_eq!(w.len(), 2);
        let bytes = w.finish();
        let blob = Blob::parse(&bytes).unwrap();
        assert!(blob.tensor("q").is_err() && blob.tensor("p").is_err());
    }

    #[test]
    fn header_corruptions() {
        let good = sample().bytes;
        let mut b = good.clone();
        b[1] ^= 0x20;
        assert_eq!(
            Blob::parse(&b).unwrap_err(),
            FormatError::BadMagic { found: *b"DfRW" }
        );

        let mut b = good.clone();
        b[header_field::VERSION..header_field::VERSION + 2].copy_from_slice(&7u16.to_le_bytes());
        assert_eq!(
            Blob::parse(&b).unwrap_err(),
            FormatError::UnsupportedVersion {
                found: 7,
                supported: VERSION
            }
        );

        let other = config::FINGERPRINT.wrapping_add(1);
        let mut w = BlobWriter::with_fingerprint(other);
        w.add_i8("a", &[1], &[1]).unwrap();
        assert_eq!(
            Blob::parse(&w.finish()).unwrap_err(),
            FormatError::FingerprintMismatch {
                blob: other,
                expected: config::FINGERPRINT
            }
        );

        // Every single-bit flip in the header is a header error.
        for bit in 0..HEADER_LEN * 8 {
            let mut b = good.clone();
            b[bit / 8] ^= 1 << (bit % 8);
            let e = Blob::parse(&b).unwrap_err();
            let ok = match bit / 8 {
                0..=3 => matches!(e, FormatError::BadMagic { .. }),
                4 | 5 => matches!(e, FormatError::UnsupportedVersion { .. }),
                _ => matches!(e, FormatError::HeaderCrc { .. }),
            };
            assert!(ok, "bit {bit}: {e:?}");
        }
    }

    #[test]
    fn truncation_trailing_and_payload_flips() {
        let good = sample().bytes;
        let n = good.len();
        for len in 0..n {
            let e = Blob::parse(&good[..len]).unwrap_err();
            let want = if len < HEADER_LEN {
                FormatError::TooShort {
                    len,
                    need: HEADER_LEN,
                }
            } else {
                FormatError::Truncated {
                    declared: n - HEADER_LEN,
                    actual: len - HEADER_LEN,
                }
            };
            assert_eq!(e, want, "len {len}");
        }
        let mut b = good.clone();
        b.push(0);
        assert_eq!(
            Blob::parse(&b).unwrap_err(),
            FormatError::TrailingBytes {
                declared: n - HEADER_LEN,
                actual: n - HEADER_LEN + 1
            }
        );
        // One flipped bit anywhere in the payload (table, padding or data).
        for at in HEADER_LEN..n {
            let mut b = good.clone();
            b[at] ^= 1 << (at % 8);
            let e = Blob::parse(&b).unwrap_err();
            assert!(
                matches!(e, FormatError::PayloadCrc { stored, computed } if stored != computed),
                "byte {at}: {e:?}"
            );
        }
    }

    #[test]
    fn crafted_tables_with_valid_crc() {
        let good = sample().bytes;
        // Unchanged re-encoding is still valid (the helper itself is sound).
        assert!(Blob::parse(&edit_table(&good, |_| {})).is_ok());

        let b = edit_table(&good, |es| es[2].offset = good.len() as u32);
        assert!(
            matches!(
                Blob::parse(&b),
                Err(FormatError::OutOfRange { index: 2, .. })
            ),
            "{:?}",
            Blob::parse(&b)
        );
        let b = edit_table(&good, |es| es[2].len += 4); // no longer dtype size × elements
        assert!(matches!(
            Blob::parse(&b),
            Err(FormatError::ByteLength { index: 2, .. })
        ));
        let b = edit_table(&good, |es| es[2].offset += 4);
        assert!(
            matches!(Blob::parse(&b), Err(FormatError::Misaligned { index: 2, offset, .. }) if offset % 16 == 4)
        );
        // Two tensors given the same name (`q.w.scale` renamed to `q.w.mult`).
        let b = edit_table(&good, |es| {
            let (i, j) = (
                es.iter().position(|e| e.name == "q.w.mult").unwrap(),
                es.iter().position(|e| e.name == "q.w.shift").unwrap(),
            );
            assert_eq!(j, i + 2); // q.w.mult, q.w.scale, q.w.shift
            es[i + 1].name = es[i].name;
        });
        match Blob::parse(&b).unwrap_err() {
            FormatError::DuplicateName { name, .. } => {
                assert_eq!(name, TensorName::new("q.w.mult"))
            }
            e => panic!("{e:?}"),
        }
        let b = edit_table(&good, |es| es.swap(0, 1));
        assert!(matches!(
            Blob::parse(&b),
            Err(FormatError::UnsortedNames { index: 1, .. })
        ));
        // Data pointing into the table.
        let b = edit_table(&good, |es| es[0].offset = HEADER_LEN as u32);
        assert!(matches!(
            Blob::parse(&b),
            Err(FormatError::Overlap { index: 0, .. })
        ));
        // Two tensors sharing bytes.
        let b = edit_table(&good, |es| {
            es[3].offset = es[2].offset;
            es[3].dtype = es[2].dtype;
            es[3].rank = es[2].rank;
            es[3].dims = es[2].dims;
            es[3].len = es[2].len;
        });
        assert!(matches!(
            Blob::parse(&b),
            Err(FormatError::Overlap { index: 3, .. })
        ));
        let b = edit_table(&good, |es| es[0].dtype = 4);
        assert!(matches!(
            Blob::parse(&b),
            Err(FormatError::UnknownDType { index: 0, code: 4 })
        ));
        let b = edit_table(&good, |es| {
            es.pop();
        });
        // One entry fewer than the original count is fine once the count matches.
        assert!(Blob::parse(&b).is_ok());
    }

    #[test]
    fn random_corruption_never_panics() {
        let good = sample().bytes;
        let h = header(&good);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut kinds = BTreeMap::new();
        for _ in 0..3000 {
            let mut b = good.clone();
            for _ in 0..rng.gen_range(1..4) {
                let at = rng.gen_range(HEADER_LEN..HEADER_LEN + h.table_len as usize + 8);
                b[at] = rng.gen();
            }
            reseal(&mut b, h);
            match Blob::parse(&b) {
                Ok(blob) => {
                    for t in blob.tensors() {
                        let _ = (
                            t.as_i8(),
                            t.f32().map(|f| f.iter().count()),
                            blob.quantized(t.name()),
                        );
                    }
                    *kinds.entry("ok".to_string()).or_insert(0) += 1;
                }
                Err(e) => {
                    let name = format!("{e:?}");
                    let kind = name.split([' ', '{']).next().unwrap_or("").to_string();
                    assert!(!e.to_string().is_empty());
                    *kinds.entry(kind).or_insert(0) += 1;
                }
            }
        }
        // The corruptions reach the table checks, not just the CRC.
        assert!(kinds.contains_key("TableDecode"), "{kinds:?}");
        assert!(kinds.len() >= 4, "{kinds:?}");
    }
}
