//! `diffrefiner-train gen`: writes generated scenes and sensor samples to disk
//! (layout in `docs/DATASET.md`), and [`Dataset`], the reader training uses.

use super::{generate_counted, scene_seed, splitmix64, Scene, Split};
use crate::labels::{self, AgentBox};
use anyhow::{bail, ensure, Context};
use diffrefiner::config::{
    EGO_STATUS_LEN, NUM_AGENT_QUERIES, RASTER_LEN, SEG_H, SEG_W, TRAJ_POSES,
};
use diffrefiner::{AgentClass, EgoStatus, Pose, Trajectory};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct GenArgs {
    /// Which split to generate.
    #[arg(long, value_enum)]
    pub split: Split,
    /// Number of scenes.
    #[arg(long)]
    pub count: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

/// Version of the on-disk dataset layout (2: the ego status has the four
/// traffic-signal features, `EGO_STATUS_LEN` = 12; 3: agent slots carry the
/// speed).
pub const DATASET_FORMAT_VERSION: u32 = 3;
/// f32 values per agent slot: x, y, heading, length, width, speed, class, valid.
pub const AGENT_FIELDS: usize = 8;
/// Bytes of one sample record in `samples.bin`.
pub const RECORD_BYTES: usize = RASTER_LEN
    + 4 * EGO_STATUS_LEN
    + SEG_H * SEG_W
    + 4 * NUM_AGENT_QUERIES * AGENT_FIELDS
    + 4 * TRAJ_POSES * 3;

const MANIFEST: &str = "manifest.json";
const SAMPLES: &str = "samples.bin";
const SCENES: &str = "scenes.jsonl";
const SCENE_INDEX: &str = "scenes.idx";

/// `manifest.json`: what the directory holds and the shapes it was written with.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub split: Split,
    pub seed: u64,
    pub count: u64,
    pub record_bytes: usize,
    pub raster_len: usize,
    pub raster_channels: usize,
    pub raster_h: usize,
    pub raster_w: usize,
    pub ego_status_len: usize,
    pub seg_h: usize,
    pub seg_w: usize,
    pub num_agent_queries: usize,
    pub agent_fields: usize,
    pub traj_poses: usize,
    pub scene_format_version: u32,
}

impl Manifest {
    pub fn new(split: Split, seed: u64, count: u64) -> Self {
        use diffrefiner::config::{RASTER_CHANNELS, RASTER_H, RASTER_W};
        Manifest {
            format_version: DATASET_FORMAT_VERSION,
            split,
            seed,
            count,
            record_bytes: RECORD_BYTES,
            raster_len: RASTER_LEN,
            raster_channels: RASTER_CHANNELS,
            raster_h: RASTER_H,
            raster_w: RASTER_W,
            ego_status_len: EGO_STATUS_LEN,
            seg_h: SEG_H,
            seg_w: SEG_W,
            num_agent_queries: NUM_AGENT_QUERIES,
            agent_fields: AGENT_FIELDS,
            traj_poses: TRAJ_POSES,
            scene_format_version: super::SCENE_FORMAT_VERSION,
        }
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Sensor raster, `RASTER_LEN` bytes.
    pub raster: Vec<u8>,
    /// `EgoStatus::features()`.
    pub ego: [f32; EGO_STATUS_LEN],
    /// Semantic label map, `SEG_H * SEG_W` class indices.
    pub semantic: Vec<u8>,
    /// Agent boxes, at most `NUM_AGENT_QUERIES` (the valid slots, in order).
    pub agents: Vec<AgentBox>,
    /// Expert trajectory.
    pub expert: Trajectory,
}

/// Seed of the sensor noise of one scene (independent of the world stream).
pub fn sensor_seed(split: Split, seed: u64, index: u64) -> u64 {
    splitmix64(scene_seed(split, seed, index) ^ 0x5E45_0A5E_45E4_5E45)
}

/// Sensor seed of a scene's `next_frame`, from the seed of the scene's own
/// raster (the dataset renders only the current frame).
pub fn next_frame_seed(frame_seed: u64) -> u64 {
    splitmix64(frame_seed ^ 0x4E58_7446_7261_6D65)
}

/// The sensor seed a scene's raster is rendered with unless one is given:
/// for a scene named as the generator names them (`test-s0-000042`) the
/// dataset's [`sensor_seed`], so an exported scene gets the raster the
/// dataset and `eval --split` give it; 0 for any other scene.
pub fn scene_sensor_seed(scene: &Scene) -> u64 {
    super::parse_scene_name(&scene.name)
        .map_or(0, |(split, seed, index)| sensor_seed(split, seed, index))
}

impl Sample {
    /// Renders the sample of a scene.
    pub fn from_scene(scene: &Scene, sensor_seed: u64) -> Sample {
        let status = EgoStatus {
            velocity: scene.ego.velocity,
            acceleration: scene.ego.acceleration,
            command: scene.command,
            signal: scene.ego.signal,
        };
        let mut agents = labels::agent_boxes(scene);
        agents.truncate(NUM_AGENT_QUERIES);
        Sample {
            raster: crate::sensor::render_raster(scene, sensor_seed),
            ego: status.features(),
            semantic: labels::semantic_map(scene),
            agents,
            expert: scene.expert,
        }
    }

    /// The fixed-size little-endian record.
    pub fn encode(&self) -> anyhow::Result<Vec<u8>> {
        ensure!(
            self.raster.len() == RASTER_LEN,
            "raster has {} bytes",
            self.raster.len()
        );
        ensure!(
            self.semantic.len() == SEG_H * SEG_W,
            "semantic map has {} bytes",
            self.semantic.len()
        );
        let mut out = Vec::with_capacity(RECORD_BYTES);
        out.extend_from_slice(&self.raster);
        let f32s = |out: &mut Vec<u8>, v: &[f32]| {
            v.iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes()))
        };
        f32s(&mut out, &self.ego);
        out.extend_from_slice(&self.semantic);
        for k in 0..NUM_AGENT_QUERIES {
            let slot = match self.agents.get(k) {
                Some(b) => [
                    b.x,
                    b.y,
                    b.heading,
                    b.length,
                    b.width,
                    b.speed,
                    b.class as usize as f32,
                    1.0,
                ],
                None => [0.0; AGENT_FIELDS],
            };
            f32s(&mut out, &slot);
        }
        for p in &self.expert.poses {
            f32s(&mut out, &[p.x, p.y, p.heading]);
        }
        debug_assert_eq!(out.len(), RECORD_BYTES);
        Ok(out)
    }

    /// Parses a record written by [`Sample::encode`].
    pub fn decode(rec: &[u8]) -> anyhow::Result<Sample> {
        ensure!(
            rec.len() == RECORD_BYTES,
            "record has {} bytes, expected {RECORD_BYTES}",
            rec.len()
        );
        let mut at = 0;
        let mut take = |n: usize| {
            let s = &rec[at..at + n];
            at += n;
            s
        };
        let f32_at = |b: &[u8], i: usize| {
            f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
        };
        let raster = take(RASTER_LEN).to_vec();
        let eb = take(4 * EGO_STATUS_LEN);
        let mut ego = [0.0; EGO_STATUS_LEN];
        for (i, e) in ego.iter_mut().enumerate() {
            *e = f32_at(eb, i);
        }
        let semantic = take(SEG_H * SEG_W).to_vec();
        let ab = take(4 * NUM_AGENT_QUERIES * AGENT_FIELDS);
        let mut agents = vec![];
        for k in 0..NUM_AGENT_QUERIES {
            let f = |j: usize| f32_at(ab, k * AGENT_FIELDS + j);
            if f(7) == 0.0 {
                continue;
            }
            let class = AgentClass::from_index(f(6) as usize)
                .map_err(|e| anyhow::anyhow!("agent slot {k}: {e:?}"))?;
            agents.push(AgentBox {
                x: f(0),
                y: f(1),
                heading: f(2),
                length: f(3),
                width: f(4),
                speed: f(5),
                class,
            });
        }
        let tb = take(4 * TRAJ_POSES * 3);
        let mut expert = Trajectory::default();
        for (i, p) in expert.poses.iter_mut().enumerate() {
            *p = Pose {
                x: f32_at(tb, 3 * i),
                y: f32_at(tb, 3 * i + 1),
                heading: f32_at(tb, 3 * i + 2),
            };
        }
        Ok(Sample {
            raster,
            ego,
            semantic,
            agents,
            expert,
        })
    }
}

/// Writes `count` scenes of `split` to `dir`; returns the number of rejected drafts.
pub fn write_dataset(
    dir: &Path,
    split: Split,
    seed: u64,
    count: u64,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<u64> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut samples = BufWriter::new(File::create(dir.join(SAMPLES))?);
    let mut scenes = BufWriter::new(File::create(dir.join(SCENES))?);
    let mut index = BufWriter::new(File::create(dir.join(SCENE_INDEX))?);
    let mut offset: u64 = 0;
    let mut rejected = 0u64;
    // Chunks keep memory bounded; within a chunk rayon may run in any order,
    // but results are collected by index, so the files never depend on threads.
    const CHUNK: u64 = 512;
    let mut start = 0;
    while start < count {
        let end = (start + CHUNK).min(count);
        let done: Vec<anyhow::Result<(Vec<u8>, String, u32)>> = (start..end)
            .into_par_iter()
            .map(|i| {
                let (scene, rej) = generate_counted(split, seed, i);
                let rec = Sample::from_scene(&scene, sensor_seed(split, seed, i)).encode()?;
                let json = serde_json::to_string(&scene)?;
                progress.inc(1);
                Ok((rec, json, rej))
            })
            .collect();
        for r in done {
            let (rec, json, rej) = r?;
            samples.write_all(&rec)?;
            index.write_all(&offset.to_le_bytes())?;
            scenes.write_all(json.as_bytes())?;
            scenes.write_all(b"\n")?;
            offset += json.len() as u64 + 1;
            rejected += rej as u64;
        }
        start = end;
    }
    samples.flush()?;
    scenes.flush()?;
    index.flush()?;
    // The manifest goes last: its presence marks a complete directory.
    let manifest = Manifest::new(split, seed, count);
    std::fs::write(
        dir.join(MANIFEST),
        serde_json::to_string_pretty(&manifest)? + "\n",
    )?;
    Ok(rejected)
}

pub fn run(args: &GenArgs) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new(args.count);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} scenes ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let rejected = write_dataset(&args.out, args.split, args.seed, args.count, &bar)?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "wrote {} {} scenes (seed {}) to {} in {:.1} s: {:.0} scenes/s on {} threads; {} drafts rejected",
        args.count,
        args.split.as_str(),
        args.seed,
        args.out.display(),
        secs,
        args.count as f64 / secs.max(1e-9),
        rayon::current_num_threads(),
        rejected
    );
    Ok(())
}

/// A dataset directory written by `gen`.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    samples: File,
    offsets: Vec<u64>,
}

impl Dataset {
    /// Opens `dir`, checking the manifest against this build's shapes.
    pub fn open(dir: impl AsRef<Path>) -> anyhow::Result<Dataset> {
        let dir = dir.as_ref().to_path_buf();
        let text = std::fs::read_to_string(dir.join(MANIFEST))
            .with_context(|| format!("reading {}/{MANIFEST}", dir.display()))?;
        let manifest: Manifest =
            serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(&text))
                .with_context(|| format!("parsing {}/{MANIFEST}", dir.display()))?;
        let expect = Manifest::new(manifest.split, manifest.seed, manifest.count);
        if manifest != expect {
            bail!("{}: written with other shapes or format ({manifest:?}), this build expects {expect:?}", dir.display());
        }
        let samples = File::open(dir.join(SAMPLES))?;
        let len = samples.metadata()?.len();
        ensure!(
            len == manifest.count * RECORD_BYTES as u64,
            "{SAMPLES} has {len} bytes, expected {} records",
            manifest.count
        );
        let mut raw = vec![];
        File::open(dir.join(SCENE_INDEX))?.read_to_end(&mut raw)?;
        ensure!(
            raw.len() as u64 == 8 * manifest.count,
            "{SCENE_INDEX} has {} bytes",
            raw.len()
        );
        let offsets = raw
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        Ok(Dataset {
            dir,
            manifest,
            samples,
            offsets,
        })
    }

    pub fn len(&self) -> usize {
        self.manifest.count as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sample `i`.
    pub fn get(&mut self, i: usize) -> anyhow::Result<Sample> {
        ensure!(
            i < self.len(),
            "sample {i} out of range (dataset has {})",
            self.len()
        );
        let mut rec = vec![0u8; RECORD_BYTES];
        self.samples
            .seek(SeekFrom::Start(i as u64 * RECORD_BYTES as u64))?;
        self.samples.read_exact(&mut rec)?;
        Sample::decode(&rec)
    }

    /// Scene `i` (with its next frame), for scoring.
    pub fn scene(&self, i: usize) -> anyhow::Result<Scene> {
        ensure!(
            i < self.len(),
            "scene {i} out of range (dataset has {})",
            self.len()
        );
        let mut f = BufReader::new(File::open(self.dir.join(SCENES))?);
        f.seek(SeekFrom::Start(self.offsets[i]))?;
        let mut line = String::new();
        f.read_line(&mut line)?;
        serde_json::from_str(line.trim_end())
            .with_context(|| format!("scene {i} of {}", self.dir.display()))
    }

    /// Every sample in order.
    pub fn iter(&mut self) -> impl Iterator<Item = anyhow::Result<Sample>> + '_ {
        (0..self.len()).map(move |i| self.get(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_round_trip_with_agents() {
        let scene = super::super::generate(Split::Val, 3, 1);
        let mut s = Sample::from_scene(&scene, 9);
        s.raster[5] = 200;
        s.semantic[17] = 4;
        s.agents = vec![
            AgentBox {
                x: 1.5,
                y: -2.0,
                heading: 0.3,
                length: 4.5,
                width: 1.9,
                speed: 7.5,
                class: AgentClass::Vehicle,
            },
            AgentBox {
                x: 10.0,
                y: 3.0,
                heading: -1.0,
                length: 0.6,
                width: 0.6,
                speed: -0.25,
                class: AgentClass::Pedestrian,
            },
        ];
        let rec = s.encode().unwrap();
        assert_eq!(rec.len(), RECORD_BYTES);
        assert_eq!(Sample::decode(&rec).unwrap(), s);
        assert!(Sample::decode(&rec[1..]).is_err());
    }

    #[test]
    fn dataset_round_trip_and_thread_independence() {
        let dir = std::env::temp_dir().join(format!("diffrefiner-gen-test-{}", std::process::id()));
        let bar = indicatif::ProgressBar::hidden();
        write_dataset(&dir, Split::Test, 5, 6, &bar).unwrap();
        let mut ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.len(), 6);
        assert_eq!(ds.manifest.split, Split::Test);
        for i in 0..6 {
            let scene = super::super::generate(Split::Test, 5, i as u64);
            let expect = Sample::from_scene(&scene, sensor_seed(Split::Test, 5, i as u64));
            assert_eq!(ds.get(i).unwrap(), expect);
            assert_eq!(ds.scene(i).unwrap(), scene);
        }
        assert_eq!(ds.iter().count(), 6);
        assert!(ds.get(6).is_err());
        // Same bytes with a single thread.
        let single = dir.join("single");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        pool.install(|| write_dataset(&single, Split::Test, 5, 6, &bar))
            .unwrap();
        for f in [SAMPLES, SCENES, SCENE_INDEX, MANIFEST] {
            assert_eq!(
                std::fs::read(dir.join(f)).unwrap(),
                std::fs::read(single.join(f)).unwrap(),
                "{f}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn open_rejects_mismatched_manifest() {
        let dir = std::env::temp_dir().join(format!("diffrefiner-gen-bad-{}", std::process::id()));
        write_dataset(&dir, Split::Train, 0, 1, &indicatif::ProgressBar::hidden()).unwrap();
        let text = std::fs::read_to_string(dir.join(MANIFEST))
            .unwrap()
            .replace(
                &format!("\"record_bytes\": {RECORD_BYTES}"),
                "\"record_bytes\": 7",
            );
        std::fs::write(dir.join(MANIFEST), text).unwrap();
        assert!(Dataset::open(&dir).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
