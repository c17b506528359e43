"""The benchmarks' data: the paper's D4RL Hopper subset when ``../shared`` is present, else synthetic data
of its size."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_ccil.data import load_pickle_trajectories

HOPPER = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ccil-reference" / "hopper-expert-v2_25.pkl"


def hopper_sized_data(seed: int = 0) -> tuple[TensorDict, str]:
    """``(transitions, description)``: 24,130 transitions, 11-dim state, 3-dim action."""
    if HOPPER.exists():
        data = load_pickle_trajectories(HOPPER, allow_pickle=True)
        return data, f"D4RL hopper-expert-v2, the paper's 25-trajectory subset ({HOPPER.name})"
    g = torch.Generator().manual_seed(seed)
    n = 24_130
    s = torch.randn(n, 11, generator=g)
    a = torch.randn(n, 3, generator=g)
    nxt = s + 0.05 * torch.tanh(s @ torch.randn(11, 11, generator=g) / 4 + a @ torch.randn(3, 11, generator=g))
    data = TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])
    return data, "synthetic smooth system, 24,130 transitions (../shared not present)"
