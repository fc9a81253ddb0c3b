//! The task model: features → normalisers → Encode-Process-Decode → denormalised stress and
//! displacement per object vertex; the training loss; saving and loading a model directory.
//!
//! A model directory holds `config.json` (the [`ModelConfig`]), `weights.safetensors` (the
//! network, names as in [`crate::model`]) and `normalizers.safetensors` (`node.mean`,
//! `node.std`, `mesh_edge.*`, `contact_edge.*`, `output.*`); `train` adds its history and state.

use std::path::Path;

use tch::{Device, Kind, Tensor, nn};

use crate::config::{Heads, ModelConfig};
use crate::features::{Features, features};
use crate::graph::GraphInput;
use crate::model::{
    EdgeIndex, EncodeProcessDecode, GraphIndex, encode_process_decode, graph_mean, weight_kind,
};
use crate::normalize::Normalizers;

/// Version tag of the model directory format.
pub const MODEL_FORMAT: &str = "defgrasp-nn-model/1";
pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const NORMALIZERS_FILE: &str = "normalizers.safetensors";

/// What ln Q adds to Q_stress (Pa) and Q_def (m) before the logarithm, in the grasp-level and
/// grasp-contrast terms and in [`crate::train::contrast_scales`].
pub const LN_Q_STRESS_OFFSET: f64 = 1.0;
pub const LN_Q_DEF_OFFSET: f64 = 1e-6;
/// What a displacement norm adds under its square root (m²), so its gradient stays finite at 0.
pub const NORM_SQ_FLOOR: f64 = 1e-24;

#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error("'{path}': {cause}")]
    File { path: String, cause: String },
    #[error("model config: {0}")]
    Config(String),
    #[error(transparent)]
    Graph(#[from] crate::graph::GraphError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

fn file_err(path: &Path, cause: impl std::fmt::Display) -> NnError {
    NnError::File {
        path: path.display().to_string(),
        cause: cause.to_string(),
    }
}

/// Predicted fields of the object nodes, in SI units; differentiable with respect to the
/// positions and forces they were computed from.
#[derive(Debug)]
pub struct Prediction {
    /// (No,) Pa, ≥ 0 (NaN for a displacement-only model).
    pub stress: Tensor,
    /// (No, 3) m (NaN for a stress-only model).
    pub displacement: Tensor,
}

/// The DefGraspNets model: configuration, network weights and normalisers.
#[derive(Debug)]
pub struct GraspNet {
    pub config: ModelConfig,
    /// The network's parameters (trainable).
    pub vs: nn::VarStore,
    pub net: EncodeProcessDecode,
    pub norms: Normalizers,
}

impl GraspNet {
    /// A freshly initialised model (normalisers at mean 0, std 1).
    pub fn new(config: ModelConfig, device: Device) -> Result<Self, NnError> {
        config.validate().map_err(NnError::Config)?;
        let vs = nn::VarStore::new(device);
        let (dn, dm, dc) = (
            config.node_features(),
            config.mesh_edge_features(),
            config.contact_edge_features(),
        );
        let net = encode_process_decode(vs.root(), &config, dn, dm, dc);
        let norms = Normalizers::with_extras(
            device,
            dn,
            dm,
            dc,
            config.force_at_decoder(),
            config.descriptor_features(),
        );
        Ok(GraspNet {
            config,
            vs,
            net,
            norms,
        })
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Raw input features (see [`crate::features`]).
    pub fn features(&self, g: &GraphInput, positions: &Tensor, force: &Tensor) -> Features {
        features(g, positions, force, &self.config.features)
    }

    /// Normalised decoder outputs of the object nodes: (No, outputs), columns as
    /// [`Heads::columns`].
    pub fn forward_normalized(&self, g: &GraphInput, positions: &Tensor, force: &Tensor) -> Tensor {
        let f = self.features(g, positions, force);
        self.forward_features(g, positions, &f)
    }

    /// As [`GraspNet::forward_normalized`] from raw features already computed at `positions`.
    /// The output has the features' kind whatever the network's (bfloat16 inference returns
    /// float32).
    pub fn forward_features(&self, g: &GraphInput, positions: &Tensor, f: &Features) -> Tensor {
        let k = weight_kind(&self.net);
        let (node, mesh, contact) = self.normalized_inputs(f, k);
        let is_gripper = self.gripper_mask(g);
        let descriptors = self.normalized_descriptors(f, k);
        let idx = self.edge_index(g, is_gripper.as_ref(), descriptors.as_ref());
        // with the force at the decoder: each graph's force value, normalised
        let graph_force = f
            .decoder_force
            .as_ref()
            .map(|fg| self.decoder_force(fg).to_kind(k));
        let object_graph = g.node_graph.index_select(0, &g.object_index);
        let extra = graph_force
            .as_ref()
            .map(|fg| fg.index_select(0, &object_graph));
        if self.net.rigid.is_none() {
            return self
                .net
                .forward(
                    &node,
                    &mesh,
                    &contact,
                    &idx,
                    Some(&g.object_index),
                    extra.as_ref(),
                )
                .to_kind(f.node.kind());
        }
        let h = self.net.latents(&node, &mesh, &contact, &idx);
        let out = self
            .net
            .decode(&h.index_select(0, &g.object_index), extra.as_ref())
            .to_kind(f.node.kind());
        // one sample per graph
        let graphs = Tensor::arange(g.n_graphs(), (Kind::Int64, h.device()));
        self.with_rigid_motion(
            g,
            &h,
            positions,
            &graphs,
            graph_force.as_ref(),
            &g.object_index,
            &object_graph,
            out,
        )
    }

    /// `out` (R, outputs; normalised, rows `rows` of `g`'s nodes, row r of sample
    /// `row_sample[r]`) with the rigid-motion head's displacement added where the model has the
    /// head ([`crate::config::ModelConfig::rigid_head`]): per sample s of graph
    /// `sample_graph[s]`, from the means of the graph's object and gripper latents in `h`
    /// [and its normalised force `force[s]`], a translation t = a·σ and a rotation vector
    /// ω = b·σ/ℓ (a, b the head's outputs, σ the mean std of the displacement targets, ℓ the
    /// RMS distance of the object's nodes from their centroid c), and each row's
    /// t + ω × (x − c) at its position x in `positions`, normalised as the targets are.
    #[allow(clippy::too_many_arguments)]
    fn with_rigid_motion(
        &self,
        g: &GraphInput,
        h: &Tensor,
        positions: &Tensor,
        sample_graph: &Tensor,
        force: Option<&Tensor>,
        rows: &Tensor,
        row_sample: &Tensor,
        out: Tensor,
    ) -> Tensor {
        let Some(head) = &self.net.rigid else {
            return out;
        };
        let kind = out.kind();
        let n_graphs = g.n_graphs();
        let grip = self
            .gripper_mask(g)
            .expect("the rigid head needs the global block")
            .to_kind(kind);
        let obj = grip.ones_like() - &grip;
        let mean = |x: &Tensor, w: &Tensor| graph_mean(x, &g.node_graph, Some(w), n_graphs);
        let mut inputs = vec![
            mean(h, &obj).index_select(0, sample_graph),
            mean(h, &grip).index_select(0, sample_graph),
        ];
        if let Some(f) = force {
            inputs.push(f.to_kind(h.kind()));
        }
        let ab = head.forward(&Tensor::cat(&inputs, 1)).to_kind(kind);
        let pos = positions.to_kind(kind);
        let centroid = mean(&pos, &obj);
        let off = &pos - centroid.index_select(0, &g.node_graph);
        let radius = (mean(
            &off.square().sum_dim_intlist([1i64].as_slice(), true, kind),
            &obj,
        ) + 1e-12)
            .sqrt();
        let std = self.norms.output.std.narrow(0, 1, 3).to_kind(kind);
        let sigma = std.mean(kind);
        let row_graph = sample_graph.index_select(0, row_sample);
        let d = off.index_select(0, rows) / radius.index_select(0, &row_graph);
        let ab = ab.index_select(0, row_sample) * &sigma;
        let u = ab.narrow(1, 0, 3) + ab.narrow(1, 3, 3).linalg_cross(&d, 1);
        let u = u / std;
        match self.config.heads {
            Heads::Both => Tensor::cat(&[out.narrow(1, 0, 1), out.narrow(1, 1, 3) + u], 1),
            _ => out + u,
        }
    }

    /// The normalised node, mesh-edge and contact-edge features in the network's kind `k`.
    fn normalized_inputs(&self, f: &Features, k: Kind) -> (Tensor, Tensor, Tensor) {
        (
            self.norms.node.normalize(&f.node).to_kind(k),
            self.norms.mesh_edge.normalize(&f.mesh_edge).to_kind(k),
            self.norms
                .contact_edge
                .normalize(&f.contact_edge)
                .to_kind(k),
        )
    }

    /// The normalised grasp descriptors (G, 8) in the network's kind `k`, where the model has them.
    fn normalized_descriptors(&self, f: &Features, k: Kind) -> Option<Tensor> {
        let norm = self.norms.descriptor.as_ref()?;
        let d = f
            .descriptors
            .as_ref()
            .expect("a model with grasp descriptors computes them");
        Some(norm.normalize(d).to_kind(k))
    }

    /// (N,) bool, the gripper nodes of `g`: what the global block's means need (None without it).
    fn gripper_mask(&self, g: &GraphInput) -> Option<Tensor> {
        self.config.global_block.then(|| {
            g.node_type
                .eq(defgrasp_core::schema::graphs::NODE_GRIPPER as i64)
        })
    }

    /// Gaussian noise of the configured std on the interior-node positions of `g` (zero
    /// elsewhere), (N, 3) m.
    fn interior_noise(&self, g: &GraphInput, positions: &Tensor) -> Tensor {
        let interior = g
            .node_type
            .eq(defgrasp_core::schema::graphs::NODE_INTERIOR as i64)
            .to_kind(positions.kind())
            .unsqueeze(1);
        positions.randn_like() * self.config.noise_std * interior
    }

    /// The decoder's normalised force input (n, 1) from force values (n,).
    fn decoder_force(&self, v: &Tensor) -> Tensor {
        let norm = self
            .norms
            .force
            .as_ref()
            .expect("a model with the force at the decoder has its normaliser");
        norm.normalize(&v.unsqueeze(1))
    }

    /// The edge and graph index of `g` for the network.
    fn edge_index<'a>(
        &self,
        g: &'a GraphInput,
        is_gripper: Option<&'a Tensor>,
        descriptors: Option<&'a Tensor>,
    ) -> EdgeIndex<'a> {
        EdgeIndex {
            mesh_senders: &g.mesh_senders,
            mesh_receivers: &g.mesh_receivers,
            contact_senders: &g.contact_senders,
            contact_receivers: &g.contact_receivers,
            graphs: is_gripper.map(|is_gripper| GraphIndex {
                node_graph: &g.node_graph,
                is_gripper,
                n_graphs: g.n_graphs(),
                descriptors,
            }),
        }
    }

    /// Normalised outputs of samples that share graphs, for a model with the force at the
    /// decoder: `g` a union of graphs, sample s on graph `graph_of[s]` under total force
    /// `force[s]` (N). One encoder and processor pass over `g` serves every sample; each sample
    /// costs one decoder pass over its graph's object nodes. Rows: each sample's object nodes in
    /// vertex order, sample by sample.
    pub fn forward_shared(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        graph_of: &[i64],
        force: &Tensor,
    ) -> Tensor {
        assert!(
            self.config.force_at_decoder(),
            "forward_shared needs a model with the force at the decoder"
        );
        assert_eq!(
            graph_of.len() as i64,
            force.size()[0],
            "one force per sample"
        );
        let h = self.shared_latents(g, positions);
        self.decode_shared(g, &h, positions, graph_of, force)
    }

    /// The node latents of `g` (a union of graphs) at `positions` after the encoder and the
    /// processor, for a model with the force at the decoder: the pass that
    /// [`GraspNet::forward_shared`]'s samples share. Each graph's latents depend on that graph
    /// alone, so the latents of a union are its graphs' latents, stacked.
    pub fn shared_latents(&self, g: &GraphInput, positions: &Tensor) -> Tensor {
        // the processor does not read the force: any value per graph gives the same features
        self.latents_at(g, positions, &g.contact_count.ones_like())
    }

    /// The node latents of `g` at `positions` under the total force `force` ((G,) N) of each
    /// graph, after the encoder and the processor, on the autograd path: what
    /// [`GraspNet::forward_normalized`] decodes. Each graph's latents depend on that graph alone.
    pub fn latents_at(&self, g: &GraphInput, positions: &Tensor, force: &Tensor) -> Tensor {
        let f = self.features(g, positions, force);
        let k = weight_kind(&self.net);
        let (node, mesh, contact) = self.normalized_inputs(&f, k);
        let is_gripper = self.gripper_mask(g);
        let descriptors = self.normalized_descriptors(&f, k);
        let idx = self.edge_index(g, is_gripper.as_ref(), descriptors.as_ref());
        self.net.latents(&node, &mesh, &contact, &idx)
    }

    /// [`GraspNet::forward_shared`]'s outputs (in the kind of `positions`) from the node latents
    /// `h` of `g` ([`GraspNet::shared_latents`]) at `positions`: each sample's decoder pass over
    /// its graph's object nodes.
    pub fn decode_shared(
        &self,
        g: &GraphInput,
        h: &Tensor,
        positions: &Tensor,
        graph_of: &[i64],
        force: &Tensor,
    ) -> Tensor {
        let out = positions.kind();
        let dev = h.device();
        let k = weight_kind(&self.net);
        // object rows and force value of every sample's object nodes
        // F_g / |E^C| or F_g per sample, as `features::force_value` forms it per graph (the same
        // division, so the plain path's values bit for bit)
        let force = force.to_kind(out).to_device(dev);
        let sample_graph = Tensor::from_slice(graph_of).to_device(dev);
        let value = if self.config.features.force_per_contact_edge {
            let counts = g
                .contact_count
                .index_select(0, &sample_graph)
                .to_kind(force.kind());
            &force / counts
        } else {
            force
        };
        let row_sample = segment_ids(&sample_counts(g, graph_of), dev);
        let rows = sample_object_rows(g, graph_of);
        let extra = self
            .decoder_force(&value.index_select(0, &row_sample))
            .to_kind(k);
        let decoded = self
            .net
            .decode(&h.index_select(0, &rows), Some(&extra))
            .to_kind(out);
        if self.net.rigid.is_none() {
            return decoded;
        }
        let sample_force = self.decoder_force(&value);
        self.with_rigid_motion(
            g,
            h,
            positions,
            &sample_graph,
            Some(&sample_force),
            &rows,
            &row_sample,
            decoded,
        )
    }

    /// The training loss of [`GraspNet::forward_shared`] samples against their targets (rows as
    /// its output), with the configured noise on interior-node positions (one draw per graph,
    /// shared by its samples; the displacement targets are reduced by it, as in
    /// [`GraspNet::noisy_loss`]); `sets` groups the samples for the grasp-contrast term.
    pub fn noisy_loss_shared(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        graph_of: &[i64],
        force: &Tensor,
        targets: &Tensor,
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        let (positions, targets) = self.shared_noise(g, positions, graph_of, targets);
        let out = self.forward_shared(g, &positions, graph_of, force);
        self.shared_loss(g, &out, graph_of, &targets, sets)
    }

    /// The positions and targets of [`GraspNet::noisy_loss_shared`]: the configured noise on
    /// the interior-node positions of `g` (one draw per graph), and the displacement targets
    /// reduced by it (unchanged without noise).
    pub fn shared_noise(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        graph_of: &[i64],
        targets: &Tensor,
    ) -> (Tensor, Tensor) {
        self.with_noise(g, positions, targets, || sample_object_rows(g, graph_of))
    }

    /// The configured noise on the interior-node positions of `g` and the displacement
    /// targets (rows: the node rows `target_rows()`) reduced by it; both unchanged without
    /// noise.
    fn with_noise(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        targets: &Tensor,
        target_rows: impl FnOnce() -> Tensor,
    ) -> (Tensor, Tensor) {
        if self.config.noise_std == 0.0 {
            return (positions.shallow_clone(), targets.shallow_clone());
        }
        let noise = self.interior_noise(g, positions);
        let obj_noise = noise.index_select(0, &target_rows());
        let t = Tensor::cat(
            &[targets.narrow(1, 0, 1), targets.narrow(1, 1, 3) - obj_noise],
            1,
        );
        (positions + noise, t)
    }

    /// The training loss of outputs `out` of [`GraspNet::forward_shared`] against `targets`.
    pub fn shared_loss(
        &self,
        g: &GraphInput,
        out: &Tensor,
        graph_of: &[i64],
        targets: &Tensor,
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        self.loss_with_q(out, targets, &sample_counts(g, graph_of), sets)
    }

    /// The per-node loss of normalised outputs against physical targets (rows: samples of
    /// `counts` object nodes each, in order), plus the grasp-level term, the loaded-region term
    /// and the grasp-contrast term over `sets` when configured
    /// ([`crate::config::ModelConfig::q_loss_weight`],
    /// [`crate::config::ModelConfig::masked_q_loss_weight`],
    /// [`crate::config::ModelConfig::rank_loss_weight`]).
    fn loss_with_q(
        &self,
        out: &Tensor,
        targets: &Tensor,
        counts: &[i64],
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        // out of place, as autograd records every term
        let node = loss_of(out, &self.normalized_targets(targets));
        let loss = match self.masked_stress_q_loss(out, targets, counts) {
            Some(masked) => node + masked * self.config.masked_q_loss_weight,
            None => node,
        };
        let (wq, wr) = (self.config.q_loss_weight, self.config.rank_loss_weight);
        let sets = sets.filter(|s| wr > 0.0 && s.pairs_exist());
        if wq == 0.0 && sets.is_none() {
            return loss;
        }
        let logs = self.log_q(out, targets, counts);
        let loss = if wq > 0.0 {
            loss + q_loss_of(&logs) * wq
        } else {
            loss
        };
        match sets {
            Some(sets) => loss + sets.contrast_loss(&logs) * wr,
            None => loss,
        }
    }

    /// Per sample, (predicted, true) ln Q of each of the heads' Q_stress (mean vertex stress, Pa,
    /// + 1 Pa) and Q_def (mean displacement norm, m, + 1 µm); rows as for [`GraspNet::q_loss`].
    fn log_q(&self, out: &Tensor, targets: &Tensor, counts: &[i64]) -> Vec<(Tensor, Tensor)> {
        let k = out.kind();
        let mean = SegmentMean::new(counts, k, out.device());
        let heads = self.config.heads;
        let pred = self.denormalize(out);
        let targets = targets.to_kind(k);
        let pred = ln_q(&mean, &pred.stress, &pred.displacement, heads);
        let truth = ln_q(
            &mean,
            &targets.narrow(1, 0, 1).squeeze_dim(1),
            &targets.narrow(1, 1, 3),
            heads,
        );
        pred.into_iter().zip(truth).collect()
    }

    /// The loaded-region term of [`crate::config::ModelConfig::masked_q_loss_weight`], unweighted:
    /// over the samples with a vertex whose true stress exceeds
    /// [`crate::config::ModelConfig::stress_mask_pa`], the mean of (ln(Q̂ + 1 Pa) − ln(Q + 1 Pa))²,
    /// Q the mean stress over those vertices (0 when no sample has one); `None` when the model
    /// has no such term.
    pub fn masked_stress_q_loss(
        &self,
        out: &Tensor,
        targets: &Tensor,
        counts: &[i64],
    ) -> Option<Tensor> {
        if self.config.masked_q_loss_weight == 0.0 || !self.config.heads.has_stress() {
            return None;
        }
        let threshold = self.config.stress_mask_pa;
        let k = out.kind();
        let sum = SegmentMean::new(counts, k, out.device());
        let truth = targets.narrow(1, 0, 1).squeeze_dim(1).to_kind(k);
        let mask = truth.gt(threshold).to_kind(k);
        let n = sum.sum(&mask);
        let has = n.gt(0.0).to_kind(k);
        let n = n.clamp_min(1.0);
        let ln_masked = |s: &Tensor| (sum.sum(&(s * &mask)) / &n + LN_Q_STRESS_OFFSET).log();
        let pred = self.denormalize(out).stress;
        let err = (ln_masked(&pred) - ln_masked(&truth)).square() * &has;
        Some(err.sum(k) / has.sum(k).clamp_min(1.0))
    }

    /// The grasp-level loss: mean over samples of (ln Q̂ − ln Q)², summed over the heads'
    /// Q_stress (mean vertex stress, Pa, + 1 Pa) and Q_def (mean displacement norm, m, + 1 µm).
    pub fn q_loss(&self, out: &Tensor, targets: &Tensor, counts: &[i64]) -> Tensor {
        q_loss_of(&self.log_q(out, targets, counts))
    }

    /// The grasp-contrast loss of [`crate::config::ModelConfig::rank_loss_weight`]: over the
    /// samples in `sets` of at least two, the mean of ((ln Q̂ − mean of the set's ln Q̂) −
    /// (ln Q − mean of the set's ln Q))², each head's divided by its scale in `sets`, summed
    /// over the heads' Q; 0 when no set has two samples.
    pub fn contrast_loss(
        &self,
        out: &Tensor,
        targets: &Tensor,
        counts: &[i64],
        sets: &ContrastSets,
    ) -> Tensor {
        sets.contrast_loss(&self.log_q(out, targets, counts))
    }

    /// `[stress, dx, dy, dz]` targets (Pa, m; (No, 4)) as the network sees them: stress
    /// log-transformed when configured, then normalised, restricted to the model's heads.
    pub fn normalized_targets(&self, targets: &Tensor) -> Tensor {
        let t = if self.config.log_stress {
            let s = (targets.narrow(1, 0, 1).clamp_min(0.0) + 1.0).log10();
            Tensor::cat(&[s, targets.narrow(1, 1, 3)], 1)
        } else {
            targets.shallow_clone()
        };
        self.head_select(&self.norms.output.normalize(&t))
    }

    fn head_select(&self, x: &Tensor) -> Tensor {
        match self.config.heads {
            Heads::Both => x.shallow_clone(),
            h => x.index_select(1, &Tensor::from_slice(h.columns()).to_device(x.device())),
        }
    }

    /// Denormalised predictions from normalised outputs ((No, outputs)).
    pub fn denormalize(&self, out: &Tensor) -> Prediction {
        let no = out.size()[0];
        let cols = Tensor::from_slice(self.config.heads.columns()).to_device(out.device());
        let mean = self.norms.output.mean.index_select(0, &cols);
        let std = self.norms.output.std.index_select(0, &cols);
        let y = out * std + mean;
        let nan = |shape: &[i64]| Tensor::full(shape, f64::NAN, (out.kind(), out.device()));
        let (stress, displacement) = match self.config.heads {
            Heads::Both => (y.narrow(1, 0, 1).squeeze_dim(1), y.narrow(1, 1, 3)),
            Heads::StressOnly => (y.squeeze_dim(1), nan(&[no, 3])),
            Heads::DisplacementOnly => (nan(&[no]), y),
        };
        let stress = if self.config.log_stress {
            ((stress * std::f64::consts::LN_10).exp() - 1.0).relu()
        } else {
            stress.relu()
        };
        Prediction {
            stress,
            displacement,
        }
    }

    /// Predicted fields of the object nodes of `g` at node positions `positions` ((N, 3), m) and
    /// total grasp forces `force` ((G,), N).
    pub fn predict(&self, g: &GraphInput, positions: &Tensor, force: &Tensor) -> Prediction {
        self.denormalize(&self.forward_normalized(g, positions, force))
    }

    /// The training loss: mean over object nodes of the squared error of the normalised stress
    /// plus the squared norm of the normalised displacement error (equal weights).
    pub fn loss(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        force: &Tensor,
        targets: &Tensor,
    ) -> Tensor {
        self.loss_in_sets(g, positions, force, targets, None)
    }

    fn loss_in_sets(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        force: &Tensor,
        targets: &Tensor,
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        let out = self.forward_normalized(g, positions, force);
        self.plain_loss(g, &out, targets, sets)
    }

    /// The training loss of outputs `out` of [`GraspNet::forward_normalized`] (one sample per
    /// graph of `g`) against `targets`.
    pub fn plain_loss(
        &self,
        g: &GraphInput,
        out: &Tensor,
        targets: &Tensor,
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        self.loss_with_q(out, targets, &g.object_counts, sets)
    }

    /// [`GraspNet::forward_normalized`]'s outputs (in the kind of `positions`) from the node
    /// latents `h` of `g` ([`GraspNet::latents_at`]) at `positions`, for a model without the
    /// force at the decoder.
    pub fn decode_plain(&self, g: &GraphInput, h: &Tensor, positions: &Tensor) -> Tensor {
        assert!(
            !self.config.force_at_decoder(),
            "decode_plain is for a model without the force at the decoder"
        );
        let out = self
            .net
            .decode(&h.index_select(0, &g.object_index), None)
            .to_kind(positions.kind());
        if self.net.rigid.is_none() {
            return out;
        }
        let graphs = Tensor::arange(g.n_graphs(), (Kind::Int64, h.device()));
        let object_graph = g.node_graph.index_select(0, &g.object_index);
        self.with_rigid_motion(
            g,
            h,
            positions,
            &graphs,
            None,
            &g.object_index,
            &object_graph,
            out,
        )
    }

    /// The positions and targets of [`GraspNet::noisy_loss`]: the configured noise on the
    /// interior-node positions of `g`, and the displacement targets reduced by it (unchanged
    /// without noise).
    pub fn plain_noise(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        targets: &Tensor,
    ) -> (Tensor, Tensor) {
        self.with_noise(g, positions, targets, || g.object_index.shallow_clone())
    }

    /// The loss with the configured Gaussian noise on interior-node positions (m); the
    /// displacement targets are reduced by the same noise, so the network learns to undo it
    /// (the authors' `noise_on_adjacent_step`); `sets` groups the samples (one per graph of `g`)
    /// for the grasp-contrast term.
    pub fn noisy_loss(
        &self,
        g: &GraphInput,
        positions: &Tensor,
        force: &Tensor,
        targets: &Tensor,
        sets: Option<&ContrastSets>,
    ) -> Tensor {
        let (noisy, targets) = self.plain_noise(g, positions, targets);
        self.loss_in_sets(g, &noisy, force, &targets, sets)
    }

    /// Converts the network (not the normalisers) to `kind` for inference, e.g. `Kind::BFloat16`.
    pub fn set_kind(&mut self, kind: Kind) {
        self.vs.set_kind(kind);
    }

    /// Writes `config.json`, `weights.safetensors` and `normalizers.safetensors` into `dir`
    /// (created if needed), each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), NnError> {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        let cfg = serde_json::json!({"format": MODEL_FORMAT, "model": self.config});
        write_atomic(&dir.join(CONFIG_FILE), |p| {
            std::fs::write(
                p,
                serde_json::to_string_pretty(&cfg).expect("config serialises"),
            )
            .map_err(|e| file_err(p, e))
        })?;
        write_atomic(&dir.join(WEIGHTS_FILE), |p| {
            self.vs.save(p).map_err(|e| file_err(p, e))
        })?;
        write_atomic(&dir.join(NORMALIZERS_FILE), |p| {
            self.norms.vs.save(p).map_err(|e| file_err(p, e))
        })?;
        Ok(())
    }

    /// Loads a model directory written by [`GraspNet::save`] (or by the PyTorch reference).
    pub fn load(dir: &Path, device: Device) -> Result<Self, NnError> {
        let config = read_config(dir)?;
        let mut m = GraspNet::new(config, device)?;
        let w = dir.join(WEIGHTS_FILE);
        m.vs.load(&w).map_err(|e| file_err(&w, e))?;
        let n = dir.join(NORMALIZERS_FILE);
        m.norms.vs.load(&n).map_err(|e| file_err(&n, e))?;
        Ok(m)
    }

    /// [`GraspNet::load`], then the weights converted to `kind` (bfloat16 for inference; float32
    /// leaves them as stored).
    pub fn load_as(dir: &Path, device: Device, kind: Kind) -> Result<Self, NnError> {
        let mut m = GraspNet::load(dir, device)?;
        if kind != Kind::Float {
            m.set_kind(kind);
        }
        Ok(m)
    }
}

#[cfg(test)]
#[path = "net_tests.rs"]
mod tests;

/// Reads and checks `DIR/config.json`.
pub fn read_config(dir: &Path) -> Result<ModelConfig, NnError> {
    let p = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| {
        file_err(
            &p,
            format!("{e} (is this a model directory written by `train`?)"),
        )
    })?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| file_err(&p, e))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(MODEL_FORMAT) => {}
        other => {
            return Err(file_err(
                &p,
                format!("format is {other:?}, expected \"{MODEL_FORMAT}\""),
            ));
        }
    }
    let cfg: ModelConfig = serde_json::from_value(v["model"].clone())
        .map_err(|e| file_err(&p, format!("'model': {e}")))?;
    cfg.validate().map_err(|e| file_err(&p, e))?;
    Ok(cfg)
}

/// The node rows of every sample's object nodes, sample by sample, sample s on graph
/// `graph_of[s]` of the union `g` (each graph's object nodes in vertex order).
fn sample_object_rows(g: &GraphInput, graph_of: &[i64]) -> Tensor {
    let mut first = Vec::with_capacity(g.object_counts.len());
    let mut at = 0i64;
    for &n in &g.object_counts {
        first.push(at);
        at += n;
    }
    let rows: Vec<Tensor> = graph_of
        .iter()
        .map(|&j| {
            g.object_index
                .narrow(0, first[j as usize], g.object_counts[j as usize])
        })
        .collect();
    Tensor::cat(&rows, 0)
}

/// Object-node rows per sample of graphs `graph_of` of `g`.
fn sample_counts(g: &GraphInput, graph_of: &[i64]) -> Vec<i64> {
    graph_of
        .iter()
        .map(|&j| g.object_counts[j as usize])
        .collect()
}

/// (Σ counts,) int64: each row's run, for runs of `counts` consecutive rows.
fn segment_ids(counts: &[i64], device: Device) -> Tensor {
    Tensor::arange(counts.len() as i64, (Kind::Int64, device)).repeat_interleave_self_tensor(
        &Tensor::from_slice(counts).to_device(device),
        0,
        None,
    )
}

/// The mean over each run of `counts` consecutive rows (one run per sample).
pub(crate) struct SegmentMean {
    seg: Tensor,
    size: Tensor,
    n: i64,
}

impl SegmentMean {
    pub(crate) fn new(counts: &[i64], kind: Kind, device: Device) -> Self {
        let n = counts.len() as i64;
        let seg = segment_ids(counts, device);
        let size = Tensor::from_slice(counts).to_device(device).to_kind(kind);
        Self { seg, size, n }
    }

    fn of(&self, v: &Tensor) -> Tensor {
        self.sum(v) / &self.size
    }

    /// The sum over each run (rows of `v` in runs of the counts).
    fn sum(&self, v: &Tensor) -> Tensor {
        Tensor::zeros([self.n], (v.kind(), v.device())).index_add(0, &self.seg, v)
    }
}

/// Per sample, ln Q of each of `heads` (stress, then deformation) from object-node fields
/// (`stress` (N,) Pa, `displacement` (N, 3) m): ln(mean σ + [`LN_Q_STRESS_OFFSET`]) and
/// ln(mean ‖u‖ + [`LN_Q_DEF_OFFSET`]), the norm floored by [`NORM_SQ_FLOOR`]; a head's field is
/// not read when the model lacks it.
pub(crate) fn ln_q(
    mean: &SegmentMean,
    stress: &Tensor,
    displacement: &Tensor,
    heads: Heads,
) -> Vec<Tensor> {
    let mut logs = Vec::new();
    if heads.has_stress() {
        logs.push((mean.of(stress) + LN_Q_STRESS_OFFSET).log());
    }
    if heads.has_displacement() {
        let k = displacement.kind();
        let norm = (displacement
            .square()
            .sum_dim_intlist([1i64].as_slice(), false, k)
            + NORM_SQ_FLOOR)
            .sqrt();
        logs.push((mean.of(&norm) + LN_Q_DEF_OFFSET).log());
    }
    logs
}

/// Σ over heads of the mean over samples of (ln Q̂ − ln Q)².
fn q_loss_of(logs: &[(Tensor, Tensor)]) -> Tensor {
    logs.iter()
        .map(|(p, t)| (p - t).square().mean(p.kind()))
        .reduce(|total, term| total + term)
        .expect("a model has at least one head")
}

/// Which samples of a batch a planner would rank against each other (same object, modulus and
/// force): the sets of the grasp-contrast term ([`GraspNet::contrast_loss`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ContrastSets {
    /// Per sample, its set (0-based, dense).
    set_of: Vec<i64>,
    /// Samples per set.
    sizes: Vec<i64>,
    /// Per head's Q (in the order of the model's heads: stress, then deformation), the divisor of
    /// its term: the mean within-set variance of its true ln Q over the training data makes the
    /// term the fraction of that variance left unexplained (1 when not set).
    scales: Vec<f64>,
}

impl ContrastSets {
    /// Sets from one key per sample: samples with equal keys form a set.
    pub fn from_keys<K: Ord + Clone>(keys: &[K]) -> Self {
        let mut ids: std::collections::BTreeMap<K, i64> = std::collections::BTreeMap::new();
        let mut sizes = Vec::new();
        let set_of = keys
            .iter()
            .map(|k| {
                let next = ids.len() as i64;
                let id = *ids.entry(k.clone()).or_insert(next);
                if id == next {
                    sizes.push(0);
                }
                sizes[id as usize] += 1;
                id
            })
            .collect();
        ContrastSets {
            set_of,
            sizes,
            scales: vec![],
        }
    }

    /// The same sets with each head's term divided by `scales[head]` (see the field's docs).
    pub fn with_scales(mut self, scales: &[f64]) -> Self {
        self.scales = scales.to_vec();
        self
    }

    /// Samples in sets of at least two.
    pub fn paired_samples(&self) -> i64 {
        self.sizes.iter().filter(|&&n| n >= 2).sum()
    }

    /// Whether some set has two samples.
    pub fn pairs_exist(&self) -> bool {
        self.paired_samples() > 0
    }

    fn contrast_loss(&self, logs: &[(Tensor, Tensor)]) -> Tensor {
        let (p0, _) = &logs[0];
        let (k, dev) = (p0.kind(), p0.device());
        let paired = self.paired_samples();
        if paired == 0 {
            return Tensor::zeros([], (k, dev));
        }
        let m = self.sizes.len() as i64;
        let set_of = Tensor::from_slice(&self.set_of).to_device(dev);
        let size = Tensor::from_slice(&self.sizes).to_device(dev).to_kind(k);
        let centred = |v: &Tensor| {
            let mean = Tensor::zeros([m], (k, dev)).index_add(0, &set_of, v) / &size;
            v - mean.index_select(0, &set_of)
        };
        // a set of one sample is centred to 0 on both sides and adds nothing
        logs.iter()
            .enumerate()
            .map(|(head, (p, t))| {
                let scale = self.scales.get(head).copied().unwrap_or(1.0);
                (centred(p) - centred(t)).square().sum(k) / (paired as f64 * scale)
            })
            .fold(Tensor::zeros([], (k, dev)), |total, term| total + term)
    }
}

/// Loss of normalised outputs against normalised targets, both (No, k).
pub fn loss_of(out: &Tensor, targets: &Tensor) -> Tensor {
    (out - targets)
        .square()
        .sum_dim_intlist([1i64].as_slice(), false, out.kind())
        .mean(out.kind())
}

/// Removes from `dir` the temporary files of writes a killed run left unfinished.
pub fn remove_unfinished_writes(dir: &Path) {
    defgrasp_core::atomic::remove_stale_partials(dir, None);
}

/// Writes `target` through `write`, atomically: `write` writes a hidden temporary file beside
/// it (same extension), which is renamed over `target` when complete ([`defgrasp_core::atomic`]).
pub fn write_atomic(
    target: &Path,
    write: impl FnOnce(&Path) -> Result<(), NnError>,
) -> Result<(), NnError> {
    defgrasp_core::atomic::write_atomically(target, write, |e| file_err(target, e))
}
