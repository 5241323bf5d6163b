//! A safe GEMM wrapper over `matrixmultiply` whose bits never depend on threads.
//!
//! Every element of `C` is one chain over `k` computed the same way wherever it lies in the
//! matrix: `matrixmultiply`'s depth blocks depend on `k` alone, and its edge tiles write
//! `C ← AB + βC` with the same roundings as its full tiles (0.3.11, `gemm.rs` `masked_kernel`
//! beside `sgemm_kernel.rs` `kernel_x86_avx`). So a product split into blocks of rows or of
//! columns of `C`, each block one call, gives the bits of the whole product in one call, and
//! [`gemm`] may hand the blocks to the thread pool. It does so only when called from outside
//! the pool (a sequential learner step on the main thread): inside a parallel region (the
//! ensemble's members, the sharded inference passes, the critics side by side) the cores are
//! already busy and the product runs whole on its thread.

use rayon::prelude::*;

/// Below this many multiply-adds a product runs on the calling thread: a split costs a few
/// microseconds of wake-up, which only pays on products of tens of microseconds or more.
pub const PAR_MIN_MACS: usize = 1 << 20;

/// `C = beta·C + op(A)·op(B)` with `op(A)` of shape `[m, k]` and `op(B)` of `[k, n]`, all
/// row-major. `at`: A is stored as `[k, m]` (use its transpose); `bt`: B is stored as `[n, k]`.
///
/// Called from outside the thread pool with more than one thread in it, a product of at least
/// [`PAR_MIN_MACS`] multiply-adds is split over the threads (same bits, see the module doc).
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, k: usize, n: usize, a: &[f32], at: bool, b: &[f32], bt: bool, beta: f32, c: &mut [f32]) {
    let threads = rayon::current_num_threads();
    let parts =
        if threads > 1 && rayon::current_thread_index().is_none() && m * k * n >= PAR_MIN_MACS { threads } else { 1 };
    gemm_split(m, k, n, a, at, b, bt, beta, c, parts);
}

/// [`gemm`] computed as `parts` blocks of `C` (of its rows when it has at least as many rows as
/// columns, else of its columns; each block a multiple of 8 wide, the kernels' tile), in
/// parallel. Public so that tests can hold every split to the bits of the whole product.
#[allow(clippy::too_many_arguments)]
pub fn gemm_split(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    at: bool,
    b: &[f32],
    bt: bool,
    beta: f32,
    c: &mut [f32],
    parts: usize,
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n, "gemm: buffer too small");
    if m == 0 || n == 0 {
        return;
    }
    let (rsa, csa) = if at { (1, m as isize) } else { (k as isize, 1) };
    let (rsb, csb) = if bt { (1, k as isize) } else { (n as isize, 1) };
    let by_rows = m >= n;
    let len = if by_rows { m } else { n };
    let per = len.div_ceil(parts.max(1)).next_multiple_of(8);
    if per >= len {
        // SAFETY: the assert above guarantees every index the strides reach is inside the
        // slices, and `c` does not alias `a` or `b` (distinct borrows).
        unsafe { call(m, k, n, a.as_ptr(), rsa, csa, b.as_ptr(), rsb, csb, beta, c.as_mut_ptr(), n) };
        return;
    }
    let (ap, bp, cp) = (Ptr(a.as_ptr().cast_mut()), Ptr(b.as_ptr().cast_mut()), Ptr(c.as_mut_ptr()));
    (0..len.div_ceil(per)).into_par_iter().for_each(|i| {
        let (lo, hi) = (i * per, ((i + 1) * per).min(len));
        // Rows lo..hi of op(A) and C, or columns lo..hi of op(B) and C; the strides stay the
        // whole matrices' (a block is a view, not a copy).
        let (da, db, dc) = if by_rows { (lo as isize * rsa, 0, lo * n) } else { (0, lo as isize * csb, lo) };
        let (mm, nn) = if by_rows { (hi - lo, n) } else { (m, hi - lo) };
        // SAFETY: each block's elements lie inside the asserted slices (the offsets start a
        // sub-matrix of the same strides), and the blocks of `C` are disjoint, so no two
        // threads write one element; `a` and `b` are only read.
        unsafe {
            call(mm, k, nn, ap.get().offset(da), rsa, csa, bp.get().offset(db), rsb, csb, beta, cp.get().add(dc), n)
        };
    });
}

/// The SIMD level of the kernel matrixmultiply selects on this CPU: `avx512f` (its AVX-512
/// kernel, in cari's build, which has matrixmultiply's `avx512` feature), `avx2+fma`, or what
/// lies below. The bits are the same on every one (`tests/gemm-avx2`); the speed is not, which
/// is why every stage manifest names it.
pub fn simd_level() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return "avx2+fma";
        }
        "sse2"
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH
    }
}

/// A raw pointer the blocks share; sound because the blocks write disjoint elements.
#[derive(Clone, Copy)]
struct Ptr(*mut f32);
// SAFETY: see `gemm_split`: reads of A and B are shared, writes to C are disjoint per block.
unsafe impl Send for Ptr {}
unsafe impl Sync for Ptr {}
impl Ptr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// One `matrixmultiply` call on a row-major `C` of row stride `ldc`.
#[allow(clippy::too_many_arguments)]
unsafe fn call(
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY: the caller guarantees the strided views are in bounds and `c` is not aliased.
    unsafe { matrixmultiply::sgemm(m, k, n, 1.0, a, rsa, csa, b, rsb, csb, beta, c, ldc as isize, 1) }
}
