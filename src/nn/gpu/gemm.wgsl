// C = beta·C + op(A)·op(B) (+ bias[j] when flags bit 2), row-major, for `batch` independent
// products (workgroup_id.z; the ensemble's members) at element strides sa, sb, sc (and n for
// the bias: product z adds bias[z·n + j]).
// Every output element is one fma chain over p = 0..k in order, so its bits do not depend on
// the tiling, the workgroup count or the batch: the same device and driver give the same bytes.
struct Params {
    m: u32,
    k: u32,
    n: u32,
    // bit 0: A is stored [k, m] (use its transpose); bit 1: B is stored [n, k]; bit 2: add bias.
    flags: u32,
    beta: f32,
    sa: u32,
    sb: u32,
    sc: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;

// Tiles stored depth-major: sa[q * TM + i], sb[q * TN + j].
var<workgroup> sa: array<f32, 1024>;
var<workgroup> sb: array<f32, 1024>;

fn load_a(base: u32, i: u32, q: u32) -> f32 {
    if (i >= p.m || q >= p.k) {
        return 0.0;
    }
    if ((p.flags & 1u) != 0u) {
        return a[base + q * p.m + i];
    }
    return a[base + i * p.k + q];
}

fn load_b(base: u32, q: u32, j: u32) -> f32 {
    if (q >= p.k || j >= p.n) {
        return 0.0;
    }
    if ((p.flags & 2u) != 0u) {
        return b[base + j * p.k + q];
    }
    return b[base + q * p.n + j];
}

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row0 = wg.y * TM;
    let col0 = wg.x * TN;
    let ba = wg.z * p.sa;
    let bb = wg.z * p.sb;
    let bc = wg.z * p.sc;
    let bz = wg.z * p.n;
    // Thread (x, y) owns rows row0 + y + 16r and columns col0 + x + 16s, r, s in 0..4.
    var acc: array<f32, 16>;
    for (var e = 0u; e < 16u; e++) {
        acc[e] = 0.0;
    }
    for (var t = 0u; t < p.k; t += TK) {
        for (var e = 0u; e < 4u; e++) {
            let idx = li + e * 256u;
            let ia = idx % TM;
            let qa = idx / TM;
            sa[qa * TM + ia] = load_a(ba, row0 + ia, t + qa);
            let jb = idx % TN;
            let qb = idx / TN;
            sb[qb * TN + jb] = load_b(bb, t + qb, col0 + jb);
        }
        workgroupBarrier();
        // Depth steps past k are skipped, not added as zeros: -0.0 sums stay -0.0 as on the CPU.
        let depth = min(TK, p.k - t);
        for (var q = 0u; q < depth; q++) {
            var av: array<f32, 4>;
            var bv: array<f32, 4>;
            for (var r = 0u; r < 4u; r++) {
                av[r] = sa[q * TM + lid.y + 16u * r];
                bv[r] = sb[q * TN + lid.x + 16u * r];
            }
            for (var r = 0u; r < 4u; r++) {
                for (var s = 0u; s < 4u; s++) {
                    acc[r * 4u + s] = fma(av[r], bv[s], acc[r * 4u + s]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var r = 0u; r < 4u; r++) {
        let i = row0 + lid.y + 16u * r;
        for (var s = 0u; s < 4u; s++) {
            let j = col0 + lid.x + 16u * s;
            if (i < p.m && j < p.n) {
                let o = bc + i * p.n + j;
                var v = acc[r * 4u + s];
                if ((p.flags & 4u) != 0u) {
                    v = bias[bz + j] + v;
                }
                if (p.beta != 0.0) {
                    v = p.beta * c[o] + v;
                }
                c[o] = v;
            }
        }
    }
}
