//! Errors of the weight-blob reader, and the two small fixed-size value types
//! they carry (a tensor name and a shape) so that an error owns its details
//! without allocating or borrowing the blob.

use super::{DType, MAX_NAME_LEN, MAX_RANK};
use core::fmt;

/// A tensor name held in a fixed buffer of [`MAX_NAME_LEN`] bytes, so errors
/// can name a tensor without allocating. A longer input is cut at the last
/// UTF-8 character boundary that fits, and `truncated` says so.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct TensorName {
    bytes: [u8; MAX_NAME_LEN],
    len: u8,
    truncated: bool,
}

impl TensorName {
    /// Copies `name`, or as much of it as fits.
    pub fn new(name: &str) -> Self {
        Self::concat(name, "")
    }

    /// Copies `a` followed by `b` (a base name and a suffix), cut to fit.
    pub fn concat(a: &str, b: &str) -> Self {
        let mut out = Self {
            bytes: [0; MAX_NAME_LEN],
            len: 0,
            truncated: false,
        };
        for ch in a.chars().chain(b.chars()) {
            let mut buf = [0u8; 4];
            let enc = ch.encode_utf8(&mut buf).as_bytes();
            let start = usize::from(out.len);
            match out.bytes.get_mut(start..start + enc.len()) {
                Some(dst) => {
                    dst.copy_from_slice(enc);
                    out.len += enc.len() as u8;
                }
                None => {
                    out.truncated = true;
                    break;
                }
            }
        }
        out
    }

    /// The stored name (valid UTF-8 by construction).
    pub fn as_str(&self) -> &str {
        let bytes = self.bytes.get(..usize::from(self.len)).unwrap_or(&[]);
        core::str::from_utf8(bytes).unwrap_or("")
    }

    /// True when the original name was longer than the buffer.
    pub fn is_truncated(&self) -> bool {
        self.truncated
    }
}

impl fmt::Debug for TensorName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:?}{}",
            self.as_str(),
            if self.truncated { "…" } else { "" }
        )
    }
}

impl fmt::Display for TensorName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}{}",
            self.as_str(),
            if self.truncated { "…" } else { "" }
        )
    }
}

/// A tensor shape of up to [`MAX_RANK`] dimensions (outermost first). An
/// *expected* shape built from a longer slice keeps its true rank and only its
/// first [`MAX_RANK`] dimensions, so a mismatch can still be reported.
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct Shape {
    rank: u8,
    dims: [u32; MAX_RANK],
}

impl Shape {
    /// A shape from at most [`MAX_RANK`] dimensions; `None` for more.
    pub fn new(dims: &[u32]) -> Option<Self> {
        let mut s = Self {
            rank: 0,
            dims: [0; MAX_RANK],
        };
        s.dims.get_mut(..dims.len())?.copy_from_slice(dims);
        s.rank = dims.len() as u8;
        Some(s)
    }

    /// Lossy record of a caller's expected shape (see the type's doc);
    /// dimensions beyond `u32` saturate.
    pub(crate) fn from_expected(dims: &[usize]) -> Self {
        let mut s = Self {
            rank: dims.len().min(usize::from(u8::MAX)) as u8,
            dims: [0; MAX_RANK],
        };
        for (d, &e) in s.dims.iter_mut().zip(dims) {
            *d = u32::try_from(e).unwrap_or(u32::MAX);
        }
        s
    }

    /// Number of dimensions.
    pub fn rank(&self) -> usize {
        usize::from(self.rank)
    }

    /// The dimensions, outermost first (at most [`MAX_RANK`] of them).
    pub fn dims(&self) -> &[u32] {
        let n = self.rank().min(MAX_RANK);
        self.dims.get(..n).unwrap_or(&[])
    }

    /// Product of the dimensions (1 for rank 0), `None` on `u64` overflow.
    pub fn num_elements(&self) -> Option<u64> {
        self.dims()
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(u64::from(d)))
    }

    /// True when this shape equals `expected` exactly.
    pub fn matches(&self, expected: &[usize]) -> bool {
        self.rank() == expected.len()
            && self
                .dims()
                .iter()
                .zip(expected)
                .all(|(&d, &e)| usize::try_from(d) == Ok(e))
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.dims().iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        if self.rank() > MAX_RANK {
            f.write_str(", …")?;
        }
        f.write_str("]")
    }
}

/// Everything that can be wrong with a weight blob or a request made of it.
/// Each variant carries the values needed to diagnose it; `index` is the
/// tensor's position in the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FormatError {
    /// Fewer bytes than the fixed header.
    TooShort {
        /// Bytes given.
        len: usize,
        /// Header length.
        need: usize,
    },
    /// The first four bytes are not [`super::MAGIC`].
    BadMagic {
        /// The bytes found.
        found: [u8; 4],
    },
    /// A format version this reader does not know.
    UnsupportedVersion {
        /// Version in the blob.
        found: u16,
        /// The version this reader reads.
        supported: u16,
    },
    /// The header's own CRC does not match its bytes (a corrupted header).
    HeaderCrc {
        /// CRC stored in the header.
        stored: u32,
        /// CRC computed over the header bytes.
        computed: u32,
    },
    /// The blob was made for another network configuration.
    FingerprintMismatch {
        /// Fingerprint stored in the blob.
        blob: u64,
        /// Fingerprint this build expects ([`crate::config::FINGERPRINT`]).
        expected: u64,
    },
    /// Fewer payload bytes than the header declares.
    Truncated {
        /// Payload length declared in the header.
        declared: usize,
        /// Payload bytes present.
        actual: usize,
    },
    /// More bytes than the header declares.
    TrailingBytes {
        /// Payload length declared in the header.
        declared: usize,
        /// Payload bytes present.
        actual: usize,
    },
    /// The payload's CRC does not match the header's (corrupted data).
    PayloadCrc {
        /// CRC stored in the header.
        stored: u32,
        /// CRC computed over the payload.
        computed: u32,
    },
    /// More table entries than [`super::MAX_TENSORS`] (checked from the
    /// header alone, before anything else is read).
    TooManyTensors {
        /// Entries declared in the header.
        count: u32,
        /// The bound.
        max: u32,
    },
    /// The tensor table does not lie inside the payload.
    TableOutOfRange {
        /// Table offset from the blob start.
        offset: u32,
        /// Table length in bytes.
        len: u32,
        /// Blob length.
        blob_len: usize,
    },
    /// Table entry `index` could not be decoded (bad postcard bytes, bad
    /// UTF-8, or the table ended early).
    TableDecode {
        /// Entry that failed.
        index: u32,
    },
    /// Bytes left in the table after the last declared entry.
    TableTrailing {
        /// Unused table bytes.
        unused: usize,
    },
    /// An empty name or one longer than [`MAX_NAME_LEN`] bytes.
    BadName {
        /// Entry index.
        index: u32,
        /// Name length in bytes.
        len: usize,
    },
    /// A dtype code outside [`DType`].
    UnknownDType {
        /// Entry index.
        index: u32,
        /// The code found.
        code: u8,
    },
    /// Rank above [`MAX_RANK`], or a nonzero dimension beyond the rank.
    BadShape {
        /// Entry index.
        index: u32,
        /// Declared rank.
        rank: u8,
    },
    /// Byte length differs from dtype size × element count.
    ByteLength {
        /// Entry index.
        index: u32,
        /// Tensor name.
        name: TensorName,
        /// Bytes implied by dtype and shape (`u64::MAX` on overflow).
        expected: u64,
        /// Bytes declared.
        actual: u32,
    },
    /// Tensor data reach outside the payload.
    OutOfRange {
        /// Entry index.
        index: u32,
        /// Tensor name.
        name: TensorName,
        /// Data offset from the blob start.
        offset: u32,
        /// Data length.
        len: u32,
        /// Blob length.
        blob_len: usize,
    },
    /// Tensor data not on a [`super::ALIGN`]-byte boundary from the blob start.
    Misaligned {
        /// Entry index.
        index: u32,
        /// Tensor name.
        name: TensorName,
        /// Data offset from the blob start.
        offset: u32,
    },
    /// Tensor data overlap the table or the previous tensor's data (data
    /// must follow table order).
    Overlap {
        /// Entry index.
        index: u32,
        /// Tensor name.
        name: TensorName,
        /// Data offset from the blob start.
        offset: u32,
    },
    /// Two table entries with the same name.
    DuplicateName {
        /// Index of the second occurrence.
        index: u32,
        /// The name.
        name: TensorName,
    },
    /// Table entries not in strictly increasing bytewise name order.
    UnsortedNames {
        /// First entry out of order.
        index: u32,
        /// Its name.
        name: TensorName,
    },
    /// No tensor of that name.
    NotFound {
        /// The requested name.
        name: TensorName,
    },
    /// The tensor has another dtype than requested.
    WrongDType {
        /// Tensor name.
        name: TensorName,
        /// Requested dtype.
        expected: DType,
        /// Stored dtype.
        actual: DType,
    },
    /// The tensor has another shape than expected.
    ShapeMismatch {
        /// Tensor name.
        name: TensorName,
        /// Expected shape.
        expected: Shape,
        /// Stored shape.
        actual: Shape,
    },
    /// A quantisation parameter tensor holds a value outside the range the
    /// int8 kernels support (docs/WEIGHT_FORMAT.md: a scale outside its
    /// range, a zero point outside −128..=127, a negative multiplier, a
    /// shift outside −31..=31).
    BadQuantParam {
        /// Tensor name.
        name: TensorName,
    },
    /// A float (`F32` / `F16`) tensor holds a NaN or an infinity; the model
    /// loader rejects it (such a weight would reach a plan, or be quantised
    /// to a zero point, without any error).
    NonFinite {
        /// Tensor name.
        name: TensorName,
        /// Index of the first non-finite element.
        element: u32,
    },
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use FormatError::*;
        match self {
            TooShort { len, need } => write!(f, "blob too short: {len} bytes, header needs {need}"),
            BadMagic { found } => write!(f, "bad magic {found:02x?} (not a diffrefiner weight blob)"),
            UnsupportedVersion { found, supported } => {
                write!(f, "unsupported format version {found} (this reader reads {supported})")
            }
            HeaderCrc { stored, computed } => {
                write!(f, "header CRC mismatch: stored {stored:#010x}, computed {computed:#010x}")
            }
            FingerprintMismatch { blob, expected } => write!(
                f,
                "config fingerprint mismatch: blob {blob:#018x}, this build {expected:#018x} (weights for another configuration)"
            ),
            Truncated { declared, actual } => {
                write!(f, "truncated blob: payload declares {declared} bytes, {actual} present")
            }
            TrailingBytes { declared, actual } => {
                write!(f, "trailing bytes: payload declares {declared} bytes, {actual} present")
            }
            PayloadCrc { stored, computed } => {
                write!(f, "payload CRC mismatch: stored {stored:#010x}, computed {computed:#010x}")
            }
            TooManyTensors { count, max } => {
                write!(f, "{count} table entries, at most {max} allowed")
            }
            TableOutOfRange { offset, len, blob_len } => write!(
                f,
                "tensor table at {offset}+{len} lies outside the payload (blob is {blob_len} bytes)"
            ),
            TableDecode { index } => write!(f, "tensor table entry {index} does not decode"),
            TableTrailing { unused } => write!(f, "{unused} unused bytes after the last table entry"),
            BadName { index, len } => {
                write!(f, "tensor {index}: name of {len} bytes (must be 1..={MAX_NAME_LEN})")
            }
            UnknownDType { index, code } => write!(f, "tensor {index}: unknown dtype code {code}"),
            BadShape { index, rank } => write!(
                f,
                "tensor {index}: bad shape (rank {rank}, max {MAX_RANK}, unused dims must be 0)"
            ),
            ByteLength { index, name, expected, actual } => write!(
                f,
                "tensor {index} {name}: {actual} bytes, dtype and shape imply {expected}"
            ),
            OutOfRange { index, name, offset, len, blob_len } => write!(
                f,
                "tensor {index} {name}: data {offset}+{len} outside the payload (blob is {blob_len} bytes)"
            ),
            Misaligned { index, name, offset } => write!(
                f,
                "tensor {index} {name}: data offset {offset} not a multiple of {}",
                super::ALIGN
            ),
            Overlap { index, name, offset } => write!(
                f,
                "tensor {index} {name}: data at {offset} overlap the table or the previous tensor"
            ),
            DuplicateName { index, name } => write!(f, "tensor {index}: duplicate name {name}"),
            UnsortedNames { index, name } => {
                write!(f, "tensor {index} {name}: table not sorted by name")
            }
            NotFound { name } => write!(f, "no tensor named {name}"),
            WrongDType { name, expected, actual } => {
                write!(f, "tensor {name}: dtype {actual:?}, expected {expected:?}")
            }
            ShapeMismatch { name, expected, actual } => {
                write!(f, "tensor {name}: shape {actual}, expected {expected}")
            }
            BadQuantParam { name } => write!(
                f,
                "tensor {name}: quantisation parameter outside the supported range"
            ),
            NonFinite { name, element } => {
                write!(f, "tensor {name}: element {element} is not finite (NaN or infinity)")
            }
        }
    }
}

impl core::error::Error for FormatError {}
