//! Hot element-wise loops compiled three times: for the baseline x86-64 the binaries are built
//! for (SSE2, 4 lanes), for AVX2 (8 lanes) and for AVX-512F (16 lanes), the widest this CPU has
//! chosen at run time. The loops are the same IEEE operations in every copy (Rust never fuses a
//! multiply and an add, nor reorders a sum), so all give the same bits; only the width differs.

/// Defines `fn $name(args) -> R` whose body runs as the AVX-512F copy when this CPU has it, else
/// as the AVX2 copy when it has that, else as built. The body is inlined into every copy.
#[macro_export]
macro_rules! simd_or_baseline {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                fn avx512($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F, all `avx512` was compiled to need.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2, all `avx2` was compiled to need.
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

#[cfg(test)]
mod tests {
    crate::simd_or_baseline! {
        fn sum_of_squares(xs: &[f32]) -> f32 {
            xs.iter().map(|x| x * x).sum()
        }
    }

    #[test]
    fn the_wide_copy_sums_as_the_baseline_does() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin()).collect();
        let baseline: f32 = xs.iter().map(|x| x * x).sum();
        assert_eq!(sum_of_squares(&xs).to_bits(), baseline.to_bits());
    }
}
