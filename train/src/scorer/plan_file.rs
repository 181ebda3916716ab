//! Plan files: the JSON object `cargo run --example plan -- --json` prints
//! (`tools/examples/plan.rs`). Read here for `score --plan` and `render --plan`;
//! only `candidates` (`[20][8][3]`: x, y, heading in the ego frame) and
//! `selected` are used, other fields are ignored.

use crate::world::Scene;
use anyhow::Context;
use diffrefiner::config::TRAJ_POSES;
use diffrefiner::{Pose, Trajectory};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A runtime plan: every candidate and the selected index.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanFile {
    pub candidates: Vec<Vec<Pose>>,
    pub selected: usize,
}

impl PlanFile {
    /// Parses the JSON text; errors name the field.
    pub fn parse(json: &str) -> anyhow::Result<Self> {
        #[derive(serde::Deserialize)]
        struct PlanJson {
            candidates: Vec<Vec<[f32; 3]>>,
            selected: usize,
        }
        let mut de = serde_json::Deserializer::from_str(json);
        let p: PlanJson = serde_path_to_error::deserialize(&mut de)
            .map_err(|e| anyhow::anyhow!("{}: {}", e.path(), e.inner()))?;
        anyhow::ensure!(
            p.selected < p.candidates.len(),
            "selected {} of {} candidates",
            p.selected,
            p.candidates.len()
        );
        let candidates = p
            .candidates
            .iter()
            .map(|c| {
                c.iter()
                    .map(|&[x, y, heading]| Pose { x, y, heading })
                    .collect()
            })
            .collect();
        Ok(PlanFile {
            candidates,
            selected: p.selected,
        })
    }

    /// Reads and parses a plan file.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("plan {}", path.display()))
    }

    /// The selected candidate as a trajectory (it must have 8 poses).
    pub fn trajectory(&self) -> anyhow::Result<Trajectory> {
        let c = &self.candidates[self.selected];
        let poses: [Pose; TRAJ_POSES] = c.as_slice().try_into().map_err(|_| {
            anyhow::anyhow!(
                "candidates[{}]: {} poses, want {TRAJ_POSES}",
                self.selected,
                c.len()
            )
        })?;
        Ok(Trajectory { poses })
    }
}

/// Plan files by name: the file stem of every `*.json` in `paths` (files
/// as given, directories expanded). A scene named NAME is scored with
/// `NAME.json`, its `next_frame` with `NAME-next.json`.
pub struct PlanSet {
    files: BTreeMap<String, PathBuf>,
}

/// Suffix of the plan (and input) file of a scene's next frame.
pub const NEXT_SUFFIX: &str = "-next";

impl PlanSet {
    pub fn new(paths: &[PathBuf]) -> anyhow::Result<Self> {
        let mut files = BTreeMap::new();
        for f in crate::scene_json::json_files(paths)? {
            let stem = f
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            if let Some(old) = files.insert(stem.clone(), f.clone()) {
                anyhow::bail!(
                    "two plan files for {stem}: {} and {}",
                    old.display(),
                    f.display()
                );
            }
        }
        Ok(PlanSet { files })
    }

    fn get(&self, name: &str) -> anyhow::Result<PlanFile> {
        let path = self
            .files
            .get(name)
            .with_context(|| format!("no plan file {name}.json"))?;
        PlanFile::read(path)
    }

    /// The plan of `scene` and, when it has a `next_frame`, of that frame.
    pub fn plans_of(&self, scene: &Scene) -> anyhow::Result<(PlanFile, Option<PlanFile>)> {
        let cur = self.get(&scene.name)?;
        let next = match scene.next_frame {
            Some(_) => Some(
                self.get(&format!("{}{NEXT_SUFFIX}", scene.name))
                    .with_context(|| format!("scene {} has a next_frame", scene.name))?,
            ),
            None => None,
        };
        Ok((cur, next))
    }

    /// Names of plan files no scene in `scenes` uses.
    pub fn unused(&self, scenes: &[String]) -> Vec<&str> {
        self.files
            .keys()
            .filter(|k| {
                !scenes
                    .iter()
                    .any(|n| *k == n || k.strip_suffix(NEXT_SUFFIX) == Some(n.as_str()))
            })
            .map(String::as_str)
            .collect()
    }
}
