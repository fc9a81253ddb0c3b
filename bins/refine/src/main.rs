//! `refine`: grasp planning through a trained model, by sample-and-rank and gradient
//! refinement of the full 6D hand pose (DefGraspNets §V, §VII).
//!
//! Reads a model directory (`train`), `objects` and `grasps` (candidates, e.g. from
//! `antipodal`); writes `refined` (`schemas/refined.md`): for every selected candidate two
//! rows, `stage` = `before` (the candidate unchanged) and `after` (its refined pose, new
//! first-contact `finger_q`, `width` and `contacts`, `grasp_id` = 1000000 + the source id), with
//! every `grasps` column first so `femsim` reads the file as a `grasps` table. Extra columns:
//! `source_grasp_id`, `group` (low / high / random), `stage`, `direction` (min / max),
//! `objective`, `force` (N), `youngs_modulus` (Pa), `q_pred_before`, `q_pred_after` (the
//! objective's unit: m or Pa), `q_history` (List<Float64>: Q of the current pose at the start
//! and after each step), `accepted` (List<Bool> per step), `refine_status` (`refined`,
//! `unchanged`, `refused: <why>`, `invalid_start: <reason>`), `method` (`descend`, `svgd`, `langevin`),
//! `mode` (the refined pose's cluster among its object's group, `--mode-radius`).
//!
//! `--method svgd` moves the selected grasps of each (object, group) jointly by Stein
//! variational gradient descent (`defgrasp_plan::svgd`): `--steps` iterations, target
//! exp(−Q/τ) with τ = `--svgd-temperature` × the group's mean |Q|, an RBF kernel on the grasp
//! centre and rotation (ℓ = `--rotation-length`) with the median-heuristic bandwidth, so the
//! grasps spread over several modes of Q instead of piling into one. `--method langevin` moves
//! the same particle sets towards the same target by Langevin dynamics, each particle on its own
//! with seeded Gaussian noise (no kernel): the comparison the repulsion is judged against.
//!
//! A refinement whose predicted gain is below `--min-gain` is refused: the `after` row keeps
//! the start's pose. By default `--min-gain` is the model's ranking resolution on its validation
//! grasps (`val_resolution_*` in the model's `history.parquet`, last epoch): the predicted
//! relative difference below which it ordered pairs of grasps of one object right less than
//! 80 % of the time.
//!
//! Groups: `low` are the candidates with the lowest predicted Q and are refined downwards,
//! `high` the highest and are refined upwards (the paper's planner), `random` are drawn from the
//! rest (seeded) and refined downwards, or upwards with `--maximize`. The algorithm (twist
//! steps about the grasp centre, Armijo backtracking, simulated annealing, validity of every
//! accepted pose) is documented in `defgrasp_plan::refine`.
//!
//! Cost grows with candidates × one forward pass (ranking, batched) plus selected × steps ×
//! (one forward and backward pass + a forward pass per line-search trial; about twice that with
//! annealing); each pass costs about 2·latent²·(3L + 1)·(3E + N) flops for a graph of N nodes
//! and E directed edges.

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::{QuietArg, anyhow, bad_input};
use defgrasp_core::Provenance;
use defgrasp_core::io::{self, Location};
use defgrasp_core::schema::grasps;
use defgrasp_core::schema::objects;
use defgrasp_core::schema::refined::{self, RefinedRow};
use defgrasp_nn::device::DeviceChoice;
use defgrasp_nn::net::GraspNet;
use defgrasp_nn::workers::worker_count;
use defgrasp_plan::refine::{Anneal, Objective, Planner, RefineConfig, parse_select};
use defgrasp_plan::session::{self, PlanError, Progress, Session};
use defgrasp_plan::svgd::SvgdConfig;

const EXAMPLES: &str = "Examples:
  refine --model-dir model/ --objects objects.parquet --grasps grasps.parquet \\
         --objective max-stress -o refined.parquet
  refine --model-dir model/ --objects o.parquet --grasps g.parquet --objective mean-deformation \\
         --select low:10,high:10,random:10 --steps 12 --seed 1 --device cuda -o refined.parquet
  refine ... --select random:20 --maximize --no-anneal -o up.parquet   # pure ascent of 20 random grasps
  refine ... --steps 0 --bf16 -o ranked.parquet  # rank and select only, ranking in bfloat16
  refine ... --select low:32 --method svgd --steps 50 -o modes.parquet  # 32 grasps spread over modes of low Q
  femsim --objects o.parquet --grasps refined.parquet -o sims-refined/  # ground truth of before and after";

/// Plan grasps with a trained DefGraspNets model: rank every candidate by predicted Q
/// (forward passes), select the lowest, highest and random others, and refine each selected
/// grasp's 6D pose by gradient steps through the network with backtracking line search and
/// simulated annealing. Every accepted pose is a valid grasp (no collision of the open
/// gripper, the object between the pads, width ≤ 0.08 m, contact on both pads).
#[derive(Debug, Parser)]
#[command(name = "refine", version, after_help = EXAMPLES)]
struct Args {
    /// Model directory written by `train` (config.json, weights, normalisers).
    #[arg(long, value_name = "DIR")]
    model_dir: std::path::PathBuf,
    /// `objects` table (tet meshes): .parquet, .arrow, a shard directory, or - for stdin.
    #[arg(long, value_name = "PATH")]
    objects: Location,
    /// `grasps` table of candidates (rows whose status is not `ok` are skipped).
    #[arg(long, value_name = "PATH")]
    grasps: Location,
    /// Q: mean-deformation (the paper's Q_def: mean displacement norm over object vertices, m),
    /// mean-residual-deformation (Q_res: the mean displacement left after the best rigid fit of
    /// the object's motion, deformation alone, m), mean-stress (mean von Mises stress, Pa) or
    /// max-stress (smooth maximum: the p-norm of the stress, Pa).
    #[arg(long, value_name = "Q")]
    objective: Objective,
    /// Refine the `random` group upwards (low is always refined down, high up).
    #[arg(long)]
    maximize: bool,
    /// Total grasp force F_g at which Q is predicted, in newtons.
    #[arg(long, value_name = "N", default_value_t = 15.0)]
    force: f64,
    /// Young's modulus of the objects, in pascals.
    #[arg(long, value_name = "PA", default_value_t = 5e5)]
    youngs_modulus: f64,
    /// Groups to select per object, GROUP:COUNT separated by commas (groups: low, high, random).
    #[arg(long, value_name = "SPEC", default_value = "low:10,high:10,random:10")]
    select: String,
    /// Refinement iterations per selected grasp (0 = rank and select only).
    #[arg(long, value_name = "N", default_value_t = 12)]
    steps: usize,
    /// descend: each grasp on its own (line search, annealing); svgd: the selected grasps of
    /// each object and group moved jointly by Stein variational gradient descent; langevin: the
    /// same particle sets moved each on its own by Langevin dynamics (seeded noise), to compare.
    #[arg(long, value_name = "METHOD", default_value = "descend")]
    method: Method,
    /// SVGD and Langevin: temperature τ of the target exp(−Q/τ), as a fraction of the group's
    /// mean |Q|.
    #[arg(long, value_name = "T", default_value_t = 0.1)]
    svgd_temperature: f64,
    /// Radius of the modes in the `mode` column: single-linkage clusters of a group's refined
    /// poses, in metres of grasp-centre distance (rotations count ℓ per rad).
    #[arg(long, value_name = "M", default_value_t = 0.005)]
    mode_radius: f64,
    /// Length of the first line-search trial, in metres of pad motion (rotations count ℓ per rad).
    #[arg(long, value_name = "M", default_value_t = 0.005)]
    max_step: f64,
    /// ℓ: metres of motion per radian of rotation in the step metric (rotations are about the
    /// point between the pads).
    #[arg(long, value_name = "M", default_value_t = 0.02)]
    rotation_length: f64,
    /// Line-search trials per step (each halves the step).
    #[arg(long, value_name = "N", default_value_t = 8)]
    max_backtracks: usize,
    /// Annealing temperatures of the first and last step, as fractions of |Q| at the start
    /// (geometric schedule in between).
    #[arg(long, value_name = "T0,T1", default_value = "0.05,0.001")]
    anneal_temperature: String,
    /// Standard deviation of the annealing perturbation at the first step, in metres (shrinks
    /// with the temperature).
    #[arg(long, value_name = "M", default_value_t = 0.003)]
    perturbation: f64,
    /// No simulated annealing: pure descent (Q never gets worse).
    #[arg(long)]
    no_anneal: bool,
    /// Smallest predicted relative gain of Q a refinement must reach to be returned (e.g. 0.1
    /// for 10 %; 0 returns every refinement), or `model`: the model's ranking resolution on its
    /// validation grasps, from its training history (0 when the history does not have it).
    #[arg(long, value_name = "FRACTION|model", default_value = "model")]
    min_gain: String,
    /// Temperature of the soft minimum of the first-contact gaps, in metres (0 = exact minimum).
    #[arg(long, value_name = "M", default_value_t = 1e-4)]
    gap_temperature: f64,
    /// p of the smooth maximum of the stress (max-stress): (Σ σ^p)^(1/p).
    #[arg(long, value_name = "P", default_value_t = 20.0)]
    smooth_max_p: f64,
    /// Contact radius ε in metres. Default: as the model's training graphs were built (its
    /// `provenance.json`), else 5 mm.
    #[arg(long, value_name = "M")]
    contact_radius: Option<f64>,
    /// Pad surface-mesh vertex spacing in metres. Default: as the model's training graphs were
    /// built (its `provenance.json`), else 2.5 mm.
    #[arg(long, value_name = "M")]
    pad_spacing: Option<f64>,
    /// Candidates per forward pass when ranking.
    #[arg(long, value_name = "N", default_value_t = 8)]
    batch_size: usize,
    /// Rank the candidates with the model in bfloat16 (refinement stays in float32): several
    /// times faster where the CPU has bfloat16 units (AVX-512 BF16 or AMX), slower where it
    /// has not. Predicted Q move by about a percent, so near-equal candidates may swap; the
    /// selected grasps' `q_pred_before` is the float32 value their refinement starts from.
    #[arg(long)]
    bf16: bool,
    /// Seed of the random group and the annealing; the same inputs and seed give the same output.
    #[arg(long, value_name = "S", default_value_t = 0)]
    seed: u64,
    /// cpu, cuda, or auto (CUDA when available).
    #[arg(long, value_name = "DEVICE", default_value = "auto")]
    device: DeviceChoice,
    /// Worker threads on the CPU, each ranking whole batches and refining whole grasps with one
    /// libtorch thread (default: all cores); the output does not depend on it.
    #[arg(short = 'j', long = "threads", value_name = "N")]
    threads: Option<i32>,
    #[command(flatten)]
    quiet: QuietArg,
    /// Directory for one PNG per object: the selected grasps' contact pairs before (grey) and
    /// after refinement (a colour per group), on the object seen along its smallest principal
    /// axis.
    #[arg(long, value_name = "DIR")]
    plot: Option<std::path::PathBuf>,
    /// Output `refined` table: .parquet or .arrow (written atomically), or - for an Arrow IPC stream on stdout.
    #[arg(short = 'o', long = "output", value_name = "PATH")]
    output: Location,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Method {
    Descend,
    Svgd,
    Langevin,
}

impl Method {
    fn name(self) -> &'static str {
        session::Method::from(self).name()
    }
}

impl From<Method> for session::Method {
    fn from(m: Method) -> Self {
        match m {
            Method::Descend => session::Method::Descend,
            Method::Svgd => session::Method::Svgd,
            Method::Langevin => session::Method::Langevin,
        }
    }
}

/// A graph-building setting (metres) the model's training graphs were built with, as `train`
/// records it in the model directory's `provenance.json`; None where it is not recorded.
fn trained_graph_setting(model_dir: &std::path::Path) -> impl Fn(&str) -> Option<f64> {
    let meta: Option<serde_json::Map<String, serde_json::Value>> =
        std::fs::read_to_string(model_dir.join("provenance.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
    move |key| meta.as_ref()?.get(key)?.as_str()?.parse().ok()
}

fn main() -> ExitCode {
    defgrasp_cli::ensure_torch_env();
    defgrasp_cli::run_main("refine", || run(Args::parse()))
}

fn parse_pair(s: &str, flag: &str) -> anyhow::Result<(f64, f64)> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad_input(format!("{flag}: '{s}' is not two numbers T0,T1")))?;
    match v[..] {
        [a, b] if a > 0.0 && b > 0.0 && a.is_finite() && b.is_finite() => Ok((a, b)),
        _ => Err(bad_input(format!(
            "{flag}: '{s}' must be two positive numbers T0,T1"
        ))),
    }
}

/// The planner's and SVGD's settings from the arguments, the model directory's training
/// settings (contact radius, pad spacing) and its history (the ranking resolution behind
/// `--min-gain model`), checked against the model.
fn configs(args: &Args, device: tch::Device) -> anyhow::Result<(RefineConfig, SvgdConfig)> {
    let (t0, t1) = parse_pair(&args.anneal_temperature, "--anneal-temperature")?;
    let model = GraspNet::load(&args.model_dir, device)
        .map_err(|e| bad_input(format!("--model-dir: {e}")))?;
    let trained = trained_graph_setting(&args.model_dir);
    let contact_radius = args
        .contact_radius
        .or_else(|| trained(defgrasp_graph::META_CONTACT_RADIUS))
        .unwrap_or(defgrasp_graph::DEFAULT_CONTACT_RADIUS);
    let pad_spacing = args
        .pad_spacing
        .or_else(|| trained(defgrasp_graph::META_PAD_SPACING))
        .unwrap_or(defgrasp_grasp::gripper::PAD_MESH_SPACING);
    let min_gain = match args.min_gain.as_str() {
        "model" => {
            let history = defgrasp_nn::train::load_history(&args.model_dir)
                .map_err(|e| bad_input(format!("--model-dir: {e}")))?;
            history.last().map_or(0.0, |r| {
                let res = if args.objective.uses_stress() {
                    r.val_resolution_stress
                } else {
                    r.val_resolution_deformation
                };
                if res.is_nan() { 0.0 } else { res }
            })
        }
        x => x.parse::<f64>().ok().filter(|g| *g >= 0.0).ok_or_else(|| {
            bad_input(format!(
                "--min-gain: '{x}' is not a fraction ≥ 0 or 'model'"
            ))
        })?,
    };
    let cfg = RefineConfig {
        objective: args.objective,
        force: args.force,
        youngs_modulus: args.youngs_modulus,
        smooth_max_p: args.smooth_max_p,
        gap_temperature: args.gap_temperature,
        contact_radius,
        pad_spacing,
        steps: args.steps,
        max_step: args.max_step,
        rotation_length: args.rotation_length,
        max_backtracks: args.max_backtracks,
        anneal: (!args.no_anneal).then_some(Anneal {
            t_start: t0,
            t_end: t1,
            perturbation: args.perturbation,
        }),
        min_gain,
        batch_size: args.batch_size.max(1),
        ..RefineConfig::default()
    };
    if !(contact_radius > 0.0 && pad_spacing > 0.0 && args.perturbation >= 0.0) {
        return Err(bad_input(
            "--contact-radius and --pad-spacing must be > 0 m, --perturbation ≥ 0 m",
        ));
    }
    Planner::new(&model, cfg.clone()).map_err(|e| bad_input(e.to_string()))?;
    drop(model);
    let svgd_cfg = SvgdConfig {
        iterations: args.steps,
        max_step: args.max_step,
        rotation_length: args.rotation_length,
        temperature: args.svgd_temperature,
        max_backtracks: args.max_backtracks,
        mode_radius: args.mode_radius,
        ..SvgdConfig::default()
    };
    if matches!(args.method, Method::Svgd | Method::Langevin) {
        svgd_cfg.check().map_err(bad_input)?;
    }
    if !(args.mode_radius >= 0.0 && args.mode_radius.is_finite()) {
        return Err(bad_input("--mode-radius must be ≥ 0 m"));
    }
    Ok((cfg, svgd_cfg))
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    if [&args.objects, &args.grasps]
        .iter()
        .filter(|l| ***l == Location::Stdio)
        .count()
        > 1
    {
        return Err(bad_input(
            "only one of --objects, --grasps can be - (stdin)",
        ));
    }
    if args.threads.is_some_and(|n| n < 1) {
        return Err(bad_input("-j/--threads must be at least 1"));
    }
    let spec = parse_select(&args.select).map_err(|e| bad_input(format!("--select: {e}")))?;
    let device = args.device.resolve().map_err(bad_input)?;
    let quiet = args.quiet.quiet;
    let (cfg, svgd_cfg) = configs(&args, device)?;
    let min_gain = cfg.min_gain;
    if args.bf16 && defgrasp_nn::device::bf16_is_emulated(device) {
        eprintln!("refine: note: {}", defgrasp_nn::device::NO_BF16_UNITS);
    }

    let mut prov = Provenance::new("refine", env!("CARGO_PKG_VERSION")).seed(args.seed);
    let t = io::read_table(&args.objects, Some(&objects::spec()))?;
    prov.input(&t);
    let object_rows = t.rows(objects::from_batch)?;
    let t = io::read_table(&args.grasps, Some(&grasps::spec()))?;
    prov.input(&t);
    let grasp_rows = t.rows(grasps::from_batch)?;

    let session = Session {
        model_dir: &args.model_dir,
        device,
        workers: worker_count(device, args.threads.map(|n| n as usize)),
        cfg,
        svgd: svgd_cfg,
        method: args.method.into(),
        select: spec,
        maximize: args.maximize,
        mode_radius: args.mode_radius,
        seed: args.seed,
        rank_bf16: args.bf16,
    };
    let pb = defgrasp_cli::progress(0, "refine", quiet);
    let planned = session
        .run(&object_rows, &grasp_rows, &|p| match p {
            Progress::Selected(n) => pb.set_length(n),
            Progress::Done(n) => pb.inc(n),
        })
        .map_err(|e| match e {
            PlanError::Model(e) => bad_input(format!("--model-dir: {e}")),
            PlanError::UnknownObject { row, object_id } => bad_input(format!(
                "reading '{}': row {row}: object '{object_id}' is not in '{}'",
                args.grasps, args.objects
            )),
            e => bad_input(format!("reading '{}': {e}", args.grasps)),
        })?;
    pb.finish_and_clear();

    let batch = io::with_metadata(refined::to_batch(&planned.rows), prov.to_metadata());
    io::write_table(&args.output, &batch)?;
    if let Some(dir) = &args.plot {
        plot_grasps(
            dir,
            &planned.objects,
            &object_rows,
            &planned.rows,
            args.method.name(),
        )?;
    }
    let s = &planned.summary;
    let mut line = format!(
        "{} objects, {} candidates ranked by predicted {} at {} N, {} selected ({}, {} steps, {} modes at {} mm): {} refined, {} unchanged, {} refused (predicted gain under {:.1} %), {} invalid starts; mean improvement of Q {:+.1} %; {} forward passes in {:.1} s",
        s.objects,
        s.ranked,
        args.objective.name(),
        args.force,
        s.selected,
        args.method.name(),
        args.steps,
        s.modes,
        1e3 * args.mode_radius,
        s.refined,
        s.unchanged,
        s.refused,
        100.0 * min_gain,
        s.invalid,
        s.mean_gain_percent,
        s.forward_passes,
        start.elapsed().as_secs_f64()
    );
    if !s.skipped.is_empty() {
        line.push_str(&format!(
            "; {} objects skipped (first: {})",
            s.skipped.len(),
            s.skipped[0]
        ));
    }
    defgrasp_cli::summary("refine", quiet, line);
    Ok(())
}

/// One PNG per planned object in `dir`: its selected grasps' contact pairs before and after.
fn plot_grasps(
    dir: &std::path::Path,
    planned: &[usize],
    objects: &[objects::ObjectRow],
    rows: &[RefinedRow],
    method: &str,
) -> anyhow::Result<()> {
    let pair = |c: &[f64; 6]| [[c[0], c[1], c[2]], [c[3], c[4], c[5]]];
    let labels = ["low", "high", "random"].map(|g| format!("{g}, {method}"));
    for &o in planned {
        let obj = &objects[o];
        let mine = |stage: &str, group: Option<&str>| -> Vec<[[f64; 3]; 2]> {
            rows.iter()
                .filter(|r| r.grasp.object_id == obj.object_id && r.stage == stage)
                .filter(|r| group.is_none_or(|g| r.group == g))
                .filter(|r| r.grasp.contacts.iter().all(|x| x.is_finite()))
                .map(|r| pair(&r.grasp.contacts))
                .collect()
        };
        let mut named = vec![("start", mine("before", None))];
        for (g, label) in ["low", "high", "random"].iter().zip(&labels) {
            let after = mine("after", Some(g));
            if !after.is_empty() {
                named.push((label.as_str(), after));
            }
        }
        let path = dir.join(format!("{}.png", obj.object_id));
        defgrasp_eval::plot::grasps_on_object(
            &path,
            &format!(
                "{}: selected grasps before and after ({method})",
                obj.object_id
            ),
            &obj.vertices,
            &named,
        )
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}
