//! Dense products through the `gemm` crate (runtime AVX2/AVX-512 dispatch), behind a small
//! safe wrapper: strided matrix views that are bounds-checked once per call.

use gemm::Parallelism;

/// A read-only matrix view: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    /// A row-major (rows, cols) matrix.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        View { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose, without copying.
    pub fn t(self) -> Self {
        View { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    fn fits(&self) -> bool {
        self.rows == 0 || self.cols == 0 || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// Products smaller than this run on one thread: handing work out costs more than it saves.
const PARALLEL_MIN_WORK: usize = 1 << 18;

/// `dst (m, n) = lhs (m, k) @ rhs (k, n)`, or `dst += ...` with `accumulate`; `dst` row-major.
pub fn matmul(dst: &mut [f32], lhs: View, rhs: View, accumulate: bool, threads: usize) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert_eq!(rhs.rows, k, "inner dimensions differ");
    assert!(dst.len() >= m * n && lhs.fits() && rhs.fits(), "matrix view out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    let parallelism =
        if threads > 1 && m * n * k >= PARALLEL_MIN_WORK { Parallelism::Rayon(threads) } else { Parallelism::None };
    // SAFETY: the assertions above keep every element gemm reads or writes inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_with_transposed_views_and_accumulation() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // (2, 3)
        let b = [1.0, 0.0, 2.0, 1.0, 0.0, 3.0]; // (3, 2)
        let mut c = [0.0; 4];
        matmul(&mut c, View::new(&a, 2, 3), View::new(&b, 3, 2), false, 1);
        assert_eq!(c, [5.0, 11.0, 14.0, 23.0]);
        matmul(&mut c, View::new(&a, 2, 3), View::new(&b, 3, 2), true, 1);
        assert_eq!(c, [10.0, 22.0, 28.0, 46.0]);
        // a^T a: (3, 3)
        let mut d = [0.0; 9];
        matmul(&mut d, View::new(&a, 2, 3).t(), View::new(&a, 2, 3), false, 1);
        assert_eq!(d, [17.0, 22.0, 27.0, 22.0, 29.0, 36.0, 27.0, 36.0, 45.0]);
    }
}
