"""The recipe's ``--help``: one line per flag, grouped, with its default and its choices (``--help-all``: every
flag, tyro's full text).

Why by hand: tyro prints every field of the nested configs with its whole docstring (309 lines for the recipe);
a newcomer needs the flags that change a run, what each accepts, and where the rest is.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap

from ...dynamics.lipschitz import LIPSCHITZ_OPTIONS
from ...labels.generate import TECHNIQUES
from ...labels.solvers import SOLVERS
from ..registry import TASKS
from .config import METHODS, BCConfig, Config, EvalConfig, parse_config, resolved_defaults

__all__ = ["compact_help", "parse_cli"]

# the flags a run is usually changed by, in groups; every other one is in --help-all
GROUPS = {
    "run": ["task", "preset", "seeds", "methods", "resume", "config", "run_dir", "cells_dir", "threads", "jobs",
            "logger", "progress", "labels_only"],
    "data": ["dataset", "env", "num_trajectories", "demo_seed", "select_seeds", "exclude_key", "audit_rows"],
    "labels": ["labels.technique", "labels.solver", "labels.epsilon", "labels.num_labels", "labels.delta",
               "clip_label_actions", "bound_label_states", "slack_threshold"],
    "dynamics model": ["dynamics.hidden_sizes", "dynamics.lipschitz", "dynamics.L", "dynamics.lam", "dynamics.sigma",
                       "dynamics.epochs", "dynamics.batch_size", "dynamics.lr"],
    "methods' own settings": ["online_label_ratio", "filter_ensemble", "filter_threshold", "selection_file"],
    "BC": [f"bc.{f.name}" for f in dataclasses.fields(BCConfig) if f.name != "checkpoint_seconds"],
    "evaluation": [f"eval.{f.name}" for f in dataclasses.fields(EvalConfig)],
}
CHOICES = {"task": TASKS, "methods": METHODS, "labels.technique": TECHNIQUES, "labels.solver": SOLVERS,
           "dynamics.lipschitz": LIPSCHITZ_OPTIONS}
# one line for the library's fields, whose documentation is on their classes (LabelConfig, DynamicsConfig)
LIBRARY_HELP = {
    "labels.technique": "backtrack (Eq. 1) or disturbed_action (Eq. 2)",
    "labels.solver": "one_step (backward Euler, the paper's), newton or fixed_point (exact)",
    "labels.epsilon": "reject labels farther than this from their expert state",
    "labels.num_labels": "action perturbations per transition (disturbed_action)",
    "labels.delta": "std of the action perturbations",
    "dynamics.hidden_sizes": "the dynamics model's widths",
    "dynamics.L": "the Lipschitz bound of the penalties and the spectral clamp",
    "dynamics.lam": "the penalty's weight",
    "dynamics.sigma": "the sampled penalty's perturbation size",
    "dynamics.epochs": "at most this many epochs (early stopping on held-out rows)",
    "dynamics.batch_size": "minibatch rows",
    "dynamics.lr": "Adam's learning rate",
    "task": "the suite's task (listed below)",
    "seeds": "evaluation seeds, one cell per seed and method",
    "methods": "which policies to train (listed below)",
    "resume": "skip finished cells; continue a killed fit or training from its resume file",
    "bc.lr": "Adam's learning rate",
    "bc.batch_size": "rows per gradient step",
    "bc.eval_every": "steps between validation-loss checks",
    "bc.patience": "early stopping's checks without improvement",
    "bc.noisebc_scale": "NoiseBC's noise scale (standardized units)",
    "bc.noisebc_mode": "the authors' (uniform on half the batch) or Gaussian on every row",
    "eval.episodes": "episodes per noise level and seed",
    "config": "a JSON file of settings over the task's recipes/configs/<task>.json (a row's variant)",
    "run_dir": "logs, caches, resume files ('': runs/bc_ccil/<task>-<preset>)",
    "cells_dir": "where the cells go ('': <run_dir>/cells)",
    "threads": "torch threads (0: one per core, sleeping while they wait)",
    "progress": "bars on a terminal, a line a minute elsewhere",
    "labels_only": "fit the models and cache the labels, then stop (one process per seed)",
    "exclude_key": "a bool key: rows that train BC but are no dynamics target nor label source",
    "clip_label_actions": "clip disturbed label actions into the env's action box",
    "bound_label_states": "never write a label outside the env's observation box",
    "dynamics.lipschitz": "the local Lipschitz option (slack: the authors')",
}


def _attribute_docs(cls) -> dict[str, str]:
    """The first sentence of each field's attribute docstring (the string right after it in the class body)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            text = " ".join(nxt.value.value.split())
            docs[node.target.id] = text.split(". ")[0].split("; ")[0]
    return docs


def _value(cfg, dotted: str):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _shown(value) -> str:
    if isinstance(value, tuple):
        return " ".join(map(str, value)) or "(none)"
    return repr(value) if isinstance(value, str) and not value else str(value)


def compact_help(defaults: Config, prog: str = "recipes/bc_ccil.py", width: int = 118) -> str:
    """``--help`` for a run whose defaults are ``defaults`` (the task's file and the preset applied)."""
    docs = {name: doc for cls, prefix in ((Config, ""), (BCConfig, "bc."), (EvalConfig, "eval."))
            for name, doc in ((prefix + k, v) for k, v in _attribute_docs(cls).items())} | LIBRARY_HELP
    hints = {f.name: f.type for cls in (Config, BCConfig, EvalConfig) for f in dataclasses.fields(cls)}
    lines = [f"usage: {prog} [--task TASK] [--preset {{quick,paper,tiny}}] [--FLAG VALUE ...]", "",
             "BC vs NoiseBC vs CCIL, with controls, on any task of the suite; defaults shown are this task's and "
             "preset's.", "--help-all: every flag with its whole description; the settings are documented in",
             "torchrl_ccil.suite.experiment.config, LabelConfig and DynamicsConfig."]
    for group, names in GROUPS.items():
        lines += ["", f"{group}:"]
        for name in names:
            value = _value(defaults, name)
            flag = "--" + name.replace("_", "-")
            kind = str(hints.get(name.split(".")[-1], ""))
            if isinstance(value, bool):
                flag += f" / --{'.'.join(name.split('.')[:-1] + ['no-' + name.split('.')[-1]]).replace('_', '-')}"
            choices = CHOICES.get(name)
            if choices is None and "Literal[" in kind:
                choices = tuple(x.strip(" '\"") for x in kind.split("Literal[", 1)[1].split("]", 1)[0].split(","))
            shown = ("{" + ",".join(choices) + "} " if choices and name not in ("task", "methods") else "")
            text = f"{shown}default {_shown(value)}: {docs.get(name, '')}".rstrip(": ")
            line = f"  {flag:<34} {text}"
            lines.append(line if len(line) <= width else line[: width - 1] + "…")
    lines += ["", "tasks: " + ", ".join(TASKS), "methods: " + ", ".join(METHODS)]
    wrapped = []
    for line in lines:  # the two lists wrap at commas, never inside a name
        long = line.startswith(("tasks", "methods"))
        wrapped += textwrap.wrap(line, width, subsequent_indent="    ", break_on_hyphens=False) if long else [line]
    return "\n".join(wrapped)


def parse_cli(argv: list[str], *, config_dir=None, description: str = "", prog: str = "recipes/bc_ccil.py") -> Config:
    """:func:`~torchrl_ccil.suite.experiment.config.parse_config`, with ``--help`` the compact help (exit 0) and
    ``--help-all`` tyro's whole one."""
    if "-h" in argv or "--help" in argv:
        print(compact_help(resolved_defaults(argv, config_dir), prog=prog))
        raise SystemExit(0)
    argv = ["--help" if a == "--help-all" else a for a in argv]
    return parse_config(argv, config_dir=config_dir, description=description)
