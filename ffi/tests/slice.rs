//! The time-sliced plan through the C ABI (`dr_plan_begin` /
//! `dr_plan_step`): `dr_plan`'s output bit for bit (f32 and int8 blobs,
//! the demo scenes, 1 and 5 DDIM steps, with and without the safety
//! filter), the documented number of steps, and every misuse an error
//! with the fallback.

mod common;
use common::*;
use diffrefiner_capi::*;
use std::ptr::null_mut;

/// The whole sliced plan: (status of the last step, its output, steps).
fn sliced(
    ctx: *mut dr_context,
    raster: &[u8],
    ego: &dr_ego_status,
    opts: &dr_plan_options,
) -> (dr_status, dr_plan_output, usize) {
    let s = unsafe { dr_plan_begin(ctx, raster.as_ptr(), raster.len(), ego, opts) };
    assert_eq!(s, DR_OK);
    let mut out = zero_output();
    let mut n = 0;
    loop {
        n += 1;
        let before = out_hash(&out);
        match unsafe { dr_plan_step(ctx, &mut out) } {
            DR_PLAN_PENDING => assert_eq!(out_hash(&out), before, "out written while pending"),
            s => return (s, out, n),
        }
    }
}

fn equal_to_dr_plan(weights: &'static [u8]) {
    let mem = Mem::sized({
        let mut n = 0;
        assert_eq!(
            unsafe { dr_context_size_for(weights.as_ptr(), weights.len(), &mut n) },
            DR_OK
        );
        n
    });
    let ctx = init(&mem, weights);
    for name in SCENES {
        let (raster, ego) = scene(name);
        for (steps, filter) in [(1, 0), (5, 0), (1, 1)] {
            let opts = dr_plan_options {
                ddim_steps: steps,
                safety_filter: filter,
            };
            let mut want = zero_output();
            let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &opts, &mut want) };
            assert_eq!(s, DR_OK, "{name}");
            let (s, got, n) = sliced(ctx, &raster, &ego, &opts);
            assert_eq!(s, DR_OK, "{name}");
            assert_eq!(n, diffrefiner::plan_units(steps as usize), "{name}");
            assert_eq!(got, want, "{name}: {steps} steps, filter {filter}");
            assert_eq!(out_hash(&got), out_hash(&want));
            // A step after the last is refused, with the fallback.
            let mut out = zero_output();
            assert_eq!(unsafe { dr_plan_step(ctx, &mut out) }, DR_ERR_PLAN_STATE);
            assert_eq!(out.status, DR_ERR_PLAN_STATE);
            assert_eq!(out.flags & DR_FLAG_FALLBACK, DR_FLAG_FALLBACK);
        }
    }
}

#[test]
fn sliced_plans_equal_dr_plan_f32() {
    equal_to_dr_plan(shipped());
}

#[test]
fn sliced_plans_equal_dr_plan_int8() {
    equal_to_dr_plan(shipped_int8());
}

#[test]
fn misuse_is_an_error_with_the_fallback() {
    let weights = shipped_int8();
    let mem = Mem::new(0);
    let ctx = init(&mem, weights);
    let (raster, ego) = scene("straight");
    let opts = dr_plan_options {
        ddim_steps: 1,
        safety_filter: 0,
    };
    let mut out = zero_output();
    let step = |out: &mut dr_plan_output| unsafe { dr_plan_step(ctx, out) };
    let begin =
        |r: &[u8], o: &dr_plan_options| unsafe { dr_plan_begin(ctx, r.as_ptr(), r.len(), &ego, o) };

    // A step without a begin.
    assert_eq!(step(&mut out), DR_ERR_PLAN_STATE);
    assert_eq!(out.status, DR_ERR_PLAN_STATE);
    assert_eq!(out.flags & DR_FLAG_FALLBACK, DR_FLAG_FALLBACK);
    // Bad arguments of the begin: dr_plan's errors, and no plan begun.
    assert_eq!(begin(&raster[..100], &opts), DR_ERR_RASTER_LENGTH);
    assert_eq!(step(&mut out), DR_ERR_PLAN_STATE);
    let bad = dr_plan_options {
        ddim_steps: 6,
        safety_filter: 0,
    };
    assert_eq!(begin(&raster, &bad), DR_ERR_STEPS);
    let bad = dr_plan_options {
        ddim_steps: 1,
        safety_filter: 7,
    };
    assert_eq!(begin(&raster, &bad), DR_ERR_SAFETY_FILTER);
    assert_eq!(
        unsafe { dr_plan_begin(null_mut(), raster.as_ptr(), raster.len(), &ego, &opts) },
        DR_ERR_NULL_POINTER
    );
    assert_eq!(
        unsafe { dr_plan_begin(ctx, raster.as_ptr(), raster.len(), std::ptr::null(), &opts) },
        DR_ERR_NULL_POINTER
    );
    // NULL `out` / context for a step.
    assert_eq!(begin(&raster, &opts), DR_OK);
    assert_eq!(
        unsafe { dr_plan_step(ctx, null_mut()) },
        DR_ERR_NULL_POINTER
    );
    assert_eq!(
        step(&mut out),
        DR_ERR_PLAN_STATE,
        "the error ended the plan"
    );
    assert_eq!(
        unsafe { dr_plan_step(null_mut(), &mut out) },
        DR_ERR_NULL_POINTER
    );

    // Another planning call in between ends the sliced plan.
    assert_eq!(begin(&raster, &opts), DR_OK);
    assert_eq!(step(&mut out), DR_PLAN_PENDING);
    let mut other = zero_output();
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &opts, &mut other) };
    assert_eq!(s, DR_OK);
    assert_eq!(step(&mut out), DR_ERR_PLAN_STATE);
    assert_eq!(begin(&raster, &opts), DR_OK);
    assert_eq!(step(&mut out), DR_PLAN_PENDING);
    assert_eq!(
        unsafe { dr_perception(ctx, raster.as_ptr(), raster.len(), &ego) },
        DR_OK
    );
    assert_eq!(step(&mut out), DR_ERR_PLAN_STATE);

    // Weights changed (the context re-initialised) between steps.
    assert_eq!(begin(&raster, &opts), DR_OK);
    assert_eq!(step(&mut out), DR_PLAN_PENDING);
    let f32_weights = shipped();
    let big = Mem::new(0);
    let ctx2 = init(&big, weights);
    let s2 = unsafe { dr_plan_begin(ctx2, raster.as_ptr(), raster.len(), &ego, &opts) };
    assert_eq!(s2, DR_OK);
    let mut ctx_new = null_mut();
    let s = unsafe {
        dr_init(
            big.ptr(),
            big.len(),
            f32_weights.as_ptr(),
            f32_weights.len(),
            &mut ctx_new,
        )
    };
    assert_eq!(s, DR_OK);
    assert_eq!(
        unsafe { dr_plan_step(ctx_new, &mut out) },
        DR_ERR_PLAN_STATE
    );

    // A new begin restarts: the plan then runs to dr_plan's output.
    assert_eq!(begin(&raster, &opts), DR_OK);
    assert_eq!(step(&mut out), DR_PLAN_PENDING);
    let (s, got, n) = sliced(ctx, &raster, &ego, &opts);
    assert_eq!((s, n), (DR_OK, diffrefiner::plan_units(1)));
    assert_eq!(got, other);
}

#[test]
fn a_context_moved_between_steps_continues_the_plan() {
    let weights = shipped_int8();
    let a = Mem::new(0);
    let ctx = init(&a, weights);
    let (raster, ego) = scene("left_turn");
    let opts = dr_plan_options {
        ddim_steps: 2,
        safety_filter: 0,
    };
    let mut want = zero_output();
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), &ego, &opts, &mut want) };
    assert_eq!(s, DR_OK);
    let s = unsafe { dr_plan_begin(ctx, raster.as_ptr(), raster.len(), &ego, &opts) };
    assert_eq!(s, DR_OK);
    let mut out = zero_output();
    for _ in 0..40 {
        assert_eq!(unsafe { dr_plan_step(ctx, &mut out) }, DR_PLAN_PENDING);
    }
    // memcpy the context mid-plan; the old memory is poisoned.
    let b = Mem::new(0);
    unsafe {
        std::ptr::copy_nonoverlapping(a.ptr().cast::<u8>(), b.ptr().cast::<u8>(), a.len());
        std::ptr::write_bytes(a.ptr().cast::<u8>(), 0xA5, a.len());
    }
    let moved = b.ptr().cast::<dr_context>();
    let mut n = 40;
    let s = loop {
        n += 1;
        match unsafe { dr_plan_step(moved, &mut out) } {
            DR_PLAN_PENDING => {}
            s => break s,
        }
    };
    assert_eq!((s, n), (DR_OK, diffrefiner::plan_units(2)));
    assert_eq!(out, want);
}
