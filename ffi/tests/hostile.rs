//! The C ABI against a hostile integrator (issue 17): a stale plan after a
//! failed stage, moved contexts, weights inside the context memory, scene
//! blobs of the wrong dtype, lengths above `isize::MAX`, the stack each entry
//! point needs, the precedence of errors, one context used by two callers.

mod common;
use common::*;
use diffrefiner::fallback::braking_trajectory;
use diffrefiner::format::{crc32, DType, Header, HEADER_LEN, VERSION};
use diffrefiner_capi::*;
use std::ffi::CStr;
use std::ptr::{null, null_mut};

fn refine(ctx: *mut dr_context, steps: u32) -> (dr_status, dr_plan_output) {
    let mut out = zero_output();
    let opts = dr_plan_options {
        ddim_steps: steps,
        safety_filter: DR_SAFETY_FILTER_OFF,
    };
    let s = unsafe { dr_refine(ctx, &opts, &mut out) };
    (s, out)
}

/// `out` is the fallback for `status` (any speed).
fn assert_is_fallback(out: &dr_plan_output, status: dr_status) {
    assert_eq!(out.status, status);
    assert_ne!(out.flags & DR_FLAG_FALLBACK, 0);
    assert_eq!((out.selected, out.steps), (0, 0));
    assert!(out.scores.iter().all(|&s| s == 0.0));
}

/// Every bit of a plan output (candidates, scores, selected, steps, flags,
/// status).
fn bits(o: &dr_plan_output) -> Vec<u32> {
    let mut v: Vec<u32> = o
        .candidates
        .iter()
        .flatten()
        .flat_map(|p| [p.x.to_bits(), p.y.to_bits(), p.heading.to_bits()])
        .collect();
    v.extend(o.scores.iter().map(|s| s.to_bits()));
    v.extend([o.selected, o.steps, o.flags, o.status as u32]);
    v
}

/// The plan of a fresh context (the reference for moved ones).
fn fresh_plan(weights: &'static [u8], raster: &[u8], ego: &dr_ego_status, steps: u32) -> Vec<u32> {
    let mem = Mem::new(0);
    let ctx = init(&mem, weights);
    let (s, out) = plan(ctx, raster, ego, steps);
    assert_eq!(s, DR_OK);
    bits(&out)
}

// ------------------------------------------------------------------ 1: stale plans

#[test]
fn a_failed_perception_blocks_the_later_stages() {
    let (a, ego_a) = scene("straight");
    let (b, mut ego_b) = scene("left_turn");
    ego_b.velocity[1] = f32::NAN;
    for w in [shipped(), shipped_int8()] {
        let mem = Mem::new(0);
        let ctx = init(&mem, w);
        unsafe {
            // Tick 1: scene A, every stage OK.
            assert_eq!(dr_perception(ctx, a.as_ptr(), a.len(), &ego_a), DR_OK);
            assert_eq!(dr_proposal(ctx), DR_OK);
            let (s, out) = refine(ctx, 1);
            assert_eq!((s, out.flags), (DR_OK, 0));
            // Tick 2: scene B with a NaN ego fails; no stage may return
            // scene A's plan afterwards.
            assert_eq!(
                dr_perception(ctx, b.as_ptr(), b.len(), &ego_b),
                DR_ERR_EGO_NON_FINITE
            );
            assert_eq!(dr_proposal(ctx), DR_ERR_STAGE_ORDER);
            let (s, out) = refine(ctx, 1);
            assert_eq!(s, DR_ERR_STAGE_ORDER);
            assert_is_fallback(&out, DR_ERR_STAGE_ORDER);
            // A perception that succeeds lifts it.
            assert_eq!(dr_perception(ctx, a.as_ptr(), a.len(), &ego_a), DR_OK);
            assert_eq!(dr_proposal(ctx), DR_OK);
            assert_eq!(refine(ctx, 1).0, DR_OK);
        }
    }
}

#[test]
fn a_failed_plan_blocks_refine() {
    let (a, ego_a) = scene("curve");
    for w in [shipped(), shipped_int8()] {
        let mem = Mem::new(0);
        let ctx = init(&mem, w);
        assert_eq!(plan(ctx, &a, &ego_a, 1).0, DR_OK);
        assert_eq!(refine(ctx, 1).0, DR_OK);
        // A 100-byte raster: the plan fails, and so must a refine after it.
        let (s, out) = plan(ctx, &a[..100], &ego_a, 1);
        assert_eq!(s, DR_ERR_RASTER_LENGTH);
        assert_is_fallback(&out, s);
        let (s, out) = refine(ctx, 1);
        assert_eq!(s, DR_ERR_STAGE_ORDER);
        assert_is_fallback(&out, DR_ERR_STAGE_ORDER);
        assert_eq!(unsafe { dr_proposal(ctx) }, DR_ERR_STAGE_ORDER);
    }
}

// ------------------------------------------------------------------ 3: moved contexts

/// Copies the context in `from` to `to` (`memcpy`), then fills `from` with
/// `POISON`.
const POISON: u8 = 0xA5;

fn move_context(from: &Mem, to: &Mem) -> *mut dr_context {
    assert_eq!(from.len(), to.len());
    unsafe {
        std::ptr::copy_nonoverlapping(from.ptr().cast::<u8>(), to.ptr().cast::<u8>(), from.len());
        std::ptr::write_bytes(from.ptr().cast::<u8>(), POISON, from.len());
    }
    to.ptr().cast()
}

fn untouched(m: &Mem) -> bool {
    unsafe { std::slice::from_raw_parts(m.ptr().cast::<u8>(), m.len()) }
        .iter()
        .all(|&b| b == POISON)
}

#[test]
fn a_moved_context_plans_in_its_new_memory_only() {
    let (raster, ego) = scene("right_turn");
    let (other, other_ego) = scene("stop");
    for w in [shipped(), shipped_int8()] {
        let want = fresh_plan(w, &raster, &ego, 2);
        let old = Mem::new(0);
        let ctx = init(&old, w);
        // Used before the move (the workspace holds another scene's state).
        assert_eq!(plan(ctx, &other, &other_ego, 1).0, DR_OK);
        let new = Mem::new(0);
        let moved = move_context(&old, &new);
        let (s, out) = plan(moved, &raster, &ego, 2);
        assert_eq!(s, DR_OK);
        assert_eq!(bits(&out), want, "the moved context plans as a fresh one");
        assert!(
            untouched(&old),
            "the moved context wrote into its old memory"
        );
        // Moved between the stages: the stage outputs move with it.
        unsafe {
            assert_eq!(
                dr_perception(moved, raster.as_ptr(), raster.len(), &ego),
                DR_OK
            );
        }
        let again = Mem::new(0);
        let moved2 = move_context(&new, &again);
        assert_eq!(unsafe { dr_proposal(moved2) }, DR_OK);
        let (s, out) = refine(moved2, 2);
        assert_eq!(s, DR_OK);
        assert_eq!(bits(&out), want);
        assert!(untouched(&old) && untouched(&new));
        // The poisoned old memory is no context.
        assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_ERR_NOT_INITIALISED);
    }
}

// ------------------------------------------------------------------ 4: overlapping weights

#[test]
fn weights_inside_the_context_memory_are_refused() {
    let (raster, ego) = scene("straight");
    for w in [shipped(), shipped_int8()] {
        let (need, wl) = (dr_context_size(), w.len());
        // One block: the context memory at `m`, the weights around it.
        let m = (wl + 2048).next_multiple_of(64);
        let block = Mem::sized(m + need + wl + 2048);
        let base = block.ptr().cast::<u8>();
        let mem = unsafe { base.add(m) };
        let put = |at: usize| unsafe {
            std::ptr::copy_nonoverlapping(w.as_ptr(), base.add(at), wl);
            base.add(at)
        };
        let overlapping = [
            m + 16,         // starting inside (int8: entirely inside)
            m,              // the same start
            m + need - 100, // starting in the tail
            m + 100 - wl,   // ending in the head
            m + need - 1,   // the last byte shared
            m + 1 - wl,     // the first byte shared
        ];
        for at in overlapping {
            let wp = put(at);
            let mut ctx = std::ptr::dangling_mut::<dr_context>();
            let s = unsafe { dr_init(mem.cast(), need, wp, wl, &mut ctx) };
            assert_eq!(s, DR_ERR_OVERLAP, "weights at {at}, memory at {m}");
            assert!(ctx.is_null());
            // Nothing was written: the weights are intact.
            assert_eq!(unsafe { std::slice::from_raw_parts(wp, wl) }, w);
        }
        // Adjacent on either side: fine.
        for at in [m + need, m - wl] {
            let wp = put(at);
            let mut ctx = null_mut();
            assert_eq!(
                unsafe { dr_init(mem.cast(), need, wp, wl, &mut ctx) },
                DR_OK
            );
            assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_OK);
        }
    }
    let text = unsafe { CStr::from_ptr(dr_status_str(DR_ERR_OVERLAP)) };
    assert!(text.to_str().unwrap().contains("overlap"));
}

#[test]
fn a_raster_or_output_inside_the_context_memory_is_refused() {
    let (raster, ego) = scene("curve");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    // A raster copied into the context's workspace bytes.
    let inside = unsafe { mem.ptr().cast::<u8>().add(mem.len() - DR_RASTER_LEN) };
    unsafe { std::ptr::copy_nonoverlapping(raster.as_ptr(), inside, DR_RASTER_LEN) };
    let mut out = zero_output();
    let s = unsafe { dr_plan(ctx, inside, DR_RASTER_LEN, &ego, null(), &mut out) };
    assert_eq!(s, DR_ERR_OVERLAP);
    assert_is_fallback(&out, s);
    assert_eq!(
        unsafe { dr_perception(ctx, inside, DR_RASTER_LEN, &ego) },
        DR_ERR_OVERLAP
    );
    // An output inside the context memory is not written.
    let out_in =
        unsafe { mem.ptr().cast::<u8>().add(mem.len() / 2 / 8 * 8) }.cast::<dr_plan_output>();
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, null(), out_in) };
    assert_eq!(s, DR_ERR_OVERLAP);
    assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_OK);
}

// ------------------------------------------------------------------ 7: scene blobs

struct Spec {
    name: &'static str,
    dtype: DType,
    dims: Vec<u32>,
    data: Vec<u8>,
}

fn varint(out: &mut Vec<u8>, mut v: u32) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A blob in the weight format (data first, the table last, postcard
/// entries written by hand): what `weights/demo/*.bin` holds, with any
/// dtype and shape.
fn blob(mut specs: Vec<Spec>) -> Vec<u8> {
    specs.sort_by_key(|s| s.name);
    let mut out = vec![0u8; HEADER_LEN];
    let mut offsets = Vec::new();
    for s in &specs {
        out.resize(out.len().next_multiple_of(16), 0);
        offsets.push(out.len() as u32);
        out.extend_from_slice(&s.data);
    }
    let table_offset = out.len();
    for (s, off) in specs.iter().zip(offsets) {
        varint(&mut out, s.name.len() as u32);
        out.extend_from_slice(s.name.as_bytes());
        out.push(s.dtype.code());
        out.push(s.dims.len() as u8);
        for d in 0..4 {
            varint(&mut out, s.dims.get(d).copied().unwrap_or(0));
        }
        varint(&mut out, off);
        varint(&mut out, s.data.len() as u32);
    }
    let header = Header {
        version: VERSION,
        fingerprint: diffrefiner::config::FINGERPRINT,
        payload_len: (out.len() - HEADER_LEN) as u32,
        payload_crc: crc32(&out[HEADER_LEN..]),
        tensor_count: specs.len() as u32,
        table_offset: table_offset as u32,
        table_len: (out.len() - table_offset) as u32,
    };
    out[..HEADER_LEN].copy_from_slice(&header.to_bytes());
    out
}

fn raster_spec(dtype: DType, dims: Vec<u32>) -> Spec {
    let n: u32 = dims.iter().product();
    Spec {
        name: "raster",
        dtype,
        dims,
        data: vec![0; n as usize * dtype.size()],
    }
}

fn ego_spec(dtype: DType, n: u32) -> Spec {
    // Straight, a red light 20 m ahead.
    let f = [
        3.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 20.0,
    ];
    let data = match dtype {
        DType::F32 => f.iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F16 => f
            .iter()
            .flat_map(|v| diffrefiner::format::f16::from_f32(*v).to_le_bytes())
            .collect(),
        DType::I32 => f.iter().flat_map(|v| (*v as i32).to_le_bytes()).collect(),
        DType::I8 => f.iter().map(|v| *v as i8 as u8).collect(),
    };
    let mut data: Vec<u8> = data;
    data.resize(n as usize * dtype.size(), 0);
    Spec {
        name: "ego",
        dtype,
        dims: vec![n],
        data,
    }
}

fn read_scene(bytes: &[u8]) -> (dr_status, usize) {
    let mut r = null();
    let mut len = 0usize;
    let mut ego = dr_ego_status::default();
    let s = unsafe { dr_scene_from_blob(bytes.as_ptr(), bytes.len(), &mut r, &mut len, &mut ego) };
    (s, len)
}

#[test]
fn scene_blobs_of_another_dtype_or_shape_are_refused() {
    let good = blob(vec![
        raster_spec(DType::I8, vec![2, 128, 128]),
        ego_spec(DType::F32, 12),
    ]);
    assert_eq!(
        read_scene(&good),
        (DR_OK, DR_RASTER_LEN),
        "the writer works"
    );
    let raster_cases = [
        raster_spec(DType::F32, vec![2, 128, 128]),
        raster_spec(DType::I32, vec![2, 128, 128]),
        raster_spec(DType::F16, vec![2, 128, 128]),
        raster_spec(DType::I8, vec![2, 128, 127]),
        raster_spec(DType::I8, vec![32768]),
        raster_spec(DType::I8, vec![1, 2, 128, 128]),
    ];
    for r in raster_cases {
        let what = format!("raster {:?} {:?}", r.dtype, r.dims);
        let b = blob(vec![r, ego_spec(DType::F32, 12)]);
        assert_eq!(read_scene(&b), (DR_ERR_SCENE_INVALID, 0), "{what}");
    }
    // [8]: a file of the layout before the signal features.
    for (dtype, n) in [
        (DType::F16, 12),
        (DType::I32, 12),
        (DType::I8, 12),
        (DType::F32, 8),
        (DType::F32, 13),
    ] {
        let b = blob(vec![
            raster_spec(DType::I8, vec![2, 128, 128]),
            ego_spec(dtype, n),
        ]);
        assert_eq!(
            read_scene(&b),
            (DR_ERR_SCENE_INVALID, 0),
            "ego {dtype:?} [{n}]"
        );
    }
}

/// The signal fields of `dr_ego_status`: the state is checked like the
/// command; the distance only for a known state (an unknown signal's never
/// reaches the network).
#[test]
fn signal_states_and_distances_are_checked() {
    let (raster, ego) = scene("straight");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let perceive =
        |e: &dr_ego_status| unsafe { dr_perception(ctx, raster.as_ptr(), raster.len(), e) };
    let with = |state: u32, d: f32| dr_ego_status {
        signal_state: state,
        stop_distance_m: d,
        ..ego
    };
    for state in [4, 5, u32::MAX] {
        assert_eq!(
            perceive(&with(state, 10.0)),
            DR_ERR_EGO_OUT_OF_RANGE,
            "state {state}"
        );
    }
    for state in [DR_SIGNAL_RED, DR_SIGNAL_AMBER, DR_SIGNAL_GREEN] {
        for d in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert_eq!(
                perceive(&with(state, d)),
                DR_ERR_EGO_NON_FINITE,
                "{state} {d}"
            );
        }
        for d in [-10.5, 1000.5, 1e30] {
            assert_eq!(
                perceive(&with(state, d)),
                DR_ERR_EGO_OUT_OF_RANGE,
                "{state} {d}"
            );
        }
        for d in [-10.0, -1.0, 0.0, 35.0, 1000.0] {
            assert_eq!(perceive(&with(state, d)), DR_OK, "{state} {d}");
        }
    }
    // Unknown: any distance, NaN included, is ignored.
    for d in [f32::NAN, f32::INFINITY, -1e30, 5.0] {
        assert_eq!(perceive(&with(DR_SIGNAL_UNKNOWN, d)), DR_OK, "unknown {d}");
    }
    // A bad signal gives the fallback from the finite forward speed, flagged
    // assumed (as a bad command does), and blocks the later stages.
    let (s, out) = plan(ctx, &raster, &with(DR_SIGNAL_RED, f32::NAN), 1);
    assert_eq!(s, DR_ERR_EGO_NON_FINITE);
    assert_is_fallback(&out, s);
    assert_ne!(out.flags & DR_FLAG_SPEED_ASSUMED, 0);
    assert_eq!(unsafe { dr_proposal(ctx) }, DR_ERR_STAGE_ORDER);
    // Unknown with NaN plans exactly as unknown with 0.
    let a = plan(ctx, &raster, &with(DR_SIGNAL_UNKNOWN, f32::NAN), 1);
    let b = plan(ctx, &raster, &with(DR_SIGNAL_UNKNOWN, 0.0), 1);
    assert_eq!((a.0, bits(&a.1)), (DR_OK, bits(&b.1)));
}

// ------------------------------------------------------------------ 9: huge lengths

#[test]
fn lengths_above_isize_max_are_refused_before_any_slice() {
    let w = shipped();
    let huge = [isize::MAX as usize + 1, usize::MAX, usize::MAX - 8];
    let mem = Mem::new(0);
    let (raster, ego) = scene("straight");
    let ctx_ok = {
        let m = Box::leak(Box::new(Mem::new(0)));
        init(m, w)
    };
    for len in huge {
        let mut n = 0;
        assert_eq!(
            unsafe { dr_context_size_for(w.as_ptr(), len, &mut n) },
            DR_ERR_WEIGHTS_INVALID
        );
        let mut ctx = null_mut();
        assert_eq!(
            unsafe { dr_init(mem.ptr(), mem.len(), w.as_ptr(), len, &mut ctx) },
            DR_ERR_WEIGHTS_INVALID
        );
        let mut r = null();
        let mut rl = 0usize;
        let mut e = dr_ego_status::default();
        assert_eq!(
            unsafe { dr_scene_from_blob(w.as_ptr(), len, &mut r, &mut rl, &mut e) },
            DR_ERR_SCENE_INVALID
        );
        let mut out = zero_output();
        assert_eq!(
            unsafe { dr_plan(ctx_ok, raster.as_ptr(), len, &ego, null(), &mut out) },
            DR_ERR_RASTER_LENGTH
        );
        assert_eq!(
            unsafe { dr_perception(ctx_ok, raster.as_ptr(), len, &ego) },
            DR_ERR_RASTER_LENGTH
        );
    }
    // A length that fits but wraps the address space from the pointer.
    let high = (usize::MAX - 15) as *const u8;
    let mut n = 0;
    assert_eq!(
        unsafe { dr_context_size_for(high, 64, &mut n) },
        DR_ERR_WEIGHTS_INVALID
    );
}

// ------------------------------------------------------------------ 11: precedence

#[test]
fn errors_come_in_the_documented_order() {
    let (raster, ego) = scene("left_turn");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let v = ego.velocity[0];
    let mut bad_ego = ego;
    bad_ego.velocity[0] = f32::NAN;
    let bad_opts = dr_plan_options {
        ddim_steps: 0,
        safety_filter: DR_SAFETY_FILTER_OFF,
    };
    // Output storage with room for a misaligned `dr_plan_output`.
    let mut store = vec![0u64; std::mem::size_of::<dr_plan_output>() / 8 + 2];
    let odd = unsafe { store.as_mut_ptr().cast::<u8>().add(1) }.cast::<dr_plan_output>();
    let odd_untouched = |store: &Vec<u64>| store.iter().all(|&w| w == 0);
    unsafe {
        // The raster's error, not the misaligned or NULL out's.
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), 100, &ego, null(), odd),
            DR_ERR_RASTER_LENGTH
        );
        assert!(odd_untouched(&store), "nothing written to a misaligned out");
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), 100, &ego, null(), null_mut()),
            DR_ERR_RASTER_LENGTH
        );
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), raster.len(), &bad_ego, null(), odd),
            DR_ERR_EGO_NON_FINITE
        );
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &bad_opts, odd),
            DR_ERR_STEPS
        );
        // Only `out` wrong: its own error.
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, null(), odd),
            DR_ERR_MISALIGNED
        );
        assert_eq!(
            dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, null(), null_mut()),
            DR_ERR_NULL_POINTER
        );
        // The context first, then the inputs in parameter order; the
        // fallback is in a usable out every time.
        let mut out = zero_output();
        let cases: [(
            *mut dr_context,
            *const u8,
            usize,
            *const dr_ego_status,
            *const dr_plan_options,
            dr_status,
        ); 6] = [
            (
                null_mut(),
                null(),
                1,
                null(),
                &bad_opts,
                DR_ERR_NULL_POINTER,
            ),
            (
                ctx.cast::<u8>().add(1).cast(),
                null(),
                1,
                &bad_ego,
                null(),
                DR_ERR_MISALIGNED,
            ),
            (ctx, null(), 1, &bad_ego, &bad_opts, DR_ERR_NULL_POINTER),
            (
                ctx,
                raster.as_ptr(),
                1,
                null(),
                &bad_opts,
                DR_ERR_RASTER_LENGTH,
            ),
            (
                ctx,
                raster.as_ptr(),
                raster.len(),
                null(),
                &bad_opts,
                DR_ERR_NULL_POINTER,
            ),
            (
                ctx,
                raster.as_ptr(),
                raster.len(),
                &bad_ego,
                &bad_opts,
                DR_ERR_EGO_NON_FINITE,
            ),
        ];
        for (c, r, rl, e, o, want) in cases {
            assert_eq!(dr_plan(c, r, rl, e, o, &mut out), want);
            assert_is_fallback(&out, want);
        }
        // dr_perception: context, raster, ego.
        assert_eq!(
            dr_perception(null_mut(), null(), 1, null()),
            DR_ERR_NULL_POINTER
        );
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), 1, null()),
            DR_ERR_RASTER_LENGTH
        );
        // dr_refine: context, opts, out; the speed of the last valid ego.
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), raster.len(), &ego),
            DR_OK
        );
        assert_eq!(dr_refine(ctx, &bad_opts, odd), DR_ERR_STEPS);
        assert!(odd_untouched(&store));
        assert_eq!(dr_refine(ctx, &bad_opts, &mut out), DR_ERR_STEPS);
        assert_eq!(out.status, DR_ERR_STEPS);
        assert_eq!(out.candidates[0], {
            let t = braking_trajectory(v);
            let mut p = [dr_pose::default(); DR_TRAJ_POSES];
            for (a, b) in p.iter_mut().zip(t.poses.iter()) {
                *a = dr_pose {
                    x: b.x,
                    y: b.y,
                    heading: b.heading,
                };
            }
            p
        });
        assert_eq!(dr_refine(null_mut(), &bad_opts, odd), DR_ERR_NULL_POINTER);
        assert_eq!(dr_refine(ctx, null(), odd), DR_ERR_MISALIGNED);

        // dr_init: the memory, the weights, then `out`.
        let bad_blob = b"not a weight blob";
        assert_eq!(
            dr_init(
                mem.ptr(),
                mem.len(),
                bad_blob.as_ptr(),
                bad_blob.len(),
                null_mut()
            ),
            DR_ERR_WEIGHTS_INVALID
        );
        let mut c = std::ptr::dangling_mut::<dr_context>();
        assert_eq!(
            dr_init(null_mut(), 0, null(), 0, &mut c),
            DR_ERR_NULL_POINTER
        );
        assert!(c.is_null(), "*out is NULL whenever out is usable");
        let w = shipped();
        assert_eq!(
            dr_init(mem.ptr(), 8, w.as_ptr(), w.len(), null_mut()),
            DR_ERR_MEMORY_TOO_SMALL
        );
        let odd_out = store
            .as_mut_ptr()
            .cast::<u8>()
            .add(1)
            .cast::<*mut dr_context>();
        assert_eq!(
            dr_init(mem.ptr(), mem.len(), w.as_ptr(), w.len(), odd_out),
            DR_ERR_MISALIGNED
        );
        // dr_context_size_for: the weights, then `size`.
        assert_eq!(
            dr_context_size_for(bad_blob.as_ptr(), bad_blob.len(), null_mut()),
            DR_ERR_WEIGHTS_INVALID
        );
        assert_eq!(
            dr_context_size_for(
                w.as_ptr(),
                w.len(),
                store.as_mut_ptr().cast::<u8>().add(1).cast()
            ),
            DR_ERR_MISALIGNED
        );
        // dr_scene_from_blob: the blob, then the outputs.
        assert_eq!(
            dr_scene_from_blob(
                bad_blob.as_ptr(),
                bad_blob.len(),
                null_mut(),
                null_mut(),
                null_mut()
            ),
            DR_ERR_SCENE_INVALID
        );
    }
}

// ------------------------------------------------------------------ busy contexts

#[test]
fn a_context_busy_with_a_call_refuses_every_other() {
    let (raster, ego) = scene("stop");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let w = shipped();
    let r = unsafe {
        hold_for_test(ctx, || {
            let (s, out) = plan(ctx, &raster, &ego, 1);
            assert_eq!(s, DR_ERR_BUSY);
            assert_is_fallback(&out, DR_ERR_BUSY);
            assert_eq!(
                dr_perception(ctx, raster.as_ptr(), raster.len(), &ego),
                DR_ERR_BUSY
            );
            assert_eq!(dr_proposal(ctx), DR_ERR_BUSY);
            assert_eq!(refine(ctx, 1).0, DR_ERR_BUSY);
            assert_eq!(dr_release(ctx), DR_ERR_BUSY);
            let mut c = null_mut();
            assert_eq!(
                dr_init(mem.ptr(), mem.len(), w.as_ptr(), w.len(), &mut c),
                DR_ERR_BUSY
            );
            assert!(c.is_null());
        })
    };
    assert_eq!(r, Ok(()));
    // Released: everything works again, and the context was not changed.
    assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_OK);
    assert_eq!(refine(ctx, 2).0, DR_OK);
    let text = unsafe { CStr::from_ptr(dr_status_str(DR_ERR_BUSY)) };
    assert!(text.to_str().unwrap().contains("in use"));
}

#[test]
fn one_context_shared_by_two_threads_never_gives_a_wrong_plan() {
    // The contract forbids it; the busy flag turns the race into
    // DR_ERR_BUSY instead of wrong OK plans (30 of 60 before).
    let scenes = [scene("straight"), scene("left_turn")];
    let want: Vec<Vec<u32>> = scenes
        .iter()
        .map(|(r, e)| fresh_plan(shipped_int8(), r, e, 1))
        .collect();
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped_int8()) as usize;
    let (ok, busy) = std::thread::scope(|s| {
        let hs: Vec<_> = (0..2)
            .map(|t| {
                let (scenes, want) = (&scenes, &want);
                s.spawn(move || {
                    let (mut ok, mut busy) = (0, 0);
                    for _ in 0..15 {
                        let (r, e) = &scenes[t];
                        let (st, out) = plan(ctx as *mut dr_context, r, e, 1);
                        match st {
                            DR_OK => {
                                assert_eq!(bits(&out), want[t], "a wrong OK plan");
                                ok += 1;
                            }
                            DR_ERR_BUSY => busy += 1,
                            s => panic!("status {s}"),
                        }
                    }
                    (ok, busy)
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap())
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
    });
    eprintln!("shared context: {ok} OK plans, {busy} DR_ERR_BUSY");
    assert!(ok > 0);
}

#[test]
fn every_status_code_has_its_own_string() {
    let unknown = unsafe { CStr::from_ptr(dr_status_str(9999)) }.to_owned();
    let mut seen = std::collections::BTreeSet::new();
    for s in DR_OK..=DR_PLAN_PENDING {
        let text = unsafe { CStr::from_ptr(dr_status_str(s)) }.to_owned();
        assert_ne!(text, unknown, "status {s} has no string");
        assert!(seen.insert(text), "status {s} repeats a string");
    }
    assert_eq!(
        unsafe { CStr::from_ptr(dr_status_str(DR_PLAN_PENDING + 1)) },
        unknown.as_c_str()
    );
}

// ------------------------------------------------------------------ 10: stack

/// The stack each entry point needs on x86_64 Linux in this (test) build:
/// the thread stack size (`std::thread::Builder::stack_size`, i.e.
/// `pthread_attr_setstacksize`) it runs on, as documented in
/// include/diffrefiner.h and docs/FFI.md. Entry points not listed need
/// less than the smallest thread stack (16 KiB, `PTHREAD_STACK_MIN`).
/// std never makes a thread smaller than glibc's minimum + a page + the
/// static TLS (≈ 24 KiB for this binary), so the figures below that are
/// the C program's on the test-profile archive (`misuse WEIGHTS
/// --stack-measure`, ffi/tests/c/misuse.c) + 3 KiB, and here check only
/// that they fit that smallest thread.
const STACK_NEEDS: &[(&str, usize)] = &[
    // Test profile: the needs move with the build (incremental or not: CI
    // builds without, 50 / 54 KiB; 42 / 50 KiB incremental).
    ("init_f32", 56 * KIB),
    ("init_int8", 60 * KIB),
    ("size_for_f32", 56 * KIB),
    ("size_for_int8", 64 * KIB),
    ("plan_f32", 28 * KIB),
    ("plan_int8", 44 * KIB),
    ("perception_f32", 16 * KIB),
    ("perception_int8", 32 * KIB),
    ("proposal_f32", 16 * KIB),
    ("proposal_int8", 28 * KIB),
    ("refine_f32", 24 * KIB),
    ("refine_int8", 44 * KIB),
    ("plan_begin_f32", 16 * KIB),
    ("plan_begin_int8", 16 * KIB),
    // Every step of a 5-step plan (the peak of them).
    ("plan_step_f32", 28 * KIB),
    ("plan_step_int8", 44 * KIB),
    ("scene", 16 * KIB),
    ("others", 16 * KIB),
];

const KIB: usize = 1024;
const MIN_STACK: usize = 16 * KIB;

/// The call of `case`, prepared here (weights, context, earlier stages on
/// this thread's large stack), to run on a small one.
fn stack_case(case: &str) -> Box<dyn FnOnce() + Send> {
    let (name, dtype) = case.rsplit_once('_').unwrap_or((case, "f32"));
    let w = if dtype == "int8" {
        shipped_int8()
    } else {
        shipped()
    };
    let (raster, ego) = scene("left_turn");
    let mem: &'static Mem = Box::leak(Box::new(Mem::new(0)));
    let ctx = match name {
        "plan" | "perception" | "proposal" | "refine" | "plan_begin" | "plan_step" => {
            init(mem, w) as usize
        }
        _ => 0,
    };
    let c = move || ctx as *mut dr_context;
    let (mem_at, mem_len) = (mem.ptr() as usize, mem.len());
    unsafe {
        if matches!(name, "proposal" | "refine") {
            assert_eq!(
                dr_perception(c(), raster.as_ptr(), raster.len(), &ego),
                DR_OK
            );
        }
        if name == "refine" {
            assert_eq!(dr_proposal(c()), DR_OK);
        }
    }
    let opts = dr_plan_options {
        ddim_steps: 5,
        safety_filter: DR_SAFETY_FILTER_OFF,
    };
    if name == "plan_step" {
        let s = unsafe { dr_plan_begin(c(), raster.as_ptr(), raster.len(), &ego, &opts) };
        assert_eq!(s, DR_OK);
    }
    match name {
        "init" => Box::new(move || {
            let mut ctx = null_mut();
            let s = unsafe { dr_init(mem_at as *mut _, mem_len, w.as_ptr(), w.len(), &mut ctx) };
            assert_eq!(s, DR_OK);
        }),
        "size_for" => Box::new(move || {
            let mut n = 0;
            assert_eq!(
                unsafe { dr_context_size_for(w.as_ptr(), w.len(), &mut n) },
                DR_OK
            );
        }),
        "plan" => Box::new(move || {
            let mut out = zero_output();
            let s = unsafe { dr_plan(c(), raster.as_ptr(), raster.len(), &ego, &opts, &mut out) };
            assert_eq!(s, DR_OK);
        }),
        "perception" => Box::new(move || {
            let s = unsafe { dr_perception(c(), raster.as_ptr(), raster.len(), &ego) };
            assert_eq!(s, DR_OK);
        }),
        "proposal" => Box::new(move || assert_eq!(unsafe { dr_proposal(c()) }, DR_OK)),
        "plan_begin" => Box::new(move || {
            let s = unsafe { dr_plan_begin(c(), raster.as_ptr(), raster.len(), &ego, &opts) };
            assert_eq!(s, DR_OK);
        }),
        "plan_step" => Box::new(move || {
            let mut out = zero_output();
            let s = loop {
                match unsafe { dr_plan_step(c(), &mut out) } {
                    DR_PLAN_PENDING => {}
                    s => break s,
                }
            };
            assert_eq!(s, DR_OK);
        }),
        "refine" => Box::new(move || {
            let mut out = zero_output();
            assert_eq!(unsafe { dr_refine(c(), &opts, &mut out) }, DR_OK);
        }),
        "scene" => {
            let bytes = std::fs::read(weights_dir().join("demo/curve.bin")).unwrap();
            Box::new(move || {
                let (mut r, mut len, mut e) = (null(), 0usize, dr_ego_status::default());
                let s = unsafe {
                    dr_scene_from_blob(bytes.as_ptr(), bytes.len(), &mut r, &mut len, &mut e)
                };
                assert_eq!(s, DR_OK);
            })
        }
        "others" => {
            let ctx = init(mem, w) as usize;
            Box::new(move || unsafe {
                let (mut a, mut b, mut d) = (0, 0, 0);
                assert!(!dr_version(&mut a, &mut b, &mut d).is_null());
                assert!(dr_context_size() > 0 && dr_context_align() > 0);
                assert!(!dr_status_str(DR_ERR_BUSY).is_null());
                assert_eq!(dr_release(ctx as *mut dr_context), DR_OK);
            })
        }
        _ => panic!("unknown stack case {case}"),
    }
}

/// Runs `case` in a child process (this test binary, re-executed) on a
/// thread of `bytes` of stack: an overflow kills the child, not this
/// harness. True when the call succeeded.
fn runs_on(case: &str, bytes: usize) -> bool {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "stack_child", "--nocapture", "--test-threads=1"])
        .env("DR_STACK_CASE", case)
        .env("DR_STACK_BYTES", bytes.to_string())
        .output()
        .unwrap();
    let ok =
        out.status.success() && String::from_utf8_lossy(&out.stdout).contains("stack case done");
    if !ok && std::env::var_os("DR_STACK_VERBOSE").is_some() {
        eprintln!(
            "{case} on {bytes}: {:?}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    ok
}

/// The child side of `runs_on` (does nothing in a normal test run).
#[test]
fn stack_child() {
    let Ok(case) = std::env::var("DR_STACK_CASE") else {
        return;
    };
    let bytes: usize = std::env::var("DR_STACK_BYTES").unwrap().parse().unwrap();
    let call = stack_case(&case);
    std::thread::Builder::new()
        .stack_size(bytes)
        .spawn(call)
        .unwrap()
        .join()
        .unwrap();
    println!("stack case done");
}

#[test]
fn entry_points_run_on_their_documented_stacks() {
    for &(case, need) in STACK_NEEDS {
        let need = need.max(MIN_STACK);
        assert!(
            runs_on(case, need),
            "{case} overflows its documented {need} B"
        );
        // The check has teeth: a clearly smaller stack (half) overflows.
        if need >= 32 * KIB {
            let less = need / 2;
            assert!(!runs_on(case, less), "{case} also runs on {less} B");
        }
    }
}

/// Prints each entry point's smallest stack (1 KiB steps):
/// `cargo test -p diffrefiner-ffi --test hostile measure_stack_needs -- --ignored --nocapture`.
#[test]
#[ignore]
fn measure_stack_needs() {
    let only = std::env::var("DR_STACK_ONLY").unwrap_or_default();
    for &(case, _) in STACK_NEEDS {
        if !case.contains(only.as_str()) {
            continue;
        }
        let (mut lo, mut hi) = (MIN_STACK / KIB, 512);
        if runs_on(case, lo * KIB) {
            println!("stack {case}: <= {} B", lo * KIB);
            continue;
        }
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if runs_on(case, mid * KIB) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        println!("stack {case}: {} B", hi * KIB);
    }
}
