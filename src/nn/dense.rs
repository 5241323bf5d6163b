//! A dense layer `y = act(x·W + b)` with its backward pass. `W` is `[in, out]` row-major.

use super::gemm::gemm;
use super::sigmoid;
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

    /// Forward pass: returns (pre-activation, output).
    pub fn forward(&self, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let mut z = Vec::new();
        self.affine(x, rows, &mut z);
        let h = activate(self.act, &z);
        (z, h)
    }

    /// Backward pass. `x` is the layer input, `z` its pre-activation, `dh` the gradient at the
    /// output. Accumulates into `g` and returns the gradient at the input (if `need_dx`).
    pub fn backward(
        &self,
        x: &[f32],
        z: &[f32],
        dh: &[f32],
        rows: usize,
        g: &mut DenseGrad,
        need_dx: bool,
    ) -> Vec<f32> {
        let dz = act_backward(self.act, z, dh);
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

/// Applies an activation elementwise.
pub fn activate(act: Activation, z: &[f32]) -> Vec<f32> {
    match act {
        Activation::Swish => z.iter().map(|&v| v * sigmoid(v)).collect(),
        Activation::Relu => z.iter().map(|&v| v.max(0.0)).collect(),
        Activation::Tanh => z.iter().map(|&v| v.tanh()).collect(),
        Activation::Linear => z.to_vec(),
    }
}

/// Gradient through an activation: dz = dh · act'(z).
pub fn act_backward(act: Activation, z: &[f32], dh: &[f32]) -> Vec<f32> {
    match act {
        Activation::Swish => z
            .iter()
            .zip(dh)
            .map(|(&v, &d)| {
                let s = sigmoid(v);
                d * (s + v * s * (1.0 - s))
            })
            .collect(),
        Activation::Relu => z.iter().zip(dh).map(|(&v, &d)| if v > 0.0 { d } else { 0.0 }).collect(),
        Activation::Tanh => z
            .iter()
            .zip(dh)
            .map(|(&v, &d)| {
                let t = v.tanh();
                d * (1.0 - t * t)
            })
            .collect(),
        Activation::Linear => dh.to_vec(),
    }
}
