//! Rigid pads and the contact terms: IPC log barrier (area-weighted "physical" form), lagged
//! smoothed Coulomb friction, the closure-limit barrier and the finger work.
//!
//! Pad f moves rigidly along its unit closing direction `a_f` by `q0_f + s` (`q0_f` = first
//! contact, s = coupled closure). The signed gap of a point is `d_f(x, s) = φ_f(x − (q0_f + s) a_f)`
//! with φ_f the pad's exact signed distance at the fully-open pose.

use defgrasp_grasp::gripper::RoundedBox;
use nalgebra::{Matrix3, Matrix3x2, Matrix4, Point3, Vector2, Vector3, Vector4};

use crate::energy::{Energy, HessianSink};
use crate::material::project_psd4;
use crate::mesh::FemMesh;

/// Pad geometry at the fully-open pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PadShape {
    /// Infinite flat plate through `point` with unit outward normal `normal`.
    Plane {
        point: Point3<f64>,
        normal: Vector3<f64>,
    },
    /// Filleted box (Franka pad).
    Rounded(RoundedBox),
}

/// A rigid pad moving along `dir`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pad {
    pub shape: PadShape,
    /// Unit closing direction a_f (towards the object).
    pub dir: Vector3<f64>,
    /// Closure from fully open at first contact, m.
    pub q0: f64,
}

/// Signed distance, its gradient and Hessian (zero on flat parts).
#[derive(Debug, Clone, Copy)]
pub struct Gap {
    pub d: f64,
    pub n: Vector3<f64>,
    pub hess: Option<Matrix3<f64>>,
}

impl PadShape {
    /// Signed distance of `p` with gradient and Hessian.
    pub fn sdf(&self, p: &Point3<f64>) -> Gap {
        match self {
            PadShape::Plane { point, normal } => Gap {
                d: normal.dot(&(p - point)),
                n: *normal,
                hess: None,
            },
            PadShape::Rounded(b) => {
                let q = b.axes.transpose() * (p - b.center);
                let o = Vector3::from_fn(|k, _| {
                    let e = q[k].abs() - b.half[k];
                    if e > 0.0 { e * q[k].signum() } else { 0.0 }
                });
                let rho = o.norm();
                if rho > 0.0 {
                    let nl = o / rho;
                    let outside = (0..3).filter(|&k| o[k] != 0.0).count();
                    let hess = if outside >= 2 {
                        let dmat = Matrix3::from_diagonal(&Vector3::from_fn(|k, _| {
                            if o[k] != 0.0 { 1.0 } else { 0.0 }
                        }));
                        Some(b.axes * ((dmat - nl * nl.transpose()) / rho) * b.axes.transpose())
                    } else {
                        None
                    };
                    Gap {
                        d: rho - b.radius,
                        n: b.axes * nl,
                        hess,
                    }
                } else {
                    let (d, n) = b.sdf(p);
                    Gap { d, n, hess: None }
                }
            }
        }
    }

    /// A lower bound of the signed distance of `p`, cheaper than [`PadShape::sdf`]: the largest
    /// excess over the core box's half extents less the fillet radius (exact on planes).
    #[inline]
    pub fn sdf_lower_bound(&self, p: &Point3<f64>) -> f64 {
        match self {
            PadShape::Plane { point, normal } => normal.dot(&(p - point)),
            PadShape::Rounded(b) => {
                let q = b.axes.transpose() * (p - b.center);
                (0..3)
                    .map(|k| q[k].abs() - b.half[k])
                    .fold(f64::NEG_INFINITY, f64::max)
                    - b.radius
            }
        }
    }
}

impl Pad {
    /// Pad translation at closure s.
    #[inline]
    pub fn offset(&self, s: f64) -> Vector3<f64> {
        self.dir * (self.q0 + s)
    }

    /// Gap of point `x` at closure `s` (∂d/∂x = n, ∂d/∂s = −n·a).
    #[inline]
    pub fn gap(&self, x: &Point3<f64>, s: f64) -> Gap {
        self.shape.sdf(&(x - self.offset(s)))
    }
}

/// IPC barrier `b(d) = −(d − d̂)² ln(d/d̂)` for 0 < d < d̂ (0 beyond), and b', b''.
#[inline]
pub fn barrier(d: f64, dhat: f64) -> (f64, f64, f64) {
    if d >= dhat {
        return (0.0, 0.0, 0.0);
    }
    if d <= 0.0 {
        return (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY);
    }
    let l = (d / dhat).ln();
    let r = dhat / d;
    (
        -(d - dhat).powi(2) * l,
        (dhat - d) * (2.0 * l - r + 1.0),
        (r + 2.0) * r - 2.0 * l - 3.0,
    )
}

/// Contact parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactParams {
    /// Barrier stiffness κ (Pa).
    pub kappa: f64,
    /// Barrier activation distance d̂ (m).
    pub dhat: f64,
    /// Coulomb friction coefficient μ.
    pub mu: f64,
    /// Friction smoothing slip ε_u (m).
    pub eps_u: f64,
}

/// `E_B = κ Σ_{i ∈ S, f} w_if b(d_if)/d̂` between surface vertices and pads, `w_if` the lumped
/// rest area of vertex i facing pad f ([`FemMesh::facing_area`]).
pub struct Barrier<'a> {
    pub mesh: &'a FemMesh,
    pub pads: &'a [Pad],
    /// `weights[f][k]`: area of surface vertex k facing pad f (m²).
    pub weights: &'a [Vec<f64>],
    pub kappa: f64,
    pub dhat: f64,
}

impl Barrier<'_> {
    /// Visits every active (surface vertex k, pad f) pair (gap < d̂, weight > 0) with its gap.
    fn for_active(&self, x: &[f64], mut f: impl FnMut(usize, usize, &Gap)) {
        let s = x[x.len() - 1];
        for (k, &i) in self.mesh.surface.iter().enumerate() {
            let p = self.mesh.position(x, i);
            for (pi, pad) in self.pads.iter().enumerate() {
                if self.weights[pi][k] <= 0.0
                    || pad.shape.sdf_lower_bound(&(p - pad.offset(s))) >= self.dhat
                {
                    continue;
                }
                let g = pad.gap(&p, s);
                if g.d < self.dhat {
                    f(k, pi, &g);
                }
            }
        }
    }

    /// Nodal normal force λ = −κ w b'(d)/d̂ ≥ 0 of surface vertex k against pad f.
    #[inline]
    pub fn normal_force(&self, k: usize, f: usize, d: f64) -> f64 {
        -self.kappa * self.weights[f][k] * barrier(d, self.dhat).1 / self.dhat
    }

    /// Sum of the nodal normal forces per pad (N).
    pub fn pad_forces(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.pads.len()];
        self.for_active(x, |k, f, g| out[f] += self.normal_force(k, f, g.d));
        out
    }

    /// Visits active pairs (surface vertex k, pad f, gap).
    pub fn active_pairs(&self, x: &[f64], f: impl FnMut(usize, usize, &Gap)) {
        self.for_active(x, f)
    }

    /// Smallest gap over all (vertex, pad) pairs (m).
    pub fn min_gap(&self, x: &[f64]) -> f64 {
        let s = x[x.len() - 1];
        let mut m = f64::INFINITY;
        for &i in &self.mesh.surface {
            let p = self.mesh.position(x, i);
            for pad in self.pads {
                // the distance is at least its bound: a bound above the minimum cannot lower it
                if pad.shape.sdf_lower_bound(&(p - pad.offset(s))) < m {
                    m = m.min(pad.gap(&p, s).d);
                }
            }
        }
        m
    }

    /// Largest step fraction α ≤ 1 along `p` that keeps every gap ≥ 10 % of its current value
    /// (exact on flat faces, conservative advancement with the 1-Lipschitz SDF on fillets).
    pub fn max_step(&self, x: &[f64], p: &[f64]) -> f64 {
        let ns = x.len() - 1;
        let (s, ps) = (x[ns], p[ns]);
        let mut alpha: f64 = 1.0;
        for &i in &self.mesh.surface {
            let y = self.mesh.position(x, i);
            let pi = Vector3::new(p[3 * i], p[3 * i + 1], p[3 * i + 2]);
            for pad in self.pads {
                let v = pi - pad.dir * ps;
                // a vertex that cannot reach 90 % of its distance bound moves no closer than
                // the full test below allows (the bound is below the distance)
                if let PadShape::Rounded(_) = pad.shape
                    && v.norm() * alpha <= 0.9 * pad.shape.sdf_lower_bound(&(y - pad.offset(s)))
                {
                    continue;
                }
                let g = pad.gap(&y, s);
                if g.d <= 0.0 {
                    continue;
                }
                match pad.shape {
                    PadShape::Plane { normal, .. } => {
                        let dd = normal.dot(&v);
                        if dd < 0.0 {
                            alpha = alpha.min(0.9 * g.d / -dd);
                        }
                    }
                    PadShape::Rounded(_) => {
                        let speed = v.norm();
                        if speed * alpha <= 0.9 * g.d {
                            continue;
                        }
                        let rel0 = y - pad.offset(s);
                        let mut t = 0.0;
                        for _ in 0..12 {
                            let dt = pad.shape.sdf(&(rel0 + v * t)).d;
                            let adv = (dt - 0.1 * g.d) / speed;
                            if adv <= 1e-3 * t.max(1e-12) {
                                break;
                            }
                            t += adv;
                            if t >= alpha {
                                break;
                            }
                        }
                        alpha = alpha.min(t);
                    }
                }
            }
        }
        alpha
    }
}

impl Energy for Barrier<'_> {
    fn value(&self, x: &[f64]) -> f64 {
        let mut e = 0.0;
        self.for_active(x, |k, f, g| {
            e += self.kappa * self.weights[f][k] * barrier(g.d, self.dhat).0 / self.dhat
        });
        e
    }

    fn gradient(&self, x: &[f64], grad: &mut [f64]) {
        let ns = x.len() - 1;
        self.for_active(x, |k, f, g| {
            let i = self.mesh.surface[k];
            let c = self.kappa * self.weights[f][k] * barrier(g.d, self.dhat).1 / self.dhat;
            for a in 0..3 {
                grad[3 * i + a] += c * g.n[a];
            }
            grad[ns] -= c * g.n.dot(&self.pads[f].dir);
        });
    }

    fn hessian(&self, x: &[f64], project: bool, sink: &mut dyn HessianSink) {
        self.for_active(x, |k, f, g| {
            let i = self.mesh.surface[k];
            let dir = self.pads[f].dir;
            let (_, b1, b2) = barrier(g.d, self.dhat);
            let w = self.kappa * self.weights[f][k] / self.dhat;
            let v = Vector4::new(g.n.x, g.n.y, g.n.z, -g.n.dot(&dir));
            let mut h = v * v.transpose() * (w * b2);
            if let Some(hp) = g.hess {
                let hd = hp * dir;
                let mut full = Matrix4::zeros();
                full.fixed_view_mut::<3, 3>(0, 0).copy_from(&hp);
                full.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-hd));
                full.fixed_view_mut::<1, 3>(3, 0)
                    .copy_from(&(-hd).transpose());
                full[(3, 3)] = dir.dot(&hd);
                h += full * (w * b1);
                if project {
                    h = project_psd4(&h);
                }
            }
            sink.add_vertex_s(
                i,
                &h.fixed_view::<3, 3>(0, 0).into_owned(),
                &h.fixed_view::<3, 1>(0, 3).into_owned(),
                h[(3, 3)],
            );
        });
    }
}

/// One lagged friction contact: vertex `vertex` against pad `pad`, with lagged normal force
/// `lambda` (N), tangent basis `tangent` (3×2, orthonormal, ⊥ the pad normal at the lag state)
/// and the anchor state (start of the load step) from which slip is measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrictionContact {
    pub vertex: usize,
    pub pad: usize,
    pub lambda: f64,
    pub tangent: Matrix3x2<f64>,
    pub anchor: Point3<f64>,
    pub anchor_s: f64,
}

/// An orthonormal tangent basis of the plane ⊥ `n`.
pub fn tangent_basis(n: &Vector3<f64>) -> Matrix3x2<f64> {
    let helper = if n.x.abs() < 0.6 {
        Vector3::x()
    } else if n.y.abs() < 0.6 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let t1 = n.cross(&helper).normalize();
    let t2 = n.cross(&t1);
    Matrix3x2::from_columns(&[t1, t2])
}

/// IPC smoothed friction mollifier f₀ and the 0/0-safe f₁(y)/y and its derivative term c(y).
#[inline]
fn mollifier(y: f64, eps: f64) -> (f64, f64, f64) {
    if y < eps {
        (
            -y * y * y / (3.0 * eps * eps) + y * y / eps + eps / 3.0,
            2.0 / eps - y / (eps * eps),
            -1.0 / (y.max(1e-300) * eps * eps),
        )
    } else {
        (y, 1.0 / y, -1.0 / (y * y * y))
    }
}

/// Lagged smoothed Coulomb friction `D = Σ_k μ λ_k f₀(‖ū_k‖)`, `ū_k = T_kᵀ[(x_i − x_i^anchor) −
/// (s − s^anchor) a_f]` (IPC, Li et al. 2020, static form with incremental slip).
pub struct Friction<'a> {
    pub mesh: &'a FemMesh,
    pub pads: &'a [Pad],
    pub contacts: &'a [FrictionContact],
    pub mu: f64,
    pub eps_u: f64,
}

impl Friction<'_> {
    #[inline]
    fn slip(&self, x: &[f64], c: &FrictionContact) -> (Vector2<f64>, Vector3<f64>) {
        let s = x[x.len() - 1];
        let dir = self.pads[c.pad].dir;
        let rel = (self.mesh.position(x, c.vertex) - c.anchor) - dir * (s - c.anchor_s);
        (c.tangent.transpose() * rel, dir)
    }
}

/// A friction contact that slides at the current point and whose slip the Newton step reverses:
/// the exact Hessian of `μλ‖ū‖` has no curvature along ū, so the quadratic model misses the
/// kink at ū = 0 and the step overshoots it. The missing curvature `c w wᵀ` on the DOFs
/// `[x_vertex, s]` (`w = [v, ws]`) turns the contact's model into the majoriser
/// `μλ f₁(y)/y · I` of its smoothed friction.
#[derive(Debug, Clone, PartialEq)]
pub struct Reversal {
    pub vertex: usize,
    /// ∂(ū·û)/∂x_vertex = T û (m/m).
    pub v: Vector3<f64>,
    /// ∂(ū·û)/∂s = −v·a.
    pub ws: f64,
    /// `μλ (f₁(y)/y − f₀''(y))` (N/m).
    pub c: f64,
}

impl Friction<'_> {
    /// The contacts that slide at `x` (‖ū‖ ≥ ε_u/2) and whose slip reverses along `p`
    /// (ū(x + p)·ū(x) < 0).
    pub fn reversals(&self, x: &[f64], p: &[f64]) -> Vec<Reversal> {
        let x1: Vec<f64> = x.iter().zip(p).map(|(a, b)| a + b).collect();
        let mut out = Vec::new();
        for c in self.contacts {
            let (u0, dir) = self.slip(x, c);
            let y = u0.norm();
            if y < 0.5 * self.eps_u || self.slip(&x1, c).0.dot(&u0) >= 0.0 {
                continue;
            }
            // the radial eigenvalue of the exact inner Hessian is f1/y + c(y) y², of the
            // majoriser f1/y
            let cy = mollifier(y, self.eps_u).2;
            let v = c.tangent * (u0 / y);
            out.push(Reversal {
                vertex: c.vertex,
                v,
                ws: -v.dot(&dir),
                c: -cy * y * y * self.mu * c.lambda,
            });
        }
        out
    }
}

impl Energy for Friction<'_> {
    fn value(&self, x: &[f64]) -> f64 {
        self.contacts
            .iter()
            .map(|c| self.mu * c.lambda * mollifier(self.slip(x, c).0.norm(), self.eps_u).0)
            .sum()
    }

    fn gradient(&self, x: &[f64], g: &mut [f64]) {
        let ns = x.len() - 1;
        for c in self.contacts {
            let (ub, dir) = self.slip(x, c);
            let f1y = mollifier(ub.norm(), self.eps_u).1;
            let gx = c.tangent * ub * (self.mu * c.lambda * f1y);
            for a in 0..3 {
                g[3 * c.vertex + a] += gx[a];
            }
            g[ns] -= gx.dot(&dir);
        }
    }

    fn hessian(&self, x: &[f64], _project: bool, sink: &mut dyn HessianSink) {
        for c in self.contacts {
            let (ub, dir) = self.slip(x, c);
            let y = ub.norm();
            let (_, f1y, cy) = mollifier(y, self.eps_u);
            // PSD for λ ≥ 0 (eigenvalues f1/y and f1/y + c y² ≥ 0), no projection needed.
            let inner = if y > 0.0 {
                nalgebra::Matrix2::identity() * f1y + ub * ub.transpose() * cy
            } else {
                nalgebra::Matrix2::identity() * f1y
            };
            let hxx = c.tangent * inner * c.tangent.transpose() * (self.mu * c.lambda);
            let hxs = -(hxx * dir);
            sink.add_vertex_s(c.vertex, &hxx, &hxs, dir.dot(&(hxx * dir)));
        }
    }
}

/// Closure-limit barrier `κ_s b(s_max − s)` (activation distance `dhat`) so the pads cannot
/// exceed the finger stroke or pass each other.
pub struct ClosureLimit {
    pub s_max: f64,
    pub kappa: f64,
    pub dhat: f64,
}

impl ClosureLimit {
    /// The force the end of the stroke carries at closure `s` (N, 0 while it is farther than
    /// `dhat`): the part of the load the object does not.
    pub fn force(&self, s: f64) -> f64 {
        -self.kappa * barrier(self.s_max - s, self.dhat).1
    }
}

impl Energy for ClosureLimit {
    fn value(&self, x: &[f64]) -> f64 {
        self.kappa * barrier(self.s_max - x[x.len() - 1], self.dhat).0
    }
    fn gradient(&self, x: &[f64], g: &mut [f64]) {
        let n = x.len() - 1;
        let b1 = barrier(self.s_max - x[n], self.dhat).1;
        if b1 != 0.0 {
            g[n] -= self.kappa * b1;
        }
    }
    fn hessian(&self, x: &[f64], _project: bool, sink: &mut dyn HessianSink) {
        let b2 = barrier(self.s_max - x[x.len() - 1], self.dhat).2;
        if b2 != 0.0 {
            sink.add_vertex_s(0, &Matrix3::zeros(), &Vector3::zeros(), self.kappa * b2);
        }
    }
}

/// Work of the loads: `−F s − f_ext · u` (F = total grasp force F_left + F_right, since both
/// fingers close by s; `f_ext` an optional nodal force vector, 3 n_vertices, N).
pub struct Work<'a> {
    pub force: f64,
    pub external: Option<&'a [f64]>,
}

impl Energy for Work<'_> {
    fn value(&self, x: &[f64]) -> f64 {
        let n = x.len() - 1;
        let ext: f64 = self
            .external
            .map_or(0.0, |f| f.iter().zip(x).map(|(a, b)| a * b).sum());
        -self.force * x[n] - ext
    }
    fn gradient(&self, x: &[f64], g: &mut [f64]) {
        let n = x.len() - 1;
        g[n] -= self.force;
        if let Some(f) = self.external {
            for (gi, fi) in g.iter_mut().zip(f) {
                *gi -= fi;
            }
        }
    }
    fn hessian(&self, _x: &[f64], _project: bool, _sink: &mut dyn HessianSink) {}
}
