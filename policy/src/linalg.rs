//! Matrix products for the networks: column-major `f32` matrices (nalgebra's storage order)
//! multiplied by matrixmultiply's sgemm, the kernel nalgebra itself uses for f32, called directly
//! so that transposed operands are just strides (nalgebra's small-matrix fallback mis-handles
//! strided views). The networks' products are small (a layer's weights times a minibatch), where
//! sgemm spends much of its time packing both operands into a fresh buffer: on AVX-512 or AVX2
//! with FMA they go to [`small`], a kernel that reads the weights in place and sums every entry
//! in sgemm's own order, so both give the same bits.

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
    if let Some(kernel) = small::kernel(alpha, a, beta) {
        small::gemm(kernel, a, b, beta, c);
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

/// `c = a · b + beta · c` for the networks' products on AVX-512 or AVX2 with FMA: a tile of `c`
/// at a time in registers (64 rows × 4 columns in 16 AVX-512 registers, 16 rows × 6 columns in 12
/// AVX2 ones, which have 16 in all), the weights' columns read where they are (a transposed `a`
/// is copied transposed first, once per product), `b`'s entries broadcast through its strides;
/// nothing is packed.
/// Every entry is summed as matrixmultiply's kernels for these CPUs sum it: fused multiply-adds
/// over k in order from zero, in runs of its KC = 256, each run added to `c` (`beta · c` for the
/// first), so the two agree to the bit (tests below) and a column's value never depends on the
/// columns beside it, nor on the CPU.
#[cfg(target_arch = "x86_64")]
mod small {
    use std::arch::x86_64::*;
    use std::cell::RefCell;

    use super::Operand;

    /// matrixmultiply's KC for f32 (archparam_defaults::S_KC), the same for all its x86 kernels.
    const KC: usize = 256;
    /// Largest `a` (m·k entries) taken here: 256 KB, within the L2 cache, transposed or not (a
    /// transposed one is copied in 8 × 8 AVX tiles, cheaper than sgemm packing it; measured).
    const MAX_A: usize = 256 * 256;

    /// Which copy of the kernel this CPU runs (matrixmultiply picks its kernel the same way).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Kernel {
        Avx512,
        Avx2Fma,
    }

    impl Kernel {
        /// Every kernel, widest first.
        pub const ALL: [Kernel; 2] = [Kernel::Avx512, Kernel::Avx2Fma];

        /// Whether this CPU has what the kernel was compiled for.
        pub fn runs_here(self) -> bool {
            match self {
                Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                Kernel::Avx2Fma => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
            }
        }

        /// The widest kernel this CPU has, if any.
        pub fn detect() -> Option<Kernel> {
            Kernel::ALL.into_iter().find(|k| k.runs_here())
        }
    }

    /// The kernel for this product, where one applies.
    pub fn kernel(alpha: f32, a: Operand<'_>, beta: f32) -> Option<Kernel> {
        if alpha == 1.0 && (beta == 0.0 || beta == 1.0) && a.rows * a.cols <= MAX_A {
            Kernel::detect()
        } else {
            None
        }
    }

    thread_local! {
        /// A transposed `a`, copied column-major.
        static TRANSPOSED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    }

    /// `gemm` for what [`kernel`] found; shapes checked by the caller.
    pub fn gemm(kernel: Kernel, a: Operand<'_>, b: Operand<'_>, beta: f32, c: &mut [f32]) {
        let (m, k) = a.shape();
        let n = b.shape().1;
        let (rsb, csb) = b.strides();
        let run = |a: &[f32], c: &mut [f32]| {
            let args = Product {
                m,
                k,
                n,
                a: a.as_ptr(),
                b: b.data.as_ptr(),
                rsb,
                csb,
                beta,
                c: c.as_mut_ptr(),
            };
            // SAFETY: `kernel` was detected on this CPU; `a` holds m × k column-major, `b`
            // reaches (k − 1)·rsb + (n − 1)·csb < its length (the caller's asserts), `c` holds
            // m × n.
            unsafe {
                match kernel {
                    Kernel::Avx512 => args.avx512(),
                    Kernel::Avx2Fma => args.avx2_fma(),
                }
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
                // SAFETY: gemm runs here only where kernel() found AVX-512F or AVX2 (so AVX); the
                // tile's rows i0..i0 + 8 of `a` (each from p0, 8 long) end at
                // (i0 + 7)·k + p0 + 8 ≤ m·k, and its columns of `t` at (p0 + 7)·m + i0 + 8 ≤ m·k.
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
            // Under CI a CPU whose flags list AVX must run this test, not skip it.
            let listed = super::tests::cpu_flags().contains(&"avx".to_string());
            assert!(
                !(listed && std::env::var_os("CI").is_some()),
                "/proc/cpuinfo lists avx, but the transpose was not checked"
            );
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

    /// One register's operations, masked to its first `lanes` entries where a block's rows end.
    /// The methods are only called from functions compiled for the instruction set, into which
    /// they inline.
    trait Lanes {
        const LANES: usize;
        /// Registers of rows in a block.
        const BLOCK_REGS: usize;
        type V: Copy;
        type Mask: Copy;
        unsafe fn mask(lanes: usize) -> Self::Mask;
        unsafe fn zero() -> Self::V;
        unsafe fn splat(x: f32) -> Self::V;
        unsafe fn load(p: *const f32, mask: Self::Mask) -> Self::V;
        unsafe fn store(p: *mut f32, mask: Self::Mask, v: Self::V);
        unsafe fn load_all(p: *const f32) -> Self::V;
        unsafe fn store_all(p: *mut f32, v: Self::V);
        /// a · b + c, rounded once.
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    }

    struct Avx512;

    impl Lanes for Avx512 {
        const LANES: usize = 16;
        const BLOCK_REGS: usize = 4;
        type V = __m512;
        type Mask = u16;
        #[inline(always)]
        unsafe fn mask(lanes: usize) -> u16 {
            ((1u32 << lanes) - 1) as u16
        }
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            unsafe { _mm512_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, mask: u16) -> __m512 {
            unsafe { _mm512_maskz_loadu_ps(mask, p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, mask: u16, v: __m512) {
            unsafe { _mm512_mask_storeu_ps(p, mask, v) }
        }
        #[inline(always)]
        unsafe fn load_all(p: *const f32) -> __m512 {
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store_all(p: *mut f32, v: __m512) {
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_add_ps(a, b) }
        }
    }

    struct Avx2Fma;

    impl Lanes for Avx2Fma {
        const LANES: usize = 8;
        // 16 registers: 2 × 6 accumulators, 2 columns of `a`, a broadcast and a mask (3 × 4
        // spilled one and measured slower than sgemm).
        const BLOCK_REGS: usize = 2;
        type V = __m256;
        type Mask = __m256i;
        #[inline(always)]
        unsafe fn mask(lanes: usize) -> __m256i {
            // Lane i is on (all ones) where i < lanes.
            unsafe {
                _mm256_cmpgt_epi32(
                    _mm256_set1_epi32(lanes as i32),
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                )
            }
        }
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            unsafe { _mm256_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, mask: __m256i) -> __m256 {
            unsafe { _mm256_maskload_ps(p, mask) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, mask: __m256i, v: __m256) {
            unsafe { _mm256_maskstore_ps(p, mask, v) }
        }
        #[inline(always)]
        unsafe fn load_all(p: *const f32) -> __m256 {
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store_all(p: *mut f32, v: __m256) {
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
    }

    /// One product's operands: `a` m × k column-major, `b` through its strides, `c` m × n.
    struct Product {
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        b: *const f32,
        rsb: isize,
        csb: isize,
        beta: f32,
        c: *mut f32,
    }

    impl Product {
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512(&self) {
            unsafe { self.run::<Avx512, 4>() }
        }

        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2_fma(&self) {
            unsafe { self.run::<Avx2Fma, 6>() }
        }

        /// Rows in blocks of `BLOCK_REGS` registers (the last masked), columns in `NC`s, then
        /// fours, then ones.
        #[inline(always)]
        unsafe fn run<S: Lanes, const NC: usize>(&self) {
            let mut i = 0;
            while i < self.m {
                let rows = (self.m - i).min(S::BLOCK_REGS * S::LANES);
                let (a, c) = unsafe { (self.a.add(i), self.c.add(i)) };
                let block = Block {
                    rows,
                    ld: self.m,
                    k: self.k,
                    rsb: self.rsb,
                    csb: self.csb,
                    beta: self.beta,
                };
                let (n, b) = (self.n, self.b);
                // Masks only where the block's last register is partial (AVX2's take registers).
                unsafe {
                    match (rows.div_ceil(S::LANES), rows % S::LANES != 0) {
                        (1, false) => block.columns::<S, 1, NC, false>(n, a, b, c),
                        (1, true) => block.columns::<S, 1, NC, true>(n, a, b, c),
                        (2, false) => block.columns::<S, 2, NC, false>(n, a, b, c),
                        (2, true) => block.columns::<S, 2, NC, true>(n, a, b, c),
                        (3, false) => block.columns::<S, 3, NC, false>(n, a, b, c),
                        (3, true) => block.columns::<S, 3, NC, true>(n, a, b, c),
                        (_, false) => block.columns::<S, 4, NC, false>(n, a, b, c),
                        (_, true) => block.columns::<S, 4, NC, true>(n, a, b, c),
                    }
                }
                i += rows;
            }
        }
    }

    /// One block of rows of `c`; `ld`: the column stride of both `a` and `c` (m).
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
        #[inline(always)]
        unsafe fn columns<S: Lanes, const NR: usize, const NC: usize, const MASKED: bool>(
            self,
            n: usize,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
        ) {
            let mut j = 0;
            unsafe {
                while j + NC <= n {
                    let (b, c) = (b.offset(j as isize * self.csb), c.add(j * self.ld));
                    self.tile::<S, NR, NC, MASKED>(a, b, c);
                    j += NC;
                }
                while j + 4 <= n {
                    let (b, c) = (b.offset(j as isize * self.csb), c.add(j * self.ld));
                    self.tile::<S, NR, 4, MASKED>(a, b, c);
                    j += 4;
                }
                while j < n {
                    let (b, c) = (b.offset(j as isize * self.csb), c.add(j * self.ld));
                    self.tile::<S, NR, 1, MASKED>(a, b, c);
                    j += 1;
                }
            }
        }

        /// `NR` registers of rows × `NC` columns: each run of KC products summed from zero
        /// with fused multiply-adds, then added to `c` (the first run to `beta · c`). With
        /// `MASKED`, the last register holds only the block's remaining rows.
        #[inline(always)]
        unsafe fn tile<S: Lanes, const NR: usize, const NC: usize, const MASKED: bool>(
            self,
            a: *const f32,
            b: *const f32,
            c: *mut f32,
        ) {
            let lanes = S::LANES;
            let mask = unsafe { S::mask(self.rows - lanes * (NR - 1)) };
            // `r` is a constant once the loops over registers unroll.
            let load = |p: *const f32, r: usize| unsafe {
                if MASKED && r + 1 == NR {
                    S::load(p, mask)
                } else {
                    S::load_all(p)
                }
            };
            let store = |p: *mut f32, r: usize, v: S::V| unsafe {
                if MASKED && r + 1 == NR {
                    S::store(p, mask, v)
                } else {
                    S::store_all(p, v)
                }
            };
            let c_at = |col: usize, r: usize| unsafe { c.add(col * self.ld + lanes * r) };
            if self.k == 0 && self.beta == 0.0 {
                for col in 0..NC {
                    for r in 0..NR {
                        store(c_at(col, r), r, unsafe { S::zero() });
                    }
                }
            }
            let mut start = 0;
            while start < self.k {
                let end = (start + KC).min(self.k);
                let mut acc = [[unsafe { S::zero() }; NR]; NC];
                for p in start..end {
                    let column: [S::V; NR] =
                        std::array::from_fn(|r| load(unsafe { a.add(p * self.ld + lanes * r) }, r));
                    for (col, acc) in acc.iter_mut().enumerate() {
                        let x =
                            unsafe { *b.offset(p as isize * self.rsb + col as isize * self.csb) };
                        let x = unsafe { S::splat(x) };
                        for (acc, &v) in acc.iter_mut().zip(&column) {
                            *acc = unsafe { S::fmadd(v, x, *acc) };
                        }
                    }
                }
                // A sum from +0 is never −0, so storing it is what sgemm's `α·ab + 0` stores.
                let keep = start > 0 || self.beta != 0.0;
                for (col, acc) in acc.iter().enumerate() {
                    for (r, &sum) in acc.iter().enumerate() {
                        let out = if keep {
                            unsafe { S::add(sum, load(c_at(col, r), r)) }
                        } else {
                            sum
                        };
                        store(c_at(col, r), r, out);
                    }
                }
                start = end;
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_pcg::Pcg64;

    use super::{Operand, packed};

    /// Every kernel this CPU can run (AVX-512 CPUs have AVX2 and FMA too), each compared with
    /// matrixmultiply, whose own kernel for the CPU sums in the same order.
    fn kernels() -> Vec<super::small::Kernel> {
        use super::small::Kernel;
        let kernels: Vec<_> = (Kernel::ALL.into_iter())
            .filter(|k| k.runs_here())
            .collect();
        eprintln!("kernels checked against sgemm: {kernels:?}");
        // Under CI, the CPU's own flags (read apart from the detection the kernels use) must
        // find each kernel they allow among those checked: a test that checks nothing fails.
        if std::env::var_os("CI").is_some() {
            let flags = cpu_flags();
            let wanted = [
                (Kernel::Avx512, flags.contains(&"avx512f".to_string())),
                (
                    Kernel::Avx2Fma,
                    ["avx2", "fma"]
                        .iter()
                        .all(|f| flags.contains(&f.to_string())),
                ),
            ];
            for (kernel, has) in wanted {
                assert!(
                    !has || kernels.contains(&kernel),
                    "/proc/cpuinfo allows {kernel:?}, but it was not checked (checked: {kernels:?})"
                );
            }
        } else if kernels.is_empty() {
            eprintln!("neither AVX-512 nor AVX2 with FMA here: gemm is sgemm alone");
        }
        kernels
    }

    /// The first CPU's flags in /proc/cpuinfo (none where it cannot be read).
    pub(super) fn cpu_flags() -> Vec<String> {
        let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        text.lines()
            .find(|l| l.starts_with("flags"))
            .and_then(|l| l.split_once(':'))
            .map(|(_, f)| f.split_whitespace().map(str::to_string).collect())
            .unwrap_or_default()
    }

    /// The networks' kernels give matrixmultiply's bits, whatever the shape, transposes and β.
    #[test]
    fn every_product_is_sgemm_to_the_bit() {
        let kernels = kernels();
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
                        let mut theirs = c0.clone();
                        packed(1.0, a, b, beta, &mut theirs, (m, k, n));
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        for &kernel in &kernels {
                            let mut ours = c0.clone();
                            super::small::gemm(kernel, a, b, beta, &mut ours);
                            assert_eq!(
                                bits(&ours),
                                bits(&theirs),
                                "{kernel:?}: {m}×{k}×{n}, transposed {ta} {tb}, β {beta}"
                            );
                        }
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 8 * 8 * 5 * 5);
    }
}
