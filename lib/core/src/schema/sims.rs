//! `sims`: one row per (grasp, material, substep) (written by `femsim`).

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Float32, Float64, UInt16, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col, fixed_of, list_of};

pub fn spec() -> TableSpec {
    TableSpec {
        name: "sims",
        doc: "One row per (grasp, Young's modulus, substep) of a force-controlled squeeze: fields at the static equilibrium of each load step. Written by `femsim`.",
        columns: vec![
            col("object_id", Utf8, "-", "key into `grasps`"),
            col("grasp_id", UInt32, "-", "key into `grasps`"),
            col("youngs_modulus", Float64, "Pa", "Young's modulus E"),
            col("poisson_ratio", Float64, "-", "Poisson ratio ν"),
            col("substep", UInt16, "-", "load step, 1..=substeps"),
            col(
                "force",
                Float64,
                "N",
                "commanded total grasp force F_g = F_left + F_right at this substep",
            ),
            col(
                "stress",
                list_of(Float32),
                "Pa",
                "von Mises stress per object vertex (n_vertices)",
            ),
            col(
                "displacement",
                list_of(fixed_of(Float32, 3)),
                "m",
                "displacement of each object vertex from its pre-contact position (n_vertices, 3)",
            ),
            col(
                "finger_disp",
                fixed_of(Float64, 2),
                "m",
                "each finger's travel since initial contact",
            ),
            col(
                "finger_force",
                fixed_of(Float64, 2),
                "N",
                "each pad's normal contact force at equilibrium",
            ),
            col("strain_energy", Float64, "J", "elastic strain energy"),
            col(
                "newton_iters",
                UInt32,
                "-",
                "Newton iterations spent on this substep",
            ),
            col(
                "status",
                Utf8,
                "-",
                "`ok`, or why the grasp is unstable (`lost_contact`, `force_not_reached`, `slip`, `inverted`, `solver_failure`, …)",
            ),
        ],
    }
}

/// The `status` of a `sims` row: whether the substep converged, and if not, why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SimStatus {
    Ok,
    /// Stress unreliable: some J ≤ 0.
    Inverted,
    /// J < 0.2 or J > 5 somewhere.
    ExtremeCompression,
    /// A pad has no vertex within d̂, or carries < half its share of the force.
    LostContact,
    /// The closure limit (finger stroke) is active.
    ForceNotReached,
    /// The object slides out between the pads.
    Slip,
    /// Load-step bisection exhausted.
    SolverFailure,
    /// A pad misses the object over its whole stroke.
    NoContact,
    /// The object overlaps a fully-open pad.
    InitialPenetration,
    /// The mesh cannot be simulated (inverted, disconnected, …).
    BadMesh,
}

impl SimStatus {
    /// Every status, in the order of the enum.
    pub const ALL: [SimStatus; 10] = [
        SimStatus::Ok,
        SimStatus::Inverted,
        SimStatus::ExtremeCompression,
        SimStatus::LostContact,
        SimStatus::ForceNotReached,
        SimStatus::Slip,
        SimStatus::SolverFailure,
        SimStatus::NoContact,
        SimStatus::InitialPenetration,
        SimStatus::BadMesh,
    ];

    /// The value in the `status` column.
    pub fn as_str(&self) -> &'static str {
        match self {
            SimStatus::Ok => super::STATUS_OK,
            SimStatus::Inverted => "inverted",
            SimStatus::ExtremeCompression => "extreme_compression",
            SimStatus::LostContact => "lost_contact",
            SimStatus::ForceNotReached => "force_not_reached",
            SimStatus::Slip => "slip",
            SimStatus::SolverFailure => "solver_failure",
            SimStatus::NoContact => "no_contact",
            SimStatus::InitialPenetration => "initial_penetration",
            SimStatus::BadMesh => "bad_mesh",
        }
    }

    /// Whether a ramp stops at this flag (all but `ok`, `inverted`, `extreme_compression`).
    pub fn is_terminal(&self) -> bool {
        !matches!(
            self,
            SimStatus::Ok | SimStatus::Inverted | SimStatus::ExtremeCompression
        )
    }
}

impl std::fmt::Display for SimStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for SimStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        SimStatus::ALL
            .into_iter()
            .find(|st| st.as_str() == s)
            .ok_or_else(|| {
                format!(
                    "'{s}' is not a status (one of {})",
                    SimStatus::ALL.map(|st| st.as_str()).join(", ")
                )
            })
    }
}

/// The `status` column of a `sims` batch, parsed; an unknown value names its row.
pub fn statuses(b: &RecordBatch) -> Result<Vec<SimStatus>, AccessError> {
    access::strings(b, "status")?
        .iter()
        .enumerate()
        .map(|(i, s)| {
            s.parse().map_err(|what| AccessError {
                column: "status".into(),
                row: Some(i),
                what,
            })
        })
        .collect()
}

#[derive(Debug, Clone, PartialEq)]
pub struct SimRow {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
    pub substep: u16,
    pub force: f64,
    pub stress: Vec<f32>,
    pub displacement: Vec<[f32; 3]>,
    pub finger_disp: [f64; 2],
    pub finger_force: [f64; 2],
    pub strain_energy: f64,
    pub newton_iters: u32,
    pub status: SimStatus,
}

impl SimRow {
    /// A substep that converged (status `ok`).
    pub fn is_ok(&self) -> bool {
        self.status == SimStatus::Ok
    }
}

pub fn to_batch(rows: &[SimRow]) -> RecordBatch {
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
            build::f64s(&rows.iter().map(|r| r.poisson_ratio).collect::<Vec<_>>()),
            build::u16s(&rows.iter().map(|r| r.substep).collect::<Vec<_>>()),
            build::f64s(&rows.iter().map(|r| r.force).collect::<Vec<_>>()),
            build::list_f32(&rows.iter().map(|r| r.stress.clone()).collect::<Vec<_>>()),
            build::list_fixed_f32(
                &rows
                    .iter()
                    .map(|r| r.displacement.clone())
                    .collect::<Vec<_>>(),
            ),
            build::fixed_f64(&rows.iter().map(|r| r.finger_disp).collect::<Vec<_>>()),
            build::fixed_f64(&rows.iter().map(|r| r.finger_force).collect::<Vec<_>>()),
            build::f64s(&rows.iter().map(|r| r.strain_energy).collect::<Vec<_>>()),
            build::u32s(&rows.iter().map(|r| r.newton_iters).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.status.as_str()).collect::<Vec<_>>()),
        ],
    )
    .expect("sims columns match the sims schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<SimRow>, AccessError> {
    let ids = access::strings(b, "object_id")?;
    let gid = access::u32s(b, "grasp_id")?;
    let e = access::f64s(b, "youngs_modulus")?;
    let nu = access::f64s(b, "poisson_ratio")?;
    let sub = access::u16s(b, "substep")?;
    let force = access::f64s(b, "force")?;
    let stress = access::list_f32(b, "stress")?;
    let disp = access::list_fixed_f32::<3>(b, "displacement")?;
    let fd = access::fixed_f64::<2>(b, "finger_disp")?;
    let ff = access::fixed_f64::<2>(b, "finger_force")?;
    let se = access::f64s(b, "strain_energy")?;
    let it = access::u32s(b, "newton_iters")?;
    let st = statuses(b)?;
    let mut rows = Vec::with_capacity(ids.len());
    for (i, (object_id, (stress, displacement))) in ids
        .into_iter()
        .zip(stress.into_iter().zip(disp))
        .enumerate()
    {
        if stress.len() != displacement.len() {
            return Err(AccessError {
                column: "displacement".into(),
                row: Some(i),
                what: format!(
                    "object '{object_id}' grasp {}: {} displacements for {} stresses",
                    gid[i],
                    displacement.len(),
                    stress.len()
                ),
            });
        }
        rows.push(SimRow {
            object_id,
            grasp_id: gid[i],
            youngs_modulus: e[i],
            poisson_ratio: nu[i],
            substep: sub[i],
            force: force[i],
            stress,
            displacement,
            finger_disp: fd[i],
            finger_force: ff[i],
            strain_energy: se[i],
            newton_iters: it[i],
            status: st[i],
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statuses_round_trip_and_an_unknown_one_names_its_row() {
        for st in SimStatus::ALL {
            assert_eq!(st.as_str().parse::<SimStatus>(), Ok(st));
        }
        let row = |status| SimRow {
            object_id: "a".into(),
            grasp_id: 0,
            youngs_modulus: 5e5,
            poisson_ratio: 0.3,
            substep: 1,
            force: 1.0,
            stress: vec![1.0],
            displacement: vec![[0.0; 3]],
            finger_disp: [0.0; 2],
            finger_force: [0.5; 2],
            strain_energy: 0.0,
            newton_iters: 1,
            status,
        };
        let rows = vec![row(SimStatus::Ok), row(SimStatus::Slip)];
        let b = to_batch(&rows);
        assert_eq!(from_batch(&b).unwrap(), rows);
        // the same table with a status no stage writes
        let mut cols = b.columns().to_vec();
        let at = b.schema().index_of("status").unwrap();
        cols[at] = build::strings(&["ok", "melted"]);
        let bad = RecordBatch::try_new(b.schema(), cols).unwrap();
        let e = from_batch(&bad).unwrap_err().to_string();
        assert!(
            e.starts_with("column 'status' row 1: 'melted' is not a status (one of ok, inverted"),
            "{e}"
        );
    }
}
