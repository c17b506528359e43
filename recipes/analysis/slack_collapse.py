"""Does the authors' ``slack`` loss give up on every row of a task? (Ant, the drones: slack_weight 1.0.)

    nice -n 15 python recipes/analysis/slack_collapse.py --task ant                 # 200 epochs, ~2 min a fit
    python recipes/analysis/slack_collapse.py --task drone-hover --epochs 2
    python recipes/analysis/slack_collapse.py --task pendulum --epochs 2 --max-rows 2000   # smoke

The authors' slack (reference-facts §7) weighs each row's squared error by ``w = sigmoid(λ(s, a))`` and subtracts
``slack_weight · mean(w)``: a row whose ‖(f − y)²‖ (normalized residual targets) exceeds ``slack_weight`` is cheaper
to give up than to fit. Where most rows start above it, every weight falls to ~0 and the model stops learning.
This script fits the authors' loss twice on the task's demonstrations and prints the weights and the model's skill
(``1 − ε ÷ ‖s' − s‖`` on held-out rows) after each chosen epoch:

- ``authors``: written here from the equations, as their code trains (inputs and targets scaled by mean absolute
  deviation, the weight network on raw inputs, one Adam over both networks at lr 1e-3, no early stopping);
- ``authors-normalized-lambda``: the same with the weight network on normalized inputs, as this library's;
- ``library``: this library's own fit (``fit_dynamics`` with the row's config, ``--epochs`` at most, its early
  stopping), its ``report.slack_weight`` and skill.

Writes ``results/table/<task>/slack_collapse.json``. The library's own fit reports the same numbers as
``aug.report.slack_weight`` and warns (``SlackCollapseWarning``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
import warnings
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.dynamics import fit_dynamics  # noqa: E402
from torchrl_ccil.suite.experiment import expert_transitions, parse_cli  # noqa: E402

# ---------------------------------------------------------------- config
parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--task", default="ant")
parser.add_argument("--epochs", type=int, default=200)
parser.add_argument("--seed", type=int, default=40)
parser.add_argument("--max-rows", type=int, default=None, help="first N demonstration rows only (smoke runs)")
parser.add_argument("--out", default=None, help="default results/table/<task>/slack_collapse.json")
args = parser.parse_args()
torch.set_num_threads(1)
cfg = parse_cli(["--task", args.task, "--preset", "paper", "--seeds", str(args.seed), "--no-progress"])
dyn = cfg.dynamics
REPORT_AT = sorted({0, 1, 2, 5, 10, 20, 50, 100, 150, args.epochs - 1} & set(range(args.epochs)))

# ---------------------------------------------------------------- data: the task's demonstrations, a held-out tenth
expert = expert_transitions(cfg, progress=False)
if args.max_rows:
    expert = expert[: args.max_rows]
if cfg.exclude_key and cfg.exclude_key in expert.keys():  # rows the row's config keeps out of the fit (drone resets)
    expert = expert[~expert[cfg.exclude_key].reshape(-1).bool()]
s, a = expert["observation"].float(), expert["action"].float()
step = expert["next", "observation"].float() - s
n = s.shape[0]
g = torch.Generator().manual_seed(args.seed)
perm = torch.randperm(n, generator=g)
val, train = perm[: n // 10], perm[n // 10:]


def mad(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Shift and scale by mean absolute deviation (the authors' normalization)."""
    m = x.mean(0)
    return m, (x - m).abs().mean(0)


(s_shift, s_scale), (a_shift, a_scale), (o_shift, o_scale) = mad(s[train]), mad(a[train]), mad(step[train])
target = (step - o_shift) / (o_scale + 1e-8)
z = torch.cat([(s - s_shift) / (s_scale + 1e-8), (a - a_shift) / (a_scale + 1e-8)], -1)
raw = torch.cat([s, a], -1)


def mlp(out: int) -> torch.nn.Sequential:
    sizes = [z.shape[1], *dyn.hidden_sizes]
    layers = []
    for i, o in zip(sizes[:-1], sizes[1:]):
        layers += [torch.nn.Linear(i, o), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers, torch.nn.Linear(sizes[-1], out))


# ---------------------------------------------------------------- the fits
def fit(variant: str) -> list[dict]:
    torch.manual_seed(args.seed)
    f, lam = mlp(s.shape[1]), mlp(1)
    lam_in = raw if variant == "authors" else z
    opt = torch.optim.Adam([*f.parameters(), *lam.parameters()], lr=1e-3)
    rows, t0 = [], time.perf_counter()
    for epoch in range(args.epochs):
        order = train[torch.randperm(train.numel(), generator=g)]
        for lo in range(0, order.numel() - dyn.batch_size + 1, dyn.batch_size):
            b = order[lo: lo + dyn.batch_size]
            w = torch.sigmoid(lam(lam_in[b]))
            loss = (w * (f(z[b]) - target[b]).pow(2)).norm(dim=-1).mean() - dyn.slack_weight * w.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if epoch in REPORT_AT:
            with torch.no_grad():
                pred = f(z[val]) * (o_scale + 1e-8) + o_shift
                eps = (pred - step[val]).norm(dim=-1).mean() / step[val].norm(dim=-1).mean()
                w = torch.sigmoid(lam(lam_in[train])).squeeze(-1)
                e = (f(z[train]) - target[train]).pow(2).norm(dim=-1)
                q = torch.quantile(w.double(), torch.tensor([0.05, 0.5, 0.95], dtype=torch.double)).tolist()
            row = {"epoch": epoch, "skill": 1 - float(eps), "weight_p5": q[0], "weight_p50": q[1],
                   "weight_p95": q[2], "below_half": float((w < 0.5).float().mean()),
                   "error_norm_p50": float(e.median()), "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(f"[slack_collapse] {args.task} {variant:26s} epoch {epoch:3d}: skill {row['skill']:+.3f}, weight "
                  f"p5/p50/p95 {q[0]:.2g} / {q[1]:.2g} / {q[2]:.2g} ({row['below_half']:.0%} below 1/2), "
                  f"‖e‖ p50 {row['error_norm_p50']:.3g}", flush=True)
    return rows


def library_fit() -> list[dict]:
    """This library's fit of the row's dynamics config, at most ``--epochs`` epochs (on the same rows)."""
    config = dataclasses.replace(dyn, epochs=args.epochs, progress=False, checkpoint=None)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the numbers below say what the warnings would
        _, report = fit_dynamics(expert, config)
    w = report.slack_weight
    row = {"epoch": report.epochs_run - 1, "best_epoch": report.best_epoch, "skill": report.skill,
           "weight_p5": w.get("p5"), "weight_p50": w.get("p50"), "weight_p95": w.get("p95"),
           "below_half": w.get("below_half"), "seconds": time.perf_counter() - t0}
    print(f"[slack_collapse] {args.task} {'library':26s} {report.epochs_run} epochs (best {report.best_epoch}): "
          f"skill {report.skill:+.3f}, weight p5/p50/p95 {w.get('p5', float('nan')):.2g} / "
          f"{w.get('p50', float('nan')):.2g} / {w.get('p95', float('nan')):.2g} "
          f"({w.get('below_half', float('nan')):.0%} below 1/2)", flush=True)
    return [row]


result = {"task": args.task, "seed": args.seed, "rows": n, "slack_weight": dyn.slack_weight,
          "hidden_sizes": list(dyn.hidden_sizes), "batch_size": dyn.batch_size, "epochs": args.epochs,
          "command": "python recipes/analysis/slack_collapse.py " + " ".join(
              f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k != "out"),
          "machine": f"{platform.machine()}, 1 thread, torch {torch.__version__}",
          "fits": {**{v: fit(v) for v in ("authors", "authors-normalized-lambda")}, "library": library_fit()}}
out = Path(args.out or Path(__file__).resolve().parents[2] / "results" / "table" / args.task / "slack_collapse.json")
out.parent.mkdir(parents=True, exist_ok=True)
out.write_text(json.dumps(result, indent=1) + "\n")
print(f"[slack_collapse] wrote {out}")
