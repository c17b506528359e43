"""What a dynamics model is worth on data: :class:`DynamicsReport` and :func:`measure_dynamics`.

The error ε (percentiles of ``‖ŝ' − s'‖``), the skill against predicting "nothing changes", the local Lipschitz
constants at the data, an ensemble's spread, the data's ranges and a slack fit's learned weights, each in one
chunked pass. :func:`~torchrl_ccil.dynamics.fit_dynamics` and model selection build their reports from the
same helpers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import torch

from ..data.transitions import DEFAULT_KEYS, TransitionKeys
from .functional import ResidualFunction, as_residual_function
from .lipschitz import SlackWeights
from .transition_tensors import TransitionTensors, load_transitions

__all__ = ["DynamicsReport", "data_ranges", "measure_dynamics"]

PERCENTILES = (50, 90, 95, 99, 100)


@dataclass
class DynamicsReport:
    """Prediction error ε and local Lipschitz constants of a model on data.

    ``train_error``/``val_error`` map ``mean`` and percentiles ``p50 … p100`` of the
    per-transition L2 error ``‖ŝ' − s'‖`` (data units). ``lipschitz_state`` and
    ``lipschitz_action`` map the same percentiles of the spectral norms of ``∂f/∂s`` and
    ``∂f/∂a`` at the data. ``history`` holds one dict per epoch.
    """

    train_error: dict[str, float]
    val_error: dict[str, float]
    lipschitz_state: dict[str, float]
    lipschitz_action: dict[str, float]
    n_train: int
    n_val: int
    epochs_run: int = 0
    best_epoch: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    disagreement: dict[str, float] = field(default_factory=dict)
    """Ensembles: percentiles of the members' spread at the data's own rows (empty for one model)."""
    no_change_error: dict[str, float] = field(default_factory=dict)
    """The same percentiles as ``val_error`` for the predictor "nothing changes" (``ŝ' = s``, i.e. ``‖s' − s‖``)
    on the same rows: the error a model that learned no dynamics at all would have (see :attr:`skill`)."""
    beats_no_change: float | None = None
    """Share of those rows where the model's error is below ``‖s' − s‖`` (1.0: better than "nothing changes"
    everywhere; on rows where the system barely moves a model can be worse than standing still)."""
    skill_by_dim: list[float | None] = field(default_factory=list)
    """Per observation dim, ``1 − Σ(ŝ'_d − s'_d)² / Σ(s'_d − s_d)²`` on the same rows (None where the dim never
    moves): how much of each dim's own motion the model predicts, whatever the dims' units. :attr:`skill` is in
    data units, so it follows the dims with the largest steps; on observations that mix scales (a drone's
    millimetre positions beside its last action in RPM) read both."""
    constant_observation_dims: list[int] = field(default_factory=list)
    """Observation dims that never change in the data: no model or label can say anything about them, and a
    policy trained on such demonstrations has never seen them vary (on MetaWorld a sensor disturbance on these
    dims alone takes BC from 100 % to 0 % success, ``results/table/reading.md``)."""
    action_range: list[list[float]] = field(default_factory=list)
    """``[low, high]``: the smallest and largest action per dim in the data. Beyond it the model has never seen
    an action, so a disturbed-action label there is the model's extrapolation (``LabelSummary.beyond_data``)."""
    slack_weight: dict[str, float] = field(default_factory=dict)
    """``slack`` only (empty otherwise): the learned weight ``sigmoid(λ(s, a))`` over the training rows, ``mean``,
    ``p5``, ``p50``, ``p95`` and ``below_half`` (the share of rows the fit weighs below 1/2, what
    ``CCILAugment(slack_threshold=0.5)`` refuses). A median below 1/2 means the fit gave up on most rows
    (``CCILAugment.fit`` warns, :class:`~torchrl_ccil.SlackCollapseWarning`)."""
    regularizer: Any = field(default=None, repr=False, compare=False)
    """The trained regularizer (e.g. the slack network of ``slack``); not serialized."""

    def epsilon(self, percentile: int = 95, split: str = "train") -> float:
        """The fitted error ε at a percentile (``split``: ``train`` or ``val``)."""
        return (self.train_error if split == "train" else self.val_error)[f"p{percentile}"]

    @property
    def skill(self) -> float | None:
        """``1 − ε_mean / ‖s' − s‖_mean`` on the validation rows: 1 for a perfect model, 0 for one no better
        than predicting no change, negative for a worse one (None where not measured or nothing moves).
        Labels of a model without skill are the data shifted by its error, not corrective states: their
        offsets say nothing about the dynamics (``CCILAugment.fit`` warns, :class:`ModelSkillWarning`)."""
        base = self.no_change_error.get("mean")
        if not base or not math.isfinite(base):
            return None
        return 1.0 - self.val_error["mean"] / base

    def to_dict(self) -> dict:
        """JSON-ready numbers (the regularizer module is left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "regularizer"}


def _percentiles(x: torch.Tensor, percentiles: tuple[int, ...] = PERCENTILES) -> dict[str, float]:
    x = x.detach().float().flatten().cpu()
    out = {"mean": x.mean().item()}
    qs = torch.quantile(x, torch.tensor([p / 100 for p in percentiles])) if x.numel() <= 16_000_000 else None
    for i, p in enumerate(percentiles):
        if qs is not None:
            out[f"p{p}"] = qs[i].item()
        else:
            out[f"p{p}"] = x.kthvalue(max(1, math.ceil(p / 100 * x.numel()))).values.item()
    return out


@torch.no_grad()
def _prediction_errors(f: ResidualFunction, data: TransitionTensors, chunk: int) -> torch.Tensor:
    errs = [((obs + f(obs, act)) - nxt).norm(dim=-1) for obs, act, nxt in data.chunks(chunk)]
    return torch.cat(errs) if errs else torch.zeros(0)


def _slack_weights(reg, net, data: TransitionTensors, chunk: int) -> torch.Tensor | None:
    """The learned weight of each row of ``data`` under the ``slack`` option, ``None`` under any other."""
    if not isinstance(reg, SlackWeights):
        return None
    parts = [reg.weight(net.normalize_input(obs, act)) for obs, act, _ in data.chunks(chunk)]
    return torch.cat(parts) if parts else torch.zeros(0)


def _weight_summary(w: torch.Tensor | None) -> dict[str, float]:
    """The report's ``slack_weight`` (empty without a slack or rows)."""
    if w is None or w.numel() == 0:
        return {}
    return _percentiles(w, (5, 50, 95)) | {"below_half": (w < 0.5).float().mean().item()}


@torch.no_grad()
def _versus_no_change(f: ResidualFunction, model_err: torch.Tensor, data: TransitionTensors, chunk: int) -> dict:
    """The report's ``no_change_error``, ``beats_no_change`` and ``skill_by_dim`` for the rows ``model_err`` was
    measured on (one more pass of the model: per-dim sums, so memory stays one chunk)."""
    if model_err.numel() == 0:
        return {}
    sse, sst, norms = 0.0, 0.0, []  # one pass; sums in float64: millions of rows stay exact enough for a ratio
    for obs, act, nxt in data.chunks(chunk):
        step = nxt - obs
        norms.append(step.norm(dim=-1))
        sse = sse + ((obs + f(obs, act)) - nxt).double().pow(2).sum(0)
        sst = sst + step.double().pow(2).sum(0)
    base = torch.cat(norms).to(model_err.device)
    by_dim = [None if t == 0 else 1.0 - e / t for e, t in zip(sse.tolist(), sst.tolist())]
    return {"no_change_error": _percentiles(base), "beats_no_change": (model_err < base).float().mean().item(),
            "skill_by_dim": by_dim}


def _local_lipschitz(
    f: ResidualFunction, data: TransitionTensors, rows: int, seed: int, chunk: int = 1024
) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pick = torch.randperm(len(data), generator=g)[: min(rows, len(data))]
    ks, ka = [], []
    for lo in range(0, pick.numel(), chunk):
        obs, act, _ = data.get(pick[lo : lo + chunk].to(data.device))
        Js, Ja = f.jacobians(obs, act)
        ks.append(torch.linalg.matrix_norm(Js.detach(), ord=2))
        ka.append(torch.linalg.matrix_norm(Ja.detach(), ord=2))
    return torch.cat(ks), torch.cat(ka)


def measure_dynamics(
    dynamics,
    source,
    *,
    lipschitz_rows: int = 4096,
    chunk_size: int = 65536,
    seed: int = 0,
    device: str | torch.device | None = None,
    keys: TransitionKeys = DEFAULT_KEYS,
) -> DynamicsReport:
    """Measure ε and local Lipschitz constants of any dynamics module on a buffer's data.

    ``keys``: where the data's observation, action and next observation live (a user
    TensorDictModule is called with its observation and action under those keys).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ccil.dynamics import DynamicsModel, ResidualMLP
        >>> td = TensorDict(observation=torch.randn(64, 3), action=torch.randn(64, 1),
        ...                 next=TensorDict(observation=torch.randn(64, 3), batch_size=[64]), batch_size=[64])
        >>> rep = measure_dynamics(DynamicsModel(ResidualMLP(3, 1, hidden_sizes=(8,))), td)
        >>> sorted(rep.lipschitz_state)[:2]
        ['mean', 'p100']
    """
    f = as_residual_function(dynamics, keys)
    dev = device or f.device
    data = load_transitions(source, chunk_size=chunk_size, device=dev, keys=keys)
    was_training = dynamics.training
    dynamics.eval()
    try:
        errs = _prediction_errors(f, data, chunk_size)
        ks, ka = _local_lipschitz(f, data, lipschitz_rows, seed)
        spread = _disagreement(f, data, chunk_size) if f.disagreement is not None else {}
        versus = _versus_no_change(f, errs, data, chunk_size)
    finally:
        dynamics.train(was_training)
    stats = _percentiles(errs)
    return DynamicsReport(stats, stats, _percentiles(ks), _percentiles(ka), len(data), 0, disagreement=spread,
                          **data_ranges(data, chunk_size),
                          **versus)


@torch.no_grad()
def _disagreement(net, data: TransitionTensors, chunk: int) -> dict[str, float]:
    """Percentiles of an ensemble's spread at the data's own rows (what ``max_disagreement="p95"`` reads)."""
    return _percentiles(torch.cat([net.disagreement(obs, act) for obs, act, _ in data.chunks(chunk)]))


@torch.no_grad()
def data_ranges(data: TransitionTensors, chunk: int) -> dict:
    """The report's data-range fields, in one streaming pass: ``constant_observation_dims`` (the observation
    dims whose value is the same in every transition) and ``action_range`` (``[low, high]`` per action dim)."""
    low = high = a_low = a_high = None
    for obs, act, nxt in data.chunks(chunk):
        both = torch.cat([obs, nxt], 0)
        lo, hi, a_lo, a_hi = both.amin(0), both.amax(0), act.amin(0), act.amax(0)
        if low is None:
            low, high, a_low, a_high = lo, hi, a_lo, a_hi
        else:
            low, high = torch.minimum(low, lo), torch.maximum(high, hi)
            a_low, a_high = torch.minimum(a_low, a_lo), torch.maximum(a_high, a_hi)
    if low is None:
        return {"constant_observation_dims": [], "action_range": []}
    return {"constant_observation_dims": (low == high).nonzero().flatten().tolist(),
            "action_range": [a_low.tolist(), a_high.tolist()]}
