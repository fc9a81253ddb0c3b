//! The sampler's grasps checked against the "Must show 1", with geometry computed here
//! independently of the sampler (brute-force point–triangle distances and winding numbers).

use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_grasp::contact::under_contact_face;
use defgrasp_grasp::gripper::{
    FIRST_CONTACT_SQUEEZE, PAD_INNER_OPEN, PAD_MESH_SPACING, Pose, finger_sign, inner_face_y,
    pad_surface_mesh, place_pad,
};
use defgrasp_grasp::{Rejection, SamplerConfig, sample_grasps, sample_objects};
use defgrasp_testkit::surfaces::{box_object, ellipsoid_object};
use nalgebra::{Matrix3, Point3, Vector3};

/// Distance from `p` to triangle `abc` (Ericson, Real-Time Collision Detection §5.1.5).
fn point_triangle_distance(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> f64 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (p - a).norm();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (p - b).norm();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return (p - (a + ab * (d1 / (d1 - d3)))).norm();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (p - c).norm();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return (p - (a + ac * (d2 / (d2 - d6)))).norm();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (p - (b + (c - b) * w)).norm();
    }
    let denom = 1.0 / (va + vb + vc);
    (p - (a + ab * (vb * denom) + ac * (vc * denom))).norm()
}

struct Solid {
    v: Vec<Point3<f64>>,
    f: Vec<[u32; 3]>,
}

impl Solid {
    fn of(o: &ObjectRow) -> Self {
        Solid {
            v: o.vertices.iter().map(|p| Point3::from(*p)).collect(),
            f: o.surface_faces.clone(),
        }
    }

    fn tri(&self, t: &[u32; 3]) -> [Point3<f64>; 3] {
        t.map(|i| self.v[i as usize])
    }

    fn distance(&self, p: &Point3<f64>) -> f64 {
        self.f
            .iter()
            .map(|t| {
                let [a, b, c] = self.tri(t);
                point_triangle_distance(p, &a, &b, &c)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Winding number by the solid angles of the triangles (Van Oosterom–Strackee).
    fn winding(&self, p: &Point3<f64>) -> f64 {
        let mut total = 0.0;
        for t in &self.f {
            let [a, b, c] = self.tri(t).map(|q| q - p);
            let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
            let num = a.dot(&b.cross(&c));
            let den = la * lb * lc + a.dot(&b) * lc + b.dot(&c) * la + c.dot(&a) * lb;
            total += 2.0 * num.atan2(den);
        }
        total / (4.0 * std::f64::consts::PI)
    }
}

fn ok_rows(rows: &[GraspRow]) -> Vec<&GraspRow> {
    rows.iter().filter(|r| r.status == "ok").collect()
}

fn objects() -> Vec<ObjectRow> {
    vec![
        box_object("box-40x30x20", [0.02, 0.015, 0.01], 0.003),
        ellipsoid_object("ellipsoid-r25x20x15", [0.025, 0.02, 0.015], 16),
    ]
}

#[test]
fn grasps_satisfy_the_geometric_contract() {
    let pad = pad_surface_mesh(PAD_MESH_SPACING);
    let mut cases: Vec<(ObjectRow, SamplerConfig)> = objects()
        .into_iter()
        .map(|o| (o, SamplerConfig::default()))
        .collect();
    // the original sampler's depth, nearer the fingertips
    cases.push((
        ellipsoid_object("ellipsoid-r35x30x25", [0.035, 0.03, 0.025], 16),
        SamplerConfig {
            grasp_depth: 0.1,
            ..SamplerConfig::default()
        },
    ));
    // a flat ellipsoid on which many open pads would touch the object
    cases.push((
        ellipsoid_object("ellipsoid-r45x40x18", [0.045, 0.04, 0.018], 14),
        SamplerConfig::default(),
    ));
    for (object, cfg) in cases {
        let res = sample_grasps(&object, &cfg, 7);
        if object.object_id == "ellipsoid-r45x40x18" {
            assert!(
                res.rejections.get(Rejection::FingerCollision) > 20,
                "{}",
                res.rejections.describe()
            );
        }
        let rows = ok_rows(&res.rows);
        assert_eq!(
            rows.len(),
            100,
            "{}: {:?}",
            object.object_id,
            res.rows.last().map(|r| &r.status)
        );
        assert_eq!(res.rows.len(), 100);
        let solid = Solid::of(&object);
        let surface: Vec<Point3<f64>> = solid.v.clone();
        for (k, g) in rows.iter().enumerate() {
            assert_eq!(g.grasp_id as usize, k);
            let pose = Pose::from_row_major(&g.pose);
            assert_eq!(&g.pose[12..], &[0.0, 0.0, 0.0, 1.0]);
            let r = pose.rotation;
            assert!(
                (r.transpose() * r - Matrix3::identity()).norm() < 1e-12,
                "not orthonormal"
            );
            assert!((r.determinant() - 1.0).abs() < 1e-12, "not a rotation");
            let (c1, c2) = (
                Point3::new(g.contacts[0], g.contacts[1], g.contacts[2]),
                Point3::new(g.contacts[3], g.contacts[4], g.contacts[5]),
            );
            // closing axis parallel to the contact-to-contact vector
            let d = (c2 - c1).normalize();
            assert!(d.cross(&pose.closing_axis()).norm() < 1e-9);
            // the grasp axis crosses the hand at (0, 0, depth)
            assert!(
                (pose.apply(&Point3::new(0.0, 0.0, cfg.grasp_depth))
                    - Point3::from((c1.coords + c2.coords) / 2.0))
                .norm()
                    < 1e-12
            );
            // both contacts on the surface
            for c in [c1, c2] {
                assert!(
                    solid.distance(&c) < 1e-9,
                    "contact {c:?} off the surface by {}",
                    solid.distance(&c)
                );
            }
            assert!((c2 - c1).norm() <= 0.08);
            // first contact: the nearest vertex under each face overlaps it by exactly 0.5 mm
            for f in 0..2 {
                let overlap = surface
                    .iter()
                    .map(|v| pose.inverse_apply(v))
                    .filter(under_contact_face)
                    .map(|p| finger_sign(f) * p.y - inner_face_y(g.finger_q[f]))
                    .fold(f64::NEG_INFINITY, f64::max);
                assert!(
                    (overlap - FIRST_CONTACT_SQUEEZE).abs() < 1e-12,
                    "finger {f}: overlap {overlap}"
                );
                assert!(g.finger_q[f] > FIRST_CONTACT_SQUEEZE && g.finger_q[f] <= 0.04);
            }
            let width =
                2.0 * PAD_INNER_OPEN - g.finger_q[0] - g.finger_q[1] + 2.0 * FIRST_CONTACT_SQUEEZE;
            assert!((g.width - width).abs() < 1e-15);
            // the pads touch vertices at least as far out as the contacts (up to the mesh's sagitta)
            assert!(
                g.width > (c2 - c1).norm() - 1e-3 && g.width < 2.0 * PAD_INNER_OPEN,
                "width {} vs contacts {}",
                g.width,
                (c2 - c1).norm()
            );
            // independent check on every 8th grasp: no pad mesh vertex of the open gripper is
            // inside the object or on its surface
            if k % 8 == 0 {
                for f in 0..2 {
                    for v in place_pad(&pad, &pose, f, 0.0) {
                        assert!(
                            solid.winding(&v).abs() < 1e-6,
                            "pad vertex inside the object"
                        );
                        assert!(solid.distance(&v) > 1e-6, "pad vertex on the object");
                    }
                }
            }
        }
    }
}

#[test]
fn same_seed_same_table_at_any_thread_count() {
    let cfg = SamplerConfig {
        count: 40,
        ..SamplerConfig::default()
    };
    let objs = objects();
    let run = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| sample_objects(&objs, &cfg, seed))
            .into_iter()
            .flat_map(|r| r.rows)
            .collect::<Vec<_>>()
    };
    let a = run(1, 5);
    let b = run(2, 5);
    assert_eq!(a.len(), 80);
    // bitwise equal (NaN-free rows, so PartialEq is exact)
    assert_eq!(a, b);
    assert_ne!(a, run(2, 6));
}

#[test]
fn an_object_wider_than_the_gripper_says_why() {
    let big = ellipsoid_object("sphere-r60", [0.06, 0.06, 0.06], 8);
    let cfg = SamplerConfig {
        count: 10,
        max_points: 200,
        ..SamplerConfig::default()
    };
    let res = sample_grasps(&big, &cfg, 0);
    assert_eq!(res.found, 0);
    assert_eq!(res.rows.len(), 1);
    assert!(
        res.rows[0].status.starts_with(
            "too_few: 0 of 10 grasps after 200 surface points; rejected: too_wide 200"
        ),
        "{}",
        res.rows[0].status
    );
    assert_eq!(res.rejections.get(Rejection::TooWide), 200);
    // a broken mesh is a status, not a crash
    let mut broken = big.clone();
    broken.surface_faces[3][1] = 99_999;
    let res = sample_grasps(&broken, &cfg, 0);
    assert!(
        res.rows[0]
            .status
            .starts_with("bad_mesh: surface face 3 refers to vertex 99999"),
        "{}",
        res.rows[0].status
    );
}

#[test]
fn friction_cone_tilts_the_axis_within_the_cone() {
    let object = box_object("box-40x30x20", [0.02, 0.015, 0.01], 0.003);
    let cfg = SamplerConfig {
        count: 40,
        friction_cone_deg: 15.0,
        ..SamplerConfig::default()
    };
    let res = sample_grasps(&object, &cfg, 1);
    let rows = ok_rows(&res.rows);
    assert_eq!(rows.len(), 40);
    let mut tilted = 0;
    for g in rows {
        let pose = Pose::from_row_major(&g.pose);
        let c1 = Vector3::new(g.contacts[0], g.contacts[1], g.contacts[2]);
        // the face normal at c1 is the box axis where |c1| is largest relative to the half extent
        let half = [0.02, 0.015, 0.01];
        let k = (0..3)
            .max_by(|&a, &b| (c1[a].abs() / half[a]).total_cmp(&(c1[b].abs() / half[b])))
            .unwrap();
        let mut inward = Vector3::zeros();
        inward[k] = -c1[k].signum();
        let angle = pose
            .closing_axis()
            .dot(&inward)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(angle <= 15.0 + 1e-9, "axis {angle}° from the normal");
        if angle > 1.0 {
            tilted += 1;
        }
    }
    assert!(tilted > 20);
}
