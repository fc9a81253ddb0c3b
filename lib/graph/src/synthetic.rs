//! Synthetic objects and simulations of realistic size, for tests and benchmarks of the graph
//! stage (no meshing or FEM needed).

use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::sims::{SimRow, SimStatus};

/// A cube lattice of `n³` vertices with spacing `h` (m), centred at the origin, each cell split
/// into 6 positively oriented tets (Kuhn subdivision). Boundary lattice vertices are surface
/// vertices; `surface_faces` is left empty (the graph does not use it).
pub fn lattice_object(object_id: &str, n: usize, h: f64) -> ObjectRow {
    assert!(n >= 2, "a lattice needs at least 2 vertices per side");
    let c = (n - 1) as f64 * h / 2.0;
    let idx = |i: usize, j: usize, k: usize| ((i * n + j) * n + k) as u32;
    let mut vertices = Vec::with_capacity(n * n * n);
    let mut is_surface = Vec::with_capacity(n * n * n);
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                vertices.push([i as f64 * h - c, j as f64 * h - c, k as f64 * h - c]);
                is_surface.push([i, j, k].iter().any(|&a| a == 0 || a == n - 1));
            }
        }
    }
    const PERMS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut tets = Vec::with_capacity(6 * (n - 1).pow(3));
    for i in 0..n - 1 {
        for j in 0..n - 1 {
            for k in 0..n - 1 {
                for p in PERMS {
                    let mut at = [i, j, k];
                    let mut t = [idx(i, j, k); 4];
                    for (s, &axis) in p.iter().enumerate() {
                        at[axis] += 1;
                        t[s + 1] = idx(at[0], at[1], at[2]);
                    }
                    if signed_volume(&vertices, &t) < 0.0 {
                        t.swap(2, 3);
                    }
                    tets.push(t);
                }
            }
        }
    }
    let side = (n - 1) as f64 * h;
    ObjectRow {
        object_id: object_id.into(),
        category: "cuboid".into(),
        params: format!("{{\"size\":[{side},{side},{side}]}}"),
        vertices,
        tets,
        surface_faces: Vec::new(),
        is_surface,
        volume: side.powi(3),
        min_dihedral_deg: 45.0,
        max_dihedral_deg: 90.0,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: h,
    }
}

fn signed_volume(v: &[[f64; 3]], t: &[u32; 4]) -> f64 {
    let p = |i: usize| nalgebra::Vector3::from(v[t[i] as usize]);
    (p(1) - p(0)).dot(&(p(2) - p(0)).cross(&(p(3) - p(0)))) / 6.0
}

/// The `sims` rows of one (grasp, modulus): `n_substeps` substeps of a linear 0 → 15 N ramp
/// over `n_vertices` vertices. Targets encode where they came from, so a test can check that
/// they were copied in order: stress = `1000 · substep + vertex` Pa, displacement =
/// `(substep, vertex, grasp_id) · 1e-6` m.
pub fn ramp_sims(
    object_id: &str,
    grasp_id: u32,
    youngs_modulus: f64,
    n_vertices: usize,
    n_substeps: u16,
) -> Vec<SimRow> {
    (1..=n_substeps)
        .map(|s| SimRow {
            object_id: object_id.into(),
            grasp_id,
            youngs_modulus,
            poisson_ratio: 0.3,
            substep: s,
            force: 15.0 * s as f64 / n_substeps as f64,
            stress: (0..n_vertices)
                .map(|v| 1000.0 * s as f32 + v as f32)
                .collect(),
            displacement: (0..n_vertices)
                .map(|v| [s as f32 * 1e-6, v as f32 * 1e-6, grasp_id as f32 * 1e-6])
                .collect(),
            finger_disp: [1e-4 * s as f64, 1e-4 * s as f64],
            finger_force: [7.5 * s as f64 / n_substeps as f64; 2],
            strain_energy: 1e-4 * s as f64,
            newton_iters: 3,
            status: SimStatus::Ok,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_tets_are_positive_and_fill_the_cube() {
        let o = lattice_object("c", 4, 0.01);
        assert_eq!(o.vertices.len(), 64);
        assert_eq!(o.tets.len(), 6 * 27);
        let vol: f64 = o.tets.iter().map(|t| signed_volume(&o.vertices, t)).sum();
        assert!(o.tets.iter().all(|t| signed_volume(&o.vertices, t) > 0.0));
        assert!((vol - 0.03f64.powi(3)).abs() < 1e-15);
        assert_eq!(o.is_surface.iter().filter(|&&s| !s).count(), 8);
    }
}
