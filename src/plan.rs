//! Planner outputs and options.

use crate::config::{DDIM_MAX_STEPS, NUM_ANCHORS};
use crate::types::Trajectory;

/// Options of a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanOptions {
    /// DDIM refinement steps, `1..=DDIM_MAX_STEPS` (default 1).
    pub ddim_steps: usize,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self { ddim_steps: 1 }
    }
}

impl PlanOptions {
    /// Largest accepted `ddim_steps`.
    pub const MAX_STEPS: usize = DDIM_MAX_STEPS;
}

/// The refiner's output: every refined candidate with its confidence logit,
/// and the plan (the highest score, first on ties).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    /// The 20 refined candidates (8 poses each, ego frame).
    pub candidates: [Trajectory; NUM_ANCHORS],
    /// Their confidence logits (proposal logit + refiner correction).
    pub scores: [f32; NUM_ANCHORS],
    /// Index of the selected candidate.
    pub selected: usize,
    /// DDIM steps run.
    pub steps: usize,
}

impl Plan {
    pub(crate) fn empty(steps: usize) -> Self {
        Self {
            candidates: [Trajectory::default(); NUM_ANCHORS],
            scores: [0.0; NUM_ANCHORS],
            selected: 0,
            steps,
        }
    }

    /// 64-bit FNV-1a ([`crate::hash`]) over, in order, every candidate's
    /// 8 × (x, y, heading) as f32 LE bytes, the 20 scores as f32 LE, and
    /// `selected` as u32 LE: pins outputs byte-for-byte across machines.
    pub fn output_hash(&self) -> u64 {
        let mut h = crate::hash::Fnv1a64::new();
        for p in self.candidates.iter().flat_map(|t| t.poses.iter()) {
            for v in [p.x, p.y, p.heading] {
                h.write(&v.to_le_bytes());
            }
        }
        for s in &self.scores {
            h.write(&s.to_le_bytes());
        }
        h.write(&(self.selected as u32).to_le_bytes());
        h.finish()
    }

    /// The selected trajectory.
    pub fn trajectory(&self) -> Trajectory {
        self.candidates
            .get(self.selected)
            .copied()
            .unwrap_or_default()
    }
}
