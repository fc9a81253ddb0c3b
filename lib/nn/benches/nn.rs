//! `cargo bench -p defgrasp-nn --bench nn` (`make bench-nn`): speed of the paper-sized network.
//!
//! 1. For box graphs of about 300, 1000 and 3000 object vertices squeezed by the two Franka pads
//!    (`defgrasp_nn::synthetic`, 1584 pad nodes at 2.5 mm): forward and train-step (forward +
//!    backward + Adam) times of this crate and of the PyTorch reference
//!    (`reference/gnn_reference.py bench`, spawned on the same normalised features), same threads.
//! 2. 100 grasps of a 1000-vertex object (one force each): inference time in float32 and
//!    bfloat16, as one stream of passes on `--threads` libtorch threads and (on the CPU) on that
//!    many worker threads with one libtorch thread each, as `predict` and `refine` run; one grasp
//!    per pass or 4 joined; keeping the gripper nodes within the network's 15-hop reach (exact)
//!    or only those within 4 or 2 hops (approximate); computing the object's latents once and
//!    per grasp only what the grasp changes (`defgrasp_nn::reuse`, exact; what `predict` does on
//!    the CPU); and what each variant costs in accuracy against float32 (relative mean error of
//!    the fields, Kendall τ of the grasps ranked by mean stress and by mean displacement). Graph
//!    building is timed too.
//! 3. On the CPU with more than one thread: 100 antipodal grasps on one object of each default
//!    family, meshed at about 1000 vertices (the box's pads touch a whole face, real grasps a
//!    patch): full passes against reused object latents, bfloat16 (and float32 for the cuboid),
//!    with the fraction of a full pass's edge and node updates the reuse runs.
//!
//! 0. With `--train-graphs PATH` (a `graphs` table, e.g. the demo's): training throughput in
//!    samples per second for the demo's former and present settings, the present ones with each
//!    step's pass on one union and split between two threads as `train` runs it on the CPU
//!    (`--train-only`: only this).
//!
//! Arguments (after `--`): `--threads N` (default 2), `--device cpu|cuda`, `--quick` (fewer
//! repetitions and grasps), `--full` (also one stream with 5 grasps per pass in float32 and 5
//! and 10 in bfloat16, and part 3 in float32 for every family), `--inference-only` (parts 2
//! and 3 only), `--family-only` (part 3 only). The weights are random (PyTorch's default
//! init) unless `DEFGRASP_BENCH_MODEL=DIR` names a trained model directory.
//! `DEFGRASP_BENCH_FAMILIES=cuboid,cup` limits part 3 to those families;
//! `DEFGRASP_BENCH_REPEATS=N` reports the fastest of N runs of each part-3 timing (on shared
//! machines one run can take 1.5× another).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_nn::config::{ModelConfig, Preset};
use defgrasp_nn::graph::{GraphInput, prune_unreachable};
use defgrasp_nn::net::GraspNet;
use defgrasp_nn::predict::{PredictOptions, predict_rows_parallel};
use defgrasp_nn::split::SplitStep;
use defgrasp_nn::train::{Dataset, fit_normalizers};
use defgrasp_testkit::graphs::{BoxSpec, box_graph};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor, nn};

/// libtorch's OpenMP reads OMP_WAIT_POLICY when it loads; spinning threads stall on virtual
/// machines, so re-run this process with the passive policy when it is unset.
fn ensure_omp_passive() {
    if std::env::var_os("OMP_WAIT_POLICY").is_some() {
        return;
    }
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().expect("own path");
    let err = Command::new(exe)
        .args(std::env::args_os().skip(1))
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .exec();
    eprintln!("warning: could not re-execute with OMP_WAIT_POLICY=PASSIVE: {err}");
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

fn time_ms(reps: usize, device: Device, mut f: impl FnMut()) -> f64 {
    f();
    sync(device);
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                sync(device);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

fn bench_config() -> ModelConfig {
    // PyTorch's default init, as the reference uses (timing does not depend on it)
    ModelConfig {
        zero_init_residual: false,
        ..ModelConfig::preset(Preset::Paper)
    }
}

/// The paper-sized model with random weights and normalisers fitted to `rows`.
fn model_for(rows: &[GraphRow], device: Device) -> GraspNet {
    tch::manual_seed(0);
    let mut m = GraspNet::new(bench_config(), device).unwrap();
    let data = Dataset::new(rows, device).unwrap();
    let samples: Vec<_> = (0..rows.len()).map(|r| (r, 0)).collect();
    fit_normalizers(&mut m, &data, &samples);
    m
}

fn python() -> String {
    std::env::var("VIRTUAL_ENV")
        .map(|v| format!("{v}/bin/python"))
        .unwrap_or_else(|_| "python3".into())
}

/// Times the PyTorch reference on `file`; None when Python or torch is unavailable.
fn reference(file: &Path, threads: usize, reps: usize) -> Option<(f64, f64)> {
    let script = manifest_dir().join("reference/gnn_reference.py");
    let out = Command::new(python())
        .arg(&script)
        .arg("bench")
        .arg(file)
        .arg(threads.to_string())
        .arg(reps.to_string())
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .env("THP_MEM_ALLOC_ENABLE", "1")
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!("reference failed: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(
        out.stdout
            .split(|&b| b == b'\n')
            .find(|l| l.starts_with(b"{"))?,
    )
    .ok()?;
    Some((v["forward_ms"].as_f64()?, v["train_step_ms"].as_f64()?))
}

fn section_speed(device: Device, threads: usize, quick: bool) {
    println!(
        "## forward and train step, paper preset (latent 128, 15 blocks), {threads} threads, {device:?}"
    );
    println!();
    println!(
        "| object vertices | nodes | directed edges | GFLOP fwd | forward ms | ref forward ms | train step ms | ref train step ms | step ratio ref/ours |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let dir = tempfile::tempdir().unwrap();
    for n in [300usize, 1000, 3000] {
        let mut spec = BoxSpec::with_vertices(n);
        spec.substeps = 1;
        let row = box_graph(&spec, 1);
        let mut m = model_for(std::slice::from_ref(&row), device);
        let g = GraphInput::from_row(&row, device).unwrap();
        let pos = GraphInput::positions(&row, device);
        let force = Tensor::from_slice(&[15.0f32]).to_device(device);
        let t = defgrasp_nn::graph::targets(&row, 0).to_device(device);
        let reps = if quick || n >= 3000 { 2 } else { 3 };
        let fwd = time_ms(reps, device, || {
            let _ = tch::no_grad(|| m.forward_normalized(&g, &pos, &force));
        });
        let mut opt = nn::Adam::default().build(&m.vs, 1e-5).unwrap();
        let step = time_ms(reps, device, || {
            let loss = m.loss(&g, &pos, &force, &t);
            opt.backward_step(&loss);
        });
        // the reference runs on exactly these normalised inputs
        let f = m.features(&g, &pos, &force);
        let file = dir.path().join(format!("graph-{n}.safetensors"));
        let nt = m.normalized_targets(&t);
        let named: Vec<(&str, Tensor)> = vec![
            (
                "node",
                m.norms.node.normalize(&f.node).to_device(Device::Cpu),
            ),
            (
                "mesh_edge",
                m.norms
                    .mesh_edge
                    .normalize(&f.mesh_edge)
                    .to_device(Device::Cpu),
            ),
            (
                "contact_edge",
                m.norms
                    .contact_edge
                    .normalize(&f.contact_edge)
                    .to_device(Device::Cpu),
            ),
            ("mesh_senders", g.mesh_senders.to_device(Device::Cpu)),
            ("mesh_receivers", g.mesh_receivers.to_device(Device::Cpu)),
            ("contact_senders", g.contact_senders.to_device(Device::Cpu)),
            (
                "contact_receivers",
                g.contact_receivers.to_device(Device::Cpu),
            ),
            ("object_index", g.object_index.to_device(Device::Cpu)),
            ("target", nt.to_device(Device::Cpu)),
        ];
        Tensor::write_safetensors(&named, &file).unwrap();
        let r = if device == Device::Cpu {
            reference(&file, threads, reps)
        } else {
            None
        };
        let (em, ec) = (g.mesh_senders.size()[0], g.contact_senders.size()[0]);
        let gflop = m.net.forward_flops(g.n_nodes(), em, ec) / 1e9;
        let (rf, rs) = r.map_or(("–".to_string(), "–".to_string()), |(a, b)| {
            (format!("{a:.0}"), format!("{b:.0}"))
        });
        let ratio = r.map_or("–".to_string(), |(_, b)| format!("{:.2}", b / step));
        println!(
            "| {} | {} | {} | {gflop:.1} | {fwd:.0} | {rf} | {step:.0} | {rs} | {ratio} |",
            row.n_object,
            g.n_nodes(),
            em + ec
        );
        m.vs.freeze();
    }
    println!();
}

fn kendall_tau(a: &[f64], b: &[f64]) -> f64 {
    // τ-b without ties handling beyond skipping tied pairs (the values are continuous)
    let (mut c, mut d) = (0.0f64, 0.0f64);
    for i in 0..a.len() {
        for j in i + 1..a.len() {
            let s = (a[i] - a[j]) * (b[i] - b[j]);
            if s > 0.0 {
                c += 1.0;
            } else if s < 0.0 {
                d += 1.0;
            }
        }
    }
    (c - d) / (c + d).max(1.0)
}

struct Fields {
    stress: Vec<Tensor>,
    disp: Vec<Tensor>,
}

fn infer(
    m: &GraspNet,
    rows: &[GraphRow],
    batch: usize,
    hops: usize,
    device: Device,
) -> (f64, Fields) {
    let t0 = Instant::now();
    let mut out = Fields {
        stress: vec![],
        disp: vec![],
    };
    for chunk in rows.chunks(batch) {
        // graph building is part of the cost of scoring a new grasp
        let inputs: Vec<(GraphInput, Tensor)> = chunk
            .iter()
            .map(|r| {
                let r = prune_unreachable(r, hops);
                (
                    GraphInput::from_row(&r, device).unwrap(),
                    GraphInput::positions(&r, device),
                )
            })
            .collect();
        let g = GraphInput::union(&inputs.iter().map(|x| &x.0).collect::<Vec<_>>());
        let pos = Tensor::cat(&inputs.iter().map(|x| &x.1).collect::<Vec<_>>(), 0);
        let f: Vec<f32> = chunk.iter().map(|r| r.force[0] as f32).collect();
        let p = tch::no_grad(|| m.predict(&g, &pos, &Tensor::from_slice(&f).to_device(device)));
        let p_s = p.stress.to_device(Device::Cpu);
        let p_d = p.displacement.to_device(Device::Cpu);
        let mut off = 0;
        for &no in &g.object_counts {
            out.stress.push(p_s.narrow(0, off, no));
            out.disp.push(p_d.narrow(0, off, no));
            off += no;
        }
    }
    sync(device);
    (t0.elapsed().as_secs_f64(), out)
}

/// How [`infer_workers`] runs: grasps per pass, gripper nodes kept within `hops`, whether the
/// object's latents are reused.
#[derive(Clone, Copy)]
struct Run {
    batch: usize,
    hops: usize,
    reuse: bool,
}

/// As [`infer`] through [`predict_rows_parallel`]: `workers` threads, each with its own model
/// from `dir` and one libtorch thread (what `predict` does on the CPU).
fn infer_workers(
    dir: &Path,
    kind: Kind,
    rows: &[GraphRow],
    run: Run,
    workers: usize,
    device: Device,
) -> (f64, Fields) {
    let (batch, hops, reuse) = (run.batch, run.hops, run.reuse);
    let reach = GraspNet::load(dir, Device::Cpu).map_or(0, |m| m.config.gripper_reach());
    let t0 = Instant::now();
    // within the network's reach `predict` keeps the same nodes itself (pruning, or the reuse
    // plan), so only the approximate variants are pruned here
    let pruned: std::borrow::Cow<[GraphRow]> = if hops >= reach {
        rows.into()
    } else {
        rows.iter()
            .map(|r| prune_unreachable(r, hops))
            .collect::<Vec<_>>()
            .into()
    };
    let load = || {
        let mut m = GraspNet::load(dir, device)?;
        m.set_kind(kind);
        Ok(m)
    };
    let opts = PredictOptions {
        batch_size: batch,
        reuse,
        ..Default::default()
    };
    let preds = predict_rows_parallel(&load, &pruned, &opts, workers, &|_| {}).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let out = Fields {
        stress: preds
            .iter()
            .map(|p| Tensor::from_slice(&p.stress))
            .collect(),
        disp: preds
            .iter()
            .map(|p| {
                let flat: Vec<f32> = p.displacement.iter().flatten().copied().collect();
                Tensor::from_slice(&flat).view([-1, 3])
            })
            .collect(),
    };
    (secs, out)
}

fn mean_rel(a: &[Tensor], b: &[Tensor]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs().sum(Kind::Double).double_value(&[]))
        .sum();
    let den: f64 = b
        .iter()
        .map(|y| y.abs().sum(Kind::Double).double_value(&[]))
        .sum();
    num / den.max(1e-30)
}

fn per_grasp(f: &[Tensor], norm: bool) -> Vec<f64> {
    f.iter()
        .map(|t| {
            let v = if norm {
                t.square()
                    .sum_dim_intlist([1i64].as_slice(), false, Kind::Double)
                    .sqrt()
            } else {
                t.to_kind(Kind::Double)
            };
            v.mean(Kind::Double).double_value(&[])
        })
        .collect()
}

fn section_inference(device: Device, threads: usize, quick: bool, full: bool) {
    let n_grasps = if quick { 20 } else { 100 };
    let mut spec = BoxSpec::with_vertices(1000);
    spec.substeps = 1;
    let rows: Vec<GraphRow> = (0..n_grasps as u32).map(|k| box_graph(&spec, k)).collect();
    let trained = std::env::var("DEFGRASP_BENCH_MODEL").ok();
    let load = || match &trained {
        Some(dir) => GraspNet::load(Path::new(dir), device)
            .expect("DEFGRASP_BENCH_MODEL names a model directory"),
        None => model_for(&rows[..10], device),
    };
    let m = load();
    let mut m16 = load();
    m16.set_kind(Kind::BFloat16);
    let full_nodes: f64 =
        rows.iter().map(|r| r.node_type.len() as f64).sum::<f64>() / rows.len() as f64;
    let pruned_nodes: f64 = rows
        .iter()
        .map(|r| {
            prune_unreachable(r, m.config.gripper_reach())
                .node_type
                .len() as f64
        })
        .sum::<f64>()
        / rows.len() as f64;
    println!(
        "## {n_grasps}-grasp inference, {}-vertex object, {}, {threads} threads, {device:?} (paper: 7.3 s on a GPU, batches of 5)",
        rows[0].n_object,
        match &trained {
            Some(d) => format!(
                "trained model {d} (latent {}, {} blocks)",
                m.config.latent, m.config.blocks
            ),
            None => "paper preset".to_string(),
        }
    );
    println!();
    let hops = |k: usize| {
        rows.iter()
            .map(|r| prune_unreachable(r, k).node_type.len() as f64)
            .sum::<f64>()
            / rows.len() as f64
    };
    let l = m.config.gripper_reach();
    println!(
        "nodes per graph: {full_nodes:.0}; within {l} hops of the object (kept, exact): {pruned_nodes:.0}; within 4 hops: {:.0}; within 2 hops: {:.0}",
        hops(4),
        hops(2)
    );
    let (edge_work, node_work) = reuse_work(&rows, l);
    println!(
        "reusing the object's latents, a grasp runs {:.0} % of a full pass's edge updates and {:.0} % of its node updates",
        100.0 * edge_work,
        100.0 * node_work
    );
    println!();
    println!(
        "| precision | workers × libtorch threads | grasps per pass | gripper nodes kept | object latents | seconds for {n_grasps} grasps | stress rel. error | displacement rel. error | τ mean stress | τ mean displacement |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    // float32, one grasp per pass: the reference the others are compared with
    let (t_ref, reference) = infer(&m, &rows, 1, l, device);
    let s_ref = per_grasp(&reference.stress, false);
    let d_ref = per_grasp(&reference.disp, true);
    println!(
        "| float32 | 1 × {threads} | 1 | within {l} hops | per grasp | {t_ref:.1} | – | – | – | – |"
    );
    let model_dir = tempfile::tempdir().unwrap();
    m.save(model_dir.path()).unwrap();
    // (precision, workers, grasps per pass, hops, reuse the object's latents); 1 worker runs
    // with `threads` libtorch threads, more workers with one each (what `predict` does on the
    // CPU, where it reuses the object's latents by default)
    let w = if device == Device::Cpu { threads } else { 1 };
    let mut variants: Vec<(&str, usize, usize, usize, bool)> = vec![("bfloat16", 1, 1, l, false)];
    if w > 1 {
        variants.extend([
            ("float32", w, 1, l, false),
            ("bfloat16", w, 1, l, false),
            ("bfloat16", w, 4, l, false),
            ("bfloat16", w, 1, 4, false),
            ("bfloat16", w, 1, 2, false),
            ("float32", w, 1, l, true),
            ("bfloat16", w, 1, l, true),
            ("bfloat16", w, 4, l, true),
        ]);
    } else {
        variants.extend([("bfloat16", 1, 1, 4, false), ("bfloat16", 1, 1, 2, false)]);
    }
    if full {
        variants.extend([
            ("float32", 1, 5, l, false),
            ("bfloat16", 1, 5, l, false),
            ("bfloat16", 1, 10, l, false),
        ]);
    }
    // bfloat16 is emulated (and many times slower) without bfloat16 units: not timed there
    let bf16 = !defgrasp_nn::device::bf16_is_emulated(device);
    if !bf16 {
        println!(
            "| bfloat16 | – | – | – | – | not timed: this CPU has no bfloat16 units (AVX-512 BF16, AMX) | – | – | – | – |"
        );
    }
    variants.retain(|v| bf16 || v.0 != "bfloat16");
    for &(kind, workers, batch, k, reuse) in &variants {
        let (t, f) = if workers > 1 {
            let kd = if kind == "float32" {
                Kind::Float
            } else {
                Kind::BFloat16
            };
            let run = Run {
                batch,
                hops: k,
                reuse,
            };
            infer_workers(model_dir.path(), kd, &rows, run, workers, device)
        } else {
            let model = if kind == "float32" { &m } else { &m16 };
            infer(model, &rows, batch, k, device)
        };
        let wt = if workers > 1 {
            format!("{workers} × 1")
        } else {
            format!("1 × {threads}")
        };
        println!(
            "| {kind} | {wt} | {batch} | within {k} hops{} | {} | {t:.1} | {:.2e} | {:.2e} | {:.3} | {:.3} |",
            if k < l { " (approximate)" } else { "" },
            if reuse { "reused (exact)" } else { "per grasp" },
            mean_rel(&f.stress, &reference.stress),
            mean_rel(&f.disp, &reference.disp),
            kendall_tau(&per_grasp(&f.stress, false), &s_ref),
            kendall_tau(&per_grasp(&f.disp, true), &d_ref),
        );
    }
    println!();
    if std::env::var("DEFGRASP_BENCH_MODEL").is_err() {
        println!(
            "(random weights: the errors measure how far reduced precision moves this network's outputs;"
        );
        println!(" set DEFGRASP_BENCH_MODEL=DIR to measure them on a trained model)");
    }
}

/// Mean fractions (edges, nodes) of a full pass's updates that reusing the object's latents runs
/// on `rows`, one grasp per pass, for `blocks` blocks.
fn reuse_work(rows: &[GraphRow], blocks: usize) -> (f64, f64) {
    let plans: Vec<_> = rows
        .iter()
        .filter_map(|r| defgrasp_nn::reuse::plan(&[r], blocks, Device::Cpu))
        .collect();
    let n = plans.len().max(1) as f64;
    (
        plans.iter().map(|p| p.edge_work).sum::<f64>() / n,
        plans.iter().map(|p| p.node_work).sum::<f64>() / n,
    )
}

/// Rows of `n` antipodal grasps (15 N) on the first object of a default family, meshed at about
/// 1000 vertices, built as `graphify` builds them.
fn family_rows(name: &str, n: usize) -> Option<Vec<GraphRow>> {
    use defgrasp_geom::{MeshOptions, mesh_shape};
    use defgrasp_graph::{DEFAULT_CONTACT_RADIUS, GraspState, Material, build_graph};
    use defgrasp_grasp::gripper::{PAD_MESH_SPACING, Pose, pad_surface_mesh};
    use defgrasp_grasp::sampler::{SamplerConfig, sample_grasps};
    let shape = defgrasp_geom::family::family(name, 1, 42)?
        .into_iter()
        .next()?;
    let opts = MeshOptions {
        target_vertices: 1000,
        edge_length: None,
        ..Default::default()
    };
    let mut obj = mesh_shape(&shape, &opts).ok()?;
    obj.object_id = format!("{name}-0");
    let grasps = sample_grasps(
        &obj,
        &SamplerConfig {
            count: n,
            ..SamplerConfig::default()
        },
        42,
    );
    let pad = pad_surface_mesh(PAD_MESH_SPACING);
    let rows: Vec<GraphRow> = grasps
        .rows
        .iter()
        .filter(|g| g.is_ok())
        .filter_map(|g| {
            let pose = Pose::from_row_major(&g.pose);
            let graph = build_graph(&obj, &pose, g.finger_q, &pad, DEFAULT_CONTACT_RADIUS).ok()?;
            let mut r = graph.row(
                (&obj.object_id, &obj.category),
                None,
                GraspState {
                    grasp_id: g.grasp_id,
                    pose: g.pose,
                    finger_q: g.finger_q,
                },
                Material {
                    youngs_modulus: 5e5,
                    poisson_ratio: 0.3,
                },
            );
            r.substep = vec![50];
            r.force = vec![15.0];
            Some(r)
        })
        .collect();
    (!rows.is_empty()).then_some(rows)
}

/// Reusing the object's latents against full passes, 100 grasps on one object of each default
/// family (about 1000 vertices), bfloat16 (and float32 for the cuboid, or all with `full`) on
/// the CPU workers.
fn section_family(threads: usize, quick: bool, full: bool) {
    let n_grasps = if quick { 20 } else { 100 };
    let mut spec = BoxSpec::with_vertices(1000);
    spec.substeps = 1;
    let boxes: Vec<GraphRow> = (0..10).map(|k| box_graph(&spec, k)).collect();
    let m = model_for(&boxes, Device::Cpu);
    let dir = tempfile::tempdir().unwrap();
    m.save(dir.path()).unwrap();
    let l = m.config.blocks as usize;
    let repeats: usize = std::env::var("DEFGRASP_BENCH_REPEATS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1);
    println!(
        "## {n_grasps} antipodal grasps on one object of each default family, about 1000 vertices, paper preset, {threads} workers × 1 libtorch thread, Cpu"
    );
    println!();
    println!(
        "| object | vertices | nodes | edge updates run | node updates run | precision | full passes, 1 grasp per pass (s) | object latents reused, 1 per pass (s) | reused, 4 per pass (s) | best speed-up | rel. error, reused 1 per pass | rel. error, reused 4 per pass |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let families = std::env::var("DEFGRASP_BENCH_FAMILIES")
        .unwrap_or_else(|_| "cuboid,ellipsoid,cylinder,annulus,prism,cup".to_string());
    for name in families.split(',') {
        let Some(rows) = family_rows(name, n_grasps) else {
            println!("| {name} | meshing or sampling failed | | | | | | | | | | |");
            continue;
        };
        let (edge_work, node_work) = reuse_work(&rows, l);
        let nodes = rows.iter().map(|r| r.node_type.len()).sum::<usize>() / rows.len();
        // float32 for the first object (to show the reuse is exact), bfloat16 for all
        let kinds: &[(&str, Kind)] = if full || name == "cuboid" {
            &[("bfloat16", Kind::BFloat16), ("float32", Kind::Float)]
        } else {
            &[("bfloat16", Kind::BFloat16)]
        };
        // bfloat16 is emulated (and many times slower) without bfloat16 units: not timed there
        let bf16 = !defgrasp_nn::device::bf16_is_emulated(Device::Cpu);
        if !bf16 && !kinds.iter().any(|k| k.1 == Kind::Float) {
            println!(
                "| {name} | | {nodes} | | | bfloat16 not timed: this CPU has no bfloat16 units (AVX-512 BF16, AMX) | | | | | | |"
            );
        }
        for &(kname, kind) in kinds.iter().filter(|k| bf16 || k.1 != Kind::BFloat16) {
            let run = |reuse, batch| Run {
                batch,
                hops: l,
                reuse,
            };
            // the fastest of `repeats` runs (the outputs are the same in each)
            let timed = |r: Run| {
                let (mut best, f) = infer_workers(dir.path(), kind, &rows, r, threads, Device::Cpu);
                for _ in 1..repeats {
                    best =
                        best.min(infer_workers(dir.path(), kind, &rows, r, threads, Device::Cpu).0);
                }
                (best, f)
            };
            let (t_full, f_full) = timed(run(false, 1));
            let (t_reuse, f_reuse) = timed(run(true, 1));
            let (t_reuse4, f_reuse4) = timed(run(true, 4));
            println!(
                "| {name} ({} grasps) | {} | {nodes} | {:.0} % | {:.0} % | {kname} | {t_full:.1} | {t_reuse:.1} | {t_reuse4:.1} | {:.2}× | {:.1e} / {:.1e} | {:.1e} / {:.1e} |",
                rows.len(),
                rows[0].n_object,
                100.0 * edge_work,
                100.0 * node_work,
                t_full / t_reuse.min(t_reuse4),
                mean_rel(&f_reuse.stress, &f_full.stress),
                mean_rel(&f_reuse.disp, &f_full.disp),
                mean_rel(&f_reuse4.stress, &f_full.stress),
                mean_rel(&f_reuse4.disp, &f_full.disp),
            );
        }
    }
    println!();
    println!(
        "(rel. error: stress / displacement, reused against full passes in the same precision; times: the fastest of {repeats} run(s), DEFGRASP_BENCH_REPEATS)"
    );
    println!();
}

/// Training throughput on real graphs (`--train-graphs PATH`, e.g. the demo's
/// `out/demo/graphs.parquet`): samples (row, substep) per second of optimiser steps, forward,
/// backward and Adam, over the rows' every substep, for the demo's former settings (`small`,
/// one sample per step), `small` with 8 samples per step, the `cpu` preset as the demo trained
/// before its grasp descriptors, grasp-contrast and loaded-region terms (10 substeps of a ramp
/// per unit sharing one processor pass, 2 units per step), as the study trains it (4 units per
/// step, each step's units grasps of one object and modulus at the same substeps, the contrast
/// term over them) and as the demo does (the same with `gripper_hops` 1), these two and `small`
/// at 8 per step also with each step's pass split between two threads as `train` runs them on
/// the CPU
/// (`defgrasp_nn::split`; the rest on one union over `threads` libtorch threads);
/// with `--full` also the paper preset, one sample per step. Graphs pruned as `train` prunes
/// them.
fn section_training(path: &str, device: Device, threads: usize, quick: bool, full: bool) {
    use defgrasp_core::io::{Location, read_rows};
    use defgrasp_core::schema::graphs;
    use defgrasp_nn::train::{Sample, contrast_scales, contrast_sets, epoch_batches, train_step};
    let rows: Vec<GraphRow> =
        read_rows(&Location::parse(path), &graphs::spec(), graphs::from_batch)
            .unwrap_or_else(|e| panic!("--train-graphs: {e}"));
    let nodes: f64 =
        rows.iter().map(|r| r.node_type.len() as f64).sum::<f64>() / rows.len().max(1) as f64;
    let objects: f64 =
        rows.iter().map(|r| r.n_object as f64).sum::<f64>() / rows.len().max(1) as f64;
    println!(
        "\n== training throughput on {path}: {} rows, mean {nodes:.0} nodes ({objects:.0} object vertices) ==",
        rows.len()
    );
    let budget = if quick { 8.0 } else { 30.0 };
    // the cpu preset as it was before its grasp descriptors, grasp-contrast and loaded-region
    // terms
    let cpu_before = {
        let mut c = ModelConfig::preset(Preset::Cpu);
        c.rank_loss_weight = 0.0;
        c.masked_q_loss_weight = 0.0;
        c.features.grasp_descriptors = false;
        c
    };
    // the cpu preset as the demo trains it: of the pads only the nodes with a contact edge
    let cpu_near = ModelConfig {
        gripper_hops: Some(1),
        ..ModelConfig::preset(Preset::Cpu)
    };
    let split = device == Device::Cpu;
    let mut cases: Vec<(&str, ModelConfig, usize, usize, bool)> = vec![
        (
            "small, 1 sample per step (the demo before)",
            ModelConfig::preset(Preset::Small),
            1,
            1,
            false,
        ),
        (
            "small, 8 samples per step",
            ModelConfig::preset(Preset::Small),
            8,
            1,
            false,
        ),
        (
            "cpu without descriptors, contrast and loaded-region terms, 2 units of 10 substeps per step",
            cpu_before,
            2,
            10,
            false,
        ),
        (
            "cpu, 4 units of 10 substeps of one object per step, one union",
            ModelConfig::preset(Preset::Cpu),
            4,
            10,
            false,
        ),
        (
            "cpu with gripper_hops 1, 4 units of 10 substeps of one object per step, one union",
            cpu_near.clone(),
            4,
            10,
            false,
        ),
    ];
    if split {
        cases.push((
            "small, 8 samples per step, split between two threads",
            ModelConfig::preset(Preset::Small),
            8,
            1,
            true,
        ));
        cases.push((
            "cpu, as above, split between two threads (the study)",
            ModelConfig::preset(Preset::Cpu),
            4,
            10,
            true,
        ));
        cases.push((
            "cpu with gripper_hops 1, as above, split between two threads (the demo)",
            cpu_near,
            4,
            10,
            true,
        ));
    }
    if full {
        cases.push((
            "paper, 1 sample per step",
            ModelConfig::preset(Preset::Paper),
            1,
            1,
            false,
        ));
    }
    for (name, cfg, batch, k, split) in cases {
        tch::manual_seed(0);
        let mut m = GraspNet::new(cfg, device).unwrap();
        let hops = m.config.gripper_reach();
        let pruned: Vec<GraphRow> = rows.iter().map(|r| prune_unreachable(r, hops)).collect();
        let data = Dataset::new(&pruned, device).unwrap();
        let samples: Vec<Sample> = (0..pruned.len())
            .flat_map(|r| (0..pruned[r].force.len()).map(move |s| (r, s)))
            .collect();
        fit_normalizers(&mut m, &data, &samples[..samples.len().min(2000)]);
        let mut opt = nn::Adam::default().build(&m.vs, 1e-4).unwrap();
        // the split step and its Adam, as `train` runs them
        let mut split_step = split.then(|| {
            (
                SplitStep::new(&m, threads),
                defgrasp_nn::adam::Adam::new(&m.vs, 1e-4),
            )
        });
        if split {
            tch::set_num_threads((threads / 2).max(1) as i32);
        }
        let contrast = m.config.rank_loss_weight > 0.0;
        let groups = contrast.then_some((data.groups.as_slice(), batch));
        let batches = epoch_batches(&samples, k, batch, groups, 0, 1);
        let scales = contrast_scales(&data, &samples, m.config.heads);
        let shared = m.config.force_at_decoder();
        let (mut done, mut steps) = (0usize, 0usize);
        let t0 = Instant::now();
        for chunk in &batches {
            let sets = contrast.then(|| contrast_sets(&data, chunk, &scales));
            // the split cases step as `train` does
            let loss = if let Some((step, adam)) = split_step.as_mut() {
                train_step(&m, &data, chunk, sets.as_ref(), Some(step), adam).0
            } else {
                let loss = if shared {
                    let refs: Vec<&[Sample]> = chunk.iter().map(Vec::as_slice).collect();
                    let (g, pos, graph_of, force, t) = data.batch_shared(&refs);
                    m.noisy_loss_shared(&g, &pos, &graph_of, &force, &t, sets.as_ref())
                } else {
                    let flat: Vec<Sample> = chunk.iter().flatten().copied().collect();
                    let (g, pos, force, t) = data.batch(&flat);
                    m.noisy_loss(&g, &pos, &force, &t, sets.as_ref())
                };
                opt.backward_step(&loss);
                loss
            };
            let _ = loss.double_value(&[]);
            done += chunk.iter().map(Vec::len).sum::<usize>();
            steps += 1;
            if t0.elapsed().as_secs_f64() > budget {
                break;
            }
        }
        sync(device);
        let secs = t0.elapsed().as_secs_f64();
        tch::set_num_threads(threads as i32);
        println!(
            "{name}: {:.1} samples/s ({done} samples in {steps} steps, {secs:.1} s)",
            done as f64 / secs
        );
    }
}

#[allow(unsafe_code)]
fn main() {
    ensure_omp_passive();
    if std::env::var_os("THP_MEM_ALLOC_ENABLE").is_none() {
        // SAFETY: no other thread exists yet. libtorch's CPU allocator then backs large tensors
        // with transparent huge pages (fewer page faults for short-lived activations).
        unsafe { std::env::set_var("THP_MEM_ALLOC_ENABLE", "1") };
    }
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let threads: usize = arg("--threads").map_or(2, |s| s.parse().expect("--threads N"));
    let quick = args.iter().any(|a| a == "--quick");
    let device = match arg("--device").as_deref() {
        Some("cuda") => Device::Cuda(0),
        _ => Device::Cpu,
    };
    tch::set_num_threads(threads as i32);
    let t0 = Instant::now();
    let full = args.iter().any(|a| a == "--full");
    if let Some(path) = arg("--train-graphs") {
        section_training(&path, device, threads, quick, full);
        if args.iter().any(|a| a == "--train-only") {
            println!("bench time {:.0} s", t0.elapsed().as_secs_f64());
            return;
        }
    }
    let family_only = args.iter().any(|a| a == "--family-only");
    if !family_only && !args.iter().any(|a| a == "--inference-only") {
        section_speed(device, threads, quick);
    }
    if !family_only {
        section_inference(device, threads, quick, full);
    }
    if device == Device::Cpu && threads > 1 {
        section_family(threads, quick, full);
    }
    println!("bench time {:.0} s", t0.elapsed().as_secs_f64());
}

/// This package's directory: cargo's run-time `CARGO_MANIFEST_DIR` (it sets it for tests and
/// benches), else the compile-time one. A test binary reused from a checkout at another path
/// keeps that path in its compile-time value.
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}
