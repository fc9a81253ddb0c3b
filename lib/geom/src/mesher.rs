//! From an implicit solid to a finished, checked tet mesh: lattice spacing from the vertex
//! target, stuffing, largest component, crease snapping, guarded smoothing, topology and quality
//! checks, and the quality report of the `objects` table.

use defgrasp_core::schema::objects::ObjectRow;
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::TriMesh;

use crate::quality::{self, boundary_faces, check_surface, dihedral_range, mesh_volume, tet_components, tet_dihedral_range};
use crate::shape::{Crease, Shape};
use crate::stuffing::{Implicit, Lattice, stuff};

/// How finely to mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshOptions {
    /// Number of vertices to aim for (met within ±10 % unless a thin wall needs more).
    pub target_vertices: usize,
    /// Lattice edge length h (m); overrides `target_vertices` when set.
    pub edge_length: Option<f64>,
}

impl Default for MeshOptions {
    fn default() -> Self {
        MeshOptions { target_vertices: 1000, edge_length: None }
    }
}

/// Why an object could not be meshed.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("invalid shape: {0}")]
    InvalidShape(String),
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    #[error("walls {wall:.4} m thick are not resolved at edge length {h:.4} m; use --edge-length {needed:.4} or smaller")]
    WallsNotResolved { wall: f64, h: f64, needed: f64 },
    #[error("the mesh would have about {estimate} vertices (more than {limit}); use a coarser --edge-length")]
    TooLarge { estimate: usize, limit: usize },
    #[error("the meshed solid is broken: {0}")]
    Topology(String),
    #[error("{0}")]
    Input(String),
}

/// Largest vertex count meshgen produces.
pub const MAX_VERTICES: usize = 200_000;

/// Everything the mesher needs to know about the solid.
pub(crate) struct Domain<'a> {
    pub f: &'a dyn Implicit,
    /// Bounding box centre and half extents (m).
    pub center: [f64; 3],
    pub half: [f64; 3],
    pub aligned: [bool; 3],
    pub creases: Vec<Crease>,
    /// Closest point on the true surface.
    pub project: &'a (dyn Fn([f64; 3]) -> [f64; 3] + Sync),
    /// Unsigned distance to the true surface.
    pub distance: &'a (dyn Fn([f64; 3]) -> f64 + Sync),
    /// Reference volume (analytic or the input's enclosed volume), m³.
    pub volume: f64,
    pub min_wall: Option<f64>,
    /// Expected Euler characteristic of the boundary, when known.
    pub euler: Option<i64>,
}

/// A finished mesh with its quality report, in the domain's frame (not yet centred).
#[derive(Debug, Clone)]
pub(crate) struct Built {
    pub vertices: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub faces: Vec<[u32; 3]>,
    pub is_surface: Vec<bool>,
    pub h: f64,
    pub volume: f64,
    pub min_dihedral: f64,
    pub max_dihedral: f64,
    pub volume_error: f64,
    pub hausdorff: f64,
}

/// Meshes a primitive.
///
/// ```
/// use defgrasp_geom::{mesh_shape, MeshOptions, Shape};
/// let row = mesh_shape(&Shape::sphere(0.025), &MeshOptions::default()).unwrap();
/// assert!(row.min_dihedral_deg >= 10.0 && row.volume_error < 0.01);
/// ```
pub fn mesh_shape(shape: &Shape, opts: &MeshOptions) -> Result<ObjectRow, MeshError> {
    shape.validate().map_err(MeshError::InvalidShape)?;
    let project = |p: [f64; 3]| shape.project(p);
    let distance = |p: [f64; 3]| shape.sdf(p).abs();
    let dom = Domain {
        f: shape,
        center: [0.0; 3],
        half: shape.half_extents(),
        aligned: shape.aligned_axes(),
        creases: shape.creases(),
        project: &project,
        distance: &distance,
        volume: shape.volume(),
        min_wall: shape.min_wall(),
        euler: Some(shape.euler_characteristic()),
    };
    let b = mesh_domain(&dom, opts)?;
    Ok(into_row(b, shape.id(), shape.category().into(), shape.params_json()))
}

/// Centres a built mesh on its volume centroid and packs it into an `objects` row.
pub(crate) fn into_row(b: Built, object_id: String, category: String, params: String) -> ObjectRow {
    let mut c = [0.0; 3];
    let mut vol = 0.0;
    for t in &b.tets {
        let p = t.map(|v| b.vertices[v as usize]);
        let v = quality::tet_volume(p[0], p[1], p[2], p[3]);
        for d in 0..3 {
            c[d] += v * (p[0][d] + p[1][d] + p[2][d] + p[3][d]) / 4.0;
        }
        vol += v;
    }
    let c = c.map(|x| x / vol);
    let vertices = b.vertices.iter().map(|p| [p[0] - c[0], p[1] - c[1], p[2] - c[2]]).collect();
    ObjectRow {
        object_id,
        category,
        params,
        vertices,
        tets: b.tets,
        surface_faces: b.faces,
        is_surface: b.is_surface,
        volume: b.volume,
        min_dihedral_deg: b.min_dihedral,
        max_dihedral_deg: b.max_dihedral,
        volume_error: b.volume_error,
        hausdorff: b.hausdorff,
        edge_length: b.h,
    }
}

const MARGIN: usize = 2;

fn lattice_for(dom: &Domain, h: [f64; 3]) -> Lattice {
    let mut origin = [0.0; 3];
    let mut hh = [0.0; 3];
    let mut n = [0usize; 3];
    for d in 0..3 {
        let len = 2.0 * dom.half[d];
        let cells = if dom.aligned[d] { (len / h[d]).round().max(1.0) as usize } else { (len / h[d]).ceil() as usize };
        hh[d] = if dom.aligned[d] { len / cells as f64 } else { h[d] };
        // Unaligned axes: centre the lattice on the box so symmetric shapes mesh symmetrically.
        let slack = cells as f64 * hh[d] - len;
        origin[d] = dom.center[d] - dom.half[d] - 0.5 * slack - MARGIN as f64 * hh[d];
        n[d] = cells + 2 * MARGIN;
    }
    Lattice { origin, h: hh, n }
}

fn scale(dom: &Domain) -> f64 {
    dom.half.iter().copied().fold(0.0, f64::max)
}

/// Vertices a stuffing of `lat` would keep.
fn count_vertices(dom: &Domain, lat: &Lattice) -> usize {
    let s = stuff(dom.f, lat, 1e-12 * scale(dom));
    let mut used = vec![false; s.vertices.len()];
    for t in &s.tets {
        for &v in t {
            used[v as usize] = true;
        }
    }
    used.iter().filter(|&&u| u).count()
}

/// Lattice spacing meeting the vertex target (or the requested edge length).
fn choose_lattice(dom: &Domain, opts: &MeshOptions) -> Result<Lattice, MeshError> {
    if let Some(h) = opts.edge_length {
        if !(h.is_finite() && h > 0.0) {
            return Err(MeshError::InvalidOptions(format!("edge length must be positive, got {h}")));
        }
        return Ok(lattice_for(dom, [h; 3]));
    }
    let target = opts.target_vertices;
    if target < 20 {
        return Err(MeshError::InvalidOptions(format!("target of {target} vertices is too small (at least 20)")));
    }
    let t = target as f64;
    let mut h = (2.0 * dom.volume / t).cbrt();
    if dom.aligned.iter().all(|&a| a) {
        // Every axis aligned (cuboid): the count is a known function of the cell counts, so pick
        // the most isotropic cell counts whose count is within 4 % of the target.
        let len = dom.half.map(|b| 2.0 * b);
        let count = |n: [usize; 3]| {
            let [a, b, c] = n;
            (a + 1) * (b + 1) * (c + 1) + a * b * c + 2 * (a * b + b * c + c * a)
        };
        let mut best: Option<(f64, [usize; 3])> = None;
        for s in 0..60 {
            let hs = h * (0.7 + 0.01 * s as f64);
            let base = len.map(|l| (l / hs).round().max(1.0) as usize);
            for dx in 0..27 {
                let n = [0, 1, 2].map(|d| (base[d] as i64 + [(dx % 3) as i64, ((dx / 3) % 3) as i64, (dx / 9) as i64][d] - 1).max(1) as usize);
                let hk = [0, 1, 2].map(|d| len[d] / n[d] as f64);
                let aniso = hk.iter().copied().fold(0.0, f64::max) / hk.iter().copied().fold(f64::INFINITY, f64::min);
                let err = (count(n) as f64 - t).abs() / t;
                let score = if err <= 0.04 { aniso } else { 10.0 + err };
                if best.is_none_or(|(b, _)| score < b) {
                    best = Some((score, n));
                }
            }
        }
        let n = best.unwrap().1;
        return Ok(lattice_for(dom, [0, 1, 2].map(|d| len[d] / n[d] as f64)));
    }
    // Secant iteration on log N(h) ≈ a − 3 log h.
    let mut best: Option<(f64, Lattice)> = None;
    let mut prev: Option<(f64, f64)> = None;
    for _ in 0..10 {
        let lat = lattice_for(dom, [h; 3]);
        let n = count_vertices(dom, &lat) as f64;
        let err = (n - t).abs() / t;
        if best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, lat));
        }
        if err < 0.02 {
            break;
        }
        let slope = match prev {
            Some((ph, pn)) if (h.ln() - ph.ln()).abs() > 1e-9 => {
                let s = (n.ln() - pn.ln()) / (h.ln() - ph.ln());
                if s < -1.0 && s > -6.0 { s } else { -3.0 }
            }
            _ => -3.0,
        };
        prev = Some((h, n));
        h *= ((t.ln() - n.ln()) / slope).exp().clamp(0.7, 1.4);
    }
    Ok(best.unwrap().1)
}

/// The mesh pipeline on a domain.
pub(crate) fn mesh_domain(dom: &Domain, opts: &MeshOptions) -> Result<Built, MeshError> {
    let mut lat = choose_lattice(dom, opts)?;
    let hmax = lat.h.iter().copied().fold(0.0, f64::max);
    // Thin walls: refine until the wall is resolved (about two lattice cells across).
    if let Some(t) = dom.min_wall {
        let need = t / 2.0;
        if hmax > need {
            lat = lattice_for(dom, [need; 3]);
        }
    }
    let mut attempts = 0;
    loop {
        let estimate = lat.n.iter().map(|&k| k.saturating_sub(2 * MARGIN) as f64).product::<f64>() * 2.0;
        if estimate as usize > MAX_VERTICES {
            return Err(MeshError::TooLarge { estimate: estimate as usize, limit: MAX_VERTICES });
        }
        match build(dom, &lat) {
            Ok(b) => return Ok(b),
            Err(e) if dom.min_wall.is_some() && attempts < 3 => {
                let _ = e;
                attempts += 1;
                let h = lat.h.iter().copied().fold(0.0, f64::max) * 0.8;
                lat = lattice_for(dom, [h; 3]);
            }
            Err(e) => {
                if let (Some(wall), MeshError::Topology(_)) = (dom.min_wall, &e) {
                    let h = lat.h.iter().copied().fold(0.0, f64::max);
                    return Err(MeshError::WallsNotResolved { wall, h, needed: 0.5 * h });
                }
                return Err(e);
            }
        }
    }
}

/// Stuffs one lattice and finishes the mesh.
fn build(dom: &Domain, lat: &Lattice) -> Result<Built, MeshError> {
    let h = lat.h.iter().copied().fold(0.0, f64::max);
    let l = scale(dom);
    let s = stuff(dom.f, lat, 1e-12 * l);
    if s.tets.is_empty() {
        return Err(MeshError::Topology("no tetrahedra inside the surface (object smaller than the lattice cell?)".into()));
    }
    // Largest face-connected component, compacted.
    let (label, ncomp) = tet_components(&s.tets);
    let mut size = vec![0usize; ncomp];
    for &c in &label {
        size[c] += 1;
    }
    let keep = (0..ncomp).max_by_key(|&c| (size[c], usize::MAX - c)).unwrap();
    let mut remap = vec![u32::MAX; s.vertices.len()];
    let mut vertices = Vec::new();
    let mut on_surface = Vec::new();
    let mut tets = Vec::with_capacity(size[keep]);
    for (t, &c) in s.tets.iter().zip(&label) {
        if c != keep {
            continue;
        }
        tets.push(t.map(|v| {
            if remap[v as usize] == u32::MAX {
                remap[v as usize] = vertices.len() as u32;
                vertices.push(s.vertices[v as usize]);
                on_surface.push(s.on_surface[v as usize]);
            }
            remap[v as usize]
        }));
    }
    let faces = boundary_faces(&tets);
    let mut is_surface = vec![false; vertices.len()];
    for f in &faces {
        for &v in f {
            is_surface[v as usize] = true;
        }
    }
    let adj = vertex_tets(vertices.len(), &tets);
    let mut fixed = vec![false; vertices.len()];
    snap_creases(dom, &mut vertices, &tets, &adj, &is_surface, &mut fixed, h, l);
    smooth(dom, &mut vertices, &tets, &faces, &adj, &is_surface, &fixed);

    // Checks: positive tets, one component, closed outward manifold of the expected genus.
    let vol_min = tets.iter().map(|t| quality::tet_volume_of(&vertices, t)).fold(f64::INFINITY, f64::min);
    if vol_min <= 1e-12 * h.powi(3) {
        return Err(MeshError::Topology(format!("a tet has non-positive volume {vol_min:e} m³")));
    }
    if ncomp > 1 && size.iter().enumerate().any(|(c, &n)| c != keep && n * 20 > size[keep]) {
        return Err(MeshError::Topology(format!("the solid falls apart into {ncomp} pieces at this resolution")));
    }
    let check = check_surface(&faces);
    if !check.is_closed_manifold() {
        return Err(MeshError::Topology(format!("boundary is not a closed 2-manifold: {check:?}")));
    }
    if let Some(e) = dom.euler {
        if check.euler != e {
            return Err(MeshError::Topology(format!("boundary has Euler characteristic {} instead of {e} (perforated wall?)", check.euler)));
        }
    }
    let volume = mesh_volume(&vertices, &tets);
    let (min_dihedral, max_dihedral) = dihedral_range(&vertices, &tets);
    let volume_error = (volume - dom.volume).abs() / dom.volume;
    let hausdorff = hausdorff(dom, &vertices, &faces, h);
    Ok(Built { vertices, tets, faces, is_surface, h, volume, min_dihedral, max_dihedral, volume_error, hausdorff })
}

pub(crate) fn vertex_tets(nv: usize, tets: &[[u32; 4]]) -> Vec<Vec<u32>> {
    let mut adj = vec![Vec::new(); nv];
    for (i, t) in tets.iter().enumerate() {
        for &v in t {
            adj[v as usize].push(i as u32);
        }
    }
    adj
}

/// Worst local quality around a vertex: (min dihedral, max dihedral, min volume).
fn star_quality(v: usize, pos: &[[f64; 3]], tets: &[[u32; 4]], adj: &[Vec<u32>]) -> (f64, f64, f64) {
    let mut r = (180.0f64, 0.0f64, f64::INFINITY);
    for &ti in &adj[v] {
        let t = tets[ti as usize];
        let p = t.map(|w| pos[w as usize]);
        let vol = quality::tet_volume(p[0], p[1], p[2], p[3]);
        let (a, b) = if vol > 0.0 { tet_dihedral_range(p) } else { (0.0, 180.0) };
        r = (r.0.min(a), r.1.max(b), r.2.min(vol));
    }
    r
}

fn badness(q: (f64, f64, f64)) -> f64 {
    // Distance from the angle targets, in degrees (lower is better).
    if q.2 <= 0.0 { f64::INFINITY } else { (180.0 - q.1).min(q.0) }
}

/// Moves boundary vertices near a sharp crease onto it, keeping every tet's quality acceptable.
#[allow(clippy::too_many_arguments)]
fn snap_creases(
    dom: &Domain,
    pos: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    adj: &[Vec<u32>],
    is_surface: &[bool],
    fixed: &mut [bool],
    h: f64,
    l: f64,
) {
    if dom.creases.is_empty() {
        return;
    }
    let mut cand: Vec<(f64, usize, [f64; 3])> = Vec::new();
    for v in 0..pos.len() {
        if !is_surface[v] {
            continue;
        }
        let mut best: Option<(f64, [f64; 3])> = None;
        for c in &dom.creases {
            let cp = c.closest(pos[v]);
            let d = quality::norm(quality::sub(cp, pos[v]));
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, cp));
            }
        }
        if let Some((d, cp)) = best {
            if d <= 1e-9 * l {
                fixed[v] = true;
            } else if d < 0.55 * h {
                cand.push((d, v, cp));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut snapped: Vec<[f64; 3]> = pos.iter().enumerate().filter(|(v, _)| fixed[*v]).map(|(_, p)| *p).collect();
    for (_, v, cp) in cand {
        if snapped.iter().any(|s| quality::norm(quality::sub(*s, cp)) < 0.4 * h) {
            continue;
        }
        let old = pos[v];
        let q0 = star_quality(v, pos, tets, adj);
        pos[v] = cp;
        let q1 = star_quality(v, pos, tets, adj);
        if q1.2 > 1e-9 * h.powi(3) && q1.0 >= q0.0.min(9.0) && q1.1 <= q0.1.max(168.0) {
            fixed[v] = true;
            snapped.push(cp);
        } else {
            pos[v] = old;
        }
    }
}

/// Guarded smoothing of vertices in poorly shaped tets: a move is kept only when the worst angle
/// of the vertex's star improves and nothing inverts. Boundary vertices move to the projection of
/// their boundary neighbours' centroid onto the true surface; crease vertices stay.
fn smooth(
    dom: &Domain,
    pos: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    faces: &[[u32; 3]],
    adj: &[Vec<u32>],
    is_surface: &[bool],
    fixed: &[bool],
) {
    let nv = pos.len();
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for t in tets {
        for &a in t {
            for &b in t {
                if a != b {
                    nbr[a as usize].push(b);
                }
            }
        }
    }
    let mut bnbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for f in faces {
        for &a in f {
            for &b in f {
                if a != b {
                    bnbr[a as usize].push(b);
                }
            }
        }
    }
    for list in nbr.iter_mut().chain(bnbr.iter_mut()) {
        list.sort_unstable();
        list.dedup();
    }
    for _pass in 0..8 {
        let mut moved = 0;
        for v in 0..nv {
            if fixed[v] {
                continue;
            }
            let q0 = star_quality(v, pos, tets, adj);
            if q0.0 >= 15.0 && q0.1 <= 160.0 {
                continue;
            }
            let list = if is_surface[v] { &bnbr[v] } else { &nbr[v] };
            if list.is_empty() {
                continue;
            }
            let mut c = [0.0; 3];
            for &w in list {
                for d in 0..3 {
                    c[d] += pos[w as usize][d];
                }
            }
            let c = c.map(|x| x / list.len() as f64);
            let old = pos[v];
            let mut best = (badness(q0), old);
            for step in [1.0, 0.5, 0.25] {
                let mut p = [0, 1, 2].map(|d| old[d] + step * (c[d] - old[d]));
                if is_surface[v] {
                    p = (dom.project)(p);
                }
                pos[v] = p;
                let b = badness(star_quality(v, pos, tets, adj));
                if b > best.0 + 1e-9 {
                    best = (b, p);
                }
            }
            pos[v] = best.1;
            if best.1 != old {
                moved += 1;
            }
        }
        if moved == 0 {
            break;
        }
    }
}

/// Two-sided Hausdorff distance between the mesh boundary and the true surface, sampled at the
/// boundary vertices, edge midpoints and face centroids (mesh → surface) and at their projections
/// onto the surface plus points along the creases (surface → mesh).
fn hausdorff(dom: &Domain, pos: &[[f64; 3]], faces: &[[u32; 3]], h: f64) -> f64 {
    let mut samples: Vec<[f64; 3]> = Vec::with_capacity(faces.len() * 4);
    for f in faces {
        let p = f.map(|v| pos[v as usize]);
        samples.push(p[0]);
        for k in 0..3 {
            let (a, b) = (p[k], p[(k + 1) % 3]);
            samples.push([0, 1, 2].map(|d| 0.5 * (a[d] + b[d])));
        }
        samples.push([0, 1, 2].map(|d| (p[0][d] + p[1][d] + p[2][d]) / 3.0));
    }
    use rayon::prelude::*;
    let a = samples.par_iter().map(|&p| (dom.distance)(p)).reduce(|| 0.0, f64::max);
    let mut truth: Vec<[f64; 3]> = samples.par_iter().map(|&p| (dom.project)(p)).collect();
    for c in &dom.creases {
        truth.extend(c.samples(0.25 * h));
    }
    let mesh = match TriMesh::new(pos.iter().map(|p| Vector::new(p[0], p[1], p[2])).collect(), faces.to_vec()) {
        Ok(m) => m,
        Err(_) => return f64::NAN,
    };
    let b = truth
        .par_iter()
        .map(|p| mesh.distance_to_local_point(Vector::new(p[0], p[1], p[2]), false))
        .reduce(|| 0.0, f64::max);
    a.max(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuboid_count_formula_matches_the_stuffing() {
        let shape = Shape::Cuboid { size: [0.05, 0.04, 0.03] };
        let project = |p: [f64; 3]| shape.project(p);
        let distance = |p: [f64; 3]| shape.sdf(p).abs();
        let dom = Domain {
            f: &shape,
            center: [0.0; 3],
            half: shape.half_extents(),
            aligned: shape.aligned_axes(),
            creases: shape.creases(),
            project: &project,
            distance: &distance,
            volume: shape.volume(),
            min_wall: None,
            euler: Some(2),
        };
        let lat = lattice_for(&dom, [0.05 / 7.0, 0.04 / 6.0, 0.03 / 5.0]);
        let (a, b, c) = (7, 6, 5);
        assert_eq!(count_vertices(&dom, &lat), (a + 1) * (b + 1) * (c + 1) + a * b * c + 2 * (a * b + b * c + c * a));
    }
}
