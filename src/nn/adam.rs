//! Adam (Kingma & Ba, 2015) with β = (0.9, 0.999), ε = 1e-8 (TensorFlow/PyTorch defaults).
//! L2 weight decay is part of each loss (MOPO adds `wd·½‖W‖²` terms), not decoupled here.

/// β₁.
pub const B1: f32 = 0.9;
/// β₂.
pub const B2: f32 = 0.999;
/// ε.
pub const EPS: f32 = 1e-8;

/// Update `t`'s (from 1) bias corrections folded into the step and ε:
/// (`lr·√(1−β₂ᵗ)/(1−β₁ᵗ)`, `ε·√(1−β₂ᵗ)`). The GPU's Adam (`nn::gpu`) takes the same two numbers.
pub fn step_constants(lr: f32, t: i32) -> (f32, f32) {
    let c1 = 1.0 - B1.powi(t);
    let c2 = 1.0 - B2.powi(t);
    (lr * c2.sqrt() / c1, EPS * c2.sqrt())
}

/// Moments for a list of parameter buffers.
#[derive(Debug, Clone)]
pub struct Adam {
    /// Learning rate.
    pub lr: f32,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    t: i32,
}

impl Adam {
    /// Zero moments for buffers of these sizes.
    pub fn new(lr: f32, sizes: &[usize]) -> Self {
        Adam {
            lr,
            m: sizes.iter().map(|n| vec![0.0; *n]).collect(),
            v: sizes.iter().map(|n| vec![0.0; *n]).collect(),
            t: 0,
        }
    }

    /// Moments and step count, for resumable checkpoints.
    pub fn state(&self) -> (&[Vec<f32>], &[Vec<f32>], i32) {
        (&self.m, &self.v, self.t)
    }

    /// Restores a saved [`Adam::state`]; sizes must match construction.
    pub fn set_state(&mut self, m: Vec<Vec<f32>>, v: Vec<Vec<f32>>, t: i32) -> Result<(), String> {
        let ok =
            |a: &[Vec<f32>], b: &[Vec<f32>]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.len() == y.len());
        if !ok(&m, &self.m) || !ok(&v, &self.v) {
            return Err("Adam state does not match the parameter sizes".into());
        }
        (self.m, self.v, self.t) = (m, v, t);
        Ok(())
    }

    /// One update of `params` (same order and sizes as at construction) with `grads`.
    pub fn step(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]]) {
        self.t += 1;
        let (step, eps) = step_constants(self.lr, self.t);
        for (k, (p, g)) in params.iter_mut().zip(grads).enumerate() {
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            for (((p, g), m), v) in p.iter_mut().zip(g.iter()).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = B1 * *m + (1.0 - B1) * g;
                *v = B2 * *v + (1.0 - B2) * g * g;
                *p -= step * *m / (v.sqrt() + eps);
            }
        }
    }
}

impl Adam {
    /// Adds the moments and step count to a safetensors map under `prefix`.
    pub fn put(&self, prefix: &str, t: &mut std::collections::BTreeMap<String, super::safetensors::F32Tensor>) {
        use super::safetensors::F32Tensor;
        for (k, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            t.insert(format!("{prefix}.m{k}"), F32Tensor { shape: vec![m.len()], data: m.clone() });
            t.insert(format!("{prefix}.v{k}"), F32Tensor { shape: vec![v.len()], data: v.clone() });
        }
        // The step count (i32) split at bit 12, so both halves are exact in f32.
        let t_hi = (self.t >> 12) as f32;
        let t_lo = (self.t & 0xFFF) as f32;
        t.insert(format!("{prefix}.t"), F32Tensor { shape: vec![2], data: vec![t_hi, t_lo] });
    }

    /// Restores what [`Adam::put`] wrote.
    pub fn take(
        &mut self,
        prefix: &str,
        t: &std::collections::BTreeMap<String, super::safetensors::F32Tensor>,
    ) -> Result<(), String> {
        let get = |k: String| t.get(&k).map(|x| x.data.clone()).ok_or(format!("missing tensor {k}"));
        let m = (0..self.m.len()).map(|k| get(format!("{prefix}.m{k}"))).collect::<Result<Vec<_>, _>>()?;
        let v = (0..self.v.len()).map(|k| get(format!("{prefix}.v{k}"))).collect::<Result<Vec<_>, _>>()?;
        let tt = get(format!("{prefix}.t"))?;
        if tt.len() != 2 {
            return Err(format!("{prefix}.t must hold 2 values"));
        }
        self.set_state(m, v, ((tt[0] as i32) << 12) | tt[1] as i32)
    }
}
