//! A `graphs` row as tensors: the structure the features and the network run on, and disjoint
//! unions of several graphs (batches) with index offsets.
//!
//! Edges are directed here: every undirected pair (i, j) of the table becomes i → j and j → i.
//! Edge e carries a message from `senders[e]` to `receivers[e]`.

use defgrasp_core::schema::graphs::{
    GraphRow, KeptNodes, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE,
};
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
