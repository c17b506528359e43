"""How a run uses the machine: torch threads one per core, sleeping while they wait; denormals flushed.

``OMP_WAIT_POLICY=PASSIVE`` must be set before torch is imported to take effect: the recipe sets it first thing.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

from ...dynamics import flush_denormals

__all__ = ["ESTIMATES", "LOGGERS", "choose_threads", "estimate_minutes", "make_logger"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
# per-task costs measured by recipes/table/estimate.py (one thread, beside the campaign: upper bounds)
ESTIMATES = Path(__file__).resolve().parents[3] / "results" / "table" / "estimate.json"



# subnormal floats flushed to zero for the whole run, BC too (and the caller's mode restored after it): weights
# that decay into that range made CPU training several times slower (torchrl_ccil/dynamics/denormals.py)
@flush_denormals()
def choose_threads(requested: int) -> tuple[int, str]:
    """``(torch threads, why)``: ``requested`` if given, else one per core, whose OpenMP threads sleep while they
    wait (``OMP_WAIT_POLICY=PASSIVE``, set before torch is imported) instead of spinning against other work.

    Measured (benchmarks/RESULTS.md, "threads beside other work"): a 256×256 BC step with 2 threads takes 4.2 ms
    idle and 20.1 ms beside two CPU-bound processes with torch's spinning threads (3.4× the CPU time for the same
    work), 6.7 ms with them sleeping, 9.0 ms with one thread.
    """
    if requested:
        return requested, "--threads"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores, f"one per core; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}: --threads N to choose"


def make_logger(kind: str, name: str, run_dir: Path | str) -> Logger:
    """A TorchRL logger (``get_logger``) for one training, under ``<run_dir>/logs``: CSV by default."""
    if kind not in LOGGERS:
        raise SystemExit(f"--logger {kind!r}: choose from {', '.join(LOGGERS)}")
    return get_logger(kind, logger_name=str(Path(run_dir) / "logs"), experiment_name=name)


def estimate_minutes(cfg, rows: int, kinds: int) -> float | None:
    """Minutes a run of ``cfg`` should take, from the task's measured costs (``None`` where unmeasured): ``kinds``
    dynamics fits of ``rows`` transitions, each method's BC steps (times the width candidates, on the development
    seeds) and its evaluation, scaled from the measured per-minibatch, per-step and per-cell times."""
    if not ESTIMATES.exists():
        return None
    row = json.loads(ESTIMATES.read_text())["rows"].get(cfg.task)
    if row is None:
        return None
    batches = math.ceil(rows * (1 - cfg.dynamics.val_fraction) / cfg.dynamics.batch_size)
    fits = kinds * len(cfg.seeds) * cfg.dynamics.epochs * batches * row["dyn_s_per_minibatch"]
    widths = cfg.bc.hidden_candidates
    per_step = sum(row["bc_ms_per_step"].get(w, max(row["bc_ms_per_step"].values())) for w in widths) / len(widths)
    policies = len(cfg.methods) * (len(cfg.seeds) + (len(cfg.select_seeds) * len(widths) if len(widths) > 1 else 0))
    bc = policies * cfg.bc.max_steps * per_step / 1000
    evals = len(cfg.methods) * (len(cfg.seeds) + 1) * row["eval_s_per_cell"] * cfg.eval.episodes / 100
    return (fits + bc + evals) / 60
