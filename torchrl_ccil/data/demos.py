"""Expert demonstrations by task name: collected with TorchRL's ``Collector``, cached as memmap."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import ImmutableDatasetWriter, RandomSampler, TensorDictReplayBuffer, TensorStorage
from tqdm.auto import tqdm

from ..validation import OptionError
from .external import EXTERNAL_SOURCES, load_external_dataset
from .trajectories import load_pickle_trajectories
from .transitions import check_episode_boundaries

__all__ = ["REFERENCE_SUBSETS", "default_cache_dir", "load_demos", "reference_data_dir"]

CACHE_VERSION = "v2"  # bump when the collection procedure changes (v2: seeded MetaWorld resets)


def default_cache_dir() -> Path:
    """``$TORCHRL_CCIL_CACHE`` or ``~/.cache/torchrl_ccil``."""
    return Path(os.environ.get("TORCHRL_CCIL_CACHE", Path.home() / ".cache" / "torchrl_ccil"))


def _collect_batched(task: str, num_trajectories: int, seed: int, device) -> TensorDict:
    """Fixed-length episodes of a batched torch env: one Collector batch of [n, T]."""
    from ..envs import make_env, task_spec
    from ..experts import make_expert

    spec = task_spec(task)
    frames = num_trajectories * spec.max_steps
    collector = Collector(
        lambda: make_env(task, batch_size=[num_trajectories], seed=seed, device=device, **spec.demo_options),
        policy=make_expert(task),
        frames_per_batch=frames,
        total_frames=frames,
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    batch = batch.to("cpu")
    td = batch.reshape(-1)
    td.set("episode", batch.get(("collector", "traj_ids")).reshape(-1).to(torch.int64))
    return td


def _collect_sequential(task: str, num_trajectories: int, seed: int, device, progress: bool) -> TensorDict:
    """Episodes of a single (Gymnasium) env, which may end early: collect until n have ended."""
    from ..envs import make_env, task_spec
    from ..experts import make_expert

    spec = task_spec(task)
    collector = Collector(
        lambda: make_env(task, seed=seed, device=device, **spec.demo_options),
        policy=make_expert(task),
        frames_per_batch=spec.max_steps,
        total_frames=-1,
    )
    parts, ended = [], 0
    bar = tqdm(total=num_trajectories, desc=f"demos {task}", unit="traj", disable=not progress)
    try:
        for batch in collector:
            parts.append(batch.to("cpu"))
            n_done = int(batch.get(("next", "done")).sum())
            bar.update(min(n_done, num_trajectories - ended))
            ended += n_done
            if ended >= num_trajectories:
                break
    finally:
        collector.shutdown()
        bar.close()
    td = torch.cat(parts, 0)
    traj = td.get(("collector", "traj_ids")).reshape(-1)
    finished = traj[td.get(("next", "done")).reshape(-1)].unique(sorted=True)[:num_trajectories]
    td = td[torch.isin(traj, finished)]
    # episodes numbered 0..n-1 in collection order
    td.set("episode", torch.searchsorted(finished, td.get(("collector", "traj_ids")).reshape(-1)).to(torch.int64))
    return td


def reference_data_dir() -> Path:
    """Where the paper's D4RL subsets live: ``$TORCHRL_CCIL_REFERENCE_DATA`` or ``../shared/data/ccil-reference``."""
    env = os.environ.get("TORCHRL_CCIL_REFERENCE_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ccil-reference"


REFERENCE_SUBSETS = {"hopper": "hopper-expert-v2_25.pkl", "walker2d": "walker2d-expert-v2_20.pkl", "f1tenth": "f1.pkl"}
AUTO_REFERENCE = ("hopper", "walker2d")  # tasks whose demonstrations are the reference data by default


def _reference_path(task: str) -> Path:
    if task == "f1tenth":  # the authors' single racing demonstration lives with the track
        from ..envs.f1tenth import f1tenth_data_dir

        return f1tenth_data_dir() / REFERENCE_SUBSETS[task]
    return reference_data_dir() / REFERENCE_SUBSETS[task]


def _load_reference(task: str, num_trajectories: int, allow_pickle: bool) -> TensorDict:
    path = _reference_path(task)
    if not path.exists():
        raise FileNotFoundError(
            f"the paper's {task} subset {path.name} is not in {path.parent}: put the shared data there or set "
            f"$TORCHRL_CCIL_REFERENCE_DATA, or pass source='expert' to collect with make_expert('{task}')."
        )
    if not allow_pickle:
        raise OptionError(
            f"load_demos({task!r}) reads {path}, a pickle, which can run code when loaded. Pass "
            f"allow_pickle=True if you trust it (the converted cache is memmap and needs no opt-in afterwards)."
        )
    td = load_pickle_trajectories(path, allow_pickle=True)
    available = int(td.get("episode").max()) + 1
    if num_trajectories > available:
        raise OptionError(f"the {task} subset holds {available} trajectories, {num_trajectories} requested.")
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

    Where the data comes from (``source="auto"``):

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
    ``cache_dir/<task>-n<N>-seed<S>-<source>-<version>`` (a folder is complete or absent); a
    second call maps the cache and is instant. The buffer is read-only
    (``ImmutableDatasetWriter``), like TorchRL's datasets.

    Args:
        task: a task name (see :data:`torchrl_ccil.envs.TASKS`) or ``"d4rl:<id>"`` /
            ``"minari:<id>"``.
        num_trajectories: default: the paper's Table 4 count (e.g. 50 for ``pendulum``,
            500 for ``pendulum-wall``, 25 for ``hopper``); all episodes for d4rl/minari.
        seed: seeds the collection env (resets, MetaWorld goals).
        source: ``"auto"``, ``"expert"`` or ``"reference"`` (hopper/walker2d subsets).
        allow_pickle: explicit opt-in for reading the reference pickles.
        download: for d4rl/minari: allow TorchRL to download (else its local copy only).

    Example:
        >>> import tempfile
        >>> rb = load_demos("pendulum", num_trajectories=2, cache_dir=tempfile.mkdtemp())
        >>> len(rb), int(rb.storage[:]["episode"].unique().numel())
        (1000, 2)
    """
    external = task.partition(":")[0] in EXTERNAL_SOURCES and ":" in task
    if external:
        n, src, batched = num_trajectories, "external", False
        name = task.replace(":", "-").replace("/", "_")
    else:
        from ..envs import task_spec

        spec = task_spec(task)
        n = num_trajectories or spec.num_trajectories
        if source not in ("auto", "expert", "reference"):
            raise OptionError(f"source must be 'auto', 'expert' or 'reference', got {source!r}.")
        if source == "reference" and task not in REFERENCE_SUBSETS:
            raise OptionError(f"only {sorted(REFERENCE_SUBSETS)} have reference subsets, not {task!r}.")
        src = "reference" if (source == "reference" or (source == "auto" and task in AUTO_REFERENCE)) else "expert"
        # batched envs with fixed-length episodes: one Collector batch holds them all
        batched = task in ("pendulum", "pendulum-wall", "f1tenth") or task.startswith("drone-")
        name = task
    if n is not None and n < 1:
        raise OptionError(f"num_trajectories must be >= 1, got {n}.")
    # the pendulum caches keep their v1 names (results/pendulum.md was produced with them)
    suffix = "" if task in ("pendulum", "pendulum-wall") else f"-{src}"
    path = Path(cache_dir or default_cache_dir()) / f"{name}-n{n or 'all'}-seed{seed}{suffix}-{CACHE_VERSION}"
    if refresh and path.exists():
        shutil.rmtree(path)
    if (path / "meta.json").exists():
        td = TensorDict.load_memmap(path)
    else:
        if external:
            data = load_external_dataset(task, root=None if cache_dir is None else Path(cache_dir) / "torchrl",
                                         download=download)
            if n is not None:
                data = data[torch.isin(data.get("episode"), data.get("episode").unique(sorted=True)[:n])]
        elif src == "reference":
            data = _load_reference(task, n, allow_pickle)
        elif batched:
            data = _collect_batched(task, n, seed, device)
            if task == "f1tenth":  # the expert reads the true state; keep only what the policy sees
                data = data.exclude("state", ("next", "state"))
        else:
            data = _collect_sequential(task, n, seed, device, progress)
        check_episode_boundaries(data, f"{task} demonstrations")
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        data.memmap(tmp)
        tmp.rename(path)  # a cache folder is complete or absent, never half-written
        td = TensorDict.load_memmap(path)
    return TensorDictReplayBuffer(
        storage=TensorStorage(td), writer=ImmutableDatasetWriter(), sampler=RandomSampler(), batch_size=batch_size
    )
