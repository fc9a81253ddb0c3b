//! The Newton system `K_uu` on a fixed sparse pattern (the tet adjacency, upper triangle, CSC)
//! with precomputed scatter slots, and its Cholesky factorisation whose symbolic part (ordering,
//! elimination tree, supernodes) is computed once per mesh.

use faer::Side;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::energy::HessianSink;
use crate::mesh::FemMesh;

const NONE: u32 = u32::MAX;

/// Pattern, scatter slots and symbolic Cholesky of one mesh (and one set of fixed DOFs).
pub struct LinearSystem {
    /// Number of displacement DOFs (3 n_vertices).
    pub n: usize,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// Per tet: slot of local entry (r, c) at `r * 12 + c`, or NONE (lower triangle / fixed).
    tet_slots: Vec<[u32; 144]>,
    /// Per vertex: slot of local entry (a, b) of its 3×3 diagonal block at `a * 3 + b`.
    vertex_slots: Vec<[u32; 9]>,
    /// Diagonal slot of each DOF.
    diag: Vec<u32>,
    /// Fixed (Dirichlet) DOFs: rows and columns dropped, unit diagonal.
    pub fixed: Vec<bool>,
    symbolic: SymbolicLlt<usize>,
}

/// Why a factorisation failed.
#[derive(Debug, Clone, thiserror::Error)]
#[error("Cholesky factorisation failed: {0}")]
pub struct FactorError(pub String);

impl LinearSystem {
    /// Builds the pattern and the symbolic factorisation. `fixed` has 3 n_vertices entries
    /// (empty = none fixed).
    pub fn new(mesh: &FemMesh, fixed: &[bool]) -> Self {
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
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0);
        for vb in 0..nv {
            for k in 0..3 {
                let c = 3 * vb + k;
                for &va in &nbrs[vb] {
                    if va > vb {
                        break;
                    }
                    for i in 0..3 {
                        let r = 3 * va + i;
                        if r <= c {
                            row_idx.push(r);
                        }
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        let slot = |r: usize, c: usize| -> u32 {
            if r > c || fixed[r] || fixed[c] {
                return NONE;
            }
            let rows = &row_idx[col_ptr[c]..col_ptr[c + 1]];
            (col_ptr[c] + rows.binary_search(&r).expect("entry in pattern")) as u32
        };
        let tet_slots = mesh
            .tets
            .iter()
            .map(|t| {
                let mut s = [NONE; 144];
                for a in 0..4 {
                    for b in 0..4 {
                        for i in 0..3 {
                            for k in 0..3 {
                                s[(3 * a + i) * 12 + 3 * b + k] = slot(3 * t[a] + i, 3 * t[b] + k);
                            }
                        }
                    }
                }
                s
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
            .map(|c| {
                let rows = &row_idx[col_ptr[c]..col_ptr[c + 1]];
                (col_ptr[c] + rows.binary_search(&c).unwrap()) as u32
            })
            .collect();
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let symbolic = SymbolicLlt::try_new(sym, Side::Upper).expect("symbolic Cholesky");
        LinearSystem {
            n,
            col_ptr,
            row_idx,
            tet_slots,
            vertex_slots,
            diag,
            fixed,
            symbolic,
        }
    }

    /// Number of stored (upper-triangle) entries.
    pub fn nnz(&self) -> usize {
        self.row_idx.len()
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

    /// Factorises `K + shift·I` (free DOFs; fixed DOFs get a unit diagonal).
    pub fn factor(&self, values: &[f64], shift: f64) -> Result<Factor, FactorError> {
        let mut v = values.to_vec();
        for (d, &slot) in self.diag.iter().enumerate() {
            if self.fixed[d] {
                v[slot as usize] = 1.0;
            } else {
                v[slot as usize] += shift;
            }
        }
        let sym = SymbolicSparseColMatRef::new_checked(
            self.n,
            self.n,
            &self.col_ptr,
            None,
            &self.row_idx,
        );
        let m = SparseColMatRef::new(sym, &v);
        Llt::try_new_with_symbolic(self.symbolic.clone(), m, Side::Upper)
            .map(Factor)
            .map_err(|e| FactorError(format!("{e:?}")))
    }
}

/// A numeric Cholesky factor.
pub struct Factor(Llt<usize, f64>);

impl Factor {
    /// Solves in place for each of the given right-hand sides.
    pub fn solve(&self, rhs: &mut [Vec<f64>]) {
        let n = rhs[0].len();
        let mut m = faer::Mat::<f64>::from_fn(n, rhs.len(), |i, j| rhs[j][i]);
        self.0.solve_in_place(m.as_mut());
        for (j, r) in rhs.iter_mut().enumerate() {
            for (i, v) in r.iter_mut().enumerate() {
                *v = m[(i, j)];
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
        let slots = &self.sys.tet_slots[e];
        for r in 0..12 {
            for c in r..12 {
                let s = slots[r * 12 + c];
                if s != NONE {
                    self.values[s as usize] += h[(r, c)];
                }
                // entries of the lower local triangle that map to the global upper triangle
                if c != r {
                    let s2 = slots[c * 12 + r];
                    if s2 != NONE {
                        self.values[s2 as usize] += h[(c, r)];
                    }
                }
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
