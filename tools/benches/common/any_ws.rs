//! An owned workspace of the type a model plans in (float paths:
//! `Workspace`, int8: `Int8Workspace`), lent to a core [`Planner`] per call,
//! so benches and measurements treat every weight path alike. Shared by
//! `tools/benches/common` and the trainer's `bench-peer` (included with `#[path]`).

use diffrefiner::{
    EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions, Planner, PlannerWorkspace, Workspace,
};

/// The workspace of one weight path, on the heap.
pub enum AnyWorkspace {
    /// f32 / f16 weights.
    Float(Box<Workspace>),
    /// int8 weights.
    Int8(Box<Int8Workspace>),
}

#[allow(dead_code)] // each user takes a different subset
impl AnyWorkspace {
    /// The workspace `model` plans in ([`Model::is_int8`]).
    pub fn for_model(model: &Model<'_>) -> Self {
        if model.is_int8() {
            AnyWorkspace::Int8(Box::new(Int8Workspace::new()))
        } else {
            AnyWorkspace::Float(Box::new(Workspace::new()))
        }
    }

    /// A planner of `m` over this workspace.
    #[inline]
    pub fn planner<'m, 'w>(&mut self, m: &'m Model<'w>) -> Result<Planner<'m, 'w, '_>, Error> {
        Planner::new(
            m,
            match self {
                AnyWorkspace::Float(w) => PlannerWorkspace::Float(w),
                AnyWorkspace::Int8(w) => PlannerWorkspace::Int8(w),
            },
        )
    }

    /// [`Planner::plan`].
    #[inline]
    pub fn plan(
        &mut self,
        m: &Model<'_>,
        raster: &[u8],
        ego: &EgoStatus,
        o: &PlanOptions,
    ) -> Result<Plan, Error> {
        self.planner(m)?.plan(raster, ego, o)
    }

    /// [`Planner::perception`].
    #[inline]
    pub fn perception(
        &mut self,
        m: &Model<'_>,
        raster: &[u8],
        ego: &EgoStatus,
    ) -> Result<(), Error> {
        self.planner(m)?.perception(raster, ego)
    }

    /// [`Planner::proposal`].
    #[inline]
    pub fn proposal(&mut self, m: &Model<'_>) -> Result<(), Error> {
        self.planner(m)?.proposal()
    }

    /// [`Planner::refine`].
    #[inline]
    pub fn refine(&mut self, m: &Model<'_>, o: &PlanOptions) -> Result<Plan, Error> {
        self.planner(m)?.refine(o)
    }
}
