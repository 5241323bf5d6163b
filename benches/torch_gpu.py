"""PyTorch CUDA reference for `cari bench-nn gpu-gemm` / `gpu-mlp`: the same shapes, net and
optimiser (fp32, TF32 off, so both do float32 arithmetic), eager mode and, for the MLP, the
whole step captured as one CUDA graph (PyTorch's answer to launch overhead).
usage: torch_gpu.py WORKLOAD STEPS  -> one JSON line per variant"""
import json
import sys
import time

import torch

workload, steps = sys.argv[1], int(sys.argv[2])
dev = "cuda" if torch.cuda.is_available() else "cpu"
torch.backends.cuda.matmul.allow_tf32 = False
torch.backends.cudnn.allow_tf32 = False
torch.manual_seed(0)
name = torch.cuda.get_device_name() if dev == "cuda" else "cpu"


def sync():
    if dev == "cuda":
        torch.cuda.synchronize()


def report(variant, secs, flops_per_step):
    print(json.dumps({"impl": f"torch-{variant}", "device": name, "workload": workload, "steps": steps,
                      "seconds": secs, "steps_per_s": steps / secs, "gflops": steps * flops_per_step / secs / 1e9}))


if workload == "gpu-gemm":
    a, b = torch.randn(1000, 750, device=dev), torch.randn(750, 750, device=dev)
    c = torch.empty(1000, 750, device=dev)
    for _ in range(5):
        torch.matmul(a, b, out=c)
    sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        torch.matmul(a, b, out=c)
    sync()
    report("eager", time.perf_counter() - t0, 2 * 1000 * 750 * 750)
    sys.exit()

assert workload == "gpu-mlp", workload
rows, widths = 256, [14, 256, 256, 256, 11]
layers = []
for i in range(4):
    layers.append(torch.nn.Linear(widths[i], widths[i + 1]))
    if i < 3:
        layers.append(torch.nn.ReLU())
net = torch.nn.Sequential(*layers).to(dev)
fwd = sum(2 * rows * i * o for i, o in zip(widths, widths[1:]))
flops = 3 * fwd - 2 * rows * widths[0] * widths[1]
x, y = torch.randn(rows, 14, device=dev), torch.randn(rows, 11, device=dev)
opt = torch.optim.Adam(net.parameters(), lr=1e-3, capturable=dev == "cuda")


def step():
    loss = ((net(x) - y) ** 2).mean()
    opt.zero_grad(set_to_none=False)
    loss.backward()
    opt.step()


for _ in range(5):
    step()
sync()
t0 = time.perf_counter()
for _ in range(steps):
    step()
sync()
report("eager", time.perf_counter() - t0, flops)

if dev == "cuda":
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(3):
            step()
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        step()
    for _ in range(5):
        graph.replay()
    sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        graph.replay()
    sync()
    report("cudagraph", time.perf_counter() - t0, flops)
