//! Local refinement of a finished tet mesh towards chosen points (a contact patch, a notch), by
//! conforming longest-edge bisection (Rivara's LEPP): an edge longer than the size wanted at its
//! midpoint is split together with every tet around it, after each of those tets' longest edges
//! has been split first, so the mesh stays conforming and each tet is always cut across its
//! longest edge, which keeps the angles of the stuffed lattice within a small factor. Boundary
//! midpoints move onto the true surface (plus their edge's mean offset from it); new interior
//! vertices get the mesher's guarded smoothing.

use crate::mesher::{Domain, MeshError};
use crate::quality::{self, HashMap};

/// Where and how finely to refine: the wanted edge length is `size` at `center` and grows by
/// `grading` metres per metre of distance from it, up to the lattice's own spacing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refinement {
    /// Point to refine towards (m), in the output's frame (centred on the volume centroid).
    pub center: [f64; 3],
    /// Edge length wanted at the point (m).
    pub size: f64,
}

/// The wanted edge length at `x` (m): the smallest over the refinements.
fn wanted(refine: &[Refinement], grading: f64, x: [f64; 3]) -> f64 {
    refine
        .iter()
        .map(|r| r.size + grading * quality::norm(quality::sub(x, r.center)))
        .fold(f64::INFINITY, f64::min)
}

fn len2(pos: &[[f64; 3]], a: u32, b: u32) -> f64 {
    let d = quality::sub(pos[a as usize], pos[b as usize]);
    quality::dot(d, d)
}

/// A total order on edges: by length, ties broken by the vertex ids, so the bisection is the
/// same on every run.
fn key(pos: &[[f64; 3]], (a, b): (u32, u32)) -> (f64, u32, u32) {
    (len2(pos, a, b), a.min(b), a.max(b))
}

fn longer(x: (f64, u32, u32), y: (f64, u32, u32)) -> bool {
    x.0 > y.0 || (x.0 == y.0 && (x.1, x.2) > (y.1, y.2))
}

/// Bisects the `cells` (tets or triangles) listed in `around`, which all hold edge (a, b), at the
/// new vertex `m`: each cell keeps a and gets m for b, its new twin has m for a and keeps b;
/// `incident` (cells around each vertex) follows.
fn bisect<const N: usize>(
    cells: &mut Vec<[u32; N]>,
    incident: &mut [Vec<u32>],
    around: &[u32],
    (a, b): (u32, u32),
    m: u32,
) {
    for &c in around {
        let old = cells[c as usize];
        let twin = cells.len() as u32;
        cells[c as usize] = old.map(|v| if v == b { m } else { v });
        cells.push(old.map(|v| if v == a { m } else { v }));
        incident[b as usize].retain(|&x| x != c);
        incident[b as usize].push(twin);
        for &v in &old {
            if v != a && v != b {
                incident[v as usize].push(twin);
            }
        }
        incident[m as usize].extend([c, twin]);
    }
}

/// The mesh being refined, with the incidences a split needs.
pub(crate) struct Refiner<'a> {
    dom: &'a Domain<'a>,
    pub pos: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub faces: Vec<[u32; 3]>,
    /// Tets and boundary faces around each vertex.
    pub vtets: Vec<Vec<u32>>,
    vfaces: Vec<Vec<u32>>,
}

impl<'a> Refiner<'a> {
    pub fn new(
        dom: &'a Domain<'a>,
        pos: Vec<[f64; 3]>,
        tets: Vec<[u32; 4]>,
        faces: Vec<[u32; 3]>,
    ) -> Self {
        let mut vtets = vec![Vec::new(); pos.len()];
        for (i, t) in tets.iter().enumerate() {
            for &v in t {
                vtets[v as usize].push(i as u32);
            }
        }
        let mut vfaces = vec![Vec::new(); pos.len()];
        for (i, f) in faces.iter().enumerate() {
            for &v in f {
                vfaces[v as usize].push(i as u32);
            }
        }
        Refiner {
            dom,
            pos,
            tets,
            faces,
            vtets,
            vfaces,
        }
    }

    fn around(&self, a: u32, b: u32) -> Vec<u32> {
        self.vtets[a as usize]
            .iter()
            .copied()
            .filter(|&t| self.tets[t as usize].contains(&b))
            .collect()
    }

    /// The longest edge of tet `t`.
    fn longest(&self, t: u32) -> (f64, u32, u32) {
        let v = self.tets[t as usize];
        let mut best = (f64::NEG_INFINITY, 0, 0);
        for i in 0..4 {
            for j in i + 1..4 {
                let k = key(&self.pos, (v[i], v[j]));
                if longer(k, best) {
                    best = k;
                }
            }
        }
        best
    }

    /// Splits edge (a, b) after splitting, longest first, whatever edge of a tet around it is
    /// longer (the longest-edge propagation path).
    fn split_lepp(&mut self, a: u32, b: u32, limit: usize) -> Result<(), MeshError> {
        let mut stack = vec![(a, b)];
        while let Some(&(a, b)) = stack.last() {
            let around = self.around(a, b);
            if around.is_empty() {
                stack.pop();
                continue;
            }
            let me = key(&self.pos, (a, b));
            let mut worst = me;
            for &t in &around {
                let k = self.longest(t);
                if longer(k, worst) {
                    worst = k;
                }
            }
            if worst == me {
                stack.pop();
                self.split(a, b, &around);
                if self.pos.len() > limit {
                    return Err(MeshError::TooLarge {
                        estimate: self.pos.len(),
                        limit,
                    });
                }
            } else {
                stack.push((worst.1, worst.2));
            }
        }
        Ok(())
    }

    /// Bisects edge (a, b) and the tets `around` it (and the boundary faces on it).
    fn split(&mut self, a: u32, b: u32, around: &[u32]) {
        let (pa, pb) = (self.pos[a as usize], self.pos[b as usize]);
        let mid = [0, 1, 2].map(|d| 0.5 * (pa[d] + pb[d]));
        let m = self.pos.len() as u32;
        let on_faces: Vec<u32> = self.vfaces[a as usize]
            .iter()
            .copied()
            .filter(|&f| self.faces[f as usize].contains(&b))
            .collect();
        self.pos.push(mid);
        self.vtets.push(Vec::new());
        self.vfaces.push(Vec::new());
        bisect(&mut self.tets, &mut self.vtets, around, (a, b), m);
        bisect(&mut self.faces, &mut self.vfaces, &on_faces, (a, b), m);
        // A boundary midpoint goes onto the true surface, offset as far as its edge's ends are
        // off it (the mesher sets curved-surface vertices slightly outside to keep the volume),
        // unless that would invert a tet.
        if !on_faces.is_empty() {
            let off = |p: [f64; 3]| quality::sub(p, (self.dom.project)(p));
            let (oa, ob) = (off(pa), off(pb));
            let on = (self.dom.project)(mid);
            self.pos[m as usize] = [0, 1, 2].map(|d| on[d] + 0.5 * (oa[d] + ob[d]));
            let inverted = self.vtets[m as usize]
                .iter()
                .any(|&t| quality::tet_volume_of(&self.pos, &self.tets[t as usize]) <= 0.0);
            if inverted {
                self.pos[m as usize] = mid;
            }
        }
    }

    /// Bisects until every edge is no longer than the size wanted at its midpoint (or the
    /// lattice spacing `h`, whichever is larger). Returns the new vertices.
    pub fn refine(
        &mut self,
        refine: &[Refinement],
        grading: f64,
        h: f64,
        limit: usize,
    ) -> Result<std::ops::Range<u32>, MeshError> {
        let first = self.pos.len() as u32;
        loop {
            let mut edges: HashMap<(u32, u32), ()> = HashMap::default();
            for t in &self.tets {
                for i in 0..4 {
                    for j in i + 1..4 {
                        edges.insert((t[i].min(t[j]), t[i].max(t[j])), ());
                    }
                }
            }
            let mut long: Vec<(f64, u32, u32)> = edges
                .into_keys()
                .filter(|&(a, b)| {
                    let (pa, pb) = (self.pos[a as usize], self.pos[b as usize]);
                    let mid = [0, 1, 2].map(|d| 0.5 * (pa[d] + pb[d]));
                    let want = wanted(refine, grading, mid);
                    want < h && len2(&self.pos, a, b) > want * want
                })
                .map(|e| key(&self.pos, e))
                .collect();
            if long.is_empty() {
                return Ok(first..self.pos.len() as u32);
            }
            long.sort_by(|x, y| y.0.total_cmp(&x.0).then(y.1.cmp(&x.1)).then(y.2.cmp(&x.2)));
            for (_, a, b) in long {
                self.split_lepp(a, b, limit)?;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::{boundary_faces, check_surface, tet_volume_of};
    use crate::{MeshOptions, Shape, mesh_shape};
    use defgrasp_core::schema::objects::ObjectRow;

    fn graded(shape: &Shape, target: usize, refine: Vec<Refinement>) -> ObjectRow {
        let opts = MeshOptions {
            target_vertices: target,
            refine,
            ..Default::default()
        };
        mesh_shape(shape, &opts).unwrap()
    }

    fn edges(row: &ObjectRow) -> Vec<(u32, u32)> {
        let mut e: Vec<(u32, u32)> = row
            .tets
            .iter()
            .flat_map(|t| {
                (0..4).flat_map(move |i| (i + 1..4).map(move |j| (t[i].min(t[j]), t[i].max(t[j]))))
            })
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }

    /// Conforming (no hanging vertices: the tets' own boundary is the surface), positive,
    /// closed and of genus 0.
    fn assert_sound(row: &ObjectRow) {
        let mut from_tets = boundary_faces(&row.tets);
        let mut faces = row.surface_faces.clone();
        for f in from_tets.iter_mut().chain(faces.iter_mut()) {
            f.sort_unstable();
        }
        from_tets.sort_unstable();
        faces.sort_unstable();
        assert_eq!(from_tets, faces, "the refined tets do not conform");
        assert!(
            row.tets
                .iter()
                .all(|t| tet_volume_of(&row.vertices, t) > 0.0)
        );
        let check = check_surface(&row.surface_faces);
        assert!(check.is_closed_manifold() && check.euler == 2, "{check:?}");
    }

    #[test]
    fn a_graded_cube_conforms_keeps_its_volume_and_meets_the_sizes() {
        let shape = Shape::Cuboid {
            size: [0.04, 0.04, 0.04],
        };
        let uniform = graded(&shape, 1000, Vec::new());
        let at = Refinement {
            center: [0.02, 0.0, 0.0],
            size: 0.0008,
        };
        let row = graded(&shape, 1000, vec![at]);
        assert_sound(&row);
        assert!(row.vertices.len() > 2 * uniform.vertices.len());
        // planar faces: bisection moves nothing off them
        assert!(row.volume_error < 1e-9, "{}", row.volume_error);
        // every edge is at most the size wanted at its midpoint, or an unrefined lattice edge
        let len = |a: u32, b: u32| {
            quality::norm(quality::sub(
                row.vertices[a as usize],
                row.vertices[b as usize],
            ))
        };
        let mid = |a: u32, b: u32| {
            let (p, q) = (row.vertices[a as usize], row.vertices[b as usize]);
            [0, 1, 2].map(|d| 0.5 * (p[d] + q[d]))
        };
        for (a, b) in edges(&row) {
            let want = wanted(&[at], crate::DEFAULT_GRADING, mid(a, b));
            if want < row.edge_length {
                assert!(
                    len(a, b) <= want * (1.0 + 1e-9),
                    "edge {} m where {} m is wanted",
                    len(a, b),
                    want
                );
            }
        }
        // longest-edge bisection keeps the lattice's angles within a few degrees
        assert!(
            row.min_dihedral_deg > uniform.min_dihedral_deg - 5.0,
            "{} against {}",
            row.min_dihedral_deg,
            uniform.min_dihedral_deg
        );
        // the far side is untouched
        let far = |r: &ObjectRow| r.vertices.iter().filter(|p| p[0] < -0.01).count();
        assert_eq!(far(&row), far(&uniform));
        assert_eq!(row, graded(&shape, 1000, vec![at]), "not deterministic");
    }

    #[test]
    fn a_ball_graded_at_its_poles_stays_round_there() {
        let r = 0.025;
        let shape = Shape::Ellipsoid { radii: [r; 3] };
        let size = 0.0005;
        let poles = [1.0, -1.0].map(|s| Refinement {
            center: [0.0, 0.0, s * r],
            size,
        });
        let row = graded(&shape, 1000, poles.to_vec());
        assert_sound(&row);
        assert!(row.volume_error < 0.01, "{}", row.volume_error);
        assert!(row.min_dihedral_deg > 15.0, "{}", row.min_dihedral_deg);
        // surface vertices near a pole: on the sphere (within the volume-matching offset) and at
        // about the wanted spacing
        let near: Vec<&[f64; 3]> = row
            .vertices
            .iter()
            .zip(&row.is_surface)
            .filter(|(p, s)| **s && quality::norm(quality::sub(**p, poles[0].center)) < 0.002)
            .map(|(p, _)| p)
            .collect();
        assert!(near.len() > 20, "{} vertices near the pole", near.len());
        for p in near {
            assert!((quality::norm(*p) - r).abs() < 2e-4, "{p:?}");
        }
    }

    #[test]
    fn a_refinement_needs_a_positive_size_and_grading() {
        let shape = Shape::Ellipsoid { radii: [0.02; 3] };
        let bad = |refine: Refinement, grading: f64| {
            let opts = MeshOptions {
                target_vertices: 300,
                refine: vec![refine],
                grading,
                ..Default::default()
            };
            mesh_shape(&shape, &opts).unwrap_err().to_string()
        };
        let ok = Refinement {
            center: [0.0; 3],
            size: 0.001,
        };
        assert!(bad(ok, 0.0).contains("grading"));
        assert!(bad(Refinement { size: 0.0, ..ok }, 0.3).contains("positive size"));
        // a size no bigger than a micron everywhere would blow past the vertex limit
        let e = bad(Refinement { size: 1e-6, ..ok }, 1e-3);
        assert!(e.contains("vertices"), "{e}");
    }
}
