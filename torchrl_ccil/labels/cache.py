"""A label cache for the transform path: backtrack labels of every storage row, solved once.

Backtrack labels are a function of their row, so with the cache a sampled batch costs a
gather by its ``index`` instead of a model call. Each sampled row is checked against the
cached one (its observation and action must be bit-identical); a batch with any changed,
new or index-less row is solved afresh, so a stale cache is never used.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase

from .layout import NUM_FATES, label_field_names

__all__ = ["LabelCache"]



class LabelCache:
    """Solver tensors (``labels.label_tensors`` layout) of every row of one storage.

    Memory: about ``4·(2·obs_dim + action_dim + 5)`` bytes per row on the cache's device.
    """

    def __init__(self, tensors: dict[str, torch.Tensor], shape: tuple[int, ...], extra: tuple[int, ...]) -> None:
        self.tensors = tensors
        self.shape, self.extra = tuple(shape), tuple(extra)

    @classmethod
    def build(
        cls,
        chunks: Iterator[tuple[int, TensorDictBase]],
        solve: Callable[[TensorDictBase, int], tuple[dict[str, torch.Tensor], torch.Tensor]],
        layout: tuple[tuple[int, ...], tuple[int, ...]],
    ) -> "LabelCache":
        """Solve every ``(offset, rows)`` chunk with ``solve(rows, offset)`` and keep the results."""
        parts = [solve(rows, offset)[0] for offset, rows in chunks]
        keys = ("observation", "action", "next_observation", *label_field_names(parts[0]), "accepted", "fate")
        tensors = {k: torch.cat([p[k] for p in parts], 0) for k in keys}
        tensors["source_index"] = torch.full_like(tensors["source_index"], -1)  # as sampled labels
        return cls(tensors, *layout)

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.tensors[key]

    def __len__(self) -> int:
        return self.tensors["observation"].shape[0]

    def lookup(
        self, tensordict: TensorDictBase, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor] | None:
        """``(labels, tally)`` of a sampled batch, or ``None`` if any row is not in the cache as is."""
        c = self.tensors
        if "index" not in tensordict.keys() or self.extra:  # rows with their own batch dims: never flat samples
            return None
        dev = c["observation"].device
        idx = tensordict.get("index").to(dev, torch.int64)
        if idx.dim() == 2 and idx.shape[-1] == len(self.shape) > 1:  # an ndim>1 storage's [B, ndim] index
            strides = torch.tensor([math.prod(self.shape[k + 1:]) for k in range(len(self.shape))], device=dev)
            idx = (idx * strides).sum(-1)
        elif idx.dim() != 1:
            return None
        n = len(self)
        safe = idx.clamp(0, n - 1)
        obs, action = obs.to(dev), action.to(dev)
        same = (idx >= 0) & (idx < n)
        same &= (c["next_observation"][safe] == obs.to(c["next_observation"].dtype)).reshape(idx.shape[0], -1).all(-1)
        same &= (c["action"][safe] == action.to(c["action"].dtype)).reshape(idx.shape[0], -1).all(-1)
        if not bool(same.all()):  # the only host sync of the cached path
            return None
        labels = {k: v[safe] for k, v in c.items() if k != "fate"}
        tally = torch.nn.functional.one_hot(c["fate"][safe].long(), NUM_FATES).sum(0)
        return labels, tally

    def state(self) -> dict:
        """Plain tensors and ints (``torch.load(weights_only=True)`` reads them back)."""
        return {"tensors": dict(self.tensors), "shape": list(self.shape), "extra": list(self.extra)}

    @classmethod
    def from_state(cls, state: dict, device=None) -> "LabelCache":
        return cls({k: v.to(device) for k, v in state["tensors"].items()}, state["shape"], state["extra"])
