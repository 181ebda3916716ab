//! Core-side tests on blobs built by hand in fixed arrays (no std, no writer:
//! the trainer's writer is tested against this reader separately).

// Tests may unwrap and panic: a failure is the point.
#![allow(clippy::unwrap_used, clippy::panic)]

use super::*;

struct Spec<'s> {
    name: &'s str,
    dtype: DType,
    dims: &'s [u32],
    data: &'s [u8],
}

fn align_up(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

/// Minimal independent writer: data from `data_start` (or right after the
/// header when the table goes last), each tensor 16-aligned, then header.
fn build(out: &mut [u8], specs: &[Spec], table_first: bool) -> usize {
    let data_start = if table_first {
        HEADER_LEN + 256
    } else {
        HEADER_LEN
    };
    let mut pos = data_start;
    let mut offsets = [0u32; 16];
    for (i, s) in specs.iter().enumerate() {
        pos = align_up(pos);
        offsets[i] = pos as u32;
        out[pos..pos + s.data.len()].copy_from_slice(s.data);
        pos += s.data.len();
    }
    let table_offset = if table_first { HEADER_LEN } else { pos };
    let mut t = table_offset;
    for (i, s) in specs.iter().enumerate() {
        let mut dims = [0u32; MAX_RANK];
        dims[..s.dims.len()].copy_from_slice(s.dims);
        let e = TableEntry {
            name: s.name,
            dtype: s.dtype.code(),
            rank: s.dims.len() as u8,
            dims,
            offset: offsets[i],
            len: s.data.len() as u32,
        };
        t += postcard::to_slice(&e, &mut out[t..]).unwrap().len();
    }
    if table_first {
        assert!(t <= data_start, "test table too big");
    }
    let end = if table_first { pos } else { t };
    let header = Header {
        version: VERSION,
        fingerprint: config::FINGERPRINT,
        payload_len: (end - HEADER_LEN) as u32,
        payload_crc: crc32(&out[HEADER_LEN..end]),
        tensor_count: specs.len() as u32,
        table_offset: table_offset as u32,
        table_len: (t - table_offset) as u32,
    };
    out[..HEADER_LEN].copy_from_slice(&header.to_bytes());
    end
}

/// Recomputes the payload CRC (and so the header CRC) after an edit.
fn reseal(b: &mut [u8], mut header: Header) {
    header.payload_crc = crc32(&b[HEADER_LEN..]);
    b[..HEADER_LEN].copy_from_slice(&header.to_bytes());
}

const W_F32: [f32; 6] = [1.5, -2.0, 0.0, 3.25, -0.125, 1.0e-7];
const W_I8: [i8; 8] = [-128, -1, 0, 1, 2, 64, 127, -7];
const W_I32: [i32; 3] = [i32::MIN, -5, i32::MAX];
const W_F16: [f32; 4] = [0.5, -1.0, 65504.0, 0.0];

fn le_f32<const N: usize>(v: &[f32]) -> [u8; N] {
    let mut out = [0u8; N];
    for (c, x) in out.chunks_exact_mut(4).zip(v) {
        c.copy_from_slice(&x.to_le_bytes());
    }
    out
}

/// A blob of all four dtypes plus the companions of a quantised tensor.
fn sample(out: &mut [u8], table_first: bool) -> usize {
    let f32b: [u8; 24] = le_f32(&W_F32);
    let i8b: [u8; 8] = W_I8.map(|v| v as u8);
    let mut i32b = [0u8; 12];
    for (c, x) in i32b.chunks_exact_mut(4).zip(W_I32) {
        c.copy_from_slice(&x.to_le_bytes());
    }
    let mut f16b = [0u8; 8];
    for (c, x) in f16b.chunks_exact_mut(2).zip(W_F16) {
        c.copy_from_slice(&f16::from_f32(x).to_le_bytes());
    }
    let scale: [u8; 8] = le_f32(&[0.5, 0.25]);
    let mut mult = [0u8; 8];
    mult[..4].copy_from_slice(&1_073_741_824i32.to_le_bytes());
    mult[4..].copy_from_slice(&2_000_000_000i32.to_le_bytes());
    let shift: [u8; 8] = [0xF9, 0xFF, 0xFF, 0xFF, 3, 0, 0, 0]; // -7, 3
                                                               // Sorted by name bytes.
    let specs = [
        Spec {
            name: "a.bias",
            dtype: DType::I32,
            dims: &[3],
            data: &i32b,
        },
        Spec {
            name: "a.half",
            dtype: DType::F16,
            dims: &[2, 2],
            data: &f16b,
        },
        Spec {
            name: "a.weight",
            dtype: DType::F32,
            dims: &[2, 3],
            data: &f32b,
        },
        Spec {
            name: "q",
            dtype: DType::I8,
            dims: &[2, 2, 2],
            data: &i8b,
        },
        Spec {
            name: "q.mult",
            dtype: DType::I32,
            dims: &[2],
            data: &mult,
        },
        Spec {
            name: "q.scale",
            dtype: DType::F32,
            dims: &[2],
            data: &scale,
        },
        Spec {
            name: "q.shift",
            dtype: DType::I32,
            dims: &[2],
            data: &shift,
        },
        Spec {
            name: "scalar",
            dtype: DType::F32,
            dims: &[],
            data: &[0, 0, 0x80, 0x3F],
        },
    ];
    build(out, &specs, table_first)
}

#[test]
fn hand_built_blob_reads_back_in_both_layouts() {
    for table_first in [true, false] {
        let mut buf = [0u8; 1024];
        let n = sample(&mut buf, table_first);
        let blob = Blob::parse(&buf[..n]).unwrap();
        assert_eq!(blob.tensor_count(), 8);

        let w = blob.tensor("a.weight").unwrap();
        assert_eq!(w.dtype(), DType::F32);
        assert_eq!(w.shape().dims(), &[2, 3]);
        assert_eq!(w.len(), 6);
        w.shape_check(&[2, 3]).unwrap();
        let f = w.f32().unwrap();
        assert!(f.iter().eq(W_F32.iter().copied()));
        assert_eq!(f.get(3), Some(3.25));
        assert_eq!(f.get(6), None);
        assert_eq!(f.get(usize::MAX), None);
        assert_eq!(f.get(usize::MAX / 4), None);
        assert!(f.range(usize::MAX, 2).is_none());
        assert!(f.range(3, 3).unwrap().iter().eq(W_F32[3..].iter().copied()));
        assert!(f.range(4, 3).is_none());
        assert_eq!(
            (w.bytes().as_ptr() as usize - blob.as_bytes().as_ptr() as usize) % ALIGN,
            0
        );

        assert_eq!(blob.tensor("q").unwrap().as_i8().unwrap(), &W_I8);
        assert!(blob
            .tensor("a.bias")
            .unwrap()
            .i32()
            .unwrap()
            .iter()
            .eq(W_I32.iter().copied()));
        let h = blob.tensor("a.half").unwrap().f16().unwrap();
        assert!(h.iter().map(f16::to_f32).eq(W_F16.iter().copied()));
        let s = blob.tensor("scalar").unwrap();
        assert_eq!(s.shape().rank(), 0);
        s.shape_check(&[]).unwrap();
        assert_eq!(s.f32().unwrap().get(0), Some(1.0));

        let q = blob.quantized("q").unwrap();
        assert_eq!(q.weight, &W_I8);
        assert_eq!(q.shape.dims(), &[2, 2, 2]);
        assert!(q.scale.iter().eq([0.5f32, 0.25]));
        assert!(q.mult.iter().eq([1_073_741_824, 2_000_000_000]));
        assert!(q.shift.iter().eq([-7, 3]));

        let mut names = blob.tensors().map(|t| t.name());
        assert_eq!(names.next(), Some("a.bias"));
        assert_eq!(names.last(), Some("scalar"));
        assert_eq!(blob.tensors().count(), 8);
    }
}

#[test]
fn lookup_errors_are_precise() {
    let mut buf = [0u8; 1024];
    let n = sample(&mut buf, true);
    let blob = Blob::parse(&buf[..n]).unwrap();
    assert_eq!(
        blob.tensor("nope").unwrap_err(),
        FormatError::NotFound {
            name: TensorName::new("nope")
        }
    );
    // A prefix of an existing name is not a match.
    assert!(matches!(
        blob.tensor("a.weigh"),
        Err(FormatError::NotFound { .. })
    ));
    let w = blob.tensor("a.weight").unwrap();
    assert_eq!(
        w.as_i8().unwrap_err(),
        FormatError::WrongDType {
            name: TensorName::new("a.weight"),
            expected: DType::I8,
            actual: DType::F32
        }
    );
    assert!(matches!(
        w.i32(),
        Err(FormatError::WrongDType {
            expected: DType::I32,
            ..
        })
    ));
    match w.shape_check(&[3, 2]).unwrap_err() {
        FormatError::ShapeMismatch {
            name,
            expected,
            actual,
        } => {
            assert_eq!(name.as_str(), "a.weight");
            assert_eq!(expected.dims(), &[3, 2]);
            assert_eq!(actual.dims(), &[2, 3]);
        }
        e => panic!("{e:?}"),
    }
    assert!(w.shape_check(&[2, 3, 1]).is_err());
    assert!(w.shape_check(&[6]).is_err());
    assert!(matches!(
        w.shape_check(&[2, 3, 1, 1, 1]),
        Err(FormatError::ShapeMismatch { .. })
    ));
    // `a.weight` is F32, so it is no quantised tensor; `a.bias` has no `.scale`.
    assert!(matches!(
        blob.quantized("a.weight"),
        Err(FormatError::WrongDType { .. })
    ));
    let mut i8buf = [0u8; 512];
    let n2 = build(
        &mut i8buf,
        &[Spec {
            name: "lonely",
            dtype: DType::I8,
            dims: &[2],
            data: &[1, 2],
        }],
        true,
    );
    let b2 = Blob::parse(&i8buf[..n2]).unwrap();
    assert_eq!(
        b2.quantized("lonely").unwrap_err(),
        FormatError::NotFound {
            name: TensorName::concat("lonely", SUFFIX_SCALE)
        }
    );
}

#[test]
fn quantized_companion_shape_checked() {
    let mut buf = [0u8; 1024];
    let scale3: [u8; 12] = le_f32(&[1.0, 1.0, 1.0]);
    let n = build(
        &mut buf,
        &[
            Spec {
                name: "q",
                dtype: DType::I8,
                dims: &[2, 1],
                data: &[1, 2],
            },
            Spec {
                name: "q.mult",
                dtype: DType::I32,
                dims: &[2],
                data: &[0; 8],
            },
            Spec {
                name: "q.scale",
                dtype: DType::F32,
                dims: &[3],
                data: &scale3,
            },
            Spec {
                name: "q.shift",
                dtype: DType::I32,
                dims: &[2],
                data: &[0; 8],
            },
        ],
        false,
    );
    let blob = Blob::parse(&buf[..n]).unwrap();
    match blob.quantized("q").unwrap_err() {
        FormatError::ShapeMismatch {
            name,
            expected,
            actual,
        } => {
            assert_eq!(name.as_str(), "q.scale");
            assert_eq!(expected.dims(), &[2]);
            assert_eq!(actual.dims(), &[3]);
        }
        e => panic!("{e:?}"),
    }
}

#[test]
fn header_checks_in_order() {
    let mut buf = [0u8; 1024];
    let n = sample(&mut buf, true);
    let good = &buf[..n];
    assert_eq!(
        Blob::parse(&good[..10]).unwrap_err(),
        FormatError::TooShort { len: 10, need: 64 }
    );
    assert!(matches!(
        Blob::parse(&[]),
        Err(FormatError::TooShort { len: 0, .. })
    ));

    let mut b = [0u8; 1024];
    b[..n].copy_from_slice(good);
    b[0] = b'X';
    assert_eq!(
        Blob::parse(&b[..n]).unwrap_err(),
        FormatError::BadMagic { found: *b"XFRW" }
    );

    b[..n].copy_from_slice(good);
    b[4] = 2;
    assert_eq!(
        Blob::parse(&b[..n]).unwrap_err(),
        FormatError::UnsupportedVersion {
            found: 2,
            supported: 1
        }
    );

    // A wrong fingerprint with a valid header CRC: a blob for another config.
    let mut h = Header::from_bytes(good).unwrap();
    h.fingerprint ^= 1;
    b[..HEADER_LEN].copy_from_slice(&h.to_bytes());
    assert_eq!(
        Blob::parse(&b[..n]).unwrap_err(),
        FormatError::FingerprintMismatch {
            blob: config::FINGERPRINT ^ 1,
            expected: config::FINGERPRINT
        }
    );
    assert!(Blob::parse_with_fingerprint(&b[..n], config::FINGERPRINT ^ 1).is_ok());

    // The same field corrupted in place is caught by the header CRC first.
    b[..n].copy_from_slice(good);
    b[header_field::FINGERPRINT] ^= 1;
    assert!(matches!(
        Blob::parse(&b[..n]),
        Err(FormatError::HeaderCrc { .. })
    ));

    // Payload length: one byte short / one trailing byte.
    assert_eq!(
        Blob::parse(&good[..n - 1]).unwrap_err(),
        FormatError::Truncated {
            declared: n - 64,
            actual: n - 65
        }
    );
    b[..n].copy_from_slice(good);
    assert_eq!(
        Blob::parse(&b[..n + 1]).unwrap_err(),
        FormatError::TrailingBytes {
            declared: n - 64,
            actual: n - 63
        }
    );
    // A payload bit flip.
    b[n - 1] ^= 0x10;
    assert!(matches!(
        Blob::parse(&b[..n]),
        Err(FormatError::PayloadCrc { .. })
    ));
}

/// Specs of a blob and a predicate its parse error must satisfy.
type Case<'s> = (&'s [Spec<'s>], fn(&FormatError) -> bool);

#[test]
fn table_entry_errors() {
    let data = [0u8; 64];
    let mut buf = [0u8; 1024];

    let cases: [Case; 5] = [
        (
            &[Spec {
                name: "",
                dtype: DType::I8,
                dims: &[1],
                data: &data[..1],
            }],
            |e| matches!(e, FormatError::BadName { index: 0, len: 0 }),
        ),
        (
            &[Spec {
                name: "01234567890123456789012345678901234567890123456789012345678901234",
                dtype: DType::I8,
                dims: &[1],
                data: &data[..1],
            }],
            |e| matches!(e, FormatError::BadName { index: 0, len: 65 }),
        ),
        (
            &[
                Spec {
                    name: "b",
                    dtype: DType::I8,
                    dims: &[1],
                    data: &data[..1],
                },
                Spec {
                    name: "a",
                    dtype: DType::I8,
                    dims: &[1],
                    data: &data[..1],
                },
            ],
            |e| matches!(e, FormatError::UnsortedNames { index: 1, .. }),
        ),
        (
            &[
                Spec {
                    name: "a",
                    dtype: DType::I8,
                    dims: &[1],
                    data: &data[..1],
                },
                Spec {
                    name: "a",
                    dtype: DType::I8,
                    dims: &[1],
                    data: &data[..1],
                },
            ],
            |e| matches!(e, FormatError::DuplicateName { index: 1, name } if name.as_str() == "a"),
        ),
        (
            &[Spec {
                name: "a",
                dtype: DType::F32,
                dims: &[3],
                data: &data[..8],
            }],
            |e| {
                matches!(
                    e,
                    FormatError::ByteLength {
                        index: 0,
                        expected: 12,
                        actual: 8,
                        ..
                    }
                )
            },
        ),
    ];
    for (specs, ok) in cases {
        let n = build(&mut buf, specs, true);
        let e = Blob::parse(&buf[..n]).unwrap_err();
        assert!(ok(&e), "{e:?}");
    }
    // A name of exactly MAX_NAME_LEN bytes is fine.
    let n = build(
        &mut buf,
        &[Spec {
            name: "0123456789012345678901234567890123456789012345678901234567890123",
            dtype: DType::I8,
            dims: &[1],
            data: &data[..1],
        }],
        true,
    );
    assert!(Blob::parse(&buf[..n]).is_ok());
}

/// Edits the one entry of a single-tensor blob (table first) and reseals it.
fn with_entry(edit: impl Fn(&mut TableEntry)) -> Result<(), FormatError> {
    let mut buf = [0u8; 1024];
    let n = build(
        &mut buf,
        &[Spec {
            name: "t",
            dtype: DType::I32,
            dims: &[2, 2],
            data: &[7; 16],
        }],
        true,
    );
    let header = Header::from_bytes(&buf).unwrap();
    let (mut e, _) = postcard::take_from_bytes::<TableEntry>(&buf[64..]).unwrap();
    edit(&mut e);
    let mut out = [0u8; 1024];
    out[..n].copy_from_slice(&buf[..n]);
    let mut table = [0u8; 64];
    let t = postcard::to_slice(&e, &mut table).unwrap();
    out[64..64 + t.len()].copy_from_slice(t);
    let mut h = header;
    h.table_len = t.len() as u32;
    reseal(&mut out[..n], h);
    Blob::parse(&out[..n]).map(|_| ())
}

#[test]
fn entry_field_errors_with_valid_crc() {
    assert_eq!(with_entry(|_| {}), Ok(()));
    assert!(matches!(
        with_entry(|e| e.dtype = 9),
        Err(FormatError::UnknownDType { index: 0, code: 9 })
    ));
    assert!(matches!(
        with_entry(|e| e.rank = 5),
        Err(FormatError::BadShape { rank: 5, .. })
    ));
    assert!(matches!(
        with_entry(|e| e.dims[3] = 1),
        Err(FormatError::BadShape { rank: 2, .. })
    ));
    assert!(matches!(
        with_entry(|e| e.dtype = DType::F16.code()),
        Err(FormatError::ByteLength {
            expected: 8,
            actual: 16,
            ..
        })
    ));
    assert!(matches!(
        with_entry(|e| e.dims = [u32::MAX; 4]),
        Err(FormatError::BadShape { .. }) // dims beyond rank 2 nonzero
    ));
    assert!(matches!(
        with_entry(|e| {
            e.rank = 4;
            e.dims = [u32::MAX; 4];
        }),
        Err(FormatError::ByteLength {
            expected: u64::MAX,
            ..
        })
    ));
    assert!(matches!(
        with_entry(|e| e.offset += 1),
        Err(FormatError::Misaligned { .. })
    ));
    assert!(matches!(
        with_entry(|e| e.offset += 16),
        Err(FormatError::OutOfRange { .. })
    ));
    assert!(matches!(
        with_entry(|e| e.offset = 0),
        Err(FormatError::OutOfRange { offset: 0, .. })
    ));
    assert!(matches!(
        with_entry(|e| e.offset = 64),
        Err(FormatError::Overlap { offset: 64, .. })
    ));
    assert!(matches!(
        with_entry(|e| e.offset = u32::MAX - 15),
        Err(FormatError::OutOfRange { .. })
    ));
}

#[test]
fn table_level_errors() {
    let mut buf = [0u8; 1024];
    let n = build(
        &mut buf,
        &[Spec {
            name: "t",
            dtype: DType::I8,
            dims: &[1],
            data: &[1],
        }],
        true,
    );
    let h0 = Header::from_bytes(&buf).unwrap();
    let mut h = h0;
    h.tensor_count = 2;
    buf[..64].copy_from_slice(&h.to_bytes());
    assert_eq!(
        Blob::parse(&buf[..n]).unwrap_err(),
        FormatError::TableDecode { index: 1 }
    );
    let mut h = h0;
    h.tensor_count = 0;
    buf[..64].copy_from_slice(&h.to_bytes());
    assert_eq!(
        Blob::parse(&buf[..n]).unwrap_err(),
        FormatError::TableTrailing {
            unused: h0.table_len as usize
        }
    );
    let mut h = h0;
    h.table_offset = 0;
    buf[..64].copy_from_slice(&h.to_bytes());
    assert!(matches!(
        Blob::parse(&buf[..n]),
        Err(FormatError::TableOutOfRange { offset: 0, .. })
    ));
    let mut h = h0;
    h.table_len = n as u32;
    buf[..64].copy_from_slice(&h.to_bytes());
    assert!(matches!(
        Blob::parse(&buf[..n]),
        Err(FormatError::TableOutOfRange { .. })
    ));
    // Invalid UTF-8 in a name is a decode failure.
    buf[..64].copy_from_slice(&h0.to_bytes());
    buf[65] = 0xFF; // the name's single byte (after its 1-byte length)
    reseal(&mut buf[..n], h0);
    assert_eq!(
        Blob::parse(&buf[..n]).unwrap_err(),
        FormatError::TableDecode { index: 0 }
    );
}

#[test]
fn every_header_bit_flip_is_a_header_error() {
    let mut buf = [0u8; 1024];
    let n = sample(&mut buf, true);
    for bit in 0..HEADER_LEN * 8 {
        let mut b = [0u8; 1024];
        b[..n].copy_from_slice(&buf[..n]);
        b[bit / 8] ^= 1 << (bit % 8);
        let e = Blob::parse(&b[..n]).unwrap_err();
        let ok = match bit / 8 {
            0..=3 => matches!(e, FormatError::BadMagic { .. }),
            4..=5 => matches!(e, FormatError::UnsupportedVersion { .. }),
            _ => matches!(e, FormatError::HeaderCrc { .. }),
        };
        assert!(ok, "bit {bit}: {e:?}");
    }
}

struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Counts formatted bytes: makes `Display` run without std.
struct Sink(usize);

impl core::fmt::Write for Sink {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        self.0 += s.len();
        Ok(())
    }
}

/// Everything a consumer might do with a parsed blob or an error.
fn exercise(r: Result<Blob, FormatError>) -> bool {
    use core::fmt::Write;
    match r {
        Ok(blob) => {
            for t in blob.tensors() {
                let _ = t.as_i8();
                if let Ok(f) = t.f32() {
                    let _ = f.iter().fold(0.0f32, |a, x| a + x);
                }
                if let Ok(h) = t.f16() {
                    let _ = h.iter().map(f16::to_f32).fold(0.0f32, |a, x| a + x);
                }
                if let Ok(i) = t.i32() {
                    let _ = i.iter().fold(0i32, |a, x| a.wrapping_add(x));
                }
                let _ = t.shape_check(&[1, 2, 3, 4, 5]);
                let _ = blob.tensor(t.name()).unwrap();
                let _ = blob.quantized(t.name());
            }
            true
        }
        Err(e) => {
            let mut s = Sink(0);
            write!(s, "{e}").unwrap();
            assert!(s.0 > 0);
            false
        }
    }
}

#[test]
fn parse_never_panics_on_random_input() {
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    let mut good = [0u8; 1024];
    let n = sample(&mut good, true);
    let h0 = Header::from_bytes(&good).unwrap();
    let mut accepted = 0;

    // Pure noise, some of it behind a valid magic and version.
    // Miri runs a fraction of the cases (it interprets every instruction).
    let scale = if cfg!(miri) { 100 } else { 1 };
    for i in 0..2000 / scale {
        let mut b = [0u8; 512];
        let len = rng.below(b.len() + 1);
        for x in b.iter_mut() {
            *x = rng.next() as u8;
        }
        if i % 2 == 0 {
            b[..6].copy_from_slice(&good[..6]);
        }
        accepted += exercise(Blob::parse(&b[..len])) as usize;
    }
    assert_eq!(accepted, 0);

    // Every truncation of a valid blob is an exact length error.
    for len in (0..n).step_by(scale) {
        let e = Blob::parse(&good[..len]).unwrap_err();
        if len < HEADER_LEN {
            assert_eq!(
                e,
                FormatError::TooShort {
                    len,
                    need: HEADER_LEN
                }
            );
        } else {
            assert_eq!(
                e,
                FormatError::Truncated {
                    declared: n - HEADER_LEN,
                    actual: len - HEADER_LEN
                }
            );
        }
    }

    // Random payload corruption, resealed so it reaches the table checks.
    for _ in 0..3000 / scale {
        let mut b = [0u8; 1024];
        b[..n].copy_from_slice(&good[..n]);
        let flips = 1 + rng.below(4);
        for _ in 0..flips {
            // Mostly the table (bytes 64..~220), sometimes anywhere.
            let at = if rng.below(4) == 0 {
                HEADER_LEN + rng.below(n - HEADER_LEN)
            } else {
                HEADER_LEN + rng.below(160)
            };
            b[at] ^= 1 << rng.below(8);
        }
        let mut h = h0;
        if rng.below(8) == 0 {
            h.tensor_count = rng.below(12) as u32;
        }
        if rng.below(8) == 0 {
            h.table_len = rng.below(300) as u32;
        }
        reseal(&mut b[..n], h);
        accepted += exercise(Blob::parse(&b[..n])) as usize;
    }
    // Some corruptions only touch tensor values and are valid blobs.
    assert!(accepted > 0);
}

#[test]
fn aligned_bytes_macro_aligns_and_matches_include_bytes() {
    let a: &'static [u8] = crate::aligned_bytes!("crc32.rs");
    assert_eq!(a.as_ptr() as usize % ALIGN, 0);
    assert_eq!(a, include_bytes!("crc32.rs"));
}

#[test]
fn i8_view_reinterprets_twos_complement() {
    assert_eq!(
        bytes_as_i8(&[0x00, 0x01, 0x7F, 0x80, 0xFF]),
        &[0, 1, 127, -128, -1]
    );
    assert_eq!(bytes_as_i8(&[]), &[] as &[i8]);
}

#[test]
fn tensor_name_truncates_on_char_boundary() {
    let long = "ééééééééééééééééééééééééééééééééé"; // 33 × 2 bytes
    let t = TensorName::new(long);
    assert!(t.is_truncated());
    assert_eq!(t.as_str().len(), MAX_NAME_LEN);
    let t = TensorName::concat("abc", ".scale");
    assert_eq!(t.as_str(), "abc.scale");
    assert!(!t.is_truncated());
}
