//! Holds matrixmultiply's FMA + AVX2 kernel to the FMA-chain bits (see `Cargo.toml`); exits 1
//! naming every product whose bits differ.

mod reference;

fn main() {
    println!("gemm-avx2: {}", reference::selected_kernel(false));
    let bad = reference::check(|m, k, n, a, at, b, bt, beta, c| {
        let (rsa, csa) = if at { (1, m as isize) } else { (k as isize, 1) };
        let (rsb, csb) = if bt { (1, k as isize) } else { (n as isize, 1) };
        // SAFETY: `check` passes buffers of exactly m·k, k·n and m·n elements, which these
        // strides stay inside, and `c` is a distinct allocation.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                csb,
                beta,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        }
    });
    if bad.is_empty() {
        println!("gemm-avx2: all {} products have the FMA-chain bits", reference::SHAPES.len() * 8);
    } else {
        eprintln!("gemm-avx2: products off the FMA-chain bits:\n{}", bad.join("\n"));
        std::process::exit(1);
    }
}
