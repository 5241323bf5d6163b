"""OfflineRL's ensemble recipe in PyTorch, beside `cari fit-model --recipe offlinerl`.

Written from the recipe as `src/models/ensemble.rs` (`Recipe::Offlinerl`) cites it from CDG
(YanasGH/CDG ca2fe0b, `cabi/offlinerl/utils/net/model/ensemble.py`,
`cabi/offlinerl/algo/modelbase/cabi.py` `train_transition`): raw inputs, 7 members of swish
layers, one output layer of mean and log-std, log-std soft-clamped to learnt bounds from
[-5, 1], the Gaussian NLL averaged over members, rows and outputs + 0.01 (mean max - mean min),
Adam with coupled weight decay 7.5e-5, ExponentialLR 0.99 after every epoch, a bootstrap per
member per epoch, holdout min(int(0.2 n) + 1, 1000), scored by the MSE of the mean.

The random streams differ from cari's, so the two agree in distribution, not in bits: run both
on one table and compare the per-epoch holdout MSE (and the seconds per epoch).

    .venv-bench/bin/python benches/offlinerl_xcheck.py DATA.parquet --direction forward \
        --epochs 20 --max-rows 3000 --hidden 64 --layers 4 [--threads 1]
"""

import argparse
import json
import math
import time

import numpy as np
import polars as pl
import torch


def soft_clamp(x, lo, hi):
    x = hi - torch.nn.functional.softplus(hi - x)
    return lo + torch.nn.functional.softplus(x - lo)


class Ensemble(torch.nn.Module):
    def __init__(self, inp, out, hidden, layers, members):
        super().__init__()
        widths = [inp] + [hidden] * layers + [2 * out]
        self.w = torch.nn.ParameterList()
        self.b = torch.nn.ParameterList()
        for i, o in zip(widths[:-1], widths[1:]):
            w = torch.empty(members, i, o)
            torch.nn.init.trunc_normal_(w, std=1 / (2 * math.sqrt(i)))
            self.w.append(torch.nn.Parameter(w))
            self.b.append(torch.nn.Parameter(torch.zeros(members, 1, o)))
        self.max_ls = torch.nn.Parameter(torch.ones(out))
        self.min_ls = torch.nn.Parameter(-5 * torch.ones(out))
        self.out = out

    def forward(self, x):
        h = x
        n = len(self.w)
        for k, (w, b) in enumerate(zip(self.w, self.b)):
            h = (torch.einsum("ij,bjk->bik", h, w) if h.dim() == 2 else torch.einsum("bij,bjk->bik", h, w)) + b
            if k < n - 1:
                h = h * torch.sigmoid(h)
        mu, ls = h[..., : self.out], h[..., self.out :]
        return mu, soft_clamp(ls, self.min_ls, self.max_ls)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--direction", choices=["forward", "reverse"], default="forward")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--max-rows", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=400)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--members", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    d = pl.read_parquet(a.data)
    s = np.stack(d["observations"].to_numpy()).astype(np.float32)
    s2 = np.stack(d["next_observations"].to_numpy()).astype(np.float32)
    act = np.stack(d["actions"].to_numpy()).astype(np.float32)
    r = d["rewards"].to_numpy().astype(np.float32)[:, None]
    if a.max_rows and len(r) > a.max_rows:
        keep = np.sort(rng.permutation(len(r))[: a.max_rows])
        s, s2, act, r = s[keep], s2[keep], act[keep], r[keep]
    frm, to = (s, s2) if a.direction == "forward" else (s2, s)
    # 'local' mode: the mean of the state outputs is a residual on the input state.
    x = torch.tensor(np.concatenate([frm, act], 1))
    y = torch.tensor(np.concatenate([r, to - frm], 1))
    n = len(y)
    n_val = min(int(n * 0.2) + 1, 1000)
    perm = rng.permutation(n)
    xv, yv, xt, yt = x[perm[:n_val]], y[perm[:n_val]], x[perm[n_val:]], y[perm[n_val:]]
    net = Ensemble(x.shape[1], y.shape[1], a.hidden, a.layers, a.members)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=7.5e-5)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.99)
    best = [float("inf")] * a.members
    for epoch in range(a.epochs):
        t0 = time.perf_counter()
        idx = rng.integers(len(yt), size=(a.members, len(yt)))
        for k in range(math.ceil(len(yt) / 256)):
            bi = torch.tensor(idx[:, k * 256 : (k + 1) * 256])
            mu, ls = net(xt[bi])
            nll = (0.5 * ((yt[bi] - mu) / ls.exp()) ** 2 + ls + 0.5 * math.log(2 * math.pi)).mean()
            loss = nll + 0.01 * net.max_ls.mean() - 0.01 * net.min_ls.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            mu, _ = net(xv)
            mse = ((mu - yv) ** 2).mean(dim=(1, 2)).tolist()
        best = [min(b, m) for b, m in zip(best, mse)]
        if epoch < a.epochs - 1:
            sched.step()
        print(json.dumps({"epoch": epoch, "holdout_mse_min": min(mse), "best_mean": float(np.mean(best)),
                          "s": time.perf_counter() - t0, "train_rows": len(yt), "holdout_rows": n_val,
                          "target_variance": float(yv.var(dim=0, unbiased=False).mean())}))


if __name__ == "__main__":
    main()
