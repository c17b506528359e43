"""Theoretical error bounds of the paper's App. C, per label.

The theorems bound the *true* model error ``‖f(s_G, a) − f̂(s_G, a)‖``. They need the
Lipschitz constants of the true dynamics, which are unknown; like the paper, we use the
learned model's local constants (measured on the data) for both ``f`` and ``f̂``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["BoundConstants", "backtrack_bound", "disturbed_action_bound"]


@dataclass(frozen=True)
class BoundConstants:
    """ε (fitted error on the training data) and local constants K_s (state), K_a (action)."""

    epsilon: float
    lipschitz_state: float
    lipschitz_action: float

    @classmethod
    def from_report(cls, report, percentile: int = 95) -> "BoundConstants":
        key = f"p{percentile}"
        return cls(report.train_error[key], report.lipschitz_state[key], report.lipschitz_action[key])


def backtrack_bound(
    epsilon: float | torch.Tensor, k_state: float | torch.Tensor, distance: torch.Tensor
) -> torch.Tensor:
    """Thm C.1: ``ε + (K1 + K2)·‖s_G − s_t‖`` with ``K1 = K2 = K_s``.

    Examples:
        >>> import torch
        >>> backtrack_bound(0.01, 0.5, torch.tensor([0.1]))
        tensor([0.1100])
    """
    return epsilon + 2.0 * k_state * distance


def disturbed_action_bound(
    k_action: float | torch.Tensor,
    k_state: float | torch.Tensor,
    delta_norm: torch.Tensor,
    distance: torch.Tensor,
    residual: torch.Tensor,
) -> torch.Tensor:
    """Thm C.2: ``K_a·‖Δ‖ + (1 + K_s)·ε_rej + ‖ε_opt‖``.

    ``ε_rej`` is taken per label as its own distance ``‖s_G − s_t‖`` (at most the rejection
    threshold) and ``‖ε_opt‖`` is the solver residual.

    Examples:
        >>> import torch
        >>> disturbed_action_bound(2.0, 0.5, torch.tensor([0.01]), torch.tensor([0.1]), torch.tensor([0.0]))
        tensor([0.1700])
    """
    return k_action * delta_norm + (1.0 + k_state) * distance + residual
