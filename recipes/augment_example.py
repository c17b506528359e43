"""CCIL augmentation on a TorchRL replay buffer, end to end, on synthetic Hopper-sized data.

A self-contained example of the library on a system whose true dynamics are known:

    python recipes/augment_example.py            # ~1 minute on 2 CPU cores
    python recipes/augment_example.py --quick    # a few seconds

It builds 25 trajectories of a smooth synthetic 11-dim system driven by a 3-dim
feedback policy (~25k transitions, Hopper's dimensions), puts them in a TorchRL replay
buffer, fits a Lipschitz-regularized dynamics model with ``CCILAugment.fit``, generates
corrective labels with both techniques and both solvers, and reports labels/s and
acceptance. Because the system is known, it also executes every accepted label in the
true dynamics and reports how far it lands from the intended expert state (the paper's
Q1 measure). Results go to ``results/augment_example.md`` (``--out`` to change).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

from torchrl_ccil import CCILAugment  # noqa: E402
from torchrl_ccil.data import make_replay_buffer, trajectories_to_tensordict  # noqa: E402


# ---------------------------------------------------------------- config
@dataclass
class Config:
    quick: bool = False
    """tiny model and few epochs (a few seconds)"""
    trajectories: int = 25
    steps: int = 1000
    """steps per trajectory"""
    hidden: int = 512
    """dynamics model width (two layers)"""
    epochs: int = 20
    seed: int = 0
    epsilon: float = 0.125
    """rejection radius (the median expert step is ~0.12)"""
    out: str = "results/augment_example.md"


args = tyro.cli(Config, description=__doc__)
if args.quick:
    args.hidden, args.epochs, args.trajectories = 64, 3, 5
OBS_DIM, ACT_DIM, DT = 11, 3, 0.02
torch.manual_seed(args.seed)
rng = np.random.default_rng(args.seed)

# ---------------------------------------------------------------- a known smooth system
g = torch.Generator().manual_seed(1234)
M = torch.randn(OBS_DIM, OBS_DIM, generator=g) / OBS_DIM**0.5
M = M - M.T - 0.3 * torch.eye(OBS_DIM)  # rotation plus damping: stable
N = torch.randn(OBS_DIM, ACT_DIM, generator=g) / ACT_DIM**0.5
K = -0.5 * torch.randn(ACT_DIM, OBS_DIM, generator=g) / OBS_DIM**0.5


def true_step(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    return s + DT * (s @ M.T + torch.tanh(a) @ N.T + 0.5 * torch.sin(s))


def expert(s: torch.Tensor) -> torch.Tensor:
    return torch.tanh(s @ K.T + 0.5)


trajs = []
for _ in range(args.trajectories):
    s = torch.as_tensor(rng.normal(size=(1, OBS_DIM)), dtype=torch.float32)
    obs, act = [s], []
    for _ in range(args.steps):
        a = expert(s)
        s = true_step(s, a)
        act.append(a)
        obs.append(s)
    trajs.append({"observations": torch.cat(obs).numpy(), "actions": torch.cat(act).numpy()})
data = trajectories_to_tensordict(trajs)
rb = make_replay_buffer(data, storage="tensor", batch_size=256)
print(f"expert data: {len(rb)} transitions, obs {OBS_DIM}, action {ACT_DIM}")

# ---------------------------------------------------------------- fit once, label four ways
t0 = time.perf_counter()
base = CCILAugment(
    "backtrack", epsilon=args.epsilon, hidden_sizes=(args.hidden, args.hidden), lipschitz="sampled", L=2.0,
    lam=1e-3, sigma=3e-4, epochs=args.epochs, seed=args.seed,
).fit(rb)
fit_s = time.perf_counter() - t0
rep = base.report
print(
    f"dynamics: {rep.epochs_run} epochs in {fit_s:.1f}s, val error p95 {rep.val_error['p95']:.2e}, "
    f"K_s p95 {rep.lipschitz_state['p95']:.3f}, K_a p95 {rep.lipschitz_action['p95']:.3f}"
)

rows = []
for technique, solver in [
    ("backtrack", "one_step"), ("disturbed_action", "one_step"),
    ("backtrack", "newton"), ("disturbed_action", "newton"),
    ("backtrack", "fixed_point"), ("disturbed_action", "fixed_point"),
]:
    aug = CCILAugment(
        technique, solver=solver, epsilon=args.epsilon, num_labels=20, delta=0.05, dynamics=base.dynamics,
        progress=False,
    )
    aug.report = rep  # same model: reuse its measured ε and constants
    aug.generate(rb)  # warm-up
    t0 = time.perf_counter()
    labels = aug.generate(rb)
    dt = time.perf_counter() - t0
    c = aug.counts
    # execute each accepted label in the true system: how far from the intended state?
    landed = true_step(labels["observation"], labels["action"])
    gap = (landed - labels["next", "observation"]).norm(dim=-1)
    row = {
        "technique": technique, "solver": solver, "generated": c.generated, "accepted": c.accepted,
        "rejected": c.rejected, "unconverged": c.unconverged, "acceptance": c.acceptance_rate,
        "labels_per_s": c.generated / dt, "true_gap_mean": gap.mean().item() if gap.numel() else float("nan"),
        "bound_mean": labels["ccil", "bound"].mean().item() if gap.numel() else float("nan"),
        "newton_iters_mean": labels["ccil", "iterations"].float().mean().item() if gap.numel() else float("nan"),
    }
    rows.append(row)
    print(
        f"{technique:>16} {solver:>8}: {row['labels_per_s']:>10.0f} labels/s, accepted {c.accepted}/{c.generated} "
        f"({100 * row['acceptance']:.1f}%), true landing gap {row['true_gap_mean']:.2e}, bound {row['bound_mean']:.2e}"
    )

# ---------------------------------------------------------------- sample-time path
rb.append_transform(base)
t0 = time.perf_counter()
for _ in range(20):
    batch = rb.sample()
sample_s = (time.perf_counter() - t0) / 20
print(f"sampling with CCILAugment: batch {tuple(batch.shape)} in {1e3 * sample_s:.1f} ms")

# ---------------------------------------------------------------- write results
out = Path(args.out)
out.parent.mkdir(parents=True, exist_ok=True)
cmd = "python " + " ".join([Path(sys.argv[0]).as_posix()] + sys.argv[1:])
lines = [
    "# CCIL augmentation on synthetic Hopper-sized data",
    "",
    f"Command: `{cmd}`  ",
    f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
    f"threads {torch.get_num_threads()}  ",
    f"Data: {len(rb)} transitions of a known smooth 11-dim system (3-dim action), "
    f"{args.trajectories} trajectories × {args.steps} steps.  ",
    f"Model: residual MLP {args.hidden}×{args.hidden}, sampled Lipschitz penalty (L=2, λ=1e-3, σ=3e-4), "
    f"{rep.epochs_run} epochs ({fit_s:.1f}s); val error p95 {rep.val_error['p95']:.2e}; "
    f"K_s p95 {rep.lipschitz_state['p95']:.3f}, K_a p95 {rep.lipschitz_action['p95']:.3f}.  ",
    f"Labels: ε = {args.epsilon}, disturbed action with 20 labels per transition, δ = 0.05; exact solvers' tol 1e-5; "
    "one-step labels include the residual check (a second model call).",
    "",
    "| technique | solver | labels/s | accepted / generated | acceptance | unconverged | mean solver it. "
    "| true landing gap (mean L2) | mean bound |",
    "|---|---|---|---|---|---|---|---|---|",
]
for r in rows:
    lines.append(
        f"| {r['technique']} | {r['solver']} | {r['labels_per_s']:.0f} | {r['accepted']} / {r['generated']} | "
        f"{100 * r['acceptance']:.1f}% | {r['unconverged']} | {r['newton_iters_mean']:.2f} | "
        f"{r['true_gap_mean']:.2e} | {r['bound_mean']:.2e} |"
    )
lines += ["", f"Sample-time path: one batch of 256 rows → {tuple(batch.shape)} in {1e3 * sample_s:.1f} ms.", ""]
out.write_text("\n".join(lines))
(out.with_suffix(".json")).write_text(json.dumps({"command": cmd, "rows": rows, "report": rep.to_dict()}, indent=1))
print(f"wrote {out}")
