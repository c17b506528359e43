"""MuJoCo locomotion and MetaWorld manipulation tasks as TorchRL envs (through Gymnasium).

Locomotion: ``hopper`` / ``walker2d`` use Gymnasium ``-v4``, the closest to the mujoco-py
``-v3`` simulator D4RL recorded the paper's subsets with; ``halfcheetah`` / ``ant`` use
``-v5``, whose experts this project trains itself. Ant drops the contact forces from its
observation (27 dims): in D4RL's mujoco 2.x data those 84 entries were all zero, and they
only add noise to a dynamics model.

MetaWorld v3 (``gym.make("Meta-World/MT1", env_name=...)``): the goal position is
observable, as in the authors' code (``_partially_observable = False``, MT1's tasks set it
on reset; we rebuild the stale observation space so TorchRL's spec matches), episodes
never stop on success (500 steps, like the authors), and ``info["success"]`` is read into
``("next", "success")``. Goals and initial object positions are drawn from MT1's 50 tasks
per seed on every reset.

>>> env = make_gym_task("coffee-pull", seed=0)
>>> env.rollout(3)["next", "success"].shape
torch.Size([3])
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torchrl.data import Categorical
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, SerialEnv, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

__all__ = ["LOCOMOTION", "METAWORLD", "make_gym_task"]

# task -> (gymnasium id, gym.make kwargs)
LOCOMOTION: dict[str, tuple[str, dict]] = {
    "hopper": ("Hopper-v4", {}),
    "walker2d": ("Walker2d-v4", {}),
    "halfcheetah": ("HalfCheetah-v5", {}),
    "ant": ("Ant-v5", {"include_cfrc_ext_in_observation": False}),
}
METAWORLD: tuple[str, ...] = (
    "coffee-pull", "button-press-topdown", "coffee-push", "drawer-close",  # the paper's Table 1
    "drawer-open", "window-close", "push", "soccer",  # the other tasks it names
)


def _import_gym():
    try:
        import gymnasium as gym
    except ImportError as e:  # optional extra
        raise ImportError("MuJoCo and MetaWorld tasks need gymnasium: pip install 'torchrl_ccil[envs]'.") from e
    return gym


def _make_gymnasium(task: str, seed: int | None):
    gym = _import_gym()
    warnings.filterwarnings("ignore", message=".*is out of date.*")  # -v4 on purpose (see module doc)
    if task in LOCOMOTION:
        env_id, kwargs = LOCOMOTION[task]
        return gym.make(env_id, **kwargs)
    try:
        import metaworld  # noqa: F401  (registers Meta-World/MT1)
    except ImportError as e:
        raise ImportError(
            "MetaWorld tasks need metaworld==3.1.1 with mujoco==3.3.0: pip install 'torchrl_ccil[envs]'."
        ) from e
    env = gym.make(
        "Meta-World/MT1", env_name=f"{task}-v3", seed=seed, terminate_on_success=False, disable_env_checker=True
    )
    env.reset(seed=seed)  # sets an MT1 task, which makes the goal observable
    inner = env.unwrapped
    inner.__dict__.pop("sawyer_observation_space", None)  # cached while partially observable
    inner.observation_space = inner.sawyer_observation_space

    class SuccessAsArray(gym.Wrapper):  # defined here: gymnasium is an optional import
        """MetaWorld reports ``info["success"]`` as a Python float; TorchRL's info reader wants an array."""

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            info["success"] = np.asarray(info.get("success", 0.0) >= 1.0)
            return obs, reward, terminated, truncated, info

    return SuccessAsArray(env)


def _make_single(task: str, seed: int | None, device) -> EnvBase:
    env = GymWrapper(_make_gymnasium(task, seed), device=device)
    if task in METAWORLD:
        env.set_info_dict_reader(default_info_dict_reader(["success"], spec={"success": Categorical(2, (), dtype=torch.bool)}))
    if seed is not None:
        env.set_seed(seed)
    return TransformedEnv(env, DoubleToFloat())


def make_gym_task(task: str, batch_size=(), device: str | torch.device = "cpu", seed: int | None = None) -> EnvBase:
    """One MuJoCo/MetaWorld task as a TorchRL env (float32 observations and rewards).

    ``batch_size=[n]`` steps ``n`` copies in a ``SerialEnv`` (MuJoCo steps are cheap and
    2 cores leave little to parallelize), seeded ``seed, seed + 1, ...``.
    """
    if task not in LOCOMOTION and task not in METAWORLD:
        raise ValueError(f"{task!r} is neither a locomotion task {sorted(LOCOMOTION)} nor a MetaWorld task {list(METAWORLD)}.")
    batch_size = tuple(torch.Size(batch_size))
    if len(batch_size) > 1:
        raise ValueError(f"gym tasks support a 1-dim batch at most, got batch_size={batch_size}.")
    if not batch_size:
        return _make_single(task, seed, device)
    n = batch_size[0]
    base = None if seed is None else int(seed)
    fns = [
        (lambda k=k: _make_single(task, None if base is None else base + k, device)) for k in range(n)
    ]
    return SerialEnv(n, fns, device=device)
