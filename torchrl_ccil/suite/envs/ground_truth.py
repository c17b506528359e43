"""The true one-step function of a MuJoCo locomotion task, set from an observation.

A label audit executes each label's action from the label's state in the real simulator
(the paper's Q1). For Hopper, Walker2d, HalfCheetah and Ant the observation is the
simulator's state less the unobserved x (and y) position, which no force depends on, so
``qpos = [0, (0,) obs[:k]]``, ``qvel = obs[k:]`` reproduces the step exactly. The batch
steps in one ``mujoco.rollout`` call (C threads, no Python loop over labels), in chunks.

Hopper-v4 and Walker2d-v4 clip observed velocities at ±10: a row with a clipped entry
does not determine its state, so callers audit only rows where ``unclipped(obs)`` holds.

Examples:
    >>> import torch
    >>> from torchrl_ccil.suite import make_env
    >>> step = MujocoGroundTruth("halfcheetah")
    >>> td = make_env("halfcheetah", seed=0).rollout(3)
    >>> nxt = step(td["observation"], td["action"])
    >>> bool(torch.allclose(nxt, td["next", "observation"], atol=1e-3))  # float32 observations
    True
"""

from __future__ import annotations

import numpy as np
import torch

from ...validation import OptionError

__all__ = ["MujocoGroundTruth"]


class MujocoGroundTruth:
    """``(observation [N, d], action [N, a]) -> next observation [N, d]`` in the task's own MuJoCo model."""

    def __init__(self, task: str, chunk_size: int = 4096) -> None:
        import mujoco
        from mujoco import rollout

        from .gym_tasks import LOCOMOTION, _make_gymnasium

        if task not in LOCOMOTION:
            raise OptionError(f"no MuJoCo ground truth for {task!r}; locomotion tasks: {sorted(LOCOMOTION)}.")
        inner = _make_gymnasium(task, None).unwrapped
        self.task, self.chunk_size = task, int(chunk_size)
        self.model, self.frame_skip = inner.model, int(inner.frame_skip)
        self._rollout = rollout.rollout
        self._data = mujoco.MjData(self.model)
        self.hidden = 2 if task == "ant" else 1  # unobserved leading qpos entries (x, or x and y)
        self.clip = 10.0 if task in ("hopper", "walker2d") else None  # -v4 clips observed qvel
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        mujoco.mj_resetData(self.model, self._data)
        self._template = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self._data, self._template, spec)
        nq, nv = self.model.nq, self.model.nv
        self._qpos, self._qvel = slice(1, 1 + nq), slice(1 + nq, 1 + nq + nv)  # after `time`
        self.obs_dim = nq - self.hidden + nv

    def unclipped(self, observation: torch.Tensor) -> torch.Tensor:
        """Rows whose observed velocities are not clipped (all rows where the env clips none)."""
        if self.clip is None:
            return torch.ones(observation.shape[:-1], dtype=torch.bool, device=observation.device)
        k = self.model.nq - self.hidden
        return (observation[..., k:].abs() < self.clip - 1e-4).all(-1)

    def __call__(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.obs_dim:
            raise OptionError(f"{self.task}: observations have {self.obs_dim} entries, got {tuple(observation.shape)}.")
        obs = observation.detach().reshape(-1, self.obs_dim).cpu().double().numpy()
        act = action.detach().reshape(obs.shape[0], -1).cpu().double().numpy()
        k, out = self.model.nq - self.hidden, []
        for start in range(0, obs.shape[0], self.chunk_size):  # chunks bound memory, rows run batched
            o, a = obs[start:start + self.chunk_size], act[start:start + self.chunk_size]
            state = np.repeat(self._template[None], o.shape[0], 0)
            qpos = np.zeros((o.shape[0], self.model.nq))
            qpos[:, self.hidden:] = o[:, :k]
            state[:, self._qpos], state[:, self._qvel] = qpos, o[:, k:]
            control = np.repeat(a[:, None, :], self.frame_skip, 1)
            states, _ = self._rollout(self.model, self._data, state, control, nstep=self.frame_skip)
            last = states[:, -1]
            vel = last[:, self._qvel]
            if self.clip is not None:
                vel = np.clip(vel, -self.clip, self.clip)
            out.append(np.concatenate([last[:, self._qpos][:, self.hidden:], vel], -1))
        nxt = torch.from_numpy(np.concatenate(out, 0)).to(observation.dtype).to(observation.device)
        return nxt.reshape(observation.shape)
