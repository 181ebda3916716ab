//! The workspace: every activation and scratch buffer of a plan, as plain
//! arrays whose total size is a compile-time constant
//! ([`WorkspaceOf::BYTES`]). The caller owns it (a `static`, a `Box`, an
//! arena) and lends it to each call; nothing else is allocated.
//!
//! Layout: the stage outputs later stages read (`Perceived`, the
//! proposals) persist between calls, so perception and planning can run on
//! different ticks; every stage's temporaries are carved from two shared
//! arenas (activations `act`, floats `f`) at fixed offsets, the encoder maps
//! first, then — reusing the same memory — the decoder, proposal and
//! refiner buffers. `A` is the activation element (`f32` for the float
//! paths; an int8 path would use `WorkspaceOf<i8>`).

use crate::arena::max;
use crate::backend::{ActElem, SCRATCH_LEN};
use crate::config::{
    AGENT_BOX_LEN, D_MODEL, EGO_STATUS_LEN, FBEV_TOKENS, FGSIM_REGIONS, NUM_AGENT_CLASSES,
    NUM_AGENT_QUERIES, NUM_ANCHORS, SEG_H, SEG_W, TRAJ_POSES,
};
use crate::perception::{argmax, Perceived};
use crate::proposal::Proposed;
use crate::types::{Agent, AgentClass, Pose, Trajectory};

/// Which stage outputs the workspace holds, and for which model (the
/// weights' payload CRC and path).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct State {
    pub perceived: Option<ModelId>,
    pub proposed: Option<ModelId>,
    /// The time-sliced plan in progress (`crate::plan_begin`): its token
    /// and next unit. Any other stage call, and every error, clears it.
    pub slice: Option<SliceMark>,
}

/// A time-sliced plan's place in the workspace.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct SliceMark {
    pub token: u64,
    pub next: u16,
}

/// Identifies a loaded model: payload CRC and weight dtype code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ModelId {
    pub crc: u32,
    pub dtype: u8,
}

/// Activation-arena elements (the largest stage).
pub(crate) const ACT_ARENA: usize = max(
    crate::perception::ACT_NEED,
    max(crate::proposal::ACT_NEED, crate::refiner::ACT_NEED),
);
/// Float-arena elements (the largest stage).
pub(crate) const F_ARENA: usize = max(
    crate::perception::F_NEED,
    max(crate::proposal::F_NEED, crate::refiner::F_NEED),
);

/// Every buffer of a plan; `A` = activation element.
pub struct WorkspaceOf<A> {
    pub(crate) perceived: Perceived<A>,
    pub(crate) proposed: Proposed,
    pub(crate) act: [A; ACT_ARENA],
    pub(crate) f: [f32; F_ARENA],
    pub(crate) scratch: [f32; SCRATCH_LEN],
    pub(crate) state: State,
    /// Time-sliced plans begun in this workspace (part of each one's token).
    pub(crate) begins: u32,
}

/// The workspace of the float paths (F32 and F16 weights).
pub type Workspace = WorkspaceOf<f32>;
/// The workspace of the int8 path (I8 weights): the same layout with i8
/// activations, ≤ 256 KiB.
pub type Int8Workspace = WorkspaceOf<i8>;

impl<A: ActElem> Default for WorkspaceOf<A> {
    fn default() -> Self {
        Self::new()
    }
}

impl<A: ActElem> WorkspaceOf<A> {
    /// Size in bytes (a compile-time constant).
    pub const BYTES: usize = core::mem::size_of::<Self>();

    /// A zeroed workspace (`const`: can initialise a `static`).
    pub const fn new() -> Self {
        let z = A::ZERO;
        Self {
            perceived: Perceived {
                f_bev: [z; D_MODEL * FBEV_TOKENS],
                agent_tokens: [z; NUM_AGENT_QUERIES * D_MODEL],
                planning_token: [z; D_MODEL],
                regions: [[z; FGSIM_REGIONS * D_MODEL]; 2],
                region_keys: [[z; FGSIM_REGIONS * D_MODEL]; 2],
                region_idx: [[0; FGSIM_REGIONS]; 2],
                region_mask: [[0.0; FBEV_TOKENS]; 2],
                seg_argmax: [0; SEG_H * SEG_W],
                agent_boxes: [[0.0; AGENT_BOX_LEN]; NUM_AGENT_QUERIES],
                agent_logits: [[0.0; NUM_AGENT_CLASSES]; NUM_AGENT_QUERIES],
                ego_features: [0.0; EGO_STATUS_LEN],
            },
            proposed: Proposed {
                traj: [[[0.0; 3]; TRAJ_POSES]; NUM_ANCHORS],
                scores: [0.0; NUM_ANCHORS],
            },
            act: [z; ACT_ARENA],
            f: [0.0; F_ARENA],
            scratch: [0.0; SCRATCH_LEN],
            state: State {
                perceived: None,
                proposed: None,
                slice: None,
            },
            begins: 0,
        }
    }

    /// Forgets every stage output: a later proposal or refinement fails
    /// with [`crate::Error::StageOrder`] until a perception succeeds. Every
    /// failed stage does this itself; a caller whose own checks fail between
    /// stages (e.g. the C ABI's argument checks) calls it too.
    pub fn clear(&mut self) {
        self.state = State::default();
    }

    /// True after a successful perception stage.
    pub fn has_perception(&self) -> bool {
        self.state.perceived.is_some()
    }

    /// Semantic class (`SemanticClass` index) per 64×64 cell, row-major,
    /// row 0 = forward edge; `None` before perception.
    pub fn seg_argmax(&self) -> Option<&[u8; SEG_H * SEG_W]> {
        self.has_perception().then_some(&self.perceived.seg_argmax)
    }

    /// The detected agents (one per agent query, most are "nothing": see
    /// [`Agent::confidence`]); `None` before perception.
    pub fn agents(&self) -> Option<[Agent; NUM_AGENT_QUERIES]> {
        if !self.has_perception() {
            return None;
        }
        let p = &self.perceived;
        let mut out = [Agent::default(); NUM_AGENT_QUERIES];
        for ((a, b), l) in out.iter_mut().zip(&p.agent_boxes).zip(&p.agent_logits) {
            let [x, y, heading, length, width, speed] = *b;
            // The most likely class, first on ties (the trainer's argmax).
            let class = AgentClass::from_index(argmax(l)).unwrap_or(AgentClass::Vehicle);
            *a = Agent {
                x,
                y,
                heading,
                length,
                width,
                speed,
                class,
                logits: *l,
            };
        }
        Some(out)
    }

    /// F_bev `[D][16][16]`; `None` before perception.
    pub fn f_bev(&self) -> Option<&[A]> {
        self.has_perception().then_some(&self.perceived.f_bev[..])
    }

    /// The planning token `[D]`; `None` before perception.
    pub fn planning_token(&self) -> Option<&[A]> {
        self.has_perception()
            .then_some(&self.perceived.planning_token[..])
    }

    /// FGSIM regions selected by perception (drivable, agents): F_bev cell
    /// indices, descending mask probability; `None` before perception.
    pub fn regions(&self) -> Option<&[[u16; FGSIM_REGIONS]; 2]> {
        self.has_perception().then_some(&self.perceived.region_idx)
    }

    /// The proposals and their score logits; `None` before the proposal stage.
    pub fn proposals(&self) -> Option<([Trajectory; NUM_ANCHORS], [f32; NUM_ANCHORS])> {
        self.state.proposed?;
        Some((trajectories(&self.proposed.traj), self.proposed.scores))
    }
}

/// `[20][8][3]` values as trajectories.
pub(crate) fn trajectories(v: &[[[f32; 3]; TRAJ_POSES]; NUM_ANCHORS]) -> [Trajectory; NUM_ANCHORS] {
    let mut out = [Trajectory::default(); NUM_ANCHORS];
    for (t, src) in out.iter_mut().zip(v) {
        for (p, &[x, y, heading]) in t.poses.iter_mut().zip(src) {
            *p = Pose { x, y, heading };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_compile_time_and_int8_fits_its_budget() {
        // The largest stage is the encoder: its three feature maps
        // (16×64×64, raster 2×128×128 reused by 32×32×32, 64×16×16).
        assert_eq!(ACT_ARENA, 16 * 64 * 64 + 2 * 128 * 128 + 64 * 16 * 16);
        assert_eq!(Workspace::BYTES, core::mem::size_of::<Workspace>());
        // The int8 path's workspace ≤ 256 KiB (docs/ARCHITECTURE.md, Budgets); the same layout
        // with i8 activations fits.
        let int8 = WorkspaceOf::<i8>::BYTES;
        assert!(int8 <= 256 * 1024, "{int8}");
    }
}
