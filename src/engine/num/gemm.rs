//! `C = A·B + β·C` on matrixmultiply's kernels, for f32 (training) and f64
//! (certification), with the bounds checks that make the unsafe call safe.

/// Elements a strided `rows × cols` matrix reaches (for the bounds check).
fn extent(rows: usize, cols: usize, (rs, cs): (isize, isize)) -> usize {
    if rows == 0 || cols == 0 {
        return 0;
    }
    (rows - 1) * rs as usize + (cols - 1) * cs as usize + 1
}

macro_rules! gemm {
    ($name:ident, $t:ty, $kernel:path) => {
        /// `c (m × n, row-major) = a (m × k) · b (k × n) + beta · c`, with `a`
        /// and `b` given by (row, column) strides so that transposes are free.
        // Mirrors the BLAS signature it wraps.
        #[allow(clippy::too_many_arguments)]
        pub fn $name(
            m: usize,
            k: usize,
            n: usize,
            a: &[$t],
            a_strides: (isize, isize),
            b: &[$t],
            b_strides: (isize, isize),
            beta: $t,
            c: &mut [$t],
        ) {
            assert!(a_strides.0 >= 0 && a_strides.1 >= 0 && b_strides.0 >= 0 && b_strides.1 >= 0);
            assert!(a.len() >= extent(m, k, a_strides), "a is too short");
            assert!(b.len() >= extent(k, n, b_strides), "b is too short");
            assert!(c.len() >= m * n, "c is too short");
            // SAFETY: the asserts keep every strided access inside the
            // slices, and `c` is a unique borrow, so it aliases neither input.
            unsafe {
                $kernel(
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
    };
}

gemm!(sgemm, f32, matrixmultiply::sgemm);
gemm!(dgemm, f64, matrixmultiply::dgemm);
