//! Contact edges: the object-surface ↔ gripper node pairs closer than a radius ε, found with a
//! uniform grid over one side instead of testing all pairs.
//!
//! The predicate is strict, `|x_o − x_g| < ε` (the paper's "closer than ε"; the authors' code uses
//! `<` on distances in float64), evaluated on squared distances in f64.
//!
//! Cost: building a [`PointGrid`] is O(n log n) (one sort of cell keys); a query visits the
//! cells overlapping its ball, so all contacts of m gripper points cost O(m · points per cell ·
//! cells per ball) — with the cell size equal to ε, 27 cells per query.

use std::collections::HashMap;

use nalgebra::Point3;

/// Points bucketed into cubic cells of side `cell`, for radius queries.
#[derive(Debug, Clone)]
pub struct PointGrid {
    cell: f64,
    points: Vec<Point3<f64>>,
    /// Point indices sorted by cell; `cells` maps a cell to its range in `order`.
    order: Vec<u32>,
    cells: HashMap<[i64; 3], (u32, u32)>,
}

impl PointGrid {
    /// Buckets `points` into cells of side `cell` (m, > 0; the query radius is a good choice).
    /// Non-finite points are left out (they are never within any radius).
    pub fn new(points: &[Point3<f64>], cell: f64) -> Self {
        assert!(cell > 0.0 && cell.is_finite(), "grid cell size must be positive, got {cell}");
        let key = |p: &Point3<f64>| [(p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64];
        let mut keyed: Vec<([i64; 3], u32)> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.coords.iter().all(|c| c.is_finite()))
            .map(|(i, p)| (key(p), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut cells = HashMap::new();
        let mut start = 0usize;
        for k in 1..=keyed.len() {
            if k == keyed.len() || keyed[k].0 != keyed[start].0 {
                cells.insert(keyed[start].0, (start as u32, k as u32));
                start = k;
            }
        }
        PointGrid { cell, points: points.to_vec(), order: keyed.into_iter().map(|(_, i)| i).collect(), cells }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The cell size (m).
    pub fn cell(&self) -> f64 {
        self.cell
    }

    /// Calls `f(index, squared distance)` for every point strictly closer than `radius` to `q`,
    /// in no particular order. Any radius works; the cost is lowest when it is about the cell size.
    pub fn for_each_within(&self, q: &Point3<f64>, radius: f64, mut f: impl FnMut(usize, f64)) {
        if !(radius > 0.0) || !q.coords.iter().all(|c| c.is_finite()) {
            return;
        }
        let r2 = radius * radius;
        let mut visit = |range: (u32, u32)| {
            for &i in &self.order[range.0 as usize..range.1 as usize] {
                let d2 = (self.points[i as usize] - q).norm_squared();
                if d2 < r2 {
                    f(i as usize, d2);
                }
            }
        };
        let lo: Vec<i64> = (0..3).map(|k| ((q[k] - radius) / self.cell).floor() as i64).collect();
        let hi: Vec<i64> = (0..3).map(|k| ((q[k] + radius) / self.cell).floor() as i64).collect();
        let span: i128 = (0..3).map(|k| (hi[k] - lo[k] + 1) as i128).product();
        if span > self.cells.len() as i128 {
            // a ball much larger than the cells: scanning the occupied cells is cheaper
            for &range in self.cells.values() {
                visit(range);
            }
            return;
        }
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    if let Some(&range) = self.cells.get(&[x, y, z]) {
                        visit(range);
                    }
                }
            }
        }
    }

    /// The indices of the points strictly closer than `radius` to `q`, ascending.
    pub fn within(&self, q: &Point3<f64>, radius: f64) -> Vec<usize> {
        let mut out = Vec::new();
        self.for_each_within(q, radius, |i, _| out.push(i));
        out.sort_unstable();
        out
    }
}

/// All pairs `[i, j]` with `|a[i] − b[j]| < radius`, sorted by `(i, j)`: `i` indexes `a` (the
/// object's surface points), `j` indexes `b` (the gripper points). The grid is built over `a`
/// with cells of side `radius`.
pub fn contact_edges(a: &[Point3<f64>], b: &[Point3<f64>], radius: f64) -> Vec<[u32; 2]> {
    if a.is_empty() || b.is_empty() || !(radius > 0.0) || !radius.is_finite() {
        return Vec::new();
    }
    pairs_within(&PointGrid::new(a, radius), b, radius)
}

/// All pairs `[i, j]` with `|grid point i − b[j]| < radius`, sorted by `(i, j)`.
pub fn pairs_within(grid: &PointGrid, b: &[Point3<f64>], radius: f64) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for (j, q) in b.iter().enumerate() {
        grid.for_each_within(q, radius, |i, _| out.push([i as u32, j as u32]));
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::rng::{RngExt, stream};

    fn brute(a: &[Point3<f64>], b: &[Point3<f64>], r: f64) -> Vec<[u32; 2]> {
        let mut out = Vec::new();
        for (i, p) in a.iter().enumerate() {
            for (j, q) in b.iter().enumerate() {
                if (p - q).norm_squared() < r * r {
                    out.push([i as u32, j as u32]);
                }
            }
        }
        out
    }

    fn cloud(seed: u64, n: usize, half: f64) -> Vec<Point3<f64>> {
        let mut rng = stream(seed, "cloud");
        (0..n)
            .map(|_| Point3::new(rng.random_range(-half..half), rng.random_range(-half..half), rng.random_range(-half..half)))
            .collect()
    }

    #[test]
    fn grid_matches_brute_force_at_every_radius() {
        let a = cloud(1, 700, 0.03);
        let b = cloud(2, 500, 0.03);
        for r in [1e-4, 0.002, 0.005, 0.011, 0.2] {
            let got = contact_edges(&a, &b, r);
            assert_eq!(got, brute(&a, &b, r), "radius {r}");
            // a grid with a cell size unrelated to the radius gives the same pairs
            assert_eq!(pairs_within(&PointGrid::new(&a, 0.0037), &b, r), got, "radius {r}, other cells");
        }
        assert!(!contact_edges(&a, &b, 0.005).is_empty());
    }

    #[test]
    fn the_boundary_is_exclusive_and_negative_coordinates_bucket_correctly() {
        // exactly at the radius: not a contact; just inside: a contact (also across cell borders at 0)
        let a = [Point3::new(0.0, 0.0, 0.0), Point3::new(-0.001, -0.001, -0.001)];
        let b = [Point3::new(0.005, 0.0, 0.0), Point3::new(0.0, 0.0, -0.004999)];
        assert_eq!(contact_edges(&a, &b, 0.005), brute(&a, &b, 0.005));
        assert_eq!(contact_edges(&a, &b, 0.005), vec![[0, 1], [1, 1]]);
    }

    #[test]
    fn empty_and_degenerate_inputs_give_no_pairs() {
        let a = cloud(3, 10, 0.01);
        assert!(contact_edges(&a, &[], 0.005).is_empty());
        assert!(contact_edges(&[], &a, 0.005).is_empty());
        assert!(contact_edges(&a, &a, 0.0).is_empty());
        let nan = [Point3::new(f64::NAN, 0.0, 0.0)];
        assert!(contact_edges(&a, &nan, 0.005).is_empty());
        assert!(contact_edges(&nan, &a, 0.005).is_empty());
    }
}
