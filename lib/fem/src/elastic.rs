//! Elastic energy `Σ_e V_e Ψ(F_e)` of linear tets (stable Neo-Hookean, [`crate::material`]).
//! Element forces are the columns of `−V_e P B_eᵀ` (vertex 0 takes minus their sum); the 12×12
//! Hessian is `V_e Gᵀ (∂²Ψ/∂F²) G` with the constant map `G = ∂vec F/∂x_e` (Sifakis & Barbič
//! 2012). Projection clamps the 9×9 `∂²Ψ/∂F²` to PSD in its closed-form eigensystem
//! ([`crate::material::Snh::dpdf_projected`]), which makes the 12×12 block PSD.

use nalgebra::{Matrix3, SMatrix, Vector3};
use rayon::prelude::*;

use crate::energy::{Energy, HessianSink};
use crate::material::{Matrix9, Snh};
use crate::mesh::FemMesh;

pub type Matrix12 = SMatrix<f64, 12, 12>;

/// Elements per rayon task.
const CHUNK: usize = 256;

/// Elements whose Hessians are computed together before they are added to the matrix.
const ASSEMBLY_BLOCK: usize = 1024;

pub struct Elastic<'a> {
    pub mesh: &'a FemMesh,
    pub material: Snh,
}

/// Coefficients `c_a` with `F = Σ_a x_a c_aᵀ` (rows of B for vertices 1..3, minus their sum for 0).
#[inline]
fn coeffs(b: &Matrix3<f64>) -> [Vector3<f64>; 4] {
    let r = |k: usize| Vector3::new(b[(k, 0)], b[(k, 1)], b[(k, 2)]);
    let (c1, c2, c3) = (r(0), r(1), r(2));
    [-(c1 + c2 + c3), c1, c2, c3]
}

/// `V Gᵀ A G` for the coefficient vectors `c`.
pub fn element_hessian(a: &Matrix9, c: &[Vector3<f64>; 4], vol: f64) -> Matrix12 {
    // AG (9×12): AG[r, 3b+k] = Σ_l A[r, k+3l] c_b[l]
    let mut ag = SMatrix::<f64, 9, 12>::zeros();
    for b in 0..4 {
        for k in 0..3 {
            for r in 0..9 {
                ag[(r, 3 * b + k)] =
                    a[(r, k)] * c[b][0] + a[(r, k + 3)] * c[b][1] + a[(r, k + 6)] * c[b][2];
            }
        }
    }
    let mut h = Matrix12::zeros();
    for col in 0..12 {
        for a_ in 0..4 {
            for i in 0..3 {
                h[(3 * a_ + i, col)] = vol
                    * (c[a_][0] * ag[(i, col)]
                        + c[a_][1] * ag[(i + 3, col)]
                        + c[a_][2] * ag[(i + 6, col)]);
            }
        }
    }
    h
}

impl Elastic<'_> {
    fn element_value(&self, u: &[f64], e: usize) -> f64 {
        self.mesh.volume[e] * self.material.psi(&self.mesh.deformation_gradient(u, e))
    }

    /// Per-element energies (J), in element order.
    pub fn element_values(&self, u: &[f64]) -> Vec<f64> {
        (0..self.mesh.tets.len())
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|e| self.element_value(u, e))
            .collect()
    }

    /// The 12×12 Hessian of element `e` (projected or not).
    pub fn element_hessian_at(&self, u: &[f64], e: usize, project: bool) -> Matrix12 {
        let f = self.mesh.deformation_gradient(u, e);
        let a = if project {
            self.material.dpdf_projected(&f)
        } else {
            self.material.dpdf(&f)
        };
        element_hessian(&a, &coeffs(&self.mesh.dm_inv[e]), self.mesh.volume[e])
    }
}

impl Energy for Elastic<'_> {
    fn value(&self, x: &[f64]) -> f64 {
        self.element_values(x).iter().sum()
    }

    fn gradient(&self, x: &[f64], g: &mut [f64]) {
        let forces: Vec<[Vector3<f64>; 4]> = (0..self.mesh.tets.len())
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|e| {
                let f = self.mesh.deformation_gradient(x, e);
                let pb =
                    self.material.pk1(&f) * self.mesh.dm_inv[e].transpose() * self.mesh.volume[e];
                let (g1, g2, g3) = (
                    pb.column(0).into_owned(),
                    pb.column(1).into_owned(),
                    pb.column(2).into_owned(),
                );
                [-(g1 + g2 + g3), g1, g2, g3]
            })
            .collect();
        for (e, fe) in forces.iter().enumerate() {
            for (a, &v) in self.mesh.tets[e].iter().enumerate() {
                for i in 0..3 {
                    g[3 * v + i] += fe[a][i];
                }
            }
        }
    }

    fn hessian(&self, x: &[f64], project: bool, sink: &mut dyn HessianSink) {
        // blocks of elements, so the 12×12 matrices stay in cache between computing and adding
        let nt = self.mesh.tets.len();
        let mut block = Vec::with_capacity(ASSEMBLY_BLOCK.min(nt));
        for start in (0..nt).step_by(ASSEMBLY_BLOCK) {
            let end = (start + ASSEMBLY_BLOCK).min(nt);
            (start..end)
                .into_par_iter()
                .with_min_len(CHUNK)
                .map(|e| self.element_hessian_at(x, e, project))
                .collect_into_vec(&mut block);
            for (k, h) in block.iter().enumerate() {
                sink.add_tet(start + k, &self.mesh.tets[start + k], h);
            }
        }
    }

    fn base(&self, x0: &[f64]) -> Vec<f64> {
        self.element_values(x0)
    }

    fn delta_from(&self, base: &[f64], x1: &[f64]) -> (f64, Vec<f64>) {
        let values = self.element_values(x1);
        (values.iter().zip(base).map(|(v, b)| v - b).sum(), values)
    }
}
