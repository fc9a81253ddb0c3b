//! # defgrasp-graph
//!
//! The DefGraspNets multigraph (Huang et al., ICRA 2023, §III-B) as plain Rust, and the
//! `graphs` table built from simulations:
//!
//! - [`ObjectGraph`]: the object half of every graph of one object — node types (surface /
//!   interior), the unique tet edges and a grid over the surface nodes for contact queries;
//!   built once per object;
//! - [`PlacedPad`], [`place_pads`]: the Franka pad surface meshes
//!   ([`defgrasp_grasp::gripper::pad_surface_mesh`]) placed at a grasp pose with the
//!   first-contact finger closures `finger_q`, each with its closing direction;
//! - [`GraspGraph`] = [`ObjectGraph::with_pads`] (or [`build_graph`] from an `objects` row):
//!   positions, node types, closing directions, mesh edges, contact edges;
//! - [`contact_edges`] / [`PointGrid`]: pairs closer than ε by a uniform grid, not all pairs;
//! - [`tet_edges`], [`triangle_edges`]: unique undirected edges;
//! - [`group_sims`] / [`summarize`] + [`Assembler`], [`Graphify`], [`graph_row`]: `sims` rows
//!   grouped per (grasp, material) — in memory, or planned from the key columns and then
//!   streamed — unstable grasps excluded, targets copied in substep order, split columns from
//!   [`Splits`].
//!
//! `refine` reuses [`ObjectGraph`] and [`place_pads`] to rebuild the graph of a moved grasp;
//! the edge and node *features* (edge vectors, lengths, E, F_g/|E^C|) are computed from these
//! structures by the network crate, in one place shared by training, prediction and refinement.
//!
//! ```
//! use defgrasp_graph::{ObjectGraph, PlacedPad};
//! use nalgebra::{Point3, Vector3};
//! let cube = defgrasp_testkit::lattice::cube_object("cube", 3, 0.01); // 27 vertices, 2 cm cube
//! let og = ObjectGraph::new(&cube, 0.005).unwrap();
//! // one triangle 2 mm beside the cube's +x face (x = 0.01), closing along −x
//! let pad = PlacedPad {
//!     vertices: vec![Point3::new(0.012, 0.0, 0.0), Point3::new(0.012, 0.01, 0.0), Point3::new(0.012, 0.0, 0.01)],
//!     triangles: vec![[0, 1, 2]],
//!     direction: -Vector3::x(),
//! };
//! let g = og.with_pads(&[pad], 0.005);
//! assert_eq!(g.n_nodes(), 30);
//! assert_eq!(g.contact_edges.len(), 3); // each pad vertex is 2 mm from one face vertex
//! assert!(g.contact_edges.iter().all(|e| (e[0] as usize) < 27 && (e[1] as usize) >= 27));
//! ```
//!
//! It does not compute features, normalise, batch or touch tensors (no torch here), and it
//! does not decide where fingers touch (`finger_q` comes from the grasp sampler).
//!
//! ## The `graphs` table
//!
//! One row per (object, grasp, Young's modulus E, Poisson ratio ν) whose simulations are all
//! `ok`; the substeps of the force ramp are nested, so the first-contact geometry is stored once
//! and a training sample is one (row, substep). The exact Arrow schema is
//! `defgrasp_core::schema::graphs::spec()` (`schemas/graphs.md`). Shapes use n = n_nodes,
//! n_o = `n_object`, m = number of substeps present.
//!
//! | column | type | shape, unit | meaning |
//! |---|---|---|---|
//! | `object_id`, `category` | utf8 | – | the object and its category |
//! | `grasp_id` | uint32 | – | key into `grasps` |
//! | `youngs_modulus`, `poisson_ratio` | float64 | Pa, – | the material of this row's simulations |
//! | `pose` | fixed_size_list<float64,16> | m | hand frame in object frame, row-major 4×4 |
//! | `finger_q` | fixed_size_list<float64,2> | m | closure of finger 0 (+y) and 1 (−y) from fully open at first contact |
//! | `n_object` | uint32 | – | object nodes come first: node i < n_o is object vertex i |
//! | `node_type` | list<uint8> | (n) | 0 gripper, 1 object surface, 2 object interior |
//! | `position` | list<fixed_size_list<float64,3>> | (n, 3) m | first-contact positions in the object frame: object rest positions, then finger 0's pad vertices, then finger 1's |
//! | `direction` | list<fixed_size_list<float32,3>> | (n, 3) | unit closing direction of the node's finger (towards the object) on gripper nodes, 0 on object nodes |
//! | `mesh_edges` | list<fixed_size_list<uint32,2>> | (n_mesh, 2) | unique undirected edges `i < j`, sorted: the object's tet edges, then each pad's triangle edges; never between object and gripper |
//! | `contact_edges` | list<fixed_size_list<uint32,2>> | (n_contact, 2) | `[object surface node, gripper node]` with distance < ε (`--contact-radius`, default 5 mm), sorted; may be empty |
//! | `substep` | list<uint16> | (m) | substeps present, ascending |
//! | `force` | list<float64> | (m) N | commanded total grasp force F_g per substep |
//! | `stress` | list<list<float32>> | (m, n_o) Pa | von Mises stress per object vertex per substep |
//! | `displacement` | list<list<fixed_size_list<float32,3>>> | (m, n_o, 3) m | displacement of each object vertex from its pre-contact position |
//! | `split_grasp`, `split_modulus`, `split_object` | utf8 | – | `train` / `test` (see [`splits`]) |
//!
//! Rules: a (grasp, material) with any substep status other than `ok`, or whose grasp's status
//! is not `ok`, has no row (counted by `graphify`). Mesh edges of the object include edges
//! between its surface and interior vertices (the paper's "same type" distinguishes object from
//! gripper). Only object *surface* nodes get contact edges (as in the authors' code). The file
//! metadata holds `defgrasp.graphify.contact_radius` and `defgrasp.graphify.pad_spacing` (m),
//! so that a consumer rebuilding graphs (refinement) can use the same ε and pad mesh.

pub mod contact;
pub mod dataset;
pub mod edges;
pub mod multigraph;
pub mod splits;

#[cfg(test)]
mod two_tet_tests;

pub use contact::{PointGrid, contact_edges};
pub use dataset::{
    Assembler, Config, Graphify, GroupInfo, SIM_KEY_COLUMNS, STATUS_OK, SimGroup, SimKey,
    check_targets, graph_row, group_sims, summarize,
};
pub use edges::{tet_edges, triangle_edges};
pub use multigraph::{
    DEFAULT_CONTACT_RADIUS, GraspGraph, GraspState, Material, ObjectGraph, PlacedPad, build_graph,
    place_pads,
};
pub use splits::{RowSplits, Split, SplitCounts, Splits};

/// Metadata keys `graphify` writes beside the provenance.
pub const META_CONTACT_RADIUS: &str = "defgrasp.graphify.contact_radius";
pub const META_PAD_SPACING: &str = "defgrasp.graphify.pad_spacing";

/// Why a graph or a row cannot be built (bad input: each names the table and row).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("objects: object '{object_id}': {what}")]
    Mesh { object_id: String, what: String },
    #[error("{table}: duplicate {key}")]
    Duplicate { table: &'static str, key: String },
    #[error("sims: object '{object_id}' (grasp {grasp_id}) has no row in objects")]
    UnknownObject { object_id: String, grasp_id: u32 },
    #[error("sims: object '{object_id}' grasp {grasp_id} has no row in grasps")]
    UnknownGrasp { object_id: String, grasp_id: u32 },
    #[error(
        "sims: object '{object_id}' grasp {grasp_id} E {youngs_modulus} Pa: substep {substep} appears twice"
    )]
    DuplicateSubstep {
        object_id: String,
        grasp_id: u32,
        youngs_modulus: f64,
        substep: u16,
    },
    #[error(
        "sims: object '{object_id}' grasp {grasp_id} substep {substep}: column '{column}' has {found} values, the object has {expected} vertices"
    )]
    Targets {
        object_id: String,
        grasp_id: u32,
        substep: u16,
        column: &'static str,
        found: usize,
        expected: usize,
    },
    #[error("test object '{object_id}' is not in objects")]
    UnknownTestObject { object_id: String },
    #[error("{0}")]
    Config(String),
}
