//! From `objects`, `grasps` and `sims` to `graphs` rows: grouping the substeps of one (grasp,
//! material), excluding unstable grasps, drawing the splits and assembling each row.

use std::collections::HashMap;

use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::sims::{SimRow, SimStatus};
use defgrasp_grasp::gripper::{PAD_MESH_SPACING, PadMesh, Pose, pad_surface_mesh};

use crate::GraphError;
use crate::multigraph::{
    DEFAULT_CONTACT_RADIUS, GraspGraph, GraspState, Material, ObjectGraph, place_pads,
};
use crate::splits::{RowSplits, SplitItem, Splits};

/// The status of a stable simulation row (and of a usable grasp).
pub use defgrasp_core::schema::STATUS_OK;

/// What the graph stage is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Contact radius ε (m).
    pub contact_radius: f64,
    /// Vertex spacing of the pad surface mesh (m).
    pub pad_spacing: f64,
    /// Seed of the split draws.
    pub seed: u64,
    /// Explicit object-level test set (replaces the per-category draw).
    pub test_objects: Option<Vec<String>>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            contact_radius: DEFAULT_CONTACT_RADIUS,
            pad_spacing: PAD_MESH_SPACING,
            seed: 0,
            test_objects: None,
        }
    }
}

/// The `sims` rows of one (object, grasp, Young's modulus, Poisson ratio), sorted by substep:
/// the source of one `graphs` row.
#[derive(Debug, Clone, PartialEq)]
pub struct SimGroup {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
    /// Ascending substeps, each once.
    pub sims: Vec<SimRow>,
}

impl SimGroup {
    /// The status of the first substep that is not `ok`, if any: such a grasp is unstable and
    /// its row is excluded.
    pub fn unstable_status(&self) -> Option<SimStatus> {
        self.sims
            .iter()
            .map(|s| s.status)
            .find(|s| *s != SimStatus::Ok)
    }
}

impl SimGroup {
    /// What the splits and exclusions need of this group.
    pub fn info(&self) -> GroupInfo {
        GroupInfo {
            object_id: self.object_id.clone(),
            grasp_id: self.grasp_id,
            youngs_modulus: self.youngs_modulus,
            poisson_ratio: self.poisson_ratio,
            substeps: self.sims.iter().map(|s| s.substep).collect(),
            unstable: self.unstable_status(),
        }
    }
}

pub use defgrasp_core::schema::keys::{SIM_KEY_COLUMNS, SimKey};

/// One (object, grasp, modulus, ratio) of `sims` without its targets.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupInfo {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub poisson_ratio: f64,
    /// Ascending, each once.
    pub substeps: Vec<u16>,
    /// The first status other than `ok` in substep order, if any.
    pub unstable: Option<SimStatus>,
}

type GroupKey = (String, u32, u64, u64);

fn group_key(object_id: &str, grasp_id: u32, e: f64, nu: f64) -> GroupKey {
    (object_id.to_string(), grasp_id, e.to_bits(), nu.to_bits())
}

impl GroupInfo {
    fn key(&self) -> GroupKey {
        group_key(
            &self.object_id,
            self.grasp_id,
            self.youngs_modulus,
            self.poisson_ratio,
        )
    }
}

fn group_order(a: (&str, u32, f64, f64), b: (&str, u32, f64, f64)) -> std::cmp::Ordering {
    (a.0, a.1)
        .cmp(&(b.0, b.1))
        .then(a.2.total_cmp(&b.2))
        .then(a.3.total_cmp(&b.3))
}

/// Groups key rows like [`group_sims`] groups full rows (same order, same checks).
pub fn summarize(keys: impl IntoIterator<Item = SimKey>) -> Result<Vec<GroupInfo>, GraphError> {
    let mut index: HashMap<GroupKey, usize> = HashMap::new();
    let mut groups: Vec<(GroupInfo, Vec<(u16, SimStatus)>)> = Vec::new();
    for k in keys {
        let at = *index
            .entry(group_key(
                &k.object_id,
                k.grasp_id,
                k.youngs_modulus,
                k.poisson_ratio,
            ))
            .or_insert_with(|| {
                groups.push((
                    GroupInfo {
                        object_id: k.object_id.clone(),
                        grasp_id: k.grasp_id,
                        youngs_modulus: k.youngs_modulus,
                        poisson_ratio: k.poisson_ratio,
                        substeps: Vec::new(),
                        unstable: None,
                    },
                    Vec::new(),
                ));
                groups.len() - 1
            });
        groups[at].1.push((k.substep, k.status));
    }
    let mut out = Vec::with_capacity(groups.len());
    for (mut info, mut steps) in groups {
        steps.sort_by_key(|s| s.0);
        if let Some(w) = steps.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(GraphError::DuplicateSubstep {
                object_id: info.object_id,
                grasp_id: info.grasp_id,
                youngs_modulus: info.youngs_modulus,
                substep: w[0].0,
            });
        }
        info.unstable = steps.iter().map(|s| s.1).find(|s| *s != SimStatus::Ok);
        info.substeps = steps.into_iter().map(|s| s.0).collect();
        out.push(info);
    }
    out.sort_by(|a, b| {
        group_order(
            (&a.object_id, a.grasp_id, a.youngs_modulus, a.poisson_ratio),
            (&b.object_id, b.grasp_id, b.youngs_modulus, b.poisson_ratio),
        )
    });
    Ok(out)
}

/// Collects streamed `sims` rows into the groups of `wanted` and hands each group over as soon
/// as all its substeps have arrived, so memory holds only incomplete groups (few, when `sims`
/// is written grasp by grasp as `femsim` does). Rows of other groups are dropped.
#[derive(Debug)]
pub struct Assembler {
    expected: HashMap<GroupKey, usize>,
    pending: HashMap<GroupKey, Vec<SimRow>>,
}

impl Assembler {
    pub fn new(wanted: &[GroupInfo]) -> Self {
        Assembler {
            expected: wanted.iter().map(|g| (g.key(), g.substeps.len())).collect(),
            pending: HashMap::new(),
        }
    }

    /// Adds one row; returns its group when this row completes it.
    pub fn push(&mut self, row: SimRow) -> Option<SimGroup> {
        let key = group_key(
            &row.object_id,
            row.grasp_id,
            row.youngs_modulus,
            row.poisson_ratio,
        );
        let &n = self.expected.get(&key)?;
        let rows = self.pending.entry(key.clone()).or_default();
        rows.push(row);
        if rows.len() < n {
            return None;
        }
        let mut sims = self.pending.remove(&key).expect("pending group");
        self.expected.remove(&key);
        sims.sort_by_key(|s| s.substep);
        let first = &sims[0];
        Some(SimGroup {
            object_id: first.object_id.clone(),
            grasp_id: first.grasp_id,
            youngs_modulus: first.youngs_modulus,
            poisson_ratio: first.poisson_ratio,
            sims,
        })
    }

    /// Groups still waiting for rows (after the last row: groups the second pass did not see
    /// complete, i.e. the input changed between passes).
    pub fn incomplete(&self) -> usize {
        self.expected.len()
    }
}

/// Groups `sims` rows by (object, grasp, modulus, Poisson ratio), substeps sorted; groups are
/// ordered by object id, grasp id, modulus, ratio (whatever the input order or sharding).
pub fn group_sims(sims: impl IntoIterator<Item = SimRow>) -> Result<Vec<SimGroup>, GraphError> {
    let mut index: HashMap<(String, u32, u64, u64), usize> = HashMap::new();
    let mut groups: Vec<SimGroup> = Vec::new();
    for s in sims {
        let key = (
            s.object_id.clone(),
            s.grasp_id,
            s.youngs_modulus.to_bits(),
            s.poisson_ratio.to_bits(),
        );
        let at = *index.entry(key).or_insert_with(|| {
            groups.push(SimGroup {
                object_id: s.object_id.clone(),
                grasp_id: s.grasp_id,
                youngs_modulus: s.youngs_modulus,
                poisson_ratio: s.poisson_ratio,
                sims: Vec::new(),
            });
            groups.len() - 1
        });
        groups[at].sims.push(s);
    }
    for g in &mut groups {
        g.sims.sort_by_key(|s| s.substep);
        if let Some(w) = g.sims.windows(2).find(|w| w[0].substep == w[1].substep) {
            return Err(GraphError::DuplicateSubstep {
                object_id: g.object_id.clone(),
                grasp_id: g.grasp_id,
                youngs_modulus: g.youngs_modulus,
                substep: w[0].substep,
            });
        }
    }
    groups.sort_by(|a, b| {
        group_order(
            (&a.object_id, a.grasp_id, a.youngs_modulus, a.poisson_ratio),
            (&b.object_id, b.grasp_id, b.youngs_modulus, b.poisson_ratio),
        )
    });
    Ok(groups)
}

/// Checks that every substep of `group` has one stress and one displacement per object vertex.
pub fn check_targets(group: &SimGroup, n_object: usize) -> Result<(), GraphError> {
    for s in &group.sims {
        for (column, found) in [
            ("stress", s.stress.len()),
            ("displacement", s.displacement.len()),
        ] {
            if found != n_object {
                return Err(GraphError::Targets {
                    object_id: group.object_id.clone(),
                    grasp_id: group.grasp_id,
                    substep: s.substep,
                    column,
                    found,
                    expected: n_object,
                });
            }
        }
    }
    Ok(())
}

/// One `graphs` row: the graph's structure, the grasp's pose and closures, and the group's
/// forces and targets (moved, in substep order).
pub fn graph_row(
    object: &ObjectRow,
    grasp: &GraspRow,
    group: SimGroup,
    graph: &GraspGraph,
    splits: RowSplits,
) -> Result<GraphRow, GraphError> {
    check_targets(&group, graph.n_object)?;
    let mut row = graph.row(
        (&group.object_id, &object.category),
        None,
        GraspState {
            grasp_id: group.grasp_id,
            pose: grasp.pose,
            finger_q: grasp.finger_q,
        },
        Material {
            youngs_modulus: group.youngs_modulus,
            poisson_ratio: group.poisson_ratio,
        },
    );
    for s in group.sims {
        row.substep.push(s.substep);
        row.force.push(s.force);
        row.stress.push(s.stress);
        row.displacement.push(s.displacement);
    }
    row.split_grasp = splits.grasp.as_str().into();
    row.split_modulus = splits.modulus.as_str().into();
    row.split_object = splits.object.as_str().into();
    Ok(row)
}

/// The graph stage over whole input tables: lookups, the object halves of the graphs, the pad
/// mesh and the splits. [`Graphify::row`] is `&self` and thread-safe, so rows can be built in
/// parallel.
#[derive(Debug)]
pub struct Graphify {
    config: Config,
    objects: HashMap<String, (ObjectRow, ObjectGraph)>,
    grasps: HashMap<(String, u32), GraspRow>,
    pad: PadMesh,
    /// The splits, drawn over the stable groups of the whole input.
    pub splits: Splits,
}

impl Graphify {
    /// Indexes the tables and draws the splits over the stable ones among `groups` (pass every
    /// group of the input, also when building only a shard, so that every shard agrees).
    /// Fails on duplicate keys, sims of unknown objects or grasps and unknown `test_objects`
    /// (target lengths are checked by [`Graphify::row`]).
    pub fn new(
        objects: Vec<ObjectRow>,
        grasps: Vec<GraspRow>,
        groups: &[GroupInfo],
        config: Config,
    ) -> Result<Self, GraphError> {
        if !(config.contact_radius > 0.0 && config.contact_radius.is_finite()) {
            return Err(GraphError::Config(format!(
                "contact radius must be positive, got {} m",
                config.contact_radius
            )));
        }
        if !(config.pad_spacing > 0.0 && config.pad_spacing.is_finite()) {
            return Err(GraphError::Config(format!(
                "pad spacing must be positive, got {} m",
                config.pad_spacing
            )));
        }
        let mut by_id = HashMap::with_capacity(objects.len());
        for o in objects {
            if by_id.contains_key(&o.object_id) {
                return Err(GraphError::Duplicate {
                    table: "objects",
                    key: format!("object '{}'", o.object_id),
                });
            }
            let g = ObjectGraph::new(&o, config.contact_radius)?;
            by_id.insert(o.object_id.clone(), (o, g));
        }
        let mut grasp_map = HashMap::with_capacity(grasps.len());
        for g in grasps {
            let key = (g.object_id.clone(), g.grasp_id);
            if grasp_map.contains_key(&key) {
                return Err(GraphError::Duplicate {
                    table: "grasps",
                    key: format!("object '{}' grasp {}", key.0, key.1),
                });
            }
            grasp_map.insert(key, g);
        }
        let mut items = Vec::new();
        for grp in groups {
            let Some((obj, _)) = by_id.get(&grp.object_id) else {
                return Err(GraphError::UnknownObject {
                    object_id: grp.object_id.clone(),
                    grasp_id: grp.grasp_id,
                });
            };
            let Some(grasp) = grasp_map.get(&(grp.object_id.clone(), grp.grasp_id)) else {
                return Err(GraphError::UnknownGrasp {
                    object_id: grp.object_id.clone(),
                    grasp_id: grp.grasp_id,
                });
            };
            if exclusion(grasp, grp).is_none() {
                items.push(SplitItem {
                    object_id: grp.object_id.clone(),
                    category: obj.category.clone(),
                    grasp_id: grp.grasp_id,
                    youngs_modulus: grp.youngs_modulus,
                });
            }
        }
        if let Some(unknown) = config
            .test_objects
            .iter()
            .flatten()
            .find(|id| !by_id.contains_key(*id))
        {
            return Err(GraphError::UnknownTestObject {
                object_id: unknown.clone(),
            });
        }
        let splits = Splits::draw(&items, config.seed, config.test_objects.as_deref());
        let pad = pad_surface_mesh(config.pad_spacing);
        Ok(Graphify {
            config,
            objects: by_id,
            grasps: grasp_map,
            pad,
            splits,
        })
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The pad surface mesh every graph uses.
    pub fn pad(&self) -> &PadMesh {
        &self.pad
    }

    /// Why `group`'s row is excluded (its grasp is not `ok`, or a substep is unstable), if it is.
    /// Reasons are the status values, grasp statuses prefixed with `grasp:`.
    pub fn exclusion(&self, group: &GroupInfo) -> Option<String> {
        let grasp = self
            .grasps
            .get(&(group.object_id.clone(), group.grasp_id))?;
        exclusion(grasp, group)
    }

    /// The multigraph of grasp `grasp_id` of `object_id`.
    pub fn graph(&self, object_id: &str, grasp_id: u32) -> Option<GraspGraph> {
        let (_, og) = self.objects.get(object_id)?;
        let grasp = self.grasps.get(&(object_id.to_string(), grasp_id))?;
        let pads = place_pads(
            &self.pad,
            &Pose::from_row_major(&grasp.pose),
            grasp.finger_q,
        );
        Some(og.with_pads(&pads, self.config.contact_radius))
    }

    /// The `graphs` row of a stable group (see [`Graphify::exclusion`]); fails when a substep's
    /// targets do not have one value per object vertex.
    pub fn row(&self, group: SimGroup) -> Result<GraphRow, GraphError> {
        let (object, _) =
            self.objects
                .get(&group.object_id)
                .ok_or_else(|| GraphError::UnknownObject {
                    object_id: group.object_id.clone(),
                    grasp_id: group.grasp_id,
                })?;
        let grasp = self
            .grasps
            .get(&(group.object_id.clone(), group.grasp_id))
            .ok_or_else(|| GraphError::UnknownGrasp {
                object_id: group.object_id.clone(),
                grasp_id: group.grasp_id,
            })?;
        let graph = self
            .graph(&group.object_id, group.grasp_id)
            .expect("object and grasp checked above");
        let splits = self
            .splits
            .of(&group.object_id, group.grasp_id, group.youngs_modulus);
        graph_row(object, grasp, group, &graph, splits)
    }
}

fn exclusion(grasp: &GraspRow, group: &GroupInfo) -> Option<String> {
    if grasp.status != STATUS_OK {
        return Some(format!("grasp:{}", grasp.status));
    }
    group.unstable.map(|s| s.as_str().to_string())
}
