//! # defgrasp-eval
//!
//! Scores predicted stress and deformation fields against simulated ground truth the way
//! DefGraspNets does, and prints the paper's tables:
//! - [`kendall`]: Kendall τ-b with scipy's tie handling, O(n log n) (Knight's algorithm);
//! - [`chamfer`]: area-uniform surface samples and the symmetric Chamfer distance d_C, with an
//!   exact k-d tree ([`kdtree`]) for the nearest neighbours;
//! - [`score`]: the join of `preds` with `sims` and the per-sample reductions (Q, MAE), reading
//!   the fields in place from the Arrow buffers ([`fields`]);
//! - [`table`]: grouping and aggregation into τ per group, pooled τ, MAE, planner hit rate;
//! - [`rigid`]: the best rigid fit of a displacement field and the residual deformation Q_res;
//! - [`planner`]: the planner metric (predicted extremes among the true extremes);
//! - [`planning`]: the grasp-planning check from femsim's truth (`evaluate planning`): true Q
//!   of the candidates and the refined groups, the planner metric, the width baseline;
//! - [`report`]: `metrics` rows, Markdown Tables I and II, charts;
//! - [`plot`]: small PNG chart functions (lines, scatter, box, bars) for any stage's reports.
//!
//! ```
//! use defgrasp_eval::kendall::kendall_tau_b;
//! let tau = kendall_tau_b(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]);
//! assert!((tau - 2.0 / 3.0).abs() < 1e-12);
//! ```
//!
//! It reads no files itself (the `evaluate` binary does the I/O), and it trains and predicts
//! nothing.

pub mod chamfer;
pub mod fields;
pub mod kdtree;
pub mod kendall;
pub mod planner;
pub mod planning;
pub mod plot;
pub mod report;
pub mod rigid;
pub mod score;
pub mod table;

pub use score::{SampleKey, SampleScore, Scorer};

/// The metric definitions, for `--help` texts and table captions.
pub const DEFINITIONS: &str = "\
Sample: one (object, grasp, Young's modulus, substep). Q_stress = mean over the object's vertices of the von Mises stress; Q_def = mean over the vertices of the displacement norm; Q_res = mean over the vertices of the residual displacement after the best rigid fit of the object's motion (Kabsch; deformation alone, without the floating object's rigid turn and shift); the same for the predictions.
kendall_tau_residual, kendall_tau_residual_pooled: the per-group and pooled τ below for Q_res.
baseline_width (metrics group): every metric with each predicted Q replaced by the grasp's antipodal width (evaluate --grasps), the baseline that needs no model.
kendall_tau_stress, kendall_tau_deformation: Kendall τ-b (ties as scipy.stats.kendalltau) between predicted and true Q over the grasps of one (object, modulus, substep) group, then the mean over the groups with at least 3 grasps (--min-grasps; groups with fewer are skipped and counted: kendall_groups_skipped; groups with a constant Q have no τ and are left out of the mean: the row's n is the number of groups averaged).
kendall_tau_*_pooled: one τ-b over all test trajectories (object, grasp, modulus), each reduced to the mean over its substeps of Q; for stress, Q averages only the vertices whose true stress exceeds 500 Pa (--stress-mask; substeps with no such vertex are left out, trajectories with none are left out of the τ), as the authors' code did.
mae_deformation_mm: mean over samples of the mean over vertices of ‖u_pred − u_true‖ (mm); mae_stress_kpa: likewise of |σ_pred − σ_true| (kPa).
chamfer_mm: d_C, for a test object the smallest symmetric Chamfer distance to any training object: mean nearest-neighbour distance from each object's area-uniform surface samples to the other's, both ways, summed (mm), objects in their centroid frames without rotation; chamfer_floor_mm: the same between two independent samplings of the test object (the estimator's floor).
planner_hit_rate_*: per (object, modulus) at its largest substep, the fraction of the predicted 10 lowest and 10 highest grasps (per 100 grasps, scaled to the group) that are among the true 30 lowest / highest (the paper's 88 %).
Column n of each metrics row: samples (samples, MAE), groups averaged (per-group τ), groups in all (kendall_groups*), trajectories (pooled τ), predicted extremes checked (planner), surface samples per object (chamfer rows of one object; objects averaged for group all).";

/// Errors in the inputs being scored; each names the sample it is about.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(
        "{key}: the preds row has no matching row in the truth table (same object_id, grasp_id, youngs_modulus, substep)"
    )]
    MissingTruth { key: SampleKey },
    #[error("{key}: appears twice in the {table} table")]
    Duplicate { table: &'static str, key: SampleKey },
    #[error("{key}: vertex counts differ: {detail}")]
    VertexCount { key: SampleKey, detail: String },
    #[error("{key}: {table} {column} at vertex {vertex} is {value}")]
    NotFinite {
        key: SampleKey,
        table: &'static str,
        column: &'static str,
        vertex: usize,
        value: f32,
    },
    #[error(transparent)]
    Column(#[from] defgrasp_core::schema::access::AccessError),
}

/// The reference fixtures computed with scipy and numpy: `$DEFGRASP_FIXTURES`, else the copy
/// shipped in `datasets/fixtures` (see its README) beside this crate. `None` when neither exists.
pub fn fixtures_dir() -> Option<std::path::PathBuf> {
    if let Some(d) = std::env::var_os("DEFGRASP_FIXTURES") {
        return Some(d.into());
    }
    // cargo's run-time CARGO_MANIFEST_DIR first: a test binary reused from a checkout at
    // another path keeps that path in the compile-time value
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .into_iter()
        .chain([std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))])
        .map(|m| m.join("../../datasets/fixtures"))
        .find(|d| d.is_dir())
}
