"""Choosing the dynamics model by the paper's error bound (App. E.9), instead of by hand.

Each candidate configuration is trained, its validation error ε and local constant K (the
p95 of ‖∂f/∂s‖₂ at the data) are measured, and it is scored by the objective of the label
technique it will serve:

- backtrack (Thm C.1): ``ε + 2·K·‖C‖``;
- disturbed action (Thm C.2): ``0.001·K + (1 + K)·ε``.

Two choices differ from the paper's text, both stated in the report: K is *measured* (the
paper uses the nominal ``L̄²`` of a two-layer network, which the unregularized reference does
not have), and ``‖C‖`` is the mean norm of the expert's steps ``s_{t+1} − s_t`` (the paper's
"average step"; the norm of the mean step can vanish on periodic motion, while a one-step
backtrack label sits one step-norm from its expert state, as measured in
``results/table.md``). Candidates train one after another (a batched sweep, like the
ensemble's, is not implemented yet).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ..data.transitions import DEFAULT_KEYS, TransitionKeys
from ..validation import OptionError, OptionTypeError, check_choice
from .model import DynamicsModel
from .training import DynamicsConfig, DynamicsReport, fit_dynamics, load_transitions

__all__ = ["SelectionResult", "bound_objective", "paper_grid", "select_dynamics"]


def bound_objective(technique: str, epsilon: float, lipschitz: float, step: float) -> float:
    """The App. E.9 score of a model (smaller is better); see the module doc.

    Example:
        >>> round(bound_objective("backtrack", epsilon=0.1, lipschitz=2.0, step=0.5), 6)
        2.1
        >>> round(bound_objective("disturbed_action", epsilon=0.1, lipschitz=2.0, step=0.5), 6)
        0.302
    """
    check_choice("technique", technique, ("backtrack", "disturbed_action"))
    if technique == "backtrack":
        return epsilon + 2.0 * lipschitz * step
    return 0.001 * lipschitz + (1.0 + lipschitz) * epsilon


def paper_grid(**base) -> list[dict]:
    """The paper's sweep (sampled penalty, L̄ ∈ {2, 3, 5, 10}, λ ∈ {0.3, 0.5}, σ ∈ {1e-4, 3e-4, 5e-4})
    plus the unregularized reference: 25 candidates, each ``base`` plus its own options.

    Example:
        >>> len(paper_grid(hidden_sizes=(64, 64))), paper_grid()[0]
        (25, {'lipschitz': 'none'})
    """
    grid = [{**base, "lipschitz": "none"}]
    for L in (2.0, 3.0, 5.0, 10.0):
        for lam in (0.3, 0.5):
            for sigma in (1e-4, 3e-4, 5e-4):
                grid.append({**base, "lipschitz": "sampled", "L": L, "lam": lam, "sigma": sigma})
    return grid


@dataclass
class SelectionResult:
    """The chosen model, its report, and every candidate's numbers (``table``)."""

    best: int
    model: DynamicsModel
    report: DynamicsReport
    table: list[dict] = field(default_factory=list)
    technique: str = "backtrack"
    step: float = 0.0

    def to_markdown(self) -> str:
        head = "| # | candidate | val ε (mean) | K (p95 ‖∂f/∂s‖) | objective |\n|---|---|---|---|---|"
        rows = [f"| {r['index']}{' ★' if r['index'] == self.best else ''} | {r['label']} | {r['epsilon']:.4g} | "
                f"{r['lipschitz']:.4g} | {r['objective']:.4g} |" for r in self.table]
        return "\n".join([head, *rows])

    def plot(self, path: str | os.PathLike) -> None:
        """Validation error against the local constant, one point per candidate, the chosen one marked."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.4))
        eps = [r["epsilon"] for r in self.table]
        ks = [r["lipschitz"] for r in self.table]
        ax.scatter(ks, eps, s=18, label="candidates")
        ax.scatter([ks[self.best]], [eps[self.best]], s=80, marker="*", color="C3", label="selected")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("local constant K (p95 of ‖∂f/∂s‖₂)")
        ax.set_ylabel("validation error ε (mean)")
        ax.set_title(f"model selection by the {self.technique} bound", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def _label(options: dict) -> str:
    shown = {k: v for k, v in options.items() if k in ("lipschitz", "L", "lam", "sigma", "hidden_sizes", "epochs")}
    return ", ".join(f"{k}={v}" for k, v in shown.items())


def select_dynamics(
    source,
    candidates: Sequence[dict | DynamicsConfig],
    *,
    technique: str = "backtrack",
    base: DynamicsConfig | None = None,
    keys: TransitionKeys = DEFAULT_KEYS,
    progress: bool = True,
) -> SelectionResult:
    """Train every candidate on ``source`` and return the one with the smallest bound objective.

    Args:
        source: a replay buffer, storage or TensorDict of expert transitions.
        candidates: ``DynamicsConfig`` objects, or dicts of options applied over ``base``
            (e.g. :func:`paper_grid`).
        technique: the label technique the model will serve (it sets the objective).
        base: the options every dict candidate starts from (default ``DynamicsConfig()``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s, a = torch.randn(512, 3), torch.randn(512, 1)
        >>> td = TensorDict({"observation": s, "action": a, ("next", "observation"): s + 0.1 * a}, [512])
        >>> res = select_dynamics(td, [{"lipschitz": "none"}, {"lipschitz": "sampled", "L": 2.0}],
        ...                       base=DynamicsConfig(hidden_sizes=(16,), epochs=2), progress=False)
        >>> len(res.table), res.best in (0, 1)
        (2, True)
    """
    check_choice("technique", technique, ("backtrack", "disturbed_action"))
    if not candidates:
        raise OptionError("select_dynamics needs at least one candidate configuration.")
    base = base or DynamicsConfig()
    configs = []
    for c in candidates:
        if isinstance(c, DynamicsConfig):
            configs.append((c, _label(dataclasses.asdict(c))))
        elif isinstance(c, dict):
            configs.append((dataclasses.replace(base, progress=False, **c), _label(c)))
        else:
            raise OptionTypeError(f"a candidate must be a DynamicsConfig or a dict of its options, got {c!r}.")
    data = load_transitions(source, chunk_size=base.chunk_size, keys=keys)
    steps = [(nxt - obs).norm(dim=-1) for obs, _, nxt in data.chunks(base.chunk_size)]
    step = float(torch.cat(steps).mean())
    table, fitted = [], []
    for i, (cfg, label) in enumerate(tqdm(configs, desc="model selection", disable=not progress)):
        model, report = fit_dynamics(source, cfg, keys=keys)
        eps, k = report.val_error["mean"], report.lipschitz_state["p95"]
        table.append({"index": i, "label": label, "epsilon": eps, "lipschitz": k,
                      "objective": bound_objective(technique, eps, k, step), "epochs_run": report.epochs_run})
        fitted.append((model, report))
    best = min(range(len(table)), key=lambda j: table[j]["objective"])
    model, report = fitted[best]
    return SelectionResult(best, model, report, table, technique, step)
