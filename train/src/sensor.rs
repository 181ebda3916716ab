//! The LiDAR-like BEV sensor raster rendered from a scene.
//!
//! A spinning LiDAR sits `SENSOR_HEIGHT_M` above the ego origin with
//! `N_BEAMS` elevation channels; its horizontal resolution is `N_AZIMUTH`
//! bins. Per scene:
//!
//! 1. The map is rasterised once (shared [`Grid`] scanline fill) into a
//!    ground-reflectance buffer: off-road, asphalt, walkway, paint.
//! 2. Every agent box at t = 0 (and roadside clutter) is ray cast per azimuth
//!    bin (edges via `geom::ray_segment`), keeping the two nearest faces: the
//!    first visible surface, and what shows above it when it is lower than the
//!    line of sight (a car behind a cone); anything else behind is occluded.
//! 3. Channel 0 (above-ground returns): each bin's hit cell gets one count per
//!    elevation beam that meets the object's face (fewer with range), minus
//!    dropped returns, plus spurious returns; counts are clipped at 5 and
//!    scaled to 0..255 (DiffusionDrive's histogram).
//! 4. Channel 1 (ground intensity): a cell returns iff it is beyond the
//!    LiDAR's near blind ring, not shadowed by the bin's occluders and its
//!    bin is not dropped, with a return probability falling with range; the
//!    value is the noisy reflectance (0 = no return).

use crate::fmath::DetMath;
use crate::geom::{self, Obb, P2};
use crate::labels::{agent_obb_t0, Grid};
use crate::world::{AgentKind, AreaClass, Scene};
use diffrefiner::config::{
    bev_cell_center, BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, BEV_Y_MIN, RASTER_H, RASTER_LEN, RASTER_W,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::OnceLock;

/// LiDAR mounting height above the ground, metres.
pub const SENSOR_HEIGHT_M: f32 = 1.8;
/// Azimuth bins per revolution.
pub const N_AZIMUTH: usize = 1024;
/// Elevation channels, evenly spaced from `ELEV_MIN` to `ELEV_MAX`.
pub const N_BEAMS: usize = 32;
const ELEV_MIN: f32 = -24.8 * std::f32::consts::PI / 180.0;
const ELEV_MAX: f32 = 2.0 * std::f32::consts::PI / 180.0;
/// Histogram clip of channel 0 (DiffusionDrive / Transfuser: 5 points per pixel).
pub const HIST_MAX: u8 = 5;

/// Ground reflectances (0..1) the intensity channel shows before noise.
pub const REFL_OFF_ROAD: f32 = 0.12;
/// Asphalt of drivable areas.
pub const REFL_ASPHALT: f32 = 0.30;
/// Restricted strips (bus / bike lanes, tram beds): coloured surfacing.
pub const REFL_RESTRICTED: f32 = 0.40;
/// Walkways (concrete / paving).
pub const REFL_WALKWAY: f32 = 0.48;
/// Road paint.
pub const REFL_PAINT: f32 = 0.90;
/// Dash pattern (painted, gap) of dashed markings, metres.
pub const DASH_M: (f32, f32) = (3.0, 6.0);

/// Object heights (the scene model has none): cars 1.5 m, longer vehicles
/// taller (vans ≈ 2 m, buses and trucks up to 3.5 m).
fn object_height(kind: AgentKind, length: f32) -> f32 {
    match kind {
        AgentKind::Vehicle => (1.5 + 0.25 * (length - 4.5).max(0.0)).min(3.5),
        AgentKind::Pedestrian => 1.7,
        // Rider's head; the frame below returns little, like a pedestrian.
        AgentKind::Bicycle => 1.7,
        AgentKind::StaticObject => 0.9,
    }
}

/// Noise, dropout and clutter settings (the defaults are what `render_raster` uses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorParams {
    /// Probability a whole azimuth bin returns nothing (both channels).
    pub ray_dropout: f32,
    /// Probability a single object return (one beam) is lost.
    pub return_dropout: f32,
    /// Spurious above-ground returns per scene: uniform in [min, max).
    pub spurious: (u32, u32),
    /// Ground return probability at range r: min(1, ground_r0 / r) · (1 − ray loss).
    pub ground_r0: f32,
    /// Relative (multiplicative) intensity noise, σ.
    pub intensity_rel: f32,
    /// Additive intensity noise, σ.
    pub intensity_abs: f32,
    /// Candidate positions for roadside clutter (poles, bushes); those on
    /// open ground away from roads and walkways are kept.
    pub clutter_candidates: u32,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            ray_dropout: 0.02,
            return_dropout: 0.1,
            spurious: (20, 60),
            ground_r0: 22.0,
            intensity_rel: 0.12,
            intensity_abs: 0.02,
            clutter_candidates: 40,
        }
    }
}

impl SensorParams {
    /// No noise and no clutter: the ideal sensor seeing only the scene's agents.
    pub fn none() -> Self {
        SensorParams {
            ray_dropout: 0.0,
            return_dropout: 0.0,
            spurious: (0, 0),
            ground_r0: 1e9,
            intensity_rel: 0.0,
            intensity_abs: 0.0,
            clutter_candidates: 0,
        }
    }
}

/// Per-cell and per-bin geometry that never changes (the sensor is always at
/// the origin): computed once per process.
struct Tables {
    /// Horizontal range of each raster cell centre.
    cell_range: Vec<f32>,
    /// Azimuth bin of each raster cell centre.
    cell_bin: Vec<u16>,
    /// Unit direction of each bin centre.
    bin_dir: Vec<P2>,
}

fn bin_width() -> f32 {
    std::f32::consts::TAU / N_AZIMUTH as f32
}

/// Azimuth bin containing angle `a` (radians, any range).
fn bin_of(a: f32) -> usize {
    let k = ((a + std::f32::consts::PI) / bin_width()).floor() as i64;
    k.rem_euclid(N_AZIMUTH as i64) as usize
}

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| {
        let n = RASTER_H * RASTER_W;
        let mut cell_range = Vec::with_capacity(n);
        let mut cell_bin = Vec::with_capacity(n);
        for i in 0..n {
            let (x, y) = bev_cell_center(i / RASTER_W, i % RASTER_W, RASTER_H, RASTER_W);
            cell_range.push(geom::norm([x, y]));
            cell_bin.push(bin_of(y.datan2(x)) as u16);
        }
        let bin_dir = (0..N_AZIMUTH)
            .map(|k| {
                let a = -std::f32::consts::PI + (k as f32 + 0.5) * bin_width();
                [a.dcos(), a.dsin()]
            })
            .collect();
        Tables {
            cell_range,
            cell_bin,
            bin_dir,
        }
    })
}

/// Ground reflectance of every raster cell (before noise and visibility).
pub fn ground_reflectance(scene: &Scene) -> Vec<f32> {
    let grid = Grid {
        h: RASTER_H,
        w: RASTER_W,
    };
    let mut g = vec![REFL_OFF_ROAD; RASTER_H * RASTER_W];
    // Asphalt first (crosswalks are asphalt under their stripes), walkways over it.
    for area in scene
        .map
        .areas
        .iter()
        .filter(|a| a.class != AreaClass::Walkway)
    {
        let r = if area.class == AreaClass::Restricted {
            REFL_RESTRICTED
        } else {
            REFL_ASPHALT
        };
        grid.fill_polygon(&area.polygon, |i| g[i] = r);
    }
    for area in scene
        .map
        .areas
        .iter()
        .filter(|a| a.class == AreaClass::Walkway)
    {
        grid.fill_polygon(&area.polygon, |i| g[i] = REFL_WALKWAY);
    }
    for m in &scene.map.markings {
        // Every class is the same white/yellow paint to a LiDAR (rails: bright
        // steel alike); lines are one pixel (0.5 m) wide, about a stripe's or
        // stop line's real width.
        let dash = m.dashed.then_some(DASH_M);
        grid.draw_polyline(&m.points, dash, |i| g[i] = REFL_PAINT);
    }
    g
}

/// Nearest object surface per azimuth bin: (distance, occluder height, kind).
/// The two nearest object surfaces per azimuth bin (distance, height): the
/// second one shows above a first one that is lower than the line of sight
/// (a car behind a cone). Anything further is treated as hidden.
struct Hits {
    dist: Vec<f32>,
    height: Vec<f32>,
    dist2: Vec<f32>,
    height2: Vec<f32>,
}

/// Whether the ground point at range `r` is seen past an object face at
/// range `d` of height `h`: the ray to it passes over the object iff
/// H (1 − d / r) > h.
fn ground_clear(r: f32, d: f32, h: f32) -> bool {
    r < d || (h < SENSOR_HEIGHT_M && r > d * SENSOR_HEIGHT_M / (SENSOR_HEIGHT_M - h))
}

/// Things the LiDAR sees above ground: agent boxes at t = 0 and clutter,
/// each with its height.
fn occluders(scene: &Scene, clutter: &[(Obb, f32)]) -> Vec<(Obb, f32)> {
    let agents = scene
        .agents
        .iter()
        .filter_map(|a| agent_obb_t0(a).map(|o| (o, object_height(a.kind, a.length))));
    agents.chain(clutter.iter().copied()).collect()
}

/// Roadside clutter of a scene: poles and bushes on open ground (no road or
/// walkway within a cell of their corners). Derived from the scene name and map only,
/// never from the noise seed: it is part of the world, the same under any
/// sensor noise. Not labelled (semantic class background).
pub fn roadside_clutter(scene: &Scene, refl: &[f32], candidates: u32) -> Vec<(Obb, f32)> {
    // FNV-1a of the name: a stable per-scene seed.
    let h = scene.name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let mut rng = ChaCha8Rng::seed_from_u64(h);
    let grid = Grid {
        h: RASTER_H,
        w: RASTER_W,
    };
    let open = |p: P2| {
        (-1..=1).all(|dr| {
            (-1..=1).all(|dc| {
                let q = [p[0] + dr as f32 * grid.dx(), p[1] + dc as f32 * grid.dy()];
                grid.cell_of(q).is_none_or(|i| refl[i] == REFL_OFF_ROAD)
            })
        })
    };
    let mut out = Vec::new();
    for _ in 0..candidates {
        let p = [
            rng.gen_range(BEV_X_MIN..BEV_X_MAX),
            rng.gen_range(BEV_Y_MIN..BEV_Y_MAX),
        ];
        let (pole, size, heading) = (
            rng.gen::<f32>() < 0.3,
            rng.gen_range(0.8..2.2),
            rng.gen_range(0.0..std::f32::consts::PI),
        );
        let (len, wid, height) = if pole {
            (0.3, 0.3, 5.0)
        } else {
            (size, size * 0.7, 1.2)
        };
        let obb = Obb {
            center: p,
            heading,
            length: len,
            width: wid,
        };
        if geom::norm(p) < 3.0 || !open(p) || !obb.corners().iter().all(|&c| open(c)) {
            continue;
        }
        out.push((obb, height));
    }
    out
}

fn cast_objects(objects: &[(Obb, f32)], t: &Tables) -> Hits {
    let inf = vec![f32::INFINITY; N_AZIMUTH];
    let mut hits = Hits {
        dist: inf.clone(),
        height: vec![0.0; N_AZIMUTH],
        dist2: inf,
        height2: vec![0.0; N_AZIMUTH],
    };
    let bw = bin_width();
    let mut own: Vec<(usize, f32)> = Vec::new();
    for &(obb, h) in objects {
        if obb.contains([0.0, 0.0]) {
            // Overlapping the sensor: no meaningful surface to see.
            continue;
        }
        own.clear();
        let c = obb.corners();
        for e in 0..4 {
            let (a, b) = (c[e], c[(e + 1) % 4]);
            let (ta, tb) = (a[1].datan2(a[0]), b[1].datan2(b[0]));
            let diff = geom::wrap_angle(tb - ta);
            let start = if diff >= 0.0 { ta } else { tb };
            // Bins whose centre angle lies within [start, start + |diff|].
            let k0 = ((start + std::f32::consts::PI) / bw - 0.5).ceil() as i64;
            let k1 = ((start + diff.abs() + std::f32::consts::PI) / bw - 0.5).floor() as i64;
            for k in k0..=k1 {
                let bin = k.rem_euclid(N_AZIMUTH as i64) as usize;
                if let Some(d) = geom::ray_segment([0.0, 0.0], t.bin_dir[bin], a, b) {
                    own.push((bin, d));
                }
            }
        }
        // This object's visible face per bin is its nearest edge hit.
        own.sort_by(|x, y| x.0.cmp(&y.0).then(x.1.total_cmp(&y.1)));
        own.dedup_by_key(|x| x.0);
        for &(bin, d) in &own {
            if d < hits.dist[bin] {
                hits.dist2[bin] = hits.dist[bin];
                hits.height2[bin] = hits.height[bin];
                hits.dist[bin] = d;
                hits.height[bin] = h;
            } else if d < hits.dist2[bin] {
                hits.dist2[bin] = d;
                hits.height2[bin] = h;
            }
        }
    }
    hits
}

/// Number of elevation beams meeting a vertical face of height `h` at
/// horizontal range `d`, counting only beams above elevation `above` (the top
/// of a nearer, lower object; −∞ for none).
fn beams_on_face(d: f32, h: f32, above: f32) -> usize {
    let step = (ELEV_MAX - ELEV_MIN) / (N_BEAMS - 1) as f32;
    let lo = (-SENSOR_HEIGHT_M).datan2(d).max(above);
    let hi = (h - SENSOR_HEIGHT_M).datan2(d);
    let k0 = ((lo - ELEV_MIN) / step).ceil().max(0.0) as usize;
    let k1 = ((hi - ELEV_MIN) / step).floor();
    if k1 < 0.0 {
        return 0;
    }
    ((k1 as usize).min(N_BEAMS - 1) + 1).saturating_sub(k0)
}

/// Approximately standard normal (Irwin–Hall of 4 uniforms): cheap, deterministic.
fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    let s: f32 = (0..4).map(|_| rng.gen::<f32>()).sum();
    (s - 2.0) * 3.0f32.sqrt()
}

fn quantise(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Renders the 2-channel u8 raster (`config::RASTER_LEN` values, channel-major,
/// grid convention of `config::bev_cell_center`) of `scene`; `seed` drives the
/// sensor noise and dropout.
pub fn render_raster(scene: &Scene, seed: u64) -> Vec<u8> {
    render_raster_with(scene, seed, &SensorParams::default())
}

/// [`render_raster`] with explicit noise settings.
pub fn render_raster_with(scene: &Scene, seed: u64, noise: &SensorParams) -> Vec<u8> {
    let t = tables();
    let grid = Grid {
        h: RASTER_H,
        w: RASTER_W,
    };
    let n = RASTER_H * RASTER_W;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let refl = ground_reflectance(scene);
    let clutter = roadside_clutter(scene, &refl, noise.clutter_candidates);
    let hits = cast_objects(&occluders(scene, &clutter), t);
    let dropped: Vec<bool> = (0..N_AZIMUTH)
        .map(|_| rng.gen::<f32>() < noise.ray_dropout)
        .collect();

    // Channel 0: histogram of above-ground returns.
    let mut counts = vec![0u8; n];
    for (bin, (&drop, &dir)) in dropped.iter().zip(&t.bin_dir).enumerate() {
        let (d1, h1) = (hits.dist[bin], hits.height[bin]);
        if !d1.is_finite() || drop {
            continue;
        }
        // The nearest face, then what shows above it.
        let top1 = (h1 - SENSOR_HEIGHT_M).datan2(d1);
        let faces = [
            (d1, h1, f32::NEG_INFINITY),
            (hits.dist2[bin], hits.height2[bin], top1),
        ];
        for (d, h, above) in faces {
            if !d.is_finite() {
                continue;
            }
            let Some(cell) = grid.cell_of(geom::scale(dir, d)) else {
                continue;
            };
            let mut kept = 0u8;
            for _ in 0..beams_on_face(d, h, above) {
                if noise.return_dropout <= 0.0 || rng.gen::<f32>() >= noise.return_dropout {
                    kept = kept.saturating_add(1);
                }
            }
            counts[cell] = counts[cell].saturating_add(kept);
        }
    }
    let spurious = if noise.spurious.1 > noise.spurious.0 {
        rng.gen_range(noise.spurious.0..noise.spurious.1)
    } else {
        noise.spurious.0
    };
    for _ in 0..spurious {
        let cell = rng.gen_range(0..n);
        counts[cell] = counts[cell].saturating_add(rng.gen_range(1..=2));
    }

    // Channel 1: ground intensity, shadowed by the bin's occluder.
    let r_min = SENSOR_HEIGHT_M / (-ELEV_MIN).dtan();
    let mut out = vec![0u8; RASTER_LEN];
    for (o, &c) in out[..n].iter_mut().zip(&counts) {
        *o = ((c.min(HIST_MAX) as u32 * 255 + HIST_MAX as u32 / 2) / HIST_MAX as u32) as u8;
    }
    for i in 0..n {
        let r = t.cell_range[i];
        let bin = t.cell_bin[i] as usize;
        // Noise draws happen for every cell so one cell's visibility never
        // shifts the random stream of the others.
        let (u, g1, g2) = (rng.gen::<f32>(), gauss(&mut rng), gauss(&mut rng));
        if r < r_min || dropped[bin] {
            continue;
        }
        // Beams passing over low objects reach the ground again beyond them.
        if !ground_clear(r, hits.dist[bin], hits.height[bin])
            || !ground_clear(r, hits.dist2[bin], hits.height2[bin])
        {
            continue;
        }
        if u >= (noise.ground_r0 / r).min(1.0) {
            continue;
        }
        let v = refl[i] * (1.0 + noise.intensity_rel * g1) + noise.intensity_abs * g2;
        // A return is never 0 (0 means "no return").
        out[n + i] = quantise(v).max(1);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;
    use diffrefiner::config::bev_point_to_grid;

    const N: usize = RASTER_H * RASTER_W;

    /// Raster cell (row, col) containing ego-frame point (x, y), computed from
    /// the config's continuous grid mapping (independent of `Grid::cell_of`).
    fn rc(x: f32, y: f32) -> (usize, usize) {
        let (r, c) = bev_point_to_grid(x, y, RASTER_H, RASTER_W);
        ((r + 0.5).floor() as usize, (c + 0.5).floor() as usize)
    }

    fn ch(raster: &[u8], c: usize, row: usize, col: usize) -> u8 {
        raster[c * N + row * RASTER_W + col]
    }

    #[test]
    fn near_face_returns_and_full_occlusion() {
        let scene = fixtures::occlusion_scene();
        let raster = render_raster_with(&scene, 3, &SensorParams::none());
        assert_eq!(raster.len(), RASTER_LEN);
        // The van's rear face is at x = 12 for y ∈ [-1.1, 1.1].
        let (r_face, _) = rc(12.0 - 0.01, 0.0);
        let (_, c_left) = rc(12.0, 1.0);
        let (_, c_right) = rc(12.0, -1.0);
        for c in c_left..=c_right {
            assert!(
                ch(&raster, 0, r_face, c) > 0,
                "no return on the near face at col {c}"
            );
        }
        // Nothing on the van's body behind its face, nor anywhere on the car
        // (x ∈ [22.75, 27.25]), which the van (taller than the sensor) hides completely.
        for x10 in (121..=178).chain(226..=274) {
            for y10 in -9..=9 {
                let (r, c) = rc(x10 as f32 / 10.0, y10 as f32 / 10.0);
                assert_eq!(
                    ch(&raster, 0, r, c),
                    0,
                    "return at x={} y={}",
                    x10 as f32 / 10.0,
                    y10 as f32 / 10.0
                );
            }
        }
        // Ground behind the van is shadowed; ground beside it is visible.
        let (r, c) = rc(20.0, 0.0);
        assert_eq!(ch(&raster, 1, r, c), 0);
        let (r, c) = rc(20.0, 3.0);
        assert!(ch(&raster, 1, r, c) > 0);
        // The pedestrian at (10, -3) and the cone at (30, 3.5) are seen.
        let (r, c) = rc(10.0 - 0.3 + 0.01, -3.0);
        assert!(ch(&raster, 0, r, c) > 0 || ch(&raster, 0, r + 1, c) > 0);
        assert!((0..N).any(|i| {
            let (x, y) = bev_cell_center(i / RASTER_W, i % RASTER_W, RASTER_H, RASTER_W);
            raster[i] > 0 && (x - 29.5).abs() < 0.6 && (y - 3.5).abs() < 0.6
        }));
    }

    #[test]
    fn car_shows_above_a_cone() {
        // A cone (0.9 m, x ∈ [9.5, 10.5]) in front of a car at x = 20: beams
        // above the cone still reach the car's rear face at x = 17.75, while
        // the ground just behind the cone is in its shadow.
        let look = |front: Option<AgentKind>| {
            let mut scene = fixtures::straight_road(2, 3.5, 8.0);
            scene.agents = vec![fixtures::straight_agent(
                2,
                AgentKind::Vehicle,
                [20.0, 0.0],
                0.0,
                0.0,
            )];
            scene
                .agents
                .extend(front.map(|k| fixtures::straight_agent(1, k, [10.0, 0.0], 0.0, 0.0)));
            let raster = render_raster_with(&scene, 0, &SensorParams::none());
            let (r, _) = rc(17.75 - 0.01, 0.0);
            let (c0, c1) = (rc(17.75, 0.4).1, rc(17.75, -0.4).1);
            let face = (c0..=c1).map(|c| ch(&raster, 0, r, c) as u32).sum::<u32>();
            let (gr, gc) = rc(12.0, 0.0);
            (face, ch(&raster, 1, gr, gc))
        };
        let (face_open, ground_open) = look(None);
        let (face_cone, ground_cone) = look(Some(AgentKind::StaticObject));
        assert!(
            face_open > 0 && face_cone > 0,
            "car face: open {face_open}, behind the cone {face_cone}"
        );
        assert!(ground_open > 0 && ground_cone == 0);
        // Behind a car instead of a cone, the ground is shadowed too.
        assert_eq!(look(Some(AgentKind::Vehicle)).1, 0);
    }

    #[test]
    fn returns_thin_out_with_range() {
        // The same car face seen near and far: fewer counts per cell far away.
        let face_sum = |x: f32| {
            let mut scene = fixtures::straight_road(2, 3.5, 8.0);
            scene.agents = vec![fixtures::straight_agent(
                1,
                AgentKind::Vehicle,
                [x + 2.25, 3.5],
                0.0,
                0.0,
            )];
            let raster = render_raster_with(&scene, 0, &SensorParams::none());
            let counts: Vec<u8> = raster[..N].iter().copied().filter(|&v| v > 0).collect();
            counts.iter().map(|&v| v as u32).sum::<u32>() as f32 / counts.len().max(1) as f32
        };
        assert!(face_sum(48.0) < face_sum(8.0));
    }

    #[test]
    fn paint_is_brighter_than_asphalt() {
        let scene = fixtures::straight_road(2, 3.5, 8.0);
        let raster = render_raster(&scene, 11);
        // Solid centre divider at y = 5.25; plain asphalt of lane 1 at y = 2.5.
        let mean = |y: f32| {
            let vals: Vec<f32> = (0..RASTER_H)
                .map(|r| {
                    let (_, c) = rc(0.0, y);
                    ch(&raster, 1, r, c) as f32
                })
                .filter(|&v| v > 0.0)
                .collect();
            assert!(vals.len() > 20, "too few returns at y={y}");
            vals.iter().sum::<f32>() / vals.len() as f32
        };
        let (paint, asphalt, walkway) = (mean(5.25 - 0.01), mean(2.5), mean(-3.0));
        assert!(paint > asphalt + 80.0, "paint {paint} asphalt {asphalt}");
        assert!(walkway > asphalt, "walkway {walkway} asphalt {asphalt}");
        let off_road = mean(-10.0);
        assert!(off_road < asphalt, "off-road {off_road} asphalt {asphalt}");
    }

    #[test]
    fn seed_changes_noise_not_structure() {
        let scene = fixtures::occlusion_scene();
        let a = render_raster(&scene, 1);
        let b = render_raster(&scene, 2);
        assert_eq!(
            a,
            render_raster(&scene, 1),
            "same seed must give identical bytes"
        );
        assert_ne!(a, b);
        // Structure: the ideal raster's object returns and visible ground are
        // mostly present in both noisy ones.
        let ideal = render_raster_with(&scene, 0, &SensorParams::none());
        for noisy in [&a, &b] {
            let faces = (0..N).filter(|&i| ideal[i] > 0).count();
            let kept = (0..N).filter(|&i| ideal[i] > 0 && noisy[i] > 0).count();
            assert!(kept * 10 >= faces * 8, "object returns kept {kept}/{faces}");
            // Ground cells the ideal sensor cannot see stay empty under noise.
            assert!((N..RASTER_LEN).all(|i| ideal[i] > 0 || noisy[i] == 0));
            // Mean ground intensity differs little.
            let m = |r: &[u8]| {
                let v: Vec<f32> = r[N..]
                    .iter()
                    .filter(|&&v| v > 0)
                    .map(|&v| v as f32)
                    .collect();
                v.iter().sum::<f32>() / v.len() as f32
            };
            assert!((m(noisy) - m(&ideal)).abs() < 10.0);
        }
    }

    #[test]
    fn raster_is_not_the_label_map() {
        // The above-ground channel shows only visible faces, so it marks far
        // fewer cells than the object footprints in the label map would.
        let scene = fixtures::occlusion_scene();
        let raster = render_raster_with(&scene, 0, &SensorParams::none());
        let grid = Grid {
            h: RASTER_H,
            w: RASTER_W,
        };
        let mut footprint = vec![false; N];
        for obb in scene.agents.iter().filter_map(agent_obb_t0) {
            grid.fill_obb(&obb, |i| footprint[i] = true);
        }
        let occupied = raster[..N].iter().filter(|&&v| v > 0).count();
        assert!(occupied > 0 && occupied * 3 < footprint.iter().filter(|&&f| f).count());
    }

    #[test]
    fn clutter_is_off_road_and_seed_independent() {
        let scene = fixtures::straight_road(2, 3.5, 8.0);
        let refl = ground_reflectance(&scene);
        let clutter = roadside_clutter(&scene, &refl, 40);
        assert!(!clutter.is_empty());
        assert_eq!(clutter, roadside_clutter(&scene, &refl, 40));
        // Fixture: road and walkways span y ∈ [-4.25, 14.75]; clutter keeps a cell clear.
        assert!(clutter
            .iter()
            .all(|(o, _)| o.center[1] < -4.25 - 0.5 || o.center[1] > 14.75 + 0.5));
        // Its returns show in channel 0 (no agents in this scene), identically
        // for any noise seed, and never on the road.
        let params = SensorParams {
            clutter_candidates: 40,
            ..SensorParams::none()
        };
        let a = render_raster_with(&scene, 1, &params);
        assert_eq!(a[..N], render_raster_with(&scene, 2, &params)[..N]);
        assert!(a[..N].iter().any(|&v| v > 0));
        for (i, &v) in a[..N].iter().enumerate() {
            let (_, y) = bev_cell_center(i / RASTER_W, i % RASTER_W, RASTER_H, RASTER_W);
            assert!(
                v == 0 || !(-4.25..=14.75).contains(&y),
                "clutter return on the road at cell {i}"
            );
        }
    }

    /// `cargo test -p diffrefiner-train --release bench_raster -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn bench_raster() {
        // The occlusion fixture plus 20 more vehicles and 10 pedestrians.
        let mut scene = fixtures::occlusion_scene();
        for k in 0..20 {
            scene.agents.push(fixtures::straight_agent(
                10 + k,
                AgentKind::Vehicle,
                [-5.0 + 3.0 * k as f32, if k % 2 == 0 { 7.0 } else { 10.5 }],
                3.1,
                8.0,
            ));
        }
        for k in 0..10 {
            scene.agents.push(fixtures::straight_agent(
                40 + k,
                AgentKind::Pedestrian,
                [4.0 * k as f32, 13.5],
                0.0,
                1.3,
            ));
        }
        let _ = render_raster(&scene, 0);
        let n = 500;
        let t0 = std::time::Instant::now();
        let mut acc = 0u64;
        for s in 0..n {
            acc += render_raster(&scene, s)
                .iter()
                .map(|&v| v as u64)
                .sum::<u64>();
        }
        let ms = t0.elapsed().as_secs_f64() * 1000.0 / n as f64;
        println!(
            "render_raster: {ms:.3} ms/scene ({n} scenes, {} agents, checksum {acc})",
            scene.agents.len()
        );
        let t0 = std::time::Instant::now();
        let mut cells = 0usize;
        for _ in 0..n {
            cells += crate::labels::semantic_map(&scene)
                .iter()
                .filter(|&&v| v > 0)
                .count()
                + crate::labels::agent_boxes(&scene).len();
        }
        let ms = t0.elapsed().as_secs_f64() * 1000.0 / n as f64;
        println!("semantic_map + agent_boxes: {ms:.3} ms/scene (checksum {cells})");
    }
}
