"""Measure committed cells again with this checkout's code and say whether they come out bit for bit the same.

    python recipes/table/reproduce.py results/table/hopper/cells/hopper_s41_bc.json
    python recipes/table/reproduce.py --root ../campaign results/table/*/cells/*_s40_bc.json   # another checkout's code
    nice -n 10 python recipes/table/reproduce.py results/table/*/cells/*_s40_bc.json --out results/table/reproduced.json

Each cell is run as the campaign ran it (``recipes/bc_ccil.py --preset paper --resume --threads 1``, the row's
``--config`` for a variant row) in a scratch directory holding only the row's width-selection cells and its
``expert.json`` (so the width is the one the cell used and nothing else is reused: the dynamics model, the labels
and the policy are made afresh). Every number under ``eval`` (each episode's return included) is compared with the
committed cell's; the verdict and the first difference are printed, and with ``--out`` kept in a JSON record.
``--root`` measures with another checkout's code (a worktree of an older commit, or the campaign's frozen one,
so that editing this checkout during a long sweep changes nothing), as ``campaign.py --root`` does.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from torchrl_ccil.suite.table import VARIANTS

ROOT = Path(__file__).resolve().parents[2]


def first_difference(old: dict, new: dict) -> str | None:
    """Where two cells' ``eval`` differ (``None``: nowhere)."""
    for level in sorted(set(old) | set(new)):
        a, b = old.get(level), new.get(level)
        if a is None or b is None:
            return f"noise level {level} only in the {'new' if a is None else 'committed'} cell"
        for key in ("return_mean", "return_std", "success_rate", "episodes", "returns"):
            if a.get(key) != b.get(key):
                return f"n = {level}, {key}: {str(a.get(key))[:60]} committed, {str(b.get(key))[:60]} now"
    return None


def reproduce(cell_path: Path, scratch: Path, root: Path = ROOT) -> dict:
    cell = json.loads(cell_path.read_text())
    row_dir = cell_path.parent.parent
    row, task, seed, method = row_dir.name, cell["task"], cell["seed"], cell["method"]
    out = scratch / row
    (out / "cells").mkdir(parents=True)
    if (row_dir / "select").exists():
        shutil.copytree(row_dir / "select", out / "select")
    if (row_dir / "expert.json").exists():
        shutil.copy(row_dir / "expert.json", out / "expert.json")
    cmd = [sys.executable, str(root / "recipes" / "bc_ccil.py"), "--task", task,
           "--preset", cell.get("preset", "paper"), "--seeds", str(seed), "--methods", method, "--resume",
           "--threads", "1", "--no-progress", "--run-dir", str(scratch / "run" / row),
           "--cells-dir", str(out / "cells")]
    if row in VARIANTS:
        cmd += ["--config", str(root / "recipes" / "configs" / f"{row}.json")]
    t0 = time.perf_counter()
    env = {**os.environ, "OMP_NUM_THREADS": "1",  # as the campaign's workers ran, on the root's package
           "PYTHONPATH": str(root.resolve())}
    run = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    record = {"cell": str(cell_path.relative_to(ROOT)), "code_then": cell.get("code", {}).get("commit"),
              "seconds": round(seconds, 1)}
    new_path = out / "cells" / cell_path.name
    if run.returncode != 0 or not new_path.exists():
        return record | {"identical": False, "error": run.stderr.strip().splitlines()[-1:] or ["no cell written"]}
    new = json.loads(new_path.read_text())
    diff = first_difference(cell["eval"], new["eval"])
    kept = ("hidden", "steps_run", "best_val_loss", "final_val_loss")
    return record | {"identical": diff is None, "difference": diff,
                     "bc_then": {k: cell.get("bc", {}).get(k) for k in kept},
                     "bc_now": {k: new.get("bc", {}).get(k) for k in kept}, "new_cell": new}


def code_now(root: Path = ROOT) -> dict:
    def git(*args):
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True).stdout.strip()
    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("cells", nargs="+", type=Path, help="committed cell files (results/table/<row>/cells/*.json)")
    p.add_argument("--out", type=Path, default=None, help="keep the records in this JSON file (added to it)")
    p.add_argument("--keep", type=Path, default=None, help="write each cell as measured now into this folder")
    p.add_argument("--root", type=Path, default=ROOT, help="the checkout whose code measures (default: this one)")
    args = p.parse_args()
    kept = json.loads(args.out.read_text()) if args.out and args.out.exists() else {"records": []}
    kept.setdefault("commands", []).append(" ".join(["python recipes/table/reproduce.py", *map(str, args.cells),
                                                      *(["--out", str(args.out)] if args.out else []),
                                                      *(["--root", str(args.root)] if args.root != ROOT else [])]))
    for path in args.cells:
        with tempfile.TemporaryDirectory(prefix="reproduce_") as scratch:
            rec = reproduce(path.resolve(), Path(scratch), args.root)
        rec |= {"code_now": code_now(args.root), "machine": f"{platform.machine()}, torch threads 1"}
        new_cell = rec.pop("new_cell", None)
        if args.keep and new_cell is not None:  # the cell as measured now, to compare with another checkout's
            args.keep.mkdir(parents=True, exist_ok=True)
            (args.keep / path.name).write_text(json.dumps(new_cell, indent=1) + "\n")
        verdict = "identical" if rec["identical"] else f"DIFFERS ({rec.get('difference') or rec.get('error')})"
        print(f"{rec['cell']}: {verdict} [{rec['seconds']:.0f}s; made by {rec['code_then'] or 'unrecorded code'}]",
              flush=True)
        kept["records"] = [r for r in kept["records"] if r["cell"] != rec["cell"]] + [rec]
        if args.out:
            args.out.write_text(json.dumps(kept, indent=1) + "\n")


if __name__ == "__main__":
    main()
