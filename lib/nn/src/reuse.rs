//! Inference that computes only what a grasp changes.
//!
//! The object's part of the graph (its node and mesh-edge features) is the same in every grasp
//! of the object at one Young's modulus, and a message-passing block moves information one edge.
//! So after block k, an object node more than k edges from every gripper node has the latent it
//! would have with no gripper at all, and a gripper node more than L − k edges from the object
//! can no longer reach an output. [`ObjectCache`] holds the object's latents without a gripper
//! at every level (one pass per object and modulus); [`GraspNet::predict_reusing`] then
//! updates, in block k, only the object nodes within k edges of the gripper, the gripper nodes
//! within L − k edges of the object, and the edges into them
//! ([`crate::model::EncodeProcessDecode::forward_reusing`]).
//!
//! The outputs are those of [`GraspNet::predict`] up to floating-point rounding: the same
//! function, with each edge sum taken in the full pass's order, but some products are computed
//! on other row sets (float32 on the cuboid's 100 antipodal grasps in `make bench-nn`: relative
//! mean difference 1.3e-5 in stress, 1.8e-6 in displacement). On antipodal grasps of the
//! default family with the paper preset a grasp runs 60–72 % of a full pass's edge updates
//! (`make bench-nn` prints the fractions and times). It applies
//! when the force is a contact-edge feature (the paper's design) and no mesh edge joins the
//! object to the gripper; otherwise [`GraspNet::predict_reusing`] runs full passes. Several
//! samples of one object go through one pass: their rows are interleaved by distance, so each
//! block's work is still two prefixes of the rows.

use defgrasp_core::schema::graphs::GraphRow;
use tch::{Device, Kind, Tensor};

use crate::config::ForcePlacement;
use crate::graph::GraphInput;
use crate::model::{ObjectLatents, ReusePlan, weight_kind};
use crate::net::{GraspNet, NnError, Prediction};

/// What an object's latents depend on: its nodes and mesh edges and its modulus.
#[derive(Debug, Clone, PartialEq)]
struct ObjectKey {
    youngs_modulus: f64,
    node_type: Vec<u8>,
    position: Vec<[f64; 3]>,
    /// Mesh edges between object nodes, in row order.
    edges: Vec<[u32; 2]>,
}

fn object_key(row: &GraphRow) -> ObjectKey {
    let no = row.n_object as usize;
    ObjectKey {
        youngs_modulus: row.youngs_modulus,
        node_type: row.node_type[..no.min(row.node_type.len())].to_vec(),
        position: row.position[..no.min(row.position.len())].to_vec(),
        edges: row
            .mesh_edges
            .iter()
            .filter(|e| (e[0] as usize) < no && (e[1] as usize) < no)
            .copied()
            .collect(),
    }
}

/// An object's latents without a gripper (see the module docs), for the rows whose object part
/// and modulus match the row it was built from.
#[derive(Debug)]
pub struct ObjectCache {
    key: ObjectKey,
    latents: ObjectLatents,
}

/// A row laid out for reuse: the [`ReusePlan`] and which of the row's gripper nodes and directed
/// mesh edges (in [`GraphInput::from_row`] order) feed it, in the plan's order.
#[derive(Debug)]
pub struct GraspPlan {
    pub plan: ReusePlan,
    /// (Ng,) node indices of the row.
    pub gripper_nodes: Tensor,
    /// (Eg,) directed mesh-edge indices of the row.
    pub gripper_edges: Tensor,
    /// Fraction of a full pass's edge updates (all blocks, all directed edges) this layout runs.
    pub edge_work: f64,
    /// Fraction of a full pass's node updates this layout runs.
    pub node_work: f64,
}

/// Edge counts from every node set `sources` over the undirected mesh and contact edges
/// (`usize::MAX` where unreachable).
fn hops_from(adj: &[Vec<usize>], sources: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut dist = vec![usize::MAX; adj.len()];
    let mut queue = std::collections::VecDeque::new();
    for s in sources {
        dist[s] = 0;
        queue.push_back(s);
    }
    while let Some(i) = queue.pop_front() {
        for &j in &adj[i] {
            if dist[j] == usize::MAX {
                dist[j] = dist[i] + 1;
                queue.push_back(j);
            }
        }
    }
    dist
}

/// `counts[k]` = how many of `keys` are ≤ k, for k = 0..=max_k.
fn within(keys: impl Iterator<Item = usize>, max_k: usize) -> Vec<i64> {
    let mut counts = vec![0i64; max_k + 1];
    for d in keys {
        if d <= max_k {
            counts[d] += 1;
        }
    }
    for k in 1..=max_k {
        counts[k] += counts[k - 1];
    }
    counts
}

fn long(v: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(v).to_kind(Kind::Int64).to_device(device)
}

/// The layout of one pass over the graphs `rows` (samples of one object at one modulus; a row
/// may appear several times, e.g. at several forces) for a network of `blocks` message-passing
/// blocks, or `None` when in some row a mesh edge joins an object node to a gripper node or a
/// contact edge has no object end (those rows run full passes). The rows must have passed
/// [`GraphInput::from_row`]'s checks. The features the plan selects from are the rows' features
/// concatenated in order (nodes, directed mesh edges and directed contact edges); its outputs are
/// the rows' object vertices, row by row.
pub fn plan(rows: &[&GraphRow], blocks: usize, device: Device) -> Option<GraspPlan> {
    let no = rows.first()?.n_object as usize;
    let mut from_object = Vec::with_capacity(rows.len());
    let mut from_gripper = Vec::with_capacity(rows.len());
    for row in rows {
        let n = row.node_type.len();
        let is_obj = |i: u32| (i as usize) < no;
        if row.n_object as usize != no
            || row.mesh_edges.iter().any(|e| is_obj(e[0]) != is_obj(e[1]))
            || row
                .contact_edges
                .iter()
                .any(|e| !is_obj(e[0]) && !is_obj(e[1]))
        {
            return None;
        }
        let mut adj = vec![Vec::new(); n];
        for e in row.mesh_edges.iter().chain(&row.contact_edges) {
            adj[e[0] as usize].push(e[1] as usize);
            adj[e[1] as usize].push(e[0] as usize);
        }
        from_object.push(hops_from(&adj, 0..no));
        from_gripper.push(hops_from(&adj, no..n));
    }
    let k_rows = rows.len();

    // object rows of every sample by hops from its gripper, then sample, then vertex
    let mut obj: Vec<(usize, usize)> = (0..k_rows)
        .flat_map(|k| (0..no).map(move |v| (k, v)))
        .collect();
    // (every sort key below is unique, so an unstable sort gives the one order)
    obj.sort_unstable_by_key(|&(k, v)| (from_gripper[k][v], k, v));
    let mut row_of = vec![vec![0i64; no]; k_rows];
    for (r, &(k, v)) in obj.iter().enumerate() {
        row_of[k][v] = r as i64;
    }
    // object directed edges, indexed as in the object-only graph (pair c → 2c and 2c + 1);
    // (sample, cache index, sender, receiver)
    let mut oe: Vec<(usize, usize, usize, usize)> = Vec::new();
    for (k, row) in rows.iter().enumerate() {
        let mut c = 0;
        for e in row.mesh_edges.iter().filter(|e| (e[0] as usize) < no) {
            let (a, b) = (e[0] as usize, e[1] as usize);
            oe.push((k, c, a, b));
            oe.push((k, c + 1, b, a));
            c += 2;
        }
    }
    // by receiver within each distance (scatter-adds into consecutive rows), edges into one
    // receiver in their original order (so its sum is taken in the full pass's order)
    oe.sort_unstable_by_key(|&(k, c, _, r)| (from_gripper[k][r], row_of[k][r], c));

    // gripper rows within L edges of the object, by hops, then sample, then index
    let mut grip: Vec<(usize, usize)> = Vec::new();
    for (k, row) in rows.iter().enumerate() {
        grip.extend(
            (no..row.node_type.len())
                .filter(|&i| from_object[k][i] <= blocks)
                .map(|i| (k, i)),
        );
    }
    grip.sort_unstable_by_key(|&(k, i)| (from_object[k][i], k, i));
    let mut grip_row: Vec<Vec<i64>> = rows
        .iter()
        .map(|r| vec![i64::MAX; r.node_type.len()])
        .collect();
    for (r, &(k, i)) in grip.iter().enumerate() {
        grip_row[k][i] = r as i64;
    }
    // offsets of each sample's nodes, directed mesh edges and directed contact edges in the
    // concatenated features
    let (mut node_off, mut mesh_off) = (vec![0usize; k_rows], vec![0usize; k_rows]);
    for k in 1..k_rows {
        node_off[k] = node_off[k - 1] + rows[k - 1].node_type.len();
        mesh_off[k] = mesh_off[k - 1] + 2 * rows[k - 1].mesh_edges.len();
    }
    // gripper directed edges whose receiver a block still updates (within L − 1 edges);
    // (sample, feature index, sender, receiver)
    let mut ge: Vec<(usize, usize, usize, usize)> = Vec::new();
    for (k, row) in rows.iter().enumerate() {
        for (j, e) in row.mesh_edges.iter().enumerate() {
            let (a, b) = (e[0] as usize, e[1] as usize);
            if a < no {
                continue;
            }
            for (idx, s, r) in [(2 * j, a, b), (2 * j + 1, b, a)] {
                if from_object[k][r] < blocks {
                    ge.push((k, mesh_off[k] + idx, s, r));
                }
            }
        }
    }
    ge.sort_unstable_by_key(|&(k, idx, _, r)| (from_object[k][r], grip_row[k][r], idx));

    // contact edges join object rows 1 edge from the gripper (the first object_within[1]) to
    // gripper rows 1 edge from the object (the first gripper_within[1]); they index the
    // concatenation of those two sets of rows
    let contact_objects = obj
        .iter()
        .filter(|&&(k, v)| from_gripper[k][v] <= 1)
        .count() as i64;
    let node_row = |k: usize, v: usize| -> i64 {
        if v < no {
            row_of[k][v]
        } else {
            contact_objects + grip_row[k][v]
        }
    };
    let (mut cs, mut cr) = (Vec::new(), Vec::new());
    for (k, row) in rows.iter().enumerate() {
        for e in &row.contact_edges {
            let (a, b) = (node_row(k, e[0] as usize), node_row(k, e[1] as usize));
            cs.extend([a, b]);
            cr.extend([b, a]);
        }
    }
    let object_within = within(obj.iter().map(|&(k, v)| from_gripper[k][v]), blocks + 1);
    let object_edges_within = within(oe.iter().map(|x| from_gripper[x.0][x.3]), blocks + 1);
    let gripper_within = within(grip.iter().map(|&(k, i)| from_object[k][i]), blocks);
    let gripper_edges_within = within(ge.iter().map(|x| from_object[x.0][x.3]), blocks);
    let (mut edges_run, mut nodes_run) = (0i64, 0i64);
    for b in 1..=blocks {
        edges_run += object_edges_within[b] + gripper_edges_within[blocks - b] + cs.len() as i64;
        nodes_run += object_within[b] + gripper_within[blocks - b];
    }
    let full_edges: usize = rows
        .iter()
        .map(|r| 2 * (r.mesh_edges.len() + r.contact_edges.len()) * blocks)
        .sum();
    let full_nodes: usize = rows.iter().map(|r| r.node_type.len() * blocks).sum();
    let collect =
        |f: &dyn Fn(usize) -> i64, n: usize| long(&(0..n).map(f).collect::<Vec<_>>(), device);
    let plan = ReusePlan {
        object_rows: collect(&|r| obj[r].1 as i64, obj.len()),
        row_of_vertex: collect(&|i| row_of[i / no][i % no], k_rows * no),
        object_within,
        object_edges: collect(&|e| oe[e].1 as i64, oe.len()),
        object_senders: collect(&|e| row_of[oe[e].0][oe[e].2], oe.len()),
        object_receivers: collect(&|e| row_of[oe[e].0][oe[e].3], oe.len()),
        object_edges_within,
        gripper_within,
        gripper_senders: collect(&|e| grip_row[ge[e].0][ge[e].2], ge.len()),
        gripper_receivers: collect(&|e| grip_row[ge[e].0][ge[e].3], ge.len()),
        gripper_edges_within,
        contact_senders: long(&cs, device),
        contact_receivers: long(&cr, device),
    };
    Some(GraspPlan {
        plan,
        gripper_nodes: collect(&|r| (node_off[grip[r].0] + grip[r].1) as i64, grip.len()),
        gripper_edges: collect(&|e| ge[e].1 as i64, ge.len()),
        edge_work: edges_run as f64 / (full_edges as f64).max(1.0),
        node_work: nodes_run as f64 / (full_nodes as f64).max(1.0),
    })
}

impl GraspNet {
    /// Whether the object's latents can be shared by its grasps: the force must not be a node
    /// feature, no global latent may carry the grasp to every node, and no node feature may
    /// depend on the grasp ([`crate::config::FeatureConfig::grasp_frame`]).
    pub fn reuses_object(&self) -> bool {
        self.config.features.force_placement == ForcePlacement::ContactEdges
            && !self.config.prunes_input()
            && !self.config.features.grasp_frame
            && !self.config.features.hand_frame
    }

    /// The latents of `row`'s object alone (one pass over its nodes and mesh edges).
    pub fn object_cache(&self, row: &GraphRow) -> Result<ObjectCache, NnError> {
        let key = object_key(row);
        let object_row = GraphRow {
            object_id: row.object_id.clone(),
            grasp_id: row.grasp_id,
            youngs_modulus: row.youngs_modulus,
            poisson_ratio: row.poisson_ratio,
            pose: row.pose,
            finger_q: row.finger_q,
            n_object: row.n_object,
            node_type: key.node_type.clone(),
            position: key.position.clone(),
            direction: row.direction[..key.node_type.len()].to_vec(),
            mesh_edges: key.edges.clone(),
            ..GraphRow::default()
        };
        let device = self.device();
        let g = GraphInput::from_row(&object_row, device)?;
        let pos = GraphInput::positions(&object_row, device);
        let f = self.features(&g, &pos, &Tensor::zeros([1], (Kind::Float, device)));
        let k = weight_kind(&self.net);
        let node = self.norms.node.normalize(&f.node).to_kind(k);
        let mesh = self.norms.mesh_edge.normalize(&f.mesh_edge).to_kind(k);
        let latents = tch::no_grad(|| {
            self.net
                .object_latents(&node, &mesh, &g.mesh_senders, &g.mesh_receivers)
        });
        Ok(ObjectCache { key, latents })
    }

    /// Predictions for `samples` (a row and its total grasp force, N), in order, with the
    /// samples of each run of one object and modulus in one pass that reuses `cache` (built there
    /// when it holds another object). Rows the reuse does not apply to (see the module docs) run
    /// [`GraspNet::predict`]. Inference only.
    pub fn predict_reusing(
        &self,
        cache: &mut Option<ObjectCache>,
        samples: &[(&GraphRow, f32)],
    ) -> Result<Vec<Prediction>, NnError> {
        let mut out = Vec::with_capacity(samples.len());
        let mut start = 0;
        while start < samples.len() {
            let key = object_key(samples[start].0);
            let mut end = start + 1;
            while end < samples.len()
                && (std::ptr::eq(samples[end].0, samples[end - 1].0)
                    || object_key(samples[end].0) == key)
            {
                end += 1;
            }
            out.extend(self.predict_one_object(cache, key, &samples[start..end])?);
            start = end;
        }
        Ok(out)
    }

    /// [`GraspNet::predict_reusing`] for samples of one object (`key`).
    fn predict_one_object(
        &self,
        cache: &mut Option<ObjectCache>,
        key: ObjectKey,
        samples: &[(&GraphRow, f32)],
    ) -> Result<Vec<Prediction>, NnError> {
        let device = self.device();
        let force = |f: f32| Tensor::from_slice(&[f]).to_device(device);
        // each row's graph once (a row's substeps come one after another)
        let mut graphs: Vec<(GraphInput, Tensor)> = Vec::new();
        let mut graph_of = Vec::with_capacity(samples.len());
        for (i, &(row, _)) in samples.iter().enumerate() {
            if i == 0 || !std::ptr::eq(row, samples[i - 1].0) {
                graphs.push((
                    GraphInput::from_row(row, device)?,
                    GraphInput::positions(row, device),
                ));
            }
            graph_of.push(graphs.len() - 1);
        }
        let rows: Vec<&GraphRow> = samples.iter().map(|s| s.0).collect();
        let layout = if self.reuses_object() {
            plan(&rows, self.config.blocks as usize, device)
        } else {
            None
        };
        let Some(gp) = layout else {
            return Ok(samples
                .iter()
                .zip(&graph_of)
                .map(|(&(_, f), &k)| {
                    let (g, pos) = &graphs[k];
                    tch::no_grad(|| self.predict(g, pos, &force(f)))
                })
                .collect());
        };
        if cache.as_ref().is_none_or(|c| c.key != key) {
            *cache = Some(self.object_cache(samples[0].0)?);
        }
        let lat = &cache.as_ref().expect("built above").latents;
        let k = weight_kind(&self.net);
        let out = tch::no_grad(|| {
            let (mut node, mut mesh, mut contact) = (Vec::new(), Vec::new(), Vec::new());
            for (&(_, f), &gi) in samples.iter().zip(&graph_of) {
                let (g, pos) = &graphs[gi];
                let x = self.features(g, pos, &force(f));
                node.push(self.norms.node.normalize(&x.node).to_kind(k));
                mesh.push(self.norms.mesh_edge.normalize(&x.mesh_edge).to_kind(k));
                contact.push(
                    self.norms
                        .contact_edge
                        .normalize(&x.contact_edge)
                        .to_kind(k),
                );
            }
            let out = self.net.forward_reusing(
                lat,
                &gp.plan,
                &Tensor::cat(&node, 0).index_select(0, &gp.gripper_nodes),
                &Tensor::cat(&mesh, 0).index_select(0, &gp.gripper_edges),
                &Tensor::cat(&contact, 0),
            );
            self.denormalize(&out.to_kind(Kind::Float))
        });
        let no = samples[0].0.n_object as i64;
        Ok((0..samples.len() as i64)
            .map(|i| Prediction {
                stress: out.stress.narrow(0, i * no, no),
                displacement: out.displacement.narrow(0, i * no, no),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, Preset};
    use defgrasp_testkit::graphs::{BoxSpec, box_graph};

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let scale = b.abs().max().double_value(&[]).max(1e-30);
        (a - b).abs().max().double_value(&[]) / scale
    }

    fn model(cfg: ModelConfig) -> GraspNet {
        let _rng = crate::test_rng();
        tch::manual_seed(11);
        GraspNet::new(cfg, Device::Cpu).unwrap()
    }

    /// Reusing the object's latents gives the full pass's outputs, for several block counts
    /// (fewer blocks than the object is wide, so some object nodes are never reached), with a
    /// shared edge MLP and with LayerNorm, over grasps of one object sharing one cache.
    #[test]
    fn reusing_the_object_gives_the_full_pass() {
        let base = ModelConfig {
            latent: 16,
            zero_init_residual: false,
            ..ModelConfig::preset(Preset::Small)
        };
        let configs = [
            ModelConfig {
                blocks: 2,
                ..base.clone()
            },
            ModelConfig {
                blocks: 6,
                shared_edge_mlp: true,
                ..base.clone()
            },
            ModelConfig {
                blocks: 4,
                layer_norm: true,
                ..base.clone()
            },
        ];
        let spec = BoxSpec {
            substeps: 2,
            ..BoxSpec::default()
        };
        let rows: Vec<GraphRow> = (0..3).map(|k| box_graph(&spec, k)).collect();
        for cfg in configs {
            let m = model(cfg.clone());
            let full: Vec<Prediction> = rows
                .iter()
                .flat_map(|row| {
                    let g = GraphInput::from_row(row, Device::Cpu).unwrap();
                    let pos = GraphInput::positions(row, Device::Cpu);
                    row.force
                        .iter()
                        .map(|&f| {
                            let f = Tensor::from_slice(&[f as f32]);
                            tch::no_grad(|| m.predict(&g, &pos, &f))
                        })
                        .collect::<Vec<_>>()
                })
                .collect();
            let samples: Vec<(&GraphRow, f32)> = rows
                .iter()
                .flat_map(|r| r.force.iter().map(move |&f| (r, f as f32)))
                .collect();
            let mut cache = None;
            let mut rebuilt = 0;
            // one pass per row (its two forces), then all six samples in one pass
            let mut got = Vec::new();
            for pair in samples.chunks(2) {
                let before = cache.as_ref().map(|c: &ObjectCache| c.key.clone());
                got.extend(m.predict_reusing(&mut cache, pair).unwrap());
                if before.as_ref() != cache.as_ref().map(|c| &c.key) {
                    rebuilt += 1;
                }
            }
            got.extend(m.predict_reusing(&mut cache, &samples).unwrap());
            assert_eq!(got.len(), 2 * full.len());
            for (i, p) in got.iter().enumerate() {
                let f = &full[i % full.len()];
                let (es, ed) = (
                    max_rel(&p.stress, &f.stress),
                    max_rel(&p.displacement, &f.displacement),
                );
                assert!(
                    es < 1e-5 && ed < 1e-5,
                    "{cfg:?}, sample {i}: stress {es:e}, disp {ed:e}"
                );
            }
            assert_eq!(rebuilt, 1, "the box's grasps share one object cache");
            // the layout really skips work: in the first block only nodes next to the pads
            let gp = plan(&[&rows[0]], cfg.blocks as usize, Device::Cpu).unwrap();
            let no = rows[0].n_object as i64;
            assert!(
                gp.plan.object_within[1] < no / 2,
                "{:?}",
                gp.plan.object_within
            );
            assert!(gp.plan.object_within[0] == 0);
        }
    }

    /// A row whose modulus differs gets its own cache; a model with the force on every node
    /// falls back to full passes and gives their outputs.
    #[test]
    fn the_cache_follows_the_object_and_the_fallback_is_the_full_pass() {
        let cfg = ModelConfig {
            latent: 16,
            blocks: 3,
            zero_init_residual: false,
            ..ModelConfig::preset(Preset::Small)
        };
        let m = model(cfg.clone());
        let spec = BoxSpec {
            substeps: 1,
            ..BoxSpec::default()
        };
        let a = box_graph(&spec, 0);
        let mut b = box_graph(&spec, 1);
        b.youngs_modulus *= 10.0;
        let mut cache = None;
        m.predict_reusing(&mut cache, &[(&a, 5.0)]).unwrap();
        let ka = cache.as_ref().unwrap().key.clone();
        m.predict_reusing(&mut cache, &[(&b, 5.0)]).unwrap();
        assert_ne!(cache.as_ref().unwrap().key, ka);

        let mut all = cfg;
        all.features.force_placement = ForcePlacement::AllNodes;
        let m = model(all);
        assert!(!m.reuses_object());
        let mut cache = None;
        let got = m.predict_reusing(&mut cache, &[(&a, 5.0)]).unwrap();
        assert!(cache.is_none());
        let g = GraphInput::from_row(&a, Device::Cpu).unwrap();
        let pos = GraphInput::positions(&a, Device::Cpu);
        let full = tch::no_grad(|| m.predict(&g, &pos, &Tensor::from_slice(&[5.0f32])));
        assert_eq!(max_rel(&got[0].stress, &full.stress), 0.0);
    }
}
