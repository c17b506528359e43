"""Expert demonstrations by task name: collected with TorchRL's ``Collector``, cached as memmap."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import ImmutableDatasetWriter, RandomSampler, TensorDictReplayBuffer, TensorStorage

from .transitions import check_episode_boundaries

__all__ = ["default_cache_dir", "load_demos"]

CACHE_VERSION = "v1"  # bump when the collection procedure changes


def default_cache_dir() -> Path:
    """``$TORCHRL_CCIL_CACHE`` or ``~/.cache/torchrl_ccil``."""
    return Path(os.environ.get("TORCHRL_CCIL_CACHE", Path.home() / ".cache" / "torchrl_ccil"))


def _collect(task: str, num_trajectories: int, seed: int, device) -> TensorDict:
    from ..envs import make_env, task_spec
    from ..experts import make_expert

    spec = task_spec(task)
    # one batched env holds every episode: one Collector batch of [num_trajectories, T]
    frames = num_trajectories * spec.max_steps
    collector = Collector(
        lambda: make_env(task, batch_size=[num_trajectories], seed=seed, device=device),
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


def load_demos(
    task: str,
    num_trajectories: int | None = None,
    *,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
    refresh: bool = False,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
) -> TensorDictReplayBuffer:
    """Expert transitions of ``task`` in a TorchRL replay buffer (one transition per row).

    Collected once with the task's expert through ``torchrl.collectors.Collector``
    (deterministic under ``seed``), then cached as a memmap TensorDict under
    ``cache_dir/<task>-n<N>-seed<S>-v1``; a second call maps the cache and is instant.
    The buffer is read-only (``ImmutableDatasetWriter``), like TorchRL's datasets.

    Args:
        task: a task name (see :data:`torchrl_ccil.envs.TASKS`).
        num_trajectories: default: the paper's Table 4 count (50 for ``pendulum``, 500
            for ``pendulum-wall``).

    Example:
        >>> import tempfile
        >>> rb = load_demos("pendulum", num_trajectories=2, cache_dir=tempfile.mkdtemp())
        >>> len(rb), int(rb.storage[:]["episode"].unique().numel())
        (1000, 2)
    """
    from ..envs import task_spec

    spec = task_spec(task)
    n = num_trajectories or spec.num_trajectories
    if n < 1:
        raise ValueError(f"num_trajectories must be >= 1, got {n}.")
    path = Path(cache_dir or default_cache_dir()) / f"{task}-n{n}-seed{seed}-{CACHE_VERSION}"
    if refresh and path.exists():
        shutil.rmtree(path)
    if (path / "meta.json").exists():
        td = TensorDict.load_memmap(path)
    else:
        data = _collect(task, n, seed, device)
        check_episode_boundaries(data, f"{task} demonstrations")
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        data.memmap(tmp)
        tmp.rename(path)  # a cache folder is complete or absent, never half-written
        td = TensorDict.load_memmap(path)
    return TensorDictReplayBuffer(
        storage=TensorStorage(td), writer=ImmutableDatasetWriter(), sampler=RandomSampler(), batch_size=batch_size
    )
