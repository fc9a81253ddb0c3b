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

use tch::{Kind, Tensor, nn, nn::Module};

use crate::config::ModelConfig;

/// Edges per chunk in [`Mlp::update_edges_in_place`]: 4096 × 128 latents are 1–2 MB.
pub const EDGE_CHUNK: i64 = 4096;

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

    /// Inference without autograd: `e += MLP([h_s, h_r, e])` and `agg[r] += Δe`, over chunks of
    /// [`EDGE_CHUNK`] edges so each chunk's activations stay in cache.
    pub fn update_edges_in_place(
        &self,
        h: &Tensor,
        e: &mut Tensor,
        senders: &Tensor,
        receivers: &Tensor,
        agg: &mut Tensor,
    ) {
        let n_edges = e.size()[0];
        if n_edges < h.size()[0] {
            let mut d = self.forward_edges(h, e, senders, receivers);
            let _ = agg.index_add_(0, receivers, &d);
            d += &*e;
            *e = d;
            return;
        }
        let l0 = &self.layers[0];
        let d = h.size()[1];
        let w = &l0.ws;
        let we = w.narrow(1, 2 * d, w.size()[1] - 2 * d).tr();
        let ps = match &l0.bs {
            Some(b) => b.addmm(h, &w.narrow(1, 0, d).tr()),
            None => h.matmul(&w.narrow(1, 0, d).tr()),
        };
        let pr = h.matmul(&w.narrow(1, d, d).tr());
        let mut start = 0;
        while start < n_edges {
            let len = EDGE_CHUNK.min(n_edges - start);
            let (s, r) = (
                senders.narrow(0, start, len),
                receivers.narrow(0, start, len),
            );
            let mut ec = e.narrow(0, start, len);
            let mut z = ps.index_select(0, &s);
            z += pr.index_select(0, &r);
            let _ = z.addmm_(&ec, &we);
            let delta = self.rest(z);
            let _ = agg.index_add_(0, &r, &delta);
            ec += delta;
            start += len;
        }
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
}

/// Encoder, processor and decoder.
#[derive(Debug)]
pub struct EncodeProcessDecode {
    pub encode_node: Mlp,
    pub encode_mesh_edge: Mlp,
    pub encode_contact_edge: Mlp,
    mlps: Vec<Mlp>,
    steps: Vec<Step>,
    pub decoder: Mlp,
}

/// Edge sets of one graph (or a union), by index.
#[derive(Debug)]
pub struct EdgeIndex<'a> {
    pub mesh_senders: &'a Tensor,
    pub mesh_receivers: &'a Tensor,
    pub contact_senders: &'a Tensor,
    pub contact_receivers: &'a Tensor,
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
        mlps.push(mlp(&b / "node", 3 * l, l, hl, l, ln));
        steps.push(Step {
            mesh_edge,
            contact_edge,
            node: mlps.len() - 1,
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
        mlps,
        steps,
        decoder: mlp(&p / "decoder", l, l, hl, cfg.outputs(), false),
    }
}

impl EncodeProcessDecode {
    /// Node outputs (N, d_out) from normalised node (N, d_node), mesh-edge (Em, d_mesh) and
    /// contact-edge (Ec, d_contact) features. Inputs and weights must share a kind. With
    /// `output_nodes` ((No,) int64) only those nodes are decoded, in that order.
    pub fn forward(
        &self,
        node: &Tensor,
        mesh_edge: &Tensor,
        contact_edge: &Tensor,
        idx: &EdgeIndex,
        output_nodes: Option<&Tensor>,
    ) -> Tensor {
        let mut h = self.encode_node.forward(node);
        let mut em = self.encode_mesh_edge.forward(mesh_edge);
        let mut ec = self.encode_contact_edge.forward(contact_edge);
        if !h.requires_grad() {
            for s in &self.steps {
                // inference: edges in cache-sized chunks, latents updated in place
                let mut agg_m = h.zeros_like();
                self.mlps[s.mesh_edge].update_edges_in_place(
                    &h,
                    &mut em,
                    idx.mesh_senders,
                    idx.mesh_receivers,
                    &mut agg_m,
                );
                let mut agg_c = h.zeros_like();
                self.mlps[s.contact_edge].update_edges_in_place(
                    &h,
                    &mut ec,
                    idx.contact_senders,
                    idx.contact_receivers,
                    &mut agg_c,
                );
                let dh = self.mlps[s.node].forward(&Tensor::cat(&[&h, &agg_m, &agg_c], 1));
                h += dh;
            }
        } else {
            for s in &self.steps {
                let dm = self.mlps[s.mesh_edge].forward_edges(
                    &h,
                    &em,
                    idx.mesh_senders,
                    idx.mesh_receivers,
                );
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
                let dh = self.mlps[s.node].forward(&Tensor::cat(&[&h, &agg_m, &agg_c], 1));
                // out of place: tch's `+=` is in place, which autograd cannot differentiate
                // through tensors it saved for the backward pass
                #[allow(clippy::assign_op_pattern)]
                {
                    h = h + dh;
                    em = em + dm;
                    ec = ec + dc;
                }
            }
        }
        match output_nodes {
            Some(i) => self.decoder.forward(&h.index_select(0, i)),
            None => self.decoder.forward(&h),
        }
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

/// The kind of the network's weights (float32, or bfloat16 after conversion).
pub fn weight_kind(net: &EncodeProcessDecode) -> Kind {
    net.decoder.layers[0].ws.kind()
}
