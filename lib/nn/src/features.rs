//! Input features of the DefGraspNets graph (paper §III-B), as tensor operations: the one
//! definition used by training, prediction and refinement. Everything is differentiable with
//! respect to `positions`, so a grasp pose can be refined through the gripper node positions.
//!
//! - node (N, 9, 10, 15 or 16): one-hot type `[gripper, surface, interior]` (3), position (3, m),
//!   closing direction (3, unit) [, force (N) when the force is placed on all nodes] [, the
//!   node's offsets along and across the closing axis from the point between the pads (6, m),
//!   with [`FeatureConfig::grasp_frame`], see [`grasp_frame`]];
//! - mesh edge (Em, 5): x_s − x_r (3, m), its length (m), Young's modulus on object edges (Pa or
//!   log10 Pa; 0 on gripper edges);
//! - contact edge (Ec, 5 or 4): x_s − x_r (3, m), its length (m) [, F_g / |E^C| (N)];
//! - with the force at the decoder, the same force value per graph goes to the decoder instead
//!   ([`force_value`]);
//! - with grasp descriptors, (G, 8) per graph for the global block ([`grasp_descriptors`]).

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
    /// (G, [`DESCRIPTORS`]) with [`FeatureConfig::grasp_descriptors`].
    pub descriptors: Option<Tensor>,
}

/// Width of [`grasp_descriptors`].
pub const DESCRIPTORS: i64 = 8;

/// Per graph of `g` (one row each, (G, 8)), where the grasp sits on the object, from node
/// positions `positions` ((N, 3), m) and the closing direction ±d of the gripper nodes (the two
/// fingers close in opposite directions, so only d dᵀ, the mean over the gripper nodes of their
/// direction's outer product, is used); c_g, c_o the means of the gripper's and the object's node
/// positions:
///
/// 0. the pads' opening, 2 · mean over gripper nodes of |(x − c_g)·d| (m);
/// 1. the object's spread along d, sqrt(mean over object nodes of ((x − c_o)·d)²) (m);
/// 2. its spread across d, sqrt(mean of |x − c_o|² − ((x − c_o)·d)²) (m);
/// 3. its fourth moment along d, (mean of ((x − c_o)·d)⁴)^¼ (m);
/// 4. the grasp centre's offset from the centroid along d, |(c_g − c_o)·d| (m);
/// 5. the same across d (m);
/// 6. the pads' mean distance from the centroid along d, mean over gripper nodes of
///    |(x − c_o)·d| (m);
/// 7. ln(1 + |E^C|), the contact edges at first contact.
///
/// Differentiable with respect to `positions` (square roots of sums floored at 0, with 1e-20
/// added).
pub fn grasp_descriptors(g: &GraphInput, positions: &Tensor) -> Tensor {
    let kind = positions.kind();
    let n_graphs = g.n_graphs();
    let (grip, dd) = closing_axis(g, kind);
    let obj = grip.ones_like() - &grip;
    let graph = &g.node_graph;
    // per-graph mean of the rows of x ((N, k)) weighted by w ((N,))
    let mean = |x: &Tensor, w: &Tensor| crate::model::graph_mean(x, graph, Some(w), n_graphs);
    // the quadratic forms below can round to just under 0
    let root = |x: &Tensor| (x.relu() + 1e-20).sqrt();
    // (v·d)² of rows v ((n, 3)) against their graphs' d dᵀ ((n, 3, 3))
    let along_sq = |v: &Tensor, m: &Tensor| {
        Tensor::einsum("ni,nij,nj->n", &[v, m, v], None::<&[i64]>).unsqueeze(1)
    };
    let norm_sq = |v: &Tensor| v.square().sum_dim_intlist([1i64].as_slice(), true, kind);
    let dd_n = dd.index_select(0, graph);
    let c_g = mean(positions, &grip);
    let c_o = mean(positions, &obj);
    let from_o = positions - c_o.index_select(0, graph);
    let along_o_sq = along_sq(&from_o, &dd_n);
    let from_g = positions - c_g.index_select(0, graph);
    let along_g = root(&along_sq(&from_g, &dd_n));
    let offset = &c_g - &c_o;
    let offset_along_sq = along_sq(&offset, &dd);
    Tensor::cat(
        &[
            mean(&along_g, &grip) * 2.0,
            root(&mean(&along_o_sq, &obj)),
            root(&mean(&(norm_sq(&from_o) - &along_o_sq).relu(), &obj)),
            root(&root(&mean(&along_o_sq.square(), &obj))),
            root(&offset_along_sq),
            root(&(norm_sq(&offset) - &offset_along_sq).relu()),
            mean(&root(&along_o_sq), &grip),
            (g.contact_count.to_kind(kind) + 1.0).log().unsqueeze(1),
        ],
        1,
    )
}

/// The gripper-node mask of `g` ((N,) 0/1 in `kind`) and, per graph, d dᵀ for the closing axis
/// d ((G, 3, 3)): the mean over the gripper nodes of their directions' outer products (the two
/// fingers close along ±d), scaled to trace 1 (the directions are unit, up to float rounding);
/// 0 for a graph without gripper nodes.
fn closing_axis(g: &GraphInput, kind: tch::Kind) -> (Tensor, Tensor) {
    let n_graphs = g.n_graphs();
    let grip = g
        .node_type
        .eq(defgrasp_core::schema::graphs::NODE_GRIPPER as i64)
        .to_kind(kind);
    let dir = g.direction.to_kind(kind);
    let n = dir.size()[0];
    let outer = (dir.unsqueeze(2) * dir.unsqueeze(1)).reshape([n, 9]);
    let dd = crate::model::graph_mean(&outer, &g.node_graph, Some(&grip), n_graphs)
        .reshape([n_graphs, 3, 3]);
    let trace = dd
        .diagonal(0, 1, 2)
        .sum_dim_intlist([1i64].as_slice(), false, kind);
    let dd = dd / trace.clamp_min(1e-12).reshape([n_graphs, 1, 1]);
    (grip, dd)
}

/// Where every node of `g` sits relative to its graph's grasp, (N, 6) m: with d the closing
/// axis (from the gripper nodes' directions, which are ±d: only d dᵀ is used, so swapping the
/// fingers changes nothing) and c the point midway between the two pads (the mean of each
/// pad's nodes; the mean of all gripper nodes where a pad has none), the node's offset from the
/// plane through c normal to d, ((x − c)·d) d (3), and from the axis through c along d,
/// (x − c) − ((x − c)·d) d (3). A graph without gripper nodes gets the offsets from its origin
/// with d dᵀ = 0. Differentiable with respect to `positions`.
pub fn grasp_frame(g: &GraphInput, positions: &Tensor) -> Tensor {
    let kind = positions.kind();
    let n_graphs = g.n_graphs();
    let graph = &g.node_graph;
    let mean = |x: &Tensor, w: &Tensor| crate::model::graph_mean(x, graph, Some(w), n_graphs);
    let (grip, dd) = closing_axis(g, kind);
    let dir = g.direction.to_kind(kind);
    let n = dir.size()[0];
    // one of ±d per graph (d dᵀ's column of largest diagonal entry, normalised), to tell the
    // pads apart by the sign of their directions along it
    let diag = dd.diagonal(0, 1, 2);
    let j = diag.argmax(1, true);
    let col = dd
        .gather(2, &j.unsqueeze(1).expand([n_graphs, 3, 1], false), false)
        .squeeze_dim(2);
    let d_ref = &col / diag.gather(1, &j, false).clamp_min(1e-12).sqrt();
    let side =
        (&dir * d_ref.index_select(0, graph)).sum_dim_intlist([1i64].as_slice(), false, kind);
    let pad_a = side.gt(0.5).to_kind(kind) * &grip;
    let pad_b = side.lt(-0.5).to_kind(kind) * &grip;
    let ones = Tensor::ones([n, 1], (kind, positions.device()));
    let both = mean(&ones, &pad_a) * mean(&ones, &pad_b);
    let other = both.ones_like() - &both;
    let c: Tensor = (mean(positions, &pad_a) + mean(positions, &pad_b)) * 0.5 * &both
        + mean(positions, &grip) * other;
    let rel = positions - c.index_select(0, graph);
    let along = dd
        .index_select(0, graph)
        .matmul(&rel.unsqueeze(2))
        .squeeze_dim(2);
    let across = &rel - &along;
    Tensor::cat(&[along, across], 1)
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
    if cfg.grasp_frame {
        node.push(grasp_frame(g, positions));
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
        descriptors: cfg
            .grasp_descriptors
            .then(|| grasp_descriptors(g, positions)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::schema::graphs::{GraphRow, NODE_GRIPPER};
    use defgrasp_testkit::graphs::{BoxSpec, box_graph};
    use tch::{Device, Kind};

    /// The row's positions in float64 (the loops below compute in float64 too).
    fn positions64(row: &GraphRow) -> Tensor {
        let flat: Vec<f64> = row.position.iter().flatten().copied().collect();
        Tensor::from_slice(&flat).reshape([-1, 3])
    }

    fn descriptors_of(row: &GraphRow) -> Vec<f64> {
        let g = GraphInput::from_row(row, Device::Cpu).unwrap();
        let pos = positions64(row);
        Vec::try_from(grasp_descriptors(&g, &pos).squeeze_dim(0)).unwrap()
    }

    /// The descriptors written out with plain loops over the row.
    fn by_hand(row: &GraphRow) -> Vec<f64> {
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        let is_grip = |i: usize| row.node_type[i] == NODE_GRIPPER;
        // the first gripper node's direction: the other finger's is its opposite
        let first = (0..row.position.len()).find(|&i| is_grip(i)).unwrap();
        let d = row.direction[first].map(f64::from);
        let len = dot(d, d).sqrt();
        let d = d.map(|x| x / len);
        let centroid = |grip: bool| {
            let pts: Vec<[f64; 3]> = (0..row.position.len())
                .filter(|&i| is_grip(i) == grip)
                .map(|i| row.position[i])
                .collect();
            let mut c = [0.0; 3];
            for p in &pts {
                for k in 0..3 {
                    c[k] += p[k] / pts.len() as f64;
                }
            }
            (c, pts)
        };
        let (cg, grip) = centroid(true);
        let (co, obj) = centroid(false);
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        let along = |p: [f64; 3], c: [f64; 3]| dot(sub(p, c), d);
        let across_sq = |v: [f64; 3]| dot(v, v) - dot(v, d).powi(2);
        let off = sub(cg, co);
        vec![
            2.0 * mean(grip.iter().map(|&p| along(p, cg).abs()).collect()),
            mean(obj.iter().map(|&p| along(p, co).powi(2)).collect()).sqrt(),
            mean(obj.iter().map(|&p| across_sq(sub(p, co))).collect()).sqrt(),
            mean(obj.iter().map(|&p| along(p, co).powi(4)).collect()).powf(0.25),
            dot(off, d).abs(),
            across_sq(off).max(0.0).sqrt(),
            mean(grip.iter().map(|&p| along(p, co).abs()).collect()),
            (1.0 + row.contact_edges.len() as f64).ln(),
        ]
    }

    #[test]
    fn grasp_descriptors_are_the_moments_they_name_and_move_with_the_grasp_only() {
        let spec = BoxSpec::default();
        let row = box_graph(&spec, 0);
        let got = descriptors_of(&row);
        let want = by_hand(&row);
        assert_eq!(got.len(), DESCRIPTORS as usize);
        for (k, (a, b)) in got.iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() < 1e-9 * (1.0 + b.abs()),
                "descriptor {k}: {a} vs {b}"
            );
        }
        // a rigid turn and shift of the whole graph (positions and directions) changes nothing
        let (c, s) = (0.6f64.cos(), 0.6f64.sin());
        let turn = |p: [f64; 3]| {
            [
                c * p[0] - s * p[1] + 0.3,
                s * p[0] + c * p[1] - 0.1,
                p[2] + 0.05,
            ]
        };
        let mut moved = row.clone();
        moved.position = row.position.iter().map(|&p| turn(p)).collect();
        moved.direction = row
            .direction
            .iter()
            .map(|v| {
                let (x, y) = (f64::from(v[0]), f64::from(v[1]));
                [(c * x - s * y) as f32, (s * x + c * y) as f32, v[2]]
            })
            .collect();
        for (k, (a, b)) in descriptors_of(&moved).iter().zip(&got).enumerate() {
            assert!(
                (a - b).abs() < 1e-6 * (1.0 + b.abs()),
                "descriptor {k} moved: {a} vs {b}"
            );
        }
        // sliding the gripper across the closing direction moves its offset, not the object's
        // spread
        let d = by_hand(&row);
        let mut slid = row.clone();
        let across = {
            // a unit vector normal to the closing direction
            let v = row.direction[0].map(f64::from);
            let t = if v[0].abs() < 0.9 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            };
            let k = t[0] * v[0] + t[1] * v[1] + t[2] * v[2];
            let w = [t[0] - k * v[0], t[1] - k * v[1], t[2] - k * v[2]];
            let l = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            w.map(|x| x / l)
        };
        for (i, p) in slid.position.iter_mut().enumerate() {
            if row.node_type[i] == NODE_GRIPPER {
                for k in 0..3 {
                    p[k] += 0.004 * across[k];
                }
            }
        }
        let e = by_hand(&slid);
        let got = descriptors_of(&slid);
        for k in 0..8 {
            assert!((got[k] - e[k]).abs() < 1e-9 * (1.0 + e[k].abs()));
        }
        for k in [0, 1, 2, 3, 7] {
            assert!((e[k] - d[k]).abs() < 1e-12, "descriptor {k} moved");
        }
        assert!(
            e[5] != d[5],
            "the offset across the closing direction moved"
        );
        // pads collapsed onto one point: every quadratic form is 0 up to rounding, which can fall
        // just below it; the opening is 0 and nothing is NaN
        let mut shut = row.clone();
        let at = shut.position[shut.position.len() - 1];
        for (i, p) in shut.position.iter_mut().enumerate() {
            if row.node_type[i] == NODE_GRIPPER {
                *p = [at[0] + 1e-9 * (i % 3) as f64, at[1] + 3e-10, at[2]];
            }
        }
        let got = descriptors_of(&shut);
        assert!(got.iter().all(|x| x.is_finite()), "{got:?}");
        assert!(got[0] < 1e-8, "{}", got[0]);
    }

    fn frame_of(row: &GraphRow) -> Vec<[f64; 6]> {
        let g = GraphInput::from_row(row, Device::Cpu).unwrap();
        let f: Vec<f64> = Vec::try_from(grasp_frame(&g, &positions64(row)).reshape([-1])).unwrap();
        f.chunks(6).map(|c| c.try_into().unwrap()).collect()
    }

    #[test]
    fn grasp_frame_is_each_nodes_offset_along_and_across_the_axis_between_the_pads() {
        let row = box_graph(&BoxSpec::default(), 1);
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        // by hand: d from the first gripper node, c midway between the two pads' means
        let grip: Vec<usize> = (0..row.position.len())
            .filter(|&i| row.node_type[i] == NODE_GRIPPER)
            .collect();
        let d = row.direction[grip[0]].map(f64::from);
        let d = d.map(|x| x / dot(d, d).sqrt());
        let pad_mean = |sign: f64| {
            let pts: Vec<[f64; 3]> = grip
                .iter()
                .filter(|&&i| sign * dot(row.direction[i].map(f64::from), d) > 0.0)
                .map(|&i| row.position[i])
                .collect();
            assert!(!pts.is_empty());
            [0, 1, 2].map(|k| pts.iter().map(|p| p[k]).sum::<f64>() / pts.len() as f64)
        };
        let (a, b) = (pad_mean(1.0), pad_mean(-1.0));
        let c = [0, 1, 2].map(|k| 0.5 * (a[k] + b[k]));
        let got = frame_of(&row);
        assert_eq!(got.len(), row.position.len());
        for (i, f) in got.iter().enumerate() {
            let r = [0, 1, 2].map(|k| row.position[i][k] - c[k]);
            let s = dot(r, d);
            for k in 0..3 {
                assert!((f[k] - s * d[k]).abs() < 1e-9, "node {i} along {k}");
                assert!(
                    (f[3 + k] - (r[k] - s * d[k])).abs() < 1e-9,
                    "node {i} across {k}"
                );
            }
        }
        // each pad's nodes sit on average at ± half the distance between the pads' means
        let half = 0.5 * dot([0, 1, 2].map(|k| a[k] - b[k]), d);
        assert!(half.abs() > 1e-3);
        for sign in [1.0, -1.0] {
            let s: Vec<f64> = grip
                .iter()
                .filter(|&&i| sign * dot(row.direction[i].map(f64::from), d) > 0.0)
                .map(|&i| dot([got[i][0], got[i][1], got[i][2]], d))
                .collect();
            let m = s.iter().sum::<f64>() / s.len() as f64;
            assert!(
                (m - sign * half).abs() < 1e-9,
                "pad {sign}: {m} vs {}",
                sign * half
            );
        }
        // swapping the fingers (every closing direction reversed) changes nothing
        let mut swapped = row.clone();
        for v in &mut swapped.direction {
            *v = v.map(|x| -x);
        }
        for (f, h) in frame_of(&swapped).iter().zip(&got) {
            assert!(f.iter().zip(h).all(|(x, y)| (x - y).abs() < 1e-12));
        }
        // finite gradients with respect to the positions
        let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
        let pos = positions64(&row).set_requires_grad(true);
        let y = grasp_frame(&g, &pos).square().sum(Kind::Double);
        let grad = Tensor::run_backward(&[y], &[&pos], false, false)[0].shallow_clone();
        assert!(bool::try_from(grad.isfinite().all()).unwrap());
        // the feature is in the node features, after the closing direction
        let cfg = FeatureConfig {
            force_placement: crate::config::ForcePlacement::Decoder,
            force_per_contact_edge: true,
            log_modulus: true,
            grasp_descriptors: false,
            grasp_frame: true,
            hand_frame: false,
        };
        let f = features(
            &g,
            &positions64(&row),
            &Tensor::from_slice(&[15.0f64]),
            &cfg,
        );
        assert_eq!(f.node.size()[1], 15);
        let tail: Vec<f64> = Vec::try_from(f.node.narrow(1, 9, 6).reshape([-1])).unwrap();
        assert!(tail.chunks(6).zip(&got).all(|(a, b)| a == b));
    }

    #[test]
    fn grasp_descriptors_have_finite_gradients_that_match_differences() {
        // grasp 1 is off the box's centre, so no offset is at the kink of its absolute value
        let row = box_graph(&BoxSpec::default(), 1);
        let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
        let pos = positions64(&row).set_requires_grad(true);
        let w = Tensor::from_slice(&[1.0f64, -2.0, 0.5, 3.0, 1.5, -1.0, 2.0, 0.7]);
        let y = (grasp_descriptors(&g, &pos).squeeze_dim(0) * &w).sum(Kind::Double);
        let grad = Tensor::run_backward(&[y], &[&pos], false, false)[0].shallow_clone();
        assert!(bool::try_from(grad.isfinite().all()).unwrap());
        let h = 1e-7;
        let value = |p: &Tensor| {
            f64::try_from((grasp_descriptors(&g, p).squeeze_dim(0) * &w).sum(Kind::Double)).unwrap()
        };
        let base = pos.detach();
        for (i, k) in [(0i64, 0i64), (1, 2), (row.position.len() as i64 - 1, 1)] {
            let up = base.copy();
            let _ = up.get(i).get(k).fill_(base.double_value(&[i, k]) + h);
            let down = base.copy();
            let _ = down.get(i).get(k).fill_(base.double_value(&[i, k]) - h);
            let fd = (value(&up) - value(&down)) / (2.0 * h);
            let an = grad.double_value(&[i, k]);
            assert!(
                (fd - an).abs() < 1e-5 * (1.0 + an.abs()),
                "node {i} axis {k}: {fd} vs {an}"
            );
        }
    }
}
