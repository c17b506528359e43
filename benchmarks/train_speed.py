"""Dynamics training speed: ``fit_dynamics`` vs a plain PyTorch loop doing the same math.

    python benchmarks/train_speed.py            # every Lipschitz option, Hopper-sized data
    python benchmarks/train_speed.py --quick    # 2,000 rows, under a minute
    python benchmarks/train_speed.py --json     # last line: one JSON object

For each Lipschitz option (none, spectral, sampled, jacobian, slack) the library's
``fit_dynamics`` and a hand-written loop (plain ``nn.Linear`` stack, plain tensors, the
same normalization, loss, penalty, optimizer, batch size and per-epoch validation) train
the same 512×512 residual MLP on the same rows. Time per epoch (training steps + the
per-epoch validation) is timed inside each loop (``fit_dynamics`` records it in
``report.history``), median over epochs after the first, so one-off costs (data loading,
normalization statistics, the final Lipschitz report) are excluded from both sides. The
ratio library / plain is the overhead of TorchRL/TensorDict and this package's structure.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from hopper_data import hopper_sized_data  # noqa: E402
from torch import nn  # noqa: E402

from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics  # noqa: E402
from torchrl_ccil.dynamics.functional import batched_jacobian  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
p.add_argument("--device", default="cpu")
p.add_argument("--repeats", type=int, default=3)
p.add_argument("--options", nargs="+", default=["none", "spectral", "sampled", "jacobian", "slack"])
args = p.parse_args()
dev = torch.device(args.device)
data, source = hopper_sized_data()
if args.quick:
    data = data[:2000]
    args.repeats = 1
HIDDEN, BATCH, LR, WD = (512, 512), 512, 1e-3, 1e-5
LIP = {"L": 2.0, "lam": 5e-4, "sigma": 3e-4}


def sync():
    if dev.type == "cuda":
        torch.cuda.synchronize()


# ---------------------------------------------------------------- the library
def library_epochs(option: str, epochs: int) -> list[float]:
    """Seconds of each epoch (training + validation), as ``fit_dynamics`` records them."""
    cfg = DynamicsConfig(hidden_sizes=HIDDEN, batch_size=BATCH, lr=LR, weight_decay=WD, epochs=epochs, patience=10**6,
                         lipschitz=option, device=str(dev), progress=False, **LIP)
    _, report = fit_dynamics(data, cfg)
    return [row["seconds"] for row in report.history]


# ---------------------------------------------------------------- the plain PyTorch loop
def power_clamp(w: torch.Tensor, u: torch.Tensor, L: float) -> torch.Tensor:
    """One power iteration (updating ``u`` in place) and the clamp ``W / max(σ/L, 1)``."""
    with torch.no_grad():
        v = nn.functional.normalize(w.t() @ u, dim=0)
        u.copy_(nn.functional.normalize(w @ v, dim=0))
    sigma = u @ w @ v
    return w / torch.clamp(sigma / L, min=1.0)


def plain_epochs(option: str, epochs: int) -> list[float]:
    torch.manual_seed(0)
    obs, act, nxt = (data[k].to(dev) for k in ("observation", "action", ("next", "observation")))
    n = obs.shape[0]
    perm = torch.randperm(n, device=dev)
    n_val = int(round(0.1 * n))
    val, tr = perm[:n_val], perm[n_val:]
    x = torch.cat([obs, act], -1)
    in_shift, in_scale = x[tr].median(0).values, (x[tr] - x[tr].median(0).values).abs().mean(0).clamp_min(1e-6)
    r = nxt - obs
    out_shift, out_scale = r[tr].median(0).values, (r[tr] - r[tr].median(0).values).abs().mean(0).clamp_min(1e-6)
    sizes = [x.shape[-1], *HIDDEN, obs.shape[-1]]
    layers = [nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
    us = [nn.functional.normalize(torch.randn(lyr.out_features), dim=0).to(dev) for lyr in layers]
    net = nn.Sequential(*[m for lyr in layers for m in (lyr, nn.ReLU())][:-1]).to(dev)
    slack_net = nn.Sequential(nn.Linear(x.shape[-1], 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                              nn.Linear(64, 1)).to(dev)
    params = list(net.parameters()) + (list(slack_net.parameters()) if option == "slack" else [])
    optim = torch.optim.Adam(params, lr=LR, weight_decay=WD)

    out_mask = torch.ones(obs.shape[-1], device=dev)  # the library's masked output (constant dims)

    def forward(z):
        if option != "spectral":
            return net(z) * out_mask
        h = z
        for i, lyr in enumerate(layers):
            h = nn.functional.linear(h, power_clamp(lyr.weight, us[i], LIP["L"]), lyr.bias)
            if i < len(layers) - 1:
                h = torch.relu(h)
        return h * out_mask

    def violation(z, out):
        zz = z.unsqueeze(0).expand(5, *z.shape)
        dz = LIP["sigma"] * torch.randn_like(zz)
        diff = forward((zz + dz).reshape(-1, z.shape[-1])).reshape(5, *out.shape) - out
        return torch.relu(diff.norm(dim=-1) - LIP["L"] * dz.norm(dim=-1)).mean(0)

    times = []
    for _ in range(epochs):
        sync()
        t0 = time.perf_counter()
        order = tr[torch.randperm(tr.numel(), device=dev)]
        total = torch.zeros((), device=dev)
        for lo in range(0, order.numel(), BATCH):
            idx = order[lo : lo + BATCH]
            z = (x[idx] - in_shift) / in_scale
            y = (r[idx] - out_shift) / out_scale
            out = forward(z)
            mse_j = (out - y).pow(2).mean(-1)
            if option in ("none", "spectral"):
                loss = mse_j.mean()
            elif option == "sampled":
                loss = mse_j.mean() + LIP["lam"] * violation(z, out).mean()
            elif option == "jacobian":
                jac = batched_jacobian(forward, z[:64])
                loss = mse_j.mean() + LIP["lam"] * torch.relu(torch.linalg.matrix_norm(jac, ord=2) - LIP["L"]).mean()
            else:  # slack
                lam_j = 2 * 0.1 * torch.sigmoid(slack_net(z)).squeeze(-1)
                l0 = 1 - torch.exp(-0.1 * (lam_j - 0.1).abs())
                loss = (mse_j + lam_j * violation(z, out) + 1.0 * l0).mean()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total = total + loss.detach()
        total.item()
        with torch.no_grad():  # per-epoch validation error, as fit_dynamics
            err = torch.cat([
                ((obs[c] + out_shift + out_scale * forward((x[c] - in_shift) / in_scale)) - nxt[c]).norm(dim=-1)
                for c in val.split(65536)
            ])
            err.pow(2).mean().item()
        copy.deepcopy(net.state_dict())
        sync()
        times.append(time.perf_counter() - t0)
    return times


def per_epoch(fn, option: str) -> float:
    """Median epoch time over ``repeats`` runs of 1 + ``EPOCHS`` epochs, the first epoch of each dropped (warm-up)."""
    times = []
    for _ in range(args.repeats):
        times += fn(option, 1 + EPOCHS)[1:]
    return statistics.median(times)


EPOCHS = 1 if args.quick else 3
rows = []
for option in args.options:  # library and plain alternate, so slow drifts of the machine hit both
    lib = per_epoch(library_epochs, option)
    plain = per_epoch(plain_epochs, option)
    rows.append({"option": option, "library_s_per_epoch": lib, "plain_s_per_epoch": plain, "ratio": lib / plain})

machine = (f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
           f"{torch.get_num_threads()} threads, device {dev}")
print(f"data: {source}; {data.batch_size[0]} transitions; model 512x512 residual MLP, batch {BATCH}")
print(f"machine: {machine}")
print(f"{'option':10s} {'library s/epoch':>16s} {'plain s/epoch':>14s} {'ratio':>6s}")
for r in rows:
    print(f"{r['option']:10s} {r['library_s_per_epoch']:16.3f} {r['plain_s_per_epoch']:14.3f} {r['ratio']:6.2f}")
if args.json:
    print(json.dumps({"benchmark": "train_speed", "data": source, "rows_data": data.batch_size[0], "machine": machine,
                      "quick": args.quick, "rows": rows}))
