//! The model's configuration: architecture size, the ablation switches of the paper and the
//! variants of the authors' code, and the feature options. Stored as `config.json` in every
//! model directory, so a model is always rebuilt exactly as it was trained.

use serde::{Deserialize, Serialize};

/// Which fields the decoder predicts (the paper's joint model and its two single-head ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Heads {
    /// Stress (1) and displacement (3): the paper's model.
    Both,
    /// Stress only; the displacement of a prediction is NaN.
    StressOnly,
    /// Displacement only; the stress of a prediction is NaN.
    DisplacementOnly,
}

impl Heads {
    /// Output columns of the decoder, as indices into `[stress, dx, dy, dz]`.
    pub fn columns(self) -> &'static [i64] {
        match self {
            Heads::Both => &[0, 1, 2, 3],
            Heads::StressOnly => &[0],
            Heads::DisplacementOnly => &[1, 2, 3],
        }
    }
    pub fn has_stress(self) -> bool {
        self != Heads::DisplacementOnly
    }
    pub fn has_displacement(self) -> bool {
        self != Heads::StressOnly
    }
}

/// Where the grasp force enters the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForcePlacement {
    /// A feature of every contact edge (the paper's design).
    ContactEdges,
    /// A feature of every node instead (the paper's "force on all nodes" ablation).
    AllNodes,
    /// An input of the decoder only, beside each object node's latent: the processor sees the
    /// grasp's geometry and modulus but not the force, so the substeps of one force ramp (one
    /// first-contact graph) share one pass of the encoder and processor, and each further
    /// force costs one decoder pass over the object nodes.
    Decoder,
}

/// How the input features are built from a `graphs` row (see [`crate::features`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    pub force_placement: ForcePlacement,
    /// Divide the total grasp force F_g by the number of undirected contact edges |E^C| (the
    /// paper's design); `false` is the "force not distributed" ablation (F_g itself).
    pub force_per_contact_edge: bool,
    /// Young's modulus on object mesh edges as log10(E / Pa) instead of E in Pa.
    pub log_modulus: bool,
    /// Grasp descriptors in the global block's input (needs `global_block`): per graph, the
    /// pads' opening, the object's spread along and across the closing direction and its
    /// fourth moment along it, the grasp centre's offset from the object's centroid along and
    /// across it, the pads' mean distance from the centroid along it and ln(1 + |E^C|) (see
    /// [`crate::features::grasp_descriptors`]). A network of a few blocks trained on a few
    /// grasps per object does not learn these from the nodes' means; they are where a grasp
    /// sits on the object, the quantities that rank grasps within one object.
    #[serde(default)]
    pub grasp_descriptors: bool,
    /// Six more node features: where the node sits relative to the grasp, its offset from the
    /// plane midway between the pads along the closing axis and its offset from that axis
    /// (3 + 3, m; see [`crate::features::grasp_frame`]). The squeeze moves the object's nodes
    /// along and across the axis by amounts set by these offsets, which a node more than a few
    /// edges from the pads otherwise cannot tell.
    #[serde(default)]
    pub grasp_frame: bool,
    /// The network sees each grasp from its gripper: every node position, closing direction and
    /// displacement target in the hand frame of the grasp's pose, from the grasp centre midway
    /// between the pads (x_h = Rᵀ(x − o)), and the predicted displacements are turned back into
    /// the object's frame ([`crate::graph::in_hand_frame`]). The pads then sit in the same place
    /// in every sample and the predictions turn with the whole scene. Off in every preset: on the
    /// demo's and the study's data it fits the fields closer, but ranks an object's grasps by
    /// deformation no better and unseen objects worse than the object's frame (README, "The
    /// `cpu` preset").
    #[serde(default)]
    pub hand_frame: bool,
}

/// The full model configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Width of every latent vector and of every hidden MLP layer.
    pub latent: i64,
    /// Number of message-passing blocks L (also the receptive field in hops).
    pub blocks: i64,
    /// Hidden layers of every MLP (each followed by ReLU).
    pub mlp_hidden_layers: i64,
    /// One processor block reused for all L steps (the authors' TF2 code) instead of L blocks
    /// with their own weights (MeshGraphNets, the authors' TF1 code).
    pub shared_blocks: bool,
    /// One edge MLP shared by mesh and contact edges inside a block (the authors' TF2 code).
    pub shared_edge_mlp: bool,
    /// LayerNorm after every encoder and processor MLP (MeshGraphNets; off in the authors' code).
    pub layer_norm: bool,
    /// Start the last layer of every processor MLP at zero, so each block starts as the
    /// identity (Fixup/SkipInit). Without LayerNorm, sums over receivers compound through the
    /// blocks: with PyTorch's default init the paper model's first outputs reach about 1e20 on
    /// a 1000-vertex graph, which float32 training does not survive.
    #[serde(default)]
    pub zero_init_residual: bool,
    /// A global latent per graph (the "global" of Battaglia et al.'s graph networks): encoded
    /// from the means of the graph's normalised features (object nodes, gripper nodes, mesh
    /// edges, contact edges), given to every node update, and updated after each block from
    /// the means of the object's and the gripper's node latents. It lets every node see the
    /// whole grasp (the pads' placement, the rigid motion of the floating object) whatever the
    /// number of blocks. Off in the paper.
    #[serde(default)]
    pub global_block: bool,
    /// A rigid-motion head (needs `global_block` and a displacement head): per sample, a
    /// translation t and a rotation ω of the whole object, read by an MLP from the means of the
    /// object's and the gripper's final node latents [and the force, with the force at the
    /// decoder], added to every object node's predicted displacement as t + ω × (x − c), c the
    /// object's centroid. A floating object squeezed between two pads shifts and turns as a
    /// whole (about half of ‖u‖² on the study's ramps), which per-node outputs express only as
    /// many separate guesses of one motion; this gives the network the motion itself.
    #[serde(default)]
    pub rigid_head: bool,
    pub heads: Heads,
    /// Stress targets as log10(1 + σ / Pa) instead of σ in Pa.
    pub log_stress: bool,
    /// Standard deviation of the Gaussian noise added to interior-node positions during training
    /// (m); the displacement target is corrected by the same amount.
    pub noise_std: f64,
    /// Weight of the grasp-level term of the training loss: per sample, the squared error of
    /// ln Q for Q_stress (mean vertex stress) and Q_def (mean displacement norm), predicted
    /// against true (0: the paper's per-node loss alone). Rankings are of Q, which the per-node
    /// loss reaches only through every node at once.
    #[serde(default)]
    pub q_loss_weight: f64,
    /// Weight of the loaded-region term: per sample, the squared error of ln(Q + 1 Pa) for Q the
    /// mean stress over the vertices whose true stress exceeds [`ModelConfig::stress_mask_pa`],
    /// predicted against true, over the samples that have such a vertex (0: off). It is the
    /// quantity the authors' code ranks for the pooled τ_s: the stress of the region under and
    /// between the pads, which the mean over all vertices dilutes with the unloaded bulk.
    #[serde(default)]
    pub masked_q_loss_weight: f64,
    /// The threshold of the loaded-region term (Pa; the authors' evaluation mask, 500 Pa).
    #[serde(default = "default_stress_mask_pa")]
    pub stress_mask_pa: f64,
    /// Weight of the grasp-contrast term: among the samples of a batch that share an object, a
    /// modulus and a force (the grasps a planner ranks against each other), the squared error of
    /// each sample's ln Q less the set's mean, predicted against true, for Q_stress and Q_def,
    /// each divided by the training data's mean variance of that ln Q within such sets
    /// ([`crate::train::contrast_scales`]) (0: off). Within one object and force the grasps' Q
    /// differ by a few per cent, which the per-node and grasp-level terms, dominated by the
    /// spread between objects, moduli and forces, leave unlearned. `train` fills its batches with
    /// grasps of one object and modulus at the same substeps when this is on.
    #[serde(default)]
    pub rank_loss_weight: f64,
    /// The gripper nodes the network sees: those at most this many edges (mesh and contact)
    /// from an object node, with the edges among them (`None`: the number of blocks, every
    /// gripper node that can reach an object output, so nothing is lost). 1 keeps the pad nodes
    /// with a contact edge and the mesh edges between them: the pads are rigid and their
    /// placement reaches the object through the contact edges, while the rest of the pad meshes
    /// (on the demo's graphs 43 % of the nodes and 36 % of the mesh edges) costs every block.
    #[serde(default)]
    pub gripper_hops: Option<i64>,
    pub features: FeatureConfig,
}

/// `Err` naming the field unless `value` is finite and ≥ 0 (`unit` follows the 0 in the message).
fn finite_non_negative(name: &str, value: f64, unit: &str) -> Result<(), String> {
    if value >= 0.0 && value.is_finite() {
        Ok(())
    } else {
        Err(format!(
            "{name} must be a finite value ≥ 0{unit}, got {value}"
        ))
    }
}

/// The authors' evaluation mask: vertices whose true stress exceeds 500 Pa.
fn default_stress_mask_pa() -> f64 {
    500.0
}

/// Named configurations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The paper: latent 128, 15 blocks with their own weights, 2 hidden layers, no LayerNorm.
    Paper,
    /// A CPU-sized model for tests and benchmarks: latent 64, 5 blocks, otherwise as `paper`.
    Small,
    /// The CPU model for planning: `small` with the global block fed the grasp descriptors, each
    /// node's offsets along and across the closing axis ([`FeatureConfig::grasp_frame`]), the
    /// force at the decoder (a force ramp shares one processor pass), log stress, the grasp-level
    /// loss term (weight 3), the loaded-region term (weight 9) and the grasp-contrast term
    /// (weight 3); the demo's (with `gripper_hops` 1) and the study's model.
    Cpu,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Preset::Paper),
            "small" => Ok(Preset::Small),
            "cpu" => Ok(Preset::Cpu),
            _ => Err(format!("preset '{s}' is not one of paper, small, cpu")),
        }
    }
}

impl ModelConfig {
    pub fn preset(p: Preset) -> Self {
        match p {
            Preset::Paper => ModelConfig {
                latent: 128,
                blocks: 15,
                mlp_hidden_layers: 2,
                shared_blocks: false,
                shared_edge_mlp: false,
                layer_norm: false,
                zero_init_residual: true,
                global_block: false,
                rigid_head: false,
                heads: Heads::Both,
                log_stress: false,
                noise_std: 3e-6,
                q_loss_weight: 0.0,
                masked_q_loss_weight: 0.0,
                stress_mask_pa: default_stress_mask_pa(),
                rank_loss_weight: 0.0,
                gripper_hops: None,
                features: FeatureConfig {
                    force_placement: ForcePlacement::ContactEdges,
                    force_per_contact_edge: true,
                    log_modulus: false,
                    grasp_descriptors: false,
                    grasp_frame: false,
                    hand_frame: false,
                },
            },
            Preset::Small => ModelConfig {
                latent: 64,
                blocks: 5,
                ..ModelConfig::preset(Preset::Paper)
            },
            Preset::Cpu => {
                let small = ModelConfig::preset(Preset::Small);
                ModelConfig {
                    global_block: true,
                    log_stress: true,
                    q_loss_weight: 3.0,
                    masked_q_loss_weight: 9.0,
                    rank_loss_weight: 3.0,
                    features: FeatureConfig {
                        force_placement: ForcePlacement::Decoder,
                        grasp_descriptors: true,
                        grasp_frame: true,
                        ..small.features
                    },
                    ..small
                }
            }
        }
    }

    /// Width of the node features.
    pub fn node_features(&self) -> i64 {
        9 + i64::from(self.features.force_placement == ForcePlacement::AllNodes)
            + 6 * i64::from(self.features.grasp_frame)
    }
    /// Width of the mesh-edge features: displacement (3), length, modulus.
    pub fn mesh_edge_features(&self) -> i64 {
        5
    }
    /// Width of the contact-edge features: displacement (3), length[, force].
    pub fn contact_edge_features(&self) -> i64 {
        4 + i64::from(self.features.force_placement == ForcePlacement::ContactEdges)
    }
    /// Width of the global block's input: the means of the object's and the gripper's node
    /// features, of the mesh-edge and of the contact-edge features [, the grasp descriptors].
    pub fn global_features(&self) -> i64 {
        2 * self.node_features()
            + self.mesh_edge_features()
            + self.contact_edge_features()
            + self.descriptor_features()
    }
    /// Width of the grasp descriptors (0 without them).
    pub fn descriptor_features(&self) -> i64 {
        if self.features.grasp_descriptors {
            crate::features::DESCRIPTORS
        } else {
            0
        }
    }
    /// Width of the decoder input: the latent [, the force].
    pub fn decoder_inputs(&self) -> i64 {
        self.latent + i64::from(self.force_at_decoder())
    }
    /// Whether the force enters at the decoder only ([`ForcePlacement::Decoder`]).
    pub fn force_at_decoder(&self) -> bool {
        self.features.force_placement == ForcePlacement::Decoder
    }
    /// Width of the decoder output.
    pub fn outputs(&self) -> i64 {
        self.heads.columns().len() as i64
    }
    /// The hops within which gripper nodes are kept ([`ModelConfig::gripper_hops`], else the
    /// number of blocks).
    pub fn gripper_reach(&self) -> usize {
        self.gripper_hops.unwrap_or(self.blocks).max(0) as usize
    }
    /// Whether pruning the gripper nodes is part of the model's input, so every path must prune
    /// as training did: with the global block every gripper node reaches the outputs, and with
    /// [`ModelConfig::gripper_hops`] the kept nodes are fewer than those that could.
    pub fn prunes_input(&self) -> bool {
        self.global_block || self.gripper_hops.is_some()
    }
    /// The hops within which a path (predict, refine) keeps gripper nodes: the model's reach
    /// when pruning is `requested` or part of its input ([`ModelConfig::prunes_input`]), `None`
    /// to keep every node.
    pub fn kept_gripper_hops(&self, requested: bool) -> Option<usize> {
        (requested || self.prunes_input()).then(|| self.gripper_reach())
    }

    /// Checks the sizes; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.latent < 1 {
            return Err(format!("latent must be at least 1, got {}", self.latent));
        }
        if self.blocks < 0 {
            return Err(format!("blocks must be at least 0, got {}", self.blocks));
        }
        if self.mlp_hidden_layers < 0 {
            return Err(format!(
                "mlp_hidden_layers must be at least 0, got {}",
                self.mlp_hidden_layers
            ));
        }
        finite_non_negative("q_loss_weight", self.q_loss_weight, "")?;
        finite_non_negative("masked_q_loss_weight", self.masked_q_loss_weight, "")?;
        finite_non_negative("stress_mask_pa", self.stress_mask_pa, "")?;
        if self.features.grasp_descriptors && !self.global_block {
            return Err("features.grasp_descriptors needs global_block".into());
        }
        if self.rigid_head && !self.global_block {
            return Err("rigid_head needs global_block".into());
        }
        if self.rigid_head && !self.heads.has_displacement() {
            return Err("rigid_head needs a displacement head".into());
        }
        finite_non_negative("rank_loss_weight", self.rank_loss_weight, "")?;
        finite_non_negative("noise_std", self.noise_std, " m")?;
        if let Some(h) = self.gripper_hops
            && h < 1
        {
            return Err(format!("gripper_hops must be at least 1, got {h}"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip_through_json() {
        for p in [Preset::Paper, Preset::Small, Preset::Cpu] {
            let c = ModelConfig::preset(p);
            let s = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<ModelConfig>(&s).unwrap(), c);
            c.validate().unwrap();
        }
        let paper = ModelConfig::preset(Preset::Paper);
        assert_eq!(
            (paper.latent, paper.blocks, paper.mlp_hidden_layers),
            (128, 15, 2)
        );
        assert_eq!(
            (
                paper.node_features(),
                paper.mesh_edge_features(),
                paper.contact_edge_features()
            ),
            (9, 5, 5)
        );
    }

    #[test]
    fn gripper_hops_default_to_the_blocks_and_must_be_positive() {
        let mut c = ModelConfig::preset(Preset::Small);
        assert_eq!((c.gripper_hops, c.gripper_reach()), (None, 5));
        assert!(!c.prunes_input());
        assert_eq!(
            (c.kept_gripper_hops(false), c.kept_gripper_hops(true)),
            (None, Some(5))
        );
        c.gripper_hops = Some(1);
        assert_eq!(c.gripper_reach(), 1);
        assert!(c.prunes_input());
        assert_eq!(
            (c.kept_gripper_hops(false), c.kept_gripper_hops(true)),
            (Some(1), Some(1))
        );
        c.validate().unwrap();
        c.gripper_hops = Some(0);
        let e = c.validate().unwrap_err();
        assert!(e.contains("gripper_hops"), "{e}");
        // a config.json written before the field reads as None
        let mut v = serde_json::to_value(ModelConfig::preset(Preset::Small)).unwrap();
        v.as_object_mut().unwrap().remove("gripper_hops");
        let old: ModelConfig = serde_json::from_value(v).unwrap();
        assert_eq!(old.gripper_hops, None);
    }
}

/// A preset with some fields replaced by those of a JSON object (a partial [`ModelConfig`],
/// e.g. `{"shared_blocks": true, "features": {"log_modulus": true}}`); unknown keys are errors.
pub fn with_overrides(
    preset: Preset,
    overrides: &serde_json::Value,
) -> Result<ModelConfig, String> {
    fn merge(
        base: &mut serde_json::Value,
        over: &serde_json::Value,
        path: &str,
    ) -> Result<(), String> {
        let (Some(b), Some(o)) = (base.as_object_mut(), over.as_object()) else {
            return Err(format!(
                "{}: expected a JSON object",
                if path.is_empty() { "config" } else { path }
            ));
        };
        for (k, v) in o {
            let key = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            match b.get_mut(k) {
                None => return Err(format!("unknown config key '{key}'")),
                Some(slot) if slot.is_object() => merge(slot, v, &key)?,
                Some(slot) => *slot = v.clone(),
            }
        }
        Ok(())
    }
    let mut base = serde_json::to_value(ModelConfig::preset(preset)).expect("configs serialise");
    merge(&mut base, overrides, "")?;
    let cfg: ModelConfig = serde_json::from_value(base).map_err(|e| e.to_string())?;
    cfg.validate()?;
    Ok(cfg)
}

#[cfg(test)]
mod override_tests {
    use super::*;

    #[test]
    fn overrides_replace_fields_and_reject_unknown_keys() {
        let v = serde_json::json!({"shared_blocks": true, "heads": "stress_only", "features": {"log_modulus": true}});
        let c = with_overrides(Preset::Small, &v).unwrap();
        assert!(c.shared_blocks && c.features.log_modulus && c.heads == Heads::StressOnly);
        assert_eq!(c.latent, 64);
        assert!(
            with_overrides(Preset::Paper, &serde_json::json!({"latnet": 3}))
                .unwrap_err()
                .contains("latnet")
        );
        assert!(with_overrides(Preset::Paper, &serde_json::json!({"heads": "neither"})).is_err());
    }
}
