//! The multigraph of one grasp: object tet-mesh nodes, gripper pad nodes, mesh edges and contact
//! edges (paper §III-B).
//!
//! [`ObjectGraph`] holds what depends on the object only (node types, tet edges, a grid over the
//! surface nodes) and is built once per object; [`ObjectGraph::with_pads`] adds the pads of one
//! grasp. [`build_graph`] does both for a Franka grasp pose and first-contact finger closures.

use defgrasp_core::schema::graphs::{
    GraphRow, KeptNodes, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE,
};
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_grasp::gripper::{PadMesh, Pose, closing_direction, pad_triangles, place_pad};
use nalgebra::{Point3, Vector3};

use crate::GraphError;
use crate::contact::{PointGrid, pairs_within};
use crate::edges::{tet_edges, triangle_edges};

/// The DefGraspNets contact radius ε (m).
pub const DEFAULT_CONTACT_RADIUS: f64 = 0.005;

/// The object half of every grasp graph of one object.
#[derive(Debug, Clone)]
pub struct ObjectGraph {
    /// Rest positions (n_object, 3), m, object frame.
    pub positions: Vec<Point3<f64>>,
    /// Per object vertex: [`NODE_SURFACE`] or [`NODE_INTERIOR`].
    pub node_type: Vec<u8>,
    /// Unique tet edges, `i < j`, sorted.
    pub mesh_edges: Vec<[u32; 2]>,
    /// Object vertex index of each point in `grid`.
    surface: Vec<u32>,
    /// The surface vertices, bucketed for contact queries.
    grid: PointGrid,
}

impl ObjectGraph {
    /// From an `objects` row. `cell` (m) is the grid cell for contact queries: use the contact
    /// radius (any radius still gives exact answers).
    pub fn new(object: &ObjectRow, cell: f64) -> Result<Self, GraphError> {
        let positions: Vec<Point3<f64>> =
            object.vertices.iter().map(|&v| Point3::from(v)).collect();
        Self::from_mesh(
            &object.object_id,
            positions,
            &object.tets,
            &object.is_surface,
            cell,
        )
    }

    /// From a tet mesh: rest positions, tets (n_tets, 4) and per-vertex surface flags.
    pub fn from_mesh(
        object_id: &str,
        positions: Vec<Point3<f64>>,
        tets: &[[u32; 4]],
        is_surface: &[bool],
        cell: f64,
    ) -> Result<Self, GraphError> {
        let n = positions.len();
        if is_surface.len() != n {
            return Err(GraphError::Mesh {
                object_id: object_id.into(),
                what: format!("{} surface flags for {n} vertices", is_surface.len()),
            });
        }
        if let Some(t) = tets.iter().find(|t| t.iter().any(|&v| v as usize >= n)) {
            return Err(GraphError::Mesh {
                object_id: object_id.into(),
                what: format!("tet {t:?} indexes past the {n} vertices"),
            });
        }
        if n >= u32::MAX as usize / 2 {
            return Err(GraphError::Mesh {
                object_id: object_id.into(),
                what: format!("{n} vertices do not fit u32 node indices"),
            });
        }
        let node_type = is_surface
            .iter()
            .map(|&s| if s { NODE_SURFACE } else { NODE_INTERIOR })
            .collect();
        let surface: Vec<u32> = (0..n as u32).filter(|&i| is_surface[i as usize]).collect();
        let surface_positions: Vec<Point3<f64>> =
            surface.iter().map(|&i| positions[i as usize]).collect();
        let grid = PointGrid::new(&surface_positions, cell);
        Ok(ObjectGraph {
            mesh_edges: tet_edges(tets),
            positions,
            node_type,
            surface,
            grid,
        })
    }

    pub fn n_object(&self) -> usize {
        self.positions.len()
    }

    /// Object vertex indices of the surface nodes, ascending.
    pub fn surface_nodes(&self) -> &[u32] {
        &self.surface
    }

    /// Contact pairs `(object vertex, index into points)` closer than `radius`, sorted.
    pub fn contacts(&self, points: &[Point3<f64>], radius: f64) -> Vec<[u32; 2]> {
        let mut pairs = pairs_within(&self.grid, points, radius);
        for p in &mut pairs {
            p[0] = self.surface[p[0] as usize];
        }
        // the surface list is ascending, so the order by (object vertex, point) is kept
        pairs
    }

    /// The full graph with `pads` appended after the object nodes (in the order given).
    pub fn with_pads(&self, pads: &[PlacedPad], radius: f64) -> GraspGraph {
        let n_object = self.n_object();
        let n_grip: usize = pads.iter().map(|p| p.vertices.len()).sum();
        let mut positions = Vec::with_capacity(n_object + n_grip);
        positions.extend_from_slice(&self.positions);
        let mut node_type = Vec::with_capacity(n_object + n_grip);
        node_type.extend_from_slice(&self.node_type);
        let mut direction = vec![Vector3::zeros(); n_object];
        direction.reserve(n_grip);
        let mut mesh_edges = self.mesh_edges.clone();
        for pad in pads {
            let offset = positions.len() as u32;
            mesh_edges.extend(triangle_edges(&pad.triangles, offset));
            positions.extend_from_slice(&pad.vertices);
            node_type.extend(std::iter::repeat_n(NODE_GRIPPER, pad.vertices.len()));
            direction.extend(std::iter::repeat_n(pad.direction, pad.vertices.len()));
        }
        let mut contact_edges = self.contacts(&positions[n_object..], radius);
        for e in &mut contact_edges {
            e[1] += n_object as u32;
        }
        GraspGraph {
            positions,
            node_type,
            direction,
            mesh_edges,
            contact_edges,
            n_object,
        }
    }
}

/// One finger pad placed in the object frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedPad {
    /// (n_pad_vertices, 3), m, object frame.
    pub vertices: Vec<Point3<f64>>,
    /// (n_triangles, 3), indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
    /// Unit closing direction of this finger (towards the object), object frame.
    pub direction: Vector3<f64>,
}

/// Both Franka pads of a grasp at `pose`, finger `f` closed by `finger_q[f]` from fully open
/// (finger 0 first).
pub fn place_pads(pad: &PadMesh, pose: &Pose, finger_q: [f64; 2]) -> [PlacedPad; 2] {
    [0, 1].map(|f| PlacedPad {
        vertices: place_pad(pad, pose, f, finger_q[f]),
        triangles: pad_triangles(pad, f),
        direction: closing_direction(pose, f),
    })
}

/// The multigraph of one grasp at first contact.
///
/// Nodes: the object's vertices `0..n_object` (node i = object vertex i), then each pad's
/// vertices. Edge lists are undirected, each edge once.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspGraph {
    /// (n_nodes, 3), m, object frame.
    pub positions: Vec<Point3<f64>>,
    /// (n_nodes): [`NODE_GRIPPER`], [`NODE_SURFACE`] or [`NODE_INTERIOR`].
    pub node_type: Vec<u8>,
    /// (n_nodes, 3): unit closing direction on gripper nodes, zero on object nodes.
    pub direction: Vec<Vector3<f64>>,
    /// (n_mesh_edges, 2): tet edges then pad triangle edges, `i < j`, sorted.
    pub mesh_edges: Vec<[u32; 2]>,
    /// (n_contact_edges, 2): `[object surface node, gripper node]`, closer than the radius,
    /// sorted.
    pub contact_edges: Vec<[u32; 2]>,
    pub n_object: usize,
}

impl GraspGraph {
    pub fn n_nodes(&self) -> usize {
        self.positions.len()
    }

    /// The `graphs` row of this graph without targets (no substeps, forces or fields, empty
    /// splits): the object's id and category, the structure, the grasp's pose and closures, the
    /// material. With `keep`, only
    /// those nodes (in that order, the object's first) and the edges between them.
    pub fn row(
        &self,
        (object_id, category): (&str, &str),
        keep: Option<&[usize]>,
        grasp: GraspState,
        material: Material,
    ) -> GraphRow {
        let all: Vec<usize>;
        let keep = match keep {
            Some(k) => k,
            None => {
                all = (0..self.n_nodes()).collect();
                &all
            }
        };
        let kept = (keep.len() != self.n_nodes()).then(|| KeptNodes::new(self.n_nodes(), keep));
        let edges = |edges: &[[u32; 2]]| match &kept {
            Some(kept) => kept.edges(edges),
            None => edges.to_vec(),
        };
        GraphRow {
            object_id: object_id.into(),
            category: category.into(),
            grasp_id: grasp.grasp_id,
            youngs_modulus: material.youngs_modulus,
            poisson_ratio: material.poisson_ratio,
            pose: grasp.pose,
            finger_q: grasp.finger_q,
            n_object: self.n_object as u32,
            node_type: keep.iter().map(|&i| self.node_type[i]).collect(),
            position: keep
                .iter()
                .map(|&i| {
                    let p = self.positions[i];
                    [p.x, p.y, p.z]
                })
                .collect(),
            direction: keep
                .iter()
                .map(|&i| {
                    let d = self.direction[i];
                    [d.x as f32, d.y as f32, d.z as f32]
                })
                .collect(),
            mesh_edges: edges(&self.mesh_edges),
            contact_edges: edges(&self.contact_edges),
            ..GraphRow::default()
        }
    }
}

/// The grasp a graph row was built for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspState {
    pub grasp_id: u32,
    /// Row-major 4×4 hand pose in the object frame.
    pub pose: [f64; 16],
    /// Finger closures at first contact (m).
    pub finger_q: [f64; 2],
}

/// The material of a graph row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
}

/// The graph of a Franka grasp: [`ObjectGraph::new`] then both pads of `pad` placed at `pose`
/// with `finger_q`, contact edges within `radius` (m).
pub fn build_graph(
    object: &ObjectRow,
    pose: &Pose,
    finger_q: [f64; 2],
    pad: &PadMesh,
    radius: f64,
) -> Result<GraspGraph, GraphError> {
    let og = ObjectGraph::new(object, radius)?;
    Ok(og.with_pads(&place_pads(pad, pose, finger_q), radius))
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_grasp::gripper::{PAD_MESH_SPACING, pad_surface_mesh};

    /// A cube lattice of `n³` vertices, spacing `h`, centred at the origin, 6 tets per cell.
    pub(crate) fn lattice(n: usize, h: f64) -> ObjectRow {
        defgrasp_testkit::lattice::cube_object("lattice", n, h)
    }

    #[test]
    fn franka_graph_on_a_lattice_cube() {
        let obj = lattice(9, 0.005); // 4 cm cube
        let pad = pad_surface_mesh(PAD_MESH_SPACING);
        // hand approaching along −z of the object with the pads' centres at the cube's centre
        let pose = Pose {
            rotation: nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
            translation: Vector3::new(0.0, 0.0, 0.0853),
        };
        let q = defgrasp_grasp::gripper::PAD_INNER_OPEN - 0.02 + 0.0005; // both inner faces 0.5 mm inside the cube faces
        let g = build_graph(&obj, &pose, [q, q], &pad, DEFAULT_CONTACT_RADIUS).unwrap();
        let n_pad = pad.vertices.len();
        assert_eq!(g.n_nodes(), 729 + 2 * n_pad);
        assert_eq!(
            g.node_type.iter().filter(|&&t| t == NODE_GRIPPER).count(),
            2 * n_pad
        );
        assert_eq!(
            g.node_type.iter().filter(|&&t| t == NODE_INTERIOR).count(),
            7 * 7 * 7
        );
        // every directed pair once, sorted, no edge between object and gripper
        assert!(
            g.mesh_edges.windows(2).all(|w| w[0] < w[1])
                && g.mesh_edges.iter().all(|e| e[0] < e[1])
        );
        assert!(
            g.mesh_edges.iter().any(|e| e[0] as usize >= 729),
            "pad triangle edges are mesh edges"
        );
        assert!(
            g.mesh_edges
                .iter()
                .all(|e| (e[0] as usize >= 729) == (e[1] as usize >= 729))
        );
        // closing directions: finger 0 (object −y side since hand y = −object y) closes towards +y
        let d0 = g.direction[729];
        let d1 = g.direction[729 + n_pad];
        assert!((d0 - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12, "{d0}");
        assert!((d1 + d0).norm() < 1e-12);
        assert!(g.direction[..729].iter().all(|d| d.norm() == 0.0));
        // both pads touch the cube's ±y faces; contacts only on surface object nodes
        assert!(!g.contact_edges.is_empty());
        for e in &g.contact_edges {
            assert_eq!(g.node_type[e[0] as usize], NODE_SURFACE);
            assert_eq!(g.node_type[e[1] as usize], NODE_GRIPPER);
            assert!(
                (g.positions[e[0] as usize] - g.positions[e[1] as usize]).norm()
                    < DEFAULT_CONTACT_RADIUS
            );
        }
        let touched: Vec<bool> = [0, 1]
            .map(|f| {
                g.contact_edges
                    .iter()
                    .any(|e| ((e[1] as usize - 729) / n_pad) == f)
            })
            .to_vec();
        assert_eq!(touched, vec![true, true]);
    }

    #[test]
    fn bad_meshes_are_errors_naming_the_object() {
        let mut obj = lattice(2, 0.01);
        obj.tets[0][3] = 99;
        let e = ObjectGraph::new(&obj, 0.005).unwrap_err().to_string();
        assert!(e.contains("lattice") && e.contains("99"), "{e}");
        let mut obj = lattice(2, 0.01);
        obj.is_surface.pop();
        assert!(ObjectGraph::new(&obj, 0.005).is_err());
    }
}
