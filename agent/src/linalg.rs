//! Small dense helpers on nalgebra's column-major `DMatrix`, written to work in place.
//!
//! nalgebra's own decompositions allocate their results; these reuse caller-owned buffers so the
//! LQR passes and the EM loops do not allocate per step. The hot products go through faer's
//! `matmul` ([`mm`] on views from [`fm`], [`fm_mut`], [`fblock`], no copies): its kernels are
//! chosen at run time (AVX2/AVX-512 with FMA here) and stay fast down to 7×26 blocks, where
//! `DMatrix::gemm` (matrixmultiply) pays ~1 µs of packing per call — 3× slower on the LQR's
//! 26×33 products and 2× on the EM's large one (docs/bench.md). The nalgebra-path helpers
//! `gemm_tn`/`gemm_nt` remain for the tests.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use nalgebra::{DMatrix, Dyn, Matrix, StorageMut};
#[cfg(test)]
use nalgebra::{DMatrixView, Storage};

/// `a` as a faer view (no copy).
pub(crate) fn fm(a: &DMatrix<f64>) -> MatRef<'_, f64> {
    MatRef::from_column_major_slice(a.as_slice(), a.nrows(), a.ncols())
}

/// `a` as a mutable faer view.
pub(crate) fn fm_mut(a: &mut DMatrix<f64>) -> MatMut<'_, f64> {
    let (r, c) = a.shape();
    MatMut::from_column_major_slice_mut(a.as_mut_slice(), r, c)
}

/// The block `a[i.., j..]` of shape `(r, c)` as a faer view.
pub(crate) fn fblock(a: &DMatrix<f64>, (i, j): (usize, usize), (r, c): (usize, usize)) -> MatRef<'_, f64> {
    fm(a).submatrix(i, j, r, c)
}

/// `dst ← alpha a b` (`add = false`) or `dst ← dst + alpha a b` (`add = true`), single-threaded.
pub(crate) fn mm(dst: MatMut<'_, f64>, add: bool, alpha: f64, a: MatRef<'_, f64>, b: MatRef<'_, f64>) {
    let work = a.nrows() * a.ncols() * b.ncols();
    matmul(dst, if add { Accum::Add } else { Accum::Replace }, a, b, alpha, Par::Seq);
    if work >= CLEAR_UPPER_WORK {
        clear_upper_state();
    }
}

/// Products of at least this many multiply-adds are followed by [`clear_upper_state`]: the EM's
/// and the dynamics fit's large ones. The LQR's (at most 33·26·33) stay below it; clearing after
/// them cost more than it saved when measured (backward 0.9 → 1.0 ms at a threshold of 0, EM
/// 30 → 14 ms with the clear after the large products).
const CLEAR_UPPER_WORK: usize = 40_000;

/// faer's larger kernels return with the upper halves of the vector registers dirty (no
/// `vzeroupper`); until something clears them, every legacy-SSE instruction of the code that
/// follows (ours is compiled for baseline x86-64) pays a merge penalty — measured here: an `exp`
/// loop 27× slower after one 500³ faer product. matrixmultiply's AVX kernels end with
/// `vzeroupper`, so one 6×6 product through nalgebra (≈ 0.3 µs) clears the state, safely.
pub(crate) fn clear_upper_state() {
    let a = DMatrix::<f64>::zeros(6, 6);
    let mut c = DMatrix::<f64>::zeros(6, 6);
    c.gemm(1.0, &a, &a, 0.0);
    std::hint::black_box(&c);
}

/// Column-major storage with column stride `ld`: entry `(i, j)` at `data[i + j·ld]`.
#[derive(Debug)]
pub(crate) struct Strided<S> {
    pub(crate) data: S,
    pub(crate) ld: usize,
}

/// `dst ← alpha a b` for a short `a` (`[m, k]`, column-major, contiguous) and `b` (`[k, n]`,
/// column-major with column stride `ldb`); `dst` is `[m, n]` with column stride `ldd`. For
/// m, k ≤ 8, plain loops on `a` padded to 8 rows: on 7×7×27 they take 0.30 µs here, faer's
/// small-matrix kernel 0.37–0.52 µs (masked 8-row AVX tiles plus its dispatch). Larger
/// shapes go to [`mm`].
pub(crate) fn small_mm(dst: Strided<&mut [f64]>, m: usize, a: &[f64], b: Strided<&[f64]>, n: usize, alpha: f64) {
    let (Strided { data: dst, ld: ldd }, Strided { data: b, ld: ldb }) = (dst, b);
    if m == 0 || n == 0 {
        return;
    }
    let k = a.len() / m;
    if m > 8 || k > 8 {
        let a = MatRef::from_column_major_slice(a, m, k);
        let b = MatRef::from_column_major_slice_with_stride(&b[..ldb * (n - 1) + k], k, n, ldb);
        let d = MatMut::from_column_major_slice_with_stride_mut(&mut dst[..ldd * (n - 1) + m], m, n, ldd);
        mm(d, false, alpha, a, b);
        return;
    }
    let mut ap = [[0.0f64; 8]; 8];
    for (p, c) in ap.iter_mut().zip(a.chunks_exact(m)) {
        p[..m].copy_from_slice(c);
    }
    for j in 0..n {
        let bj = &b[j * ldb..j * ldb + k];
        let mut acc = [0.0f64; 8];
        for (p, &bl) in ap.iter().zip(bj) {
            for (x, y) in acc.iter_mut().zip(p) {
                *x += bl * y;
            }
        }
        for (x, y) in dst[j * ldd..j * ldd + m].iter_mut().zip(&acc) {
            *x = alpha * y;
        }
    }
}

#[cfg(test)]
/// `aᵀ` as a strided view of `a`'s storage (no copy). Only for `matrixmultiply`'s path of
/// `gemm` (every dimension > 5): nalgebra 0.35's generic fallback mishandles vectors with a row
/// stride other than 1, which is why [`gemm_tn`]/[`gemm_nt`] pick the path themselves.
fn tr(a: &DMatrix<f64>) -> DMatrixView<'_, f64, Dyn, Dyn> {
    let (r, c) = a.shape();
    DMatrixView::<f64, Dyn, Dyn>::from_slice_with_strides(a.as_slice(), c, r, r.max(1), 1)
}

#[cfg(test)]
/// Whether nalgebra's `gemm` hands `c ← a b` (a `[m, k]`, c `[m, n]`) to `matrixmultiply`.
fn fast(m: usize, k: usize, n: usize) -> bool {
    m > 5 && n > 5 && k > 5
}

/// `c ← alpha aᵀ b + beta c`.
#[cfg(test)]
pub(crate) fn gemm_tn<S1, S3>(
    c: &mut Matrix<f64, Dyn, Dyn, S1>,
    alpha: f64,
    a: &DMatrix<f64>,
    b: &Matrix<f64, Dyn, Dyn, S3>,
    beta: f64,
) where
    S1: StorageMut<f64, Dyn, Dyn>,
    S3: Storage<f64, Dyn, Dyn>,
{
    if fast(a.ncols(), a.nrows(), c.ncols()) {
        c.gemm(alpha, &tr(a), b, beta);
    } else {
        c.gemm_tr(alpha, a, b, beta);
    }
}

/// `c ← alpha a bᵀ + beta c`.
#[cfg(test)]
pub(crate) fn gemm_nt<S1, S2>(
    c: &mut Matrix<f64, Dyn, Dyn, S1>,
    alpha: f64,
    a: &Matrix<f64, Dyn, Dyn, S2>,
    b: &DMatrix<f64>,
    beta: f64,
) where
    S1: StorageMut<f64, Dyn, Dyn>,
    S2: Storage<f64, Dyn, Dyn>,
{
    if fast(a.nrows(), a.ncols(), c.ncols()) {
        c.gemm(alpha, a, &tr(b), beta);
    } else {
        if beta == 0.0 {
            c.fill(0.0);
        } else {
            c.scale_mut(beta);
        }
        for k in 0..a.ncols() {
            c.ger(alpha, &a.column(k), &b.column(k), 1.0);
        }
    }
}

/// `dst ← srcᵀ`.
pub(crate) fn copy_transpose<S1: StorageMut<f64, Dyn, Dyn>>(dst: &mut Matrix<f64, Dyn, Dyn, S1>, src: &DMatrix<f64>) {
    for j in 0..src.ncols() {
        for i in 0..src.nrows() {
            dst[(j, i)] = src[(i, j)];
        }
    }
}

/// `y ← y + alpha·x` for same-shaped matrices.
pub(crate) fn add_scaled(y: &mut DMatrix<f64>, alpha: f64, x: &DMatrix<f64>) {
    debug_assert_eq!(y.shape(), x.shape());
    for (a, b) in y.as_mut_slice().iter_mut().zip(x.as_slice()) {
        *a += alpha * b;
    }
}

/// `a ← (a + aᵀ)/2`.
pub(crate) fn symmetrize(a: &mut DMatrix<f64>) {
    let n = a.nrows();
    let s = a.as_mut_slice();
    for j in 0..n {
        for i in j + 1..n {
            let v = 0.5 * (s[j * n + i] + s[i * n + j]);
            s[j * n + i] = v;
            s[i * n + j] = v;
        }
    }
}

/// Overwrites the SPD matrix `a` with its lower Cholesky factor `L` (`a = L Lᵀ`, upper part set to
/// zero). Returns `false`, leaving `a` partly overwritten, when `a` is not positive definite (a
/// non-positive or non-finite pivot).
pub(crate) fn cholesky_in_place(a: &mut DMatrix<f64>) -> bool {
    let n = a.nrows();
    debug_assert_eq!(n, a.ncols());
    let s = a.as_mut_slice();
    for j in 0..n {
        let mut d = s[j * n + j];
        for k in 0..j {
            d -= s[k * n + j] * s[k * n + j];
        }
        if d.is_nan() || d <= 0.0 || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        s[j * n + j] = d;
        for i in j + 1..n {
            let mut v = s[j * n + i];
            for k in 0..j {
                v -= s[k * n + i] * s[k * n + j];
            }
            s[j * n + i] = v / d;
        }
        for i in 0..j {
            s[j * n + i] = 0.0;
        }
    }
    true
}

/// Solves `L Lᵀ X = B` in place (`b` becomes `X`), `l` lower-triangular with a positive diagonal.
#[cfg(test)]
pub(crate) fn cholesky_solve(l: &DMatrix<f64>, b: &mut DMatrix<f64>) {
    cholesky_solve_slice(l, b.as_mut_slice());
}

/// [`cholesky_solve`] on column-major data: `b` holds one or more columns of length n.
#[cfg(test)]
pub(crate) fn cholesky_solve_slice(l: &DMatrix<f64>, b: &mut [f64]) {
    let n = l.nrows();
    let ls = l.as_slice();
    for col in b.chunks_exact_mut(n) {
        for i in 0..n {
            let mut v = col[i];
            for k in 0..i {
                v -= ls[k * n + i] * col[k];
            }
            col[i] = v / ls[i * n + i];
        }
        for i in (0..n).rev() {
            let mut v = col[i];
            for k in i + 1..n {
                v -= ls[i * n + k] * col[k];
            }
            col[i] = v / ls[i * n + i];
        }
    }
}

/// Partial Cholesky factorization of the SPD leading `n × n` block `A_11` of the `m × m`
/// symmetric matrix `A` stored column-major in `a` (column stride `ld ≥ m`, `n ≤ m`; only the
/// lower triangle of the first `n` columns is read): overwrites those columns, rows `j ≥` column,
/// with `[L_11; L_21]`, where `A_11 = L_11 L_11ᵀ` and `L_21 = A_21 L_11⁻ᵀ` (the first `n` columns
/// of the full factor); the rest of `a` is left as it was. Returns `false`, leaving `a` partly
/// overwritten, when `A_11` is not positive definite (a non-positive or non-finite pivot, as
/// [`cholesky_in_place`]).
///
/// Left-looking in panels of at most [`PANEL`] columns: each panel is first updated with the
/// columns left of it by one faer product, then factored by contiguous column `axpy`s (which the
/// compiler vectorizes). On the dynamics fit's 59×33, with [`solve_right_lower_in_place`] for
/// `F = L_21 L_11⁻¹`, ~7 µs where [`cholesky_in_place`] and [`cholesky_solve`] took ~24 µs;
/// faer 0.22's own `llt` is slower than [`cholesky_in_place`] at 33×33 (9–11 vs 3.9 µs, its
/// fixed cost dominates), and so are its triangular solves at this size.
pub(crate) fn cholesky_partial_strided(a: &mut [f64], ld: usize, m: usize, n: usize) -> bool {
    debug_assert!(n <= m && m <= ld && (n == 0 || a.len() >= ld * (n - 1) + m));
    let panels = n.div_ceil(PANEL);
    for p in 0..panels {
        let (j0, j1) = (p * n / panels, (p + 1) * n / panels);
        if j0 > 0 {
            // A[j0.., j0..j1] −= L[j0.., ..j0] L[j0..j1, ..j0]ᵀ
            let (left, right) = a.split_at_mut(j0 * ld);
            let l = MatRef::from_column_major_slice_with_stride(left, m, j0, ld);
            let w = j1 - j0;
            let dst = MatMut::from_column_major_slice_with_stride_mut(&mut right[..ld * (w - 1) + m], m, w, ld);
            mm(dst.submatrix_mut(j0, 0, m - j0, w), true, -1.0, l.subrows(j0, m - j0), l.subrows(j0, w).transpose());
        }
        for j in j0..j1 {
            let (left, right) = a.split_at_mut(j * ld);
            let cj = &mut right[j..m];
            for k in j0..j {
                let ck = &left[k * ld + j..k * ld + m];
                let ljk = ck[0];
                for (x, y) in cj.iter_mut().zip(ck) {
                    *x -= ljk * y;
                }
            }
            let d = cj[0];
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            let d = d.sqrt();
            cj[0] = d;
            let inv = 1.0 / d;
            for x in &mut cj[1..] {
                *x *= inv;
            }
        }
    }
    true
}

/// Columns per panel of [`cholesky_partial_strided`] and [`solve_right_lower_in_place`]: 33
/// columns make two panels (16 + 17).
const PANEL: usize = 20;

/// `B ← B L⁻¹` in place, for `b` (`rows × n`, column-major, contiguous) and the lower triangle
/// `L` (`n × n`, positive diagonal) of `l` (column-major, column stride `ld ≥ n`): back
/// substitution over the columns of `B` (contiguous column `axpy`s) in panels of at most
/// [`PANEL`] columns, from the right, each panel's update by the ones right of it one faer
/// product.
pub(crate) fn solve_right_lower_in_place(b: &mut [f64], rows: usize, l: &[f64], ld: usize, n: usize) {
    debug_assert!(b.len() == rows * n && n <= ld && (n == 0 || l.len() >= ld * (n - 1) + n));
    if rows == 0 || n == 0 {
        return;
    }
    let lv = MatRef::from_column_major_slice_with_stride(&l[..ld * (n - 1) + n], n, n, ld);
    let panels = n.div_ceil(PANEL);
    for p in (0..panels).rev() {
        let (j0, j1) = (p * n / panels, (p + 1) * n / panels);
        let (head, tail) = b.split_at_mut(j1 * rows);
        if j1 < n {
            // B[:, j0..j1] −= B[:, j1..] L[j1.., j0..j1]
            let bt = MatRef::from_column_major_slice(tail, rows, n - j1);
            let dst = MatMut::from_column_major_slice_mut(&mut head[j0 * rows..], rows, j1 - j0);
            mm(dst, true, -1.0, bt, lv.submatrix(j1, j0, n - j1, j1 - j0));
        }
        for k in (j0..j1).rev() {
            let (bk, right) = head[k * rows..].split_at_mut(rows);
            let lk = &l[k * ld + k + 1..k * ld + j1];
            for (bi, &lik) in right.chunks_exact(rows).zip(lk) {
                for (x, y) in bk.iter_mut().zip(bi) {
                    *x -= lik * y;
                }
            }
            let inv = 1.0 / l[k * ld + k];
            for x in bk.iter_mut() {
                *x *= inv;
            }
        }
    }
}

/// `out ← L⁻¹` for lower-triangular `l` with a positive diagonal.
pub(crate) fn lower_inverse(l: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    let n = l.nrows();
    let ls = l.as_slice();
    let o = out.as_mut_slice();
    o.fill(0.0);
    for c in 0..n {
        o[c * n + c] = 1.0 / ls[c * n + c];
        for i in c + 1..n {
            let mut v = 0.0;
            for k in c..i {
                v -= ls[k * n + i] * o[c * n + k];
            }
            o[c * n + i] = v / ls[i * n + i];
        }
    }
}

/// `out ← (L Lᵀ)⁻¹`, symmetric, using `scratch` (n×n) for `L⁻¹`.
pub(crate) fn cholesky_inverse(l: &DMatrix<f64>, scratch: &mut DMatrix<f64>, out: &mut DMatrix<f64>) {
    lower_inverse(l, scratch);
    let n = l.nrows();
    if n <= 8 {
        // (L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹: entry (i, j) is the dot product of columns i and j of L⁻¹ over
        // rows ≥ max(i, j) (L⁻¹ is lower triangular), symmetric by construction. For the LQR's
        // 7×7 this is ~3× cheaper than a faer call (its small-matrix dispatch dominates).
        let s = scratch.as_slice();
        let o = out.as_mut_slice();
        for j in 0..n {
            for i in j..n {
                let v: f64 = s[i * n + i..i * n + n].iter().zip(&s[j * n + i..j * n + n]).map(|(a, b)| a * b).sum();
                o[j * n + i] = v;
                o[i * n + j] = v;
            }
        }
        return;
    }
    mm(fm_mut(out), false, 1.0, fm(scratch).transpose(), fm(scratch));
    symmetrize(out);
}

/// `log det(L Lᵀ) = 2 Σ log L_ii`.
pub(crate) fn cholesky_logdet(l: &DMatrix<f64>) -> f64 {
    2.0 * (0..l.nrows()).map(|i| l[(i, i)].ln()).sum::<f64>()
}

/// The lower Cholesky factor of an SPD matrix, or `None`.
#[cfg(test)]
pub(crate) fn cholesky(a: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let mut l = a.clone();
    cholesky_in_place(&mut l).then_some(l)
}

/// `ln Σ exp(v)`, stable; `-∞` for an empty or all `-∞` input, `+∞` where an entry is.
pub(crate) fn logsumexp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !m.is_finite() {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_helpers_match_definitions() {
        let b = DMatrix::from_fn(7, 7, |i, j| ((i * 7 + j) as f64 * 0.37).sin());
        let a = &b * b.transpose() + DMatrix::identity(7, 7) * 0.5;
        let l = cholesky(&a).unwrap();
        assert!((&l * l.transpose() - &a).norm() < 1e-12);
        let mut s = DMatrix::zeros(7, 7);
        let mut inv = DMatrix::zeros(7, 7);
        cholesky_inverse(&l, &mut s, &mut inv);
        assert!((&inv * &a - DMatrix::identity(7, 7)).norm() < 1e-10);
        let mut x = DMatrix::from_fn(7, 3, |i, j| (i + j) as f64);
        let rhs = x.clone();
        cholesky_solve(&l, &mut x);
        assert!((&a * &x - rhs).norm() < 1e-10);
        assert!((cholesky_logdet(&l) - a.determinant().ln()).abs() < 1e-10);
        for (r, k, c) in [(7, 3, 7), (7, 7, 7), (2, 9, 3)] {
            let x = DMatrix::from_fn(k, r, |i, j| (i as f64 - 0.3 * j as f64).cos());
            let y = DMatrix::from_fn(k, c, |i, j| (i as f64 * 0.7 + j as f64).sin());
            let mut out = DMatrix::from_element(r, c, 1.0);
            gemm_tn(&mut out, 2.0, &x, &y, 0.5);
            assert!((&out - (x.transpose() * &y * 2.0 + DMatrix::from_element(r, c, 0.5))).norm() < 1e-12);
            let xt = x.transpose();
            let yt = y.transpose();
            let mut out = DMatrix::from_element(r, c, 1.0);
            gemm_nt(&mut out, 2.0, &xt, &yt, 0.5);
            assert!((&out - (&xt * &y * 2.0 + DMatrix::from_element(r, c, 0.5))).norm() < 1e-12);
            let mut tt = DMatrix::zeros(r, k);
            copy_transpose(&mut tt, &x);
            assert_eq!(tt, xt);
        }
        let mut neg = -a;
        assert!(!cholesky_in_place(&mut neg));
        assert!((logsumexp(&[1000.0, 1000.0]) - (1000.0 + 2f64.ln())).abs() < 1e-12);
    }
}
