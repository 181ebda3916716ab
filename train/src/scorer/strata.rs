//! Scene strata (`docs/SCORER.md`, "Strata"): whether the ego starts near a
//! junction × its speed band. Every report is given overall and per stratum.

use crate::geom::{self, P2};
use crate::world::{AreaClass, Scene};
use serde::Serialize;

/// Distance from the ego within which a scene counts as "at a junction", metres.
pub const JUNCTION_RADIUS: f32 = 30.0;
/// Speed bands: stopped below the first bound, moving above the second (m/s).
pub const SPEED_BANDS: (f32, f32) = (1.0, 5.0);

/// Ego speed band at t = 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SpeedBand {
    /// |v| < 1 m/s.
    Stopped,
    /// 1 ≤ |v| ≤ 5 m/s.
    Slow,
    /// |v| > 5 m/s.
    Moving,
}

/// A scene's stratum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Stratum {
    /// Within [`JUNCTION_RADIUS`] of the scene's junction geometry.
    pub junction: bool,
    pub speed: SpeedBand,
}

impl Stratum {
    /// Every stratum, in report order.
    pub const ALL: [Stratum; 6] = [
        Stratum::new(true, SpeedBand::Stopped),
        Stratum::new(true, SpeedBand::Slow),
        Stratum::new(true, SpeedBand::Moving),
        Stratum::new(false, SpeedBand::Stopped),
        Stratum::new(false, SpeedBand::Slow),
        Stratum::new(false, SpeedBand::Moving),
    ];

    pub const fn new(junction: bool, speed: SpeedBand) -> Self {
        Stratum { junction, speed }
    }

    /// The stratum of `scene` (from its map and ego velocity only).
    pub fn of(scene: &Scene) -> Self {
        let v = geom::norm(scene.ego.velocity);
        let speed = if v < SPEED_BANDS.0 {
            SpeedBand::Stopped
        } else if v <= SPEED_BANDS.1 {
            SpeedBand::Slow
        } else {
            SpeedBand::Moving
        };
        Stratum {
            junction: junction_distance(scene).is_some_and(|d| d <= JUNCTION_RADIUS),
            speed,
        }
    }

    /// `junction-stopped`, `road-moving`, ...
    pub fn name(self) -> &'static str {
        match (self.junction, self.speed) {
            (true, SpeedBand::Stopped) => "junction-stopped",
            (true, SpeedBand::Slow) => "junction-slow",
            (true, SpeedBand::Moving) => "junction-moving",
            (false, SpeedBand::Stopped) => "road-stopped",
            (false, SpeedBand::Slow) => "road-slow",
            (false, SpeedBand::Moving) => "road-moving",
        }
    }
}

/// Euclidean distance from the ego origin (its box centre at t = 0) to the
/// nearest junction geometry of the map: an `intersection` area (0 inside
/// it) or the centreline of an `in_intersection` lane. `None` when the map
/// has neither.
pub fn junction_distance(scene: &Scene) -> Option<f32> {
    const ORIGIN: P2 = [0.0, 0.0];
    let areas = scene
        .map
        .areas
        .iter()
        .filter(|a| a.class == AreaClass::Intersection)
        .map(|a| {
            if geom::point_in_polygon(&a.polygon, ORIGIN) {
                return 0.0;
            }
            // The ring closed back to its first vertex.
            let ring: Vec<P2> = a.polygon.iter().chain(a.polygon.first()).copied().collect();
            polyline_distance(&ring)
        });
    let lanes = scene
        .map
        .lanes
        .iter()
        .filter(|l| l.in_intersection)
        .map(|l| polyline_distance(&l.centerline));
    areas.chain(lanes).reduce(f32::min)
}

/// Distance from the origin to a polyline (to its first vertex when every
/// segment is degenerate).
fn polyline_distance(line: &[P2]) -> f32 {
    geom::project(line, [0.0, 0.0]).map_or_else(
        || line.first().map_or(f32::INFINITY, |p| geom::norm(*p)),
        |p| p.distance,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{fixtures, Area, Lane};

    #[test]
    fn strata_from_speed_and_junction_geometry() {
        let mut s = fixtures::straight_road(1, 3.5, 8.0);
        assert_eq!(junction_distance(&s), None);
        assert_eq!(Stratum::of(&s).name(), "road-moving");
        for (v, band) in [
            ([0.0, 0.0], SpeedBand::Stopped),
            ([0.6, 0.79], SpeedBand::Stopped),
            ([0.6, 0.8], SpeedBand::Slow),
            ([5.0, 0.0], SpeedBand::Slow),
            ([5.01, 0.0], SpeedBand::Moving),
        ] {
            s.ego.velocity = v;
            assert_eq!(Stratum::of(&s).speed, band, "{v:?}");
        }
        // An intersection area 30 m ahead: at the bound, inside the stratum.
        let square = |x0: f32| vec![[x0, -5.0], [x0 + 10.0, -5.0], [x0 + 10.0, 5.0], [x0, 5.0]];
        s.map.areas.push(Area {
            class: AreaClass::Intersection,
            polygon: square(30.0),
        });
        assert_eq!(junction_distance(&s), Some(30.0));
        assert!(Stratum::of(&s).junction);
        s.map.areas.last_mut().unwrap().polygon = square(30.5);
        assert!(!Stratum::of(&s).junction);
        // Inside a junction area: distance 0 (a walkway never counts).
        s.map.areas.last_mut().unwrap().polygon = square(-5.0);
        assert_eq!(junction_distance(&s), Some(0.0));
        s.map.areas.last_mut().unwrap().class = AreaClass::Walkway;
        assert_eq!(junction_distance(&s), None);
        // A connector lane 12 m to the left counts too.
        s.map.lanes.push(Lane {
            id: 77,
            centerline: vec![[-10.0, 12.0], [10.0, 12.0]],
            width: 3.5,
            in_intersection: true,
            successors: vec![],
        });
        assert_eq!(junction_distance(&s), Some(12.0));
        assert_eq!(Stratum::of(&s).name(), "junction-moving");
    }

    #[test]
    fn generated_scenes_fall_into_several_strata() {
        let strata: std::collections::BTreeSet<Stratum> = (0..40)
            .map(|i| Stratum::of(&crate::world::generate(crate::world::Split::Test, 0, i)))
            .collect();
        assert!(strata.len() >= 3, "{strata:?}");
        assert!(strata.iter().any(|s| s.junction) && strata.iter().any(|s| !s.junction));
    }
}
