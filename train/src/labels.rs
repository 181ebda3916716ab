//! Training labels rendered from a scene: BEV semantic map, agent boxes; and
//! the grid rasteriser shared with the sensor renderer (one implementation of
//! "which BEV cells does this polygon / line cover").

use crate::geom::{self, Obb, P2};
use crate::world::{AgentKind, AreaClass, Scene};
use diffrefiner::config::{
    BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, BEV_Y_MIN, NUM_AGENT_QUERIES, SEG_H, SEG_W,
};
use diffrefiner::{AgentClass, SemanticClass};

/// A ground-truth agent box in the ego frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentBox {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub length: f32,
    pub width: f32,
    /// Speed along the heading at t = 0, m/s.
    pub speed: f32,
    pub class: AgentClass,
}

// ---------------------------------------------------------------- rasteriser

/// A BEV grid of `h` × `w` cells covering the BEV with the
/// `config::bev_cell_center` convention (row 0 = forward edge, col 0 = left edge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    pub h: usize,
    pub w: usize,
}

impl Grid {
    /// Metres per row (along x).
    pub fn dx(&self) -> f32 {
        (BEV_X_MAX - BEV_X_MIN) / self.h as f32
    }
    /// Metres per column (along y).
    pub fn dy(&self) -> f32 {
        (BEV_Y_MAX - BEV_Y_MIN) / self.w as f32
    }

    /// Index (row-major) of the cell containing ego-frame point `p`, if inside.
    pub fn cell_of(&self, p: P2) -> Option<usize> {
        let r = ((BEV_X_MAX - p[0]) / self.dx()).floor();
        let c = ((BEV_Y_MAX - p[1]) / self.dy()).floor();
        if r >= 0.0 && c >= 0.0 && (r as usize) < self.h && (c as usize) < self.w {
            Some(r as usize * self.w + c as usize)
        } else {
            None
        }
    }

    /// Calls `f(index)` for every cell whose centre lies inside `poly`
    /// (even-odd rule, scanline fill: cost ∝ rows × edges, not cells × edges).
    pub fn fill_polygon(&self, poly: &[P2], mut f: impl FnMut(usize)) {
        if poly.len() < 3 {
            return;
        }
        let (lo, hi) = geom::bounds(poly);
        let (dx, dy) = (self.dx(), self.dy());
        // Rows whose centre x = X_MAX - (r + 0.5) dx lies in [lo.x, hi.x].
        let r0 = ((BEV_X_MAX - hi[0]) / dx - 0.5).ceil().max(0.0) as usize;
        let r1f = ((BEV_X_MAX - lo[0]) / dx - 0.5).floor();
        if r1f < 0.0 {
            return;
        }
        let r1 = (r1f as usize).min(self.h - 1);
        let mut ys: Vec<f32> = Vec::with_capacity(8);
        for r in r0..=r1 {
            let xc = BEV_X_MAX - (r as f32 + 0.5) * dx;
            ys.clear();
            let mut j = poly.len() - 1;
            for i in 0..poly.len() {
                let (a, b) = (poly[j], poly[i]);
                if (a[0] > xc) != (b[0] > xc) {
                    ys.push(a[1] + (xc - a[0]) * (b[1] - a[1]) / (b[0] - a[0]));
                }
                j = i;
            }
            ys.sort_by(f32::total_cmp);
            for pair in ys.chunks_exact(2) {
                // Columns whose centre y = Y_MAX - (c + 0.5) dy lies in [y0, y1].
                let c0 = ((BEV_Y_MAX - pair[1]) / dy - 0.5).ceil().max(0.0);
                let c1 = ((BEV_Y_MAX - pair[0]) / dy - 0.5)
                    .floor()
                    .min(self.w as f32 - 1.0);
                if c1 < c0 {
                    continue;
                }
                for c in c0 as usize..=c1 as usize {
                    f(r * self.w + c);
                }
            }
        }
    }

    /// Calls `f(index)` for every cell a polyline passes through (a line one
    /// cell wide, whatever the resolution). With `dash = Some((on, off))`
    /// only the painted parts (by arc length from the first vertex) are drawn.
    /// A cell may be reported more than once.
    ///
    /// Only the part of each segment inside the BEV is stepped, so the work
    /// is bounded by the grid size whatever the coordinates (a segment from
    /// −1e38 to 1e38 costs what one across the BEV does).
    pub fn draw_polyline(&self, line: &[P2], dash: Option<(f32, f32)>, mut f: impl FnMut(usize)) {
        // Quarter-cell steps never skip a cell the line crosses (except corner grazes).
        let step = 0.25 * self.dx().min(self.dy());
        let mut s0 = 0.0;
        let mut visit = |p: P2, s: f32, last: &mut usize| {
            if let Some((on, off)) = dash {
                if s.rem_euclid(on + off) >= on {
                    return;
                }
            }
            if let Some(i) = self.cell_of(p) {
                if i != *last {
                    f(i);
                    *last = i;
                }
            }
        };
        for seg in line.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let len = geom::dist(a, b);
            let nf = (len / step).ceil().max(1.0);
            let exact = nf <= MAX_EXACT_STEPS;
            // Widened by what f32 rounding of `lerp` and `cell_of` can move a
            // sample, so no sample outside the range can land in a cell.
            let margin = if exact {
                1e-4 + 1e-6 * (a[0].abs() + a[1].abs() + b[0].abs() + b[1].abs()) as f64
            } else {
                0.0
            };
            let Some((t0, t1)) = clip_to_bev(a, b, margin) else {
                s0 += len;
                continue;
            };
            let mut last = usize::MAX;
            if exact {
                // The samples k / n of the whole segment (as before clipping,
                // so rasters stay bit-identical), only those in [t0, t1] (one
                // spare each side for the rounding of t0, t1): the others
                // lie outside the BEV.
                let n = nf as usize;
                let k0 = ((t0 * nf as f64).floor() as usize).saturating_sub(1);
                let k1 = ((t1 * nf as f64).ceil() as usize + 1).min(n);
                for k in k0..=k1 {
                    let t = k as f32 / n as f32;
                    visit(geom::lerp(a, b, t), s0 + t * len, &mut last);
                }
            } else {
                // A segment too long for exact f32 sampling (far outside any
                // valid scene): step its major axis across the BEV's extent
                // on that axis, in f64. (Not `a + t (b − a)`: near the BEV
                // that cancels catastrophically for endpoints at ±1e38.)
                let (a64, b64) = ([a[0] as f64, a[1] as f64], [b[0] as f64, b[1] as f64]);
                let d = [b64[0] - a64[0], b64[1] - a64[1]];
                let (u, v) = if d[0].abs() >= d[1].abs() {
                    (0, 1)
                } else {
                    (1, 0)
                };
                let (lo, hi) = [
                    (BEV_X_MIN as f64, BEV_X_MAX as f64),
                    (BEV_Y_MIN as f64, BEV_Y_MAX as f64),
                ][u];
                let u0 = a64[u].min(b64[u]).max(lo);
                let u1 = a64[u].max(b64[u]).min(hi);
                let slope = d[v] / d[u];
                let stretch = (1.0 + slope * slope).sqrt();
                let n = ((u1 - u0) / step as f64).ceil().max(1.0) as usize;
                for k in 0..=n {
                    let pu = u0 + (u1 - u0) * k as f64 / n as f64;
                    let mut p = [0f32; 2];
                    p[u] = pu as f32;
                    p[v] = (a64[v] + (pu - a64[u]) * slope) as f32;
                    let s = s0 as f64 + (pu - a64[u]).abs() * stretch;
                    visit(p, s as f32, &mut last);
                }
            }
            s0 += len;
        }
    }

    /// Calls `f(index)` for the cells covered by an oriented box; a box smaller
    /// than a cell still marks the cell holding its centre.
    pub fn fill_obb(&self, obb: &Obb, mut f: impl FnMut(usize)) {
        self.fill_polygon(&obb.corners(), &mut f);
        if let Some(i) = self.cell_of(obb.center) {
            f(i);
        }
    }
}

/// Most samples per segment stepped as `k / n` in f32 (k stays exact in f32).
const MAX_EXACT_STEPS: f32 = (1u32 << 24) as f32;

/// Parameter range `[t0, t1]` ⊆ [0, 1] of the part of segment `a`–`b` inside
/// the BEV rectangle grown by `margin` metres (Liang–Barsky, in f64 so huge
/// coordinates do not overflow), or `None` when it misses it.
fn clip_to_bev(a: P2, b: P2, margin: f64) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0f64, 1f64);
    for (p, d, lo, hi) in [
        (a[0] as f64, b[0] as f64 - a[0] as f64, BEV_X_MIN, BEV_X_MAX),
        (a[1] as f64, b[1] as f64 - a[1] as f64, BEV_Y_MIN, BEV_Y_MAX),
    ] {
        let (lo, hi) = (lo as f64 - margin, hi as f64 + margin);
        if d == 0.0 {
            if p < lo || p > hi {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((lo - p) / d, (hi - p) / d);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    // NaN (non-finite input) fails this comparison too.
    (t0 <= t1).then_some((t0, t1))
}

/// The oriented box of an agent at t = 0 (agents are validated to have states).
pub fn agent_obb_t0(agent: &crate::world::Agent) -> Option<Obb> {
    agent.states.first().map(|s| Obb {
        center: [s.x, s.y],
        heading: s.heading,
        length: agent.length,
        width: agent.width,
    })
}

// ---------------------------------------------------------------- labels

/// The 7-class semantic map (`SEG_H` × `SEG_W`, row-major, values are
/// `SemanticClass` indices) of `scene`. Later classes are painted over earlier
/// ones: road, walkway (walkways and crosswalks), centerline, static object,
/// vehicle, pedestrian.
pub fn semantic_map(scene: &Scene) -> Vec<u8> {
    let grid = Grid { h: SEG_H, w: SEG_W };
    let mut map = vec![SemanticClass::Background as u8; SEG_H * SEG_W];
    let is_walk = |c: AreaClass| matches!(c, AreaClass::Walkway | AreaClass::Crosswalk);
    for pass_walk in [false, true] {
        // Restricted strips stay background: not drivable for the ego.
        for area in scene
            .map
            .areas
            .iter()
            .filter(|a| a.class != AreaClass::Restricted && is_walk(a.class) == pass_walk)
        {
            let v = if pass_walk {
                SemanticClass::Walkway
            } else {
                SemanticClass::Road
            } as u8;
            grid.fill_polygon(&area.polygon, |i| map[i] = v);
        }
    }
    for lane in &scene.map.lanes {
        grid.draw_polyline(&lane.centerline, None, |i| {
            map[i] = SemanticClass::Centerline as u8
        });
    }
    for (kind, class) in [
        (AgentKind::StaticObject, SemanticClass::StaticObject),
        (AgentKind::Vehicle, SemanticClass::Vehicle),
        (AgentKind::Pedestrian, SemanticClass::Pedestrian),
        // Transfuser's seven classes have none for cyclists: they are painted
        // with the other vulnerable road users.
        (AgentKind::Bicycle, SemanticClass::Pedestrian),
    ] {
        for obb in scene
            .agents
            .iter()
            .filter(|a| a.kind == kind)
            .filter_map(agent_obb_t0)
        {
            grid.fill_obb(&obb, |i| map[i] = class as u8);
        }
    }
    map
}

/// Agent boxes (vehicles, pedestrians, bicycles) whose centre lies within the BEV at
/// t = 0, nearest to the ego first, at most `NUM_AGENT_QUERIES`.
pub fn agent_boxes(scene: &Scene) -> Vec<AgentBox> {
    let mut boxes: Vec<(f32, u32, AgentBox)> = scene
        .agents
        .iter()
        .filter_map(|a| {
            let class = match a.kind {
                AgentKind::Vehicle => AgentClass::Vehicle,
                AgentKind::Pedestrian => AgentClass::Pedestrian,
                AgentKind::Bicycle => AgentClass::Bicycle,
                AgentKind::StaticObject => return None,
            };
            let s = a.states.first()?;
            let inside =
                (BEV_X_MIN..BEV_X_MAX).contains(&s.x) && (BEV_Y_MIN..BEV_Y_MAX).contains(&s.y);
            inside.then(|| {
                let b = AgentBox {
                    x: s.x,
                    y: s.y,
                    heading: s.heading,
                    length: a.length,
                    width: a.width,
                    speed: s.speed,
                    class,
                };
                (geom::norm([s.x, s.y]), a.id, b)
            })
        })
        .collect();
    // Ties broken by id so the order never depends on the input order.
    boxes.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    boxes
        .into_iter()
        .take(NUM_AGENT_QUERIES)
        .map(|(_, _, b)| b)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;
    use diffrefiner::config::bev_cell_center;

    fn at(map: &[u8], r: usize, c: usize) -> u8 {
        map[r * SEG_W + c]
    }

    #[test]
    fn vehicle_ahead_lands_on_expected_cells() {
        // Van centred at x = 15, y = 0, 6 × 2.2: covers x ∈ [12, 18],
        // y ∈ [-1.1, 1.1]. Cell centres x = 55.5 - r, y = 31.5 - c, so rows
        // 38..=43 and columns 31..=32 and nothing outside.
        let scene = fixtures::occlusion_scene();
        let map = semantic_map(&scene);
        let v = SemanticClass::Vehicle as u8;
        for r in 38..=43 {
            for c in 31..=32 {
                assert_eq!(at(&map, r, c), v, "({r},{c})");
            }
        }
        for c in 29..=34 {
            assert_ne!(at(&map, 37, c), v);
            assert_ne!(at(&map, 44, c), v);
        }
        for r in 38..=43 {
            assert_ne!(at(&map, r, 30), v);
            assert_ne!(at(&map, r, 33), v);
        }
        // The hidden car behind (x ∈ [22.75, 27.25]) is labelled all the same:
        // labels are not occluded. Rows 29..=32.
        for r in 29..=32 {
            assert_eq!(at(&map, r, 31), v, "row {r}");
        }
    }

    #[test]
    fn road_walkway_centerline_cells() {
        // Fixture: road y ∈ [-1.75, 12.25], walkways y ∈ [-4.25, -1.75] and
        // [12.25, 14.75], ego-direction lanes at y = 0 and 3.5, oncoming at
        // 7.0 and 10.5.
        let scene = fixtures::straight_road(2, 3.5, 8.0);
        let map = semantic_map(&scene);
        for r in [0, 20, 50, 63] {
            for c in 0..SEG_W {
                let (_, y) = bev_cell_center(r, c, SEG_H, SEG_W);
                let on_centerline = [0.0f32, 3.5, 7.0, 10.5]
                    .iter()
                    .any(|&yl| (y - yl).abs() <= 0.5);
                let want = if (-1.75..=12.25).contains(&y) {
                    if on_centerline {
                        3
                    } else {
                        1
                    }
                } else if (-4.25..=14.75).contains(&y) {
                    2
                } else {
                    0
                };
                if on_centerline {
                    // A centreline on a cell border lands in exactly one of the two cells.
                    assert!(
                        at(&map, r, c) == 3 || at(&map, r, c) == 1,
                        "({r},{c}) y={y}"
                    );
                } else {
                    assert_eq!(at(&map, r, c), want, "({r},{c}) y={y}");
                }
            }
            // Each centreline is exactly one cell wide.
            assert_eq!(
                map[r * SEG_W..(r + 1) * SEG_W]
                    .iter()
                    .filter(|&&v| v == 3)
                    .count(),
                4
            );
        }
    }

    #[test]
    fn pedestrian_smaller_than_a_cell_is_marked() {
        let mut scene = fixtures::straight_road(1, 3.5, 0.0);
        scene.agents.push(fixtures::straight_agent(
            7,
            AgentKind::Pedestrian,
            [20.3, -3.0],
            0.0,
            0.0,
        ));
        let map = semantic_map(&scene);
        let i = Grid { h: SEG_H, w: SEG_W }.cell_of([20.3, -3.0]).unwrap();
        assert_eq!(map[i], SemanticClass::Pedestrian as u8);
        assert_eq!(map.iter().filter(|&&v| v == 6).count(), 1);
    }

    #[test]
    fn agent_boxes_sorted_filtered_and_capped() {
        let mut scene = fixtures::occlusion_scene();
        // Outside the BEV (behind), and 20 extra cars to exceed the cap.
        scene.agents.push(fixtures::straight_agent(
            50,
            AgentKind::Vehicle,
            [-20.0, 0.0],
            0.0,
            0.0,
        ));
        for k in 0..20 {
            scene.agents.push(fixtures::straight_agent(
                60 + k,
                AgentKind::Vehicle,
                [54.0 - k as f32, 20.0],
                0.0,
                0.0,
            ));
        }
        let boxes = agent_boxes(&scene);
        assert_eq!(boxes.len(), NUM_AGENT_QUERIES);
        let d: Vec<f32> = boxes
            .iter()
            .map(|b| (b.x * b.x + b.y * b.y).sqrt())
            .collect();
        assert!(d.windows(2).all(|w| w[0] <= w[1]));
        assert!(boxes.iter().all(|b| b.x >= BEV_X_MIN));
        // The pedestrian (10, -3) is the nearest; the static cone never appears.
        assert_eq!(boxes[0].class, AgentClass::Pedestrian);
        assert!(boxes.iter().all(|b| !(b.x == 30.0 && b.y == 3.5)));
    }

    /// Runs `f` on a thread and fails if it takes longer than `secs`: the
    /// unbounded code this guards against would otherwise hang the test.
    fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || tx.send(f()));
        rx.recv_timeout(std::time::Duration::from_secs(secs))
            .unwrap_or_else(|_| panic!("did not finish within {secs} s"))
    }

    #[test]
    fn long_polyline_work_is_bounded_by_the_grid() {
        // Issue 17.6: `(len / step) as usize` saturated for a segment from
        // -1e38 to 1e38 and stepping it never ended.
        let far = [[-1e38f32, 0.3], [1e38, 0.3]];
        let near = [[-1e3f32, 0.3], [1e3, 0.3]];
        let (got_far, got_near, dashed, maps, rasters) = within(30, move || {
            let grid = Grid { h: SEG_H, w: SEG_W };
            let cells = |line: &[P2], dash| {
                let mut v = Vec::new();
                grid.draw_polyline(line, dash, |i| v.push(i));
                v.sort_unstable();
                v.dedup();
                v
            };
            let with_line = |line: &[P2]| {
                let mut s = fixtures::straight_road(1, 3.5, 8.0);
                s.map.lanes[0].centerline = line.to_vec();
                s.map.markings[0].points = line.to_vec();
                s.map.markings[0].dashed = false;
                s
            };
            let (sf, sn) = (with_line(&far), with_line(&near));
            (
                cells(&far, None),
                cells(&near, None),
                cells(&far, Some((3.0, 6.0))).len(),
                (semantic_map(&sf), semantic_map(&sn)),
                (
                    crate::sensor::render_raster(&sf, 1),
                    crate::sensor::render_raster(&sn, 1),
                ),
            )
        });
        // The whole column of y = 0.3 (column 31), as for a 2 km line.
        let col: Vec<usize> = (0..SEG_H).map(|r| r * SEG_W + 31).collect();
        assert_eq!(got_far, col);
        assert_eq!(got_near, col);
        assert!(dashed <= SEG_H);
        assert!(maps.0 == maps.1, "semantic maps differ");
        assert!(rasters.0 == rasters.1, "rasters differ");
    }

    #[test]
    fn clipped_polyline_marks_the_cells_of_unclipped_stepping() {
        // The clipped stepping must mark exactly what stepping every k / n of
        // the whole segment marked (rasters stay bit-identical), including
        // long segments, ones grazing the BEV's edges and dashed ones.
        let unclipped = |grid: &Grid, line: &[P2], dash: Option<(f32, f32)>| {
            let step = 0.25 * grid.dx().min(grid.dy());
            let (mut v, mut s0) = (Vec::new(), 0.0);
            for seg in line.windows(2) {
                let len = geom::dist(seg[0], seg[1]);
                let n = (len / step).ceil().max(1.0) as usize;
                for k in 0..=n {
                    let t = k as f32 / n as f32;
                    let painted =
                        dash.is_none_or(|(on, off)| (s0 + t * len).rem_euclid(on + off) < on);
                    if let Some(i) = grid
                        .cell_of(geom::lerp(seg[0], seg[1], t))
                        .filter(|_| painted)
                    {
                        v.push(i);
                    }
                }
                s0 += len;
            }
            v.sort_unstable();
            v.dedup();
            v
        };
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut rnd = |lo: f32, hi: f32| {
            state = crate::world::splitmix64(state);
            lo + (hi - lo) * (state >> 40) as f32 / (1u64 << 24) as f32
        };
        for grid in [Grid { h: SEG_H, w: SEG_W }, Grid { h: 128, w: 128 }] {
            for case in 0..400 {
                let span = [80.0, 600.0, 5e3][case % 3];
                let mut line: Vec<P2> = (0..4)
                    .map(|_| [rnd(-span, span), rnd(-span, span)])
                    .collect();
                if case % 4 == 1 {
                    // Nearly along an edge of the BEV (y = 32, x = 56).
                    let (y, x) = (BEV_Y_MAX + rnd(-1e-3, 1e-3), BEV_X_MAX + rnd(-1e-3, 1e-3));
                    line = vec![
                        [-100.0, y],
                        [200.0, y + rnd(-1e-4, 1e-4)],
                        [x, 300.0],
                        [x + rnd(-1e-4, 1e-4), -300.0],
                    ];
                }
                let dash = (case % 2 == 0).then_some((3.0, 6.0));
                let mut got = Vec::new();
                grid.draw_polyline(&line, dash, |i| got.push(i));
                got.sort_unstable();
                got.dedup();
                assert_eq!(got, unclipped(&grid, &line, dash), "{grid:?} {line:?}");
            }
        }
    }

    #[test]
    fn committed_reference_rasters_are_reproduced() {
        // The rasteriser feeds the sensor: regenerated rasters of the
        // committed reference's scenes must be bit-identical.
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/reference.bin");
        let r = crate::reference::Reference::from_blob(&std::fs::read(path).unwrap()).unwrap();
        for s in r.scenes.iter().take(16) {
            let (_, raster, _) = crate::export::test_input(r.split, r.seed, s.index);
            assert!(raster == s.raster, "scene {}", s.index);
        }
    }

    #[test]
    fn polygon_fill_matches_point_in_polygon() {
        // Independent check of the scanline fill against the even-odd test.
        let grid = Grid { h: 128, w: 128 };
        // Off-grid vertices so no cell centre lies exactly on an edge.
        let poly = [
            [3.1, -10.3],
            [40.3, 5.1],
            [20.2, 25.7],
            [10.1, 2.3],
            [-5.3, 12.1],
        ];
        let mut filled = vec![false; 128 * 128];
        grid.fill_polygon(&poly, |i| filled[i] = true);
        for (i, &got) in filled.iter().enumerate() {
            let (x, y) = bev_cell_center(i / 128, i % 128, 128, 128);
            assert_eq!(
                got,
                geom::point_in_polygon(&poly, [x, y]),
                "cell {i} ({x},{y})"
            );
        }
    }
}
