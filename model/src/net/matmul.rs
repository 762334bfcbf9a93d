//! A bounds-checked f32 matrix product on strided slices, over the `gemm` crate that candle's
//! own matmul uses. The convolution kernels call it on im2col buffers and on tensors' storage
//! without building candle tensors for every image.

pub use gemm::Parallelism;

/// A read-only strided matrix view: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// A row-major `rows x cols` matrix.
    pub fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Mat { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose (a view, nothing moves).
    pub fn t(self) -> Self {
        Mat { rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs, ..self }
    }

    fn check(&self, what: &str) {
        assert!(self.rows > 0 && self.cols > 0, "{what}: empty matrix");
        let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
        assert!(last < self.data.len(), "{what}: view exceeds its slice");
    }
}

/// `dst = a b` (or `dst += a b` with `accumulate`), `dst` row-major `a.rows x b.cols`.
///
/// Panics on mismatched shapes or views that leave their slices.
pub fn matmul(dst: &mut [f32], a: Mat, b: Mat, accumulate: bool, parallelism: Parallelism) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(k, b.rows, "matmul: inner dimensions differ");
    assert_eq!(dst.len(), m * n, "matmul: destination size");
    a.check("matmul lhs");
    b.check("matmul rhs");
    // SAFETY: every index gemm touches lies inside the three slices (checked above: a view's
    // largest index is (rows-1) rs + (cols-1) cs, and dst is dense row-major m x n), `dst` is
    // borrowed mutably so it aliases neither input, and f32 is one of gemm's types.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}
