//! [`Planner`]: a loaded [`Model`] together with the workspace of its path,
//! so callers plan without choosing a workspace type at every call. The
//! C ABI, the examples, the benches and the trainer all plan through it;
//! the generic stage functions of [`crate::model`] stay for callers that
//! know their path at compile time.

use crate::config::{NUM_AGENT_QUERIES, SEG_H, SEG_W};
use crate::error::Error;
use crate::model::{
    perception, plan, plan_begin, plan_step, plan_step_into, proposal, refine, Model, PlanState,
};
use crate::plan::{Plan, PlanOptions};
use crate::types::{Agent, EgoStatus};
use crate::workspace::{Int8Workspace, Workspace};

/// The workspace a model plans in, borrowed from the caller (a `static`,
/// a `Box`, a memory block): [`Workspace`] for F32 / F16 weights,
/// [`Int8Workspace`] for int8 weights ([`Model::is_int8`]).
pub enum PlannerWorkspace<'a> {
    /// The float paths' workspace.
    Float(&'a mut Workspace),
    /// The int8 path's workspace.
    Int8(&'a mut Int8Workspace),
}

impl PlannerWorkspace<'_> {
    /// True for the int8 path's workspace.
    pub fn is_int8(&self) -> bool {
        matches!(self, PlannerWorkspace::Int8(_))
    }
}

/// Runs `$body` with `$w` bound to whichever workspace the planner holds.
macro_rules! with_ws {
    ($ws:expr, |$w:ident| $body:expr) => {
        match $ws {
            PlannerWorkspace::Float($w) => $body,
            PlannerWorkspace::Int8($w) => $body,
        }
    };
}

/// A model and the workspace of its path. Every stage keeps the safety
/// rule of the stage functions: after any failed stage no later stage
/// returns a plan until a perception succeeds.
pub struct Planner<'m, 'w, 'a> {
    model: &'m Model<'w>,
    ws: PlannerWorkspace<'a>,
}

impl<'m, 'w, 'a> Planner<'m, 'w, 'a> {
    /// Pairs `model` with `ws`; [`Error::WrongWorkspace`] if `ws` is not
    /// the workspace of the model's path.
    pub fn new(model: &'m Model<'w>, ws: PlannerWorkspace<'a>) -> Result<Self, Error> {
        if model.is_int8() != ws.is_int8() {
            return Err(Error::WrongWorkspace {
                int8: model.is_int8(),
            });
        }
        Ok(Self { model, ws })
    }

    /// The model.
    pub fn model(&self) -> &'m Model<'w> {
        self.model
    }

    /// Perception → proposals → `opts.ddim_steps` refinement steps
    /// ([`crate::plan()`]).
    pub fn plan(
        &mut self,
        raster: &[u8],
        ego: &EgoStatus,
        opts: &PlanOptions,
    ) -> Result<Plan, Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| plan(m, w, raster, ego, opts))
    }

    /// Begins a time-sliced plan ([`crate::plan_begin()`]).
    pub fn plan_begin(
        &mut self,
        raster: &[u8],
        ego: &EgoStatus,
        opts: &PlanOptions,
    ) -> Result<PlanState, Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| plan_begin(m, w, raster, ego, opts))
    }

    /// One step of it ([`crate::plan_step()`]): `Some(plan)` at the last.
    pub fn plan_step(&mut self, state: &mut PlanState) -> Result<Option<Plan>, Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| plan_step(m, w, state))
    }

    /// One step writing into `plan` ([`crate::plan_step_into()`]): `true`
    /// at the last.
    pub fn plan_step_into(
        &mut self,
        state: &mut PlanState,
        plan: &mut Plan,
    ) -> Result<bool, Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| plan_step_into(m, w, state, plan))
    }

    /// The perception stage ([`crate::perception()`]).
    pub fn perception(&mut self, raster: &[u8], ego: &EgoStatus) -> Result<(), Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| perception(m, w, raster, ego))
    }

    /// The proposal stage ([`crate::proposal()`]).
    pub fn proposal(&mut self) -> Result<(), Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| proposal(m, w))
    }

    /// The refiner ([`crate::refine()`]).
    pub fn refine(&mut self, opts: &PlanOptions) -> Result<Plan, Error> {
        let m = self.model;
        with_ws!(&mut self.ws, |w| refine(m, w, opts))
    }

    /// Forgets every stage output ([`crate::WorkspaceOf::clear`]).
    pub fn clear(&mut self) {
        with_ws!(&mut self.ws, |w| w.clear())
    }

    /// The semantic map of the last perception
    /// ([`crate::WorkspaceOf::seg_argmax`]).
    pub fn seg_argmax(&self) -> Option<&[u8; SEG_H * SEG_W]> {
        with_ws!(&self.ws, |w| w.seg_argmax())
    }

    /// The detected agents of the last perception
    /// ([`crate::WorkspaceOf::agents`]).
    pub fn agents(&self) -> Option<[Agent; NUM_AGENT_QUERIES]> {
        with_ws!(&self.ws, |w| w.agents())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn workspace_kind_is_reported() {
        let mut ws = Int8Workspace::new();
        assert!(PlannerWorkspace::Int8(&mut ws).is_int8());
    }
}
