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
//! ([`Mlp::update_edges_in_place`], [`Mlp::update_nodes_in_place`]).

use tch::{Device, Kind, Tensor, nn, nn::Module};

use crate::config::ModelConfig;

/// Edges per chunk in [`Mlp::update_edges_in_place`]: 4096 × 128 latents are 1–2 MB.
pub const EDGE_CHUNK: i64 = 4096;

/// Row granularity of [`row_pieces`].
const ROW_STEP: i64 = 64;

/// `n` rows as consecutive pieces `(start, len, padded)`: [`EDGE_CHUNK`]s, then the rest as
/// one piece of a multiple of 64 rows and a tail of fewer than 64, to be computed as `padded`
/// rows (`len` rounded up to a multiple of 64) whose extra rows are discarded. oneDNN builds
/// one bfloat16 matmul kernel per row count and caches about a thousand; row counts that change
/// from grasp to grasp would build new kernels all the time, each costing several times the
/// product itself, so only 65 row counts are ever used. Only the tail needs padding (a copy),
/// so at most 63 rows per call take the slower padded path.
pub fn row_pieces(n: i64) -> Vec<(i64, i64, i64)> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < n {
        let rest = n - start;
        let len = if rest >= EDGE_CHUNK {
            EDGE_CHUNK
        } else if rest >= ROW_STEP {
            rest / ROW_STEP * ROW_STEP
        } else {
            rest
        };
        out.push((start, len, (len + ROW_STEP - 1) / ROW_STEP * ROW_STEP));
        start += len;
    }
    out
}

/// `x` with `padded − rows` zero rows appended.
fn pad_rows(x: &Tensor, padded: i64) -> Tensor {
    let n = x.size()[0];
    if padded == n {
        return x.shallow_clone();
    }
    let mut shape = x.size();
    shape[0] = padded - n;
    Tensor::cat(
        &[
            x.shallow_clone(),
            Tensor::zeros(shape, (x.kind(), x.device())),
        ],
        0,
    )
}

/// `f` over the [`row_pieces`] of `x`'s rows, each padded, the padding dropped.
fn by_pieces(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> Tensor {
    let pieces = row_pieces(x.size()[0]);
    let out: Vec<Tensor> = pieces
        .iter()
        .map(|&(start, len, padded)| {
            f(&pad_rows(&x.narrow(0, start, len), padded)).narrow(0, 0, len)
        })
        .collect();
    if out.len() == 1 {
        return out.into_iter().next().expect("one piece");
    }
    Tensor::cat(&out, 0)
}

/// Offsets (float32, (latent,)) of stored node and edge latents from the network's, for
/// [`Mlp::update_edges_in_place`].
#[derive(Debug, Clone, Copy)]
pub struct Shifts<'a> {
    pub nodes: &'a Tensor,
    /// `None`: the edge latents are stored as they are and the update adds its residual.
    pub edges: Option<&'a Tensor>,
}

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

    /// [`Mlp::rest`] for inference.
    fn rest_infer(&self, z: Tensor) -> Tensor {
        let z = self.through(z, self.layers.len());
        match &self.layer_norm {
            Some(ln) => ln.forward(&z),
            None => z,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.rest(linear(&self.layers[0], x))
    }

    /// [`Mlp::forward`] for inference, over the [`row_pieces`] of `x` (the same rows, computed
    /// in pieces of a few fixed row counts).
    pub fn forward_rows(&self, x: &Tensor) -> Tensor {
        if x.size()[0] == 0 {
            return self.forward(x);
        }
        by_pieces(x, |p| self.rest_infer(linear(&self.layers[0], p)))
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

    /// Inference over the [`row_pieces`] of `x`, stored as the input minus `shift` (float32,
    /// (d_in,)): the first layer's bias becomes `b + W shift`.
    pub fn forward_rows_shifted(&self, x: &Tensor, shift: &Tensor) -> Tensor {
        let l0 = &self.layers[0];
        let b0 = shifted_bias(l0, shift, 0);
        if x.size()[0] == 0 {
            return self.forward(x);
        }
        by_pieces(x, |p| self.rest_infer(b0.addmm(p, &l0.ws.tr())))
    }

    /// Inference: the node update `x += MLP([x, a, c])` in place, `x` (n, d) being stored as
    /// the network's latents minus `shift` (float32, (d,)), `a` (n, d) the mesh-edge sums and
    /// `c` the contact-edge sums of the first rows of `x` (zero for the rest). The first layer
    /// is applied as `W_x x + W_a a + W_c c + b + W_x shift`, without building the
    /// concatenation. Where the MLP [`folds_bias`](Mlp::folds_bias), the last layer adds into
    /// `x` in place and its bias goes into the shift ([`Mlp::next_shift`]), as for edges in
    /// [`Mlp::update_edges_in_place`].
    pub fn update_nodes_in_place(
        &self,
        x: &mut Tensor,
        a: &Tensor,
        c: Option<&Tensor>,
        shift: &Tensor,
    ) {
        let n = x.size()[0];
        if n == 0 {
            return;
        }
        let l0 = &self.layers[0];
        let d = x.size()[1];
        let w = &l0.ws;
        let (wx, wa) = (w.narrow(1, 0, d).tr(), w.narrow(1, d, d).tr());
        let wc = w.narrow(1, 2 * d, w.size()[1] - 2 * d).tr();
        let b0 = shifted_bias(l0, shift, 0);
        let n_c = c.map_or(0, |c| c.size()[0]);
        for (start, len, padded) in row_pieces(n) {
            let mut xc = x.narrow(0, start, len);
            let mut z = b0.addmm(&pad_rows(&xc, padded), &wx);
            let _ = z.addmm_(&pad_rows(&a.narrow(0, start, len), padded), &wa);
            if let Some(c) = c
                && start < n_c
            {
                let m = len.min(n_c - start);
                let _ = z.addmm_(&pad_rows(&c.narrow(0, start, m), padded), &wc);
            }
            if self.folds_bias() {
                let _ = self.add_last_unbiased(z, &mut xc, len, padded);
            } else {
                xc += self.rest_infer(z).narrow(0, 0, len);
            }
        }
    }

    /// The folded tail of an update: from the first layer's pre-activation `z` (`padded`
    /// rows), the last hidden activations `hid`, and `target += hid W_last` in place over the
    /// first `len` rows, without the last bias (it goes into the shift). Returns `hid`.
    fn add_last_unbiased(&self, z: Tensor, target: &mut Tensor, len: i64, padded: i64) -> Tensor {
        let mut hid = self.through(z, self.layers.len() - 1);
        relu_in_place(&mut hid);
        let w_last = self.layers.last().expect("an MLP has a layer").ws.tr();
        if len == padded {
            let _ = target.addmm_(&hid, &w_last);
        } else {
            // a product of `padded` rows (see `row_pieces`), not `len`
            *target += hid.matmul(&w_last).narrow(0, 0, len);
        }
        hid
    }

    /// Whether [`Mlp::update_edges_in_place`] and [`Mlp::update_nodes_in_place`] leave this
    /// MLP's last bias out of the latents they store: without LayerNorm and with a hidden layer.
    pub fn folds_bias(&self) -> bool {
        self.layer_norm.is_none() && self.layers.len() > 1
    }

    /// The offset (float32, (latent,)) of stored latents from the network's after this MLP's
    /// [`Mlp::update_nodes_in_place`] or [`Mlp::update_edges_in_place`] (with an edge shift),
    /// from the offset `shift` before it.
    pub fn next_shift(&self, shift: &Tensor) -> Tensor {
        match self.layers.last().and_then(|l| l.bs.as_ref()) {
            Some(b) if self.folds_bias() => shift + b.to_kind(Kind::Float),
            _ => shift.shallow_clone(),
        }
    }

    /// Inference without autograd: `e += MLP([h_s, h_r, e])`, returning `Σ Δe` per receiver
    /// row ((n_recv, d_out); every receiver must be below `n_recv`), over [`row_pieces`] of the
    /// edges, so each piece's activations stay in cache. `e` may be a view into a larger latent
    /// table. With fewer edges than nodes, the first layer is applied to the concatenation
    /// instead of per node.
    ///
    /// Node latents `h` are stored as the network's minus `shifts.nodes` (see
    /// [`Mlp::update_nodes_in_place`]). With `shifts.edges = None`, `e` holds the network's
    /// latents. With `Some(shift)`, `e` holds the network's latents minus `shift`, which
    /// starts at zero after the encoder and becomes [`Mlp::next_shift`] after each update (one
    /// shift per edge set and level, so every edge of a set must take the same path). Where the
    /// MLP [`folds_bias`](Mlp::folds_bias), its last layer then adds into `e` in place
    /// (`e += hid W`, the residual inside the product) and its bias goes into the shift, which
    /// the next update's first layer takes into its bias (`b + W_e shift`): no pass over the
    /// edge latents for the residual or the bias. The sums are then taken over the last hidden
    /// layer's activations, `Σ Δe = (Σ hid) W + deg·b` per receiver: a pass over the receivers
    /// instead of the edges.
    pub fn update_edges_in_place(
        &self,
        h: &Tensor,
        e: &mut Tensor,
        senders: &Tensor,
        receivers: &Tensor,
        n_recv: i64,
        shifts: Shifts,
    ) -> Tensor {
        let (shift, node_shift) = (shifts.edges, shifts.nodes);
        let n_edges = e.size()[0];
        let per_node = n_edges >= h.size()[0];
        let sorted = n_edges > 1
            && receivers
                .narrow(0, 1, n_edges - 1)
                .ge_tensor(&receivers.narrow(0, 0, n_edges - 1))
                .all()
                .int64_value(&[])
                != 0;
        let l0 = &self.layers[0];
        let d = h.size()[1];
        let w = &l0.ws;
        let kind = w.kind();
        let we = w.narrow(1, 2 * d, w.size()[1] - 2 * d);
        // the first layer's bias for the stored latents: b + (W_s + W_r) node_shift + W_e shift
        // (each edge reads one sender and one receiver row)
        let b0 = {
            let wf = w.to_kind(Kind::Float);
            let mut s = (wf.narrow(1, 0, d) + wf.narrow(1, d, d)).mv(node_shift);
            if let Some(shift) = shift {
                s += wf.narrow(1, 2 * d, w.size()[1] - 2 * d).mv(shift);
            }
            match &l0.bs {
                Some(b) => b.to_kind(Kind::Float) + s,
                None => s,
            }
            .to_kind(kind)
        };
        // per node, [W_s h + b0, W_r h] as one product, read as a (2N, d_out) table whose rows
        // 2i and 2i + 1 are node i's sender and receiver terms; each edge's sum of its two rows
        // is one `embedding_bag` (a fused gather-and-add) over the indices [2s, 2r + 1]
        let projections = per_node.then(|| {
            let d_out = w.size()[0];
            let w2 = Tensor::cat(&[w.narrow(1, 0, d).tr(), w.narrow(1, d, d).tr()], 1);
            let b2 = Tensor::cat(&[b0.shallow_clone(), b0.zeros_like()], 0);
            let table = product_rows(h, &w2, Some(&b2)).view([-1, d_out]);
            let bags = Tensor::stack(&[senders * 2, receivers * 2 + 1], 1).view([-1]);
            (table, bags)
        });
        let last = self.layers.last().expect("an MLP has a layer");
        let w_last = last.ws.tr();
        let opts = (kind, h.device());
        // folded: sums of the last hidden activations, rows padded to a multiple of ROW_STEP so
        // the product below runs on fixed row counts; else the sums of Δe
        let n_pad = (n_recv + ROW_STEP - 1) / ROW_STEP * ROW_STEP;
        let mut agg_hidden = (shift.is_some() && self.folds_bias())
            .then(|| Tensor::zeros([n_pad, last.ws.size()[1]], opts));
        let mut agg = match agg_hidden {
            Some(_) => None,
            None => Some(Tensor::zeros([n_recv, w.size()[0]], opts)),
        };
        for (start, len, padded) in row_pieces(n_edges) {
            let (s, r) = (
                senders.narrow(0, start, len),
                receivers.narrow(0, start, len),
            );
            let mut ec = e.narrow(0, start, len);
            // padding edges run from node 0 to node 0; their results are dropped
            let ep = pad_rows(&ec, padded);
            let z = match &projections {
                Some((table, bags)) => {
                    let idx = pad_rows(&bags.narrow(0, 2 * start, 2 * len), 2 * padded);
                    let offsets =
                        Tensor::arange_start_step(0, 2 * padded, 2, (Kind::Int64, idx.device()));
                    let (mut z, _, _, _) = Tensor::embedding_bag::<Tensor>(
                        table, &idx, &offsets, false, 0, false, None, false,
                    );
                    let _ = z.addmm_(&ep, &we.tr());
                    z
                }
                None => {
                    let (sp, rp) = (pad_rows(&s, padded), pad_rows(&r, padded));
                    let x = Tensor::cat(&[h.index_select(0, &sp), h.index_select(0, &rp), ep], 1);
                    b0.addmm(&x, &w.tr())
                }
            };
            match &mut agg_hidden {
                Some(agg_h) => {
                    let hid = self.add_last_unbiased(z, &mut ec, len, padded);
                    add_rows(agg_h, &r, &hid, len, sorted);
                }
                None => {
                    let delta = self.rest_infer(z).narrow(0, 0, len);
                    add_rows(agg.as_mut().expect("not folded"), &r, &delta, len, sorted);
                    ec += delta;
                }
            }
        }
        match agg_hidden {
            Some(agg_h) => {
                // deg·b + (Σ hid) W, the product added in place piece by piece
                let c = match &last.bs {
                    Some(b) => {
                        receivers
                            .bincount::<Tensor>(None, n_pad)
                            .to_kind(kind)
                            .unsqueeze(1)
                            * b
                    }
                    None => Tensor::zeros([n_pad, w_last.size()[1]], opts),
                };
                for (start, len, _) in row_pieces(n_pad) {
                    let _ = c
                        .narrow(0, start, len)
                        .addmm_(&agg_h.narrow(0, start, len), &w_last);
                }
                c.narrow(0, 0, n_recv)
            }
            None => agg.expect("not folded"),
        }
    }
}

/// `target[r[i]] += v[i]` over the first `len` rows of `v`, each row's terms added in order.
/// With `r` non-decreasing (as the [`ReusePlan`] orders the object's and the gripper's mesh
/// edges) and contiguous CPU tensors, the rows into each receiver are consecutive and one pass
/// sums them ([`add_sorted_rows`]); otherwise `index_add_`, which sorts the indices first.
fn add_rows(target: &mut Tensor, r: &Tensor, v: &Tensor, len: i64, sorted: bool) {
    let v = v.narrow(0, 0, len);
    if !(sorted && add_sorted_rows(target, r, &v)) {
        let _ = target.index_add_(0, r, &v);
    }
}

/// `target[r[i]] += v[i]` for non-decreasing `r` (int64), `target` and `v` float32 or bfloat16
/// (both the same), contiguous, apart, on the CPU, without autograd; false (nothing done)
/// otherwise. Each target row's sum is formed as libtorch's `index_add_` forms it: in bfloat16,
/// the row read into float32, its terms added in order and rounded once to nearest even; in
/// float32, added in order. So the results are `index_add_`'s bit for bit, without its sort of
/// the indices and its per-row conversions.
#[allow(unsafe_code)] // the tensors' data as slices, for the one pass (see SAFETY below)
fn add_sorted_rows(target: &mut Tensor, r: &Tensor, v: &Tensor) -> bool {
    let kind = target.kind();
    let ok = target.device() == Device::Cpu
        && v.device() == Device::Cpu
        && r.device() == Device::Cpu
        && matches!(kind, Kind::BFloat16 | Kind::Float)
        && v.kind() == kind
        && r.kind() == Kind::Int64
        && target.dim() == 2
        && v.dim() == 2
        && r.dim() == 1
        && v.size()[1] == target.size()[1]
        && v.size()[0] == r.size()[0]
        && target.is_contiguous()
        && v.is_contiguous()
        && r.is_contiguous()
        && !target.requires_grad()
        && !v.requires_grad();
    if !ok {
        return false;
    }
    let (n_rows, d, len) = (
        target.size()[0] as usize,
        target.size()[1] as usize,
        r.size()[0] as usize,
    );
    if len == 0 || d == 0 {
        return true;
    }
    let width = if kind == Kind::Float { 4 } else { 2 };
    let span = |t: &Tensor, bytes: usize| {
        let a = t.data_ptr() as usize;
        a..a + bytes
    };
    let t_span = span(target, n_rows * d * width);
    let apart = |o: std::ops::Range<usize>| o.end <= t_span.start || t_span.end <= o.start;
    if !(apart(span(v, len * d * width)) && apart(span(r, len * 8))) {
        return false;
    }
    // SAFETY: the three tensors are contiguous CPU tensors of the checked kinds and shapes
    // (`len` indices, `len` × d values, n_rows × d targets) whose memory does not overlap
    // `target`'s, so the one mutable slice aliases nothing; rows are checked before use.
    let idx = unsafe { std::slice::from_raw_parts(r.data_ptr() as *const i64, len) };
    match kind {
        Kind::BFloat16 => {
            let (dst, src) = unsafe {
                (
                    std::slice::from_raw_parts_mut(target.data_ptr() as *mut u16, n_rows * d),
                    std::slice::from_raw_parts(v.data_ptr() as *const u16, len * d),
                )
            };
            sum_runs(idx, src, dst, d, bf16_to_f32, f32_to_bf16);
        }
        _ => {
            let (dst, src) = unsafe {
                (
                    std::slice::from_raw_parts_mut(target.data_ptr() as *mut f32, n_rows * d),
                    std::slice::from_raw_parts(v.data_ptr() as *const f32, len * d),
                )
            };
            sum_runs(idx, src, dst, d, |x| x, |x| x);
        }
    }
    true
}

/// For each run of equal indices `idx[i..end]` (value `row`): `dst` row `row` read into
/// float32, rows `i..end` of `src` added in order, written back (`d` values per row).
fn sum_runs<T: Copy>(
    idx: &[i64],
    src: &[T],
    dst: &mut [T],
    d: usize,
    to_f32: impl Fn(T) -> f32,
    from_f32: impl Fn(f32) -> T,
) {
    let n_rows = dst.len() / d;
    let mut acc = vec![0f32; d];
    let mut i = 0;
    while i < idx.len() {
        let row = idx[i];
        assert!(
            row >= 0 && (row as usize) < n_rows,
            "receiver {row} out of range"
        );
        let end = i + idx[i..].iter().take_while(|&&x| x == row).count();
        let out = &mut dst[row as usize * d..(row as usize + 1) * d];
        for (a, &o) in acc.iter_mut().zip(out.iter()) {
            *a = to_f32(o);
        }
        for term in src[i * d..end * d].chunks_exact(d) {
            for (a, &b) in acc.iter_mut().zip(term) {
                *a += to_f32(b);
            }
        }
        for (o, &a) in out.iter_mut().zip(&acc) {
            *o = from_f32(a);
        }
        i = end;
    }
}

fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// Round to nearest even, NaN to the quiet NaN (c10::BFloat16's conversion).
fn f32_to_bf16(x: f32) -> u16 {
    if x.is_nan() {
        return 0x7FC0;
    }
    let bits = x.to_bits();
    (bits.wrapping_add(0x7FFF + ((bits >> 16) & 1)) >> 16) as u16
}

/// The bias of `l` for inputs whose columns `[offset, offset + len)` are stored minus `shift`
/// (float32, (len,)): `b + W[:, offset..] shift`, in `l`'s kind.
fn shifted_bias(l: &nn::Linear, shift: &Tensor, offset: i64) -> Tensor {
    let w = l.ws.to_kind(Kind::Float).narrow(1, offset, shift.size()[0]);
    let s = w.mv(shift);
    match &l.bs {
        Some(b) => b.to_kind(Kind::Float) + s,
        None => s,
    }
    .to_kind(l.ws.kind())
}

/// `x w (+ b)` over the [`row_pieces`] of `x`.
fn product_rows(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    let one = |x: &Tensor| match b {
        Some(b) => b.addmm(x, w),
        None => x.matmul(w),
    };
    if x.size()[0] == 0 {
        return one(x);
    }
    by_pieces(x, one)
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
}

/// Which graph of a union each node belongs to, for the global block's per-graph means.
#[derive(Debug)]
pub struct GraphIndex<'a> {
    /// (N,) int64.
    pub node_graph: &'a Tensor,
    /// (N,) bool: gripper nodes.
    pub is_gripper: &'a Tensor,
    pub n_graphs: i64,
}

/// Per-graph means of the rows of `x` ((n, d)) selected by `weight` ((n,) of 0/1, or all),
/// `graph` ((n,) int64) giving each row's graph: (n_graphs, d); 0 for a graph without rows.
fn graph_mean(x: &Tensor, graph: &Tensor, weight: Option<&Tensor>, n_graphs: i64) -> Tensor {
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
                2 * d_node + d_mesh + d_contact,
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
            let x = Tensor::cat(
                &[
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
                ],
                1,
            );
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

#[cfg(test)]
mod tests {
    use super::{EDGE_CHUNK, ROW_STEP, add_sorted_rows, row_pieces};
    use tch::{Kind, Tensor};

    /// The sorted-receiver sums are `index_add_`'s bit for bit, in bfloat16 and float32, onto
    /// a table that already holds sums (as the second piece of an edge set finds it).
    #[test]
    fn sorted_row_sums_are_index_adds() {
        // it seeds and draws from libtorch's global generator: without the lock its draws could
        // fall between another test's seed and that test's model initialisation
        let _rng = crate::test_rng();
        tch::manual_seed(3);
        for kind in [Kind::BFloat16, Kind::Float] {
            let r = Tensor::randint(40, [700], (Kind::Int64, tch::Device::Cpu))
                .sort(0, false)
                .0;
            let v =
                (Tensor::randn([700, 24], (Kind::Float, tch::Device::Cpu)) * 50.0).to_kind(kind);
            let start = Tensor::randn([45, 24], (Kind::Float, tch::Device::Cpu)).to_kind(kind);
            let want = start.copy().index_add_(0, &r, &v);
            let mut got = start.copy();
            assert!(add_sorted_rows(&mut got, &r, &v));
            let bits = if kind == Kind::Float {
                Kind::Int
            } else {
                Kind::Int16
            };
            assert!(
                got.view_dtype(bits).equal(&want.view_dtype(bits)),
                "{kind:?}"
            );
            // not applicable: values in the target's memory
            let one = r.narrow(0, 0, 1);
            assert!(!add_sorted_rows(
                &mut got.shallow_clone(),
                &one,
                &got.narrow(0, 0, 1)
            ));
            // not applicable: another kind
            let mut h = start.to_kind(Kind::Half);
            assert!(!add_sorted_rows(&mut h, &r, &v.to_kind(Kind::Half)));
        }
    }

    /// Pieces tile the rows in order, each computed on a multiple of 64 rows, with at most one
    /// padded piece (the tail, under 64 rows).
    #[test]
    fn row_pieces_tile_the_rows_with_one_short_tail() {
        for n in [0, 1, 63, 64, 65, 127, 1000, 4096, 4097, 4160, 9000, 12_345] {
            let pieces = row_pieces(n);
            let mut next = 0;
            for &(start, len, padded) in &pieces {
                assert_eq!(start, next, "n = {n}");
                assert!(len > 0 && len <= EDGE_CHUNK && padded >= len);
                assert_eq!(padded % ROW_STEP, 0);
                next += len;
            }
            assert_eq!(next, n);
            let short: Vec<_> = pieces.iter().filter(|p| p.1 != p.2).collect();
            assert!(short.len() <= 1, "n = {n}: {pieces:?}");
            assert!(short.iter().all(|p| p.1 < ROW_STEP && p.0 + p.1 == n));
        }
    }
}
