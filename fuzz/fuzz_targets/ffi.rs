//! The C entry points (`diffrefiner-capi`, the code `diffrefiner-ffi`
//! exports) driven by a byte program. Every pointer points into memory this
//! target owns (so it is valid to read or write) but may be misaligned, too
//! short, NULL, a never-initialised or a released context, or point at
//! garbage; lengths are arbitrary but never exceed the memory behind the
//! pointer. Checks: only defined status codes, the status string of any code
//! is a valid C string, an OK plan is in the documented ranges and equals
//! the Rust API's plan bit for bit, an error output is the flagged fallback.
//! Most programs use a shipped blob and valid inputs, so they reach the
//! network.
#![no_main]

use diffrefiner::config::RASTER_LEN;
use diffrefiner::{PLAN_HEADING_RANGE, PLAN_X_RANGE, PLAN_Y_RANGE};
use diffrefiner::{Command, EgoStatus, Int8Workspace, Model, PlanOptions, Workspace};
use diffrefiner_capi::*;
use libfuzzer_sys::fuzz_target;
use std::cell::RefCell;
use std::ffi::{c_void, CStr};
use std::ptr::{null, null_mut};
use std::sync::OnceLock;

static F32: &[u8] = diffrefiner::aligned_bytes!("../../weights/diffrefiner-f32.bin");
static F16: &[u8] = diffrefiner::aligned_bytes!("../../weights/diffrefiner-f16.bin");
static INT8: &[u8] = diffrefiner::aligned_bytes!("../../weights/diffrefiner-int8.bin");

/// Highest status code the library defines.
const MAX_STATUS: dr_status = DR_ERR_BUSY;

/// The input as a stream of choices (zeros once it is used up).
struct Input<'a>(&'a [u8]);

impl Input<'_> {
    fn u8(&mut self) -> u8 {
        let (b, rest) = self.0.split_first().map_or((0, &[][..]), |(b, r)| (*b, r));
        self.0 = rest;
        b
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }
    /// 0..n
    fn below(&mut self, n: usize) -> usize {
        usize::from(self.u16()) % n.max(1)
    }
}

/// Owned memory with 16-byte alignment at its start.
struct Buf(Vec<u128>, usize);

impl Buf {
    fn new(len: usize) -> Self {
        Buf(vec![0; len.div_ceil(16) + 1], len)
    }
    fn bytes(&mut self) -> &mut [u8] {
        // SAFETY: u128 has no padding, every byte pattern is a valid u8, and
        // `1 ≤ 16 · vec.len()` covers the slice.
        unsafe { std::slice::from_raw_parts_mut(self.0.as_mut_ptr().cast(), self.1) }
    }
    /// A pointer `off` bytes in (clamped to the end), and the bytes left.
    fn at(&mut self, off: usize) -> (*mut u8, usize) {
        let off = off.min(self.1);
        // SAFETY: `off ≤ len`: inside (or one past) the allocation.
        (
            unsafe { self.0.as_mut_ptr().cast::<u8>().add(off) },
            self.1 - off,
        )
    }
}

/// The Rust API's reference plan for the weights `w` (the same blob the
/// context uses), for comparing a C plan with.
fn reference(
    w: &'static [u8],
    raster: &[u8],
    ego: &EgoStatus,
    steps: usize,
) -> Option<diffrefiner::Plan> {
    static MODELS: OnceLock<Vec<(usize, Model<'static>)>> = OnceLock::new();
    let models = MODELS.get_or_init(|| {
        [F32, F16, INT8]
            .into_iter()
            .map(|b| {
                (
                    b.as_ptr() as usize,
                    Model::from_bytes(b).expect("shipped blob loads"),
                )
            })
            .collect()
    });
    let m = &models.iter().find(|(p, _)| *p == w.as_ptr() as usize)?.1;
    thread_local! {
        static WS: RefCell<Box<Workspace>> = RefCell::new(Box::new(Workspace::new()));
        static WS8: RefCell<Box<Int8Workspace>> = RefCell::new(Box::new(Int8Workspace::new()));
    }
    let opts = PlanOptions { ddim_steps: steps };
    if m.is_int8() {
        WS8.with(|ws| diffrefiner::plan(m, &mut ws.borrow_mut(), raster, ego, &opts).ok())
    } else {
        WS.with(|ws| diffrefiner::plan(m, &mut ws.borrow_mut(), raster, ego, &opts).ok())
    }
}

fn check_status(s: dr_status) {
    assert!((0..=MAX_STATUS).contains(&s), "undefined status {s}");
}

/// A plan output written by the library for return value `s`.
fn check_output(s: dr_status, o: &dr_plan_output) {
    assert_eq!(o.status, s);
    if s == DR_OK {
        assert_eq!(o.flags, 0);
        assert!((o.selected as usize) < DR_NUM_CANDIDATES);
        assert!((1..=DR_MAX_STEPS).contains(&o.steps));
        let within = |v: f32, r: [f32; 2]| r[0] <= v && v <= r[1];
        for p in o.candidates.iter().flatten() {
            assert!(
                within(p.x, PLAN_X_RANGE)
                    && within(p.y, PLAN_Y_RANGE)
                    && within(p.heading, PLAN_HEADING_RANGE),
                "{p:?}"
            );
        }
        assert!(o.scores.iter().all(|s| s.is_finite()));
    } else {
        assert_ne!(o.flags & DR_FLAG_FALLBACK, 0);
        assert_eq!((o.selected, o.steps), (0, 0));
        assert!(o
            .candidates
            .iter()
            .flatten()
            .all(|p| p.x.is_finite() && p.y == 0.0));
    }
}

fuzz_target!(|data: &[u8]| {
    let mut inp = Input(data);
    // The weights: mostly a shipped blob, sometimes a slice of one at any
    // offset and length (misaligned, truncated), or the input itself.
    let mut own_weights = Buf::new(data.len());
    own_weights.bytes().copy_from_slice(data);
    let (wptr, wlen, wstatic): (*const u8, usize, Option<&'static [u8]>) = match inp.u8() % 16 {
        0..=9 => (F32.as_ptr(), F32.len(), Some(F32)),
        10 | 11 => (F16.as_ptr(), F16.len(), Some(F16)),
        12 => (INT8.as_ptr(), INT8.len(), Some(INT8)),
        13 => {
            let off = inp.below(256);
            let len = inp.below(F32.len() - off + 1);
            (F32[off..].as_ptr(), len, None)
        }
        14 => (null(), 0, None),
        _ => {
            let (p, n) = own_weights.at(0);
            (p, n, None)
        }
    };
    // Context memory: the first region at an offset 0..16 (misaligned
    // unless 0 or 8 or ...), of a length up to the size or short; a second,
    // never-initialised region of its own.
    let size = dr_context_size();
    let align = dr_context_align();
    assert!(align.is_power_of_two() && align <= 16);
    let mut mem = Buf::new(size + 16);
    // An offset that is not a multiple of `align` fails init untouched.
    let mem_off = if inp.u8() % 4 == 0 { inp.below(16) } else { 0 };
    let (mptr, mavail) = mem.at(mem_off);
    let mem_len = if inp.u8() % 8 == 0 {
        inp.below(mavail + 1)
    } else {
        mavail
    };
    let mut blank = Buf::new(size);
    let mut ctx: *mut dr_context = null_mut();
    let mut out_ctx = Buf::new(16);
    let ctx_out_ptr = if inp.u8() % 16 == 0 {
        out_ctx.at(1 + inp.below(7)).0.cast::<*mut dr_context>()
    } else {
        &mut ctx
    };
    let mptr = if inp.u8() % 32 == 0 { null_mut() } else { mptr };
    // SAFETY: every pointer is NULL or valid for the length passed; the
    // weights outlive every use of the context (this function's end).
    let s = unsafe { dr_init(mptr.cast::<c_void>(), mem_len, wptr, wlen, ctx_out_ptr) };
    check_status(s);
    if s == DR_OK {
        assert!(!ctx.is_null() && ctx.cast::<u8>() == mptr && mem_len >= size);
    } else if ctx_out_ptr == &mut ctx as *mut _ {
        assert!(ctx.is_null());
    }
    let real = mptr.cast::<dr_context>();
    // Raster / ego / option bytes: the input tiled to a raster and more.
    let mut buf = Buf::new(RASTER_LEN + 64);
    for (i, b) in buf.bytes().iter_mut().enumerate() {
        *b = data.get(i % data.len().max(1)).copied().unwrap_or(0);
    }
    let mut outb = Buf::new(size_of::<dr_plan_output>() + 16);
    for _ in 0..1 + inp.below(6) {
        let op = inp.u8();
        // The context pointer: mostly the real one.
        let c: *mut dr_context = match inp.u8() % 16 {
            0 => null_mut(),
            // Misaligned for the context type (never another valid one).
            1 if align > 1 => real
                .cast::<u8>()
                .wrapping_add(1 + inp.below(align - 1))
                .cast(),
            2 => blank.at(0).0.cast(),
            _ => real,
        };
        // The raster: a window into `buf`, of RASTER_LEN bytes mostly.
        let (rptr, ravail) = buf.at(inp.below(64));
        let rlen = if inp.u8() % 8 == 0 {
            inp.below(ravail + 1)
        } else {
            RASTER_LEN.min(ravail)
        };
        let rptr = if inp.u8() % 32 == 0 { null_mut() } else { rptr };
        // The ego status: a built one (often valid) or garbage in `buf`.
        let mut ego_local = dr_ego_status {
            velocity: [
                f32::from(inp.u8()) / 8.0,
                (f32::from(inp.u8()) - 128.0) / 16.0,
            ],
            acceleration: [
                (f32::from(inp.u8()) - 128.0) / 8.0,
                (f32::from(inp.u8()) - 128.0) / 16.0,
            ],
            command: u32::from(inp.u8() % 5),
            signal_state: u32::from(inp.u8() % 5),
            // -20 .. 1000 m: both ends just outside the accepted range.
            stop_distance_m: f32::from(inp.u8()) * 4.0 - 20.0,
        };
        let ego: *const dr_ego_status = match inp.u8() % 8 {
            0 => buf.at(inp.below(RASTER_LEN)).0.cast(),
            1 => null(),
            _ => &mut ego_local,
        };
        let mut opts_local = dr_plan_options {
            ddim_steps: u32::from(inp.u8() % 7),
            // Off, on, and one value out of range.
            safety_filter: u32::from(inp.u8() % 3),
        };
        let opts: *const dr_plan_options = match inp.u8() % 8 {
            0 => null(),
            1 => buf.at(inp.below(RASTER_LEN)).0.cast(),
            _ => &mut opts_local,
        };
        let out_off = if inp.u8() % 8 == 0 { inp.below(16) } else { 0 };
        let out: *mut dr_plan_output = if inp.u8() % 32 == 0 {
            null_mut()
        } else {
            outb.at(out_off).0.cast()
        };
        let aligned_out = !out.is_null() && out.is_aligned();
        // SAFETY (every call): each pointer is NULL or points into owned
        // memory valid for its type / the length passed; `c` is NULL, the
        // context memory (initialised or not), a misaligned pointer into
        // it, or never-initialised memory.
        match op % 8 {
            0..=2 => {
                let s = unsafe { dr_plan(c, rptr, rlen, ego, opts, out) };
                check_status(s);
                if aligned_out {
                    let o = unsafe { out.read() };
                    check_output(s, &o);
                    if s == DR_OK && ego == &ego_local as *const _ {
                        // The C plan is the Rust API's plan, bit for bit.
                        let raster = unsafe { std::slice::from_raw_parts(rptr, rlen) };
                        let e = EgoStatus {
                            velocity: ego_local.velocity,
                            acceleration: ego_local.acceleration,
                            command: Command::from_index(ego_local.command as usize)
                                .expect("valid"),
                            signal: diffrefiner::Signal {
                                state: diffrefiner::SignalState::from_index(
                                    ego_local.signal_state as usize,
                                )
                                .expect("valid"),
                                stop_distance_m: ego_local.stop_distance_m,
                            },
                        };
                        if let Some(w) = wstatic {
                            let p = reference(w, raster, &e, o.steps as usize).expect("Rust plan");
                            assert_eq!(p.scores, o.scores);
                            assert_eq!(p.selected, o.selected as usize);
                            for (t, u) in p.candidates.iter().zip(&o.candidates) {
                                for (a, b) in t.poses.iter().zip(u) {
                                    assert_eq!((a.x, a.y, a.heading), (b.x, b.y, b.heading));
                                }
                            }
                        }
                    }
                }
            }
            3 => check_status(unsafe { dr_perception(c, rptr, rlen, ego) }),
            4 => check_status(unsafe { dr_proposal(c) }),
            5 => {
                let s = unsafe { dr_refine(c, opts, out) };
                check_status(s);
                if aligned_out {
                    check_output(s, &unsafe { out.read() });
                }
            }
            6 => {
                // Status strings of any code, version with odd pointers.
                let code = inp.u32() as dr_status;
                let p = dr_status_str(code);
                assert!(!p.is_null());
                let text = unsafe { CStr::from_ptr(p) }.to_str().expect("ASCII");
                assert!(!text.is_empty());
                let (vp, _) = outb.at(inp.below(16));
                let v = unsafe { dr_version(vp.cast(), null_mut(), vp.wrapping_add(4).cast()) };
                assert!(!v.is_null());
                let mut r = null();
                let mut rl = 0usize;
                let mut se = dr_ego_status::default();
                let (bp, bl) = buf.at(inp.below(64));
                let bl = inp.below(bl + 1);
                let s = unsafe { dr_scene_from_blob(bp, bl, &mut r, &mut rl, &mut se) };
                assert!(s == DR_OK || s == DR_ERR_SCENE_INVALID, "{s}");
            }
            _ => {
                // Release (then every call on it is NOT_INITIALISED until
                // the next init).
                let s = unsafe { dr_release(c) };
                check_status(s);
                if s == DR_OK && c == real && !c.is_null() {
                    let s = unsafe { dr_proposal(c) };
                    assert!(s == DR_ERR_NOT_INITIALISED, "{s}");
                }
            }
        }
    }
});
