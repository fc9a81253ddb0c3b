//! The Encode-Process-Decode core (MeshGraphNets, Pfaff et al. 2021, as used by DefGraspNets
//! §III-C). It knows nothing about grasps: node latents and two edge sets in, node outputs out.
//!
//! Parameter names are hierarchical and stable (they are the keys of `weights.safetensors`, and
//! the PyTorch reference in `reference/gnn_reference.py` uses the same ones):
//! `encoder.{node,mesh_edge,contact_edge}`, `processor.block_{k}.{mesh_edge,contact_edge,node}`
//! (`processor.block_{k}.edge` with one shared edge MLP; only `block_0` with shared blocks),
//! `decoder`; inside each MLP `linear_{i}.{weight,bias}` and `layer_norm.{weight,bias}`.
//!
//! A block updates every edge from `[h_s, h_r, e]`, sums the new edge latents over receivers
//! per edge set, updates every node from `[h, Σ mesh, Σ contact]`, and adds both updates to
//! the latents (residuals). The first layer of an edge MLP is applied as
//! `W_s h_s + W_r h_r + W_e e`, with `W_s h` and `W_r h` computed once per node and gathered,
//! which is the same function as the concatenated form with about 40 % fewer operations per edge.
//!
//! Inference (no autograd) runs the same function with fewer passes over memory: rows in pieces
//! of fixed counts, ReLUs on bfloat16 bit patterns, and latents stored minus per-level shifts, so
//! that each residual add and last bias goes into a product instead of a pass of its own
//! ([`Mlp::update_edges_in_place`], [`Mlp::update_nodes_in_place`]); those kernels are in
//! `model/kernels.rs`.

use tch::{Kind, Tensor, nn, nn::Module};

use crate::config::ModelConfig;

mod kernels;

pub use kernels::{EDGE_CHUNK, Shifts, row_pieces};

/// An MLP: `hidden_layers` Linear + ReLU layers of width `hidden`, a final Linear, then an
/// optional LayerNorm.
#[derive(Debug)]
pub struct Mlp {
    pub layers: Vec<nn::Linear>,
    pub layer_norm: Option<nn::LayerNorm>,
}

/// Builds an MLP under `p` (`p.linear_0`, …, `p.layer_norm`).
pub fn mlp(
    p: nn::Path,
    d_in: i64,
    hidden: i64,
    hidden_layers: i64,
    d_out: i64,
    layer_norm: bool,
) -> Mlp {
    let mut layers = Vec::new();
    let mut d = d_in;
    for i in 0..hidden_layers {
        layers.push(nn::linear(
            &p / format!("linear_{i}"),
            d,
            hidden,
            Default::default(),
        ));
        d = hidden;
    }
    layers.push(nn::linear(
        &p / format!("linear_{hidden_layers}"),
        d,
        d_out,
        Default::default(),
    ));
    let layer_norm =
        layer_norm.then(|| nn::layer_norm(&p / "layer_norm", vec![d_out], Default::default()));
    Mlp { layers, layer_norm }
}

/// ReLU in place, for inference. In bfloat16 and float16 it runs on the bit patterns read as
/// int16: a negative value has its sign bit set, so it reads as a negative integer and becomes
/// 0 (+0.0). The results are libtorch's ReLU's (except that a NaN with its sign bit set becomes
/// 0), about 5× faster on the CPU, where libtorch's reduced-precision ReLU converts every value
/// to float32 and back.
fn relu_in_place(z: &mut Tensor) {
    match z.kind() {
        Kind::BFloat16 | Kind::Half => {
            let _ = z.view_dtype(Kind::Int16).clamp_min_(0);
        }
        _ => {
            let _ = z.relu_();
        }
    }
}

impl Mlp {
    /// Applies every layer after the first to the first layer's pre-activation `z`. ReLUs run
    /// in place (autograd keeps their outputs, which is all their backward needs).
    fn rest(&self, mut z: Tensor) -> Tensor {
        for l in &self.layers[1..] {
            let _ = z.relu_();
            z = linear(l, &z);
        }
        match &self.layer_norm {
            Some(ln) => ln.forward(&z),
            None => z,
        }
    }

    /// Inference: layers 1..`upto`, each after a ReLU, applied to the first layer's
    /// pre-activation `z`.
    fn through(&self, mut z: Tensor, upto: usize) -> Tensor {
        for l in &self.layers[1..upto] {
            relu_in_place(&mut z);
            z = linear(l, &z);
        }
        z
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.rest(linear(&self.layers[0], x))
    }

    /// The MLP of `[h[senders], h[receivers], e]` ((E, 2·latent + d_e)) without building the
    /// concatenation: the first layer's weight is split into its sender, receiver and edge
    /// column blocks, the node terms (with the bias) are computed per node and gathered (when
    /// there are fewer edges than nodes, the concatenation is cheaper and used).
    pub fn forward_edges(
        &self,
        h: &Tensor,
        e: &Tensor,
        senders: &Tensor,
        receivers: &Tensor,
    ) -> Tensor {
        if e.size()[0] < h.size()[0] {
            let x = Tensor::cat(
                &[
                    h.index_select(0, senders),
                    h.index_select(0, receivers),
                    e.shallow_clone(),
                ],
                1,
            );
            return self.forward(&x);
        }
        let l0 = &self.layers[0];
        let d = h.size()[1];
        let w = &l0.ws;
        let ws = w.narrow(1, 0, d);
        let wr = w.narrow(1, d, d);
        let we = w.narrow(1, 2 * d, w.size()[1] - 2 * d);
        let ps = match &l0.bs {
            Some(b) => b.addmm(h, &ws.tr()),
            None => h.matmul(&ws.tr()),
        };
        let mut z = ps.index_select(0, senders);
        z += h.matmul(&wr.tr()).index_select(0, receivers);
        let _ = z.addmm_(e, &we.tr());
        self.rest(z)
    }
}

/// `x Wᵀ + b` as one `addmm`: the bias goes into the product's output instead of a separate
/// broadcast add over the result (tch's `Linear::forward` is `matmul` then `+`), which on the
/// CPU saves a pass over every activation.
fn linear(l: &nn::Linear, x: &Tensor) -> Tensor {
    match &l.bs {
        Some(b) => b.addmm(x, &l.ws.tr()),
        None => x.matmul(&l.ws.tr()),
    }
}

/// Which MLPs (indices into `Processor::mlps`) a message-passing step uses.
#[derive(Debug, Clone, Copy)]
struct Step {
    mesh_edge: usize,
    contact_edge: usize,
    node: usize,
    /// The global update (with [`ModelConfig::global_block`]).
    global: Option<usize>,
}

/// Encoder, processor and decoder.
#[derive(Debug)]
pub struct EncodeProcessDecode {
    pub encode_node: Mlp,
    pub encode_mesh_edge: Mlp,
    pub encode_contact_edge: Mlp,
    /// The global latent's encoder (with [`ModelConfig::global_block`]).
    pub encode_global: Option<Mlp>,
    mlps: Vec<Mlp>,
    steps: Vec<Step>,
    pub decoder: Mlp,
    /// The rigid-motion head (with [`ModelConfig::rigid_head`]): 6 outputs (translation,
    /// rotation) per sample from the means of the object's and the gripper's final node latents
    /// [and the force]; its last layer starts at zero (no motion) with
    /// [`ModelConfig::zero_init_residual`]. `GraspNet` applies it.
    pub rigid: Option<Mlp>,
}

/// Which graph of a union each node belongs to, for the global block's per-graph means.
#[derive(Debug)]
pub struct GraphIndex<'a> {
    /// (N,) int64.
    pub node_graph: &'a Tensor,
    /// (N,) bool: gripper nodes.
    pub is_gripper: &'a Tensor,
    pub n_graphs: i64,
    /// (n_graphs, k) normalised grasp descriptors, read by the global encoder (with
    /// [`crate::config::FeatureConfig::grasp_descriptors`]).
    pub descriptors: Option<&'a Tensor>,
}

/// Per-graph means of the rows of `x` ((n, d)) selected by `weight` ((n,) of 0/1, or all),
/// `graph` ((n,) int64) giving each row's graph: (n_graphs, d); 0 for a graph without rows.
pub(crate) fn graph_mean(
    x: &Tensor,
    graph: &Tensor,
    weight: Option<&Tensor>,
    n_graphs: i64,
) -> Tensor {
    let (kind, device) = (x.kind(), x.device());
    let w = match weight {
        Some(w) => w.to_kind(kind),
        None => Tensor::ones([x.size()[0]], (kind, device)),
    };
    let sums = Tensor::zeros([n_graphs, x.size()[1]], (kind, device)).index_add(
        0,
        graph,
        &(x * w.unsqueeze(1)),
    );
    let counts = Tensor::zeros([n_graphs], (kind, device)).index_add(0, graph, &w);
    sums / counts.clamp_min(1.0).unsqueeze(1)
}

/// Edge sets of one graph (or a union), by index.
#[derive(Debug)]
pub struct EdgeIndex<'a> {
    pub mesh_senders: &'a Tensor,
    pub mesh_receivers: &'a Tensor,
    pub contact_senders: &'a Tensor,
    pub contact_receivers: &'a Tensor,
    /// Graph membership; needed by a network with the global block.
    pub graphs: Option<GraphIndex<'a>>,
}

/// Builds the network under `p` for `cfg`, with `d_node`, `d_mesh`, `d_contact` input features.
pub fn encode_process_decode(
    p: nn::Path,
    cfg: &ModelConfig,
    d_node: i64,
    d_mesh: i64,
    d_contact: i64,
) -> EncodeProcessDecode {
    let (l, hl, ln) = (cfg.latent, cfg.mlp_hidden_layers, cfg.layer_norm);
    let enc = &p / "encoder";
    let proc = &p / "processor";
    let mut mlps = Vec::new();
    let mut steps = Vec::new();
    let n_blocks = if cfg.shared_blocks {
        cfg.blocks.min(1)
    } else {
        cfg.blocks
    };
    for k in 0..n_blocks {
        let b = &proc / format!("block_{k}");
        let (mesh_edge, contact_edge) = if cfg.shared_edge_mlp {
            mlps.push(mlp(&b / "edge", 3 * l, l, hl, l, ln));
            (mlps.len() - 1, mlps.len() - 1)
        } else {
            mlps.push(mlp(&b / "mesh_edge", 3 * l, l, hl, l, ln));
            mlps.push(mlp(&b / "contact_edge", 3 * l, l, hl, l, ln));
            (mlps.len() - 2, mlps.len() - 1)
        };
        // with the global block the node update also reads the graph's global latent
        let node_in = if cfg.global_block { 4 * l } else { 3 * l };
        mlps.push(mlp(&b / "node", node_in, l, hl, l, ln));
        let node = mlps.len() - 1;
        // the global update after the last block would be read by nothing (the decoder reads
        // node latents), so the last block has none
        let global = (cfg.global_block && (cfg.shared_blocks || k + 1 < n_blocks)).then(|| {
            mlps.push(mlp(&b / "global", 3 * l, l, hl, l, ln));
            mlps.len() - 1
        });
        steps.push(Step {
            mesh_edge,
            contact_edge,
            node,
            global,
        });
    }
    if cfg.zero_init_residual {
        tch::no_grad(|| {
            for m in &mut mlps {
                let last = m.layers.last_mut().expect("an MLP has a layer");
                let _ = last.ws.zero_();
                if let Some(b) = &mut last.bs {
                    let _ = b.zero_();
                }
            }
        });
    }
    if cfg.shared_blocks && cfg.blocks > 1 {
        let s = steps[0];
        steps.resize(cfg.blocks as usize, s);
    }
    EncodeProcessDecode {
        encode_node: mlp(&enc / "node", d_node, l, hl, l, ln),
        encode_mesh_edge: mlp(&enc / "mesh_edge", d_mesh, l, hl, l, ln),
        encode_contact_edge: mlp(&enc / "contact_edge", d_contact, l, hl, l, ln),
        encode_global: cfg.global_block.then(|| {
            mlp(
                &enc / "global",
                2 * d_node + d_mesh + d_contact + cfg.descriptor_features(),
                l,
                hl,
                l,
                ln,
            )
        }),
        mlps,
        steps,
        decoder: mlp(
            &p / "decoder",
            cfg.decoder_inputs(),
            l,
            hl,
            cfg.outputs(),
            false,
        ),
        rigid: cfg.rigid_head.then(|| {
            let m = mlp(
                &p / "rigid",
                2 * l + i64::from(cfg.force_at_decoder()),
                l,
                hl,
                6,
                false,
            );
            // no motion at the start, as the blocks start as the identity
            if cfg.zero_init_residual {
                tch::no_grad(|| {
                    let last = m.layers.last().expect("an MLP has a layer");
                    let _ = last.ws.shallow_clone().zero_();
                    if let Some(b) = &last.bs {
                        let _ = b.shallow_clone().zero_();
                    }
                });
            }
            m
        }),
    }
}

impl EncodeProcessDecode {
    /// Node outputs (N, d_out) from normalised node (N, d_node), mesh-edge (Em, d_mesh) and
    /// contact-edge (Ec, d_contact) features. Inputs and weights must share a kind. With
    /// `output_nodes` ((No,) int64) only those nodes are decoded, in that order; `decoder_extra`
    /// ((No, k)) are further decoder inputs of those nodes (the force, with the force at the
    /// decoder).
    pub fn forward(
        &self,
        node: &Tensor,
        mesh_edge: &Tensor,
        contact_edge: &Tensor,
        idx: &EdgeIndex,
        output_nodes: Option<&Tensor>,
        decoder_extra: Option<&Tensor>,
    ) -> Tensor {
        // autograd records only when an input requires the gradient, or grad mode is on and
        // the weights require it; a product with one weight element tells the latter (a view of
        // a weight requires the gradient even under `no_grad`); the in-place inference kernels
        // know nothing of the global latent or of decoder inputs
        let w = &self.encode_node.layers[0].ws;
        let infer = self.encode_global.is_none()
            && decoder_extra.is_none()
            && !node.requires_grad()
            && !mesh_edge.requires_grad()
            && !contact_edge.requires_grad()
            && !(w.narrow(0, 0, 1).narrow(1, 0, 1) * 1.0).requires_grad();
        if !infer {
            let h = self.latents(node, mesh_edge, contact_edge, idx);
            let h = match output_nodes {
                Some(i) => h.index_select(0, i),
                None => h,
            };
            return self.decode(&h, decoder_extra);
        }
        let mut h = self.encode_node.forward_rows(node);
        let mut em = self.encode_mesh_edge.forward_rows(mesh_edge);
        let mut ec = self.encode_contact_edge.forward_rows(contact_edge);
        // offsets of the stored node and mesh-edge latents (see `Mlp::update_edges_in_place`)
        let (mut shift_h, mut shift_m) = (self.zero_shift(), self.zero_shift());
        for s in &self.steps {
            // inference: edges in cache-sized chunks, latents updated in place
            let n = h.size()[0];
            let mesh = &self.mlps[s.mesh_edge];
            let agg_m = mesh.update_edges_in_place(
                &h,
                &mut em,
                idx.mesh_senders,
                idx.mesh_receivers,
                n,
                Shifts {
                    nodes: &shift_h,
                    edges: Some(&shift_m),
                },
            );
            shift_m = mesh.next_shift(&shift_m);
            let agg_c = self.mlps[s.contact_edge].update_edges_in_place(
                &h,
                &mut ec,
                idx.contact_senders,
                idx.contact_receivers,
                n,
                Shifts {
                    nodes: &shift_h,
                    edges: None,
                },
            );
            let node = &self.mlps[s.node];
            node.update_nodes_in_place(&mut h, &agg_m, Some(&agg_c), &shift_h);
            shift_h = node.next_shift(&shift_h);
        }
        match output_nodes {
            Some(i) => self
                .decoder
                .forward_rows_shifted(&h.index_select(0, i), &shift_h),
            None => self.decoder.forward_rows_shifted(&h, &shift_h),
        }
    }

    /// Node latents (N, latent) after the processor, on the autograd path (with the global
    /// latent where the network has one): what [`EncodeProcessDecode::decode`] reads.
    pub fn latents(
        &self,
        node: &Tensor,
        mesh_edge: &Tensor,
        contact_edge: &Tensor,
        idx: &EdgeIndex,
    ) -> Tensor {
        let mut h = self.encode_node.forward(node);
        let mut em = self.encode_mesh_edge.forward(mesh_edge);
        let mut ec = self.encode_contact_edge.forward(contact_edge);
        // the global latent, its graph index and the object/gripper node weights of its means
        let mut global = self.encode_global.as_ref().map(|enc| {
            let gi = idx
                .graphs
                .as_ref()
                .expect("a network with the global block needs the graph index");
            let grip = gi.is_gripper.to_kind(node.kind());
            let obj = grip.ones_like() - &grip;
            let mean = |x: &Tensor, graph: &Tensor, w: Option<&Tensor>| {
                graph_mean(x, graph, w, gi.n_graphs)
            };
            let mut parts = vec![
                mean(node, gi.node_graph, Some(&obj)),
                mean(node, gi.node_graph, Some(&grip)),
                mean(
                    mesh_edge,
                    &gi.node_graph.index_select(0, idx.mesh_receivers),
                    None,
                ),
                mean(
                    contact_edge,
                    &gi.node_graph.index_select(0, idx.contact_receivers),
                    None,
                ),
            ];
            if let Some(d) = gi.descriptors {
                parts.push(d.shallow_clone());
            }
            let x = Tensor::cat(&parts, 1);
            (enc.forward(&x), gi, obj, grip)
        });
        let last = self.steps.len().saturating_sub(1);
        for (k, s) in self.steps.iter().enumerate() {
            let dm =
                self.mlps[s.mesh_edge].forward_edges(&h, &em, idx.mesh_senders, idx.mesh_receivers);
            let dc = self.mlps[s.contact_edge].forward_edges(
                &h,
                &ec,
                idx.contact_senders,
                idx.contact_receivers,
            );
            let mut agg_m = h.zeros_like();
            let _ = agg_m.index_add_(0, idx.mesh_receivers, &dm);
            let mut agg_c = h.zeros_like();
            let _ = agg_c.index_add_(0, idx.contact_receivers, &dc);
            let mut inputs = vec![h.shallow_clone(), agg_m, agg_c];
            if let Some((u, gi, _, _)) = &global {
                inputs.push(u.index_select(0, gi.node_graph));
            }
            let dh = self.mlps[s.node].forward(&Tensor::cat(&inputs, 1));
            // out of place: tch's `+=` is in place, which autograd cannot differentiate
            // through tensors it saved for the backward pass
            #[allow(clippy::assign_op_pattern)]
            {
                h = h + dh;
                em = em + dm;
                ec = ec + dc;
            }
            // no update after the last block: nothing reads it
            if let (true, Some((u, gi, obj, grip)), Some(m)) = (k < last, &mut global, s.global) {
                let x = Tensor::cat(
                    &[
                        u.shallow_clone(),
                        graph_mean(&h, gi.node_graph, Some(obj), gi.n_graphs),
                        graph_mean(&h, gi.node_graph, Some(grip), gi.n_graphs),
                    ],
                    1,
                );
                *u = &*u + self.mlps[m].forward(&x);
            }
        }
        h
    }

    /// Decoder outputs (n, d_out) of node latents `h` ((n, latent)) with further inputs
    /// `extra` ((n, k), the force with the force at the decoder).
    pub fn decode(&self, h: &Tensor, extra: Option<&Tensor>) -> Tensor {
        match extra {
            Some(e) => self
                .decoder
                .forward(&Tensor::cat(&[h, &e.to_kind(h.kind())], 1)),
            None => self.decoder.forward(h),
        }
    }

    /// The offset of the encoder's latents (none): float32 zeros (latent,).
    fn zero_shift(&self) -> Tensor {
        let w = &self.decoder.layers[0].ws;
        Tensor::zeros([w.size()[1]], (Kind::Float, w.device()))
    }

    /// Floating-point operations of one forward pass (multiply-adds count 2), for benchmarks.
    pub fn forward_flops(&self, n_nodes: i64, n_mesh: i64, n_contact: i64) -> f64 {
        fn lin(m: &Mlp) -> f64 {
            m.layers
                .iter()
                .map(|l| {
                    let s = l.ws.size();
                    2.0 * (s[0] * s[1]) as f64
                })
                .sum()
        }
        let (n, em, ec) = (n_nodes as f64, n_mesh as f64, n_contact as f64);
        let mut f = n * lin(&self.encode_node)
            + em * lin(&self.encode_mesh_edge)
            + ec * lin(&self.encode_contact_edge);
        for s in &self.steps {
            f += em * lin(&self.mlps[s.mesh_edge])
                + ec * lin(&self.mlps[s.contact_edge])
                + n * lin(&self.mlps[s.node]);
        }
        f + n * lin(&self.decoder)
    }
}

/// Latents of an object's graph alone (its nodes and mesh edges, no gripper and no contact
/// edges) after the encoder (index 0) and after each block k (index k): what a grasp does not
/// change. A block moves information one edge, so after block k an object node more than k
/// edges from every gripper node has exactly these latents in any grasp's graph, and so has an
/// object edge into such a node (see [`EncodeProcessDecode::forward_reusing`]).
#[derive(Debug)]
pub struct ObjectLatents {
    /// (No, latent) per level, object vertex order, as [`Mlp::update_nodes_in_place`] stores
    /// them (offset by the level's node shift).
    pub nodes: Vec<Tensor>,
    /// (Eo, latent) per level, in the order of the object's directed mesh edges, as
    /// [`Mlp::update_edges_in_place`] stores them (offset by the level's shift).
    pub edges: Vec<Tensor>,
}

/// How the graphs of one pass (samples of one object) are laid out to reuse the object's
/// [`ObjectLatents`] (built by `crate::reuse::plan`). Object rows of all samples are sorted by their distance in edges from the gripper
/// and gripper rows by their distance from the object, so the nodes a block must update are two
/// prefixes of the rows; edges are sorted by the distance of their receiver, so the edges a block
/// must update are two prefixes of the edges. Node rows are `[object rows; gripper rows]`.
#[derive(Debug)]
pub struct ReusePlan {
    /// (K·No,) object vertex of each object row, for K samples.
    pub object_rows: Tensor,
    /// (K·No,) object row of each sample's vertex, sample by sample (the inverse of
    /// `object_rows`).
    pub row_of_vertex: Tensor,
    /// Object rows within k edges of the gripper, k = 0..=L+1.
    pub object_within: Vec<i64>,
    /// (K·Eo,) index into [`ObjectLatents::edges`] of each object edge, edges sorted by
    /// receiver.
    pub object_edges: Tensor,
    /// (K·Eo,) object rows.
    pub object_senders: Tensor,
    /// (K·Eo,) object rows.
    pub object_receivers: Tensor,
    /// Object edges whose receiver is within k edges of the gripper, k = 0..=L+1.
    pub object_edges_within: Vec<i64>,
    /// Gripper rows within k edges of the object, k = 0..=L (rows farther than L are left out).
    pub gripper_within: Vec<i64>,
    /// (Eg,) gripper rows (0-based within the gripper rows).
    pub gripper_senders: Tensor,
    /// (Eg,) gripper rows.
    pub gripper_receivers: Tensor,
    /// Gripper edges whose receiver is within k edges of the object, k = 0..=L.
    pub gripper_edges_within: Vec<i64>,
    /// (Ec,) rows of `[object rows within 1 edge; gripper rows within 1 edge]` (the nodes
    /// contact edges join: the first `object_within[1]` object rows and the first
    /// `gripper_within[1]` gripper rows).
    pub contact_senders: Tensor,
    /// (Ec,) rows, as `contact_senders`.
    pub contact_receivers: Tensor,
}

impl EncodeProcessDecode {
    /// The latents of an object's graph alone from its normalised node (No, d_node) and mesh
    /// edge (Eo, d_mesh) features; inference only (no autograd).
    pub fn object_latents(
        &self,
        node: &Tensor,
        mesh_edge: &Tensor,
        senders: &Tensor,
        receivers: &Tensor,
    ) -> ObjectLatents {
        let mut h = self.encode_node.forward_rows(node);
        let mut e = self.encode_mesh_edge.forward_rows(mesh_edge);
        let mut out = ObjectLatents {
            nodes: vec![h.copy()],
            edges: vec![e.copy()],
        };
        let (mut shift_h, mut shift) = (self.zero_shift(), self.zero_shift());
        for s in &self.steps {
            let mesh = &self.mlps[s.mesh_edge];
            let n = h.size()[0];
            let agg_m = mesh.update_edges_in_place(
                &h,
                &mut e,
                senders,
                receivers,
                n,
                Shifts {
                    nodes: &shift_h,
                    edges: Some(&shift),
                },
            );
            shift = mesh.next_shift(&shift);
            // no contact edges: their sum is zero, as for every node without one in a grasp
            let node = &self.mlps[s.node];
            node.update_nodes_in_place(&mut h, &agg_m, None, &shift_h);
            shift_h = node.next_shift(&shift_h);
            out.nodes.push(h.copy());
            out.edges.push(e.copy());
        }
        out
    }

    /// Normalised outputs (K·No, d_out), sample by sample in object vertex order, of the graphs
    /// laid out by `plan`, from the object's latents `lat` and the normalised features of the gripper nodes
    /// (Ng, d_node), gripper mesh edges (Eg, d_mesh) and contact edges (Ec, d_contact), each in
    /// the plan's order; inference only.
    ///
    /// Block k (1-based, of L) updates only what can reach an output and what the grasp can
    /// have changed: object nodes within k edges of the gripper and gripper nodes within L − k
    /// edges of the object, with the edges into them. Every other object latent it reads is
    /// taken from `lat` at level k − 1. The result is the full graphs' up to floating-point
    /// rounding (the same function on the same values; contact edges are computed over their
    /// own rows), at a fraction of the cost when the contact patch is small.
    pub fn forward_reusing(
        &self,
        lat: &ObjectLatents,
        plan: &ReusePlan,
        gripper_node: &Tensor,
        gripper_edge: &Tensor,
        contact_edge: &Tensor,
    ) -> Tensor {
        assert!(
            self.encode_global.is_none(),
            "a network with the global block cannot reuse the object's latents"
        );
        let blocks = self.steps.len();
        let no = plan.object_rows.size()[0];
        let ng = gripper_node.size()[0];
        let h0 = lat.nodes[0].index_select(0, &plan.object_rows);
        let h = if ng > 0 {
            Tensor::cat(&[h0, self.encode_node.forward_rows(gripper_node)], 0)
        } else {
            h0
        };
        let h_obj = h.narrow(0, 0, no);
        let h_grip = h.narrow(0, no, ng);
        let e_obj = Tensor::zeros(
            [plan.object_edges.size()[0], lat.edges[0].size()[1]],
            (lat.edges[0].kind(), lat.edges[0].device()),
        );
        let e_grip = self.encode_mesh_edge.forward_rows(gripper_edge);
        let mut e_con = self.encode_contact_edge.forward_rows(contact_edge);
        let n_contact = e_con.size()[0];
        let (d, opts) = (h.size()[1], (h.kind(), h.device()));
        // object rows [lo, hi) take level `level` of the object's latents
        let refresh_nodes = |level: usize, lo: i64, hi: i64| {
            if hi > lo {
                let src =
                    lat.nodes[level].index_select(0, &plan.object_rows.narrow(0, lo, hi - lo));
                h_obj.narrow(0, lo, hi - lo).copy_(&src);
            }
        };
        // offsets of the stored mesh-edge (object and gripper) and contact-edge latents (see
        // `Mlp::update_edges_in_place`)
        let (mut shift_m, mut shift_c) = (self.zero_shift(), self.zero_shift());
        // and of the node latents
        let mut shift_h = self.zero_shift();
        for (k, s) in self.steps.iter().enumerate() {
            let b = k + 1;
            let ow = |i: usize| plan.object_within[i.min(blocks + 1)];
            // object nodes first reached now or next (read as senders) and edges into nodes
            // first reached now hold the object's own values of the previous level
            refresh_nodes(b - 1, ow(b - 1), ow(b + 1));
            let (lo, hi) = (plan.object_edges_within[b - 1], plan.object_edges_within[b]);
            if hi > lo {
                let src =
                    lat.edges[b - 1].index_select(0, &plan.object_edges.narrow(0, lo, hi - lo));
                e_obj.narrow(0, lo, hi - lo).copy_(&src);
            }
            let mesh = &self.mlps[s.mesh_edge];
            // the first `n_e` edges of `e` (in place), between the first `rows` rows of `h`;
            // returns their sums over the first `n_recv` rows (every receiver among them)
            let update_prefix = |h: &Tensor,
                                 rows: i64,
                                 e: &Tensor,
                                 send: &Tensor,
                                 recv: &Tensor,
                                 n_e: i64,
                                 n_recv: i64| {
                if n_e == 0 {
                    return Tensor::zeros([n_recv, d], opts);
                }
                mesh.update_edges_in_place(
                    &h.narrow(0, 0, rows),
                    &mut e.narrow(0, 0, n_e),
                    &send.narrow(0, 0, n_e),
                    &recv.narrow(0, 0, n_e),
                    n_recv,
                    Shifts {
                        nodes: &shift_h,
                        edges: Some(&shift_m),
                    },
                )
            };
            // object mesh edges into reached nodes; their senders are reached next block at most
            let (a_n, a_s, n_e) = (ow(b), ow(b + 1), plan.object_edges_within[b]);
            let agg_o = update_prefix(
                &h_obj,
                a_s,
                &e_obj,
                &plan.object_senders,
                &plan.object_receivers,
                n_e,
                a_n,
            );
            // gripper mesh edges into nodes that still reach the object
            let gi = blocks - b;
            let (g_n, g_s, n_ge) = (
                plan.gripper_within[gi],
                plan.gripper_within[gi + 1],
                plan.gripper_edges_within[gi],
            );
            let agg_g = update_prefix(
                &h_grip,
                g_s,
                &e_grip,
                &plan.gripper_senders,
                &plan.gripper_receivers,
                n_ge,
                g_n,
            );
            // contact edges, between the object and gripper rows 1 edge apart
            let (c_o, c_g) = (ow(1), plan.gripper_within[1.min(blocks)]);
            let agg_c = (n_contact > 0).then(|| {
                let contact = &self.mlps[s.contact_edge];
                let hc = Tensor::cat(&[h_obj.narrow(0, 0, c_o), h_grip.narrow(0, 0, c_g)], 0);
                let agg = contact.update_edges_in_place(
                    &hc,
                    &mut e_con,
                    &plan.contact_senders,
                    &plan.contact_receivers,
                    c_o + c_g,
                    Shifts {
                        nodes: &shift_h,
                        edges: Some(&shift_c),
                    },
                );
                shift_c = contact.next_shift(&shift_c);
                agg
            });
            shift_m = mesh.next_shift(&shift_m);
            let node = &self.mlps[s.node];
            if a_n > 0 {
                let c = agg_c.as_ref().map(|a| a.narrow(0, 0, c_o.min(a_n)));
                node.update_nodes_in_place(
                    &mut h_obj.narrow(0, 0, a_n),
                    &agg_o,
                    c.as_ref(),
                    &shift_h,
                );
            }
            if g_n > 0 {
                let c = agg_c.as_ref().map(|a| a.narrow(0, c_o, c_g.min(g_n)));
                node.update_nodes_in_place(
                    &mut h_grip.narrow(0, 0, g_n),
                    &agg_g,
                    c.as_ref(),
                    &shift_h,
                );
            }
            shift_h = node.next_shift(&shift_h);
        }
        // object nodes the grasp never reached keep the object's own final latents
        refresh_nodes(blocks, plan.object_within[blocks], no);
        self.decoder
            .forward_rows_shifted(&h_obj, &shift_h)
            .index_select(0, &plan.row_of_vertex)
    }
}

/// The kind of the network's weights (float32, or bfloat16 after conversion).
pub fn weight_kind(net: &EncodeProcessDecode) -> Kind {
    net.decoder.layers[0].ws.kind()
}
