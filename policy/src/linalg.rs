//! Matrix products for the networks: column-major `f32` matrices (nalgebra's storage order)
//! multiplied by matrixmultiply's sgemm, the kernel nalgebra itself uses for f32, called directly
//! so that transposed operands are just strides (nalgebra's small-matrix fallback mis-handles
//! strided views). The networks' products are small (a layer's weights times a minibatch), where
//! sgemm spends much of its time packing both operands into a fresh buffer: on AVX-512 they go
//! to [`small`], a kernel that reads the weights in place and sums every entry in sgemm's own
//! order, so both give the same bits.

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
    #[cfg(target_arch = "x86_64")]
    if small::applies(alpha, a, beta) {
        small::gemm(a, b, beta, c);
        return;
    }
    packed(alpha, a, b, beta, c, (m, k, n));
}

/// [`gemm`] by matrixmultiply's sgemm; shapes checked by the caller.
fn packed(
    alpha: f32,
    a: Operand<'_>,
    b: Operand<'_>,
    beta: f32,
    c: &mut [f32],
    (m, k, n): (usize, usize, usize),
) {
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

/// `c = a · b + beta · c` for the networks' products on AVX-512: 64 rows × 4 columns of `c` at a
/// time in registers, the weights' columns read where they are (a transposed `a` is copied
/// transposed first, once per product), `b`'s entries broadcast through its strides; nothing is
/// packed. Every entry is summed as matrixmultiply's AVX-512 kernel sums it: fused multiply-adds
/// over k in order from zero, in runs of its KC = 256, each run added to `c` (`beta · c` for the
/// first), so the two agree to the bit (tests below) and a column's value never depends on the
/// columns beside it.
#[cfg(target_arch = "x86_64")]
mod small {
    use std::arch::x86_64::*;
    use std::cell::RefCell;

    use super::Operand;

    /// matrixmultiply's KC for f32 (archparam_defaults::S_KC).
    const KC: usize = 256;
    /// Largest `a` (m·k entries) taken here: 256 KB, within the L2 cache, transposed or not (a
    /// transposed one is copied in 8 × 8 AVX tiles, cheaper than sgemm packing it; measured).
    const MAX_A: usize = 256 * 256;

    pub fn applies(alpha: f32, a: Operand<'_>, beta: f32) -> bool {
        alpha == 1.0
            && (beta == 0.0 || beta == 1.0)
            && a.rows * a.cols <= MAX_A
            && std::arch::is_x86_feature_detected!("avx512f")
    }

    thread_local! {
        /// A transposed `a`, copied column-major.
        static TRANSPOSED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    }

    /// `gemm` for what [`applies`]; shapes checked by the caller.
    pub fn gemm(a: Operand<'_>, b: Operand<'_>, beta: f32, c: &mut [f32]) {
        let (m, k) = a.shape();
        let n = b.shape().1;
        let (rsb, csb) = b.strides();
        let run = |a: &[f32], c: &mut [f32]| {
            // SAFETY: applies() checked AVX-512F; `a` holds m × k column-major, `b` reaches
            // (k − 1)·rsb + (n − 1)·csb < its length (the caller's asserts), `c` holds m × n.
            unsafe {
                product(
                    m,
                    k,
                    n,
                    a.as_ptr(),
                    b.data.as_ptr(),
                    rsb,
                    csb,
                    beta,
                    c.as_mut_ptr(),
                )
            }
        };
        if !a.transpose || k == 0 {
            run(a.data, c);
            return;
        }
        TRANSPOSED.with(|t| {
            let mut t = t.borrow_mut();
            t.resize(m * k, 0.0);
            transpose(&a.data[..m * k], k, m, &mut t);
            run(&t, c);
        });
    }

    /// `t` (m × k column-major) = the transpose of `a` (k × m column-major), in 8 × 8 tiles
    /// (whole tiles with AVX shuffles, the edges one entry at a time). A copy: no arithmetic.
    fn transpose(a: &[f32], k: usize, m: usize, t: &mut [f32]) {
        const TILE: usize = 8;
        assert!(a.len() == m * k && t.len() == m * k, "transpose: sizes");
        let (whole_m, whole_k) = (m / TILE * TILE, k / TILE * TILE);
        for i0 in (0..whole_m).step_by(TILE) {
            for p0 in (0..whole_k).step_by(TILE) {
                // SAFETY: gemm runs here only where applies() found AVX-512F (so AVX); the tile's
                // rows i0..i0 + 8 of `a` (each from p0, 8 long) end at (i0 + 7)·k + p0 + 8 ≤ m·k,
                // and its columns of `t` at (p0 + 7)·m + i0 + 8 ≤ m·k.
                unsafe {
                    transpose8(
                        a.as_ptr().add(i0 * k + p0),
                        k,
                        t.as_mut_ptr().add(p0 * m + i0),
                        m,
                    )
                };
            }
        }
        let edge = |t: &mut [f32], is: std::ops::Range<usize>, ps: std::ops::Range<usize>| {
            for i in is {
                for p in ps.clone() {
                    t[p * m + i] = a[i * k + p];
                }
            }
        };
        edge(t, 0..whole_m, whole_k..k);
        edge(t, whole_m..m, 0..k);
    }

    /// The 8 × 8 tile at `a` (rows `lda` apart) transposed into `t` (rows `ldt` apart).
    #[target_feature(enable = "avx")]
    unsafe fn transpose8(a: *const f32, lda: usize, t: *mut f32, ldt: usize) {
        // SAFETY (all loads and stores): the caller's tile, 8 rows of 8 entries on each side.
        let r: [__m256; 8] = std::array::from_fn(|j| unsafe { _mm256_loadu_ps(a.add(j * lda)) });
        let (t0, t1) = (
            _mm256_unpacklo_ps(r[0], r[1]),
            _mm256_unpackhi_ps(r[0], r[1]),
        );
        let (t2, t3) = (
            _mm256_unpacklo_ps(r[2], r[3]),
            _mm256_unpackhi_ps(r[2], r[3]),
        );
        let (t4, t5) = (
            _mm256_unpacklo_ps(r[4], r[5]),
            _mm256_unpackhi_ps(r[4], r[5]),
        );
        let (t6, t7) = (
            _mm256_unpacklo_ps(r[6], r[7]),
            _mm256_unpackhi_ps(r[6], r[7]),
        );
        const LO: i32 = 0b01_00_01_00;
        const HI: i32 = 0b11_10_11_10;
        let u = [
            _mm256_shuffle_ps::<LO>(t0, t2),
            _mm256_shuffle_ps::<HI>(t0, t2),
            _mm256_shuffle_ps::<LO>(t1, t3),
            _mm256_shuffle_ps::<HI>(t1, t3),
            _mm256_shuffle_ps::<LO>(t4, t6),
            _mm256_shuffle_ps::<HI>(t4, t6),
            _mm256_shuffle_ps::<LO>(t5, t7),
            _mm256_shuffle_ps::<HI>(t5, t7),
        ];
        for j in 0..4 {
            let low = _mm256_permute2f128_ps::<0x20>(u[j], u[j + 4]);
            let high = _mm256_permute2f128_ps::<0x31>(u[j], u[j + 4]);
            unsafe {
                _mm256_storeu_ps(t.add(j * ldt), low);
                _mm256_storeu_ps(t.add((j + 4) * ldt), high);
            }
        }
    }

    #[cfg(test)]
    #[test]
    fn the_tiled_transpose_is_the_transpose() {
        if !std::arch::is_x86_feature_detected!("avx") {
            eprintln!("no AVX here: the kernel (and its transpose) never runs");
            return;
        }
        for m in [1, 7, 8, 9, 16, 64, 65, 256] {
            for k in [1, 7, 8, 9, 64, 257] {
                let a: Vec<f32> = (0..m * k).map(|x| x as f32).collect();
                let mut t = vec![f32::NAN; m * k];
                transpose(&a, k, m, &mut t);
                for i in 0..m {
                    for p in 0..k {
                        assert_eq!(t[p * m + i], a[i * k + p], "{m}×{k} at ({i}, {p})");
                    }
                }
            }
        }
    }

    /// Rows in blocks of 64 (four registers, the last masked), columns in fours.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn product(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        b: *const f32,
        rsb: isize,
        csb: isize,
        beta: f32,
        c: *mut f32,
    ) {
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(64);
            let (a, c) = unsafe { (a.add(i), c.add(i)) };
            let block = Block {
                rows,
                ld: m,
                k,
                rsb,
                csb,
                beta,
            };
            unsafe {
                match rows.div_ceil(16) {
                    1 => block.columns::<1>(n, a, b, c),
                    2 => block.columns::<2>(n, a, b, c),
                    3 => block.columns::<3>(n, a, b, c),
                    _ => block.columns::<4>(n, a, b, c),
                }
            }
            i += rows;
        }
    }

    /// One block of up to 64 rows of `c`; `ld`: the column stride of both `a` and `c` (m).
    #[derive(Clone, Copy)]
    struct Block {
        rows: usize,
        ld: usize,
        k: usize,
        rsb: isize,
        csb: isize,
        beta: f32,
    }

    impl Block {
        #[target_feature(enable = "avx512f")]
        unsafe fn columns<const NR: usize>(
            self,
            n: usize,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
        ) {
            let mut j = 0;
            unsafe {
                while j + 4 <= n {
                    self.tile::<NR, 4>(a, b.offset(j as isize * self.csb), c.add(j * self.ld));
                    j += 4;
                }
                while j < n {
                    self.tile::<NR, 1>(a, b.offset(j as isize * self.csb), c.add(j * self.ld));
                    j += 1;
                }
            }
        }

        /// `NR` registers of rows × `NC` columns: each run of KC products summed from zero
        /// with fused multiply-adds, then added to `c` (the first run to `beta · c`).
        #[target_feature(enable = "avx512f")]
        unsafe fn tile<const NR: usize, const NC: usize>(
            self,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
        ) {
            let mut masks = [u16::MAX; NR];
            let tail = self.rows - 16 * (NR - 1);
            if tail < 16 {
                masks[NR - 1] = ((1u32 << tail) - 1) as u16;
            }
            let c_at = |col: usize, r: usize| unsafe { c.add(col * self.ld + 16 * r) };
            if self.k == 0 && self.beta == 0.0 {
                for col in 0..NC {
                    for (r, &mask) in masks.iter().enumerate() {
                        unsafe { _mm512_mask_storeu_ps(c_at(col, r), mask, _mm512_setzero_ps()) };
                    }
                }
            }
            let mut start = 0;
            while start < self.k {
                let end = (start + KC).min(self.k);
                let mut acc = [[_mm512_setzero_ps(); NR]; NC];
                for p in start..end {
                    let mut column = [_mm512_setzero_ps(); NR];
                    for (r, (v, &mask)) in column.iter_mut().zip(&masks).enumerate() {
                        *v = unsafe { _mm512_maskz_loadu_ps(mask, a.add(p * self.ld + 16 * r)) };
                    }
                    for (col, acc) in acc.iter_mut().enumerate() {
                        let x =
                            unsafe { *b.offset(p as isize * self.rsb + col as isize * self.csb) };
                        let x = _mm512_set1_ps(x);
                        for (acc, &v) in acc.iter_mut().zip(&column) {
                            *acc = _mm512_fmadd_ps(v, x, *acc);
                        }
                    }
                }
                let keep = start > 0 || self.beta != 0.0;
                for (col, acc) in acc.iter().enumerate() {
                    for (r, (&sum, &mask)) in acc.iter().zip(&masks).enumerate() {
                        let out = if keep {
                            let old = unsafe { _mm512_maskz_loadu_ps(mask, c_at(col, r)) };
                            _mm512_add_ps(sum, old)
                        } else {
                            sum
                        };
                        unsafe { _mm512_mask_storeu_ps(c_at(col, r), mask, out) };
                    }
                }
                start = end;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_pcg::Pcg64;

    use super::{Operand, gemm, packed};

    /// The networks' kernel gives matrixmultiply's bits, whatever the shape, transposes and β.
    #[test]
    fn every_product_is_sgemm_to_the_bit() {
        let mut rng = Pcg64::seed_from_u64(5);
        let mut draw =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-2.0..2.0)).collect() };
        let mut cases = 0;
        for m in [1, 3, 16, 17, 64, 65, 100, 256] {
            for k in [0, 1, 3, 11, 64, 256, 257, 300] {
                for n in [1, 3, 4, 5, 64] {
                    for (ta, tb, beta) in [
                        (false, false, 1.0),
                        (false, true, 0.0),
                        (true, false, 0.0),
                        (true, true, 1.0),
                        (false, false, 0.0),
                    ] {
                        let (a, b, c0) = (draw(m * k), draw(k * n), draw(m * n));
                        let a = if ta {
                            Operand::new(&a, k, m).t()
                        } else {
                            Operand::new(&a, m, k)
                        };
                        let b = if tb {
                            Operand::new(&b, n, k).t()
                        } else {
                            Operand::new(&b, k, n)
                        };
                        let (mut ours, mut theirs) = (c0.clone(), c0.clone());
                        gemm(1.0, a, b, beta, &mut ours);
                        packed(1.0, a, b, beta, &mut theirs, (m, k, n));
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(
                            bits(&ours),
                            bits(&theirs),
                            "{m}×{k}×{n}, transposed {ta} {tb}, β {beta}"
                        );
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 8 * 8 * 5 * 5);
    }
}
