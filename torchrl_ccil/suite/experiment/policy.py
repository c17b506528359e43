"""The BC policy every method trains: fixed standardization, a TorchRL ``MLP``, a tanh head into the action box.

>>> import torch
>>> p = make_policy(torch.zeros(3), torch.ones(3), (-torch.ones(1), torch.ones(1)), (16, 16), "tanh")
>>> from tensordict import TensorDict
>>> p(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))["action"].abs().max().item() <= 1.0
True
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP, Actor

from ..environments import make_env

__all__ = ["SquashToBox", "Standardize", "action_box", "make_policy"]


class Standardize(nn.Module):
    """Fixed observation standardization inside the policy: ``(x − mean)/(std + 1e-3)`` (d3rlpy's, the authors').

    The 1e-3 matters: MetaWorld observations hold dims that are constant in the demos (unused
    object slots); with ``std`` clamped at 1e-6 instead, a disturbance of n = 3e-4 moved them
    by hundreds of standard deviations and BC fell from 100 % to 0 % success (measured).
    A dim whose ``std`` is ``inf`` is not read: its standardized value is 0 (its mean) for any
    finite input (``bc.constant_dims="ignore"``; kept in the state dict, so a saved policy
    rebuilds as it was trained).

    >>> z = Standardize(torch.zeros(2), torch.tensor([1.0, float("inf")]))(torch.tensor([[2.0, 5.0]]))
    >>> round(z[0, 0].item(), 3), z[0, 1].item()
    (1.998, 0.0)
    """

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, clip: float = 0.0):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std + 1e-3)
        self.clip = float(clip)

    def forward(self, x):
        z = (x - self.mean) / self.std
        return z.clamp(-self.clip, self.clip) if self.clip > 0 else z


class SquashToBox(nn.Module):
    """``low + (high − low)·(tanh(z) + 1)/2``: the policy's action stays inside the env's box."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def forward(self, z):
        return self.low + (self.high - self.low) * (torch.tanh(z) + 1) / 2


def make_policy(obs_mean, obs_std, act_box, hidden, head: str, obs_clip: float = 0.0) -> Actor:
    low, high = act_box
    layers = [
        Standardize(obs_mean, obs_std, obs_clip),
        MLP(in_features=obs_mean.numel(), out_features=low.numel(), num_cells=list(hidden), activation_class=nn.ReLU),
    ]
    if head in ("tanh", "tanh_data"):
        layers.append(SquashToBox(low, high))
    return Actor(nn.Sequential(*layers), in_keys=["observation"], out_keys=["action"])


def action_box(task: str, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The env's action bounds (the demonstrations' range where the spec is unbounded)."""
    from torchrl.data import Bounded

    spec = make_env(task).full_action_spec["action"]
    if isinstance(spec, Bounded) and torch.isfinite(spec.space.low).all() and torch.isfinite(spec.space.high).all():
        return spec.space.low.float().reshape(-1), spec.space.high.float().reshape(-1)
    return action.min(0).values, action.max(0).values
