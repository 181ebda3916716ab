//! A workspace of the type a model plans in (float paths: `Workspace`,
//! int8: `Int8Workspace`), so benches and measurements treat every weight
//! path alike. Shared by `benches/common` and the trainer's `bench-peer`
//! (included with `#[path]`).

use diffrefiner::{
    perception, plan, proposal, refine, EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions,
    Workspace,
};

/// The workspace of one weight path.
pub enum AnyWorkspace {
    /// f32 / f16 weights.
    Float(Box<Workspace>),
    /// int8 weights.
    Int8(Box<Int8Workspace>),
}

/// Runs `$f(ws)` on whichever workspace `$ws` holds.
macro_rules! with_ws {
    ($ws:expr, |$w:ident| $body:expr) => {
        match $ws {
            AnyWorkspace::Float($w) => $body,
            AnyWorkspace::Int8($w) => $body,
        }
    };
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

    /// [`diffrefiner::plan`].
    #[inline]
    pub fn plan(
        &mut self,
        m: &Model<'_>,
        raster: &[u8],
        ego: &EgoStatus,
        o: &PlanOptions,
    ) -> Result<Plan, Error> {
        with_ws!(self, |w| plan(m, w, raster, ego, o))
    }

    /// [`diffrefiner::perception`].
    #[inline]
    pub fn perception(
        &mut self,
        m: &Model<'_>,
        raster: &[u8],
        ego: &EgoStatus,
    ) -> Result<(), Error> {
        with_ws!(self, |w| perception(m, w, raster, ego))
    }

    /// [`diffrefiner::proposal`].
    #[inline]
    pub fn proposal(&mut self, m: &Model<'_>) -> Result<(), Error> {
        with_ws!(self, |w| proposal(m, w))
    }

    /// [`diffrefiner::refine`].
    #[inline]
    pub fn refine(&mut self, m: &Model<'_>, o: &PlanOptions) -> Result<Plan, Error> {
        with_ws!(self, |w| refine(m, w, o))
    }
}
