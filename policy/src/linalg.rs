//! Matrix products for the networks: column-major `f32` matrices (nalgebra's storage order)
//! multiplied by matrixmultiply's sgemm, the kernel nalgebra itself uses for f32. Called directly
//! so that transposed operands are just strides (nalgebra's small-matrix fallback mis-handles
//! strided views) and no transpose is ever copied.

/// An operand: a column-major `rows × cols` matrix in `data`, used as is or transposed.
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub transpose: bool,
}

impl<'a> Operand<'a> {
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Operand<'a> {
        Operand {
            data,
            rows,
            cols,
            transpose: false,
        }
    }

    pub fn of(m: &'a nalgebra::DMatrix<f32>) -> Operand<'a> {
        Operand::new(m.as_slice(), m.nrows(), m.ncols())
    }

    pub fn t(self) -> Operand<'a> {
        Operand {
            transpose: !self.transpose,
            ..self
        }
    }

    /// Shape after the optional transpose.
    fn shape(&self) -> (usize, usize) {
        if self.transpose {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }

    /// (row stride, column stride) of the operand after the optional transpose.
    fn strides(&self) -> (isize, isize) {
        let rows = self.rows as isize;
        if self.transpose { (rows, 1) } else { (1, rows) }
    }
}

/// `c = alpha · a · b + beta · c`, `c` column-major with a's rows and b's columns.
///
/// # Panics
/// On mismatched shapes or slices shorter than their shapes.
pub fn gemm(alpha: f32, a: Operand<'_>, b: Operand<'_>, beta: f32, c: &mut [f32]) {
    let (m, k) = a.shape();
    let (k2, n) = b.shape();
    assert_eq!(k, k2, "gemm: inner dimensions differ");
    assert!(
        a.data.len() >= a.rows * a.cols && b.data.len() >= b.rows * b.cols,
        "gemm: short operand"
    );
    assert!(c.len() >= m * n, "gemm: short output");
    if m == 0 || n == 0 {
        return;
    }
    let ((rsa, csa), (rsb, csb)) = (a.strides(), b.strides());
    // SAFETY: the asserts above keep every index the strides reach inside the three slices, and
    // `c` cannot alias `a` or `b` (it is borrowed mutably).
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.data.as_ptr(),
            rsa,
            csa,
            b.data.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            1,
            m as isize,
        );
    }
}

/// Floating-point operations of a product of an `m × k` and a `k × n` matrix (2·m·n·k).
pub fn gemm_flops(m: usize, n: usize, k: usize) -> f64 {
    2.0 * m as f64 * n as f64 * k as f64
}
