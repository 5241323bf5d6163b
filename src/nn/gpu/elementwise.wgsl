// Elementwise kernels of a dense layer's training step, each a port of its CPU loop
// (`nn::dense::activate_train`, `Dense::backward`, `nn::Adam::step`) with the same formulas, so a
// result differs from the CPU's only by the device's rounding (fma contraction), not by method.
struct Params {
    // The element count (col_sum: the group count).
    len: u32,
    // act_forward: 0 linear, 1 swish, 2 relu, 3 tanh. col_sum: the row count.
    mode: u32,
    // col_sum: the column count, and 1 to add to `y` (0: overwrite it).
    cols: u32,
    accumulate: u32,
    // mse_grad: the scale in `step`. adam: β₁, 1 − β₁, β₂, 1 − β₂ rounded to f32 on
    // the host as the CPU's are (a shader constant `1.0 - 0.9` would be folded exactly, to
    // another f32); its step constants are in `c`.
    step: f32,
    eps: f32,
    b1: f32,
    nb1: f32,
    b2: f32,
    nb2: f32,
    _pad2: f32,
    _pad3: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> z: array<f32>;
@group(0) @binding(4) var<storage, read_write> w: array<f32>;
// adam: its step constants (step, eps), from a tensor, so a replayed step's bind groups stay
// the same while the constants change every update.
@group(0) @binding(5) var<storage, read_write> c: array<f32>;

fn index(wg: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wg.y * nwg.x + wg.x) * 256u + lid.x;
}

// `nn::dense::exp_fast`: e^x as 2^round(t)·P(t − round(t)), t = x·log2(e), with its polynomial.
fn exp_fast(x: f32) -> f32 {
    let t = clamp(x, -87.0, 88.0) * 1.442695;
    let n = round(t);
    let f = t - n;
    let q = 1.0 + f * (0.6931472 + f * (0.2402265 + f * (0.05550411 + f * (0.009618129 + f * (0.0013333558 + f * 0.0001540353)))));
    return q * bitcast<f32>(u32(i32(n) + 127) << 23u);
}

fn sigmoid_fast(x: f32) -> f32 {
    return 1.0 / (1.0 + exp_fast(-x));
}

// x: z in, act(z) out; y: act'(z) (not written for linear).
@compute @workgroup_size(256)
fn act_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) {
        return;
    }
    let v = x[i];
    switch p.mode {
        case 1u: {
            let s = sigmoid_fast(v);
            y[i] = s * (1.0 + v * (1.0 - s));
            x[i] = v * s;
        }
        case 2u: {
            if (v > 0.0) {
                y[i] = 1.0;
            } else {
                y[i] = 0.0;
                x[i] = 0.0;
            }
        }
        case 3u: {
            let t = 2.0 * sigmoid_fast(2.0 * v) - 1.0;
            y[i] = 1.0 - t * t;
            x[i] = t;
        }
        default: {}
    }
}

// x: dh in, dz = dh·act'(z) out; y: act'(z).
@compute @workgroup_size(256)
fn act_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.len) {
        x[i] = x[i] * y[i];
    }
}

// y[j] (+)= Σ_r x[r·cols + j], rows summed in order onto 0 (or y[j]) as the CPU's bias gradient
// does, bit for bit.
@compute @workgroup_size(256)
fn col_sum(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let j = index(wg, nwg, lid);
    if (j >= p.len * p.cols) {
        return;
    }
    // Group g (len: the group count) sums its own rows: x[g][r][c] into y[g][c].
    let g = j / p.cols;
    let c = j % p.cols;
    let base = g * p.mode * p.cols + c;
    var s = 0.0;
    if (p.accumulate != 0u) {
        s = y[j];
    }
    for (var r = 0u; r < p.mode; r++) {
        s = s + x[base + r * p.cols];
    }
    y[j] = s;
}

// One Adam update: x params, y grads, z first moments, w second moments, c = (step, eps).
@compute @workgroup_size(256)
fn adam(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) {
        return;
    }
    let g = y[i];
    let m = p.b1 * z[i] + p.nb1 * g;
    let v = p.b2 * w[i] + p.nb2 * g * g;
    z[i] = m;
    w[i] = v;
    x[i] = x[i] - c[0] * m / (sqrt(v) + c[1]);
}

// The MSE loss's output gradient, `Mlp::mse_step`'s 2·(p − t)·scale: x predictions, y targets,
// z the gradient; `step` holds scale = 1 / (rows · outputs).
@compute @workgroup_size(256)
fn mse_grad(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.len) {
        z[i] = 2.0 * (x[i] - y[i]) * p.step;
    }
}
