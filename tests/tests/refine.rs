//! End-to-end tests of `refine` (build the binary first: `cargo build --release -p refine`).
//! The model is the small golden model directory of the network crate's PyTorch reference
//! (`lib/nn/reference/fixtures/per_block_layernorm`): untrained, but a real model directory.

mod common;

use common::Workdir;
use defgrasp_core::io::{Location, read_table, write_table};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::objects;
use defgrasp_core::schema::refined::{self, REFINED_ID_OFFSET, RefinedRow};

fn model_dir() -> String {
    common::manifest_dir()
        .join("../lib/nn/reference/fixtures/per_block_layernorm")
        .display()
        .to_string()
}

/// Grasps approaching the cube from +z, the closing axis turned by `angles` (rad) about z, the
/// pads' contact-face centres at the cube's centre.
fn grasps(id: &str, angles: &[f64]) -> Vec<GraspRow> {
    let zc = 0.0584 + 0.054 / 2.0;
    angles
        .iter()
        .enumerate()
        .map(|(k, &a)| {
            let (c, s) = (a.cos(), a.sin());
            // R = diag(1, −1, −1) · Rz(a)
            let r = [[c, -s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]];
            let t = [-r[0][2] * zc, -r[1][2] * zc, -r[2][2] * zc];
            GraspRow {
                object_id: id.into(),
                grasp_id: k as u32,
                pose: [
                    r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1], r[2][0],
                    r[2][1], r[2][2], t[2], 0.0, 0.0, 0.0, 1.0,
                ],
                width: 0.036,
                finger_q: [0.027, 0.027],
                contacts: [0.0; 6],
                status: "ok".into(),
            }
        })
        .collect()
}

fn setup(w: &Workdir) {
    write_table(
        &Location::parse(w.path("objects.parquet").to_str().unwrap()),
        &objects::to_batch(&[defgrasp_testkit::lattice::cube_object("cube", 7, 0.006)]),
    )
    .unwrap();
    let angles: Vec<f64> = (0..8).map(|k| 0.15 * k as f64).collect();
    write_table(
        &Location::parse(w.path("grasps.parquet").to_str().unwrap()),
        &grasps::to_batch(&grasps("cube", &angles)),
    )
    .unwrap();
}

fn read_refined(w: &Workdir, name: &str) -> Vec<RefinedRow> {
    let t = read_table(
        &Location::parse(w.path(name).to_str().unwrap()),
        Some(&refined::spec()),
    )
    .unwrap();
    // a `refined` table is also a `grasps` table
    grasps::spec().check(&t.schema).unwrap();
    assert_eq!(
        t.metadata.get("defgrasp.stage").map(String::as_str),
        Some("refine")
    );
    t.rows(refined::from_batch).unwrap()
}

#[test]
fn help_lists_flags_with_units_and_examples() {
    let w = Workdir::new();
    let r = w.run("refine", &["--help"]).ok();
    for needle in [
        "--model-dir",
        "--objective",
        "--select",
        "--steps",
        "--maximize",
        "newtons",
        "Examples:",
    ] {
        assert!(
            r.stdout().contains(needle),
            "--help lacks {needle}:\n{}",
            r.stdout()
        );
    }
}

/// `refine` on the setup's tables: `select` refined 3 steps on the CPU towards low
/// mean deformation, into `out`.
fn three_steps_of<'a>(model: &'a str, select: &'a str, out: &'a str) -> Vec<&'a str> {
    vec![
        "--model-dir",
        model,
        "--objects",
        "objects.parquet",
        "--grasps",
        "grasps.parquet",
        "--objective",
        "mean-deformation",
        "--select",
        select,
        "--steps",
        "3",
        "--device",
        "cpu",
        "-o",
        out,
    ]
}

#[test]
fn refines_selected_groups_before_and_after_deterministically() {
    let w = Workdir::new();
    setup(&w);
    let model = model_dir();
    let args = |out: &'static str| -> Vec<String> {
        let mut a = three_steps_of(&model, "low:2,high:2,random:1", out);
        a.extend(["--seed", "5"]);
        a.iter().map(|s| s.to_string()).collect()
    };
    let a: Vec<String> = args("refined.parquet");
    let r = w
        .run("refine", &a.iter().map(String::as_str).collect::<Vec<_>>())
        .ok();
    assert!(r.stderr().contains("5 selected"), "{}", r.stderr());
    let rows = read_refined(&w, "refined.parquet");
    assert_eq!(rows.len(), 10);
    for pair in rows.chunks(2) {
        let (b, a) = (&pair[0], &pair[1]);
        assert_eq!((b.stage.as_str(), a.stage.as_str()), ("before", "after"));
        assert_eq!(b.grasp.grasp_id, b.source_grasp_id);
        assert_eq!(a.grasp.grasp_id, REFINED_ID_OFFSET + b.source_grasp_id);
        assert_eq!(a.q_history.len(), 4);
        assert_eq!(a.accepted.len(), 3);
        assert!(
            a.grasp.width > 0.0 && a.grasp.width <= 0.08,
            "{}",
            a.grasp.width
        );
        assert!(a.grasp.finger_q.iter().all(|q| (0.0..=0.04).contains(q)));
        // the pose's rotation stays orthonormal
        let p = &a.grasp.pose;
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| p[4 * k + i] * p[4 * k + j]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9);
            }
        }
        assert!(
            !a.refine_status.starts_with("invalid"),
            "{}",
            a.refine_status
        );
        match b.group.as_str() {
            "low" | "random" => assert!(a.q_pred_after <= a.q_pred_before && a.direction == "min"),
            "high" => assert!(a.q_pred_after >= a.q_pred_before && a.direction == "max"),
            g => panic!("group {g}"),
        }
    }
    // the low group holds the two lowest predicted Q, the high group the two highest
    let q = |g: &str| {
        rows.iter()
            .filter(|r| r.stage == "before" && r.group == g)
            .map(|r| r.q_pred_before)
            .collect::<Vec<_>>()
    };
    let (low, high, random) = (q("low"), q("high"), q("random"));
    assert!(
        low.iter()
            .all(|l| random.iter().chain(&high).all(|o| l <= o))
    );
    assert!(high.iter().all(|h| random.iter().all(|o| h >= o)));
    // seeded: the same run gives the same rows, with one worker thread or two
    for j in ["1", "2"] {
        let mut b: Vec<String> = args("again.parquet");
        b.extend(["-j".to_string(), j.to_string()]);
        w.run("refine", &b.iter().map(String::as_str).collect::<Vec<_>>())
            .ok();
        assert_eq!(read_refined(&w, "again.parquet"), rows, "-j {j}");
    }
}

#[test]
fn zero_steps_rank_and_select_only_and_bf16_ranks_alike() {
    let w = Workdir::new();
    setup(&w);
    let model = model_dir();
    let run = |steps: &str, bf16: bool, out: &str| -> (String, Vec<RefinedRow>) {
        let mut a = three_steps_of(&model, "low:2,high:2,random:1", out);
        let k = a.iter().position(|x| *x == "--steps").unwrap();
        a[k + 1] = steps;
        if bf16 {
            a.push("--bf16");
        }
        let r = w.run("refine", &a).ok();
        (r.stderr().to_string(), read_refined(&w, out))
    };
    let (log, ranked) = run("0", false, "ranked.parquet");
    assert!(log.contains("0 forward passes"), "{log}");
    let (log16, ranked16) = run("0", true, "ranked16.parquet");
    // a note on stderr where the CPU has no bfloat16 units (libtorch emulates them, slowly)
    if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
        let units = info
            .split_whitespace()
            .any(|f| f == "avx512_bf16" || f == "bf16");
        assert_eq!(log16.contains("no bfloat16 units"), !units, "{log16}");
        assert!(!log.contains("no bfloat16 units"), "{log}");
    }
    for rows in [&ranked, &ranked16] {
        assert_eq!(rows.len(), 10);
        for pair in rows.chunks(2) {
            let (b, a) = (&pair[0], &pair[1]);
            assert_eq!(a.refine_status, "unchanged");
            assert_eq!(a.grasp.pose, b.grasp.pose);
            assert_eq!(a.q_history, vec![b.q_pred_before]);
            assert_eq!(a.q_pred_after, a.q_pred_before);
            assert!(a.accepted.is_empty());
        }
    }
    // bfloat16 ranking: every grasp's predicted Q within a few percent of float32's
    let q_of = |rows: &[RefinedRow]| -> Vec<(u32, f64)> {
        rows.iter()
            .filter(|r| r.stage == "before")
            .map(|r| (r.source_grasp_id, r.q_pred_before))
            .collect()
    };
    let q32 = q_of(&ranked);
    let (mut compared, mut moved) = (0, 0);
    for (id, q16) in q_of(&ranked16) {
        if let Some((_, q)) = q32.iter().find(|(i, _)| *i == id) {
            assert!(
                (q16 - q).abs() <= 0.03 * q.abs(),
                "grasp {id}: {q16} vs {q}"
            );
            compared += 1;
            moved += usize::from(q16 != *q);
        }
    }
    assert!(compared >= 3, "the two rankings share grasps");
    assert!(moved > 0, "--bf16 ranks in bfloat16");
    // refined after a bfloat16 ranking: the same float32 refinement of every grasp both select,
    // from the float32 value of the start
    let (_, refined) = run("3", false, "refined.parquet");
    let (_, refined16) = run("3", true, "refined16.parquet");
    let mut same = 0;
    for pair in refined16.chunks(2) {
        let Some(other) = refined.chunks(2).find(|o| {
            o[0].source_grasp_id == pair[0].source_grasp_id && o[0].group == pair[0].group
        }) else {
            continue;
        };
        assert_eq!(pair[1].grasp, other[1].grasp);
        assert_eq!(pair[1].q_history, other[1].q_history);
        assert_eq!(pair[1].q_pred_after, other[1].q_pred_after);
        let (q16, q) = (pair[0].q_pred_before, other[0].q_pred_before);
        assert!((q16 - q).abs() <= 1e-4 * q.abs(), "{q16} vs {q}");
        assert_eq!(q16, pair[1].q_history[0]);
        same += 1;
    }
    assert!(same >= 3, "the two runs share selected grasps");
}

#[test]
fn svgd_moves_a_group_jointly_and_refusal_keeps_the_starts() {
    let w = Workdir::new();
    setup(&w);
    let model = model_dir();
    let run = |out: &str, extra: &[&str]| -> String {
        let mut a = three_steps_of(&model, "low:4", out);
        a.extend_from_slice(extra);
        w.run("refine", &a).ok().stderr().to_string()
    };
    let err = run(
        "svgd.parquet",
        &["--method", "svgd", "--min-gain", "0", "--plot", "pictures"],
    );
    assert!(err.contains("svgd, 3 steps"), "{err}");
    let png = std::fs::read(w.path("pictures/cube.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 1000);
    let rows = read_refined(&w, "svgd.parquet");
    assert_eq!(rows.len(), 8);
    for pair in rows.chunks(2) {
        let (b, a) = (&pair[0], &pair[1]);
        assert_eq!((b.method.as_str(), a.method.as_str()), ("svgd", "svgd"));
        assert_eq!(b.mode, a.mode);
        assert!(a.mode < 4);
        assert_eq!(a.q_history.len(), 4);
        assert!(
            !a.refine_status.starts_with("invalid"),
            "{}",
            a.refine_status
        );
        // a particle is returned only where its predicted Q improved
        if a.refine_status == "refined" {
            assert!(a.q_pred_after < a.q_pred_before);
            assert_ne!(a.grasp.pose, b.grasp.pose);
        } else {
            assert_eq!(a.grasp.pose, b.grasp.pose, "{}", a.refine_status);
        }
    }
    // the same at any thread count
    for j in ["1", "2"] {
        run(
            "again.parquet",
            &["--method", "svgd", "--min-gain", "0", "-j", j],
        );
        assert_eq!(read_refined(&w, "again.parquet"), rows, "-j {j}");
    }
    // Langevin dynamics on the same sets: its own method name, seeded noise (the same table at
    // any thread count, another with another seed), poses other than SVGD's
    let langevin = |out: &str, extra: &[&str]| {
        let mut a = vec!["--method", "langevin", "--min-gain", "0"];
        a.extend_from_slice(extra);
        run(out, &a);
        read_refined(&w, out)
    };
    let lv = langevin("langevin.parquet", &["-j", "1"]);
    assert_eq!(lv.len(), 8);
    assert!(lv.iter().all(|r| r.method == "langevin"));
    assert_eq!(langevin("langevin2.parquet", &["-j", "2"]), lv);
    assert_ne!(langevin("langevin3.parquet", &["--seed", "5"]), lv);
    assert!(
        lv.iter()
            .zip(&rows)
            .any(|(l, s)| l.grasp.pose != s.grasp.pose)
    );
    // a gain no refinement reaches: every start comes back, said to be refused
    run("strict.parquet", &["--min-gain", "10"]);
    let rows = read_refined(&w, "strict.parquet");
    for pair in rows.chunks(2) {
        let (b, a) = (&pair[0], &pair[1]);
        assert_eq!(a.method, "descend");
        assert_eq!(a.grasp.pose, b.grasp.pose);
        assert_eq!(a.q_pred_after, a.q_pred_before);
        assert!(
            a.refine_status.starts_with("refused") || a.refine_status == "unchanged",
            "{}",
            a.refine_status
        );
    }
}

#[test]
fn bad_inputs_exit_2_naming_the_problem() {
    let w = Workdir::new();
    setup(&w);
    let model = model_dir();
    let base = [
        "--objects",
        "objects.parquet",
        "--grasps",
        "grasps.parquet",
        "--objective",
        "max-stress",
        "--device",
        "cpu",
        "-o",
        "out.parquet",
    ];
    let mut a = vec!["--model-dir", "no-such-model"];
    a.extend(base);
    w.run("refine", &a).status(2).stderr_has("--model-dir");
    let mut a = vec!["--model-dir", model.as_str(), "--select", "middle:3"];
    a.extend(base);
    w.run("refine", &a).status(2).stderr_has("--select");
    let mut a = vec!["--model-dir", model.as_str(), "--min-gain", "some"];
    a.extend(base);
    w.run("refine", &a).status(2).stderr_has("--min-gain");
    let mut a = vec![
        "--model-dir",
        model.as_str(),
        "--method",
        "svgd",
        "--svgd-temperature",
        "0",
    ];
    a.extend(base);
    w.run("refine", &a).status(2).stderr_has("temperature");
    // a grasp of an object that is not in the objects table
    let mut g = grasps("cube", &[0.0]);
    g[0].object_id = "sphere".into();
    write_table(
        &Location::parse(w.path("grasps.parquet").to_str().unwrap()),
        &grasps::to_batch(&g),
    )
    .unwrap();
    let mut a = vec!["--model-dir", model.as_str()];
    a.extend(base);
    w.run("refine", &a).status(2).stderr_has("'sphere'");
    assert!(!w.path("out.parquet").exists(), "no output on bad input");
}
