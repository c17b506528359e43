"""Transition data in TorchRL's layout: builders, loaders, validation, chunked access.

Part of the core: it knows no task. ``load_demos`` (demonstrations by task name) and
``reference_data_dir`` belong to the task suite and are re-exported from
:mod:`torchrl_ccil.suite` on first use, for compatibility.
"""

from .cache import default_cache_dir, memmap_cached
from .external import convert_offline_dataset, load_external_dataset
from .trajectories import (
    load_pickle_trajectories,
    make_replay_buffer,
    trajectories_to_tensordict,
    transitions_from_flat,
)
from .transitions import (
    ACTION_KEY,
    DEFAULT_KEYS,
    NEXT_DONE_KEY,
    NEXT_OBS_KEY,
    OBS_KEY,
    TransitionError,
    TransitionKeys,
    check_episode_boundaries,
    iter_storage_chunks,
    num_transitions,
    read_transitions,
    storage_layout,
    storage_of,
    usable_rows,
    validate_transitions,
)

__all__ = [
    "DEFAULT_KEYS",
    "ACTION_KEY",
    "NEXT_DONE_KEY",
    "NEXT_OBS_KEY",
    "OBS_KEY",
    "TransitionError",
    "TransitionKeys",
    "check_episode_boundaries",
    "convert_offline_dataset",
    "default_cache_dir",
    "iter_storage_chunks",
    "num_transitions",
    "read_transitions",
    "storage_layout",
    "load_demos",
    "load_external_dataset",
    "load_pickle_trajectories",
    "make_replay_buffer",
    "memmap_cached",
    "reference_data_dir",
    "storage_of",
    "trajectories_to_tensordict",
    "transitions_from_flat",
    "usable_rows",
    "validate_transitions",
]


def __getattr__(name: str):
    # compatibility: these read the task registry, which the core never imports eagerly
    if name in ("load_demos", "reference_data_dir"):
        from .. import suite

        return getattr(suite, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
