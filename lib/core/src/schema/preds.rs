//! `preds`: predicted fields, keyed like `sims` (written by `predict`).

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Float32, Float64, UInt16, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col, fixed_of, list_of};

/// The metadata key naming the split column (generalisation level) the predictions were made
/// for, as `predict --split-column` chose it.
pub const META_SPLIT_COLUMN: &str = "defgrasp.split_column";

pub fn spec() -> TableSpec {
    TableSpec {
        name: "preds",
        doc: "Predicted fields for one (grasp, Young's modulus, substep), keyed like `sims` so `evaluate` can join them. Written by `predict`.",
        columns: vec![
            col("object_id", Utf8, "-", "key into `sims`"),
            col("grasp_id", UInt32, "-", "key into `sims`"),
            col("youngs_modulus", Float64, "Pa", "key into `sims`"),
            col("substep", UInt16, "-", "key into `sims`"),
            col(
                "split",
                Utf8,
                "-",
                "`train` or `test` under the split column the predictions were made for",
            ),
            col(
                "stress",
                list_of(Float32),
                "Pa",
                "predicted von Mises stress per object vertex (≥ 0; NaN at every vertex from a displacement-only network)",
            ),
            col(
                "displacement",
                list_of(fixed_of(Float32, 3)),
                "m",
                "predicted displacement per object vertex (n_vertices, 3; NaN at every vertex from a stress-only network)",
            ),
        ],
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PredRow {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub substep: u16,
    pub split: String,
    pub stress: Vec<f32>,
    pub displacement: Vec<[f32; 3]>,
}

pub fn to_batch(rows: &[PredRow]) -> RecordBatch {
    RecordBatch::try_new(
        spec().schema(),
        vec![
            build::strings(
                &rows
                    .iter()
                    .map(|r| r.object_id.as_str())
                    .collect::<Vec<_>>(),
            ),
            build::u32s(&rows.iter().map(|r| r.grasp_id).collect::<Vec<_>>()),
            build::f64s(&rows.iter().map(|r| r.youngs_modulus).collect::<Vec<_>>()),
            build::u16s(&rows.iter().map(|r| r.substep).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.split.as_str()).collect::<Vec<_>>()),
            build::list_f32(&rows.iter().map(|r| r.stress.clone()).collect::<Vec<_>>()),
            build::list_fixed_f32(
                &rows
                    .iter()
                    .map(|r| r.displacement.clone())
                    .collect::<Vec<_>>(),
            ),
        ],
    )
    .expect("preds columns match the preds schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<PredRow>, AccessError> {
    let ids = access::strings(b, "object_id")?;
    let gid = access::u32s(b, "grasp_id")?;
    let e = access::f64s(b, "youngs_modulus")?;
    let sub = access::u16s(b, "substep")?;
    let split = access::strings(b, "split")?;
    let stress = access::list_f32(b, "stress")?;
    let disp = access::list_fixed_f32::<3>(b, "displacement")?;
    Ok(ids
        .into_iter()
        .zip(stress.into_iter().zip(disp))
        .enumerate()
        .map(|(i, (object_id, (stress, displacement)))| PredRow {
            object_id,
            grasp_id: gid[i],
            youngs_modulus: e[i],
            substep: sub[i],
            split: split[i].clone(),
            stress,
            displacement,
        })
        .collect())
}
