//! The inference kernels of the core (no autograd): rows in pieces of fixed counts, ReLUs on
//! bfloat16 bit patterns, latents stored minus per-level shifts so that residual adds and last
//! biases go into products, and sorted-receiver sums.

use tch::{Device, Kind, Tensor, nn, nn::Module};

use super::{Mlp, linear, relu_in_place};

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

impl Mlp {
    /// [`Mlp::rest`] for inference.
    fn rest_infer(&self, z: Tensor) -> Tensor {
        let z = self.through(z, self.layers.len());
        match &self.layer_norm {
            Some(ln) => ln.forward(&z),
            None => z,
        }
    }

    /// [`Mlp::forward`] for inference, over the [`row_pieces`] of `x` (the same rows, computed
    /// in pieces of a few fixed row counts).
    pub fn forward_rows(&self, x: &Tensor) -> Tensor {
        if x.size()[0] == 0 {
            return self.forward(x);
        }
        by_pieces(x, |p| self.rest_infer(linear(&self.layers[0], p)))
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
