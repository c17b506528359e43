"""Builders from trajectory lists to TorchRL's one-transition-per-row layout."""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)

from ..validation import OptionError, OptionTypeError
from .transitions import TransitionError

__all__ = [
    "load_pickle_trajectories",
    "make_replay_buffer",
    "trajectories_to_tensordict",
    "transitions_from_flat",
]


def _as_f32(x, name: str, index: int) -> torch.Tensor:
    try:
        arr = np.asarray(x)
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise OptionTypeError(f"dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    except (TypeError, ValueError) as e:  # ragged lists, strings, objects
        raise TransitionError(f"trajectory {index}: '{name}' is not a numeric [T, dim] array ({e}).") from None
    if not torch.is_floating_point(t):
        t = t.to(torch.float32)
    if t.ndim == 1:
        t = t.unsqueeze(-1)
    if t.ndim != 2:
        raise TransitionError(f"trajectory {index}: '{name}' must be [T, dim], got {tuple(t.shape)}.")
    out = t.to(torch.float32)
    overflow = torch.isfinite(t) & ~torch.isfinite(out)
    if bool(overflow.any()):
        raise TransitionError(
            f"trajectory {index}: '{name}' holds {int(overflow.sum())} value(s) beyond float32's range "
            f"(|x| > 3.4e38, e.g. {t[overflow][0].item():.3g}); they would become inf. Rescale or clean the data."
        )
    return out


def trajectories_to_tensordict(
    trajectories: Sequence[Mapping[str, np.ndarray]],
    *,
    next_obs_included: bool | None = None,
) -> TensorDict:
    """Turn a list of trajectories into transitions, one per row, none crossing an episode.

    Each trajectory is a dict with ``observations`` and ``actions`` (numpy or torch), and
    optionally ``rewards`` and ``terminals``/``terminated`` (per step, or a bool for the
    whole episode). With ``T`` actions, ``observations`` may hold ``T + 1`` rows (the final
    observation included) or ``T`` rows (the paper's pickles), in which case the last
    action has no next state and is dropped, giving ``T - 1`` transitions.

    Keys written: ``observation``, ``action``, ``episode``, ``step_count``, ``done``,
    ``terminated``, ``truncated`` and under ``"next"``: ``observation``, ``reward``,
    ``done``, ``terminated``, ``truncated``, ``step_count``. The last transition of each
    episode is ``done``: ``terminated`` if the trajectory says so, else ``truncated``.

    Examples:
        >>> import numpy as np
        >>> trajs = [{"observations": np.zeros((5, 3)), "actions": np.zeros((5, 1))},
        ...          {"observations": np.ones((4, 3)), "actions": np.ones((4, 1))}]
        >>> td = trajectories_to_tensordict(trajs)
        >>> td.batch_size, td["episode"].unique().tolist()
        (torch.Size([7]), [0, 1])
    """
    if len(trajectories) == 0:
        raise TransitionError("no trajectories given: pass at least one with 'observations' and 'actions'.")
    parts = []
    for i, traj in enumerate(trajectories):
        if not isinstance(traj, Mapping):
            raise TransitionError(f"trajectory {i}: expected a dict with 'observations' and 'actions', got "
                                  f"{type(traj).__name__}.")
        for k in ("observations", "actions"):
            if k not in traj:
                raise TransitionError(f"trajectory {i}: missing '{k}' (has {sorted(traj)}).")
        obs = _as_f32(traj["observations"], "observations", i)
        act = _as_f32(traj["actions"], "actions", i)
        n_act = act.shape[0]
        if obs.shape[0] == n_act + 1 and next_obs_included is not False:
            T = n_act
        elif obs.shape[0] == n_act and next_obs_included is not True:
            T = n_act - 1
            act = act[:T]
        else:
            raise TransitionError(
                f"trajectory {i}: {obs.shape[0]} observations for {n_act} actions; expected "
                f"{n_act + 1} (final observation included) or {n_act} (last action dropped)."
            )
        if T < 1:
            continue
        rewards = traj.get("rewards")
        if rewards is None:
            reward = torch.zeros(T, 1)
        else:
            reward = _as_f32(rewards, "rewards", i)  # [T', 1] or a [T', dim] array
            if reward.shape[1] != 1:
                raise TransitionError(f"trajectory {i}: 'rewards' must be one number per step, got shape "
                                      f"{tuple(reward.shape)}.")
            if reward.shape[0] < T:
                raise TransitionError(f"trajectory {i}: {reward.shape[0]} rewards for {T} transitions; give one "
                                      f"reward per action (or leave 'rewards' out).")
            reward = reward[:T].reshape(T, 1)
        terminal = traj.get("terminals", traj.get("terminated", False))
        term = torch.zeros(T, 1, dtype=torch.bool)
        if np.ndim(terminal) == 0:
            term[-1] = bool(terminal)
        else:
            flags = np.asarray(terminal).reshape(-1)
            if flags.shape[0] < T:
                raise TransitionError(f"trajectory {i}: {flags.shape[0]} terminal flags for {T} transitions.")
            term[:, 0] = torch.as_tensor(flags[:T].astype(bool), dtype=torch.bool)
        if term[:-1].any():
            raise TransitionError(
                f"trajectory {i}: terminal flag set before its last step; split it into episodes first."
            )
        trunc = torch.zeros(T, 1, dtype=torch.bool)
        trunc[-1] = ~term[-1]
        steps = torch.arange(T).unsqueeze(-1)
        no = torch.zeros(T, 1, dtype=torch.bool)
        parts.append(
            TensorDict(
                observation=obs[:T],
                action=act,
                episode=torch.full((T,), i, dtype=torch.int64),
                step_count=steps,
                done=no,
                terminated=no.clone(),
                truncated=no.clone(),
                next=TensorDict(
                    observation=obs[1 : T + 1],
                    reward=reward,
                    done=term | trunc,
                    terminated=term,
                    truncated=trunc,
                    step_count=steps + 1,
                    batch_size=[T],
                ),
                batch_size=[T],
            )
        )
    if not parts:
        raise TransitionError("every trajectory is too short to hold one transition.")
    first = parts[0]
    for part in parts[1:]:  # one dataset: every trajectory with the same observation and action sizes
        for key in ("observation", "action"):
            if part.get(key).shape[-1] != first.get(key).shape[-1]:
                raise TransitionError(
                    f"trajectory {int(part['episode'][0])}: {key}s of size {part.get(key).shape[-1]}, but trajectory "
                    f"{int(first['episode'][0])}'s have size {first.get(key).shape[-1]}; every trajectory of one "
                    f"dataset must have the same {key} size."
                )
    return torch.cat(parts, 0)


def transitions_from_flat(
    observations: np.ndarray | torch.Tensor,
    actions: np.ndarray | torch.Tensor,
    episode_ids: np.ndarray | torch.Tensor,
) -> TensorDict:
    """Pair consecutive rows of flat arrays into transitions, only within an episode.

    Row ``i`` and row ``i + 1`` form a transition only when ``episode_ids`` agree, so no
    transition crosses an episode end; the last row of each episode starts none.

    Examples:
        >>> import numpy as np
        >>> td = transitions_from_flat(np.arange(10.).reshape(5, 2), np.zeros((5, 1)),
        ...                            np.array([0, 0, 0, 1, 1]))
        >>> td["next", "observation"][:, 0].tolist()
        [2.0, 4.0, 8.0]
    """
    obs = torch.as_tensor(np.asarray(observations), dtype=torch.float32)
    act = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    ep = torch.as_tensor(np.asarray(episode_ids)).reshape(-1)
    if obs.ndim != 2 or act.ndim != 2 or not (obs.shape[0] == act.shape[0] == ep.shape[0]):
        raise TransitionError(
            f"flat arrays must be observations [N, d], actions [N, k], episode_ids [N]; got "
            f"{tuple(obs.shape)}, {tuple(act.shape)}, {tuple(ep.shape)}."
        )
    same = ep[1:] == ep[:-1]
    idx = same.nonzero().squeeze(-1)
    n = idx.numel()
    if n == 0:
        raise TransitionError("no two consecutive rows share an episode id: no transitions.")
    # step within episode: position minus the episode's first row
    starts = torch.ones_like(ep, dtype=torch.bool)
    starts[1:] = ~same
    first = torch.cummax(torch.where(starts, torch.arange(ep.numel()), 0), 0).values
    step = (torch.arange(ep.numel()) - first)[idx].unsqueeze(-1)
    last = torch.ones(n, 1, dtype=torch.bool)
    last[:-1, 0] = idx[1:] != idx[:-1] + 1
    no = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        observation=obs[idx],
        action=act[idx],
        episode=ep[idx].to(torch.int64),
        step_count=step,
        done=no,
        terminated=no.clone(),
        truncated=no.clone(),
        next=TensorDict(
            observation=obs[idx + 1],
            reward=torch.zeros(n, 1),
            done=last,
            terminated=torch.zeros_like(last),
            truncated=last.clone(),
            step_count=step + 1,
            batch_size=[n],
        ),
        batch_size=[n],
    )


def load_pickle_trajectories(path: str | os.PathLike, *, allow_pickle: bool = False) -> TensorDict:
    """Load the paper's pickle format (a list of trajectory dicts) as transitions.

    A pickle can run arbitrary code when loaded, so this refuses unless
    ``allow_pickle=True`` is passed explicitly. Consecutive rows of each trajectory are
    consecutive steps; ``T`` observations give ``T - 1`` transitions.

    Examples:
        >>> import pickle, tempfile, numpy as np
        >>> f = tempfile.NamedTemporaryFile(suffix=".pkl", delete=False)
        >>> pickle.dump([{"observations": np.zeros((3, 2), np.float32),
        ...               "actions": np.zeros((3, 1), np.float32)}], f); f.close()
        >>> load_pickle_trajectories(f.name, allow_pickle=True).batch_size
        torch.Size([2])
    """
    path = Path(path)
    if not allow_pickle:
        raise PermissionError(
            f"refusing to unpickle {path}: a pickle can execute code when loaded. If you trust "
            f"the file, call load_pickle_trajectories(path, allow_pickle=True)."
        )
    if not path.exists():
        raise FileNotFoundError(f"no such pickle: {path}")
    try:
        with path.open("rb") as fh:
            obj = pickle.load(fh)  # noqa: S301 -- explicit opt-in above
    except Exception as e:  # truncated, corrupt or not a pickle: say which file and why
        raise TransitionError(f"{path}: not a readable pickle ({type(e).__name__}: {e}).") from e
    if isinstance(obj, Mapping):
        obj = [obj]
    if not isinstance(obj, Sequence) or isinstance(obj, (str, bytes)):
        raise TransitionError(f"{path}: expected a list of trajectory dicts, got {type(obj).__name__}.")
    try:
        return trajectories_to_tensordict(obj)
    except TransitionError as e:
        raise TransitionError(f"{path}: {e}") from None


def make_replay_buffer(
    data: TensorDict,
    *,
    storage: str = "tensor",
    max_size: int | None = None,
    scratch_dir: str | os.PathLike | None = None,
    batch_size: int = 256,
    sampler=None,
    device: str | torch.device = "cpu",
) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` holding ``data`` in a RAM or memmap storage.

    Args:
        data: transitions ``[N]``.
        storage: ``"tensor"`` (``LazyTensorStorage``) or ``"memmap"`` (``LazyMemmapStorage``).
        max_size: capacity (default: ``len(data)``).
        scratch_dir: folder for the memmap files.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rb = make_replay_buffer(TensorDict(observation=torch.zeros(8, 2), batch_size=[8]), batch_size=4)
        >>> len(rb), rb.sample().shape
        (8, torch.Size([4]))
    """
    cap = max_size or data.batch_size[0]
    if cap < data.batch_size[0]:  # extend would wrap around and keep only the last `cap` rows, silently
        raise OptionError(f"max_size={max_size} is smaller than the {data.batch_size[0]} transitions given; a full "
                          f"storage overwrites its oldest rows. Leave max_size out, or give at least "
                          f"{data.batch_size[0]}.")
    if storage == "tensor":
        st = LazyTensorStorage(cap, device=device)
    elif storage == "memmap":
        st = LazyMemmapStorage(cap, scratch_dir=scratch_dir, device=device, existsok=True)
    else:
        raise OptionError(f"storage must be 'tensor' or 'memmap', got {storage!r}.")
    rb = TensorDictReplayBuffer(storage=st, sampler=sampler or RandomSampler(), batch_size=batch_size)
    rb.extend(data)
    return rb
