//! Stable Neo-Hookean material (Smith, de Goes & Kim 2018, in the form without the
//! `log(I_C + 1)` term used by "Dynamic Deformables"):
//!
//! `Ψ(F) = μ/2 (I_C − 3) − μ (J − 1) + λ'/2 (J − 1)²`, `I_C = ‖F‖²_F`, `J = det F`,
//! with `μ = μ_L` and `λ' = λ_L + μ_L` (Lamé parameters of E, ν), so that the small-strain
//! expansion is `μ_L ‖ε‖² + λ_L/2 (tr ε)²`: linear elasticity with the same E and ν.
//!
//! Matrices of `F` are vectorised column-major: `vec(F)[i + 3 j] = F[(i, j)]`.

use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};

pub type Matrix9 = SMatrix<f64, 9, 9>;
pub type Vector9 = SVector<f64, 9>;

/// Material constants of the stable Neo-Hookean energy (Pa).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snh {
    /// μ = μ_L (Pa).
    pub mu: f64,
    /// λ' = λ_L + μ_L (Pa).
    pub lambda: f64,
}

impl Snh {
    /// From Young's modulus (Pa) and Poisson ratio (−1 < ν < 0.5).
    pub fn from_youngs(e: f64, nu: f64) -> Self {
        let mu_l = e / (2.0 * (1.0 + nu));
        let lambda_l = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
        Snh {
            mu: mu_l,
            lambda: lambda_l + mu_l,
        }
    }

    /// Energy density Ψ(F) (J/m³).
    pub fn psi(&self, f: &Matrix3<f64>) -> f64 {
        let ic = f.norm_squared();
        let j = f.determinant();
        0.5 * self.mu * (ic - 3.0) - self.mu * (j - 1.0) + 0.5 * self.lambda * (j - 1.0) * (j - 1.0)
    }

    /// First Piola–Kirchhoff stress P = ∂Ψ/∂F (Pa).
    pub fn pk1(&self, f: &Matrix3<f64>) -> Matrix3<f64> {
        let j = f.determinant();
        f * self.mu + cofactor(f) * (self.lambda * (j - 1.0) - self.mu)
    }

    /// ∂²Ψ/∂F² as a 9×9 matrix on column-major vec(F):
    /// `μ I₉ + λ' g gᵀ + (λ'(J−1) − μ) H_J`, `g = vec(cof F)`.
    pub fn dpdf(&self, f: &Matrix3<f64>) -> Matrix9 {
        let j = f.determinant();
        let g = vec9(&cofactor(f));
        let mut h = Matrix9::identity() * self.mu + g * g.transpose() * self.lambda;
        let c = self.lambda * (j - 1.0) - self.mu;
        let cols = [
            f.column(0).into_owned(),
            f.column(1).into_owned(),
            f.column(2).into_owned(),
        ];
        // H_J blocks (k, l) = ∂cof_k/∂f_l: cof_0 = f1×f2, cof_1 = f2×f0, cof_2 = f0×f1.
        let blocks: [(usize, usize, usize, f64); 6] = [
            (0, 1, 2, -1.0),
            (0, 2, 1, 1.0),
            (1, 0, 2, 1.0),
            (1, 2, 0, -1.0),
            (2, 0, 1, -1.0),
            (2, 1, 0, 1.0),
        ];
        for (k, l, m, sign) in blocks {
            let x = skew(&cols[m]) * (sign * c);
            for a in 0..3 {
                for b in 0..3 {
                    h[(3 * k + a, 3 * l + b)] += x[(a, b)];
                }
            }
        }
        h
    }

    /// Cauchy stress σ = P Fᵀ / J = (μ/J) F Fᵀ + (λ'(J−1) − μ) I (Pa).
    pub fn cauchy(&self, f: &Matrix3<f64>) -> Matrix3<f64> {
        let j = f.determinant();
        f * f.transpose() * (self.mu / j)
            + Matrix3::identity() * (self.lambda * (j - 1.0) - self.mu)
    }
}

/// Cofactor matrix: columns `[f₁×f₂, f₂×f₀, f₀×f₁]` (= J F⁻ᵀ).
pub fn cofactor(f: &Matrix3<f64>) -> Matrix3<f64> {
    let (f0, f1, f2) = (f.column(0), f.column(1), f.column(2));
    Matrix3::from_columns(&[f1.cross(&f2), f2.cross(&f0), f0.cross(&f1)])
}

/// Cross-product matrix `[v]ₓ` with `[v]ₓ w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Column-major vectorisation.
pub fn vec9(m: &Matrix3<f64>) -> Vector9 {
    Vector9::from_column_slice(m.as_slice())
}

/// von Mises equivalent stress `sqrt(3/2 s:s)`, `s = σ − tr(σ)/3 I` (Pa).
pub fn von_mises(s: &Matrix3<f64>) -> f64 {
    let (a, b, c) = (s[(0, 0)], s[(1, 1)], s[(2, 2)]);
    let sh = s[(0, 1)] * s[(0, 1)] + s[(1, 2)] * s[(1, 2)] + s[(2, 0)] * s[(2, 0)];
    (0.5 * ((a - b).powi(2) + (b - c).powi(2) + (c - a).powi(2)) + 3.0 * sh)
        .max(0.0)
        .sqrt()
}

/// Projects the stable Neo-Hookean Hessian `h = ∂²Ψ/∂F²` at `f` onto the PSD cone in the
/// analytic eigenbasis of isotropic energies (Smith, de Goes & Kim 2019): with `F = U Σ Vᵀ`,
/// the matrices `U M Vᵀ` for the three twists `(e_j e_kᵀ − e_k e_jᵀ)/√2`, the three flips
/// `(e_j e_kᵀ + e_k e_jᵀ)/√2` and the three scalings `e_i e_iᵀ` are orthonormal, `h` is
/// diagonal on the first six and leaves the span of the scalings invariant, so only a 3×3
/// eigenproblem remains. Falls back to [`project_psd9`] if the block structure does not hold
/// to round-off (it always should).
pub fn project_psd_isotropic(h: &Matrix9, f: &Matrix3<f64>) -> Matrix9 {
    if nalgebra::Cholesky::new(*h).is_some() {
        return *h;
    }
    analytic_projection(h, f).unwrap_or_else(|| project_psd9(h))
}

/// The projection of [`project_psd_isotropic`] in the analytic eigenbasis, `None` if `h` is
/// not block-diagonal there to round-off.
fn analytic_projection(h: &Matrix9, f: &Matrix3<f64>) -> Option<Matrix9> {
    let svd = f.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let mut q = Matrix9::zeros();
    let basis = |m: Matrix3<f64>| vec9(&(u * m * vt));
    for (col, (j, k)) in [(1usize, 2usize), (2, 0), (0, 1)].into_iter().enumerate() {
        let mut t = Matrix3::zeros();
        t[(j, k)] = r;
        t[(k, j)] = -r;
        q.set_column(col, &basis(t));
        t[(k, j)] = r;
        q.set_column(3 + col, &basis(t));
        let mut d = Matrix3::zeros();
        d[(col, col)] = 1.0;
        q.set_column(6 + col, &basis(d));
    }
    let b = q.transpose() * h * q;
    // off-block entries: everything but the diagonal of the first six and the 3×3 corner
    let scale = b.abs().max().max(1e-300);
    let mut off = 0.0f64;
    for i in 0..9 {
        for j in 0..9 {
            if i != j && (i < 6 || j < 6) {
                off = off.max(b[(i, j)].abs());
            }
        }
    }
    if off > 1e-9 * scale {
        return None;
    }
    let mut lam = Vector9::zeros();
    let mut w = Matrix9::zeros();
    for i in 0..6 {
        lam[i] = b[(i, i)];
        w.set_column(i, &q.column(i));
    }
    let corner = b.fixed_view::<3, 3>(6, 6).into_owned();
    let eig = SymmetricEigen::new((corner + corner.transpose()) * 0.5);
    let qs = q.fixed_view::<9, 3>(0, 6) * eig.eigenvectors;
    for i in 0..3 {
        lam[6 + i] = eig.eigenvalues[i];
        w.set_column(6 + i, &qs.column(i));
    }
    let mut out = Matrix9::zeros();
    for i in 0..9 {
        if lam[i] > 0.0 {
            let c = w.column(i);
            out += c * c.transpose() * lam[i];
        }
    }
    Some((out + out.transpose()) * 0.5)
}

macro_rules! psd_projection {
    ($name:ident, $n:literal) => {
        /// Projects a symmetric matrix onto the positive semidefinite cone by clamping negative
        /// eigenvalues to zero (returns the input unchanged when it is PSD up to round-off, 1e-12 of the largest |eigenvalue|).
        pub fn $name(m: &SMatrix<f64, $n, $n>) -> SMatrix<f64, $n, $n> {
            // a Cholesky factor exists only for a positive definite matrix, which is returned
            // unchanged below anyway; it costs a small fraction of the eigendecomposition
            if nalgebra::Cholesky::new(*m).is_some() {
                return *m;
            }
            let eig = SymmetricEigen::new(*m);
            let big = eig.eigenvalues.iter().fold(0.0f64, |a, l| a.max(l.abs()));
            if eig.eigenvalues.iter().all(|&l| l >= -1e-12 * big) {
                return *m;
            }
            let lam = eig.eigenvalues.map(|l| l.max(0.0));
            let q = eig.eigenvectors;
            let out = q * SMatrix::<f64, $n, $n>::from_diagonal(&lam) * q.transpose();
            (out + out.transpose()) * 0.5
        }
    };
}
psd_projection!(project_psd9, 9);
psd_projection!(project_psd4, 4);

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_f() -> Matrix3<f64> {
        Matrix3::new(1.1, 0.2, -0.1, 0.05, 0.9, 0.15, -0.2, 0.1, 1.05)
    }

    #[test]
    fn pk1_and_dpdf_match_finite_differences() {
        let m = Snh::from_youngs(1e5, 0.3);
        for f in [
            sample_f(),
            Matrix3::new(0.5, 0.3, 0.0, -0.2, -0.4, 0.1, 0.0, 0.2, 0.7),
        ] {
            let p = m.pk1(&f);
            let h = m.dpdf(&f);
            let eps = 1e-6;
            for k in 0..9 {
                let mut fp = f;
                let mut fm = f;
                fp.as_mut_slice()[k] += eps;
                fm.as_mut_slice()[k] -= eps;
                let dpsi = (m.psi(&fp) - m.psi(&fm)) / (2.0 * eps);
                assert!(
                    (dpsi - p.as_slice()[k]).abs() <= 1e-6 * p.norm().max(m.mu),
                    "P[{k}]"
                );
                let dp = (vec9(&m.pk1(&fp)) - vec9(&m.pk1(&fm))) / (2.0 * eps);
                assert!((dp - h.column(k)).norm() <= 1e-6 * h.norm(), "H col {k}");
            }
        }
    }

    #[test]
    fn small_strain_limit_is_linear_elasticity() {
        let (e, nu) = (1e6, 0.3);
        let m = Snh::from_youngs(e, nu);
        let mu_l = e / (2.0 * (1.0 + nu));
        let lam_l = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
        let h = 1e-7;
        let grad = Matrix3::new(0.3, 0.1, -0.2, 0.4, -0.5, 0.2, 0.0, 0.3, 0.6) * h;
        let eps = (grad + grad.transpose()) * 0.5;
        let lin = eps * (2.0 * mu_l) + Matrix3::identity() * (lam_l * eps.trace());
        let f = Matrix3::identity() + grad;
        assert!((m.cauchy(&f) - lin).norm() <= 1e-5 * lin.norm());
        assert!(m.psi(&Matrix3::identity()).abs() < 1e-9 * m.mu);
        assert!(m.pk1(&Matrix3::identity()).norm() < 1e-9 * m.mu);
    }

    #[test]
    fn projection_gives_psd_and_keeps_psd_matrices() {
        let m = Snh::from_youngs(1e5, 0.45);
        let f = Matrix3::new(0.3, 0.1, 0.0, 0.0, -0.2, 0.1, 0.1, 0.0, 0.4);
        let h = m.dpdf(&f);
        let p = project_psd9(&h);
        assert!(
            SymmetricEigen::new(p)
                .eigenvalues
                .iter()
                .all(|&l| l > -1e-9 * h.norm())
        );
        let spd = m.dpdf(&Matrix3::identity());
        assert_eq!(project_psd9(&spd), spd);
    }

    #[test]
    fn analytic_projection_matches_the_eigendecomposition() {
        let m = Snh::from_youngs(5e4, 0.3);
        let mut checked = 0;
        let fs = [
            Matrix3::new(0.6, 0.1, 0.0, -0.05, 0.7, 0.1, 0.02, -0.1, 0.9),
            Matrix3::new(0.3, 0.1, 0.0, 0.0, -0.2, 0.1, 0.1, 0.0, 0.4), // inverted
            Matrix3::from_diagonal(&Vector3::new(0.8, 0.8, 1.1)),       // repeated singular values
            Matrix3::from_diagonal(&Vector3::new(0.7, 0.7, 0.7)),
            Matrix3::identity(),
            sample_f(),
        ];
        for f in fs {
            let h = m.dpdf(&f);
            let want = project_psd9(&h);
            let got = analytic_projection(&h, &f).expect("block structure");
            assert!(
                (got - want).norm() <= 1e-9 * h.norm(),
                "F = {f}: |Δ| = {:e}",
                (got - want).norm()
            );
            checked += 1;
        }
        // pseudo-random deformation gradients around compression
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for _ in 0..200 {
            let f = Matrix3::identity() * 0.8 + Matrix3::from_fn(|_, _| 0.6 * next());
            let h = m.dpdf(&f);
            let got = analytic_projection(&h, &f).expect("block structure");
            assert!(
                (got - project_psd9(&h)).norm() <= 1e-8 * h.norm(),
                "F = {f}"
            );
            assert_eq!(project_psd_isotropic(&h, &f), {
                if nalgebra::Cholesky::new(h).is_some() {
                    h
                } else {
                    got
                }
            });
            checked += 1;
        }
        assert_eq!(checked, 206);
    }

    #[test]
    fn von_mises_of_uniaxial_and_pure_shear() {
        let uni = Matrix3::from_diagonal(&Vector3::new(0.0, -5.0, 0.0));
        assert!((von_mises(&uni) - 5.0).abs() < 1e-12);
        let mut sh = Matrix3::zeros();
        sh[(0, 1)] = 2.0;
        sh[(1, 0)] = 2.0;
        assert!((von_mises(&sh) - 2.0 * 3f64.sqrt()).abs() < 1e-12);
        assert!(von_mises(&(Matrix3::identity() * 7.0)).abs() < 1e-12);
    }
}
