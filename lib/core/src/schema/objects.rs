//! `objects`: one row per tetrahedral mesh (written by `meshgen`).

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Boolean, Float64, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col, fixed_of, list_of};

pub fn spec() -> TableSpec {
    TableSpec {
        name: "objects",
        doc: "One row per tetrahedral mesh, in the object's own frame (origin at the centroid). Written by `meshgen`.",
        columns: vec![
            col(
                "object_id",
                Utf8,
                "-",
                "unique, stable id that says what the object is, e.g. `cylinder-r0.020-h0.080`",
            ),
            col(
                "category",
                Utf8,
                "-",
                "family (`cuboid`, `cylinder`, `ellipsoid`, `annulus`, `prism`, `cup`) or `scan` for imported meshes",
            ),
            col(
                "params",
                Utf8,
                "-",
                "JSON: family parameters in metres, or the source file and scale",
            ),
            col(
                "vertices",
                list_of(fixed_of(Float64, 3)),
                "m",
                "rest positions (n_vertices, 3)",
            ),
            col(
                "tets",
                list_of(fixed_of(UInt32, 4)),
                "-",
                "vertex indices (n_tets, 4), positively oriented (signed volume > 0)",
            ),
            col(
                "surface_faces",
                list_of(fixed_of(UInt32, 3)),
                "-",
                "boundary triangles (n_faces, 3), counter-clockwise seen from outside (outward normals)",
            ),
            col(
                "is_surface",
                list_of(Boolean),
                "-",
                "per vertex: lies on the boundary",
            ),
            col("volume", Float64, "m³", "mesh volume (sum of tet volumes)"),
            col(
                "min_dihedral_deg",
                Float64,
                "deg",
                "smallest dihedral angle of any tet",
            ),
            col(
                "max_dihedral_deg",
                Float64,
                "deg",
                "largest dihedral angle of any tet",
            ),
            col(
                "volume_error",
                Float64,
                "-",
                "relative volume error against the analytic volume (primitives) or the input's enclosed volume (scans)",
            ),
            col(
                "hausdorff",
                Float64,
                "m",
                "two-sided Hausdorff distance between the mesh boundary and the true surface (sampled)",
            ),
            col(
                "edge_length",
                Float64,
                "m",
                "lattice edge length h used to mesh the object",
            ),
        ],
    }
}

/// One object mesh with its quality report.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectRow {
    pub object_id: String,
    pub category: String,
    pub params: String,
    pub vertices: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub surface_faces: Vec<[u32; 3]>,
    pub is_surface: Vec<bool>,
    pub volume: f64,
    pub min_dihedral_deg: f64,
    pub max_dihedral_deg: f64,
    pub volume_error: f64,
    pub hausdorff: f64,
    pub edge_length: f64,
}

pub fn to_batch(rows: &[ObjectRow]) -> RecordBatch {
    let f = |g: fn(&ObjectRow) -> f64| build::f64s(&rows.iter().map(g).collect::<Vec<_>>());
    RecordBatch::try_new(
        spec().schema(),
        vec![
            build::strings(
                &rows
                    .iter()
                    .map(|r| r.object_id.as_str())
                    .collect::<Vec<_>>(),
            ),
            build::strings(&rows.iter().map(|r| r.category.as_str()).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.params.as_str()).collect::<Vec<_>>()),
            build::list_fixed_f64(&rows.iter().map(|r| r.vertices.clone()).collect::<Vec<_>>()),
            build::list_fixed_u32(&rows.iter().map(|r| r.tets.clone()).collect::<Vec<_>>()),
            build::list_fixed_u32(
                &rows
                    .iter()
                    .map(|r| r.surface_faces.clone())
                    .collect::<Vec<_>>(),
            ),
            build::list_bool(
                &rows
                    .iter()
                    .map(|r| r.is_surface.clone())
                    .collect::<Vec<_>>(),
            ),
            f(|r| r.volume),
            f(|r| r.min_dihedral_deg),
            f(|r| r.max_dihedral_deg),
            f(|r| r.volume_error),
            f(|r| r.hausdorff),
            f(|r| r.edge_length),
        ],
    )
    .expect("objects columns match the objects schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<ObjectRow>, AccessError> {
    let ids = access::strings(b, "object_id")?;
    let cats = access::strings(b, "category")?;
    let params = access::strings(b, "params")?;
    let verts = access::list_fixed_f64::<3>(b, "vertices")?;
    let tets = access::list_fixed_u32::<4>(b, "tets")?;
    let faces = access::list_fixed_u32::<3>(b, "surface_faces")?;
    let surf = access::list_bool(b, "is_surface")?;
    let vol = access::f64s(b, "volume")?;
    let mind = access::f64s(b, "min_dihedral_deg")?;
    let maxd = access::f64s(b, "max_dihedral_deg")?;
    let verr = access::f64s(b, "volume_error")?;
    let haus = access::f64s(b, "hausdorff")?;
    let h = access::f64s(b, "edge_length")?;
    let mut rows = Vec::with_capacity(ids.len());
    for (i, ((((object_id, category), params), vertices), tets)) in ids
        .into_iter()
        .zip(cats)
        .zip(params)
        .zip(verts)
        .zip(tets)
        .enumerate()
    {
        let n = vertices.len() as u32;
        let bad = |what: &str, col: &str| AccessError {
            column: col.into(),
            row: Some(i),
            what: format!("object '{object_id}': {what}"),
        };
        if let Some(t) = tets.iter().find(|t| t.iter().any(|&v| v >= n)) {
            return Err(bad(
                &format!("tet {t:?} indexes past the {n} vertices"),
                "tets",
            ));
        }
        if faces[i].iter().any(|t| t.iter().any(|&v| v >= n)) {
            return Err(bad(
                &format!("a face indexes past the {n} vertices"),
                "surface_faces",
            ));
        }
        if surf[i].len() != vertices.len() {
            return Err(bad(
                &format!("{} flags for {n} vertices", surf[i].len()),
                "is_surface",
            ));
        }
        rows.push(ObjectRow {
            object_id,
            category,
            params,
            vertices,
            tets,
            surface_faces: faces[i].clone(),
            is_surface: surf[i].clone(),
            volume: vol[i],
            min_dihedral_deg: mind[i],
            max_dihedral_deg: maxd[i],
            volume_error: verr[i],
            hausdorff: haus[i],
            edge_length: h[i],
        });
    }
    Ok(rows)
}
