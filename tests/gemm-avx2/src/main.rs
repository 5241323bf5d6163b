//! Holds cari's `gemm` (its own source, `src/nn/gemm.rs`) on matrixmultiply's FMA + AVX2 kernel
//! to the FMA-chain bits (see `Cargo.toml`); exits 1 naming every product whose bits differ.

#[allow(dead_code)] // `gemm` and `PAR_MIN_MACS` are cari's; this check calls `gemm_split` and `simd_level`
#[path = "../../../src/nn/gemm.rs"]
mod gemm;
mod reference;

fn main() {
    println!("gemm-avx2: {}", reference::selected_kernel(gemm::simd_level(), false));
    let bad = reference::check(|m, k, n, a, at, b, bt, beta, c| gemm::gemm_split(m, k, n, a, at, b, bt, beta, c, 1));
    if bad.is_empty() {
        println!("gemm-avx2: all {} products have the FMA-chain bits", reference::SHAPES.len() * 8);
    } else {
        eprintln!("gemm-avx2: products off the FMA-chain bits:\n{}", bad.join("\n"));
        std::process::exit(1);
    }
}
