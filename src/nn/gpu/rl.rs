//! The operations an offline-RL step records around its GEMMs (rl.wgsl): building network
//! inputs from column blocks, Polyak averaging, the CVAE's reparameterisation and latent
//! gradient, BCQ's perturbation and its gradient, the soft clipped double-Q target, TD3+BC's
//! λ and actor gradient, IQL's expectile and advantage-weighted losses, SAC's squashed Gaussian,
//! its soft target, actor gradient and temperature, and loss sums kept on the device. Generic
//! in their shapes; the formulas are the ones the CPU learners use (cited in the kernels).

use super::{GpuError, Recorder, Tensor, need, pipeline, u32_of, words};

/// No count slot for [`Recorder::loss_sum`].
pub const NO_SLOT: usize = u32::MAX as usize;

/// What [`Recorder::loss_sum`] adds up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LossTerm {
    /// (x − y)², elementwise.
    SquaredError,
    /// x itself (a mean, with scale 1/len).
    Value,
    /// x² (a weight-decay term, with scale wd/2).
    Square,
    /// The CVAE's KL term −½·(1 + 2·log σ − μ² − σ²) of encoder heads `[rows, 2·latent]` (μ,
    /// then raw log σ clamped to [−4, 15]); `len` counts latent values (rows · latent).
    CvaeKl {
        /// Latent width.
        latent: usize,
    },
}

/// rl.wgsl's pipelines.
pub(super) struct Kernels {
    copy_cols: wgpu::ComputePipeline,
    lerp: wgpu::ComputePipeline,
    latent: wgpu::ComputePipeline,
    heads_grad: wgpu::ComputePipeline,
    perturb: wgpu::ComputePipeline,
    perturb_grad: wgpu::ComputePipeline,
    double_q_target: wgpu::ComputePipeline,
    loss_sum: wgpu::ComputePipeline,
    argmax_rows: wgpu::ComputePipeline,
    axpy: wgpu::ComputePipeline,
    gauss_nll: wgpu::ComputePipeline,
    td3bc_lambda: wgpu::ComputePipeline,
    td3bc_dpi: wgpu::ComputePipeline,
    iql_expectile: wgpu::ComputePipeline,
    iql_weights: wgpu::ComputePipeline,
    iql_awr: wgpu::ComputePipeline,
    sac_sample: wgpu::ComputePipeline,
    sac_soft_min: wgpu::ComputePipeline,
    sac_pick: wgpu::ComputePipeline,
    sac_actor_grad: wgpu::ComputePipeline,
    sac_alpha: wgpu::ComputePipeline,
}

impl Kernels {
    pub(super) fn new(device: &wgpu::Device) -> Self {
        let src = wgpu::ShaderSource::Wgsl(include_str!("rl.wgsl").into());
        let m = device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some("rl"), source: src });
        Kernels {
            copy_cols: pipeline(device, &m, "copy_cols"),
            lerp: pipeline(device, &m, "lerp"),
            latent: pipeline(device, &m, "latent"),
            heads_grad: pipeline(device, &m, "heads_grad"),
            perturb: pipeline(device, &m, "perturb"),
            perturb_grad: pipeline(device, &m, "perturb_grad"),
            double_q_target: pipeline(device, &m, "double_q_target"),
            loss_sum: pipeline(device, &m, "loss_sum"),
            argmax_rows: pipeline(device, &m, "argmax_rows"),
            axpy: pipeline(device, &m, "axpy"),
            gauss_nll: pipeline(device, &m, "gauss_nll"),
            td3bc_lambda: pipeline(device, &m, "td3bc_lambda"),
            td3bc_dpi: pipeline(device, &m, "td3bc_dpi"),
            iql_expectile: pipeline(device, &m, "iql_expectile"),
            iql_weights: pipeline(device, &m, "iql_weights"),
            iql_awr: pipeline(device, &m, "iql_awr"),
            sac_sample: pipeline(device, &m, "sac_sample"),
            sac_soft_min: pipeline(device, &m, "sac_soft_min"),
            sac_pick: pipeline(device, &m, "sac_pick"),
            sac_actor_grad: pipeline(device, &m, "sac_actor_grad"),
            sac_alpha: pipeline(device, &m, "sac_alpha"),
        }
    }
}

/// A block of columns inside a row-major matrix: `stride` values per row, the block from
/// column `col`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cols {
    /// Values per row of the matrix.
    pub stride: usize,
    /// The block's first column.
    pub col: usize,
}

impl Cols {
    /// The block at column `col` of rows `stride` wide.
    pub fn at(stride: usize, col: usize) -> Self {
        Cols { stride, col }
    }
    /// A whole matrix `width` wide.
    pub fn whole(width: usize) -> Self {
        Cols { stride: width, col: 0 }
    }
    fn check(&self, op: &'static str, name: &str, t: &Tensor, rows: usize, width: usize) -> Result<(), GpuError> {
        if self.col + width > self.stride {
            return Err(GpuError::Shape {
                op,
                msg: format!("{name}: columns {}..{} past a row of {}", self.col, self.col + width, self.stride),
            });
        }
        need(op, name, t, rows * self.stride)
    }
}

/// rl.wgsl's `Params`.
fn params(u: [usize; 6], f: [f32; 4], op: &'static str) -> Result<Vec<u8>, GpuError> {
    let mut w = [0u32; 8];
    for (k, v) in u.iter().enumerate() {
        w[k] = if *v == NO_SLOT { u32::MAX } else { u32_of(op, "a launch parameter", *v)? };
    }
    Ok(words(&w, &f))
}

impl Recorder<'_> {
    fn rl_dispatch(
        &mut self,
        op: &'static str,
        pick: fn(&Kernels) -> &wgpu::ComputePipeline,
        u: [usize; 6],
        f: [f32; 4],
        bufs: &[&Tensor],
        len: usize,
    ) -> Result<(), GpuError> {
        let groups = self.groups_1d(op, len)?;
        let bytes = params(u, f, op)?;
        let gpu = self.gpu;
        let bufs: Vec<&wgpu::Buffer> = bufs.iter().map(|t| &t.buf).collect();
        self.dispatch(pick(&gpu.rl), &bytes, &bufs, groups);
        Ok(())
    }

    /// Copies `width` columns of `rows` rows from block `from` of `src` into block `to` of
    /// `dst` (building an input such as [s, a] on the device).
    #[allow(clippy::too_many_arguments)]
    pub fn copy_cols(
        &mut self,
        src: &Tensor,
        from: Cols,
        dst: &Tensor,
        to: Cols,
        rows: usize,
        width: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "copy_cols";
        from.check(OP, "src", src, rows, width)?;
        to.check(OP, "dst", dst, rows, width)?;
        let u = [rows, width, from.stride, from.col, to.stride, to.col];
        self.rl_dispatch(OP, |k| &k.copy_cols, u, [0.0; 4], &[src, dst], rows * width)
    }

    /// `target ← τ·src + (1 − τ)·target` over `len` values (a target network's update).
    pub fn lerp(&mut self, target: &Tensor, src: &Tensor, tau: f32, len: usize) -> Result<(), GpuError> {
        const OP: &str = "lerp";
        need(OP, "target", target, len)?;
        need(OP, "src", src, len)?;
        self.rl_dispatch(OP, |k| &k.lerp, [len, 0, 0, 0, 0, 0], [tau, 1.0 - tau, 0.0, 0.0], &[target, src], len)
    }

    /// The CVAE's latent `μ + exp(clamp(log σ, −4, 15))·ε` from encoder `heads`
    /// (`[rows, 2·latent]`) and noise `eps` (`[rows, latent]`), into block `to` of `dst`.
    pub fn latent(
        &mut self,
        heads: &Tensor,
        eps: &Tensor,
        dst: &Tensor,
        to: Cols,
        rows: usize,
        latent: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "latent";
        need(OP, "heads", heads, rows * 2 * latent)?;
        need(OP, "eps", eps, rows * latent)?;
        to.check(OP, "dst", dst, rows, latent)?;
        let u = [rows, latent, 0, 0, to.stride, to.col];
        self.rl_dispatch(OP, |k| &k.latent, u, [0.0; 4], &[heads, eps, dst], rows * latent)
    }

    /// The encoder heads' gradient (`[rows, 2·latent]` into `out`) from the decoder's input
    /// gradient `dz` (the latent at block `at`), the heads, the noise, and the KL term's
    /// scale `ks` (weight / (batch rows · latent)).
    #[allow(clippy::too_many_arguments)]
    pub fn heads_grad(
        &mut self,
        heads: &Tensor,
        eps: &Tensor,
        dz: &Tensor,
        at: Cols,
        out: &Tensor,
        rows: usize,
        latent: usize,
        ks: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "heads_grad";
        need(OP, "heads", heads, rows * 2 * latent)?;
        need(OP, "eps", eps, rows * latent)?;
        need(OP, "out", out, rows * 2 * latent)?;
        at.check(OP, "dz", dz, rows, latent)?;
        let u = [rows, latent, at.stride, at.col, 0, 0];
        self.rl_dispatch(OP, |k| &k.heads_grad, u, [ks, 0.0, 0.0, 0.0], &[heads, eps, dz, out], rows * latent)
    }

    /// BCQ's perturbed actions `clamp(a + φ·o, ±1)` (`a`, `o`: `[rows, width]`) into block
    /// `to` of `dst`.
    #[allow(clippy::too_many_arguments)]
    pub fn perturb(
        &mut self,
        a: &Tensor,
        o: &Tensor,
        dst: &Tensor,
        to: Cols,
        rows: usize,
        width: usize,
        phi: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "perturb";
        need(OP, "a", a, rows * width)?;
        need(OP, "o", o, rows * width)?;
        to.check(OP, "dst", dst, rows, width)?;
        let u = [rows, width, 0, 0, to.stride, to.col];
        self.rl_dispatch(OP, |k| &k.perturb, u, [phi, 0.0, 0.0, 0.0], &[a, o, dst], rows * width)
    }

    /// The gradient at the actor's output of [`Recorder::perturb`]: `φ·dq` (the action block
    /// `at` of the critic's input gradient) where the clamp does not hold, else 0, into `out`.
    #[allow(clippy::too_many_arguments)]
    pub fn perturb_grad(
        &mut self,
        a: &Tensor,
        o: &Tensor,
        dq: &Tensor,
        at: Cols,
        out: &Tensor,
        rows: usize,
        width: usize,
        phi: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "perturb_grad";
        need(OP, "a", a, rows * width)?;
        need(OP, "o", o, rows * width)?;
        need(OP, "out", out, rows * width)?;
        at.check(OP, "dq", dq, rows, width)?;
        let u = [rows, width, at.stride, at.col, 0, 0];
        self.rl_dispatch(OP, |k| &k.perturb_grad, u, [phi, 0.0, 0.0, 0.0], &[a, o, dq, out], rows * width)
    }

    /// BCQ's critic target `y = r + nd·γ·max_j(λ·min(q1, q2) + (1 − λ)·max(q1, q2))` over
    /// `per` target values per row (`q1`, `q2`: `[rows·per]`).
    #[allow(clippy::too_many_arguments)]
    pub fn double_q_target(
        &mut self,
        q1: &Tensor,
        q2: &Tensor,
        r: &Tensor,
        not_done: &Tensor,
        y: &Tensor,
        rows: usize,
        per: usize,
        lambda: f32,
        gamma: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "double_q_target";
        if per == 0 {
            return Err(GpuError::Shape { op: OP, msg: "no target value per row".into() });
        }
        need(OP, "q1", q1, rows * per)?;
        need(OP, "q2", q2, rows * per)?;
        for (name, t) in [("r", r), ("not_done", not_done), ("y", y)] {
            need(OP, name, t, rows)?;
        }
        let f = [lambda, 1.0 - lambda, gamma, 0.0];
        self.rl_dispatch(OP, |k| &k.double_q_target, [rows, per, 0, 0, 0, 0], f, &[q1, q2, r, not_done, y], rows)
    }

    /// `x += a·y` over `len` values (a weight-decay gradient, or one gradient added to another).
    pub fn axpy(&mut self, x: &Tensor, a: f32, y: &Tensor, len: usize) -> Result<(), GpuError> {
        const OP: &str = "axpy";
        need(OP, "x", x, len)?;
        need(OP, "y", y, len)?;
        self.rl_dispatch(OP, |k| &k.axpy, [len, 0, 0, 0, 0, 0], [a, 0.0, 0.0, 0.0], &[x, y], len)
    }

    /// The dynamics ensemble's Gaussian NLL with soft log-variance bounds over `rows` rows of
    /// `d` outputs for each of `members` stacked members (`models::ensemble`'s member gradient):
    /// from `heads` (`[members·rows, 2d]`: μ, then the raw log-variance), `target`
    /// (`[members·rows, d]`) and the shared `bounds` (`[2d]`: max, then min) it writes the heads'
    /// gradient `dheads`, each value's share of the bounds' gradient `dbounds` (both
    /// `[members·rows, 2d]`; the caller sums the shares over rows) and its loss term `terms`
    /// (`[members·rows, d]`), every one scaled by 1/(rows·d): each member's mean.
    #[allow(clippy::too_many_arguments)]
    pub fn gauss_nll(
        &mut self,
        heads: &Tensor,
        target: &Tensor,
        bounds: &Tensor,
        dheads: &Tensor,
        dbounds: &Tensor,
        terms: &Tensor,
        members: usize,
        rows: usize,
        d: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "gauss_nll";
        let all = members * rows;
        for (name, t, len) in [
            ("heads", heads, 2 * all * d),
            ("target", target, all * d),
            ("bounds", bounds, 2 * d),
            ("dheads", dheads, 2 * all * d),
            ("dbounds", dbounds, 2 * all * d),
            ("terms", terms, all * d),
        ] {
            need(OP, name, t, len)?;
        }
        let scale = 1.0 / (rows * d).max(1) as f32;
        let bufs = [heads, target, bounds, dheads, dbounds, terms];
        self.rl_dispatch(OP, |k| &k.gauss_nll, [all, d, 0, 0, 0, 0], [scale, 0.0, 0.0, 0.0], &bufs, all * d)
    }

    /// TD3+BC's λ = α / max(mean|q|, 1e-12) over `rows` critic values into `lambda[0]`, and the
    /// actor loss's −λ·mean q added to `acc[slot]`.
    pub fn td3bc_lambda(
        &mut self,
        q: &Tensor,
        lambda: &Tensor,
        acc: &Tensor,
        slot: usize,
        rows: usize,
        alpha: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "td3bc_lambda";
        need(OP, "q", q, rows)?;
        need(OP, "lambda", lambda, 1)?;
        need(OP, "acc", acc, slot + 1)?;
        let bytes = params([rows, 0, 0, 0, slot, 0], [alpha, 0.0, 0.0, 0.0], OP)?;
        let gpu = self.gpu;
        self.dispatch(&gpu.rl.td3bc_lambda, &bytes, &[&q.buf, &lambda.buf, &acc.buf], (1, 1, 1));
        Ok(())
    }

    /// TD3+BC's actor gradient at π: `−λ·dq + 2·(π − a)/n` (`dq`: the action block `at` of the
    /// critic's input gradient, scaled 1/rows; n = rows·width) into `out`.
    #[allow(clippy::too_many_arguments)]
    pub fn td3bc_dpi(
        &mut self,
        dq: &Tensor,
        at: Cols,
        pi: &Tensor,
        a: &Tensor,
        lambda: &Tensor,
        out: &Tensor,
        rows: usize,
        width: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "td3bc_dpi";
        at.check(OP, "dq", dq, rows, width)?;
        for (name, t, len) in
            [("pi", pi, rows * width), ("a", a, rows * width), ("lambda", lambda, 1), ("out", out, rows * width)]
        {
            need(OP, name, t, len)?;
        }
        let u = [rows, width, at.stride, at.col, 0, 0];
        self.rl_dispatch(OP, |k| &k.td3bc_dpi, u, [0.0; 4], &[dq, pi, a, lambda, out], rows * width)
    }

    /// IQL's value step from the target critics' `q1`, `q2` and `v` = V(s) (`rows` each): q =
    /// min(q1, q2) into `q`, dL/dV of the expectile loss into `dv`, each row's loss term into
    /// `terms` (their mean is the loss: [`Recorder::loss_sum`] with scale 1/rows).
    #[allow(clippy::too_many_arguments)]
    pub fn iql_expectile(
        &mut self,
        q1: &Tensor,
        q2: &Tensor,
        v: &Tensor,
        q: &Tensor,
        dv: &Tensor,
        terms: &Tensor,
        rows: usize,
        expectile: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "iql_expectile";
        for (name, t) in [("q1", q1), ("q2", q2), ("v", v), ("q", q), ("dv", dv), ("terms", terms)] {
            need(OP, name, t, rows)?;
        }
        let f = [expectile, 1.0 - expectile, 0.0, 0.0];
        self.rl_dispatch(OP, |k| &k.iql_expectile, [rows, 0, 0, 0, 0, 0], f, &[q1, q2, v, q, dv, terms], rows)
    }

    /// IQL's advantage weights `min(exp((q − v)·β), max_weight)` over `rows` values into `out`.
    pub fn iql_weights(
        &mut self,
        q: &Tensor,
        v: &Tensor,
        out: &Tensor,
        rows: usize,
        beta: f32,
        max_weight: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "iql_weights";
        for (name, t) in [("q", q), ("v", v), ("out", out)] {
            need(OP, name, t, rows)?;
        }
        let f = [beta, max_weight, 0.0, 0.0];
        self.rl_dispatch(OP, |k| &k.iql_weights, [rows, 0, 0, 0, 0, 0], f, &[q, v, out], rows)
    }

    /// IQL's advantage-weighted regression of a Gaussian with state-independent log-stds
    /// (`log_std`, `[width]`, clamped to `bounds`): from the weights (`[rows]`), the means `mu`
    /// and the data's actions `a` (`[rows, width]`) it writes dL/dμ into `dmu` and into `terms`
    /// (`[rows, 2·width]`) the log-likelihood terms and then each value's share of dL/dlog σ,
    /// so that [`Recorder::col_sum`] over `2·width` columns gives `[Σ log-lik | dL/dlog σ]`.
    #[allow(clippy::too_many_arguments)]
    pub fn iql_awr(
        &mut self,
        weights: &Tensor,
        mu: &Tensor,
        a: &Tensor,
        log_std: &Tensor,
        dmu: &Tensor,
        terms: &Tensor,
        rows: usize,
        width: usize,
        bounds: (f32, f32),
    ) -> Result<(), GpuError> {
        const OP: &str = "iql_awr";
        for (name, t, len) in [
            ("weights", weights, rows),
            ("mu", mu, rows * width),
            ("a", a, rows * width),
            ("log_std", log_std, width),
            ("dmu", dmu, rows * width),
            ("terms", terms, 2 * rows * width),
        ] {
            need(OP, name, t, len)?;
        }
        let half_ln_2pi = (0.5 * (2.0 * std::f64::consts::PI).ln()) as f32;
        let f = [bounds.0, bounds.1, half_ln_2pi, 0.0];
        let bufs = [weights, mu, a, log_std, dmu, terms];
        self.rl_dispatch(OP, |k| &k.iql_awr, [rows, width, 0, 0, 0, 0], f, &bufs, rows * width)
    }

    /// SAC's tanh-squashed Gaussian: from the actor's `out` (`[rows, 2·width]`: μ, raw log σ
    /// clamped to `bounds`) and the noise `eps` (`[rows, width]`), the actions tanh(μ + σ·ε)
    /// into block `to` of `dst` and each row's log-density into `logp`
    /// ([`crate::agents::sac::Actor::sample_with`]).
    #[allow(clippy::too_many_arguments)]
    pub fn sac_sample(
        &mut self,
        out: &Tensor,
        eps: &Tensor,
        dst: &Tensor,
        to: Cols,
        logp: &Tensor,
        rows: usize,
        width: usize,
        bounds: (f32, f32),
    ) -> Result<(), GpuError> {
        const OP: &str = "sac_sample";
        need(OP, "out", out, 2 * rows * width)?;
        need(OP, "eps", eps, rows * width)?;
        need(OP, "logp", logp, rows)?;
        to.check(OP, "dst", dst, rows, width)?;
        let half_ln_2pi = (0.5 * (2.0 * std::f64::consts::PI).ln()) as f32;
        let f = [half_ln_2pi, std::f32::consts::LN_2, bounds.0, bounds.1];
        let u = [rows, width, 0, 0, to.stride, to.col];
        self.rl_dispatch(OP, |k| &k.sac_sample, u, f, &[out, eps, dst, logp], rows)
    }

    /// SAC's soft value of the target critics `min(q1, q2) − α·logp` over `rows` values into
    /// `out`, α = exp(`log_alpha[0]`).
    pub fn sac_soft_min(
        &mut self,
        q1: &Tensor,
        q2: &Tensor,
        logp: &Tensor,
        log_alpha: &Tensor,
        out: &Tensor,
        rows: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "sac_soft_min";
        for (name, t, len) in
            [("q1", q1, rows), ("q2", q2, rows), ("logp", logp, rows), ("log_alpha", log_alpha, 1), ("out", out, rows)]
        {
            need(OP, name, t, len)?;
        }
        self.rl_dispatch(
            OP,
            |k| &k.sac_soft_min,
            [rows, 0, 0, 0, 0, 0],
            [0.0; 4],
            &[q1, q2, logp, log_alpha, out],
            rows,
        )
    }

    /// Per row, the lower of two critics' values `q1`, `q2` (Q1 on ties) into `qmin` and its
    /// action gradient (block `at` of the input gradients `g1`, `g2`) into `dqda`
    /// (`[rows, width]`).
    #[allow(clippy::too_many_arguments)]
    pub fn sac_pick(
        &mut self,
        q1: &Tensor,
        q2: &Tensor,
        g1: &Tensor,
        g2: &Tensor,
        at: Cols,
        dqda: &Tensor,
        qmin: &Tensor,
        rows: usize,
        width: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "sac_pick";
        for (name, t, len) in [("q1", q1, rows), ("q2", q2, rows), ("dqda", dqda, rows * width), ("qmin", qmin, rows)] {
            need(OP, name, t, len)?;
        }
        at.check(OP, "g1", g1, rows, width)?;
        at.check(OP, "g2", g2, rows, width)?;
        let u = [rows, width, at.stride, at.col, 0, 0];
        self.rl_dispatch(OP, |k| &k.sac_pick, u, [0.0; 4], &[q1, q2, g1, g2, dqda, qmin], rows)
    }

    /// SAC's actor gradient at its output (`[rows, 2·width]` into `dout`) from the output `out`,
    /// the noise `eps`, the sampled actions (block `at` of `a`), dQ/da and α = exp(`log_alpha[0]`);
    /// the log σ half is 0 where the raw log σ is outside `bounds`.
    #[allow(clippy::too_many_arguments)]
    pub fn sac_actor_grad(
        &mut self,
        out: &Tensor,
        eps: &Tensor,
        a: &Tensor,
        at: Cols,
        dqda: &Tensor,
        log_alpha: &Tensor,
        dout: &Tensor,
        rows: usize,
        width: usize,
        bounds: (f32, f32),
    ) -> Result<(), GpuError> {
        const OP: &str = "sac_actor_grad";
        for (name, t, len) in [
            ("out", out, 2 * rows * width),
            ("eps", eps, rows * width),
            ("dqda", dqda, rows * width),
            ("log_alpha", log_alpha, 1),
            ("dout", dout, 2 * rows * width),
        ] {
            need(OP, name, t, len)?;
        }
        at.check(OP, "a", a, rows, width)?;
        let u = [rows, width, 0, 0, at.stride, at.col];
        let f = [0.0, 0.0, bounds.0, bounds.1];
        self.rl_dispatch(OP, |k| &k.sac_actor_grad, u, f, &[out, eps, a, dqda, log_alpha, dout], rows * width)
    }

    /// SAC's temperature gradient −(mean `logp` + `target_entropy`) into `grad[0]`, and into
    /// `acc` the actor loss α·mean logp − mean `qmin` (slot `actor`) and the entropy −mean logp
    /// (slot `entropy`), α = exp(`log_alpha[0]`). One workgroup, a fixed order.
    #[allow(clippy::too_many_arguments)]
    pub fn sac_alpha(
        &mut self,
        logp: &Tensor,
        qmin: &Tensor,
        log_alpha: &Tensor,
        grad: &Tensor,
        acc: &Tensor,
        slots: (usize, usize),
        rows: usize,
        target_entropy: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "sac_alpha";
        for (name, t, len) in [
            ("logp", logp, rows),
            ("qmin", qmin, rows),
            ("log_alpha", log_alpha, 1),
            ("grad", grad, 1),
            ("acc", acc, slots.0.max(slots.1) + 1),
        ] {
            need(OP, name, t, len)?;
        }
        let bytes = params([rows, 0, 0, 0, slots.0, slots.1], [target_entropy, 0.0, 0.0, 0.0], OP)?;
        let gpu = self.gpu;
        let bufs = [&logp.buf, &qmin.buf, &log_alpha.buf, &grad.buf, &acc.buf];
        self.dispatch(&gpu.rl.sac_alpha, &bytes, &bufs, (1, 1, 1));
        Ok(())
    }

    /// For each of `groups` groups of `per` candidates: copies the `width`-wide block `at` of
    /// the highest-`scores` candidate's row of `rows` into `out` (`[groups, width]`); the first
    /// candidate wins a tie, as [`crate::agents::bcq::Bcq::select_many`] picks on the CPU.
    #[allow(clippy::too_many_arguments)]
    pub fn argmax_rows(
        &mut self,
        scores: &Tensor,
        rows: &Tensor,
        at: Cols,
        out: &Tensor,
        groups: usize,
        per: usize,
        width: usize,
    ) -> Result<(), GpuError> {
        const OP: &str = "argmax_rows";
        if per == 0 {
            return Err(GpuError::Shape { op: OP, msg: "no candidate per group".into() });
        }
        need(OP, "scores", scores, groups * per)?;
        at.check(OP, "rows", rows, groups * per, width)?;
        need(OP, "out", out, groups * width)?;
        let u = [groups, per, at.stride, at.col, width, 0];
        self.rl_dispatch(OP, |k| &k.argmax_rows, u, [0.0; 4], &[scores, rows, out], groups)
    }

    /// `acc[slot] += scale·Σ term` over `len` terms, and `acc[count] += 1` unless `count` is
    /// [`NO_SLOT`]: a training loss summed over steps on the device, read when the host needs
    /// it. `y` is read by [`LossTerm::SquaredError`] only. One workgroup, a fixed order.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_sum(
        &mut self,
        term: LossTerm,
        x: &Tensor,
        y: Option<&Tensor>,
        acc: &Tensor,
        len: usize,
        slot: usize,
        count: usize,
        scale: f32,
    ) -> Result<(), GpuError> {
        const OP: &str = "loss_sum";
        let (mode, width) = match term {
            LossTerm::SquaredError => (0, 0),
            LossTerm::Value => (1, 0),
            LossTerm::Square => (3, 0),
            LossTerm::CvaeKl { latent } => (2, latent.max(1)),
        };
        need(OP, "x", x, if mode == 2 { 2 * len } else { len })?;
        if mode == 0 {
            need(
                OP,
                "y",
                y.ok_or_else(|| GpuError::Shape { op: OP, msg: "squared error without a target".into() })?,
                len,
            )?;
        }
        need(OP, "acc", acc, slot.max(if count == NO_SLOT { 0 } else { count }) + 1)?;
        let bytes = params([len, width, mode, 0, slot, count], [scale, 0.0, 0.0, 0.0], OP)?;
        let gpu = self.gpu;
        let yb = y.map_or(&gpu.no_bias, |t| &t.buf);
        self.dispatch(&gpu.rl.loss_sum, &bytes, &[&x.buf, yb, &acc.buf], (1, 1, 1));
        Ok(())
    }
}
