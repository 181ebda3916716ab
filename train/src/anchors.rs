//! Planning anchors: deterministic k-means over the flattened (x, y) of the
//! training set's expert trajectories (DiffusionDrive clusters the 8 × 2
//! future points the same way).
//!
//! Reproducibility: k-means++ seeding from a seeded ChaCha8 stream, f64
//! accumulation in point order, ties broken towards the lower index, empty
//! clusters re-seeded with the point farthest from its centre, and the final
//! clusters sorted by their last point (x, then y), so the same input gives
//! the same bytes on any machine and thread count.

use crate::fmath::DetMath;
use diffrefiner::config::{NUM_ANCHORS, TRAJ_POSES};
use diffrefiner::types::Trajectory;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Lloyd iteration cap (the training sets converge well before).
pub const MAX_ITERS: usize = 300;

/// [NUM_ANCHORS][TRAJ_POSES][(x, y)] in metres, ego frame.
pub type Anchors = [[[f32; 2]; TRAJ_POSES]; NUM_ANCHORS];

fn dist2(a: &[f32], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &c)| {
            let d = x as f64 - c;
            d * d
        })
        .sum()
}

/// Index of the centre nearest to `p` and its squared distance (ties → lower index).
fn nearest(p: &[f32], centres: &[Vec<f64>]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (c, centre) in centres.iter().enumerate() {
        let d = dist2(p, centre);
        if d < best.1 {
            best = (c, d);
        }
    }
    best
}

/// k-means of `points` (each of length `dim`, flattened) into `k` clusters.
/// Returns the `k` centres (flattened, `k * dim`) in Lloyd order (unsorted).
/// Needs at least `k` points.
pub fn kmeans(points: &[f32], dim: usize, k: usize, seed: u64, max_iters: usize) -> Vec<f32> {
    assert!(dim > 0 && points.len().is_multiple_of(dim), "ragged points");
    let n = points.len() / dim;
    assert!(
        k > 0 && n >= k,
        "k-means needs at least k = {k} points, got {n}"
    );
    let pt = |i: usize| &points[i * dim..(i + 1) * dim];
    let as_f64 = |p: &[f32]| p.iter().map(|&v| v as f64).collect::<Vec<f64>>();

    // k-means++: the first centre uniformly, each next one with probability ∝ D².
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centres = vec![as_f64(pt(rng.gen_range(0..n)))];
    let mut d2: Vec<f64> = (0..n).map(|i| dist2(pt(i), &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = d2.iter().sum();
        let pick = if total > 0.0 {
            let u = rng.gen::<f64>() * total;
            let mut acc = 0.0;
            // The last point with positive weight absorbs rounding at the top end.
            let mut pick = d2.iter().rposition(|&d| d > 0.0).unwrap_or(0);
            for (i, &d) in d2.iter().enumerate() {
                acc += d;
                if d > 0.0 && u < acc {
                    pick = i;
                    break;
                }
            }
            pick
        } else {
            // Fewer distinct points than k: duplicate centres, resolved below.
            0
        };
        centres.push(as_f64(pt(pick)));
        let c = centres.len() - 1;
        for (i, d) in d2.iter_mut().enumerate() {
            *d = d.min(dist2(pt(i), &centres[c]));
        }
    }

    // Lloyd iterations until the assignment is stable.
    let mut assign = vec![usize::MAX; n];
    for _ in 0..max_iters {
        let mut changed = false;
        let mut dists = vec![0f64; n];
        for (i, a) in assign.iter_mut().enumerate() {
            let (c, d) = nearest(pt(i), &centres);
            if *a != c {
                *a = c;
                changed = true;
            }
            dists[i] = d;
        }
        let mut counts = vec![0usize; k];
        for &c in &assign {
            counts[c] += 1;
        }
        // An empty cluster takes over the worst-fitted point (farthest first,
        // ties → lower index); the next assignment pass then settles it.
        let mut reseeded = false;
        if counts.contains(&0) {
            let mut worst: Vec<usize> = (0..n).collect();
            worst.sort_by(|&a, &b| dists[b].total_cmp(&dists[a]).then(a.cmp(&b)));
            let mut next = worst.into_iter();
            for c in 0..k {
                if counts[c] == 0 {
                    if let Some(i) = next.find(|&i| counts[assign[i]] > 1) {
                        counts[assign[i]] -= 1;
                        assign[i] = c;
                        counts[c] = 1;
                        reseeded = true;
                    }
                }
            }
        }
        let mut sums = vec![vec![0f64; dim]; k];
        for (i, &c) in assign.iter().enumerate() {
            for (s, &v) in sums[c].iter_mut().zip(pt(i)) {
                *s += v as f64;
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                centres[c] = sums[c].iter().map(|s| s / counts[c] as f64).collect();
            }
        }
        if !changed && !reseeded {
            break;
        }
    }
    centres.iter().flatten().map(|&v| v as f32).collect()
}

/// The planning anchors of a training set: k-means (k = `NUM_ANCHORS`) of the
/// experts' 8 × (x, y), sorted by the last pose's x, then y (canonical order).
pub fn from_trajectories(trajs: &[Trajectory], seed: u64) -> Anchors {
    let points: Vec<f32> = trajs
        .iter()
        .flat_map(|t| t.poses.iter().flat_map(|p| [p.x, p.y]))
        .collect();
    let flat = kmeans(&points, TRAJ_POSES * 2, NUM_ANCHORS, seed, MAX_ITERS);
    let mut out = [[[0f32; 2]; TRAJ_POSES]; NUM_ANCHORS];
    for (a, c) in out.iter_mut().zip(flat.chunks_exact(TRAJ_POSES * 2)) {
        for (p, xy) in a.iter_mut().zip(c.chunks_exact(2)) {
            *p = [xy[0], xy[1]];
        }
    }
    ensure_stationary(&mut out);
    out.sort_by(|a, b| {
        let (la, lb) = (a[TRAJ_POSES - 1], b[TRAJ_POSES - 1]);
        la[0]
            .total_cmp(&lb[0])
            .then(la[1].total_cmp(&lb[1]))
            .then_with(|| {
                a.as_flattened()
                    .iter()
                    .map(|v| v.to_bits())
                    .cmp(b.as_flattened().iter().map(|v| v.to_bits()))
            })
    });
    out
}

/// The anchors as a [20, 8, 2] tensor (the model's `anchors` input).
/// Farthest an anchor may travel in the horizon and still count as "stay
/// stopped" (issue 16: in queues the expert waits the full 4 s).
pub const STATIONARY_M: f32 = 1.0;

/// Largest distance from the origin over an anchor's poses.
pub fn reach(a: &[[f32; 2]; TRAJ_POSES]) -> f32 {
    a.iter().map(|p| p[0].dhypot(p[1])).fold(0.0, f32::max)
}

/// Guarantees a (near-)stationary anchor: k-means of a set where waiting
/// is a minority can spread the stopped experts over slow clusters, and a
/// proposal decoder without a "stay" mode cannot plan one. If no anchor
/// stays within [`STATIONARY_M`], the one closest to it becomes the
/// standstill (all poses at the origin).
pub fn ensure_stationary(anchors: &mut Anchors) {
    if anchors.iter().any(|a| reach(a) <= STATIONARY_M) {
        return;
    }
    // The first of the slowest on ties.
    let mut slowest = 0;
    for (i, a) in anchors.iter().enumerate() {
        if reach(a) < reach(&anchors[slowest]) {
            slowest = i;
        }
    }
    anchors[slowest] = [[0.0; 2]; TRAJ_POSES];
}

pub fn to_tensor(
    a: &Anchors,
    dev: &candle_core::Device,
) -> candle_core::Result<candle_core::Tensor> {
    candle_core::Tensor::from_vec(
        a.as_flattened().as_flattened().to_vec(),
        (NUM_ANCHORS, TRAJ_POSES, 2),
        dev,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{self, Split};
    use rayon::prelude::*;

    #[test]
    fn recovers_separated_clusters() {
        // Three blobs in 4-D around far-apart centres, offsets symmetric so
        // each blob's mean is exactly its centre.
        let centres = [[0f32, 0., 0., 0.], [100., 0., 50., 0.], [0., -80., 0., 40.]];
        let offs = [
            [1f32, 0., 0., 0.],
            [-1., 0., 0., 0.],
            [0., 2., 0., -1.],
            [0., -2., 0., 1.],
        ];
        let mut pts = Vec::new();
        // Interleave the blobs so cluster membership is not the input order.
        for o in &offs {
            for c in &centres {
                pts.extend(c.iter().zip(o).map(|(a, b)| a + b));
            }
        }
        for seed in 0..5 {
            let got = kmeans(&pts, 4, 3, seed, MAX_ITERS);
            let mut got: Vec<Vec<f32>> = got.chunks(4).map(|c| c.to_vec()).collect();
            got.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
            let mut want: Vec<Vec<f32>> = centres.iter().map(|c| c.to_vec()).collect();
            want.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
            assert_eq!(got, want, "seed {seed}");
        }
    }

    #[test]
    fn a_standstill_anchor_replaces_the_slowest_when_none_stays() {
        let mut a = [[[0f32; 2]; TRAJ_POSES]; NUM_ANCHORS];
        for (i, t) in a.iter_mut().enumerate() {
            for (k, p) in t.iter_mut().enumerate() {
                *p = [(k + 1) as f32 * (1.0 + i as f32), 0.0];
            }
        }
        let before = a;
        ensure_stationary(&mut a);
        assert_eq!(a[0], [[0.0; 2]; TRAJ_POSES]);
        assert_eq!(a[1..], before[1..]);
        // Already one that stays: untouched.
        let mut b = before;
        b[5] = [[0.3, 0.0]; TRAJ_POSES];
        let kept = b;
        ensure_stationary(&mut b);
        assert_eq!(b, kept);
    }

    #[test]
    fn empty_clusters_and_duplicates_still_give_k_centres() {
        // Only two distinct points for k = 3: every centre is one of them.
        let pts = [0f32, 0., 0., 0., 0., 0., 5., 5., 5., 5.];
        let c = kmeans(&pts, 2, 3, 1, MAX_ITERS);
        assert_eq!(c.len(), 6);
        for xy in c.chunks(2) {
            assert!(xy == [0., 0.] || xy == [5., 5.], "{xy:?}");
        }
        assert!(c.chunks(2).any(|xy| xy == [5., 5.]));
        assert!(c.chunks(2).any(|xy| xy == [0., 0.]));
    }

    #[test]
    fn training_anchors_cover_the_manoeuvres() {
        let trajs: Vec<Trajectory> = (0..2000u64)
            .into_par_iter()
            .map(|i| world::generate(Split::Train, 0, i).expert)
            .collect();
        let a = from_trajectories(&trajs, 7);
        // Same input → same bytes.
        assert_eq!(a, from_trajectories(&trajs, 7));
        let last: Vec<[f32; 2]> = a.iter().map(|t| t[TRAJ_POSES - 1]).collect();
        println!("anchor end points: {last:?}");
        assert!(last.iter().any(|p| p[1] > 5.0), "no left turn anchor");
        assert!(last.iter().any(|p| p[1] < -5.0), "no right turn anchor");
        assert!(last.iter().any(|p| p[0] < 10.0), "no stop-like anchor");
        assert!(
            a.iter().any(|t| reach(t) <= STATIONARY_M),
            "no stationary anchor"
        );
        assert!(
            last.iter().any(|p| p[0] > 30.0 && p[1].abs() < 3.0),
            "no straight anchor"
        );
        // Canonical order and all distinct.
        assert!(last.windows(2).all(|w| w[0][0] <= w[1][0]));
        for i in 0..NUM_ANCHORS {
            for j in 0..i {
                assert_ne!(a[i], a[j]);
            }
        }
        // Every anchor is a real cluster: at least one expert is closest to it.
        let mut used = [false; NUM_ANCHORS];
        for t in &trajs {
            let p: Vec<f32> = t.poses.iter().flat_map(|p| [p.x, p.y]).collect();
            let cs: Vec<Vec<f64>> = a
                .iter()
                .map(|c| c.as_flattened().iter().map(|&v| v as f64).collect())
                .collect();
            used[nearest(&p, &cs).0] = true;
        }
        assert!(used.iter().all(|&u| u));
    }
}
