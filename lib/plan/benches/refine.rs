//! Grasp planning time: ranking candidates and refining grasps with the paper preset (latent
//! 128, 15 blocks) on a 1000-vertex object, on the CPU (or `DEFGRASP_BENCH_DEVICE=cuda`).
//!
//! The model is freshly initialised (timing does not depend on training) with its normalisers
//! fitted to the benchmark object's own graphs and small random weights in place of the
//! zero-initialised last layers (so the gradient, and hence the line search, is not trivial).
//! Refinement is timed on `DEFGRASP_BENCH_GRASPS` grasps (default 2) × 12 steps, with the default
//! annealing and without, and extrapolated to 100 grasps: grasps are refined one after another, so the time
//! is linear in their number. On the CPU it is timed twice: one stream of grasps on all libtorch
//! threads, and (what the `refine` binary does) one grasp per worker thread with one libtorch
//! thread each, `DEFGRASP_BENCH_GRASPS` grasps per worker.
//!
//! `DEFGRASP_BENCH_PAD_SPACING` sets the pads' vertex spacing (m; default 2.5 mm, the graphs'
//! default; 5 mm is the demo's), `DEFGRASP_BENCH_RANK_ONLY=1` times the ranking alone.
//!
//! Run: `cargo bench -p defgrasp-plan --bench refine` (set `RAYON_NUM_THREADS`/`OMP_NUM_THREADS`
//! or taskset to fix the core count; the figure in the report used the machine's 2 cores).

use std::time::Instant;

use defgrasp_nn::config::{ModelConfig, Preset};
use defgrasp_nn::net::GraspNet;
use defgrasp_nn::normalize::Accumulator;
use defgrasp_nn::workers::run_on_workers;
use defgrasp_plan::refine::{Direction, ObjectContext, Objective, Planner, RefineConfig};
use defgrasp_testkit::grasps::cube_grasp;
use defgrasp_testkit::lattice::cube_object;
use tch::{Device, Kind, Tensor};

fn main() {
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        eprintln!("note: set OMP_WAIT_POLICY=PASSIVE (source env.sh) for stable libtorch timings");
    }
    let device = match std::env::var("DEFGRASP_BENCH_DEVICE").as_deref() {
        Ok("cuda") => Device::Cuda(0),
        _ => Device::Cpu,
    };
    let n_refine: usize = std::env::var("DEFGRASP_BENCH_GRASPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let pad_spacing: f64 = std::env::var("DEFGRASP_BENCH_PAD_SPACING")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(defgrasp_grasp::gripper::PAD_MESH_SPACING);
    let rank_only = std::env::var("DEFGRASP_BENCH_RANK_ONLY").is_ok_and(|v| v == "1");
    tch::manual_seed(0);
    let mut model = GraspNet::new(ModelConfig::preset(Preset::Paper), device).unwrap();
    let obj = cube_object("cube-10", 10, 0.005); // 1000 vertices, 4.5 cm
    let cfg = RefineConfig {
        objective: Objective::MeanDeformation,
        pad_spacing,
        ..RefineConfig::default()
    };
    let ctx = ObjectContext::new(&obj, &cfg, device).unwrap();
    let poses: Vec<_> = (0..100)
        .map(|k| {
            let a = k as f64 * 0.37;
            cube_grasp(
                [0.15 * a.sin(), 0.6 * a.cos()],
                [0.004 * (1.3 * a).sin(), 0.0, 0.004 * (0.7 * a).cos()],
            )
        })
        .collect();
    // normalisers from the object's own graphs; small random weights on the zero-initialised layers
    {
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let (dn, dm, dc) = (
            model.config.node_features(),
            model.config.mesh_edge_features(),
            model.config.contact_edge_features(),
        );
        let (mut an, mut am, mut ac) = (
            Accumulator::new(dn),
            Accumulator::new(dm),
            Accumulator::new(dc),
        );
        for p in poses.iter().take(10) {
            let (g, pos) = planner.graph_at(&ctx, p).unwrap();
            let f = model.features(
                &g,
                &pos.to_kind(Kind::Float),
                &Tensor::from_slice(&[15.0f32]).to_device(device),
            );
            an.add(&f.node, 1.0);
            am.add(&f.mesh_edge, 1.0);
            ac.add(&f.contact_edge, 1.0);
        }
        let mut ao = Accumulator::new(4);
        ao.add(
            &Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0, 2000.0, 2e-3, 2e-3, 2e-3]).reshape([2, 4]),
            1.0,
        );
        let _ = planner;
        model.norms.node.set(&an);
        model.norms.mesh_edge.set(&am);
        model.norms.contact_edge.set(&ac);
        model.norms.output.set(&ao);
        tch::no_grad(|| {
            for (_, mut v) in model.vs.variables() {
                let noise = v.randn_like() * 0.02;
                let _ = v.g_add_(&noise);
            }
        });
    }
    let planner = Planner::new(&model, cfg.clone()).unwrap();
    let (g, pos) = planner.graph_at(&ctx, &poses[0]).unwrap();
    let flops = model.net.forward_flops(
        g.n_nodes(),
        g.mesh_senders.size()[0],
        g.contact_senders.size()[0],
    );
    println!(
        "refine benchmark: paper preset (latent {}, {} blocks), object {} vertices, pads {:.1} mm apart, graph {} nodes / {} directed mesh + {} contact edges ({:.1} GFLOP per forward), device {device:?}, {} libtorch threads",
        model.config.latent,
        model.config.blocks,
        obj.vertices.len(),
        1e3 * pad_spacing,
        g.n_nodes(),
        g.mesh_senders.size()[0],
        g.contact_senders.size()[0],
        flops / 1e9,
        tch::get_num_threads()
    );
    let _ = pos;

    // warm-up
    let _ = planner.evaluate(&ctx, &poses[..2]);
    let t = Instant::now();
    let q = planner.evaluate(&ctx, &poses);
    let rank_s = t.elapsed().as_secs_f64();
    let ranked = q.iter().filter(|r| r.is_ok()).count();

    let t = Instant::now();
    let gr = planner.gradient(&ctx, &poses[0]).unwrap();
    let grad_s = t.elapsed().as_secs_f64();

    let mut rows = Vec::new();
    for anneal in [true, false].into_iter().filter(|_| !rank_only) {
        let cfg = RefineConfig {
            anneal: if anneal { cfg.anneal } else { None },
            ..cfg.clone()
        };
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let t = Instant::now();
        let (mut passes, mut improved) = (0, 0);
        for (k, p) in poses.iter().take(n_refine).enumerate() {
            let r = planner.refine(
                &ctx,
                p,
                Direction::Minimize,
                &mut defgrasp_core::rng::stream(k as u64, "bench"),
            );
            passes += r.forward_passes;
            improved += usize::from(r.q_after < r.q_before);
        }
        rows.push((anneal, improved, passes, t.elapsed().as_secs_f64()));
    }

    // what `refine` does on the CPU: whole grasps on worker threads, one libtorch thread each
    let workers = if device == Device::Cpu {
        tch::get_num_threads().max(1) as usize
    } else {
        1
    };
    let mut worker_rows = Vec::new();
    let mut rank_workers = None;
    if workers > 1 {
        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        let n = n_refine * workers;
        // each worker: its own model, planner and context, one libtorch thread (as `refine`)
        let timed = |cfg: &RefineConfig,
                     kind: Kind,
                     units: usize,
                     work: &(dyn Fn(&Planner, &ObjectContext, usize) + Sync)| {
            let init = || {
                let m = GraspNet::load_as(dir.path(), device, kind)?;
                let ctx = ObjectContext::new(&obj, cfg, device).unwrap();
                Ok::<_, defgrasp_nn::net::NnError>((m, ctx))
            };
            let t = Instant::now();
            run_on_workers(workers, units, init, |(m, ctx), k| {
                work(&Planner::new(m, cfg.clone()).unwrap(), ctx, k);
                Ok(())
            })
            .unwrap();
            t.elapsed().as_secs_f64()
        };
        // ranking: batches of candidates shared out to the workers
        let batches: Vec<&[_]> = poses.chunks(cfg.batch_size).collect();
        let rank = |kind| {
            timed(&cfg, kind, batches.len(), &|planner, ctx, k| {
                let _ = planner.evaluate(ctx, batches[k]);
            })
        };
        // bfloat16 is emulated (and many times slower) without bfloat16 units: not timed there
        let bf16 = (!defgrasp_nn::device::bf16_is_emulated(device)).then(|| rank(Kind::BFloat16));
        rank_workers = Some((rank(Kind::Float), bf16));
        for anneal in [true, false].into_iter().filter(|_| !rank_only) {
            let cfg = RefineConfig {
                anneal: if anneal { cfg.anneal } else { None },
                ..cfg.clone()
            };
            let secs = timed(&cfg, Kind::Float, n, &|planner, ctx, k| {
                let _ = planner.refine(
                    ctx,
                    &poses[k],
                    Direction::Minimize,
                    &mut defgrasp_core::rng::stream(k as u64, "bench"),
                );
            });
            worker_rows.push((anneal, n, secs));
        }
    }
    println!();
    println!(
        "| stage | grasps | steps | forward passes | time (s) | per grasp (s) | 100 grasps (min) |"
    );
    println!("|---|---|---|---|---|---|---|");
    println!(
        "| rank (batches of {}) | 100 ({ranked} valid) | – | {ranked} | {rank_s:.1} | {:.2} | {:.2} |",
        cfg.batch_size,
        rank_s / 100.0,
        rank_s / 60.0
    );
    if let Some((f32_s, bf16_s)) = rank_workers {
        for (how, secs) in [("", Some(f32_s)), (", bfloat16 (`refine --bf16`)", bf16_s)] {
            let Some(secs) = secs else {
                println!(
                    "| rank, {workers} workers, bfloat16 (`refine --bf16`) | not timed: this CPU has no bfloat16 units (AVX-512 BF16, AMX) | – | – | – | – | – |"
                );
                continue;
            };
            println!(
                "| rank (batches of {}), {workers} workers × 1 libtorch thread (as `refine` runs){how} | 100 | – | 100 | {secs:.1} | {:.2} | {:.2} |",
                cfg.batch_size,
                secs / 100.0,
                secs / 60.0
            );
        }
    }
    println!("| one forward + backward (∂Q/∂ξ) | 1 | – | 1 | {grad_s:.2} | {grad_s:.2} | – |");
    let refine_row = |anneal: bool, how: &str, grasps: &str, passes: &str, n: usize, secs: f64| {
        let per_grasp = secs / n as f64;
        println!(
            "| refine, annealing {}{how} | {grasps} | {} | {passes} | {secs:.1} | {per_grasp:.1} | {:.1} (extrapolated) |",
            if anneal { "on" } else { "off" },
            cfg.steps,
            100.0 * per_grasp / 60.0
        );
    };
    for (anneal, improved, passes, secs) in rows {
        let grasps = format!("{n_refine} ({improved} improved)");
        refine_row(anneal, "", &grasps, &passes.to_string(), n_refine, secs);
    }
    let how = format!(", {workers} workers × 1 libtorch thread (as `refine` runs)");
    for (anneal, n, secs) in worker_rows {
        refine_row(anneal, &how, &n.to_string(), "–", n, secs);
    }
    println!();
    println!(
        "gradient at grasp 0: Q = {:.4e} m, |∂Q/∂ξ| = {:.3e}",
        gr.q,
        gr.dq_dxi.iter().map(|x| x * x).sum::<f64>().sqrt()
    );
    println!(
        "paper: 100 grasps ranked in 7.3 s and refined (12 steps) in about 8 minutes on one GPU"
    );
}
