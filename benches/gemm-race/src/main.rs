//! Shape-by-shape race: matrixmultiply 0.3.11 vs gemm 0.18.2 (single-threaded), the shapes
//! cari's Dense layers call (forward x·W, weight gradient xᵀ·dz, input gradient dz·Wᵀ).
#![allow(clippy::too_many_arguments)] // the same signature as cari::nn::gemm::gemm
use std::time::Instant;

fn mm(m: usize, k: usize, n: usize, a: &[f32], at: bool, b: &[f32], bt: bool, beta: f32, c: &mut [f32]) {
    let (rsa, csa) = if at { (1, m as isize) } else { (k as isize, 1) };
    let (rsb, csb) = if bt { (1, k as isize) } else { (n as isize, 1) };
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
}
fn gm(m: usize, k: usize, n: usize, a: &[f32], at: bool, b: &[f32], bt: bool, beta: f32, c: &mut [f32]) {
    let (rsa, csa) = if at { (1, m as isize) } else { (k as isize, 1) };
    let (rsb, csb) = if bt { (1, k as isize) } else { (n as isize, 1) };
    // gemm: dst = alpha·dst + beta·lhs·rhs; read_dst says whether alpha·dst is read.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            csa,
            rsa,
            b.as_ptr(),
            csb,
            rsb,
            beta,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}
fn main() {
    let shapes: &[(&str, usize, usize, usize, bool, bool, f32)] = &[
        ("bcq fwd 100x750x750", 100, 750, 750, false, false, 1.0),
        ("bcq target 1000x750x750", 1000, 750, 750, false, false, 1.0),
        ("bcq dW 750x100x750 (At)", 750, 100, 750, true, false, 1.0),
        ("bcq dx 100x750x750 (Bt)", 100, 750, 750, false, true, 0.0),
        ("bcq in 100x29x750", 100, 29, 750, false, false, 1.0),
        ("bcq dW 29x100x750 (At)", 29, 100, 750, true, false, 1.0),
        ("critic 1000x400x300", 1000, 400, 300, false, false, 1.0),
        ("critic dW 400x100x300 (At)", 400, 100, 300, true, false, 1.0),
        ("romi 256x200x200", 256, 200, 200, false, false, 1.0),
        ("romi dW 200x256x200 (At)", 200, 256, 200, true, false, 1.0),
        ("romi dx 256x200x200 (Bt)", 256, 200, 200, false, true, 0.0),
        ("romi in 256x14x200", 256, 14, 200, false, false, 1.0),
        ("romi out 256x200x24", 256, 200, 24, false, false, 1.0),
        ("romi dx out 256x24x200 (Bt)", 256, 24, 200, false, true, 0.0),
        ("cabi 256x400x400", 256, 400, 400, false, false, 1.0),
        ("cabi dW 400x256x400 (At)", 400, 256, 400, true, false, 1.0),
        ("cabi dx 256x400x400 (Bt)", 256, 400, 400, false, true, 0.0),
    ];
    let rounds: usize = std::env::var("ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(7);
    println!("| shape | matrixmultiply GFLOP/s | gemm 0.18 GFLOP/s | gemm / mm | max abs diff |");
    println!("|---|---|---|---|---|");
    let (mut tmm, mut tgm) = (0.0, 0.0);
    for &(name, m, k, n, at, bt, beta) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 104729 % 1000) as f32 / 500.0) - 1.0).collect();
        let c0: Vec<f32> = (0..m * n).map(|i| ((i % 13) as f32) * 0.01).collect();
        let flop = 2.0 * (m * k * n) as f64;
        let reps = ((2e9 / flop) as usize).clamp(3, 20000) / 4 + 1;
        let (mut c1, mut c2) = (c0.clone(), c0.clone());
        mm(m, k, n, &a, at, &b, bt, beta, &mut c1);
        gm(m, k, n, &a, at, &b, bt, beta, &mut c2);
        let diff = c1.iter().zip(&c2).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        let (mut best1, mut best2) = (f64::MAX, f64::MAX);
        let mut c = c0.clone();
        for _ in 0..rounds {
            let t = Instant::now();
            for _ in 0..reps {
                mm(m, k, n, &a, at, &b, bt, beta, &mut c);
                std::hint::black_box(&c);
            }
            best1 = best1.min(t.elapsed().as_secs_f64() / reps as f64);
            let t = Instant::now();
            for _ in 0..reps {
                gm(m, k, n, &a, at, &b, bt, beta, &mut c);
                std::hint::black_box(&c);
            }
            best2 = best2.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        tmm += best1;
        tgm += best2;
        println!(
            "| {name} | {:.1} | {:.1} | {:.2}× | {:.1e} |",
            flop / best1 / 1e9,
            flop / best2 / 1e9,
            best1 / best2,
            diff
        );
    }
    println!("sum of best times over the shapes: matrixmultiply {:.3} ms, gemm {:.3} ms", tmm * 1e3, tgm * 1e3);
}
