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

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_testkit::lattice::{ball_object, box_object};

    #[test]
    fn box_mesh_is_valid_and_has_the_right_volume() {
        let obj = box_object("box", [0.04, 0.02, 0.03], [5, 4, 3]);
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
        let obj = ball_object(0.025, 9, 0.3);
        let m = FemMesh::new(&obj).unwrap();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.025f64.powi(3);
        assert!((m.total_volume() - exact).abs() < 0.05 * exact);
        for &i in &m.surface {
            assert!((m.rest[i].coords.norm() - 0.025).abs() < 1e-12);
        }
    }

    #[test]
    fn rejects_bad_meshes() {
        let mut obj = box_object("box", [0.01; 3], [2, 2, 2]);
        obj.tets[0].swap(0, 1);
        assert!(matches!(
            FemMesh::new(&obj),
            Err(MeshError::Inverted { tet: 0, .. })
        ));
        let mut two = box_object("box", [0.01; 3], [2, 2, 2]);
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
