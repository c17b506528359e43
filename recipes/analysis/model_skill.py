"""Can any training of a task's dynamics model beat predicting that nothing changes? (a development seed)

    nice python recipes/analysis/model_skill.py --task f1tenth          # ~5 minutes on one core
    nice python recipes/analysis/model_skill.py --task drone-hover --rows 48020 --epochs 8 --variants authors \
        "authors, without first steps" "unregularized, without first steps"   # 10 of its 50 episodes

Fits the task's authors' model (``recipes/configs/<task>.json``) and four variants on the demonstrations
(without early stopping; 8× smaller batches for 4× the epochs, i.e. 32× the gradient steps; L = 10; no
Lipschitz constraint; without each episode's first transition, where an observation that carries the last
action holds the reset's placeholder) and prints each one's error against the "nothing changes" predictor on the same
validation rows (``DynamicsReport.skill`` = 1 − ε/‖s' − s‖; 0: no dynamics learned). Writes
``results/table/<task>/model_skill.json``. Nothing here trains a policy or touches an evaluation seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.data import make_replay_buffer  # noqa: E402
from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics  # noqa: E402
from torchrl_ccil.suite import load_demos  # noqa: E402
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="f1tenth")
p.add_argument("--seed", type=int, default=1, help="a development seed (never 40-49)")
p.add_argument("--rows", type=int, default=None, help="only the first ROWS demonstration rows (whole episodes)")
p.add_argument("--epochs", type=int, default=None, help="instead of the config's (the variants scale from it)")
p.add_argument("--variants", nargs="+", default=None, help="a subset of the variants, by name")
args = p.parse_args()
if 40 <= args.seed <= 49:
    raise SystemExit("seeds 40-49 are the evaluation seeds: use a development seed (e.g. 1)")
torch.set_num_threads(1)
warnings.simplefilter("ignore")  # the ModelSkillWarning is what this script measures

authors = json.loads((ROOT / "recipes" / "configs" / f"{args.task}.json").read_text()).get("dynamics", {})
authors = {k: (tuple(v) if isinstance(v, list) else v) for k, v in authors.items()}
if args.epochs:
    authors["epochs"] = args.epochs
base = DynamicsConfig(seed=args.seed, progress=False, **authors)
longer = dict(batch_size=max(base.batch_size // 8, 1), epochs=4 * base.epochs, patience=10**9)
variants = {
    "authors": {},
    "authors, no early stopping": dict(patience=10**9),
    "32x the gradient steps": longer,
    "32x the steps, L = 10": dict(longer, L=10.0),
    "32x the steps, unregularized": dict(longer, lipschitz="none"),
    "authors, without first steps": {},
    "unregularized, without first steps": dict(lipschitz="none"),
}
unknown = set(args.variants or ()) - set(variants)
if unknown:
    raise SystemExit(f"unknown variants {sorted(unknown)}; choose from {list(variants)}")
data = load_demos(args.task, allow_pickle=True, progress=False).storage[:]
if args.rows:
    data = data[: args.rows]
# each episode's first transition: where TorchRL's InitTracker marked it, else after a done
first = data.get("is_init").reshape(len(data), -1).any(-1) if "is_init" in data.keys() else \
    torch.cat([torch.ones(1, dtype=torch.bool), data.get(("next", "done")).reshape(len(data), -1).any(-1)[:-1]])
rows = []
for name, options in variants.items():
    if args.variants and name not in args.variants:
        continue
    t0 = time.perf_counter()
    rb = make_replay_buffer(data[~first] if name.endswith("without first steps") else data)
    _, r = fit_dynamics(rb, dataclasses.replace(base, **options))
    row = {"variant": name, "options": options, "transitions": len(rb), "train_error": r.train_error,
           "val_error": r.val_error, "no_change_error": r.no_change_error, "skill": r.skill,
           "beats_no_change": r.beats_no_change, "skill_by_dim": r.skill_by_dim,
           "lipschitz_state_p95": r.lipschitz_state["p95"], "best_epoch": r.best_epoch, "epochs_run": r.epochs_run,
           "seconds": time.perf_counter() - t0}
    rows.append(row)
    moving = [x for x in r.skill_by_dim if x is not None]
    dims = f"median {float(torch.tensor(moving).median()):.3f}, min {min(moving):.3f}" if moving else "-"
    print(f"{name:30s} train ε {r.train_error['mean']:.4g} | val ε {r.val_error['mean']:.4g} (p50 "
          f"{r.val_error['p50']:.4g}) | no change {r.no_change_error['mean']:.4g} | skill {r.skill:.3f}, better "
          f"on {r.beats_no_change:.0%} of rows | per-dim skill {dims} | K p95 {r.lipschitz_state['p95']:.3g} | "
          f"best epoch {r.best_epoch}/{r.epochs_run} [{row['seconds']:.0f}s]", flush=True)
name = "model_skill" + (f"_{args.rows}rows" if args.rows else "") + (f"_{args.epochs}ep" if args.epochs else "")
out = ROOT / "results" / "table" / args.task / f"{name}.json"
atomic_write_json(out, {"task": args.task, "seed": args.seed, "first_steps": int(first.sum()), "rows": rows,
                        "command": "python recipes/analysis/model_skill.py " + " ".join(sys.argv[1:]),
                        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"})
print(f"written {out.relative_to(ROOT)}")
