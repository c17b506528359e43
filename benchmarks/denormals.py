"""What subnormal weights cost a training step on the CPU, and what flushing them gives back.

    python benchmarks/denormals.py            # 512x512 residual MLP, batch 512, one thread
    python benchmarks/denormals.py --quick    # 5 steps per case
    python benchmarks/denormals.py --json     # last line: one JSON object

Weights that weight decay or a penalty drives towards zero (dead units) end up tiny, many of
them subnormal (below 1.18e-38 in float32), and x86 arithmetic that meets or makes subnormals
is many times slower. The drone fit's epochs slowed from 23 s to 200 s over 45 epochs that way:
242 of its 512×512 layer's rows held such weights (6,504 subnormal, 19,698 below 1e-30), and
zeroing its subnormal weights took a step from 60 ms to 12 ms. This times one training step
(forward, backward, Adam) of that model's shape with ``--rows`` of its hidden layer's rows
decayed (magnitudes log-uniform in [1e-45, 1e-30]), with torch's flush mode off and on, beside
the same model undecayed. The library trains under
:func:`torchrl_ccil.dynamics.flush_denormals` and zeroes subnormal weights each epoch.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
from torch import nn

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--rows", type=int, default=242, help="hidden-layer rows decayed towards zero (the drone model's)")
p.add_argument("--steps", type=int, default=30)
p.add_argument("--threads", type=int, default=1)
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
if args.quick:
    args.steps = 5
torch.set_num_threads(args.threads)
torch.manual_seed(0)


def model(decayed: bool) -> nn.Module:
    net = nn.Sequential(nn.Linear(24, 512), nn.ReLU(), nn.Linear(512, 512), nn.ReLU(), nn.Linear(512, 20))
    if decayed:
        with torch.no_grad():
            magnitude = 10 ** (-45 + 15 * torch.rand(args.rows, 512))  # what decay leaves of dead units' rows
            net[2].weight[: args.rows] = torch.randn(args.rows, 512).sign() * magnitude
    return net


def time_steps(net: nn.Module, flush: bool) -> float:
    torch.set_flush_denormal(flush)
    opt = torch.optim.Adam(net.parameters(), lr=1e-12)  # a tiny step keeps the subnormals where they are
    x, y = torch.randn(512, 24), torch.randn(512, 20)
    times = []
    for _ in range(args.steps + 3):
        t = time.perf_counter()
        loss = (net(x) - y).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    torch.set_flush_denormal(False)
    return statistics.median(times[3:]) * 1e3


cases = {"fresh weights, flush off": (False, False), "decayed rows, flush off": (True, False),
         "decayed rows, flush on": (True, True)}
rows = [{"case": name, "ms_per_step": time_steps(model(decayed), flush)} for name, (decayed, flush) in cases.items()]
for row in rows:
    print(f"{row['case']:30s} {row['ms_per_step']:7.2f} ms/step")
out = {"rows": rows, "decayed_rows": args.rows, "threads": args.threads, "quick": args.quick,
       "machine": f"{platform.machine()}, torch {torch.__version__}"}
if args.json:
    print(json.dumps(out))
