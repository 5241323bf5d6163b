//! A plain multi-layer perceptron on [`Dense`] layers with a data-parallel gradient over a
//! fixed number of batch shards (summed in shard order: thread-count independent). The
//! building block for BCQ's actor and critics and for the nn benchmarks.

use super::Adam;
use super::dense::{Activation, Dense, DenseGrad};
use super::safetensors::F32Tensor;
use crate::rng::Rng;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Layers in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// The layers.
    pub layers: Vec<Dense>,
}

impl Mlp {
    /// `widths = [in, h1, …, out]`, `act` on hidden layers, `out_act` on the last.
    pub fn new(widths: &[usize], act: Activation, out_act: Activation, rng: &mut Rng) -> Self {
        let n = widths.len() - 1;
        let layers = (0..n)
            .map(|i| Dense::uniform(widths[i], widths[i + 1], if i + 1 == n { out_act } else { act }, rng))
            .collect();
        Mlp { layers }
    }

    /// Input width.
    pub fn inp(&self) -> usize {
        self.layers[0].inp
    }
    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().expect("layers").out
    }

    /// Forward pass.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut h = x.to_vec();
        for l in &self.layers {
            h = l.infer(&h, rows);
        }
        h
    }

    /// Forward pass over `shards` fixed row blocks in parallel (rows are independent, and the
    /// split is fixed, so the result does not depend on the thread count).
    pub fn forward_par(&self, x: &[f32], rows: usize, shards: usize) -> Vec<f32> {
        let (inp, out) = (self.inp(), self.out());
        let per = rows.div_ceil(shards.max(1)).max(1);
        let parts: Vec<Vec<f32>> = super::map_blocks(rows.div_ceil(per), |k| {
            let (lo, hi) = (k * per, ((k + 1) * per).min(rows));
            self.forward(&x[lo * inp..hi * inp], hi - lo)
        });
        let mut y = Vec::with_capacity(rows * out);
        for p in parts {
            y.extend(p);
        }
        y
    }

    /// Forward + backward for `dloss(out) -> dout`; returns (grads, dinput).
    pub fn grad(
        &self,
        x: &[f32],
        rows: usize,
        dloss: impl Fn(&[f32]) -> Vec<f32>,
        need_dx: bool,
    ) -> (Vec<DenseGrad>, Vec<f32>) {
        let mut xs = Vec::with_capacity(self.layers.len());
        let mut zs = Vec::with_capacity(self.layers.len());
        let mut h = x.to_vec();
        for l in &self.layers {
            let (z, a) = l.forward(&h, rows);
            xs.push(h);
            zs.push(z);
            h = a;
        }
        let mut d = dloss(&h);
        let mut g: Vec<DenseGrad> = self.layers.iter().map(|l| l.zero_grad()).collect();
        for i in (0..self.layers.len()).rev() {
            d = self.layers[i].backward(&xs[i], &zs[i], &d, rows, &mut g[i], i > 0 || need_dx);
        }
        (g, d)
    }

    /// Output and d(loss)/d(input) for `dloss(out) -> dout`, without weight gradients.
    pub fn input_grad(&self, x: &[f32], rows: usize, dloss: impl Fn(&[f32]) -> Vec<f32>) -> (Vec<f32>, Vec<f32>) {
        let mut zs = Vec::with_capacity(self.layers.len());
        let mut h = x.to_vec();
        for l in &self.layers {
            let (z, a) = l.forward(&h, rows);
            zs.push(z);
            h = a;
        }
        let mut d = dloss(&h);
        for i in (0..self.layers.len()).rev() {
            d = self.layers[i].backward_dx(&zs[i], &d, rows);
        }
        (h, d)
    }

    /// Parameter sizes (for [`Adam::new`]).
    pub fn sizes(&self) -> Vec<usize> {
        self.layers.iter().flat_map(|l| [l.w.len(), l.b.len()]).collect()
    }

    /// Applies summed gradients with Adam.
    pub fn apply(&mut self, adam: &mut Adam, g: &[DenseGrad]) {
        let gs: Vec<&[f32]> = g.iter().flat_map(|g| [&g.w[..], &g.b[..]]).collect();
        let mut ps: Vec<&mut [f32]> = self.layers.iter_mut().flat_map(|l| [&mut l.w[..], &mut l.b[..]]).collect();
        adam.step(&mut ps, &gs);
    }

    /// One MSE regression step on a batch split into `shards` (gradients summed in order).
    pub fn mse_step(&mut self, adam: &mut Adam, x: &[f32], y: &[f32], shards: usize) -> f64 {
        let (inp, out) = (self.inp(), self.out());
        let rows = y.len() / out;
        let per = rows.div_ceil(shards.max(1));
        let scale = 1.0 / (rows * out) as f32;
        let parts: Vec<(Vec<DenseGrad>, f64)> = (0..shards.max(1))
            .into_par_iter()
            .filter_map(|k| {
                let (lo, hi) = (k * per, ((k + 1) * per).min(rows));
                (lo < hi).then(|| {
                    let yk = &y[lo * out..hi * out];
                    let loss = std::cell::Cell::new(0.0f64);
                    let (g, _) = self.grad(
                        &x[lo * inp..hi * inp],
                        hi - lo,
                        |o| {
                            let mut l = 0.0f64;
                            let d = o
                                .iter()
                                .zip(yk)
                                .map(|(p, t)| {
                                    l += ((p - t) * (p - t) * scale) as f64;
                                    2.0 * (p - t) * scale
                                })
                                .collect();
                            loss.set(l);
                            d
                        },
                        false,
                    );
                    (g, loss.get())
                })
            })
            .collect();
        let mut it = parts.into_iter();
        let (mut g, mut loss) = it.next().expect("a shard");
        for (gk, lk) in it {
            add_grads(&mut g, &gk);
            loss += lk;
        }
        self.apply(adam, &g);
        loss
    }
}

impl Mlp {
    /// Adds this net's weights to a safetensors map as `<prefix>.<layer>.weight|bias`
    /// (weights `[in, out]`, row-major).
    pub fn put(&self, prefix: &str, t: &mut BTreeMap<String, F32Tensor>) {
        for (i, l) in self.layers.iter().enumerate() {
            t.insert(format!("{prefix}.{i}.weight"), F32Tensor { shape: vec![l.inp, l.out], data: l.w.clone() });
            t.insert(format!("{prefix}.{i}.bias"), F32Tensor { shape: vec![l.out], data: l.b.clone() });
        }
    }

    /// Polyak averaging towards `src` (target networks): θ ← τ·θ_src + (1 − τ)·θ.
    pub fn soft_update(&mut self, src: &Mlp, tau: f32) {
        for (t, s) in self.layers.iter_mut().zip(&src.layers) {
            t.w.iter_mut().zip(&s.w).for_each(|(a, b)| *a = tau * b + (1.0 - tau) * *a);
            t.b.iter_mut().zip(&s.b).for_each(|(a, b)| *a = tau * b + (1.0 - tau) * *a);
        }
    }

    /// Reads weights written by [`Mlp::put`] into a net of the same shape.
    pub fn take(&mut self, prefix: &str, t: &BTreeMap<String, F32Tensor>) -> Result<(), String> {
        for (i, l) in self.layers.iter_mut().enumerate() {
            let get = |k: &str| t.get(&format!("{prefix}.{i}.{k}")).ok_or(format!("missing tensor {prefix}.{i}.{k}"));
            let (w, b) = (get("weight")?, get("bias")?);
            if w.shape != [l.inp, l.out] || b.data.len() != l.out {
                return Err(format!("{prefix}.{i}.weight has shape {:?}, expected [{}, {}]", w.shape, l.inp, l.out));
            }
            l.w.clone_from(&w.data);
            l.b.clone_from(&b.data);
        }
        Ok(())
    }
}

/// `a += b`, layer by layer.
pub fn add_grads(a: &mut [DenseGrad], b: &[DenseGrad]) {
    for (x, y) in a.iter_mut().zip(b) {
        x.w.iter_mut().zip(&y.w).for_each(|(p, q)| *p += q);
        x.b.iter_mut().zip(&y.b).for_each(|(p, q)| *p += q);
    }
}
