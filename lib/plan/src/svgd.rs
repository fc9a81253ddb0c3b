//! Stein variational gradient descent (SVGD, Liu & Wang 2016) over grasp poses: a set of
//! particles moved jointly towards the grasps of low (or high) Q, with a kernel repulsion that
//! keeps them apart, so that they settle in several distinct modes of Q rather than all in the
//! nearest one.
//!
//! ## Particles and their distance
//! A particle is a hand pose T, treated as a point of R³ × SO(3): its grasp centre
//! p = T·(0, 0, [`FACE_CENTER_Z`]) (m, object frame; the point between the pads' contact-face
//! centres) and its rotation R. Two particles are
//!
//! d²(i, j) = |p_i − p_j|² + ℓ²·|log(R_iᵀR_j)|² (m²),
//!
//! ℓ the rotation length (m/rad), the same ℓ as the descent step metric of
//! [`crate::refine`] (‖ξ‖²_M = ℓ²|ω|² + |v|²), so a step and a kernel bandwidth are measured in
//! the same units. The rotation part is invariant under R ↦ R₀R for any R₀, and the whole
//! distance under any rigid motion of the object frame (both centres move alike): it does not
//! depend on how the object frame is oriented.
//!
//! ## Target and kernel
//! The target density is p(T) ∝ exp(−J(T)/τ)·[T is a valid grasp], J = Q when minimising and
//! −Q when maximising. The temperature τ is given relative to Q: τ = `temperature` × the mean
//! |Q| of the valid starting particles (objective units). A small τ makes the target peak
//! sharply at the optima (the particles follow the gradient, the repulsion matters little); a
//! large τ spreads them.
//!
//! The kernel is k(x, y) = exp(−d²(x, y)/h) with bandwidth h (m²) by the median heuristic
//! h = med_{i<j} d²(i, j) / ln(N + 1) at every iteration (or a fixed `bandwidth`), floored at
//! [`MIN_BANDWIDTH`] (one particle, or all particles coincident).
//!
//! ## The update
//! Steps are twists ξ = (ω, v) in each particle's grasp-centre frame, applied by
//! [`apply_twist`], as in refinement. For particle i,
//!
//! φ_i = (1/N) Σ_j [ k(x_j, x_i)·M⁻¹∇log p(x_j) + M⁻¹∇_{x_j} k(x_j, x_i) ],
//!
//! M = diag(ℓ², ℓ², ℓ², 1, 1, 1): gradients (covectors) are raised to steps by M⁻¹ as descent's
//! −M⁻¹∇J is, so ∂/∂ω is divided by ℓ². Each term is a tangent vector at particle j; it is
//! carried to the object frame (a local (ω, v) at j is (R_j ω, R_j v) there), summed there, and
//! the sum expressed in particle i's grasp-centre frame (R_iᵀ·). ∇log p = −∇J/τ comes from the
//! objective's ∂Q/∂ξ. The kernel gradient is analytic: for the translation ∂d²/∂p_j =
//! −2(p_i − p_j); for the rotation, with φ = log(R_iᵀR_j), the derivative of |φ|² with respect
//! to a right perturbation R_j·exp(ω̂_j) is 2·J_r⁻¹(φ)ᵀφ = 2φ in R_j's frame, which is R_iφ = R_jφ
//! in the object frame (the rotation vector from R_i to R_j). So the repulsion pushes particle
//! i away from each neighbour j, in position and in orientation, with weight k_ij·2/h.
//!
//! The kernel matrix is built once per iteration and all φ_i are computed with matrix
//! products ([`directions`]).
//!
//! ## Step length
//! x_i ← apply_twist(x_i, ε_i·φ_i), with a step size ε_i (m²) per particle, capped so that
//! ‖ε_i·φ_i‖_M ≤ `max_step`: no particle moves more than `max_step` (m, in the step metric) per
//! iteration. All ε_i start at `step_size`, or by default at `max_step` / max_i ‖φ_i‖_M of the
//! first iteration (the largest first move is `max_step`, as refinement's first line-search
//! trial). After that, a particle whose direction turned back (⟨φ_i, φ_i^prev⟩_M < 0, an
//! overshoot, as in a stiff direction of Q) halves its ε_i, and otherwise grows it by
//! [`STEP_GROWTH`]; an ε_i that the cap cut is first lowered to the cut value. A separate ε per
//! particle scales each particle's velocity by a positive factor, so the fixed points (φ_i = 0
//! for every i) are those of SVGD with one ε. The rule is deterministic; no per-coordinate
//! gradient statistics (Adagrad) are kept: the cap and the overshoot test keep steps bounded
//! and let the particles settle.
//!
//! ## Langevin dynamics
//! For comparison, [`Dynamics::Langevin`] moves each particle on its own towards the same
//! target by unadjusted Langevin dynamics in the same metric:
//!
//! x_i ← apply_twist(x_i, ε·M⁻¹∇log p(x_i) + √(2ε)·M^(−1/2)·z_i), z_i ~ N(0, I₆),
//!
//! whose stationary density tends to p as ε → 0 (no kernel, no repulsion: the particles spread
//! only through the noise and the temperature). ε is one step size for all particles, set at
//! the first iteration as for SVGD and then fixed (the adaptive per-particle rule would bias the
//! sampling); the drift alone is capped at `max_step`, and an invalid trial is halved as in
//! SVGD. Each particle draws its noise from its own seeded stream.
//!
//! ## Validity
//! The target is zero outside valid grasps, a hard barrier: a particle whose moved pose is
//! invalid (the oracle answers `None`) retries the step halved, up to `max_backtracks` times;
//! if every trial is invalid it stays where it is for that iteration (its Q and gradient
//! unchanged). A particle whose start is invalid takes no part (it is reported, not moved).
//!
//! ## Modes
//! Final particles are grouped by single linkage at `mode_radius` r (m) in the distance d: two
//! particles share a mode when a chain of particles joins them with every link d ≤ r. Modes
//! are numbered 0, 1, … in the order of their first particle.
//!
//! The core ([`run_svgd`]) takes Q and ∂Q/∂ξ from any oracle, so it runs on analytic functions;
//! [`Planner::svgd`] uses the network. Everything is sequential and in a fixed order: a run is
//! reproducible bit for bit.

use defgrasp_core::rng::{RngExt, StreamRng, stream};
use defgrasp_grasp::contact::FACE_CENTER_Z;
use defgrasp_grasp::gripper::Pose;
use nalgebra::{DMatrix, Matrix3, Vector3};

use crate::refine::{
    Direction, ObjectContext, Planner, RefineStatus, Refinement, apply_twist, check_gripper,
    nearest_contacts,
};

/// The smallest kernel bandwidth h (m²): the floor of the median heuristic.
pub const MIN_BANDWIDTH: f64 = 1e-12;

/// Factor of a particle's step size after an iteration without overshoot (module docs).
pub const STEP_GROWTH: f64 = 1.2;

/// An oracle's answer for one pose: Q and ∂Q/∂ξ in the pose's grasp-centre frame (as
/// [`crate::refine::Gradient`]), or `None` for an invalid grasp.
pub type Answer = Option<(f64, [f64; 6])>;

/// How the particles move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Dynamics {
    /// Jointly, by the SVGD update (kernel-weighted drive plus repulsion).
    #[default]
    Svgd,
    /// Each on its own, by unadjusted Langevin dynamics (module docs), its Gaussian noise drawn
    /// from the stream `seed` of each particle.
    Langevin { seed: u64 },
}

/// Everything SVGD is configured with (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SvgdConfig {
    /// Updates of all particles.
    pub iterations: usize,
    /// Largest move of any particle per iteration in the step metric (m).
    pub max_step: f64,
    /// The starting step size ε (m²; the step is ε·φ, capped by `max_step`); `None` sets it at
    /// the first iteration so that the largest move is `max_step`.
    pub step_size: Option<f64>,
    /// ℓ: the length that converts rotation (rad) into displacement (m), in the step metric and
    /// in the kernel's distance.
    pub rotation_length: f64,
    /// τ relative to the mean |Q| of the valid starts.
    pub temperature: f64,
    /// A fixed kernel bandwidth h (m²); `None` = the median heuristic at every iteration.
    pub bandwidth: Option<f64>,
    /// Halvings of an invalid step before the particle stays for the iteration.
    pub max_backtracks: usize,
    /// Single-linkage radius of the modes (m, in the distance d).
    pub mode_radius: f64,
    /// SVGD, or Langevin dynamics for comparison.
    pub dynamics: Dynamics,
}

impl Default for SvgdConfig {
    fn default() -> Self {
        SvgdConfig {
            iterations: 30,
            max_step: 0.005,
            step_size: None,
            rotation_length: 0.02,
            temperature: 0.05,
            bandwidth: None,
            max_backtracks: 4,
            mode_radius: 0.005,
            dynamics: Dynamics::Svgd,
        }
    }
}

impl SvgdConfig {
    /// Whether the configuration can run (positive, finite lengths and temperature).
    pub fn check(&self) -> Result<(), String> {
        let pos = |x: f64| x > 0.0 && x.is_finite();
        if !(pos(self.max_step) && pos(self.rotation_length) && pos(self.temperature)) {
            return Err(format!(
                "max step ({} m), rotation length ({} m) and temperature ({}) must be positive",
                self.max_step, self.rotation_length, self.temperature
            ));
        }
        if self.step_size.is_some_and(|e| !pos(e)) || self.bandwidth.is_some_and(|h| !pos(h)) {
            return Err("a fixed step size or bandwidth must be positive (m²)".into());
        }
        if !(self.mode_radius >= 0.0 && self.mode_radius.is_finite()) {
            return Err(format!(
                "mode radius must be ≥ 0 m, got {}",
                self.mode_radius
            ));
        }
        Ok(())
    }
}

/// One particle of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Particle {
    pub start: Pose,
    /// The final pose (the start for an invalid start).
    pub pose: Pose,
    /// Whether the start is a valid grasp (otherwise nothing else was done with it).
    pub valid_start: bool,
    /// Q at the start (NaN for an invalid start).
    pub q_before: f64,
    /// Q at the final pose.
    pub q_after: f64,
    /// Q at the start and after every iteration (iterations + 1 values; one for an invalid
    /// start).
    pub q_history: Vec<f64>,
    /// Whether any step was taken.
    pub moved: bool,
    /// Iterations in which every trial step was invalid, so the particle stayed.
    pub blocked: usize,
    /// The particle's mode ([`cluster`] of the final valid particles); `None` for an invalid
    /// start.
    pub mode: Option<usize>,
}

/// The result of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct SvgdResult {
    pub direction: Direction,
    /// In the order of the starts.
    pub particles: Vec<Particle>,
    /// The absolute temperature τ (objective units; NaN without a valid start).
    pub temperature: f64,
    /// Kernel bandwidth h of every iteration (m²; NaN for Langevin dynamics, which has no kernel).
    pub bandwidth: Vec<f64>,
    /// The largest move of a particle in every iteration (m, in the step metric; 0 where no
    /// particle moved).
    pub largest_move: Vec<f64>,
    /// Number of modes among the valid particles.
    pub n_modes: usize,
    /// Calls of the oracle (each with one or more poses).
    pub oracle_calls: usize,
    /// Poses evaluated by the oracle in all.
    pub evaluations: usize,
}

impl SvgdResult {
    /// Per mode (in mode order), the particle with the best final Q in the run's direction
    /// (the lowest index among equals).
    pub fn best_per_mode(&self) -> Vec<usize> {
        let s = self.direction.sign();
        let mut best: Vec<Option<usize>> = vec![None; self.n_modes];
        for (i, p) in self.particles.iter().enumerate() {
            if let Some(m) = p.mode {
                let better = match best[m] {
                    None => true,
                    Some(b) => s * p.q_after < s * self.particles[b].q_after,
                };
                if better {
                    best[m] = Some(i);
                }
            }
        }
        best.into_iter().flatten().collect()
    }
}

/// The grasp centre T·(0, 0, FACE_CENTER_Z) (m, object frame).
pub fn grasp_centre(pose: &Pose) -> Vector3<f64> {
    pose.rotation * Vector3::new(0.0, 0.0, FACE_CENTER_Z) + pose.translation
}

/// The rotation vector log(R) (rad; |log R| ≤ π) of a rotation matrix, accurate near the
/// identity and near half turns.
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    // s = sin θ·a, c = cos θ for R = exp(θ·â)
    let s = 0.5
        * Vector3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        );
    let c = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let sn = s.norm();
    let th = sn.atan2(c);
    if c < 0.0 && sn < 1e-3 {
        // near a half turn the antisymmetric part vanishes: the axis from the symmetric part,
        // (R + Rᵀ)/2 − cI = (1 − c)·aaᵀ
        let b = (r + r.transpose()) * 0.5 - Matrix3::identity() * c;
        let k = (0..3)
            .max_by(|&x, &y| b[(x, x)].total_cmp(&b[(y, y)]))
            .expect("three diagonal entries");
        let mut a = b.column(k).into_owned() / (b[(k, k)] * (1.0 - c)).sqrt();
        if a.dot(&s) < 0.0 {
            a = -a;
        }
        return a * th;
    }
    let f = if sn < 1e-8 {
        1.0 + sn * sn / 6.0
    } else {
        th / sn
    };
    s * f
}

/// The distance d²(a, b) = |p_a − p_b|² + ℓ²·|log(R_aᵀR_b)|² (m²) of the module docs.
pub fn distance2(a: &Pose, b: &Pose, rotation_length: f64) -> f64 {
    let phi = so3_log(&(a.rotation.transpose() * b.rotation));
    (grasp_centre(a) - grasp_centre(b)).norm_squared()
        + rotation_length * rotation_length * phi.norm_squared()
}

/// The median-heuristic bandwidth med_{i<j} d²(i, j) / ln(N + 1) (m²), at least
/// [`MIN_BANDWIDTH`]; the median of an even count is the mean of the middle two.
pub fn median_bandwidth(poses: &[Pose], rotation_length: f64) -> f64 {
    let n = poses.len();
    let mut d2: Vec<f64> = Vec::with_capacity(n * n.saturating_sub(1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            d2.push(distance2(&poses[i], &poses[j], rotation_length));
        }
    }
    if d2.is_empty() {
        return MIN_BANDWIDTH;
    }
    d2.sort_by(f64::total_cmp);
    let m = d2.len();
    let med = if m % 2 == 1 {
        d2[m / 2]
    } else {
        0.5 * (d2[m / 2 - 1] + d2[m / 2])
    };
    let h = med / ((n + 1) as f64).ln();
    if h.is_finite() {
        h.max(MIN_BANDWIDTH)
    } else {
        MIN_BANDWIDTH
    }
}

/// The SVGD direction φ_i of every particle (module docs), in its own grasp-centre frame (the
/// twist (ω, v), rad and m per unit ε), from ∇log p at each particle (`grad_log_p[j]`: the
/// covector ∂log p/∂ξ in particle j's grasp-centre frame) and the bandwidth `h` (m²).
pub fn directions(
    poses: &[Pose],
    grad_log_p: &[[f64; 6]],
    h: f64,
    rotation_length: f64,
) -> Vec<[f64; 6]> {
    let n = poses.len();
    assert_eq!(grad_log_p.len(), n, "one gradient per particle");
    if n == 0 {
        return Vec::new();
    }
    let l2 = rotation_length * rotation_length;
    // positions relative to their mean (translation invariance; no cancellation against a
    // large offset of the object frame)
    let centres: Vec<Vector3<f64>> = poses.iter().map(grasp_centre).collect();
    let mean = centres.iter().fold(Vector3::zeros(), |a, c| a + c) / n as f64;
    // kernel matrix K (symmetric) and the object-frame rotation vectors w_ij from R_i to R_j
    // (w_ji = −w_ij), one matrix per component
    let mut k = DMatrix::<f64>::identity(n, n);
    let mut w = [
        DMatrix::<f64>::zeros(n, n),
        DMatrix::<f64>::zeros(n, n),
        DMatrix::<f64>::zeros(n, n),
    ];
    for i in 0..n {
        for j in i + 1..n {
            let phi = so3_log(&(poses[i].rotation.transpose() * poses[j].rotation));
            let d2 = (centres[i] - centres[j]).norm_squared() + l2 * phi.norm_squared();
            let kij = (-d2 / h).exp();
            k[(i, j)] = kij;
            k[(j, i)] = kij;
            let wij = poses[i].rotation * phi;
            for (c, wc) in w.iter_mut().enumerate() {
                wc[(i, j)] = wij[c];
                wc[(j, i)] = -wij[c];
            }
        }
    }
    // M⁻¹∇log p in the object frame (rows: particles; columns: ω then v)
    let g = DMatrix::<f64>::from_fn(n, 6, |j, a| {
        let gj = &grad_log_p[j];
        let r = &poses[j].rotation;
        if a < 3 {
            (0..3).map(|b| r[(a, b)] * gj[b]).sum::<f64>() / l2
        } else {
            (0..3).map(|b| r[(a - 3, b)] * gj[3 + b]).sum::<f64>()
        }
    });
    let p = DMatrix::<f64>::from_fn(n, 3, |i, c| centres[i][c] - mean[c]);
    let drive = &k * &g;
    let kp = &k * &p;
    let ksum = k.column_sum();
    let kw: Vec<_> = w
        .iter()
        .map(|wc| k.component_mul(wc).column_sum())
        .collect();
    let (a, inv_n) = (2.0 / h, 1.0 / n as f64);
    (0..n)
        .map(|i| {
            // Σ_j M⁻¹∇_{x_j} k(x_j, x_i): rotation −(2/h)·Σ_j k_ij w_ij (the metric's ℓ² cancels
            // the distance's), translation (2/h)·Σ_j k_ij (p_i − p_j)
            let om = Vector3::from_fn(|c, _| (drive[(i, c)] - a * kw[c][i]) * inv_n);
            let v = Vector3::from_fn(|c, _| {
                (drive[(i, 3 + c)] + a * (ksum[i] * p[(i, c)] - kp[(i, c)])) * inv_n
            });
            let rt = poses[i].rotation.transpose();
            let (om, v) = (rt * om, rt * v);
            [om.x, om.y, om.z, v.x, v.y, v.z]
        })
        .collect()
}

/// ‖ξ‖_M = sqrt(ℓ²|ω|² + |v|²) (m).
fn metric_norm(xi: &[f64; 6], rotation_length: f64) -> f64 {
    let l2 = rotation_length * rotation_length;
    (l2 * (xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2])
        + xi[3] * xi[3]
        + xi[4] * xi[4]
        + xi[5] * xi[5])
        .sqrt()
}

/// Single-linkage clusters at `radius` (m) in the distance d: a mode id per pose, numbered
/// by first appearance.
pub fn cluster(poses: &[Pose], radius: f64, rotation_length: f64) -> Vec<usize> {
    let n = poses.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let r2 = radius * radius;
    for i in 0..n {
        for j in i + 1..n {
            if distance2(&poses[i], &poses[j], rotation_length) <= r2 {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                if a != b {
                    // the smaller index stays the root
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
    }
    let mut id_of_root: Vec<Option<usize>> = vec![None; n];
    let mut next = 0;
    (0..n)
        .map(|i| {
            let r = root(&mut parent, i);
            *id_of_root[r].get_or_insert_with(|| {
                next += 1;
                next - 1
            })
        })
        .collect()
}

/// Q and ∂Q/∂ξ when finite.
fn finite(e: Answer) -> Answer {
    e.filter(|(q, g)| q.is_finite() && g.iter().all(|x| x.is_finite()))
}

/// Six independent standard normal draws (Box–Muller).
fn normals6(rng: &mut StreamRng) -> [f64; 6] {
    let mut z = [0.0; 6];
    for pair in z.chunks_mut(2) {
        // u1 in (0, 1], so that its logarithm is finite
        let u1 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        pair[0] = r * t.cos();
        pair[1] = r * t.sin();
    }
    z
}

/// Runs SVGD from `starts` (module docs). `oracle` answers, for each pose of its argument,
/// Q and ∂Q/∂ξ (in the pose's grasp-centre frame), or `None` for an invalid grasp.
///
/// Panics if `cfg` fails [`SvgdConfig::check`] or the oracle answers a different number of
/// poses than it was asked.
pub fn run_svgd<F>(
    starts: &[Pose],
    direction: Direction,
    cfg: &SvgdConfig,
    mut oracle: F,
) -> SvgdResult
where
    F: FnMut(&[Pose]) -> Vec<Answer>,
{
    if let Err(e) = cfg.check() {
        panic!("invalid SVGD configuration: {e}");
    }
    let s = direction.sign();
    let l = cfg.rotation_length;
    let mut calls = 0usize;
    let mut evaluations = 0usize;
    let mut ask = |poses: &[Pose]| -> Vec<Answer> {
        calls += 1;
        evaluations += poses.len();
        let out = oracle(poses);
        assert_eq!(out.len(), poses.len(), "the oracle answers every pose");
        out.into_iter().map(finite).collect()
    };
    let first = if starts.is_empty() {
        Vec::new()
    } else {
        ask(starts)
    };
    let mut particles: Vec<Particle> = starts
        .iter()
        .zip(&first)
        .map(|(p, e)| {
            let q = e.map_or(f64::NAN, |e| e.0);
            Particle {
                start: *p,
                pose: *p,
                valid_start: e.is_some(),
                q_before: q,
                q_after: q,
                q_history: vec![q],
                moved: false,
                blocked: 0,
                mode: None,
            }
        })
        .collect();
    // the valid particles: index, and Q and ∂Q/∂ξ at the current pose
    let active: Vec<usize> = (0..starts.len()).filter(|&i| first[i].is_some()).collect();
    let mut grads: Vec<[f64; 6]> = active.iter().map(|&i| first[i].expect("valid").1).collect();
    let mut poses: Vec<Pose> = active.iter().map(|&i| starts[i]).collect();
    let mean_q = if active.is_empty() {
        f64::NAN
    } else {
        active
            .iter()
            .map(|&i| particles[i].q_before.abs())
            .sum::<f64>()
            / active.len() as f64
    };
    let tau = cfg.temperature * mean_q.max(f64::MIN_POSITIVE);
    let mut bandwidth = Vec::with_capacity(cfg.iterations);
    let mut largest_move = Vec::with_capacity(cfg.iterations);
    // per-particle step sizes (set at the first iteration with a direction) and last directions
    let mut eps: Vec<f64> = vec![cfg.step_size.unwrap_or(f64::NAN); active.len()];
    let mut last: Vec<Option<[f64; 6]>> = vec![None; active.len()];
    let mut noise: Vec<StreamRng> = match cfg.dynamics {
        Dynamics::Svgd => Vec::new(),
        Dynamics::Langevin { seed } => (0..active.len())
            .map(|k| stream(seed, &format!("langevin-{k}")))
            .collect(),
    };
    if !active.is_empty() {
        for _ in 0..cfg.iterations {
            let h = match cfg.dynamics {
                Dynamics::Svgd => cfg.bandwidth.unwrap_or_else(|| median_bandwidth(&poses, l)),
                Dynamics::Langevin { .. } => f64::NAN, // no kernel
            };
            let glp: Vec<[f64; 6]> = grads.iter().map(|g| g.map(|x| -s * x / tau)).collect();
            let phi = match cfg.dynamics {
                Dynamics::Svgd => directions(&poses, &glp, h, l),
                // M⁻¹∇log p at each particle, in its own frame
                Dynamics::Langevin { .. } => glp
                    .iter()
                    .map(|g| std::array::from_fn(|a| g[a] / if a < 3 { l * l } else { 1.0 }))
                    .collect(),
            };
            let norms: Vec<f64> = phi.iter().map(|f| metric_norm(f, l)).collect();
            let longest = norms.iter().copied().fold(0.0, f64::max);
            if eps.iter().any(|e| e.is_nan()) && longest > 0.0 && longest.is_finite() {
                eps.fill(cfg.max_step / longest);
            }
            bandwidth.push(h);
            // trial steps; invalid ones are halved and retried
            let mut pending: Vec<(usize, [f64; 6])> = Vec::new();
            for k in 0..phi.len() {
                if let Some(rng) = noise.get_mut(k) {
                    if !(norms[k].is_finite() && eps[k] > 0.0) {
                        continue;
                    }
                    // Langevin: the fixed ε, the drift capped, the noise √(2ε)·M^(−1/2)·z
                    let cut = (cfg.max_step / (eps[k] * norms[k])).min(1.0);
                    let z = normals6(rng);
                    let sd = (2.0 * eps[k]).sqrt();
                    let xi: [f64; 6] = std::array::from_fn(|a| {
                        eps[k] * cut * phi[k][a] + sd * z[a] / if a < 3 { l } else { 1.0 }
                    });
                    pending.push((k, xi));
                    continue;
                }
                if !(norms[k] > 0.0 && norms[k].is_finite() && eps[k] > 0.0) {
                    continue;
                }
                if let Some(prev) = last[k] {
                    let turn: f64 = (0..6)
                        .map(|a| prev[a] * phi[k][a] * if a < 3 { l * l } else { 1.0 })
                        .sum();
                    eps[k] *= if turn < 0.0 { 0.5 } else { STEP_GROWTH };
                }
                eps[k] = eps[k].min(cfg.max_step / norms[k]);
                last[k] = Some(phi[k]);
                pending.push((k, phi[k].map(|x| eps[k] * x)));
            }
            let mut moved = 0.0f64;
            for _ in 0..=cfg.max_backtracks {
                if pending.is_empty() {
                    break;
                }
                let trial: Vec<Pose> = pending
                    .iter()
                    .map(|(k, xi)| apply_twist(&poses[*k], xi))
                    .collect();
                let answers = ask(&trial);
                let mut still = Vec::new();
                for (((k, xi), pose), e) in pending.into_iter().zip(trial).zip(answers) {
                    match e {
                        Some((q, g)) => {
                            moved = moved.max(metric_norm(&xi, l));
                            poses[k] = pose;
                            grads[k] = g;
                            let p = &mut particles[active[k]];
                            p.q_after = q;
                            p.moved = true;
                        }
                        None => still.push((k, xi.map(|x| 0.5 * x))),
                    }
                }
                pending = still;
            }
            for (k, _) in pending {
                particles[active[k]].blocked += 1;
            }
            largest_move.push(moved);
            for &i in &active {
                let q = particles[i].q_after;
                particles[i].q_history.push(q);
            }
        }
    }
    let modes = cluster(&poses, cfg.mode_radius, l);
    for (k, &i) in active.iter().enumerate() {
        particles[i].pose = poses[k];
        particles[i].mode = Some(modes[k]);
    }
    SvgdResult {
        direction,
        particles,
        temperature: if active.is_empty() { f64::NAN } else { tau },
        bandwidth,
        largest_move,
        n_modes: modes.iter().max().map_or(0, |m| m + 1),
        oracle_calls: calls,
        evaluations,
    }
}

impl<'a> Planner<'a> {
    /// SVGD over grasp poses of `ctx`'s object from `starts` in `direction`, with the network's
    /// Q and ∂Q/∂ξ; a pose is valid when [`check_gripper`] accepts it and its graph has contact
    /// edges on both pads (as [`Planner::validate`]).
    pub fn svgd(
        &self,
        ctx: &ObjectContext,
        starts: &[Pose],
        direction: Direction,
        cfg: &SvgdConfig,
    ) -> SvgdResult {
        run_svgd(starts, direction, cfg, |poses| {
            poses
                .iter()
                .map(|pose| {
                    check_gripper(ctx, pose).ok()?;
                    let g = self.gradient(ctx, pose).ok()?;
                    Some((g.q, g.dq_dxi))
                })
                .collect()
        })
    }
}

impl Planner<'_> {
    /// [`Planner::svgd`] reported as refinements, one per start in order, as
    /// [`Planner::refine`] reports them: a particle whose predicted gain over its start, in
    /// `direction`, is below the planner's [`crate::refine::RefineConfig::min_gain`] (or that
    /// ended worse) is refused and given back at its start; `accepted` says per iteration
    /// whether the particle's Q changed. Returns the run too (its modes are of the particles
    /// before any refusal).
    pub fn svgd_refine(
        &self,
        ctx: &ObjectContext,
        starts: &[Pose],
        direction: Direction,
        cfg: &SvgdConfig,
    ) -> (Vec<Refinement>, SvgdResult) {
        let run = self.svgd(ctx, starts, direction, cfg);
        let out = run
            .particles
            .iter()
            .map(|p| {
                let accepted: Vec<bool> = p.q_history.windows(2).map(|w| w[1] != w[0]).collect();
                let status = if !p.valid_start {
                    let e = match self.validate(ctx, &p.start) {
                        Err(e) => e,
                        // a valid grasp the network answers with a non-finite Q or gradient
                        Ok(_) => crate::refine::Invalid::NonFiniteQ,
                    };
                    RefineStatus::InvalidStart(e)
                } else if !p.moved || p.pose == p.start {
                    RefineStatus::Unchanged
                } else {
                    self.verdict(direction, p.q_before, p.q_after)
                };
                let kept = matches!(status, RefineStatus::Refined);
                let pose = if kept { p.pose } else { p.start };
                let valid = !matches!(status, RefineStatus::InvalidStart(_));
                Refinement {
                    direction,
                    q_before: p.q_before,
                    q_after: if kept { p.q_after } else { p.q_before },
                    pose,
                    finger_q: if valid {
                        check_gripper(ctx, &pose).unwrap_or([f64::NAN; 2])
                    } else {
                        [f64::NAN; 2]
                    },
                    contacts: if valid {
                        nearest_contacts(ctx, &pose)
                    } else {
                        [f64::NAN; 6]
                    },
                    q_history: p.q_history.clone(),
                    accepted,
                    forward_passes: 0,
                    status,
                }
            })
            .collect();
        (out, run)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::rng::{RngExt, StreamRng, stream};
    use nalgebra::Rotation3;

    const L: f64 = 0.02;

    /// The pose whose grasp centre is `centre` (m) and rotation `r`.
    fn pose_at(centre: Vector3<f64>, r: Matrix3<f64>) -> Pose {
        Pose {
            rotation: r,
            translation: centre - r * Vector3::new(0.0, 0.0, FACE_CENTER_Z),
        }
    }

    fn rot(w: [f64; 3]) -> Matrix3<f64> {
        Rotation3::new(Vector3::from(w)).into_inner()
    }

    fn uniform(rng: &mut StreamRng, a: f64) -> f64 {
        a * (2.0 * rng.random::<f64>() - 1.0)
    }

    fn random_poses(n: usize, rng: &mut StreamRng) -> Vec<Pose> {
        let offset = Vector3::new(0.1, -0.2, 0.05);
        (0..n)
            .map(|_| {
                let c = offset + Vector3::from_fn(|_, _| uniform(rng, 0.004));
                let w = [0; 3].map(|_| uniform(rng, 0.15));
                pose_at(c, rot(w))
            })
            .collect()
    }

    /// The SVGD direction by a double loop over particle pairs, with ∇k by central differences
    /// of the kernel in particle j's twist coordinates.
    fn direct_directions(poses: &[Pose], glp: &[[f64; 6]], h: f64, l: f64) -> Vec<[f64; 6]> {
        let n = poses.len();
        let kern = |a: &Pose, b: &Pose| (-distance2(a, b, l) / h).exp();
        (0..n)
            .map(|i| {
                let (mut om, mut v) = (Vector3::zeros(), Vector3::zeros());
                for j in 0..n {
                    let kji = kern(&poses[j], &poses[i]);
                    let mut dk = [0.0; 6];
                    for (a, dka) in dk.iter_mut().enumerate() {
                        let d = if a < 3 { 1e-6 / l } else { 1e-6 };
                        let mut e = [0.0; 6];
                        e[a] = d;
                        let plus = kern(&apply_twist(&poses[j], &e), &poses[i]);
                        e[a] = -d;
                        let minus = kern(&apply_twist(&poses[j], &e), &poses[i]);
                        *dka = (plus - minus) / (2.0 * d);
                    }
                    let r = poses[j].rotation;
                    let t = |x: &[f64; 6], o: usize| Vector3::new(x[o], x[o + 1], x[o + 2]);
                    om += r * (t(&glp[j], 0) * kji + t(&dk, 0)) / (l * l);
                    v += r * (t(&glp[j], 3) * kji + t(&dk, 3));
                }
                let rt = poses[i].rotation.transpose();
                let (om, v) = (rt * om / n as f64, rt * v / n as f64);
                [om.x, om.y, om.z, v.x, v.y, v.z]
            })
            .collect()
    }

    #[test]
    fn svgd_matrix_directions_match_the_direct_double_loop() {
        let mut rng = stream(11, "svgd-directions");
        let poses = random_poses(7, &mut rng);
        let h = median_bandwidth(&poses, L);
        let random: Vec<[f64; 6]> = (0..7)
            .map(|_| {
                std::array::from_fn(|a| uniform(&mut rng, if a < 3 { 300.0 * L } else { 300.0 }))
            })
            .collect();
        for (name, glp) in [("repulsion only", vec![[0.0; 6]; 7]), ("full", random)] {
            let fast = directions(&poses, &glp, h, L);
            let slow = direct_directions(&poses, &glp, h, L);
            let scale = slow.iter().map(|f| metric_norm(f, L)).fold(0.0, f64::max);
            assert!(scale > 1.0, "{name}: a non-trivial direction ({scale})");
            for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                let diff: [f64; 6] = std::array::from_fn(|k| a[k] - b[k]);
                let err = metric_norm(&diff, L);
                eprintln!(
                    "{name} particle {i}: ‖φ‖_M {:.4e}, error {err:.2e}",
                    metric_norm(b, L)
                );
                assert!(err <= 1e-6 * scale, "{name} particle {i}: {a:?} vs {b:?}");
            }
        }
    }

    /// ∂|log(R_iᵀR_j·exp(ω̂))|²/∂ω at ω = 0 is 2·log(R_iᵀR_j).
    #[test]
    fn svgd_rotation_kernel_gradient_is_twice_the_log() {
        let mut rng = stream(5, "svgd-log-gradient");
        for _ in 0..20 {
            let ri = rot([0; 3].map(|_| uniform(&mut rng, 1.5)));
            let rj = rot([0; 3].map(|_| uniform(&mut rng, 1.5)));
            let phi = so3_log(&(ri.transpose() * rj));
            assert!(phi.norm() < 3.0, "away from the half turn: {}", phi.norm());
            let f = |w: Vector3<f64>| {
                so3_log(&(ri.transpose() * rj * Rotation3::new(w).into_inner())).norm_squared()
            };
            let d = 1e-6;
            for a in 0..3 {
                let e = Vector3::from_fn(|k, _| if k == a { d } else { 0.0 });
                let fd = (f(e) - f(-e)) / (2.0 * d);
                assert!(
                    (fd - 2.0 * phi[a]).abs() <= 1e-7 * (1.0 + phi.norm()),
                    "component {a}: {fd} vs {}",
                    2.0 * phi[a]
                );
            }
        }
    }

    #[test]
    fn svgd_log_inverts_the_exponential_from_zero_to_a_half_turn() {
        for th in [
            0.0,
            1e-10,
            1e-5,
            0.3,
            2.0,
            3.0,
            std::f64::consts::PI - 1e-5,
            std::f64::consts::PI - 1e-9,
        ] {
            let axis = Vector3::new(0.3, -0.8, 0.52).normalize();
            let w = axis * th;
            let got = so3_log(&rot([w.x, w.y, w.z]));
            assert!((got - w).norm() <= 1e-9, "θ {th}: {got:?} vs {w:?}");
        }
    }

    #[test]
    fn svgd_median_bandwidth_by_hand() {
        let id = Matrix3::identity();
        let at = |x: f64| pose_at(Vector3::new(x, 0.2, -0.1), id);
        // three pairs: d² = 1, 9, 4 mm² → median 4 mm², over ln 4
        let h = median_bandwidth(&[at(0.0), at(0.001), at(0.003)], L);
        assert!((h - 4e-6 / 4f64.ln()).abs() <= 1e-18, "{h}");
        // four particles, six pairs 1, 4, 6, 3, 5, 2 mm → d² 1, 4, 9, 16, 25, 36 mm²: the
        // median is the mean of the middle two, 12.5 mm², over ln 5
        let h = median_bandwidth(&[at(0.0), at(0.001), at(0.004), at(0.006)], L);
        assert!((h - 12.5e-6 / 5f64.ln()).abs() <= 1e-18, "{h}");
        // the same centre, turned by 0.1 rad: d² = ℓ²·0.01
        let turned = pose_at(Vector3::new(0.0, 0.2, -0.1), rot([0.0, 0.0, 0.1]));
        let h = median_bandwidth(&[at(0.0), turned], L);
        assert!((h - L * L * 0.01 / 3f64.ln()).abs() <= 1e-15 * h, "{h}");
        // one particle, coincident particles: the floor
        assert_eq!(median_bandwidth(&[at(0.0)], L), MIN_BANDWIDTH);
        assert_eq!(
            median_bandwidth(&[at(0.0), at(0.0), at(0.0)], L),
            MIN_BANDWIDTH
        );
        assert_eq!(median_bandwidth(&[], L), MIN_BANDWIDTH);
    }

    #[test]
    fn svgd_single_linkage_modes_by_hand() {
        let id = Matrix3::identity();
        let at = |x: f64, y: f64| pose_at(Vector3::new(x, y, 0.0), id);
        // chain 0–2–4 (4 mm links), pair 1–3 (3 mm), singleton 5 (6 mm from 4), at r = 5 mm
        let poses = [
            at(0.0, 0.0),
            at(0.0, 0.05),
            at(0.004, 0.0),
            at(0.003, 0.05),
            at(0.008, 0.0),
            at(0.014, 0.0),
        ];
        assert_eq!(cluster(&poses, 0.005, L), vec![0, 1, 0, 1, 0, 2]);
        assert_eq!(cluster(&poses, 0.0039, L), vec![0, 1, 2, 1, 3, 4]);
        assert_eq!(cluster(&poses, 0.0029, L), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(cluster(&poses, 0.1, L), vec![0; 6]);
        // rotation counts through ℓ: 0.2 rad is 4 mm
        let turned = pose_at(Vector3::zeros(), rot([0.2, 0.0, 0.0]));
        assert_eq!(cluster(&[at(0.0, 0.0), turned], 0.0041, L), vec![0, 0]);
        assert_eq!(cluster(&[at(0.0, 0.0), turned], 0.0039, L), vec![0, 1]);
        assert!(cluster(&[], 0.005, L).is_empty());
    }

    /// Two wells in the grasp centre's x at c0 ± a (a = 10 mm), stiff in y, z and in the
    /// rotation about R₀: Q = 1 + ((x² − a²)/a²)² + 10(y² + z²)/a² + 20|log(R₀ᵀR)|² for
    /// (x, y, z) = p − c0.
    struct TwoWells {
        c0: Vector3<f64>,
        r0: Matrix3<f64>,
        a: f64,
    }

    impl TwoWells {
        fn new() -> Self {
            TwoWells {
                c0: Vector3::new(0.02, -0.01, 0.12),
                r0: rot([0.3, -0.2, 0.1]),
                a: 0.01,
            }
        }
        fn eval(&self, pose: &Pose) -> (f64, [f64; 6]) {
            let a2 = self.a * self.a;
            let d = grasp_centre(pose) - self.c0;
            let psi = so3_log(&(self.r0.transpose() * pose.rotation));
            let u = (d.x * d.x - a2) / a2;
            let q = 1.0 + u * u + 10.0 * (d.y * d.y + d.z * d.z) / a2 + 20.0 * psi.norm_squared();
            let grad_p = Vector3::new(4.0 * u * d.x / a2, 20.0 * d.y / a2, 20.0 * d.z / a2);
            let dv = pose.rotation.transpose() * grad_p;
            let dw = psi * 40.0;
            (q, [dw.x, dw.y, dw.z, dv.x, dv.y, dv.z])
        }
        fn oracle(&self) -> impl FnMut(&[Pose]) -> Vec<Answer> + '_ {
            |poses| poses.iter().map(|p| Some(self.eval(p))).collect()
        }
        /// Starts on the +x side of the ridge between the wells, near its top.
        fn starts(&self) -> Vec<Pose> {
            self.starts_seeded(2)
        }
        fn starts_seeded(&self, seed: u64) -> Vec<Pose> {
            let mut rng = stream(seed, "two-wells");
            (0..12)
                .map(|k| {
                    let x = self.a * (0.02 + 0.02 * k as f64);
                    let c = self.c0
                        + Vector3::new(x, uniform(&mut rng, 0.001), uniform(&mut rng, 0.001));
                    let w = Vector3::from_fn(|_, _| uniform(&mut rng, 0.05));
                    pose_at(c, self.r0 * Rotation3::new(w).into_inner())
                })
                .collect()
        }
    }

    #[test]
    fn svgd_two_wells_oracle_gradient_is_exact() {
        let f = TwoWells::new();
        for p in f.starts().iter().take(3) {
            let (_, g) = f.eval(p);
            for i in 0..6 {
                let d = if i < 3 { 1e-7 / L } else { 1e-7 };
                let mut e = [0.0; 6];
                e[i] = d;
                let plus = f.eval(&apply_twist(p, &e)).0;
                e[i] = -d;
                let minus = f.eval(&apply_twist(p, &e)).0;
                let fd = (plus - minus) / (2.0 * d);
                let scale = if i < 3 { 1.0 / L } else { 1.0 };
                assert!(
                    (fd - g[i]).abs() * scale <= 1e-5 * (1.0 + g[i].abs() * scale),
                    "{i}: {fd} vs {}",
                    g[i]
                );
            }
        }
    }

    /// Plain descent −α·M⁻¹∇J per particle (capped at `max_step`), for comparison.
    fn descend(
        f: &TwoWells,
        starts: &[Pose],
        steps: usize,
        alpha: f64,
        max_step: f64,
    ) -> Vec<Pose> {
        starts
            .iter()
            .map(|s| {
                let mut p = *s;
                for _ in 0..steps {
                    let (_, g) = f.eval(&p);
                    let mut xi: [f64; 6] =
                        std::array::from_fn(|i| -alpha * g[i] / if i < 3 { L * L } else { 1.0 });
                    let n = metric_norm(&xi, L);
                    if n > max_step {
                        xi = xi.map(|x| x * max_step / n);
                    }
                    p = apply_twist(&p, &xi);
                }
                p
            })
            .collect()
    }

    /// From starts on one side of the ridge, the repulsion carries some particles over it:
    /// SVGD ends in both wells, two modes, while descent from the same starts ends in one.
    #[test]
    fn svgd_finds_both_wells_where_descent_finds_one() {
        let f = TwoWells::new();
        let cfg = SvgdConfig {
            iterations: 100,
            temperature: 0.1,
            ..SvgdConfig::default()
        };
        // the well (0: −x, 1: +x) whose minimum is within 4 mm of the grasp centre
        let well = |p: &Pose| {
            let d = grasp_centre(p) - f.c0;
            let a = Vector3::new(f.a, 0.0, 0.0);
            if (d - a).norm() < 0.004 {
                Some(1)
            } else if (d + a).norm() < 0.004 {
                Some(0)
            } else {
                None
            }
        };
        for seed in 0..4 {
            let starts = f.starts_seeded(seed);
            assert!(starts.iter().all(|p| (grasp_centre(p) - f.c0).x > 0.0));
            let r = run_svgd(&starts, Direction::Minimize, &cfg, f.oracle());
            for (i, p) in r.particles.iter().enumerate() {
                let d = grasp_centre(&p.pose) - f.c0;
                eprintln!(
                    "seed {seed} particle {i}: x {:+.2} mm y {:+.2} mm z {:+.2} mm, \
                     rotation {:.3} rad, Q {:.3} → {:.3}, mode {:?}",
                    d.x * 1e3,
                    d.y * 1e3,
                    d.z * 1e3,
                    so3_log(&(f.r0.transpose() * p.pose.rotation)).norm(),
                    p.q_before,
                    p.q_after,
                    p.mode
                );
            }
            let wells: Vec<usize> = r
                .particles
                .iter()
                .map(|p| well(&p.pose).expect("every particle ends in a well"))
                .collect();
            let count = |w: usize| wells.iter().filter(|&&x| x == w).count();
            assert!(
                count(0) >= 2 && count(1) >= 2,
                "seed {seed}: both wells hold particles ({} and {})",
                count(0),
                count(1)
            );
            assert_eq!(r.n_modes, 2, "seed {seed}");
            for (p, w) in r.particles.iter().zip(&wells) {
                let first = wells.iter().position(|x| x == w).unwrap();
                assert_eq!(
                    p.mode, r.particles[first].mode,
                    "seed {seed}: one mode per well"
                );
            }
            assert!(
                *r.largest_move.last().unwrap() < 1e-4,
                "seed {seed}: settled ({:?})",
                &r.largest_move[r.largest_move.len() - 3..]
            );
            assert!(
                r.particles
                    .iter()
                    .all(|p| p.moved && p.q_history.len() == cfg.iterations + 1)
            );
            // descent from the same starts: every particle in the +x well, one mode
            let ends = descend(&f, &starts, cfg.iterations, 2e-6, cfg.max_step);
            assert!(
                ends.iter().all(|p| well(p) == Some(1)),
                "seed {seed}: descent ends at +x"
            );
            let modes = cluster(&ends, cfg.mode_radius, L);
            assert_eq!(
                modes.iter().max(),
                Some(&0),
                "seed {seed}: descent gives one mode"
            );
            // the best per mode: one particle per well
            let best = r.best_per_mode();
            assert_eq!(best.len(), 2);
            assert_ne!(wells[best[0]], wells[best[1]]);
        }
    }

    /// Langevin dynamics from the same one-sided starts: the noise carries particles over the
    /// ridge into the other well (where descent never goes), each particle on its own; a seed
    /// gives the same run bit for bit, another seed another run.
    #[test]
    fn svgd_langevin_crosses_the_ridge_and_is_seeded() {
        let f = TwoWells::new();
        let cfg = |seed| SvgdConfig {
            iterations: 300,
            temperature: 0.1,
            step_size: Some(5e-7),
            dynamics: Dynamics::Langevin { seed },
            ..SvgdConfig::default()
        };
        let starts = f.starts();
        assert!(starts.iter().all(|p| (grasp_centre(p) - f.c0).x > 0.0));
        for seed in 0..4 {
            let r = run_svgd(&starts, Direction::Minimize, &cfg(seed), f.oracle());
            let xs: Vec<f64> = r
                .particles
                .iter()
                .map(|p| (grasp_centre(&p.pose) - f.c0).x)
                .collect();
            eprintln!(
                "seed {seed}: x (mm) {:.1?}, modes {}",
                xs.iter().map(|x| x * 1e3).collect::<Vec<_>>(),
                r.n_modes
            );
            let (minus, plus) = (
                xs.iter().filter(|&&x| x < 0.0).count(),
                xs.iter().filter(|&&x| x > 0.0).count(),
            );
            assert!(
                minus >= 2 && plus >= 2,
                "seed {seed}: {minus} at −x, {plus} at +x"
            );
            assert!(r.n_modes >= 2, "seed {seed}");
            assert!(r.particles.iter().all(|p| p.moved));
            let again = run_svgd(&starts, Direction::Minimize, &cfg(seed), f.oracle());
            assert_eq!(format!("{r:?}"), format!("{again:?}"), "seed {seed}");
            let other = run_svgd(&starts, Direction::Minimize, &cfg(seed + 10), f.oracle());
            assert_ne!(r.particles[0].pose, other.particles[0].pose, "seed {seed}");
        }
    }

    /// Langevin dynamics samples the target: in a quadratic well Q = 1 + k|p − c|²/a² + 20|ψ|²,
    /// p(T) ∝ exp(−Q/τ) is Gaussian in the grasp centre with variance τa²/(2k) per axis; 200
    /// particles started at the centre spread to it (the small fixed ε biases it by ~3 %).
    #[test]
    fn svgd_langevin_samples_a_quadratic_well_at_its_variance() {
        let (c0, r0, a, k) = (
            Vector3::new(0.01, 0.0, 0.1),
            rot([0.2, 0.1, -0.3]),
            0.01,
            10.0,
        );
        let oracle = |poses: &[Pose]| -> Vec<Answer> {
            poses
                .iter()
                .map(|p| {
                    let d = grasp_centre(p) - c0;
                    let psi = so3_log(&(r0.transpose() * p.rotation));
                    let q = 1.0 + k * d.norm_squared() / (a * a) + 20.0 * psi.norm_squared();
                    let dv = p.rotation.transpose() * (d * (2.0 * k / (a * a)));
                    let dw = psi * 40.0;
                    Some((q, [dw.x, dw.y, dw.z, dv.x, dv.y, dv.z]))
                })
                .collect()
        };
        let starts = vec![pose_at(c0, r0); 200];
        let cfg = SvgdConfig {
            iterations: 400,
            temperature: 0.1, // τ = 0.1 (Q = 1 at the starts)
            step_size: Some(2.5e-8),
            dynamics: Dynamics::Langevin { seed: 3 },
            ..SvgdConfig::default()
        };
        let r = run_svgd(&starts, Direction::Minimize, &cfg, oracle);
        let want = 0.1 * a * a / (2.0 * k);
        for axis in 0..3 {
            let x: Vec<f64> = r
                .particles
                .iter()
                .map(|p| (grasp_centre(&p.pose) - c0)[axis])
                .collect();
            let mean = x.iter().sum::<f64>() / x.len() as f64;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (x.len() - 1) as f64;
            eprintln!(
                "axis {axis}: mean {:.3} mm, variance / target {:.3}",
                mean * 1e3,
                var / want
            );
            // 200 samples: the variance's standard error is 10 %
            assert!(
                (var / want - 1.0).abs() < 0.3,
                "axis {axis}: {}",
                var / want
            );
            assert!(
                mean.abs() < 4.0 * (want / 200.0).sqrt(),
                "axis {axis}: mean {mean}"
            );
        }
        assert!(r.bandwidth.iter().all(|h| h.is_nan()), "no kernel");
    }

    #[test]
    fn svgd_is_reproducible_bit_for_bit() {
        let f = TwoWells::new();
        let starts = f.starts();
        let cfg = SvgdConfig {
            iterations: 20,
            temperature: 0.3,
            ..SvgdConfig::default()
        };
        let a = run_svgd(&starts, Direction::Minimize, &cfg, f.oracle());
        let b = run_svgd(&starts, Direction::Minimize, &cfg, f.oracle());
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert!(a.particles.iter().any(|p| p.pose != p.start));
    }

    /// Starts the first of which is invalid; the rest press against a wall at x = c0 + 5 mm
    /// beyond which poses are invalid (the +x well lies behind it).
    #[test]
    fn svgd_invalid_poses_are_a_barrier() {
        let f = TwoWells::new();
        let wall = f.c0.x + 0.005;
        let mut starts = f.starts();
        starts[0] = pose_at(f.c0 + Vector3::new(0.02, 0.0, 0.0), f.r0);
        let valid = |p: &Pose| grasp_centre(p).x <= wall;
        let mut asked = 0usize;
        let cfg = SvgdConfig {
            iterations: 40,
            temperature: 0.05,
            ..SvgdConfig::default()
        };
        let r = run_svgd(&starts, Direction::Minimize, &cfg, |poses| {
            asked += poses.len();
            poses.iter().map(|p| valid(p).then(|| f.eval(p))).collect()
        });
        assert_eq!(r.evaluations, asked);
        let first = &r.particles[0];
        assert!(!first.valid_start && first.mode.is_none() && !first.moved);
        assert_eq!(first.pose, starts[0]);
        assert!(first.q_before.is_nan() && first.q_history.len() == 1);
        for p in &r.particles[1..] {
            assert!(p.valid_start && p.mode.is_some());
            assert!(valid(&p.pose), "stays on the valid side");
            assert_eq!(p.q_history.len(), cfg.iterations + 1);
            assert_eq!(p.q_history.last(), Some(&p.q_after));
            assert_eq!(
                f.eval(&p.pose).0,
                p.q_after,
                "Q is the oracle's at the final pose"
            );
        }
        // particles were pushed towards the +x well and stopped at the wall
        let nearest = r.particles[1..]
            .iter()
            .map(|p| wall - grasp_centre(&p.pose).x)
            .fold(f64::INFINITY, f64::min);
        assert!(
            nearest < 0.0005,
            "a particle is within 0.5 mm of the wall ({nearest})"
        );
        assert!(
            r.particles.iter().any(|p| p.blocked > 0),
            "some step was refused"
        );
        assert_eq!(r.bandwidth.len(), cfg.iterations);
        assert!(r.oracle_calls > cfg.iterations);
    }

    #[test]
    fn svgd_handles_no_valid_particle_and_a_single_one() {
        let f = TwoWells::new();
        let none = run_svgd(
            &f.starts(),
            Direction::Maximize,
            &SvgdConfig::default(),
            |p| vec![None; p.len()],
        );
        assert_eq!(none.n_modes, 0);
        assert!(none.bandwidth.is_empty() && none.particles.iter().all(|p| p.pose == p.start));
        let one = f.starts()[3..4].to_vec();
        let cfg = SvgdConfig {
            iterations: 200,
            ..SvgdConfig::default()
        };
        let r = run_svgd(&one, Direction::Minimize, &cfg, f.oracle());
        // a single particle is plain gradient descent: it reaches the nearest well
        let d = grasp_centre(&r.particles[0].pose) - f.c0;
        assert!((d - Vector3::new(f.a, 0.0, 0.0)).norm() < 1e-4, "{d:?}");
        assert!(r.bandwidth.iter().all(|&h| h == MIN_BANDWIDTH));
        assert_eq!(r.particles[0].mode, Some(0));
        assert!(
            SvgdConfig {
                temperature: 0.0,
                ..SvgdConfig::default()
            }
            .check()
            .is_err()
        );
    }

    /// The network-backed run on a small untrained model: valid grasps throughout, Q and its
    /// history as the planner computes them, the invalid start left alone.
    #[test]
    fn svgd_with_the_network_keeps_grasps_valid() {
        use crate::refine::{Objective, RefineConfig};
        use crate::test_fixtures::{cube, cube_grasp};
        use defgrasp_nn::config::{ModelConfig, Preset};
        use defgrasp_nn::net::GraspNet;
        use tch::{Device, Kind};
        let _rng = crate::test_rng();
        tch::manual_seed(7);
        let mut mc = ModelConfig::preset(Preset::Small);
        mc.latent = 16;
        mc.blocks = 3;
        mc.zero_init_residual = false;
        mc.features.log_modulus = true;
        let model = GraspNet::new(mc, Device::Cpu).unwrap();
        let rc = RefineConfig {
            objective: Objective::MeanDeformation,
            kind: Kind::Float,
            ..RefineConfig::default()
        };
        let planner = Planner::new(&model, rc.clone()).unwrap();
        let ctx = ObjectContext::new(&cube(7, 0.006), &rc, Device::Cpu).unwrap();
        let starts = [
            cube_grasp([0.1, 0.05], [0.003, 0.0, 0.002]),
            cube_grasp([0.0, 0.1], [0.0, 0.001, 0.0]),
            cube_grasp([0.12, 0.07], [0.002, -0.001, 0.003]),
            // the open pad inside the cube
            cube_grasp([0.0, 0.0], [0.0, 0.03, 0.0]),
        ];
        let cfg = SvgdConfig {
            iterations: 3,
            max_step: 0.002,
            ..SvgdConfig::default()
        };
        let r = planner.svgd(&ctx, &starts, Direction::Minimize, &cfg);
        assert!(!r.particles[3].valid_start && r.particles[3].pose == starts[3]);
        for p in &r.particles[..3] {
            assert!(p.valid_start, "{:?}", planner.validate(&ctx, &p.start));
            planner.validate(&ctx, &p.pose).unwrap();
            assert_eq!(p.q_history.len(), cfg.iterations + 1);
            let q = planner.gradient(&ctx, &p.pose).unwrap().q;
            assert!(
                (q - p.q_after).abs() <= 1e-6 * q.abs(),
                "{q} vs {}",
                p.q_after
            );
        }
        assert!(r.particles.iter().any(|p| p.moved));
        assert!(
            r.largest_move
                .iter()
                .all(|&m| m <= cfg.max_step * (1.0 + 1e-12))
        );
        assert!(r.temperature > 0.0 && r.oracle_calls > cfg.iterations);
    }
}
