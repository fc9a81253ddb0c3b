//! A static 3-D k-d tree for exact nearest-neighbour queries over point clouds (Chamfer distance).
//!
//! Built once by recursive median splits along the widest axis of each node's bounding box; the
//! tree is implicit (node = index range, split point at its middle), so it is a permuted copy of
//! the points plus one axis byte per point. Queries descend towards the query point first and
//! visit the far side only when the splitting plane is closer than the best distance so far.
//! Exact (not approximate): tested against brute force.

/// Ranges this small are scanned linearly.
const LEAF: usize = 8;

pub struct KdTree {
    points: Vec<[f64; 3]>,
    /// Original index of each stored point.
    index: Vec<usize>,
    /// Split axis of the node whose middle is at this position.
    axis: Vec<u8>,
}

impl KdTree {
    pub fn new(points: &[[f64; 3]]) -> Self {
        let mut items: Vec<(usize, [f64; 3])> = points.iter().copied().enumerate().collect();
        let mut axis = vec![0u8; points.len()];
        build(&mut items, &mut axis, 0);
        KdTree {
            index: items.iter().map(|p| p.0).collect(),
            points: items.into_iter().map(|p| p.1).collect(),
            axis,
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest stored point to `q`: (its index in the input, squared distance).
    /// `None` for an empty tree.
    pub fn nearest(&self, q: [f64; 3]) -> Option<(usize, f64)> {
        if self.points.is_empty() {
            return None;
        }
        let mut best = (usize::MAX, f64::INFINITY);
        self.search(0, self.points.len(), q, &mut best);
        Some((self.index[best.0], best.1))
    }

    fn search(&self, lo: usize, hi: usize, q: [f64; 3], best: &mut (usize, f64)) {
        if hi - lo <= LEAF {
            for i in lo..hi {
                let d = dist2(self.points[i], q);
                if d < best.1 {
                    *best = (i, d);
                }
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let a = self.axis[mid] as usize;
        let p = self.points[mid];
        let d = dist2(p, q);
        if d < best.1 {
            *best = (mid, d);
        }
        let delta = q[a] - p[a];
        let (near, far) = if delta < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(near.0, near.1, q, best);
        if delta * delta < best.1 {
            self.search(far.0, far.1, q, best);
        }
    }
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

fn build(items: &mut [(usize, [f64; 3])], axis: &mut [u8], offset: usize) {
    let n = items.len();
    if n <= LEAF {
        return;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (_, p) in items.iter() {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let a = (0..3)
        .max_by(|&i, &j| (hi[i] - lo[i]).total_cmp(&(hi[j] - lo[j])))
        .unwrap_or(0);
    let mid = n / 2;
    items.select_nth_unstable_by(mid, |p, q| p.1[a].total_cmp(&q.1[a]));
    axis[offset + mid] = a as u8;
    let (left, right) = items.split_at_mut(mid);
    build(left, axis, offset);
    build(&mut right[1..], axis, offset + mid + 1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::rng::{RngExt, stream};

    #[test]
    fn nearest_matches_brute_force() {
        let mut rng = stream(1, "kdtree");
        for n in [1usize, 2, 7, 9, 100, 2000] {
            let pts: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    // clustered and duplicated points as well as uniform ones
                    if i % 5 == 0 {
                        [0.5, 0.5, (i % 3) as f64]
                    } else {
                        [rng.random(), rng.random::<f64>() * 0.1, rng.random()]
                    }
                })
                .collect();
            let tree = KdTree::new(&pts);
            for _ in 0..300 {
                let q = [
                    rng.random::<f64>() * 1.4 - 0.2,
                    rng.random::<f64>(),
                    rng.random::<f64>() * 1.4 - 0.2,
                ];
                let (i, d) = tree.nearest(q).unwrap();
                let brute = pts
                    .iter()
                    .map(|&p| dist2(p, q))
                    .fold(f64::INFINITY, f64::min);
                assert_eq!(d, brute, "n {n}");
                assert_eq!(dist2(pts[i], q), d);
            }
        }
        assert!(KdTree::new(&[]).nearest([0.0; 3]).is_none());
    }
}
