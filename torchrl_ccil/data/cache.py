"""Files and folders that are complete or absent, never half-written: a memmap TensorDict cache, JSON."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from tensordict import TensorDict

__all__ = ["atomic_write_json", "default_cache_dir", "memmap_cached"]


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    """Write JSON through a temporary file and a rename: a kill never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def default_cache_dir() -> Path:
    """``$TORCHRL_CCIL_CACHE`` or ``~/.cache/torchrl_ccil``."""
    return Path(os.environ.get("TORCHRL_CCIL_CACHE", Path.home() / ".cache" / "torchrl_ccil"))


def memmap_cached(path: str | os.PathLike, build: Callable[[], TensorDict], *, refresh: bool = False) -> TensorDict:
    """The memmap TensorDict at ``path``, built by ``build()`` and written there first if absent.

    Written to ``<path>.tmp`` and renamed, so a killed writer leaves no folder that a later
    call would mistake for a finished one.

    Example:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> root = tempfile.mkdtemp()
        >>> td = memmap_cached(f"{root}/x", lambda: TensorDict({"a": torch.arange(3)}, [3]))
        >>> td["a"].tolist(), memmap_cached(f"{root}/x", lambda: 1 / 0)["a"].tolist()
        ([0, 1, 2], [0, 1, 2])
    """
    path = Path(path)
    if refresh and path.exists():
        shutil.rmtree(path)
    if not (path / "meta.json").exists():
        data = build()
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        data.memmap(tmp)
        tmp.rename(path)
    return TensorDict.load_memmap(path)
