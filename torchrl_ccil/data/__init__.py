"""Transition data in TorchRL's layout: builders, loaders, validation, chunked access.

Part of the core: it knows no task. ``load_demos`` (demonstrations by task name) and
``reference_data_dir`` belong to the task suite and are re-exported from
:mod:`torchrl_ccil.suite` on first use, for compatibility.
"""

from . import transitions as _transitions
from .cache import default_cache_dir, memmap_cached
from .external import convert_offline_dataset, load_external_dataset
from .trajectories import (
    load_pickle_trajectories,
    make_replay_buffer,
    trajectories_to_tensordict,
    transitions_from_flat,
)
from .transitions import *  # noqa: F403  (its __all__: keys, validation, chunked storage access)

__all__ = [
    *_transitions.__all__,
    "convert_offline_dataset",
    "default_cache_dir",
    "load_external_dataset",
    "load_pickle_trajectories",
    "make_replay_buffer",
    "memmap_cached",
    "trajectories_to_tensordict",
    "transitions_from_flat",
]


def __getattr__(name: str):
    # compatibility: these read the task registry, which the core never imports eagerly
    if name in ("load_demos", "reference_data_dir"):
        from .. import suite

        return getattr(suite, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
