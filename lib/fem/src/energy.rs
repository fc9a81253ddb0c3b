//! The energy interface shared by every term of the incremental potential, the Hessian sinks
//! they write into, and the finite-difference checker all energy tests call.
//!
//! Degrees of freedom: `x = [u_0, u_1, …, u_{n−1}, s]`, the nodal displacements (m, 3 per
//! vertex) followed by the coupled finger closure s (m).

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

/// One term of the incremental potential.
pub trait Energy: Sync {
    /// Value (J). May be `+∞` outside the feasible set (barrier).
    fn value(&self, x: &[f64]) -> f64;
    /// Adds ∂E/∂x to `g`.
    fn gradient(&self, x: &[f64], g: &mut [f64]);
    /// Adds ∂²E/∂x² (projected to PSD per local block when `project`) to `sink`.
    fn hessian(&self, x: &[f64], project: bool, sink: &mut dyn HessianSink);
    /// What [`Energy::delta_from`] keeps of `x0` to evaluate `E(x1) − E(x0)` at several `x1`
    /// (the trial points of a line search); by default `E(x0)`.
    fn base(&self, x0: &[f64]) -> Vec<f64> {
        vec![self.value(x0)]
    }
    /// `E(x1) − E(x0)` from `base(x0)`, and `base(x1)` (a line search's accepted point is where
    /// the next one starts); a term whose total would cancel (elasticity) overrides both to sum
    /// per-element differences.
    fn delta_from(&self, base: &[f64], x1: &[f64]) -> (f64, Vec<f64>) {
        let v = self.value(x1);
        (v - base[0], vec![v])
    }
}

/// Receives local Hessian blocks. Contact and friction only touch the 3×3 diagonal block of a
/// vertex, its coupling with s and the s–s entry, so the global pattern is the tet adjacency.
pub trait HessianSink {
    /// A 12×12 tet block on the vertices `v` (`e` = tet index, for precomputed slots).
    fn add_tet(&mut self, e: usize, v: &[usize; 4], h: &SMatrix<f64, 12, 12>);
    /// The 4×4 block on `(x_i, s)`: `hxx` (3×3), `hxs` (3), `hss`.
    fn add_vertex_s(&mut self, i: usize, hxx: &Matrix3<f64>, hxs: &Vector3<f64>, hss: f64);
}

/// Dense Hessian (tests and small problems).
pub struct DenseSink(pub DMatrix<f64>);

impl DenseSink {
    pub fn new(n_dof: usize) -> Self {
        DenseSink(DMatrix::zeros(n_dof, n_dof))
    }
}

impl HessianSink for DenseSink {
    fn add_tet(&mut self, _e: usize, v: &[usize; 4], h: &SMatrix<f64, 12, 12>) {
        for a in 0..4 {
            for b in 0..4 {
                for i in 0..3 {
                    for k in 0..3 {
                        self.0[(3 * v[a] + i, 3 * v[b] + k)] += h[(3 * a + i, 3 * b + k)];
                    }
                }
            }
        }
    }
    fn add_vertex_s(&mut self, i: usize, hxx: &Matrix3<f64>, hxs: &Vector3<f64>, hss: f64) {
        let s = self.0.nrows() - 1;
        for a in 0..3 {
            for b in 0..3 {
                self.0[(3 * i + a, 3 * i + b)] += hxx[(a, b)];
            }
            self.0[(3 * i + a, s)] += hxs[a];
            self.0[(s, 3 * i + a)] += hxs[a];
        }
        self.0[(s, s)] += hss;
    }
}

/// Relative errors of an energy's gradient and Hessian against central differences.
#[derive(Debug, Clone, Copy)]
pub struct FdReport {
    /// ‖g − g_fd‖ / ‖g‖.
    pub gradient: f64,
    /// ‖H − H_fd‖_F / ‖H‖_F.
    pub hessian: f64,
    pub gradient_norm: f64,
}

/// Central-difference check of `energy` at `x` with step `h` on every DOF (unprojected Hessian).
pub fn finite_difference_check(energy: &dyn Energy, x: &[f64], h: f64) -> FdReport {
    let n = x.len();
    let mut g = vec![0.0; n];
    energy.gradient(x, &mut g);
    let mut sink = DenseSink::new(n);
    energy.hessian(x, false, &mut sink);
    let hess = sink.0;
    let mut g_fd = DVector::zeros(n);
    let mut h_fd = DMatrix::zeros(n, n);
    let mut xp = x.to_vec();
    for k in 0..n {
        xp[k] = x[k] + h;
        let ep = energy.value(&xp);
        let mut gp = vec![0.0; n];
        energy.gradient(&xp, &mut gp);
        xp[k] = x[k] - h;
        let em = energy.value(&xp);
        let mut gm = vec![0.0; n];
        energy.gradient(&xp, &mut gm);
        xp[k] = x[k];
        g_fd[k] = (ep - em) / (2.0 * h);
        for r in 0..n {
            h_fd[(r, k)] = (gp[r] - gm[r]) / (2.0 * h);
        }
    }
    let g = DVector::from_vec(g);
    let gn = g.norm().max(1e-300);
    FdReport {
        gradient: (&g - &g_fd).norm() / gn,
        hessian: (&hess - &h_fd).norm() / hess.norm().max(1e-300),
        gradient_norm: g.norm(),
    }
}
