"""What a cell was measured under: the settings it records, their fingerprints, and the check that a row is one
configuration.

A cell (``results/table/<task>/cells/<task>_s<seed>_<method>.json``) records the flattened settings its numbers
depend on (:func:`measured_config`); a run that would add a cell to a row measured under other settings stops and
names the difference (:func:`check_same_config`). Caches and resume files in the run directory are named by a
:func:`fingerprint` of everything they depend on, under a schema version: a file of another configuration or of
an older schema is never read (it is rebuilt).

A policy trained on the demonstrations alone (``bc``,
``noisebc``) reads none of the dynamics model's or the labels' settings, so a change there (the ``slack`` loss
of 0.2, a label filter) leaves its cells valid: comparisons of such cells skip those settings. Likewise only
``noisebc`` reads NoiseBC's noise scale, and ``ccil-unreg`` / ``ccil-selected`` read none of the row's Lipschitz
settings (they train without one, or with the bound's choice).

>>> comparable_settings("bc", {"bc.lr": 1e-3, "dynamics.lipschitz": "slack", "labels.epsilon": 0.1})
{'bc.lr': 0.001}
>>> comparable_settings("noisebc", {"bc.lr": 1e-3, "bc.noisebc_scale": 0.01, "labels.epsilon": 0.1})
{'bc.lr': 0.001, 'bc.noisebc_scale': 0.01}
>>> sorted(comparable_settings("ccil", {"bc.lr": 1e-3, "dynamics.lipschitz": "slack"}))
['bc.lr', 'dynamics.lipschitz']

>>> measured_config({"bc": {"lr": 1e-3, "checkpoint_seconds": 60.0}, "seeds": [40], "task": "pendulum"})
{'bc.lr': 0.001, 'task': 'pendulum'}
>>> fingerprint({"a": 1}) == fingerprint({"a": 1}) != fingerprint({"a": 2})
True
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["FINGERPRINT_SCHEMA", "LIPSCHITZ_SETTINGS", "MODEL_FREE_METHODS", "MODEL_SETTINGS", "NOISEBC_SETTINGS",
           "OWN_MODEL_METHODS", "RUN_ONLY", "ConfigChanged", "check_row", "check_same_config", "check_same_demos",
           "comparable_settings", "fingerprint", "measured_config"]

# bump when what a fingerprint covers changes: every cache and resume file of the old schema is rebuilt, instead of
# keeping names stable by leaving options added later out of them at their defaults (schema 1 did that)
FINGERPRINT_SCHEMA = 2


def fingerprint(*parts) -> str:
    """A short hash (10 hex digits) of ``parts`` (JSON-able; tuples as lists) under :data:`FINGERPRINT_SCHEMA`."""
    key = json.dumps({"schema": FINGERPRINT_SCHEMA, "parts": parts}, sort_keys=True, default=str)
    return hashlib.sha1(key.encode()).hexdigest()[:10]


# where and how a run goes, not what it measures: a cell stays valid when only these change
RUN_ONLY = frozenset({"seeds", "methods", "threads", "jobs", "cells_dir", "run_dir", "resume", "labels_only",
                      "progress", "config", "logger",
                      "dynamics.progress", "dynamics.device", "dynamics.chunk_size", "dynamics.max_in_memory_bytes",
                      "dynamics.checkpoint", "dynamics.checkpoint_seconds", "bc.checkpoint_seconds"})


class ConfigChanged(RuntimeError):
    """A finished cell was measured under other settings than the run resuming it."""


def measured_config(config: dict) -> dict:
    """The flattened settings a cell's numbers depend on (``bc.max_steps``, ``labels.delta``, ...)."""
    flat = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" not in RUN_ONLY:
                flat[f"{prefix}{k}"] = v
    walk(config, "")
    return json.loads(json.dumps(flat))  # tuples as lists, as a cell reads back


def check_same_config(path: Path, saved: dict | None, current: dict) -> None:
    """Refuse to reuse a cell measured under other settings (options added since, absent from ``saved``, keep
    their old behaviour at their defaults, so they do not count)."""
    if saved is None:
        return
    changed = [f"{k}: {saved[k]!r} then, {current[k]!r} now" for k in sorted(saved.keys() & current.keys())
               if saved[k] != current[k]]
    if changed:
        raise ConfigChanged(
            f"{path} was measured under other settings ({'; '.join(changed)}). Cells of two configurations never "
            f"share a row: move the old cells out of {path.parent} (or give this configuration its own --cells-dir), "
            f"or restore the old settings to resume."
        )


MODEL_FREE_METHODS = ("bc", "noisebc")  # trained on the demonstrations alone: no model, no labels
# settings only the model and its labels read (prefixes end with a dot)
MODEL_SETTINGS = ("dynamics.", "labels.", "online_label_ratio", "filter_ensemble", "filter_threshold",
                  "selection_file", "audit_rows", "clip_label_actions", "bound_label_states", "exclude_key",
                  "slack_threshold")


NOISEBC_SETTINGS = ("bc.noisebc_scale", "bc.noisebc_mode")  # read by noisebc alone
# the row's Lipschitz option and its numbers (and the slack's label filter): ccil-unreg trains without one,
# ccil-selected with the bound's choice (recorded by its selection_file)
LIPSCHITZ_SETTINGS = ("dynamics.lipschitz", "dynamics.L", "dynamics.lam", "dynamics.sigma", "dynamics.n_samples",
                      "dynamics.beta", "dynamics.slack_baseline", "dynamics.slack_weight", "dynamics.slack_hidden",
                      "dynamics.jacobian_rows", "slack_threshold")
OWN_MODEL_METHODS = ("ccil-unreg", "ccil-selected")


def comparable_settings(method: str | None, config: dict, *others: str | None) -> dict:
    """The settings of ``config`` that a cell of ``method`` depends on: a model-free method's leave out the model's
    and labels' settings, and every method but ``noisebc`` leaves out NoiseBC's own noise. With ``others``: the
    settings every one of these methods depends on (what two cells of different methods can be compared on)."""
    if others:
        return comparable_settings(others[0], comparable_settings(method, config), *others[1:])
    unused = ((MODEL_SETTINGS if method in MODEL_FREE_METHODS else ())
              + (LIPSCHITZ_SETTINGS if method in OWN_MODEL_METHODS else ())
              + (() if method == "noisebc" else NOISEBC_SETTINGS))
    return {k: v for k, v in config.items() if not any(k.startswith(p) if p.endswith(".") else k == p for p in unused)}


def check_row(cells_dir: Path, current: dict, rewritten: set[Path] = frozenset(), demos: str | None = None) -> None:
    """Refuse a run whose settings differ from those of any cell the row keeps (``cells_dir`` and the width
    selection's cells beside it), on the settings each cell's method depends on; ``rewritten``: the cells this run
    measures afresh, which may differ. Cells written before cells recorded their settings were measured under the
    ``config.json`` beside them. ``demos``: the run's demonstrations' digest; a kept cell that records another was
    measured on other inputs under the same settings (a re-collected dataset, a retrained expert), and is refused
    too (cells from before the digest was recorded are not checked)."""
    beside = cells_dir.parent / "config.json"
    legacy = measured_config(json.loads(beside.read_text())) if beside.exists() else None
    for path in sorted([*cells_dir.glob("*.json"), *(cells_dir.parent / "select").glob("*.json")]):
        if path not in rewritten:
            cell = json.loads(path.read_text())
            saved, method = cell.get("config", legacy), cell.get("method")
            check_same_config(path, None if saved is None else comparable_settings(method, saved),
                              comparable_settings(method, current))
            check_same_demos(path, cell.get("demos"), demos)


def check_same_demos(path: Path, saved: str | None, current: str | None) -> None:
    """Refuse to reuse a cell measured on other demonstrations (``saved``/``current``: their sha1 digests)."""
    if saved is not None and current is not None and saved != current:
        raise ConfigChanged(
            f"{path} was measured on other demonstrations (sha1 {saved[:10]} then, {current[:10]} now) under the "
            f"same settings. Cells of two demonstration sets never share a row: move the old cells out of "
            f"{path.parent} (or give these demonstrations their own --cells-dir), or restore the old "
            f"demonstrations (the demo cache under TORCHRL_CCIL_CACHE, or the dataset file) to resume."
        )
