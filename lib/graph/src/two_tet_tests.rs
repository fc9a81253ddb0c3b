//! The hand-built fixture of the graph stage: a two-tet object and one square pad, checked
//! against what can be counted by hand or by brute force.

use std::collections::{BTreeSet, HashSet};

use defgrasp_core::schema::graphs::{NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE};
use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::sims::{SimRow, SimStatus};
use nalgebra::{Matrix3, Point3, Vector3};

use crate::splits::SplitCounts;
use crate::*;
use defgrasp_testkit::sims::ramp_sims;

/// Two tets sharing the face (1, 2, 3). Vertex 0 is flagged interior so that the flag's mapping
/// and the surface-only contact rule are both visible (the geometry alone would make every
/// vertex a surface vertex).
fn two_tets(id: &str, category: &str) -> ObjectRow {
    ObjectRow {
        object_id: id.into(),
        category: category.into(),
        params: "{}".into(),
        vertices: vec![
            [0.0, 0.0, 0.0],
            [0.01, 0.0, 0.0],
            [0.0, 0.01, 0.0],
            [0.0, 0.0, 0.01],
            [0.01, 0.01, 0.01],
        ],
        tets: vec![[0, 1, 2, 3], [1, 3, 2, 4]],
        surface_faces: vec![],
        is_surface: vec![false, true, true, true, true],
        volume: 1e-6 / 3.0,
        min_dihedral_deg: 45.0,
        max_dihedral_deg: 90.0,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: 0.01,
    }
}

/// A 3 × 3 vertex square, 4 mm spacing, in the plane x = 0.012 m, closing along −x.
fn square_pad() -> PlacedPad {
    let vertices = (0..3)
        .flat_map(|i| (0..3).map(move |j| Point3::new(0.012, 0.004 * i as f64, 0.004 * j as f64)))
        .collect();
    let mut triangles = Vec::new();
    for i in 0..2u32 {
        for j in 0..2u32 {
            let (a, b, c, d) = (
                3 * i + j,
                3 * (i + 1) + j,
                3 * (i + 1) + j + 1,
                3 * i + j + 1,
            );
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    PlacedPad {
        vertices,
        triangles,
        direction: -Vector3::x(),
    }
}

fn brute_contacts(g: &GraspGraph, eps: f64) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for i in 0..g.n_nodes() {
        for j in 0..g.n_nodes() {
            if g.node_type[i] == NODE_SURFACE
                && g.node_type[j] == NODE_GRIPPER
                && (g.positions[i] - g.positions[j]).norm() < eps
            {
                out.push([i as u32, j as u32]);
            }
        }
    }
    out
}

#[test]
fn node_types_positions_and_directions() {
    let og = ObjectGraph::new(&two_tets("t", "tet"), 0.005).unwrap();
    let g = og.with_pads(&[square_pad()], 0.005);
    assert_eq!(g.n_object, 5);
    assert_eq!(g.n_nodes(), 14);
    let mut expect = vec![
        NODE_INTERIOR,
        NODE_SURFACE,
        NODE_SURFACE,
        NODE_SURFACE,
        NODE_SURFACE,
    ];
    expect.extend([NODE_GRIPPER; 9]);
    assert_eq!(g.node_type, expect);
    assert_eq!(
        g.positions[4],
        Point3::new(0.01, 0.01, 0.01),
        "object vertices keep their order"
    );
    assert_eq!(
        g.positions[5 + 7],
        Point3::new(0.012, 0.008, 0.004),
        "pad vertices follow in their order"
    );
    assert!(g.direction[..5].iter().all(|d| *d == Vector3::zeros()));
    assert!(g.direction[5..].iter().all(|d| *d == -Vector3::x()));
}

#[test]
fn each_undirected_edge_once() {
    let g = ObjectGraph::new(&two_tets("t", "tet"), 0.005)
        .unwrap()
        .with_pads(&[square_pad()], 0.005);
    // by hand: 6 + 6 tet edges with the 3 of the shared face counted once; the 3 × 3 pad has
    // 6 + 6 grid edges and 4 diagonals
    let tet: Vec<[u32; 2]> = vec![
        [0, 1],
        [0, 2],
        [0, 3],
        [1, 2],
        [1, 3],
        [1, 4],
        [2, 3],
        [2, 4],
        [3, 4],
    ];
    assert_eq!(&g.mesh_edges[..9], &tet[..]);
    assert_eq!(g.mesh_edges.len(), 9 + 16);
    let set: HashSet<[u32; 2]> = g.mesh_edges.iter().copied().collect();
    assert_eq!(set.len(), g.mesh_edges.len(), "no edge twice");
    assert!(
        g.mesh_edges.iter().all(|e| e[0] < e[1]),
        "stored as i < j, so never both directions"
    );
    // the pad edges are exactly the triangle sides, shifted past the object nodes
    let mut pad: BTreeSet<[u32; 2]> = BTreeSet::new();
    for t in &square_pad().triangles {
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            pad.insert([a.min(b) + 5, a.max(b) + 5]);
        }
    }
    assert_eq!(
        g.mesh_edges[9..].iter().copied().collect::<BTreeSet<_>>(),
        pad
    );
    assert!(
        g.mesh_edges.iter().all(|e| (e[0] < 5) == (e[1] < 5)),
        "no mesh edge joins object and gripper"
    );
}

#[test]
fn contact_edges_are_exactly_the_pairs_within_eps() {
    let og = ObjectGraph::new(&two_tets("t", "tet"), 0.005).unwrap();
    for eps in [0.001, 0.0025, 0.005, 0.0101, 0.02, 0.05] {
        let g = og.with_pads(&[square_pad()], eps);
        assert_eq!(g.contact_edges, brute_contacts(&g, eps), "eps {eps}");
    }
    // at 5 mm by hand: vertex 1 (0.01, 0, 0) is 2 mm from pad vertex 0 and √(4 + 16) mm from
    // pad vertices 1 and 3; vertex 4 (0.01, 0.01, 0.01) is within 5 mm of pad vertex 8
    // (0.012, 0.008, 0.008): √(4 + 4 + 4) mm
    let g = og.with_pads(&[square_pad()], 0.005);
    assert_eq!(g.contact_edges, vec![[1, 5], [1, 6], [1, 8], [4, 13]]);
    // the interior vertex 0 is 12 mm from the pad: inside a 5 cm radius but never a contact
    let wide = og.with_pads(&[square_pad()], 0.05);
    assert!(wide.contact_edges.iter().all(|e| e[0] != 0));
    assert_eq!(wide.contact_edges.len(), 4 * 9);
}

fn grasp(object_id: &str, grasp_id: u32, status: &str) -> GraspRow {
    // hand +y along object +x, approach along object −z, pads centred near the object
    let r = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
    let pose = defgrasp_grasp::gripper::Pose {
        rotation: r,
        translation: Vector3::new(0.005, 0.005, 0.0904),
    };
    GraspRow {
        object_id: object_id.into(),
        grasp_id,
        pose: pose.to_row_major(),
        width: 0.01,
        finger_q: [0.0395, 0.0395],
        contacts: [0.01, 0.0, 0.0, 0.0, 0.0, 0.0],
        status: status.into(),
    }
}

fn infos(groups: &[SimGroup]) -> Vec<GroupInfo> {
    groups.iter().map(SimGroup::info).collect()
}

fn shuffled(mut v: Vec<SimRow>) -> Vec<SimRow> {
    // a fixed permutation that moves every row: reverse, then rotate
    v.reverse();
    v.rotate_left(2);
    v
}

#[test]
fn targets_are_copied_in_substep_order() {
    let obj = two_tets("t", "tet");
    let groups = group_sims(shuffled(ramp_sims("t", 3, 5e5, 5, 7))).unwrap();
    assert_eq!(groups.len(), 1);
    let gf = Graphify::new(
        vec![obj],
        vec![grasp("t", 3, "ok")],
        &infos(&groups),
        Config::default(),
    )
    .unwrap();
    let row = gf.row(groups[0].clone()).unwrap();
    assert_eq!(row.substep, (1..=7).collect::<Vec<u16>>());
    for (k, s) in row.substep.iter().enumerate() {
        assert_eq!(row.force[k], 15.0 * *s as f64 / 7.0);
        for v in 0..5 {
            assert_eq!(
                row.stress[k][v],
                1000.0 * *s as f32 + v as f32,
                "substep {s} vertex {v}"
            );
            assert_eq!(
                row.displacement[k][v],
                [*s as f32 * 1e-6, v as f32 * 1e-6, 3e-6]
            );
        }
    }
    assert_eq!(
        (
            row.grasp_id,
            row.youngs_modulus,
            row.poisson_ratio,
            row.n_object
        ),
        (3, 5e5, 0.3, 5)
    );
    assert_eq!(row.category, "tet");
    assert_eq!(row.pose, grasp("t", 3, "ok").pose);
    // the Franka pads follow the object nodes; the row's structure is the graph's
    let g = gf.graph("t", 3).unwrap();
    assert_eq!(row.node_type, g.node_type);
    assert_eq!(row.mesh_edges, g.mesh_edges);
    assert_eq!(row.contact_edges, g.contact_edges);
    assert_eq!(row.position.len(), 5 + 2 * gf.pad().vertices.len());
    // the table round-trips
    let back = defgrasp_core::schema::graphs::from_batch(&defgrasp_core::schema::graphs::to_batch(
        std::slice::from_ref(&row),
    ))
    .unwrap();
    assert_eq!(back, vec![row]);
}

#[test]
fn wrong_target_lengths_and_duplicate_substeps_are_errors() {
    let mut sims = ramp_sims("t", 0, 5e5, 5, 3);
    sims[1].stress.pop();
    let groups = group_sims(sims).unwrap();
    let gf = Graphify::new(
        vec![two_tets("t", "tet")],
        vec![grasp("t", 0, "ok")],
        &infos(&groups),
        Config::default(),
    )
    .unwrap();
    let e = gf.row(groups[0].clone()).unwrap_err();
    assert!(
        e.to_string()
            .contains("substep 2: column 'stress' has 4 values, the object has 5 vertices"),
        "{e}"
    );
    let mut sims = ramp_sims("t", 0, 5e5, 5, 3);
    sims[2].substep = 1;
    assert!(matches!(
        group_sims(sims),
        Err(GraphError::DuplicateSubstep { substep: 1, .. })
    ));
    let groups = group_sims(ramp_sims("u", 0, 5e5, 5, 3)).unwrap();
    let e = Graphify::new(
        vec![two_tets("t", "tet")],
        vec![grasp("t", 0, "ok")],
        &infos(&groups),
        Config::default(),
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "sims: object 'u' (grasp 0) has no row in objects"
    );
}

/// Objects in two categories, grasps 0..n, moduli 3; grasp 1 of every object slips at substep 2
/// under the stiffest modulus, and grasp 2 of object `a0` is not a usable grasp.
fn dataset(n_grasps: u32) -> (Vec<ObjectRow>, Vec<GraspRow>, Vec<SimRow>) {
    let ids: Vec<(String, &str)> = (0..6)
        .map(|i| (format!("a{i}"), "a"))
        .chain((0..2).map(|i| (format!("b{i}"), "b")))
        .collect();
    let objects = ids.iter().map(|(id, c)| two_tets(id, c)).collect();
    let mut grasps = Vec::new();
    let mut sims = Vec::new();
    for (id, _) in &ids {
        for g in 0..n_grasps {
            grasps.push(grasp(
                id,
                g,
                if id == "a0" && g == 2 {
                    "collision"
                } else {
                    "ok"
                },
            ));
            for e in [5e4, 5e5, 5e6] {
                let mut s = ramp_sims(id, g, e, 5, 4);
                if g == 1 && e == 5e6 {
                    s[1].status = SimStatus::Slip;
                }
                sims.extend(s);
            }
        }
    }
    (objects, grasps, sims)
}

#[test]
fn unstable_rows_are_excluded_with_their_reason() {
    let (objects, grasps, sims) = dataset(5);
    let groups = group_sims(sims).unwrap();
    assert_eq!(groups.len(), 8 * 5 * 3);
    let gf = Graphify::new(objects, grasps, &infos(&groups), Config::default()).unwrap();
    let mut reasons = std::collections::BTreeMap::<String, usize>::new();
    let mut kept = 0;
    for g in &groups {
        match gf.exclusion(&g.info()) {
            Some(r) => *reasons.entry(r).or_default() += 1,
            None => {
                assert!(g.sims.iter().all(|s| s.status == SimStatus::Ok));
                kept += 1;
            }
        }
    }
    assert_eq!(reasons.get("slip"), Some(&8));
    assert_eq!(reasons.get("grasp:collision"), Some(&3));
    assert_eq!(kept, 120 - 8 - 3);
}

#[test]
fn splits_are_disjoint_and_reproducible() {
    let (objects, grasps, sims) = dataset(10);
    let build = |sims: Vec<SimRow>, seed: u64| {
        let groups = group_sims(sims).unwrap();
        let cfg = Config {
            seed,
            ..Config::default()
        };
        let gf = Graphify::new(objects.clone(), grasps.clone(), &infos(&groups), cfg).unwrap();
        let rows: Vec<_> = groups
            .into_iter()
            .filter(|g| gf.exclusion(&g.info()).is_none())
            .map(|g| gf.row(g).unwrap())
            .collect();
        (gf.splits.clone(), rows)
    };
    let (splits, rows) = build(sims.clone(), 11);
    let (again, rows_again) = build(shuffled(sims.clone()), 11);
    assert_eq!(again, splits, "same seed, shuffled input: same splits");
    assert_eq!(rows_again, rows, "and the same rows in the same order");
    assert_ne!(
        build(sims.clone(), 12).0,
        splits,
        "another seed draws another split"
    );
    // disjoint at each level: a grasp, modulus or object is train in every row or test in every row
    let mut by_grasp = std::collections::HashMap::<(String, u32), BTreeSet<String>>::new();
    let mut by_e = std::collections::HashMap::<String, BTreeSet<String>>::new();
    let mut by_obj = std::collections::HashMap::<String, BTreeSet<String>>::new();
    let mut counts = SplitCounts::default();
    for r in &rows {
        by_grasp
            .entry((r.object_id.clone(), r.grasp_id))
            .or_default()
            .insert(r.split_grasp.clone());
        by_e.entry(format!("{:e}", r.youngs_modulus))
            .or_default()
            .insert(r.split_modulus.clone());
        by_obj
            .entry(r.object_id.clone())
            .or_default()
            .insert(r.split_object.clone());
        counts.add(&splits.of(&r.object_id, r.grasp_id, r.youngs_modulus));
    }
    for m in [
        by_grasp.values().collect::<Vec<_>>(),
        by_e.values().collect(),
        by_obj.values().collect(),
    ] {
        assert!(
            m.iter().all(|s| s.len() == 1),
            "an item in both train and test"
        );
    }
    // sizes: 2 of 10 grasps per object (a0 has 9 usable: round(1.8) = 2), 1 of 3 moduli,
    // 1 of 6 objects of category a and 1 of 2 of category b
    assert!(splits.test_grasps.values().all(|t| t.len() == 2) && splits.test_grasps.len() == 8);
    assert_eq!(splits.test_moduli.len(), 1);
    assert_eq!(
        splits
            .test_objects
            .iter()
            .filter(|o| o.starts_with('a'))
            .count(),
        1
    );
    assert_eq!(
        splits
            .test_objects
            .iter()
            .filter(|o| o.starts_with('b'))
            .count(),
        1
    );
    assert_eq!(counts.grasp[0] + counts.grasp[1], rows.len());
    assert!(counts.grasp[1] > 0 && counts.modulus[1] > 0 && counts.object[1] > 0);
    assert!(rows.iter().all(|r| {
        [&r.split_grasp, &r.split_modulus, &r.split_object]
            .iter()
            .all(|s| *s == "train" || *s == "test")
    }));
}

#[test]
fn test_objects_override_and_unknown_ids_are_errors() {
    let (objects, grasps, sims) = dataset(3);
    let groups = group_sims(sims).unwrap();
    let cfg = Config {
        test_objects: Some(vec!["b1".into()]),
        ..Config::default()
    };
    let gf = Graphify::new(objects.clone(), grasps.clone(), &infos(&groups), cfg).unwrap();
    assert_eq!(
        gf.splits.test_objects.iter().collect::<Vec<_>>(),
        vec!["b1"]
    );
    let cfg = Config {
        test_objects: Some(vec!["nope".into()]),
        ..Config::default()
    };
    let e = Graphify::new(objects, grasps, &infos(&groups), cfg).unwrap_err();
    assert_eq!(e.to_string(), "test object 'nope' is not in objects");
}

#[test]
fn the_key_pass_and_the_streamed_pass_agree_with_grouping_in_memory() {
    let (_, _, sims) = dataset(4);
    let sims = shuffled(sims);
    let groups = group_sims(sims.clone()).unwrap();
    let keys = sims.iter().map(|s| SimKey {
        object_id: s.object_id.clone(),
        grasp_id: s.grasp_id,
        youngs_modulus: s.youngs_modulus,
        poisson_ratio: s.poisson_ratio,
        substep: s.substep,
        status: s.status,
    });
    let planned = summarize(keys).unwrap();
    assert_eq!(planned, infos(&groups));
    assert!(
        planned
            .iter()
            .filter(|g| g.unstable == Some(SimStatus::Slip))
            .count()
            == 8
    );
    // stream rows interleaved across groups: every wanted group comes out whole, others never
    let wanted: Vec<GroupInfo> = planned
        .iter()
        .filter(|g| g.unstable.is_none())
        .cloned()
        .collect();
    let mut asm = Assembler::new(&wanted);
    let mut out: Vec<SimGroup> = sims.into_iter().filter_map(|r| asm.push(r)).collect();
    assert_eq!(asm.incomplete(), 0);
    out.sort_by(|a, b| {
        (&a.object_id, a.grasp_id, a.youngs_modulus.to_bits()).cmp(&(
            &b.object_id,
            b.grasp_id,
            b.youngs_modulus.to_bits(),
        ))
    });
    let expect: Vec<SimGroup> = groups
        .into_iter()
        .filter(|g| g.unstable_status().is_none())
        .collect();
    assert_eq!(out, expect);
}
