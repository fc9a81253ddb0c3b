//! # defgrasp-nn
//!
//! The DefGraspNets network (Huang et al., ICRA 2023, §III-C) in libtorch through `tch`. It and
//! `defgrasp-plan`, which plans grasps through it, are the only library crates linking libtorch.
//!
//! - [`graph::GraphInput`]: a `graphs` row as tensors (directed edges, graph unions for batches);
//! - [`features`]: node, mesh-edge and contact-edge features as tensor operations, one definition
//!   for training, prediction and refinement, differentiable in the node positions;
//! - [`normalize`]: mean/std normalisers from a pre-pass over the training split;
//! - [`model`]: the Encode-Process-Decode core (MeshGraphNets), builder functions over `nn::Path`;
//! - [`net::GraspNet`]: the task model (features, normalisers, core, loss, decoding, save/load);
//! - [`train`]: the training loop, its history table and loss plot; [`predict`]: `preds` rows;
//! - [`reuse`]: inference that reuses the object's latents across its grasps (CPU prediction,
//!   and the planner's line-search trials);
//! - [`workers`]: units of work on worker threads with one libtorch thread each (CPU inference);
//! - [`config`]: presets (`paper`, `small`) and the paper's ablation switches.
//!
//! Its tests and benchmarks take their graphs from `defgrasp-testkit` (box-shaped graphs with
//! analytic targets).
//!
//! ```no_run
//! use defgrasp_nn::{config::{ModelConfig, Preset}, graph::GraphInput, net::GraspNet};
//! let row = defgrasp_testkit::graphs::box_graph(&defgrasp_testkit::graphs::BoxSpec::default(), 0);
//! let model = GraspNet::new(ModelConfig::preset(Preset::Small), tch::Device::Cpu).unwrap();
//! let g = GraphInput::from_row(&row, tch::Device::Cpu).unwrap();
//! let pos = GraphInput::positions(&row, tch::Device::Cpu);
//! let p = model.predict(&g, &pos, &tch::Tensor::from_slice(&[10.0f32]));
//! assert_eq!(p.stress.size(), [row.n_object as i64]);
//! ```
//!
//! It does not build graphs from meshes and grasps (that is `defgrasp-graph`), plan grasps
//! through the network (`defgrasp-plan`), nor score predictions (`defgrasp-eval`).

pub mod adam;
pub mod config;
pub mod device;
pub mod features;
pub mod graph;
pub mod model;
pub mod net;
pub mod normalize;
pub mod predict;
pub mod reuse;
pub mod split;
pub mod train;
pub mod workers;

/// Tests that seed or draw from libtorch's global generator (model initialisation, `randn`,
/// training noise) hold this, so tests running in parallel threads cannot interleave their draws.
#[cfg(test)]
pub(crate) static TEST_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[cfg(test)]
pub(crate) fn test_rng() -> std::sync::MutexGuard<'static, ()> {
    TEST_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind, Tensor, nn, nn::Module, nn::OptimizerConfig};

    /// Proves libtorch loads and autograd works: one forward and backward pass, one Adam step.
    #[test]
    fn tch_forward_backward_smoke() {
        let _rng = crate::test_rng();
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = nn::seq()
            .add(nn::linear(vs.root() / "l1", 3, 8, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(vs.root() / "l2", 8, 1, Default::default()));
        let x = Tensor::randn([16, 3], (Kind::Float, Device::Cpu));
        let y = x.sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
        let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
        let loss0 = (net.forward(&x) - &y).square().mean(Kind::Float);
        opt.backward_step(&loss0);
        let grads: f64 = vs
            .trainable_variables()
            .iter()
            .map(|v| v.grad().abs().sum(Kind::Double).double_value(&[]))
            .sum();
        assert!(grads > 0.0, "gradients flowed");
        let loss1 = (net.forward(&x) - &y)
            .square()
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(loss1.is_finite());
    }
}
