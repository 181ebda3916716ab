//! Reference outputs of the float model (`weights/reference.bin`): model
//! inputs and candle outputs for a fixed set of test scenes, so the runtime
//! can check its forward pass against the trainer's. The file is a weight
//! blob (`docs/WEIGHT_FORMAT.md`, "Reference file"): the core reads it
//! zero-copy with `format::Blob::parse` in no_std tests.
//!
//! Tensor names (`NNN` = position in the file, zero-padded to 3 digits):
//!
//! | name | dtype | shape |
//! |------|-------|-------|
//! | `meta.version` | I32 | scalar ([`REFERENCE_VERSION`]) |
//! | `meta.scenes` | I32 | scalar, number of scenes |
//! | `meta.split` | I32 | scalar, 0 train / 1 val / 2 test |
//! | `meta.seed_lo`, `meta.seed_hi` | I32 | scalars, dataset seed (u64 halves, bit patterns) |
//! | `meta.weights_crc` | I32 | scalar, payload CRC of the weight blob (u32 bit pattern) |
//! | `meta.steps` | I32 | `[3]` = [`REFERENCE_STEPS`] |
//! | `anchors` | F32 | [20, 8, 2] |
//! | `sceneNNN.index` | I32 | scalar, scene index in the split |
//! | `sceneNNN.raster` | I8 | [2, 128, 128], the raster's u8 bytes (read `bytes()`) |
//! | `sceneNNN.ego` | F32 | `[8]` |
//! | `sceneNNN.proposals` | F32 | [20, 8, 3] |
//! | `sceneNNN.proposal_scores` | F32 | `[20]` |
//! | `sceneNNN.refined_S` | F32 | [20, 8, 3], S in 1, 2, 5 DDIM steps |
//! | `sceneNNN.refined_scores_S` | F32 | `[20]` |
//! | `sceneNNN.selected_S` | I32 | scalar, argmax of refined_scores_S (first on ties) |
//! | `sceneNNN.f_bev` | F32 | [64, 16, 16] |
//! | `sceneNNN.planning_token` | F32 | `[64]` |
//! | `sceneNNN.seg_argmax` | I8 | [64, 64], class index (first on ties) |
//! | `sceneNNN.agent_boxes` | F32 | [16, 5] |
//! | `sceneNNN.agent_logits` | F32 | [16, 2] |

use crate::blob::BlobWriter;
use crate::world::Split;
use anyhow::{bail, ensure, Context};
use diffrefiner::config::EGO_STATUS_LEN;
use diffrefiner::config::{
    AGENT_BOX_LEN, D_MODEL, FBEV_H, FBEV_W, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES, NUM_ANCHORS,
    RASTER_CHANNELS, RASTER_H, RASTER_LEN, RASTER_W, SEG_H, SEG_W, TRAJ_POSES,
};
use diffrefiner::format::{Blob, DType};

/// Version of the reference tensor set (bump when names or meanings change).
pub const REFERENCE_VERSION: i32 = 1;

/// DDIM step counts recorded per scene.
pub const REFERENCE_STEPS: [usize; 3] = [1, 2, 5];

/// Trajectory candidates of one stage: [20, 8, 3] values.
pub const CANDIDATES_LEN: usize = NUM_ANCHORS * TRAJ_POSES * 3;

/// Refiner outputs for one DDIM step count.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutputs {
    pub steps: usize,
    /// [20, 8, 3].
    pub refined: Vec<f32>,
    /// `[20]`.
    pub refined_scores: Vec<f32>,
    /// Argmax of `refined_scores`.
    pub selected: usize,
}

/// The float outputs of the network for one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneOutputs {
    /// [20, 8, 3].
    pub proposals: Vec<f32>,
    /// `[20]`.
    pub proposal_scores: Vec<f32>,
    /// One entry per step count, in the order run.
    pub steps: Vec<StepOutputs>,
    /// [64, 16, 16].
    pub f_bev: Vec<f32>,
    /// `[64]`.
    pub planning_token: Vec<f32>,
    /// [64, 64] class indices.
    pub seg_argmax: Vec<u8>,
    /// [16, 5].
    pub agent_boxes: Vec<f32>,
    /// [16, 2].
    pub agent_logits: Vec<f32>,
}

impl SceneOutputs {
    /// The outputs for `steps` DDIM steps, if recorded.
    pub fn step(&self, steps: usize) -> Option<&StepOutputs> {
        self.steps.iter().find(|s| s.steps == steps)
    }
}

/// One reference scene: inputs and outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneRecord {
    /// Index of the scene in its split.
    pub index: u64,
    /// `RASTER_LEN` bytes.
    pub raster: Vec<u8>,
    pub ego: [f32; EGO_STATUS_LEN],
    pub out: SceneOutputs,
}

/// The whole reference file.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    pub split: Split,
    pub seed: u64,
    /// `payload_crc` of the weight blob the outputs come from.
    pub weights_crc: u32,
    /// [20, 8, 2].
    pub anchors: Vec<f32>,
    pub scenes: Vec<SceneRecord>,
}

fn split_code(s: Split) -> i32 {
    match s {
        Split::Train => 0,
        Split::Val => 1,
        Split::Test => 2,
    }
}

fn scene_name(i: usize, field: &str) -> String {
    format!("scene{i:03}.{field}")
}

const CAND_SHAPE: [usize; 3] = [NUM_ANCHORS, TRAJ_POSES, 3];

impl Reference {
    /// Encodes the reference as a blob (canonical bytes).
    pub fn to_blob(&self) -> anyhow::Result<Vec<u8>> {
        let mut w = BlobWriter::new();
        let steps: Vec<i32> = REFERENCE_STEPS.iter().map(|&s| s as i32).collect();
        w.add_i32("meta.version", &[], &[REFERENCE_VERSION])?
            .add_i32("meta.scenes", &[], &[self.scenes.len() as i32])?
            .add_i32("meta.split", &[], &[split_code(self.split)])?
            .add_i32("meta.seed_lo", &[], &[self.seed as u32 as i32])?
            .add_i32("meta.seed_hi", &[], &[(self.seed >> 32) as u32 as i32])?
            .add_i32("meta.weights_crc", &[], &[self.weights_crc as i32])?
            .add_i32("meta.steps", &[steps.len()], &steps)?
            .add_f32("anchors", &[NUM_ANCHORS, TRAJ_POSES, 2], &self.anchors)?;
        for (i, s) in self.scenes.iter().enumerate() {
            let n = |f: &str| scene_name(i, f);
            let o = &s.out;
            let raster: Vec<i8> = s.raster.iter().map(|&b| b as i8).collect();
            let seg: Vec<i8> = o.seg_argmax.iter().map(|&b| b as i8).collect();
            w.add_i32(&n("index"), &[], &[s.index as i32])?
                .add_i8(
                    &n("raster"),
                    &[RASTER_CHANNELS, RASTER_H, RASTER_W],
                    &raster,
                )?
                .add_f32(&n("ego"), &[EGO_STATUS_LEN], &s.ego)?
                .add_f32(&n("proposals"), &CAND_SHAPE, &o.proposals)?
                .add_f32(&n("proposal_scores"), &[NUM_ANCHORS], &o.proposal_scores)?
                .add_f32(&n("f_bev"), &[D_MODEL, FBEV_H, FBEV_W], &o.f_bev)?
                .add_f32(&n("planning_token"), &[D_MODEL], &o.planning_token)?
                .add_i8(&n("seg_argmax"), &[SEG_H, SEG_W], &seg)?
                .add_f32(
                    &n("agent_boxes"),
                    &[NUM_AGENT_QUERIES, AGENT_BOX_LEN],
                    &o.agent_boxes,
                )?
                .add_f32(
                    &n("agent_logits"),
                    &[NUM_AGENT_QUERIES, NUM_AGENT_CLASSES],
                    &o.agent_logits,
                )?;
            ensure!(
                o.steps.len() == REFERENCE_STEPS.len()
                    && o.steps
                        .iter()
                        .zip(REFERENCE_STEPS)
                        .all(|(a, b)| a.steps == b),
                "scene {i}: step outputs must be for {REFERENCE_STEPS:?}"
            );
            for st in &o.steps {
                let k = st.steps;
                w.add_f32(&n(&format!("refined_{k}")), &CAND_SHAPE, &st.refined)?
                    .add_f32(
                        &n(&format!("refined_scores_{k}")),
                        &[NUM_ANCHORS],
                        &st.refined_scores,
                    )?
                    .add_i32(&n(&format!("selected_{k}")), &[], &[st.selected as i32])?;
            }
        }
        Ok(w.finish())
    }

    /// Decodes a reference blob written by [`Reference::to_blob`].
    pub fn from_blob(bytes: &[u8]) -> anyhow::Result<Reference> {
        let blob = Blob::parse(bytes).map_err(|e| anyhow::anyhow!("reference blob: {e}"))?;
        let version = scalar_i32(&blob, "meta.version")?;
        ensure!(
            version == REFERENCE_VERSION,
            "reference version {version}, expected {REFERENCE_VERSION}"
        );
        let steps = i32s(&blob, "meta.steps", &[REFERENCE_STEPS.len()])?;
        ensure!(
            steps
                .iter()
                .zip(REFERENCE_STEPS)
                .all(|(&a, b)| a as usize == b),
            "reference step counts {steps:?}, expected {REFERENCE_STEPS:?}"
        );
        let split = match scalar_i32(&blob, "meta.split")? {
            0 => Split::Train,
            1 => Split::Val,
            2 => Split::Test,
            c => bail!("unknown split code {c}"),
        };
        let seed = scalar_i32(&blob, "meta.seed_lo")? as u32 as u64
            | (scalar_i32(&blob, "meta.seed_hi")? as u32 as u64) << 32;
        let count = scalar_i32(&blob, "meta.scenes")?;
        ensure!(count >= 0, "negative scene count");
        let mut scenes = Vec::with_capacity(count as usize);
        for i in 0..count as usize {
            let n = |f: &str| scene_name(i, f);
            let mut st = Vec::new();
            for k in REFERENCE_STEPS {
                let sel = scalar_i32(&blob, &n(&format!("selected_{k}")))?;
                ensure!((0..NUM_ANCHORS as i32).contains(&sel), "selected {sel}");
                st.push(StepOutputs {
                    steps: k,
                    refined: f32s(&blob, &n(&format!("refined_{k}")), &CAND_SHAPE)?,
                    refined_scores: f32s(
                        &blob,
                        &n(&format!("refined_scores_{k}")),
                        &[NUM_ANCHORS],
                    )?,
                    selected: sel as usize,
                });
            }
            let ego = f32s(&blob, &n("ego"), &[EGO_STATUS_LEN])?;
            scenes.push(SceneRecord {
                index: scalar_i32(&blob, &n("index"))? as u32 as u64,
                raster: bytes_of(&blob, &n("raster"), &[RASTER_CHANNELS, RASTER_H, RASTER_W])?,
                ego: ego.try_into().map_err(|_| anyhow::anyhow!("ego length"))?,
                out: SceneOutputs {
                    proposals: f32s(&blob, &n("proposals"), &CAND_SHAPE)?,
                    proposal_scores: f32s(&blob, &n("proposal_scores"), &[NUM_ANCHORS])?,
                    steps: st,
                    f_bev: f32s(&blob, &n("f_bev"), &[D_MODEL, FBEV_H, FBEV_W])?,
                    planning_token: f32s(&blob, &n("planning_token"), &[D_MODEL])?,
                    seg_argmax: bytes_of(&blob, &n("seg_argmax"), &[SEG_H, SEG_W])?,
                    agent_boxes: f32s(
                        &blob,
                        &n("agent_boxes"),
                        &[NUM_AGENT_QUERIES, AGENT_BOX_LEN],
                    )?,
                    agent_logits: f32s(
                        &blob,
                        &n("agent_logits"),
                        &[NUM_AGENT_QUERIES, NUM_AGENT_CLASSES],
                    )?,
                },
            });
        }
        debug_assert_eq!(RASTER_LEN, RASTER_CHANNELS * RASTER_H * RASTER_W);
        Ok(Reference {
            split,
            seed,
            weights_crc: scalar_i32(&blob, "meta.weights_crc")? as u32,
            anchors: f32s(&blob, "anchors", &[NUM_ANCHORS, TRAJ_POSES, 2])?,
            scenes,
        })
    }
}

fn fmt_err(name: &str, e: diffrefiner::format::FormatError) -> anyhow::Error {
    anyhow::anyhow!("tensor {name}: {e}")
}

/// F32 tensor `name` of shape `shape`, copied out.
pub fn f32s(blob: &Blob, name: &str, shape: &[usize]) -> anyhow::Result<Vec<f32>> {
    let t = blob.tensor(name).map_err(|e| fmt_err(name, e))?;
    t.shape_check(shape).map_err(|e| fmt_err(name, e))?;
    Ok(t.f32().map_err(|e| fmt_err(name, e))?.iter().collect())
}

fn i32s(blob: &Blob, name: &str, shape: &[usize]) -> anyhow::Result<Vec<i32>> {
    let t = blob.tensor(name).map_err(|e| fmt_err(name, e))?;
    t.shape_check(shape).map_err(|e| fmt_err(name, e))?;
    Ok(t.i32().map_err(|e| fmt_err(name, e))?.iter().collect())
}

fn scalar_i32(blob: &Blob, name: &str) -> anyhow::Result<i32> {
    i32s(blob, name, &[])?
        .first()
        .copied()
        .with_context(|| format!("tensor {name}: empty"))
}

/// Raw bytes of the I8 tensor `name` (u8 data stored as I8).
fn bytes_of(blob: &Blob, name: &str, shape: &[usize]) -> anyhow::Result<Vec<u8>> {
    let t = blob.tensor(name).map_err(|e| fmt_err(name, e))?;
    t.shape_check(shape).map_err(|e| fmt_err(name, e))?;
    t.expect_dtype(DType::I8).map_err(|e| fmt_err(name, e))?;
    Ok(t.bytes().to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(n: usize, k: f32) -> Vec<f32> {
        (0..n).map(|i| i as f32 * k - 3.0).collect()
    }

    #[test]
    fn round_trips_through_the_core_reader() {
        let rec = |i: u64| SceneRecord {
            index: 10 + i,
            raster: (0..RASTER_LEN)
                .map(|j| (j * 7 + i as usize) as u8)
                .collect(),
            ego: [
                1.0, -2.0, 0.5, 0.0, 0.0, 1.0, 0.0, i as f32, 1.0, 0.0, 0.0, 12.5,
            ],
            out: SceneOutputs {
                proposals: filled(CANDIDATES_LEN, 0.1),
                proposal_scores: filled(NUM_ANCHORS, 0.5),
                steps: REFERENCE_STEPS
                    .iter()
                    .map(|&k| StepOutputs {
                        steps: k,
                        refined: filled(CANDIDATES_LEN, k as f32),
                        refined_scores: filled(NUM_ANCHORS, -(k as f32)),
                        selected: k + i as usize,
                    })
                    .collect(),
                f_bev: filled(D_MODEL * FBEV_H * FBEV_W, 0.01),
                planning_token: filled(D_MODEL, 0.2),
                seg_argmax: (0..SEG_H * SEG_W).map(|j| (j % 7) as u8).collect(),
                agent_boxes: filled(NUM_AGENT_QUERIES * AGENT_BOX_LEN, 0.3),
                agent_logits: filled(NUM_AGENT_QUERIES * NUM_AGENT_CLASSES, 0.4),
            },
        };
        let r = Reference {
            split: Split::Test,
            seed: 0x1234_5678_9abc_def0,
            weights_crc: 0xdead_beef,
            anchors: filled(NUM_ANCHORS * TRAJ_POSES * 2, 0.25),
            scenes: vec![rec(0), rec(1)],
        };
        let bytes = r.to_blob().unwrap();
        let back = Reference::from_blob(&bytes).unwrap();
        assert_eq!(back, r);
        // The core sees the documented names, dtypes and byte values.
        let blob = Blob::parse(&bytes).unwrap();
        let raster = blob.tensor("scene001.raster").unwrap();
        assert_eq!(raster.dtype(), DType::I8);
        assert_eq!(raster.bytes()[3], 22);
        assert_eq!(
            blob.tensor("scene001.selected_5")
                .unwrap()
                .i32()
                .unwrap()
                .get(0),
            Some(6)
        );
        assert_eq!(
            blob.tensor("meta.weights_crc")
                .unwrap()
                .i32()
                .unwrap()
                .get(0),
            Some(0xdead_beefu32 as i32)
        );
        // Unexpected step outputs are refused rather than written half-named.
        let mut bad = r.clone();
        bad.scenes[0].out.steps.pop();
        assert!(bad.to_blob().is_err());
    }
}
