"""Does ensemble disagreement find the labels the true simulator says are wrong? (Hopper, Walker2d, ...)

    nice -n 10 python recipes/trust/audit_filter.py --task hopper                # dev seed 1, K = 5
    python recipes/trust/audit_filter.py --task hopper --epochs 2 --quick        # smoke

On a development seed (never an evaluation seed): fit a K-model ensemble with the task's
authors' config (``recipes/configs/<task>.json``; ``--epochs`` may cut the epoch count, stated
in the output), make every label unfiltered, execute each label in the true simulator
(``TaskSpec.ground_truth``) and compare, for thresholds at the expert rows' own disagreement
percentiles: which labels the filter removes (precision and recall against "the label is
wrong": its gap exceeds its bound, and, since the bound is loose, its gap exceeds 5× the
simulator-vs-data floor at the median), and the audit gap of what is kept. Writes
``results/trust/<task>.json``; ``recipes/trust/summarize.py`` builds ``results/trust.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil import CCILAugment  # noqa: E402
from torchrl_ccil.suite import load_demos, task_spec  # noqa: E402
from torchrl_ccil.suite.report import atomic_write_json, label_gaps  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="hopper")
p.add_argument("--ensemble", type=int, default=5)
p.add_argument("--epochs", type=int, default=0, help="0: the config's")
p.add_argument("--seed", type=int, default=1, help="a development seed")
p.add_argument("--threads", type=int, default=1)
p.add_argument("--lipschitz", default="", help="override the config's option; stated in the output")
p.add_argument("--L", type=float, default=0.0)
p.add_argument("--lam", type=float, default=0.0)
p.add_argument("--quick", action="store_true")
p.add_argument("--out", default="")
args = p.parse_args()
torch.set_num_threads(args.threads)

spec = task_spec(args.task)
if spec.ground_truth is None:
    raise SystemExit(f"{args.task}: no ground truth ({spec.no_ground_truth_reason})")
config = json.loads((ROOT / "recipes" / "configs" / f"{args.task}.json").read_text())
dyn = dict(config.get("dynamics", {}))
lab = {k: v for k, v in config.get("labels", {}).items() if k in ("technique", "solver", "epsilon", "delta",
                                                                    "num_labels")}
if args.epochs:
    dyn["epochs"] = args.epochs
overrides = {k: v for k, v in (("lipschitz", args.lipschitz), ("L", args.L), ("lam", args.lam)) if v}
if overrides:
    dyn.update(overrides)
if args.quick:
    dyn["hidden_sizes"] = (32, 32)
t0 = time.perf_counter()
rb = load_demos(args.task, allow_pickle=True, progress=False)
if args.quick:
    from torchrl_ccil.data import make_replay_buffer

    rb = make_replay_buffer(rb.storage[:][:3000])
dyn["hidden_sizes"] = tuple(dyn.get("hidden_sizes", (512, 512)))
aug = CCILAugment(**lab, ensemble=args.ensemble, seed=args.seed, progress=not args.quick and sys.stderr.isatty(),
                  **dyn).fit(rb)
fit_s = time.perf_counter() - t0
labels = aug.generate(rb)
expert = rb.storage[:]
step = spec.ground_truth()
floor, _ = label_gaps(step, expert)
gap, kept = label_gaps(step, labels)
lab_kept = labels[kept]
bound = lab_kept["ccil", "bound"]
spread = lab_kept["ccil", "disagreement"]
floor_p50 = float(floor.median())
wrong = {"gap > bound": gap > bound, "gap > 5x floor p50": gap > 5 * floor_p50}


def ranks(x: torch.Tensor) -> torch.Tensor:
    return x.argsort().argsort().double()


spearman = float(torch.corrcoef(torch.stack([ranks(spread), ranks(gap)]))[0, 1])
rows = []
for pct in ("p50", "p90", "p95", "p99"):
    limit = aug.report.disagreement[pct]
    removed = spread > limit
    row = {"threshold": pct, "limit": limit, "removed": float(removed.double().mean()),
           "kept_gap_mean": float(gap[~removed].mean()) if (~removed).any() else None,
           "kept_gap_p90": float(gap[~removed].quantile(0.9)) if (~removed).any() else None,
           "removed_gap_mean": float(gap[removed].mean()) if removed.any() else None}
    for name, bad in wrong.items():
        tp = int((removed & bad).sum())
        row[f"precision[{name}]"] = tp / int(removed.sum()) if removed.any() else None
        row[f"recall[{name}]"] = tp / int(bad.sum()) if bad.any() else None
        row[f"wrong_rate[{name}]"] = float(bad.double().mean())
    rows.append(row)
out = {
    "task": args.task, "seed": args.seed, "ensemble": args.ensemble,
    "dynamics": {**dyn, "hidden_sizes": list(dyn["hidden_sizes"])},
    "labels_config": lab, "epochs_note": "cut by --epochs" if args.epochs else "the config's",
    "overrides": overrides,
    "val_error_p50": aug.report.val_error["p50"], "epochs_run": aug.report.epochs_run,
    "expert_disagreement": aug.report.disagreement, "labels": int(labels.shape[0]), "audited": int(kept.sum()),
    "gap_mean": float(gap.mean()), "gap_p90": float(gap.quantile(0.9)), "floor_p50": floor_p50,
    "within_bound": float((gap <= bound).double().mean()), "spearman_disagreement_gap": spearman,
    "thresholds": rows, "fit_seconds": fit_s, "quick": args.quick,
    "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s)",
    "command": "python recipes/trust/audit_filter.py " + " ".join(sys.argv[1:]),
}
print(json.dumps(out, indent=1))
if not args.quick:
    atomic_write_json(args.out or ROOT / "results" / "trust" / f"{args.task}.json", out)
