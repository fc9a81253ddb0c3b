//! `graphs`: the DefGraspNets multigraph per (object, grasp, modulus), substeps nested
//! (written by `graphify`, read by `train` and `predict`).
//!
//! Node order: the object's tet-mesh vertices first (node i = object vertex i, so targets index
//! like `sims`), then the gripper pads' surface-mesh vertices. The geometry is the first-contact
//! state, shared by every substep; only `force` and the targets vary per substep.

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Float32, Float64, UInt8, UInt16, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col, fixed_of, list_of};

/// Node types stored in `node_type`.
pub const NODE_GRIPPER: u8 = 0;
pub const NODE_SURFACE: u8 = 1;
pub const NODE_INTERIOR: u8 = 2;

pub fn spec() -> TableSpec {
    TableSpec {
        name: "graphs",
        doc: "One row per (object, grasp, Young's modulus): the first-contact multigraph (object tet-mesh vertices first, then gripper pad vertices), the commanded force per substep and the simulated targets (substep × object vertex), with the generalisation split columns. Written by `graphify`.",
        columns: vec![
            col("object_id", Utf8, "-", "key into `objects`"),
            col(
                "category",
                Utf8,
                "-",
                "the object's category (used by the object split)",
            ),
            col("grasp_id", UInt32, "-", "key into `grasps`"),
            col(
                "youngs_modulus",
                Float64,
                "Pa",
                "Young's modulus E of this row's simulations",
            ),
            col("poisson_ratio", Float64, "-", "Poisson ratio ν"),
            col(
                "pose",
                fixed_of(Float64, 16),
                "m",
                "the grasp pose (hand frame in object frame, row-major 4×4)",
            ),
            col(
                "finger_q",
                fixed_of(Float64, 2),
                "m",
                "first-contact finger closures used to place the pads",
            ),
            col(
                "n_object",
                UInt32,
                "-",
                "number of object nodes (they come first)",
            ),
            col(
                "node_type",
                list_of(UInt8),
                "-",
                "per node: 0 gripper, 1 object surface, 2 object interior",
            ),
            col(
                "position",
                list_of(fixed_of(Float64, 3)),
                "m",
                "per node: first-contact position in the object frame (n_nodes, 3)",
            ),
            col(
                "direction",
                list_of(fixed_of(Float32, 3)),
                "-",
                "per node: unit closing direction towards the object on gripper nodes, 0 on object nodes",
            ),
            col(
                "mesh_edges",
                list_of(fixed_of(UInt32, 2)),
                "-",
                "unique undirected mesh edges (i < j) of the object tets and the pad triangles",
            ),
            col(
                "contact_edges",
                list_of(fixed_of(UInt32, 2)),
                "-",
                "undirected contact edges (object surface node, gripper node) closer than the contact radius",
            ),
            col(
                "substep",
                list_of(UInt16),
                "-",
                "substep numbers present (n_substeps)",
            ),
            col(
                "force",
                list_of(Float64),
                "N",
                "commanded total grasp force F_g per substep (n_substeps)",
            ),
            col(
                "stress",
                list_of(list_of(Float32)),
                "Pa",
                "target von Mises stress, (n_substeps, n_object)",
            ),
            col(
                "displacement",
                list_of(list_of(fixed_of(Float32, 3))),
                "m",
                "target displacement, (n_substeps, n_object, 3)",
            ),
            col(
                "split_grasp",
                Utf8,
                "-",
                "`train`/`test`: 80/20 over the grasps of each object",
            ),
            col(
                "split_modulus",
                Utf8,
                "-",
                "`train`/`test`: 7/3 over the unique Young's moduli",
            ),
            col(
                "split_object",
                Utf8,
                "-",
                "`train`/`test`: one object in six held out within each category",
            ),
        ],
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct GraphRow {
    pub object_id: String,
    pub category: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
    pub pose: [f64; 16],
    pub finger_q: [f64; 2],
    pub n_object: u32,
    pub node_type: Vec<u8>,
    pub position: Vec<[f64; 3]>,
    pub direction: Vec<[f32; 3]>,
    pub mesh_edges: Vec<[u32; 2]>,
    pub contact_edges: Vec<[u32; 2]>,
    pub substep: Vec<u16>,
    pub force: Vec<f64>,
    pub stress: Vec<Vec<f32>>,
    pub displacement: Vec<Vec<[f32; 3]>>,
    pub split_grasp: String,
    pub split_modulus: String,
    pub split_object: String,
}

impl GraphRow {
    /// The value of a split column by name (`split_grasp`, `split_modulus`, `split_object`).
    pub fn split(&self, column: &str) -> Option<&str> {
        match column {
            "split_grasp" => Some(&self.split_grasp),
            "split_modulus" => Some(&self.split_modulus),
            "split_object" => Some(&self.split_object),
            _ => None,
        }
    }
}

/// The new numbering of a graph's nodes when only some are kept (in the order listed), for
/// renumbering its edges.
pub struct KeptNodes {
    /// New index of each old node, `u32::MAX` for a dropped one.
    index: Vec<u32>,
}

impl KeptNodes {
    /// `keep`: the kept nodes of `n_nodes`, in their new order.
    pub fn new(n_nodes: usize, keep: &[usize]) -> Self {
        let mut index = vec![u32::MAX; n_nodes];
        for (k, &i) in keep.iter().enumerate() {
            index[i] = k as u32;
        }
        KeptNodes { index }
    }

    /// The edges between kept nodes, renumbered, in their order.
    pub fn edges(&self, edges: &[[u32; 2]]) -> Vec<[u32; 2]> {
        edges
            .iter()
            .filter_map(|e| {
                let (a, b) = (self.index[e[0] as usize], self.index[e[1] as usize]);
                (a != u32::MAX && b != u32::MAX).then_some([a, b])
            })
            .collect()
    }
}

pub fn to_batch(rows: &[GraphRow]) -> RecordBatch {
    macro_rules! c {
        ($f:ident, $b:path) => {
            $b(&rows.iter().map(|r| r.$f.clone()).collect::<Vec<_>>())
        };
    }
    RecordBatch::try_new(
        spec().schema(),
        vec![
            c!(object_id, build::strings),
            c!(category, build::strings),
            c!(grasp_id, build::u32s),
            c!(youngs_modulus, build::f64s),
            c!(poisson_ratio, build::f64s),
            c!(pose, build::fixed_f64),
            c!(finger_q, build::fixed_f64),
            c!(n_object, build::u32s),
            c!(node_type, build::list_u8),
            c!(position, build::list_fixed_f64),
            c!(direction, build::list_fixed_f32),
            c!(mesh_edges, build::list_fixed_u32),
            c!(contact_edges, build::list_fixed_u32),
            c!(substep, build::list_u16),
            c!(force, build::list_f64),
            c!(stress, build::list_list_f32),
            c!(displacement, build::list_list_fixed_f32),
            c!(split_grasp, build::strings),
            c!(split_modulus, build::strings),
            c!(split_object, build::strings),
        ],
    )
    .expect("graphs columns match the graphs schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<GraphRow>, AccessError> {
    let object_id = access::strings(b, "object_id")?;
    let category = access::strings(b, "category")?;
    let grasp_id = access::u32s(b, "grasp_id")?;
    let youngs_modulus = access::f64s(b, "youngs_modulus")?;
    let poisson_ratio = access::f64s(b, "poisson_ratio")?;
    let pose = access::fixed_f64::<16>(b, "pose")?;
    let finger_q = access::fixed_f64::<2>(b, "finger_q")?;
    let n_object = access::u32s(b, "n_object")?;
    let node_type = access::list_u8(b, "node_type")?;
    let position = access::list_fixed_f64::<3>(b, "position")?;
    let direction = access::list_fixed_f32::<3>(b, "direction")?;
    let mesh_edges = access::list_fixed_u32::<2>(b, "mesh_edges")?;
    let contact_edges = access::list_fixed_u32::<2>(b, "contact_edges")?;
    let substep = access::list_u16(b, "substep")?;
    let force = access::list_f64(b, "force")?;
    let stress = access::list_list_f32(b, "stress")?;
    let displacement = access::list_list_fixed_f32::<3>(b, "displacement")?;
    let split_grasp = access::strings(b, "split_grasp")?;
    let split_modulus = access::strings(b, "split_modulus")?;
    let split_object = access::strings(b, "split_object")?;
    let mut rows = Vec::with_capacity(object_id.len());
    for i in 0..object_id.len() {
        let n = node_type[i].len();
        let bad = |column: &str, what: String| AccessError {
            column: column.into(),
            row: Some(i),
            what: format!("object '{}' grasp {}: {what}", object_id[i], grasp_id[i]),
        };
        if position[i].len() != n || direction[i].len() != n {
            return Err(bad(
                "position",
                format!(
                    "{} positions / {} directions for {n} nodes",
                    position[i].len(),
                    direction[i].len()
                ),
            ));
        }
        if let Some(e) = mesh_edges[i]
            .iter()
            .chain(&contact_edges[i])
            .find(|e| e[0] as usize >= n || e[1] as usize >= n)
        {
            return Err(bad(
                "mesh_edges",
                format!("edge {e:?} indexes past the {n} nodes"),
            ));
        }
        let m = force[i].len();
        if substep[i].len() != m || stress[i].len() != m || displacement[i].len() != m {
            return Err(bad(
                "stress",
                format!(
                    "{m} forces but {} substeps, {} stress and {} displacement frames",
                    substep[i].len(),
                    stress[i].len(),
                    displacement[i].len()
                ),
            ));
        }
        let no = n_object[i] as usize;
        if stress[i].iter().any(|s| s.len() != no) || displacement[i].iter().any(|d| d.len() != no)
        {
            return Err(bad(
                "stress",
                format!("a target frame does not have {no} object vertices"),
            ));
        }
        rows.push(GraphRow {
            object_id: object_id[i].clone(),
            category: category[i].clone(),
            grasp_id: grasp_id[i],
            youngs_modulus: youngs_modulus[i],
            poisson_ratio: poisson_ratio[i],
            pose: pose[i],
            finger_q: finger_q[i],
            n_object: n_object[i],
            node_type: node_type[i].clone(),
            position: position[i].clone(),
            direction: direction[i].clone(),
            mesh_edges: mesh_edges[i].clone(),
            contact_edges: contact_edges[i].clone(),
            substep: substep[i].clone(),
            force: force[i].clone(),
            stress: stress[i].clone(),
            displacement: displacement[i].clone(),
            split_grasp: split_grasp[i].clone(),
            split_modulus: split_modulus[i].clone(),
            split_object: split_object[i].clone(),
        });
    }
    Ok(rows)
}
