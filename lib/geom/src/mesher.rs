//! From an implicit solid to a finished, checked tet mesh: lattice spacing from the vertex
//! target, stuffing, largest component, crease snapping, guarded smoothing, topology and quality
//! checks, and the quality report of the `objects` table.

use defgrasp_core::schema::objects::ObjectRow;
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::TriMesh;

use crate::grading::{Refinement, Refiner};
use crate::quality::{
    self, boundary_faces, check_surface, dihedral_range, mesh_volume, tet_components,
    tet_dihedral_range,
};
use crate::shape::{Crease, Shape};
use crate::stuffing::{Implicit, Lattice, stuff};

/// How finely to mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshOptions {
    /// Number of vertices to aim for (met within ±10 % unless a thin wall needs more); it sets
    /// the lattice, before any refinement.
    pub target_vertices: usize,
    /// Lattice edge length h (m); overrides `target_vertices` when set.
    pub edge_length: Option<f64>,
    /// Points to grade the mesh towards (none: uniform).
    pub refine: Vec<Refinement>,
    /// Growth of the wanted edge length with distance from a refinement point (m per m).
    pub grading: f64,
}

/// Default [`MeshOptions::grading`]: the edge length grows by 0.3 m per metre from a point.
pub const DEFAULT_GRADING: f64 = 0.3;

impl Default for MeshOptions {
    fn default() -> Self {
        MeshOptions {
            target_vertices: 1000,
            edge_length: None,
            refine: Vec::new(),
            grading: DEFAULT_GRADING,
        }
    }
}

/// Why an object could not be meshed.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("invalid shape: {0}")]
    InvalidShape(String),
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    #[error(
        "walls {wall:.4} m thick are not resolved at edge length {h:.4} m; use --edge-length {needed:.4} or smaller"
    )]
    WallsNotResolved { wall: f64, h: f64, needed: f64 },
    #[error(
        "the mesh would have about {estimate} vertices (more than {limit}); use a coarser --edge-length"
    )]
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
    /// Offset curved-surface vertices outward so the mesh volume matches `volume` (needs a
    /// signed `f`).
    pub match_volume: bool,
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
        match_volume: true,
    };
    let b = mesh_domain(&dom, opts)?;
    Ok(into_row(
        b,
        shape.id(),
        shape.category().into(),
        shape.params_json(),
    ))
}

/// Centres a built mesh on its volume centroid and packs it into an `objects` row.
pub(crate) fn into_row(b: Built, object_id: String, category: String, params: String) -> ObjectRow {
    let c = centroid(&b.vertices, &b.tets);
    let vertices = b
        .vertices
        .iter()
        .map(|p| [p[0] - c[0], p[1] - c[1], p[2] - c[2]])
        .collect();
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
/// Boundary vertices within this many edge lengths of a crease may snap onto it ...
const SNAP_RADIUS: f64 = 1.0;
/// Lattice cells across the thinnest wall (coarser lattices can perforate it).
pub const WALL_CELLS: f64 = 1.6;
/// ... unless an earlier snapped vertex lies within this many edge lengths of the target.
const SNAP_SPACING: f64 = 0.45;

fn lattice_for(dom: &Domain, h: [f64; 3]) -> Lattice {
    lattice_shifted(dom, h, 0.0)
}

/// [`lattice_for`] with unaligned axes shifted by `shift` cells off centre (a second knob on the
/// vertex count: symmetric shapes on a centred lattice gain vertices in whole symmetric shells).
fn lattice_shifted(dom: &Domain, h: [f64; 3], shift: f64) -> Lattice {
    let mut origin = [0.0; 3];
    let mut hh = [0.0; 3];
    let mut n = [0usize; 3];
    for d in 0..3 {
        let len = 2.0 * dom.half[d];
        let cells = if dom.aligned[d] {
            (len / h[d]).round().max(1.0) as usize
        } else {
            (len / h[d]).ceil() as usize
        };
        hh[d] = if dom.aligned[d] {
            len / cells as f64
        } else {
            h[d]
        };
        // Unaligned axes: centre the lattice on the box so symmetric shapes mesh symmetrically.
        let slack = cells as f64 * hh[d] - len;
        let extra = if dom.aligned[d] || shift == 0.0 { 0 } else { 1 };
        origin[d] = dom.center[d]
            - dom.half[d]
            - 0.5 * slack
            - (MARGIN as f64 + if extra > 0 { shift } else { 0.0 }) * hh[d];
        n[d] = cells + 2 * MARGIN + extra;
    }
    Lattice { origin, h: hh, n }
}

fn scale(dom: &Domain) -> f64 {
    dom.half.iter().copied().fold(0.0, f64::max)
}

/// Vertices a stuffing of `lat` would keep (about).
fn count_vertices(dom: &Domain, lat: &Lattice) -> usize {
    crate::stuffing::count_vertices(dom.f, lat, 1e-12 * scale(dom))
}

/// Relative vertex-count error at which the lattice search stops looking (the target is ±10 %).
const COUNT_OK: f64 = 0.05;

/// Lattice spacing meeting the vertex target (or the requested edge length); unaligned spacings
/// stay at or below `cap` (a thin wall's need) and aligned axes get enough cells for it.
fn choose_lattice(dom: &Domain, opts: &MeshOptions, cap: f64) -> Result<Lattice, MeshError> {
    if let Some(h) = opts.edge_length {
        if !(h.is_finite() && h > 0.0) {
            return Err(MeshError::InvalidOptions(format!(
                "edge length must be positive, got {h}"
            )));
        }
        return Ok(lattice_for(dom, [h; 3]));
    }
    let target = opts.target_vertices;
    if target < 20 {
        return Err(MeshError::InvalidOptions(format!(
            "target of {target} vertices is too small (at least 20)"
        )));
    }
    let t = target as f64;
    let h = (2.0 * dom.volume / t).cbrt();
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
                let n = [0, 1, 2].map(|d| {
                    (base[d] as i64 + [(dx % 3) as i64, ((dx / 3) % 3) as i64, (dx / 9) as i64][d]
                        - 1)
                    .max(1) as usize
                });
                let hk = [0, 1, 2].map(|d| len[d] / n[d] as f64);
                let aniso = hk.iter().copied().fold(0.0, f64::max)
                    / hk.iter().copied().fold(f64::INFINITY, f64::min);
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
    // Secant iteration on log N(h) ≈ a − 3 log h over the unaligned spacing, with the cell
    // counts of aligned axes held fixed (they make N jump); up to three such counts are tried.
    let h0 = h;
    let len = dom.half.map(|b| 2.0 * b);
    let mut best: Option<(f64, Lattice)> = None;
    for shift in [0i64, -1, 1] {
        let cells =
            len.map(|l| (((l / h0).round() as i64 + shift).max(1) as f64).max((l / cap).ceil()));
        let fixed_h = |d: usize| len[d] / cells[d];
        let haligned = (0..3)
            .filter(|&d| dom.aligned[d])
            .map(fixed_h)
            .fold(f64::NAN, f64::max);
        let mut h = if haligned.is_nan() { h0 } else { haligned };
        let mut prev: Option<(f64, f64)> = None;
        let (mut lo_h, mut hi_h) = (0.0f64, f64::INFINITY);
        for _ in 0..8 {
            if !haligned.is_nan() {
                h = h.clamp(0.75 * haligned, 1.33 * haligned);
            }
            h = h.min(cap);
            let lat = lattice_for(
                dom,
                [0, 1, 2].map(|d| if dom.aligned[d] { fixed_h(d) } else { h }),
            );
            let n = count_vertices(dom, &lat) as f64;
            let err = (n - t).abs() / t;
            if best.as_ref().is_none_or(|(e, _)| err < *e) {
                best = Some((err, lat));
            }
            if err < 0.03 {
                break;
            }
            let slope = match prev {
                Some((ph, pn)) if (h.ln() - ph.ln()).abs() > 1e-9 => {
                    let s = (n.ln() - pn.ln()) / (h.ln() - ph.ln());
                    if s < -0.5 && s > -6.0 { s } else { -2.0 }
                }
                _ => -2.0,
            };
            // Keep a bracket [h giving too many, h giving too few] and bisect when the secant
            // step leaves it (N(h) is a step function at small cell counts).
            if n > t {
                lo_h = lo_h.max(h);
            } else {
                hi_h = hi_h.min(h);
            }
            let mut hn = h * ((t.ln() - n.ln()) / slope).exp().clamp(0.7, 1.4);
            if hi_h.is_finite() && lo_h > 0.0 && !(hn > lo_h && hn < hi_h) {
                hn = 0.5 * (lo_h + hi_h);
            }
            // the same limits as at the top of the loop: a step they undo is no step
            if !haligned.is_nan() {
                hn = hn.clamp(0.75 * haligned, 1.33 * haligned);
            }
            hn = hn.min(cap);
            if (hn - h).abs() < 1e-6 * h {
                break;
            }
            prev = Some((h, n));
            h = hn;
        }
        if best.as_ref().is_some_and(|(e, _)| *e < COUNT_OK) || haligned.is_nan() {
            break;
        }
    }
    // Still off: the count jumps over the target; try shifted lattices near the best spacing.
    if best.as_ref().is_some_and(|(e, _)| *e >= COUNT_OK) {
        let base = best.as_ref().unwrap().1;
        for shift in [0.25, 0.5, 0.125, 0.375] {
            for f in [1.0, 0.98, 1.02, 0.96, 1.04] {
                let hs = [0, 1, 2].map(|d| {
                    if dom.aligned[d] {
                        base.h[d]
                    } else {
                        (base.h[d] * f).min(cap)
                    }
                });
                let lat = lattice_shifted(dom, hs, shift);
                let err = (count_vertices(dom, &lat) as f64 - t).abs() / t;
                if err < best.as_ref().unwrap().0 {
                    best = Some((err, lat));
                }
            }
            if best.as_ref().unwrap().0 < COUNT_OK {
                break;
            }
        }
    }
    Ok(best.unwrap().1)
}

/// The mesh pipeline on a domain.
pub(crate) fn mesh_domain(dom: &Domain, opts: &MeshOptions) -> Result<Built, MeshError> {
    if opts.refine.is_empty() {
        return mesh_uniform(dom, opts);
    }
    check_refinement(opts)?;
    let b = mesh_uniform(dom, opts)?;
    grade(dom, b, opts)
}

/// A positive grading and finite points with positive sizes.
fn check_refinement(opts: &MeshOptions) -> Result<(), MeshError> {
    if !(opts.grading.is_finite() && opts.grading > 0.0) {
        return Err(MeshError::InvalidOptions(format!(
            "the grading must be a positive number, got {}",
            opts.grading
        )));
    }
    if let Some(r) = opts
        .refine
        .iter()
        .find(|r| !(r.size.is_finite() && r.size > 0.0) || r.center.iter().any(|x| !x.is_finite()))
    {
        return Err(MeshError::InvalidOptions(format!(
            "a refinement needs a finite point and a positive size, got {:?} with size {}",
            r.center, r.size
        )));
    }
    Ok(())
}

/// Refines a finished mesh towards `opts.refine` and re-measures it.
fn grade(dom: &Domain, b: Built, opts: &MeshOptions) -> Result<Built, MeshError> {
    // The points are in the output's frame, centred on the volume centroid.
    let c = centroid(&b.vertices, &b.tets);
    let refine: Vec<Refinement> = opts
        .refine
        .iter()
        .map(|r| Refinement {
            center: [0, 1, 2].map(|d| r.center[d] + c[d]),
            size: r.size,
        })
        .collect();
    let mut m = Refiner::new(dom, b.vertices, b.tets, b.faces);
    let new = m
        .refine(&refine, opts.grading, b.h, MAX_VERTICES)
        .map_err(|e| match e {
            MeshError::TooLarge { limit, .. } => MeshError::InvalidOptions(format!(
                "the refinement grows the mesh past {limit} vertices; use a larger size or grading"
            )),
            e => e,
        })?;
    let Refiner {
        mut pos,
        tets,
        faces,
        vtets: adj,
        ..
    } = m;
    let is_surface = surface_flags(pos.len(), &faces);
    // Boundary vertices stay where the bisection put them; new interior ones are smoothed.
    let new: Vec<u32> = new.filter(|&v| !is_surface[v as usize]).collect();
    smooth_some(
        dom,
        &mut pos,
        &tets,
        &faces,
        &adj,
        &is_surface,
        &is_surface,
        Some(&new),
    );
    check_positive(&pos, &tets, b.h, "refinement left a tet with")?;
    Ok(measured(dom, pos, tets, faces, is_surface, b.h))
}

/// Whether each of `n` vertices is on one of the boundary `faces`.
fn surface_flags(n: usize, faces: &[[u32; 3]]) -> Vec<bool> {
    let mut is_surface = vec![false; n];
    for f in faces {
        for &v in f {
            is_surface[v as usize] = true;
        }
    }
    is_surface
}

/// A finished mesh with its quality report: volume and its error, dihedral range, Hausdorff
/// distance to the true surface.
fn measured(
    dom: &Domain,
    vertices: Vec<[f64; 3]>,
    tets: Vec<[u32; 4]>,
    faces: Vec<[u32; 3]>,
    is_surface: Vec<bool>,
    h: f64,
) -> Built {
    let volume = mesh_volume(&vertices, &tets);
    let (min_dihedral, max_dihedral) = dihedral_range(&vertices, &tets);
    let hausdorff = hausdorff(dom, &vertices, &faces, h);
    Built {
        vertices,
        tets,
        faces,
        is_surface,
        h,
        volume,
        min_dihedral,
        max_dihedral,
        volume_error: (volume - dom.volume).abs() / dom.volume,
        hausdorff,
    }
}

/// Fails with `what` when a tet's volume is not positive (relative to the lattice cell h³).
fn check_positive(
    vertices: &[[f64; 3]],
    tets: &[[u32; 4]],
    h: f64,
    what: &str,
) -> Result<(), MeshError> {
    let vol_min = tets
        .iter()
        .map(|t| quality::tet_volume_of(vertices, t))
        .fold(f64::INFINITY, f64::min);
    if vol_min <= 1e-12 * h.powi(3) {
        return Err(MeshError::Topology(format!(
            "{what} non-positive volume {vol_min:e} m³"
        )));
    }
    Ok(())
}

/// The volume centroid of a tet mesh.
fn centroid(vertices: &[[f64; 3]], tets: &[[u32; 4]]) -> [f64; 3] {
    let mut c = [0.0; 3];
    let mut vol = 0.0;
    for t in tets {
        let p = t.map(|v| vertices[v as usize]);
        let v = quality::tet_volume(p[0], p[1], p[2], p[3]);
        for d in 0..3 {
            c[d] += v * (p[0][d] + p[1][d] + p[2][d] + p[3][d]) / 4.0;
        }
        vol += v;
    }
    c.map(|x| x / vol)
}

/// The mesh pipeline on a uniform lattice.
fn mesh_uniform(dom: &Domain, opts: &MeshOptions) -> Result<Built, MeshError> {
    // Thin walls need about two lattice cells across.
    let need = dom.min_wall.map(|t| t / WALL_CELLS);
    let mut lat = match (need, opts.edge_length) {
        (Some(need), None) => {
            // Refine automatically, unless that multiplies the requested size beyond reason.
            let estimate = 2.6 * dom.volume / need.powi(3);
            if estimate > 8.0 * opts.target_vertices as f64 {
                let lat = choose_lattice(dom, opts, f64::INFINITY)?;
                return Err(MeshError::WallsNotResolved {
                    wall: dom.min_wall.unwrap(),
                    h: lat.h.iter().copied().fold(0.0, f64::max),
                    needed: need,
                });
            }
            choose_lattice(dom, opts, need)?
        }
        _ => choose_lattice(dom, opts, f64::INFINITY)?,
    };
    // An explicit edge length coarser than the wall needs is refined on the axes that need it;
    // aligned axes keep a whole number of cells.
    if let Some(need) = need
        && lat.h.iter().any(|&h| h > need * (1.0 + 1e-9))
    {
        let h = [0, 1, 2].map(|d| {
            let hd = lat.h[d].min(need);
            if dom.aligned[d] {
                let len = 2.0 * dom.half[d];
                len / (len / hd).ceil()
            } else {
                hd
            }
        });
        lat = lattice_for(dom, h);
    }
    let mut attempts = 0;
    loop {
        let estimate = lat
            .n
            .iter()
            .map(|&k| k.saturating_sub(2 * MARGIN) as f64)
            .product::<f64>()
            * 2.0;
        if estimate as usize > MAX_VERTICES {
            return Err(MeshError::TooLarge {
                estimate: estimate as usize,
                limit: MAX_VERTICES,
            });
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
                    return Err(MeshError::WallsNotResolved {
                        wall,
                        h,
                        needed: 0.5 * h,
                    });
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
        return Err(MeshError::Topology(
            "no tetrahedra inside the surface (object smaller than the lattice cell?)".into(),
        ));
    }
    // Largest face-connected component, compacted.
    let (label, ncomp) = tet_components(&s.tets);
    let mut size = vec![0usize; ncomp];
    for &c in &label {
        size[c] += 1;
    }
    let keep = (0..ncomp)
        .max_by_key(|&c| (size[c], usize::MAX - c))
        .unwrap();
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
    let mut faces = boundary_faces(&tets);
    let mut is_surface = surface_flags(vertices.len(), &faces);
    let mut adj = vertex_tets(vertices.len(), &tets);
    let mut fixed = vec![false; vertices.len()];
    smooth(dom, &mut vertices, &tets, &faces, &adj, &is_surface, &fixed);
    let before_snap = vertices.clone();
    let on_crease = fixed.clone();
    snap_creases(
        dom,
        &mut vertices,
        &tets,
        &adj,
        &faces,
        &is_surface,
        &mut fixed,
        h,
        l,
    );
    smooth(dom, &mut vertices, &tets, &faces, &adj, &is_surface, &fixed);
    // Where a snap left a tet outside the angle targets, undo the snaps of its vertices.
    let mut undone = false;
    for t in &tets {
        let (lo, hi) = tet_dihedral_range(t.map(|v| vertices[v as usize]));
        if lo >= 10.0 && hi <= 165.0 {
            continue;
        }
        for &v in t {
            let v = v as usize;
            if fixed[v] && !on_crease[v] {
                let q0 = badness(star_quality(v, &vertices, &tets, &adj));
                let snapped = vertices[v];
                vertices[v] = before_snap[v];
                if badness(star_quality(v, &vertices, &tets, &adj)) > q0 {
                    fixed[v] = false;
                    undone = true;
                } else {
                    vertices[v] = snapped;
                }
            }
        }
    }
    if undone {
        smooth(dom, &mut vertices, &tets, &faces, &adj, &is_surface, &fixed);
    }
    fill_gaps(
        dom,
        &mut vertices,
        &mut tets,
        &mut faces,
        &mut adj,
        &mut is_surface,
        &mut fixed,
        h,
    );
    if dom.match_volume {
        match_volume(dom, &mut vertices, &tets, &faces, &adj, &fixed);
    }

    // Checks: positive tets, one component, closed outward manifold of the expected genus.
    check_positive(&vertices, &tets, h, "a tet has")?;
    if ncomp > 1
        && size
            .iter()
            .enumerate()
            .any(|(c, &n)| c != keep && n * 20 > size[keep])
    {
        return Err(MeshError::Topology(format!(
            "the solid falls apart into {ncomp} pieces at this resolution"
        )));
    }
    let check = check_surface(&faces);
    if !check.is_closed_manifold() {
        return Err(MeshError::Topology(format!(
            "boundary is not a closed 2-manifold: {check:?}"
        )));
    }
    if let Some(e) = dom.euler
        && check.euler != e
    {
        return Err(MeshError::Topology(format!(
            "boundary has Euler characteristic {} instead of {e} (perforated wall?)",
            check.euler
        )));
    }
    Ok(measured(dom, vertices, tets, faces, is_surface, h))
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
fn star_quality(
    v: usize,
    pos: &[[f64; 3]],
    tets: &[[u32; 4]],
    adj: &[Vec<u32>],
) -> (f64, f64, f64) {
    let mut r = (180.0f64, 0.0f64, f64::INFINITY);
    for &ti in &adj[v] {
        let t = tets[ti as usize];
        let p = t.map(|w| pos[w as usize]);
        let vol = quality::tet_volume(p[0], p[1], p[2], p[3]);
        let (a, b) = if vol > 0.0 {
            tet_dihedral_range(p)
        } else {
            (0.0, 180.0)
        };
        r = (r.0.min(a), r.1.max(b), r.2.min(vol));
    }
    r
}

fn badness(q: (f64, f64, f64)) -> f64 {
    // Worst angle margin in degrees (higher is better); inverted is worst of all.
    if q.2 <= 0.0 {
        f64::NEG_INFINITY
    } else {
        (180.0 - q.1).min(q.0)
    }
}

/// Moves boundary vertices near a sharp crease onto it, keeping every tet's quality acceptable.
#[allow(clippy::too_many_arguments)]
fn snap_creases(
    dom: &Domain,
    pos: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    adj: &[Vec<u32>],
    faces: &[[u32; 3]],
    is_surface: &[bool],
    fixed: &mut [bool],
    h: f64,
    l: f64,
) {
    if dom.creases.is_empty() {
        return;
    }
    // Corners (crease segment ends) first, each onto its nearest boundary vertex, then the
    // creases themselves.
    let mut corners: Vec<[f64; 3]> = Vec::new();
    for c in &dom.creases {
        if let Crease::Segment { a, b } = *c {
            for p in [a, b] {
                if !corners
                    .iter()
                    .any(|q| quality::norm(quality::sub(*q, p)) < 1e-12 * l)
                {
                    corners.push(p);
                }
            }
        }
    }
    for &cp in &corners {
        let mut near: Vec<(f64, usize)> = (0..pos.len())
            .filter(|&v| is_surface[v])
            .map(|v| (quality::norm(quality::sub(cp, pos[v])), v))
            .filter(|&(d, _)| d < 1.2 * h)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (d, v) in near {
            if fixed[v] && d > 1e-9 * l {
                continue;
            }
            if d <= 1e-9 * l {
                fixed[v] = true;
                break;
            }
            let old = pos[v];
            let q0 = star_quality(v, pos, tets, adj);
            pos[v] = cp;
            let q1 = star_quality(v, pos, tets, adj);
            if q1.2 > 1e-9 * h.powi(3) && q1.0 >= q0.0.min(6.0) {
                fixed[v] = true;
                break;
            }
            pos[v] = old;
        }
    }
    let mut cand: Vec<(f64, usize, [f64; 3])> = Vec::new();
    for v in 0..pos.len() {
        if !is_surface[v] || fixed[v] {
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
            } else if d < SNAP_RADIUS * h {
                cand.push((d, v, cp));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut snapped: Vec<[f64; 3]> = pos
        .iter()
        .enumerate()
        .filter(|(v, _)| fixed[*v])
        .map(|(_, p)| *p)
        .collect();
    for (_, v, cp) in cand {
        if snapped
            .iter()
            .any(|s| quality::norm(quality::sub(*s, cp)) < SNAP_SPACING * h)
        {
            continue;
        }
        let old = pos[v];
        let q0 = star_quality(v, pos, tets, adj);
        pos[v] = cp;
        let q1 = star_quality(v, pos, tets, adj);
        if q1.2 > 1e-9 * h.powi(3) && q1.0 >= q0.0.min(7.0) && q1.1 <= q0.1.max(170.0) {
            fixed[v] = true;
            snapped.push(cp);
        } else {
            pos[v] = old;
        }
    }
    // Gaps: crease points farther than 0.1 h from every boundary edge whose two ends are both
    // on creases get the nearest free boundary vertex moved onto them (same guard, looser).
    let seg_dist = |p: [f64; 3], a: [f64; 3], b: [f64; 3]| {
        let d = quality::sub(b, a);
        let t = (quality::dot(quality::sub(p, a), d) / quality::dot(d, d)).clamp(0.0, 1.0);
        quality::norm(quality::sub(
            p,
            [a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]],
        ))
    };
    for c in &dom.creases {
        let fine = c.samples(0.1 * h);
        for sp in c.samples(0.25 * h) {
            let covered = faces.iter().any(|f| {
                (0..3).any(|k| {
                    let (a, b) = (f[k] as usize, f[(k + 1) % 3] as usize);
                    fixed[a] && fixed[b] && seg_dist(sp, pos[a], pos[b]) < 0.1 * h
                })
            });
            if covered {
                continue;
            }
            let mut near: Vec<(f64, usize)> = (0..pos.len())
                .filter(|&v| is_surface[v] && !fixed[v])
                .map(|v| (quality::norm(quality::sub(sp, pos[v])), v))
                .filter(|&(d, _)| d < 1.2 * h)
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            // Any crease point within 0.3 h of the gap will do; take the best-shaped move.
            let targets: Vec<[f64; 3]> = fine
                .iter()
                .copied()
                .filter(|q| quality::norm(quality::sub(*q, sp)) < 0.3 * h)
                .collect();
            let mut done = false;
            for (_, v) in near.into_iter().take(8) {
                let old = pos[v];
                let q0 = star_quality(v, pos, tets, adj);
                let mut best: Option<(f64, [f64; 3])> = None;
                for &tp in &targets {
                    pos[v] = tp;
                    let q1 = star_quality(v, pos, tets, adj);
                    if q1.2 > 1e-9 * h.powi(3)
                        && q1.0 >= q0.0.min(5.0)
                        && q1.1 <= q0.1.max(172.0)
                        && best.is_none_or(|(b, _)| badness(q1) > b)
                    {
                        best = Some((badness(q1), tp));
                    }
                }
                pos[v] = old;
                if let Some((_, tp)) = best {
                    pos[v] = tp;
                    fixed[v] = true;
                    snapped.push(tp);
                    done = true;
                }
                if done {
                    break;
                }
            }
        }
    }
}

/// Crease points and boundary face centroids farther than this many edge lengths from the other
/// surface are gaps to fill.
const GAP: f64 = 0.2;
/// A split whose new tets miss the angle targets by at most this many degrees is tried with
/// smoothing afterwards.
const RELAXED: f64 = 8.0;
/// Rounds of gap filling (each finds the gaps again).
const GAP_PASSES: usize = 5;

/// Where the boundary is still far from the true surface after snapping (a crease point more
/// than `GAP` h from the boundary, typically where a snap was undone for quality, or a face
/// cutting a corner or a strongly curved cap), splits a nearby boundary edge and puts the new
/// vertex on the crease or the surface. A split is kept only if every tet keeps the dihedral
/// targets (10°–165°), directly or after guarded smoothing, and a pass of splits only if it
/// lowers the worst gap.
#[allow(clippy::too_many_arguments)]
fn fill_gaps(
    dom: &Domain,
    pos: &mut Vec<[f64; 3]>,
    tets: &mut Vec<[u32; 4]>,
    faces: &mut Vec<[u32; 3]>,
    adj: &mut Vec<Vec<u32>>,
    is_surface: &mut Vec<bool>,
    fixed: &mut Vec<bool>,
    h: f64,
) {
    let samples: Vec<(usize, [f64; 3])> = dom
        .creases
        .iter()
        .enumerate()
        .flat_map(|(i, c)| c.samples(0.25 * h).into_iter().map(move |p| (i, p)))
        .collect();
    let fine: Vec<Vec<[f64; 3]>> = dom.creases.iter().map(|c| c.samples(0.05 * h)).collect();
    let dist = |a: [f64; 3], b: [f64; 3]| quality::norm(quality::sub(a, b));
    // Closest crease point within `r` of p.
    let crease_near = |p: [f64; 3], r: f64| {
        dom.creases
            .iter()
            .map(|c| c.closest(p))
            .filter(|q| dist(*q, p) < r)
            .min_by(|x, y| dist(*x, p).total_cmp(&dist(*y, p)))
    };
    // The worst gap before the last pass and the state to go back to if the pass did not
    // lower it.
    type Saved = (
        Vec<[f64; 3]>,
        Vec<[u32; 4]>,
        Vec<[u32; 3]>,
        Vec<Vec<u32>>,
        Vec<bool>,
        Vec<bool>,
    );
    let mut last: Option<(f64, Saved)> = None;
    for pass in 0..=GAP_PASSES {
        // (distance, location, candidate splits (a, b, new position, on a crease))
        type Split = (u32, u32, [f64; 3], bool);
        let mut gaps: Vec<(f64, [f64; 3], Vec<Split>)> = Vec::new();
        if !samples.is_empty() {
            let Ok(mesh) = TriMesh::new(
                pos.iter().map(|p| Vector::new(p[0], p[1], p[2])).collect(),
                faces.clone(),
            ) else {
                return;
            };
            for &(c, sp) in &samples {
                let d = mesh.distance_to_local_point(Vector::new(sp[0], sp[1], sp[2]), false);
                if d <= GAP * h {
                    continue;
                }
                // Boundary edges with both ends near the gap, onto crease points near it.
                let near = |v: u32| dist(pos[v as usize], sp) < 1.5 * h;
                let mut edges: Vec<(u32, u32)> = Vec::new();
                for f in faces.iter() {
                    for k in 0..3 {
                        let (a, b) = (f[k].min(f[(k + 1) % 3]), f[k].max(f[(k + 1) % 3]));
                        if near(a) && near(b) && !edges.contains(&(a, b)) {
                            edges.push((a, b));
                        }
                    }
                }
                let mut splits = Vec::new();
                for (a, b) in edges {
                    let (pa, pb) = (pos[a as usize], pos[b as usize]);
                    let mid = [0, 1, 2].map(|d| 0.5 * (pa[d] + pb[d]));
                    splits.push((a, b, sp, true));
                    let cm = dom.creases[c].closest(mid);
                    if dist(cm, sp) < 0.3 * h {
                        splits.push((a, b, cm, true));
                    }
                    for &q in fine[c].iter().filter(|q| dist(**q, sp) < 0.2 * h) {
                        splits.push((a, b, q, true));
                    }
                }
                gaps.push((d, sp, splits));
            }
        }
        for f in faces.iter() {
            let p = f.map(|v| pos[v as usize]);
            let cen = [0, 1, 2].map(|d| (p[0][d] + p[1][d] + p[2][d]) / 3.0);
            let d = (dom.distance)(cen);
            if d <= GAP * h {
                continue;
            }
            let mut splits = Vec::new();
            for k in 0..3 {
                let (a, b) = (f[k].min(f[(k + 1) % 3]), f[k].max(f[(k + 1) % 3]));
                let (pa, pb) = (pos[a as usize], pos[b as usize]);
                let mid = [0, 1, 2].map(|d| 0.5 * (pa[d] + pb[d]));
                splits.push((a, b, (dom.project)(mid), false));
                if let Some(q) = crease_near(mid, h) {
                    splits.push((a, b, q, true));
                }
                if let Some(q) = crease_near(cen, h) {
                    splits.push((a, b, q, true));
                }
            }
            gaps.push((d, (dom.project)(cen), splits));
        }
        let worst = gaps.iter().map(|g| g.0).fold(0.0, f64::max);
        if let Some((before, saved)) = last.take()
            && worst >= before
        {
            (*pos, *tets, *faces, *adj, *is_surface, *fixed) = saved;
            return;
        }
        if gaps.is_empty() || pass == GAP_PASSES {
            return;
        }
        last = Some((
            worst,
            (
                pos.clone(),
                tets.clone(),
                faces.clone(),
                adj.clone(),
                is_surface.clone(),
                fixed.clone(),
            ),
        ));
        gaps.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut inserted: Vec<[f64; 3]> = Vec::new();
        for (_, at, splits) in gaps {
            if inserted.iter().any(|q| dist(*q, at) < 0.75 * h) {
                continue;
            }
            let mut best: Option<(f64, Split)> = None;
            for (a, b, m, on_crease) in splits {
                let shared = edge_tets(adj, a, b);
                // An earlier split in this pass may have removed the edge.
                let on_boundary = faces
                    .iter()
                    .filter(|f| f.contains(&a) && f.contains(&b))
                    .count();
                if shared.is_empty() || on_boundary != 2 {
                    continue;
                }
                let mut worst = f64::INFINITY;
                'tets: for &ti in &shared {
                    let t = tets[ti as usize];
                    for from in [a, b] {
                        let p = t.map(|w| if w == from { m } else { pos[w as usize] });
                        if quality::tet_volume(p[0], p[1], p[2], p[3]) <= 1e-9 * h.powi(3) {
                            worst = f64::NEG_INFINITY;
                            break 'tets;
                        }
                        worst = worst.min(angle_margin(tet_dihedral_range(p)));
                    }
                }
                if best.is_none_or(|b| worst > b.0) {
                    best = Some((worst, (a, b, m, on_crease)));
                }
            }
            let Some((worst, (a, b, m, on_crease))) = best else {
                continue;
            };
            if worst < -RELAXED {
                continue;
            }
            // Close to the targets: let guarded smoothing repair the new vertex's two-ring, and
            // keep the split only if the mesh is then no worse than before against the targets.
            let relaxed = (worst < 0.0).then(|| {
                (
                    angle_margin(dihedral_range(pos, tets)),
                    (pos.clone(), tets.clone(), faces.clone(), adj.clone()),
                )
            });
            split_boundary_edge(pos, tets, faces, adj, a, b, m);
            is_surface.push(true);
            fixed.push(on_crease);
            if let Some((before, saved)) = relaxed {
                let mut ring: Vec<u32> = vec![pos.len() as u32 - 1];
                for _ in 0..2 {
                    let more: Vec<u32> = ring
                        .iter()
                        .flat_map(|&v| adj[v as usize].iter())
                        .flat_map(|&ti| tets[ti as usize])
                        .collect();
                    ring.extend(more);
                    ring.sort_unstable();
                    ring.dedup();
                }
                smooth_some(dom, pos, tets, faces, adj, is_surface, fixed, Some(&ring));
                if angle_margin(dihedral_range(pos, tets)) < before.min(0.0) {
                    (*pos, *tets, *faces, *adj) = saved;
                    is_surface.pop();
                    fixed.pop();
                    continue;
                }
            }
            inserted.push(m);
        }
        if inserted.is_empty() {
            return;
        }
    }
}

/// Degrees by which a dihedral range (min, max) clears the targets 10° and 165° (negative when it
/// misses one).
fn angle_margin((lo, hi): (f64, f64)) -> f64 {
    (lo - 10.0).min(165.0 - hi)
}

/// The tets on edge a–b.
fn edge_tets(adj: &[Vec<u32>], a: u32, b: u32) -> Vec<u32> {
    adj[a as usize]
        .iter()
        .copied()
        .filter(|t| adj[b as usize].contains(t))
        .collect()
}

/// Splits edge a–b of the tet mesh at a new vertex placed at `m`: every tet and boundary face
/// on the edge becomes two, with the orientation kept.
fn split_boundary_edge(
    pos: &mut Vec<[f64; 3]>,
    tets: &mut Vec<[u32; 4]>,
    faces: &mut Vec<[u32; 3]>,
    adj: &mut Vec<Vec<u32>>,
    a: u32,
    b: u32,
    m: [f64; 3],
) {
    let mv = pos.len() as u32;
    pos.push(m);
    adj.push(Vec::new());
    for ti in edge_tets(adj, a, b) {
        let t = tets[ti as usize];
        let j = tets.len() as u32;
        // Tet ti keeps a (b → m); the new tet j keeps b (a → m).
        tets[ti as usize] = t.map(|w| if w == b { mv } else { w });
        tets.push(t.map(|w| if w == a { mv } else { w }));
        adj[b as usize].retain(|&x| x != ti);
        for &w in &t {
            if w != a {
                adj[w as usize].push(j);
            }
        }
        adj[mv as usize].push(ti);
        adj[mv as usize].push(j);
    }
    let n = faces.len();
    for i in 0..n {
        let f = faces[i];
        if f.contains(&a) && f.contains(&b) {
            faces[i] = f.map(|w| if w == b { mv } else { w });
            faces.push(f.map(|w| if w == a { mv } else { w }));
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
    smooth_some(dom, pos, tets, faces, adj, is_surface, fixed, None);
}

/// [`smooth`] restricted to the vertices in `only` (all when `None`).
#[allow(clippy::too_many_arguments)]
fn smooth_some(
    dom: &Domain,
    pos: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    faces: &[[u32; 3]],
    adj: &[Vec<u32>],
    is_surface: &[bool],
    fixed: &[bool],
    only: Option<&[u32]>,
) {
    let nv = pos.len();
    let verts: Vec<u32> = match only {
        Some(list) => list.to_vec(),
        None => (0..nv as u32).collect(),
    };
    let mut wanted = vec![only.is_none(); nv];
    for &v in &verts {
        wanted[v as usize] = true;
    }
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for &a in &verts {
        for &ti in &adj[a as usize] {
            for &b in &tets[ti as usize] {
                if a != b {
                    nbr[a as usize].push(b);
                }
            }
        }
    }
    let mut bnbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for f in faces {
        for &a in f {
            if !wanted[a as usize] {
                continue;
            }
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
        // Only vertices of tets outside 15°..160° are worth a look.
        let mut todo = vec![false; nv];
        let mut mark = |t: &[u32; 4]| {
            let (lo, hi) = tet_dihedral_range(t.map(|w| pos[w as usize]));
            if lo < 15.0 || hi > 160.0 {
                for &w in t {
                    todo[w as usize] = true;
                }
            }
        };
        match only {
            None => tets.iter().for_each(&mut mark),
            Some(list) => list
                .iter()
                .flat_map(|&v| adj[v as usize].iter())
                .for_each(|&ti| mark(&tets[ti as usize])),
        }
        for &v in &verts {
            let v = v as usize;
            if fixed[v] || !todo[v] || !wanted[v] {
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
            let reach = list
                .iter()
                .map(|&w| quality::norm(quality::sub(pos[w as usize], old)))
                .fold(0.0, f64::max);
            let mut trials: Vec<[f64; 3]> = [1.0, 0.5, 0.25]
                .iter()
                .map(|&t| [0, 1, 2].map(|d| old[d] + t * (c[d] - old[d])))
                .collect();
            for step in [0.1] {
                for d in 0..3 {
                    for sgn in [-1.0, 1.0] {
                        let mut p = old;
                        p[d] += sgn * step * reach;
                        trials.push(p);
                    }
                }
            }
            for p in trials {
                let p = if is_surface[v] { (dom.project)(p) } else { p };
                pos[v] = p;
                let b = badness(star_quality(v, pos, tets, adj));
                if b > best.0 + 0.01 {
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

/// Chords of a convex curved surface cut inside it, so a mesh with every boundary vertex on the
/// surface loses volume (about (e/R)²/4 for edge e and curvature radius R: 1–2 % at 1000
/// vertices). Each boundary vertex off the creases moves outward along the surface normal by
/// c × (the smallest depth below the surface of its incident triangles' centroids), c chosen so
/// the volume matches; planar patches (depth 0) do not move. The vertices end up about half a
/// chord sagitta outside the surface, which also halves the Hausdorff distance.
fn match_volume(
    dom: &Domain,
    pos: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    faces: &[[u32; 3]],
    adj: &[Vec<u32>],
    fixed: &[bool],
) {
    let nv = pos.len();
    let l = scale(dom);
    for _round in 0..2 {
        let eps = 1e-7 * l;
        let grad = |p: [f64; 3]| {
            let g = [0, 1, 2].map(|d| {
                let (mut a, mut b) = (p, p);
                a[d] += eps;
                b[d] -= eps;
                (dom.f.value(a) - dom.f.value(b)) / (2.0 * eps)
            });
            let n = quality::norm(g);
            if n > 1e-12 {
                g.map(|x| x / n)
            } else {
                [0.0; 3]
            }
        };
        let normals: Vec<[f64; 3]> = (0..nv)
            .map(|v| if fixed[v] { [0.0; 3] } else { grad(pos[v]) })
            .collect();
        // Depth per vertex: mean centroid depth of the incident faces that face the same way as
        // the surface at the vertex (faces across a crease or chamfer do not count).
        let mut dsum = vec![0.0; nv];
        let mut dcnt = vec![0usize; nv];
        let mut depth = vec![f64::INFINITY; nv];
        let mut area = vec![0.0; nv];
        for f in faces {
            let p = f.map(|v| pos[v as usize]);
            let c = [0, 1, 2].map(|d| (p[0][d] + p[1][d] + p[2][d]) / 3.0);
            let dep = (-dom.f.value(c)).max(0.0);
            let nrm = quality::cross(quality::sub(p[1], p[0]), quality::sub(p[2], p[0]));
            let a = 0.5 * quality::norm(nrm);
            for &v in f {
                let v = v as usize;
                area[v] += a / 3.0;
                if quality::dot(nrm, normals[v]) > 0.82 * 2.0 * a {
                    dsum[v] += dep;
                    dcnt[v] += 1;
                }
            }
        }
        for v in 0..nv {
            if area[v] > 0.0 {
                depth[v] = if dcnt[v] > 0 {
                    dsum[v] / dcnt[v] as f64
                } else {
                    0.0
                };
            }
        }
        let deficit = dom.volume - mesh_volume(pos, tets);
        let rate: f64 = (0..nv)
            .filter(|&v| depth[v].is_finite() && !fixed[v])
            .map(|v| depth[v] * area[v])
            .sum();
        if rate <= 0.0 || deficit.abs() < 1e-6 * dom.volume {
            return;
        }
        let c = (deficit / rate).clamp(-3.0, 3.0);
        for v in 0..nv {
            if !depth[v].is_finite() || fixed[v] || depth[v] == 0.0 {
                continue;
            }
            let p = pos[v];
            let g = normals[v];
            let gn = 1.0;
            let step = c * depth[v] / gn;
            let q0 = star_quality(v, pos, tets, adj);
            pos[v] = [0, 1, 2].map(|d| p[d] + step * g[d]);
            let q1 = star_quality(v, pos, tets, adj);
            if q1.2 <= 0.0 || q1.0 < q0.0.min(12.0) || q1.1 > q0.1.max(160.0) {
                pos[v] = p;
            }
        }
    }
}

/// Two-sided Hausdorff distance between the mesh boundary and the true surface, sampled at the
/// boundary vertices and face centroids (mesh → surface) and at their projections
/// onto the surface plus points along the creases (surface → mesh).
fn hausdorff(dom: &Domain, pos: &[[f64; 3]], faces: &[[u32; 3]], h: f64) -> f64 {
    let mut samples: Vec<[f64; 3]> = Vec::with_capacity(faces.len() * 4);
    for f in faces {
        let p = f.map(|v| pos[v as usize]);
        samples.push(p[0]);
        samples.push([0, 1, 2].map(|d| (p[0][d] + p[1][d] + p[2][d]) / 3.0));
    }
    use rayon::prelude::*;
    let a = samples
        .par_iter()
        .map(|&p| (dom.distance)(p))
        .reduce(|| 0.0, f64::max);
    let mut truth: Vec<[f64; 3]> = samples.par_iter().map(|&p| (dom.project)(p)).collect();
    for c in &dom.creases {
        truth.extend(c.samples(0.25 * h));
    }
    let mesh = match TriMesh::new(
        pos.iter().map(|p| Vector::new(p[0], p[1], p[2])).collect(),
        faces.to_vec(),
    ) {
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
        let shape = Shape::Cuboid {
            size: [0.05, 0.04, 0.03],
        };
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
            match_volume: true,
        };
        let lat = lattice_for(&dom, [0.05 / 7.0, 0.04 / 6.0, 0.03 / 5.0]);
        let (a, b, c) = (7, 6, 5);
        assert_eq!(
            count_vertices(&dom, &lat),
            (a + 1) * (b + 1) * (c + 1) + a * b * c + 2 * (a * b + b * c + c * a)
        );
    }
}
