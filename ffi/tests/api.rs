//! The C API called from Rust: every misuse gives its status code and the
//! fallback, plans equal the Rust API's bit for bit, contexts are
//! independent across threads.

mod common;
use common::*;
use diffrefiner::fallback::braking_trajectory;
use diffrefiner::format::{crc32, Header, HEADER_LEN};
use diffrefiner_capi::*;
use std::ffi::CStr;
use std::ptr::{null, null_mut};

/// `dr_context_size_for(weights)`.
fn size_for(weights: &[u8]) -> Result<usize, dr_status> {
    let mut n = 0;
    match unsafe { dr_context_size_for(weights.as_ptr(), weights.len(), &mut n) } {
        DR_OK => Ok(n),
        s => Err(s),
    }
}

/// `out` is the fallback for `status`, braking from `speed`.
fn assert_fallback(out: &dr_plan_output, status: dr_status, speed: f32, assumed: bool) {
    assert_eq!(out.status, status);
    let want_flags = DR_FLAG_FALLBACK | if assumed { DR_FLAG_SPEED_ASSUMED } else { 0 };
    assert_eq!(out.flags, want_flags);
    assert_eq!((out.selected, out.steps), (0, 0));
    assert!(out.scores.iter().all(|&s| s == 0.0));
    let t = braking_trajectory(speed);
    for c in &out.candidates {
        for (p, q) in c.iter().zip(t.poses.iter()) {
            assert_eq!((p.x, p.y, p.heading), (q.x, q.y, q.heading));
        }
    }
    // Physically: straight ahead, never backwards.
    let c = &out.candidates[0];
    assert!(c.windows(2).all(|w| w[1].x >= w[0].x) && c[0].x >= 0.0);
}

/// Re-encodes a blob after `edit` changed its header fields or payload
/// (fresh payload and header CRCs).
fn reencode(mut bytes: Vec<u8>, edit: impl FnOnce(&mut Header, &mut [u8])) -> Vec<u8> {
    let mut h = Header::from_bytes(&bytes).unwrap();
    let (head, payload) = bytes.split_at_mut(HEADER_LEN);
    edit(&mut h, payload);
    h.payload_crc = crc32(payload);
    head.copy_from_slice(&h.to_bytes());
    bytes
}

fn leak(v: Vec<u8>) -> &'static [u8] {
    Box::leak(v.into_boxed_slice())
}

fn init_status(mem: &Mem, weights: &[u8]) -> (dr_status, *mut dr_context) {
    let mut ctx = std::ptr::dangling_mut::<dr_context>(); // must be overwritten with NULL on failure
    let s = unsafe {
        dr_init(
            mem.ptr(),
            mem.len(),
            weights.as_ptr(),
            weights.len(),
            &mut ctx,
        )
    };
    (s, ctx)
}

#[test]
fn version_and_sizes() {
    let (mut a, mut b, mut c) = (9, 9, 9);
    let v = unsafe { CStr::from_ptr(dr_version(&mut a, &mut b, &mut c)) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    assert_eq!(format!("{a}.{b}.{c}"), env!("CARGO_PKG_VERSION"));
    assert!(!unsafe { dr_version(null_mut(), null_mut(), null_mut()) }.is_null());
    assert!(dr_context_size() >= diffrefiner::Workspace::BYTES);
    assert!(dr_context_align().is_power_of_two());
    eprintln!(
        "context: {} bytes, align {}",
        dr_context_size(),
        dr_context_align()
    );
}

#[test]
fn status_strings_are_distinct() {
    let codes = DR_OK..=DR_PLAN_PENDING;
    let unknown = unsafe { CStr::from_ptr(dr_status_str(9999)) }.to_owned();
    let mut seen = std::collections::BTreeSet::new();
    for s in codes {
        let text = unsafe { CStr::from_ptr(dr_status_str(s)) }.to_owned();
        assert_ne!(text, unknown, "status {s} has no string");
        assert!(seen.insert(text), "status {s} repeats a string");
    }
    assert_eq!(unknown.to_str().unwrap(), "unknown status");
    assert!(!dr_status_str(-1).is_null());
}

#[test]
fn init_rejects_bad_arguments() {
    let w = shipped();
    let mem = Mem::new(64);
    unsafe {
        assert_eq!(
            dr_init(mem.ptr(), mem.len(), w.as_ptr(), w.len(), null_mut()),
            DR_ERR_NULL_POINTER
        );
        let mut ctx = std::ptr::dangling_mut::<dr_context>();
        assert_eq!(
            dr_init(null_mut(), mem.len(), w.as_ptr(), w.len(), &mut ctx),
            DR_ERR_NULL_POINTER
        );
        assert!(ctx.is_null());
        assert_eq!(
            dr_init(mem.ptr(), mem.len(), null(), w.len(), &mut ctx),
            DR_ERR_NULL_POINTER
        );
        assert_eq!(
            dr_init(
                mem.ptr(),
                dr_context_size() - 1,
                w.as_ptr(),
                w.len(),
                &mut ctx
            ),
            DR_ERR_MEMORY_TOO_SMALL
        );
        let odd = mem.ptr().cast::<u8>().add(1).cast();
        assert_eq!(
            dr_init(odd, mem.len() - 1, w.as_ptr(), w.len(), &mut ctx),
            DR_ERR_MISALIGNED
        );
        assert!(ctx.is_null());
    }
}

#[test]
fn init_rejects_bad_weights_and_poisons_the_context() {
    let w = shipped().to_vec();
    let mem = Mem::new(0);
    let mut flipped = w.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x40; // payload CRC no longer matches
    let mut other = reencode(w.clone(), |h, _| h.fingerprint ^= 1);
    let cases: Vec<(Vec<u8>, dr_status)> = vec![
        (flipped, DR_ERR_WEIGHTS_INVALID),
        (w[..w.len() / 2].to_vec(), DR_ERR_WEIGHTS_INVALID),
        (b"not a weight blob".to_vec(), DR_ERR_WEIGHTS_INVALID),
        (std::mem::take(&mut other), DR_ERR_WEIGHTS_OTHER_CONFIG),
        (
            reencode(w.clone(), |h, _| h.version += 1),
            DR_ERR_WEIGHTS_UNSUPPORTED,
        ),
    ];
    let (raster, ego) = scene("straight");
    for (bytes, want) in cases {
        let (s, ctx) = init_status(&mem, &bytes);
        assert_eq!(s, want);
        assert!(ctx.is_null());
        // A caller ignoring the status and using the memory anyway.
        let (s, out) = plan(mem.ptr().cast(), &raster, &ego, 1);
        assert_eq!(s, DR_ERR_INIT_FAILED);
        assert_fallback(&out, DR_ERR_INIT_FAILED, ego.velocity[0], false);
        assert_eq!(unsafe { dr_proposal(mem.ptr().cast()) }, DR_ERR_INIT_FAILED);
    }
    // A good init over the poisoned memory works.
    let ctx = init(&mem, shipped());
    assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_OK);
}

#[test]
fn never_initialised_and_released_contexts_are_detected() {
    let (raster, ego) = scene("curve");
    let mem = Mem::new(0);
    let (s, out) = plan(mem.ptr().cast(), &raster, &ego, 1);
    assert_eq!(s, DR_ERR_NOT_INITIALISED);
    assert_fallback(&out, DR_ERR_NOT_INITIALISED, ego.velocity[0], false);
    let ctx = init(&mem, shipped());
    assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_OK);
    assert_eq!(unsafe { dr_release(ctx) }, DR_OK);
    assert_eq!(plan(ctx, &raster, &ego, 1).0, DR_ERR_NOT_INITIALISED);
    assert_eq!(unsafe { dr_release(null_mut()) }, DR_OK);
    let (s, out) = plan(null_mut(), &raster, &ego, 1);
    assert_eq!(s, DR_ERR_NULL_POINTER);
    assert_fallback(&out, DR_ERR_NULL_POINTER, ego.velocity[0], false);
    let odd = unsafe { mem.ptr().cast::<u8>().add(4) }.cast();
    assert_eq!(plan(odd, &raster, &ego, 1).0, DR_ERR_MISALIGNED);
}

#[test]
fn plan_rejects_bad_inputs_with_the_fallback() {
    let (raster, ego) = scene("left_turn");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let v = ego.velocity[0];
    assert!(v > 0.5, "the demo ego moves");

    let (s, out) = plan(ctx, &raster[..raster.len() - 1], &ego, 1);
    assert_eq!(s, DR_ERR_RASTER_LENGTH);
    assert_fallback(&out, s, v, false);

    let mut out = zero_output();
    let s = unsafe { dr_plan(ctx, null(), DR_RASTER_LEN, &ego, null(), &mut out) };
    assert_eq!(s, DR_ERR_NULL_POINTER);
    assert_fallback(&out, s, v, false);

    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), null(), null(), &mut out) };
    assert_eq!(s, DR_ERR_NULL_POINTER);
    assert_fallback(&out, s, 0.0, true);

    for steps in [0, DR_MAX_STEPS + 1, u32::MAX] {
        let (s, out) = plan(ctx, &raster, &ego, steps);
        assert_eq!(s, DR_ERR_STEPS);
        assert_fallback(&out, s, v, false);
    }

    // Non-finite: the finite forward speed is kept, else 0; both assumed.
    let mut e = ego;
    e.acceleration[1] = f32::NAN;
    let (s, out) = plan(ctx, &raster, &e, 1);
    assert_eq!(s, DR_ERR_EGO_NON_FINITE);
    assert_fallback(&out, s, v, true);
    e = ego;
    e.velocity[0] = f32::INFINITY;
    let (s, out) = plan(ctx, &raster, &e, 1);
    assert_eq!(s, DR_ERR_EGO_NON_FINITE);
    assert_fallback(&out, s, 0.0, true);

    // Out of range: a 60 m/s status brakes from the 40 m/s bound.
    e = ego;
    e.velocity[0] = 60.0;
    let (s, out) = plan(ctx, &raster, &e, 1);
    assert_eq!(s, DR_ERR_EGO_OUT_OF_RANGE);
    assert_fallback(&out, s, 40.0, true);
    e = ego;
    e.acceleration[0] = -25.0;
    assert_eq!(plan(ctx, &raster, &e, 1).0, DR_ERR_EGO_OUT_OF_RANGE);
    e = ego;
    e.command = 4;
    assert_eq!(plan(ctx, &raster, &e, 1).0, DR_ERR_EGO_OUT_OF_RANGE);
    e = ego;
    e.signal_state = 4;
    assert_eq!(plan(ctx, &raster, &e, 1).0, DR_ERR_EGO_OUT_OF_RANGE);
    e.signal_state = DR_SIGNAL_RED;
    e.stop_distance_m = f32::NAN;
    assert_eq!(plan(ctx, &raster, &e, 1).0, DR_ERR_EGO_NON_FINITE);
    e.stop_distance_m = 2000.0;
    assert_eq!(plan(ctx, &raster, &e, 1).0, DR_ERR_EGO_OUT_OF_RANGE);

    // No output: the status says so, nothing is written.
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, null(), null_mut()) };
    assert_eq!(s, DR_ERR_NULL_POINTER);
    // The context still plans afterwards.
    let (s, out) = plan(ctx, &raster, &ego, 1);
    assert_eq!((s, out.flags), (DR_OK, 0));
}

#[test]
fn stages_check_their_order() {
    let (raster, ego) = scene("right_turn");
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let mut out = zero_output();
    unsafe {
        assert_eq!(dr_proposal(ctx), DR_ERR_STAGE_ORDER);
        // No ego status seen yet: the fallback assumes standstill.
        assert_eq!(dr_refine(ctx, null(), &mut out), DR_ERR_STAGE_ORDER);
        assert_fallback(&out, DR_ERR_STAGE_ORDER, 0.0, true);
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), raster.len(), &ego),
            DR_OK
        );
        assert_eq!(dr_refine(ctx, null(), &mut out), DR_ERR_STAGE_ORDER);
        assert_fallback(&out, DR_ERR_STAGE_ORDER, ego.velocity[0], false);
        // A failed stage forgets the perception too: it must run again.
        assert_eq!(dr_proposal(ctx), DR_ERR_STAGE_ORDER);
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), raster.len(), &ego),
            DR_OK
        );
        assert_eq!(dr_proposal(ctx), DR_OK);
        for steps in [1, 2] {
            let opts = dr_plan_options {
                ddim_steps: steps,
                safety_filter: DR_SAFETY_FILTER_OFF,
            };
            assert_eq!(dr_refine(ctx, &opts, &mut out), DR_OK);
            let (s, whole) = plan(ctx, &raster, &ego, steps);
            assert_eq!(s, DR_OK);
            assert_eq!(out_hash(&out), out_hash(&whole));
            assert_eq!(out.steps, steps);
        }
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), 5, &ego),
            DR_ERR_RASTER_LENGTH
        );
        assert_eq!(
            dr_perception(ctx, raster.as_ptr(), raster.len(), null()),
            DR_ERR_NULL_POINTER
        );
        assert_eq!(dr_proposal(null_mut()), DR_ERR_NULL_POINTER);
    }
}

#[test]
fn plans_equal_the_rust_api_bit_for_bit() {
    plans_equal_rust(shipped());
}

#[test]
fn int8_plans_equal_the_rust_api_bit_for_bit() {
    plans_equal_rust(shipped_int8());
}

/// Every demo scene, 1 and 5 steps, through a context over `weights` in
/// memory of exactly `dr_context_size_for(weights)` bytes.
fn plans_equal_rust(weights: &'static [u8]) {
    let mem = Mem::sized(size_for(weights).unwrap());
    let ctx = init(&mem, weights);
    for name in SCENES {
        let (raster, ego) = scene(name);
        for steps in [1, 5] {
            let (s, out) = plan(ctx, &raster, &ego, steps);
            assert_eq!((s, out.status, out.flags), (DR_OK, DR_OK, 0), "{name}");
            let p = rust_plan(weights, &raster, &ego, steps as usize);
            assert_eq!(out.selected as usize, p.selected);
            assert_eq!(out.steps as usize, p.steps);
            for (c, t) in out.candidates.iter().zip(p.candidates.iter()) {
                for (a, b) in c.iter().zip(t.poses.iter()) {
                    assert_eq!(
                        [a.x.to_bits(), a.y.to_bits(), a.heading.to_bits()],
                        [b.x.to_bits(), b.y.to_bits(), b.heading.to_bits()]
                    );
                }
            }
            let bits = |v: &[f32]| v.iter().map(|s| s.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&out.scores), bits(&p.scores));
            assert_eq!(out_hash(&out), plan_hash(&p));
        }
    }
}

/// Planning the straight demo with `weights` gives the non-finite fallback.
fn assert_non_finite_fallback(weights: &'static [u8]) {
    let mem = Mem::new(0);
    let ctx = init(&mem, weights);
    let (raster, ego) = scene("straight");
    let (s, out) = plan(ctx, &raster, &ego, 1);
    assert_eq!(s, DR_ERR_NON_FINITE_OUTPUT);
    assert_fallback(&out, s, ego.velocity[0], false);
}

/// The shipped blob with every refiner F32 parameter set to `v` (valid CRCs).
fn refiner_params_set_to(v: f32) -> &'static [u8] {
    let w = shipped().to_vec();
    let blob = diffrefiner::format::Blob::parse(&w).unwrap();
    let base = w.as_ptr() as usize;
    let ranges: Vec<(usize, usize)> = blob
        .tensors()
        .filter(|t| {
            t.name().starts_with("refiner.") && t.dtype() == diffrefiner::format::DType::F32
        })
        .map(|t| {
            (
                t.bytes().as_ptr() as usize - base - HEADER_LEN,
                t.bytes().len(),
            )
        })
        .collect();
    assert!(!ranges.is_empty());
    leak(reencode(w.clone(), |_, payload| {
        for (at, len) in ranges {
            for c in payload[at..at + len].chunks_exact_mut(4) {
                c.copy_from_slice(&v.to_le_bytes());
            }
        }
    }))
}

#[test]
fn nan_weights_are_refused_at_init() {
    // Non-finite float weights are refused at load (issue 17.5): before,
    // a NaN in some tensors gave finite, wrong OK plans.
    let mem = Mem::new(0);
    for v in [f32::NAN, f32::INFINITY] {
        let (s, ctx) = init_status(&mem, refiner_params_set_to(v));
        assert_eq!((s, ctx.is_null()), (DR_ERR_WEIGHTS_INVALID, true), "{v}");
    }
}

#[test]
fn overflowing_weights_give_the_non_finite_fallback() {
    // Every refiner float parameter 3e38 (finite, valid CRCs): the sums
    // overflow, the plan is not finite.
    assert_non_finite_fallback(refiner_params_set_to(3e38));
}

#[test]
fn out_of_range_plans_give_the_fallback() {
    // A finite but absurd trajectory-head bias (valid CRCs): the core's
    // output guard refuses the plan, the C API returns the fallback.
    let w = shipped().to_vec();
    let blob = diffrefiner::format::Blob::parse(&w).unwrap();
    let t = blob.tensor("refiner.reg_head.fc2.bias").unwrap();
    let at = t.bytes().as_ptr() as usize - w.as_ptr() as usize - HEADER_LEN;
    let bad = leak(reencode(w.clone(), |_, payload| {
        payload[at..at + 4].copy_from_slice(&1e4f32.to_le_bytes());
    }));
    assert_non_finite_fallback(bad);
}

#[test]
fn scene_reader_matches_the_core() {
    let bytes = std::fs::read(weights_dir().join("demo/stop.bin")).unwrap();
    let (want_raster, want_ego) = scene("stop");
    let mut r = null();
    let mut len = 0usize;
    let mut ego = dr_ego_status::default();
    unsafe {
        assert_eq!(
            dr_scene_from_blob(bytes.as_ptr(), bytes.len(), &mut r, &mut len, &mut ego),
            DR_OK
        );
        assert_eq!(std::slice::from_raw_parts(r, len), &want_raster[..]);
        assert_eq!(ego, want_ego);
        assert_eq!(
            dr_scene_from_blob(bytes.as_ptr(), bytes.len() - 1, &mut r, &mut len, &mut ego),
            DR_ERR_SCENE_INVALID
        );
        // The weights are a valid blob without a `raster` tensor.
        let w = shipped();
        assert_eq!(
            dr_scene_from_blob(w.as_ptr(), w.len(), &mut r, &mut len, &mut ego),
            DR_ERR_SCENE_INVALID
        );
        assert_eq!(
            dr_scene_from_blob(bytes.as_ptr(), bytes.len(), null_mut(), &mut len, &mut ego),
            DR_ERR_NULL_POINTER
        );
    }
}

/// The output hash of a plan that must succeed (a fallback would hash
/// equal on both sides and hide a difference).
fn planned_hash(ctx: *mut dr_context, scene: &(Vec<u8>, dr_ego_status), steps: u32) -> u64 {
    let (s, out) = plan(ctx, &scene.0, &scene.1, steps);
    assert_eq!(s, DR_OK);
    out_hash(&out)
}

#[test]
fn contexts_plan_concurrently_like_sequentially() {
    let scenes: Vec<_> = SCENES.iter().map(|n| scene(n)).collect();
    let order =
        |t: usize| -> Vec<usize> { (0..6).map(|k| (k * (t + 1) + t) % scenes.len()).collect() };
    // Sequential reference: one context, every (thread, tick) plan.
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let want: Vec<Vec<u64>> = (0..2)
        .map(|t| {
            order(t)
                .into_iter()
                .map(|i| planned_hash(ctx, &scenes[i], 1 + (i as u32 % 2)))
                .collect()
        })
        .collect();
    // Two threads, one context each, planning at the same time.
    let got: Vec<Vec<u64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|t| {
                let (scenes, order) = (&scenes, order(t));
                s.spawn(move || {
                    let mem = Mem::new(0);
                    let ctx = init(&mem, shipped());
                    order
                        .into_iter()
                        .map(|i| planned_hash(ctx, &scenes[i], 1 + (i as u32 % 2)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(got, want);
}

#[test]
fn init_and_plan_run_on_a_small_stack() {
    // dr_init writes the ~600 KB (f32) or ~190 KB (int8) workspace in place:
    // no stack temporary of its size in an optimised build (the test
    // profile is opt-level 2).
    let (raster, ego) = scene("stop");
    std::thread::Builder::new()
        .stack_size(64 * 1024)
        .spawn(move || {
            for w in [shipped(), shipped_int8()] {
                let mem = Mem::new(0);
                let ctx = init(&mem, w);
                assert_eq!(plan(ctx, &raster, &ego, 5).0, DR_OK);
            }
        })
        .unwrap()
        .join()
        .unwrap();
}

#[test]
fn context_size_follows_the_blob() {
    let (f32_size, i8_size) = (
        size_for(shipped()).unwrap(),
        size_for(shipped_int8()).unwrap(),
    );
    // Any blob fits dr_context_size(); the int8 path needs its own, smaller
    // workspace, the float path the larger one.
    assert_eq!(f32_size, dr_context_size());
    use diffrefiner::{Int8Workspace, Workspace};
    assert_eq!(f32_size - i8_size, Workspace::BYTES - Int8Workspace::BYTES);
    let f16 = weights_named("diffrefiner-f16.bin");
    assert_eq!(size_for(&f16), Ok(f32_size));
    eprintln!("context: f32/f16 {f32_size} bytes, int8 {i8_size} bytes");

    // size_for validates like dr_init.
    let mut bad = shipped_int8().to_vec();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    assert_eq!(size_for(&bad), Err(DR_ERR_WEIGHTS_INVALID));
    let mut n = 0;
    unsafe {
        assert_eq!(dr_context_size_for(null(), 0, &mut n), DR_ERR_NULL_POINTER);
        let w = shipped_int8();
        assert_eq!(
            dr_context_size_for(w.as_ptr(), w.len(), null_mut()),
            DR_ERR_NULL_POINTER
        );
    }

    // Memory one byte short of a blob's need is refused, and poisoned.
    let (raster, ego) = scene("curve");
    for (w, need) in [(shipped_int8(), i8_size), (shipped(), f32_size)] {
        let mem = Mem::sized(need - 1);
        assert_eq!(init_status(&mem, w), (DR_ERR_MEMORY_TOO_SMALL, null_mut()));
        assert_eq!(
            plan(mem.ptr().cast(), &raster, &ego, 1).0,
            DR_ERR_INIT_FAILED
        );
    }
    // A float blob does not fit memory sized for the int8 one.
    let mem = Mem::sized(i8_size);
    assert_eq!(init_status(&mem, shipped()).0, DR_ERR_MEMORY_TOO_SMALL);
    // Re-initialising a context with the other path's blob switches workspace.
    let mem = Mem::new(0);
    for w in [shipped_int8(), shipped(), shipped_int8()] {
        let ctx = init(&mem, w);
        let (s, out) = plan(ctx, &raster, &ego, 1);
        assert_eq!(s, DR_OK);
        assert_eq!(out_hash(&out), plan_hash(&rust_plan(w, &raster, &ego, 1)));
    }
}

/// The demo scenes and rasters of pseudo-random bytes (on which the
/// network's own perception is garbage, so its selection is often
/// rejected): the C output with the filter on is the core filter's
/// verdict, bit for bit; reselection and braking both occur.
fn filter_matches(weights: &'static [u8]) {
    use diffrefiner::safety::Choice;
    let mem = Mem::sized(size_for(weights).unwrap());
    let ctx = init(&mem, weights);
    let mut inputs: Vec<(String, Vec<u8>, dr_ego_status)> = SCENES
        .iter()
        .map(|n| {
            let (r, e) = scene(n);
            (n.to_string(), r, e)
        })
        .collect();
    let (_, ego) = scene("straight");
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    for k in 0..24 {
        let raster = (0..DR_RASTER_LEN)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                // Sparse returns, like a real raster's.
                if x.is_multiple_of(8) {
                    (x >> 32) as u8
                } else {
                    0
                }
            })
            .collect();
        inputs.push((format!("random {k}"), raster, ego));
    }
    let opts = dr_plan_options {
        ddim_steps: 1,
        safety_filter: DR_SAFETY_FILTER_ON,
    };
    let (mut kept, mut reselected, mut braked) = (0, 0, 0);
    for (name, raster, ego) in &inputs {
        let mut out = zero_output();
        let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), ego, &opts, &mut out) };
        let Some((p, v)) = rust_filtered(weights, raster, ego, 1) else {
            assert_ne!(s, DR_OK, "{name}: the core refused, the C ABI planned");
            continue;
        };
        assert_eq!((s, out.status), (DR_OK, DR_OK), "{name}");
        assert_eq!(out.safety_rejected, v.rejected.any(), "{name}");
        match v.choice {
            Choice::Candidate(i) => {
                let want = if i == p.selected {
                    kept += 1;
                    0
                } else {
                    reselected += 1;
                    DR_FLAG_SAFETY_RESELECTED
                };
                assert_eq!((out.selected as usize, out.flags), (i, want), "{name}");
                let mut q = p;
                q.selected = i;
                assert_eq!(out_hash(&out), plan_hash(&q), "{name}");
            }
            Choice::Brake => {
                braked += 1;
                assert_eq!(out.flags, DR_FLAG_FALLBACK | DR_FLAG_SAFETY_BRAKE, "{name}");
                let t = braking_trajectory(ego.velocity[0]);
                assert!(out.candidates.iter().all(|c| c
                    .iter()
                    .zip(t.poses.iter())
                    .all(|(a, b)| (a.x, a.y, a.heading) == (b.x, b.y, b.heading))));
            }
        }
    }
    eprintln!(
        "safety filter through the C ABI: {kept} kept, {reselected} reselected, {braked} braked"
    );
    assert!(
        kept > 0 && reselected + braked > 0,
        "{kept} kept, {reselected} reselected, {braked} braked"
    );
}

#[test]
fn safety_filter_output_matches_the_core_filter() {
    filter_matches(shipped());
}

#[test]
fn int8_safety_filter_output_matches_the_core_filter() {
    filter_matches(shipped_int8());
}

#[test]
fn safety_filter_option_is_checked() {
    let mem = Mem::new(0);
    let ctx = init(&mem, shipped());
    let (raster, ego) = scene("straight");
    let bad = dr_plan_options {
        ddim_steps: 1,
        safety_filter: 2,
    };
    let mut out = zero_output();
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &bad, &mut out) };
    assert_eq!(s, DR_ERR_SAFETY_FILTER);
    assert_fallback(&out, DR_ERR_SAFETY_FILTER, ego.velocity[0], false);
    assert_eq!(out.safety_rejected, 0);
    assert_eq!(
        unsafe { dr_perception(ctx, raster.as_ptr(), raster.len(), &ego) },
        DR_OK
    );
    assert_eq!(unsafe { dr_proposal(ctx) }, DR_OK);
    assert_eq!(
        unsafe { dr_refine(ctx, &bad, &mut out) },
        DR_ERR_SAFETY_FILTER
    );
    // The stage path with the filter on equals the whole plan with it.
    let on = dr_plan_options {
        ddim_steps: 1,
        safety_filter: DR_SAFETY_FILTER_ON,
    };
    let mut whole = zero_output();
    assert_eq!(
        unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &on, &mut whole) },
        DR_OK
    );
    assert_eq!(
        unsafe { dr_perception(ctx, raster.as_ptr(), raster.len(), &ego) },
        DR_OK
    );
    assert_eq!(unsafe { dr_proposal(ctx) }, DR_OK);
    assert_eq!(unsafe { dr_refine(ctx, &on, &mut out) }, DR_OK);
    assert_eq!(
        (out_hash(&out), out.flags, out.safety_rejected),
        (out_hash(&whole), whole.flags, whole.safety_rejected)
    );
}
