//! End-to-end tests of `train` and `predict` on a small hand-made `graphs` table (build the
//! binaries first: `cargo build --release -p train -p predict`).

mod common;

use common::Workdir;
use defgrasp_core::io::{Location, read_table, write_table};
use defgrasp_core::schema::graphs::{self, GraphRow, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE};
use defgrasp_core::schema::preds;

/// A 3 × 2 × 2 lattice (1 cm) with two of its vertices declared interior, squeezed along y by
/// two 2 × 2 pads; 3 substeps with targets proportional to the force.
fn row(grasp_id: u32, split: &str) -> GraphRow {
    let mut position = Vec::new();
    let mut node_type = Vec::new();
    for i in 0..3 {
        for j in 0..2 {
            for k in 0..2 {
                position.push([
                    0.01 * i as f64,
                    0.01 * j as f64 - 0.005,
                    0.01 * k as f64 + 0.001 * grasp_id as f64,
                ]);
                node_type.push(if (i, j, k) == (1, 0, 1) || (i, j, k) == (1, 1, 0) {
                    NODE_INTERIOR
                } else {
                    NODE_SURFACE
                });
            }
        }
    }
    let no = position.len();
    let mut direction = vec![[0.0f32; 3]; no];
    for s in [1.0, -1.0] {
        for (x, z) in [(0.005, 0.0), (0.015, 0.0), (0.005, 0.01), (0.015, 0.01)] {
            position.push([x, s * 0.0075, z]);
            node_type.push(NODE_GRIPPER);
            direction.push([0.0, -s as f32, 0.0]);
        }
    }
    let mut mesh_edges = Vec::new();
    for a in 0..no {
        for b in a + 1..no {
            let d: f64 = (0..3)
                .map(|c| (position[a][c] - position[b][c]).abs())
                .sum();
            if d < 0.0101 + 0.002 {
                mesh_edges.push([a as u32, b as u32]);
            }
        }
    }
    for base in [no, no + 4] {
        for (a, b) in [(0, 1), (0, 2), (1, 3), (2, 3)] {
            mesh_edges.push([(base + a) as u32, (base + b) as u32]);
        }
    }
    let mut contact_edges = Vec::new();
    for i in 0..no {
        for j in no..position.len() {
            let d2: f64 = (0..3)
                .map(|c| (position[i][c] - position[j][c]).powi(2))
                .sum();
            if node_type[i] == NODE_SURFACE && d2 < 0.008f64.powi(2) {
                contact_edges.push([i as u32, j as u32]);
            }
        }
    }
    let force = vec![5.0, 10.0, 15.0];
    let stress = force
        .iter()
        .map(|f| {
            (0..no)
                .map(|i| (f * 100.0 * (1.0 + i as f64 * 0.1)) as f32)
                .collect()
        })
        .collect();
    let displacement = force
        .iter()
        .map(|f| {
            (0..no)
                .map(|i| [0.0, (-position[i][1] * f * 1e-2) as f32, 0.0])
                .collect()
        })
        .collect();
    GraphRow {
        object_id: "lattice".into(),
        category: "cuboid".into(),
        grasp_id,
        youngs_modulus: 5e5,
        poisson_ratio: 0.3,
        pose: [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ],
        finger_q: [0.03, 0.03],
        n_object: no as u32,
        node_type,
        position,
        direction,
        mesh_edges,
        contact_edges,
        substep: vec![1, 2, 3],
        force,
        stress,
        displacement,
        split_grasp: split.into(),
        split_modulus: "train".into(),
        split_object: "train".into(),
    }
}

fn write_graphs(w: &Workdir) {
    let rows: Vec<GraphRow> = (0..6)
        .map(|k| row(k, if k >= 4 { "test" } else { "train" }))
        .collect();
    write_table(
        &Location::Path(w.path("graphs.parquet")),
        &graphs::to_batch(&rows),
    )
    .unwrap();
}

/// `predict` of the model in `model` on the test rows of `graphs.parquet` into `preds.parquet`.
fn predict_test_split(w: &Workdir, model: &str) -> common::Run {
    w.run(
        "predict",
        &[
            "--model-dir",
            model,
            "-i",
            "graphs.parquet",
            "--split",
            "test",
            "-o",
            "preds.parquet",
        ],
    )
}

/// The rows of a `preds` table in the work directory.
fn read_preds(w: &Workdir, file: &str) -> Vec<preds::PredRow> {
    read_table(&Location::Path(w.path(file)), Some(&preds::spec()))
        .unwrap()
        .rows(preds::from_batch)
        .unwrap()
}

const FAST: &[&str] = &[
    "--preset",
    "small",
    "--lr-start",
    "1e-3",
    "--lr-end",
    "1e-4",
    "-j",
    "2",
];

#[test]
fn help_names_the_presets_and_examples() {
    let w = Workdir::new();
    let out = w.run("train", &["--help"]).ok().stdout();
    assert!(
        out.contains("--preset") && out.contains("small") && out.contains("Examples:"),
        "{out}"
    );
    let out = w.run("predict", &["--help"]).ok().stdout();
    assert!(
        out.contains("--model-dir") && out.contains("--bf16"),
        "{out}"
    );
}

#[test]
fn train_resume_and_predict() {
    let w = Workdir::new();
    write_graphs(&w);
    let mut args = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "model",
        "--epochs",
        "2",
    ];
    args.extend_from_slice(FAST);
    let r = w.run("train", &args).ok();
    assert!(
        r.stderr()
            .contains("train: epochs 1..2 on 12 samples (6 validation)"),
        "{}",
        r.stderr()
    );
    for f in [
        "config.json",
        "weights.safetensors",
        "normalizers.safetensors",
        "state.json",
        "history.parquet",
        "loss.png",
        "learning.png",
        "provenance.json",
    ] {
        assert!(w.path("model").join(f).exists(), "model/{f} written");
    }
    let hist = read_table(&Location::Path(w.path("model/history.parquet")), None).unwrap();
    assert_eq!(hist.num_rows(), 2);

    // the same directory again without --resume is refused; with it, training goes on
    w.run("train", &args).status(2).stderr_has("--resume");
    let mut more = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "model",
        "--epochs",
        "3",
        "--resume",
    ];
    more.extend_from_slice(FAST);
    w.run("train", &more).ok().stderr_has("epochs 3..3");
    assert_eq!(
        read_table(&Location::Path(w.path("model/history.parquet")), None)
            .unwrap()
            .num_rows(),
        3
    );

    let r = predict_test_split(&w, "model").ok();
    assert!(
        r.stderr().contains("2 rows → 6 predictions"),
        "{}",
        r.stderr()
    );
    let p = read_preds(&w, "preds.parquet");
    assert_eq!(p.len(), 6);
    for q in &p {
        assert_eq!(q.split, "test");
        assert!(q.grasp_id >= 4);
        assert_eq!(q.stress.len(), 12);
        assert_eq!(q.displacement.len(), 12);
        assert!(q.stress.iter().all(|s| *s >= 0.0 && s.is_finite()));
    }
    assert_eq!(
        p.iter().map(|q| q.substep).collect::<Vec<_>>(),
        vec![1, 2, 3, 1, 2, 3]
    );

    // stdout carries an Arrow IPC stream with the same predictions (bf16 changes values a little)
    let r = w
        .run(
            "predict",
            &[
                "--model-dir",
                "model",
                "-i",
                "graphs.parquet",
                "--split",
                "test",
                "--batch-size",
                "1",
                "-o",
                "-",
            ],
        )
        .ok();
    std::fs::write(w.path("preds.arrow"), &r.output.stdout).unwrap();
    let s = read_preds(&w, "preds.arrow");
    assert_eq!(s.len(), 6);
    for (a, b) in s.iter().zip(&p) {
        for (x, y) in a.stress.iter().zip(&b.stress) {
            assert!(
                (x - y).abs() <= 1e-3 * (1.0 + y.abs()),
                "batch size does not change predictions: {x} vs {y}"
            );
        }
    }

    // one worker thread or two: identical predictions
    let mut by_threads = Vec::new();
    for j in ["1", "2"] {
        let out = format!("preds-j{j}.parquet");
        w.run(
            "predict",
            &[
                "--model-dir",
                "model",
                "-i",
                "graphs.parquet",
                "-j",
                j,
                "--batch-size",
                "2",
                "-o",
                &out,
            ],
        )
        .ok();
        by_threads.push(read_preds(&w, &out));
    }
    assert_eq!(by_threads[0].len(), 18);
    assert_eq!(
        by_threads[0], by_threads[1],
        "-j 1 and -j 2 predict the same"
    );
}

#[test]
fn bad_inputs_exit_2_with_the_reason() {
    let w = Workdir::new();
    write_graphs(&w);
    // a table that is not `graphs`
    write_table(
        &Location::Path(w.path("preds.parquet")),
        &preds::to_batch(&[]),
    )
    .unwrap();
    w.run("train", &["-i", "preds.parquet", "--model-dir", "m"])
        .status(2)
        .stderr_has("missing column");
    // no model directory
    w.run(
        "predict",
        &[
            "--model-dir",
            "nowhere",
            "-i",
            "graphs.parquet",
            "-o",
            "p.parquet",
        ],
    )
    .status(2)
    .stderr_has("config.json");
    assert!(!w.path("p.parquet").exists());
    // an unknown config key
    std::fs::write(w.path("ablation.json"), r#"{"shared_blokcs": true}"#).unwrap();
    w.run(
        "train",
        &[
            "-i",
            "graphs.parquet",
            "--model-dir",
            "m",
            "--config",
            "ablation.json",
        ],
    )
    .status(2)
    .stderr_has("shared_blokcs");
    // a split with no training rows
    let rows: Vec<GraphRow> = (0..2).map(|k| row(k, "test")).collect();
    write_table(
        &Location::Path(w.path("all-test.parquet")),
        &graphs::to_batch(&rows),
    )
    .unwrap();
    w.run("train", &["-i", "all-test.parquet", "--model-dir", "m2"])
        .status(2)
        .stderr_has("no row has split_grasp = 'train'");
}

#[test]
fn train_objects_restricts_the_training_rows() {
    let w = Workdir::new();
    // two objects: grasps 0-1 of "lattice", 2-3 of "lattice-b" train; 4-5 test
    let rows: Vec<GraphRow> = (0..6)
        .map(|k| {
            let mut r = row(k, if k >= 4 { "test" } else { "train" });
            if (2..4).contains(&k) {
                r.object_id = "lattice-b".into();
            }
            r
        })
        .collect();
    write_table(
        &Location::Path(w.path("graphs.parquet")),
        &graphs::to_batch(&rows),
    )
    .unwrap();
    let mut args = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "model",
        "--epochs",
        "1",
        "--train-objects",
        "lattice-b",
    ];
    args.extend_from_slice(FAST);
    // 2 rows × 3 substeps of lattice-b instead of 4 × 3
    w.run("train", &args)
        .ok()
        .stderr_has("epochs 1..1 on 6 samples (6 validation)");
    let mut bad = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "model2",
        "--train-objects",
        "lattice-b,pear",
    ];
    bad.extend_from_slice(FAST);
    w.run("train", &bad)
        .status(2)
        .stderr_has("no row of 'pear' (from --train-objects)");
    assert!(!w.path("model2/config.json").exists());
}

#[test]
fn substeps_restricts_the_samples_to_those_load_steps() {
    let w = Workdir::new();
    // 4 train and 2 test rows of 3 substeps each
    write_graphs(&w);
    let run = |dir: &str, range: &str| {
        let mut args = vec![
            "-i",
            "graphs.parquet",
            "--model-dir",
            dir,
            "--epochs",
            "1",
            "--substeps",
            range,
        ];
        args.extend_from_slice(FAST);
        w.run("train", &args)
    };
    run("last", "3")
        .ok()
        .stderr_has("epochs 1..1 on 4 samples (2 validation)");
    run("late", "2..")
        .ok()
        .stderr_has("epochs 1..1 on 8 samples (4 validation)");
    run("none", "4..9")
        .status(2)
        .stderr_has("with at least one substep in --substeps");
    assert!(!w.path("none/config.json").exists());
    run("zero", "0..2")
        .status(2)
        .stderr_has("substeps are numbered from 1");
}

#[test]
fn the_cpu_preset_shares_a_ramps_substeps_and_predicts_every_substep() {
    let w = Workdir::new();
    // 4 train rows of 3 substeps: with 2 substeps per unit, units of 2 and 1 per row, 2 per step
    write_graphs(&w);
    let train = |dir: &str, threads: &str| {
        w.run(
            "train",
            &[
                "-i",
                "graphs.parquet",
                "--model-dir",
                dir,
                "--epochs",
                "2",
                "--preset",
                "cpu",
                "--substeps-per-graph",
                "2",
                "--batch-size",
                "2",
                "-j",
                threads,
            ],
        )
        .ok()
    };
    let r = train("model", "2");
    assert!(
        r.stderr()
            .contains("train: epochs 1..2 on 12 samples (6 validation)"),
        "{}",
        r.stderr()
    );
    let cfg = std::fs::read_to_string(w.path("model/config.json")).unwrap();
    assert!(
        cfg.contains("\"global_block\": true")
            && cfg.contains("\"decoder\"")
            && cfg.contains("\"grasp_descriptors\": true")
            && cfg.contains("\"rank_loss_weight\": 3.0"),
        "{cfg}"
    );
    predict_test_split(&w, "model").ok();
    let rows = read_preds(&w, "preds.parquet");
    assert_eq!(rows.len(), 6, "2 test rows × 3 substeps");
    assert!(
        rows.iter()
            .all(|p| p.stress.iter().all(|v| v.is_finite() && *v >= 0.0)
                && p.displacement.iter().flatten().all(|v| v.is_finite()))
    );
    // the substeps of a ramp differ only in the force, which reaches the outputs at the decoder
    let q = |p: &preds::PredRow| p.stress.iter().map(|&v| v as f64).sum::<f64>();
    let (a, b) = (&rows[0], &rows[2]);
    assert!(a.grasp_id == b.grasp_id && a.substep != b.substep);
    assert!(
        (q(a) - q(b)).abs() > 0.0,
        "one ramp's substeps get different fields"
    );
    // each step's pass split between two threads, or its halves one after the other on one
    // thread: the same model
    train("model-j1", "1");
    predict_test_split(&w, "model-j1").ok();
    assert_eq!(
        read_preds(&w, "preds.parquet"),
        rows,
        "-j 1 and -j 2 train the same model"
    );
    for flag in ["--substeps-per-graph", "--grasps-per-set"] {
        w.run(
            "train",
            &["-i", "graphs.parquet", "--model-dir", "zero", flag, "0"],
        )
        .status(2)
        .stderr_has(flag);
    }
}

/// Polls `model/state.json` until `ready` says yes of it (or `child` ends: then panics).
fn wait_for_state(
    w: &Workdir,
    child: &mut std::process::Child,
    ready: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let p = w.path("model").join("state.json");
    let t0 = std::time::Instant::now();
    loop {
        if let Some(v) = std::fs::read_to_string(&p)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            && ready(&v)
        {
            return v;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("train ended ({status}) before the state it was to be killed at");
        }
        assert!(t0.elapsed().as_secs() < 300, "no such state after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

#[test]
fn a_run_killed_mid_epoch_resumes_to_the_uninterrupted_model() {
    killed_mid_epoch_resumes(&[]);
}

#[test]
fn a_run_killed_mid_epoch_resumes_with_its_weight_average() {
    // the saved model is the average; a resumed run restores it from resume.safetensors
    let w = killed_mid_epoch_resumes(&["--weight-average", "0.9"]);
    // the same run without the average saves other weights
    let mut plain = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "plain",
        "--epochs",
        "3",
    ];
    plain.extend_from_slice(FAST);
    w.run("train", &plain).ok();
    let weights = |d: &str| std::fs::read(w.path(d).join("weights.safetensors")).unwrap();
    assert!(
        weights("plain") != weights("whole"),
        "the saved model is the average, not the last step's weights"
    );
    let mut bad = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "bad",
        "--weight-average",
        "1",
    ];
    bad.extend_from_slice(FAST);
    w.run("train", &bad)
        .status(2)
        .stderr_has("--weight-average");
    assert!(!w.path("bad/config.json").exists());
}

/// Trains 3 epochs uninterrupted and, with the same `options`, killed in the second epoch and
/// resumed: the two end with the same model files and history (the first in `whole`).
fn killed_mid_epoch_resumes(options: &[&'static str]) -> Workdir {
    let w = Workdir::new();
    // 24 rows of 3 substeps: 48 training samples, one step each (about a second an epoch)
    let rows: Vec<GraphRow> = (0..24)
        .map(|k| row(k % 40, if k % 3 == 2 { "test" } else { "train" }))
        .collect();
    write_table(
        &Location::Path(w.path("graphs.parquet")),
        &graphs::to_batch(&rows),
    )
    .unwrap();
    let args = |dir: &'static str, extra: &[&'static str]| {
        let mut a = vec!["-i", "graphs.parquet", "--model-dir", dir, "--epochs", "3"];
        a.extend_from_slice(FAST);
        a.extend_from_slice(options);
        a.extend_from_slice(extra);
        a
    };
    w.run("train", &args("whole", &[])).ok();

    // checkpoint after every step; SIGKILL once the second epoch is under way
    let killed = args("model", &["--checkpoint-every", "0"]);
    let mut child = w.spawn("train", &killed);
    let at = wait_for_state(&w, &mut child, |v| {
        v["epochs_done"] == 1 && v["epoch_steps"].as_u64().is_some_and(|s| s >= 5)
    });
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(
        !status.success(),
        "train was killed, not finished: {status}"
    );
    let left = serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(w.path("model/state.json")).unwrap(),
    )
    .unwrap();
    assert!(
        left["epochs_done"] == 1 || left["epochs_done"] == 2,
        "killed in epoch 2 or 3: {at} … {left}"
    );
    // what the kill left is a usable model (the last whole epoch's)
    predict_test_split(&w, "model").ok();

    let mut again = killed.clone();
    again.push("--resume");
    let r = w.run("train", &again).ok();
    if left["epoch_steps"].as_u64() > Some(0) {
        assert!(r.stderr().contains("resumed after step"), "{}", r.stderr());
    }
    for f in ["weights.safetensors", "normalizers.safetensors"] {
        assert!(
            std::fs::read(w.path("whole").join(f)).unwrap()
                == std::fs::read(w.path("model").join(f)).unwrap(),
            "{f}: the resumed run ends with other weights than the uninterrupted one"
        );
    }
    let hist = |d: &str| {
        read_table(&Location::Path(w.path(d).join("history.parquet")), None)
            .unwrap()
            .concat()
    };
    let (a, b) = (hist("whole"), hist("model"));
    assert_eq!(a.num_rows(), 3);
    assert_eq!(b.num_rows(), 3, "each epoch recorded once");
    for col in [
        "epoch",
        "steps",
        "lr",
        "train_loss",
        "val_loss",
        "val_tau_stress",
    ] {
        assert_eq!(
            a.column_by_name(col).unwrap().to_data(),
            b.column_by_name(col).unwrap().to_data(),
            "history column {col} differs"
        );
    }
    let stray: Vec<String> = std::fs::read_dir(w.path("model"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') && n.contains(".partial"))
        .collect();
    assert!(stray.is_empty(), "unfinished writes left behind: {stray:?}");
    w
}

#[test]
fn predict_killed_before_its_rename_or_on_a_full_disk_leaves_no_output() {
    let w = Workdir::new();
    write_graphs(&w);
    let mut args = vec![
        "-i",
        "graphs.parquet",
        "--model-dir",
        "model",
        "--epochs",
        "1",
    ];
    args.extend_from_slice(FAST);
    w.run("train", &args).ok();
    let predict = [
        "--model-dir",
        "model",
        "-i",
        "graphs.parquet",
        "--split",
        "test",
        "-o",
        "out/preds.parquet",
    ];
    std::fs::create_dir(w.path("out")).unwrap();

    // SIGKILL with every prediction in the temporary file, before the rename
    let mut cmd = std::process::Command::new(common::bin("predict"));
    cmd.args(predict).current_dir(w.dir.path());
    common::kill_at_rename_pause(cmd);
    let names = || common::names_in(&w.path("out"));
    let left = names();
    assert_eq!(left.len(), 1, "{left:?}");
    assert!(
        left[0].starts_with(".preds.parquet.") && left[0].ends_with(".partial"),
        "only the killed run's hidden temporary file: {left:?}"
    );
    // the next run writes the table and removes that file
    w.run("predict", &predict).ok();
    assert_eq!(names(), vec!["preds.parquet".to_string()]);
    assert_eq!(read_preds(&w, "out/preds.parquet").len(), 6);
    let size = std::fs::metadata(w.path("out/preds.parquet"))
        .unwrap()
        .len();
    assert!(
        size > 4096,
        "a table larger than the full disk below: {size} bytes"
    );

    // a full disk: a tmpfs of one 4 KiB page in a mount namespace of the test's own
    std::fs::remove_file(w.path("out/preds.parquet")).unwrap();
    let mut quiet = predict.to_vec();
    quiet.push("-q");
    common::expect_full_disk(w.dir.path(), 4, "predict", &quiet, "out/preds.parquet");
}
