"""Expert policies by task name, as TensorDictModules.

>>> from torchrl_ccil.experts import make_expert
>>> expert = make_expert("pendulum")
>>> expert.out_keys
['action']
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule

from .pendulum import pendulum_expert, pendulum_expert_action

__all__ = ["make_expert", "pendulum_expert", "pendulum_expert_action"]


def make_expert(task: str) -> TensorDictModule:
    """The expert policy of a task (``observation`` → ``action``)."""
    if task in ("pendulum", "pendulum-wall"):
        return pendulum_expert()
    from ..envs import TASKS

    raise ValueError(f"no expert for task {task!r}; tasks with experts: {sorted(TASKS)}.")
