//! `C = A·B + β·C` for f32 (training) on the `gemm` crate's kernels and for
//! f64 (certification) on matrixmultiply's, with the bounds checks that make
//! the unsafe calls safe.
//!
//! Two crates, because the two products want different things. Training's
//! f32 products are nearly the whole cost of a step; on the products of a
//! step in the sample-major layout `nn::network` uses, the gemm crate (with
//! its AVX-512 kernels) ran the 64-wide ones of a 2×64 network 1.1–1.7×
//! faster than matrixmultiply here and the 200-wide ones of a 4×200 network
//! as fast (AMD EPYC; `cargo bench --bench kernels` measures both). The f64
//! products feed the certificate: their rounding is bounded for any
//! summation order, and keeping them on the kernels they were checked on
//! leaves the certified function's evaluation exactly as it was.

/// Elements a strided `rows × cols` matrix reaches (for the bounds check).
fn extent(rows: usize, cols: usize, (rs, cs): (isize, isize)) -> usize {
    if rows == 0 || cols == 0 {
        return 0;
    }
    (rows - 1) * rs as usize + (cols - 1) * cs as usize + 1
}

/// The checks both products make before their unsafe call.
#[allow(clippy::too_many_arguments)]
fn check<T>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    a_strides: (isize, isize),
    b: &[T],
    b_strides: (isize, isize),
    c: &[T],
) {
    assert!(a_strides.0 >= 0 && a_strides.1 >= 0 && b_strides.0 >= 0 && b_strides.1 >= 0);
    assert!(a.len() >= extent(m, k, a_strides), "a is too short");
    assert!(b.len() >= extent(k, n, b_strides), "b is too short");
    assert!(c.len() >= m * n, "c is too short");
}

/// `c (m × n, row-major) = a (m × k) · b (k × n) + beta · c`, with `a` and
/// `b` given by (row, column) strides so that transposes are free. An empty
/// inner dimension leaves `beta · c` (zero for `beta = 0`, whatever `c` held).
// Mirrors the BLAS signature it wraps.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (isize, isize),
    b: &[f32],
    b_strides: (isize, isize),
    beta: f32,
    c: &mut [f32],
) {
    check(m, k, n, a, a_strides, b, b_strides, c);
    if k == 0 {
        let c = &mut c[..m * n];
        if beta == 0.0 {
            c.fill(0.0);
        } else {
            c.iter_mut().for_each(|v| *v *= beta);
        }
        return;
    }
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: `check` keeps every strided access inside the slices, and `c`
    // is a unique borrow, so it aliases neither input. `gemm` computes
    // `dst = alpha·dst + beta·lhs·rhs` with (column, row) strides, and reads
    // `dst` only when told to.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            a_strides.1,
            a_strides.0,
            b.as_ptr(),
            b_strides.1,
            b_strides.0,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// [`sgemm`] in f64, on matrixmultiply (see the module comment).
#[allow(clippy::too_many_arguments)]
pub fn dgemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f64],
    a_strides: (isize, isize),
    b: &[f64],
    b_strides: (isize, isize),
    beta: f64,
    c: &mut [f64],
) {
    check(m, k, n, a, a_strides, b, b_strides, c);
    // SAFETY: as in `sgemm`.
    unsafe {
        matrixmultiply::dgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            a_strides.0,
            a_strides.1,
            b.as_ptr(),
            b_strides.0,
            b_strides.1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::sgemm;

    fn naive(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        sa: (usize, usize),
        b: &[f32],
        sb: (usize, usize),
    ) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|p| a[i * sa.0 + p * sa.1] * b[p * sb.0 + j * sb.1])
                    .sum();
            }
        }
        c
    }

    #[test]
    fn sgemm_matches_plain_loops_for_every_transpose_and_beta() {
        let (m, k, n) = (7, 5, 9);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        for (sa, sb) in [
            ((k, 1), (n, 1)),
            ((1, m), (n, 1)),
            ((k, 1), (1, k)),
            ((1, m), (1, k)),
        ] {
            let want = naive(m, k, n, &a, sa, &b, sb);
            let strides = |s: (usize, usize)| (s.0 as isize, s.1 as isize);
            // beta = 0 ignores what c held (NaN here); beta = 1 adds to it.
            let mut c = vec![f32::NAN; m * n];
            sgemm(m, k, n, &a, strides(sa), &b, strides(sb), 0.0, &mut c);
            let mut acc = vec![1.0; m * n];
            sgemm(m, k, n, &a, strides(sa), &b, strides(sb), 1.0, &mut acc);
            for ((c, acc), want) in c.iter().zip(&acc).zip(&want) {
                assert!((c - want).abs() < 1e-5, "{sa:?} {sb:?}: {c} vs {want}");
                assert!((acc - 1.0 - want).abs() < 1e-5);
            }
        }
        // An empty inner dimension: the product is zero.
        let mut c = vec![f32::NAN; 6];
        sgemm(2, 0, 3, &[], (0, 1), &[], (3, 1), 0.0, &mut c);
        assert_eq!(c, vec![0.0; 6]);
    }
}
