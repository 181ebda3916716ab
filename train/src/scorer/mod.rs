//! NAVSIM-style PDM scorer (`docs/SCORER.md`): plans are tracked by a
//! kinematic bicycle ([`tracker`]) and the tracked 10 Hz states scored with
//! NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC and EPDMS ([`metrics`]).

pub mod cli;
pub mod ego;
pub mod metrics;
pub mod plan_file;
pub mod planners;
pub mod report;
pub mod strata;
#[cfg(test)]
mod tests;
pub mod tracker;

pub use metrics::{score_plan, Metrics, METRIC_NAMES};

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

/// Mean metrics over a set of scenes. Serialises flat:
/// `{"scenes": N, "nc": …, …, "epdms": …}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// Number of scenes scored.
    pub scenes: usize,
    /// Mean of each sub-score (EPDMS is the mean of per-scene EPDMS).
    #[serde(flatten)]
    pub mean: Metrics,
}

impl Summary {
    /// Summary of `metrics` (see [`Metrics::mean`]).
    pub fn of(metrics: &[Metrics]) -> Self {
        Summary {
            scenes: metrics.len(),
            mean: Metrics::mean(metrics),
        }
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
