//! Per-vertex fields of a batch of samples, read in place from the Arrow buffers.
//!
//! Scoring touches every stress and displacement value once, so copying them into per-row
//! vectors first would double the work; [`FieldColumns`] keeps the batch's value buffers
//! (reference-counted, no copy) and each row's range in them.
//! Accepts `List` and `LargeList` (files written by other tools) and rejects nulls, naming the column.

use std::ops::Range;

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use arrow_array::{Array, RecordBatch};
use arrow_buffer::ScalarBuffer;
use defgrasp_core::schema::access::{self, AccessError, list_parts, no_nulls};
use defgrasp_core::schema::preds::PredRow;
use defgrasp_core::schema::sims::SimRow;

/// One sample's fields, borrowed: stress (n_vertices), Pa; displacement flattened (n_vertices × 3), m.
#[derive(Debug, Clone, Copy)]
pub struct FieldsRef<'a> {
    pub stress: &'a [f32],
    pub displacement: &'a [f32],
}

impl<'a> FieldsRef<'a> {
    pub fn of_pred(r: &'a PredRow) -> Self {
        FieldsRef {
            stress: &r.stress,
            displacement: r.displacement.as_flattened(),
        }
    }
    pub fn of_sim(r: &'a SimRow) -> Self {
        FieldsRef {
            stress: &r.stress,
            displacement: r.displacement.as_flattened(),
        }
    }
    /// Displacement vectors (n_vertices, possibly ≠ stress.len() in bad input).
    pub fn n_displacements(&self) -> usize {
        self.displacement.len() / 3
    }
}

/// The `stress` and `displacement` columns of a batch, shared with the batch's buffers.
#[derive(Debug, Clone)]
pub struct FieldColumns {
    stress: ScalarBuffer<f32>,
    stress_rows: Vec<Range<usize>>,
    displacement: ScalarBuffer<f32>,
    /// Ranges in floats (3 per vertex).
    displacement_rows: Vec<Range<usize>>,
}

fn err(column: &str, what: String) -> AccessError {
    AccessError {
        column: column.into(),
        row: None,
        what,
    }
}

fn f32_values(column: &str, a: &dyn Array) -> Result<ScalarBuffer<f32>, AccessError> {
    no_nulls(column, a)?;
    a.as_primitive_opt::<Float32Type>()
        .map(|p| p.values().clone())
        .ok_or_else(|| {
            err(
                column,
                format!("holds {:?}, expected Float32", a.data_type()),
            )
        })
}

impl FieldColumns {
    /// Reads the `stress` (List<Float32>) and `displacement` (List<FixedSizeList<Float32, 3>>) columns.
    pub fn from_batch(batch: &RecordBatch) -> Result<Self, AccessError> {
        let (stress_rows, child) = list_parts("stress", access::column(batch, "stress")?.as_ref())?;
        let stress = f32_values("stress", child.as_ref())?;
        let (vec_rows, child) = list_parts(
            "displacement",
            access::column(batch, "displacement")?.as_ref(),
        )?;
        no_nulls("displacement", child.as_ref())?;
        let fsl = child
            .as_fixed_size_list_opt()
            .filter(|f| f.value_length() == 3)
            .ok_or_else(|| {
                err(
                    "displacement",
                    format!(
                        "holds {:?}, expected FixedSizeList<Float32, 3>",
                        child.data_type()
                    ),
                )
            })?;
        // a FixedSizeList's values are already sliced to it: vector j is floats 3j..3j+3
        let displacement = f32_values("displacement", fsl.values().as_ref())?;
        let displacement_rows = vec_rows
            .into_iter()
            .map(|r| 3 * r.start..3 * r.end)
            .collect();
        Ok(FieldColumns {
            stress,
            stress_rows,
            displacement,
            displacement_rows,
        })
    }

    /// Copies rows' fields into one pair of buffers.
    pub fn from_fields<'a>(rows: impl IntoIterator<Item = FieldsRef<'a>>) -> Self {
        let (mut s, mut d) = (Vec::new(), Vec::new());
        let (mut sr, mut dr) = (Vec::new(), Vec::new());
        for f in rows {
            sr.push(s.len()..s.len() + f.stress.len());
            s.extend_from_slice(f.stress);
            dr.push(d.len()..d.len() + f.displacement.len());
            d.extend_from_slice(f.displacement);
        }
        FieldColumns {
            stress: s.into(),
            stress_rows: sr,
            displacement: d.into(),
            displacement_rows: dr,
        }
    }

    pub fn len(&self) -> usize {
        self.stress_rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stress_rows.is_empty()
    }

    pub fn get(&self, row: usize) -> FieldsRef<'_> {
        FieldsRef {
            stress: &self.stress[self.stress_rows[row].clone()],
            displacement: &self.displacement[self.displacement_rows[row].clone()],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::schema::preds;

    #[test]
    fn reads_the_same_values_as_the_row_conversion_also_when_sliced() {
        let rows: Vec<PredRow> = (0..5u32)
            .map(|g| PredRow {
                object_id: "a".into(),
                grasp_id: g,
                youngs_modulus: 1e5,
                substep: 1,
                split: "test".into(),
                stress: (0..g + 1).map(|v| (g * 10 + v) as f32).collect(),
                displacement: (0..g + 1).map(|v| [g as f32, v as f32, -1.0]).collect(),
            })
            .collect();
        let batch = preds::to_batch(&rows);
        for (offset, len) in [(0, 5), (2, 3), (4, 1)] {
            let part = batch.slice(offset, len);
            let cols = FieldColumns::from_batch(&part).unwrap();
            assert_eq!(cols.len(), len);
            for i in 0..len {
                let r = &rows[offset + i];
                assert_eq!(cols.get(i).stress, &r.stress[..]);
                assert_eq!(cols.get(i).displacement, r.displacement.as_flattened());
            }
        }
        let copied = FieldColumns::from_fields(rows.iter().map(FieldsRef::of_pred));
        assert_eq!(copied.get(3).stress, &rows[3].stress[..]);
    }
}
