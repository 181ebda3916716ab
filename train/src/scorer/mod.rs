//! NAVSIM-style PDM scorer (`docs/SCORER.md`): plans are tracked by a
//! kinematic bicycle ([`tracker`]) and the tracked 10 Hz states scored with
//! NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC and EPDMS ([`metrics`]).

pub mod cli;
pub mod metrics;
pub mod planners;
#[cfg(test)]
mod tests;
pub mod tracker;

pub use metrics::{score_plan, Metrics};

use crate::world::Scene;
use diffrefiner::Trajectory;
use rayon::prelude::*;
use serde::Serialize;

/// Anything that maps a scene to a plan. Closures `FnMut(&Scene) -> Trajectory` are planners.
pub trait Planner {
    fn plan(&mut self, scene: &Scene) -> Trajectory;
}

impl<F: FnMut(&Scene) -> Trajectory> Planner for F {
    fn plan(&mut self, scene: &Scene) -> Trajectory {
        self(scene)
    }
}

/// Plans on `scene` (and on its `next_frame`, for EC) and scores the plan.
pub fn score_scene<P: Planner + ?Sized>(scene: &Scene, planner: &mut P) -> Metrics {
    let plan = planner.plan(scene);
    let next_plan = scene.next_frame.as_deref().map(|next| planner.plan(next));
    score_plan(scene, &plan, next_plan.as_ref())
}

/// Mean metrics over a set of scenes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// Number of scenes scored.
    pub scenes: usize,
    pub nc: f64,
    pub dac: f64,
    pub ddc: f64,
    pub tlc: f64,
    pub ep: f64,
    pub ttc: f64,
    pub lk: f64,
    pub hc: f64,
    pub ec: f64,
    pub epdms: f64,
}

impl Summary {
    /// Means of `metrics`, accumulated in the given order (so sequential and
    /// parallel scoring give bit-identical summaries). All zeros when empty.
    pub fn of(metrics: &[Metrics]) -> Self {
        let mut s = Summary {
            scenes: metrics.len(),
            nc: 0.0,
            dac: 0.0,
            ddc: 0.0,
            tlc: 0.0,
            ep: 0.0,
            ttc: 0.0,
            lk: 0.0,
            hc: 0.0,
            ec: 0.0,
            epdms: 0.0,
        };
        for m in metrics {
            s.nc += m.nc;
            s.dac += m.dac;
            s.ddc += m.ddc;
            s.tlc += m.tlc;
            s.ep += m.ep;
            s.ttc += m.ttc;
            s.lk += m.lk;
            s.hc += m.hc;
            s.ec += m.ec;
            s.epdms += m.epdms;
        }
        let n = metrics.len().max(1) as f64;
        for v in [
            &mut s.nc,
            &mut s.dac,
            &mut s.ddc,
            &mut s.tlc,
            &mut s.ep,
            &mut s.ttc,
            &mut s.lk,
            &mut s.hc,
            &mut s.ec,
            &mut s.epdms,
        ] {
            *v /= n;
        }
        s
    }
}

/// Scores `planner` on every scene, in order.
pub fn score_planner<P: Planner + ?Sized>(scenes: &[Scene], planner: &mut P) -> Summary {
    let metrics: Vec<Metrics> = scenes.iter().map(|s| score_scene(s, planner)).collect();
    Summary::of(&metrics)
}

/// Per-scene metrics of a thread-safe planner, scored in parallel (results
/// in scene order).
pub fn score_scenes_par<F: Fn(&Scene) -> Trajectory + Sync>(
    scenes: &[Scene],
    planner: &F,
) -> Vec<Metrics> {
    scenes
        .par_iter()
        .map(|s| score_scene(s, &mut |sc: &Scene| planner(sc)))
        .collect()
}

/// [`score_planner`] in parallel with rayon; identical results.
pub fn score_planner_par<F: Fn(&Scene) -> Trajectory + Sync>(
    scenes: &[Scene],
    planner: &F,
) -> Summary {
    Summary::of(&score_scenes_par(scenes, planner))
}
