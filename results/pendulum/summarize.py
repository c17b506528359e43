"""Tables for results/pendulum.md from whatever cells results/pendulum/<task>/cells/ hold.

    python results/pendulum/summarize.py > results/pendulum/tables.md

These cells came from the recipe as of commit 28f099a (its config layout and reporting),
which this script loads from git history; the current recipe writes results/table/.
"""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RECIPE_COMMIT = "28f099a"
_old = ROOT / "runs" / f"bc_ccil_{RECIPE_COMMIT}.py"
if not _old.exists():
    _old.parent.mkdir(parents=True, exist_ok=True)
    source = subprocess.check_output(["git", "show", f"{RECIPE_COMMIT}:recipes/bc_ccil.py"], cwd=ROOT, text=True)
    _old.write_text(source)
_spec = importlib.util.spec_from_file_location("bc_ccil_v0", _old)
bc_ccil = importlib.util.module_from_spec(_spec)
sys.modules["bc_ccil_v0"] = bc_ccil  # dataclasses resolve their module while the file executes
_spec.loader.exec_module(bc_ccil)

for task in ("pendulum", "pendulum-wall"):
    run = ROOT / "results" / "pendulum" / task
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        continue
    cfg = bc_ccil.Config(**json.loads(cfg_path.read_text()))
    cells = [json.loads(p.read_text()) for p in sorted((run / "cells").glob("*.json"))]
    seeds = sorted({c["seed"] for c in cells if all(
        any(d["seed"] == c["seed"] and d["method"] == m for d in cells) for m in cfg.methods)})
    cells = [c for c in cells if c["seed"] in seeds]  # only seeds with every method done
    if not cells:
        continue
    cfg = dataclasses.replace(cfg, seeds=seeds)
    expert = {str(n): bc_ccil.evaluate(bc_ccil.make_expert(task), task, episodes=cfg.eval_episodes, seed=10_000,
                                       obs_noise=n, act_noise=n, noise_mode=cfg.noise_mode).to_dict()
              for n in cfg.eval_noise}
    summary = bc_ccil.summarize(cfg, cells, expert, None)
    cmd = (f"--task {task} --preset paper --dyn_epochs {cfg.dyn_epochs} --seeds "
           + " ".join(str(s) for s in range(40, 50)) + f" --run_dir results/pendulum/{task} --resume true")
    print(bc_ccil.markdown(cfg, summary, expert, cmd.split()))
    bc_ccil.plots(cfg, summary, bc_ccil.load_demos(task, None, seed=cfg.demo_seed), run)
