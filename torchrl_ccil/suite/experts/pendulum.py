"""The paper's pendulum expert: LQR near the top, energy shaping elsewhere (App. E.7)."""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule

from ..envs.pendulum import MAX_TORQUE, G, angle

__all__ = ["pendulum_expert", "pendulum_expert_action"]

LQR_GAINS = (20.11, 7.08)  # from linearizing at θ = π with cost −r(s, a)


def pendulum_expert_action(observation: torch.Tensor) -> torch.Tensor:
    """``a = −20.11(θ − π) − 7.08θ̇`` if ``|θ − π| < 0.1``, else ``−θ̇(½θ̇² − g cos θ − g)``.

    Clamped to the torque box ``[−3, 3]``, so recorded actions are the ones applied.

    Examples:
        >>> import torch
        >>> pendulum_expert_action(torch.tensor([[0.0, -1.0, 0.0]])).abs()  # upright, still
        tensor([[0.]])
    """
    th = angle(observation)
    thdot = observation[..., 2]
    lqr = -LQR_GAINS[0] * (th - math.pi) - LQR_GAINS[1] * thdot
    energy = -thdot * (0.5 * thdot**2 - G * torch.cos(th) - G)
    a = torch.where((th - math.pi).abs() < 0.1, lqr, energy)
    return a.clamp(-MAX_TORQUE, MAX_TORQUE).unsqueeze(-1)


def pendulum_expert() -> TensorDictModule:
    """The expert as a TensorDictModule (``observation`` → ``action``)."""
    return TensorDictModule(pendulum_expert_action, in_keys=["observation"], out_keys=["action"])
