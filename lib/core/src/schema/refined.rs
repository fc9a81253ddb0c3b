//! `refined`: grasps chosen by sample-and-rank, before and after refinement (written by `refine`).
//!
//! Every `grasps` column comes first with its meaning unchanged, so `femsim` (and any reader of
//! `grasps`) takes the file as it is; the planner's columns follow.

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Boolean, Float64, UInt32, Utf8};

use super::access::{self, AccessError};
use super::grasps::{self, GraspRow};
use super::{TableSpec, build, col, list_of};

/// `grasp_id` of a refined grasp = [`REFINED_ID_OFFSET`] + its source grasp's id, so before and
/// after rows keep distinct keys in `sims`.
pub const REFINED_ID_OFFSET: u32 = 1_000_000;

pub fn spec() -> TableSpec {
    let mut columns = grasps::spec().columns;
    columns.extend([
        col("source_grasp_id", UInt32, "-", "the candidate's `grasp_id` in the input `grasps` (equal to `grasp_id` on `before` rows; `after` rows have `grasp_id` = 1000000 + source)"),
        col("group", Utf8, "-", "selection group: `low` (lowest predicted Q), `high` (highest), `random` (drawn from the rest)"),
        col("stage", Utf8, "-", "`before` (the candidate as sampled) or `after` (its refined pose)"),
        col("direction", Utf8, "-", "refinement direction: `min` or `max` (low → min, high → max, random → `--maximize`)"),
        col("objective", Utf8, "-", "Q: `mean-deformation` (m), `mean-stress` (Pa) or `max-stress` (smooth maximum, Pa)"),
        col("force", Float64, "N", "total grasp force F_g at which Q is predicted"),
        col("youngs_modulus", Float64, "Pa", "Young's modulus the predictions assume"),
        col("q_pred_before", Float64, "objective's", "predicted Q of the candidate (the ranking value)"),
        col("q_pred_after", Float64, "objective's", "predicted Q at the refined pose (= q_pred_before when nothing better was found)"),
        col("q_history", list_of(Float64), "objective's", "predicted Q of the current pose at the start and after each refinement step (steps + 1 values)"),
        col("accepted", list_of(Boolean), "-", "per refinement step: whether its move was accepted"),
        col("refine_status", Utf8, "-", "`refined`, `unchanged` (no better valid pose found), `refused: <why>` (a predicted gain within the model's resolution: the start is kept), or `invalid_start: <reason>`"),
        col("method", Utf8, "-", "`descend` (each grasp on its own: line search, annealing) `svgd` (the group's grasps moved jointly by Stein variational gradient descent) or `langevin` (the group's grasps moved each on its own by Langevin dynamics with seeded noise)"),
        col("mode", UInt32, "-", "mode of the `after` pose among its (object, group): single-linkage clusters of the group's refined poses at `refine --mode-radius`, numbered from 0 by first appearance (the same on both rows)"),
    ]);
    TableSpec {
        name: "refined",
        doc: "Sample-and-rank selections and their gradient refinement: two rows per selected grasp (`stage` = `before`, `after`) with every `grasps` column, so `femsim` checks them directly. Written by `refine`.",
        columns,
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct RefinedRow {
    /// The `grasps` columns.
    pub grasp: GraspRow,
    pub source_grasp_id: u32,
    pub group: String,
    pub stage: String,
    pub direction: String,
    pub objective: String,
    pub force: f64,
    pub youngs_modulus: f64,
    pub q_pred_before: f64,
    pub q_pred_after: f64,
    pub q_history: Vec<f64>,
    pub accepted: Vec<bool>,
    pub refine_status: String,
    pub method: String,
    pub mode: u32,
}

pub fn to_batch(rows: &[RefinedRow]) -> RecordBatch {
    let g: Vec<GraspRow> = rows.iter().map(|r| r.grasp.clone()).collect();
    let mut cols = grasps::to_batch(&g).columns().to_vec();
    let s =
        |f: &dyn Fn(&RefinedRow) -> &str| build::strings(&rows.iter().map(f).collect::<Vec<_>>());
    let f = |f: &dyn Fn(&RefinedRow) -> f64| build::f64s(&rows.iter().map(f).collect::<Vec<_>>());
    cols.extend([
        build::u32s(&rows.iter().map(|r| r.source_grasp_id).collect::<Vec<_>>()),
        s(&|r| &r.group),
        s(&|r| &r.stage),
        s(&|r| &r.direction),
        s(&|r| &r.objective),
        f(&|r| r.force),
        f(&|r| r.youngs_modulus),
        f(&|r| r.q_pred_before),
        f(&|r| r.q_pred_after),
        build::list_f64(&rows.iter().map(|r| r.q_history.clone()).collect::<Vec<_>>()),
        build::list_bool(&rows.iter().map(|r| r.accepted.clone()).collect::<Vec<_>>()),
        s(&|r| &r.refine_status),
        s(&|r| &r.method),
        build::u32s(&rows.iter().map(|r| r.mode).collect::<Vec<_>>()),
    ]);
    RecordBatch::try_new(spec().schema(), cols).expect("refined columns match the refined schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<RefinedRow>, AccessError> {
    let g = grasps::from_batch(b)?;
    let src = access::u32s(b, "source_grasp_id")?;
    let group = access::strings(b, "group")?;
    let stage = access::strings(b, "stage")?;
    let direction = access::strings(b, "direction")?;
    let objective = access::strings(b, "objective")?;
    let force = access::f64s(b, "force")?;
    let e = access::f64s(b, "youngs_modulus")?;
    let before = access::f64s(b, "q_pred_before")?;
    let after = access::f64s(b, "q_pred_after")?;
    let hist = access::list_f64(b, "q_history")?;
    let acc = access::list_bool(b, "accepted")?;
    let status = access::strings(b, "refine_status")?;
    let method = access::strings(b, "method")?;
    let mode = access::u32s(b, "mode")?;
    Ok(g.into_iter()
        .enumerate()
        .map(|(i, grasp)| RefinedRow {
            grasp,
            source_grasp_id: src[i],
            group: group[i].clone(),
            stage: stage[i].clone(),
            direction: direction[i].clone(),
            objective: objective[i].clone(),
            force: force[i],
            youngs_modulus: e[i],
            q_pred_before: before[i],
            q_pred_after: after[i],
            q_history: hist[i].clone(),
            accepted: acc[i].clone(),
            refine_status: status[i].clone(),
            method: method[i].clone(),
            mode: mode[i],
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_read_as_grasps() {
        let grasp = GraspRow {
            object_id: "cube".into(),
            grasp_id: REFINED_ID_OFFSET + 3,
            pose: std::array::from_fn(|i| i as f64),
            width: 0.03,
            finger_q: [0.01, 0.012],
            contacts: [0.0; 6],
            status: "ok".into(),
        };
        let row = RefinedRow {
            grasp,
            source_grasp_id: 3,
            group: "low".into(),
            stage: "after".into(),
            direction: "min".into(),
            objective: "max-stress".into(),
            force: 15.0,
            youngs_modulus: 5e5,
            q_pred_before: 2.0,
            q_pred_after: 1.5,
            q_history: vec![2.0, 1.8, 1.5],
            accepted: vec![true, true],
            refine_status: "refined".into(),
            method: "svgd".into(),
            mode: 2,
        };
        let b = to_batch(std::slice::from_ref(&row));
        assert_eq!(from_batch(&b).unwrap(), vec![row.clone()]);
        grasps::spec().check(&b.schema()).unwrap();
        assert_eq!(grasps::from_batch(&b).unwrap()[0], row.grasp);
    }
}
