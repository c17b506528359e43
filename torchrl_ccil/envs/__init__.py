"""The suite's simulators as TorchRL envs: pendulum, Gymnasium (MuJoCo, MetaWorld), drone, racing.

``make_env``, ``TASKS``, ``TaskSpec`` and ``task_spec`` live in :mod:`torchrl_ccil.suite`
(the task registry) and are re-exported here for compatibility.

>>> from torchrl_ccil.envs import make_env
>>> env = make_env("pendulum-wall", batch_size=[4], obs_noise=0.01, act_noise=0.01)
>>> env.rollout(10)["next", "observation"].shape
torch.Size([4, 10, 3])
"""

from __future__ import annotations

from . import pendulum
from .disturbance import DISTURBANCE_MODES, Disturbance
from .gym_tasks import LOCOMOTION, METAWORLD, make_gym_task
from .pendulum import PendulumEnv

__all__ = ["DISTURBANCE_MODES", "LOCOMOTION", "METAWORLD", "TASKS", "Disturbance", "PendulumEnv", "TaskSpec",
           "make_env", "make_gym_task", "pendulum", "task_spec"]

_FROM_SUITE = ("TASKS", "TaskSpec", "make_env", "task_spec")


def __getattr__(name: str):
    # lazy: the suite's registry imports these simulators, so importing it here would be a cycle
    if name in _FROM_SUITE:
        from .. import suite

        return getattr(suite, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register_gym() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is an optional extra
        return
    for env_id, wall in (("torchrl_ccil/Pendulum-v0", False), ("torchrl_ccil/PendulumWall-v0", True)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="torchrl_ccil.envs.pendulum:PendulumGymEnv", kwargs={"wall": wall})


_register_gym()
