"""How long `recipes/bc_ccil.py --preset quick` takes per task, end to end (the "≤ 10 minutes" promise).

    nice -n 19 python benchmarks/recipe_quick.py                          # every task with an expert, resumable
    python benchmarks/recipe_quick.py --tasks hopper coffee-pull --json

Each task is one fresh recipe process (``--preset quick --threads 1``, its own run directory under
``runs/bench/recipe_quick/``, nothing cached from an earlier run: demos load from the package, the
dynamics model and every policy are trained from scratch). Measured per task: wall time and the
process's own CPU time (user + system of the child, from ``resource.getrusage``). With one torch
thread the recipe keeps one core busy, so on a quiet machine its wall time is about its CPU time;
on a loaded machine (the results-table campaign beside it) wall time grows with the load while CPU
time does not, which is why both are reported. Rows land in ``runs/bench/recipe_quick/rows.json``
as each task finishes (a killed run resumes with the remaining tasks).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from torchrl_ccil.data.cache import atomic_write_json  # noqa: E402
from torchrl_ccil.suite import TASKS, make_expert  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--tasks", nargs="+", default=None,
               help="default: every registered task whose expert can be built here")
p.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "bench" / "recipe_quick")
p.add_argument("--preset", default="quick")
p.add_argument("--json", action="store_true")
args = p.parse_args()



def has_expert(task: str) -> bool:
    """Whether the task's expert can be built here (a neural expert still in training has no weights yet)."""
    try:
        make_expert(task)
    except FileNotFoundError:
        return False
    return True


tasks = args.tasks or [t for t in TASKS if has_expert(t)]
args.run_dir.mkdir(parents=True, exist_ok=True)
rows_path = args.run_dir / "rows.json"
rows = json.loads(rows_path.read_text()) if rows_path.exists() else []
done = {r["task"] for r in rows if r["preset"] == args.preset}
for task in tasks:
    if task in done:
        continue
    run_dir = args.run_dir / f"{task}-{args.preset}-{int(time.time())}"
    cmd = [sys.executable, str(ROOT / "recipes" / "bc_ccil.py"), "--task", task, "--preset", args.preset,
           "--threads", "1", "--run-dir", str(run_dir), "--no-progress"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with (run_dir.parent / f"{run_dir.name}.log").open("w") as log:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    load = os.getloadavg()[0]
    row = {"task": task, "preset": args.preset, "rc": rc, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
           "load_1min_at_end": round(load, 2)}
    rows.append(row)
    atomic_write_json(rows_path, rows)
    print(f"{task:24s} rc {rc}  wall {wall / 60:5.1f} min  cpu {cpu / 60:5.1f} min  (load {load:.1f})", flush=True)

machine = f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
print(f"machine: {machine}")
if args.json:
    print(json.dumps({"benchmark": "recipe_quick", "machine": machine, "rows": rows}))
