//! `predict`: a trained model + graphs → preds.
//!
//! Reads a model directory written by `train` and `graphs` (a file, a directory of shards, or -
//! for stdin); writes `preds`: one row per (graph row, substep) with the keys of `sims`
//! (object_id, grasp_id, youngs_modulus, substep), the row's `split` under --split-column, and
//! the predicted von Mises stress (Pa, ≥ 0) and displacement (m) of every object vertex.
//! Batching and the forward pass live in `defgrasp_nn::predict`.
//!
//! Cost grows with rows × substeps × graph size × latent² × blocks (one forward pass per
//! sample, about 1/3 of a training step); several samples share a pass (--batch-size).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::{InputArg, OutputArg, QuietArg, ShardArg, ThreadsArg, anyhow, bad_input};
use defgrasp_core::Provenance;
use defgrasp_core::io;
use defgrasp_core::schema::{graphs, preds};
use defgrasp_nn::device::DeviceChoice;
use defgrasp_nn::net::GraspNet;
use defgrasp_nn::predict::{PredictOptions, predict_rows, predict_rows_parallel};
use defgrasp_nn::workers::worker_count;

const EXAMPLES: &str = "Examples:
  predict --model-dir model/ -i graphs.parquet -o preds.parquet
  predict --model-dir model/ -i graphs.parquet --split test -o preds-test.parquet
  predict --model-dir model/ -i graphs.parquet --split-column split_object --split test -o preds.parquet
  predict --model-dir model/ -i graphs.parquet --bf16 -o preds.parquet   # fast CPU inference where the CPU has bfloat16 units (AMX)
  predict --model-dir model/ -i graphs/ --shard 2/8 -o preds/part-002.parquet";

/// Predict per-vertex von Mises stress and displacement for every substep of every graph row
/// with a model trained by `train`.
#[derive(Debug, Parser)]
#[command(name = "predict", version, after_help = EXAMPLES)]
struct Args {
    /// Model directory written by `train`.
    #[arg(long = "model-dir", value_name = "DIR")]
    model_dir: PathBuf,
    #[command(flatten)]
    input: InputArg,
    /// Split column whose value is copied into each prediction's `split` (and filtered by --split).
    #[arg(long = "split-column", value_name = "NAME", default_value = "split_grasp", value_parser = ["split_grasp", "split_modulus", "split_object"])]
    split_column: String,
    /// Only rows whose split column has this value (`train` or `test`); default: every row.
    #[arg(long, value_name = "VALUE")]
    split: Option<String>,
    /// Samples (row, substep) per forward pass, joined into one graph (when reusing object
    /// latents on the CPU, samples of one object).
    #[arg(long = "batch-size", value_name = "N", default_value_t = 8)]
    batch_size: usize,
    /// Device: auto (CUDA when present), cpu or cuda.
    #[arg(long, value_name = "DEV", default_value = "auto")]
    device: DeviceChoice,
    /// Run the network in bfloat16 (features, normalisers and outputs stay float32): faster only
    /// on CPUs with bfloat16 units (AVX-512 BF16, AMX), at an accuracy cost the benchmark
    /// reports; without them (AVX2 only) libtorch emulates it and it is several times slower.
    #[arg(long)]
    bf16: bool,
    /// Keep gripper nodes that cannot reach the object within the network's blocks (they never
    /// change the outputs; dropping them only saves time). Ignored for a model with the global
    /// block (`--preset cpu`), which reads every node and was trained on pruned graphs, or with
    /// `gripper_hops` in its config (it sees only the gripper nodes within them).
    #[arg(long = "no-prune")]
    no_prune: bool,
    /// On the CPU, run full passes instead of computing each object's latents once and per
    /// sample only what the grasp changes (the same outputs; on antipodal grasps of the default
    /// family the reuse runs 60–72 % of a full pass's edge updates).
    #[arg(long = "no-reuse")]
    no_reuse: bool,
    #[command(flatten)]
    shard: ShardArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
    #[command(flatten)]
    output: OutputArg,
}

fn main() -> ExitCode {
    defgrasp_cli::ensure_torch_env();
    defgrasp_cli::run_main("predict", || run(Args::parse()))
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    args.threads.init()?;
    if args.batch_size == 0 {
        return Err(bad_input("--batch-size must be at least 1"));
    }
    if let Some(s) = &args.split
        && s != "train"
        && s != "test"
    {
        return Err(bad_input(format!(
            "--split must be train or test, got '{s}'"
        )));
    }
    let device = args.device.resolve().map_err(bad_input)?;
    let quiet = args.quiet.quiet;
    let kind = if args.bf16 {
        tch::Kind::BFloat16
    } else {
        tch::Kind::Float
    };
    if args.bf16 && defgrasp_nn::device::bf16_is_emulated(device) {
        eprintln!("predict: note: {}", defgrasp_nn::device::NO_BF16_UNITS);
    }
    let model = GraspNet::load_as(&args.model_dir, device, kind)
        .map_err(|e| bad_input(format!("loading the model: {e}")))?;

    let mut prov = Provenance::new("predict", env!("CARGO_PKG_VERSION"));
    let table = io::read_table(&args.input.input, Some(&graphs::spec()))?;
    prov.input(&table);
    let rows = table.rows(graphs::from_batch)?;
    let rows: Vec<_> = rows
        .into_iter()
        .filter(|r| {
            args.split
                .as_deref()
                .is_none_or(|s| r.split(&args.split_column) == Some(s))
        })
        .collect();
    let rows = args.shard.shard.select(rows);

    let n_samples: usize = rows.iter().map(|r| r.force.len()).sum();
    let pb = defgrasp_cli::progress(n_samples as u64, "samples", quiet);
    let opts = PredictOptions {
        batch_size: args.batch_size,
        split_column: args.split_column.clone(),
        prune: !args.no_prune,
        reuse: !args.no_reuse,
    };
    // on the CPU, whole groups of rows per worker thread (one libtorch thread each), which
    // keeps the outputs independent of -j; on a GPU, one stream of passes
    let workers = worker_count(device, args.threads.threads);
    let result = if workers > 1 {
        drop(model);
        let load = || GraspNet::load_as(&args.model_dir, device, kind);
        predict_rows_parallel(&load, &rows, &opts, workers, &|n| pb.inc(n as u64))
    } else {
        if device == tch::Device::Cpu {
            tch::set_num_threads(1);
        }
        predict_rows(&model, &rows, &opts, &mut |n| pb.inc(n as u64))
    };
    let out = result.map_err(|e| match e {
        defgrasp_nn::net::NnError::Graph(g) => {
            bad_input(format!("reading '{}': {g}", args.input.input))
        }
        other => anyhow::Error::from(other),
    })?;
    pb.finish_and_clear();

    let mut meta = prov.to_metadata();
    meta.insert(preds::META_SPLIT_COLUMN.into(), args.split_column.clone());
    let batch = io::with_metadata(preds::to_batch(&out), meta);
    io::write_table(&args.output.output, &batch)?;
    let secs = start.elapsed().as_secs_f64();
    defgrasp_cli::summary(
        "predict",
        quiet,
        format!(
            "{} rows → {} predictions ({}{}, batch {}) in {secs:.2} s → {}",
            rows.len(),
            out.len(),
            format!("{device:?}").to_lowercase(),
            if args.bf16 { ", bf16" } else { "" },
            args.batch_size,
            args.output.output
        ),
    );
    Ok(())
}
