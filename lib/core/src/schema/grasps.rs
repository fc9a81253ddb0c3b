//! `grasps`: one row per candidate grasp (written by `antipodal`, rewritten by `refine`).

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Float64, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col, fixed_of};

pub fn spec() -> TableSpec {
    TableSpec {
        name: "grasps",
        doc: "One row per candidate grasp: the Franka hand frame in the object frame (closing axis +y, approach +z). Written by `antipodal`; `refine` writes the same columns plus its own.",
        columns: vec![
            col("object_id", Utf8, "-", "key into `objects`"),
            col("grasp_id", UInt32, "-", "grasp number within the object"),
            col(
                "pose",
                fixed_of(Float64, 16),
                "m",
                "hand frame in the object frame, row-major 4×4 (rotation orthonormal, translation in m)",
            ),
            col(
                "width",
                Float64,
                "m",
                "finger separation at initial contact",
            ),
            col(
                "finger_q",
                fixed_of(Float64, 2),
                "m",
                "how far each finger closes from fully open to touch the object, plus 0.5 mm squeeze (the paper's p_g)",
            ),
            col(
                "contacts",
                fixed_of(Float64, 6),
                "m",
                "the two antipodal surface points (x1, y1, z1, x2, y2, z2) in the object frame",
            ),
            col("status", Utf8, "-", "`ok`, or why the grasp is unusable"),
        ],
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct GraspRow {
    pub object_id: String,
    pub grasp_id: u32,
    pub pose: [f64; 16],
    pub width: f64,
    pub finger_q: [f64; 2],
    pub contacts: [f64; 6],
    pub status: String,
}

impl GraspRow {
    /// A grasp the sampler found (status [`super::STATUS_OK`]).
    pub fn is_ok(&self) -> bool {
        self.status == super::STATUS_OK
    }
}

pub fn to_batch(rows: &[GraspRow]) -> RecordBatch {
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
            build::fixed_f64(&rows.iter().map(|r| r.pose).collect::<Vec<_>>()),
            build::f64s(&rows.iter().map(|r| r.width).collect::<Vec<_>>()),
            build::fixed_f64(&rows.iter().map(|r| r.finger_q).collect::<Vec<_>>()),
            build::fixed_f64(&rows.iter().map(|r| r.contacts).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.status.as_str()).collect::<Vec<_>>()),
        ],
    )
    .expect("grasps columns match the grasps schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<GraspRow>, AccessError> {
    let ids = access::strings(b, "object_id")?;
    let gid = access::u32s(b, "grasp_id")?;
    let pose = access::fixed_f64::<16>(b, "pose")?;
    let width = access::f64s(b, "width")?;
    let q = access::fixed_f64::<2>(b, "finger_q")?;
    let c = access::fixed_f64::<6>(b, "contacts")?;
    let st = access::strings(b, "status")?;
    Ok(ids
        .into_iter()
        .enumerate()
        .map(|(i, object_id)| GraspRow {
            object_id,
            grasp_id: gid[i],
            pose: pose[i],
            width: width[i],
            finger_q: q[i],
            contacts: c[i],
            status: st[i].clone(),
        })
        .collect())
}
