"""How a run uses the machine: torch threads one per core, sleeping while they wait; denormals flushed.

``OMP_WAIT_POLICY=PASSIVE`` must be set before torch is imported to take effect: the recipe sets it first thing.
"""

from __future__ import annotations

import os
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger

from ...dynamics import flush_denormals

__all__ = ["LOGGERS", "choose_threads", "make_logger"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")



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
