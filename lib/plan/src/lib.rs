//! # defgrasp-plan
//!
//! Grasp planning through a trained network (DefGraspNets §V, §VII):
//! - [`refine`]: the forward model Q(T) of a hand pose (the grasp graph rebuilt at T, every
//!   gripper quantity differentiable in T), sample-and-rank ([`refine::Planner::evaluate`]),
//!   the low/high/random selection, and gradient refinement of the 6D pose (Armijo line search,
//!   simulated annealing, refusal within the model's resolution);
//! - [`svgd`]: Stein variational gradient descent over a set of grasp poses, whose particles
//!   settle in several modes of Q, and the single-linkage clustering of refined poses into modes;
//! - [`session`]: the whole procedure of `refine` over input tables (rank → select → refine →
//!   cluster → `refined` rows), on worker threads.
//!
//! The network itself, its features and its training are `defgrasp-nn`; building graphs from
//! meshes and grasps is `defgrasp-graph`; grasp validity and the gripper model are
//! `defgrasp-grasp`.

pub mod refine;
pub mod session;
pub mod svgd;

/// Tests that seed or draw from libtorch's global generator hold this, so tests running in
/// parallel threads cannot interleave their draws.
#[cfg(test)]
static TEST_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[cfg(test)]
pub(crate) fn test_rng() -> std::sync::MutexGuard<'static, ()> {
    TEST_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

/// The lattice cube of the tests, with its id, and a grasp of it.
#[cfg(test)]
pub(crate) mod test_fixtures {
    pub use defgrasp_testkit::grasps::cube_grasp;

    /// A cube of `n³` lattice vertices with spacing `h` (m), id `cube-<n>`.
    pub fn cube(n: usize, h: f64) -> defgrasp_core::schema::objects::ObjectRow {
        defgrasp_testkit::lattice::cube_object(&format!("cube-{n}"), n, h)
    }
}
