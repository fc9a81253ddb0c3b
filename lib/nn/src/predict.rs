//! Batched forward passes over `graphs` rows, giving `preds` rows (one per row and substep).
//!
//! Several samples go through the network in one pass as a disjoint union of their graphs.
//! Cost: one forward pass per sample (see [`crate::train`] for the per-sample flops).
//!
//! On the CPU, [`predict_rows_parallel`] runs groups of rows on worker threads
//! ([`crate::workers`]), each with its own copy of the model and one libtorch thread.

use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_core::schema::preds::PredRow;
use tch::Tensor;

use crate::graph::{GraphInput, displacements_from_hand_frame, in_hand_frame, prune_unreachable};
use crate::net::{GraspNet, NnError};
use crate::workers::run_on_workers;

/// Options of a prediction run.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictOptions {
    /// Samples (row, substep) per forward pass.
    pub batch_size: usize,
    /// The split column whose value goes into each row's `split`.
    pub split_column: String,
    /// Drop gripper nodes farther than L hops from the object (no effect on the outputs).
    pub prune: bool,
    /// On the CPU, compute each object's latents once and per sample only what the grasp
    /// changes ([`crate::reuse`]; no effect on the outputs beyond rounding). A pass then joins
    /// up to `batch_size` samples of one object.
    pub reuse: bool,
}

impl Default for PredictOptions {
    fn default() -> Self {
        PredictOptions {
            batch_size: 8,
            split_column: "split_grasp".into(),
            prune: true,
            reuse: true,
        }
    }
}

/// Predictions for every substep of every row, in row then substep order. `on_samples` is
/// called with the number of samples done after each pass.
pub fn predict_rows(
    model: &GraspNet,
    rows: &[GraphRow],
    opts: &PredictOptions,
    on_samples: &mut dyn FnMut(usize),
) -> Result<Vec<PredRow>, NnError> {
    let device = model.device();
    let b = opts.batch_size.max(1);
    let mut out = Vec::new();
    // a hand-frame model predicts in each grasp's hand frame: its displacements turn back
    let hand = model.config.features.hand_frame;
    if opts.reuse && device == tch::Device::Cpu && model.reuses_object() {
        let mut cache = None;
        let samples: Vec<(&GraphRow, usize)> = rows
            .iter()
            .flat_map(|r| (0..r.force.len()).map(move |s| (r, s)))
            .collect();
        for chunk in samples.chunks(b) {
            let pass: Vec<(&GraphRow, f32)> =
                chunk.iter().map(|&(r, s)| (r, r.force[s] as f32)).collect();
            let preds = model.predict_reusing(&mut cache, &pass)?;
            for (p, &(r, s)) in preds.iter().zip(chunk) {
                out.push(pred_row(r, r.substep[s], p, &opts.split_column, hand)?);
            }
            on_samples(chunk.len());
        }
        return Ok(out);
    }
    // rows in groups of `b`: each group's graphs are built once and shared by its substeps
    for group in rows.chunks(b) {
        let mut inputs = Vec::with_capacity(group.len());
        for r in group {
            // with the global block every gripper node reaches the outputs (and with
            // gripper_hops fewer are kept), and the model was trained on graphs pruned as
            // here: pruning is part of its input
            let r = match model.config.kept_gripper_hops(opts.prune) {
                Some(hops) => prune_unreachable(r, hops),
                None => r.clone(),
            };
            let r = if hand { in_hand_frame(&r) } else { r };
            inputs.push((
                GraphInput::from_row(&r, device)?,
                GraphInput::positions(&r, device),
            ));
        }
        let samples: Vec<(usize, usize)> = group
            .iter()
            .enumerate()
            .flat_map(|(i, r)| (0..r.force.len()).map(move |s| (i, s)))
            .collect();
        if model.config.force_at_decoder() {
            // one encoder and processor pass for the group's graphs, a decoder pass per sample
            let parts: Vec<&GraphInput> = inputs.iter().map(|x| &x.0).collect();
            let g = GraphInput::union(&parts);
            let pos = Tensor::cat(&inputs.iter().map(|x| &x.1).collect::<Vec<_>>(), 0);
            let graph_of: Vec<i64> = samples.iter().map(|&(i, _)| i as i64).collect();
            let f: Vec<f32> = samples
                .iter()
                .map(|&(i, s)| group[i].force[s] as f32)
                .collect();
            let p = tch::no_grad(|| {
                let force = Tensor::from_slice(&f).to_device(device);
                model.denormalize(&model.forward_shared(&g, &pos, &graph_of, &force))
            });
            let parts = samples
                .iter()
                .map(|&(i, s)| (&group[i], s, g.object_counts[i]));
            push_pred_rows(&mut out, &p, parts, &opts.split_column, hand)?;
            on_samples(samples.len());
            continue;
        }
        for chunk in samples.chunks(b) {
            let parts: Vec<&GraphInput> = chunk.iter().map(|&(i, _)| &inputs[i].0).collect();
            let g = GraphInput::union(&parts);
            let pos = Tensor::cat(
                &chunk.iter().map(|&(i, _)| &inputs[i].1).collect::<Vec<_>>(),
                0,
            );
            let f: Vec<f32> = chunk
                .iter()
                .map(|&(i, s)| group[i].force[s] as f32)
                .collect();
            let p =
                tch::no_grad(|| model.predict(&g, &pos, &Tensor::from_slice(&f).to_device(device)));
            let parts = chunk
                .iter()
                .zip(&g.object_counts)
                .map(|(&(i, s), &no)| (&group[i], s, no));
            push_pred_rows(&mut out, &p, parts, &opts.split_column, hand)?;
            on_samples(chunk.len());
        }
    }
    Ok(out)
}

/// The `preds` rows of consecutive samples of one prediction: each part (row, substep index,
/// object nodes) takes the next `object nodes` rows of `p`.
fn push_pred_rows<'a>(
    out: &mut Vec<PredRow>,
    p: &crate::net::Prediction,
    parts: impl Iterator<Item = (&'a GraphRow, usize, i64)>,
    split_column: &str,
    hand_frame: bool,
) -> Result<(), NnError> {
    let mut off = 0i64;
    for (r, s, no) in parts {
        let one = crate::net::Prediction {
            stress: p.stress.narrow(0, off, no),
            displacement: p.displacement.narrow(0, off, no),
        };
        out.push(pred_row(r, r.substep[s], &one, split_column, hand_frame)?);
        off += no;
    }
    Ok(())
}

/// The `preds` row of one sample from its prediction (made in the hand frame of the row's pose
/// with `hand_frame`: its displacements are turned back into the object's frame).
fn pred_row(
    r: &GraphRow,
    substep: u16,
    p: &crate::net::Prediction,
    split_column: &str,
    hand_frame: bool,
) -> Result<PredRow, NnError> {
    let stress: Vec<f32> = Vec::try_from(p.stress.to_device(tch::Device::Cpu).contiguous())?;
    let disp: Vec<f32> = Vec::try_from(
        p.displacement
            .to_device(tch::Device::Cpu)
            .contiguous()
            .view(-1),
    )?;
    let mut displacement: Vec<[f32; 3]> =
        disp.chunks_exact(3).map(|d| [d[0], d[1], d[2]]).collect();
    if hand_frame {
        displacements_from_hand_frame(&r.pose, &mut displacement);
    }
    Ok(PredRow {
        object_id: r.object_id.clone(),
        grasp_id: r.grasp_id,
        youngs_modulus: r.youngs_modulus,
        substep,
        split: r.split(split_column).unwrap_or("").to_string(),
        stress,
        displacement,
    })
}

/// Groups of rows for the workers: `opts.batch_size` rows each, or, with `opts.reuse`, runs of
/// rows of one object and modulus cut into at most `workers` pieces each, so a worker builds an
/// object's latents once per piece.
fn groups<'a>(rows: &'a [GraphRow], opts: &PredictOptions, workers: usize) -> Vec<&'a [GraphRow]> {
    if !opts.reuse {
        return rows.chunks(opts.batch_size.max(1)).collect();
    }
    let mut out = Vec::new();
    let mut start = 0;
    while start < rows.len() {
        let same = |r: &GraphRow| {
            r.object_id == rows[start].object_id && r.youngs_modulus == rows[start].youngs_modulus
        };
        let len = rows[start..].iter().take_while(|r| same(r)).count();
        let piece = len.div_ceil(workers.max(1)).max(opts.batch_size.max(1));
        out.extend(rows[start..start + len].chunks(piece));
        start += len;
    }
    out
}

/// As [`predict_rows`], with groups of rows (runs of one object, see `groups`) shared out to `workers`
/// threads by [`run_on_workers`]. Each worker calls `load` for its own model and runs with one
/// libtorch thread, so the outputs are the same for every worker count. `on_samples` is called
/// from the workers. The first error, in row order, is returned.
pub fn predict_rows_parallel(
    load: &(dyn Fn() -> Result<GraspNet, NnError> + Sync),
    rows: &[GraphRow],
    opts: &PredictOptions,
    workers: usize,
    on_samples: &(dyn Fn(usize) + Sync),
) -> Result<Vec<PredRow>, NnError> {
    let groups = groups(rows, opts, workers);
    let parts = run_on_workers(workers, groups.len(), load, |model, i| {
        predict_rows(model, groups[i], opts, &mut |n| on_samples(n))
    })?;
    Ok(parts.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;
    use crate::config::{ModelConfig, Preset};
    use defgrasp_testkit::graphs::{BoxSpec, box_graph};

    fn model_dir() -> tempfile::TempDir {
        let _rng = crate::test_rng();
        tch::manual_seed(3);
        let cfg = ModelConfig {
            latent: 16,
            blocks: 3,
            zero_init_residual: false,
            ..ModelConfig::preset(Preset::Small)
        };
        let m = GraspNet::new(cfg, tch::Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        m.save(dir.path()).unwrap();
        dir
    }

    fn rows() -> Vec<GraphRow> {
        let spec = BoxSpec {
            substeps: 3,
            ..BoxSpec::default()
        };
        (0..5).map(|k| box_graph(&spec, k)).collect()
    }

    #[test]
    fn workers_give_the_rows_in_order_and_the_same_outputs_for_any_count() {
        let dir = model_dir();
        let rows = rows();
        let opts = PredictOptions {
            batch_size: 2,
            ..Default::default()
        };
        let serial = {
            let m = GraspNet::load(dir.path(), tch::Device::Cpu).unwrap();
            tch::set_num_threads(1);
            predict_rows(&m, &rows, &opts, &mut |_| {}).unwrap()
        };
        assert_eq!(serial.len(), 15);
        let load = || GraspNet::load(dir.path(), tch::Device::Cpu);
        for workers in [1, 2, 3, 8] {
            let done = AtomicUsize::new(0);
            let par = predict_rows_parallel(&load, &rows, &opts, workers, &|n| {
                done.fetch_add(n, Ordering::SeqCst);
            })
            .unwrap();
            assert_eq!(done.load(Ordering::SeqCst), 15, "{workers} workers");
            assert_eq!(par, serial, "{workers} workers");
        }
    }

    /// `row` with the whole scene turned by `q` (row-major 3×3): positions, closing directions,
    /// displacement targets and the pose (Q·T).
    fn turned(row: &GraphRow, q: &[[f64; 3]; 3]) -> GraphRow {
        let mul = |v: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|i| q[i][0] * v[0] + q[i][1] * v[1] + q[i][2] * v[2])
        };
        let mul32 = |v: [f32; 3]| mul(v.map(f64::from)).map(|x| x as f32);
        let mut pose = row.pose;
        for c in 0..4 {
            let col = mul([row.pose[c], row.pose[4 + c], row.pose[8 + c]]);
            for i in 0..3 {
                pose[4 * i + c] = col[i];
            }
        }
        GraphRow {
            pose,
            position: row.position.iter().map(|&p| mul(p)).collect(),
            direction: row.direction.iter().map(|&d| mul32(d)).collect(),
            displacement: row
                .displacement
                .iter()
                .map(|u| u.iter().map(|&d| mul32(d)).collect())
                .collect(),
            ..row.clone()
        }
    }

    #[test]
    fn a_hand_frame_model_turns_its_predictions_with_the_whole_scene() {
        let _rng = crate::test_rng();
        // a turn of 0.7 rad about (1, 2, 2)/3
        let q = {
            let (a, n) = (0.7f64, [1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0]);
            let (c, s) = (a.cos(), a.sin());
            let k = [[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]];
            std::array::from_fn::<_, 3, _>(|i| {
                std::array::from_fn::<_, 3, _>(|j| {
                    let kk: f64 = (0..3).map(|m| k[i][m] * k[m][j]).sum();
                    f64::from(u8::from(i == j)) + s * k[i][j] + (1.0 - c) * kk
                })
            })
        };
        let rows = rows();
        let turned_rows: Vec<GraphRow> = rows.iter().map(|r| turned(r, &q)).collect();
        let opts = PredictOptions {
            batch_size: 2,
            ..Default::default()
        };
        // the cpu preset's features (grasp frame, descriptors, global block), small
        let model = |hand_frame: bool| {
            tch::manual_seed(5);
            let base = ModelConfig::preset(Preset::Cpu);
            let cfg = ModelConfig {
                latent: 16,
                blocks: 3,
                zero_init_residual: false,
                features: crate::config::FeatureConfig {
                    hand_frame,
                    ..base.features
                },
                ..base
            };
            GraspNet::new(cfg, tch::Device::Cpu).unwrap()
        };
        // the largest difference between Q·u of the rows and u of the turned rows, against the
        // largest |u|; and the same for stress
        let gap = |m: &GraspNet| {
            let a = predict_rows(m, &rows, &opts, &mut |_| {}).unwrap();
            let b = predict_rows(m, &turned_rows, &opts, &mut |_| {}).unwrap();
            assert_eq!(a.len(), 15);
            let (mut du, mut su, mut ds, mut ss) = (0f64, 0f64, 0f64, 0f64);
            for (x, y) in a.iter().zip(&b) {
                for (u, v) in x.displacement.iter().zip(&y.displacement) {
                    let qu: [f64; 3] =
                        std::array::from_fn(|i| (0..3).map(|j| q[i][j] * f64::from(u[j])).sum());
                    for i in 0..3 {
                        du = du.max((qu[i] - f64::from(v[i])).abs());
                        su = su.max(f64::from(v[i]).abs());
                    }
                }
                for (s, t) in x.stress.iter().zip(&y.stress) {
                    ds = ds.max(f64::from(s - t).abs());
                    ss = ss.max(f64::from(t.abs()));
                }
            }
            assert!(su > 0.0 && ss > 0.0);
            (du / su, ds / ss)
        };
        let (du, ds) = gap(&model(true));
        assert!(
            du < 1e-4 && ds < 1e-4,
            "hand frame: displacement {du}, stress {ds}"
        );
        // in the object's frame the same turn changes what the network sees
        let (du, _) = gap(&model(false));
        assert!(du > 1e-2, "object frame: displacement {du}");
    }

    #[test]
    fn reusing_the_object_gives_the_batched_outputs() {
        let dir = model_dir();
        let rows = rows();
        let m = GraspNet::load(dir.path(), tch::Device::Cpu).unwrap();
        let run = |reuse: bool| {
            let opts = PredictOptions {
                batch_size: 3,
                reuse,
                ..Default::default()
            };
            predict_rows(&m, &rows, &opts, &mut |_| {}).unwrap()
        };
        let (a, b) = (run(true), run(false));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(
                (&x.object_id, x.grasp_id, x.substep, &x.split),
                (&y.object_id, y.grasp_id, y.substep, &y.split)
            );
            let scale = y.stress.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
            for (s, t) in x.stress.iter().zip(&y.stress) {
                assert!((s - t).abs() <= 1e-5 * scale, "{s} vs {t}");
            }
            let scale = y
                .displacement
                .iter()
                .flatten()
                .fold(0f32, |m, v| m.max(v.abs()));
            for (s, t) in x
                .displacement
                .iter()
                .flatten()
                .zip(y.displacement.iter().flatten())
            {
                assert!((s - t).abs() <= 1e-5 * scale.max(1e-30), "{s} vs {t}");
            }
        }
    }

    #[test]
    fn a_model_with_gripper_hops_sees_only_the_gripper_nodes_within_them() {
        let dir = model_dir();
        let rows = rows();
        let plain = GraspNet::load(dir.path(), tch::Device::Cpu).unwrap();
        let mut near = GraspNet::load(dir.path(), tch::Device::Cpu).unwrap();
        near.config.gripper_hops = Some(1);
        let run = |m: &GraspNet, rows: &[GraphRow], prune: bool| {
            let opts = PredictOptions {
                batch_size: 2,
                prune,
                reuse: false,
                ..Default::default()
            };
            predict_rows(m, rows, &opts, &mut |_| {}).unwrap()
        };
        // pruning is part of its input: asked for or not, and as on rows pruned beforehand
        let pruned: Vec<GraphRow> = rows.iter().map(|r| prune_unreachable(r, 1)).collect();
        assert!(pruned[0].node_type.len() < prune_unreachable(&rows[0], 3).node_type.len());
        let expected = run(&plain, &pruned, false);
        assert_eq!(run(&near, &rows, false), expected);
        assert_eq!(run(&near, &rows, true), expected);
        // the same weights seeing the gripper nodes within their 3 blocks predict otherwise
        assert_ne!(run(&plain, &rows, true), expected);
    }

    #[test]
    fn a_bad_row_is_the_error_whatever_the_workers() {
        let dir = model_dir();
        let mut rows = rows();
        rows[3].youngs_modulus = -1.0;
        let opts = PredictOptions {
            batch_size: 1,
            ..Default::default()
        };
        let load = || GraspNet::load(dir.path(), tch::Device::Cpu);
        for workers in [1, 2] {
            let e = predict_rows_parallel(&load, &rows, &opts, workers, &|_| {}).unwrap_err();
            assert!(matches!(e, NnError::Graph(_)), "{workers} workers: {e}");
        }
        let missing = || GraspNet::load(Path::new("/nonexistent/model"), tch::Device::Cpu);
        assert!(predict_rows_parallel(&missing, &rows, &opts, 2, &|_| {}).is_err());
    }
}
