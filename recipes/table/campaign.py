"""The results-table campaign: every row through ``recipes/bc_ccil.py --preset paper``, one (row, seed) at a time,
resumable.

    python recipes/table/campaign.py --dry-run                      # what the table's protocol still needs
    nice -n 15 python recipes/table/campaign.py --tasks hopper ant  # run it (one process, one core)
    python recipes/table/campaign.py --status                       # fits and trainings in progress
    python recipes/table/campaign.py --protocol paper               # the paper's 10 seeds of every method
    python recipes/table/campaign.py --until 05:00                  # start nothing priced to end after 05:00

Protocols (:mod:`torchrl_ccil.suite.table`): ``table`` (default) runs seeds 40–44 of each row's ``bc``, ``noisebc``,
``ccil`` and its control (racing: seeds 40–59); ``paper`` seeds 40–49 of every method a row's config lists. Each
(row, seed) is one recipe run with ``--resume``: a killed campaign restarts where it stopped (model fits and BC
trainings continue from their resume files in ``runs/table/<row>/``); finished cells land in
``results/table/<row>/cells/``, the only thing to commit. Order: one seed of every row before the next seed.

Using several cores: one worker per core, each on its own rows (never more busy processes than cores: two
processes sharing a core take several times the CPU for the same work, ``benchmarks/RESULTS.md``). Freeze the
code the campaign runs in a worktree, so that editing the library never changes a campaign mid-way
(``--root``; cells and ``runs/`` still land in this checkout)::

    git worktree add --detach ../campaign HEAD
    OMP_NUM_THREADS=1 nohup nice -n 15 python recipes/table/campaign.py --root ../campaign --tasks pendulum-wall ant \
        > runs/table/worker_a.out 2>&1 &
    OMP_NUM_THREADS=1 nohup nice -n 15 python recipes/table/campaign.py --root ../campaign --tasks f1tenth \
        > runs/table/worker_b.out 2>&1 &

Rows whose model fits take hours (the drones: ~70 min per seed on a core) fit them first, one process per seed
(``--prefit``, ``bc_ccil.py --labels-only``); each prefit's wall time is recorded in
``results/table/<row>/prefit/`` (commit it with the cells: the cost table counts it). Logs:
``runs/table/<row>/campaign.log`` (each run's output) and ``runs/table/campaign.log`` (starts and ends).

A machine given back at a known time loses ``runs/`` with it, and so any fit still running then: ``--until HH:MM``
starts no run priced to end after that time, and fills the last minutes with the cells that need no model.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from torchrl_ccil.suite.table import PROTOCOLS, ROWS, VARIANTS, config_of, protocol

ROOT = Path(__file__).resolve().parents[2]


def status(tasks) -> None:
    """Each task's unfinished model fits and BC trainings, read from the files they resume from.

    The workers run with ``--no-progress`` (one line per finished stage, in ``runs/table/<task>/campaign.log``), so
    a stage of hours shows nothing there until it ends; its resume file (saved every minute) says how far it is.
    """
    import torch  # here: the campaign itself never imports it

    now = time.time()
    for task in tasks:
        run = ROOT / "runs" / "table" / task
        cfg_path = run / "config.json"
        if not cfg_path.exists():
            continue
        cfg = json.loads(cfg_path.read_text())
        lines = []
        for path in sorted(run.glob("dynamics/*.pt")) + sorted(run.glob("bc/*.pt")):
            state = torch.load(path, weights_only=True, map_location="cpu")
            if state.get("finished") or state.get("done"):
                continue
            age = (now - path.stat().st_mtime) / 60
            # saved every minute while it runs: an old file is a stage no worker is on (another seed's turn, or a
            # configuration since changed, whose file is never read again)
            idle = "" if age < 15 else "  [not advancing]"
            if "epoch" in state:
                lines.append(f"  fit {path.stem}: epoch {state['epoch']} of {cfg['dynamics']['epochs']} (best val "
                             f"{state['best_val']:.3g} at {state['best_epoch']}), saved {age:.0f} min ago{idle}"
                             + ("" if idle else _fit_eta(state, cfg["dynamics"])))
            else:
                lines.append(f"  bc  {path.stem}: step {state['step']} of {cfg['bc']['max_steps']}, "
                             f"saved {age:.0f} min ago{idle}")
        cells = len(list((ROOT / "results" / "table" / task / "cells").glob("*.json")))
        print(f"{task}: {cells} cells" + ("" if lines else ", nothing in progress"))
        if lines:
            print("\n".join(lines))


def _fit_eta(state: dict, dyn: dict) -> str:
    """Minutes left at the last five epochs' pace: at most (every epoch run), at least (early stopping's
    patience running out from here, if no later epoch improves)."""
    secs = [h["seconds"] for h in state.get("history", [])[-5:] if "seconds" in h]
    if not secs:
        return ""
    per_epoch = sum(secs) / len(secs)
    left = max(dyn["epochs"] - state["epoch"], 0)
    patience = dyn.get("patience")
    soonest = min(left, max(patience - state.get("bad_epochs", 0), 0)) if patience else left
    return f"; {per_epoch:.0f} s/epoch, {soonest * per_epoch / 60:.0f}–{left * per_epoch / 60:.0f} min left"


def _methods_of(task: str, wanted: list[str]) -> list[str]:
    """``wanted`` in the order of the task's config, less those the config does not run."""
    methods = config_of(task).get("methods", [])
    return [m for m in methods if m in wanted]


def record_prefit(task: str, seed: int, seconds: float, command: str) -> Path:
    """Keep a prefit's wall time beside the cells, ``results/table/<task>/prefit/<task>_s<seed>.json``.

    A cell's ``seconds`` holds the model fit only when the fit ran inside it; a prefit ran in its own
    process, so without this record the campaign's cost table would leave the longest stage out. A
    fit resumed over several runs adds each run's time (``runs`` counts them).
    """
    path = ROOT / "results" / "table" / task / "prefit" / f"{task}_s{seed}.json"
    old = json.loads(path.read_text()) if path.exists() else {"seconds": 0.0, "runs": 0}
    rec = {"task": task, "seed": seed, "seconds": old["seconds"] + seconds, "runs": old["runs"] + 1,
           "command": command, "machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1) + "\n")
    tmp.replace(path)  # never a half-written record
    return path


def prefit(args, env: dict, log: Path) -> None:
    """Every (task, seed)'s labels, development seeds first, ``args.jobs`` recipe processes at a time."""
    queue = [(task, seed) for task in args.tasks
             for seed in dict.fromkeys([*args.dev_seeds, *(args.seeds or protocol(task, args.protocol)[0])])]
    running: list[tuple[subprocess.Popen, str, float, object, tuple[str, int]]] = []
    while queue or running:
        while queue and len(running) < args.jobs:
            task, seed = queue.pop(0)
            cmd = [sys.executable, str(args.root / "recipes" / "bc_ccil.py"), "--task", task, "--preset", "paper",
                   "--seeds", str(seed), "--labels-only", "--resume", "--threads", str(args.threads),
                   "--run-dir", f"runs/table/{task}", "--cells-dir", f"results/table/{task}/cells", "--no-progress"]
            methods = [m for m in protocol(task, args.protocol)[1] if not args.methods or m in args.methods]
            methods = _methods_of(task, methods) or methods  # the config's order; a control it does not list
            cmd += ["--methods", *methods]
            print(" ".join(cmd), flush=True)
            if args.dry_run:
                continue
            task_log = ROOT / "runs" / "table" / task / f"prefit_s{seed}.log"  # one file per process: no interleaving
            task_log.parent.mkdir(parents=True, exist_ok=True)
            f = task_log.open("a")
            with log.open("a") as g:
                g.write(f"# {time.strftime('%F %T')} {' '.join(cmd)}\n")
            running.append((subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT),
                            f"{task} seed {seed}", time.time(), f, (task, seed)))
        time.sleep(0 if args.dry_run else 5)
        for item in [r for r in running if r[0].poll() is not None]:
            proc, name, t0, f, key = item
            f.close()
            running.remove(item)
            with log.open("a") as g:
                g.write(f"# rc {proc.returncode} after {time.time() - t0:.0f}s: prefit {name}\n")
            print(f"  prefit {name}: rc {proc.returncode} after {time.time() - t0:.0f}s", flush=True)
            if proc.returncode == 0:
                record_prefit(*key, time.time() - t0, " ".join(proc.args))


def parse_until(text: str) -> float:
    """``HH:MM`` (its next occurrence, local time) or an ISO date-time, as a Unix time."""
    try:
        if len(text) <= 5 and ":" in text:
            h, m = (int(x) for x in text.split(":"))
            now = datetime.datetime.now()
            at = now.replace(hour=h, minute=m, second=0, microsecond=0)
            return (at if at > now else at + datetime.timedelta(days=1)).timestamp()
        return datetime.datetime.fromisoformat(text).timestamp()
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--until {text!r}: give HH:MM or YYYY-MM-DDTHH:MM ({e})") from None


def _summarize():
    """The cost table's pricing (``summarize.py`` beside this file: one source for the price of a cell)."""
    spec = importlib.util.spec_from_file_location("summarize", Path(__file__).with_name("summarize.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the file runs
    spec.loader.exec_module(mod)
    mod.HERE = ROOT / "results" / "table"  # the cells this campaign writes (ROOT is patched in tests)
    return mod


def fitting(row: str, seed: int, methods: list[str], seconds_left: float, protocol_name: str, summarize=None):
    """``(methods, why, seconds)``: the methods of one recipe run that finish in ``seconds_left``, why the rest
    wait, and the price of those that run.

    Priced as ``results/table.md``'s cost table prices them (each missing cell at its method's measured mean on the
    row, a seed's prefit fit where the row's fits run apart). When the whole run does not fit, the cells that need
    no model (``bc``, ``noisebc``) go alone where they fit: a session that ends at a known time fills its last
    minutes with cells that land, not with a model fit that the next machine starts again."""
    summarize = summarize or _summarize()
    price = summarize.row_price(row, summarize.summarize_task(row), summarize.estimates(), protocol_name)
    whole = price.run_seconds(seed, methods)
    if whole <= seconds_left:
        return methods, "", whole
    why = (f"priced {whole / 60:.0f} min, {seconds_left / 60:.0f} min left" if not math.isnan(whole)
           else "not priced yet (no cell or estimate of this row)")
    cheap = [m for m in methods if m in summarize.NO_MODEL]
    if cheap and cheap != methods and price.run_seconds(seed, cheap) <= seconds_left:
        return cheap, f"{' '.join(m for m in methods if m not in cheap)} wait: {why}", price.run_seconds(seed, cheap)
    return [], f"waits: {why}", 0.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(ROWS))
    p.add_argument("--protocol", choices=PROTOCOLS, default="table",
                   help="table (default): seeds 40-44 of each row's bc, noisebc, ccil and control (racing 40-59); "
                        "paper: seeds 40-49 of every method a row's config lists")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="only these of the protocol's seeds")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--methods", nargs="+", default=None,
                   help="only these methods of each task's config (default: all of them); the others' cells wait "
                        "for a later run, so a short session can land the core methods of one more seed first")
    p.add_argument("--prefit", action="store_true",
                   help="only fit each (task, seed)'s models and cache its labels, the development seed's too, one "
                        "process per seed, --jobs at a time (bc_ccil.py --labels-only), then stop: for rows whose "
                        "model fits take hours (the drones' 240k transitions), so both cores fit side by side; the "
                        "campaign's normal run then reads them back")
    p.add_argument("--jobs", type=int, default=2, help="--prefit: processes at a time (default: the two cores)")
    p.add_argument("--dev-seeds", type=int, nargs="+", default=[1],
                   help="--prefit: the development seeds the recipe's width selection uses (its select_seeds)")
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--status", action="store_true",
                   help="print the model fits and BC trainings in progress (from their resume files) and exit")
    p.add_argument("--until", type=parse_until, default=None, metavar="HH:MM",
                   help="start no run priced to end after this time (HH:MM next, or YYYY-MM-DDTHH:MM): each "
                        "(row, seed) is priced as results/table.md's cost table prices its cells; one that does not "
                        "fit runs its bc/noisebc cells alone where those fit, else waits for a later campaign. For a "
                        "machine that is given back at a known time: what runs past it is lost with runs/")
    p.add_argument("--root", type=Path, default=ROOT,
                   help="checkout whose code runs (e.g. a `git worktree` frozen at one commit, so edits to the "
                        "working tree never change a campaign mid-way); cells and runs/ still land in ./")
    args = p.parse_args()
    if args.status:
        status(args.tasks)
        return
    env = {**os.environ, "PYTHONPATH": str(args.root.resolve())}
    # a worker is one process on one core: a recipe that could spread its cells over processes is told not to
    config = args.root / "torchrl_ccil" / "suite" / "experiment" / "config.py"
    one_process = ["--jobs", "1"] if config.exists() and "jobs: int" in config.read_text() else []

    log = ROOT / "runs" / "table" / "campaign.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    if args.prefit:
        prefit(args, env, log)
        return
    plans = {task: protocol(task, args.protocol) for task in args.tasks}
    seeds = sorted({s for seeds, _ in plans.values() for s in seeds if args.seeds is None or s in args.seeds})
    waited, pricing = 0, (_summarize() if args.until is not None else None)
    planned = time.time() if args.dry_run else 0.0  # a dry run's clock: now plus the runs it listed
    for seed in seeds:
        for task in args.tasks:
            task_seeds, methods = plans[task]
            methods = [m for m in methods if not args.methods or m in args.methods]
            if seed not in task_seeds or not methods:
                continue  # not in this row's protocol, or none of the methods asked for
            row, task_name = task, VARIANTS.get(task, task)
            cells = ROOT / "results" / "table" / row / "cells"
            methods = [m for m in methods if not (cells / f"{task_name}_s{seed}_{m}.json").exists()]
            if not methods:
                continue  # every cell already landed
            if args.until is not None:  # the dry run shows what would wait, its clock moved by each run's price
                methods, why, priced = fitting(row, seed, methods, args.until - (planned or time.time()), args.protocol,
                                               pricing)
                if args.dry_run:
                    planned += priced
                if why:
                    waited += 1
                    print(f"{row} seed {seed}: {why}", flush=True)
                if not methods:
                    continue
            cmd = [sys.executable, str(args.root / "recipes" / "bc_ccil.py"), "--task", task_name, "--preset",
                   "paper", "--seeds", str(seed), "--methods", *methods,
                   "--resume", "--threads", str(args.threads), "--run-dir", f"runs/table/{row}", "--no-progress"]
            cmd += ["--cells-dir", f"results/table/{row}/cells", *one_process]  # the table's (a user's run: runs/)
            if row in VARIANTS:
                cmd += ["--config", str(args.root / "recipes" / "configs" / f"{row}.json")]
            print(" ".join(cmd), flush=True)
            if args.dry_run:
                continue
            t0 = time.time()
            # the recipe's output in its task's own log (four workers in one file interleave line by line);
            # the shared log keeps one start and one end line per run
            task_log = ROOT / "runs" / "table" / task / "campaign.log"
            task_log.parent.mkdir(parents=True, exist_ok=True)
            head = f"# {time.strftime('%F %T')} {' '.join(cmd)}\n"
            with log.open("a") as f:
                f.write(head)
            with task_log.open("a") as f:
                f.write(head)
                f.flush()
                rc = subprocess.call(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
                f.write(f"# rc {rc} after {time.time() - t0:.0f}s\n")
            with log.open("a") as f:
                f.write(f"# rc {rc} after {time.time() - t0:.0f}s: {task} seed {seed} ({task_log.relative_to(ROOT)})\n")
            print(f"  rc {rc} after {time.time() - t0:.0f}s", flush=True)
    if waited:
        print(f"{waited} runs (or parts) waited for --until: run the campaign again on the next machine", flush=True)


if __name__ == "__main__":
    main()
