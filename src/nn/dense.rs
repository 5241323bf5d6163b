//! A dense layer `y = act(x·W + b)` with its backward pass. `W` is `[in, out]` row-major.

use super::gemm::gemm;
use crate::rng::Rng;

/// Activations used by our networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// x·σ(x) (MOPO/ROMI dynamics models).
    Swish,
    /// max(0, x) (BCQ, CVAE).
    Relu,
    /// tanh (CVAE decoder, BCQ actor).
    Tanh,
    /// Identity (heads, the CARI context branch).
    Linear,
}

/// Weights, bias and activation of one layer.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Input width.
    pub inp: usize,
    /// Output width.
    pub out: usize,
    /// `[inp, out]`.
    pub w: Vec<f32>,
    /// `[out]`.
    pub b: Vec<f32>,
    /// Activation after the affine map.
    pub act: Activation,
}

/// Gradients of one layer.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseGrad {
    /// d/dW.
    pub w: Vec<f32>,
    /// d/db.
    pub b: Vec<f32>,
}

impl Dense {
    /// Truncated-normal weights with std 1/(2·√in) (MOPO's `FC` initialiser), zero bias.
    pub fn truncated_normal(inp: usize, out: usize, act: Activation, rng: &mut Rng) -> Self {
        let std = 1.0 / (2.0 * (inp as f64).sqrt());
        let w = (0..inp * out)
            .map(|_| {
                loop {
                    let z = rng.normal();
                    if z.abs() <= 2.0 {
                        break (z * std) as f32;
                    }
                }
            })
            .collect();
        Dense { inp, out, w, b: vec![0.0; out], act }
    }

    /// Normal weights with std 1/(2·√in) cut at ±2 in *absolute value*, zero bias: PyTorch's
    /// `trunc_normal_(w, std=1/(2√in))`, whose default bounds `a=-2, b=2` are weight values,
    /// not standard deviations (over 4 std away for any width, so nearly a plain normal). The
    /// init of BMIL's backward nets and OfflineRL's `EnsembleLinear` (CDG
    /// `cabi/offlinerl/utils/net/model/ensemble.py:15`).
    pub fn torch_trunc_normal(inp: usize, out: usize, act: Activation, rng: &mut Rng) -> Self {
        let std = 1.0 / (2.0 * (inp as f64).sqrt());
        let w = (0..inp * out)
            .map(|_| {
                loop {
                    let v = rng.normal() * std;
                    if v.abs() <= 2.0 {
                        break v as f32;
                    }
                }
            })
            .collect();
        Dense { inp, out, w, b: vec![0.0; out], act }
    }

    /// PyTorch's `nn.Linear` default: U(±1/√in) for weights and bias (BCQ, CVAE).
    pub fn uniform(inp: usize, out: usize, act: Activation, rng: &mut Rng) -> Self {
        let k = 1.0 / (inp as f64).sqrt();
        let w = (0..inp * out).map(|_| rng.range(-k, k) as f32).collect();
        let b = (0..out).map(|_| rng.range(-k, k) as f32).collect();
        Dense { inp, out, w, b, act }
    }

    /// Zero gradients of this layer's shape.
    pub fn zero_grad(&self) -> DenseGrad {
        DenseGrad { w: vec![0.0; self.w.len()], b: vec![0.0; self.b.len()] }
    }

    /// Pre-activation `z = x·W + b` for `rows` rows into `z`.
    pub fn affine(&self, x: &[f32], rows: usize, z: &mut Vec<f32>) {
        z.clear();
        z.reserve(rows * self.out);
        for _ in 0..rows {
            z.extend_from_slice(&self.b);
        }
        gemm(rows, self.inp, self.out, x, false, &self.w, false, 1.0, z);
    }

    /// Forward pass for training: returns (act′(z), output). The derivative factor is kept
    /// instead of z so the backward pass needs no transcendental functions; it is empty for
    /// linear layers.
    pub fn forward(&self, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let mut z = Vec::new();
        self.affine(x, rows, &mut z);
        activate_train(self.act, z)
    }

    /// Forward pass for inference (no derivative kept: the 1000-row target passes of BCQ and
    /// every rollout would otherwise allocate, fill and drop one).
    pub fn infer(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut z = Vec::new();
        self.affine(x, rows, &mut z);
        activate(self.act, &mut z);
        z
    }

    /// Backward pass. `x` is the layer input, `deriv` the factor from [`Dense::forward`], `dh`
    /// the gradient at the output. Accumulates into `g` and returns the gradient at the input
    /// (if `need_dx`).
    pub fn backward(
        &self,
        x: &[f32],
        deriv: &[f32],
        dh: &[f32],
        rows: usize,
        g: &mut DenseGrad,
        need_dx: bool,
    ) -> Vec<f32> {
        let dz: Vec<f32> =
            if deriv.is_empty() { dh.to_vec() } else { dh.iter().zip(deriv).map(|(d, f)| d * f).collect() };
        gemm(self.inp, rows, self.out, x, true, &dz, false, 1.0, &mut g.w);
        for r in 0..rows {
            for (gb, d) in g.b.iter_mut().zip(&dz[r * self.out..(r + 1) * self.out]) {
                *gb += d;
            }
        }
        if !need_dx {
            return Vec::new();
        }
        let mut dx = vec![0.0; rows * self.inp];
        gemm(rows, self.out, self.inp, &dz, false, &self.w, true, 0.0, &mut dx);
        dx
    }
}

impl Dense {
    /// Backward pass for the input gradient only (no weight gradients): what an actor needs
    /// from a critic it does not update.
    pub fn backward_dx(&self, deriv: &[f32], dh: &[f32], rows: usize) -> Vec<f32> {
        let dz: Vec<f32> =
            if deriv.is_empty() { dh.to_vec() } else { dh.iter().zip(deriv).map(|(d, f)| d * f).collect() };
        let mut dx = vec![0.0; rows * self.inp];
        gemm(rows, self.out, self.inp, &dz, false, &self.w, true, 0.0, &mut dx);
        dx
    }
}

/// Applies an activation in place, with [`activate_train`]'s formulas (so the same bits),
/// keeping no derivative.
pub fn activate(act: Activation, z: &mut [f32]) {
    match act {
        Activation::Linear => {}
        Activation::Swish => {
            for v in z.iter_mut() {
                let x = *v;
                *v = x * sigmoid_fast(x);
            }
        }
        Activation::Relu => {
            for v in z.iter_mut() {
                *v = if *v > 0.0 { *v } else { 0.0 };
            }
        }
        Activation::Tanh => {
            for v in z.iter_mut() {
                *v = 2.0 * sigmoid_fast(2.0 * *v) - 1.0;
            }
        }
    }
}

/// Applies an activation in place and returns (act′(z), act(z)); act′ is empty for linear.
pub fn activate_train(act: Activation, mut z: Vec<f32>) -> (Vec<f32>, Vec<f32>) {
    match act {
        Activation::Linear => (Vec::new(), z),
        Activation::Swish => {
            let mut d = vec![0.0; z.len()];
            for (v, dv) in z.iter_mut().zip(d.iter_mut()) {
                let x = *v;
                let s = sigmoid_fast(x);
                *dv = s * (1.0 + x * (1.0 - s));
                *v = x * s;
            }
            (d, z)
        }
        Activation::Relu => {
            let mut d = vec![0.0; z.len()];
            for (v, dv) in z.iter_mut().zip(d.iter_mut()) {
                let pos = *v > 0.0;
                *dv = if pos { 1.0 } else { 0.0 };
                *v = if pos { *v } else { 0.0 };
            }
            (d, z)
        }
        Activation::Tanh => {
            let mut d = vec![0.0; z.len()];
            for (v, dv) in z.iter_mut().zip(d.iter_mut()) {
                // tanh(x) = 2σ(2x) − 1
                let t = 2.0 * sigmoid_fast(2.0 * *v) - 1.0;
                *dv = 1.0 - t * t;
                *v = t;
            }
            (d, z)
        }
    }
}

/// e^x for f32 (relative error < 1e-6 for |x| < 10, < 1e-5 up to the clamp at ±87), branch-free so loops over it vectorise: 2^t split
/// into 2^round(t) (exponent bits) and a degree-6 polynomial for 2^f, |f| ≤ ½.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2^23: adding and subtracting rounds to nearest
    let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
    let r = t + ROUND;
    let n = r - ROUND;
    let f = t - n;
    let p = 1.0
        + f * (std::f32::consts::LN_2
            + f * (0.240_226_5
                + f * (0.055_504_11 + f * (0.009_618_129 + f * (0.001_333_355_8 + f * 0.000_154_035_3)))));
    // The exponent bits of 2^n straight from r's mantissa (r = 1.5·2^23 + n): the same integer
    // as `n as i32`, whose saturating cast did not vectorise (an ensemble step 11 % faster;
    // checked bit for bit equal to the cast on all 2^32 inputs).
    let bits = r.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23;
    p * f32::from_bits(bits)
}

/// σ(x) = 1/(1 + e^−x) with [`exp_fast`].
#[inline(always)]
pub fn sigmoid_fast(x: f32) -> f32 {
    1.0 / (1.0 + exp_fast(-x))
}
