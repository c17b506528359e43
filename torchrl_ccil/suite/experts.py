"""``make_expert``: the expert policy of any task, read from the registry.

>>> from torchrl_ccil.suite import make_expert
>>> make_expert("pendulum").out_keys
['action']
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule

from .registry import task_spec

__all__ = ["make_expert"]


def make_expert(task: str) -> TensorDictModule:
    """The expert policy of a task (``observation`` → ``action``): the record's ``make_expert``.

    Pendulum: the paper's LQR + energy shaping; MetaWorld: the scripted v3 policies; drone:
    the DSL PID on the via points; racing: pure pursuit; HalfCheetah/Ant: SAC experts
    (``recipes/train_expert.py``); Hopper/Walker2d: BC distilled from the paper's D4RL
    subsets (``recipes/distill_expert.py``). Neural weights ship in
    ``torchrl_ccil/experts/weights/``.
    """
    return task_spec(task).make_expert()
