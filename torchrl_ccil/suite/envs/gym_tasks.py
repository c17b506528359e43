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
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from ...validation import OptionError

__all__ = ["LOCOMOTION", "METAWORLD", "info_success", "make_gym_task", "make_gymnasium_env", "metaworld_success",
           "success_key"]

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


def metaworld_success(rollout) -> torch.Tensor:
    """MetaWorld's ``info["success"]`` at any step of the episode (the usual MetaWorld metric), ``[E]``."""
    return rollout.get(("next", "success")).reshape(*rollout.shape, -1).any(-1).any(-1)


def _import_gym():
    try:
        import gymnasium as gym
    except ImportError as e:  # optional extra
        raise ImportError("MuJoCo and MetaWorld tasks need gymnasium: pip install 'torchrl_ccil[envs]'.") from e
    return gym


def _make_gymnasium(task: str, seed: int | None):
    gym = _import_gym()
    try:  # before gym.make: its own hint installs an unpinned MuJoCo, which breaks MetaWorld
        import mujoco  # noqa: F401
    except ImportError as e:
        raise ImportError(
            f"the {task!r} task needs MuJoCo: pip install 'torchrl_ccil[envs]' ('torchrl_ccil[metaworld]' for "
            f"MetaWorld, which pins mujoco==3.3.0)."
        ) from e
    if task in LOCOMOTION:
        env_id, kwargs = LOCOMOTION[task]
        with warnings.catch_warnings():  # local, not a global filter: -v4 on purpose (see the module doc)
            warnings.filterwarnings("ignore", message=".*is out of date.*")
            return gym.make(env_id, **kwargs)
    try:
        import metaworld  # noqa: F401  (registers Meta-World/MT1)
    except ImportError as e:
        raise ImportError(
            "MetaWorld tasks need metaworld==3.1.1 with mujoco==3.3.0: pip install 'torchrl_ccil[metaworld]'."
        ) from e
    env = gym.make(
        "Meta-World/MT1", env_name=f"{task}-v3", seed=seed, terminate_on_success=False, disable_env_checker=True
    )
    env.reset(seed=seed)  # sets an MT1 task, which makes the goal observable
    inner = env.unwrapped
    inner.__dict__.pop("sawyer_observation_space", None)  # cached while partially observable
    inner.observation_space = inner.sawyer_observation_space

    class MetaWorldAdapter(gym.Wrapper):  # defined here: gymnasium is an optional import
        """Success as an array, and resets that depend on their seed alone.

        MetaWorld reports ``info["success"]`` as a Python float; TorchRL's info reader wants
        an array. MT1's task wrapper draws the next goal from the env's RNG *before*
        ``reset(seed=...)`` reseeds it, so without this a seeded reset's goal depended on
        the episodes run before (measured: a reused env gave other returns for the same seed).
        """

        def reset(self, *, seed=None, options=None):
            if seed is not None:
                self.np_random, _ = gym.utils.seeding.np_random(int(seed))
            return self.env.reset(seed=seed, options=options)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            info["success"] = np.asarray(info.get("success", 0.0) >= 1.0)
            return obs, reward, terminated, truncated, info

    return MetaWorldAdapter(env)


def _make_single(task: str, seed: int | None, device) -> EnvBase:
    env = GymWrapper(_make_gymnasium(task, seed), device=device)
    if task in METAWORLD:
        success_spec = {"success": Categorical(2, (), dtype=torch.bool)}
        env.set_info_dict_reader(default_info_dict_reader(["success"], spec=success_spec))
    if seed is not None:
        env.set_seed(seed)
    return TransformedEnv(env, DoubleToFloat())


# gymnasium vector envs kept for reuse (``make_gym_task(..., reuse=True)``): building 100
# MetaWorld envs takes ~70 s (each MT1 env samples its 50 tasks by resetting 51 times),
# far longer than a 100-episode evaluation, so sequential evaluations share them.
_VECTOR_ENVS: dict[tuple, object] = {}


def _make_vector(task: str, n: int, seed: int | None, reuse: bool):
    gym = _import_gym()
    # MetaWorld's MT1 seed picks each sub-env's 50 goals; with reuse it is fixed (sub-env k: k)
    # so one set of envs serves every evaluation seed, which reseeds the resets
    first = 0 if reuse or seed is None else int(seed)
    key = (task, n)
    if reuse and key in _VECTOR_ENVS:
        return _VECTOR_ENVS[key]
    venv = gym.vector.SyncVectorEnv(
        [(lambda k=k: _make_gymnasium(task, first + k)) for k in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,  # TorchRL resets finished sub-envs itself
    )
    if reuse:
        _VECTOR_ENVS[key] = venv
    return venv


def make_gym_task(
    task: str, batch_size=(), device: str | torch.device = "cpu", seed: int | None = None, reuse: bool = False
) -> EnvBase:
    """One MuJoCo/MetaWorld task as a TorchRL env (float32 observations and rewards).

    ``batch_size=[n]`` steps ``n`` copies in one ``gymnasium.vector.SyncVectorEnv`` behind
    TorchRL's ``GymWrapper`` (one process: within 10 % of the raw MuJoCo step rate, where a
    ``SerialEnv`` of ``n`` TorchRL envs pays TorchRL's per-env overhead ``n`` times; see
    ``benchmarks/env_speed.py``); sub-env ``k`` resets from seed ``seed + k``.

    ``reuse=True`` keeps the gymnasium envs of a ``(task, n)`` pair for the next call
    (reseeded by ``seed``): for sequential evaluations only — two TorchRL envs built this
    way share their simulators, so never step them at the same time.
    """
    if task not in LOCOMOTION and task not in METAWORLD:
        raise OptionError(
            f"{task!r} is neither a locomotion task {sorted(LOCOMOTION)} nor a MetaWorld task {list(METAWORLD)}."
        )
    batch_size = tuple(torch.Size(batch_size))
    if len(batch_size) > 1:
        raise OptionError(f"gym tasks support a 1-dim batch at most, got batch_size={batch_size}.")
    if not batch_size:
        return _make_single(task, seed, device)
    n = batch_size[0]
    env = GymWrapper(_make_vector(task, n, seed, reuse), device=device)
    if task in METAWORLD:
        env.set_info_dict_reader(
            default_info_dict_reader(["success"], spec={"success": Categorical(2, (n,), dtype=torch.bool)})
        )
    if seed is not None:
        env.set_seed(int(seed))
    return TransformedEnv(env, DoubleToFloat())


# ------------------------------------------------------------------------------ any Gymnasium env (a user's)
def success_key(env_id: str) -> str | None:
    """The info key through which ``env_id`` reports success (``"success"`` or ``"is_success"``), else ``None``.

    Read from one step of a throwaway env (Gymnasium envs announce their info keys only when they step).
    """
    env = _import_gym().make(env_id)
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
    finally:
        env.close()
    return next((k for k in ("success", "is_success") if k in info), None)


def info_success(key: str):
    """``rollout [E, T] -> bool [E]``: the env's ``info[key]`` at any step of the episode."""

    def success(rollout) -> torch.Tensor:
        return rollout.get(("next", key)).reshape(*rollout.shape, -1).bool().any(-1).any(-1)

    return success


def make_gymnasium_env(
    env_id: str, batch_size=(), device: str | torch.device = "cpu", seed: int | None = None, reuse: bool = False,
    success: str | None = None,
) -> EnvBase:
    """Any registered Gymnasium env as a TorchRL env, batched as :func:`make_gym_task` (one ``SyncVectorEnv``
    behind ``GymWrapper``), float32; ``success`` names an info key read into ``("next", success)``."""
    gym = _import_gym()
    batch_size = tuple(torch.Size(batch_size))
    if len(batch_size) > 1:
        raise OptionError(f"Gymnasium envs support a 1-dim batch at most, got batch_size={batch_size}.")
    n = batch_size[0] if batch_size else None
    if n is None:
        env = GymWrapper(gym.make(env_id), device=device)
    else:
        key = (f"gym:{env_id}", n)
        venv = _VECTOR_ENVS.get(key) if reuse else None
        if venv is None:
            venv = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)],
                                            autoreset_mode=gym.vector.AutoresetMode.DISABLED)
            if reuse:
                _VECTOR_ENVS[key] = venv
        env = GymWrapper(venv, device=device)
    if success is not None:
        shape = () if n is None else (n,)
        env.set_info_dict_reader(default_info_dict_reader([success], spec={success: Categorical(2, shape,
                                                                                                 dtype=torch.bool)}))
    if seed is not None:
        env.set_seed(int(seed))
    return TransformedEnv(env, DoubleToFloat())
