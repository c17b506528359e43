"""Pendulum swing-up exactly as the paper's App. E.7, and its discontinuous (wall) variant.

State ``s = [sin θ, cos θ, θ̇]`` (θ = 0 hangs down, θ = π is upright), ``θ̈ = −(g/l) sin θ + a``
with ``g = 9.81``, ``l = 1``, torque clamped to ``[−3, 3]``, RK4 at ``dt = 0.02``, 500-step
episodes, reward ``−½‖(θ − π, θ̇)‖² − ½a²`` with θ normalized to ``[0, 2π)``, and the
authors' reset ``θ ~ U(−1, 1)``, ``θ̇ ~ U(−0.5, 0.5)``.

RK4 integrates ``(θ, θ̇)``, the coordinates the continuous-time system is written in;
integrating the 3-dim ``s`` instead gives the same trajectory to ``O(dt⁵)`` per step but
drifts off the unit circle, so ``sin²θ + cos²θ = 1`` holds exactly here.

**The wall.** A fixed, elastic wall at ``θ_w = π/3`` (60° counter-clockwise from the
bottom). When a step would carry the pendulum across it, the state is reflected: the
angle past the wall is mirrored back (``θ ← 2θ_w − θ``) and the velocity reversed. Contact
is detected by the sign change of ``θ − θ_w`` between two steps, so a fast swing cannot
skip it (the authors flipped the velocity only when θ was within 0.01 of π/6 or π/3, a
window a swing faster than 0.5 rad/s jumps over). Why π/3: the reset range
``|θ| < 1 < π/3`` keeps every start on the free side, the energy-shaping expert's first
swings already reach it (so demonstrations contain many bounces, the discontinuity CCIL
must cope with), and the top stays reachable the other way round (through θ = −π).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ...validation import OptionError

__all__ = [
    "scatter_axes",
    "success",
    "DT",
    "G",
    "LENGTH",
    "MAX_STEPS",
    "MAX_TORQUE",
    "WALL_ANGLE",
    "PendulumEnv",
    "angle",
    "reward",
    "transition",
    "upright",
]

G = 9.81
LENGTH = 1.0
DT = 0.02
MAX_TORQUE = 3.0
MAX_STEPS = 500
WALL_ANGLE = math.pi / 3
UPRIGHT_TOL = 0.1  # rad; the expert's LQR region


def _accel(theta: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    return -(G / LENGTH) * torch.sin(theta) + a


def _rk4(theta: torch.Tensor, thdot: torch.Tensor, a: torch.Tensor, dt: float = DT):
    k1t, k1v = thdot, _accel(theta, a)
    k2t, k2v = thdot + 0.5 * dt * k1v, _accel(theta + 0.5 * dt * k1t, a)
    k3t, k3v = thdot + 0.5 * dt * k2v, _accel(theta + 0.5 * dt * k2t, a)
    k4t, k4v = thdot + dt * k3v, _accel(theta + dt * k3t, a)
    theta = theta + dt / 6.0 * (k1t + 2 * k2t + 2 * k3t + k4t)
    thdot = thdot + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return theta, thdot


def _wrap(x: torch.Tensor) -> torch.Tensor:
    """Angle in ``(−π, π]``."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def angle(observation: torch.Tensor) -> torch.Tensor:
    """θ in ``[0, 2π)`` from ``[sin θ, cos θ, θ̇]`` (π is upright)."""
    return torch.remainder(torch.atan2(observation[..., 0], observation[..., 1]), 2 * math.pi)


def transition(observation: torch.Tensor, action: torch.Tensor, wall: bool = False) -> torch.Tensor:
    """The ground-truth one-step function, batched over any leading dims.

    Args:
        observation: ``[..., 3]`` states ``[sin θ, cos θ, θ̇]``.
        action: ``[..., 1]`` torques (clamped to ``[−3, 3]``).
        wall: the discontinuous variant (elastic wall at ``θ = π/3``).

    Examples:
        >>> import torch
        >>> s = torch.tensor([[0.0, 1.0, 0.0]])           # hanging still
        >>> transition(s, torch.zeros(1, 1))
        tensor([[0., 1., 0.]])
    """
    if observation.shape[-1] != 3 or action.shape[-1] != 1:
        raise OptionError(
            f"pendulum transition expects observation [..., 3] and action [..., 1], got "
            f"{tuple(observation.shape)} and {tuple(action.shape)}."
        )
    theta = torch.atan2(observation[..., 0], observation[..., 1])
    thdot = observation[..., 2]
    a = action[..., 0].clamp(-MAX_TORQUE, MAX_TORQUE)
    new_theta, new_thdot = _rk4(theta, thdot, a)
    if wall:
        before, after = _wrap(theta - WALL_ANGLE), _wrap(new_theta - WALL_ANGLE)
        # a sign change of θ − θ_w over one (short) step is a crossing of the wall; a sign
        # change by ~2π is the wrap-around at the opposite side, not a contact
        crossed = (torch.sign(before) != torch.sign(after)) & ((after - before).abs() < math.pi)
        crossed = crossed | (after == 0)
        new_theta = torch.where(crossed, WALL_ANGLE - after, new_theta)
        new_thdot = torch.where(crossed, -new_thdot, new_thdot)
    return torch.stack([torch.sin(new_theta), torch.cos(new_theta), new_thdot], -1)


def reward(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The paper's reward ``−½((θ − π)² + θ̇²) − ½a²``, ``[..., 1]``."""
    a = action[..., 0].clamp(-MAX_TORQUE, MAX_TORQUE)
    th = angle(observation)
    return (-0.5 * ((th - math.pi) ** 2 + observation[..., 2] ** 2) - 0.5 * a**2).unsqueeze(-1)


def upright(observation: torch.Tensor) -> torch.Tensor:
    """Whether the pendulum is within 0.1 rad of upright, ``[...]`` bool."""
    return (angle(observation) - math.pi).abs() < UPRIGHT_TOL


def success(rollout: TensorDictBase) -> torch.Tensor:
    """Upright (|θ − π| < 0.1) for each of the last 100 steps (2 s) of the episode, ``[E]``."""
    return rollout.get(("next", "upright")).squeeze(-1)[..., -100:].all(-1)


def scatter_axes(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(θ, θ̇): the axes of the paper's Fig. 3b label scatter."""
    return angle(observation), observation[..., 2]


def reset_states(shape: torch.Size, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """The authors' reset: ``θ ~ U(−1, 1)``, ``θ̇ ~ U(−0.5, 0.5)``."""
    u = torch.rand(*shape, 2, generator=generator, device=device)
    theta, thdot = 2.0 * u[..., 0] - 1.0, u[..., 1] - 0.5
    return torch.stack([torch.sin(theta), torch.cos(theta), thdot], -1)


class PendulumEnv(EnvBase):
    """Batched TorchRL pendulum (``wall=True`` for the discontinuous variant).

    Any batch size; episodes never terminate on their own (wrap it in
    ``StepCounter(500)``, as :func:`torchrl_ccil.suite.envs.make_env` does). The true state is
    carried under ``"state"`` and the sensor reading under ``"observation"`` (equal unless
    a disturbance transform perturbs the reading, which must not move the pendulum).
    Writes an ``"upright"`` flag each step for the success measure.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = PendulumEnv(batch_size=[4], wall=True)
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([4, 3, 3])
    """

    batch_locked = True

    def __init__(self, *, wall: bool = False, batch_size=(), device="cpu", seed: int | None = None):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.wall = wall
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 3), dtype=torch.float32, device=self.device),
            state=Unbounded(shape=(*bs, 3), dtype=torch.float32, device=self.device),
            upright=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device),
            shape=bs,
        )
        self.action_spec = Bounded(
            low=-MAX_TORQUE, high=MAX_TORQUE, shape=(*bs, 1), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=self.device)
        self._generator = torch.Generator(device=self.device)
        self._set_seed(0 if seed is None else seed)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else 0)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        obs = reset_states(self.batch_size, self._generator, self.device)
        if tensordict is not None and "_reset" in tensordict.keys() and tensordict.get("_reset") is not None:
            # partial reset: keep the running states of sub-envs not being reset
            mask = tensordict.get("_reset").reshape(*self.batch_size, 1)
            if "state" in tensordict.keys():
                obs = torch.where(mask, obs, tensordict.get("state"))
        z = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=obs, state=obs.clone(), upright=upright(obs).unsqueeze(-1), done=z, terminated=z.clone(),
            batch_size=self.batch_size, device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, act = tensordict.get("state"), tensordict.get("action")
        nxt = transition(state, act, wall=self.wall)
        z = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=nxt, state=nxt.clone(), upright=upright(nxt).unsqueeze(-1), reward=reward(state, act), done=z,
            terminated=z.clone(), batch_size=self.batch_size, device=self.device,
        )


try:  # gymnasium is an optional extra
    import gymnasium as gym
    from gymnasium import spaces

    class PendulumGymEnv(gym.Env):
        """The same pendulum as a gymnasium env (ids ``torchrl_ccil/Pendulum-v0``,
        ``torchrl_ccil/PendulumWall-v0``); truncates after 500 steps, never terminates."""

        metadata = {"render_modes": []}

        def __init__(self, wall: bool = False, render_mode=None):
            self.wall = wall
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
            self.action_space = spaces.Box(-MAX_TORQUE, MAX_TORQUE, shape=(1,), dtype=np.float32)
            self._state = np.zeros(3, np.float32)
            self._t = 0

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            theta = self.np_random.uniform(-1.0, 1.0)
            thdot = self.np_random.uniform(-0.5, 0.5)
            self._state = np.array([np.sin(theta), np.cos(theta), thdot], np.float32)
            self._t = 0
            return self._state.copy(), {}

        def step(self, action):
            s = torch.as_tensor(self._state)
            a = torch.as_tensor(np.asarray(action, np.float32).reshape(1))
            r = float(reward(s, a)[0])
            self._state = transition(s, a, wall=self.wall).numpy().astype(np.float32)
            self._t += 1
            info = {"upright": bool(upright(torch.as_tensor(self._state)))}
            return self._state.copy(), r, False, self._t >= MAX_STEPS, info

except ImportError:  # pragma: no cover
    PendulumGymEnv = None
