//! Adam (Kingma & Ba, 2015) with β = (0.9, 0.999), ε = 1e-8 (TensorFlow/PyTorch defaults).
//! L2 weight decay is part of each loss (MOPO adds `wd·½‖W‖²` terms), not decoupled here.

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

    /// One update of `params` (same order and sizes as at construction) with `grads`.
    pub fn step(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]]) {
        const B1: f32 = 0.9;
        const B2: f32 = 0.999;
        const EPS: f32 = 1e-8;
        self.t += 1;
        let c1 = 1.0 - B1.powi(self.t);
        let c2 = 1.0 - B2.powi(self.t);
        let step = self.lr * c2.sqrt() / c1;
        let eps = EPS * c2.sqrt();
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
