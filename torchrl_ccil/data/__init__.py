"""Transition data in TorchRL's layout: builders, loaders, validation, chunked access."""

from .demos import default_cache_dir, load_demos, reference_data_dir
from .external import convert_offline_dataset, load_external_dataset
from .trajectories import (
    load_pickle_trajectories,
    make_replay_buffer,
    trajectories_to_tensordict,
    transitions_from_flat,
)
from .transitions import (
    ACTION_KEY,
    NEXT_DONE_KEY,
    NEXT_OBS_KEY,
    OBS_KEY,
    TransitionError,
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
    "ACTION_KEY",
    "NEXT_DONE_KEY",
    "NEXT_OBS_KEY",
    "OBS_KEY",
    "TransitionError",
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
    "reference_data_dir",
    "storage_of",
    "trajectories_to_tensordict",
    "transitions_from_flat",
    "usable_rows",
    "validate_transitions",
]
