"""``ccil-report``: will CCIL help on this data? One screen and a figure, before any BC trains.

    ccil-report --task hopper                                   # a task of the suite (its config, quick preset)
    ccil-report --dataset demos.hdf5 --env Hopper-v5            # your own data (the recipe's --dataset flags)
    ccil-report --task pendulum-wall --preset paper             # the table's model (longer fit)

Takes the recipe's flags (``recipes/bc_ccil.py --help``): fits the dynamics model the recipe would fit for the first
of ``--seeds`` (resumable, in ``--run-dir``), solves labels over the demonstrations and prints
:meth:`CCILAugment.diagnose`'s signals, each with its threshold and verdict, then writes ``report.json`` and
``report.png`` into the run directory. Where the task's state can be set from an observation (the pendulums), the
labels are also executed in the true simulator (the audit gap).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

__all__ = ["main", "report"]


def report(argv: list[str] | None = None):
    """Run the report on the recipe's flags ``argv``; returns the :class:`~torchrl_ccil.labels.Diagnosis`."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when OpenMP starts: see recipes/bc_ccil.py
    import logging

    import torch

    if "RL_LOGGING_LEVEL" not in os.environ:  # torchrl is imported with this package: its INFO lines, quiet
        logging.getLogger("torchrl").setLevel(logging.WARNING)

    from .experiment import Seed, choose_threads, expert_transitions, parse_cli, quick_dynamics_epochs, rows_buffer
    from .registry import task_spec
    from .report import atomic_write_json

    argv = list(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    cfg = parse_cli(argv, description=__doc__.split("\n")[0], prog="ccil-report")
    threads, why = choose_threads(cfg.threads)
    torch.set_num_threads(threads)
    run_dir = Path(cfg.run_dir or f"runs/ccil_report/{cfg.task}-{cfg.preset}")
    run_dir.mkdir(parents=True, exist_ok=True)
    expert = expert_transitions(cfg, progress=cfg.progress)
    if cfg.preset == "quick" and not any(a.startswith("--dynamics.epochs") for a in argv):
        cfg = quick_dynamics_epochs(cfg, expert.shape[0])
    seed = cfg.seeds[0]
    print(f"[ccil-report] {cfg.task}: {expert.shape[0]} transitions; fitting the {cfg.preset} preset's model for "
          f"seed {seed} ({threads} thread{'s' * (threads > 1)}: {why})", flush=True)
    state = Seed(cfg, seed, expert, run_dir, run_dir)
    aug = state.augmenter("reg")
    spec = task_spec(cfg.task)
    truth = spec.ground_truth() if spec.ground_truth is not None else None
    diagnosis = aug.diagnose(rows_buffer(expert, 512), ground_truth=truth, seed=seed)
    print("", diagnosis.to_markdown(), "", sep="\n")
    figure = run_dir / "report.png"
    diagnosis.plot(figure, title=f"{cfg.task}: {diagnosis.summary}")
    atomic_write_json(run_dir / "report.json", {"task": cfg.task, "seed": seed, "preset": cfg.preset,
                                                "dataset": cfg.dataset, "env": cfg.env, **diagnosis.to_dict(),
                                                "seconds": time.perf_counter() - started})
    print(f"[ccil-report] done in {(time.perf_counter() - started) / 60:.1f} min: {run_dir / 'report.json'}, "
          f"{figure}", flush=True)
    return diagnosis


def main(argv: list[str] | None = None) -> int:
    """The ``ccil-report`` console script: :func:`report`, exit status 0."""
    report(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
