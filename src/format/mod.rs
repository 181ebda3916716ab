//! The weight blob: the one file format that carries trained weights from the
//! trainer (`diffrefiner-train`, which writes it with these same types) to
//! the runtime, read in place from a `&[u8]` without copying or allocating.
//!
//! Layout (all integers little-endian; full spec in `docs/WEIGHT_FORMAT.md`):
//!
//! ```text
//! [0, 64)            Header (fixed, see `Header`)
//! [64, 64+payload)   payload: the tensor table (postcard `TableEntry`s, sorted
//!                    by name) and the tensor data, each tensor's data starting
//!                    on a 16-byte boundary from the blob start, in table order
//! ```
//!
//! Reading: [`Blob::parse`] validates everything once (header, fingerprint,
//! lengths, CRCs, every table entry); afterwards [`Blob::tensor`] looks a
//! tensor up by name and hands out a [`TensorView`]. The table has
//! variable-length entries, so parse remembers the table offset of every
//! `stride`-th entry ([`LOOKUP_MARKS`] marks): a lookup binary-searches the
//! marks, then scans at most one stride, never more than
//! [`MAX_LOOKUP_DECODES`] entries decoded (the table holds at most
//! [`MAX_TENSORS`] entries).
//!
//! Element access: `i8` data are handed out as `&[i8]` in place (one
//! reinterpretation of `&[u8]`, sound for any address). `f32`, `f16` and
//! `i32` data are read per element with `from_le_bytes` through
//! [`LeSlice`], which is endian-correct on every target, needs no `unsafe`
//! and no alignment of the blob in memory, and compiles to a plain load on
//! little-endian targets. The 16-byte alignment of offsets is kept anyway so
//! that a blob placed on a 16-byte boundary (see [`Aligned`] /
//! [`aligned_bytes!`](crate::aligned_bytes)) has every tensor aligned in memory
//! for kernels that want wide loads.
//!
//! Quantised tensors: an `I8` weight tensor `W` (output channels = its first
//! dimension) is accompanied by separate named tensors `W.scale` (F32,
//! per-channel dequantisation scale), `W.mult` and `W.shift` (I32,
//! precomputed requantisation multiplier and shift), each of shape
//! `[channels]`; see [`Blob::quantized`].

pub mod crc32;
mod error;
#[cfg(test)]
mod tests;

pub use crc32::{crc32, Crc32};
pub use error::{FormatError, Shape, TensorName};
pub use half::f16;

use crate::config;
use core::marker::PhantomData;
use serde::{Deserialize, Serialize};

/// First four bytes of every blob.
pub const MAGIC: [u8; 4] = *b"DFRW";
/// The format version this crate reads and writes.
pub const VERSION: u16 = 1;
/// Length of the fixed header.
pub const HEADER_LEN: usize = 64;
/// Every tensor's data start at a multiple of this many bytes from the blob start.
pub const ALIGN: usize = 16;
/// Longest tensor name, in UTF-8 bytes.
pub const MAX_NAME_LEN: usize = 64;
/// Most dimensions a tensor may have.
pub const MAX_RANK: usize = 4;
/// Most entries a tensor table may have ([`FormatError::TooManyTensors`]
/// beyond). The int8 network blob has about a thousand, the reference file
/// 17 per scene; the bound keeps parse and every lookup bounded (see
/// [`MAX_LOOKUP_DECODES`]).
pub const MAX_TENSORS: u32 = 16_384;
/// Table entries whose offsets parse keeps for lookup (every `stride`-th
/// entry, `stride = ⌈tensor_count / LOOKUP_MARKS⌉`).
pub const LOOKUP_MARKS: usize = 64;
/// Most table entries one lookup decodes: a binary search over the
/// [`LOOKUP_MARKS`] marks (⌈log₂(64 + 1)⌉ = 7 probes) plus one stride of at
/// most ⌈[`MAX_TENSORS`] / [`LOOKUP_MARKS`]⌉ = 256 entries.
pub const MAX_LOOKUP_DECODES: usize = 7 + (MAX_TENSORS as usize).div_ceil(LOOKUP_MARKS);
/// Suffix of the per-output-channel `f32` scales of an `I8` tensor.
pub const SUFFIX_SCALE: &str = ".scale";
/// Suffix of the per-output-channel requantisation multipliers (`i32`).
pub const SUFFIX_MULT: &str = ".mult";
/// Suffix of the per-output-channel requantisation shifts (`i32`).
pub const SUFFIX_SHIFT: &str = ".shift";

/// Byte offsets of the header fields (each little-endian).
pub mod header_field {
    /// `[u8; 4]` magic.
    pub const MAGIC: usize = 0;
    /// `u16` format version.
    pub const VERSION: usize = 4;
    /// `u16` reserved, zero.
    pub const RESERVED0: usize = 6;
    /// `u64` config fingerprint.
    pub const FINGERPRINT: usize = 8;
    /// `u32` payload length (bytes after the header).
    pub const PAYLOAD_LEN: usize = 16;
    /// `u32` CRC-32 of the payload.
    pub const PAYLOAD_CRC: usize = 20;
    /// `u32` number of table entries.
    pub const TENSOR_COUNT: usize = 24;
    /// `u32` table offset from the blob start.
    pub const TABLE_OFFSET: usize = 28;
    /// `u32` table length in bytes.
    pub const TABLE_LEN: usize = 32;
    /// `[u8; 24]` reserved, zero.
    pub const RESERVED1: usize = 36;
    /// `u32` CRC-32 of header bytes `[0, 60)`.
    pub const HEADER_CRC: usize = 60;
}

/// Element type of a tensor. The discriminant is the code stored in the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DType {
    /// IEEE 754 binary32.
    F32 = 0,
    /// IEEE 754 binary16 (the f16-weight variant).
    F16 = 1,
    /// Signed 8-bit (quantised weights).
    I8 = 2,
    /// Signed 32-bit (biases, requantisation parameters).
    I32 = 3,
}

impl DType {
    /// The code stored in the table.
    pub const fn code(self) -> u8 {
        self as u8
    }

    /// The dtype of a stored code.
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::F32),
            1 => Some(Self::F16),
            2 => Some(Self::I8),
            3 => Some(Self::I32),
            _ => None,
        }
    }

    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Self::F32 | Self::I32 => 4,
            Self::F16 => 2,
            Self::I8 => 1,
        }
    }
}

/// The fixed 64-byte header, decoded. The magic and the header CRC are not
/// fields: [`Header::to_bytes`] writes them and [`Header::from_bytes`] checks them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version ([`VERSION`]).
    pub version: u16,
    /// Config fingerprint ([`config::FINGERPRINT`] of the build the weights are for).
    pub fingerprint: u64,
    /// Bytes after the header; the blob is exactly `HEADER_LEN + payload_len` long.
    pub payload_len: u32,
    /// CRC-32/IEEE of those bytes.
    pub payload_crc: u32,
    /// Number of table entries.
    pub tensor_count: u32,
    /// Table offset from the blob start.
    pub table_offset: u32,
    /// Table length in bytes.
    pub table_len: u32,
}

fn le_u16(h: &[u8; HEADER_LEN], at: usize) -> u16 {
    h.get(at..at + 2)
        .and_then(|s| s.try_into().ok())
        .map_or(0, u16::from_le_bytes)
}

fn le_u32(h: &[u8; HEADER_LEN], at: usize) -> u32 {
    h.get(at..at + 4)
        .and_then(|s| s.try_into().ok())
        .map_or(0, u32::from_le_bytes)
}

fn le_u64(h: &[u8; HEADER_LEN], at: usize) -> u64 {
    h.get(at..at + 8)
        .and_then(|s| s.try_into().ok())
        .map_or(0, u64::from_le_bytes)
}

fn put(h: &mut [u8; HEADER_LEN], at: usize, src: &[u8]) {
    if let Some(dst) = h.get_mut(at..at + src.len()) {
        dst.copy_from_slice(src);
    }
}

impl Header {
    /// The header bytes: magic, fields, zeroed reserved bytes and the header CRC.
    pub fn to_bytes(&self) -> [u8; HEADER_LEN] {
        use header_field as f;
        let mut h = [0u8; HEADER_LEN];
        put(&mut h, f::MAGIC, &MAGIC);
        put(&mut h, f::VERSION, &self.version.to_le_bytes());
        put(&mut h, f::FINGERPRINT, &self.fingerprint.to_le_bytes());
        put(&mut h, f::PAYLOAD_LEN, &self.payload_len.to_le_bytes());
        put(&mut h, f::PAYLOAD_CRC, &self.payload_crc.to_le_bytes());
        put(&mut h, f::TENSOR_COUNT, &self.tensor_count.to_le_bytes());
        put(&mut h, f::TABLE_OFFSET, &self.table_offset.to_le_bytes());
        put(&mut h, f::TABLE_LEN, &self.table_len.to_le_bytes());
        let crc = crc32(h.get(..f::HEADER_CRC).unwrap_or(&[]));
        put(&mut h, f::HEADER_CRC, &crc.to_le_bytes());
        h
    }

    /// Decodes the header at the start of `bytes`, checking in this order:
    /// length, magic, version, header CRC. (Magic and version come before
    /// the CRC because another file or another version need not have this
    /// layout at all.) Nothing beyond the header is looked at.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, FormatError> {
        use header_field as f;
        let h: &[u8; HEADER_LEN] = bytes.first_chunk().ok_or(FormatError::TooShort {
            len: bytes.len(),
            need: HEADER_LEN,
        })?;
        let mut magic = [0u8; 4];
        magic.copy_from_slice(h.get(..4).unwrap_or(&[0; 4]));
        if magic != MAGIC {
            return Err(FormatError::BadMagic { found: magic });
        }
        let version = le_u16(h, f::VERSION);
        if version != VERSION {
            return Err(FormatError::UnsupportedVersion {
                found: version,
                supported: VERSION,
            });
        }
        let stored = le_u32(h, f::HEADER_CRC);
        let computed = crc32(h.get(..f::HEADER_CRC).unwrap_or(&[]));
        if stored != computed {
            return Err(FormatError::HeaderCrc { stored, computed });
        }
        Ok(Self {
            version,
            fingerprint: le_u64(h, f::FINGERPRINT),
            payload_len: le_u32(h, f::PAYLOAD_LEN),
            payload_crc: le_u32(h, f::PAYLOAD_CRC),
            tensor_count: le_u32(h, f::TENSOR_COUNT),
            table_offset: le_u32(h, f::TABLE_OFFSET),
            table_len: le_u32(h, f::TABLE_LEN),
        })
    }
}

/// One tensor table entry as stored (postcard: `name` = varint length + UTF-8
/// bytes, `dtype` and `rank` = one byte each, `dims` = 4 varints, `offset`
/// and `len` = varints). The writer encodes these with postcard; the reader
/// decodes them borrowing `name` from the blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableEntry<'a> {
    /// Unique name, 1..=[`MAX_NAME_LEN`] UTF-8 bytes.
    pub name: &'a str,
    /// [`DType::code`].
    pub dtype: u8,
    /// Number of used `dims`, 0..=[`MAX_RANK`].
    pub rank: u8,
    /// Dimensions, outermost first; entries beyond `rank` are 0.
    pub dims: [u32; MAX_RANK],
    /// Data offset from the blob start, a multiple of [`ALIGN`].
    pub offset: u32,
    /// Data length in bytes = dtype size × product of dims.
    pub len: u32,
}

/// A 16-byte-aligned wrapper for bytes embedded in the binary, so a blob's
/// 16-byte-aligned offsets are aligned in memory too:
///
/// ```
/// use diffrefiner::format::Aligned;
/// static WEIGHTS: &Aligned<[u8]> = &Aligned(*b"bytes or include_bytes!(...)");
/// assert_eq!(WEIGHTS.0.as_ptr() as usize % 16, 0);
/// ```
///
/// The [`aligned_bytes!`](crate::aligned_bytes) macro does this for a file.
#[repr(C, align(16))]
pub struct Aligned<B: ?Sized>(pub B);

/// `aligned_bytes!("path")` is `include_bytes!("path")` placed on a 16-byte
/// boundary (see [`Aligned`]); it evaluates to `&'static [u8]`. The path is
/// relative to the file that invokes the macro, as with `include_bytes!`.
#[macro_export]
macro_rules! aligned_bytes {
    ($path:expr) => {{
        static ALIGNED: &$crate::format::Aligned<[u8]> =
            &$crate::format::Aligned(*include_bytes!($path));
        &ALIGNED.0
    }};
}

/// A parsed, fully validated weight blob borrowing its bytes.
#[derive(Clone, Copy, Debug)]
pub struct Blob<'a> {
    bytes: &'a [u8],
    header: Header,
    /// Table offsets (from the table start) of entries `0, stride, 2·stride, …`.
    marks: [u32; LOOKUP_MARKS],
    /// Entries per mark (≥ 1).
    stride: u32,
}

/// Which way a stored name lies from the requested one.
type NameOrder<'k> = &'k dyn Fn(&str) -> core::cmp::Ordering;

/// The table's byte range, for checking that no tensor overlaps it.
#[derive(Clone, Copy)]
struct TableRange {
    start: usize,
    end: usize,
}

impl<'a> Blob<'a> {
    /// Parses and validates `bytes` against this build's
    /// [`config::FINGERPRINT`]. Checks, in order: header length, magic,
    /// version, header CRC, fingerprint, tensor count (at most
    /// [`MAX_TENSORS`]), payload length (truncated /
    /// trailing bytes), payload CRC, table range, then every table entry
    /// (decodes, name, dtype, shape, byte length, alignment, range, no
    /// overlap, names unique and sorted), then no bytes left in the table.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, FormatError> {
        Self::parse_with_fingerprint(bytes, config::FINGERPRINT)
    }

    /// [`Blob::parse`] against an explicit fingerprint (for tools that
    /// inspect blobs of other configurations).
    pub fn parse_with_fingerprint(bytes: &'a [u8], fingerprint: u64) -> Result<Self, FormatError> {
        let header = Header::from_bytes(bytes)?;
        if header.fingerprint != fingerprint {
            return Err(FormatError::FingerprintMismatch {
                blob: header.fingerprint,
                expected: fingerprint,
            });
        }
        if header.tensor_count > MAX_TENSORS {
            return Err(FormatError::TooManyTensors {
                count: header.tensor_count,
                max: MAX_TENSORS,
            });
        }
        let payload = bytes.get(HEADER_LEN..).unwrap_or(&[]);
        let declared = header.payload_len as usize;
        if payload.len() < declared {
            return Err(FormatError::Truncated {
                declared,
                actual: payload.len(),
            });
        }
        if payload.len() > declared {
            return Err(FormatError::TrailingBytes {
                declared,
                actual: payload.len(),
            });
        }
        let computed = crc32(payload);
        if computed != header.payload_crc {
            return Err(FormatError::PayloadCrc {
                stored: header.payload_crc,
                computed,
            });
        }
        let mut blob = Self {
            bytes,
            header,
            marks: [0; LOOKUP_MARKS],
            stride: header.tensor_count.div_ceil(LOOKUP_MARKS as u32).max(1),
        };
        let table = blob.table_bytes()?;
        let range = blob.table_range();

        let mut rest = table;
        let mut prev_name: Option<&str> = None;
        let mut prev_end = HEADER_LEN;
        for index in 0..header.tensor_count {
            if index.is_multiple_of(blob.stride) {
                // `table_len` is a u32, so the offset fits.
                let at = (table.len() - rest.len()) as u32;
                if let Some(m) = blob.marks.get_mut((index / blob.stride) as usize) {
                    *m = at;
                }
            }
            let (entry, tail) = decode_entry(rest, index)?;
            rest = tail;
            let view = blob.view(&entry, index, range)?;
            if !view.bytes.is_empty() {
                if (entry.offset as usize) < prev_end {
                    return Err(FormatError::Overlap {
                        index,
                        name: TensorName::new(view.name),
                        offset: entry.offset,
                    });
                }
                prev_end = entry.offset as usize + view.bytes.len();
            }
            if let Some(prev) = prev_name {
                if view.name == prev {
                    return Err(FormatError::DuplicateName {
                        index,
                        name: TensorName::new(view.name),
                    });
                }
                if view.name.as_bytes() < prev.as_bytes() {
                    return Err(FormatError::UnsortedNames {
                        index,
                        name: TensorName::new(view.name),
                    });
                }
            }
            prev_name = Some(view.name);
        }
        if !rest.is_empty() {
            return Err(FormatError::TableTrailing { unused: rest.len() });
        }
        Ok(blob)
    }

    fn table_range(&self) -> TableRange {
        let start = self.header.table_offset as usize;
        TableRange {
            start,
            end: start.saturating_add(self.header.table_len as usize),
        }
    }

    fn table_bytes(&self) -> Result<&'a [u8], FormatError> {
        let r = self.table_range();
        if r.start < HEADER_LEN {
            return Err(self.table_out_of_range());
        }
        self.bytes
            .get(r.start..r.end)
            .ok_or_else(|| self.table_out_of_range())
    }

    fn table_out_of_range(&self) -> FormatError {
        FormatError::TableOutOfRange {
            offset: self.header.table_offset,
            len: self.header.table_len,
            blob_len: self.bytes.len(),
        }
    }

    /// Validates one entry on its own (everything but ordering) and views it.
    fn view(
        &self,
        e: &TableEntry<'a>,
        index: u32,
        table: TableRange,
    ) -> Result<TensorView<'a>, FormatError> {
        if e.name.is_empty() || e.name.len() > MAX_NAME_LEN {
            return Err(FormatError::BadName {
                index,
                len: e.name.len(),
            });
        }
        let name = || TensorName::new(e.name);
        let dtype = DType::from_code(e.dtype).ok_or(FormatError::UnknownDType {
            index,
            code: e.dtype,
        })?;
        let rank = usize::from(e.rank);
        let shape = e
            .dims
            .get(..rank)
            .and_then(Shape::new)
            .filter(|_| e.dims.iter().skip(rank).all(|&d| d == 0))
            .ok_or(FormatError::BadShape {
                index,
                rank: e.rank,
            })?;
        let expected = shape
            .num_elements()
            .and_then(|n| n.checked_mul(dtype.size() as u64))
            .unwrap_or(u64::MAX);
        if expected != u64::from(e.len) {
            return Err(FormatError::ByteLength {
                index,
                name: name(),
                expected,
                actual: e.len,
            });
        }
        if !(e.offset as usize).is_multiple_of(ALIGN) {
            return Err(FormatError::Misaligned {
                index,
                name: name(),
                offset: e.offset,
            });
        }
        let start = e.offset as usize;
        let end = start.saturating_add(e.len as usize);
        let data = self
            .bytes
            .get(start..end)
            .filter(|_| start >= HEADER_LEN)
            .ok_or_else(|| FormatError::OutOfRange {
                index,
                name: name(),
                offset: e.offset,
                len: e.len,
                blob_len: self.bytes.len(),
            })?;
        if !data.is_empty() && start < table.end && table.start < end {
            return Err(FormatError::Overlap {
                index,
                name: name(),
                offset: e.offset,
            });
        }
        Ok(TensorView {
            name: e.name,
            dtype,
            shape,
            index,
            bytes: data,
        })
    }

    /// The decoded header.
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The whole blob.
    pub fn as_bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Number of tensors.
    pub fn tensor_count(&self) -> usize {
        self.header.tensor_count as usize
    }

    /// All tensors in table (name) order.
    pub fn tensors(&self) -> Tensors<'a> {
        Tensors {
            blob: *self,
            rest: self.table_bytes().unwrap_or(&[]),
            index: 0,
        }
    }

    /// Number of marks in use.
    fn mark_count(&self) -> usize {
        (self.header.tensor_count.div_ceil(self.stride) as usize).min(LOOKUP_MARKS)
    }

    /// The tensor whose name `order` finds `Equal`, and the number of table
    /// entries decoded (≤ [`MAX_LOOKUP_DECODES`]). The table is sorted
    /// (checked at parse): binary search over the marks for the last one
    /// not after the name, then a scan of at most one stride from it.
    fn lookup(&self, order: NameOrder<'_>) -> (Option<TensorView<'a>>, usize) {
        use core::cmp::Ordering::{Equal, Greater};
        let table = self.table_bytes().unwrap_or(&[]);
        let at = |mark: usize| {
            let off = self.marks.get(mark).map_or(usize::MAX, |&m| m as usize);
            table.get(off..).unwrap_or(&[])
        };
        let mut decodes = 0;
        // Invariant: marks before `lo` are not after the name, marks from
        // `hi` on are after it.
        let (mut lo, mut hi) = (0, self.mark_count());
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            decodes += 1;
            match decode_entry(at(mid), 0) {
                Ok((e, _)) if order(e.name) != Greater => lo = mid + 1,
                _ => hi = mid,
            }
        }
        let Some(mark) = lo.checked_sub(1) else {
            return (None, decodes);
        };
        let first = mark as u32 * self.stride;
        let mut rest = at(mark);
        let end = first
            .saturating_add(self.stride)
            .min(self.header.tensor_count);
        for index in first..end {
            decodes += 1;
            let Ok((entry, tail)) = decode_entry(rest, index) else {
                break;
            };
            match order(entry.name) {
                Equal => {
                    let view = self.view(&entry, index, self.table_range()).ok();
                    return (view, decodes);
                }
                Greater => break,
                _ => rest = tail,
            }
        }
        (None, decodes)
    }

    /// The tensor named `name`, or [`FormatError::NotFound`]. Decodes at
    /// most [`MAX_LOOKUP_DECODES`] table entries (no allocation).
    pub fn tensor(&self, name: &str) -> Result<TensorView<'a>, FormatError> {
        self.lookup(&|n: &str| n.as_bytes().cmp(name.as_bytes()))
            .0
            .ok_or(FormatError::NotFound {
                name: TensorName::new(name),
            })
    }

    /// The tensor named `base` followed by `suffix`, without building the string.
    pub fn tensor_with_suffix(
        &self,
        base: &str,
        suffix: &str,
    ) -> Result<TensorView<'a>, FormatError> {
        self.lookup(&|n: &str| n.bytes().cmp(base.bytes().chain(suffix.bytes())))
            .0
            .ok_or(FormatError::NotFound {
                name: TensorName::concat(base, suffix),
            })
    }

    /// Table entries decoded to look `name` up, found or not: the work of
    /// one [`Blob::tensor`] call, at most [`MAX_LOOKUP_DECODES`] (for tests
    /// of that bound).
    pub fn lookup_decodes(&self, name: &str) -> usize {
        self.lookup(&|n: &str| n.as_bytes().cmp(name.as_bytes())).1
    }

    /// The first `F32` or `F16` tensor holding a NaN or an infinity, as
    /// [`FormatError::NonFinite`] naming it and the element (the model
    /// loader rejects such weights: a NaN would otherwise flow into a
    /// plan, or be quantised to a zero point). One pass over the float
    /// data.
    pub fn check_finite(&self) -> Result<(), FormatError> {
        self.tensors().try_for_each(|t| t.check_finite())
    }

    /// The `I8` tensor `name` with its per-output-channel companions
    /// `name.scale` (F32), `name.mult` and `name.shift` (I32), each checked to
    /// have shape `[channels]` where channels is the weight's first dimension.
    pub fn quantized(&self, name: &str) -> Result<QuantizedView<'a>, FormatError> {
        let weight = self.tensor(name)?;
        weight.expect_dtype(DType::I8)?;
        let channels = weight.shape.dims().first().map_or(1, |&c| c as usize);
        let part = |suffix: &str, dtype: DType| -> Result<TensorView<'a>, FormatError> {
            let t = self.tensor_with_suffix(name, suffix)?;
            t.expect_dtype(dtype)?;
            t.shape_check(&[channels])?;
            Ok(t)
        };
        Ok(QuantizedView {
            scale: part(SUFFIX_SCALE, DType::F32)?.f32()?,
            mult: part(SUFFIX_MULT, DType::I32)?.i32()?,
            shift: part(SUFFIX_SHIFT, DType::I32)?.i32()?,
            weight: weight.as_i8()?,
            shape: weight.shape,
        })
    }
}

fn decode_entry(bytes: &[u8], index: u32) -> Result<(TableEntry<'_>, &[u8]), FormatError> {
    postcard::take_from_bytes::<TableEntry<'_>>(bytes)
        .map_err(|_| FormatError::TableDecode { index })
}

/// Iterator over a parsed blob's tensors, in table order.
#[derive(Clone, Debug)]
pub struct Tensors<'a> {
    blob: Blob<'a>,
    rest: &'a [u8],
    index: u32,
}

impl<'a> Iterator for Tensors<'a> {
    type Item = TensorView<'a>;

    fn next(&mut self) -> Option<TensorView<'a>> {
        if self.index >= self.blob.header.tensor_count {
            return None;
        }
        // Parse validated every entry, so neither step fails here; stop
        // quietly rather than panic if that were ever violated.
        let (entry, tail) = decode_entry(self.rest, self.index).ok()?;
        let view = self
            .blob
            .view(&entry, self.index, self.blob.table_range())
            .ok()?;
        self.rest = tail;
        self.index += 1;
        Some(view)
    }
}

/// One tensor of a blob: metadata plus its bytes, borrowed in place.
#[derive(Clone, Copy, Debug)]
pub struct TensorView<'a> {
    name: &'a str,
    dtype: DType,
    shape: Shape,
    index: u32,
    bytes: &'a [u8],
}

impl<'a> TensorView<'a> {
    /// The tensor's name.
    pub fn name(&self) -> &'a str {
        self.name
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Shape, outermost dimension first.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// Position in the table.
    pub fn index(&self) -> usize {
        self.index as usize
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.bytes.len() / self.dtype.size()
    }

    /// True for a tensor with no elements.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// The raw little-endian bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// `Ok` when the tensor's dtype is `dtype`, else [`FormatError::WrongDType`].
    pub fn expect_dtype(&self, dtype: DType) -> Result<(), FormatError> {
        if self.dtype == dtype {
            Ok(())
        } else {
            Err(FormatError::WrongDType {
                name: TensorName::new(self.name),
                expected: dtype,
                actual: self.dtype,
            })
        }
    }

    /// `Ok` when the shape is exactly `expected`, else
    /// [`FormatError::ShapeMismatch`] with both shapes.
    pub fn shape_check(&self, expected: &[usize]) -> Result<(), FormatError> {
        if self.shape.matches(expected) {
            Ok(())
        } else {
            Err(FormatError::ShapeMismatch {
                name: TensorName::new(self.name),
                expected: Shape::from_expected(expected),
                actual: self.shape,
            })
        }
    }

    /// `Ok` unless the tensor is `F32` or `F16` and holds a NaN or an
    /// infinity ([`FormatError::NonFinite`] with the first such element).
    pub fn check_finite(&self) -> Result<(), FormatError> {
        // Non-finite = all exponent bits set, on the raw little-endian bits.
        let bad = match self.dtype {
            DType::F32 => first_all_ones(self.bytes, |c: &[u8; 4]| {
                u32::from_le_bytes(*c) & 0x7F80_0000 == 0x7F80_0000
            }),
            DType::F16 => first_all_ones(self.bytes, |c: &[u8; 2]| {
                u16::from_le_bytes(*c) & 0x7C00 == 0x7C00
            }),
            DType::I8 | DType::I32 => None,
        };
        match bad {
            None => Ok(()),
            Some(element) => Err(FormatError::NonFinite {
                name: TensorName::new(self.name),
                element: element as u32,
            }),
        }
    }

    /// The `I8` data in place.
    pub fn as_i8(&self) -> Result<&'a [i8], FormatError> {
        self.expect_dtype(DType::I8)?;
        Ok(bytes_as_i8(self.bytes))
    }

    /// Typed little-endian element access (`f32`, [`struct@f16`] or `i32`).
    pub fn typed<T: LeScalar>(&self) -> Result<LeSlice<'a, T>, FormatError> {
        self.expect_dtype(T::DTYPE)?;
        Ok(LeSlice {
            bytes: self.bytes,
            _elem: PhantomData,
        })
    }

    /// The `F32` data.
    pub fn f32(&self) -> Result<LeSlice<'a, f32>, FormatError> {
        self.typed()
    }

    /// The `F16` data.
    pub fn f16(&self) -> Result<LeSlice<'a, f16>, FormatError> {
        self.typed()
    }

    /// The `I32` data.
    pub fn i32(&self) -> Result<LeSlice<'a, i32>, FormatError> {
        self.typed()
    }
}

/// Index of the first `N`-byte element for which `bad` holds. Elements
/// are tested in blocks without an early exit (so the common all-finite
/// case compiles to a branch per block, not per element).
fn first_all_ones<const N: usize>(bytes: &[u8], bad: impl Fn(&[u8; N]) -> bool) -> Option<usize> {
    const BLOCK: usize = 64;
    let elems = bytes.as_chunks::<N>().0;
    for (b, block) in elems.chunks(BLOCK).enumerate() {
        if block.iter().fold(false, |acc, c| acc | bad(c)) {
            return block.iter().position(&bad).map(|i| b * BLOCK + i);
        }
    }
    None
}

#[allow(unsafe_code)]
fn bytes_as_i8(bytes: &[u8]) -> &[i8] {
    // SAFETY: `i8` and `u8` have the same size (1) and alignment (1) and every
    // bit pattern is a valid `i8`, so the `bytes.len()` initialised bytes at
    // `bytes.as_ptr()` are a valid `[i8]` for any address; the result
    // borrows `bytes` immutably for the same lifetime, so no aliasing rule
    // changes. (std has no safe `&[u8]` -> `&[i8]` conversion.)
    unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<i8>(), bytes.len()) }
}

/// A scalar stored little-endian in a blob.
pub trait LeScalar: Copy + 'static {
    /// The dtype that stores it.
    const DTYPE: DType;
    /// Bytes per element.
    const SIZE: usize;
    /// Decodes one element from exactly `SIZE` bytes (zero if the length is wrong).
    fn from_le(chunk: &[u8]) -> Self;
}

impl LeScalar for f32 {
    const DTYPE: DType = DType::F32;
    const SIZE: usize = 4;
    fn from_le(chunk: &[u8]) -> Self {
        chunk.try_into().map_or(0.0, f32::from_le_bytes)
    }
}

impl LeScalar for i32 {
    const DTYPE: DType = DType::I32;
    const SIZE: usize = 4;
    fn from_le(chunk: &[u8]) -> Self {
        chunk.try_into().map_or(0, i32::from_le_bytes)
    }
}

impl LeScalar for f16 {
    const DTYPE: DType = DType::F16;
    const SIZE: usize = 2;
    fn from_le(chunk: &[u8]) -> Self {
        chunk.try_into().map_or(f16::ZERO, f16::from_le_bytes)
    }
}

/// Elements of type `T` stored little-endian in borrowed bytes, read one at
/// a time (no alignment needed, endian-correct on every target).
#[derive(Clone, Copy, Debug)]
pub struct LeSlice<'a, T> {
    bytes: &'a [u8],
    _elem: PhantomData<T>,
}

impl<'a, T: LeScalar> LeSlice<'a, T> {
    /// Elements stored in `bytes` (outside a blob: tests, inputs read from
    /// files), or `None` when the length is not a multiple of the element size.
    pub fn from_le_bytes(bytes: &'a [u8]) -> Option<Self> {
        bytes.len().is_multiple_of(T::SIZE).then_some(LeSlice {
            bytes,
            _elem: PhantomData,
        })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.bytes.len() / T::SIZE
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.bytes.len() < T::SIZE
    }

    /// Element `i`, or `None` past the end.
    pub fn get(&self, i: usize) -> Option<T> {
        let start = i.checked_mul(T::SIZE)?;
        self.bytes
            .get(start..start.checked_add(T::SIZE)?)
            .map(T::from_le)
    }

    /// All elements in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = T> + DoubleEndedIterator + Clone + 'a {
        self.bytes.chunks_exact(T::SIZE).map(T::from_le)
    }

    /// Elements `start..start + len` as a sub-slice (e.g. one output
    /// channel's row), or `None` when out of range.
    pub fn range(&self, start: usize, len: usize) -> Option<LeSlice<'a, T>> {
        let a = start.checked_mul(T::SIZE)?;
        let b = start.checked_add(len)?.checked_mul(T::SIZE)?;
        Some(LeSlice {
            bytes: self.bytes.get(a..b)?,
            _elem: PhantomData,
        })
    }

    /// The raw bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
}

/// An `I8` weight with its per-output-channel quantisation data.
#[derive(Clone, Copy, Debug)]
pub struct QuantizedView<'a> {
    /// The weight, in place, output-channel-major.
    pub weight: &'a [i8],
    /// Its shape (first dimension = output channels).
    pub shape: Shape,
    /// Per-channel dequantisation scale: `real = scale[c] × q`.
    pub scale: LeSlice<'a, f32>,
    /// Per-channel requantisation multiplier (Q31).
    pub mult: LeSlice<'a, i32>,
    /// Per-channel requantisation shift.
    pub shift: LeSlice<'a, i32>,
}

/// `a` followed by every part, as a tensor name (a too-long name comes out
/// truncated, is then not found, and the error says so).
pub(crate) fn join(parts: &[&str]) -> TensorName {
    parts.iter().fold(TensorName::new(""), |n, p| {
        TensorName::concat(n.as_str(), p)
    })
}
