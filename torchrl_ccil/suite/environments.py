"""``make_env``: any task of the suite as a TorchRL env, batched, with an optional disturbance.

>>> from torchrl_ccil.suite import make_env
>>> env = make_env("pendulum-wall", batch_size=[4], obs_noise=0.01, act_noise=0.01)
>>> env.rollout(10)["next", "observation"].shape
torch.Size([4, 10, 3])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TransformedEnv

from ..validation import OptionError, OptionTypeError, check_int
from .envs.disturbance import Disturbance
from .registry import task_spec

__all__ = ["ENV_SEED_MAX", "make_env"]

ENV_SEED_MAX = (1 << 32) - 1  # the largest seed every simulator here takes (MetaWorld, dm-control: below 2**32)


def _check_batch_size(batch_size) -> torch.Size:
    if isinstance(batch_size, bool):
        raise OptionTypeError(f"batch_size must be () or a list of positive ints such as [100], got {batch_size!r}.")
    if isinstance(batch_size, int):
        batch_size = [batch_size]
    if isinstance(batch_size, (str, bytes)) or not hasattr(batch_size, "__iter__"):
        raise OptionTypeError(f"batch_size must be () or a list of positive ints such as [100], got {batch_size!r}.")
    return torch.Size([check_int("batch_size entry", b, minimum=1) for b in batch_size])


def make_env(
    task: str,
    *,
    batch_size=(),
    device: str | torch.device = "cpu",
    seed: int | None = None,
    obs_noise: float = 0.0,
    act_noise: float = 0.0,
    noise_mode: str = "mix",
    obs_noise_dims: Sequence[int] | torch.Tensor | None = None,
    max_steps: int | None = None,
    reuse: bool = False,
    **options,
) -> TransformedEnv:
    """Build a task by name as a TorchRL env (float32 observations, episodes of the task's length).

    Args:
        task: a name in :data:`~torchrl_ccil.suite.TASKS` (``pendulum``, ``pendulum-wall``, ``hopper``,
            ``walker2d``, ``halfcheetah``, ``ant``, the MetaWorld names such as ``coffee-pull``).
        batch_size: batch of independent episodes simulated together (batched envs only).
        seed: seeds the reset distribution and the disturbance noise (``0 .. 2**32 - 1``, for every task).
        obs_noise, act_noise, noise_mode: sensor/actuator disturbance of size ``n``
            (``"mix"``: ``(1 − n)·x + n·u``, the authors'; ``"gaussian"``: ``x + n·N(0, I)``).
        obs_noise_dims: the observation dims the sensor noise reaches (indices or a boolean
            mask; default all), see :class:`~torchrl_ccil.suite.envs.disturbance.Disturbance`.
        max_steps: episode length (default: the task's).
        reuse: keep expensive simulators (gymnasium/MetaWorld vector envs) of an earlier
            call with the same task and batch, reseeded by ``seed``. For sequential use
            only: envs built with ``reuse=True`` share simulators, never step two at once.
        **options: task-specific options (e.g. ``f1tenth``: ``fixed_reward``,
            ``full_scan``, ``lidar_noise``, ``start_noise``).
    """
    spec = task_spec(task)
    batch_size = _check_batch_size(batch_size)
    if seed is not None:  # one range for every task, so a seed good for one is good for all: MetaWorld and
        # dm-control take seeds below 2**32, Gymnasium none below 0
        seed = check_int("seed", seed, minimum=0, maximum=ENV_SEED_MAX)
    if spec.reusable:
        options["reuse"] = bool(reuse)
    try:
        base = spec.make_base(batch_size=batch_size, device=device, seed=seed, **options)
    except TypeError as e:
        if options and "unexpected keyword" in str(e):
            raise OptionError(f"task {task!r} does not take the option(s) {sorted(options)}: {e}") from e
        raise
    transforms = [StepCounter(max_steps or spec.max_steps), InitTracker(), RewardSum()]
    if obs_noise or act_noise or obs_noise_dims is not None:  # (dims without obs_noise: Disturbance says so)
        transforms.append(Disturbance(obs_noise, act_noise, mode=noise_mode, seed=seed, obs_dims=obs_noise_dims))
    if isinstance(base, TransformedEnv):  # e.g. a Gymnasium env already in DoubleToFloat: extend, don't nest
        for t in transforms:
            base.append_transform(t)
        return base
    return TransformedEnv(base, Compose(*transforms))
