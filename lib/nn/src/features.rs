//! Input features of the DefGraspNets graph (paper §III-B), as tensor operations: the one
//! definition used by training, prediction and refinement. Everything is differentiable with
//! respect to `positions`, so a grasp pose can be refined through the gripper node positions.
//!
//! - node (N, 9 or 10): one-hot type `[gripper, surface, interior]` (3), position (3, m), closing
//!   direction (3, unit) [, force (N) when the force is placed on all nodes];
//! - mesh edge (Em, 5): x_s − x_r (3, m), its length (m), Young's modulus on object edges (Pa or
//!   log10 Pa; 0 on gripper edges);
//! - contact edge (Ec, 5 or 4): x_s − x_r (3, m), its length (m) [, F_g / |E^C| (N)];
//! - with the force at the decoder, the same force value per graph goes to the decoder instead
//!   ([`force_value`]).

use tch::Tensor;

use crate::config::{FeatureConfig, ForcePlacement};
use crate::graph::GraphInput;

/// Raw (unnormalised) features of a graph or a union of graphs.
#[derive(Debug)]
pub struct Features {
    /// (N, d_node).
    pub node: Tensor,
    /// (Em, 5).
    pub mesh_edge: Tensor,
    /// (Ec, d_contact).
    pub contact_edge: Tensor,
    /// (G,) the force value per graph ([`force_value`]) when the force enters at the decoder.
    pub decoder_force: Option<Tensor>,
}

/// Displacement x_s − x_r and its length, (E, 4). The length is sqrt(|d|² + 1e-20) so its
/// gradient stays finite for coincident nodes (it differs from |d| by at most 1e-10 m).
fn edge_geometry(positions: &Tensor, senders: &Tensor, receivers: &Tensor) -> Tensor {
    let d = positions.index_select(0, senders) - positions.index_select(0, receivers);
    let len = (d
        .square()
        .sum_dim_intlist([1i64].as_slice(), true, d.kind())
        + 1e-20)
        .sqrt();
    Tensor::cat(&[d, len], 1)
}

/// The force value per graph, (G,) N: F_g / |E^C| or F_g.
pub fn force_value(g: &GraphInput, force: &Tensor, cfg: &FeatureConfig) -> Tensor {
    if cfg.force_per_contact_edge {
        force / g.contact_count.to_kind(force.kind())
    } else {
        force.shallow_clone()
    }
}

/// Features of `g` with node positions `positions` ((N, 3), m) under total grasp forces
/// `force` ((G,) N, one per graph of the union). The features have the kind of `positions`
/// (float32 normally; float64 for derivative checks).
pub fn features(
    g: &GraphInput,
    positions: &Tensor,
    force: &Tensor,
    cfg: &FeatureConfig,
) -> Features {
    let kind = positions.kind();
    let force = force.to_kind(kind);
    let one_hot = g.node_type.one_hot(3).to_kind(kind);
    let mut node = vec![
        one_hot,
        positions.shallow_clone(),
        g.direction.to_kind(kind),
    ];
    let f = force_value(g, &force, cfg);
    if cfg.force_placement == ForcePlacement::AllNodes {
        node.push(f.index_select(0, &g.node_graph).unsqueeze(1));
    }
    let node = Tensor::cat(&node, 1);

    let modulus = g.modulus.to_kind(kind);
    let modulus = if cfg.log_modulus {
        modulus.log10()
    } else {
        modulus
    };
    let mesh_graph = g.node_graph.index_select(0, &g.mesh_receivers);
    let e = modulus.index_select(0, &mesh_graph) * g.mesh_is_object.to_kind(kind);
    let mesh_edge = Tensor::cat(
        &[
            edge_geometry(positions, &g.mesh_senders, &g.mesh_receivers),
            e.unsqueeze(1),
        ],
        1,
    );

    let mut contact = vec![edge_geometry(
        positions,
        &g.contact_senders,
        &g.contact_receivers,
    )];
    if cfg.force_placement == ForcePlacement::ContactEdges {
        let contact_graph = g.node_graph.index_select(0, &g.contact_receivers);
        contact.push(f.index_select(0, &contact_graph).unsqueeze(1));
    }
    Features {
        node,
        mesh_edge,
        contact_edge: Tensor::cat(&contact, 1),
        decoder_force: (cfg.force_placement == ForcePlacement::Decoder).then_some(f),
    }
}
