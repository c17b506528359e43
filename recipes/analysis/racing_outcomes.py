"""Racing's per-seed outcomes at both training budgets: is the paper's CCIL 56.4 % vs BC 31.9 % within seed noise?

    python recipes/analysis/racing_outcomes.py

Reads the cells of the two racing rows (``results/table/f1tenth/cells/``, the equal budget, and
``results/table/f1tenth-paper-budget/cells/``, the authors' batch and epochs) and writes
``results/table/f1tenth/outcomes.json``. Per row and method, at n = 0 and at the row's headline level (read from
``results/table/verdicts.json``): each seed's success rate, the seeds whose policy laps (success ≥ 50 %), mean ±
std over seeds; CCIL − BC paired over the seeds both have (Student-t 95 % interval, ``scipy.stats``); and the
question the paper's Table 2 raises, answered from the row's own outcomes: if BC and CCIL were one method whose
seeds score as the row's BC and CCIL seeds do (the two pooled), how often would an experiment of ten seeds each
show CCIL ahead by at least the paper's 24.5 points (10,000 draws with replacement)?
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
from scipy import stats

from torchrl_ccil.suite.report import atomic_write_json

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "results" / "table"
ROWS = {"f1tenth": "equal budget (the table's row)", "f1tenth-paper-budget": "the authors' budget"}
METHODS = ("bc", "noisebc", "ccil", "ccil-isotropic")
LAPS = 0.5  # a seed "laps" when at least half its episodes finish: outcomes are bimodal (0 % or > 50 %)

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--draws", type=int, default=10_000)
p.add_argument("--experiment-seeds", type=int, default=10, help="seeds per method in the resampled experiment "
               "(the paper's ten)")
p.add_argument("--out", type=Path, default=TABLE / "f1tenth" / "outcomes.json")
args = p.parse_args()

paper = json.loads((ROOT / "results" / "paper.json").read_text())["racing_success"]
paper_gap = paper["ccil"] - paper["bc"]
verdicts = json.loads((TABLE / "verdicts.json").read_text())
rng = np.random.default_rng(0)
out = {"command": "python recipes/analysis/racing_outcomes.py", "machine": f"{platform.machine()}",
       "paper": paper, "paper_gap": paper_gap, "laps_at": LAPS, "draws": args.draws,
       "experiment_seeds": args.experiment_seeds, "rows": {}}
for row, what in ROWS.items():
    cells = [json.loads(f.read_text()) for f in sorted((TABLE / row / "cells").glob("*.json"))]
    levels = {"n = 0": "0.0", "headline": verdicts[row]["n"]}
    res = {"what": what, "headline_level": verdicts[row]["n"], "levels": {}}
    for name, level in levels.items():
        per = {m: {c["seed"]: c["eval"][level]["success_rate"] for c in cells if c["method"] == m} for m in METHODS}
        lv = {"methods": {}}
        for m, seeds in per.items():
            x = np.array([seeds[s] for s in sorted(seeds)])
            lv["methods"][m] = {"seeds": sorted(seeds), "success": [round(float(v), 4) for v in x],
                                "mean": float(x.mean()), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
                                "seeds_that_lap": int((x >= LAPS).sum())}
        shared = sorted(set(per["bc"]) & set(per["ccil"]))
        d = np.array([per["ccil"][s] - per["bc"][s] for s in shared])
        lo, hi = stats.t.interval(0.95, d.size - 1, loc=d.mean(), scale=stats.sem(d)) if d.size > 1 else (None, None)
        lv["ccil_minus_bc"] = {"seeds": len(shared), "mean": float(d.mean()),
                               "t95": None if lo is None else [float(lo), float(hi)]}
        # the null the paper's gap is read against: one method, the row's BC and CCIL seeds its outcomes
        pooled = np.array([per["bc"][s] for s in shared] + [per["ccil"][s] for s in shared])
        k = args.experiment_seeds
        a = rng.choice(pooled, size=(args.draws, k)).mean(1)
        b = rng.choice(pooled, size=(args.draws, k)).mean(1)
        lv["one_method_null"] = {"outcomes": int(pooled.size), "gap_sd": float((a - b).std()),
                                 "share_at_least_paper_gap": float(((a - b) >= paper_gap).mean()),
                                 "share_either_way": float((np.abs(a - b) >= paper_gap).mean())}
        res["levels"][name] = lv
    out["rows"][row] = res
atomic_write_json(args.out, out)
for row, res in out["rows"].items():
    print(f"{row} ({res['what']}):")
    for name, lv in res["levels"].items():
        ms = ", ".join(f"{m} {v['mean']:.0%} ± {v['std']:.0%} ({v['seeds_that_lap']}/{len(v['seeds'])} lap)"
                       for m, v in lv["methods"].items())
        d, null = lv["ccil_minus_bc"], lv["one_method_null"]
        t95 = "t [–]" if d["t95"] is None else f"t [{d['t95'][0]:+.1%}, {d['t95'][1]:+.1%}]"
        print(f"  {name}: {ms}; CCIL − BC {d['mean']:+.1%} {t95} over "
              f"{d['seeds']} seeds; one method, {args.experiment_seeds} seeds each: gap sd {null['gap_sd']:.1%}, "
              f"≥ the paper's {paper_gap:+.1%} in {null['share_at_least_paper_gap']:.1%} of draws "
              f"({null['share_either_way']:.1%} either way)")
print(f"wrote {args.out}")
