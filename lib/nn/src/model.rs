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

/// An MLP: `hidden_layers` Linear + ReLU layers of width `hidden`, a final Linear, then an
/// optional LayerNorm.
#[derive(Debug)]
pub struct Mlp {
    pub layers: Vec<nn::Linear>,
    pub layer_norm: Option<nn::LayerNorm>,
}

/// Builds an MLP under `p` (`p.linear_0`, …, `p.layer_norm`).
pub fn mlp(p: nn::Path, d_in: i64, hidden: i64, hidden_layers: i64, d_out: i64, layer_norm: bool) -> Mlp {
    let mut layers = Vec::new();
    let mut d = d_in;
    for i in 0..hidden_layers {
        layers.push(nn::linear(&p / format!("linear_{i}"), d, hidden, Default::default()));
        d = hidden;
    }
    layers.push(nn::linear(&p / format!("linear_{hidden_layers}"), d, d_out, Default::default()));
    let layer_norm = layer_norm.then(|| nn::layer_norm(&p / "layer_norm", vec![d_out], Default::default()));
    Mlp { layers, layer_norm }
}

impl Mlp {
    /// Applies every layer after the first to the first layer's pre-activation `z`.
    fn rest(&self, mut z: Tensor) -> Tensor {
        for l in &self.layers[1..] {
            z = l.forward(&z.relu());
        }
        match &self.layer_norm {
            Some(ln) => ln.forward(&z),
            None => z,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.rest(self.layers[0].forward(x))
    }

    /// The MLP of `[h[senders], h[receivers], e]` ((E, 2·latent + d_e)) without building the
    /// concatenation: the first layer's weight is split into its sender, receiver and edge
    /// column blocks (when there are fewer edges than nodes, the concatenation is cheaper and used).
    pub fn forward_edges(&self, h: &Tensor, e: &Tensor, senders: &Tensor, receivers: &Tensor) -> Tensor {
        if e.size()[0] < h.size()[0] {
            // fewer edges than nodes (contact edges): gathering first is cheaper
            let x = Tensor::cat(&[h.index_select(0, senders), h.index_select(0, receivers), e.shallow_clone()], 1);
            return self.forward(&x);
        }
        let l0 = &self.layers[0];
        let d = h.size()[1];
        let w = &l0.ws;
        let ws = w.narrow(1, 0, d);
        let wr = w.narrow(1, d, d);
        let we = w.narrow(1, 2 * d, w.size()[1] - 2 * d);
        let hs = h.matmul(&ws.tr()).index_select(0, senders);
        let hr = h.matmul(&wr.tr()).index_select(0, receivers);
        let mut z = e.matmul(&we.tr()) + hs + hr;
        if let Some(b) = &l0.bs {
            z += b;
        }
        self.rest(z)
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
pub fn encode_process_decode(p: nn::Path, cfg: &ModelConfig, d_node: i64, d_mesh: i64, d_contact: i64) -> EncodeProcessDecode {
    let (l, hl, ln) = (cfg.latent, cfg.mlp_hidden_layers, cfg.layer_norm);
    let enc = &p / "encoder";
    let proc = &p / "processor";
    let mut mlps = Vec::new();
    let mut steps = Vec::new();
    let n_blocks = if cfg.shared_blocks { cfg.blocks.min(1) } else { cfg.blocks };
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
        steps.push(Step { mesh_edge, contact_edge, node: mlps.len() - 1 });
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
    pub fn forward(&self, node: &Tensor, mesh_edge: &Tensor, contact_edge: &Tensor, idx: &EdgeIndex, output_nodes: Option<&Tensor>) -> Tensor {
        let mut h = self.encode_node.forward(node);
        let mut em = self.encode_mesh_edge.forward(mesh_edge);
        let mut ec = self.encode_contact_edge.forward(contact_edge);
        for s in &self.steps {
            let dm = self.mlps[s.mesh_edge].forward_edges(&h, &em, idx.mesh_senders, idx.mesh_receivers);
            let dc = self.mlps[s.contact_edge].forward_edges(&h, &ec, idx.contact_senders, idx.contact_receivers);
            let zeros = h.zeros_like();
            let agg_m = zeros.index_add(0, idx.mesh_receivers, &dm);
            let agg_c = zeros.index_add(0, idx.contact_receivers, &dc);
            let dh = self.mlps[s.node].forward(&Tensor::cat(&[&h, &agg_m, &agg_c], 1));
            h = h + dh;
            em = em + dm;
            ec = ec + dc;
        }
        match output_nodes {
            Some(i) => self.decoder.forward(&h.index_select(0, i)),
            None => self.decoder.forward(&h),
        }
    }

    /// Floating-point operations of one forward pass (multiply-adds count 2), for benchmarks.
    pub fn forward_flops(&self, n_nodes: i64, n_mesh: i64, n_contact: i64) -> f64 {
        fn lin(m: &Mlp) -> f64 {
            m.layers.iter().map(|l| {
                let s = l.ws.size();
                2.0 * (s[0] * s[1]) as f64
            }).sum()
        }
        let (n, em, ec) = (n_nodes as f64, n_mesh as f64, n_contact as f64);
        let mut f = n * lin(&self.encode_node) + em * lin(&self.encode_mesh_edge) + ec * lin(&self.encode_contact_edge);
        for s in &self.steps {
            f += em * lin(&self.mlps[s.mesh_edge]) + ec * lin(&self.mlps[s.contact_edge]) + n * lin(&self.mlps[s.node]);
        }
        f + n * lin(&self.decoder)
    }
}

/// The kind of the network's weights (float32, or bfloat16 after conversion).
pub fn weight_kind(net: &EncodeProcessDecode) -> Kind {
    net.decoder.layers[0].ws.kind()
}
