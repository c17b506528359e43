"""What a replay-buffer transform can learn about the buffer it runs in, and the layouts it cannot serve.

TorchRL gives a transform no reference to its buffer and writes each sampled batch's metadata (``index``, a
slice's flags) after the transforms ran; these checks read what they need from the buffer (at ``fit``) or from the
sampling call (at ``forward``), so that an augmenter refuses, rather than corrupts, a batch it cannot label.
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer, SliceSampler
from torchrl.envs.transforms import Compose, Transform

from .transitions import iter_storage_chunks, storage_of

__all__ = ["changed_by_transforms", "host_buffer", "preceded_in_compose", "unsplittable_layout"]


def unsplittable_layout(rb) -> tuple[str | None, bool]:
    """``(what, silent)``: what in ``rb`` keeps TorchRL's sampling metadata from fitting a ``[B, 1 + k]`` batch
    (``"a SliceSampler"``, ``"an ndim=2 storage"``; ``None``: nothing), and whether it would fit *wrongly* without
    an error (an ``ndim > 1`` storage's ``[B, ndim]`` index, taken as one number per element of a ``[B, 2]``
    batch). A TensorDict passed as data has no sampler: ``None``."""
    if isinstance(rb, TensorDictBase):
        return None, False
    storage = storage_of(rb)
    ndim = len(getattr(storage, "shape", ()) or ()) if len(storage) else 1
    if isinstance(getattr(rb, "_sampler", None), SliceSampler):
        return "a SliceSampler", ndim > 1
    return (f"an ndim={ndim} storage", True) if ndim > 1 else (None, False)


def host_buffer(transform: Transform, depth: int = 16) -> ReplayBuffer | None:
    """The replay buffer sampling through ``transform`` right now, or ``None`` (called by hand).

    Why by hand: TorchRL gives a transform no reference to its buffer (``append_transform`` only appends it to a
    ``Compose``), so read it from the caller: ``ReplayBuffer._sample`` is a few frames up (in its own thread under
    ``prefetch``), and the buffer is the one whose transforms hold ``transform``.
    """
    frame = sys._getframe(2)
    for _ in range(depth):
        if frame is None:
            return None
        owner = frame.f_locals.get("self")
        if isinstance(owner, ReplayBuffer):
            compose = getattr(owner, "_transform", None)
            transforms = compose.transforms if isinstance(compose, Compose) else []
            return owner if any(t is transform for t in transforms) else None
        frame = frame.f_back
    return None


def preceded_in_compose(transform: Transform, ignore: Callable[[Transform], bool]) -> bool:
    """Whether a transform (other than those ``ignore`` accepts) runs before ``transform`` in its ``Compose``."""
    # Transform.container walks up to an env and raises for a replay buffer's Compose, so read its weakref
    ref = transform.__dict__.get("_container")
    compose = ref() if ref is not None else None
    if not isinstance(compose, Compose):
        return False  # called by hand: the caller hands over the rows it means
    transforms = list(compose.transforms)
    mine = next((i for i, t in enumerate(transforms) if t is transform), 0)
    return any(not ignore(t) for t in transforms[:mine])


def changed_by_transforms(rb, keys, ignore: Callable[[Transform], bool]) -> str | None:
    """The buffer's own transforms (but those ``ignore`` accepts) that change ``keys`` on its first rows, as a
    phrase (``"ObservationNorm (changing 'observation')"``), or ``None``. A dtype cast keeps the space; a shift, a
    scale or a new shape does not. Each transform runs on a copy: one with state (running stats) keeps it."""
    if isinstance(rb, TensorDictBase):
        return None
    compose = getattr(rb, "_transform", None)
    others = [t for t in (compose.transforms if isinstance(compose, Compose) else []) if not ignore(t)]
    if not others or not len(storage_of(rb)):
        return None
    _, raw = next(iter_storage_chunks(rb, 64))
    seen = raw.clone()
    try:
        for t in others:
            seen = copy.deepcopy(t)(seen)
    except Exception as e:  # noqa: BLE001 - a transform that cannot run on raw rows: say so, do not guess
        changed = [f"(they fail on the raw rows: {type(e).__name__}: {e})"]
    else:
        def same(key) -> bool:
            a, b = raw.get(key), seen.get(key, None)
            return (isinstance(b, torch.Tensor) and a.shape == b.shape
                    and torch.allclose(a.double(), b.double(), rtol=1e-5, atol=1e-6, equal_nan=True))
        changed = [repr(key) for key in keys if key in raw.keys(True) and not same(key)]
    if not changed:
        return None
    return f"{', '.join(type(t).__name__ for t in others)} (changing {', '.join(changed)})"
