"""PyTorch CPU reference for `cari bench-nn`: the same workloads, sizes and optimiser.
TORCH_DEVICE=cuda runs them on the GPU instead (fp32, TF32 off; scripts/gpu-check.sh sets it
for `bcq`, `sac`, `td3bc`, `iql` and `ensemble`, beside `cari bench-nn gpu-<workload>`).
usage: torch_nn.py WORKLOAD STEPS THREADS  -> one JSON line"""
import json
import os
import sys
import time

import numpy as np
import torch

workload, steps, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
torch.manual_seed(0)
dev = os.environ.get("TORCH_DEVICE", "cpu")
torch.set_default_device(dev)
torch.backends.cuda.matmul.allow_tf32 = False
g = torch.Generator(device=dev).manual_seed(0)


def sync():
    if dev != "cpu":
        torch.cuda.synchronize()


def out(loss):
    """A step's loss as a number on the CPU; on a GPU the tensor, so a step does not wait for
    the device (cari's GPU steps read their losses back only at log points too)."""
    return loss.item() if dev == "cpu" else loss


def flops(widths, b):
    fwd = sum(2 * b * i * o for i, o in widths)
    return 3 * fwd - 2 * b * widths[0][0] * widths[0][1]


class VAE(torch.nn.Module):
    """BCQ's CVAE (sfujim/BCQ): encoder 750-750, latent `lat`, log-std clamp [-4, 15], decoder
    750-750 -> tanh; decode() without z samples z ~ N(0, I) clipped to +-0.5. Shared by the
    `cvae` and `bcq` workloads."""

    def __init__(self, sd, ad, lat):
        super().__init__()
        self.lat = lat
        self.e1, self.e2 = torch.nn.Linear(sd + ad, 750), torch.nn.Linear(750, 750)
        self.mean, self.log_std = torch.nn.Linear(750, lat), torch.nn.Linear(750, lat)
        self.d1, self.d2, self.d3 = torch.nn.Linear(sd + lat, 750), torch.nn.Linear(750, 750), torch.nn.Linear(750, ad)

    def forward(self, s, a):
        z = torch.relu(self.e2(torch.relu(self.e1(torch.cat([s, a], 1)))))
        mean, log_std = self.mean(z), self.log_std(z).clamp(-4, 15)
        std = torch.exp(log_std)
        return self.decode(s, mean + std * torch.randn_like(std)), mean, std

    def decode(self, s, z=None):
        if z is None:
            z = torch.randn((s.shape[0], self.lat)).clamp(-0.5, 0.5)
        return torch.tanh(self.d3(torch.relu(self.d2(torch.relu(self.d1(torch.cat([s, z], 1)))))))


if workload == "gemm":
    a = np.random.default_rng(1).standard_normal((1000, 750), dtype=np.float32)
    b = np.random.default_rng(2).standard_normal((750, 750), dtype=np.float32)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    for _ in range(5):
        ta @ tb
    t0 = time.perf_counter()
    for _ in range(steps):
        ta @ tb
    secs = time.perf_counter() - t0
    fl = 2 * 1000 * 750 * 750
    t0 = time.perf_counter()
    for _ in range(steps):
        a @ b
    np_secs = time.perf_counter() - t0
    print(json.dumps({"impl": "torch", "workload": "gemm", "threads": threads, "steps": steps, "seconds": secs,
                      "steps_per_s": steps / secs, "gflops": steps * fl / secs / 1e9, "numpy_gflops": steps * fl / np_secs / 1e9}))
    sys.exit()

if workload == "mlp":
    b = 256
    widths = [14, 256, 256, 256, 11]
    layers = []
    for i in range(4):
        layers.append(torch.nn.Linear(widths[i], widths[i + 1]))
        if i < 3:
            layers.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*layers)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, y = torch.randn(b, 14), torch.randn(b, 11)

    def step():
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return out(loss)

    fl = flops(list(zip(widths[:-1], widths[1:])), b)
elif workload in ("ensemble", "ensemble400"):
    # ROMI's model: 7 x (14 -> 200x4 swish -> 12 mean + 12 logvar), batched members (baddbmm),
    # Gaussian NLL with learnable soft bounds, per-layer L2 decay, Adam 1e-3, batch 256.
    # ensemble400: CABI's width (4 x 400).
    E, b, inp, odim = 7, 256, 14, 12
    H = 400 if workload == "ensemble400" else 200
    dims = [inp, H, H, H, H]
    ws = [torch.nn.Parameter(torch.randn(E, dims[i], dims[i + 1]) / (2 * dims[i] ** 0.5)) for i in range(4)]
    bs = [torch.nn.Parameter(torch.zeros(E, 1, dims[i + 1])) for i in range(4)]
    wm = torch.nn.Parameter(torch.randn(E, H, odim) / (2 * H ** 0.5))
    wl = torch.nn.Parameter(torch.randn(E, H, odim) / (2 * H ** 0.5))
    bm, bl = torch.nn.Parameter(torch.zeros(E, 1, odim)), torch.nn.Parameter(torch.zeros(E, 1, odim))
    mx, mn = torch.nn.Parameter(torch.full((1, odim), 0.5)), torch.nn.Parameter(torch.full((1, odim), -10.0))
    params = ws + bs + [wm, wl, bm, bl, mx, mn]
    opt = torch.optim.Adam(params, lr=1e-3)
    wd = [2.5e-5, 5e-5, 7.5e-5, 7.5e-5]
    n = 256 * 50
    X, Y = torch.randn(n, inp), torch.randn(n, odim)
    boot = torch.randint(0, n, (E, n), generator=g)

    def step(i=[0]):
        k = i[0] % 50
        i[0] += 1
        idx = boot[:, k * b:(k + 1) * b]
        h = X[idx]
        for w, bb in zip(ws, bs):
            h = torch.nn.functional.silu(torch.baddbmm(bb, h, w))
        mu = torch.baddbmm(bm, h, wm)
        lv = torch.baddbmm(bl, h, wl)
        lv = mx - torch.nn.functional.softplus(mx - lv)
        lv = mn + torch.nn.functional.softplus(lv - mn)
        yt = Y[idx]
        loss = (((mu - yt) ** 2) * torch.exp(-lv)).mean(dim=(1, 2)).sum() + lv.mean(dim=(1, 2)).sum()
        loss = loss + sum(d * 0.5 * (w ** 2).sum() for d, w in zip(wd, ws)) + 1e-4 * 0.5 * ((wm ** 2).sum() + (wl ** 2).sum())
        loss = loss + 0.01 * mx.sum() - 0.01 * mn.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return out(loss)

    fl = E * flops([(14, H), (H, H), (H, H), (H, H), (H, 24)], b)
elif workload == "cvae":
    sd, ad, lat, b = 17, 6, 12, 100

    vae = VAE(sd, ad, lat)
    opt = torch.optim.Adam(vae.parameters(), lr=1e-3)
    n = 10000
    S, A = torch.randn(n, sd), torch.tanh(torch.randn(n, ad)) * 0.9

    def step():
        idx = torch.randint(0, n, (b,), generator=g)
        s, a = S[idx], A[idx]
        recon, mean, std = vae(s, a)
        kl = -0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean()
        loss = ((recon - a) ** 2).mean() + 0.5 * kl
        opt.zero_grad()
        loss.backward()
        opt.step()
        return out(loss)

    fl = flops([(23, 750), (750, 750), (750, 24), (29, 750), (750, 750), (750, 6)], b)
elif workload == "bcq":
    # sfujim/BCQ continuous_BCQ train step, written from the published hyperparameters.
    sd, ad, lat, b = 17, 6, 12, 100
    F = torch.nn.functional

    class Actor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.l1, self.l2, self.l3 = torch.nn.Linear(sd + ad, 400), torch.nn.Linear(400, 300), torch.nn.Linear(300, ad)

        def forward(self, s, a):
            x = F.relu(self.l2(F.relu(self.l1(torch.cat([s, a], 1)))))
            return (a + 0.05 * torch.tanh(self.l3(x))).clamp(-1, 1)

    class Critic(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.l1, self.l2, self.l3 = torch.nn.Linear(sd + ad, 400), torch.nn.Linear(400, 300), torch.nn.Linear(300, 1)
            self.l4, self.l5, self.l6 = torch.nn.Linear(sd + ad, 400), torch.nn.Linear(400, 300), torch.nn.Linear(300, 1)

        def forward(self, s, a):
            x = torch.cat([s, a], 1)
            return self.l3(F.relu(self.l2(F.relu(self.l1(x))))), self.l6(F.relu(self.l5(F.relu(self.l4(x)))))

    import copy
    actor, critic, vae = Actor(), Critic(), VAE(sd, ad, lat)
    actor_t, critic_t = copy.deepcopy(actor), copy.deepcopy(critic)
    oa, oc, ov = (torch.optim.Adam(m.parameters(), lr=1e-3) for m in (actor, critic, vae))
    s, s2 = torch.randn(b, sd), torch.randn(b, sd)
    a, r, nd = torch.tanh(torch.randn(b, ad)) * 0.9, torch.randn(b, 1), torch.ones(b, 1)

    def step():
        recon, mean, std = vae(s, a)
        vl = F.mse_loss(recon, a) + 0.5 * (-0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean())
        ov.zero_grad(); vl.backward(); ov.step()
        with torch.no_grad():
            ns = torch.repeat_interleave(s2, 10, 0)
            q1, q2 = critic_t(ns, actor_t(ns, vae.decode(ns)))
            q = 0.75 * torch.min(q1, q2) + 0.25 * torch.max(q1, q2)
            q = q.reshape(b, -1).max(1)[0].reshape(-1, 1)
            y = r + nd * 0.99 * q
        c1, c2 = critic(s, a)
        cl = F.mse_loss(c1, y) + F.mse_loss(c2, y)
        oc.zero_grad(); cl.backward(); oc.step()
        al = -critic(s, actor(s, vae.decode(s)))[0].mean()
        oa.zero_grad(); al.backward(); oa.step()
        with torch.no_grad():
            for p, tp in zip(critic.parameters(), critic_t.parameters()):
                tp.mul_(0.995).add_(0.005 * p)
            for p, tp in zip(actor.parameters(), actor_t.parameters()):
                tp.mul_(0.995).add_(0.005 * p)
        return out(cl)

    fl = None
elif workload == "sac":
    # One SAC update (Haarnoja et al. 2018 hyperparameters; hopper widths 11/3, batch 256): twin
    # critics 256-256 towards min target Q - alpha log pi, tanh-Gaussian actor, auto-tuned alpha.
    import torch.nn.functional as F
    sd, ad, b = 11, 3, 256

    def mlp(i, o):
        return torch.nn.Sequential(torch.nn.Linear(i, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, o))

    actor, q1, q2 = mlp(sd, 2 * ad), mlp(sd + ad, 1), mlp(sd + ad, 1)
    q1t, q2t = mlp(sd + ad, 1), mlp(sd + ad, 1)
    q1t.load_state_dict(q1.state_dict()); q2t.load_state_dict(q2.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    oa = torch.optim.Adam(actor.parameters(), lr=3e-4)
    oq = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    oal = torch.optim.Adam([log_alpha], lr=3e-4)
    s, s2 = torch.randn(b, sd), torch.randn(b, sd)
    a, r, nd = torch.tanh(torch.randn(b, ad)) * 0.9, torch.randn(b, 1), torch.ones(b, 1)

    def pi(x):
        o = actor(x)
        mu, ls = o[:, :ad], o[:, ad:].clamp(-20, 2)
        u = mu + ls.exp() * torch.randn_like(mu)
        lp = (-0.5 * ((u - mu) / ls.exp()) ** 2 - ls - 0.5 * np.log(2 * np.pi)).sum(1, keepdim=True)
        lp = lp - (2 * (np.log(2) - u - F.softplus(-2 * u))).sum(1, keepdim=True)
        return torch.tanh(u), lp

    def step():
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, lp2 = pi(s2)
            x2 = torch.cat([s2, a2], 1)
            y = r + 0.99 * nd * (torch.min(q1t(x2), q2t(x2)) - alpha * lp2)
        x = torch.cat([s, a], 1)
        ql = F.mse_loss(q1(x), y) + F.mse_loss(q2(x), y)
        oq.zero_grad(); ql.backward(); oq.step()
        an, lp = pi(s)
        xa = torch.cat([s, an], 1)
        al = (alpha * lp - torch.min(q1(xa), q2(xa))).mean()
        oa.zero_grad(); al.backward(); oa.step()
        tl = -(log_alpha * (lp.detach() - ad)).mean()
        oal.zero_grad(); tl.backward(); oal.step()
        with torch.no_grad():
            for net, tgt in ((q1, q1t), (q2, q2t)):
                for p_, tp in zip(net.parameters(), tgt.parameters()):
                    tp.mul_(0.995).add_(0.005 * p_)
        return out(ql)

    fl = None
elif workload in ("td3bc", "iql"):
    # One TD3+BC update (sfujim/TD3_BC `TD3_BC.py`: policy smoothing, twin critics, the actor and
    # the targets every second step, lambda = 2.5 / mean|Q|) or one IQL update (ikostrikov/
    # implicit_q_learning, in cari's order: expectile value step, advantage-weighted actor with a
    # state-independent log-std and a cosine-decayed rate, critics on r + gamma V(s')), hopper
    # widths 11/3, 256-256 ReLU nets, batch 256, Adam 3e-4: `cari bench-nn td3bc|iql`.
    import copy
    import torch.nn.functional as F
    sd, ad, b = 11, 3, 256

    def mlp(i, o, tanh=False):
        layers = [torch.nn.Linear(i, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, o)]
        return torch.nn.Sequential(*(layers + [torch.nn.Tanh()] if tanh else layers))

    actor, q1, q2 = mlp(sd, ad, tanh=True), mlp(sd + ad, 1), mlp(sd + ad, 1)
    q1t, q2t = copy.deepcopy(q1), copy.deepcopy(q2)
    oq1, oq2 = torch.optim.Adam(q1.parameters(), lr=3e-4), torch.optim.Adam(q2.parameters(), lr=3e-4)
    s, s2 = torch.randn(b, sd), torch.randn(b, sd)
    a, r, nd = torch.tanh(torch.randn(b, ad)) * 0.9, torch.randn(b, 1), torch.ones(b, 1)
    x = torch.cat([s, a], 1)

    def soft(net, tgt):
        with torch.no_grad():
            for p_, tp in zip(net.parameters(), tgt.parameters()):
                tp.mul_(0.995).add_(0.005 * p_)

    def critics(y):
        l1, l2 = F.mse_loss(q1(x), y), F.mse_loss(q2(x), y)
        oq1.zero_grad(); l1.backward(); oq1.step()
        oq2.zero_grad(); l2.backward(); oq2.step()
        return l1 + l2

    if workload == "td3bc":
        actor_t = copy.deepcopy(actor)
        oa = torch.optim.Adam(actor.parameters(), lr=3e-4)

        def step(i=[0]):
            i[0] += 1
            with torch.no_grad():
                noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
                a2 = (actor_t(s2) + noise).clamp(-1, 1)
                x2 = torch.cat([s2, a2], 1)
                y = r + nd * 0.99 * torch.min(q1t(x2), q2t(x2))
            cl = critics(y)
            if i[0] % 2 == 0:
                pi = actor(s)
                q = q1(torch.cat([s, pi], 1))
                lmbda = 2.5 / q.abs().mean().detach()
                al = -lmbda * q.mean() + F.mse_loss(pi, a)
                oa.zero_grad(); al.backward(); oa.step()
                soft(q1, q1t); soft(q2, q2t); soft(actor, actor_t)
            return out(cl)
    else:
        value = mlp(sd, 1)
        log_std = torch.zeros(ad, requires_grad=True)
        ov = torch.optim.Adam(value.parameters(), lr=3e-4)
        oa = torch.optim.Adam(list(actor.parameters()) + [log_std], lr=3e-4)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(oa, 1_000_000)

        def step():
            with torch.no_grad():
                tq = torch.min(q1t(x), q2t(x))
            diff = tq - value(s)
            vl = (torch.abs(0.7 - (diff < 0).float()) * diff ** 2).mean()
            ov.zero_grad(); vl.backward(); ov.step()
            with torch.no_grad():
                w = torch.exp(3.0 * (tq - value(s))).clamp(max=100.0)
            mu, ls = actor(s), log_std.clamp(-5.0, 2.0)
            logp = torch.distributions.Normal(mu, ls.exp()).log_prob(a).sum(1, keepdim=True)
            al = -(w * logp).mean()
            oa.zero_grad(); al.backward(); oa.step(); sched.step()
            with torch.no_grad():
                y = r + 0.99 * nd * value(s2)
            cl = critics(y)
            soft(q1, q1t); soft(q2, q2t)
            return out(cl)

    fl = None
else:
    sys.exit(f"unknown workload {workload}")

for _ in range(20):
    step()
sync()
t0 = time.perf_counter()
for _ in range(steps):
    step()
sync()
secs = time.perf_counter() - t0
impl = "torch" if dev == "cpu" else f"torch-{dev}"
print(json.dumps({"impl": impl, "workload": workload, "threads": threads, "steps": steps, "seconds": secs,
                  "steps_per_s": steps / secs, "gflops": steps * fl / secs / 1e9 if fl else None}))
