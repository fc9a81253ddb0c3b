//! defgrasp-fem: quasi-static FEM of a force-controlled parallel-jaw squeeze, the ground truth
//! of the pipeline (`femsim` stage).
//!
//! Per load step n the solver minimises over the nodal displacements u and the coupled finger
//! closure s (both pads close by s from first contact)
//!
//! `E_n(u, s) = Ψ_SNH(u) + κ·B(u, s) + D_lag(u, s) + E_lim(s) − F_n·s`
//!
//! where `F_n = F_max·n/N` is the commanded *total* grasp force F_left + F_right (each pad
//! carries F_n/2 at equilibrium, the object floats in zero gravity and only the pads touch it).
//!
//! # Main types
//! - [`FemMesh`]: rest geometry of an `objects` row (D_m⁻¹, volumes, surface weights).
//! - [`LinearSystem`]: the fixed CSC pattern of K_uu (tet adjacency, stored as the lower
//!   triangle of P K Pᵀ in the METIS nested-dissection order) with precomputed scatter slots and
//!   the symbolic Cholesky (faer), built once per mesh and shared by every grasp and modulus on
//!   it.
//! - [`energy::Energy`]: value / gradient / Hessian of one term; [`energy::finite_difference_check`]
//!   is the one checker every energy test calls. Terms: [`elastic::Elastic`],
//!   [`contact::Barrier`], [`contact::Friction`], [`contact::ClosureLimit`], [`contact::Work`].
//! - [`solver::Scene`]: Newton with Schur complement for s, LM shift, CCD bound, Armijo,
//!   quasi-Newton steps on the cached factor, friction lagging and load-step bisection;
//!   [`sim::run_ramp`] runs a ramp on a scene.
//! - [`simulate_grasp`]: one grasp pose → `substeps` [`StepOutput`]s with a [`Status`] each.
//!
//! ```no_run
//! use defgrasp_fem::{FemMesh, LinearSystem, SimParams, simulate_grasp};
//! use defgrasp_grasp::gripper::Pose;
//! let cube = defgrasp_testkit::lattice::box_object("cube", [0.04; 3], [8, 8, 8]);
//! let mesh = FemMesh::new(&cube).unwrap();
//! let system = LinearSystem::new(&mesh, &[]);          // once per mesh
//! let mut pose = Pose::identity();
//! pose.translation.z = -0.085;                          // object between the Franka pads
//! let steps = simulate_grasp(&mesh, &system, &pose, &SimParams::new(5e5));
//! assert_eq!(steps.len(), 50);
//! ```
//!
//! # Model and constants
//! - **Material**: stable Neo-Hookean `Ψ = μ/2(I_C − 3) − μ(J − 1) + λ'/2(J − 1)²`, `μ = μ_L`,
//!   `λ' = λ_L + μ_L` (matches linear elasticity at small strain; [`material`]). Element
//!   Hessians are projected to PSD (negative eigenvalues of the 9×9 ∂²Ψ/∂F² clamped to 0, in
//!   closed form from the twist / flip / scaling eigensystem of isotropic energies,
//!   [`material::Snh::dpdf_projected`]) *on demand*: each Newton solve starts unprojected and
//!   switches to projection after a failed Cholesky, a non-descent direction or a short
//!   line-search step.
//! - **Barrier** (IPC, area-weighted "physical" form): `κ Σ_{i,f} w_if b(d_if)/d̂`,
//!   `b(d) = −(d − d̂)² ln(d/d̂)`, between every surface vertex and each rigid pad, with
//!   `w_if` the lumped rest area of vertex i *facing* pad f (`Σ_t A_t/3 · max(0, −n_t·a_f)`, so
//!   side faces at a sharp edge add no pressure area). **κ = E** (Pa) by default, doubled between
//!   steps while the smallest gap is below 1e-4·d̂. **d̂ = min(1e-3 · bounding-box diagonal,
//!   0.1 · mean surface edge)**. First contact places the closest vertex of each pad at gap 0.9·d̂
//!   (found from the pose by conservative advancement along the closing direction).
//! - **Friction** (IPC lagged smoothed Coulomb): `Σ_k μ λ_k f₀(‖ū_k‖)` with the incremental slip
//!   ū since the start of the load step, **ε_u = 1e-6 m**; λ_k and tangents lagged at the last
//!   converged state (λ_k predicted at the new load by the secant through the last two loaded
//!   equilibria, or scaled by the load ratio after the first step) and re-lagged until
//!   max|Δλ| ≤ 1e-2·max λ (≤ 3 passes). A pass that is not the last stops as soon as
//!   ‖g‖_∞ ≤ 10·tol_force if the forces there already moved by more than that (the next pass
//!   re-solves with them), so only the last pass converges fully. The first step uses λ shared by
//!   facing area among the pad's active vertices.
//! - **Reversing friction contacts**: the exact Hessian of a sliding contact, `μλ/y (I − ûûᵀ)`
//!   in the tangent plane, is flat along the slip, so the quadratic model cannot see the kink of
//!   `‖ū‖` at the anchor: a Newton step that pulls a sliding vertex back overshoots it to the
//!   other side, and the line search then shortens the whole step. For each contact that slides (‖ū‖ ≥ ε_u/2) and whose slip the
//!   step reverses, the missing radial curvature is added, which turns its model into the
//!   majoriser `μλ f₁(y)/y · I` of the smoothed friction, and the step is recomputed. The
//!   addition is a sum of rank-one terms, applied to the factor by the Sherman–Morrison–Woodbury
//!   identity (one extra triangular solve per contact) and kept with the cached factor for the
//!   quasi-Newton steps that follow. It changes the model only: the energy, its gradient and the
//!   convergence tests are the exact ones.
//! - **Finger work and stroke**: `−F_n s` (both fingers close by s: work of F_n/2 on each) and a
//!   closure-limit barrier at the remaining stroke (Franka: 40 mm minus the first-contact closure).
//! - **Newton**: sparse Cholesky (faer supernodal LLᵀ, METIS nested dissection of the vertex
//!   graph, each vertex's 3 DOFs together, symbolic once per mesh; the numeric factor in f32,
//!   refactorised in f64 at the same shift when f32 meets a non-positive pivot, see
//!   [`system::Precision`]: only the search directions use it, energies, gradients, line
//!   searches and convergence tests are f64), LM shift `1e-8·mean diag(K)` in the linear system only (×10 on failure up to 1e-2), Schur
//!   complement for s, exact CCD on flat faces / conservative advancement on fillets keeping 10 %
//!   of every gap, Armijo (c = 1e-4, ≤ 30 halvings, ΔE summed element by element), secant
//!   predictor across load steps, load-increment bisection (≤ 5 levels) on failure.
//! - **Quasi-Newton steps**: an iteration first tries L-BFGS (8 secant pairs, Nocedal & Wright
//!   Alg. 7.4) with the last factorised Newton matrix as its initial Hessian, kept while each
//!   step cuts ‖g‖_∞ by 0.7 within 3 step lengths (1, ½, ¼) and no contact cuts it short;
//!   otherwise the matrix is assembled and factorised afresh. A Newton step shorter than the
//!   displacement tolerance is taken when it lowers ‖g‖_∞ (its energy change is below what the
//!   energy sum resolves).
//! - **Tolerances**: converged when ‖g‖_∞ ≤ 1e-5·F_max (N) on free DOFs and the step
//!   ‖p‖_∞ ≤ 1e-6·(mean edge length) or the Newton decrement −gᵀp ≤ their product; ≤ 100
//!   iterations per lagging pass. How far these tolerances leave a ramp from a tighter
//!   reference (rigid turns of the floating object at contact onset), and what the solver's
//!   shortcuts cost and save, is measured in `docs/femsim-solver.md`.
//!
//! # Outputs
//! - Displacement u per vertex (m) from the pre-contact (rest) position.
//! - **Stress**: per tet Cauchy `σ = (μ/J)FFᵀ + (λ'(J−1) − μ)I`; per vertex the
//!   **current-volume-weighted (J_e V_e) average of the tensors of its adjacent tets, then von
//!   Mises** `sqrt(3/2 s:s)` (tensor-then-von-Mises: smooths peaks slightly compared with
//!   averaging von Mises values).
//! - Finger travel since first contact (= s for both fingers), each pad's normal force Σλ (N),
//!   strain energy (J), Newton iterations.
//! - [`Status`] per row: `ok`, `inverted` (some J ≤ 0), `extreme_compression` (J < 0.2 or > 5),
//!   and terminal flags after which the ramp stops and later rows repeat the last state:
//!   `force_not_reached` (the fingers at the end of their stroke carry over 1 % of the load;
//!   tested first), `lost_contact` (a pad under half its share), `slip` (λ-weighted mean tangential drift
//!   of a pad's contact vertices since first contact > max(0.5 mm, 0.2 · patch diameter); with
//!   μ > 0 only: between frictionless pads that drift is a free rigid motion of the object),
//!   `solver_failure`, `no_contact`, `initial_penetration`, `bad_mesh`.
//!
//! # Validation (unit tests in `validation.rs`)
//! Finite-difference checks of every energy; rigid motions; patch test; frictionless uniaxial
//! compression (small strain and exact finite-strain SNH); Hertz sphere and its mesh
//! refinement (the force–approach curve within 10 % of Hertz on the 18 081-vertex quarter ball);
//! stick vs slip at 0.8× / 1.2× the friction limit; 1 vs 4 threads
//! bit-identical.
//!
//! # Not done
//! Self-contact, pad-edge penetration checks between vertices, and the sliding-fraction / twist
//! slip criteria.

pub mod contact;
pub mod elastic;
pub mod energy;
pub mod material;
pub mod mesh;
pub mod ramps;
pub mod sim;
pub mod solver;
pub mod system;

pub use mesh::{FemMesh, MeshError};
pub use sim::{Gripper, SimParams, Status, StepOutput, simulate_grasp};
pub use system::LinearSystem;

#[cfg(test)]
mod validation;
