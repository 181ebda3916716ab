//! Model loading: a weight blob is validated ([`Blob::parse`]: magic,
//! version, fingerprint, lengths, CRCs, table) and then every tensor the
//! network needs is resolved up front — name, dtype and shape — so planning
//! can never meet a missing or malformed tensor. Weights stay in the blob
//! and are read in place.

use core::any::Any;

use crate::backend::{ActElem, Backend, FloatBackend, Int8Backend, Point};
use crate::blocks::Cx;
use crate::config::{NUM_ANCHORS, RASTER_LEN, TRAJ_POSES};
use crate::error::{Error, SliceError, Stage};
use crate::format::{f16, Blob, DType};
use crate::hash::Fnv1a64;
pub use crate::kernels::Floats;
use crate::kernels::KernelError;
use crate::perception::{argmax, Perception};
use crate::plan::{Plan, PlanOptions};
use crate::proposal::Proposal;
use crate::refiner::ddim::DdimStep;
use crate::refiner::Refiner;
use crate::types::EgoStatus;
use crate::workspace::ModelId;
use crate::workspace::WorkspaceOf;
use crate::workspace::{SliceMark, State};

/// Name of the anchor tensor (`[20, 8, 2]` metres, F32 or F16).
pub const ANCHORS_NAME: &str = "anchors";
/// The tensor whose dtype selects the numeric path.
pub const PROBE_NAME: &str = "perception.encoder.conv1.weight";

/// The whole network for backend `B`: every parameter resolved. Use
/// [`Model`] for the float paths; `Net` directly to run with another
/// backend value (e.g. a [`FloatBackend`] with a calibration
/// [`Observer`](crate::backend::Observer)).
pub struct Net<'w, B: Backend<'w>> {
    perception: Perception<'w, B>,
    proposal: Proposal<'w, B>,
    refiner: Refiner<'w, B>,
    anchors: Floats<'w>,
    points: [B::Point; Point::COUNT],
    id: ModelId,
    weights_bytes: usize,
}

impl<'w, B: Backend<'w>> Net<'w, B> {
    /// Parses `bytes` and resolves every tensor for backend `B`.
    pub fn load(bytes: &'w [u8]) -> Result<Self, Error> {
        Self::from_blob(&Blob::parse(bytes)?)
    }

    /// Resolves every tensor of a parsed blob for backend `B`. Every float
    /// tensor of the blob must be finite ([`Blob::check_finite`]): a NaN
    /// weight would otherwise give a finite, wrong plan.
    pub fn from_blob(blob: &Blob<'w>) -> Result<Self, Error> {
        blob.check_finite()?;
        let mut points = [B::Point::default(); Point::COUNT];
        for (slot, &p) in points.iter_mut().zip(Point::ALL.iter()) {
            *slot = B::load_point(blob, p)?;
        }
        let probe = blob.tensor(PROBE_NAME)?;
        Ok(Self {
            perception: Perception::load(blob)?,
            proposal: Proposal::load(blob)?,
            refiner: Refiner::load(blob)?,
            anchors: Floats::load(blob, ANCHORS_NAME, &[NUM_ANCHORS, TRAJ_POSES, 2])?,
            points,
            id: ModelId {
                crc: blob.header().payload_crc,
                dtype: probe.dtype().code(),
            },
            weights_bytes: blob.as_bytes().len(),
        })
    }

    /// Size of the weight blob in bytes.
    pub fn weights_bytes(&self) -> usize {
        self.weights_bytes
    }

    /// The blob's payload CRC (identifies the weights).
    pub fn payload_crc(&self) -> u32 {
        self.id.crc
    }

    /// Perception on `raster` (`RASTER_LEN` bytes, channel-major) and the
    /// ego status; its outputs stay in `ws` for [`Net::proposal`]. Runs
    /// the perception units of the time-sliced plan ([`Net::plan_step`])
    /// one after the other.
    pub fn perception(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        raster: &[u8],
        ego: &EgoStatus,
    ) -> Result<(), Error> {
        invalidate_on_error(ws, |ws| {
            self.begin_in(b, ws, raster, ego)?;
            // Perception units leave the plan alone.
            let mut unused = Plan::empty(1);
            for u in 0..PERCEPTION_UNITS {
                self.unit(b, ws, u, 1, &mut unused)?;
            }
            Ok(())
        })
    }

    /// Checks the inputs and starts a perception (the raster into the
    /// workspace); the workspace holds no stage output afterwards.
    fn begin_in(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        raster: &[u8],
        ego: &EgoStatus,
    ) -> Result<(), Error> {
        // Before any check: a perception that fails leaves no earlier
        // scene's outputs for a later stage to plan from.
        ws.state = State::default();
        if raster.len() != RASTER_LEN {
            return Err(Error::RasterLength {
                len: raster.len(),
                expected: RASTER_LEN,
            });
        }
        ego.validate()?;
        let WorkspaceOf {
            perceived,
            act,
            scratch,
            ..
        } = ws;
        let mut cx = Cx {
            b,
            points: &self.points,
            scratch,
        };
        self.perception
            .begin(&mut cx, raster, &ego.features(), perceived, act)
    }

    /// Unit `u` of the plan ([`plan_units`]; `steps` DDIM steps): the
    /// perception units, then the proposal's, then the refiner's (which
    /// write `plan`). The last perception and proposal units mark their
    /// stage's outputs as present; the last unit selects and checks the
    /// plan and returns `true`. The plan is passed by reference, never
    /// returned by value: each copy of its 2 KiB would sit on the
    /// Cortex-M7's stack.
    fn unit(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        u: usize,
        steps: usize,
        plan: &mut Plan,
    ) -> Result<bool, Error> {
        let WorkspaceOf {
            perceived,
            proposed,
            act,
            f,
            scratch,
            state,
            ..
        } = ws;
        let mut cx = Cx {
            b,
            points: &self.points,
            scratch,
        };
        if u < PERCEPTION_UNITS {
            self.perception.unit(&mut cx, u, perceived, act, f)?;
            if u + 1 == PERCEPTION_UNITS {
                state.perceived = Some(self.id);
            }
            return Ok(false);
        }
        let u = u - PERCEPTION_UNITS;
        if u < PROPOSAL_UNITS {
            self.proposal
                .unit(&mut cx, u, &self.anchors, perceived, proposed, act, f)?;
            if u + 1 == PROPOSAL_UNITS {
                state.proposed = Some(self.id);
            }
            return Ok(false);
        }
        let u = u - PROPOSAL_UNITS;
        let done = self
            .refiner
            .unit(&mut cx, u, steps, perceived, proposed, plan, act, f)?;
        if done {
            plan.selected = argmax(&plan.scores);
            plan.check()?;
        }
        Ok(done)
    }

    /// The proposal decoder on the perception outputs in `ws`. On an error
    /// the workspace holds no stage output any more (as after every failed
    /// stage): only a new perception makes it plan again.
    pub fn proposal(&self, b: &mut B, ws: &mut WorkspaceOf<B::Act>) -> Result<(), Error> {
        invalidate_on_error(ws, |ws| self.proposal_in(b, ws))
    }

    fn proposal_in(&self, b: &mut B, ws: &mut WorkspaceOf<B::Act>) -> Result<(), Error> {
        if ws.state.perceived != Some(self.id) {
            return Err(Error::StageOrder {
                missing: Stage::Perception,
            });
        }
        ws.state.proposed = None;
        ws.state.slice = None;
        let mut unused = Plan::empty(1);
        for u in PERCEPTION_UNITS..PERCEPTION_UNITS + PROPOSAL_UNITS {
            self.unit(b, ws, u, 1, &mut unused)?;
        }
        Ok(())
    }

    /// The diffusion refiner on the proposals in `ws`. On an error the
    /// workspace holds no stage output any more.
    pub fn refine(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        opts: &PlanOptions,
    ) -> Result<Plan, Error> {
        invalidate_on_error(ws, |ws| self.refine_in(b, ws, opts))
    }

    fn refine_in(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        opts: &PlanOptions,
    ) -> Result<Plan, Error> {
        DdimStep::new(opts.ddim_steps, 0)?;
        if ws.state.perceived != Some(self.id) || ws.state.proposed != Some(self.id) {
            return Err(Error::StageOrder {
                missing: Stage::Proposal,
            });
        }
        ws.state.slice = None;
        let steps = opts.ddim_steps;
        let mut plan = Plan::empty(steps);
        let mut done = false;
        for u in PERCEPTION_UNITS + PROPOSAL_UNITS..plan_units(steps) {
            done = self.unit(b, ws, u, steps, &mut plan)?;
        }
        if !done {
            return Err(Error::Kernel(KernelError::BadShape));
        }
        Ok(plan)
    }

    /// Perception, proposals and refinement in one call (inputs are all
    /// checked before any work): [`Net::plan_begin`], then
    /// [`Net::plan_step`] until it returns the plan — the time-sliced
    /// plan run to its end, so both give the same bits.
    pub fn plan(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        raster: &[u8],
        ego: &EgoStatus,
        opts: &PlanOptions,
    ) -> Result<Plan, Error> {
        let mut state = self.plan_begin(b, ws, raster, ego, opts)?;
        let mut plan = Plan::empty(opts.ddim_steps);
        loop {
            if self.plan_step_into(b, ws, &mut state, &mut plan)? {
                return Ok(plan);
            }
        }
    }

    /// Begins a time-sliced plan: checks every input (raster length, ego
    /// status, step count), writes the raster into the workspace and
    /// returns the [`PlanState`] for [`Net::plan_step`]. The workspace
    /// holds no stage output afterwards (a perception has begun).
    pub fn plan_begin(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        raster: &[u8],
        ego: &EgoStatus,
        opts: &PlanOptions,
    ) -> Result<PlanState, Error> {
        invalidate_on_error(ws, |ws| {
            ws.state = State::default();
            DdimStep::new(opts.ddim_steps, 0)?;
            self.begin_in(b, ws, raster, ego)?;
            ws.begins = ws.begins.wrapping_add(1);
            let mut h = Fnv1a64::new();
            h.write(raster);
            for v in ego.features() {
                h.write(&v.to_le_bytes());
            }
            h.write(&(opts.ddim_steps as u32).to_le_bytes());
            h.write(&self.id.crc.to_le_bytes());
            h.write(&[self.id.dtype]);
            h.write(&ws.begins.to_le_bytes());
            let token = h.finish();
            ws.state.slice = Some(SliceMark { token, next: 0 });
            Ok(PlanState {
                token,
                next: 0,
                total: plan_units(opts.ddim_steps) as u16,
                steps: opts.ddim_steps as u8,
                model: self.id,
            })
        })
    }

    /// One step of the time-sliced plan `state` began ([`Net::plan_begin`]):
    /// the next unit of work, a bounded amount (docs/RUNTIME.md, "The
    /// time-sliced plan"). `Ok(None)`: call again; `Ok(Some(plan))`: the
    /// last step, the plan — bit for bit [`Net::plan`]'s. A refused step
    /// ([`Error::Slice`]: after the last, another model, a workspace not
    /// at this plan's next unit) leaves the workspace as it is; any other
    /// error ends the plan and, as every failed stage, leaves no stage
    /// output in the workspace.
    pub fn plan_step(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        state: &mut PlanState,
    ) -> Result<Option<Plan>, Error> {
        let mut plan = Plan::empty(usize::from(state.steps));
        let done = self.plan_step_into(b, ws, state, &mut plan)?;
        Ok(done.then_some(plan))
    }

    /// [`Net::plan_step`] with the plan written into `plan` (the same
    /// `plan` for every step of one plan: the refiner's steps keep their
    /// candidates there) and `Ok(true)` at the last step; `plan` holds the
    /// output only then. Nothing of the plan's size is returned by value
    /// (the Cortex-M7 firmware and the C ABI step this way).
    pub fn plan_step_into(
        &self,
        b: &mut B,
        ws: &mut WorkspaceOf<B::Act>,
        state: &mut PlanState,
        plan: &mut Plan,
    ) -> Result<bool, Error> {
        if state.next >= state.total {
            return Err(Error::Slice(SliceError::Done));
        }
        if state.model != self.id {
            return Err(Error::Slice(SliceError::OtherModel));
        }
        let mark = SliceMark {
            token: state.token,
            next: state.next,
        };
        if ws.state.slice != Some(mark) {
            return Err(Error::Slice(SliceError::NotInWorkspace));
        }
        let (u, steps) = (usize::from(state.next), usize::from(state.steps));
        let out = invalidate_on_error(ws, |ws| self.unit(b, ws, u, steps, plan))?;
        state.next += 1;
        ws.state.slice = if state.next < state.total {
            Some(SliceMark {
                token: state.token,
                next: state.next,
            })
        } else {
            None
        };
        Ok(out)
    }
}

/// Units of work of the perception stage in a time-sliced plan: its steps
/// `0 .. PERCEPTION_UNITS` (a constant; docs/RUNTIME.md).
pub const PERCEPTION_UNITS: usize = crate::perception::UNITS;
/// Units of the proposal stage: the steps after the perception's.
pub const PROPOSAL_UNITS: usize = crate::proposal::UNITS;

/// Units of work of a plan with `ddim_steps` DDIM steps (0 outside
/// `1..=5`): the number of [`plan_step`] calls after [`plan_begin`], a
/// constant of the configuration — no input changes it (docs/RUNTIME.md,
/// "The time-sliced plan").
pub const fn plan_units(ddim_steps: usize) -> usize {
    if ddim_steps == 0 || ddim_steps > crate::config::DDIM_MAX_STEPS {
        return 0;
    }
    PERCEPTION_UNITS + PROPOSAL_UNITS + crate::refiner::units(ddim_steps)
}

/// Where a time-sliced plan is ([`plan_begin`] → [`plan_step`] until it
/// returns the plan): which unit of work comes next, for which model and
/// which begin. Plain data (`Copy`, no reference into the workspace), so
/// a caller keeps it anywhere (the C ABI keeps it in its context).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanState {
    token: u64,
    next: u16,
    total: u16,
    steps: u8,
    model: ModelId,
}

impl PlanState {
    /// Steps taken so far.
    pub fn steps_done(&self) -> usize {
        usize::from(self.next)
    }

    /// Steps of the whole plan ([`plan_units`] of its DDIM steps).
    pub fn steps_total(&self) -> usize {
        usize::from(self.total)
    }

    /// True once the last step returned the plan.
    pub fn is_done(&self) -> bool {
        self.next >= self.total
    }
}

/// Runs one stage; if it fails, the workspace forgets every stage output
/// (the safety rule: after any failed stage no later stage returns a plan
/// until a perception succeeds).
fn invalidate_on_error<A, T>(
    ws: &mut WorkspaceOf<A>,
    stage: impl FnOnce(&mut WorkspaceOf<A>) -> Result<T, Error>,
) -> Result<T, Error> {
    let r = stage(ws);
    if r.is_err() {
        ws.state = State::default();
    }
    r
}

// Variants differ in handle sizes; a no_std crate cannot box them.
#[allow(clippy::large_enum_variant)]
enum Inner<'w> {
    F32(Net<'w, FloatBackend<f32>>),
    F16(Net<'w, FloatBackend<f16>>),
    I8(Net<'w, Int8Backend>),
}

/// The workspace as the float paths' (`None` for an int8 one): lets the
/// planning functions take any workspace and report a mismatch.
fn float_ws<A: ActElem>(ws: &mut WorkspaceOf<A>) -> Option<&mut WorkspaceOf<f32>> {
    (ws as &mut dyn Any).downcast_mut()
}

/// The workspace as the int8 path's (`None` for a float one).
fn int8_ws<A: ActElem>(ws: &mut WorkspaceOf<A>) -> Option<&mut WorkspaceOf<i8>> {
    (ws as &mut dyn Any).downcast_mut()
}

/// Runs `$body` with `$n` bound to the network and `$ws` to the matching
/// workspace, or returns [`Error::WrongWorkspace`].
macro_rules! dispatch {
    ($model:expr, $ws:expr, |$n:ident, $b:ident, $w:ident| $body:expr) => {
        match &$model.0 {
            Inner::F32($n) => {
                let $w = float_ws($ws).ok_or(Error::WrongWorkspace { int8: false })?;
                let $b = &mut FloatBackend::default();
                $body
            }
            Inner::F16($n) => {
                let $w = float_ws($ws).ok_or(Error::WrongWorkspace { int8: false })?;
                let $b = &mut FloatBackend::default();
                $body
            }
            Inner::I8($n) => {
                let $w = int8_ws($ws).ok_or(Error::WrongWorkspace { int8: true })?;
                let $b = &mut Int8Backend;
                $body
            }
        }
    };
}

/// A loaded model: F32 weights, F16 weights with f32 compute, or int8
/// weights on the int8 path (the path follows the dtype of
/// [`PROBE_NAME`]). The float paths plan in a [`crate::Workspace`], the
/// int8 path in an [`crate::Int8Workspace`]; the planning functions take
/// either and return [`Error::WrongWorkspace`] on a mismatch.
pub struct Model<'w>(Inner<'w>);

impl<'w> Model<'w> {
    /// Validates the blob and resolves every tensor the network needs
    /// (for int8 weights also every activation point's scale and zero
    /// point). Errors name the tensor and what is wrong with it
    /// ([`FormatError::NotFound`](crate::format::FormatError::NotFound), `WrongDType`, `ShapeMismatch`,
    /// `BadQuantParam`, `NonFinite`), or the blob-level problem (CRC, another
    /// configuration's fingerprint, ...).
    // Not inlined: scripts/panic-sites.sh walks the call graph from it.
    #[inline(never)]
    pub fn from_bytes(bytes: &'w [u8]) -> Result<Self, Error> {
        let blob = Blob::parse(bytes)?;
        match blob.tensor(PROBE_NAME)?.dtype() {
            DType::F32 => Ok(Model(Inner::F32(Net::from_blob(&blob)?))),
            DType::F16 => Ok(Model(Inner::F16(Net::from_blob(&blob)?))),
            DType::I8 => Ok(Model(Inner::I8(Net::from_blob(&blob)?))),
            dtype => Err(Error::UnsupportedWeights { dtype }),
        }
    }

    /// Storage type of the weights (`I8`: the int8 path).
    pub fn dtype(&self) -> DType {
        match &self.0 {
            Inner::F32(_) => DType::F32,
            Inner::F16(_) => DType::F16,
            Inner::I8(_) => DType::I8,
        }
    }

    /// True for the int8 path (plan with an [`crate::Int8Workspace`]).
    pub fn is_int8(&self) -> bool {
        matches!(self.0, Inner::I8(_))
    }

    /// Bytes of the workspace this model plans in.
    pub fn workspace_bytes(&self) -> usize {
        if self.is_int8() {
            WorkspaceOf::<i8>::BYTES
        } else {
            WorkspaceOf::<f32>::BYTES
        }
    }

    /// Size of the weight blob in bytes.
    pub fn weights_bytes(&self) -> usize {
        match &self.0 {
            Inner::F32(n) => n.weights_bytes(),
            Inner::F16(n) => n.weights_bytes(),
            Inner::I8(n) => n.weights_bytes(),
        }
    }

    /// The blob's payload CRC.
    pub fn payload_crc(&self) -> u32 {
        match &self.0 {
            Inner::F32(n) => n.payload_crc(),
            Inner::F16(n) => n.payload_crc(),
            Inner::I8(n) => n.payload_crc(),
        }
    }
}

/// See [`Net::perception`]. `ws`: a [`crate::Workspace`] for float
/// weights, an [`crate::Int8Workspace`] for int8 weights.
pub fn perception<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    raster: &[u8],
    ego: &EgoStatus,
) -> Result<(), Error> {
    invalidate_on_error(ws, |ws| {
        dispatch!(model, ws, |n, b, w| n.perception(b, w, raster, ego))
    })
}

/// See [`Net::proposal`].
pub fn proposal<A: ActElem>(model: &Model<'_>, ws: &mut WorkspaceOf<A>) -> Result<(), Error> {
    invalidate_on_error(ws, |ws| dispatch!(model, ws, |n, b, w| n.proposal(b, w)))
}

/// See [`Net::refine`].
pub fn refine<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    opts: &PlanOptions,
) -> Result<Plan, Error> {
    invalidate_on_error(ws, |ws| {
        dispatch!(model, ws, |n, b, w| n.refine(b, w, opts))
    })
}

/// Plans: perception → proposals → `opts.ddim_steps` refinement steps.
/// Every input is checked first (raster length, ego status, step count);
/// a bad input is an error, never a panic. `ws` must match the model's
/// path ([`Model::is_int8`]), else [`Error::WrongWorkspace`].
pub fn plan<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    raster: &[u8],
    ego: &EgoStatus,
    opts: &PlanOptions,
) -> Result<Plan, Error> {
    invalidate_on_error(ws, |ws| {
        dispatch!(model, ws, |n, b, w| n.plan(b, w, raster, ego, opts))
    })
}

/// Begins a time-sliced plan ([`Net::plan_begin`]): every input checked,
/// the raster written into `ws`; then call [`plan_step`] with the returned
/// state until it gives the plan, [`plan`]'s bit for bit.
pub fn plan_begin<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    raster: &[u8],
    ego: &EgoStatus,
    opts: &PlanOptions,
) -> Result<PlanState, Error> {
    invalidate_on_error(ws, |ws| {
        dispatch!(model, ws, |n, b, w| n.plan_begin(b, w, raster, ego, opts))
    })
}

/// One bounded unit of work of the time-sliced plan `state`
/// ([`Net::plan_step`]): `Ok(None)` until the last, which returns the plan.
pub fn plan_step<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    state: &mut PlanState,
) -> Result<Option<Plan>, Error> {
    dispatch!(model, ws, |n, b, w| n.plan_step(b, w, state))
}

/// [`plan_step`] writing the plan into `plan` (pass the same one to every
/// step of a plan), `Ok(true)` at the last step ([`Net::plan_step_into`]):
/// for small stacks, nothing of the plan's size is returned by value.
pub fn plan_step_into<A: ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    state: &mut PlanState,
    plan: &mut Plan,
) -> Result<bool, Error> {
    dispatch!(model, ws, |n, b, w| n.plan_step_into(b, w, state, plan))
}
