"""The benchmarks' data: the paper's D4RL Hopper subset when ``../shared`` is present, else synthetic data
of its size."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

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


_G = torch.Generator().manual_seed(0)
_A = torch.randn(11, 11, generator=_G) / 4
_B = torch.randn(3, 11, generator=_G)


def synthetic_transitions(n: int, seed: int) -> TensorDict:
    """``n`` Hopper-sized transitions of one fixed smooth system (11-dim state, 3-dim action)."""
    gg = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 11, generator=gg)
    a = torch.randn(n, 3, generator=gg)
    nxt = s + 0.05 * torch.tanh(s @ _A + a @ _B)
    return TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])


def synthetic_memmap_buffer(n: int, folder: Path) -> TensorDictReplayBuffer:
    """A ``LazyMemmapStorage`` buffer of ``n`` synthetic transitions, written a million rows at a time."""
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=folder, existsok=True), batch_size=256)
    for lo in range(0, n, 1_000_000):  # written in chunks: the data never sits in RAM whole
        rb.extend(synthetic_transitions(min(1_000_000, n - lo), seed=lo))
    return rb
