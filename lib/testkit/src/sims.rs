//! `sims` rows of a force ramp, without FEM.

use defgrasp_core::schema::sims::{SimRow, SimStatus};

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
