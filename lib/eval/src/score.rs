//! Per-sample scores: one predicted sample joined to its ground truth and reduced to scalars.
//!
//! A sample is one (object, grasp, Young's modulus, substep). For each the scorer keeps
//! - Q_stress = mean over the object's vertices of the von Mises stress (Pa), predicted and true;
//! - Q_def = mean over the vertices of the displacement norm ‖u‖ (m), predicted and true;
//! - the same stress mean over only the vertices whose *true* stress exceeds the mask threshold
//!   (500 Pa by default; the authors' pooled τ), `None` where no vertex does;
//! - the per-vertex errors' means: mean ‖u_pred − u_true‖ (m) and mean |σ_pred − σ_true| (Pa).
//!
//! [`Scorer`] does the join: it holds the predictions keyed by [`SampleKey`] (their fields left in
//! the Arrow buffers they were read into) and consumes the truth table batch by batch, so the
//! (usually larger) truth table is never held in memory and no field value is copied.
//! Every failure names the object, grasp, modulus and substep of the offending sample.

use std::collections::{BTreeMap, BTreeSet};

use arrow_array::RecordBatch;
use defgrasp_core::schema::access::{self, AccessError};
pub use defgrasp_core::schema::keys::SampleKey;
use defgrasp_core::schema::keys::sample_keys;
use defgrasp_core::schema::preds::PredRow;
use defgrasp_core::schema::sims::SimRow;
use rayon::prelude::*;

use crate::EvalError;
use crate::fields::{FieldColumns, FieldsRef};
use crate::rigid;
use nalgebra::Point3;

/// The authors' "under stress" threshold for the pooled stress τ, Pa.
pub const STRESS_MASK_PA: f64 = 500.0;

/// One sample reduced to what the metrics need. Stress in Pa, displacement in m.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleScore {
    pub key: SampleKey,
    /// The preds row's `split` value (`train` / `test`).
    pub split: String,
    pub n_vertices: usize,
    pub pred_stress_mean: f64,
    pub true_stress_mean: f64,
    pub pred_def_mean: f64,
    pub true_def_mean: f64,
    /// Q_res: mean over the vertices of the residual ‖x + u − (R x + t)‖ after the best rigid
    /// fit ([`crate::rigid`]), m, predicted and true; NaN when the scorer has no rest positions.
    pub pred_res_mean: f64,
    pub true_res_mean: f64,
    /// Means over the vertices whose true stress exceeds the mask; `None` where none does.
    pub pred_stress_masked: Option<f64>,
    pub true_stress_masked: Option<f64>,
    /// Mean over vertices of ‖u_pred − u_true‖, m.
    pub mae_def: f64,
    /// Mean over vertices of |σ_pred − σ_true|, Pa.
    pub mae_stress: f64,
}

fn first_non_finite(values: impl Iterator<Item = f32>) -> Option<(usize, f32)> {
    values.enumerate().find(|(_, v)| !v.is_finite())
}

/// Every value finite; in preds, a field may instead be NaN at every vertex: a field the model
/// does not predict (a stress-only or deformation-only network), whose metrics are then NaN.
fn check_finite(
    key: &SampleKey,
    table: &'static str,
    stress: &[f32],
    disp: &[f32],
) -> Result<(), EvalError> {
    let absent = |v: &[f32]| table == "preds" && !v.is_empty() && v.iter().all(|x| x.is_nan());
    let (stress, disp) = (
        if absent(stress) { &[][..] } else { stress },
        if absent(disp) { &[][..] } else { disp },
    );
    if let Some((vertex, value)) = first_non_finite(stress.iter().copied()) {
        return Err(EvalError::NotFinite {
            key: key.clone(),
            table,
            column: "stress",
            vertex,
            value,
        });
    }
    if let Some((i, value)) = first_non_finite(disp.iter().copied()) {
        return Err(EvalError::NotFinite {
            key: key.clone(),
            table,
            column: "displacement",
            vertex: i / 3,
            value,
        });
    }
    Ok(())
}

/// Scores one prediction against its ground truth (same key assumed).
pub fn score_sample(
    pred: &PredRow,
    truth: &SimRow,
    stress_mask_pa: f64,
) -> Result<SampleScore, EvalError> {
    score_fields(
        SampleKey::of_pred(pred),
        &pred.split,
        FieldsRef::of_pred(pred),
        FieldsRef::of_sim(truth),
        stress_mask_pa,
        None,
    )
}

/// Scores one sample's predicted fields against the true ones; with the object's rest positions
/// `rest` (one per vertex) also the residual deformation Q_res.
pub fn score_fields(
    key: SampleKey,
    split: &str,
    pred: FieldsRef<'_>,
    truth: FieldsRef<'_>,
    stress_mask_pa: f64,
    rest: Option<&[Point3<f64>]>,
) -> Result<SampleScore, EvalError> {
    let n = truth.stress.len();
    // displacement slices hold whole vectors (3 floats each) by construction
    let counts = [
        ("preds", "stress", pred.stress.len()),
        ("preds", "displacement", pred.n_displacements()),
        ("truth", "displacement", truth.n_displacements()),
    ];
    if let Some((table, column, m)) = counts.into_iter().find(|c| c.2 != n) {
        return Err(EvalError::VertexCount {
            key,
            detail: format!("{table} '{column}' has {m} vertices, the truth's 'stress' has {n}"),
        });
    }
    if n == 0 {
        return Err(EvalError::VertexCount {
            key,
            detail: "no vertices".into(),
        });
    }
    check_finite(&key, "preds", pred.stress, pred.displacement)?;
    check_finite(&key, "truth", truth.stress, truth.displacement)?;
    if let Some(rest) = rest
        && rest.len() != n
    {
        return Err(EvalError::VertexCount {
            key,
            detail: format!(
                "the object has {} vertices, the truth's 'stress' has {n}",
                rest.len()
            ),
        });
    }
    let residual = |u: &[f32]| match rest {
        // a field the model does not predict is NaN everywhere: its Q_res is NaN too
        Some(rest) if u.iter().all(|v| v.is_finite()) => rigid::residual_mean(rest, u),
        _ => f64::NAN,
    };

    // f32 inputs squared in f64 cannot overflow: a plain sqrt is exact enough and 10× cheaper than hypot
    let norm = |u: &[f32]| {
        let (x, y, z) = (u[0] as f64, u[1] as f64, u[2] as f64);
        (x * x + y * y + z * z).sqrt()
    };
    let (mut ps, mut ts, mut pd, mut td, mut ed, mut es) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut pm, mut tm, mut nm) = (0.0, 0.0, 0usize);
    let pu = pred.displacement.chunks_exact(3);
    let tu = truth.displacement.chunks_exact(3);
    for (((&sp, &st), up), ut) in pred.stress.iter().zip(truth.stress).zip(pu).zip(tu) {
        let (sp, st) = (sp as f64, st as f64);
        ps += sp;
        ts += st;
        pd += norm(up);
        td += norm(ut);
        es += (sp - st).abs();
        let (dx, dy, dz) = (
            up[0] as f64 - ut[0] as f64,
            up[1] as f64 - ut[1] as f64,
            up[2] as f64 - ut[2] as f64,
        );
        ed += (dx * dx + dy * dy + dz * dz).sqrt();
        if st > stress_mask_pa {
            pm += sp;
            tm += st;
            nm += 1;
        }
    }
    let nf = n as f64;
    let masked = |s: f64| (nm > 0).then(|| s / nm as f64);
    Ok(SampleScore {
        key,
        split: split.to_string(),
        n_vertices: n,
        pred_stress_mean: ps / nf,
        true_stress_mean: ts / nf,
        pred_def_mean: pd / nf,
        true_def_mean: td / nf,
        pred_res_mean: residual(pred.displacement),
        true_res_mean: residual(truth.displacement),
        pred_stress_masked: masked(pm),
        true_stress_masked: masked(tm),
        mae_def: ed / nf,
        mae_stress: es / nf,
    })
}

/// A batch of predictions as the scorer stores them: keys, `split` values and fields in place.
pub struct PredBatch {
    pub keys: Vec<SampleKey>,
    pub splits: Vec<String>,
    pub fields: FieldColumns,
}

impl PredBatch {
    /// Reads a `preds` record batch without copying its fields.
    pub fn from_batch(batch: &RecordBatch) -> Result<Self, AccessError> {
        Ok(PredBatch {
            keys: sample_keys(batch)?,
            splits: access::strings(batch, "split")?,
            fields: FieldColumns::from_batch(batch)?,
        })
    }

    pub fn from_rows(rows: &[PredRow]) -> Self {
        PredBatch {
            keys: rows.iter().map(SampleKey::of_pred).collect(),
            splits: rows.iter().map(|r| r.split.clone()).collect(),
            fields: FieldColumns::from_fields(rows.iter().map(FieldsRef::of_pred)),
        }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
}

/// The join of one predictions table with the truth, fed the truth in pieces.
pub struct Scorer {
    /// Stored predictions: per batch its `split` values and fields (keys moved into `pending`).
    preds: Vec<(Vec<String>, FieldColumns)>,
    pending: BTreeMap<SampleKey, (u32, u32)>,
    done: BTreeSet<SampleKey>,
    scores: Vec<SampleScore>,
    stress_mask_pa: f64,
    /// Rest positions per object id, for Q_res.
    rest: BTreeMap<String, Vec<Point3<f64>>>,
}

impl Scorer {
    /// A scorer without predictions yet ([`Scorer::add_preds`]).
    pub fn empty(stress_mask_pa: f64) -> Self {
        Scorer {
            preds: Vec::new(),
            pending: BTreeMap::new(),
            done: BTreeSet::new(),
            scores: Vec::new(),
            stress_mask_pa,
            rest: BTreeMap::new(),
        }
    }

    /// Gives the rest positions of an object's vertices, so its samples get Q_res.
    pub fn add_rest_positions(&mut self, object_id: &str, vertices: &[[f64; 3]]) {
        self.rest.insert(
            object_id.to_string(),
            vertices.iter().map(|&v| Point3::from(v)).collect(),
        );
    }

    /// Indexes the predictions; a key given twice is an error.
    pub fn new(
        preds: impl IntoIterator<Item = PredRow>,
        stress_mask_pa: f64,
    ) -> Result<Self, EvalError> {
        let rows: Vec<PredRow> = preds.into_iter().collect();
        let mut s = Self::empty(stress_mask_pa);
        s.add_preds(PredBatch::from_rows(&rows), |_| true)?;
        Ok(s)
    }

    /// Adds the rows `keep` selects (by row index) of a batch of predictions; a batch with none
    /// selected is not kept.
    pub fn add_preds(
        &mut self,
        batch: PredBatch,
        keep: impl Fn(usize) -> bool,
    ) -> Result<(), EvalError> {
        let b = self.preds.len() as u32;
        let mut any = false;
        for (i, key) in batch.keys.into_iter().enumerate() {
            if !keep(i) {
                continue;
            }
            if self.pending.contains_key(&key) || self.done.contains(&key) {
                return Err(EvalError::Duplicate {
                    table: "preds",
                    key,
                });
            }
            self.pending.insert(key, (b, i as u32));
            any = true;
        }
        if any {
            self.preds.push((batch.splits, batch.fields));
        }
        Ok(())
    }

    /// Predictions not matched by any truth row yet.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Scores the predictions these truth rows match (in parallel); other truth rows are ignored.
    pub fn add_truth(&mut self, truth: &[SimRow]) -> Result<(), EvalError> {
        let keys: Vec<SampleKey> = truth.iter().map(SampleKey::of_sim).collect();
        self.add_truth_fields(
            &keys,
            &FieldColumns::from_fields(truth.iter().map(FieldsRef::of_sim)),
        )
    }

    /// [`Scorer::add_truth`] for a `sims` record batch, read in place.
    pub fn add_truth_batch(&mut self, batch: &RecordBatch) -> Result<(), EvalError> {
        let keys = sample_keys(batch)?;
        self.add_truth_fields(&keys, &FieldColumns::from_batch(batch)?)
    }

    /// Truth rows given as keys and fields (row i of `fields` is `keys[i]`).
    pub fn add_truth_fields(
        &mut self,
        keys: &[SampleKey],
        fields: &FieldColumns,
    ) -> Result<(), EvalError> {
        let mut matched = Vec::new();
        for (row, key) in keys.iter().enumerate() {
            match self.pending.remove(key) {
                Some(at) => {
                    self.done.insert(key.clone());
                    matched.push((key, at, row));
                }
                None if self.done.contains(key) => {
                    return Err(EvalError::Duplicate {
                        table: "truth",
                        key: key.clone(),
                    });
                }
                None => {}
            }
        }
        let (mask, preds, rest) = (self.stress_mask_pa, &self.preds, &self.rest);
        let scored: Vec<SampleScore> = matched
            .par_iter()
            .map(|&(key, (b, i), row)| {
                let (splits, cols) = &preds[b as usize];
                score_fields(
                    key.clone(),
                    &splits[i as usize],
                    cols.get(i as usize),
                    fields.get(row),
                    mask,
                    rest.get(&key.object_id).map(Vec::as_slice),
                )
            })
            .collect::<Result<_, _>>()?;
        self.scores.extend(scored);
        Ok(())
    }

    /// All scores, sorted by key; an error names the first prediction the truth never matched.
    pub fn finish(self) -> Result<Vec<SampleScore>, EvalError> {
        if let Some((key, _)) = self.pending.into_iter().next() {
            return Err(EvalError::MissingTruth { key });
        }
        let mut scores = self.scores;
        scores.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(scores)
    }
}

/// Joins and scores in one call (both tables in memory).
pub fn score_all(
    preds: Vec<PredRow>,
    truth: &[SimRow],
    stress_mask_pa: f64,
) -> Result<Vec<SampleScore>, EvalError> {
    let mut s = Scorer::new(preds, stress_mask_pa)?;
    s.add_truth(truth)?;
    s.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sim(
        obj: &str,
        g: u32,
        e: f64,
        s: u16,
        stress: Vec<f32>,
        disp: Vec<[f32; 3]>,
    ) -> SimRow {
        SimRow {
            object_id: obj.into(),
            grasp_id: g,
            youngs_modulus: e,
            poisson_ratio: 0.3,
            substep: s,
            force: 0.3 * s as f64,
            stress,
            displacement: disp,
            finger_disp: [0.0; 2],
            finger_force: [0.0; 2],
            strain_energy: 0.0,
            newton_iters: 1,
            status: defgrasp_core::schema::sims::SimStatus::Ok,
        }
    }

    pub(crate) fn pred(
        obj: &str,
        g: u32,
        e: f64,
        s: u16,
        stress: Vec<f32>,
        disp: Vec<[f32; 3]>,
    ) -> PredRow {
        PredRow {
            object_id: obj.into(),
            grasp_id: g,
            youngs_modulus: e,
            substep: s,
            split: "test".into(),
            stress,
            displacement: disp,
        }
    }

    #[test]
    fn reduces_fields_by_hand() {
        let t = sim(
            "a",
            1,
            1e5,
            2,
            vec![100.0, 1000.0, 2000.0],
            vec![[0.001, 0.0, 0.0], [0.0, 0.002, 0.0], [0.0, 0.0, 0.0]],
        );
        let p = pred(
            "a",
            1,
            1e5,
            2,
            vec![200.0, 900.0, 2600.0],
            vec![[0.001, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.003, 0.004]],
        );
        let s = score_sample(&p, &t, STRESS_MASK_PA).unwrap();
        // inputs are f32: compare at f32 precision
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * b.abs().max(1e-9);
        assert!(close(s.true_stress_mean, 3100.0 / 3.0) && close(s.pred_stress_mean, 3700.0 / 3.0));
        assert!(close(s.true_def_mean, 0.001) && close(s.pred_def_mean, 0.006 / 3.0));
        assert!(close(s.mae_stress, (100.0 + 100.0 + 600.0) / 3.0));
        assert!(close(s.mae_def, (0.0 + 0.002 + 0.005) / 3.0));
        // vertices 1 and 2 exceed 500 Pa in the truth
        assert!(
            close(s.true_stress_masked.unwrap(), 1500.0)
                && close(s.pred_stress_masked.unwrap(), 1750.0)
        );
        let quiet = sim("a", 1, 1e5, 2, vec![1.0; 3], vec![[0.0; 3]; 3]);
        assert_eq!(
            score_sample(&p, &quiet, STRESS_MASK_PA)
                .unwrap()
                .pred_stress_masked,
            None
        );
    }

    #[test]
    fn a_field_nan_at_every_vertex_is_not_predicted() {
        let t = sim("a", 1, 1e5, 1, vec![1.0; 2], vec![[0.001, 0.0, 0.0]; 2]);
        // a deformation-only network: stress NaN everywhere, displacement scored
        let p = pred(
            "a",
            1,
            1e5,
            1,
            vec![f32::NAN; 2],
            vec![[0.002, 0.0, 0.0]; 2],
        );
        let s = score_sample(&p, &t, STRESS_MASK_PA).unwrap();
        assert!(s.pred_stress_mean.is_nan() && s.mae_stress.is_nan());
        assert!((s.mae_def - 0.001).abs() < 1e-9);
        // a stress-only one
        let p = pred("a", 1, 1e5, 1, vec![2.0; 2], vec![[f32::NAN; 3]; 2]);
        let s = score_sample(&p, &t, STRESS_MASK_PA).unwrap();
        assert!(s.pred_def_mean.is_nan() && (s.mae_stress - 1.0).abs() < 1e-9);
        // in the truth, NaN is always an error
        let bad_truth = sim("a", 1, 1e5, 1, vec![f32::NAN; 2], vec![[0.0; 3]; 2]);
        let p = pred("a", 1, 1e5, 1, vec![1.0; 2], vec![[0.0; 3]; 2]);
        assert!(score_sample(&p, &bad_truth, STRESS_MASK_PA).is_err());
    }

    #[test]
    fn join_errors_name_the_sample() {
        let t = vec![sim("a", 1, 1e5, 1, vec![1.0; 2], vec![[0.0; 3]; 2])];
        let missing = score_all(
            vec![pred("a", 2, 1e5, 1, vec![1.0; 2], vec![[0.0; 3]; 2])],
            &t,
            500.0,
        )
        .unwrap_err();
        assert!(
            missing.to_string().contains("object 'a' grasp 2"),
            "{missing}"
        );
        let count = score_all(
            vec![pred("a", 1, 1e5, 1, vec![1.0; 3], vec![[0.0; 3]; 3])],
            &t,
            500.0,
        )
        .unwrap_err();
        assert!(
            matches!(count, EvalError::VertexCount { .. }) && count.to_string().contains("grasp 1"),
            "{count}"
        );
        let nan = score_all(
            vec![pred("a", 1, 1e5, 1, vec![1.0, f32::NAN], vec![[0.0; 3]; 2])],
            &t,
            500.0,
        )
        .unwrap_err();
        assert!(
            nan.to_string().contains("object 'a' grasp 1") && nan.to_string().contains("NaN"),
            "{nan}"
        );
        let inf = score_all(
            vec![pred(
                "a",
                1,
                1e5,
                1,
                vec![1.0; 2],
                vec![[0.0, f32::INFINITY, 0.0]; 2],
            )],
            &t,
            500.0,
        )
        .unwrap_err();
        assert!(
            inf.to_string().contains("displacement at vertex 0"),
            "{inf}"
        );
        let p = pred("a", 1, 1e5, 1, vec![1.0; 2], vec![[0.0; 3]; 2]);
        let dup = Scorer::new(vec![p.clone(), p.clone()], 500.0)
            .err()
            .unwrap();
        assert!(dup.to_string().contains("twice"), "{dup}");
        let mut s = Scorer::new(vec![p], 500.0).unwrap();
        s.add_truth(&t).unwrap();
        assert!(
            s.add_truth(&t).is_err(),
            "a truth row given twice is an error"
        );
        // truth rows without a prediction are fine
        let extra = [t[0].clone(), sim("b", 9, 1e5, 1, vec![1.0], vec![[0.0; 3]])];
        assert_eq!(
            score_all(
                vec![pred("a", 1, 1e5, 1, vec![1.0; 2], vec![[0.0; 3]; 2])],
                &extra,
                500.0
            )
            .unwrap()
            .len(),
            1
        );
    }
}
