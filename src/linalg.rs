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

/// Products below this (in m * n * k) are split by columns into one plain product per thread;
/// gemm's own threading pays off only for larger ones (measured on the batch-1 forward).
const COLUMN_SPLIT_MAX_WORK: usize = 1 << 25;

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
    let work = m * n * k;
    if threads > 1 && work >= PARALLEL_MIN_WORK && work < COLUMN_SPLIT_MAX_WORK && n >= 32 * threads {
        // One column block per thread, each a single-threaded product into its own columns.
        let block = n.div_ceil(threads).next_multiple_of(16);
        let dst_addr = dst.as_mut_ptr() as usize;
        rayon::scope(|scope| {
            for j0 in (0..n).step_by(block) {
                let cols = block.min(n - j0);
                scope.spawn(move |_| {
                    // SAFETY: the blocks write disjoint column ranges [j0, j0 + cols) of `dst`,
                    // all inside the (m, n) region checked above; reads stay inside the views.
                    unsafe { gemm_raw(m, cols, k, (dst_addr as *mut f32).add(j0), n, accumulate, lhs, rhs, j0, Parallelism::None) }
                });
            }
        });
        return;
    }
    let parallelism = if threads > 1 && work >= PARALLEL_MIN_WORK { Parallelism::Rayon(threads) } else { Parallelism::None };
    // SAFETY: the assertions above keep every element gemm reads or writes inside the slices.
    unsafe { gemm_raw(m, n, k, dst.as_mut_ptr(), n, accumulate, lhs, rhs, 0, parallelism) }
}

/// `dst[.., ..cols]` (row stride `ld`) = lhs @ rhs[.., j0..j0 + cols].
///
/// # Safety
/// `dst` must be valid for writes of `m` rows of `cols` elements at row stride `ld`, and the
/// views must hold every element they describe.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    m: usize,
    cols: usize,
    k: usize,
    dst: *mut f32,
    ld: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
    j0: usize,
    parallelism: Parallelism,
) {
    gemm::gemm(
        m,
        cols,
        k,
        dst,
        1,
        ld as isize,
        accumulate,
        lhs.data.as_ptr(),
        lhs.cs as isize,
        lhs.rs as isize,
        rhs.data.as_ptr().add(j0 * rhs.cs),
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

    #[test]
    fn threaded_column_split_equals_one_thread() {
        let (m, k, n) = (70, 90, 223);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.1).collect();
        let mut one = vec![0.0; m * n];
        let mut two = vec![1.0; m * n];
        matmul(&mut one, View::new(&a, m, k), View::new(&b, k, n), false, 1);
        matmul(&mut two, View::new(&a, m, k), View::new(&b, k, n), false, 2);
        assert_eq!(one, two);
        // Transposed right-hand side, accumulating.
        let bt: Vec<f32> = (0..n * k).map(|i| ((i * 3 % 7) as f32 - 3.0) * 0.1).collect();
        let mut one = vec![0.5; m * n];
        let mut two = vec![0.5; m * n];
        matmul(&mut one, View::new(&a, m, k), View::new(&bt, n, k).t(), true, 1);
        matmul(&mut two, View::new(&a, m, k), View::new(&bt, n, k).t(), true, 2);
        assert_eq!(one, two);
    }
}
