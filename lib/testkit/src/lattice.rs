//! The Kuhn lattice: an `nx × ny × nz`-node grid, vertex `(i, j, k)` at index
//! `(i · ny + j) · nz + k`, each cell split into the 6 tets of the monotone paths from its corner
//! 000 to its corner 111 (conforming across cells), every tet positively oriented.

use defgrasp_core::schema::objects::ObjectRow;
use nalgebra::Vector3;

/// The index of grid vertex `(i, j, k)` of an `n`-node grid.
pub fn grid_index(n: [usize; 3], i: usize, j: usize, k: usize) -> u32 {
    ((i * n[1] + j) * n[2] + k) as u32
}

/// The tets of an `n`-node grid (6 per cell; orientation as the grid's vertices make it, see
/// [`object_from_tets`]).
pub fn grid_tets(n: [usize; 3]) -> Vec<[u32; 4]> {
    assert!(
        n.iter().all(|&m| m >= 2),
        "a lattice needs at least 2 nodes per axis"
    );
    const PERMS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut tets = Vec::with_capacity(6 * (n[0] - 1) * (n[1] - 1) * (n[2] - 1));
    for i in 0..n[0] - 1 {
        for j in 0..n[1] - 1 {
            for k in 0..n[2] - 1 {
                for p in PERMS {
                    let mut at = [i, j, k];
                    let mut t = [grid_index(n, i, j, k); 4];
                    for (s, &axis) in p.iter().enumerate() {
                        at[axis] += 1;
                        t[s + 1] = grid_index(n, at[0], at[1], at[2]);
                    }
                    tets.push(t);
                }
            }
        }
    }
    tets
}

/// The signed volume of tet `t` (m³; positive when `t[1..]` turn right-handed about `t[0]`).
pub fn signed_volume(v: &[[f64; 3]], t: &[u32; 4]) -> f64 {
    let p = |i: usize| Vector3::from(v[t[i] as usize]);
    (p(1) - p(0)).dot(&(p(2) - p(0)).cross(&(p(3) - p(0)))) / 6.0
}

/// An `objects` row from vertices and tets: tets re-oriented to positive volume, the outward
/// boundary triangles, the surface flags and the volume; quality fields at zero, `params` `{}`.
pub fn object_from_tets(
    id: &str,
    category: &str,
    vertices: Vec<[f64; 3]>,
    mut tets: Vec<[u32; 4]>,
) -> ObjectRow {
    let mut volume = 0.0;
    for t in tets.iter_mut() {
        let v = signed_volume(&vertices, t);
        if v < 0.0 {
            t.swap(2, 3);
        }
        volume += v.abs();
    }
    let surface_faces = defgrasp_geom::quality::boundary_faces(&tets);
    let mut is_surface = vec![false; vertices.len()];
    for f in &surface_faces {
        for &v in f {
            is_surface[v as usize] = true;
        }
    }
    ObjectRow {
        object_id: id.into(),
        category: category.into(),
        params: "{}".into(),
        vertices,
        tets,
        surface_faces,
        is_surface,
        volume,
        min_dihedral_deg: 0.0,
        max_dihedral_deg: 0.0,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: 0.0,
    }
}

/// The box `[−l/2, l/2]` per axis (m) with `n` nodes per axis, category `cuboid`, its size in
/// `params`, the lattice's dihedral angles (45°–90°) and smallest spacing.
pub fn box_object(id: &str, l: [f64; 3], n: [usize; 3]) -> ObjectRow {
    let mut v = Vec::with_capacity(n[0] * n[1] * n[2]);
    let c = |a: usize, m: usize, len: f64| len * (a as f64 / (m - 1) as f64 - 0.5);
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                v.push([c(i, n[0], l[0]), c(j, n[1], l[1]), c(k, n[2], l[2])]);
            }
        }
    }
    let mut obj = object_from_tets(id, "cuboid", v, grid_tets(n));
    obj.params = format!("{{\"size\":[{},{},{}]}}", l[0], l[1], l[2]);
    obj.min_dihedral_deg = 45.0;
    obj.max_dihedral_deg = 90.0;
    obj.edge_length = (0..3)
        .map(|a| l[a] / (n[a] - 1) as f64)
        .fold(f64::INFINITY, f64::min);
    obj
}

/// A cube of `n³` nodes with spacing `h` (m), centred at the origin.
pub fn cube_object(id: &str, n: usize, h: f64) -> ObjectRow {
    let side = (n - 1) as f64 * h;
    box_object(id, [side; 3], [n; 3])
}

/// A ball of radius `r` (m) mapped from an `n³`-node cube grid. `grading` ∈ [0, 1) clusters the
/// grid towards the poles ±y (0 = uniform): the cube coordinate t ∈ [−1, 1] along x and z is
/// mapped by t ↦ (1−g) t + g t³ and along y by t ↦ sign(t)(1 − ((1−g)(1−|t|) + g(1−|t|)³)).
pub fn ball_object(r: f64, n: usize, grading: f64) -> ObjectRow {
    ball_grid(r, n, grading, false)
}

/// The quarter `x ≥ 0, z ≥ 0` of [`ball_object`] (`n` odd), for problems symmetric about both cut
/// planes (loads along y): with rollers on the cut planes it carries a quarter of the full ball's
/// load, at the full ball's resolution for a quarter of its degrees of freedom.
pub fn ball_quarter_object(r: f64, n: usize, grading: f64) -> ObjectRow {
    assert!(n % 2 == 1, "the cut planes must be grid planes");
    ball_grid(r, n, grading, true)
}

fn ball_grid(r: f64, n: usize, grading: f64, quarter: bool) -> ObjectRow {
    assert!(n >= 3);
    let g = grading;
    let across = |t: f64| (1.0 - g) * t + g * t * t * t;
    let towards_poles = |t: f64| {
        let s = 1.0 - t.abs();
        t.signum() * (1.0 - ((1.0 - g) * s + g * s * s * s))
    };
    let lo = if quarter { (n - 1) / 2 } else { 0 };
    let m = n - lo;
    let mut v = Vec::with_capacity(m * n * m);
    for i in lo..n {
        for j in 0..n {
            for k in lo..n {
                let c = |a: usize| 2.0 * a as f64 / (n - 1) as f64 - 1.0;
                let (x, y, z) = (across(c(i)), towards_poles(c(j)), across(c(k)));
                // cube → ball (maps each cube face onto the sphere)
                let (x2, y2, z2) = (x * x, y * y, z * z);
                let px = x * (1.0 - y2 / 2.0 - z2 / 2.0 + y2 * z2 / 3.0).sqrt();
                let py = y * (1.0 - z2 / 2.0 - x2 / 2.0 + z2 * x2 / 3.0).sqrt();
                let pz = z * (1.0 - x2 / 2.0 - y2 / 2.0 + x2 * y2 / 3.0).sqrt();
                v.push([r * px, r * py, r * pz]);
            }
        }
    }
    let name = if quarter { "ball-quarter" } else { "ball" };
    let mut obj = object_from_tets(&format!("{name}-{n}"), "ellipsoid", v, grid_tets([m, n, m]));
    obj.params = format!("{{\"radii\":[{r},{r},{r}]}}");
    obj
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_tets_are_positive_and_fill_the_box() {
        let o = box_object("b", [0.04, 0.02, 0.03], [5, 4, 3]);
        assert_eq!(o.vertices.len(), 60);
        assert_eq!(o.tets.len(), 6 * 4 * 3 * 2);
        assert!(o.tets.iter().all(|t| signed_volume(&o.vertices, t) > 0.0));
        let vol: f64 = o.tets.iter().map(|t| signed_volume(&o.vertices, t)).sum();
        assert!((vol - 0.04 * 0.02 * 0.03).abs() < 1e-15 && (o.volume - vol).abs() < 1e-15);
        // interior nodes are the (5-2)(4-2)(3-2) = 6 off every face
        assert_eq!(o.is_surface.iter().filter(|&&s| !s).count(), 6);
        // a closed, outward boundary: 2 triangles per boundary cell face
        assert_eq!(o.surface_faces.len(), 2 * 2 * (4 * 3 + 4 * 2 + 3 * 2));
        let c = o.surface_faces.iter().fold(0.0, |acc, f| {
            let p = |i: usize| Vector3::from(o.vertices[f[i] as usize]);
            acc + (p(1) - p(0)).cross(&(p(2) - p(0))).dot(&p(0)) / 6.0
        });
        assert!((c - vol).abs() < 1e-15, "divergence theorem: {c} vs {vol}");
        assert_eq!(
            o.vertices[grid_index([5, 4, 3], 4, 0, 2) as usize],
            [0.02, -0.01, 0.015]
        );
    }

    #[test]
    fn the_ball_is_round_and_its_quarter_is_a_quarter() {
        let b = ball_object(0.025, 9, 0.3);
        assert!(b.tets.iter().all(|t| signed_volume(&b.vertices, t) > 0.0));
        let ball = 4.0 / 3.0 * std::f64::consts::PI * 0.025f64.powi(3);
        assert!((b.volume / ball - 1.0).abs() < 0.05, "{}", b.volume / ball);
        let q = ball_quarter_object(0.025, 9, 0.3);
        // the same cells, split along diagonals the mirror images do not share
        let ratio = q.volume * 4.0 / b.volume;
        assert!((ratio - 1.0).abs() < 1e-2, "{ratio}");
    }
}
