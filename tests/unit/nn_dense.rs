use cari::nn::dense::*;

/// Cached results depend on `exp_fast`'s bits: its exponent trick must give exactly what
/// the plain `as i32` cast gave (one bit pattern in 251, all of them checked once).
#[test]
fn fast_exp_matches_the_cast_version_bit_for_bit() {
    fn exp_cast(x: f32) -> f32 {
        const ROUND: f32 = 12_582_912.0;
        let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
        let n = (t + ROUND) - ROUND;
        let f = t - n;
        let p = 1.0
            + f * (std::f32::consts::LN_2
                + f * (0.240_226_5
                    + f * (0.055_504_11 + f * (0.009_618_129 + f * (0.001_333_355_8 + f * 0.000_154_035_3)))));
        p * f32::from_bits(((n as i32 + 127) << 23) as u32)
    }
    for b in (0..=u32::MAX).step_by(251) {
        let x = f32::from_bits(b);
        let (a, c) = (exp_fast(x), exp_cast(x));
        assert!(a.to_bits() == c.to_bits() || (a.is_nan() && c.is_nan()), "exp_fast({x}) = {a}, cast gives {c}");
    }
}

#[test]
fn fast_exp_and_sigmoid_are_accurate() {
    for (lim, tol) in [(10.0f32, 1e-6), (80.0, 1e-5)] {
        let mut worst = 0.0f64;
        let mut x = -lim;
        while x < lim {
            let (a, b) = (exp_fast(x) as f64, (x as f64).exp());
            worst = worst.max((a - b).abs() / b);
            x += 0.01;
        }
        assert!(worst < tol, "exp rel err {worst} on ±{lim}");
    }
    for x in [-50.0f32, -5.0, -0.3, 0.0, 0.7, 4.0, 60.0] {
        let e = (sigmoid_fast(x) - cari::nn::sigmoid(x)).abs();
        assert!(e < 1e-6, "sigmoid({x}) err {e}");
    }
}

/// Inference applies each activation in place with the training pass's formulas: `infer`'s
/// output has the bits of `forward`'s for every activation, NaN, ±0 and both clamps of the fast
/// exponential included (so keeping no derivative changes no result).
#[test]
fn inference_gives_the_training_pass_output_bit_for_bit() {
    let mut rng = cari::rng::Rng::new(9);
    let (inp, out, rows) = (6, 9, 40);
    let mut x: Vec<f32> = (0..rows * inp).map(|_| (rng.normal() * 30.0) as f32).collect();
    x[..6].copy_from_slice(&[f32::NAN, 0.0, -0.0, 200.0, -200.0, 1e-30]);
    for act in [Activation::Linear, Activation::Relu, Activation::Swish, Activation::Tanh] {
        let layer = Dense::uniform(inp, out, act, &mut rng);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&layer.infer(&x, rows)), bits(&layer.forward(&x, rows).1), "{act:?}");
    }
}
