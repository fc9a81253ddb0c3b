//! Ramps over input tables, as `femsim` runs them: each object's mesh and linear system are
//! prepared once, on first use, and shared by every ramp on it (from any thread); a ramp is one
//! grasp at one modulus, returned as its `sims` rows. A panic inside one ramp is that ramp's
//! `solver_failure`, not the run's; an object that cannot be meshed gives `bad_mesh` ramps.

use std::sync::{Arc, OnceLock};

use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::sims::SimRow;
use defgrasp_grasp::gripper::Pose;

use crate::sim::failed_ramp;
use crate::{FemMesh, LinearSystem, SimParams, Status, StepOutput, simulate_grasp};

/// A prepared mesh or why it cannot be simulated.
type MeshEntry = Result<Arc<(FemMesh, LinearSystem)>, String>;

/// The objects of a run with their meshes prepared on first use.
pub struct Ramps<'a> {
    objects: &'a [ObjectRow],
    meshes: Vec<OnceLock<MeshEntry>>,
}

impl<'a> Ramps<'a> {
    pub fn new(objects: &'a [ObjectRow]) -> Self {
        Ramps {
            objects,
            meshes: (0..objects.len()).map(|_| OnceLock::new()).collect(),
        }
    }

    /// The ramp of `grasp` on object `object` (an index into the objects) and its final status.
    pub fn run(
        &self,
        object: usize,
        grasp: &GraspRow,
        params: &SimParams,
    ) -> (Vec<SimRow>, Status) {
        let entry = self.meshes[object].get_or_init(|| {
            FemMesh::new(&self.objects[object])
                .map(|m| {
                    let sys = LinearSystem::new(&m, &[]);
                    Arc::new((m, sys))
                })
                .map_err(|e| e.to_string())
        });
        let nv = self.objects[object].vertices.len();
        let steps = match entry {
            Ok(ms) => std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                simulate_grasp(&ms.0, &ms.1, &Pose::from_row_major(&grasp.pose), params)
            }))
            .unwrap_or_else(|_| failed_ramp(nv, params, Status::SolverFailure)),
            Err(_) => failed_ramp(nv, params, Status::BadMesh),
        };
        let status = steps.last().map_or(Status::Ok, |s| s.status);
        (sim_rows(grasp, params, &steps), status)
    }
}

/// The `sims` rows of a ramp's steps (single-precision fields).
pub fn sim_rows(g: &GraspRow, params: &SimParams, steps: &[StepOutput]) -> Vec<SimRow> {
    steps
        .iter()
        .map(|s| SimRow {
            object_id: g.object_id.clone(),
            grasp_id: g.grasp_id,
            youngs_modulus: params.youngs,
            poisson_ratio: params.poisson,
            substep: s.substep as u16,
            force: s.force,
            stress: s.stress.iter().map(|&v| v as f32).collect(),
            displacement: s.displacement.iter().map(|d| d.map(|v| v as f32)).collect(),
            finger_disp: s.finger_disp,
            finger_force: s.finger_force,
            strain_energy: s.strain_energy,
            newton_iters: s.newton_iters as u32,
            status: s.status,
        })
        .collect()
}
