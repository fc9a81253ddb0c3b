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
    /// [`Snh::dpdf`] projected onto the PSD cone in closed form. With the rotation-variant SVD
    /// `F = U Σ Vᵀ` (det U = det V = 1, so σ₃ < 0 for an inverted element) and
    /// `c = λ'(J − 1) − μ`, the eigenpairs of `∂²Ψ/∂F²` are (Smith, de Goes & Kim 2019):
    /// twists `vec(U (e_j e_kᵀ − e_k e_jᵀ) Vᵀ)/√2` with `μ + c σ_i` and flips
    /// `vec(U (e_j e_kᵀ + e_k e_jᵀ) Vᵀ)/√2` with `μ − c σ_i` (`i` the index not in `{j, k}`),
    /// and in the span of the scalings `vec(U e_i e_iᵀ Vᵀ)` the 3×3 matrix
    /// `μ I + λ' p pᵀ + c S` (`p_i = J/σ_i`, `S_ij = σ_k` off the diagonal). Only the negative
    /// modes are removed from the Hessian: `H − Σ_{λ<0} λ w wᵀ`, so a PSD Hessian is returned
    /// unchanged and no 9×9 eigenproblem is solved.
    pub fn dpdf_projected(&self, f: &Matrix3<f64>) -> Matrix9 {
        let mut h = self.dpdf(f);
        // a positive definite Hessian (a 9×9 Cholesky factor exists) is its own projection
        if nalgebra::Cholesky::new(h).is_some() {
            return h;
        }
        let Some((u, sig, v)) = rotation_variant_svd(f) else {
            return project_psd9(&h);
        };
        let j = sig[0] * sig[1] * sig[2];
        let c = self.lambda * (j - 1.0) - self.mu;
        let r = std::f64::consts::FRAC_1_SQRT_2;
        let outer = |a: &Vector3<f64>, b: &Vector3<f64>| vec9(&(a * b.transpose()));
        let remove = |h: &mut Matrix9, lam: f64, w: &Vector9| {
            if lam < 0.0 {
                *h -= w * w.transpose() * lam;
            }
        };
        for (i, (a, b)) in [(0usize, (1usize, 2usize)), (1, (2, 0)), (2, (0, 1))] {
            let (ua, ub) = (u.column(a).into_owned(), u.column(b).into_owned());
            let (va, vb) = (v.column(a).into_owned(), v.column(b).into_owned());
            let (x, y) = (outer(&ua, &vb), outer(&ub, &va));
            remove(&mut h, self.mu + c * sig[i], &((x - y) * r));
            remove(&mut h, self.mu - c * sig[i], &((x + y) * r));
        }
        let pv = Vector3::new(sig[1] * sig[2], sig[0] * sig[2], sig[0] * sig[1]);
        let mut a = Matrix3::identity() * self.mu + pv * pv.transpose() * self.lambda;
        for (p, q, k) in [(0usize, 1usize, 2usize), (0, 2, 1), (1, 2, 0)] {
            a[(p, q)] += c * sig[k];
            a[(q, p)] += c * sig[k];
        }
        if nalgebra::Cholesky::new(a).is_none() {
            let eig = SymmetricEigen::new(a);
            let d: [Vector9; 3] = std::array::from_fn(|i| {
                outer(&u.column(i).into_owned(), &v.column(i).into_owned())
            });
            for (k, &lam) in eig.eigenvalues.iter().enumerate() {
                let e = eig.eigenvectors.column(k);
                remove(&mut h, lam, &(d[0] * e[0] + d[1] * e[1] + d[2] * e[2]));
            }
        }
        h
    }
}

/// `F = U diag(σ) Vᵀ` with proper rotations U and V: a reflection is moved into the sign of
/// the smallest singular value. `None` if the SVD does not converge.
pub fn rotation_variant_svd(
    f: &Matrix3<f64>,
) -> Option<(Matrix3<f64>, Vector3<f64>, Matrix3<f64>)> {
    let svd = f.svd_unordered(true, true);
    let (mut u, mut v) = (svd.u?, svd.v_t?.transpose());
    let mut sig = svd.singular_values;
    let k = sig.imin();
    if u.determinant() < 0.0 {
        u.column_mut(k).neg_mut();
        sig[k] = -sig[k];
    }
    if v.determinant() < 0.0 {
        v.column_mut(k).neg_mut();
        sig[k] = -sig[k];
    }
    Some((u, sig, v))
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
    fn closed_form_projection_matches_the_eigendecomposition() {
        let m = Snh::from_youngs(5e4, 0.3);
        let mut fs = vec![
            Matrix3::new(0.6, 0.1, 0.0, -0.05, 0.7, 0.1, 0.02, -0.1, 0.9),
            Matrix3::new(0.3, 0.1, 0.0, 0.0, -0.2, 0.1, 0.1, 0.0, 0.4), // inverted
            Matrix3::from_diagonal(&Vector3::new(0.8, 0.8, 1.1)),       // repeated singular values
            Matrix3::from_diagonal(&Vector3::new(0.7, 0.7, 0.7)),
            Matrix3::from_diagonal(&Vector3::new(1.2, -0.9, 1.0)), // a reflection
            Matrix3::identity(),
            sample_f(),
        ];
        let mut state = 987654321u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for k in 0..400 {
            // around rest (near-zero twist modes), around compression, and far from both
            let (base, spread) = [(1.0, 0.05), (0.8, 0.6), (0.5, 1.5)][k % 3];
            fs.push(Matrix3::identity() * base + Matrix3::from_fn(|_, _| spread * next()));
        }
        let mut projected = 0;
        for f in &fs {
            let h = m.dpdf(f);
            let want = project_psd9(&h);
            let got = m.dpdf_projected(f);
            assert!(
                (got - want).norm() <= 1e-8 * h.norm(),
                "F = {f}: |Δ| = {:e}",
                (got - want).norm()
            );
            projected += usize::from(got != h);
        }
        // most of these Hessians are indefinite, so the test exercises the removal
        assert!(projected > fs.len() / 2, "{projected} of {}", fs.len());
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
