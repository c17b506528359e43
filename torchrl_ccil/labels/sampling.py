"""What a sampled batch must be for a sampling transform to label it without corrupting it.

Checked before any work, on every sampled batch: a ``[B]`` TensorDict, non-empty, not already labelled, not moved
into another space by the buffer's transforms before this one, and (``layout="columns"``) sampled from a buffer
whose metadata a ``[B, 1 + label_ratio]`` batch can take.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from ..data.buffer_checks import host_buffer, preceded_in_compose, unsplittable_layout
from ..data.transitions import TransitionError
from .layout import CCIL_KEY, CORRECTIVE_KEY

__all__ = ["CCIL_LABELS_KEY", "check_sample_batch"]

CCIL_LABELS_KEY = "ccil_labels"  # layout="beside": the labels of a sampled batch [B], as [B, label_ratio]


def check_sample_batch(tensordict, transform: Transform, *, columns: bool, foreign_space: str | None,
                       fit_blocked: str | None, ignore: Callable[[Transform], bool]) -> None:
    """Refuse, naming the problem and the fix, a batch ``transform`` cannot label (see the module's docstring).

    ``foreign_space``: the buffer's transforms that ``fit`` found changing what CCIL reads; ``fit_blocked``: what
    in ``fit``'s buffer blocks the columns layout, for a batch passed by hand; ``ignore``: other augmenters.
    """
    if not isinstance(tensordict, TensorDictBase):
        raise TransitionError(f"CCILAugment expects a sampled TensorDict batch [B], got "
                              f"{type(tensordict).__name__}.")
    if tensordict.batch_dims != 1:
        raise TransitionError(f"CCILAugment expects sampled batches of shape [B], got "
                              f"{tuple(tensordict.batch_size)}; use a flat sampler layout.")
    if tensordict.batch_size[0] == 0:
        raise TransitionError("CCILAugment got an empty batch: the replay buffer is empty.")
    if foreign_space is not None and preceded_in_compose(transform, ignore):
        raise TransitionError(
            f"CCILAugment runs after this buffer's transforms {foreign_space}, but its model was fit "
            f"on the raw storage: its labels would be solved in another space than the batch's. Put it first "
            f"(rb.insert_transform(0, aug)), or store the rows as the policy sees them and fit again.")
    if columns:
        rb = host_buffer(transform, depth=16)  # the buffer being sampled, whatever buffer fit saw
        if rb is not None:
            blocked = unsplittable_layout(rb)[0]
        else:  # a batch passed by hand: a sampled batch's [B, ndim] index is repeated in every column, correctly
            index = tensordict.get("index", None)
            blocked = fit_blocked if isinstance(index, torch.Tensor) and index.ndim == 1 else None
        if blocked is not None:
            raise TransitionError(
                f"this buffer has {blocked}, whose sampling metadata ([B, ndim] 'index', a slice's flags) TorchRL "
                f"writes into each batch after the transform: a [B, 1 + label_ratio] batch cannot take it, or "
                f"(label_ratio=1) takes it as one wrong number per element. Use CCILAugment(..., "
                f"layout='beside'): the batch stays [B] with its metadata, the labels under 'ccil_labels'.")
    if any(key in tensordict.keys() for key in (CORRECTIVE_KEY, CCIL_KEY, CCIL_LABELS_KEY)):
        raise TransitionError(
            "CCILAugment got a batch that already holds CCIL fields ('is_corrective' / 'ccil'): this buffer "
            "was written by write_labels (or augmented twice). Sample it without the transform: its rows "
            "already carry their labels and mask, and relabelling would overwrite them.")
