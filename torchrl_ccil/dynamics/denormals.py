"""Subnormal floats flushed to zero while a model trains on the CPU.

Why by hand: torch offers only the process-wide switch :func:`torch.set_flush_denormal`, with
no way to read it back, and no scope. Weights that weight decay or a penalty shrinks towards
zero (dead units) pass into the subnormal range (below 1.18e-38 in float32), where x86
arithmetic is many times slower. Measured here (x86_64, one thread): the drone fit's epochs
slowed from 23 s to 200 s as its 512×512 layer's weights decayed, and one training step of a
model decayed that way takes 90 ms against 8.5 ms with flushing (``benchmarks/denormals.py``,
``benchmarks/RESULTS.md``). Flushing changes a number only where it is below 1.2e-38.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

import torch

__all__ = ["flush_denormals", "flush_denormals_enabled", "zero_subnormals"]


def flush_denormals_enabled() -> bool:
    """Whether this thread flushes subnormal floats to zero (a subnormal times one reads as zero)."""
    return bool((torch.full((1,), 1e-39) * 1.0).item() == 0.0)


@contextlib.contextmanager
def flush_denormals() -> Iterator[bool]:
    """Flush subnormals to zero inside the block (and as a decorator), restoring the previous mode after it.

    Yields whether the CPU supports it (x86 with SSE3; elsewhere nothing changes). CUDA kernels
    are unaffected by it: GPUs handle subnormals at full speed.

    Examples:
        >>> with flush_denormals() as supported:
        ...     tiny = torch.full((1,), 1e-39) * 1.0
        >>> bool(tiny.item() == 0.0) == supported  # flushed inside, where the CPU supports it
        True
    """
    before = flush_denormals_enabled()
    supported = torch.set_flush_denormal(True)
    try:
        yield supported
    finally:
        if supported and not before:
            torch.set_flush_denormal(False)


# (integer view, exponent bits, mantissa bits): a subnormal has a zero exponent and a non-zero mantissa. Read from
# the bits because float comparisons treat subnormals as zero while the flush mode is on
_BITS = {torch.float32: (torch.int32, 0x7F800000, 0x007FFFFF),
         torch.float64: (torch.int64, 0x7FF0000000000000, 0x000FFFFFFFFFFFFF),
         torch.float16: (torch.int16, 0x7C00, 0x03FF),
         torch.bfloat16: (torch.int16, 0x7F80, 0x007F)}


def _subnormal(t: torch.Tensor) -> torch.Tensor:
    spec = _BITS.get(t.dtype)
    if spec is None:  # another float type: by value
        return (t != 0) & (t.abs() < torch.finfo(t.dtype).tiny)
    bits = t.view(spec[0])
    return ((bits & spec[1]) == 0) & ((bits & spec[2]) != 0)


@torch.no_grad()
def zero_subnormals(module: torch.nn.Module | Iterable[torch.Tensor]) -> int:
    """Set the subnormal entries of ``module``'s floating parameters and buffers (or of the given tensors) to
    zero; returns how many.

    The training loops call it once per epoch: :func:`flush_denormals` sets the mode of the calling thread
    only, and the other threads of a multi-threaded matmul would still meet subnormal weights. A model
    trained without flushing keeps them, and every later forward (labels, audits) pays for them; zeroing
    changes each by less than 1.2e-38.

    Examples:
        >>> lin = torch.nn.Linear(2, 2)
        >>> with torch.no_grad():
        ...     lin.weight.view(torch.int32)[0, 0] = 1  # the smallest subnormal float32, written as bits
        >>> zero_subnormals(lin), lin.weight.view(torch.int32)[0, 0].item()
        (1, 0)
    """
    tensors = [*module.parameters(), *module.buffers()] if isinstance(module, torch.nn.Module) else list(module)
    counts = []
    for t in tensors:
        if t.is_floating_point():
            sub = _subnormal(t)
            t.masked_fill_(sub, 0.0)
            counts.append(sub.sum())
    return int(sum(counts)) if counts else 0  # one host sync, not one per tensor (each epoch, on CUDA too)
