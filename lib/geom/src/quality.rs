//! Tet-mesh measures: volumes, dihedral angles, boundary extraction, connectivity and the
//! closed-manifold check.

use std::collections::HashMap as StdHashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Multiply-rotate hasher for small integer keys (vertex ids): the default SipHash dominated
/// the mesher's face and edge maps.
#[derive(Default, Clone, Copy)]
pub struct IdHasher(u64);

impl Hasher for IdHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_u32(&mut self, i: u32) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
}

/// A hash map keyed by vertex ids.
pub type HashMap<K, V> = StdHashMap<K, V, BuildHasherDefault<IdHasher>>;

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Signed volume of tet (a, b, c, d), positive when (b−a, c−a, d−a) is right-handed (m³).
pub fn tet_volume(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> f64 {
    dot(sub(b, a), cross(sub(c, a), sub(d, a))) / 6.0
}

/// The six dihedral angles of a tet (degrees): (min, max).
pub fn tet_dihedral_range(p: [[f64; 3]; 4]) -> (f64, f64) {
    // Outward-ish face normals opposite each vertex; dihedral at edge (i, j) is π minus the angle
    // between the normals of the two faces sharing it (faces opposite k and l).
    let faces = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];
    let n: Vec<[f64; 3]> = faces
        .iter()
        .map(|f| cross(sub(p[f[1]], p[f[0]]), sub(p[f[2]], p[f[0]])))
        .collect();
    // The dihedral angle π − acos(c) grows with c, so two acos calls suffice.
    let (mut clo, mut chi) = (f64::INFINITY, f64::NEG_INFINITY);
    for k in 0..4 {
        for l in k + 1..4 {
            let c = dot(n[k], n[l]) / (norm(n[k]) * norm(n[l]));
            clo = clo.min(c);
            chi = chi.max(c);
        }
    }
    let ang = |c: f64| 180.0 - c.clamp(-1.0, 1.0).acos().to_degrees();
    (ang(clo), ang(chi))
}

/// (min, max) dihedral angle over all tets (degrees).
pub fn dihedral_range(vertices: &[[f64; 3]], tets: &[[u32; 4]]) -> (f64, f64) {
    tets.iter().fold((180.0f64, 0.0f64), |(lo, hi), t| {
        let (a, b) = tet_dihedral_range(t.map(|v| vertices[v as usize]));
        (lo.min(a), hi.max(b))
    })
}

/// Sum of signed tet volumes (m³).
pub fn mesh_volume(vertices: &[[f64; 3]], tets: &[[u32; 4]]) -> f64 {
    tets.iter().map(|t| tet_volume_of(vertices, t)).sum()
}

pub(crate) fn tet_volume_of(v: &[[f64; 3]], t: &[u32; 4]) -> f64 {
    tet_volume(
        v[t[0] as usize],
        v[t[1] as usize],
        v[t[2] as usize],
        v[t[3] as usize],
    )
}

/// Faces of a positively oriented tet, each counter-clockwise seen from outside.
pub(crate) fn tet_faces(t: &[u32; 4]) -> [[u32; 3]; 4] {
    [
        [t[0], t[2], t[1]],
        [t[0], t[1], t[3]],
        [t[0], t[3], t[2]],
        [t[1], t[2], t[3]],
    ]
}

fn face_key(f: [u32; 3]) -> [u32; 3] {
    let mut k = f;
    k.sort_unstable();
    k
}

/// Boundary triangles (faces in exactly one tet), outward for positively oriented tets.
pub fn boundary_faces(tets: &[[u32; 4]]) -> Vec<[u32; 3]> {
    let mut count: HashMap<[u32; 3], (u32, [u32; 3])> =
        HashMap::with_capacity_and_hasher(tets.len() * 3, Default::default());
    for t in tets {
        for f in tet_faces(t) {
            count
                .entry(face_key(f))
                .and_modify(|e| e.0 += 1)
                .or_insert((1, f));
        }
    }
    let mut out: Vec<[u32; 3]> = count
        .into_values()
        .filter(|e| e.0 == 1)
        .map(|e| e.1)
        .collect();
    out.sort_unstable();
    out
}

/// Face-connected components of the tets: component index per tet, and the count.
pub fn tet_components(tets: &[[u32; 4]]) -> (Vec<usize>, usize) {
    let mut parent: Vec<usize> = (0..tets.len()).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let mut first: HashMap<[u32; 3], usize> =
        HashMap::with_capacity_and_hasher(tets.len() * 3, Default::default());
    for (i, t) in tets.iter().enumerate() {
        for f in tet_faces(t) {
            if let Some(&j) = first.get(&face_key(f)) {
                let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            } else {
                first.insert(face_key(f), i);
            }
        }
    }
    let mut label = vec![usize::MAX; tets.len()];
    let mut roots: HashMap<usize, usize> = HashMap::default();
    for (i, l) in label.iter_mut().enumerate() {
        let r = find(&mut parent, i);
        let n = roots.len();
        *l = *roots.entry(r).or_insert(n);
    }
    let n = roots.len();
    (label, n)
}

/// What is wrong with a boundary surface, if anything.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceCheck {
    /// Undirected edges not shared by exactly two faces.
    pub non_manifold_edges: usize,
    /// Directed edges used twice (inconsistent orientation).
    pub misoriented_edges: usize,
    /// Vertices whose incident faces form more than one fan.
    pub pinched_vertices: usize,
    /// Euler characteristic V − E + F of the surface.
    pub euler: i64,
}

impl SurfaceCheck {
    pub fn is_closed_manifold(&self) -> bool {
        self.non_manifold_edges == 0 && self.misoriented_edges == 0 && self.pinched_vertices == 0
    }
}

/// Checks that `faces` form a closed, consistently oriented 2-manifold.
pub fn check_surface(faces: &[[u32; 3]]) -> SurfaceCheck {
    let mut und: HashMap<(u32, u32), u32> = HashMap::default();
    let mut dir: HashMap<(u32, u32), u32> = HashMap::default();
    let mut verts: HashMap<u32, Vec<(u32, u32)>> = HashMap::default();
    for f in faces {
        for e in 0..3 {
            let (a, b) = (f[e], f[(e + 1) % 3]);
            *und.entry((a.min(b), a.max(b))).or_default() += 1;
            *dir.entry((a, b)).or_default() += 1;
            // Link edge of vertex f[e]: the opposite edge (next, prev).
            verts
                .entry(f[e])
                .or_default()
                .push((f[(e + 1) % 3], f[(e + 2) % 3]));
        }
    }
    let non_manifold_edges = und.values().filter(|&&c| c != 2).count();
    let misoriented_edges = dir.values().filter(|&&c| c > 1).count();
    let mut pinched_vertices = 0;
    for link in verts.values() {
        // Walk the fan: link edges (a→b) chain b→c ...; one cycle covering all means a disc.
        let next: HashMap<u32, u32> = link.iter().copied().collect();
        let start = link[0].0;
        let mut cur = start;
        let mut steps = 0;
        while let Some(&n) = next.get(&cur) {
            cur = n;
            steps += 1;
            if cur == start || steps > link.len() {
                break;
            }
        }
        if steps != link.len() || cur != start {
            pinched_vertices += 1;
        }
    }
    let euler = verts.len() as i64 - und.len() as i64 + faces.len() as i64;
    SurfaceCheck {
        non_manifold_edges,
        misoriented_edges,
        pinched_vertices,
        euler,
    }
}

/// Volume enclosed by a closed triangle surface (divergence theorem; m³, positive when outward).
pub fn enclosed_volume(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> f64 {
    faces
        .iter()
        .map(|f| {
            dot(
                vertices[f[0] as usize],
                cross(vertices[f[1] as usize], vertices[f[2] as usize]),
            ) / 6.0
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regular_tet_angles_and_faces() {
        let p = [
            [1.0, 1.0, 1.0],
            [1.0, -1.0, -1.0],
            [-1.0, 1.0, -1.0],
            [-1.0, -1.0, 1.0],
        ];
        let (lo, hi) = tet_dihedral_range(p);
        let expect = (1.0f64 / 3.0).acos().to_degrees();
        assert!((lo - expect).abs() < 1e-9 && (hi - expect).abs() < 1e-9);
        let v: Vec<[f64; 3]> = p.to_vec();
        let t = if tet_volume(p[0], p[1], p[2], p[3]) > 0.0 {
            [0, 1, 2, 3]
        } else {
            [1, 0, 2, 3]
        };
        let faces = boundary_faces(&[t]);
        assert_eq!(faces.len(), 4);
        let c = check_surface(&faces);
        assert!(c.is_closed_manifold() && c.euler == 2, "{c:?}");
        let ev = enclosed_volume(&v, &faces);
        assert!((ev - tet_volume_of(&v, &t)).abs() < 1e-12 && ev > 0.0);
    }
}
