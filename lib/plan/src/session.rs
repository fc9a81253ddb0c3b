//! The whole planning procedure of `refine` over input tables: candidates grouped by object,
//! ranked by predicted Q, selected (low / high / random groups), refined one by one
//! ([`Method::Descend`]) or as one particle set per object and group, by SVGD
//! ([`Method::Svgd`]) or Langevin dynamics ([`Method::Langevin`]),
//! clustered into modes, and written as `refined` rows (a `before` and an `after` row per
//! selected grasp).
//!
//! On the CPU, ranking batches and refined grasps are shared out to worker threads, each with its
//! own model and object contexts and one libtorch thread (libtorch models cannot be shared
//! between threads, and splitting each small operation over threads gains little); per-grasp
//! random streams make the output the same for any number of workers.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use defgrasp_core::rng::{self, RngExt};
use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::refined::{REFINED_ID_OFFSET, RefinedRow};
use defgrasp_grasp::contact::contact_width;
use defgrasp_grasp::gripper::Pose;
use defgrasp_nn::net::{GraspNet, NnError};
use defgrasp_nn::workers::run_on_workers;
use tch::{Device, Kind};

use crate::refine::{
    Direction, Group, ObjectContext, Planner, RefineConfig, RefineStatus, Refinement, select,
};
use crate::svgd::{Dynamics, SvgdConfig, cluster};

/// How the selected grasps move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Each grasp on its own: line-search descent, optionally annealed.
    Descend,
    /// The grasps of each (object, group) jointly, by Stein variational gradient descent.
    Svgd,
    /// The grasps of each (object, group) as a particle set moved by Langevin dynamics (each
    /// on its own, with seeded noise), for comparison with SVGD.
    Langevin,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Descend => "descend",
            Method::Svgd => "svgd",
            Method::Langevin => "langevin",
        }
    }
}

/// Everything a planning run needs besides the tables.
pub struct Session<'a> {
    /// Model directory, loaded once per worker.
    pub model_dir: &'a Path,
    pub device: Device,
    pub workers: usize,
    pub cfg: RefineConfig,
    pub svgd: SvgdConfig,
    pub method: Method,
    /// (group, count) to select per object, as [`crate::refine::parse_select`] reads it.
    pub select: Vec<(Group, usize)>,
    /// Refine every group towards higher Q.
    pub maximize: bool,
    /// Single-linkage radius of the modes (m).
    pub mode_radius: f64,
    pub seed: u64,
    /// Rank the candidates with the model in bfloat16 (on the CPU, reusing each object's
    /// latents); refinement stays in float32. Where the CPU has bfloat16 units (AVX-512 BF16,
    /// AMX) this ranks several times faster; the predicted Q move by about a percent, so close
    /// candidates may swap. The selected grasps' `q_pred_before` is then the float32 value
    /// their refinement starts from (with `steps` 0, the ranking's own value).
    pub rank_bf16: bool,
}

/// What [`Session::run`] reports as it goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Ranking is done and this many grasps were selected.
    Selected(u64),
    /// This many more selected grasps are refined.
    Done(u64),
}

/// A candidate the run cannot take, by its row in the grasps table.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("row {row}: object '{object_id}' is not in the objects table")]
    UnknownObject { row: usize, object_id: String },
    #[error(
        "row {row}: grasp_id {grasp_id} ≥ {REFINED_ID_OFFSET} (ids from 1000000 up name refined grasps)"
    )]
    RefinedId { row: usize, grasp_id: u32 },
    #[error("row {row}: column 'pose' is not finite")]
    NonFinitePose { row: usize },
    #[error(transparent)]
    Model(#[from] NnError),
}

/// What a run did, for the summary line.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Objects planned (with a context).
    pub objects: usize,
    /// Candidates with a finite predicted Q.
    pub ranked: usize,
    pub selected: usize,
    pub refined: usize,
    pub unchanged: usize,
    pub refused: usize,
    pub invalid: usize,
    /// Distinct (object, group, mode) of the refined poses.
    pub modes: usize,
    /// Mean improvement of Q in each refinement's own direction (%), NaN when none.
    pub mean_gain_percent: f64,
    pub forward_passes: usize,
    /// Why objects were skipped (no context could be built).
    pub skipped: Vec<String>,
}

/// The `refined` rows (in selection order, `before` then `after`), the objects planned
/// (indices into the objects table) and the summary.
pub struct Planned {
    pub rows: Vec<RefinedRow>,
    pub objects: Vec<usize>,
    pub summary: Summary,
}

/// Candidates per object (indices into `objects`), in input order of first appearance; only
/// grasps with status `ok`.
fn candidates<'g>(
    objects: &[ObjectRow],
    grasps: &'g [GraspRow],
) -> Result<Vec<(usize, Vec<&'g GraspRow>)>, PlanError> {
    let index: BTreeMap<&str, usize> = objects
        .iter()
        .enumerate()
        .map(|(i, o)| (o.object_id.as_str(), i))
        .collect();
    let mut per_object: Vec<(usize, Vec<&GraspRow>)> = Vec::new();
    let mut slot: BTreeMap<usize, usize> = BTreeMap::new();
    for (row, g) in grasps.iter().enumerate() {
        if !g.is_ok() {
            continue;
        }
        let Some(&o) = index.get(g.object_id.as_str()) else {
            return Err(PlanError::UnknownObject {
                row,
                object_id: g.object_id.clone(),
            });
        };
        if g.grasp_id >= REFINED_ID_OFFSET {
            return Err(PlanError::RefinedId {
                row,
                grasp_id: g.grasp_id,
            });
        }
        if !g.pose.iter().all(|x| x.is_finite()) {
            return Err(PlanError::NonFinitePose { row });
        }
        let k = *slot.entry(o).or_insert_with(|| {
            per_object.push((o, Vec::new()));
            per_object.len() - 1
        });
        per_object[k].1.push(g);
    }
    Ok(per_object)
}

impl Session<'_> {
    /// Ranks, selects, refines and clusters, telling `progress` how far it is.
    pub fn run(
        &self,
        objects: &[ObjectRow],
        grasps: &[GraspRow],
        progress: &(dyn Fn(Progress) + Sync),
    ) -> Result<Planned, PlanError> {
        let cfg = &self.cfg;
        let per_object = candidates(objects, grasps)?;
        let pool = Workers {
            workers: self.workers,
            model_dir: self.model_dir,
            device: self.device,
            cfg,
            objects,
        };

        // rank and select, object by object
        let mut skipped = Vec::new();
        let mut plans: Vec<(usize, Vec<&GraspRow>)> = Vec::new();
        for (o, cands) in &per_object {
            match ObjectContext::new(&objects[*o], cfg, self.device) {
                Ok(_) => plans.push((*o, cands.clone())),
                Err(e) => skipped.push(e.to_string()),
            }
        }
        let batches: Vec<(usize, usize, usize)> = plans
            .iter()
            .flat_map(|(o, cands)| {
                (0..cands.len())
                    .step_by(cfg.batch_size)
                    .map(move |k| (*o, k, cfg.batch_size.min(cands.len() - k)))
            })
            .collect();
        let slot_of: BTreeMap<usize, usize> =
            plans.iter().enumerate().map(|(k, p)| (p.0, k)).collect();
        let rank_kind = if self.rank_bf16 {
            Kind::BFloat16
        } else {
            Kind::Float
        };
        let batch_q = pool.run(
            rank_kind,
            batches.len(),
            |i| batches[i].0,
            |planner, ctx, i| {
                let (o, k, n) = batches[i];
                let cands = &plans[slot_of[&o]].1;
                let poses: Vec<Pose> = cands[k..k + n]
                    .iter()
                    .map(|g| Pose::from_row_major(&g.pose))
                    .collect();
                (o, planner.evaluate(ctx, &poses))
            },
        )?;
        let mut q_of: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
        for (o, q) in batch_q {
            q_of.entry(o)
                .or_default()
                .extend(q.into_iter().map(|r| r.unwrap_or(f64::NAN)));
        }
        let mut ranked = 0usize;
        // every selected grasp, in output order: (object, grasp, predicted Q, group)
        let mut units: Vec<(usize, &GraspRow, f64, Group)> = Vec::new();
        for (o, cands) in &plans {
            let obj = &objects[*o];
            let q = &q_of[o];
            ranked += q.iter().filter(|x| x.is_finite()).count();
            let mut srng = rng::stream_of(self.seed, &[&"select", &obj.object_id]);
            for (i, g) in select(q, &self.select, &mut srng) {
                units.push((*o, cands[i], q[i], g));
            }
        }

        let total = units.len();
        progress(Progress::Selected(total as u64));
        // the selected grasps of each (object, group), in unit order: an SVGD particle set, and
        // the grasps whose refined poses are clustered into modes
        let mut sets: Vec<Vec<usize>> = Vec::new();
        let mut set_of: BTreeMap<(usize, Group), usize> = BTreeMap::new();
        for (i, &(o, _, _, group)) in units.iter().enumerate() {
            let k = *set_of.entry((o, group)).or_insert_with(|| {
                sets.push(Vec::new());
                sets.len() - 1
            });
            sets[k].push(i);
        }
        let (results, svgd_passes): (Vec<Refinement>, usize) = match self.method {
            Method::Svgd | Method::Langevin if cfg.steps > 0 => {
                let runs = pool.run(
                    Kind::Float,
                    sets.len(),
                    |k| units[sets[k][0]].0,
                    |planner, ctx, k| {
                        let group = units[sets[k][0]].3;
                        let starts: Vec<Pose> = sets[k]
                            .iter()
                            .map(|&i| Pose::from_row_major(&units[i].1.pose))
                            .collect();
                        let mut cfg = self.svgd.clone();
                        if self.method == Method::Langevin {
                            // the set's noise streams, from the seed, the object and the group
                            let obj = &objects[units[sets[k][0]].0];
                            let seed = rng::stream_of(
                                self.seed,
                                &[&"langevin", &obj.object_id, &group.name()],
                            )
                            .random::<u64>();
                            cfg.dynamics = Dynamics::Langevin { seed };
                        }
                        let (r, run) =
                            planner.svgd_refine(ctx, &starts, group.direction(self.maximize), &cfg);
                        progress(Progress::Done(starts.len() as u64));
                        (r, run.evaluations)
                    },
                )?;
                let mut slots: Vec<Option<Refinement>> = vec![None; total];
                let mut passes = 0;
                for (set, (refs, evals)) in sets.iter().zip(runs) {
                    passes += evals;
                    for (&i, r) in set.iter().zip(refs) {
                        slots[i] = Some(r);
                    }
                }
                (
                    slots
                        .into_iter()
                        .map(|r| r.expect("every unit is in a set"))
                        .collect(),
                    passes,
                )
            }
            // each grasp on its own; with `steps` 0 (rank and select only), whatever the method,
            // each selected grasp as it is, at its ranking value
            Method::Descend | Method::Svgd | Method::Langevin => {
                let r = pool.run(
                    Kind::Float,
                    total,
                    |i| units[i].0,
                    |planner, ctx, i| {
                        let (o, g, q, group) = units[i];
                        let obj = &objects[o];
                        let mut rrng =
                            rng::stream_of(self.seed, &[&"refine", &obj.object_id, &g.grasp_id]);
                        let (start, dir) = (
                            Pose::from_row_major(&g.pose),
                            group.direction(self.maximize),
                        );
                        let r = if cfg.steps == 0 {
                            planner.unrefined(ctx, &start, dir, q, &mut rrng)
                        } else {
                            planner.refine(ctx, &start, dir, &mut rrng)
                        };
                        progress(Progress::Done(1));
                        r
                    },
                )?;
                (r, 0)
            }
        };
        // modes: single-linkage clusters of each (object, group)'s refined poses
        let mut mode = vec![0u32; total];
        for idx in &sets {
            let poses: Vec<Pose> = idx.iter().map(|&i| results[i].pose).collect();
            for (&i, m) in idx
                .iter()
                .zip(cluster(&poses, self.mode_radius, cfg.rotation_length))
            {
                mode[i] = m as u32;
            }
        }

        let mut summary = Summary {
            objects: plans.len(),
            ranked,
            selected: total,
            forward_passes: svgd_passes,
            skipped,
            ..Summary::default()
        };
        let mut rows = Vec::with_capacity(2 * total);
        let mut gains = Vec::new();
        for (k, (&(_, g, q_rank, group), r)) in units.iter().zip(results).enumerate() {
            let dir = group.direction(self.maximize);
            // ranked in bfloat16: the float32 value the refinement started from
            let q_rank = if self.rank_bf16 && r.q_before.is_finite() {
                r.q_before
            } else {
                q_rank
            };
            summary.forward_passes += r.forward_passes;
            match r.status {
                RefineStatus::Refined => summary.refined += 1,
                RefineStatus::Unchanged => summary.unchanged += 1,
                RefineStatus::Refused { .. } => summary.refused += 1,
                RefineStatus::InvalidStart(_) => summary.invalid += 1,
            }
            // the start kept (unchanged, refused, invalid): its ranking value, as `q_pred_before`
            let q_after = if r.status == RefineStatus::Refined {
                r.q_after
            } else {
                q_rank
            };
            if q_rank.is_finite() && q_after.is_finite() && q_rank != 0.0 {
                // improvement in the refinement's own direction
                let s = if dir == Direction::Maximize {
                    1.0
                } else {
                    -1.0
                };
                gains.push(s * (q_after - q_rank) / q_rank.abs());
            }
            let mut after = g.clone();
            after.grasp_id = REFINED_ID_OFFSET + g.grasp_id;
            if !matches!(r.status, RefineStatus::InvalidStart(_)) {
                after.pose = r.pose.to_row_major();
                after.finger_q = r.finger_q;
                after.width = contact_width(&r.finger_q);
                after.contacts = r.contacts;
            }
            for (stage, grasp) in [("before", g.clone()), ("after", after)] {
                rows.push(RefinedRow {
                    grasp,
                    source_grasp_id: g.grasp_id,
                    group: group.name().into(),
                    stage: stage.into(),
                    direction: dir.name().into(),
                    objective: cfg.objective.name().into(),
                    force: cfg.force,
                    youngs_modulus: cfg.youngs_modulus,
                    q_pred_before: q_rank,
                    q_pred_after: q_after,
                    q_history: r.q_history.clone(),
                    accepted: r.accepted.clone(),
                    refine_status: r.status.describe(),
                    method: self.method.name().into(),
                    mode: mode[k],
                });
            }
        }
        summary.mean_gain_percent = if gains.is_empty() {
            f64::NAN
        } else {
            100.0 * gains.iter().sum::<f64>() / gains.len() as f64
        };
        summary.modes = units
            .iter()
            .zip(&mode)
            .map(|(u, &m)| (u.0, u.3, m))
            .collect::<BTreeSet<_>>()
            .len();
        Ok(Planned {
            rows,
            objects: plans.iter().map(|p| p.0).collect(),
            summary,
        })
    }
}

/// Runs units of work on worker threads ([`run_on_workers`]), each with its own model (loaded
/// from `model_dir`), lazily built object contexts, and one libtorch thread.
struct Workers<'a> {
    workers: usize,
    model_dir: &'a Path,
    device: Device,
    cfg: &'a RefineConfig,
    objects: &'a [ObjectRow],
}

impl Workers<'_> {
    /// `work(planner, context, unit)` for every unit in `0..n`, the model's weights in `kind`,
    /// with the context of the object (an index into `objects`) `object_of(unit)`; results in
    /// unit order.
    fn run<T: Send>(
        &self,
        kind: Kind,
        n: usize,
        object_of: impl Fn(usize) -> usize + Sync,
        work: impl Fn(&Planner, &ObjectContext, usize) -> T + Sync,
    ) -> Result<Vec<T>, NnError> {
        let init = || {
            let model = GraspNet::load_as(self.model_dir, self.device, kind)?;
            Ok::<_, NnError>((model, BTreeMap::<usize, ObjectContext>::new()))
        };
        run_on_workers(self.workers, n, init, |(model, contexts), i| {
            let o = object_of(i);
            let ctx = contexts.entry(o).or_insert_with(|| {
                ObjectContext::new(&self.objects[o], self.cfg, self.device).expect("checked before")
            });
            let planner = Planner::new(model, self.cfg.clone()).expect("checked before");
            Ok(work(&planner, ctx, i))
        })
    }
}
