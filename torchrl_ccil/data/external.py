"""Standard offline datasets (D4RL, Minari) through TorchRL, converted to this package's layout.

TorchRL's ``D4RLExperienceReplay`` / ``MinariExperienceReplay`` download and memory-map
the data (``root/<dataset_id>``); later constructions read that copy offline. What they
give differs in two ways that matter to CCIL, fixed by :func:`convert_offline_dataset`:

- D4RL zeroes ``("next", "observation")`` on every ``("next", "done")`` row (it has no
  real next state there). Those rows are dropped, and the row before each becomes the
  episode's last transition (``("next", "truncated")``), so nothing invents a next state.
- Minari stores float64 and an int ``episode`` key; D4RL has no episode key. Both come out
  float32 with ``episode`` (int64) and ``step_count``/``("next", "step_count")``, so
  :func:`~torchrl_ccil.data.check_episode_boundaries` can verify no row crosses an episode.

>>> import torch
>>> from tensordict import TensorDict
>>> T = 4   # one D4RL-style episode of 3 real transitions + a zeroed done row
>>> raw = TensorDict(observation=torch.arange(T * 2.).reshape(T, 2).double(), action=torch.zeros(T, 1),
...     next=TensorDict(observation=torch.cat([torch.arange(2, T * 2.).reshape(T - 1, 2), torch.zeros(1, 2)]).double(),
...                     reward=torch.zeros(T, 1), done=torch.tensor([[False]] * 3 + [[True]]),
...                     terminated=torch.tensor([[False]] * 3 + [[True]]),
...                     truncated=torch.zeros(T, 1, dtype=torch.bool),
...                     batch_size=[T]), batch_size=[T])
>>> td = convert_offline_dataset(raw, "d4rl")
>>> td.batch_size, td["observation"].dtype, td["next", "done"].squeeze(-1).tolist()
(torch.Size([3]), torch.float32, [False, False, True])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from ..validation import OptionError
from .transitions import TransitionError, check_episode_boundaries

__all__ = ["EXTERNAL_SOURCES", "convert_offline_dataset"]

EXTERNAL_SOURCES = ("d4rl", "minari")
_FLAGS = ("done", "terminated", "truncated")


def _flag(td: TensorDictBase, key, n: int) -> torch.Tensor:
    if key in td.keys(include_nested=True):
        return td.get(key).reshape(n, -1).any(-1)
    return torch.zeros(n, dtype=torch.bool)


def convert_offline_dataset(td: TensorDictBase, source: str) -> TensorDict:
    """Convert a TorchRL D4RL/Minari dataset TensorDict to one real transition per row.

    Args:
        td: the dataset's storage contents (``rb.storage[:]``), flat ``[N]``.
        source: ``"d4rl"`` or ``"minari"``.

    Returns:
        ``observation``, ``action``, ``episode``, ``step_count``, ``done``/``terminated``/
        ``truncated`` and ``next/{observation, reward, done, terminated, truncated,
        step_count}``, float32 floats, in the original row order.
    """
    if source not in EXTERNAL_SOURCES:
        raise OptionError(f"source must be one of {EXTERNAL_SOURCES}, got {source!r}.")
    for key in ("observation", "action", ("next", "observation")):
        if key not in td.keys(include_nested=True):
            raise TransitionError(f"{source} dataset has no {key!r} (keys: {sorted(map(str, td.keys(True, True)))}).")
    n = td.batch_size[0]
    if n == 0:
        raise TransitionError(f"{source} dataset is empty.")
    done = _flag(td, ("next", "done"), n) | _flag(td, ("next", "terminated"), n) | _flag(td, ("next", "truncated"), n)
    terminated = _flag(td, ("next", "terminated"), n)
    if source == "minari" and "episode" in td.keys():
        key = td.get("episode").reshape(n).to(torch.int64)
        # an episode change also ends the previous episode, and a done row starts a new one even where the key
        # does not change (TorchRL's Minari reader of a local dataset numbers every row episode 0)
        done = done | torch.cat([key[1:] != key[:-1], torch.ones(1, dtype=torch.bool)])
        episode = torch.cat([torch.zeros(1, dtype=torch.int64), done[:-1].to(torch.int64).cumsum(0)])
        keep = torch.ones(n, dtype=torch.bool)
    else:
        # episode ids from the done flags; a new episode starts after each done row
        episode = torch.cat([torch.zeros(1, dtype=torch.int64), done[:-1].to(torch.int64).cumsum(0)])
        # D4RL: the done row's next observation is zeroed (no real next state): drop it
        keep = ~done if source == "d4rl" else torch.ones(n, dtype=torch.bool)
    idx = keep.nonzero().squeeze(-1)
    if idx.numel() == 0:
        raise TransitionError(f"{source} dataset has no transition with a real next observation.")
    ep = episode[idx]
    # the kept rows' episode ends: the last kept row of each episode
    end = torch.cat([ep[1:] != ep[:-1], torch.ones(1, dtype=torch.bool)])
    real_done = done[idx]
    term = terminated[idx] & real_done
    trunc = end & ~term
    ends = end | real_done
    # step counter within each (kept) episode
    first = torch.cat([torch.ones(1, dtype=torch.bool), ep[1:] != ep[:-1]])
    pos = torch.arange(idx.numel())
    start = torch.cummax(torch.where(first, pos, torch.zeros_like(pos)), 0).values
    step = (pos - start).unsqueeze(-1)
    f32 = lambda x: x.to(torch.float32)  # noqa: E731
    nobs = f32(td.get(("next", "observation"))[idx])
    reward = td.get(("next", "reward"))[idx] if ("next", "reward") in td.keys(True) else torch.zeros(idx.numel(), 1)
    reward = f32(reward).reshape(idx.numel(), -1)
    no = torch.zeros(idx.numel(), 1, dtype=torch.bool)
    out = TensorDict(
        observation=f32(td.get("observation")[idx]),
        action=f32(td.get("action")[idx]),
        episode=ep,
        step_count=step,
        done=no, terminated=no.clone(), truncated=no.clone(),
        next=TensorDict(
            observation=nobs, reward=reward, done=ends.unsqueeze(-1), terminated=term.unsqueeze(-1),
            truncated=trunc.unsqueeze(-1), step_count=step + 1, batch_size=[idx.numel()],
        ),
        batch_size=[idx.numel()],
    )
    check_episode_boundaries(out, f"{source} dataset")
    return out
