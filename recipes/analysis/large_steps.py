"""Which tasks' demonstrations hold transitions that step far past all the others (what `LargeStepWarning` flags).

    python recipes/analysis/large_steps.py                     # every task with demonstrations on this machine
    python recipes/analysis/large_steps.py --tasks drone-hover pendulum-wall

Per task, over the recipe's demonstrations (``--preset paper``): the median, p99 and largest ‖s' − s‖, the largest
over the p99, and how many rows step more than ``LARGE_STEP_FACTOR`` × the p99 (with and without the rows the task's
``exclude_key`` flags). Writes ``results/table/large_steps.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import warnings
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
from torchrl_ccil.dynamics.training import LARGE_STEP_FACTOR  # noqa: E402
from torchrl_ccil.suite import (
    TASKS,  # noqa: E402
    experiment,  # noqa: E402
)
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--tasks", nargs="+", default=list(TASKS))
args = p.parse_args()
warnings.simplefilter("ignore")
rows = {}
for task in args.tasks:
    try:
        cfg = experiment.parse_config(["--task", task, "--preset", "paper"])
        expert = experiment.expert_transitions(cfg)
    except (SystemExit, Exception) as e:  # no demonstrations or no expert here: said, not hidden
        print(f"{task}: skipped ({type(e).__name__}: {str(e)[:100]})", flush=True)
        continue
    step = (expert["next", "observation"] - expert["observation"]).float().norm(dim=-1)
    p99 = float(step.quantile(0.99))
    row = {"rows": int(step.numel()), "p50": float(step.median()), "p99": p99, "max": float(step.max()),
           "max_over_p99": float(step.max()) / p99 if p99 > 0 else None,
           "over_factor": int((step > LARGE_STEP_FACTOR * p99).sum())}
    if cfg.exclude_key:
        keep = ~expert[cfg.exclude_key].reshape(-1)
        p99_kept = float(step[keep].quantile(0.99))
        row |= {"exclude_key": cfg.exclude_key, "flagged": int((~keep).sum()),
                "over_factor_unflagged": int((step[keep] > LARGE_STEP_FACTOR * p99_kept).sum())}
    rows[task] = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}
    print(task, json.dumps(rows[task]), flush=True)
out = ROOT / "results" / "table" / "large_steps.json"
saved = json.loads(out.read_text())["tasks"] if out.exists() else {}
atomic_write_json(out, {"factor": LARGE_STEP_FACTOR, "tasks": {**saved, **rows},
                                "command": "python recipes/analysis/large_steps.py " + " ".join(sys.argv[1:]),
                                "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"})
