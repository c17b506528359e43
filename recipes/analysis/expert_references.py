"""Do the experts' reference scores, made again, match the ones made before the table's cells were moved out?

    python recipes/analysis/expert_references.py

Each row's ``results/table/<row>/expert.json`` (the expert evaluated at every noise level, 100 episodes, seed 0)
was removed on 2026-12-24 with the cells that did not reproduce (``results/table/cells_other_inputs.md``) and is
made again by the row's next recipe run. This script reads, for every row whose file is back, the version git
held before the removal and compares the two: per level, the mean return then and now, and whether the 100
episode returns agree bit for bit. Each row names its expert's kind: *neural* where the expert is a network
(``torchrl_ccil/suite/experts/weights/<task>.pt``: SAC or distilled BC), else *computed* (LQR, scripted
MetaWorld, the drones' PID, pure pursuit). The question it answers: did the simulation of the older cells differ
only where a network's matrix products enter (a processor whose kernels round differently), or everywhere?
Writes ``results/table/expert_references.json``; needs a git checkout of the project.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from torchrl_ccil.suite.experts import expert_weights_path
from torchrl_ccil.suite.report import atomic_write_json

ROOT = Path(__file__).resolve().parents[2]
ROUNDING = 0.001  # episode returns are stored to 3 decimals (the recipe's cells and expert.json)
TABLE = ROOT / "results" / "table"

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--out", type=Path, default=TABLE / "expert_references.json")
args = p.parse_args()


def git(*argv: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *argv], check=True, capture_output=True, text=True).stdout


rows = {}
for path in sorted(TABLE.glob("*/expert.json")):
    rel = path.relative_to(ROOT).as_posix()
    removed = git("log", "--diff-filter=D", "--format=%H", "-1", "--", rel).strip()
    if not removed:  # never removed (the pendulum's was kept: its simulation is torch's own)
        continue
    before = json.loads(git("show", f"{removed}^:{rel}"))
    now = json.loads(path.read_text())
    task = now.get("task", path.parent.name)
    compared = {}
    for level in sorted(before["eval"].keys() & now["eval"].keys(), key=float):
        then_eval, now_eval = before["eval"][level], now["eval"][level]
        a, b = then_eval.get("returns") or [], now_eval.get("returns") or []
        compared[level] = {
            "return_mean": [round(then_eval["return_mean"], 3), round(now_eval["return_mean"], 3)],
            "episodes_identical": a == b,
            # the returns are stored to 3 decimals: a difference of 0.001 can be the last digit's rounding of
            # returns that differ in float32's last bits
            "episodes_max_difference": max((abs(x - y) for x, y in zip(a, b)), default=None) if len(a) == len(b)
            else None,
        }
    rows[path.parent.name] = {
        "task": task,
        "expert": "neural" if expert_weights_path(task).exists() else "computed",
        "removed_in": removed[:7],
        "levels": compared,
        "identical": all(c["episodes_identical"] for c in compared.values()) and bool(compared),
        "within_rounding": bool(compared) and all(c["episodes_max_difference"] is not None
                                                  and c["episodes_max_difference"] <= ROUNDING + 1e-9
                                                  for c in compared.values()),
    }


def split(kind: str) -> dict:
    mine = {n: r for n, r in rows.items() if r["expert"] == kind}
    return {"identical": [n for n, r in mine.items() if r["identical"]],
            "within_rounding": [n for n, r in mine.items() if not r["identical"] and r["within_rounding"]],
            "differ": [n for n, r in mine.items() if not r["within_rounding"]]}


kinds = {kind: split(kind) for kind in sorted({r["expert"] for r in rows.values()})}
out = {
    "question": __doc__.split("\n")[0],
    "command": "python recipes/analysis/expert_references.py",
    "rows": rows,
    "by_kind": kinds,
}
atomic_write_json(args.out, out)
for kind, found in kinds.items():
    print(f"{kind}: identical {found['identical'] or '-'}; within the stored rounding (0.001) "
          f"{found['within_rounding'] or '-'}; differ {found['differ'] or '-'}")
print(f"wrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
