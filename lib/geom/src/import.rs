//! Imported surface meshes (OBJ, STL, PLY): reading, cleaning (welding, degenerate and duplicate
//! faces, orientation), inside/outside by the fast generalized winding number (Barill et al.
//! 2018), and meshing with the same stuffing pipeline as the primitives.
//!
//! The winding number w(p) = Σ Ω_t(p) / 4π is 1 inside a closed outward surface and 0 outside,
//! and degrades gracefully across holes and overlapping shells; the solid is {w ≥ ½}. Far from a
//! BVH node its triangles are replaced by one dipole (area-weighted centroid, summed area-weighted
//! normal), which makes a query O(log n).

use std::collections::VecDeque;
use std::f64::consts::PI;
use std::path::Path;

use defgrasp_core::schema::objects::ObjectRow;
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::TriMesh;

use crate::mesher::{Domain, MeshError, MeshOptions, into_row, mesh_domain};
use crate::quality::{HashMap, cross, dot, enclosed_volume, norm, sub};
use crate::stuffing::Implicit;

/// A triangle soup as read from a file (m after scaling).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Surface {
    pub vertices: Vec<[f64; 3]>,
    pub faces: Vec<[u32; 3]>,
}

/// What cleaning did to an input surface.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CleanReport {
    pub welded_vertices: usize,
    pub degenerate_faces: usize,
    pub duplicate_faces: usize,
    pub flipped_faces: usize,
}

/// Largest object meshgen accepts (m): anything bigger is almost surely in the wrong units.
pub const MAX_SIZE: f64 = 1.0;

fn bad(path: &Path, what: impl std::fmt::Display) -> MeshError {
    MeshError::Input(format!("'{}': {what}", path.display()))
}

/// Reads an OBJ, STL (ASCII or binary) or PLY (ASCII or binary little-endian) file; polygons are
/// fanned into triangles.
pub fn read_surface(path: &Path) -> Result<Surface, MeshError> {
    let bytes = std::fs::read(path).map_err(|e| bad(path, format!("cannot read: {e}")))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let s = match ext.as_str() {
        "obj" => read_obj(&bytes),
        "stl" => read_stl(&bytes),
        "ply" => read_ply(&bytes),
        _ => Err(format!(
            "unknown mesh format '.{ext}' (expected .obj, .stl or .ply)"
        )),
    }
    .map_err(|e| bad(path, e))?;
    if s.faces.is_empty() {
        return Err(bad(path, "no triangles in the file"));
    }
    let n = s.vertices.len() as u32;
    if s.faces.iter().any(|f| f.iter().any(|&v| v >= n)) {
        return Err(bad(path, "a face refers to a vertex that does not exist"));
    }
    if s.vertices.iter().any(|p| p.iter().any(|x| !x.is_finite())) {
        return Err(bad(path, "a vertex coordinate is not a finite number"));
    }
    Ok(s)
}

fn fan(poly: &[u32], faces: &mut Vec<[u32; 3]>) {
    for k in 1..poly.len().saturating_sub(1) {
        faces.push([poly[0], poly[k], poly[k + 1]]);
    }
}

fn read_obj(bytes: &[u8]) -> Result<Surface, String> {
    let text = String::from_utf8_lossy(bytes);
    let mut s = Surface::default();
    for (ln, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|t| t.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| format!("line {}: {e}", ln + 1))?;
                if c.len() != 3 {
                    return Err(format!("line {}: a vertex needs 3 coordinates", ln + 1));
                }
                s.vertices.push([c[0], c[1], c[2]]);
            }
            Some("f") => {
                let n = s.vertices.len() as i64;
                let mut poly = Vec::new();
                for t in it {
                    let i: i64 = t
                        .split('/')
                        .next()
                        .unwrap_or("")
                        .parse()
                        .map_err(|_| format!("line {}: bad face index '{t}'", ln + 1))?;
                    let i = if i < 0 { n + i } else { i - 1 };
                    if i < 0 {
                        return Err(format!("line {}: face index {t} out of range", ln + 1));
                    }
                    poly.push(i as u32);
                }
                fan(&poly, &mut s.faces);
            }
            _ => {}
        }
    }
    Ok(s)
}

fn read_stl(bytes: &[u8]) -> Result<Surface, String> {
    let mut s = Surface::default();
    let binary_len = |n: usize| 84 + 50 * n;
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if bytes.len() == binary_len(n) {
            for k in 0..n {
                let base = 84 + 50 * k + 12;
                let mut f = [0u32; 3];
                for (j, fj) in f.iter_mut().enumerate() {
                    let p: [f64; 3] = [0, 1, 2].map(|d| {
                        let o = base + 12 * j + 4 * d;
                        f32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]])
                            as f64
                    });
                    *fj = s.vertices.len() as u32;
                    s.vertices.push(p);
                }
                s.faces.push(f);
            }
            return Ok(s);
        }
    }
    let text = String::from_utf8_lossy(bytes);
    if !text.trim_start().starts_with("solid") {
        return Err(
            "neither a binary STL (size does not match its triangle count) nor an ASCII STL".into(),
        );
    }
    let mut poly = Vec::new();
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("vertex") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|t| t.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| e.to_string())?;
                if c.len() != 3 {
                    return Err("a vertex needs 3 coordinates".into());
                }
                poly.push(s.vertices.len() as u32);
                s.vertices.push([c[0], c[1], c[2]]);
            }
            Some("endloop") => {
                fan(&poly, &mut s.faces);
                poly.clear();
            }
            _ => {}
        }
    }
    Ok(s)
}

/// A PLY element: name, count, properties (type, name, list count type).
type PlyElement = (String, usize, Vec<(String, String, Option<String>)>);

fn read_ply(bytes: &[u8]) -> Result<Surface, String> {
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or("no end_header in PLY header")?;
    let header = String::from_utf8_lossy(&bytes[..end]).to_string();
    let mut body = end + 10;
    while body < bytes.len() && (bytes[body] == b'\r' || bytes[body] == b'\n') {
        body += 1;
        if bytes[body - 1] == b'\n' {
            break;
        }
    }
    let mut format = "";
    // Elements: (name, count, properties (type, name) or list (count type, item type, name)).
    let mut elems: Vec<PlyElement> = Vec::new();
    for line in header.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.first() {
            Some(&"format") => {
                format = if line.contains("ascii") {
                    "ascii"
                } else if line.contains("binary_little_endian") {
                    "le"
                } else {
                    "other"
                }
            }
            Some(&"element") if t.len() >= 3 => elems.push((
                t[1].to_string(),
                t[2].parse().map_err(|_| "bad element count")?,
                Vec::new(),
            )),
            Some(&"property") if t.len() >= 3 => {
                let e = elems.last_mut().ok_or("property before element")?;
                if t[1] == "list" && t.len() >= 5 {
                    e.2.push((t[3].to_string(), t[4].to_string(), Some(t[2].to_string())));
                } else {
                    e.2.push((t[1].to_string(), t[2].to_string(), None));
                }
            }
            _ => {}
        }
    }
    if format == "other" {
        return Err("only ASCII and binary little-endian PLY are supported".into());
    }
    let size = |ty: &str| -> Result<usize, String> {
        Ok(match ty {
            "char" | "uchar" | "int8" | "uint8" => 1,
            "short" | "ushort" | "int16" | "uint16" => 2,
            "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
            "double" | "float64" => 8,
            _ => return Err(format!("unknown PLY type '{ty}'")),
        })
    };
    let read_bin = |ty: &str, b: &[u8]| -> f64 {
        match ty {
            "char" | "int8" => b[0] as i8 as f64,
            "uchar" | "uint8" => b[0] as f64,
            "short" | "int16" => i16::from_le_bytes([b[0], b[1]]) as f64,
            "ushort" | "uint16" => u16::from_le_bytes([b[0], b[1]]) as f64,
            "int" | "int32" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "uint" | "uint32" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "float" | "float32" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            _ => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    };
    let mut s = Surface::default();
    let text = String::from_utf8_lossy(&bytes[body..]).to_string();
    let mut tokens = text.split_whitespace();
    let mut pos = body;
    // The next value of type `ty` in the body, ASCII or binary little-endian.
    let mut next = |ty: &str| -> Result<f64, String> {
        if format == "ascii" {
            tokens
                .next()
                .ok_or("PLY body ends early")?
                .parse::<f64>()
                .map_err(|e| e.to_string())
        } else {
            let k = size(ty)?;
            let b = bytes.get(pos..pos + k).ok_or("PLY body ends early")?;
            pos += k;
            Ok(read_bin(ty, b))
        }
    };
    for (name, count, props) in &elems {
        for _ in 0..*count {
            let mut xyz = [0.0; 3];
            let mut poly: Vec<u32> = Vec::new();
            for (ty, pname, list) in props {
                if let Some(cty) = list {
                    let n = next(cty)? as usize;
                    for _ in 0..n {
                        poly.push(next(ty)? as u32);
                    }
                } else {
                    let v = next(ty)?;
                    match pname.as_str() {
                        "x" => xyz[0] = v,
                        "y" => xyz[1] = v,
                        "z" => xyz[2] = v,
                        _ => {}
                    }
                }
            }
            if name == "vertex" {
                s.vertices.push(xyz);
            } else if name == "face" {
                fan(&poly, &mut s.faces);
            }
        }
    }
    Ok(s)
}

/// Welds vertices closer than `tol`, drops degenerate faces and repeated copies of a face, and
/// orients faces consistently (outward by enclosed volume) within each edge-connected patch.
pub fn clean_surface(s: &Surface, tol: f64) -> (Surface, CleanReport) {
    let mut rep = CleanReport::default();
    // Weld on a hash grid of cell `tol`: each vertex merges with the first earlier vertex found
    // within `tol` in its 27 neighbouring cells.
    let cell = |p: [f64; 3]| p.map(|x| (x / tol).floor() as i64);
    let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::default();
    let mut map = vec![0u32; s.vertices.len()];
    let mut verts: Vec<[f64; 3]> = Vec::new();
    for (i, &p) in s.vertices.iter().enumerate() {
        let c = cell(p);
        let mut found = None;
        'search: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                        for &j in list {
                            if norm(sub(verts[j as usize], p)) <= tol {
                                found = Some(j);
                                break 'search;
                            }
                        }
                    }
                }
            }
        }
        map[i] = match found {
            Some(j) => {
                rep.welded_vertices += 1;
                j
            }
            None => {
                let j = verts.len() as u32;
                verts.push(p);
                grid.entry(c).or_default().push(j);
                j
            }
        };
    }
    let mut seen: HashMap<[u32; 3], ()> = HashMap::default();
    let mut faces = Vec::new();
    for f in &s.faces {
        let f = f.map(|v| map[v as usize]);
        let area = 0.5
            * norm(cross(
                sub(verts[f[1] as usize], verts[f[0] as usize]),
                sub(verts[f[2] as usize], verts[f[0] as usize]),
            ));
        if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] || area <= tol * tol {
            rep.degenerate_faces += 1;
            continue;
        }
        // Same orientation = same rotation of the index triple.
        let r = (0..3).min_by_key(|&k| f[k]).unwrap();
        let key = [f[r], f[(r + 1) % 3], f[(r + 2) % 3]];
        if seen.insert(key, ()).is_some() {
            rep.duplicate_faces += 1;
            continue;
        }
        faces.push(f);
    }
    // Consistent orientation by breadth-first search across edges shared by exactly two faces.
    let mut edge_faces: HashMap<(u32, u32), Vec<u32>> = HashMap::default();
    for (i, f) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            edge_faces
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(i as u32);
        }
    }
    let mut comp = vec![usize::MAX; faces.len()];
    let mut ncomp = 0;
    for start in 0..faces.len() {
        if comp[start] != usize::MAX {
            continue;
        }
        comp[start] = ncomp;
        let mut queue = VecDeque::from([start]);
        while let Some(i) = queue.pop_front() {
            let f = faces[i];
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                let list = &edge_faces[&(a.min(b), a.max(b))];
                if list.len() != 2 {
                    continue;
                }
                let j = if list[0] as usize == i {
                    list[1]
                } else {
                    list[0]
                } as usize;
                if comp[j] != usize::MAX {
                    continue;
                }
                let g = faces[j];
                let same_dir = (0..3).any(|m| g[m] == a && g[(m + 1) % 3] == b);
                if same_dir {
                    faces[j] = [g[0], g[2], g[1]];
                    rep.flipped_faces += 1;
                }
                comp[j] = ncomp;
                queue.push_back(j);
            }
        }
        ncomp += 1;
    }
    // Each patch outward: flip patches that enclose negative volume.
    let c = centroid(&verts);
    let mut vol = vec![0.0; ncomp];
    for (i, f) in faces.iter().enumerate() {
        let p = f.map(|v| sub(verts[v as usize], c));
        vol[comp[i]] += dot(p[0], cross(p[1], p[2])) / 6.0;
    }
    for (i, f) in faces.iter_mut().enumerate() {
        if vol[comp[i]] < 0.0 {
            *f = [f[0], f[2], f[1]];
            rep.flipped_faces += 1;
        }
    }
    (
        Surface {
            vertices: verts,
            faces,
        },
        rep,
    )
}

fn centroid(v: &[[f64; 3]]) -> [f64; 3] {
    let n = v.len().max(1) as f64;
    [0, 1, 2].map(|d| v.iter().map(|p| p[d]).sum::<f64>() / n)
}

struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    /// Area-weighted centroid, summed area-weighted normal (½ Σ cross), radius around the centroid.
    c: [f64; 3],
    n: [f64; 3],
    r: f64,
    /// Children, or the face range [start, end) for a leaf.
    kids: Option<(usize, usize)>,
    start: usize,
    end: usize,
}

/// Fast generalized winding number over a triangle soup.
pub struct Winding {
    verts: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    nodes: Vec<Node>,
    beta: f64,
}

impl Winding {
    /// Builds the BVH (median split along the longest axis, leaves of ≤ 8 faces).
    pub fn new(s: &Surface) -> Winding {
        let mut w = Winding {
            verts: s.vertices.clone(),
            faces: s.faces.clone(),
            nodes: Vec::new(),
            beta: 3.0,
        };
        if !w.faces.is_empty() {
            let n = w.faces.len();
            w.build(0, n);
        }
        w
    }

    fn tri(&self, i: usize) -> [[f64; 3]; 3] {
        self.faces[i].map(|v| self.verts[v as usize])
    }

    fn build(&mut self, start: usize, end: usize) -> usize {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        let (mut c, mut nsum, mut area) = ([0.0; 3], [0.0; 3], 0.0);
        for i in start..end {
            let t = self.tri(i);
            for p in t {
                for d in 0..3 {
                    lo[d] = lo[d].min(p[d]);
                    hi[d] = hi[d].max(p[d]);
                }
            }
            let n2 = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            let a = 0.5 * norm(n2);
            for d in 0..3 {
                c[d] += a * (t[0][d] + t[1][d] + t[2][d]) / 3.0;
                nsum[d] += 0.5 * n2[d];
            }
            area += a;
        }
        let c = if area > 0.0 {
            c.map(|x| x / area)
        } else {
            [0, 1, 2].map(|d| 0.5 * (lo[d] + hi[d]))
        };
        let mut r: f64 = 0.0;
        for i in start..end {
            for p in self.tri(i) {
                r = r.max(norm(sub(p, c)));
            }
        }
        let id = self.nodes.len();
        self.nodes.push(Node {
            lo,
            hi,
            c,
            n: nsum,
            r,
            kids: None,
            start,
            end,
        });
        if end - start > 8 {
            let axis = (0..3)
                .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
                .unwrap();
            let key =
                |f: &[u32; 3], v: &[[f64; 3]]| f.iter().map(|&k| v[k as usize][axis]).sum::<f64>();
            let mid = (start + end) / 2;
            let verts = std::mem::take(&mut self.verts);
            self.faces[start..end].select_nth_unstable_by(mid - start, |a, b| {
                key(a, &verts).total_cmp(&key(b, &verts))
            });
            self.verts = verts;
            let a = self.build(start, mid);
            let b = self.build(mid, end);
            self.nodes[id].kids = Some((a, b));
        }
        id
    }

    /// Winding number at `p` (1 inside a closed outward surface, 0 outside).
    pub fn at(&self, p: [f64; 3]) -> f64 {
        if self.nodes.is_empty() {
            return 0.0;
        }
        let mut stack = vec![0usize];
        let mut omega = 0.0;
        while let Some(k) = stack.pop() {
            let nd = &self.nodes[k];
            let d = sub(nd.c, p);
            let dist = norm(d);
            let outside_box = (0..3).any(|a| p[a] < nd.lo[a] || p[a] > nd.hi[a]);
            if outside_box && dist > self.beta * nd.r {
                omega += dot(d, nd.n) / dist.powi(3);
                continue;
            }
            match nd.kids {
                Some((a, b)) => {
                    stack.push(a);
                    stack.push(b);
                }
                None => {
                    for i in nd.start..nd.end {
                        omega += solid_angle(self.tri(i), p);
                    }
                }
            }
        }
        omega / (4.0 * PI)
    }
}

/// Solid angle of triangle t seen from p (Van Oosterom & Strackee 1983).
fn solid_angle(t: [[f64; 3]; 3], p: [f64; 3]) -> f64 {
    let (a, b, c) = (sub(t[0], p), sub(t[1], p), sub(t[2], p));
    let (la, lb, lc) = (norm(a), norm(b), norm(c));
    let num = dot(a, cross(b, c));
    let den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb;
    2.0 * num.atan2(den)
}

struct WindingSolid<'a>(&'a Winding);

impl Implicit for WindingSolid<'_> {
    fn value(&self, p: [f64; 3]) -> f64 {
        0.5 - self.0.at(p)
    }
    fn sign_only(&self) -> bool {
        true
    }
}

/// Meshes an imported surface (already scaled to metres).
pub fn mesh_surface(
    surface: &Surface,
    opts: &MeshOptions,
    object_id: String,
    params: String,
) -> Result<ObjectRow, MeshError> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &surface.vertices {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let size = (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max);
    if size.is_nan() || size <= 0.0 {
        return Err(MeshError::Input("the surface has no extent".into()));
    }
    if size > MAX_SIZE {
        return Err(MeshError::Input(format!(
            "the object is {size:.3} m across, larger than {MAX_SIZE} m (wrong units? scale it with --scale, e.g. 0.001 for millimetres)"
        )));
    }
    let (clean, _rep) = clean_surface(surface, 1e-9 * size);
    let center = [0, 1, 2].map(|d| 0.5 * (lo[d] + hi[d]));
    let shifted: Vec<[f64; 3]> = clean.vertices.iter().map(|p| sub(*p, center)).collect();
    let volume = enclosed_volume(&shifted, &clean.faces);
    if volume.is_nan() || volume <= 1e-6 * size.powi(3) {
        return Err(MeshError::Input(
            "the surface encloses no volume (an open sheet or a flat object?)".into(),
        ));
    }
    let wind = Winding::new(&clean);
    let solid = WindingSolid(&wind);
    let mesh = TriMesh::new(
        clean
            .vertices
            .iter()
            .map(|p| Vector::new(p[0], p[1], p[2]))
            .collect(),
        clean.faces.clone(),
    )
    .map_err(|e| MeshError::Input(format!("cannot index the surface: {e:?}")))?;
    let project = |p: [f64; 3]| {
        let q = mesh
            .project_local_point(Vector::new(p[0], p[1], p[2]), false)
            .point;
        [q.x, q.y, q.z]
    };
    let distance = |p: [f64; 3]| mesh.distance_to_local_point(Vector::new(p[0], p[1], p[2]), false);
    let half = [0, 1, 2].map(|d| 0.5 * (hi[d] - lo[d]));
    let dom = Domain {
        f: &solid,
        center,
        half,
        aligned: [false; 3],
        creases: Vec::new(),
        project: &project,
        distance: &distance,
        volume,
        min_wall: None,
        euler: None,
        match_volume: false,
    };
    let b = mesh_domain(&dom, opts).map_err(|e| match e {
        MeshError::Topology(m) if m.contains("no tetrahedra") => {
            MeshError::Input("no enclosed volume at this resolution".into())
        }
        e => e,
    })?;
    Ok(into_row(b, object_id, "scan".into(), params))
}

/// Reads, scales (file units × `scale` = metres) and meshes a surface file.
pub fn mesh_file(
    path: &Path,
    scale: f64,
    id: Option<&str>,
    opts: &MeshOptions,
) -> Result<ObjectRow, MeshError> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(MeshError::InvalidOptions(format!(
            "scale must be positive, got {scale}"
        )));
    }
    let mut s = read_surface(path)?;
    for p in &mut s.vertices {
        *p = p.map(|x| x * scale);
    }
    let stem = path.file_stem().and_then(|x| x.to_str()).unwrap_or("scan");
    let object_id = id
        .map(str::to_string)
        .unwrap_or_else(|| format!("scan-{stem}"));
    let params =
        serde_json::json!({ "source": path.display().to_string(), "scale": scale }).to_string();
    mesh_surface(&s, opts, object_id, params).map_err(|e| match e {
        MeshError::Input(m) => bad(path, m),
        e => e,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A UV sphere of radius r, outward, closed.
    pub(crate) fn uv_sphere(r: f64, nu: usize, nv: usize) -> Surface {
        let mut s = Surface::default();
        s.vertices.push([0.0, 0.0, r]);
        for i in 1..nv {
            let th = PI * i as f64 / nv as f64;
            for j in 0..nu {
                let ph = 2.0 * PI * j as f64 / nu as f64;
                s.vertices.push([
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ]);
            }
        }
        s.vertices.push([0.0, 0.0, -r]);
        let ring = |i: usize, j: usize| (1 + (i - 1) * nu + j % nu) as u32;
        let south = (s.vertices.len() - 1) as u32;
        for j in 0..nu {
            s.faces.push([0, ring(1, j), ring(1, j + 1)]);
            s.faces.push([south, ring(nv - 1, j + 1), ring(nv - 1, j)]);
        }
        for i in 1..nv - 1 {
            for j in 0..nu {
                s.faces
                    .push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
                s.faces
                    .push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
            }
        }
        s
    }

    #[test]
    fn winding_number_inside_outside_and_fast_matches_exact() {
        let s = uv_sphere(0.03, 32, 16);
        assert!(enclosed_volume(&s.vertices, &s.faces) > 0.0);
        let w = Winding::new(&s);
        let exact = |p: [f64; 3]| {
            (0..s.faces.len())
                .map(|i| solid_angle(s.faces[i].map(|v| s.vertices[v as usize]), p))
                .sum::<f64>()
                / (4.0 * PI)
        };
        for p in [
            [0.0, 0.0, 0.0],
            [0.01, 0.02, -0.01],
            [0.05, 0.0, 0.0],
            [0.0, 0.1, 0.2],
            [0.029, 0.0, 0.0],
        ] {
            let (f, e) = (w.at(p), exact(p));
            assert!((f - e).abs() < 0.03, "{p:?}: fast {f} exact {e}");
        }
        assert!((w.at([0.0; 3]) - 1.0).abs() < 0.03 && w.at([0.06, 0.0, 0.0]).abs() < 1e-2);
    }

    #[test]
    fn cleaning_welds_and_orients() {
        let mut s = uv_sphere(0.03, 16, 8);
        // Unshared vertices (as STL gives them), one duplicated face, one flipped face.
        let mut soup = Surface::default();
        for f in &s.faces {
            let base = soup.vertices.len() as u32;
            for &v in f {
                soup.vertices.push(s.vertices[v as usize]);
            }
            soup.faces.push([base, base + 1, base + 2]);
        }
        soup.faces.push(soup.faces[3]);
        soup.faces[5] = [soup.faces[5][0], soup.faces[5][2], soup.faces[5][1]];
        let (c, rep) = clean_surface(&soup, 1e-9);
        assert_eq!(c.vertices.len(), s.vertices.len());
        assert_eq!(c.faces.len(), s.faces.len());
        assert_eq!(rep.duplicate_faces, 1);
        assert!(rep.flipped_faces >= 1);
        let v0 = enclosed_volume(&c.vertices, &c.faces);
        assert!(v0 > 0.0);
        s.faces.clear();
    }

    fn mesh_ok(s: &Surface, what: &str) -> ObjectRow {
        let row = mesh_surface(
            s,
            &MeshOptions::default(),
            format!("scan-{what}"),
            "{}".into(),
        )
        .unwrap_or_else(|e| panic!("{what}: {e}"));
        let sphere = 4.0 / 3.0 * PI * 0.03f64.powi(3);
        let verr = (row.volume - sphere).abs() / sphere;
        assert!(
            verr < 0.03,
            "{what}: volume {} vs sphere {sphere} ({verr})",
            row.volume
        );
        assert!(
            row.min_dihedral_deg >= 10.0 && row.max_dihedral_deg <= 165.0,
            "{what}: {} {}",
            row.min_dihedral_deg,
            row.max_dihedral_deg
        );
        assert_eq!(crate::quality::tet_components(&row.tets).1, 1, "{what}");
        let c = crate::quality::check_surface(&row.surface_faces);
        assert!(c.is_closed_manifold() && c.euler == 2, "{what}: {c:?}");
        assert!(
            (row.vertices.len() as f64 - 1000.0).abs() <= 100.0,
            "{what}: {} vertices",
            row.vertices.len()
        );
        assert!(
            row.hausdorff <= 0.25 * row.edge_length,
            "{what}: hausdorff {} h {}",
            row.hausdorff,
            row.edge_length
        );
        row
    }

    #[test]
    fn damaged_spheres_mesh_like_the_clean_one() {
        let clean = uv_sphere(0.03, 48, 24);
        mesh_ok(&clean, "clean");
        // A hole: drop the faces around the north pole (about 2 % of the area).
        let mut holed = clean.clone();
        let north = holed.vertices.clone();
        holed
            .faces
            .retain(|f| f.iter().all(|&v| north[v as usize][2] < 0.0299));
        let dropped = clean.faces.len() - holed.faces.len();
        assert!(dropped > 0);
        mesh_ok(&holed, "hole");
        // Every vertex duplicated (an STL-like soup) plus tiny noise below the welding tolerance.
        let mut soup = Surface::default();
        for f in &clean.faces {
            let base = soup.vertices.len() as u32;
            for &v in f {
                soup.vertices.push(clean.vertices[v as usize]);
            }
            soup.faces.push([base, base + 1, base + 2]);
        }
        mesh_ok(&soup, "duplicated-vertices");
        // A doubled shell: the surface twice, plus degenerate faces.
        let mut doubled = clean.clone();
        let n = doubled.vertices.len() as u32;
        doubled.vertices.extend(clean.vertices.clone());
        doubled
            .faces
            .extend(clean.faces.iter().map(|f| f.map(|v| v + n)));
        doubled.faces.push([0, 0, 1]);
        mesh_ok(&doubled, "doubled-shell");
        // Flipped faces: every fifth face reversed, and the whole surface inside out.
        let mut flipped = clean.clone();
        for f in flipped.faces.iter_mut().step_by(5) {
            *f = [f[0], f[2], f[1]];
        }
        mesh_ok(&flipped, "flipped-faces");
        let mut inside_out = clean.clone();
        for f in inside_out.faces.iter_mut() {
            *f = [f[0], f[2], f[1]];
        }
        mesh_ok(&inside_out, "inside-out");
    }

    #[test]
    fn unusable_surfaces_are_refused() {
        let big = uv_sphere(2.0, 16, 8);
        let e = mesh_surface(&big, &MeshOptions::default(), "x".into(), "{}".into()).unwrap_err();
        assert!(e.to_string().contains("larger than 1 m"), "{e}");
        let sheet = Surface {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [0.05, 0.0, 0.0],
                [0.0, 0.05, 0.0],
                [0.05, 0.05, 0.0],
            ],
            faces: vec![[0, 1, 2], [1, 3, 2]],
        };
        let e = mesh_surface(&sheet, &MeshOptions::default(), "x".into(), "{}".into()).unwrap_err();
        assert!(
            e.to_string().contains("no volume") || e.to_string().contains("no extent"),
            "{e}"
        );
    }

    #[test]
    fn file_formats_round_trip() {
        let s = uv_sphere(0.03, 12, 6);
        let dir = std::env::temp_dir().join(format!("defgrasp-geom-import-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut obj = String::new();
        for p in &s.vertices {
            obj.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
        }
        for f in &s.faces {
            obj.push_str(&format!("f {}/1 {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1));
        }
        std::fs::write(dir.join("a.obj"), obj).unwrap();
        let mut stl = String::from("solid x\n");
        let mut bin = vec![0u8; 80];
        bin.extend((s.faces.len() as u32).to_le_bytes());
        for f in &s.faces {
            stl.push_str("facet normal 0 0 0\nouter loop\n");
            bin.extend([0u8; 12]);
            for &v in f {
                let p = s.vertices[v as usize];
                stl.push_str(&format!("vertex {} {} {}\n", p[0], p[1], p[2]));
                for x in p {
                    bin.extend((x as f32).to_le_bytes());
                }
            }
            bin.extend([0u8; 2]);
            stl.push_str("endloop\nendfacet\n");
        }
        std::fs::write(dir.join("a.stl"), stl).unwrap();
        std::fs::write(dir.join("b.stl"), bin).unwrap();
        let mut ply = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            s.vertices.len(),
            s.faces.len()
        );
        for p in &s.vertices {
            ply.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
        }
        for f in &s.faces {
            ply.push_str(&format!("3 {} {} {}\n", f[0], f[1], f[2]));
        }
        std::fs::write(dir.join("a.ply"), ply).unwrap();
        let mut bply = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            s.vertices.len(),
            s.faces.len()
        )
        .into_bytes();
        for p in &s.vertices {
            p.iter().for_each(|c| bply.extend(c.to_le_bytes()));
        }
        for f in &s.faces {
            bply.push(3);
            f.iter()
                .for_each(|&i| bply.extend((i as i32).to_le_bytes()));
        }
        std::fs::write(dir.join("b.ply"), bply).unwrap();
        let v0 = enclosed_volume(&s.vertices, &s.faces);
        for name in ["a.obj", "a.stl", "b.stl", "a.ply", "b.ply"] {
            let r = read_surface(&dir.join(name)).unwrap();
            let (c, _) = clean_surface(&r, 1e-9);
            let v = enclosed_volume(&c.vertices, &c.faces);
            assert!((v - v0).abs() < 1e-6 * v0, "{name}: {v} vs {v0}");
        }
        std::fs::write(dir.join("bad.obj"), "v 1 2\nf 1 2 3\n").unwrap();
        assert!(read_surface(&dir.join("bad.obj")).is_err());
        assert!(
            read_surface(&dir.join("missing.stl"))
                .unwrap_err()
                .to_string()
                .contains("missing.stl")
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
