"""Ensemble cost, side by side: a K-model epoch and K-model labels against one model's.

    python benchmarks/ensemble_speed.py                 # Hopper-sized data, 512x512, sampled penalty, K = 5
    python benchmarks/ensemble_speed.py --quick         # seconds (CI smoke)

Targets (issue: labels you can trust): an ensemble epoch ≤ 1.2 × K × the single-model epoch;
label generation with the ensemble ≤ 1.2 × K forwards per label. Also measured: an epoch of K
candidates of the paper's grid (the sampled penalty's L, λ, σ differ) trained together by
``fit_candidates``, against K single-model epochs. Timings are medians over
epochs / repeats; the single model and the ensemble run in the same process, interleaved.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from hopper_data import hopper_sized_data  # noqa: E402

from torchrl_ccil import CCILAugment, DynamicsConfig, fit_dynamics  # noqa: E402
from torchrl_ccil.data import make_replay_buffer  # noqa: E402
from torchrl_ccil.dynamics import fit_candidates, paper_grid  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--quick", action="store_true")
p.add_argument("--ensemble", type=int, default=5)
p.add_argument("--epochs", type=int, default=3)
p.add_argument("--hidden", type=int, default=512)
p.add_argument("--threads", type=int, default=1)
p.add_argument("--out", default="")
p.add_argument("--json", action="store_true", help="end with one JSON line {quick, rows}")
args = p.parse_args()
if args.quick:
    args.epochs, args.hidden = 1, 32
torch.set_num_threads(args.threads)
data, source = hopper_sized_data()
if args.quick:
    data = data[:2000]
K = args.ensemble


def epoch_seconds(k: int) -> float:
    cfg = DynamicsConfig(hidden_sizes=(args.hidden, args.hidden), lipschitz="sampled", L=2.0, lam=5e-4,
                         epochs=args.epochs, patience=10**6, progress=False, ensemble=k, lipschitz_rows=256)
    _, report = fit_dynamics(data, cfg)
    return statistics.median(h["seconds"] for h in report.history)


single_epoch, ens_epoch = epoch_seconds(1), epoch_seconds(K)


def sweep_epoch_seconds() -> float:
    """One epoch of K candidates of the paper's grid (L, λ, σ differ) trained together by fit_candidates."""
    grid = [c for c in paper_grid() if c["lipschitz"] == "sampled"][:K]
    base = DynamicsConfig(hidden_sizes=(args.hidden, args.hidden), epochs=args.epochs, patience=10**6,
                          progress=False, lipschitz_rows=256)
    fits = fit_candidates(data, [dataclasses.replace(base, **c) for c in grid], progress=False)
    return statistics.median(h["seconds"] * K for h in fits[0][1].history)  # history holds each one's share


sweep_epoch = sweep_epoch_seconds()

rb = make_replay_buffer(data)
single = CCILAugment("backtrack", hidden_sizes=(args.hidden, args.hidden), epochs=1, progress=False).fit(rb)
ens = CCILAugment("backtrack", hidden_sizes=(args.hidden, args.hidden), epochs=1, progress=False, ensemble=K).fit(rb)
obs, act = data["observation"], data["action"]


def median_time(fn, repeats: int = 3) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


with torch.no_grad():
    forward_s = median_time(lambda: single.dynamics.residual_net.residual(obs, act))
single_labels_s = median_time(lambda: single.generate(rb, progress=False))
ens_labels_s = median_time(lambda: ens.generate(rb, progress=False))
n = obs.shape[0]
row = {
    "data": source, "transitions": n, "model": f"{args.hidden}x{args.hidden} residual MLP, sampled penalty",
    "ensemble": K, "epoch_s_single": single_epoch, "epoch_s_ensemble": ens_epoch,
    "epoch_ratio": ens_epoch / single_epoch, "epoch_ratio_over_K": ens_epoch / single_epoch / K,
    "epoch_s_sweep": sweep_epoch, "sweep_ratio_over_K": sweep_epoch / single_epoch / K,
    "labels_per_s_single": n / single_labels_s, "labels_per_s_ensemble": n / ens_labels_s,
    "forwards_per_label_single": single_labels_s / forward_s, "forwards_per_label_ensemble": ens_labels_s / forward_s,
    "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s)",
    "command": "python benchmarks/ensemble_speed.py " + " ".join(sys.argv[1:]),
}
print(f"epoch: one model {single_epoch:.2f} s, K={K} ensemble {ens_epoch:.2f} s = {row['epoch_ratio_over_K']:.2f} x K")
print(f"candidate sweep: K={K} candidates of the paper's grid {sweep_epoch:.2f} s per epoch = "
      f"{row['sweep_ratio_over_K']:.2f} x K single-model epochs")
print(f"labels: {row['forwards_per_label_single']:.2f} forwards/label (one model), "
      f"{row['forwards_per_label_ensemble']:.2f} (ensemble) = {row['forwards_per_label_ensemble'] / K:.2f} x K")
if args.out:
    Path(args.out).write_text(json.dumps(row, indent=1) + "\n")
if args.json:
    print(json.dumps({"quick": args.quick, "rows": [row]}))
