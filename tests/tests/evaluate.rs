//! End-to-end tests of `evaluate` on small hand-made tables (build the binary first:
//! `cargo build --release -p evaluate`).

mod common;

use common::Workdir;
use defgrasp_core::io::{Location, read_rows, read_table, write_table};
use defgrasp_core::schema::metrics::{self, MetricRow};
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::schema::preds::{self, PredRow};
use defgrasp_core::schema::sims::{self, SimRow, SimStatus};

/// A cube of side `size` centred at the origin: one lattice cell, 8 vertices, 6 tets, 12
/// boundary triangles.
fn cube(id: &str, size: f64) -> ObjectRow {
    defgrasp_testkit::lattice::cube_object(id, 2, size)
}

/// Truth fields of one sample: grasp g's stress and deformation grow with the substep and with a
/// per-grasp factor, so grasps have a clear true ranking.
fn sim(obj: &str, g: u32, e: f64, s: u16) -> SimRow {
    let k = 1.0 + ((g * 7) % 5) as f32 + 0.1 * g as f32;
    let f = s as f32;
    SimRow {
        object_id: obj.into(),
        grasp_id: g,
        youngs_modulus: e,
        poisson_ratio: 0.3,
        substep: s,
        force: 0.3 * s as f64,
        stress: (0..8)
            .map(|v| 300.0 * k * f * (1.0 + v as f32 * 0.1))
            .collect(),
        displacement: (0..8)
            .map(|v| [1e-4 * k * f, 0.0, 1e-5 * v as f32])
            .collect(),
        finger_disp: [0.0; 2],
        finger_force: [0.15 * s as f64; 2],
        strain_energy: 1e-3,
        newton_iters: 3,
        status: SimStatus::Ok,
    }
}

fn pred_of(t: &SimRow, split: &str) -> PredRow {
    PredRow {
        object_id: t.object_id.clone(),
        grasp_id: t.grasp_id,
        youngs_modulus: t.youngs_modulus,
        substep: t.substep,
        split: split.into(),
        stress: t.stress.clone(),
        displacement: t.displacement.clone(),
    }
}

struct Data {
    objects: Vec<ObjectRow>,
    truth: Vec<SimRow>,
}

/// Three cubes; 6 grasps on a and b, 2 on c; two moduli; three substeps.
fn data() -> Data {
    let objects = vec![
        cube("cube-a", 0.04),
        cube("cube-b", 0.05),
        cube("cube-c", 0.06),
    ];
    let mut truth = Vec::new();
    for (obj, grasps) in [("cube-a", 6u32), ("cube-b", 6), ("cube-c", 2)] {
        for g in 0..grasps {
            for e in [1e5, 1e6] {
                for s in 1..=3u16 {
                    truth.push(sim(obj, g, e, s));
                }
            }
        }
    }
    Data { objects, truth }
}

fn write(w: &Workdir, d: &Data, preds: &[PredRow]) {
    write_table(
        &Location::Path(w.path("objects.parquet")),
        &objects::to_batch(&d.objects),
    )
    .unwrap();
    write_table(
        &Location::Path(w.path("sims.parquet")),
        &sims::to_batch(&d.truth),
    )
    .unwrap();
    write_table(
        &Location::Path(w.path("preds.parquet")),
        &preds::to_batch(preds),
    )
    .unwrap();
}

fn metric_rows(w: &Workdir, file: &str) -> Vec<MetricRow> {
    read_table(&Location::Path(w.path(file)), Some(&metrics::spec()))
        .unwrap()
        .rows(metrics::from_batch)
        .unwrap()
}

fn get<'a>(rows: &'a [MetricRow], split: &str, group: &str, metric: &str) -> &'a MetricRow {
    rows.iter()
        .find(|r| r.split == split && r.group == group && r.metric == metric)
        .unwrap_or_else(|| panic!("no metric {split}/{group}/{metric} in {} rows", rows.len()))
}

/// τ computed as scipy does it is 1 − 1 ulp for a perfect ranking.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12
}

const BASE: [&str; 6] = [
    "--preds",
    "preds.parquet",
    "--truth",
    "sims.parquet",
    "--objects",
    "objects.parquet",
];

#[test]
fn perfect_predictions_score_one_and_zero_with_tables_and_plots() {
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    write(&w, &d, &preds);
    let mut args = BASE.to_vec();
    args.extend([
        "-o",
        "metrics.parquet",
        "--markdown",
        "tables.md",
        "--plots",
        "plots",
        "--chamfer-samples",
        "2000",
        "-q",
    ]);
    w.run("evaluate", &args).ok();
    let rows = metric_rows(&w, "metrics.parquet");
    let all = |m: &str| get(&rows, "split_grasp", "all", m);
    assert_eq!(all("samples").n as usize, d.truth.len());
    assert!(
        close(all("kendall_tau_stress").value, 1.0),
        "kendall_tau_stress"
    );
    assert!(
        close(all("kendall_tau_deformation").value, 1.0),
        "kendall_tau_deformation"
    );
    // groups: (a, b) × 2 moduli × 3 substeps ranked; c's 6 groups have 2 grasps and are skipped
    assert_eq!(
        (all("kendall_groups").value, all("kendall_groups").n),
        (12.0, 18)
    );
    assert_eq!(all("kendall_groups_skipped").value, 6.0);
    assert_eq!(all("kendall_tau_stress").n, 12);
    assert!(
        close(all("kendall_tau_stress_pooled").value, 1.0),
        "kendall_tau_stress_pooled"
    );
    assert_eq!(
        all("kendall_tau_stress_pooled").n,
        28,
        "trajectories: (6 + 6 + 2) grasps × 2 moduli"
    );
    assert_eq!(all("mae_deformation_mm").value, 0.0);
    assert_eq!(all("mae_stress_kpa").value, 0.0);
    assert_eq!(all("planner_hit_rate_stress").value, 1.0);
    // at the grasp level every test object is a training object: d_C = 0
    assert_eq!(get(&rows, "split_grasp", "cube-a", "chamfer_mm").value, 0.0);
    assert!(get(&rows, "split_grasp", "cube-a", "chamfer_floor_mm").value > 0.0);
    assert_eq!(
        get(&rows, "split_grasp", "cube-c", "kendall_tau_stress").n,
        0
    );

    let md = std::fs::read_to_string(w.path("tables.md")).unwrap();
    assert!(
        md.contains("## Table I") && md.contains("## Table II"),
        "{md}"
    );
    assert!(
        md.contains("| unseen grasps, same object | `split_grasp` | 1.00 | 0.78 | 1.00 | 0.66 |"),
        "{md}"
    );
    assert!(
        md.contains("Kendall τ-b") && md.contains("2000 area-uniform"),
        "captions carry the definitions:\n{md}"
    );
    for f in [
        "split_grasp_q_stress.png",
        "split_grasp_q_deformation.png",
        "split_grasp_tau_per_object.png",
    ] {
        let b = std::fs::read(w.path("plots").join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(b.starts_with(b"\x89PNG"), "{f}");
    }
    // provenance in the output
    let t = read_table(&Location::Path(w.path("metrics.parquet")), None).unwrap();
    assert_eq!(
        t.metadata.get("defgrasp.stage").map(String::as_str),
        Some("evaluate")
    );
}

#[test]
fn levels_train_objects_and_imperfect_rankings() {
    let w = Workdir::new();
    let d = data();
    // object level: cube-a is the test object, b and c trained on. Swap two grasps' predictions
    // so τ drops below 1; add errors so MAE is positive.
    let mut preds = Vec::new();
    for t in &d.truth {
        let split = if t.object_id == "cube-a" {
            "test"
        } else {
            "train"
        };
        let mut p = pred_of(t, split);
        if t.object_id == "cube-a" {
            let swap = match t.grasp_id {
                0 => 1,
                1 => 0,
                g => g,
            };
            p = pred_of(&sim("cube-a", swap, t.youngs_modulus, t.substep), "test");
            p.grasp_id = t.grasp_id;
            p.stress.iter_mut().for_each(|s| *s += 1000.0);
        }
        preds.push(p);
    }
    write(&w, &d, &preds);
    let mut args = BASE.to_vec();
    args.extend([
        "--level",
        "object",
        "-o",
        "m.arrow",
        "--chamfer-samples",
        "3000",
        "--markdown",
        "t.md",
    ]);
    let run = w.run("evaluate", &args).ok();
    assert!(
        run.stderr().contains("split_object:"),
        "summary line: {}",
        run.stderr()
    );
    let rows = metric_rows(&w, "m.arrow");
    let all = |m: &str| get(&rows, "split_object", "all", m);
    assert_eq!(all("samples").n, 36, "only cube-a's test rows are scored");
    let tau = all("kendall_tau_stress").value;
    assert!(tau < 1.0 && tau > 0.0, "{tau}");
    // MAE by hand over the scored rows
    let scored: Vec<(&PredRow, &SimRow)> = preds
        .iter()
        .filter(|p| p.split == "test")
        .zip(d.truth.iter().filter(|t| t.object_id == "cube-a"))
        .collect();
    let want: f64 = scored
        .iter()
        .map(|(p, t)| {
            p.stress
                .iter()
                .zip(&t.stress)
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / 8.0
        })
        .sum::<f64>()
        / scored.len() as f64
        * 1e-3;
    let mae = all("mae_stress_kpa").value;
    assert!(
        (mae - want).abs() < 1e-9 * want && want > 1.0,
        "{mae} vs {want}"
    );
    // d_C: cube-a against cube-b and cube-c (the preds' train rows), cube-b is nearer
    let dc = get(&rows, "split_object", "cube-a", "chamfer_mm");
    assert_eq!(dc.n, 3000);
    // offset of two cube surfaces 10 mm apart in size: about 5 mm each way
    assert!(dc.value > 5.0 && dc.value < 15.0, "{}", dc.value);
    let md = std::fs::read_to_string(w.path("t.md")).unwrap();
    assert!(md.contains("| `cube-a` | `cube-b` |"), "{md}");
    assert!(
        md.contains("unseen objects, same category") && md.contains("0.48"),
        "{md}"
    );

    // explicit training objects override the preds' train rows
    let mut args = BASE.to_vec();
    args.extend([
        "--level",
        "object",
        "--train-objects",
        "cube-c",
        "-o",
        "m2.parquet",
        "--chamfer-samples",
        "3000",
        "-q",
    ]);
    w.run("evaluate", &args).ok();
    let rows2 = metric_rows(&w, "m2.parquet");
    assert!(get(&rows2, "split_object", "cube-a", "chamfer_mm").value > dc.value);

    // output to stdout as an Arrow IPC stream
    let mut args = BASE.to_vec();
    args.extend([
        "--level",
        "object",
        "--chamfer-samples",
        "0",
        "-o",
        "-",
        "-q",
    ]);
    let out = w.run("evaluate", &args).ok();
    std::fs::write(w.path("stdout.arrow"), &out.output.stdout).unwrap();
    let piped = metric_rows(&w, "stdout.arrow");
    assert_eq!(
        get(&piped, "split_object", "all", "kendall_tau_stress").value,
        tau
    );
    assert!(!piped.iter().any(|r| r.metric == "chamfer_mm"));
}

/// Writes bad predictions, expects exit 2 naming object and grasp, and no output.
fn expect_bad(preds: Vec<PredRow>, needles: &[&str]) {
    let w = Workdir::new();
    let d = data();
    write(&w, &d, &preds);
    let mut args = BASE.to_vec();
    args.extend([
        "-o",
        "metrics.parquet",
        "--markdown",
        "t.md",
        "--plots",
        "plots",
    ]);
    let mut run = w.run("evaluate", &args).status(2);
    for n in needles {
        run = run.stderr_has(n);
    }
    assert_eq!(
        run.stderr().trim().lines().count(),
        1,
        "one line: {}",
        run.stderr()
    );
    for f in ["metrics.parquet", "t.md", "plots"] {
        assert!(!w.path(f).exists(), "{f} written despite bad input");
    }
}

#[test]
fn bad_input_names_object_and_grasp_and_writes_nothing() {
    let d = data();
    let good: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();

    let mut missing = good.clone();
    missing[3].grasp_id = 99;
    expect_bad(
        missing,
        &["object 'cube-a' grasp 99", "no matching row in the truth"],
    );

    let mut short = good.clone();
    short[40].stress.pop();
    short[40].displacement.pop();
    let (o, g) = (short[40].object_id.clone(), short[40].grasp_id);
    expect_bad(
        short,
        &[&format!("object '{o}' grasp {g}"), "vertex counts differ"],
    );

    let mut nan = good.clone();
    nan[7].displacement[2][1] = f32::NAN;
    let (o, g) = (nan[7].object_id.clone(), nan[7].grasp_id);
    expect_bad(
        nan,
        &[
            &format!("object '{o}' grasp {g}"),
            "displacement at vertex 2 is NaN",
        ],
    );

    let mut unknown = good.clone();
    unknown[0].object_id = "sphere-z".into();
    expect_bad(
        unknown,
        &["object 'sphere-z' grasp 0", "not in the objects table"],
    );

    let mut dup = good;
    dup.push(dup[5].clone());
    expect_bad(dup, &["twice"]);
}

#[test]
fn truth_with_a_different_vertex_count_is_named() {
    let w = Workdir::new();
    let mut d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    d.truth[10].stress.push(1.0);
    d.truth[10].displacement.push([0.0; 3]);
    let (o, g) = (d.truth[10].object_id.clone(), d.truth[10].grasp_id);
    write(&w, &d, &preds);
    let mut args = BASE.to_vec();
    args.extend(["-o", "metrics.parquet"]);
    w.run("evaluate", &args)
        .status(2)
        .stderr_has(&format!("object '{o}' grasp {g}"))
        .stderr_has("vertex counts differ");
    assert!(!w.path("metrics.parquet").exists());
}

#[test]
fn help_states_the_definitions() {
    let w = Workdir::new();
    let out = w.run("evaluate", &["--help"]).ok().stdout();
    for needle in [
        "Kendall τ-b",
        "at least 3 grasps",
        "500 Pa",
        "centroid frames",
        "Examples:",
        "--chamfer-samples",
        "88 %",
    ] {
        assert!(out.contains(needle), "--help lacks {needle:?}:\n{out}");
    }
}

#[test]
fn several_levels_fill_one_table_i() {
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    write(&w, &d, &preds);
    std::fs::copy(w.path("preds.parquet"), w.path("preds2.parquet")).unwrap();
    let args = [
        "--preds",
        "preds.parquet",
        "--level",
        "grasp",
        "--preds",
        "preds2.parquet",
        "--level",
        "modulus",
        "--truth",
        "sims.parquet",
        "--objects",
        "objects.parquet",
        "-o",
        "m.parquet",
        "--markdown",
        "t.md",
        "--chamfer-samples",
        "500",
        "-q",
    ];
    w.run("evaluate", &args).ok();
    let rows = metric_rows(&w, "m.parquet");
    for level in ["split_grasp", "split_modulus"] {
        assert!(
            close(
                get(&rows, level, "all", "kendall_tau_deformation").value,
                1.0
            ),
            "{level}"
        );
    }
    let md = std::fs::read_to_string(w.path("t.md")).unwrap();
    assert!(
        md.contains("| unseen grasps, same object | `split_grasp` |")
            && md.contains("| unseen elastic moduli | `split_modulus` | 1.00 | 0.81 |"),
        "{md}"
    );

    // the same level twice is refused
    let mut twice = args.to_vec();
    twice[7] = "grasp";
    w.run("evaluate", &twice)
        .status(2)
        .stderr_has("level 'split_grasp' given twice");
    // no preds rows with the requested split
    let mut train = BASE.to_vec();
    train.extend(["--split", "train", "-o", "x.parquet"]);
    w.run("evaluate", &train)
        .status(2)
        .stderr_has("no preds rows with split 'train'")
        .stderr_has("test");
    assert!(!w.path("x.parquet").exists());
}

#[test]
fn seeded_and_schema_checked() {
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    write(&w, &d, &preds);
    let run = |out: &str, seed: &str| {
        let mut args = BASE.to_vec();
        args.extend([
            "--level",
            "object",
            "--train-objects",
            "cube-b,cube-c",
            "--chamfer-samples",
            "1000",
            "--seed",
            seed,
            "-q",
            "-o",
            out,
        ]);
        w.run("evaluate", &args).ok();
        metric_rows(&w, out)
    };
    let (a, b, c) = (
        run("a.parquet", "3"),
        run("b.parquet", "3"),
        run("c.parquet", "4"),
    );
    let bits = |rows: &[MetricRow]| {
        rows.iter()
            .map(|r| (r.group.clone(), r.metric.clone(), r.value.to_bits(), r.n))
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&a), bits(&b), "same seed, same metrics (NaN included)");
    let dc = |rows: &[MetricRow]| get(rows, "split_object", "cube-a", "chamfer_mm").value;
    assert_ne!(dc(&a), dc(&c), "the seed drives the surface samples");
    assert!((dc(&a) - dc(&c)).abs() < 0.2 * dc(&a));

    // a sims table given as preds: the missing column is named
    let mut args = BASE.to_vec();
    args[1] = "sims.parquet";
    args.extend(["-o", "x.parquet"]);
    w.run("evaluate", &args)
        .status(2)
        .stderr_has("sims.parquet")
        .stderr_has("missing column 'split'");
    let mut args = BASE.to_vec();
    args.extend(["--train-objects", "cube-z", "-o", "x.parquet"]);
    w.run("evaluate", &args)
        .status(2)
        .stderr_has("--train-objects: object 'cube-z'");
    assert!(!w.path("x.parquet").exists());
}

#[test]
fn training_sets_pair_with_preds_in_table_two() {
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d
        .truth
        .iter()
        .map(|t| {
            pred_of(
                t,
                if t.object_id == "cube-a" {
                    "test"
                } else {
                    "train"
                },
            )
        })
        .collect();
    write(&w, &d, &preds);
    std::fs::copy(w.path("preds.parquet"), w.path("preds2.parquet")).unwrap();
    let mut args = BASE.to_vec();
    args.extend([
        "--level",
        "group1",
        "--train-objects",
        "cube-b",
        "--preds",
        "preds2.parquet",
        "--level",
        "group2",
        "--train-objects",
        "cube-c",
        "--chamfer-samples",
        "2000",
        "--markdown",
        "t.md",
        "-q",
        "-o",
        "m.parquet",
    ]);
    w.run("evaluate", &args).ok();
    let rows = metric_rows(&w, "m.parquet");
    let dc = |level: &str| get(&rows, level, "cube-a", "chamfer_mm").value;
    // cube-b (5 cm) is nearer the 4 cm cube-a than cube-c (6 cm) is
    assert!(dc("group1") > 0.0 && dc("group1") < dc("group2"));
    let md = std::fs::read_to_string(w.path("t.md")).unwrap();
    assert!(md.contains("## Table II by training set"), "{md}");
    assert!(
        md.contains("| group1 | 1 |") && md.contains("| group2 | 1 |"),
        "{md}"
    );
    // three lists for two tables is refused
    args.splice(0..0, ["--train-objects", "cube-b"]);
    w.run("evaluate", &args)
        .status(2)
        .stderr_has("3 --train-objects lists for 2 --preds tables");
}

#[test]
fn the_width_baseline_and_the_residual_deformation_are_scored_beside_the_model() {
    use defgrasp_core::schema::grasps::{self, GraspRow};
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    write(&w, &d, &preds);
    // widths that order the grasps as their true Q does (k of `sim`), so the baseline ranks
    // them perfectly, and then in reverse
    let grasps_of = |sign: f64| -> Vec<GraspRow> {
        [("cube-a", 6u32), ("cube-b", 6), ("cube-c", 2)]
            .iter()
            .flat_map(|&(obj, n)| {
                (0..n).map(move |g| GraspRow {
                    object_id: obj.into(),
                    grasp_id: g,
                    pose: [0.0; 16],
                    width: sign * (1.0 + ((g * 7) % 5) as f64 + 0.1 * g as f64) * 0.01,
                    finger_q: [0.0; 2],
                    contacts: [0.0; 6],
                    status: "ok".into(),
                })
            })
            .collect()
    };
    for (name, sign, want) in [("up", 1.0, 1.0), ("down", -1.0, -1.0)] {
        let file = format!("grasps-{name}.parquet");
        write_table(
            &Location::Path(w.path(&file)),
            &grasps::to_batch(&grasps_of(sign)),
        )
        .unwrap();
        let out = format!("m-{name}.parquet");
        let mut args = BASE.to_vec();
        args.extend([
            "--grasps",
            &file,
            "-o",
            &out,
            "--markdown",
            "t.md",
            "--chamfer-samples",
            "0",
            "-q",
        ]);
        w.run("evaluate", &args).ok();
        let rows = metric_rows(&w, &out);
        let base = |m: &str| get(&rows, "split_grasp", "baseline_width", m).value;
        assert!(
            (base("kendall_tau_deformation") - want).abs() < 1e-9,
            "{name}"
        );
        assert!((base("kendall_tau_stress") - want).abs() < 1e-9, "{name}");
        // the model's own rows are unchanged by the baseline
        let model = get(&rows, "split_grasp", "all", "kendall_tau_deformation").value;
        assert!(close(model, 1.0));
        let md = std::fs::read_to_string(w.path("t.md")).unwrap();
        assert!(md.contains("↳ width baseline"), "{md}");
    }
    // Q_res of perfect predictions is the truth's (the same fields, the same fit): where it
    // ranks the grasps at all (`sim`'s fields differ between grasps only by a translation, which
    // the fit removes, up to rounding) it ranks them exactly
    let rows = metric_rows(&w, "m-up.parquet");
    for m in ["kendall_tau_residual", "kendall_tau_residual_pooled"] {
        let r = get(&rows, "split_grasp", "all", m);
        assert!(r.value.is_nan() || close(r.value, 1.0), "{m}: {r:?}");
    }
}

#[test]
fn planning_needs_its_inputs_and_names_a_bad_one() {
    let w = Workdir::new();
    let d = data();
    write(&w, &d, &[]);
    let base = [
        "planning",
        "--truth",
        "sims.parquet",
        "--refined",
        "missing-refined.parquet",
        "--refined-truth",
        "sims.parquet",
    ];
    w.run("evaluate", &base)
        .status(2)
        .stderr_has("missing-refined.parquet");
    let mut residual = base.to_vec();
    residual.extend(["--objective", "mean-residual-deformation"]);
    w.run("evaluate", &residual)
        .status(2)
        .stderr_has("needs --objects");
    let mut bogus = base.to_vec();
    bogus.extend(["--objective", "max-stress"]);
    w.run("evaluate", &bogus)
        .status(2)
        .stderr_has("mean-stress");
    let help = w.run("evaluate", &["planning", "--help"]).ok().stdout();
    assert!(
        help.contains("width") && help.contains("--refined-truth"),
        "{help}"
    );
}

#[test]
fn the_level_defaults_to_the_split_column_predict_recorded() {
    let w = Workdir::new();
    let d = data();
    let preds: Vec<PredRow> = d.truth.iter().map(|t| pred_of(t, "test")).collect();
    write(&w, &d, &preds);
    let meta = [(
        preds::META_SPLIT_COLUMN.to_string(),
        "split_modulus".to_string(),
    )]
    .into();
    write_table(
        &Location::Path(w.path("preds.parquet")),
        &defgrasp_core::io::with_metadata(preds::to_batch(&preds), meta),
    )
    .unwrap();
    let args = [
        "--preds",
        "preds.parquet",
        "--truth",
        "sims.parquet",
        "--objects",
        "objects.parquet",
        "--chamfer-samples",
        "0",
        "-q",
        "-o",
        "m.parquet",
    ];
    w.run("evaluate", &args).ok();
    let rows = metric_rows(&w, "m.parquet");
    assert!(
        rows.iter().all(|r| r.split == "split_modulus"),
        "{:?}",
        rows.iter()
            .map(|r| &r.split)
            .collect::<std::collections::BTreeSet<_>>()
    );
}

#[test]
fn evaluate_groups_rank_objects_by_chamfer_distance_to_the_test_objects() {
    let w = Workdir::new();
    // a 4 cm test cube; candidates at growing distance from it in shape
    let shapes: [(&str, &[&str]); 5] = [
        ("test", &["cuboid", "--size", "0.04,0.04,0.04"]),
        ("near", &["cuboid", "--size", "0.042,0.04,0.04"]),
        ("mid", &["cuboid", "--size", "0.05,0.04,0.04"]),
        ("far", &["cuboid", "--size", "0.08,0.04,0.04"]),
        ("farther", &["cuboid", "--size", "0.11,0.04,0.04"]),
    ];
    std::fs::create_dir(w.path("objects")).unwrap();
    for (id, args) in shapes {
        let mut a = vec!["shape"];
        a.extend_from_slice(args);
        let out = format!("objects/{id}.parquet");
        a.extend(["--target-vertices", "200", "-o", &out]);
        w.run("meshgen", &a).ok();
    }
    let ids: Vec<String> = read_rows(
        &Location::Path(w.path("objects")),
        &objects::spec(),
        objects::from_batch,
    )
    .unwrap()
    .iter()
    .map(|r| r.object_id.clone())
    .collect();
    let id = |size: &str| {
        ids.iter()
            .find(|i| i.contains(size))
            .unwrap_or_else(|| panic!("{size} in {ids:?}"))
            .clone()
    };
    let test = id("0.040x0.040x0.040");
    let out = w
        .run(
            "evaluate",
            &[
                "groups",
                "-i",
                "objects",
                "--test-objects",
                &test,
                "--groups",
                "2",
                "--size",
                "2",
                "--samples",
                "2000",
            ],
        )
        .ok()
        .stdout();
    let expect = format!(
        "group1 {},{}\ngroup2 {},{}\nall {},{},{},{}\n",
        id("0.042x"),
        id("0.050x"),
        id("0.080x"),
        id("0.110x"),
        id("0.042x"),
        id("0.050x"),
        id("0.080x"),
        id("0.110x")
    );
    assert_eq!(out, expect);
    // too few objects, an unknown test id: exit 2 with the reason, no file
    w.run(
        "evaluate",
        &[
            "groups",
            "-i",
            "objects",
            "--test-objects",
            &test,
            "--size",
            "5",
            "-o",
            "g.txt",
        ],
    )
    .status(2)
    .stderr_has("fewer than 3 group(s) of 5");
    w.run(
        "evaluate",
        &[
            "groups",
            "-i",
            "objects",
            "--test-objects",
            "pear",
            "-o",
            "g.txt",
        ],
    )
    .status(2)
    .stderr_has("no object 'pear'");
    assert!(!w.path("g.txt").exists());
}
