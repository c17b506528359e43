"""The results table's rows and protocols: which tasks, seeds and methods a campaign runs, where cells live.

Read by ``recipes/table/campaign.py`` (what to run), ``recipes/table/summarize.py`` (what the table wants) and
``recipes/table/estimate.py`` (what it costs).

Examples:
    >>> seeds, methods = protocol("pendulum")
    >>> seeds, methods
    ((40, 41, 42, 43, 44), ('bc', 'noisebc', 'ccil', 'ccil-states'))
    >>> len(protocol("f1tenth")[0]), protocol("hopper", "paper")[0][-1]
    (20, 49)
"""

from __future__ import annotations

import json
from pathlib import Path

from .experiment.config import CONFIG_DIR

__all__ = ["CONTROL", "CORE", "DMC", "PROTOCOLS", "RACING_SEEDS", "REST", "ROWS", "TABLE1", "VARIANTS",
           "config_of", "protocol", "task_of"]

TABLE1 = ("hopper", "walker2d", "ant", "halfcheetah",
          "coffee-pull", "button-press-topdown", "coffee-push", "drawer-close")
REST = ("pendulum", "pendulum-wall", "f1tenth", "f1tenth-paper-budget", "drone-hover", "drone-circle", "drone-gate",
        "drawer-open", "window-close", "push", "soccer")
# issue 16's Control Suite rows; dmc-walker-walk has no trained expert yet (results/experts.md), so no demos to run on
DMC = ("dmc-cartpole-swingup", "dmc-reacher-easy", "dmc-finger-spin")
ROWS = TABLE1 + REST + DMC

# Rows that are a variant of a task: run as `bc_ccil.py --task <task> --config recipes/configs/<row>.json`, their
# cells in results/table/<row>/cells/ (named by the task, as every cell)
VARIANTS = {"f1tenth-paper-budget": "f1tenth"}

# The protocols. "table" (the default, fixed before any of its results, issue 36): seeds 40-44 of every row's core
# methods and its control; racing 40-59 (its per-seed outcomes are bimodal: 0 % or > 50 %). "paper": the paper's
# ten seeds of every method a row's config lists (its price is in results/table.md).
CORE = ("bc", "noisebc", "ccil")
CONTROL = {"disturbed_action": "ccil-states", "backtrack": "ccil-isotropic"}  # which ingredient does the work
PROTOCOLS = ("table", "paper")
RACING_SEEDS = tuple(range(40, 60))


def task_of(row: str) -> str:
    """The suite task a row runs (a variant's task, else the row itself)."""
    return VARIANTS.get(row, row)


def config_of(row: str, configs: Path | None = None) -> dict:
    """A row's settings file as a dict: the task's, with a variant's file over it key by key."""
    folder = Path(configs) if configs is not None else CONFIG_DIR
    cfg = json.loads((folder / f"{task_of(row)}.json").read_text())
    if row in VARIANTS:
        cfg = {**cfg, **json.loads((folder / f"{row}.json").read_text())}
    return cfg


def protocol(task: str, name: str = "table", configs: Path | None = None) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """``(seeds, methods)`` a protocol runs on a row (methods in the order of the row's config, then the
    protocol's that it does not list). ``configs``: the folder of task configs (default: this checkout's)."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; choose from {PROTOCOLS}")
    cfg = config_of(task, configs)
    listed = cfg.get("methods", [])
    if name == "paper":
        return tuple(range(40, 50)), tuple(listed)
    control = CONTROL[cfg.get("labels", {}).get("technique", "backtrack")]
    wanted = (*CORE, control)
    seeds = RACING_SEEDS if task_of(task) == "f1tenth" else tuple(range(40, 45))
    return seeds, tuple(m for m in listed if m in wanted) + tuple(m for m in wanted if m not in listed)
