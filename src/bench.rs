//! Workloads for `make bench` (`cari bench-nn`): the same networks, batch sizes and optimiser
//! as `benches/torch_nn.py` runs in PyTorch, timed in-process after a warm-up.

use crate::agents::Batch;
use crate::error::{Error, Result};
use crate::models::cvae::{Cvae, CvaeConfig};
use crate::models::ensemble::{Ensemble, EnsembleConfig};
use crate::nn::Adam;
use crate::nn::dense::Activation;
use crate::nn::gemm::gemm;
use crate::nn::mlp::Mlp;
use crate::rng::Rng;
use rayon::prelude::*;
use serde_json::{Value, json};
use std::time::Instant;

fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

/// FLOPs of a forward+backward pass through dense layers `widths` at batch `b` (backward ≈ 2×
/// forward, without the input gradient of the first layer).
fn train_flops(widths: &[(usize, usize)], b: usize) -> f64 {
    let fwd: f64 = widths.iter().map(|(i, o)| 2.0 * (b * i * o) as f64).sum();
    3.0 * fwd - 2.0 * (b * widths[0].0 * widths[0].1) as f64
}

/// Seconds for `steps` steps of `agent` (`step`, one noise stream seeded 1), after `warmup`
/// untimed ones. `sync` runs before the clock starts and once at its end: on a device it reads
/// the state back, so the figure holds every step's work and one read back; on the CPU it is a
/// no-op.
fn timed<A>(
    agent: &mut A,
    warmup: usize,
    steps: usize,
    step: impl Fn(&mut A, &mut Rng) -> Result<()>,
    sync: impl Fn(&mut A) -> Result<()>,
) -> Result<f64> {
    let mut rng = Rng::new(1);
    for _ in 0..warmup {
        step(agent, &mut rng)?;
    }
    sync(agent)?;
    let t0 = Instant::now();
    for _ in 0..steps {
        step(agent, &mut rng)?;
    }
    sync(agent)?;
    Ok(t0.elapsed().as_secs_f64())
}

/// Runs `workload` (`gemm`, `mlp`, `ensemble`, `cvae`) for `steps` timed steps.
pub fn run(workload: &str, steps: usize, threads: usize) -> Result<Value> {
    let (secs, flops_per_step, n_timed) = match workload {
        "gemm" => {
            // [1000×750]·[750×750], one GEMM per thread at a time (ours are single-threaded).
            let (m, k, n) = (1000, 750, 750);
            let a = rand(m * k, 1);
            let b = rand(k * n, 2);
            let t0 = Instant::now();
            (0..steps * threads).into_par_iter().for_each(|_| {
                let mut c = vec![0.0; m * n];
                gemm(m, k, n, &a, false, &b, false, 0.0, &mut c);
                std::hint::black_box(&c);
            });
            (t0.elapsed().as_secs_f64(), 2.0 * (m * k * n) as f64, steps * threads)
        }
        "mlp" => {
            let (b, widths) = (256, [14, 256, 256, 256, 11]);
            let mut net = Mlp::new(&widths, Activation::Relu, Activation::Linear, &mut Rng::new(0));
            let mut adam = Adam::new(1e-3, &net.sizes());
            let (x, y) = (rand(b * 14, 3), rand(b * 11, 4));
            for _ in 0..50 {
                net.mse_step(&mut adam, &x, &y, threads);
            }
            let t0 = Instant::now();
            for _ in 0..steps {
                net.mse_step(&mut adam, &x, &y, threads);
            }
            let w: Vec<(usize, usize)> = widths.windows(2).map(|p| (p[0], p[1])).collect();
            (t0.elapsed().as_secs_f64(), train_flops(&w, b), steps)
        }
        "ensemble" | "ensemble400" => ensemble_workload(workload == "ensemble400", steps, None)?,
        "cvae" => {
            // BCQ's VAE for Walker2d: [17 + 6] → 750 → 750 → 12 (×2), [17 + 12] → 750 → 750 → 6, batch 100.
            let (obs_dim, act_dim) = (17, 6);
            let n = 10_000;
            let (s, a) =
                (rand(n * obs_dim, 7), rand(n * act_dim, 8).iter().map(|v| v.tanh() * 0.9).collect::<Vec<_>>());
            let mut c = Cvae::new(CvaeConfig { steps: 20, ..Default::default() }, obs_dim, act_dim, 0);
            c.train(&s, &a, 0, 1000, None, |_, _| {})?;
            c.cfg.steps = steps;
            let t0 = Instant::now();
            c.train(&s, &a, 1, 1000, None, |_, _| {})?;
            let w = [(23, 750), (750, 750), (750, 24), (29, 750), (750, 750), (750, 6)];
            (t0.elapsed().as_secs_f64(), train_flops(&w, 100), steps)
        }
        "bcq" => {
            let (mut agent, batch, flops) = bcq_workload();
            (timed(&mut agent, 5, steps, |a, r| a.step(&batch, r).map(drop), |_| Ok(()))?, flops, steps)
        }
        "td3bc" | "iql" => {
            let (mut agent, batch, flops) = learner_workload(workload)?;
            (timed(&mut agent, 20, steps, |a, r| a.step(&batch, r).map(drop), |_| Ok(()))?, flops, steps)
        }
        "sac" => {
            let (mut agent, batch, flops) = sac_workload();
            (timed(&mut agent, 20, steps, |a, r| a.update(&batch, r).map(drop), |_| Ok(()))?, flops, steps)
        }
        "gpu-gemm" | "gpu-mlp" | "gpu-host" | "gpu-bcq" | "gpu-sac" | "gpu-td3bc" | "gpu-iql" | "gpu-ensemble"
        | "gpu-ensemble400" => {
            return gpu::run(workload, steps);
        }
        other => {
            return Err(Error::Invalid(format!(
                "bench-nn: unknown workload `{other}` (gemm, mlp, ensemble, ensemble400, cvae, bcq, sac, td3bc, iql, gpu-gemm, gpu-mlp, gpu-host, gpu-bcq, gpu-sac, gpu-td3bc, gpu-iql, gpu-ensemble, gpu-ensemble400)"
            )));
        }
    };
    let sps = n_timed as f64 / secs;
    Ok(json!({
        "impl": "cari", "workload": workload, "threads": threads, "steps": n_timed, "seconds": secs,
        "steps_per_s": sps, "gflops": sps * flops_per_step / 1e9,
    }))
}

/// The `ensemble` workloads: ROMI's model, 7 × (14 → 200×4 swish → 12 mean + 12 log-var), batch
/// 256, one epoch of `steps` batches (holdout MSE included); `wide`: CABI's width, 4×400. On
/// `device` when given (`gpu-ensemble`, `gpu-ensemble400`). Returns (seconds, FLOPs per step,
/// steps).
fn ensemble_workload(wide: bool, steps: usize, device: Option<crate::models::FitDevice>) -> Result<(f64, f64, usize)> {
    let (inp, out, b) = (14, 12, 256);
    let h = if wide { 400 } else { 200 };
    let rows = (steps * b) * 10 / 8 + 1;
    let (x, y) = (rand(rows * inp, 5), rand(rows * out, 6));
    let cfg = EnsembleConfig { max_epochs: 1, hidden: vec![h; 4], ..Default::default() };
    let mut e = Ensemble::new(cfg, inp, out, 0)?;
    let t0 = Instant::now();
    let rep = e.train_on(device, &x, &y, 0, None, |_| {})?;
    let batches = rep.train_rows.div_ceil(b);
    let w = [(14, h), (h, h), (h, h), (h, h), (h, 24)];
    Ok((t0.elapsed().as_secs_f64(), 7.0 * train_flops(&w, b), batches))
}

/// The `sac` workload: one SAC update (critics, actor, α, targets) at hopper widths, batch 256,
/// on a fixed batch; with its FLOPs.
fn sac_workload() -> (crate::agents::sac::Sac, Batch, f64) {
    use crate::agents::sac::{Sac, SacConfig};
    let (obs_dim, act_dim, b) = (11, 3, 256);
    let agent = Sac::new(SacConfig::default(), obs_dim, act_dim, 0);
    let (s, s2) = (rand(b * obs_dim, 13), rand(b * obs_dim, 14));
    let a: Vec<f32> = rand(b * act_dim, 15).iter().map(|v| v.tanh() * 0.9).collect();
    let batch = Batch { s, a, r: rand(b, 16), s2, not_done: vec![1.0; b] };
    let fwd = |w: &[(usize, usize)]| -> f64 { w.iter().map(|(i, o)| 2.0 * (b * i * o) as f64).sum() };
    let actor = [(obs_dim, 256), (256, 256), (256, 2 * act_dim)];
    let q = [(obs_dim + act_dim, 256), (256, 256), (256, 1)];
    // Target: actor + 2 target critics forward; 2 critic steps; actor step: actor
    // forward/backward and both critics forward + input backward (2× forward each).
    let flops = fwd(&actor) + 2.0 * fwd(&q) + 2.0 * train_flops(&q, b) + train_flops(&actor, b) + 2.0 * 2.0 * fwd(&q);
    (agent, batch, flops)
}

/// The `td3bc` and `iql` workloads: one update of the registered learner with its defaults
/// (256-256 ReLU nets, batch 256; sfujim/TD3_BC and ikostrikov/implicit_q_learning sizes) at
/// hopper widths on a fixed batch, with its FLOPs (TD3+BC's actor every second step, counted
/// as half a step). IQL is prepared for a 1M-step run, so its actor's rate stays near 3e-4.
fn learner_workload(algo: &str) -> Result<(Box<dyn crate::agents::Learner>, Batch, f64)> {
    let (obs_dim, act_dim, b) = (11, 3, 256);
    let reg = crate::agents::learner::registered(algo)?;
    let mut agent = crate::agents::learner::build(algo, &(reg.default_config)(), obs_dim, act_dim, 0)?;
    agent.prepare(&crate::data::Transitions { obs_dim, act_dim, ..Default::default() }, 1_000_000);
    let (s, s2) = (rand(b * obs_dim, 17), rand(b * obs_dim, 18));
    let a: Vec<f32> = rand(b * act_dim, 19).iter().map(|v| v.tanh() * 0.9).collect();
    let batch = Batch { s, a, r: rand(b, 20), s2, not_done: vec![1.0; b] };
    let fwd = |w: &[(usize, usize)]| -> f64 { w.iter().map(|(i, o)| 2.0 * (b * i * o) as f64).sum() };
    let net = |i: usize, o: usize| [(i, 256), (256, 256), (256, o)];
    let (actor, q, v) = (net(obs_dim, act_dim), net(obs_dim + act_dim, 1), net(obs_dim, 1));
    let flops = if algo == "td3bc" {
        // Target actor + 2 target critics forward, 2 critic steps; half the time the actor step:
        // actor forward and backward, Q1 forward and its input gradient (one more forward's worth).
        fwd(&actor) + 2.0 * fwd(&q) + 2.0 * train_flops(&q, b) + 0.5 * (train_flops(&actor, b) + 2.0 * fwd(&q))
    } else {
        // 2 target critics forward, the value step, V(s) and V(s′) forward, the actor step, 2
        // critic steps.
        2.0 * fwd(&q) + train_flops(&v, b) + 2.0 * fwd(&v) + train_flops(&actor, b) + 2.0 * train_flops(&q, b)
    };
    Ok((agent, batch, flops))
}

/// The `bcq` workload: one BCQ step (VAE, twin critics over 10 decoded next actions, actor,
/// targets) at walker2d widths and sfujim's sizes, on a fixed batch; with its FLOPs.
fn bcq_workload() -> (crate::agents::bcq::Bcq, Batch, f64) {
    use crate::agents::bcq::{Bcq, BcqConfig};
    let (obs_dim, act_dim, b) = (17, 6, 100);
    let agent = Bcq::new(BcqConfig::default(), obs_dim, act_dim, 0);
    let (s, s2) = (rand(b * obs_dim, 9), rand(b * obs_dim, 10));
    let a: Vec<f32> = rand(b * act_dim, 11).iter().map(|v| v.tanh() * 0.9).collect();
    let batch = Batch { s, a, r: rand(b, 12), s2, not_done: vec![1.0; b] };
    let fwd = |w: &[(usize, usize)], n: usize| -> f64 { w.iter().map(|(i, o)| 2.0 * (n * i * o) as f64).sum() };
    let dec = [(29, 750), (750, 750), (750, 6)];
    let actor = [(23, 400), (400, 300), (300, 6)];
    let q = [(23, 400), (400, 300), (300, 1)];
    // VAE step; target: decoder, target actor and both target critics on 1000 rows; two
    // critic steps; actor step (decoder + actor + critic forward, actor + critic backward).
    let vae = train_flops(&[(23, 750), (750, 750), (750, 24), (29, 750), (750, 750), (750, 6)], b);
    let target = fwd(&dec, 1000) + fwd(&actor, 1000) + 2.0 * fwd(&q, 1000);
    let critics = 2.0 * train_flops(&q, b);
    let actor_step = fwd(&dec, b) + 3.0 * fwd(&actor, b) + 3.0 * fwd(&q, b);
    (agent, batch, vae + target + critics + actor_step)
}

/// The GPU workloads (`--features gpu`): the `gemm` and `mlp` shapes on the device `cari::nn::gpu`
/// opens. `gpu-mlp` records each whole training step (forward, MSE gradient, backward, Adam on
/// every layer; `nn::gpu::GpuMlp`) as one submission and reads nothing back until the end, so
/// on a real GPU it measures what a step costs when launch overhead, not arithmetic, bounds it.
#[cfg(feature = "gpu")]
mod gpu {
    use super::{rand, train_flops};
    use crate::agents::Learner;
    use crate::error::{Error, Result};
    use crate::nn::dense::Activation;
    use crate::nn::gpu::{Gemm, Gpu, GpuMlp, Tensor};
    use crate::nn::mlp::Mlp;
    use crate::rng::Rng;
    use serde_json::{Value, json};
    use std::time::Instant;

    fn err(e: crate::nn::gpu::GpuError) -> Error {
        Error::Invalid(format!("bench-nn: {e}"))
    }

    pub fn run(workload: &str, steps: usize) -> Result<Value> {
        let g = Gpu::open().map_err(err)?;
        if workload == "gpu-host" {
            return host(&g, steps);
        }
        let (secs, flops, n_timed) =
            if let Some(w) = workload.strip_prefix("gpu-").filter(|w| w.starts_with("ensemble")) {
                // The CPU `ensemble` workloads' epoch with its steps on the device.
                super::ensemble_workload(w == "ensemble400", steps, Some(Gpu::open().map_err(err)?))?
            } else if workload == "gpu-bcq" {
                // The CPU `bcq` workload's step on the device: one submission per step, the batch
                // and the step's noise uploaded, nothing read back until the end.
                let (agent, batch, flops) = super::bcq_workload();
                let mut agent: Box<dyn Learner> = Box::new(Learner::on_gpu(agent, Gpu::open().map_err(err)?)?);
                (
                    super::timed(&mut agent, 5, steps, |a, r| a.step(&batch, r).map(drop), |a| a.sync().map(drop))?,
                    flops,
                    steps,
                )
            } else if let Some(algo) = workload.strip_prefix("gpu-").filter(|w| *w == "td3bc" || *w == "iql") {
                // The CPU workload's update on the device, read back once at the end.
                let (mut agent, batch, flops) = super::learner_workload(algo)?;
                agent.use_gpu(Gpu::open().map_err(err)?)?;
                (
                    super::timed(&mut agent, 5, steps, |a, r| a.step(&batch, r).map(drop), |a| a.sync().map(drop))?,
                    flops,
                    steps,
                )
            } else if workload == "gpu-sac" {
                // The CPU `sac` workload's update on the device, read back once at the end.
                let (mut agent, batch, flops) = super::sac_workload();
                agent.use_gpu(Gpu::open().map_err(err)?)?;
                (
                    super::timed(&mut agent, 5, steps, |a, r| a.update(&batch, r).map(drop), |a| a.sync().map(drop))?,
                    flops,
                    steps,
                )
            } else if workload == "gpu-gemm" {
                let (m, k, n) = (1000, 750, 750);
                let (a, b, c) = (
                    g.upload(&rand(m * k, 1)).map_err(err)?,
                    g.upload(&rand(k * n, 2)).map_err(err)?,
                    g.zeros(m * n).map_err(err)?,
                );
                let run = |count: usize| -> Result<f64> {
                    let t0 = Instant::now();
                    let mut rec = g.record();
                    for _ in 0..count {
                        rec.gemm(Gemm::new(m, k, n), &a, &b, &c, None).map_err(err)?;
                    }
                    rec.submit();
                    g.wait().map_err(err)?;
                    Ok(t0.elapsed().as_secs_f64())
                };
                run(3)?;
                (run(steps)?, 2.0 * (m * k * n) as f64, steps)
            } else {
                let (mut net, x, y) = mlp_workload(&g)?;
                let mut step = || -> Result<()> {
                    let mut rec = g.record();
                    net.record_mse_step(&mut rec, &x, &y, None).map_err(err)?;
                    rec.submit();
                    Ok(())
                };
                for _ in 0..5 {
                    step()?;
                }
                g.wait().map_err(err)?;
                let t0 = Instant::now();
                for _ in 0..steps {
                    step()?;
                }
                g.wait().map_err(err)?;
                let w: Vec<(usize, usize)> = MLP_WIDTHS.windows(2).map(|p| (p[0], p[1])).collect();
                (t0.elapsed().as_secs_f64(), train_flops(&w, MLP_ROWS), steps)
            };
        let sps = n_timed as f64 / secs;
        Ok(json!({
            "impl": "cari-gpu", "workload": workload, "device": g.info(), "steps": n_timed, "seconds": secs,
            "steps_per_s": sps, "gflops": sps * flops / 1e9,
        }))
    }

    /// The CPU `mlp` workload's net, batch and learning rate on the device (`gpu-mlp`, `gpu-host`).
    const MLP_ROWS: usize = 256;
    const MLP_WIDTHS: [usize; 5] = [14, 256, 256, 256, 11];

    fn mlp_workload(g: &Gpu) -> Result<(GpuMlp, Tensor, Tensor)> {
        let cpu = Mlp::new(&MLP_WIDTHS, Activation::Relu, Activation::Linear, &mut Rng::new(0));
        let net = GpuMlp::new(g, &cpu, 1e-3, MLP_ROWS).map_err(err)?;
        let x = g.upload(&rand(MLP_ROWS * MLP_WIDTHS[0], 3)).map_err(err)?;
        let y = g.upload(&rand(MLP_ROWS * MLP_WIDTHS[4], 4)).map_err(err)?;
        Ok((net, x, y))
    }

    /// `gpu-host`: the host's share of a step, what bounds small networks on a real GPU: the
    /// `gpu-mlp` step recorded and submitted with the device idle (it finishes before the next
    /// step starts, untimed), so the time is wgpu's encoding, validation and submission alone
    /// (this thread's CPU time; the wall time beside it).
    fn host(g: &Gpu, steps: usize) -> Result<Value> {
        let (mut net, x, y) = mlp_workload(g)?;
        // This thread's CPU time: on lavapipe the device's own threads share the cores, so
        // wall time would count their preemption of this one.
        let cpu_s = || {
            let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
            // SAFETY: a valid clock id and a pointer to a live timespec.
            unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
            ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
        };
        let (mut host_s, mut wall_s, mut dispatches) = (0.0, 0.0, 0);
        for k in 0..steps + 5 {
            let (t0, c0) = (Instant::now(), cpu_s());
            let mut rec = g.record();
            net.record_mse_step(&mut rec, &x, &y, None).map_err(err)?;
            dispatches = rec.len();
            rec.submit();
            if k >= 5 {
                host_s += cpu_s() - c0;
                wall_s += t0.elapsed().as_secs_f64();
            }
            g.wait().map_err(err)?;
        }
        Ok(json!({
            "impl": "cari-gpu", "workload": "gpu-host", "device": g.info(), "steps": steps,
            "host_us_per_step": 1e6 * host_s / steps as f64, "wall_us_per_step": 1e6 * wall_s / steps as f64,
            "dispatches_per_step": dispatches,
            "host_us_per_dispatch": 1e6 * host_s / (steps * dispatches.max(1)) as f64,
        }))
    }
}

/// Without `--features gpu` the GPU workloads say how to get them.
#[cfg(not(feature = "gpu"))]
mod gpu {
    use crate::error::{Error, Result};
    pub fn run(workload: &str, _steps: usize) -> Result<serde_json::Value> {
        Err(Error::Invalid(format!(
            "bench-nn {workload}: this binary was built without the GPU backend (cargo build --release --features gpu)"
        )))
    }
}
