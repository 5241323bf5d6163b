//! `cari::nn::gpu` against the CPU code it ports, on whatever device wgpu finds (lavapipe on
//! machines without a GPU: `make test` points the Vulkan loader at the copy `scripts/setup.sh`
//! unpacks). GEMMs are held to the float error bound of a dot product, checked against an f64
//! reference that the CPU result must meet too; kernels that sum in the CPU's order are held to
//! its bits.

use cari::nn::dense::{Activation, Dense, activate_train};
use cari::nn::gemm::gemm;
use cari::nn::gpu::{AdamStep, Gemm, Gpu, GpuError, GpuMlp};
use cari::nn::mlp::Mlp;
use cari::rng::Rng;
use std::sync::OnceLock;

/// One device for every test (opening one compiles every kernel); `None` when the machine opted
/// out (`CARI_NO_GPU_TEST=1`, which also skips lavapipe in `make setup`): the test then says so
/// and passes. Without the opt-out, no device is a failure that says how to get one.
fn gpu() -> Option<&'static Gpu> {
    static G: OnceLock<Gpu> = OnceLock::new();
    if std::env::var("CARI_NO_GPU_TEST").is_ok_and(|v| v == "1") {
        eprintln!("nn_gpu: skipped (CARI_NO_GPU_TEST=1)");
        return None;
    }
    Some(G.get_or_init(|| match Gpu::open() {
        Ok(g) => {
            eprintln!("nn_gpu tests on {:?}", g.info());
            g
        }
        Err(e) => panic!(
            "{e}\n(run the tests through `make test`, which sets VK_ADD_DRIVER_FILES and LD_LIBRARY_PATH; \
             CARI_NO_GPU_TEST=1 skips them)"
        ),
    }))
}

fn random(n: usize, rng: &mut Rng) -> Vec<f32> {
    (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
}

/// A device-trained parameter `dev` follows the CPU's `cpu` from `start`: their mean distance
/// is at most `tol` of the mean distance the CPU moved it.
fn assert_follows(what: &str, cpu: &[f32], dev: &[f32], start: &[f32], tol: f32) {
    let mean = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>() / a.len() as f32;
    let (moved, off) = (mean(cpu, start), mean(cpu, dev));
    assert!(off <= tol * moved, "{what}: mean |device - CPU| {off}, mean move {moved}");
}

/// `steps` batches of `rows` random transitions, one in eight terminal.
fn random_batches(steps: usize, rows: usize, obs: usize, act: usize, rng: &mut Rng) -> Vec<cari::agents::Batch> {
    (0..steps)
        .map(|_| {
            let mut b = cari::agents::Batch::with_capacity(rows, obs, act);
            for _ in 0..rows {
                let (s, a, s2) = (random(obs, rng), random(act, rng), random(obs, rng));
                let done = rng.below(8) == 0;
                b.push(&s, &a, rng.range(-1.0, 1.0) as f32, &s2, if done { 0.0 } else { 1.0 });
            }
            b
        })
        .collect()
}

/// Each loss column's device sums (`got`: (sum, steps) from `Learner::sync`) against the CPU's
/// losses of the same steps (`cpu`, one row per step; NaN where a step has no value): the
/// step counts exactly, the sums to 1e-5 of themselves.
fn assert_sums_follow(names: &[&str], got: &[(f64, usize)], cpu: &[Vec<f64>]) {
    assert_eq!(got.len(), names.len());
    for (c, (name, (sum, n))) in names.iter().zip(got).enumerate() {
        let vals: Vec<f64> = cpu.iter().map(|l| l[c]).filter(|v| !v.is_nan()).collect();
        let want: f64 = vals.iter().sum();
        assert_eq!(*n, vals.len(), "{name}: steps counted");
        assert!((sum - want).abs() <= 1e-5 * want.abs().max(1e-2), "{name} sum: device {sum}, CPU {want}");
    }
}

/// A learner's whole training state (`Learner::put`).
fn state_of(l: &impl cari::agents::Learner) -> cari::agents::learner::Tensors {
    let mut t = cari::agents::learner::Tensors::new();
    l.put(&mut t);
    t
}

/// Two training states hold the same tensors bit for bit (a resumed run against the
/// uninterrupted one).
fn assert_same_bits(got: &cari::agents::learner::Tensors, want: &cari::agents::learner::Tensors) {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
    for (k, v) in got {
        assert_eq!(bits(&v.data), bits(&want[k].data), "{k}");
    }
}

/// BCQ with narrow networks, so a step takes milliseconds on lavapipe.
fn small_bcq(batch: usize, target_samples: usize, act_samples: usize) -> cari::agents::bcq::BcqConfig {
    cari::agents::bcq::BcqConfig {
        batch,
        target_samples,
        act_samples,
        actor_hidden: Some(vec![24, 16]),
        critic_hidden: Some(vec![24, 16]),
        vae_hidden: Some(32),
        ..Default::default()
    }
}

/// Element `(i, j)` of `op(A)·op(B)` in f64, with `Σ|a||b|` for its error bound.
fn reference(g: &Gemm, a: &[f64], b: &[f64], i: usize, j: usize) -> (f64, f64) {
    let (mut s, mut abs) = (0.0, 0.0);
    for p in 0..g.k {
        let x = if g.at { a[p * g.m + i] } else { a[i * g.k + p] };
        let y = if g.bt { b[j * g.k + p] } else { b[p * g.n + j] };
        s += x * y;
        abs += (x * y).abs();
    }
    (s, abs)
}

/// Checks `got` (`[m, n]`) against `beta·c + bias + op(A)·op(B)` within γ_{k+2}·(Σ|terms|), the
/// bound of any summation order with or without fma (Higham, Accuracy and Stability, §3.1).
fn check_bound(what: &str, g: &Gemm, a: &[f32], b: &[f32], c0: &[f32], bias: Option<&[f32]>, got: &[f32]) {
    let a64: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    let b64: Vec<f64> = b.iter().map(|&v| v as f64).collect();
    let u = f64::from(f32::EPSILON) / 2.0;
    let gamma = (g.k + 2) as f64 * u / (1.0 - (g.k + 2) as f64 * u);
    for i in 0..g.m {
        for j in 0..g.n {
            let (mut s, mut abs) = reference(g, &a64, &b64, i, j);
            if let Some(bias) = bias {
                s += bias[j] as f64;
                abs += (bias[j] as f64).abs();
            }
            if g.beta != 0.0 {
                let old = g.beta as f64 * c0[i * g.n + j] as f64;
                s += old;
                abs += old.abs();
            }
            let x = got[i * g.n + j] as f64;
            assert!(
                (x - s).abs() <= gamma * abs + f64::from(f32::MIN_POSITIVE),
                "{what} {g:?}: ({i}, {j}) = {x}, exact {s}, bound {}",
                gamma * abs
            );
        }
    }
}

fn stored(g: &Gemm) -> (usize, usize) {
    (g.m * g.k, g.k * g.n)
}

#[test]
fn gemm_meets_the_dot_product_error_bound_as_the_cpu_does() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(1);
    let shapes = [(1, 1, 1), (3, 5, 7), (64, 64, 64), (65, 17, 130), (100, 11, 200), (129, 300, 33), (2, 0, 3)];
    for &(m, k, n) in &shapes {
        for (at, bt) in [(false, false), (true, false), (false, true), (true, true)] {
            for (beta, with_bias) in [(0.0, false), (1.0, false), (1.0, true), (0.5, false)] {
                let g = Gemm { m, k, n, at, bt, beta, batch: 1 };
                let (la, lb) = stored(&g);
                let (a, b, c0, bias) =
                    (random(la, &mut rng), random(lb, &mut rng), random(m * n, &mut rng), random(n, &mut rng));
                let bias = with_bias.then_some(bias);
                // The CPU: the layer's affine map puts the bias rows in C and accumulates onto it.
                let mut cpu = c0.clone();
                if let Some(bias) = &bias {
                    for r in 0..m {
                        for j in 0..n {
                            cpu[r * n + j] = c0[r * n + j] * beta + bias[j];
                        }
                    }
                    gemm(m, k, n, &a, at, &b, bt, 1.0, &mut cpu);
                } else {
                    gemm(m, k, n, &a, at, &b, bt, beta, &mut cpu);
                }
                check_bound("cpu", &g, &a, &b, &c0, bias.as_deref(), &cpu);
                let (ta, tb, tc) = (gpu.upload(&a).unwrap(), gpu.upload(&b).unwrap(), gpu.upload(&c0).unwrap());
                let tbias = bias.as_ref().map(|v| gpu.upload(v).unwrap());
                let mut rec = gpu.record();
                rec.gemm(g, &ta, &tb, &tc, tbias.as_ref()).unwrap();
                rec.submit();
                let got = gpu.download(&tc).unwrap();
                check_bound("gpu", &g, &a, &b, &c0, bias.as_deref(), &got);
            }
        }
    }
}

/// The same element comes out with the same bits whatever the launch: a product alone or as
/// a batch member, the first rows alone or inside a larger matrix, twice over.
#[test]
fn gemm_bits_do_not_depend_on_the_launch() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(2);
    let (m, k, n, batch) = (130, 77, 90, 3);
    let a = random(batch * m * k, &mut rng);
    let b = random(batch * k * n, &mut rng);
    let (ta, tb) = (gpu.upload(&a).unwrap(), gpu.upload(&b).unwrap());
    let all = gpu.zeros(batch * m * n).unwrap();
    let mut rec = gpu.record();
    rec.gemm(Gemm { batch, ..Gemm::new(m, k, n) }, &ta, &tb, &all, None).unwrap();
    rec.submit();
    let all = gpu.download(&all).unwrap();
    for member in 0..batch {
        let ma = gpu.upload(&a[member * m * k..(member + 1) * m * k]).unwrap();
        let mb = gpu.upload(&b[member * k * n..(member + 1) * k * n]).unwrap();
        let one = gpu.zeros(m * n).unwrap();
        let top = gpu.zeros(64 * n).unwrap();
        let mut rec = gpu.record();
        rec.gemm(Gemm::new(m, k, n), &ma, &mb, &one, None).unwrap();
        rec.gemm(Gemm::new(64, k, n), &ma, &mb, &top, None).unwrap();
        rec.submit();
        let one = gpu.download(&one).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&one),
            bits(&all[member * m * n..(member + 1) * m * n]),
            "member {member} alone vs in the batch"
        );
        assert_eq!(bits(&gpu.download(&top).unwrap()), bits(&one[..64 * n]), "the first 64 rows alone");
    }
}

#[test]
fn activations_match_the_cpu_within_a_few_ulps() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(3);
    let n = 70_001;
    let z: Vec<f32> = (0..n).map(|_| (rng.range(-12.0, 12.0)) as f32).collect();
    for act in [Activation::Swish, Activation::Relu, Activation::Tanh, Activation::Linear] {
        let (d_cpu, y_cpu) = activate_train(act, z.clone());
        let (tz, td) = (gpu.upload(&z).unwrap(), gpu.zeros(n).unwrap());
        let mut rec = gpu.record();
        rec.act_forward(act, &tz, &td, n).unwrap();
        rec.submit();
        let (y, d) = (gpu.download(&tz).unwrap(), gpu.download(&td).unwrap());
        let close = |a: f32, b: f32| (a - b).abs() <= 4.0 * f32::EPSILON * a.abs().max(b.abs()) + 1e-30;
        for i in 0..n {
            assert!(close(y[i], y_cpu[i]), "{act:?}({}) = {} on the device, {} on the CPU", z[i], y[i], y_cpu[i]);
            if act != Activation::Linear {
                // act' = 1 − t² loses digits where t² is near 1: compare absolutely there.
                let tol = 8.0 * f32::EPSILON * d_cpu[i].abs().max(1.0);
                assert!((d[i] - d_cpu[i]).abs() <= tol, "{act:?}'({}) = {} vs {}", z[i], d[i], d_cpu[i]);
            }
        }
    }
}

/// A dense layer's whole training step — forward, backward, Adam — recorded as one
/// submission, against `Dense::forward` / `backward` and `Adam::step` on the CPU. The bias
/// gradient sums rows in the CPU's order, so it is held to the CPU's bits.
#[test]
fn a_dense_layer_step_in_one_submission_matches_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(4);
    let (rows, inp, out) = (100, 37, 75);
    let layer = Dense::uniform(inp, out, Activation::Swish, &mut rng);
    let x = random(rows * inp, &mut rng);
    let dh = random(rows * out, &mut rng);
    // CPU.
    let (deriv, y) = layer.forward(&x, rows);
    let mut grad = layer.zero_grad();
    let dx = layer.backward(&x, &deriv, &dh, rows, &mut grad, true);
    let mut cpu = layer.clone();
    let mut adam = cari::nn::Adam::new(1e-3, &[cpu.w.len(), cpu.b.len()]);
    adam.step(&mut [&mut cpu.w, &mut cpu.b], &[&grad.w, &grad.b]);
    // Device: one command buffer.
    let (tw, tb, tx) = (gpu.upload(&layer.w).unwrap(), gpu.upload(&layer.b).unwrap(), gpu.upload(&x).unwrap());
    let (tz, td, tdh) = (gpu.zeros(rows * out).unwrap(), gpu.zeros(rows * out).unwrap(), gpu.upload(&dh).unwrap());
    let (tgw, tgb, tdx) = (gpu.zeros(inp * out).unwrap(), gpu.zeros(out).unwrap(), gpu.zeros(rows * inp).unwrap());
    let moments: Vec<_> = [inp * out, out, inp * out, out].iter().map(|&n| gpu.zeros(n).unwrap()).collect();
    let mut rec = gpu.record();
    rec.gemm(Gemm::new(rows, inp, out), &tx, &tw, &tz, Some(&tb)).unwrap();
    rec.act_forward(Activation::Swish, &tz, &td, rows * out).unwrap();
    rec.act_backward(&tdh, &td, rows * out).unwrap();
    rec.gemm(Gemm { at: true, beta: 1.0, ..Gemm::new(inp, rows, out) }, &tx, &tdh, &tgw, None).unwrap();
    rec.col_sum(&tdh, rows, out, &tgb, false).unwrap();
    rec.gemm(Gemm { bt: true, ..Gemm::new(rows, out, inp) }, &tdh, &tw, &tdx, None).unwrap();
    let s = AdamStep::at(1e-3, 1);
    rec.adam(s, &tw, &tgw, &moments[0], &moments[2], inp * out).unwrap();
    rec.adam(s, &tb, &tgb, &moments[1], &moments[3], out).unwrap();
    assert_eq!(rec.len(), 8);
    rec.submit();
    let rel = |what: &str, got: &[f32], want: &[f32], tol: f32| {
        let scale = want.iter().fold(0.0f32, |a, v| a.max(v.abs())).max(1e-6);
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= tol * scale, "{what}[{i}]: device {g}, CPU {w} (scale {scale})");
        }
    };
    rel("y", &gpu.download(&tz).unwrap(), &y, 1e-5);
    rel("dW", &gpu.download(&tgw).unwrap(), &grad.w, 1e-5);
    rel("dx", &gpu.download(&tdx).unwrap(), &dx, 1e-5);
    // db from the same dz as the device's: its sum is the CPU's, bit for bit.
    let dz = gpu.download(&tdh).unwrap();
    let mut db = vec![0.0f32; out];
    for r in 0..rows {
        for (acc, v) in db.iter_mut().zip(&dz[r * out..(r + 1) * out]) {
            *acc += v;
        }
    }
    assert_eq!(gpu.download(&tgb).unwrap(), db);
    // Adam moves each weight by about lr: the two agree to a small part of that step.
    let (w, b) = (gpu.download(&tw).unwrap(), gpu.download(&tb).unwrap());
    for (what, got, want, before) in [("W", &w, &cpu.w, &layer.w), ("b", &b, &cpu.b, &layer.b)] {
        for i in 0..got.len() {
            assert!(
                (got[i] - want[i]).abs() <= 1e-6 + 1e-3 * (want[i] - before[i]).abs(),
                "{what}[{i}]: {} vs {}",
                got[i],
                want[i]
            );
        }
    }
}

/// `GpuMlp`'s MSE steps, each one submission, track `Mlp::mse_step` (one shard) on the CPU:
/// after 10 steps the loss agrees to 1e-4 of itself, and the weights to a small part of the
/// distance Adam moved them.
#[test]
fn an_mlp_trains_on_the_device_as_on_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(5);
    let (rows, widths) = (128, [9usize, 48, 48, 5]);
    let start = Mlp::new(&widths, Activation::Relu, Activation::Linear, &mut rng);
    let (x, y) = (random(rows * 9, &mut rng), random(rows * 5, &mut rng));
    let mut cpu = start.clone();
    let mut adam = cari::nn::Adam::new(1e-3, &cpu.sizes());
    let mut dev = GpuMlp::new(gpu, &start, 1e-3, rows).unwrap();
    let (tx, ty) = (gpu.upload(&x).unwrap(), gpu.upload(&y).unwrap());
    for _ in 0..10 {
        cpu.mse_step(&mut adam, &x, &y, 1);
        let mut rec = gpu.record();
        dev.record_mse_step(&mut rec, &tx, &ty, None).unwrap();
        rec.submit();
    }
    let mse = |p: &[f32]| p.iter().zip(&y).map(|(a, b)| ((a - b) * (a - b)) as f64).sum::<f64>() / p.len() as f64;
    let loss_cpu = mse(&cpu.forward(&x, rows));
    let mut rec = gpu.record();
    dev.record_forward(&mut rec, &tx).unwrap();
    rec.submit();
    let loss_dev = mse(&gpu.download(dev.output()).unwrap());
    let loss_start = mse(&start.forward(&x, rows));
    assert!(loss_cpu < loss_start, "the CPU net learns: {loss_start} -> {loss_cpu}");
    assert!((loss_dev - loss_cpu).abs() <= 1e-6 * loss_cpu, "loss: device {loss_dev}, CPU {loss_cpu}");
    let net = dev.download(gpu, &start).unwrap();
    for (k, (g, c)) in net.layers.iter().zip(&cpu.layers).enumerate() {
        let s = &start.layers[k];
        for (what, gv, cv, sv) in [("w", &g.w, &c.w, &s.w), ("b", &g.b, &c.b, &s.b)] {
            assert_follows(&format!("layer {k} {what}"), cv, gv, sv, 1e-4);
        }
    }
}

#[test]
fn an_operation_on_too_small_a_tensor_is_an_error_not_a_fault() {
    let Some(gpu) = gpu() else { return };
    let (a, b, c) = (gpu.zeros(6).unwrap(), gpu.zeros(6).unwrap(), gpu.zeros(3).unwrap());
    let mut rec = gpu.record();
    let e = rec.gemm(Gemm::new(2, 3, 2), &a, &b, &c, None).unwrap_err();
    assert!(matches!(e, GpuError::Shape { op: "gemm", .. }), "{e}");
    assert!(e.to_string().contains("C holds 3 values, the operation reads 4"), "{e}");
    let e = rec.col_sum(&a, 4, 2, &c, true).unwrap_err();
    assert!(e.to_string().contains("x holds 6 values, the operation reads 8"), "{e}");
    assert!(rec.is_empty(), "a refused operation records nothing");
    let e = gpu.zeros(usize::MAX / 8).err().expect("too large a tensor");
    assert!(e.to_string().contains("exceed the device's"), "{e}");
    let e = Gpu::open_named(Some("no-such-adapter-xyz")).err().expect("no such adapter");
    assert!(e.to_string().contains("no-such-adapter-xyz") && e.to_string().contains("adapters seen"), "{e}");
}

/// `cari devices` (the real binary) opens the adapter these tests run on, and a
/// `CARI_GPU_ADAPTER` that matches nothing is an error naming it and what was seen.
#[test]
fn cari_devices_names_the_adapter_and_refuses_an_unknown_one() {
    let Some(gpu) = gpu() else { return };
    let run = |adapter: Option<&str>| {
        let mut c = std::process::Command::new(crate::common::bin());
        c.arg("devices");
        match adapter {
            Some(a) => c.env(cari::nn::gpu::ADAPTER_ENV, a),
            None => c.env_remove(cari::nn::gpu::ADAPTER_ENV),
        };
        c.output().expect("run cari devices")
    };
    let o = run(None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(!v["adapters"].as_array().unwrap().is_empty(), "{v}");
    if std::env::var(cari::nn::gpu::ADAPTER_ENV).is_err() {
        assert_eq!(v["opens"]["name"], gpu.info().name.as_str(), "{v}");
    }
    let o = run(Some("no-such-adapter-xyz"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no-such-adapter-xyz") && err.contains("adapters seen"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["opens"].is_null() && v["error"].as_str().unwrap().contains("no-such-adapter-xyz"), "{v}");
}

/// The loss kept on the device (`Recorder::mse_loss`) is the CPU's mean squared error to f32
/// summation accuracy, accumulates over submissions with a count, and is the same bytes twice.
#[test]
fn the_mse_loss_sums_on_the_device_over_steps() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(11);
    let len = 256 * 3 + 17; // lanes with different counts
    let (p, y) = (random(len, &mut rng), random(len, &mut rng));
    let want: f64 = p.iter().zip(&y).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / len as f64;
    let run = || {
        let (tp, ty, acc) = (gpu.upload(&p).unwrap(), gpu.upload(&y).unwrap(), gpu.zeros(2).unwrap());
        for _ in 0..3 {
            let mut rec = gpu.record();
            rec.mse_loss(&tp, &ty, &acc, len).unwrap();
            rec.submit();
        }
        gpu.download(&acc).unwrap()
    };
    let got = run();
    assert_eq!(got[1], 3.0, "three steps counted");
    let per_step = f64::from(got[0]) / 3.0;
    assert!((per_step - want).abs() <= 1e-5 * want, "device {per_step}, f64 {want}");
    assert_eq!(
        run().iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        got.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let mut rec = gpu.record();
    let e = rec.mse_loss(&gpu.zeros(4).unwrap(), &gpu.zeros(4).unwrap(), &gpu.zeros(1).unwrap(), 4).unwrap_err();
    assert!(e.to_string().contains("acc holds 1 values, the operation reads 2"), "{e}");
}

/// A training state crosses to the device and back unchanged (weights, Adam moments, step
/// count), so a checkpoint taken from the device resumes on either side.
#[test]
fn an_mlp_state_round_trips_through_the_device_bit_for_bit() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(12);
    let mut net = Mlp::new(&[5, 16, 3], Activation::Relu, Activation::Tanh, &mut rng);
    let mut adam = cari::nn::Adam::new(1e-3, &net.sizes());
    let (x, y) = (random(32 * 5, &mut rng), random(32 * 3, &mut rng));
    for _ in 0..3 {
        net.mse_step(&mut adam, &x, &y, 1);
    }
    let dev = GpuMlp::with_state(gpu, &net, &adam, 32).unwrap();
    let (mut net2, mut adam2) =
        (Mlp::new(&[5, 16, 3], Activation::Relu, Activation::Tanh, &mut rng), cari::nn::Adam::new(1e-3, &net.sizes()));
    dev.read_state(gpu, &mut net2, &mut adam2).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (a, b) in net.layers.iter().zip(&net2.layers) {
        assert_eq!((bits(&a.w), bits(&a.b)), (bits(&b.w), bits(&b.b)));
    }
    let ((m, v, t), (m2, v2, t2)) = (adam.state(), adam2.state());
    assert_eq!(t, t2);
    for k in 0..m.len() {
        assert_eq!((bits(&m[k]), bits(&v[k])), (bits(&m2[k]), bits(&v2[k])), "moment {k}");
    }
}

/// BMIL's learner trained on the device tracks the CPU one: the same batches for 30 steps give
/// losses within 1e-4 of each other and weights a small part of the distance Adam moved them;
/// a checkpoint taken mid-run and restored continues to the same bytes as the run that was
/// never interrupted (the device's determinism, and `take` re-uploading what it restored).
#[test]
fn bc_trains_on_the_device_as_on_the_cpu() {
    use cari::agents::Learner;
    use cari::agents::bc::{Bc, BcConfig};
    let Some(_) = gpu() else { return };
    let cfg = BcConfig { hidden: vec![32, 32], batch: 64, lr: 1e-3, ..Default::default() };
    let (obs, act) = (6, 2);
    let mut rng = Rng::new(13);
    let batches: Vec<(Vec<f32>, Vec<f32>)> =
        (0..30).map(|_| (random(64 * obs, &mut rng), random(64 * act, &mut rng))).collect();
    let on_gpu = || Bc::new(cfg.clone(), obs, act, 3).on_gpu(Gpu::open().unwrap()).unwrap();
    let (mut cpu, mut dev) = (Bc::new(cfg.clone(), obs, act, 3), on_gpu());
    let (mut cpu_loss, mut half, mut first) = (Vec::new(), cari::agents::learner::Tensors::new(), (0.0, 0));
    for (k, (s, a)) in batches.iter().enumerate() {
        cpu_loss.push(cpu.step(s, a).unwrap());
        assert!(dev.step(s, a).unwrap().is_nan(), "the device keeps its loss");
        if k == 14 {
            let l = Learner::sync(&mut dev).unwrap();
            assert_eq!(l.len(), 1);
            first = l[0];
            dev.put(&mut half);
        }
    }
    let last = Learner::sync(&mut dev).unwrap()[0];
    assert!(Learner::sync(&mut dev).unwrap().is_empty(), "nothing new since the last sync");
    for ((sum, n), cpu) in [(first, &cpu_loss[..15]), (last, &cpu_loss[15..])] {
        let want: f64 = cpu.iter().sum();
        assert_eq!(n, 15, "steps since the last sync");
        assert!((sum - want).abs() <= 1e-4 * want, "loss sum: device {sum}, CPU {want}");
    }
    let (a, b, start) = (state_of(&cpu), state_of(&dev), state_of(&Bc::new(cfg.clone(), obs, act, 3)));
    for (k, c) in a.iter().filter(|(k, _)| !k.starts_with("adam")) {
        let (g, s) = (&b[k].data, &start[k].data);
        assert_follows(k, &c.data, g, s, 1e-3);
    }
    // A resumed device run: the mid-run checkpoint restored, the last 15 batches replayed.
    let mut resumed = on_gpu();
    resumed.take(&half).unwrap();
    for (s, a) in &batches[15..] {
        resumed.step(s, a).unwrap();
    }
    let again = Learner::sync(&mut resumed).unwrap()[0];
    assert_same_bits(&state_of(&resumed), &b);
    assert_eq!((again.0.to_bits(), again.1), (last.0.to_bits(), last.1), "the same losses, summed the same way");
}

/// A step replayed from its `Plan` is the step recorded afresh, byte for byte, and
/// `Recorder::write` lands where it is recorded: two steps in one submission (each writing its
/// own Adam constants) equal two steps in two, and equal a net whose every step is recorded
/// anew (its input alternates between two tensors of the same values, so no plan is reused).
#[test]
fn a_replayed_step_is_the_recorded_step() {
    let Some(gpu) = gpu() else { return };
    let mut rng = Rng::new(14);
    let (rows, widths) = (32, [7usize, 24, 24, 3]);
    let start = Mlp::new(&widths, Activation::Relu, Activation::Tanh, &mut rng);
    let (x, y) = (random(rows * 7, &mut rng), random(rows * 3, &mut rng));
    let (tx, tx2, ty) = (gpu.upload(&x).unwrap(), gpu.upload(&x).unwrap(), gpu.upload(&y).unwrap());
    let bits = |net: &GpuMlp| {
        let m = net.download(gpu, &start).unwrap();
        m.layers.iter().flat_map(|l| l.w.iter().chain(&l.b).map(|v| v.to_bits())).collect::<Vec<_>>()
    };
    // Four steps, one submission each: the first three replays come from the first plan.
    let mut replayed = GpuMlp::new(gpu, &start, 1e-3, rows).unwrap();
    for _ in 0..4 {
        let mut rec = gpu.record();
        replayed.record_mse_step(&mut rec, &tx, &ty, None).unwrap();
        rec.submit();
    }
    // Four steps, two per submission.
    let mut paired = GpuMlp::new(gpu, &start, 1e-3, rows).unwrap();
    for _ in 0..2 {
        let mut rec = gpu.record();
        paired.record_mse_step(&mut rec, &tx, &ty, None).unwrap();
        paired.record_mse_step(&mut rec, &tx, &ty, None).unwrap();
        rec.submit();
    }
    // Four steps, each recorded op by op.
    let mut fresh = GpuMlp::new(gpu, &start, 1e-3, rows).unwrap();
    for k in 0..4 {
        let mut rec = gpu.record();
        fresh.record_mse_step(&mut rec, if k % 2 == 0 { &tx } else { &tx2 }, &ty, None).unwrap();
        rec.submit();
    }
    let want = bits(&fresh);
    assert_eq!(bits(&replayed), want, "replayed plan vs steps recorded afresh");
    assert_eq!(bits(&paired), want, "two steps in one submission");
    assert_ne!(want, bits(&GpuMlp::new(gpu, &start, 1e-3, rows).unwrap()), "the steps changed the weights");
}

/// BCQ's step on the device (VAE, both critics, actor and targets in one submission, the noise
/// drawn on the host in the CPU's order) follows the CPU's over 20 steps: the summed losses to
/// a small part of themselves and every network to a small part of the distance it moved; and a
/// mid-run checkpoint restored continues to the bytes of the run that was never interrupted.
#[test]
fn bcq_trains_on_the_device_as_on_the_cpu() {
    use cari::agents::Learner;
    use cari::agents::bcq::Bcq;
    let Some(_) = gpu() else { return };
    let cfg = small_bcq(32, 4, 8);
    let (obs, act, steps, half_at) = (5, 2, 20, 10);
    let mut rng = Rng::new(21);
    let batches = random_batches(steps, 32, obs, act, &mut rng);
    let stream = |k: usize| Rng::stream(9, "bcq-gpu-test", k as u64);
    let on_gpu = || Bcq::new(cfg.clone(), obs, act, 4).on_gpu(Gpu::open().unwrap()).unwrap();
    let (mut cpu, mut dev) = (Bcq::new(cfg.clone(), obs, act, 4), on_gpu());
    let mut cpu_loss = Vec::new();
    let (mut first, mut half) = (Vec::new(), cari::agents::learner::Tensors::new());
    for (k, b) in batches.iter().enumerate() {
        cpu_loss.push(Learner::step(&mut cpu, b, &mut stream(k)).unwrap());
        assert!(Learner::step(&mut dev, b, &mut stream(k)).unwrap().iter().all(|l| l.is_nan()));
        if k + 1 == half_at {
            first = Learner::sync(&mut dev).unwrap();
            Learner::put(&dev, &mut half);
        }
    }
    let last = Learner::sync(&mut dev).unwrap();
    assert!(Learner::sync(&mut dev).unwrap().is_empty(), "nothing new since the last sync");
    for (got, cpu) in [(&first, &cpu_loss[..half_at]), (&last, &cpu_loss[half_at..])] {
        assert!(cpu.iter().flatten().all(|v| v.is_finite()), "BCQ reports every loss every step");
        assert_sums_follow(Learner::loss_names(&dev), got, cpu);
    }
    let (a, b, start) = (state_of(&cpu), state_of(&dev), state_of(&Bcq::new(cfg.clone(), obs, act, 4)));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, c) in a.iter().filter(|(k, _)| !k.starts_with("adam")) {
        let (g, s) = (&b[k].data, &start[k].data);
        assert_follows(k, &c.data, g, s, 1e-4);
    }
    let mut resumed = on_gpu();
    Learner::take(&mut resumed, &half).unwrap();
    for (k, b) in batches.iter().enumerate().skip(half_at) {
        Learner::step(&mut resumed, b, &mut stream(k)).unwrap();
    }
    let again = Learner::sync(&mut resumed).unwrap();
    assert_same_bits(&state_of(&resumed), &b);
    let sums = |l: &[(f64, usize)]| l.iter().map(|(s, n)| (s.to_bits(), *n)).collect::<Vec<_>>();
    assert_eq!(sums(&again), sums(&last), "the same losses, summed the same way");
}

/// A BCQ training on the device acts there too (an evaluation's batched selection: decode,
/// perturb, score with Q1, keep the best of each state's candidates), choosing what the host
/// copy chooses from the same draws; the buffers made for 5 states serve 3, and 7 make new ones.
#[test]
fn bcq_acts_on_the_device_as_on_the_cpu() {
    use cari::agents::bcq::Bcq;
    use cari::agents::{Batch, Learner};
    let Some(_) = gpu() else { return };
    let cfg = small_bcq(16, 3, 12);
    let (obs, act) = (5, 2);
    let mut rng = Rng::new(22);
    let mut dev = Bcq::new(cfg.clone(), obs, act, 6).on_gpu(Gpu::open().unwrap()).unwrap();
    for k in 0..3 {
        let mut b = Batch::with_capacity(16, obs, act);
        for _ in 0..16 {
            let (s, a, s2) = (random(obs, &mut rng), random(act, &mut rng), random(obs, &mut rng));
            b.push(&s, &a, rng.range(-1.0, 1.0) as f32, &s2, 1.0);
        }
        Learner::step(&mut dev, &b, &mut Rng::stream(1, "act-test", k)).unwrap();
    }
    Learner::sync(&mut dev).unwrap();
    let mut t = cari::agents::learner::Tensors::new();
    Learner::put_policy(&dev, &mut t);
    let mut host = Bcq::new(cfg.clone(), obs, act, 0);
    Learner::take_policy(&mut host, &t).unwrap();
    for states in [5usize, 3, 7] {
        let o: Vec<Vec<f32>> = (0..states).map(|_| random(obs, &mut rng)).collect();
        let o: Vec<&[f32]> = o.iter().map(|x| &x[..]).collect();
        let streams = |k: u64| (0..states as u64).map(|i| Rng::stream(k, "act", i)).collect::<Vec<_>>();
        let (mut r1, mut r2) = (streams(states as u64), streams(states as u64));
        let got = dev.select_many(&o, &mut r1.iter_mut().collect::<Vec<_>>());
        let want = host.select_many(&o, &mut r2.iter_mut().collect::<Vec<_>>());
        assert_eq!(got.len(), states);
        for (g, w) in got.iter().zip(&want) {
            assert!(g.iter().zip(w).all(|(a, b)| (a - b).abs() <= 1e-5), "{states} states: device {g:?}, host {w:?}");
        }
        assert_eq!(r1.iter().map(|r| r.state()).collect::<Vec<_>>(), r2.iter().map(|r| r.state()).collect::<Vec<_>>());
    }
}

/// The rollout-policy fit on the device (`Cvae::train_on`: the CPU loop's batches and noise,
/// each step one submission, the losses summed there and read at each log point) follows the
/// CPU fit: every logged loss to a small part of itself and every weight to a small part of how
/// far it moved; and a fit resumed from its checkpoint ends with the uninterrupted one's bytes.
#[test]
fn the_cvae_fits_on_the_device_as_on_the_cpu() {
    use cari::models::Checkpointing;
    use cari::models::cvae::{Cvae, CvaeConfig};
    let Some(_) = gpu() else { return };
    let (obs, act, n) = (6, 3, 500);
    let mut rng = Rng::new(23);
    let (s, a) = (random(n * obs, &mut rng), random(n * act, &mut rng));
    let cfg = CvaeConfig { hidden: 32, batch: 40, steps: 40, ..Default::default() };
    let fresh = || Cvae::new(cfg.clone(), obs, act, 8);
    let (mut cpu, mut dev) = (fresh(), fresh());
    let c = cpu.train(&s, &a, 3, 10, None, |_, _| {}).unwrap();
    let d = dev.train_on(Some(Gpu::open().unwrap()), &s, &a, 3, 10, None, |_, _| {}).unwrap();
    assert_eq!(c.log.len(), 4);
    for ((cs, cl), (ds, dl)) in c.log.iter().zip(&d.log) {
        assert_eq!(cs, ds);
        for (what, x, y) in [("recon", cl.recon, dl.recon), ("kl", cl.kl, dl.kl)] {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1e-3), "step {cs} {what}: CPU {x}, device {y}");
        }
    }
    let start = fresh();
    for (k, ((c, g), s0)) in cpu.layers.iter().zip(&dev.layers).zip(&start.layers).enumerate() {
        assert_follows(&format!("layer {k}"), &c.w, &g.w, &s0.w, 1e-4);
    }
    // Stopped after 30 steps (its last checkpoint: the log point at 20), then resumed to 40.
    let dir = std::env::temp_dir().join(format!("cari-cvae-gpu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("state.safetensors");
    let ckpt = Checkpointing { file: &file, every_s: 0.0 };
    let mut part = Cvae::new(CvaeConfig { steps: 30, ..cfg.clone() }, obs, act, 8);
    part.train_on(Some(Gpu::open().unwrap()), &s, &a, 3, 10, Some(&ckpt), |_, _| {}).unwrap();
    let mut resumed = fresh();
    let r = resumed.train_on(Some(Gpu::open().unwrap()), &s, &a, 3, 10, Some(&ckpt), |_, _| {}).unwrap();
    assert_eq!(r.resumed_at, Some(20), "resumed from the log point at 20");
    let bits = |v: &Cvae| v.layers.iter().flat_map(|l| l.w.iter().chain(&l.b).map(|x| x.to_bits())).collect::<Vec<_>>();
    assert_eq!(bits(&resumed), bits(&dev), "resumed vs uninterrupted");
    let logs = |f: &cari::models::cvae::CvaeFit| {
        f.log.iter().map(|(s, l)| (*s, l.recon.to_bits(), l.kl.to_bits())).collect::<Vec<_>>()
    };
    assert_eq!(logs(&r), logs(&d), "the same log");
    std::fs::remove_dir_all(&dir).ok();
}

/// The dynamics ensemble's fit on the device (every member's step and the bounds' update in one
/// submission; holdout, early stopping and elites on the host) follows the CPU fit for each
/// context kind: every epoch's training loss and holdout MSE to a small part of themselves and
/// every weight to a small part of how far it moved; and a fit resumed from its checkpoint ends
/// with the uninterrupted one's bytes.
#[test]
fn the_ensemble_fits_on_the_device_as_on_the_cpu() {
    use cari::models::Checkpointing;
    use cari::models::ensemble::{Context, Ensemble, EnsembleConfig};
    let Some(_) = gpu() else { return };
    for (context, history) in [(Context::None, 0), (Context::Linear, 0), (Context::History, 4)] {
        let (inp, out, n) = (5 + history, 4, 300);
        let mut rng = Rng::new(24);
        let x = random(n * inp, &mut rng);
        let y: Vec<f32> =
            (0..n * out).map(|i| x[(i / out) * inp + i % out] * 0.5 + rng.range(-0.1, 0.1) as f32).collect();
        let cfg = EnsembleConfig {
            members: 3,
            elites: 2,
            hidden: vec![16, 16],
            hidden_decay: vec![2.5e-5, 5e-5],
            context,
            context_dim: 6,
            history_width: history,
            batch: 64,
            max_epochs: 3,
            patience: 100,
            ..Default::default()
        };
        let fresh = || Ensemble::new(cfg.clone(), inp, out, 2).unwrap();
        let (mut cpu, mut dev) = (fresh(), fresh());
        let c = cpu.train(&x, &y, 5, None, |_| {}).unwrap();
        let d = dev.train_on(Some(Gpu::open().unwrap()), &x, &y, 5, None, |_| {}).unwrap();
        assert_eq!(c.log.len(), d.log.len(), "{context:?}");
        for (ce, de) in c.log.iter().zip(&d.log) {
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * a.abs().max(1e-3);
            assert!(
                close(ce.train_loss, de.train_loss),
                "{context:?} epoch {}: train loss CPU {} device {}",
                ce.epoch,
                ce.train_loss,
                de.train_loss
            );
            for (a, b) in ce.holdout_mse.iter().zip(&de.holdout_mse) {
                assert!(close(*a, *b), "{context:?} epoch {}: holdout CPU {a} device {b}", ce.epoch);
            }
        }
        let start = fresh();
        for (m, ((cm, dm), sm)) in cpu.members.iter().zip(&dev.members).zip(&start.members).enumerate() {
            for (k, ((cl, dl), sl)) in cm.layers().iter().zip(dm.layers()).zip(sm.layers()).enumerate() {
                assert_follows(&format!("{context:?} member {m} layer {k}"), &cl.w, &dl.w, &sl.w, 1e-3);
            }
        }
        assert_follows(&format!("{context:?} max_logvar"), &cpu.max_logvar, &dev.max_logvar, &start.max_logvar, 1e-3);
        // Two epochs with a checkpoint after each, then a fit that resumes to the third.
        let dir = std::env::temp_dir().join(format!("cari-ens-gpu-{}-{context:?}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("state.safetensors");
        let ckpt = Checkpointing { file: &file, every_s: 0.0 };
        let mut part = Ensemble::new(EnsembleConfig { max_epochs: 2, ..cfg.clone() }, inp, out, 2).unwrap();
        part.train_on(Some(Gpu::open().unwrap()), &x, &y, 5, Some(&ckpt), |_| {}).unwrap();
        let mut resumed = fresh();
        resumed.train_on(Some(Gpu::open().unwrap()), &x, &y, 5, Some(&ckpt), |_| {}).unwrap();
        let bits = |e: &Ensemble| {
            e.members
                .iter()
                .flat_map(|m| {
                    m.layers().into_iter().flat_map(|l| l.w.iter().chain(&l.b).map(|v| v.to_bits())).collect::<Vec<_>>()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&resumed), bits(&dev), "{context:?}: resumed vs uninterrupted");
        assert_eq!(resumed.elites, dev.elites);
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// TD3+BC's step on the device (target with policy smoothing, both critics, and every second
/// step the actor with λ from the batch's |Q| and the target updates, in one submission) follows
/// the CPU's over 20 steps: loss sums (the actor's over its own steps) to a small part of
/// themselves, every network to a small part of how far it moved; a resumed run equals the
/// uninterrupted one bit for bit.
#[test]
fn td3bc_trains_on_the_device_as_on_the_cpu() {
    use cari::agents::Learner;
    use cari::agents::td3bc::{Td3Bc, Td3BcConfig};
    let Some(_) = gpu() else { return };
    let cfg = Td3BcConfig { hidden: vec![24, 16], batch: 32, ..Default::default() };
    let (obs, act, steps, half_at) = (5, 2, 20, 10);
    let mut rng = Rng::new(25);
    let batches = random_batches(steps, 32, obs, act, &mut rng);
    let stream = |k: usize| Rng::stream(10, "td3bc-gpu-test", k as u64);
    let on_gpu = || Td3Bc::new(cfg.clone(), obs, act, 4).on_gpu(Gpu::open().unwrap()).unwrap();
    let (mut cpu, mut dev) = (Td3Bc::new(cfg.clone(), obs, act, 4), on_gpu());
    let mut cpu_loss = Vec::new();
    let (mut first, mut half) = (Vec::new(), cari::agents::learner::Tensors::new());
    for (k, b) in batches.iter().enumerate() {
        cpu_loss.push(cpu.step(b, &mut stream(k)).unwrap());
        assert!(dev.step(b, &mut stream(k)).unwrap().iter().all(|l| l.is_nan()));
        if k + 1 == half_at {
            first = dev.sync().unwrap();
            dev.put(&mut half);
        }
    }
    let last = dev.sync().unwrap();
    for (got, cpu) in [(&first, &cpu_loss[..half_at]), (&last, &cpu_loss[half_at..])] {
        assert_sums_follow(Learner::loss_names(&dev), got, cpu);
    }
    let (a, b, start) = (state_of(&cpu), state_of(&dev), state_of(&Td3Bc::new(cfg.clone(), obs, act, 4)));
    for (k, c) in a.iter().filter(|(k, _)| !k.starts_with("adam") && !k.starts_with("norm")) {
        assert_follows(k, &c.data, &b[k].data, &start[k].data, 1e-4);
    }
    let mut resumed = on_gpu();
    resumed.take(&half).unwrap();
    for (k, bt) in batches.iter().enumerate().skip(half_at) {
        resumed.step(bt, &mut stream(k)).unwrap();
    }
    let again = resumed.sync().unwrap();
    assert_same_bits(&state_of(&resumed), &b);
    let sums = |l: &[(f64, usize)]| l.iter().map(|(s, n)| (s.to_bits(), *n)).collect::<Vec<_>>();
    assert_eq!(sums(&again), sums(&last));
    // A `take` over device steps not yet synced drops them, sums included: the next sync has
    // nothing to report, and training goes on from what was taken as if they never ran.
    let mut dropped = on_gpu();
    dropped.step(&batches[0], &mut stream(0)).unwrap();
    dropped.take(&half).unwrap();
    assert!(dropped.sync().unwrap().is_empty());
    for (k, bt) in batches.iter().enumerate().skip(half_at) {
        dropped.step(bt, &mut stream(k)).unwrap();
    }
    assert_eq!(sums(&dropped.sync().unwrap()), sums(&last));
    assert_same_bits(&state_of(&dropped), &b);
}

/// IQL's step on the device (the value net's expectile step, the actor's advantage-weighted step
/// with its log-stds, both critics on the scaled reward plus γ·V(s′), the target updates, in one
/// submission) follows the CPU's over 20 steps of a cosine-decayed actor rate and a reward scale
/// of 2.5, one log-std outside its clamp: loss sums to a small part of themselves, every network
/// and the log-stds to a small part of how far they moved; a resumed run equals the uninterrupted one bit for bit.
#[test]
fn iql_trains_on_the_device_as_on_the_cpu() {
    use cari::agents::Learner;
    use cari::agents::iql::{Iql, IqlConfig};
    let Some(_) = gpu() else { return };
    let cfg = IqlConfig { hidden: vec![24, 16], batch: 32, ..Default::default() };
    let (obs, act, steps, half_at) = (5, 2, 20, 10);
    let mut rng = Rng::new(26);
    let batches = random_batches(steps, 32, obs, act, &mut rng);
    // Two episodes whose returns differ by 400: IQL's reward factor 1000 / 400.
    let mut real = cari::data::Transitions { obs_dim: obs, act_dim: act, ..Default::default() };
    real.rewards = vec![100.0, 500.0];
    real.episode = vec![0, 1];
    // One log-std below its clamp: it gets no gradient on either.
    let fresh = || {
        let mut l = Iql::new(cfg.clone(), obs, act, 4);
        l.prepare(&real, steps);
        let mut t = cari::agents::learner::Tensors::new();
        l.put(&mut t);
        t.get_mut("actor.log_std").unwrap().data = vec![-6.0, 0.3];
        l.take(&t).unwrap();
        l
    };
    let on_gpu = || fresh().on_gpu(Gpu::open().unwrap()).unwrap();
    let (mut cpu, mut dev) = (fresh(), on_gpu());
    let mut cpu_loss = Vec::new();
    let (mut first, mut half) = (Vec::new(), cari::agents::learner::Tensors::new());
    for (k, b) in batches.iter().enumerate() {
        cpu_loss.push(cpu.step(b, &mut Rng::new(0)).unwrap());
        assert!(dev.step(b, &mut Rng::new(0)).unwrap().iter().all(|l| l.is_nan()));
        if k + 1 == half_at {
            first = dev.sync().unwrap();
            dev.put(&mut half);
        }
    }
    let last = dev.sync().unwrap();
    for (got, cpu) in [(&first, &cpu_loss[..half_at]), (&last, &cpu_loss[half_at..])] {
        assert!(cpu.iter().flatten().all(|v| v.is_finite()), "IQL reports every loss every step");
        assert_sums_follow(Learner::loss_names(&dev), got, cpu);
    }
    let (a, b, start) = (state_of(&cpu), state_of(&dev), state_of(&fresh()));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, c) in a.iter().filter(|(k, _)| !k.starts_with("adam")) {
        assert_follows(k, &c.data, &b[k].data, &start[k].data, 1e-4);
    }
    assert_eq!(a["adam.log_std.t"].data, b["adam.log_std.t"].data);
    let mut resumed = on_gpu();
    resumed.take(&half).unwrap();
    for bt in &batches[half_at..] {
        resumed.step(bt, &mut Rng::new(0)).unwrap();
    }
    let again = resumed.sync().unwrap();
    assert_same_bits(&state_of(&resumed), &b);
    let sums = |l: &[(f64, usize)]| l.iter().map(|(s, n)| (s.to_bits(), *n)).collect::<Vec<_>>();
    assert_eq!(sums(&again), sums(&last));
}

/// SAC's update on the device (target with a fresh a′ ~ π, both critics, the actor through the
/// lower critic, the temperature, the target updates, in one submission) follows the CPU's over
/// 20 updates: the last update's statistics to a small part of themselves, every network and
/// log α to a small part of how far they moved; its actions (the actor's pass on the device,
/// sampled on the host) are the CPU's to rounding; a resumed run equals the uninterrupted one
/// bit for bit.
#[test]
fn sac_updates_on_the_device_as_on_the_cpu() {
    use cari::agents::sac::{Sac, SacConfig, SacLog};
    let Some(_) = gpu() else { return };
    let cfg = SacConfig { hidden: 24, batch: 32, init_alpha: 0.3, ..Default::default() };
    let (obs, act, steps, half_at) = (5, 2, 20, 10);
    let mut rng = Rng::new(27);
    let batches = random_batches(steps, 32, obs, act, &mut rng);
    let on_gpu = || {
        let mut s = Sac::new(cfg.clone(), obs, act, 4);
        s.use_gpu(Gpu::open().unwrap()).unwrap();
        s
    };
    let (mut cpu, mut dev) = (Sac::new(cfg.clone(), obs, act, 4), on_gpu());
    let (mut r_cpu, mut r_dev) = (Rng::new(5), Rng::new(5));
    let (mut cpu_log, mut half) = (SacLog::default(), std::collections::BTreeMap::new());
    for (k, b) in batches.iter().enumerate() {
        cpu_log = cpu.update(b, &mut r_cpu).unwrap();
        assert!(dev.update(b, &mut r_dev).unwrap().critic_loss.is_nan());
        if k + 1 == half_at {
            assert!(dev.sync().unwrap().is_some());
            dev.put(&mut half);
        }
    }
    let s: Vec<f32> = random(3 * obs, &mut rng);
    let (a_cpu, a_dev) =
        (cpu.sample_actions(&s, 3, &mut Rng::new(8)).unwrap(), dev.sample_actions(&s, 3, &mut Rng::new(8)).unwrap());
    for (x, y) in a_cpu.iter().zip(&a_dev) {
        assert!((x - y).abs() < 1e-5, "actions: CPU {a_cpu:?}, device {a_dev:?}");
    }
    let got = dev.sync().unwrap().expect("updates since the last sync");
    assert!(dev.sync().unwrap().is_none(), "nothing new");
    for (name, c, d) in [
        ("critic_loss", cpu_log.critic_loss, got.critic_loss),
        ("actor_loss", cpu_log.actor_loss, got.actor_loss),
        ("alpha", cpu_log.alpha, got.alpha),
        ("entropy", cpu_log.entropy, got.entropy),
        ("q_mean", cpu_log.q_mean, got.q_mean),
    ] {
        assert!((c - d).abs() <= 1e-5 * c.abs().max(1e-2), "{name}: device {d}, CPU {c}");
    }
    let tensors = |l: &Sac| {
        let mut t = std::collections::BTreeMap::new();
        l.put(&mut t);
        t
    };
    let (a, b, start) = (tensors(&cpu), tensors(&dev), tensors(&Sac::new(cfg.clone(), obs, act, 4)));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, c) in a.iter().filter(|(k, _)| !k.starts_with("adam")) {
        assert_follows(k, &c.data, &b[k].data, &start[k].data, 1e-4);
    }
    assert_eq!(a["adam.alpha.t"].data, b["adam.alpha.t"].data);
    let mut resumed = on_gpu();
    resumed.take(&half, true).unwrap();
    let mut r = Rng::new(5);
    for bt in &batches[..half_at] {
        // The update stream where the first run was at its half.
        for _ in 0..2 * bt.rows() * act {
            r.normal();
        }
    }
    for bt in &batches[half_at..] {
        resumed.update(bt, &mut r).unwrap();
    }
    let again = resumed.sync().unwrap().unwrap();
    assert_same_bits(&tensors(&resumed), &b);
    assert_eq!(format!("{again:?}"), format!("{got:?}"));
}

/// Nets stacked side by side (`GpuNet::members`: one batched GEMM per layer, one dispatch per
/// elementwise op for all of them, each member's bias its own) train exactly as each one alone:
/// three steps of three swish members give every member's weights, biases and Adam moments the
/// bits of the same member trained by itself.
#[test]
fn stacked_members_train_bit_for_bit_as_each_one_alone() {
    use cari::nn::gpu::{GpuNet, Moments};
    let Some(g) = gpu() else { return };
    let (k, rows, widths) = (3, 20, [5, 12, 7, 4]);
    let mut rng = Rng::new(28);
    let nets: Vec<Mlp> = (0..k).map(|_| Mlp::new(&widths, Activation::Swish, Activation::Linear, &mut rng)).collect();
    let data: Vec<Vec<(Vec<f32>, Vec<f32>)>> =
        (0..3).map(|_| (0..k).map(|_| (random(rows * 5, &mut rng), random(rows * 4, &mut rng))).collect()).collect();
    let adams: Vec<cari::nn::Adam> = nets.iter().map(|n| cari::nn::Adam::new(1e-3, &n.sizes())).collect();
    // One step: forward, each member's MSE gradient 2·(o − y)/(rows·out) on the host, backward,
    // Adam; `x`, `y` member after member.
    let step = |net: &mut GpuNet, acts: &cari::nn::gpu::Acts, x: &[f32], y: &[f32]| {
        let (tx, dy) = (g.upload(x).unwrap(), g.zeros(y.len()).unwrap());
        let mut rec = g.record();
        net.record_adam_consts(&mut rec).unwrap();
        net.record_forward(&mut rec, acts, &tx).unwrap();
        rec.submit();
        let out = g.download(acts.output()).unwrap();
        let d: Vec<f32> = out.iter().zip(y).map(|(o, t)| 2.0 * (o - t) / (rows * 4) as f32).collect();
        g.write(&dy, &d).unwrap();
        let mut rec = g.record();
        net.record_backward(&mut rec, acts, &tx, &dy, true, false).unwrap();
        net.record_adam_ops(&mut rec).unwrap();
        rec.submit();
    };
    let layers: Vec<&[Dense]> = nets.iter().map(|n| &n.layers[..]).collect();
    let moments: Vec<Moments> = adams.iter().map(Moments::of).collect();
    let mut stack = GpuNet::members(g, &layers, &moments, 1e-3).unwrap();
    let sacts = stack.acts(g, rows).unwrap();
    for batch in &data {
        let x: Vec<f32> = batch.iter().flat_map(|(x, _)| x.clone()).collect();
        let y: Vec<f32> = batch.iter().flat_map(|(_, y)| y.clone()).collect();
        step(&mut stack, &sacts, &x, &y);
    }
    let mut got: Vec<Vec<Dense>> = nets.iter().map(|n| n.layers.clone()).collect();
    let mut views: Vec<&mut [Dense]> = got.iter_mut().map(|l| &mut l[..]).collect();
    stack.read_members(g, &mut views).unwrap();
    let got_m = stack.read_member_moments(g).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for i in 0..k {
        let mut one = GpuNet::trainable(g, &nets[i].layers, &moments[i], 1e-3).unwrap();
        let acts = one.acts(g, rows).unwrap();
        for batch in &data {
            step(&mut one, &acts, &batch[i].0, &batch[i].1);
        }
        let mut alone = nets[i].layers.clone();
        one.read_weights(g, &mut alone).unwrap();
        for (l, (a, b)) in alone.iter().zip(&got[i]).enumerate() {
            assert_eq!(bits(&a.w), bits(&b.w), "member {i} layer {l} weights");
            assert_eq!(bits(&a.b), bits(&b.b), "member {i} layer {l} bias");
        }
        let m = one.read_moments(g).unwrap();
        assert_eq!(m.t, got_m[i].t);
        for (a, b) in m.m.iter().chain(&m.v).zip(got_m[i].m.iter().chain(&got_m[i].v)) {
            assert_eq!(bits(a), bits(b), "member {i} moments");
        }
    }
    assert!(GpuNet::members(g, &layers[..2], &moments, 1e-3).is_err(), "members and optimisers must agree");
}
