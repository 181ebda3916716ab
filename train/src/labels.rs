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
    pub fn draw_polyline(&self, line: &[P2], dash: Option<(f32, f32)>, mut f: impl FnMut(usize)) {
        // Quarter-cell steps never skip a cell the line crosses (except corner grazes).
        let step = 0.25 * self.dx().min(self.dy());
        let mut s0 = 0.0;
        for seg in line.windows(2) {
            let len = geom::dist(seg[0], seg[1]);
            if !self.segment_may_touch(seg[0], seg[1]) {
                s0 += len;
                continue;
            }
            let n = (len / step).ceil().max(1.0) as usize;
            let mut last = usize::MAX;
            for k in 0..=n {
                let t = k as f32 / n as f32;
                if let Some((on, off)) = dash {
                    if (s0 + t * len).rem_euclid(on + off) >= on {
                        continue;
                    }
                }
                if let Some(i) = self.cell_of(geom::lerp(seg[0], seg[1], t)) {
                    if i != last {
                        f(i);
                        last = i;
                    }
                }
            }
            s0 += len;
        }
    }

    /// Cheap reject of segments entirely outside the BEV.
    fn segment_may_touch(&self, a: P2, b: P2) -> bool {
        !(a[0].max(b[0]) < BEV_X_MIN
            || a[0].min(b[0]) > BEV_X_MAX
            || a[1].max(b[1]) < BEV_Y_MIN
            || a[1].min(b[1]) > BEV_Y_MAX)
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
        for area in scene
            .map
            .areas
            .iter()
            .filter(|a| is_walk(a.class) == pass_walk)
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

/// Agent boxes (vehicles and pedestrians) whose centre lies within the BEV at
/// t = 0, nearest to the ego first, at most `NUM_AGENT_QUERIES`.
pub fn agent_boxes(scene: &Scene) -> Vec<AgentBox> {
    let mut boxes: Vec<(f32, u32, AgentBox)> = scene
        .agents
        .iter()
        .filter_map(|a| {
            let class = match a.kind {
                AgentKind::Vehicle => AgentClass::Vehicle,
                AgentKind::Pedestrian => AgentClass::Pedestrian,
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
