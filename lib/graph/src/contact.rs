//! Contact edges: the object-surface ↔ gripper node pairs closer than a radius ε, found with a
//! uniform grid over one side instead of testing all pairs.
//!
//! The predicate is strict, `|x_o − x_g| < ε` (the paper's "closer than ε"; the authors' code uses
//! `<` on distances in float64), evaluated on squared distances in f64.
//!
//! Cost: building a [`PointGrid`] is O(n + cells) (a counting sort into a dense grid over the
//! points' bounding box); a query visits the cells overlapping its ball (with cells of side ε,
//! at most 3 × 3 runs of 3 cells) and returns at once when the ball misses the box, so the
//! contacts of m gripper points cost O(m · points per ball).

use nalgebra::{Point3, Vector3};

/// Most cells a grid allocates (its cell size grows beyond the one asked for to stay under).
const MAX_CELLS: usize = 1 << 22;

/// Points bucketed into the cubic cells of a dense grid over their bounding box, for radius
/// queries. Cells are stored x-major, z fastest, so the cells of one (x, y) column that a ball
/// overlaps are one contiguous run of points.
#[derive(Debug, Clone)]
pub struct PointGrid {
    cell: f64,
    origin: Vector3<f64>,
    dims: [usize; 3],
    points: Vec<Point3<f64>>,
    /// Point indices sorted by cell; the points of cell c are `order[start[c]..start[c + 1]]`.
    order: Vec<u32>,
    start: Vec<u32>,
}

impl PointGrid {
    /// Buckets `points` into cells of side `cell` (m, > 0; the query radius is a good choice;
    /// it is enlarged when the bounding box would need more than 4M cells).
    /// Non-finite points are left out (they are never within any radius).
    pub fn new(points: &[Point3<f64>], cell: f64) -> Self {
        assert!(
            cell > 0.0 && cell.is_finite(),
            "grid cell size must be positive, got {cell}"
        );
        let finite: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| points[i as usize].coords.iter().all(|c| c.is_finite()))
            .collect();
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for &i in &finite {
            lo = lo.inf(&points[i as usize].coords);
            hi = hi.sup(&points[i as usize].coords);
        }
        if finite.is_empty() {
            (lo, hi) = (Vector3::zeros(), Vector3::zeros());
        }
        let extent = hi - lo;
        let mut cell = cell;
        let count = |cell: f64| extent.map(|e| (e / cell).floor() as usize + 1);
        while count(cell).iter().product::<usize>() > MAX_CELLS {
            cell *= 1.25;
        }
        let n = count(cell);
        let dims = [n.x, n.y, n.z];
        let mut grid = PointGrid {
            cell,
            origin: lo,
            dims,
            points: points.to_vec(),
            order: Vec::new(),
            start: Vec::new(),
        };
        let cells: Vec<usize> = finite
            .iter()
            .map(|&i| grid.cell_of(&points[i as usize]))
            .collect();
        // counting sort by cell
        let mut start = vec![0u32; dims.iter().product::<usize>() + 1];
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 1..start.len() {
            start[c] += start[c - 1];
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; finite.len()];
        for (&i, &c) in finite.iter().zip(&cells) {
            order[fill[c] as usize] = i;
            fill[c] += 1;
        }
        grid.order = order;
        grid.start = start;
        grid
    }

    fn coord(&self, x: f64, k: usize) -> i64 {
        ((x - self.origin[k]) / self.cell).floor() as i64
    }

    fn cell_of(&self, p: &Point3<f64>) -> usize {
        let c: [usize; 3] =
            std::array::from_fn(|k| (self.coord(p[k], k).max(0) as usize).min(self.dims[k] - 1));
        (c[0] * self.dims[1] + c[1]) * self.dims[2] + c[2]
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
        if self.order.is_empty()
            || radius.is_nan()
            || radius <= 0.0
            || !q.coords.iter().all(|c| c.is_finite())
        {
            return;
        }
        let r2 = radius * radius;
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for k in 0..3 {
            let (a, b) = (self.coord(q[k] - radius, k), self.coord(q[k] + radius, k));
            if b < 0 || a >= self.dims[k] as i64 {
                return; // the ball misses the bounding box
            }
            lo[k] = a.max(0) as usize;
            hi[k] = (b as usize).min(self.dims[k] - 1);
        }
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                let column = (x * self.dims[1] + y) * self.dims[2];
                let run =
                    self.start[column + lo[2]] as usize..self.start[column + hi[2] + 1] as usize;
                for &i in &self.order[run] {
                    let d2 = (self.points[i as usize] - q).norm_squared();
                    if d2 < r2 {
                        f(i as usize, d2);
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
    if a.is_empty() || b.is_empty() || radius.is_nan() || radius <= 0.0 || !radius.is_finite() {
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
            .map(|_| {
                Point3::new(
                    rng.random_range(-half..half),
                    rng.random_range(-half..half),
                    rng.random_range(-half..half),
                )
            })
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
            assert_eq!(
                pairs_within(&PointGrid::new(&a, 0.0037), &b, r),
                got,
                "radius {r}, other cells"
            );
        }
        assert!(!contact_edges(&a, &b, 0.005).is_empty());
    }

    #[test]
    fn the_boundary_is_exclusive_and_negative_coordinates_bucket_correctly() {
        // exactly at the radius: not a contact; just inside: a contact (also across cell borders at 0)
        let a = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(-0.001, -0.001, -0.001),
        ];
        let b = [
            Point3::new(0.005, 0.0, 0.0),
            Point3::new(0.0, 0.0, -0.004999),
        ];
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
