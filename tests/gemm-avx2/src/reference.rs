//! The bits every GEMM kernel must give, shared by `tests/unit/nn_gemm.rs` (the kernel
//! matrixmultiply selects on this CPU) and `tests/gemm-avx2` (its FMA + AVX2 kernel, forced).

/// matrixmultiply 0.3.11's depth block for `f32` (`archparam_defaults.rs` `S_KC`), the same for
/// every one of its kernels.
pub const DEPTH_BLOCK: usize = 256;

/// The study's layer shapes (BCQ's 750-wide, the ensembles' 200 and 400, the 1000-row target
/// pass, a narrow output layer, a first layer) and odd ones: depths across one and several depth
/// blocks, edge tiles in both dimensions, a 1 × 1 product.
pub const SHAPES: [(usize, usize, usize); 9] = [
    (100, 750, 750),
    (1000, 750, 750),
    (256, 200, 200),
    (256, 400, 400),
    (256, 200, 24),
    (100, 17, 750),
    (37, 513, 13),
    (7, 1000, 33),
    (1, 300, 1),
];

/// The product `C = βC + op(A)·op(B)` (row-major; `at`: A stored `[k, m]`, `bt`: B stored
/// `[n, k]`) as one fused multiply-add chain per element over each depth block, the blocks added
/// into `C` in order: what matrixmultiply's kernels compute (its AVX-512 `kernel_target_avx512`
/// and FMA/AVX2 `kernel_target_fma` both keep one accumulator per element, start each depth
/// block from zero, and write `α·acc + β'C` once per block, with `β' = β` for the first block and
/// 1 after; α is 1 in cari).
#[allow(clippy::too_many_arguments)]
pub fn fma_chains(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    at: bool,
    b: &[f32],
    bt: bool,
    beta: f32,
    c0: &[f32],
) -> Vec<f32> {
    let mut c = c0.to_vec();
    for i in 0..m {
        for j in 0..n {
            let mut out = c[i * n + j];
            for (block, lo) in (0..k).step_by(DEPTH_BLOCK).enumerate() {
                let mut acc = 0.0f32;
                for p in lo..(lo + DEPTH_BLOCK).min(k) {
                    let x = if at { a[p * m + i] } else { a[i * k + p] };
                    let y = if bt { b[j * k + p] } else { b[p * n + j] };
                    acc = x.mul_add(y, acc);
                }
                let bet = if block == 0 { beta } else { 1.0 };
                out = if bet == 0.0 { acc } else { 1.0f32.mul_add(acc, bet * out) };
            }
            c[i * n + j] = out;
        }
    }
    c
}

/// Runs `gemm` (same arguments as [`fma_chains`], writing `C` in place) over every shape of
/// [`SHAPES`], both transposes of each operand and β ∈ {0, 1}, and returns one line per product
/// whose bits differ from [`fma_chains`] (empty: every product matched).
pub fn check(gemm: impl Fn(usize, usize, usize, &[f32], bool, &[f32], bool, f32, &mut [f32])) -> Vec<String> {
    let mut bad = Vec::new();
    for &(m, k, n) in &SHAPES {
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos() * 0.5).collect();
        let c0: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.07).sin() * 3.0).collect();
        for at in [false, true] {
            for bt in [false, true] {
                for beta in [0.0, 1.0] {
                    let mut c = c0.clone();
                    gemm(m, k, n, &a, at, &b, bt, beta, &mut c);
                    let want = fma_chains(m, k, n, &a, at, &b, bt, beta, &c0);
                    let differ = c.iter().zip(&want).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
                    if differ > 0 {
                        bad.push(format!(
                            "{m}x{k}x{n} at={at} bt={bt} beta={beta}: {differ} of {} elements differ",
                            m * n
                        ));
                    }
                }
            }
        }
    }
    bad
}

/// Which of matrixmultiply's kernels runs, in words, from the CPU's SIMD level as cari's
/// `nn::gemm::simd_level` tells it; `avx512_compiled`: whether the build has matrixmultiply's
/// `avx512` feature (cari's does; `tests/gemm-avx2` does not).
pub fn selected_kernel(level: &str, avx512_compiled: bool) -> &'static str {
    match (level, avx512_compiled) {
        ("avx512f", true) => "matrixmultiply's AVX-512 kernel (this CPU has avx512f)",
        ("avx512f", false) => {
            "matrixmultiply's FMA + AVX2 kernel, forced (AVX-512 not compiled in; this CPU has avx512f)"
        }
        ("avx2+fma", true) => {
            "matrixmultiply's FMA + AVX2 kernel (this CPU lacks avx512f, so the AVX-512 kernel is not exercised here)"
        }
        ("avx2+fma", false) => "matrixmultiply's FMA + AVX2 kernel (AVX-512 not compiled in)",
        ("sse2", _) => "a kernel without FMA (this CPU lacks fma/avx2, below cari's x86-64-v3 floor)",
        _ => "a non-x86 kernel",
    }
}
