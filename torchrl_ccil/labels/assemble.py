"""Label TensorDicts in the schema's layout: sampled batches with their label columns, and expert rows.

Both are built from :mod:`~torchrl_ccil.labels.layout` (the one definition of the fields), so
the transform path and the offline path write the same layout.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from ..data.transitions import TransitionKeys, has_next_state
from .layout import CCIL_KEY, CORRECTIVE_KEY, LABEL_FIELDS, expert_fields

__all__ = ["expert_rows", "sampled_columns"]


def expert_rows(
    rows: TensorDictBase, offset: int, epsilon: float, keys: TransitionKeys, present=None
) -> TensorDict:
    """Storage rows ``offset…`` in the label layout (``is_corrective`` False, the schema's expert values),
    without those that have no real next state (rows ``keys.exclude`` marks are expert data: kept)."""
    n = rows.batch_size[0]
    keep = has_next_state(rows, keys)
    rows = rows[keep]
    n_keep = rows.batch_size[0]
    dev = rows.device
    source = torch.arange(offset, offset + n, device=dev)[keep]
    out = TensorDict(
        {CORRECTIVE_KEY: torch.zeros(n_keep, dtype=torch.bool, device=dev),
         CCIL_KEY: TensorDict(expert_fields(n_keep, epsilon, dev, source=source, present=present),
                              batch_size=[n_keep])},
        batch_size=[n_keep],
    )
    for key in (keys.observation, keys.action, keys.next_observation):
        out.set(key, rows.get(key))
    return out


def sampled_columns(
    td: TensorDictBase, labels: dict[str, torch.Tensor], k: int, epsilon: float, keys: TransitionKeys
) -> TensorDictBase:
    """A sampled batch ``[B]`` and its labels (solver tensors) as ``[B, 1 + k]``: column 0 the rows, untouched.

    A rejected label's slot repeats its expert row, masked out by ``("ccil", "valid")``; a sampler's
    ``"index"`` is repeated (each label column points at its source row); other keys outside the label
    layout (reward, done, ...) are zeros in label columns.
    """
    # Built leaf by leaf (one where/cat per key) rather than with TensorDict indexing and
    # stacking: at a few hundred rows per sampled batch the per-op overhead of the latter
    # cost more than the model call itself (benchmarks/augment_speed.py measures it).
    b, dev = td.batch_size[0], td.device
    acc = labels["accepted"].reshape(b, k)
    present = set(td.keys(include_nested=True, leaves_only=True))
    layout = {keys.observation: "observation", keys.action: "action"}
    if keys.next_observation in present:
        layout[keys.next_observation] = "next_observation"

    def merge(key, leaf: torch.Tensor) -> torch.Tensor:
        key = key if isinstance(key, str) else tuple(key)
        if key in layout:
            # a rejected label is never written: its slot repeats the expert row, masked out
            lab = labels[layout[key]].to(leaf.dtype).reshape(b, k, *leaf.shape[1:])
            acc_b = acc.reshape(b, k, *([1] * (leaf.ndim - 1)))
            lab = torch.where(acc_b, lab, leaf.unsqueeze(1))
        elif key == "index":  # the sampler's row index: each label stands for the row it came from (as TorchRL
            lab = leaf.unsqueeze(1).expand(b, k, *leaf.shape[1:])  # expands a flat index over the columns)
        else:  # keys outside the CCIL layout (reward, done, ...) are unknown for a label: zeros
            lab = leaf.new_zeros(b, k, *leaf.shape[1:])
        return torch.cat([leaf.unsqueeze(1), lab], 1)

    out = td.named_apply(merge, nested_keys=True, batch_size=[b, 1 + k])
    out.set(CORRECTIVE_KEY, torch.cat([torch.zeros(b, 1, dtype=torch.bool, device=dev),
                                       torch.ones(b, k, dtype=torch.bool, device=dev)], 1))
    expert = expert_fields((b, 1), epsilon, dev, present=labels)  # column 0: the expert rows
    fields = {
        f.name: torch.cat([expert[f.name], labels[f.name].to(f.dtype).reshape(b, k)], 1)
        for f in LABEL_FIELDS if f.name in expert
    }
    fields["valid"] = torch.cat([expert["valid"], acc], 1)
    out.set(CCIL_KEY, TensorDict(fields, batch_size=[b, 1 + k], device=td.device))
    return out
