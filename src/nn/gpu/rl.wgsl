// Kernels an offline-RL step needs around its GEMMs: column copies that build a network's input
// ([s, a], [s, z]), Polyak averaging, the CVAE's reparameterisation and its latent gradient,
// BCQ's perturbation and its gradient, the soft clipped double-Q target, TD3+BC's and IQL's
// actor and value terms, and loss sums kept on the device. Each ports its CPU loop
// (`agents::bcq::Bcq::step`, `models::cvae::Cvae::grad`, `agents::iql`, `nn::mlp::Mlp::soft_update`) with the same formulas and the same order of every sum, so a
// result differs from the CPU's by rounding only.
struct Params {
    // Rows of the operation (or the element count of lerp and loss_sum).
    rows: u32,
    // Columns each row moves or holds (copy_cols, perturb: the width; latent, heads_grad: the
    // latent width; target: actions per state).
    width: u32,
    // Source row stride and first column (copy_cols, heads_grad: the gradient's stride and the
    // latent's first column); loss_sum: the mode.
    sc: u32,
    s0: u32,
    // Destination row stride and first column; loss_sum: the slot and the count slot
    // (0xffffffff: none).
    dc: u32,
    d0: u32,
    _pad0: u32,
    _pad1: u32,
    // lerp: τ, 1 − τ (rounded on the host as the CPU's); perturb: φ; target: λ, 1 − λ, γ;
    // heads_grad: the KL term's scale; loss_sum: the scale.
    f0: f32,
    f1: f32,
    f2: f32,
    f3: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> z: array<f32>;
@group(0) @binding(4) var<storage, read_write> w: array<f32>;
@group(0) @binding(5) var<storage, read_write> v: array<f32>;

fn index(wg: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wg.y * nwg.x + wg.x) * 256u + lid.x;
}

// y[r·dc + d0 + j] = x[r·sc + s0 + j] for j < width.
@compute @workgroup_size(256)
fn copy_cols(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.rows * p.width) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    y[r * p.dc + p.d0 + j] = x[r * p.sc + p.s0 + j];
}

// Target nets: x ← τ·y + (1 − τ)·x over `rows` values (`Mlp::soft_update`).
@compute @workgroup_size(256)
fn lerp(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.rows) {
        x[i] = p.f0 * y[i] + p.f1 * x[i];
    }
}

// The CVAE's reparameterisation: x the encoder heads [rows, 2·l] (μ, then raw log σ), y the
// noise [rows, l]; z[r·dc + d0 + k] = μ + exp(clamp(log σ, −4, 15))·ε.
@compute @workgroup_size(256)
fn latent(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let l = p.width;
    if (i >= p.rows * l) {
        return;
    }
    let r = i / l;
    let k = i % l;
    let mu = x[r * 2u * l + k];
    let ls = clamp(x[r * 2u * l + l + k], -4.0, 15.0);
    z[r * p.dc + p.d0 + k] = mu + exp(ls) * y[i];
}

// The encoder heads' gradient: x the heads, y the noise, z the decoder's input gradient
// [rows, sc] with the latent's columns from s0; w[r·2l + k] = dz + ks·μ and
// w[r·2l + l + k] = (dz·ε·σ + ks·(σ² − 1)) where log σ was inside its clamp, else 0
// (`Cvae::grad`; ks = KL weight / (rows·l) in f0).
@compute @workgroup_size(256)
fn heads_grad(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let l = p.width;
    if (i >= p.rows * l) {
        return;
    }
    let r = i / l;
    let k = i % l;
    let mu = x[r * 2u * l + k];
    let raw = x[r * 2u * l + l + k];
    let sd = exp(clamp(raw, -4.0, 15.0));
    let dz = z[r * p.sc + p.s0 + k];
    let ks = p.f0;
    w[r * 2u * l + k] = dz + ks * mu;
    var dls = dz * y[i] * sd + ks * (sd * sd - 1.0);
    if (!(raw >= -4.0 && raw <= 15.0)) {
        dls = 0.0;
    }
    w[r * 2u * l + l + k] = dls;
}

// BCQ's perturbed action: x the actions [rows, width], y the actor's output;
// z[r·dc + d0 + j] = clamp(a + φ·o, −1, 1).
@compute @workgroup_size(256)
fn perturb(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.rows * p.width) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    z[r * p.dc + p.d0 + j] = clamp(x[i] + p.f0 * y[i], -1.0, 1.0);
}

// Its gradient at the actor's output: x the actions, y the actor's output, z the critic's input
// gradient [rows, sc] with the action's columns from s0; w = 0 where |a + φ·o| ≥ 1 (the clamp
// holds), else φ·dQ/da.
@compute @workgroup_size(256)
fn perturb_grad(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.rows * p.width) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    let raw = x[i] + p.f0 * y[i];
    if (abs(raw) >= 1.0) {
        w[i] = 0.0;
    } else {
        w[i] = z[r * p.sc + p.s0 + j] * p.f0;
    }
}

// BCQ's critic target: x, y the target critics over `width` actions per state (rows·width
// values), z rewards, w not-done flags; v[i] = r + nd·γ·max_j(λ·min + (1 − λ)·max), the j in
// order from −∞ as the CPU's loop.
@compute @workgroup_size(256)
fn double_q_target(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.rows) {
        return;
    }
    // The CPU starts from −∞; the first term is the same maximum (and WGSL has no −∞ literal).
    var best = p.f0 * min(x[i * p.width], y[i * p.width]) + p.f1 * max(x[i * p.width], y[i * p.width]);
    for (var j = 1u; j < p.width; j++) {
        let a = x[i * p.width + j];
        let b = y[i * p.width + j];
        best = max(best, p.f0 * min(a, b) + p.f1 * max(a, b));
    }
    v[i] = z[i] + w[i] * p.f2 * best;
}

var<workgroup> part: array<f32, 256>;

// A loss summed on the device until the host reads it: z[slot] += scale · Σ term, and
// z[count] += 1 unless count is none. Terms over `rows` values, by mode (in sc):
// 0: (x − y)²; 1: x; 3: x²; 2: the CVAE's KL term −½·(1 + 2·ls − μ² − σ²) of heads x [·, 2·l]
// (l = width; rows counts latent values). One workgroup: each lane sums its stride in order,
// then a fixed tree, so one device and driver give the same bytes every run.
@compute @workgroup_size(256)
fn loss_sum(@builtin(local_invocation_id) lid: vec3<u32>) {
    var s = 0.0;
    for (var i = lid.x; i < p.rows; i += 256u) {
        switch p.sc {
            case 0u: {
                let d = x[i] - y[i];
                s = s + d * d;
            }
            case 1u: {
                s = s + x[i];
            }
            case 3u: {
                s = s + x[i] * x[i];
            }
            default: {
                let l = p.width;
                let r = i / l;
                let k = i % l;
                let mu = x[r * 2u * l + k];
                let ls = clamp(x[r * 2u * l + l + k], -4.0, 15.0);
                let sd = exp(ls);
                s = s - 0.5 * (1.0 + 2.0 * ls - mu * mu - sd * sd);
            }
        }
    }
    part[lid.x] = s;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h = h >> 1u) {
        if (lid.x < h) {
            part[lid.x] = part[lid.x] + part[lid.x + h];
        }
        workgroupBarrier();
    }
    if (lid.x == 0u) {
        z[p.dc] = z[p.dc] + part[0] * p.f0;
        if (p.d0 != 0xffffffffu) {
            z[p.d0] = z[p.d0] + 1.0;
        }
    }
}

// Acting: x the scores of `width` candidates per group (rows groups), y the candidates' rows
// [rows·width, sc] with the action block from s0, dc values wide; z[g·dc + j] = the block of the
// group's highest-scoring candidate, the first one on ties (the CPU's `max_by` order).
@compute @workgroup_size(256)
fn argmax_rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let g = index(wg, nwg, lid);
    if (g >= p.rows) {
        return;
    }
    var best = 0u;
    for (var j = 1u; j < p.width; j++) {
        if (x[g * p.width + j] > x[g * p.width + best]) {
            best = j;
        }
    }
    let row = g * p.width + best;
    for (var j = 0u; j < p.dc; j++) {
        z[g * p.dc + j] = y[row * p.sc + p.s0 + j];
    }
}

@group(0) @binding(6) var<storage, read_write> u: array<f32>;

// x += f0·y over `rows` values (a weight-decay gradient g += wd·w; a summed gradient).
@compute @workgroup_size(256)
fn axpy(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.rows) {
        x[i] = x[i] + p.f0 * y[i];
    }
}

// `nn::softplus`: x past 20, e^x below −20, else ln(1 + e^x) (with ln1p's accuracy near 0).
fn softplus(x: f32) -> f32 {
    if (x > 20.0) {
        return x;
    }
    let e = exp(x);
    if (x < -20.0) {
        return e;
    }
    let w = 1.0 + e;
    if (w == 1.0) {
        return e;
    }
    return log(w) * e / (w - 1.0);
}

fn sigmoid(x: f32) -> f32 {
    if (x >= 0.0) {
        return 1.0 / (1.0 + exp(-x));
    }
    let e = exp(x);
    return e / (1.0 + e);
}

// The ensemble's Gaussian NLL with soft log-variance bounds (`Ensemble::member_grad`), over
// rows·d values (width = d): x the heads [rows, 2d] (μ | raw log-variance), y the targets
// [rows, d], z the bounds [2d] (max | min); writes w = d/dheads [rows, 2d], v = each value's
// share of d/dbounds [rows, 2d], u = its loss term (e²·e^−lv + lv)·scale (scale = 1/(rows·d) in f0).
@compute @workgroup_size(256)
fn gauss_nll(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let d = p.width;
    if (i >= p.rows * d) {
        return;
    }
    let r = i / d;
    let k = i % d;
    let mx = z[k];
    let mn = z[d + k];
    let raw = x[r * 2u * d + d + k];
    let uu = mx - raw;
    let t = mx - softplus(uu);
    let lv = mn + softplus(t - mn);
    let inv = exp(-lv);
    let e = x[r * 2u * d + k] - y[i];
    let scale = p.f0;
    u[i] = (e * e * inv + lv) * scale;
    w[r * 2u * d + k] = 2.0 * e * inv * scale;
    let dlv = (1.0 - e * e * inv) * scale;
    let s_tm = sigmoid(t - mn);
    let s_u = sigmoid(uu);
    let dt = dlv * s_tm;
    w[r * 2u * d + d + k] = dt * s_u;
    v[r * 2u * d + k] = dt * (1.0 - s_u);
    v[r * 2u * d + d + k] = dlv * (1.0 - s_tm);
}

// TD3+BC's λ = α / max(mean|Q|, 1e-12) over the batch's `rows` values of x (Q1(s, π(s))), into
// y[0]; and the actor loss's first term −λ·mean Q added to z[slot] (dc). One workgroup, a fixed
// order, as loss_sum. α in f0.
var<workgroup> part_abs: array<f32, 256>;

// Sums `part` and `part_abs` (each lane's value at its index) over the workgroup into element
// 0 of each, by one fixed tree: a one-workgroup kernel's two sums in the same order every run.
// Called by every lane (its barriers need uniform control flow).
fn tree_sum2(i: u32) {
    workgroupBarrier();
    for (var h = 128u; h > 0u; h = h >> 1u) {
        if (i < h) {
            part[i] = part[i] + part[i + h];
            part_abs[i] = part_abs[i] + part_abs[i + h];
        }
        workgroupBarrier();
    }
}
@compute @workgroup_size(256)
fn td3bc_lambda(@builtin(local_invocation_id) lid: vec3<u32>) {
    var s = 0.0;
    var a = 0.0;
    for (var i = lid.x; i < p.rows; i += 256u) {
        s = s + x[i];
        a = a + abs(x[i]);
    }
    part[lid.x] = s;
    part_abs[lid.x] = a;
    tree_sum2(lid.x);
    if (lid.x == 0u) {
        let n = f32(p.rows);
        let lam = p.f0 / max(part_abs[0] / n, 1e-12);
        y[0] = lam;
        z[p.dc] = z[p.dc] - lam * part[0] / n;
    }
}

// TD3+BC's actor gradient at π (`agents::td3bc::actor_objective`): x the critic's input gradient
// [rows, sc] with the action block from s0 (scaled 1/rows), y π, z the data actions, w[0] λ;
// v[i] = −λ·dQ/dπ + 2·(π − a)/n over the rows·width values (n = rows·width).
@compute @workgroup_size(256)
fn td3bc_dpi(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let n = p.rows * p.width;
    if (i >= n) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    let diff = y[i] - z[i];
    v[i] = -w[0] * x[r * p.sc + p.s0 + j] + 2.0 * diff / f32(n);
}

// IQL's value step (`agents::iql::expectile_loss` with q = min of the target critics): x, y the
// target critics' Q of the data's actions, z V(s) [rows]; writes w = q = min(x, y),
// v = dL/dV = −2·ω·(q − V)/rows and u = the loss term ω·(q − V)², ω = τ where q ≥ V, else 1 − τ
// (τ in f0, 1 − τ in f1, rounded on the host as the CPU's).
@compute @workgroup_size(256)
fn iql_expectile(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i >= p.rows) {
        return;
    }
    let q = min(x[i], y[i]);
    let diff = q - z[i];
    var om = p.f0;
    if (diff < 0.0) {
        om = p.f1;
    }
    w[i] = q;
    v[i] = -2.0 * om * diff / f32(p.rows);
    u[i] = om * diff * diff;
}

// IQL's advantage weights: x q, y V(s) [rows]; z[i] = min(exp((q − V)·β), max) (β in f0, the
// clip in f1).
@compute @workgroup_size(256)
fn iql_weights(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.rows) {
        z[i] = min(exp((x[i] - y[i]) * p.f0), p.f1);
    }
}

// IQL's actor (`agents::iql::awr_loss`) over rows·width values: x the weights [rows], y μ
// [rows, width], z the data's actions, w the raw log-stds [width] (clamped to [f0, f1]); writes
// v = dL/dμ = −ω·(a − μ)/σ²/rows, and u [rows, 2·width]: columns 0..width the log-likelihood
// terms ω·(−½·z² − log σ − ½·ln 2π) (½·ln 2π in f2; the loss is −Σ/rows), columns width..2·width
// each value's share −ω·(z² − 1)/rows of dL/dlog σ, 0 where the raw log σ is outside its clamp
// (the clamp passes no gradient), so one column sum gives both.
@compute @workgroup_size(256)
fn iql_awr(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let n = p.width;
    if (i >= p.rows * n) {
        return;
    }
    let r = i / n;
    let j = i % n;
    let raw = w[j];
    let ls = clamp(raw, p.f0, p.f1);
    let var_ = exp(2.0 * ls);
    let om = x[r];
    let e = z[i] - y[i];
    let z2 = e * e / var_;
    let b = f32(p.rows);
    v[i] = -om * e / var_ / b;
    u[r * 2u * n + j] = om * (-0.5 * z2 - ls - p.f2);
    var d = -om * (z2 - 1.0) / b;
    if (!(raw >= p.f0 && raw <= p.f1)) {
        d = 0.0;
    }
    u[r * 2u * n + n + j] = d;
}

// tanh by the logistic function, finite for every input (WGSL's tanh may overflow to NaN).
fn tanh_safe(x: f32) -> f32 {
    return 2.0 * sigmoid(2.0 * x) - 1.0;
}

// SAC's tanh-squashed Gaussian (`agents::sac::Actor::sample_with`), one row per invocation: x the
// actor's output [rows, 2·width] (μ, then the raw log σ clamped to [f2, f3]), y the noise
// [rows, width]; z[r·dc + d0 + j] = tanh(u), u = μ + σ·ε, and w[r] = Σ_j (−½ε² − log σ − ½ln 2π
// − 2·(ln 2 − u − softplus(−2u))) in j's order (½ln 2π in f0, ln 2 in f1).
@compute @workgroup_size(256)
fn sac_sample(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let r = index(wg, nwg, lid);
    if (r >= p.rows) {
        return;
    }
    let l = p.width;
    var lp = 0.0;
    for (var j = 0u; j < l; j++) {
        let ls = clamp(x[r * 2u * l + l + j], p.f2, p.f3);
        let e = y[r * l + j];
        let u = x[r * 2u * l + j] + exp(ls) * e;
        lp = lp + (-0.5 * e * e - ls - p.f0 - 2.0 * (p.f1 - u - softplus(-2.0 * u)));
        z[r * p.dc + p.d0 + j] = tanh_safe(u);
    }
    w[r] = lp;
}

// SAC's soft target value: x, y the target critics at (s′, a′), z log π(a′|s′), w[0] log α;
// v[i] = min(x, y) − α·z (`double_q_target` then adds r + γ·nd·).
@compute @workgroup_size(256)
fn sac_soft_min(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    if (i < p.rows) {
        v[i] = min(x[i], y[i]) - exp(w[0]) * z[i];
    }
}

// SAC's actor sees the lower critic, Q1 on ties (as the CPU): x, y Q1, Q2 [rows]; z, w their
// input gradients [rows, sc] with the action block from s0; v[r·width + j] = the chosen dQ/da,
// u[r] = min Q.
@compute @workgroup_size(256)
fn sac_pick(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_id) lid: vec3<u32>) {
    let r = index(wg, nwg, lid);
    if (r >= p.rows) {
        return;
    }
    let use1 = x[r] <= y[r];
    for (var j = 0u; j < p.width; j++) {
        let k = r * p.sc + p.s0 + j;
        v[r * p.width + j] = select(w[k], z[k], use1);
    }
    u[r] = select(y[r], x[r], use1);
}

// SAC's actor gradient at its output (`Sac::update`) over rows·width values: x the output
// [rows, 2·width], y the noise, z the sampled actions (block d0 of rows dc wide), w dQ/da
// [rows, width], v[0] log α; u[r·2w + j] = du = (α·2a − dQ/da·(1 − a²))/rows and
// u[r·2w + w + j] = −α/rows + du·e^raw·ε where the raw log σ is inside [f2, f3], else 0.
@compute @workgroup_size(256)
fn sac_actor_grad(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = index(wg, nwg, lid);
    let l = p.width;
    if (i >= p.rows * l) {
        return;
    }
    let r = i / l;
    let j = i % l;
    let alpha = exp(v[0]);
    let inv = 1.0 / f32(p.rows);
    let a = z[r * p.dc + p.d0 + j];
    let du = inv * (alpha * 2.0 * a - w[i] * (1.0 - a * a));
    u[r * 2u * l + j] = du;
    let raw = x[r * 2u * l + l + j];
    var d = 0.0;
    if (raw >= p.f2 && raw <= p.f3) {
        d = -alpha * inv + du * exp(raw) * y[i];
    }
    u[r * 2u * l + l + j] = d;
}

// SAC's temperature and actor loss, one workgroup in a fixed order: x log π [rows], y min Q
// [rows], z[0] log α; w[0] = −(mean log π + H̄), the gradient of −log α·(log π + H̄) (H̄ in
// f0); v[dc] += α·mean log π − mean Q (the actor loss), v[d0] += −mean log π (the entropy).
@compute @workgroup_size(256)
fn sac_alpha(@builtin(local_invocation_id) lid: vec3<u32>) {
    var s = 0.0;
    var q = 0.0;
    for (var i = lid.x; i < p.rows; i += 256u) {
        s = s + x[i];
        q = q + y[i];
    }
    part[lid.x] = s;
    part_abs[lid.x] = q;
    tree_sum2(lid.x);
    if (lid.x == 0u) {
        let n = f32(p.rows);
        let mean_lp = part[0] / n;
        w[0] = -(mean_lp + p.f0);
        v[p.dc] = v[p.dc] + exp(z[0]) * mean_lp - part_abs[0] / n;
        v[p.d0] = v[p.d0] - mean_lp;
    }
}
