"""Transition data in TorchRL's layout: builders, loaders, validation, chunked access.

Part of the core: it knows no task (demonstrations by task name are :func:`torchrl_ccil.suite.load_demos`).
"""

from . import transitions as _transitions
from .cache import default_cache_dir, memmap_cached
from .datasets import DatasetInfo, load_dumped_buffer, load_external_dataset, load_hdf5_dataset, open_dataset
from .external import convert_offline_dataset
from .trajectories import (
    load_pickle_trajectories,
    make_replay_buffer,
    trajectories_to_tensordict,
    transitions_from_flat,
)
from .transitions import *  # noqa: F403  (its __all__: keys, validation, chunked storage access)

__all__ = [
    *_transitions.__all__,
    "DatasetInfo",
    "convert_offline_dataset",
    "default_cache_dir",
    "load_dumped_buffer",
    "load_external_dataset",
    "load_hdf5_dataset",
    "load_pickle_trajectories",
    "make_replay_buffer",
    "memmap_cached",
    "open_dataset",
    "trajectories_to_tensordict",
    "transitions_from_flat",
]
