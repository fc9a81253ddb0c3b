//! `train`: graphs → a trained DefGraspNets model directory.
//!
//! Reads `graphs` (a file, a directory of shards, or - for stdin). A sample is one (row,
//! substep); rows whose split column says `train` are trained on, `test` rows give the
//! validation loss after every epoch. `--substeps` keeps only some load steps of each ramp (a
//! planner that ranks grasps at the full force needs only the last). Writes into `--model-dir`:
//! `config.json`, `weights.safetensors`, `normalizers.safetensors` (after every epoch),
//! `state.json`, `history.parquet` (one row per epoch), `loss.png` and `provenance.json`. The
//! network and the loop live in `defgrasp_nn::{net, train}`.
//!
//! Cost grows with epochs × training samples × graph size (nodes + directed edges) × latent² ×
//! blocks: with the paper preset about 100 GFLOP per sample of a 1000-vertex object.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::indicatif::ProgressBar;
use defgrasp_cli::{InputArg, QuietArg, SeedArg, ThreadsArg, anyhow, bad_input};
use defgrasp_core::Provenance;
use defgrasp_core::io;
use defgrasp_core::schema::graphs;
use defgrasp_nn::config::{ModelConfig, Preset, with_overrides};
use defgrasp_nn::device::DeviceChoice;
use defgrasp_nn::graph::{in_hand_frame, prune_unreachable};
use defgrasp_nn::net::GraspNet;
use defgrasp_nn::train::{self, Dataset, Event, SubstepRange, TrainOptions, TrainState};

const EXAMPLES: &str = "Examples:
  train -i graphs.parquet --model-dir model/
  train -i graphs.parquet --model-dir model/ --preset small --epochs 5 --max-samples 2000
  train -i graphs.parquet --model-dir model/ --preset cpu --substeps-per-graph 10 --batch-size 4
  train -i graphs.parquet --model-dir model/ --split-column split_modulus --device cuda
  train -i graphs.parquet --model-dir model/ --config ablation.json   # e.g. {\"shared_blocks\": true}
  train -i graphs.parquet --model-dir model/ --substeps 41..50        # a planner's model: the largest forces
  train -i graphs.parquet --model-dir model/ --epochs 40 --resume     # continue to epoch 40";

/// Train the DefGraspNets Encode-Process-Decode GNN to predict per-vertex von Mises stress and
/// displacement from the first-contact graph and the grasp force, with Adam and a learning rate
/// decaying exponentially from --lr-start to --lr-end over the run.
#[derive(Debug, Parser)]
#[command(name = "train", version, after_help = EXAMPLES)]
struct Args {
    #[command(flatten)]
    input: InputArg,
    /// Directory to write the model, its checkpoints and history into.
    #[arg(long = "model-dir", value_name = "DIR")]
    model_dir: PathBuf,
    /// Split column: rows marked `train` are trained on, rows marked `test` validate.
    #[arg(long = "split-column", value_name = "NAME", default_value = "split_grasp", value_parser = ["split_grasp", "split_modulus", "split_object"])]
    split_column: String,
    /// Model: `paper` (latent 128, 15 blocks), `small` (latent 64, 5 blocks) or `cpu` (`small`
    /// with a global latent, the force at the decoder, log stress and a grasp-level loss: the CPU
    /// planning model).
    #[arg(long, value_name = "NAME", default_value = "paper")]
    preset: Preset,
    /// JSON file of config fields replacing the preset's (ablations), e.g.
    /// {"shared_blocks": true, "layer_norm": true, "heads": "stress_only",
    /// "features": {"force_placement": "all_nodes", "force_per_contact_edge": false}}.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Epochs (passes over the training samples) in total, counting those already done with --resume.
    #[arg(long, value_name = "N", default_value_t = 25)]
    epochs: usize,
    /// Learning rate of the first step.
    #[arg(long = "lr-start", value_name = "LR", default_value_t = 5e-5)]
    lr_start: f64,
    /// Learning rate of the last step.
    #[arg(long = "lr-end", value_name = "LR", default_value_t = 1e-6)]
    lr_end: f64,
    /// Samples per optimiser step (joined into one graph); with --substeps-per-graph, units.
    /// A model with the grasp-contrast term (`--preset cpu`, or the config's
    /// `rank_loss_weight` above 0) fills each step with sets of grasps of one object and modulus
    /// at the same substeps (--grasps-per-set), and --max-samples keeps an object's grasps at a
    /// substep together.
    #[arg(long = "batch-size", value_name = "N", default_value_t = 1)]
    batch_size: usize,
    /// With the grasp-contrast term: units (grasps) per set of one object, modulus and substeps;
    /// the default, the batch size, makes each step compare the grasps of one object, and fewer
    /// put several objects in a step.
    #[arg(long = "grasps-per-set", value_name = "N")]
    grasps_per_set: Option<usize>,
    /// Train only on these objects' `train` rows (comma-separated ids), e.g. one of the
    /// `evaluate groups` training groups.
    #[arg(long = "train-objects", value_name = "IDS", value_delimiter = ',')]
    train_objects: Option<Vec<String>>,
    /// Train on at most N samples (a seeded random subset of the training split).
    #[arg(long = "max-samples", value_name = "N")]
    max_samples: Option<usize>,
    /// Train and validate only on these load steps of each ramp: `A..B` (1-based, inclusive, as
    /// the `sims` table numbers them), `A..`, `..B` or one step `N`. A planner that ranks grasps
    /// at the full force (`refine --force`) needs only the last ones. Pass it again with --resume.
    #[arg(long, value_name = "RANGE", value_parser = SubstepRange::parse)]
    substeps: Option<SubstepRange>,
    /// Take up to K samples (substeps) of one ramp together as one unit of a batch; --batch-size
    /// counts units. With the force at the decoder (`--preset cpu`, or the config's
    /// `"force_placement": "decoder"`) a unit's samples share one encoder and processor pass, so
    /// each extra substep costs only a decoder pass.
    #[arg(long = "substeps-per-graph", value_name = "K", default_value_t = 1)]
    substeps_per_graph: usize,
    /// Validate on at most N samples (a seeded random subset of the test split).
    #[arg(long = "max-val-samples", value_name = "N", default_value_t = 1000)]
    max_val_samples: usize,
    /// Device: auto (CUDA when present), cpu or cuda.
    #[arg(long, value_name = "DEV", default_value = "auto")]
    device: DeviceChoice,
    /// Continue the run in --model-dir from its last checkpoint, as the uninterrupted run would
    /// have gone on (its resume.safetensors holds the weights, Adam's moments and the place in
    /// the epoch). Pass the same options again, with --epochs as high as you want.
    #[arg(long)]
    resume: bool,
    /// Within an epoch, also checkpoint when this many seconds have passed since the last
    /// checkpoint, so that a killed run loses at most that much (0: after every step).
    #[arg(
        long = "checkpoint-every",
        value_name = "SECONDS",
        default_value_t = 600.0
    )]
    checkpoint_every: f64,
    /// On the CPU: run each step's encoder and processor pass on the whole batch with
    /// libtorch's threads, instead of its two halves on two threads.
    #[arg(long = "no-split")]
    no_split: bool,
    /// Validate and save an exponential moving average of the weights, taken after every step
    /// with this decay (e.g. 0.998: about the last 500 steps), instead of the last step's
    /// weights. Pass it again with --resume.
    #[arg(long = "weight-average", value_name = "DECAY", value_parser = decay)]
    weight_average: Option<f64>,
    #[command(flatten)]
    seed: SeedArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

fn main() -> ExitCode {
    defgrasp_cli::ensure_torch_env();
    defgrasp_cli::run_main("train", || run(Args::parse()))
}

/// The arguments' ranges.
fn check(args: &Args) -> anyhow::Result<()> {
    if args.epochs == 0
        || args.batch_size == 0
        || args.max_samples == Some(0)
        || args.substeps_per_graph == 0
        || args.grasps_per_set == Some(0)
    {
        return Err(bad_input(
            "--epochs, --batch-size, --max-samples, --substeps-per-graph and --grasps-per-set must be at least 1",
        ));
    }
    if args.checkpoint_every.is_nan() || args.checkpoint_every < 0.0 {
        return Err(bad_input(format!(
            "--checkpoint-every must be 0 or more seconds, got {}",
            args.checkpoint_every
        )));
    }
    for (name, lr) in [("--lr-start", args.lr_start), ("--lr-end", args.lr_end)] {
        if !(lr > 0.0 && lr.is_finite()) {
            return Err(bad_input(format!(
                "{name} must be a positive number, got {lr}"
            )));
        }
    }
    Ok(())
}

/// The training and validation samples (row, substep) of the split, the objects and substeps
/// asked for, subsampled (seeded) to --max-samples and --max-val-samples; `by_group`: the
/// training subset keeps the grasps of an object and modulus at one substep together (for the
/// grasp-contrast term).
fn samples(
    args: &Args,
    rows: &[graphs::GraphRow],
    opts: &TrainOptions,
    by_group: bool,
) -> anyhow::Result<(Vec<train::Sample>, Vec<train::Sample>)> {
    let mut all_train = train::samples_of(rows, &args.split_column, "train");
    if let Some(ids) = &args.train_objects {
        for id in ids {
            if !all_train.iter().any(|&(i, _)| &rows[i].object_id == id) {
                return Err(bad_input(format!(
                    "reading '{}': column object_id: no row of '{id}' (from --train-objects) has {} = 'train'",
                    args.input.input, args.split_column
                )));
            }
        }
        all_train.retain(|&(i, _)| ids.contains(&rows[i].object_id));
    }
    let mut all_val = train::samples_of(rows, &args.split_column, "test");
    if let Some(range) = args.substeps {
        all_train.retain(|&(_, s)| range.contains(s));
        all_val.retain(|&(_, s)| range.contains(s));
    }
    if all_train.is_empty() {
        return Err(bad_input(format!(
            "reading '{}': no row has {} = 'train' (with at least one substep{})",
            args.input.input,
            args.split_column,
            if args.substeps.is_some() {
                " in --substeps"
            } else {
                ""
            }
        )));
    }
    let n = opts.max_samples.unwrap_or(usize::MAX);
    let train_samples = if by_group {
        let groups: Vec<(String, u64)> = rows.iter().map(train::ranking_group).collect();
        train::subset_by_group(&all_train, n, &groups, opts.seed, "train-subset")
    } else {
        train::subset(&all_train, n, opts.seed, "train-subset")
    };
    let val_samples = train::subset(&all_val, opts.max_val_samples, opts.seed, "val-subset");
    Ok((train_samples, val_samples))
}

/// A model, its place in training, Adam's state (when saved) and the history so far.
type Resumed = (
    GraspNet,
    TrainState,
    Option<HashMap<String, tch::Tensor>>,
    Vec<train::EpochRecord>,
);

/// A model, its place in training, Adam's state and the history, from a model directory
/// (`--resume`).
fn resume(args: &Args, device: tch::Device, opts: &TrainOptions) -> anyhow::Result<Resumed> {
    let (dir, quiet) = (&args.model_dir, args.quiet.quiet);
    let mut model = GraspNet::load(dir, device)?;
    defgrasp_nn::net::remove_unfinished_writes(dir);
    let (state, adam) = match train::load_resume(&mut model, dir)? {
        Some(r) => (r.state, Some(r.adam)),
        None => {
            defgrasp_cli::summary(
                "train",
                quiet,
                format!(
                    "'{}' has no {}: resuming from the last epoch's weights with Adam's moments at zero",
                    dir.display(),
                    train::RESUME_FILE
                ),
            );
            (TrainState::load(dir)?, None)
        }
    };
    if state.epochs_done >= opts.epochs {
        return Err(bad_input(format!(
            "'{}' has {} epochs done already; ask for more with --epochs",
            dir.display(),
            state.epochs_done
        )));
    }
    // epochs a killed run recorded after its snapshot are done again
    let mut history = train::load_history(dir)?;
    history.retain(|r| (r.epoch as usize) <= state.epochs_done);
    Ok((model, state, adam, history))
}

/// A new model of the preset (with the --config overrides) in a directory that holds none.
fn fresh(args: &Args, device: tch::Device) -> anyhow::Result<GraspNet> {
    let dir = &args.model_dir;
    if dir.join(train::STATE_FILE).exists() {
        return Err(bad_input(format!(
            "'{}' already holds a trained model: pass --resume to continue it, or another --model-dir",
            dir.display()
        )));
    }
    let cfg = match &args.config {
        None => ModelConfig::preset(args.preset),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| bad_input(format!("reading '{}': {e}", p.display())))?;
            let v: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| bad_input(format!("reading '{}': {e}", p.display())))?;
            with_overrides(args.preset, &v)
                .map_err(|e| bad_input(format!("reading '{}': {e}", p.display())))?
        }
    };
    Ok(GraspNet::new(cfg, device)?)
}

/// The progress of a run as it goes: the bar's count, prefix and message, a line per epoch, and
/// off a terminal (where the bar is hidden) a line a minute instead, for logs of batch jobs.
fn reporter<'a>(
    pb: &'a ProgressBar,
    quiet: bool,
    epochs: usize,
    remaining: u64,
    first_epoch: usize,
    start: Instant,
) -> impl FnMut(Event) + 'a {
    let mut last_line = Instant::now();
    let (mut done, mut epoch_now) = (0u64, first_epoch);
    move |ev| match ev {
        Event::Resumed { steps, samples } => {
            pb.inc(samples as u64);
            let line = format!("epoch {epoch_now}: resumed after step {steps} ({samples} samples)");
            if pb.is_hidden() {
                defgrasp_cli::summary("train", quiet, line);
            } else {
                pb.println(line);
            }
        }
        Event::EpochStart { epoch, .. } => {
            epoch_now = epoch;
            pb.set_prefix(format!("epoch {epoch}/{}", epochs));
        }
        Event::Step {
            samples, mean_loss, ..
        } => {
            pb.inc(samples as u64);
            done += samples as u64;
            pb.set_message(format!("loss {mean_loss:.4}"));
            if pb.is_hidden() && last_line.elapsed().as_secs() >= 60 {
                last_line = Instant::now();
                let rate = done as f64 / start.elapsed().as_secs_f64();
                let eta = (remaining - done) as f64 / rate.max(1e-9);
                defgrasp_cli::summary(
                    "train",
                    quiet,
                    format!(
                        "epoch {epoch_now}: {done}/{remaining} samples, loss {mean_loss:.4}, {rate:.2} samples/s, ETA {eta:.0} s"
                    ),
                );
            }
        }
        Event::EpochEnd(r) => {
            let line = format!(
                "epoch {:>3}: train loss {:.5}  validation loss {:.5}  validation τ stress {:.3} deformation {:.3}, resolution {:.0} % / {:.0} %  ({:.1} s)",
                r.epoch,
                r.train_loss,
                r.val_loss,
                r.val_tau_stress,
                r.val_tau_deformation,
                100.0 * r.val_resolution_stress,
                100.0 * r.val_resolution_deformation,
                r.seconds
            );
            if pb.is_hidden() {
                defgrasp_cli::summary("train", quiet, line);
            } else {
                pb.println(line);
            }
        }
    }
}

/// A decay of the weight average: a number in [0, 1).
fn decay(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(d) if (0.0..1.0).contains(&d) => Ok(d),
        _ => Err(format!("expected a decay in [0, 1), got '{s}'")),
    }
}

fn options(args: &Args) -> TrainOptions {
    TrainOptions {
        epochs: args.epochs,
        lr_start: args.lr_start,
        lr_end: args.lr_end,
        batch_size: args.batch_size,
        max_samples: args.max_samples,
        max_val_samples: args.max_val_samples,
        substeps_per_graph: args.substeps_per_graph,
        grasps_per_set: args.grasps_per_set,
        seed: args.seed.seed,
        checkpoint_seconds: args.checkpoint_every,
        split: !args.no_split,
        weight_average: args.weight_average,
    }
}

/// Writes `provenance.json` into the model directory: this run's provenance and the input
/// graphs' build settings (pad spacing, contact radius), so that `refine` rebuilds graphs as
/// this model was trained on.
fn write_provenance(
    dir: &Path,
    prov: &Provenance,
    graphs_metadata: &HashMap<String, String>,
) -> anyhow::Result<()> {
    let mut meta = prov.to_metadata();
    meta.extend(
        graphs_metadata
            .iter()
            .filter(|(k, _)| k.starts_with("defgrasp.graphify."))
            .map(|(k, v)| (k.clone(), v.clone())),
    );
    let prov_json = serde_json::to_string_pretty(&meta)?;
    std::fs::write(dir.join("provenance.json"), prov_json)
        .map_err(|e| anyhow::anyhow!("writing '{}': {e}", dir.join("provenance.json").display()))
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    args.threads.init()?;
    if let Some(n) = args.threads.threads {
        tch::set_num_threads(n as i32);
    }
    check(&args)?;
    let device = args.device.resolve().map_err(bad_input)?;
    let quiet = args.quiet.quiet;
    let dir = &args.model_dir;

    let mut prov = Provenance::new("train", env!("CARGO_PKG_VERSION")).seed(args.seed.seed);
    let table = io::read_table(&args.input.input, Some(&graphs::spec()))?;
    prov.input(&table);
    let mut rows = table.rows(graphs::from_batch)?;
    let opts = options(&args);
    let dataset = |rows: &[graphs::GraphRow]| {
        Dataset::new(rows, device)
            .map_err(|e| bad_input(format!("reading '{}': {e}", args.input.input)))
    };

    tch::manual_seed(args.seed.seed as i64);
    let (mut model, state, adam, history) = if args.resume {
        resume(&args, device, &opts)?
    } else {
        let model = fresh(&args, device)?;
        (model, TrainState::default(), None, vec![])
    };
    if model.config.features.hand_frame {
        // every graph and target as seen from its gripper, as predict and refine give them
        rows = rows.into_iter().map(|r| in_hand_frame(&r)).collect();
    }
    let by_group = model.config.rank_loss_weight > 0.0;
    let (train_samples, val_samples) = samples(&args, &rows, &opts, by_group)?;
    if !args.resume {
        // statistics over the whole graphs, as predict and refine see them
        train::fit_normalizers(&mut model, &dataset(&rows)?, &train_samples);
    }
    // Forward and backward passes on graphs without the gripper nodes farther from every object
    // node than the network's receptive field (one edge per block): they cannot reach the object
    // outputs the loss is taken over, so the losses and gradients are the same, at less cost
    // (or, with gripper_hops, without those farther than that: part of the model's input).
    let hops = model.config.gripper_reach();
    let data = dataset(
        &rows
            .iter()
            .map(|r| prune_unreachable(r, hops))
            .collect::<Vec<_>>(),
    )?;
    drop(rows);
    std::fs::create_dir_all(dir)
        .map_err(|e| anyhow::anyhow!("creating '{}': {e}", dir.display()))?;
    write_provenance(dir, &prov, &table.metadata)?;

    let remaining = (opts.epochs - state.epochs_done) as u64 * train_samples.len() as u64;
    let pb = defgrasp_cli::progress(remaining, "samples", quiet);
    let first_epoch = state.epochs_done + 1;
    let mut report = reporter(&pb, quiet, opts.epochs, remaining, first_epoch, start);
    let history = train::train(
        &mut model,
        &data,
        &train_samples,
        &val_samples,
        &opts,
        dir,
        state,
        adam.as_ref(),
        history,
        &mut report,
    )?;
    pb.finish_and_clear();
    let last = history.last().expect("at least one epoch ran");
    defgrasp_cli::summary(
        "train",
        quiet,
        format!(
            "epochs {first_epoch}..{} on {} samples ({} validation), {} ({}): train loss {:.5}, validation loss {:.5}; wrote '{}' in {:.1} s",
            last.epoch,
            train_samples.len(),
            val_samples.len(),
            args.split_column,
            format!("{device:?}").to_lowercase(),
            last.train_loss,
            last.val_loss,
            dir.display(),
            start.elapsed().as_secs_f64()
        ),
    );
    Ok(())
}
