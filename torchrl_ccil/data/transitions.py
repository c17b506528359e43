"""Validation and chunked access to transitions held in TorchRL storages.

A transition is one row ``(observation, action, ("next", "observation"))``. Rows are
processed independently, so nothing ever pairs row ``i`` with row ``i + 1`` (after a
ring-buffer wrap-around, physical order is not chronological).

Storages come in several layouts: ``ndim=1`` (one transition per row), ``ndim=2`` (as
TorchRL's batched collectors write, ``[T, envs]``), and rows that carry their own batch
dimensions (``rb.extend(td.reshape(20, 2))`` into ``LazyTensorStorage(20)``). Every reader
and writer here goes through one flat index: transition ``i`` is element ``i`` of
``storage[:].reshape(-1)`` (row-major over the filled storage dimensions, then the rows'
own dimensions). ``("ccil", "source_index")`` is that index.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

from ..validation import CCILError, OptionError, OptionTypeError

OBS_KEY = "observation"
ACTION_KEY = "action"
NEXT_OBS_KEY = ("next", "observation")
NEXT_DONE_KEY = ("next", "done")
STEP_COUNT_KEY = "step_count"
# the flag CCILAugment writes on every row it adds (True: a synthesized label, not a recorded transition);
# defined here, below the label schema that re-exports it, so validation can refuse labels as training data
CORRECTIVE_KEY = "is_corrective"
NEXT_STEP_COUNT_KEY = ("next", "step_count")

__all__ = [
    "DEFAULT_KEYS",
    "ACTION_KEY",
    "CORRECTIVE_KEY",
    "NEXT_DONE_KEY",
    "NEXT_OBS_KEY",
    "OBS_KEY",
    "TransitionError",
    "TransitionKeys",
    "check_done_rows",
    "check_episode_boundaries",
    "excluded_rows",
    "has_next_state",
    "iter_storage_chunks",
    "num_transitions",
    "read_transitions",
    "storage_layout",
    "storage_of",
    "usable_rows",
    "validate_transitions",
]


class TransitionError(CCILError, ValueError):
    """Raised when transition data is malformed (keys, shapes, dtypes, values)."""


def _key_str(key) -> str:
    return str(key) if isinstance(key, str) else str(tuple(key))


def _nested_key(name: str, key) -> str | tuple[str, ...]:
    if isinstance(key, list):
        key = tuple(key)
    if isinstance(key, tuple) and len(key) == 1:
        key = key[0]
    ok = (isinstance(key, str) and key) or (
        isinstance(key, tuple) and key and all(isinstance(k, str) and k for k in key)
    )
    if not ok:
        raise OptionTypeError(f"{name} must be a TensorDict key: a string or a tuple of strings, got {key!r}.")
    return key


@dataclass(frozen=True)
class TransitionKeys:
    """Where a transition's fields live in a TensorDict (TorchRL's names by default).

    Like ``BCLoss.set_keys``: data keyed ``"state"``, or nested keys such as
    ``("robot", "proprio")``, are read and written where they are. Labels written by
    :class:`~torchrl_ccil.CCILAugment` use the same keys; the label fields stay under
    ``"ccil"`` and ``"is_corrective"``.

    ``exclude`` (off by default) names a bool key marking rows that are real data but not
    dynamics targets or label sources, e.g. ``"is_init"`` where an episode's first step
    starts from a state the dynamics cannot produce (a reset's zeroed last-action inputs).
    Such rows stay in the data for BC; see :func:`usable_rows`.

    Examples:
        >>> keys = TransitionKeys(observation="state", next_observation=("next", "state"))
        >>> keys.observation, keys.action, keys.next_observation
        ('state', 'action', ('next', 'state'))
        >>> TransitionKeys(exclude="is_init").exclude
        'is_init'
    """

    observation: str | tuple[str, ...] = OBS_KEY
    action: str | tuple[str, ...] = ACTION_KEY
    next_observation: str | tuple[str, ...] = NEXT_OBS_KEY
    done: str | tuple[str, ...] = NEXT_DONE_KEY
    exclude: str | tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "exclude" and self.exclude is None:
                continue
            object.__setattr__(self, f.name, _nested_key(f"{f.name}_key", getattr(self, f.name)))
        main = (self.observation, self.action, self.next_observation)
        if len(set(main)) != 3:
            raise OptionError(f"observation, action and next observation keys must differ, got {main}.")

    def replace(self, **keys) -> "TransitionKeys":
        """A copy with some keys changed (``None`` values are ignored)."""
        return replace(self, **{k: v for k, v in keys.items() if v is not None})

    @property
    def is_default(self) -> bool:
        """TorchRL's names for the four fields (whatever ``exclude`` is)."""
        return replace(self, exclude=None) == DEFAULT_KEYS


DEFAULT_KEYS = TransitionKeys()


def validate_transitions(
    td: TensorDictBase,
    *,
    require_next: bool = True,
    obs_dim: int | None = None,
    action_dim: int | None = None,
    where: str = "data",
    keys: TransitionKeys = DEFAULT_KEYS,
) -> TensorDictBase:
    """Check a batch of transitions and return it with float32 observation/action keys.

    Raises :class:`TransitionError` naming the problem for missing keys, wrong shapes,
    non-float dtypes and NaN/inf values. float64 leaves are cast to float32 with a
    warning (MuJoCo and Minari data are float64; models here are float32).

    Args:
        td: a TensorDict with batch dims ``[N]`` holding ``"observation"``, ``"action"``
            and, if ``require_next``, ``("next", "observation")``.
        require_next: whether ``("next", "observation")`` must be present (when present it is checked
            either way: shape, dtype, finite values).
        obs_dim, action_dim: expected trailing sizes (e.g. a model's), if known.
        where: a name for the data used in error messages.
        keys: where observation, action and next observation live (:class:`TransitionKeys`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 1),
        ...                 next=TensorDict(observation=torch.zeros(4, 3), batch_size=[4]),
        ...                 batch_size=[4])
        >>> validate_transitions(td).batch_size
        torch.Size([4])
    """
    if not isinstance(td, TensorDictBase):
        raise TransitionError(f"{where}: expected a TensorDict, got {type(td).__name__}.")
    if td.batch_dims != 1:
        raise TransitionError(
            f"{where}: expected one batch dimension [N] (one transition per row), got batch_size "
            f"{tuple(td.batch_size)}. Flatten it first, e.g. td.reshape(-1)."
        )
    names = keys
    present = set(td.keys(include_nested=True, leaves_only=True))
    # a next observation that is there is checked even where not required: labels and expert rows carry it
    with_next = require_next or names.next_observation in present
    keys = [names.observation, names.action] + ([names.next_observation] if with_next else [])
    missing = [k for k in keys if k not in present]
    if missing:
        hint = ("build it with torchrl_ccil.data.trajectories_to_tensordict, or name your keys with "
                "observation_key=/action_key=/next_observation_key=" if names.is_default else
                "check the observation_key/action_key/next_observation_key you passed")
        raise TransitionError(
            f"{where}: missing key(s) {', '.join(_key_str(k) for k in missing)}. CCIL needs "
            f"{', '.join(_key_str(k) for k in (names.observation, names.action, names.next_observation))} "
            f"(one transition per row); {hint}."
        )
    cast = []
    for key in keys:
        value = td.get(key)
        if value.ndim != 2:
            raise TransitionError(
                f"{where}: {_key_str(key)} must have shape [N, dim], got {tuple(value.shape)}."
            )
        if not torch.is_floating_point(value):
            raise TransitionError(
                f"{where}: {_key_str(key)} must be a floating-point tensor, got {value.dtype}."
            )
        if value.dtype != torch.float32:
            if not cast:
                td = td.copy()  # shallow: the caller's TensorDict and tensors stay as they were
            cast.append(_key_str(key))
            td.set(key, value.to(torch.float32))
    if cast:
        warnings.warn(
            f"{where}: casting {', '.join(cast)} to float32 (dynamics models are float32; "
            f"docs/diagnostics.md#float32-cast).",
            stacklevel=2,
        )
    obs, act = td.get(names.observation), td.get(names.action)
    if with_next and td.get(names.next_observation).shape != obs.shape:
        raise TransitionError(
            f"{where}: {_key_str(names.next_observation)} has shape {tuple(td.get(names.next_observation).shape)} "
            f"but {_key_str(names.observation)} has {tuple(obs.shape)}."
        )
    if obs_dim is not None and obs.shape[-1] != obs_dim:
        raise TransitionError(
            f"{where}: observation dim is {obs.shape[-1]} but the dynamics model expects {obs_dim}."
        )
    if action_dim is not None and act.shape[-1] != action_dim:
        raise TransitionError(
            f"{where}: action dim is {act.shape[-1]} but the dynamics model expects {action_dim}."
        )
    # every check folded into one flag: a single host sync per batch on the good path
    bad_rows = [~torch.isfinite(td.get(key)).all(-1) for key in keys]
    present = set(td.keys(include_nested=True, leaves_only=True))
    steps = STEP_COUNT_KEY in present and NEXT_STEP_COUNT_KEY in present
    if steps:
        bad_rows.append(_crossing(td))
    labels = CORRECTIVE_KEY in present and names.exclude != CORRECTIVE_KEY
    if labels:
        bad_rows.append(td.get(CORRECTIVE_KEY).reshape(td.batch_size[0], -1).any(-1))
    if not bool(torch.stack(bad_rows).any()):
        return td
    for key, bad in zip(keys, bad_rows):
        if bad.any():
            rows = bad.nonzero().squeeze(-1)
            raise TransitionError(
                f"{where}: {_key_str(key)} has NaN/inf in {rows.numel()} row(s), first at row "
                f"{rows[0].item()}. Clean or drop those rows before CCIL."
            )
    check_episode_boundaries(td, where)
    if labels:
        flagged = bad_rows[-1]
        rows = flagged.nonzero().squeeze(-1)
        raise TransitionError(
            f"{where}: {rows.numel()} row(s) are CCIL labels ('{CORRECTIVE_KEY}' is True, first at row "
            f"{rows[0].item()}), written by CCILAugment.write_labels: a dynamics model fitted on them learns its "
            f"own predictions, and labels made from them are labels of labels. Fit and label the expert buffer "
            f"the labels came from, or keep only this buffer's expert rows with "
            f"aug.set_keys(exclude='{CORRECTIVE_KEY}') (TransitionKeys(exclude='{CORRECTIVE_KEY}'))."
        )
    return td


def _crossing(td: TensorDictBase) -> torch.Tensor:
    now, nxt = td.get(STEP_COUNT_KEY), td.get(NEXT_STEP_COUNT_KEY)
    return (nxt != now + 1).reshape(nxt.shape[0], -1).any(-1)


def check_done_rows(td: TensorDictBase, where: str = "data", keys: TransitionKeys = DEFAULT_KEYS) -> None:
    """Raise where an episode's last transition ends in the next episode's first state.

    Rows in storage order (a buffer's chunk, not a random sample). A transition that ends an episode
    (``keys.done``) whose next observation *is* the following row's observation, with a step larger than
    every within-episode step of the chunk, was built by shifting the observations across the episode
    end (``next_obs = obs[1:]`` over concatenated episodes): its target is a reset, not a motion, and a
    dynamics model fitted on it learns to teleport. A continuing task recorded with periodic truncation
    flags (the next row is the same run, a normal step away) passes: its step is an ordinary one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs = torch.tensor([[0.], [1.], [2.], [9.], [10.]])  # two episodes: 0 1 2 | 9 10
        >>> nxt = torch.tensor([[1.], [2.], [9.], [10.], [11.]])  # row 2 "moves" 2 -> 9: the next reset
        >>> done = torch.tensor([[False], [False], [True], [False], [True]])
        >>> td = TensorDict(observation=obs, next=TensorDict(observation=nxt, done=done, batch_size=[5]),
        ...                 batch_size=[5])
        >>> check_done_rows(td)
        Traceback (most recent call last):
        ...
        torchrl_ccil.data.transitions.TransitionError: data: 1 transition(s) that end an episode ...
    """
    n = td.batch_size[0]
    present = set(td.keys(include_nested=True, leaves_only=True))
    if n < 3 or keys.done not in present or keys.next_observation not in present:
        return
    done = td.get(keys.done).reshape(n, -1).any(-1)
    obs, nxt = td.get(keys.observation), td.get(keys.next_observation)
    step = (nxt - obs).reshape(n, -1).norm(dim=-1)
    inside = step[~done]
    if inside.numel() == 0:
        return
    ends_in_next_row = done[:-1] & (nxt[:-1] == obs[1:]).reshape(n - 1, -1).all(-1)
    jump = ends_in_next_row & (step[:-1] > inside.max())
    if bool(jump.any()):  # one host sync per chunk
        rows = jump.nonzero().squeeze(-1)
        raise TransitionError(
            f"{where}: {rows.numel()} transition(s) that end an episode ({_key_str(keys.done)}, first at row "
            f"{rows[0].item()}) have as next observation the following row's observation, a step of "
            f"{step[rows[0]].item():.4g} against at most {inside.max().item():.4g} within episodes: the "
            f"observations were shifted across the episode end, so the target is the next episode's first "
            f"state. Take each episode's last next observation from its own final step (or drop that row), e.g. "
            f"with torchrl_ccil.data.transitions_from_flat(observations, actions, episode_ids)."
        )


def check_episode_boundaries(td: TensorDictBase, where: str = "data") -> None:
    """Raise if a row's next step counter does not follow its own (it crosses an episode end).

    Checked where both ``step_count`` and ``("next", "step_count")`` exist (TorchRL's
    ``StepCounter`` rollouts and this package's builders write both).
    """
    present = set(td.keys(include_nested=True, leaves_only=True))
    if STEP_COUNT_KEY in present and NEXT_STEP_COUNT_KEY in present:
        crossing = _crossing(td)
        if crossing.any():
            row = crossing.nonzero()[0].item()
            raise TransitionError(
                f"{where}: {int(crossing.sum())} transition(s) cross an episode end (('next', "
                f"'step_count') != 'step_count' + 1, first at row {row}): their next observation "
                f"belongs to another episode. Build transitions within episodes only."
            )


def has_next_state(td: TensorDictBase, keys: TransitionKeys = DEFAULT_KEYS) -> torch.Tensor:
    """Bool mask of rows with a real next state.

    D4RL-style data zeroes ``("next", "observation")`` on ``("next", "done")`` rows; such a
    row has no real next state.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.ones(2, 2), action=torch.zeros(2, 1),
        ...     next=TensorDict(observation=torch.tensor([[1., 2.], [0., 0.]]),
        ...                     done=torch.tensor([[False], [True]]), batch_size=[2]), batch_size=[2])
        >>> has_next_state(td).tolist()
        [True, False]
    """
    n = td.batch_size[0]
    present = set(td.keys(include_nested=True, leaves_only=True))
    if keys.done not in present or keys.next_observation not in present:
        return torch.ones(n, dtype=torch.bool, device=td.device)
    done = td.get(keys.done).reshape(n, -1).any(-1)
    zeroed = (td.get(keys.next_observation) == 0).all(-1)
    return ~(done & zeroed)


def excluded_rows(td: TensorDictBase, keys: TransitionKeys = DEFAULT_KEYS) -> torch.Tensor:
    """Bool mask of the rows ``keys.exclude`` marks (all False when it is not set).

    Raises :class:`TransitionError` when the key is set but missing, not bool, or not one
    flag per row.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.ones(3, 2), is_init=torch.tensor([[True], [False], [False]]),
        ...                 batch_size=[3])
        >>> excluded_rows(td, TransitionKeys(exclude="is_init")).tolist()
        [True, False, False]
    """
    n = td.batch_size[0]
    if keys.exclude is None:
        return torch.zeros(n, dtype=torch.bool, device=td.device)
    name = _key_str(keys.exclude)
    if keys.exclude not in td.keys(include_nested=True, leaves_only=True):
        raise TransitionError(
            f"the exclude key {name} is not in the data (keys: {sorted(map(_key_str, td.keys(True, True)))}): "
            f"store the flag with the transitions, or leave exclude unset."
        )
    flag = td.get(keys.exclude)
    if flag.dtype != torch.bool:
        raise TransitionError(f"the exclude key {name} must be bool (True: leave the row out), got {flag.dtype}.")
    if flag.numel() != n:
        raise TransitionError(
            f"the exclude key {name} must hold one flag per row ({n}), got shape {tuple(flag.shape)}."
        )
    return flag.reshape(n)


def usable_rows(td: TensorDictBase, keys: TransitionKeys = DEFAULT_KEYS) -> torch.Tensor:
    """Bool mask of rows usable as dynamics targets and label sources.

    A row is usable when it has a real next state (:func:`has_next_state`) and is not
    marked by ``keys.exclude`` (:func:`excluded_rows`). Unusable rows are still data: the
    expert rows written beside labels keep the excluded ones.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.ones(3, 2), is_init=torch.tensor([[True], [False], [False]]),
        ...     next=TensorDict(observation=torch.tensor([[1., 2.], [1., 2.], [0., 0.]]),
        ...                     done=torch.tensor([[False], [False], [True]]), batch_size=[3]), batch_size=[3])
        >>> usable_rows(td).tolist(), usable_rows(td, TransitionKeys(exclude="is_init")).tolist()
        ([True, True, False], [False, True, False])
    """
    return has_next_state(td, keys) & ~excluded_rows(td, keys)


def storage_of(rb) -> object:
    """The storage behind ``rb``: a TorchRL replay buffer's, a TorchRL storage itself, or a TensorDict of
    transitions (itself). Anything else gets a clear error before any work: the one check every entry point that
    reads transitions (``CCILAugment.fit``/``generate``/``write_labels``, ``fit_dynamics``, ``measure_dynamics``,
    ``select_dynamics``, ``write_labels_distributed``) runs first.

    Examples:
        >>> try:
        ...     storage_of("demos.pkl")
        ... except Exception as e:
        ...     print(str(e)[:69])
        expected a TorchRL ReplayBuffer, Storage or TensorDict of transitions
    """
    if isinstance(rb, (TensorDictBase, Storage)):
        return rb
    if isinstance(rb, ReplayBuffer):
        return rb.storage
    if isinstance(rb, (str, bytes)) or hasattr(rb, "__fspath__"):
        hint = (" To read a file of demonstrations, load it first: torchrl_ccil.data.load_pickle_trajectories(path, "
                "allow_pickle=True), then torchrl_ccil.data.make_replay_buffer(td).")
    elif isinstance(rb, dict) or hasattr(rb, "__array__"):
        hint = (" Wrap arrays in a TensorDict: TensorDict(observation=obs, action=act, next=TensorDict("
                "observation=next_obs, batch_size=[N]), batch_size=[N]) (torch.as_tensor for NumPy arrays).")
    else:
        hint = ""
    raise OptionTypeError(
        f"expected a TorchRL ReplayBuffer, Storage or TensorDict of transitions, got {type(rb).__name__}.{hint}"
    )


def storage_layout(storage) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(filled storage dims, each row's own batch dims)`` of a non-empty storage.

    ``LazyTensorStorage(100, ndim=2)`` holding 20 transitions as ``[2, 10]``: ``((2, 10), ())``;
    ``LazyTensorStorage(20)`` extended with ``[10, 2]`` rows: ``((10,), (2,))``.
    """
    storage = storage_of(storage)
    shape = tuple(getattr(storage, "shape", (len(storage),)))
    inner = getattr(storage, "_storage", None)
    extra = tuple(inner.batch_size[len(shape):]) if isinstance(inner, TensorDictBase) else ()
    return shape, extra


def num_transitions(storage) -> int:
    """How many transitions a storage holds, whatever its layout (see the module doc)."""
    storage = storage_of(storage)
    if len(storage) == 0:
        return 0
    shape, extra = storage_layout(storage)
    return math.prod(shape) * math.prod(extra)


def read_transitions(storage, index: torch.Tensor) -> TensorDictBase:
    """The transitions at flat ``index`` (see the module doc) as a TensorDict ``[len(index)]``."""
    storage = storage_of(storage)
    shape, extra = storage_layout(storage)
    index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
    if len(shape) == 1 and not extra:
        td = storage[index]
    else:
        parts = torch.unravel_index(index, shape + extra)
        lead = parts[: len(shape)]
        td = storage[lead[0]] if len(shape) == 1 else storage[tuple(lead)]
        if extra:
            td = td[(torch.arange(index.numel()), *parts[len(shape):])]
    return td.reshape(-1) if td.batch_dims != 1 else td


def iter_storage_chunks(
    rb, chunk_size: int, *, start: int = 0, stop: int | None = None
) -> Iterator[tuple[int, TensorDictBase]]:
    """Yield ``(offset, transitions)`` chunks of the *raw* storage (transforms are skipped).

    ``offset`` is the flat index (see the module doc) of the chunk's first transition, for
    every storage layout; ``start``/``stop`` are flat indices too. Memory stays bounded by
    about ``chunk_size`` transitions, so this works on memmap storages larger than RAM.
    Each chunk is a copy, so callers may edit it.
    """
    storage = storage_of(rb)
    if len(storage) == 0:
        raise TransitionError(
            "the replay buffer is empty: extend it with expert transitions before CCIL."
        )
    if chunk_size <= 0:
        raise OptionError(f"chunk_size must be positive, got {chunk_size}.")
    shape, extra = storage_layout(storage)
    n = math.prod(shape) * math.prod(extra)
    stop = n if stop is None else min(stop, n)
    if len(shape) == 1 and not extra:  # one transition per storage row: plain slices
        for lo in range(start, stop, chunk_size):
            yield lo, storage[lo : min(lo + chunk_size, stop)].clone()
        return
    for lo in range(start, stop, chunk_size):  # any other layout: gather by flat index
        hi = min(lo + chunk_size, stop)
        yield lo, read_transitions(storage, torch.arange(lo, hi)).clone()
