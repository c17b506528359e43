"""Running counts of the labels a sampling transform made: fates, and the accepted labels' sums.

Kept on the model's device (reading them is the only host sync they cost) and updated under a lock: a
prefetching replay buffer samples from several threads at once, and a read-modify-write between two of them lost
counts (measured: 192 of 8,448 under ``prefetch=4``).
"""

from __future__ import annotations

import threading

import torch

from .generate import LabelCounts, LabelSummary
from .layout import NUM_FATES

__all__ = ["SAMPLE_SUMS", "SampleTally"]

SAMPLE_SUMS = 5  # accepted, Σ distance, Σ residual, clipped, beyond the data's action range


class SampleTally:
    """Fates and sums over every sampled batch since the last :meth:`reset`.

    >>> t = SampleTally("cpu")
    >>> t.counts.generated, t.summary.labels
    (0, 0)
    """

    def __init__(self, device: str | torch.device) -> None:
        self.device = torch.device(device)
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self._generated = 0
            self._tally = torch.zeros(NUM_FATES, dtype=torch.int64, device=self.device)
            self._sums = torch.zeros(SAMPLE_SUMS, dtype=torch.float64, device=self.device)

    def add(self, labels: dict[str, torch.Tensor], tally: torch.Tensor, beyond: torch.Tensor) -> None:
        """One batch's candidate labels (solver tensors), their fate tally and which lie beyond the data."""
        acc = labels["accepted"]
        clipped = (labels["clipped"] & acc).sum() if "clipped" in labels else acc.new_zeros((), dtype=torch.int64)
        sums = torch.stack([acc.sum(), torch.where(acc, labels["distance"], 0.0).sum(),
                            torch.where(acc, labels["residual"], 0.0).sum(), clipped, (beyond & acc).sum()])
        with self._lock:
            self._generated += labels["observation"].shape[0]
            self._tally = self._tally + tally.to(self._tally.device)
            self._sums = self._sums + sums.to(self._sums)  # stays on the device: no host sync

    @property
    def counts(self) -> LabelCounts:
        with self._lock:
            generated, tally = self._generated, self._tally
        return LabelCounts.from_tally(generated, tally)

    @property
    def summary(self) -> LabelSummary:
        with self._lock:
            n, dist, res, clipped, beyond = self._sums.tolist()
        return LabelSummary(int(n), dist, res, int(clipped), int(beyond))

    def state(self) -> dict:
        return {"sample_generated": int(self._generated), "sample_tally": self._tally.detach().cpu(),
                "sample_sums": self._sums.detach().cpu()}

    def load_state(self, state: dict) -> None:
        """:meth:`state`'s inverse; states saved before later fates or sums have shorter tensors, zero-filled."""
        tally = state["sample_tally"].to(self.device)
        with self._lock:
            self._generated = int(state["sample_generated"])
            self._tally = torch.cat([tally, tally.new_zeros(NUM_FATES - tally.numel())])
            if "sample_sums" in state:
                sums = state["sample_sums"].to(self.device, torch.float64)
                self._sums = torch.cat([sums, sums.new_zeros(SAMPLE_SUMS - sums.numel())])

    def __getstate__(self) -> dict:  # a lock neither pickles nor deep-copies: a copy gets its own
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
