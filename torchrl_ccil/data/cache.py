"""Files and folders that are complete or absent, never half-written: a memmap TensorDict cache, JSON."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

from tensordict import TensorDict

__all__ = ["atomic_write_json", "default_cache_dir", "memmap_cached"]


def _private_tmp(path: Path) -> Path:
    """A temporary name beside ``path`` that no other process writes to (two writers of one shared
    name would interleave their bytes or delete each other's half-written folder)."""
    return path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _dead_writers_tmp(path: Path) -> list[Path]:
    """What writers of ``path`` killed mid-write left (their process is gone)."""
    stale = []
    for tmp in path.parent.glob(f"{path.name}.tmp-*"):
        try:
            pid = int(tmp.name.rsplit("-", 2)[-2])
            os.kill(pid, 0)
        except (ValueError, IndexError):
            continue
        except ProcessLookupError:
            stale.append(tmp)
        except PermissionError:  # alive, another user's
            continue
    return stale


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    """Write JSON through a private temporary file and a rename: a kill never leaves half a file,
    and concurrent writers never mix their bytes (the last rename wins, whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _private_tmp(path)
    try:
        tmp.write_text(json.dumps(obj, indent=1))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def default_cache_dir() -> Path:
    """``$TORCHRL_CCIL_CACHE`` or ``~/.cache/torchrl_ccil``."""
    return Path(os.environ.get("TORCHRL_CCIL_CACHE", Path.home() / ".cache" / "torchrl_ccil"))


def memmap_cached(path: str | os.PathLike, build: Callable[[], TensorDict], *, refresh: bool = False) -> TensorDict:
    """The memmap TensorDict at ``path``, built by ``build()`` and written there first if absent.

    Written to a private ``<path>.tmp-<pid>-<id>`` folder and renamed, so a killed writer leaves
    no folder that a later call would mistake for a finished one, and processes that build the
    same cache at once (two campaign workers, parallel test workers) each finish their own copy:
    the first rename wins, the others discard theirs and read the winner's.

    Examples:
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
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in _dead_writers_tmp(path):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = _private_tmp(path)
        try:
            data.memmap(tmp)
            try:
                tmp.rename(path)
            except OSError:  # another process renamed its copy first: keep the winner's
                if not (path / "meta.json").exists():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return TensorDict.load_memmap(path)
