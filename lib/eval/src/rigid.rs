//! The rigid part of a displacement field and what is left after it.
//!
//! A grasped object floats between two pads, so much of its displacement can be a rigid turn
//! and shift that the grasp as a whole sets (a soft frictional mode), not deformation. The
//! *residual deformation* of a field u on rest positions x is what is left after the best
//! rigid fit (Kabsch 1976): with R, t minimising Σ‖x_i + u_i − (R x_i + t)‖², the residual of
//! vertex i is x_i + u_i − (R x_i + t). Q_res, the mean residual norm, measures deformation
//! alone; Q_def, the paper's mean ‖u‖, measures all motion.

use nalgebra::{Matrix3, Point3, Vector3};

/// The best rigid motion x ↦ R x + t taking `rest` to `rest + disp` in the least-squares sense
/// (proper rotation, det R = +1).
pub fn rigid_fit(rest: &[Point3<f64>], disp: &[Vector3<f64>]) -> (Matrix3<f64>, Vector3<f64>) {
    assert_eq!(rest.len(), disp.len(), "one displacement per rest position");
    let n = rest.len().max(1) as f64;
    let cx = rest.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    let cy = cx + disp.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, u) in rest.iter().zip(disp) {
        let a = p.coords - cx;
        let b = p.coords + u - cy;
        h += a * b.transpose();
    }
    let r = kabsch_rotation(&h);
    (r, cy - r * cx)
}

/// The proper rotation R maximising tr(R H) for the cross-covariance H = Σ a_i b_iᵀ of centred
/// rest positions a_i and centred moved positions b_i: the rotation of the best rigid fit.
pub fn kabsch_rotation(h: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = h.svd(true, true);
    let (u, vt) = (
        svd.u.expect("u was asked for"),
        svd.v_t.expect("v_t was asked for"),
    );
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose()
}

/// Mean over vertices of the residual norm ‖x + u − (R x + t)‖ after the best rigid fit (m).
/// `disp` holds whole vectors (3 floats per vertex).
pub fn residual_mean(rest: &[Point3<f64>], disp: &[f32]) -> f64 {
    let u: Vec<Vector3<f64>> = disp
        .chunks_exact(3)
        .map(|c| Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64))
        .collect();
    if u.is_empty() {
        return f64::NAN;
    }
    let (r, t) = rigid_fit(rest, &u);
    let sum: f64 = rest
        .iter()
        .zip(&u)
        .map(|(p, d)| (p.coords + d - (r * p.coords + t)).norm())
        .sum();
    sum / u.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn cloud() -> Vec<Point3<f64>> {
        // an irregular set of points (no symmetry that would make the fit ambiguous)
        (0..40)
            .map(|i| {
                let f = i as f64;
                Point3::new(
                    0.03 * (0.37 * f).sin(),
                    0.02 * (0.61 * f + 0.3).cos(),
                    0.01 * (f * 0.13).sin() + 0.001 * f,
                )
            })
            .collect()
    }

    fn flat(u: &[Vector3<f64>]) -> Vec<f32> {
        u.iter().flat_map(|v| v.iter().map(|&x| x as f32)).collect()
    }

    #[test]
    fn a_rigid_motion_leaves_no_residual() {
        let x = cloud();
        let rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(0.3, -1.0, 0.5)), 0.2);
        let t = Vector3::new(1e-3, -2e-3, 5e-4);
        let u: Vec<Vector3<f64>> = x.iter().map(|p| rot * p.coords + t - p.coords).collect();
        let (r, tt) = rigid_fit(&x, &u);
        assert!((r - rot.matrix()).norm() < 1e-12, "rotation recovered");
        assert!((tt - t).norm() < 1e-12, "translation recovered");
        // f32 displacements: the residual is f32 rounding of millimetre values
        let res = residual_mean(&x, &flat(&u));
        assert!(res < 1e-8, "residual {res}");
    }

    #[test]
    fn a_pure_strain_is_all_residual_and_a_turn_does_not_change_it() {
        let x = cloud();
        let c = x.iter().map(|p| p.coords).sum::<Vector3<f64>>() / x.len() as f64;
        // a uniaxial squeeze along z about the centroid: a rotation can take up only the part
        // of it that the cloud's xz and yz spread turns into a shear, so most of it is residual
        let strain: Vec<Vector3<f64>> = x
            .iter()
            .map(|p| Vector3::new(0.0, 0.0, -0.05 * (p.z - c.z)))
            .collect();
        let all: f64 = strain.iter().map(|v| v.norm()).sum::<f64>() / x.len() as f64;
        let res = residual_mean(&x, &flat(&strain));
        assert!(
            res <= all * (1.0 + 1e-6) && res > 0.8 * all,
            "{res} of {all}"
        );
        // the same strain followed by a rigid turn and shift has the same residual
        let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.05);
        let t = Vector3::new(2e-3, 0.0, -1e-3);
        let moved: Vec<Vector3<f64>> = x
            .iter()
            .zip(&strain)
            .map(|(p, s)| rot * (p.coords + s) + t - p.coords)
            .collect();
        let res2 = residual_mean(&x, &flat(&moved));
        assert!((res2 - res).abs() < 1e-3 * res, "{res2} vs {res}");
        // while the paper's Q_def (mean ‖u‖) grows with the rigid part
        let q_def: f64 = moved.iter().map(|v| v.norm()).sum::<f64>() / x.len() as f64;
        assert!(q_def > 2.0 * res);
    }

    #[test]
    fn a_reflection_is_never_the_fit() {
        // a planar cloud mirrored through its plane: the best proper rotation is not the mirror
        let x: Vec<Point3<f64>> = (0..12)
            .map(|i| {
                let a = i as f64 * 0.5;
                Point3::new(a.cos() * 0.01 * (1.0 + 0.1 * a), a.sin() * 0.01, 0.0)
            })
            .collect();
        let u: Vec<Vector3<f64>> = x
            .iter()
            .map(|p| Vector3::new(0.0, -2.0 * p.y, 0.0))
            .collect();
        let (r, _) = rigid_fit(&x, &u);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }
}
