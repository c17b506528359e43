"""The suite's simulators as TorchRL envs: pendulum, Gymnasium (MuJoCo, MetaWorld), drone, racing.

Every task is built by :func:`torchrl_ccil.suite.make_env` from the registry's record.

>>> from torchrl_ccil.suite import make_env
>>> env = make_env("pendulum-wall", batch_size=[4], obs_noise=0.01, act_noise=0.01)
>>> env.rollout(10)["next", "observation"].shape
torch.Size([4, 10, 3])
"""

from __future__ import annotations

from . import pendulum
from .disturbance import DISTURBANCE_MODES, Disturbance
from .gym_tasks import LOCOMOTION, METAWORLD, make_gym_task
from .pendulum import PendulumEnv

__all__ = ["DISTURBANCE_MODES", "LOCOMOTION", "METAWORLD", "Disturbance", "PendulumEnv", "make_gym_task", "pendulum"]


def _register_gym() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is an optional extra
        return
    for env_id, wall in (("torchrl_ccil/Pendulum-v0", False), ("torchrl_ccil/PendulumWall-v0", True)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="torchrl_ccil.suite.envs.pendulum:PendulumGymEnv", kwargs={"wall": wall})


_register_gym()
