//! A `graphs` row as tensors: the structure the features and the network run on, and disjoint
//! unions of several graphs (batches) with index offsets.
//!
//! Edges are directed here: every undirected pair (i, j) of the table becomes i → j and j → i.
//! Edge e carries a message from `senders[e]` to `receivers[e]`.

use defgrasp_core::schema::graphs::{
    GraphRow, KeptNodes, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE,
};
use defgrasp_grasp::gripper::Pose;
use nalgebra::Vector3;
use tch::{Device, Kind, Tensor};

/// A graph (or a disjoint union of graphs) on one device. Positions are kept apart (see
/// [`GraphInput::positions`]) so callers can differentiate with respect to them.
///
/// Shapes: N nodes, No object nodes, Em directed mesh edges, Ec directed contact edges,
/// G graphs.
#[derive(Debug)]
pub struct GraphInput {
    /// (N,) int64: 0 gripper, 1 object surface, 2 object interior.
    pub node_type: Tensor,
    /// (N,) int64: which graph of the union each node belongs to.
    pub node_graph: Tensor,
    /// (No,) int64: the object nodes, graph by graph, in vertex order (outputs follow this order).
    pub object_index: Tensor,
    /// (N, 3) float32, unit: closing direction on gripper nodes, 0 on object nodes.
    pub direction: Tensor,
    /// (Em,) int64.
    pub mesh_senders: Tensor,
    /// (Em,) int64.
    pub mesh_receivers: Tensor,
    /// (Em,) bool: both ends are object nodes (these edges carry the modulus).
    pub mesh_is_object: Tensor,
    /// (Ec,) int64.
    pub contact_senders: Tensor,
    /// (Ec,) int64.
    pub contact_receivers: Tensor,
    /// (G,) float32, Pa: Young's modulus of each graph.
    pub modulus: Tensor,
    /// (G,) float32: undirected contact edges per graph, |E^C| (at least 1, so F_g / |E^C| is finite).
    pub contact_count: Tensor,
    /// Object nodes of each graph (their outputs are consecutive in `object_index` order).
    pub object_counts: Vec<i64>,
    /// Nodes of each graph.
    pub node_counts: Vec<i64>,
}

/// Why a row cannot be turned into a graph.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("object '{object_id}' grasp {grasp_id}: {what}")]
    Invalid {
        object_id: String,
        grasp_id: u32,
        what: String,
    },
}

fn long(v: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(v).to_kind(Kind::Int64).to_device(device)
}

fn directed(pairs: &[[u32; 2]]) -> (Vec<i64>, Vec<i64>) {
    let mut s = Vec::with_capacity(2 * pairs.len());
    let mut r = Vec::with_capacity(2 * pairs.len());
    for &[a, b] in pairs {
        s.extend([a as i64, b as i64]);
        r.extend([b as i64, a as i64]);
    }
    (s, r)
}

impl GraphInput {
    /// The graph of one `graphs` row, checked: object nodes first, known node types.
    pub fn from_row(row: &GraphRow, device: Device) -> Result<Self, GraphError> {
        let bad = |what: String| GraphError::Invalid {
            object_id: row.object_id.clone(),
            grasp_id: row.grasp_id,
            what,
        };
        let n = row.node_type.len();
        let no = row.n_object as usize;
        if no > n || no == 0 {
            return Err(bad(format!("n_object = {no} but the graph has {n} nodes")));
        }
        if row.position.len() != n || row.direction.len() != n {
            return Err(bad(format!(
                "{} positions and {} directions for {n} nodes",
                row.position.len(),
                row.direction.len()
            )));
        }
        for (i, &t) in row.node_type.iter().enumerate() {
            let ok = match t {
                NODE_GRIPPER => i >= no,
                NODE_SURFACE | NODE_INTERIOR => i < no,
                _ => false,
            };
            if !ok {
                return Err(bad(format!(
                    "node {i} has node_type {t}: object nodes (1, 2) must come first, then gripper nodes (0)"
                )));
            }
        }
        if let Some(e) = row
            .mesh_edges
            .iter()
            .chain(&row.contact_edges)
            .find(|e| e[0] as usize >= n || e[1] as usize >= n)
        {
            return Err(bad(format!("edge {e:?} indexes past the {n} nodes")));
        }
        if !(row.youngs_modulus > 0.0 && row.youngs_modulus.is_finite()) {
            return Err(bad(format!(
                "youngs_modulus {} is not a positive number",
                row.youngs_modulus
            )));
        }
        let (ms, mr) = directed(&row.mesh_edges);
        let (cs, cr) = directed(&row.contact_edges);
        let is_obj: Vec<bool> = ms
            .iter()
            .zip(&mr)
            .map(|(&a, &b)| (a as usize) < no && (b as usize) < no)
            .collect();
        let types: Vec<i64> = row.node_type.iter().map(|&t| t as i64).collect();
        let dir: Vec<f32> = row.direction.iter().flatten().copied().collect();
        Ok(GraphInput {
            node_type: long(&types, device),
            node_graph: Tensor::zeros([n as i64], (Kind::Int64, device)),
            object_index: Tensor::arange(no as i64, (Kind::Int64, device)),
            direction: Tensor::from_slice(&dir)
                .reshape([n as i64, 3])
                .to_device(device),
            mesh_senders: long(&ms, device),
            mesh_receivers: long(&mr, device),
            mesh_is_object: Tensor::from_slice(&is_obj).to_device(device),
            contact_senders: long(&cs, device),
            contact_receivers: long(&cr, device),
            modulus: Tensor::from_slice(&[row.youngs_modulus as f32]).to_device(device),
            contact_count: Tensor::from_slice(&[row.contact_edges.len().max(1) as f32])
                .to_device(device),
            object_counts: vec![no as i64],
            node_counts: vec![n as i64],
        })
    }

    /// First-contact node positions of a row: (N, 3) float32, m.
    pub fn positions(row: &GraphRow, device: Device) -> Tensor {
        let p: Vec<f32> = row.position.iter().flatten().map(|&x| x as f32).collect();
        Tensor::from_slice(&p)
            .reshape([row.position.len() as i64, 3])
            .to_device(device)
    }

    pub fn n_nodes(&self) -> i64 {
        self.node_counts.iter().sum()
    }
    pub fn n_object(&self) -> i64 {
        self.object_counts.iter().sum()
    }
    pub fn n_graphs(&self) -> i64 {
        self.node_counts.len() as i64
    }
    pub fn device(&self) -> Device {
        self.node_type.device()
    }

    /// The disjoint union of several graphs: node indices of part k are offset by the nodes of
    /// parts 0..k. Positions and forces of the parts are concatenated in the same order.
    pub fn union(parts: &[&GraphInput]) -> GraphInput {
        assert!(!parts.is_empty(), "a union needs at least one graph");
        if parts.len() == 1 {
            return parts[0].shallow_clone();
        }
        let mut node_off = 0i64;
        let mut graph_off = 0i64;
        let (mut ng, mut oi, mut ms, mut mr, mut cs, mut cr) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for p in parts {
            ng.push(&p.node_graph + graph_off);
            oi.push(&p.object_index + node_off);
            ms.push(&p.mesh_senders + node_off);
            mr.push(&p.mesh_receivers + node_off);
            cs.push(&p.contact_senders + node_off);
            cr.push(&p.contact_receivers + node_off);
            node_off += p.n_nodes();
            graph_off += p.n_graphs();
        }
        let cat = |f: &dyn Fn(&GraphInput) -> &Tensor| {
            Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0)
        };
        GraphInput {
            node_type: cat(&|p| &p.node_type),
            node_graph: Tensor::cat(&ng, 0),
            object_index: Tensor::cat(&oi, 0),
            direction: cat(&|p| &p.direction),
            mesh_senders: Tensor::cat(&ms, 0),
            mesh_receivers: Tensor::cat(&mr, 0),
            mesh_is_object: cat(&|p| &p.mesh_is_object),
            contact_senders: Tensor::cat(&cs, 0),
            contact_receivers: Tensor::cat(&cr, 0),
            modulus: cat(&|p| &p.modulus),
            contact_count: cat(&|p| &p.contact_count),
            object_counts: parts
                .iter()
                .flat_map(|p| p.object_counts.iter().copied())
                .collect(),
            node_counts: parts
                .iter()
                .flat_map(|p| p.node_counts.iter().copied())
                .collect(),
        }
    }

    /// The same graph sharing storage (tensors are reference-counted).
    pub fn shallow_clone(&self) -> GraphInput {
        GraphInput {
            node_type: self.node_type.shallow_clone(),
            node_graph: self.node_graph.shallow_clone(),
            object_index: self.object_index.shallow_clone(),
            direction: self.direction.shallow_clone(),
            mesh_senders: self.mesh_senders.shallow_clone(),
            mesh_receivers: self.mesh_receivers.shallow_clone(),
            mesh_is_object: self.mesh_is_object.shallow_clone(),
            contact_senders: self.contact_senders.shallow_clone(),
            contact_receivers: self.contact_receivers.shallow_clone(),
            modulus: self.modulus.shallow_clone(),
            contact_count: self.contact_count.shallow_clone(),
            object_counts: self.object_counts.clone(),
            node_counts: self.node_counts.clone(),
        }
    }

    /// Moves every tensor to `device`.
    pub fn to_device(&self, device: Device) -> GraphInput {
        GraphInput {
            node_type: self.node_type.to_device(device),
            node_graph: self.node_graph.to_device(device),
            object_index: self.object_index.to_device(device),
            direction: self.direction.to_device(device),
            mesh_senders: self.mesh_senders.to_device(device),
            mesh_receivers: self.mesh_receivers.to_device(device),
            mesh_is_object: self.mesh_is_object.to_device(device),
            contact_senders: self.contact_senders.to_device(device),
            contact_receivers: self.contact_receivers.to_device(device),
            modulus: self.modulus.to_device(device),
            contact_count: self.contact_count.to_device(device),
            object_counts: self.object_counts.clone(),
            node_counts: self.node_counts.clone(),
        }
    }
}

/// Targets of one substep of a row: (No, 4) float32, `[stress (Pa), displacement (m, 3)]`.
pub fn targets(row: &GraphRow, substep_index: usize) -> Tensor {
    let no = row.n_object as usize;
    let mut v = Vec::with_capacity(no * 4);
    for i in 0..no {
        let d = row.displacement[substep_index][i];
        v.extend([row.stress[substep_index][i], d[0], d[1], d[2]]);
    }
    Tensor::from_slice(&v).reshape([no as i64, 4])
}

/// The nodes (in index order) at most `hops` edges from an object node (nodes `0..n_object`):
/// those that can influence an object node's output through `hops` message-passing blocks.
pub fn within_hops<'a>(
    n_nodes: usize,
    n_object: usize,
    edges: impl Iterator<Item = &'a [u32; 2]>,
    hops: usize,
) -> Vec<usize> {
    let mut adj = vec![Vec::new(); n_nodes];
    for e in edges {
        adj[e[0] as usize].push(e[1] as usize);
        adj[e[1] as usize].push(e[0] as usize);
    }
    let mut seen = vec![false; n_nodes];
    let mut frontier: Vec<usize> = (0..n_object).collect();
    for &i in &frontier {
        seen[i] = true;
    }
    for _ in 0..hops {
        if frontier.is_empty() {
            break;
        }
        let mut next = Vec::new();
        for &i in &frontier {
            for &j in &adj[i] {
                if !seen[j] {
                    seen[j] = true;
                    next.push(j);
                }
            }
        }
        frontier = next;
    }
    (0..n_nodes).filter(|&i| seen[i]).collect()
}

/// A row without the gripper nodes that cannot influence any object node's output: the network
/// has a receptive field of `hops` edges (one per message-passing block), so a gripper node more
/// than `hops` edges from every object node is dropped, with its edges. The object nodes and
/// their order are unchanged, so the outputs are the same up to rounding.
pub fn prune_unreachable(row: &GraphRow, hops: usize) -> GraphRow {
    let n = row.node_type.len();
    let keep = within_hops(
        n,
        row.n_object as usize,
        row.mesh_edges.iter().chain(&row.contact_edges),
        hops,
    );
    if keep.len() == n {
        return row.clone();
    }
    let kept = KeptNodes::new(n, &keep);
    GraphRow {
        node_type: keep.iter().map(|&i| row.node_type[i]).collect(),
        position: keep.iter().map(|&i| row.position[i]).collect(),
        direction: keep.iter().map(|&i| row.direction[i]).collect(),
        mesh_edges: kept.edges(&row.mesh_edges),
        contact_edges: kept.edges(&row.contact_edges),
        ..row.clone()
    }
}

/// The grasp centre o of a hand at `pose` (the hand in the object's frame) with finger closures
/// `finger_q`: the hand's origin moved along the closing axis (the hand's y) to midway between
/// the two pads' inner faces, by (q₁ − q₀)/2 for finger 0 at +y closed by q₀ and finger 1 at −y
/// by q₁ ([`grasp_centre_offset`]). A grasp slid along its closing axis closes onto the same
/// contacts, and the same centre.
fn grasp_centre(pose: &Pose, finger_q: [f64; 2]) -> Vector3<f64> {
    pose.translation + pose.closing_axis() * grasp_centre_offset(finger_q[0], finger_q[1])
}

/// How far along the hand's y the grasp centre sits from the hand's origin: midway between the
/// inner faces of finger 0 (at +y, closed by `q0` from fully open) and finger 1 (at −y, `q1`).
pub fn grasp_centre_offset<T>(q0: T, q1: T) -> T
where
    T: std::ops::Sub<Output = T> + std::ops::Mul<f64, Output = T>,
{
    (q1 - q0) * 0.5
}

/// `row` seen from its gripper ([`crate::config::FeatureConfig::hand_frame`]): every node
/// position as Rᵀ(x − o), every closing direction and displacement target as Rᵀv, with R the
/// rotation of the row's pose (the hand in the object's frame) and o the grasp centre
/// ([`hand_frame_tensors`]); stress, edges, the pose and the closures unchanged, so
/// [`displacements_from_hand_frame`] turns predictions back with the same pose.
pub fn in_hand_frame(row: &GraphRow) -> GraphRow {
    let pose = Pose::from_row_major(&row.pose);
    let o = grasp_centre(&pose, row.finger_q);
    let rt = pose.rotation.transpose();
    let to_hand32 = |d: [f32; 3]| {
        let v = rt * Vector3::from(d.map(f64::from));
        [v.x as f32, v.y as f32, v.z as f32]
    };
    GraphRow {
        position: row
            .position
            .iter()
            .map(|&p| (rt * (Vector3::from(p) - o)).into())
            .collect(),
        direction: row.direction.iter().map(|&d| to_hand32(d)).collect(),
        displacement: row
            .displacement
            .iter()
            .map(|u| u.iter().map(|&d| to_hand32(d)).collect())
            .collect(),
        ..row.clone()
    }
}

/// Displacements predicted in the hand frame of `pose` ([`in_hand_frame`]) in the object's frame:
/// Ru for each.
pub fn displacements_from_hand_frame(pose: &[f64; 16], u: &mut [[f32; 3]]) {
    let r = Pose::from_row_major(pose).rotation;
    for d in u {
        let v = r * Vector3::from(d.map(f64::from));
        *d = [v.x as f32, v.y as f32, v.z as f32];
    }
}

/// The hand frame of [`in_hand_frame`] as tensors: the pose's rotation R ((3, 3) row-major) and
/// the grasp centre o ((3,), m; float64), so that positions are (x − o) R and vectors v R as rows.
pub fn hand_frame_tensors(pose: &Pose, finger_q: [f64; 2], device: Device) -> (Tensor, Tensor) {
    let o = grasp_centre(pose, finger_q);
    (
        // nalgebra stores columns: Rᵀ's storage is R row by row
        Tensor::from_slice(pose.rotation.transpose().as_slice())
            .reshape([3, 3])
            .to_device(device),
        Tensor::from_slice(o.as_slice()).to_device(device),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_testkit::graphs::{BoxSpec, box_graph};

    #[test]
    fn the_hand_frame_is_the_pose_inverse_and_turns_back() {
        let row = box_graph(&BoxSpec::default(), 2);
        let h = in_hand_frame(&row);
        let p = &row.pose;
        let o = grasp_centre(&Pose::from_row_major(p), row.finger_q);
        for (x, y) in row.position.iter().zip(&h.position) {
            // x = R y + o
            for i in 0..3 {
                let back = p[4 * i] * y[0] + p[4 * i + 1] * y[1] + p[4 * i + 2] * y[2] + o[i];
                assert!((back - x[i]).abs() < 1e-12, "{back} vs {}", x[i]);
            }
        }
        // the gripper's closing directions are ±y of the hand
        for (t, d) in row.node_type.iter().zip(&h.direction) {
            if *t == defgrasp_core::schema::graphs::NODE_GRIPPER {
                assert!(
                    (d[1].abs() - 1.0).abs() < 1e-6 && d[0].abs() < 1e-6 && d[2].abs() < 1e-6,
                    "{d:?}"
                );
            }
        }
        // the grasp centre is midway between the pads: each pad's nodes sit as far along +y as
        // the other's along −y
        let pad_mean_y = |sign: f32| {
            let ys: Vec<f64> = h
                .node_type
                .iter()
                .zip(h.direction.iter().zip(&h.position))
                .filter(|(t, (d, _))| {
                    **t == defgrasp_core::schema::graphs::NODE_GRIPPER && d[1] * sign > 0.0
                })
                .map(|(_, (_, p))| p[1])
                .collect();
            assert!(!ys.is_empty());
            ys.iter().sum::<f64>() / ys.len() as f64
        };
        let (a, b) = (pad_mean_y(1.0), pad_mean_y(-1.0));
        assert!(
            (a + b).abs() < 1e-9 && a.abs() > 0.01,
            "pads at y {a} and {b}"
        );
        // targets turn back to the row's own
        for (u, v) in row.displacement.iter().zip(&h.displacement) {
            let mut w = v.clone();
            displacements_from_hand_frame(&row.pose, &mut w);
            // to f32 rounding of the largest component
            let scale = u.iter().flatten().fold(0f32, |m, x| m.max(x.abs()));
            for (a, b) in u.iter().flatten().zip(w.iter().flatten()) {
                assert!((a - b).abs() <= 1e-6 * scale, "{a} vs {b}");
            }
        }
        assert_eq!(
            (&h.stress, &h.mesh_edges, &h.pose),
            (&row.stress, &row.mesh_edges, &row.pose)
        );
        // the tensor form gives the same positions
        let (r, t) =
            hand_frame_tensors(&Pose::from_row_major(&row.pose), row.finger_q, Device::Cpu);
        let flat: Vec<f64> = row.position.iter().flatten().copied().collect();
        let x = Tensor::from_slice(&flat).reshape([-1, 3]);
        let y: Vec<f64> = Vec::try_from((x - t).matmul(&r).reshape([-1])).unwrap();
        for (a, b) in y.iter().zip(h.position.iter().flatten()) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}
