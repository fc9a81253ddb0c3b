//! Projected Newton on the incremental potential of one load step, with the finger closure
//! eliminated by a Schur complement, a Levenberg–Marquardt shift in the linear system only,
//! an exact/conservative CCD step bound, backtracking Armijo line search, quasi-Newton steps
//! (L-BFGS on top of the last factorised Newton matrix) while they converge fast, lagged
//! friction passes and load-increment bisection.

use nalgebra::Point3;

use crate::contact::{
    Barrier, ClosureLimit, ContactParams, Friction, FrictionContact, Pad, Reversal, Work,
    tangent_basis,
};
use crate::elastic::Elastic;
use crate::energy::Energy;
use crate::material::Snh;
use crate::mesh::FemMesh;
use crate::system::LinearSystem;

/// Solver tolerances and limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Converged when ‖g‖_∞ ≤ this (N) on free DOFs (default 1e-5 · max force).
    pub tol_force: f64,
    /// … and the Newton step ‖p‖_∞ ≤ this (m) (default 1e-6 · mean edge length), or the
    /// Newton decrement −gᵀp ≤ tol_force · tol_disp, or the last full step was ≤ 1e3 · tol_disp
    /// (quadratic convergence puts the next one below tol_disp); a solve that starts with
    /// ‖g‖_∞ ≤ tol_force (a lagging pass that changed little) takes no step.
    pub tol_disp: f64,
    /// Newton iterations per friction pass.
    pub max_newton: usize,
    /// Friction lagging passes per load step.
    pub max_lag_passes: usize,
    /// Lagging stops when max |Δλ| ≤ this · max λ.
    pub lag_tol: f64,
    /// A lagging pass other than the last stops early, the first time ‖g‖∞ ≤ this ·
    /// `tol_force`, if the normal forces there already differ from the lagged ones by more
    /// than `lag_tol` (the next pass re-solves anyway); 0 never stops early.
    pub lag_early: f64,
    /// Load-increment halvings before giving up.
    pub max_bisections: usize,
    /// Newton iterations for a whole ramp (bounds the cost of a failing grasp).
    pub max_total_newton: usize,
}

impl Settings {
    pub fn new(max_force: f64, h_mean: f64) -> Self {
        Settings {
            tol_force: 1e-5 * max_force.max(1e-3),
            tol_disp: 1e-6 * h_mean,
            max_newton: 100,
            max_lag_passes: 3,
            lag_tol: 1e-2,
            lag_early: 10.0,
            max_bisections: 5,
            max_total_newton: 2000,
        }
    }
}

/// Why a load step failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error("Newton did not converge in {iters} iterations (‖g‖∞ = {residual:e} N)")]
    NotConverged { iters: usize, residual: f64 },
    #[error("line search failed (‖g‖∞ = {residual:e} N)")]
    LineSearch { residual: f64 },
    #[error("Cholesky failed even with the largest regularisation")]
    Factor,
    #[error("contact slipped during the solve")]
    Slip,
}

/// Everything fixed during a ramp.
pub struct Scene<'a> {
    pub mesh: &'a FemMesh,
    pub system: &'a LinearSystem,
    pub material: Snh,
    /// Rigid pads (empty: no contact, s stays 0).
    pub pads: Vec<Pad>,
    /// Contact weight of each surface vertex per pad ([`FemMesh::facing_area`]).
    pub weights: Vec<Vec<f64>>,
    pub contact: ContactParams,
    /// Closure limit (m from first contact), `f64::INFINITY` for none.
    pub s_max: f64,
    /// Nodal external force pattern (3 n_vertices, N), scaled per load step (tests).
    pub external: Option<Vec<f64>>,
    pub settings: Settings,
    /// The last Newton matrix's factor, reused by quasi-Newton steps (see [`Scene::newton`]).
    pub reuse: FactorCache,
}

/// The most recent factorisation of the Newton matrix with its finger coupling (`k_us`, `k_ss`),
/// reused by quasi-Newton steps while they contract the residual fast enough.
#[derive(Default)]
pub struct FactorCache(std::cell::RefCell<Option<Stale>>);

pub struct Stale {
    factor: crate::system::Factor,
    k_us: Vec<f64>,
    k_ss: f64,
    /// `K_uu⁻¹ k_us`, the finger column of the Schur complement.
    z: Vec<f64>,
    /// The curvature added for reversing friction contacts, if any.
    correction: Option<LowRank>,
}

/// A low-rank PSD addition `Σ_k c_k w_k w_kᵀ` to the Newton matrix M, applied to solves with M
/// by the Sherman–Morrison–Woodbury identity: `M'⁻¹ b = M⁻¹ b − Y S⁻¹ Wᵀ M⁻¹ b` with
/// `Y = M⁻¹ W` and `S = C⁻¹ + Wᵀ Y`.
struct LowRank {
    w: Vec<Reversal>,
    y: Vec<Vec<f64>>,
    s_inv: nalgebra::DMatrix<f64>,
}

impl LowRank {
    /// `w_kᵀ p` on the DOFs `[x_vertex, s]`.
    fn wt(r: &Reversal, p: &[f64]) -> f64 {
        let i = 3 * r.vertex;
        r.v[0] * p[i] + r.v[1] * p[i + 1] + r.v[2] * p[i + 2] + r.ws * p[p.len() - 1]
    }

    /// `q ← q − Y S⁻¹ Wᵀ q` (q = M⁻¹ b becomes M'⁻¹ b).
    fn apply(&self, q: &mut [f64]) {
        let t =
            nalgebra::DVector::from_iterator(self.w.len(), self.w.iter().map(|r| Self::wt(r, q)));
        let u = &self.s_inv * t;
        for (yk, uk) in self.y.iter().zip(u.iter()) {
            q.iter_mut().zip(yk).for_each(|(a, b)| *a -= uk * b);
        }
    }
}

/// Quasi-Newton steps are kept while ‖g‖∞ falls at least by this factor per iteration. A fresh
/// Newton matrix costs about as much as ten quasi-Newton iterations, so a slow but steady
/// contraction is still the cheaper way to converge.
const QN_RATE: f64 = 0.7;

/// Step lengths a quasi-Newton step may try (1, ½, ¼) before the matrix is assembled afresh.
const QN_TRIES: usize = 3;

/// Secant pairs kept by the L-BFGS update of the cached matrix.
const LBFGS_MEMORY: usize = 8;

/// The L-BFGS secant pairs `(s, y, 1/yᵀs)` of the steps taken since the cached matrix was
/// factorised, oldest first.
#[derive(Default)]
struct Secants(std::collections::VecDeque<(Vec<f64>, Vec<f64>, f64)>);

impl Secants {
    /// Adds the pair of a step from `(x0, g0)` to `(x1, g1)` if it has positive curvature.
    fn push(&mut self, x0: &[f64], g0: &[f64], x1: &[f64], g1: &[f64]) {
        let s: Vec<f64> = x1.iter().zip(x0).map(|(a, b)| a - b).collect();
        let y: Vec<f64> = g1.iter().zip(g0).map(|(a, b)| a - b).collect();
        let ys = dot(&s, &y);
        if ys > 1e-8 * dot(&s, &s).sqrt() * dot(&y, &y).sqrt() {
            if self.0.len() >= LBFGS_MEMORY {
                self.0.pop_front();
            }
            self.0.push_back((s, y, 1.0 / ys));
        }
    }
}

/// A residual below which a Newton solve asks once whether to stop early, and the question.
type EarlyStop<'a> = (f64, &'a dyn Fn(&[f64]) -> bool);

/// Every term's [`Energy::base`] at one point, in term order.
type Bases = Vec<Vec<f64>>;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The solver state: DOFs `[u, s]` and the barrier stiffness in use.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    pub x: Vec<f64>,
    pub kappa: f64,
    /// No converged contact state yet (friction starts from an area-weighted estimate).
    pub first: bool,
    /// Load (total force, external scale) at which `x` is an equilibrium.
    pub load: (f64, f64),
    /// The previous equilibrium and its load (for the secant predictor).
    pub prev: Option<(Vec<f64>, (f64, f64))>,
    /// Newton iterations spent on this ramp so far.
    pub iterations: usize,
    /// Of those, the ones that assembled and factorised a fresh matrix (the rest are
    /// quasi-Newton steps on the cached factor).
    pub factorizations: usize,
}

impl State {
    pub fn new(mesh: &FemMesh, kappa: f64) -> Self {
        State {
            x: vec![0.0; 3 * mesh.n_vertices() + 1],
            kappa,
            first: true,
            load: (0.0, 0.0),
            prev: None,
            iterations: 0,
            factorizations: 0,
        }
    }
}

/// Checked after every Newton step; returning true aborts the step as a slip.
pub type Monitor<'m> = &'m dyn Fn(&[f64]) -> bool;

fn debug() -> bool {
    static D: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *D.get_or_init(|| std::env::var_os("DEFGRASP_FEM_DEBUG").is_some())
}

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Contact weights of every pad ([`FemMesh::facing_area`] along its closing direction).
pub fn pad_weights(mesh: &FemMesh, pads: &[Pad]) -> Vec<Vec<f64>> {
    pads.iter().map(|p| mesh.facing_area(&p.dir)).collect()
}

impl Scene<'_> {
    pub fn elastic(&self) -> Elastic<'_> {
        Elastic {
            mesh: self.mesh,
            material: self.material,
        }
    }

    pub fn barrier(&self, kappa: f64) -> Barrier<'_> {
        Barrier {
            mesh: self.mesh,
            pads: &self.pads,
            weights: &self.weights,
            kappa,
            dhat: self.contact.dhat,
        }
    }

    pub(crate) fn closure_limit(&self) -> Option<ClosureLimit> {
        if self.s_max.is_finite() && !self.pads.is_empty() {
            // stiff enough to hold 10× the largest load at 10 % of its activation distance
            let dh = (0.1 * self.s_max.abs()).max(self.contact.dhat);
            Some(ClosureLimit {
                s_max: self.s_max,
                kappa: 1e7 * self.settings.tol_force / dh,
                dhat: dh,
            })
        } else {
            None
        }
    }

    /// Friction contacts lagged at `lag` (normal forces and tangents), anchored at `anchor`.
    /// With `estimate = Some(total force)`, λ is the force shared by lumped area among the
    /// active vertices of each pad instead of the barrier force.
    pub fn lag_friction(
        &self,
        lag: &[f64],
        anchor: &[f64],
        kappa: f64,
        estimate: Option<f64>,
    ) -> Vec<FrictionContact> {
        if self.contact.mu == 0.0 || self.pads.is_empty() {
            return Vec::new();
        }
        let b = self.barrier(kappa);
        let s = lag[lag.len() - 1];
        let s0 = anchor[anchor.len() - 1];
        let mut out = Vec::new();
        let mut area = vec![0.0; self.pads.len()];
        for (k, &i) in self.mesh.surface.iter().enumerate() {
            let p = self.mesh.position(lag, i);
            for (f, pad) in self.pads.iter().enumerate() {
                if self.weights[f][k] <= 0.0
                    || pad.shape.sdf_lower_bound(&(p - pad.offset(s))) >= self.contact.dhat
                {
                    continue;
                }
                let g = pad.gap(&p, s);
                if g.d < self.contact.dhat {
                    let lambda = if estimate.is_some() {
                        self.weights[f][k]
                    } else {
                        b.normal_force(k, f, g.d)
                    };
                    area[f] += self.weights[f][k];
                    let anchor_p: Point3<f64> = self.mesh.position(anchor, i);
                    out.push(FrictionContact {
                        vertex: i,
                        pad: f,
                        lambda,
                        tangent: tangent_basis(&g.n),
                        anchor: anchor_p,
                        anchor_s: s0,
                    });
                }
            }
        }
        if let Some(total) = estimate {
            let per_pad = total / self.pads.len() as f64;
            for c in out.iter_mut() {
                c.lambda *= per_pad / area[c.pad];
            }
        }
        out
    }

    fn terms<'s>(
        &'s self,
        kappa: f64,
        contacts: &'s [FrictionContact],
        work: Work<'s>,
        limit: &'s Option<ClosureLimit>,
    ) -> Vec<Box<dyn Energy + 's>> {
        let mut t: Vec<Box<dyn Energy + 's>> = vec![Box::new(self.elastic()), Box::new(work)];
        if !self.pads.is_empty() {
            t.push(Box::new(self.barrier(kappa)));
        }
        if !contacts.is_empty() {
            t.push(Box::new(Friction {
                mesh: self.mesh,
                pads: &self.pads,
                contacts,
                mu: self.contact.mu,
                eps_u: self.contact.eps_u,
            }));
        }
        if let Some(l) = limit {
            t.push(Box::new(ClosureLimit {
                s_max: l.s_max,
                kappa: l.kappa,
                dhat: l.dhat,
            }));
        }
        t
    }

    /// Gradient of the total potential at `x` for total force `force` (reactions at fixed
    /// DOFs are its entries there), with the given friction contacts.
    pub fn gradient(
        &self,
        x: &[f64],
        kappa: f64,
        force: f64,
        ext_scale: f64,
        contacts: &[FrictionContact],
    ) -> Vec<f64> {
        let ext: Option<Vec<f64>> = self
            .external
            .as_ref()
            .map(|f| f.iter().map(|v| v * ext_scale).collect());
        let limit = self.closure_limit();
        let terms = self.terms(
            kappa,
            contacts,
            Work {
                force,
                external: ext.as_deref(),
            },
            &limit,
        );
        let mut g = vec![0.0; x.len()];
        for t in &terms {
            t.gradient(x, &mut g);
        }
        g
    }

    /// One Newton solve with fixed friction contacts. Returns the iterations used.
    ///
    /// An iteration first tries a quasi-Newton step: the cached factor of an earlier Newton
    /// matrix (this solve's, the previous pass's or the previous load step's) as the initial
    /// Hessian of L-BFGS, corrected by the secant pairs of this solve's steps since that matrix
    /// was factorised. Such steps are kept while each cuts ‖g‖∞ by 0.7 (`QN_RATE`), is accepted
    /// at step length 1, ½ or ¼ (`QN_TRIES`) and no contact cuts it short; otherwise the matrix
    /// is assembled and factorised afresh (and cached). Convergence is always judged on the true
    /// gradient.
    pub fn newton(
        &self,
        state: &mut State,
        force: f64,
        ext_scale: f64,
        contacts: &[FrictionContact],
        monitor: Monitor,
    ) -> Result<usize, SolveError> {
        self.newton_until(state, force, ext_scale, contacts, monitor, None)
    }

    /// [`Scene::newton`] that also stops, unconverged, the first time ‖g‖∞ falls below
    /// `early.0` if `early.1` at that point says so (the friction lagging will re-solve).
    fn newton_until(
        &self,
        state: &mut State,
        force: f64,
        ext_scale: f64,
        contacts: &[FrictionContact],
        monitor: Monitor,
        mut early: Option<EarlyStop>,
    ) -> Result<usize, SolveError> {
        let set = &self.settings;
        let n = self.system.n;
        let ext: Option<Vec<f64>> = self
            .external
            .as_ref()
            .map(|f| f.iter().map(|v| v * ext_scale).collect());
        let limit = self.closure_limit();
        let terms = self.terms(
            state.kappa,
            contacts,
            Work {
                force,
                external: ext.as_deref(),
            },
            &limit,
        );
        let barrier = self.barrier(state.kappa);
        let mut project = false;
        let mut g = vec![0.0; n + 1];
        let mut iters = 0;
        let mut ginf = f64::INFINITY;
        let mut last_full_step = f64::INFINITY;
        let mut cache = self.reuse.0.borrow_mut();
        // quasi-Newton steps (the cached factor) until one fails to contract ‖g‖ by QN_RATE
        let mut quasi = cache.is_some();
        let mut last_qn_ginf: Option<f64> = None;
        let mut stall = Stall::default();
        let mut secants = Secants::default();
        // the point and gradient a step was taken from, for its secant pair
        let mut from: Option<(Vec<f64>, Vec<f64>)> = None;
        // the terms' line-search bases at state.x, once known
        let mut bases: Option<Bases> = None;
        while iters < set.max_newton && state.iterations < set.max_total_newton {
            iters += 1;
            state.iterations += 1;
            self.free_gradient(&terms, &state.x, &mut g);
            ginf = inf_norm(&g);
            if !ginf.is_finite() {
                return Err(SolveError::LineSearch { residual: ginf });
            }
            if let Some((x0, g0)) = from.take() {
                secants.push(&x0, &g0, &state.x, &g);
            }
            if let Some((loose, stop)) = early
                && ginf <= loose
            {
                early = None;
                if stop(&state.x) {
                    if debug() {
                        eprintln!("  lagged forces changed: pass stopped at ginf {ginf:.3e}");
                    }
                    return Ok(iters);
                }
            }
            // Already in equilibrium (a lagging pass that changed little), or a full Newton step
            // so short that the next one is ~(‖p‖/h)² h below tol_disp (quadratic convergence).
            if ginf <= set.tol_force && (iters == 1 || last_full_step <= 1e3 * set.tol_disp) {
                state.iterations -= 1;
                return Ok(iters - 1);
            }
            if stall.at_round_off(ginf, set.tol_force) {
                return Ok(iters);
            }
            if let Some(prev) = last_qn_ginf
                && ginf > QN_RATE * prev
            {
                quasi = false;
            }
            last_qn_ginf = None;
            from = Some((state.x.clone(), g.clone()));
            if quasi && let Some(st) = cache.as_ref() {
                match self.quasi_newton_step(
                    st, &secants, state, &g, &terms, &barrier, &limit, &mut bases,
                ) {
                    Some(pinf) => {
                        last_full_step = f64::INFINITY;
                        if ginf <= set.tol_force && pinf <= set.tol_disp {
                            return Ok(iters);
                        }
                        if debug() {
                            eprintln!("  quasi-Newton it {iters} ginf {ginf:.3e}");
                        }
                        last_qn_ginf = Some(ginf);
                        if monitor(&state.x) {
                            return Err(SolveError::Slip);
                        }
                        continue;
                    }
                    None => {
                        quasi = false;
                    }
                }
            }
            // a fresh matrix: the secant pairs that corrected the old one are dropped
            secants.0.clear();
            // assemble and factor (projecting on demand)
            let x = &state.x;
            state.factorizations += 1;
            let (factor, asm) = self.assemble_and_factor(&terms, x, &mut project)?;
            let (mut p, z) = self.newton_direction(&factor, &asm.k_us, asm.k_ss, &g, x, &barrier);
            let correction = self.reversal_correction(contacts, &factor, &asm, &z, x, &p);
            if let Some(c) = &correction {
                c.apply(&mut p);
                if debug() {
                    eprintln!("    {} reversing friction contacts majorised", c.w.len());
                }
            }
            let gp = dot(&g, &p);
            if gp >= 0.0 {
                if !project {
                    project = true;
                    iters -= 1;
                    state.iterations -= 1;
                    continue;
                }
                return Err(SolveError::LineSearch { residual: ginf });
            }
            let pinf = inf_norm(&p);
            if ginf <= set.tol_force
                && (pinf <= set.tol_disp || -gp <= set.tol_force * set.tol_disp)
            {
                return Ok(iters);
            }
            let (accepted, alpha, amax) =
                self.take_step(x, &p, gp, ginf, &terms, &barrier, &limit, &mut bases);
            match accepted {
                Some((xn, next)) => {
                    state.x = xn;
                    bases = next;
                    *cache = Some(Stale {
                        factor,
                        k_us: asm.k_us,
                        k_ss: asm.k_ss,
                        z,
                        correction,
                    });
                    quasi = true;
                }
                None => {
                    if ginf <= 100.0 * set.tol_force {
                        return Ok(iters); // stagnation at round-off
                    }
                    if !project {
                        project = true;
                        continue;
                    }
                    return Err(SolveError::LineSearch { residual: ginf });
                }
            }
            if debug() {
                eprintln!(
                    "  fresh it {iters} ginf {ginf:.3e} alpha {alpha:.3e} amax {amax:.3e} project {project}"
                );
            }
            last_full_step = if alpha == 1.0 { pinf } else { f64::INFINITY };
            if alpha < 0.5 * amax.min(1.0) || amax < 0.5 {
                project = true;
            }
            if monitor(&state.x) {
                return Err(SolveError::Slip);
            }
        }
        Err(SolveError::NotConverged {
            iters,
            residual: ginf,
        })
    }

    /// The gradient at `x` on the free DOFs (zero at fixed DOFs, and at s without pads).
    fn free_gradient(&self, terms: &[Box<dyn Energy + '_>], x: &[f64], g: &mut [f64]) {
        let n = self.system.n;
        g.iter_mut().for_each(|v| *v = 0.0);
        for t in terms {
            t.gradient(x, g);
        }
        for (gi, &f) in g.iter_mut().zip(&self.system.fixed) {
            if f {
                *gi = 0.0;
            }
        }
        if self.pads.is_empty() {
            g[n] = 0.0;
        }
    }

    /// Assembles the Hessian of `terms` at `x` and factors it, with a diagonal shift of up to
    /// 1e-2 of its mean diagonal once the element Hessians are projected to PSD; a factorisation
    /// that fails unprojected switches `project` on and tries again.
    fn assemble_and_factor(
        &self,
        terms: &[Box<dyn Energy + '_>],
        x: &[f64],
        project: &mut bool,
    ) -> Result<(crate::system::Factor, crate::system::Assembly<'_>), SolveError> {
        loop {
            let mut asm = self.system.new_assembly();
            for t in terms {
                t.hessian(x, *project, &mut asm);
            }
            let mean = self.system.mean_diagonal(&asm.values).abs().max(1e-300);
            let mut shift = 1e-8 * mean;
            let mut got = None;
            while shift <= 1e-2 * mean {
                match self.system.factor(&asm.values, shift) {
                    Ok(f) => {
                        got = Some(f);
                        break;
                    }
                    Err(_) if !*project => break,
                    Err(_) => shift *= 10.0,
                }
            }
            match got {
                Some(f) => return Ok((f, asm)),
                None if !*project => *project = true,
                None => return Err(SolveError::Factor),
            }
        }
    }

    /// The point a Newton step `p` from `x` reaches (with the line search's bases there, when
    /// it ran), the step length and the largest admissible one. A step below the displacement
    /// tolerance changes the energy by less than its evaluation resolves (−gᵀp ~ 1e-17 J in a
    /// stiff contact mode), so Armijo cannot judge it; the full step is taken if it reduces the
    /// residual `ginf`.
    #[allow(clippy::too_many_arguments)]
    fn take_step(
        &self,
        x: &[f64],
        p: &[f64],
        gp: f64,
        ginf: f64,
        terms: &[Box<dyn Energy + '_>],
        barrier: &Barrier,
        limit: &Option<ClosureLimit>,
        bases: &mut Option<Bases>,
    ) -> (Option<Accepted>, f64, f64) {
        let pinf = inf_norm(p);
        if pinf <= self.settings.tol_disp {
            let xn: Vec<f64> = x.iter().zip(p).map(|(a, b)| a + b).collect();
            let mut gn = vec![0.0; self.system.n + 1];
            self.free_gradient(terms, &xn, &mut gn);
            let gninf = inf_norm(&gn);
            if debug() {
                eprintln!("    tiny step {pinf:.3e}: residual {ginf:.3e} -> {gninf:.3e}");
            }
            if gninf < ginf {
                return (Some((xn, None)), 1.0, 1.0);
            }
        }
        let (found, alpha, amax) =
            self.line_search(x, p, gp, terms, barrier, limit, 30, 0.0, bases);
        (found.map(|(xn, b)| (xn, Some(b))), alpha, amax)
    }

    /// The Newton direction from a factor of `K_uu` and the finger coupling, with s eliminated
    /// by the Schur complement: `[p_u, p_s]`, and `z = K_uu⁻¹ k_us`.
    fn newton_direction(
        &self,
        factor: &crate::system::Factor,
        k_us: &[f64],
        k_ss: f64,
        g: &[f64],
        x: &[f64],
        barrier: &Barrier,
    ) -> (Vec<f64>, Vec<f64>) {
        let n = self.system.n;
        let mut rhs = vec![
            g[..n].iter().map(|v| -v).collect::<Vec<f64>>(),
            k_us.to_vec(),
        ];
        factor.solve(&mut rhs);
        let z = rhs.pop().expect("two columns");
        let y = rhs.pop().expect("two columns");
        (self.schur(y, &z, k_us, k_ss, g, x, barrier), z)
    }

    /// `[y − z ds, ds]` with `ds` from the Schur complement of the finger row, where
    /// `y = −K_uu⁻¹ g_u` and `z = K_uu⁻¹ k_us`.
    #[allow(clippy::too_many_arguments)]
    fn schur(
        &self,
        y: Vec<f64>,
        z: &[f64],
        k_us: &[f64],
        k_ss: f64,
        g: &[f64],
        x: &[f64],
        barrier: &Barrier,
    ) -> Vec<f64> {
        let n = self.system.n;
        let mut ds = 0.0;
        if !self.pads.is_empty() {
            let kz = dot(k_us, z);
            let ky = dot(k_us, &y);
            let schur = k_ss - kz;
            if k_ss > 0.0 && schur > 1e-12 * k_ss {
                ds = (-g[n] - ky) / schur;
            } else if g[n] < 0.0 {
                // no pad in barrier range: approach (the CCD bound stops it short of contact)
                ds = barrier.min_gap(x).max(self.contact.dhat);
            }
        }
        let mut p = y;
        p.iter_mut().zip(z).for_each(|(a, b)| *a -= b * ds);
        p.push(ds);
        p
    }

    /// The cached matrix's direction `−H⁻¹ g` (one solve, the Schur column is cached).
    fn stale_direction(&self, st: &Stale, g: &[f64], x: &[f64], barrier: &Barrier) -> Vec<f64> {
        let n = self.system.n;
        let mut rhs = vec![g[..n].iter().map(|v| -v).collect::<Vec<f64>>()];
        st.factor.solve(&mut rhs);
        let y = rhs.pop().expect("one column");
        let mut p = self.schur(y, &st.z, &st.k_us, st.k_ss, g, x, barrier);
        if let Some(c) = &st.correction {
            c.apply(&mut p);
        }
        p
    }

    /// The low-rank correction for the friction contacts that the Newton step `p` (from the
    /// factor of `asm`, with `z = K_uu⁻¹ k_us`) reverses ([`Friction::reversals`]); `None` when
    /// there are none or the finger row has no regular Schur complement.
    fn reversal_correction(
        &self,
        contacts: &[FrictionContact],
        factor: &crate::system::Factor,
        asm: &crate::system::Assembly,
        z: &[f64],
        x: &[f64],
        p: &[f64],
    ) -> Option<LowRank> {
        if contacts.is_empty() || self.pads.is_empty() {
            return None;
        }
        let friction = Friction {
            mesh: self.mesh,
            pads: &self.pads,
            contacts,
            mu: self.contact.mu,
            eps_u: self.contact.eps_u,
        };
        let w = friction.reversals(x, p);
        self.low_rank(factor, &asm.k_us, asm.k_ss, z, w)
    }

    /// [`LowRank`] for the additions `w` to the matrix `M = [K_uu k_us; k_usᵀ k_ss]` whose
    /// `K_uu` is factorised in `factor` (`z = K_uu⁻¹ k_us`); `None` for no additions or a finger
    /// row without a regular Schur complement.
    fn low_rank(
        &self,
        factor: &crate::system::Factor,
        k_us: &[f64],
        k_ss: f64,
        z: &[f64],
        w: Vec<Reversal>,
    ) -> Option<LowRank> {
        let schur = k_ss - dot(k_us, z);
        if w.is_empty() || !(k_ss > 0.0 && schur > 1e-12 * k_ss) {
            return None;
        }
        let n = self.system.n;
        // Y = M⁻¹ W through the Schur complement: y_u = K⁻¹ w_u − z ds
        let mut cols: Vec<Vec<f64>> = w
            .iter()
            .map(|r| {
                let mut c = vec![0.0; n];
                for a in 0..3 {
                    if !self.system.fixed[3 * r.vertex + a] {
                        c[3 * r.vertex + a] = r.v[a];
                    }
                }
                c
            })
            .collect();
        factor.solve(&mut cols);
        let y: Vec<Vec<f64>> = cols
            .into_iter()
            .zip(&w)
            .map(|(mut yu, r)| {
                let ds = (r.ws - dot(k_us, &yu)) / schur;
                yu.iter_mut().zip(z).for_each(|(a, b)| *a -= b * ds);
                yu.push(ds);
                yu
            })
            .collect();
        let k = w.len();
        let s = nalgebra::DMatrix::from_fn(k, k, |i, j| {
            LowRank::wt(&w[i], &y[j]) + if i == j { 1.0 / w[i].c } else { 0.0 }
        });
        let s_inv = s.try_inverse()?;
        Some(LowRank { w, y, s_inv })
    }

    /// The L-BFGS direction (two-loop recursion, Nocedal & Wright Alg. 7.4) with the cached
    /// matrix as the initial Hessian: the cached matrix's direction corrected by the secant
    /// pairs of the steps taken since it was factorised.
    fn quasi_newton_direction(
        &self,
        st: &Stale,
        secants: &Secants,
        g: &[f64],
        x: &[f64],
        barrier: &Barrier,
    ) -> Vec<f64> {
        let mut q = g.to_vec();
        let mut alphas = Vec::with_capacity(secants.0.len());
        for (s, y, rho) in secants.0.iter().rev() {
            let a = rho * dot(s, &q);
            q.iter_mut().zip(y).for_each(|(qi, yi)| *qi -= a * yi);
            alphas.push(a);
        }
        // p = −r with r the two-loop's H q, so the second loop runs on p with flipped signs
        let mut p = self.stale_direction(st, &q, x, barrier);
        for ((s, y, rho), a) in secants.0.iter().zip(alphas.iter().rev()) {
            let b = rho * dot(y, &p);
            p.iter_mut().zip(s).for_each(|(pi, si)| *pi -= (a + b) * si);
        }
        p
    }

    /// Backtracking Armijo search along `p` from the CCD and stroke bound, at most `tries`
    /// halvings; none when the bound is below `min_bound`. `bases` holds every term's
    /// [`Energy::base`] at `x` (computed here if `None`). Returns the accepted point with its
    /// bases (if any), its step length and the bound.
    #[allow(clippy::too_many_arguments)]
    fn line_search(
        &self,
        x: &[f64],
        p: &[f64],
        gp: f64,
        terms: &[Box<dyn Energy + '_>],
        barrier: &Barrier,
        limit: &Option<ClosureLimit>,
        tries: usize,
        min_bound: f64,
        bases: &mut Option<Bases>,
    ) -> (Option<(Vec<f64>, Bases)>, f64, f64) {
        let n = self.system.n;
        let ds = p[n];
        let mut amax: f64 = 1.0;
        if !self.pads.is_empty() {
            amax = amax.min(barrier.max_step(x, p));
            if let Some(l) = limit
                && ds > 0.0
            {
                amax = amax.min(0.9 * (l.s_max - x[n]) / ds);
            }
        }
        let mut alpha = amax;
        if amax < min_bound {
            return (None, alpha, amax);
        }
        // every term's energy at x, evaluated once for all trial points
        let bases = bases.get_or_insert_with(|| terms.iter().map(|t| t.base(x)).collect());
        for _ in 0..tries {
            let xn: Vec<f64> = x.iter().zip(p).map(|(a, b)| a + alpha * b).collect();
            let (mut de, mut next) = (0.0, Vec::with_capacity(terms.len()));
            for (t, b) in terms.iter().zip(bases.iter()) {
                let (d, b1) = t.delta_from(b, &xn);
                de += d;
                next.push(b1);
            }
            if de.is_finite() && de <= 1e-4 * alpha * gp {
                return (Some((xn, next)), alpha, amax);
            }
            alpha *= 0.5;
        }
        (None, alpha, amax)
    }

    /// One quasi-Newton step with the cached factor and the secant pairs: direction, descent
    /// check and line search. Updates `state.x` and returns ‖p‖∞, or `None` (state untouched)
    /// when it gives no descent or no acceptable step.
    #[allow(clippy::too_many_arguments)]
    fn quasi_newton_step(
        &self,
        st: &Stale,
        secants: &Secants,
        state: &mut State,
        g: &[f64],
        terms: &[Box<dyn Energy + '_>],
        barrier: &Barrier,
        limit: &Option<ClosureLimit>,
        bases: &mut Option<Bases>,
    ) -> Option<f64> {
        let p = self.quasi_newton_direction(st, secants, g, &state.x, barrier);
        let gp = dot(g, &p);
        if gp.is_nan() || gp >= 0.0 {
            return None;
        }
        // a step that the CCD bound cuts (new contact the cached matrix does not know) or that
        // no step length of QN_TRIES satisfies is not contracting: refactor instead
        let (accepted, _, amax) = self.line_search(
            &state.x, &p, gp, terms, barrier, limit, QN_TRIES, 1.0, bases,
        );
        if debug() && accepted.is_none() {
            eprintln!("    quasi-Newton step refused: amax {amax:.3e}");
        }
        let (xn, next) = accepted?;
        state.x = xn;
        *bases = Some(next);
        Some(inf_norm(&p))
    }

    /// One load step at total force `force` (and external load scale `ext_scale`), with the
    /// friction lagging loop. Returns the Newton iterations used.
    pub fn step(
        &self,
        state: &mut State,
        force: f64,
        ext_scale: f64,
        monitor: Monitor,
    ) -> Result<usize, SolveError> {
        let anchor = state.x.clone();
        let mut contacts = self.lag_friction(
            &state.x,
            &anchor,
            state.kappa,
            if state.first { Some(force) } else { None },
        );
        // lagged normal forces predicted at the new load: the secant through the last two
        // loaded equilibria of a force ramp, else scaled with the force
        if !state.first && state.load.0 > 0.0 && ext_scale == state.load.1 {
            match &state.prev {
                // two loaded equilibria: the first one (at first contact, unloaded) carries
                // barrier forces of the approach, not of the load
                Some((px, pl)) if pl.1 == ext_scale && pl.0 > 0.0 && state.load.0 > pl.0 => {
                    let r = (force - state.load.0) / (state.load.0 - pl.0);
                    let key = |c: &FrictionContact| c.vertex * self.pads.len() + c.pad;
                    let before: std::collections::HashMap<usize, f64> = self
                        .lag_friction(px, px, state.kappa, None)
                        .iter()
                        .map(|c| (key(c), c.lambda))
                        .collect();
                    let scale = force / state.load.0;
                    for c in contacts.iter_mut() {
                        let l0 = before.get(&key(c)).copied().unwrap_or(0.0);
                        let secant = c.lambda + r * (c.lambda - l0);
                        // kept between the lagged force and twice the proportionally scaled one
                        let (lo, hi) = (c.lambda, 2.0 * scale * c.lambda);
                        c.lambda = secant.max(lo.min(hi)).min(lo.max(hi));
                    }
                }
                _ => {
                    let r = force / state.load.0;
                    contacts.iter_mut().for_each(|c| c.lambda *= r);
                }
            }
        }
        self.predict(state, (force, ext_scale));
        let mut total = 0;
        let set = &self.settings;
        let passes = set.max_lag_passes.max(1);
        let lagging = self.contact.mu != 0.0 && !self.pads.is_empty();
        for pass in 0..passes {
            let kappa = state.kappa;
            let changed = |x: &[f64]| {
                let new = self.lag_friction(x, &anchor, kappa, None);
                self.lag_change(&contacts, &new) > set.lag_tol
            };
            let early: Option<EarlyStop> = (lagging && pass + 1 < passes && set.lag_early > 0.0)
                .then_some((set.lag_early * set.tol_force, &changed));
            let it = self.newton_until(state, force, ext_scale, &contacts, monitor, early)?;
            if debug() {
                eprintln!(
                    "step F = {force:.3}: pass {pass}: {it} Newton iterations ({} factorisations so far)",
                    state.factorizations
                );
            }
            total += it;
            if !lagging {
                break;
            }
            let new = self.lag_friction(&state.x, &anchor, state.kappa, None);
            let change = self.lag_change(&contacts, &new);
            contacts = new;
            if change <= set.lag_tol {
                break;
            }
        }
        state.first = false;
        state.prev = Some((anchor, state.load));
        state.load = (force, ext_scale);
        Ok(total)
    }

    /// The largest change of a lagged normal force from `old` to `new` contacts (a contact in
    /// only one of them counts with its whole force), relative to the largest new force.
    fn lag_change(&self, old: &[FrictionContact], new: &[FrictionContact]) -> f64 {
        let key = |c: &FrictionContact| c.vertex * self.pads.len() + c.pad;
        let mut before = std::collections::HashMap::new();
        for c in old {
            before.insert(key(c), c.lambda);
        }
        let max_new = new.iter().fold(0.0f64, |m, c| m.max(c.lambda));
        let mut change = 0.0f64;
        for c in new {
            change = change.max((c.lambda - before.remove(&key(c)).unwrap_or(0.0)).abs());
        }
        for (_, l) in before {
            change = change.max(l);
        }
        if change == 0.0 { 0.0 } else { change / max_new }
    }

    /// Secant predictor `x + r (x − x_prev)` along a straight force ramp, kept only if it keeps
    /// every gap ≥ half of the current smallest gap and the barrier finite.
    fn predict(&self, state: &mut State, to: (f64, f64)) {
        let Some((px, pl)) = &state.prev else { return };
        let (from, prev) = (state.load, *pl);
        if self.pads.is_empty() || to.1 != from.1 || prev.1 != from.1 || from.0 - prev.0 <= 0.0 {
            return;
        }
        let r = (to.0 - from.0) / (from.0 - prev.0);
        if !(r > 0.0 && r <= 2.0) {
            return;
        }
        let cand: Vec<f64> = state
            .x
            .iter()
            .zip(px)
            .map(|(x, p)| x + r * (x - p))
            .collect();
        let b = self.barrier(state.kappa);
        if b.min_gap(&cand) >= 0.5 * b.min_gap(&state.x)
            && (!self.s_max.is_finite() || cand[cand.len() - 1] < self.s_max - self.contact.dhat)
        {
            state.x = cand;
        }
    }

    /// Advances from load (f0, e0) to (f1, e1), halving the increment on failure.
    pub fn advance(
        &self,
        state: &mut State,
        from: (f64, f64),
        to: (f64, f64),
        monitor: Monitor,
    ) -> Result<usize, (SolveError, usize)> {
        self.advance_rec(state, from, to, 0, monitor)
    }

    fn advance_rec(
        &self,
        state: &mut State,
        from: (f64, f64),
        to: (f64, f64),
        depth: usize,
        monitor: Monitor,
    ) -> Result<usize, (SolveError, usize)> {
        let saved = state.clone();
        match self.step(state, to.0, to.1, monitor) {
            Ok(it) => Ok(it),
            Err(SolveError::Slip) => Err((SolveError::Slip, 0)),
            Err(e)
                if depth >= self.settings.max_bisections
                    || state.iterations >= self.settings.max_total_newton =>
            {
                Err((e, 0))
            }
            Err(e) => {
                if debug() {
                    eprintln!("step to {to:?} failed: {e}; bisecting");
                }
                let spent = state.iterations;
                *state = saved;
                state.iterations = spent;
                let mid = ((from.0 + to.0) / 2.0, (from.1 + to.1) / 2.0);
                let a = self.advance_rec(state, from, mid, depth + 1, monitor)?;
                let b = self
                    .advance_rec(state, mid, to, depth + 1, monitor)
                    .map_err(|(e, i)| (e, i + a))?;
                Ok(a + b)
            }
        }
    }
}

/// The point a step reached, with the line search's bases there when it ran.
type Accepted = (Vec<f64>, Option<Bases>);

/// Stagnation at round-off: three Newton iterations in a row without a 10 % decrease of the
/// residual, near tolerance.
#[derive(Debug)]
struct Stall {
    best: f64,
    stalled: usize,
}

impl Default for Stall {
    fn default() -> Self {
        Stall {
            best: f64::INFINITY,
            stalled: 0,
        }
    }
}

impl Stall {
    /// Records the residual `ginf`; whether the iteration has stalled within 100 × `tol_force`.
    fn at_round_off(&mut self, ginf: f64, tol_force: f64) -> bool {
        if ginf < 0.9 * self.best {
            self.best = ginf;
            self.stalled = 0;
            false
        } else {
            self.stalled += 1;
            self.stalled >= 3 && ginf <= 100.0 * tol_force
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_testkit::lattice::box_object;

    /// A small box mesh and its system with f64 factors (the tests compare with dense
    /// algebra to round-off).
    fn small_box() -> (FemMesh, LinearSystem) {
        let mesh = FemMesh::new(&box_object("box", [0.03, 0.02, 0.04], [3, 3, 4])).unwrap();
        let mut system = LinearSystem::new(&mesh, &[]);
        system.precision = crate::system::Precision::Double;
        (mesh, system)
    }

    fn test_scene<'a>(
        mesh: &'a FemMesh,
        system: &'a LinearSystem,
        pads: Vec<Pad>,
        mu: f64,
    ) -> Scene<'a> {
        Scene {
            mesh,
            system,
            material: Snh::from_youngs(5e5, 0.3),
            pads,
            weights: Vec::new(),
            contact: ContactParams {
                kappa: 5e5,
                dhat: 1e-4,
                mu,
                eps_u: 1e-6,
            },
            s_max: f64::INFINITY,
            external: None,
            settings: Settings::new(15.0, mesh.h_mean),
            reuse: Default::default(),
        }
    }

    /// The rest state and its elastic Newton matrix.
    fn rest_hessian<'a>(scene: &'a Scene) -> (Vec<f64>, crate::system::Assembly<'a>) {
        let x = vec![0.0; scene.system.n + 1];
        let mut asm = scene.system.new_assembly();
        scene.elastic().hessian(&x, false, &mut asm);
        (x, asm)
    }

    /// The L-BFGS two-loop direction equals `−H g` with H the inverse BFGS updates
    /// `H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ` of the cached matrix's inverse, formed densely,
    /// and it meets the newest secant equation `H y = s`.
    #[test]
    fn quasi_newton_direction_is_the_bfgs_update_of_the_cached_inverse() {
        let (mesh, system) = small_box();
        let scene = test_scene(&mesh, &system, Vec::new(), 0.0);
        let (x, asm) = rest_hessian(&scene);
        let n = system.n;
        let shift = 1e-3 * system.mean_diagonal(&asm.values);
        let stale = Stale {
            factor: system.factor(&asm.values, shift).unwrap(),
            k_us: vec![0.0; n],
            k_ss: 0.0,
            z: vec![0.0; n],
            correction: None,
        };
        let barrier = scene.barrier(5e5);
        // steps and gradient changes with positive curvature (the finger entry stays 0)
        let wave = |k: usize, a: f64| -> Vec<f64> {
            (0..=n)
                .map(|i| {
                    if i == n {
                        0.0
                    } else {
                        (a * (i + 7 * k) as f64).sin() * 1e-4
                    }
                })
                .collect()
        };
        // the cached inverse, densely: column j is −direction(e_j) (the finger entry stays 0)
        let m = n + 1;
        let mut h = nalgebra::DMatrix::<f64>::zeros(m, m);
        for j in 0..n {
            let mut e = vec![0.0; m];
            e[j] = 1.0;
            let col = scene.stale_direction(&stale, &e, &x, &barrier);
            for i in 0..m {
                h[(i, j)] = -col[i];
            }
        }
        let g: Vec<f64> = wave(9, 2.71).iter().map(|v| v * 1e4).collect();
        let mut secants = Secants::default();
        let zero = vec![0.0; n + 1];
        for k in 0..3 {
            let s = wave(k, 0.37);
            let y: Vec<f64> = s
                .iter()
                .zip(wave(k, 1.91))
                .map(|(a, b)| 1e4 * (3.0 * a + b))
                .collect();
            assert!(dot(&s, &y) > 0.0);
            secants.push(&zero, &zero, &s, &y);
            let p = scene.quasi_newton_direction(&stale, &secants, &y, &x, &barrier);
            let scale = inf_norm(&s);
            let err = p
                .iter()
                .zip(&s)
                .fold(0.0f64, |m, (a, b)| m.max((a + b).abs()));
            assert!(
                err <= 1e-9 * scale,
                "pair {k}: |p + s| = {err:e} of {scale:e}"
            );
            // the dense inverse BFGS update with this pair, applied to a generic gradient
            let (sv, yv) = (
                nalgebra::DVector::from_vec(s.clone()),
                nalgebra::DVector::from_vec(y.clone()),
            );
            let rho = 1.0 / sv.dot(&yv);
            let id = nalgebra::DMatrix::<f64>::identity(m, m);
            let left = &id - &sv * yv.transpose() * rho;
            h = &left * &h * left.transpose() + &sv * sv.transpose() * rho;
            let want = -(&h * nalgebra::DVector::from_vec(g.clone()));
            let p = scene.quasi_newton_direction(&stale, &secants, &g, &x, &barrier);
            let scale = want.amax();
            let err = p
                .iter()
                .zip(want.iter())
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= 1e-8 * scale,
                "pair {k}: |p − p_dense| = {err:e} of {scale:e}"
            );
        }
        assert_eq!(secants.0.len(), 3);
    }

    /// The Woodbury-corrected Newton direction equals the direction of the matrix with the
    /// rank-one additions formed densely, finger row included; the stale direction carries the
    /// correction too.
    #[test]
    fn reversal_correction_is_the_direction_of_the_modified_matrix() {
        let (mesh, system) = small_box();
        let plane = Pad {
            shape: crate::contact::PadShape::Plane {
                point: Point3::new(0.0, -0.05, 0.0),
                normal: nalgebra::Vector3::y(),
            },
            dir: nalgebra::Vector3::y(),
            q0: 0.0,
        };
        let scene = test_scene(&mesh, &system, vec![plane], 0.5);
        let (x, asm) = rest_hessian(&scene);
        let n = system.n;
        let mean = system.mean_diagonal(&asm.values);
        let shift = 1e-3 * mean;
        // a finger coupling on a few DOFs, with a regular Schur complement
        let mut k_us = vec![0.0; n];
        for (k, i) in [4usize, 17, 30, 41].iter().enumerate() {
            k_us[*i] = (k as f64 - 1.5) * 0.3 * mean;
        }
        let factor = system.factor(&asm.values, shift).unwrap();
        let mut zc = vec![k_us.clone()];
        factor.solve(&mut zc);
        let z = zc.pop().unwrap();
        let k_ss = 2.0 * dot(&k_us, &z) + mean;
        let w: Vec<Reversal> = [(0usize, 0.3, 50.0), (5, -0.2, 300.0), (9, 0.1, 1e3)]
            .iter()
            .map(|&(vertex, ws, c)| Reversal {
                vertex,
                v: nalgebra::Vector3::new(0.6, -0.48, 0.64),
                ws,
                c: c * mean,
            })
            .collect();
        let corr = scene.low_rank(&factor, &k_us, k_ss, &z, w.clone()).unwrap();
        let g: Vec<f64> = (0..=n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
        let barrier = scene.barrier(5e5);
        let (mut p, _) = scene.newton_direction(&factor, &k_us, k_ss, &g, &x, &barrier);
        corr.apply(&mut p);
        // the modified matrix, densely
        let mut dense = crate::energy::DenseSink::new(n + 1);
        scene.elastic().hessian(&x, false, &mut dense);
        let mut m = dense.0;
        for i in 0..n {
            m[(i, i)] += shift;
            m[(i, n)] = k_us[i];
            m[(n, i)] = k_us[i];
        }
        m[(n, n)] = k_ss;
        for r in &w {
            let mut wv = nalgebra::DVector::<f64>::zeros(n + 1);
            for a in 0..3 {
                wv[3 * r.vertex + a] = r.v[a];
            }
            wv[n] = r.ws;
            m += &wv * wv.transpose() * r.c;
        }
        let want = m
            .cholesky()
            .expect("SPD")
            .solve(&-nalgebra::DVector::from_vec(g.clone()));
        let scale = want.amax();
        let err = p
            .iter()
            .zip(want.iter())
            .fold(0.0f64, |e, (a, b)| e.max((a - b).abs()));
        assert!(err <= 1e-8 * scale, "|p − p_dense| = {err:e} of {scale:e}");
        // without the correction the direction is a different one
        let (p0, _) = scene.newton_direction(&factor, &k_us, k_ss, &g, &x, &barrier);
        let d0 = p0
            .iter()
            .zip(want.iter())
            .fold(0.0f64, |e, (a, b)| e.max((a - b).abs()));
        assert!(d0 > 1e-3 * scale, "the additions change nothing: {d0:e}");
        // the cached matrix applies the same correction
        let stale = Stale {
            factor,
            k_us,
            k_ss,
            z,
            correction: Some(corr),
        };
        let ps = scene.stale_direction(&stale, &g, &x, &barrier);
        assert_eq!(ps, p);
    }
}
