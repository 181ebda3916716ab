//! `diffrefiner-train score`.

use super::{planners, score_scene, score_scenes_par, Metrics, Summary, METRIC_NAMES};
use crate::world::{self, Scene};
use anyhow::Context;
use diffrefiner::Trajectory;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Built-in planners.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlannerKind {
    /// The scene's expert trajectory (ground truth).
    Expert,
    /// Constant velocity along the current heading.
    Cv,
    /// Along the current heading, braking to a stop at 3 m/s².
    CvStop,
}

impl PlannerKind {
    pub fn plan(self, scene: &Scene) -> Trajectory {
        match self {
            PlannerKind::Expert => planners::expert(scene),
            PlannerKind::Cv => planners::cv(scene),
            PlannerKind::CvStop => planners::cv_stop(scene),
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// Planner to score.
    #[arg(long, value_enum, default_value = "expert")]
    pub planner: PlannerKind,
    /// Split to score on.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Number of scenes.
    #[arg(long, default_value_t = 100)]
    pub count: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Score these JSON scene files (or every `*.json` in a directory)
    /// instead of generated scenes. Repeatable.
    #[arg(long = "scene", value_name = "FILE.json")]
    pub scenes: Vec<PathBuf>,
}

/// Scene files named by `--scene`: files as given, directories expanded to
/// their `*.json` files in name order.
fn scene_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading directory {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && f.extension().is_some_and(|x| x == "json"))
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn progress(len: u64) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), indicatif::ProgressDrawTarget::stderr());
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
    {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message("scoring");
    pb
}

/// Scores the scenes named by the arguments (generated or imported).
pub fn score(args: &ScoreArgs) -> anyhow::Result<Summary> {
    let kind = args.planner;
    let metrics: Vec<Metrics> = if args.scenes.is_empty() {
        let pb = progress(args.count);
        let m = (0..args.count)
            .into_par_iter()
            .map(|i| {
                let scene = world::generate(args.split, args.seed, i);
                let m = score_scene(&scene, &mut |s: &Scene| kind.plan(s));
                pb.inc(1);
                m
            })
            .collect();
        pb.finish_and_clear();
        m
    } else {
        let files = scene_files(&args.scenes)?;
        anyhow::ensure!(
            !files.is_empty(),
            "no scene files found in {:?}",
            args.scenes
        );
        let scenes = files
            .iter()
            .map(|f: &PathBuf| {
                crate::scene_json::read_scene(Path::new(f))
                    .with_context(|| format!("reading scene {}", f.display()))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        score_scenes_par(&scenes, &|s: &Scene| kind.plan(s))
    };
    Ok(Summary::of(&metrics))
}

pub fn run(args: &ScoreArgs) -> anyhow::Result<()> {
    let s = score(args)?;
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(());
    }
    let name = clap::ValueEnum::to_possible_value(&args.planner)
        .map_or_else(String::new, |v| v.get_name().to_string());
    println!("planner {name}, {} scenes", s.scenes);
    println!("{:<8} {:>7}", "metric", "mean");
    for (name, v) in METRIC_NAMES.iter().zip(s.mean.values()) {
        println!("{name:<8} {v:>7.4}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;

    fn args(planner: PlannerKind, scenes: Vec<PathBuf>) -> ScoreArgs {
        ScoreArgs {
            planner,
            split: world::Split::Test,
            count: 3,
            seed: 0,
            json: true,
            scenes,
        }
    }

    #[test]
    fn scores_json_scene_files_and_directories() {
        let dir =
            std::env::temp_dir().join(format!("diffrefiner-score-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = fixtures::straight_road(1, 3.5, 8.0);
        let mut bad = good.clone();
        bad.agents.push(fixtures::straight_agent(
            1,
            world::AgentKind::Vehicle,
            [20.0, 0.0],
            0.0,
            0.0,
        ));
        std::fs::write(dir.join("a.json"), serde_json::to_string(&good).unwrap()).unwrap();
        std::fs::write(dir.join("b.json"), serde_json::to_string(&bad).unwrap()).unwrap();
        std::fs::write(dir.join("notes.txt"), "ignored").unwrap();
        // cv drives into the stopped car of b.json only.
        let s = score(&args(PlannerKind::Cv, vec![dir.clone()])).unwrap();
        assert_eq!(s.scenes, 2);
        assert!((s.mean.nc - 0.5).abs() < 1e-12, "{s:?}");
        let one = score(&args(PlannerKind::Cv, vec![dir.join("a.json")])).unwrap();
        assert_eq!((one.scenes, one.mean.nc), (1, 1.0));
        assert!(score(&args(PlannerKind::Cv, vec![dir.join("missing.json")])).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn generated_scenes_are_scored_deterministically() {
        let a = score(&args(PlannerKind::Expert, vec![])).unwrap();
        let b = score(&args(PlannerKind::Expert, vec![])).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.scenes, 3);
        let json = serde_json::to_value(a).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        for k in [
            "scenes", "nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms",
        ] {
            assert!(keys.contains(&k), "{k}");
        }
        assert_eq!(keys.len(), 11);
    }
}
