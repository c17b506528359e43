"""DeepMind Control Suite tasks through TorchRL's ``DMControlEnv``, observations flattened to one key.

``dmc-cartpole-swingup``, ``dmc-reacher-easy``, ``dmc-finger-spin``, ``dmc-walker-walk``:
1000-step episodes, float32 observations concatenated in the suite's own key order
(``CatTensors``), actions in [-1, 1]. A batch is a ``SerialEnv`` of single envs, sub-env ``i``
seeded ``seed + i``.

The true step for label audits exists where the physics state can be set from the
observation: cartpole (``[x, cos θ, sin θ, ẋ, θ̇]`` gives qpos/qvel exactly), stepped batched
with ``mujoco.rollout`` on the task's own model. Reacher's target, finger's spinner contact
and walker's root position are not recoverable from the observation alone yet (see the
registry's reasons).

>>> env = make_dmc("dmc-cartpole-swingup", seed=0)
>>> env.rollout(3)["observation"].shape
torch.Size([3, 5])
"""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs import CatTensors, DoubleToFloat, EnvBase, SerialEnv, TransformedEnv

from ..validation import OptionError

__all__ = ["DMC_TASKS", "CartpoleGroundTruth", "make_dmc"]

DMC_TASKS: dict[str, tuple[str, str]] = {
    "dmc-cartpole-swingup": ("cartpole", "swingup"),
    "dmc-reacher-easy": ("reacher", "easy"),
    "dmc-finger-spin": ("finger", "spin"),
    "dmc-walker-walk": ("walker", "walk"),
}


def _import_dmc():
    try:
        import dm_control  # noqa: F401
        from torchrl.envs import DMControlEnv
    except ImportError as e:  # optional extra
        raise ImportError("DeepMind Control tasks need dm-control: pip install 'torchrl_ccil[envs]'.") from e
    return DMControlEnv


def _single(task: str, device="cpu") -> EnvBase:
    domain, name = DMC_TASKS[task]
    env = _import_dmc()(domain, name, device=device)
    keys = list(env.observation_spec.keys())  # the suite's order: what the ground truth writes too
    env = TransformedEnv(env, CatTensors(in_keys=keys, out_key="observation", del_keys=True))
    env.append_transform(DoubleToFloat())
    return env


def make_dmc(task: str, batch_size=(), device="cpu", seed: int | None = None) -> EnvBase:
    """One DMC task as a TorchRL env (``batch_size=[n]``: a ``SerialEnv`` of n envs)."""
    if task not in DMC_TASKS:
        raise OptionError(f"unknown DMC task {task!r}; DMC tasks: {sorted(DMC_TASKS)}.")
    batch_size = tuple(batch_size)
    if not batch_size:
        env = _single(task, device)
    else:
        if len(batch_size) != 1:
            raise OptionError(f"DMC tasks take batch_size=[n], got {list(batch_size)}.")
        env = SerialEnv(batch_size[0], lambda: _single(task, device))
    if seed is not None:
        env.set_seed(seed)
    return env


class CartpoleGroundTruth:
    """``(observation [N, 5], action [N, 1]) -> next observation [N, 5]`` in DMC cartpole's own model.

    ``[x, cos θ, sin θ, ẋ, θ̇]`` determines qpos ``(x, θ)`` and qvel; all rows run in one
    ``mujoco.rollout`` call (the control step is one physics step of 0.01 s).
    """

    def __init__(self, task: str = "dmc-cartpole-swingup") -> None:
        import mujoco
        from mujoco import rollout

        env = _single(task)
        physics = env.base_env._env.physics
        self.model = physics.model.ptr
        self.n_sub_steps = int(env.base_env._env._n_sub_steps)
        self._rollout = rollout.rollout
        self._data = mujoco.MjData(self.model)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._template = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self._data, self._template, spec)
        nq, nv = self.model.nq, self.model.nv
        self._qpos, self._qvel = slice(1, 1 + nq), slice(1 + nq, 1 + nq + nv)  # after `time`

    def __call__(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        obs = observation.detach().reshape(-1, 5).cpu().double().numpy()
        act = action.detach().reshape(obs.shape[0], -1).cpu().double().numpy()
        state = np.repeat(self._template[None], obs.shape[0], 0)
        state[:, self._qpos] = np.stack([obs[:, 0], np.arctan2(obs[:, 2], obs[:, 1])], -1)
        state[:, self._qvel] = obs[:, 3:5]
        control = np.repeat(act[:, None, :], self.n_sub_steps, 1)
        states, _ = self._rollout(self.model, self._data, state, control, nstep=self.n_sub_steps)
        last = states[:, -1]
        qpos, qvel = last[:, self._qpos], last[:, self._qvel]
        nxt = np.concatenate([qpos[:, :1], np.cos(qpos[:, 1:2]), np.sin(qpos[:, 1:2]), qvel], -1)
        return torch.from_numpy(nxt).to(observation.dtype).to(observation.device).reshape(observation.shape)
