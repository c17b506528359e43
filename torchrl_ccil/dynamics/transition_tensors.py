"""The transitions a fit or a measurement reads: flat tensors in memory, or rows left in a (memmap) storage.

:func:`load_transitions` validates a buffer, storage or TensorDict chunk by chunk and keeps the usable rows, in
memory up to a budget and read per minibatch beyond it, so memory stays bounded on storages larger than RAM.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ..data.transitions import (
    DEFAULT_KEYS,
    TransitionError,
    TransitionKeys,
    check_done_rows,
    iter_storage_chunks,
    num_transitions,
    read_transitions,
    storage_of,
    usable_rows,
    validate_transitions,
)

__all__ = ["StorageTransitions", "TransitionTensors", "load_transitions"]


class TransitionTensors:
    """Usable transitions held as flat tensors (rows excluded by :func:`usable_rows` dropped).

    ``index`` holds the storage row of each transition.
    """

    def __init__(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, index: torch.Tensor):
        self.obs, self.action, self.next_obs, self.index = obs, action, next_obs, index

    def __len__(self) -> int:
        return self.obs.shape[0]

    @property
    def device(self) -> torch.device:
        return self.obs.device

    def get(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(obs, action, next_obs)`` at positions ``pos``."""
        return self.obs[pos], self.action[pos], self.next_obs[pos]

    def subset(self, pos: torch.Tensor) -> "TransitionTensors":
        return TransitionTensors(*self.get(pos), self.index[pos.cpu()])

    def chunks(self, size: int):
        for lo in range(0, len(self), size):
            yield self.obs[lo : lo + size], self.action[lo : lo + size], self.next_obs[lo : lo + size]


class StorageTransitions(TransitionTensors):
    """Usable transitions left in a (memmap) storage and gathered on demand.

    Used when the data does not fit the in-memory budget: only the usable row indices
    (8 bytes per row) stay in RAM; each minibatch or chunk is read from the storage.
    """

    def __init__(self, storage, index: torch.Tensor, device: torch.device, keys: TransitionKeys = DEFAULT_KEYS):
        self.storage, self.index, self._device, self.keys = storage, index, torch.device(device), keys

    def __len__(self) -> int:
        return self.index.numel()

    @property
    def device(self) -> torch.device:
        return self._device

    def _read(self, rows: torch.Tensor):
        k = self.keys
        td = read_transitions(self.storage, rows)  # flat indices, any storage layout
        td = td.select(k.observation, k.action, k.next_observation).to(self._device)
        return tuple(td.get(key).to(torch.float32) for key in (k.observation, k.action, k.next_observation))

    def get(self, pos: torch.Tensor):
        # rows are independent: reading them in storage order keeps memmap access sequential
        rows = torch.sort(self.index[pos.cpu()]).values
        return self._read(rows)

    def subset(self, pos: torch.Tensor) -> "StorageTransitions":
        return StorageTransitions(self.storage, self.index[pos.cpu()], self._device, self.keys)

    @property
    def obs(self):  # pragma: no cover - guard against accidental full loads
        raise AttributeError("StorageTransitions keeps data in the storage; use get() or chunks().")

    def chunks(self, size: int):
        for lo in range(0, len(self), size):
            yield self._read(self.index[lo : lo + size])


def load_transitions(
    source,
    *,
    chunk_size: int = 65536,
    device: str | torch.device = "cpu",
    where: str = "replay buffer",
    max_in_memory_bytes: int = 4 << 30,
    keys: TransitionKeys = DEFAULT_KEYS,
) -> TransitionTensors:
    """Validate the transitions of a buffer, storage or TensorDict and index the usable ones.

    Reads the raw storage chunk by chunk (transforms are skipped, so an attached
    ``CCILAugment`` never sees its own training data). Data up to
    ``max_in_memory_bytes`` is loaded into tensors on ``device``; a larger storage is
    left where it is and read per minibatch (:class:`StorageTransitions`), so memory
    stays bounded on memmap storages larger than RAM.
    """
    in_memory = isinstance(source, TensorDictBase)
    chunks = [(0, source)] if in_memory else iter_storage_chunks(source, chunk_size)
    storage = None if in_memory else storage_of(source)
    parts, indices, keep_data = [], [], True
    names = (keys.observation, keys.action, keys.next_observation)
    for offset, rows in chunks:
        span = f"{where} rows {offset}..{offset + rows.batch_size[0] - 1}"
        rows = validate_transitions(rows, where=span, keys=keys)
        check_done_rows(rows, where=span, keys=keys)  # in storage order here: neighbouring rows are neighbours
        if offset == 0 and storage is not None:
            row_bytes = sum(rows.get(k)[:1].numel() * 4 for k in names)
            keep_data = row_bytes * num_transitions(storage) <= max_in_memory_bytes
        keep = usable_rows(rows, keys)
        indices.append(torch.arange(offset, offset + rows.batch_size[0])[keep])
        if keep_data:
            parts.append(tuple(rows.get(k)[keep] for k in names))
    index = torch.cat(indices) if indices else torch.zeros(0, dtype=torch.int64)
    if index.numel() == 0:
        raise TransitionError(f"{where}: no usable transitions (empty, or every next state is zeroed at done).")
    if not keep_data:
        return StorageTransitions(storage, index, torch.device(device), keys)
    obs, act, nxt = (torch.cat(x, 0).to(device) for x in zip(*parts))
    return TransitionTensors(obs, act, nxt, index)
