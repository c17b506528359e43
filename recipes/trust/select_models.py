"""Dynamics-model selection by the paper's bound (App. E.9) on one task: the paper's grid, a development seed.

    nice -n 15 python recipes/trust/select_models.py --task ant        # 25 candidates + the authors' config, resumable
    python recipes/trust/select_models.py --task pendulum --quick      # smoke (tiny models, 2 epochs)

The paper's sweep (:func:`torchrl_ccil.dynamics.paper_grid`: the unregularized reference and the
sampled penalty with L ∈ {2, 3, 5, 10}, λ ∈ {0.3, 0.5}, σ ∈ {1e-4, 3e-4, 5e-4}) with the task's
authors' architecture and training (``recipes/configs/<task>.json``), trained ``--group``
candidates at a time in one batched pass (``fit_candidates``); each group's numbers are kept in
``results/trust/<task>_select/`` (small JSON, committed as they land) so a killed run resumes,
in this session or a later one, and a group killed mid-way continues from its last epoch (its resume
file in ``runs/trust/<task>_select_resume/``, out of git). The authors' own configuration is fitted
beside them. Every model is scored by the bound objective of the task's label technique
(``bound_objective``: backtrack ε + 2·K·‖C‖, disturbed action 0.001·K + (1 + K)·ε; ε the mean
validation error, K the p95 of ‖∂f/∂s‖₂). Nothing here looks at a policy or an evaluation
seed. Writes ``results/trust/<task>_selection.json`` (every row, the winner and its options,
whether it differs from the authors' config; ``ccil-selected`` in ``recipes/bc_ccil.py`` trains
the winner) and ``results/trust/<task>_selection.png`` (error against constant).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.data import DEFAULT_KEYS, TransitionKeys, make_replay_buffer, usable_rows  # noqa: E402
from torchrl_ccil.dynamics import (  # noqa: E402
    DynamicsConfig,
    SelectionResult,
    bound_objective,
    fit_candidates,
    fit_dynamics,
    paper_grid,
)
from torchrl_ccil.suite import load_demos  # noqa: E402
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="ant")
p.add_argument("--seed", type=int, default=1, help="a development seed (never an evaluation seed)")
p.add_argument("--group", type=int, default=5, help="candidates trained together in one batched pass")
p.add_argument("--threads", type=int, default=1)
p.add_argument("--quick", action="store_true")
p.add_argument("--run-dir", default="", help="default: results/trust/<task>_select")
p.add_argument("--out", default="", help="default: results/trust/<task>_selection.json")
args = p.parse_args()
torch.set_num_threads(args.threads)

config = json.loads((ROOT / "recipes" / "configs" / f"{args.task}.json").read_text())
authors = dict(config.get("dynamics", {}))
technique = config.get("labels", {}).get("technique", "backtrack")
arch = {k: (tuple(v) if isinstance(v, list) else v) for k, v in authors.items()
        if k not in ("lipschitz", "L", "lam", "sigma", "slack_weight", "slack_baseline", "beta", "n_samples")}
if args.quick:
    arch.update(hidden_sizes=(32, 32), epochs=2)
base = DynamicsConfig(seed=args.seed, progress=False, **arch)
# the rows the task's config leaves out of its model (the drones' reset rows) are left out of every candidate's too
keys = TransitionKeys(exclude=config["exclude_key"]) if config.get("exclude_key") else DEFAULT_KEYS
grid = paper_grid()
run_dir = Path(args.run_dir or (ROOT / "runs" / "trust" / f"{args.task}_select_quick" if args.quick
                                else ROOT / "results" / "trust" / f"{args.task}_select"))
out = Path(args.out or ROOT / "results" / "trust" / f"{args.task}_selection{'_quick' if args.quick else ''}.json")
resume_dir = ROOT / "runs" / "trust" / f"{args.task}_select{'_quick' if args.quick else ''}_resume"

rb = load_demos(args.task, allow_pickle=True, progress=False)
if args.quick:
    rb = make_replay_buffer(rb.storage[:][:3000])
data = rb.storage[: len(rb.storage)]
used = usable_rows(data, keys)  # the rows the models learn from (a reset's jump would inflate the mean step)
step = float((data["next", "observation"] - data["observation"]).norm(dim=-1)[used].mean())
print(f"[select] {args.task}: {len(data)} transitions, technique {technique}, mean step ‖C‖ {step:.4g}, "
      f"{len(grid)} candidates in groups of {args.group}; {arch}", flush=True)


def row_of(options: dict, report, seconds: float) -> dict:
    eps, k = report.val_error["mean"], report.lipschitz_state["p95"]
    return {"options": options, "epsilon": eps, "epsilon_p95": report.val_error["p95"], "lipschitz": k,
            "objective": bound_objective(technique, eps, k, step), "skill": report.skill,
            "epochs_run": report.epochs_run, "best_epoch": report.best_epoch, "seconds": seconds}


t_start = time.perf_counter()
rows = []
for g0 in range(0, len(grid), args.group):
    options = grid[g0 : g0 + args.group]
    path = run_dir / f"candidates_{g0:02d}-{g0 + len(options) - 1:02d}.json"  # named by its range: any --group resumes
    if path.exists():
        rows += json.loads(path.read_text())
        continue
    t0 = time.perf_counter()
    configs = [dataclasses.replace(base, **o) for o in options]
    resume = resume_dir / f"{path.stem}.pt"  # a killed group resumes from its last epoch (out of git: runs/)
    fits = fit_candidates(rb, configs, progress=sys.stderr.isatty(), checkpoint=resume, keys=keys) \
        if len(configs) > 1 else [fit_dynamics(rb, dataclasses.replace(configs[0], checkpoint=str(resume)), keys=keys)]
    dt = (time.perf_counter() - t0) / len(configs)
    group = [row_of(o, r, dt) for o, (_, r) in zip(options, fits)]
    atomic_write_json(path, group)
    rows += group
    print(f"[select] candidates {g0}..{g0 + len(options) - 1}: {dt * len(options):.0f}s; "
          + "; ".join(f"ε {r['epsilon']:.3g} K {r['lipschitz']:.3g}" for r in group), flush=True)

authors_path = run_dir / "authors.json"
if authors_path.exists():
    authors_row = json.loads(authors_path.read_text())
else:
    swept = {k: v for k, v in authors.items() if k not in arch}
    t0 = time.perf_counter()
    _, rep = fit_dynamics(rb, dataclasses.replace(base, **swept, checkpoint=str(resume_dir / "authors.pt")), keys=keys)
    authors_row = row_of(swept, rep, time.perf_counter() - t0)
    atomic_write_json(authors_path, authors_row)

best = min(range(len(rows)), key=lambda i: rows[i]["objective"])
winner = rows[best]["options"]
same_as_authors = all(authors.get(k) == v for k, v in winner.items()) and \
    authors.get("lipschitz") == winner.get("lipschitz")
result = {
    "task": args.task, "seed": args.seed, "technique": technique, "step": step, "architecture": arch,
    "rows": rows, "best": best, "best_options": winner, "authors": authors_row,
    "authors_objective_rank": sum(r["objective"] < authors_row["objective"] for r in rows),
    "differs_from_authors": not same_as_authors, "quick": args.quick,
    "seconds": time.perf_counter() - t_start,
    "command": "python recipes/trust/select_models.py " + " ".join(sys.argv[1:]),
    "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s)",
}
atomic_write_json(out, result)
table = [{"index": i, "label": ", ".join(f"{k}={v}" for k, v in r["options"].items()), "epsilon": r["epsilon"],
          "lipschitz": r["lipschitz"], "objective": r["objective"]} for i, r in enumerate(rows)]
SelectionResult(best, None, None, table, technique, step).plot(out.with_suffix(".png"))
print(f"[select] winner #{best}: {winner} (objective {rows[best]['objective']:.4g}); the authors' config "
      f"{authors_row['options']}: objective {authors_row['objective']:.4g} (ε {authors_row['epsilon']:.3g}, "
      f"K {authors_row['lipschitz']:.3g}); written {out}")
