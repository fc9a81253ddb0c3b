//! A force-controlled squeeze of one grasp: pads from the pose, first contact, the 0 → F_max
//! ramp, per-substep outputs and stability flags.

use defgrasp_grasp::gripper::{FINGER_TRAVEL, PAD_INNER_OPEN, Pose, closing_direction, pad_box};
use nalgebra::{Matrix3, Point3, Vector3};

use crate::contact::{ContactParams, Pad, PadShape};
use crate::material::{Snh, von_mises};
use crate::mesh::FemMesh;
use crate::solver::{Scene, Settings, SolveError, State, pad_weights};
use crate::system::LinearSystem;

/// Which rigid pads squeeze the object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gripper {
    /// Franka Emika fingers: filleted boxes, 40 mm stroke each.
    Franka,
    /// Two infinite flat plates perpendicular to the closing axis, starting at the open
    /// Franka inner faces, unlimited stroke.
    Plates,
}

/// Per-row stability flag: the `sims` table's status.
pub use defgrasp_core::schema::sims::SimStatus as Status;

/// Parameters of one ramp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimParams {
    /// Young's modulus E (Pa).
    pub youngs: f64,
    /// Poisson ratio ν.
    pub poisson: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Total grasp force F_left + F_right at the last substep (N).
    pub max_force: f64,
    /// Number of load steps.
    pub substeps: usize,
    pub gripper: Gripper,
    /// Barrier stiffness κ (Pa); default E.
    pub kappa: Option<f64>,
    /// Barrier activation distance d̂ (m); default min(1e-3 · bbox diagonal, 0.1 · h_surf).
    pub dhat: Option<f64>,
    /// Friction smoothing ε_u (m).
    pub eps_u: f64,
}

impl SimParams {
    pub fn new(youngs: f64) -> Self {
        SimParams {
            youngs,
            poisson: 0.3,
            friction: 0.7,
            max_force: 15.0,
            substeps: 50,
            gripper: Gripper::Franka,
            kappa: None,
            dhat: None,
            eps_u: 1e-6,
        }
    }

    pub fn dhat_for(&self, mesh: &FemMesh) -> f64 {
        self.dhat
            .unwrap_or((1e-3 * mesh.bbox_diag).min(0.1 * mesh.h_surf))
    }
}

/// Fields at the equilibrium of one substep.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub substep: usize,
    /// Commanded total force (N).
    pub force: f64,
    /// Displacement per vertex from the pre-contact position (m).
    pub displacement: Vec<[f64; 3]>,
    /// von Mises stress per vertex (Pa) of the volume-weighted average Cauchy tensor.
    pub stress: Vec<f64>,
    /// Each finger's travel since first contact (m).
    pub finger_disp: [f64; 2],
    /// Each pad's normal contact force (N).
    pub finger_force: [f64; 2],
    /// Elastic strain energy (J).
    pub strain_energy: f64,
    pub newton_iters: usize,
    pub status: Status,
    /// Smallest and largest J over the tets.
    pub j_range: [f64; 2],
}

/// The pads of a gripper at the fully-open pose (q0 = 0).
pub fn open_pads(pose: &Pose, gripper: Gripper) -> Vec<Pad> {
    (0..2)
        .map(|f| {
            let dir = closing_direction(pose, f);
            let shape = match gripper {
                Gripper::Franka => PadShape::Rounded(pad_box(pose, f, 0.0)),
                Gripper::Plates => {
                    let face = pose.apply(&Point3::new(0.0, 0.0, 0.0)) - dir * PAD_INNER_OPEN;
                    PadShape::Plane {
                        point: face,
                        normal: dir,
                    }
                }
            };
            Pad {
                shape,
                dir,
                q0: 0.0,
            }
        })
        .collect()
}

/// Closure of each pad at which its closest surface vertex sits at gap `target`
/// (conservative advancement with the 1-Lipschitz pad SDF).
pub fn first_contact(
    mesh: &FemMesh,
    pads: &mut [Pad],
    target: f64,
    gripper: Gripper,
) -> Result<(), Status> {
    for pad in pads.iter_mut() {
        let min_gap = |q: f64| {
            mesh.surface
                .iter()
                .map(|&i| pad.shape.sdf(&(mesh.rest[i] - pad.dir * q)).d)
                .fold(f64::INFINITY, f64::min)
        };
        let mut q = 0.0;
        match pad.shape {
            PadShape::Plane { .. } => q = min_gap(0.0) - target,
            PadShape::Rounded(_) => {
                if min_gap(0.0) < target {
                    return Err(Status::InitialPenetration);
                }
                for _ in 0..200 {
                    let m = min_gap(q);
                    if (m - target).abs() <= 1e-3 * target {
                        break;
                    }
                    q += m - target;
                    if q > FINGER_TRAVEL {
                        return Err(Status::NoContact);
                    }
                }
                if (min_gap(q) - target).abs() > 1e-2 * target {
                    return Err(Status::NoContact);
                }
                let _ = gripper;
            }
        }
        pad.q0 = q;
    }
    Ok(())
}

/// Per-vertex stress (Pa, von Mises of the (J V)-weighted mean Cauchy tensor of the adjacent
/// tets), strain energy (J) and the J range.
pub fn stress_field(mesh: &FemMesh, material: &Snh, u: &[f64]) -> (Vec<f64>, f64, [f64; 2]) {
    let n = mesh.n_vertices();
    let mut acc = vec![Matrix3::zeros(); n];
    let mut wsum = vec![0.0; n];
    let mut energy = 0.0;
    let mut jr = [f64::INFINITY, f64::NEG_INFINITY];
    for e in 0..mesh.tets.len() {
        let f = mesh.deformation_gradient(u, e);
        let j = f.determinant();
        jr = [jr[0].min(j), jr[1].max(j)];
        energy += mesh.volume[e] * material.psi(&f);
        let w = (j * mesh.volume[e]).max(1e-300);
        let sigma = material.cauchy(&f) * w;
        for &v in &mesh.tets[e] {
            acc[v] += sigma;
            wsum[v] += w;
        }
    }
    let vm = (0..n)
        .map(|v| {
            if wsum[v] > 0.0 {
                von_mises(&(acc[v] / wsum[v]))
            } else {
                0.0
            }
        })
        .collect();
    (vm, energy, jr)
}

/// Tangential drift check: per pad, the λ-weighted mean tangential displacement of its contact
/// vertices relative to the pad since first contact, against max(0.5 mm, 0.2 · patch diameter)
/// times `factor`.
pub fn slipped(scene: &Scene, x: &[f64], kappa: f64, factor: f64) -> bool {
    let n = x.len() - 1;
    let s = x[n];
    let b = scene.barrier(kappa);
    for (fi, pad) in scene.pads.iter().enumerate() {
        let (mut wsum, mut drift) = (0.0, Vector3::zeros());
        let mut pts = Vec::new();
        for (k, &i) in scene.mesh.surface.iter().enumerate() {
            let p = scene.mesh.position(x, i);
            if scene.weights[fi][k] <= 0.0
                || pad.shape.sdf_lower_bound(&(p - pad.offset(s))) >= scene.contact.dhat
            {
                continue;
            }
            let g = pad.gap(&p, s);
            if g.d < scene.contact.dhat {
                let lam = b.normal_force(k, fi, g.d);
                let rel = Vector3::new(x[3 * i], x[3 * i + 1], x[3 * i + 2]) - pad.dir * s;
                drift += (rel - pad.dir * rel.dot(&pad.dir)) * lam;
                wsum += lam;
                pts.push(p);
            }
        }
        if wsum <= 0.0 {
            continue;
        }
        let c = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / pts.len() as f64;
        let diam = 2.0 * pts.iter().fold(0.0f64, |m, p| m.max((p.coords - c).norm()));
        if (drift / wsum).norm() > factor * (5e-4f64).max(0.2 * diam) {
            return true;
        }
    }
    false
}

/// Runs a ramp through `loads` = (total force N, external load scale) per substep on a
/// prepared scene, starting from `state`. Never panics on a failing solve: the flag goes into
/// the rows, and rows after a terminal flag repeat the last state with that flag.
pub fn run_ramp(scene: &Scene, state: &mut State, loads: &[(f64, f64)]) -> Vec<StepOutput> {
    let n = scene.mesh.n_vertices();
    let mut out = Vec::with_capacity(loads.len());
    let mut prev = (0.0, 0.0);
    let mut stop: Option<Status> = None;
    let kappa0 = state.kappa;
    // without friction the object's drift along the pads is a free rigid motion, not a grasp
    // that slips out: only a frictional squeeze is stopped (and flagged) by the drift check
    let frictional = scene.contact.mu > 0.0;
    for (k, &load) in loads.iter().enumerate() {
        let mut iters = 0;
        let mut status = Status::Ok;
        if let Some(st) = stop {
            status = st;
        } else {
            let kap = state.kappa;
            let monitor = |x: &[f64]| frictional && slipped(scene, x, kap, 10.0);
            let before = state.iterations;
            if let Err((e, _)) = scene.advance(state, prev, load, &monitor) {
                status = if e == SolveError::Slip {
                    Status::Slip
                } else {
                    Status::SolverFailure
                };
            }
            // every iteration spent on this substep, failed attempts included
            iters = state.iterations - before;
            if status == Status::Ok && !scene.pads.is_empty() {
                let b = scene.barrier(state.kappa);
                let forces = b.pad_forces(&state.x);
                let share = load.0 / scene.pads.len() as f64;
                // the fingers at the end of their stroke carry part of the load themselves: the
                // object is not losing contact, the gripper cannot close further
                let at_stroke_end = scene
                    .closure_limit()
                    .is_some_and(|l| l.force(state.x[3 * n]) > 1e-2 * load.0);
                if at_stroke_end {
                    status = Status::ForceNotReached;
                } else if forces.iter().any(|&f| f <= 0.0 || f < 0.5 * share) {
                    status = Status::LostContact;
                } else if scene.s_max.is_finite()
                    && state.x[3 * n] >= scene.s_max - scene.contact.dhat
                {
                    status = Status::ForceNotReached;
                } else if frictional && slipped(scene, &state.x, state.kappa, 1.0) {
                    status = Status::Slip;
                }
                // barrier stiffness update for the next step
                if b.min_gap(&state.x) < 1e-4 * scene.contact.dhat && state.kappa < 1e3 * kappa0 {
                    state.kappa *= 2.0;
                }
            }
            if status.is_terminal() {
                stop = Some(status);
            }
            prev = load;
        }
        let u = &state.x[..3 * n];
        let (stress, energy, jr) = stress_field(scene.mesh, &scene.material, u);
        if status == Status::Ok {
            if jr[0] <= 0.0 {
                status = Status::Inverted;
            } else if jr[0] < 0.2 || jr[1] > 5.0 {
                status = Status::ExtremeCompression;
            }
        }
        let s = state.x[3 * n];
        let forces = if scene.pads.is_empty() {
            vec![0.0, 0.0]
        } else {
            scene.barrier(state.kappa).pad_forces(&state.x)
        };
        out.push(StepOutput {
            substep: k + 1,
            force: load.0,
            displacement: (0..n)
                .map(|i| [u[3 * i], u[3 * i + 1], u[3 * i + 2]])
                .collect(),
            stress,
            finger_disp: [s, s],
            finger_force: [forces[0], *forces.get(1).unwrap_or(&0.0)],
            strain_energy: energy,
            newton_iters: iters,
            status,
            j_range: jr,
        });
    }
    out
}

/// Rows for a grasp that cannot start (all substeps flagged, zero fields; `n` vertices).
pub fn failed_ramp(n: usize, params: &SimParams, status: Status) -> Vec<StepOutput> {
    (1..=params.substeps)
        .map(|k| StepOutput {
            substep: k,
            force: params.max_force * k as f64 / params.substeps as f64,
            displacement: vec![[0.0; 3]; n],
            stress: vec![0.0; n],
            finger_disp: [0.0; 2],
            finger_force: [0.0; 2],
            strain_energy: 0.0,
            newton_iters: 0,
            status,
            j_range: [1.0, 1.0],
        })
        .collect()
}

/// The scene of a grasp (pads placed at first contact), or why it cannot start.
pub fn grasp_scene<'a>(
    mesh: &'a FemMesh,
    system: &'a LinearSystem,
    pose: &Pose,
    params: &SimParams,
) -> Result<Scene<'a>, Status> {
    let dhat = params.dhat_for(mesh);
    let mut pads = open_pads(pose, params.gripper);
    first_contact(mesh, &mut pads, 0.9 * dhat, params.gripper)?;
    let s_max = match params.gripper {
        Gripper::Franka => FINGER_TRAVEL - pads[0].q0.max(pads[1].q0),
        Gripper::Plates => PAD_INNER_OPEN - 0.5 * (pads[0].q0 + pads[1].q0),
    };
    Ok(Scene {
        mesh,
        system,
        material: Snh::from_youngs(params.youngs, params.poisson),
        weights: pad_weights(mesh, &pads),
        pads,
        contact: ContactParams {
            kappa: params.kappa.unwrap_or(params.youngs),
            dhat,
            mu: params.friction,
            eps_u: params.eps_u,
        },
        s_max,
        external: None,
        settings: Settings {
            max_total_newton: 40 * params.substeps.max(1),
            ..Settings::new(params.max_force, mesh.h_mean)
        },
        reuse: Default::default(),
    })
}

/// The force ramp of one grasp: `substeps` rows.
pub fn simulate_grasp(
    mesh: &FemMesh,
    system: &LinearSystem,
    pose: &Pose,
    params: &SimParams,
) -> Vec<StepOutput> {
    simulate_grasp_counted(mesh, system, pose, params).0
}

/// [`simulate_grasp`] and the number of Newton matrices it assembled and factorised (the rest of
/// its Newton iterations reuse a cached factor).
pub fn simulate_grasp_counted(
    mesh: &FemMesh,
    system: &LinearSystem,
    pose: &Pose,
    params: &SimParams,
) -> (Vec<StepOutput>, usize) {
    match grasp_scene(mesh, system, pose, params) {
        Err(st) => (failed_ramp(mesh.n_vertices(), params, st), 0),
        Ok(scene) => {
            let mut state = State::new(mesh, scene.contact.kappa);
            let loads: Vec<(f64, f64)> = (1..=params.substeps)
                .map(|k| (params.max_force * k as f64 / params.substeps as f64, 0.0))
                .collect();
            let out = run_ramp(&scene, &mut state, &loads);
            (out, state.factorizations)
        }
    }
}
