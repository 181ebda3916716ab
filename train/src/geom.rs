//! 2-D geometry shared by the world generator, the expert, the sensor renderer
//! and the scorer: polylines, polygons, oriented boxes, angles. One copy, so the
//! scorer and the world agree on what "on the road" means.

use crate::fmath::DetMath;
/// A point in the ego frame (x forward, y left), metres.
pub type P2 = [f32; 2];

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut r = a % two_pi;
    if r <= -std::f32::consts::PI {
        r += two_pi;
    } else if r > std::f32::consts::PI {
        r -= two_pi;
    }
    r
}

pub fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}
pub fn add(a: P2, b: P2) -> P2 {
    [a[0] + b[0], a[1] + b[1]]
}
pub fn scale(a: P2, s: f32) -> P2 {
    [a[0] * s, a[1] * s]
}
pub fn dot(a: P2, b: P2) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}
pub fn cross(a: P2, b: P2) -> f32 {
    a[0] * b[1] - a[1] * b[0]
}
pub fn norm(a: P2) -> f32 {
    dot(a, a).sqrt()
}
pub fn dist(a: P2, b: P2) -> f32 {
    norm(sub(a, b))
}
pub fn lerp(a: P2, b: P2, t: f32) -> P2 {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
}
/// Rotates `p` by `theta` (CCW) about the origin.
pub fn rotate(p: P2, theta: f32) -> P2 {
    let (s, c) = theta.dsin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1]]
}

/// Where a point projects onto a polyline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the foot point from the polyline start.
    pub s: f32,
    /// Signed lateral offset: positive to the left of the direction of travel.
    pub lateral: f32,
    /// Heading of the segment at the foot point.
    pub heading: f32,
    /// Foot point.
    pub foot: P2,
    /// Unsigned distance to the foot point.
    pub distance: f32,
    /// Index of the segment the foot lies on.
    pub segment: usize,
}

/// Cumulative arc length at each vertex (first entry 0).
pub fn arc_lengths(line: &[P2]) -> Vec<f32> {
    let mut out = Vec::with_capacity(line.len());
    let mut acc = 0.0;
    for (i, p) in line.iter().enumerate() {
        if i > 0 {
            acc += dist(line[i - 1], *p);
        }
        out.push(acc);
    }
    out
}

/// Total length of a polyline.
pub fn polyline_length(line: &[P2]) -> f32 {
    line.windows(2).map(|w| dist(w[0], w[1])).sum()
}

/// Projects `p` onto the closest point of `line` (≥ 2 vertices). Returns
/// `None` for a degenerate polyline.
pub fn project(line: &[P2], p: P2) -> Option<Projection> {
    if line.len() < 2 {
        return None;
    }
    let mut best: Option<Projection> = None;
    let mut s0 = 0.0;
    for (i, w) in line.windows(2).enumerate() {
        let d = sub(w[1], w[0]);
        let len2 = dot(d, d);
        let len = len2.sqrt();
        if len2 <= 1e-12 {
            continue;
        }
        let t = (dot(sub(p, w[0]), d) / len2).clamp(0.0, 1.0);
        let foot = lerp(w[0], w[1], t);
        let distance = dist(p, foot);
        if best.as_ref().is_none_or(|b| distance < b.distance) {
            let side = cross(d, sub(p, w[0]));
            best = Some(Projection {
                s: s0 + t * len,
                lateral: if side >= 0.0 { distance } else { -distance },
                heading: d[1].datan2(d[0]),
                foot,
                distance,
                segment: i,
            });
        }
        s0 += len;
    }
    best
}

/// Point and heading at arc length `s` along `line` (clamped to its ends; the
/// line is extended straight beyond them so callers can look ahead past the end).
pub fn point_at(line: &[P2], s: f32) -> Option<(P2, f32)> {
    if line.len() < 2 {
        return None;
    }
    let mut acc = 0.0;
    let n = line.len();
    for (i, w) in line.windows(2).enumerate() {
        let d = sub(w[1], w[0]);
        let len = norm(d);
        if len <= 1e-6 {
            continue;
        }
        let last = i == n - 2;
        if s <= acc + len || last {
            let t = if s < 0.0 && i == 0 {
                s / len
            } else {
                (s - acc) / len
            };
            let h = d[1].datan2(d[0]);
            return Some((add(w[0], scale(d, t)), h));
        }
        acc += len;
    }
    None
}

/// Resamples a polyline at a fixed spacing (keeps both ends).
pub fn resample(line: &[P2], spacing: f32) -> Vec<P2> {
    let total = polyline_length(line);
    if line.len() < 2 || total <= 0.0 || spacing <= 0.0 {
        return line.to_vec();
    }
    let n = (total / spacing).ceil().max(1.0) as usize;
    (0..=n)
        .filter_map(|k| point_at(line, total * k as f32 / n as f32).map(|(p, _)| p))
        .collect()
}

/// Offsets a polyline sideways by `d` (positive = left of travel).
pub fn offset_polyline(line: &[P2], d: f32) -> Vec<P2> {
    let n = line.len();
    (0..n)
        .map(|i| {
            let a = line[i.saturating_sub(1)];
            let b = line[(i + 1).min(n - 1)];
            let t = sub(b, a);
            let l = norm(t).max(1e-9);
            add(line[i], [-t[1] / l * d, t[0] / l * d])
        })
        .collect()
}

/// Even-odd point-in-polygon test (polygon as a vertex ring, not closed).
pub fn point_in_polygon(poly: &[P2], p: P2) -> bool {
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Axis-aligned bounds (min, max) of a point set.
pub fn bounds(points: &[P2]) -> (P2, P2) {
    let mut lo = [f32::INFINITY; 2];
    let mut hi = [f32::NEG_INFINITY; 2];
    for p in points {
        lo = [lo[0].min(p[0]), lo[1].min(p[1])];
        hi = [hi[0].max(p[0]), hi[1].max(p[1])];
    }
    (lo, hi)
}

/// An oriented box: centre, heading, length (along heading), width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    pub center: P2,
    pub heading: f32,
    pub length: f32,
    pub width: f32,
}

impl Obb {
    /// Corners in CCW order: front-left, rear-left, rear-right, front-right.
    pub fn corners(&self) -> [P2; 4] {
        let (s, c) = self.heading.dsin_cos();
        let f = [c * self.length / 2.0, s * self.length / 2.0];
        let l = [-s * self.width / 2.0, c * self.width / 2.0];
        let p = self.center;
        [
            add(add(p, f), l),
            add(sub(p, f), l),
            sub(sub(p, f), l),
            sub(add(p, f), l),
        ]
    }

    /// Separating-axis overlap test of two oriented boxes.
    pub fn intersects(&self, other: &Obb) -> bool {
        let a = self.corners();
        let b = other.corners();
        for axis_angle in [
            self.heading,
            self.heading + std::f32::consts::FRAC_PI_2,
            other.heading,
            other.heading + std::f32::consts::FRAC_PI_2,
        ] {
            let ax = [axis_angle.dcos(), axis_angle.dsin()];
            let (mut amin, mut amax) = (f32::INFINITY, f32::NEG_INFINITY);
            let (mut bmin, mut bmax) = (f32::INFINITY, f32::NEG_INFINITY);
            for p in &a {
                let v = dot(*p, ax);
                amin = amin.min(v);
                amax = amax.max(v);
            }
            for p in &b {
                let v = dot(*p, ax);
                bmin = bmin.min(v);
                bmax = bmax.max(v);
            }
            if amax < bmin || bmax < amin {
                return false;
            }
        }
        true
    }

    /// True when `p` lies inside the box.
    pub fn contains(&self, p: P2) -> bool {
        let local = rotate(sub(p, self.center), -self.heading);
        local[0].abs() <= self.length / 2.0 && local[1].abs() <= self.width / 2.0
    }
}

/// Ray–segment intersection: distance along the unit ray `dir` from `o` to
/// segment `a`–`b`, if they meet in front of the origin.
pub fn ray_segment(o: P2, dir: P2, a: P2, b: P2) -> Option<f32> {
    let e = sub(b, a);
    let den = cross(dir, e);
    if den.abs() < 1e-9 {
        return None;
    }
    let ao = sub(a, o);
    let t = cross(ao, e) / den;
    let u = cross(ao, dir) / den;
    if t >= 0.0 && (0.0..=1.0).contains(&u) {
        Some(t)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * std::f32::consts::PI) - std::f32::consts::PI).abs() < 1e-5);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-6);
        assert!((wrap_angle(7.0) - (7.0 - std::f32::consts::TAU)).abs() < 1e-5);
    }

    #[test]
    fn projection_signs_and_arc_length() {
        let line = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]];
        let p = project(&line, [5.0, 2.0]).unwrap();
        assert!((p.s - 5.0).abs() < 1e-5 && (p.lateral - 2.0).abs() < 1e-5);
        let q = project(&line, [12.0, 5.0]).unwrap();
        assert!((q.s - 15.0).abs() < 1e-5 && (q.lateral + 2.0).abs() < 1e-5);
        assert!((q.heading - std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        let (pt, h) = point_at(&line, 15.0).unwrap();
        assert!(dist(pt, [10.0, 5.0]) < 1e-5 && (h - std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        let (beyond, _) = point_at(&line, 22.0).unwrap();
        assert!(dist(beyond, [10.0, 12.0]) < 1e-4);
        assert!(project(&line[..1], [0.0, 0.0]).is_none());
    }

    #[test]
    fn polygons_and_boxes() {
        let sq = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
        assert!(point_in_polygon(&sq, [2.0, 2.0]));
        assert!(!point_in_polygon(&sq, [5.0, 2.0]));
        let a = Obb {
            center: [0.0, 0.0],
            heading: 0.0,
            length: 4.0,
            width: 2.0,
        };
        let b = Obb {
            center: [3.9, 0.0],
            heading: 0.3,
            length: 4.0,
            width: 2.0,
        };
        let c = Obb {
            center: [0.0, 3.0],
            heading: 0.0,
            length: 4.0,
            width: 2.0,
        };
        assert!(a.intersects(&b) && b.intersects(&a));
        assert!(!a.intersects(&c));
        assert!(a.contains([1.9, 0.9]) && !a.contains([2.1, 0.0]));
        let corners = a.corners();
        assert_eq!(corners[0], [2.0, 1.0]);
    }

    #[test]
    fn ray_hits_segment() {
        let t = ray_segment([0.0, 0.0], [1.0, 0.0], [5.0, -1.0], [5.0, 1.0]).unwrap();
        assert!((t - 5.0).abs() < 1e-6);
        assert!(ray_segment([0.0, 0.0], [-1.0, 0.0], [5.0, -1.0], [5.0, 1.0]).is_none());
    }

    #[test]
    fn offset_and_resample() {
        let line = [[0.0, 0.0], [10.0, 0.0]];
        let left = offset_polyline(&line, 1.5);
        assert!(dist(left[0], [0.0, 1.5]) < 1e-6 && dist(left[1], [10.0, 1.5]) < 1e-6);
        let r = resample(&line, 2.5);
        assert_eq!(r.len(), 5);
        assert!(dist(r[2], [5.0, 0.0]) < 1e-5);
    }
}
