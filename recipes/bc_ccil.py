"""BC vs NoiseBC vs CCIL, with controls, on any task of the suite.

    python recipes/bc_ccil.py                                   # quick: pendulum, 1 seed, bc/ccil/ccil-states
    python recipes/bc_ccil.py --task hopper --preset quick      # any task end to end in minutes
    python recipes/bc_ccil.py --task hopper --preset paper --resume   # the table's protocol, seeds 40-49
    python recipes/bc_ccil.py --task drawer-close --preset paper --seeds 40 --methods bc ccil
    python recipes/bc_ccil.py --dataset minari:mujoco/hopper/expert-v0  # your own data (+ --env <Gymnasium id>)
    python recipes/bc_ccil.py --help                            # the flags, their defaults and choices (--help-all)

Per (task, seed): expert demonstrations (TorchRL ``Collector``, cached) → dynamics model (``CCILAugment.fit``) →
corrective labels (``CCILAugment.write_labels``), audited in the true simulator where the task has one → BC with
``torchrl.objectives.BCLoss`` for each method → evaluation over ``eval.episodes`` episodes at each disturbance level.

Methods: ``bc`` (expert rows only); ``noisebc`` (the authors' NoiseBC: a random half of each batch gets
``scale·U[0, 1)`` in standardized units); ``noisebc-matched`` (Gaussian noise on every row, its mean norm this
seed's mean CCIL label distance: is it just noise?); ``ccil`` (expert rows plus accepted labels); ``ccil-states``
(the label states with the source row's expert action: the pairing, or smoothing?); ``ccil-isotropic`` (each
label's displacement turned to a random direction, same standardized length: where the label lies, or any state
that near?); ``ccil-unreg`` (an unregularized model); ``ccil-online`` (``rb.append_transform(CCILAugment(...))``,
fresh labels per batch); ``ccil-filtered`` (an ensemble's labels without those its members disagree on);
``ccil-selected`` (the model the paper's bound picks on a development seed, ``results/trust/<task>_selection.json``).

One BC rule for every method: the width is chosen per method among ``bc.hidden_candidates`` on the development
seeds (never the evaluation seeds); every policy squashes its action into the env's box and trains
``bc.max_steps`` steps on a cosine schedule; a held-out slice of each method's own rows gives the validation loss.
Settings: ``recipes/configs/<task>.json`` (the authors', ``../shared/docs/reference-facts.md`` §4), then
``--config``, the preset, the command line; the pieces are in :mod:`torchrl_ccil.suite.experiment`.

Outputs: one JSON per (task, seed, method) in ``cells_dir`` (default ``<run_dir>/cells``; the campaign passes
``results/table/<task>/cells``), each with the settings it was measured under; logs, label caches and resume files
in ``run_dir`` (ignored by git). ``--resume`` skips finished cells and continues a killed fit or training where it
stopped; a run whose settings differ from a finished cell's of the row stops and names the difference.
"""

from __future__ import annotations

import os

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
# torch's OpenMP threads spin while they wait: beside other CPU-bound work that took 3.4× the CPU for the same
# training; sleeping threads keep a busy machine's run 3× faster (benchmarks/RESULTS.md). Read once, before torch
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from torchrl_ccil.dynamics import flush_denormals  # noqa: E402
from torchrl_ccil.progress import progress  # noqa: E402
from torchrl_ccil.suite.experiment import (  # noqa: E402
    LABEL_KIND,
    Seed,
    check_row,
    choose_threads,
    demos_digest,
    estimate_minutes,
    expert_transitions,
    make_logger,
    measured_config,
    parse_cli,
    quick_dynamics_epochs,
    reference_eval,
    run_eval,
    run_parallel,
    select_width,
)
from torchrl_ccil.suite.report import atomic_write_json, cell_line, code_version, summary_lines  # noqa: E402

CONFIG_DIR = Path(__file__).parent / "configs"
warnings.filterwarnings("ignore", message="The name target_actor_network_params")  # BCLoss on an Actor: harmless


def prefit(cfg, expert, run_dir: Path, figure_dir: Path) -> None:
    """``--labels-only``: fit each seed's models and cache its labels for every method that needs them."""
    kinds = list(dict.fromkeys(LABEL_KIND[m] for m in cfg.methods if m in LABEL_KIND))
    for seed in cfg.seeds:
        state = Seed(cfg, seed, expert, run_dir, figure_dir)
        for kind in kinds:
            if kind == "online":  # fresh labels every batch: only its model is fitted ahead
                state.augmenter("reg")
                continue
            labels, _ = state.labels(kind)
            print(f"[bc_ccil] s{seed} labels ({kind}): {labels.shape[0]} cached in {run_dir / 'labels'}", flush=True)


def twin_cell(cfg, seed: int, method: str, cells_dir: Path) -> dict | None:
    """A backtrack label already carries its source row's expert action: the states-only control trains on
    exactly ccil's rows (measured bit-identical on Hopper), so its cell is ccil's, at no cost."""
    twin = cells_dir / f"{cfg.task}_s{seed}_ccil.json"
    if method != "ccil-states" or cfg.labels.technique != "backtrack" or not twin.exists():
        return None
    cell = json.loads(twin.read_text())
    print(f"[bc_ccil] s{seed} ccil-states = ccil's cell (measured in {cell.get('seconds', 0):.0f}s): backtrack "
          "labels carry the expert action", flush=True)
    return cell | {"method": method, "identical_to": "ccil", "seconds": 0.0,
                   "why": "backtrack labels carry the source row's expert action"}


# subnormal floats flushed to zero for the whole run, BC too (and the caller's mode restored after it): weights
# that decay into that range made CPU training several times slower (torchrl_ccil/dynamics/denormals.py)
@flush_denormals()
def main(argv=None) -> list[dict]:
    # ---------------------------------------------------------------- config
    started = time.perf_counter()
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_cli(argv, config_dir=CONFIG_DIR, description=__doc__.split("\n")[0])  # --help: one line a flag
    threads, why = choose_threads(cfg.threads)
    torch.set_num_threads(threads)
    # this process's threads; cells run side by side say so where they start ("N cells on J processes, one thread each")
    print(f"[bc_ccil] {threads} torch thread{'s' * (threads > 1)} in this process ({why})", flush=True)
    run_dir = Path(cfg.run_dir or f"runs/bc_ccil/{cfg.task}-{cfg.preset}")
    cells_dir = Path(cfg.cells_dir or run_dir / "cells")
    run_dir.mkdir(parents=True, exist_ok=True)
    cells_dir.mkdir(parents=True, exist_ok=True)
    print(f"[bc_ccil] task {cfg.task}, preset {cfg.preset}, seeds {list(cfg.seeds)}, methods {list(cfg.methods)}; "
          f"cells in {cells_dir}", flush=True)
    if cfg.preset != "paper":
        cut = f" of {cfg.eval.max_steps} steps (not the task's whole episode)" if cfg.eval.max_steps else ""
        print(f"[bc_ccil] {cfg.preset} preset: BC trains {cfg.bc.max_steps} steps and {cfg.eval.episodes} "
              f"episodes{cut} per level; the table's protocol (--preset paper: 30,000 steps, width selected per "
              f"method) trains BC to its best, see results/table.md", flush=True)

    # ---------------------------------------------------------------- demonstrations, and the expert's own score
    expert = expert_transitions(cfg, progress=cfg.progress)
    code = code_version(Path(__file__).resolve().parent)  # the checkout this recipe runs from (a frozen worktree)
    demos = demos_digest(expert)
    expert_path = cells_dir.parent / "expert.json"
    if not expert_path.exists() or not cfg.resume:  # the expert at each level, or a dataset's own returns
        ev, label = reference_eval(cfg)
        atomic_write_json(expert_path, {"task": cfg.task, "eval": ev, "label": label, "code": code,
                                        "demo_transitions": expert.shape[0], "demos": demos})
    print(f"[bc_ccil] {expert.shape[0]} expert transitions", flush=True)
    if cfg.preset == "quick" and not any(a.startswith("--dynamics.epochs") for a in argv):  # a given count wins
        cfg = quick_dynamics_epochs(cfg, expert.shape[0])
    minutes = estimate_minutes(cfg, expert.shape[0], len({LABEL_KIND[m] for m in cfg.methods if m in LABEL_KIND}))
    if minutes is not None:
        print(f"[bc_ccil] expect about {max(minutes, 1):.0f} min from here (the task's costs measured on a 2-core CPU, "
              f"results/table/estimate.json)", flush=True)

    # ---------------------------------------------------------------- one row, one configuration
    current = measured_config(dataclasses.asdict(cfg))
    rewritten = set() if cfg.resume else {cells_dir / f"{cfg.task}_s{s}_{m}.json"
                                          for s in cfg.seeds for m in cfg.methods}
    # every cell the row keeps, whichever seeds this run covers: one configuration, one set of demonstrations
    check_row(cells_dir, current, rewritten, demos=demos)
    atomic_write_json(run_dir / "config.json", dataclasses.asdict(cfg))
    if cfg.labels_only:
        prefit(cfg, expert, run_dir, cells_dir.parent)
        return []

    # ---------------------------------------------------------------- cells: models, labels, policies, evaluation
    todo = [(s, m) for s in cfg.seeds for m in cfg.methods
            if not (cfg.resume and (cells_dir / f"{cfg.task}_s{s}_{m}.json").exists())]
    jobs = min(cfg.jobs or os.cpu_count() or 1, len(todo))
    if jobs > 1:  # one single-thread process per cell, fits first: the same cells (experiment.parallel)
        for s, m in todo:
            (cells_dir / f"{cfg.task}_s{s}_{m}.json").unlink(missing_ok=True)  # re-measured, as below
        run_parallel(Path(__file__), argv, cfg, todo, jobs)
    seeds: dict[int, Seed] = {}
    widths, cells = {}, []
    for seed, method in progress([(s, m) for s in cfg.seeds for m in cfg.methods], desc="[bc_ccil] cells",
                                 unit="cell", enabled=cfg.progress and jobs <= 1):
        path = cells_dir / f"{cfg.task}_s{seed}_{method}.json"
        if (cfg.resume or jobs > 1) and path.exists():
            cells.append(json.loads(path.read_text()))
            continue
        cell = twin_cell(cfg, seed, method, cells_dir)
        if cell is None:
            if method not in widths:  # the width, chosen on the development seeds
                widths[method] = select_width(cfg, method, seeds, expert, run_dir, cells_dir.parent / "select")
            hidden, selection = widths[method]
            t0, c0 = time.perf_counter(), time.process_time()
            state = seeds.setdefault(seed, Seed(cfg, seed, expert, run_dir, cells_dir.parent))
            policy, rec = state.run(method, hidden, make_logger(cfg.logger, f"{method}_s{seed}", run_dir))
            partial = state.bc_resume(method, hidden).with_suffix(f".eval{cfg.eval.episodes}.json")
            cell = {"task": cfg.task, "seed": seed, "method": method, "preset": cfg.preset,
                    "eval": run_eval(cfg, policy, seed, cfg.eval.episodes, partial)}
            cell |= {k: rec.pop(k) for k in ("dynamics", "label_counts", "label_summary", "audit", "geometry",
                                             "novelty", "label_seconds", "isotropic") if k in rec}
            cell["bc"] = rec | {"selection": selection}
            cell["seconds"] = time.perf_counter() - t0
            cell["cpu_seconds"] = time.process_time() - c0  # the work itself (wall time counts pauses too)
            cell["config"] = current  # what these numbers were measured under, checked when a run resumes
            cell["code"] = code  # and with: the commit, the packages, the simulators' versions
            cell["demos"] = state.demo_digest  # the demonstrations' content (sha1): same settings, other inputs
            atomic_write_json(cells_dir.parent / "config.json",
                              dataclasses.asdict(cfg) | {"run_dir": "", "progress": None})
        atomic_write_json(path, cell)
        cells.append(cell)
        print(cell_line(cell), flush=True)
        for s in [s for s in seeds if s != seed and s not in cfg.select_seeds]:
            del seeds[s]  # one seed's labels and models in memory at a time

    # ---------------------------------------------------------------- what happened, and where it is
    expert_eval = json.loads(expert_path.read_text()) if expert_path.exists() else None
    print("\n".join(["", *summary_lines(cells, expert_eval, cfg.eval.noise_mode), "",
                      f"[bc_ccil] done in {(time.perf_counter() - started) / 60:.1f} min: cells (JSON, one per seed "
                      f"and method) in {cells_dir}, training logs (CSV) in {run_dir / 'logs'}, label plots in "
                      f"{cells_dir.parent}"]), flush=True)
    return cells


if __name__ == "__main__":
    main()
