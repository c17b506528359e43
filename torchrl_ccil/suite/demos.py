"""Expert demonstrations by task name: collected with TorchRL's ``Collector``, cached as memmap."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import ImmutableDatasetWriter, RandomSampler, TensorDictReplayBuffer, TensorStorage

from ..data.cache import default_cache_dir, memmap_cached
from ..data.datasets import open_dataset
from ..data.external import EXTERNAL_SOURCES
from ..data.trajectories import load_pickle_trajectories
from ..data.transitions import check_episode_boundaries
from ..validation import OptionError, check_bool, check_choice, check_int
from .environments import make_env
from .experts import expert_weights_path, make_expert
from .registry import TASKS, TaskSpec, task_spec
from .tasks import reference_data_dir

__all__ = ["CACHE_VERSION", "expert_fingerprint", "load_demos", "reference_data_dir", "reference_tasks"]

CACHE_VERSION = "v2"  # bump when the collection procedure changes (v2: seeded MetaWorld resets)


def expert_fingerprint(task: str) -> str:
    """Which expert collects ``task``'s demonstrations: a hash of its weights file, or ``"scripted"``.

    Part of the demonstration cache's name, so demonstrations collected with one expert are
    never served after its weights change (a retrained or reselected SAC expert, or one still in
    training whose weights ``recipes/train_expert.py`` writes in place): the new expert collects
    anew. Scripted experts (pendulum, MetaWorld, drone, racing) are code, covered by ``CACHE_VERSION``.

    Examples:
        >>> expert_fingerprint("pendulum")
        'scripted'
    """
    path = expert_weights_path(task)
    if not path.exists():
        return "scripted"
    return hashlib.sha1(path.read_bytes()).hexdigest()[:12]


def reference_tasks(*, by_default: bool = False) -> tuple[str, ...]:
    """Tasks with a published demonstration file (``by_default``: read unless ``source="expert"``).

    Examples:
        >>> reference_tasks(by_default=True)
        ('hopper', 'walker2d')
    """
    return tuple(n for n, s in TASKS.items() if s.reference is not None and (s.reference_by_default or not by_default))


def _collect_batched(spec: TaskSpec, num_trajectories: int, seed: int, device) -> TensorDict:
    """Fixed-length episodes of a batched torch env: one Collector batch of [n, T]."""
    from torchrl.collectors import Collector  # here: importing the suite does not pull collectors in

    frames = num_trajectories * spec.max_steps
    collector = Collector(
        lambda: make_env(spec.name, batch_size=[num_trajectories], seed=seed, device=device, **spec.demo_options),
        policy=make_expert(spec.name), frames_per_batch=frames, total_frames=frames,
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    batch = batch.to("cpu")
    td = batch.reshape(-1)
    td.set("episode", batch.get(("collector", "traj_ids")).reshape(-1).to(torch.int64))
    return td


def _collect_sequential(spec: TaskSpec, num_trajectories: int, seed: int, device) -> TensorDict:
    """Complete episodes of a single (Gymnasium) env, which may end early.

    ``Collector(trajs_per_batch=n, traj_format="cat")`` yields exactly ``n`` whole,
    done-terminated trajectories, contiguous; episodes are numbered 0..n-1 in collection order.
    """
    from torchrl.collectors import Collector

    collector = Collector(
        lambda: make_env(spec.name, seed=seed, device=device, **spec.demo_options),
        policy=make_expert(spec.name), frames_per_batch=spec.max_steps, total_frames=-1,
        trajs_per_batch=num_trajectories, traj_format="cat",
    )
    try:
        td = next(iter(collector)).to("cpu")
    finally:
        collector.shutdown()
    traj = td.get(("collector", "traj_ids")).reshape(-1)
    td.set("episode", torch.searchsorted(traj.unique(sorted=True), traj).to(torch.int64))
    return td


def _load_reference(spec: TaskSpec, num_trajectories: int, allow_pickle: bool) -> TensorDict:
    path = spec.reference()
    if not path.exists():
        raise FileNotFoundError(
            f"the published {spec.name} demonstrations {path.name} are not in {path.parent}: put the shared data "
            f"there or set $TORCHRL_CCIL_REFERENCE_DATA, or pass source='expert' to collect with "
            f"make_expert('{spec.name}')."
        )
    if not allow_pickle:
        raise OptionError(
            f"load_demos({spec.name!r}) reads {path}, a pickle, which can run code when loaded. Pass "
            f"allow_pickle=True if you trust it (the converted cache is memmap and needs no opt-in afterwards)."
        )
    td = load_pickle_trajectories(path, allow_pickle=True)
    available = int(td.get("episode").max()) + 1
    if num_trajectories > available:
        raise OptionError(f"the {spec.name} subset holds {available} trajectories, {num_trajectories} requested.")
    return td[td.get("episode") < num_trajectories]


def load_demos(
    task: str,
    num_trajectories: int | None = None,
    *,
    seed: int = 0,
    source: str = "auto",
    allow_pickle: bool = False,
    cache_dir: str | os.PathLike | None = None,
    refresh: bool = False,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    progress: bool = True,
    download: bool = True,
) -> TensorDictReplayBuffer:
    """Expert transitions of ``task`` in a TorchRL replay buffer (one transition per row).

    Where the data comes from (``source="auto"``), all read from the task's record:

    - ``hopper``, ``walker2d``: the paper's exact D4RL expert subsets (pickles in
      :func:`reference_data_dir`; reading them needs ``allow_pickle=True`` once).
      ``source="expert"`` collects with ``make_expert(task)`` instead.
    - ``f1tenth`` with ``source="reference"``: the authors' single demonstration
      ``f1.pkl`` (799 transitions); by default the project's expert regenerates one.
    - every other task: collected with the task's expert through
      ``torchrl.collectors.Collector``, deterministic under ``seed``.
    - ``"d4rl:<id>"`` / ``"minari:<id>"``: TorchRL's ``D4RLExperienceReplay`` /
      ``MinariExperienceReplay`` (internet on first use), converted by
      :func:`~torchrl_ccil.data.convert_offline_dataset` (D4RL's zeroed next
      observations dropped); ``num_trajectories`` keeps the first episodes.

    The result is cached as a memmap TensorDict under
    ``cache_dir/<task>-n<N>-seed<S>-<source>-<version>`` (a folder is complete or absent; for
    expert-collected data ``<source>`` names the expert: :func:`expert_fingerprint`, a hash of a
    neural expert's weights, so new weights never read old demonstrations); a second call maps
    the cache and is instant. The buffer is read-only
    (``ImmutableDatasetWriter``), like TorchRL's datasets.

    Args:
        task: a task name (see :data:`torchrl_ccil.suite.TASKS`) or ``"d4rl:<id>"`` /
            ``"minari:<id>"``.
        num_trajectories: default: the paper's Table 4 count (e.g. 50 for ``pendulum``,
            500 for ``pendulum-wall``, 25 for ``hopper``); all episodes for d4rl/minari.
        seed: seeds the collection env (resets, MetaWorld goals).
        source: ``"auto"``, ``"expert"`` or ``"reference"`` (the published demonstrations).
        allow_pickle: explicit opt-in for reading the reference pickles.
        download: for d4rl/minari: allow TorchRL to download (else its local copy only).
        progress: unused (kept for compatibility: a collection is one ``Collector`` batch).

    Examples:
        >>> import tempfile
        >>> rb = load_demos("pendulum", num_trajectories=2, cache_dir=tempfile.mkdtemp())
        >>> len(rb), int(rb.storage[:]["episode"].unique().numel())
        (1000, 2)
    """
    check_choice("source", source, ("auto", "expert", "reference"))
    check_bool("allow_pickle", allow_pickle)
    if num_trajectories is not None:
        check_int("num_trajectories", num_trajectories, minimum=1)
    external = isinstance(task, str) and ":" in task and task.partition(":")[0] in EXTERNAL_SOURCES
    if external:
        n, name = num_trajectories, task.replace(":", "-").replace("/", "_")
        root = None if cache_dir is None else Path(cache_dir) / "torchrl"

        def build() -> TensorDict:
            data = open_dataset(task, root=root, download=download)[0]  # Minari by Minari's reader
            if n is not None:
                data = data[torch.isin(data.get("episode"), data.get("episode").unique(sorted=True)[:n])]
            return data

        cache_name = f"{name}-n{n or 'all'}-seed{seed}-external-{CACHE_VERSION}"
    else:
        spec = task_spec(task)
        n = num_trajectories or spec.num_trajectories
        if source == "reference" and spec.reference is None:
            raise OptionError(f"only {sorted(reference_tasks())} have published demonstrations, not {task!r}.")
        use_reference = source == "reference" or (source == "auto" and spec.reference_by_default)

        def build() -> TensorDict:
            if spec.demos is not None:  # a user's dataset: its episodes, the first n
                data = spec.demos()
                return data[torch.isin(data.get("episode"), data.get("episode").unique(sorted=True)[:n])]
            if use_reference:
                data = _load_reference(spec, n, allow_pickle)
            elif spec.demo_collection == "batched":
                data = _collect_batched(spec, n, seed, device)
            else:
                data = _collect_sequential(spec, n, seed, device)
            return data.exclude(*spec.demo_exclude) if spec.demo_exclude else data

        origin = ("reference" if use_reference else f"dataset-{spec.demos_fingerprint}" if spec.demos is not None
                  else f"expert-{expert_fingerprint(task)}")
        cache_name = f"{task}-n{n}-seed{seed}-{origin}-{CACHE_VERSION}"

    def checked_build() -> TensorDict:
        data = build()
        check_episode_boundaries(data, f"{task} demonstrations")
        return data

    td = memmap_cached(Path(cache_dir or default_cache_dir()) / cache_name, checked_build, refresh=refresh)
    return TensorDictReplayBuffer(
        storage=TensorStorage(td), writer=ImmutableDatasetWriter(), sampler=RandomSampler(), batch_size=batch_size
    )
