//! `evaluate`: scores predicted fields against simulated ground truth, as the paper does.
//!
//! Reads `preds` (one table per generalisation level), the ground truth `sims` and `objects`;
//! writes `metrics` rows (split, group, metric, value, n), and optionally the paper's Tables I and
//! II in Markdown and PNG charts. The truth is read once and streamed batch by batch against
//! every predictions table, so memory grows with the predictions, not with the truth.
//! Cost grows linearly with the number of scored vertex values (samples × vertices), plus
//! n log n per ranked group, plus (test × training objects) Chamfer distances over
//! `--chamfer-samples` points each.

use std::collections::{BTreeMap, BTreeSet};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

mod groups;
mod planning;

use clap::Parser;
use defgrasp_cli::anyhow::{self, Context};
use defgrasp_cli::{OutputArg, QuietArg, SeedArg, ThreadsArg, bad_input};
use defgrasp_core::Provenance;
use defgrasp_core::io::{self, IoError, Location, Table};
use defgrasp_core::schema::access::AccessError;
use defgrasp_core::schema::keys::sample_keys;
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::schema::{grasps, metrics, preds, sims};
use defgrasp_eval::chamfer::{self, NearestTrain};
use defgrasp_eval::fields::FieldColumns;
use defgrasp_eval::report::{self, LevelReport};
use defgrasp_eval::score::PredBatch;
use defgrasp_eval::table::Options;
use defgrasp_eval::{DEFINITIONS, SampleScore, Scorer};

const EXAMPLES: &str = "\
Examples:
  # one level, Tables I and II and charts
  evaluate --preds preds.parquet --truth sims.parquet --objects objects.parquet \\
           -o metrics.parquet --markdown tables.md --plots plots/
  # three levels in one Table I (levels paired with --preds in order)
  evaluate --preds grasp.parquet --level split_grasp --preds modulus.parquet --level split_modulus \\
           --preds object.parquet --level split_object --truth sims.parquet --objects objects.parquet \\
           -o metrics.parquet --markdown tables.md
  # unseen objects with an explicit training set for d_C
  evaluate --preds real.parquet --level split_real --train-objects cup-01,cup-02 \\
           --truth sims.parquet --objects objects.parquet -o - | duckdb -c \"from read_parquet('/dev/stdin')\"
  # the grasp-planning check from femsim's truth (see evaluate planning --help)
  evaluate planning --truth sims.parquet --refined refined.parquet --refined-truth refined-sims.parquet
  # Table II's training groups by Chamfer distance to the test objects (see evaluate groups --help)
  evaluate groups -i objects/ --test-objects lemon,strawberry --groups 3 --size 5 -o groups.txt";

fn long_help() -> String {
    format!(
        "Definitions:\n{}\n\n{EXAMPLES}",
        DEFINITIONS
            .lines()
            .map(|l| format!("  {l}"))
            .collect::<Vec<_>>()
            .join("\n")
    )
}

/// Kendall τ, MAE and Chamfer distance of predicted stress and deformation fields per
/// generalisation level, against the simulated ground truth, with the paper's Tables I and II.
///
/// Bad input (a preds row with no truth row, vertex counts that differ, NaN or infinite values,
/// a key given twice) stops with one line naming the object and grasp, exit status 2, and no output.
#[derive(Parser, Debug)]
#[command(version, after_help = EXAMPLES, after_long_help = long_help())]
struct Args {
    /// Predictions (`preds` table): .parquet, .arrow, a directory of shards, or - for stdin.
    /// Repeat it for several levels (one table per level).
    #[arg(long, value_name = "PATH", required = true)]
    preds: Vec<Location>,

    /// The level each --preds was made for, paired in order: a split column (`split_grasp`,
    /// `split_modulus`, `split_object`; `grasp`, `modulus`, `object` for short) or any name
    /// (e.g. `split_real`). Default: the `--split-column` predict recorded in the preds' metadata, else `split_grasp`.
    #[arg(long, value_name = "NAME")]
    level: Vec<String>,

    /// Ground truth (`sims` table) the predictions are joined with on (object_id, grasp_id, youngs_modulus, substep).
    #[arg(long, value_name = "PATH")]
    truth: Location,

    /// Object meshes (`objects` table): vertex counts and surfaces for the Chamfer distance.
    #[arg(long, value_name = "PATH")]
    objects: Location,

    /// Training object ids, comma-separated, that d_C compares each test object with. Give it
    /// once for every level, or once per --preds (paired in order, as for Table II's training
    /// groups). Default: the objects of the preds' `train` rows; without any, every object of the
    /// truth at the grasp and modulus levels (test objects were trained on), else the truth's
    /// objects that have no scored row.
    #[arg(long, value_name = "IDS")]
    train_objects: Vec<String>,

    /// `grasps` table of the scored grasps: adds the width baseline (every grasp ranked by its
    /// antipodal width, narrowest lowest) beside the model in Table I and the metrics (group
    /// `baseline_width`).
    #[arg(long, value_name = "PATH")]
    grasps: Option<Location>,

    /// Which preds rows to score, by their `split` value.
    #[arg(long, value_name = "SPLIT", default_value = "test", value_parser = ["test", "train", "all"])]
    split: String,

    #[command(flatten)]
    output: OutputArg,

    /// Also write the paper's Tables I and II (ours beside the paper's) with the definitions as captions.
    #[arg(long, value_name = "PATH")]
    markdown: Option<PathBuf>,

    /// Also write PNG charts here: predicted vs true Q per level, τ per test object.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,

    /// Smallest number of grasps (count) for a (object, modulus, substep) group to be ranked.
    #[arg(long, value_name = "N", default_value_t = 3)]
    min_grasps: usize,

    /// True-stress threshold of the pooled stress τ, Pa.
    #[arg(long, value_name = "PA", default_value_t = defgrasp_eval::score::STRESS_MASK_PA)]
    stress_mask: f64,

    /// Surface samples per object (count) for the Chamfer distance; 0 skips d_C.
    #[arg(long, value_name = "N", default_value_t = 10_000)]
    chamfer_samples: usize,

    /// Planner metric: predicted extremes checked at each end, per 100 grasps (count).
    #[arg(long, value_name = "K", default_value_t = 10)]
    planner_k: usize,

    /// Planner metric: size of the true extreme sets, per 100 grasps (count).
    #[arg(long, value_name = "M", default_value_t = 30)]
    planner_top: usize,

    /// Most points per scatter chart (count); samples are strided evenly beyond it.
    #[arg(long, value_name = "N", default_value_t = 20_000)]
    plot_points: usize,

    #[command(flatten)]
    seed: SeedArg,

    #[command(flatten)]
    threads: ThreadsArg,

    #[command(flatten)]
    quiet: QuietArg,
}

fn main() -> ExitCode {
    let mut argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if argv.get(1).is_some_and(|a| a == "planning") {
        argv.remove(0);
        return defgrasp_cli::run_main("evaluate planning", || {
            planning::run(planning::PlanningArgs::parse_from(argv))
        });
    }
    if argv.get(1).is_some_and(|a| a == "groups") {
        argv.remove(0);
        return defgrasp_cli::run_main("evaluate groups", || {
            groups::run(groups::GroupsArgs::parse_from(argv))
        });
    }
    defgrasp_cli::run_main("evaluate", || run(Args::parse()))
}

/// The level `predict` recorded in the table's metadata.
fn recorded_level(t: &Table) -> Option<String> {
    t.metadata.get(preds::META_SPLIT_COLUMN).cloned()
}

/// One predictions table being scored.
struct Level {
    name: String,
    source: Location,
    scorer: Option<Scorer>,
    /// Objects of the table's `train` rows.
    train_rows_objects: BTreeSet<String>,
    scores: Vec<SampleScore>,
}

/// The arguments' consistency.
fn check(args: &Args) -> anyhow::Result<()> {
    if args.level.len() > args.preds.len() {
        return Err(bad_input(format!(
            "{} --level values for {} --preds tables: give at most one level per table",
            args.level.len(),
            args.preds.len()
        )));
    }
    if !(args.train_objects.len() <= 1 || args.train_objects.len() == args.preds.len()) {
        return Err(bad_input(format!(
            "{} --train-objects lists for {} --preds tables: give one for all, or one per table",
            args.train_objects.len(),
            args.preds.len()
        )));
    }
    if args.stress_mask.is_nan() || args.stress_mask < 0.0 {
        return Err(bad_input("--stress-mask must be a stress ≥ 0 Pa"));
    }
    if args.output.output == Location::Stdio && std::io::stdout().is_terminal() {
        return Err(bad_input(
            "refusing to write binary Arrow data to a terminal: pass -o metrics.parquet, or pipe the output",
        ));
    }
    Ok(())
}

/// Reads one `--preds` table (the `i`-th) into a scorer: its rows of the chosen split, checked
/// against the objects, and the level it was made for.
fn read_level(
    args: &Args,
    i: usize,
    loc: &Location,
    object_rows: &[ObjectRow],
    objects: &BTreeMap<&str, &ObjectRow>,
    prov: &mut Provenance,
) -> anyhow::Result<Level> {
    let mut scorer = Scorer::empty(args.stress_mask);
    for o in object_rows {
        scorer.add_rest_positions(&o.object_id, &o.vertices);
    }
    let mut train_rows_objects = BTreeSet::new();
    let mut splits_seen = BTreeSet::new();
    let read_err = |e: AccessError| IoError::Read {
        path: loc.display(),
        cause: e.to_string(),
    };
    let table = io::stream_batches(loc, Some(&preds::spec()), None, |b| -> anyhow::Result<()> {
        let batch = PredBatch::from_batch(&b).map_err(read_err)?;
        let mut keep = vec![false; batch.len()];
        for (row, (key, split)) in batch.keys.iter().zip(&batch.splits).enumerate() {
            if !splits_seen.contains(split) {
                splits_seen.insert(split.clone());
            }
            if split == "train" && !train_rows_objects.contains(&key.object_id) {
                train_rows_objects.insert(key.object_id.clone());
            }
            if args.split != "all" && *split != args.split {
                continue;
            }
            let Some(o) = objects.get(key.object_id.as_str()) else {
                return Err(bad_input(format!(
                    "'{loc}': {key}: the object is not in the objects table '{}'",
                    args.objects
                )));
            };
            let f = batch.fields.get(row);
            if f.stress.len() != o.vertices.len() || f.n_displacements() != o.vertices.len() {
                return Err(bad_input(format!(
                    "'{loc}': {key}: vertex counts differ: {} stresses and {} displacements for an object of {} vertices",
                    f.stress.len(),
                    f.n_displacements(),
                    o.vertices.len()
                )));
            }
            keep[row] = true;
        }
        scorer
            .add_preds(batch, |row| keep[row])
            .map_err(|e| bad_input(format!("'{loc}': {e}")))
    })?;
    prov.input(&table);
    let name = report::canonical_level(
        &args
            .level
            .get(i)
            .cloned()
            .or_else(|| recorded_level(&table))
            .unwrap_or_else(|| "split_grasp".into()),
    );
    if scorer.pending() == 0 {
        let seen: Vec<_> = splits_seen.into_iter().collect();
        let seen = if seen.is_empty() {
            "none, it is empty".into()
        } else {
            seen.join(", ")
        };
        return Err(bad_input(format!(
            "'{loc}': no preds rows with split '{}' (the table's split values: {seen})",
            args.split
        )));
    }
    Ok(Level {
        name,
        source: loc.clone(),
        scorer: Some(scorer),
        train_rows_objects,
        scores: Vec::new(),
    })
}

/// Each level's report: τ, MAE, the width baseline and the Chamfer distance of its test objects
/// to its training objects (given, the preds' `train` rows' objects, or the truth's).
fn level_reports(
    args: &Args,
    levels: &[Level],
    objects: &BTreeMap<&str, &ObjectRow>,
    truth_objects: &BTreeSet<String>,
    widths: Option<&BTreeMap<(String, u32), f64>>,
    opts: &Options,
) -> Vec<LevelReport> {
    let mut reports = Vec::new();
    for (li, l) in levels.iter().enumerate() {
        let test_ids: BTreeSet<&str> = l.scores.iter().map(|s| s.key.object_id.as_str()).collect();
        let given = match args.train_objects.len() {
            0 => None,
            1 => Some(&args.train_objects[0]),
            _ => Some(&args.train_objects[li]),
        };
        let train_ids: Vec<String> = match given {
            Some(ids) => ids
                .split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect(),
            None if !l.train_rows_objects.is_empty() => {
                l.train_rows_objects.iter().cloned().collect()
            }
            None if report::tests_seen_objects(&l.name) => truth_objects.iter().cloned().collect(),
            None => truth_objects
                .iter()
                .filter(|id| !test_ids.contains(id.as_str()))
                .cloned()
                .collect(),
        };
        let train: Vec<&ObjectRow> = train_ids
            .iter()
            .filter_map(|id| objects.get(id.as_str()).copied())
            .collect();
        let test: Vec<&ObjectRow> = test_ids
            .iter()
            .filter_map(|id| objects.get(id).copied())
            .collect();
        let near: BTreeMap<String, NearestTrain> = if args.chamfer_samples > 0 && !train.is_empty()
        {
            chamfer::nearest_train(&test, &train, args.chamfer_samples, args.seed.seed)
        } else {
            BTreeMap::new()
        };
        let samples = if near.is_empty() {
            0
        } else {
            args.chamfer_samples
        };
        let mut r = LevelReport::new(&l.name, &l.scores, opts, &near, samples);
        if let Some(w) = widths {
            r = r.with_width_baseline(&l.scores, w, opts);
        }
        r.train_objects = train_ids;
        reports.push(r);
    }
    reports
}

/// Streams the truth against every level, reading only the columns scoring needs, and
/// finishes the levels' scores; returns the truth's objects.
fn score_truth(
    args: &Args,
    levels: &mut [Level],
    prov: &mut Provenance,
) -> anyhow::Result<BTreeSet<String>> {
    // Stream the truth against every level, reading only the columns scoring needs.
    let total: usize = levels
        .iter()
        .map(|l| l.scorer.as_ref().map_or(0, Scorer::pending))
        .sum();
    let pb = defgrasp_cli::progress(total as u64, "scoring", args.quiet.quiet);
    let mut truth_objects = BTreeSet::new();
    let columns = [
        "object_id",
        "grasp_id",
        "youngs_modulus",
        "substep",
        "stress",
        "displacement",
    ];
    let truth_err = |e: AccessError| IoError::Read {
        path: args.truth.display(),
        cause: e.to_string(),
    };
    let truth = io::stream_batches(
        &args.truth,
        Some(&sims::spec()),
        Some(&columns),
        |b| -> anyhow::Result<()> {
            let keys = sample_keys(&b).map_err(truth_err)?;
            let fields = FieldColumns::from_batch(&b).map_err(truth_err)?;
            for k in &keys {
                if !truth_objects.contains(&k.object_id) {
                    truth_objects.insert(k.object_id.clone());
                }
            }
            for l in levels.iter_mut() {
                let scorer = l.scorer.as_mut().expect("scorer until finished");
                scorer.add_truth_fields(&keys, &fields).map_err(|e| {
                    bad_input(format!(
                        "scoring '{}' against '{}': {e}",
                        l.source, args.truth
                    ))
                })?;
            }
            let pending: usize = levels
                .iter()
                .map(|l| l.scorer.as_ref().map_or(0, Scorer::pending))
                .sum();
            pb.set_position((total - pending) as u64);
            Ok(())
        },
    )?;
    prov.input(&truth);
    pb.finish_and_clear();
    for l in levels.iter_mut() {
        l.scores = l
            .scorer
            .take()
            .expect("scorer until finished")
            .finish()
            .map_err(|e| {
                bad_input(format!(
                    "scoring '{}' against '{}': {e}",
                    l.source, args.truth
                ))
            })?;
    }
    Ok(truth_objects)
}

/// A level's summary line: samples, groups, τ beside the paper's, MAE, rows written.
fn summary_line(r: &LevelReport, args: &Args) -> String {
    let s = &r.all;
    let paper = report::paper_taus(&r.level).map_or(String::new(), |(ps, pd)| {
        format!(" (paper {ps:.2} / {pd:.2})")
    });
    format!(
        "{}: {} samples, {} groups ranked ({} skipped): τ_s {:.3} / τ_d {:.3}{paper}; pooled {:.3} / {:.3}; MAE {:.3} mm, {:.3} kPa; {} metrics rows → {}",
        r.level,
        s.samples,
        s.groups_ranked,
        s.groups - s.groups_ranked,
        s.tau_stress.value,
        s.tau_deformation.value,
        s.tau_stress_pooled.value,
        s.tau_deformation_pooled.value,
        s.mae_deformation_mm.value,
        s.mae_stress_kpa.value,
        r.metric_rows().len(),
        args.output.output
    )
}

fn run(args: Args) -> anyhow::Result<()> {
    args.threads.init()?;
    check(&args)?;
    let opts = Options {
        min_grasps: args.min_grasps,
        planner_k: args.planner_k,
        planner_m: args.planner_top,
    };
    let mut prov = Provenance::new("evaluate", env!("CARGO_PKG_VERSION")).seed(args.seed.seed);

    let objects_table = io::read_table(&args.objects, Some(&objects::spec()))?;
    prov.input(&objects_table);
    let object_rows = objects_table.rows(objects::from_batch)?;
    drop(objects_table);
    let objects: BTreeMap<&str, &ObjectRow> = object_rows
        .iter()
        .map(|o| (o.object_id.as_str(), o))
        .collect();
    if let Some(id) = args
        .train_objects
        .iter()
        .flat_map(|list| list.split(','))
        .find(|id| !id.is_empty() && !objects.contains_key(id))
    {
        return Err(bad_input(format!(
            "--train-objects: object '{id}' is not in the objects table '{}'",
            args.objects
        )));
    }

    let widths: Option<BTreeMap<(String, u32), f64>> = match &args.grasps {
        None => None,
        Some(loc) => {
            let t = io::read_table(loc, Some(&grasps::spec()))?;
            prov.input(&t);
            Some(
                t.rows(grasps::from_batch)?
                    .into_iter()
                    .map(|g| ((g.object_id, g.grasp_id), g.width))
                    .collect(),
            )
        }
    };
    let mut levels: Vec<Level> = Vec::new();
    for (i, loc) in args.preds.iter().enumerate() {
        let level = read_level(&args, i, loc, &object_rows, &objects, &mut prov)?;
        if let Some(other) = levels.iter().find(|l| l.name == level.name) {
            return Err(bad_input(format!(
                "level '{}' given twice (for '{}' and '{loc}'): name each --preds with its own --level",
                level.name, other.source
            )));
        }
        levels.push(level);
    }

    let truth_objects = score_truth(&args, &mut levels, &mut prov)?;

    let reports = level_reports(
        &args,
        &levels,
        &objects,
        &truth_objects,
        widths.as_ref(),
        &opts,
    );

    if let Some(dir) = &args.plots {
        for (r, l) in reports.iter().zip(&levels) {
            report::write_plots(dir, r, &l.scores, args.plot_points)?;
        }
    }
    if let Some(path) = &args.markdown {
        defgrasp_cli::write_text_atomically(path, &report::markdown(&reports, &opts))
            .with_context(|| format!("writing '{}'", path.display()))?;
    }
    let rows: Vec<_> = reports.iter().flat_map(|r| r.metric_rows()).collect();
    io::write_table(
        &args.output.output,
        &io::with_metadata(metrics::to_batch(&rows), prov.to_metadata()),
    )?;

    for r in &reports {
        defgrasp_cli::summary("evaluate", args.quiet.quiet, summary_line(r, &args));
    }
    Ok(())
}
