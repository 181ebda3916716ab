//! The planners of `drive`: the expert (the world's driver, rolled out on
//! ground truth), cv and cv-stop (the scorer's baselines) and the model
//! through the C ABI.

use super::traffic::{EgoGate, Mover};
use crate::geom;
use crate::world::expert::{self, EgoState};
use crate::world::idm::Idm;
use crate::world::sim::{self, Obj};
use crate::world::Frame;
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M, TRAJ_POSES};
use diffrefiner::{EgoStatus, Pose, Trajectory};
use diffrefiner_capi as ffi;

/// The world simulation's ego IDM (`world::sim::simulate_steps`).
const EGO_IDM: Idm = Idm {
    a_max: 1.5,
    b: 2.0,
    s0: 3.0,
    headway: 1.4,
};

/// The expert's plan: the world's expert (IDM toward the nearest leader and
/// the stop the junction rules impose, `expert::ego_step` along the route)
/// rolled out 4 s with the other objects moving at constant velocity.
pub fn expert_plan(
    ego: &EgoState,
    route: &Mover,
    objs: &[Obj],
    gate: &EgoGate,
    speed_limit: f32,
) -> Trajectory {
    let path = &route.path;
    let front0 = route.s + EGO_LENGTH_M / 2.0;
    let stop_s = gate.stop.map(|g| front0 + g);
    let mut st = *ego;
    let mut s = route.s;
    let mut objs = objs.to_vec();
    let tf = Frame {
        origin: [ego.x, ego.y],
        heading: ego.h,
    };
    let mut poses = [Pose::default(); TRAJ_POSES];
    let per_pose = 5;
    for k in 0..TRAJ_POSES * per_pose {
        let mut lead = sim::leader(path, s, EGO_LENGTH_M, EGO_WIDTH_M, 0, &objs);
        if let Some(ss) = stop_s {
            let gap = ss - (s + EGO_LENGTH_M / 2.0);
            if lead.is_none_or(|l| gap < l.0) {
                lead = Some((gap, 0.0));
            }
        }
        let v0 = path.vcap(s + st.v * 0.5).min(speed_limit);
        let a = EGO_IDM.accel(st.v, v0, lead);
        (st, s) = expert::ego_step(&st, path, s, a);
        for o in objs.iter_mut().skip(1) {
            o.obb.center = geom::add(o.obb.center, geom::scale(o.vel, sim::DT));
        }
        if (k + 1) % per_pose == 0 {
            let p = tf.point([st.x, st.y]);
            poses[(k + 1) / per_pose - 1] = Pose {
                x: p[0],
                y: p[1],
                heading: geom::wrap_angle(st.h - ego.h),
            };
        }
    }
    Trajectory { poses }
}

/// A loaded weight blob, 16-byte aligned as the blob format wants.
pub struct Weights {
    buf: Vec<u128>,
    len: usize,
}

impl Weights {
    pub fn read(path: &std::path::Path) -> anyhow::Result<Self> {
        let bytes =
            std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        let mut buf = vec![0u128; bytes.len().div_ceil(16)];
        // SAFETY: `buf` holds at least `bytes.len()` bytes; u8 has no alignment.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), buf.as_mut_ptr().cast(), bytes.len())
        };
        Ok(Weights {
            buf,
            len: bytes.len(),
        })
    }

    fn ptr(&self) -> *const u8 {
        self.buf.as_ptr().cast()
    }
}

/// A planning context in heap memory, driven through the C entry points
/// exactly as a C control loop would drive them.
pub struct FfiPlanner<'w> {
    mem: *mut u8,
    layout: std::alloc::Layout,
    ctx: *mut ffi::dr_context,
    _weights: &'w Weights,
    steps: u32,
    safety_filter: bool,
}

/// One plan of the C ABI.
pub struct FfiPlan {
    /// The selected candidate.
    pub plan: Trajectory,
    /// The output carried `DR_FLAG_FALLBACK` (the braking fallback).
    pub fallback: bool,
    /// All candidates (on the fallback: the braking trajectory, 20 times).
    pub candidates: [Trajectory; ffi::DR_NUM_CANDIDATES],
    pub selected: usize,
    /// `DR_FLAG_*` bits.
    pub flags: u32,
    /// The safety filter's rejections (bit i = candidate i).
    pub safety_rejected: u32,
}

impl<'w> FfiPlanner<'w> {
    pub fn new(weights: &'w Weights, steps: u32, safety_filter: bool) -> anyhow::Result<Self> {
        // SAFETY: plain C calls; the pointer and length describe `weights`.
        let mut size = 0usize;
        let s = unsafe { ffi::dr_context_size_for(weights.ptr(), weights.len, &mut size) };
        anyhow::ensure!(s == ffi::DR_OK, "dr_context_size_for: status {s}");
        let layout = std::alloc::Layout::from_size_align(size, ffi::dr_context_align())?;
        // SAFETY: non-zero size.
        let mem = unsafe { std::alloc::alloc_zeroed(layout) };
        anyhow::ensure!(!mem.is_null(), "out of memory for the context");
        let mut ctx = std::ptr::null_mut();
        // SAFETY: `mem` is valid for `size` bytes and aligned; `weights`
        // outlives the planner (borrowed for 'w) and is disjoint from `mem`.
        let s = unsafe { ffi::dr_init(mem.cast(), size, weights.ptr(), weights.len, &mut ctx) };
        if s != ffi::DR_OK {
            // SAFETY: allocated above with this layout.
            unsafe { std::alloc::dealloc(mem, layout) };
            anyhow::bail!("dr_init: status {s}");
        }
        Ok(FfiPlanner {
            mem,
            layout,
            ctx,
            _weights: weights,
            steps,
            safety_filter,
        })
    }

    pub fn plan(&mut self, raster: &[u8], ego: &EgoStatus) -> FfiPlan {
        let e = ffi::dr_ego_status {
            velocity: ego.velocity,
            acceleration: ego.acceleration,
            command: ego.command as u32,
            signal_state: ego.signal.state as u32,
            stop_distance_m: ego.signal.stop_distance_m,
        };
        let opts = ffi::dr_plan_options {
            ddim_steps: self.steps,
            safety_filter: if self.safety_filter {
                ffi::DR_SAFETY_FILTER_ON
            } else {
                ffi::DR_SAFETY_FILTER_OFF
            },
        };
        let mut out = std::mem::MaybeUninit::<ffi::dr_plan_output>::uninit();
        // SAFETY: every pointer is valid for its type; one call at a time
        // (`&mut self`). dr_plan writes the whole output whenever `out` is
        // usable, which it is.
        let out = unsafe {
            ffi::dr_plan(
                self.ctx,
                raster.as_ptr(),
                raster.len(),
                &e,
                &opts,
                out.as_mut_ptr(),
            );
            out.assume_init()
        };
        let sel = (out.selected as usize).min(ffi::DR_NUM_CANDIDATES - 1);
        let mut candidates = [Trajectory::default(); ffi::DR_NUM_CANDIDATES];
        for (c, o) in candidates.iter_mut().zip(out.candidates.iter()) {
            for (p, q) in c.poses.iter_mut().zip(o.iter()) {
                *p = Pose {
                    x: q.x,
                    y: q.y,
                    heading: q.heading,
                };
            }
        }
        // On the fallback the candidates are the braking trajectory: the
        // vehicle brakes along it and asks again at the next replan.
        FfiPlan {
            plan: candidates[sel],
            fallback: out.flags & ffi::DR_FLAG_FALLBACK != 0,
            candidates,
            selected: sel,
            flags: out.flags,
            safety_rejected: out.safety_rejected,
        }
    }
}

impl Drop for FfiPlanner<'_> {
    fn drop(&mut self) {
        // SAFETY: a context of ours, no call running; the memory was
        // allocated with `layout`.
        unsafe {
            ffi::dr_release(self.ctx);
            std::alloc::dealloc(self.mem, self.layout);
        }
    }
}
