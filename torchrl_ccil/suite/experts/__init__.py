"""Expert policies by task name, as TensorDictModules.

- ``pendulum``, ``pendulum-wall``: the paper's LQR + energy-shaping controller.
- MetaWorld tasks: MetaWorld's scripted v3 policies.
- ``drone-hover``, ``drone-circle``, ``drone-gate``: the DSL PID controller on the via points.
- ``f1tenth``: pure pursuit on the centerline at 4 m/s (reads the car's ``state``).
- ``halfcheetah``, ``ant``: SAC experts trained by ``recipes/train_expert.py``;
  ``hopper``, ``walker2d``: BC distilled from the paper's D4RL expert subsets by
  ``recipes/distill_expert.py`` (their demonstrations come from the subsets themselves).
  The weights ship in ``torchrl_ccil/suite/experts/weights/`` as ``state_dict`` files.

>>> from torchrl_ccil.suite.experts import make_expert
>>> expert = make_expert("pendulum")
>>> expert.out_keys
['action']
"""

from __future__ import annotations

from pathlib import Path

from tensordict.nn import TensorDictModule

from .pendulum import pendulum_expert, pendulum_expert_action

__all__ = [
    "NEURAL_EXPERTS", "WEIGHTS_DIR", "expert_weights_path", "make_expert", "pendulum_expert", "pendulum_expert_action",
]

WEIGHTS_DIR = Path(__file__).parent / "weights"
NEURAL_EXPERTS = ("hopper", "walker2d", "halfcheetah", "ant")


def expert_weights_path(task: str) -> Path:
    """Where the committed weights of a neural expert live."""
    return WEIGHTS_DIR / f"{task}.pt"


def make_expert(task: str) -> TensorDictModule:
    """The expert policy of a task (``observation`` → ``action``): the record's ``make_expert``.

    Pendulum: the paper's LQR + energy shaping; MetaWorld: the scripted v3 policies; drone:
    the DSL PID on the via points; racing: pure pursuit; HalfCheetah/Ant: SAC experts
    (``recipes/train_expert.py``); Hopper/Walker2d: BC distilled from the paper's D4RL
    subsets (``recipes/distill_expert.py``). Neural weights ship in ``WEIGHTS_DIR``.
    """
    from ..registry import task_spec  # the registry's records build these experts: read it when called

    return task_spec(task).make_expert()
