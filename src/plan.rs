//! Planner outputs and options.

use crate::config::{BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, BEV_Y_MIN, DDIM_MAX_STEPS, NUM_ANCHORS};
use crate::error::Error;
use crate::types::Trajectory;

/// How far (metres) a returned pose may lie outside the BEV grid the
/// network perceives (x ∈ [−8, 56), y ∈ [−32, 32)). At the ego's top speed
/// (`config::EGO_MAX_SPEED`, 15 m/s) the 4 s horizon is 60 m, inside.
pub const PLAN_MARGIN_M: f32 = 8.0;
/// Range of every returned pose's x (metres, ego frame), both ends included.
pub const PLAN_X_RANGE: [f32; 2] = [BEV_X_MIN - PLAN_MARGIN_M, BEV_X_MAX + PLAN_MARGIN_M];
/// Range of every returned pose's y (metres, ego frame), both ends included.
pub const PLAN_Y_RANGE: [f32; 2] = [BEV_Y_MIN - PLAN_MARGIN_M, BEV_Y_MAX + PLAN_MARGIN_M];
/// Range of every returned heading (radians; the head's tanh·π).
pub const PLAN_HEADING_RANGE: [f32; 2] = [-core::f32::consts::PI, core::f32::consts::PI];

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
    /// An all-zero plan of `steps` DDIM steps (e.g. the buffer
    /// [`crate::plan_step_into`] writes; not a valid plan itself).
    pub fn empty(steps: usize) -> Self {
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

    /// The output guard of every plan the planning functions return:
    /// every pose inside [`PLAN_X_RANGE`], [`PLAN_Y_RANGE`],
    /// [`PLAN_HEADING_RANGE`] (which also excludes NaN), every score finite,
    /// `selected` < 20 and `steps` in 1..=5; else
    /// [`Error::OutputOutOfRange`] naming the first bad candidate. Pathological
    /// weights (valid CRCs, absurd values) get here, and so, rarely, does
    /// an input unlike any the model was trained on (a random-byte raster
    /// can push one candidate's lateral offset past 40 m).
    pub fn check(&self) -> Result<(), Error> {
        let within = |v: f32, r: [f32; 2]| r[0] <= v && v <= r[1];
        for (i, (t, s)) in self.candidates.iter().zip(&self.scores).enumerate() {
            let poses_ok = t.poses.iter().all(|p| {
                within(p.x, PLAN_X_RANGE)
                    && within(p.y, PLAN_Y_RANGE)
                    && within(p.heading, PLAN_HEADING_RANGE)
            });
            if !(poses_ok && s.is_finite()) {
                return Err(Error::OutputOutOfRange { candidate: i });
            }
        }
        if self.selected >= NUM_ANCHORS || !(1..=DDIM_MAX_STEPS).contains(&self.steps) {
            return Err(Error::OutputOutOfRange {
                candidate: self.selected,
            });
        }
        Ok(())
    }

    /// The selected trajectory.
    pub fn trajectory(&self) -> Trajectory {
        self.candidates
            .get(self.selected)
            .copied()
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn valid() -> Plan {
        let mut p = Plan::empty(1);
        p.selected = 19;
        p
    }

    #[test]
    fn check_accepts_the_range_ends_and_rejects_anything_beyond() {
        assert_eq!(PLAN_X_RANGE, [-16.0, 64.0]);
        assert_eq!(PLAN_Y_RANGE, [-40.0, 40.0]);
        let mut p = valid();
        p.candidates[0].poses[0].x = -16.0;
        p.candidates[0].poses[1].x = 64.0;
        p.candidates[1].poses[7].y = -40.0;
        p.candidates[2].poses[3].y = 40.0;
        p.candidates[3].poses[0].heading = -core::f32::consts::PI;
        p.candidates[3].poses[1].heading = core::f32::consts::PI;
        p.scores[4] = -1e30;
        assert_eq!(p.check(), Ok(()));
        let bad = |c: usize, f: fn(&mut Plan, usize)| {
            let mut q = p;
            f(&mut q, c);
            assert_eq!(q.check(), Err(Error::OutputOutOfRange { candidate: c }));
        };
        bad(5, |q, c| q.candidates[c].poses[2].x = 64.001);
        bad(6, |q, c| q.candidates[c].poses[7].x = -16.01);
        bad(7, |q, c| q.candidates[c].poses[0].y = 40.01);
        bad(8, |q, c| q.candidates[c].poses[4].y = f32::NEG_INFINITY);
        bad(9, |q, c| {
            q.candidates[c].poses[5].heading = f32::from_bits(core::f32::consts::PI.to_bits() + 1)
        });
        bad(10, |q, c| q.candidates[c].poses[5].x = f32::NAN);
        bad(11, |q, c| q.candidates[c].poses[6].heading = f32::NAN);
        bad(12, |q, c| q.scores[c] = f32::INFINITY);
        bad(19, |q, c| q.scores[c] = f32::NAN);
        // The first bad candidate is named.
        let mut q = p;
        q.scores[15] = f32::NAN;
        q.candidates[13].poses[0].y = 1e9;
        assert_eq!(q.check(), Err(Error::OutputOutOfRange { candidate: 13 }));
    }

    #[test]
    fn check_rejects_a_bad_selection_or_step_count() {
        let mut p = valid();
        p.selected = NUM_ANCHORS;
        assert_eq!(
            p.check(),
            Err(Error::OutputOutOfRange {
                candidate: NUM_ANCHORS
            })
        );
        for steps in [0, DDIM_MAX_STEPS + 1] {
            let mut p = valid();
            p.steps = steps;
            assert_eq!(p.check(), Err(Error::OutputOutOfRange { candidate: 19 }));
        }
        let mut p = valid();
        p.steps = DDIM_MAX_STEPS;
        assert_eq!(p.check(), Ok(()));
    }
}
