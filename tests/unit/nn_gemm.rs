use cari::nn::gemm::*;

fn naive(m: usize, k: usize, n: usize, a: &[f32], at: bool, b: &[f32], bt: bool) -> Vec<f32> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0;
            for p in 0..k {
                let x = if at { a[p * m + i] } else { a[i * k + p] };
                let y = if bt { b[j * k + p] } else { b[p * n + j] };
                s += x * y;
            }
            c[i * n + j] = s;
        }
    }
    c
}

#[test]
fn all_transpose_combinations_match_naive() {
    let (m, k, n) = (5, 7, 3);
    let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
    for at in [false, true] {
        for bt in [false, true] {
            let mut c = vec![0.0; m * n];
            gemm(m, k, n, &a, at, &b, bt, 0.0, &mut c);
            let r = naive(m, k, n, &a, at, &b, bt);
            for (x, y) in c.iter().zip(&r) {
                assert!((x - y).abs() < 1e-5, "at={at} bt={bt}");
            }
        }
    }
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Every split of a product into blocks of rows or columns has the bits of the whole product:
/// what lets `gemm` use the thread pool without making results depend on threads. The shapes
/// cover a depth over matrixmultiply's depth block (k > 256), edge tiles (widths not a multiple
/// of 8), both transposes and both betas (the bias-prefilled forward pass and the overwritten
/// input gradient).
#[test]
fn split_products_have_the_bits_of_the_whole() {
    for &(m, k, n) in &[(100, 750, 750), (37, 300, 13), (13, 41, 300), (256, 14, 200), (750, 100, 29), (9, 9, 9)] {
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let c0: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.07).sin() * 3.0).collect();
        for at in [false, true] {
            for bt in [false, true] {
                for beta in [0.0, 1.0] {
                    let mut whole = c0.clone();
                    gemm_split(m, k, n, &a, at, &b, bt, beta, &mut whole, 1);
                    for parts in [2, 3, 5, 16] {
                        let mut c = c0.clone();
                        gemm_split(m, k, n, &a, at, &b, bt, beta, &mut c, parts);
                        assert!(same_bits(&c, &whole), "{m}x{k}x{n} at={at} bt={bt} beta={beta}: {parts} parts differ");
                    }
                    // `gemm` from a test thread (outside the pool) splits the large ones.
                    let mut c = c0.clone();
                    gemm(m, k, n, &a, at, &b, bt, beta, &mut c);
                    assert!(same_bits(&c, &whole), "{m}x{k}x{n} gemm");
                    let r = naive(m, k, n, &a, at, &b, bt);
                    for ((x, y), z) in whole.iter().zip(&r).zip(&c0) {
                        let want = beta * z + y;
                        assert!((x - want).abs() <= 1e-4 * (1.0 + want.abs()) * (k as f32).sqrt(), "{m}x{k}x{n} naive");
                    }
                }
            }
        }
    }
}

/// `map_balanced` (the ensemble's member schedule) gives the items in order and with the bits
/// of one thread: called from the test thread (outside the global pool, whose last items run
/// here with their products split over the pool) and inside pools of 1–8 threads (where it
/// maps in the pool); for item counts below, at and above the thread count.
#[test]
fn balanced_map_has_the_bits_of_one_thread() {
    let (m, k, n) = (256, 200, 200);
    let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
    let item = |i: usize| {
        let b: Vec<f32> = (0..k * n).map(|j| ((i * 7 + j) as f32 * 0.11).cos()).collect();
        let mut c = vec![0.5; m * n];
        gemm(m, k, n, &a, false, &b, true, 1.0, &mut c);
        c
    };
    let one: Vec<Vec<f32>> = (0..7).map(item).collect();
    let check = |got: Vec<Vec<f32>>, items: usize, what: &str| {
        assert_eq!(got.len(), items, "{what}");
        for (i, c) in got.iter().enumerate() {
            assert!(same_bits(c, &one[i]), "{what}, {items} items: item {i} differs");
        }
    };
    for items in [1, 2, 3, 7] {
        check(cari::nn::map_balanced(items, item), items, "global pool, from outside");
        for threads in [1, 2, 3, 4, 8] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            check(pool.install(|| cari::nn::map_balanced(items, item)), items, &format!("in a pool of {threads}"));
        }
    }
}

#[path = "../gemm-avx2/src/reference.rs"]
mod reference;

/// The products' bits do not depend on the CPU: the kernel matrixmultiply selects at run time
/// (AVX-512 where the CPU has `avx512f`, else FMA + AVX2) gives exactly the bits of the portable
/// FMA chains of [`reference`], so a model fitted on an AVX-512 machine and one fitted on an
/// AVX2-only machine are the same bytes, and a cell checkpointed on one resumes on the other.
/// The FMA + AVX2 kernel is held to the same bits on every CPU by `tests/gemm-avx2` (a build of
/// matrixmultiply without its AVX-512 kernel, which `make test` runs). Which kernel ran here is
/// printed (`--nocapture`).
#[test]
fn products_have_the_bits_of_a_portable_fma_chain_on_the_selected_kernel() {
    println!("gemm kernel under test: {}", reference::selected_kernel(simd_level(), true));
    let bad = reference::check(|m, k, n, a, at, b, bt, beta, c| gemm_split(m, k, n, a, at, b, bt, beta, c, 1));
    assert!(bad.is_empty(), "products off the FMA-chain bits:\n{}", bad.join("\n"));
}
