//! The neural-net layer: dense layers with hand-written backward passes on `matrixmultiply`
//! GEMMs, Adam, seeded initialisation and safetensors checkpoints.
//!
//! Why hand-written rather than burn (the default): on this 2-core CPU the dynamics
//! ensemble is the hot loop, and members trained in parallel with one single-threaded GEMM
//! each measured 59 steps/s against burn-flex's 26–29 and PyTorch's 34/58 (research/nn.md).
//! Every member's arithmetic is sequential, so results are bit-identical for any thread
//! count. Each backward pass is checked against finite differences in the tests.

pub mod adam;
pub mod dense;
pub mod device;
pub mod gemm;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod mlp;
pub mod safetensors;

pub use adam::Adam;
pub use dense::{Activation, Dense};

/// Where a learner trains (config `device`, `--device`): the CPU kernels of this module, or
/// [`gpu`] (a binary built with `--features gpu`). Part of a train stage's identity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// The CPU (bit-identical for any thread count).
    #[default]
    Cpu,
    /// The first GPU adapter wgpu finds (`CARI_GPU_ADAPTER` picks another by name).
    Gpu,
}

impl Device {
    /// Whether this is the CPU (configs leave the default out, so CPU stage keys are unchanged).
    pub fn is_cpu(&self) -> bool {
        *self == Device::Cpu
    }
}

/// `rayon::join`, except with a one-thread pool, where it runs `a` then `b` on this thread: a
/// join from outside the pool hands both halves to the pool's thread (usually on the other
/// core, its caches cold) and waits, which cost a sequential learner step 13 % (TD3+BC and IQL
/// at `--threads 1`, 2026-12-21). Same results either way: the halves share no state.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    if rayon::current_num_threads() > 1 { rayon::join(a, b) } else { (a(), b()) }
}

/// `(0..n).map(f)` over fixed blocks, in parallel unless the pool has one thread (then on this
/// thread, for [`join`]'s reason). The blocks are fixed by the caller, so the result is the
/// same either way.
pub fn map_blocks<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    use rayon::prelude::*;
    if rayon::current_num_threads() > 1 { (0..n).into_par_iter().map(f).collect() } else { (0..n).map(f).collect() }
}

/// [`map_blocks`] for a few equal, heavy items (an ensemble's members). With `t` threads and
/// `n = q·t + r` items (`q ≥ 1`, `r > 0`), the first `q·t` run in parallel and the last `r` one
/// after another on the calling thread, where each of their large products splits over the
/// threads ([`gemm::gemm`]): 7 members on 2 cores otherwise run 4 : 3, one core idle for a
/// seventh of each step. Same results: an item is computed the same way wherever it runs.
pub fn map_balanced<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    use rayon::prelude::*;
    let threads = rayon::current_num_threads();
    let rest = n % threads;
    if threads == 1 || n < threads || rest == 0 || rayon::current_thread_index().is_some() {
        return map_blocks(n, f);
    }
    let mut out: Vec<T> = (0..n - rest).into_par_iter().map(&f).collect();
    out.extend((n - rest..n).map(&f));
    out
}

/// Logistic sigmoid, stable for large |x|.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// softplus(x) = ln(1 + e^x), stable for large |x|.
#[inline]
pub fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else if x < -20.0 {
        x.exp()
    } else {
        x.exp().ln_1p()
    }
}

/// Row-wise concatenation `[a | b]` of `[rows, da]` and `[rows, db]` (critic inputs [s, a]).
pub fn concat_cols(a: &[f32], da: usize, b: &[f32], db: usize) -> Vec<f32> {
    let rows = a.len() / da.max(1);
    let mut v = Vec::with_capacity(rows * (da + db));
    for r in 0..rows {
        v.extend_from_slice(&a[r * da..(r + 1) * da]);
        v.extend_from_slice(&b[r * db..(r + 1) * db]);
    }
    v
}
