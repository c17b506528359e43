"""Where a seed's cached labels lie relative to the expert's own steps, and where their error comes from.

    python recipes/analysis/label_geometry.py --tasks coffee-pull hopper walker2d --seed 40
    python recipes/analysis/label_geometry.py --tasks halfcheetah ant hopper walker2d pendulum pendulum-wall --seed 40

Reads the label caches the recipe wrote (``runs/table/<task>/labels/<task>_s<seed>_reg_*.pt``) and
the task's demonstrations, and prints ``torchrl_ccil.suite.report.label_geometry`` for each task.
Cells written by the recipe from now on carry the same numbers under ``"geometry"``. Where the
seed's ``ccil`` cell has a ground-truth audit, its gap (executed label vs intended next state) is
printed beside the solve's own residual in the model (``‖s_G + f(s_G, a) − s_target‖``) and the
model's validation error: a gap close to the residual and well above the validation error is the
solver's error (one-step evaluates ``f`` at the wrong state), not the model's. ``val_over_no_change`` sets the
model's validation error against predicting that nothing changes (``‖s' − s‖``): near or above 1, the model
learned no dynamics and its labels are the data shifted by its error.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_ccil.suite import load_demos  # noqa: E402
from torchrl_ccil.suite.report import label_geometry  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--tasks", nargs="+", default=["coffee-pull", "hopper", "walker2d"])
p.add_argument("--seed", type=int, default=40)
args = p.parse_args()
for task in args.tasks:
    found = sorted((ROOT / "runs" / "table" / task / "labels").glob(f"{task}_s{args.seed}_reg_*.pt"))
    if not found:
        print(f"{task}: no label cache for seed {args.seed} (run the campaign first)")
        continue
    saved = torch.load(found[-1], weights_only=True)  # the recipe's own file: plain tensors
    labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
    expert = load_demos(task, allow_pickle=True, progress=False).storage[:]
    row = {"task": task, "seed": args.seed, "labels": labels.shape[0],
           **{k: round(v, 4) for k, v in label_geometry(labels, expert).items()}}
    cell_path = ROOT / "results" / "table" / task / "cells" / f"{task}_s{args.seed}_ccil.json"
    if cell_path.exists():
        cell = json.loads(cell_path.read_text())
        audit, val = cell.get("audit", {}), cell.get("dynamics", {}).get("val_error", {})
        counts = cell.get("label_counts", {})
        labels_cfg = json.loads((ROOT / "recipes" / "configs" / f"{task}.json").read_text()).get("labels", {})
        row |= {"technique": labels_cfg.get("technique"), "solver": labels_cfg.get("solver"),
                "accepted": round(counts.get("accepted", 0) / max(counts.get("generated", 1), 1), 4),
                "audit_gap_mean": audit.get("gap_mean"), "audit_gap_p50": audit.get("gap_p50"),
                "val_error_mean": val.get("mean"), "val_error_p50": val.get("p50")}
        # the error of predicting "nothing changes": the cell's own (validation rows) where it was recorded,
        # else over every demonstration row (cells before 2026-12-16)
        base = cell.get("dynamics", {}).get("no_change_error", {}).get("mean")
        if base is None:
            base = (expert.get(("next", "observation")).float() - expert.get("observation").float()).norm(dim=-1).mean()
            base = float(base)
        if val.get("mean") is not None and base > 0:
            row |= {"no_change_mean": round(base, 6), "val_over_no_change": round(val["mean"] / base, 4)}
    print(json.dumps(row))
