//! The Newton system `K_uu` on a fixed sparse pattern (the tet adjacency, CSC) with
//! precomputed scatter slots, and its Cholesky factorisation whose symbolic part (ordering,
//! elimination tree, supernodes) is computed once per mesh. The pattern is stored already in
//! the fill-reducing order (lower triangle of `P K Pᵀ`), so a numeric factorisation reads the
//! assembled values as they are.
//!
//! The numeric factor is single precision by default ([`Precision::Mixed`]): it only serves as
//! the Newton and quasi-Newton preconditioner, while energies, gradients, line searches and the
//! convergence tests stay in f64, so a converged equilibrium meets the same f64 tolerances, for
//! a cheaper factorisation (`docs/femsim-solver.md`); a matrix whose f32 factorisation meets a
//! non-positive pivot (near-rigid modes held by a tiny shift) is factorised
//! again in f64 at the same shift, so the regularisation is never raised on account of f32.
//!
//! The fill-reducing ordering is METIS nested dissection of the vertex graph, each vertex's
//! three DOFs kept together; on tet meshes of 1000–3000 vertices it leaves a smaller factor
//! than faer's approximate minimum degree ([`Ordering::Amd`], kept for comparison).

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{
    LltRef, SymbolicCholesky, SymmetricOrdering, factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat, SymbolicSparseColMatRef};
use faer::traits::ComplexField;
use faer::{Conj, Par, Side};
use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::energy::HessianSink;
use crate::mesh::FemMesh;

const NONE: u32 = u32::MAX;

/// The local index pairs (r, c), r ≤ c, of a symmetric 12×12 tet block, row by row.
const UPPER: [(usize, usize); 78] = {
    let mut out = [(0, 0); 78];
    let (mut r, mut k) = (0, 0);
    while r < 12 {
        let mut c = r;
        while c < 12 {
            out[k] = (r, c);
            k += 1;
            c += 1;
        }
        r += 1;
    }
    out
};

/// Pattern, scatter slots and symbolic Cholesky of one mesh (and one set of fixed DOFs).
pub struct LinearSystem {
    /// Number of displacement DOFs (3 n_vertices).
    pub n: usize,
    /// The stored pattern (checked once, here, not at every factorisation).
    pattern: SymbolicSparseColMat<usize>,
    /// Per tet: for each local pair r ≤ c (in [`UPPER`] order) the slot of (r, c) or (c, r),
    /// whichever lies in the stored triangle, or NONE (fixed DOF).
    tet_slots: Vec<[u32; 78]>,
    /// Per vertex: slot of local entry (a, b) of its 3×3 diagonal block at `a * 3 + b`.
    vertex_slots: Vec<[u32; 9]>,
    /// Diagonal slot of each DOF.
    diag: Vec<u32>,
    /// Fixed (Dirichlet) DOFs: rows and columns dropped, unit diagonal.
    pub fixed: Vec<bool>,
    /// Position of each DOF in the fill-reducing order.
    inv: Arc<Vec<usize>>,
    symbolic: Arc<SymbolicCholesky<usize>>,
    /// Arithmetic of [`LinearSystem::factor`].
    pub precision: Precision,
}

/// Arithmetic of the numeric Cholesky factor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 factor, retried in f64 when the f32 factorisation fails (default).
    #[default]
    Mixed,
    /// f64 factor.
    Double,
}

/// Fill-reducing ordering of the Newton matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ordering {
    /// METIS nested dissection of the vertex graph (default).
    #[default]
    NestedDissection,
    /// faer's approximate minimum degree on the DOF graph.
    Amd,
}

/// METIS nested dissection of the graph `nbrs` (vertex → neighbours, self excluded or not):
/// `perm[new] = old`. `None` when METIS refuses the graph.
#[allow(unsafe_code)] // one call into METIS
fn nested_dissection(nbrs: &[Vec<usize>]) -> Option<Vec<usize>> {
    let nv = nbrs.len();
    let mut xadj: Vec<metis_sys::idx_t> = Vec::with_capacity(nv + 1);
    let mut adjncy: Vec<metis_sys::idx_t> = Vec::new();
    xadj.push(0);
    for (v, l) in nbrs.iter().enumerate() {
        adjncy.extend(
            l.iter()
                .filter(|&&w| w != v)
                .map(|&w| w as metis_sys::idx_t),
        );
        xadj.push(adjncy.len() as metis_sys::idx_t);
    }
    if nv == 0 || adjncy.is_empty() {
        return None;
    }
    let mut n = nv as metis_sys::idx_t;
    let mut perm = vec![0 as metis_sys::idx_t; nv];
    let mut iperm = vec![0 as metis_sys::idx_t; nv];
    // one call at a time: METIS is not documented as reentrant
    static METIS: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = METIS.lock().unwrap_or_else(|e| e.into_inner());
    // SAFETY: xadj (nv + 1 entries) and adjncy describe a symmetric graph without self loops,
    // perm and iperm have nv entries; null vertex weights and options select METIS defaults.
    let status = unsafe {
        metis_sys::METIS_NodeND(
            &mut n,
            xadj.as_mut_ptr(),
            adjncy.as_mut_ptr(),
            std::ptr::null_mut(),
            std::ptr::null_mut(),
            perm.as_mut_ptr(),
            iperm.as_mut_ptr(),
        )
    };
    if status != metis_sys::rstatus_et_METIS_OK as std::os::raw::c_int {
        return None;
    }
    Some(perm.into_iter().map(|p| p as usize).collect())
}

/// faer's approximate minimum degree ordering of the DOF graph of `nbrs`: `perm[new] = old`.
fn amd_order(nbrs: &[Vec<usize>]) -> Vec<usize> {
    let n = 3 * nbrs.len();
    let mut col_ptr = vec![0usize];
    let mut row_idx = Vec::new();
    for (v, l) in nbrs.iter().enumerate() {
        for k in 0..3 {
            let c = 3 * v + k;
            row_idx.extend(
                l.iter()
                    .flat_map(|&w| [3 * w, 3 * w + 1, 3 * w + 2])
                    .filter(|&r| r <= c),
            );
            col_ptr.push(row_idx.len());
        }
    }
    let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
    let symbolic =
        factorize_symbolic_cholesky(sym, Side::Upper, SymmetricOrdering::Amd, Default::default())
            .expect("symbolic Cholesky");
    match symbolic.perm() {
        Some(p) => p.arrays().0.to_vec(),
        None => (0..n).collect(),
    }
}

/// Why a factorisation failed.
#[derive(Debug, Clone, thiserror::Error)]
#[error("Cholesky factorisation failed: {0}")]
pub struct FactorError(pub String);

impl LinearSystem {
    /// Builds the pattern and the symbolic factorisation. `fixed` has 3 n_vertices entries
    /// (empty = none fixed).
    pub fn new(mesh: &FemMesh, fixed: &[bool]) -> Self {
        Self::with_ordering(mesh, fixed, Ordering::default())
    }

    /// [`LinearSystem::new`] with a chosen fill-reducing ordering.
    pub fn with_ordering(mesh: &FemMesh, fixed: &[bool], ordering: Ordering) -> Self {
        let nv = mesh.n_vertices();
        let n = 3 * nv;
        let fixed = if fixed.is_empty() {
            vec![false; n]
        } else {
            fixed.to_vec()
        };
        assert_eq!(fixed.len(), n);
        let mut nbrs: Vec<Vec<usize>> = vec![Vec::new(); nv];
        for t in &mesh.tets {
            for &a in t {
                for &b in t {
                    nbrs[b].push(a);
                }
            }
        }
        for (v, l) in nbrs.iter_mut().enumerate() {
            l.push(v);
            l.sort_unstable();
            l.dedup();
        }
        // the DOF ordering: new → old (`fwd`) and old → new (`inv`)
        let nd = match ordering {
            Ordering::NestedDissection => nested_dissection(&nbrs),
            Ordering::Amd => None,
        };
        let fwd: Vec<usize> = match nd {
            Some(vperm) => vperm
                .iter()
                .flat_map(|&v| [3 * v, 3 * v + 1, 3 * v + 2])
                .collect(),
            None => amd_order(&nbrs),
        };
        let mut inv = vec![0usize; n];
        for (new, &old) in fwd.iter().enumerate() {
            inv[old] = new;
        }
        // the lower triangle of P K Pᵀ, CSC: the factorisation then needs no permuted copy
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0);
        let mut rows = Vec::new();
        for (c_new, &c) in fwd.iter().enumerate() {
            rows.clear();
            for &w in &nbrs[c / 3] {
                for i in 0..3 {
                    let r_new = inv[3 * w + i];
                    if r_new >= c_new {
                        rows.push(r_new);
                    }
                }
            }
            rows.sort_unstable();
            row_idx.extend_from_slice(&rows);
            col_ptr.push(row_idx.len());
        }
        // slot of the entry (r, c) of K (original DOFs), or NONE when it is in the other
        // triangle or on a fixed row or column
        let slot = |r: usize, c: usize| -> u32 {
            let (rn, cn) = (inv[r], inv[c]);
            if rn < cn || fixed[r] || fixed[c] {
                return NONE;
            }
            let rows = &row_idx[col_ptr[cn]..col_ptr[cn + 1]];
            (col_ptr[cn] + rows.binary_search(&rn).expect("entry in pattern")) as u32
        };
        let tet_slots = mesh
            .tets
            .iter()
            .map(|t| {
                let dof = |l: usize| 3 * t[l / 3] + l % 3;
                UPPER.map(|(r, c)| {
                    let s = slot(dof(r), dof(c));
                    if s != NONE { s } else { slot(dof(c), dof(r)) }
                })
            })
            .collect();
        let vertex_slots = (0..nv)
            .map(|v| {
                let mut s = [NONE; 9];
                for a in 0..3 {
                    for b in 0..3 {
                        s[a * 3 + b] = slot(3 * v + a, 3 * v + b);
                    }
                }
                s
            })
            .collect();
        let diag = (0..n)
            .map(|d| {
                let cn = inv[d];
                let rows = &row_idx[col_ptr[cn]..col_ptr[cn + 1]];
                (col_ptr[cn] + rows.binary_search(&cn).unwrap()) as u32
            })
            .collect();
        // the symbolic analysis without an ordering reads the upper triangle (whatever the
        // side argument says), so it gets the transposed pattern
        let upper = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx)
            .transpose()
            .to_col_major()
            .expect("pattern fits in memory");
        let sym = upper.as_ref();
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Upper,
            SymmetricOrdering::Identity,
            Default::default(),
        )
        .expect("symbolic Cholesky");
        LinearSystem {
            n,
            pattern: SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx),
            tet_slots,
            vertex_slots,
            diag,
            fixed,
            inv: Arc::new(inv),
            symbolic: Arc::new(symbolic),
            precision: Precision::default(),
        }
    }

    /// Number of stored (lower-triangle) entries.
    pub fn nnz(&self) -> usize {
        self.pattern.row_idx().len()
    }

    /// Number of stored entries of the Cholesky factor.
    pub fn factor_nnz(&self) -> usize {
        self.symbolic.len_val()
    }

    /// A zeroed assembly target.
    pub fn new_assembly(&self) -> Assembly<'_> {
        Assembly {
            sys: self,
            values: vec![0.0; self.nnz()],
            k_us: vec![0.0; self.n],
            k_ss: 0.0,
        }
    }

    /// Mean of the diagonal over free DOFs.
    pub fn mean_diagonal(&self, values: &[f64]) -> f64 {
        let (mut s, mut c) = (0.0, 0usize);
        for (d, &slot) in self.diag.iter().enumerate() {
            if !self.fixed[d] {
                s += values[slot as usize];
                c += 1;
            }
        }
        if c == 0 { 1.0 } else { s / c as f64 }
    }

    /// Factorises `K + shift·I` (free DOFs; fixed DOFs get a unit diagonal) in the arithmetic
    /// of [`LinearSystem::precision`].
    pub fn factor(&self, values: &[f64], shift: f64) -> Result<Factor, FactorError> {
        if self.precision == Precision::Mixed {
            let v32 = self.shifted(values, shift, |a| a as f32);
            if let Ok(values) = self.numeric(&v32, &SPARE_F32) {
                return Ok(self.wrap(Values::Single(values)));
            }
        }
        let v = self.shifted(values, shift, |a| a);
        let values = self.numeric(&v, &SPARE_F64).map_err(FactorError)?;
        Ok(self.wrap(Values::Double(values)))
    }

    /// `values` with `shift` added on the free diagonal and a unit fixed diagonal, converted by
    /// `to`.
    fn shifted<T: Copy>(&self, values: &[f64], shift: f64, to: impl Fn(f64) -> T) -> Vec<T> {
        let mut v: Vec<T> = values.iter().map(|&a| to(a)).collect();
        for (d, &slot) in self.diag.iter().enumerate() {
            let s = slot as usize;
            v[s] = to(if self.fixed[d] {
                1.0
            } else {
                values[s] + shift
            });
        }
        v
    }

    fn wrap(&self, values: Values) -> Factor {
        Factor {
            symbolic: self.symbolic.clone(),
            values,
            inv: self.inv.clone(),
        }
    }

    /// The numeric supernodal LLᵀ of the (shifted) values `v` on the stored pattern, in the
    /// storage of this thread's last dropped factor of the same type.
    fn numeric<T: ComplexField + Copy + Default>(
        &self,
        v: &[T],
        spare: &'static std::thread::LocalKey<std::cell::RefCell<Vec<T>>>,
    ) -> Result<Vec<T>, String> {
        let m = SparseColMatRef::new(self.pattern.as_ref(), v);
        let symbolic = &self.symbolic;
        // faer overwrites every entry, so a recycled buffer needs no zeroing
        let mut values = spare.with(|s| std::mem::take(&mut *s.borrow_mut()));
        values.resize(symbolic.len_val(), T::default());
        let par = Par::Seq;
        let mut mem =
            MemBuffer::new(symbolic.factorize_numeric_llt_scratch::<T>(par, Default::default()));
        let res = symbolic
            .factorize_numeric_llt(
                &mut values,
                m,
                Side::Lower,
                Default::default(),
                par,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .map(|_| ())
            .map_err(|e| format!("{e:?}"));
        match res {
            Ok(()) => Ok(values),
            Err(e) => {
                recycle(values, spare);
                Err(e)
            }
        }
    }
}

/// A numeric Cholesky factor.
pub struct Factor {
    symbolic: Arc<SymbolicCholesky<usize>>,
    values: Values,
    inv: Arc<Vec<usize>>,
}

enum Values {
    Single(Vec<f32>),
    Double(Vec<f64>),
}

thread_local! {
    /// The storage of this thread's last dropped factors, reused by the next ones.
    static SPARE_F32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    static SPARE_F64: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Keeps `v` as this thread's spare factor storage if it is larger than the one kept.
fn recycle<T>(v: Vec<T>, spare: &'static std::thread::LocalKey<std::cell::RefCell<Vec<T>>>) {
    spare.with(|s| {
        let mut s = s.borrow_mut();
        if v.capacity() > s.capacity() {
            *s = v;
        }
    });
}

impl Drop for Factor {
    fn drop(&mut self) {
        match &mut self.values {
            Values::Single(v) => recycle(std::mem::take(v), &SPARE_F32),
            Values::Double(v) => recycle(std::mem::take(v), &SPARE_F64),
        }
    }
}

impl Factor {
    /// Whether the values are single precision.
    pub fn is_single(&self) -> bool {
        matches!(self.values, Values::Single(_))
    }

    /// Solves in place for each of the given right-hand sides.
    pub fn solve(&self, rhs: &mut [Vec<f64>]) {
        match &self.values {
            Values::Single(v) => self.solve_with(v, rhs, |a| a as f32, |a| a as f64),
            Values::Double(v) => self.solve_with(v, rhs, |a| a, |a| a),
        }
    }

    /// [`Factor::solve`] with the factor values `values` of type `T`: the right-hand sides are
    /// permuted into the fill-reducing order and converted to `T` by `to`, and back by `from`.
    fn solve_with<T: ComplexField + Copy>(
        &self,
        values: &[T],
        rhs: &mut [Vec<f64>],
        to: impl Fn(f64) -> T,
        from: impl Fn(T) -> f64,
    ) {
        let n = rhs[0].len();
        let inv = &self.inv;
        let mut m = faer::Mat::<T>::from_fn(n, rhs.len(), |_, _| to(0.0));
        for (j, r) in rhs.iter().enumerate() {
            for (i, &v) in r.iter().enumerate() {
                m[(inv[i], j)] = to(v);
            }
        }
        let par = Par::Seq;
        let mut mem = MemBuffer::new(self.symbolic.solve_in_place_scratch::<T>(rhs.len(), par));
        LltRef::new(&self.symbolic, values).solve_in_place_with_conj(
            Conj::No,
            m.as_mut(),
            par,
            MemStack::new(&mut mem),
        );
        for (j, r) in rhs.iter_mut().enumerate() {
            for (i, v) in r.iter_mut().enumerate() {
                *v = from(m[(inv[i], j)]);
            }
        }
    }
}

/// Values of `K_uu` on the pattern, the coupling column `k_us` and `k_ss`.
pub struct Assembly<'a> {
    pub sys: &'a LinearSystem,
    pub values: Vec<f64>,
    pub k_us: Vec<f64>,
    pub k_ss: f64,
}

impl HessianSink for Assembly<'_> {
    fn add_tet(&mut self, e: usize, _v: &[usize; 4], h: &SMatrix<f64, 12, 12>) {
        // each unordered pair once, from the upper local triangle (the block is symmetric)
        for (&s, &(r, c)) in self.sys.tet_slots[e].iter().zip(UPPER.iter()) {
            if s != NONE {
                self.values[s as usize] += h[(r, c)];
            }
        }
    }

    fn add_vertex_s(&mut self, i: usize, hxx: &Matrix3<f64>, hxs: &Vector3<f64>, hss: f64) {
        let slots = &self.sys.vertex_slots[i];
        for a in 0..3 {
            for b in 0..3 {
                let s = slots[a * 3 + b];
                if s != NONE {
                    self.values[s as usize] += hxx[(a, b)];
                }
            }
            if !self.sys.fixed[3 * i + a] {
                self.k_us[3 * i + a] += hxs[a];
            }
        }
        self.k_ss += hss;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::elastic::Elastic;
    use crate::energy::Energy;
    use crate::material::Snh;
    use defgrasp_testkit::lattice::box_object;

    /// The elastic energy of `mesh`, its rest state and a right-hand side.
    fn problem(mesh: &FemMesh) -> (Elastic<'_>, Vec<f64>, Vec<f64>) {
        let elastic = Elastic {
            mesh,
            material: Snh::from_youngs(5e5, 0.3),
        };
        let n = 3 * mesh.n_vertices();
        let rhs = (0..n).map(|i| ((i * 7919) % 13) as f64 - 6.0).collect();
        (elastic, vec![0.0; n + 1], rhs)
    }

    /// Both orderings factor the same matrix: equal solutions, and nested dissection fills less.
    #[test]
    fn orderings_give_the_same_solution() {
        let mesh = FemMesh::new(&box_object("box", [0.04, 0.03, 0.05], [7, 6, 8])).unwrap();
        let (elastic, u, rhs) = problem(&mesh);
        let mut solutions = Vec::new();
        let mut sizes = Vec::new();
        for ordering in [Ordering::NestedDissection, Ordering::Amd] {
            let mut sys = LinearSystem::with_ordering(&mesh, &[], ordering);
            sys.precision = Precision::Double;
            let mut asm = sys.new_assembly();
            elastic.hessian(&u, false, &mut asm);
            // a small shift removes the rigid modes of the free body
            let shift = 1e-6 * sys.mean_diagonal(&asm.values);
            let f = sys.factor(&asm.values, shift).expect("SPD");
            let mut b = vec![rhs.clone()];
            f.solve(&mut b);
            solutions.push(b.pop().unwrap());
            sizes.push(sys.factor_nnz());
        }
        let scale = solutions[1].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = solutions[0]
            .iter()
            .zip(&solutions[1])
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff <= 1e-8 * scale, "max difference {diff:e} of {scale:e}");
        assert!(sizes[0] < sizes[1], "factor entries {sizes:?}");
    }

    /// A mixed-precision factor solves a well-shifted system to f32 accuracy, and a matrix
    /// whose f32 factorisation fails (free-body rigid modes held by a shift far below f32
    /// resolution) is factorised in f64 with the same shift, giving the f64 solution exactly.
    #[test]
    fn mixed_precision_solves_to_single_accuracy_and_falls_back_to_double() {
        let mesh = FemMesh::new(&box_object("box", [0.04, 0.03, 0.05], [5, 4, 6])).unwrap();
        let (elastic, u, rhs) = problem(&mesh);
        let mut sys = LinearSystem::new(&mesh, &[]);
        assert_eq!(sys.precision, Precision::Mixed);
        let mut asm = sys.new_assembly();
        elastic.hessian(&u, false, &mut asm);
        let values = asm.values;
        let mean = sys.mean_diagonal(&values);
        let solve = |sys: &LinearSystem, shift: f64| {
            let f = sys.factor(&values, shift).expect("SPD");
            let mut b = vec![rhs.clone()];
            f.solve(&mut b);
            (f.is_single(), b.pop().unwrap())
        };
        let rel = |a: &[f64], b: &[f64]| {
            let d = a
                .iter()
                .zip(b)
                .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
            d / b.iter().fold(0.0f64, |m, y| m.max(y.abs()))
        };
        // well shifted: the f32 factor is used and agrees with the f64 one to f32 accuracy
        let (single, x32) = solve(&sys, 1e-2 * mean);
        sys.precision = Precision::Double;
        let (double, x64) = solve(&sys, 1e-2 * mean);
        assert!(single && !double);
        let err = rel(&x32, &x64);
        assert!(err > 0.0 && err <= 2e-5, "f32 against f64: {err:e}");
        // a shift of 1e-12 of the diagonal: f32 meets a non-positive pivot, f64 does not
        let (double, x64) = solve(&sys, 1e-12 * mean);
        sys.precision = Precision::Mixed;
        let (single, xm) = solve(&sys, 1e-12 * mean);
        assert!(!single && !double);
        assert_eq!(xm, x64);
    }
}
