"""The racing expert: pure pursuit on map0's centerline at 4 m/s, as a TensorDictModule.

It reads the car's true ``state`` (x, y, δ, v, ψ, ψ̇, β), as the authors' expert did, and
writes ``action`` (steer, v_des); the policies trained on its demonstrations read only the
62-dim LiDAR ``observation``. Lookahead 1.0 m and gain 1.1 are the original's defaults
(``f1.pkl`` does not record them); v = 4.0 is what every ``f1.pkl`` action holds.

>>> expert = f1tenth_expert()                                       # doctest: +SKIP
>>> expert.in_keys, expert.out_keys                                 # doctest: +SKIP
(['state'], ['action'])
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["PurePursuit", "f1tenth_expert"]


class PurePursuit(nn.Module):
    def __init__(self, centerline: torch.Tensor, lookahead: float = 1.0, kp: float = 1.1, speed: float = 4.0):
        super().__init__()
        self.register_buffer("centerline", centerline.clone())
        self.lookahead, self.kp, self.speed = lookahead, kp, speed

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        from ..envs.f1tenth import pure_pursuit_action

        flat = state.reshape(-1, state.shape[-1])
        act = pure_pursuit_action(flat[:, [0, 1, 4]], self.centerline, lookahead=self.lookahead, kp=self.kp,
                                  speed=self.speed)
        return act.reshape(*state.shape[:-1], 2)


def f1tenth_expert(track: str = "map0", **kwargs) -> TensorDictModule:
    """Pure pursuit on ``track``'s centerline (see the module doc)."""
    from ..envs.f1tenth import load_track

    return TensorDictModule(PurePursuit(load_track(track).centerline, **kwargs), in_keys=["state"], out_keys=["action"])
