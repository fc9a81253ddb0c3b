//! The simulation mesh: rest geometry of an `objects` row, precomputed per tetrahedron and per
//! surface vertex, plus structured tetrahedral meshes (box, ball) for validation and benchmarks.

use defgrasp_core::schema::objects::ObjectRow;
use nalgebra::{Matrix3, Point3, Vector3};

/// Why a mesh cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("mesh has no tetrahedra")]
    Empty,
    #[error("tet {tet} references vertex {vertex}, but the mesh has {n} vertices")]
    BadIndex { tet: usize, vertex: u32, n: usize },
    #[error("tet {tet} has non-positive rest volume {volume:e} m³")]
    Inverted { tet: usize, volume: f64 },
    #[error("surface face {face} references vertex {vertex}, but the mesh has {n} vertices")]
    BadFace { face: usize, vertex: u32, n: usize },
    #[error("mesh has {components} connected components (femsim needs one)")]
    Disconnected { components: usize },
    #[error("mesh has no surface faces")]
    NoSurface,
}

/// The least contact-pressure weight of a boundary face, as a fraction of its area
/// ([`FemMesh::facing_area`]).
pub const FACING_FLOOR: f64 = 0.01;

/// Rest geometry and per-element constants.
#[derive(Debug, Clone)]
pub struct FemMesh {
    /// Rest positions X (n_vertices), m.
    pub rest: Vec<Point3<f64>>,
    pub tets: Vec<[usize; 4]>,
    /// D_m⁻¹ per tet.
    pub dm_inv: Vec<Matrix3<f64>>,
    /// Rest volume per tet, m³.
    pub volume: Vec<f64>,
    /// Surface vertices (indices into `rest`), sorted.
    pub surface: Vec<usize>,
    /// Lumped rest area of each surface vertex: ⅓ of its incident boundary triangles, m².
    pub surface_area: Vec<f64>,
    /// Boundary triangles (outward), as vertex indices.
    pub faces: Vec<[usize; 3]>,
    /// Position of each vertex in `surface` (`u32::MAX` for interior vertices).
    pub surface_index: Vec<u32>,
    /// Mean edge length of the tets, m.
    pub h_mean: f64,
    /// Mean edge length of the boundary triangles, m.
    pub h_surf: f64,
    /// Diagonal of the rest bounding box, m.
    pub bbox_diag: f64,
}

impl FemMesh {
    /// Checks and precomputes an `objects` row.
    pub fn new(obj: &ObjectRow) -> Result<Self, MeshError> {
        let n = obj.vertices.len();
        if obj.tets.is_empty() {
            return Err(MeshError::Empty);
        }
        let rest: Vec<Point3<f64>> = obj
            .vertices
            .iter()
            .map(|v| Point3::new(v[0], v[1], v[2]))
            .collect();
        let mut tets = Vec::with_capacity(obj.tets.len());
        let mut dm_inv = Vec::with_capacity(obj.tets.len());
        let mut volume = Vec::with_capacity(obj.tets.len());
        let mut edge_sum = 0.0;
        for (t, tet) in obj.tets.iter().enumerate() {
            for &v in tet {
                if v as usize >= n {
                    return Err(MeshError::BadIndex {
                        tet: t,
                        vertex: v,
                        n,
                    });
                }
            }
            let v = tet.map(|v| v as usize);
            let dm = Matrix3::from_columns(&[
                rest[v[1]] - rest[v[0]],
                rest[v[2]] - rest[v[0]],
                rest[v[3]] - rest[v[0]],
            ]);
            let vol = dm.determinant() / 6.0;
            let scale = dm
                .column(0)
                .norm()
                .max(dm.column(1).norm())
                .max(dm.column(2).norm());
            // NaN (a degenerate or non-finite vertex) counts as inverted too
            if vol.is_nan() || vol <= 1e-14 * scale.powi(3) {
                return Err(MeshError::Inverted {
                    tet: t,
                    volume: vol,
                });
            }
            for a in 0..4 {
                for b in a + 1..4 {
                    edge_sum += (rest[v[a]] - rest[v[b]]).norm();
                }
            }
            dm_inv.push(dm.try_inverse().expect("non-degenerate tet"));
            volume.push(vol);
            tets.push(v);
        }
        if obj.surface_faces.is_empty() {
            return Err(MeshError::NoSurface);
        }
        let mut area = vec![0.0; n];
        let mut surf_edge = 0.0;
        for (k, f) in obj.surface_faces.iter().enumerate() {
            for &v in f {
                if v as usize >= n {
                    return Err(MeshError::BadFace {
                        face: k,
                        vertex: v,
                        n,
                    });
                }
            }
            let p = f.map(|v| rest[v as usize]);
            let a = (p[1] - p[0]).cross(&(p[2] - p[0])).norm() / 2.0;
            for &v in f {
                area[v as usize] += a / 3.0;
            }
            surf_edge += (p[1] - p[0]).norm() + (p[2] - p[1]).norm() + (p[0] - p[2]).norm();
        }
        let surface: Vec<usize> = (0..n).filter(|&i| area[i] > 0.0).collect();
        let surface_area = surface.iter().map(|&i| area[i]).collect();
        let mut surface_index = vec![u32::MAX; n];
        for (k, &i) in surface.iter().enumerate() {
            surface_index[i] = k as u32;
        }
        let faces = obj
            .surface_faces
            .iter()
            .map(|f| f.map(|v| v as usize))
            .collect();
        let components = count_components(n, &tets);
        if components != 1 {
            return Err(MeshError::Disconnected { components });
        }
        let (mut lo, mut hi) = (rest[0], rest[0]);
        for p in &rest {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        Ok(FemMesh {
            h_mean: edge_sum / (6.0 * tets.len() as f64),
            h_surf: surf_edge / (3.0 * obj.surface_faces.len() as f64),
            bbox_diag: (hi - lo).norm(),
            rest,
            tets,
            dm_inv,
            volume,
            surface,
            surface_area,
            faces,
            surface_index,
        })
    }

    pub fn n_vertices(&self) -> usize {
        self.rest.len()
    }

    /// Current position of vertex `i` for displacement vector `u` (3 n_vertices).
    #[inline]
    pub fn position(&self, u: &[f64], i: usize) -> Point3<f64> {
        self.rest[i] + Vector3::new(u[3 * i], u[3 * i + 1], u[3 * i + 2])
    }

    /// Deformation gradient of tet `e`.
    #[inline]
    pub fn deformation_gradient(&self, u: &[f64], e: usize) -> Matrix3<f64> {
        let v = self.tets[e];
        let x0 = self.position(u, v[0]);
        let ds = Matrix3::from_columns(&[
            self.position(u, v[1]) - x0,
            self.position(u, v[2]) - x0,
            self.position(u, v[3]) - x0,
        ]);
        ds * self.dm_inv[e]
    }

    /// Lumped rest area of each surface vertex facing a pad that closes along `dir`:
    /// `Σ_t A_t/3 · max(FACING_FLOOR, −n_t·dir)` over its boundary triangles (m², one per `surface` entry).
    /// This is the contact-pressure weight: a pad's pressure acts on the area projected onto its
    /// face, so faces beside a sharp edge add little. Each face adds at least
    /// [`FACING_FLOOR`] of its area: a vertex with no weight at all carries no barrier force,
    /// yet still stops every step that would pass it through a pad, and a squeeze that wraps
    /// the pad's rounded edge onto a side face stalls there.
    pub fn facing_area(&self, dir: &Vector3<f64>) -> Vec<f64> {
        let mut w = vec![0.0; self.surface.len()];
        for f in &self.faces {
            let p = f.map(|v| self.rest[v]);
            let an = (p[1] - p[0]).cross(&(p[2] - p[0])) / 2.0;
            let c = (-an.dot(dir)).max(FACING_FLOOR * an.norm()) / 3.0;
            for &v in f {
                w[self.surface_index[v] as usize] += c;
            }
        }
        w
    }

    /// Total rest volume, m³.
    pub fn total_volume(&self) -> f64 {
        self.volume.iter().sum()
    }
}

fn count_components(n: usize, tets: &[[usize; 4]]) -> usize {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let mut used = vec![false; n];
    for t in tets {
        for &v in t {
            used[v] = true;
        }
        for k in 1..4 {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, t[k]));
            if a != b {
                parent[a] = b;
            }
        }
    }
    (0..n)
        .filter(|&i| used[i] && find(&mut parent, i) == i)
        .count()
}

/// An `objects` row from vertices and tets (tets re-oriented to positive volume, boundary
/// extracted).
pub fn object_from_tets(
    id: &str,
    category: &str,
    vertices: Vec<[f64; 3]>,
    mut tets: Vec<[u32; 4]>,
) -> ObjectRow {
    let p = |i: u32| Vector3::from(vertices[i as usize]);
    let mut volume = 0.0;
    for t in tets.iter_mut() {
        let v = (p(t[1]) - p(t[0]))
            .cross(&(p(t[2]) - p(t[0])))
            .dot(&(p(t[3]) - p(t[0])))
            / 6.0;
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

/// Tets of a structured `nx × ny × nz`-node grid (each cell split into 6 tets around its main
/// diagonal, conforming across cells). `node(i, j, k)` indexes the vertices.
fn grid_tets(nx: usize, ny: usize, nz: usize) -> Vec<[u32; 4]> {
    let id = |i: usize, j: usize, k: usize| ((k * ny + j) * nx + i) as u32;
    let mut tets = Vec::new();
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let c = |a: usize, b: usize, d: usize| id(i + a, j + b, k + d);
                let (v0, v7) = (c(0, 0, 0), c(1, 1, 1));
                // the 6 monotone lattice paths from corner 000 to 111
                let paths = [
                    [c(1, 0, 0), c(1, 1, 0)],
                    [c(1, 0, 0), c(1, 0, 1)],
                    [c(0, 1, 0), c(1, 1, 0)],
                    [c(0, 1, 0), c(0, 1, 1)],
                    [c(0, 0, 1), c(1, 0, 1)],
                    [c(0, 0, 1), c(0, 1, 1)],
                ];
                for [a, b] in paths {
                    tets.push([v0, a, b, v7]);
                }
            }
        }
    }
    tets
}

/// A box `[−lx/2, lx/2] × [−ly/2, ly/2] × [−lz/2, lz/2]` (m) with `n = (nx, ny, nz)` nodes per axis.
pub fn box_mesh(l: [f64; 3], n: [usize; 3]) -> ObjectRow {
    let mut v = Vec::with_capacity(n[0] * n[1] * n[2]);
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let t = |a: usize, m: usize, len: f64| len * (a as f64 / (m - 1) as f64 - 0.5);
                v.push([t(i, n[0], l[0]), t(j, n[1], l[1]), t(k, n[2], l[2])]);
            }
        }
    }
    let mut obj = object_from_tets(
        &format!("box-{}x{}x{}", n[0], n[1], n[2]),
        "cuboid",
        v,
        grid_tets(n[0], n[1], n[2]),
    );
    obj.params = format!("{{\"size\":[{},{},{}]}}", l[0], l[1], l[2]);
    obj
}

/// A ball of radius `r` (m) mapped from an `n³`-node cube grid. `grading` ∈ [0, 1) clusters the
/// grid towards the poles ±y (0 = uniform): the cube coordinate t ∈ [−1, 1] along x and z is
/// mapped by t ↦ (1−g) t + g t³ and along y by t ↦ sign(t)(1 − ((1−g)(1−|t|) + g(1−|t|)³)).
pub fn ball_mesh(r: f64, n: usize, grading: f64) -> ObjectRow {
    ball_grid(r, n, grading, false)
}

/// The quarter `x ≥ 0, z ≥ 0` of [`ball_mesh`] (`n` odd), for problems symmetric about both cut
/// planes (loads along y): with rollers on the cut planes it carries a quarter of the full ball's
/// load, at the full ball's resolution for a quarter of its degrees of freedom.
pub fn ball_quarter_mesh(r: f64, n: usize, grading: f64) -> ObjectRow {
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
    for k in lo..n {
        for j in 0..n {
            for i in lo..n {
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
    let mut obj = object_from_tets(&format!("{name}-{n}"), "ellipsoid", v, grid_tets(m, n, m));
    obj.params = format!("{{\"radii\":[{r},{r},{r}]}}");
    obj
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_mesh_is_valid_and_has_the_right_volume() {
        let obj = box_mesh([0.04, 0.02, 0.03], [5, 4, 3]);
        let m = FemMesh::new(&obj).unwrap();
        assert!((m.total_volume() - 0.04 * 0.02 * 0.03).abs() < 1e-15);
        let area: f64 = m.surface_area.iter().sum();
        assert!((area - 2.0 * (0.04 * 0.02 + 0.04 * 0.03 + 0.02 * 0.03)).abs() < 1e-14);
        assert_eq!(m.surface.len(), 5 * 4 * 3 - 3 * 2);
        // outward faces: divergence theorem gives the volume
        let p = |i: u32| Vector3::from(obj.vertices[i as usize]);
        let vol: f64 = obj
            .surface_faces
            .iter()
            .map(|f| p(f[0]).dot(&p(f[1]).cross(&p(f[2]))) / 6.0)
            .sum();
        assert!((vol - m.total_volume()).abs() < 1e-15);
    }

    #[test]
    fn ball_mesh_is_valid_and_round() {
        let obj = ball_mesh(0.025, 9, 0.3);
        let m = FemMesh::new(&obj).unwrap();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.025f64.powi(3);
        assert!((m.total_volume() - exact).abs() < 0.05 * exact);
        for &i in &m.surface {
            assert!((m.rest[i].coords.norm() - 0.025).abs() < 1e-12);
        }
    }

    #[test]
    fn rejects_bad_meshes() {
        let mut obj = box_mesh([0.01; 3], [2, 2, 2]);
        obj.tets[0].swap(0, 1);
        assert!(matches!(
            FemMesh::new(&obj),
            Err(MeshError::Inverted { tet: 0, .. })
        ));
        let mut two = box_mesh([0.01; 3], [2, 2, 2]);
        let n = two.vertices.len() as u32;
        let extra: Vec<[f64; 3]> = two
            .vertices
            .iter()
            .map(|v| [v[0] + 1.0, v[1], v[2]])
            .collect();
        two.vertices.extend(extra);
        let more: Vec<[u32; 4]> = two.tets.iter().map(|t| t.map(|v| v + n)).collect();
        two.tets.extend(more);
        assert!(matches!(
            FemMesh::new(&two),
            Err(MeshError::Disconnected { components: 2 })
        ));
    }
}
