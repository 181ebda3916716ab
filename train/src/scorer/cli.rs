//! `diffrefiner-train score`: a built-in planner on generated or JSON
//! scenes, or plan files (`tools/examples/plan.rs --json`) against JSON scenes.

use super::plan_file::PlanSet;
use super::report::{progress_bar, Report, Scored};
use super::{planners, score_plan, score_scene};
use crate::world::{self, Scene};
use anyhow::Context;
use diffrefiner::Trajectory;
use rayon::prelude::*;
use std::path::PathBuf;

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

    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self)
            .map_or_else(String::new, |v| v.get_name().to_string())
    }
}

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// Planner to score.
    #[arg(long, value_enum, default_value = "expert", conflicts_with = "plans")]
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
    #[arg(long = "scene", value_name = "FILE_OR_DIR")]
    pub scenes: Vec<PathBuf>,
    /// Score plan files written by `tools/examples/plan.rs --json` (or every
    /// `*.json` in a directory) instead of a planner: scene NAME is scored
    /// with NAME.json and its next frame with NAME-next.json. Needs --scene.
    /// Repeatable.
    #[arg(long = "plan", value_name = "FILE_OR_DIR", requires = "scenes")]
    pub plans: Vec<PathBuf>,
    /// Write one JSON line per scene here (name, stratum, metrics, selected).
    #[arg(long, value_name = "OUT.jsonl")]
    pub per_scene: Option<PathBuf>,
}

/// The JSON scenes named by `paths` (files, or directories of `*.json`).
pub fn read_scenes(paths: &[PathBuf]) -> anyhow::Result<Vec<Scene>> {
    crate::scene_json::json_files(paths)?
        .par_iter()
        .map(|f| {
            crate::scene_json::read_scene(f)
                .with_context(|| format!("reading scene {}", f.display()))
        })
        .collect()
}

/// Scores plan files against `scenes` with [`score_plan`] (what `eval`
/// scores its variants with).
pub fn score_plan_files(scenes: &[Scene], plans: &PlanSet) -> anyhow::Result<Vec<Scored>> {
    scenes
        .par_iter()
        .map(|scene| {
            let (cur, next) = plans.plans_of(scene)?;
            let next = next.map(|n| n.trajectory()).transpose()?;
            Ok(Scored {
                metrics: score_plan(scene, &cur.trajectory()?, next.as_ref()),
                selected: Some(cur.selected),
            })
        })
        .collect()
}

/// Scores the scenes named by the arguments (generated or imported) with
/// the planner or the plan files: a one-variant report.
pub fn score(args: &ScoreArgs) -> anyhow::Result<Report> {
    let kind = args.planner;
    let planner = |s: &Scene| Scored {
        metrics: score_scene(s, &mut |sc: &Scene| kind.plan(sc)),
        selected: None,
    };
    let (scenes, results): (Vec<Scene>, Vec<Scored>) = if args.scenes.is_empty() {
        let pb = progress_bar(args.count, "scoring");
        let pairs: Vec<(Scene, Scored)> = (0..args.count)
            .into_par_iter()
            .map(|i| {
                let scene = world::generate(args.split, args.seed, i);
                let m = planner(&scene);
                pb.inc(1);
                (scene, m)
            })
            .collect();
        pb.finish_and_clear();
        pairs.into_iter().unzip()
    } else {
        let scenes = read_scenes(&args.scenes)?;
        let results = if args.plans.is_empty() {
            scenes.par_iter().map(planner).collect()
        } else {
            let plans = PlanSet::new(&args.plans)?;
            let names: Vec<String> = scenes.iter().map(|s| s.name.clone()).collect();
            let unused = plans.unused(&names);
            if !unused.is_empty() {
                eprintln!("note: plan files matching no scene: {}", unused.join(", "));
            }
            score_plan_files(&scenes, &plans)?
        };
        (scenes, results)
    };
    let name = if args.plans.is_empty() {
        kind.name()
    } else {
        "plan".to_string()
    };
    let mut report = Report::new(vec![name]);
    for (s, r) in scenes.iter().zip(results) {
        report.push(s, vec![r])?;
    }
    Ok(report)
}

/// `score --json`: the overall summary, flat, plus `"strata": {NAME: summary}`.
pub fn to_json(report: &Report) -> anyhow::Result<serde_json::Value> {
    let flat = |stratum| -> anyhow::Result<serde_json::Value> {
        let s = report.summaries(stratum);
        let first = s.first().context("no planner in the report")?;
        Ok(serde_json::to_value(first.1)?)
    };
    let mut v = flat(None)?;
    let strata = report.strata_json(|s| flat(Some(s)))?;
    let signal = report
        .signal_summaries()
        .first()
        .filter(|_| report.signal_scenes() > 0)
        .map(|s| serde_json::to_value(s.1))
        .transpose()?;
    if let Some(o) = v.as_object_mut() {
        o.insert("strata".into(), strata);
        o.insert("signal_scenes".into(), signal.into());
    }
    Ok(v)
}

pub fn run(args: &ScoreArgs) -> anyhow::Result<()> {
    let report = score(args)?;
    if let Some(p) = &args.per_scene {
        report.write_per_scene(p)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&to_json(&report)?)?);
        return Ok(());
    }
    report.print_tables();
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
            plans: vec![],
            per_scene: None,
        }
    }

    fn summary(args: &ScoreArgs) -> anyhow::Result<crate::scorer::Summary> {
        Ok(score(args)?.summaries(None)[0].1)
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
        let s = summary(&args(PlannerKind::Cv, vec![dir.clone()])).unwrap();
        assert_eq!(s.scenes, 2);
        assert!((s.mean.nc - 0.5).abs() < 1e-12, "{s:?}");
        let one = summary(&args(PlannerKind::Cv, vec![dir.join("a.json")])).unwrap();
        assert_eq!((one.scenes, one.mean.nc), (1, 1.0));
        assert!(score(&args(PlannerKind::Cv, vec![dir.join("missing.json")])).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn generated_scenes_are_scored_deterministically() {
        let a = summary(&args(PlannerKind::Expert, vec![])).unwrap();
        let b = summary(&args(PlannerKind::Expert, vec![])).unwrap();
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
