//! Validation against analytic answers (solver-design §A8): derivative checks of every energy,
//! rigid-motion invariance, the patch test, uniaxial compression (small and finite strain),
//! Hertz contact and its mesh convergence, stick versus slip, thread-count determinism.

use defgrasp_core::rng::{RngExt, stream};
use defgrasp_grasp::gripper::Pose;
use nalgebra::{Matrix3, Matrix3x2, Point3, Rotation3, Vector3};

use crate::contact::{
    Barrier, ClosureLimit, ContactParams, Friction, FrictionContact, Pad, PadShape, Work,
    tangent_basis,
};
use crate::elastic::Elastic;
use crate::energy::{Energy, finite_difference_check};
use crate::material::Snh;
use crate::mesh::FemMesh;
use crate::sim::{
    Gripper, SimParams, Status, StepOutput, first_contact, open_pads, run_ramp, simulate_grasp,
    stress_field,
};
use crate::solver::{Scene, Settings, State, pad_weights};
use crate::system::LinearSystem;
use defgrasp_testkit::lattice::{ball_object, ball_quarter_object, box_object};

fn seq() {
    faer::set_global_parallelism(faer::Par::Seq);
}

fn random_x(mesh: &FemMesh, scale: f64, s: f64, seed: u64) -> Vec<f64> {
    let mut rng = stream(seed, "fd");
    let mut x: Vec<f64> = (0..3 * mesh.n_vertices())
        .map(|_| scale * (rng.random::<f64>() - 0.5))
        .collect();
    x.push(s);
    x
}

fn assert_fd(e: &dyn Energy, x: &[f64], h: f64, what: &str) {
    let r = finite_difference_check(e, x, h);
    assert!(
        r.gradient_norm > 0.0,
        "{what}: zero gradient, test is vacuous"
    );
    assert!(
        r.gradient <= 1e-6,
        "{what}: gradient rel. error {:e}",
        r.gradient
    );
    assert!(
        r.hessian <= 1e-4,
        "{what}: Hessian rel. error {:e}",
        r.hessian
    );
}

#[test]
fn fd_elastic() {
    let mesh = FemMesh::new(&box_object("box", [0.02, 0.03, 0.025], [3, 2, 2])).unwrap();
    let el = Elastic {
        mesh: &mesh,
        material: Snh::from_youngs(1e5, 0.3),
    };
    // moderate and large (partly inverted) deformations
    for (scale, seed) in [(2e-3, 1), (2e-2, 2)] {
        let x = random_x(&mesh, scale, 0.0, seed);
        assert_fd(&el, &x, 1e-6 * 0.03, "elastic");
    }
}

fn contact_setup(mesh: &FemMesh) -> Vec<Pad> {
    // a plate under the bottom face and a rounded box touching the top face by an edge fillet
    let plane = Pad {
        shape: PadShape::Plane {
            point: Point3::new(0.0, -0.0105, 0.0),
            normal: Vector3::y(),
        },
        dir: Vector3::y(),
        q0: 0.0,
    };
    let rb = defgrasp_grasp::gripper::RoundedBox {
        // lowest fillet edge 0.3 mm beside the surface vertex at x = 1/3 cm, 0.5 mm above it
        center: Point3::new(
            0.00333 + 0.0003 + 0.001979,
            0.01 + 0.003753 + 0.002 + 0.0003 + 0.0005,
            0.0,
        ),
        axes: Rotation3::from_euler_angles(0.0, 0.0, 0.3).into_inner(),
        half: Vector3::new(0.003, 0.003, 0.02),
        radius: 0.002,
    };
    let _ = mesh;
    vec![
        plane,
        Pad {
            shape: PadShape::Rounded(rb),
            dir: -Vector3::y(),
            q0: 0.0001,
        },
    ]
}

#[test]
fn fd_barrier_flat_and_fillet() {
    let mesh = FemMesh::new(&box_object("box", [0.02, 0.02, 0.02], [4, 4, 4])).unwrap();
    let pads = contact_setup(&mesh);
    let dhat = 1e-3;
    let w: Vec<Vec<f64>> = pads.iter().map(|_| mesh.surface_area.clone()).collect();
    let b = Barrier {
        mesh: &mesh,
        pads: &pads,
        weights: &w,
        kappa: 1e5,
        dhat,
    };
    let x = random_x(&mesh, 2e-4, 0.0002, 3);
    let mut active_fillet = 0;
    for &i in &mesh.surface {
        let g = pads[1].gap(&mesh.position(&x, i), x[x.len() - 1]);
        assert!(g.d > 0.0);
        if g.d < dhat && g.hess.is_some() {
            active_fillet += 1;
        }
    }
    assert!(active_fillet > 0, "fillet contact not exercised");
    assert!(b.value(&x) > 0.0);
    assert_fd(&b, &x, 1e-8, "barrier");
}

/// The cheap bound that lets the barrier skip far pairs never exceeds the signed distance, and
/// equals it inside the core box, on the flat faces' normal lines and on planes.
#[test]
fn pad_distance_lower_bound_never_exceeds_the_distance() {
    let mesh = FemMesh::new(&box_object("box", [0.02, 0.02, 0.02], [2, 2, 2])).unwrap();
    let pads = contact_setup(&mesh);
    let PadShape::Rounded(rb) = pads[1].shape else {
        unreachable!()
    };
    let mut rng = stream(7, "pad-bound");
    let (mut tight, mut loose) = (0, 0);
    for _ in 0..20_000 {
        let p = rb.center + Vector3::from_fn(|_, _| rng.random_range(-0.012..0.012));
        for (f, pad) in pads.iter().enumerate() {
            let (lb, d) = (pad.shape.sdf_lower_bound(&p), pad.shape.sdf(&p).d);
            assert!(lb <= d + 1e-15, "bound {lb} above distance {d} at {p:?}");
            if f == 0 {
                assert!((d - lb).abs() <= 1e-15, "plane: bound {lb}, distance {d}");
            } else if (d - lb).abs() <= 1e-15 {
                tight += 1;
            } else {
                loose += 1;
            }
        }
    }
    // the rounded box: exact inside the core box and in its face regions, not at edges and corners
    assert!(tight > 1000 && loose > 1000, "tight {tight}, loose {loose}");
}

/// A friction contact of vertex `i` with pad 0, anchored at its rest position.
fn anchored(mesh: &FemMesh, i: usize, lambda: f64, tangent: Matrix3x2<f64>) -> FrictionContact {
    FrictionContact {
        vertex: i,
        pad: 0,
        lambda,
        tangent,
        anchor: mesh.rest[i],
        anchor_s: 0.0,
    }
}

/// A 2 cm cube and a flat pad 0.5 mm below it, closing along +y.
fn cube_on_plate() -> (FemMesh, Vec<Pad>) {
    let mesh = FemMesh::new(&box_object("box", [0.02, 0.02, 0.02], [3, 3, 3])).unwrap();
    let pads = vec![Pad {
        shape: PadShape::Plane {
            point: Point3::new(0.0, -0.0105, 0.0),
            normal: Vector3::y(),
        },
        dir: Vector3::y(),
        q0: 0.0,
    }];
    (mesh, pads)
}

#[test]
fn fd_friction_static_and_sliding() {
    let (mesh, pads) = cube_on_plate();
    let eps = 1e-6;
    let mut rng = stream(4, "fric");
    let contacts: Vec<FrictionContact> = mesh
        .surface
        .iter()
        .filter(|&&i| mesh.rest[i].y < -0.0099)
        .map(|&i| {
            let t = tangent_basis(&Vector3::new(0.1, 1.0, 0.05).normalize());
            anchored(&mesh, i, 0.1 + rng.random::<f64>(), t)
        })
        .collect();
    let fr = Friction {
        mesh: &mesh,
        pads: &pads,
        contacts: &contacts,
        mu: 0.5,
        eps_u: eps,
    };
    // static zone (slips ≪ ε_u) and sliding zone (slips ≫ ε_u)
    assert_fd(
        &fr,
        &random_x(&mesh, 1e-6, 2e-7, 5),
        1e-10,
        "friction static",
    );
    assert_fd(
        &fr,
        &random_x(&mesh, 1e-4, 3e-5, 6),
        1e-9,
        "friction sliding",
    );
}

/// A step that pulls a sliding contact back past its anchor is caught by
/// [`Friction::reversals`] (and only such a contact: not one that keeps sliding, nor one in
/// the static zone, whose curvature is already at least μλ/ε_u), and the added curvature makes
/// the contact's quadratic model an upper bound of its friction along the step, where the
/// exact Hessian's model falls below it.
#[test]
fn friction_reversals_majorise_the_contacts_a_step_pulls_back() {
    let (mesh, pads) = cube_on_plate();
    let eps = 1e-6;
    let t = tangent_basis(&Vector3::y());
    let bottom: Vec<usize> = mesh
        .surface
        .iter()
        .copied()
        .filter(|&i| mesh.rest[i].y < -0.0099)
        .take(3)
        .collect();
    let contacts: Vec<FrictionContact> =
        bottom.iter().map(|&i| anchored(&mesh, i, 0.2, t)).collect();
    let fr = Friction {
        mesh: &mesh,
        pads: &pads,
        contacts: &contacts,
        mu: 0.5,
        eps_u: eps,
    };
    let n = 3 * mesh.n_vertices();
    let (mut x, mut p) = (vec![0.0; n + 1], vec![0.0; n + 1]);
    let along = t.column(0).into_owned();
    // sliding, pulled back past the anchor; sliding, pushed on; static, pulled back
    for (&i, (slip, step)) in bottom.iter().zip([(5.0, -15.0), (5.0, 3.0), (0.2, -1.0)]) {
        for a in 0..3 {
            x[3 * i + a] = slip * eps * along[a];
            p[3 * i + a] = step * eps * along[a];
        }
    }
    let rev = fr.reversals(&x, &p);
    assert_eq!(rev.len(), 1, "{rev:?}");
    let r = &rev[0];
    assert_eq!(r.vertex, bottom[0]);
    assert!((r.v - along).norm() < 1e-12 && r.ws.abs() < 1e-12);
    assert!((r.c - 0.5 * 0.2 / (5.0 * eps)).abs() < 1e-9 * r.c);
    // the reversed contact's friction along the step and its models, exact Hessian and with
    // the addition
    let fr = Friction {
        contacts: &contacts[..1],
        ..fr
    };
    let e0 = fr.value(&x);
    let mut g = vec![0.0; n + 1];
    fr.gradient(&x, &mut g);
    let mut h = crate::energy::DenseSink::new(n + 1);
    fr.hessian(&x, false, &mut h);
    let pv = nalgebra::DVector::from_vec(p.clone());
    let gp: f64 = g.iter().zip(&p).map(|(a, b)| a * b).sum();
    let php = pv.dot(&(&h.0 * &pv));
    let wp = r.v.dot(&Vector3::new(
        p[3 * r.vertex],
        p[3 * r.vertex + 1],
        p[3 * r.vertex + 2],
    ));
    for k in 1..=10 {
        let alpha = k as f64 / 10.0;
        let xa: Vec<f64> = x.iter().zip(&p).map(|(a, b)| a + alpha * b).collect();
        let e = fr.value(&xa);
        let exact = e0 + alpha * gp + 0.5 * alpha * alpha * php;
        let majorised = exact + 0.5 * alpha * alpha * r.c * wp * wp;
        assert!(majorised >= e - 1e-15, "α = {alpha}: {majorised:e} < {e:e}");
        if k == 10 {
            assert!(
                exact < e - 1e-9,
                "the exact model is not below: {exact:e} vs {e:e}"
            );
        }
    }
}

#[test]
fn fd_closure_limit_and_work() {
    let mesh = FemMesh::new(&box_object("box", [0.01; 3], [2, 2, 2])).unwrap();
    let lim = ClosureLimit {
        s_max: 0.01,
        kappa: 1e4,
        dhat: 1e-3,
    };
    assert_fd(
        &lim,
        &random_x(&mesh, 0.0, 0.0095, 7),
        1e-8,
        "closure limit",
    );
    let ext: Vec<f64> = (0..3 * mesh.n_vertices()).map(|k| k as f64 * 0.1).collect();
    let w = Work {
        force: 3.0,
        external: Some(&ext),
    };
    let r = finite_difference_check(&w, &random_x(&mesh, 1e-3, 0.001, 8), 1e-6);
    assert!(r.gradient <= 1e-9 && r.hessian == 0.0 || r.hessian.is_nan() || r.hessian <= 1e-9);
}

#[test]
fn rigid_motion_gives_zero_energy_force_and_stress() {
    let obj = ball_object(0.03, 5, 0.0);
    let mesh = FemMesh::new(&obj).unwrap();
    let e = 1e6;
    let mat = Snh::from_youngs(e, 0.3);
    let el = Elastic {
        mesh: &mesh,
        material: mat,
    };
    let rot = Rotation3::from_euler_angles(0.7, -1.2, 2.5);
    let t = Vector3::new(0.01, -0.03, 0.02);
    let mut x: Vec<f64> = mesh
        .rest
        .iter()
        .flat_map(|p| {
            let q = rot * p + t;
            (q - p).as_slice().to_vec()
        })
        .collect();
    x.push(0.0);
    let scale = e * mesh.total_volume();
    assert!(
        el.value(&x).abs() <= 1e-10 * scale,
        "energy {}",
        el.value(&x)
    );
    let mut g = vec![0.0; x.len()];
    el.gradient(&x, &mut g);
    let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        gmax <= 1e-10 * e * mesh.h_mean * mesh.h_mean,
        "force {gmax}"
    );
    let (vm, energy, _) = stress_field(&mesh, &mat, &x[..x.len() - 1]);
    assert!(vm.iter().all(|&s| s <= 1e-10 * e) && energy.abs() <= 1e-10 * scale);
}

#[test]
fn patch_test_affine_field_is_reproduced() {
    seq();
    let mut obj = box_object("box", [0.03, 0.03, 0.03], [5, 5, 5]);
    let mut rng = stream(9, "patch");
    for (v, surf) in obj.vertices.iter_mut().zip(&obj.is_surface) {
        if !surf {
            for c in v.iter_mut() {
                *c += 0.002 * (rng.random::<f64>() - 0.5);
            }
        }
    }
    let mesh = FemMesh::new(&obj).unwrap();
    for nu in [0.3, 0.45] {
        let fbar = Matrix3::new(1.02, 0.01, -0.005, 0.003, 0.97, 0.008, -0.01, 0.004, 1.01);
        let mut fixed = vec![false; 3 * mesh.n_vertices()];
        let mut state = State::new(&mesh, 0.0);
        for (i, &surf) in obj.is_surface.iter().enumerate() {
            if surf {
                let u = (fbar - Matrix3::identity()) * mesh.rest[i].coords;
                for a in 0..3 {
                    fixed[3 * i + a] = true;
                    state.x[3 * i + a] = u[a];
                }
            }
        }
        let system = LinearSystem::new(&mesh, &fixed);
        let scene = Scene {
            mesh: &mesh,
            system: &system,
            material: Snh::from_youngs(1e5, nu),
            pads: vec![],
            weights: vec![],
            contact: ContactParams {
                kappa: 0.0,
                dhat: 1e-3,
                mu: 0.0,
                eps_u: 1e-6,
            },
            s_max: f64::INFINITY,
            external: None,
            settings: Settings {
                tol_force: 1e-12,
                tol_disp: 1e-14,
                ..Settings::new(1.0, mesh.h_mean)
            },
            reuse: Default::default(),
        };
        scene.newton(&mut state, 0.0, 0.0, &[], &|_| false).unwrap();
        let l = 0.03;
        for i in 0..mesh.n_vertices() {
            let u = (fbar - Matrix3::identity()) * mesh.rest[i].coords;
            let got = Vector3::new(state.x[3 * i], state.x[3 * i + 1], state.x[3 * i + 2]);
            assert!(
                (got - u).norm() <= 1e-9 * l,
                "node {i}: {:e}",
                (got - u).norm()
            );
        }
        let sigma0 = scene.material.cauchy(&fbar);
        for e in 0..mesh.tets.len() {
            let s = scene
                .material
                .cauchy(&mesh.deformation_gradient(&state.x, e));
            assert!((s - sigma0).norm() <= 1e-8 * sigma0.norm());
        }
    }
}

/// The 3-2-1 supports of §A4 for a grasp along y: A (nearest the centroid): x, z;
/// B (on the axis, ≥ 0.3 extent from A): x, z; C (off-axis at A's level along x): z.
fn supports_321(mesh: &FemMesh) -> (Vec<bool>, [usize; 3]) {
    let near = |p: Point3<f64>| {
        (0..mesh.n_vertices())
            .min_by(|&a, &b| {
                (mesh.rest[a] - p)
                    .norm()
                    .partial_cmp(&(mesh.rest[b] - p).norm())
                    .unwrap()
            })
            .unwrap()
    };
    let ext = mesh.bbox_diag / 3f64.sqrt();
    let a = near(Point3::origin());
    let b = near(Point3::new(0.0, 0.35 * ext, 0.0));
    let c = near(Point3::new(0.35 * ext, 0.0, 0.0));
    let mut fixed = vec![false; 3 * mesh.n_vertices()];
    for (v, comps) in [(a, &[0usize, 2][..]), (b, &[0, 2][..]), (c, &[2][..])] {
        for &k in comps {
            fixed[3 * v + k] = true;
        }
    }
    (fixed, [a, b, c])
}

struct PlateRun {
    steps: Vec<StepOutput>,
    max_reaction: f64,
    pads: Vec<Pad>,
}

/// Frictionless plates along y with 3-2-1 supports, ramped to `max_force` (total) in `n` steps.
fn plates(mesh: &FemMesh, e: f64, nu: f64, max_force: f64, n: usize, dhat: f64) -> PlateRun {
    let (fixed, _) = supports_321(mesh);
    // tight enough that the support reactions measure the load balance, not the tolerance
    plates_with(mesh, fixed, e, nu, max_force, n, dhat, 1e-9)
}

/// [`plates`] with the given fixed DOFs and force tolerance (relative to `max_force`).
#[allow(clippy::too_many_arguments)]
fn plates_with(
    mesh: &FemMesh,
    fixed: Vec<bool>,
    e: f64,
    nu: f64,
    max_force: f64,
    n: usize,
    dhat: f64,
    tol: f64,
) -> PlateRun {
    seq();
    let system = LinearSystem::new(mesh, &fixed);
    let mut pads = open_pads(&Pose::identity(), Gripper::Plates);
    first_contact(mesh, &mut pads, 0.9 * dhat, Gripper::Plates).unwrap();
    let scene = Scene {
        mesh,
        system: &system,
        material: Snh::from_youngs(e, nu),
        weights: pad_weights(mesh, &pads),
        pads,
        contact: ContactParams {
            kappa: e,
            dhat,
            mu: 0.0,
            eps_u: 1e-6,
        },
        s_max: f64::INFINITY,
        external: None,
        settings: Settings {
            tol_force: tol * max_force,
            ..Settings::new(max_force, mesh.h_mean)
        },
        reuse: Default::default(),
    };
    let mut state = State::new(mesh, e);
    let loads: Vec<(f64, f64)> = (1..=n)
        .map(|k| (max_force * k as f64 / n as f64, 0.0))
        .collect();
    let steps = run_ramp(&scene, &mut state, &loads);
    let g = scene.gradient(&state.x, state.kappa, max_force, 0.0, &[]);
    let max_reaction = fixed
        .iter()
        .zip(&g)
        .filter(|(f, _)| **f)
        .fold(0.0f64, |m, (_, v)| m.max(v.abs()));
    if std::env::var("FEM_DEBUG").is_ok() {
        let r: Vec<(usize, f64)> = fixed
            .iter()
            .enumerate()
            .filter(|(_, f)| **f)
            .map(|(k, _)| (k, g[k]))
            .collect();
        let free = g
            .iter()
            .zip(&fixed)
            .filter(|(_, f)| !**f)
            .fold(0.0f64, |m, (v, _)| m.max(v.abs()));
        eprintln!(
            "reactions {r:?} max free residual {free:e} iters {:?}",
            steps.iter().map(|s| s.newton_iters).collect::<Vec<_>>()
        );
    }
    PlateRun {
        steps,
        max_reaction,
        pads: scene.pads.clone(),
    }
}

fn face_mean(
    mesh: &FemMesh,
    u: &[[f64; 3]],
    pick: impl Fn(&Point3<f64>) -> bool,
    comp: usize,
) -> f64 {
    let v: Vec<f64> = (0..mesh.n_vertices())
        .filter(|&i| pick(&mesh.rest[i]))
        .map(|i| u[i][comp])
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn uniaxial_compression_small_strain() {
    let l = 0.04;
    let mesh = FemMesh::new(&box_object("box", [l; 3], [7, 7, 7])).unwrap();
    let (e, nu) = (1e7, 0.3);
    let run = plates(&mesh, e, nu, 30.0, 4, 1e-5);
    let last = run.steps.last().unwrap();
    assert_eq!(last.status, Status::Ok);
    let f_pad = 15.0;
    for f in last.finger_force {
        assert!((f - f_pad).abs() <= 1e-5 * f_pad, "pad force {f}");
    }
    assert!(
        run.max_reaction <= 1e-6 * f_pad,
        "support reaction {:e}",
        run.max_reaction
    );
    let top = face_mean(&mesh, &last.displacement, |p| p.y > l / 2.0 - 1e-9, 1);
    let bot = face_mean(&mesh, &last.displacement, |p| p.y < -l / 2.0 + 1e-9, 1);
    let eps = (top - bot) / l;
    let area = l * l;
    assert!(
        ((-eps) * e * area - f_pad).abs() <= 0.01 * f_pad,
        "F = E A ε: {} vs {f_pad}",
        -eps * e * area
    );
    let lat = (face_mean(&mesh, &last.displacement, |p| p.x > l / 2.0 - 1e-9, 0)
        - face_mean(&mesh, &last.displacement, |p| p.x < -l / 2.0 + 1e-9, 0))
        / l;
    assert!(
        (lat + nu * eps).abs() <= 0.01 * nu * eps.abs(),
        "lateral strain {lat} vs {}",
        -nu * eps
    );
    // von Mises = F/A at interior vertices
    for i in 0..mesh.n_vertices() {
        let p = mesh.rest[i];
        if p.coords.abs().max() < l / 2.0 - 1e-9 {
            assert!(
                (last.stress[i] - f_pad / area).abs() <= 0.01 * f_pad / area,
                "vm {} at {i}",
                last.stress[i]
            );
        }
    }
    assert!(run.pads[0].q0 > 0.0);
}

#[test]
fn uniaxial_compression_finite_strain_matches_exact_snh() {
    let l = 0.04;
    let mesh = FemMesh::new(&box_object("box", [l; 3], [5, 5, 5])).unwrap();
    let (e, nu) = (1e5, 0.3);
    let run = plates(&mesh, e, nu, 34.4, 10, 2e-5);
    let last = run.steps.last().unwrap();
    assert_eq!(last.status, Status::Ok);
    let top = face_mean(&mesh, &last.displacement, |p| p.y > l / 2.0 - 1e-9, 1);
    let bot = face_mean(&mesh, &last.displacement, |p| p.y < -l / 2.0 + 1e-9, 1);
    let a = 1.0 + (top - bot) / l;
    assert!((a - 0.9).abs() < 0.01, "stretch {a}");
    let m = Snh::from_youngs(e, nu);
    let l2 = 1.0 / a + m.mu * (a - 1.0) / (m.lambda * a * a);
    let p33 = m.mu * a - m.mu * l2 + m.lambda * (l2 * a - 1.0) * l2;
    let f_exact = -p33 * l * l;
    let f = last.finger_force[0];
    assert!(
        (f - f_exact).abs() <= 0.005 * f_exact,
        "F {f} vs exact {f_exact}"
    );
    let vm_exact = p33.abs() / l2;
    for i in 0..mesh.n_vertices() {
        if mesh.rest[i].coords.abs().max() < l / 2.0 - 1e-9 {
            assert!(
                (last.stress[i] - vm_exact).abs() <= 0.005 * vm_exact,
                "vm {} vs {vm_exact}",
                last.stress[i]
            );
        }
    }
}

/// Hertz: per-pad force F(δ) = 4/3 E* √R δ^{3/2}, δ = s − d₀ + d_pole, on the quarter ball
/// (`x, z ≥ 0`, rollers on both cut planes, so the full ball's pad force is four times the
/// quarter's). Returns (δ/R, relative force error) of the compared steps (δ/R ≤ 5 %, total
/// force ≥ 30 % of the maximum).
fn hertz_errors(n: usize, grading: f64) -> Vec<(f64, f64)> {
    let r = 0.025;
    let (e, nu) = (1e7, 0.3);
    let mesh = FemMesh::new(&ball_quarter_object(r, n, grading)).unwrap();
    let mut fixed = vec![false; 3 * mesh.n_vertices()];
    for i in 0..mesh.n_vertices() {
        let p = mesh.rest[i];
        fixed[3 * i] = p.x.abs() < 1e-12;
        fixed[3 * i + 2] = p.z.abs() < 1e-12;
    }
    let dhat = 5e-6;
    // 120 N total on the full ball: 60 N per pad, a quarter of it on this model
    let fmax = 120.0;
    let run = plates_with(&mesh, fixed, e, nu, fmax / 4.0, 12, dhat, 1e-7);
    let pole = (0..mesh.n_vertices())
        .max_by(|&a, &b| mesh.rest[a].y.partial_cmp(&mesh.rest[b].y).unwrap())
        .unwrap();
    let estar = e / (1.0 - nu * nu);
    let mut out = Vec::new();
    for st in &run.steps {
        assert_eq!(st.status, Status::Ok, "step {} of n = {n}", st.substep);
        let s = st.finger_disp[0];
        let x = mesh.rest[pole] + Vector3::from(st.displacement[pole]);
        let d_pole = run.pads[0].gap(&x, s).d;
        let delta = s - 0.9 * dhat + d_pole;
        let f_h = 4.0 / 3.0 * estar * r.sqrt() * delta.powf(1.5);
        let f = 4.0 * st.finger_force[0];
        if std::env::var("FEM_DEBUG").is_ok() {
            eprintln!(
                "n {n} step {} δ/R {:.4} F {f:.3} F_h {f_h:.3} err {:.4} iters {}",
                st.substep,
                delta / r,
                (f - f_h) / f_h,
                st.newton_iters
            );
        }
        if delta / r <= 0.05 && 4.0 * st.force >= 0.3 * fmax {
            out.push((delta / r, (f - f_h) / f_h));
        }
    }
    assert!(!out.is_empty());
    out
}

/// Mesh convergence of the Hertz case (V7): on quarter balls with n = 13, 17, 25 nodes per axis
/// (637, 1377, 4225 vertices; grading 0.5) the force error at the last step falls monotonically
/// with observed order ≥ 0.8 in h ∝ 1/(n − 1) (measured: +24.8, +18.5, +12.6 %; orders 1.02, 0.95).
#[test]
fn hertz_sphere_between_plates_converges_under_refinement() {
    let ns = [13usize, 17, 25];
    let e: Vec<f64> = ns
        .iter()
        .map(|&n| hertz_errors(n, HERTZ_GRADING).last().unwrap().1.abs())
        .collect();
    if std::env::var("FEM_DEBUG").is_ok() {
        eprintln!("Hertz force error at the last step, n = {ns:?}: {e:?}");
    }
    for k in 0..2 {
        assert!(e[k] > e[k + 1], "errors not decreasing: {e:?}");
        let h = |n: usize| 1.0 / (n - 1) as f64;
        let order = (e[k] / e[k + 1]).ln() / (h(ns[k]) / h(ns[k + 1])).ln();
        assert!(
            order >= 0.8,
            "observed order {order:.2} between n = {} and {}",
            ns[k],
            ns[k + 1]
        );
    }
}

/// Hertz contact (V5): the per-pad force within 10 % of 4/3 E* √R δ^{3/2} at every compared step
/// (δ/R from 1.6 to 3.3 %) on the quarter ball with n = 41 (18 081 vertices, ≈ 0.44 mm surface
/// spacing at the pole, about 14 surface vertices across the smallest compared 2a). Measured
/// +7.5 … +9.3 %; the error keeps falling with refinement (n = 33: +8.7 … +10.3 %), more slowly
/// than at coarser meshes, as finite-strain and finite-sphere effects, which Hertz theory leaves
/// out, grow with δ/R.
#[test]
fn hertz_sphere_between_plates_within_ten_percent() {
    for (dr, err) in hertz_errors(41, HERTZ_GRADING) {
        assert!(err.abs() <= 0.10, "δ/R = {dr:.4}: force error {err:.4}");
    }
}

/// Grading of the Hertz meshes towards the contact poles (see `defgrasp_testkit::lattice::ball_object`).
const HERTZ_GRADING: f64 = 0.5;

/// Cube squeezed by rough plates (μ = 0.5, total 10 N), then a uniform body load W along x
/// ramped over 3 steps to `ratio` × μ F_g and held for 3 more.
fn stick_slip(ratio: f64) -> (Vec<StepOutput>, FemMesh) {
    seq();
    let l = 0.02;
    let mesh = FemMesh::new(&box_object("box", [l; 3], [5, 5, 5])).unwrap();
    let system = LinearSystem::new(&mesh, &[]);
    let (e, mu, fg) = (1e6, 0.5, 10.0);
    let dhat = 1e-5;
    let mut pads = open_pads(&Pose::identity(), Gripper::Plates);
    first_contact(&mesh, &mut pads, 0.9 * dhat, Gripper::Plates).unwrap();
    let mut mass = vec![0.0; mesh.n_vertices()];
    for (t, v) in mesh.tets.iter().zip(&mesh.volume) {
        for &i in t {
            mass[i] += v / 4.0;
        }
    }
    let total: f64 = mass.iter().sum();
    let w = ratio * mu * fg;
    let ext: Vec<f64> = (0..3 * mesh.n_vertices())
        .map(|k| {
            if k % 3 == 0 {
                w * mass[k / 3] / total
            } else {
                0.0
            }
        })
        .collect();
    let scene = Scene {
        mesh: &mesh,
        system: &system,
        material: Snh::from_youngs(e, 0.3),
        weights: pad_weights(&mesh, &pads),
        pads,
        contact: ContactParams {
            kappa: e,
            dhat,
            mu,
            eps_u: 1e-6,
        },
        s_max: f64::INFINITY,
        external: Some(ext),
        settings: Settings::new(fg, mesh.h_mean),
        reuse: Default::default(),
    };
    let mut state = State::new(&mesh, e);
    let mut loads: Vec<(f64, f64)> = (1..=5).map(|k| (fg * k as f64 / 5.0, 0.0)).collect();
    loads.extend([1.0 / 3.0, 2.0 / 3.0, 1.0, 1.0, 1.0, 1.0].map(|a| (fg, a)));
    let steps = run_ramp(&scene, &mut state, &loads);
    (steps, mesh)
}

#[test]
fn friction_sticks_below_the_limit() {
    let (steps, mesh) = stick_slip(0.8);
    assert!(
        steps.iter().all(|s| s.status == Status::Ok),
        "{:?}",
        steps.iter().map(|s| s.status).collect::<Vec<_>>()
    );
    // tangential motion of the contact faces after the load is fully on (steps 8..=11)
    let face = |st: &StepOutput| face_mean(&mesh, &st.displacement, |p| p.y.abs() > 0.01 - 1e-9, 0);
    let creep = (face(&steps[10]) - face(&steps[7])).abs();
    assert!(creep <= 4.0 * 1e-6, "creep {creep:e} m over 3 held steps");
    let slip_total = face(&steps[10]).abs();
    assert!(
        slip_total <= 11.0 * 1e-6 * 10.0,
        "contact drift {slip_total:e} m"
    );
}

#[test]
fn friction_slips_above_the_limit() {
    let (steps, _) = stick_slip(1.2);
    let st: Vec<Status> = steps.iter().map(|s| s.status).collect();
    assert!(st[..6].iter().all(|&s| s == Status::Ok), "{st:?}");
    // the load exceeds the limit at step 8 (W = 1.2 μF); slip within 3 steps of that
    assert!(st[7..10].contains(&Status::Slip), "{st:?}");
}

fn franka_box_run(threads: usize) -> Vec<StepOutput> {
    seq();
    let mesh = FemMesh::new(&box_object("box", [0.04, 0.04, 0.04], [5, 5, 5])).unwrap();
    let system = LinearSystem::new(&mesh, &[]);
    let mut pose = Pose::identity();
    pose.translation = Vector3::new(0.002, 0.0, -0.085);
    let mut params = SimParams::new(5e5);
    params.substeps = 10;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| simulate_grasp(&mesh, &system, &pose, &params))
}

#[test]
fn franka_squeeze_of_a_box_is_stable_and_thread_count_independent() {
    let one = franka_box_run(1);
    assert!(
        one.iter().all(|s| s.status == Status::Ok),
        "{:?}",
        one.iter().map(|s| s.status).collect::<Vec<_>>()
    );
    let last = one.last().unwrap();
    for f in last.finger_force {
        // normal force magnitude: fillet contacts make it differ slightly from the axial share
        assert!((f - 7.5).abs() < 0.01 * 7.5, "pad force {f}");
    }
    assert!(last.finger_disp[0] > 0.0 && last.strain_energy > 0.0);
    let many = franka_box_run(4);
    assert_eq!(one, many);
}

/// Hertz errors for other quarter meshes, `HERTZ_STUDY=n:grading,…` (slow; `cargo test --release
/// -p defgrasp-fem -- --ignored hertz_grading_study --nocapture`). Measured, error range over the
/// compared steps: n = 17: +17 … +20 % (grading 0.3), +16 … +19 % (0.5), +17 … +20 % (0.7);
/// n = 25: +12 … +13 % (0.3), +11 … +13 % (0.5), +11 … +14 % (0.7); n = 33: +11 … +12 % (0),
/// +8.7 … +10.3 % (0.5); n = 41: +7.5 … +9.3 % (0.5).
#[test]
#[ignore]
fn hertz_grading_study() {
    let cases: Vec<(usize, f64)> = std::env::var("HERTZ_STUDY")
        .unwrap_or_else(|_| "17:0.3,17:0.0,25:0.5".into())
        .split(',')
        .map(|c| {
            let (n, g) = c.split_once(':').expect("n:grading");
            (n.parse().unwrap(), g.parse().unwrap())
        })
        .collect();
    for (n, g) in cases {
        let t = std::time::Instant::now();
        let e = hertz_errors(n, g);
        eprintln!(
            "n {n} grading {g} ({:.1} s): errors {:?}",
            t.elapsed().as_secs_f64(),
            e.iter()
                .map(|(d, e)| format!("{d:.4}:{e:.3}"))
                .collect::<Vec<_>>()
        );
    }
}

/// A stiff block between frictionless plates, solved to a force tolerance of 3e-8 N, converges
/// with every load increment. Near that tolerance a Newton step of ~1e-13 m changes the energy
/// by less than its evaluation resolves; such a step is judged by the residual it leaves (the
/// solver stalled and failed for 3, 5, 6 and 8 increments when Armijo alone judged it).
#[test]
fn stiff_plate_compression_converges_for_any_load_increment() {
    let l = 0.04;
    let mesh = FemMesh::new(&box_object("box", [l; 3], [7, 7, 7])).unwrap();
    for n in [2, 3, 5, 6, 8] {
        let run = plates(&mesh, 1e7, 0.3, 30.0, n, 1e-5);
        let last = run.steps.last().unwrap();
        assert_eq!(last.status, Status::Ok, "{n} increments");
        for f in last.finger_force {
            assert!(
                (f - 15.0).abs() <= 1e-6 * 15.0,
                "{n} increments: pad force {f}"
            );
        }
        assert!(
            run.max_reaction <= 1e-6 * 15.0,
            "{n} increments: support reaction {:e}",
            run.max_reaction
        );
    }
}
