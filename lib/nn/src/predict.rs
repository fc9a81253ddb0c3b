//! Batched forward passes over `graphs` rows, giving `preds` rows (one per row and substep).
//!
//! Several samples go through the network in one pass as a disjoint union of their graphs.
//! Cost: one forward pass per sample (see [`crate::train`] for the per-sample flops).

use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_core::schema::preds::PredRow;
use tch::Tensor;

use crate::graph::{GraphInput, prune_unreachable};
use crate::net::{GraspNet, NnError};

/// Options of a prediction run.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictOptions {
    /// Samples (row, substep) per forward pass.
    pub batch_size: usize,
    /// The split column whose value goes into each row's `split`.
    pub split_column: String,
    /// Drop gripper nodes farther than L hops from the object (no effect on the outputs).
    pub prune: bool,
}

impl Default for PredictOptions {
    fn default() -> Self {
        PredictOptions {
            batch_size: 8,
            split_column: "split_grasp".into(),
            prune: true,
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
    // rows in groups of `b`: each group's graphs are built once and shared by its substeps
    for group in rows.chunks(b) {
        let mut inputs = Vec::with_capacity(group.len());
        for r in group {
            let r = if opts.prune {
                prune_unreachable(r, model.config.blocks as usize)
            } else {
                r.clone()
            };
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
            let stress: Vec<f32> =
                Vec::try_from(p.stress.to_device(tch::Device::Cpu).contiguous())?;
            let disp: Vec<f32> = Vec::try_from(
                p.displacement
                    .to_device(tch::Device::Cpu)
                    .contiguous()
                    .view(-1),
            )?;
            let mut off = 0usize;
            for (&(i, s), &no) in chunk.iter().zip(&g.object_counts) {
                let r = &group[i];
                let no = no as usize;
                out.push(PredRow {
                    object_id: r.object_id.clone(),
                    grasp_id: r.grasp_id,
                    youngs_modulus: r.youngs_modulus,
                    substep: r.substep[s],
                    split: r.split(&opts.split_column).unwrap_or("").to_string(),
                    stress: stress[off..off + no].to_vec(),
                    displacement: (off..off + no)
                        .map(|k| [disp[3 * k], disp[3 * k + 1], disp[3 * k + 2]])
                        .collect(),
                });
                off += no;
            }
            on_samples(chunk.len());
        }
    }
    Ok(out)
}
