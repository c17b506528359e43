"""Controls for CCIL's labels: the same label rows with one ingredient taken away.

A BC policy trained on demonstrations plus labels can gain from the labels' *answers* (the corrective
action paired with the label's state), from *where* the labels lie (the states they add), or merely from
more rows near the data (smoothing). Each control keeps the labels' count and source rows and replaces
one ingredient, so training BC on it beside CCIL tells which one does the work on your data:

- ``"states"``: each label's state with its source transition's expert action (the answer taken away).
  Disturbed-action labels differ from it; a backtrack label already carries its source's expert action,
  so for those this control *is* the label.
- ``"isotropic"``: the source's expert action, and the label's displacement from its source state turned
  to a uniformly random direction, same length in the demonstrations' standardized units (where the label
  lies taken away, how far it lies kept): the control backtrack labels need.

The results table runs both (``recipes/bc_ccil.py``'s ``ccil-states`` and ``ccil-isotropic``).
"""

from __future__ import annotations

import warnings
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase

from ..data.transitions import (
    DEFAULT_KEYS,
    TransitionError,
    TransitionKeys,
    iter_storage_chunks,
    num_transitions,
    read_transitions,
)
from ..validation import check_choice, check_seed
from .layout import CCIL_KEY

__all__ = ["CONTROLS", "ControlPrecisionWarning", "control_labels", "isotropic_states", "observation_scale"]

CONTROLS = ("states", "isotropic")


class ControlPrecisionWarning(UserWarning):
    """The isotropic control's states could not keep the labels' length: on some dims the demonstrations vary
    by less than a few float32 steps of the values themselves, so a fraction of a standard deviation there
    rounds away."""


def isotropic_states(source: torch.Tensor, label: torch.Tensor, std: torch.Tensor, seed: int) -> torch.Tensor:
    """Each label's displacement from its source state, turned to a uniformly random direction and kept at
    its length, both in standardized units (``std`` per observation dim).

    Dims whose ``std`` is 0 (the demonstrations never change them) stay at the source's value: a displacement
    there would be novelty no label brings. Deterministic in ``seed``; one draw for every label.

    Examples:
        >>> src, lab = torch.zeros(3, 2), torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]])
        >>> out = isotropic_states(src, lab, torch.ones(2), seed=0)
        >>> torch.allclose(out.norm(dim=-1), lab.norm(dim=-1))
        True
    """
    if source.shape != label.shape or std.shape != source.shape[-1:]:
        raise TransitionError(f"isotropic_states: source {tuple(source.shape)}, label {tuple(label.shape)} and "
                              f"std {tuple(std.shape)} must be [N, d], [N, d] and [d].")
    std = std.to(source.device, source.dtype)
    varies = std > 0
    scale = torch.where(varies, std, torch.ones_like(std))
    length = ((label - source) / scale * varies).norm(dim=-1, keepdim=True)
    g = torch.Generator().manual_seed(seed)  # drawn on the CPU: the same states on every device
    noise = torch.randn(source.shape, generator=g, dtype=source.dtype).to(source.device) * varies
    direction = noise / noise.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(source.dtype).tiny)
    out = source + length * direction * scale
    _warn_if_rounded(out, source, scale, varies, length)
    return out


def _warn_if_rounded(out, source, scale, varies, length) -> None:
    """Warn when rounding to the states' dtype lost more than 1 % of the asked length: the control would
    otherwise lie nearer the data than the labels it stands for, and nothing would say so."""
    asked = float(length.sum())
    if not asked > 0:
        return
    kept = float(((out - source) / scale * varies).norm(dim=-1).sum()) / asked
    if kept >= 0.99:
        return
    ulp = torch.finfo(source.dtype).eps * source.abs().amax(0).clamp_min(torch.finfo(source.dtype).tiny)
    coarse = ((scale / ulp < 100) & varies).nonzero().flatten().tolist()
    warnings.warn(
        f"isotropic_states kept {kept:.1%} of the labels' standardized length: the {source.dtype} states cannot hold "
        f"a fraction of a standard deviation on dims {coarse}; pass std= with them set to 0 to keep them fixed "
        f"(docs/diagnostics.md#control-precision).",
        ControlPrecisionWarning, stacklevel=3)


def observation_scale(expert, *, keys: TransitionKeys = DEFAULT_KEYS, chunk_size: int = 65_536) -> torch.Tensor:
    """Per-dim standard deviation of the demonstrations' observations, 0 on dims they never change.

    ``expert``: a TensorDict of transitions, or a replay buffer / storage, read in chunks of ``chunk_size``
    transitions (bounded memory on storages larger than RAM).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.tensor([[0.0, 1.0], [2.0, 1.0]]), batch_size=[2])
        >>> observation_scale(td).tolist()
        [1.4142135381698608, 0.0]
    """
    chunks = [expert] if isinstance(expert, TensorDictBase) else (c for _, c in iter_storage_chunks(expert, chunk_size))
    n, total, sq, lo, hi = 0, None, None, None, None
    for td in chunks:
        if keys.observation not in td.keys(True):
            raise TransitionError(f"observation_scale: the demonstrations lack {keys.observation!r}.")
        obs = td.get(keys.observation).reshape(-1, td.get(keys.observation).shape[-1]).double()
        s, q, mn, mx = obs.sum(0), (obs * obs).sum(0), obs.amin(0), obs.amax(0)
        n, total = n + obs.shape[0], s if total is None else total + s
        sq = q if sq is None else sq + q
        lo, hi = (mn, mx) if lo is None else (torch.minimum(lo, mn), torch.maximum(hi, mx))
    if n < 2:
        raise TransitionError(f"observation_scale needs at least two demonstration rows, got {n}.")
    mean = total / n
    var = ((sq - n * mean * mean) / (n - 1)).clamp_min(0.0)
    return torch.where(hi > lo, var.sqrt(), torch.zeros_like(var)).float()


def _check_sources(labels: TensorDictBase, rows: TensorDictBase, source_obs: torch.Tensor, keys) -> None:
    """Each label's target (its next observation) is its source row's state (backtrack) or next state (disturbed
    action): rows in another order than the labels' numbering (an ``ndim=2`` buffer's data as it was collected,
    a shuffled copy) would pair labels with strangers' actions, so they are refused instead."""
    if keys.next_observation not in labels.keys(True):
        warnings.warn(
            f"control_labels: the labels carry no {keys.next_observation!r}, so their pairing with the rows at "
            "source_index cannot be checked (docs/diagnostics.md#unpaired-control-labels).", UserWarning, stacklevel=3)
        return
    target = labels.get(keys.next_observation).reshape(source_obs.shape).to(source_obs.dtype)

    def close(x: torch.Tensor) -> torch.Tensor:
        return ((target - x).abs() <= 1e-6 + 1e-5 * x.abs()).all(-1)

    ok = close(source_obs)
    if keys.next_observation in rows.keys(True):
        ok |= close(rows.get(keys.next_observation).to(source_obs.device, source_obs.dtype).reshape(target.shape))
    if not bool(ok.all()):
        bad = int((~ok).sum())
        raise TransitionError(
            f"control_labels: {bad} of {ok.numel()} labels do not lead to the transition at their source_index "
            "(their next observation is neither its state nor its next state): the demonstrations are not in the "
            "labels' numbering. Pass the replay buffer the labels came from, or its rows in storage order "
            "(torchrl_ccil.data.read_transitions(rb.storage, torch.arange(len(rb))): an ndim=2 storage numbers "
            "its rows along its own layout, not the order the data was collected in).")


def control_labels(
    labels: TensorDictBase,
    expert,
    control: Literal["states", "isotropic"],
    *,
    seed: int = 0,
    std: torch.Tensor | None = None,
    keys: TransitionKeys = DEFAULT_KEYS,
) -> TensorDict:
    """BC rows of one control of ``labels`` (see the module doc): ``observation``, ``action`` and the label's
    ``("ccil", "source_index")``, one row per label, on the labels' device.

    ``labels``: accepted labels as ``CCILAugment.generate`` or ``write_labels`` give them (their
    ``("ccil", "source_index")`` numbers the transitions they came from). ``expert``: those transitions, a
    TensorDict in that numbering or the replay buffer / storage itself. ``std``: the standardized units of
    ``"isotropic"`` (default: :func:`observation_scale` of ``expert``). Nothing is written anywhere: train BC
    on ``torch.cat([expert_rows, control_rows])`` beside CCIL's ``torch.cat([expert_rows, labels])``.

    Examples:
        >>> from tensordict import TensorDict
        >>> expert = TensorDict(observation=torch.randn(8, 3), action=torch.randn(8, 1), batch_size=[8])
        >>> src = torch.tensor([0, 3, 5])
        >>> labels = TensorDict(observation=expert["observation"][src] + 0.1, action=torch.zeros(3, 1),
        ...                     next=TensorDict(observation=expert["observation"][src], batch_size=[3]),
        ...                     ccil=TensorDict(source_index=src, batch_size=[3]), batch_size=[3])
        >>> rows = control_labels(labels, expert, "isotropic", seed=0)
        >>> torch.equal(rows["action"], expert["action"][src]), rows.shape
        (True, torch.Size([3]))
    """
    control = check_choice("control", control, CONTROLS)
    seed = check_seed("seed", seed)
    index_key = (CCIL_KEY, "source_index")
    missing = [k for k in (keys.observation, index_key) if k not in labels.keys(True)]
    if missing:
        raise TransitionError(f"control_labels: labels lack {missing}: pass the labels CCILAugment.generate or "
                              "write_labels gave (each carries the index of the transition it came from).")
    src = labels.get(index_key).reshape(-1).long()
    total = expert.shape[0] if isinstance(expert, TensorDictBase) else num_transitions(expert)
    if src.numel() and (int(src.min()) < 0 or int(src.max()) >= total):
        raise TransitionError(f"control_labels: source_index spans [{int(src.min())}, {int(src.max())}] but the "
                              f"demonstrations hold {total} transitions: pass the buffer the labels came from.")
    if isinstance(expert, TensorDictBase):
        rows = expert[src if expert.device is None else src.to(expert.device)]
    else:
        rows = read_transitions(expert, src.cpu())
    missing = [k for k in (keys.observation, keys.action) if k not in rows.keys(True)]
    if missing:
        raise TransitionError(f"control_labels: the demonstrations lack {missing}.")
    dev = labels.get(keys.observation).device
    label_obs = labels.get(keys.observation)
    source_obs = rows.get(keys.observation).to(dev, label_obs.dtype).reshape(label_obs.shape)
    _check_sources(labels, rows, source_obs, keys)
    if control == "states":
        obs = label_obs.clone()
    else:
        scale = observation_scale(expert, keys=keys) if std is None else torch.as_tensor(std)
        obs = isotropic_states(source_obs, label_obs, scale, seed)
    out = TensorDict({}, batch_size=[src.numel()], device=dev)
    out.set(keys.observation, obs)
    out.set(keys.action, rows.get(keys.action).to(dev).clone())
    out.set(index_key, src.to(dev))
    return out
