//! Typed keys of `sims` and `preds` rows, decoded from a record batch's key columns only (the
//! targets stay undecoded): [`SampleKey`] joins predictions with the truth, [`SimKey`] plans the
//! grouping of a `sims` table into ramps.

use std::fmt;

use arrow_array::RecordBatch;

use super::access::{self, AccessError};
use super::preds::PredRow;
use super::sims::{SimRow, SimStatus, statuses};

/// Join key of `preds` and `sims`. The modulus is kept as its IEEE-754 bits: moduli are positive,
/// so the bits order like the values, and keys written by one stage and read by another match
/// exactly or not at all (no tolerance is applied).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SampleKey {
    pub object_id: String,
    pub grasp_id: u32,
    pub modulus_bits: u64,
    pub substep: u16,
}

impl SampleKey {
    pub fn new(object_id: &str, grasp_id: u32, youngs_modulus: f64, substep: u16) -> Self {
        SampleKey {
            object_id: object_id.to_string(),
            grasp_id,
            modulus_bits: youngs_modulus.to_bits(),
            substep,
        }
    }
    pub fn of_pred(r: &PredRow) -> Self {
        Self::new(&r.object_id, r.grasp_id, r.youngs_modulus, r.substep)
    }
    pub fn of_sim(r: &SimRow) -> Self {
        Self::new(&r.object_id, r.grasp_id, r.youngs_modulus, r.substep)
    }
    /// Young's modulus, Pa.
    pub fn youngs_modulus(&self) -> f64 {
        f64::from_bits(self.modulus_bits)
    }
}

impl fmt::Display for SampleKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "object '{}' grasp {} (E = {:e} Pa, substep {})",
            self.object_id,
            self.grasp_id,
            self.youngs_modulus(),
            self.substep
        )
    }
}

/// The [`SampleKey`]s of a `sims` or `preds` batch, in row order.
pub fn sample_keys(batch: &RecordBatch) -> Result<Vec<SampleKey>, AccessError> {
    let ids = access::strings(batch, "object_id")?;
    let g = access::u32s(batch, "grasp_id")?;
    let e = access::f64s(batch, "youngs_modulus")?;
    let s = access::u16s(batch, "substep")?;
    Ok(ids
        .into_iter()
        .enumerate()
        .map(|(i, object_id)| SampleKey {
            object_id,
            grasp_id: g[i],
            modulus_bits: e[i].to_bits(),
            substep: s[i],
        })
        .collect())
}

/// The key columns of one `sims` row (no targets): enough to plan the whole table in a first
/// pass that decodes only these columns.
#[derive(Debug, Clone, PartialEq)]
pub struct SimKey {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
    pub substep: u16,
    pub status: SimStatus,
}

/// The `sims` columns a [`SimKey`] is read from.
pub const SIM_KEY_COLUMNS: [&str; 6] = [
    "object_id",
    "grasp_id",
    "youngs_modulus",
    "poisson_ratio",
    "substep",
    "status",
];

/// The [`SimKey`]s of a `sims` batch (which may hold only [`SIM_KEY_COLUMNS`]), in row order.
pub fn sim_keys(batch: &RecordBatch) -> Result<Vec<SimKey>, AccessError> {
    let ids = access::strings(batch, "object_id")?;
    let gid = access::u32s(batch, "grasp_id")?;
    let e = access::f64s(batch, "youngs_modulus")?;
    let nu = access::f64s(batch, "poisson_ratio")?;
    let sub = access::u16s(batch, "substep")?;
    let st = statuses(batch)?;
    Ok(ids
        .into_iter()
        .zip(st)
        .enumerate()
        .map(|(i, (object_id, status))| SimKey {
            object_id,
            grasp_id: gid[i],
            youngs_modulus: e[i],
            poisson_ratio: nu[i],
            substep: sub[i],
            status,
        })
        .collect())
}
