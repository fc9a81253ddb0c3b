//! Grasp planning through the network (paper §V, §VII): sample-and-rank by predicted Q, then
//! gradient refinement of the full 6D hand pose.
//!
//! ## The forward model Q(T)
//! For a hand pose T (hand frame in the object frame) the grasp graph is rebuilt as `graphify`
//! builds it, with every gripper quantity a function of T:
//! - first-contact closures: for finger f (sign s = +1 for finger 0 on the hand's +y side, −1
//!   for finger 1), the gaps d_i = [`PAD_INNER_OPEN`] − s·y_i of the object surface vertices i
//!   whose hand-frame projection falls on the flat contact face
//!   ([`defgrasp_grasp::contact::under_contact_face`], vertices behind the pad ignored), and
//!   q_f = softmin_τ(d) + [`FIRST_CONTACT_SQUEEZE`] with the soft minimum
//!   softmin_τ(d) = −τ·ln Σ_i exp(−d_i/τ) (`gap_temperature` τ, default 0.1 mm; τ = 0 is the
//!   exact minimum of [`defgrasp_grasp::first_contact`]). The soft minimum lies in
//!   [min d − τ·ln k, min d] for k vertices under the face, so the fingers close at most about
//!   τ·ln k less than the exact first contact (k ties at the minimum: 0.3 mm for 20 tied vertices);
//!   which vertices lie under the face is recomputed at every pose and is not differentiated;
//! - pad nodes: the hand-frame pad mesh ([`pad_surface_mesh`]) of each finger closed by q_f,
//!   mapped by T; closing directions −s·R·ŷ;
//! - contact edges: pairs closer than ε (`contact_radius`, 5 mm), recomputed at every pose (the
//!   set is not differentiated; the edge vectors and lengths are);
//! - Q from the predicted fields at total grasp force `force` (N), by [`Objective`].
//!
//! Gripper nodes more than L hops (the model's message-passing blocks) from every object node
//! are dropped: they cannot change any object output (with the model's `gripper_hops`, those
//! farther than that: the model was trained without them).
//!
//! ## Steps
//! A step is a twist ξ = (ω, v) ∈ se(3), ω a rotation vector (rad), v a translation (m), both in
//! the **grasp-centre frame** C = T·Trans(0, 0, [`FACE_CENTER_Z`]) (hand axes, origin between the
//! pads' contact-face centres), applied on the right:
//!
//! T ← T · C₀ · exp(ξ̂) · C₀⁻¹, C₀ = Trans(0, 0, FACE_CENTER_Z),
//!
//! so a pure rotation turns the hand about the point between the pads rather than about the
//! flange. ∂Q/∂ξ at ξ = 0 comes from autograd through the node placement above, the features
//! and the network (the autograd graph uses the first-order expansion exp(ξ̂) ≈ I + ξ̂, which has
//! the exponential's value and derivative at ξ = 0; the pose update uses the exact exponential).
//!
//! Rotation and translation are made commensurate by a length ℓ (`rotation_length`, 20 mm):
//! the step metric is ‖ξ‖²_M = ℓ²|ω|² + |v|², and the descent direction is −M⁻¹∇J for J = ±Q
//! (− for maximising). Backtracking Armijo line search: the first trial has ‖δ‖_M = `max_step`
//! (5 mm) at the first step, then twice the last accepted step's length (at most `max_step`),
//! or after a failed line search the next length of its backtracking sequence (with annealing:
//! `max_step` again, as the next step starts from a new random point); each further
//! trial multiplies it by `backtrack` (0.5), at most `max_backtracks` trials per step. A trial
//! is accepted when it is a valid grasp and J(T') ≤ J(T) − c·α·∇Jᵀ M⁻¹ ∇J (`armijo` c = 1e-4).
//! Without annealing, the remaining steps are skipped (recorded as not accepted) once the next
//! trial would be shorter than [`MIN_STEP`].
//!
//! Simulated annealing ([`Anneal`]): at step k the temperature is
//! t_k = t_start·(t_end/t_start)^{k/(K−1)} times |J(T₀)| (so the temperatures are fractions of
//! the starting objective); the step starts from a random perturbation of the current pose
//! (Gaussian twist, translation σ_k = `perturbation`·t_k/t_start per axis and rotation σ_k/ℓ,
//! redrawn up to 4 times until valid), takes a line-search step from there, and the result is
//! accepted if it lowers J or otherwise with the Metropolis probability exp(−ΔJ/t_k). Without
//! annealing a step is accepted only when the line search succeeds, so J never increases. The
//! refined pose is the best valid pose visited.
//!
//! A network is trusted only as far as it can tell grasps apart: when the best pose's predicted
//! gain over the start, |Q_after − Q_before| / ((|Q_after| + |Q_before|)/2), is below
//! [`RefineConfig::min_gain`] the start is returned ([`RefineStatus::Refused`]). `refine` takes
//! it from the model's training history: the ranking resolution of its validation grasps
//! ([`defgrasp_nn::train::ranking_resolution`], the predicted difference below which it orders pairs
//! of grasps of one object right less than 80 % of the time). A model that never orders its
//! validation pairs that well refuses every refinement; one measured on seen objects is, on a new
//! shape, trusted more than it has shown it deserves.
//!
//! A valid grasp ([`Planner::validate`]): the open pads and the palm do not intersect the object
//! and the sampler's closing region between the pads touches it (the sampler's own check,
//! [`defgrasp_grasp::sampler::check_open_gripper`]), [`defgrasp_grasp::first_contact`]
//! succeeds (a vertex under each contact face, travel within 40 mm, no open pad penetrating), the
//! width is at most [`MAX_GRASP_WIDTH`], and both pads have contact edges.
//!
//! Cost: ranking is one forward pass per candidate (batched); refinement is per step about one
//! forward and backward pass plus one forward pass per line-search trial (two with annealing,
//! whose perturbed start needs its own gradient).

use std::cell::RefCell;

use defgrasp_core::rng::{RngExt, StreamRng};
use defgrasp_core::schema::graphs::GraphRow;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_graph::{
    DEFAULT_CONTACT_RADIUS, GraspGraph, GraspState, Material, ObjectGraph, place_pads,
};
use defgrasp_grasp::contact::{
    ContactError, FACE_CENTER_Z, contact_width, first_contact, under_contact_face,
};
use defgrasp_grasp::gripper::{
    FIRST_CONTACT_SQUEEZE, MAX_GRASP_WIDTH, PAD_INNER_OPEN, PAD_MESH_SPACING, PAD_THICKNESS,
    PadMesh, Pose, finger_sign, pad_surface_mesh, pad_vertex_in_hand,
};
use defgrasp_grasp::sampler::{Misfit, check_open_gripper};
use defgrasp_grasp::surface::ObjectSurface;
use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use tch::{Device, Kind, Tensor};

use defgrasp_nn::graph::{GraphInput, grasp_centre_offset, hand_frame_tensors, within_hops};
use defgrasp_nn::net::{GraspNet, NnError, Prediction};
use defgrasp_nn::reuse::ObjectCache;

/// What the refinement optimises, from the predicted fields of the object vertices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Objective {
    /// Mean over object vertices of the displacement norm |u_i| (m): the paper's Q_def, which
    /// counts the floating object's rigid turn and shift too.
    MeanDeformation,
    /// Mean over object vertices of the residual |x_i + u_i − (R x_i + t)| after the best rigid
    /// fit (R, t) of the predicted motion (m): deformation alone (`evaluate`'s Q_res).
    MeanResidualDeformation,
    /// Mean over object vertices of the von Mises stress σ_i (Pa).
    MeanStress,
    /// Smooth maximum of the stress: the p-norm ‖σ‖_p = (Σ_i σ_i^p)^{1/p} (Pa), with
    /// max σ ≤ ‖σ‖_p ≤ n^{1/p}·max σ for n vertices (p = 20 by default: within 41 % of the max
    /// for 1000 vertices, much closer when several vertices are near the max). Scale-invariant,
    /// so one p serves every modulus.
    MaxStress,
}

impl std::str::FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mean-deformation" => Ok(Objective::MeanDeformation),
            "mean-residual-deformation" => Ok(Objective::MeanResidualDeformation),
            "mean-stress" => Ok(Objective::MeanStress),
            "max-stress" => Ok(Objective::MaxStress),
            _ => Err(format!(
                "objective '{s}' is not one of mean-deformation, mean-residual-deformation, mean-stress, max-stress"
            )),
        }
    }
}

impl Objective {
    pub fn name(self) -> &'static str {
        match self {
            Objective::MeanDeformation => "mean-deformation",
            Objective::MeanResidualDeformation => "mean-residual-deformation",
            Objective::MeanStress => "mean-stress",
            Objective::MaxStress => "max-stress",
        }
    }
    pub fn unit(self) -> &'static str {
        if self.uses_stress() { "Pa" } else { "m" }
    }
    /// Whether Q comes from the stress head (else from the displacement head).
    pub fn uses_stress(self) -> bool {
        matches!(self, Objective::MeanStress | Objective::MaxStress)
    }
}

/// Mean over vertices of the residual ‖x + u − (R x + t)‖ of displacements `u` ((n, 3)) on
/// rest positions `x` ((n, 3)) after the best rigid fit (Kabsch: the same Q_res as
/// `defgrasp_eval::rigid`), differentiable in `u`. R is the orthogonal polar factor of the
/// cross-covariance M = Σ (y_i − ȳ)(x_i − x̄)ᵀ, y = x + u, by scaled Newton iterations
/// X ← ½(γX + γ⁻¹X⁻ᵀ), which autograd follows (no SVD, whose derivative is unstable where
/// singular values meet, as on symmetric objects). Where det M ≤ 0 (a fit that would need a
/// reflection, far from any grasp) the SVD fit of the detached fields is used, held fixed.
pub fn residual_deformation(x: &Tensor, u: &Tensor) -> Tensor {
    let k = u.kind();
    let y = x + u;
    let xc = x - x.mean_dim([0i64].as_slice(), true, k);
    let yc = &y - y.mean_dim([0i64].as_slice(), true, k);
    let m = yc.tr().matmul(&xc).to_kind(Kind::Double);
    let det = tch::no_grad(|| m.det().double_value(&[]));
    let r = if det > 0.0 {
        let mut r = m;
        for _ in 0..20 {
            let inv_t = r.inverse().tr();
            let gamma = tch::no_grad(|| {
                let a = inv_t.square().sum(Kind::Double).double_value(&[]);
                let b = r.square().sum(Kind::Double).double_value(&[]);
                (a / b).sqrt().sqrt()
            });
            r = (&r * gamma + inv_t / gamma) * 0.5;
        }
        r.to_kind(k)
    } else {
        tch::no_grad(|| {
            let h = xc.detach().tr().matmul(&yc.detach()).to_kind(Kind::Double);
            let h: Vec<f64> = Vec::<f64>::try_from(h.reshape([9]).to_device(Device::Cpu))
                .expect("a 3 × 3 double tensor");
            let r = defgrasp_eval::rigid::kabsch_rotation(&Matrix3::from_row_slice(&h));
            let rows: Vec<f64> = (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| r[(i, j)])
                .collect();
            Tensor::from_slice(&rows)
                .reshape([3, 3])
                .to_kind(k)
                .to_device(x.device())
        })
    };
    let res = yc - xc.matmul(&r.tr());
    (res.square().sum_dim_intlist([1i64].as_slice(), false, k) + 1e-24)
        .sqrt()
        .mean(k)
}

/// Whether Q is to be lowered or raised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    Minimize,
    Maximize,
}

impl Direction {
    /// +1 when minimising, −1 when maximising: J = sign·Q is lowered either way.
    pub fn sign(self) -> f64 {
        if self == Direction::Minimize {
            1.0
        } else {
            -1.0
        }
    }
    pub fn name(self) -> &'static str {
        if self == Direction::Minimize {
            "min"
        } else {
            "max"
        }
    }
}

/// The simulated-annealing schedule (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anneal {
    /// Temperature of the first step, as a fraction of |Q| at the start.
    pub t_start: f64,
    /// Temperature of the last step, as a fraction of |Q| at the start (geometric in between).
    pub t_end: f64,
    /// Standard deviation of the random translation per axis at the first step (m); the
    /// rotation's is this over `rotation_length` (rad). Shrinks with the temperature.
    pub perturbation: f64,
}

impl Default for Anneal {
    fn default() -> Self {
        Anneal {
            t_start: 0.05,
            t_end: 0.001,
            perturbation: 0.003,
        }
    }
}

impl Anneal {
    /// Relative temperature of step k of `steps`.
    pub fn temperature(&self, k: usize, steps: usize) -> f64 {
        if steps <= 1 {
            return self.t_start;
        }
        self.t_start * (self.t_end / self.t_start).powf(k as f64 / (steps - 1) as f64)
    }
}

/// Everything the planner is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineConfig {
    pub objective: Objective,
    /// Total grasp force F_g at which Q is predicted (N).
    pub force: f64,
    /// Young's modulus of the object (Pa).
    pub youngs_modulus: f64,
    /// Poisson's ratio of the object (the graphs' ν).
    pub poisson_ratio: f64,
    /// p of the smooth maximum ([`Objective::MaxStress`]).
    pub smooth_max_p: f64,
    /// Temperature τ of the soft minimum of the first-contact gaps (m); 0 = exact minimum.
    pub gap_temperature: f64,
    /// Contact-edge radius ε (m).
    pub contact_radius: f64,
    /// Pad surface-mesh vertex spacing (m); use the one the training graphs were built with.
    pub pad_spacing: f64,
    /// Refinement iterations per grasp.
    pub steps: usize,
    /// Length of the first line-search trial in the step metric (m).
    pub max_step: f64,
    /// ℓ: the length that converts rotation (rad) into displacement in the step metric (m).
    pub rotation_length: f64,
    /// Armijo sufficient-decrease constant c.
    pub armijo: f64,
    /// Step shrink factor per backtracking trial.
    pub backtrack: f64,
    /// Line-search trials per step.
    pub max_backtracks: usize,
    /// Simulated annealing; `None` = pure descent (Q never gets worse).
    pub anneal: Option<Anneal>,
    /// The smallest predicted relative gain ([`defgrasp_nn::train::relative_difference`] of Q before
    /// and after) a refinement must reach to be returned; below it the start is returned with
    /// [`RefineStatus::Refused`]. `refine` sets it to the model's validation ranking resolution
    /// ([`defgrasp_nn::train::ranking_resolution`]); 0 returns every refinement.
    pub min_gain: f64,
    /// Candidates per forward pass when ranking.
    pub batch_size: usize,
    /// Drop gripper nodes beyond the model's receptive field (no effect on the outputs).
    pub prune: bool,
    /// Kind of the positions and features (`Float` normally, `Double` for derivative checks).
    pub kind: Kind,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            objective: Objective::MeanDeformation,
            force: 15.0,
            youngs_modulus: 5e5,
            poisson_ratio: 0.3,
            smooth_max_p: 20.0,
            gap_temperature: 1e-4,
            contact_radius: DEFAULT_CONTACT_RADIUS,
            pad_spacing: PAD_MESH_SPACING,
            steps: 12,
            max_step: 0.005,
            rotation_length: 0.02,
            armijo: 1e-4,
            backtrack: 0.5,
            max_backtracks: 8,
            anneal: Some(Anneal::default()),
            min_gain: 0.0,
            batch_size: 8,
            prune: true,
            kind: Kind::Float,
        }
    }
}

/// Why a pose is not a valid grasp.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    #[error("the open pad of finger {finger} intersects the object")]
    FingerCollision { finger: usize },
    #[error("the palm intersects the object")]
    PalmCollision,
    #[error("the closing region between the pads misses the object")]
    ClosingRegionEmpty,
    #[error(transparent)]
    Contact(#[from] ContactError),
    #[error("width {width:.4} m exceeds the gripper's {max} m")]
    TooWide { width: f64, max: f64 },
    #[error("finger {finger} has no contact edge within the contact radius")]
    NoContactEdges { finger: usize },
    #[error("the network's Q or its gradient is not finite at this grasp")]
    NonFiniteQ,
}

impl Invalid {
    /// A short machine-readable name (`finger_collision`, …).
    pub fn code(&self) -> &'static str {
        match self {
            Invalid::FingerCollision { .. } => "finger_collision",
            Invalid::PalmCollision => "palm_collision",
            Invalid::ClosingRegionEmpty => "closing_region_empty",
            Invalid::Contact(ContactError::NothingUnderPad { .. }) => "nothing_under_pad",
            Invalid::Contact(ContactError::TravelExceeded { .. }) => "travel_exceeded",
            Invalid::Contact(ContactError::OpenPadPenetrates { .. }) => "open_pad_penetrates",
            Invalid::TooWide { .. } => "too_wide",
            Invalid::NoContactEdges { .. } => "no_contact",
            Invalid::NonFiniteQ => "non_finite_q",
        }
    }
}

/// Why planning cannot run at all (bad input or configuration).
#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    #[error("object '{object_id}': {what}")]
    Object { object_id: String, what: String },
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Nn(#[from] NnError),
}

/// What stays fixed while the grasps of one object are planned.
pub struct ObjectContext {
    pub object_id: String,
    pub category: String,
    graph: ObjectGraph,
    surface: ObjectSurface,
    pad: PadMesh,
    /// (No, 3) f64, object rest positions.
    object_positions: Tensor,
    /// Per finger, (n_pad, 3) f64: the open pad's hand-frame vertices.
    pad_hand: [Tensor; 2],
    device: Device,
    /// The object's latents for [`Planner::evaluate`] on the CPU, with the model (address and
    /// weight kind) they were computed by.
    latents: RefCell<Option<((usize, Kind), ObjectCache)>>,
}

impl ObjectContext {
    pub fn new(
        object: &ObjectRow,
        cfg: &RefineConfig,
        device: Device,
    ) -> Result<Self, RefineError> {
        let bad = |what: String| RefineError::Object {
            object_id: object.object_id.clone(),
            what,
        };
        let graph = ObjectGraph::new(object, cfg.contact_radius).map_err(|e| bad(e.to_string()))?;
        let surface = ObjectSurface::from_object(object).map_err(|e| bad(e.to_string()))?;
        let pad = pad_surface_mesh(cfg.pad_spacing);
        let flat: Vec<f64> = object.vertices.iter().flatten().copied().collect();
        let object_positions = Tensor::from_slice(&flat)
            .reshape([object.vertices.len() as i64, 3])
            .to_device(device);
        let pad_hand = [0, 1].map(|f| {
            let v: Vec<f64> = pad
                .vertices
                .iter()
                .flat_map(|p| {
                    pad_vertex_in_hand(p, f, 0.0)
                        .coords
                        .iter()
                        .copied()
                        .collect::<Vec<_>>()
                })
                .collect();
            Tensor::from_slice(&v)
                .reshape([pad.vertices.len() as i64, 3])
                .to_device(device)
        });
        Ok(ObjectContext {
            object_id: object.object_id.clone(),
            category: object.category.clone(),
            graph,
            surface,
            pad,
            object_positions,
            pad_hand,
            device,
            latents: RefCell::new(None),
        })
    }

    pub fn n_object(&self) -> usize {
        self.graph.n_object()
    }

    /// The object's surface (collision and first-contact queries).
    pub fn surface(&self) -> &ObjectSurface {
        &self.surface
    }
}

/// The open-gripper and first-contact part of [`Planner::validate`]: the exact first-contact
/// closures.
pub fn check_gripper(ctx: &ObjectContext, pose: &Pose) -> Result<[f64; 2], Invalid> {
    check_open_gripper(&ctx.surface, pose).map_err(|m| match m {
        Misfit::Finger(finger) => Invalid::FingerCollision { finger },
        Misfit::Palm => Invalid::PalmCollision,
        Misfit::ClosingRegionEmpty => Invalid::ClosingRegionEmpty,
    })?;
    let q = first_contact(&ctx.surface.vertices, pose)?;
    let width = contact_width(&q);
    if width > MAX_GRASP_WIDTH {
        return Err(Invalid::TooWide {
            width,
            max: MAX_GRASP_WIDTH,
        });
    }
    Ok(q)
}

/// Soft minimum −τ·ln Σ exp(−d/τ) (the exact minimum for τ = 0).
fn soft_min(d: &[f64], tau: f64) -> f64 {
    let m = d.iter().copied().fold(f64::INFINITY, f64::min);
    if tau <= 0.0 {
        return m;
    }
    m - tau * d.iter().map(|&x| (-(x - m) / tau).exp()).sum::<f64>().ln()
}

/// A pose's grasp graph and its `graphs` row.
struct BuiltRow {
    gaps: [(Vec<i64>, Vec<f64>); 2],
    graph: GraspGraph,
    keep: Vec<usize>,
    row: GraphRow,
}

/// A pose's graph: the structure every evaluation at that pose shares.
struct Placement {
    /// Per finger: indices into the surface vertices under its contact face.
    masks: [Tensor; 2],
    /// Kept gripper nodes: (finger, pad vertex) of each, in node order after the object nodes.
    kept_pad: [Tensor; 2],
    /// Kept node positions (N, 3) f64, m (in the hand frame for a hand-frame model).
    positions: Tensor,
    input: GraphInput,
    /// For a hand-frame model, the pose's rotation R ((3, 3) f64, row-major): its predicted
    /// displacements u_h are R u_h in the object's frame.
    hand_rotation: Option<Tensor>,
}

/// Displacements `u` ((n, 3)) predicted in a hand frame of rotation `r` ((3, 3) row-major) in
/// the object's frame, rows R u (`u` itself without a hand frame).
fn from_hand_frame(u: Tensor, r: Option<&Tensor>) -> Tensor {
    match r {
        Some(r) => u.matmul(&r.to_kind(u.kind()).tr()),
        None => u,
    }
}

/// Under-face vertex lists and gaps per finger (as [`defgrasp_grasp::contact::open_gaps`]).
fn face_gaps(ctx: &ObjectContext, pose: &Pose) -> [(Vec<i64>, Vec<f64>); 2] {
    let mut out: [(Vec<i64>, Vec<f64>); 2] = Default::default();
    for (i, v) in ctx.surface.vertices.iter().enumerate() {
        let p = pose.inverse_apply(v);
        if !under_contact_face(&p) {
            continue;
        }
        for (f, o) in out.iter_mut().enumerate() {
            let d = PAD_INNER_OPEN - finger_sign(f) * p.y;
            if d >= -PAD_THICKNESS {
                o.0.push(i as i64);
                o.1.push(d);
            }
        }
    }
    out
}

/// Nodes within `hops` of an object node over mesh and contact edges (all nodes for `None`),
/// ascending: the object nodes, then the kept gripper nodes.
fn reachable(g: &GraspGraph, hops: Option<usize>) -> Vec<usize> {
    match hops {
        Some(hops) => within_hops(
            g.n_nodes(),
            g.n_object,
            g.mesh_edges.iter().chain(&g.contact_edges),
            hops,
        ),
        None => (0..g.n_nodes()).collect(),
    }
}

/// The skew matrix of `w`.
fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// The SE(3) exponential of the twist (ω, v): rotation exp(ω̂) and translation V(ω)·v with
/// V = I + (1 − cos θ)/θ² ω̂ + (θ − sin θ)/θ³ ω̂², θ = |ω|.
pub fn se3_exp(xi: &[f64; 6]) -> Pose {
    let w = Vector3::new(xi[0], xi[1], xi[2]);
    let v = Vector3::new(xi[3], xi[4], xi[5]);
    let th = w.norm();
    let k = hat(&w);
    let (a, b) = if th < 1e-6 {
        (0.5 - th * th / 24.0, 1.0 / 6.0 - th * th / 120.0)
    } else {
        (
            (1.0 - th.cos()) / (th * th),
            (th - th.sin()) / (th * th * th),
        )
    };
    let vm = Matrix3::identity() + k * a + k * k * b;
    Pose {
        rotation: Rotation3::new(w).into_inner(),
        translation: vm * v,
    }
}

/// `pose` moved by the twist `xi` about the grasp-centre frame: T · C₀ · exp(ξ̂) · C₀⁻¹.
pub fn apply_twist(pose: &Pose, xi: &[f64; 6]) -> Pose {
    let e = se3_exp(xi);
    let c = Vector3::new(0.0, 0.0, FACE_CENTER_Z);
    let te = c + e.translation - e.rotation * c;
    let rotation = pose.rotation * e.rotation;
    // re-orthonormalise against drift over many steps
    let rotation = Rotation3::from_matrix_eps(
        &rotation,
        1e-15,
        8,
        Rotation3::from_matrix_unchecked(rotation),
    )
    .into_inner();
    Pose {
        rotation,
        translation: pose.rotation * te + pose.translation,
    }
}

/// Without annealing, refinement stops once the line search would start below this step (m).
pub const MIN_STEP: f64 = 1e-7;

/// Q and the objective's gradient at a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gradient {
    /// Q (objective units).
    pub q: f64,
    /// ∂Q/∂ξ at ξ = 0: (∂/∂ω (per rad), ∂/∂v (per m)), in the grasp-centre frame.
    pub dq_dxi: [f64; 6],
}

/// One evaluation kept with its autograd graph, so its gradient can be taken later.
struct Eval {
    q: f64,
    q_tensor: Tensor,
    xi: Tensor,
}

impl Eval {
    fn gradient(&self) -> [f64; 6] {
        if !self.q_tensor.requires_grad() {
            return [0.0; 6];
        }
        let g = Tensor::run_backward(&[&self.q_tensor], &[&self.xi], false, false);
        let v: Vec<f64> = Vec::try_from(g[0].to_device(Device::Cpu).to_kind(Kind::Double))
            .expect("6 gradient values");
        [v[0], v[1], v[2], v[3], v[4], v[5]]
    }
}

/// The selection groups of sample-and-rank.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Group {
    /// Predicted lowest Q (refined downwards).
    Low,
    /// Predicted highest Q (refined upwards).
    High,
    /// Drawn at random from the rest (refined in the `--maximize` direction).
    Random,
}

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Group::Low => "low",
            Group::High => "high",
            Group::Random => "random",
        }
    }
    /// The refinement direction of this group; `random` follows `maximize`.
    pub fn direction(self, maximize: bool) -> Direction {
        match self {
            Group::Low => Direction::Minimize,
            Group::High => Direction::Maximize,
            Group::Random if maximize => Direction::Maximize,
            Group::Random => Direction::Minimize,
        }
    }
}

/// Parses `low:10,high:10,random:10` (each group at most once).
pub fn parse_select(s: &str) -> Result<Vec<(Group, usize)>, String> {
    let mut out: Vec<(Group, usize)> = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, n) = part
            .split_once(':')
            .ok_or_else(|| format!("'{part}' is not GROUP:COUNT (e.g. low:10)"))?;
        let g = match name {
            "low" => Group::Low,
            "high" => Group::High,
            "random" => Group::Random,
            _ => return Err(format!("group '{name}' is not one of low, high, random")),
        };
        let n: usize = n
            .parse()
            .map_err(|_| format!("'{n}' in '{part}' is not a count"))?;
        if out.iter().any(|(h, _)| *h == g) {
            return Err(format!("group '{name}' is given twice"));
        }
        out.push((g, n));
    }
    if out.is_empty() {
        return Err("no group selected".into());
    }
    Ok(out)
}

/// Sample-and-rank selection: `q[i]` is candidate i's predicted Q (NaN = not rankable). `low`
/// takes the lowest, `high` the highest of the rest, `random` draws uniformly from what is left
/// (in that order, whatever the order of `spec`). Returns (candidate, group), low ascending by
/// Q, high descending, random in draw order.
pub fn select(q: &[f64], spec: &[(Group, usize)], rng: &mut StreamRng) -> Vec<(usize, Group)> {
    let want = |g: Group| spec.iter().find(|(h, _)| *h == g).map_or(0, |(_, n)| *n);
    let mut order: Vec<usize> = (0..q.len()).filter(|&i| q[i].is_finite()).collect();
    order.sort_by(|&a, &b| q[a].total_cmp(&q[b]).then(a.cmp(&b)));
    let n_low = want(Group::Low).min(order.len());
    let mut out: Vec<(usize, Group)> = order[..n_low].iter().map(|&i| (i, Group::Low)).collect();
    let rest = &order[n_low..];
    let n_high = want(Group::High).min(rest.len());
    out.extend(
        rest[rest.len() - n_high..]
            .iter()
            .rev()
            .map(|&i| (i, Group::High)),
    );
    let mut pool: Vec<usize> = rest[..rest.len() - n_high].to_vec();
    pool.sort_unstable();
    let n_random = want(Group::Random).min(pool.len());
    for k in 0..n_random {
        let j = rng.random_range(k..pool.len());
        pool.swap(k, j);
        out.push((pool[k], Group::Random));
    }
    out
}

/// How a refinement ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RefineStatus {
    /// At least one step was accepted and the best pose differs from the start.
    Refined,
    /// No step improved on the start (the start is returned).
    Unchanged,
    /// The best pose found improves the predicted Q by less than the model can resolve
    /// ([`RefineConfig::min_gain`]), or (SVGD) ends worse than its start: the start is returned.
    /// `gain` is the predicted relative gain of the pose that was refused, negative when it is
    /// worse (`q_history` keeps its path).
    Refused { gain: f64, min_gain: f64 },
    /// The start is not a valid grasp (nothing was refined).
    InvalidStart(Invalid),
}

impl RefineStatus {
    pub fn describe(&self) -> String {
        match self {
            RefineStatus::Refined => "refined".into(),
            RefineStatus::Unchanged => "unchanged".into(),
            RefineStatus::Refused { gain, .. } if *gain < 0.0 => format!(
                "refused: the predicted Q is {:.1} % worse than the start's",
                -100.0 * gain
            ),
            RefineStatus::Refused { gain, min_gain } => format!(
                "refused: predicted gain {:.1} % is within the model's resolution {:.1} %",
                100.0 * gain,
                100.0 * min_gain
            ),
            RefineStatus::InvalidStart(e) => format!("invalid_start: {} ({e})", e.code()),
        }
    }
}

/// The result of refining one grasp.
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    pub direction: Direction,
    /// Q at the start (objective units; NaN when it cannot be evaluated).
    pub q_before: f64,
    /// Q at the best pose.
    pub q_after: f64,
    /// The best valid pose visited (the start when nothing better was found).
    pub pose: Pose,
    /// Exact first-contact closures at `pose` (m; NaN for an invalid start).
    pub finger_q: [f64; 2],
    /// Nearest surface vertex under each contact face at `pose`: (finger 1's, finger 0's),
    /// as the `grasps.contacts` column orders them.
    pub contacts: [f64; 6],
    /// Q of the current pose at the start and after every step (steps + 1 values).
    pub q_history: Vec<f64>,
    /// Whether each step's move was accepted.
    pub accepted: Vec<bool>,
    /// Forward passes spent (ranking excluded).
    pub forward_passes: usize,
    pub status: RefineStatus,
}

/// The planner: a model and its configuration.
pub struct Planner<'a> {
    pub model: &'a GraspNet,
    pub cfg: RefineConfig,
}

impl<'a> Planner<'a> {
    /// Checks that the model predicts what the objective needs.
    pub fn new(model: &'a GraspNet, cfg: RefineConfig) -> Result<Self, RefineError> {
        let heads = model.config.heads;
        let ok = if cfg.objective.uses_stress() {
            heads.has_stress()
        } else {
            heads.has_displacement()
        };
        if !ok {
            return Err(RefineError::Config(format!(
                "objective {} needs a head this model does not have ({heads:?})",
                cfg.objective.name()
            )));
        }
        if !(cfg.force > 0.0 && cfg.force.is_finite()) {
            return Err(RefineError::Config(format!(
                "force must be a positive number of N, got {}",
                cfg.force
            )));
        }
        if !(cfg.youngs_modulus > 0.0 && cfg.youngs_modulus.is_finite()) {
            return Err(RefineError::Config(format!(
                "Young's modulus must be a positive number of Pa, got {}",
                cfg.youngs_modulus
            )));
        }
        if !(cfg.gap_temperature >= 0.0
            && cfg.smooth_max_p >= 1.0
            && cfg.max_step > 0.0
            && cfg.rotation_length > 0.0)
        {
            return Err(RefineError::Config("gap temperature must be ≥ 0 m, smooth-max p ≥ 1, max step and rotation length > 0 m".into()));
        }
        if !(cfg.backtrack > 0.0 && cfg.backtrack < 1.0) {
            return Err(RefineError::Config(format!(
                "backtrack factor must be in (0, 1), got {}",
                cfg.backtrack
            )));
        }
        Ok(Planner { model, cfg })
    }

    pub fn device(&self) -> Device {
        self.model.device()
    }

    fn hops(&self) -> Option<usize> {
        // with the global block or gripper_hops, pruning is part of the model's input (train
        // prunes)
        self.model.config.kept_gripper_hops(self.cfg.prune)
    }

    /// Whether `pose` is a valid grasp (module docs); on success the exact first-contact closures.
    pub fn validate(&self, ctx: &ObjectContext, pose: &Pose) -> Result<[f64; 2], Invalid> {
        let q = check_gripper(ctx, pose)?;
        self.place(ctx, pose)?;
        Ok(q)
    }

    /// The `graphs` row at `pose` as the planner builds it (first contact from the pose, contact
    /// edges within the contact radius, gripper nodes beyond the model's reach dropped when
    /// pruning), with no substeps or targets.
    pub fn row_at(&self, ctx: &ObjectContext, pose: &Pose) -> Result<GraphRow, Invalid> {
        self.build_row(ctx, pose).map(|b| b.row)
    }

    fn build_row(&self, ctx: &ObjectContext, pose: &Pose) -> Result<BuiltRow, Invalid> {
        let gaps = face_gaps(ctx, pose);
        let mut q = [0.0; 2];
        for f in 0..2 {
            if gaps[f].1.is_empty() {
                return Err(Invalid::Contact(ContactError::NothingUnderPad {
                    finger: f,
                }));
            }
            q[f] = soft_min(&gaps[f].1, self.cfg.gap_temperature) + FIRST_CONTACT_SQUEEZE;
        }
        let graph = ctx
            .graph
            .with_pads(&place_pads(&ctx.pad, pose, q), self.cfg.contact_radius);
        let no = graph.n_object;
        let n_pad = ctx.pad.vertices.len();
        for finger in 0..2 {
            let (lo, hi) = (
                (no + finger * n_pad) as u32,
                (no + (finger + 1) * n_pad) as u32,
            );
            if !graph.contact_edges.iter().any(|e| e[1] >= lo && e[1] < hi) {
                return Err(Invalid::NoContactEdges { finger });
            }
        }
        let keep = reachable(&graph, self.hops());
        // the `graphs`-shaped row of the kept nodes (no targets), so GraphInput::from_row checks
        // and indexes it exactly as for training
        let row = graph.row(
            (&ctx.object_id, &ctx.category),
            Some(&keep),
            GraspState {
                grasp_id: 0,
                pose: pose.to_row_major(),
                finger_q: q,
            },
            Material {
                youngs_modulus: self.cfg.youngs_modulus,
                poisson_ratio: self.cfg.poisson_ratio,
            },
        );
        Ok(BuiltRow {
            gaps,
            graph,
            keep,
            row,
        })
    }

    fn place(&self, ctx: &ObjectContext, pose: &Pose) -> Result<Placement, Invalid> {
        let BuiltRow {
            gaps,
            graph,
            keep,
            row,
        } = self.build_row(ctx, pose)?;
        let no = graph.n_object;
        let n_pad = ctx.pad.vertices.len();
        let input =
            GraphInput::from_row(&row, ctx.device).expect("a rebuilt grasp graph is well formed");
        let dev = ctx.device;
        let kept_pad = [0, 1].map(|f| {
            let idx: Vec<i64> = keep
                .iter()
                .filter(|&&i| i >= no + f * n_pad && i < no + (f + 1) * n_pad)
                .map(|&i| (i - no - f * n_pad) as i64)
                .collect();
            Tensor::from_slice(&idx).to_device(dev)
        });
        let flat: Vec<f64> = row.position.iter().flatten().copied().collect();
        let positions = Tensor::from_slice(&flat)
            .reshape([row.position.len() as i64, 3])
            .to_device(dev);
        // closing directions in f64 too (the row stores them as f32)
        let dir: Vec<f64> = keep
            .iter()
            .flat_map(|&i| {
                [
                    graph.direction[i].x,
                    graph.direction[i].y,
                    graph.direction[i].z,
                ]
            })
            .collect();
        let mut input = input;
        input.direction = Tensor::from_slice(&dir)
            .reshape([keep.len() as i64, 3])
            .to_device(dev);
        // a hand-frame model sees the grasp from its gripper (as `in_hand_frame` gives its rows)
        let (positions, hand_rotation) = if self.model.config.features.hand_frame {
            let (r, o) = hand_frame_tensors(pose, row.finger_q, dev);
            input.direction = input.direction.matmul(&r);
            ((positions - o).matmul(&r), Some(r))
        } else {
            (positions, None)
        };
        let [(m0, _), (m1, _)] = gaps;
        Ok(Placement {
            masks: [
                Tensor::from_slice(&m0).to_device(dev),
                Tensor::from_slice(&m1).to_device(dev),
            ],
            kept_pad,
            positions,
            input,
            hand_rotation,
        })
    }

    /// The network input at `pose` exactly as the planner builds it: the graph (closing
    /// directions in f64) and the node positions ((N, 3) f64, m).
    pub fn graph_at(
        &self,
        ctx: &ObjectContext,
        pose: &Pose,
    ) -> Result<(GraphInput, Tensor), Invalid> {
        let p = self.place(ctx, pose)?;
        Ok((p.input, p.positions))
    }

    fn force(&self, n: usize) -> Tensor {
        Tensor::full([n as i64], self.cfg.force, (Kind::Float, self.device()))
    }

    /// Q of one graph's prediction (a scalar tensor).
    fn objective(&self, ctx: &ObjectContext, p: &Prediction) -> Tensor {
        let k = p.stress.kind();
        match self.cfg.objective {
            Objective::MeanResidualDeformation => {
                residual_deformation(&ctx.object_positions.to_kind(k), &p.displacement)
            }
            Objective::MeanDeformation => {
                (p.displacement
                    .square()
                    .sum_dim_intlist([1i64].as_slice(), false, k)
                    + 1e-24)
                    .sqrt()
                    .mean(k)
            }
            Objective::MeanStress => p.stress.mean(k),
            Objective::MaxStress => {
                let m = p.stress.max().detach().clamp_min(1e-30);
                let pw = self.cfg.smooth_max_p;
                (&p.stress / &m)
                    .pow_tensor_scalar(pw)
                    .sum(k)
                    .pow_tensor_scalar(1.0 / pw)
                    * m
            }
        }
    }

    /// Q at each pose (no gradient), in batches of `batch_size` forward passes; an invalid pose
    /// (no first contact, no contact edge) gives its reason. Collisions are not checked here.
    pub fn evaluate(&self, ctx: &ObjectContext, poses: &[Pose]) -> Vec<Result<f64, Invalid>> {
        if self.device() == Device::Cpu
            && self.cfg.kind == Kind::Float
            && self.model.reuses_object()
        {
            return self.evaluate_reusing(ctx, poses);
        }
        let placed: Vec<Result<Placement, Invalid>> =
            poses.iter().map(|p| self.place(ctx, p)).collect();
        let mut out: Vec<Result<f64, Invalid>> = placed
            .iter()
            .map(|p| p.as_ref().map(|_| f64::NAN).map_err(Clone::clone))
            .collect();
        let ok: Vec<usize> = (0..poses.len()).filter(|&i| placed[i].is_ok()).collect();
        for chunk in ok.chunks(self.cfg.batch_size.max(1)) {
            let parts: Vec<&Placement> = chunk
                .iter()
                .map(|&i| placed[i].as_ref().expect("placed"))
                .collect();
            let g = GraphInput::union(&parts.iter().map(|p| &p.input).collect::<Vec<_>>());
            let pos = Tensor::cat(&parts.iter().map(|p| &p.positions).collect::<Vec<_>>(), 0)
                .to_kind(self.cfg.kind);
            let qs = tch::no_grad(|| {
                let pred = self.model.predict(&g, &pos, &self.force(chunk.len()));
                let mut off = 0i64;
                let mut qs = Vec::with_capacity(chunk.len());
                for (part, &no) in parts.iter().zip(&g.object_counts) {
                    let u = pred.displacement.narrow(0, off, no);
                    let p = Prediction {
                        stress: pred.stress.narrow(0, off, no),
                        displacement: from_hand_frame(u, part.hand_rotation.as_ref()),
                    };
                    qs.push(self.objective(ctx, &p).double_value(&[]));
                    off += no;
                }
                qs
            });
            for (&i, q) in chunk.iter().zip(qs) {
                out[i] = Ok(q);
            }
        }
        out
    }

    /// [`Planner::evaluate`] on the CPU in float32: the same values (the planner's rows give
    /// the same features), computed reusing the object's latents ([`defgrasp_nn::reuse`]), which are
    /// kept in `ctx` for this model.
    fn evaluate_reusing(&self, ctx: &ObjectContext, poses: &[Pose]) -> Vec<Result<f64, Invalid>> {
        let built: Vec<Result<GraphRow, Invalid>> =
            poses.iter().map(|p| self.row_at(ctx, p)).collect();
        let mut out: Vec<Result<f64, Invalid>> = built
            .iter()
            .map(|r| r.as_ref().map(|_| f64::NAN).map_err(Clone::clone))
            .collect();
        let ok: Vec<usize> = (0..poses.len()).filter(|&i| built[i].is_ok()).collect();
        let model_id = (
            self.model as *const GraspNet as usize,
            defgrasp_nn::model::weight_kind(&self.model.net),
        );
        let mut slot = ctx.latents.borrow_mut();
        if slot.as_ref().is_some_and(|(id, _)| *id != model_id) {
            *slot = None;
        }
        let mut cache = slot.take().map(|(_, c)| c);
        let force = self.cfg.force as f32;
        for chunk in ok.chunks(self.cfg.batch_size.max(1)) {
            let samples: Vec<(&GraphRow, f32)> = chunk
                .iter()
                .map(|&i| (built[i].as_ref().expect("built"), force))
                .collect();
            match self.model.predict_reusing(&mut cache, &samples) {
                Ok(preds) => {
                    for (&i, p) in chunk.iter().zip(&preds) {
                        out[i] = Ok(tch::no_grad(|| self.objective(ctx, p).double_value(&[])));
                    }
                }
                Err(e) => panic!("a rebuilt grasp graph is well formed: {e}"),
            }
        }
        *slot = cache.map(|c| (model_id, c));
        out
    }

    /// One evaluation at `pose` with the autograd graph from the twist ξ = 0 to Q.
    fn eval_diff(&self, ctx: &ObjectContext, pose: &Pose) -> Result<Eval, Invalid> {
        let pl = self.place(ctx, pose)?;
        let dev = self.device();
        let dd = (Kind::Double, dev);
        let xi = Tensor::zeros([6], dd).set_requires_grad(true);
        let r0 = Tensor::from_slice(pose.rotation.transpose().as_slice())
            .reshape([3, 3])
            .to_device(dev); // row-major R
        let t0 = Tensor::from_slice(pose.translation.as_slice()).to_device(dev);
        let w = xi.narrow(0, 0, 3);
        let v = xi.narrow(0, 3, 3);
        let zero = Tensor::zeros([1], dd);
        let (wx, wy, wz) = (w.narrow(0, 0, 1), w.narrow(0, 1, 1), w.narrow(0, 2, 1));
        let k = Tensor::cat(
            &[
                &zero,
                &(-&wz),
                &wy,
                &wz,
                &zero,
                &(-&wx),
                &(-&wy),
                &wx,
                &zero,
            ],
            0,
        )
        .reshape([3, 3]);
        let c = Tensor::from_slice(&[0.0, 0.0, FACE_CENTER_Z]).to_device(dev);
        // first-order expansion of T·C₀·exp(ξ̂)·C₀⁻¹ at ξ = 0: R = R₀(I + ω̂), t = t₀ + R₀(v − ω̂ c)
        let r = r0.matmul(&(Tensor::eye(3, dd) + &k));
        let t = &t0 + r0.matmul(&(&v - k.matmul(&c)));
        // hand-frame y of the surface vertices: column 1 of (x − t) R
        let mut node_pos = vec![ctx.object_positions.shallow_clone()];
        let mut node_dir = vec![Tensor::zeros([ctx.n_object() as i64, 3], dd)];
        let surface = self.surface_tensor(ctx);
        let tau = self.cfg.gap_temperature;
        let mut closures = Vec::with_capacity(2);
        for f in 0..2 {
            let s = finger_sign(f);
            let x = surface.index_select(0, &pl.masks[f]);
            let y = (&x - &t).matmul(&r.select(1, 1));
            let d = (y * (-s)) + PAD_INNER_OPEN;
            let gap = if tau > 0.0 {
                (-&d / tau).logsumexp([0i64].as_slice(), false) * (-tau)
            } else {
                d.min()
            };
            let q = gap + FIRST_CONTACT_SQUEEZE;
            closures.push(q.shallow_clone());
            let shift = Tensor::from_slice(&[0.0, -s, 0.0]).to_device(dev);
            let hand = ctx.pad_hand[f].index_select(0, &pl.kept_pad[f]) + shift.unsqueeze(0) * q;
            node_pos.push(hand.matmul(&r.tr()) + &t);
            let dir = r.select(1, 1) * (-s);
            node_dir.push(
                dir.unsqueeze(0)
                    .expand([pl.kept_pad[f].size()[0], 3], false),
            );
        }
        let mut positions = Tensor::cat(&node_pos, 0);
        let mut g = pl.input;
        g.direction = Tensor::cat(&node_dir, 0);
        // a hand-frame model sees the grasp from the gripper at the twisted pose, from the grasp
        // centre its closures give: the object's nodes then move with ξ, and the displacements
        // turn back with the same R
        let hand = self.model.config.features.hand_frame;
        if hand {
            let c = grasp_centre_offset(closures[0].shallow_clone(), closures[1].shallow_clone());
            let o = &t + r.select(1, 1) * c;
            positions = (positions - o).matmul(&r);
            g.direction = g.direction.matmul(&r);
        }
        let mut pred = self
            .model
            .predict(&g, &positions.to_kind(self.cfg.kind), &self.force(1));
        if hand {
            pred.displacement = from_hand_frame(pred.displacement, Some(&r));
        }
        let q_tensor = self.objective(ctx, &pred);
        let q = q_tensor.double_value(&[]);
        Ok(Eval { q, q_tensor, xi })
    }

    fn surface_tensor(&self, ctx: &ObjectContext) -> Tensor {
        let flat: Vec<f64> = ctx
            .surface
            .vertices
            .iter()
            .flat_map(|p| [p.x, p.y, p.z])
            .collect();
        Tensor::from_slice(&flat)
            .reshape([ctx.surface.vertices.len() as i64, 3])
            .to_device(self.device())
    }

    /// Q and ∂Q/∂ξ at `pose` (module docs for the twist's frame).
    pub fn gradient(&self, ctx: &ObjectContext, pose: &Pose) -> Result<Gradient, Invalid> {
        let e = self.eval_diff(ctx, pose)?;
        Ok(Gradient {
            q: e.q,
            dq_dxi: e.gradient(),
        })
    }

    /// How a refinement that moved its grasp from predicted Q `q_before` to `q_after` ends:
    /// [`RefineStatus::Refined`] when Q is better in `direction` by a relative gain of at least
    /// [`RefineConfig::min_gain`], else [`RefineStatus::Refused`] (its gain negative when Q is
    /// worse).
    pub fn verdict(&self, direction: Direction, q_before: f64, q_after: f64) -> RefineStatus {
        let gain = defgrasp_nn::train::relative_difference(q_before, q_after);
        let better = direction.sign() * q_after < direction.sign() * q_before;
        if better && gain >= self.cfg.min_gain {
            RefineStatus::Refined
        } else {
            RefineStatus::Refused {
                gain: if better { gain } else { -gain },
                min_gain: self.cfg.min_gain,
            }
        }
    }

    /// Refines one grasp from `start` in `direction`; `rng` drives the annealing.
    pub fn refine(
        &self,
        ctx: &ObjectContext,
        start: &Pose,
        direction: Direction,
        rng: &mut StreamRng,
    ) -> Refinement {
        let sign = direction.sign();
        let cfg = &self.cfg;
        let mut passes = 0usize;
        let invalid = |e: Invalid, q: f64| Refinement {
            direction,
            q_before: q,
            q_after: q,
            pose: *start,
            finger_q: [f64::NAN; 2],
            contacts: [f64::NAN; 6],
            q_history: vec![q],
            accepted: Vec::new(),
            forward_passes: 1,
            status: RefineStatus::InvalidStart(e),
        };
        if let Err(e) = check_gripper(ctx, start) {
            let q = self
                .evaluate(ctx, std::slice::from_ref(start))
                .remove(0)
                .unwrap_or(f64::NAN);
            return invalid(e, q);
        }
        let mut cur_eval = match self.eval_diff(ctx, start) {
            Ok(e) => e,
            Err(e) => return invalid(e, f64::NAN),
        };
        passes += 1;
        let mut cur = *start;
        let mut cur_j = sign * cur_eval.q;
        let mut cur_grad: Option<[f64; 6]> = None;
        let (mut best, mut best_j) = (cur, cur_j);
        let j0 = cur_j.abs().max(1e-30);
        let mut history = vec![cur_eval.q];
        let mut accepted = Vec::with_capacity(cfg.steps);
        let l2 = cfg.rotation_length * cfg.rotation_length;
        let mut trial_len = cfg.max_step;
        for k in 0..cfg.steps {
            if cfg.anneal.is_none() && trial_len < MIN_STEP {
                // converged: no step of at least MIN_STEP decreases Q from here
                history.push(sign * cur_j);
                accepted.push(false);
                continue;
            }
            let temp = cfg.anneal.map(|a| a.temperature(k, cfg.steps) * j0);
            // the step's starting point: the current pose, or a random valid perturbation of it
            let (base, base_j, base_grad) = match cfg.anneal {
                None => {
                    let g = *cur_grad.get_or_insert_with(|| cur_eval.gradient());
                    (cur, cur_j, g)
                }
                Some(a) => {
                    let sigma = a.perturbation * a.temperature(k, cfg.steps) / a.t_start;
                    let mut found = None;
                    for _ in 0..4 {
                        let z: [f64; 6] = std::array::from_fn(|i| {
                            gauss(rng)
                                * if i < 3 {
                                    sigma / cfg.rotation_length
                                } else {
                                    sigma
                                }
                        });
                        let p = apply_twist(&cur, &z);
                        if check_gripper(ctx, &p).is_err() {
                            continue;
                        }
                        if let Ok(e) = self.eval_diff(ctx, &p) {
                            passes += 1;
                            found = Some((p, e));
                            break;
                        }
                    }
                    match found {
                        Some((p, e)) => (p, sign * e.q, e.gradient()),
                        None => {
                            let g = *cur_grad.get_or_insert_with(|| cur_eval.gradient());
                            (cur, cur_j, g)
                        }
                    }
                }
            };
            // descent direction −M⁻¹∇J, M = diag(ℓ², ℓ², ℓ², 1, 1, 1)
            let gj: [f64; 6] = base_grad.map(|x| sign * x);
            let dir: [f64; 6] = std::array::from_fn(|i| -gj[i] / if i < 3 { l2 } else { 1.0 });
            let slope: f64 = (0..6).map(|i| gj[i] * dir[i]).sum(); // ∇Jᵀd = −∇Jᵀ M⁻¹ ∇J
            let dnorm = (-slope).max(0.0).sqrt(); // ‖d‖_M
            let mut cand: Option<(Pose, Eval, f64)> = None;
            if dnorm > 0.0 && dnorm.is_finite() {
                let mut alpha = trial_len / dnorm;
                for _ in 0..cfg.max_backtracks.max(1) {
                    let step: [f64; 6] = dir.map(|x| alpha * x);
                    let p = apply_twist(&base, &step);
                    if check_gripper(ctx, &p).is_ok()
                        && let Ok(e) = self.eval_diff(ctx, &p)
                    {
                        passes += 1;
                        let j = sign * e.q;
                        if j.is_finite() && j <= base_j + cfg.armijo * alpha * slope {
                            cand = Some((p, e, j));
                            // the next line search starts at twice this step (at most max_step)
                            trial_len = (2.0 * alpha * dnorm).min(cfg.max_step);
                            break;
                        }
                    }
                    alpha *= cfg.backtrack;
                }
                if cand.is_none() {
                    // descent: the next line search (same pose, same gradient) continues the
                    // backtracking sequence; annealing: it starts afresh from a new random base
                    trial_len = if cfg.anneal.is_none() {
                        alpha * dnorm
                    } else {
                        cfg.max_step
                    };
                }
            }
            let moved = cand.is_some() || base != cur;
            let (cand_pose, cand_j, cand_eval) = match cand {
                Some((p, e, j)) => (p, j, Some(e)),
                None => (base, base_j, None),
            };
            let dj = cand_j - cur_j;
            let accept = moved
                && (dj < 0.0
                    || temp.is_some_and(|t| t > 0.0 && rng.random::<f64>() < (-dj / t).exp()));
            if accept {
                cur = cand_pose;
                cur_j = cand_j;
                cur_grad = None;
                match cand_eval {
                    Some(e) => cur_eval = e,
                    None => {
                        // the perturbed base itself: its gradient was already taken
                        cur_grad = Some(base_grad);
                    }
                }
                if cur_j < best_j {
                    best = cur;
                    best_j = cur_j;
                }
            }
            history.push(sign * cur_j);
            accepted.push(accept);
        }
        let status = if best == *start {
            RefineStatus::Unchanged
        } else {
            self.verdict(direction, history[0], sign * best_j)
        };
        if matches!(status, RefineStatus::Refused { .. }) {
            best = *start;
            best_j = sign * history[0];
        }
        let finger_q = check_gripper(ctx, &best).expect("every accepted pose is valid");
        let contacts = nearest_contacts(ctx, &best);
        Refinement {
            direction,
            q_before: history[0],
            q_after: sign * best_j,
            status,
            pose: best,
            finger_q,
            contacts,
            q_history: history,
            accepted,
            forward_passes: passes,
        }
    }

    /// `start` as a refinement of no steps at its already predicted `q` (the ranking's): what
    /// [`Planner::refine`] gives with `steps` 0, without its forward pass. A start the ranking
    /// could not evaluate (`q` not finite) goes through [`Planner::refine`], which says why.
    pub fn unrefined(
        &self,
        ctx: &ObjectContext,
        start: &Pose,
        direction: Direction,
        q: f64,
        rng: &mut StreamRng,
    ) -> Refinement {
        if !q.is_finite() {
            return self.refine(ctx, start, direction, rng);
        }
        let (finger_q, contacts, status) = match check_gripper(ctx, start) {
            Ok(finger_q) => (
                finger_q,
                nearest_contacts(ctx, start),
                RefineStatus::Unchanged,
            ),
            Err(e) => ([f64::NAN; 2], [f64::NAN; 6], RefineStatus::InvalidStart(e)),
        };
        Refinement {
            direction,
            q_before: q,
            q_after: q,
            pose: *start,
            finger_q,
            contacts,
            q_history: vec![q],
            accepted: Vec::new(),
            forward_passes: 0,
            status,
        }
    }
}

/// A standard normal draw (Box–Muller).
fn gauss(rng: &mut StreamRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// The surface vertex nearest to each contact face at `pose`, as `(finger 1's, finger 0's)`.
pub fn nearest_contacts(ctx: &ObjectContext, pose: &Pose) -> [f64; 6] {
    let gaps = face_gaps(ctx, pose);
    let pick = |f: usize| -> Point3<f64> {
        let (idx, d) = &gaps[f];
        let k = (0..d.len()).min_by(|&a, &b| d[a].total_cmp(&d[b]));
        k.map_or(Point3::new(f64::NAN, f64::NAN, f64::NAN), |k| {
            ctx.surface.vertices[idx[k] as usize]
        })
    };
    let (p1, p2) = (pick(1), pick(0));
    [p1.x, p1.y, p1.z, p2.x, p2.y, p2.z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_fixtures::{cube, cube_grasp};
    use defgrasp_nn::config::{ModelConfig, Preset};

    fn small_model(kind: Kind) -> GraspNet {
        small_model_in(kind, false)
    }

    /// [`small_model`], seeing the grasp from its gripper with `hand_frame`.
    fn small_model_in(kind: Kind, hand_frame: bool) -> GraspNet {
        tch::manual_seed(7);
        let mut cfg = ModelConfig::preset(Preset::Small);
        cfg.features.hand_frame = hand_frame;
        cfg.latent = 16;
        cfg.blocks = 3;
        cfg.zero_init_residual = false; // the processor must carry contact information
        cfg.features.log_modulus = true;
        let mut m = GraspNet::new(cfg, Device::Cpu).unwrap();
        m.set_kind(kind);
        m
    }

    fn config(objective: Objective) -> RefineConfig {
        RefineConfig {
            objective,
            kind: Kind::Double,
            ..RefineConfig::default()
        }
    }

    #[test]
    fn twists_turn_about_the_grasp_centre_and_compose_with_the_exponential() {
        let _rng = crate::test_rng();
        let pose = cube_grasp([0.1, -0.2], [0.001, 0.002, -0.001]);
        let c = Point3::new(0.0, 0.0, FACE_CENTER_Z);
        let turned = apply_twist(&pose, &[0.2, -0.1, 0.3, 0.0, 0.0, 0.0]);
        assert!((turned.apply(&c) - pose.apply(&c)).norm() < 1e-12);
        assert!(
            (turned.rotation.transpose() * turned.rotation - Matrix3::identity()).norm() < 1e-12
        );
        // exp(ξ) = exp(ξ/2)·exp(ξ/2)
        let xi = [0.3, -0.2, 0.5, 0.01, -0.02, 0.03];
        let half = xi.map(|x| x / 2.0);
        let a = apply_twist(&apply_twist(&pose, &half), &half);
        let b = apply_twist(&pose, &xi);
        assert!(
            (a.rotation - b.rotation).norm() < 1e-12
                && (a.translation - b.translation).norm() < 1e-12
        );
        // a pure translation moves the centre by R·v
        let moved = apply_twist(&pose, &[0.0, 0.0, 0.0, 0.01, 0.0, 0.0]);
        assert!(
            (moved.apply(&c) - pose.apply(&c) - pose.rotation * Vector3::new(0.01, 0.0, 0.0))
                .norm()
                < 1e-12
        );
    }

    #[test]
    fn soft_gap_is_below_the_minimum_within_tau_ln_k() {
        let _rng = crate::test_rng();
        let d = [0.003, 0.003, 0.0031, 0.01];
        for tau in [1e-5, 1e-4, 1e-3] {
            let s = soft_min(&d, tau);
            assert!(
                s <= 0.003 && s >= 0.003 - tau * (d.len() as f64).ln(),
                "tau {tau}: {s}"
            );
        }
        assert_eq!(soft_min(&d, 0.0), 0.003);
    }

    /// ∂Q/∂ξ by autograd against central differences of the forward pass (the full rebuild of
    /// the graph at the moved pose), for every objective and both first-contact forms, in the
    /// object's frame and in the hand's.
    #[test]
    fn twist_gradient_matches_finite_differences() {
        let _rng = crate::test_rng();
        for hand_frame in [false, true] {
            twist_gradient_matches_finite_differences_in(hand_frame);
        }
    }

    fn twist_gradient_matches_finite_differences_in(hand_frame: bool) {
        let model = small_model_in(Kind::Double, hand_frame);
        let obj = cube(7, 0.006); // 3.6 cm cube
        let pose = cube_grasp([0.12, 0.07], [0.002, -0.001, 0.003]);
        for (objective, tau) in [
            // (mean-residual-deformation: this untrained model's displacements are kilometres,
            // no deformation of a 3.6 cm cube, so its fit takes the held-fixed fallback; the
            // objective's own derivative is checked in
            // `residual_deformation_is_q_res_and_its_gradient_is_exact`)
            (Objective::MeanDeformation, 1e-4),
            (Objective::MaxStress, 1e-4),
            (Objective::MeanStress, 0.0),
        ] {
            let cfg = RefineConfig {
                gap_temperature: tau,
                ..config(objective)
            };
            let planner = Planner::new(&model, cfg.clone()).unwrap();
            let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
            planner.validate(&ctx, &pose).unwrap();
            let g = planner.gradient(&ctx, &pose).unwrap();
            let q = |p: &Pose| {
                planner
                    .evaluate(&ctx, std::slice::from_ref(p))
                    .remove(0)
                    .unwrap()
            };
            assert!(
                (q(&pose) - g.q).abs() <= 1e-9 * g.q.abs(),
                "{objective:?} (hand frame {hand_frame}): ranking and refinement agree on Q"
            );
            // the largest gradient component per metre of pad motion (rotations over ℓ)
            let scale = (0..6)
                .map(|i| g.dq_dxi[i].abs() / if i < 3 { cfg.rotation_length } else { 1.0 })
                .fold(0.0, f64::max);
            assert!(
                scale > 0.0,
                "{objective:?} (hand frame {hand_frame}): the gradient is not zero"
            );
            for i in 0..6 {
                // 0.1 µm of pad motion: small enough that no contact edge appears or vanishes
                // (the contact set is piecewise constant), large enough for f64 rounding
                let h = if i < 3 {
                    1e-7 / cfg.rotation_length
                } else {
                    1e-7
                };
                let mut e = [0.0; 6];
                e[i] = h;
                let plus = q(&apply_twist(&pose, &e));
                e[i] = -h;
                let minus = q(&apply_twist(&pose, &e));
                let fd = (plus - minus) / (2.0 * h);
                let err = (fd - g.dq_dxi[i]).abs();
                eprintln!(
                    "{objective:?} (hand frame {hand_frame}) τ {tau} ∂Q/∂ξ_{i}: autograd {:+.6e}, finite difference {fd:+.6e}",
                    g.dq_dxi[i]
                );
                // compared per metre of pad motion: rotation components over ℓ
                let per_m = |x: f64| if i < 3 { x / cfg.rotation_length } else { x };
                assert!(
                    per_m(err) <= 1e-6 * scale,
                    "{objective:?} (hand frame {hand_frame}) τ {tau} component {i}: autograd {} vs finite difference {fd} (scale {scale})",
                    g.dq_dxi[i]
                );
            }
            // sliding along the closing axis re-closes the fingers onto the same contact: Q is
            // invariant, which holds only if the first-contact closures are differentiated
            assert!(
                g.dq_dxi[4].abs() <= 1e-6 * scale,
                "{objective:?} (hand frame {hand_frame}): ∂Q/∂v_y = {} (scale {scale})",
                g.dq_dxi[4]
            );
        }
    }

    /// A hand-frame model's planner input at a pose is the row `predict` would see there: the
    /// positions and closing directions of `in_hand_frame` of the planner's own row.
    #[test]
    fn the_planner_gives_a_hand_frame_model_the_rows_predict_gives_it() {
        let _rng = crate::test_rng();
        let model = small_model_in(Kind::Double, true);
        let obj = cube(7, 0.006);
        let cfg = config(Objective::MeanDeformation);
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
        let pose = cube_grasp([0.3, -0.2], [0.001, 0.002, -0.001]);
        let row = defgrasp_nn::graph::in_hand_frame(&planner.row_at(&ctx, &pose).unwrap());
        let (g, pos) = planner.graph_at(&ctx, &pose).unwrap();
        let pos: Vec<f64> = Vec::try_from(pos.reshape([-1])).unwrap();
        let want: Vec<f64> = row.position.iter().flatten().copied().collect();
        assert_eq!(pos.len(), want.len());
        for (a, b) in pos.iter().zip(&want) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        let dir: Vec<f64> = Vec::try_from(g.direction.to_kind(Kind::Double).reshape([-1])).unwrap();
        for (a, b) in dir.iter().zip(row.direction.iter().flatten()) {
            assert!((a - f64::from(*b)).abs() < 1e-6, "{a} vs {b}");
        }
        // and the pads are where the hand frame puts them whatever the pose: the gripper nodes'
        // directions are ±y
        let kinds: Vec<i64> = Vec::try_from(&g.node_type).unwrap();
        for (k, d) in kinds.iter().zip(dir.chunks(3)) {
            if *k == i64::from(defgrasp_core::schema::graphs::NODE_GRIPPER) {
                assert!(
                    (d[1].abs() - 1.0).abs() < 1e-9 && d[0].abs() < 1e-9,
                    "{d:?}"
                );
            }
        }
    }

    #[test]
    fn ranking_with_reused_object_latents_gives_the_full_passes_q() {
        let _rng = crate::test_rng();
        let model = small_model(Kind::Float);
        let obj = cube(7, 0.006);
        let cfg = RefineConfig {
            kind: Kind::Float,
            batch_size: 3,
            ..config(Objective::MaxStress)
        };
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
        let poses: Vec<Pose> = (0..5)
            .map(|k| {
                let a = k as f64;
                cube_grasp([0.05 * a, 0.2 * a], [0.001 * a, 0.0, -0.001 * a])
            })
            .collect();
        let q = planner.evaluate(&ctx, &poses);
        assert!(
            ctx.latents.borrow().is_some(),
            "the CPU float32 path reuses"
        );
        for (p, q) in poses.iter().zip(&q) {
            let (g, pos) = planner.graph_at(&ctx, p).unwrap();
            let full = tch::no_grad(|| {
                let pred = model.predict(&g, &pos.to_kind(Kind::Float), &planner.force(1));
                planner.objective(&ctx, &pred).double_value(&[])
            });
            let q = *q.as_ref().unwrap();
            assert!((q - full).abs() <= 1e-5 * full.abs(), "{q} vs {full}");
        }
        // another model on the same context does not use the first one's latents
        let other = small_model(Kind::Float);
        let _ = Planner::new(&other, cfg)
            .unwrap()
            .evaluate(&ctx, &poses[..1]);
        let id = ctx.latents.borrow().as_ref().unwrap().0;
        assert_eq!(id.0, &other as *const GraspNet as usize);
    }

    #[test]
    fn zero_steps_without_a_pass_is_the_refinement_of_zero_steps() {
        let _rng = crate::test_rng();
        let model = small_model(Kind::Float);
        let obj = cube(7, 0.006);
        let cfg = RefineConfig {
            kind: Kind::Float,
            steps: 0,
            ..config(Objective::MeanDeformation)
        };
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
        // valid starts, and one whose open gripper runs into the cube (the pads 8 cm lower)
        let mut poses: Vec<Pose> = (0..3)
            .map(|k| cube_grasp([0.1 * k as f64, -0.05], [0.001, 0.0, -0.001]))
            .collect();
        let mut low = poses[0];
        low.translation.z -= 0.08;
        poses.push(low);
        let q = planner.evaluate(&ctx, &poses);
        for (k, (p, q)) in poses.iter().zip(&q).enumerate() {
            let q = q.as_ref().map_or(f64::NAN, |q| *q);
            let mut rng = defgrasp_core::rng::stream(k as u64, "zero");
            let full = planner.refine(&ctx, p, Direction::Minimize, &mut rng);
            let quick = planner.unrefined(&ctx, p, Direction::Minimize, q, &mut rng);
            assert_eq!(quick.status, full.status, "start {k}");
            assert_eq!(quick.pose, full.pose);
            let same = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
            };
            assert!(same(&quick.finger_q, &full.finger_q) && same(&quick.contacts, &full.contacts));
            assert_eq!((quick.q_history.len(), full.q_history.len()), (1, 1));
            assert!(quick.accepted.is_empty() && full.accepted.is_empty());
            if full.q_before.is_finite() {
                // the ranking's value against the refinement's own pass
                assert!(
                    (quick.q_before - full.q_before).abs() <= 1e-5 * full.q_before.abs(),
                    "start {k}: {} vs {}",
                    quick.q_before,
                    full.q_before
                );
                assert_eq!(quick.forward_passes, 0);
            }
        }
        assert!(matches!(
            planner
                .unrefined(
                    &ctx,
                    &low,
                    Direction::Minimize,
                    1.0,
                    &mut defgrasp_core::rng::stream(9, "zero")
                )
                .status,
            RefineStatus::InvalidStart(_)
        ));
    }

    #[test]
    fn ranking_in_bfloat16_is_within_a_few_percent_of_float32() {
        let _rng = crate::test_rng();
        let model = small_model(Kind::Float);
        let mut m16 = small_model(Kind::Float);
        m16.vs.copy(&model.vs).unwrap();
        m16.set_kind(Kind::BFloat16);
        let obj = cube(7, 0.006);
        let cfg = RefineConfig {
            kind: Kind::Float,
            ..config(Objective::MeanDeformation)
        };
        let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
        let poses: Vec<Pose> = (0..4)
            .map(|k| cube_grasp([0.1 * k as f64, 0.1], [0.0, 0.001, 0.0]))
            .collect();
        let q32 = Planner::new(&model, cfg.clone())
            .unwrap()
            .evaluate(&ctx, &poses);
        let q16 = Planner::new(&m16, cfg).unwrap().evaluate(&ctx, &poses);
        for (a, b) in q32.iter().zip(&q16) {
            let (a, b) = (*a.as_ref().unwrap(), *b.as_ref().unwrap());
            assert!(a != b, "the bfloat16 model computes in bfloat16");
            assert!((a - b).abs() <= 0.03 * a.abs(), "{b} vs {a}");
        }
    }

    #[test]
    fn descent_without_annealing_never_increases_q_and_stays_valid() {
        let _rng = crate::test_rng();
        let model = small_model(Kind::Float);
        let obj = cube(7, 0.006);
        let start = cube_grasp([0.1, 0.05], [0.003, 0.0, 0.002]);
        for (objective, direction) in [
            (Objective::MeanDeformation, Direction::Minimize),
            (Objective::MaxStress, Direction::Maximize),
        ] {
            let cfg = RefineConfig {
                anneal: None,
                steps: 6,
                kind: Kind::Float,
                ..config(objective)
            };
            let planner = Planner::new(&model, cfg.clone()).unwrap();
            let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
            let r = planner.refine(
                &ctx,
                &start,
                direction,
                &mut defgrasp_core::rng::stream(0, "descent"),
            );
            assert_eq!(r.q_history.len(), cfg.steps + 1);
            let s = direction.sign();
            for w in r.q_history.windows(2) {
                assert!(
                    s * w[1] <= s * w[0],
                    "{objective:?} {direction:?}: history {:?}",
                    r.q_history
                );
            }
            assert!(
                r.accepted.iter().any(|&a| a),
                "{objective:?}: some step was taken ({:?})",
                r.q_history
            );
            assert!(s * r.q_after < s * r.q_before);
            planner.validate(&ctx, &r.pose).unwrap();
            assert!((r.q_after - r.q_history.last().unwrap()).abs() <= 1e-12 * r.q_after.abs());
            assert_eq!(r.status, RefineStatus::Refined);
            // the same refinement asked for a gain above the one it found is refused: the
            // start comes back, with the path it took
            let gain = defgrasp_nn::train::relative_difference(r.q_before, r.q_after);
            let strict = Planner::new(
                &model,
                RefineConfig {
                    min_gain: 1.01 * gain,
                    ..cfg.clone()
                },
            )
            .unwrap();
            let refused = strict.refine(
                &ctx,
                &start,
                direction,
                &mut defgrasp_core::rng::stream(0, "descent"),
            );
            assert_eq!(refused.pose, start);
            assert_eq!(refused.q_after, refused.q_before);
            assert_eq!(refused.q_history, r.q_history);
            match refused.status {
                RefineStatus::Refused { gain: g, .. } => assert!((g - gain).abs() < 1e-12),
                s => panic!("{objective:?}: {s:?}"),
            }
        }
    }

    #[test]
    fn annealed_refinement_returns_a_valid_grasp_no_worse_than_the_start() {
        let _rng = crate::test_rng();
        let model = small_model(Kind::Float);
        let obj = cube(7, 0.006);
        let start = cube_grasp([0.0, 0.1], [0.0, 0.001, 0.0]);
        let cfg = RefineConfig {
            steps: 5,
            kind: Kind::Float,
            ..config(Objective::MeanStress)
        };
        let planner = Planner::new(&model, cfg.clone()).unwrap();
        let ctx = ObjectContext::new(&obj, &cfg, Device::Cpu).unwrap();
        let a = planner.refine(
            &ctx,
            &start,
            Direction::Minimize,
            &mut defgrasp_core::rng::stream(3, "anneal"),
        );
        let b = planner.refine(
            &ctx,
            &start,
            Direction::Minimize,
            &mut defgrasp_core::rng::stream(3, "anneal"),
        );
        assert_eq!(a, b, "seeded: the same stream gives the same refinement");
        let q = planner.validate(&ctx, &a.pose).unwrap();
        assert_eq!(a.finger_q, q);
        assert!(contact_width(&q) <= MAX_GRASP_WIDTH);
        assert!(a.q_after <= a.q_before);
        assert!(a.contacts.iter().all(|x| x.is_finite()));
        // the reported Q is the network's at the returned pose
        let q_at = planner.evaluate(&ctx, std::slice::from_ref(&a.pose))[0]
            .clone()
            .unwrap();
        assert!(
            (a.q_after - q_at).abs() <= 1e-4 * q_at.abs(),
            "reported {} against {q_at}",
            a.q_after
        );
        assert_eq!(a.status, RefineStatus::Refined, "{:?}", a.q_history);
        // an invalid start is reported, not refined: the open pad inside the cube
        let bad = cube_grasp([0.0, 0.0], [0.0, 0.03, 0.0]);
        let r = planner.refine(
            &ctx,
            &bad,
            Direction::Minimize,
            &mut defgrasp_core::rng::stream(3, "bad"),
        );
        assert!(
            matches!(r.status, RefineStatus::InvalidStart(_)),
            "{:?}",
            r.status
        );
        assert_eq!(r.pose, bad);
    }

    #[test]
    fn residual_deformation_is_q_res_and_its_gradient_is_exact() {
        let _rng = crate::test_rng();
        let x: Vec<f64> = (0..60)
            .map(|i| 0.03 * ((i as f64) * 0.731).sin() + 0.001 * (i % 7) as f64)
            .collect();
        let u: Vec<f64> = (0..60).map(|i| 1e-4 * ((i as f64) * 1.37).cos()).collect();
        let xt = Tensor::from_slice(&x).reshape([20, 3]);
        let ut = Tensor::from_slice(&u)
            .reshape([20, 3])
            .set_requires_grad(true);
        let q = residual_deformation(&xt, &ut);
        let rest: Vec<Point3<f64>> = x.chunks(3).map(|c| Point3::new(c[0], c[1], c[2])).collect();
        let flat: Vec<f32> = u.iter().map(|&v| v as f32).collect();
        let want = defgrasp_eval::rigid::residual_mean(&rest, &flat);
        let got = q.double_value(&[]);
        assert!((got - want).abs() <= 1e-5 * want, "{got} vs {want}");
        q.backward();
        let grad = ut.grad();
        for i in [0usize, 7, 31, 59] {
            let h = 1e-9;
            let at = |d: f64| {
                let mut v = u.clone();
                v[i] += d;
                residual_deformation(&xt, &Tensor::from_slice(&v).reshape([20, 3]))
                    .double_value(&[])
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            let g = grad.view([-1]).double_value(&[i as i64]);
            assert!(
                (fd - g).abs() <= 1e-6 * g.abs().max(1e-3),
                "component {i}: {g} vs {fd}"
            );
        }
    }

    #[test]
    fn selection_takes_extremes_and_random_others() {
        let _rng = crate::test_rng();
        let q: Vec<f64> = (0..40)
            .map(|i| ((i * 17) % 40) as f64)
            .chain([f64::NAN])
            .collect();
        let spec = parse_select("low:5,high:5,random:5").unwrap();
        let sel = select(&q, &spec, &mut defgrasp_core::rng::stream(1, "select"));
        assert_eq!(sel.len(), 15);
        let of = |g: Group| {
            sel.iter()
                .filter(|s| s.1 == g)
                .map(|s| q[s.0])
                .collect::<Vec<_>>()
        };
        assert_eq!(of(Group::Low), vec![0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(of(Group::High), vec![39.0, 38.0, 37.0, 36.0, 35.0]);
        assert!(of(Group::Random).iter().all(|&v| (5.0..35.0).contains(&v)));
        let mut idx: Vec<usize> = sel.iter().map(|s| s.0).collect();
        idx.sort_unstable();
        idx.dedup();
        assert_eq!(idx.len(), 15, "groups are disjoint");
        assert_eq!(
            sel,
            select(&q, &spec, &mut defgrasp_core::rng::stream(1, "select"))
        );
        // fewer candidates than asked: low first, then high, then random
        assert_eq!(
            select(&q[..6], &spec, &mut defgrasp_core::rng::stream(1, "s")).len(),
            6
        );
        assert!(
            parse_select("low:x").is_err()
                && parse_select("mid:3").is_err()
                && parse_select("low:1,low:2").is_err()
        );
    }
}
