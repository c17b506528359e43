"""How ``CCILAugment`` applies its labels: to sampled batches, over a storage, with which filters.

The solver's own settings are :class:`~torchrl_ccil.labels.LabelConfig`'s, the model's
:class:`~torchrl_ccil.dynamics.DynamicsConfig`'s (with the seed, device and progress every stage shares); this is
the rest. Each option lives in exactly one of the three; ``CCILAugment(..., label_ratio=2)`` fills them in.

>>> AugmentConfig(label_ratio=2, layout="beside").label_ratio
2
>>> AugmentConfig(action_bounds=([-1.0], [1.0])).action_bounds
((-1.0,), (1.0,))
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ..validation import OptionError, check_bool, check_choice, check_float, check_int
from .generate import LabelConfig, as_action_bounds, as_state_bounds

__all__ = ["DISAGREEMENT_PERCENTILES", "LAYOUTS", "SEEDINGS", "AugmentConfig"]

LAYOUTS = ("columns", "beside")
SEEDINGS = ("stream", "chunk")
DISAGREEMENT_PERCENTILES = ("p50", "p90", "p95", "p99", "p100")


@dataclass
class AugmentConfig:
    """Options of ``CCILAugment`` outside the solver and the model.

    Args:
        label_ratio: labels per expert row in each sampled batch (transform path).
        layout: how a sampled batch ``[B]`` carries its labels. ``"columns"``: ``[B, 1 + label_ratio]``, column 0
            the expert rows (what ``BCLoss`` trains on directly). ``"beside"``: the batch stays ``[B]``, its labels
            ``[B, label_ratio]`` under ``"ccil_labels"``: for ``SliceSampler`` and ``ndim=2`` storages, whose
            sampling metadata a ``[B, 1 + k]`` batch cannot take.
        max_disagreement: with an ensemble model (``ensemble=K``), reject labels where the members' spread exceeds
            this (counted ``uncertain``): a number in normalized units, or ``"p50"`` … ``"p100"``, that percentile
            of the spread at the expert rows themselves. ``None``: record, do not filter.
        action_bounds: the env's action box, ``(low, high)`` or a TorchRL ``Bounded`` spec: disturbed actions are
            clipped into it before the solve (``aug.label_summary.clipped`` counts them). ``None``: as drawn.
        state_bounds: the states the env can be in, ``(low, high)`` (``±inf``: unbounded) or a spec with a box: a
            label outside is never written, counted ``infeasible``. ``None``: no test.
        slack_threshold: with a model trained with a learned slack, no labels from rows whose learned weight fell
            below it (the model found the dynamics discontinuous there; counted ``discontinuous``). ``None``: off.
        chunk_size: labels solved at once (bounds memory); chunks lie on a fixed grid over the storage's rows,
            which is also the grain of ``rows=`` ranges.
        seeding: how offline labelling draws its noise: ``"stream"`` (one generator through the storage) or
            ``"chunk"`` (each chunk its own seed, so any partition into row ranges gives the whole-storage labels).
        cache_labels: backtrack only: solve every row once at ``fit`` and serve sampled batches from the cache.
    """

    label_ratio: int = 1
    layout: str = "columns"
    max_disagreement: float | str | None = None
    action_bounds: tuple | None = None
    state_bounds: tuple | None = None
    slack_threshold: float | None = 0.5
    chunk_size: int = 65536
    seeding: str = "stream"
    cache_labels: bool = False

    def __post_init__(self) -> None:
        self.label_ratio = check_int("label_ratio", self.label_ratio, minimum=1)
        check_choice("layout", self.layout, LAYOUTS)
        if isinstance(self.max_disagreement, str):
            check_choice("max_disagreement", self.max_disagreement, DISAGREEMENT_PERCENTILES)
        else:
            self.max_disagreement = check_float("max_disagreement", self.max_disagreement, minimum=0.0,
                                                strict_minimum=True, allow_none=True)
        self.action_bounds = as_action_bounds(self.action_bounds)
        self.state_bounds = as_state_bounds(self.state_bounds)
        self.slack_threshold = check_float("slack_threshold", self.slack_threshold, allow_none=True)
        if self.slack_threshold is not None and not 0 <= self.slack_threshold <= 2:
            raise OptionError(f"slack_threshold must be in [0, 2] (a slack model's weight lies in (0, 1); the "
                              f"0.1 formulation's λ_j / λ̄ in [0, 2]), got {self.slack_threshold}.")
        self.chunk_size = check_int("chunk_size", self.chunk_size, minimum=1)
        check_choice("seeding", self.seeding, SEEDINGS)
        check_bool("cache_labels", self.cache_labels)

    def check_with(self, labels: LabelConfig) -> None:
        """Refuse the options that contradict the solver's technique."""
        if labels.technique == "backtrack" and self.label_ratio != 1:
            raise OptionError(
                "backtrack labels are deterministic (one per expert row): use label_ratio=1, or "
                "technique='disturbed_action' for several labels per row."
            )
        if self.cache_labels and labels.technique != "backtrack":
            raise OptionError(
                "cache_labels=True needs technique='backtrack' (its labels are a function of the row); "
                "disturbed-action labels draw fresh noise at every sample."
            )

    def solving(self, labels: LabelConfig, report) -> LabelConfig:
        """The solver's config with ``max_disagreement`` resolved against the fitted model's own spread."""
        limit = self.max_disagreement
        if limit is None:
            return labels
        if not getattr(report, "disagreement", None):
            raise OptionError("max_disagreement needs an ensemble dynamics model: pass ensemble=K (K >= 2) to "
                              "train one, or drop max_disagreement.")
        return replace(labels, max_disagreement=float(report.disagreement[limit] if isinstance(limit, str) else limit))

    @classmethod
    def option_names(cls) -> set[str]:
        return {f.name for f in fields(cls)}
