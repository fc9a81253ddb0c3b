//! Training: a data set of (row, substep) samples, the normaliser pre-pass, Adam with an
//! exponential learning-rate decay from `lr_start` to `lr_end` over the whole run, validation
//! after every epoch, and a checkpoint per epoch (model files, `state.json`, `history.parquet`,
//! `loss.png`) and, on long epochs, within one. Every checkpoint ends with `resume.safetensors`,
//! one atomic snapshot of the weights, Adam's moments and the place in the epoch, from which
//! `--resume` goes on exactly as the uninterrupted run would (each step draws its noise from a
//! generator seeded by the run's seed and the step's number). With
//! [`TrainOptions::weight_average`], validation and the saved model use a moving average of the
//! weights ([`WeightAverage`]), which the snapshot holds beside the trained weights.
//!
//! Cost: every epoch is one forward and backward pass per training sample; a sample of a graph
//! with N nodes and E directed edges costs about 2·latent²·(3L + 1)·(3E + N) flops forward
//! (plus about twice that backward).

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use arrow_array::RecordBatch;
use arrow_schema::DataType;
use defgrasp_core::rng;
use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_core::schema::{ColumnSpec, TableSpec, access, build};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::adam::{Adam, WeightAverage};
use crate::graph::{GraphInput, targets};
use crate::net::{ContrastSets, GraspNet, NnError, write_atomic};
use crate::normalize::Accumulators;
use crate::split::SplitStep;

pub const STATE_FILE: &str = "state.json";
pub const HISTORY_FILE: &str = "history.parquet";
pub const PLOT_FILE: &str = "loss.png";
pub const LEARNING_PLOT_FILE: &str = "learning.png";
/// The snapshot `--resume` continues from: weights, Adam's state and [`TrainState`] in one file.
pub const RESUME_FILE: &str = "resume.safetensors";

/// Options of one training run.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    pub epochs: usize,
    pub lr_start: f64,
    pub lr_end: f64,
    /// Samples per optimiser step (their graphs are joined into one disjoint union).
    pub batch_size: usize,
    /// At most this many training samples (a seeded random subset), for short runs.
    pub max_samples: Option<usize>,
    /// At most this many validation samples (a seeded random subset of the held-out split).
    pub max_val_samples: usize,
    /// Samples of one graph (substeps of one ramp) taken together as one unit of a batch; with
    /// the force at the decoder they share one processor pass. `batch_size` counts units.
    pub substeps_per_graph: usize,
    /// With the grasp-contrast term: units per set of grasps of one object, modulus and
    /// substeps (the batch size when None: each step compares grasps of one object).
    pub grasps_per_set: Option<usize>,
    pub seed: u64,
    /// Within an epoch, checkpoint when this many seconds have passed since the last checkpoint
    /// (0: after every step; infinite: at the epochs' ends only).
    pub checkpoint_seconds: f64,
    /// On the CPU: each step's encoder and processor pass split between two threads
    /// ([`crate::split`]; the same halves on one thread).
    pub split: bool,
    /// The decay of an exponential moving average of the weights taken after every step
    /// ([`WeightAverage`]); validation and the saved model use the average (None: the last
    /// step's weights).
    pub weight_average: Option<f64>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            epochs: 25,
            lr_start: 5e-5,
            lr_end: 1e-6,
            batch_size: 1,
            max_samples: None,
            max_val_samples: 1000,
            substeps_per_graph: 1,
            grasps_per_set: None,
            seed: 0,
            checkpoint_seconds: 600.0,
            split: true,
            weight_average: None,
        }
    }
}

/// The group whose grasps are ranked against each other that a row belongs to: its object id
/// and Young's modulus (bits).
pub fn ranking_group(row: &GraphRow) -> (String, u64) {
    (row.object_id.clone(), row.youngs_modulus.to_bits())
}

/// One (row, substep) training sample.
pub type Sample = (usize, usize);

/// Rows as tensors on one device.
#[derive(Debug)]
pub struct Dataset {
    pub graphs: Vec<GraphInput>,
    /// (N, 3) m per row.
    pub positions: Vec<Tensor>,
    /// N per row and substep.
    pub forces: Vec<Vec<f32>>,
    /// (n_substeps, No, 4) per row: `[stress (Pa), displacement (m)]`.
    pub targets: Vec<Tensor>,
    /// (object id, Young's modulus bits) per row: the groups whose grasps are ranked.
    pub groups: Vec<(String, u64)>,
}

impl Dataset {
    pub fn new(rows: &[GraphRow], device: Device) -> Result<Self, NnError> {
        let mut d = Dataset {
            graphs: vec![],
            positions: vec![],
            forces: vec![],
            targets: vec![],
            groups: vec![],
        };
        for r in rows {
            d.groups.push(ranking_group(r));
            d.graphs.push(GraphInput::from_row(r, device)?);
            d.positions.push(GraphInput::positions(r, device));
            d.forces.push(r.force.iter().map(|&f| f as f32).collect());
            let t: Vec<Tensor> = (0..r.force.len()).map(|s| targets(r, s)).collect();
            let t = if t.is_empty() {
                Tensor::zeros([0, r.n_object as i64, 4], (Kind::Float, Device::Cpu))
            } else {
                Tensor::stack(&t, 0)
            };
            d.targets.push(t.to_device(device));
        }
        Ok(d)
    }

    /// The batch of `units` (each unit: samples of one row) with each row's graph once: the
    /// union of the units' graphs, positions, the graph of every sample, forces (S,) and targets
    /// (each sample's object nodes, sample by sample), for [`GraspNet::forward_shared`].
    pub fn batch_shared(
        &self,
        units: &[&[Sample]],
    ) -> (GraphInput, Tensor, Vec<i64>, Tensor, Tensor) {
        let parts: Vec<&GraphInput> = units.iter().map(|u| &self.graphs[u[0].0]).collect();
        let g = GraphInput::union(&parts);
        let pos = Tensor::cat(
            &units
                .iter()
                .map(|u| &self.positions[u[0].0])
                .collect::<Vec<_>>(),
            0,
        );
        let mut graph_of = Vec::new();
        let mut f = Vec::new();
        let mut t = Vec::new();
        for (j, u) in units.iter().enumerate() {
            for &(r, s) in u.iter() {
                assert_eq!(r, u[0].0, "a unit holds samples of one row");
                graph_of.push(j as i64);
                f.push(self.forces[r][s]);
                t.push(self.targets[r].get(s as i64));
            }
        }
        let force = Tensor::from_slice(&f).to_device(g.device());
        (g, pos, graph_of, force, Tensor::cat(&t, 0))
    }

    /// The batch of `samples`: graph union, positions, forces and targets.
    pub fn batch(&self, samples: &[Sample]) -> (GraphInput, Tensor, Tensor, Tensor) {
        let parts: Vec<&GraphInput> = samples.iter().map(|&(r, _)| &self.graphs[r]).collect();
        let g = GraphInput::union(&parts);
        let pos = Tensor::cat(
            &samples
                .iter()
                .map(|&(r, _)| &self.positions[r])
                .collect::<Vec<_>>(),
            0,
        );
        let f: Vec<f32> = samples.iter().map(|&(r, s)| self.forces[r][s]).collect();
        let force = Tensor::from_slice(&f).to_device(g.device());
        let t = Tensor::cat(
            &samples
                .iter()
                .map(|&(r, s)| self.targets[r].get(s as i64))
                .collect::<Vec<_>>(),
            0,
        );
        (g, pos, force, t)
    }
}

/// The samples of the rows whose `split_column` is `split`.
pub fn samples_of(rows: &[GraphRow], split_column: &str, split: &str) -> Vec<Sample> {
    rows.iter()
        .enumerate()
        .filter(|(_, r)| r.split(split_column) == Some(split))
        .flat_map(|(i, r)| (0..r.force.len()).map(move |s| (i, s)))
        .collect()
}

/// Load steps `first..=last` (1-based, as the `sims` table numbers them) of a force ramp: the
/// samples `train --substeps` keeps, e.g. only the largest forces for a planner at `--force F_max`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubstepRange {
    pub first: usize,
    pub last: usize,
}

impl SubstepRange {
    /// `A..B` (inclusive) or a single `N`; `..B` and `A..` leave that end open.
    pub fn parse(text: &str) -> Result<Self, String> {
        let bad = || format!("'{text}' is not a substep range like 41..50, 50.. or 50");
        let num = |t: &str, open: usize| -> Result<usize, String> {
            if t.is_empty() {
                Ok(open)
            } else {
                t.trim().parse::<usize>().map_err(|_| bad())
            }
        };
        let (first, last) = match text.split_once("..") {
            Some((a, b)) => (num(a, 1)?, num(b.trim_start_matches('='), usize::MAX)?),
            None => {
                let n = num(text, 0)?;
                (n, n)
            }
        };
        if first == 0 || first > last {
            return Err(format!(
                "'{text}': substeps are numbered from 1 and the range must not be empty"
            ));
        }
        Ok(SubstepRange { first, last })
    }

    /// Whether the 0-based substep index `s` is in the range.
    pub fn contains(&self, s: usize) -> bool {
        (self.first..=self.last).contains(&(s + 1))
    }
}

/// A seeded random subset of at most `n` samples (all of them, in order, when there are fewer).
pub fn subset(samples: &[Sample], n: usize, seed: u64, key: &str) -> Vec<Sample> {
    if samples.len() <= n {
        return samples.to_vec();
    }
    let mut s = samples.to_vec();
    s.shuffle(&mut rng::stream(seed, key));
    s.truncate(n);
    s.sort_unstable();
    s
}

/// The floor of the grasp descriptors' std (m, and ln of a count): 0.1 mm, a tenth of the finest
/// mesh spacing in use.
pub const DESCRIPTOR_STD_FLOOR: f64 = 1e-4;

/// The normaliser pre-pass: statistics of every input and output over `samples` (outputs over
/// object nodes only, as the loss sees them).
pub fn fit_normalizers(model: &mut GraspNet, data: &Dataset, samples: &[Sample]) {
    let c = &model.config;
    let mut acc = Accumulators::new(
        c.node_features(),
        c.mesh_edge_features(),
        c.contact_edge_features(),
    );
    tch::no_grad(|| {
        for &(r, s) in samples {
            let g = &data.graphs[r];
            let force = Tensor::from_slice(&[data.forces[r][s]]).to_device(g.device());
            let f = model.features(g, &data.positions[r], &force);
            acc.node.add(&f.node, 1.0);
            acc.mesh_edge.add(&f.mesh_edge, 1.0);
            acc.contact_edge.add(&f.contact_edge, 1.0);
            if let Some(v) = &f.decoder_force {
                acc.force.add(&v.unsqueeze(1), 1.0);
            }
            if let Some(v) = &f.descriptors {
                acc.descriptor.add(v, 1.0);
            }
            let t = data.targets[r].get(s as i64);
            let t = if model.config.log_stress {
                Tensor::cat(
                    &[
                        (t.narrow(1, 0, 1).clamp_min(0.0) + 1.0).log10(),
                        t.narrow(1, 1, 3),
                    ],
                    1,
                )
            } else {
                t
            };
            acc.output.add(&t, 1.0);
        }
    });
    model.norms.node.set(&acc.node);
    model.norms.mesh_edge.set(&acc.mesh_edge);
    model.norms.contact_edge.set(&acc.contact_edge);
    model.norms.output.set(&acc.output);
    if let Some(n) = &mut model.norms.force {
        n.set(&acc.force);
    }
    if let Some(n) = &mut model.norms.descriptor {
        n.set_with_floor(&acc.descriptor, DESCRIPTOR_STD_FLOOR);
    }
}

/// An epoch's samples in units of at most `k` samples of one row, in a seeded random order:
/// the samples are shuffled, each row's samples (in that order) are cut into runs of `k`, and
/// the runs are ordered by where their first sample fell. With `k = 1`, the shuffled samples.
pub fn epoch_units(samples: &[Sample], k: usize, seed: u64, epoch: usize) -> Vec<Vec<Sample>> {
    use std::collections::BTreeMap;
    let mut order = samples.to_vec();
    order.shuffle(&mut rng::stream(seed, &format!("epoch-{epoch}")));
    let k = k.max(1);
    if k == 1 {
        return order.into_iter().map(|s| vec![s]).collect();
    }
    let mut open: BTreeMap<usize, usize> = BTreeMap::new();
    let mut units: Vec<Vec<Sample>> = Vec::new();
    for s in order {
        match open.get(&s.0) {
            Some(&u) if units[u].len() < k => units[u].push(s),
            _ => {
                open.insert(s.0, units.len());
                units.push(vec![s]);
            }
        }
    }
    units
}

/// One optimiser step's units (each unit: samples of one row).
pub type Batch = Vec<Vec<Sample>>;

/// A set of the grasp-contrast term: a row's (object, modulus) and a substep.
type SetKey<'a> = (&'a (String, u64), usize);

/// An epoch's batches of at most `b` units of at most `k` samples of one row. Plain
/// ([`epoch_units`] cut into runs of `b`), or, with `groups` (the (object, modulus) of every row),
/// in sets for the grasp-contrast term, `groups` with the units per set: each group's substeps
/// are shuffled and cut into slots of `k`, every row's samples in a slot form a unit, and each
/// slot's units (shuffled) are cut into sets (grasps of one object and modulus at the same
/// substeps); the sets of all groups are shuffled and packed in that order into batches of up
/// to `b` units. With sets of `b` a step compares the grasps of one object (a group's last,
/// smaller sets may share a step); with smaller sets a step holds several objects. Either way
/// every sample is in one unit, and the order depends on the seed and the epoch only.
pub fn epoch_batches(
    samples: &[Sample],
    k: usize,
    b: usize,
    groups: Option<(&[(String, u64)], usize)>,
    seed: u64,
    epoch: usize,
) -> Vec<Batch> {
    use std::collections::{BTreeMap, BTreeSet};
    let (k, b) = (k.max(1), b.max(1));
    let Some((groups, set_size)) = groups else {
        return epoch_units(samples, k, seed, epoch)
            .chunks(b)
            .map(<[Vec<Sample>]>::to_vec)
            .collect();
    };
    let set_size = set_size.clamp(1, b);
    // group → row → its samples' substeps
    let mut by_group: BTreeMap<&(String, u64), BTreeMap<usize, BTreeSet<usize>>> = BTreeMap::new();
    for &(r, s) in samples {
        by_group
            .entry(&groups[r])
            .or_default()
            .entry(r)
            .or_default()
            .insert(s);
    }
    let mut sets: Vec<Batch> = Vec::new();
    for (g, rows) in by_group {
        let mut steps: Vec<usize> = rows
            .values()
            .flatten()
            .copied()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let key = format!("epoch-{epoch}-group-{}-{}", g.0, g.1);
        let mut rng = rng::stream(seed, &key);
        steps.shuffle(&mut rng);
        for slot in steps.chunks(k) {
            let mut units: Vec<Vec<Sample>> = rows
                .iter()
                .map(|(&r, have)| {
                    slot.iter()
                        .filter(|s| have.contains(s))
                        .map(|&s| (r, s))
                        .collect::<Vec<_>>()
                })
                .filter(|u| !u.is_empty())
                .collect();
            units.shuffle(&mut rng);
            sets.extend(units.chunks(set_size).map(<[Vec<Sample>]>::to_vec));
        }
    }
    sets.shuffle(&mut rng::stream(seed, &format!("epoch-{epoch}-sets")));
    // a batch takes the next set while it has room; two sets of one group in a batch are at other
    // substeps, or, from one slot, one larger set of the contrast term (object, modulus, substep)
    let mut batches: Vec<Batch> = Vec::new();
    for set in sets {
        match batches.last_mut() {
            Some(last) if last.len() + set.len() <= b => last.extend(set),
            _ => batches.push(set),
        }
    }
    batches
}

/// A seeded random subset of at most `n` samples that keeps the samples of a group (the
/// (object, modulus) of every row, `groups`) at one substep together: whole (group, substep)
/// sets are taken in a seeded order, each that still fits in `n`, so the grasps a batch of
/// [`epoch_batches`] compares share their substeps. All of them, in order, when there are at
/// most `n`.
pub fn subset_by_group(
    samples: &[Sample],
    n: usize,
    groups: &[(String, u64)],
    seed: u64,
    key: &str,
) -> Vec<Sample> {
    use std::collections::BTreeMap;
    if samples.len() <= n {
        return samples.to_vec();
    }
    let mut sets: BTreeMap<SetKey, Vec<Sample>> = BTreeMap::new();
    for &(r, s) in samples {
        sets.entry((&groups[r], s)).or_default().push((r, s));
    }
    let mut sets: Vec<Vec<Sample>> = sets.into_values().collect();
    sets.shuffle(&mut rng::stream(seed, key));
    let mut out = Vec::new();
    for set in sets {
        if out.len() + set.len() > n {
            continue;
        }
        out.extend(set);
    }
    out.sort_unstable();
    out
}

/// The grasp-contrast sets of a batch's samples, in the order [`Dataset::batch_shared`] lists
/// them (unit by unit): samples of one (object, modulus) and substep form a set; each head's
/// term divided by its entry of `scales` ([`contrast_scales`]).
pub fn contrast_sets(
    data: &Dataset,
    units: &[Vec<Sample>],
    scales: &[f64],
) -> crate::net::ContrastSets {
    let keys: Vec<SetKey> = units
        .iter()
        .flatten()
        .map(|&(r, s)| (&data.groups[r], s))
        .collect();
    crate::net::ContrastSets::from_keys(&keys).with_scales(scales)
}

/// The divisors of the grasp-contrast term, one per head of `heads` (stress, then deformation):
/// over the (object, modulus, substep) sets of at least two of `samples`, the mean variance of
/// the true ln Q_stress (mean vertex stress + 1 Pa) and ln Q_def (mean displacement norm + 1 µm),
/// as [`GraspNet::contrast_loss`] forms them; 1 where no set has two samples. Within one object
/// and force, ln Q_def varies about twenty times as much as ln Q_stress (the floating object's
/// rigid motion), so unscaled the stress term would be lost beside it.
pub fn contrast_scales(
    data: &Dataset,
    samples: &[Sample],
    heads: crate::config::Heads,
) -> Vec<f64> {
    use std::collections::BTreeMap;
    let mut sets: BTreeMap<SetKey, Vec<Vec<f64>>> = BTreeMap::new();
    for &(r, s) in samples {
        let t = data.targets[r].get(s as i64).to_kind(Kind::Double);
        let mean = crate::net::SegmentMean::new(&[t.size()[0]], Kind::Double, t.device());
        let logs = crate::net::ln_q(
            &mean,
            &t.narrow(1, 0, 1).squeeze_dim(1),
            &t.narrow(1, 1, 3),
            heads,
        );
        sets.entry((&data.groups[r], s))
            .or_default()
            .push(logs.iter().map(|l| l.double_value(&[0])).collect());
    }
    let mut scale = vec![0.0f64; heads.has_stress() as usize + heads.has_displacement() as usize];
    let mut n = 0usize;
    for v in sets.values().filter(|v| v.len() >= 2) {
        for (h, sc) in scale.iter_mut().enumerate() {
            let m = v.iter().map(|q| q[h]).sum::<f64>() / v.len() as f64;
            *sc += v.iter().map(|q| (q[h] - m).powi(2)).sum::<f64>() / v.len() as f64;
        }
        n += 1;
    }
    scale
        .into_iter()
        .map(|x| if n > 0 && x > 0.0 { x / n as f64 } else { 1.0 })
        .collect()
}

/// Where a run stands (`state.json`, and inside [`RESUME_FILE`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub epochs_done: usize,
    pub steps_done: u64,
    pub seed: u64,
    /// Steps done of the epoch in progress (epoch `epochs_done + 1`), 0 between epochs.
    #[serde(default)]
    pub epoch_steps: u64,
    /// That epoch's running sum of loss × nodes, its nodes, and its seconds so far.
    #[serde(default)]
    pub epoch_loss_sum: f64,
    #[serde(default)]
    pub epoch_loss_nodes: f64,
    #[serde(default)]
    pub epoch_seconds: f64,
}

impl TrainState {
    pub fn load(dir: &Path) -> Result<Self, NnError> {
        let p = dir.join(STATE_FILE);
        let text = std::fs::read_to_string(&p).map_err(|e| NnError::File {
            path: p.display().to_string(),
            cause: format!("{e} (nothing to resume)"),
        })?;
        serde_json::from_str(&text).map_err(|e| NnError::File {
            path: p.display().to_string(),
            cause: e.to_string(),
        })
    }
    pub fn save(&self, dir: &Path) -> Result<(), NnError> {
        let p = dir.join(STATE_FILE);
        write_atomic(&p, |t| {
            std::fs::write(
                t,
                serde_json::to_string_pretty(self).expect("state serialises"),
            )
            .map_err(|e| NnError::File {
                path: t.display().to_string(),
                cause: e.to_string(),
            })
        })
    }
}

/// One row of `history.parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochRecord {
    /// 1-based.
    pub epoch: u32,
    /// Optimiser steps done at the end of this epoch.
    pub steps: u32,
    /// Learning rate of the epoch's last step.
    pub lr: f64,
    /// Mean training loss over the epoch's samples (with input noise).
    pub train_loss: f64,
    /// Mean loss over the validation samples (NaN when there are none).
    pub val_loss: f64,
    pub train_samples: u32,
    pub val_samples: u32,
    /// Wall time of the epoch, s.
    pub seconds: f64,
    /// Ranking of the validation rows' grasps at one substep, the largest among the validation
    /// samples ([`ranking_check`]): mean over (object, modulus) groups of at least 3 grasps of the
    /// Kendall τ-b between predicted and true Q_stress, and Q_def (NaN without such groups, or in
    /// histories written before).
    pub val_tau_stress: f64,
    pub val_tau_deformation: f64,
    /// The ranking resolution on the same groups ([`ranking_resolution`]): the smallest
    /// predicted relative difference of two grasps' Q_stress (Q_def) beyond which the model orders
    /// validation pairs correctly at least [`RESOLUTION_CONFIDENCE`] of the time (infinite when it
    /// never does, NaN in histories written before).
    pub val_resolution_stress: f64,
    pub val_resolution_deformation: f64,
}

/// The `history` table: one row per epoch.
pub fn history_spec() -> TableSpec {
    let c = |name, data_type, unit, doc| ColumnSpec {
        name,
        data_type,
        nullable: false,
        unit,
        doc,
    };
    TableSpec {
        name: "history",
        doc: "Training history of a model directory: one row per epoch. Written by `train`.",
        columns: vec![
            c("epoch", DataType::UInt32, "-", "epoch number, from 1"),
            c(
                "steps",
                DataType::UInt32,
                "-",
                "optimiser steps done at the end of the epoch",
            ),
            c(
                "lr",
                DataType::Float64,
                "-",
                "learning rate of the epoch's last step",
            ),
            c(
                "train_loss",
                DataType::Float64,
                "-",
                "mean training loss (normalised MSE, with input noise)",
            ),
            c(
                "val_loss",
                DataType::Float64,
                "-",
                "mean loss on the held-out split (NaN without one)",
            ),
            c(
                "train_samples",
                DataType::UInt32,
                "-",
                "training samples (row, substep) per epoch",
            ),
            c("val_samples", DataType::UInt32, "-", "validation samples"),
            c(
                "seconds",
                DataType::Float64,
                "s",
                "wall time of the epoch, validation included",
            ),
            c(
                "val_tau_stress",
                DataType::Float64,
                "-",
                "validation grasps ranked at the largest validation substep: mean per-(object, modulus) Kendall tau of Q_stress (NaN without groups of 3)",
            ),
            c(
                "val_tau_deformation",
                DataType::Float64,
                "-",
                "the same for Q_def",
            ),
            c(
                "val_resolution_stress",
                DataType::Float64,
                "-",
                "on the same groups, the smallest predicted relative difference of two grasps' Q_stress beyond which the model orders the pairs right at least 80 % of the time (inf: never)",
            ),
            c(
                "val_resolution_deformation",
                DataType::Float64,
                "-",
                "the same for Q_def",
            ),
        ],
    }
}

pub fn history_to_batch(h: &[EpochRecord]) -> RecordBatch {
    macro_rules! col {
        ($f:ident, $b:path) => {
            $b(&h.iter().map(|r| r.$f).collect::<Vec<_>>())
        };
    }
    RecordBatch::try_new(
        history_spec().schema(),
        vec![
            col!(epoch, build::u32s),
            col!(steps, build::u32s),
            col!(lr, build::f64s),
            col!(train_loss, build::f64s),
            col!(val_loss, build::f64s),
            col!(train_samples, build::u32s),
            col!(val_samples, build::u32s),
            col!(seconds, build::f64s),
            col!(val_tau_stress, build::f64s),
            col!(val_tau_deformation, build::f64s),
            col!(val_resolution_stress, build::f64s),
            col!(val_resolution_deformation, build::f64s),
        ],
    )
    .expect("history columns match the history schema")
}

pub fn history_from_batch(b: &RecordBatch) -> Result<Vec<EpochRecord>, access::AccessError> {
    let (epoch, steps, lr) = (
        access::u32s(b, "epoch")?,
        access::u32s(b, "steps")?,
        access::f64s(b, "lr")?,
    );
    let (tl, vl) = (access::f64s(b, "train_loss")?, access::f64s(b, "val_loss")?);
    let (ts, vs, sec) = (
        access::u32s(b, "train_samples")?,
        access::u32s(b, "val_samples")?,
        access::f64s(b, "seconds")?,
    );
    // histories written before the ranking columns have none
    let nan = || vec![f64::NAN; epoch.len()];
    let ts_tau = access::f64s(b, "val_tau_stress").unwrap_or_else(|_| nan());
    let td_tau = access::f64s(b, "val_tau_deformation").unwrap_or_else(|_| nan());
    let rs = access::f64s(b, "val_resolution_stress").unwrap_or_else(|_| nan());
    let rd = access::f64s(b, "val_resolution_deformation").unwrap_or_else(|_| nan());
    Ok((0..epoch.len())
        .map(|i| EpochRecord {
            epoch: epoch[i],
            steps: steps[i],
            lr: lr[i],
            train_loss: tl[i],
            val_loss: vl[i],
            train_samples: ts[i],
            val_samples: vs[i],
            seconds: sec[i],
            val_tau_stress: ts_tau[i],
            val_tau_deformation: td_tau[i],
            val_resolution_stress: rs[i],
            val_resolution_deformation: rd[i],
        })
        .collect())
}

/// Reads `DIR/history.parquet` (empty when absent).
pub fn load_history(dir: &Path) -> Result<Vec<EpochRecord>, NnError> {
    let p = dir.join(HISTORY_FILE);
    if !p.exists() {
        return Ok(vec![]);
    }
    let loc = defgrasp_core::Location::Path(p.clone());
    defgrasp_core::io::read_rows(&loc, &history_spec(), history_from_batch).map_err(|e| {
        NnError::File {
            path: p.display().to_string(),
            cause: e.to_string(),
        }
    })
}

/// The learning rate at `step` of `total` steps: exponential from `start` to `end`.
pub fn learning_rate(start: f64, end: f64, step: u64, total: u64) -> f64 {
    if total <= 1 {
        return start;
    }
    start * (end / start).powf(step as f64 / (total - 1) as f64)
}

/// What the training loop reports as it goes.
#[derive(Debug)]
pub enum Event<'a> {
    /// An epoch starts: its number (1-based) and how many optimiser steps it has.
    EpochStart { epoch: usize, steps: usize },
    /// An optimiser step finished: samples in it, its loss, the running mean over the epoch.
    Step {
        samples: usize,
        loss: f64,
        mean_loss: f64,
    },
    /// An epoch finished and was checkpointed.
    EpochEnd(&'a EpochRecord),
    /// A resumed run skips the steps (and samples) of the epoch its snapshot had done.
    Resumed { steps: usize, samples: usize },
}

/// Mean loss over `samples` without noise or gradients, `batch` samples per pass.
pub fn evaluate_loss(model: &GraspNet, data: &Dataset, samples: &[Sample], batch: usize) -> f64 {
    if samples.is_empty() {
        return f64::NAN;
    }
    tch::no_grad(|| {
        let mut sum = 0.0;
        let mut nodes = 0.0;
        for chunk in samples.chunks(batch.max(1)) {
            let (g, pos, force, t) = data.batch(chunk);
            let n = g.n_object() as f64;
            sum += model.loss(&g, &pos, &force, &t).double_value(&[]) * n;
            nodes += n;
        }
        sum / nodes
    })
}

/// What the validation split says of the model's ranking ([`ranking_check`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RankingCheck {
    /// Mean per-group Kendall τ-b of Q_stress and of Q_def (NaN without groups).
    pub tau_stress: f64,
    pub tau_deformation: f64,
    /// [`ranking_resolution`] of Q_stress and of Q_def.
    pub resolution_stress: f64,
    pub resolution_deformation: f64,
}

/// How well `model` ranks grasps: every row among `samples` at one substep, the largest in
/// `samples` (each row's last where its ramp is shorter), so the grasps of a group share the
/// force; per (object, modulus) group of at least 3 such rows, the Kendall τ-b between predicted
/// and true Q_stress (mean vertex stress) and Q_def (mean displacement norm), and the means over the
/// groups where τ is defined (NaN without any); over the pairs of every group, the
/// [`ranking_resolution`] of each.
pub fn ranking_check(model: &GraspNet, data: &Dataset, samples: &[Sample]) -> RankingCheck {
    use std::collections::BTreeMap;
    let top = samples.iter().map(|&(_, s)| s).max().unwrap_or(0);
    let last: BTreeMap<usize, usize> = samples
        .iter()
        .map(|&(r, _)| (r, top.min(data.forces[r].len().saturating_sub(1))))
        .collect();
    // (object, modulus) → (pred, true) Q_stress and Q_def per grasp
    type Qs = Vec<[f64; 4]>;
    let mut groups: BTreeMap<&(String, u64), Qs> = BTreeMap::new();
    tch::no_grad(|| {
        for (&r, &s) in &last {
            let (g, pos, force, t) = data.batch(&[(r, s)]);
            let p = model.predict(&g, &pos, &force);
            let k = Kind::Double;
            let norm_mean = |u: &Tensor| {
                u.to_kind(k)
                    .square()
                    .sum_dim_intlist([1i64].as_slice(), false, k)
                    .sqrt()
                    .mean(k)
                    .double_value(&[])
            };
            let q = [
                p.stress.to_kind(k).mean(k).double_value(&[]),
                t.narrow(1, 0, 1).to_kind(k).mean(k).double_value(&[]),
                norm_mean(&p.displacement),
                norm_mean(&t.narrow(1, 1, 3)),
            ];
            groups.entry(&data.groups[r]).or_default().push(q);
        }
    });
    let mean_tau = |pred: usize, truth: usize| {
        let taus: Vec<f64> = groups
            .values()
            .filter(|g| g.len() >= 3)
            .map(|g| {
                let col = |i: usize| g.iter().map(|q| q[i]).collect::<Vec<f64>>();
                defgrasp_eval::kendall::kendall_tau_b(&col(pred), &col(truth))
            })
            .filter(|t| t.is_finite())
            .collect();
        if taus.is_empty() {
            f64::NAN
        } else {
            taus.iter().sum::<f64>() / taus.len() as f64
        }
    };
    let resolution = |pred: usize, truth: usize| {
        let pairs: Vec<Vec<(f64, f64)>> = groups
            .values()
            .map(|g| g.iter().map(|q| (q[pred], q[truth])).collect())
            .collect();
        ranking_resolution(pairs.iter().map(Vec::as_slice))
    };
    RankingCheck {
        tau_stress: mean_tau(0, 1),
        tau_deformation: mean_tau(2, 3),
        resolution_stress: resolution(0, 1),
        resolution_deformation: resolution(2, 3),
    }
}

/// The fraction of pairs a model must order right for [`ranking_resolution`].
pub const RESOLUTION_CONFIDENCE: f64 = 0.8;

/// Pairs [`ranking_resolution`] needs beyond its threshold.
pub const RESOLUTION_MIN_PAIRS: usize = 10;

/// The relative difference of two Q values, |a − b| / ((|a| + |b|)/2) (0 when both are 0).
pub fn relative_difference(a: f64, b: f64) -> f64 {
    let m = 0.5 * (a.abs() + b.abs());
    if m > 0.0 { (a - b).abs() / m } else { 0.0 }
}

/// A model's ranking resolution from groups of (predicted, true) Q of grasps that share an object
/// and force. Every pair of grasps within a group whose true Q differ is ordered right or wrong
/// by the prediction; sorted by their predicted [`relative_difference`], widest first, the pairs
/// are read in windows of W = max([`RESOLUTION_MIN_PAIRS`], pairs/10) neighbours. The resolution
/// is the predicted difference of the widest pair of the first window that orders fewer than
/// [`RESOLUTION_CONFIDENCE`] of its pairs right (the smallest difference of all when none does):
/// two grasps the model predicts closer than this are within its noise, and a planner should
/// not prefer one to the other on its word. Infinite when the widest window already fails or
/// there are fewer than W pairs.
pub fn ranking_resolution<'a>(groups: impl Iterator<Item = &'a [(f64, f64)]>) -> f64 {
    let mut pairs: Vec<(f64, bool)> = Vec::new();
    for g in groups {
        for i in 0..g.len() {
            for j in i + 1..g.len() {
                let ((pa, ta), (pb, tb)) = (g[i], g[j]);
                let finite = pa.is_finite() && pb.is_finite() && ta.is_finite() && tb.is_finite();
                if ta == tb || !finite {
                    continue;
                }
                pairs.push((relative_difference(pa, pb), (pa - pb) * (ta - tb) > 0.0));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let w = RESOLUTION_MIN_PAIRS.max(pairs.len() / 10);
    if pairs.len() < w {
        return f64::INFINITY;
    }
    let mut right = pairs[..w].iter().filter(|p| p.1).count();
    for k in 0..=pairs.len() - w {
        if k > 0 {
            right = right - pairs[k - 1].1 as usize + pairs[k + w - 1].1 as usize;
        }
        if (right as f64) < RESOLUTION_CONFIDENCE * w as f64 {
            return if k == 0 { f64::INFINITY } else { pairs[k].0 };
        }
    }
    pairs[pairs.len() - 1].0
}

/// The seed of the noise of optimiser step `step` (0-based over the run) of a run seeded `seed`.
pub fn step_seed(seed: u64, step: u64) -> i64 {
    (seed ^ step.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15)) as i64
}

/// One optimiser step on the batch `chunk` (units of samples of one row each): its loss,
/// back-propagated, and Adam's step; with `split`, the encoder and processor pass in two halves
/// on two threads ([`SplitStep`]) when the batch has two graphs (ramps with the force at the
/// decoder, samples otherwise). Returns the loss and the object-node rows it is a mean over.
pub fn train_step(
    model: &GraspNet,
    data: &Dataset,
    chunk: &[Vec<Sample>],
    sets: Option<&ContrastSets>,
    split: Option<&mut SplitStep>,
    opt: &mut Adam,
) -> (Tensor, f64) {
    let (loss, n) = if model.config.force_at_decoder() {
        let units: Vec<&[Sample]> = chunk.iter().map(Vec::as_slice).collect();
        if let Some(split) = split.filter(|_| units.len() >= 2) {
            return split.step(model, data, &units, sets, opt);
        }
        let (g, pos, graph_of, force, t) = data.batch_shared(&units);
        let loss = model.noisy_loss_shared(&g, &pos, &graph_of, &force, &t, sets);
        (loss, t.size()[0] as f64)
    } else {
        let flat: Vec<Sample> = chunk.iter().flatten().copied().collect();
        if let Some(split) = split.filter(|_| flat.len() >= 2) {
            return split.step_plain(model, data, &flat, sets, opt);
        }
        let (g, pos, force, t) = data.batch(&flat);
        (
            model.noisy_loss(&g, &pos, &force, &t, sets),
            g.n_object() as f64,
        )
    };
    opt.backward_step(&loss);
    (loss, n)
}

/// Trains `model` in place from `state` up to `opts.epochs`, checkpointing into `dir` after
/// every epoch (and within one every `opts.checkpoint_seconds`); returns the whole history
/// (`history` holds the epochs of earlier runs). `adam` is the optimiser state of the
/// [`Resume`] the run continues, if any (Adam starts from zero moments without it).
#[allow(clippy::too_many_arguments)]
pub fn train(
    model: &mut GraspNet,
    data: &Dataset,
    train_samples: &[Sample],
    val_samples: &[Sample],
    opts: &TrainOptions,
    dir: &Path,
    mut state: TrainState,
    adam: Option<&HashMap<String, Tensor>>,
    mut history: Vec<EpochRecord>,
    on_event: &mut dyn FnMut(Event),
) -> Result<Vec<EpochRecord>, NnError> {
    let b = opts.batch_size.max(1);
    let k = opts.substeps_per_graph.max(1);
    // the grasp-contrast term compares grasps of one object, modulus and substep in a batch
    let contrast = model.config.rank_loss_weight > 0.0;
    let groups = contrast.then_some((data.groups.as_slice(), opts.grasps_per_set.unwrap_or(b)));
    let batches_of = |epoch: usize| epoch_batches(train_samples, k, b, groups, opts.seed, epoch);
    let scales = if contrast {
        contrast_scales(data, train_samples, model.config.heads)
    } else {
        vec![]
    };
    let total: u64 = (1..=opts.epochs).map(|e| batches_of(e).len() as u64).sum();
    let mut opt = Adam::new(&model.vs, opts.lr_start);
    if let Some(saved) = adam {
        opt.load_state(saved).map_err(|cause| NnError::File {
            path: dir.join(RESUME_FILE).display().to_string(),
            cause,
        })?;
    }
    let mut average = opts
        .weight_average
        .map(|d| WeightAverage::new(&model.vs, d));
    if let (Some(avg), Some(saved)) = (average.as_mut(), adam) {
        avg.load_state(saved).map_err(|cause| NnError::File {
            path: dir.join(RESUME_FILE).display().to_string(),
            cause,
        })?;
    }
    // on the CPU, each step's pass split between two threads (see `split`), whatever the
    // thread count, each with half of libtorch's threads; all of them for validation
    let threads = tch::get_num_threads().max(1) as usize;
    let mut split =
        (opts.split && model.device() == Device::Cpu).then(|| SplitStep::new(model, threads));
    let per_half = (threads / 2).max(1) as i32;
    let mut last_checkpoint = Instant::now();
    for epoch in state.epochs_done + 1..=opts.epochs {
        let t0 = Instant::now();
        let batches = batches_of(epoch);
        let steps_per_epoch = batches.len() as u64;
        on_event(Event::EpochStart {
            epoch,
            steps: steps_per_epoch as usize,
        });
        // a run resumed within this epoch skips the steps its snapshot had done
        let skip = state.epoch_steps as usize;
        if skip > 0 {
            on_event(Event::Resumed {
                steps: skip,
                samples: batches.iter().take(skip).flatten().map(Vec::len).sum(),
            });
        }
        let (mut sum, mut nodes) = (state.epoch_loss_sum, state.epoch_loss_nodes);
        let seconds_before = state.epoch_seconds;
        if split.is_some() {
            tch::set_num_threads(per_half);
        }
        for (i, chunk) in batches.iter().enumerate().skip(skip) {
            opt.lr = learning_rate(opts.lr_start, opts.lr_end, state.steps_done, total);
            tch::manual_seed(step_seed(opts.seed, state.steps_done));
            let sets = contrast.then(|| contrast_sets(data, chunk, &scales));
            let (loss, n) = train_step(model, data, chunk, sets.as_ref(), split.as_mut(), &mut opt);
            if let Some(avg) = average.as_mut() {
                avg.update();
            }
            let l = loss.double_value(&[]);
            sum += l * n;
            nodes += n;
            state.steps_done += 1;
            state.epoch_steps += 1;
            on_event(Event::Step {
                samples: chunk.iter().map(Vec::len).sum(),
                loss: l,
                mean_loss: sum / nodes,
            });
            let more = (i as u64) + 1 < steps_per_epoch;
            if more && last_checkpoint.elapsed().as_secs_f64() >= opts.checkpoint_seconds {
                state.epoch_loss_sum = sum;
                state.epoch_loss_nodes = nodes;
                state.epoch_seconds = seconds_before + t0.elapsed().as_secs_f64();
                save_resume(model, &opt, average.as_ref(), &state, dir)?;
                state.save(dir)?;
                last_checkpoint = Instant::now();
            }
        }
        tch::set_num_threads(threads as i32);
        // validated and saved with the averaged weights, trained on with its own
        if let Some(avg) = average.as_mut() {
            avg.swap();
        }
        let val_loss = evaluate_loss(model, data, val_samples, 4 * b);
        let check = ranking_check(model, data, val_samples);
        state.epochs_done = epoch;
        state.seed = opts.seed;
        state.epoch_steps = 0;
        state.epoch_loss_sum = 0.0;
        state.epoch_loss_nodes = 0.0;
        state.epoch_seconds = 0.0;
        let rec = EpochRecord {
            epoch: epoch as u32,
            steps: state.steps_done as u32,
            lr: learning_rate(
                opts.lr_start,
                opts.lr_end,
                state.steps_done.saturating_sub(1),
                total,
            ),
            train_loss: if nodes > 0.0 { sum / nodes } else { f64::NAN },
            val_loss,
            train_samples: train_samples.len() as u32,
            val_samples: val_samples.len() as u32,
            seconds: seconds_before + t0.elapsed().as_secs_f64(),
            val_tau_stress: check.tau_stress,
            val_tau_deformation: check.tau_deformation,
            val_resolution_stress: check.resolution_stress,
            val_resolution_deformation: check.resolution_deformation,
        };
        history.push(rec);
        checkpoint(model, dir, &state, &history)?;
        if let Some(avg) = average.as_mut() {
            avg.swap();
        }
        save_resume(model, &opt, average.as_ref(), &state, dir)?;
        last_checkpoint = Instant::now();
        on_event(Event::EpochEnd(history.last().expect("just pushed")));
    }
    // the model leaves holding the weights it was saved with
    if let Some(avg) = average.as_mut() {
        avg.swap();
    }
    Ok(history)
}

/// A run's snapshot read back from [`RESUME_FILE`]: where it stood and Adam's state.
pub struct Resume {
    pub state: TrainState,
    pub adam: HashMap<String, Tensor>,
}

/// Writes [`RESUME_FILE`] atomically: the model's weights (`model.<name>`), Adam's state and
/// `state` as JSON bytes (`run.state`).
fn save_resume(
    model: &GraspNet,
    opt: &Adam,
    average: Option<&WeightAverage>,
    state: &TrainState,
    dir: &Path,
) -> Result<(), NnError> {
    let mut named: Vec<(String, Tensor)> = model
        .vs
        .variables()
        .into_iter()
        .map(|(k, t)| (format!("model.{k}"), t))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.extend(opt.state());
    if let Some(avg) = average {
        named.extend(avg.state());
    }
    let json = serde_json::to_vec(state).expect("state serialises");
    named.push(("run.state".into(), Tensor::from_slice(&json)));
    write_atomic(&dir.join(RESUME_FILE), |p| {
        Tensor::write_safetensors(&named, p).map_err(|e| NnError::File {
            path: p.display().to_string(),
            cause: e.to_string(),
        })
    })
}

/// Reads `dir`'s [`RESUME_FILE`], if there is one, into `model` (its weights) and returns the
/// rest; `None` for a directory written before the file existed.
pub fn load_resume(model: &mut GraspNet, dir: &Path) -> Result<Option<Resume>, NnError> {
    let p = dir.join(RESUME_FILE);
    if !p.exists() {
        return Ok(None);
    }
    let bad = |cause: String| NnError::File {
        path: p.display().to_string(),
        cause,
    };
    let mut saved: HashMap<String, Tensor> = Tensor::read_safetensors(&p)
        .map_err(|e| bad(e.to_string()))?
        .into_iter()
        .collect();
    let json = saved
        .remove("run.state")
        .ok_or_else(|| bad("no run.state".into()))?;
    let json: Vec<u8> = Vec::<u8>::try_from(&json).map_err(|e| bad(e.to_string()))?;
    let state: TrainState = serde_json::from_slice(&json).map_err(|e| bad(e.to_string()))?;
    tch::no_grad(|| -> Result<(), NnError> {
        for (name, mut var) in model.vs.variables() {
            let w = saved
                .remove(&format!("model.{name}"))
                .ok_or_else(|| bad(format!("no weights for '{name}'")))?;
            if w.size() != var.size() {
                return Err(bad(format!(
                    "'{name}' has shape {:?}, the model {:?}",
                    w.size(),
                    var.size()
                )));
            }
            var.copy_(&w.to_device(var.device()).to_kind(var.kind()));
        }
        Ok(())
    })?;
    Ok(Some(Resume { state, adam: saved }))
}

/// Writes the model, `state.json`, `history.parquet` and `loss.png` into `dir`.
pub fn checkpoint(
    model: &GraspNet,
    dir: &Path,
    state: &TrainState,
    history: &[EpochRecord],
) -> Result<(), NnError> {
    model.save(dir)?;
    let loc = defgrasp_core::Location::Path(dir.join(HISTORY_FILE));
    defgrasp_core::io::write_table(&loc, &history_to_batch(history)).map_err(|e| {
        NnError::File {
            path: loc.display(),
            cause: e.to_string(),
        }
    })?;
    let png = dir.join(PLOT_FILE);
    write_atomic(&png, |p| plot_history(history, p))?;
    let png = dir.join(LEARNING_PLOT_FILE);
    write_atomic(&png, |p| plot_learning_curve(history, p))?;
    state.save(dir)
}

/// Draws the learning curve as a PNG: the validation ranking τ (stress, deformation) against
/// the training wall time so far (s), one point per epoch, so a user sees what more time buys.
pub fn plot_learning_curve(history: &[EpochRecord], path: &Path) -> Result<(), NnError> {
    let mut elapsed = 0.0;
    let (mut ts, mut td) = (Vec::new(), Vec::new());
    for r in history {
        elapsed += r.seconds;
        ts.push((elapsed, r.val_tau_stress));
        td.push((elapsed, r.val_tau_deformation));
    }
    defgrasp_eval::plot::line_plot(
        path,
        "learning curve: ranking of held-out grasps at the largest force",
        "training wall time (s)",
        "mean per-object Kendall τ",
        &[("τ stress", ts), ("τ deformation", td)],
    )
    .map_err(|e| NnError::File {
        path: path.display().to_string(),
        cause: format!("plotting: {e}"),
    })
}

/// Draws the training and validation loss per epoch (log scale) as a PNG.
pub fn plot_history(history: &[EpochRecord], path: &Path) -> Result<(), NnError> {
    let series = |f: fn(&EpochRecord) -> f64| -> Vec<(f64, f64)> {
        history
            .iter()
            .map(|r| (r.epoch as f64, f(r)))
            .filter(|(_, v)| v.is_finite() && *v > 0.0)
            .collect()
    };
    let mut lines = vec![("train", series(|r| r.train_loss))];
    let val = series(|r| r.val_loss);
    if !val.is_empty() {
        lines.push(("validation", val));
    }
    defgrasp_eval::plot::line_plot_log_y(
        path,
        "training and validation loss",
        "epoch",
        "loss (normalised MSE)",
        &lines,
    )
    .map_err(|e| NnError::File {
        path: path.display().to_string(),
        cause: format!("plotting: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_decays_exponentially_from_start_to_end() {
        assert_eq!(learning_rate(5e-5, 1e-6, 0, 100), 5e-5);
        assert!((learning_rate(5e-5, 1e-6, 99, 100) - 1e-6).abs() < 1e-18);
        let mid = learning_rate(5e-5, 1e-6, 50, 101);
        assert!(
            (mid - (5e-5f64 * 1e-6).sqrt()).abs() < 1e-15,
            "geometric mean halfway"
        );
    }

    #[test]
    fn history_round_trips_and_plots() {
        let h: Vec<EpochRecord> = (1..=3)
            .map(|e| EpochRecord {
                epoch: e,
                steps: 10 * e,
                lr: 1e-4,
                train_loss: 1.0 / e as f64,
                val_loss: if e == 2 { f64::NAN } else { 2.0 / e as f64 },
                train_samples: 10,
                val_samples: 5,
                seconds: 0.5,
                val_tau_stress: 0.1 * e as f64,
                val_tau_deformation: f64::NAN,
                val_resolution_stress: f64::INFINITY,
                val_resolution_deformation: 0.25,
            })
            .collect();
        let back = history_from_batch(&history_to_batch(&h)).unwrap();
        assert_eq!(back.len(), 3);
        assert_eq!(back[2].steps, 30);
        assert!(back[1].val_loss.is_nan());
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("loss.png");
        plot_history(&h, &png).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
        let curve = dir.path().join("learning.png");
        plot_learning_curve(&h, &curve).unwrap();
        assert!(std::fs::metadata(&curve).unwrap().len() > 1000);
        assert!((back[2].val_tau_stress - 0.3).abs() < 1e-12);
        assert!(back[2].val_resolution_stress.is_infinite());
        assert_eq!(back[2].val_resolution_deformation, 0.25);
    }

    #[test]
    fn ranking_resolution_is_the_gap_beyond_which_pairs_are_ordered_right() {
        // one group: predicted Q = true Q except that the two closest grasps swap, so every pair
        // is ordered right but (0.50, 0.51), predicted 2 % apart; 15 pairs in windows of 10,
        // each at least 9 of 10 right: the resolution is the smallest gap, 0.02
        let truth = [1.0, 2.0, 3.0, 4.0, 0.50, 0.51];
        let pred = [1.0, 2.0, 3.0, 4.0, 0.51, 0.50];
        let g: Vec<(f64, f64)> = pred.iter().copied().zip(truth).collect();
        let r = ranking_resolution(std::iter::once(g.as_slice()));
        assert!((r - relative_difference(0.51, 0.50)).abs() < 1e-12, "{r}");
        // a model that orders every pair backwards never reaches 80 %
        let back: Vec<(f64, f64)> = truth.iter().map(|&t| (-t, t)).collect();
        assert!(ranking_resolution(std::iter::once(back.as_slice())).is_infinite());
        // right only where the predicted gap is large (across two clusters, about 2/3 apart),
        // wrong within them (under 1 %): the first failing window starts among the wide pairs
        let mut g = Vec::new();
        for i in 0..10 {
            // wide pairs across two groups of values (right), close pairs within them (wrong)
            g.push((1.0 + 0.001 * i as f64, 1.0 - 0.001 * i as f64));
            g.push((2.0 + 0.001 * i as f64, 2.0 - 0.001 * i as f64));
        }
        let r = ranking_resolution(std::iter::once(g.as_slice()));
        assert!(r > 0.3 && r < 0.7, "{r}");
        // fewer than RESOLUTION_MIN_PAIRS pairs: no resolution
        let few = [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)];
        assert!(ranking_resolution(std::iter::once(few.as_slice())).is_infinite());
    }

    #[test]
    fn substep_ranges_parse_and_select_one_based_steps() {
        let r = SubstepRange::parse("41..50").unwrap();
        assert_eq!(
            r,
            SubstepRange {
                first: 41,
                last: 50
            }
        );
        assert!(!r.contains(39) && r.contains(40) && r.contains(49) && !r.contains(50));
        assert_eq!(
            SubstepRange::parse("50").unwrap(),
            SubstepRange {
                first: 50,
                last: 50
            }
        );
        assert_eq!(SubstepRange::parse("41..=50").unwrap(), r);
        let open = SubstepRange::parse("45..").unwrap();
        assert!(open.contains(44) && open.contains(1000) && !open.contains(43));
        assert!(SubstepRange::parse("..3").unwrap().contains(0));
        for bad in ["0", "0..4", "9..3", "x", "3..y", ""] {
            assert!(SubstepRange::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn subsets_are_seeded_and_bounded() {
        let s: Vec<Sample> = (0..50).map(|i| (i, 0)).collect();
        assert_eq!(subset(&s, 100, 0, "k"), s);
        let a = subset(&s, 10, 3, "k");
        assert_eq!(a.len(), 10);
        assert_eq!(a, subset(&s, 10, 3, "k"));
        assert_ne!(a, subset(&s, 10, 4, "k"));
    }

    #[test]
    fn epoch_units_group_a_rows_substeps_and_keep_the_plain_order_at_one() {
        // 7 rows × 23 substeps, shuffled
        let s: Vec<Sample> = (0..7).flat_map(|r| (0..23).map(move |k| (r, k))).collect();
        let one = epoch_units(&s, 1, 5, 2);
        let mut plain = s.clone();
        plain.shuffle(&mut rng::stream(5, "epoch-2"));
        assert_eq!(
            one.iter().map(|u| u[0]).collect::<Vec<_>>(),
            plain,
            "one sample per unit is the shuffled order the loop always used"
        );
        let units = epoch_units(&s, 10, 5, 2);
        assert_eq!(units.len(), 7 * 3, "23 substeps make units of 10, 10 and 3");
        assert!(
            units
                .iter()
                .all(|u| u.len() <= 10 && u.iter().all(|x| x.0 == u[0].0))
        );
        let mut all: Vec<Sample> = units.into_iter().flatten().collect();
        all.sort_unstable();
        assert_eq!(all, s, "every sample once");
        assert_ne!(epoch_units(&s, 10, 5, 3), epoch_units(&s, 10, 5, 2));
    }

    #[test]
    fn group_batches_hold_sets_of_one_object_and_modulus_at_shared_substeps() {
        // rows 0-4 one group, 5-7 another; 20 substeps each but row 2, whose ramp stopped at 12
        let groups: Vec<(String, u64)> = (0..8)
            .map(|r| (if r < 5 { "a" } else { "b" }.to_string(), 7))
            .collect();
        let s: Vec<Sample> = (0..8)
            .flat_map(|r| (0..if r == 2 { 12 } else { 20 }).map(move |k| (r, k)))
            .collect();
        let steps = |u: &Vec<Sample>| {
            u.iter()
                .map(|x| x.1)
                .collect::<std::collections::BTreeSet<_>>()
        };
        for (b, set) in [(2, 2), (4, 4), (4, 2)] {
            let batches = epoch_batches(&s, 4, b, Some((&groups, set)), 9, 1);
            let mut all: Vec<Sample> = batches.iter().flatten().flatten().copied().collect();
            all.sort_unstable();
            assert_eq!(all, s, "every sample once");
            let mut paired = 0;
            for batch in &batches {
                assert!(batch.len() <= b && batch.iter().all(|u| !u.is_empty() && u.len() <= 4));
                assert!(
                    batch.iter().all(|u| u.iter().all(|x| x.0 == u[0].0)),
                    "a unit is one row"
                );
                for g in ["a", "b"] {
                    let of: Vec<&Vec<Sample>> =
                        batch.iter().filter(|u| groups[u[0].0].0 == g).collect();
                    // two units of a group in a batch are of one set, at the same substeps
                    // (row 2 at those of them it has), or of two, at other substeps
                    for (i, u) in of.iter().enumerate() {
                        for v in &of[i + 1..] {
                            let (a, c) = (steps(u), steps(v));
                            let same = a.is_subset(&c) || c.is_subset(&a);
                            assert!(same || a.is_disjoint(&c), "{a:?} and {c:?}");
                            paired += usize::from(same);
                        }
                    }
                }
            }
            assert!(paired > 0);
            assert_eq!(batches, epoch_batches(&s, 4, b, Some((&groups, set)), 9, 1));
            assert_ne!(batches, epoch_batches(&s, 4, b, Some((&groups, set)), 9, 2));
            if set == b {
                // sets of the batch size: most steps compare the grasps of one group (only the
                // groups' remainders share a step)
                let single = batches
                    .iter()
                    .filter(|p| p.iter().all(|u| groups[u[0].0] == groups[p[0][0].0]))
                    .count();
                assert!(2 * single > batches.len(), "{single} of {}", batches.len());
            }
        }
        // sets of 2 in batches of 4: some step holds both groups
        let mixed = epoch_batches(&s, 4, 4, Some((&groups, 2)), 9, 1);
        assert!(
            mixed
                .iter()
                .any(|p| p.iter().any(|u| groups[u[0].0] != groups[p[0][0].0]))
        );
        // without groups: the plain units in runs of the batch size
        let plain = epoch_batches(&s, 4, 2, None, 9, 1);
        let units = epoch_units(&s, 4, 9, 1);
        assert_eq!(plain.concat(), units);
        assert!(plain.iter().all(|b| b.len() <= 2));
    }

    #[test]
    fn group_subsets_keep_a_groups_grasps_at_a_substep_together() {
        let groups: Vec<(String, u64)> = (0..6).map(|r| (format!("o{}", r % 2), 1)).collect();
        let s: Vec<Sample> = (0..6).flat_map(|r| (0..10).map(move |k| (r, k))).collect();
        assert_eq!(subset_by_group(&s, 100, &groups, 0, "k"), s);
        let a = subset_by_group(&s, 20, &groups, 3, "k");
        // sets of 3 rows: 6 whole sets fit in 20
        assert_eq!(a.len(), 18);
        for &(r, k) in &a {
            let mates = (0..6).filter(|q| q % 2 == r % 2);
            assert!(mates.into_iter().all(|q| a.contains(&(q, k))));
        }
        assert_eq!(a, subset_by_group(&s, 20, &groups, 3, "k"));
        assert_ne!(a, subset_by_group(&s, 20, &groups, 4, "k"));
    }

    #[test]
    fn contrast_scales_are_the_mean_within_set_variance_of_ln_q() {
        use crate::config::Heads;
        use defgrasp_testkit::graphs::{BoxSpec, box_graph};
        let spec = BoxSpec::default();
        let rows: Vec<GraphRow> = (0..3).map(|k| box_graph(&spec, k)).collect();
        let data = Dataset::new(&rows, Device::Cpu).unwrap();
        let samples: Vec<Sample> = (0..3).flat_map(|r| [(r, 0), (r, 1)]).collect();
        let got = contrast_scales(&data, &samples, Heads::Both);
        // by hand, from the rows: two sets (substeps 1 and 2) of three grasps
        let ln_q = |r: &GraphRow, s: usize| {
            let n = r.stress[s].len() as f64;
            let qs = r.stress[s].iter().map(|&x| f64::from(x)).sum::<f64>() / n;
            let qd = r.displacement[s]
                .iter()
                .map(|u| u.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt())
                .sum::<f64>()
                / n;
            [(qs + 1.0).ln(), (qd + 1e-6).ln()]
        };
        let mut want = [0.0; 2];
        for s in 0..2 {
            let q: Vec<[f64; 2]> = rows.iter().map(|r| ln_q(r, s)).collect();
            for h in 0..2 {
                let m = q.iter().map(|v| v[h]).sum::<f64>() / 3.0;
                want[h] += q.iter().map(|v| (v[h] - m).powi(2)).sum::<f64>() / 3.0 / 2.0;
            }
        }
        for h in 0..2 {
            assert!(want[h] > 0.0);
            assert!(
                (got[h] - want[h]).abs() < 1e-6 * want[h],
                "{got:?} vs {want:?}"
            );
        }
        assert_eq!(
            contrast_scales(&data, &samples, Heads::StressOnly),
            vec![got[0]]
        );
        // no set of two: nothing to scale by
        assert_eq!(
            contrast_scales(&data, &[(0, 0), (1, 1)], Heads::Both),
            vec![1.0, 1.0]
        );
    }
}
