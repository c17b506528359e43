"""Where a seed's cached labels lie relative to the expert's own steps (the numbers in reading.md).

    python results/table/label_geometry.py --tasks coffee-pull hopper walker2d --seed 40

Reads the label caches the recipe wrote (``runs/table/<task>/labels/<task>_s<seed>_reg_*.pt``) and
the task's demonstrations, and prints ``torchrl_ccil.suite.report.label_geometry`` for each task.
Cells written by the recipe from now on carry the same numbers under ``"geometry"``.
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
    print(json.dumps({"task": task, "seed": args.seed, "labels": labels.shape[0],
                      **{k: round(v, 4) for k, v in label_geometry(labels, expert).items()}}))
