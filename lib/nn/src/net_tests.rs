//! Tests of the task model: shapes, permutation equivariance, the golden PyTorch fixtures,
//! overfitting, save/load, and derivatives with respect to gripper positions.

use std::path::{Path, PathBuf};

use defgrasp_core::schema::graphs::{GraphRow, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor, nn};

use super::*;
use crate::config::{ModelConfig, Preset};
use crate::train::{Dataset, fit_normalizers};
use defgrasp_testkit::graphs::{BoxSpec, box_graph};

fn small_config() -> ModelConfig {
    ModelConfig {
        latent: 16,
        blocks: 3,
        noise_std: 0.0,
        zero_init_residual: false,
        ..ModelConfig::preset(Preset::Small)
    }
}

/// 3 object nodes (two surface, one interior) and 2 gripper nodes.
fn five_node_row() -> GraphRow {
    GraphRow {
        object_id: "five".into(),
        category: "test".into(),
        grasp_id: 0,
        youngs_modulus: 1e5,
        poisson_ratio: 0.3,
        pose: [0.0; 16],
        finger_q: [0.0; 2],
        n_object: 3,
        node_type: vec![
            NODE_SURFACE,
            NODE_SURFACE,
            NODE_INTERIOR,
            NODE_GRIPPER,
            NODE_GRIPPER,
        ],
        position: vec![
            [0.0, 0.01, 0.0],
            [0.0, -0.01, 0.0],
            [0.005, 0.0, 0.001],
            [0.0, 0.013, 0.0],
            [0.0, -0.013, 0.0],
        ],
        direction: vec![
            [0.0; 3],
            [0.0; 3],
            [0.0; 3],
            [0.0, -1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        mesh_edges: vec![[0, 1], [0, 2], [1, 2]],
        contact_edges: vec![[0, 3], [1, 4]],
        substep: vec![1, 2],
        force: vec![5.0, 10.0],
        stress: vec![vec![100.0, 200.0, 50.0], vec![200.0, 400.0, 100.0]],
        displacement: vec![
            vec![[0.0, -1e-4, 0.0], [0.0, 1e-4, 0.0], [0.0; 3]],
            vec![[0.0, -2e-4, 0.0], [0.0, 2e-4, 0.0], [0.0; 3]],
        ],
        split_grasp: "train".into(),
        split_modulus: "train".into(),
        split_object: "train".into(),
    }
}

fn max_abs(t: &Tensor) -> f64 {
    if t.numel() == 0 {
        0.0
    } else {
        t.abs().max().double_value(&[])
    }
}

fn model_with_stats(cfg: ModelConfig, rows: &[GraphRow]) -> GraspNet {
    tch::manual_seed(7);
    let mut m = GraspNet::new(cfg, Device::Cpu).unwrap();
    let data = Dataset::new(rows, Device::Cpu).unwrap();
    let samples: Vec<_> = (0..rows.len())
        .flat_map(|r| (0..rows[r].force.len()).map(move |s| (r, s)))
        .collect();
    fit_normalizers(&mut m, &data, &samples);
    m
}

#[test]
fn shapes_on_a_five_node_graph() {
    let _rng = crate::test_rng();
    let row = five_node_row();
    for cfg in [
        small_config(),
        ModelConfig {
            heads: crate::config::Heads::StressOnly,
            ..small_config()
        },
    ] {
        let m = model_with_stats(cfg.clone(), std::slice::from_ref(&row));
        let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
        let pos = GraphInput::positions(&row, Device::Cpu);
        let force = Tensor::from_slice(&[5.0f32]);
        let f = m.features(&g, &pos, &force);
        assert_eq!(f.node.size(), [5, 9]);
        assert_eq!(f.mesh_edge.size(), [6, 5]);
        assert_eq!(f.contact_edge.size(), [4, 5]);
        // F_g / |E^C| on every contact edge, E on object edges only
        assert!((f.contact_edge.get(0).double_value(&[4]) - 2.5).abs() < 1e-6);
        assert!((f.mesh_edge.get(0).double_value(&[4]) - 1e5).abs() < 1e-3);
        assert_eq!(
            m.forward_normalized(&g, &pos, &force).size(),
            [3, cfg.outputs()]
        );
        let p = m.predict(&g, &pos, &force);
        assert_eq!(p.stress.size(), [3]);
        assert_eq!(p.displacement.size(), [3, 3]);
        if cfg.heads.has_stress() {
            assert!(
                p.stress.min().double_value(&[]) >= 0.0,
                "stress is clamped at 0"
            );
        } else {
            assert!(p.stress.isnan().all().int64_value(&[]) == 1);
        }
        // a union of two copies gives each copy's outputs
        let u = GraphInput::union(&[&g, &g]);
        let pu = m.predict(
            &u,
            &Tensor::cat(&[&pos, &pos], 0),
            &Tensor::from_slice(&[5.0f32, 10.0]),
        );
        let p10 = m.predict(&g, &pos, &Tensor::from_slice(&[10.0f32]));
        assert_eq!(pu.stress.size(), [6]);
        if cfg.heads.has_stress() {
            assert!(
                max_abs(&(pu.stress.narrow(0, 0, 3) - &p.stress))
                    <= 1e-4 * (1.0 + max_abs(&p.stress))
            );
            assert!(
                max_abs(&(pu.stress.narrow(0, 3, 3) - &p10.stress))
                    <= 1e-4 * (1.0 + max_abs(&p10.stress))
            );
        }
    }
}

/// Applies a node permutation that keeps object nodes first: `perm[new] = old`.
fn permute(row: &GraphRow, perm: &[usize]) -> GraphRow {
    let mut inv = vec![0u32; perm.len()];
    for (new, &old) in perm.iter().enumerate() {
        inv[old] = new as u32;
    }
    let re = |e: &Vec<[u32; 2]>| {
        e.iter()
            .map(|p| [inv[p[0] as usize], inv[p[1] as usize]])
            .collect::<Vec<_>>()
    };
    let no = row.n_object as usize;
    GraphRow {
        node_type: perm.iter().map(|&i| row.node_type[i]).collect(),
        position: perm.iter().map(|&i| row.position[i]).collect(),
        direction: perm.iter().map(|&i| row.direction[i]).collect(),
        mesh_edges: re(&row.mesh_edges).into_iter().rev().collect(),
        contact_edges: re(&row.contact_edges),
        stress: row
            .stress
            .iter()
            .map(|s| perm[..no].iter().map(|&i| s[i]).collect())
            .collect(),
        displacement: row
            .displacement
            .iter()
            .map(|s| perm[..no].iter().map(|&i| s[i]).collect())
            .collect(),
        ..row.clone()
    }
}

/// The model's prediction for one row at a 12 N grasp force.
fn predict_at_12_newtons(m: &GraspNet, r: &GraphRow) -> Prediction {
    let g = GraphInput::from_row(r, Device::Cpu).unwrap();
    m.predict(
        &g,
        &GraphInput::positions(r, Device::Cpu),
        &Tensor::from_slice(&[12.0f32]),
    )
}

#[test]
fn permuting_nodes_permutes_outputs() {
    let _rng = crate::test_rng();
    let spec = BoxSpec::default();
    let row = box_graph(&spec, 1);
    let m = model_with_stats(small_config(), std::slice::from_ref(&row));
    let n = row.node_type.len();
    let no = row.n_object as usize;
    // reverse the object nodes, rotate the gripper nodes
    let mut perm: Vec<usize> = (0..no).rev().collect();
    perm.extend((no..n).map(|i| no + (i - no + 7) % (n - no)));
    let prow = permute(&row, &perm);
    let run = |r: &GraphRow| predict_at_12_newtons(&m, r);
    let (a, b) = (run(&row), run(&prow));
    let idx = Tensor::from_slice(&perm[..no].iter().map(|&i| i as i64).collect::<Vec<_>>());
    let ds = max_abs(&(a.stress.index_select(0, &idx) - &b.stress));
    let dd = max_abs(&(a.displacement.index_select(0, &idx) - &b.displacement));
    assert!(
        ds <= 1e-4 * (1.0 + max_abs(&a.stress)),
        "stress differs by {ds}"
    );
    assert!(
        dd <= 1e-4 * (1e-6 + max_abs(&a.displacement)),
        "displacement differs by {dd}"
    );
}

fn fixture_dir(name: &str) -> PathBuf {
    manifest_dir().join("reference/fixtures").join(name)
}

fn tensors(path: &Path) -> std::collections::HashMap<String, Tensor> {
    Tensor::read_safetensors(path)
        .unwrap()
        .into_iter()
        .collect()
}

/// The fixture graph as a `graphs` row (targets unused).
fn fixture_row(t: &std::collections::HashMap<String, Tensor>) -> GraphRow {
    let n = t["node_type"].size()[0] as usize;
    let types: Vec<i64> = Vec::try_from(&t["node_type"]).unwrap();
    let pos: Vec<f64> = Vec::try_from(t["position"].reshape([-1])).unwrap();
    let dir: Vec<f32> = Vec::try_from(t["direction"].reshape([-1])).unwrap();
    let pairs = |k: &str| -> Vec<[u32; 2]> {
        let v: Vec<i64> = Vec::try_from(t[k].reshape([-1])).unwrap();
        v.chunks(2).map(|c| [c[0] as u32, c[1] as u32]).collect()
    };
    let force: Vec<f64> = Vec::try_from(&t["force"]).unwrap();
    let no = t["n_object"].int64_value(&[0]) as usize;
    GraphRow {
        object_id: "golden".into(),
        category: "test".into(),
        grasp_id: 0,
        youngs_modulus: t["modulus"].double_value(&[0]),
        poisson_ratio: 0.3,
        pose: [0.0; 16],
        finger_q: [0.0; 2],
        n_object: no as u32,
        node_type: types.iter().map(|&v| v as u8).collect(),
        position: (0..n)
            .map(|i| [pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]])
            .collect(),
        direction: (0..n)
            .map(|i| [dir[3 * i], dir[3 * i + 1], dir[3 * i + 2]])
            .collect(),
        mesh_edges: pairs("mesh_edges"),
        contact_edges: pairs("contact_edges"),
        substep: (1..=force.len() as u16).collect(),
        stress: vec![vec![0.0; no]; force.len()],
        displacement: vec![vec![[0.0; 3]; no]; force.len()],
        force,
        split_grasp: "train".into(),
        split_modulus: "train".into(),
        split_object: "train".into(),
    }
}

fn assert_close(what: &str, a: &Tensor, b: &Tensor, rel: f64) {
    assert_eq!(a.size(), b.size(), "{what}: shapes");
    let a = a.to_kind(Kind::Double);
    let b = b.to_kind(Kind::Double);
    let nan_a = a.isnan();
    assert!(
        nan_a.eq_tensor(&b.isnan()).all().int64_value(&[]) == 1,
        "{what}: NaN pattern"
    );
    let (a, b) = (a.nan_to_num(0.0, None, None), b.nan_to_num(0.0, None, None));
    let d = max_abs(&(&a - &b));
    let scale = max_abs(&b).max(1e-30);
    assert!(
        d <= rel * scale,
        "{what}: max |Δ| {d:e} against scale {scale:e}"
    );
}

#[test]
fn golden_against_the_pytorch_reference() {
    let _rng = crate::test_rng();
    for name in [
        "per_block_layernorm",
        "shared_force_on_nodes",
        "stress_only",
    ] {
        let dir = fixture_dir(name);
        let m = GraspNet::load(&dir, Device::Cpu).unwrap_or_else(|e| panic!("{name}: {e}"));
        let g_t = tensors(&dir.join("graph.safetensors"));
        let e = tensors(&dir.join("expected.safetensors"));
        let row = fixture_row(&g_t);
        let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
        let pos = GraphInput::positions(&row, Device::Cpu);
        for (s, &force) in row.force.iter().enumerate() {
            let f = Tensor::from_slice(&[force as f32]);
            let feats = m.features(&g, &pos, &f);
            assert_close(
                &format!("{name} node features"),
                &feats.node,
                &e[&format!("node_features_{s}")],
                1e-6,
            );
            assert_close(
                &format!("{name} mesh features"),
                &feats.mesh_edge,
                &e[&format!("mesh_features_{s}")],
                1e-6,
            );
            assert_close(
                &format!("{name} contact features"),
                &feats.contact_edge,
                &e[&format!("contact_features_{s}")],
                1e-6,
            );
            let out = tch::no_grad(|| m.forward_normalized(&g, &pos, &f));
            assert_close(
                &format!("{name} outputs"),
                &out,
                &e[&format!("out_{s}")],
                1e-4,
            );
            let p = tch::no_grad(|| m.denormalize(&out));
            assert_close(
                &format!("{name} stress"),
                &p.stress,
                &e[&format!("stress_{s}")],
                1e-4,
            );
            assert_close(
                &format!("{name} displacement"),
                &p.displacement,
                &e[&format!("displacement_{s}")],
                1e-4,
            );
            let loss = tch::no_grad(|| m.loss(&g, &pos, &f, &g_t["targets"]));
            assert_close(
                &format!("{name} loss"),
                &loss.reshape([1]),
                &e[&format!("loss_{s}")],
                1e-4,
            );
        }
    }
}

#[test]
fn overfitting_one_graph_drops_the_loss_a_hundredfold() {
    let _rng = crate::test_rng();
    // every node within the 3 blocks' reach of the contacts, so the targets are learnable
    let row = five_node_row();
    let m = model_with_stats(
        ModelConfig {
            latent: 32,
            ..small_config()
        },
        std::slice::from_ref(&row),
    );
    let data = Dataset::new(std::slice::from_ref(&row), Device::Cpu).unwrap();
    let all: Vec<_> = (0..row.force.len()).map(|s| (0, s)).collect();
    let (g, pos, force, t) = data.batch(&all);
    let loss0 = tch::no_grad(|| m.loss(&g, &pos, &force, &t)).double_value(&[]);
    // the loss of predicting the mean of every target (0 in normalised units)
    let nt = m.normalized_targets(&t);
    let mean_loss = loss_of(&nt.zeros_like(), &nt).double_value(&[]);
    let mut opt = nn::Adam::default().build(&m.vs, 1e-3).unwrap();
    let mut last = loss0;
    for _ in 0..2000 {
        let loss = m.loss(&g, &pos, &force, &t);
        opt.backward_step(&loss);
        last = loss.double_value(&[]);
        if last < loss0.min(mean_loss) / 300.0 {
            break;
        }
    }
    let last = tch::no_grad(|| m.loss(&g, &pos, &force, &t))
        .double_value(&[])
        .max(last);
    assert!(
        last < loss0 / 100.0 && last < mean_loss / 100.0,
        "loss {loss0:.3e} → {last:.3e} (mean predictor {mean_loss:.3e})"
    );
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let _rng = crate::test_rng();
    let row = box_graph(&BoxSpec::default(), 3);
    let mut cfg = small_config();
    cfg.layer_norm = true;
    cfg.log_stress = true;
    let m = model_with_stats(cfg, std::slice::from_ref(&row));
    let dir = tempfile::tempdir().unwrap();
    m.save(dir.path()).unwrap();
    let back = GraspNet::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(back.config, m.config);
    let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
    let pos = GraphInput::positions(&row, Device::Cpu);
    let f = Tensor::from_slice(&[9.0f32]);
    let (a, b) = tch::no_grad(|| {
        (
            m.forward_normalized(&g, &pos, &f),
            back.forward_normalized(&g, &pos, &f),
        )
    });
    assert!(a.equal(&b), "outputs after reload differ");
    assert!(m.norms.output.std.equal(&back.norms.output.std));
    // a directory without a config is a clear error
    let empty = tempfile::tempdir().unwrap();
    let err = GraspNet::load(empty.path(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn gradients_wrt_gripper_positions_match_finite_differences() {
    let _rng = crate::test_rng();
    let row = box_graph(&BoxSpec::default(), 0);
    let mut m = model_with_stats(small_config(), std::slice::from_ref(&row));
    m.vs.double();
    let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
    let no = row.n_object as i64;
    let n = row.node_type.len() as i64;
    let base = GraphInput::positions(&row, Device::Cpu).to_kind(Kind::Double);
    let force = Tensor::from_slice(&[10.0f64]);
    tch::manual_seed(3);
    let w_s = Tensor::randn([no], (Kind::Double, Device::Cpu));
    let w_d = Tensor::randn([no, 3], (Kind::Double, Device::Cpu));
    // a scalar of both heads in normalised units (the stress ReLU would zero some gradients)
    let q = |pos: &Tensor| {
        let out = m.forward_normalized(&g, pos, &force);
        (out.select(1, 0) * &w_s).sum(Kind::Double) + (out.narrow(1, 1, 3) * &w_d).sum(Kind::Double)
    };
    let grip = base.narrow(0, no, n - no).detach().set_requires_grad(true);
    let pos = Tensor::cat(&[base.narrow(0, 0, no), grip.shallow_clone()], 0);
    q(&pos).backward();
    let grad = grip.grad();
    assert!(max_abs(&grad) > 0.0, "gradient reaches the gripper nodes");
    // the gripper nodes in contact, and every coordinate of a few of them
    let contacts: Vec<i64> = row
        .contact_edges
        .iter()
        .map(|e| e[1] as i64 - no)
        .take(4)
        .collect();
    let h = 1e-7;
    for &k in &contacts {
        for c in 0..3 {
            let fd = tch::no_grad(|| {
                let plus = base.copy();
                let _ = plus.get(no + k).get(c).g_add_scalar_(h);
                let minus = base.copy();
                let _ = minus.get(no + k).get(c).g_add_scalar_(-h);
                (q(&plus).double_value(&[]) - q(&minus).double_value(&[])) / (2.0 * h)
            });
            let ad = grad.double_value(&[k, c]);
            assert!(
                (fd - ad).abs() <= 1e-4 * (ad.abs() + fd.abs()) + 1e-6 * max_abs(&grad),
                "node {k} coord {c}: fd {fd:e} vs autograd {ad:e}"
            );
        }
    }
}

#[test]
fn paper_preset_starts_with_bounded_outputs() {
    let _rng = crate::test_rng();
    let mut spec = BoxSpec::with_vertices(300);
    spec.substeps = 2;
    let row = box_graph(&spec, 1);
    let m = model_with_stats(
        ModelConfig::preset(Preset::Paper),
        std::slice::from_ref(&row),
    );
    let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
    let pos = GraphInput::positions(&row, Device::Cpu);
    let out = tch::no_grad(|| m.forward_normalized(&g, &pos, &Tensor::from_slice(&[5.0f32])));
    assert!(
        max_abs(&out) < 1e3,
        "initial outputs reach {:e}",
        max_abs(&out)
    );
}

#[test]
fn chunked_inference_matches_the_autograd_path() {
    let _rng = crate::test_rng();
    // more directed mesh edges than one chunk, so chunk boundaries are crossed
    let mut spec = BoxSpec::with_vertices(300);
    spec.substeps = 1;
    let row = box_graph(&spec, 4);
    assert!(2 * row.mesh_edges.len() as i64 > 2 * crate::model::EDGE_CHUNK);
    let m = model_with_stats(small_config(), std::slice::from_ref(&row));
    let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
    let pos = GraphInput::positions(&row, Device::Cpu);
    let f = Tensor::from_slice(&[15.0f32]);
    let with_grad = m.forward_normalized(&g, &pos, &f);
    assert!(with_grad.requires_grad());
    let inference = tch::no_grad(|| m.forward_normalized(&g, &pos, &f));
    assert_close("chunked inference", &inference, &with_grad.detach(), 1e-5);
    // bfloat16 inference (its own ReLU) stays within bfloat16's rounding of float32
    let dir = tempfile::tempdir().unwrap();
    m.save(dir.path()).unwrap();
    let mut m16 = GraspNet::load(dir.path(), Device::Cpu).unwrap();
    m16.set_kind(Kind::BFloat16);
    let bf16 = tch::no_grad(|| m16.forward_normalized(&g, &pos, &f));
    let rel = max_abs(&(&bf16 - &inference)) / max_abs(&inference);
    assert!(rel < 5e-2, "bfloat16 inference is {rel:.2e} from float32");
}

#[test]
fn pruning_unreachable_gripper_nodes_keeps_the_outputs() {
    let _rng = crate::test_rng();
    let row = box_graph(&BoxSpec::default(), 1);
    let cfg = small_config();
    let m = model_with_stats(cfg.clone(), std::slice::from_ref(&row));
    let run = |r: &GraphRow| predict_at_12_newtons(&m, r);
    let full = run(&row);
    let pruned_row = crate::graph::prune_unreachable(&row, cfg.blocks as usize);
    assert!(
        pruned_row.node_type.len() < row.node_type.len(),
        "the box graph has gripper nodes out of reach"
    );
    let pruned = run(&pruned_row);
    let ds = max_abs(&(&full.stress - &pruned.stress));
    let dd = max_abs(&(&full.displacement - &pruned.displacement));
    assert!(
        ds <= 1e-5 * (1.0 + max_abs(&full.stress)),
        "stress differs by {ds}"
    );
    assert!(
        dd <= 1e-5 * (1e-6 + max_abs(&full.displacement)),
        "displacement differs by {dd}"
    );
    // one hop short of the receptive field drops nodes that matter
    let short = run(&crate::graph::prune_unreachable(
        &row,
        cfg.blocks as usize - 1,
    ));
    assert!(
        max_abs(&(&full.displacement - &short.displacement)) > 1e-3 * max_abs(&full.displacement)
    );
}

/// This package's directory: cargo's run-time `CARGO_MANIFEST_DIR` (it sets it for tests and
/// benches), else the compile-time one. A test binary reused from a checkout at another path
/// keeps that path in its compile-time value.
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

/// The CPU preset at test size: global block, force at the decoder, log stress.
fn cpu_config() -> ModelConfig {
    ModelConfig {
        latent: 16,
        blocks: 3,
        noise_std: 0.0,
        zero_init_residual: false,
        ..ModelConfig::preset(Preset::Cpu)
    }
}

/// Every trainable variable's gradient after `loss.backward()`, the gradients then cleared.
fn gradients(m: &GraspNet, loss: &Tensor) -> Vec<Tensor> {
    loss.backward();
    take_gradients(m)
}

/// `model_with_stats` with every weight halved. PyTorch's default init without the
/// zero-initialised residuals compounds through the blocks (outputs of about 1500 normalised
/// units on the box graphs, whose log stress overflows float32): halved, the comparisons run
/// where the losses and gradients are finite, with every weight still taking part.
fn halved_model(cfg: ModelConfig, rows: &[GraphRow]) -> GraspNet {
    let m = model_with_stats(cfg, rows);
    tch::no_grad(|| {
        for mut v in m.vs.trainable_variables() {
            let _ = v.f_mul_scalar_(0.5).unwrap();
        }
    });
    m
}

/// A split step's loss and the gradients it left in `m` match the plain step's (`plain`,
/// `plain_grads`) on one thread and on two, and the two give the same bits. `step` runs one
/// split step with the given split and Adam, after `tch::manual_seed(seed)` (the plain step's
/// seed, so that the noise is the same); it returns the loss and the rows it is a mean over,
/// which must be `n`.
fn assert_split_matches_plain(
    m: &GraspNet,
    plain: &Tensor,
    plain_grads: &[Tensor],
    n: f64,
    seed: i64,
    step: impl Fn(&mut crate::split::SplitStep, &mut crate::adam::Adam) -> (Tensor, f64),
) {
    let mut by_threads = Vec::new();
    for threads in [1, 2] {
        // Adam at a zero learning rate leaves the weights, and the gradients it stepped on
        let mut opt = crate::adam::Adam::new(&m.vs, 0.0);
        let mut split = crate::split::SplitStep::new(m, threads);
        tch::manual_seed(seed);
        let (loss, rows) = step(&mut split, &mut opt);
        assert_eq!(rows, n);
        assert_close("loss", &loss, &plain.detach(), 1e-5);
        let gs = take_gradients(m);
        assert_eq!(gs.len(), plain_grads.len());
        for (i, (a, b)) in gs.iter().zip(plain_grads).enumerate() {
            assert_close(&format!("gradient {i} on {threads} thread(s)"), a, b, 1e-4);
        }
        by_threads.push((loss, gs));
    }
    assert!(
        plain_grads.iter().map(max_abs).sum::<f64>() > 0.0,
        "gradients flowed"
    );
    // the halves are the same on one thread or two: the same bits
    let ((l1, g1), (l2, g2)) = (&by_threads[0], &by_threads[1]);
    assert_eq!(l1.double_value(&[]), l2.double_value(&[]));
    for (a, b) in g1.iter().zip(g2) {
        assert!(a.equal(b), "one thread and two give the same gradients");
    }
}

/// Every trainable variable's gradient, the gradients then cleared.
fn take_gradients(m: &GraspNet) -> Vec<Tensor> {
    m.vs.trainable_variables()
        .iter()
        .map(|v| {
            let g = v.grad();
            assert!(
                g.defined(),
                "every trainable variable takes part in the loss"
            );
            let c = g.copy();
            let _ = v.grad().zero_();
            c
        })
        .collect()
}

#[test]
fn substeps_sharing_one_processor_pass_give_the_plain_losses_and_gradients() {
    let _rng = crate::test_rng();
    let rows = vec![
        box_graph(&BoxSpec::default(), 0),
        box_graph(&BoxSpec::default(), 1),
    ];
    let m = halved_model(cpu_config(), &rows);
    let data = Dataset::new(&rows, Device::Cpu).unwrap();
    let units: [&[crate::train::Sample]; 2] = [&[(0, 0), (0, 2), (0, 3)], &[(1, 1), (1, 0)]];
    let (g, pos, graph_of, force, t) = data.batch_shared(&units);
    assert_eq!(graph_of, [0, 0, 0, 1, 1]);
    let shared = m.noisy_loss_shared(&g, &pos, &graph_of, &force, &t, None);
    // the plain path: every sample's graph in the union, the force a per-graph input
    let flat: Vec<crate::train::Sample> = units.iter().flat_map(|u| u.iter().copied()).collect();
    let (g1, pos1, force1, t1) = data.batch(&flat);
    let plain = m.loss(&g1, &pos1, &force1, &t1);
    assert_close("loss", &shared.detach(), &plain.detach(), 1e-5);
    let (gs, gp) = (gradients(&m, &shared), gradients(&m, &plain));
    assert!(
        shared.double_value(&[]).is_finite(),
        "a finite loss to compare"
    );
    assert_eq!(gs.len(), gp.len());
    for (i, (a, b)) in gs.iter().zip(&gp).enumerate() {
        assert_close(&format!("gradient {i}"), a, b, 1e-4);
    }
    assert!(
        gs.iter().map(max_abs).sum::<f64>() > 0.0,
        "gradients flowed"
    );
    // and the force matters: the same graph at two forces gives two outputs
    let out = tch::no_grad(|| m.forward_shared(&g, &pos, &graph_of, &force));
    let no = rows[0].n_object as i64;
    assert!(max_abs(&(out.narrow(0, 0, no) - out.narrow(0, no, no))) > 1e-6);
}

/// Force ramps of 2, 1 and 2 substeps on the three box graphs of [`split_ramp_step_matches_plain`].
const RAMPS: [&[crate::train::Sample]; 3] = [&[(0, 0), (0, 2)], &[(1, 2)], &[(2, 0), (2, 2)]];

/// A model of `base` with noise on interior nodes, on three box graphs, whose split step on
/// [`RAMPS`] gives the plain step's loss and gradients (`assert_split_matches_plain`), with the
/// noise and the grasp-contrast term so that every part of the plain step's loss is split.
/// Returns the model and its data.
fn split_ramp_step_matches_plain(base: ModelConfig) -> (GraspNet, Dataset) {
    let rows: Vec<GraphRow> = (0..3).map(|i| box_graph(&BoxSpec::default(), i)).collect();
    let cfg = ModelConfig {
        noise_std: 2e-4,
        ..base
    };
    let m = halved_model(cfg, &rows);
    let data = Dataset::new(&rows, Device::Cpu).unwrap();
    let keys: Vec<usize> = RAMPS.iter().flat_map(|u| u.iter().map(|s| s.1)).collect();
    let sets = ContrastSets::from_keys(&keys);
    assert!(sets.pairs_exist());
    // the plain step: one union, one pass
    tch::manual_seed(11);
    let (g, pos, graph_of, force, t) = data.batch_shared(&RAMPS);
    let plain = m.noisy_loss_shared(&g, &pos, &graph_of, &force, &t, Some(&sets));
    let gp = gradients(&m, &plain);
    assert_split_matches_plain(&m, &plain, &gp, t.size()[0] as f64, 11, |split, opt| {
        split.step(&m, &data, &RAMPS, Some(&sets), opt)
    });
    (m, data)
}

#[test]
fn a_step_split_between_two_threads_gives_the_plain_loss_and_gradients() {
    let _rng = crate::test_rng();
    split_ramp_step_matches_plain(cpu_config());
}

#[test]
fn a_split_step_of_samples_on_their_own_graphs_gives_the_plain_loss_and_gradients() {
    let _rng = crate::test_rng();
    // the `small` layout (force on the contact edges: one graph per sample), with noise
    let rows: Vec<GraphRow> = (0..3).map(|i| box_graph(&BoxSpec::default(), i)).collect();
    let cfg = ModelConfig {
        noise_std: 2e-4,
        ..small_config()
    };
    let m = halved_model(cfg, &rows);
    let data = Dataset::new(&rows, Device::Cpu).unwrap();
    let samples: [crate::train::Sample; 5] = [(0, 0), (1, 2), (2, 1), (0, 3), (2, 2)];
    tch::manual_seed(5);
    let (g, pos, force, t) = data.batch(&samples);
    let plain = m.noisy_loss(&g, &pos, &force, &t, None);
    let gp = gradients(&m, &plain);
    assert_split_matches_plain(&m, &plain, &gp, g.n_object() as f64, 5, |split, opt| {
        split.step_plain(&m, &data, &samples, None, opt)
    });
}

#[test]
fn the_global_latent_reaches_every_object_node() {
    let _rng = crate::test_rng();
    let row = box_graph(&BoxSpec::default(), 1);
    // the gripper node farthest from every object node: no contact edge, so beyond the reach
    // of one block
    let no = row.n_object as usize;
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
    let far = (no..row.position.len())
        .max_by(|&i, &j| {
            let d = |g: usize| {
                (0..no)
                    .map(|o| dist(row.position[g], row.position[o]))
                    .fold(f64::INFINITY, f64::min)
            };
            d(i).total_cmp(&d(j))
        })
        .unwrap();
    assert!(
        row.contact_edges
            .iter()
            .all(|e| e[0] as usize != far && e[1] as usize != far)
    );
    let moved_output = |cfg: ModelConfig| {
        let m = model_with_stats(cfg, std::slice::from_ref(&row));
        let g = GraphInput::from_row(&row, Device::Cpu).unwrap();
        let pos = GraphInput::positions(&row, Device::Cpu);
        let f = Tensor::from_slice(&[12.0f32]);
        let base = tch::no_grad(|| m.forward_normalized(&g, &pos, &f));
        // move that gripper node by 5 mm
        let n = pos.size()[0];
        let shift = Tensor::zeros([n, 3], (Kind::Float, Device::Cpu));
        let _ = shift.get(far as i64).fill_(0.005);
        let moved = tch::no_grad(|| m.forward_normalized(&g, &(&pos + shift), &f));
        max_abs(&(moved - base))
    };
    // without the grasp descriptors, which would carry the pad's move to the global latent
    // directly, and without the grasp frame, which carries it to every node's features
    let one_block = |global: bool| {
        let mut c = ModelConfig {
            blocks: 1,
            global_block: global,
            ..cpu_config()
        };
        c.features.grasp_descriptors = false;
        c.features.grasp_frame = false;
        c
    };
    assert_eq!(
        moved_output(one_block(false)),
        0.0,
        "without the global latent a far pad node is out of reach of one block"
    );
    assert!(
        moved_output(one_block(true)) > 1e-6,
        "the global latent carries it to the object"
    );
}

#[test]
fn the_cpu_preset_saves_and_loads() {
    let _rng = crate::test_rng();
    let row = box_graph(&BoxSpec::default(), 2);
    let m = model_with_stats(cpu_config(), std::slice::from_ref(&row));
    assert!(m.norms.force.is_some() && !m.reuses_object());
    let dir = tempfile::tempdir().unwrap();
    m.save(dir.path()).unwrap();
    let back = GraspNet::load(dir.path(), Device::Cpu).unwrap();
    let a = predict_at_12_newtons(&m, &row);
    let b = predict_at_12_newtons(&back, &row);
    assert_close("stress", &a.stress, &b.stress, 1e-6);
    assert_close("displacement", &a.displacement, &b.displacement, 1e-6);
}

#[test]
fn the_grasp_level_loss_is_the_squared_log_error_of_each_samples_q() {
    let _rng = crate::test_rng();
    let rows = vec![box_graph(&BoxSpec::default(), 0)];
    let m = model_with_stats(
        ModelConfig {
            q_loss_weight: 0.5,
            masked_q_loss_weight: 0.0,
            ..cpu_config()
        },
        &rows,
    );
    // two samples of 3 and 2 object nodes: [stress (Pa), dx, dy, dz (m)]
    let t = Tensor::from_slice(&[
        100.0f32, 1e-3, 0.0, 0.0, //
        300.0, 0.0, 2e-3, 0.0, //
        200.0, 0.0, 0.0, 3e-3, //
        50.0, 4e-3, 0.0, 0.0, //
        150.0, 0.0, 0.0, 0.0,
    ])
    .reshape([5, 4]);
    let counts = [3i64, 2];
    // predicting the targets exactly: no grasp-level error
    let exact = m.normalized_targets(&t);
    assert!(m.q_loss(&exact, &t, &counts).double_value(&[]).abs() < 1e-6);
    // the first sample at twice its stresses and three times its displacements
    let scale = Tensor::from_slice(&[2.0f32, 3.0, 3.0, 3.0]);
    let t2 = Tensor::cat(&[t.narrow(0, 0, 3) * &scale, t.narrow(0, 3, 2)], 0);
    let got = m
        .q_loss(&m.normalized_targets(&t2), &t, &counts)
        .double_value(&[]);
    let ls = ((2.0 * 200.0 + 1.0) / (200.0 + 1.0f64)).ln();
    let lu = ((3.0 * 2e-3 + 1e-6) / (2e-3 + 1e-6f64)).ln();
    let want = (ls * ls + lu * lu) / 2.0;
    assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
    // and the training loss adds it with its weight, on the shared and the plain path alike
    let data = Dataset::new(&rows, Device::Cpu).unwrap();
    let units: [&[crate::train::Sample]; 1] = [&[(0, 0), (0, 2)]];
    let (g, pos, graph_of, force, tt) = data.batch_shared(&units);
    let shared = m.noisy_loss_shared(&g, &pos, &graph_of, &force, &tt, None);
    let (g1, pos1, force1, t1) = data.batch(&[(0, 0), (0, 2)]);
    let plain = m.loss(&g1, &pos1, &force1, &t1);
    assert_close(
        "loss with the grasp-level term",
        &shared.detach(),
        &plain.detach(),
        1e-5,
    );
    let out = tch::no_grad(|| m.forward_normalized(&g1, &pos1, &force1));
    let node = loss_of(&out, &m.normalized_targets(&t1));
    let q = m.q_loss(&out, &t1, &g1.object_counts);
    assert_close("node + 0.5 q", &plain.detach(), &(node + q * 0.5), 1e-5);
}

#[test]
fn the_masked_stress_term_compares_the_mean_over_truly_stressed_vertices() {
    let _rng = crate::test_rng();
    let rows = vec![box_graph(&BoxSpec::default(), 0)];
    let m = model_with_stats(
        ModelConfig {
            q_loss_weight: 0.5,
            masked_q_loss_weight: 2.0,
            stress_mask_pa: 500.0,
            ..cpu_config()
        },
        &rows,
    );
    // three samples of 3, 2 and 2 object nodes: [stress (Pa), dx, dy, dz (m)]; the last has no
    // vertex above 500 Pa
    let t = Tensor::from_slice(&[
        100.0f32, 1e-3, 0.0, 0.0, //
        900.0, 0.0, 2e-3, 0.0, //
        600.0, 0.0, 0.0, 3e-3, //
        2000.0, 4e-3, 0.0, 0.0, //
        150.0, 0.0, 0.0, 0.0, //
        400.0, 0.0, 0.0, 0.0, //
        20.0, 0.0, 1e-3, 0.0,
    ])
    .reshape([7, 4]);
    let counts = [3i64, 2, 2];
    let masked = |pred: &Tensor| {
        m.masked_stress_q_loss(&m.normalized_targets(pred), &t, &counts)
            .expect("the term is on")
            .double_value(&[])
    };
    assert!(masked(&t).abs() < 1e-6);
    // predicted stresses: the first sample's masked vertices at 1200 and 600 Pa (mean 900
    // against 750), its unmasked one anywhere; the second's at 1000 against 2000; the third's
    // stresses count for nothing
    let pred = Tensor::from_slice(&[
        5000.0f32, 1e-3, 0.0, 0.0, //
        1200.0, 0.0, 2e-3, 0.0, //
        600.0, 0.0, 0.0, 3e-3, //
        1000.0, 4e-3, 0.0, 0.0, //
        150.0, 0.0, 0.0, 0.0, //
        9000.0, 0.0, 0.0, 0.0, //
        3000.0, 0.0, 1e-3, 0.0,
    ])
    .reshape([7, 4]);
    let a = (901.0f64 / 751.0).ln();
    let b = (1001.0f64 / 2001.0).ln();
    let want = (a * a + b * b) / 2.0;
    let got = masked(&pred);
    assert!((got - want).abs() < 1e-3 * want, "{got} vs {want}");
    // the training loss adds it with its weight beside the grasp-level term
    let out = m.normalized_targets(&pred);
    let node = loss_of(&out, &m.normalized_targets(&t));
    let q = m.q_loss(&out, &t, &counts).double_value(&[]);
    let total = m.loss_with_q(&out, &t, &counts, None).double_value(&[]);
    let want = node.double_value(&[]) + 0.5 * q + 2.0 * got;
    assert!((total - want).abs() < 1e-5 * want, "{total} vs {want}");
    // at weight 0, or without the stress head, there is no term
    let off = |heads| {
        model_with_stats(
            ModelConfig {
                masked_q_loss_weight: if heads == Heads::Both { 0.0 } else { 2.0 },
                heads,
                ..cpu_config()
            },
            &rows,
        )
    };
    assert!(
        off(Heads::Both)
            .masked_stress_q_loss(&out, &t, &counts)
            .is_none()
    );
    let out3 = out.narrow(1, 1, 3);
    assert!(
        off(Heads::DisplacementOnly)
            .masked_stress_q_loss(&out3, &t, &counts)
            .is_none()
    );
}

#[test]
fn contrast_sets_join_equal_keys_in_order_of_first_sight() {
    let sets = ContrastSets::from_keys(&["a", "b", "a", "c", "b"]);
    assert_eq!(sets, ContrastSets::from_keys(&[2, 0, 2, 1, 0]));
    // a, b in sets of two, c alone
    assert_eq!(sets.paired_samples(), 4);
    assert!(!ContrastSets::from_keys(&[1, 2, 3]).pairs_exist());
}

#[test]
fn the_grasp_contrast_loss_sees_differences_within_a_set_and_not_its_level() {
    let _rng = crate::test_rng();
    let rows = vec![box_graph(&BoxSpec::default(), 0)];
    let m = model_with_stats(
        ModelConfig {
            rank_loss_weight: 2.0,
            noise_std: 0.0,
            ..cpu_config()
        },
        &rows,
    );
    // four samples of 2 object nodes each: [stress (Pa), dx, dy, dz (m)]; samples 0 and 1 form
    // one set, 2 and 3 another
    let t = Tensor::from_slice(&[
        100.0f32, 1e-3, 0.0, 0.0, //
        300.0, 0.0, 2e-3, 0.0, //
        200.0, 0.0, 0.0, 3e-3, //
        50.0, 4e-3, 0.0, 0.0, //
        150.0, 0.0, 1e-3, 0.0, //
        250.0, 2e-3, 0.0, 0.0, //
        400.0, 0.0, 0.0, 1e-3, //
        100.0, 0.0, 5e-3, 0.0,
    ])
    .reshape([8, 4]);
    let counts = [2i64; 4];
    let sets = ContrastSets::from_keys(&[0, 0, 1, 1]);
    let loss = |pred: &Tensor| {
        m.contrast_loss(&m.normalized_targets(pred), &t, &counts, &sets)
            .double_value(&[])
    };
    assert!(loss(&t).abs() < 1e-9);
    // a whole set twice as stressed and thrice displaced: ln Q moves by a constant within it
    // (up to the +1 Pa and +1 µm of ln Q), which the grasp-level term sees and this one does not
    let scale = Tensor::from_slice(&[2.0f32, 3.0, 3.0, 3.0]);
    let level = Tensor::cat(&[t.narrow(0, 0, 4) * &scale, t.narrow(0, 4, 4)], 0);
    let q = m
        .q_loss(&m.normalized_targets(&level), &t, &counts)
        .double_value(&[]);
    assert!(loss(&level) < 1e-4 * q, "{} vs {q}", loss(&level));
    // one grasp of the first set scaled: its ln Q moves by ls (lu), centred ±ls/2 in its set of
    // two, so the set's squares sum to (ls² + lu²)/2, over the four paired samples
    let one = Tensor::cat(&[t.narrow(0, 0, 2) * &scale, t.narrow(0, 2, 6)], 0);
    let ls = ((2.0 * 200.0 + 1.0) / (200.0 + 1.0f64)).ln();
    let lu = ((3.0 * 1.5e-3 + 1e-6) / (1.5e-3 + 1e-6f64)).ln();
    let want = (ls * ls + lu * lu) / 8.0;
    let got = loss(&one);
    assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
    // the training loss adds it with its weight; with every sample alone in its set, nothing
    let data = Dataset::new(&rows, Device::Cpu).unwrap();
    let (g, pos, force, tt) = data.batch(&[(0, 0), (0, 2)]);
    let pair = ContrastSets::from_keys(&[0, 0]);
    let alone = ContrastSets::from_keys(&[0, 1]);
    let with = tch::no_grad(|| m.noisy_loss(&g, &pos, &force, &tt, Some(&pair)));
    let without = tch::no_grad(|| m.noisy_loss(&g, &pos, &force, &tt, Some(&alone)));
    let plain = tch::no_grad(|| m.loss(&g, &pos, &force, &tt));
    let out = tch::no_grad(|| m.forward_normalized(&g, &pos, &force));
    let c = m.contrast_loss(&out, &tt, &g.object_counts, &pair);
    assert_close("without a pair", &without, &plain, 1e-6);
    assert_close("node + 2 contrast", &with, &(plain + c * 2.0), 1e-5);
    // the shared path lists the same samples in the same order: the same loss with the term
    let units: [&[crate::train::Sample]; 1] = [&[(0, 0), (0, 2)]];
    let (g2, pos2, graph_of, force2, t2) = data.batch_shared(&units);
    let shared =
        tch::no_grad(|| m.noisy_loss_shared(&g2, &pos2, &graph_of, &force2, &t2, Some(&pair)));
    assert_close("shared path with the term", &shared, &with, 1e-5);
}

/// `cpu_config` with the rigid-motion head.
fn rigid_config() -> ModelConfig {
    ModelConfig {
        rigid_head: true,
        ..cpu_config()
    }
}

#[test]
fn the_rigid_head_adds_one_rigid_motion_of_each_object() {
    let _rng = crate::test_rng();
    let rows = vec![
        box_graph(&BoxSpec::default(), 0),
        box_graph(&BoxSpec::default(), 1),
    ];
    let m = halved_model(rigid_config(), &rows);
    let head = m.net.rigid.as_ref().expect("the model has the head");
    let last = head.layers.last().unwrap();
    // the head's outputs without its last layer's weights: its bias, (a, b), for every sample
    let (a, b) = ([0.4f32, -0.2, 0.1], [0.3f32, 0.5, -0.6]);
    let field = |with_motion: bool| {
        tch::no_grad(|| {
            let _ = last.ws.shallow_clone().zero_();
            let bias: Vec<f32> = if with_motion {
                a.iter().chain(&b).copied().collect()
            } else {
                vec![0.0; 6]
            };
            last.bs
                .as_ref()
                .unwrap()
                .shallow_clone()
                .copy_(&Tensor::from_slice(&bias));
        });
        let data = Dataset::new(&rows, Device::Cpu).unwrap();
        let (g, pos, force, _) = data.batch(&[(0, 0), (1, 2)]);
        let p = tch::no_grad(|| m.predict(&g, &pos, &force));
        (p, pos, g)
    };
    let (moved, pos, g) = field(true);
    let (still, _, _) = field(false);
    // by hand: σ the mean std of the displacement targets, c and ℓ each object's centroid and
    // RMS radius, t = a σ, ω = b σ / ℓ, Δu = t + ω × (x − c) at every object node
    let std: Vec<f64> = Vec::<f64>::try_from(m.norms.output.std.to_kind(Kind::Double)).unwrap();
    let sigma = (std[1] + std[2] + std[3]) / 3.0;
    let object_pos = pos.index_select(0, &g.object_index).to_kind(Kind::Double);
    let pos: Vec<Vec<f64>> = Vec::<Vec<f64>>::try_from(object_pos).unwrap();
    let du: Vec<Vec<f64>> =
        Vec::<Vec<f64>>::try_from((moved.displacement - still.displacement).to_kind(Kind::Double))
            .unwrap();
    let no = rows[0].n_object as usize;
    assert_eq!(g.object_counts, [no as i64, no as i64]);
    for s in 0..2 {
        let x: Vec<&Vec<f64>> = (0..no).map(|i| &pos[s * no + i]).collect();
        let c: Vec<f64> = (0..3)
            .map(|k| x.iter().map(|p| p[k]).sum::<f64>() / no as f64)
            .collect();
        let ell = (x
            .iter()
            .map(|p| (0..3).map(|k| (p[k] - c[k]).powi(2)).sum::<f64>())
            .sum::<f64>()
            / no as f64)
            .sqrt();
        let t: Vec<f64> = a.iter().map(|&v| v as f64 * sigma).collect();
        let w: Vec<f64> = b.iter().map(|&v| v as f64 * sigma / ell).collect();
        for (i, p) in x.iter().enumerate() {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let want = [
                t[0] + w[1] * d[2] - w[2] * d[1],
                t[1] + w[2] * d[0] - w[0] * d[2],
                t[2] + w[0] * d[1] - w[1] * d[0],
            ];
            let got = &du[s * no + i];
            for k in 0..3 {
                assert!(
                    (got[k] - want[k]).abs() <= 1e-4 * sigma,
                    "sample {s} node {i} axis {k}: {} against {}",
                    got[k],
                    want[k]
                );
            }
        }
    }
    // the stress is not moved
    assert!(max_abs(&(moved.stress - still.stress)) == 0.0);
}

#[test]
fn with_the_rigid_head_shared_and_split_steps_give_the_plain_losses_and_gradients() {
    let _rng = crate::test_rng();
    // the split step against the plain one; every gradient compared, the head's among them
    let (m, data) = split_ramp_step_matches_plain(rigid_config());
    assert!(m.vs.variables().keys().any(|n| n.starts_with("rigid.")));
    assert!(!m.reuses_object());
    // the ramp's shared pass against every sample's own graph (no noise on that comparison)
    let (g, pos, graph_of, force, _) = data.batch_shared(&RAMPS);
    let flat: Vec<crate::train::Sample> = RAMPS.iter().flat_map(|u| u.iter().copied()).collect();
    let (g1, pos1, force1, _) = data.batch(&flat);
    let shared = tch::no_grad(|| m.forward_shared(&g, &pos, &graph_of, &force));
    let plain = tch::no_grad(|| m.forward_normalized(&g1, &pos1, &force1));
    assert_close("outputs", &shared, &plain, 1e-5);
}
