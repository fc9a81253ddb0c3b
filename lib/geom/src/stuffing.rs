//! Isosurface stuffing on a body-centred cubic (BCC) lattice (Labelle & Shewchuk 2007).
//!
//! The lattice has a corner grid `origin + (i hx, j hy, k hz)` and a centre grid offset by half a
//! cell. Background tets join two face-adjacent centres and one edge of their shared cube face.
//! Lattice vertices too close to a surface crossing are warped onto it, and each background tet is
//! cut by a stencil chosen from its sign pattern. Quadrilateral faces of the stencils are split
//! along the diagonal through their smallest vertex id (Dompierre et al. 1999), which keeps
//! neighbouring stencils conforming and always admits a three-tet prism split.

use rayon::prelude::*;

use crate::quality::{HashMap, tet_volume};

/// An implicit solid: negative inside, positive outside, zero on the surface.
pub trait Implicit: Sync {
    /// Implicit value at `p` (m); only its sign and zero set matter to the stuffing.
    fn value(&self, p: [f64; 3]) -> f64;
    /// True when only the sign of [`Implicit::value`] is meaningful (crossings are then found by
    /// bisection on the sign instead of by interpolation).
    fn sign_only(&self) -> bool {
        false
    }
}

/// A BCC lattice: `n[k]` cells along axis k of size `h[k]` from `origin`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lattice {
    pub origin: [f64; 3],
    pub h: [f64; 3],
    pub n: [usize; 3],
}

/// Output of the stuffing: a tet mesh (not yet compacted to one component) and, per vertex,
/// whether it lies on the zero set.
#[derive(Debug, Clone, Default)]
pub struct Stuffed {
    pub vertices: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub on_surface: Vec<bool>,
    /// Stencil tets with non-positive volume after warping (dropped).
    pub inverted: usize,
}

/// Warp thresholds for black (length h) and red (length √3/2 h) edges, the pair that carries the
/// paper's 10.7°–164.8° dihedral bound.
const ALPHA_BLACK: f64 = 0.24999;
const ALPHA_RED: f64 = 0.41189;

impl Lattice {
    fn n_corners(&self) -> usize {
        (self.n[0] + 1) * (self.n[1] + 1) * (self.n[2] + 1)
    }
    fn n_centres(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }
    fn corner(&self, i: usize, j: usize, k: usize) -> u32 {
        (i + (self.n[0] + 1) * (j + (self.n[1] + 1) * k)) as u32
    }
    fn centre(&self, i: usize, j: usize, k: usize) -> u32 {
        (self.n_corners() + i + self.n[0] * (j + self.n[1] * k)) as u32
    }
    fn position(&self, id: u32) -> [f64; 3] {
        let id = id as usize;
        let nc = self.n_corners();
        let (ijk, off) = if id < nc {
            let (a, b) = (self.n[0] + 1, self.n[1] + 1);
            ([id % a, (id / a) % b, id / (a * b)], 0.0)
        } else {
            let id = id - nc;
            let (a, b) = (self.n[0], self.n[1]);
            ([id % a, (id / a) % b, id / (a * b)], 0.5)
        };
        [0, 1, 2].map(|d| self.origin[d] + (ijk[d] as f64 + off) * self.h[d])
    }
}

/// Finds the crossing of `f` on the segment a→b (fa < 0 < fb or the reverse); `precise` false
/// settles for a few refinement steps (enough to decide warping when only counting vertices).
fn crossing(
    f: &dyn Implicit,
    a: [f64; 3],
    b: [f64; 3],
    fa: f64,
    fb: f64,
    precise: bool,
) -> [f64; 3] {
    let lerp = |t: f64| [0, 1, 2].map(|d| a[d] + t * (b[d] - a[d]));
    let iters = if precise { (22, 60) } else { (6, 2) };
    let (mut t0, mut t1, mut f0, mut f1) = (0.0, 1.0, fa, fb);
    if f.sign_only() {
        for _ in 0..iters.0 {
            let tm = 0.5 * (t0 + t1);
            let fm = f.value(lerp(tm));
            if (fm < 0.0) == (f0 < 0.0) {
                t0 = tm;
                f0 = fm;
            } else {
                t1 = tm;
            }
        }
        return lerp(0.5 * (t0 + t1));
    }
    // Illinois regula falsi: superlinear on smooth implicits, bracketing always.
    let mut side = 0;
    for _ in 0..iters.1 {
        let tm = (t0 * f1 - t1 * f0) / (f1 - f0);
        let fm = f.value(lerp(tm));
        if fm == 0.0 || (t1 - t0) < 1e-13 {
            return lerp(tm);
        }
        if (fm < 0.0) == (f0 < 0.0) {
            t0 = tm;
            f0 = fm;
            if side == -1 {
                f1 *= 0.5;
            }
            side = -1;
        } else {
            t1 = tm;
            f1 = fm;
            if side == 1 {
                f0 *= 0.5;
            }
            side = 1;
        }
        if (t1 - t0) < 1e-11 {
            break;
        }
    }
    lerp((t0 * f1 - t1 * f0) / (f1 - f0))
}

struct Cut {
    u: u32,
    v: u32,
    pos: [f64; 3],
    black: bool,
    active: bool,
}

/// Stuffs the solid `f` on lattice `lat`. `snap` is the magnitude below which a lattice value
/// counts as zero (vertex on the surface).
pub fn stuff(f: &dyn Implicit, lat: &Lattice, snap: f64) -> Stuffed {
    stuff_with(f, lat, snap, true)
}

/// About how many vertices [`stuff`] keeps on `lat`: inside and on-surface lattice vertices plus
/// the cut points that survive warping (crossings found approximately). Cheap: no stencils.
pub fn count_vertices(f: &dyn Implicit, lat: &Lattice, snap: f64) -> usize {
    stuff_impl(f, lat, snap, true, true).vertices.len()
}

/// [`stuff`] with a choice of crossing precision (`false`: approximate).
pub fn stuff_with(f: &dyn Implicit, lat: &Lattice, snap: f64, precise: bool) -> Stuffed {
    stuff_impl(f, lat, snap, precise, false)
}

fn stuff_impl(
    f: &dyn Implicit,
    lat: &Lattice,
    snap: f64,
    precise: bool,
    count_only: bool,
) -> Stuffed {
    let nc = lat.n_corners();
    let nlat = nc + lat.n_centres();
    let mut pos: Vec<[f64; 3]> = (0..nlat as u32).map(|i| lat.position(i)).collect();
    let mut val: Vec<f64> = pos.par_iter().map(|&p| f.value(p)).collect();
    for v in &mut val {
        if v.abs() <= snap {
            *v = 0.0;
        }
    }
    let sgn = |x: f64| -> i8 {
        if x < 0.0 {
            -1
        } else if x > 0.0 {
            1
        } else {
            0
        }
    };

    // Lattice edges whose end values have strictly opposite signs.
    let [nx, ny, nz] = lat.n;
    let mut edges: Vec<(u32, u32, bool)> = Vec::new();
    let push = |a: u32, b: u32, black: bool, edges: &mut Vec<(u32, u32, bool)>| {
        if sgn(val[a as usize]) * sgn(val[b as usize]) < 0 {
            edges.push((a.min(b), a.max(b), black));
        }
    };
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                let c = lat.corner(i, j, k);
                if i < nx {
                    push(c, lat.corner(i + 1, j, k), true, &mut edges);
                }
                if j < ny {
                    push(c, lat.corner(i, j + 1, k), true, &mut edges);
                }
                if k < nz {
                    push(c, lat.corner(i, j, k + 1), true, &mut edges);
                }
            }
        }
    }
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let c = lat.centre(i, j, k);
                if i + 1 < nx {
                    push(c, lat.centre(i + 1, j, k), true, &mut edges);
                }
                if j + 1 < ny {
                    push(c, lat.centre(i, j + 1, k), true, &mut edges);
                }
                if k + 1 < nz {
                    push(c, lat.centre(i, j, k + 1), true, &mut edges);
                }
                for d in 0..8 {
                    push(
                        c,
                        lat.corner(i + (d & 1), j + ((d >> 1) & 1), k + (d >> 2)),
                        false,
                        &mut edges,
                    );
                }
            }
        }
    }
    let mut cuts: Vec<Cut> = edges
        .par_iter()
        .map(|&(u, v, black)| {
            let p = crossing(
                f,
                pos[u as usize],
                pos[v as usize],
                val[u as usize],
                val[v as usize],
                precise,
            );
            Cut {
                u,
                v,
                pos: p,
                black,
                active: true,
            }
        })
        .collect();

    // Warp violated lattice vertices onto their closest violating cut point.
    let mut inc: Vec<(u32, u32)> = Vec::with_capacity(2 * cuts.len());
    for (ci, c) in cuts.iter().enumerate() {
        inc.push((c.u, ci as u32));
        inc.push((c.v, ci as u32));
    }
    inc.sort_unstable();
    let mut on_surface: Vec<bool> = val.iter().map(|&x| x == 0.0).collect();
    let mut s = 0;
    while s < inc.len() {
        let v = inc[s].0;
        let mut e = s;
        while e < inc.len() && inc[e].0 == v {
            e += 1;
        }
        let pv = pos[v as usize];
        let mut best: Option<(f64, usize)> = None;
        for &(_, ci) in &inc[s..e] {
            let c = &cuts[ci as usize];
            if !c.active {
                continue;
            }
            let other = if c.u == v { c.v } else { c.u };
            let len = dist(pv, pos[other as usize]);
            let d = dist(pv, c.pos);
            let alpha = if c.black { ALPHA_BLACK } else { ALPHA_RED };
            if d < alpha * len && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, ci as usize));
            }
        }
        if let Some((_, ci)) = best {
            pos[v as usize] = cuts[ci].pos;
            val[v as usize] = 0.0;
            on_surface[v as usize] = true;
            for &(_, cj) in &inc[s..e] {
                cuts[cj as usize].active = false;
            }
        }
        s = e;
    }

    if count_only {
        let n =
            val.iter().filter(|&&x| x <= 0.0).count() + cuts.iter().filter(|c| c.active).count();
        return Stuffed {
            vertices: vec![[0.0; 3]; n],
            ..Default::default()
        };
    }
    let mut cut_id: HashMap<(u32, u32), u32> =
        HashMap::with_capacity_and_hasher(cuts.len(), Default::default());
    for c in cuts.iter().filter(|c| c.active) {
        cut_id.insert((c.u, c.v), pos.len() as u32);
        pos.push(c.pos);
        on_surface.push(true);
    }
    let nref = nlat;
    let ref_pos = |id: u32| -> [f64; 3] {
        if (id as usize) < nref {
            lat.position(id)
        } else {
            pos[id as usize]
        }
    };

    // Background tets, stencils.
    let mut out = Stuffed::default();
    let emit = |t: [u32; 4], pos: &Vec<[f64; 3]>, out: &mut Stuffed| {
        let r = tet_volume(ref_pos(t[0]), ref_pos(t[1]), ref_pos(t[2]), ref_pos(t[3]));
        let t = if r < 0.0 { [t[1], t[0], t[2], t[3]] } else { t };
        let v = tet_volume(
            pos[t[0] as usize],
            pos[t[1] as usize],
            pos[t[2] as usize],
            pos[t[3] as usize],
        );
        if v > 0.0 {
            out.tets.push(t);
        } else {
            out.inverted += 1;
        }
    };
    let cut = |a: u32, b: u32| -> u32 { cut_id[&(a.min(b), a.max(b))] };
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let c1 = lat.centre(i, j, k);
                for axis in 0..3 {
                    let (di, dj, dk) = [(1, 0, 0), (0, 1, 0), (0, 0, 1)][axis];
                    if i + di >= nx || j + dj >= ny || k + dk >= nz {
                        continue;
                    }
                    let c2 = lat.centre(i + di, j + dj, k + dk);
                    // Corners of the shared face in cyclic order.
                    let q: [u32; 4] = [(0, 0), (1, 0), (1, 1), (0, 1)].map(|(a, b)| match axis {
                        0 => lat.corner(i + 1, j + a, k + b),
                        1 => lat.corner(i + a, j + 1, k + b),
                        _ => lat.corner(i + a, j + b, k + 1),
                    });
                    for m in 0..4 {
                        let t = [c1, c2, q[m], q[(m + 1) % 4]];
                        let s = t.map(|v| sgn(val[v as usize]));
                        if s.iter().all(|&x| x >= 0) && !s.iter().all(|&x| x == 0) {
                            continue;
                        }
                        let neg: Vec<u32> = (0..4).filter(|&a| s[a] < 0).map(|a| t[a]).collect();
                        let zer: Vec<u32> = (0..4).filter(|&a| s[a] == 0).map(|a| t[a]).collect();
                        let pst: Vec<u32> = (0..4).filter(|&a| s[a] > 0).map(|a| t[a]).collect();
                        match (neg.len(), zer.len(), pst.len()) {
                            (0, 4, 0) => {
                                let cen = centroid(&t.map(|v| pos[v as usize]));
                                if f.value(cen) < 0.0 {
                                    emit(t, &pos, &mut out);
                                }
                            }
                            (_, _, 0) => emit(t, &pos, &mut out),
                            (1, 0, 3) => {
                                let a = neg[0];
                                emit(
                                    [a, cut(a, pst[0]), cut(a, pst[1]), cut(a, pst[2])],
                                    &pos,
                                    &mut out,
                                )
                            }
                            (1, 1, 2) => {
                                let a = neg[0];
                                emit([a, zer[0], cut(a, pst[0]), cut(a, pst[1])], &pos, &mut out)
                            }
                            (1, 2, 1) => {
                                let a = neg[0];
                                emit([a, zer[0], zer[1], cut(a, pst[0])], &pos, &mut out)
                            }
                            (2, 0, 2) => {
                                let (a, b) = (neg[0], neg[1]);
                                let (c, d) = (pst[0], pst[1]);
                                for t in prism([a, cut(a, c), cut(a, d)], [b, cut(b, c), cut(b, d)])
                                {
                                    emit(t, &pos, &mut out);
                                }
                            }
                            (3, 0, 1) => {
                                let d = pst[0];
                                let (a, b, c) = (neg[0], neg[1], neg[2]);
                                for t in prism([a, b, c], [cut(a, d), cut(b, d), cut(c, d)]) {
                                    emit(t, &pos, &mut out);
                                }
                            }
                            (2, 1, 1) => {
                                let (a, b, z, c) = (neg[0], neg[1], zer[0], pst[0]);
                                let (ac, bc) = (cut(a, c), cut(b, c));
                                // Quad (a, b, bc, ac): diagonal through its smallest id.
                                let m = a.min(b).min(ac).min(bc);
                                if m == a || m == bc {
                                    emit([z, a, b, bc], &pos, &mut out);
                                    emit([z, a, bc, ac], &pos, &mut out);
                                } else {
                                    emit([z, a, b, ac], &pos, &mut out);
                                    emit([z, b, bc, ac], &pos, &mut out);
                                }
                            }
                            _ => unreachable!("sign pattern {s:?}"),
                        }
                    }
                }
            }
        }
    }
    out.vertices = pos;
    out.on_surface = on_surface;
    out
}

/// Splits the prism bottom (v0, v1, v2), top (v3, v4, v5) (vi above vi−3) into three tets, each
/// quadrilateral face cut along the diagonal through its smallest id.
fn prism(bot: [u32; 3], top: [u32; 3]) -> [[u32; 4]; 3] {
    let all = [bot[0], bot[1], bot[2], top[0], top[1], top[2]];
    let m = (0..6).min_by_key(|&i| all[i]).unwrap();
    let (b, t) = if m >= 3 { (top, bot) } else { (bot, top) };
    let r = m % 3;
    let v = [
        b[r],
        b[(r + 1) % 3],
        b[(r + 2) % 3],
        t[r],
        t[(r + 1) % 3],
        t[(r + 2) % 3],
    ];
    if v[1].min(v[5]) < v[2].min(v[4]) {
        [
            [v[0], v[1], v[2], v[5]],
            [v[0], v[1], v[5], v[4]],
            [v[0], v[4], v[5], v[3]],
        ]
    } else {
        [
            [v[0], v[1], v[2], v[4]],
            [v[0], v[4], v[2], v[5]],
            [v[0], v[4], v[5], v[3]],
        ]
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn centroid(p: &[[f64; 3]]) -> [f64; 3] {
    let n = p.len() as f64;
    [0, 1, 2].map(|d| p.iter().map(|q| q[d]).sum::<f64>() / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Ball(f64);
    impl Implicit for Ball {
        fn value(&self, p: [f64; 3]) -> f64 {
            (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - self.0
        }
    }

    #[test]
    fn prism_split_covers_the_prism_volume() {
        let p = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        for perm in [
            [0u32, 1, 2, 3, 4, 5],
            [5, 3, 4, 0, 1, 2],
            [2, 4, 0, 5, 1, 3],
        ] {
            let ids: Vec<u32> = perm.to_vec();
            let pos = |id: u32| p[ids.iter().position(|&x| x == id).unwrap()];
            let tets = prism([ids[0], ids[1], ids[2]], [ids[3], ids[4], ids[5]]);
            let v: f64 = tets
                .iter()
                .map(|t| tet_volume(pos(t[0]), pos(t[1]), pos(t[2]), pos(t[3])).abs())
                .sum();
            assert!((v - 0.5).abs() < 1e-12, "{v}");
        }
    }

    #[test]
    fn ball_stuffing_is_positive_and_close_in_volume() {
        let lat = Lattice {
            origin: [-0.03; 3],
            h: [0.005; 3],
            n: [12; 3],
        };
        let s = stuff(&Ball(0.02), &lat, 1e-15);
        assert_eq!(s.inverted, 0);
        let v: f64 = s
            .tets
            .iter()
            .map(|t| {
                tet_volume(
                    s.vertices[t[0] as usize],
                    s.vertices[t[1] as usize],
                    s.vertices[t[2] as usize],
                    s.vertices[t[3] as usize],
                )
            })
            .sum();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.02f64.powi(3);
        assert!((v - exact).abs() / exact < 0.03, "{v} vs {exact}");
    }
}
