"""What labels add to the demonstrations they were made from (no simulator, no model needed).

Behaviour cloning fits one action per state. A label is worth something only where it lands
where the demonstrations give no answer, or where it answers differently from them; an
accurate label that sits among the demonstrations with the action they already give there is
more of the same data. :func:`label_novelty` measures both against the demonstrations' own
spread, in their standardized state and action units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase

from ..data.transitions import DEFAULT_KEYS, TransitionError, TransitionKeys
from ..progress import progress as progress_bar

__all__ = ["LabelNovelty", "label_novelty"]


@dataclass(frozen=True)
class LabelNovelty:
    """Labels against their demonstrations (medians unless named; state and action in per-dim std units).

    ``nn_distance``: a label's distance to its nearest demonstration row; ``revisit_distance`` and
    ``revisit_distance_p90``: a demonstration row's distance to its nearest other row outside its own
    step ± 1 (how densely the demonstrations cover their own states); ``beyond_revisit_p90``: the share
    of labels farther from every row than that p90 (labels that reach where the data does not);
    ``action_gap``: ‖a_label − a_nearest‖; ``revisit_action_gap``: the same between a row and its
    nearest revisit (how much the demonstrations' own answers vary at the closest place they return to).
    Observation dims the demonstrations never vary (``constant_dims`` of them) have no std to measure in: they
    are left out of the distances, and ``moves_constant_dims`` is the share of labels that change one.
    """

    labels: int
    nn_distance: float
    revisit_distance: float
    revisit_distance_p90: float
    beyond_revisit_p90: float
    action_gap: float
    revisit_action_gap: float
    constant_dims: int = 0
    moves_constant_dims: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _nearest(query: torch.Tensor, data: torch.Tensor, chunk: int,
             skip: Callable[[int, int], torch.Tensor] | None = None, bar=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Index and distance of each query row's nearest data row, ``chunk`` query rows at a time (bounded memory;
    ``skip(lo, hi)``: a ``[hi - lo, n]`` mask of data rows each query row must not match)."""
    idx, dist = [], []
    for lo in range(0, query.shape[0], chunk):
        d = torch.cdist(query[lo : lo + chunk], data)
        if skip is not None:
            d = d.masked_fill(skip(lo, lo + d.shape[0]), float("inf"))
        v, i = d.min(1)
        idx.append(i)
        dist.append(v)
        if bar is not None:
            bar.update(d.shape[0])
    return torch.cat(idx), torch.cat(dist)


def label_novelty(
    labels: TensorDictBase,
    expert: TensorDictBase,
    *,
    max_labels: int = 20_000,
    episode_key: str | tuple[str, ...] | None = "episode",
    keys: TransitionKeys = DEFAULT_KEYS,
    seed: int = 0,
    memory_budget: int = 64 << 20,
    progress: bool = False,
) -> LabelNovelty:
    """Where labels land among their demonstrations, and whether they answer differently there.

    A random ``max_labels`` of the labels and of the demonstration rows are measured (exact nearest
    neighbours over all demonstration rows, in chunks of about ``memory_budget`` bytes of distances).
    ``episode_key`` (if present in ``expert``) keeps a row's own neighbouring steps out of its revisits;
    without it only the row itself is left out, so consecutive steps count as revisits. ``progress``: a bar
    over both searches (under a minute of one CPU core on the wall pendulum's 250,000 rows).

    Measured on the results table's seed-40 labels (``recipes/analysis/label_conflict.py``): the pendulum's,
    where CCIL wins, stay inside the data (0.4 % beyond the revisit p90) and answer 0.45 action std
    differently from the nearest row, whose own revisits agree to 0.0002; Hopper's land as far from the data
    as the data from itself with a smaller action gap than the data's own (0.80 against 0.87).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = torch.linspace(0, 1, 200)[:, None].repeat(1, 2); a = s[:, :1].clone()
        >>> expert = TensorDict(observation=s, action=a, episode=torch.zeros(200, dtype=torch.long), batch_size=[200])
        >>> same = TensorDict(observation=s + 1e-3, action=a, batch_size=[200])   # on the data, its answer
        >>> new = TensorDict(observation=s + 1e-3, action=-a, batch_size=[200])   # on the data, another answer
        >>> label_novelty(same, expert).action_gap < 0.1 < label_novelty(new, expert).action_gap
        True
    """
    for name, td in (("labels", labels), ("expert", expert)):
        missing = [k for k in (keys.observation, keys.action) if k not in td.keys(True)]
        if missing:
            raise TransitionError(f"label_novelty: {name} lacks {missing}.")
    if expert.shape[0] < 2:
        raise TransitionError("label_novelty needs at least two demonstration rows.")
    g = torch.Generator().manual_seed(seed)
    pick = torch.randperm(labels.shape[0], generator=g)[:max_labels]
    obs, act = expert.get(keys.observation).float(), expert.get(keys.action).float()
    varies = obs.amax(0) > obs.amin(0)  # a constant dim has no std to measure distances in
    mean, std = obs.mean(0), obs.std(0).clamp_min(1e-12)
    a_std = act.std(0).clamp_min(1e-8)
    z = ((obs - mean) / std)[:, varies]
    n = z.shape[0]
    chunk = max(1, memory_budget // (4 * n))
    if labels.shape[0] == 0:
        return LabelNovelty(0, *([float("nan")] * 6), constant_dims=int((~varies).sum()))
    dev = z.device  # labels and demonstrations may live on different devices: measured where the data is
    lab_obs, lab_act = labels.get(keys.observation), labels.get(keys.action)
    picked = lab_obs[pick.to(lab_obs.device)].float().to(dev)
    moves = (picked[:, ~varies] != obs[0, ~varies]).any(-1).float().mean() if (~varies).any() else torch.zeros(())
    zl = ((picked - mean) / std)[:, varies]
    bar = progress_bar(total=zl.shape[0] + min(max_labels, n), desc="label novelty", unit="row", enabled=progress)
    nn, d_nn = _nearest(zl, z, chunk, bar=bar)
    gap = ((lab_act[pick.to(lab_act.device)].float().to(dev) - act[nn]) / a_std).norm(dim=-1)
    rows = torch.randperm(n, generator=g)[:max_labels].to(dev)
    episode = expert.get(episode_key).reshape(n).to(dev) \
        if episode_key is not None and episode_key in expert.keys(True) else None
    cols = torch.arange(n, device=dev)

    def own(lo: int, hi: int) -> torch.Tensor:
        r = rows[lo:hi, None]
        if episode is None:
            return cols[None] == r
        return ((cols[None] - r).abs() <= 1) & (episode[None] == episode[r])

    r_nn, r_d = _nearest(z[rows], z, chunk, skip=own, bar=bar)
    bar.close()
    r_gap = ((act[rows] - act[r_nn]) / a_std).norm(dim=-1)
    finite = torch.isfinite(r_d)  # a one-row episode with nothing else in the data has no revisit
    r_d, r_gap = r_d[finite], r_gap[finite]
    if r_d.numel() == 0:
        r_d = r_gap = torch.full((1,), float("nan"), device=dev)
    p90 = float(r_d.quantile(0.9))
    return LabelNovelty(
        labels=int(pick.numel()), nn_distance=float(d_nn.median()), revisit_distance=float(r_d.median()),
        revisit_distance_p90=p90, beyond_revisit_p90=float((d_nn > p90).float().mean()),
        action_gap=float(gap.median()), revisit_action_gap=float(r_gap.median()),
        constant_dims=int((~varies).sum()), moves_constant_dims=float(moves),
    )
