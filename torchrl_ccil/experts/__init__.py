"""Expert policies by task name, as TensorDictModules.

- ``pendulum``, ``pendulum-wall``: the paper's LQR + energy-shaping controller.
- MetaWorld tasks: MetaWorld's scripted v3 policies.
- ``drone-hover``, ``drone-circle``, ``drone-gate``: the DSL PID controller on the via points.
- ``f1tenth``: pure pursuit on the centerline at 4 m/s (reads the car's ``state``).
- ``halfcheetah``, ``ant``: SAC experts trained by ``recipes/train_expert.py``;
  ``hopper``, ``walker2d``: BC distilled from the paper's D4RL expert subsets by
  ``recipes/distill_expert.py`` (their demonstrations come from the subsets themselves).
  The weights ship in ``torchrl_ccil/experts/weights/`` as ``state_dict`` files.

>>> from torchrl_ccil.experts import make_expert
>>> expert = make_expert("pendulum")
>>> expert.out_keys
['action']
"""

from __future__ import annotations

from pathlib import Path

from .pendulum import pendulum_expert, pendulum_expert_action

__all__ = [
    "NEURAL_EXPERTS", "WEIGHTS_DIR", "expert_weights_path", "make_expert", "pendulum_expert", "pendulum_expert_action",
]

WEIGHTS_DIR = Path(__file__).parent / "weights"
NEURAL_EXPERTS = ("hopper", "walker2d", "halfcheetah", "ant")


def expert_weights_path(task: str) -> Path:
    """Where the committed weights of a neural expert live."""
    return WEIGHTS_DIR / f"{task}.pt"


def __getattr__(name: str):
    # ``make_expert`` reads the task registry (torchrl_ccil.suite), which imports this package
    if name == "make_expert":
        from ..suite import make_expert

        return make_expert
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
